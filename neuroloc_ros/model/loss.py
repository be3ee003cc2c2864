"""The paper's loss (III-D) with learned weights: sum over terms of e^-s * L1 + s."""

from __future__ import annotations

import torch
from torch import Tensor, nn

TERMS = ("position", "log_quat", "grid")


class NeuroLocLoss(nn.Module):
    """L = |p - p'| e^-alpha + alpha + |log q - log q'| e^-beta + beta + |g - g'| e^-gamma + gamma.

    Each |.| is the mean absolute error over the batch and the three components (torch's L1Loss).
    alpha, beta and gamma are parameters: give them to the optimiser with the network's.
    """

    def __init__(self, alpha: float = 0.0, beta: float = -3.0, gamma: float = 0.0) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(float(alpha)))
        self.beta = nn.Parameter(torch.tensor(float(beta)))
        self.gamma = nn.Parameter(torch.tensor(float(gamma)))

    def forward(self, pred: dict[str, Tensor], target: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Return (total, {"position", "log_quat", "grid": the unweighted L1 terms})."""
        terms = {k: torch.mean(torch.abs(pred[k] - target[k])) for k in TERMS}
        total = (
            terms["position"] * torch.exp(-self.alpha)
            + self.alpha
            + terms["log_quat"] * torch.exp(-self.beta)
            + self.beta
            + terms["grid"] * torch.exp(-self.gamma)
            + self.gamma
        )
        return total, terms
