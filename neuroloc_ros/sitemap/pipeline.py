"""NeuroLoc proposes, the site map verifies: one frame through the model and the refinement.

`RefinedLocalizer.locate` is what the node, eval, bag-eval and replay run per image. The image's
local features are extracted on a worker thread while the network runs (OpenCV releases the GIL),
then the refinement starts from NeuroLoc's pose. The published prediction is the refined pose with
its own covariance and confidence, or, when refinement fails, NeuroLoc's pose unchanged (its
covariance the model's, or the node's constant one) with confidence 0: unverified.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import PinholeCamera, camera_difference
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.prediction import Prediction
from neuroloc_ros.modelfile.reader import validation_variances
from neuroloc_ros.modelfile.site_map import MAP_SUFFIX, SiteMap, read_site_map
from neuroloc_ros.sitemap.localize import FALLBACKS, REFINED, SOURCES, Refinement, RefineOptions, Refiner
from neuroloc_ros.sitemap.thumbnails import thumbnail

if TYPE_CHECKING:  # the caller loads it: torch is imported by whoever runs a model, not by this module
    from neuroloc_ros.modelfile.localizer import Localizer

__all__ = [
    "MAP_BESIDE_MODEL",
    "Located",
    "RefinedLocalizer",
    "check_site_map",
    "default_map_path",
    "published",
    "refinement_columns",
    "refinement_summary",
    "resolve_map_path",
]

MAX_CAMERA_DIFFERENCE = 0.01
"""Largest camera difference (share of the image width, msg_adapters.camera) between map and model."""


MAP_BESIDE_MODEL = "auto"
"""The map argument's value for "the map that belongs to the model": MODEL.map beside it, if there."""
NO_MAP = ("", "none")


def default_map_path(model: Path) -> Path:
    """The map that belongs to a model file: beside it, with the suffix `.map` (models/demo.map)."""
    return Path(model).with_suffix(MAP_SUFFIX)


def resolve_map_path(value: str | Path, model: Path) -> Path | None:
    """The map to load for a `map_path` / `--map` value; None for no map.

    'auto': MODEL.map beside the model if it is there; '' or 'none': no map; anything else: that
    path, which then has to be a site map.
    """
    text = str(value).strip()
    if text in NO_MAP:
        return None
    if text == MAP_BESIDE_MODEL:
        beside = default_map_path(model)
        return beside if beside.is_file() else None
    return Path(text)


def check_site_map(site_map: SiteMap, path: Path, localizer: Localizer) -> None:
    """Refuse a map built for another model file or camera, in one line naming both."""
    if site_map.model_sha256 != localizer.sha256:
        raise NeuroLocError(
            f"{path}: site map built for the model with sha256 {site_map.model_sha256[:12]}, "
            f"not {localizer.path} ({localizer.sha256[:12]}); rebuild it with `neuroloc map build`"
        )
    trained = localizer.camera
    if trained is not None and camera_difference(site_map.camera, trained) > MAX_CAMERA_DIFFERENCE:
        raise NeuroLocError(
            f"{path}: site map camera {site_map.camera.to_dict()} is not the camera of {localizer.path} "
            f"{trained.to_dict()}"
        )


@dataclass(frozen=True)
class Located:
    """One image: NeuroLoc's prediction, the refinement's outcome, and what is published."""

    neuroloc: Prediction
    refinement: Refinement
    published: Prediction
    retrieval: tuple[NDArray[np.float64], NDArray[np.float64]]
    """The retrieval baseline over the map's keyframes (position, w-first quaternion)."""


