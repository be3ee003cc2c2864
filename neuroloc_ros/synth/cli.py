"""`neuroloc synth OUT ...`: render a synthetic scene into the 7-Scenes layout (and ROS 2 bags)."""

import argparse
import re
from pathlib import Path

from neuroloc_ros import bags
from neuroloc_ros.argtypes import float_in
from neuroloc_ros.errors import NeuroLocError

_SIZE = re.compile(r"(\d+)[xX](\d+)")
MIN_SIDE, MAX_SIDE = 16, 8192
MAX_PIXELS = 16_000_000
"""The largest frame rendered: what the node decodes (msg_adapters.image.ImageLimits)."""
MAX_FPS = 1000.0


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H)."""
    found = _SIZE.fullmatch(text.strip())
    if found is None:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, got {text!r}")
    width, height = int(found.group(1)), int(found.group(2))
    if not (MIN_SIDE <= width <= MAX_SIDE and MIN_SIDE <= height <= MAX_SIDE) or width * height > MAX_PIXELS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: width and height must be {MIN_SIDE} to {MAX_SIDE} px, at most {MAX_PIXELS} pixels"
        )
    return width, height


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc synth`."""
    parser = subparsers.add_parser(
        "synth",
        help="render a synthetic indoor scene (7-Scenes layout, optional ROS 2 bags)",
        description="Render a textured room with boxes along smooth hand-held camera paths: training "
        "sequences seq-01.., then test sequences, in the 7-Scenes layout, plus synth.json (intrinsics, "
        "scene, lighting). Deterministic: the same arguments give the same bytes.",
    )
    parser.add_argument("out", type=Path, metavar="OUT", help="new (or empty) output folder")
    parser.add_argument("--seed", type=int, default=0, help="scene and path seed (%(default)s)")
    parser.add_argument("--frames", type=int, default=300, help="frames per sequence (%(default)s)")
    parser.add_argument(
        "--size", type=parse_size, default=(640, 480), metavar="WxH", help="image size (640x480)"
    )
    parser.add_argument("--train-sequences", type=int, default=2, metavar="N", help="%(default)s")
    parser.add_argument("--test-sequences", type=int, default=1, metavar="N", help="%(default)s")
    parser.add_argument(
        "--fps",
        type=float_in(0.0, MAX_FPS),
        default=10.0,
        help=f"frame rate of the bag stamps (%(default)s Hz, > 0 and at most {MAX_FPS:g})",
    )
    parser.add_argument("--boxes", type=int, default=8, help="box objects in the room (%(default)s)")
    parser.add_argument(
        "--markers", type=int, default=6, help="coloured discs on the walls, known 3D points (%(default)s)"
    )
    hard = parser.add_argument_group("hard cases")
    hard.add_argument("--repeated-texture", action="store_true", help="all walls one 1 m periodic pattern")
    hard.add_argument("--textureless", action="store_true", help="walls, floor and ceiling in flat colours")
    hard.add_argument("--lighting-change", action="store_true", help="a different light for every sequence")
    parser.add_argument(
        "--photo-texture",
        action="store_true",
        help="the fine grain of real surfaces on every texture, for structure from motion and the site map "
        "(same room, boxes and paths as without)",
    )
    bag = parser.add_argument_group("ROS 2 bags (OUT/bags/seq-XX)")
    bag.add_argument("--bag", action="store_true", help="also write bags of --bag-sequences")
    bag.add_argument(
        "--bag-sequences",
        type=int,
        nargs="+",
        metavar="N",
        help="sequence numbers (default: the test sequences)",
    )
    bag.add_argument("--bag-storage", choices=("mcap", "sqlite3"), default="mcap", help="%(default)s")
    bag.add_argument(
        "--bag-image",
        choices=("compressed", "raw"),
        default="compressed",
        help="sensor_msgs/CompressedImage (JPEG) or sensor_msgs/Image rgb8 (%(default)s)",
    )
    bag.add_argument("--bag-image-topic", default=bags.IMAGE_TOPIC, help="%(default)s")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the config from the arguments, render, print a one-line summary."""
    from dataclasses import replace

    from neuroloc_ros.synth.generate import BagOptions, SynthConfig, generate
    from neuroloc_ros.synth.scene import SceneOptions

    if args.boxes < 0 or args.markers < 0:
        raise NeuroLocError(f"{args.out}: --boxes and --markers must be 0 or more")
    width, height = args.size
    config = SynthConfig(
        seed=args.seed,
        frames=args.frames,
        width=width,
        height=height,
        train_sequences=args.train_sequences,
        test_sequences=args.test_sequences,
        lighting_change=args.lighting_change,
        fps=args.fps,
        scene=SceneOptions(
            repeated_texture=args.repeated_texture,
            textureless=args.textureless,
            photo_texture=args.photo_texture,
            boxes=args.boxes,
            markers=args.markers,
        ),
    )
    if args.bag:
        sequences = tuple(args.bag_sequences) if args.bag_sequences else tuple(config.test)
        bag = BagOptions(sequences, args.bag_storage, args.bag_image, args.bag_image_topic)
        config = replace(config, bag=bag)
    metadata = generate(config, args.out)
    print(
        f"{args.out}: {len(config.train) + len(config.test)} sequences x {config.frames} frames at "
        f"{width}x{height} (train {metadata['splits']['train']}, test {metadata['splits']['test']})"
        + (f", bags {', '.join(metadata['bags'])}" if "bags" in metadata else "")
    )
    return 0
