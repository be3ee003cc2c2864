"""neuroloc_ros.bags: writing and reading real bags (mcap and sqlite3) and its one-line errors."""

from pathlib import Path

import numpy as np
import pytest

from neuroloc_ros import bags
from neuroloc_ros.errors import NeuroLocError

RGB = (np.arange(6 * 8 * 3) * 7 % 256).astype(np.uint8).reshape(6, 8, 3)
K = np.array([[50.0, 0.0, 4.0], [0.0, 51.0, 3.0], [0.0, 0.0, 1.0]])


def write_sample(path: Path, storage: str) -> None:
    with bags.BagWriter(path, storage) as bag:
        bag.add_topic("/cam/image_raw", bags.IMAGE)
        bag.add_topic("/cam/compressed", bags.COMPRESSED_IMAGE)
        bag.add_topic("/cam/camera_info", bags.CAMERA_INFO)
        bag.add_topic("/gt", bags.POSE_STAMPED)
        for i in range(3):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            bag.write("/cam/image_raw", stamp + 5, bags.image_msg(RGB + i, stamp, "cam"))
            bag.write("/cam/compressed", stamp + 6, bags.compressed_image_msg(RGB, stamp, "cam", "png"))
            bag.write("/cam/camera_info", stamp + 7, bags.camera_info_msg(K, 8, 6, stamp, "cam"))
            q = np.array([np.cos(0.1 * i), 0.0, 0.0, np.sin(0.1 * i)])
            bag.write("/gt", stamp + 8, bags.pose_stamped_msg([i, 2.0, 3.0], q, stamp, "map"))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag"
    write_sample(bag, storage)
    assert bags.bag_topics(bag) == {
        "/cam/image_raw": bags.IMAGE,
        "/cam/compressed": bags.COMPRESSED_IMAGE,
        "/cam/camera_info": bags.CAMERA_INFO,
        "/gt": bags.POSE_STAMPED,
    }
    assert bags.message_counts(bag) == dict.fromkeys(bags.bag_topics(bag), 3)
    images = list(bags.iter_messages(bag, "/cam/image_raw"))
    assert [t for t, _ in images] == [1_700_000_000_000_000_005 + i * 100_000_000 for i in range(3)]
    for i, (_, msg) in enumerate(images):
        assert bags.stamp_ns(msg) == 1_700_000_000_000_000_000 + i * 100_000_000
        np.testing.assert_array_equal(bags.rgb_of(msg), RGB + i)
    for _, msg in bags.iter_messages(bag, "/cam/compressed"):
        np.testing.assert_array_equal(bags.rgb_of(msg), RGB)
    _, info = next(bags.iter_messages(bag, "/cam/camera_info"))
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), K)
    assert (info.width, info.height) == (8, 6)
    poses = [bags.pose_of(msg) for _, msg in bags.iter_messages(bag, "/gt")]
    np.testing.assert_allclose(poses[2][0], [2.0, 2.0, 3.0])
    np.testing.assert_allclose(poses[2][1], [np.cos(0.2), 0.0, 0.0, np.sin(0.2)])