class RefinedLocalizer:
    """A Localizer and the site map that belongs to it; `locate` runs one image through both."""

    def __init__(self, localizer: Localizer, map_path: Path, options: RefineOptions | None = None) -> None:
        self.localizer = localizer
        self.map_path = Path(map_path)
        self.site_map = read_site_map(self.map_path)
        check_site_map(self.site_map, self.map_path, localizer)
        self.refiner = Refiner(self.site_map, options)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="features")

    @property
    def options(self) -> RefineOptions:
        """The refinement thresholds in use."""
        return self.refiner.options

    def set_options(self, options: RefineOptions) -> None:
        """New thresholds for the next frame (the node's parameters)."""
        self.refiner.options = options

    def close(self) -> None:
        """Stop the feature thread."""
        self._pool.shutdown(wait=True)

    def locate(
        self,
        rgb: NDArray[np.uint8],
        camera: PinholeCamera | None = None,
        model_rgb: NDArray[np.uint8] | None = None,
    ) -> Located:
        """One uint8 RGB image (H, W, 3) of `camera` (default: the map's).

        `model_rgb` is the image the network sees when it differs (the node's warp to the training
        camera); the refinement always uses `rgb` with `camera`.
        """
        features = self._pool.submit(self.refiner.features, rgb)
        try:
            prediction = self.localizer.predict(rgb if model_rgb is None else model_rgb)
        except BaseException:
            features.cancel()
            wait([features])  # the network's error is the one raised, after the thread is done
            raise
        extracted, thumb = features.result(), thumbnail(rgb)
        refinement = self.refiner.refine(
            rgb,
            prediction.position[0],
            prediction.orientation_wxyz[0],
            camera=camera,
            features=extracted,
            thumb=thumb,
        )
        return Located(
            prediction,
            refinement,
            published(prediction, refinement, self.localizer),
            self.refiner.retrieve(thumb),
        )


def published(prediction: Prediction, refinement: Refinement, localizer: Localizer) -> Prediction:
    """The prediction a refined frame publishes.

    A fallback publishes NeuroLoc's pose with NeuroLoc's covariance (the model's own, else its
    validation RMS errors squared: the node's constant one) and confidence 0.
    """
    if not refinement.refined:
        covariance = prediction.covariance
        if covariance is None:
            covariance = np.diag(validation_variances(localizer.metadata))[None]
        return replace(prediction, covariance=covariance, confidence=np.zeros(1))
    assert refinement.position is not None
    assert refinement.orientation_wxyz is not None
    assert refinement.covariance_66 is not None
    index = localizer.grid.index(refinement.position[None])
    return Prediction(
        position=refinement.position[None],
        orientation_wxyz=refinement.orientation_wxyz[None],
        grid_center=localizer.grid.center(index),
        grid_index=np.asarray(index, dtype=np.int64),
        covariance=refinement.covariance_66[None],
        confidence=np.array([refinement.confidence]),
    )


def refinement_columns(results: list[Refinement]) -> dict[str, NDArray[np.float64]]:
    """Per-frame report columns of the refinement.

    refined (0/1), matches, inliers, reprojection, the inliers' spread over the image, whether the
    keyframes near in appearance found them (`from_retrieval`: 1, NeuroLoc's: 0, a fallback: NaN) and
    whether the pose was accepted beyond the correction limits on overwhelming evidence.
    """
    return {
        "refined": np.array([float(r.refined) for r in results]),
        "matches": np.array([float(r.matches) for r in results]),
        "inliers": np.array([float(r.inliers) for r in results]),
        "reprojection_px": np.array([r.reprojection_px for r in results]),
        "inlier_spread": np.array([r.spread if r.refined else np.nan for r in results]),
        "from_retrieval": np.array([float(r.source == SOURCES[1]) if r.refined else np.nan for r in results]),
        "beyond_prior": np.array([float(r.beyond_prior) for r in results]),
    }


def refinement_summary(results: list[Refinement]) -> dict[str, Any]:
    """Refined and fallback counts (by reason), median matches, inliers and reprojection error."""
    refined = [r for r in results if r.refined]
    counts = {status: sum(r.status == status for r in results) for status in (REFINED, *FALLBACKS)}
    return {
        "frames": len(results),
        "refined": len(refined),
        "fallback": len(results) - len(refined),
        "refined_share": len(refined) / max(len(results), 1),
        "by_status": {k: v for k, v in counts.items() if v},
        "by_source": {s: sum(r.source == s for r in refined) for s in SOURCES},
        "beyond_prior": sum(r.beyond_prior for r in refined),
        "median_inliers": float(np.median([r.inliers for r in refined])) if refined else None,
        "median_reprojection_px": float(np.median([r.reprojection_px for r in refined])) if refined else None,
    }
