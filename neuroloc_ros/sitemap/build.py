"""Building a site map from a training set with known poses, for one model file (`neuroloc map build`).

Stages, each in its own module: keyframes by pose spacing (keyframes.py; the spacing follows the
scene, scale.py), local features (features.py), pairs of keyframes near in pose, matched and
triangulated from their known poses (triangulate.py), or, for a dataset read from a COLMAP model,
the model's bundle-adjusted points tied to the keyframes' features (reconstruction.py).

The map measures itself on training frames it does not hold (never a test split):
- NeuroLoc's error on the held-out tail of each training sequence (the frames model selection held
  out of training) sets how far a refined pose may correct NeuroLoc's on ordinary evidence.
- The covariance is calibrated on frames refined against a map without them and without their own
  sequence's keyframes within two spacings: the tail first, and when the tail refines fewer than
  FEW_CALIBRATION_FRAMES frames (a short capture, or a single pass whose tail covers ground nothing
  else does) also `folds` contiguous blocks of each training sequence in turn (k-fold). The scales
  make the 95 % ellipsoids of the position and of the rotation hold 95 % of those frames.
- `feature: auto` measures each local feature (ORB, SIFT) on those calibration frames and keeps the
  one that refines most of them (then the lower median error), among those whose extraction of a
  live image fits FEATURE_BUDGET_MS. `points: auto` on a dataset read from a COLMAP model measures
  the reconstruction's points beside the triangulated ones the same way, on the same frames (each
  feature with each source: candidates `orb`, `sift`, `orb+reconstruction`, `sift+reconstruction`).
The map written is then built from all keyframes with the chosen feature.
"""

from __future__ import annotations

import logging
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from msg_adapters.camera import (
    CameraInfoError,
    Distortion,
    PinholeCamera,
    camera_difference,
    check_distortion,
    undistort_points,
)
from msg_adapters.pose import rotation_error_deg, rotation_error_vectors
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.contract import file_sha256
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.site_map import SiteMap
from neuroloc_ros.sitemap.features import (
    AUTO,
    EXTRACTORS,
    NORMS,
    LocalFeatures,
    extract_features,
    make_extractor,
)
from neuroloc_ros.sitemap.geometry import optical_axes
from neuroloc_ros.sitemap.keyframes import axis_angles_deg, select_keyframes
from neuroloc_ros.sitemap.localize import RefineOptions, Refiner
from neuroloc_ros.sitemap.pipeline import MAX_CAMERA_DIFFERENCE
from neuroloc_ros.sitemap.reconstruction import Tracks, points_from_tracks, read_tracks
from neuroloc_ros.sitemap.scale import MapScale, keyframe_spacing, scale_of
from neuroloc_ros.sitemap.thumbnails import thumbnail
from neuroloc_ros.sitemap.triangulate import (
    POINT_SOURCES,
    Points,
    TriangulationOptions,
    triangulate_keyframes,
)

__all__ = ["AUTO", "POINT_SOURCES", "MapOptions", "build_site_map"]

log = logging.getLogger(__name__)

CHI2_3DOF_95 = 7.8147
MAX_CALIBRATION_FRAMES = 80
MIN_CALIBRATION_FRAMES = 10
FEW_CALIBRATION_FRAMES = 40
FEATURE_BUDGET_MS = 200.0
"""A feature whose extraction of a live image takes longer (at the working resolution) is not chosen
by `auto` while another fits: a refinement at 5 Hz beside the network. Timed as the fastest of
TIMING_ROUNDS alternating rounds (each the median over a few training images), so that a busy
machine at build time does not decide the feature."""
TIMING_ROUNDS = 3

Prior = tuple[NDArray[np.float64], NDArray[np.float64]]


@dataclass(frozen=True)
class MapOptions:
    """How a map is built (`neuroloc map build` flags)."""

    feature: str = AUTO
    points: str = AUTO
    """One of POINT_SOURCES, or auto."""
    max_features: int = 2000
    spacing_m: float = 0.0
    """0: the scene's own (scale.keyframe_spacing)."""
    spacing_deg: float = 8.0
    max_keyframes: int = 1000
    holdout: float = 0.1
    folds: int = 5
    triangulation: TriangulationOptions = field(default_factory=TriangulationOptions)


def _bar(total: int, desc: str, progress: bool) -> tqdm:
    return tqdm(total=total, desc=desc, unit="kf", file=sys.stderr, disable=not progress, leave=False)


