"""`bag` format: a ROS 2 bag (mcap or sqlite3) with an image topic and a ground-truth pose topic.

Images (sensor_msgs Image or CompressedImage) are matched to ground truth (PoseStamped,
PoseWithCovarianceStamped, Odometry or TransformStamped, taken as the camera optical frame's
pose in the world) on header stamps, interpolating between the ground-truth samples on either
side (linear position, slerp rotation). An image is kept only when a sample on each side lies
within the maximum gap (or one has its exact stamp); the others are skipped and counted.
Intrinsics and the lens's distortion (its `distortion_model` plumb_bob, rational_polynomial or
equidistant with D; "" or an all-zero D: none) come from the first CameraInfo on
`<image topic's namespace>/camera_info`, if any.
"""

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import CameraInfoError, Distortion
from neuroloc_ros import bags
from neuroloc_ros.data.base import Frame, PoseDataset, make_frame
from neuroloc_ros.data.matching import PoseMatch, match_poses
from neuroloc_ros.errors import NeuroLocError

__all__ = ["BagDataset", "PoseMatch", "load", "match_poses"]


def _camera(bag: Path, image_topic: str) -> tuple[NDArray[np.float64] | None, Distortion]:
    """The first CameraInfo's K and lens; (None, no distortion) without one."""
    info = bags.first_camera_info(bag, image_topic)
    if info is None:
        return None, Distortion()
    msg = info[0]
    try:
        lens = Distortion.from_camera_info(str(getattr(msg, "distortion_model", "")), getattr(msg, "d", ()))
    except (CameraInfoError, ValueError, TypeError) as exc:
        raise NeuroLocError(
            f"{bag}: the CameraInfo beside {image_topic} has an unusable distortion ({exc})"
        ) from None
    return np.asarray(msg.k, dtype=np.float64).reshape(3, 3), lens


class BagDataset(PoseDataset):
    """Frames whose images stay in the bag; `load_image` reads one message by its bag time."""

    def load_image(self, i: int) -> NDArray[np.uint8]:
        """The RGB image of frame i, read from the bag."""
        frame = self.frames[i]
        image_topic = str(self.info["image_topic"])
        start = int(frame.bag_time_ns)
        messages = bags.iter_messages(frame.image, image_topic, start, start + 1)
        for n, (_, msg) in enumerate(messages):
            if n == frame.bag_index:
                messages.close()
                return bags.rgb_of(msg)
        raise NeuroLocError(f"{frame.image}: no {image_topic} message at bag time {start} ns")


def load(
    root: Path,
    split: str,
    *,
    image_topic: str = bags.IMAGE_TOPIC,
    gt_topic: str = bags.GT_TOPIC,
    max_gap_ms: float = 50.0,
    holdout: int = 0,
) -> BagDataset:
    """Frames of a bag; with `holdout` N > 0 every Nth matched frame is the test split."""
    bags.topic_type(root, image_topic, bags.IMAGE_TYPES)
    if holdout < 0 or holdout == 1:
        raise NeuroLocError(f"--holdout {holdout}: use 0 (whole bag) or N >= 2")
    gt = bags.read_poses(root, gt_topic)
    image_stamps, references = [], []
    previous_time, index = None, 0
    for bag_time, msg in bags.iter_messages(root, image_topic):
        index = index + 1 if bag_time == previous_time else 0
        previous_time = bag_time
        image_stamps.append(bags.stamp_ns(msg))
        references.append((bag_time, index))
    match = match_poses(
        image_stamps,
        gt.stamps_ns,
        gt.positions,
        gt.orientations,
        round(max_gap_ms * 1e6),
    )
    intrinsics, lens = _camera(root, image_topic)
    sequence = root.stem
    frames: list[Frame] = []
    matched_indices = np.flatnonzero(match.matched)
    for k, i in enumerate(matched_indices):
        if holdout and (k % holdout == 0) != (split == "test"):
            continue
        bag_time, index = references[i]
        frames.append(
            make_frame(
                match.positions[k],
                match.orientations[k],
                sequence,
                image_stamps[i],
                root,
                intrinsics=intrinsics,
                distortion=lens,
                bag_time_ns=bag_time,
                bag_index=index,
            )
        )
    info = {
        "image_topic": image_topic,
        "gt_topic": gt_topic,
        "images": len(image_stamps),
        "skipped_without_ground_truth": int(len(image_stamps) - len(matched_indices)),
    }
    return BagDataset(name="bag", root=root, split=split, frames=frames, info=info)
