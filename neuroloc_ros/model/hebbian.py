"""Hebbian storage module (place cells, paper III-B), well-conditioned and without per-sample D x D matrices.

The paper's rule is W_i = eta (k v^T - k (.) W_{i-1}) with k = v = u = the encoder feature, read as
q_i = W_i u_i and followed by Linear -> normalisation -> ReLU and a residual. We keep that rule and
the storage M (D x D buffer, zero at first, written in training and, with `online_memory`, at
inference) with three changes, each measured in docs/deviations/hebbian.md:

1. What enters the storage is normalised: k = v = u = f / |f| (unit length; zero stays zero).
   The paper's features are unbounded, so eta k_r could exceed 2 and M then grew without bound.
2. The decay scales row r of M by |k_r| (equal to k_r for our ReLU features). Then
   |M_r| <= 1 for every row after any sequence of writes, for every eta in (0, 1]:
   |M_r'| <= (1 - eta m_r) |M_r| + eta m_r with m_r = mean_i |k_ir| <= 1.
3. The read is q = W_i u_i / eta_max = (eta / eta_max) (k (v . u) - |k| (.) (M u)) and goes through
   Linear -> ReLU without the LayerNorm: the two terms nearly cancel for similar images, and a
   LayerNorm rescaled that small remainder to unit size, so one write moved poses by degrees. The
   read's scale now carries eta, so eta learns from the loss (behind a LayerNorm it could not).

x_pc = f + ReLU(Linear(q)). The write is M <- M (1 - eta mean_i |k_i|)_rows + (eta / B) K^T V: one
row scaling and one GEMM, no gradient through the history. M is replaced, not modified in place,
so autograd's saved copy for the read stays valid: callers that hold buffers across steps (the
distributed trainer) must fetch them again after each step. The storage computes in the dtype of
M (float32, also under bf16 autocast and in bf16 exports).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn


def unit_keys(f: Tensor) -> Tensor:
    """Rows of f scaled to unit length (all-zero rows stay zero); safe for any finite size."""
    scale = f.abs().amax(dim=1, keepdim=True).clamp_min(1e-30)
    g = f / scale
    norm: Tensor = torch.linalg.vector_norm(g, dim=1, keepdim=True)
    return g / norm.clamp_min(1e-12)


class HebbianStorage(nn.Module):
    """x_pc = f + ReLU(Linear(q)) with q read from the Hebbian storage M (see the module docstring)."""

    if TYPE_CHECKING:  # buffers, for type checkers only: TorchScript cannot read PEP 563 class annotations
        memory: Tensor

    def __init__(self, dim: int, eta_max: float = 0.1) -> None:
        super().__init__()
        self.eta_max = eta_max
        self.eta_raw = nn.Parameter(torch.zeros(()))
        self.register_buffer("memory", torch.zeros(dim, dim))
        self.proj = nn.Linear(dim, dim)

    def eta(self) -> Tensor:
        """The dynamic attenuation, eta_max * sigmoid(raw): inside (0, eta_max) by construction."""
        return self.eta_max * torch.sigmoid(self.eta_raw)

    def forward(self, f: Tensor, write: bool) -> Tensor:
        """Features (B, D) -> x_pc (B, D) in f's dtype; `write` also updates M with this batch."""
        # torch.jit.is_scripting is public but missing from torch.jit.__all__ (mypy: not exported)
        if torch.jit.is_scripting():  # type: ignore[attr-defined]
            return self._storage(f, write)
        return self._storage_eager(f, write)

    @torch.jit.unused
    def _storage_eager(self, f: Tensor, write: bool) -> Tensor:
        with torch.autocast(f.device.type, enabled=False):
            return self._storage(f, write)

    def _storage(self, f: Tensor, write: bool) -> Tensor:
        x = f.to(self.memory.dtype)
        k = unit_keys(x)
        eta = self.eta()
        memory = self.memory
        q = (eta / self.eta_max) * (k * (k * k).sum(1, keepdim=True) - k.abs() * (k @ memory.t()))
        if write:
            with torch.no_grad():
                kd = k.detach()
                step = float(eta)
                fresh = memory * (1.0 - step * kd.abs().mean(0)).unsqueeze(1)
                self.memory = fresh.addmm_(kd.t(), kd, alpha=step / kd.shape[0])
        return (x + torch.relu(self.proj(q))).to(f.dtype)


def materialised_forward(module: HebbianStorage, f: Tensor, write: bool) -> Tensor:
    """Reference: the same module computed with every W_i (B x D x D) built explicitly.

    For tests and the benchmark only; memory grows by B * D^2 elements.
    """
    eta = module.eta()
    memory = module.memory
    k = unit_keys(f)
    w = eta * (k.unsqueeze(2) * k.unsqueeze(1) - k.abs().unsqueeze(2) * memory.unsqueeze(0))
    q = torch.bmm(w, k.unsqueeze(2)).squeeze(2) / module.eta_max
    if write:
        module.memory = memory + w.detach().mean(0)
    return f + torch.relu(module.proj(q))
