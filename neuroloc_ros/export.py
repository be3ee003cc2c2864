"""Export of a NeuroLoc model with its metadata, and the `export` / `info` commands.

The saved module is neuroloc_ros.model.exported.ExportedNeuroLoc (uint8 RGB in, metric pose out);
its metadata travels as JSON in the TorchScript extra file `metadata.json`. `neuroloc export`
freezes it for inference (neuroloc_ros.freezing); `--format onnx` writes an ONNX file instead
(neuroloc_ros.onnx_export), `--precision int8` a quantized one (neuroloc_ros.quantize).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros import __version__
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.model.config import BACKBONES, VARIANTS, ModelConfig

if TYPE_CHECKING:  # torch is imported where it is used, so `neuroloc --help` and `info` stay quick
    import numpy as np
    from torch import nn

    from neuroloc_ros.checkpoint import Checkpoint, PoseStats
    from neuroloc_ros.gridspec import GridSpec
    from neuroloc_ros.model.exported import ExportedNeuroLoc
    from neuroloc_ros.model.network import NeuroLocNet

FORMAT = "neuroloc_ros/torchscript/1"
METADATA_FILE = "metadata.json"
PRECISIONS = ("fp32", "bf16", "int8")
FILE_FORMATS = ("torchscript", "onnx")
ONNX_INPUTS = ("uint8-rgb", "nchw-float")
UNTRAINED_BOX = ((-5.3, -5.3, -1.3), (4.7, 4.7, 0.7))
"""10 x 10 x 2 m about the origin, shifted by 0.3 m so that no boundary of its 40 cells (5 x 8 x 1) passes
through the origin, where an untrained network's positions fall (a boundary there would make the
grid index flip with rounding)."""


@dataclass(frozen=True)
class ExportOptions:
    """How the file is written; the defaults are the Python API's (an unfrozen TorchScript file).

    `neuroloc export` freezes by default (`cli_options`). `online_memory` keeps a frozen file's
    Hebbian storage writable (an unfrozen file's always is). `calibration` holds the uint8 RGB
    training images an int8 file is calibrated on, `calibration_source` what the metadata says of
    them.
    """

    file_format: str = "torchscript"
    frozen: bool = False
    online_memory: bool = False
    onnx_input: str = "uint8-rgb"
    calibration: list[np.ndarray] | None = None
    calibration_source: dict[str, Any] | None = None


def weights_sha256(module: nn.Module) -> str:
    """sha256 over the state dict (names in order and raw tensor bytes)."""
    from neuroloc_ros.freezing import tensors_sha256

    return tensors_sha256(sorted(module.state_dict().items()))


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
    net.eval()  # int8 starts from the float32 module (neuroloc_ros.quantize)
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


def write_atomically(out: Path, save: Callable[[Path], None]) -> Path:
    """Call save(tmp) on a temporary file beside `out`, then rename it to `out` (never half a file)."""
    out = Path(out)
    if out.is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as handle:
        tmp = Path(handle.name)
    try:
        save(tmp)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def _write(
    module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path, options: ExportOptions | None = None
) -> Path:
    """Write `module` with `metadata` in the format and form that `options` ask for."""
    options = options or ExportOptions()
    if options.file_format == "onnx":
        from neuroloc_ros.onnx_export import write_onnx

        return write_onnx(module, metadata, out, options)
    if metadata.get("precision") == "int8":
        raise NeuroLocError("precision int8 is written as an ONNX file (--format onnx)")
    return write_torchscript(module, metadata, out, options)


def write_torchscript(
    module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path, options: ExportOptions
) -> Path:
    """The TorchScript file, frozen or not; the metadata says which and whether it can write its storage."""
    import torch

    if Path(out).is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    if options.frozen:
        from neuroloc_ros.freezing import freeze_for_inference, frozen_weights_sha256

        scripted = freeze_for_inference(module, online_memory=options.online_memory)
        sha = frozen_weights_sha256(scripted)
    else:
        scripted = torch.jit.script(module)
        sha = weights_sha256(module.net)
    metadata = {**metadata, "format": FORMAT, "package_version": __version__}
    metadata["frozen"] = options.frozen
    metadata["online_memory"] = options.online_memory or not options.frozen
    metadata["weights_sha256"] = sha
    extra = {METADATA_FILE: json.dumps(metadata, indent=2)}
    return write_atomically(out, lambda tmp: torch.jit.save(scripted, str(tmp), _extra_files=extra))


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
) -> Path:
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
        "camera": dataset.get("camera"),
        "validation": validation,
        "uncertainty": uncertainty,
    }
    return _write(module, metadata, out, options)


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
) -> Path:
    """Write a model file with random weights (pose stats mean 0 / std 1), for tests and benches.

    `uncertainty`: a calibration (coefficients and tau) to export the uncertainty outputs with.
    """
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
        validation=None,
        options=options,
        uncertainty=uncertainty,
    )


def is_onnx_path(path: Path) -> bool:
    """Whether a model file is ONNX (by its suffix, `.onnx`) rather than TorchScript."""
    return Path(path).suffix.lower() == ".onnx"


def read_metadata(path: Path) -> dict[str, Any]:
    """The metadata of an exported file (read from the archive, without loading the model)."""
    path = Path(path)
    if path.is_dir():
        raise NeuroLocError(f"{path}: is a directory, not a model file")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such model file")
    if is_onnx_path(path):
        from neuroloc_ros.onnx_export import read_onnx_metadata

        return read_onnx_metadata(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith(f"/extra/{METADATA_FILE}")]
            if not names:
                raise NeuroLocError(
                    f"{path}: not a NeuroLoc model (TorchScript file without {METADATA_FILE})"
                )
            metadata = json.loads(archive.read(names[0]))
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise NeuroLocError(f"{path}: not a TorchScript file (corrupt or truncated: {exc})") from None
    except (ValueError, zipfile.LargeZipFile) as exc:
        raise NeuroLocError(f"{path}: unreadable metadata ({exc})") from None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise NeuroLocError(f"{path}: not a NeuroLoc model (metadata format is not {FORMAT!r})")
    return metadata


def cli_options(args: argparse.Namespace) -> ExportOptions:
    """The ExportOptions of `neuroloc export`'s flags (frozen by default); a bad combination is one line."""
    file_format = args.format or ("onnx" if is_onnx_path(args.output) else "torchscript")
    onnx = file_format == "onnx"
    if args.precision == "int8" and not onnx:
        raise NeuroLocError("export: --precision int8 writes an ONNX file (-o FILE.onnx or --format onnx)")
    if args.precision == "bf16" and onnx:
        raise NeuroLocError("export: an ONNX file is fp32 or int8; bf16 is for TorchScript files")
    if args.online_memory and onnx:
        raise NeuroLocError("export: --online-memory needs a TorchScript file (ONNX storage is fixed)")
    if args.unfrozen and (onnx or args.online_memory):
        raise NeuroLocError("export: --unfrozen is a TorchScript file that keeps its storage writable anyway")
    if args.onnx_input is not None and not onnx:
        raise NeuroLocError("export: --onnx-input is for ONNX files (--format onnx or -o FILE.onnx)")
    if (args.calibration is not None) != (args.precision == "int8"):
        raise NeuroLocError(
            "export: --precision int8 needs --calibration FORMAT ROOT (training images to calibrate on)"
            if args.calibration is None
            else "export: --calibration is for --precision int8"
        )
    images, source = None, None
    if args.calibration is not None:
        from neuroloc_ros.quantize import calibration_images

        images, source = calibration_images(*args.calibration, frames=args.calibration_frames)
    return ExportOptions(
        file_format=file_format,
        frozen=not args.unfrozen,
        online_memory=args.online_memory,
        onnx_input=args.onnx_input or ONNX_INPUTS[0],
        calibration=images,
        calibration_source=source,
    )


def _cmd_export(args: argparse.Namespace) -> int:
    if args.untrained == (args.checkpoint is not None):
        raise NeuroLocError("export: give either CHECKPOINT or --untrained")
    options = cli_options(args)
    if args.untrained:
        out = export_untrained(
            args.output,
            variant=args.variant,
            backbone=args.backbone,
            feat_dim=args.feat_dim,
            input_size=args.input_size,
            precision=args.precision,
            seed=args.seed,
            options=options,
        )
    else:
        from neuroloc_ros.checkpoint import load_checkpoint

        ckpt = load_checkpoint(args.checkpoint)
        if args.camera_from is not None:
            from dataclasses import replace

            from neuroloc_ros.data import open_dataset

            camera = open_dataset(args.camera_from[0], args.camera_from[1]).camera()
            if camera is None:
                raise NeuroLocError(
                    f"{args.camera_from[1]}: the {args.camera_from[0]} dataset records no intrinsics"
                )
            ckpt = replace(ckpt, dataset={**ckpt.dataset, "camera": camera.to_dict()})
        out = export_checkpoint(
            ckpt, args.output, args.precision, source=str(args.checkpoint), options=options
        )
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    print(json.dumps(read_metadata(args.model), indent=2))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc export` and `neuroloc info`."""
    defaults = ModelConfig()
    p = subparsers.add_parser(
        "export",
        help="write a self-contained model file (TorchScript, frozen; or ONNX)",
        description="Export CHECKPOINT (or, with --untrained, random weights) as one model file: "
        "TorchScript frozen for inference (the default), or ONNX (--format onnx, or -o FILE.onnx).",
    )
    p.add_argument("checkpoint", nargs="?", type=Path, metavar="CHECKPOINT", help="training checkpoint")
    p.add_argument("-o", "--output", type=Path, required=True, help="output file (.pt; .onnx for ONNX)")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="bf16: bfloat16, channels-last (TorchScript); int8: quantized ONNX, needs --calibration",
    )
    p.add_argument("--format", choices=FILE_FORMATS, help="default: onnx for -o *.onnx, else torchscript")
    p.add_argument(
        "--onnx-input",
        choices=ONNX_INPUTS,
        help="ONNX input: uint8-rgb (default; [B, H, W, 3], preprocessing inside) or nchw-float "
        "([B, 3, S, S], normalised, for TensorRT pipelines that preprocess themselves)",
    )
    p.add_argument(
        "--online-memory",
        action="store_true",
        help="keep set_online_memory and a writable Hebbian storage in the frozen file",
    )
    p.add_argument(
        "--unfrozen",
        action="store_true",
        help="TorchScript as before freezing was the default (the modules, their weights and `net`)",
    )
    p.add_argument(
        "--calibration", nargs=2, metavar=("FORMAT", "ROOT"), help="int8: training set to calibrate on"
    )
    p.add_argument(
        "--calibration-frames",
        type=int,
        default=128,
        metavar="N",
        help="training frames to calibrate on, spread over the split (%(default)s)",
    )
    p.add_argument(
        "--camera-from",
        nargs=2,
        metavar=("FORMAT", "ROOT"),
        help="record this dataset's camera (for checkpoints trained before training recorded it)",
    )
    p.add_argument("--untrained", action="store_true", help="random weights (tests, benchmarks)")
    p.add_argument("--variant", choices=VARIANTS, default=defaults.variant, help="with --untrained")
    p.add_argument("--backbone", choices=BACKBONES, default=defaults.backbone, help="with --untrained")
    p.add_argument("--feat-dim", type=int, default=defaults.feat_dim, help="with --untrained: D")
    p.add_argument("--input-size", type=int, default=defaults.input_size, help="with --untrained: S")
    p.add_argument("--seed", type=int, default=0, help="with --untrained")
    p.set_defaults(func=_cmd_export)
    q = subparsers.add_parser("info", help="print an exported model's metadata as JSON")
    q.add_argument("model", type=Path, metavar="MODEL", help="exported .pt or .onnx file")
    q.set_defaults(func=_cmd_info)
