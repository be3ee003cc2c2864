"""`neuroloc replay BAG --model M`: play a bag's images live through neuroloc_node and score it.

The node runs in its own process (or, with --no-start, is one already running). The bag's image
messages go into DDS as the recorded CDR bytes, at the recorded pace times --rate, or with
--lossless one at a time, each after the previous image's pose came back. A node started here has
a name of its own (neuroloc_replay_<pid>), so only its poses are read, never another publisher's
on /neuroloc/pose. Its poses on /<name>/pose and grid cells on /<name>/grid_cell (with --no-start,
the running node's /neuroloc/...) are matched to the images on header stamps; the report is
bag-eval's (`bag_scoring.write_outputs`) plus per-frame latency_ms and, in report.json's meta and
live.json, latency p50/p90/max, drop rate and input/output rates, and the images the node received
(its /diagnostics `received`) against those sent: `transport_lost` never reached the node (lost in
the middleware), `node_dropped` reached it and were replaced by newer ones before inference.

ROS isolation: a node started here runs on ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE from
the environment when they are set, else on a domain of its own (10 + pid % 90) with LOCALHOST
discovery. --no-start keeps the environment as it is, so that the running node is reachable.
Both the node started here and this process read the shipped Fast DDS profile
(config/fastdds_images.xml, a shared-memory segment that holds raw images) unless
FASTRTPS_DEFAULT_PROFILES_FILE names another (`ros_client.dds_environment`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from neuroloc_ros import bags
from neuroloc_ros.bag_scoring import (
    NEUROLOC_ALONE,
    RETRIEVAL_KEYFRAMES,
    Predictions,
    add_bag_arguments,
    gate_settings,
    resolve_ground_truth,
    write_outputs,
)
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.modelfile.site_map import read_site_map
from neuroloc_ros.node import heap
from neuroloc_ros.node.gating import GateSettings
from neuroloc_ros.ros_client import (
    NodeProcess,
    RosClient,
    dds_profile_in,
    isolated_environment,
    node_command,
    transport_counts,
)
from neuroloc_ros.sitemap.localize import Refiner
from neuroloc_ros.sitemap.pipeline import check_site_map, resolve_map_path
from neuroloc_ros.sitemap.thumbnails import thumbnail

LOG = logging.getLogger(__name__)
RUNNING_NODE = "neuroloc"  # the node --no-start talks to
START_TIMEOUT_S = 120.0
LOSSLESS_TIMEOUT_S = 30.0
DRAIN_S = 2.0


@dataclass
class Sent:
    """One image published: its bag time, header stamp and monotonic send time."""

    bag_time_ns: int
    stamp_ns: int
    sent_s: float


@dataclass
class Received:
    """Poses and grid cells from the node, keyed by header stamp, with arrival times.

    `poses` holds every frame's pose, the gated ones (on ~/pose_rejected, stamps in `rejected`) too.
    """

    poses: dict[int, tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict)
    rejected: set[int] = field(default_factory=set)
    unrefined: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """NeuroLoc's own poses of frames the node refined (~/pose_unrefined)."""
    grid_index: dict[int, int] = field(default_factory=dict)
    cond: threading.Condition = field(default_factory=threading.Condition)


def replay_node_name() -> str:
    """The name of a node this process starts: its own, so no other node's poses are taken for its."""
    return f"neuroloc_replay_{os.getpid()}"


def replay_node_command(
    model: Path,
    image_topic: str,
    compressed: bool,
    lossless: bool,
    gate: GateSettings,
    *,
    name: str,
    site_map: Path | None = None,
    precision: str = "auto",
) -> list[str]:
    """neuroloc_node's command line: name, model, precision, map, transport and QoS, frozen memory, gate."""
    input_name = "image/compressed" if compressed else "image"
    params: dict[str, object] = {
        "model_path": Path(model).resolve(),
        "map_path": Path(site_map).resolve() if site_map is not None else "none",
        "precision": precision,
        "input_transport": "compressed" if compressed else "raw",
        "image_qos": "reliable" if lossless else "sensor_data",
        "online_memory": False,
        **{name: float(value) for name, value in gate._asdict().items()},
    }
    remaps = {"__node": name, input_name: image_topic, "camera_info": bags.camera_info_topic(image_topic)}
    return node_command(params, remaps)


