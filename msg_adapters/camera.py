"""Pinhole cameras from sensor_msgs/CameraInfo fields, and warping an image to another camera.

A pose regressor answers for the camera it was trained with. An image of the same scene taken with
other intrinsics (a zoom, another lens, a crop) maps to the training camera's image by the
homography K_train * K_live^-1, when the two share the optical centre and orientation, which is
exactly the case of a pure intrinsics change. The warp models no distortion (plumb_bob images are
expected rectified, as image_proc publishes them).

A lens's distortion (`Distortion`: OpenCV's radial-tangential model or its fisheye one) acts in
normalised image coordinates, so it is the same at every resolution of the camera (`scaled_camera`);
`undistort_points` gives the ideal pixel coordinates of image points under the same K, which is
what pose estimation from points (PnP) wants, and `check_distortion` refuses coefficients that do
not invert over the image.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CameraInfoError",
    "CameraInfoFields",
    "Distortion",
    "PinholeCamera",
    "camera_difference",
    "check_distortion",
    "distort_points",
    "same_aspect",
    "scaled_camera",
    "undistort_points",
    "warp_to_camera",
]


# Focal lengths a usable pinhole camera can have, as a share of the image's longer side: 0.05 is a
# field of view of about 169 degrees, 100 one of about 0.6 degrees.
FOCAL_RANGE = (0.05, 100.0)
MAX_SIDE = 1 << 16
"""The largest width or height a camera may have, in pixels (sensor_msgs' fields are uint32)."""


class CameraInfoError(ValueError):
    """CameraInfo fields that do not describe a usable pinhole camera; the message says why."""


class CameraInfoFields(Protocol):
    """The sensor_msgs/CameraInfo fields read here (rclpy's message and rosbags' typestore one alike)."""

    k: Sequence[float] | NDArray[np.float64]
    width: int
    height: int


class PinholeCamera(NamedTuple):
    """Focal lengths and principal point in pixels, at an image of width x height pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_k(cls, k: Sequence[float] | NDArray[np.float64], width: int, height: int) -> PinholeCamera:
        """From a row-major 3 x 3 K (CameraInfo.k) and the image size; CameraInfoError if unusable."""
        try:
            values = np.asarray(k, dtype=np.float64).reshape(-1)
        except (OverflowError, TypeError, ValueError) as exc:  # 10**400, strings, ragged lists
            raise CameraInfoError(f"K is not 9 finite numbers ({exc})") from None
        if values.size != 9:
            raise CameraInfoError(f"K has {values.size} numbers, not 9")
        fx, fy, cx, cy = (float(values[i]) for i in (0, 4, 2, 5))
        if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
            raise CameraInfoError(f"K is not finite (fx {fx}, fy {fy}, cx {cx}, cy {cy})")
        if fx <= 0.0 or fy <= 0.0:
            raise CameraInfoError(f"focal lengths must be > 0, got fx {fx}, fy {fy}")
        if int(width) <= 0 or int(height) <= 0:
            raise CameraInfoError(f"image size {width}x{height} is empty")
        if int(width) > MAX_SIDE or int(height) > MAX_SIDE:
            raise CameraInfoError(f"image size {width}x{height} is larger than {MAX_SIDE} px on a side")
        side = max(int(width), int(height))
        low, high = (share * side for share in FOCAL_RANGE)
        if not (low <= fx <= high and low <= fy <= high):
            raise CameraInfoError(
                f"focal lengths fx {fx:g}, fy {fy:g} are outside [{low:g}, {high:g}] px "
                f"({FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} x the image's longer side {side})"
            )
        if not (0.0 <= cx <= int(width) and 0.0 <= cy <= int(height)):
            raise CameraInfoError(f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image")
        return cls(fx, fy, cx, cy, int(width), int(height))

    @classmethod
    def from_info(cls, msg: CameraInfoFields) -> PinholeCamera:
        """From a CameraInfo message; CameraInfoError if it describes no usable camera."""
        return cls.from_k(msg.k, msg.width, msg.height)

    @classmethod
    def from_dict(cls, values: Mapping[str, float]) -> PinholeCamera:
        """From the model file's metadata `camera` (the keys of this tuple)."""
        try:
            k = [values["fx"], 0.0, values["cx"], 0.0, values["fy"], values["cy"], 0.0, 0.0, 1.0]
            size = [values["width"], values["height"]]
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in [*k, *size]):
                raise TypeError("a value is not a number")
            width, height = (int(v) for v in size)  # OverflowError: inf; ValueError: NaN
            if [width, height] != size:
                raise ValueError(f"width and height {size} are not whole numbers")
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            shown = repr({key: values[key] for key in list(values)[:8]})[:200]
            raise CameraInfoError(f"camera {shown} is not fx fy cx cy width height ({exc})") from None
        return cls.from_k(k, width, height)

    def to_dict(self) -> dict[str, float]:
        """JSON-able, for the model file's metadata."""
        return dict(self._asdict())

    def matrix(self) -> NDArray[np.float64]:
        """The 3 x 3 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _homography(live: PinholeCamera, train: PinholeCamera) -> NDArray[np.float64]:
    """Live pixel -> training pixel."""
    return train.matrix() @ np.linalg.inv(live.matrix())


def camera_difference(live: PinholeCamera, train: PinholeCamera) -> float:
    """How far the live camera is from the training one, as a share of the training image's width.

    The live image is first scaled to the training size (the model resizes any image, so a pure
    resolution change costs nothing); the answer is the largest distance a corner or the centre
    of the image then moves under the warp to the training camera.
    """
    scale = np.diag([train.width / live.width, train.height / live.height, 1.0])
    h = train.matrix() @ np.linalg.inv(scale @ live.matrix())
    w, ht = float(train.width), float(train.height)
    points = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [0.0, ht, 1.0], [w, ht, 1.0], [w / 2, ht / 2, 1.0]]).T
    moved = h @ points
    moved = moved[:2] / moved[2]
    return float(np.linalg.norm(moved - points[:2], axis=0).max() / w)


def warp_to_camera(rgb: NDArray[np.uint8], live: PinholeCamera, train: PinholeCamera) -> NDArray[np.uint8]:
    """`rgb` (taken with `live`) as the training camera would have seen it, at its size."""
    if rgb.shape[:2] != (live.height, live.width):
        raise CameraInfoError(
            f"image {rgb.shape[1]}x{rgb.shape[0]} does not match camera_info {live.width}x{live.height}"
        )
    warped = cv2.warpPerspective(
        rgb, _homography(live, train), (train.width, train.height), flags=cv2.INTER_LINEAR
    )
    return cast(NDArray[np.uint8], warped)


def same_aspect(size: tuple[int, int], other: tuple[int, int]) -> bool:
    """Whether two (width, height) image sizes are resizes of one another, within a pixel of rounding."""
    (w, h), (ow, oh) = size, other
    return abs(w * oh - h * ow) < max(w, ow) + max(h, oh)


def scaled_camera(camera: PinholeCamera, width: int, height: int) -> PinholeCamera:
    """The same lens at another resolution of the same aspect: K scaled by the ratio of the sizes.

    fx and cx scale by width / camera.width, fy and cy by height / camera.height; a size whose
    aspect differs by more than a pixel of rounding (a crop, not a resize) is a CameraInfoError.
    A lens's `Distortion` is the same at both sizes.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise CameraInfoError(f"image size {width}x{height} is empty")
    if not same_aspect((width, height), (camera.width, camera.height)):
        raise CameraInfoError(
            f"a {width}x{height} image is not a resize of the {camera.width}x{camera.height} camera's "
            "(another aspect ratio)"
        )
    sx, sy = width / camera.width, height / camera.height
    k = [camera.fx * sx, 0.0, camera.cx * sx, 0.0, camera.fy * sy, camera.cy * sy, 0.0, 0.0, 1.0]
    return PinholeCamera.from_k(k, width, height)


