"""Running a model file on RGB arrays: the one entry point for node, bag tools and evaluation.

`Localizer` reads the file (neuroloc_ros.modelfile.reader) and loads it in the runtime its suffix
chooses: TorchScript (neuroloc_ros.modelfile.torchscript) or ONNX Runtime
(neuroloc_ros.modelfile.onnx_runtime).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.contract import file_sha256, is_onnx_path
from neuroloc_ros.modelfile.reader import ModelFile, model_meta
from neuroloc_ros.modelfile.torchscript import load_torchscript

__all__ = ["Localizer", "NonFiniteOutputError", "Prediction", "non_finite_frames", "uncertainty_columns"]


class NonFiniteOutputError(NeuroLocError):
    """The model gave a NaN or infinite output; `frames` are the batch indices (never published)."""

    def __init__(self, message: str, frames: list[int]) -> None:
        super().__init__(message)
        self.frames = frames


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


class Localizer:
    """An exported model: TorchScript (torch.jit.load, under torch.inference_mode) or ONNX.

    The file's suffix chooses the runtime: `.onnx` runs in ONNX Runtime (neuroloc_ros.modelfile.onnx_runtime).
    """

    def __init__(self, path: Path, device: str = "cpu", num_threads: int | None = None) -> None:
        self.path = Path(path)
        self.file = ModelFile.read(self.path)
        self.metadata, self.input_size, self.grid = self.file.metadata, self.file.input_size, self.file.grid
        self.camera = self.file.camera
        self.sha256 = file_sha256(self.path)
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.module: torch.jit.ScriptModule | None = None
        if is_onnx_path(self.path):
            from neuroloc_ros.modelfile.onnx_runtime import OnnxModel

            self.runtime = "onnxruntime"
            self._onnx = OnnxModel(self.path, self.metadata, device, num_threads or torch.get_num_threads())
            self._run = self._onnx.run
        else:
            self.runtime = "torchscript"
            try:
                self.device = torch.device(device)
            except (RuntimeError, ValueError) as exc:
                raise NeuroLocError(
                    f"{self.path}: cannot load the model on {device} ({first_line(exc)})"
                ) from None
            self.module = load_torchscript(self.path, self.metadata, self.device)
            self._run = self._run_torchscript

    @property
    def writable_storage(self) -> bool:
        """Whether `set_online_memory(True)` can work: unfrozen files and `--online-memory` exports."""
        return self.runtime == "torchscript" and bool(self.metadata.get("online_memory", True))

    def report_meta(self) -> dict[str, Any]:
        """`model_meta` of this model."""
        return model_meta(self.path, self.metadata, self.sha256)

    def set_online_memory(self, enabled: bool) -> None:
        """Keep writing the Hebbian storage at inference (a no-op for variants without one).

        Refused (NeuroLocError, with the reason) on a file whose storage is fixed: a frozen export
        without `--online-memory`, or an ONNX file. Turning it off always works.
        """
        if not self.writable_storage:
            if enabled:
                kind = "an ONNX file" if self.runtime == "onnxruntime" else "a frozen file"
                raise NeuroLocError(
                    f"{self.path}: online_memory needs a writable Hebbian storage, and this is {kind} "
                    "whose storage is fixed (export the model with `neuroloc export --online-memory`)"
                )
            return
        assert self.module is not None
        self.module.set_online_memory(enabled)

    def _run_torchscript(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Run the module; on the CPU without TorchScript's profiling executor.

        It has no fuser to apply on the CPU, and its first two calls per input shape (profiling,
        then specialising) cost up to a second, again for every new image size; the steady state
        is the same (measured in README "Measured numbers").
        """
        assert self.module is not None
        optimize = self.device.type != "cpu"
        with torch.inference_mode(), torch.jit.optimized_execution(optimize):
            out = self.module(torch.from_numpy(np.ascontiguousarray(batch)).to(self.device))
        return {name: value.cpu().numpy() for name, value in out.items()}

    def predict(self, rgb: np.ndarray) -> Prediction:
        """uint8 RGB (H, W, 3) or (B, H, W, 3) of any size -> Prediction with batch dimension."""
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8:
            kind = rgb.dtype if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise NeuroLocError(f"{self.path.name}: input must be a uint8 numpy array, got {kind}")
        if rgb.ndim not in (3, 4) or rgb.shape[-1] != 3:
            raise NeuroLocError(
                f"{self.path.name}: input must be RGB of shape (H, W, 3) or (B, H, W, 3), got {rgb.shape}"
            )
        batch = rgb if rgb.ndim == 4 else rgb[None]
        if min(batch.shape[:3]) == 0:
            raise NeuroLocError(f"{self.path.name}: input has an empty dimension, shape {rgb.shape}")
        try:
            out = self._run(batch)
        except RuntimeError as exc:
            _, height, width, _ = batch.shape
            raise NeuroLocError(
                f"{self.path}: cannot serve {width}x{height} RGB images ({first_line(exc)})"
            ) from None
        optional = {k: out[k].astype(np.float64) for k in ("covariance", "confidence") if k in out}
        prediction = Prediction(
            position=out["position"].astype(np.float64),
            orientation_wxyz=out["orientation_wxyz"].astype(np.float64),
            grid_center=out["grid_center"].astype(np.float64),
            grid_index=out["grid_index"].astype(np.int64),
            **optional,
        )
        bad = non_finite_frames(prediction)
        if bad:
            raise NonFiniteOutputError(
                f"{self.path.name}: non-finite pose for image {bad[0]} of the batch", bad
            )
        return prediction


def uncertainty_columns(pred: Prediction) -> dict[str, np.ndarray]:
    """Per-frame report columns of a prediction's uncertainty ({} for models without it)."""
    if pred.covariance is None or pred.confidence is None:
        return {}
    variances = np.diagonal(pred.covariance, axis1=1, axis2=2)
    return {
        "sigma_position_m": np.sqrt(variances[:, :3].mean(axis=1)),
        "sigma_rotation_deg": np.degrees(np.sqrt(variances[:, 3:].mean(axis=1))),
        "confidence": pred.confidence,
    }


def non_finite_frames(pred: Prediction) -> list[int]:
    """Batch indices whose pose (or covariance, confidence) is not finite."""
    ok = np.isfinite(pred.position).all(axis=1) & np.isfinite(pred.orientation_wxyz).all(axis=1)
    if pred.covariance is not None:
        ok &= np.isfinite(pred.covariance).all(axis=(1, 2))
    if pred.confidence is not None:
        ok &= np.isfinite(pred.confidence)
    return np.flatnonzero(~ok).tolist()
