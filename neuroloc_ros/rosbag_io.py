"""Reading and writing ROS 2 bags (mcap and sqlite3) through rosbags and the Jazzy typestore.

Messages are the typestore's own message objects (not rclpy's); bags are streamed, never
loaded whole. Every problem with a bag or a topic raises NeuroLocError with one line naming
the bag.
"""

import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError, WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from msg_adapters.image import (
    ImageConversionError,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_compressed,
    rgb_to_image,
)
from msg_adapters.pose import canonical, wxyz_to_xyzw, xyzw_to_wxyz
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.mcap_salvage import CutMcapReader, mcap_file

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"

IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
POSE_TYPES = (POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED, ODOMETRY, TRANSFORM_STAMPED)

_STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
# What a damaged bag makes rosbags and its storage back-ends raise.
_BAG_ERRORS = (ReaderError, OSError, EOFError, ValueError, KeyError, IndexError, struct.error, sqlite3.Error)


@cache
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    """Write a new bag: `with BagWriter(path) as bag: bag.add_topic(...); bag.write(...)`."""

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        if storage not in _STORAGES:
            raise NeuroLocError(f"{path}: unknown bag storage {storage!r} (choose mcap or sqlite3)")
        self.path = Path(path)
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=_STORAGES[storage])
        except WriterError as exc:
            raise NeuroLocError(f"{self.path}: cannot create bag ({exc})") from exc
        self._connections: dict[str, object] = {}

    def __enter__(self) -> "BagWriter":
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise NeuroLocError(f"{self.path}: cannot create bag ({exc})") from exc
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._writer.close()

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic and its message type (e.g. `sensor_msgs/msg/Image`)."""
        if topic in self._connections:
            raise NeuroLocError(f"{self.path}: topic {topic} added twice")
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())

    def write(self, topic: str, timestamp_ns: int, msg: object) -> None:
        """Serialise `msg` (a typestore message) with CDR and write it at bag time `timestamp_ns`."""
        connection = self._connections.get(topic)
        if connection is None:
            raise NeuroLocError(f"{self.path}: topic {topic} was not added before writing")
        data = typestore().serialize_cdr(msg, connection.msgtype)
        self._writer.write(connection, int(timestamp_ns), data)


def _header(stamp_ns: int, frame_id: str) -> object:
    types = typestore().types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def image_msg(rgb: NDArray[np.uint8], stamp_ns: int, frame_id: str, encoding: str = "rgb8") -> object:
    """A sensor_msgs/Image of an HxWx3 RGB array."""
    step, data = rgb_to_image(rgb, encoding)
    return typestore().types[IMAGE](
        header=_header(stamp_ns, frame_id),
        height=rgb.shape[0],
        width=rgb.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def compressed_image_msg(
    rgb: NDArray[np.uint8], stamp_ns: int, frame_id: str, fmt: str = "jpeg", quality: int = 90
) -> object:
    """A sensor_msgs/CompressedImage (jpeg or png) of an HxWx3 RGB array."""
    format_string, data = rgb_to_compressed(rgb, fmt, quality)
    return typestore().types[COMPRESSED_IMAGE](
        header=_header(stamp_ns, frame_id), format=format_string, data=np.frombuffer(data, dtype=np.uint8)
    )


def camera_info_msg(K: ArrayLike, width: int, height: int, stamp_ns: int, frame_id: str) -> object:
    """A sensor_msgs/CameraInfo of a pinhole camera without distortion."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    types = typestore().types
    projection = np.zeros((3, 4))
    projection[:, :3] = K
    return types[CAMERA_INFO](
        header=_header(stamp_ns, frame_id),
        height=int(height),
        width=int(width),
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=K.reshape(9),
        r=np.eye(3).reshape(9),
        p=projection.reshape(12),
        binning_x=0,
        binning_y=0,
        roi=types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def pose_stamped_msg(
    position: ArrayLike, orientation_wxyz: ArrayLike, stamp_ns: int, frame_id: str
) -> object:
    """A geometry_msgs/PoseStamped (position in metres, quaternion given w first)."""
    types = typestore().types
    x, y, z = (float(v) for v in np.asarray(position, dtype=np.float64))
    qx, qy, qz, qw = (float(v) for v in wxyz_to_xyzw(canonical(orientation_wxyz)))
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )
    return types[POSE_STAMPED](header=_header(stamp_ns, frame_id), pose=pose)


@contextmanager
def _open(path: str | Path) -> Iterator[Reader | CutMcapReader]:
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


def _cut_mcap(path: Path) -> CutMcapReader | None:
    """The intact part of a cut-off mcap recording (its damage raises while reading), or None."""
    file = mcap_file(path)
    if file is None:
        return None
    try:
        return CutMcapReader(file)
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
        if msgtype == IMAGE:
            return image_to_rgb(msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data)
        if msgtype == COMPRESSED_IMAGE:
            return compressed_to_rgb(msg.format, msg.data)
    except ImageConversionError as exc:
        raise NeuroLocError(f"{msgtype} stamped {stamp_ns(msg)} ns: {exc}") from exc
    raise NeuroLocError(f"a {msgtype} message is not an image (expected one of {', '.join(IMAGE_TYPES)})")
