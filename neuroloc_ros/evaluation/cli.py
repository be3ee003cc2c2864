"""`neuroloc eval MODEL DATASET_ARGS [--split S] [--out DIR] [--baselines]`."""

from __future__ import annotations

import argparse
from pathlib import Path

from neuroloc_ros.data import add_dataset_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc eval`."""
    parser = subparsers.add_parser(
        "eval",
        help="evaluate an exported model on a dataset split",
        description="Evaluate an exported model (neuroloc export) on a dataset split: per-frame "
        "errors, the paper's metrics and table, report.json, per_frame.csv, pred.tum/gt.tum, report.png.",
    )
    parser.add_argument("model", type=Path, metavar="MODEL", help="exported TorchScript file")
    add_dataset_arguments(parser)
    parser.add_argument("--split", choices=("train", "test"), default="test", help="%(default)s")
    parser.add_argument("--out", type=Path, default=Path("out/eval"), help="report directory (%(default)s)")
    parser.add_argument(
        "--baselines",
        action="store_true",
        help="also evaluate the mean training pose and nearest-neighbour retrieval (reads the train split)",
    )
    parser.add_argument("--batch-size", type=int, default=16, metavar="N", help="%(default)s")
    parser.add_argument("--device", default="cpu", help="torch device (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.evaluation.evaluate import evaluate
    from neuroloc_ros.evaluation.report import write_report

    if args.batch_size < 1:
        raise NeuroLocError(f"--batch-size {args.batch_size} must be at least 1")
    test_set = dataset_from_args(args, args.split)
    train_set = dataset_from_args(args, "train") if args.baselines else None
    result = evaluate(
        args.model,
        test_set,
        train_set=train_set,
        batch_size=args.batch_size,
        device=args.device,
        progress=not args.quiet,
    )
    method = f"NeuroLoc ({result.meta['variant']})"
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