class LiveClient(RosClient):
    """The replaying side in ROS: the image publisher and the pose / grid-cell subscriptions."""

    def __init__(
        self, domain_id: int, image_topic: str, compressed: bool, camera_info: bytes | None, node_name: str
    ) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from visualization_msgs.msg import Marker

        super().__init__("neuroloc_replay", domain_id)
        self.received = Received()
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.publisher = self.node.create_publisher(
            CompressedImage if compressed else Image, image_topic, QoSProfile(depth=10)
        )
        # The bag's first CameraInfo, sent with every image as a camera driver does.
        self.camera_info = camera_info
        self.camera_info_publisher = self.node.create_publisher(
            CameraInfo, bags.camera_info_topic(image_topic), QoSProfile(depth=1)
        )
        outputs = f"/{node_name}"
        self.poses = self.node.create_subscription(PoseStamped, f"{outputs}/pose", self._on_pose, reliable)
        self.rejected = self.node.create_subscription(
            PoseStamped, f"{outputs}/pose_rejected", lambda msg: self._on_pose(msg, rejected=True), reliable
        )
        self.cells = self.node.create_subscription(Marker, f"{outputs}/grid_cell", self._on_cell, reliable)
        self.unrefined = self.node.create_subscription(
            PoseStamped, f"{outputs}/pose_unrefined", self._on_unrefined, reliable
        )
        self.node_name = node_name
        self.watch_diagnostics()  # the node's `received`: what reached it of what was sent

    def counters(self) -> dict[str, str] | None:
        """The node's counters from a /diagnostics report sent from now on (None: it sends none)."""
        try:
            return self.node_counters(self.node_name, newer_than=time.monotonic())
        except NeuroLocError:
            return None

    def _on_unrefined(self, msg: Any) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        with self.received.cond:
            self.received.unrefined[bags.stamp_ns(msg)] = (
                np.array([p.x, p.y, p.z]),
                np.array([q.w, q.x, q.y, q.z]),
            )

    def _on_pose(self, msg: Any, rejected: bool = False) -> None:
        now = time.monotonic()
        p, q = msg.pose.position, msg.pose.orientation
        pose = (np.array([p.x, p.y, p.z]), np.array([q.w, q.x, q.y, q.z]), now)
        with self.received.cond:
            self.received.poses[bags.stamp_ns(msg)] = pose
            if rejected:
                self.received.rejected.add(bags.stamp_ns(msg))
            self.received.cond.notify_all()

    def _on_cell(self, msg: Any) -> None:
        with self.received.cond:
            self.received.grid_index[bags.stamp_ns(msg)] = int(msg.id)

    def connected(self) -> bool:
        """The node is active (its image subscription exists) and its poses reach us."""
        return self.publisher.get_subscription_count() > 0 and self.poses.get_publisher_count() > 0

    def wait_for_pose(self, stamp_ns: int, timeout: float) -> bool:
        """Block until the pose of `stamp_ns` arrived (True) or `timeout` s passed."""
        with self.received.cond:
            return self.received.cond.wait_for(lambda: stamp_ns in self.received.poses, timeout)


def wait_connected(client: LiveClient, node: NodeProcess | None, timeout: float) -> None:
    """Until the node serves and its poses reach us; the node dying or the timeout is an error."""
    deadline = time.monotonic() + timeout
    while not client.connected():
        if node is not None:
            node.check_alive()
        if time.monotonic() > deadline:
            where = "" if node is None else f" (log: {node.log_path})"
            raise NeuroLocError(
                f"no active neuroloc node on {client.publisher.topic} after {timeout:.0f} s{where}"
            )
        time.sleep(0.05)


@dataclass
class ImageSource:
    """The bag's raw image messages, up to `max_frames`; reading stops at damage (kept in `damage`)."""

    bag: Path
    topic: str
    max_frames: int | None
    damage: str | None = None

    def __iter__(self) -> Iterator[tuple[int, int, bytes]]:
        store = bags.typestore()
        count = 0
        try:
            for bag_time, msgtype, raw in bags.iter_raw(self.bag, self.topic):
                if self.max_frames is not None and count >= self.max_frames:
                    return
                stamp = bags.stamp_ns(store.deserialize_cdr(raw, msgtype))
                yield bag_time, stamp, raw
                count += 1
        except NeuroLocError as exc:
            if not count:
                raise
            self.damage = str(exc)


