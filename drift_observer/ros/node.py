# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The live ROS 2 node ``drift_observer``: a thin rclpy adapter over :class:`LiveObserver`.

Topics (relative names, so namespaces and remaps work), all std_msgs/msg/Float64 in ppm:

* in: ``nox/model`` (fast model m), ``nox/sensor`` (sensor y; NaN = invalid sample);
* out: ``nox/estimate`` on every valid model message (m + θ̂, computed in the model
  callback; a value that is no sample has no estimate), ``nox/drift`` and
  ``nox/estimate_aligned`` (eq. 26) on every filter step, and ``/diagnostics``
  (diagnostic_msgs/DiagnosticArray) at 1 Hz, status name ``"<fully qualified node name>:
  NOx drift observer"``.

``nox/drift_std`` (Float64, ppm) on every filter step from the first sensor update on: the
standard deviation of θ̂ (:mod:`drift_observer.core.drift_std`).

With ``drift_map.enabled`` (docs/drift-map.md): in ``engine/speed`` (rpm) and
``engine/fuel_mass`` (mg/stroke), sampled on the step grid like the NOx inputs; out
``nox/estimate_map`` on every valid model message (m + Θ̂(n, m_f), or the fallback m + θ̂) and
``nox/drift_map`` (std_msgs/Float64MultiArray, speed-major, NaN for nodes never learned) at
1 Hz and after a reset; the map is checkpointed in ``state_file`` with θ̂.

Services (std_srvs/srv/Trigger): ``~/reset`` (θ̂ back to ``initial_drift``, delay line and
start-up state cleared, checkpoint rewritten) and, with the map, ``~/reset_drift_map`` (the map
back to empty, checkpoint rewritten); both answer what was reset.

The filter steps at the clock times ``t_k = k * sample_period`` with the sampling semantics
of :mod:`drift_observer.core.sampling`, the same as offline ``replay``. On the wall clock a timer
of ``sample_period`` runs the steps and inputs are stamped with the clock on receipt. Under
``use_sim_time`` the node takes ``/clock`` itself (rclpy's own clock subscription is removed:
one invalid message would raise out of the executor) and processes it and the inputs in
their order of arrival (:class:`~drift_observer.ros.live.ArrivalOrder`); see
:mod:`drift_observer.ros.live`. ``use_sim_time`` is read-only after start.

Failure behaviour (each counted in the diagnostics, none stops the node): an input outside
``valid_range`` or non-finite is no sample; a step whose result would not be finite is not
published and θ̂ stays at its last good value; an invalid ``/clock`` message is ignored; a
clock that goes back by up to ``clock_jump_threshold`` is jitter, further is a jump (reset of
the delay line, θ̂ kept); repeated warnings are throttled. A ``state_file`` that is not a
regular file turns persistence off (WARN); one that another process holds (an advisory lock
on ``<state_file>.lock``) stops the start with one line and exit 1, since two nodes writing
one checkpoint lose data; another node with the same fully qualified name makes the
diagnostics ERROR (and is logged once).

Inputs are subscribed best effort by default (sensor-data QoS,
which also matches reliable publishers such as ``ros2 topic pub``); the read-only parameter
``qos_reliability:=reliable`` makes the subscriptions reliable. A sensor sample's time is
its receive time on the node clock, or with the read-only ``sensor_stamp:=source`` (wall
clock only) the DDS source timestamp of the message.

Run it with ``drift-observer node [--ros-args ...]`` or ``ros2 run drift_observer
drift_observer_node [--ros-args ...]``.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import signal
import sys
import time
from collections.abc import Sequence
from types import FrameType
from typing import Any

import rclpy
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import ok, remove_ros_args, try_shutdown

from ..core.params import AUTOSTART_PARAM, NODE_NAME, PARAMS, QOS_PARAM, SENSOR_STAMP_PARAM
from ..errors import CliError, DriftObserverError
from ..io.params_file import read_params_document
from ..io.persistence import StateFileBusy
from .adapter import Adapter
from .diagnostics import DIAGNOSTIC_NAME
from .endpoints import INPUT_DEPTH as INPUT_DEPTH
from .endpoints import SIM_INPUT_DEPTH as SIM_INPUT_DEPTH
from .endpoints import endpoint_mismatches, float64_cdr, input_qos
from .steps import THROTTLE_S as THROTTLE_S

