"""`neuroloc train DATASET_ARGS [--config FILE] [--variant V] ... [--out DIR] [--resume]`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from neuroloc_ros.data import add_dataset_arguments
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.model.config import BACKBONES, ROTATIONS, VARIANTS

# command-line flag -> dotted config key
FLAGS = {
    "variant": "model.variant",
    "backbone": "model.backbone",
    "feat_dim": "model.feat_dim",
    "input_size": "model.input_size",
    "epochs": "epochs",
    "batch_size": "batch_size",
    "lr": "lr",
    "seed": "seed",
    "rotation": "model.rotation",
    "precision": "precision",
    "schedule": "schedule",
    "pretrained_backbone": "backbone_weights",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc train`."""
    parser = subparsers.add_parser(
        "train",
        help="train a NeuroLoc model on a dataset",
        description="Train a NeuroLoc model. Defaults are the paper's (Adam, lr 3e-5, batch 128, "
        "dropout 0.5, weight decay 5e-3, loss inits 0/-3/0, 40 grid cells, 256 px crops); a YAML "
        "--config and the flags override them, in that order. Launch under torchrun for DDP.",
    )
    add_dataset_arguments(parser)
    parser.add_argument("--config", type=Path, metavar="FILE", help="YAML file of config keys")
    parser.add_argument("--variant", choices=VARIANTS)
    parser.add_argument("--backbone", choices=BACKBONES)
    parser.add_argument("--feat-dim", type=int, metavar="D")
    parser.add_argument("--input-size", type=int, metavar="S", help="crop size (short side resized to it)")
    parser.add_argument("--epochs", type=int, metavar="N")
    parser.add_argument("--batch-size", type=int, metavar="N")
    parser.add_argument("--lr", type=float, metavar="X")
    parser.add_argument("--seed", type=int, metavar="N")
    parser.add_argument("--rotation", choices=ROTATIONS, help="rotation target (default r6d; paper: logq)")
    parser.add_argument(
        "--precision", choices=("fp32", "bf16"), help="bf16: autocast + channels-last (AMX/AVX512-BF16, GPUs)"
    )
    parser.add_argument("--schedule", choices=("constant", "cosine"), help="learning-rate schedule")
    parser.add_argument(
        "--pretrained-backbone",
        metavar="FILE",
        help="torchvision ResNet state dict (config backbone_weights)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config key (dotted, e.g. model.dropout=0.3 or validation=tail:0.1); repeatable",
    )
    parser.add_argument("--out", type=Path, default=Path("out/train"), help="run directory (%(default)s)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last.pt (its config.yaml is the base config)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=_cmd_train)
    calibrate = subparsers.add_parser(
        "calibrate",
        help="fit a checkpoint's per-frame uncertainty on its validation frames again",
        description="Rebuild the validation frames of CHECKPOINT's run (its config's `validation`, on "
        "the dataset given here), re-measure the validation errors and fit the uncertainty calibration; "
        "write the checkpoint with both to --output (for checkpoints trained without a calibration).",
    )
    calibrate.add_argument("checkpoint", type=Path, metavar="CHECKPOINT")
    add_dataset_arguments(calibrate)
    calibrate.add_argument("-o", "--output", type=Path, required=True, help="checkpoint to write")
    calibrate.add_argument("--quiet", action="store_true", help="no progress bars")
    calibrate.set_defaults(func=_cmd_calibrate)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from neuroloc_ros.training.config import parse_assignment

    values = dict(parse_assignment(text) for text in args.set)
    flags = {key: getattr(args, flag) for flag, key in FLAGS.items()}
    values.update({key: value for key, value in flags.items() if value is not None})
    return values


def _cmd_train(args: argparse.Namespace) -> int:
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.training.config import CONFIG_NAME, load_config

    config = args.config
    if args.resume and (args.out / CONFIG_NAME).is_file():
        if config is not None:
            raise NeuroLocError(f"--resume continues with {args.out / CONFIG_NAME}; drop --config {config}")
        config = args.out / CONFIG_NAME
    cfg = load_config(config, _overrides(args))
    train_set = dataset_from_args(args, "train")
    test_set = dataset_from_args(args, "test") if cfg.validation == "test" else None
    from neuroloc_ros.training.trainer import train  # torch: after the config and data are checked

    result = train(cfg, train_set, test_set, args.out, resume=args.resume, progress=not args.quiet)
    if result.history:
        last = result.history[-1]
        summary = {
            "out": str(result.out_dir),
            "last": str(result.last),
            "best": str(result.best) if result.best else None,
            "epochs": result.epochs,
            "seconds": round(result.seconds, 1),
            "final_loss": round(last["loss"], 4),
            "val_median_position_m": last.get("val_median_position_m"),
            "val_median_rotation_deg": last.get("val_median_rotation_deg"),
        }
        print(json.dumps(summary))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from neuroloc_ros.checkpoint import load_checkpoint, save_checkpoint
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.training.config import TrainConfig
    from neuroloc_ros.training.trainer import Trainer

    ckpt = load_checkpoint(args.checkpoint)
    config = (ckpt.train_state or {}).get("config")
    if not isinstance(config, dict):
        raise NeuroLocError(
            f"{args.checkpoint}: has no training config to rebuild its validation frames from"
        )
    cfg = TrainConfig.from_dict(config, source=str(args.checkpoint))
    if cfg.validation == "none":
        raise NeuroLocError(f"{args.checkpoint}: was trained with validation 'none'; nothing to calibrate on")
    test_set = dataset_from_args(args, "test") if cfg.validation == "test" else None
    trainer = Trainer(
        cfg, dataset_from_args(args, "train"), test_set, args.output.parent, progress=not args.quiet
    )
    try:
        trainer.net.load_state_dict(ckpt.state_dict)
        validation = trainer.validate(calibrate_uncertainty=True)
    finally:
        trainer.close()
    ckpt.validation, ckpt.uncertainty = validation, trainer.uncertainty
    save_checkpoint(args.output, ckpt)
    print(
        json.dumps({"output": str(args.output), "validation": validation, "uncertainty": trainer.uncertainty})
    )
    return 0
