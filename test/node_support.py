"""Helpers for the live-node tests: an in-process rclpy harness and subprocess control."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64, Float64MultiArray

from drift_observer.ros.node import DIAGNOSTIC_NAME, DriftObserverNode


class Probe:
    """A test node: publishes model/sensor, records estimate/drift/aligned/diagnostics."""

    def __init__(self, node: Node, reliable_inputs: bool = False) -> None:
        self.node = node
        rel = ReliabilityPolicy.RELIABLE if reliable_inputs else ReliabilityPolicy.BEST_EFFORT
        qos = QoSProfile(depth=10, reliability=rel)
        self.pub_model = node.create_publisher(Float64, "nox/model", qos)
        self.pub_sensor = node.create_publisher(Float64, "nox/sensor", qos)
        self.estimate: list[tuple[float, float]] = []  # (wall time received, value)
        self.drift: list[float] = []
        self.aligned: list[float] = []
        self.diagnostics: list[Any] = []
        #: Per entry of ``diagnostics``: (header stamp in s of the node clock, wall receipt).
        self.diag_times: list[tuple[float, float]] = []
        #: Wall-clock (time.time) publish times of the model and sensor messages.
        self.published: dict[str, list[float]] = {"model": [], "sensor": []}
        node.create_subscription(Float64, "nox/estimate", self._rec(self.estimate, True), 100)
        node.create_subscription(Float64, "nox/drift", self._rec(self.drift), 100)
        node.create_subscription(Float64, "nox/estimate_aligned", self._rec(self.aligned), 100)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        # The drift's standard deviation and the drift map (DESIGN §5, §8).
        self.pub_speed = node.create_publisher(Float64, "engine/speed", qos)
        self.pub_fuel = node.create_publisher(Float64, "engine/fuel_mass", qos)
        self.drift_std: list[float] = []
        self.estimate_map: list[float] = []
        self.maps: list[Any] = []  # std_msgs/Float64MultiArray
        node.create_subscription(Float64, "nox/drift_std", self._rec(self.drift_std), 100)
        node.create_subscription(Float64, "nox/estimate_map", self._rec(self.estimate_map),
                                 100)
        node.create_subscription(Float64MultiArray, "nox/drift_map", self.maps.append, 10)

    @staticmethod
    def _rec(store: list[Any], stamped: bool = False) -> Callable[[Float64], None]:
        def cb(msg: Float64) -> None:
            store.append((time.monotonic(), msg.data) if stamped else msg.data)
        return cb

    def _on_diag(self, msg: DiagnosticArray) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        for st in msg.status:
            if st.name.endswith(f": {DIAGNOSTIC_NAME}"):
                self.diagnostics.append(st)
                self.diag_times.append((stamp, time.monotonic()))

    def publish(self, model: float | None = None, sensor: float | None = None,
                speed: float | None = None, fuel: float | None = None) -> None:
        if speed is not None:
            self.pub_speed.publish(Float64(data=float(speed)))
        if fuel is not None:
            self.pub_fuel.publish(Float64(data=float(fuel)))
        if model is not None:
            self.pub_model.publish(Float64(data=float(model)))
            self.published["model"].append(time.time())
        if sensor is not None:
            self.pub_sensor.publish(Float64(data=float(sensor)))
            self.published["sensor"].append(time.time())

    def rate_window(self, name: str = "model", since: int = 0) -> tuple[int, int] | None:
        """The latest rate window: diagnostics ``i < j`` (indices ``>= since``, stamps at
        least the node's 0.5 s window apart on the node clock) such that the
        ``<name>_rate_hz`` reported at ``j`` is the message count between them over their
        stamps' difference.
        (A diagnostics less than 0.5 s after the previous update repeats the old rate, so
        the latest ``j`` need not be one.) None if no pair matches."""
        vals = [{kv.key: kv.value for kv in st.values} for st in self.diagnostics]
        t = [s for s, _ in self.diag_times]
        for j in range(len(vals) - 1, since, -1):
            rate, n_j = float(vals[j][f"{name}_rate_hz"]), int(vals[j][f"{name}_msgs"])
            for i in range(j - 1, since - 1, -1):
                dt = t[j] - t[i]
                n = n_j - int(vals[i][f"{name}_msgs"])
                if dt >= 0.5 - 1e-6 and n > 0 and math.isclose(rate, n / dt, rel_tol=1e-4):
                    return i, j
        return None

    def last_diag(self) -> tuple[int, str, dict[str, str]] | None:
        if not self.diagnostics:
            return None
        st = self.diagnostics[-1]
        return st.level[0], st.message, {kv.key: kv.value for kv in st.values}


class LogSpy:
    """Stands in for a node's logger: records ``(level, text)`` and passes lines on (one
    method per level: rclpy's logger keys a call site to one severity)."""

    def __init__(self, real: Any) -> None:
        self.real = real
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)

    def debug(self, text: str, **kw: Any) -> Any:
        self.lines.append(("debug", text))
        return self.real.debug(text, **kw)

    def info(self, text: str, **kw: Any) -> Any:
        self.lines.append(("info", text))
        return self.real.info(text, **kw)

    def warning(self, text: str, **kw: Any) -> Any:
        self.lines.append(("warning", text))
        return self.real.warning(text, **kw)

    warn = warning

    def error(self, text: str, **kw: Any) -> Any:
        self.lines.append(("error", text))
        return self.real.error(text, **kw)

    def texts(self, level: str | None = None) -> list[str]:
        return [t for lv, t in self.lines if level is None or lv == level]


