"""The camera contract: the training camera in the model file, camera_info checked and adapted to it."""

import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_probe import Probe, image_msg, start_node, stop_node, wait_until
from sensor_msgs.msg import CameraInfo

from msg_adapters.camera import CameraInfoError, PinholeCamera, camera_difference, warp_to_camera
from msg_adapters.pose import rotation_error_deg
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.node.camera import CameraContract
from neuroloc_ros.synth.generate import SynthConfig, plan
from neuroloc_ros.synth.render import Renderer

ROOT = Path(__file__).resolve().parents[1]
DEMO_MODEL = ROOT / "models" / "demo.pt"
# The demo scene (bags/README.md): its test sequence is the demo bag.
DEMO_SCENE = SynthConfig(seed=5, frames=150, width=160, height=120, train_sequences=4)
# Another camera: shorter focal lengths (a wider view), the principal point off-centre, another size.
LIVE = PinholeCamera(120.0, 118.0, 88.0, 58.0, 184, 128)


def test_a_pure_resolution_change_is_no_difference_and_another_lens_is():
    train = PinholeCamera(585.0, 585.0, 320.0, 240.0, 640, 480)
    half = PinholeCamera(292.5, 292.5, 160.0, 120.0, 320, 240)
    assert camera_difference(half, train) == pytest.approx(0.0, abs=1e-12)
    assert camera_difference(PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480), train) > 0.05
    shifted = PinholeCamera(585.0, 585.0, 330.0, 240.0, 640, 480)
    assert camera_difference(shifted, train) == pytest.approx(10 / 640)


@pytest.mark.parametrize(
    ("k", "size", "message"),
    [
        ([0.0, 0, 80, 0, 146, 60, 0, 0, 1], (160, 120), "focal lengths must be > 0"),
        ([math.nan, 0, 80, 0, 146, 60, 0, 0, 1], (160, 120), "not finite"),
        ([146.0, 0, 80, 0, 146, 60, 0, 0], (160, 120), "not 9"),
        ([146.0, 0, 80, 0, 146, 60, 0, 0, 1], (0, 120), "empty"),
        ([146.0, 0, 1e6, 0, 146, 60, 0, 0, 1], (160, 120), "principal point (1e+06, 60) lies outside"),
        ([146.0, 0, 80, 0, 146, -1e5, 0, 0, 1], (160, 120), "principal point (80, -100000) lies outside"),
        ([1e-300, 0, 80, 0, 1e-300, 60, 0, 0, 1], (160, 120), "fx 1e-300, fy 1e-300 are outside"),
        ([146.0, 0, 80, 0, 1e5, 60, 0, 0, 1], (160, 120), "are outside [8, 16000] px"),
    ],
)
def test_unusable_camera_info_is_refused_with_the_reason(k, size, message):
    with pytest.raises(CameraInfoError, match=re.escape(message)):
        PinholeCamera.from_k(k, *size)
    contract = CameraContract()
    assert message in contract.update(SimpleNamespace(k=k, width=size[0], height=size[1]))


def test_camera_info_whose_warp_moves_the_corners_beyond_the_image_is_ignored():
    training = PinholeCamera(146.25, 146.25, 80.0, 60.0, 160, 120)
    contract = CameraContract()
    assert contract.update(camera_info(LIVE), training) == ""
    wide = camera_info(PinholeCamera(20.0, 20.0, 92.0, 64.0, 184, 128))  # a usable camera, far from training
    problem = contract.update(wide, training)
    assert "would move the image's corners by 450% of its width, beyond the image" in problem
    rgb = np.zeros((LIVE.height, LIVE.width, 3), np.uint8)
    _, verdict = contract.apply(rgb, training, adapt=True, tolerance=0.01)
    assert verdict.status.startswith("adapted")  # LIVE is kept


def test_the_demo_model_records_its_training_camera():
    assert Localizer(DEMO_MODEL).camera == PinholeCamera(146.25, 146.25, 80.0, 60.0, 160, 120)