__all__ = [
    "DIAGNOSTIC_NAME",
    "PASS_THROUGH",
    "DriftObserverNode",
    "add_arguments",
    "endpoint_mismatches",
    "float64_cdr",
    "input_qos",
    "main",
    "ros_error_text",
    "run",
]

#: ``drift-observer node`` passes unknown arguments (``--ros-args ...``) through to rclpy.
PASS_THROUGH = True

#: Longest time (s) the spin loop waits before it looks at the stop flag (signal latency).
SPIN_TIMEOUT = 0.1

#: After the managed node's shutdown transition, how long (s) the process still answers
#: ``~/get_state``: nav2's lifecycle manager checks the state after every transition
#: (``finalized`` after shutdown) and logs an error when nobody answers.
FINALIZED_LINGER = 1.0


class DriftObserverNode(Adapter):
    """The ``drift_observer`` node, configured and active from its construction (the
    default). Keyword arguments go to :class:`rclpy.node.Node`; the arguments are those of
    :class:`Adapter`.

    Raises ``ValueError`` if a parameter given at start-up (``-p``, params file, overrides)
    is invalid, and :class:`~drift_observer.io.persistence.StateFileBusy` if another process
    holds the ``state_file``.
    """

    def __init__(self, node_name: str = NODE_NAME, *, params_files: Sequence[str] = (),
                 cli_params: Sequence[str] = (), **kwargs: Any) -> None:
        super().__init__(node_name, params_files=params_files, cli_params=cli_params,
                         **kwargs)
        try:
            self._configure(log_start=False)
            self._activate()
            # Logged from the executor's first wait, not here: rclpy's first log call costs
            # 30-70 ms (inspect walks every module), and made here it would come before the
            # node spins; from a one-shot timer it runs while DDS still matches the inputs.
            self._start_timer = self.create_timer(
                0.0, self._log_start, clock=Clock(clock_type=ClockType.STEADY_TIME))
        except BaseException:
            if self._store is not None:
                self._store.close()
            self.destroy_node()
            raise

    def _log_start(self) -> None:
        """The settings line, once (the one-shot timer of ``__init__``)."""
        self.destroy_timer(self._start_timer)
        self.get_logger().info(self._start_line)


# --------------------------------------------------------------------------- entry points


class _StopFlag:
    """Set by SIGINT/SIGTERM; the spin loop checks it between callbacks."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``drift-observer node``: every argument after ``--ros-args`` goes to rclpy."""
    parser.usage = ("drift-observer node [--lifecycle] [--ros-args -p NAME:=VALUE "
                    "--params-file FILE ...]")
    parser.add_argument("--lifecycle", action="store_true",
                        help="run as a managed (lifecycle) node: it starts unconfigured "
                             "unless -p autostart:=true; drive it with ros2 lifecycle set "
                             "/drift_observer configure|activate|deactivate|cleanup|shutdown")
    parser.epilog = (
        "Parameters: "
        + ", ".join(p.name for p in PARAMS)
        + f", {QOS_PARAM}, {SENSOR_STAMP_PARAM}, use_sim_time, {AUTOSTART_PARAM} (--lifecycle)."
        " Same as 'ros2 run "
        "drift_observer drift_observer_node'."
    )


def run(args: argparse.Namespace) -> int:
    """``drift-observer node [--lifecycle] [--ros-args ...]``."""
    lifecycle = ["--lifecycle"] if getattr(args, "lifecycle", False) else []
    return _run_node(["drift-observer", *lifecycle, *getattr(args, "ros_args", [])])


def ros_error_text(exc: BaseException) -> str:
    """One line from an rcl error: without the C source locations rcl appends
    (``..., at /project/src/rcl/arguments.c:415``) and the generic prefix."""
    text = " ".join(str(exc).split())
    text = re.sub(r",? at \S+\.c:\d+", "", text)
    text = text.removeprefix("Failed to parse ROS arguments: ").strip() or type(exc).__name__
    for what, form in (("parameter override rule", "-p NAME:=VALUE"),
                       ("remap rule", "-r FROM:=TO")):
        if f"parse {what}" in text:
            text += f" (expected {form})"
    return text