class SpiedNode(DriftObserverNode):
    """The node with its log lines recorded from the first one on (``self.spy``)."""

    def get_logger(self) -> Any:
        if "spy" not in self.__dict__:
            self.__dict__["spy"] = LogSpy(super().get_logger())
        return self.__dict__["spy"]


def make_node(ctx: Context, overrides: dict[str, Any] | None = None,
              **kwargs: Any) -> SpiedNode:
    params = [Parameter(k, value=v) for k, v in (overrides or {}).items()]
    return SpiedNode(context=ctx, parameter_overrides=params, **kwargs)


class Harness:
    """The node under test and a probe node on one executor, in a private context."""

    def __init__(self, ctx: Context, overrides: dict[str, Any] | None = None,
                 reliable_inputs: bool = False, **node_kwargs: Any) -> None:
        self.ctx = ctx
        self.dut = make_node(ctx, overrides, **node_kwargs)
        self.probe_node = rclpy.create_node(f"probe_{os.getpid()}", context=ctx)
        self.probe = Probe(self.probe_node, reliable_inputs)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.dut)
        self.executor.add_node(self.probe_node)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str = "") -> None:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.005)

    @property
    def log(self) -> LogSpy:
        return self.dut.get_logger()  # type: ignore[no-any-return]

    def close(self) -> None:
        self.executor.shutdown()
        self.dut.close()
        self.dut.destroy_node()
        self.probe_node.destroy_node()


#: A node that reacts within a second (50 ms steps, short timeouts): the live tests' base.
FAST = {"sample_period": 0.05, "a": 0.8, "tau": 0.2, "model_timeout": 0.3,
        "sensor_timeout": 0.5}


def param_msg(name: str, value: Any) -> ParameterMsg:
    """An rcl_interfaces Parameter: bool, int, float, a list of floats or a string."""
    if isinstance(value, bool):
        v = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    elif isinstance(value, int):
        v = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    elif isinstance(value, float):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    elif isinstance(value, list):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                           double_array_value=[float(x) for x in value])
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    return ParameterMsg(name=name, value=v)


