"""`neuroloc bench soak`: neuroloc_node served for N minutes at its sustained rate, with faults.

The node runs as its own process (gating and site map off, since the frames alternate between
scenes). After a warm-up, a short flood measures its sustained rate (poses per second with a frame
always waiting, as `bench node` does); the soak then plays frames at SOAK_FACTOR x that rate for N
minutes:
- mostly good rgb8 frames (--size, default 320 x 240), the bench image and crops of it, in turn;
- every BAD_EVERY-th frame a raw Image the node must reject (short data, a step shorter than a
  row, an unsupported encoding, a 1 x 16000 image, a 65500 x 65500 header without data);
- every --param-every seconds a live change through /neuroloc/set_parameters, from CHANGES in
  turn: valid ones (publish_grid, max_rate_hz) that must be accepted, invalid ones that must be
  refused;
- the node's RSS (VmRSS of /proc/PID/status) sampled every few seconds.
The run is cut into equal windows of at most 60 s (at least 2): per window the latency p50 / p99
of the poses (arrival - input stamp, system clock), the poses served and the median RSS. Then:
RSS growth = last window's median RSS - the first's (MB = 2^20 bytes), p99 drift = last window's
p99 / the first's - 1, the counts (frames sent; the node's own received / served / dropped /
rejected / failed / gated from /diagnostics, over the soak only; parameter changes accepted /
refused / not as expected) and crashes (1 when the node exited during the soak). Goals for a
10-minute run: RSS growth < 20 MB, p99 drift < 10 %, no crash. Exit status 1 after a crash.

Why 320 x 240 by default: with FastDDS's defaults a best-effort message over about 512 KB leaves
shared memory for UDP, where most are lost (here 30 of 40 640 x 480 rgb8 frames at 8 Hz, and none
of 433 KB or less), so the node would see only part of the rate the soak plays.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from neuroloc_ros.argtypes import positive_float, ros_domain_id
from neuroloc_ros.bench.machine import bench_json
from neuroloc_ros.bench.node import START_TIMEOUT_S, PoseMonitor, _warm_up, bench_image
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.node import heap
from neuroloc_ros.ros_client import NodeProcess, isolated_environment, node_command

SOAK_FACTOR = 0.9
MAX_MINUTES = 7 * 24 * 60
FLOOD_S = 4.0  # the first second of the flood is not counted
FLOOD_FACTOR, FLOOD_MIN_HZ, FLOOD_MAX_HZ = 2.5, 10.0, 100.0
BAD_EVERY = 8
GOOD_FRAMES = 4
DEFAULT_SIZE = (320, 240)
PARAM_EVERY_S = 10.0
RSS_EVERY_S = 2.0
WINDOW_MAX_S = 60.0
DIAGNOSTICS_NAME = "neuroloc: localizer"
NODE_COUNTS = ("received", "served", "dropped", "rejected", "failed", "gated")
# (parameter, value, whether the node must accept it), applied in turn.
CHANGES: tuple[tuple[str, Any, bool], ...] = (
    ("publish_grid", False, True),
    ("max_rate_hz", 500.0, True),
    ("max_rate_hz", -1.0, False),  # outside the declared range [0, 1000]
    ("publish_grid", True, True),
    ("max_rate_hz", 0.0, True),
    ("device", "tpu", False),  # not one of cpu, cuda, auto
    ("publish_grid", "yes", False),  # a string for a bool parameter
)
GOALS = {"rss_growth_mb": 20.0, "p99_drift_pct": 10.0, "crashes": 0}


def _image(height: int, width: int, encoding: str, step: int, data: bytes) -> Any:
    from sensor_msgs.msg import Image

    msg = Image(height=height, width=width, encoding=encoding, step=step)
    msg.data = data
    msg.header.frame_id = "camera"
    return msg


def good_frames(rgb: np.ndarray, count: int = GOOD_FRAMES) -> list[Any]:
    """`rgb` and count - 1 crops of it (85 %, 70 %, ... of each side) resized back, as rgb8 Images."""
    import cv2

    from msg_adapters.image import rgb_to_image

    h, w = rgb.shape[:2]
    images = [rgb]
    for k in range(1, count):
        ch, cw = int(h * (1.0 - 0.15 * k)), int(w * (1.0 - 0.15 * k))
        y, x = (h - ch) * k // count, (w - cw) * (count - k) // count
        images.append(cv2.resize(rgb[y : y + ch, x : x + cw], (w, h)))
    return [_image(h, w, "rgb8", *rgb_to_image(image, "rgb8")) for image in images]


def bad_frames(rgb: np.ndarray) -> list[tuple[str, Any]]:
    """(fault, Image) for each raw-image fault the node must reject without serving."""
    from msg_adapters.image import rgb_to_image

    h, w = rgb.shape[:2]
    step, data = rgb_to_image(rgb, "rgb8")
    short = step - 3
    return [
        ("short_data", _image(h, w, "rgb8", step, data[: len(data) // 2])),
        ("short_step", _image(h, w, "rgb8", short, data[: h * short])),
        ("bad_encoding", _image(h, w, "yuv_bogus", step, data)),
        ("extreme_aspect", _image(1, 16000, "rgb8", 48000, bytes(48000))),
        ("huge_header", _image(65500, 65500, "rgb8", 65500 * 3, b"")),
    ]


def rss_mb(pid: int) -> float | None:
    """The process's resident set size (VmRSS) in MB, None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


