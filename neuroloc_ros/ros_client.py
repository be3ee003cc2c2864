"""The other side of neuroloc_node: start and stop its process, and one rclpy client to talk to it.

`NodeProcess` is the one way the project starts the node (replay, the benchmarks, the tests): its
own process, its output in a log file, stopped with SIGINT and, past a timeout, SIGKILL.
`RosClient` is an rclpy context of its own with one node spinning in a background thread, plus
the calls every client needs (parameters, services, waiting); replay, the benchmarks and the
tests subclass it with their publishers and subscriptions.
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

__all__ = [
    "NODE_NAME",
    "NodeProcess",
    "RosClient",
    "isolated_environment",
    "node_command",
    "wait_until",
]

NODE_EXECUTABLE = "neuroloc_node"
NODE_NAME = "/neuroloc"
STOP_TIMEOUT_S = 20.0


def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll `predicate` every 20 ms; NeuroLocError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise NeuroLocError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def isolated_environment(domain_id: int | None = None) -> dict[str, str]:
    """The environment with loopback-only discovery and a ROS_DOMAIN_ID (kept when already set)."""
    env = dict(os.environ)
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
    """neuroloc_node in a child process, its output in a log file (a temporary one by default)."""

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
                command, env=dict(env or os.environ), stdout=self._log, stderr=subprocess.STDOUT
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
    """An rclpy context and node of this process, spun in a background thread until `close`."""

    def __init__(self, name: str, domain_id: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, name=f"{name}-ros", daemon=True)
        self.thread.start()
        self._clients: dict[str, Any] = {}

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