def _tracks(dataset: PoseDataset, points: str) -> Tracks | None:
    """The reconstruction's tracks the map's points come from, or None (triangulated)."""
    if points not in (AUTO, *POINT_SOURCES):
        raise NeuroLocError(f"map build: unknown point source {points!r} (auto, {', '.join(POINT_SOURCES)})")
    if points == "triangulate":
        return None
    tracks = read_tracks(dataset)
    if points == "reconstruction":
        if tracks is None:
            raise NeuroLocError(
                f"{dataset.root}: the {dataset.name} dataset has no reconstruction (--points reconstruction "
                "takes a colmap dataset)"
            )
        if len(tracks.xyz_P3) == 0:
            raise NeuroLocError(f"{dataset.info['model']}: the model has no 3D points (--points triangulate)")
    return tracks if tracks is not None and len(tracks.xyz_P3) else None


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
    """The keyframes of one build with one feature: frame indices, features, thumbnails, depths."""

    dataset: PoseDataset
    localizer: Localizer
    camera: PinholeCamera
    distortion: Distortion
    options: MapOptions
    feature: str
    spacing: float
    model_sha256: str
    frames_K: NDArray[np.int64]
    features: list[LocalFeatures]
    thumbnails_KT: NDArray[np.float32]
    depths: list[NDArray[np.float32] | None] | None
    tracks: Tracks | None
    """The reconstruction's tracks the points come from; None: triangulated."""

    def points(
        self, subset: NDArray[np.int64], progress: bool, desc: str, *, held_out: bool = False
    ) -> Points:
        """The points of the keyframes `subset` (indices into this build's keyframes).

        `held_out`: a calibration map (frames held out of it are measured against it): points from a
        reconstruction are triangulated anew from the keyframes, not taken as adjusted with those frames.
        """
        frames = self.frames_K[subset]
        if self.tracks is not None:
            poses = None
            if held_out:  # triangulated anew from the keyframes' poses
                poses = (self.dataset.positions()[frames], self.dataset.orientations()[frames])
            return points_from_tracks(
                [self.features[i] for i in subset.tolist()],
                frames,
                self.tracks,
                lens=(self.camera, self.distortion),
                norm=NORMS[self.feature],
                poses=poses,
                max_error_px=self.options.triangulation.max_error_px,
            )
        bar = _bar(len(subset), desc, progress)
        points = triangulate_keyframes(
            [self.features[i] for i in subset.tolist()],
            positions_K3=self.dataset.positions()[frames],
            orientations_K4=self.dataset.orientations()[frames],
            k=self.camera.matrix(),
            norm=NORMS[self.feature],
            options=self.options.triangulation,
            progress=bar.update,
            depths=None if self.depths is None else [self.depths[i] for i in subset.tolist()],
            degrees_per_unit=6.0 / self.spacing,
        )
        bar.close()
        return points

    def site_map(
        self,
        subset: NDArray[np.int64],
        points: Points,
        calibration: dict[str, float],
        build: dict[str, Any],
        scale: MapScale,
    ) -> SiteMap:
        """The map of the keyframes `subset` and their points."""
        frames = self.frames_K[subset]
        positions = self.dataset.positions()[frames]
        return SiteMap(
            model_sha256=self.model_sha256,
            camera=self.camera,
            feature=self.feature,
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
            scale=scale.to_dict(),
            distortion=self.distortion,
        )


def _features(
    dataset: PoseDataset,
    frames: NDArray[np.int64],
    feature: str,
    options: MapOptions,
    lens: tuple[PinholeCamera, Distortion],
    *,
    progress: bool,
) -> tuple[list[LocalFeatures], NDArray[np.float32], list[NDArray[np.float32] | None] | None]:
    """Each keyframe's local features (keypoints undistorted), thumbnail and keypoint depths (if any)."""
    extractor = make_extractor(feature, options.max_features)
    features, thumbs, depths = [], [], []
    bar = _bar(len(frames), f"{feature} features", progress)
    for i in frames.tolist():
        rgb = dataset.load_image(i)
        found = extract_features(extractor, rgb)
        features.append(found)
        thumbs.append(thumbnail(rgb))
        depth = dataset.load_depth(i)
        if depth is not None and depth.shape == rgb.shape[:2]:
            cols, rows = np.rint(found.keypoints_N2).astype(int).T
            depths.append(depth[rows.clip(0, depth.shape[0] - 1), cols.clip(0, depth.shape[1] - 1)])
        else:
            depths.append(None)
        if lens[1].model != "none":
            ideal = undistort_points(found.keypoints_N2.astype(np.float64), *lens).astype(np.float32)
            features[-1] = LocalFeatures(ideal, found.descriptors_ND)
        bar.update(1)
    bar.close()
    any_depth = any(d is not None for d in depths)
    return features, np.stack(thumbs).astype(np.float32), depths if any_depth else None


