"""Sampling semantics shared by the live node and offline replay.

The filter steps at clock times that are integer multiples of ``sample_period``
(``t_k = k * period``), starting at the first grid time at or after the first model sample.
At step ``t_k`` it takes a zero-order hold of the inputs:

* the model value is the latest model message stamped ``<= t_k``, if it is at most
  ``model_timeout`` old; otherwise there is no model value and the step is skipped;
* the sensor value is the latest sensor message stamped ``<= t_k``, if it is at most
  ``sensor_timeout`` old; otherwise the step is a prediction only.

A non-finite message value (NaN, +-inf), or a finite one outside ``valid_range`` (implausible
for a NOx signal, e.g. a wrongly scaled channel or a 1e308 glitch; the node and replay pass the
parameter of that name), is an invalid sample: it is
counted, and it replaces the held value (a sensor that reports "invalid" is not held at its
last good value). So no value that could overflow the filter ever reaches it.

The live node stamps messages with its clock on receipt and calls :meth:`Sampler.advance`
from its timer (on the wall clock) or whenever ``/clock`` moves past a grid time (under sim
time, see :mod:`drift_observer.ros.live`); ``replay`` stamps them with the bag's log time and calls
it per chunk. Both go through this one class, so both see the same steps.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from .sensor_events import SensorSamples, no_samples
from .units import NS_PER_S

__all__ = ["VALID_RANGE", "SampledSteps", "Sampler", "SamplerCounters", "SensorSamples"]

#: Default plausible range of model and sensor values (ppm). NOx sensors measure about
#: 0 .. 3000 ppm (with a small negative offset near zero); a drifting model can go negative
#: and overshoot in transients. The margins on both sides leave room for that while a value
#: that can only be a fault (a scaling error, a 1e308 glitch) is rejected.
VALID_RANGE = (-500.0, 5000.0)
# advance() enumerates at most this many steps densely; beyond, only those that can have a
# model value (see Sampler._model_steps).
_DENSE_LIMIT = 100_000


class SampledSteps(NamedTuple):
    """Steps produced by one :meth:`Sampler.advance` call (NaN = no value).

    ``sensor`` is the zero-order hold of the sensor at each step (the latest valid sample
    at most ``sensor_timeout`` old: what says whether the sensor is silent); ``samples`` are
    the valid sensor samples of the steps, each in the step whose interval
    ``((k-1) period, k period]`` holds it, which the filter uses once at their own time
    (docs/mathematics.md)."""

    t_ns: npt.NDArray[np.int64]
    model: npt.NDArray[np.float64]
    sensor: npt.NDArray[np.float64]
    samples: SensorSamples = no_samples()


@dataclass
class SamplerCounters:
    """Message-level counts."""

    model_msgs: int = 0
    sensor_msgs: int = 0
    #: Messages that are no sample: non-finite or outside ``valid_range``.
    rejected_model: int = 0
    rejected_sensor: int = 0
    #: Of those, the finite ones outside ``valid_range``.
    implausible_model: int = 0
    implausible_sensor: int = 0
    #: Valid sensor samples handed to a step (each once, at its own time).
    sensor_samples: int = 0
    #: Valid sensor samples in no step: stamped before the first step's interval, or in
    #: the interval of a step without a model value (no step runs there).
    unused_sensor: int = 0
    #: Sensor samples that arrived stamped at or before a step already computed (or before
    #: a newer sensor stamp): applied at the start of the next step if at most one
    #: ``sample_period`` late, else rejected (:attr:`late_rejected_sensor`).
    late_sensor: int = 0
    late_rejected_sensor: int = 0


#: Longest step period (ns): one hour; grid times must stay far inside int64.
_MAX_PERIOD_NS = 3600 * NS_PER_S
#: Largest time in ns (int64): a longer timeout is "never" (numpy compares int64 times).
_MAX_NS = 2**63 - 1


def _seconds_to_ns(name: str, value: float) -> int:
    if not (0.0 < value < math.inf):
        raise ValueError(f"{name} must be in (0, inf) s, got {value!r}")
    ns = value * NS_PER_S
    return _MAX_NS if ns >= _MAX_NS else round(ns)


class _Stream:
    """Pending messages of one input plus the latest one already applied to a step."""

    def __init__(self) -> None:
        self.t: list[npt.NDArray[np.int64]] = []
        self.v: list[npt.NDArray[np.float64]] = []
        self.scalar_t: list[int] = []
        self.scalar_v: list[float] = []
        self.last_t: int | None = None  # newest stamp seen (monotonicity check)
        self.held_t: int | None = None  # latest message applied to a processed step
        self.held_v = math.nan

    def check(self, t0: int, name: str) -> None:
        if self.last_t is not None and t0 < self.last_t:
            raise ValueError(
                f"{name} timestamps go backwards ({t0} ns after {self.last_t} ns)"
            )

    def append_batch(
        self,
        name: str,
        t_in: npt.ArrayLike,
        v_in: npt.ArrayLike,
        good_of: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.bool_]],
    ) -> tuple[int, int, int]:
        """Append many messages (sorted by stamp); values that are not ``good_of`` become NaN.

        Returns ``(messages, rejected, rejected of them finite)``; raises ``ValueError`` for
        stamps and values of different lengths, or stamps before the stream's last one.
        """
        t = np.asarray(t_in, dtype=np.int64)
        v = np.asarray(v_in, dtype=np.float64)
        if t.size == 0:
            return 0, 0, 0
        if t.shape != v.shape:
            raise ValueError(f"{name}: stamps and values differ in length")
        self.check(int(t[0]), name)
        if t.size > 1 and bool(np.any(t[1:] < t[:-1])):
            raise ValueError(f"{name} timestamps go backwards")
        good = good_of(v)
        bad = int(v.size - np.count_nonzero(good))
        finite_bad = int(np.count_nonzero(np.isfinite(v) & ~good))
        if bad:
            v = np.where(good, v, np.nan)  # a copy: the caller's array is not changed
        self.pending()  # flush scalar messages first, keeping order
        self.t.append(t)
        self.v.append(v)
        self.last_t = int(t[-1])
        return int(t.size), bad, finite_bad

    def pending(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        if self.scalar_t:
            self.t.append(np.asarray(self.scalar_t, dtype=np.int64))
            self.v.append(np.asarray(self.scalar_v, dtype=np.float64))
            self.scalar_t, self.scalar_v = [], []
        if not self.t:
            return np.empty(0, np.int64), np.empty(0, np.float64)
        if len(self.t) > 1:
            self.t = [np.concatenate(self.t)]
            self.v = [np.concatenate(self.v)]
        return self.t[0], self.v[0]

    def pending_lists(self) -> tuple[list[int], list[float]]:
        """:meth:`pending` as lists (without a copy while only single messages are pending:
        read them, do not change them)."""
        if not self.t:
            return self.scalar_t, self.scalar_v
        t, v = self.pending()
        return t.tolist(), v.tolist()

    def hold_one(self, g: int, timeout_ns: int) -> float:
        """:meth:`hold` at the one grid time ``g`` (the node's tick), in plain Python while
        only single messages are pending: the same value (a message's own float or NaN)."""
        if self.t:
            return float(self.hold(np.array([g], dtype=np.int64), timeout_ns)[0])
        ts, vs = self.scalar_t, self.scalar_v
        used = bisect.bisect_right(ts, g)
        if used:
            src_t, src_v = int(ts[used - 1]), float(vs[used - 1])
            self.held_t, self.held_v = src_t, src_v
            self.scalar_t, self.scalar_v = ts[used:], vs[used:]
        elif self.held_t is None:
            return math.nan
        else:
            src_t, src_v = self.held_t, self.held_v
        return src_v if g - src_t <= timeout_ns and math.isfinite(src_v) else math.nan

    def hold(
        self, grid: npt.NDArray[np.int64], timeout_ns: int
    ) -> npt.NDArray[np.float64]:
        """Zero-order hold of this stream at ``grid``; consumes messages up to grid[-1]."""
        t, v = self.pending()
        if t.size:
            idx = np.searchsorted(t, grid, side="right") - 1
            have = idx >= 0
            src_t = t[np.maximum(idx, 0)]
            src_v = v[np.maximum(idx, 0)]
        else:
            have = np.zeros(grid.shape, dtype=bool)
            src_t = np.zeros(grid.shape, dtype=np.int64)
            src_v = np.full(grid.shape, np.nan)
        if self.held_t is not None:
            src_t = np.where(have, src_t, self.held_t)
            src_v = np.where(have, src_v, self.held_v)
            have = np.ones(grid.shape, dtype=bool)
        out = np.where(have & (grid - src_t <= timeout_ns) & np.isfinite(src_v), src_v, np.nan)
        used = int(np.searchsorted(t, grid[-1], side="right"))
        if used:
            self.held_t, self.held_v = int(t[used - 1]), float(v[used - 1])
            self.t = [t[used:]] if used < t.size else []
            self.v = [v[used:]] if used < t.size else []
        return out


class Sampler:
    """Step grid, zero-order hold and input timeouts (see the module docstring).

    Args:
        sample_period: step period (s), > 0.
        sensor_timeout: oldest sensor sample still used (s), > 0.
        model_timeout: oldest model sample still used (s), > 0.
        valid_range: ``(lo, hi)``, the plausible values (ppm, closed); others are rejected.
            None (the default for other users of the grid): only non-finite values are.
            The node and replay pass the ``valid_range`` parameter.
    """

    def __init__(
        self,
        sample_period: float,
        sensor_timeout: float,
        model_timeout: float = 0.5,
        valid_range: tuple[float, float] | None = None,
    ) -> None:
        self.period_ns = _seconds_to_ns("sample_period", sample_period)
        if not (1 <= self.period_ns <= _MAX_PERIOD_NS):
            raise ValueError(
                f"sample_period must be in [1e-09, {_MAX_PERIOD_NS // NS_PER_S}] s, got "
                f"{sample_period!r}"
            )
        self.sensor_timeout_ns = _seconds_to_ns("sensor_timeout", sensor_timeout)
        self.model_timeout_ns = _seconds_to_ns("model_timeout", model_timeout)
        if valid_range is None:
            lo, hi = -math.inf, math.inf
        else:
            lo, hi = (float(v) for v in valid_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f"valid_range must be [lo, hi] with finite lo < hi, got {valid_range!r}"
                )
        self.valid_range = (lo, hi)
        self.counters = SamplerCounters()
        self.reset()

    def plausible(self, value: float) -> bool:
        """True if ``value`` is a sample: finite and inside ``valid_range``."""
        lo, hi = self.valid_range
        return math.isfinite(value) and lo <= value <= hi

    def plausible_mask(self, values: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """:meth:`plausible` of every value (e.g. to write no estimate for the others)."""
        v = np.asarray(values, dtype=np.float64)
        lo, hi = self.valid_range
        mask: npt.NDArray[np.bool_] = np.isfinite(v) & (v >= lo) & (v <= hi)
        return mask

    def _check(self, value: float, model: bool) -> bool:
        """Count one message; True if it is a sample (:meth:`plausible`)."""
        c = self.counters
        lo, hi = self.valid_range
        ok = math.isfinite(value) and lo <= value <= hi
        if model:
            c.model_msgs += 1
        else:
            c.sensor_msgs += 1
        if not ok:
            finite = math.isfinite(value)
            if model:
                c.rejected_model += 1
                c.implausible_model += finite
            else:
                c.rejected_sensor += 1
                c.implausible_sensor += finite
        return ok

    def reset(self) -> None:
        """Forget all messages and the grid position (e.g. after a backwards time jump)."""
        self._model = _Stream()
        self._sensor = _Stream()
        self._next_k: int | None = None
        #: A model message stamped after this time (ns) has a step due before it
        #: (:meth:`due` with ``inclusive=False``): the grid time of the next step.
        self.next_step_ns: int | float = math.inf

    def set_timeouts(
        self, sensor_timeout: float | None = None, model_timeout: float | None = None
    ) -> None:
        """Change the input timeouts (s); applies from the next step."""
        if sensor_timeout is not None:
            self.sensor_timeout_ns = _seconds_to_ns("sensor_timeout", sensor_timeout)
        if model_timeout is not None:
            self.model_timeout_ns = _seconds_to_ns("model_timeout", model_timeout)

    # ----------------------------------------------------------------- input

    def _first(self, t0: int) -> None:
        if self._next_k is None:
            self._set_next(-(-t0 // self.period_ns))  # first grid time >= t0

    def add_model(self, t_ns: int, value: float) -> bool:
        """One model message stamped ``t_ns``; returns False if it is no sample."""
        s = self._model
        s.check(t_ns, "model")
        ok = self._check(value, model=True)
        s.last_t = t_ns
        s.scalar_t.append(t_ns)
        s.scalar_v.append(value if ok else math.nan)
        self._first(t_ns)
        return ok

    def add_sensor(self, t_ns: int, value: float) -> bool:
        """One sensor message stamped ``t_ns``; returns False if it is no sample (invalid,
        or late by more than one period).

        A late sample, stamped at or before the last step already produced or before the
        newest sensor stamp (a ``source`` stamp that came late), is never dropped silently:
        if it is at most one ``sample_period`` older than the earliest time still open
        (just after the last step, or the newest stamp), it is applied there, at the start
        of the next step (counted in ``late_sensor``); an older one is rejected (counted in
        ``late_rejected_sensor``)."""
        s = self._sensor
        t_ns = int(t_ns)
        open_ns = self._open_ns()
        if t_ns < open_ns:
            self.counters.late_sensor += 1
            if t_ns < open_ns - self.period_ns:
                self.counters.late_rejected_sensor += 1
                self._check(value, model=False)
                return False
            t_ns = open_ns
        s.check(t_ns, "sensor")
        ok = self._check(value, model=False)
        s.last_t = t_ns
        s.scalar_t.append(t_ns)
        s.scalar_v.append(value if ok else math.nan)
        return ok

    def _open_ns(self) -> int:
        """The earliest sensor stamp a later step can still use in order (see
        :meth:`add_sensor`)."""
        lo = -(2**63)
        if self._next_k is not None:
            lo = (self._next_k - 1) * self.period_ns + 1
        last = self._sensor.last_t
        return lo if last is None else max(lo, last)

    def extend(
        self,
        model_t: npt.ArrayLike,
        model_v: npt.ArrayLike,
        sensor_t: npt.ArrayLike,
        sensor_v: npt.ArrayLike,
    ) -> None:
        """Many messages at once (each stream sorted by stamp), as replay reads them."""
        t0 = np.asarray(model_t, dtype=np.int64)
        n, bad, implausible = self._model.append_batch("model", t0, model_v, self.plausible_mask)
        c = self.counters
        if n:
            self._first(int(t0[0]))
            c.model_msgs += n
            c.rejected_model += bad
            c.implausible_model += implausible
        n, bad, implausible = self._sensor.append_batch(
            "sensor", sensor_t, sensor_v, self.plausible_mask)
        c.sensor_msgs += n
        c.rejected_sensor += bad
        c.implausible_sensor += implausible

    def _set_next(self, k: int) -> None:
        self._next_k = k
        self.next_step_ns = k * self.period_ns

    def due(self, now_ns: int, inclusive: bool = True) -> bool:
        """True if :meth:`advance` with these arguments would produce or skip a step (else it
        returns no step and changes nothing): what the node asks at every model message."""
        return now_ns >= self.next_step_ns if inclusive else now_ns > self.next_step_ns

    def advance(self, now_ns: int, inclusive: bool = True) -> SampledSteps:
        """All steps with ``t_k <= now_ns`` (``< now_ns`` if not inclusive) not yet produced.

        Messages stamped after the last step produced stay pending for later steps.
        """
        if self._next_k is None:
            return SampledSteps(np.empty(0, np.int64), np.empty(0), np.empty(0))
        p = self.period_ns
        k_last = now_ns // p if inclusive else (now_ns - 1) // p
        if k_last < self._next_k:
            return SampledSteps(np.empty(0, np.int64), np.empty(0), np.empty(0))
        if k_last == self._next_k:  # one step (the node's tick): plain Python
            return self._advance_one(k_last * p)
        if k_last - self._next_k >= _DENSE_LIMIT:
            grid = self._model_steps(self._next_k, k_last)
            self._set_next(k_last + 1)
            if grid.size == 0:
                return SampledSteps(np.empty(0, np.int64), np.empty(0), np.empty(0))
        else:
            grid = np.arange(self._next_k, k_last + 1, dtype=np.int64) * p
        model = self._model.hold(grid, self.model_timeout_ns)
        samples = self._samples(grid, model)
        sensor = self._sensor.hold(grid, self.sensor_timeout_ns)
        self._set_next(k_last + 1)
        return SampledSteps(grid, model, sensor, samples)

    def _advance_one(self, g: int) -> SampledSteps:
        """:meth:`advance` producing the one step at grid time ``g``."""
        model = self._model.hold_one(g, self.model_timeout_ns)
        t, v = self._sensor.pending_lists()
        samples = self._samples_of_one(g, math.isfinite(model), t, v)
        sensor = self._sensor.hold_one(g, self.sensor_timeout_ns)
        self._set_next(g // self.period_ns + 1)
        return SampledSteps(np.array([g], dtype=np.int64), np.array([model]),
                            np.array([sensor]), samples)

    def _samples(
        self, grid: npt.NDArray[np.int64], model: npt.NDArray[np.float64]
    ) -> SensorSamples:
        """The valid pending sensor samples up to ``grid[-1]``, each with the index of its
        step (the first grid time at or after it); a sample whose own step is not in
        ``grid`` or has no model value (no step runs there), or lies before the first step,
        is counted unused."""
        t, v = self._sensor.pending()
        if grid.size == 1 and t.size <= 8:  # the node's tick: a few samples, plain Python
            return self._samples_of_one(int(grid[0]), math.isfinite(float(model[0])),
                                        t.tolist(), v.tolist())
        n = int(np.searchsorted(t, grid[-1], side="right"))
        t, v = t[:n], v[:n]
        ok = np.isfinite(v)
        t, v = t[ok], v[ok]
        own = -(-t // self.period_ns) * self.period_ns  # grid time of each sample's step
        idx = np.searchsorted(grid, own, side="left")
        inside = idx < grid.size
        inside[inside] = (grid[idx[inside]] == own[inside]) & np.isfinite(model[idx[inside]])
        c = self.counters
        used = int(np.count_nonzero(inside))
        c.sensor_samples += used
        c.unused_sensor += int(t.size) - used
        if used == t.size:
            return SensorSamples(t, v, idx.astype(np.int64))
        return SensorSamples(t[inside], v[inside], idx[inside].astype(np.int64))

    def _samples_of_one(self, g: int, step: bool, t: list[int],
                        v: list[float]) -> SensorSamples:
        """:meth:`_samples` for the one grid time ``g`` (what the node's ticks ask for);
        ``step``: it has a model value."""
        ts: list[int] = []
        vs: list[float] = []
        unused = 0
        for ti, vi in zip(t, v):
            if ti > g:
                break
            if vi == vi:  # a valid sample (an invalid one is NaN here)
                if step and ti > g - self.period_ns:
                    ts.append(ti)
                    vs.append(vi)
                else:
                    unused += 1
        self.counters.sensor_samples += len(ts)
        self.counters.unused_sensor += unused
        return SensorSamples(np.array(ts, dtype=np.int64), np.array(vs, dtype=np.float64),
                             np.zeros(len(ts), dtype=np.int64))

    def _model_steps(self, k0: int, k1: int) -> npt.NDArray[np.int64]:
        """Grid times in steps ``k0..k1`` at which a model value can exist.

        A step has a model value exactly when it lies in ``[t_i, t_i + model_timeout]`` of
        some model message ``t_i`` (the latest one at or before the step is then at least as
        fresh). Steps outside every such interval are skipped by the filter and produce no
        output, so a very long stretch (e.g. the clock jumping ahead by hours) need not be
        enumerated: memory stays bounded by the messages held.
        """
        p, to = self.period_ns, self.model_timeout_ns
        t, _ = self._model.pending()
        if self._model.held_t is not None:
            t = np.concatenate(([self._model.held_t], t))
        t = t[t <= k1 * p]
        if t.size == 0:
            return np.empty(0, np.int64)
        start = np.maximum(-(-t // p), k0)
        end = np.minimum((t + to) // p, k1)
        # Intervals come sorted (t is); keep only what each adds beyond the previous ends.
        prev_end = np.concatenate(([k0 - 1], np.maximum.accumulate(end)[:-1]))
        start = np.maximum(start, prev_end + 1)
        length = np.maximum(end - start + 1, 0)
        total = int(length.sum())
        offsets = np.repeat(start - np.concatenate(([0], np.cumsum(length)[:-1])), length)
        steps: npt.NDArray[np.int64] = (offsets + np.arange(total, dtype=np.int64)) * p
        return steps


class OperatingPointSampler:
    """The engine's operating point (``engine/speed``, ``engine/fuel_mass``) on the steps of a
    :class:`Sampler`: the same zero-order hold and timeout semantics (the one ``_Stream``),
    sampled at the grid times :meth:`Sampler.advance` produced (:meth:`hold`).

    A step gets the latest speed (fuel) message stamped ``<= t_k`` if it is at most
    ``op_timeout`` old, else NaN (stale). A non-finite message value is no sample: it is
    counted and replaces the held value. Plausibility (a negative or absurd speed) is the
    drift map learner's concern (its valid ranges); the raw values pass through.

    Args:
        op_timeout: oldest operating-point sample still used (s), > 0.
    """

    def __init__(self, op_timeout: float) -> None:
        self.timeout_ns = _seconds_to_ns("op_timeout", op_timeout)
        self.speed_msgs = 0
        self.fuel_msgs = 0
        self.rejected_speed = 0
        self.rejected_fuel = 0
        self.reset()

    def reset(self) -> None:
        """Forget all messages (with :meth:`Sampler.reset`, e.g. after a time jump)."""
        self._speed = _Stream()
        self._fuel = _Stream()

    def set_timeout(self, op_timeout: float) -> None:
        """Change the timeout (s); applies from the next step."""
        self.timeout_ns = _seconds_to_ns("op_timeout", op_timeout)

    def _add(self, stream: _Stream, name: str, t_ns: int, value: float) -> bool:
        stream.check(t_ns, name)
        stream.last_t = t_ns
        stream.scalar_t.append(t_ns)
        ok = math.isfinite(value)
        stream.scalar_v.append(value if ok else math.nan)
        return ok

    def add_speed(self, t_ns: int, value: float) -> bool:
        """One ``engine/speed`` message stamped ``t_ns``; False if it is no sample."""
        ok = self._add(self._speed, "speed", t_ns, value)
        self.speed_msgs += 1
        self.rejected_speed += not ok
        return ok

    def add_fuel(self, t_ns: int, value: float) -> bool:
        """One ``engine/fuel_mass`` message stamped ``t_ns``; False if it is no sample."""
        ok = self._add(self._fuel, "fuel", t_ns, value)
        self.fuel_msgs += 1
        self.rejected_fuel += not ok
        return ok

    def extend(
        self,
        speed_t: npt.ArrayLike,
        speed_v: npt.ArrayLike,
        fuel_t: npt.ArrayLike,
        fuel_v: npt.ArrayLike,
    ) -> None:
        """Many messages at once (each stream sorted by stamp), as replay reads them."""
        n, bad, _ = self._speed.append_batch("speed", speed_t, speed_v, np.isfinite)
        self.speed_msgs += n
        self.rejected_speed += bad
        n, bad, _ = self._fuel.append_batch("fuel", fuel_t, fuel_v, np.isfinite)
        self.fuel_msgs += n
        self.rejected_fuel += bad

    def hold(
        self, grid: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Speed and fuel at the grid times (sorted, each later than the previous call's);
        consumes messages up to ``grid[-1]``."""
        if grid.size == 0:
            return np.empty(0), np.empty(0)
        if grid.size == 1:  # the node's tick
            g = int(grid[0])
            return (np.array([self._speed.hold_one(g, self.timeout_ns)]),
                    np.array([self._fuel.hold_one(g, self.timeout_ns)]))
        return (self._speed.hold(grid, self.timeout_ns),
                self._fuel.hold(grid, self.timeout_ns))
