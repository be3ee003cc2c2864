"""The `colmap` format: models written by pycolmap itself (.bin and .txt), read back through the CLI."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.camera import Distortion
from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError

pycolmap = pytest.importorskip("pycolmap")

WIDTH, HEIGHT = 64, 48
COUNT = 10


def rotation_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    vector = axis * np.radians(degrees)
    return cv2.Rodrigues(vector)[0]


def true_poses() -> list[tuple[np.ndarray, np.ndarray]]:
    """(camera-to-world rotation in optical axes, camera centre) of COUNT cameras on an arc."""
    poses = []
    for i in range(COUNT):
        rotation = rotation_about(np.array([0.2, 1.0, 0.1]), 8.0 * i)
        poses.append((rotation, np.array([0.3 * i, -0.1 * i, 0.05 * i * i])))
    return poses


def write_model(
    root: Path,
    *,
    model: str = "OPENCV",
    params: tuple[float, ...] = (50.0, 52.0, 32.5, 24.5, 0.01, -0.002, 0.001, 0.0005),
    text: bool = False,
    layout: str = "sparse/0",
    images: bool = True,
) -> Path:
    """A Reconstruction with true_poses() written by pycolmap, and an images folder of small PNGs."""
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, model, 50.0, WIDTH, HEIGHT)
    camera.params = list(params)
    reconstruction.add_camera_with_trivial_rig(camera)
    for i, (c2w, centre) in enumerate(true_poses()):
        image = pycolmap.Image(name=f"img{i:02d}.png", camera_id=1, image_id=i + 1)
        rotation = c2w.T  # world-to-camera
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        reconstruction.add_image_with_trivial_frame(image, cam_from_world)
    folder = root / layout if layout else root
    folder.mkdir(parents=True, exist_ok=True)
    if text:
        reconstruction.write_text(folder)
    else:
        reconstruction.write(folder)
    if images:
        (root / "images").mkdir(exist_ok=True)
        for i in range(COUNT):
            cv2.imwrite(
                str(root / "images" / f"img{i:02d}.png"), np.full((HEIGHT, WIDTH, 3), 10 * i, np.uint8)
            )
    return root


def all_frames(root: Path, **options: object) -> list:
    frames = open_dataset("colmap", root, "train", **options).frames
    frames += open_dataset("colmap", root, "test", **options).frames
    return sorted(frames, key=lambda f: f.image.name)


@pytest.mark.parametrize("text", [False, True], ids=["bin", "txt"])
def test_poses_come_back_camera_to_world_in_optical_axes(tmp_path: Path, text: bool) -> None:
    root = write_model(tmp_path, text=text)
    frames = all_frames(root)
    assert [f.image.name for f in frames] == [f"img{i:02d}.png" for i in range(COUNT)]
    for frame, (rotation, centre) in zip(frames, true_poses(), strict=True):
        np.testing.assert_allclose(frame.position, centre, atol=1e-9)
        np.testing.assert_allclose(quat_to_matrix(frame.orientation_wxyz), rotation, atol=1e-9)


def test_intrinsics_move_to_opencvs_pixel_centres_and_the_lens_is_kept(tmp_path: Path) -> None:
    frame = all_frames(write_model(tmp_path))[0]
    np.testing.assert_allclose(frame.intrinsics, [[50.0, 0, 32.0], [0, 52.0, 24.0], [0, 0, 1]])
    assert frame.distortion == Distortion("opencv", (0.01, -0.002, 0.001, 0.0005))


@pytest.mark.parametrize(
    ("model", "params", "expected"),
    [
        ("SIMPLE_PINHOLE", (50.0, 32.5, 24.5), Distortion()),
        ("PINHOLE", (50.0, 51.0, 32.5, 24.5), Distortion()),
        ("SIMPLE_RADIAL", (50.0, 32.5, 24.5, 0.02), Distortion("opencv", (0.02, 0.0, 0.0, 0.0))),
        ("RADIAL", (50.0, 32.5, 24.5, 0.02, -0.01), Distortion("opencv", (0.02, -0.01, 0.0, 0.0))),
        (
            "OPENCV_FISHEYE",
            (50.0, 50.0, 32.5, 24.5, 0.01, 0.002, 0.0, 0.0),
            Distortion("fisheye", (0.01, 0.002, 0, 0)),
        ),
    ],
)
def test_each_camera_model_maps_to_a_distortion(tmp_path: Path, model: str, params: tuple, expected) -> None:
    data = open_dataset("colmap", write_model(tmp_path, model=model, params=params), "train")
    assert data.distortion() == expected
    assert data.frames[0].intrinsics[0, 2] == pytest.approx(32.0)


def test_every_eighth_image_is_the_test_split_and_units_say_sfm(tmp_path: Path) -> None:
    root = write_model(tmp_path)
    test = open_dataset("colmap", root, "test")
    assert [f.image.name for f in test.frames] == ["img00.png", "img08.png"]
    assert len(open_dataset("colmap", root, "train")) == COUNT - 2
    assert [f.image.name for f in open_dataset("colmap", root, "test", holdout=3).frames] == [
        "img00.png",
        "img03.png",
        "img06.png",
        "img09.png",
    ]
    assert test.info["units"] == "scale unknown: poses in SfM units"


@pytest.mark.parametrize("layout", ["sparse/0", "sparse", ""])
def test_the_documented_layouts_are_found(tmp_path: Path, layout: str) -> None:
    root = write_model(tmp_path, layout=layout)
    assert len(all_frames(root)) == COUNT


def test_a_model_folder_as_root_finds_the_images_beside_it(tmp_path: Path) -> None:
    write_model(tmp_path)
    assert len(all_frames(tmp_path / "sparse" / "0")) == COUNT


def test_data_info_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_model(tmp_path)
    assert main(["data", "info", "colmap", str(root), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "colmap"
    assert info["frames"] == COUNT - 2
    assert info["units"] == "scale unknown: poses in SfM units"
    assert info["registered_images"] == COUNT


def test_images_elsewhere_with_the_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_model(tmp_path / "project")
    (root / "images").rename(tmp_path / "photos")
    assert main(["data", "info", "colmap", str(root)]) == 2
    assert "no images/ folder" in capsys.readouterr().err
    args = ["data", "info", "colmap", str(root), "--colmap-images", str(tmp_path / "photos"), "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == COUNT - 2


def one_line(exc: pytest.ExceptionInfo[NeuroLocError]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_a_camera_model_it_cannot_use_is_refused_in_one_line(tmp_path: Path) -> None:
    root = write_model(tmp_path, model="FOV", params=(50.0, 50.0, 32.5, 24.5, 0.1))
    with pytest.raises(NeuroLocError) as exc:
        open_dataset("colmap", root, "train")
    assert "is a FOV camera, not one this reads" in one_line(exc)


def test_a_missing_image_is_refused_in_one_line(tmp_path: Path) -> None:
    root = write_model(tmp_path)
    (root / "images" / "img03.png").unlink()
    with pytest.raises(NeuroLocError) as exc:
        open_dataset("colmap", root, "train")
    assert "1 of 10 registered images are not in" in one_line(exc)
    assert "img03.png" in one_line(exc)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_corrupt_bin_is_refused_in_one_line(tmp_path: Path, damage: str) -> None:
    root = write_model(tmp_path)
    images_bin = root / "sparse" / "0" / "images.bin"
    content = images_bin.read_bytes()
    images_bin.write_bytes(content[: len(content) // 2] if damage == "truncated" else b"\x07" * 40)
    with pytest.raises(NeuroLocError) as exc:
        open_dataset("colmap", root, "train")
    assert "not a COLMAP model pycolmap can read" in one_line(exc)


def test_no_model_and_a_partial_model_are_refused(tmp_path: Path) -> None:
    with pytest.raises(NeuroLocError, match="no COLMAP model"):
        open_dataset("colmap", tmp_path, "train")
    root = write_model(tmp_path / "partial")
    (root / "sparse" / "0" / "points3D.bin").unlink()
    with pytest.raises(NeuroLocError, match="without points3D"):
        open_dataset("colmap", root, "train")


@pytest.mark.slow  # map builds
def test_a_model_without_points_triangulates_and_cannot_give_its_points(tmp_path, tiny_model, capsys) -> None:
    root = write_model(tmp_path / "project")  # poses, no 3D points
    build = ["map", "build", "colmap", str(root), "--model", str(tiny_model), "--quiet"]
    build += ["-o", str(tmp_path / "m.map")]
    assert main([*build, "--points", "reconstruction"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "sparse/0: the model has no 3D points (--points triangulate)" in err
    # auto triangulates instead; these blank images then have no features to triangulate
    assert main([*build, "--points", "auto"]) == 2
    assert "no 3D point could be triangulated between its keyframes" in capsys.readouterr().err
