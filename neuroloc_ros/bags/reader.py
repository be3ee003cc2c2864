"""Reading ROS 2 bags (mcap and sqlite3, cut-off mcap recordings up to the cut) through rosbags.

Messages are the typestore's own message objects (not rclpy's); bags are streamed, never loaded
whole. Every problem with a bag or a topic raises NeuroLocError with one line naming the bag.
"""

import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import McapReader

from msg_adapters.image import ImageConversionError, message_to_rgb
from msg_adapters.pose import canonical, xyzw_to_wxyz
from neuroloc_ros.bags.salvage import CutBeforeTopicsError, CutMcapReader, mcap_file
from neuroloc_ros.bags.types import (
    CAMERA_INFO,
    IMAGE_TYPES,
    ODOMETRY,
    POSE_STAMPED,
    POSE_TYPES,
    POSE_WITH_COVARIANCE_STAMPED,
    TRANSFORM_STAMPED,
    typestore,
)
from neuroloc_ros.errors import NeuroLocError, first_line

__all__ = [
    "Poses",
    "bag_topics",
    "camera_info_topic",
    "first_camera_info",
    "iter_messages",
    "iter_raw",
    "message_counts",
    "pose_of",
    "read_poses",
    "rgb_of",
    "stamp_ns",
    "topic_type",
]

# What a damaged bag makes rosbags and its storage back-ends raise.
_BAG_ERRORS = (ReaderError, OSError, EOFError, ValueError, KeyError, IndexError, struct.error, sqlite3.Error)


@contextmanager
def _open(path: str | Path) -> Iterator[Reader | McapReader | CutMcapReader]:
    """An open Reader; any failure while opening or reading becomes one NeuroLocError line.

    A cut-off mcap recording (no footer) is read up to the cut, where reading raises.
    """
    path = Path(path)
    if not path.exists():
        raise NeuroLocError(f"{path}: bag not found")
    try:
        reader = Reader(path)
        reader.open()
    except _BAG_ERRORS as exc:
        reader = _cut_mcap(path)
        if reader is None:
            raise NeuroLocError(f"{path}: not a readable ROS 2 bag ({first_line(exc)})") from exc
    try:
        yield reader
    except _BAG_ERRORS as exc:
        raise NeuroLocError(f"{path}: bag is corrupt or truncated ({first_line(exc)})") from exc
    finally:
        reader.close()


def _cut_mcap(path: Path) -> McapReader | CutMcapReader | None:
    """The bag's mcap file read without metadata.yaml, or None when it has no one mcap file.

    Whole when the file is intact (only metadata.yaml was unreadable), else its intact part (a
    cut-off recording, whose damage raises while reading, read up to the cut even inside a chunk).
    An mcap file cut off before its first topic raises NeuroLocError saying so.
    """
    file = mcap_file(path)
    if file is None:
        return None
    whole = McapReader(file)
    try:
        whole.open()
    except _BAG_ERRORS:
        pass
    else:
        return whole
    try:
        return CutMcapReader(file)
    except CutBeforeTopicsError as exc:
        raise NeuroLocError(f"{path}: not a readable ROS 2 bag ({exc})") from None
    except _BAG_ERRORS:
        return None


def bag_topics(path: str | Path) -> dict[str, str]:
    """Topic name -> message type of every topic in the bag."""
    with _open(path) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def message_counts(path: str | Path) -> dict[str, int]:
    """Topic name -> number of messages, from the bag's index."""
    counts: dict[str, int] = {}
    with _open(path) as reader:
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    return counts


def topic_type(path: str | Path, topic: str, allowed: tuple[str, ...]) -> str:
    """The message type of `topic`, checked to be one of `allowed`; names the bag's topics if absent."""
    topics = bag_topics(path)
    if topic not in topics:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        raise NeuroLocError(f"{path}: no topic {topic}; the bag has: {listing}")
    if topics[topic] not in allowed:
        raise NeuroLocError(f"{path}: topic {topic} is {topics[topic]}, expected one of {', '.join(allowed)}")
    return topics[topic]


