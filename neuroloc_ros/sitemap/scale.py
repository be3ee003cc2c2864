"""The map's own scale: how big its scene is, how far off NeuroLoc is there, and the limits that follow.

Every distance the refinement judges by comes from here, measured by `neuroloc map build` on the
map's own training frames and stored in its header (`scale`), so that the same defaults serve a 5 m
room, a capture in the units of its structure from motion and a 500 m street:

- `camera_extent`: the diagonal of the box holding the middle 90 % of the camera positions (5th to
  95th percentile per axis); `scene_extent` the same over the cameras and the map's 3D points.
- `spacing`: the keyframe spacing, min(camera_extent / 25, 2.5 x the median step between
  consecutive frames of a sequence): on the demo room both give 0.10 m (today's constant); a slow
  walk keyframes every few steps, a fast drive at most every frame.
- `neuroloc_p90` / `neuroloc_p90_deg`: NeuroLoc's 90th-percentile error on the frames it was not
  trained on (the held-out tail of each training sequence); the correction a refined pose may make
  to NeuroLoc's without further evidence is CORRECTION_FACTOR times that (at least the spacing and
  MIN_CORRECTION_DEG).
- `calibration_median`: the median position error of the refined calibration frames; a refined
  pose's confidence is 0.5 at a calibrated sigma of CONFIDENCE_FACTOR times it, so `min_confidence`
  means the same in every scene.

A map without a `scale` (written before it existed) is judged by the constants of the synthetic
room it was sized for (LEGACY), with one line saying to rebuild it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros.modelfile.site_map import SCALE_FIELDS

__all__ = [
    "CONFIDENCE_FACTOR",
    "CORRECTION_FACTOR",
    "LEGACY",
    "MapScale",
    "extent_of",
    "keyframe_spacing",
    "scale_of",
]

CORRECTION_FACTOR = 3.0
"""A refined pose within 3x NeuroLoc's p90 error of NeuroLoc's pose needs no more than min_inliers."""
MIN_CORRECTION_DEG = 30.0
MAX_CORRECTION_DEG = 90.0
CONFIDENCE_FACTOR = 3.0
"""Confidence 0.5 at a calibrated sigma of 3x the calibration frames' median error (5 cm on the demo)."""
SPACING_OF_EXTENT = 1.0 / 25.0
SPACING_OF_STEP = 2.5
CONFIDENCE_OF_EXTENT = 0.01
"""Without refined calibration frames: confidence 0.5 at 1 % of the camera extent."""


@dataclass(frozen=True)
class MapScale:
    """What a map measured of its scene, in the units of its poses (metres where the dataset is metric)."""

    camera_extent: float
    scene_extent: float
    spacing: float
    neuroloc_frames: int
    neuroloc_p90: float
    neuroloc_p90_deg: float
    calibration_median: float
    """0 when no calibration frame refined."""

    @property
    def max_correction(self) -> float:
        """How far a refined pose may lie from NeuroLoc's on ordinary evidence."""
        return max(CORRECTION_FACTOR * self.neuroloc_p90, self.spacing)

    @property
    def max_correction_deg(self) -> float:
        """The same for the rotation, in degrees."""
        degrees = CORRECTION_FACTOR * self.neuroloc_p90_deg
        return float(np.clip(degrees, MIN_CORRECTION_DEG, MAX_CORRECTION_DEG))

    @property
    def confidence_sigma(self) -> float:
        """The calibrated position sigma at which a refined pose's confidence is 0.5."""
        if self.calibration_median > 0.0:
            return CONFIDENCE_FACTOR * self.calibration_median
        return CONFIDENCE_OF_EXTENT * self.camera_extent

    @property
    def degrees_per_unit(self) -> float:
        """How many degrees between optical axes weigh as much as one unit of position: 6 per spacing."""
        return 6.0 / self.spacing

    def to_dict(self) -> dict[str, float]:
        """The header's `scale`, with the limits it implies (for `map info`; read back from the measures)."""
        return {
            **{k: float(v) for k, v in asdict(self).items()},
            "max_correction": self.max_correction,
            "max_correction_deg": self.max_correction_deg,
            "confidence_sigma": self.confidence_sigma,
        }

    @classmethod
    def from_dict(cls, values: Mapping[str, float]) -> MapScale:
        """From a header's `scale`, which the map's reader checked (every SCALE_FIELDS number, in range)."""
        fields = {name: float(values[name]) for name in SCALE_FIELDS}
        return cls(**{**fields, "neuroloc_frames": int(fields["neuroloc_frames"])})  # type: ignore[arg-type]


LEGACY = MapScale(
    camera_extent=5.0,
    scene_extent=5.0,
    spacing=0.1,
    neuroloc_frames=0,
    neuroloc_p90=0.5,
    neuroloc_p90_deg=10.0,
    calibration_median=0.05 / CONFIDENCE_FACTOR,
)
"""The constants maps were judged by before they measured their scale: 1.5 m / 30 deg, 5 cm, 60 deg/m."""


def extent_of(points_N3: NDArray[np.float64]) -> float:
    """The diagonal of the box holding the middle 90 % of the points along each axis."""
    if len(points_N3) == 0:
        return 0.0
    low, high = np.percentile(points_N3, [5.0, 95.0], axis=0)
    return float(np.linalg.norm(high - low))


def keyframe_spacing(positions_N3: NDArray[np.float64], sequences: Sequence[str]) -> float:
    """min(camera extent / 25, 2.5 x the median step between consecutive frames of one sequence), > 0."""
    names = np.asarray(sequences)
    steps = np.linalg.norm(np.diff(positions_N3, axis=0), axis=1)[names[1:] == names[:-1]]
    steps = steps[steps > 0]
    extent = extent_of(positions_N3)
    candidates = [SPACING_OF_EXTENT * extent] if extent > 0 else []
    if len(steps):
        candidates.append(SPACING_OF_STEP * float(np.median(steps)))
    spacing = min(candidates) if candidates else 0.0
    return spacing if spacing > 0 else 1e-6


def scale_of(
    camera_positions_N3: NDArray[np.float64],
    points_P3: NDArray[np.float64],
    spacing: float,
    neuroloc_errors: tuple[Sequence[float], Sequence[float]],
    calibration_errors: Sequence[float],
) -> MapScale:
    """The map's scale from its cameras, its points, NeuroLoc's unseen-frame errors and the calibration's.

    Without unseen frames NeuroLoc's error is taken as a tenth of the camera extent and 10 deg.
    """
    camera_extent = max(extent_of(camera_positions_N3), spacing)
    positions, degrees = neuroloc_errors
    return MapScale(
        camera_extent=camera_extent,
        scene_extent=max(extent_of(np.concatenate([camera_positions_N3, points_P3])), camera_extent),
        spacing=spacing,
        neuroloc_frames=len(positions),
        neuroloc_p90=float(np.quantile(positions, 0.9)) if len(positions) else 0.1 * camera_extent,
        neuroloc_p90_deg=float(np.quantile(degrees, 0.9)) if len(degrees) else 10.0,
        calibration_median=float(np.median(calibration_errors)) if len(calibration_errors) else 0.0,
    )
