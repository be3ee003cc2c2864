"""neuroloc_node in its own process; publishers, subscribers and parameter clients in this one."""

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_probe import (
    EXTRINSIC,
    Probe,
    assert_pose,
    compressed_msg,
    expected_matrix,
    image_msg,
    key_of,
    message_matrix,
    scene,
    serving,
    start_node,
    stop_node,
    wait_until,
)
from sensor_msgs.msg import CompressedImage, Image
from visualization_msgs.msg import Marker

from msg_adapters.image import ENCODINGS, compressed_to_rgb, image_to_rgb
from neuroloc_ros.gridspec import GridSpec
from neuroloc_ros.modelfile.build import export_untrained
from neuroloc_ros.modelfile.contract import file_sha256
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.node.params import FALLBACK_COVARIANCE_DIAGONAL


@pytest.fixture(scope="module")
def other_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("other_model") / "other.pt"
    return export_untrained(out, variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=64, seed=1)


@pytest.fixture(scope="module")
def localizer(tiny_model: Path) -> Localizer:
    return Localizer(tiny_model)


@pytest.fixture(scope="module")
def probe(ros_domain_module: int, tiny_model: Path) -> Iterator[Probe]:
    extrinsic = "[" + ",".join(str(v) for v in EXTRINSIC) + "]"
    with serving(
        ros_domain_module, "-p", f"model_path:={tiny_model}", "-p", f"camera_to_base:={extrinsic}"
    ) as probe:
        yield probe


@pytest.fixture
def raw_input(probe: Probe) -> Probe:
    """The node on raw input, as started."""
    assert all(r.successful for r in probe.set(input_transport="raw", global_frame_id="map", max_rate_hz=0.0))
    wait_until(lambda: probe.raw.get_subscription_count() > 0, what="the raw subscription")
    return probe


def test_poses_carry_stamps_map_frame_and_model_output_with_extrinsic(raw_input, localizer, tiny_model):
    probe = raw_input
    for seed in range(3):
        rgb = scene(seed)
        pose = probe.pose_for(image_msg(rgb))
        assert pose.header.frame_id == "map"
        key = key_of(pose)
        assert_pose(pose, expected_matrix(localizer, rgb, EXTRINSIC))
        wait_until(lambda key=key: key in probe.covs and key in probe.markers, what="covariance and marker")
        cov = np.asarray(probe.covs[key].pose.covariance).reshape(6, 6)
        # The untrained model has no validation statistics, so the documented fallback applies.
        np.testing.assert_allclose(cov, np.diag(FALLBACK_COVARIANCE_DIAGONAL))
        assert probe.covs[key].header.frame_id == "map"
        np.testing.assert_allclose(message_matrix(probe.covs[key].pose), message_matrix(pose))
        pred = localizer.predict(rgb)
        marker = probe.markers[key]
        assert marker.type == Marker.CUBE
        assert marker.id == int(pred.grid_index[0])
        assert marker.header.frame_id == "map"
        center = [marker.pose.position.x, marker.pose.position.y, marker.pose.position.z]
        np.testing.assert_allclose(center, pred.grid_center[0], atol=1e-6)
        size = GridSpec.from_dict(localizer.metadata["grid"]).cell_size
        np.testing.assert_allclose([marker.scale.x, marker.scale.y, marker.scale.z], size)
        wait_until(lambda pred=pred: int(pred.grid_index[0]) in probe.indices, what="grid index")


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_every_encoding_gives_the_pose_of_the_converted_image(raw_input, localizer, encoding):
    rgb = scene(10)
    if encoding in ("mono8", "8UC1", "mono16"):
        rgb = np.repeat(rgb[..., :1], 3, axis=2)  # gray images convert exactly
    msg = image_msg(rgb, encoding, pad=5)
    converted = image_to_rgb(msg.encoding, msg.height, msg.width, msg.step, 0, msg.data)
    if not encoding.startswith("bayer_"):
        np.testing.assert_array_equal(converted, rgb)  # so the pose is the rgb8 image's
    assert_pose(raw_input.pose_for(msg), expected_matrix(localizer, converted, EXTRINSIC))


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_input(probe, localizer, fmt):
    assert probe.set(input_transport="compressed")[0].successful
    wait_until(lambda: probe.compressed.get_subscription_count() > 0, what="the compressed subscription")
    rgb = scene(20)
    msg = compressed_msg(rgb, fmt)
    decoded = compressed_to_rgb(msg.format, msg.data)
    if fmt == "png":
        np.testing.assert_array_equal(decoded, rgb)
    assert_pose(probe.pose_for(msg), expected_matrix(localizer, decoded, EXTRINSIC))
    assert probe.set(input_transport="raw")[0].successful


