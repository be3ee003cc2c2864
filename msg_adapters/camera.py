"""Pinhole cameras from sensor_msgs/CameraInfo fields, and warping an image to another camera.

A pose regressor answers for the camera it was trained with. An image of the same scene taken with
other intrinsics (a zoom, another lens, a crop) maps to the training camera's image by the
homography K_train * K_live^-1, when the two share the optical centre and orientation, which is
exactly the case of a pure intrinsics change. Distortion is not modelled (plumb_bob images are
expected rectified, as image_proc publishes them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple, Protocol, cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["CameraInfoError", "CameraInfoFields", "PinholeCamera", "camera_difference", "warp_to_camera"]


# Focal lengths a usable pinhole camera can have, as a share of the image's longer side: 0.05 is a
# field of view of about 169 degrees, 100 one of about 0.6 degrees.
FOCAL_RANGE = (0.05, 100.0)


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
        values = np.asarray(k, dtype=np.float64).reshape(-1)
        if values.size != 9:
            raise CameraInfoError(f"K has {values.size} numbers, not 9")
        fx, fy, cx, cy = (float(values[i]) for i in (0, 4, 2, 5))
        if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
            raise CameraInfoError(f"K is not finite (fx {fx}, fy {fy}, cx {cx}, cy {cy})")
        if fx <= 0.0 or fy <= 0.0:
            raise CameraInfoError(f"focal lengths must be > 0, got fx {fx}, fy {fy}")
        if int(width) <= 0 or int(height) <= 0:
            raise CameraInfoError(f"image size {width}x{height} is empty")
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
            return cls.from_k(k, int(values["width"]), int(values["height"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraInfoError(
                f"camera {dict(values)!r} is not fx fy cx cy width height ({exc})"
            ) from None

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
