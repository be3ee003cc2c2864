"""The network's configuration: one dataclass that travels inside checkpoints and exported files."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from neuroloc_ros.errors import NeuroLocError

VARIANTS = ("posenet", "base", "hebbian", "neuroloc")
BACKBONES = ("resnet18", "resnet34", "resnet50")
ROTATIONS = ("logq", "r6d")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
"""The RGB mean / std (0..1) images are normalised with unless a checkpoint records its own."""


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of NeuroLocNet.

    variant: `posenet` (encoder + heads), `base` (+ single-head attention, NeuroLoc-Base),
    `hebbian` (base + Hebbian storage), `neuroloc` (Hebbian + multi-head direction attention).
    feat_dim (D) must be divisible by `direction_bins` (the attention width is D / direction_bins).
    eta_max bounds the Hebbian attenuation: eta = eta_max * sigmoid(raw), so 0 < eta < eta_max <= 1
    (the storage stays bounded for every eta up to 1, docs/deviations/hebbian.md).
    rotation: the rotation target, `r6d` (continuous 6-D, the default) or `logq` (the paper's
    log-quaternion), docs/deviations/rotation.md.
    """

    variant: str = "neuroloc"
    backbone: str = "resnet34"
    feat_dim: int = 2048
    input_size: int = 256
    dropout: float = 0.5
    heads: int = 2
    direction_bins: int = 8
    eta_max: float = 0.1
    rotation: str = "r6d"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise NeuroLocError(f"model config: variant {self.variant!r} is not one of {', '.join(VARIANTS)}")
        if self.backbone not in BACKBONES:
            raise NeuroLocError(
                f"model config: backbone {self.backbone!r} is not one of {', '.join(BACKBONES)}"
            )
        if self.direction_bins < 1 or self.feat_dim < 1 or self.feat_dim % self.direction_bins:
            raise NeuroLocError(
                f"model config: feat_dim {self.feat_dim} must be a positive multiple of "
                f"direction_bins {self.direction_bins}"
            )
        if self.input_size < 32:
            raise NeuroLocError(f"model config: input_size {self.input_size} is below 32 pixels")
        if not 0.0 <= self.dropout < 1.0:
            raise NeuroLocError(f"model config: dropout {self.dropout} is not in [0, 1)")
        if self.heads < 1:
            raise NeuroLocError(f"model config: heads {self.heads} must be at least 1")
        if not 0.0 < self.eta_max <= 1.0:
            raise NeuroLocError(f"model config: eta_max {self.eta_max} must be in (0, 1]")
        if self.rotation not in ROTATIONS:
            raise NeuroLocError(
                f"model config: rotation {self.rotation!r} is not one of {', '.join(ROTATIONS)}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Validate and build; unknown keys or bad values raise NeuroLocError."""
        if not isinstance(d, dict):
            raise NeuroLocError(f"model config: expected a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise NeuroLocError(f"model config: unknown keys {', '.join(unknown)}")
        try:
            typed = {k: _coerce(k, v, getattr(cls, k)) for k, v in d.items()}
        except (TypeError, ValueError) as exc:
            raise NeuroLocError(f"model config: {exc}") from None
        return cls(**typed)


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Cast a value to the type of the field's default; ints pass for floats, bools never for numbers."""
    accepted = (int, float) if isinstance(default, float) else (type(default),)
    if isinstance(value, bool) or not isinstance(value, accepted):
        raise TypeError(f"{name} = {value!r} should be {type(default).__name__}")
    return type(default)(value)
