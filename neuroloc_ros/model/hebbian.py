"""Hebbian storage module (place cells, paper III-B), computed without per-sample D x D matrices.

With k = v = u = f (the encoder feature, B x D) and a persistent storage matrix M (D x D buffer,
zero at first), sample i sees the storage W_i = eta * (k_i v_i^T - k_i (.) M), where (.) scales
row r of M by k_i[r]. The read q_i = W_i u_i is evaluated as eta * (k_i (v_i . u_i) - k_i * (M u_i)):
one matrix product for the batch. Linear -> LayerNorm -> ReLU and a residual give x_pc.

When asked to write (training, or `online_memory` at inference) M <- M + eta * mean_i(k_i v_i^T -
k_i (.) M), i.e. one row scaling and one K^T V product, without gradient through the history.
M is replaced, not modified in place, so autograd's saved copy for the read stays valid: callers
that hold buffers across steps (the distributed trainer) must fetch them again after each step.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class HebbianStorage(nn.Module):
    """x_pc = f + ReLU(LayerNorm(Linear(q))) with q read from the Hebbian storage M."""

    def __init__(self, dim: int, eta_max: float = 0.1) -> None:
        super().__init__()
        self.eta_max = eta_max
        self.eta_raw = nn.Parameter(torch.zeros(()))
        self.register_buffer("memory", torch.zeros(dim, dim))
        self.proj = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def eta(self) -> Tensor:
        """The dynamic attenuation, eta_max * sigmoid(raw): inside (0, eta_max) by construction."""
        return self.eta_max * torch.sigmoid(self.eta_raw)

    def forward(self, f: Tensor, write: bool) -> Tensor:
        """Features (B, D) -> x_pc (B, D); `write` also updates M with this batch."""
        eta = self.eta()
        memory = self.memory
        q = eta * (f * (f * f).sum(1, keepdim=True) - f * (f @ memory.t()))
        if write:
            with torch.no_grad():
                # M (1 - eta mean(k))_rows + (eta / B) K^T V: one row-scaled copy, then a GEMM into it.
                k = f.detach()
                step = float(eta)
                fresh = memory * (1.0 - step * k.mean(0)).unsqueeze(1)
                self.memory = fresh.addmm_(k.t(), k, alpha=step / k.shape[0])
        return f + torch.relu(self.norm(self.proj(q)))


def materialised_forward(module: HebbianStorage, f: Tensor, write: bool) -> Tensor:
    """Reference: the same module computed with every W_i (B x D x D) built explicitly.

    For tests and the benchmark only; memory grows by B * D^2 elements.
    """
    eta = module.eta()
    memory = module.memory
    w = eta * (f.unsqueeze(2) * f.unsqueeze(1) - f.unsqueeze(2) * memory.unsqueeze(0))
    q = torch.bmm(w, f.unsqueeze(2)).squeeze(2)
    if write:
        module.memory = memory + w.detach().mean(0)
    return f + torch.relu(module.norm(module.proj(q)))
