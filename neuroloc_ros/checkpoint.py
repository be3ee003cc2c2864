"""The training checkpoint: weights plus everything export and evaluation need, one torch file.

Written atomically (temporary file + rename); read with torch.load(weights_only=True), so a file
holds only tensors, dicts, lists, numbers and strings.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.files import file_mode, is_torchscript, read_torch_file
from neuroloc_ros.model.config import IMAGENET_MEAN, IMAGENET_STD

__all__ = [
    "FORMAT",
    "OLD_FORMAT",
    "Checkpoint",
    "PoseStats",
    "default_normalization",
    "is_torchscript",
    "load_checkpoint",
    "read_torch_file",
    "save_checkpoint",
]

FORMAT = "neuroloc_ros/checkpoint/2"
OLD_FORMAT = "neuroloc_ros/checkpoint/1"
"""Before the rotation head (log_quat -> rotation) and the well-conditioned Hebbian storage."""


@dataclass(frozen=True)
class PoseStats:
    """Training positions are normalised as (p - mean) / std per axis (metres)."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.std) != 3 or not all(s > 0 for s in self.std):
            raise NeuroLocError(f"pose stats: need 3 means and 3 positive stds, got {self.mean}, {self.std}")

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able form."""
        return {"mean": [float(x) for x in self.mean], "std": [float(x) for x in self.std]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PoseStats:
        """Inverse of to_dict."""
        try:
            mx, my, mz = (float(x) for x in d["mean"])
            sx, sy, sz = (float(x) for x in d["std"])
            return cls((mx, my, mz), (sx, sy, sz))
        except (KeyError, TypeError, ValueError) as exc:
            raise NeuroLocError(f"pose stats: malformed mapping ({exc})") from None


def default_normalization() -> dict[str, list[float]]:
    """ImageNet RGB mean/std in 0..1 units."""
    return {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}


@dataclass
class Checkpoint:
    """Everything a trained model is: config, weights, pose/grid/image statistics, provenance.

    dataset: {"name", "root", "split", "frames"}. validation (or None): {"frames": int,
    "position_rmse_m": [3], "orientation_rmse_rad": [3], "median_position_m": float,
    "median_rotation_deg": float}. train_state is opaque here (the trainer's optimiser/loss/RNG).
    uncertainty (or None): the per-frame uncertainty calibration fitted on the validation frames
    (neuroloc_ros.model.uncertainty.calibrate).
    """

    model_config: dict[str, Any]
    state_dict: dict[str, Tensor]
    pose_stats: PoseStats
    grid: dict[str, Any]
    normalization: dict[str, list[float]] = field(default_factory=default_normalization)
    dataset: dict[str, Any] = field(default_factory=dict)
    validation: dict[str, Any] | None = None
    train_state: dict[str, Any] | None = None
    uncertainty: dict[str, list[float]] | None = None


def save_checkpoint(path: Path, ckpt: Checkpoint) -> None:
    """Write `ckpt` to `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = asdict(ckpt)
    payload["pose_stats"] = ckpt.pose_stats.to_dict()
    payload["format"] = FORMAT
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(payload, handle)
        Path(tmp).chmod(file_mode())  # mkstemp's file is 0600: give it the mode of a file written in place
        Path(tmp).replace(path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint; a missing, corrupt, truncated or foreign file raises NeuroLocError."""
    path = Path(path)
    if path.is_dir():
        raise NeuroLocError(f"{path}: is a directory, not a checkpoint file")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such checkpoint file")
    payload = read_torch_file(path, "checkpoint")
    if isinstance(payload, dict) and payload.get("format") == OLD_FORMAT:
        payload = _upgrade(path, payload)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise NeuroLocError(f"{path}: not a NeuroLoc checkpoint (no {FORMAT!r} format marker)")
    try:
        state = payload["state_dict"]
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise TypeError("state_dict is not a mapping of tensors")
        return Checkpoint(
            model_config=dict(payload["model_config"]),
            state_dict=state,
            pose_stats=PoseStats.from_dict(payload["pose_stats"]),
            grid=dict(payload["grid"]),
            normalization=dict(payload["normalization"]),
            dataset=dict(payload["dataset"]),
            validation=payload["validation"],
            train_state=payload["train_state"],
            uncertainty=payload.get("uncertainty"),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise NeuroLocError(f"{path}: malformed checkpoint ({exc})") from None


def _upgrade(path: Path, payload: dict[str, Any]) -> dict[str, Any]:
    """A format-1 checkpoint as format 2: log-quaternion rotation, the head renamed.

    Format 1's Hebbian storage read unnormalised features through a LayerNorm; its weights mean
    something else in today's storage, so those variants cannot be upgraded (one line says so).
    Training state is dropped: such a checkpoint exports and evaluates but does not resume.
    """
    config = dict(payload.get("model_config") or {})
    if config.get("variant", "neuroloc") in ("hebbian", "neuroloc"):
        raise NeuroLocError(
            f"{path}: a format-1 {config.get('variant', 'neuroloc')} checkpoint predates the "
            "well-conditioned Hebbian storage (docs/deviations/hebbian.md); retrain it "
            "(format-1 posenet and base checkpoints still export)"
        )
    config.setdefault("rotation", "logq")
    state = payload.get("state_dict")
    if isinstance(state, dict):
        state = {
            ("rotation" + k[len("log_quat") :] if k.startswith("log_quat.") else k): v
            for k, v in state.items()
        }
    return {**payload, "format": FORMAT, "model_config": config, "state_dict": state, "train_state": None}
