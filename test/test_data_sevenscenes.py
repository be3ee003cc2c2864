"""The `7scenes` loader, the dataset interface and `neuroloc data info`, on the real 7-Scenes sample."""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.cli import main
from neuroloc_ros.data import add_dataset_arguments, dataset_from_args, open_dataset
from neuroloc_ros.errors import NeuroLocError


@pytest.fixture(scope="module")
def stairs(sample_data: Path) -> Path:
    """The real 7-Scenes "stairs" sample (skipped where the samples are absent)."""
    return sample_data / "7scenes-sample" / "stairs"


def test_splits_and_poses(stairs: Path) -> None:
    train = open_dataset("7scenes", stairs, "train")
    test = open_dataset("7scenes", stairs, "test")
    assert train.sequences() == {"seq-02": 3, "seq-03": 3}
    assert test.sequences() == {"seq-01": 3, "seq-04": 3}
    frame = test.frames[0]
    matrix = np.loadtxt(stairs / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(frame.position, matrix[:3, 3])
    np.testing.assert_allclose(
        quat_to_matrix(frame.orientation_wxyz), matrix[:3, :3], atol=2e-4
    )  # the files are orthonormal to ~1e-4
    assert frame.orientation_wxyz[0] >= 0
    assert frame.intrinsics[0, 0] == 585.0
    assert [f.timestamp_ns for f in test.frames[:3]] == [0, 33_333_333, 66_666_666]
    np.testing.assert_allclose(train.positions().mean(axis=0), train.describe()["position_mean"])


def test_load_image_reads_the_jpg(stairs: Path) -> None:
    data = open_dataset("7scenes", stairs, "train")
    rgb = data.load_image(0)
    assert rgb.shape == (480, 640, 3)
    assert rgb.dtype == np.uint8
    bgr = cv2.imread(str(stairs / "seq-02" / "frame-000000.color.jpg"))
    np.testing.assert_array_equal(rgb, bgr[..., ::-1])


@pytest.fixture
def poses(tmp_path: Path, stairs: Path) -> Path:
    """The sample without its images: split files and pose files only."""
    root = tmp_path / "stairs"
    root.mkdir()
    for path in stairs.rglob("*.txt"):
        target = root / path.relative_to(stairs)
        target.parent.mkdir(exist_ok=True)
        shutil.copy(path, target)
    return root


def test_info_without_images(poses: Path, stairs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = poses
    assert not list(root.rglob("*.jpg"))
    assert main(["data", "info", "7scenes", str(root), "--split", "test", "--json"]) == 0
    without = json.loads(capsys.readouterr().out)
    assert main(["data", "info", "7scenes", str(stairs), "--split", "test", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert without["frames"] == full["frames"] == 6
    assert without["sequences"] == {"seq-01": 3, "seq-04": 3}
    np.testing.assert_allclose(without["position_std"], full["position_std"])
    assert main(["data", "info", "7scenes", str(root)]) == 0
    text = capsys.readouterr().out
    assert "frames:" in text
    assert "seq-02 (3), seq-03 (3)" in text
    with pytest.raises(NeuroLocError, match=r"frame-000000\.color\.png: image not found"):
        open_dataset("7scenes", root).load_image(0)


def test_png_preferred_over_jpg(poses: Path) -> None:
    root = poses
    png = np.full((4, 5, 3), (10, 20, 30), dtype=np.uint8)
    cv2.imwrite(str(root / "seq-02" / "frame-000000.color.png"), png[..., ::-1])
    np.testing.assert_array_equal(open_dataset("7scenes", root).load_image(0), png)


def test_intrinsics_of_a_rendered_scene(poses: Path) -> None:
    root = poses
    K = [[58.5, 0.0, 32.0], [0.0, 58.5, 24.0], [0.0, 0.0, 1.0]]
    (root / "synth.json").write_text(json.dumps({"intrinsics": {"K": K}}))
    np.testing.assert_array_equal(open_dataset("7scenes", root).frames[0].intrinsics, K)
    (root / "synth.json").write_text(json.dumps({"intrinsics": {}}))
    with pytest.raises(NeuroLocError, match=r"synth\.json: no intrinsics K"):
        open_dataset("7scenes", root)


def test_malformed_pose_line(poses: Path) -> None:
    root = poses
    pose = root / "seq-03" / "frame-000001.pose.txt"
    lines = pose.read_text().splitlines()
    lines[1] = "0.1 0.2 zero 0.4"
    pose.write_text("\n".join(lines) + "\n")
    with pytest.raises(NeuroLocError, match=r"seq-03/frame-000001\.pose\.txt:2: expected 4 finite numbers"):
        open_dataset("7scenes", root)


def test_split_naming_an_absent_sequence(poses: Path) -> None:
    root = poses
    (root / "TrainSplit.txt").write_text("sequence2\nsequence9\n")
    with pytest.raises(NeuroLocError, match=r"TrainSplit\.txt:2: sequence sequence9 has no directory"):
        open_dataset("7scenes", root)
    (root / "TrainSplit.txt").write_text("sequence2\nseq3\n")
    with pytest.raises(NeuroLocError, match=r"TrainSplit\.txt:2: expected 'sequenceN'"):
        open_dataset("7scenes", root)


def test_missing_split_file_through_the_cli(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "neuroloc_ros.cli", "data", "info", "7scenes", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr == f"neuroloc: error: {tmp_path / 'TrainSplit.txt'}: file not found\n"


def test_dataset_arguments_and_options(stairs: Path) -> None:
    parser = argparse.ArgumentParser()
    add_dataset_arguments(parser)
    args = parser.parse_args(["7scenes", str(stairs), "--holdout", "3"])
    # Options of other formats are ignored by this one.
    assert len(dataset_from_args(args, "test")) == 6
    with pytest.raises(NeuroLocError, match="format 7scenes takes no option holdout"):
        open_dataset("7scenes", stairs, holdout=3)
    with pytest.raises(NeuroLocError, match="unknown dataset format 'kitti'"):
        open_dataset("kitti", stairs)
    with pytest.raises(NeuroLocError, match="unknown split 'val'"):
        open_dataset("7scenes", stairs, "val")