def _away_from(
    frames: NDArray[np.int64], held: list[int], dataset: PoseDataset, spacing: float, options: MapOptions
) -> NDArray[np.int64]:
    """Keyframes (indices into `frames`) neither held out nor near a held-out frame of their sequence.

    Near: within two spacings; a held-out frame then meets the map as a new pass would.
    """
    positions, axes = dataset.positions(), optical_axes(dataset.orientations())
    keep = []
    for i, frame in enumerate(frames.tolist()):
        if frame in held:
            continue
        near = np.linalg.norm(positions[held] - positions[frame], axis=1) < 2 * spacing
        turned = axis_angles_deg(axes[held], axes[frame]) < 2 * options.spacing_deg
        same = np.array([dataset.frames[t].sequence == dataset.frames[frame].sequence for t in held])
        if not np.any(near & turned & same):
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _folds(dataset: PoseDataset, head: list[int], folds: int) -> list[list[int]]:
    """`folds` groups of the head frames: the same contiguous share of every sequence in each."""
    groups: list[list[int]] = [[] for _ in range(folds)]
    for sequence in dataset.sequences():
        members = [i for i in head if dataset.frames[i].sequence == sequence]
        for n, i in enumerate(members):
            groups[n * folds // max(len(members), 1)].append(i)
    return [g for g in groups if g]


def _spread(frames: list[int], count: int) -> list[int]:
    """At most `count` of `frames`, evenly spread."""
    if len(frames) <= count:
        return list(frames)
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return sorted({frames[i] for i in picks.tolist()})


@dataclass
class _Calibration:
    """The calibration frames of one feature: per refined frame d^2 of position / rotation and error."""

    frames: int = 0
    tail_frames: int = 0
    fold_frames: int = 0
    d2_position: list[float] = field(default_factory=list)
    d2_rotation: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)

    @property
    def refined(self) -> int:
        return len(self.errors)

    def summary(self) -> dict[str, float]:
        """The header's `calibration`: counts, scales (1 when nothing refined), median error."""
        out = {
            "frames": float(self.frames),
            "refined": float(self.refined),
            "tail_frames": float(self.tail_frames),
            "fold_frames": float(self.fold_frames),
        }
        if self.refined == 0:
            return {**out, "position_scale": 1.0, "rotation_scale": 1.0}
        return {
            **out,
            "position_scale": max(float(np.quantile(self.d2_position, 0.95) / CHI2_3DOF_95), 1e-12),
            "rotation_scale": max(float(np.quantile(self.d2_rotation, 0.95) / CHI2_3DOF_95), 1e-12),
            "median_position": float(np.median(self.errors)),
        }


