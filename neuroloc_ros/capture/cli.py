"""`neuroloc capture SOURCE OUT`: a dataset with camera poses from the images alone (pycolmap SfM).

SOURCE is a folder of images (sub-folders are sequences), a video file or a ROS 2 bag (its image
topic). The poses get a metric scale from, in this order: `--scale-from IMG_A IMG_B METRES` when
given, else a bag's ground-truth or odometry topic (`--scale-topic`, by default the bag's
/ground_truth/pose when it has one: a robust Sim(3) of the camera centres onto it, which also puts
the poses in that topic's world frame, z up when it is), else none: "scale unknown: poses in SfM
units" in the summary, transforms.json and capture.json, and `neuroloc data info` of the dataset.
"""

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from neuroloc_ros import bags
from neuroloc_ros.argtypes import positive_float
from neuroloc_ros.capture.frames import Shot, read_shots, source_kind
from neuroloc_ros.capture.scale import DEFAULT_MAX_RESIDUAL, Alignment, align, scale_from_distance
from neuroloc_ros.capture.sfm import CAMERA_MODELS, SfmOptions, SfmResult, run_sfm
from neuroloc_ros.capture.write import staging, summary_of, write_dataset
from neuroloc_ros.data.colmap import PIXEL_CENTRE, SFM_UNITS
from neuroloc_ros.data.matching import match_poses
from neuroloc_ros.errors import NeuroLocError

log = logging.getLogger(__name__)


