"""Which training frames become keyframes, and which keyframes see the same place (pairs stage).

Distances between camera poses mix position and degrees the same way everywhere here: one unit of
position counts as much as `degrees_per_unit` degrees between the optical axes (the map's own,
6 degrees per keyframe spacing, `scale.py`; DEGREES_PER_METRE for the indoor room maps were
sized for before they measured their scale).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.sitemap.geometry import optical_axes

__all__ = ["DEGREES_PER_METRE", "axis_angles_deg", "nearest_keyframes", "pose_cost", "select_keyframes"]

DEGREES_PER_METRE = 60.0
"""A view 60 degrees away overlaps about as little as one a metre away (an indoor room's scale)."""


def axis_angles_deg(axes_N3: NDArray[np.float64], axis_3: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles (degrees) between each of the optical axes and one."""
    cosine = np.clip(axes_N3 @ axis_3, -1.0, 1.0)
    return np.degrees(np.arccos(cosine))


def pose_cost(
    positions_N3: NDArray[np.float64],
    axes_N3: NDArray[np.float64],
    position: NDArray[np.float64],
    axis: NDArray[np.float64],
    degrees_per_unit: float = DEGREES_PER_METRE,
) -> NDArray[np.float64]:
    """How far (in position units) each pose is from one: distance + axis angle / degrees_per_unit."""
    distance = np.linalg.norm(positions_N3 - position, axis=1)
    return distance + axis_angles_deg(axes_N3, axis) / degrees_per_unit


def select_keyframes(
    positions_N3: NDArray[np.float64],
    orientations_N4: NDArray[np.float64],
    *,
    spacing_m: float,
    spacing_deg: float,
    max_keyframes: int,
) -> NDArray[np.int64]:
    """Indices of frames, in order, each at least `spacing_m` or `spacing_deg` from every earlier one.

    Greedy over the frames in their order (sequences are walked as recorded); when more than
    `max_keyframes` qualify, an evenly spread subset of them is kept.
    """
    axes = optical_axes(orientations_N4)
    chosen: list[int] = []
    for i in range(len(positions_N3)):
        if chosen:
            near = np.linalg.norm(positions_N3[chosen] - positions_N3[i], axis=1) < spacing_m
            turned = axis_angles_deg(axes[chosen], axes[i]) < spacing_deg
            if np.any(near & turned):
                continue
        chosen.append(i)
    picked = np.asarray(chosen, dtype=np.int64)
    if len(picked) > max_keyframes:
        picked = picked[np.linspace(0, len(picked) - 1, max_keyframes).round().astype(np.int64)]
    return picked


def nearest_keyframes(
    positions_K3: NDArray[np.float64],
    axes_K3: NDArray[np.float64],
    position: NDArray[np.float64],
    axis: NDArray[np.float64],
    *,
    count: int,
    max_angle_deg: float,
    exclude: int | None = None,
    degrees_per_unit: float = DEGREES_PER_METRE,
) -> NDArray[np.int64]:
    """The `count` keyframes nearest a pose by `pose_cost`, among those looking within `max_angle_deg`."""
    cost = pose_cost(positions_K3, axes_K3, position, axis, degrees_per_unit)
    cost[axis_angles_deg(axes_K3, axis) > max_angle_deg] = np.inf
    if exclude is not None:
        cost[exclude] = np.inf
    order = np.argsort(cost, kind="stable")[:count]
    return order[np.isfinite(cost[order])].astype(np.int64)
