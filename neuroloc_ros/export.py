"""The `neuroloc export` and `neuroloc info` commands, over the model-file wing neuroloc_ros.modelfile.

`export` writes a checkpoint (or random weights) as one model file: TorchScript frozen for
inference by default, ONNX with `--format onnx`, int8 with `--precision int8` (calibrated on
training images picked here). `info` prints a file's metadata. torch is imported where it is
used, so `neuroloc --help` and `info` stay quick.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model.config import BACKBONES, VARIANTS, ModelConfig
from neuroloc_ros.modelfile.contract import FILE_FORMATS, ONNX_INPUTS, PRECISIONS, ExportOptions, is_onnx_path

if TYPE_CHECKING:
    import numpy as np

__all__ = ["calibration_images", "cli_options", "register"]


def calibration_images(fmt: str, root: str | Path, frames: int) -> tuple[list[np.ndarray], dict[str, Any]]:
    """`frames` training images of a dataset, evenly spread over its train split, and their description."""
    import numpy as np

    from neuroloc_ros.data import open_dataset
    from neuroloc_ros.modelfile.int8 import MIN_CALIBRATION_FRAMES

    if frames < MIN_CALIBRATION_FRAMES:
        raise NeuroLocError(
            f"--calibration-frames {frames}: int8 calibration needs at least {MIN_CALIBRATION_FRAMES} frames"
        )
    dataset = open_dataset(fmt, root, "train")
    if len(dataset) < MIN_CALIBRATION_FRAMES:
        raise NeuroLocError(
            f"{root}: only {len(dataset)} training frames; int8 calibration needs at least "
            f"{MIN_CALIBRATION_FRAMES}"
        )
    picked = np.unique(np.linspace(0, len(dataset) - 1, min(frames, len(dataset))).round().astype(int))
    images = [dataset.load_image(int(i)) for i in picked]
    return images, {"format": fmt, "root": str(root), "split": "train", "frames": len(images)}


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
    from neuroloc_ros.modelfile.build import export_checkpoint, export_untrained, weights_of

    camera = _camera_from(args.camera_from) if args.camera_from is not None else None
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
            camera=camera,
        )
    else:
        ckpt = weights_of(args.checkpoint)
        if camera is not None:
            from dataclasses import replace

            ckpt = replace(ckpt, dataset={**ckpt.dataset, "camera": camera.to_dict()})
        out = export_checkpoint(
            ckpt, args.output, args.precision, source=str(args.checkpoint), options=options
        )
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


def _camera_from(camera_from: list[Any]) -> Any:
    """The camera of `--camera-from FORMAT ROOT`; NeuroLocError when the dataset records none."""
    from neuroloc_ros.data import open_dataset

    camera = open_dataset(camera_from[0], camera_from[1]).camera()
    if camera is None:
        raise NeuroLocError(f"{camera_from[1]}: the {camera_from[0]} dataset records no intrinsics")
    return camera


def _cmd_info(args: argparse.Namespace) -> int:
    from neuroloc_ros.modelfile.reader import read_metadata

    print(json.dumps(read_metadata(args.model), indent=2))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc export` and `neuroloc info`."""
    defaults = ModelConfig()
    p = subparsers.add_parser(
        "export",
        help="write a self-contained model file (TorchScript, frozen; or ONNX)",
        description="Export CHECKPOINT (a training checkpoint or an unfrozen model file; or, with "
        "--untrained, random weights) as one model file: TorchScript frozen for inference (the "
        "default), or ONNX (--format onnx, or -o FILE.onnx).",
    )
    p.add_argument(
        "checkpoint",
        nargs="?",
        type=Path,
        metavar="CHECKPOINT",
        help="training checkpoint, or an unfrozen .pt model file (such as models/demo.pt) to write in "
        "another form",
    )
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
