"""neuroloc_node with a site map, in its own process: refined and fallback frames, their counts in
/diagnostics, ~/pose_unrefined, the gate on the refined confidence, bad maps at start-up and live."""

import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_probe import Probe, image_msg, serving, start_node, wait_until

from neuroloc_ros.data import open_dataset

GATE_OFF = {"max_jump_m": 0.0, "max_jump_deg": 0.0, "min_confidence": 0.0}
# tiny_model is untrained: its pose is anywhere, so refinement may move it any distance here.
ANY_CORRECTION = {"refine_max_correction_m": 1e5, "refine_max_correction_deg": 180.0}
PROBED = "inference threads, the fewest within 10 % of the fastest at load"


@pytest.fixture(scope="module")
def probe(
    ros_domain_module: int, tiny_model: Path, built: tuple[Path, str], probing_threads: None
) -> Iterator[Probe]:
    del probing_threads  # the map swap to none below loads the model again: its threads probed anew
    args = ["-p", f"model_path:={tiny_model}", "-p", f"map_path:={built[0]}", "-p", "image_qos:=reliable"]
    with serving(ros_domain_module, *args) as probe:
        probe.unrefined = {}
        lock = threading.Lock()

        def keep(msg: PoseStamped) -> None:
            with lock:
                probe.unrefined[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = msg

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        probe.node.create_subscription(PoseStamped, "/neuroloc/pose_unrefined", keep, reliable)
        yield probe


def position_of(msg: PoseStamped) -> np.ndarray:
    p = msg.pose.position
    return np.array([p.x, p.y, p.z])


def test_the_node_publishes_the_refined_pose_and_counts_it(probe, map_scene):
    assert all(r.successful for r in probe.set(**GATE_OFF, **ANY_CORRECTION))
    test = open_dataset("7scenes", map_scene, "test")
    errors = []
    for i in (0, 10, 20, 30):
        pose = probe.pose_for(image_msg(test.load_image(i)))
        errors.append(np.linalg.norm(position_of(pose) - test.frames[i].position))
        key = (pose.header.stamp.sec, pose.header.stamp.nanosec)
        wait_until(lambda key=key: key in probe.unrefined, what="~/pose_unrefined")
    assert np.median(errors) < 0.15, errors  # tiny_model alone is metres off
    report = probe.diag(lambda d: int(d["refined"]) + int(d["fallback"]) >= 4, "refinement counts")
    assert int(report["refined"]) >= 2
    assert "fallback" in report
    assert "last_fallback" in report


def test_a_fallback_keeps_neurolocs_pose_and_the_default_gate_holds_it_back(probe, map_scene):
    tight = {"refine_max_correction_m": 0.001, "refine_max_correction_deg": 0.01, "refine_strong_inliers": 0}
    assert all(r.successful for r in probe.set(max_jump_m=0.0, max_jump_deg=0.0, min_confidence=0.1, **tight))
    test = open_dataset("7scenes", map_scene, "test")
    before = probe.latest()
    assert probe.gated_for(image_msg(test.load_image(5)))  # confidence 0: unverified
    report = probe.diag(
        lambda d: int(d["fallback"]) > int(before["fallback"]) and int(d["gated"]) > int(before["gated"]),
        "a counted fallback",
    )
    assert int(report.get("fallback_far_from_neuroloc", 0)) >= 1
    assert "far_from_neuroloc" in report["last_fallback"]
    assert int(report["gated_confidence"]) >= 1
    key = max(probe.rejected)
    np.testing.assert_allclose(position_of(probe.rejected[key]), position_of(probe.unrefined[key]), atol=1e-6)


def test_refinement_parameters_are_validated(probe):
    results = probe.set(refine_min_inliers=2)
    assert not results[0].successful
    results = probe.set(refine_ransac_error_px=-1.0)
    assert not results[0].successful


def test_a_live_swap_to_a_damaged_map_is_refused_and_the_old_map_keeps_serving(
    probe, built, map_scene, tmp_path
):
    damaged = tmp_path / "cut.map"
    damaged.write_bytes(built[0].read_bytes()[:1000])
    results = probe.set(map_path=str(damaged))
    assert not results[0].successful
    assert "cut.map" in results[0].reason
    assert probe.get("map_path") == str(built[0])
    assert all(r.successful for r in probe.set(**GATE_OFF, **ANY_CORRECTION))
    test = open_dataset("7scenes", map_scene, "test")
    before = int(probe.latest()["refined"])
    probe.pose_for(image_msg(test.load_image(15)))
    probe.diag(lambda d: int(d["refined"]) + int(d["fallback"]) > before, "the old map still refining")


def test_a_live_map_swap_keeps_the_loaded_model_and_refines_against_the_new_map(
    probe, built, map_scene, tmp_path
):
    other = tmp_path / "other.map"
    shutil.copy(built[0], other)
    probed = probe.proc.output().count(PROBED)  # the model's thread probe: once per load
    assert probe.set(map_path=str(other))[0].successful
    wait_until(lambda: f"refining against site map {other}" in probe.proc.output(), what="the new map")
    assert probe.proc.output().count(PROBED) == probed  # the model serves on, not loaded again
    assert all(r.successful for r in probe.set(**GATE_OFF, **ANY_CORRECTION))
    test = open_dataset("7scenes", map_scene, "test")
    before = int(probe.latest()["refined"])
    for i in (0, 10, 20, 30):
        probe.pose_for(image_msg(test.load_image(i)))
    probe.diag(lambda d: int(d["refined"]) > before, "refined against the new map")
    # no map: loaded again, its threads probed anew (a map had capped them to leave the feature thread a core)
    assert probe.set(map_path="none")[0].successful
    wait_until(lambda: probe.proc.output().count(PROBED) == probed + 1, what="the model probed anew")
    assert probe.set(map_path=str(built[0]))[0].successful
    # the map and the model's online memory in one atomic request: loaded again, so that the memory holds
    request = SetParametersAtomically.Request(
        parameters=[
            Parameter("map_path", value=str(other)).to_parameter_msg(),
            Parameter("online_memory", value=True).to_parameter_msg(),
        ]
    )
    assert probe.call(
        SetParametersAtomically, "/neuroloc/set_parameters_atomically", request, 30
    ).result.successful
    wait_until(lambda: probe.proc.output().count(PROBED) == probed + 2, what="the model loaded again")
    assert probe.set(map_path=str(built[0]), online_memory=False)[0].successful


def test_a_bad_map_at_start_up_is_one_line_and_exit_1(ros_domain, tiny_model, built, tmp_path):
    damaged = tmp_path / "flipped.map"
    data = bytearray(built[0].read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    other = tmp_path / "missing.map"
    procs = [
        start_node("-p", f"model_path:={tiny_model}", "-p", f"map_path:={damaged}"),
        start_node("-p", f"model_path:={tiny_model}", "-p", f"map_path:={other}"),
    ]
    for proc, expected in zip(
        procs, ("flipped.map: site map is corrupt", "no such site map file"), strict=True
    ):
        proc.wait(120)
        output = proc.output()
        assert proc.returncode == 1, output
        lines = [line for line in output.splitlines() if line.strip()]
        assert len(lines) == 1, output
        assert expected in lines[0]
