"""The live node's logic, free of ROS: inputs, steps, time jumps, health and checkpoints.

:class:`LiveObserver` is what the rclpy node (:mod:`drift_observer.ros.node`) drives: it feeds
receipt-stamped messages into the one :class:`~drift_observer.core.sampling.Sampler`, steps the
:class:`~drift_observer.core.estimator.DriftObserver` on the sampler's grid, handles clock jumps,
applies validated runtime parameter changes and computes the diagnostic status. Keeping it
ROS-free makes it testable in milliseconds and keeps the node a thin adapter.

All times are integer nanoseconds of the node clock (ROS time, i.e. sim time under
``use_sim_time``).

Time stamps of the inputs (std_msgs/Float64 has no header, so the node stamps them):

* Wall clock (``use_sim_time`` false): an input is stamped with the node clock when its
  callback runs, and the step timer runs every step ``t_k <= now``
  (:meth:`LiveObserver.tick`). Stamps lag the true arrival by the executor's latency.
* Sim time: :class:`ArrivalOrder`. The node takes ``/clock`` and the inputs together and
  processes them in the order they *arrived* (the middleware's reception time, which
  does not depend on how far the executor is behind). An input is stamped with the latest
  ``/clock`` value that arrived before it, and a step ``t_k`` runs when a ``/clock`` value
  ``> t_k`` arrives (every input stamped ``<= t_k`` came in before it). The node's
  (newest-only) ROS clock is not used for this: sampled when a callback runs, it is often
  already past a message that waited in the queue.

Exactness under sim time (live node vs offline ``replay`` of the same bag, where inputs are
stamped with their log times and step ``t_k`` uses the messages stamped ``<= t_k``):

* ``drift-observer play --clock`` sets ``/clock`` to a message's log time before publishing
  it, with a gap (``--clock-lead``) on both sides so that the two arrive in the order they
  were published. Every input is then stamped with exactly its log time and the node makes
  replay's steps from replay's samples: equal to rounding, however far the executor lags.
  Without the gap the middleware occasionally delivers an input before the clock update
  published just before it, and that input may be used one step early.
* ``ros2 bag play --clock-topics-all`` publishes ``/clock`` immediately before each message
  (no gap): the same, up to such rare swaps.
* ``ros2 bag play --clock [HZ]`` (a fixed-rate clock): an input is stamped with the last clock
  tick before it, up to one tick period early, so an input logged just after a grid time can
  be used one step early; the drift then differs from replay by about noise x gain at such
  steps. Use ``--clock-topics-all`` for agreement. Figures: ``docs/benchmarks.md``.

Clock faults: a clock that goes back by at most ``clock_jump_threshold`` is jitter (time is
held at the latest value until the clock passes it again: samples stay ordered, nothing is
reset; counted in ``clock_jitter``); a larger step back is a time jump (a bag loop): the
sampler, the delay line and the start-up state are reset, θ̂ is kept. Invalid ``/clock``
messages are counted by :class:`ClockMonitor` and never applied.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from ..core.drift_map import DriftMap
from ..core.estimator import DriftObserver
from ..core.params import Params
from ..core.pipeline import MapConfig, StepPipeline
from ..core.sampling import OperatingPointSampler, Sampler
from ..core.units import NS_PER_S
from .monitors import InputMonitor, Throttle
from .sim_clock import CLOCK_STOPPED_S, ClockMonitor

__all__ = [
    "CLOCK_STOPPED_S",
    "ArrivalOrder",
    "ClockMonitor",
    "Health",
    "InputMonitor",
    "LiveObserver",
    "StepOutputs",
    "Throttle",
]

# Diagnostic levels (the values of diagnostic_msgs/DiagnosticStatus).
OK, WARN, ERROR = 0, 1, 2

#: Diagnostic value of a time or age before the first message.
NEVER = "never"


@dataclass
class StepOutputs:
    """Outputs of the filter steps run by one :meth:`LiveObserver.tick` (one entry per step):
    θ̂, the aligned estimate (eq. 26; NaN where the estimator rejected the step), the
    standard deviation of θ̂ (NaN before the first sensor update), and whether the drift map
    (when on) changed at the step."""

    t_ns: list[int] = field(default_factory=list)
    drift: list[float] = field(default_factory=list)
    aligned: list[float] = field(default_factory=list)
    drift_std: list[float] = field(default_factory=list)

    def extend(self, other: StepOutputs) -> None:
        """Append the steps of ``other``."""
        self.t_ns += other.t_ns
        self.drift += other.drift
        self.aligned += other.aligned
        self.drift_std += other.drift_std


@dataclass
class Health:
    """Diagnostic summary: level (0 OK, 1 WARN, 2 ERROR), message, key values."""

    level: int
    message: str
    values: dict[str, str]


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _age(x: float | None) -> str:
    return NEVER if x is None else _fmt(x)


#: Diagnostic value of an estimate that does not exist yet (NaN).
UNKNOWN = "unknown"


def _known(x: float) -> str:
    return _fmt(x) if x == x else UNKNOWN


class _InputAges(NamedTuple):
    """The model and sensor inputs' message rates (Hz) and sample ages (s; None: no sample
    yet, or no time seen) at one :meth:`LiveObserver.health`."""

    model_rate: float
    sensor_rate: float
    model_age: float | None = None
    sensor_age: float | None = None


class LiveObserver:
    """Sampler + the one step loop (:class:`~drift_observer.core.pipeline.StepPipeline`,
    replay's) + clock handling + health, as the live node uses them.

    Args:
        params: the validated parameter set.
        initial_drift: theta-hat to start from (a restored checkpoint), default
            ``params.initial_drift``.
        sim_time: the node runs on ``/clock``; :attr:`clock` then watches it.
        drift_map: with ``drift_map.enabled``, the map to start from (a checkpoint or
            ``drift_map.file``); default an empty one on the parameters' grid.
    """

    def __init__(self, params: Params, initial_drift: float | None = None,
                 sim_time: bool = False, drift_map: DriftMap | None = None) -> None:
        self.params = params
        self.sampler = Sampler(params.sample_period, params.sensor_timeout, params.model_timeout,
                               params.valid_range)
        #: With the map: its configuration and the operating point on the step grid.
        self.map_config: MapConfig | None = None
        self.ops: OperatingPointSampler | None = None
        if params.drift_map_enabled:
            self.map_config = MapConfig.from_params(params)
            self.ops = OperatingPointSampler(params.drift_map_op_timeout)
            if drift_map is None:
                drift_map = self.map_config.new_map()
        else:
            drift_map = None
        # None: params.initial_drift, known to params.initial_drift_ratio; a restored θ̂
        # starts with the steady-state P.
        self.pipeline = StepPipeline.from_params(params, initial_drift=initial_drift,
                                                 drift_map=drift_map)
        self.model = InputMonitor()
        self.sensor = InputMonitor()
        self.speed = InputMonitor()
        self.fuel = InputMonitor()
        #: Sim time only: the /clock messages.
        self.clock: ClockMonitor | None = ClockMonitor() if sim_time else None
        self.time_jumps = 0
        self.clock_jitter = 0
        self.last_jump: str = ""
        self._latest_ns: int | None = None  # the time line: latest time seen
        self._steps_run = 0
        self._early = StepOutputs()  # steps run by on_model, for the next tick to return
        self._reported: dict[str, int] = {}
        #: Called with a reason on every clock jump (the node logs it).
        self.on_jump: Callable[[str], None] | None = None
        #: Called with the step back (ns) on every bit of clock jitter (the node logs it).
        self.on_jitter: Callable[[int], None] | None = None

    @property
    def observer(self) -> DriftObserver:
        """The drift observer the pipeline steps."""
        return self.pipeline.observer

    @observer.setter
    def observer(self, obs: DriftObserver) -> None:
        self.pipeline.observer = obs

    @property
    def bad_steps(self) -> int:
        """Steps whose result was not finite: not published; θ̂ went back to the last good
        one."""
        return self.pipeline.bad_steps

    @property
    def map_enabled(self) -> bool:
        """True with ``drift_map.enabled``."""
        return self.pipeline.map_enabled

    # ----------------------------------------------------------------- inputs

    @property
    def drift(self) -> float:
        """Current theta-hat (ppm); always finite."""
        return self.observer.drift

    def estimate(self, value: float) -> float | None:
        """The causal estimate ``m + θ̂`` of a model value, or None if it is no sample
        (non-finite or outside ``valid_range``). Samples nothing."""
        return value + self.observer.drift if self.sampler.plausible(value) else None

    def on_model(self, now_ns: int, value: float) -> float | None:
        """A model message received at ``now_ns``; returns the causal estimate ``m + θ̂``
        after every step ``t_k < now_ns``: those not run yet (the step timer fires a little
        after ``t_k``) run first, their outputs come with the next :meth:`tick` (mathematics.md;
        a stamp exactly on a grid time: :class:`ArrivalOrder`).

        A value that is no sample (non-finite, or outside ``valid_range``) is counted as
        rejected and has no estimate: ``None``, and the node publishes nothing for it.
        """
        now_ns = self._time(now_ns)
        ok = self.sampler.add_model(now_ns, value)
        self.model.add(now_ns, ok)
        if ok and now_ns > self.sampler.next_step_ns:  # a step is due (Sampler.due)
            due = self.tick(now_ns, inclusive=False)  # (tick replaces self._early)
            self._early.extend(due)
        return value + self.observer.drift if ok else None

    def estimate_map(self, value: float) -> float | None:
        """The map's causal estimate ``m + Θ̂(n, m_f)`` of a valid model value (the operating
        point and map of the last step; the fallback ``m + θ̂`` where the map has no value
        or the operating point is invalid or stale), None without the map or for a value
        that is no sample. Call it after :meth:`on_model` (or :meth:`estimate`); counted."""
        if not self.pipeline.map_enabled or not self.sampler.plausible(value):
            return None
        return self.pipeline.estimate(value)[1]

    def on_sensor(self, now_ns: int, value: float, stamp_ns: int | None = None) -> None:
        """A sensor message received at ``now_ns`` (NaN = invalid sample); the sample's time
        is ``stamp_ns`` if given (``sensor_stamp: source``, its DDS source timestamp), else
        the receive time. The time line and the sensor's silence (diagnostics) follow the
        receive time; a stamp at or before a step already computed is a late sample
        (:meth:`~drift_observer.core.sampling.Sampler.add_sensor`)."""
        now_ns = self._time(now_ns)
        ok = self.sampler.add_sensor(now_ns if stamp_ns is None else int(stamp_ns), value)
        self.sensor.add(now_ns, ok)

    def on_speed(self, now_ns: int, value: float) -> None:
        """An ``engine/speed`` message (rpm) received at ``now_ns`` (ignored without the
        map)."""
        if self.ops is None:
            return
        now_ns = self._time(now_ns)
        self.speed.add(now_ns, self.ops.add_speed(now_ns, value))

    def on_fuel(self, now_ns: int, value: float) -> None:
        """An ``engine/fuel_mass`` message (mg/stroke) received at ``now_ns`` (ignored
        without the map)."""
        if self.ops is None:
            return
        now_ns = self._time(now_ns)
        self.fuel.add(now_ns, self.ops.add_fuel(now_ns, value))

    def _time(self, now_ns: int) -> int:
        """``now_ns`` on the node's time line: a step back up to ``clock_jump_threshold``
        is jitter (the latest time is kept), a larger one a jump (reset)."""
        last = self._latest_ns
        if last is None or now_ns >= last:
            self._latest_ns = now_ns
            return now_ns
        back = last - now_ns
        if back > round(self.params.clock_jump_threshold * NS_PER_S):
            self.time_jump(f"clock went back {back / NS_PER_S:.3f} s")
            self._latest_ns = now_ns
            return now_ns
        self.clock_jitter += 1
        if self.on_jitter is not None:
            self.on_jitter(back)
        return last

    @property
    def now_ns(self) -> int | None:
        """The latest time seen (ns of the node clock), None before the first."""
        return self._latest_ns

    # ----------------------------------------------------------------- steps

    def take_computed(self) -> StepOutputs:
        """The outputs of steps already run (by :meth:`on_model`) but not yet returned by a
        :meth:`tick`; they are returned once. The node publishes them when it stops stepping
        (deactivate, cleanup, shutdown), so its last ``nox/drift`` is the checkpoint's θ̂."""
        early, self._early = self._early, StepOutputs()
        return early

    def tick(self, now_ns: int, inclusive: bool = True) -> StepOutputs:
        """Run every filter step due at ``now_ns``; returns the outputs.

        Due are the steps ``t_k <= now_ns`` (the wall-clock timer), or ``t_k < now_ns`` if not
        ``inclusive`` (sim time: a clock value ``now_ns`` has arrived, so every input stamped
        ``<= t_k`` is in).

        A clock that went back by more than ``clock_jump_threshold`` (a bag loop) first
        resets the sampler and the observer's delay line and start-up state (theta-hat is
        kept), see :meth:`time_jump`; replay never meets that (it refuses backwards stamps).
        A clock that jumps *forward*, however far (a gap in a bag whose clock jumps with the
        data, a player seeking ahead), is not a reset: the steps in between run as replay
        runs them (with the timeouts, no model value means no step and no output, and the
        sampler does not enumerate such stretches), so live and replay agree across gaps.
        """
        now_ns = self._time(now_ns)
        steps = self.sampler.advance(now_ns, inclusive)
        early, self._early = self._early, StepOutputs()
        if steps.t_ns.size == 0:
            return early
        speed = fuel = None
        if self.ops is not None:
            speed, fuel = self.ops.hold(steps.t_ns)
        b = self.pipeline.run_steps(steps.t_ns, steps.model, steps.sensor, speed, fuel,
                                    samples=steps.samples)
        out = StepOutputs(b.t_ns.tolist(), b.drift.tolist(), b.aligned.tolist(),
                          b.drift_std.tolist())
        self._steps_run += len(out.t_ns)
        early.extend(out)
        return early

    def time_jump(self, why: str) -> None:
        """Handle a backwards clock jump: reset sampler, delay line and start-up state; keep
        theta-hat and the map."""
        self.time_jumps += 1
        self.last_jump = why
        self.sampler.reset()
        if self.ops is not None:
            self.ops.reset()
        self.pipeline.time_jump()
        for monitor in (self.model, self.sensor, self.speed, self.fuel):
            monitor.forget_times()
        self._latest_ns = None
        if self.on_jump is not None:
            self.on_jump(why)

    def reset(self) -> str:
        """``~/reset``: θ̂ back to ``initial_drift``, delay line and start-up state cleared,
        ``nox/drift_std`` from scratch (the inputs already received stay, so stepping goes
        on; the map is kept). Returns what was done."""
        before = self.observer.drift
        theta0 = self.params.initial_drift
        self.pipeline.reset(theta0, self.params.initial_drift_ratio)
        return (f"drift {before:g} -> {theta0:g} ppm (initial_drift); delay line and "
                "start-up state cleared; drift_std restarted")

    def reset_map(self) -> str:
        """``~/reset_drift_map``: the map back to empty. Returns what was done."""
        lr = self.pipeline.learner
        if lr is None:
            return "no drift map (drift_map.enabled is false): nothing reset"
        learned = int(lr.map.learned.sum())
        n, m = lr.map.shape
        self.pipeline.reset_map()
        return (f"drift map {n} x {m} emptied ({learned} learned node(s) cleared); "
                "nox/estimate_map falls back to m + drift until nodes learn again")

    # ----------------------------------------------------------------- parameters

    def check_update(self, **changes: Any) -> Params:
        """The parameter set :meth:`update` would apply, changing nothing: raises
        ``ValueError`` with the reason wherever :meth:`update` would (the parameters'
        domains, read-only, and the estimator, ``drift_std`` and map learner's own checks).
        The node rejects a set with it, so nothing can fail once a set is accepted."""
        new = self.params.runtime_change(**changes)
        self.pipeline.check_retune(new.a, new.delay_steps, new.noise_ratio, new.drift_std_steps)
        return new

    def update(self, **changes: Any) -> Params:
        """Validate ``changes`` and apply them from the next step, keeping theta-hat.

        Raises ``ValueError`` with the reason, and then nothing changes; a read-only
        parameter cannot change (:meth:`Params.runtime_change`).
        """
        new = self.check_update(**changes)
        self.pipeline.retune(a=new.a, delay_steps=new.delay_steps, noise_ratio=new.noise_ratio,
                             drift_std_window=new.drift_std_steps)
        self.sampler.set_timeouts(new.sensor_timeout, new.model_timeout)
        self.pipeline.hold = new.hold_drift
        if self.ops is not None:
            self.ops.set_timeout(new.drift_map_op_timeout)
        if self.pipeline.learner is not None:
            self.pipeline.learner.learning = new.drift_map_learning
        self.params = new
        return new

    # ----------------------------------------------------------------- health

    def _since_report(self, name: str, count: int) -> int:
        """How much ``count`` grew since the previous :meth:`health`."""
        n = count - self._reported.get(name, 0)
        self._reported[name] = count
        return n

    def health(self, now_ns: int | None = None, wall_ns: int = 0) -> Health:
        """Diagnostic level, message and key values at ``now_ns`` (default: the latest time
        seen; ``wall_ns`` for the sim-time clock checks).

        ERROR: no valid model sample within ``model_timeout`` (no estimate); sim time and no
        valid ``/clock`` yet; a step whose result was not finite since the last report.
        WARN: no valid sensor sample within ``sensor_timeout`` (prediction only);
        ``|θ̂| > drift_limit``; implausible inputs since the last report; ``hold_drift``;
        sim time and the clock stopped, or invalid ``/clock`` messages since the last report.
        """
        if now_ns is None:
            now_ns = self._latest_ns
        ages = _InputAges(self.model.rate_hz, self.sensor.rate_hz)
        if now_ns is not None:
            ages = _InputAges(self.model.update_rate(now_ns), self.sensor.update_rate(now_ns),
                              self.model.age_s(now_ns), self.sensor.age_s(now_ns))
        problems = self._input_problems(ages)
        problems += self._step_problems()
        problems += self._map_problems(now_ns, ages.model_age)
        if abs(self.observer.drift) > self.params.drift_limit:
            problems.append((WARN, f"|drift| {abs(self.observer.drift):.4g} ppm > "
                                   "drift_limit"))
        problems += self._clock_problems(wall_ns)
        level = max((lv for lv, _ in problems), default=OK)
        message = "; ".join(m for _, m in problems) or "ok"
        values = self._health_values(ages)
        if self.pipeline.learner is not None:
            values.update(self._map_values(now_ns))
        return Health(level, message, values)

    def _input_problems(self, ages: _InputAges) -> list[tuple[int, str]]:
        """The clock (sim time: none yet), else the inputs' ages against their timeouts."""
        clock, p = self.clock, self.params
        if clock is not None and clock.latest_ns is None:
            return [(ERROR, "waiting for /clock (use_sim_time is true): no filter steps")]
        problems: list[tuple[int, str]] = []
        if ages.model_age is None or ages.model_age > p.model_timeout:
            what = "no model input" if ages.model_age is None else "model stale"
            problems.append((ERROR, f"{what}: no estimate"))
        if ages.sensor_age is None or ages.sensor_age > p.sensor_timeout:
            what = "no sensor input" if ages.sensor_age is None else "sensor stale"
            problems.append((WARN, f"{what}: prediction only"))
        return problems

    def _step_problems(self) -> list[tuple[int, str]]:
        """Steps not finite and implausible inputs since the last report; ``hold_drift``."""
        p, c = self.params, self.sampler.counters
        problems: list[tuple[int, str]] = []
        bad = self._since_report("bad_steps", self.bad_steps)
        if bad:
            problems.append((ERROR, f"{bad} filter step(s) not finite: not published, "
                                    "drift kept at the last good value"))
        for name, count in (("model", c.implausible_model), ("sensor", c.implausible_sensor)):
            n = self._since_report(f"implausible_{name}", count)
            if n:
                lo, hi = p.valid_range
                problems.append((WARN, f"{n} {name} value(s) outside valid_range "
                                       f"[{lo:g}, {hi:g}] ppm rejected"))
        if p.hold_drift:
            problems.append((WARN, "drift held (hold_drift is true): no sensor updates"))
        return problems

    def _map_problems(self, now_ns: int | None,
                      model_age: float | None) -> list[tuple[int, str]]:
        """With the map: an operating point missing, stale or implausible (no learning)."""
        if self.pipeline.learner is None or now_ns is None or model_age is None:
            return []
        ages = [m.age_s(now_ns) for m in (self.speed, self.fuel)]
        if any(a is None or a > self.params.drift_map_op_timeout for a in ages):
            what = ("no operating point" if None in ages else "operating point stale")
            return [(WARN, f"{what} (engine/speed, engine/fuel_mass): no map "
                           "learning, nox/estimate_map falls back to m + drift")]
        if self.pipeline.speed != self.pipeline.speed:
            return [(WARN, "operating point implausible (outside "
                           "drift_map.speed_range / fuel_range): no map learning, "
                           "nox/estimate_map falls back to m + drift")]
        return []

    def _clock_problems(self, wall_ns: int) -> list[tuple[int, str]]:
        """Sim time: /clock stopped, or invalid /clock messages since the last report."""
        clock = self.clock
        if clock is None:
            return []
        problems: list[tuple[int, str]] = []
        stopped = clock.stopped_s(wall_ns)
        if clock.latest_ns is not None and stopped > CLOCK_STOPPED_S:
            problems.append((WARN, f"clock stopped: /clock has not advanced for "
                                   f"{stopped:.0f} s"))
        n = self._since_report("clock_invalid", clock.invalid)
        if n:
            problems.append((WARN, f"{n} invalid /clock message(s) ignored (last: "
                                   f"{clock.last_invalid})"))
        return problems

    def _health_values(self, ages: _InputAges) -> dict[str, str]:
        """The diagnostic key values but the map's: settings, inputs, counters, clock."""
        p, obs, c, clock = self.params, self.observer, self.sampler.counters, self.clock
        k1, k2 = obs.gain
        lo, hi = p.valid_range
        values = {
            "a": _fmt(obs.a),
            "tau_s": _fmt(p.tau),
            "delay_steps": str(obs.delay_steps),
            "noise_ratio": _fmt(obs.noise_ratio),
            "k1": _fmt(k1),
            "k2": _fmt(k2),
            "drift_ppm": _fmt(obs.drift),
            "drift_limit_ppm": _fmt(p.drift_limit),
            "hold_drift": "true" if p.hold_drift else "false",
            "valid_range_ppm": f"[{lo:g}, {hi:g}]",
            "sample_period_s": _fmt(p.sample_period),
            "model_age_s": _age(ages.model_age),
            "model_rate_hz": _fmt(ages.model_rate),
            "sensor_age_s": _age(ages.sensor_age),
            "sensor_rate_hz": _fmt(ages.sensor_rate),
            "model_msgs": str(c.model_msgs),
            "sensor_msgs": str(c.sensor_msgs),
            "rejected_model": str(c.rejected_model),
            "rejected_sensor": str(c.rejected_sensor),
            "implausible_model": str(c.implausible_model),
            "implausible_sensor": str(c.implausible_sensor),
            "sensor_samples": str(c.sensor_samples),  # used once each, at their own time
            "late_sensor": str(c.late_sensor),  # applied at the next step ...
            "late_rejected_sensor": str(c.late_rejected_sensor),  # ... or, > 1 period, not
            "unused_sensor": str(c.unused_sensor),  # in no step (no model value there)
            "steps": str(self._steps_run),
            "sensor_updates": str(obs.updates),
            "bad_steps": str(self.bad_steps),
            "clamped_steps": str(obs.clamped_steps),
            "time_jumps": str(self.time_jumps),
            "last_time_jump": self.last_jump,
            "clock_jitter": str(self.clock_jitter),
        }
        if clock is not None:
            values["clock_s"] = (NEVER if clock.latest_ns is None
                                 else f"{clock.latest_ns / NS_PER_S:.9f}")
            values["clock_msgs"] = str(clock.msgs)
            values["clock_invalid"] = str(clock.invalid)
        ds = self.pipeline.drift_std
        values["drift_std_ppm"] = _known(ds.value)
        values["drift_std_window_s"] = _fmt(p.drift_std_window)
        values["drift_std_samples"] = str(ds.samples)
        values["drift_map"] = "on" if self.pipeline.learner is not None else "off"
        return values

    def _map_values(self, now_ns: int | None) -> dict[str, str]:
        """The drift map's diagnostic values (with the map on)."""
        lr = self.pipeline.learner
        assert lr is not None and self.ops is not None
        m = lr.map
        n, k = m.shape
        sp, fu = self.pipeline.speed, self.pipeline.fuel
        learned = int(m.learned.sum())
        return {
            "map_learning": "true" if lr.learning else "false",
            "map_grid": f"{n} x {k}",
            "map_coverage": _fmt(m.coverage),
            "map_nodes_learned": str(learned),
            "op_speed_rpm": _known(sp),
            "op_fuel_mg_per_stroke": _known(fu),
            "map_value_ppm": _known(m.value(sp, fu)),
            "map_std_ppm": _known(m.std(sp, fu)),
            "speed_age_s": _age(None if now_ns is None else self.speed.age_s(now_ns)),
            "fuel_age_s": _age(None if now_ns is None else self.fuel.age_s(now_ns)),
            "speed_msgs": str(self.ops.speed_msgs),
            "fuel_msgs": str(self.ops.fuel_msgs),
            "rejected_speed": str(self.ops.rejected_speed),
            "rejected_fuel": str(self.ops.rejected_fuel),
            "map_learned_steps": str(lr.learned_steps),
            "map_status": lr.status(),
            "map_no_sensor_steps": str(lr.no_sensor_steps),
            "map_invalid_op_steps": str(lr.invalid_op_steps),
            "map_numeric_skips": str(lr.numeric_skips),
            "map_frozen_steps": str(lr.frozen_steps),
            "map_estimates": str(lr.map_estimates),
            "map_fallback_estimates": str(lr.fallback_estimates),
        }


