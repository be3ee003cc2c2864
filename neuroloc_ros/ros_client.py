"""The other side of neuroloc_node: start and stop its process, and one rclpy client to talk to it.

`NodeProcess` is the one way the project starts the node (replay, the benchmarks, the tests): its
own process, its output in a log file, stopped with SIGINT and, past a timeout, SIGKILL.
`RosClient` is an rclpy context of its own with one node spinning in a background thread, plus
the calls every client needs (parameters, services, waiting); replay, the benchmarks and the
tests subclass it with their publishers and subscriptions.

The middleware profile: raw camera images (921 kB at 640 x 480 rgb8) do not fit Fast DDS's default
512 KiB shared-memory segment and are lost on the way, so every process started here
(`isolated_environment`, `NodeProcess` without an environment) and every `RosClient` reads the
shipped config/fastdds_images.xml unless the user named a profiles file of their own
(`dds_environment`). `node_counters` / `transport_counts` read the node's /diagnostics `received`
counter, so that frames lost before the node are told apart from the node's own drops.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.resources import bundled

__all__ = [
    "DDS_PROFILE_VARIABLES",
    "NODE_NAME",
    "SHIPPED",
    "ImagePlayer",
    "NodeProcess",
    "RosClient",
    "dds_environment",
    "dds_profile_in",
    "isolated_environment",
    "node_command",
    "shipped_dds_profile",
    "transport_counts",
    "wait_until",
]

NODE_EXECUTABLE = "neuroloc_node"
NODE_NAME = "/neuroloc"
STOP_TIMEOUT_S = 20.0
DIAGNOSTICS_TIMEOUT_S = 5.0  # the node reports once a second
# Fast DDS 2.x (ROS 2 Jazzy's rmw_fastrtps) reads the first, 3.x the second.
DDS_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FAST_DDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")
SHIPPED = "shipped"
"""`dds_environment`'s default profile: the package's config/fastdds_images.xml, unless one is set."""
DdsProfile = str | Path | None


def shipped_dds_profile() -> Path:
    """The package's Fast DDS profile for image-sized samples (installed share, else the source tree)."""
    return bundled("config/fastdds_images.xml")


def dds_environment(env: Mapping[str, str] | None = None, profile: DdsProfile = SHIPPED) -> dict[str, str]:
    """`env` (default: this process's) with the Fast DDS profiles file a ROS process should read.

    SHIPPED: the package's profile, unless `env` already names a profiles file (the user's wins) or
    RMW_IMPLEMENTATION is another middleware; a path: that file; None: no profiles file at all
    (Fast DDS's built-in transports, for comparison).
    """
    out = dict(os.environ if env is None else env)
    if profile is None:
        for name in DDS_PROFILE_VARIABLES:
            out.pop(name, None)
        return out
    if profile == SHIPPED:
        if any(out.get(name) for name in DDS_PROFILE_VARIABLES):
            return out
        if out.get("RMW_IMPLEMENTATION", "") not in FAST_DDS_RMWS:
            return out
        path = shipped_dds_profile()
        if not path.is_file():
            return out
    else:
        path = Path(profile)
        if not path.is_file():
            raise NeuroLocError(f"{path}: no such Fast DDS profiles file")
    out.update(dict.fromkeys(DDS_PROFILE_VARIABLES, str(path.resolve())))
    return out


def dds_profile_in(env: Mapping[str, str]) -> str | None:
    """The profiles file `env` has Fast DDS read, None for none (for reports)."""
    return next((env[name] for name in DDS_PROFILE_VARIABLES if env.get(name)), None)


def transport_counts(sent: int, before: Mapping[str, str], after: Mapping[str, str]) -> dict[str, Any]:
    """Frames sent against the node's /diagnostics counters between two reports.

    `received` counts what reached the node's subscription; `transport_lost` = sent - received is
    lost in the middleware (the node cannot know of it), `node_dropped` the frames the node received
    and replaced by a newer one before its worker took them (its own `dropped`).
    """

    def delta(key: str) -> int:
        return int(after.get(key, 0)) - int(before.get(key, 0))

    received = delta("received")
    lost = max(0, sent - received)
    return {
        "sent": sent,
        "received": received,
        "transport_lost": lost,
        "transport_loss": lost / sent if sent else 0.0,
        "node_dropped": delta("dropped"),
        "node_rejected": delta("rejected"),
    }


