"""`neuroloc bench node`: neuroloc_node measured across processes, the way ros2_benchmark does.

This process plays one 640 x 480 rgb8 image into the node's `image` topic and monitors
`~/pose`; latency = arrival time - input stamp (both the system clock). In one run:
- model_ms: the bare exported model's forward time on the same image in this process (median
  of runs before and after the node's phases, after a warm-up);
- the node, started as its own process and warmed up, fed at 5 Hz: latency p50 / p90 / max;
- then a flood (2.5x the model's rate, 10..100 Hz): poses per second after its first second
  (sustained_hz); rate_ratio = sustained_hz x model_ms / 1000 (1.0: the node adds nothing);
- convert_ms: Image message fields -> torch tensor, median.
With `--map SITE.map` the node's phases run twice, NeuroLoc alone (map_path none) and refined
against the map, on the first image of `--bag` (default: the bundled demo bag, 640 x 480), and
both are printed ("refined" in the JSON).

Every phase counts the frames sent against the frames the node received (its /diagnostics
`received`): what is lost in the middleware (`transport_lost`) is reported apart from the node's
own drops (`node_dropped`, newer frames replacing one it had not started). `--raw 640x480,1280x720`
(the default) then plays raw rgb8 frames of each size at `--raw-hz` (10 Hz), best effort, into a
node of its own: sent, received, transport loss, node drops and latency per size ("raw" in the
JSON). Both processes read the shipped Fast DDS profile (config/fastdds_images.xml) unless
FASTRTPS_DEFAULT_PROFILES_FILE is set; `--dds-profile PATH` names another, `--no-dds-profile`
runs on Fast DDS's defaults, for comparison.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from neuroloc_ros import bags
from neuroloc_ros.argtypes import ros_domain_id
from neuroloc_ros.bench.machine import bench_json
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.node import heap
from neuroloc_ros.resources import bundled
from neuroloc_ros.ros_client import (
    NODE_NAME,
    SHIPPED,
    DdsProfile,
    ImagePlayer,
    NodeProcess,
    dds_profile_in,
    isolated_environment,
    node_command,
    transport_counts,
)

LATENCY_HZ = 5.0
DEFAULT_IMAGE = (
    Path(__file__).resolve().parents[2].parent
    / "shared/data/7scenes-sample/stairs/seq-01/frame-000000.color.jpg"
)
START_TIMEOUT_S = 180.0
# TorchScript's profiling executor reaches its optimised graph only after several runs on one
# input shape (the first are many times slower), so both sides warm up on that many frames.
WARM_UP_RUNS = 10
# Flood input rate = this many times the bare model's rate (10..100 Hz): a frame always waits.
FLOOD_FACTOR = 2.5
RAW_SIZES = "640x480,1280x720"
RAW_HZ = 10.0
RAW_FRAMES = 100


def bench_image() -> np.ndarray:
    """A real 640 x 480 frame when the shared fixture is there, else a fixed random image."""
    import cv2

    if DEFAULT_IMAGE.is_file():
        bgr = cv2.resize(cv2.imread(str(DEFAULT_IMAGE)), (640, 480))
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)


def convert_ms(rgb: np.ndarray, runs: int = 200) -> float:
    """Median time of sensor_msgs/Image fields -> RGB array -> torch tensor (the model's input)."""
    import torch
    from sensor_msgs.msg import Image

    from msg_adapters.image import message_to_rgb, rgb_to_image

    step, data = rgb_to_image(rgb, "rgb8")
    msg = Image(height=rgb.shape[0], width=rgb.shape[1], encoding="rgb8", step=step)
    msg.data = data
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        pixels = message_to_rgb(msg)
        torch.from_numpy(pixels)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


class BareModel:
    """The exported model run directly in this process, warmed up, timed in several batches."""

    def __init__(self, model: Path, rgb: np.ndarray, threads: int) -> None:
        from neuroloc_ros.modelfile.localizer import Localizer

        # The node's thread count (Localizer's probe would pick its own, and `predict` keeps to it).
        self.localizer, self.rgb, self.times = Localizer(model, num_threads=threads), rgb, []
        self._run(WARM_UP_RUNS, "bare model warm-up", keep=False)

    def sample(self, runs: int) -> None:
        """Time `runs` more forward passes (ms)."""
        self._run(runs, "bare model", keep=True)

    def _run(self, runs: int, label: str, keep: bool) -> None:
        # In a worker thread (predict sets its torch thread count there), as the node runs inference.
        def work() -> None:
            for _ in tqdm(range(runs), desc=label, file=sys.stderr, leave=False):
                start = time.perf_counter()
                self.localizer.predict(self.rgb)
                if keep:
                    self.times.append((time.perf_counter() - start) * 1e3)

        worker = threading.Thread(target=work)
        worker.start()
        worker.join()

    @property
    def median_ms(self) -> float:
        """Median forward time so far."""
        return statistics.median(self.times)


class PoseMonitor(ImagePlayer):
    """The bench's side: an image publisher (best effort, depth 1) and a ~/pose subscriber (latencies)."""

    def __init__(self, domain: int, dds_profile: DdsProfile = SHIPPED) -> None:
        super().__init__(
            "neuroloc_bench", domain, image_topic="image", node=NODE_NAME, dds_profile=dds_profile
        )

    def play_counted(self, hz: float, seconds: float, label: str) -> dict[str, Any]:
        """Publish at `hz` for `seconds` with a progress bar; sent against the node's counters."""
        count = int(hz * seconds)
        before = self.node_counters(newer_than=time.monotonic())
        with tqdm(total=count, desc=label, unit="frame", file=sys.stderr, leave=False) as bar:
            self.play(hz, count, lambda: bar.update(1))
        return {"count": count, "before": before}

    def counted(self, played: dict[str, Any]) -> dict[str, Any]:
        """`transport_counts` of a `play_counted`, from a /diagnostics report sent from now on."""
        return transport_counts(
            played["count"], played["before"], self.node_counters(newer_than=time.monotonic())
        )


def _warm_up(monitor: PoseMonitor, proc: NodeProcess) -> None:
    """Feed the node until it has served WARM_UP_RUNS poses; fail if it exits or never answers."""
    with tqdm(total=WARM_UP_RUNS, desc="node warm-up", file=sys.stderr, leave=False):
        monitor.warm_up(proc, WARM_UP_RUNS, START_TIMEOUT_S)


def node_timings(
    model: Path,
    rgb: np.ndarray,
    domain: int,
    *,
    threads: int,
    frames: int,
    flood_hz: float,
    flood_s: float,
    site_map: Path | None = None,
    dds_profile: DdsProfile = SHIPPED,
) -> tuple[dict[str, Any], np.ndarray]:
    """Latency summary and every latency (ms) at 5 Hz, and the sustained rate under a flood.

    Each phase's frames are counted against the node's `received` (`latency_transport`,
    `flood_transport`: sent, received, transport loss, node drops).
    """
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    params = {"model_path": model, "num_threads": threads, "map_path": site_map or "none"}
    # The bench measures latency: the gate (which holds back unverified poses) is off.
    params |= {"min_confidence": 0.0, "max_jump_m": 0.0, "max_jump_deg": 0.0}
    proc = NodeProcess(node_command(params), isolated_environment(domain, dds_profile))
    monitor = PoseMonitor(domain, dds_profile)
    try:
        monitor.set_image(rgb)
        _warm_up(monitor, proc)
        time.sleep(1.0)
        monitor.arrivals.clear()
        with heap.settled():  # this process's full collections off the arrival times
            played = monitor.play_counted(LATENCY_HZ, frames / LATENCY_HZ, f"latency at {LATENCY_HZ:g} Hz")
            time.sleep(2.0)
            latency_transport = monitor.counted(played)
            latencies = np.array([lat for _, lat, _ in monitor.arrivals]) * 1e3
            if len(latencies) == 0:
                raise NeuroLocError(
                    f"neuroloc_node served no frame at 5 Hz ({_loss_words(latency_transport)})"
                )
            monitor.arrivals.clear()
            start = time.monotonic()
            played = monitor.play_counted(flood_hz, flood_s, f"flood at {flood_hz:.0f} Hz")
            end = time.monotonic()
        counted = [t for t, _, _ in monitor.arrivals if start + 1.0 <= t <= end]
        time.sleep(1.0)
        flood_transport = monitor.counted(played)
    finally:
        monitor.close()
        proc.stop()
    summary = {
        "latency_ms_p50": float(np.percentile(latencies, 50)),
        "latency_ms_p90": float(np.percentile(latencies, 90)),
        "latency_ms_max": float(latencies.max()),
        "latency_frames": len(latencies),
        "latency_transport": latency_transport,
        "sustained_hz": len(counted) / max(end - start - 1.0, 1e-6),
        "flood_hz": flood_hz,
        "flood_transport": flood_transport,
    }
    return summary, latencies


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'640x480,1280x720' -> [(640, 480), (1280, 720)]; 'none' or '' -> []."""
    if text.strip().lower() in {"", "none"}:
        return []
    sizes = []
    for item in text.split(","):
        try:
            width, height = (int(v) for v in item.lower().strip().split("x"))
        except ValueError:
            raise NeuroLocError(f"--raw: {item!r} is not WIDTHxHEIGHT (e.g. 640x480)") from None
        if not (16 <= width <= 7680 and 16 <= height <= 4320):
            raise NeuroLocError(f"--raw: {item!r} is outside 16x16 .. 7680x4320")
        sizes.append((width, height))
    return sizes


def raw_transport(
    model: Path,
    rgb: np.ndarray,
    domain: int,
    sizes: list[tuple[int, int]],
    *,
    threads: int,
    hz: float = RAW_HZ,
    frames: int = RAW_FRAMES,
    dds_profile: DdsProfile = SHIPPED,
) -> list[dict[str, Any]]:
    """Raw rgb8 frames of each size at `hz`, best effort, into a node of its own: one row per size."""
    import cv2

    if not sizes:
        return []
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    params = {"model_path": model, "num_threads": threads, "map_path": "none"}
    params |= {"min_confidence": 0.0, "max_jump_m": 0.0, "max_jump_deg": 0.0}
    proc = NodeProcess(node_command(params), isolated_environment(domain, dds_profile))
    player = PoseMonitor(domain, dds_profile)
    rows = []
    try:
        # A small frame first: discovery and the model's warm-up, not counted.
        player.set_image(cv2.resize(rgb, (160, 120)))
        with tqdm(total=WARM_UP_RUNS, desc="raw: node warm-up", file=sys.stderr, leave=False):
            player.warm_up(proc, WARM_UP_RUNS, START_TIMEOUT_S)
        for width, height in sizes:
            frame = np.ascontiguousarray(cv2.resize(rgb, (width, height)))
            label = f"raw {width}x{height} at {hz:g} Hz"
            with tqdm(total=frames, desc=label, unit="frame", file=sys.stderr, leave=False) as bar:
                row = player.measure(frame, hz, frames, lambda: bar.update(1))
            proc.check_alive()
            rows.append(row)
    finally:
        player.close()
        proc.stop()
    return rows


def _loss_words(t: dict[str, Any]) -> str:
    return (
        f"sent {t['sent']}, node received {t['received']}: transport lost {t['transport_lost']} "
        f"({100 * t['transport_loss']:.1f}%), node dropped {t['node_dropped']}"
    )


def plot(path: Path, latencies: np.ndarray, result: dict[str, Any]) -> None:
    """Histogram of the 5 Hz latencies against the bare model's forward time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(latencies, bins=20, color="tab:blue", alpha=0.8, label="node: arrival - input stamp")
    ax.axvline(result["model_ms"], color="tab:red", label=f"bare model {result['model_ms']:.0f} ms")
    ax.set_xlabel("latency (ms)")
    ax.set_ylabel("frames")
    ax.set_title(
        f"neuroloc_node at 5 Hz; flood: {result['sustained_hz']:.1f} Hz, "
        f"rate_ratio {result['rate_ratio']:.2f}"
    )
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bench_model(args: argparse.Namespace, tmp: Path) -> Path:
    """--model, or an untrained ResNet34 (D 2048, 256 px) exported into `tmp`."""
    if args.model is None:
        from neuroloc_ros.modelfile.build import export_untrained

        print("exporting an untrained ResNet34 D=2048 input-256 model ...", file=sys.stderr)
        return export_untrained(tmp / "model.pt", backbone="resnet34", feat_dim=2048, input_size=256)
    if not Path(args.model).is_file():
        raise NeuroLocError(f"{args.model}: no such model file")
    return Path(args.model)


def _cmd(args: argparse.Namespace) -> int:
    if args.threads < 1:  # the node's 0 (probe at load) would leave the bare model no count to match
        raise NeuroLocError(f"bench node: --threads must be at least 1, got {args.threads}")
    if not (0.1 <= args.raw_hz <= 1000.0) or args.raw_frames < 1:
        raise NeuroLocError("bench node: --raw-hz must be within 0.1..1000 and --raw-frames at least 1")
    sizes = parse_sizes(args.raw)
    if args.raw_only and not sizes:
        raise NeuroLocError("bench node: --raw-only needs sizes in --raw")
    profile: DdsProfile = None if args.no_dds_profile else (args.dds_profile or SHIPPED)
    rgb = bench_image() if args.map is None else first_bag_image(args.bag or bundled("bags/demo"))
    domain = args.domain_id if args.domain_id is not None else 150 + os.getpid() % 80

    def raw_rows(model: Path) -> list[dict[str, Any]]:
        kwargs = {"threads": args.threads, "hz": args.raw_hz, "frames": args.raw_frames}
        return raw_transport(model, rgb, domain, sizes, dds_profile=profile, **kwargs)

    result: dict[str, Any] = {"dds_profile": dds_profile_in(isolated_environment(domain, profile))}
    result["model"] = str(args.model) if args.model else "untrained resnet34 D=2048 input 256"
    if args.raw_only:
        with tempfile.TemporaryDirectory(prefix="neuroloc_bench_node_") as tmp:
            result["raw"] = raw_rows(_bench_model(args, Path(tmp)))
        lines = [f"model: {result['model']}", *_raw_lines(result)]
        print(bench_json(result, indent=2) if args.json else "\n".join(lines))
        return 0
    with tempfile.TemporaryDirectory(prefix="neuroloc_bench_node_") as tmp:
        model = _bench_model(args, Path(tmp))
        # Bare-model runs before and after the node's phases, so that load drift hits both sides.
        bare = BareModel(model, rgb, args.threads)
        bare.sample(args.rounds // 2)
        flood_hz = min(100.0, max(10.0, FLOOD_FACTOR * 1000.0 / bare.median_ms))
        maps = [None] if args.map is None else [None, Path(args.map)]
        phases = [
            node_timings(
                model,
                rgb,
                domain,
                threads=args.threads,
                frames=args.frames,
                flood_hz=flood_hz,
                flood_s=args.flood_s,
                site_map=site_map,
                dds_profile=profile,
            )
            for site_map in maps
        ]
        (node, latencies), refined = phases[0], (phases[1][0] if len(phases) > 1 else None)
        bare.sample(args.rounds - args.rounds // 2)
        result["raw"] = raw_rows(model)
    model_ms = bare.median_ms
    result |= {**node, "model_ms": model_ms, "convert_ms": convert_ms(rgb)}
    result["rate_ratio"] = node["sustained_hz"] * model_ms / 1000.0
    if refined is not None:
        result["refined"] = {**refined, "site_map": str(args.map)}
    if args.plot:
        plot(args.plot, latencies, result)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(bench_json(result, indent=2))
    else:
        print(_table(result))
    return 0


def _raw_lines(result: dict[str, Any]) -> list[str]:
    raw, profile = result.get("raw", []), result.get("dds_profile")
    if not raw:
        return []
    lines = [
        f"raw rgb8 frames, best effort, same host (Fast DDS profile: {profile or 'none, the defaults'}):"
    ]
    for r in raw:
        latency = (
            "no pose"
            if r["latency_ms_p50"] is None
            else f"p50 {r['latency_ms_p50']:.1f}  p90 {r['latency_ms_p90']:.1f}  "
            f"max {r['latency_ms_max']:.1f} ms"
        )
        lines.append(
            f"  {r['size']:>9} at {r['hz']:g} Hz  sent {r['sent']}  received {r['received']}  "
            f"transport loss {r['transport_lost']} ({100 * r['transport_loss']:.1f}%; goal <= 1%)  "
            f"node dropped {r['node_dropped']}  latency {latency}"
        )
    return lines


def _table(r: dict[str, Any]) -> str:
    return "\n".join(
        [
            f"model: {r['model']}",
            f"bare model forward      {r['model_ms']:8.1f} ms (median)",
            f"Image -> tensor         {r['convert_ms']:8.3f} ms (640x480 rgb8; goal <= 2)",
            f"latency at 5 Hz         p50 {r['latency_ms_p50']:.1f}  p90 {r['latency_ms_p90']:.1f}  "
            f"max {r['latency_ms_max']:.1f} ms ({r['latency_frames']} frames; "
            f"p50 - model_ms = {r['latency_ms_p50'] - r['model_ms']:.1f} ms, goal <= 10)",
            f"  frames at 5 Hz        {_loss_words(r['latency_transport'])}",
            f"sustained under flood   {r['sustained_hz']:8.2f} Hz (input {r['flood_hz']:.0f} Hz)",
            f"  frames in the flood   {_loss_words(r['flood_transport'])}",
            f"rate_ratio              {r['rate_ratio']:8.3f} (sustained_hz x model_ms / 1000; goal >= 0.9)",
            *_refined_lines(r.get("refined")),
            *_raw_lines(r),
        ]
    )


def _refined_lines(refined: dict[str, Any] | None) -> list[str]:
    if refined is None:
        return []
    return [
        f"refined ({refined['site_map']}):",
        f"  latency at 5 Hz       p50 {refined['latency_ms_p50']:.1f}  p90 {refined['latency_ms_p90']:.1f}  "
        f"max {refined['latency_ms_max']:.1f} ms (p90 goal <= 60)",
        f"  sustained under flood {refined['sustained_hz']:8.2f} Hz",
    ]


def first_bag_image(bag: Path) -> np.ndarray:
    """The first image of a bag's default image topic, as RGB."""
    for _, msg in bags.iter_messages(Path(bag), bags.IMAGE_TOPIC):
        return bags.rgb_of(msg)
    raise NeuroLocError(f"{bag}: no image on {bags.IMAGE_TOPIC}")


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench node`."""
    p = benches.add_parser("node", help="end-to-end latency and sustained rate of neuroloc_node")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--model", type=Path, help="exported model (default: untrained ResNet34, D 2048, 256 px)")
    p.add_argument("--frames", type=int, default=50, help="frames played at 5 Hz (default 50)")
    p.add_argument("--flood-s", type=float, default=10.0, help="flood duration in seconds (default 10)")
    p.add_argument("--rounds", type=int, default=20, help="timed bare-model runs (default 20)")
    p.add_argument("--threads", type=int, default=1, help="torch threads, node and bare model (default 1)")
    p.add_argument("--plot", type=Path, help="also write a latency histogram PNG here")
    p.add_argument("--map", type=Path, help="also time the node refining against this site map")
    p.add_argument("--bag", type=Path, help="with --map: the bag whose first image is played (demo bag)")
    p.add_argument(
        "--domain-id", type=ros_domain_id, help="ROS_DOMAIN_ID for the run (default 150 + pid %% 80)"
    )
    p.add_argument(
        "--raw",
        default=RAW_SIZES,
        metavar="WxH,...",
        help="raw rgb8 frame sizes played into the node at --raw-hz, best effort "
        f"('none': skip; default {RAW_SIZES})",
    )
    p.add_argument(
        "--raw-hz", type=float, default=RAW_HZ, help=f"rate of the raw frames (default {RAW_HZ:g})"
    )
    p.add_argument(
        "--raw-frames", type=int, default=RAW_FRAMES, help=f"raw frames per size (default {RAW_FRAMES})"
    )
    p.add_argument("--raw-only", action="store_true", help="only the raw-frame transport rows")
    profile = p.add_mutually_exclusive_group()
    profile.add_argument(
        "--dds-profile",
        type=Path,
        help="Fast DDS profiles file of both processes (default: config/fastdds_images.xml unless "
        "FASTRTPS_DEFAULT_PROFILES_FILE is set)",
    )
    profile.add_argument(
        "--no-dds-profile", action="store_true", help="Fast DDS's defaults in both processes (for comparison)"
    )
    p.set_defaults(func=_cmd)
