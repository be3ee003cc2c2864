"""nerfstudio captures as they come: downscaled images, images_N folders, the lens's distortion."""

import argparse
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.camera import Distortion
from neuroloc_ros.data import add_dataset_arguments, dataset_from_args, open_dataset
from neuroloc_ros.errors import NeuroLocError

DECLARED = {"fl_x": 1500.0, "fl_y": 1490.0, "cx": 960.0, "cy": 540.0, "w": 1920, "h": 1080}
QUARTER_K = [[375.0, 0.0, 240.0], [0.0, 372.5, 135.0], [0.0, 0.0, 1.0]]


def write_capture(
    root: Path, *, size: tuple[int, int] = (480, 270), folder: str = "images", count: int = 4, **top: object
) -> Path:
    """A transforms.json listing `count` frames images/f_XX.png, their PNGs of `size` in `folder`."""
    frames = [
        {"file_path": f"images/f_{i:02d}.png", "transform_matrix": np.eye(4).tolist()} for i in range(count)
    ]
    root.mkdir(parents=True, exist_ok=True)
    (root / "transforms.json").write_text(json.dumps({**DECLARED, **top, "frames": frames}))
    (root / folder).mkdir(exist_ok=True)
    for i in range(count):
        cv2.imwrite(str(root / folder / f"f_{i:02d}.png"), np.full((size[1], size[0], 3), 10 * i, np.uint8))
    return root


def refusal(root: Path, **options: object) -> str:
    with pytest.raises(NeuroLocError) as caught:
        open_dataset("nerfstudio", root, "train", holdout=2, **options)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_downscaled_images_read_with_scaled_intrinsics_and_one_info_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = write_capture(tmp_path)
    reads = []
    imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *args: reads.append(args[0]) or imread(*args))
    with caplog.at_level(logging.INFO, logger="neuroloc_ros.data"):
        data = open_dataset("nerfstudio", root, "train", holdout=2)
    assert len(reads) == 1  # the first image's size is the one image read
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1
    assert "the images are 480x270, 1/4 of the declared 1920x1080: intrinsics scaled" in lines[0]
    for frame in data.frames:
        np.testing.assert_allclose(frame.intrinsics, QUARTER_K)
    camera = data.camera()
    assert (camera.fx, camera.cx, camera.width, camera.height) == (375.0, 240.0, 480, 270)


def test_images_at_the_declared_size_read_as_before_without_a_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = write_capture(tmp_path, size=(1920, 1080), count=2)
    with caplog.at_level(logging.INFO, logger="neuroloc_ros.data"):
        data = open_dataset("nerfstudio", root, "train", holdout=2)
    assert not caplog.records
    np.testing.assert_allclose(data.frames[0].intrinsics, [[1500, 0, 960], [0, 1490, 540], [0, 0, 1]])


def test_rounding_of_an_odd_downscale_is_accepted(tmp_path: Path) -> None:
    root = write_capture(tmp_path, size=(480, 271))
    k = open_dataset("nerfstudio", root, "test", holdout=2).frames[0].intrinsics
    assert k[1, 1] == pytest.approx(1490.0 * 271 / 1080)
    assert k[1, 2] == pytest.approx(540.0 * 271 / 1080)


@pytest.mark.parametrize("size", [(480, 300), (2000, 1125), (640, 480)])
def test_images_of_no_uniform_scale_are_one_line_naming_both_sizes(tmp_path: Path, size: tuple[int, int]):
    message = refusal(write_capture(tmp_path, size=size))
    assert message.startswith(str(tmp_path / "transforms.json"))
    assert (
        f"the images are {size[0]}x{size[1]}, neither the declared 1920x1080 nor a uniform downscale"
        in message
    )


