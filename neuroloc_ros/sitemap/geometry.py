"""Camera poses for the geometry stages: camera-to-world poses (position, w-first quaternion) for OpenCV.

Poses everywhere in the package are camera-to-world in the OpenCV/ROS optical frame (x right, y
down, z forward). OpenCV's projection and PnP use world-to-camera (R_cw, t_cw): x_cam = R_cw X + t_cw.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from msg_adapters.pose import canonical, matrix_to_quat, quat_to_matrix

__all__ = [
    "camera_from_world",
    "optical_axes",
    "pose_from_rvec",
    "project",
]

F64 = NDArray[np.float64]


def camera_from_world(position: F64, wxyz: F64) -> tuple[F64, F64]:
    """(R_cw, t_cw) of a camera-to-world pose."""
    r_wc = quat_to_matrix(wxyz)
    r_cw = r_wc.T
    return r_cw, -r_cw @ np.asarray(position, dtype=np.float64)


def pose_from_rvec(rvec: F64, tvec: F64) -> tuple[F64, F64]:
    """The camera-to-world (position, w-first quaternion with w >= 0) of OpenCV's (rvec, tvec)."""
    r_cw, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    position = -r_cw.T @ np.asarray(tvec, dtype=np.float64).reshape(3)
    return position, canonical(matrix_to_quat(r_cw.T))


def optical_axes(orientations_N4: F64) -> F64:
    """The viewing direction (camera z axis in the world) of each camera-to-world quaternion, (N, 3)."""
    return np.stack([quat_to_matrix(q)[:, 2] for q in np.asarray(orientations_N4).reshape(-1, 4)])


def project(points_N3: F64, r_cw: F64, t_cw: F64, k: F64) -> tuple[F64, F64]:
    """Pixels (N, 2) of world points in a camera, and their depths (N,) along its axis."""
    cam = points_N3 @ r_cw.T + t_cw
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / depth[:, None]
    pixels = uv * np.array([k[0, 0], k[1, 1]]) + np.array([k[0, 2], k[1, 2]])
    return pixels, depth
