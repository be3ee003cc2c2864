"""The `cambridge` loader on pose files written here: the rotation read as world-to-camera."""

from pathlib import Path

import numpy as np
import pytest

from msg_adapters.pose import matrix_to_quat, quat_to_matrix
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError

HEADER = (
    "Visual Landmark Dataset V1\nCamera Position [X Y Z W P Q R]\n"
    "ImageFile, Camera Position [X Y Z], Camera Orientation [W P Q R]\n"
)
# The first training line of ShopFacade, as quoted in vislearn/LessMore#2.
SHOP = "seq1/frame00001.png -0.157816 -10.413150 1.832074 0.712261 0.682691 -0.123193 0.106962\n"


def write(root: Path, name: str, body: str) -> None:
    root.mkdir(exist_ok=True)
    (root / name).write_text(HEADER + body)


def test_quaternion_is_world_to_camera(tmp_path: Path) -> None:
    # A camera at (1, 2, 3) looking along world +x, upright in a z-up world (optical axes).
    c2w = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    w, x, y, z = matrix_to_quat(c2w.T)
    write(tmp_path, "dataset_train.txt", f"seq2/frame00007.png 1 2 3 {w} {x} {y} {z}\n" + SHOP)
    data = open_dataset("cambridge", tmp_path, "train")
    frame = data.frames[0]
    np.testing.assert_allclose(frame.position, [1, 2, 3])
    np.testing.assert_allclose(quat_to_matrix(frame.orientation_wxyz), c2w, atol=1e-12)
    assert frame.sequence == "seq2"
    assert frame.image == tmp_path / "seq2" / "frame00007.png"
    assert frame.timestamp_ns == 7 * 33_333_333
    # The real line: its camera's down axis points to world -z and it looks horizontally.
    shop = quat_to_matrix(data.frames[1].orientation_wxyz)
    assert shop[:, 1] @ [0, 0, -1] > 0.99
    assert abs(shop[2, 2]) < 0.05
    assert data.sequences() == {"seq2": 1, "seq1": 1}


def test_test_split_and_missing_images(tmp_path: Path) -> None:
    write(tmp_path, "dataset_test.txt", SHOP)
    data = open_dataset("cambridge", tmp_path, "test")
    assert len(data) == 1
    with pytest.raises(NeuroLocError, match=r"seq1/frame00001\.png: image not found"):
        data.load_image(0)


def test_bad_lines(tmp_path: Path) -> None:
    write(tmp_path, "dataset_train.txt", SHOP + "seq1/frame00002.png 1 2 3 1 0 0\n")
    with pytest.raises(NeuroLocError, match=r"dataset_train\.txt:5: expected 'path X Y Z W P Q R'"):
        open_dataset("cambridge", tmp_path)
    write(tmp_path, "dataset_train.txt", SHOP + "seq1/frame00002.png 1 2 3 1 0 0 nan\n")
    with pytest.raises(NeuroLocError, match=r"dataset_train\.txt:5: expected 7 finite numbers"):
        open_dataset("cambridge", tmp_path)
    write(tmp_path, "dataset_train.txt", SHOP + "seq1/frame00002.png 1 2 3 0 0 0 0\n")
    with pytest.raises(NeuroLocError, match=r"dataset_train\.txt:5: zero quaternion"):
        open_dataset("cambridge", tmp_path)
    with pytest.raises(NeuroLocError, match=r"dataset_test\.txt: file not found"):
        open_dataset("cambridge", tmp_path, "test")
