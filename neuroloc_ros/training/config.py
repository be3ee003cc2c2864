"""Training configuration: the paper's settings as defaults, YAML files and command-line overrides.

Paper defaults (NeuroLoc, "Implementation Details"): Adam, lr 3e-5, batch 128, dropout 0.5, loss
weights initialised alpha = 0, beta = -3, gamma = 0, 40 grid cells, short edge resized to 256 and a
256 crop (random for training, centre for evaluation; the crop size is model.input_size and the
short edge is always resized to it, as the exported model does), colour jitter 0.7/0.7/0.7/0.5 on RobotCar.
"The weight attenuation rate is 5e-3" is read as Adam's weight decay (applied to the network, not
to the three loss weights, which decay would pull towards 0). "The training batch is 1200" is read
as 1200 epochs.

Our defaults differ from the paper's in three places, each documented in docs/deviations/: model
selection on a held-out tail of the training sequences (`validation: tail:0.1`, never the test
split unless asked), the continuous 6-D rotation target (`model.rotation: r6d`), and the
well-conditioned Hebbian storage. `config/paper.yaml` sets everything the paper sets.

A YAML file holds any subset of the keys of `TrainConfig`, the network's under `model:`; overrides
use dotted keys (`model.feat_dim=256`). Every resolved config is written beside its checkpoints.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model.config import IMAGENET_MEAN, IMAGENET_STD, ModelConfig
from neuroloc_ros.training.schedule import SCHEDULES

ROBOTCAR_JITTER = (0.7, 0.7, 0.7, 0.5)
NO_JITTER = (0.0, 0.0, 0.0, 0.0)
VALIDATION_CHOICES = "'test', 'none' or 'tail:F' with 0 < F < 1"
PRECISIONS = ("fp32", "bf16")
POSITION_SCALES = ("axis", "isotropic")
TRAIN_CROPS = ("random", "center")
CONFIG_NAME = "config.yaml"


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on besides the dataset.

    color_jitter: brightness, contrast, saturation, hue; None means the paper's values on
    RobotCar and none elsewhere (`resolved` fills it in).
    validation: the frames for "best" selection and the covariance stored in the checkpoint:
    'tail:F' (the default: the last fraction F of each training sequence, held out from training),
    'test' (the dataset's test split, as AtLoc/MapNet do: then best.pt is chosen on test frames and
    flatters every number measured on them) or 'none'.
    uncertainty: fit the per-frame uncertainty calibration on the validation frames (experimental:
    the exported file then outputs a covariance and a confidence per frame; docs/uncertainty.md
    says how well they rank frames, which is not well yet).
    train_crop: 'random' (the paper's: a random crop of the resized image) or 'center' (the crop
    the exported model takes). An off-centre crop looks like a turned camera with the same label,
    so random crops blur rotation and position by up to atan(crop offset / focal length).
    position_scale: 'axis' (AtLoc's per-axis deviations) or 'isotropic' (one deviation for all
    three axes) to normalise position targets.
    precision: 'fp32', or 'bf16' (autocast + channels-last; Hebbian storage and loss in float32).
    schedule: 'constant' (the paper's) or 'cosine' decay to 0, each after warmup_epochs of linear
    warm-up.
    num_workers: DataLoader workers; None means 0 when images are cached in memory (then the
    loader only crops) and min(4, CPUs) otherwise.
    cache_images: decode and resize every training image once, up front, and keep it in memory
    when the cache fits within cache_limit_mb.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    backbone_weights: str | None = None
    epochs: int = 1200
    batch_size: int = 128
    lr: float = 3e-5
    weight_decay: float = 5e-3
    loss_alpha: float = 0.0
    loss_beta: float = -3.0
    loss_gamma: float = 0.0
    grid_cells: int = 40
    grid_margin: float = 0.05
    color_jitter: tuple[float, float, float, float] | None = None
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    seed: int = 0
    num_workers: int | None = None
    cache_images: bool = True
    cache_limit_mb: int = 4096
    checkpoint_every: int = 10
    validate_every: int = 5
    validation: str = "tail:0.1"
    device: str = "auto"
    precision: str = "fp32"
    uncertainty: bool = False
    position_scale: str = "axis"
    train_crop: str = "random"
    schedule: str = "constant"
    warmup_epochs: float = 0.0

    def __post_init__(self) -> None:
        positive = ("epochs", "batch_size", "grid_cells", "checkpoint_every", "validate_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise NeuroLocError(f"train config: {name} = {getattr(self, name)} must be at least 1")
        if not self.lr > 0:
            raise NeuroLocError(f"train config: lr = {self.lr} must be positive")
        if self.color_jitter is not None and (
            len(self.color_jitter) != 4 or min(self.color_jitter) < 0 or self.color_jitter[3] > 0.5
        ):
            raise NeuroLocError(
                f"train config: color_jitter {self.color_jitter} needs 4 values >= 0, hue <= 0.5"
            )
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            raise NeuroLocError("train config: image_mean and image_std need 3 values, std > 0")
        validation_fraction(self.validation)
        choices = {
            "precision": PRECISIONS,
            "position_scale": POSITION_SCALES,
            "train_crop": TRAIN_CROPS,
            "schedule": SCHEDULES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise NeuroLocError(
                    f"train config: {name} {getattr(self, name)!r} is not one of {', '.join(allowed)}"
                )
        if not 0.0 <= self.warmup_epochs < self.epochs:
            raise NeuroLocError(
                f"train config: warmup_epochs = {self.warmup_epochs} must be in [0, epochs = {self.epochs})"
            )

    def resolved(self, dataset_format: str) -> TrainConfig:
        """A copy with the dataset-dependent defaults filled in."""
        jitter = self.color_jitter
        if jitter is None:
            jitter = ROBOTCAR_JITTER if dataset_format == "robotcar" else NO_JITTER
        return dataclasses.replace(self, color_jitter=jitter)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists), the YAML layout."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["model"] = self.model.to_dict()
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "train config") -> TrainConfig:
        """Validate and build; unknown keys and wrongly typed values raise NeuroLocError."""
        if not isinstance(d, dict):
            raise NeuroLocError(f"{source}: expected a mapping, got {type(d).__name__}")
        unknown = sorted(set(d) - set(_FIELD_TYPES) - {"model"})
        if unknown:
            raise NeuroLocError(f"{source}: unknown keys {', '.join(unknown)}")
        values: dict[str, Any] = {k: _coerce(source, k, v) for k, v in d.items() if k != "model"}
        values["model"] = ModelConfig.from_dict(d.get("model") or {})
        return cls(**values)


# The type of every field but `model`: (scalar type, optional, tuple length or 0).
_FIELD_TYPES: dict[str, tuple[type, bool, int]] = {
    "backbone_weights": (str, True, 0),
    "epochs": (int, False, 0),
    "batch_size": (int, False, 0),
    "lr": (float, False, 0),
    "weight_decay": (float, False, 0),
    "loss_alpha": (float, False, 0),
    "loss_beta": (float, False, 0),
    "loss_gamma": (float, False, 0),
    "grid_cells": (int, False, 0),
    "grid_margin": (float, False, 0),
    "color_jitter": (float, True, 4),
    "image_mean": (float, False, 3),
    "image_std": (float, False, 3),
    "seed": (int, False, 0),
    "num_workers": (int, True, 0),
    "cache_images": (bool, False, 0),
    "cache_limit_mb": (int, False, 0),
    "checkpoint_every": (int, False, 0),
    "validate_every": (int, False, 0),
    "validation": (str, False, 0),
    "device": (str, False, 0),
    "precision": (str, False, 0),
    "uncertainty": (bool, False, 0),
    "position_scale": (str, False, 0),
    "train_crop": (str, False, 0),
    "schedule": (str, False, 0),
    "warmup_epochs": (float, False, 0),
}


def _coerce(source: str, name: str, value: Any) -> Any:
    """Check one value against its field type; ints pass for floats, bools only for bools."""
    kind, optional, length = _FIELD_TYPES[name]
    if value is None and optional:
        return None
    items = value if length else [value]
    if length and (not isinstance(value, list | tuple) or len(value) != length):
        raise NeuroLocError(f"{source}: {name} = {value!r} should be a list of {length} numbers")
    out = []
    for item in items:
        ok = isinstance(item, bool) if kind is bool else isinstance(item, kind) and not isinstance(item, bool)
        if kind is float and isinstance(item, int) and not isinstance(item, bool):
            ok = True
        if not ok:
            raise NeuroLocError(f"{source}: {name} = {value!r} should be {kind.__name__}")
        out.append(kind(item))
    return tuple(out) if length else out[0]


def validation_fraction(validation: str) -> float | None:
    """The held-out tail fraction of 'tail:F', None for 'test' and 'none'."""
    if validation in ("test", "none"):
        return None
    if validation.startswith("tail:"):
        try:
            fraction = float(validation[5:])
        except ValueError:
            fraction = -1.0
        if 0.0 < fraction < 1.0:
            return fraction
    raise NeuroLocError(f"train config: validation {validation!r} is not {VALIDATION_CHOICES}")


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from a file; unreadable or malformed files name the file and line."""
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise NeuroLocError(f"{path}: cannot read config ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise NeuroLocError(f"{path}: not a text file (a YAML config is expected)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        raise NeuroLocError(f"{path}{where}: malformed YAML ({getattr(exc, 'problem', exc)})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise NeuroLocError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    return data


def apply_override(d: dict[str, Any], key: str, value: Any) -> None:
    """Set dotted `key` (e.g. model.feat_dim) in the nested dict `d`."""
    *parents, leaf = key.split(".")
    node = d
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise NeuroLocError(f"config override {key}: {part} is not a mapping")
        node = child
    node[leaf] = value


def parse_assignment(text: str) -> tuple[str, Any]:
    """`key=value` from the command line, the value read as YAML (numbers, lists, null)."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise NeuroLocError(f"config override {text!r}: expected KEY=VALUE")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise NeuroLocError(f"config override {text!r}: the value is not valid YAML") from None
    if isinstance(value, str):  # YAML 1.1 reads 5e-4 (no dot) as a string; a number is meant
        with contextlib.suppress(ValueError):
            value = float(value)
    return key.strip(), value


def load_config(path: Path | None, overrides: dict[str, Any]) -> TrainConfig:
    """Defaults, then the YAML file (if any), then dotted-key overrides."""
    d = TrainConfig().to_dict()
    if path is not None:
        for key, value in read_yaml(path).items():
            if key == "model" and isinstance(value, dict):
                d["model"].update(value)
            else:
                d[key] = value
    for key, value in overrides.items():
        apply_override(d, key, value)
    return TrainConfig.from_dict(d, source=str(path) if path is not None else "train config")


def write_config(cfg: TrainConfig, out_dir: Path) -> Path:
    """Write the resolved config as out_dir/config.yaml (loadable with --config)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / CONFIG_NAME
    path.write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    return path
