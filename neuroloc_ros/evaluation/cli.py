"""`neuroloc eval MODEL DATASET_ARGS [--split S] [--out DIR] [--baselines]` and `neuroloc stability`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from neuroloc_ros.data import add_dataset_arguments
from neuroloc_ros.modelfile.precision import add_precision_argument


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc eval`."""
    parser = subparsers.add_parser(
        "eval",
        help="evaluate an exported model on a dataset split",
        description="Evaluate an exported model (neuroloc export) on a dataset split: per-frame "
        "errors, the paper's metrics and table, report.json, per_frame.csv, pred.tum/gt.tum, report.png.",
    )
    parser.add_argument("model", type=Path, metavar="MODEL", help="exported TorchScript file")
    add_precision_argument(parser)
    add_dataset_arguments(parser)
    parser.add_argument("--split", choices=("train", "test"), default="test", help="%(default)s")
    parser.add_argument("--out", type=Path, default=Path("out/eval"), help="report directory (%(default)s)")
    parser.add_argument(
        "--baselines",
        action="store_true",
        help="also evaluate the mean training pose and nearest-neighbour retrieval (reads the train split)",
    )
    parser.add_argument(
        "--map",
        type=Path,
        metavar="SITE.map",
        help="refine every frame against this site map (neuroloc map build); NeuroLoc alone becomes a row",
    )
    parser.add_argument("--batch-size", type=int, default=16, metavar="N", help="%(default)s")
    parser.add_argument("--device", default="cpu", help="torch device (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=_cmd_eval)
    stability = subparsers.add_parser(
        "stability",
        help="how far one storage write and online memory move a model's poses",
        description="Write one batch of training frames into the Hebbian storage and measure how far "
        "the test poses move; then serve test frames with online memory on and compare the errors.",
    )
    stability.add_argument("model", type=Path, metavar="MODEL", help="exported model file")
    add_dataset_arguments(stability)
    stability.add_argument(
        "--batch", type=int, default=16, metavar="B", help="frames in the write (%(default)s)"
    )
    stability.add_argument("--frames", type=int, default=200, metavar="N", help="online frames (%(default)s)")
    stability.set_defaults(func=_cmd_stability)


def _cmd_eval(args: argparse.Namespace) -> int:
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.reader import read_metadata

    if args.batch_size < 1:
        raise NeuroLocError(f"--batch-size {args.batch_size} must be at least 1")
    read_metadata(args.model)  # a file that is no model file is refused before torch loads
    test_set = dataset_from_args(args, args.split)
    train_set = dataset_from_args(args, "train") if args.baselines else None
    from neuroloc_ros.evaluation.evaluate import evaluate
    from neuroloc_ros.evaluation.report import write_report

    result = evaluate(
        args.model,
        test_set,
        train_set=train_set,
        batch_size=args.batch_size,
        device=args.device,
        progress=not args.quiet,
        site_map=args.map,
        precision=args.precision,
    )
    method = f"NeuroLoc ({result.meta['variant']})" + (" + site map" if args.map else "")
    write_report(
        args.out,
        result.model,
        scene=Path(args.root).name,
        method=method,
        baselines=result.baselines,
        meta=result.meta,
    )
    print(f"report: {args.out}/report.json, per_frame.csv, pred.tum, gt.tum, report.png")
    return 0


def _cmd_stability(args: argparse.Namespace) -> int:
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.evaluation.stability import stability_report

    if args.batch < 1 or args.frames < 1:
        raise NeuroLocError("stability: --batch and --frames must be at least 1")
    report = stability_report(
        args.model,
        dataset_from_args(args, "train"),
        dataset_from_args(args, "test"),
        batch=args.batch,
        frames=args.frames,
    )
    print(json.dumps(report, indent=2))
    return 0