def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll `predicate` every 20 ms; NeuroLocError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise NeuroLocError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def isolated_environment(domain_id: int | None = None, dds_profile: DdsProfile = SHIPPED) -> dict[str, str]:
    """The environment with loopback-only discovery, a ROS_DOMAIN_ID and the Fast DDS profile.

    ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE are kept when already set; the profile is
    `dds_environment`'s.
    """
    env = dds_environment(os.environ, dds_profile)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 90))
    return env


def node_command(
    params: Mapping[str, object], remaps: Mapping[str, str] | None = None, extra: Sequence[str] = ()
) -> list[str]:
    """neuroloc_node's command line with `-p name:=value` and `-r from:=to` ROS arguments."""
    command = [str(Path(sys.executable).with_name(NODE_EXECUTABLE)), "--ros-args", *extra]
    for name, value in params.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        command += ["-p", f"{name}:={text}"]
    for source, target in (remaps or {}).items():
        command += ["-r", f"{source}:={target}"]
    return command


class NodeProcess:
    """neuroloc_node in a child process, its output in a log file (a temporary one by default).

    `env` is used as it is; without one, this process's environment with the shipped Fast DDS
    profile (`dds_environment`).
    """

    def __init__(
        self, command: list[str], env: Mapping[str, str] | None = None, log: Path | None = None
    ) -> None:
        if log is None:
            handle, name = tempfile.mkstemp(prefix="neuroloc_node.", suffix=".log")
            os.close(handle)
            log = Path(name)
        self.log_path = Path(log)
        self._log = self.log_path.open("w")
        try:
            self.proc = subprocess.Popen(
                command,
                env=dict(env) if env else dds_environment(),
                stdout=self._log,
                stderr=subprocess.STDOUT,
            )
        except OSError as exc:
            self._log.close()
            raise NeuroLocError(f"{command[0]}: cannot start the node ({exc.strerror})") from None

    @property
    def pid(self) -> int:
        """The node's process id."""
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """The exit status, None while it runs."""
        return self.proc.poll()

    def output(self) -> str:
        """Everything the node printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def check_alive(self) -> None:
        """NeuroLocError with the node's last output line if it exited."""
        if self.proc.poll() is not None:
            self.stop()
            lines = [line for line in self.output().splitlines() if line.strip()]
            last = lines[-1].strip() if lines else "no output"
            raise NeuroLocError(f"neuroloc_node exited with code {self.proc.returncode}: {last}")

    def signal(self, number: int = signal.SIGINT) -> None:
        """Send a signal (SIGINT by default) if it still runs."""
        if self.proc.poll() is None:
            self.proc.send_signal(number)

    def wait(self, timeout: float) -> int:
        """The exit status once it exited; subprocess.TimeoutExpired after `timeout` s."""
        return self.proc.wait(timeout)

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """SIGINT, then SIGKILL after `timeout` s; the exit status."""
        self.signal()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


def _set_request(values: Mapping[str, Any]) -> Any:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    return SetParameters.Request(
        parameters=[Parameter(name, value=value).to_parameter_msg() for name, value in values.items()]
    )


