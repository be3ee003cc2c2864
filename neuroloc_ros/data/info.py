"""`neuroloc data info DATASET_ARGS [--split S] [--json]`: what a dataset holds, from its poses alone."""

import argparse
import json

import numpy as np

from neuroloc_ros.data import SPLITS, add_dataset_arguments, dataset_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc data info`."""
    parser = subparsers.add_parser("data", help="dataset tools")
    commands = parser.add_subparsers(dest="data_command", required=True, metavar="COMMAND")
    info = commands.add_parser(
        "info", help="frames, sequences, bounds and pose statistics of a dataset (reads no image)"
    )
    add_dataset_arguments(info)
    info.add_argument("--split", choices=SPLITS, default="train", help="which split (%(default)s)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=run)


def _vector(values: object) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in np.asarray(values, dtype=np.float64)) + "]"


def run(args: argparse.Namespace) -> int:
    """Print the description of one split."""
    description = dataset_from_args(args, args.split).describe()
    if args.json:
        print(json.dumps(description))
        return 0
    vectors = ("bounds_min", "bounds_max", "position_mean", "position_std")
    vectors += ("orientation_mean_wxyz", "orientation_std_wxyz")
    print(f"{description['format']} dataset {description['root']}, split {description['split']}")
    for key, value in description.items():
        if key in ("format", "root", "split"):
            continue
        text = str(value)
        if key == "sequences":
            text = ", ".join(f"{name} ({n})" for name, n in value.items())
        elif key in vectors:
            text = _vector(value) + (" m" if key.startswith(("bounds", "position")) else "")
        print(f"  {key + ':':<30} {text}")
    return 0
