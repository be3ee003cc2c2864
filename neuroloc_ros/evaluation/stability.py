"""How much the Hebbian storage moves a model's poses: one more write, and online memory.

Both work on an exported file through `Localizer`, as the node serves it:

- `write_sensitivity`: predict probe frames, write one batch of training frames into the storage
  (online memory on for that one batch), predict the probes again; per probe the rotation change
  (deg) and the position change (m).
- `online_drift`: errors of frames served one at a time with the storage frozen, against the
  same frames served with `online_memory` on (each frame read, then written), in a fresh model.

`neuroloc stability MODEL FORMAT ROOT` (neuroloc_ros.evaluation.cli) prints both as JSON.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.pose import rotation_error_deg
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.evaluation.metrics import translation_errors
from neuroloc_ros.modelfile.localizer import Localizer


class Change(NamedTuple):
    """Per-frame change of the predictions (N,): rotation in degrees, position in metres."""

    rotation_deg: np.ndarray
    position_m: np.ndarray


def write_sensitivity(model: Path, write_rgb: np.ndarray, probe_rgb: np.ndarray) -> Change:
    """How far one write of `write_rgb` (B, H, W, 3) into the storage moves the poses of `probe_rgb`."""
    localizer = Localizer(model)
    before = localizer.predict(probe_rgb)
    localizer.set_online_memory(True)
    localizer.predict(write_rgb)
    localizer.set_online_memory(False)
    after = localizer.predict(probe_rgb)
    return Change(
        rotation_error_deg(before.orientation_wxyz, after.orientation_wxyz),
        translation_errors(before.position, after.position),
    )


def _median_errors(localizer: Localizer, dataset: PoseDataset, indices: list[int]) -> dict[str, float]:
    position, orientation = [], []
    for i in indices:
        pred = localizer.predict(dataset.load_image(i))
        position.append(pred.position[0])
        orientation.append(pred.orientation_wxyz[0])
    return {
        "median_position_m": float(np.median(translation_errors(dataset.positions()[indices], position))),
        "median_rotation_deg": float(
            np.median(rotation_error_deg(dataset.orientations()[indices], np.asarray(orientation)))
        ),
    }


def online_drift(model: Path, dataset: PoseDataset, frames: int) -> dict[str, Any]:
    """Median errors over `frames` frames served one by one, storage frozen vs online.

    The frames are the dataset's in order, from the start again when it has fewer.
    """
    indices = [i % len(dataset) for i in range(frames)]
    frozen = _median_errors(Localizer(model), dataset, indices)
    online = Localizer(model)
    online.set_online_memory(True)
    learning = _median_errors(online, dataset, indices)
    change = {
        k: (learning[k] - frozen[k]) / max(frozen[k], 1e-12)
        for k in ("median_position_m", "median_rotation_deg")
    }
    return {"frames": len(indices), "frozen": frozen, "online": learning, "relative_change": change}


def spread(dataset: PoseDataset, count: int) -> np.ndarray:
    """`count` images evenly spread over a dataset, stacked (same size required)."""
    picks = np.linspace(0, len(dataset) - 1, min(count, len(dataset))).round().astype(int)
    images = [dataset.load_image(int(i)) for i in picks]
    if len({image.shape for image in images}) != 1:
        raise NeuroLocError(f"{dataset.root}: stability needs images of one size")
    return np.stack(images)


def stability_report(
    model: Path, train_set: PoseDataset, test_set: PoseDataset, *, batch: int, frames: int
) -> dict[str, Any]:
    """The JSON that `neuroloc stability` prints."""
    change = write_sensitivity(model, spread(train_set, batch), spread(test_set, 64))
    return {
        "model": str(model),
        "write": {
            "batch": batch,
            "median_rotation_change_deg": float(np.median(change.rotation_deg)),
            "max_rotation_change_deg": float(np.max(change.rotation_deg)),
            "median_position_change_m": float(np.median(change.position_m)),
            "max_position_change_m": float(np.max(change.position_m)),
        },
        "online": online_drift(model, test_set, frames),
    }
