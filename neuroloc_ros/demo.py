"""`neuroloc demo` (what `make demo` runs): the bundled bag replayed live through the bundled model.

The demo bag (bags/demo/, a synthetic scene's test sequence) and model (models/demo.pt, the
node's default model_path) are described in bags/README.md. Both are looked up in the installed
share directory first, then in the source tree, as the node looks up its model.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neuroloc_ros import bags
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.precision import add_precision_argument
from neuroloc_ros.resources import bundled

DEMO_BAG = Path("bags") / "demo"
IMAGE_TOPIC = bags.IMAGE_TOPIC
GT_TOPIC = bags.GT_TOPIC


def demo_bag_path() -> Path:
    """<share>/neuroloc_ros/bags/demo if installed there, else the source tree's bags/demo."""
    return bundled(str(DEMO_BAG))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc demo`."""
    parser = subparsers.add_parser(
        "demo",
        help="replay the bundled demo bag live through neuroloc_node with the demo model",
        description="Start neuroloc_node with models/demo.pt, replay bags/demo/ at its recorded rate, "
        "print the accuracy table and the latency, and write the report and report.png into --out.",
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="report folder (%(default)s)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (%(default)s)")
    parser.add_argument("--lossless", action="store_true", help="wait for each pose before the next image")
    parser.add_argument("--max-frames", type=int, metavar="N", help="stop after N images (a short run)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_precision_argument(parser)
    parser.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    import time

    from neuroloc_ros.node.gating import GateSettings
    from neuroloc_ros.node.params import default_model_path
    from neuroloc_ros.replay import run_replay
    from neuroloc_ros.sitemap.pipeline import MAP_BESIDE_MODEL

    bag, model = demo_bag_path(), Path(default_model_path())
    for path, what in ((bag, "demo bag"), (model, "demo model")):
        if not path.exists():
            raise NeuroLocError(f"{path}: {what} not found (see bags/README.md to rebuild it)")
    print(f"demo: replaying {bag} live through neuroloc_node with {model}")
    started = time.monotonic()
    replay_args = argparse.Namespace(
        bag=bag,
        model=model,
        image_topic=IMAGE_TOPIC,
        gt_topic=GT_TOPIC,
        out=args.out,
        rate=args.rate,
        lossless=args.lossless,
        start_node=True,
        max_frames=args.max_frames,
        max_gap_ms=50.0,
        quiet=args.quiet,
        map=MAP_BESIDE_MODEL,  # models/demo.map, the node's default
        precision=args.precision,
        compare_in_process=True,  # the live latency beside the same frames' in one process
        **GateSettings()._asdict(),  # the node's default gate
    )
    run_replay(replay_args)
    seconds = time.monotonic() - started
    print(f"demo: done in {seconds:.0f} s; report: {args.out / 'report.json'}, {args.out / 'report.png'}")
    return 0
