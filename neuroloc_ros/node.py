"""The ROS 2 node `neuroloc_node`: camera images in, the robot's global pose out.

A managed (lifecycle) node named `neuroloc`. The image callback only stores the newest frame;
a worker thread converts it, runs the exported model and publishes, so the node keeps up with
any input rate by dropping frames, never by queueing them. Parameters: `neuroloc_ros.node_params`.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_system_default,
)
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header, Int32
from visualization_msgs.msg import Marker

from msg_adapters.image import ImageConversionError, compressed_to_rgb, image_to_rgb
from msg_adapters.pose import compose, wxyz_to_xyzw, xyzw_to_wxyz
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.inference import Localizer, Prediction
from neuroloc_ros.model.grid import GridSpec
from neuroloc_ros.node_params import (
    MODEL_PARAMETERS,
    SUBSCRIPTION_PARAMETERS,
    NodeSettings,
    ParameterSpec,
    covariance_diagonal,
    parameter_specs,
)
from neuroloc_ros.node_stats import NodeStats

NODE_NAME = "neuroloc"
WARN_THROTTLE_S = 5.0
MARKER_LIFETIME = Duration(seconds=2.0).to_msg()
IMAGE_QOS_PROFILES = {
    "sensor_data": QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
    "reliable": QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
    "system_default": qos_profile_system_default,
}
POSE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


@dataclass(frozen=True)
class ServingModel:
    """A loaded model and what the outputs need from its metadata."""

    localizer: Localizer
    path: str
    grid: GridSpec


class FrameSlot:
    """A one-frame mailbox: `put` replaces the waiting frame, `take` blocks for the next one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Any = None
        self.closed = False

    def put(self, msg: Any) -> bool:
        """Store `msg`; True when it replaced a frame nobody took."""
        with self._cond:
            replaced = self._frame is not None
            self._frame = msg
            self._cond.notify()
        return replaced

    def take(self, timeout: float) -> Any:
        """The newest frame, or None after `timeout` s or once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None or self.closed, timeout)
            frame, self._frame = self._frame, None
        return frame

    def close(self) -> None:
        """Wake and stop the taker."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()


@dataclass(frozen=True)
class OutputConstants:
    """What every published frame shares until the settings or the model change."""

    extrinsic_position: np.ndarray
    extrinsic_wxyz: np.ndarray
    covariance: list[float]
    cell_size: tuple[float, float, float]


def output_constants(settings: NodeSettings, model: ServingModel) -> OutputConstants:
    """The extrinsic, covariance matrix and grid cell size for these settings and this model."""
    ext = np.asarray(settings.camera_to_base, dtype=np.float64)
    return OutputConstants(
        extrinsic_position=ext[:3],
        extrinsic_wxyz=xyzw_to_wxyz(ext[3:]),
        covariance=np.diag(covariance_diagonal(settings, model.localizer.metadata)).ravel().tolist(),
        cell_size=tuple(float(v) for v in model.grid.cell_size),
    )


def frame_covariance(settings: NodeSettings, prediction: Prediction, constant: list[float]) -> list[float]:
    """The frame's 6 x 6 covariance, row-major.

    The model's per-frame one when it has it and `pose_covariance_diagonal` is not set, else the
    constant (the parameter, or the validation RMS errors squared).
    """
    if settings.pose_covariance_diagonal is not None or prediction.covariance is None:
        return constant
    return prediction.covariance[0].ravel().tolist()


