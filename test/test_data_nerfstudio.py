"""The `nerfstudio` loader on transforms.json files written here, and its OpenGL-to-optical conversion."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.data import open_dataset
from neuroloc_ros.data.nerfstudio import opengl_to_optical
from neuroloc_ros.errors import NeuroLocError


def project(frame: object, point: np.ndarray) -> np.ndarray:
    """Pixel (u, v) and depth of a world point seen from a Frame (optical axes)."""
    camera = quat_to_matrix(frame.orientation_wxyz).T @ (point - frame.position)
    u, v, _ = frame.intrinsics @ (camera / camera[2])
    return np.array([u, v, camera[2]])


def gl_pose(yaw: float, position: list[float]) -> list[list[float]]:
    """An OpenGL camera-to-world pose (camera looks along its -z, y up) turned by `yaw` about world y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, 0, s, position[0]], [0, 1, 0, position[1]], [-s, 0, c, position[2]], [0, 0, 0, 1]]


def write_capture(root: Path, frames: list[dict], **intrinsics: float) -> None:
    root.mkdir(exist_ok=True)
    (root / "transforms.json").write_text(json.dumps({**intrinsics, "frames": frames}))


def test_opengl_to_optical_axes() -> None:
    optical = opengl_to_optical(np.eye(4))
    # The OpenGL camera looks along world -z with y up: optical z forward = world -z, y down = world -y.
    np.testing.assert_array_equal(optical[:3, 2], [0, 0, -1])
    np.testing.assert_array_equal(optical[:3, 1], [0, -1, 0])
    np.testing.assert_array_equal(optical[:3, 0], [1, 0, 0])


