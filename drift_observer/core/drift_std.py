r"""Standard deviation of the drift estimate θ̂ (``nox/drift_std``), estimated online.

What it estimates. The standard deviation of θ̂'s actual error, ``θ̂ - θ`` with θ the drift the
sensor saw (the model's drift ``d`` steps back), for the package's own filter: the steady-state
one of eq. (5), or the per-sample filter of :mod:`~drift_observer.core.sensor_events` with its
time-varying gains. That filter is suboptimal wherever the world is not its model (``noise_ratio``
ρ is a tuning knob, the model error is coloured, a slow sensor leaves long predictions), so its
own ``P[0, 0]`` is not the answer. The error is that of
:mod:`~drift_observer.core.error_band`: a drift that wanders as a random walk (``q_θ``), an
AR(1) model error (pole ``φ``, drive ``q_η``; white at ``φ = 0``) and white sensor noise
(``r``), propagated along the filter's actual gains (a time-varying Lyapunov recursion, the
stationary Lyapunov equation on the grid).

The noise terms are fitted online, causally, from the innovations' autocovariance (ALS:
Odelson, Rajamani and Rawlings 2006, Automatica 42(2) 303-308) over an exponential window of
``N`` complete samples (``window``, default :data:`DEFAULT_WINDOW` = 1000; a complete sample is
an update with :data:`LAGS` updates behind it since the last break). Every
:data:`~drift_observer.core.error_band.REFIT`-th complete sample from :attr:`DriftStd.min_samples`
(``max(L + 1, N // 5)``) on, the fit is redone and held. ``q_θ`` is hardly visible in 21 lags
of innovations where ρ is about right (the fit's ``q_θ`` then scatters between 0 and twice the
truth from one window to the next), so it is tied to the filter's own ``q_θ = ρ r`` unless the
free fit differs from that by more than
:data:`~drift_observer.core.error_band.SIGNIFICANCE` standard errors (a ρ far from the data:
then the free fit is used).

Innovations. At a steady-state step eq. (5b) moves θ̂ by ``k1 e_k``, so ``e_k = (θ̂_k -
θ̂_{k-1}) / k1``; on an event step (:class:`StepEvent`) the pipeline hands over the normalised
innovations ``z = e / sqrt(S)`` of the per-sample filter, ``e = z sqrt(S)`` with ``S`` from the
mirrored filter covariance, the updates taken at their times within the step (``offsets``;
without them at the grid time).

Start. NaN before the first innovation. θ̂'s start error (θ̂ = initial_drift) is followed on the
actual gain path; until it is below 1 % (:attr:`DriftStd.started`) the innovations stay out of
the fit. Before the fit the band is the filter's own model, ``sqrt(P00 σ̂v²)`` (eq. 6c with
``σ̂v²`` the weighted mean of ``z²``, eq. 12f; ``P00`` the filter's own, of the event step or the
steady state), ``σ̂v²`` restarted once the start transient has gone. With
``initial_drift_ratio`` the filter starts from ``P_ss + diag(r0, 0)`` and so does the error
model's mirrored ``P`` (:meth:`DriftStd.reset`).

Gaps. A step without an update is a prediction of the error model: θ̂'s variance grows by the
fitted ``q̂_θ`` per step and decays as the closed loop removes it once updates resume.

Node and replay. :meth:`DriftStd.step` is the per-step form (the node), :meth:`DriftStd.run` the
vectorised one (replay): updated steady-state steps from the stationary error model run in
closed form (the regressors are constant there), everything else step by step; the two agree to
rounding for any way the steps are cut into calls. An event step's state, and P back at its
steady state, end in the stationary model (the pipeline returns to the steady path only once
the filter's P is back within 1e-12 of it). A non-finite innovation breaks the innovation
sequence instead of entering the state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from ._iir import lfilter
from .error_band import LAGS, PHIS, REFIT, AlsSums, ErrorModel, fit_many, fit_terms
from .steady_state import (
    steady_state_gain,
    validate_a,
    validate_noise_ratio,
)
from .units import FloatArray

# Innovations at least this large are refused (their squares would overflow the sums).
_HUGE = 1e100

__all__ = ["DEFAULT_WINDOW", "LAGS", "DriftStd", "StepEvent", "closed_loop_pole", "validate_window"]

#: Default ``window`` ``N`` (complete samples, about sensor updates).
DEFAULT_WINDOW = 1000
# Complete updates waiting for the sums at most (memory; :meth:`DriftStd._flush`).
_PENDING = 256
# Updated steady steps in a row from which run() takes them vectorised (fewer: step by step,
# which is cheaper there).
_VECTOR_MIN = 512


class StepEvent(NamedTuple):
    """What the per-sample filter did in an event step (module docstring, "Event steps")."""

    #: ``e / sqrt(S)`` of each of the step's updates (``S = P22⁻ + 1``, σv² = 1), in time order.
    z: tuple[float, ...]
    #: The filter's own ``P[0, 0]`` at the end of the step (σv² = 1).
    p00: float
    #: Each update's time after the step's start, in periods (0, 1]; empty: at the grid time.
    offsets: tuple[float, ...] = ()
    #: The filter's ``P`` was at its steady state at the step's start (the mirror starts there
    #: too: a step dropped since the last one ``drift_std`` saw put the filter's P back there).
    from_steady: bool = False


def validate_window(window: object) -> int:
    """``window`` as int if it is an integer in [LAGS + 1, 10**7]."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer, float)):
        raise ValueError(f"drift_std_window must be an integer, got {window!r}")
    if isinstance(window, float):
        if not window.is_integer():
            raise ValueError(f"drift_std_window must be an integer, got {window!r}")
        window = int(window)
    n = int(window)
    if not (LAGS + 1 <= n <= 10_000_000):
        raise ValueError(f"drift_std_window must be in [{LAGS + 1}, 10000000], got {n}")
    return n