#: Event kinds of :class:`ArrivalOrder` (a clock update sorts before an input arriving in the
#: same nanosecond: a player publishes the clock for a message before the message).
CLOCK, MODEL, SENSOR, SPEED, FUEL = 0, 1, 2, 3, 4


class ArrivalOrder:
    """Sim-time inputs: ``/clock`` and input messages processed in their order of arrival.

    The node adds every message it takes (``/clock``, model, sensor) with its reception time
    (any clock common to all three, e.g. the middleware's ``received_timestamp``), then calls
    :meth:`process`. Events are applied in reception order: a clock value ``c`` sets the
    stamp of later inputs and runs the steps ``t_k < c``; an input is stamped with the latest
    clock value received before it. So the stamps and steps do not depend on the order or
    the delay with which the executor hands the messages over (see the module docstring for
    what that makes exact).

    A model message stamped exactly on a grid time ``t_k`` gets its estimate once step ``k``
    has run (a clock value past ``t_k`` arrived), with every input of ``t_k`` whatever their
    order of arrival: replay's θ̂ₖ|ₖ (docs/mathematics.md, a tie counts as before).

    Inputs that arrive before the first clock value are not sampled (the estimate of a valid
    model value is still returned). Clock values must be valid (:class:`ClockMonitor`).
    """

    def __init__(self, live: LiveObserver) -> None:
        self.live = live
        #: Latest clock value applied (ns), or None before the first one.
        self.clock_ns: int | None = None
        #: With the map: the map estimates of the last :meth:`process`, one per entry of its
        #: returned estimates.
        self.map_estimates: list[float] = []
        self._events: list[tuple[int, int, int, int | float]] = []
        self._seq = 0
        #: Valid model values on the grid time ``_deferred_ns``, waiting for its step.
        self._deferred: list[float] = []
        self._deferred_ns = 0

    def add(self, kind: int, received_ns: int, value: int | float) -> None:
        """One message: ``kind`` CLOCK (``value`` = clock ns, an int: a float would round
        epoch nanoseconds to 256 ns), MODEL or SENSOR (``value`` in ppm), SPEED (rpm) or
        FUEL (mg/stroke)."""
        self._events.append((received_ns, kind, self._seq, value))
        self._seq += 1

    def process(self) -> tuple[list[float], StepOutputs]:
        """Apply the added messages in reception order.

        Returns the model estimates ``m + θ̂`` (one per valid model message, in order; a
        value that is no sample has none) and the outputs of the steps that ran.
        """
        events, self._events = sorted(self._events), []
        estimates: list[float] = []
        maps: list[float] = []
        self.map_estimates = maps
        out = StepOutputs()
        live = self.live
        for _, kind, _, value in events:
            if kind == CLOCK:
                if not isinstance(value, int):
                    raise TypeError("a clock value must be int nanoseconds")
                self.clock_ns = c = value
                if self._deferred and c != self._deferred_ns:
                    if c > self._deferred_ns:  # first the step of their own time
                        out.extend(live.tick(self._deferred_ns + 1, inclusive=False))
                    self._emit(estimates, maps)
                out.extend(live.tick(c, inclusive=False))
            elif kind == MODEL:
                clock = self.clock_ns
                if (live.estimate(value) if clock is None
                        else live.on_model(clock, value)) is not None:
                    self._deferred.append(float(value))
                    if clock is not None and clock % live.sampler.period_ns == 0:
                        self._deferred_ns = clock  # on a grid time: after its step
                    else:
                        self._emit(estimates, maps)
            elif self.clock_ns is None:
                continue
            elif kind == SENSOR:
                live.on_sensor(self.clock_ns, value)
            elif kind == SPEED:
                live.on_speed(self.clock_ns, value)
            else:
                live.on_fuel(self.clock_ns, value)
        return estimates, out

    def _emit(self, estimates: list[float], maps: list[float]) -> None:
        """The estimates of the waiting (valid) model values, from the state now."""
        for value in self._deferred:
            estimates.append(value + self.live.drift)
            em = self.live.estimate_map(value)
            if em is not None:
                maps.append(em)
        self._deferred = []
