"""`neuroloc bag-eval BAG --model M`: evaluate an exported model on a ROS 2 bag, offline.

The bag is streamed (images are decoded with `bags.rgb_of` and run through the model in
batches of equal size, so memory does not grow with the bag); ground truth, which is small, is
read first and matched on header stamps with the bag dataset's `match_poses`. Outputs, in --out:
the report of `neuroloc eval` (`evaluation.report.write_report`) and `predictions/`, a new mcap
bag with the predictions as PoseStamped on /neuroloc/pose (source image stamps, frame `map`)
and the ground truth as recorded, for `evo_ape bag2` and Foxglove. A bag that breaks part-way
still gets the report of the frames read before the damage, then the error.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from queue import Empty, Queue
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import PinholeCamera
from neuroloc_ros import bags
from neuroloc_ros.argtypes import non_negative_float, positive_float
from neuroloc_ros.data.matching import match_poses
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.node.camera import CameraContract
from neuroloc_ros.node.gating import GateSettings, gate_trajectory
from neuroloc_ros.node.params import DEFAULT_INTRINSICS_TOLERANCE

PREDICTION_TOPIC = bags.POSE_TOPIC
DEFAULT_GT_TOPIC = bags.GT_TOPIC
PREDICTION_BAG = "predictions"
GLOBAL_FRAME = "map"
T = TypeVar("T")


@dataclass
class GroundTruth:
    """Ground-truth poses of a bag in recording order, with the messages to copy into the output."""

    topic: str
    stamps_ns: NDArray[np.int64]
    positions: NDArray[np.float64]
    orientations: NDArray[np.float64]
    messages: list[tuple[int, object]]
    """(bag time ns, message) as recorded."""


def read_ground_truth(bag: Path, topic: str) -> GroundTruth:
    """Every pose on `topic` (PoseStamped, PoseWithCovarianceStamped, Odometry or TransformStamped)."""
    bags.topic_type(bag, topic, bags.POSE_TYPES)
    messages: list[tuple[int, object]] = []
    try:
        for item in bags.iter_messages(bag, topic):
            messages.append(item)
    except NeuroLocError:
        if not messages:
            raise  # a damaged bag keeps the poses before the damage; reading the images reports it
    poses = [bags.pose_of(msg) for _, msg in messages]
    return GroundTruth(
        topic=topic,
        stamps_ns=np.array([bags.stamp_ns(msg) for _, msg in messages], dtype=np.int64),
        positions=np.reshape([p for p, _ in poses], (-1, 3)),
        orientations=np.reshape([q for _, q in poses], (-1, 4)),
        messages=messages,
    )


def resolve_ground_truth(bag: Path, topic: str | None) -> tuple[GroundTruth | None, str]:
    """The ground truth to score against, or None and why metrics are skipped.

    `topic` None means DEFAULT_GT_TOPIC if the bag has it; a topic given and absent is an error.
    """
    topics = bags.bag_topics(bag)
    if topic is None and DEFAULT_GT_TOPIC not in topics:
        listing = ", ".join(sorted(topics)) or "none"
        return None, f"the bag has no {DEFAULT_GT_TOPIC} (topics: {listing}); pass --gt-topic"
    gt = read_ground_truth(bag, topic or DEFAULT_GT_TOPIC)
    if len(gt.stamps_ns) == 0:
        return None, f"{gt.topic} has no messages"
    return gt, ""


@dataclass
class Batch:
    """Consecutive images of one size: bag times, header stamps and the RGB stack (B, H, W, 3)."""

    bag_times_ns: list[int]
    stamps_ns: list[int]
    rgb: NDArray[np.uint8]


class ImageStream:
    """A bag's image topic as batches of up to `batch_size` consecutive images of equal size.

    Reading stops at a corrupt or truncated part of the bag: the images before it are still
    yielded and the error is kept in `damage`. Damage before the first image is raised.
    """

    def __init__(
        self,
        bag: Path,
        topic: str,
        batch_size: int,
        adapt: Callable[[NDArray[np.uint8]], NDArray[np.uint8]] | None = None,
    ) -> None:
        self.bag, self.topic, self.batch_size, self.adapt = bag, topic, batch_size, adapt
        self.damage: str | None = None
        self.images = 0

    def __iter__(self) -> Iterator[Batch]:
        times: list[int] = []
        stamps: list[int] = []
        images: list[NDArray[np.uint8]] = []
        try:
            for bag_time, msg in bags.iter_messages(self.bag, self.topic):
                try:
                    rgb = bags.rgb_of(msg)
                except NeuroLocError as exc:
                    raise NeuroLocError(
                        f"{self.bag}: {self.topic}: the model takes RGB images; {exc}"
                    ) from None
                if self.adapt is not None:
                    rgb = self.adapt(rgb)
                if images and (rgb.shape != images[0].shape or len(images) == self.batch_size):
                    yield Batch(times, stamps, np.stack(images))
                    times, stamps, images = [], [], []
                times.append(bag_time)
                stamps.append(bags.stamp_ns(msg))
                images.append(rgb)
                self.images += 1
        except NeuroLocError as exc:
            if not self.images:
                raise
            self.damage = str(exc)
        if images:
            yield Batch(times, stamps, np.stack(images))


def prefetch(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """The items of `items`, produced by a background thread up to `depth` ahead.

    Reading and decoding the next batch overlaps with inference on this one (both release the
    GIL). An exception in the producer is raised here, after the items before it.
    """
    queue: Queue[tuple[bool, Any]] = Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                queue.put((True, item))
        except BaseException as exc:  # handed to the consumer, which re-raises it
            queue.put((False, exc))
            return
        queue.put((False, None))

    thread = threading.Thread(target=produce, name="bag-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            ok, item = queue.get()
            if not ok:
                if item is not None:
                    raise item
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():
            with suppress(Empty):
                queue.get(timeout=0.05)


@dataclass
class Predictions:
    """Per-image predictions collected while streaming (small: a pose per image)."""

    bag_times_ns: list[int] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    positions: list[NDArray[np.float64]] = field(default_factory=list)
    orientations: list[NDArray[np.float64]] = field(default_factory=list)
    grid_index: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def add(self, bag_time_ns: int, stamp_ns: int, position: Any, orientation: Any, grid_index: int) -> None:
        """Append one image's prediction."""
        self.bag_times_ns.append(int(bag_time_ns))
        self.stamps_ns.append(int(stamp_ns))
        self.positions.append(np.asarray(position, dtype=np.float64))
        self.orientations.append(np.asarray(orientation, dtype=np.float64))
        self.grid_index.append(int(grid_index))

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """(stamps (N,), positions (N, 3), orientations (N, 4), grid indices (N,))."""
        return (
            np.array(self.stamps_ns, dtype=np.int64),
            np.reshape(self.positions, (-1, 3)),
            np.reshape(self.orientations, (-1, 4)),
            np.array(self.grid_index, dtype=np.int64),
        )

    def gate(self, settings: GateSettings, confidence: list[float] | None = None) -> NDArray[np.bool_]:
        """(N,) bool: the frames the node's gate would keep, taken in stamp order."""
        stamps, positions, orientations, _ = self.arrays()
        scores = None if confidence is None else np.asarray(confidence, dtype=np.float64)
        return gate_trajectory(settings, stamps, positions, orientations, scores)