def publish_bag(
    client: LiveClient,
    source: ImageSource,
    *,
    rate: float,
    lossless: bool,
    on_sent: Callable[[int], None],
) -> list[Sent]:
    """Publish every image (raw CDR) at the recorded pace / rate, or one pose at a time."""
    sent: list[Sent] = []
    start_wall: float | None = None
    first_bag_time = 0
    for bag_time, stamp, raw in source:
        if start_wall is None:
            start_wall, first_bag_time = time.monotonic(), bag_time
        elif not lossless:
            due = start_wall + (bag_time - first_bag_time) / 1e9 / rate
            time.sleep(max(0.0, due - time.monotonic()))
        sent.append(Sent(bag_time, stamp, time.monotonic()))
        if client.camera_info is not None:
            client.camera_info_publisher.publish(client.camera_info)
        client.publisher.publish(raw)
        if lossless:
            client.wait_for_pose(stamp, LOSSLESS_TIMEOUT_S)
        on_sent(len(client.received.poses))
    return sent


def drain(client: LiveClient, sent: list[Sent]) -> None:
    """Wait for the poses still in flight: until all came or none came for DRAIN_S."""
    stamps = {s.stamp_ns for s in sent}
    while True:
        before = len(client.received.poses)
        with client.received.cond:
            client.received.cond.wait_for(lambda: stamps <= client.received.poses.keys(), DRAIN_S)
        if stamps <= client.received.poses.keys() or len(client.received.poses) == before:
            return


def _rate_hz(count: int, start_s: float, end_s: float) -> float | None:
    """`count` events per second over [start_s, end_s] (None for an empty span)."""
    return count / (end_s - start_s) if count and end_s > start_s else None


def live_statistics(sent: list[Sent], received: Received) -> dict[str, Any]:
    """Latency p50/p90/max (ms), drop rate and rates (Hz) of one replay.

    The input rate counts images over the publishing time; the output rate the poses from the
    first image sent to the last pose received.
    """
    served = [s for s in sent if s.stamp_ns in received.poses]
    arrivals = [received.poses[s.stamp_ns][2] for s in served]
    ms = np.array([1e3 * (a - s.sent_s) for a, s in zip(arrivals, served, strict=True)])
    return {
        "sent": len(sent),
        "served": len(served),
        "drop_rate": 1.0 - len(served) / len(sent) if sent else 0.0,
        "input_rate_hz": _rate_hz(len(sent) - 1, sent[0].sent_s, sent[-1].sent_s) if sent else None,
        "output_rate_hz": _rate_hz(len(served), sent[0].sent_s, max(arrivals)) if served else None,
        "latency_p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
        "latency_p90_ms": float(np.percentile(ms, 90)) if len(ms) else None,
        "latency_max_ms": float(ms.max()) if len(ms) else None,
    }


def transport_statistics(
    sent: int, before: dict[str, str] | None, after: dict[str, str] | None
) -> dict[str, Any]:
    """received, transport_lost / transport_loss and node_dropped / node_rejected (`transport_counts`).

    None each when the node sent no /diagnostics to count with.
    """
    if before is None or after is None:
        keys = ("received", "transport_lost", "transport_loss", "node_dropped", "node_rejected")
        return dict.fromkeys(keys)
    counts = transport_counts(sent, before, after)
    del counts["sent"]
    return counts


def served_frames(
    sent: list[Sent], received: Received, grid: GridSpec
) -> tuple[Predictions, np.ndarray, np.ndarray]:
    """The predictions of the images whose pose came back (sending order), latency (ms), gate kept.

    The grid cell is the one on /neuroloc/grid_cell with the image's stamp, else the cell of the pose.
    """
    predictions, latency_ms, kept = Predictions(), [], []
    for s in sent:
        if s.stamp_ns in received.poses:
            position, orientation, arrived = received.poses[s.stamp_ns]
            cell = received.grid_index.get(s.stamp_ns, int(grid.index(position[None])[0]))
            predictions.add(s.bag_time_ns, s.stamp_ns, position, orientation, cell)
            latency_ms.append((arrived - s.sent_s) * 1e3)
            kept.append(s.stamp_ns not in received.rejected)
    return predictions, np.array(latency_ms), np.array(kept, dtype=bool)


