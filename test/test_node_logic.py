"""The node's pure pieces, without DDS: gating, relocalization averaging, the frame slot, diagnostics."""

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus

from msg_adapters.pose import rotation_error_deg
from neuroloc_ros.node.gating import Gate, GateSettings
from neuroloc_ros.node.messages import diagnostic_status
from neuroloc_ros.node.relocalize import (
    FrameCollector,
    average_poses,
    geodesic_mean,
    rotvec_to_quat,
    spread_problem,
)
from neuroloc_ros.node.slot import FrameSlot
from neuroloc_ros.node.stats import NodeStats

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def yaw(deg: float) -> np.ndarray:
    return rotvec_to_quat(np.array([0.0, 0.0, np.radians(deg)]))


def test_the_jump_allowance_grows_with_the_time_since_the_last_accepted_pose():
    gate, settings = Gate(), GateSettings(max_jump_m=0.5, max_speed_mps=1.0, max_jump_deg=0.0)
    assert gate.check(settings, 0.0, np.zeros(3), IDENTITY, None).accepted  # the first anchors
    verdict = gate.check(settings, 0.1, np.array([1.0, 0, 0]), IDENTITY, None)
    assert not verdict.accepted
    assert verdict.check == "jump"
    assert "1.00 m > 0.60 m" in verdict.reason
    assert gate.check(settings, 0.6, np.array([1.0, 0, 0]), IDENTITY, None).accepted  # 0.5 + 0.6 s x 1 m/s
    assert not gate.check(settings, 0.7, np.zeros(3), IDENTITY, None).accepted  # measured from the new anchor


def test_turns_are_gated_with_the_turn_rate_and_zero_switches_checks_off():
    gate = Gate()
    settings = GateSettings(max_jump_m=0.0, max_jump_deg=10.0, max_turn_dps=20.0)
    assert gate.check(settings, 0.0, np.zeros(3), IDENTITY, None).accepted
    verdict = gate.check(settings, 0.5, np.array([100.0, 0, 0]), yaw(25.0), None)  # positions unchecked
    assert verdict.check == "turn"
    assert gate.check(settings, 0.5, np.array([100.0, 0, 0]), yaw(19.0), None).accepted
    off = settings._replace(max_jump_deg=0.0)
    assert gate.check(off, 0.5, np.zeros(3), yaw(179.0), None).accepted


def test_confidence_is_gated_only_for_models_that_have_it_and_reset_drops_the_anchor():
    gate, settings = Gate(), GateSettings(min_confidence=0.5, max_jump_m=0.1, max_speed_mps=0.0)
    assert gate.check(settings, 0.0, np.zeros(3), IDENTITY, None).accepted
    verdict = gate.check(settings, 1.0, np.zeros(3), IDENTITY, 0.2)
    assert verdict.check == "confidence"
    assert not gate.check(settings, 2.0, np.full(3, 5.0), IDENTITY, 0.9).accepted
    gate.reset()
    assert gate.check(settings, 2.0, np.full(3, 5.0), IDENTITY, 0.9).accepted
    assert gate.check(settings, 3.0, np.zeros(3), IDENTITY, None).check == "jump"
    assert gate.check(settings, float("nan"), np.full(3, 5.0), IDENTITY, None).check == "stamp"


def test_average_poses_is_robust_and_reports_the_spread():
    positions = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.0, 0.1, 0], [5.0, 5.0, 5.0], [0.05, 0.05, 0]])
    rotations = np.stack([yaw(d) for d in (-10.0, 0.0, 10.0, 4.0, -4.0)])
    result = average_poses(positions, rotations, floor_diagonal=(0.01,) * 6)
    np.testing.assert_allclose(result.position, [0.05, 0.05, 0.0])  # the outlier does not pull the median
    assert rotation_error_deg(result.wxyz, IDENTITY) < 1e-6  # symmetric yaws average to none
    assert result.spread_m == pytest.approx(np.linalg.norm([4.95, 4.95, 5.0]))
    assert result.spread_deg == pytest.approx(10.0)
    cov = np.reshape(result.covariance, (6, 6))
    assert np.all(np.diag(cov) >= 0.01)
    assert cov[0, 0] > 1.0  # the outlier's variance is kept: the covariance is honest about it
    assert "positions spread" in spread_problem(result, 0.5, 20.0)
    assert "rotations spread" in spread_problem(result, 10.0, 5.0)
    assert spread_problem(result, 10.0, 20.0) == ""


def test_geodesic_mean_ignores_quaternion_sign_and_handles_large_angles():
    q = np.stack([yaw(170.0), -yaw(-170.0), yaw(180.0)])
    mean = geodesic_mean(q)
    assert rotation_error_deg(mean, yaw(180.0)) < 1e-6