def iter_raw(
    path: str | Path, topic: str, start_ns: int | None = None, stop_ns: int | None = None
) -> Iterator[tuple[int, str, bytes]]:
    """Stream (bag time ns, message type, raw CDR bytes) of one topic in bag-time order.

    `start_ns`/`stop_ns` bound the bag time (start included, stop excluded).
    """
    with _open(path) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            listing = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            raise NeuroLocError(f"{path}: no topic {topic}; the bag has: {listing}")
        for connection, timestamp, raw in reader.messages(
            connections=connections, start=start_ns, stop=stop_ns
        ):
            yield timestamp, connection.msgtype, bytes(raw)


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic (image_transport's convention): <namespace>/camera_info."""
    return image_topic.rsplit("/", 1)[0] + "/camera_info"


def first_camera_info(path: str | Path, image_topic: str) -> tuple[object, bytes] | None:
    """The first CameraInfo beside `image_topic`, deserialised and as raw CDR; None if the bag has none."""
    topic = camera_info_topic(image_topic)
    if bag_topics(path).get(topic) != CAMERA_INFO:
        return None
    for _, msgtype, raw in iter_raw(path, topic):
        return typestore().deserialize_cdr(raw, msgtype), raw
    return None


def iter_messages(
    path: str | Path, topic: str, start_ns: int | None = None, stop_ns: int | None = None
) -> Iterator[tuple[int, object]]:
    """Stream (bag time ns, deserialised message) of one topic in bag-time order."""
    store = typestore()
    for timestamp, msgtype, raw in iter_raw(path, topic, start_ns, stop_ns):
        try:
            msg = store.deserialize_cdr(raw, msgtype)
        except KeyError as exc:
            raise NeuroLocError(
                f"{path}: topic {topic} has message type {msgtype}, unknown to ROS 2 Jazzy"
            ) from exc
        except (ValueError, IndexError, struct.error) as exc:
            raise NeuroLocError(
                f"{path}: a {msgtype} message on {topic} at {timestamp} ns is corrupt"
            ) from exc
        yield timestamp, msg


class Poses(NamedTuple):
    """The poses of one topic in recording order, and the messages as read (bag time ns, message)."""

    stamps_ns: NDArray[np.int64]
    positions: NDArray[np.float64]
    orientations: NDArray[np.float64]
    messages: list[tuple[int, object]]


def read_poses(path: str | Path, topic: str, *, keep_before_damage: bool = False) -> Poses:
    """Every pose on `topic` (PoseStamped, PoseWithCovarianceStamped, Odometry or TransformStamped).

    With `keep_before_damage`, a bag that breaks after its first pose gives the poses before the
    damage (reading the bag's other topics reports it); else the damage raises.
    """
    topic_type(path, topic, POSE_TYPES)
    messages: list[tuple[int, object]] = []
    try:
        for item in iter_messages(path, topic):
            messages.append(item)
    except NeuroLocError:
        if not (keep_before_damage and messages):
            raise
    try:
        poses = [pose_of(msg) for _, msg in messages]
    except NeuroLocError as exc:
        raise NeuroLocError(f"{path}: {topic}: {exc}") from None
    return Poses(
        stamps_ns=np.array([stamp_ns(msg) for _, msg in messages], dtype=np.int64),
        positions=np.reshape([p for p, _ in poses], (-1, 3)),
        orientations=np.reshape([q for _, q in poses], (-1, 4)),
        messages=messages,
    )


def _msgtype(msg: object) -> str:
    return str(getattr(msg, "__msgtype__", type(msg).__name__))


def stamp_ns(msg: object) -> int:
    """The header stamp of a message, in nanoseconds."""
    header = getattr(msg, "header", None)
    if header is None:
        raise NeuroLocError(f"a {_msgtype(msg)} message has no header stamp")
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pose_of(msg: object) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(position (3,), orientation (4,) w first, w >= 0) of a pose, odometry or transform message."""
    msgtype = _msgtype(msg)
    if msgtype == POSE_STAMPED:
        p, q = msg.pose.position, msg.pose.orientation
    elif msgtype in (POSE_WITH_COVARIANCE_STAMPED, ODOMETRY):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
    elif msgtype == TRANSFORM_STAMPED:
        p, q = msg.transform.translation, msg.transform.rotation
    else:
        raise NeuroLocError(f"a {msgtype} message is not a pose (expected one of {', '.join(POSE_TYPES)})")
    try:
        orientation = canonical(xyzw_to_wxyz([q.x, q.y, q.z, q.w]))
    except ValueError as exc:
        raise NeuroLocError(f"a {msgtype} message stamped {stamp_ns(msg)} ns has a zero quaternion") from exc
    return np.array([p.x, p.y, p.z], dtype=np.float64), orientation


def rgb_of(msg: object) -> NDArray[np.uint8]:
    """The HxWx3 uint8 RGB image of a sensor_msgs Image or CompressedImage."""
    msgtype = _msgtype(msg)
    try:
        if msgtype in IMAGE_TYPES:
            return message_to_rgb(msg)  # type: ignore[arg-type]  # a typestore Image or CompressedImage
    except ImageConversionError as exc:
        raise NeuroLocError(f"{msgtype} stamped {stamp_ns(msg)} ns: {exc}") from exc
    raise NeuroLocError(f"a {msgtype} message is not an image (expected one of {', '.join(IMAGE_TYPES)})")