def map_baselines(
    bag: Path,
    image_topic: str,
    predictions: Predictions,
    received: Received,
    *,
    map_path: Path,
    grid: GridSpec,
) -> dict[str, Predictions]:
    """NeuroLoc alone (the node's ~/pose_unrefined) and retrieval over the map, for the served frames.

    A frame whose unrefined pose did not come back gets its published one (counted in the log).
    """
    refiner = Refiner(read_site_map(map_path))
    wanted = set(predictions.stamps_ns)
    images: dict[int, Any] = {}
    for _, msg in bags.iter_messages(bag, image_topic):
        stamp = bags.stamp_ns(msg)
        if stamp in wanted:
            images[stamp] = refiner.retrieve(thumbnail(bags.rgb_of(msg)))
    alone, retrieval, missing = Predictions(), Predictions(), 0
    for i, stamp in enumerate(predictions.stamps_ns):
        bag_time = predictions.bag_times_ns[i]
        own = received.unrefined.get(stamp)
        if own is None:
            missing += 1
            own = (predictions.positions[i], predictions.orientations[i])
        alone.add(bag_time, stamp, own[0], own[1], int(grid.index(own[0][None])[0]))
        position, wxyz = images.get(stamp, own)
        retrieval.add(bag_time, stamp, position, wxyz, int(grid.index(position[None])[0]))
    if missing:
        LOG.warning(
            "%d served frames had no ~/pose_unrefined; their NeuroLoc-alone row is the published pose",
            missing,
        )
    return {NEUROLOC_ALONE: alone, RETRIEVAL_KEYFRAMES: retrieval}


def in_process_ms(
    bag: Path,
    image_topic: str,
    stamps: set[int],
    *,
    model: Path,
    site_map: Path | None,
    precision: str,
) -> list[float]:
    """Milliseconds per image of the frames `stamps` through the node's model and map in this process.

    Loaded as the node loads them (`serving.load_model`: precision, thread probe, a core left to the
    feature thread), timed from the decoded image to the prediction: what the node's worker computes
    per frame, without DDS, the executor and the other process.
    """
    from neuroloc_ros.node.serving import load_model, node_settings

    settings = node_settings(
        model_path=str(Path(model).resolve()),
        map_path=str(Path(site_map).resolve()) if site_map is not None else "none",
        precision=precision,
        online_memory=False,
    )
    serving = load_model(settings, log=lambda _level, _line: None)
    run = serving.localizer.predict if serving.refined is None else serving.refined.locate
    times: list[float] = []
    try:
        with heap.settled():
            for _, msg in bags.iter_messages(bag, image_topic):
                if bags.stamp_ns(msg) not in stamps:
                    continue
                rgb = bags.rgb_of(msg)
                if not times:
                    run(rgb)  # warm-up, as the node's test run at load
                start = time.perf_counter()
                run(rgb)
                times.append(1e3 * (time.perf_counter() - start))
    finally:
        if serving.refined is not None:
            serving.refined.close()
    return times


@dataclass
class ReplayResult:
    """What a replay did: the summary (None without metrics), live statistics and damage."""

    summary: dict[str, Any] | None
    live: dict[str, Any]
    damage: str | None


