"""Direction attention (head-direction cells, paper III-C-1) and its plain single-head form.

Each head has theta, psi, g = Linear(D -> c) with c = D / bins; the attention map is the outer
product over feature channels S = theta(x) psi(x)^T / sqrt(c) (B x c x c, as in AtLoc's non-local
block), h = softmax(S) g(x). H = concat(h_1..h_n) W^O with W^O = Linear(n c -> D), y = H + x_hd.

With direction encoding, x_hd = x + flatten(xi * sin(d / 2)) where d_b = b * 2 pi / bins and xi
(bins x c) is sigmoid(raw): inside [0, 1] by construction, whatever the optimiser does to raw.
Without it (NeuroLoc-Base, one head) x_hd = x.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn


class AttentionHead(nn.Module):
    """One non-local head: softmax(theta(x) psi(x)^T / sqrt(c)) g(x)."""

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        self.theta = nn.Linear(dim, width)
        self.psi = nn.Linear(dim, width)
        self.g = nn.Linear(dim, width)
        self.scale = 1.0 / math.sqrt(width)

    def forward(self, x: Tensor) -> Tensor:
        """(B, D) -> (B, c)."""
        s = self.theta(x).unsqueeze(2) * self.psi(x).unsqueeze(1) * self.scale
        return torch.bmm(torch.softmax(s, dim=-1), self.g(x).unsqueeze(2)).squeeze(2)


class DirectionEncoding(nn.Module):
    """x + flatten(xi * sin(d / 2)) with d_b = b * 2 pi / bins and xi = sigmoid(raw) in [0, 1]."""

    if TYPE_CHECKING:  # buffers, for type checkers only: TorchScript cannot read PEP 563 class annotations
        half_angle_sin: Tensor

    def __init__(self, bins: int, width: int) -> None:
        super().__init__()
        self.xi_raw = nn.Parameter(torch.zeros(bins, width))
        angles = torch.arange(bins, dtype=torch.float32) * (2.0 * math.pi / bins)
        self.register_buffer("half_angle_sin", torch.sin(angles / 2.0).unsqueeze(1))

    def xi(self) -> Tensor:
        """Direction weights (bins x c), each in [0, 1]."""
        return torch.sigmoid(self.xi_raw)

    def forward(self, x: Tensor) -> Tensor:
        """(B, D) -> x_hd (B, D)."""
        return x + (self.xi() * self.half_angle_sin).flatten().unsqueeze(0)


class DirectionAttention(nn.Module):
    """y = concat(heads(x_hd)) W^O + x_hd, with the head-direction encoding when `direction`."""

    def __init__(self, dim: int, heads: int, bins: int, direction: bool) -> None:
        super().__init__()
        width = dim // bins
        self.encoding = DirectionEncoding(bins, width) if direction else None
        self.heads = nn.ModuleList([AttentionHead(dim, width) for _ in range(heads)])
        self.out = nn.Linear(heads * width, dim)

    def forward(self, x: Tensor) -> Tensor:
        """(B, D) -> y (B, D)."""
        if self.encoding is not None:
            x = self.encoding(x)
        y: Tensor = self.out(torch.cat([head(x) for head in self.heads], dim=1))
        return y + x
