"""What a model file gives per image: `Prediction`, plain arrays (no torch), for every consumer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Prediction"]


@dataclass(frozen=True)
class Prediction:
    """Per-image outputs, always with the batch dimension B.

    covariance and confidence come from models exported with an uncertainty calibration
    (neuroloc_ros.model.uncertainty); they are None for older files.
    """

    position: np.ndarray  # (B, 3) float64, metres
    orientation_wxyz: np.ndarray  # (B, 4) float64, unit, w >= 0
    grid_center: np.ndarray  # (B, 3) float64, metres
    grid_index: np.ndarray  # (B,) int64
    covariance: np.ndarray | None = None  # (B, 6, 6) float64: x y z (m^2), rotation about map axes (rad^2)
    confidence: np.ndarray | None = None  # (B,) float64 in [0, 1]
