"""The one step loop of the live node and offline replay: observer, ``drift_std`` and drift map.

:class:`StepPipeline` is what both the node (:mod:`drift_observer.ros.live`) and ``replay``
(:mod:`drift_observer.tools.replay`) run on the steps the one
:class:`~drift_observer.core.sampling.Sampler` produces, so the two cannot drift apart:

* steps without a model value are skipped (no step, no output);
* the :class:`~drift_observer.core.estimator.DriftObserver` steps (eq. 5) on the others, with the
  sensor value if there is one (none while ``hold``: θ̂ is held, the state is only predicted);
* ``aligned = u_k + θ̂_k`` (eq. 26, for step ``k - d``);
* :class:`~drift_observer.core.drift_std.DriftStd` gives the standard deviation of θ̂;
* with a drift map, the :class:`~drift_observer.core.drift_map.MapLearner` learns from the
  sensor value of the step (its innovation against the map's prediction through the delay and
  the lag, eqs. M1-M2 and B1-B3 there), the filter input ``u_k = m_{k-d}``, θ̂_k (for the share
  of the prediction the map cannot give) and the operating point sampled at step ``k``; the
  map's value at that point is kept for the estimates until the next step.

Sensor samples (docs/mathematics.md): each step gets the samples stamped in its interval
``((k-1) period, k period]``; while ``P`` is at the steady state, a step with exactly one
sample on its grid time is the steady-state step of §2 (vectorised over a batch, bit for bit
today's filter), and any other step is an event step of
:mod:`~drift_observer.core.sensor_events` (exact lag between the samples, gain from the 2x2
Riccati recursion).

Estimates (per model message, no added latency): ``m + θ̂`` and, with the map, ``m + Θ̂(n,
m_f)``. Both use the state after the last step *at or before* the message (``t_k <= t``: a model
message on a grid time gets θ̂ₖ|ₖ, the step of its own time), so for the map the operating point
is the one sampled at that step (at most one ``sample_period`` old): the map value changes only
at steps, is interpolated once per step instead of once per model message, and the node and
replay agree exactly. Fallback (documented in ``docs/drift-map.md``): where the operating point
is missing, stale (older than ``op_timeout`` at the step), non-finite or implausible, or the map
has no value there (a needed node never learned), the map estimate is ``m + θ̂``; both cases are
counted (``fallback_estimates``). The map estimate is kept within ``valid_range`` (a value
outside it is no plausible NOx; issue 15 item 4).

The map learns only from steps whose sensor value updated the observer (not during the sensor's
warm-up, an outage or ``hold``): nothing else says what the drift is.

Cost: the observer and ``drift_std`` are vectorised over a batch of steps (replay processes a
chunk at once); the map learner works on blocks of steps with a few numpy operations each
(:class:`MapLearner`), only when the map is enabled.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from .drift_map import (
    DEFAULT_FUEL_BREAKPOINTS,
    DEFAULT_SPEED_BREAKPOINTS,
    DEFAULT_VALUE_LIMIT,
    DriftMap,
    MapLearner,
    MapSettings,
)
from .drift_std import DEFAULT_WINDOW, DriftStd, StepEvent
from .estimator import DriftObserver
from .map_state import map_from_jsonable, map_to_jsonable
from .params import Params
from .sensor_events import EventObserver, SampleCovariance, SensorSamples
from .units import NS_PER_S, FloatArray, Int64Array

__all__ = [
    "MapConfig",
    "MapOptions",
    "MapSnapshot",
    "StepBatch",
    "StepPipeline",
    "map_from_jsonable",
    "map_to_jsonable",
]

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class MapOptions:
    """How the pipeline runs the map learner (see :class:`MapLearner` for the meanings)."""

    learning: bool = True
    valid_speed: tuple[float, float] = (0.0, math.inf)
    valid_fuel: tuple[float, float] = (0.0, math.inf)


@dataclass(frozen=True)
class MapConfig:
    """Everything the drift map is built from: grid, node estimator settings, learner options
    and the operating point's timeout (s). ``Params`` give one with :meth:`from_params`."""

    speed_breakpoints: tuple[float, ...] = DEFAULT_SPEED_BREAKPOINTS
    fuel_breakpoints: tuple[float, ...] = DEFAULT_FUEL_BREAKPOINTS
    settings: MapSettings = field(default_factory=MapSettings)
    options: MapOptions = field(default_factory=MapOptions)
    op_timeout: float = 0.5
    #: Node values stay within ``±value_limit`` ppm (the valid_range span).
    value_limit: float = DEFAULT_VALUE_LIMIT

    def new_map(self) -> DriftMap:
        """An empty map on this grid with these settings."""
        return DriftMap(self.speed_breakpoints, self.fuel_breakpoints, **self.settings.to_dict(),
                        value_limit=self.value_limit)

    @classmethod
    def from_params(cls, params: Params) -> MapConfig:
        """The ``drift_map.*`` parameters of a validated parameter set."""
        p = params
        return cls(
            p.drift_map_speed_breakpoints, p.drift_map_fuel_breakpoints,
            MapSettings(p.drift_map_process_var, p.drift_map_measurement_var,
                        p.drift_map_initial_var, p.drift_map_max_var, p.drift_map_init_weight),
            MapOptions(p.drift_map_learning, p.drift_map_speed_range, p.drift_map_fuel_range),
            p.drift_map_op_timeout,
            float(p.valid_range[1] - p.valid_range[0]),
        )

    def grid_dict(self) -> dict[str, list[float]]:
        """The grid as plain lists (recorded with outputs)."""
        return {"speed_breakpoints": list(self.speed_breakpoints),
                "fuel_breakpoints": list(self.fuel_breakpoints)}


