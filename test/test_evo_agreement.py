"""evo, the tool users check trajectories with, agrees with bag-eval's translation errors (1e-6 m)."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.tools import file_interface
from rosbags.rosbag2 import Reader
from test_bag_eval import GT_TOPIC, write_bag

from neuroloc_ros.cli import main


def evo_translation_errors(ref: object, est: object) -> np.ndarray:
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-3)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.error


def test_evo_ape_matches_our_errors(tmp_path: Path, tiny_model: Path) -> None:
    # Ground truth every 50 ms on the image stamps, so evo (which pairs samples) and we
    # (who interpolate) score the same poses.
    bag = write_bag(tmp_path / "bag", frames=10, gt_offset_ns=0)
    out = tmp_path / "out"
    assert main(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out), "--quiet"]) == 0
    with (out / "per_frame.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    ours = np.array([float(r["translation_error_m"]) for r in rows])
    assert len(ours) == 10

    tum = evo_translation_errors(
        file_interface.read_tum_trajectory_file(out / "gt.tum"),
        file_interface.read_tum_trajectory_file(out / "pred.tum"),
    )
    np.testing.assert_allclose(tum, ours, rtol=0, atol=1e-6)

    with Reader(out / "predictions") as reader:
        ref = file_interface.read_bag_trajectory(reader, GT_TOPIC)
        est = file_interface.read_bag_trajectory(reader, "/neuroloc/pose")
    assert len(ref.timestamps) == 22
    np.testing.assert_allclose(evo_translation_errors(ref, est), ours, rtol=0, atol=1e-6)

    # The command users type reads the same bag.
    evo_ape = Path(sys.executable).with_name("evo_ape")
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    printed = subprocess.run(
        [str(evo_ape), "bag2", str(out / "predictions"), GT_TOPIC, "/neuroloc/pose"],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    ).stdout
    mean = next(float(line.split()[1]) for line in printed.splitlines() if line.split()[:1] == ["mean"])
    assert abs(mean - ours.mean()) <= 1e-6
