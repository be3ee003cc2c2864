"""`neuroloc map build FORMAT ROOT --model M -o SITE.map` and `neuroloc map info SITE.map`."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from neuroloc_ros.argtypes import positive_float
from neuroloc_ros.data import add_dataset_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc map`."""
    from neuroloc_ros.sitemap.features import AUTO, EXTRACTORS  # no torch: the CLI starts fast
    from neuroloc_ros.sitemap.triangulate import POINT_SOURCES

    parser = subparsers.add_parser(
        "map",
        help="build or inspect the site map that refines a model's poses",
        description="A site map holds keyframes of the training set, their local features and the 3D "
        "points triangulated between them from their known poses; the node, eval, bag-eval and replay "
        "refine NeuroLoc's pose against it.",
    )
    commands = parser.add_subparsers(dest="map_command", metavar="COMMAND", required=True)
    build = commands.add_parser(
        "build",
        help="build a site map from a training set for one model file",
        description="Build the site map of the training split of FORMAT ROOT for MODEL; the map records "
        "the model file's sha256 and is refused with any other model. Default output: beside MODEL, "
        "with the suffix .map (where the node looks for it).",
    )
    add_dataset_arguments(build)
    build.add_argument("--model", type=Path, required=True, metavar="MODEL", help="exported model file")
    build.add_argument(
        "-o", "--output", type=Path, metavar="SITE.map", help="default: MODEL with suffix .map"
    )
    build.add_argument(
        "--feature",
        choices=(AUTO, *EXTRACTORS),
        default=AUTO,
        help="local feature; auto measures each on the calibration frames and keeps the best (%(default)s)",
    )
    build.add_argument(
        "--points",
        choices=(AUTO, *POINT_SOURCES),
        default=AUTO,
        help="where the points come from: triangulated between keyframes from their poses, or the "
        "bundle-adjusted tracks of a colmap dataset's reconstruction; auto measures both on the "
        "calibration frames where there is a reconstruction and keeps the better (%(default)s)",
    )
    build.add_argument("--max-features", type=int, default=2000, metavar="N", help="per image (%(default)s)")
    build.add_argument(
        "--spacing-m",
        type=positive_float,
        default=None,
        help="keyframe spacing in position, in the poses' units (default: the scene's, min(camera extent "
        "/ 25, 2.5 x the median step between frames))",
    )
    build.add_argument(
        "--spacing-deg", type=positive_float, default=8.0, help="keyframe spacing in angle (%(default)s deg)"
    )
    build.add_argument("--max-keyframes", type=int, default=1000, metavar="N", help="%(default)s")
    build.add_argument(
        "--calibration-tail",
        type=positive_float,
        default=0.1,
        help="tail of each training sequence that calibrates the covariance (%(default)s)",
    )
    build.add_argument(
        "--folds",
        type=int,
        default=5,
        metavar="K",
        help="when the tail refines fewer than 40 frames, also calibrate on K contiguous blocks of "
        "each training sequence against maps without them (%(default)s; 0 or 1: the tail only)",
    )
    build.add_argument("--quiet", action="store_true", help="no progress bars")
    build.set_defaults(func=_cmd_build)
    info = commands.add_parser("info", help="print a site map's header as JSON")
    info.add_argument("map", type=Path, metavar="SITE.map")
    info.set_defaults(func=_cmd_info)


def _cmd_build(args: argparse.Namespace) -> int:
    from neuroloc_ros.data import dataset_from_args
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.site_map import write_site_map
    from neuroloc_ros.sitemap.build import MapOptions, build_site_map
    from neuroloc_ros.sitemap.pipeline import default_map_path

    if args.max_features < 16 or args.max_keyframes < 2:
        raise NeuroLocError("map build: --max-features must be at least 16 and --max-keyframes at least 2")
    if not 0 <= args.folds <= 50:
        raise NeuroLocError(f"map build: --folds {args.folds} must be between 0 and 50")
    if not 0.0 < args.calibration_tail < 1.0:
        raise NeuroLocError(f"map build: --calibration-tail {args.calibration_tail} must be between 0 and 1")
    started = time.monotonic()
    dataset = dataset_from_args(args, "train")
    options = MapOptions(
        feature=args.feature,
        points=args.points,
        max_features=args.max_features,
        spacing_m=args.spacing_m or 0.0,
        spacing_deg=args.spacing_deg,
        max_keyframes=args.max_keyframes,
        holdout=args.calibration_tail,
        folds=args.folds,
    )
    site_map = build_site_map(dataset, args.model, options, progress=not args.quiet, report=print)
    out = write_site_map(site_map, args.output or default_map_path(args.model))
    cal, scale = site_map.calibration, site_map.scale
    print(
        f"wrote {out}: {site_map.keyframes} keyframes, {site_map.points} points, "
        f"{out.stat().st_size / 1e6:.1f} MB, built in {time.monotonic() - started:.0f} s with "
        f"{site_map.feature}; "
        f"covariance calibrated on {cal.get('refined', 0):.0f} refined of {cal.get('frames', 0):.0f} "
        f"held-out training frames ({cal.get('tail_frames', 0):.0f} of the tail, "
        f"{cal.get('fold_frames', 0):.0f} in folds; scales {cal.get('position_scale', 1.0):.3g} position, "
        f"{cal.get('rotation_scale', 1.0):.3g} rotation); scale: camera extent {scale['camera_extent']:.3g}, "
        f"keyframe spacing {scale['spacing']:.3g}, NeuroLoc p90 {scale['neuroloc_p90']:.3g} / "
        f"{scale['neuroloc_p90_deg']:.1f} deg on {scale['neuroloc_frames']:.0f} tail frames"
    )
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from neuroloc_ros.modelfile.site_map import read_site_map

    print(json.dumps(read_site_map(args.map).describe(), indent=2))
    return 0