def test_frame_collector_collects_the_next_frames_or_says_why_not():
    collector = FrameCollector()
    assert collector.collect(3, 0.05) == "only 0 of 3 frames were served within 0.1 s"

    def feed() -> None:
        time.sleep(0.05)
        for k in range(5):
            collector.offer(np.full(3, float(k)), IDENTITY)

    threading.Thread(target=feed).start()
    positions, rotations = collector.collect(3, 5.0)
    np.testing.assert_allclose(positions[:, 0], [0.0, 1.0, 2.0])
    assert rotations.shape == (3, 4)
    collector.close()
    assert "not serving" in collector.collect(3, 5.0)


def test_frame_slot_pause_wakes_on_a_new_deadline_and_on_close():
    slot: FrameSlot[int] = FrameSlot()
    deadline = [time.monotonic() + 100.0]
    started = time.monotonic()
    waker = threading.Timer(0.1, lambda: (deadline.__setitem__(0, 0.0), slot.wake()))
    waker.start()
    slot.pause_until(lambda: deadline[0])
    assert time.monotonic() - started < 2.0
    threading.Timer(0.1, slot.close).start()
    slot.pause_until(lambda: time.monotonic() + 100.0)
    assert time.monotonic() - started < 4.0
    assert slot.take(0.0) is None


def test_diagnostics_go_to_error_while_every_frame_fails():
    stats = NodeStats()
    stats.served(0.01)
    snap = stats.snapshot()
    ok = diagnostic_status("n", "h", "active", snap, {}, loaded=True)
    assert ok.level == DiagnosticStatus.OK
    stats.failed("non-finite pose for image 0 of the batch")
    stats.gated("jump", "jump 2.00 m > 0.60 m allowed after 0.10 s")
    status = diagnostic_status("n", "h", "active", stats.snapshot(), {"model_path": "m.pt"}, loaded=True)
    assert status.level == DiagnosticStatus.ERROR
    assert "non-finite" in status.message
    values = {kv.key: kv.value for kv in status.values}
    assert values["gated_jump"] == "1"
    assert values["model_path"] == "m.pt"
    assert (
        diagnostic_status("n", "h", "inactive", stats.snapshot(), {}, loaded=True).level
        == DiagnosticStatus.WARN
    )
    assert (
        diagnostic_status("n", "h", "active", stats.snapshot(), {}, loaded=False).level
        == DiagnosticStatus.ERROR
    )


def test_a_frames_covariance_follows_the_camera_to_base_lever_arm_as_sampling_does():
    from dataclasses import replace

    from msg_adapters.pose import compose
    from neuroloc_ros.modelfile.localizer import Prediction
    from neuroloc_ros.node.messages import OutputConstants, frame_covariance
    from neuroloc_ros.node.params import NodeSettings, parameter_specs

    settings = NodeSettings.from_values({spec.name: spec.default for spec in parameter_specs()})
    settings = replace(settings, camera_to_base=(0.3, -0.1, 0.5, 0.0, 0.0, 0.0, 1.0))
    camera_q = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    rng = np.random.default_rng(0)
    root = rng.normal(size=(6, 6)) * np.r_[[0.02] * 3, [0.01] * 3][:, None]
    camera_cov = root @ root.T + 1e-6 * np.eye(6)
    prediction = Prediction(
        position=np.zeros((1, 3)),
        orientation_wxyz=camera_q[None],
        grid_center=np.zeros((1, 3)),
        grid_index=np.zeros(1, np.int64),
        covariance=camera_cov[None],
    )
    extrinsic_p, extrinsic_q = np.array([0.3, -0.1, 0.5]), np.array([1.0, 0.0, 0.0, 0.0])
    const = OutputConstants(extrinsic_p, extrinsic_q, [0.0] * 36, (1.0, 1.0, 1.0))
    published = np.reshape(frame_covariance(settings, prediction, const), (6, 6))
    # Sample camera poses from their covariance (position, rotation about the map axes) and compose:
    # base = camera position + exp(rotation) R_wc t_cb (Rodrigues' formula, all samples at once).
    samples = rng.multivariate_normal(np.zeros(6), camera_cov, size=40000)
    angle = np.linalg.norm(samples[:, 3:], axis=1, keepdims=True)
    axis = samples[:, 3:] / np.maximum(angle, 1e-12)
    arm = compose(np.zeros(3), camera_q, extrinsic_p, extrinsic_q)[0]  # R_wc t_cb
    turned = (
        arm * np.cos(angle)
        + np.cross(axis, arm) * np.sin(angle)
        + axis * (axis @ arm)[:, None] * (1 - np.cos(angle))
    )
    base = samples[:, :3] + turned
    empirical = np.cov(base.T)
    np.testing.assert_allclose(published[:3, :3], empirical, atol=2e-5)
    np.testing.assert_allclose(published[3:, 3:], camera_cov[3:, 3:])
