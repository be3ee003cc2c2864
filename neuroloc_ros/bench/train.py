"""`neuroloc bench train`: images/s of the training step fed by the default loader vs from memory.

On a rendered synthetic scene (320 x 240, two training sequences), a Trainer with the default
loader settings (decoded images cached in memory, crops in the loader, jitter and normalisation
on the device) runs full training steps from its DataLoader; the same step then runs on uint8
batches already in memory. Rounds alternate between the two so that load on a shared machine
hits both alike. The ratio loader / in-memory is the goal (>= 0.9); the one-off set-up (decode +
resize of every training image into the cache, building the model) is reported separately.

Then the precision ratio: the same in-memory steps (resnet18, D 256, --precision-size px, batch
--precision-batch) with `precision: bf16` (autocast + channels-last) against fp32, at the same thread
count, alternating rounds; bf16 / fp32 images per second is the goal (>= 1.8). Skipped, and said so,
on a CPU without native bfloat16.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

from neuroloc_ros.bench.machine import bench_json


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench train`."""
    parser = benches.add_parser("train", help="training step: default loader vs tensors in memory (images/s)")
    parser.add_argument("--input-size", type=int, default=128, help="crop size (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, help="%(default)s")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per round and mode (%(default)s)")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (%(default)s)")
    parser.add_argument("--variant", default="neuroloc", help="%(default)s (resnet18, D = 256)")
    parser.add_argument(
        "--precision-size", type=int, default=96, help="crop size of the precision ratio (%(default)s)"
    )
    parser.add_argument(
        "--precision-batch", type=int, default=32, help="batch of the precision ratio (%(default)s)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Render a scene, build a Trainer, time loader-fed and in-memory steps in alternation."""
    from neuroloc_ros.data import open_dataset
    from neuroloc_ros.model import ModelConfig
    from neuroloc_ros.synth.generate import SynthConfig, generate
    from neuroloc_ros.training.config import TrainConfig
    from neuroloc_ros.training.trainer import Trainer

    per_round = args.steps * args.batch_size
    frames = max(32, per_round)  # per sequence; two training sequences
    model = ModelConfig(variant=args.variant, backbone="resnet18", feat_dim=256, input_size=args.input_size)
    cfg = TrainConfig(model=model, batch_size=args.batch_size, lr=1e-4, validation="none")
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene"
        generate(SynthConfig(seed=0, frames=frames, width=320, height=240), scene, progress=False)
        start = time.perf_counter()
        train_set = open_dataset("7scenes", scene, "train")
        trainer = Trainer(cfg, train_set, None, Path(tmp) / "run", progress=False)
        cache_s = time.perf_counter() - start
        trainer.seed_epoch(0)
        memory = list(itertools.islice(iter(trainer.loader), args.steps))
        trainer.step(*memory[0])  # warm-up
        loader_s = memory_s = 0.0
        for _ in range(args.rounds):
            batches = iter(trainer.loader)
            start = time.perf_counter()
            for _ in range(args.steps):
                trainer.step(*next(batches))
            loader_s += time.perf_counter() - start
            start = time.perf_counter()
            for images, targets in memory:
                trainer.step(images, targets)
            memory_s += time.perf_counter() - start
        trainer.close()
        precision = precision_ratio(args, train_set, Path(tmp))
    images = args.rounds * per_round
    result = {
        "input_size": args.input_size,
        "batch_size": args.batch_size,
        "images_timed_per_mode": images,
        "cached": trainer.train_images.cached,
        "num_workers": trainer.loader.num_workers,
        "setup_s": round(cache_s, 2),
        "loader_images_per_s": round(images / loader_s, 2),
        "memory_images_per_s": round(images / memory_s, 2),
        "ratio": round(memory_s / loader_s, 3),
        **precision,
    }
    if args.json:
        print(bench_json(result))
    else:
        print(
            f"train bench at {args.input_size}x{args.input_size}, batch {args.batch_size}, "
            f"{images} images per mode: default loader {result['loader_images_per_s']} images/s, "
            f"tensors in memory {result['memory_images_per_s']} images/s, ratio {result['ratio']} "
            f"(goal >= 0.9); set-up (image cache, model) {cache_s:.1f} s, workers {result['num_workers']}"
        )
        if "bf16_fp32_ratio" in precision:
            p = precision
            print(
                f"precision at {args.precision_size} px, batch {args.precision_batch}, "
                f"{p['threads']} threads, fp32 {p['fp32_images_per_s']} images/s, "
                f"bf16 {p['bf16_images_per_s']} images/s: "
                f"bf16/fp32 {p['bf16_fp32_ratio']} (goal >= 1.8)"
            )
        else:
            print(f"precision ratio skipped: {precision['bf16_skipped']}")
    return 0


def precision_ratio(args: argparse.Namespace, train_set: object, tmp: Path) -> dict[str, object]:
    """bf16 / fp32 images per second of in-memory training steps at the same thread count."""
    import torch

    from neuroloc_ros.model import ModelConfig
    from neuroloc_ros.training.config import TrainConfig
    from neuroloc_ros.training.precision import cpu_has_bf16
    from neuroloc_ros.training.trainer import Trainer

    if not cpu_has_bf16():
        return {"bf16_skipped": "this CPU has no native bfloat16 (AVX512-BF16, AMX or Arm BF16)"}
    model = ModelConfig(
        variant=args.variant, backbone="resnet18", feat_dim=256, input_size=args.precision_size
    )
    trainers, batches = {}, {}
    for name in ("fp32", "bf16"):
        cfg = TrainConfig(
            model=model,
            batch_size=args.precision_batch,
            lr=1e-4,
            validation="none",
            precision=name,
            device="cpu",
        )
        trainers[name] = Trainer(cfg, train_set, None, tmp / name, progress=False)
        trainers[name].seed_epoch(0)
        batches[name] = list(itertools.islice(iter(trainers[name].loader), args.steps))
        trainers[name].step(*batches[name][0])  # warm-up
    seconds = dict.fromkeys(trainers, 0.0)
    for _ in range(args.rounds):
        for name, trainer in trainers.items():
            start = time.perf_counter()
            for images, targets in batches[name]:
                trainer.step(images, targets)
            seconds[name] += time.perf_counter() - start
    for trainer in trainers.values():
        trainer.close()
    images = args.rounds * sum(len(b[0]) for b in batches["fp32"])
    return {
        "threads": torch.get_num_threads(),
        "fp32_images_per_s": round(images / seconds["fp32"], 2),
        "bf16_images_per_s": round(images / seconds["bf16"], 2),
        "bf16_fp32_ratio": round(seconds["fp32"] / seconds["bf16"], 3),
    }
