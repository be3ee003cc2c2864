"""The report writer's files, and `neuroloc eval` end to end on an exported model and a rendered scene."""

import csv
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from neuroloc_ros.cli import main
from neuroloc_ros.evaluation.metrics import FrameResults
from neuroloc_ros.evaluation.report import FILES, write_report


def two_sequence_frames() -> FrameResults:
    n = 6
    true_p = np.c_[np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]
    return FrameResults(
        timestamps_ns=np.array([0, 1, 2, 0, 1, 2]) * 1_500_000_000 + 7,
        sequence=["seq-a"] * 3 + ["seq-b"] * 3,
        true_position=true_p,
        true_orientation=np.tile([1.0, 0, 0, 0], (n, 1)),
        pred_position=true_p + np.array([0.1, 0, 0]),
        pred_orientation=np.tile([0.0, 0, 0, 1.0], (n, 1)),
        true_grid_index=np.arange(n),
        pred_grid_index=np.array([0, 1, 2, 3, 0, 0]),
        extra={"latency_ms": np.full(n, 2.5)},
    )


def test_write_report_writes_every_file_from_one_call(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    caplog.set_level(logging.INFO, logger="neuroloc_ros")
    result = two_sequence_frames()
    baseline = FrameResults(**{**vars(result), "pred_position": result.true_position + np.array([0, 2.0, 0])})
    summary = write_report(tmp_path, result, scene="corridor", method="mine", baselines={"zero": baseline})
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(FILES)

    report = json.loads((tmp_path / "report.json").read_text())
    assert report == summary
    assert list(report["methods"]) == ["mine", "zero"]
    mine = report["methods"]["mine"]
    assert mine["median_position_m"] == pytest.approx(0.1)
    assert mine["median_rotation_deg"] == pytest.approx(180.0)
    assert mine["grid_accuracy"] == pytest.approx(4 / 6)
    assert list(mine["per_sequence"]) == ["seq-a", "seq-b"]
    assert report["methods"]["zero"]["median_position_m"] == pytest.approx(2.0)

    with (tmp_path / "per_frame.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6
    assert rows[4]["sequence"] == "seq-b"
    assert float(rows[4]["translation_error_m"]) == pytest.approx(0.1)
    assert [row["grid_correct"] for row in rows] == ["1", "1", "1", "1", "0", "0"]
    assert float(rows[0]["latency_ms"]) == pytest.approx(2.5)
    assert float(rows[0]["zero_translation_error_m"]) == pytest.approx(2.0)

    pred = (tmp_path / "pred.tum").read_text().splitlines()
    expected = ["1.500000007", "1.100000", "0.000000", "0.000000", "0.000000", "0.000000", "1.000000"]
    assert pred[1].split() == [*expected, "0.000000"]
    assert len((tmp_path / "gt.tum").read_text().splitlines()) == 6

    image = cv2.imread(str(tmp_path / "report.png"))
    assert image is not None
    assert image.shape[0] > 200
    table = "".join(
        r.getMessage() + "\n" for r in caplog.records if r.name == "neuroloc_ros.evaluation.report"
    )
    assert table == (tmp_path / "table.txt").read_text()
    assert "corridor median" in table
    row = next(line for line in table.splitlines() if line.startswith("mine "))
    assert "0.100m, 180.00°" in row
    assert row.rstrip().endswith("66.7%")


def test_eval_writes_the_report_and_retrieval_on_the_training_split_is_exact(
    tiny_model: Path, synth_scene: Path, tmp_path: Path
):
    out = tmp_path / "eval"
    args = ["eval", str(tiny_model), "7scenes", str(synth_scene), "--out", str(out), "--quiet"]
    assert main([*args, "--split", "train", "--baselines"]) == 0
    report = json.loads((out / "report.json").read_text())
    methods = report["methods"]
    assert list(methods) == ["NeuroLoc (neuroloc)", "mean pose", "retrieval"]
    assert methods["NeuroLoc (neuroloc)"]["frames"] == 24
    # every training image finds itself: retrieval is exact on the training split
    assert methods["retrieval"]["median_position_m"] == 0.0
    assert methods["retrieval"]["grid_accuracy"] == 1.0
    assert methods["mean pose"]["median_position_m"] > 0.1
    assert report["meta"]["dataset"] == {
        "format": "7scenes",
        "root": str(synth_scene),
        "split": "train",
        "frames": 24,
    }
    with (out / "per_frame.csv").open() as handle:
        assert {row["sequence"] for row in csv.DictReader(handle)} == {"seq-01", "seq-02"}


def test_eval_of_a_missing_model_is_one_line_and_exit_2(
    synth_scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture
):
    missing = tmp_path / "nope.pt"
    assert main(["eval", str(missing), "7scenes", str(synth_scene), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(missing) in err
