"""`neuroloc bench bag`: bag-eval's frames/s against the bare model's batched throughput.

Both run in one process on the same images: bag-eval end to end over the bag (read, decode,
batched inference, prediction bag; its streaming time, without start-up and report), and the
bare model (`Localizer.predict`) on the already decoded images in batches of the same size.
Rounds alternate, and so does which side goes first in a round; each side keeps its best round,
and the median of the rounds' ratios is printed beside the ratio of the bests. Default: a
generated bag of 640x480 JPEG CompressedImages with ground truth, and an untrained resnet18 model
with the paper's 256 px input (D = 512), frozen as `neuroloc export` writes it. Decoding already
runs in bag-eval's prefetch thread, beside inference; on a machine whose cores all run inference
it still takes their CPU time (JPEG decoding, about 2 ms a frame here), which weighs more the
smaller the model's input.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from neuroloc_ros import bags
from neuroloc_ros.bench.machine import bench_json

GOAL_RATIO = 0.95


def generated_bag(path: Path, frames: int) -> Path:
    """A bag of textured 640x480 JPEG images at 10 Hz with a ground-truth pose per image."""
    from neuroloc_ros import bags

    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    with bags.BagWriter(path) as bag:
        bag.add_topic(bags.IMAGE_TOPIC, bags.COMPRESSED_IMAGE)
        bag.add_topic(bags.GT_TOPIC, bags.POSE_STAMPED)
        for i in range(frames):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            rgb = np.roll(base, i, axis=1).repeat(8, axis=0).repeat(8, axis=1)
            bag.write(bags.IMAGE_TOPIC, stamp, bags.compressed_image_msg(rgb, stamp, "camera"))
            pose = bags.pose_stamped_msg([0.1 * i, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], stamp, "map")
            bag.write(bags.GT_TOPIC, stamp, pose)
    return path


def bare_seconds(model: Path, images: np.ndarray, batch_size: int) -> float:
    """Seconds for the bare model to predict every image in batches (after one warm-up pass)."""
    from neuroloc_ros.modelfile.localizer import Localizer

    localizer = Localizer(model)
    localizer.set_online_memory(False)
    localizer.predict(images[:batch_size])
    localizer.predict(images[:batch_size])
    start = time.perf_counter()
    for i in range(0, len(images), batch_size):
        localizer.predict(images[i : i + batch_size])
    return time.perf_counter() - start


def measure(bag: Path, model: Path, image_topic: str, batch_size: int, rounds: int) -> dict[str, Any]:
    """Best frames/s of each side over rounds (each side first in every other one), and their ratio."""
    from neuroloc_ros import bags
    from neuroloc_ros.bag_eval import bag_eval

    images = np.stack([bags.rgb_of(m) for _, m in bags.iter_messages(bag, image_topic)])
    bare, ours = [], []
    with tempfile.TemporaryDirectory(prefix="neuroloc_bench_bag_") as tmp:
        for r in range(rounds):
            # The sides take turns going first, so that a drift of the machine's load favours neither.
            for side in ("bare", "ours") if r % 2 == 0 else ("ours", "bare"):
                if side == "bare":
                    bare.append(len(images) / bare_seconds(model, images, batch_size))
                    continue
                result = bag_eval(
                    bag,
                    model,
                    image_topic,
                    None,
                    Path(tmp) / f"round{r}",
                    batch_size=batch_size,
                    progress=False,
                    print_table=False,
                )
                ours.append(result.frames / result.seconds)
    best_bare, best_ours = max(bare), max(ours)
    return {
        "bench": "bag",
        "frames": len(images),
        "image_size": list(images.shape[1:3][::-1]),
        "batch_size": batch_size,
        "rounds": rounds,
        "bag_eval_fps": best_ours,
        "bare_model_fps": best_bare,
        "ratio": best_ours / best_bare,
        "median_round_ratio": float(np.median(np.array(ours) / np.array(bare))),
        "goal_ratio": GOAL_RATIO,
        "bag_eval_fps_rounds": ours,
        "bare_model_fps_rounds": bare,
    }


def _cmd_bench_bag(args: argparse.Namespace) -> int:
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.build import export_untrained
    from neuroloc_ros.modelfile.contract import ExportOptions

    if args.frames < 1 or args.rounds < 1 or args.batch_size < 1:
        raise NeuroLocError("bench bag: --frames, --rounds and --batch-size must be at least 1")
    with tempfile.TemporaryDirectory(prefix="neuroloc_bench_bag_") as tmp:
        bag = args.bag or generated_bag(Path(tmp) / "bench_bag", args.frames)
        model = args.model or export_untrained(
            Path(tmp) / "model.pt",
            backbone="resnet18",
            feat_dim=512,
            input_size=256,
            options=ExportOptions(frozen=True),  # what `neuroloc export` writes
        )
        result = measure(bag, model, args.image_topic, args.batch_size, args.rounds)
    result["bag"] = str(args.bag) if args.bag else f"generated ({args.frames} JPEG 640x480)"
    result["model"] = str(args.model) if args.model else "untrained resnet18, D 512, 256 px, frozen"
    if args.json:
        print(bench_json(result))
        return 0
    print(f"bag: {result['bag']}; model: {result['model']}; batch {args.batch_size}")
    print(f"bare model (decoded images, batched): {result['bare_model_fps']:.1f} frames/s")
    print(f"bag-eval (read + decode + infer + write): {result['bag_eval_fps']:.1f} frames/s")
    verdict = "meets" if result["ratio"] >= GOAL_RATIO else "misses"
    print(
        f"ratio bag-eval / bare: {result['ratio']:.3f} of the best rounds ({verdict} the goal {GOAL_RATIO}), "
        f"median of the rounds' ratios {result['median_round_ratio']:.3f}"
    )
    return 0


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench bag`."""
    parser = benches.add_parser("bag", help="bag-eval frames/s vs the bare model's batched throughput")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--bag", type=Path, help="a bag to use instead of the generated one")
    parser.add_argument("--model", type=Path, help="an exported model instead of the untrained one")
    parser.add_argument("--image-topic", default=bags.IMAGE_TOPIC, help="%(default)s")
    parser.add_argument("--frames", type=int, default=160, help="frames of the generated bag (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, help="%(default)s")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per side (%(default)s)")
    parser.set_defaults(func=_cmd_bench_bag)
