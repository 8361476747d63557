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
``qos_reliability:=reliable`` makes the subscriptions reliable.

Run it with ``drift-observer node [--ros-args ...]`` or ``ros2 run drift_observer
drift_observer_node [--ros-args ...]``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import re
import signal
import struct
import sys
import time
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ROSClock
from rclpy.clock_type import ClockType
from rclpy.duration import Infinite
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
)
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.time import Time
from rclpy.utilities import ok, remove_ros_args, try_shutdown
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger  # type: ignore[import-untyped]

from ..core.drift_map import map_array
from ..core.params import (
    AUTOSTART_PARAM,
    NODE_NAME,
    NODE_ONLY_PARAMS,
    PARAMS,
    QOS_PARAM,
    SPECS,
    Params,
    ParamSpec,
)
from ..core.pipeline import MapConfig
from ..core.topics import (
    ALIGNED_TOPIC,
    CLOCK_TOPIC,
    DIAGNOSTICS_TOPIC,
    DRIFT_MAP_TOPIC,
    DRIFT_STD_TOPIC,
    DRIFT_TOPIC,
    ESTIMATE_MAP_TOPIC,
    ESTIMATE_TOPIC,
    FUEL_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    SPEED_TOPIC,
)
from ..errors import CliError, DriftObserverError
from ..io.map_file import load_map
from ..io.params_file import load_params_yaml, params_file_sections, unknown_names_text
from ..io.persistence import LoadResult, StateFileBusy, StateStore, copy_aside
from ..io.safe_read import read_yaml
from .live import (
    CLOCK,
    FUEL,
    MODEL,
    SENSOR,
    SPEED,
    ArrivalOrder,
    LiveObserver,
    StepOutputs,
    Throttle,
)

__all__ = [
    "DIAGNOSTIC_NAME",
    "PASS_THROUGH",
    "DriftObserverNode",
    "add_arguments",
    "endpoint_mismatches",
    "float64_cdr",
    "input_qos",
    "main",
    "run",
]

#: ``drift-observer node`` passes unknown arguments (``--ros-args ...``) through to rclpy.
PASS_THROUGH = True

#: Task part of the diagnostic status name, ``"<fully qualified node name>: NOx drift observer"``.
DIAGNOSTIC_NAME = "NOx drift observer"

#: Depth of the input subscriptions' queues on the wall clock (a message is stamped when its
#: callback runs, so a backlog has no use).
INPUT_DEPTH = 10
#: ... and under sim time, where every message is stamped with the /clock value that arrived
#: before it, so a backlog is processed exactly: a keep-last queue of 10 lost messages
#: whenever the node fell ten messages behind (a loaded machine, the first steps), and live
#: then differed from replay. 1000 messages is 10 s of a 100 Hz input (a few tens of kB).
SIM_INPUT_DEPTH = 1000
#: No QoS event callbacks on the node's publishers and subscriptions. rclpy's defaults (an
#: incompatible-QoS and an incompatible-type warning) are two waitables per endpoint that the
#: executor walks in Python on every wake-up: at 1 kHz model input they took 14 % of a core
#: (52 -> 38 %) with the map off and 21 % with it on. The node finds the same mismatches in
#: the graph once a second instead (:func:`endpoint_mismatches`), and names the other node.
_NO_PUB_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)
_NO_SUB_EVENTS = SubscriptionEventCallbacks(use_default_callbacks=False)
#: :func:`float64_cdr`: the CDR little-endian encapsulation header (bytes 00 01 00 00) and a
#: double right after it (aligned: CDR aligns relative to the end of the header).
_CDR_LE = 0x0100
_F64_CDR = struct.Struct("<Id").pack
#: Longest time (s) the spin loop waits before it looks at the stop flag (signal latency).
SPIN_TIMEOUT = 0.1
#: Wall-clock period (s) of /diagnostics, the state_file checkpoint and the graph check.
DIAGNOSTICS_PERIOD = 1.0
#: Depth of the node's own /clock subscription (sim time; best effort, so it matches both
#: best-effort and reliable clock publishers). Deep, so no update is lost while busy (a
#: lost update would stamp the input after it with the previous clock value).
CLOCK_DEPTH = 1000
#: Repeated warnings of one kind (clock jitter, jumps, invalid /clock) at most this often (s).
THROTTLE_S = 10.0

_USE_SIM_TIME = "use_sim_time"
_READ_ONLY_AFTER_START = "is read-only: it is set at start-up only"
_DOUBLE_PARAMS = frozenset(p.name for p in PARAMS if p.type is float)
_ARRAY_PARAMS = frozenset(p.name for p in PARAMS if p.type in (tuple, list))


def input_qos(reliability: str = "best_effort", depth: int = INPUT_DEPTH) -> QoSProfile:
    """QoS of the input subscriptions: keep last ``depth``, volatile, best effort or
    reliable. A best-effort subscription matches both best-effort and reliable publishers."""
    if reliability not in ("best_effort", "reliable"):
        raise ValueError(
            f"{QOS_PARAM} must be 'best_effort' or 'reliable', got {reliability!r}"
        )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=(
            ReliabilityPolicy.BEST_EFFORT
            if reliability == "best_effort"
            else ReliabilityPolicy.RELIABLE
        ),
        durability=DurabilityPolicy.VOLATILE,
    )


