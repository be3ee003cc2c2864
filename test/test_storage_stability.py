"""The Hebbian storage of the bundled, trained demo model is well-conditioned where it is served.

On the demo scene (rendered here with the arguments that made the bundled bag, bags/README.md):
one more write of a 16-frame training batch moves the test poses by < 1 deg / < 1 cm (median), and
serving 200 frames with `online_memory` on changes the median errors by less than 5 %.
"""

from pathlib import Path

import numpy as np
import pytest

from neuroloc_ros.data import open_dataset
from neuroloc_ros.evaluation.stability import online_drift, spread, write_sensitivity
from neuroloc_ros.modelfile.reader import read_metadata
from neuroloc_ros.resources import bundled

pytestmark = [
    pytest.mark.skipif(
        read_metadata(bundled("models/demo.pt"))["variant"] not in ("hebbian", "neuroloc"),
        reason="the bundled model has no Hebbian storage",
    ),
    pytest.mark.slow,  # 200 frames through the demo model
]


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from neuroloc_ros.synth.generate import SynthConfig, generate

    out = tmp_path_factory.mktemp("demo_scene") / "scene"
    generate(SynthConfig(seed=5, frames=150, width=160, height=120, train_sequences=4), out, progress=False)
    return out


def test_one_more_training_batch_write_barely_moves_the_served_poses(demo_scene: Path):
    train = open_dataset("7scenes", demo_scene, "train")
    test = open_dataset("7scenes", demo_scene, "test")
    change = write_sensitivity(bundled("models/demo.pt"), spread(train, 16), spread(test, 64))
    assert float(np.median(change.rotation_deg)) < 1.0
    assert float(np.median(change.position_m)) < 0.01


def test_online_memory_over_200_served_frames_changes_the_median_error_by_under_5_percent(demo_scene: Path):
    drift = online_drift(bundled("models/demo.pt"), open_dataset("7scenes", demo_scene, "test"), 200)
    assert drift["frames"] == 200
    assert abs(drift["relative_change"]["median_position_m"]) < 0.05, drift
    assert abs(drift["relative_change"]["median_rotation_deg"]) < 0.05, drift
