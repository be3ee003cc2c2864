"""neuroloc_node against bad and unlucky input, in its own process: image bombs, gating,
relocalization into amcl, rate limits, lifecycle misuse, shutdown, unknown parameters."""

import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from lifecycle_msgs.msg import Transition
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_probe import Probe, image_msg, scene, serving, start_node, stop_node, wait_until
from sensor_msgs.msg import CompressedImage, Image

from neuroloc_ros.modelfile.localizer import Localizer

# The node ends within 2 s of a signal on a quiet machine (python's own exit with torch loaded
# included); the bound leaves room for a loaded CI machine.
SHUTDOWN_S = 3.0
GATE_OFF = {"max_jump_m": 0.0, "max_jump_deg": 0.0, "min_confidence": 0.0}


def vm_hwm_mb(pid: int) -> float:
    """The process's peak resident memory (VmHWM), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def compressed(fmt: str, data: bytes) -> CompressedImage:
    msg = CompressedImage(format=fmt)
    msg.data = data
    return msg


def jpeg_claiming(width: int, height: int) -> bytes:
    """A small real JPEG whose SOF0 marker claims width x height."""
    ok, data = cv2.imencode(".jpg", scene(3))
    assert ok
    out = bytearray(data.tobytes())
    at = out.find(b"\xff\xc0")
    out[at + 5 : at + 9] = struct.pack(">HH", height, width)
    return bytes(out)


def raw_claiming(width: int, height: int, data: bytes) -> Image:
    msg = Image(encoding="rgb8", width=width, height=height, step=3 * width)
    msg.data = data
    return msg


@pytest.fixture(scope="module")
def probe(ros_domain_module: int, tiny_model: Path) -> Iterator[Probe]:
    with serving(ros_domain_module, "-p", f"model_path:={tiny_model}", "-p", "image_qos:=reliable") as probe:
        yield probe


@pytest.fixture
def node(probe: Probe) -> Probe:
    """The node on raw input with gating off, as each test expects to find it."""
    assert all(r.successful for r in probe.set(input_transport="raw", max_rate_hz=0.0, **GATE_OFF))
    return probe


def test_image_bombs_are_rejected_from_their_headers_without_memory_growth(node):
    probe = node
    probe.pose_for(image_msg(scene(1)))  # steady state
    before, start = vm_hwm_mb(probe.proc.pid), probe.latest()
    zero_png = cv2.imencode(".png", np.zeros((8000, 8000), np.uint8))[1].tobytes()
    assert len(zero_png) < 100_000
    raw_bombs = [  # a valid 48 kB image of an extreme shape, and a size its data does not have
        (raw_claiming(16000, 1, bytes(48000)), "aspect ratio"),
        (raw_claiming(65500, 65500, b""), "max_image_pixels"),
    ]
    compressed_bombs = [
        (compressed("png", zero_png), "8000x8000 (64.0 MP) exceeds max_image_pixels"),
        (compressed("jpeg", jpeg_claiming(12000, 12000)), "12000x12000"),
        (compressed("jpeg", jpeg_claiming(65500, 65500)), "65500x65500"),
        (compressed("jpeg", cv2.imencode(".jpg", scene(4))[1].tobytes()[:-300]), "truncated"),
    ]
    for bombs, transport in ((raw_bombs, "raw"), (compressed_bombs, "compressed")):
        assert probe.set(input_transport=transport)[0].successful
        sender = probe.raw if transport == "raw" else probe.compressed
        wait_until(lambda s=sender: s.get_subscription_count() > 0, what=f"the {transport} subscription")
        for msg, reason in bombs:
            count = int(probe.latest()["rejected"])
            probe.send(msg)
            report = probe.diag(lambda d, c=count: int(d["rejected"]) > c, f"a rejection: {reason}")
            assert reason in report["last_error"], report["last_error"]
    assert int(probe.latest()["failed"]) == int(start["failed"])
    assert probe.set(input_transport="raw")[0].successful
    probe.pose_for(image_msg(scene(2)))  # still serving
    assert vm_hwm_mb(probe.proc.pid) - before < 200, "decoding a bomb raised the peak memory"


def test_a_smaller_max_image_pixels_applies_live(node):
    probe = node
    assert probe.set(max_image_pixels=100)[0].successful
    count = int(probe.latest()["rejected"])
    probe.send(image_msg(scene(5)))  # 64 x 48
    report = probe.diag(lambda d: int(d["rejected"]) > count, "the rejection")
    assert "exceeds max_image_pixels 100" in report["last_error"]
    assert probe.set(max_image_pixels=16_000_000)[0].successful
    probe.pose_for(image_msg(scene(5)))


def two_far_scenes(localizer: Localizer) -> tuple[np.ndarray, np.ndarray, float]:
    """Two test images and the distance between their predicted positions."""
    a, b = scene(10), scene(11)
    positions = [localizer.predict(rgb).position[0] for rgb in (a, b)]
    distance = float(np.linalg.norm(positions[0] - positions[1]))
    assert distance > 1e-3
    return a, b, distance


def test_a_jump_beyond_the_allowance_goes_to_pose_rejected_and_is_counted(node, tiny_model):
    probe = node
    a, b, distance = two_far_scenes(Localizer(tiny_model))
    assert not probe.gated_for(image_msg(a))  # gate off: accepted, the anchor
    assert probe.set(max_jump_m=distance / 2, max_speed_mps=0.0)[0].successful
    before = probe.latest()
    assert probe.gated_for(image_msg(b))
    report = probe.diag(lambda d: int(d["gated"]) > int(before["gated"]), "the gated count")
    assert "jump" in report["last_gated"]
    assert int(report["gated_jump"]) >= 1
    assert not probe.gated_for(image_msg(a))  # back near the anchor
    # The allowance grows with the time between stamps (1 s here) at max_speed_mps.
    assert probe.set(max_speed_mps=distance)[0].successful
    assert not probe.gated_for(image_msg(b))
    assert probe.set(max_speed_mps=1.0)[0].successful


def test_bad_gating_and_relocalization_values_are_refused(node):
    probe = node
    for name, value in (
        ("max_jump_m", -1.0),
        ("min_confidence", 1.5),
        ("max_turn_dps", float("inf")),
        ("relocalize_frames", 0),
        ("relocalize_max_spread_m", -0.1),
        ("relocalize_timeout_s", 0.0),
        ("max_jump_m", "far"),
    ):
        old = probe.get(name)
        result = probe.set(**{name: value})[0]
        assert not result.successful, name
        assert result.reason
        assert probe.get(name) == old


def keep_sending(probe: Probe, images: list[np.ndarray], stop: threading.Event) -> None:
    """Each image in turn, the next once the node served the last: no frame is skipped."""
    k = 0
    while not stop.is_set():
        probe.gated_for(image_msg(images[k % len(images)]))
        k += 1


@pytest.fixture(scope="module")
def amcl_listener(probe: Probe) -> list[PoseWithCovarianceStamped]:
    """An independent node in the test process that listens on /initialpose as amcl does.

    It lives as long as the probe (its context's shutdown ends it): destroying a node while the
    probe's executor spins it in another thread can end that thread in rclpy, after which every
    later call of the probe times out.
    """
    node = rclpy.create_node("amcl", context=probe.context)
    received: list[PoseWithCovarianceStamped] = []
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(PoseWithCovarianceStamped, "/initialpose", received.append, qos)
    probe.executor.add_node(node)
    wait_until(lambda: probe.node.count_publishers("/initialpose") > 0, what="the /initialpose publisher")
    return received


@pytest.fixture
def amcl(amcl_listener: list[PoseWithCovarianceStamped]) -> list[PoseWithCovarianceStamped]:
    """What amcl received during this test."""
    amcl_listener.clear()
    return amcl_listener


def relocalize_while_sending(probe: Probe, images: list[np.ndarray]) -> object:
    stop = threading.Event()
    sender = threading.Thread(target=keep_sending, args=(probe, images, stop))
    sender.start()
    try:
        return probe.relocalize()
    finally:
        stop.set()
        sender.join()


def test_relocalize_averages_frames_into_initialpose_for_amcl(node, amcl, tiny_model):
    probe = node
    rgb = scene(20)
    expected = Localizer(tiny_model).predict(rgb)
    answer = relocalize_while_sending(probe, [rgb])
    assert answer.success, answer.message
    assert "published /initialpose" in answer.message
    assert "from 5 frames" in answer.message
    wait_until(lambda: bool(amcl), what="/initialpose")
    initial = amcl[-1]
    assert initial.header.frame_id == "map"
    p, o = initial.pose.pose.position, initial.pose.pose.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], expected.position[0], atol=1e-4)
    w = expected.orientation_wxyz[0]
    assert abs(np.dot([o.w, o.x, o.y, o.z], w)) > 1 - 1e-6
    cov = np.reshape(initial.pose.covariance, (6, 6))
    assert min(cov[0, 0], cov[1, 1], cov[5, 5]) > 0  # where amcl reads x, y, yaw
    assert np.allclose(cov, np.diag(np.diag(cov)))


def test_relocalize_refuses_frames_that_disagree_and_says_why(node, amcl, tiny_model):
    probe = node
    a, b, distance = two_far_scenes(Localizer(tiny_model))
    assert probe.set(relocalize_max_spread_m=distance / 4)[0].successful
    try:
        answer = relocalize_while_sending(probe, [a, b])
    finally:
        assert probe.set(relocalize_max_spread_m=0.5)[0].successful
    assert not answer.success
    assert "relocalize_max_spread_m" in answer.message
    assert not amcl


def test_relocalize_without_frames_answers_why(node):
    probe = node
    assert probe.set(relocalize_timeout_s=0.5)[0].successful
    try:
        answer = probe.relocalize()
    finally:
        assert probe.set(relocalize_timeout_s=10.0)[0].successful
    assert not answer.success
    assert "of 5 frames were served within 0.5 s" in answer.message


def test_a_slow_rate_limit_never_outlasts_a_change(node):
    probe = node
    assert probe.set(max_rate_hz=0.01)[0].successful  # 100 s between frames
    probe.pose_for(image_msg(scene(30)))
    assert probe.set(max_rate_hz=0.0)[0].successful
    started = time.monotonic()
    probe.pose_for(image_msg(scene(31)))
    assert time.monotonic() - started < 5.0


def wait_exit(proc: object, seconds: float) -> float:
    started = time.monotonic()
    proc.wait(seconds)
    return time.monotonic() - started


def sigint_exit_s(domain: int, *args: str, before: Callable[[Probe], object]) -> tuple[float, int, str]:
    """Start a node, run `before` with its probe, SIGINT it: (seconds to exit, status, output)."""
    proc = start_node(*args)
    probe = Probe(domain)
    try:
        before(probe)
        proc.signal(signal.SIGINT)
        seconds = wait_exit(proc, 10)
    finally:
        probe.close()
        output = stop_node(proc)
    return seconds, proc.returncode, output


def test_sigint_ends_a_rate_limited_node_within_2_s(ros_domain, tiny_model):
    def serve_one(probe: Probe) -> None:
        probe.wait_active()
        probe.pose_for(image_msg(scene(32)))  # the worker now pauses for 100 s

    args = ("-p", f"model_path:={tiny_model}", "-p", "max_rate_hz:=0.01")
    seconds, status, output = sigint_exit_s(ros_domain, *args, before=serve_one)
    assert seconds < SHUTDOWN_S
    assert status == 0, output
    assert "Traceback" not in output


def test_invalid_transitions_by_id_are_refused_and_shutdown_exits_0(ros_domain, tiny_model, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text(f"neuroloc:\n  ros__parameters:\n    model_path: {tiny_model}\n    max_jump: 3.0\n")
    proc = start_node("--params-file", str(params), "-p", "autostart:=false")
    probe = Probe(ros_domain)
    try:
        assert probe.diag()["state"] == "unconfigured"
        answer = probe.relocalize()
        assert not answer.success
        assert "the node is unconfigured, not active" in answer.message
        assert not probe.transition(Transition.TRANSITION_ACTIVATE)  # before configure
        assert not probe.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert probe.diag()["state"] == "unconfigured"
        assert probe.transition(Transition.TRANSITION_CONFIGURE)
        assert probe.transition(Transition.TRANSITION_ACTIVATE)
        probe.wait_active()
        assert not probe.transition(Transition.TRANSITION_CLEANUP)  # while active
        assert not probe.transition(label="cleanup")
        assert not probe.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert probe.diag()["state"] == "active"
        assert proc.returncode is None
        probe.pose_for(image_msg(scene(33)))
        assert probe.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert wait_exit(proc, 10) < SHUTDOWN_S
    finally:
        probe.close()
        output = stop_node(proc)
    assert proc.returncode == 0, output
    assert "Traceback" not in output
    assert "unknown parameter 'max_jump'" in output
    assert "not valid in state unconfigured" in output


def test_sigint_ends_an_unconfigured_node_within_2_s(ros_domain, tiny_model):
    def unconfigured(probe: Probe) -> None:
        assert probe.diag()["state"] == "unconfigured"

    args = ("-p", f"model_path:={tiny_model}", "-p", "autostart:=false")
    seconds, status, output = sigint_exit_s(ros_domain, *args, before=unconfigured)
    assert seconds < SHUTDOWN_S
    assert status == 0, output


def test_initial_pose_on_start_relocalizes_once_after_activation(ros_domain, tiny_model):
    proc = start_node("-p", f"model_path:={tiny_model}", "-p", "initial_pose_on_start:=true")
    probe = Probe(ros_domain)
    received: list[PoseWithCovarianceStamped] = []
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    probe.node.create_subscription(PoseWithCovarianceStamped, "/initialpose", received.append, qos)
    stop = threading.Event()
    rgb = scene(21)
    try:
        probe.wait_active()
        sender = threading.Thread(target=keep_sending, args=(probe, [rgb], stop))
        sender.start()
        wait_until(lambda: bool(received), what="the start-up /initialpose")
        stop.set()
        sender.join()
        p = received[0].pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], Localizer(tiny_model).predict(rgb).position[0], atol=1e-4)
    finally:
        stop.set()
        probe.close()
        output = stop_node(proc)
    assert "initial pose on start: published /initialpose" in output
    assert len(received) == 1


def test_online_memory_on_a_frozen_file_is_refused_live_and_it_keeps_serving(node, tiny_model, tmp_path):
    from neuroloc_ros.modelfile.build import export_untrained
    from neuroloc_ros.modelfile.contract import ExportOptions

    probe = node
    frozen = export_untrained(
        tmp_path / "frozen.pt",
        backbone="resnet18",
        feat_dim=64,
        input_size=64,
        options=ExportOptions(frozen=True),
    )
    try:
        assert probe.set(model_path=str(frozen))[0].successful
        result = probe.set(online_memory=True)[0]
        assert not result.successful
        assert "frozen" in result.reason
        assert probe.get("online_memory") is False
        probe.pose_for(image_msg(scene(40)))
    finally:
        assert probe.set(model_path=str(tiny_model))[0].successful


# --- issue 19: rates, the worker, stamps, concurrent relocalization --------------------------------

TIMEOUT = 30.0


def test_a_rate_whose_period_no_timer_can_wait_is_refused_in_one_line(node):
    probe = node
    for value in (1e-12, 5e-324, 1e-4):
        result = probe.set(max_rate_hz=value)[0]
        assert not result.successful, value
        assert "max_rate_hz" in result.reason
        assert "at least 0.001 Hz" in result.reason
        assert "\n" not in result.reason
    assert probe.get("max_rate_hz") == 0.0
    assert probe.set(max_rate_hz=1e-3)[0].successful  # the slowest: 1000 s between frames
    probe.pose_for(image_msg(scene(60)))
    assert probe.set(max_rate_hz=0.0)[0].successful
    probe.pose_for(image_msg(scene(61)))
    report = probe.diag(lambda d: d["level"] == DiagnosticStatus.OK, "an OK report")
    assert report["worker_restarts"] == "0"


# The node with a worker whose first rate-limit pause fails as a 1e-12 Hz rate made it fail.
FAULTY_WORKER = """
import sys
from neuroloc_ros.node import entry, slot
original, calls = slot.FrameSlot.pause_until, []
def pause_until(self, deadline):
    calls.append(1)
    if len(calls) == 1:
        raise OverflowError("timestamp out of range for platform time_t")
    return original(self, deadline)
slot.FrameSlot.pause_until = pause_until
sys.exit(entry.main(sys.argv))
"""


def test_a_worker_that_stops_is_reported_as_error_and_restarted(ros_domain, tiny_model):
    from neuroloc_ros.ros_client import NodeProcess

    command = [sys.executable, "-c", FAULTY_WORKER, "--ros-args", "-p", f"model_path:={tiny_model}"]
    proc = NodeProcess([*command, "-p", "image_qos:=reliable", "-p", "max_jump_m:=0.0"])
    probe = Probe(ros_domain)
    try:
        probe.wait_active()
        probe.pose_for(image_msg(scene(62)))  # served; the pause after it fails
        report = probe.diag(lambda d: d["level"] == DiagnosticStatus.ERROR, "the ERROR report")
        assert "worker" in report["last_error"]
        assert "timestamp out of range" in report["last_error"]
        assert int(report["worker_restarts"]) >= 1
        probe.pose_for(image_msg(scene(63)))  # the restarted worker serves
        assert proc.returncode is None
    finally:
        probe.close()
        output = stop_node(proc)
    assert "Traceback" not in output
    assert "the inference worker stopped (timestamp out of range" in output


def gated_at(probe: Probe, msg: Image, sec: int, nanosec: int) -> bool:
    """Publish `msg` stamped (sec, nanosec) until its pose arrives: True on ~/pose_rejected."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    key = (sec, nanosec)
    with probe.lock:  # an earlier frame of the same stamp
        probe.poses.pop(key, None)
        probe.rejected.pop(key, None)
    for _ in range(int(TIMEOUT)):
        probe.raw.publish(msg)
        try:
            wait_until(lambda: key in probe.poses or key in probe.rejected, timeout=1.0)
            return key in probe.rejected
        except AssertionError:
            continue
    raise AssertionError(f"no pose for the image stamped {key}")


def test_a_frame_not_newer_than_the_anchor_is_rejected_as_stale_and_never_anchors(node, tiny_model):
    probe = node
    a, b, distance = two_far_scenes(Localizer(tiny_model))
    anchor_sec, _ = probe.stamp()
    assert not gated_at(probe, image_msg(a), anchor_sec, 0)  # gate off: accepted, the anchor
    before = probe.latest()
    # 1 s later b is too far (0.25 d + 0.25 d/s x 1 s); |dt| would let it through from 1970 (or 100 s back).
    assert probe.set(max_jump_m=distance / 4, max_speed_mps=distance / 4)[0].successful
    try:
        assert gated_at(probe, image_msg(b), *probe.stamp())
        assert gated_at(probe, image_msg(b), 0, 1)  # 1970
        assert gated_at(probe, image_msg(b), anchor_sec - 1, 0)
        assert gated_at(probe, image_msg(b), anchor_sec, 0)  # the anchor's own stamp
        report = probe.diag(lambda d: int(d.get("gated_stale", 0)) >= 3, "the stale count")
        assert int(report["gated_stale"]) - int(before.get("gated_stale", 0)) >= 3
        assert "is not newer than the last accepted pose's" in report["last_gated"]
        assert not gated_at(probe, image_msg(a), *probe.stamp())  # the anchor is still a's
    finally:
        assert probe.set(max_speed_mps=1.0)[0].successful


@pytest.mark.parametrize(("sec", "nanosec"), [(-5, 0), (7, 4_000_000_000)])
def test_an_invalid_stamp_is_rejected_at_the_input_and_counted(node, sec, nanosec):
    probe = node
    count = int(probe.latest()["rejected"])
    msg = image_msg(scene(64))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    probe.raw.publish(msg)
    report = probe.diag(lambda d: int(d["rejected"]) > count, "the rejection")
    assert f"header stamp sec {sec} nanosec {nanosec} is invalid" in report["last_error"]
    probe.pose_for(image_msg(scene(64)))  # a valid stamp is served
    assert (sec, nanosec) not in probe.poses
    assert (sec, nanosec) not in probe.rejected


def test_concurrent_relocalize_calls_are_answered_at_once_while_one_runs(node):
    from std_srvs.srv import Trigger

    probe = node
    assert probe.set(relocalize_timeout_s=5.0)[0].successful  # no frames come: the first waits 5 s
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)  # room for 50 answers at once
    client = probe.node.create_client(Trigger, "/neuroloc/relocalize", qos_profile=qos)
    try:
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        answered: dict[int, float] = {}
        futures = [client.call_async(Trigger.Request()) for _ in range(50)]
        for i, future in enumerate(futures):
            future.add_done_callback(lambda _f, i=i: answered.setdefault(i, time.monotonic()))
        wait_until(lambda: len(answered) == len(futures), timeout=TIMEOUT, what="50 answers")
    finally:
        probe.node.destroy_client(client)
        assert probe.set(relocalize_timeout_s=10.0)[0].successful
    messages = [future.result().message for future in futures]
    busy = [
        i for i, text in enumerate(messages) if text == "not relocalized: a relocalization is already running"
    ]
    (waited,) = set(range(len(futures))) - set(busy)
    assert "frames were served within 5.0 s" in messages[waited]
    assert max(answered[i] for i in busy) < answered[waited]