def bad_raw_messages() -> list[tuple[Image, str]]:
    good = image_msg(scene(30))
    short = image_msg(scene(30))
    short.data = bytes(short.data)[:-10]
    narrow = image_msg(scene(30))
    narrow.step = 10
    unknown = image_msg(scene(30))
    unknown.encoding = "yuv422"
    empty = Image(encoding="rgb8", height=0, width=0, step=0)
    assert good.data
    return [
        (short, "does not fit height"),
        (narrow, "step 10 is smaller than width"),
        (unknown, "unsupported encoding 'yuv422'"),
        (empty, "is empty"),
    ]


def test_bad_messages_are_counted_and_later_frames_served(raw_input, localizer):
    probe = raw_input
    rejected = int(probe.latest()["rejected"])
    for msg, problem in bad_raw_messages():
        probe.send(msg)
        report = probe.diag(lambda d, n=rejected: int(d["rejected"]) > n, f"rejecting {problem}")
        assert problem in report["last_error"]
        rejected = int(report["rejected"])
    rgb = scene(31)
    assert_pose(probe.pose_for(image_msg(rgb)), expected_matrix(localizer, rgb, EXTRINSIC))
    assert probe.proc.returncode is None


def test_corrupt_compressed_data_is_rejected(probe, localizer):
    assert probe.set(input_transport="compressed")[0].successful
    wait_until(lambda: probe.compressed.get_subscription_count() > 0, what="the compressed subscription")
    before = int(probe.latest()["rejected"])
    bad = CompressedImage(format="jpeg")
    bad.data = b"\xff\xd8 definitely not a jpeg"
    probe.send(bad)
    report = probe.diag(lambda d: int(d["rejected"]) > before, "rejecting corrupt jpeg")
    assert "could not decode" in report["last_error"]
    rgb = scene(32)
    msg = compressed_msg(rgb, "png")
    assert_pose(probe.pose_for(msg), expected_matrix(localizer, rgb, EXTRINSIC))
    assert probe.set(input_transport="raw")[0].successful


def test_accepted_parameters_apply_live(raw_input):
    probe = raw_input
    results = probe.set(global_frame_id="world", pose_covariance_diagonal=[0.5, 0.5, 0.5, 0.1, 0.1, 0.2])
    assert all(r.successful for r in results)
    pose = probe.pose_for(image_msg(scene(40)))
    assert pose.header.frame_id == "world"
    key = key_of(pose)
    wait_until(lambda: key in probe.covs, what="covariance")
    variances = np.diag(np.reshape(probe.covs[key].pose.covariance, (6, 6)))
    np.testing.assert_allclose(variances, [0.5, 0.5, 0.5, 0.1, 0.1, 0.2])
    assert probe.set(pose_covariance_diagonal=[0.0] * 6)[0].successful  # back to the model's statistics
    key = key_of(probe.pose_for(image_msg(scene(42))))
    wait_until(lambda: key in probe.covs, what="covariance")
    variances = np.diag(np.reshape(probe.covs[key].pose.covariance, (6, 6)))
    np.testing.assert_allclose(variances, FALLBACK_COVARIANCE_DIAGONAL)
    assert probe.set(publish_grid=False)[0].successful
    pose = probe.pose_for(image_msg(scene(41)))
    time.sleep(0.5)
    assert key_of(pose) not in probe.markers
    assert all(r.successful for r in probe.set(global_frame_id="map", publish_grid=True))


@pytest.mark.parametrize(
    ("name", "value", "reason"),
    [
        ("device", "gpu", "not one of cpu, cuda, auto"),
        ("input_transport", "theora", "not one of raw, compressed"),
        ("image_qos", "best", "not one of sensor_data"),
        ("camera_to_base", [0.0, 0.0, 0.0], "needs 7 finite numbers"),
        ("camera_to_base", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "zero norm"),
        ("pose_covariance_diagonal", [1.0, 1.0, 1.0, 1.0, 1.0, -1.0], "must all be > 0"),
        ("pose_covariance_diagonal", "123456", "Wrong parameter type"),
        ("pose_covariance_diagonal", [1.0, 2.0], "needs 6 finite numbers"),
        ("pose_covariance_diagonal", None, "cannot be undeclared"),
        ("max_image_pixels", 0, "out of range"),
        ("max_jump_m", float("nan"), "out of range"),
        ("num_threads", 999, "out of range"),
        ("max_rate_hz", -1.0, "out of range"),
        ("global_frame_id", "", "must be a non-empty string"),
        ("autostart", False, "read-only"),
    ],
)
def test_bad_parameters_are_rejected_with_a_reason(raw_input, name, value, reason):
    probe = raw_input
    old = probe.get(name)
    result = probe.set(**{name: value})[0]
    assert not result.successful
    assert reason in result.reason
    assert probe.get(name) == old


