"""Rigid poses in numpy: quaternions (w, x, y, z), rotation matrices, composition, interpolation.

Conventions: a pose is a camera-to-world (or child-to-parent) transform given by a position
(3,) and a unit quaternion (4,) stored w first and kept on the w >= 0 hemisphere.
ROS messages store quaternions x, y, z, w; `wxyz_to_xyzw` and `xyzw_to_wxyz` convert.
"""

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def canonical(q: ArrayLike) -> Array:
    """Normalise quaternions (..., 4) and flip them onto the w >= 0 hemisphere."""
    arr: Array = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("quaternion has zero norm")
    unit: Array = arr / norm
    return np.where(unit[..., :1] < 0.0, -unit, unit)


def xyzw_to_wxyz(q: ArrayLike) -> Array:
    """Reorder ROS (x, y, z, w) quaternions to (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: ArrayLike) -> Array:
    """Reorder (w, x, y, z) quaternions to ROS (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product a * b of (..., 4) quaternions, w first."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: ArrayLike) -> Array:
    """Inverse of unit quaternions (..., 4)."""
    arr: Array = np.asarray(q, dtype=np.float64)
    conjugate: Array = arr * np.array([1.0, -1.0, -1.0, -1.0])
    return conjugate


def quat_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4), w first."""
    w, x, y, z = np.moveaxis(canonical(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: ArrayLike) -> Array:
    """Unit quaternions (..., 4), w first and w >= 0, of rotation matrices (..., 3, 3)."""
    m = np.asarray(m, dtype=np.float64)
    # Four candidate solutions; each row picks the numerically best (largest denominator).
    t = np.stack(
        [
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        axis=-1,
    )
    s21, s12 = m[..., 2, 1], m[..., 1, 2]
    s02, s20 = m[..., 0, 2], m[..., 2, 0]
    s10, s01 = m[..., 1, 0], m[..., 0, 1]
    candidates = np.stack(
        [
            np.stack([t[..., 0], s21 - s12, s02 - s20, s10 - s01], axis=-1),
            np.stack([s21 - s12, t[..., 1], s01 + s10, s02 + s20], axis=-1),
            np.stack([s02 - s20, s01 + s10, t[..., 2], s12 + s21], axis=-1),
            np.stack([s10 - s01, s02 + s20, s12 + s21, t[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(t, axis=-1)[..., None, None]
    q = np.take_along_axis(candidates, np.broadcast_to(best, (*best.shape[:-1], 4)), axis=-2)[..., 0, :]
    return canonical(q)


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate vectors (..., 3) by unit quaternions (..., 4)."""
    rotated: Array = np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, dtype=np.float64))
    return rotated


def compose(p_a: ArrayLike, q_a: ArrayLike, p_b: ArrayLike, q_b: ArrayLike) -> tuple[Array, Array]:
    """The pose T_a * T_b: frame b expressed through frame a (e.g. world<-camera * camera<-base)."""
    position = np.asarray(p_a, dtype=np.float64) + rotate(q_a, p_b)
    return position, canonical(quat_multiply(q_a, q_b))


def quat_to_rotvec(q: ArrayLike) -> Array:
    """Rotation vectors (..., 3), angle times axis in radians, of unit quaternions (..., 4)."""
    unit = canonical(q)
    sin_half = np.linalg.norm(unit[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, unit[..., :1])
    # angle / sin(angle / 2) tends to 2 as the angle goes to zero
    scale = np.divide(angle, sin_half, out=np.full_like(angle, 2.0), where=sin_half > 1e-12)
    rotvec: Array = unit[..., 1:] * scale
    return rotvec


def rotation_error_vectors(true_orientation: ArrayLike, pred_orientation: ArrayLike) -> Array:
    """Rotation vectors (N, 3), radians, of q_pred q_true^-1: the error about the world (map) axes.

    World axes, because the node reports the orientation covariance of a pose in the map frame.
    """
    return quat_to_rotvec(
        quat_multiply(canonical(pred_orientation), quat_conjugate(canonical(true_orientation)))
    )


def rotation_error_deg(q_true: ArrayLike, q_pred: ArrayLike) -> Array:
    """Angle 2 acos(|q . q_hat|) between unit quaternions (..., 4), in degrees."""
    dot = np.abs(np.sum(canonical(q_true) * canonical(q_pred), axis=-1))
    degrees: Array = np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))
    return degrees


def slerp(q0: ArrayLike, q1: ArrayLike, t: ArrayLike) -> Array:
    """Spherical interpolation between unit quaternions (..., 4) at fractions t (...)."""
    q0, q1 = canonical(q0), canonical(q1)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-9
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return canonical(w0 * q0 + w1 * q1)


def interpolate_poses(
    t_query: ArrayLike, t: ArrayLike, positions: ArrayLike, quats: ArrayLike
) -> tuple[Array, Array]:
    """Poses at times t_query from samples at sorted times t: linear position, slerp rotation.

    Query times outside [t[0], t[-1]] are clamped to the end samples; callers that need a
    maximum gap check it themselves.
    """
    t = np.asarray(t, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    if len(t) == 1:
        n = len(t_query)
        return np.repeat(positions, n, axis=0), np.repeat(canonical(quats), n, axis=0)
    hi = np.clip(np.searchsorted(t, t_query, side="right"), 1, len(t) - 1)
    lo = hi - 1
    span = t[hi] - t[lo]
    frac = np.clip((t_query - t[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    pos = positions[lo] + frac[:, None] * (positions[hi] - positions[lo])
    return pos, slerp(np.asarray(quats)[lo], np.asarray(quats)[hi], frac)
