"""3D points from a reconstruction's tracks (the stage that replaces triangulate for SfM datasets).

A COLMAP model (the `colmap` dataset format, what `neuroloc capture` writes) holds bundle-adjusted
points and, for every registered image, which of its 2D observations belong to which point. The
map's descriptors must be those of its own local feature (the one a live image is matched with),
so each keyframe's features are tied to the reconstruction: a keypoint within `radius_px` of an
observation of point p in that image (both undistorted, OpenCV pixel centres) observes p. A point
observed so by at least one keyframe of the subset keeps its BA position and gets the mean
descriptor of those keypoints; the other points and keypoints are left out.

The reconstruction's points were adjusted with every registered image, the frames a calibration map
holds out among them (as a user's capture is one reconstruction); only the keyframes' own
observations give a point its descriptors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from msg_adapters.camera import Distortion, PinholeCamera, undistort_points
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.data.colmap import PIXEL_CENTRE, read_reconstruction
from neuroloc_ros.sitemap.features import WORKING_LONG_SIDE, LocalFeatures
from neuroloc_ros.sitemap.triangulate import Points, mean_descriptor

__all__ = ["RADIUS_PX", "Tracks", "points_from_tracks", "read_tracks"]

RADIUS_PX = 1.5
"""How near (pixels at the working resolution) a keypoint must lie to an observation to take it."""


@dataclass(frozen=True)
class Tracks:
    """A reconstruction's points and, per dataset frame, its observations of them (or none)."""

    xyz_P3: NDArray[np.float64]
    pixels: list[NDArray[np.float64]]
    """Per frame: (M, 2) observed pixels, distorted as in the image, OpenCV pixel centres."""
    point: list[NDArray[np.int64]]
    """Per frame: (M,) index into xyz_P3 of each observation."""


def read_tracks(dataset: PoseDataset) -> Tracks | None:
    """The tracks of a dataset read from a COLMAP model (the `colmap` format; maybe no points), else None."""
    if dataset.name != "colmap":
        return None
    model, folder = Path(str(dataset.info["model"])), Path(str(dataset.info["images_folder"]))
    reconstruction = read_reconstruction(model)
    ids = sorted(reconstruction.points3D)
    index_of = {point_id: n for n, point_id in enumerate(ids)}
    xyz = np.array([reconstruction.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    by_name = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    pixels, points = [], []
    for frame in dataset.frames:
        image = by_name[frame.image.relative_to(folder).as_posix()]
        observed = [p for p in image.points2D if p.has_point3D()]
        pixels.append(np.array([p.xy for p in observed], dtype=np.float64).reshape(-1, 2) - PIXEL_CENTRE)
        points.append(np.array([index_of[p.point3D_id] for p in observed], dtype=np.int64))
    return Tracks(xyz, pixels, points)


def points_from_tracks(
    features: Sequence[LocalFeatures],
    frames_K: NDArray[np.int64],
    tracks: Tracks,
    *,
    lens: tuple[PinholeCamera, Distortion],
    norm: int,
    radius_px: float = RADIUS_PX,
) -> Points:
    """The points of the keyframes `frames_K` (dataset indices, `features` theirs, undistorted).

    Keypoints are tied to the nearest observation within `radius_px` (scaled with the working
    resolution), one keypoint to one observation.
    """
    camera, distortion = lens
    radius = radius_px * max(1.0, max(camera.width, camera.height) / WORKING_LONG_SIDE)
    tied_point, tied_keyframe, tied_descriptor = [], [], []
    for k, (found, frame) in enumerate(zip(features, frames_K.tolist(), strict=True)):
        pixels, point = tracks.pixels[frame], tracks.point[frame]
        if len(found) == 0 or len(pixels) == 0:
            continue
        if distortion.model != "none":
            pixels = undistort_points(pixels, camera, distortion)
        distance, nearest = cKDTree(pixels).query(found.keypoints_N2.astype(np.float64), k=1)
        close = np.flatnonzero(distance <= radius)
        # one keypoint per observation: the closest one
        order = close[np.argsort(distance[close], kind="stable")]
        _, first = np.unique(nearest[order], return_index=True)
        keypoints = order[first]
        tied_point.append(point[nearest[keypoints]])
        tied_keyframe.append(np.full(len(keypoints), k, dtype=np.int32))
        tied_descriptor.append(found.descriptors_ND[keypoints])
    dim = features[0].descriptors_ND.shape[1] if features else 128
    if not tied_point:
        none = np.zeros(0, np.int32)
        return Points(np.zeros((0, 3)), np.zeros((0, dim), np.uint8), none, none)
    point_O = np.concatenate(tied_point)
    keyframe_O = np.concatenate(tied_keyframe)
    descriptor_OD = np.concatenate(tied_descriptor)
    used, observation_point_O = np.unique(point_O, return_inverse=True)
    order = np.argsort(observation_point_O, kind="stable")
    starts = np.searchsorted(observation_point_O[order], np.arange(len(used)))
    descriptors = [mean_descriptor(descriptor_OD[group], norm) for group in np.split(order, starts[1:])]
    return Points(
        xyz_P3=tracks.xyz_P3[used],
        descriptors_PD=np.asarray(descriptors, dtype=np.uint8).reshape(-1, dim),
        observation_point_O=observation_point_O.astype(np.int32),
        observation_keyframe_O=keyframe_O,
    )