class _Build:
    """One build: the dataset, the model, NeuroLoc's priors (computed once), the keyframes."""

    def __init__(self, dataset: PoseDataset, model: Path, options: MapOptions, progress: bool) -> None:
        self.dataset, self.model, self.options, self.progress = dataset, model, options, progress
        self.localizer = Localizer(model)
        self.camera = _check_camera(dataset, self.localizer)
        self.distortion = dataset.distortion()
        try:
            check_distortion(self.camera, self.distortion)
        except CameraInfoError as exc:
            raise NeuroLocError(f"{dataset.root}: {exc}") from None
        self.spacing = options.spacing_m or keyframe_spacing(
            dataset.positions(), [f.sequence for f in dataset.frames]
        )
        self.frames = select_keyframes(
            dataset.positions(),
            dataset.orientations(),
            spacing_m=self.spacing,
            spacing_deg=options.spacing_deg,
            max_keyframes=options.max_keyframes,
        )
        if len(self.frames) < 2:
            raise NeuroLocError(
                f"{dataset.root}: the frames' poses give {len(self.frames)} keyframe; a map needs two or more"
            )
        self.head, self.tail = dataset.tail_split(options.holdout)
        self.tracks = _tracks(dataset, options.points)
        self._priors: dict[int, Prior] = {}
        self.sha256 = file_sha256(model)

    def sources(self) -> list[str]:
        """The point sources to measure: the one asked for, or under auto both where there are tracks."""
        if self.tracks is None:
            return ["triangulate"]
        return list(POINT_SOURCES) if self.options.points == AUTO else ["reconstruction"]

    def prior(self, i: int) -> Prior:
        """NeuroLoc's pose of frame i (computed once per build)."""
        if i not in self._priors:
            found = self.localizer.predict(self.dataset.load_image(i))
            self._priors[i] = (found.position[0], found.orientation_wxyz[0])
        return self._priors[i]

    def neuroloc_errors(self) -> tuple[list[float], list[float]]:
        """NeuroLoc's position and rotation errors on the tail frames, which training held out."""
        chosen = _spread(self.tail, MAX_CALIBRATION_FRAMES)
        bar = _bar(len(chosen), "NeuroLoc on the training tail", self.progress)
        positions, degrees = [], []
        for i in chosen:
            position, wxyz = self.prior(i)
            frame = self.dataset.frames[i]
            positions.append(float(np.linalg.norm(position - frame.position)))
            degrees.append(float(rotation_error_deg(frame.orientation_wxyz, wxyz)))
            bar.update(1)
        bar.close()
        return positions, degrees

    def keyframes(self, feature: str) -> _Keyframes:
        """The keyframes' features with `feature`."""
        features, thumbs, depths = _features(
            self.dataset,
            self.frames,
            feature,
            self.options,
            (self.camera, self.distortion),
            progress=self.progress,
        )
        return _Keyframes(
            self.dataset,
            self.localizer,
            self.camera,
            self.distortion,
            self.options,
            feature,
            self.spacing,
            self.sha256,
            self.frames,
            features,
            thumbs,
            depths,
            self.tracks,
        )

    def calibrate(self, keyframes: _Keyframes, scale: MapScale) -> _Calibration:
        """Refine held-out training frames against maps without them: the tail, then folds if few refine."""
        calibration = _Calibration()
        tail = _spread(self.tail, MAX_CALIBRATION_FRAMES)
        calibration.tail_frames = self._refine_held(
            keyframes, scale, (self.tail, tail), calibration, desc="tail"
        )
        if calibration.refined < FEW_CALIBRATION_FRAMES and self.options.folds >= 2:
            groups = _folds(self.dataset, self.head, self.options.folds)
            budget = max(MAX_CALIBRATION_FRAMES - len(tail), len(groups))
            for n, group in enumerate(groups):
                chosen = _spread(group, max(budget // len(groups), 1))
                desc = f"fold {n + 1}/{len(groups)}"
                calibration.fold_frames += self._refine_held(
                    keyframes, scale, (group, chosen), calibration, desc=desc
                )
        return calibration

    def _refine_held(
        self,
        keyframes: _Keyframes,
        scale: MapScale,
        frames: tuple[list[int], list[int]],
        calibration: _Calibration,
        *,
        desc: str,
    ) -> int:
        """Refine the chosen frames against a map without the held ones (`frames`); returns how many."""
        held, chosen = frames
        subset = _away_from(self.frames, held, self.dataset, self.spacing, self.options)
        if len(subset) < 2 or not chosen:
            return 0
        points = keyframes.points(
            subset, self.progress, f"triangulating ({desc} calibration map)", held_out=True
        )
        if len(points) == 0:
            return 0
        refiner = Refiner(keyframes.site_map(subset, points, {}, {}, scale), RefineOptions())
        bar = _bar(len(chosen), f"calibrating on the {desc} frames", self.progress)
        for i in chosen:
            rgb = self.dataset.load_image(i)
            position, wxyz = self.prior(i)
            result = refiner.refine(rgb, position, wxyz)
            bar.update(1)
            calibration.frames += 1
            if not result.refined or result.covariance_66 is None:
                continue
            assert result.position is not None
            assert result.orientation_wxyz is not None
            truth = self.dataset.frames[i]
            e_pos = result.position - truth.position
            e_rot = rotation_error_vectors(truth.orientation_wxyz, result.orientation_wxyz)
            cov = result.covariance_66
            calibration.d2_position.append(float(e_pos @ np.linalg.solve(cov[:3, :3], e_pos)))
            calibration.d2_rotation.append(float(e_rot @ np.linalg.solve(cov[3:, 3:], e_rot)))
            calibration.errors.append(float(np.linalg.norm(e_pos)))
        bar.close()
        return len(chosen)

    def extraction_ms(self, features: list[str], frames: list[int]) -> dict[str, float]:
        """Each feature's time to extract a live image's features (the refinement's count), in ms."""
        count = min(RefineOptions().query_features, self.options.max_features)
        extractors = {name: make_extractor(name, count) for name in features}
        images = [self.dataset.load_image(i) for i in frames]
        rounds: dict[str, list[float]] = {name: [] for name in features}
        for _ in range(TIMING_ROUNDS):
            for name, extractor in extractors.items():
                times = []
                for rgb in images:
                    started = time.perf_counter()
                    extract_features(extractor, rgb)
                    times.append((time.perf_counter() - started) * 1e3)
                rounds[name].append(statistics.median(times))
        return {name: min(values) for name, values in rounds.items()}


def _candidate(feature: str, source: str) -> str:
    """A candidate's name in the header: the feature, with `+reconstruction` for a reconstruction's points."""
    return feature if source == "triangulate" else f"{feature}+{source}"


def _choose(measured: dict[str, dict[str, float]]) -> str:
    """The candidate that refines the most calibration frames (then the lower median error) in budget."""
    within = [name for name, m in measured.items() if m["extract_ms"] <= FEATURE_BUDGET_MS] or list(measured)

    def rank(name: str) -> tuple[float, float]:
        m = measured[name]
        return (-m["refined"], m.get("median_position", math.inf))

    return min(within, key=rank)


def _figures(name: str, m: dict[str, float]) -> str:
    median = f", median error {m['median_position']:.3g}" if "median_position" in m else ""
    return (
        f"{name} refined {m['refined']:.0f} of {m['frames']:.0f} calibration frames{median}, "
        f"{m['extract_ms']:.0f} ms a frame"
    )


def build_site_map(
    dataset: PoseDataset,
    model: Path,
    options: MapOptions | None = None,
    *,
    progress: bool = True,
    report: Callable[[str], None] | None = None,
) -> SiteMap:
    """The site map of a training set for the model file `model` (its sha256 goes into the map)."""
    options = options or MapOptions()
    started = time.monotonic()
    if len(dataset) < 2:
        raise NeuroLocError(
            f"{dataset.root}: {len(dataset)} frame; a site map triangulates between two or more"
        )
    if options.feature != AUTO and options.feature not in EXTRACTORS:
        raise NeuroLocError(f"map build: unknown feature {options.feature!r} (auto, {', '.join(EXTRACTORS)})")
    build = _Build(dataset, model, options, progress)
    positions = dataset.positions()
    neuroloc = build.neuroloc_errors()
    prior_scale = scale_of(positions, np.zeros((0, 3)), build.spacing, neuroloc, [])
    features = list(EXTRACTORS) if options.feature == AUTO else [options.feature]
    sources = build.sources()
    keyframes: dict[str, _Keyframes] = {}
    for name in features:
        shared = build.keyframes(name)
        for source in sources:
            tracks = build.tracks if source == "reconstruction" else None
            keyframes[_candidate(name, source)] = replace(shared, tracks=tracks)
    calibrations = {key: build.calibrate(found, prior_scale) for key, found in keyframes.items()}
    timings = build.extraction_ms(features, _spread(build.tail + build.head, 5))
    measured = {
        key: {**calibrations[key].summary(), "extract_ms": timings[found.feature]}
        for key, found in keyframes.items()
    }
    chosen = _choose(measured)
    calibration = calibrations[chosen]
    summary = calibration.summary()
    if calibration.refined < MIN_CALIBRATION_FRAMES:
        log.warning(
            "site map: the covariance is calibrated on %d of %d held-out training frames (%s)",
            calibration.refined,
            calibration.frames,
            "the 95 % quantile is then close to their maximum" if calibration.refined else "scales stay 1",
        )
    if report is not None and len(measured) > 1:
        figures = "; ".join(_figures(n, m) for n, m in measured.items())
        varied = " and ".join(w for w, n in (("feature", len(features)), ("points", len(sources))) if n > 1)
        report(f"{varied} auto: {figures}: {chosen}")
    everything = np.arange(len(build.frames))
    final = keyframes[chosen]
    points = final.points(everything, progress, "triangulating")
    if len(points) == 0:
        raise NeuroLocError(
            f"{dataset.root}: no 3D point could be triangulated between its keyframes (too few matches)"
            if final.tracks is None
            else f"{dataset.root}: no keypoint of its keyframes lies on an observation of the reconstruction"
        )
    scale = scale_of(positions, points.xyz_P3, build.spacing, neuroloc, calibration.errors)
    info = {
        "dataset": dataset.name,
        "root": str(dataset.root),
        "frames": len(dataset),
        "keyframes": len(build.frames),
        "model": str(model),
        "options": asdict(options),
        "feature_selection": {
            "chosen": final.feature,
            "points": "triangulate" if final.tracks is None else "reconstruction",
            "measured": measured,
        },
        "seconds": round(time.monotonic() - started, 1),
    }
    return final.site_map(everything, points, summary, info, scale)