class RosClient:
    """An rclpy context and node of this process, spun in a background thread until `close`.

    Before its participant is created, this process's environment gets the Fast DDS profile
    `dds_profile` (`dds_environment`; the shipped one by default), so that its image publishers
    write into a segment that holds them. Fast DDS reads its profiles once per process, when the
    first participant is created: later clients share what the first one read.
    """

    def __init__(self, name: str, domain_id: int, dds_profile: DdsProfile = SHIPPED) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        wanted = dds_environment(os.environ, dds_profile)
        for variable in DDS_PROFILE_VARIABLES:
            if variable in wanted:
                os.environ[variable] = wanted[variable]
            else:
                os.environ.pop(variable, None)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, name=f"{name}-ros", daemon=True)
        self.thread.start()
        self._clients: dict[str, Any] = {}
        self._diagnostics: dict[str, tuple[float, dict[str, str]]] = {}
        self._diagnostics_lock = threading.Lock()
        self._diagnostics_sub: Any = None

    def watch_diagnostics(self) -> None:
        """Keep each node's newest /diagnostics status (`<name>: localizer`) for `node_counters`."""
        from diagnostic_msgs.msg import DiagnosticArray

        if self._diagnostics_sub is None:
            self._diagnostics_sub = self.node.create_subscription(
                DiagnosticArray, "/diagnostics", self._on_diagnostics, 10
            )

    def _on_diagnostics(self, msg: Any) -> None:
        now = time.monotonic()
        with self._diagnostics_lock:
            for status in msg.status:
                self._diagnostics[status.name] = (now, {kv.key: kv.value for kv in status.values})

    def node_counters(
        self, node: str = NODE_NAME, newer_than: float | None = None, timeout: float = DIAGNOSTICS_TIMEOUT_S
    ) -> dict[str, str]:
        """The values of `node`'s newest /diagnostics status received after `newer_than`.

        `newer_than` is a time.monotonic() (default: any report); NeuroLocError after `timeout` s.
        Call `watch_diagnostics` first.
        """
        name = f"{node.strip('/').rsplit('/', 1)[-1]}: localizer"
        found: dict[str, str] = {}

        def fresh() -> bool:
            with self._diagnostics_lock:
                arrived, values = self._diagnostics.get(name, (-1.0, {}))
            if newer_than is not None and arrived <= newer_than:
                return False
            found.update(values)
            return bool(values)

        wait_until(fresh, timeout, f"a /diagnostics report of {name!r}")
        return found

    def _client(self, srv_type: Any, name: str) -> Any:
        if name not in self._clients:
            self._clients[name] = self.node.create_client(srv_type, name)
        return self._clients[name]

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
        """Call a service and wait for its answer; NeuroLocError if there is none in time."""
        client = self._client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise NeuroLocError(f"no service {name} after {timeout:g} s")
        future = client.call_async(request)
        wait_until(future.done, timeout, f"an answer of {name}")
        return future.result()

    def set_parameters(self, node: str = NODE_NAME, timeout: float = 30.0, **values: Any) -> list[Any]:
        """Set parameters of `node` in one request; the SetParametersResult of each."""
        from rcl_interfaces.srv import SetParameters

        return self.call(SetParameters, f"{node}/set_parameters", _set_request(values), timeout).results

    def set_parameters_async(self, node: str = NODE_NAME, **values: Any) -> Any:
        """The same without waiting: a future of the SetParameters response."""
        from rcl_interfaces.srv import SetParameters

        return self._client(SetParameters, f"{node}/set_parameters").call_async(_set_request(values))

    def get_parameter(self, name: str, node: str = NODE_NAME, timeout: float = 30.0) -> Any:
        """One parameter's value."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        reply = self.call(
            GetParameters, f"{node}/get_parameters", GetParameters.Request(names=[name]), timeout
        )
        return parameter_value_to_python(reply.values[0])

    def close(self) -> None:
        """Stop spinning and shut this client's ROS context down."""
        import rclpy

        self.executor.shutdown()
        self.thread.join(timeout=10)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class ImagePlayer(RosClient):
    """Raw rgb8 sensor_msgs/Image frames into a node, as a camera driver sends them; its poses back.

    The publisher is best effort with depth 1 (a camera driver's sensor-data QoS); every frame
    carries a fresh stamp of the system clock, so that a pose's latency is its arrival time minus
    its stamp (`arrivals`: monotonic arrival, latency in s, stamp in s). The node's /diagnostics are watched
    (`node_counters`), so `measure` tells frames lost in transport from the node's own drops.
    """

    def __init__(
        self,
        name: str,
        domain_id: int,
        *,
        image_topic: str = "image",
        node: str = NODE_NAME,
        dds_profile: DdsProfile = SHIPPED,
    ) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image

        super().__init__(name, domain_id, dds_profile)
        self.target = node
        self.publisher = self.node.create_publisher(
            Image, image_topic, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        self.arrivals: list[tuple[float, float, float]] = []
        self.pose_subscription = self.node.create_subscription(
            PoseStamped,
            f"/{node.strip('/')}/pose",
            self._on_pose,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
        )
        self.watch_diagnostics()
        self.msg = Image()

    def _on_pose(self, pose: Any) -> None:
        now = time.time()
        stamp = pose.header.stamp.sec + 1e-9 * pose.header.stamp.nanosec
        self.arrivals.append((time.monotonic(), now - stamp, stamp))

    def set_image(self, rgb: Any) -> None:
        """Use the H x W x 3 uint8 array `rgb` as the rgb8 image that `send` publishes."""
        from msg_adapters.image import rgb_to_image

        step, data = rgb_to_image(rgb, "rgb8")
        self.msg.height, self.msg.width = int(rgb.shape[0]), int(rgb.shape[1])
        self.msg.encoding, self.msg.step = "rgb8", step
        self.msg.data = data
        self.msg.header.frame_id = "camera"

    def send(self) -> None:
        """Publish the image stamped with the current system time."""
        now = time.time()
        self.msg.header.stamp.sec, self.msg.header.stamp.nanosec = int(now), int((now % 1.0) * 1e9)
        self.publisher.publish(self.msg)

    def play(self, hz: float, count: int, on_sent: Callable[[], None] | None = None) -> None:
        """Publish `count` frames at `hz`, on a fixed schedule (a late frame does not shift the rest)."""
        start = time.monotonic()
        for k in range(count):
            time.sleep(max(0.0, start + k / hz - time.monotonic()))
            self.send()
            if on_sent is not None:
                on_sent()

    def warm_up(self, proc: NodeProcess | None, poses: int = 1, timeout: float = 180.0) -> None:
        """Send the image every 0.2 s until `poses` poses came back (discovery done, model warm)."""
        deadline = time.monotonic() + timeout
        while len(self.arrivals) < poses:
            if proc is not None:
                proc.check_alive()
            if time.monotonic() > deadline:
                raise NeuroLocError(f"neuroloc_node served no {poses} poses in {timeout:.0f} s")
            self.send()
            time.sleep(0.2)

    def measure(
        self, rgb: Any, hz: float, count: int, on_sent: Callable[[], None] | None = None, drain_s: float = 1.0
    ) -> dict[str, Any]:
        """Play `count` frames of `rgb` at `hz`: sent, received, transport loss, node drops, latency.

        The node's counters are read from a /diagnostics report sent after the previous frames had
        arrived and from one sent `drain_s` after the last frame (`transport_counts`).
        """
        self.set_image(rgb)
        before = self.node_counters(self.target, newer_than=time.monotonic())
        started = time.time()
        self.play(hz, count, on_sent)
        time.sleep(drain_s)
        after = self.node_counters(self.target, newer_than=time.monotonic())
        ms = sorted(1e3 * latency for _, latency, stamp in self.arrivals if stamp >= started)
        counts = transport_counts(count, before, after)

        def percentile(q: float) -> float | None:
            return ms[min(len(ms) - 1, round(q * (len(ms) - 1)))] if ms else None

        return {
            "size": f"{rgb.shape[1]}x{rgb.shape[0]}",
            "encoding": "rgb8",
            "message_bytes": len(self.msg.data),
            "hz": hz,
            **counts,
            "poses": len(ms),
            "latency_ms_p50": percentile(0.5),
            "latency_ms_p90": percentile(0.9),
            "latency_ms_max": ms[-1] if ms else None,
        }
