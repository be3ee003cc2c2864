"""A rendered sequence as a ROS 2 bag: image, camera_info and ground-truth pose per frame.

Frame i is stamped START_NS + i / fps (header stamp = bag time), so runs are reproducible.
The ground truth is the camera-to-map pose of the optical frame (x right, y down, z forward).
"""

from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from msg_adapters.pose import matrix_to_quat
from neuroloc_ros import bags

IMAGE_TOPIC = bags.IMAGE_TOPIC
CAMERA_INFO_TOPIC = "/camera/camera_info"
POSE_TOPIC = bags.GT_TOPIC
CAMERA_FRAME = "camera_optical_frame"
MAP_FRAME = "map"
START_NS = 1_700_000_000 * 1_000_000_000  # a fixed epoch, not the wall clock


def _image_type(image: str) -> str:
    return bags.COMPRESSED_IMAGE if image == "compressed" else bags.IMAGE


class SequenceBag:
    """`with SequenceBag(...) as bag: bag.add(index, rgb, rotation, position)` writes one bag."""

    def __init__(
        self,
        path: Path,
        K: NDArray,
        fps: float,
        *,
        storage: str = "mcap",
        image: str = "compressed",
        image_topic: str = IMAGE_TOPIC,
    ) -> None:
        self._writer = bags.BagWriter(path, storage=storage)
        self._K = np.asarray(K, dtype=np.float64)
        self._period_ns = round(1e9 / fps)
        self._image = image
        self._image_topic = image_topic

    def __enter__(self) -> "SequenceBag":
        self._writer.__enter__()
        self._writer.add_topic(self._image_topic, _image_type(self._image))
        self._writer.add_topic(CAMERA_INFO_TOPIC, bags.CAMERA_INFO)
        self._writer.add_topic(POSE_TOPIC, bags.POSE_STAMPED)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._writer.__exit__(exc_type, exc, tb)

    def stamp_ns(self, index: int) -> int:
        """The header stamp (and bag time) of frame `index`."""
        return START_NS + index * self._period_ns

    def add(self, index: int, rgb: NDArray[np.uint8], rotation: NDArray, position: NDArray) -> None:
        """Write frame `index`: image, camera_info and ground truth, all with the same stamp."""
        stamp = self.stamp_ns(index)
        if self._image == "compressed":
            image = bags.compressed_image_msg(rgb, stamp, CAMERA_FRAME, fmt="jpeg")
        else:
            image = bags.image_msg(rgb, stamp, CAMERA_FRAME, encoding="rgb8")
        height, width = rgb.shape[:2]
        info = bags.camera_info_msg(self._K, width, height, stamp, CAMERA_FRAME)
        pose = bags.pose_stamped_msg(position, matrix_to_quat(rotation), stamp, MAP_FRAME)
        self._writer.write(self._image_topic, stamp, image)
        self._writer.write(CAMERA_INFO_TOPIC, stamp, info)
        self._writer.write(POSE_TOPIC, stamp, pose)


def bag_description(image: str, image_topic: str, storage: str) -> dict:
    """What a bag holds, for the dataset's synth.json."""
    return {
        "storage": storage,
        "topics": {
            image_topic: _image_type(image),
            CAMERA_INFO_TOPIC: bags.CAMERA_INFO,
            POSE_TOPIC: bags.POSE_STAMPED,
        },
        "frame_ids": {"camera": CAMERA_FRAME, "ground_truth": MAP_FRAME},
        "stamps": "header stamp = bag time = 1700000000 s + index / fps",
    }