DISTORTION_COUNTS: dict[str, tuple[int, ...]] = {"none": (0,), "opencv": (4, 5, 8), "fisheye": (4,)}
"""How many coefficients each distortion model takes."""
ROS_DISTORTION_MODELS = {"plumb_bob": "opencv", "rational_polynomial": "opencv", "equidistant": "fisheye"}
"""CameraInfo.distortion_model -> the model here."""
# Iterate the undistortion to convergence (OpenCV's default is 5 steps, short of it in the corners).
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
ROUND_TRIP_PX = 1.0
"""How far a corner of the image may come back from undistorting and distorting it again."""
_RAY_SAMPLES = 64


def _without_zero_tail(values: tuple[float, ...]) -> tuple[float, ...]:
    """OpenCV coefficients at their shortest length: k4 k5 k6 all 0 drop (8 -> 5), then k3 0 (5 -> 4)."""
    if len(values) == 8 and not any(values[5:]):
        values = values[:5]
    if len(values) == 5 and not values[4]:
        values = values[:4]
    return values


@dataclass(frozen=True)
class Distortion:
    """A lens's distortion, in normalised image coordinates (the same at any resolution).

    `model` "none"; "opencv": k1 k2 p1 p2 [k3 [k4 k5 k6]] in OpenCV's order (CameraInfo plumb_bob
    and rational_polynomial, nerfstudio OPENCV); "fisheye": k1 k2 k3 k4 (CameraInfo equidistant,
    nerfstudio OPENCV_FISHEYE, cv2.fisheye). Stored canonically, so equal lenses compare equal:
    trailing zero terms of "opencv" are dropped (8 -> 5 -> 4 coefficients) and all-zero
    coefficients are "none". CameraInfoError when the model, count or values are not usable.
    """

    model: str = "none"
    coefficients: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_COUNTS:
            raise CameraInfoError(
                f"distortion model {self.model!r} is not one of {', '.join(DISTORTION_COUNTS)}"
            )
        try:
            values = tuple(float(v) for v in self.coefficients)
        except (TypeError, ValueError):
            raise CameraInfoError(f"distortion coefficients {self.coefficients!r} are not numbers") from None
        if not all(math.isfinite(v) for v in values):
            raise CameraInfoError(f"{self.model} distortion coefficients {values} are not all finite")
        model = self.model
        if not any(values):
            model, values = "none", ()
        elif len(values) not in DISTORTION_COUNTS[model]:
            counts = " or ".join(str(n) for n in DISTORTION_COUNTS[model])
            raise CameraInfoError(f"{model} distortion takes {counts} coefficients, got {len(values)}")
        if model == "opencv":
            values = _without_zero_tail(values)
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "coefficients", values)

    @classmethod
    def from_camera_info(cls, distortion_model: str, d: Sequence[float] | NDArray[np.float64]) -> Distortion:
        """From CameraInfo's distortion_model and D ("" or all-zero D: none)."""
        values = tuple(float(v) for v in np.asarray(d, dtype=np.float64).reshape(-1))
        if not distortion_model or not any(values):
            return cls()
        if distortion_model not in ROS_DISTORTION_MODELS:
            raise CameraInfoError(
                f"distortion_model {distortion_model!r} is not one of {', '.join(ROS_DISTORTION_MODELS)}"
            )
        return cls(ROS_DISTORTION_MODELS[distortion_model], values)

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> Distortion:
        """From `to_dict`'s form (a file header); CameraInfoError if it is not one."""
        try:
            return cls(str(values["model"]), tuple(cast(Sequence[float], values["coefficients"])))
        except (KeyError, TypeError):
            raise CameraInfoError(f"distortion {dict(values)!r} is not a model and coefficients") from None

    def to_dict(self) -> dict[str, object]:
        """JSON-able: {"model": ..., "coefficients": [...]}."""
        return {"model": self.model, "coefficients": list(self.coefficients)}


