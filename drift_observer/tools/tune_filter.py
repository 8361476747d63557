"""The per-sample filter ``tune`` scores (docs/mathematics.md): θ̂ at every step, every
sample's innovation.

Owns one run of the per-sample Kalman filter over a recording for one noise ratio, keeping what
the innovation likelihood of :mod:`drift_observer.tools.tune` needs. The filter is the one
replay and the node run: the event step of
:class:`~drift_observer.core.sensor_events.SampleCovariance` (its :meth:`predict` and
:meth:`update`), so each sample is used once, at its own time, with the exact lag between
events and the time-varying gain of the 2x2 Riccati recursion (eq. 6 over the interval):

* step ``k`` covers ``((k-1)·P, k·P]``; it predicts to each sample's time, updates with the
  sample (``H = [0, 1]``) and finally predicts to ``t_k``; ``P`` starts at the steady state;
* each update's innovation ``e = y - x_f^-`` has the variance ``S σv²`` with
  ``S = P22^- + 1`` (``P`` in units of σv², as in the module above); on a sensor sampled on
  the grid with ``P`` at its fixed point ``S = 1/(1 - k2)``, the steady-state innovation
  variance of eq. (5)-(6).

Delay: ``tau = (d + phi)·P`` steps. With ``phi = 0`` the input over step ``k`` is
``u_k = m_{k-d}`` (docs/mathematics.md), the node's filter exactly. A fractional delay (what
``identify`` fits, so that the node's rounding of ``tau`` to whole steps is not mistaken for
drift) feeds ``m_{k-d-1}`` for the first ``phi·P`` of the interval and ``m_{k-d}`` after it:
the held model delayed by a continuous ``tau``, the model of
:mod:`drift_observer.tools.identify_fit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.sensor_events import SampleCovariance
from ..core.units import FloatArray, Int64Array

__all__ = ["FilterRun", "SampleInputs", "Walk", "event_walk", "run_filter"]


@dataclass(frozen=True)
class SampleInputs:
    """What the filter runs on.

    ``model``: the model at each step, held over its gaps (no NaN); ``step``, ``t_ns``,
    ``values``: the sensor samples in time order, the step ``k`` whose interval holds each,
    its time (ns, on the axis where step ``k`` is at ``k·period_ns``) and value.
    """

    model: FloatArray
    step: Int64Array
    t_ns: Int64Array
    values: FloatArray
    period_ns: int


@dataclass(frozen=True)
class FilterRun:
    """One run: θ̂ after every step's samples (θ̂ₖ|ₖ), and per sample the innovation and its
    variance in units of σv²."""

    theta: FloatArray
    innovation: FloatArray
    variance: FloatArray


@dataclass(frozen=True)
class Walk:
    """The per-sample filter's events over a recording for one delay (module docstring): in
    time order, a prediction over ``h`` ns (nothing if ``h <= 0``) with the held input ``u``,
    then the update with sample ``j`` (``-1``: none); ``end`` is ``k`` where the event is the
    prediction to ``t_k`` that closes step ``k`` (``-1`` elsewhere). The same for every noise
    ratio, so it is built once per recording and delay (:func:`event_walk`)."""

    h: list[int]
    u: list[float]
    j: list[int]
    end: list[int]
    #: The first step holds a sample: ``x_f`` starts at it (else at ``m_0 + θ̂``).
    starts_at_sample: bool


def event_walk(inp: SampleInputs, delay: float) -> Walk:
    """The :class:`Walk` of ``inp`` with the (possibly fractional) ``delay`` in steps: over
    step ``k`` the input is ``m_{k-d-1}`` for the first ``phi·P`` of the interval and
    ``m_{k-d}`` after it (``delay = d + phi``)."""
    p = inp.period_ns
    d = math.floor(delay + 1e-9)
    phi = delay - d
    switch = round(phi * p) if phi > 1e-6 else 0
    m = inp.model.tolist()
    n = len(m)
    bounds = np.searchsorted(inp.step, np.arange(n + 1), side="left").tolist()
    times = inp.t_ns.tolist()
    hs: list[int] = []
    us: list[float] = []
    js: list[int] = []
    ends: list[int] = []

    def event(h: int, u: float, j: int, end: int) -> None:
        hs.append(h)
        us.append(u)
        js.append(j)
        ends.append(end)

    for k in range(n):
        u_new = m[k - d] if k >= d else m[0]
        u_old = m[k - d - 1] if k > d else m[0]
        t_prev = (k - 1) * p
        t_sw = t_prev + switch
        for j in range(bounds[k], bounds[k + 1]):
            t = times[j]
            if t_prev < t_sw:
                mid = min(t, t_sw)
                event(mid - t_prev, u_old, -1, -1)
                t_prev = mid
            event(t - t_prev, u_new, j, -1)
            t_prev = max(t_prev, t)
        if t_prev < t_sw:
            event(t_sw - t_prev, u_old, -1, -1)
            t_prev = t_sw
        event(k * p - t_prev, u_new, -1, k)
    return Walk(hs, us, js, ends, bool(times) and bounds[1] > 0)


def run_filter(inp: SampleInputs, a: float, noise_ratio: float, delay: float,
               theta0: float, walk: Walk | None = None) -> FilterRun:
    """The per-sample filter (module docstring) from θ̂ = ``theta0`` (``x_f``: the first
    step's first sample, else ``m_0 + theta0``, as the node starts), with the (possibly
    fractional) ``delay`` in steps; ``walk``: its :func:`event_walk`, if built already."""
    w = event_walk(inp, delay) if walk is None else walk
    cov = SampleCovariance(a, noise_ratio, inp.period_ns)
    values = inp.values.tolist()
    theta_out = np.empty(inp.model.size)
    e_out = np.empty(len(values))
    s_out = np.empty(len(values))
    theta = float(theta0)
    # Start-up as the node's (mathematics.md): x_f from the first step's first sample, else m + θ̂.
    xf = values[0] if w.starts_at_sample else float(inp.model[0]) + theta
    for h, u, j, end in zip(w.h, w.u, w.j, w.end):
        xf = cov.predict(theta, xf, u, h)
        if j >= 0:
            e_out[j] = values[j] - xf
            s_out[j] = cov.p22 + 1.0
            theta, xf = cov.update(theta, xf, values[j])
        elif end >= 0:
            cov.settle()
            theta_out[end] = theta
    return FilterRun(theta_out, e_out, s_out)
