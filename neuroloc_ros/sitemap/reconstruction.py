"""3D points from a reconstruction's tracks (the stage that replaces triangulate for SfM datasets).

A COLMAP model (the `colmap` dataset format, what `neuroloc capture` writes) holds bundle-adjusted
points and, for every registered image, which of its 2D observations belong to which point. The
map's descriptors must be those of its own local feature (the one a live image is matched with),
so each keyframe's features are tied to the reconstruction: a keypoint within `radius_px` of an
observation of point p in that image (both undistorted, OpenCV pixel centres) observes p. A point
observed so by at least one keyframe of the subset keeps its BA position and gets the mean
descriptor of those keypoints; the other points and keypoints are left out, and so are points whose
mean reprojection error in the reconstruction exceeds MAX_POINT_ERROR_PX.

The reconstruction adjusted its points with every registered image, the frames a calibration map
holds out among them. A calibration map therefore does not take the adjusted positions: with
`poses` each tied track is triangulated anew from its keyframes' poses and keypoints (two keyframes
or more, reprojecting within `max_error_px` in each), so no held-out frame's observation moved a
point it is then measured against. The map written takes the adjusted positions.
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
from neuroloc_ros.data.base import image_size
from neuroloc_ros.data.colmap import PIXEL_CENTRE, read_reconstruction
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.sitemap.features import WORKING_LONG_SIDE, LocalFeatures
from neuroloc_ros.sitemap.geometry import camera_from_world, project
from neuroloc_ros.sitemap.triangulate import Points, mean_descriptor

__all__ = ["MAX_POINT_ERROR_PX", "RADIUS_PX", "Tracks", "points_from_tracks", "read_tracks"]

RADIUS_PX = 1.5
"""How near (pixels at the working resolution) a keypoint must lie to an observation to take it."""
MAX_POINT_ERROR_PX = 2.0
"""A reconstruction's point with a larger mean reprojection error is not taken."""


@dataclass(frozen=True)
class Tracks:
    """A reconstruction's points and, per dataset frame, its observations of them (or none)."""

    xyz_P3: NDArray[np.float64]
    error_P: NDArray[np.float64]
    """Each point's mean reprojection error in the reconstruction (pixels)."""
    pixels: list[NDArray[np.float64]]
    """Per frame: (M, 2) observed pixels, distorted as in the image, OpenCV pixel centres."""
    point: list[NDArray[np.int64]]
    """Per frame: (M,) index into xyz_P3 of each observation."""


def read_tracks(dataset: PoseDataset) -> Tracks | None:
    """The tracks of a dataset read from a COLMAP model (the `colmap` format; maybe no points), else None.

    Images of another size than the model's camera (a downscaled copy) are refused in one line: the
    observations are in the model's pixels.
    """
    if dataset.name != "colmap":
        return None
    model = Path(str(dataset.info["model"]))
    folder = Path(str(dataset.info["images_folder"]))
    reconstruction = read_reconstruction(model)
    ids = sorted(reconstruction.points3D)
    index_of = {point_id: n for n, point_id in enumerate(ids)}
    points3d = [reconstruction.points3D[i] for i in ids]
    xyz = np.array([p.xyz for p in points3d], dtype=np.float64).reshape(-1, 3)
    error = np.array([p.error for p in points3d], dtype=np.float64)
    by_path = {folder / image.name: image for image in reconstruction.images.values() if image.has_pose}
    first = dataset.frames[0].image
    camera = reconstruction.cameras[by_path[first].camera_id]
    if (size := image_size(first)) != (camera.width, camera.height):
        raise NeuroLocError(
            f"{first}: {size} pixels, not the {camera.width} x {camera.height} of {model}'s camera: "
            "its points need the images it was made from (--points triangulate)"
        )
    pixels, points = [], []
    for frame in dataset.frames:
        image = by_path[frame.image]
        observed = [p for p in image.points2D if p.has_point3D()]
        pixels.append(np.array([p.xy for p in observed], dtype=np.float64).reshape(-1, 2) - PIXEL_CENTRE)
        points.append(np.array([index_of[p.point3D_id] for p in observed], dtype=np.int64))
    return Tracks(xyz, error, pixels, points)


