"""Lens distortion in msg_adapters.camera: undistorting against OpenCV's own projection, the refusals."""

import json

import cv2
import numpy as np
import pytest

from msg_adapters.camera import (
    CameraInfoError,
    Distortion,
    PinholeCamera,
    check_distortion,
    distort_points,
    scaled_camera,
    undistort_points,
)

CAMERA = PinholeCamera(fx=520.0, fy=515.0, cx=318.0, cy=243.0, width=640, height=480)
WIDE = PinholeCamera(fx=350.0, fy=350.0, cx=320.0, cy=240.0, width=640, height=480)
LENSES = [
    (CAMERA, Distortion("opencv", (-0.28, 0.07, 0.0008, -0.0005, 0.02))),  # plumb_bob
    (CAMERA, Distortion("opencv", (1.5, 0.4, 0.0005, -0.0003, 0.01, 1.8, 0.7, 0.05))),  # rational_polynomial
    (WIDE, Distortion("fisheye", (0.05, -0.01, 0.003, -0.001))),  # equidistant
]


def scene_points(camera: PinholeCamera, count: int = 400) -> np.ndarray:
    """3D points in front of the camera whose pinhole image lies inside the image (with a margin)."""
    rng = np.random.default_rng(7)
    uv = rng.uniform([10, 10], [camera.width - 10, camera.height - 10], size=(count, 2))
    depth = rng.uniform(0.5, 20.0, size=(count, 1))
    xy = (uv - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    return np.column_stack([xy, np.ones(count)]) * depth


def opencv_projection(points: np.ndarray, camera: PinholeCamera, lens: Distortion) -> np.ndarray:
    """OpenCV's own projection of 3D points through the lens (what the camera records)."""
    k, d, zero = camera.matrix(), np.array(lens.coefficients), np.zeros(3)
    if lens.model == "fisheye":
        seen, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), zero, zero, k, d)
    else:
        seen, _ = cv2.projectPoints(points, zero, zero, k, d)
    return seen.reshape(-1, 2)


@pytest.mark.parametrize(("camera", "lens"), LENSES, ids=["plumb_bob", "rational", "fisheye"])
def test_undistorting_opencv_projections_gives_the_pinhole_ones(camera: PinholeCamera, lens: Distortion):
    check_distortion(camera, lens)
    points = scene_points(camera)
    pinhole = (camera.matrix() @ (points / points[:, 2:]).T).T[:, :2]
    seen = opencv_projection(points, camera, lens)
    assert np.abs(seen - pinhole).max() > 5.0  # the lens does move the points
    ideal = undistort_points(seen, camera, lens)
    assert np.abs(ideal - pinhole).max() < 0.05
    np.testing.assert_allclose(distort_points(pinhole, camera, lens), seen, atol=1e-6)


def test_no_distortion_is_the_identity() -> None:
    uv = np.array([[0.0, 0.0], [320.5, 200.25], [640.0, 480.0]])
    np.testing.assert_array_equal(undistort_points(uv, CAMERA, Distortion()), uv)
    np.testing.assert_array_equal(distort_points(uv, CAMERA, Distortion()), uv)
    assert undistort_points(np.zeros((0, 2)), CAMERA, LENSES[0][1]).shape == (0, 2)
    check_distortion(CAMERA, Distortion())
    with pytest.raises(ValueError, match=r"shape \(N, 2\), got \(3,\)"):
        undistort_points(np.zeros(3), CAMERA, Distortion())


