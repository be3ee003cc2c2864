"""Building a site map from a training set with known poses, for one model file (`neuroloc map build`).

Stages, each in its own module: keyframes by pose spacing (keyframes.py), local features
(features.py), pairs of keyframes near in pose, matched and triangulated from their known poses
(triangulate.py). The refinement's covariance is calibrated on the held-out tail of each training
sequence (the model-selection tail, never a test split): a map of the keyframes outside the tail
(and more than two spacings from it in its own sequence) refines NeuroLoc's poses of the tail
frames, and the scales make the 95 % ellipsoids of the position and of the rotation hold 95 % of
those frames. The map written is then built from all keyframes.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from msg_adapters.camera import PinholeCamera, camera_difference
from msg_adapters.pose import rotation_error_vectors
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.contract import file_sha256
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.site_map import SiteMap
from neuroloc_ros.sitemap.features import NORMS, LocalFeatures, make_extractor, to_grey
from neuroloc_ros.sitemap.geometry import optical_axes
from neuroloc_ros.sitemap.keyframes import axis_angles_deg, select_keyframes
from neuroloc_ros.sitemap.localize import Refiner
from neuroloc_ros.sitemap.pipeline import MAX_CAMERA_DIFFERENCE
from neuroloc_ros.sitemap.thumbnails import thumbnail
from neuroloc_ros.sitemap.triangulate import Points, TriangulationOptions, triangulate_keyframes

__all__ = ["MapOptions", "build_site_map"]

log = logging.getLogger(__name__)

CHI2_3DOF_95 = 7.8147
MAX_CALIBRATION_FRAMES = 80
MIN_CALIBRATION_FRAMES = 10
FEW_CALIBRATION_FRAMES = 40


@dataclass(frozen=True)
class MapOptions:
    """How a map is built (`neuroloc map build` flags)."""

    feature: str = "orb"
    max_features: int = 2000
    spacing_m: float = 0.10
    spacing_deg: float = 8.0
    max_keyframes: int = 1000
    holdout: float = 0.1
    triangulation: TriangulationOptions = field(default_factory=TriangulationOptions)


def _bar(total: int, desc: str, progress: bool) -> tqdm:
    return tqdm(total=total, desc=desc, unit="kf", file=sys.stderr, disable=not progress, leave=False)


def _check_camera(dataset: PoseDataset, localizer: Localizer) -> PinholeCamera:
    camera = dataset.camera()
    if camera is None:
        raise NeuroLocError(
            f"{dataset.root}: the {dataset.name} dataset records no intrinsics; a site map needs them"
        )
    trained = localizer.camera
    if trained is not None and camera_difference(camera, trained) > MAX_CAMERA_DIFFERENCE:
        raise NeuroLocError(
            f"{dataset.root}: its camera {camera.to_dict()} is not the one {localizer.path} was trained with "
            f"{trained.to_dict()}"
        )
    return camera


@dataclass(frozen=True)
class _Keyframes:
    """The keyframes of one build: their frame indices, features, thumbnails, and what they map for."""

    dataset: PoseDataset
    localizer: Localizer
    camera: PinholeCamera
    options: MapOptions
    model_sha256: str
    frames_K: NDArray[np.int64]
    features: list[LocalFeatures]
    thumbnails_KT: NDArray[np.float32]
    depths: list[NDArray[np.float32] | None] | None

    def triangulate(self, subset: NDArray[np.int64], progress: bool, desc: str) -> Points:
        """The points of the keyframes `subset` (indices into this build's keyframes)."""
        frames = self.frames_K[subset]
        bar = _bar(len(subset), desc, progress)
        points = triangulate_keyframes(
            [self.features[i] for i in subset.tolist()],
            positions_K3=self.dataset.positions()[frames],
            orientations_K4=self.dataset.orientations()[frames],
            k=self.camera.matrix(),
            norm=NORMS[self.options.feature],
            options=self.options.triangulation,
            progress=bar.update,
            depths=None if self.depths is None else [self.depths[i] for i in subset.tolist()],
        )
        bar.close()
        return points

    def site_map(
        self, subset: NDArray[np.int64], points: Points, calibration: dict[str, float], build: dict[str, Any]
    ) -> SiteMap:
        """The map of the keyframes `subset` and their points."""
        frames = self.frames_K[subset]
        positions = self.dataset.positions()[frames]
        return SiteMap(
            model_sha256=self.model_sha256,
            camera=self.camera,
            feature=self.options.feature,
            max_features=self.options.max_features,
            arrays={
                "keyframe_position_K3": positions.astype(np.float64),
                "keyframe_orientation_K4": self.dataset.orientations()[frames].astype(np.float64),
                "keyframe_thumbnail_KT": self.thumbnails_KT[subset].astype(np.float32),
                "keyframe_grid_K": self.localizer.grid.index(positions).astype(np.int32),
                "point_xyz_P3": points.xyz_P3.astype(np.float32),
                "point_descriptor_PD": points.descriptors_PD,
                "observation_point_O": points.observation_point_O,
                "observation_keyframe_O": points.observation_keyframe_O,
            },
            calibration=calibration,
            build=build,
        )


def _calibrate(
    refiner: Refiner,
    dataset: PoseDataset,
    frames: Sequence[int],
    localizer: Localizer,
    progress: bool,
) -> dict[str, float]:
    """Covariance scales from the tail frames, and what the tail says of the refinement."""
    d2_position, d2_rotation, errors = [], [], []
    bar = _bar(len(frames), "calibrating on the training tail", progress)
    for i in frames:
        rgb = dataset.load_image(i)
        prior = localizer.predict(rgb)
        result = refiner.refine(rgb, prior.position[0], prior.orientation_wxyz[0])
        bar.update(1)
        if not result.refined or result.covariance_66 is None:
            continue
        assert result.position is not None
        assert result.orientation_wxyz is not None
        e_pos = result.position - dataset.frames[i].position
        e_rot = rotation_error_vectors(dataset.frames[i].orientation_wxyz, result.orientation_wxyz)
        cov = result.covariance_66
        d2_position.append(float(e_pos @ np.linalg.solve(cov[:3, :3], e_pos)))
        d2_rotation.append(float(e_rot @ np.linalg.solve(cov[3:, 3:], e_rot)))
        errors.append(float(np.linalg.norm(e_pos)))
    bar.close()
    refined = len(errors)
    summary = {"frames": float(len(frames)), "refined": float(refined)}
    if MIN_CALIBRATION_FRAMES <= refined < FEW_CALIBRATION_FRAMES:
        log.warning(
            "site map: the covariance is calibrated on %d tail frames only (its 95 %% quantile is then "
            "close to their maximum); a longer tail (--calibration-tail) calibrates it better",
            refined,
        )
    if refined < MIN_CALIBRATION_FRAMES:
        log.warning(
            "site map: only %d of %d tail frames refined; the covariance stays uncalibrated",
            refined,
            len(frames),
        )
        return {**summary, "position_scale": 1.0, "rotation_scale": 1.0}
    return {
        **summary,
        "position_scale": float(np.quantile(d2_position, 0.95) / CHI2_3DOF_95),
        "rotation_scale": float(np.quantile(d2_rotation, 0.95) / CHI2_3DOF_95),
        "tail_median_position_m": float(np.median(errors)),
    }


def _features(
    dataset: PoseDataset, frames: NDArray[np.int64], options: MapOptions, progress: bool
) -> tuple[list[LocalFeatures], NDArray[np.float32], list[NDArray[np.float32] | None] | None]:
    """Each keyframe's local features, thumbnail and (where the dataset has depth) keypoint depths."""
    extractor = make_extractor(options.feature, options.max_features)
    features, thumbs, depths = [], [], []
    bar = _bar(len(frames), f"{options.feature} features", progress)
    for i in frames.tolist():
        rgb = dataset.load_image(i)
        found = extractor.extract(to_grey(rgb))
        features.append(found)
        thumbs.append(thumbnail(rgb))
        depth = dataset.load_depth(i)
        if depth is not None and depth.shape == rgb.shape[:2]:
            cols, rows = np.rint(found.keypoints_N2).astype(int).T
            depths.append(depth[rows.clip(0, depth.shape[0] - 1), cols.clip(0, depth.shape[1] - 1)])
        else:
            depths.append(None)
        bar.update(1)
    bar.close()
    any_depth = any(d is not None for d in depths)
    return features, np.stack(thumbs).astype(np.float32), depths if any_depth else None


def _away_from(
    frames: NDArray[np.int64], tail: list[int], dataset: PoseDataset, options: MapOptions
) -> NDArray[np.int64]:
    """Keyframes (indices into `frames`) neither in the tail nor within two spacings of a tail frame.

    A tail frame then meets the calibration map as a new pass would: the keyframes of its own
    sequence right before it are left out, those of other passes stay.
    """
    positions, axes = dataset.positions(), optical_axes(dataset.orientations())
    keep = []
    for i, frame in enumerate(frames.tolist()):
        if frame in tail:
            continue
        near = np.linalg.norm(positions[tail] - positions[frame], axis=1) < 2 * options.spacing_m
        turned = axis_angles_deg(axes[tail], axes[frame]) < 2 * options.spacing_deg
        same = np.array([dataset.frames[t].sequence == dataset.frames[frame].sequence for t in tail])
        if not np.any(near & turned & same):
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def build_site_map(
    dataset: PoseDataset, model: Path, options: MapOptions | None = None, *, progress: bool = True
) -> SiteMap:
    """The site map of a training set for the model file `model` (its sha256 goes into the map)."""
    options = options or MapOptions()
    started = time.monotonic()
    if len(dataset) < 2:
        raise NeuroLocError(
            f"{dataset.root}: {len(dataset)} frame; a site map triangulates between two or more"
        )
    localizer = Localizer(model)
    camera = _check_camera(dataset, localizer)
    frames = select_keyframes(
        dataset.positions(),
        dataset.orientations(),
        spacing_m=options.spacing_m,
        spacing_deg=options.spacing_deg,
        max_keyframes=options.max_keyframes,
    )
    if len(frames) < 2:
        raise NeuroLocError(
            f"{dataset.root}: the frames' poses give {len(frames)} keyframe; a map needs two or more"
        )
    features, thumbs, depths = _features(dataset, frames, options, progress)
    keyframes = _Keyframes(
        dataset, localizer, camera, options, file_sha256(model), frames, features, thumbs, depths
    )
    _, tail = dataset.tail_split(options.holdout)
    head = _away_from(frames, tail, dataset, options)
    calibration: dict[str, float] = {"position_scale": 1.0, "rotation_scale": 1.0}
    if len(head) >= 2:
        head_points = keyframes.triangulate(head, progress, "triangulating (calibration map)")
        if len(head_points):
            head_map = keyframes.site_map(head, head_points, calibration, {})
            spread = np.linspace(0, len(tail) - 1, min(len(tail), MAX_CALIBRATION_FRAMES)).round().astype(int)
            chosen = sorted({tail[i] for i in spread.tolist()})
            calibration = _calibrate(Refiner(head_map), dataset, chosen, localizer, progress)
    everything = np.arange(len(frames))
    points = keyframes.triangulate(everything, progress, "triangulating")
    if len(points) == 0:
        raise NeuroLocError(
            f"{dataset.root}: no 3D point could be triangulated between its keyframes (too few matches)"
        )
    build = {
        "dataset": dataset.name,
        "root": str(dataset.root),
        "frames": len(dataset),
        "keyframes": len(frames),
        "model": str(model),
        "options": asdict(options),
        "seconds": round(time.monotonic() - started, 1),
    }
    return keyframes.site_map(everything, points, calibration, build)
