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
from neuroloc_ros.ros_client import NodeProcess, RosClient, isolated_environment, node_command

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


class PoseMonitor(RosClient):
    """The bench's side: an image publisher and a ~/pose subscriber noting arrival latencies."""

    def __init__(self, domain: int) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image

        super().__init__("neuroloc_bench", domain)
        self.publisher = self.node.create_publisher(
            Image, "image", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        self.arrivals: list[tuple[float, float]] = []  # (monotonic arrival, latency s)
        self.node.create_subscription(
            PoseStamped,
            bags.POSE_TOPIC,
            self._on_pose,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
        )
        self.msg = Image()

    def _on_pose(self, pose: Any) -> None:
        now = time.time()
        stamp = pose.header.stamp.sec + 1e-9 * pose.header.stamp.nanosec
        self.arrivals.append((time.monotonic(), now - stamp))

    def set_image(self, rgb: np.ndarray) -> None:
        """Use `rgb` as the rgb8 image that `send` publishes."""
        from msg_adapters.image import rgb_to_image

        step, data = rgb_to_image(rgb, "rgb8")
        self.msg.height, self.msg.width, self.msg.encoding, self.msg.step = *rgb.shape[:2], "rgb8", step
        self.msg.data = data
        self.msg.header.frame_id = "camera"

    def send(self) -> None:
        """Publish the image stamped with the current system time."""
        now = time.time()
        self.msg.header.stamp.sec, self.msg.header.stamp.nanosec = int(now), int((now % 1.0) * 1e9)
        self.publisher.publish(self.msg)

    def play(self, hz: float, seconds: float, label: str) -> None:
        """Publish at `hz` for `seconds` (fresh stamp each time), with a progress bar."""
        count = int(hz * seconds)
        start = time.monotonic()
        for k in tqdm(range(count), desc=label, unit="frame", file=sys.stderr, leave=False):
            time.sleep(max(0.0, start + k / hz - time.monotonic()))
            self.send()


def _warm_up(monitor: PoseMonitor, proc: NodeProcess) -> None:
    """Feed the node until it has served WARM_UP_RUNS poses; fail if it exits or never answers."""
    deadline = time.monotonic() + START_TIMEOUT_S
    with tqdm(total=WARM_UP_RUNS, desc="node warm-up", file=sys.stderr, leave=False) as bar:
        while len(monitor.arrivals) < WARM_UP_RUNS:
            proc.check_alive()
            if time.monotonic() > deadline:
                raise NeuroLocError(
                    f"neuroloc_node served no {WARM_UP_RUNS} poses in {START_TIMEOUT_S:.0f} s"
                )
            monitor.send()
            time.sleep(0.2)
            bar.update(len(monitor.arrivals) - bar.n)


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
) -> tuple[dict[str, float], np.ndarray]:
    """Latency summary and every latency (ms) at 5 Hz, and the sustained rate under a flood."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    params = {"model_path": model, "num_threads": threads, "map_path": site_map or "none"}
    # The bench measures latency: the gate (which holds back unverified poses) is off.
    params |= {"min_confidence": 0.0, "max_jump_m": 0.0, "max_jump_deg": 0.0}
    proc = NodeProcess(node_command(params), isolated_environment(domain))
    monitor = PoseMonitor(domain)
    try:
        monitor.set_image(rgb)
        _warm_up(monitor, proc)
        time.sleep(1.0)
        monitor.arrivals.clear()
        with heap.settled():  # this process's full collections off the arrival times
            monitor.play(LATENCY_HZ, frames / LATENCY_HZ, f"latency at {LATENCY_HZ:g} Hz")
            time.sleep(2.0)
            latencies = np.array([lat for _, lat in monitor.arrivals]) * 1e3
            if len(latencies) == 0:
                raise NeuroLocError("neuroloc_node served no frame at 5 Hz")
            monitor.arrivals.clear()
            start = time.monotonic()
            monitor.play(flood_hz, flood_s, f"flood at {flood_hz:.0f} Hz")
            end = time.monotonic()
        counted = [t for t, _ in monitor.arrivals if start + 1.0 <= t <= end]
    finally:
        monitor.close()
        proc.stop()
    summary = {
        "latency_ms_p50": float(np.percentile(latencies, 50)),
        "latency_ms_p90": float(np.percentile(latencies, 90)),
        "latency_ms_max": float(latencies.max()),
        "latency_frames": len(latencies),
        "sustained_hz": len(counted) / max(end - start - 1.0, 1e-6),
        "flood_hz": flood_hz,
    }
    return summary, latencies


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


def _cmd(args: argparse.Namespace) -> int:
    if args.threads < 1:  # the node's 0 (probe at load) would leave the bare model no count to match
        raise NeuroLocError(f"bench node: --threads must be at least 1, got {args.threads}")
    rgb = bench_image() if args.map is None else first_bag_image(args.bag or bundled("bags/demo"))
    domain = args.domain_id if args.domain_id is not None else 150 + os.getpid() % 80
    with tempfile.TemporaryDirectory(prefix="neuroloc_bench_node_") as tmp:
        model = args.model
        if model is None:
            from neuroloc_ros.modelfile.build import export_untrained

            print("exporting an untrained ResNet34 D=2048 input-256 model ...", file=sys.stderr)
            model = export_untrained(
                Path(tmp) / "model.pt", backbone="resnet34", feat_dim=2048, input_size=256
            )
        elif not Path(model).is_file():
            raise NeuroLocError(f"{model}: no such model file")
        # Bare-model runs before and after the node's phases, so that load drift hits both sides.
        bare = BareModel(Path(model), rgb, args.threads)
        bare.sample(args.rounds // 2)
        flood_hz = min(100.0, max(10.0, FLOOD_FACTOR * 1000.0 / bare.median_ms))
        maps = [None] if args.map is None else [None, Path(args.map)]
        phases = [
            node_timings(
                Path(model),
                rgb,
                domain,
                threads=args.threads,
                frames=args.frames,
                flood_hz=flood_hz,
                flood_s=args.flood_s,
                site_map=site_map,
            )
            for site_map in maps
        ]
        (node, latencies), refined = phases[0], (phases[1][0] if len(phases) > 1 else None)
        bare.sample(args.rounds - args.rounds // 2)
    model_ms = bare.median_ms
    result: dict[str, Any] = {**node, "model_ms": model_ms, "convert_ms": convert_ms(rgb)}
    result["rate_ratio"] = node["sustained_hz"] * model_ms / 1000.0
    if refined is not None:
        result["refined"] = {**refined, "site_map": str(args.map)}
    result["model"] = str(args.model) if args.model else "untrained resnet34 D=2048 input 256"
    if args.plot:
        plot(args.plot, latencies, result)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(bench_json(result, indent=2))
    else:
        print(_table(result))
    return 0


def _table(r: dict[str, Any]) -> str:
    return "\n".join(
        [
            f"model: {r['model']}",
            f"bare model forward      {r['model_ms']:8.1f} ms (median)",
            f"Image -> tensor         {r['convert_ms']:8.3f} ms (640x480 rgb8; goal <= 2)",
            f"latency at 5 Hz         p50 {r['latency_ms_p50']:.1f}  p90 {r['latency_ms_p90']:.1f}  "
            f"max {r['latency_ms_max']:.1f} ms ({r['latency_frames']} frames; "
            f"p50 - model_ms = {r['latency_ms_p50'] - r['model_ms']:.1f} ms, goal <= 10)",
            f"sustained under flood   {r['sustained_hz']:8.2f} Hz (input {r['flood_hz']:.0f} Hz)",
            f"rate_ratio              {r['rate_ratio']:8.3f} (sustained_hz x model_ms / 1000; goal >= 0.9)",
            *_refined_lines(r.get("refined")),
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
    p.set_defaults(func=_cmd)