def test_model_swap_succeeds_and_a_bad_one_keeps_the_old_model(
    raw_input, localizer, tiny_model, other_model, *, damaged_models, tmp_path
):
    probe = raw_input
    rgb = scene(50)
    other = Localizer(other_model)
    assert not np.allclose(other.predict(rgb).position, localizer.predict(rgb).position)
    try:
        result = probe.set(model_path=str(other_model))[0]
        assert result.successful, result.reason
        assert_pose(probe.pose_for(image_msg(rgb)), expected_matrix(other, rgb, EXTRINSIC))
        assert probe.diag()["model_sha256"] == file_sha256(other_model)

        corrupt = tmp_path / "corrupt.pt"
        corrupt.write_bytes(other_model.read_bytes()[:5000])
        for bad in (corrupt, tmp_path / "missing.pt", *damaged_models.values()):
            result = probe.set(model_path=str(bad))[0]
            assert not result.successful
            assert "model not swapped" in result.reason
            assert str(bad) in result.reason
            assert probe.get("model_path") == str(other_model)
            assert_pose(probe.pose_for(image_msg(rgb)), expected_matrix(other, rgb, EXTRINSIC))
    finally:
        assert probe.set(model_path=str(tiny_model))[0].successful
    assert probe.diag()["model_sha256"] == file_sha256(tiny_model)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def flood(probe: Probe, seconds: float, hz: float = 100.0) -> None:
    msgs = [image_msg(scene(60 + k, 240, 320)) for k in range(4)]
    start = time.monotonic()
    for k in range(int(seconds * hz)):
        time.sleep(max(0.0, start + k / hz - time.monotonic()))
        probe.send(msgs[k % len(msgs)])


def test_flood_of_100_hz_is_served_by_dropping(raw_input):
    probe = raw_input
    pid = probe.proc.pid
    flood(probe, 1.0)  # warm up allocations before the memory baseline
    rss_start = rss_kb(pid)
    first = len(probe.diagnostics)
    flood(probe, 4.5)
    # Reports whose one-second window lay inside the flood.
    uncapped = probe.diagnostics[first + 1 :]
    assert probe.set(max_rate_hz=10.0)[0].successful
    first = len(probe.diagnostics)
    flood(probe, 4.5)
    capped = probe.diagnostics[first + 1 :]
    rss_end = rss_kb(pid)
    assert probe.set(max_rate_hz=0.0)[0].successful
    assert probe.proc.returncode is None

    assert rss_end - rss_start < 60_000, f"RSS grew from {rss_start} kB to {rss_end} kB"
    assert len(uncapped) >= 2
    assert len(capped) >= 2
    # Uncapped, the one worker is busy nearly all the time: output rate x latency is about 1.
    busy = [float(d["output_rate_hz"]) * float(d["latency_mean_ms"]) / 1000.0 for d in uncapped]
    assert 0.2 < float(np.median(busy)) < 1.15, busy
    # Capped at 10 Hz, it serves at most that and drops the rest.
    rates = [float(d["output_rate_hz"]) for d in capped]
    assert 0.0 < float(np.median(rates)) <= 11.0, rates
    assert int(capped[-1]["dropped"]) > int(capped[0]["dropped"])
    # Every frame was served, dropped or rejected once the node has caught up.
    idle = probe.diag(lambda d: float(d["input_rate_hz"]) == 0.0, "an idle report")
    handled = int(idle["served"]) + int(idle["dropped"]) + int(idle["rejected"]) + int(idle["failed"])
    assert int(idle["received"]) == handled


def test_start_up_failures_end_in_one_line_and_a_non_zero_exit(
    ros_domain, tiny_model, damaged_models, tmp_path
):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip file")
    cases = [
        ([f"model_path:={tmp_path / 'missing.pt'}"], [str(tmp_path / "missing.pt"), "no such model file"]),
        ([f"model_path:={corrupt}"], [str(corrupt), "corrupt"]),
        ([f"model_path:={tiny_model}", "device:=gpu"], ["device 'gpu' is not one of cpu, cuda, auto"]),
        ([f"model_path:={damaged_models['flipped']}"], ["flipped.pt", "do not match the sha256"]),
        ([f"model_path:={damaged_models['nan']}"], ["nan.pt", "non-finite pose"]),
        ([f"model_path:={damaged_models['linear']}"], ["linear.pt", "not a NeuroLoc module"]),
    ]
    # Started together: each process spends most of its life importing torch.
    procs = [start_node(*(a for value in values for a in ("-p", value))) for values, _ in cases]
    for proc, (_, expected) in zip(procs, cases, strict=True):
        proc.wait(120)
        output = proc.output()
        assert proc.returncode != 0
        lines = [line for line in output.splitlines() if line.strip()]
        assert len(lines) == 1, output
        assert all(text in lines[0] for text in expected), lines[0]


