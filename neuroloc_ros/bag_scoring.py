"""Scoring a bag's predictions, shared by `bag-eval` (offline) and `replay` (live through the node).

Ground truth from a bag, the predictions and the prediction bag, per-frame results matched on
header stamps, the node's gate and camera contract applied the node's way, writing the report,
and the command-line arguments both commands take.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import PinholeCamera
from neuroloc_ros import bags
from neuroloc_ros.argtypes import non_negative_float, positive_float
from neuroloc_ros.data.matching import match_poses
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.node.camera import CameraContract
from neuroloc_ros.node.gating import GateSettings, gate_trajectory
from neuroloc_ros.node.params import DEFAULT_INTRINSICS_TOLERANCE
from neuroloc_ros.sitemap.localize import Refinement
from neuroloc_ros.sitemap.pipeline import MAP_BESIDE_MODEL, Located

LOG = logging.getLogger(__name__)
PREDICTION_TOPIC = bags.POSE_TOPIC
DEFAULT_GT_TOPIC = bags.GT_TOPIC
PREDICTION_BAG = "predictions"
NEUROLOC_ALONE = "NeuroLoc alone"
RETRIEVAL_KEYFRAMES = "retrieval (map keyframes)"
GLOBAL_FRAME = "map"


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
    """Every pose on `topic`; a bag that breaks later keeps the poses before the damage."""
    poses = bags.read_poses(bag, topic, keep_before_damage=True)
    return GroundTruth(topic, poses.stamps_ns, poses.positions, poses.orientations, poses.messages)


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


@dataclass
class RefinementRows:
    """Per image of a refined run: NeuroLoc alone, retrieval over the map, the refinement outcome."""

    grid: GridSpec
    alone: Predictions = field(default_factory=Predictions)
    retrieval: Predictions = field(default_factory=Predictions)
    results: list[Refinement] = field(default_factory=list)

    def add(self, bag_time_ns: int, stamp_ns: int, located: Located) -> None:
        """One image's rows."""
        own = located.neuroloc
        self.alone.add(bag_time_ns, stamp_ns, own.position[0], own.orientation_wxyz[0], own.grid_index[0])
        position, wxyz = located.retrieval
        self.retrieval.add(bag_time_ns, stamp_ns, position, wxyz, int(self.grid.index(position[None])[0]))
        self.results.append(located.refinement)

    def baselines(self) -> dict[str, Predictions]:
        """The rows beside the refined one."""
        return {NEUROLOC_ALONE: self.alone, RETRIEVAL_KEYFRAMES: self.retrieval}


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
    grid: GridSpec,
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
    grid: GridSpec,
    scene: str,
    method: str,
    meta: dict[str, Any],
    max_gap_ns: int,
    extra: dict[str, NDArray[Any]] | None = None,
    gating: tuple[GateSettings, NDArray[np.bool_]] | None = None,
    baselines: dict[str, Predictions] | None = None,
    print_table: bool = True,
) -> dict[str, Any] | None:
    """The report of the matched frames (None when metrics are skipped; pred.tum is still written).

    `gating` is the gate's settings and, per prediction, whether it passed: the report's meta then
    holds the accuracy of all frames and of the kept ones. `baselines` are other methods'
    predictions of the same images, in the same order (NeuroLoc alone, retrieval): their rows.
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
            LOG.info(format_gating(meta["gating"]))
        if len(results):
            rows = {
                name: frame_results(other, gt, grid, scene, max_gap_ns=max_gap_ns)[0]
                for name, other in (baselines or {}).items()
            }
            return write_report(
                out, results, scene=scene, method=method, baselines=rows, meta=meta, print_table=print_table
            )
        skip_reason = f"no image stamp lies within {max_gap_ns / 1e6:g} ms of the ground truth on {gt.topic}"
    stamps, positions, orientations, _ = predictions.arrays()
    write_tum(out / "pred.tum", stamps, positions, orientations)
    LOG.info("metrics skipped: %s; %d predictions in %s", skip_reason, len(predictions), out / "pred.tum")
    return None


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
        problem = contract.update(info[0], training)
        if problem:
            raise NeuroLocError(f"{bag}: {bags.camera_info_topic(image_topic)}: {problem}")
    return BagCamera(contract, training)


def add_bag_arguments(parser: argparse.ArgumentParser) -> None:
    """BAG, --model, --precision, --image-topic, --gt-topic, --max-gap-ms, --map, gate (also replay's)."""
    from neuroloc_ros.modelfile.precision import add_precision_argument

    parser.add_argument("bag", type=Path, metavar="BAG", help="ROS 2 bag (mcap or sqlite3) folder")
    parser.add_argument("--model", type=Path, required=True, metavar="M", help="exported model (.pt)")
    add_precision_argument(parser)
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
    parser.add_argument(
        "--map",
        default=MAP_BESIDE_MODEL,
        metavar="SITE.map",
        help="site map to refine against: auto = MODEL.map beside the model if there (the node's "
        "default), none = NeuroLoc alone (%(default)s)",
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