def _fraction(text: str) -> float:
    value = positive_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"expected a share in (0, 1], got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc capture`."""
    parser = subparsers.add_parser(
        "capture",
        help="camera poses from images alone (structure from motion): a dataset to train and map on",
        description=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("source", type=Path, metavar="SOURCE", help="folder of images, video file or bag")
    parser.add_argument("out", type=Path, metavar="OUT", help="the dataset folder to write (new)")
    parser.add_argument(
        "--every", type=int, default=1, metavar="N", help="keep every Nth frame (%(default)s)"
    )
    parser.add_argument("--image-topic", default=bags.IMAGE_TOPIC, help="bag: image topic (%(default)s)")
    scale = parser.add_argument_group("metric scale")
    scale.add_argument(
        "--scale-from",
        nargs=3,
        metavar=("IMG_A", "IMG_B", "METRES"),
        help="two image names (as in OUT/images) and the measured distance between their cameras",
    )
    scale.add_argument(
        "--scale-topic",
        default=None,
        help=f"bag: ground-truth or odometry pose topic to align to (default {bags.GT_TOPIC} when present)",
    )
    scale.add_argument("--no-scale-topic", action="store_true", help="bag: ignore its pose topics")
    scale.add_argument(
        "--max-scale-residual",
        type=positive_float,
        default=DEFAULT_MAX_RESIDUAL,
        metavar="SHARE",
        help="refuse a Sim(3) whose RMS residual exceeds this share of the path's extent (%(default)s)",
    )
    scale.add_argument(
        "--max-gap-ms",
        type=positive_float,
        default=50.0,
        help="bag: largest time from an image to a pose on either side (%(default)s ms)",
    )
    sfm = parser.add_argument_group("structure from motion")
    sfm.add_argument("--camera-model", choices=CAMERA_MODELS, default="SIMPLE_RADIAL", help="(%(default)s)")
    sfm.add_argument(
        "--camera-params",
        default="",
        metavar="P,P,...",
        help="known intrinsics in COLMAP's order for --camera-model (held fixed); default: estimated",
    )
    sfm.add_argument("--threads", type=int, default=-1, help="CPU threads (default all)")
    sfm.add_argument("--max-image-size", type=int, default=1600, metavar="PX", help="(%(default)s)")
    sfm.add_argument(
        "--max-features", type=int, default=8192, metavar="N", help="SIFT per image (%(default)s)"
    )
    sfm.add_argument(
        "--peak-threshold",
        type=positive_float,
        default=0.0067,
        metavar="F",
        help="SIFT contrast threshold: lower finds more features in flat, low-contrast images (%(default)s)",
    )
    sfm.add_argument(
        "--min-inliers",
        type=int,
        default=30,
        metavar="N",
        help="matches an image needs to register (%(default)s; lower for images with few features)",
    )
    sfm.add_argument(
        "--exhaustive-max",
        type=int,
        default=100,
        metavar="N",
        help="match every pair up to N images, else sequential + anchors (%(default)s)",
    )
    sfm.add_argument(
        "--overlap", type=int, default=10, metavar="N", help="sequential: next N images (%(default)s)"
    )
    sfm.add_argument(
        "--anchor-every",
        type=int,
        default=10,
        metavar="N",
        help="sequential: every Nth image matched to all such",
    )
    sfm.add_argument(
        "--min-registered",
        type=_fraction,
        default=0.5,
        metavar="SHARE",
        help="refuse when fewer of the images register (%(default)s)",
    )
    sfm.add_argument("--seed", type=int, default=0, help="(%(default)s)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--keep-database", action="store_true", help="keep COLMAP's database.db in OUT")
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(func=run)


def _centres(reconstruction: Any, names: list[str]) -> np.ndarray:
    by_name = {im.name: im for im in reconstruction.images.values() if im.has_pose}
    return np.stack([np.asarray(by_name[name].projection_center(), dtype=np.float64) for name in names])


def _topic(args: argparse.Namespace, kind: str) -> str | None:
    if kind != "bag" or args.no_scale_topic:
        if args.scale_topic:
            raise NeuroLocError(
                f"{args.source}: --scale-topic needs a bag as SOURCE (and no --no-scale-topic)"
            )
        return None
    if args.scale_topic:
        return str(args.scale_topic)
    return bags.GT_TOPIC if bags.GT_TOPIC in bags.bag_topics(args.source) else None


def _align_to_topic(
    args: argparse.Namespace, topic: str, shots: list[Shot], reconstruction: Any
) -> tuple[Alignment, str]:
    where = f"{args.source}: {topic}"
    poses = bags.read_poses(args.source, topic)
    registered = {im.name for im in reconstruction.images.values() if im.has_pose}
    used = [shot for shot in shots if shot.name in registered and shot.stamp_ns is not None]
    match = match_poses(
        [int(shot.stamp_ns or 0) for shot in used],
        poses.stamps_ns,
        poses.positions,
        poses.orientations,
        round(args.max_gap_ms * 1e6),
    )
    names = [shot.name for shot, hit in zip(used, match.matched, strict=True) if hit]
    alignment = align(
        _centres(reconstruction, names), match.positions, max_residual=args.max_scale_residual, where=where
    )
    units = (
        f"metres (Sim(3) to {topic} of {args.source.name}: {alignment.inliers} of {alignment.pairs} "
        f"camera centres, RMS residual {alignment.rmse:.4g} m)"
    )
    return alignment, units


def _scale_from(args: argparse.Namespace, reconstruction: Any) -> tuple[float, str]:
    name_a, name_b, text = args.scale_from
    try:
        metres = float(text)
    except ValueError:
        raise NeuroLocError(f"--scale-from: METRES {text!r} is not a number") from None
    registered = {im.name: im for im in reconstruction.images.values() if im.has_pose}
    for name in (name_a, name_b):
        if name not in registered:
            raise NeuroLocError(f"{args.out}: --scale-from image {name} is not among the registered images")
    centres = _centres(reconstruction, [name_a, name_b])
    factor = scale_from_distance(centres[0], centres[1], metres, f"--scale-from {name_a} {name_b}")
    return factor, f"metres (--scale-from {name_a} {name_b} {metres:g} m)"


def _bag_camera(args: argparse.Namespace, model: str) -> tuple[str, str]:
    """COLMAP's camera model and parameters from the bag's CameraInfo (held fixed), else `model` estimated."""
    found = bags.first_camera_info(args.source, args.image_topic)
    if found is None:
        return model, ""
    info: Any = found[0]  # a typestore CameraInfo
    k = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    d = [float(v) for v in info.d]
    fx, fy, cx, cy = (float(v) for v in (k[0, 0], k[1, 1], k[0, 2] + PIXEL_CENTRE, k[1, 2] + PIXEL_CENTRE))
    if not any(d):
        return "PINHOLE", f"{fx!r},{fy!r},{cx!r},{cy!r}"
    if info.distortion_model in ("plumb_bob", "rational_polynomial") and not any(d[4:]):
        return "OPENCV", ",".join(repr(v) for v in (fx, fy, cx, cy, *d[:4]))
    if info.distortion_model == "equidistant" and len(d) == 4:
        return "OPENCV_FISHEYE", ",".join(repr(v) for v in (fx, fy, cx, cy, *d))
    log.info(
        "%s: CameraInfo's %s lens is not one COLMAP model: intrinsics estimated",
        args.source,
        info.distortion_model,
    )
    return model, ""


def _apply(reconstruction: Any, scale: float, rotation: np.ndarray, translation: np.ndarray) -> None:
    import pycolmap

    reconstruction.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation), translation))