def _descriptor(spec: ParamSpec, params: Params) -> ParameterDescriptor:
    """The descriptor of a parameter: ``[unit]`` first in the description (numbers), the
    closed hull of the domain as a FloatingPointRange, the exact domain (open ends) once in
    ``additional_constraints``."""
    unit = spec.unit or "-"
    d = ParameterDescriptor(read_only=spec.read_only)
    if spec.type in (float, tuple, list):
        d.description = f"[{unit}] {spec.description}"
    else:
        d.description = spec.description
    b = params.bounds(spec.name)
    if b is not None:
        d.floating_point_range = [FloatingPointRange(from_value=b.lo, to_value=b.hi, step=0.0)]
        text = b.text() + (f" {spec.unit}" if spec.unit else "")
        notes = []
        excluded = b.excluded()
        if excluded:
            notes.append(f"{' and '.join(excluded)} {'is' if len(excluded) == 1 else 'are'} "
                         "excluded")
        if b.note:
            notes.append(f"bounds from {b.note}")
        d.additional_constraints = text + (f": {'; '.join(notes)}" if notes else "")
    elif spec.type is tuple:
        d.additional_constraints = f"[lo, hi] {spec.unit}: two finite numbers, lo < hi"
    elif spec.type is list:
        d.additional_constraints = (f"{spec.unit}: at least 2 finite, strictly increasing "
                                    "values")
    elif spec.name == "state_file":
        d.additional_constraints = ("a regular file or a path not yet there; empty = no "
                                    "persistence")
    return d


class _Rejected(Parameter):  # type: ignore[misc]
    """A parameter of a set that failed validation: it carries the current value (so rclpy's
    own type and range checks pass) and the reason, which the on-set callback returns.
    So every rejection has the one wording of :mod:`drift_observer.core.params`."""

    def __init__(self, name: str, current: Any, reason: str) -> None:
        super().__init__(name, value=current)
        self.reason = reason


def _override_type_error(exc: InvalidParameterTypeException) -> str:
    """One line for rclpy's rejection of a mistyped override it declares itself
    (``use_sim_time:=hello``)."""
    text = str(exc)
    m = re.search(r"parameter '([^']+)' to '(.*)' of type '(\w+)'", text)
    if m is None:
        return text
    name, value, kind = m.groups()
    return f"{name} must be true or false (bool), got {kind.lower()}: {value!r}"


def _drop_rclpy_clock_subscription(node: Node) -> None:
    """Sim time: remove the /clock subscription rclpy's TimeSource made (rclpy 7.1, Jazzy),
    so that only the node's own, validating one sees /clock. rclpy's raises out of the
    executor on an invalid message (sec < 0) and would end the node.

    Public API only (the node's subscriptions and their topics). The node sets its ROS
    clock from the valid /clock values itself. If a later rclpy no longer subscribes here,
    nothing is removed and nothing changes.
    """
    for sub in list(node.subscriptions):
        if sub.topic_name == CLOCK_TOPIC:
            node.destroy_subscription(sub)


def float64_cdr(value: float) -> bytes:
    """A ``std_msgs/Float64`` as its serialized form (CDR, little endian: the encapsulation
    header ``00 01 00 00`` and the double), what ``serialize_message(Float64(data=value))``
    gives. Published as is, it skips rclpy's conversion of a message object: 11.5 instead of
    17 µs of CPU a publish, on the 1 kHz path (``nox/estimate``, ``nox/estimate_map``)."""
    return _F64_CDR(_CDR_LE, value)