def test_iter_raw_replays_cdr_and_bounds_time(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    write_sample(bag, "mcap")
    raw = list(bags.iter_raw(bag, "/gt"))
    assert [m for _, m, _ in raw] == [bags.POSE_STAMPED] * 3
    msg = bags.typestore().deserialize_cdr(raw[1][2], raw[1][1])
    assert bags.stamp_ns(msg) == 1_700_000_000_100_000_000
    start = raw[1][0]
    assert [t for t, _, _ in bags.iter_raw(bag, "/gt", start, start + 1)] == [start]


def test_pose_of_every_ground_truth_type(tmp_path: Path) -> None:
    types = bags.typestore().types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=4, nanosec=5), frame_id="map"
    )
    point = types["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=0.5)
    # A quaternion with negative w comes back flipped onto w >= 0.
    quat = types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.6, z=0.0, w=-0.8)
    pose = types["geometry_msgs/msg/Pose"](position=point, orientation=quat)
    covariance = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](
            linear=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        ),
        covariance=np.zeros(36),
    )
    transform = types["geometry_msgs/msg/Transform"](
        translation=types["geometry_msgs/msg/Vector3"](x=1.0, y=-2.0, z=0.5), rotation=quat
    )
    messages = {
        bags.POSE_WITH_COVARIANCE_STAMPED: types[bags.POSE_WITH_COVARIANCE_STAMPED](
            header=header, pose=covariance
        ),
        bags.ODOMETRY: types[bags.ODOMETRY](
            header=header, child_frame_id="base", pose=covariance, twist=twist
        ),
        bags.TRANSFORM_STAMPED: types[bags.TRANSFORM_STAMPED](
            header=header, child_frame_id="cam", transform=transform
        ),
    }
    with bags.BagWriter(tmp_path / "gt") as writer:
        for msgtype, msg in messages.items():
            writer.add_topic(f"/{msgtype.split('/')[-1]}", msgtype)
            writer.write(f"/{msgtype.split('/')[-1]}", 10, msg)
    bag = tmp_path / "gt"
    for msgtype in messages:
        ((_, msg),) = bags.iter_messages(bag, f"/{msgtype.split('/')[-1]}")
        position, orientation = bags.pose_of(msg)
        np.testing.assert_allclose(position, [1.0, -2.0, 0.5])
        np.testing.assert_allclose(orientation, [0.8, 0.0, -0.6, 0.0])
        assert bags.stamp_ns(msg) == 4_000_000_005


def test_missing_bag(tmp_path: Path) -> None:
    with pytest.raises(NeuroLocError, match=r"nothing\.mcap: bag not found"):
        bags.bag_topics(tmp_path / "nothing.mcap")


def test_corrupt_and_truncated_bags(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a bag at all" * 100)
    with pytest.raises(NeuroLocError, match=r"garbage\.mcap: not a readable ROS 2 bag") as caught:
        bags.bag_topics(garbage)
    assert "\n" not in str(caught.value)
    write_sample(tmp_path / "bag", "mcap")
    whole = (tmp_path / "bag" / "bag.mcap").read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(whole[: len(whole) * 2 // 3])
    with pytest.raises(NeuroLocError, match=r"truncated\.mcap: ") as caught:
        list(bags.iter_messages(truncated, "/cam/image_raw"))
    assert "\n" not in str(caught.value)
    db = tmp_path / "broken.db3"
    db.write_bytes(b"SQLite format 3\x00" + b"\xff" * 2000)
    with pytest.raises(NeuroLocError, match=r"broken\.db3: "):
        bags.bag_topics(db)


def test_missing_topic_lists_the_topics(tmp_path: Path) -> None:
    write_sample(tmp_path / "bag", "sqlite3")
    with pytest.raises(
        NeuroLocError, match="no topic /camera/image_raw; the bag has: /cam/camera_info"
    ) as caught:
        list(bags.iter_messages(tmp_path / "bag", "/camera/image_raw"))
    assert "/gt" in str(caught.value)
    with pytest.raises(
        NeuroLocError, match=r"no topic /x; the bag has: .*/gt \(geometry_msgs/msg/PoseStamped\)"
    ):
        bags.topic_type(tmp_path / "bag", "/x", bags.POSE_TYPES)


def test_wrong_message_type(tmp_path: Path) -> None:
    write_sample(tmp_path / "bag", "mcap")
    with pytest.raises(NeuroLocError, match="topic /cam/image_raw is sensor_msgs/msg/Image, expected one of"):
        bags.topic_type(tmp_path / "bag", "/cam/image_raw", bags.POSE_TYPES)
    ((_, image),) = list(bags.iter_messages(tmp_path / "bag", "/cam/image_raw"))[:1]
    with pytest.raises(NeuroLocError, match="sensor_msgs/msg/Image message is not a pose"):
        bags.pose_of(image)
    ((_, pose),) = list(bags.iter_messages(tmp_path / "bag", "/gt"))[:1]
    with pytest.raises(NeuroLocError, match="PoseStamped message is not an image"):
        bags.rgb_of(pose)


def test_writer_refuses_an_existing_bag(tmp_path: Path) -> None:
    write_sample(tmp_path / "bag", "mcap")
    with pytest.raises(NeuroLocError, match="cannot create bag"), bags.BagWriter(tmp_path / "bag"):
        pass
