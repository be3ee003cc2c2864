"""`neuroloc bench model`: each exported form against the sgemm peak and the bare backbone; Hebbian.

In one process and one JSON: the sgemm peak (a 2048 x 2048 float32 matrix product), the bare
backbone and the full model in each runtime and precision (neuroloc_ros.bench.candidates: fp32
frozen and not, bf16, ONNX Runtime fp32, int8), each in ms per image at batch 1 with the ratio to
the bare backbone in its own precision, and for fp32 the share of the sgemm peak its FLOPs reach.
Latencies are medians (and minima) of interleaved runs (`--threads`), so that the machine's load
hits all alike; the share of the peak compares the medians (and the minima) of the same rounds.
The outputs of bf16, ONNX Runtime and int8 are compared with fp32's on real frames. The shipped
model (models/demo.pt) and every `--model FILE` are timed through Localizer in each precision it
runs in (`shipped`: auto, fp32, bf16, as-stored; a frozen or ONNX file only in its own). The Hebbian
storage's efficient training step is compared with the reference: each case (one training step:
forward with write + backward) runs in its own subprocess; its peak memory is the rise of the
kernel's resident-set high-water mark (VmHWM, reset through /proc/self/clear_refs after set-up)
over the resident set just before the step.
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

from neuroloc_ros.argtypes import int_in
from neuroloc_ros.bench.machine import bench_json
from neuroloc_ros.model.config import BACKBONES
from neuroloc_ros.resources import bundled

HEBBIAN_DIM = 2048
HEBBIAN_BATCHES = (1, 32, 128)
# The reference's forward and backward hold about this many B x D x D float32 tensors at once.
REFERENCE_COPIES = 5
REFERENCE_MEMORY_SHARE = 0.3
SGEMM_N = 2048
WARMUP = 3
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


def _latency(fns: dict[str, Callable[[], object]], rounds: int) -> dict[str, dict[str, float]]:
    """{"median": {name: ms}, "min": {name: ms}} of each callable, run interleaved.

    Interleaving makes drifts in the machine's load hit all alike; WARMUP calls each come first
    (TorchScript's profiling executor optimises on the second).
    """
    for fn in fns.values():
        for _ in range(WARMUP):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {
        "median": {name: statistics.median(t) for name, t in times.items()},
        "min": {name: min(t) for name, t in times.items()},
    }


def _images(folder: Path, size: int) -> tuple[np.ndarray, str]:
    import cv2

    files = sorted(folder.rglob("*.color.*"))[:16] if folder.is_dir() else []
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in files]
    frames = [cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in frames if f is not None]
    if frames and len({f.shape for f in frames}) == 1:
        return np.stack(frames), f"{len(frames)} frames from {folder}"
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(8)]
    return np.stack(
        [cv2.GaussianBlur(n, (0, 0), 4) for n in noise]
    ), "8 blurred-noise images (no real frames)"


def _calibration(frames: np.ndarray) -> list[np.ndarray]:
    """The frames and their mirror images: at least MIN_CALIBRATION_FRAMES views for int8."""
    from neuroloc_ros.modelfile.int8 import MIN_CALIBRATION_FRAMES

    views = list(frames) + [np.ascontiguousarray(f[:, ::-1]) for f in frames]
    while len(views) < MIN_CALIBRATION_FRAMES:
        views += views
    return views


def _output_gap(reference: Any, other: Any) -> dict[str, float]:
    from msg_adapters.pose import rotation_error_deg

    return {
        "max_dt_m": float(np.abs(other.position - reference.position).max()),
        "max_dq_deg": float(rotation_error_deg(reference.orientation_wxyz, other.orientation_wxyz).max()),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything; returns the JSON object."""
    import torch
    from tqdm import tqdm

    from neuroloc_ros.bench.candidates import BACKBONE_OF, Candidate, backbones, exported_models, model_gflop
    from neuroloc_ros.modelfile.int8 import network_inputs
    from neuroloc_ros.training.precision import cpu_has_bf16

    torch.set_num_threads(args.threads)
    bf16 = cpu_has_bf16()
    stages = tqdm(total=4 if args.hebbian else 3, desc="bench model", file=sys.stderr)
    frames, source = _images(args.images, args.size)
    calibration = _calibration(frames)
    with tempfile.TemporaryDirectory() as tmp:
        untrained = {"backbone": args.backbone, "feat_dim": args.feat_dim, "input_size": args.size}
        models = exported_models(
            Path(tmp), args.checkpoint, untrained, calibration, threads=args.threads, bf16=bf16
        )
        reference = models["fp32"]
        meta = reference.metadata
        size, backbone = reference.input_size, meta["backbone"]
        norm = meta["normalization"]
        normalised = torch.from_numpy(network_inputs(list(frames[:1]), size, norm["mean"], norm["std"])[0])
        calibration_inputs = network_inputs(calibration, size, norm["mean"], norm["std"])
        candidates = backbones(backbone, normalised, calibration_inputs, threads=args.threads, bf16=bf16)
        stages.update()
        image = np.ascontiguousarray(
            np.random.default_rng(1).integers(0, 256, (1, size, size, 3), dtype=np.uint8)
        )
        for name, model in models.items():
            candidates[name] = Candidate(lambda model=model: model.predict(image))
        a, b = torch.randn(SGEMM_N, SGEMM_N), torch.randn(SGEMM_N, SGEMM_N)
        candidates["sgemm"] = Candidate(lambda: a @ b)
        with torch.inference_mode():
            ms = _latency({name: c.run for name, c in candidates.items()}, args.rounds)
        stages.update()
        predictions = {name: model.predict(frames) for name, model in models.items()}
        stages.update()
    shipped = shipped_models(args.model, args.threads, args.rounds)
    if args.checkpoint is not None:  # the forms above of a shipped file's own weights: how far it is
        fastest = min(models, key=lambda name: ms["median"][name])
        for path, row in shipped.items():
            if Path(path).resolve() == Path(args.checkpoint).resolve():
                row["auto_vs_fastest_export"] = row["median_ms"]["auto"] / ms["median"][fastest]
                row["fastest_export"] = fastest
    hebbian = bench_hebbian(args.threads) if args.hebbian else None
    if args.hebbian:
        stages.update()
    stages.close()
    gflop = model_gflop(meta["model_config"], backbone, size)
    sgemm_gflop = 2 * SGEMM_N**3 / 1e9
    rows = {}
    for name in models:
        row = {stat: ms[stat][name] for stat in ms}
        row["backbone"] = BACKBONE_OF[name]
        row["ratio_to_backbone"] = ms["median"][name] / ms["median"][BACKBONE_OF[name]]
        row["ratio_to_backbone_min"] = ms["min"][name] / ms["min"][BACKBONE_OF[name]]
        if name in ("fp32", "fp32_frozen", "ort_fp32"):
            for stat in ms:
                peak = sgemm_gflop / ms[stat]["sgemm"]
                row[f"share_of_sgemm_peak_{stat}"] = gflop["full"] / ms[stat][name] / peak
        rows[name] = row
    accuracy = {
        name: _output_gap(predictions["fp32"], p) for name, p in predictions.items() if name != "fp32"
    }
    return {
        "threads": args.threads,
        "input_size": size,
        "weights": str(args.checkpoint)
        if args.checkpoint
        else "random (untrained neuroloc/resnet34, D 2048)",
        "rounds": args.rounds,
        "gflop": gflop,
        "sgemm": {
            "n": SGEMM_N,
            "median_ms": ms["median"]["sgemm"],
            "gflops_median": sgemm_gflop / ms["median"]["sgemm"] * 1e3,
            "gflops_best": sgemm_gflop / ms["min"]["sgemm"] * 1e3,
        },
        "backbones": {n: {stat: ms[stat][n] for stat in ms} for n in candidates if n.startswith("backbone")},
        "models": rows,
        "output_gap_to_fp32": accuracy,
        "output_gap_images": source,
        "goals": {
            "fp32_frozen_share_of_sgemm_peak": rows["fp32_frozen"]["share_of_sgemm_peak_median"],
            "fp32_frozen_share_goal": 0.75,
            "int8_speedup_over_fp32_frozen": ms["median"]["fp32_frozen"] / ms["median"]["int8"],
            "int8_speedup_over_ort_fp32": ms["median"]["ort_fp32"] / ms["median"]["int8"],
            "int8_speedup_goal": 2.0,
            "uncertainty_cost": ms["median"]["fp32_frozen_uncertainty"] / ms["median"]["fp32_frozen"],
            "uncertainty_cost_goal": 1.3,
        },
        # the keys of the previous version of this benchmark
        "full_ms": ms["median"]["fp32"],
        "backbone_ms": ms["median"]["backbone_fp32"],
        "ratio": ms["median"]["fp32"] / ms["median"]["backbone_fp32"],
        "bf16_ms": ms["median"].get("bf16"),
        "bf16_speedup": ms["median"]["fp32_frozen"] / ms["median"]["bf16"] if bf16 else None,
        "hebbian": hebbian,
        "shipped": shipped,
    }


def shipped_models(files: list[Path], threads: int, rounds: int) -> dict[str, Any]:
    """Each file through Localizer in each precision it runs in: what runs, median / min ms per frame.

    `as_stored_vs_auto` is how much slower the file as written is than precision auto's choice;
    `load_log` what each Localizer said at load (kept out of stdout, which holds the JSON).
    """
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.localizer import Localizer
    from neuroloc_ros.modelfile.precision import AS_STORED, AUTO, PRECISION_CHOICES

    result = {}
    for path in files:
        loaded, said = {}, []
        for precision in PRECISION_CHOICES:
            try:
                loaded[precision] = Localizer(
                    path,
                    num_threads=threads,
                    precision=precision,
                    log=lambda _level, line, p=precision, out=said: out.append(f"{p}: {line}"),
                )
            except NeuroLocError:  # a frozen or ONNX file runs only in its own precision
                continue
        size = loaded[AS_STORED].input_size
        image = np.random.default_rng(1).integers(0, 256, (1, size, size, 3), dtype=np.uint8)
        ms = _latency({p: lambda loc=loc, rgb=image: loc.predict(rgb) for p, loc in loaded.items()}, rounds)
        result[str(path)] = {
            "stored": loaded[AS_STORED].stored_precision,
            "input_size": size,
            "runs_in": {p: loc.precision for p, loc in loaded.items()},
            "median_ms": ms["median"],
            "min_ms": ms["min"],
            "as_stored_vs_auto": ms["median"][AS_STORED] / ms["median"][AUTO],
            "load_log": said,
        }
    return result


def _table(result: dict[str, Any]) -> str:
    sgemm = result["sgemm"]
    lines = [
        f"weights: {result['weights']}; {result['threads']} threads, {result['input_size']} px, batch 1, "
        f"{result['rounds']} interleaved rounds (median / min ms)",
        f"sgemm {sgemm['n']}^3: {sgemm['gflops_median']:.0f} GFLOP/s (best {sgemm['gflops_best']:.0f}); "
        f"full model {result['gflop']['full']:.2f} GFLOP, backbone {result['gflop']['backbone']:.2f} GFLOP",
        "model          median     min   bare backbone (median)    ratio   share of sgemm peak",
    ]
    for name, row in result["models"].items():
        share = row.get("share_of_sgemm_peak_median")
        peak = f"{share:6.1%} (min {row['share_of_sgemm_peak_min']:.1%})" if share is not None else ""
        backbone = result["backbones"][row["backbone"]]["median"]
        lines.append(
            f"{name:12.24s} {row['median']:8.1f} {row['min']:7.1f}   {row['backbone']:21s} {backbone:7.1f}"
            f"   {row['ratio_to_backbone']:6.2f}   {peak}"
        )
    goals = result["goals"]
    lines.append(
        f"fp32 frozen: {goals['fp32_frozen_share_of_sgemm_peak']:.1%} of the sgemm peak (goal 75 %); "
        f"int8 {goals['int8_speedup_over_fp32_frozen']:.2f}x fp32 frozen, "
        f"{goals['int8_speedup_over_ort_fp32']:.2f}x ONNX Runtime fp32 (goal 2x); uncertainty outputs "
        f"cost {goals['uncertainty_cost']:.2f}x the frozen fp32 pass (goal <= 1.3)"
    )
    for name, gap in result["output_gap_to_fp32"].items():
        lines.append(
            f"{name} vs fp32 on {result['output_gap_images']}: max |dt| {gap['max_dt_m']:.4f} m, "
            f"max dq {gap['max_dq_deg']:.3f} deg"
        )
    for path, shipped in result["shipped"].items():
        times = ", ".join(f"{p} ({shipped['runs_in'][p]}) {ms:.1f}" for p, ms in shipped["median_ms"].items())
        lines.append(
            f"{path} (stored {shipped['stored']}, {shipped['input_size']} px) through Localizer, median ms: "
            f"{times}; as stored {shipped['as_stored_vs_auto']:.2f}x auto"
        )
        if "auto_vs_fastest_export" in shipped:
            lines.append(
                f"  auto is {shipped['auto_vs_fastest_export']:.2f}x the fastest form `neuroloc export` "
                f"makes of its weights ({shipped['fastest_export']}; goal <= 1.2x on AVX2-only CPUs)"
            )
    if result["hebbian"] is None:
        return "\n".join(lines)
    lines += [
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
        raise NeuroLocError(f"{args.checkpoint}: no such checkpoint or model file")
    args.model = [bundled("models/demo.pt"), *(args.model or [])]
    for path in args.model:
        if not path.is_file():
            raise NeuroLocError(f"{path}: no such model file")
    result = run(args)
    print(bench_json(result, indent=2) if args.json else _table(result))
    return 0


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench model`."""
    p = benches.add_parser(
        "model", help="latency of every exported form against the sgemm peak and the bare backbone; Hebbian"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int_in(1, 64), default=2, help="torch threads, 1 to 64 (default 2)")
    p.add_argument("--size", type=int, default=256, help="input size of the untrained model (default 256)")
    p.add_argument(
        "--backbone", choices=BACKBONES, default="resnet34", help="of the untrained model (%(default)s)"
    )
    p.add_argument("--feat-dim", type=int, default=2048, help="D of the untrained model (%(default)s)")
    p.add_argument("--rounds", type=int, default=30, help="timed runs per model (default 30)")
    p.add_argument(
        "--checkpoint",
        type=Path,
        help="trained checkpoint (or unfrozen model file, such as models/demo.pt) to use instead of random "
        "weights",
    )
    p.add_argument(
        "--model",
        type=Path,
        action="append",
        default=None,
        metavar="FILE",
        help="also time this exported file through Localizer in each precision (repeatable; the shipped "
        "models/demo.pt always)",
    )
    p.add_argument("--images", type=Path, default=DEFAULT_IMAGES, help="folder with *.color.* frames")
    p.add_argument(
        "--no-hebbian", dest="hebbian", action="store_false", help="skip the Hebbian storage cases (shorter)"
    )
    p.set_defaults(func=_cmd)