class MapSnapshot(NamedTuple):
    """The map at a time: ``t_ns`` and the :func:`~drift_observer.core.drift_map.map_array`
    fields."""

    t_ns: int
    dims: tuple[tuple[str, int, int], ...]
    data: list[float]


class StepBatch(NamedTuple):
    """Outputs of the steps one :meth:`StepPipeline.run_steps` call ran (one entry per step
    with a model value), and the state before the first of them."""

    t_ns: Int64Array
    drift: FloatArray
    aligned: FloatArray
    drift_std: FloatArray
    #: Θ̂ at the operating point of the step, after its learning (NaN: fallback, or no map).
    map_value: FloatArray
    #: θ̂ and map value before the first step (what estimates before it use).
    drift_before: float
    map_value_before: float
    #: Maps taken at the ``snapshot_ns`` of :meth:`StepPipeline.run_steps`.
    snapshots: tuple[MapSnapshot, ...] = ()

    @property
    def size(self) -> int:
        """Number of steps."""
        return int(self.t_ns.size)


def _keep_steps(samples: SensorSamples, keep: BoolArray) -> SensorSamples:
    """The samples of the kept steps, re-indexed to the kept steps."""
    new_index = np.cumsum(keep) - 1
    mine = keep[samples.step]
    return SensorSamples(samples.t_ns[mine], samples.values[mine],
                         new_index[samples.step[mine]].astype(np.int64))


#: Batches of at most this many steps are filtered step by step (:meth:`StepPipeline._filter`).
_LOOP_STEPS = 48


