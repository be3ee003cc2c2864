"""`neuroloc bench train`: images/s of the training step fed by the default loader vs from memory.

On a rendered synthetic scene (320 x 240, two training sequences), a Trainer with the default
loader settings (decoded images cached in memory, crops in the loader, jitter and normalisation
on the device) runs full training steps from its DataLoader; the same step then runs on uint8
batches already in memory. Rounds alternate between the two so that load on a shared machine
hits both alike. The ratio loader / in-memory is the goal (>= 0.9); the one-off set-up (decode +
resize of every training image into the cache, building the model) is reported separately.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench train`."""
    parser = benches.add_parser("train", help="training step: default loader vs tensors in memory (images/s)")
    parser.add_argument("--input-size", type=int, default=128, help="crop size (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, help="%(default)s")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per round and mode (%(default)s)")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (%(default)s)")
    parser.add_argument("--variant", default="neuroloc", help="%(default)s (resnet18, D = 256)")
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
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"train bench at {args.input_size}x{args.input_size}, batch {args.batch_size}, "
            f"{images} images per mode: default loader {result['loader_images_per_s']} images/s, "
            f"tensors in memory {result['memory_images_per_s']} images/s, ratio {result['ratio']} "
            f"(goal >= 0.9); set-up (image cache, model) {cache_s:.1f} s, workers {result['num_workers']}"
        )
    return 0
