"""The deployable module: uint8 RGB in, metric pose out (scripted and saved by neuroloc_ros.modelfile).

Input uint8 RGB [H, W, 3] or [B, H, W, 3] of any size; preprocessing inside (short side resized to
the input size, center crop, normalised with the stored image statistics). Output position
(metres, float64, denormalised with the pose statistics), orientation_wxyz (float32, unit,
w >= 0), grid_center (metres, float64: the center of the cell the grid head points into),
grid_index (int64) and, for models trained with a validation split, covariance (6 x 6, float64:
x y z in m^2, rotation about the map axes in rad^2) and confidence (float64 in [0, 1]) per frame
(neuroloc_ros.model.uncertainty); the batch dimension only when the input has one. With `bf16` the network
runs in bfloat16 on channels-last images while the outputs stay as above; `channels_last` alone keeps
float32 and hands the network channels-last images (faster oneDNN convolutions on x86).

`pose` is the part after the preprocessing (normalised images in, the same outputs with the batch
dimension): the ONNX export for pipelines that preprocess themselves starts there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.model.grid import GridCells
from neuroloc_ros.model.network import NeuroLocNet
from neuroloc_ros.model.preprocess import preprocess
from neuroloc_ros.model.rotation import rotation_to_quat
from neuroloc_ros.model.uncertainty import PoseUncertainty, frame_signals


class ExportedNeuroLoc(nn.Module):
    """uint8 RGB in, metric pose out: the module that is scripted and saved."""

    if TYPE_CHECKING:  # buffers, for type checkers only: TorchScript cannot read PEP 563 class annotations
        image_mean: Tensor
        image_std: Tensor
        pose_mean: Tensor
        pose_std: Tensor

    def __init__(
        self,
        net: NeuroLocNet,
        *,
        input_size: int,
        image_mean: Sequence[float],
        image_std: Sequence[float],
        pose_mean: Sequence[float],
        pose_std: Sequence[float],
        grid: GridSpec,
        bf16: bool,
        uncertainty: dict[str, list[float]] | None = None,
        channels_last: bool = False,
    ) -> None:
        super().__init__()
        self.net = net
        self.input_size = input_size
        self.bf16 = bf16
        self.channels_last = channels_last or bf16
        self.register_buffer("image_mean", torch.tensor(list(image_mean), dtype=torch.float32))
        self.register_buffer("image_std", torch.tensor(list(image_std), dtype=torch.float32))
        self.register_buffer("pose_mean", torch.tensor(list(pose_mean), dtype=torch.float64))
        self.register_buffer("pose_std", torch.tensor(list(pose_std), dtype=torch.float64))
        self.grid = GridCells(grid)
        self.has_uncertainty = uncertainty is not None
        dim = net.position.in_features
        self.uncertainty = PoseUncertainty(dim, uncertainty or {"coefficients": [1.0] * 4, "tau": [1.0, 1.0]})

    def forward(self, rgb: Tensor) -> dict[str, Tensor]:
        """uint8 (H, W, 3) or (B, H, W, 3) -> position, orientation_wxyz, grid_center, grid_index."""
        batched = rgb.dim() == 4
        if rgb.dim() not in (3, 4) or rgb.shape[-1] != 3 or rgb.dtype != torch.uint8:
            raise ValueError("expected uint8 RGB of shape [H, W, 3] or [B, H, W, 3]")
        images = rgb if batched else rgb.unsqueeze(0)
        result = self.pose(preprocess(images, self.input_size, self.image_mean, self.image_std))
        if not batched:
            result = {k: v.squeeze(0) for k, v in result.items()}
        return result

    def pose(self, x: Tensor) -> dict[str, Tensor]:
        """Normalised float32 images (B, 3, S, S) -> the outputs of `forward`, with the batch dimension."""
        if self.bf16:
            x = x.to(torch.bfloat16)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        features = self.net.features(x)
        out = self.net.heads(features)
        metric = self.pose_std.dtype  # float64; float32 in the ONNX file for TensorRT
        position = out["position"].to(metric) * self.pose_std + self.pose_mean
        grid_index, grid_center = self.grid(out["grid"].to(metric) * self.pose_std + self.pose_mean)
        result = {
            "position": position,
            "orientation_wxyz": rotation_to_quat(out["rotation"].float(), self.net.rotation_kind),
            "grid_center": grid_center,
            "grid_index": grid_index,
        }
        if self.has_uncertainty:
            masked = self.net.masked_heads(features, self.uncertainty.masks)
            signals = frame_signals(out, masked, self.net.rotation_kind, self.pose_std)
            covariance, confidence = self.uncertainty(signals)
            result["covariance"] = covariance
            result["confidence"] = confidence
        return result

    @torch.jit.export
    def set_online_memory(self, enabled: bool) -> None:
        """Keep writing the Hebbian storage at inference (no effect on variants without one)."""
        self.net.online_memory = enabled