def points_from_tracks(
    features: Sequence[LocalFeatures],
    frames_K: NDArray[np.int64],
    tracks: Tracks,
    *,
    lens: tuple[PinholeCamera, Distortion],
    norm: int,
    radius_px: float = RADIUS_PX,
    poses: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    max_error_px: float = 2.0,
) -> Points:
    """The points of the keyframes `frames_K` (dataset indices, `features` theirs, undistorted).

    Keypoints are tied to the nearest observation within `radius_px` (scaled with the working
    resolution), one keypoint to one observation. `poses` (the keyframes' positions (K, 3) and
    orientations (K, 4)): the points are triangulated anew from the tied keypoints (see above).
    """
    camera, distortion = lens
    radius = radius_px * max(1.0, max(camera.width, camera.height) / WORKING_LONG_SIDE)
    usable = tracks.error_P <= MAX_POINT_ERROR_PX
    tied_point, tied_keyframe, tied_pixel, tied_descriptor = [], [], [], []
    for k, (found, frame) in enumerate(zip(features, frames_K.tolist(), strict=True)):
        keep = usable[tracks.point[frame]]
        pixels, point = tracks.pixels[frame][keep], tracks.point[frame][keep]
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
        tied_pixel.append(found.keypoints_N2[keypoints].astype(np.float64))
        tied_descriptor.append(found.descriptors_ND[keypoints])
    dim = features[0].descriptors_ND.shape[1] if features else 128
    none = Points(
        np.zeros((0, 3)), np.zeros((0, dim), np.uint8), np.zeros(0, np.int32), np.zeros(0, np.int32)
    )
    if not tied_point:
        return none
    point_O, keyframe_O = np.concatenate(tied_point), np.concatenate(tied_keyframe)
    descriptor_OD = np.concatenate(tied_descriptor)
    used, observation_point_O = np.unique(point_O, return_inverse=True)
    xyz_P3 = tracks.xyz_P3[used]
    if poses is not None:
        xyz_P3, keep_P = _triangulated(
            (observation_point_O, keyframe_O, np.concatenate(tied_pixel)),
            len(used),
            poses,
            camera,
            max_error_px,
        )
        keep_O = keep_P[observation_point_O]
        xyz_P3 = xyz_P3[keep_P]
        observation_point_O = (np.cumsum(keep_P) - 1)[observation_point_O][keep_O]
        keyframe_O, descriptor_OD = keyframe_O[keep_O], descriptor_OD[keep_O]
    if len(xyz_P3) == 0:
        return none
    order = np.argsort(observation_point_O, kind="stable")
    starts = np.searchsorted(observation_point_O[order], np.arange(len(xyz_P3)))
    descriptors = [mean_descriptor(descriptor_OD[group], norm) for group in np.split(order, starts[1:])]
    return Points(
        xyz_P3=xyz_P3,
        descriptors_PD=np.asarray(descriptors, dtype=np.uint8).reshape(-1, dim),
        observation_point_O=observation_point_O.astype(np.int32),
        observation_keyframe_O=keyframe_O.astype(np.int32),
    )


def _triangulated(
    observations: tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.float64]],
    count: int,
    poses: tuple[NDArray[np.float64], NDArray[np.float64]],
    camera: PinholeCamera,
    max_error_px: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each point triangulated (linear, all views) from its observations; which reproject within bounds.

    `observations`: point index, keyframe index and undistorted pixel of each observation.
    """
    point_O, keyframe_O, pixel_O2 = observations
    k = camera.matrix()
    cameras = [camera_from_world(p, q) for p, q in zip(*poses, strict=True)]
    projections = [k @ np.hstack([r, t[:, None]]) for r, t in cameras]
    xyz = np.zeros((count, 3))
    keep = np.zeros(count, dtype=bool)
    order = np.argsort(point_O, kind="stable")
    starts = np.searchsorted(point_O[order], np.arange(count))
    for p, group in enumerate(np.split(order, starts[1:])):
        views = keyframe_O[group]
        if len(np.unique(views)) < 2 or len(np.unique(views)) != len(views):
            continue
        rows = []
        for view, (x, y) in zip(views.tolist(), pixel_O2[group], strict=True):
            matrix = projections[view]
            rows += [x * matrix[2] - matrix[0], y * matrix[2] - matrix[1]]
        homogeneous = np.linalg.svd(np.asarray(rows))[2][-1]
        if abs(homogeneous[3]) < 1e-12:
            continue
        xyz[p] = homogeneous[:3] / homogeneous[3]
        ok = True
        for view, observed in zip(views.tolist(), pixel_O2[group], strict=True):
            pixel, depth = project(xyz[p][None], *cameras[view], k)
            ok &= bool(depth[0] > 0 and np.linalg.norm(pixel[0] - observed) < max_error_px)
        keep[p] = ok
    return xyz, keep
