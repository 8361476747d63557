"""Sensor samples at their own time: the per-sample Kalman update between grid steps
(docs/mathematics.md).

The paper's model (eq. 1-4) is the sampled form of a first-order sensor lag with time constant
``T = -sample_period / ln a`` (``a = 0``: no lag) driven by the delayed model plus the drift.
Between two events (a sample, a grid time) of distance ``h`` the lag is exact, with the
delayed model ``u`` held over the interval::

    phi   = e^{-h/T} = a^(h / sample_period)
    x_f  <- phi x_f + (1 - phi)(u + theta)             (eq. 1 over h instead of one period)
    F     = [[1, 0], [1 - phi, phi]],   Q_h = diag(rho h / sample_period, 0)   (sigma_v^2 = 1)
    P    <- F P F^T + Q_h                               (eq. 6a over h)

and a sample ``y`` updates with ``H = [0, 1]`` and the gain of the Riccati recursion (eq. 6b,
6c) from the predicted ``P``::

    S = P22 + 1,   K = P H^T / S,   x <- x + K (y - x_f),   P <- P - K S K^T

For ``h = sample_period`` the transition is the paper's ``A``, ``Q`` and with ``P`` at its
fixed point (:func:`~drift_observer.core.estimator.steady_state_covariance`) the gain is the
steady-state ``K`` of §2. Step ``k`` covers ``((k-1) period, k period]`` with the input
``u_k = m_{k-d}``: it predicts to each sample's time, updates, and predicts to ``t_k``.

What this module owns: :class:`SensorSamples` (the samples of a batch of steps, with the step
each belongs to), :class:`SampleCovariance` (``P`` between steps, and whether it is at the
steady state: then a step with exactly one sample on its grid time is the steady-state step
of :class:`~drift_observer.core.estimator.DriftObserver`, the vectorised path), the event
step itself (:meth:`SampleCovariance.step`) and :class:`EventObserver`, the
:class:`~drift_observer.core.estimator.DriftObserver` whose state an event step can set.

``P`` after a dropout (a step without a sample) or for a sensor slower than the grid grows
with each prediction, and the next update uses the exact time-varying gain; as updates come
back ``P`` converges to the steady state again, and once every entry is within
:data:`STEADY_TOLERANCE` (relative) of it, ``P`` is set to it and the steady-state path
resumes. ``P`` starts at the steady state (so a recording sampled on the grid, one valid
sample at every step, gives the steady-state filter of §2 bit for bit), and goes back to it
on ``~/reset``, a clock jump and a retune. With ``initial_drift_ratio`` ``r0 > 0`` the start
(and ``~/reset``) is ``P_ss + diag(r0, 0)`` instead: a start value θ̂ = ``initial_drift`` known
only to ``r0 σv²``, taken over by the first samples through the exact time-varying gain until
``P`` settles (a vague prior for ``r0`` large).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .estimator import DriftObserver, steady_state_covariance
from .units import FloatArray, Int64Array

__all__ = [
    "STEADY_TOLERANCE",
    "EventObserver",
    "EventStep",
    "SampleCovariance",
    "SensorSamples",
    "lag_factor",
    "no_samples",
]

#: ``P`` counts as back at the steady state when every entry is within this relative
#: distance of the fixed point (the gain then differs from the steady-state one by about as
#: much, far below the sensor's noise).
STEADY_TOLERANCE = 1e-12


class SensorSamples(NamedTuple):
    """Valid sensor samples of a batch of steps, in time order.

    ``step[i]`` is the index (into the batch's steps) of the step whose interval
    ``((k-1) period, k period]`` holds ``t_ns[i]``.
    """

    t_ns: Int64Array
    values: FloatArray
    step: Int64Array


def no_samples() -> SensorSamples:
    """An empty :class:`SensorSamples`."""
    return SensorSamples(np.empty(0, np.int64), np.empty(0), np.empty(0, np.int64))


def lag_factor(a: float, h_ns: int, period_ns: int) -> float:
    """``e^{-h/T} = a^(h / period)`` for an interval of ``h_ns`` (``a = 0``: 0 for ``h > 0``).

    For ``h = period`` it is ``a`` exactly (``a ** 1.0``), as in eq. (1)."""
    if h_ns <= 0:
        return 1.0
    if h_ns == period_ns:
        return a
    return float(a ** (h_ns / period_ns))


class EventStep(NamedTuple):
    """Result of one event step: the state at ``t_k``, and counts."""

    theta: float
    xf: float
    #: Samples that updated the state.
    updates: int
    #: Updates whose θ̂ was set to ``±drift_bound``.
    clamped: int
    #: The value of the step's last sample (NaN: none), what the map learner sees.
    last_value: float
    #: The normalised innovation ``e / sqrt(S)`` of each update (σv² = 1), what
    #: :class:`~drift_observer.core.drift_std.DriftStd` estimates the noise from.
    z: tuple[float, ...] = ()
    #: ``P[0, 0]`` at ``t_k`` after the step (σv² = 1): the filter's own variance of θ̂.
    p11: float = math.nan
    #: Each update's time after the step's start ``t_k - period``, in periods (0, 1]: where
    #: :class:`~drift_observer.core.drift_std.DriftStd` takes its error model's updates.
    offsets: tuple[float, ...] = ()


class SampleCovariance:
    """``P`` of the per-sample filter between steps (σv² = 1 scale), and the event step.

    Args:
        a: discrete sensor pole at ``period_ns``.
        noise_ratio: ``rho = sigma_w^2 / sigma_v^2``.
        period_ns: the step period (ns).
    """

    def __init__(self, a: float, noise_ratio: float, period_ns: int) -> None:
        self.period_ns = int(period_ns)
        self._set(a, noise_ratio)

    def retune(self, a: float, noise_ratio: float) -> None:
        """New parameters; ``P`` back to their steady state. The same ``a`` and ρ (a change
        of another parameter) keep ``P``: a start or a gap in progress goes on."""
        if float(a) != self.a or float(noise_ratio) != self.rho:
            self._set(a, noise_ratio)

    def _set(self, a: float, noise_ratio: float) -> None:
        self.a, self.rho = float(a), float(noise_ratio)
        ss = steady_state_covariance(a, noise_ratio)
        self.steady_p = (float(ss[0, 0]), float(ss[0, 1]), float(ss[1, 1]))
        self.reset()

    def reset(self, initial_ratio: float = 0.0) -> None:
        """``P`` to the steady state, θ's variance raised by ``initial_ratio`` (the start
        value's own variance over σv², ``initial_drift_ratio``; 0: the steady state itself)::

            P0 = P_ss + diag(initial_ratio, 0)

        The first prediction correlates the raised θ variance with ``x_f``, so the first
        samples correct θ̂ with the time-varying gain of eq. (6) until ``P`` settles."""
        self.p11, self.p12, self.p22 = self.steady_p
        self.steady = True
        if initial_ratio > 0.0:
            self.p11 += float(initial_ratio)
            self.steady = False

    @property
    def matrix(self) -> FloatArray:
        """``P`` as a 2x2 array (σv² = 1)."""
        return np.array([[self.p11, self.p12], [self.p12, self.p22]])

    def predict(self, theta: float, xf: float, u: float, h_ns: int) -> float:
        """Predict over ``h_ns`` with ``u`` held: ``P`` in place; returns the new ``x_f``."""
        if h_ns <= 0:
            return xf
        phi = lag_factor(self.a, h_ns, self.period_ns)
        b = 1.0 - phi
        p11, p12, p22 = self.p11, self.p12, self.p22
        q12 = b * p11 + phi * p12
        self.p22 = b * (b * p11 + phi * p12) + phi * (b * p12 + phi * p22)
        self.p12 = q12
        self.p11 = p11 + self.rho * (h_ns / self.period_ns)
        self.steady = False
        return b * theta + phi * xf + b * u

    def update(self, theta: float, xf: float, y: float) -> tuple[float, float]:
        """Update with a sample ``y`` (``H = [0, 1]``, eq. 6b-6c); returns the new state."""
        s = self.p22 + 1.0
        k1, k2 = self.p12 / s, self.p22 / s
        e = y - xf
        self.p11 -= self.p12 * k1
        self.p12 = k1  # p12 - p12 p22 / s = p12 / s
        self.p22 = k2  # p22 - p22^2 / s = p22 / s
        return theta + k1 * e, xf + k2 * e

    def settle(self) -> None:
        """``P`` back to the steady state if it is within :data:`STEADY_TOLERANCE` of it."""
        s11, s12, s22 = self.steady_p
        tol = STEADY_TOLERANCE
        if (abs(self.p11 - s11) <= tol * s11 and abs(self.p12 - s12) <= tol * s12
                and abs(self.p22 - s22) <= tol * s22):
            self.p11, self.p12, self.p22 = self.steady_p
            self.steady = True

    def step(
        self, theta: float, xf: float, u: float, t_k: int,
        times: list[int], values: list[float], bound: float = math.inf,
    ) -> EventStep:
        """Step ``k`` (grid time ``t_k``) from the state at ``t_k - period``: predict to each
        sample's time (stamps in ``(t_k - period, t_k]``, sorted), update, predict to
        ``t_k``. An update that takes θ̂ beyond ``±bound`` sets it to the bound."""
        period = self.period_ns
        t_prev = t_k - period
        start = t_prev
        clamped = 0
        z: list[float] = []
        # predict() and update() inlined on local copies of P (the same expressions in the
        # same order: the same numbers), P written back before settle().
        a, rho = self.a, self.rho
        p11, p12, p22 = self.p11, self.p12, self.p22
        moved = False
        n = len(times)
        for i in range(n + 1):  # each sample, then (i = n) the prediction to t_k
            t = times[i] if i < n else t_k
            h = t - t_prev
            if h > 0:  # predict over h (eq. 6a, module docstring)
                phi = a if h == period else float(a ** (h / period))
                b = 1.0 - phi
                q12 = b * p11 + phi * p12
                p22 = b * (b * p11 + phi * p12) + phi * (b * p12 + phi * p22)
                p12 = q12
                p11 = p11 + rho * (h / period)
                moved = True
                xf = b * theta + phi * xf + b * u
            if i == n:
                break
            y = values[i]
            sv = p22 + 1.0  # update (eq. 6b-6c)
            e = y - xf
            z.append(e / math.sqrt(sv))
            k1, k2 = p12 / sv, p22 / sv
            p11 -= p12 * k1
            p12, p22 = k1, k2
            theta, xf = theta + k1 * e, xf + k2 * e
            if not abs(theta) <= bound and abs(theta) < math.inf:
                theta = math.copysign(bound, theta)
                clamped += 1
            t_prev = max(t_prev, t)
        self.p11, self.p12, self.p22 = p11, p12, p22
        if moved:
            self.steady = False
        self.settle()
        return EventStep(theta, xf, len(times), clamped, values[-1] if values else math.nan,
                         tuple(z), self.p11,
                         tuple(min(max((t - start) / self.period_ns, 0.0), 1.0) for t in times))


class EventObserver(DriftObserver):
    """A :class:`~drift_observer.core.estimator.DriftObserver` whose state an event step sets
    (:meth:`set_state`): the delay line, start-up state, counters and the steady-state path
    stay the observer's own."""

    def set_state(self, theta: float, xf: float, updated: bool, clamped: int) -> None:
        """The state after an event step run on the observer's last step (its input
        :attr:`delayed_model` kept); counts the update."""
        self._theta, self._xf = float(theta), float(xf)
        if updated:
            self.updates += 1
        self.clamped_steps += clamped
