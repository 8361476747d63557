# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The adapter of the ``drift_observer`` node over :class:`~.live.LiveObserver`, shared by
the plain node (:mod:`.node`) and the managed one (:mod:`.managed`): its phases (configure,
activate, deactivate, release), the endpoints each phase makes, and the reset services. Its
parts: :mod:`.parameters`, :mod:`.checkpoint`, :mod:`.steps`, :mod:`.diagnostics`."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger  # type: ignore[import-untyped]

from ..core.params import NODE_NAME, Params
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
from .diagnostics import DIAGNOSTIC_NAME, DIAGNOSTICS_PERIOD, NodeDiagnostics
from .endpoints import (
    CLOCK_DEPTH,
    INPUT_DEPTH,
    NO_PUB_EVENTS,
    SIM_INPUT_DEPTH,
    drop_rclpy_clock_subscription,
    input_qos,
)
from .live import CLOCK, FUEL, MODEL, SENSOR, SPEED, ArrivalOrder, LiveObserver, Throttle
from .parameters import USE_SIM_TIME, NodeParameters, override_type_error
from .steps import THROTTLE_S

__all__ = ["Adapter"]


class Adapter(NodeDiagnostics, NodeParameters):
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
            raise ValueError(override_type_error(exc)) from None
        self._store = None
        self._params_files = tuple(params_files)
        self._given = tuple(given)
        self._declared = False
        self._managed = False
        self._start_error = ""
        self._undeclarable = {}
        self._retired_said = set()
        self._configured = False
        self._pubs = []
        self._subs = []
        self._topic_of = {}
        self._timers = []
        self._triggers = {}
        self._fqn = self.get_fully_qualified_name()
        self._sim = bool(self.get_parameter(USE_SIM_TIME).value)
        if self._sim:
            drop_rclpy_clock_subscription(self)

    def _publisher(self, msg_type: Any, topic: str) -> Any:
        """An output publisher, its topic as given kept for the graph check."""
        pub = self._new_publisher(msg_type, topic)
        self._topic_of[pub] = topic
        return pub

    def _new_publisher(self, msg_type: Any, topic: str) -> Any:
        """(The managed node's are lifecycle publishers.)"""
        return self.create_publisher(msg_type, topic, 10, event_callbacks=NO_PUB_EVENTS)

    def _destroy_publisher(self, pub: Any) -> None:
        self.destroy_publisher(pub)

    def _configure(self, log_start: bool = True) -> None:
        """Parameters, state restore, publishers, services (see the class); the INFO line of
        the settings unless not ``log_start`` (then it is ``_start_line``)."""
        params = self._start_parameters()
        self._throttle = Throttle(THROTTLE_S)
        self._open_state(params)
        self._live.on_jump = self._on_jump
        self._live.on_jitter = self._on_jitter
        self._duplicates = 1
        self._mismatches = set()  # said (in the log, and while they last)
        self._mismatch_seen = set()  # found by the last check
        self._create_outputs(params)
        self._now = self.get_clock().now
        self._arrivals = ArrivalOrder(self._live)
        self._create_services()
        if not self._declared:
            self._watch_parameters()
        self._configured = True
        self._diag_name = f"{self._fqn}: {DIAGNOSTIC_NAME}"
        self._start_line = self._settings_line(params)
        if log_start:
            self.get_logger().info(self._start_line)

    def _watch_parameters(self) -> None:
        """Every later set validated before it applies (:mod:`.parameters`); from here on
        the parameters are declared."""
        self.add_pre_set_parameters_callback(self._pre_set)
        self.add_on_set_parameters_callback(self._validate_set)
        self.add_post_set_parameters_callback(self._apply_set)
        self._declared = True

    def _create_outputs(self, params: Params) -> None:
        """The output publishers (with the map: its two as well)."""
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

    def _create_services(self) -> None:
        """Services, by name; ~/reset_drift_map with the map."""
        services: list[tuple[str, Callable[[Any, Any], Any]]] = [("~/reset", self._on_reset)]
        if self._map_on:
            services.append(("~/reset_drift_map", self._on_reset_map))
        self._triggers = {
            name: self.create_service(Trigger, name, handler) for name, handler in services
        }

    def _settings_line(self, params: Params) -> str:
        """The INFO line of the settings the node runs with."""
        k1, k2 = self._live.observer.gain
        return (
            f"a={params.a:g} tau={params.tau:g} s (d={params.delay_steps}) "
            f"noise_ratio={params.noise_ratio:g} -> k1={k1:.6g} k2={k2:.6g}; "
            f"sample_period={params.sample_period:g} s; inputs {self._reliability}; "
            f"{'sim time (/clock)' if self._sim else 'wall clock'}; "
            f"drift={self._live.drift:g} ppm"
            + ("" if (lr := self._live.pipeline.learner) is None else
               f"; drift map {lr.map.shape[0]} x {lr.map.shape[1]}, "
               f"{int(lr.map.learned.sum())} node(s) learned")
        )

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
        """Inputs and timers removed; the steps already run are published first (a model
        message runs the steps due before it, the next timer tick publishes them)."""
        if self._timers:
            self._publish_steps(self._live.take_computed())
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

    @property
    def live(self) -> LiveObserver:
        """The ROS-free core (for tests and embedding)."""
        return self._live