def test_points_in_front_project_where_expected(tmp_path: Path) -> None:
    frames = [
        {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": gl_pose(0.3 * i, [i, 0.5, 0])}
        for i in range(3)
    ]
    write_capture(tmp_path, frames, fl_x=100.0, fl_y=110.0, cx=32.0, cy=24.0, w=64, h=48)
    data = open_dataset("nerfstudio", tmp_path, "train", holdout=3)
    assert [f.image.name for f in data.frames] == ["frame_00001.png", "frame_00002.png"]
    frame = data.frames[0]
    np.testing.assert_allclose(frame.intrinsics, [[100, 0, 32], [0, 110, 24], [0, 0, 1]])
    # A point 2 m ahead of the camera (its OpenGL -z) and 0.2 m above it (OpenGL +y).
    pose = np.array(gl_pose(0.3, [1, 0.5, 0]))
    point = pose[:3, 3] + 2.0 * -pose[:3, 2] + 0.2 * pose[:3, 1]
    u, v, depth = project(frame, point)
    assert depth == pytest.approx(2.0)
    assert u == pytest.approx(32.0)
    assert v == pytest.approx(24.0 - 110 * 0.1)


def test_holdout_and_per_frame_intrinsics(tmp_path: Path) -> None:
    frames = [
        {"file_path": f"./f{i:02d}.png", "transform_matrix": gl_pose(0, [i, 0, 0]), "fl_x": 50.0 + i}
        for i in reversed(range(10))
    ]
    write_capture(tmp_path, frames, camera_angle_x=2 * math.atan(0.5), w=64, h=48)
    test = open_dataset("nerfstudio", tmp_path / "transforms.json", "test", holdout=4)
    np.testing.assert_allclose(test.positions()[:, 0], [0, 4, 8])
    assert [f.intrinsics[0, 0] for f in test.frames] == [50.0, 54.0, 58.0]
    assert len(open_dataset("nerfstudio", tmp_path, "train", holdout=4)) == 7
    # Default holdout 8: frames 0 and 8 are the test split.
    assert len(open_dataset("nerfstudio", tmp_path, "test")) == 2
    del frames[0]["fl_x"]
    write_capture(tmp_path, frames, camera_angle_x=2 * math.atan(0.5), w=64, h=48)
    last = open_dataset("nerfstudio", tmp_path, "train").frames[-1]
    np.testing.assert_allclose(last.intrinsics, [[64, 0, 32], [0, 64, 24], [0, 0, 1]])


def test_file_path_relative_to_the_json(tmp_path: Path) -> None:
    rgb = np.zeros((6, 8, 3), dtype=np.uint8)
    rgb[..., 2] = 200
    (tmp_path / "capture" / "images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "capture" / "images" / "a.png"), rgb[..., ::-1])
    frames = [{"file_path": "images/a", "transform_matrix": gl_pose(0, [0, 0, 0])}] * 3
    write_capture(tmp_path / "capture", frames)
    data = open_dataset("nerfstudio", tmp_path / "capture", "train", holdout=2)
    assert data.frames[0].intrinsics is None
    assert data.frames[0].sequence == "capture"
    np.testing.assert_array_equal(data.load_image(0), rgb)


def test_bad_captures(tmp_path: Path) -> None:
    with pytest.raises(NeuroLocError, match=r"transforms\.json: file not found"):
        open_dataset("nerfstudio", tmp_path)
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(NeuroLocError, match=r"transforms\.json: not valid JSON \(.*line 1"):
        open_dataset("nerfstudio", tmp_path)
    write_capture(tmp_path, [{"file_path": "a.png", "transform_matrix": [[1, 0, 0]]}])
    with pytest.raises(NeuroLocError, match=r"transforms\.json: frame 0 \(a\.png\) has no finite 4x4"):
        open_dataset("nerfstudio", tmp_path)
    write_capture(tmp_path, [{"file_path": "a.png", "transform_matrix": np.diag([2, 2, 2, 1]).tolist()}])
    with pytest.raises(NeuroLocError, match=r"frame a\.png: the 3x3 block is not a rotation matrix"):
        open_dataset("nerfstudio", tmp_path, "test")
    with pytest.raises(NeuroLocError, match="--holdout must be at least 2"):
        open_dataset("nerfstudio", tmp_path, holdout=1)


def write_partial_capture(root: Path, listed: int, present: set[int]) -> None:
    frames = [
        {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": gl_pose(0.1 * i, [i, 0.0, 0.0])}
        for i in range(listed)
    ]
    write_capture(root, frames, fl_x=50.0, cx=16.0, cy=12.0, w=32, h=24)
    (root / "images").mkdir()
    for i in present:
        cv2.imwrite(str(root / "images" / f"frame_{i:05d}.png"), np.full((24, 32, 3), 7 * i, np.uint8))


def test_a_partial_capture_skips_absent_images_with_one_counting_warning(tmp_path: Path, caplog) -> None:
    write_partial_capture(tmp_path, 10, present={0, 1, 2, 4, 5, 8})
    with caplog.at_level("WARNING"):
        train = open_dataset("nerfstudio", tmp_path, "train", holdout=4)
    # listed train frames 1 2 3 5 6 7 9 (test: 0 4 8); of them 3 6 7 9 have no image
    assert [f.image.name for f in train.frames] == ["frame_00001.png", "frame_00002.png", "frame_00005.png"]
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1
    assert "skipped 4 of 7 train frames" in warnings[0]
    assert train.load_image(2)[0, 0, 0] == 35  # the frames kept are the ones whose files exist
    test = open_dataset("nerfstudio", tmp_path, "test", holdout=4)
    assert [f.image.name for f in test.frames] == ["frame_00000.png", "frame_00004.png", "frame_00008.png"]


def test_strict_refuses_a_partial_capture_in_one_line(tmp_path: Path) -> None:
    write_partial_capture(tmp_path, 6, present={1, 2})
    with pytest.raises(NeuroLocError, match=r"transforms\.json: 2 train frames have no image file"):
        open_dataset("nerfstudio", tmp_path, "train", holdout=3, strict=True)
    open_dataset("nerfstudio", tmp_path, "train", holdout=3)  # the default skips them