def closed_loop_pole(a: float, noise_ratio: float) -> float:
    """``λ``, the spectral radius of ``Ā = A (I - K C)`` at the steady gain of ``(a,
    noise_ratio)`` (eqs. 5-6): the closed loop's slowest mode, whose powers measure θ̂'s start
    transient (:attr:`DriftStd.warmup_updates`)."""
    a = validate_a(a)
    rho = validate_noise_ratio(noise_ratio)
    k1, k2 = steady_state_gain(a, rho)
    abar = np.array([[1.0, 0.0], [1.0 - a, a]]) @ (np.eye(2) - np.array([[0.0, k1], [0.0, k2]]))
    return float(max(abs(np.linalg.eigvals(abar))))


class DriftStd:
    """Online standard deviation of θ̂ (see the module docstring for the estimator).

    Args:
        a, noise_ratio: the observer's (the gain ``K`` follows from them).
        window: ``N``, complete samples in the exponential window, >= LAGS + 1.
    """

    def __init__(self, a: float, noise_ratio: float, window: int = DEFAULT_WINDOW) -> None:
        self._window = validate_window(window)
        self._a = validate_a(a)
        self._rho = validate_noise_ratio(noise_ratio)
        self._setup()
        self.reset()

    def _setup(self) -> None:
        self._k1, self._k2 = steady_state_gain(self._a, self._rho)
        lam = closed_loop_pole(self._a, self._rho)
        self._warm = (min(self._window, math.ceil(math.log(0.01) / math.log(lam)))
                      if 0.0 < lam < 1.0 else 0)
        self._alpha = 1.0 / self._window
        self._min = max(LAGS + 1, self._window // 5)
        self._model = ErrorModel(self._a, self._rho)

    def reset(self, initial_ratio: float = 0.0) -> None:
        """Forget everything: NaN until the next innovation. ``initial_ratio``: the filter
        starts from ``P_ss + diag(initial_ratio, 0)`` (``initial_drift_ratio``; the mirrored
        ``P`` of the error model does too)."""
        self._model.reset(initial_ratio)
        self._sums = AlsSums(self._window)
        self._clear_pending()
        self._complete = 0
        self._updates = 0
        self._num_s = 0.0  # weighted sum of z² over all updates (start value)
        self._den_s = 0.0
        self._clean = False  # σ̂v²'s sums restarted after the start transient
        self._after_event = False  # the last step was an event step
        self._p00 = math.nan  # the filter's own P00 of the last (event) step
        self._q: FloatArray | None = None
        self._ip = 0
        self._var_stat = math.nan  # the fitted variance at the stationary state
        self._value = math.nan

    def _clear_pending(self) -> None:
        """No complete update waits for the sums (N1)."""
        self._pend_e: list[float] = []
        self._pend_h: list[FloatArray | None] = []
        self._pend_hist: list[float] = []

    def _flush(self) -> None:
        """The complete updates waiting since the last flush into the sums (N1), at once
        (:meth:`AlsSums.add_many`): the sums are read only at a fit and a checkpoint."""
        if self._pend_e:
            m = self._model
            self._sums.add_many(self._pend_hist, self._pend_e, self._pend_h, m.stat_hth,
                                m.stat_h)
            self._clear_pending()

    def _set_fit(self, q: FloatArray, ip: int) -> None:
        """A fit's noise terms and pole, and their variance at the stationary state."""
        self._q, self._ip = q, ip
        self._var_stat = self._model.variance(q, ip, stationary=True)

    def restart(self, steady: bool = False) -> None:
        """The innovation sequence breaks (observer restarted after a time jump, a restored
        checkpoint): no lag product spans the break; the statistics are kept. ``steady``: the
        filter's ``P`` went back to its steady state too (a time jump), so does the error
        model's (``P`` steady, ``Σ`` stationary)."""
        self._flush()
        if steady:
            self._model.snap()
        self._model.restart()

    # ----------------------------------------------------------------- configuration

    @property
    def window(self) -> int:
        """``N`` (complete samples)."""
        return self._window

    @property
    def warmup_updates(self) -> int:
        """The start-up transient's length in updates at the steady gain, until ``λ^k`` is
        below 1 % (at most one window; ``λ`` the closed loop's slowest mode): the map
        learner's warm-up of its combination (eq. C). The band itself follows the transient
        on the filter's actual gains (:attr:`started`)."""
        return self._warm

    @property
    def min_samples(self) -> int:
        """Complete samples needed before the fit replaces the start value."""
        return self._min

    def retune(
        self,
        a: float | None = None,
        noise_ratio: float | None = None,
        window: int | None = None,
    ) -> None:
        """New ``a``, ``noise_ratio`` or ``window`` (validated first; on ``ValueError``
        nothing changes). A new gain makes the innovations those of another filter: the
        statistics start again (NaN until the next innovation). A new window keeps them."""
        new_a = self._a if a is None else validate_a(a)
        new_rho = self._rho if noise_ratio is None else validate_noise_ratio(noise_ratio)
        new_w = self._window if window is None else validate_window(window)
        gain_changed = (new_a, new_rho) != (self._a, self._rho)
        self._flush()
        keep = (self._sums, self._model)
        self._a, self._rho, self._window = new_a, new_rho, new_w
        self._setup()
        if gain_changed:
            self.reset()
        else:
            self._sums, self._model = keep
            self._sums.alpha = self._alpha

    # ----------------------------------------------------------------- estimates

    @property
    def value(self) -> float:
        """Standard deviation of θ̂ after the last step (ppm); NaN before the first innovation."""
        return self._value

    @property
    def sensor_noise_var(self) -> float:
        """``r̂``: the fitted sensor noise variance (ppm²), start value ``σ̂v²`` before the
        fit; NaN before the first innovation."""
        if self._q is not None:
            return float(self._q[1])
        return self._num_s / self._den_s if self._den_s > 0.0 else math.nan

    @property
    def noise_terms(self) -> dict[str, float]:
        """The fitted ``q_theta, r, q_eta`` and the model-error pole ``phi`` (NaN: no fit yet)."""
        if self._q is None:
            return dict.fromkeys(("q_theta", "r", "q_eta", "phi"), math.nan)
        q_theta, r, q_eta = self._q.tolist()
        return {"q_theta": q_theta, "r": r, "q_eta": q_eta, "phi": PHIS[self._ip]}

    @property
    def started(self) -> bool:
        """Whether θ̂'s start transient has gone (below 1 % of the start error on the actual
        gain path): the innovations from then on enter the fit."""
        return self._model.started

    @property
    def samples(self) -> int:
        """Complete samples seen (since the last reset)."""
        return self._complete

    @property
    def updates(self) -> int:
        """Innovations seen (since the last reset)."""
        return self._updates

    def _variance(self) -> float:
        if self._q is not None:
            if self._model.stationary:
                return self._var_stat
            return self._model.variance(self._q, self._ip)
        if self._den_s > 0.0:
            p00 = self._model.p00() if math.isnan(self._p00) else self._p00
            return p00 * (self._num_s / self._den_s)
        return math.nan

    # ----------------------------------------------------------------- per step

    def step(self, theta_before: float, theta_after: float, updated: bool,
             event: StepEvent | None = None) -> float:
        """One filter step: θ̂ before and after it, and whether the sensor updated it;
        ``event``: what the per-sample filter did, for a step off the steady-state path
        (module docstring, "Event steps"; θ̂ before and after are then not used).

        Returns the standard deviation of θ̂ after the step (also :attr:`value`).
        """
        model = self._model
        if event is None and updated and model.stationary and not self._after_event:
            e = (theta_after - theta_before) / self._k1
            if abs(e) < _HUGE:  # the grid case
                return self._stationary_step(e)
        if event is None:
            self._p00 = math.nan
            if self._after_event and updated:  # the filter's P is back at its steady state
                model.snap()
                self._after_event = False
            e = (theta_after - theta_before) / self._k1
            if updated and model.stationary and abs(e) < _HUGE:
                self._update(e, e / model.sqrt_s_steady, stationary=True)
            else:
                model.steady()
                model.predict()
                if updated:
                    self._update(e, e / model.innovation_scale())
                    if model.near_stationary():
                        model.snap()
        else:
            self._after_event = True
            self._p00 = event.p00 if math.isfinite(event.p00) and event.p00 >= 0.0 else math.nan
            if event.from_steady:  # the mirror starts where the filter's P does
                model.steady()
            model.begin_step()
            offs = event.offsets
            if len(offs) != len(event.z) or not all(0.0 <= o <= 1.0 for o in offs):
                offs = (1.0,) * len(event.z)  # unknown (or unusable): at the grid time
            t = 0.0
            for z, off in zip(event.z, offs):
                model.advance(off - t)
                t = max(t, off)
                self._update(z * model.innovation_scale(), z)
            model.advance(1.0 - t)
        var = self._variance()
        self._value = math.sqrt(var) if var >= 0.0 else math.nan
        return self._value

    def _stationary_step(self, e: float) -> float:
        """:meth:`step` of an updated steady-state step at the stationary state, innovation
        ``e`` (finite): :meth:`_update`, the band held between the fits."""
        model = self._model
        self._p00 = math.nan
        self._update(e, e / model.sqrt_s_steady, stationary=True)
        var = self._var_stat if self._q is not None else model.p[0] * (self._num_s / self._den_s)
        self._value = v = math.sqrt(var) if var >= 0.0 else math.nan
        return v

    def _update(self, e: float, z: float, stationary: bool = False) -> None:
        """One innovation ``e`` (ppm; ``z`` normalised by the filter's own ``S``); with
        ``stationary`` the error model is at its stationary state and stays there."""
        model = self._model
        if not (abs(e) < _HUGE and abs(z) < _HUGE):  # NaN, inf, or a square that overflows
            self.restart()
            return
        alpha, beta = self._alpha, 1.0 - self._alpha
        self._updates += 1
        if model.started and not self._clean:  # the start transient has gone: σ̂v² anew
            self._clean = True
            self._num_s = self._den_s = 0.0
        self._num_s = beta * self._num_s + alpha * z * z
        self._den_s = beta * self._den_s + alpha
        hist = model.hist
        if len(hist) == LAGS and model.started:
            pend = self._pend_e
            if not pend:
                self._pend_hist = list(hist)
            pend.append(e)
            self._pend_h.append(None if stationary else model.regressor_rows())
            if len(pend) >= _PENDING:
                self._flush()
            self._complete += 1
            if self._complete >= self._min and (self._complete - self._min) % REFIT == 0:
                self._refit()
        if stationary:
            model.push(e)
        else:
            model.update(e)

    def _refit(self) -> None:
        self._flush()
        s = self._sums
        q, ip = fit_terms(s.a, s.b, s.ss, s.den, self._rho, self._alpha)
        if q is not None:
            self._set_fit(q, ip)

    # ----------------------------------------------------------------- vectorised

    def run(
        self, theta_before: float, theta: FloatArray, updated: npt.NDArray[np.bool_],
        events: Sequence[StepEvent | None] | None = None,
    ) -> FloatArray:
        """Vectorised :meth:`step` over consecutive steps: ``theta`` is θ̂ after each step,
        ``theta_before`` θ̂ before the first one, ``updated`` whether the sensor updated it,
        ``events`` (None: none) each step's ``event`` of :meth:`step`.

        Returns the standard deviation after each step; the state ends as the loop leaves it.
        """
        n = theta.size
        out = np.empty(n)
        upd = np.asarray(updated, dtype=bool)
        fast = upd & np.isfinite(theta)
        if events is not None:
            fast &= np.fromiter((e is None for e in events), dtype=bool, count=n)
        slow = np.flatnonzero(~fast)
        i = 0
        prev = float(theta_before)
        while i < n:
            if fast[i] and self._fast_ready():
                k = int(np.searchsorted(slow, i))
                j = int(slow[k]) if k < slow.size else n
                out[i:j] = self._run_stationary(prev, theta[i:j])
                i = j
            else:
                out[i] = self.step(prev, float(theta[i]), bool(upd[i]),
                                   None if events is None else events[i])
                i += 1
            prev = float(theta[i - 1])
        return out

    def _fast_ready(self) -> bool:
        """Whether updated steady steps can run vectorised: the error model at its
        stationary state, past the start transient (σ̂v² restarted)."""
        m = self._model
        return m.stationary and m.started and self._clean and not self._after_event

    def _run_stationary(self, theta_before: float, theta: FloatArray) -> FloatArray:
        """Updated steady-state steps from the stationary error model, vectorised (equal to
        the loop of :meth:`step` to rounding): the regressors are the stationary ones, so the
        sums (N1) follow in closed form between the fits."""
        m = theta.size
        if m < _VECTOR_MIN:
            return self._run_steps(theta_before, theta)
        model = self._model
        self._flush()
        alpha, beta = self._alpha, 1.0 - self._alpha
        e = (theta - np.concatenate(([theta_before], theta[:-1]))) / self._k1
        if not bool(np.all(np.abs(e) < _HUGE)):  # a bad innovation: step by step
            return self._run_steps(theta_before, theta)
        z2 = (e / model.sqrt_s_steady) ** 2
        fb, fa = [alpha], [1.0, -beta]
        ns = lfilter(fb, fa, z2, zi=[beta * self._num_s])[0]
        ds = lfilter(fb, fa, np.ones(m), zi=[beta * self._den_s])[0]
        hist0 = model.hist
        ext = np.concatenate((np.asarray(hist0[::-1], dtype=np.float64), e))
        ci = np.arange(max(0, LAGS - len(hist0)), m)
        idx = ci[:, None] + len(hist0) - np.arange(LAGS + 1)[None, :]
        prods = ext[ci + len(hist0), None] * ext[idx]
        wsum = np.empty_like(prods)
        for j in range(LAGS + 1):
            wsum[:, j] = lfilter(fb, fa, prods[:, j])
        wss = lfilter(fb, fa, np.einsum("ij,ij->i", prods, prods)) if ci.size else np.empty(0)
        decay = np.power(beta, np.arange(1, ci.size + 1))
        sums = self._sums
        cnt = self._complete + np.arange(1, ci.size + 1)
        refits = np.flatnonzero((cnt >= self._min) & ((cnt - self._min) % REFIT == 0))
        held: list[tuple[int, float]] = [(0, self._variance_fit())]
        if refits.size:
            dr = decay[refits]
            a = dr[:, None, None, None] * sums.a + (1.0 - dr)[:, None, None, None] * model.stat_hth
            b = dr[:, None, None] * sums.b + np.einsum("rj,pjt->rpt", wsum[refits], model.stat_h)
            q, ip, ok = fit_many(a, b, dr * sums.ss + wss[refits],
                                 dr * sums.den + (1.0 - dr), self._rho, self._alpha)
            for r, qr, ir, okr in zip(refits.tolist(), q, ip.tolist(), ok.tolist()):
                if okr:
                    self._set_fit(qr, ir)
                held.append((int(ci[r]), self._variance_fit()))
        out = self._stationary_values(m, ns / ds, held)
        if ci.size:
            last = decay[-1]
            sums.a = last * sums.a + (1.0 - last) * model.stat_hth
            sums.b = last * sums.b + wsum[-1] @ model.stat_h
            sums.ss = last * sums.ss + float(wss[-1])
            sums.den = last * sums.den + (1.0 - last)
        self._complete += int(ci.size)
        self._updates += m
        self._num_s, self._den_s = float(ns[-1]), float(ds[-1])
        model.hist = ext[::-1][:LAGS].tolist()
        self._value = float(out[-1])
        return out

    def _run_steps(self, theta_before: float, theta: FloatArray) -> FloatArray:
        """Updated steady-state steps as a loop of :meth:`step`."""
        out = np.empty(theta.size)
        prev = theta_before
        for i, th in enumerate(theta.tolist()):
            out[i] = self.step(prev, th, True)
            prev = th
        return out

    def _variance_fit(self) -> float:
        """The fitted variance at the stationary state (NaN: no fit yet)."""
        if self._q is None:
            return math.nan
        return self._model.variance(self._q, self._ip, stationary=True)

    def _stationary_values(self, m: int, sv2: FloatArray,
                           held: list[tuple[int, float]]) -> FloatArray:
        """The band of ``m`` stationary steps: each ``(step, variance)`` of ``held`` from
        that step on (NaN: no fit yet, the start value ``P00 σ̂v²``)."""
        var = np.empty(m)
        for (k, v), nxt in zip(held, [h[0] for h in held[1:]] + [m]):
            var[k:nxt] = v
        start = self._model.steady_p[0] * sv2
        var = np.where(np.isnan(var), start, var)
        out: FloatArray = np.sqrt(np.maximum(var, 0.0))
        return out

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """The statistics (not the innovation history: a restored observer starts a new
        innovation sequence), with the pole grid they were summed on."""
        self._flush()
        return {
            "a": self._a, "noise_ratio": self._rho, "window": self._window,
            "poles": list(PHIS),
            "sums": self._sums.to_dict(), "complete": self._complete, "updates": self._updates,
            "num_s": self._num_s, "den_s": self._den_s,
            "q": None if self._q is None else self._q.tolist(), "pole": self._ip,
            "started": self._model.started, "clean": self._clean,
        }

    def load_dict(self, d: object) -> bool:
        """Restore :meth:`to_dict` data if it belongs to this ``a``, ``noise_ratio`` and pole
        grid (:data:`~drift_observer.core.error_band.PHIS`; a checkpoint without one was summed
        on the grid before 0.975, whose slowest pole was 0.98) and is sound; returns False (and
        changes nothing) otherwise."""
        if not isinstance(d, Mapping):
            return False
        try:
            same = (float(d["a"]), float(d["noise_ratio"])) == (self._a, self._rho)
            same = same and [float(p) for p in d["poles"]] == list(PHIS)
            sums = AlsSums.from_dict(d["sums"], self._window)
            num_s, den_s = float(d["num_s"]), float(d["den_s"])
            counts = (d["complete"], d["updates"], d["pole"])
            q = None if d["q"] is None else np.asarray(d["q"], dtype=np.float64)
            # θ̂'s start transient gone, σ̂v² restarted after it (absent in a checkpoint of 0.3)
            started, clean = d.get("started", False), d.get("clean", False)
        except (KeyError, TypeError, ValueError):
            return False
        if not (isinstance(started, bool) and isinstance(clean, bool)):
            return False
        if not same or sums is None or not (math.isfinite(num_s) and math.isfinite(den_s)):
            return False
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in counts):
            return False
        if counts[2] >= len(PHIS) or num_s < 0.0 or den_s < 0.0:
            return False
        if q is not None and (q.shape != (3,) or not bool(np.all(q >= 0.0))
                              or not bool(np.all(np.isfinite(q)))):
            return False
        self._sums, self._num_s, self._den_s = sums, num_s, den_s
        self._clear_pending()
        self._complete, self._updates = int(counts[0]), int(counts[1])
        self._q, self._ip, self._var_stat = None, int(counts[2]), math.nan
        if q is not None:
            self._set_fit(q, int(counts[2]))
        self._model.reset()
        self._model.started, self._clean = started, clean
        var = self._variance()
        self._value = math.sqrt(var) if var >= 0.0 else math.nan
        return True
