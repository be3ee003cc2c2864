"""Per-frame pose uncertainty from one forward pass, calibrated into a covariance and a confidence.

The network knows more than one constant per model. Per frame, in metres and radians:

- `spread_p`: RMS distance of the positions that the heads give under K fixed dropout masks of the
  feature (drawn once, so a frame always gets the same answer) from the unmasked position;
- `spread_r`: RMS angle between those K rotations and the unmasked rotation.

(The distance between the position head and the grid-centre head was tried as a third signal and
dropped: the grid head regresses quantised cell centres, so the gap measures the distance to the
nearest centre more than the error; on the demo's test pass it ranked frames backwards, Spearman
-0.50 with the position error. docs/uncertainty.md has the measurements.)

The encoder runs once; only the three linear heads run K more times, so this costs almost nothing.
Calibration (`calibrate`, on the validation frames at training time) fits, by Gaussian maximum
likelihood of the per-axis errors,

    sigma_p^2 = (a_p spread_p)^2 + c_p^2      (m, per axis)
    sigma_r^2 = (a_r spread_r)^2 + c_r^2      (rad, per axis)

The covariance is diag(sigma_p^2 x 3, sigma_r^2 x 3) (position in the map frame, rotation about
the map axes, as ROS orders it) and the confidence is 1 / (1 + sigma_p / tau_p + sigma_r / tau_r)
with tau the validation median errors: 1 for a certain frame, 1/3 for a typical one, towards 0
for a lost one.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model.rotation import rotation_to_quat

PASSES = 8
KEEP = 0.8
CHI2_3_95 = 7.814727903251178
"""The 0.95 quantile of chi-square with 3 degrees of freedom: |e|^2 / sigma^2 below it is inside the
95 % ellipsoid of an isotropic 3-D Gaussian."""


def dropout_masks(dim: int, passes: int = PASSES, keep: float = KEEP, seed: int = 0) -> Tensor:
    """K fixed inverted-dropout masks (K, D): each entry 0 or 1 / keep."""
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(passes, dim, generator=generator) < keep).float() / keep


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle (rad) between unit quaternions (..., 4), q and -q alike."""
    dot = (a * b).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)


def frame_signals(
    main: dict[str, Tensor], masked: dict[str, Tensor], rotation_kind: str, pose_std: Tensor
) -> Tensor:
    """(spread_p, spread_r) per frame (B, 2).

    From the unmasked heads (B, .) and the K masked passes (K * B, ., ordered pass-major).
    """
    batch = main["position"].shape[0]
    std = pose_std.float()
    position = main["position"].float() * std
    passes = masked["position"].float().reshape(-1, batch, 3) * std
    spread_p = ((passes - position.unsqueeze(0)) ** 2).sum(-1).mean(0).sqrt()
    q = rotation_to_quat(main["rotation"].float(), rotation_kind)
    q_passes = rotation_to_quat(masked["rotation"].float(), rotation_kind).reshape(-1, batch, 4)
    spread_r = (quat_angle(q_passes, q.unsqueeze(0)) ** 2).mean(0).sqrt()
    return torch.stack([spread_p, spread_r], dim=-1)


def calibrated_sigmas(signals: Tensor, coefficients: Tensor) -> Tensor:
    """(sigma_p, sigma_r) per frame (B, 2) from the signals (B, 2) and (a_p, c_p, a_r, c_r)."""
    a_p, c_p, a_r, c_r = coefficients.unbind(0)
    spread_p, spread_r = signals.unbind(-1)
    sigma_p = ((a_p * spread_p) ** 2 + c_p**2).sqrt()
    sigma_r = ((a_r * spread_r) ** 2 + c_r**2).sqrt()
    return torch.stack([sigma_p, sigma_r], dim=-1)


class PoseUncertainty(nn.Module):
    """The calibrated covariance (B, 6, 6) and confidence (B,) of a batch: the exported file's part."""

    if TYPE_CHECKING:  # buffers, for type checkers only: TorchScript cannot read PEP 563 class annotations
        masks: Tensor
        coefficients: Tensor
        tau: Tensor

    def __init__(self, dim: int, calibration: dict[str, list[float]]) -> None:
        super().__init__()
        if len(calibration.get("coefficients", [])) != 4 or len(calibration.get("tau", [])) != 2:
            raise NeuroLocError("uncertainty calibration: needs 4 coefficients and 2 tau values")
        self.register_buffer("masks", dropout_masks(dim))
        self.register_buffer("coefficients", torch.tensor(calibration["coefficients"], dtype=torch.float64))
        self.register_buffer("tau", torch.tensor(calibration["tau"], dtype=torch.float64))

    def forward(self, signals: Tensor) -> tuple[Tensor, Tensor]:
        """Signals (B, 2) -> (covariance (B, 6, 6), confidence (B,)) in the buffers' dtype (float64)."""
        sigmas = calibrated_sigmas(signals.to(self.coefficients.dtype), self.coefficients)
        variances = (sigmas**2).repeat_interleave(3, dim=-1)
        confidence = 1.0 / (1.0 + sigmas[:, 0] / self.tau[0] + sigmas[:, 1] / self.tau[1])
        return torch.diag_embed(variances), confidence


def calibrate(signals: Tensor, position_err: Tensor, rotation_err: Tensor) -> dict[str, list[float]]:
    """Fit the four coefficients on validation frames: signals (N, 2), per-axis errors (N, 3) m / rad.

    Maximum likelihood of e ~ N(0, sigma^2 I) per frame, coefficients kept positive (fitted in logs).
    Returns {"coefficients": [4], "tau": [median position error m, median rotation error rad]}.
    """
    signals, position_err, rotation_err = signals.double(), position_err.double(), rotation_err.double()
    rms_p = float(position_err.pow(2).mean().sqrt().clamp_min(1e-6))
    rms_r = float(rotation_err.pow(2).mean().sqrt().clamp_min(1e-6))
    start = [1.0, rms_p / 2, 1.0, rms_r / 2]
    logs = torch.tensor([math.log(max(v, 1e-9)) for v in start], dtype=torch.float64, requires_grad=True)
    squared = torch.stack([position_err.pow(2).sum(-1), rotation_err.pow(2).sum(-1)], dim=-1)
    optimizer = torch.optim.LBFGS([logs], max_iter=200, line_search_fn="strong_wolfe")

    def nll() -> Tensor:
        optimizer.zero_grad()
        sigmas = calibrated_sigmas(signals, logs.exp()).clamp_min(1e-9)
        loss = (3.0 * sigmas.log() + squared / (2.0 * sigmas**2)).mean()
        torch.autograd.backward(loss)
        return loss

    optimizer.step(nll)  # type: ignore[no-untyped-call]  # torch leaves LBFGS.step unannotated
    tau = [float(position_err.norm(dim=-1).median()), float(rotation_err.norm(dim=-1).median())]
    return {"coefficients": logs.detach().exp().tolist(), "tau": [max(t, 1e-6) for t in tau]}