def test_adapting_another_cameras_view_gives_the_training_cameras_pose():
    """Rendered at the same poses of the demo test path: the training camera and another lens."""
    localizer = Localizer(DEMO_MODEL)
    scene = plan(DEMO_SCENE)
    other = Renderer(scene.scene, LIVE.matrix(), LIVE.width, LIVE.height)
    positions, rotations = scene.paths[-1]
    light = scene.lighting[-1]
    frames = range(0, len(positions), 15)
    seen = np.stack([scene.renderer.render(rotations[i], positions[i], light) for i in frames])
    live = [other.render(rotations[i], positions[i], light) for i in frames]
    contract = CameraContract()
    assert contract.update(camera_info(LIVE)) == ""
    adapted = []
    for rgb in live:
        image, verdict = contract.apply(rgb, localizer.camera, adapt=True, tolerance=0.01)
        assert verdict.status.startswith("adapted")
        adapted.append(image)
    reference = localizer.predict(seen)

    def offsets(images: np.ndarray) -> tuple[float, float]:
        pred = localizer.predict(images)
        metres = np.linalg.norm(pred.position - reference.position, axis=1)
        degrees = rotation_error_deg(pred.orientation_wxyz, reference.orientation_wxyz)
        return float(np.median(metres)), float(np.median(degrees))

    adapted_m, adapted_deg = offsets(np.stack(adapted))
    raw_m, raw_deg = offsets(np.stack(live))
    assert adapted_m < 0.04
    assert adapted_deg < 1.5
    assert raw_m > 3 * adapted_m
    assert raw_deg > 3 * adapted_deg


def camera_info(camera: PinholeCamera) -> CameraInfo:
    return CameraInfo(width=camera.width, height=camera.height, k=camera.matrix().ravel().tolist())


def test_the_node_adapts_to_camera_info_counts_bad_ones_and_reports_a_mismatch(ros_domain):
    # The model's camera contract, without the site map (random images would fall back and be gated).
    proc = start_node(
        "-p", f"model_path:={DEMO_MODEL}", "-p", "image_qos:=reliable", "-p", "map_path:=none"
    )  # fmt: skip
    probe = Probe(ros_domain)
    localizer = Localizer(DEMO_MODEL)
    info = probe.node.create_publisher(
        CameraInfo, "camera_info", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    )
    try:
        probe.wait_active()
        wait_until(lambda: info.get_subscription_count() > 0, what="the camera_info subscription")
        rgb = np.random.default_rng(0).integers(0, 256, (LIVE.height, LIVE.width, 3), dtype=np.uint8)
        info.publish(camera_info(LIVE))
        pose = probe.pose_for(image_msg(rgb))
        expected = localizer.predict(warp_to_camera(rgb, LIVE, localizer.camera)).position[0]
        p = pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], expected, atol=1e-3)
        assert (
            probe.diag(lambda d: "adapted" in d["camera"], "the adapted status")["level"]
            == DiagnosticStatus.OK
        )

        for bad in (
            CameraInfo(width=LIVE.width, height=LIVE.height, k=[0.0] * 9),
            camera_info(LIVE._replace(width=640, height=480)),
            camera_info(LIVE._replace(cx=1e6)),  # issue 19: absurd intrinsics, each counted and ignored
            camera_info(LIVE._replace(fx=1e-300, fy=1e-300)),
            camera_info(LIVE._replace(cy=-1e5)),
            camera_info(LIVE._replace(fx=20.0, fy=20.0)),  # the warp would move the corners off the image
        ):
            count = int(probe.latest()["camera_info_rejected"])
            info.publish(bad)
            probe.diag(lambda d, c=count: int(d["camera_info_rejected"]) > c, "a rejected camera_info")
        probe.pose_for(image_msg(rgb))
        assert "adapted" in probe.diag()["camera"]  # the last good camera_info is kept

        assert probe.set(adapt_intrinsics=False)[0].successful
        probe.pose_for(image_msg(rgb))
        report = probe.diag(lambda d: d["level"] == DiagnosticStatus.ERROR, "the ERROR status")
        assert "adapt_intrinsics is false" in report["camera"]
    finally:
        probe.close()
        output = stop_node(proc)
    assert "Traceback" not in output
