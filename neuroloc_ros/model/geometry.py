"""Quaternion log / exp in torch (w first), TorchScript-compatible.

log(q) = atan2(|v|, w) * v / |v| for q = (w, v) taken on the w >= 0 hemisphere, a 3-vector of
length half the rotation angle (at most pi / 2); exp is its inverse and returns w >= 0.
"""

from __future__ import annotations

import torch
from torch import Tensor


def qlog(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) wxyz -> log vectors (..., 3); q and -q give the same result."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    # atan2(n, w) / n -> 1 / w as n -> 0; w is ~1 there, so the series 1 - n^2 / 3 keeps it smooth.
    small = n < 1e-4
    factor = torch.where(small, 1.0 - n * n / 3.0, torch.atan2(n, w) / torch.where(small, 1.0, n))
    return factor * v


def qexp(x: Tensor) -> Tensor:
    """Log vectors (..., 3) -> unit quaternions (..., 4) wxyz with w >= 0."""
    n = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    small = n < 1e-4
    sinc = torch.where(small, 1.0 - n * n / 6.0, torch.sin(n) / torch.where(small, 1.0, n))
    q = torch.cat([torch.cos(n), sinc * x], dim=-1)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
