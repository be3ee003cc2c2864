"""3D points from keyframes with known poses (triangulate stage).

Each keyframe is matched to its nearest keyframes by pose; a match is kept when the two rays meet
in front of both cameras at a triangulation angle of at least `min_angle_deg` and reproject
within `max_error_px` in both. Matches that chain through several keyframes become one track:
one 3D point (the mean of its pairs' triangulations, checked again in every view) with one
descriptor (the mean of its SIFT descriptors; the bitwise majority of ORB ones). Where the dataset
has depth (7-Scenes), a keypoint in no track but with a valid depth becomes a point of its own
keyframe, back-projected from the depth: a map of a few frames far apart still has points.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.sitemap.features import LocalFeatures
from neuroloc_ros.sitemap.geometry import camera_from_world, optical_axes, project
from neuroloc_ros.sitemap.keyframes import DEGREES_PER_METRE, nearest_keyframes
from neuroloc_ros.sitemap.matching import match_descriptors

__all__ = ["POINT_SOURCES", "Points", "TriangulationOptions", "mean_descriptor", "triangulate_keyframes"]

POINT_SOURCES = ("triangulate", "reconstruction")
"""Where a map's points come from: triangulated here between keyframes from their poses, or a COLMAP
model's bundle-adjusted tracks (reconstruction.py; datasets read from one). `map build --points
auto` measures both where the dataset has a reconstruction (build.py)."""


@dataclass(frozen=True)
class TriangulationOptions:
    """How keyframes are paired and which triangulated matches are kept."""

    neighbours: int = 6
    max_pair_angle_deg: float = 50.0
    ratio: float = 0.8
    max_error_px: float = 2.0
    min_angle_deg: float = 2.0


@dataclass(frozen=True)
class Points:
    """Triangulated points: positions, one descriptor each, and which keyframes observe them."""

    xyz_P3: NDArray[np.float64]
    descriptors_PD: NDArray[np.uint8]
    observation_point_O: NDArray[np.int32]
    observation_keyframe_O: NDArray[np.int32]

    def __len__(self) -> int:
        return int(self.xyz_P3.shape[0])


def _triangulate_pair(
    a: LocalFeatures,
    b: LocalFeatures,
    *,
    pose_a: tuple[NDArray[np.float64], NDArray[np.float64]],
    pose_b: tuple[NDArray[np.float64], NDArray[np.float64]],
    k: NDArray[np.float64],
    norm: int,
    options: TriangulationOptions,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    ia, ib = match_descriptors(a.descriptors_ND, b.descriptors_ND, norm, ratio=options.ratio, mutual=True)
    if len(ia) == 0:
        return ia, ib, np.zeros((0, 3))
    (ra, ta), (rb, tb) = camera_from_world(*pose_a), camera_from_world(*pose_b)
    pa, pb = k @ np.hstack([ra, ta[:, None]]), k @ np.hstack([rb, tb[:, None]])
    xa, xb = a.keypoints_N2[ia].astype(np.float64), b.keypoints_N2[ib].astype(np.float64)
    homogeneous = cv2.triangulatePoints(pa, pb, xa.T, xb.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = (homogeneous[:3] / homogeneous[3]).T
    ok = np.isfinite(xyz).all(axis=1)
    for r, t, x in ((ra, ta, xa), (rb, tb, xb)):
        pixels, depth = project(xyz, r, t, k)
        ok &= (depth > 0) & (np.linalg.norm(pixels - x, axis=1) < options.max_error_px)
    ray_a = xyz - pose_a[0]
    ray_b = xyz - pose_b[0]
    cosine = np.sum(ray_a * ray_b, axis=1) / (
        np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1) + 1e-12
    )
    ok &= cosine < np.cos(np.radians(options.min_angle_deg))
    return ia[ok], ib[ok], xyz[ok]


class _UnionFind:
    def __init__(self, size: int) -> None:
        self.parent = np.arange(size)

    def find(self, x: int) -> int:
        root = x
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[x] != root:
            self.parent[x], x = root, self.parent[x]
        return int(root)

    def union(self, x: int, y: int) -> None:
        rx, ry = self.find(x), self.find(y)
        if rx != ry:
            self.parent[max(rx, ry)] = min(rx, ry)


def mean_descriptor(descriptors: NDArray[np.uint8], norm: int) -> NDArray[np.uint8]:
    """One descriptor for a track: the bitwise majority (Hamming), else the rounded mean."""
    if norm == cv2.NORM_HAMMING:
        bits = np.unpackbits(descriptors, axis=1).mean(axis=0) >= 0.5
        return np.packbits(bits.astype(np.uint8))
    return np.clip(np.rint(descriptors.astype(np.float64).mean(axis=0)), 0, 255).astype(np.uint8)


def triangulate_keyframes(
    features: Sequence[LocalFeatures],
    *,
    positions_K3: NDArray[np.float64],
    orientations_K4: NDArray[np.float64],
    k: NDArray[np.float64],
    norm: int,
    options: TriangulationOptions,
    progress: Callable[[int], None] | None = None,
    depths: Sequence[NDArray[np.float32] | None] | None = None,
    degrees_per_unit: float = DEGREES_PER_METRE,
) -> Points:
    """The tracks of all keyframes: matched pairwise with their pose neighbours, merged, checked.

    `depths` (per keyframe: each keypoint's depth in metres, NaN where unknown) adds the
    back-projected points of keypoints that are in no track. Pairs are chosen by `pose_cost` with
    `degrees_per_unit` (the map's scale).
    """
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in features])]).astype(np.int64)
    forest = _UnionFind(int(offsets[-1]))
    axes = optical_axes(orientations_K4)
    sums = np.zeros((int(offsets[-1]), 3))
    counts = np.zeros(int(offsets[-1]))
    done: set[tuple[int, int]] = set()
    for i in range(len(features)):
        near = nearest_keyframes(
            positions_K3,
            axes,
            positions_K3[i],
            axes[i],
            count=options.neighbours,
            max_angle_deg=options.max_pair_angle_deg,
            exclude=i,
            degrees_per_unit=degrees_per_unit,
        )
        for j in (int(n) for n in near):
            if (min(i, j), max(i, j)) in done:
                continue
            done.add((min(i, j), max(i, j)))
            ia, ib, xyz = _triangulate_pair(
                features[i],
                features[j],
                pose_a=(positions_K3[i], orientations_K4[i]),
                pose_b=(positions_K3[j], orientations_K4[j]),
                k=k,
                norm=norm,
                options=options,
            )
            na, nb = offsets[i] + ia, offsets[j] + ib
            for x, y in zip(na.tolist(), nb.tolist(), strict=True):
                forest.union(x, y)
            np.add.at(sums, na, xyz)
            np.add.at(sums, nb, xyz)
            counts[na] += 1
            counts[nb] += 1
        if progress is not None:
            progress(1)
    tracks = _tracks(
        features,
        forest=forest,
        offsets=offsets,
        sums=sums,
        counts=counts,
        positions_K3=positions_K3,
        orientations_K4=orientations_K4,
        k=k,
        norm=norm,
        options=options,
    )
    if depths is None:
        return tracks
    return _with_depth_points(
        tracks,
        features=features,
        depths=depths,
        in_track=counts > 0,
        offsets=offsets,
        positions_K3=positions_K3,
        orientations_K4=orientations_K4,
        k=k,
    )


def _with_depth_points(
    tracks: Points,
    *,
    features: Sequence[LocalFeatures],
    depths: Sequence[NDArray[np.float32] | None],
    in_track: NDArray[np.bool_],
    offsets: NDArray[np.int64],
    positions_K3: NDArray[np.float64],
    orientations_K4: NDArray[np.float64],
    k: NDArray[np.float64],
) -> Points:
    xyz, descriptors, keyframes = [tracks.xyz_P3], [tracks.descriptors_PD], [tracks.observation_keyframe_O]
    for i, depth in enumerate(depths):
        if depth is None:
            continue
        free = ~in_track[offsets[i] : offsets[i + 1]] & np.isfinite(depth) & (depth > 0)
        pixels = features[i].keypoints_N2[free].astype(np.float64)
        rays = np.c_[(pixels - k[:2, 2]) / np.array([k[0, 0], k[1, 1]]), np.ones(len(pixels))]
        r_cw, t_cw = camera_from_world(positions_K3[i], orientations_K4[i])
        xyz.append((rays * depth[free][:, None] - t_cw) @ r_cw)
        descriptors.append(features[i].descriptors_ND[free])
        keyframes.append(np.full(len(pixels), i, dtype=np.int32))
    points = np.concatenate(xyz)
    start = len(tracks)
    return Points(
        xyz_P3=points,
        descriptors_PD=np.concatenate(descriptors),
        observation_point_O=np.r_[
            tracks.observation_point_O, np.arange(start, len(points), dtype=np.int32)
        ].astype(np.int32),
        observation_keyframe_O=np.concatenate(keyframes).astype(np.int32),
    )


def _tracks(
    features: Sequence[LocalFeatures],
    *,
    forest: _UnionFind,
    offsets: NDArray[np.int64],
    sums: NDArray[np.float64],
    counts: NDArray[np.float64],
    positions_K3: NDArray[np.float64],
    orientations_K4: NDArray[np.float64],
    k: NDArray[np.float64],
    norm: int,
    options: TriangulationOptions,
) -> Points:
    nodes = np.flatnonzero(counts > 0)
    keyframe_of = np.searchsorted(offsets, nodes, side="right") - 1
    roots = np.array([forest.find(int(n)) for n in nodes], dtype=np.int64)
    order = np.lexsort((keyframe_of, roots))
    nodes, keyframe_of, roots = nodes[order], keyframe_of[order], roots[order]
    starts = np.flatnonzero(np.r_[True, roots[1:] != roots[:-1]])
    ends = np.r_[starts[1:], len(roots)]
    cameras = [camera_from_world(positions_K3[i], orientations_K4[i]) for i in range(len(positions_K3))]
    xyz_out, desc_out, obs_point, obs_kf = [], [], [], []
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        members, kfs = nodes[s:e], keyframe_of[s:e]
        if len(members) < 2 or len(np.unique(kfs)) != len(kfs):
            continue  # a single view, or two keypoints of one keyframe: an inconsistent track
        point = sums[members].sum(axis=0) / counts[members].sum()
        keep = []
        for node, kf in zip(members.tolist(), kfs.tolist(), strict=True):
            pixel, depth = project(point[None], *cameras[kf], k)
            observed = features[kf].keypoints_N2[node - offsets[kf]]
            if depth[0] > 0 and np.linalg.norm(pixel[0] - observed) < options.max_error_px * 1.5:
                keep.append((node, kf))
        if len(keep) < 2:
            continue
        index = len(xyz_out)
        xyz_out.append(point)
        descriptors = np.stack([features[kf].descriptors_ND[node - offsets[kf]] for node, kf in keep])
        desc_out.append(mean_descriptor(descriptors, norm))
        obs_point += [index] * len(keep)
        obs_kf += [kf for _, kf in keep]
    dim = features[0].descriptors_ND.shape[1] if features else 128
    return Points(
        xyz_P3=np.asarray(xyz_out, dtype=np.float64).reshape(-1, 3),
        descriptors_PD=np.asarray(desc_out, dtype=np.uint8).reshape(-1, dim),
        observation_point_O=np.asarray(obs_point, dtype=np.int32),
        observation_keyframe_O=np.asarray(obs_kf, dtype=np.int32),
    )
