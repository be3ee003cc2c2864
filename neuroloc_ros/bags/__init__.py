"""ROS 2 bags through rosbags, at the ground floor beside msg_adapters.

Reading (`reader`), writing (`writer`), salvaging cut-off mcap recordings (`salvage`), type and
topic names (`types`).

`from neuroloc_ros import bags` gives the whole face: `bags.iter_messages(...)`, `bags.BagWriter`.
"""

from neuroloc_ros.bags.reader import (
    Poses,
    bag_topics,
    camera_info_topic,
    first_camera_info,
    iter_messages,
    iter_raw,
    message_counts,
    pose_of,
    read_poses,
    rgb_of,
    stamp_ns,
    topic_type,
)
from neuroloc_ros.bags.types import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    GT_TOPIC,
    IMAGE,
    IMAGE_TOPIC,
    IMAGE_TYPES,
    ODOMETRY,
    POSE_STAMPED,
    POSE_TOPIC,
    POSE_TYPES,
    POSE_WITH_COVARIANCE_STAMPED,
    TRANSFORM_STAMPED,
    typestore,
)
from neuroloc_ros.bags.writer import (
    BagWriter,
    camera_info_msg,
    compressed_image_msg,
    image_msg,
    pose_stamped_msg,
)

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
    "BagWriter",
    "Poses",
    "bag_topics",
    "camera_info_msg",
    "camera_info_topic",
    "compressed_image_msg",
    "first_camera_info",
    "image_msg",
    "iter_messages",
    "iter_raw",
    "message_counts",
    "pose_of",
    "pose_stamped_msg",
    "read_poses",
    "rgb_of",
    "stamp_ns",
    "topic_type",
    "typestore",
]