class PredictionBag:
    """The output bag: predictions on /neuroloc/pose, ground truth interleaved in bag-time order."""

    def __init__(self, path: Path, gt: GroundTruth | None, gt_type: str | None) -> None:
        if path.exists():
            if not (path / "metadata.yaml").is_file():
                raise NeuroLocError(f"{path}: exists and is not a bag this tool wrote; choose another --out")
            shutil.rmtree(path)
        self.path = path
        self._gt = gt.messages if gt is not None else []
        self._next_gt = 0
        self._writer = bags.BagWriter(path, "mcap")
        self._writer.__enter__()
        self._writer.add_topic(PREDICTION_TOPIC, bags.POSE_STAMPED)
        if gt is not None and gt_type is not None:
            self._writer.add_topic(gt.topic, gt_type)
            self._gt_topic = gt.topic

    def _flush_gt(self, until_ns: int | None) -> None:
        while self._next_gt < len(self._gt) and (until_ns is None or self._gt[self._next_gt][0] <= until_ns):
            bag_time, msg = self._gt[self._next_gt]
            self._writer.write(self._gt_topic, bag_time, msg)
            self._next_gt += 1

    def write(self, bag_time_ns: int, stamp_ns: int, position: Any, orientation_wxyz: Any) -> None:
        """One prediction, at the bag time of its image."""
        self._flush_gt(bag_time_ns)
        msg = bags.pose_stamped_msg(position, orientation_wxyz, stamp_ns, GLOBAL_FRAME)
        self._writer.write(PREDICTION_TOPIC, bag_time_ns, msg)

    def close(self) -> None:
        """Write the remaining ground truth and finish the file."""
        self._flush_gt(None)
        self._writer.__exit__(None, None, None)


