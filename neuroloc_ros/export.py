"""TorchScript export of a NeuroLoc model with its metadata, and the `export` / `info` commands.

The saved module is neuroloc_ros.model.exported.ExportedNeuroLoc (uint8 RGB in, metric pose out);
its metadata travels as JSON in the TorchScript extra file `metadata.json`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros import __version__
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.model.config import BACKBONES, VARIANTS, ModelConfig

if TYPE_CHECKING:  # torch is imported where it is used, so `neuroloc --help` and `info` stay quick
    from torch import nn

    from neuroloc_ros.checkpoint import Checkpoint, PoseStats
    from neuroloc_ros.model.exported import ExportedNeuroLoc
    from neuroloc_ros.model.grid import GridSpec
    from neuroloc_ros.model.network import NeuroLocNet

FORMAT = "neuroloc_ros/torchscript/1"
METADATA_FILE = "metadata.json"
PRECISIONS = ("fp32", "bf16")
UNTRAINED_BOX = ((-5.3, -5.3, -1.3), (4.7, 4.7, 0.7))
"""10 x 10 x 2 m about the origin, shifted by 0.3 m so that no boundary of its 40 cells (5 x 8 x 1) passes
through the origin, where an untrained network's positions fall (a boundary there would make the
grid index flip with rounding)."""


def weights_sha256(module: nn.Module) -> str:
    """sha256 over the state dict (names in order and raw tensor bytes)."""
    import torch

    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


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
    net.eval()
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


def _write(module: ExportedNeuroLoc, metadata: dict[str, Any], out: Path) -> Path:
    import torch

    if Path(out).is_dir():
        raise NeuroLocError(f"{out}: is a directory, not a model file to write")
    scripted = torch.jit.script(module)
    metadata = {**metadata, "format": FORMAT, "package_version": __version__}
    metadata["weights_sha256"] = weights_sha256(module.net)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as handle:
        tmp = Path(handle.name)
    try:
        torch.jit.save(scripted, str(tmp), _extra_files={METADATA_FILE: json.dumps(metadata, indent=2)})
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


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
    return _write(module, metadata, out)


def export_checkpoint(
    ckpt: Checkpoint, out: Path, precision: str = "fp32", *, source: str = "checkpoint"
) -> Path:
    """Write the TorchScript file of a trained checkpoint; `source` names it in error messages."""
    from neuroloc_ros.model.grid import GridSpec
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
    )


def untrained_grid() -> GridSpec:
    """A 10 x 10 x 2 m box around the origin in 40 cells, for models without a dataset."""
    from neuroloc_ros.model.grid import GridSpec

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
) -> Path:
    """Write a TorchScript file with random weights (pose stats mean 0 / std 1), for tests and benches."""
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
    )


def read_metadata(path: Path) -> dict[str, Any]:
    """The metadata of an exported file (read from the archive, without loading the model)."""
    path = Path(path)
    if path.is_dir():
        raise NeuroLocError(f"{path}: is a directory, not a model file")
    if not path.is_file():
        raise NeuroLocError(f"{path}: no such model file")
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


def _cmd_export(args: argparse.Namespace) -> int:
    if args.untrained == (args.checkpoint is not None):
        raise NeuroLocError("export: give either CHECKPOINT or --untrained")
    if args.untrained:
        out = export_untrained(
            args.output,
            variant=args.variant,
            backbone=args.backbone,
            feat_dim=args.feat_dim,
            input_size=args.input_size,
            precision=args.precision,
            seed=args.seed,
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
        out = export_checkpoint(ckpt, args.output, args.precision, source=str(args.checkpoint))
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
        help="write a self-contained TorchScript model file",
        description="Export CHECKPOINT (or, with --untrained, random weights) as one TorchScript file.",
    )
    p.add_argument("checkpoint", nargs="?", type=Path, metavar="CHECKPOINT", help="training checkpoint")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .pt file")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help="bf16: bfloat16, channels-last")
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
    q.add_argument("model", type=Path, metavar="MODEL", help="exported .pt file")
    q.set_defaults(func=_cmd_info)