def _points(uv_N2: NDArray[np.float64]) -> NDArray[np.float64]:
    points = np.asarray(uv_N2, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"expected points of shape (N, 2), got {points.shape}")
    return points


def undistort_points(
    uv_N2: NDArray[np.float64], camera: PinholeCamera, distortion: Distortion
) -> NDArray[np.float64]:
    """Ideal (undistorted) pixel coordinates of image points, under the same K (the identity for none)."""
    points = _points(uv_N2)
    if distortion.model == "none" or len(points) == 0:
        return points.copy()
    k, d = camera.matrix(), np.array(distortion.coefficients)
    src = points.reshape(-1, 1, 2)
    if distortion.model == "fisheye":
        ideal = cv2.fisheye.undistortPoints(src, k, d, R=None, P=k, criteria=_CRITERIA)
    else:
        ideal = cv2.undistortPoints(src, k, d, R=None, P=k, criteria=_CRITERIA)
    return cast(NDArray[np.float64], np.asarray(ideal, dtype=np.float64).reshape(-1, 2))


def distort_points(
    uv_N2: NDArray[np.float64], camera: PinholeCamera, distortion: Distortion
) -> NDArray[np.float64]:
    """Where ideal pixel coordinates (under K) land in the image the lens takes: undistort's inverse."""
    points = _points(uv_N2)
    if distortion.model == "none" or len(points) == 0:
        return points.copy()
    k, d = camera.matrix(), np.array(distortion.coefficients)
    xy_N2 = (points - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    if distortion.model == "fisheye":
        seen = cv2.fisheye.distortPoints(xy_N2.reshape(-1, 1, 2), k, d)
    else:
        rays_N3 = np.column_stack([xy_N2, np.ones(len(xy_N2))])
        seen, _ = cv2.projectPoints(rays_N3, np.zeros(3), np.zeros(3), k, d)
    return cast(NDArray[np.float64], np.asarray(seen, dtype=np.float64).reshape(-1, 2))


def check_distortion(camera: PinholeCamera, distortion: Distortion) -> None:
    """CameraInfoError (one line) unless the distortion inverts over the whole image.

    The image's corners, undistorted and distorted again, must come back within ROUND_TRIP_PX,
    and the distortion must not fold over: along the ray from the principal point to each
    undistorted corner, the distorted point must move steadily out towards that corner.
    """
    if distortion.model == "none":
        return
    w, h = float(camera.width), float(camera.height)
    corners_N2 = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
    size = f"{camera.width}x{camera.height}"
    where = f"the {distortion.model} distortion {list(distortion.coefficients)} of the {size} image"
    ideal_N2 = undistort_points(corners_N2, camera, distortion)
    back = np.linalg.norm(distort_points(ideal_N2, camera, distortion) - corners_N2, axis=1)
    if not (np.all(np.isfinite(ideal_N2)) and np.all(back <= ROUND_TRIP_PX)):
        worst = float(np.nan_to_num(back, nan=np.inf).max())
        raise CameraInfoError(f"{where} does not invert at its corners (one comes back {worst:.3g} px away)")
    centre = np.array([camera.cx, camera.cy])
    steps = np.linspace(0.0, 1.0, _RAY_SAMPLES + 1)[1:, None]
    for corner, target in zip(corners_N2, ideal_N2, strict=True):
        outward = corner - centre
        reach = float(np.linalg.norm(outward))
        if reach == 0.0:
            continue
        seen = distort_points(centre + steps * (target - centre), camera, distortion)
        progress = (seen - centre) @ (outward / reach)
        if progress[0] <= 0.0 or np.any(np.diff(progress) <= 0.0):
            raise CameraInfoError(
                f"{where} folds over between the principal point and corner {corner.tolist()}"
            )
