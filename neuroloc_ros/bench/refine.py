"""`neuroloc bench refine`: the refinement's cost per frame against the bare model, and the map's size.

In one run, on the images of a bag (default: the bundled demo bag at 640 x 480) with a model and its
site map (default: models/demo.pt and models/demo.map), each measured over every image, 3 rounds,
the median round reported:
- model_ms: the bare model (`Localizer.predict`);
- features_ms: the local features of the image (OpenCV, in this thread);
- refine_ms: candidates, matching, PnP + LM and the covariance, features given;
- locate_ms p50 / p90: the whole refined path as the node runs it (features beside the network);
- locate_ratio = locate p50 / model p50 (what refining costs over NeuroLoc alone);
- map: load time, file size and size per keyframe, extrapolated to 1,000 keyframes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from neuroloc_ros import bags
from neuroloc_ros.bench.machine import bench_json
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.resources import bundled

ROUNDS = 3


def bag_images(bag: Path, topic: str, count: int) -> list[np.ndarray]:
    """The first `count` images of a bag's topic, as RGB."""
    images = []
    for _, msg in bags.iter_messages(bag, topic):
        images.append(bags.rgb_of(msg))
        if len(images) == count:
            break
    if not images:
        raise NeuroLocError(f"{bag}: no image on {topic}")
    return images


def _timed(run: Any, images: list[np.ndarray], label: str) -> list[float]:
    times = []
    for rgb in tqdm(images, desc=label, unit="img", file=sys.stderr, leave=False):
        start = time.perf_counter()
        run(rgb)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def refine_timings(model: Path, site_map: Path, images: list[np.ndarray], threads: int) -> dict[str, Any]:
    """Every figure of the module docstring, median of ROUNDS rounds."""
    from neuroloc_ros.modelfile.localizer import Localizer
    from neuroloc_ros.modelfile.site_map import read_site_map
    from neuroloc_ros.sitemap.pipeline import RefinedLocalizer

    started = time.perf_counter()
    read_site_map(site_map)
    load_s = time.perf_counter() - started
    localizer = Localizer(model, num_threads=threads)  # its own probe would pick another count
    refined = RefinedLocalizer(localizer, site_map)
    try:
        refined.locate(images[0])  # warm-up: the first call pays one-time costs
        priors = [localizer.predict(rgb) for rgb in images]
        features = [refined.refiner.features(rgb) for rgb in images]
        rounds: dict[str, list[float]] = {
            "model": [],
            "features": [],
            "refine": [],
            "locate50": [],
            "locate90": [],
        }
        statuses: list[str] = []
        for r in range(ROUNDS):
            rounds["model"].append(statistics.median(_timed(localizer.predict, images, f"model {r + 1}")))
            rounds["features"].append(
                statistics.median(_timed(refined.refiner.features, images, f"features {r + 1}"))
            )
            refine_times = []
            for rgb, prior, found in zip(images, priors, features, strict=True):
                start = time.perf_counter()
                outcome = refined.refiner.refine(
                    rgb, prior.position[0], prior.orientation_wxyz[0], features=found
                )
                refine_times.append((time.perf_counter() - start) * 1e3)
                if r == 0:
                    statuses.append(outcome.status)
            rounds["refine"].append(statistics.median(refine_times))
            locate = _timed(refined.locate, images, f"locate {r + 1}")
            rounds["locate50"].append(float(np.percentile(locate, 50)))
            rounds["locate90"].append(float(np.percentile(locate, 90)))
    finally:
        refined.close()
    median = {k: statistics.median(v) for k, v in rounds.items()}
    site = refined.site_map
    size_mb = Path(site_map).stat().st_size / 1e6
    return {
        "model": str(model),
        "site_map": str(site_map),
        "images": len(images),
        "image_size": list(images[0].shape[1::-1]),
        "threads": threads,
        "runtime_threads": localizer.runtime_threads,
        "model_ms": median["model"],
        "features_ms": median["features"],
        "feature": site.feature,
        "refine_ms": median["refine"],
        "locate_ms_p50": median["locate50"],
        "locate_ms_p90": median["locate90"],
        "locate_ratio": median["locate50"] / median["model"],
        "refined_share": statuses.count("refined") / len(statuses),
        "map_load_s": load_s,
        "map_mb": size_mb,
        "map_keyframes": site.keyframes,
        "map_points": site.points,
        "map_mb_per_1000_keyframes": size_mb / site.keyframes * 1000,
        "rounds": ROUNDS,
    }


def _table(r: dict[str, Any]) -> str:
    width, height = r["image_size"]
    return "\n".join(
        [
            f"model: {r['model']}, map: {r['site_map']} ({r['feature']})",
            f"{r['images']} images {width}x{height}, {r['threads']} threads, median of {r['rounds']} rounds",
            f"bare model              {r['model_ms']:8.1f} ms",
            f"local features          {r['features_ms']:8.1f} ms",
            f"match + PnP + covariance{r['refine_ms']:8.1f} ms "
            f"(refined {100 * r['refined_share']:.0f} % of frames)",
            f"refined path (as node)  p50 {r['locate_ms_p50']:.1f}  p90 {r['locate_ms_p90']:.1f} ms "
            f"(p90 goal <= 60 ms); {r['locate_ratio']:.2f} x the bare model",
            f"map                     {r['map_mb']:.1f} MB, {r['map_keyframes']} keyframes, "
            f"{r['map_points']} points, loads in {r['map_load_s']:.2f} s (goal <= 2 s); "
            f"{r['map_mb_per_1000_keyframes']:.1f} MB per 1,000 keyframes (goal <= 50)",
        ]
    )


def _cmd(args: argparse.Namespace) -> int:
    from neuroloc_ros.sitemap.pipeline import default_map_path

    model = args.model or bundled("models/demo.pt")
    site_map = args.map or default_map_path(model)
    bag = args.bag or bundled("bags/demo")
    for path, what in ((model, "model"), (site_map, "site map"), (bag, "bag")):
        if not Path(path).exists():
            raise NeuroLocError(f"{path}: no such {what}")
    if args.images < 1:
        raise NeuroLocError(f"--images {args.images} must be at least 1")
    images = bag_images(Path(bag), args.image_topic, args.images)
    result = refine_timings(Path(model), Path(site_map), images, args.threads)
    result["cpu_count"] = os.cpu_count()
    print(bench_json(result, indent=2) if args.json else _table(result))
    return 0


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench refine`."""
    p = benches.add_parser("refine", help="the refinement's cost per frame against the bare model")
    p.add_argument("--model", type=Path, help="exported model (default: models/demo.pt)")
    p.add_argument("--map", type=Path, help="its site map (default: MODEL.map beside it)")
    p.add_argument("--bag", type=Path, help="images to time (default: the bundled demo bag)")
    p.add_argument("--image-topic", default=bags.IMAGE_TOPIC, help="%(default)s")
    p.add_argument("--images", type=int, default=30, help="images per round (%(default)s)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (%(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)
