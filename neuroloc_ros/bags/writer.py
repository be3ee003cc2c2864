"""Writing ROS 2 bags (mcap or sqlite3), and the typestore messages the project writes into them."""

from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError

from msg_adapters.image import rgb_to_compressed, rgb_to_image
from msg_adapters.pose import canonical, wxyz_to_xyzw
from neuroloc_ros.bags.types import CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, POSE_STAMPED, typestore
from neuroloc_ros.errors import NeuroLocError

__all__ = ["BagWriter", "camera_info_msg", "compressed_image_msg", "image_msg", "pose_stamped_msg"]

_STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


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


def camera_info_msg(
    K: ArrayLike,
    width: int,
    height: int,
    stamp_ns: int,
    frame_id: str,
    *,
    distortion_model: str = "plumb_bob",
    d: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
) -> object:
    """A sensor_msgs/CameraInfo (default: a pinhole camera without distortion)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    types = typestore().types
    projection = np.zeros((3, 4))
    projection[:, :3] = K
    return types[CAMERA_INFO](
        header=_header(stamp_ns, frame_id),
        height=int(height),
        width=int(width),
        distortion_model=distortion_model,
        d=np.asarray(d, dtype=np.float64).reshape(-1),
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