def replay(
    bag: Path,
    model: Path,
    image_topic: str,
    gt_topic: str | None,
    out: Path,
    *,
    rate: float = 1.0,
    lossless: bool = False,
    start_node: bool = True,
    max_frames: int | None = None,
    max_gap_ms: float = 50.0,
    gate: GateSettings | None = None,
    site_map: str | Path = "none",
    progress: bool = True,
    precision: str = "auto",
    compare_in_process: bool = False,
) -> ReplayResult:
    """Replay the bag's images through the node; write the report, live.json and node.log.

    With a `site_map` ('auto': the model's map beside it, if there) the node refines against it;
    the report then has NeuroLoc's own poses (~/pose_unrefined) and retrieval over the map's
    keyframes as rows beside the node's. `compare_in_process` times the served frames through the
    same model and map in this process afterwards (live.json's `in_process_*`).
    """
    from tqdm import tqdm

    from neuroloc_ros.modelfile.localizer import Localizer
    from neuroloc_ros.modelfile.reader import ModelFile, model_meta

    gate = gate or GateSettings()
    if not rate > 0:
        raise NeuroLocError(f"--rate {rate} must be positive")
    if max_frames is not None and max_frames < 1:
        raise NeuroLocError(f"--max-frames {max_frames} must be at least 1")
    bag, out = Path(bag), Path(out)
    image_type = bags.topic_type(bag, image_topic, bags.IMAGE_TYPES)
    compressed = image_type == bags.COMPRESSED_IMAGE
    gt, skip_reason = resolve_ground_truth(bag, gt_topic)
    if next(iter(ImageSource(bag, image_topic, 1)), None) is None:
        raise NeuroLocError(f"{bag}: the image topic {image_topic} has no messages")
    map_path = resolve_map_path(site_map, Path(model))
    if start_node:  # the model the node is to load, checked here first: one line, not the node's log
        checker = Localizer(model, probe=False, precision=precision)
        metadata, grid = checker.metadata, checker.grid
        if map_path is not None:
            check_site_map(read_site_map(map_path), map_path, checker)
        del checker
    else:
        checked = ModelFile.read(model)
        metadata, grid = checked.metadata, checked.grid
    total = bags.message_counts(bag).get(image_topic) or None
    if max_frames is not None and total is not None:
        total = min(total, max_frames)
    out.mkdir(parents=True, exist_ok=True)
    env = isolated_environment() if start_node else dict(os.environ)
    domain = int(env.get("ROS_DOMAIN_ID", "0"))
    saved_env = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update({k: env[k] for k in saved_env if k in env})
    node = client = None
    node_name = replay_node_name() if start_node else RUNNING_NODE
    source = ImageSource(bag, image_topic, max_frames)
    try:
        if start_node:
            command = replay_node_command(
                model,
                image_topic,
                compressed,
                lossless,
                gate,
                name=node_name,
                site_map=map_path,
                precision=precision,
            )
            node = NodeProcess(command, env, out / "node.log")
        info = bags.first_camera_info(bag, image_topic)
        camera_info = None if info is None else info[1]
        client = LiveClient(domain, image_topic, compressed, camera_info, node_name)
        LOG.info("waiting for neuroloc_node (domain %d) to serve %s ...", domain, image_topic)
        wait_connected(client, node, START_TIMEOUT_S)
        before = client.counters()
        bar = tqdm(total=total, desc="replay", unit="img", file=sys.stderr, disable=not progress)

        def on_sent(served: int) -> None:
            bar.update(1)
            bar.set_postfix(served=served, refresh=False)

        try:
            with heap.settled():  # no full collection of this process's heap between send and arrival
                sent = publish_bag(client, source, rate=rate, lossless=lossless, on_sent=on_sent)
                drain(client, sent)
        finally:
            bar.close()
        after = client.counters() if before is not None else None
    finally:
        if client is not None:
            client.close()
        exit_code = node.stop() if node is not None else None
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    live = live_statistics(sent, client.received)
    live.update({"rate": rate, "lossless": lossless, "node_started": start_node, "node_exit_code": exit_code})
    live["ros_domain_id"] = domain
    live |= transport_statistics(len(sent), before, after)
    live["dds_profile"] = dds_profile_in(env if start_node else os.environ)
    if compare_in_process and start_node and live["served"]:
        served = {s.stamp_ns for s in sent if s.stamp_ns in client.received.poses}
        local = np.array(
            in_process_ms(bag, image_topic, served, model=model, site_map=map_path, precision=precision)
        )
        live["in_process_p50_ms"] = float(np.percentile(local, 50))
        live["in_process_p90_ms"] = float(np.percentile(local, 90))
        live["live_over_in_process_p50_ms"] = live["latency_p50_ms"] - live["in_process_p50_ms"]
    (out / "live.json").write_text(json.dumps(live, indent=2) + "\n")
    predictions, latency_ms, kept = served_frames(sent, client.received, grid)
    baselines = (
        None
        if map_path is None
        else map_baselines(bag, image_topic, predictions, client.received, map_path=map_path, grid=grid)
    )
    meta = {
        **model_meta(model, metadata),
        "bag": str(bag),
        "image_topic": image_topic,
        "image_type": image_type,
        "gt_topic": gt.topic if gt else None,
        "images": len(sent),
        "live": live,
        "damage": source.damage,
    }
    summary = write_outputs(
        out,
        predictions,
        gt,
        skip_reason,
        grid=grid,
        scene=bag.name,
        method=f"NeuroLoc ({metadata.get('variant')}{' + site map' if map_path else ''}, live)",
        meta=meta,
        max_gap_ns=round(max_gap_ms * 1e6),
        extra={"latency_ms": latency_ms},
        gating=(gate, kept),
        baselines=baselines,
    )
    return ReplayResult(summary, live, source.damage)