def test_without_autostart_a_lifecycle_manager_drives_it(ros_domain, tiny_model, localizer, tmp_path):
    missing = tmp_path / "later.pt"
    proc = start_node("-p", f"model_path:={missing}", "-p", "autostart:=false")
    probe = Probe(ros_domain)
    try:
        assert probe.diag()["state"] == "unconfigured"
        # A failed configure leaves the node up and unconfigured, reporting why.
        assert not probe.transition(Transition.TRANSITION_CONFIGURE)
        report = probe.diag()
        assert report["state"] == "unconfigured"
        assert "no such model file" in report["last_error"]
        assert proc.returncode is None

        assert probe.set(model_path=str(tiny_model))[0].successful
        assert probe.transition(Transition.TRANSITION_CONFIGURE)
        assert probe.diag()["state"] == "inactive"
        assert probe.transition(Transition.TRANSITION_ACTIVATE)
        probe.wait_active()
        rgb = scene(70)
        assert_pose(probe.pose_for(image_msg(rgb)), expected_matrix(localizer, rgb, [0, 0, 0, 0, 0, 0, 1]))
        assert probe.transition(Transition.TRANSITION_DEACTIVATE)
        wait_until(lambda: probe.raw.get_subscription_count() == 0, what="the node to unsubscribe")
    finally:
        probe.close()
        output = stop_node(proc)
    assert proc.returncode == 0, output
    assert "Traceback" not in output


@pytest.fixture(scope="module")
def calibrated_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model file with an uncertainty calibration (random weights, arbitrary coefficients)."""
    import torch

    from neuroloc_ros.checkpoint import Checkpoint, PoseStats
    from neuroloc_ros.model import ModelConfig, build_model
    from neuroloc_ros.modelfile.build import export_checkpoint, untrained_grid

    cfg = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=64)
    torch.manual_seed(2)
    ckpt = Checkpoint(
        model_config=cfg.to_dict(),
        state_dict=build_model(cfg).state_dict(),
        pose_stats=PoseStats((1.0, 2.0, 0.5), (2.0, 2.0, 0.5)),
        grid=untrained_grid().to_dict(),
        uncertainty={"coefficients": [30.0, 0.05, 30.0, 0.02], "tau": [0.2, 0.05]},
    )
    return export_checkpoint(ckpt, tmp_path_factory.mktemp("calibrated") / "calibrated.pt")


def test_a_calibrated_model_publishes_each_frames_own_covariance(raw_input, tiny_model, calibrated_model):
    probe = raw_input
    calibrated = Localizer(calibrated_model)
    try:
        # The published covariance, not the gate, is under test (min_confidence would hold some back).
        assert all(r.successful for r in probe.set(model_path=str(calibrated_model), min_confidence=0.0))
        published = []
        for seed in (60, 61):
            rgb = scene(seed)
            key = key_of(probe.pose_for(image_msg(rgb)))
            wait_until(lambda key=key: key in probe.covs, what="covariance")
            cov = np.reshape(probe.covs[key].pose.covariance, (6, 6))
            own = calibrated.predict(rgb).covariance[0]
            # The rotation block is the model's; the position block gains the lever arm of
            # camera_to_base (test_node_logic checks that part against sampling).
            np.testing.assert_allclose(cov[3:, 3:], own[3:, 3:], rtol=1e-6)
            assert np.all(np.linalg.eigvalsh(cov) > 0)
            published.append(cov)
        assert not np.allclose(published[0], published[1])  # per frame, not one constant
    finally:
        assert probe.set(model_path=str(tiny_model))[0].successful


def test_one_remap_of_image_moves_the_compressed_topic_too(ros_domain, tiny_model, localizer):
    proc = start_node(
        "-p", f"model_path:={tiny_model}", "-p", "input_transport:=compressed", "-r", "image:=/cam/front"
    )  # fmt: skip
    probe = Probe(ros_domain)
    try:
        probe.diag(lambda d: d["state"] == "active", "the node to be active")
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        moved = probe.node.create_publisher(CompressedImage, "/cam/front/compressed", reliable)
        wait_until(lambda: moved.get_subscription_count() > 0, what="the remapped compressed subscription")
        assert probe.compressed.get_subscription_count() == 0  # nothing listens on image/compressed
        probe.compressed = moved
        rgb = scene(70)
        msg = compressed_msg(rgb, "png")
        assert_pose(probe.pose_for(msg), expected_matrix(localizer, rgb, [0.0] * 6 + [1.0]))
    finally:
        probe.close()
        stop_node(proc)
