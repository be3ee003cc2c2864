"""The test side of a neuroloc_node process: start/stop it, publish images, watch its outputs."""

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Int32
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from msg_adapters.image import rgb_to_compressed, rgb_to_image
from msg_adapters.pose import quat_to_matrix, xyzw_to_wxyz
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.ros_client import NodeProcess, RosClient, node_command

EXTRINSIC = [0.1, -0.2, 0.3, 0.0, 0.0, 0.38268343, 0.92387953]  # 45 deg about z
TIMEOUT = 30.0


def key_of(msg: object) -> tuple[int, int]:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def wait_until(predicate: Callable[[], bool], timeout: float = TIMEOUT, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


# Random test images give poses that jump around: these tests switch gating off (test_gating.py has it on).
NO_GATING = ("-p", "max_jump_m:=0.0", "-p", "max_jump_deg:=0.0")


def start_node(*args: str) -> NodeProcess:
    """neuroloc_node with these ROS arguments (`-p name:=value`, `-r`, `--params-file`), gating off."""
    return NodeProcess(node_command({}, extra=[*NO_GATING, *args]))


def stop_node(proc: NodeProcess) -> str:
    """Stop it (SIGINT, then SIGKILL); everything it printed."""
    proc.stop()
    return proc.output()


class Probe(RosClient):
    """The test side: image publishers, output subscribers, parameter and lifecycle clients."""

    def __init__(self, domain: int) -> None:
        super().__init__("neuroloc_probe", domain)
        self.lock = threading.Lock()
        self.poses: dict[tuple[int, int], PoseStamped] = {}
        self.covs: dict[tuple[int, int], PoseWithCovarianceStamped] = {}
        self.markers: dict[tuple[int, int], Marker] = {}
        self.indices: list[int] = []
        self.rejected: dict[tuple[int, int], PoseStamped] = {}
        self.diagnostics: list[dict[str, str]] = []
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.raw = self.node.create_publisher(Image, "image", reliable)
        self.compressed = self.node.create_publisher(CompressedImage, "image/compressed", reliable)
        sub = self.node.create_subscription
        sub(PoseStamped, "/neuroloc/pose", self._keep(self.poses), reliable)
        sub(PoseWithCovarianceStamped, "/neuroloc/pose_with_covariance", self._keep(self.covs), latched)
        sub(Marker, "/neuroloc/grid_cell", self._keep(self.markers), reliable)
        sub(Int32, "/neuroloc/grid_index", lambda m: self.indices.append(m.data), reliable)
        sub(PoseStamped, "/neuroloc/pose_rejected", self._keep(self.rejected), reliable)
        sub(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.next_stamp = 1

    def _keep(self, store: dict) -> Callable:
        def keep(msg: object) -> None:
            with self.lock:
                store[key_of(msg)] = msg

        return keep

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == "neuroloc: localizer":
                self.diagnostics.append({kv.key: kv.value for kv in status.values} | {"level": status.level})

    def diag(self, predicate: Callable[[dict], bool] = lambda d: True, what: str = "diagnostics") -> dict:
        """The first diagnostics report from now on that satisfies `predicate`."""
        start = len(self.diagnostics)
        found: list[dict] = []

        def check() -> bool:
            found[:] = [d for d in self.diagnostics[start:] if predicate(d)]
            return bool(found)

        wait_until(check, what=what)
        return found[0]

    def latest(self) -> dict:
        """The newest diagnostics report already received."""
        wait_until(lambda: bool(self.diagnostics), what="diagnostics")
        return self.diagnostics[-1]

    def wait_active(self) -> None:
        self.diag(lambda d: d["state"] == "active", "the node to be active")
        wait_until(lambda: self.raw.get_subscription_count() > 0, what="the node's image subscription")
        wait_until(lambda: self.node.count_publishers("/neuroloc/pose") > 0, what="the pose publisher")

    def set(self, **values: object) -> list:
        return self.set_parameters(timeout=TIMEOUT, **values)

    def get(self, name: str) -> object:
        return self.get_parameter(name, timeout=TIMEOUT)

    def transition(self, transition_id: int = 0, label: str = "") -> bool:
        request = ChangeState.Request(transition=Transition(id=transition_id, label=label))
        return self.call(ChangeState, "/neuroloc/change_state", request, TIMEOUT).success

    def relocalize(self) -> Trigger.Response:
        return self.call(Trigger, "/neuroloc/relocalize", Trigger.Request(), 2 * TIMEOUT)

    def stamp(self) -> tuple[int, int]:
        self.next_stamp += 1
        return self.next_stamp, 1000 * self.next_stamp

    def send(self, msg: Image | CompressedImage) -> tuple[int, int]:
        key = self.stamp()
        msg.header.stamp.sec, msg.header.stamp.nanosec = key
        msg.header.frame_id = "camera"
        (self.compressed if isinstance(msg, CompressedImage) else self.raw).publish(msg)
        return key

    def gated_for(self, msg: Image | CompressedImage) -> bool:
        """Publish `msg` until its pose arrives on ~/pose (False) or ~/pose_rejected (True)."""
        key = self.send(msg)
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            try:
                wait_until(lambda: key in self.poses or key in self.rejected, timeout=1.0)
                return key in self.rejected
            except AssertionError:
                (self.compressed if isinstance(msg, CompressedImage) else self.raw).publish(msg)
        raise AssertionError(f"no pose for the image stamped {key}")

    def pose_for(self, msg: Image | CompressedImage) -> PoseStamped:
        """Publish `msg` (again every second: the node's QoS is best effort) until its pose arrives."""
        key = self.send(msg)
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            try:
                wait_until(lambda: key in self.poses, timeout=1.0)
                return self.poses[key]
            except AssertionError:
                (self.compressed if isinstance(msg, CompressedImage) else self.raw).publish(msg)
        raise AssertionError(f"no pose for the image stamped {key}")


def image_msg(rgb: np.ndarray, encoding: str = "rgb8", pad: int = 0) -> Image:
    step, data = rgb_to_image(rgb, encoding)
    if pad:
        rows = np.frombuffer(data, np.uint8).reshape(rgb.shape[0], step)
        data = np.concatenate([rows, np.full((rgb.shape[0], pad), 7, np.uint8)], axis=1).tobytes()
    msg = Image(encoding=encoding, height=rgb.shape[0], width=rgb.shape[1], step=step + pad)
    msg.data = data
    return msg


def compressed_msg(rgb: np.ndarray, fmt: str) -> CompressedImage:
    msg = CompressedImage()
    msg.format, msg.data = rgb_to_compressed(rgb, fmt)
    return msg


def scene(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def pose_matrix(position: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quat_wxyz)
    m[:3, 3] = position
    return m


def message_matrix(pose: PoseStamped) -> np.ndarray:
    p, o = pose.pose.position, pose.pose.orientation
    return pose_matrix(np.array([p.x, p.y, p.z]), xyzw_to_wxyz([o.x, o.y, o.z, o.w]))


def expected_matrix(localizer: Localizer, rgb: np.ndarray, extrinsic: list[float]) -> np.ndarray:
    """world<-camera from the model, times camera<-base from the extrinsic, as 4 x 4 matrices."""
    pred = localizer.predict(rgb)
    ext = np.asarray(extrinsic)
    return pose_matrix(pred.position[0], pred.orientation_wxyz[0]) @ pose_matrix(
        ext[:3], xyzw_to_wxyz(ext[3:])
    )


def assert_pose(pose: PoseStamped, expected: np.ndarray) -> None:
    np.testing.assert_allclose(message_matrix(pose), expected, atol=2e-4)


@contextmanager
def serving(domain: int, *args: str) -> Iterator[Probe]:
    """A node started with these ROS arguments, active, and a probe of it (`probe.proc`)."""
    proc = start_node(*args)
    probe = Probe(domain)
    probe.proc = proc
    try:
        probe.wait_active()
        yield probe
    finally:
        probe.close()
        print(stop_node(proc))
