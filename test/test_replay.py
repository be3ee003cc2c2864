"""`neuroloc replay`: the live node's poses equal bag-eval's, latency and drops are reported."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from test_bag_eval import IMAGE_TOPIC, write_bag

from neuroloc_ros.cli import main
from neuroloc_ros.ros_client import NodeProcess, RosClient, node_command


def per_frame(out: Path) -> dict[int, dict[str, float]]:
    with (out / "per_frame.csv").open() as handle:
        return {
            int(r["timestamp_ns"]): {k: float(v) for k, v in r.items() if k != "sequence"}
            for r in csv.DictReader(handle)
        }


def pose_columns(row: dict[str, float]) -> list[float]:
    return [row[k] for k in ("pred_x", "pred_y", "pred_z", "pred_qw", "pred_qx", "pred_qy", "pred_qz")]


@pytest.fixture
def offline(tmp_path: Path, tiny_model: Path) -> tuple[Path, dict[int, dict[str, float]]]:
    """A compressed-image bag and bag-eval's per-frame results on it."""
    bag = write_bag(tmp_path / "bag", frames=10, compressed=True)
    out = tmp_path / "offline"
    assert main(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out), "--quiet"]) == 0
    return bag, per_frame(out)


class Impostor(RosClient):
    """Another publisher on /neuroloc/pose in the replay's domain: poses 1e6 m off, on the bag's stamps."""

    def __init__(self, domain: int, stamps_ns: list[int]) -> None:
        from geometry_msgs.msg import PoseStamped

        super().__init__("impostor", domain)
        publisher = self.node.create_publisher(PoseStamped, "/neuroloc/pose", 10)

        def publish() -> None:
            for stamp in stamps_ns:
                msg = PoseStamped()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
                msg.pose.position.x, msg.pose.orientation.w = 1e6, 1.0
                publisher.publish(msg)

        self.node.create_timer(0.05, publish)


def test_lossless_replay_equals_bag_eval_and_reads_only_its_own_nodes_poses(
    ros_domain: int, tmp_path: Path, tiny_model: Path, offline
) -> None:
    bag, expected = offline
    out = tmp_path / "live"
    argv = ["replay", str(bag), "--model", str(tiny_model), "--lossless", "--out", str(out), "--quiet"]
    impostor = Impostor(ros_domain, sorted(expected))
    try:
        assert main(argv) == 0
    finally:
        impostor.close()
    live = per_frame(out)
    assert live.keys() == expected.keys()
    for stamp, row in live.items():
        np.testing.assert_allclose(pose_columns(row), pose_columns(expected[stamp]), atol=1e-5)
        assert row["pred_grid_index"] == expected[stamp]["pred_grid_index"]
        assert row["latency_ms"] > 0
    stats = json.loads((out / "live.json").read_text())
    assert (stats["sent"], stats["served"], stats["drop_rate"]) == (10, 10, 0.0)
    assert stats["latency_p50_ms"] <= stats["latency_p90_ms"] <= stats["latency_max_ms"]
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["live"] == stats
    assert stats["node_started"]
    assert "[neuroloc_replay_" in (out / "node.log").read_text()  # a node name of its own


def test_replay_into_a_running_node(
    ros_domain: int, tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Raw-image bags into a node the user started (--no-start): at a rate, whatever it serves
    # matches bag-eval; a truncated bag is replayed up to the cut, reported, then named.
    bag = write_bag(tmp_path / "bag", frames=10)
    offline = tmp_path / "offline"
    assert main(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(offline), "--quiet"]) == 0
    expected = per_frame(offline)
    cut = write_bag(tmp_path / "cut", frames=12, size=(240, 320))
    mcap = cut / "cut.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    node = NodeProcess(
        node_command({"model_path": tiny_model, "image_qos": "reliable"}, {"image": IMAGE_TOPIC})
    )
    out, cut_out = tmp_path / "live", tmp_path / "cut_live"
    try:
        argv = [
            "replay",
            str(bag),
            "--model",
            str(tiny_model),
            "--no-start",
            "--rate",
            "2",
            "--out",
            str(out),
        ]
        assert main([*argv, "--quiet"]) == 0
        capsys.readouterr()
        argv = [
            "replay",
            str(cut),
            "--model",
            str(tiny_model),
            "--no-start",
            "--lossless",
            "--out",
            str(cut_out),
        ]
        assert main([*argv, "--quiet"]) == 2
        assert node.returncode is None
    finally:
        assert node.stop() == 0
    stats = json.loads((out / "live.json").read_text())
    assert stats["sent"] == 10
    assert 0.0 <= stats["drop_rate"] < 1.0
    assert stats["served"] == round(10 * (1 - stats["drop_rate"]))
    live = per_frame(out)
    assert len(live) == stats["served"]
    for stamp, row in live.items():
        np.testing.assert_allclose(pose_columns(row), pose_columns(expected[stamp]), atol=1e-5)
    assert not (out / "node.log").exists()

    err = capsys.readouterr().err.strip().splitlines()[-1]
    stats = json.loads((cut_out / "live.json").read_text())
    assert 0 < stats["sent"] == stats["served"] < 12
    assert err.startswith(f"neuroloc: error: {cut}: bag is corrupt or truncated (mcap file cut off")
    assert err.endswith(f"report of the {stats['sent']} images before it in {cut_out}")
    report = json.loads((cut_out / "report.json").read_text())
    assert len(per_frame(cut_out)) + report["meta"]["skipped_without_ground_truth"] == stats["sent"]


def test_demo_short_run(ros_domain: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The bundled bag and model (bags/demo/, models/demo.pt), 12 frames one pose at a time, then 5 raw
    # frames per size (test_raw_transport.py counts 100 of them arriving)
    out = tmp_path / "demo"
    command = ["demo", "--max-frames", "12", "--lossless", "--raw-frames", "5", "--out", str(out), "--quiet"]
    assert main(command) == 0
    printed = capsys.readouterr().out
    assert "demo: replaying" in printed
    raw = json.loads((out / "raw_transport.json").read_text())
    assert [row["sent"] for row in raw] == [5, 5]
    assert "raw frames: Fast DDS profile" in printed
    assert "Method" in printed
    assert "live: 12/12 served (drop rate 0.0%)" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["model"].endswith("models/demo.pt")
    assert report["meta"]["images"] == 12
    assert (
        next(iter(report["methods"].values()))["frames"] + report["meta"]["skipped_without_ground_truth"]
        == 12
    )
    assert (out / "report.png").stat().st_size > 0
