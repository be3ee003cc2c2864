"""`neuroloc bench model`: exported model vs bare ResNet34, Hebbian efficient vs reference, bf16 vs fp32.

Latencies are medians of interleaved runs in one process (batch 1, `--threads`). Each Hebbian case
(one training step: forward with write + backward) runs in its own subprocess; its peak memory is
the rise of the kernel's resident-set high-water mark (VmHWM, reset through /proc/self/clear_refs
after set-up) over the resident set just before the step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HEBBIAN_DIM = 2048
HEBBIAN_BATCHES = (1, 32, 128)
# The reference's forward and backward hold about this many B x D x D float32 tensors at once.
REFERENCE_COPIES = 5
REFERENCE_MEMORY_SHARE = 0.3
DEFAULT_IMAGES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "7scenes-sample"


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def hebbian_case(impl: str, batch: int, threads: int, repeats: int) -> dict[str, float]:
    """One Hebbian training step at D = 2048 (run in a fresh process): median ms and peak MB."""
    import torch

    from neuroloc_ros.model.hebbian import HebbianStorage, materialised_forward

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    module = HebbianStorage(HEBBIAN_DIM)
    forward = module if impl == "efficient" else lambda f, write: materialised_forward(module, f, write)
    f = torch.relu(torch.randn(batch, HEBBIAN_DIM)).requires_grad_()

    def step() -> None:
        forward(f, True).sum().backward()

    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current resident set
    before = _status_kb("VmRSS")
    step()
    peak_mb = (_status_kb("VmHWM") - before) / 1024
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append((time.perf_counter() - start) * 1e3)
    return {"ms": statistics.median(times), "peak_mb": peak_mb}


def _run_case(impl: str, batch: int, threads: int) -> dict[str, float]:
    repeats = 20 if impl == "efficient" else 3
    code = (
        "import json; from neuroloc_ros.bench.model import hebbian_case; "
        f"print(json.dumps(hebbian_case({impl!r}, {batch}, {threads}, {repeats})))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _available_bytes() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    return 0


def bench_hebbian(threads: int) -> dict[str, Any]:
    """Efficient module vs materialising reference for each batch size."""
    available = _available_bytes()
    cases: dict[str, Any] = {}
    for batch in HEBBIAN_BATCHES:
        eff = _run_case("efficient", batch, threads)
        case: dict[str, Any] = {"efficient_ms": eff["ms"], "efficient_peak_mb": eff["peak_mb"]}
        need = REFERENCE_COPIES * batch * HEBBIAN_DIM**2 * 4
        if need > REFERENCE_MEMORY_SHARE * available:
            case["reference_skipped"] = (
                f"needs about {need / 2**30:.1f} GiB, more than {REFERENCE_MEMORY_SHARE:.0%} of the "
                f"{available / 2**30:.1f} GiB available"
            )
        else:
            ref = _run_case("reference", batch, threads)
            case |= {
                "reference_ms": ref["ms"],
                "reference_peak_mb": ref["peak_mb"],
                "speedup": ref["ms"] / eff["ms"],
            }
        cases[str(batch)] = case
    return {
        "dim": HEBBIAN_DIM,
        "step": "training step: forward with write + backward, float32",
        "peak_memory": "VmHWM rise over VmRSS in a fresh subprocess per case",
        "batches": cases,
    }


def _latency(fns: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Median ms of each callable, run interleaved so drifts in machine load hit all alike."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def _images(folder: Path, size: int) -> tuple[np.ndarray, str]:
    import cv2

    files = sorted(folder.rglob("*.color.*"))[:16] if folder.is_dir() else []
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in files]
    frames = [cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in frames if f is not None]
    if frames and len({f.shape for f in frames}) == 1:
        return np.stack(frames), f"{len(frames)} frames from {folder}"
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (8, size, size, 3), dtype=np.uint8), (0, 0), 4)
    return smooth, "8 blurred-noise images (no real frames found)"


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything; returns the JSON object."""
    import torch
    from tqdm import tqdm

    from msg_adapters.pose import rotation_error_deg
    from neuroloc_ros.checkpoint import load_checkpoint
    from neuroloc_ros.export import export_checkpoint, export_untrained
    from neuroloc_ros.inference import Localizer
    from neuroloc_ros.model.preprocess import IMAGENET_MEAN, IMAGENET_STD
    from neuroloc_ros.model.resnet import ResNetEncoder

    torch.set_num_threads(args.threads)
    stages = tqdm(total=4, desc="bench model", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for precision in ("fp32", "bf16"):
            out = Path(tmp) / f"{precision}.pt"
            if args.checkpoint:
                paths[precision] = export_checkpoint(load_checkpoint(args.checkpoint), out, precision)
            else:
                paths[precision] = export_untrained(out, input_size=args.size, precision=precision)
        stages.update()
        models = {p: Localizer(path) for p, path in paths.items()}
        size = models["fp32"].input_size
        backbone = torch.jit.script(ResNetEncoder("resnet34", 1000).eval())
        rgb = torch.randint(0, 256, (1, size, size, 3), dtype=torch.uint8)
        normalised = (
            rgb.permute(0, 3, 1, 2).float() / 255 - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        ) / (torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        with torch.inference_mode():
            ms = _latency(
                {
                    "full": lambda: models["fp32"].module(rgb),
                    "backbone": lambda: backbone(normalised),
                    "bf16": lambda: models["bf16"].module(rgb),
                },
                args.rounds,
            )
        stages.update()
        frames, source = _images(args.images, size)
        fp32, bf16 = (models[p].predict(frames) for p in ("fp32", "bf16"))
        stages.update()
        hebbian = bench_hebbian(args.threads)
        stages.update()
    stages.close()
    return {
        "threads": args.threads,
        "input_size": size,
        "weights": str(args.checkpoint)
        if args.checkpoint
        else "random (untrained neuroloc/resnet34, D 2048)",
        "full_ms": ms["full"],
        "backbone_ms": ms["backbone"],
        "ratio": ms["full"] / ms["backbone"],
        "bf16_ms": ms["bf16"],
        "bf16_speedup": ms["full"] / ms["bf16"],
        "bf16_images": source,
        "bf16_max_dt_m": float(np.abs(bf16.position - fp32.position).max()),
        "bf16_max_dq_deg": float(rotation_error_deg(fp32.orientation_wxyz, bf16.orientation_wxyz).max()),
        "hebbian": hebbian,
    }


def _table(result: dict[str, Any]) -> str:
    lines = [
        f"weights: {result['weights']}; {result['threads']} threads, {result['input_size']} px, batch 1",
        f"full model (fp32)   {result['full_ms']:8.1f} ms",
        f"bare ResNet34       {result['backbone_ms']:8.1f} ms   ratio {result['ratio']:.2f}",
        f"full model (bf16)   {result['bf16_ms']:8.1f} ms   speedup {result['bf16_speedup']:.2f}x",
        f"bf16 vs fp32 on {result['bf16_images']}: max |dt| {result['bf16_max_dt_m']:.4f} m, "
        f"max dq {result['bf16_max_dq_deg']:.3f} deg",
        f"Hebbian D={result['hebbian']['dim']} ({result['hebbian']['step']}):",
        "     B   efficient ms   peak MB   reference ms   peak MB   speedup",
    ]
    for batch, case in result["hebbian"]["batches"].items():
        row = f"{batch:>6} {case['efficient_ms']:14.2f} {case['efficient_peak_mb']:9.1f}"
        if "reference_skipped" in case:
            row += f"   reference skipped: {case['reference_skipped']}"
        else:
            row += f" {case['reference_ms']:14.1f} {case['reference_peak_mb']:9.1f} {case['speedup']:9.1f}x"
        lines.append(row)
    lines.append(f"peak memory: {result['hebbian']['peak_memory']}")
    return "\n".join(lines)


def _cmd(args: argparse.Namespace) -> int:
    from neuroloc_ros.errors import NeuroLocError

    if args.checkpoint and not args.checkpoint.is_file():
        raise NeuroLocError(f"{args.checkpoint}: no such checkpoint file")
    result = run(args)
    print(json.dumps(result, indent=2) if args.json else _table(result))
    return 0


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench model`."""
    p = benches.add_parser("model", help="latency, Hebbian memory/speed and bf16 accuracy of the network")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--size", type=int, default=256, help="input size of the untrained model (default 256)")
    p.add_argument("--rounds", type=int, default=30, help="timed runs per model (default 30)")
    p.add_argument("--checkpoint", type=Path, help="trained checkpoint to use instead of random weights")
    p.add_argument("--images", type=Path, default=DEFAULT_IMAGES, help="folder with *.color.* frames")
    p.set_defaults(func=_cmd)