class StepPipeline:
    """Observer + ``drift_std`` + optional map learner, stepped together (module docstring).

    Args:
        observer: the drift observer (its parameters are the pipeline's); an
            :class:`~drift_observer.core.sensor_events.EventObserver` for steps whose samples
            are off the grid (a plain one runs only steady-state steps).
        drift_std_window: ``N`` of :class:`DriftStd`.
        learner: the map learner, or None without a map.
        sample_period: the step period (s): the time scale of the per-sample filter.
        initial_ratio: ``initial_drift_ratio``: the start value's variance over σv², added
            to ``P``'s steady-state θ variance at the start
            (:meth:`~drift_observer.core.sensor_events.SampleCovariance.reset`); 0: the
            steady-state filter from the first step.
    """

    def __init__(
        self,
        observer: DriftObserver,
        drift_std_window: int = DEFAULT_WINDOW,
        learner: MapLearner | None = None,
        sample_period: float = 0.1,
        initial_ratio: float = 0.0,
    ) -> None:
        self.observer = observer
        #: ``P`` of the per-sample filter between steps (docs/mathematics.md).
        self.covariance = SampleCovariance(observer.a, observer.noise_ratio,
                                           round(sample_period * NS_PER_S))
        self.drift_std = DriftStd(observer.a, observer.noise_ratio, drift_std_window)
        if initial_ratio > 0.0:  # (both start at the steady state already)
            self.covariance.reset(initial_ratio)
            self.drift_std.reset(initial_ratio)  # its mirrored P starts where the filter's does
        self.learner = learner
        if learner is not None:  # θ̂'s start transient is kept out of the combination (eq. C)
            learner.combine_warmup = self.drift_std.warmup_updates
        #: While True the sensor does not update θ̂ (``hold_drift``).
        self.hold = False
        #: Steps whose state was not finite: dropped, θ̂ back to the last good value.
        self.bad_steps = 0
        self._good_drift = observer.drift
        self._map_value = math.nan
        #: ``(lo, hi)``: the map estimate is kept within it (``valid_range``); None: unbounded.
        self.value_range: tuple[float, float] | None = None
        #: Operating point of the last step (NaN: none, stale or invalid).
        self.speed = math.nan
        self.fuel = math.nan

    @classmethod
    def create(
        cls,
        *,
        a: float,
        delay_steps: int,
        noise_ratio: float,
        initial_drift: float = 0.0,
        max_delay_steps: int | None = None,
        drift_std_window: int = DEFAULT_WINDOW,
        drift_map: DriftMap | None = None,
        map_options: MapOptions | None = None,
        drift_bound: float = math.inf,
        sample_period: float = 0.1,
        initial_ratio: float = 0.0,
    ) -> StepPipeline:
        """A pipeline from the observer's parameters; with ``drift_map`` the map is enabled
        (learned into in place, with ``map_options``); θ̂ is kept within ``±drift_bound``
        (:class:`~drift_observer.core.estimator.DriftObserver`) and starts at
        ``initial_drift`` known to ``initial_ratio`` σv² (0: the steady state)."""
        obs = EventObserver(
            a=a, delay_steps=delay_steps, noise_ratio=noise_ratio,
            initial_drift=initial_drift, max_delay_steps=max_delay_steps,
            drift_bound=drift_bound,
        )
        learner = None
        if drift_map is not None:
            o = map_options or MapOptions()
            learner = MapLearner(
                drift_map, a=a, delay_steps=delay_steps, learning=o.learning,
                valid_speed=o.valid_speed, valid_fuel=o.valid_fuel,
            )
        return cls(obs, drift_std_window, learner, sample_period, initial_ratio)

    @classmethod
    def from_params(
        cls,
        params: Params,
        initial_drift: float | None = None,
        drift_map: DriftMap | None = None,
        map_options: MapOptions | None = None,
    ) -> StepPipeline:
        """The pipeline of a validated parameter set; θ̂ starts at ``initial_drift`` (a
        restored checkpoint: with the steady-state ``P``) or ``params.initial_drift`` (with
        ``params.initial_drift_ratio``); ``drift_map`` enables the map (learned with
        ``map_options``, default those of the parameters). θ̂ stays within
        ``±params.drift_bound`` (the span of ``valid_range``, what checkpoints accept)."""
        if drift_map is not None and map_options is None:
            map_options = MapConfig.from_params(params).options
        pipe = cls.create(
            a=params.a, delay_steps=params.delay_steps, noise_ratio=params.noise_ratio,
            initial_drift=params.initial_drift if initial_drift is None else initial_drift,
            max_delay_steps=params.max_delay_steps, drift_std_window=params.drift_std_steps,
            drift_map=drift_map, map_options=map_options, drift_bound=params.drift_bound,
            sample_period=params.sample_period,
            initial_ratio=params.initial_drift_ratio if initial_drift is None else 0.0,
        )
        pipe.hold = params.hold_drift
        pipe.value_range = (float(params.valid_range[0]), float(params.valid_range[1]))
        return pipe

    # ----------------------------------------------------------------- state

    @property
    def drift(self) -> float:
        """Current θ̂ (ppm)."""
        return self.observer.drift

    @property
    def map_enabled(self) -> bool:
        """True with a drift map."""
        return self.learner is not None

    @property
    def map_value(self) -> float:
        """Θ̂ at the last step's operating point (NaN: fallback applies, or no map)."""
        return self._map_value

    # ----------------------------------------------------------------- steps

    def run_steps(
        self,
        t_ns: Int64Array,
        model: FloatArray,
        sensor: FloatArray,
        speed: FloatArray | None = None,
        fuel: FloatArray | None = None,
        snapshot_ns: Sequence[int] = (),
        samples: SensorSamples | None = None,
    ) -> StepBatch:
        """Run the sampled steps (NaN = no value; see the module docstring).

        ``samples``: the steps' sensor samples at their own times (docs/mathematics.md, what
        :meth:`Sampler.advance` gives); None: ``sensor`` holds them, one per step with a finite
        value, stamped on its grid time. ``snapshot_ns``: with the map, times (within this
        batch's steps) at which to take the map as it is after every step at or before them
        (``StepBatch.snapshots``)."""
        theta0, map0 = self.observer.drift, self._map_value
        if samples is None:
            fin = np.flatnonzero(np.isfinite(sensor))
            samples = SensorSamples(t_ns[fin], sensor[fin], fin.astype(np.int64))
        ok = np.isfinite(model)
        if not bool(ok.all()):
            samples = _keep_steps(samples, ok)
            t_ns, model = t_ns[ok], model[ok]
            if speed is not None:
                speed = speed[ok]
            if fuel is not None:
                fuel = fuel[ok]
        if t_ns.size == 0:
            e = np.empty(0)
            return StepBatch(t_ns, e, e, e, e, theta0, map0)
        if self.hold:
            samples = SensorSamples(samples.t_ns[:0], samples.values[:0], samples.step[:0])
        drift, aligned, updated, kept, u, y, events = self._filter(t_ns, model, samples)
        if kept is not None:  # steps whose result was not finite: dropped (not published)
            t_ns, drift, aligned, updated = t_ns[kept], drift[kept], aligned[kept], updated[kept]
            u, y = u[kept], y[kept]
            if events is not None:
                events = [e for e, k in zip(events, kept.tolist()) if k]
            speed = None if speed is None else speed[kept]
            fuel = None if fuel is None else fuel[kept]
            if t_ns.size == 0:
                e = np.empty(0)
                return StepBatch(t_ns, e, e, e, e, theta0, map0)
        std = self.drift_std.run(theta0, drift, updated, events)
        n = t_ns.size
        snaps: list[MapSnapshot] = []
        if self.learner is None:
            mv = np.full(n, np.nan)
        else:
            sp = np.full(n, np.nan) if speed is None else speed
            fu = np.full(n, np.nan) if fuel is None else fuel
            ys = np.where(updated, y, np.nan)
            mv, snaps = self._learn(t_ns, drift, u, ys, sp, fu, snapshot_ns)
        return StepBatch(t_ns, drift, aligned, std, mv, theta0, map0, tuple(snaps))

    def _filter(
        self, t_ns: Int64Array, model: FloatArray, samples: SensorSamples
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray | None, FloatArray, FloatArray,
               list[StepEvent | None] | None]:
        """The steps, each on the steady-state path (:meth:`_filter_steady`) while ``P`` is at
        the steady state and the step has exactly one sample, on its grid time, and else as
        an event step (:meth:`_event_step`, docs/mathematics.md). Returns what
        :meth:`_filter_steady` does, and the sensor value of each step (its last sample; NaN:
        none) for the map learner, and each step's :class:`StepEvent` for ``drift_std`` (None:
        a steady-state step; None for all: only such steps)."""
        n = model.size
        if n == 1:  # the node's tick: one step
            return self._filter_one(int(t_ns[0]), model, samples)
        count = np.bincount(samples.step, minlength=n)
        y = np.full(n, np.nan)
        y[samples.step] = samples.values  # the last sample of each step
        on_grid = samples.t_ns == t_ns[samples.step]
        simple = count == 1
        simple[samples.step[~on_grid]] = False
        if self.covariance.steady and bool(simple.all()):  # today's path, bit for bit
            d, al, up, kept, u = self._filter_steady(model, y)
            return d, al, up, kept, u, y, None
        drift, aligned, u = np.empty(n), np.empty(n), np.empty(n)
        updated, kept_all = np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
        events: list[StepEvent | None] = [None] * n
        bounds = np.searchsorted(samples.step, np.arange(n + 1), side="left").tolist()
        not_simple = np.flatnonzero(~simple)
        times, values = samples.t_ns.tolist(), samples.values.tolist()
        i = 0
        while i < n:
            if self.covariance.steady and simple[i]:
                j = int(not_simple[np.searchsorted(not_simple, i)]) if (
                    not_simple.size and not_simple[-1] > i) else n
                d, al, up, kept, uu = self._filter_steady(model[i:j], y[i:j])
                drift[i:j], aligned[i:j], updated[i:j], u[i:j] = d, al, up, uu
                if kept is not None:
                    kept_all[i:j] = kept
                i = j
                continue
            b0, b1 = bounds[i], bounds[i + 1]
            res = self._event_step(int(t_ns[i]), float(model[i]), times[b0:b1], values[b0:b1])
            if res is None:
                kept_all[i] = False
            else:
                drift[i], aligned[i], updated[i], u[i], events[i] = res
            i += 1
        kept_or_none = None if bool(kept_all.all()) else kept_all
        return drift, aligned, updated, kept_or_none, u, y, events

    def _filter_one(
        self, t_k: int, model: FloatArray, samples: SensorSamples
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray | None, FloatArray, FloatArray,
               list[StepEvent | None] | None]:
        """:meth:`_filter` of one step (grid time ``t_k``): the steady-state step while ``P``
        is at the steady state and the step has one sample, on ``t_k``; else the event
        step."""
        times = samples.t_ns.tolist()
        if self.covariance.steady and len(times) == 1 and times[0] == t_k:
            d, al, up, kept, u = self._filter_steady(model, samples.values)
            return d, al, up, kept, u, samples.values, None
        values = samples.values.tolist()
        y = np.array([values[-1] if values else math.nan])
        res = self._event_step(t_k, float(model[0]), times, values)
        if res is None:
            e = np.full(1, math.nan)
            return e, e, np.zeros(1, dtype=bool), np.zeros(1, dtype=bool), e, y, [None]
        theta, aligned, updated, u_k, event = res
        return (np.array([theta]), np.array([aligned]), np.array([updated]), None,
                np.array([u_k]), y, [event])

    def _event_step(
        self, t_k: int, model: float, times: list[int], values: list[float]
    ) -> tuple[float, float, bool, float, StepEvent] | None:
        """One step with its samples at their own times (docs/mathematics.md): the observer's
        delay line gives ``u_k`` (its step without a sample), then
        :meth:`SampleCovariance.step` the state. Returns ``(θ̂, aligned, updated, u_k, what
        the filter did for drift_std)``, or None for a step whose state was not finite
        (dropped, as in :meth:`_filter_steady`)."""
        obs = self.observer
        if not isinstance(obs, EventObserver):
            raise TypeError("off-grid sensor samples need an EventObserver")
        if obs.initialized:
            theta, xf = obs.state
        else:  # start-up (docs/mathematics.md): x_f from the step's first sample, else m + θ̂
            theta = obs.drift
            xf = values[0] if values else model + theta
        cov = self.covariance
        steady = cov.steady  # (drift_std's mirror starts the step there too)
        rejected = obs.rejected_steps
        predicted = obs.step(model, None)
        if obs.rejected_steps > rejected:  # the observer refused the step: state kept, P
            cov.predict(0.0, 0.0, 0.0, cov.period_ns)  # grows over it (the mirror's does too)
            return obs.drift, math.nan, False, math.nan, StepEvent((), cov.p11, (), steady)
        u = obs.delayed_model
        # Plain floats throughout (no numpy scalar, so no floating-point warning to silence).
        r = cov.step(float(theta), float(xf), float(u), t_k, times, values, obs.drift_bound)
        th_obs, xf_obs = obs.state
        if not (math.isfinite(r.theta) and math.isfinite(r.xf) and math.isfinite(predicted)
                and math.isfinite(th_obs) and math.isfinite(xf_obs)):
            self.bad_steps += 1
            obs.reset(self._good_drift)
            cov.reset()
            return None
        obs.set_state(r.theta, r.xf, r.updates > 0, r.clamped)
        self._good_drift = r.theta
        return r.theta, u + r.theta, r.updates > 0, u, StepEvent(r.z, r.p11, r.offsets, steady)

    def _filter_steady(
        self, model: FloatArray, y: FloatArray
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray | None, FloatArray]:
        """The observer over the steps: θ̂, the aligned value (eq. 26; NaN at a step the
        observer rejected), whether the sensor updated θ̂, which steps are kept (None:
        all) and the filter input ``u_k = m_{k-d}`` of each step.

        Batches of more than :data:`_LOOP_STEPS` run vectorised (:meth:`DriftObserver.run`);
        the node's ticks (one step or a few) and any batch whose result was not finite run
        step by step, where a step whose state is not finite is dropped, θ̂ goes back to the
        last good value and the delay line restarts (the estimator keeps its state finite,
        so this is a safety net, counted in :attr:`bad_steps`)."""
        obs = self.observer
        n = model.size
        if n > _LOOP_STEPS:
            snapshot = copy.deepcopy(obs)
            with np.errstate(over="ignore", invalid="ignore"):
                out = obs.run(model, y)
                aligned = out.delayed_model + out.drift
            theta, xf = obs.state
            if bool(np.isfinite(out.drift).all()) and math.isfinite(theta) and math.isfinite(xf):
                self._good_drift = theta
                # A sensor update happened where there was a sample and the step was not
                # rejected (a rejected step has no filter input: delayed_model NaN).
                return (out.drift, aligned, np.isfinite(y) & np.isfinite(out.delayed_model),
                        None, out.delayed_model)
            self.observer = obs = snapshot
        drift = np.empty(n)
        aligned = np.empty(n)
        updated = np.zeros(n, dtype=bool)
        kept = np.ones(n, dtype=bool)
        u = np.empty(n)
        for i, (m, yi) in enumerate(zip(model.tolist(), y.tolist())):
            before = obs.updates
            obs.step(m, yi)
            theta, xf = obs.state
            if not (math.isfinite(theta) and math.isfinite(xf)):
                self.bad_steps += 1
                obs.reset(self._good_drift)
                kept[i] = False
                continue
            self._good_drift = theta
            drift[i] = theta
            aligned[i] = obs.estimate_aligned
            updated[i] = obs.updates > before
            u[i] = obs.delayed_model
        return drift, aligned, updated, None if bool(kept.all()) else kept, u

    def _learn(
        self, t_ns: Int64Array, drift: FloatArray, u: FloatArray, y: FloatArray,
        speed: FloatArray, fuel: FloatArray, snapshot_ns: Sequence[int],
    ) -> tuple[FloatArray, list[MapSnapshot]]:
        """The learner over the steps (``y`` NaN where the sensor did not update θ̂), cut at
        the snapshot times (the learner gives the same for any cut)."""
        lr = self.learner
        assert lr is not None
        times = sorted(int(ts) for ts in snapshot_ns)
        marks = np.searchsorted(t_ns, np.asarray(times, dtype=np.int64),
                                side="right").tolist() if times else []
        mv, arrays = lr.run(drift, u, y, speed, fuel, marks)  # marks: steps <= each time
        snaps = [MapSnapshot(ts, dims, data) for ts, (dims, data) in zip(times, arrays)]
        self._map_value = float(mv[-1])
        ok = lr.operating_point_valid(float(speed[-1]), float(fuel[-1]))
        self.speed, self.fuel = (float(speed[-1]), float(fuel[-1])) if ok else (math.nan, math.nan)
        return mv, snaps

    # ----------------------------------------------------------------- estimates

    def estimate(self, model: float) -> tuple[float, float]:
        """Causal estimates of one valid model value: ``(m + θ̂, m + Θ̂ or the fallback)``;
        the second is NaN without a map. Counts map/fallback estimates."""
        theta = self.observer.drift
        lr = self.learner
        if lr is None:
            return model + theta, math.nan
        v = self._map_value
        if v == v:
            lr.map_estimates += 1
            est = model + v
            if self.value_range is not None:
                est = min(max(est, self.value_range[0]), self.value_range[1])
            return model + theta, est
        lr.fallback_estimates += 1
        return model + theta, model + theta

    def estimates(
        self, batch: StepBatch, t_ns: Int64Array, model: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Vectorised :meth:`estimate` of model messages stamped ``t_ns`` (valid values) against
        the steps of ``batch``: each uses the state after the last step at or before it
        (``t_k <= t``: every sensor sample stamped at or before ``t_k``; a tie counts as
        before, θ̂ₖ|ₖ). Returns ``(m + θ̂, m + Θ̂ or fallback)``, the second NaN without a
        map."""
        if t_ns.size == 0:
            return np.empty(0), np.empty(0)
        idx = np.searchsorted(batch.t_ns, t_ns, side="right") - 1
        have = idx >= 0
        j = np.maximum(idx, 0)
        theta = np.where(have, batch.drift[j] if batch.size else 0.0, batch.drift_before)
        est = model + theta
        lr = self.learner
        if lr is None:
            return est, np.full(t_ns.size, np.nan)
        mv = np.where(have, batch.map_value[j] if batch.size else 0.0, batch.map_value_before)
        from_map = np.isfinite(mv)
        n_map = int(np.count_nonzero(from_map))
        lr.map_estimates += n_map
        lr.fallback_estimates += int(t_ns.size) - n_map
        em = model + mv
        if self.value_range is not None:
            em = np.clip(em, self.value_range[0], self.value_range[1])
        return est, np.where(from_map, em, est)

    # ----------------------------------------------------------------- control

    def retune(
        self,
        a: float | None = None,
        delay_steps: int | None = None,
        noise_ratio: float | None = None,
        drift_std_window: int | None = None,
    ) -> None:
        """Change the observer's parameters (θ̂ kept) and follow them in ``drift_std`` and the
        learner's windows. Everything is validated before anything changes (the checks of
        :meth:`check_retune`); on ``ValueError`` nothing has changed."""
        obs = self.observer
        new_a = obs.a if a is None else a
        new_d = obs.delay_steps if delay_steps is None else delay_steps
        new_rho = obs.noise_ratio if noise_ratio is None else noise_ratio
        self.check_retune(new_a, new_d, new_rho, drift_std_window)
        # Checked: none of these can fail now.
        obs.retune(a=new_a, delay_steps=new_d, noise_ratio=new_rho)
        self.covariance.retune(new_a, new_rho)
        self.drift_std.retune(new_a, new_rho, drift_std_window)
        if self.learner is not None:
            self.learner.retune(a=new_a, delay_steps=new_d)
            self.learner.combine_warmup = self.drift_std.warmup_updates

    def check_retune(
        self, a: float, delay_steps: int, noise_ratio: float,
        drift_std_window: int | None = None,
    ) -> tuple[float, float]:
        """Raise ``ValueError`` (naming the parameter) if :meth:`retune` with these values
        would fail; change nothing. Returns the new gain ``(k1, k2)``."""
        obs = self.observer
        # Scratch objects (each raises ValueError naming the parameter); the learner needs
        # only a in [0, 1) and delay_steps >= 0, which the observer checks too.
        probe = DriftObserver(a, delay_steps, noise_ratio, max_delay_steps=obs.max_delay_steps,
                              drift_bound=obs.drift_bound)
        DriftStd(a, noise_ratio, self.drift_std.window if drift_std_window is None
                 else drift_std_window)
        return probe.gain

    def reset(self, initial_drift: float, initial_ratio: float = 0.0) -> None:
        """``~/reset``: θ̂ back to ``initial_drift`` (known to ``initial_ratio`` σv², as at
        the start), delay line and start-up state cleared, ``drift_std`` from scratch. The
        map is kept (:meth:`reset_map`)."""
        self.observer.reset(initial_drift)
        self.covariance.reset(initial_ratio)
        self._good_drift = initial_drift
        self.drift_std.reset(initial_ratio)
        if self.learner is not None:
            self.learner.restart()  # the delay line restarts: so does the map's prediction
            self.learner.observer_restarted()

    def reset_map(self) -> bool:
        """``~/reset_drift_map``: the map back to empty; False without a map."""
        if self.learner is None:
            return False
        self.learner.reset()
        self._map_value = math.nan
        return True

    def time_jump(self) -> None:
        """A backwards clock jump: delay line and start-up state reset, θ̂ and the map kept;
        no innovation or settled run spans the jump."""
        self.observer.reset(None)
        self.covariance.reset()
        self.drift_std.restart(steady=True)
        if self.learner is not None:
            self.learner.restart()

    # ----------------------------------------------------------------- checkpoints

    def to_checkpoint(self) -> dict[str, Any]:
        """JSON-ready state: ``drift``, ``drift_std`` and, with a map, ``drift_map``
        (:meth:`MapLearner.to_dict`, NaN as null)."""
        d: dict[str, Any] = {"drift": self.observer.drift, "drift_std": self.drift_std.to_dict()}
        if self.learner is not None:
            d["drift_map"] = map_to_jsonable(self.learner.to_dict())
        return d

    def restore_map(self, data: object) -> None:
        """Load a checkpoint's ``drift_map`` entry into the learner.

        Raises:
            ValueError: no map here, another grid, or corrupt data (the reason); nothing
                changes then.
        """
        if self.learner is None:
            raise ValueError("the drift map is not enabled")
        self.learner.load_dict(map_from_jsonable(data))
        self._map_value = math.nan

    def restore_drift_std(self, data: object) -> bool:
        """Load a checkpoint's ``drift_std`` entry; False (nothing changes) if it belongs to
        another ``a`` / ``noise_ratio`` or is unsound."""
        return self.drift_std.load_dict(data)
