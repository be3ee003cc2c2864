"""`neuroloc bench ...`: one module per benchmark, each printing ratios measured in one run."""

import argparse
import importlib

BENCH_MODULES = ("model", "synth", "bag", "node", "refine", "train", "soak")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench` and its benchmarks."""
    parser = subparsers.add_parser("bench", help="benchmarks (ratios measured in one run)")
    benches = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name in BENCH_MODULES:
        importlib.import_module(f"neuroloc_ros.bench.{name}").register(benches)
