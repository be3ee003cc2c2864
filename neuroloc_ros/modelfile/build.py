"""From a network, a training checkpoint or an unfrozen model file to a model file.

The saved module is neuroloc_ros.model.exported.ExportedNeuroLoc (uint8 RGB in, metric pose out);
`write_model` hands it with its metadata to the writer of the format that ExportOptions ask for:
TorchScript, unfrozen or frozen (neuroloc_ros.modelfile.torchscript), or ONNX, fp32 or int8
(neuroloc_ros.modelfile.onnx_file). `weights_of` also reads an unfrozen TorchScript model file
back into the checkpoint it was exported from (its metadata and its network's weights), so a
shipped model can be written in another form without its training checkpoint. torch is imported
where it is used.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.model.config import ModelConfig
from neuroloc_ros.modelfile.contract import INPUT_SIZES, PRECISIONS, ExportOptions, check_free_space

if TYPE_CHECKING:
    from msg_adapters.camera import PinholeCamera
    from neuroloc_ros.checkpoint import Checkpoint, PoseStats
    from neuroloc_ros.gridspec import GridSpec
    from neuroloc_ros.model.exported import ExportedNeuroLoc
    from neuroloc_ros.model.network import NeuroLocNet

__all__ = [
    "UNTRAINED_BOX",
    "build_exported",
    "export_checkpoint",
    "export_untrained",
    "untrained_grid",
    "weights_of",
    "write_model",
]

UNTRAINED_BOX = ((-5.3, -5.3, -1.3), (4.7, 4.7, 0.7))
"""10 x 10 x 2 m about the origin, shifted by 0.3 m so that no boundary of its 40 cells (5 x 8 x 1) passes
through the origin, where an untrained network's positions fall (a boundary there would make the
grid index flip with rounding)."""


def build_exported(
    net: NeuroLocNet,
    cfg: ModelConfig,
    *,
    normalization: dict[str, list[float]],
    pose_stats: PoseStats,
    grid: GridSpec,
    precision: str = "fp32",
    uncertainty: dict[str, list[float]] | None = None,
) -> ExportedNeuroLoc:
    """Wrap an eager network (put into eval mode; cast for bf16) for scripting."""
    import torch

    from neuroloc_ros.model.exported import ExportedNeuroLoc

    if precision not in PRECISIONS:
        raise NeuroLocError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    net.eval()  # int8 starts from the float32 module (neuroloc_ros.modelfile.int8)
    if precision == "bf16":
        net = net.to(dtype=torch.bfloat16, memory_format=torch.channels_last)
        if net.hebbian is not None:
            net.hebbian.float()  # the storage computes in float32 (neuroloc_ros.model.hebbian)
    return ExportedNeuroLoc(
        net,
        input_size=cfg.input_size,
        image_mean=normalization["mean"],
        image_std=normalization["std"],
        pose_mean=pose_stats.mean,
        pose_std=pose_stats.std,
        grid=grid,
        bf16=precision == "bf16",
        uncertainty=uncertainty,
    )


def write_model(
    module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path, options: ExportOptions | None = None
) -> Path:
    """Write `module` with `metadata` in the format and form that `options` ask for."""
    options = options or ExportOptions()
    if options.file_format == "onnx":
        from neuroloc_ros.modelfile.onnx_file import write_onnx

        return write_onnx(module, metadata, out, options)
    if metadata.get("precision") == "int8":
        raise NeuroLocError("precision int8 is written as an ONNX file (--format onnx)")
    from neuroloc_ros.modelfile.torchscript import write_torchscript

    return write_torchscript(module, metadata, out, options)


def _export(
    net: NeuroLocNet,
    cfg: ModelConfig,
    out: Path,
    *,
    precision: str,
    normalization: dict[str, list[float]],
    pose_stats: PoseStats,
    grid: GridSpec,
    dataset: dict[str, Any],
    validation: dict[str, Any] | None,
    uncertainty: dict[str, list[float]] | None = None,
    options: ExportOptions | None = None,
    camera: dict[str, float] | None = None,
) -> Path:
    """Write the model file of an eager network with what its metadata records.

    `camera`: the training camera, when the dataset's record has none (an untrained export's).
    A disk without room for the weights is refused before anything is written (torch.jit.save
    aborts the process on a full disk, leaving its temporary file behind).
    """
    module = build_exported(
        net,
        cfg,
        normalization=normalization,
        pose_stats=pose_stats,
        grid=grid,
        precision=precision,
        uncertainty=uncertainty,
    )
    metadata = {
        "variant": cfg.variant,
        "backbone": cfg.backbone,
        "feat_dim": cfg.feat_dim,
        "input_size": cfg.input_size,
        "precision": precision,
        "trained": bool(dataset),
        "model_config": cfg.to_dict(),
        "normalization": normalization,
        "pose_stats": pose_stats.to_dict(),
        "grid": grid.to_dict(),
        "dataset": dataset,
        "camera": dataset.get("camera") or camera,
        "validation": validation,
        "uncertainty": uncertainty,
    }
    weights = sum(t.numel() * t.element_size() for t in module.state_dict().values())
    check_free_space(Path(out), weights)
    return write_model(module, metadata, out, options)


def export_checkpoint(
    ckpt: Checkpoint,
    out: Path,
    precision: str = "fp32",
    *,
    source: str = "checkpoint",
    options: ExportOptions | None = None,
) -> Path:
    """Write the model file of a trained checkpoint; `source` names it in error messages."""
    from neuroloc_ros.gridspec import GridSpec
    from neuroloc_ros.model.network import build_model

    cfg = ModelConfig.from_dict(ckpt.model_config)
    net = build_model(cfg)
    try:
        net.load_state_dict(ckpt.state_dict)
    except RuntimeError as exc:
        raise NeuroLocError(
            f"{source}: weights do not fit a {cfg.variant}/{cfg.backbone} model ({first_line(exc)})"
        ) from None
    return _export(
        net,
        cfg,
        out,
        precision=precision,
        normalization=ckpt.normalization,
        pose_stats=ckpt.pose_stats,
        grid=GridSpec.from_dict(ckpt.grid),
        dataset=ckpt.dataset,
        validation=ckpt.validation,
        uncertainty=ckpt.uncertainty,
        options=options,
    )


def weights_of(path: Path) -> Checkpoint:
    """The checkpoint at `path`, or the one an unfrozen TorchScript model file was exported from.

    A model file gives its metadata (config, statistics, grid, dataset, camera, validation,
    uncertainty) and its network's weights in float32 (a bf16 file's are widened, exactly); it has
    no training state. A frozen file's weights are graph constants: refused in one line, as is
    anything that is neither.
    """
    import torch

    from neuroloc_ros.checkpoint import Checkpoint, PoseStats, is_torchscript, load_checkpoint
    from neuroloc_ros.modelfile.reader import read_metadata
    from neuroloc_ros.modelfile.torchscript import load_torchscript

    path = Path(path)
    if not is_torchscript(path):
        return load_checkpoint(path)
    metadata = read_metadata(path)
    if metadata.get("frozen"):
        raise NeuroLocError(
            f"{path}: a frozen model file, whose weights are graph constants: export from its "
            "checkpoint or from an unfrozen file"
        )
    module = load_torchscript(path, metadata, torch.device("cpu"))
    state = {
        name: value.float() if value.is_floating_point() else value
        for name, value in module.net.state_dict().items()
    }
    dataset = dict(metadata.get("dataset") or {})
    if metadata.get("camera") is not None:
        dataset["camera"] = metadata["camera"]
    return Checkpoint(
        model_config=dict(metadata["model_config"]),
        state_dict=state,
        pose_stats=PoseStats.from_dict(metadata["pose_stats"]),
        grid=dict(metadata["grid"]),
        normalization=dict(metadata["normalization"]),
        dataset=dataset,
        validation=metadata.get("validation"),
        uncertainty=metadata.get("uncertainty"),
    )


def untrained_grid() -> GridSpec:
    """A 10 x 10 x 2 m box around the origin in 40 cells, for models without a dataset."""
    from neuroloc_ros.gridspec import GridSpec

    return GridSpec.from_positions(UNTRAINED_BOX, cells=40, margin=0.0)


def export_untrained(
    out: Path,
    *,
    variant: str = "neuroloc",
    backbone: str = "resnet34",
    feat_dim: int = 2048,
    input_size: int = 256,
    precision: str = "fp32",
    seed: int = 0,
    options: ExportOptions | None = None,
    uncertainty: dict[str, list[float]] | None = None,
    camera: PinholeCamera | None = None,
) -> Path:
    """Write a model file with random weights (pose stats mean 0 / std 1), for tests and benches.

    `uncertainty`: a calibration (coefficients and tau) to export the uncertainty outputs with;
    `camera`: the training camera to record (`--camera-from`). `input_size` within INPUT_SIZES,
    what every loader accepts.
    """
    low, high = INPUT_SIZES
    if isinstance(input_size, bool) or not isinstance(input_size, int) or not low <= input_size <= high:
        raise NeuroLocError(
            f"{out}: input size {input_size} is outside {low}..{high} (what a model file may ask for)"
        )
    import torch

    from neuroloc_ros.checkpoint import PoseStats, default_normalization
    from neuroloc_ros.model.network import build_model

    cfg = ModelConfig(variant=variant, backbone=backbone, feat_dim=feat_dim, input_size=input_size)
    torch.manual_seed(seed)
    net = build_model(cfg)
    return _export(
        net,
        cfg,
        out,
        precision=precision,
        normalization=default_normalization(),
        pose_stats=PoseStats(),
        grid=untrained_grid(),
        dataset={},
        camera=camera.to_dict() if camera is not None else None,
        validation=None,
        options=options,
        uncertainty=uncertainty,
    )
