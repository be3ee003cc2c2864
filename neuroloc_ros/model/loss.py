"""The paper's loss (III-D) with learned weights: sum over terms of e^-s * L1 + s."""

from __future__ import annotations

import torch
from torch import Tensor, nn

TERMS = ("position", "rotation", "grid")


class NeuroLocLoss(nn.Module):
    """L = |p - p'| e^-alpha + alpha + |r - r'| e^-beta + beta + |g - g'| e^-gamma + gamma.

    r is the rotation target (the paper's log q, or the 6-D columns). Each |.| is the mean absolute
    error over the batch and the components (torch's L1Loss), computed in float32 also when the
    network ran under bf16 autocast.
    alpha, beta and gamma are parameters: give them to the optimiser with the network's.
    """

    def __init__(self, alpha: float = 0.0, beta: float = -3.0, gamma: float = 0.0) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(float(alpha)))
        self.beta = nn.Parameter(torch.tensor(float(beta)))
        self.gamma = nn.Parameter(torch.tensor(float(gamma)))

    def forward(self, pred: dict[str, Tensor], target: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Return (total, {"position", "rotation", "grid": the unweighted L1 terms})."""
        terms = {k: torch.mean(torch.abs(pred[k].float() - target[k].float())) for k in TERMS}
        total = (
            terms["position"] * torch.exp(-self.alpha)
            + self.alpha
            + terms["rotation"] * torch.exp(-self.beta)
            + self.beta
            + terms["grid"] * torch.exp(-self.gamma)
            + self.gamma
        )
        return total, terms
