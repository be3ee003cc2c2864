"""The `robotcar` loader on the real RobotCar loop poses, and on small traversals written here."""

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.data import PoseDataset, open_dataset
from neuroloc_ros.errors import NeuroLocError

TRAVERSAL = "2014-06-26-08-53-56"


@pytest.fixture(scope="module")
def loop(sample_data: Path) -> Path:
    """The real RobotCar loop poses (skipped where the samples are absent)."""
    return sample_data / "robotcar-loop"


@pytest.fixture(scope="module")
def train_ins(loop: Path) -> PoseDataset:
    return open_dataset("robotcar", loop, "train")


@pytest.fixture(scope="module")
def train_vo(loop: Path) -> PoseDataset:
    return open_dataset("robotcar", loop, "train", robotcar_poses="vo")


def test_training_translation_statistics_match_atloc(train_ins: PoseDataset, loop: Path) -> None:
    assert set(train_ins.sequences()) == {"2014-06-26-08-53-56", "2014-06-26-09-24-58"}
    stats = np.loadtxt(loop / "pose_stats.txt")
    # pose_stats.txt lists (northing, easting, -down); our east-north-up positions are
    # (easting, northing, up).
    positions = train_ins.positions()[:, [1, 0, 2]]
    np.testing.assert_allclose(positions.mean(axis=0), stats[0], atol=0.25, rtol=0)
    np.testing.assert_allclose(positions.std(axis=0), stats[1], atol=0.05, rtol=0)


def test_test_split_skips_commented_traversals(loop: Path) -> None:
    test = open_dataset("robotcar", loop, "test")
    assert test.sequences() == {"2014-06-23-15-36-04": len(test)}


def heading_agreement(data: PoseDataset, sequence: str) -> tuple[float, float]:
    frames = [f for f in data.frames if f.sequence == sequence]
    positions = np.stack([f.position for f in frames])
    rotations = quat_to_matrix(np.stack([f.orientation_wxyz for f in frames]))
    motion = positions[5:] - positions[:-5]
    moving = np.linalg.norm(motion, axis=1) > 1.0
    forward = rotations[:-5, :, 2][moving]
    cosine = np.sum(forward * motion[moving], axis=1) / np.linalg.norm(motion[moving], axis=1)
    down = rotations[:, :, 1] @ [0.0, 0.0, -1.0]
    return float(np.median(cosine)), float(np.median(down))


def test_camera_axes_follow_the_car(train_ins: PoseDataset, train_vo: PoseDataset) -> None:
    """The optical z axis points where the car drives and the y axis points down (world -z)."""
    for data in (train_ins, train_vo):
        forward, down = heading_agreement(data, TRAVERSAL)
        assert forward > 0.99
        assert down > 0.99


def test_vo_starts_at_the_ins_pose(train_ins: PoseDataset, train_vo: PoseDataset) -> None:
    vo = train_vo
    ins_frames = {f.timestamp_ns: f for f in train_ins.frames}
    shared = [f for f in vo.frames if f.timestamp_ns in ins_frames][:50]
    assert len(shared) == 50
    gaps = [np.linalg.norm(f.position - ins_frames[f.timestamp_ns].position) for f in shared]
    assert max(gaps) < 1.0
    # ... and drifts away from it later (the two are different sources).
    assert not np.allclose(vo.positions()[-1], train_ins.positions()[-1], atol=0.5)


@pytest.fixture
def traversal(tmp_path: Path, loop: Path) -> Path:
    """One real traversal copied into a loop folder of its own."""
    root = tmp_path / "loop"
    shutil.copytree(loop / TRAVERSAL, root / TRAVERSAL)
    (root / "train_split.txt").write_text(f"# the one traversal\n{TRAVERSAL}\n")
    return root


def test_rows_not_good_are_ignored(traversal: Path) -> None:
    root = traversal
    reference = open_dataset("robotcar", root).positions()
    ins = root / TRAVERSAL / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    shifted = 0
    for i, line in enumerate(lines[1:], start=1):
        fields = line.split(",")
        if fields[1] != "INS_SOLUTION_GOOD":
            fields[5] = str(float(fields[5]) + 1000.0)
            lines[i] = ",".join(fields)
            shifted += 1
    assert shifted > 500
    ins.write_text("\n".join(lines) + "\n")
    np.testing.assert_array_equal(open_dataset("robotcar", root).positions(), reference)


def test_bayer_images_are_demosaiced(traversal: Path) -> None:
    root = traversal
    first = int((root / TRAVERSAL / "stereo.timestamps").read_text().split()[2])
    rgb = np.zeros((16, 20, 3), dtype=np.uint8)
    rgb[...] = (200, 120, 40)
    bayer = np.empty((16, 20), dtype=np.uint8)  # GBRG: G B / R G
    bayer[0::2, 0::2] = rgb[0::2, 0::2, 1]
    bayer[0::2, 1::2] = rgb[0::2, 1::2, 2]
    bayer[1::2, 0::2] = rgb[1::2, 0::2, 0]
    bayer[1::2, 1::2] = rgb[1::2, 1::2, 1]
    (root / TRAVERSAL / "stereo" / "centre").mkdir(parents=True)
    cv2.imwrite(str(root / TRAVERSAL / "stereo" / "centre" / f"{first}.png"), bayer)
    data = open_dataset("robotcar", root)
    assert data.frames[0].timestamp_ns == first * 1000
    image = data.load_image(0)
    assert image.shape == (16, 20, 3)
    np.testing.assert_array_equal(image[4:-4, 4:-4], rgb[4:-4, 4:-4])
    with pytest.raises(NeuroLocError, match="image not found"):
        data.load_image(1)


def test_bad_input(traversal: Path) -> None:
    root = traversal
    (root / "train_split.txt").write_text(f"{TRAVERSAL}\n# 2014-05-14-13-50-20\n2014-01-01-00-00-00\n")
    with pytest.raises(
        NeuroLocError, match=r"train_split\.txt:3: traversal 2014-01-01-00-00-00 has no directory"
    ):
        open_dataset("robotcar", root)
    (root / "train_split.txt").write_text(f"{TRAVERSAL}\n")
    ins = root / TRAVERSAL / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    lines[41] = lines[41].replace(",620", ",six")
    ins.write_text("\n".join(lines) + "\n")
    with pytest.raises(NeuroLocError, match=r"ins\.csv:42: expected 6 finite numbers"):
        open_dataset("robotcar", root)
    lines[41] = "1403772869,INS_SOLUTION_GOOD"
    ins.write_text("\n".join(lines) + "\n")
    with pytest.raises(NeuroLocError, match=r"ins\.csv:42: expected 15 comma-separated fields, got 2"):
        open_dataset("robotcar", root)
    ins.unlink()
    with pytest.raises(NeuroLocError, match=r"gps/ins\.csv: file not found"):
        open_dataset("robotcar", root)
