"""Smooth hand-held camera paths: repeated passes around one loop of the room, facing the walls.

A path is a function of the fraction s in [0, 1] of the sequence, so the number of frames only
sets how densely it is sampled. Every path turns once around (yaw), so different passes see the
same walls from overlapping viewpoints.
"""

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.synth.scene import CAMERA_HEIGHT, Scene


def _wander(rng: np.random.Generator, s: NDArray, harmonics: int = 3) -> NDArray:
    """A smooth closed curve in [-1, 1]: a random sum of low harmonics of s."""
    amplitude = rng.uniform(0.2, 1.0, size=harmonics)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=harmonics)
    k = np.arange(1, harmonics + 1)
    return (amplitude * np.sin(2.0 * np.pi * k * s[:, None] + phase)).sum(axis=1) / amplitude.sum()


def look_rotation(yaw: NDArray, pitch: NDArray, roll: NDArray) -> NDArray:
    """Camera-to-world rotations (N, 3, 3) of an optical camera (x right, y down, z forward).

    yaw turns about the world z axis (0 looks along +x), pitch raises the view, roll turns
    the image clockwise about the optical axis.
    """
    forward = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], axis=-1)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, c * down - s * right
    return np.stack([right, down, forward], axis=-1)


def camera_path(rng: np.random.Generator, scene: Scene, frames: int) -> tuple[NDArray, NDArray]:
    """Positions (N, 3) and camera-to-world rotations (N, 3, 3) of one sequence.

    Every sequence is its own hand-held pass around one loop of the room (an ellipse through the
    camera region, the camera facing outwards to the walls), displaced by up to ~0.3 m and turned
    by up to ~20 degrees with smooth random deviations, as a person repeats a sweep through a room.
    Test viewpoints then lie near training viewpoints in position and orientation, which is what
    a pose regressor (and retrieval) can learn from.
    """
    s = np.linspace(0.0, 1.0, frames, endpoint=False)
    x0, x1, y0, y1 = scene.camera_region
    z0, z1 = CAMERA_HEIGHT
    angle = 2.0 * np.pi * s + rng.uniform(0.0, 2.0 * np.pi)
    rx, ry = 0.3 * (x1 - x0), 0.3 * (y1 - y0)
    position = np.stack(
        [
            0.5 * (x0 + x1) + rx * np.cos(angle) + 0.3 * _wander(rng, s),
            0.5 * (y0 + y1) + ry * np.sin(angle) + 0.3 * _wander(rng, s),
            0.5 * (z0 + z1) + 0.5 * (z1 - z0) * _wander(rng, s),
        ],
        axis=-1,
    )
    outward = np.arctan2(ry * np.sin(angle), rx * np.cos(angle))
    yaw = outward + np.radians(20.0) * _wander(rng, s)
    pitch = np.radians(10.0 * _wander(rng, s))
    roll = np.radians(4.0 * _wander(rng, s))
    return position, look_rotation(yaw, pitch, roll)
