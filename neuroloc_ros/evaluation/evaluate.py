"""Evaluate an exported model (the file users deploy) on one split of a dataset.

Every frame goes through `inference.Localizer.predict` exactly as the node runs it; frames of the
same image size are batched. The true grid cell comes from the grid stored in the model; the
model's predicted cell is its grid head's, a baseline's the cell of its predicted position.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from neuroloc_ros.data import PoseDataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.evaluation.baselines import Retrieval, mean_pose, thumbnails
from neuroloc_ros.evaluation.metrics import FrameResults, refined_uncertainty
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.modelfile.localizer import Localizer, NonFiniteOutputError, Prediction, uncertainty_columns
from neuroloc_ros.sitemap.localize import RefineOptions
from neuroloc_ros.sitemap.pipeline import RefinedLocalizer, refinement_columns, refinement_summary
from neuroloc_ros.sitemap.thumbnails import thumbnail

MEAN_POSE = "mean pose"
RETRIEVAL = "retrieval"
NEUROLOC_ALONE = "NeuroLoc alone"


@dataclass
class Evaluation:
    """The model's frames, the baselines' on the same frames, and what was evaluated."""

    model: FrameResults
    baselines: dict[str, FrameResults]
    meta: dict[str, Any]


def _results(
    test_set: PoseDataset,
    grid: GridSpec,
    position: np.ndarray,
    orientation: np.ndarray,
    pred_grid: np.ndarray,
    *,
    extra: dict[str, np.ndarray] | None = None,
) -> FrameResults:
    true_position = test_set.positions()
    return FrameResults(
        timestamps_ns=np.array([f.timestamp_ns for f in test_set.frames], dtype=np.int64),
        sequence=np.array([f.sequence for f in test_set.frames]),
        true_position=true_position,
        true_orientation=test_set.orientations(),
        pred_position=position,
        pred_orientation=orientation,
        true_grid_index=grid.index(true_position),
        pred_grid_index=pred_grid,
        extra=extra or {},
    )


def evaluate(
    model: Path,
    test_set: PoseDataset,
    *,
    train_set: PoseDataset | None = None,
    batch_size: int = 16,
    device: str = "cpu",
    progress: bool = True,
    site_map: Path | None = None,
    refine_options: RefineOptions | None = None,
    precision: str = "auto",
) -> Evaluation:
    """Predict every frame of `test_set`; with `train_set`, also run both baselines.

    With `site_map` every frame is refined against it (one frame at a time, as the node runs): the
    model's frames are then the published ones (refined, or NeuroLoc's where refinement fell back),
    and NeuroLoc's own poses are the baseline NEUROLOC_ALONE.
    """
    localizer = Localizer(model, device=device, precision=precision)
    if site_map is not None:
        refined = RefinedLocalizer(localizer, site_map, refine_options)
        try:
            return _evaluate_refined(refined, test_set, train_set, progress)
        finally:
            refined.close()
    grid = localizer.grid
    n = len(test_set)
    position, orientation = np.zeros((n, 3)), np.zeros((n, 4))
    pred_grid = np.zeros(n, dtype=np.int64)
    uncertainty: dict[str, np.ndarray] = {}
    queries: list[np.ndarray] = []
    bar = tqdm(total=n, desc="evaluating", unit="img", file=sys.stderr, disable=not progress, leave=False)
    start = 0
    while start < n:
        images = [test_set.load_image(start)]
        while start + len(images) < n and len(images) < batch_size:
            image = test_set.load_image(start + len(images))
            if image.shape != images[0].shape:
                break
            images.append(image)
        try:
            pred = localizer.predict(np.stack(images))
        except NonFiniteOutputError as exc:
            frame = test_set.frames[start + exc.frames[0]]
            raise NeuroLocError(
                f"{model}: non-finite pose for frame {frame.image}; refusing to report"
            ) from None
        stop = start + len(images)
        position[start:stop] = pred.position
        orientation[start:stop] = pred.orientation_wxyz
        pred_grid[start:stop] = pred.grid_index
        for key, values in uncertainty_columns(pred).items():
            uncertainty.setdefault(key, np.zeros(n))[start:stop] = values
        if train_set is not None:
            queries += [thumbnail(image) for image in images]
        bar.update(len(images))
        start = stop
    bar.close()
    meta = _meta(localizer, test_set)
    baselines = _baselines(test_set, train_set, grid, queries, progress=progress, meta=meta)
    model = _results(test_set, grid, position, orientation, pred_grid, extra=uncertainty)
    return Evaluation(model, baselines, meta)


def _meta(localizer: Localizer, test_set: PoseDataset) -> dict[str, Any]:
    return {
        **localizer.report_meta(),
        "dataset": {
            "format": test_set.name,
            "root": str(test_set.root),
            "split": test_set.split,
            "frames": len(test_set),
            **({"units": str(test_set.info["units"])} if "units" in test_set.info else {}),
        },
    }


def _baselines(
    test_set: PoseDataset,
    train_set: PoseDataset | None,
    grid: GridSpec,
    queries: list[np.ndarray],
    *,
    progress: bool,
    meta: dict[str, Any],
) -> dict[str, FrameResults]:
    """Mean pose and retrieval on the test frames (none without `train_set`)."""
    baselines: dict[str, FrameResults] = {}
    if train_set is None:
        return baselines
    n = len(test_set)
    train_p, train_q = train_set.positions(), train_set.orientations()
    p, q = mean_pose(train_p, train_q)
    mean_p, mean_q = np.repeat(p[None], n, axis=0), np.repeat(q[None], n, axis=0)
    baselines[MEAN_POSE] = _results(test_set, grid, mean_p, mean_q, grid.index(mean_p))
    retrieval = Retrieval(thumbnails(train_set, progress), train_p, train_q)
    near_p, near_q = retrieval.query(np.stack(queries))
    baselines[RETRIEVAL] = _results(test_set, grid, near_p, near_q, grid.index(near_p))
    meta["train_frames"] = len(train_set)
    return baselines


def _evaluate_refined(
    refined: RefinedLocalizer, test_set: PoseDataset, train_set: PoseDataset | None, progress: bool
) -> Evaluation:
    localizer, n = refined.localizer, len(test_set)
    grid = localizer.grid
    alone, out, results, queries = [], [], [], []
    bar = tqdm(
        range(n), desc="evaluating (refined)", unit="img", file=sys.stderr, disable=not progress, leave=False
    )
    for i in bar:
        image = test_set.load_image(i)
        try:
            located = refined.locate(image)
        except NonFiniteOutputError:
            raise NeuroLocError(
                f"{localizer.path}: non-finite pose for frame {test_set.frames[i].image}; refusing to report"
            ) from None
        alone.append(located.neuroloc)
        out.append(located.published)
        results.append(located.refinement)
        if train_set is not None:
            queries.append(thumbnail(image))
    meta = _meta(localizer, test_set)
    meta["site_map"] = {"path": str(refined.map_path), **refined.site_map.describe()}
    meta["refinement"] = refinement_summary(results)
    baselines = {
        NEUROLOC_ALONE: _stacked(test_set, grid, _concat(alone)),
        **_baselines(test_set, train_set, grid, queries, progress=progress, meta=meta),
    }
    columns = refinement_columns(results)
    joined = _concat(out)
    model = _stacked(test_set, grid, joined, columns)
    if joined.covariance is not None and joined.confidence is not None:
        meta["refinement"]["uncertainty"] = refined_uncertainty(
            model, joined.covariance, joined.confidence, columns["refined"] > 0
        )
    return Evaluation(model, baselines, meta)


def _stacked(
    test_set: PoseDataset,
    grid: GridSpec,
    joined: Prediction,
    extra: dict[str, np.ndarray] | None = None,
) -> FrameResults:
    columns = {**(extra or {}), **uncertainty_columns(joined)}
    return _results(
        test_set, grid, joined.position, joined.orientation_wxyz, joined.grid_index, extra=columns
    )


def _concat(predictions: list[Prediction]) -> Prediction:
    def cat(name: str) -> np.ndarray | None:
        values = [getattr(p, name) for p in predictions]
        return None if any(v is None for v in values) else np.concatenate(values)

    return Prediction(
        position=np.concatenate([p.position for p in predictions]),
        orientation_wxyz=np.concatenate([p.orientation_wxyz for p in predictions]),
        grid_center=np.concatenate([p.grid_center for p in predictions]),
        grid_index=np.concatenate([p.grid_index for p in predictions]),
        covariance=cat("covariance"),
        confidence=cat("confidence"),
    )
