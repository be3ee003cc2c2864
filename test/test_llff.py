"""The `llff` loader: the real horns capture's own numbers, and small LLFF folders written here."""

import argparse
import logging
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.camera import Distortion
from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.data import add_dataset_arguments, dataset_from_args, open_dataset
from neuroloc_ros.data.llff import read_poses_bounds
from neuroloc_ros.data.nerfstudio import OPENGL_TO_OPTICAL
from neuroloc_ros.errors import NeuroLocError

HORNS_IMAGES = 62
HORNS_SIZE = (504, 378)
HORNS_FOCAL_FULL = 3368.8  # the fifth column's focal length, of the 4032 px wide originals


@pytest.fixture(scope="module")
def horns(sample_data: Path) -> Path:
    """The real LLFF sample (../shared/data/README.md, llff-horns)."""
    folder = sample_data / "llff-horns"
    if not folder.is_dir():
        pytest.skip(f"real sample {folder} not found (see ../shared/data/README.md)")
    return folder


def rotations(data: object) -> np.ndarray:
    return np.stack([quat_to_matrix(q) for q in data.orientations()])


def test_horns_splits_every_eighth_image_and_scales_the_focal_length(horns: Path) -> None:
    names = sorted(p.name for p in (horns / "images").glob("*.png"))
    assert len(names) == HORNS_IMAGES
    test = open_dataset("llff", horns, "test")
    train = open_dataset("llff", horns, "train")
    assert (len(test), len(train)) == (8, 54)
    assert [f.image.name for f in test.frames] == names[0::8]
    assert [f.timestamp_ns for f in test.frames[:2]] == [0, 8 * 33_333_333]
    assert test.sequences() == {"llff-horns": 8}
    rows = np.load(horns / "poses_bounds.npy")
    k = train.frames[0].intrinsics
    assert k[0, 0] == pytest.approx(rows[1, 14] * 504 / 4032)
    assert k[0, 0] == pytest.approx(HORNS_FOCAL_FULL * 504 / 4032, abs=0.01)  # 421.1 px
    np.testing.assert_allclose(k[1:, 1:], [[k[0, 0], 189.0], [0.0, 1.0]])
    assert k[0, 2] == 252.0
    camera = train.camera()
    assert (camera.width, camera.height) == HORNS_SIZE
    assert train.distortion() == Distortion()
    assert train.describe()["units"].startswith("sfm")


def test_horns_axes_are_the_optical_ones(horns: Path) -> None:
    data = open_dataset("llff", horns, "train", holdout=HORNS_IMAGES + 1)  # all but image 0
    rows = np.load(horns / "poses_bounds.npy")[1:]
    llff = rows[:, :15].reshape(-1, 3, 5)
    r = rotations(data)
    np.testing.assert_allclose(data.positions(), llff[:, :, 3])
    # The NeRF code's own conversion to OpenGL axes [right, up, back] = [c1, -c0, c2], then to optical.
    nerf_gl = np.stack([llff[:, :, 1], -llff[:, :, 0], llff[:, :, 2]], axis=2)
    np.testing.assert_allclose(r, nerf_gl @ OPENGL_TO_OPTICAL, atol=1e-6)
    forward, down = r[:, :, 2], r[:, :, 1]
    depth = rows[:, 15:].mean(axis=1, keepdims=True)  # between the near and far bounds of each view
    # Forward-facing and toed in: the views' mid-depth points gather tighter ahead than behind.
    ahead, behind = data.positions() + forward * depth, data.positions() - forward * depth
    assert np.linalg.norm(ahead.std(axis=0)) < 0.8 * np.linalg.norm(behind.std(axis=0))
    to_centre = ahead.mean(axis=0) - data.positions()
    to_centre /= np.linalg.norm(to_centre, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.sum(to_centre * forward, axis=1))).max() < 12.0
    for axis in (forward, down):  # roughly parallel axes, the camera held upright throughout
        mean = axis.mean(axis=0) / np.linalg.norm(axis.mean(axis=0))
        assert np.degrees(np.arccos(axis @ mean)).max() < 15.0


def test_horns_scale_is_said_in_one_info_line(horns: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="neuroloc_ros.data"):
        open_dataset("llff", horns, "test")
    lines = [r.getMessage() for r in caplog.records if "intrinsics scaled" in r.getMessage()]
    assert len(lines) == 1
    assert "504x378, 1/8 of the declared 4032x3024" in lines[0]


def pose_row(rotation: np.ndarray, centre: list[float], hwf: tuple[float, float, float]) -> np.ndarray:
    """One poses_bounds row from an LLFF-axes camera-to-world rotation."""
    matrix = np.column_stack([rotation, centre, hwf])
    return np.concatenate([matrix.reshape(-1), [1.0, 10.0]])


LLFF_IDENTITY = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""LLFF camera axes [down, right, back] of a camera whose optical axes are the world's."""


def write_llff(
    root: Path,
    *,
    rows: int = 4,
    images: int | None = None,
    size: tuple[int, int] = (64, 48),
    hwf: tuple[float, float, float] = (480.0, 640.0, 500.0),
    folder: str = "images",
) -> Path:
    """A small LLFF capture: `rows` poses one metre apart in x, `images` PNGs of `size` (width, height)."""
    (root / folder).mkdir(parents=True, exist_ok=True)
    for i in range(rows if images is None else images):
        cv2.imwrite(str(root / folder / f"img_{i:03d}.png"), np.full((size[1], size[0], 3), i, np.uint8))
    table = np.stack([pose_row(LLFF_IDENTITY, [float(i), 0.0, 0.0], hwf) for i in range(rows)])
    np.save(root / "poses_bounds.npy", table)
    return root