def frame_results(
    predictions: Predictions,
    gt: GroundTruth,
    grid: Any,
    sequence: str,
    *,
    max_gap_ns: int,
    extra: dict[str, NDArray[Any]] | None = None,
) -> tuple[Any, NDArray[np.bool_]]:
    """FrameResults of the predictions that got ground truth, and the (N,) matched mask.

    `extra` columns are per prediction (N,) and are cut to the matched frames.
    """
    from neuroloc_ros.evaluation.metrics import FrameResults

    stamps, positions, orientations, grid_index = predictions.arrays()
    match = match_poses(stamps, gt.stamps_ns, gt.positions, gt.orientations, max_gap_ns)
    m = match.matched
    results = FrameResults(
        timestamps_ns=stamps[m],
        sequence=np.full(int(m.sum()), sequence),
        true_position=match.positions,
        true_orientation=match.orientations,
        pred_position=positions[m],
        pred_orientation=orientations[m],
        true_grid_index=grid.index(match.positions),
        pred_grid_index=grid_index[m],
        extra={k: np.asarray(v)[m] for k, v in (extra or {}).items()},
    )
    return results, m


def write_outputs(
    out: Path,
    predictions: Predictions,
    gt: GroundTruth | None,
    skip_reason: str,
    *,
    grid: Any,
    scene: str,
    method: str,
    meta: dict[str, Any],
    max_gap_ns: int,
    extra: dict[str, NDArray[Any]] | None = None,
    gating: tuple[GateSettings, NDArray[np.bool_]] | None = None,
    print_table: bool = True,
) -> dict[str, Any] | None:
    """The report of the matched frames (None when metrics are skipped; pred.tum is still written).

    `gating` is the gate's settings and, per prediction, whether it passed: the report's meta then
    holds the accuracy of all frames and of the kept ones.
    """
    from neuroloc_ros.evaluation.metrics import format_gating, gating_summary, per_frame_errors
    from neuroloc_ros.evaluation.report import write_report, write_tum

    out.mkdir(parents=True, exist_ok=True)
    if gt is not None and len(predictions):
        results, matched = frame_results(predictions, gt, grid, scene, max_gap_ns=max_gap_ns, extra=extra)
        meta["skipped_without_ground_truth"] = int(len(matched) - matched.sum())
        if len(results) and gating is not None:
            settings, accepted = gating
            summary = gating_summary(*per_frame_errors(results), accepted[matched])
            meta["gating"] = {"settings": settings._asdict(), **summary}
            print(format_gating(meta["gating"]))
        if len(results):
            return write_report(out, results, scene=scene, method=method, meta=meta, print_table=print_table)
        skip_reason = f"no image stamp lies within {max_gap_ns / 1e6:g} ms of the ground truth on {gt.topic}"
    stamps, positions, orientations, _ = predictions.arrays()
    write_tum(out / "pred.tum", stamps, positions, orientations)
    print(f"metrics skipped: {skip_reason}; {len(predictions)} predictions in {out / 'pred.tum'}")
    return None