def format_live(live: dict[str, Any]) -> str:
    """One line: served/sent, drop rate, rates and latency."""

    def number(key: str, unit: str) -> str:
        value = live.get(key)
        return "-" if value is None else f"{value:.1f}{unit}"

    line = (
        f"live: {live['served']}/{live['sent']} served (drop rate {100 * live['drop_rate']:.1f}%), "
        f"input {number('input_rate_hz', ' Hz')}, output {number('output_rate_hz', ' Hz')}, latency "
        f"p50 {number('latency_p50_ms', ' ms')}, p90 {number('latency_p90_ms', ' ms')}, "
        f"max {number('latency_max_ms', ' ms')}"
    )
    if live.get("received") is not None:
        line += (
            f"\ntransport: {live['received']}/{live['sent']} images reached the node (lost before it "
            f"{live['transport_lost']}, {100 * live['transport_loss']:.1f}%; Fast DDS profile "
            f"{live.get('dds_profile') or 'none'}); the node dropped {live['node_dropped']} for newer ones"
        )
    if "in_process_p50_ms" in live:
        line += (
            f"\nin one process, the same frames through the node's model and map: p50 "
            f"{number('in_process_p50_ms', ' ms')}, p90 {number('in_process_p90_ms', ' ms')}; live adds "
            f"{number('live_over_in_process_p50_ms', ' ms')} at p50 (DDS, decoding, the executor, publishing)"
        )
    return line


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc replay`."""
    parser = subparsers.add_parser(
        "replay",
        help="replay a bag live through neuroloc_node (report + latency)",
        description="Start neuroloc_node (own ROS domain and loopback discovery unless "
        "ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE are set), publish the bag's images as recorded "
        "CDR at the recorded pace, record /neuroloc/pose and write bag-eval's report plus latency, "
        "drop rate and output rate (live.json, node.log).",
    )
    add_bag_arguments(parser)
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (%(default)s)")
    parser.add_argument(
        "--lossless", action="store_true", help="send each image only after the previous one's pose came back"
    )
    parser.add_argument(
        "--no-start",
        dest="start_node",
        action="store_false",
        help="use a running node (subscribed to the image topic) in the current ROS environment",
    )
    parser.add_argument("--max-frames", type=int, metavar="N", help="stop after N images")
    parser.add_argument(
        "--compare-in-process",
        action="store_true",
        help="afterwards, time the served frames through the same model and map in this process (with "
        "the node this command starts; not with --no-start)",
    )
    parser.add_argument("--out", type=Path, default=Path("out/replay"), help="report folder (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_replay)


def run_replay(args: argparse.Namespace) -> ReplayResult:
    """Replay with the parsed arguments, print the live line; the damage error comes last."""
    result = replay(
        args.bag,
        args.model,
        args.image_topic,
        args.gt_topic,
        args.out,
        rate=args.rate,
        lossless=args.lossless,
        start_node=args.start_node,
        max_frames=args.max_frames,
        max_gap_ms=args.max_gap_ms,
        gate=gate_settings(args),
        site_map=args.map,
        progress=not args.quiet,
        precision=args.precision,
        compare_in_process=args.compare_in_process,
    )
    print(format_live(result.live))
    print(f"outputs in {args.out}")
    if result.damage:
        raise NeuroLocError(
            f"{result.damage}; report of the {result.live['sent']} images before it in {args.out}"
        )
    return result


def _cmd_replay(args: argparse.Namespace) -> int:
    run_replay(args)
    return 0