def _ros_arguments(argv: list[str]) -> tuple[list[str], list[str]]:
    """The ``--params-file`` paths and the ``-p`` parameter names in ``argv``'s ROS
    arguments (between ``--ros-args`` and ``--`` or the end)."""
    files: list[str] = []
    names: list[str] = []
    inside = False
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg == "--params-file" and i + 1 < len(argv):
            files.append(argv[i + 1])
            i += 1
        elif inside and arg in ("-p", "--param") and i + 1 < len(argv):
            names.append(argv[i + 1].split(":=", 1)[0].rsplit(":", 1)[-1])
            i += 1
        i += 1
    return files, names


def _check_params_files(files: list[str]) -> None:
    """A ``--params-file`` that cannot be read: say why, before rcl opens it (rcl only says
    it cannot open it, blocks forever on a FIFO and expands a YAML alias bomb): the one
    reader's rules (io/safe_read.py: a regular file, capped, safe YAML)."""
    for path in files:
        try:
            read_params_document(path)  # as rcl types it (io/params_file.py)
        except DriftObserverError as exc:
            raise CliError(str(exc), 2) from None


def _split_lifecycle(argv: list[str]) -> tuple[bool, list[str]]:
    """``--lifecycle`` (before ``--ros-args``) taken out of ``argv``."""
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    head = [a for a in argv[:end] if a != "--lifecycle"]
    return len(head) != end, head + argv[end:]


def _spin(node: Adapter, stop: _StopFlag) -> None:
    """Spin until a signal, the context's end or the managed node's finalized state (then
    ``~/get_state`` is still answered for :data:`FINALIZED_LINGER`)."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        with contextlib.suppress(ExternalShutdownException):
            while stop.signal is None and ok() and not getattr(node, "finalized", False):
                executor.spin_once(timeout_sec=SPIN_TIMEOUT)
            linger = time.monotonic() + FINALIZED_LINGER
            while stop.signal is None and ok() and time.monotonic() < linger:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT)
    finally:
        # Its guard conditions destroyed now, while the context is valid: the executor and
        # the node refer to each other, so the garbage collector may reach it only after
        # rclpy's shutdown, whose Executor.__del__ then printed a traceback at exit.
        executor.shutdown(timeout_sec=0)


def _run_node(argv: list[str]) -> int:
    # Bad --ros-args (a malformed -p, an unreadable or invalid params file) make rcl raise
    # from remove_ros_args and init: one line and exit 2, no traceback.
    lifecycle, argv = _split_lifecycle(argv)
    files, names = _ros_arguments(argv)
    _check_params_files(files)
    try:
        stray = remove_ros_args(argv)[1:]
    except RuntimeError as exc:  # rcl's RCLInvalidROSArgsError / RCLError (RuntimeErrors)
        raise CliError(f"invalid ROS arguments: {ros_error_text(exc)}", 2) from None
    if stray:
        raise CliError(
            f"unrecognized arguments: {' '.join(stray)} (ROS arguments go after --ros-args)", 2
        )
    # Our own signal handlers (not rclpy's, which would invalidate the context before the
    # final checkpoint and log): the loop below notices the flag within SPIN_TIMEOUT.
    stop = _StopFlag()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        except RuntimeError as exc:  # rcl's RCLError for bad --ros-args
            raise CliError(f"invalid ROS arguments: {ros_error_text(exc)}", 2) from None
        node: Adapter | None = None
        try:
            try:
                if lifecycle:
                    from .managed import ManagedDriftObserverNode  # rclpy.lifecycle: 26 ms

                    managed = ManagedDriftObserverNode(params_files=files, cli_params=names)
                    node = managed
                    if managed.autostart:
                        managed.start()
                else:
                    node = DriftObserverNode(params_files=files, cli_params=names)
            except StateFileBusy as exc:
                raise CliError(str(exc)) from None
            except ValueError as exc:
                raise CliError(f"invalid parameter: {exc}") from None
            _spin(node, stop)
            if stop.signal is not None:
                node.get_logger().info(
                    f"{signal.Signals(stop.signal).name} received, shutting down"
                )
            return 0
        finally:
            if lifecycle and node is not None and not getattr(node, "finalized", True):
                with contextlib.suppress(Exception):  # final checkpoint, whatever the state
                    node.trigger_shutdown()  # type: ignore[attr-defined]
            if node is not None:
                node.close()
                node.destroy_node()
            try_shutdown()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``drift_observer_node`` (what ``ros2 run`` starts)."""
    args = list(sys.argv if argv is None else ["drift_observer_node", *argv])
    try:
        return _run_node(args)
    except CliError as exc:
        print(f"drift_observer_node: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