def call(h: Harness, srv: Any, name: str, request: Any, node: str = "/drift_observer",
         spin: Callable[[Callable[[], bool], float], None] | None = None) -> Any:
    """Call the service ``<node>/<name>`` of type ``srv`` from the probe node; its response.

    ``spin(done, timeout)`` spins the executor until ``done()`` (default: spin only; a test
    that keeps inputs flowing meanwhile passes its own)."""
    client = h.probe_node.create_client(srv, f"{node}/{name}")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(request)
    if spin is None:
        h.spin_until(future.done, 10.0, name)
    else:
        spin(future.done, 10.0)
        assert future.done(), f"no answer from {name} within 10 s"
    h.probe_node.destroy_client(client)
    return future.result()


def set_params(h: Harness, **values: Any) -> list[Any]:
    """``set_parameters`` over the node's service: one SetParametersResult per value."""
    r = call(h, SetParameters, "set_parameters",
             SetParameters.Request(parameters=[param_msg(k, v) for k, v in values.items()]))
    return list(r.results)


def set_one(h: Harness, name: str, value: Any) -> Any:
    """``set_parameters`` of one (dotted) name: its SetParametersResult."""
    r = call(h, SetParameters, "set_parameters",
             SetParameters.Request(parameters=[param_msg(name, value)]))
    return r.results[0]


@contextmanager
def ros_context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(args=[], context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


class Lag:
    """Continuous-time sensor: first-order lag with discrete pole ``a`` at ``period`` plus
    pure delay ``tau``, integrated exactly for piecewise-constant input."""

    def __init__(self, a: float, period: float, tau: float) -> None:
        self.time_constant = -period / math.log(a)
        self.tau = tau
        self.hist: list[tuple[float, float]] = []
        self.x: float | None = None
        self.t: float | None = None

    def __call__(self, t: float, truth: float) -> float:
        self.hist.append((t, truth))
        while len(self.hist) > 1 and self.hist[1][0] <= t - self.tau:
            self.hist.pop(0)
        u = self.hist[0][1]
        if self.x is None or self.t is None:
            self.x = u
        else:
            alpha = math.exp(-(t - self.t) / self.time_constant)
            self.x = alpha * self.x + (1 - alpha) * u
        self.t = t
        return self.x


def node_cmd(*ros_args: str) -> list[str]:
    return [sys.executable, "-m", "drift_observer.cli", "node", "--ros-args", *ros_args]


@contextmanager
def node_process(env: dict[str, str], *ros_args: str) -> Iterator[subprocess.Popen[str]]:
    """The node as a subprocess; killed (by pid) on exit if still running."""
    proc = subprocess.Popen(node_cmd(*ros_args), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        if proc.stdout:
            proc.stdout.close()


class Lines:
    """A process's output lines, read on a thread (so a hung process fails a deadline
    instead of hanging the test)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        import queue
        import threading

        self.proc = proc
        self.seen: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                self._q.put(line)
            self._q.put(None)
        threading.Thread(target=pump, daemon=True).start()

    def until(self, pred: Callable[[str], bool], timeout: float, what: str) -> str:
        """Read lines until one satisfies ``pred``; AssertionError at the deadline or EOF."""
        import queue

        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            try:
                line = self._q.get(timeout=max(left, 0.01))
            except queue.Empty:
                raise AssertionError(f"timed out waiting for {what}: {self.seen}") from None
            if line is None:
                raise AssertionError(f"output ended before {what}: {self.seen}")
            self.seen.append(line)
            if pred(line):
                return line

    def rest(self, timeout: float) -> str:
        """Everything until EOF (the process exits), as one string with what was seen."""
        self.proc.wait(timeout=timeout)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            line = self._q.get(timeout=timeout)
            if line is None:
                break
            self.seen.append(line)
        return "".join(self.seen)


def param_cli(env: dict[str, str], *args: str, timeout: float = 30.0
              ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "drift_observer.cli", "param", *args],
                          env=env, capture_output=True, text=True, timeout=timeout)