class SoakMonitor(PoseMonitor):
    """PoseMonitor plus the node's diagnostics and a client of its set_parameters service."""

    def __init__(self, domain: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        super().__init__(domain)
        self.diagnostics: tuple[float, dict[str, str]] = (0.0, {})  # (monotonic arrival, values)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)

    def _on_diagnostics(self, array: Any) -> None:
        for status in array.status:
            if status.name == DIAGNOSTICS_NAME:
                self.diagnostics = (time.monotonic(), {kv.key: kv.value for kv in status.values})

    def counts_after(self, moment: float, timeout: float = 5.0) -> dict[str, int]:
        """The node's counters from the first diagnostics published after `moment` (monotonic)."""
        deadline = time.monotonic() + timeout
        while self.diagnostics[0] <= moment and time.monotonic() < deadline:
            time.sleep(0.05)
        values = self.diagnostics[1]
        return {name: int(values.get(name, 0)) for name in NODE_COUNTS}

    def set_parameter(self, name: str, value: Any) -> Any:
        """Ask the node to set one parameter; a future of the SetParameters response."""
        return self.set_parameters_async(**{name: value})


@dataclass
class SoakLog:
    """What the soak did and saw, each with its monotonic time."""

    start: float = 0.0
    end: float = 0.0
    sent: list[tuple[float, bool]] = field(default_factory=list)  # (time, good frame)
    rss: list[tuple[float, float]] = field(default_factory=list)  # (time, MB)
    changes: list[dict[str, Any]] = field(default_factory=list)
    crashed_at: float | None = None


def _resolve(pending: list[tuple[Any, dict[str, Any]]], wait_s: float = 0.0) -> None:
    """Record the answers of the set_parameters calls that have come back (waiting up to wait_s)."""
    deadline = time.monotonic() + wait_s
    while pending:
        future, change = pending[0]
        if not future.done():
            if time.monotonic() >= deadline:
                return
            time.sleep(0.02)
            continue
        pending.pop(0)
        result = future.result().results[0]
        change["accepted"], change["reason"] = bool(result.successful), result.reason


def soak_image(size: tuple[int, int]) -> np.ndarray:
    """The bench image resized to size (width, height)."""
    import cv2

    return cv2.resize(bench_image(), size, interpolation=cv2.INTER_AREA)


def soak(
    monitor: SoakMonitor,
    proc: NodeProcess,
    rgb: np.ndarray,
    *,
    rate_hz: float,
    seconds: float,
    param_every: float,
) -> SoakLog:
    """Play the frame mix made from `rgb` at rate_hz for `seconds`, with parameter changes and RSS."""
    good, bad = good_frames(rgb), bad_frames(rgb)
    period, rss_every = 1.0 / rate_hz, min(RSS_EVERY_S, seconds / 8.0)
    log, pending = SoakLog(), []
    log.start = now = time.monotonic()
    end = log.start + seconds
    next_frame, next_rss, next_change, frame = now, now, now + param_every / 2.0, 0
    with tqdm(total=math.ceil(seconds), desc="soak", unit="s", file=sys.stderr, leave=False) as bar:
        while now < end:
            if proc.returncode is not None:
                log.crashed_at = now
                break
            if now >= next_rss:
                log.rss.append((now, rss_mb(proc.pid) or math.nan))
                bar.set_postfix(rss_mb=f"{log.rss[-1][1]:.0f}", poses=len(monitor.arrivals), refresh=False)
                next_rss += rss_every
            if now >= next_change:
                name, value, valid = CHANGES[len(log.changes) % len(CHANGES)]
                change = {"t": now, "name": name, "value": value, "valid": valid, "accepted": None}
                log.changes.append(change)
                pending.append((monitor.set_parameter(name, value), change))
                next_change += param_every
            _resolve(pending)
            if now >= next_frame:
                is_good = frame % BAD_EVERY != BAD_EVERY - 1
                monitor.msg = good[frame % len(good)] if is_good else bad[frame // BAD_EVERY % len(bad)][1]
                monitor.send()
                log.sent.append((now, is_good))
                frame += 1
                next_frame = max(next_frame + period, now)  # behind schedule: no burst to catch up
            bar.update(min(int(now - log.start), bar.total) - bar.n)
            time.sleep(max(0.0, min(next_frame, next_rss, next_change, end) - time.monotonic()))
            now = time.monotonic()
    log.end = min(now, end)
    _resolve(pending, wait_s=5.0)
    return log


def windows(log: SoakLog, arrivals: list[tuple[float, float, float]]) -> list[dict[str, Any]]:
    """Per window of the soak: frames sent, poses served, latency p50 / p99 and median RSS."""
    span = log.end - log.start
    count = max(2, math.ceil(span / WINDOW_MAX_S - 1e-9))
    out = []
    for k in range(count):
        lo, hi = log.start + span * k / count, log.start + span * (k + 1) / count
        last = k == count - 1  # the last window also takes the poses still in flight at the end

        def inside(t: float, lo: float = lo, hi: float = hi, last: bool = last) -> bool:
            return lo <= t < hi or (last and t >= hi)

        latencies = np.array([lat for t, lat, _ in arrivals if inside(t)]) * 1e3
        rss = [mb for t, mb in log.rss if inside(t) and not math.isnan(mb)]
        sent = [good for t, good in log.sent if inside(t)]
        out.append(
            {
                "window": k + 1,
                "start_s": round(lo - log.start, 2),
                "end_s": round(hi - log.start, 2),
                "sent": len(sent),
                "bad_sent": sent.count(False),
                "served": len(latencies),
                "latency_ms_p50": float(np.percentile(latencies, 50)) if len(latencies) else None,
                "latency_ms_p99": float(np.percentile(latencies, 99)) if len(latencies) else None,
                "rss_mb": statistics.median(rss) if rss else None,
            }
        )
    return out


def summary(
    log: SoakLog,
    arrivals: list[tuple[float, float, float]],
    node_counts: dict[str, int],
    exit_code: int | None,
) -> dict[str, Any]:
    """The soak's result: windows, RSS growth, p99 drift, counts, crashes and goals."""
    per_window = windows(log, arrivals)
    first, last = per_window[0], per_window[-1]
    growth = drift = None
    if first["rss_mb"] is not None and last["rss_mb"] is not None:
        growth = last["rss_mb"] - first["rss_mb"]
    if first["latency_ms_p99"] and last["latency_ms_p99"] is not None:
        drift = 100.0 * (last["latency_ms_p99"] / first["latency_ms_p99"] - 1.0)
    changes = log.changes
    counts = {
        "sent": len(log.sent),
        "bad_sent": sum(not good for _, good in log.sent),
        "poses": sum(w["served"] for w in per_window),
        **node_counts,
        "param_changes": len(changes),
        "param_accepted": sum(c["accepted"] is True for c in changes),
        "param_refused": sum(c["accepted"] is False for c in changes),
        "param_invalid_refused": sum(c["accepted"] is False and not c["valid"] for c in changes),
        "param_unexpected": sum(c["accepted"] is not c["valid"] for c in changes),
    }
    crashes = int(log.crashed_at is not None)
    return {
        "minutes": (log.end - log.start) / 60.0,
        "windows": per_window,
        "rss_growth_mb": growth,
        "p99_drift_pct": drift,
        "counts": counts,
        "crashes": crashes,
        "exit_code": exit_code,
        "goals_met": {
            "rss_growth_mb": growth is not None and growth < GOALS["rss_growth_mb"],
            "p99_drift_pct": drift is not None and drift < GOALS["p99_drift_pct"],
            "crashes": crashes == GOALS["crashes"],
        },
        "parameter_changes": [
            {k: c.get(k) for k in ("name", "value", "valid", "accepted", "reason")}
            | {"t_s": round(c["t"] - log.start, 2)}
            for c in changes
        ],
    }


def _sustained_hz(monitor: SoakMonitor) -> float:
    """Poses per second under a flood (after its first second), like `bench node`."""
    recent = [lat for _, lat, _ in monitor.arrivals[-5:]]
    estimate = 1.0 / max(statistics.median(recent), 1e-3)
    flood_hz = min(FLOOD_MAX_HZ, max(FLOOD_MIN_HZ, FLOOD_FACTOR * estimate))
    monitor.arrivals.clear()
    start = time.monotonic()
    monitor.play_counted(flood_hz, FLOOD_S, f"sustained rate (flood at {flood_hz:.0f} Hz)")
    end = time.monotonic()
    counted = [t for t, _, _ in monitor.arrivals if start + 1.0 <= t <= end]
    if not counted:
        raise NeuroLocError("neuroloc_node served no frame under the flood")
    return len(counted) / (end - start - 1.0)


def run_soak(
    model: Path,
    domain: int,
    *,
    minutes: float,
    threads: int = 1,
    rate_hz: float | None = None,
    param_every: float = PARAM_EVERY_S,
    size: tuple[int, int] = DEFAULT_SIZE,
) -> dict[str, Any]:
    """Start the node, warm it up, measure its rate, soak it; the summary (see the module's doc)."""
    seconds, rgb = 60.0 * minutes, soak_image(size)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # this process's side too
    # The soak's frames are not of the model's site: no map (models/demo.map would make every frame
    # a fallback), and the gate off, as in `bench node`.
    params = {"model_path": model, "map_path": "none", "num_threads": threads}
    params |= {"min_confidence": 0.0, "max_jump_m": 0.0, "max_jump_deg": 0.0}
    proc = NodeProcess(node_command(params), isolated_environment(domain))
    monitor = SoakMonitor(domain)
    exit_code = None
    try:
        monitor.msg = good_frames(rgb, 1)[0]
        _warm_up(monitor, proc)
        monitor.get_parameter("max_rate_hz", timeout=START_TIMEOUT_S)  # the parameter services are up
        sustained = _sustained_hz(monitor) if rate_hz is None else None
        rate = rate_hz or SOAK_FACTOR * sustained
        time.sleep(1.0)  # the frames of the flood are served or dropped by now
        before = monitor.counts_after(time.monotonic())
        monitor.arrivals.clear()
        every = min(param_every, seconds / len(CHANGES))
        with heap.settled():  # this process's full collections off the arrival times
            log = soak(monitor, proc, rgb, rate_hz=rate, seconds=seconds, param_every=every)
        time.sleep(1.0)  # the last poses arrive
        after = monitor.counts_after(time.monotonic(), timeout=0.0 if log.crashed_at else 5.0)
        arrivals = list(monitor.arrivals)
    finally:
        monitor.close()
        exit_code = proc.stop()
    result = summary(log, arrivals, {k: after[k] - before[k] for k in NODE_COUNTS}, exit_code)
    if log.crashed_at is not None:
        result["node_output_tail"] = proc.output().splitlines()[-20:]
    return {
        "model": str(model),
        "image_size": list(size),
        "rate_hz": rate,
        "sustained_hz": sustained,
        "bad_every": BAD_EVERY,
        "param_every_s": every,
        **result,
    }


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _table(r: dict[str, Any]) -> str:
    c, met = r["counts"], {k: "met" if v else "NOT met" for k, v in r["goals_met"].items()}
    rate = f"{r['rate_hz']:.1f} Hz"
    if r["sustained_hz"] is not None:
        rate += f" ({SOAK_FACTOR:g} x the sustained {r['sustained_hz']:.1f} Hz)"
    lines = [
        f"model: {r['model']}",
        f"soak {r['minutes']:.2f} min at {rate}; {'x'.join(map(str, r['image_size']))} rgb8, "
        f"1 frame in {r['bad_every']} bad; "
        f"a parameter change every {r['param_every_s']:.1f} s",
        "window   span s        sent   bad  served   p50 ms   p99 ms   RSS MB",
    ]
    for w in r["windows"]:
        lines.append(
            f"{w['window']:>6}   {w['start_s']:5.0f}-{w['end_s']:<5.0f} {w['sent']:7d} {w['bad_sent']:5d} "
            f"{w['served']:7d} {_fmt(w['latency_ms_p50'], '8.1f')} {_fmt(w['latency_ms_p99'], '8.1f')} "
            f"{_fmt(w['rss_mb'], '8.1f')}"
        )
    lines += [
        f"RSS growth      {_fmt(r['rss_growth_mb'], '+.1f')} MB "
        f"(goal < {GOALS['rss_growth_mb']:g} MB over 10 min: {met['rss_growth_mb']})",
        f"p99 drift       {_fmt(r['p99_drift_pct'], '+.1f')} % "
        f"(goal < {GOALS['p99_drift_pct']:g} % over 10 min: {met['p99_drift_pct']})",
        f"crashes         {r['crashes']} (goal 0: {met['crashes']}); exit status {r['exit_code']}",
        f"frames          sent {c['sent']} (bad {c['bad_sent']}), poses {c['poses']}; node: "
        + ", ".join(f"{k} {c[k]}" for k in NODE_COUNTS),
        f"parameters      {c['param_changes']} changes: {c['param_accepted']} accepted, "
        f"{c['param_refused']} refused ({c['param_invalid_refused']} invalid ones), "
        f"{c['param_unexpected']} not as expected",
    ]
    lines += [f"node output: {line.rstrip()}" for line in r.get("node_output_tail", [])]
    return "\n".join(lines)


def _cmd(args: argparse.Namespace) -> int:
    from neuroloc_ros.node.params import default_model_path

    model = Path(args.model or default_model_path())
    if not model.is_file():
        raise NeuroLocError(f"{model}: no such model file")
    if args.minutes > MAX_MINUTES:
        raise NeuroLocError(f"--minutes {args.minutes:g}: at most {MAX_MINUTES} (a week)")
    domain = args.domain_id if args.domain_id is not None else 150 + os.getpid() % 80
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
    except ValueError:
        size = ()
    if len(size) != 2 or min(size) < 16:
        raise NeuroLocError(f"--size {args.size!r}: expected WIDTHxHEIGHT, each >= 16")
    result = run_soak(
        model,
        domain,
        minutes=args.minutes,
        threads=args.threads,
        rate_hz=args.rate,
        param_every=args.param_every,
        size=size,
    )
    print(bench_json(result, indent=2) if args.json else _table(result))
    return 1 if result["crashes"] else 0


def register(benches: argparse._SubParsersAction) -> None:
    """Add `neuroloc bench soak`."""
    p = benches.add_parser(
        "soak", help="neuroloc_node for N minutes at its sustained rate: bad frames, parameter changes"
    )
    p.add_argument(
        "--minutes",
        type=positive_float,
        default=10.0,
        help=f"soak duration (default 10, at most {MAX_MINUTES})",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--model", type=Path, help="exported model (default: the bundled demo model)")
    p.add_argument(
        "--rate", type=positive_float, help=f"input rate in Hz (default {SOAK_FACTOR:g} x the measured one)"
    )
    p.add_argument(
        "--param-every",
        type=float,
        default=PARAM_EVERY_S,
        help=f"seconds between parameter changes (default {PARAM_EVERY_S:g}; shorter runs: "
        f"minutes x 60 / {len(CHANGES)})",
    )
    p.add_argument("--size", default="320x240", help="good frames' WIDTHxHEIGHT (default %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="the node's torch threads (default 1)")
    p.add_argument(
        "--domain-id", type=ros_domain_id, help="ROS_DOMAIN_ID for the run (default 150 + pid %% 80)"
    )
    p.set_defaults(func=_cmd)
