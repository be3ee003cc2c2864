"""`neuroloc demo` (what `make demo` runs): the bundled bag replayed live through the bundled model.

The demo bag (bags/demo/, a synthetic scene's test sequence) and model (models/demo.pt, the
node's default model_path) are described in bags/README.md. Both are looked up in the installed
share directory first, then in the source tree, as the node looks up its model.

The demo bag holds CompressedImage; most cameras send raw images, which are 20 to 60 times larger.
So the demo then plays the bag's first image as raw rgb8 640 x 480 and 1280 x 720 frames at 10 Hz,
best effort as a camera driver does, into a node of its own, and prints per size the frames sent,
those the node received (its /diagnostics `received`), the loss before the node and the node's own
drops (raw_transport.json). Both processes read the shipped Fast DDS profile
(config/fastdds_images.xml) unless FASTRTPS_DEFAULT_PROFILES_FILE is set.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from neuroloc_ros import bags
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.precision import add_precision_argument
from neuroloc_ros.resources import bundled

DEMO_BAG = Path("bags") / "demo"
IMAGE_TOPIC = bags.IMAGE_TOPIC
GT_TOPIC = bags.GT_TOPIC
RAW_SIZES = ((640, 480), (1280, 720))
RAW_HZ = 10.0
RAW_FRAMES = 50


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
    parser.add_argument(
        "--raw-frames",
        type=int,
        default=RAW_FRAMES,
        metavar="N",
        help="raw rgb8 frames per size (640x480, 1280x720) played at 10 Hz afterwards; 0: none (%(default)s)",
    )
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
    if args.raw_frames < 0:
        raise NeuroLocError(f"--raw-frames {args.raw_frames} must be at least 0")
    if args.raw_frames:
        rows = raw_transport(model, bag, args.raw_frames, progress=not args.quiet)
        (args.out / "raw_transport.json").write_text(json.dumps(rows, indent=2) + "\n")
        print(format_raw(rows))
    seconds = time.monotonic() - started
    print(f"demo: done in {seconds:.0f} s; report: {args.out / 'report.json'}, {args.out / 'report.png'}")
    return 0


def raw_transport(model: Path, bag: Path, frames: int, *, progress: bool = True) -> list[dict[str, Any]]:
    """The bag's first image as raw rgb8 frames of RAW_SIZES at RAW_HZ into a node: a row per size."""
    import cv2
    import numpy as np
    from tqdm import tqdm

    from neuroloc_ros.ros_client import (
        ImagePlayer,
        NodeProcess,
        dds_profile_in,
        isolated_environment,
        node_command,
    )

    rgb = next((bags.rgb_of(msg) for _, msg in bags.iter_messages(bag, IMAGE_TOPIC)), None)
    if rgb is None:
        raise NeuroLocError(f"{bag}: no image on {IMAGE_TOPIC}")
    env = isolated_environment()
    domain = int(env["ROS_DOMAIN_ID"])
    # NeuroLoc alone with the gate off: this measures the transport, not the poses.
    params = {"model_path": Path(model).resolve(), "map_path": "none", "min_confidence": 0.0}
    params |= {"max_jump_m": 0.0, "max_jump_deg": 0.0}
    proc = NodeProcess(node_command(params), env)
    player = ImagePlayer("neuroloc_demo_raw", domain)
    rows = []
    try:
        player.set_image(cv2.resize(rgb, (160, 120)))
        player.warm_up(proc, poses=3, timeout=120.0)
        for width, height in RAW_SIZES:
            frame = np.ascontiguousarray(cv2.resize(rgb, (width, height)))
            label = f"raw {width}x{height} at {RAW_HZ:g} Hz"
            with tqdm(total=frames, desc=label, unit="img", file=sys.stderr, disable=not progress) as bar:
                rows.append(player.measure(frame, RAW_HZ, frames, lambda: bar.update(1)))
            proc.check_alive()
    finally:
        player.close()
        proc.stop()
    for row in rows:
        row["dds_profile"] = dds_profile_in(env)
    return rows


def format_raw(rows: list[dict[str, Any]]) -> str:
    """One line per size: sent, received by the node, lost before it, dropped by it, latency."""
    lines = []
    for r in rows:
        latency = "-" if r["latency_ms_p50"] is None else f"{r['latency_ms_p50']:.0f} ms"
        lines.append(
            f"raw {r['size']} rgb8 at {r['hz']:g} Hz: {r['received']}/{r['sent']} reached the node "
            f"(lost before it {r['transport_lost']}, {100 * r['transport_loss']:.1f}%), the node dropped "
            f"{r['node_dropped']} for newer ones, latency p50 {latency}"
        )
    profile = rows[0]["dds_profile"] if rows else None
    lines.append(f"raw frames: Fast DDS profile {profile or 'none (the defaults)'}")
    return "\n".join(lines)
