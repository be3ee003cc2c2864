"""Relocalization: a few frames' poses averaged into one initial pose, refused when they disagree."""

from __future__ import annotations

import threading
import time
from typing import NamedTuple

import numpy as np

from msg_adapters.pose import canonical, quat_conjugate, quat_multiply, quat_to_rotvec, rotation_error_deg

__all__ = ["FrameCollector", "Relocalization", "average_poses", "rotvec_to_quat", "spread_problem"]

KARCHER_STEPS = 10


class Relocalization(NamedTuple):
    """The averaged pose, how far the frames lie from it, and a 6 x 6 covariance (row-major)."""

    position: np.ndarray  # (3,)
    wxyz: np.ndarray  # (4,)
    spread_m: float  # the largest distance of a frame's position from `position`
    spread_deg: float  # the largest angle of a frame's rotation from `wxyz`
    frames: int
    covariance: list[float]


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), w x y z, of rotation vectors (..., 3) in radians."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    scale = np.divide(np.sin(half), angle, out=np.full_like(angle, 0.5), where=angle > 1e-12)
    return canonical(np.concatenate([np.cos(half), v * scale], axis=-1))


def geodesic_mean(wxyz_N4: np.ndarray) -> np.ndarray:
    """The rotation minimising the summed squared angles to all of them (Karcher mean, w >= 0)."""
    q_N4 = canonical(wxyz_N4)
    # Start from the chordal mean: the top eigenvector of sum q q^T, which ignores the sign of q.
    _, vectors = np.linalg.eigh(q_N4.T @ q_N4)
    mean = canonical(vectors[:, -1])
    for _ in range(KARCHER_STEPS):
        step = quat_to_rotvec(quat_multiply(quat_conjugate(mean), q_N4)).mean(axis=0)
        mean = canonical(quat_multiply(mean, rotvec_to_quat(step)))
        if np.linalg.norm(step) < 1e-10:
            break
    return mean


def average_poses(
    position_N3: np.ndarray, wxyz_N4: np.ndarray, floor_diagonal: tuple[float, ...]
) -> Relocalization:
    """Median position and geodesic-mean rotation of N frames.

    The covariance is diagonal: the frames' variance about the average per axis (x y z, then the
    rotation vector's axes), never below `floor_diagonal` (the model's own variances).
    """
    position_N3 = np.asarray(position_N3, dtype=np.float64)
    position = np.median(position_N3, axis=0)
    wxyz = geodesic_mean(np.asarray(wxyz_N4, dtype=np.float64))
    rotvec_N3 = quat_to_rotvec(quat_multiply(quat_conjugate(wxyz), canonical(wxyz_N4)))
    variances = np.concatenate([((position_N3 - position) ** 2).mean(axis=0), (rotvec_N3**2).mean(axis=0)])
    diagonal = np.maximum(variances, np.asarray(floor_diagonal, dtype=np.float64))
    return Relocalization(
        position=position,
        wxyz=wxyz,
        spread_m=float(np.linalg.norm(position_N3 - position, axis=1).max()),
        spread_deg=float(rotation_error_deg(wxyz, wxyz_N4).max()),
        frames=len(position_N3),
        covariance=np.diag(diagonal).ravel().tolist(),
    )


def spread_problem(result: Relocalization, max_spread_m: float, max_spread_deg: float) -> str:
    """Why the frames disagree too much to be trusted, or "" when they agree."""
    if result.spread_m > max_spread_m:
        return (
            f"the frames' positions spread {result.spread_m:.2f} m > relocalize_max_spread_m "
            f"{max_spread_m:.2f}"
        )
    if result.spread_deg > max_spread_deg:
        return (
            f"the frames' rotations spread {result.spread_deg:.1f} deg > relocalize_max_spread_deg "
            f"{max_spread_deg:.1f}"
        )
    return ""


class FrameCollector:
    """Collects the next N served poses for one waiting relocalization at a time."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._wanted = 0
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []
        self._busy = False
        self._closed = False

    def close(self) -> None:
        """End a waiting collection at once (the node stops serving); later ones fail at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def offer(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """A served frame's pose (called by the worker); kept only while a collection waits."""
        with self._cond:
            if len(self._poses) < self._wanted:
                self._poses.append((np.array(position), np.array(wxyz)))
                self._cond.notify_all()

    def collect(self, frames: int, timeout_s: float) -> tuple[np.ndarray, np.ndarray] | str:
        """The next `frames` poses as (N x 3, N x 4) arrays, or why not (busy, too few in time)."""
        with self._cond:
            if self._closed:
                return "the node is not serving images"
            if self._busy:
                return "a relocalization is already running"
            self._busy, self._wanted, self._poses = True, frames, []
            deadline = time.monotonic() + timeout_s
            try:
                self._cond.wait_for(
                    lambda: len(self._poses) >= frames or self._closed, max(0.0, deadline - time.monotonic())
                )
                poses, self._wanted = self._poses, 0
            finally:
                self._busy = False
        if len(poses) < frames:
            return f"only {len(poses)} of {frames} frames were served within {timeout_s:.1f} s"
        return np.stack([p for p, _ in poses]), np.stack([q for _, q in poses])