def test_camera_info_models_and_canonical_form() -> None:
    plumb = Distortion.from_camera_info("plumb_bob", [-0.28, 0.07, 0.0008, -0.0005, 0.0])
    assert plumb == Distortion("opencv", (-0.28, 0.07, 0.0008, -0.0005))  # k3 0 dropped
    rational = Distortion.from_camera_info("rational_polynomial", [0.1, 0, 0, 0, 0.2, 0, 0, 0])
    assert rational.coefficients == (0.1, 0.0, 0.0, 0.0, 0.2)
    fisheye = Distortion.from_camera_info("equidistant", np.array([0.05, -0.01, 0.003, -0.001]))
    assert fisheye.model == "fisheye"
    assert Distortion.from_camera_info("", [0.1, 0.2, 0, 0, 0]) == Distortion()
    assert Distortion.from_camera_info("plumb_bob", [0.0] * 5) == Distortion()
    assert Distortion.from_camera_info("anything", []) == Distortion()
    for lens in (plumb, rational, fisheye, Distortion()):
        assert Distortion.from_dict(json.loads(json.dumps(lens.to_dict()))) == lens
    assert {plumb, Distortion("opencv", (-0.28, 0.07, 0.0008, -0.0005, 0, 0, 0, 0))} == {plumb}


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (
            lambda: Distortion("opencv", (0.1, np.nan, 0, 0)),
            r"coefficients \(0\.1, nan, 0\.0, 0\.0\) are not all",
        ),
        (lambda: Distortion("fisheye", (0.1, np.inf, 0, 0)), "are not all finite"),
        (
            lambda: Distortion("opencv", (0.1, 0.2, 0.0)),
            "opencv distortion takes 4 or 5 or 8 coefficients, got 3",
        ),
        (lambda: Distortion("fisheye", (0.1, 0.2, 0.3, 0.4, 0.5)), "takes 4 coefficients, got 5"),
        (lambda: Distortion("none", (0.1,)), "none distortion takes 0 coefficients, got 1"),
        (lambda: Distortion("brown", (0.1,)), "distortion model 'brown' is not one of none, opencv, fisheye"),
        (lambda: Distortion("opencv", ("a", 0, 0, 0)), "are not numbers"),
        (lambda: Distortion.from_camera_info("kannala", [0.1]), "'kannala' is not one of plumb_bob,"),
        (lambda: Distortion.from_camera_info("plumb_bob", [0.1, np.nan, 0, 0, 0]), "not all finite"),
        (lambda: Distortion.from_dict({"model": "opencv"}), "is not a model and coefficients"),
        (lambda: Distortion.from_dict({"model": "opencv", "coefficients": 3}), "not a model and coeff"),
    ],
)
def test_unusable_coefficients_are_one_line(make: object, expected: str) -> None:
    with pytest.raises(CameraInfoError, match=expected) as caught:
        make()
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("camera", "lens", "expected"),
    [
        # Strong barrel: no ideal point distorts as far out as the corners.
        (CAMERA, Distortion("opencv", (-0.8, 0.1, 0, 0)), "does not invert at its corners"),
        (WIDE, Distortion("fisheye", (-2.0, 0, 0, 0)), "does not invert at its corners"),
        # Turns back and out again inside the image: the undistortion finds a point past the fold.
        (WIDE, Distortion("opencv", (-1.3, 0.63, 0, 0)), r"folds over between the principal point and"),
    ],
)
def test_lenses_that_do_not_invert_over_the_image_are_one_line(
    camera: PinholeCamera, lens: Distortion, expected: str
):
    with pytest.raises(CameraInfoError, match=expected) as caught:
        check_distortion(camera, lens)
    message = str(caught.value)
    assert "\n" not in message
    assert f"the {lens.model} distortion" in message
    assert "of the 640x480 image" in message


def test_scaled_camera_is_the_same_lens_at_another_resolution() -> None:
    full = PinholeCamera(1500.0, 1490.0, 960.0, 540.0, 1920, 1080)
    quarter = scaled_camera(full, 480, 270)
    assert quarter == PinholeCamera(375.0, 372.5, 240.0, 135.0, 480, 270)
    assert scaled_camera(quarter, 1920, 1080) == full
    odd = scaled_camera(full, 480, 271)  # a pixel of rounding
    assert odd.fy == pytest.approx(1490.0 * 271 / 1080)
    # Distortion lives in normalised coordinates: the same ray lands on the scaled pixel.
    lens = LENSES[0][1]
    seen_full = distort_points(np.array([[100.0, 80.0]]), full, lens)
    seen_quarter = distort_points(np.array([[25.0, 20.0]]), quarter, lens)
    np.testing.assert_allclose(seen_quarter, seen_full / 4, atol=1e-9)
    with pytest.raises(CameraInfoError, match=r"a 640x480 image is not a resize of the 1920x1080 camera's"):
        scaled_camera(full, 640, 480)
    with pytest.raises(CameraInfoError, match="image size 0x270 is empty"):
        scaled_camera(full, 0, 270)
