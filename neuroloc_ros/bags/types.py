"""Message type names, the project's topic names and the ROS 2 Jazzy typestore of rosbags."""

from functools import cache

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

__all__ = [
    "CAMERA_INFO",
    "COMPRESSED_IMAGE",
    "GT_TOPIC",
    "IMAGE",
    "IMAGE_TOPIC",
    "IMAGE_TYPES",
    "ODOMETRY",
    "POSE_STAMPED",
    "POSE_TOPIC",
    "POSE_TYPES",
    "POSE_WITH_COVARIANCE_STAMPED",
    "TRANSFORM_STAMPED",
    "typestore",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"

IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
POSE_TYPES = (POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED, ODOMETRY, TRANSFORM_STAMPED)

# The topics the project's bags, tools and node use by default.
IMAGE_TOPIC = "/camera/image_raw"
GT_TOPIC = "/ground_truth/pose"
POSE_TOPIC = "/neuroloc/pose"


@cache
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)