def run(args: argparse.Namespace) -> int:
    """Capture SOURCE into OUT and print the summary."""
    kind = source_kind(args.source)
    topic = None if args.scale_from else _topic(args, kind)
    options = SfmOptions(
        camera_model=args.camera_model,
        camera_params=args.camera_params,
        threads=args.threads,
        max_image_size=args.max_image_size,
        max_features=args.max_features,
        peak_threshold=args.peak_threshold,
        min_inliers=args.min_inliers,
        exhaustive_max=args.exhaustive_max,
        overlap=args.overlap,
        anchor_every=args.anchor_every,
        min_registered=args.min_registered,
        seed=args.seed,
        verbose=args.verbose,
    )
    with staging(args.out, args.overwrite) as folder:
        start = time.perf_counter()
        shots = read_shots(args.source, folder / "images", every=args.every, image_topic=args.image_topic)
        frames_s = time.perf_counter() - start
        if kind == "bag" and not options.camera_params:
            options.camera_model, options.camera_params = _bag_camera(args, options.camera_model)
        names = [s.name for s in shots]
        result: SfmResult = run_sfm(folder / "images", names, folder / "work", options, str(args.source))
        result.seconds = {"frames": frames_s, **result.seconds}
        reconstruction = result.reconstruction
        start = time.perf_counter()
        scale_record: dict[str, object] = {"source": "none"}
        units = SFM_UNITS
        if args.scale_from:
            factor, units = _scale_from(args, reconstruction)
            _apply(reconstruction, factor, np.eye(3), np.zeros(3))
            scale_record = {"source": "--scale-from", "scale": factor}
        elif topic is not None:
            alignment, units = _align_to_topic(args, topic, shots, reconstruction)
            _apply(reconstruction, alignment.scale, alignment.rotation, alignment.translation)
            scale_record = {
                "source": topic,
                "scale": alignment.scale,
                "rms_residual_m": alignment.rmse,
                "extent_m": alignment.extent,
                "pairs": alignment.pairs,
                "inliers": alignment.inliers,
                "max_residual_share": args.max_scale_residual,
            }
        result.seconds["scale"] = time.perf_counter() - start
        registered = {im.name for im in reconstruction.images.values() if im.has_pose}
        summary: dict[str, object] = {
            "out": str(args.out),
            "images": len(shots),
            **summary_of(reconstruction),
            "units": units,
            "matching": result.matching,
            "pairs": result.pairs,
            "seconds": {k: round(v, 2) for k, v in result.seconds.items()},
        }
        record = {
            **summary,
            "source_path": str(args.source),
            "every": args.every,
            "scale": scale_record,
            "camera_model": args.camera_model,
            "unregistered": sorted(s.name for s in shots if s.name not in registered),
        }
        start = time.perf_counter()
        write_dataset(folder, reconstruction, units, record)
        if args.keep_database:
            (folder / "work" / "database.db").replace(folder / "database.db")
        import shutil

        shutil.rmtree(folder / "work", ignore_errors=True)
        summary["seconds"]["write"] = round(time.perf_counter() - start, 2)  # type: ignore[index]
    _print(summary, args.json)
    return 0


def _print(summary: dict[str, object], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    share = int(summary["registered"]) / max(1, int(summary["images"]))  # type: ignore[call-overload]
    seconds = summary["seconds"]
    assert isinstance(seconds, dict)
    print(f"captured {summary['out']}")
    print(f"  images registered:        {summary['registered']} of {summary['images']} ({share:.0%})")
    print(f"  points:                   {summary['points']}")
    print(f"  mean reprojection error:  {summary['mean_reprojection_error_px']:.3f} px")
    print(f"  mean track length:        {summary['mean_track_length']:.2f}")
    print(f"  units:                    {summary['units']}")
    print(f"  matching:                 {summary['matching']} ({summary['pairs']} pairs)")
    print("  seconds:                  " + ", ".join(f"{k} {v:.1f}" for k, v in seconds.items()))
    sys.stdout.flush()