def load_model(settings: NodeSettings) -> ServingModel:
    """Load settings.model_path on settings.device and run it once; NeuroLocError if it fails."""
    device = settings.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    localizer = Localizer(settings.model_path, device=device, num_threads=settings.num_threads or None)
    size = localizer.input_size
    localizer.set_online_memory(False)
    try:
        localizer.predict(np.zeros((size, size, 3), np.uint8))
    except Exception as exc:  # any failure of a test run means the file cannot serve
        raise NeuroLocError(f"{settings.model_path}: test inference failed ({exc})") from None
    localizer.set_online_memory(settings.online_memory)
    return ServingModel(localizer, settings.model_path, localizer.grid)


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The rclpy descriptor of one parameter: description, range, read-only flag."""
    desc = ParameterDescriptor(
        description=spec.description, read_only=spec.read_only, dynamic_typing=spec.dynamic_typing
    )
    if spec.value_range is not None:
        lo, hi = spec.value_range
        if isinstance(spec.default, int):
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return desc


class NeuroLocNode(LifecycleNode):
    """Lifecycle node: configure loads the model, activate subscribes and starts the worker."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in parameter_specs():
            self.declare_parameter(spec.name, spec.default, descriptor(spec))
        try:
            self.settings = NodeSettings.from_values(self._parameter_values())
        except ValueError as exc:
            raise NeuroLocError(f"parameters: {exc}") from None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.stats = NodeStats()
        self._model: ServingModel | None = None
        self._model_lock = threading.Lock()
        self._slot = FrameSlot()
        self._worker: threading.Thread | None = None
        self._subscription: Any = None
        self._outputs: dict[str, Any] = {}
        self._constants: tuple[NodeSettings, ServingModel, OutputConstants] | None = None
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._publish_diagnostics)

    # --- parameters ---------------------------------------------------------------------------

    def _parameter_values(self) -> dict[str, Any]:
        return {spec.name: self.get_parameter(spec.name).value for spec in parameter_specs()}

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate a change; apply it live (a new model is loaded and run before the swap)."""
        values = asdict(self.settings)
        values.update({p.name: p.value for p in params if p.name in values})
        try:
            new = NodeSettings.from_values(values)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        changed = {name for name in values if getattr(new, name) != getattr(self.settings, name)}
        if self._model is not None and changed & MODEL_PARAMETERS:
            try:
                model = load_model(new)
            except NeuroLocError as exc:
                self.get_logger().error(f"model not swapped, the old one keeps serving: {exc}")
                return SetParametersResult(successful=False, reason=f"model not swapped: {exc}")
            with self._model_lock:
                self._model = model
            self.get_logger().info(f"now serving {model.path} (sha256 {model.localizer.sha256[:12]})")
        elif self._model is not None and "online_memory" in changed:
            with self._model_lock:
                self._model.localizer.set_online_memory(new.online_memory)
        self.settings = new
        if self._subscription is not None and changed & SUBSCRIPTION_PARAMETERS:
            self._subscribe()
        return SetParametersResult(successful=True)

    # --- lifecycle ----------------------------------------------------------------------------

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and test-run the model, create the output publishers."""
        try:
            self._model = load_model(self.settings)
        except NeuroLocError as exc:
            self.get_logger().error(f"cannot load model: {exc}")
            self.stats.last_error = str(exc)
            return TransitionCallbackReturn.FAILURE
        self._outputs = {
            "pose": self.create_lifecycle_publisher(PoseStamped, "~/pose", POSE_QOS),
            "pose_cov": self.create_lifecycle_publisher(
                PoseWithCovarianceStamped, "~/pose_with_covariance", LATCHED_QOS
            ),
            "grid_cell": self.create_lifecycle_publisher(Marker, "~/grid_cell", POSE_QOS),
            "grid_index": self.create_lifecycle_publisher(Int32, "~/grid_index", POSE_QOS),
        }
        self.get_logger().info(f"configured: {self._model.path} (sha256 {self._model.localizer.sha256[:12]})")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the images and start the worker."""
        result = super().on_activate(state)
        self._slot = FrameSlot()
        self._worker = threading.Thread(target=self._work, args=(self._slot,), name="neuroloc-worker")
        self._worker.start()
        self._subscribe()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Unsubscribe and stop the worker."""
        self._stop_serving()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the publishers and the model."""
        for publisher in self._outputs.values():
            self.destroy_lifecycle_publisher(publisher)
        self._outputs, self._model = {}, None
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop serving."""
        self._stop_serving()
        return super().on_shutdown(state)

    def _stop_serving(self) -> None:
        if self._subscription is not None:
            self.destroy_subscription(self._subscription)
            self._subscription = None
        self._slot.close()
        if self._worker is not None:
            self._worker.join()
            self._worker = None

    # --- input --------------------------------------------------------------------------------

    def _subscribe(self) -> None:
        if self._subscription is not None:
            self.destroy_subscription(self._subscription)
        compressed = self.settings.input_transport == "compressed"
        # image_transport's convention: the compressed topic is <image>/compressed of the *resolved*
        # image name, so one remap (-r image:=/cam) moves both transports.
        image = self.resolve_topic_name("image")
        self._subscription = self.create_subscription(
            CompressedImage if compressed else Image,
            f"{image}/compressed" if compressed else image,
            self._on_image,
            IMAGE_QOS_PROFILES[self.settings.image_qos],
        )

    def _on_image(self, msg: Image | CompressedImage) -> None:
        self.stats.received(self._slot.put(msg))

    def _work(self, slot: FrameSlot) -> None:
        """Worker loop: newest frame -> RGB -> model -> outputs, at most max_rate_hz."""
        threads = 0
        while not slot.closed:
            msg = slot.take(timeout=0.5)
            if msg is None:
                continue
            started = time.monotonic()
            if self.settings.num_threads and self.settings.num_threads != threads:
                # torch's intra-op thread count is per calling thread: set it where inference runs.
                threads = self.settings.num_threads
                torch.set_num_threads(threads)
            try:
                self._serve(msg)
            except Exception as exc:  # a failed frame must never stop the worker
                self.stats.failed(first_line(exc))
                self.get_logger().warning(f"frame failed: {exc}", throttle_duration_sec=WARN_THROTTLE_S)
            rate = self.settings.max_rate_hz
            if rate > 0.0:
                time.sleep(max(0.0, started + 1.0 / rate - time.monotonic()))

    def _serve(self, msg: Image | CompressedImage) -> None:
        started = time.monotonic()
        try:
            if isinstance(msg, CompressedImage):
                rgb = compressed_to_rgb(msg.format, msg.data)
            else:
                rgb = image_to_rgb(msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data)
        except ImageConversionError as exc:
            self.stats.rejected(str(exc))
            self.get_logger().warning(f"rejected image: {exc}", throttle_duration_sec=WARN_THROTTLE_S)
            return
        with self._model_lock:
            model = self._model
            prediction = model.localizer.predict(rgb)
        self._publish(msg.header.stamp, prediction, model)
        self.stats.served(time.monotonic() - started)

    # --- output -------------------------------------------------------------------------------

    def _output_constants(self, model: ServingModel) -> OutputConstants:
        """OutputConstants, computed again only after a settings change or a model swap."""
        cached = self._constants
        if cached is None or cached[0] is not self.settings or cached[1] is not model:
            cached = (self.settings, model, output_constants(self.settings, model))
            self._constants = cached
        return cached[2]

    def _publish(self, stamp: Any, prediction: Prediction, model: ServingModel) -> None:
        s = self.settings
        const = self._output_constants(model)
        position, quat = compose(
            prediction.position[0],
            prediction.orientation_wxyz[0],
            const.extrinsic_position,
            const.extrinsic_wxyz,
        )
        header = Header(stamp=stamp, frame_id=s.global_frame_id)
        pose = PoseStamped(header=header)
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in position)
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in wxyz_to_xyzw(quat))
        self._outputs["pose"].publish(pose)
        with_cov = PoseWithCovarianceStamped(header=header)
        with_cov.pose.pose = pose.pose
        with_cov.pose.covariance = frame_covariance(s, prediction, const.covariance)
        self._outputs["pose_cov"].publish(with_cov)
        if not s.publish_grid:
            return
        index = int(prediction.grid_index[0])
        marker = Marker(header=header, ns="neuroloc_grid", id=index, type=Marker.CUBE, action=Marker.ADD)
        cx, cy, cz = (float(v) for v in prediction.grid_center[0])
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = cx, cy, cz
        marker.pose.orientation.w = 1.0
        marker.scale.x, marker.scale.y, marker.scale.z = const.cell_size
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.1, 0.8, 0.3, 0.4
        marker.lifetime = MARKER_LIFETIME
        self._outputs["grid_cell"].publish(marker)
        self._outputs["grid_index"].publish(Int32(data=index))

    def _publish_diagnostics(self) -> None:
        snap = self.stats.snapshot()
        model = self._model
        status = DiagnosticStatus(
            name=f"{self.get_name()}: localizer", hardware_id=self.get_fully_qualified_name()
        )
        state = self._state_machine.current_state[1]  # (id, label); rclpy has no public getter
        if model is None:
            status.level, status.message = DiagnosticStatus.ERROR, f"no model loaded ({state})"
        elif state != "active":
            status.level, status.message = DiagnosticStatus.WARN, state
        else:
            status.level, status.message = DiagnosticStatus.OK, f"serving at {snap.output_rate_hz:.1f} Hz"
        values = {
            "state": state,
            "input_rate_hz": f"{snap.input_rate_hz:.2f}",
            "output_rate_hz": f"{snap.output_rate_hz:.2f}",
            "received": snap.received,
            "served": snap.served,
            "dropped": snap.dropped,
            "rejected": snap.rejected,
            "failed": snap.failed,
            "latency_mean_ms": f"{snap.latency_mean_ms:.2f}",
            "latency_max_ms": f"{snap.latency_max_ms:.2f}",
            "model_path": model.path if model else self.settings.model_path,
            "model_sha256": model.localizer.sha256 if model else "",
            "last_error": snap.last_error,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)


def main(argv: list[str] | None = None) -> int:
    """Entry point of `neuroloc_node`: exit 0 on shutdown, 1 when start-up fails (one error line)."""
    rclpy.init(args=argv if argv is not None else sys.argv)
    node = None
    code = 0
    try:
        node = NeuroLocNode()
        if node.settings.autostart:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                return 1
            node.trigger_activate()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (NeuroLocError, ParameterException) as exc:
        print(f"neuroloc_node: error: {exc}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node._stop_serving()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
