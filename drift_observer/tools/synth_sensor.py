"""``synth``'s sensor at its own log times (``sensor_timing = "events"``, docs/mathematics.md).

The paper's sensor model exactly, as the per-sample filter
(:mod:`drift_observer.core.sensor_events`) sees it: over the grid interval
``((k-1) period, k period]`` the lag's input is the truth at ``t_{k-d}``
(``d = round(tau / period)``; before the start, the first truth), held; the lag
``T = -period / ln a`` is exact, ``x_k = a x_{k-1} + (1 - a) u_k`` at grid times and
``x(t) = phi x_{k-1} + (1 - phi) u_k`` with ``phi = a^((t - t_{k-1}) / period)`` at a sample
stamped ``t`` (its log time, ns) in that interval. Samples are at ``phase + i / rate`` after
the start, jittered (normal, std ``jitter``, clipped to 0.4 sample periods), plus white noise;
NaN during the warm-up. Generated segment by segment with flat memory.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core._iir import lfilter
from ..core.estimator import tau_to_steps
from ..core.topics import SENSOR_TOPIC
from ..core.units import NS_PER_S, FloatArray, Int64Array
from ..io.bags import Series

__all__ = ["EventSensor", "check_sensor_timing", "sensor_options"]


def check_sensor_timing(timing: str, rate: float, phase: float, jitter: float) -> None:
    """Raise ``ValueError`` naming the first of the sensor's timing fields out of its domain."""
    if timing not in ("fine", "events"):
        raise ValueError(f"sensor_timing must be fine or events, got {timing!r}")
    if not (0.0 <= phase < 1.0 / rate):
        raise ValueError(f"sensor_phase must be in [0, 1/sensor_rate) s, got {phase!r}")
    if not (0.0 <= jitter < math.inf):
        raise ValueError(f"sensor_jitter must be in [0, inf), got {jitter!r}")


def sensor_options(rate: float | None, phase: float | None, jitter: float | None,
                   default_rate: float) -> dict[str, Any]:
    """The Scenario's sensor fields of ``synth --sensor-rate/--sensor-phase/--sensor-jitter``
    (None: not given): ``sensor_timing = "events"`` if any is given."""
    given = {k: v for k, v in (("sensor_rate", rate), ("sensor_phase", phase),
                               ("sensor_jitter", jitter)) if v is not None}
    if not given:
        return {"sensor_rate": default_rate}
    return {**given, "sensor_timing": "events"}


@dataclass
class EventSensor:
    """The sensor of the module docstring (times in s unless ``_ns``)."""

    a: float
    tau: float
    sample_period: float
    rate: float
    phase: float
    jitter: float
    noise: float
    warmup: float
    duration: float
    start_ns: int

    def __post_init__(self) -> None:
        self.p = round(self.sample_period * NS_PER_S)
        self.d = tau_to_steps(self.tau, self.sample_period)
        self.n = math.floor((self.duration - self.phase) * self.rate) + 1
        self.k_done: int | None = None  # last grid index whose x is kept ...
        self.x_done = math.nan  # ... and that x

    def _inputs(self, k: Int64Array, truth: Callable[[FloatArray], FloatArray]) -> FloatArray:
        """``u_k``: the truth at ``t_{k-d}`` (at the start before it)."""
        return truth(np.maximum((k - self.d) * self.p - self.start_ns, 0) / NS_PER_S)

    def _grid_x(self, k_last: int,
                truth: Callable[[FloatArray], FloatArray]) -> tuple[int, FloatArray]:
        """x at grid indices ``k0 .. k_last`` (``k0``: the last one kept); returns k0 too."""
        a = self.a
        if self.k_done is None:  # steady state before the first grid time
            k0 = -(-self.start_ns // self.p) - 1
            self.k_done, self.x_done = k0, float(self._inputs(np.array([k0]), truth)[0])
        k0 = self.k_done
        ks = np.arange(k0 + 1, k_last + 1, dtype=np.int64)
        x = lfilter([1.0 - a], [1.0, -a], self._inputs(ks, truth), zi=[a * self.x_done])[0]
        return k0, np.concatenate(([self.x_done], x))

    def write(self, s0: float, s1: float, truth: Callable[[FloatArray], FloatArray],
              rng: np.random.Generator, series: dict[str, Series]) -> None:
        """The samples with nominal time ``phase + i / rate`` in ``[s0, s1)`` into
        ``series``."""
        i0 = max(0, math.ceil((s0 - self.phase) * self.rate))
        i1 = min(math.ceil((s1 - self.phase) * self.rate), self.n)
        if i0 >= i1:
            return
        rel = self.phase + np.arange(i0, i1) / self.rate
        if self.jitter > 0.0:
            lim = 0.4 / self.rate
            rel = rel + np.clip(rng.normal(0.0, self.jitter, rel.size), -lim, lim)
        ts = self.start_ns + np.round(np.clip(rel, 0.0, None) * NS_PER_S).astype(np.int64)
        k = -(-ts // self.p)  # each sample's grid interval ((k-1) p, k p]
        k0, xs = self._grid_x(int(k[-1]), truth)
        phi = self.a ** ((ts - (k - 1) * self.p) / self.p)
        y = phi * xs[k - 1 - k0] + (1.0 - phi) * self._inputs(k, truth)
        # Keep x at the grid time before the last sample's interval: later samples fall in
        # that interval or after it (the stamps increase).
        keep = int(k[-1]) - 1
        self.k_done, self.x_done = keep, float(xs[keep - k0])
        y = y + rng.normal(0.0, self.noise, y.size)
        y[self.phase + np.arange(i0, i1) / self.rate < self.warmup] = np.nan  # nominal time
        series[SENSOR_TOPIC] = Series(ts, y)