def _type_name(msg_type: Any) -> str:
    """``pkg/msg/Name`` of a generated message class, as the ROS graph names it."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


def _comparable(qos: QoSProfile) -> QoSProfile:
    """``qos`` as its endpoint runs with it, for ``qos_check_compatible``: unset durations
    (0: no deadline, lifespan or lease) as the graph reports them, infinite (an unset deadline
    against an infinite one reads as "subscription has a deadline, but publisher does not"),
    and the system-default liveliness as the middleware's, automatic (else a manual-liveliness
    peer, which cannot match, is only a warning)."""
    out = copy.copy(qos)
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        if getattr(out, name).nanoseconds == 0:
            setattr(out, name, Infinite)
    if out.liveliness == LivelinessPolicy.SYSTEM_DEFAULT:
        out.liveliness = LivelinessPolicy.AUTOMATIC
    return out


#: The node name the graph gives an endpoint whose node it does not know (yet, or a plain
#: DDS participant).
_UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"


def endpoint_mismatches(node: Node, inputs: Sequence[tuple[str, Any]],
                        outputs: Sequence[tuple[str, Any]]) -> list[str]:
    """The other nodes' publishers of ``inputs`` (subscriptions) and subscribers of ``outputs``
    (publishers) that cannot match them: another message type, or QoS that
    ``qos_check_compatible`` calls an error. Each entity comes with the topic it was created
    with (the graph query remaps it, as it remapped the entity's). One text per endpoint,
    naming the node, the topic and the reason (what rclpy's default incompatible-QoS/-type
    callbacks say, without the node's name, and at a cost per executor wake-up)."""
    found: list[str] = []
    for (name, ours), is_input in ([(e, True) for e in inputs]
                                   + [(e, False) for e in outputs]):
        topic = ours.topic_name
        want = _type_name(ours.msg_type)
        mine = _comparable(ours.qos_profile)
        if is_input:
            infos = node.get_publishers_info_by_topic(name)
            verb, gets = "publishes", "none of its messages reach this node"
        else:
            infos = node.get_subscriptions_info_by_topic(name)
            verb, gets = "subscribes to", "it gets none of this node's messages"
        for info in infos:
            if info.node_name == _UNKNOWN_NODE:
                who = "a DDS participant without a ROS node name"
            else:
                who = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
            if info.topic_type != want:
                why = f"as {info.topic_type}, not {want}"
            else:
                theirs = _comparable(info.qos_profile)
                compat, reason = qos_check_compatible(*((theirs, mine) if is_input
                                                        else (mine, theirs)))
                if compat != QoSCompatibility.ERROR:
                    continue
                why = f"with incompatible QoS ({reason.strip().rstrip(';')})"
            found.append(f"{who} {verb} {topic} {why}: {gets}")
    return found


def _take_pending(sub: Subscription) -> list[tuple[Any, dict[str, int]]]:
    """Every message ``sub`` has received and the executor has not taken yet, with its info.

    The one private rclpy use of the package (checked against rclpy 7.1, ROS 2 Jazzy; see
    test_node_live.py): ``sub.handle.take_message``, what the executor itself calls. rclpy
    has no public "take everything pending"; the executor hands over one message per
    subscription and wait, in no particular order. If the call is missing
    (:data:`CAN_TAKE_PENDING` false), the node processes each message as the executor
    hands it over (its reception time still orders a batch).
    """
    got: list[tuple[Any, dict[str, int]]] = []
    with sub.handle:
        while True:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return got
            got.append(taken)


class _Adapter(Node):  # type: ignore[misc]
    """The adapter of the ``drift_observer`` node, shared by the plain node
    (:class:`DriftObserverNode`) and the managed one (:class:`ManagedDriftObserverNode`).

    Its life has the phases of a ROS 2 managed node, each one method here; the plain node
    runs the first two at construction, the managed node on its lifecycle transitions:

    * :meth:`_configure`: parameters declared and validated (first time: from the start-up
      values; again after a cleanup: their current values), the state restored from
      ``state_file``, publishers, services, parameter callbacks;
    * :meth:`_activate`: subscriptions and timers: inputs are taken, steps run, outputs and
      diagnostics go out;
    * :meth:`_deactivate`: subscriptions and timers removed (no step, no output), a
      checkpoint written;
    * :meth:`_release`: final checkpoint, the state file's lock released, publishers and
      services destroyed (parameters stay declared, with their values).

    Keyword arguments go to :class:`rclpy.node.Node`.

    Args:
        node_name: the node's name.
        params_files: the ``--params-file`` files the process was started with: an unknown
            name in this node's section of one is an error (as for ``replay --params``).
        cli_params: the names given with ``-p NAME:=VALUE`` (unknown ones are warned about).
    """

    def __init__(self, node_name: str = NODE_NAME, *, params_files: Sequence[str] = (),
                 cli_params: Sequence[str] = (), **kwargs: Any) -> None:
        given = [*cli_params, *(p.name for p in kwargs.get("parameter_overrides") or ())]
        try:
            super().__init__(node_name, **kwargs)
        except InvalidParameterTypeException as exc:
            raise ValueError(_override_type_error(exc)) from None
        self._store: StateStore | None = None
        self._params_files = tuple(params_files)
        self._given = tuple(given)
        self._declared = False
        self._configured = False
        self._pubs: list[Any] = []
        self._subs: list[tuple[int, Subscription]] = []
        #: The topic each publisher and subscription was created with (before remapping):
        #: what the graph queries take (they remap it themselves).
        self._topic_of: dict[Any, str] = {}
        self._timers: list[Any] = []
        self._triggers: dict[str, Any] = {}
        self._fqn = self.get_fully_qualified_name()
        self._sim = bool(self.get_parameter(_USE_SIM_TIME).value)
        if self._sim:
            _drop_rclpy_clock_subscription(self)

    def _publisher(self, msg_type: Any, topic: str) -> Any:
        """An output publisher, its topic as given kept for the graph check."""
        pub = self._new_publisher(msg_type, topic)
        self._topic_of[pub] = topic
        return pub

    def _new_publisher(self, msg_type: Any, topic: str) -> Any:
        """(The managed node's are lifecycle publishers.)"""
        return self.create_publisher(msg_type, topic, 10, event_callbacks=_NO_PUB_EVENTS)

    def _destroy_publisher(self, pub: Any) -> None:
        self.destroy_publisher(pub)

    def _report_sections(self, path: str) -> None:
        """Say which sections of a params file apply to this node (INFO), or WARN that none
        does, naming the sections the file has: a file keyed ``drift_observer:`` does not
        reach ``/bench1/drift_observer``, and the node would silently run on defaults."""
        applied, sections = params_file_sections(path, self._fqn)
        log = self.get_logger()
        if applied:
            log.info(f"params file {path}: section(s) {', '.join(applied)} apply to "
                     f"{self._fqn}")
        else:
            log.warning(f"params file {path} has no section that applies to {self._fqn} "
                        f"(its sections: {', '.join(sections) or 'none'}); key it '/**:' or "
                        f"'{self._fqn}:'")

    def _configure(self, log_start: bool = True) -> None:
        """Parameters, state restore, publishers, services (see the class); the INFO line of
        the settings unless not ``log_start`` (then it is ``_start_line``)."""
        log = self.get_logger()
        file_values: dict[str, Any] = {}
        for path in self._params_files:  # one rule with replay: typos in this node's section
            file_values.update(load_params_yaml(path, self._fqn, require_section=False))
            if not self._declared:
                self._report_sections(path)
        params, reliability = self._declare_parameters(self._given, file_values)
        self._reliability = reliability
        self._throttle = Throttle(THROTTLE_S)

        self._store = StateStore(params.state_file, params.drift_bound)
        # A missing directory is said once, here; checkpoints then fail with the same words
        # (not logged again) until it exists.
        self._logged_error = StateStore.directory_missing(params.state_file)
        if self._logged_error:
            log.warning(self._logged_error)
        restored = self._restore()
        self._live = LiveObserver(params, initial_drift=restored.drift, sim_time=self._sim)
        if restored.status == "ok" and not self._live.pipeline.restore_drift_std(
                restored.extra.get("drift_std")):
            log.info("drift_std starts again (the checkpoint has none for this a and "
                     "noise_ratio)")
        self._start_map(params, restored)
        self._live.on_jump = self._on_jump
        self._live.on_jitter = self._on_jitter
        self._duplicates = 1
        self._mismatches: set[str] = set()  # said (in the log, and while they last)
        self._mismatch_seen: set[str] = set()  # found by the last check

        self._pub_estimate = self._publisher(Float64, ESTIMATE_TOPIC)
        self._pub_drift = self._publisher(Float64, DRIFT_TOPIC)
        self._pub_aligned = self._publisher(Float64, ALIGNED_TOPIC)
        self._pub_diag = self._publisher(DiagnosticArray, DIAGNOSTICS_TOPIC)
        self._pub_std = self._publisher(Float64, DRIFT_STD_TOPIC)
        self._pubs = [self._pub_estimate, self._pub_drift, self._pub_aligned, self._pub_diag,
                      self._pub_std]
        self._map_on = params.drift_map_enabled
        if self._map_on:
            self._pub_estimate_map = self._publisher(Float64, ESTIMATE_MAP_TOPIC)
            self._pub_map = self._publisher(Float64MultiArray, DRIFT_MAP_TOPIC)
            self._pubs += [self._pub_estimate_map, self._pub_map]
        self._now = self.get_clock().now
        self._arrivals = ArrivalOrder(self._live)
        # Services, by name; ~/reset_drift_map with the map.
        services: list[tuple[str, Callable[[Any, Any], Any]]] = [("~/reset", self._on_reset)]
        if self._map_on:
            services.append(("~/reset_drift_map", self._on_reset_map))
        self._triggers = {
            name: self.create_service(Trigger, name, handler) for name, handler in services
        }
        if not self._declared:
            self.add_pre_set_parameters_callback(self._pre_set)
            self.add_on_set_parameters_callback(self._validate_set)
            self.add_post_set_parameters_callback(self._apply_set)
            self._declared = True
        self._configured = True
        self._diag_name = f"{self._fqn}: {DIAGNOSTIC_NAME}"
        k1, k2 = self._live.observer.gain
        self._start_line = (
            f"a={params.a:g} tau={params.tau:g} s (d={params.delay_steps}) "
            f"noise_ratio={params.noise_ratio:g} -> k1={k1:.6g} k2={k2:.6g}; "
            f"sample_period={params.sample_period:g} s; inputs {reliability}; "
            f"{'sim time (/clock)' if self._sim else 'wall clock'}; "
            f"drift={self._live.drift:g} ppm"
            + ("" if (lr := self._live.pipeline.learner) is None else
               f"; drift map {lr.map.shape[0]} x {lr.map.shape[1]}, "
               f"{int(lr.map.learned.sum())} node(s) learned")
        )
        if log_start:
            log.info(self._start_line)

    def _activate(self) -> None:
        """Subscriptions and timers: inputs, steps, outputs and diagnostics live."""
        log = self.get_logger()
        qos = input_qos(self._reliability, SIM_INPUT_DEPTH if self._sim else INPUT_DEPTH)
        self._subs = []
        if self._sim:  # /clock and the inputs in their order of arrival (module docs)
            self._subs.append((CLOCK, self._subscribe(
                ClockMsg, CLOCK_TOPIC, self._on_clock,
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=CLOCK_DEPTH,
                           reliability=ReliabilityPolicy.BEST_EFFORT))))
        self._subs.append((MODEL, self._subscribe(Float64, MODEL_TOPIC, self._on_model, qos)))
        self._subs.append((SENSOR, self._subscribe(Float64, SENSOR_TOPIC, self._on_sensor, qos)))
        if self._map_on:
            self._subs.append((SPEED, self._subscribe(Float64, SPEED_TOPIC, self._on_speed,
                                                      qos)))
            self._subs.append((FUEL, self._subscribe(Float64, FUEL_TOPIC, self._on_fuel, qos)))
        self._drain = all(callable(getattr(s.handle, "take_message", None)) for _, s in self._subs)
        if self._sim and not self._drain:
            log.info("this rclpy cannot take pending messages: sim-time inputs are ordered "
                     "per executor batch only")
        self._timers = []
        if not self._sim:
            self._timers.append(self.create_timer(self._live.params.sample_period,
                                                  self._on_step))
        self._timers.append(self.create_timer(
            DIAGNOSTICS_PERIOD, self._on_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME)
        ))

    def _stop_io(self) -> None:
        for _, sub in self._subs:
            self._topic_of.pop(sub, None)
            self.destroy_subscription(sub)
        self._subs = []
        for timer in self._timers:
            self.destroy_timer(timer)
        self._timers = []

    def _deactivate(self) -> None:
        """No more inputs, steps or outputs; a checkpoint."""
        self._stop_io()
        store = self._store
        if store is not None and store.path and self.checkpoint(force=True):
            self.get_logger().info(f"checkpoint written: drift {self._live.drift:g} ppm -> "
                                   f"{store.path}")

    def _release(self) -> None:
        """Final checkpoint, state file released, publishers and services destroyed."""
        self._stop_io()
        self.close()
        self._store = None
        for pub in self._pubs:
            self._topic_of.pop(pub, None)
            self._destroy_publisher(pub)
        self._pubs = []
        for srv in self._triggers.values():
            self.destroy_service(srv)
        self._triggers = {}
        self._configured = False


    # ----------------------------------------------------------------- parameters

    def _start_value(self, name: str) -> Any:
        """The value given for ``name`` at start-up (override, params file), None if none:
        read through a temporary dynamically typed declaration (public API)."""
        self.declare_parameter(name, descriptor=ParameterDescriptor(dynamic_typing=True))
        value = self.get_parameter(name).value
        self.undeclare_parameter(name)
        return value

    def _declare_parameters(self, given: Sequence[str],
                            file_values: dict[str, Any] | None = None) -> tuple[Params, str]:
        """Validate the start-up values (overrides or defaults), then declare them.

        A value rcl cannot type (an empty list, ``-p NAME:=[]`` or ``NAME: []`` in a params
        file) reaches rclpy as "not set"; it is validated as given (the params file's value,
        else ``[]``), so the node refuses it with replay's words instead of starting with the
        default."""
        if self._declared:  # configured again (managed node): the current values
            values = {name: self.get_parameter(name).value for name in SPECS}
            return Params.create(**values), str(self.get_parameter(QOS_PARAM).value)
        unknown = sorted({n for n in given if n not in SPECS and n not in NODE_ONLY_PARAMS})
        if unknown:
            # -p applies to every node of the process: a warning, not an error (a params
            # file's section for this node is checked strictly, see _setup).
            self.get_logger().warning(
                f"ignoring unknown parameter(s) {unknown_names_text(unknown)} (not declared by "
                "this node)"
            )
        values = {name: self._start_value(name) for name in SPECS}
        file_values = file_values or {}
        for name in SPECS:
            if values[name] is None and name in given:  # -p NAME:=[]
                values[name] = []
            elif values[name] is None and name in file_values:
                values[name] = file_values[name]
        params = Params.create(**{k: v for k, v in values.items() if v is not None})
        reliability = self._start_value(QOS_PARAM)
        if reliability is None:
            reliability = "best_effort"
        input_qos(reliability)  # validates
        for spec in PARAMS:
            value = params.value(spec.name)
            self.declare_parameter(
                spec.name,
                list(value) if spec.type in (tuple, list) else value,
                _descriptor(spec, params),
                ignore_override=True,
            )
        self.declare_parameter(
            QOS_PARAM,
            reliability,
            ParameterDescriptor(
                description=(
                    "QoS reliability of the nox/model and nox/sensor subscriptions: "
                    "'best_effort' (default; also matches reliable publishers) or 'reliable'."
                ),
                read_only=True,
                additional_constraints="one of: best_effort, reliable",
            ),
            ignore_override=True,
        )
        return params, reliability

    def _check_set(self, parameters: list[Parameter]) -> str:
        """Why a set of parameters must be rejected ("" if it may go on)."""
        changes = {p.name: p.value for p in parameters if p.name in SPECS}
        for p in parameters:
            if p.name != _USE_SIM_TIME:
                continue
            if not isinstance(p.value, bool):
                return (f"{_USE_SIM_TIME} must be true or false (bool), got "
                        f"{type(p.value).__name__} {p.value!r}")
            if p.value != self._sim:
                return f"{_USE_SIM_TIME} {_READ_ONLY_AFTER_START} (restart the node with -p " \
                       f"{_USE_SIM_TIME}:={'true' if p.value else 'false'})"
        if not changes:
            return ""
        try:
            new = self._live.check_update(**changes)
            if self._store is not None and new.state_file != self._live.params.state_file:
                self._store.check(new.state_file)
        except ValueError as exc:  # includes StateFileBusy (an InputError)
            return str(exc)
        except Exception as exc:  # a bug: still a rejection with a reason, never a crash
            return f"{', '.join(sorted(changes))}: cannot be applied ({type(exc).__name__}: {exc})"
        return ""

    def _pre_set(self, parameters: list[Parameter]) -> list[Parameter]:
        """Coerce, then validate the whole set with the rules of core.params (before rclpy's
        own descriptor checks, so that every rejection has one wording)."""
        out = []
        for p in parameters:
            # An integer for a double (``ros2 param set ... 2``) is a double.
            if p.name in _DOUBLE_PARAMS and p.type_ == Parameter.Type.INTEGER:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            elif p.name in _ARRAY_PARAMS and p.type_ == Parameter.Type.INTEGER_ARRAY:
                p = Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
            out.append(p)
        reason = self._check_set(out)
        if not reason:
            return out
        return [_Rejected(p.name, self.get_parameter(p.name).value, reason)
                if self.has_parameter(p.name) else p for p in out]

    def _validate_set(self, parameters: list[Parameter]) -> SetParametersResult:
        """Return the reason :meth:`_pre_set` found (nothing is applied here)."""
        for p in parameters:
            if isinstance(p, _Rejected):
                return SetParametersResult(successful=False, reason=p.reason)
        return SetParametersResult(successful=True)

    def _apply_set(self, parameters: list[Parameter]) -> None:
        """Apply an accepted change (:meth:`_apply`). Nothing raises out of it: rclpy would
        end the node (an exception in a post-set callback leaves the executor). The set was
        checked in full by :meth:`_check_set`, so this is defence in depth."""
        try:
            self._apply(parameters)
        except Exception as exc:
            names = ", ".join(sorted(p.name for p in parameters))
            self.get_logger().error(f"parameters {names} not applied: "
                                    f"{type(exc).__name__}: {exc}")

    def _apply(self, parameters: list[Parameter]) -> None:
        """Apply an accepted change from the next step on; θ̂ is kept. Only real changes
        are logged (``param load`` of a dump sets every parameter to its value)."""
        changes = {p.name: p.value for p in parameters if p.name in SPECS}
        if not changes:
            return
        old = self._live.params
        params = self._live.update(**changes)  # checked by _check_set: cannot fail
        if params.state_file != old.state_file and self._store is not None:
            try:
                self._store.set_path(params.state_file)
            except StateFileBusy as exc:  # taken between the check and now
                self.get_logger().error(f"{exc}: checkpoints keep going to {old.state_file}")
            else:
                self._logged_error = StateStore.directory_missing(params.state_file)
                if self._logged_error:
                    self.get_logger().warning(self._logged_error)
                elif self._store.problem:
                    self.get_logger().warning(
                        f"state_file: {self._store.problem}: not read or written (no "
                        "persistence)")
        real = {k: params.value(k) for k in changes if params.value(k) != old.value(k)}
        if not real:
            return
        k1, k2 = self._live.observer.gain
        text = ", ".join(f"{k}={v!r}" for k, v in real.items())
        self.get_logger().info(
            f"parameters changed: {text} -> d={params.delay_steps} k1={k1:.6g} k2={k2:.6g}"
        )

    # ----------------------------------------------------------------- persistence

    def _restore(self) -> LoadResult:
        store = self._store
        assert store is not None
        if not store.path:
            return LoadResult("missing")
        log = self.get_logger()
        result = store.load()  # StateFileBusy: another node holds it
        if store.read_only:  # a read-only or full disk: restored, not written
            log.warning(f"state_file {store.path}: {store.read_only}; its checkpoint is read, "
                        "none is written until the disk takes writes")
        if store.removed_orphans:
            log.info(f"removed {len(store.removed_orphans)} orphan temporary file(s) of a "
                     f"killed checkpoint writer beside {store.path}")
        if result.status == "ok":
            log.info(f"restored drift {result.drift:g} ppm from {store.path}")
            return result
        if result.status == "corrupt":
            where = f"kept aside as {result.moved_to}" if result.moved_to else "left in place"
            log.warning(
                f"state file {store.path} is corrupt ({result.reason}); {where}; "
                "starting from initial_drift"
            )
        elif result.status == "unusable":
            log.warning(f"state_file: {result.reason}: not read or written (no persistence)")
        else:
            log.info(f"no checkpoint at {store.path} yet; starting from initial_drift")
        return result

    def _start_map(self, params: Params, restored: LoadResult) -> None:
        """The map to start from (with ``drift_map.enabled``): the checkpoint's, else
        ``drift_map.file``, else empty. A checkpoint map on another grid (or corrupt) is
        copied aside with a WARN; a ``drift_map.file`` that cannot be used is a WARN. Either
        way the node runs (with the next source, or an empty map)."""
        pipe = self._live.pipeline
        if pipe.learner is None:
            return
        log = self.get_logger()
        store = self._store
        assert store is not None
        data = restored.extra.get("drift_map") if restored.status == "ok" else None
        if data is not None:
            try:
                pipe.restore_map(data)
            except ValueError as exc:
                aside = copy_aside(store.path, "map-aside")
                where = f"copied aside as {aside}" if aside else "could not be copied aside"
                log.warning(f"state file {store.path}: its drift map is not used ({exc}); "
                            f"{where}")
            else:
                log.info(f"restored the drift map ({int(pipe.learner.map.learned.sum())} "
                         f"node(s) learned) from {store.path}")
                return
        if not params.drift_map_file:
            return
        try:
            dm = load_map(MapConfig.from_params(params), params.drift_map_file)
        except ValueError as exc:  # one line naming the file (safe_read, map_file)
            log.warning(f"drift_map.file: {exc}; starting with an empty map")
        except OSError as exc:
            log.warning(f"drift_map.file {params.drift_map_file}: cannot read: "
                        f"{exc.strerror or exc}; starting with an empty map")
        else:
            pipe.restore_map({"map": dm.to_dict()})
            log.info(f"drift map from {params.drift_map_file} "
                     f"({int(dm.learned.sum())} node(s) learned)")

    def checkpoint(self, force: bool = False) -> bool:
        """Write θ̂ to ``state_file`` if set (and changed, unless ``force``)."""
        store = self._store
        assert store is not None
        p = self._live.params
        state = self._live.pipeline.to_checkpoint()
        extra = {"a": p.a, "tau": p.tau, "noise_ratio": p.noise_ratio, "node": self._fqn,
                 "drift_std": state["drift_std"]}
        if "drift_map" in state:
            extra["drift_map"] = state["drift_map"]
        # With the map the state changes even while θ̂ does not (it is learning).
        written = store.save(self._live.drift, extra, force=force or self._map_on)
        if store.last_error != self._logged_error:  # say each problem once, and its end
            if store.last_error:
                self.get_logger().warning(store.last_error)
            else:
                self.get_logger().info(f"checkpoints written again to {store.path}")
            self._logged_error = store.last_error
        return written

    # ----------------------------------------------------------------- callbacks

    def _subscribe(self, msg_type: Any, topic: str,
                   callback: Callable[[Any, dict[str, int]], None],
                   qos: QoSProfile) -> Subscription:
        """A subscription whose callback also gets the message info (reception time)."""
        # rclpy passes (msg, info) to a two-argument callback; its annotation knows one only.
        sub = self.create_subscription(msg_type, topic, callback, qos,  # type: ignore[arg-type]
                                       event_callbacks=_NO_SUB_EVENTS)
        self._topic_of[sub] = topic
        return sub

    def _on_model(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(MODEL, msg, info)
            return
        estimate = self._live.on_model(self._now().nanoseconds, msg.data)
        if estimate is None:  # no sample: no estimate (counted)
            return
        self._pub_estimate.publish(float64_cdr(estimate))
        if self._map_on:
            em = self._live.estimate_map(msg.data)
            if em is not None:
                self._pub_estimate_map.publish(float64_cdr(em))

    def _on_speed(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(SPEED, msg, info)
            return
        self._live.on_speed(self._now().nanoseconds, msg.data)

    def _on_fuel(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(FUEL, msg, info)
            return
        self._live.on_fuel(self._now().nanoseconds, msg.data)

    def _on_sensor(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(SENSOR, msg, info)
            return
        self._live.on_sensor(self._now().nanoseconds, msg.data)

    def _on_clock(self, msg: ClockMsg, info: dict[str, int]) -> None:
        self._take_arrivals(CLOCK, msg, info)

    def _add_arrival(self, kind: int, msg: Any, info: dict[str, int]) -> None:
        if kind != CLOCK:
            self._arrivals.add(kind, info["received_timestamp"], msg.data)
            return
        clock = self._live.clock
        assert clock is not None
        t = clock.accept(msg.clock.sec, msg.clock.nanosec, time.monotonic_ns())
        if t is None:
            self._warn("clock_invalid", f"ignoring invalid /clock message {clock.last_invalid} "
                                        f"({clock.invalid} so far)")
            return
        self._arrivals.add(CLOCK, info["received_timestamp"], t)

    def _take_arrivals(self, kind: int, msg: Any, info: dict[str, int]) -> None:
        """Sim time: this message and every one already received on /clock and the inputs
        (the executor hands over one per subscription and wait, in no particular order),
        applied in arrival order; publish the estimates and the steps.

        The subscriptions are drained one after the other, so a message can arrive on one
        already drained while a later one is taken from the next: an input taken without the
        /clock update that arrived just before it would be stamped with the previous clock
        value (used one step early). So the drain is repeated until a whole pass finds
        nothing: every message received before the newest one taken is then in the batch
        (the middleware makes messages takeable in the order they are received)."""
        self._add_arrival(kind, msg, info)
        if self._drain:
            took = True
            while took:
                took = False
                for k, sub in self._subs:
                    for m, i in _take_pending(sub):
                        self._add_arrival(k, m, i)
                        took = True
        estimates, out = self._arrivals.process()
        for e in estimates:
            self._pub_estimate.publish(float64_cdr(e))
        if self._map_on:
            for e in self._arrivals.map_estimates:
                self._pub_estimate_map.publish(float64_cdr(e))
        self._publish_steps(out)
        clock = self._live.clock
        ros_clock = self.get_clock()
        if clock is not None and clock.latest_ns is not None and isinstance(ros_clock, ROSClock):
            # The node's ROS clock follows the valid /clock values (parameter events etc.).
            ros_clock.set_ros_time_override(
                Time(nanoseconds=clock.latest_ns, clock_type=ClockType.ROS_TIME))

    def _on_step(self) -> None:
        now = self._now().nanoseconds
        if now == 0:
            return
        self._publish_steps(self._live.tick(now))

    def _publish_steps(self, out: StepOutputs) -> None:
        """Per step: nox/drift, nox/estimate_aligned and nox/drift_std, each where it is
        finite (an aligned value of a rejected step, a std before the first sensor update,
        are not published: the node publishes no NaN)."""
        if out.drift:
            d, al, sd = Float64(), Float64(), Float64()
            for drift, aligned, std in zip(out.drift, out.aligned, out.drift_std):
                d.data = drift
                self._pub_drift.publish(d)
                if aligned == aligned:
                    al.data = aligned
                    self._pub_aligned.publish(al)
                if std == std:
                    sd.data = std
                    self._pub_std.publish(sd)

    def publish_map(self) -> None:
        """nox/drift_map: the map as it is now (layout in :func:`map_array`)."""
        lr = self._live.pipeline.learner
        if lr is None:
            return
        dims, data = map_array(lr.map)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=lab, size=n, stride=st)
                          for lab, n, st in dims]
        msg.layout.data_offset = 0
        msg.data = data
        self._pub_map.publish(msg)

    def _warn(self, key: str, text: str) -> None:
        """A warning of kind ``key``, at most one per THROTTLE_S."""
        suppressed = self._throttle(key, time.monotonic_ns())
        if suppressed is not None:
            more = f" ({suppressed} more like it since the last)" if suppressed else ""
            self.get_logger().warning(text + more)

    def _on_jump(self, why: str) -> None:
        self._warn("jump", f"time jump ({why}): delay line and start-up state reset, drift "
                           f"{self._live.drift:g} ppm kept (jump #{self._live.time_jumps})")

    def _on_jitter(self, back_ns: int) -> None:
        self._warn("jitter", f"clock went back {back_ns} ns (<= clock_jump_threshold): "
                             "treated as jitter, time held")

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        """``~/reset``: θ̂ to initial_drift, delay line and start-up state cleared, checkpoint
        rewritten."""
        text = self._live.reset()
        store = self._store
        assert store is not None
        if not store.path:
            text += "; no state_file"
        elif self.checkpoint(force=True):
            text += f"; checkpoint written to {store.path}"
        else:
            text += f"; checkpoint not written: {store.last_error or store.problem}"
        self.get_logger().info(f"reset: {text}")
        response.success = True
        response.message = text
        return response

    def _on_reset_map(self, request: Trigger.Request, response: Trigger.Response
                      ) -> Trigger.Response:
        """``~/reset_drift_map``: the map back to empty, published, checkpoint rewritten."""
        text = self._live.reset_map()
        self.publish_map()
        store = self._store
        assert store is not None
        if store.path and self.checkpoint(force=True):
            text += f"; checkpoint written to {store.path}"
        self.get_logger().info(f"reset_drift_map: {text}")
        response.success = True
        response.message = text
        return response

    def _graph_duplicates(self) -> int:
        """How many nodes in the graph have this node's fully qualified name (>= 1)."""
        me = (self.get_name(), self.get_namespace())
        n = sum(1 for entry in self.get_node_names_and_namespaces() if entry == me)
        return max(n, 1)

    def _on_diagnostics(self) -> None:
        self.checkpoint()
        if self._map_on:
            self.publish_map()
        wall = time.monotonic_ns()
        now = None if self._sim else self._now().nanoseconds
        health = self._live.health(now, wall)
        values = dict(health.values)
        store = self._store
        assert store is not None
        values["state_file"] = store.path
        values["checkpoints_written"] = str(store.saves)
        message, level = health.message, health.level
        problems = []
        if store.problem:
            problems.append((1, f"no persistence: {store.problem}"))
        elif store.last_error:
            problems.append((1, store.last_error))
        dup = self._graph_duplicates()
        values["nodes_with_this_name"] = str(dup)
        if dup > 1:
            text = (f"{dup} nodes named {self._fqn} in the graph: parameter sets reach all "
                    "of them and their outputs mix")
            problems.append((2, text))
            if self._duplicates == 1:
                self.get_logger().error(text)
        self._duplicates = dup
        # Said when seen by two checks in a row: an endpoint found while its node's discovery
        # is under way has no node name yet (or a passing state); it is named a second later.
        topic_of = self._topic_of
        seen = set(endpoint_mismatches(self, [(topic_of[sub], sub) for _, sub in self._subs],
                                       [(topic_of[pub], pub) for pub in self._pubs]))
        confirmed = seen & self._mismatch_seen
        for text in sorted(confirmed):
            problems.append((1, text))
            if text not in self._mismatches:
                self.get_logger().warning(text)
        self._mismatch_seen, self._mismatches = seen, confirmed
        for lv, text in problems:
            level = max(level, lv)
            message = text if message == "ok" else f"{message}; {text}"
        status = DiagnosticStatus(
            level=bytes([level]),
            name=self._diag_name,
            message=message,
            hardware_id=self._fqn,
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        arr = DiagnosticArray(status=[status])
        t = now if now is not None else self._live.now_ns or 0
        arr.header.stamp = Time(nanoseconds=t).to_msg()
        self._pub_diag.publish(arr)

    # ----------------------------------------------------------------- access

    @property
    def live(self) -> LiveObserver:
        """The ROS-free core (for tests and embedding)."""
        return self._live

    def close(self) -> None:
        """Final checkpoint and release of the state file; call before ``destroy_node``."""
        store = self._store
        if store is None:
            return
        if self.checkpoint(force=True):
            self.get_logger().info(
                f"checkpoint written: drift {self._live.drift:g} ppm -> {store.path}"
            )
        store.close()


class DriftObserverNode(_Adapter):
    """The ``drift_observer`` node, configured and active from its construction (the
    default). Keyword arguments go to :class:`rclpy.node.Node`; the arguments are those of
    :class:`_Adapter`.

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
        + f", {QOS_PARAM}, use_sim_time, {AUTOSTART_PARAM} (--lifecycle). Same as 'ros2 run "
        "drift_observer drift_observer_node'."
    )


def run(args: argparse.Namespace) -> int:
    """``drift-observer node [--lifecycle] [--ros-args ...]``."""
    lifecycle = ["--lifecycle"] if getattr(args, "lifecycle", False) else []
    return _run_node(["drift-observer", *lifecycle, *getattr(args, "ros_args", [])])


def _ros_error_text(exc: BaseException) -> str:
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
            read_yaml(path, "params file")
        except DriftObserverError as exc:
            raise CliError(str(exc), 2) from None


def _split_lifecycle(argv: list[str]) -> tuple[bool, list[str]]:
    """``--lifecycle`` (before ``--ros-args``) taken out of ``argv``."""
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    head = [a for a in argv[:end] if a != "--lifecycle"]
    return len(head) != end, head + argv[end:]


def _run_node(argv: list[str]) -> int:
    # Bad --ros-args (a malformed -p, an unreadable or invalid params file) make rcl raise
    # from remove_ros_args and init: one line and exit 2, no traceback.
    lifecycle, argv = _split_lifecycle(argv)
    files, names = _ros_arguments(argv)
    _check_params_files(files)
    try:
        stray = remove_ros_args(argv)[1:]
    except RuntimeError as exc:  # rcl's RCLInvalidROSArgsError / RCLError (RuntimeErrors)
        raise CliError(f"invalid ROS arguments: {_ros_error_text(exc)}", 2) from None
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
            raise CliError(f"invalid ROS arguments: {_ros_error_text(exc)}", 2) from None
        node: _Adapter | None = None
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
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            with contextlib.suppress(ExternalShutdownException):
                while stop.signal is None and ok() and not getattr(node, "finalized", False):
                    executor.spin_once(timeout_sec=SPIN_TIMEOUT)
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
