"""The node's output messages, built by pure functions (no DDS): poses, grid cell, diagnostics."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from msg_adapters.pose import compose, quat_to_matrix, wxyz_to_xyzw, xyzw_to_wxyz
from neuroloc_ros.modelfile.localizer import Prediction
from neuroloc_ros.node.camera import CameraVerdict
from neuroloc_ros.node.params import NodeSettings, covariance_diagonal
from neuroloc_ros.node.serving import ServingModel
from neuroloc_ros.node.stats import StatsSnapshot

__all__ = [
    "OutputConstants",
    "diagnostic_status",
    "frame_covariance",
    "grid_marker",
    "output_constants",
    "pose_msg",
    "pose_with_covariance_msg",
    "robot_pose",
    "stamp_problem",
    "stamp_seconds",
]

MARKER_LIFETIME = Duration(sec=2)


@dataclass(frozen=True)
class OutputConstants:
    """What every published frame shares until the settings or the model change."""

    extrinsic_position: np.ndarray
    extrinsic_wxyz: np.ndarray
    covariance: list[float]
    cell_size: tuple[float, float, float]


def output_constants(settings: NodeSettings, model: ServingModel) -> OutputConstants:
    """The extrinsic, constant covariance matrix and grid cell size for these settings and this model."""
    ext = np.asarray(settings.camera_to_base, dtype=np.float64)
    size = model.localizer.grid.cell_size
    return OutputConstants(
        extrinsic_position=ext[:3],
        extrinsic_wxyz=xyzw_to_wxyz(ext[3:]),
        covariance=np.diag(covariance_diagonal(settings, model.localizer.metadata)).ravel().tolist(),
        cell_size=(float(size[0]), float(size[1]), float(size[2])),
    )


def stamp_seconds(stamp: Time) -> float:
    """A header stamp in seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


def stamp_problem(stamp: Time) -> str:
    """Why a header stamp is not a valid time (negative, or nanosec >= 1e9), or ""."""
    if stamp.sec < 0 or not 0 <= stamp.nanosec < 1_000_000_000:
        return f"header stamp sec {stamp.sec} nanosec {stamp.nanosec} is invalid (negative or nanosec >= 1e9)"
    return ""


def robot_pose(prediction: Prediction, const: OutputConstants) -> tuple[np.ndarray, np.ndarray]:
    """The base frame's pose (position, w x y z) from the first frame's camera pose and the extrinsic."""
    return compose(
        prediction.position[0], prediction.orientation_wxyz[0], const.extrinsic_position, const.extrinsic_wxyz
    )


def frame_covariance(settings: NodeSettings, prediction: Prediction, const: OutputConstants) -> list[float]:
    """The frame's 6 x 6 covariance of the base pose, row-major.

    The model's (or the refinement's) per-frame one when it has it and pose_covariance_diagonal asks
    for the model's, else the constant (the parameter, or the validation RMS errors squared). A
    per-frame covariance is of the camera pose; the base's position moves with the camera's rotation
    by the lever arm a = R_wc t_cb: J = [[I, -[a]x], [0, I]], covariance J C J^T (the rotation,
    about the map axes, is the same).
    """
    if not settings.uses_model_covariance or prediction.covariance is None:
        return const.covariance
    lever = quat_to_matrix(prediction.orientation_wxyz[0]) @ np.asarray(
        const.extrinsic_position, dtype=np.float64
    )
    jacobian = np.eye(6)
    jacobian[:3, 3:] = -np.array(
        [[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]]
    )
    return (jacobian @ prediction.covariance[0] @ jacobian.T).ravel().tolist()


def pose_msg(header: Header, position: Sequence[float], wxyz: Sequence[float]) -> PoseStamped:
    """A PoseStamped of a position and a w x y z quaternion."""
    pose = PoseStamped(header=header)
    _fill_pose(pose.pose, position, wxyz)
    return pose


def pose_with_covariance_msg(
    header: Header, position: Sequence[float], wxyz: Sequence[float], covariance: Sequence[float]
) -> PoseWithCovarianceStamped:
    """A PoseWithCovarianceStamped (also what amcl reads on /initialpose)."""
    msg = PoseWithCovarianceStamped(header=header)
    _fill_pose(msg.pose.pose, position, wxyz)
    msg.pose.covariance = [float(v) for v in covariance]
    return msg


def _fill_pose(pose: Pose, position: Sequence[float], wxyz: Sequence[float]) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in wxyz_to_xyzw(np.asarray(wxyz, dtype=np.float64)))


def grid_marker(header: Header, prediction: Prediction, cell_size: tuple[float, float, float]) -> Marker:
    """The predicted grid cell as a translucent cube, for rviz."""
    index = int(prediction.grid_index[0])
    marker = Marker(header=header, ns="neuroloc_grid", id=index, type=Marker.CUBE, action=Marker.ADD)
    cx, cy, cz = (float(v) for v in prediction.grid_center[0])
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = cx, cy, cz
    marker.pose.orientation.w = 1.0
    marker.scale.x, marker.scale.y, marker.scale.z = cell_size
    marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.1, 0.8, 0.3, 0.4
    marker.lifetime = MARKER_LIFETIME
    return marker


def diagnostic_status(  # noqa: PLR0917 (the status's parts, in DiagnosticStatus's order)
    name: str,
    hardware_id: str,
    state: str,
    snap: StatsSnapshot,
    values: dict[str, Any],
    loaded: bool,
    camera: CameraVerdict | None = None,
) -> DiagnosticStatus:
    """The node's one status.

    ERROR without a model, after the inference worker stopped (it is restarted), while every frame
    fails, or while the camera does not fit the model; WARN when not active.
    """
    status = DiagnosticStatus(name=name, hardware_id=hardware_id)
    if not loaded:
        status.level, status.message = DiagnosticStatus.ERROR, f"no model loaded ({state})"
    elif snap.window_worker_restarts:
        status.level = DiagnosticStatus.ERROR
        status.message = f"the inference worker stopped and was restarted ({snap.worker_restarts} so far)"
    elif snap.window_failed and not snap.window_served:
        status.level, status.message = DiagnosticStatus.ERROR, f"every frame fails: {snap.last_error}"
    elif camera is not None and camera.error:
        status.level, status.message = DiagnosticStatus.ERROR, f"camera: {camera.status}"
    elif state != "active":
        status.level, status.message = DiagnosticStatus.WARN, state
    else:
        status.level, status.message = DiagnosticStatus.OK, f"serving at {snap.output_rate_hz:.1f} Hz"
    totals = {
        "state": state,
        "input_rate_hz": f"{snap.input_rate_hz:.2f}",
        "output_rate_hz": f"{snap.output_rate_hz:.2f}",
        "received": snap.received,
        "served": snap.served,
        "dropped": snap.dropped,
        "rejected": snap.rejected,
        "failed": snap.failed,
        "gated": snap.gated,
        "camera_info_rejected": snap.camera_info_rejected,
        "worker_restarts": snap.worker_restarts,
        "camera": camera.status if camera is not None else "no frame yet",
        "latency_mean_ms": f"{snap.latency_mean_ms:.2f}",
        "latency_max_ms": f"{snap.latency_max_ms:.2f}",
        "last_error": snap.last_error,
        "last_gated": snap.last_gated,
        **{f"gated_{check}": count for check, count in sorted(snap.gated_by.items())},
        "refined": snap.refined,
        "fallback": snap.fallback,
        "last_fallback": snap.last_fallback,
        **{f"fallback_{status}": count for status, count in sorted(snap.fallback_by.items())},
    }
    status.values = [KeyValue(key=k, value=str(v)) for k, v in (totals | values).items()]
    return status
