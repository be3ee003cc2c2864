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


def quat_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) wxyz -> rotation matrices (..., 3, 3); q and -q give the same matrix."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.unflatten(torch.stack(rows, dim=-1), -1, (3, 3))


def matrix_to_quat(r: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) wxyz with w >= 0 (Shepperd's method).

    Of the four ways to read q from R, each divides by one of 2|w|, 2|x|, 2|y|, 2|z|; the one with
    the largest divisor is taken, so the result is accurate and continuous in R everywhere.
    """
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    t = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    candidates = torch.stack(
        [
            torch.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, t[..., 1], m01 + m10, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m01 + m10, t[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, t[..., 3]], dim=-1),
        ],
        dim=-2,
    )  # (..., 4, 4): row k is 2 sqrt(t_k) q
    best = torch.argmax(t, dim=-1, keepdim=True)
    q = torch.gather(candidates, -2, best.unsqueeze(-1).expand_as(candidates[..., :1, :])).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def r6d_from_quat(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) -> the first two columns of their rotation matrix, (..., 6)."""
    r = quat_to_matrix(q)
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def r6d_normalize(x: Tensor) -> Tensor:
    """Any (..., 6) -> the Gram-Schmidt orthonormal pair of columns (..., 6) it stands for."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True).clamp_min(1e-8)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / torch.linalg.vector_norm(a2, dim=-1, keepdim=True).clamp_min(1e-8)
    return torch.cat([b1, b2], dim=-1)


def r6d_to_quat(x: Tensor) -> Tensor:
    """An orthonormal pair of columns (..., 6) (see r6d_normalize) -> unit quaternions wxyz, w >= 0."""
    b1, b2 = x[..., :3], x[..., 3:]
    r = torch.stack([b1, b2, torch.linalg.cross(b1, b2, dim=-1)], dim=-1)
    return matrix_to_quat(r)
