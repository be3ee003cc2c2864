"""The ROS 2 node `neuroloc_node`: camera images in, the robot's global pose out.

A managed (lifecycle) node named `neuroloc`. The image callback only stores the newest frame;
a worker thread converts it, runs the exported model, gates it and publishes, so the node keeps up
with any input rate by dropping frames, never by queueing them. The pieces live beside this file:
parameters (`params`), the model (`serving`), messages (`messages`), gating (`gating`),
relocalization (`relocalize`), counters (`stats`) and the frame hand-over (`slot`).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import asdict
from typing import Any

import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from lifecycle_msgs.srv import ChangeState
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_system_default
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header, Int32
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from msg_adapters.image import ImageConversionError, message_to_rgb
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.localizer import Prediction
from neuroloc_ros.node import heap, messages
from neuroloc_ros.node.camera import CameraContract, CameraVerdict
from neuroloc_ros.node.gating import Gate
from neuroloc_ros.node.params import (
    MODEL_PARAMETERS,
    REFINE_PARAMETERS,
    SUBSCRIPTION_PARAMETERS,
    NodeSettings,
    ParameterSpec,
    covariance_diagonal,
    parameter_specs,
)
from neuroloc_ros.node.relocalize import FrameCollector, Relocalization, average_poses, spread_problem
from neuroloc_ros.node.serving import ServingModel, load_model
from neuroloc_ros.node.slot import FrameSlot
from neuroloc_ros.node.stats import NodeStats

__all__ = ["NeuroLocNode", "serve"]

NODE_NAME = "neuroloc"
WARN_THROTTLE_S = 5.0
SHUTDOWN_GRACE_S = 2.0
WORKER_RESTART_S = 0.2
IMAGE_QOS_PROFILES = {
    "sensor_data": QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
    "reliable": QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
    "system_default": qos_profile_system_default,
}
POSE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
RELOCALIZE_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
CAMERA_INFO_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The rclpy descriptor of one parameter: description, range, read-only flag (static type)."""
    desc = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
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
        specs = parameter_specs()
        for spec in specs:
            self.declare_parameter(spec.name, spec.default, descriptor(spec))
        unknown = sorted(set(self._parameter_overrides) - {spec.name for spec in specs} - {"use_sim_time"})
        for name in unknown:
            self.get_logger().warning(f"unknown parameter {name!r} ignored (not a neuroloc_node parameter)")
        try:
            self.settings = NodeSettings.from_values(self._parameter_values())
        except ValueError as exc:
            raise NeuroLocError(f"parameters: {exc}") from None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.finished = False
        self.stats = NodeStats()
        self._model: ServingModel | None = None
        self._model_lock = threading.Lock()
        self._slot: FrameSlot[Image | CompressedImage] = FrameSlot()
        self._collector = FrameCollector()
        self._gate = Gate()
        self._camera = CameraContract()
        self._camera_verdict: CameraVerdict | None = None
        self._camera_info_subscription: Any = None
        self._worker: threading.Thread | None = None
        self._worker_lock = threading.Lock()
        self._subscription: Any = None
        self._outputs: dict[str, Any] = {}
        self._constants: tuple[NodeSettings, ServingModel, messages.OutputConstants] | None = None
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._publish_diagnostics)
        # Reentrant: while one relocalization waits for its frames, another call is answered at once
        # ("a relocalization is already running") instead of queueing behind it; the deeper queue
        # keeps a burst of calls from overwriting each other before they are taken.
        self.create_service(
            Trigger,
            "~/relocalize",
            self._on_relocalize,
            qos_profile=RELOCALIZE_QOS,
            callback_group=ReentrantCallbackGroup(),
        )
        self._guard_transitions()

    @property
    def state(self) -> str:
        """The lifecycle state's label."""
        return self._state_machine.current_state[1]  # (id, label); rclpy has no public getter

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
            # the map alone: the serving model goes on (a change of its memory too loads it again)
            map_only = changed & (MODEL_PARAMETERS | {"online_memory"}) == {"map_path"}
            model, refusal = self._load_for_swap(new, map_only=map_only)
            if model is None:
                self.get_logger().error(f"model not swapped, the old one keeps serving: {refusal}")
                return SetParametersResult(successful=False, reason=f"model not swapped: {refusal}")
            with self._model_lock:
                old, self._model = self._model, model
            if old.refined is not None:
                old.refined.close()
            del old
            heap.settle()  # the old model collected, the new one out of the collector's way
            self._announce(model, "now serving")
        else:
            if self._model is not None and "online_memory" in changed:
                try:
                    with self._model_lock:
                        self._model.localizer.set_online_memory(new.online_memory)
                except NeuroLocError as exc:  # a frozen or ONNX file has no writable storage
                    return SetParametersResult(successful=False, reason=str(exc))
            if self._model is not None and self._model.refined is not None and changed & REFINE_PARAMETERS:
                with self._model_lock:
                    self._model.refined.set_options(new.refine_options)
        self.settings = new
        self._slot.wake()
        if self._subscription is not None and changed & SUBSCRIPTION_PARAMETERS:
            self._subscribe()
        return SetParametersResult(successful=True)

    def _load_for_swap(
        self, settings: NodeSettings, *, map_only: bool = False
    ) -> tuple[ServingModel | None, str]:
        """The model (and map) of `settings`, or None and the one-line reason it cannot serve.

        `map_only`: the serving model keeps serving with the new map (not loaded again), unless
        the new map is none and the old one capped the model's threads (loaded again, probed anew).
        A refused load leaves its model and map as garbage in reference cycles (the exception's
        frames hold them): they are collected and their memory handed back before the answer.
        """
        serving, localizer = self._model, None
        if map_only and serving is not None and (settings.site_map_path() or serving.refined is None):
            localizer = serving.localizer
        refusal = ""
        try:
            return load_model(settings, self._load_log, localizer=localizer), ""
        except NeuroLocError as exc:
            refusal = str(exc)
        except Exception as exc:  # whatever a hostile file raises, the node answers and keeps serving
            refusal = f"{type(exc).__name__}: {first_line(exc)}"
        heap.release()
        return None, refusal

    # --- lifecycle ----------------------------------------------------------------------------

    def _guard_transitions(self) -> None:
        """Answer an invalid transition by id with success: false, as rclpy does for labels."""
        service = self._service_change_state
        handle = service.callback

        def change_state(
            request: ChangeState.Request, response: ChangeState.Response
        ) -> ChangeState.Response:
            try:
                return handle(request, response)
            except _rclpy.RCLError:
                self.get_logger().warning(
                    f"transition id {request.transition.id} is not valid in state {self.state}: refused"
                )
                response.success = False
                return response

        service.callback = change_state

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and test-run the model, create the output publishers."""
        model, refusal = self._load_for_swap(self.settings)
        if model is None:
            self.get_logger().error(f"cannot load model: {refusal}")
            self.stats.last_error = refusal
            return TransitionCallbackReturn.FAILURE
        self._model = model
        publisher = self.create_lifecycle_publisher
        self._outputs = {
            "pose": publisher(PoseStamped, "~/pose", POSE_QOS),
            "pose_cov": publisher(PoseWithCovarianceStamped, "~/pose_with_covariance", LATCHED_QOS),
            "pose_rejected": publisher(PoseStamped, "~/pose_rejected", POSE_QOS),
            "pose_unrefined": publisher(PoseStamped, "~/pose_unrefined", POSE_QOS),
            "grid_cell": publisher(Marker, "~/grid_cell", POSE_QOS),
            "grid_index": publisher(Int32, "~/grid_index", POSE_QOS),
            "initial_pose": publisher(PoseWithCovarianceStamped, "/initialpose", POSE_QOS),
        }
        heap.settle()
        self._announce(self._model, "configured")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the images and start the worker (and the start-up relocalization)."""
        result = super().on_activate(state)
        self._slot, self._collector = FrameSlot(), FrameCollector()
        self._gate.reset()
        self._start_worker()
        self._subscribe()
        if self.settings.initial_pose_on_start:
            threading.Thread(target=self._initial_pose, name="neuroloc-initial-pose", daemon=True).start()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Unsubscribe and stop the worker."""
        self._stop_serving()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the publishers and the model."""
        for publisher in self._outputs.values():
            self.destroy_lifecycle_publisher(publisher)
        if self._model is not None and self._model.refined is not None:
            self._model.refined.close()
        self._outputs, self._model = {}, None
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop serving; `main` then ends the process with exit status 0."""
        self._stop_serving()
        self.finished = True
        return super().on_shutdown(state)

    def stop_serving(self) -> None:
        """Unsubscribe, end any relocalization and stop the worker (idempotent)."""
        self._stop_serving()

    def _stop_serving(self) -> None:
        for subscription in (self._subscription, self._camera_info_subscription):
            if subscription is not None:
                self.destroy_subscription(subscription)
        self._subscription = self._camera_info_subscription = None
        self._collector.close()
        self._slot.close()
        with self._worker_lock:
            if self._worker is not None:
                self._worker.join()
                self._worker = None

    def _start_worker(self) -> None:
        with self._worker_lock:
            self._worker = threading.Thread(target=self._work, args=(self._slot,), name="neuroloc-worker")
            self._worker.start()

    def _check_worker(self) -> None:
        """Start the worker again if it ended while the node serves (never silently: it is counted)."""
        worker = self._worker
        if worker is not None and not worker.is_alive() and not self._slot.closed:
            self.stats.worker_restarted("its thread ended")
            self.get_logger().error("the inference worker thread ended; restarting it")
            self._start_worker()

    def _load_log(self, level: int, line: str) -> None:
        """What the Localizer chose at load (precision, threads), in the node's log."""
        if level >= logging.WARNING:
            self.get_logger().warning(line)
        else:
            self.get_logger().info(line)

    def _announce(self, model: ServingModel, what: str) -> None:
        self.get_logger().info(f"{what}: {model.path} (sha256 {model.localizer.sha256[:12]})")
        self.get_logger().info(model.map_note)
        if model.camera is None:
            self.get_logger().info("the model records no training camera: camera_info is not checked")
        if not model.has_uncertainty and model.refined is None:
            self.get_logger().info(
                "the model has no calibrated uncertainty: constant covariance, min_confidence unused"
            )

    # --- input --------------------------------------------------------------------------------

    def _subscribe(self) -> None:
        for subscription in (self._subscription, self._camera_info_subscription):
            if subscription is not None:
                self.destroy_subscription(subscription)
        compressed = self.settings.input_transport == "compressed"
        # image_transport's convention: the compressed topic is <image>/compressed of the *resolved*
        # image name and camera_info its sibling, so one remap (-r image:=/cam/image) moves all three.
        image = self.resolve_topic_name("image")
        self._camera_info_subscription = self.create_subscription(
            CameraInfo, f"{image.rsplit('/', 1)[0]}/camera_info", self._on_camera_info, CAMERA_INFO_QOS
        )
        self._subscription = self.create_subscription(
            CompressedImage if compressed else Image,
            f"{image}/compressed" if compressed else image,
            self._on_image,
            IMAGE_QOS_PROFILES[self.settings.image_qos],
        )

    def _on_image(self, msg: Image | CompressedImage) -> None:
        problem = messages.stamp_problem(msg.header.stamp)
        if problem:
            self.stats.received(False)
            self.stats.rejected(problem)
            self.get_logger().warning(f"rejected image: {problem}", throttle_duration_sec=WARN_THROTTLE_S)
            return
        self.stats.received(self._slot.put(msg))

    def _on_camera_info(self, msg: CameraInfo) -> None:
        model = self._model
        problem = self._camera.update(msg, model.camera if model is not None else None)
        if problem:
            self.stats.camera_info_rejected(problem)
            self.get_logger().warning(
                f"camera_info ignored: {problem}", throttle_duration_sec=WARN_THROTTLE_S
            )

    def _work(self, slot: FrameSlot[Image | CompressedImage]) -> None:
        """The worker: `_work_loop` until `slot` closes, started again after any error outside a frame."""
        while not slot.closed:
            try:
                self._work_loop(slot)
            except Exception as exc:
                self.stats.worker_restarted(first_line(exc))
                self.get_logger().error(f"the inference worker stopped ({first_line(exc)}); restarting it")
                time.sleep(WORKER_RESTART_S)

    def _work_loop(self, slot: FrameSlot[Image | CompressedImage]) -> None:
        """Newest frame -> RGB -> model -> gate -> outputs, at most max_rate_hz."""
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
                self._serve(msg, started)
            except Exception as exc:  # a failed frame must never stop the worker
                self.stats.failed(first_line(exc))
                self.get_logger().warning(f"frame failed: {exc}", throttle_duration_sec=WARN_THROTTLE_S)
            slot.pause_until(lambda start=started: start + self._min_period())

    def _min_period(self) -> float:
        rate = self.settings.max_rate_hz
        return 1.0 / rate if rate > 0.0 else 0.0

    def _serve(self, msg: Image | CompressedImage, started: float) -> None:
        try:
            rgb = message_to_rgb(msg, self.settings.image_limits)
        except ImageConversionError as exc:
            self.stats.rejected(str(exc))
            self.get_logger().warning(f"rejected image: {exc}", throttle_duration_sec=WARN_THROTTLE_S)
            return
        with self._model_lock:
            model = self._model
            if model is None:
                return
            model_rgb, self._camera_verdict = self._camera.apply(
                rgb, model.camera, self.settings.adapt_intrinsics, self.settings.intrinsics_tolerance
            )
            unrefined = None
            if model.refined is None:
                prediction = model.localizer.predict(model_rgb)
            else:
                located = model.refined.locate(rgb, self._camera.live, model_rgb)
                self.stats.refinement(located.refinement.status, located.refinement.reason)
                prediction, unrefined = located.published, located.neuroloc
        self._publish(msg.header.stamp, prediction, model, started)
        if unrefined is not None:  # after the robot's outputs: it is there for comparison only
            self._publish_unrefined(msg.header.stamp, unrefined, model)

    # --- output -------------------------------------------------------------------------------

    def _output_constants(self, model: ServingModel) -> messages.OutputConstants:
        """OutputConstants, computed again only after a settings change or a model swap."""
        cached = self._constants
        if cached is None or cached[0] is not self.settings or cached[1] is not model:
            cached = (self.settings, model, messages.output_constants(self.settings, model))
            self._constants = cached
        return cached[2]

    def _publish_unrefined(self, stamp: Any, prediction: Prediction, model: ServingModel) -> None:
        """NeuroLoc's own pose of a frame refined against the map (before the refinement), for comparison."""
        position, wxyz = messages.robot_pose(prediction, self._output_constants(model))
        header = Header(stamp=stamp, frame_id=self.settings.global_frame_id)
        self._outputs["pose_unrefined"].publish(messages.pose_msg(header, position, wxyz))

    def _publish(self, stamp: Any, prediction: Prediction, model: ServingModel, started: float) -> None:
        s = self.settings
        const = self._output_constants(model)
        position, wxyz = messages.robot_pose(prediction, const)
        unverified = model.refined is not None and (
            prediction.confidence is None or prediction.confidence[0] <= 0
        )
        if not unverified:  # with a site map, relocalization averages verified poses only
            self._collector.offer(position, wxyz)
        header = Header(stamp=stamp, frame_id=s.global_frame_id)
        pose = messages.pose_msg(header, position, wxyz)
        confidence = None if prediction.confidence is None else float(prediction.confidence[0])
        verdict = self._gate.check(s.gate, messages.stamp_seconds(stamp), position, wxyz, confidence)
        if not verdict.accepted:
            self._outputs["pose_rejected"].publish(pose)
            self.stats.gated(verdict.check, verdict.reason)
            return
        self._outputs["pose"].publish(pose)
        covariance = messages.frame_covariance(s, prediction, const)
        self._outputs["pose_cov"].publish(
            messages.pose_with_covariance_msg(header, position, wxyz, covariance)
        )
        if s.publish_grid:
            self._outputs["grid_cell"].publish(messages.grid_marker(header, prediction, const.cell_size))
            self._outputs["grid_index"].publish(Int32(data=int(prediction.grid_index[0])))
        self.stats.served(time.monotonic() - started)

    def _publish_diagnostics(self) -> None:
        self._check_worker()
        model = self._model
        status = messages.diagnostic_status(
            f"{self.get_name()}: localizer",
            self.get_fully_qualified_name(),
            self.state,
            self.stats.snapshot(),
            {
                "model_path": model.path if model else self.settings.model_path,
                "model_sha256": model.localizer.sha256 if model else "",
            },
            loaded=model is not None,
            camera=self._camera_verdict,
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)

    # --- relocalization -----------------------------------------------------------------------

    def _relocalize(self) -> Relocalization | str:
        """Average the next relocalize_frames poses and publish them on /initialpose, or say why not."""
        s = self.settings
        model = self._model
        if self.state != "active" or model is None:
            return f"the node is {self.state}, not active"
        collected = self._collector.collect(s.relocalize_frames, s.relocalize_timeout_s)
        if isinstance(collected, str):
            return collected
        floor = covariance_diagonal(s, model.localizer.metadata)
        result = average_poses(*collected, floor_diagonal=floor)
        problem = spread_problem(result, s.relocalize_max_spread_m, s.relocalize_max_spread_deg)
        if problem:
            return problem
        header = Header(stamp=self.get_clock().now().to_msg(), frame_id=s.global_frame_id)
        initial = messages.pose_with_covariance_msg(header, result.position, result.wxyz, result.covariance)
        self._outputs["initial_pose"].publish(initial)
        self._gate.reset()
        return result

    def _on_relocalize(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        result = self._relocalize()
        response.success = not isinstance(result, str)
        response.message = describe(result)
        self._log_relocalization("relocalize", result)
        return response

    def _initial_pose(self) -> None:
        slot = self._slot
        while self.state != "active" and not slot.closed:  # started from on_activate: "activating"
            time.sleep(0.05)
        self._log_relocalization("initial pose on start", self._relocalize())

    def _log_relocalization(self, what: str, result: Relocalization | str) -> None:
        # rclpy's logger wants one severity per call site.
        if isinstance(result, str):
            self.get_logger().warning(f"{what}: {describe(result)}")
        else:
            self.get_logger().info(f"{what}: {describe(result)}")


def describe(result: Relocalization | str) -> str:
    """The Trigger answer: the published pose and spread, or why there is none."""
    if isinstance(result, str):
        return f"not relocalized: {result}"
    x, y, z = result.position
    w, qx, qy, qz = result.wxyz
    return (
        f"published /initialpose x={x:.3f} y={y:.3f} z={z:.3f} qw={w:.4f} qx={qx:.4f} qy={qy:.4f} "
        f"qz={qz:.4f} from {result.frames} frames, spread {result.spread_m:.3f} m {result.spread_deg:.2f} deg"
    )


def serve(args: list[str]) -> int:
    """Run the node on these command-line arguments: exit 0 on shutdown, 1 if start-up fails.

    Their parameter files are checked before (neuroloc_ros.node.entry); a failure is one error line.
    """
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as exc:
        print(f"neuroloc_node: error: the ROS arguments are not valid ({first_line(exc)})", file=sys.stderr)
        return 1
    node = None
    executor = MultiThreadedExecutor(num_threads=3)
    code = 0
    try:
        node = NeuroLocNode()
        if node.settings.autostart:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                if not node.stats.last_error:  # on_configure logged its line; anything else says one
                    print("neuroloc_node: error: configure failed", file=sys.stderr)
                return 1
            node.trigger_activate()
        executor.add_node(node)
        while rclpy.ok() and not node.finished:
            try:
                executor.spin_once(timeout_sec=0.2)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as exc:  # a callback's error must not end a node that serves
                node.get_logger().error(
                    f"a callback failed ({type(exc).__name__}: {first_line(exc)}); the node keeps running",
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
    except (NeuroLocError, ParameterException) as exc:
        print(f"neuroloc_node: error: {exc}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.stop_serving()
        executor.shutdown(timeout_sec=SHUTDOWN_GRACE_S)  # lets an answer in flight (shutdown) go out
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