@dataclass
class BagEvalResult:
    """What `bag_eval` did: the summary (None without metrics), counts, throughput and damage."""

    summary: dict[str, Any] | None
    frames: int
    seconds: float
    prediction_bag: Path
    damage: str | None


def bag_eval(
    bag: Path,
    model: Path,
    image_topic: str,
    gt_topic: str | None,
    out: Path,
    *,
    batch_size: int = 16,
    max_gap_ms: float = 50.0,
    device: str = "cpu",
    gate: GateSettings | None = None,
    progress: bool = True,
    print_table: bool = True,
) -> BagEvalResult:
    """Stream the bag through the model; write the report and the prediction bag into `out`.

    The predictions are also passed through the node's gate (`gate`, default GateSettings()) in
    stamp order, and the report gives the accuracy before and after it.
    """
    from tqdm import tqdm

    from neuroloc_ros.inference import Localizer, NonFiniteOutputError, uncertainty_columns

    if batch_size < 1:
        raise NeuroLocError(f"--batch-size {batch_size} must be at least 1")
    bag = Path(bag)
    image_type = bags.topic_type(bag, image_topic, bags.IMAGE_TYPES)
    gt, skip_reason = resolve_ground_truth(bag, gt_topic)
    gate = gate or GateSettings()
    localizer = Localizer(model, device=device)
    localizer.set_online_memory(False)
    grid = localizer.grid
    total = bags.message_counts(bag).get(image_topic) or None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer = PredictionBag(out / PREDICTION_BAG, gt, bags.bag_topics(bag)[gt.topic] if gt else None)
    predictions = Predictions()
    uncertainty: dict[str, list[float]] = {}
    bar = tqdm(total=total, desc="bag-eval", unit="img", file=sys.stderr, disable=not progress)
    started = time.perf_counter()
    camera = bag_camera(bag, image_topic, localizer.camera)
    stream = ImageStream(bag, image_topic, batch_size, camera.adapt)
    try:
        for batch in prefetch(stream):
            try:
                pred = localizer.predict(batch.rgb)
            except NonFiniteOutputError as exc:
                stamp = batch.stamps_ns[exc.frames[0]]
                raise NeuroLocError(
                    f"{model}: non-finite pose for the image stamped {stamp} ns; refusing to report"
                ) from None
            for key, values in uncertainty_columns(pred).items():
                uncertainty.setdefault(key, []).extend(values.tolist())
            for i, (bag_time, stamp) in enumerate(zip(batch.bag_times_ns, batch.stamps_ns, strict=True)):
                position, orientation = pred.position[i], pred.orientation_wxyz[i]
                predictions.add(bag_time, stamp, position, orientation, pred.grid_index[i])
                writer.write(bag_time, stamp, position, orientation)
            bar.update(len(batch.stamps_ns))
    finally:
        seconds = time.perf_counter() - started
        bar.close()
        writer.close()
    damage = stream.damage
    if not predictions and damage is None:
        raise NeuroLocError(f"{bag}: the image topic {image_topic} has no messages")
    meta = {
        **localizer.report_meta(),
        "bag": str(bag),
        "image_topic": image_topic,
        "image_type": image_type,
        "gt_topic": gt.topic if gt else None,
        "images": len(predictions),
        "frames_per_second": len(predictions) / seconds if seconds > 0 else None,
        "prediction_bag": str(writer.path),
        "damage": damage,
        "camera": camera.status(),
    }
    summary = write_outputs(
        out,
        predictions,
        gt,
        skip_reason,
        grid=grid,
        scene=bag.name,
        method=f"NeuroLoc ({meta['variant']})",
        meta=meta,
        max_gap_ns=round(max_gap_ms * 1e6),
        print_table=print_table,
        extra={k: np.asarray(v) for k, v in uncertainty.items()},
        gating=(gate, predictions.gate(gate, uncertainty.get("confidence"))),
    )
    return BagEvalResult(summary, len(predictions), seconds, writer.path, damage)


