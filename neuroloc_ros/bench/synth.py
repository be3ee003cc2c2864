"""`neuroloc bench synth`: render speed at 320 x 240, and the full synth (PNG, pose files) against it."""

import argparse
import tempfile
import time
from pathlib import Path

from neuroloc_ros.bench.machine import bench_json


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench synth`."""
    parser = benches.add_parser("synth", help="synthetic scene renderer: frames/s, render only vs full synth")
    parser.add_argument(
        "--frames", type=int, default=100, help="frames per sequence (%(default)s, 3 sequences)"
    )
    parser.add_argument("--size", default="320x240", help="image size (%(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Time scene set-up, rendering alone, and `neuroloc synth` end to end, on the same frames."""
    from neuroloc_ros.synth.cli import parse_size
    from neuroloc_ros.synth.generate import SynthConfig, generate, plan

    width, height = parse_size(args.size)
    config = SynthConfig(frames=args.frames, width=width, height=height)
    start = time.perf_counter()
    planned = plan(config)
    setup_s = time.perf_counter() - start

    start = time.perf_counter()
    for light, (positions, rotations) in zip(planned.lighting, planned.paths, strict=True):
        for position, rotation in zip(positions, rotations, strict=True):
            planned.renderer.render(rotation, position, light)
    render_fps = 3 * args.frames / (time.perf_counter() - start)

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate(config, Path(tmp) / "out", progress=False)
        synth_fps = 3 * args.frames / (time.perf_counter() - start)

    result = {
        "size": f"{width}x{height}",
        "frames": 3 * args.frames,
        "scene_setup_s": round(setup_s, 3),
        "render_fps": round(render_fps, 1),
        "synth_fps": round(synth_fps, 1),
        "synth_vs_render": round(synth_fps / render_fps, 3),
    }
    if args.json:
        print(bench_json(result))
    else:
        print(
            f"synth bench at {result['size']}, {result['frames']} frames: render {render_fps:.1f} frames/s, "
            f"full synth (scene set-up, PNG + pose files) {synth_fps:.1f} frames/s, "
            f"ratio {result['synth_vs_render']:.3f}; scene set-up {setup_s:.2f} s"
        )
    return 0
