"""Dataset formats behind one interface, and the DATASET_ARGS every command takes (FORMAT ROOT + options).

Loaders are imported only when a dataset of their format is opened, so the CLI stays fast.
"""

import argparse
import importlib
from pathlib import Path

from neuroloc_ros import bags
from neuroloc_ros.argtypes import positive_float
from neuroloc_ros.data.base import Frame, PoseDataset
from neuroloc_ros.errors import NeuroLocError

# format -> (module:loader function, the options it takes)
FORMATS: dict[str, tuple[str, tuple[str, ...]]] = {
    "7scenes": ("neuroloc_ros.data.sevenscenes:load", ()),
    "cambridge": ("neuroloc_ros.data.cambridge:load", ()),
    "robotcar": ("neuroloc_ros.data.robotcar:load", ("robotcar_poses",)),
    "nerfstudio": ("neuroloc_ros.data.nerfstudio:load", ("holdout", "strict", "downscale")),
    "llff": ("neuroloc_ros.data.llff:load", ("holdout", "downscale")),
    "bag": ("neuroloc_ros.data.bag:load", ("image_topic", "gt_topic", "max_gap_ms", "holdout")),
    "colmap": ("neuroloc_ros.data.colmap:load", ("holdout", "colmap_images")),
}
SPLITS = ("train", "test")

__all__ = [
    "FORMATS",
    "SPLITS",
    "Frame",
    "PoseDataset",
    "add_dataset_arguments",
    "dataset_from_args",
    "open_dataset",
]


def open_dataset(fmt: str, root: str | Path, split: str = "train", **options: object) -> PoseDataset:
    """Open one split of a dataset; `options` are the format's own (see FORMATS)."""
    if fmt not in FORMATS:
        raise NeuroLocError(f"unknown dataset format {fmt!r} (choose from {', '.join(FORMATS)})")
    if split not in SPLITS:
        raise NeuroLocError(f"unknown split {split!r} (choose from {', '.join(SPLITS)})")
    target, accepted = FORMATS[fmt]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise NeuroLocError(f"format {fmt} takes no option {', '.join(unknown)}")
    module, function = target.split(":")
    loader = getattr(importlib.import_module(module), function)
    return loader(Path(root), split, **options)


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """Add FORMAT ROOT and every format's options to a command's parser."""
    parser.add_argument(
        "format", metavar="FORMAT", choices=tuple(FORMATS), help=f"one of {', '.join(FORMATS)}"
    )
    parser.add_argument("root", metavar="ROOT", type=Path, help="dataset directory (bag: the bag)")
    group = parser.add_argument_group("dataset options")
    group.add_argument(
        "--holdout",
        type=int,
        metavar="N",
        default=None,
        help="nerfstudio/llff/colmap/bag: every Nth frame is the test split (nerfstudio, llff and colmap "
        "default 8; bag default 0: the whole bag in both splits)",
    )
    group.add_argument(
        "--downscale",
        type=int,
        metavar="N",
        default=None,
        help="nerfstudio/llff: read the 1/N images of the images_N folder (intrinsics scaled to them)",
    )
    group.add_argument(
        "--image-topic", default=bags.IMAGE_TOPIC, help="bag: Image or CompressedImage topic (%(default)s)"
    )
    group.add_argument(
        "--gt-topic",
        default=bags.GT_TOPIC,
        help="bag: PoseStamped, PoseWithCovarianceStamped, Odometry or TransformStamped topic (%(default)s)",
    )
    group.add_argument(
        "--max-gap-ms",
        type=positive_float,
        default=50.0,
        help="bag: largest time from an image to the ground truth on either side (%(default)s ms)",
    )
    group.add_argument(
        "--strict",
        action="store_true",
        default=None,
        help="nerfstudio: a frame whose image file is absent is an error (default: skipped, counted, warned)",
    )
    group.add_argument(
        "--colmap-images",
        type=Path,
        metavar="DIR",
        default=None,
        help="colmap: the images folder (default: images/ in ROOT, beside the model or beside ROOT)",
    )
    group.add_argument(
        "--robotcar-poses",
        choices=("ins", "vo"),
        default="ins",
        help="robotcar: INS poses or visual odometry anchored at the first INS pose (%(default)s)",
    )


def dataset_from_args(args: argparse.Namespace, split: str) -> PoseDataset:
    """Open the dataset named by the DATASET_ARGS of `add_dataset_arguments`."""
    _, accepted = FORMATS[args.format]
    options = {name: getattr(args, name) for name in accepted if getattr(args, name) is not None}
    return open_dataset(args.format, args.root, split, **options)