def refusal(root: Path, **options: object) -> str:
    with pytest.raises(NeuroLocError) as caught:
        open_dataset("llff", root, "train", **options)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_synthetic_capture_reads_in_optical_axes(tmp_path: Path) -> None:
    root = write_llff(tmp_path / "scene", rows=5)
    train = open_dataset("llff", root, "train", holdout=2)
    assert [f.image.name for f in train.frames] == ["img_001.png", "img_003.png"]
    np.testing.assert_allclose(rotations(train), np.stack([np.eye(3)] * 2), atol=1e-12)
    np.testing.assert_allclose(train.positions(), [[1, 0, 0], [3, 0, 0]])
    # 64 px of a 640 px declaration: focal 500 -> 50, principal point at the centre.
    np.testing.assert_allclose(train.frames[0].intrinsics, [[50, 0, 32], [0, 50, 24], [0, 0, 1]])
    assert train.sequences() == {"scene": 2}


def test_downscale_reads_the_images_n_folder(tmp_path: Path) -> None:
    root = write_llff(tmp_path, size=(160, 120), folder="images_4")
    assert "this capture has images_4: pass --downscale N" in refusal(root)
    parser = argparse.ArgumentParser()
    add_dataset_arguments(parser)
    args = parser.parse_args(["llff", str(root), "--downscale", "4", "--holdout", "2"])
    data = dataset_from_args(args, "test")
    assert [f.image.parent.name for f in data.frames] == ["images_4", "images_4"]
    np.testing.assert_allclose(data.frames[0].intrinsics, [[125, 0, 80], [0, 125, 60], [0, 0, 1]])
    assert data.load_image(1).shape == (120, 160, 3)


def test_the_row_count_must_be_the_image_count(tmp_path: Path) -> None:
    message = refusal(write_llff(tmp_path, rows=3, images=4))
    assert message.endswith("poses_bounds.npy: 3 rows of poses but 4 images in images/")


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        (np.zeros((4, 15)), r"shape \(4, 15\), expected \(N, 17\)"),
        (np.zeros(17), r"shape \(17,\), expected \(N, 17\)"),
        (np.array([["a"] * 17] * 4), "not one numeric array"),
    ],
)
def test_a_table_of_the_wrong_shape_or_kind_is_refused(tmp_path: Path, table: np.ndarray, expected: str):
    write_llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", table)
    with pytest.raises(NeuroLocError, match=expected):
        read_poses_bounds(tmp_path / "poses_bounds.npy")


def test_pickles_and_other_files_are_refused_in_one_line(tmp_path: Path) -> None:
    write_llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.array([{"pose": 1}] * 4, dtype=object), allow_pickle=True)
    assert "poses_bounds.npy: not a numpy array file (" in refusal(tmp_path)
    (tmp_path / "poses_bounds.npy").write_bytes(pickle.dumps(np.zeros((4, 17))))
    assert "poses_bounds.npy: not a numpy array file (" in refusal(tmp_path)
    (tmp_path / "poses_bounds.npy").write_text("1 2 3\n4 5 6\n")
    assert "poses_bounds.npy: not a numpy array file (" in refusal(tmp_path)
    (tmp_path / "poses_bounds.npy").unlink()
    assert refusal(tmp_path).endswith("poses_bounds.npy: file not found")


def test_bad_rows_are_refused_in_one_line(tmp_path: Path) -> None:
    write_llff(tmp_path)
    table = np.load(tmp_path / "poses_bounds.npy")
    table[2, 3] = np.nan
    np.save(tmp_path / "poses_bounds.npy", table)
    assert refusal(tmp_path).endswith("poses_bounds.npy: row 2 is not finite")
    table[2, 3] = 0.0
    table[1, :3] *= 2.0
    np.save(tmp_path / "poses_bounds.npy", table)
    assert "row 1 (img_001.png): the 3x3 block is not a rotation matrix" in refusal(tmp_path)
    table[1, :3] /= 2.0
    table[3, 14] = 0.0
    np.save(tmp_path / "poses_bounds.npy", table)
    assert "row 3 height, width, focal [480.0, 640.0, 0.0] must be > 0" in refusal(tmp_path)
    table[3, 14], table[3, 9] = 500.0, 320.0
    np.save(tmp_path / "poses_bounds.npy", table)
    assert "the rows declare 2 image sizes (320x480, 640x480), not one" in refusal(tmp_path)


def test_images_of_another_shape_are_refused_naming_both_sizes(tmp_path: Path) -> None:
    message = refusal(write_llff(tmp_path, size=(64, 64)))
    assert "the images are 64x64, neither the declared 640x480 nor a uniform downscale of it" in message


def test_options_are_checked(tmp_path: Path) -> None:
    write_llff(tmp_path)
    assert "--holdout must be at least 2, got 1" in refusal(tmp_path, holdout=1)
    assert "--downscale must be at least 1, got 0" in refusal(tmp_path, downscale=0)
    (tmp_path / "images" / "img_000.png").rename(tmp_path / "images" / "img_000.txt")
    for image in (tmp_path / "images").glob("*.png"):
        image.unlink()
    assert refusal(tmp_path).endswith("images: no .png, .jpg, .jpeg images")