def test_downscale_option_reads_the_images_n_folder(tmp_path: Path) -> None:
    root = write_capture(tmp_path, folder="images_4")
    write_capture(tmp_path, size=(1920, 1080))  # the full-size images beside them
    parser = argparse.ArgumentParser()
    add_dataset_arguments(parser)
    args = parser.parse_args(["nerfstudio", str(root), "--downscale", "4", "--holdout", "2"])
    data = dataset_from_args(args, "train")
    assert [f.image.relative_to(root).as_posix() for f in data.frames] == [
        "images_4/f_01.png",
        "images_4/f_03.png",
    ]
    np.testing.assert_allclose(data.frames[1].intrinsics, QUARTER_K)
    assert data.load_image(1).shape == (270, 480, 3)
    full = open_dataset("nerfstudio", root, "train", holdout=2)
    np.testing.assert_allclose(full.frames[0].intrinsics[0, 0], 1500.0)
    assert "--downscale must be at least 1, got 0" in refusal(root, downscale=0)


def test_downscale_of_an_incomplete_images_n_folder_skips_and_says_which(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = write_capture(tmp_path, folder="images_2", size=(960, 540))
    (root / "images_2" / "f_03.png").unlink()
    with caplog.at_level(logging.WARNING):
        data = open_dataset("nerfstudio", root, "train", holdout=2, downscale=2)
    assert len(data) == 1
    assert "(first: images_2/f_03.png)" in caplog.records[-1].getMessage()
    message = refusal(root, downscale=2, strict=True)
    assert message.endswith("1 train frames have no image file (first: images_2/f_03.png)")


def test_distortion_of_the_capture(tmp_path: Path) -> None:
    lens = {"k1": -0.05, "k2": 0.01, "p1": 0.0002, "p2": -0.0001}
    root = write_capture(tmp_path / "opencv", camera_model="OPENCV", **lens)
    expected = Distortion("opencv", (-0.05, 0.01, 0.0002, -0.0001))
    assert open_dataset("nerfstudio", root).distortion() == expected
    assert all(f.distortion == expected for f in open_dataset("nerfstudio", root).frames)
    root = write_capture(
        tmp_path / "fisheye", camera_model="OPENCV_FISHEYE", k1=0.02, k2=-0.01, k3=0.001, k4=0.0
    )
    assert open_dataset("nerfstudio", root).distortion() == Distortion("fisheye", (0.02, -0.01, 0.001, 0.0))
    root = write_capture(tmp_path / "pinhole", camera_model="PINHOLE")
    assert open_dataset("nerfstudio", root).distortion() == Distortion()
    root = write_capture(tmp_path / "absent")
    assert open_dataset("nerfstudio", root).distortion() == Distortion()


def test_per_frame_distortion_must_agree(tmp_path: Path) -> None:
    root = write_capture(tmp_path, camera_model="OPENCV")
    content = json.loads((root / "transforms.json").read_text())
    content["frames"][3]["k1"] = -0.04
    (root / "transforms.json").write_text(json.dumps(content))
    test = open_dataset("nerfstudio", root, "test", holdout=2)  # frames 0 and 2: no distortion
    assert test.distortion() == Distortion()
    train = open_dataset("nerfstudio", root, "train", holdout=2)
    assert train.frames[1].distortion == Distortion("opencv", (-0.04, 0.0, 0.0, 0.0))
    with pytest.raises(NeuroLocError, match="frames disagree on the lens distortion") as caught:
        train.distortion()
    assert "\n" not in str(caught.value)
    assert "f_01.png: {'model': 'none'" in str(caught.value)


@pytest.mark.parametrize(
    ("top", "expected"),
    [
        (
            {"camera_model": "EQUIRECTANGULAR"},
            "camera_model 'EQUIRECTANGULAR' is not one this reads (PINHOLE,",
        ),
        ({"camera_model": "OPENCV", "k4": 0.1}, "k4 of a perspective camera is nerfstudio's r^8 term"),
        ({"camera_model": "OPENCV", "k1": "strong"}, "frame 0: k1 'strong' is not a finite number"),
        ({"k1": None, "p2": float("inf")}, "p2 inf is not a finite number"),
        ({"camera_model": "OPENCV", "k1": -0.9, "k2": 0.05}, "frame images/f_01.png: the opencv distortion"),
    ],
)
def test_unusable_lenses_are_one_line(tmp_path: Path, top: dict, expected: str) -> None:
    assert expected in refusal(write_capture(tmp_path, **top))


def test_other_formats_record_no_distortion(sample_data: Path) -> None:
    data = open_dataset("7scenes", sample_data / "7scenes-sample" / "stairs")
    assert data.distortion() == Distortion()
