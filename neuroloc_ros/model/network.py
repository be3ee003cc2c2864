"""NeuroLocNet: encoder -> [Hebbian storage] -> [direction attention] -> dropout -> three heads.

Every variant keeps the three heads (position, rotation, grid center) and is trained with
the same loss, so training, checkpoints and the exported file format are one for all of them:

- posenet:  encoder + heads
- base:     encoder + single-head attention without direction encoding (NeuroLoc-Base, AtLoc-like)
- hebbian:  base + Hebbian storage
- neuroloc: Hebbian storage + multi-head direction attention (the paper's full model)

Outputs are in normalised units: position and grid are (p - mean) / std with the checkpoint's
PoseStats; rotation is the config's rotation target (neuroloc_ros.model.rotation): the raw 6-D
columns for `r6d` (orthonormalised only when turned into a rotation), the log-quaternion for `logq`.

Distributed training: the Hebbian storage M is a buffer that each forward in training mode
replaces (not modifies) with an updated one. The trainer keeps ranks identical by averaging the
floating-point buffers (the storage M, and BatchNorm's running statistics) across
ranks after each optimiser step, fetching them anew each time; all ranks start with M at zero.
DDP's own buffer broadcast would copy rank 0's memory over the others, so DDP is built with
broadcast_buffers=False.
"""

from __future__ import annotations

from pathlib import Path

from torch import Tensor, nn

from neuroloc_ros.model.attention import DirectionAttention
from neuroloc_ros.model.config import ModelConfig
from neuroloc_ros.model.hebbian import HebbianStorage
from neuroloc_ros.model.resnet import ResNetEncoder, load_resnet_weights
from neuroloc_ros.model.rotation import rotation_dim


class NeuroLocNet(nn.Module):
    """The network of one ModelConfig; `online_memory` keeps the storage writing at inference."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.feat_dim
        self.online_memory = False
        self.encoder = ResNetEncoder(cfg.backbone, d)
        self.hebbian = HebbianStorage(d, cfg.eta_max) if cfg.variant in ("hebbian", "neuroloc") else None
        self.attention = None
        if cfg.variant != "posenet":
            full = cfg.variant == "neuroloc"
            heads = cfg.heads if full else 1
            self.attention = DirectionAttention(d, heads, cfg.direction_bins, direction=full)
        self.dropout = nn.Dropout(cfg.dropout)
        self.position = nn.Linear(d, 3)
        self.rotation_kind = cfg.rotation
        self.rotation = nn.Linear(d, rotation_dim(cfg.rotation))
        self.grid = nn.Linear(d, 3)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """Normalised images (B, 3, S, S) -> {"position" (B, 3), "rotation" (B, 3 or 6), "grid" (B, 3)}."""
        return self.heads(self.dropout(self.features(images)))

    def features(self, images: Tensor) -> Tensor:
        """Normalised images (B, 3, S, S) -> the feature (B, D) the heads read (before dropout)."""
        x: Tensor = self.encoder(images)
        if self.hebbian is not None:
            x = self.hebbian(x, self.training or self.online_memory)
        if self.attention is not None:
            x = self.attention(x)
        return x

    def heads(self, x: Tensor) -> dict[str, Tensor]:
        """Features (N, D) -> the three heads' outputs (N, 3 / 3 or 6 / 3)."""
        return {"position": self.position(x), "rotation": self.rotation(x), "grid": self.grid(x)}

    def masked_heads(self, x: Tensor, masks: Tensor) -> dict[str, Tensor]:
        """The heads on features (B, D) under K masks (K, D): outputs (K * B, .), pass-major."""
        return self.heads((x.unsqueeze(0) * masks.to(x.dtype).unsqueeze(1)).flatten(0, 1))


def build_model(cfg: ModelConfig) -> NeuroLocNet:
    """A freshly initialised network (storage M at zero)."""
    return NeuroLocNet(cfg)


def load_backbone_weights(model: NeuroLocNet, file: Path) -> int:
    """Load a torchvision ResNet state dict into the encoder (fc skipped); returns tensors loaded."""
    return load_resnet_weights(model.encoder, Path(file))
