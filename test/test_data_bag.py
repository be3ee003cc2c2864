"""The `bag` format and its ground-truth matching, on bags written with BagWriter."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from msg_adapters.camera import Distortion
from msg_adapters.pose import slerp
from neuroloc_ros import bags
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.data.bag import match_poses
from neuroloc_ros.errors import NeuroLocError

MS = 1_000_000
Q0 = np.array([1.0, 0.0, 0.0, 0.0])
Q90 = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])


def test_match_interpolates_between_neighbours() -> None:
    match = match_poses([50 * MS], [0, 100 * MS], [[0, 0, 0], [2, 4, 6]], [Q0, Q90], 60 * MS)
    assert match.matched.tolist() == [True]
    np.testing.assert_allclose(match.positions, [[1, 2, 3]])
    # Halfway between 0 and 90 degrees about z: 45 degrees.
    np.testing.assert_allclose(match.orientations, [[np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)]])


def test_match_skips_images_without_ground_truth() -> None:
    gt_stamps = [100 * MS, 110 * MS, 300 * MS, 310 * MS]
    positions = np.arange(12.0).reshape(4, 3)
    quats = np.tile(Q0, (4, 1))
    images = [90 * MS, 100 * MS, 105 * MS, 200 * MS, 310 * MS, 311 * MS]
    match = match_poses(images, gt_stamps, positions, quats, 50 * MS)
    # before the first sample, exact, between, in a 190 ms hole, exact at the end, after the last
    assert match.matched.tolist() == [False, True, True, False, True, False]
    np.testing.assert_allclose(match.positions, [[0, 1, 2], [1.5, 2.5, 3.5], [9, 10, 11]])


def test_match_handles_duplicate_and_out_of_order_stamps() -> None:
    rng = np.random.default_rng(3)
    stamps = np.arange(0, 200 * MS, 10 * MS)
    positions = np.stack([stamps / MS, np.zeros(20), np.zeros(20)], axis=1)
    quats = slerp(Q0, Q90, np.linspace(0, 1, 20))
    images = rng.integers(0, 190 * MS, size=30)
    ordered = match_poses(images, stamps, positions, quats, 15 * MS)
    # The same samples shuffled, plus a repeat of each stamp with a different pose coming later.
    order = rng.permutation(20)
    repeated_stamps = np.concatenate([stamps[order], stamps])
    repeated_positions = np.concatenate([positions[order], positions + 1000.0])
    repeated_quats = np.concatenate([quats[order], np.tile(Q90, (20, 1))])
    shuffled = match_poses(images, repeated_stamps, repeated_positions, repeated_quats, 15 * MS)
    assert ordered.matched.all()
    np.testing.assert_array_equal(shuffled.matched, ordered.matched)
    np.testing.assert_allclose(shuffled.positions, ordered.positions)
    np.testing.assert_allclose(shuffled.orientations, ordered.orientations)
    np.testing.assert_allclose(ordered.positions[:, 0], images / MS)


def test_match_without_ground_truth() -> None:
    match = match_poses([1, 2], [], np.zeros((0, 3)), np.zeros((0, 4)), MS)
    assert match.matched.tolist() == [False, False]
    assert match.positions.shape == (0, 3)


def frame_rgb(i: int) -> np.ndarray:
    rgb = np.zeros((12, 16, 3), dtype=np.uint8)
    rgb[..., 0] = 10 * i
    rgb[i % 12, :, 1] = 255
    return rgb


def write_bag(
    path: Path,
    storage: str,
    gt_type: str = bags.POSE_STAMPED,
    lens: tuple[str, tuple[float, ...]] | None = None,
) -> None:
    """10 images at 10 Hz; ground truth at 20 Hz, sent out of order, missing around image 7, ending at 8."""
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    start = 5_000_000_000
    with bags.BagWriter(path, storage) as bag:
        bag.add_topic("/camera/image_raw", bags.COMPRESSED_IMAGE)
        bag.add_topic("/camera/camera_info", bags.CAMERA_INFO)
        bag.add_topic("/ground_truth/pose", gt_type)
        for i in range(10):
            stamp = start + i * 100 * MS
            bag.write(
                "/camera/image_raw",
                stamp + 3 * MS,
                bags.compressed_image_msg(frame_rgb(i), stamp, "cam", "png"),
            )
            model, d = lens or ("plumb_bob", (0.0,) * 5)
            info = bags.camera_info_msg(K, 16, 12, stamp, "cam", distortion_model=model, d=d)
            bag.write("/camera/camera_info", stamp + 3 * MS, info)
        gt = [k for k in range(17) if not 13 <= k <= 15]
        for k in reversed(gt):
            stamp = start + k * 50 * MS
            msg = bags.pose_stamped_msg([k * 0.5, 1.0, 0.0], Q0, stamp, "map")
            if gt_type == bags.TRANSFORM_STAMPED:
                types = bags.typestore().types
                transform = types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](x=k * 0.5, y=1.0, z=0.0),
                    rotation=msg.pose.orientation,
                )
                msg = types[gt_type](header=msg.header, child_frame_id="cam", transform=transform)
            bag.write("/ground_truth/pose", start + 900 * MS + (17 - k), msg)


@pytest.mark.parametrize(
    ("storage", "gt_type"), [("mcap", bags.POSE_STAMPED), ("sqlite3", bags.TRANSFORM_STAMPED)]
)
def test_bag_dataset(tmp_path: Path, storage: str, gt_type: str) -> None:
    bag = tmp_path / "run1"
    write_bag(bag, storage, gt_type)
    data = open_dataset("bag", bag, "train", max_gap_ms=60)
    # image 7 (100 ms from the samples at 600 and 800 ms) and image 9 (after the last) are skipped
    assert len(data) == 8
    assert [f.timestamp_ns for f in data.frames] == [
        5_000_000_000 + i * 100 * MS for i in (0, 1, 2, 3, 4, 5, 6, 8)
    ]
    np.testing.assert_allclose(data.positions()[:, 0], [0, 1, 2, 3, 4, 5, 6, 8])
    assert data.frames[0].sequence == "run1"
    np.testing.assert_allclose(data.frames[0].intrinsics, [[20, 0, 8], [0, 20, 6], [0, 0, 1]])
    np.testing.assert_array_equal(data.load_image(7), frame_rgb(8))
    np.testing.assert_array_equal(data.load_image(2), frame_rgb(2))
    description = data.describe()
    assert description["skipped_without_ground_truth"] == 2
    assert description["images"] == 10


def test_bag_holdout_splits(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", "mcap")
    train = open_dataset("bag", tmp_path / "bag", "train", holdout=4)
    test = open_dataset("bag", tmp_path / "bag", "test", holdout=4)
    assert len(train) + len(test) == 8
    # every 4th matched frame: matched images are 0-6 and 8
    assert [f.timestamp_ns for f in test.frames] == [5_000_000_000 + i * 100 * MS for i in (0, 4)]


def test_bag_errors(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", "mcap")
    with pytest.raises(NeuroLocError, match="no topic /gt; the bag has: /camera/camera_info"):
        open_dataset("bag", tmp_path / "bag", gt_topic="/gt")
    with pytest.raises(
        NeuroLocError, match="topic /camera/camera_info is sensor_msgs/msg/CameraInfo, expected"
    ):
        open_dataset("bag", tmp_path / "bag", gt_topic="/camera/camera_info")
    with pytest.raises(NeuroLocError, match="bag not found"):
        open_dataset("bag", tmp_path / "absent")


def test_data_info_on_a_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_bag(tmp_path / "bag", "mcap")
    assert main(["data", "info", "bag", str(tmp_path / "bag"), "--max-gap-ms", "60", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 8
    assert info["skipped_without_ground_truth"] == 2
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "neuroloc_ros.cli",
            "data",
            "info",
            "bag",
            str(tmp_path / "bag"),
            "--gt-topic",
            "/nope",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "no topic /nope; the bag has:" in result.stderr


def test_a_bags_camera_info_distortion_is_the_datasets_lens(tmp_path: Path) -> None:
    write_bag(tmp_path / "plumb", "mcap", lens=("plumb_bob", (-0.1, 0.01, 0.0, 0.0, 0.0)))
    assert open_dataset("bag", tmp_path / "plumb", max_gap_ms=60).distortion() == Distortion(
        "opencv", (-0.1, 0.01, 0.0, 0.0)
    )
    write_bag(tmp_path / "fisheye", "mcap", lens=("equidistant", (0.05, 0.01, 0.0, 0.0)))
    assert open_dataset("bag", tmp_path / "fisheye", max_gap_ms=60).distortion().model == "fisheye"
    write_bag(tmp_path / "none", "mcap")
    assert open_dataset("bag", tmp_path / "none", max_gap_ms=60).distortion() == Distortion()
    write_bag(tmp_path / "odd", "mcap", lens=("kannala", (0.1, 0.0, 0.0, 0.0)))
    with pytest.raises(NeuroLocError, match=r"unusable distortion .*kannala") as caught:
        open_dataset("bag", tmp_path / "odd", max_gap_ms=60)
    assert "\n" not in str(caught.value)