@dataclass
class BagCamera:
    """The bag's first CameraInfo held against the model's training camera, as the node does it."""

    contract: CameraContract
    training: PinholeCamera | None
    verdicts: dict[str, int] = field(default_factory=dict)

    def adapt(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The image as the node would serve it (warped to the training camera where it differs)."""
        rgb, verdict = self.contract.apply(rgb, self.training, True, DEFAULT_INTRINSICS_TOLERANCE)
        self.verdicts[verdict.status] = self.verdicts.get(verdict.status, 0) + 1
        return rgb

    def status(self) -> dict[str, int]:
        """How many images got which camera verdict."""
        return dict(self.verdicts)


def bag_camera(bag: Path, image_topic: str, training: PinholeCamera | None) -> BagCamera:
    """The camera check of a bag's images for a model; a bad CameraInfo is an error naming it."""
    contract = CameraContract()
    info = bags.first_camera_info(bag, image_topic)
    if info is not None:
        problem = contract.update(np.asarray(info[0].k), info[0].width, info[0].height)
        if problem:
            raise NeuroLocError(f"{bag}: {bags.camera_info_topic(image_topic)}: {problem}")
    return BagCamera(contract, training)


def add_bag_arguments(parser: argparse.ArgumentParser) -> None:
    """BAG, --model, --image-topic, --gt-topic, --max-gap-ms and --out (shared with replay)."""
    parser.add_argument("bag", type=Path, metavar="BAG", help="ROS 2 bag (mcap or sqlite3) folder")
    parser.add_argument("--model", type=Path, required=True, metavar="M", help="exported model (.pt)")
    parser.add_argument(
        "--image-topic", default=bags.IMAGE_TOPIC, help="Image or CompressedImage topic (%(default)s)"
    )
    parser.add_argument(
        "--gt-topic",
        default=None,
        help=f"ground-truth pose topic (default {DEFAULT_GT_TOPIC} if present, else metrics are skipped)",
    )
    parser.add_argument(
        "--max-gap-ms",
        type=positive_float,
        default=50.0,
        help="ground truth match window per side (%(default)s ms)",
    )
    defaults = GateSettings()
    gating = parser.add_argument_group("gating (the node's parameters of the same names; 0 = off)")
    for name, unit in (
        ("min_confidence", ""),
        ("max_jump_m", "m"),
        ("max_jump_deg", "deg"),
        ("max_speed_mps", "m/s"),
        ("max_turn_dps", "deg/s"),
    ):
        gating.add_argument(
            f"--{name.replace('_', '-')}",
            type=non_negative_float,
            default=getattr(defaults, name),
            metavar=unit.upper() or "C",
            help="%(default)s",
        )


def gate_settings(args: argparse.Namespace) -> GateSettings:
    """The gate of the parsed --min-confidence ... --max-turn-dps arguments."""
    return GateSettings(*(getattr(args, name) for name in GateSettings._fields))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc bag-eval`."""
    parser = subparsers.add_parser(
        "bag-eval",
        help="evaluate a model on a ROS 2 bag offline (report + prediction bag)",
        description="Stream a bag's images through an exported model in batches, match ground truth on "
        "header stamps, write the report of `neuroloc eval` (report.json, per_frame.csv, pred.tum, "
        "gt.tum, report.png, table.txt) and predictions/ (mcap: /neuroloc/pose + the ground truth).",
    )
    add_bag_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("out/bag_eval"), help="report folder (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, metavar="N", help="%(default)s")
    parser.add_argument("--device", default="cpu", help="torch device (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_bag_eval)


def _cmd_bag_eval(args: argparse.Namespace) -> int:
    result = bag_eval(
        args.bag,
        args.model,
        args.image_topic,
        args.gt_topic,
        args.out,
        batch_size=args.batch_size,
        max_gap_ms=args.max_gap_ms,
        device=args.device,
        gate=gate_settings(args),
        progress=not args.quiet,
    )
    rate = result.frames / result.seconds if result.seconds > 0 else float("nan")
    print(f"{result.frames} images in {result.seconds:.1f} s ({rate:.1f} img/s); outputs in {args.out}")
    if result.damage:
        raise NeuroLocError(f"{result.damage}; report of the {result.frames} images before it in {args.out}")
    return 0
