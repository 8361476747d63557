r"""Standard deviation of the drift estimate θ̂ (``nox/drift_std``), estimated online.

The steady-state filter (eq. 5) has a fixed gain ``K``; how far θ̂ is from the true drift depends
on the noise the filter actually meets, which its parameters only assume (``noise_ratio`` ρ is a
*ratio*, and often a tuning knob rather than the truth). The error covariance is estimated here
from the filter's own innovations, causally, with no extra tuning.

Innovations. At a step with a sensor update, eq. (5b) moves θ̂ by ``k1 e_k`` with the innovation
``e_k = y_k - C x̂⁻_k``, so ``e_k = (θ̂_k - θ̂_{k-1}) / k1`` (``k1 > 0`` for every ρ > 0). No state of
the observer is needed beyond θ̂.

The error model (the fixed-gain filter on the paper's system, eqs. 1-5). Let the true system be
``x_k = A x_{k-1} + B u_k + w_k``, ``y_k = C x_k + v_k`` with white ``w ~ (0, Q)``,
``Q = diag(q_θ, q_f)`` (drift wander, and model error through the sensor lag), ``v ~ (0, r)``.
With ``Ā = A (I - K C)`` the prior error ``ε⁻_k = x_k - x̂⁻_k`` and the innovations obey::

    P⁻ = Ā P⁻ Āᵀ + A K r Kᵀ Aᵀ + Q                                     (L1, Lyapunov)
    c_0 = E[e_k²]         = C P⁻ Cᵀ + r                                   (L2)
    c_j = E[e_k e_{k-j}]  = C Ā^{j-1} A (P⁻ Cᵀ - K c_0),   j >= 1          (L3)
    P   = (I - K C) P⁻ (I - K C)ᵀ + K r Kᵀ        posterior error covariance (L4)

(Mehra 1970; the autocovariance least-squares method of Odelson, Rajamani and Rawlings 2006,
Automatica 42(2) 303-308). Every quantity is linear in ``q = (q_θ, q_f, r)``: ``c = H q`` for the
lags ``0..L`` (``H`` of size ``(L+1) x 3``, from (L1)-(L3) with the three unit noises), and the
variance of θ̂ is ``P[0,0] = g · q`` (L4). The least-squares fit ``q̂ = H⁺ ĉ`` of the estimated
autocovariances then gives::

    var θ̂ = g · H⁺ ĉ = w · ĉ                                               (V)

one fixed linear combination ``w`` of the innovation autocovariances, computed once per
``(a, ρ)``. For the filter's own model (``q_f = 0``, ``q_θ = ρ r``) (V) is exactly the
steady-state ``p1 r`` of eq. (6c); where the assumed ρ is wrong (the usual case: a drift that
does not wander as fast as ρ says, or model noise the filter does not model), (V) still gives
the actual error variance of θ̂, where ``p1 · σ̂v²`` would be off by the mismatch (measured on
the synthetic benches: coverage of ±2 std 95-97 % for ρ from 1 to 0.001, against 35-99.7 % for
``p1 · σ̂v²``; see ``docs/node.md``).

Estimation window. ``ĉ`` is an exponentially weighted mean of the lag products
``e_k e_{k-j}`` (``j = 0..L``, :data:`LAGS` = 20), over the steps at which ``e_k .. e_{k-L}`` are
all innovations of consecutive sensor updates ("complete samples"): weight ``(1 - 1/N)^i`` for
the complete sample ``i`` samples ago, ``N`` = ``window`` (default :data:`DEFAULT_WINDOW` = 1000
samples, 100 s at 10 Hz), normalised by the sum of the weights (so it is the plain mean while
fewer than ``N`` samples exist). Because (V) is linear only ``w · ĉ`` (and ``r̂``, below) are
averaged: two multiply-adds per lag and step.

Start-up transient. The first innovations after a start (or a reset) carry the error of the
start state (θ̂ = initial_drift, perhaps far from the drift), which the closed loop removes as
``λ^k`` (``λ`` below); with a small noise ratio that takes minutes, and lag products of that
transient would dominate ĉ for a whole window (the band was then several times the actual
error long after it had gone). The first :attr:`DriftStd.warmup_updates` innovations
(``ceil(ln 0.01 / ln λ)``, at most one window: the transient down to 1 %) are therefore left
out of the fit (V); the start value below covers them.

Start value. Before the first innovation the standard deviation is NaN (unknown: no sensor
sample has informed θ̂ yet). Until :attr:`DriftStd.min_samples` (``max(L + 1, N // 5)``) complete
samples exist it is the steady-state value of the filter's own model, ``sqrt(p1 σ̂v²)``,
``p1`` from eq. (6c) (``steady_state_covariance(a, ρ)[0, 0]``) and
``σ̂v² = ê²/innovation_variance(a, ρ) = ê² (1 - k2)`` (eq. 12f), ``ê²`` the same kind of weighted
mean of ``e_k²`` over all updates. Afterwards (V), floored at the sensor-noise part alone,
``g_r r̂`` with ``r̂`` the fitted ``r`` (each part of ``q`` is >= 0, so the variance is at least
that; the floor catches a noisy fit going below it).

Gaps. A step without a sensor update (sensor stale, warming up, ``hold_drift``) moves θ̂ by the
model only, so its error grows like the drift's random walk in the filter's own model, by
``ρ r̂`` per step; after updates resume the excess decays with the closed loop's slowest mode,
by ``λ²`` per update (``λ`` the spectral radius of ``Ā``)::

    var_k = var_ss,k + x_k,    x_k = x_{k-1} + ρ r̂   (no update),   x_k = λ² x_{k-1}  (update)

Event steps. Where the per-sample filter (:mod:`~drift_observer.core.sensor_events`,
docs/mathematics.md) leaves the steady-state path (a sample off its grid time, several or none
in a step, P grown by a gap), θ̂ does not move by ``k1 e_k`` and the innovations above are not
``Δθ̂ / k1``. The pipeline then hands over what the filter did (:class:`StepEvent`): each
update's normalised innovation ``z = e / sqrt(S)`` (``S = P22⁻ + 1``, σv² units) and the
filter's own ``P00`` after the step. One update continues the innovation sequence with
``z · sqrt(S_ss)`` (the innovation it would have had on the steady scale); none or several
break the sequence (each ``z² S_ss`` joins the ``ê²`` mean, so ``σ̂v²`` keeps learning). The
variance of an event step is the filter's own ``P00`` scaled as the steady band is:
``var = P00 · var_ss / p1`` (before the fit that is ``P00 σ̂v²``; after it the fit's mismatch
factor carries over), and the gap excess is cleared (``P00`` grows over gaps itself). A
recording with one sample on every grid time never leaves the steady path, so its band is the
ALS band above bit for bit.

:meth:`DriftStd.step` is the per-step form (the node at 10 Hz); :meth:`DriftStd.run` the
vectorised one (replay of long bags), equal to looping :meth:`step` to rounding.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from ._iir import lfilter
from .steady_state import (
    steady_state_covariance,
    steady_state_gain,
    validate_a,
    validate_noise_ratio,
)
from .units import FloatArray, Int64Array

__all__ = ["DEFAULT_WINDOW", "LAGS", "DriftStd", "StepEvent", "als_weights", "validate_window"]

#: Number of innovation lags ``L`` fitted (lags 0..L).
LAGS = 20
#: Default ``window`` ``N`` (complete samples, about sensor updates).
DEFAULT_WINDOW = 1000
# The excess variance of a gap is dropped once below this share of the steady variance.
_EXCESS_TINY = 1e-12


class StepEvent(NamedTuple):
    """What the per-sample filter did in an event step (module docstring, "Event steps")."""

    #: ``e / sqrt(S)`` of each of the step's updates (``S = P22⁻ + 1``, σv² = 1), in time order.
    z: tuple[float, ...]
    #: The filter's own ``P[0, 0]`` at the end of the step (σv² = 1).
    p00: float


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


def als_weights(
    a: float, noise_ratio: float, lags: int = LAGS
) -> tuple[FloatArray, FloatArray, float, float]:
    """``(w, m_r, g_r, λ)`` of the module docstring for the gain of ``(a, noise_ratio)``.

    ``w``: var θ̂ = ``w · ĉ`` (eq. V); ``m_r``: the fitted sensor noise ``r̂ = m_r · ĉ``; ``g_r``:
    the posterior θ variance per unit ``r``; ``λ``: spectral radius of ``Ā = A (I - K C)``.
    """
    a = validate_a(a)
    rho = validate_noise_ratio(noise_ratio)
    k1, k2 = steady_state_gain(a, rho)
    A = np.array([[1.0, 0.0], [1.0 - a, a]])
    C = np.array([[0.0, 1.0]])
    K = np.array([[k1], [k2]])
    eye = np.eye(2)
    ikc = eye - K @ C
    abar = A @ ikc
    lyap = np.eye(4) - np.kron(abar, abar)
    cols: list[list[float]] = []
    gs: list[float] = []
    for q, r in ((np.diag([1.0, 0.0]), 0.0), (np.diag([0.0, 1.0]), 0.0), (np.zeros((2, 2)), 1.0)):
        rhs = (A @ K) @ (A @ K).T * r + q
        pm = np.linalg.solve(lyap, rhs.reshape(-1)).reshape(2, 2)  # (L1)
        c0 = (C @ pm @ C.T).item() + r  # (L2)
        col = [c0]
        mvec = A @ (pm @ C.T - K * c0)
        aj = eye
        for _ in range(lags):  # (L3)
            col.append((C @ aj @ mvec).item())
            aj = aj @ abar
        cols.append(col)
        post = ikc @ pm @ ikc.T + K @ K.T * r  # (L4)
        gs.append(float(post[0, 0]))
    h = np.array(cols).T
    hp = np.linalg.pinv(h)
    g = np.array(gs)
    w: FloatArray = g @ hp
    m_r: FloatArray = hp[2].copy()
    lam = float(max(abs(np.linalg.eigvals(abar))))
    return w, m_r, gs[2], lam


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
        self._w, self._mr, self._gr, lam = als_weights(self._a, self._rho)
        self._wl = self._w.tolist()
        self._mrl = self._mr.tolist()
        self._lam2 = lam * lam
        # Start-up transient: the first updates' innovations carry the error of the start
        # state (θ̂ = initial_drift), which decays as λ^k; they are left out of the fit (V) until
        # it has decayed to 1 % (at most one window).
        self._warm = (min(self._window, math.ceil(math.log(0.01) / math.log(lam)))
                      if 0.0 < lam < 1.0 else 0)
        self._p1 = float(steady_state_covariance(self._a, self._rho)[0, 0])
        # sqrt(S) of a steady-state update (S = 1 / (1 - k2), σv² = 1): e² (1 - k2) = e² / S
        self._sqrt_s = math.sqrt(1.0 / (1.0 - self._k2))
        self._alpha = 1.0 / self._window
        self._min = max(LAGS + 1, self._window // 5)

    def reset(self) -> None:
        """Forget everything: NaN until the next innovation."""
        self._hist: deque[float] = deque(maxlen=LAGS + 1)  # newest last
        self._run = 0  # consecutive updates ending at the last step
        self._num_v = 0.0  # weighted sums over complete samples: w . products
        self._num_r = 0.0  # m_r . products
        self._den = 0.0
        self._complete = 0
        self._num_s = 0.0  # weighted sum of e^2 over all updates (start value)
        self._den_s = 0.0
        self._updates = 0
        self._excess = 0.0
        self._value = math.nan

    def restart(self) -> None:
        """The innovation sequence breaks (observer restarted after a time jump, a restored
        checkpoint): no lag product spans the break; the statistics are kept."""
        self._hist.clear()
        self._run = 0

    # ----------------------------------------------------------------- configuration

    @property
    def window(self) -> int:
        """``N`` (complete samples)."""
        return self._window

    @property
    def warmup_updates(self) -> int:
        """Innovations at the start (after a reset) left out of the fit (V): the start-up
        transient, until ``λ^k`` is below 1 % (at most one window)."""
        return self._warm

    @property
    def min_samples(self) -> int:
        """Complete samples needed before the fit (V) replaces the start value."""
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
        self._a, self._rho, self._window = new_a, new_rho, new_w
        self._setup()
        if gain_changed:
            self.reset()

    # ----------------------------------------------------------------- estimates

    @property
    def value(self) -> float:
        """Standard deviation of θ̂ after the last step (ppm); NaN before the first innovation."""
        return self._value

    @property
    def sensor_noise_var(self) -> float:
        """``r̂``: the fitted innovation-level sensor noise variance (ppm²), start value
        ``σ̂v²`` before :attr:`min_samples`; NaN before the first innovation."""
        return self._r_hat()

    @property
    def samples(self) -> int:
        """Complete samples seen (since the last reset)."""
        return self._complete

    @property
    def updates(self) -> int:
        """Innovations seen (since the last reset)."""
        return self._updates

    def _r_hat(self) -> float:
        if self._complete >= self._min:
            return max(self._num_r / self._den, 0.0)
        if self._den_s > 0.0:
            return self._num_s / self._den_s * (1.0 - self._k2)
        return math.nan

    def _var_ss(self) -> float:
        if self._complete >= self._min:
            r = max(self._num_r / self._den, 0.0)
            return max(self._num_v / self._den, self._gr * r)
        if self._den_s > 0.0:
            return self._p1 * (self._num_s / self._den_s * (1.0 - self._k2))
        return math.nan

    # ----------------------------------------------------------------- per step

    def step(self, theta_before: float, theta_after: float, updated: bool,
             event: StepEvent | None = None) -> float:
        """One filter step: θ̂ before and after it, and whether the sensor updated it;
        ``event``: what the per-sample filter did, for a step off the steady-state path
        (module docstring, "Event steps"; θ̂ before and after are then not used).

        Returns the standard deviation of θ̂ after the step (also :attr:`value`).
        """
        if event is not None:
            return self._event_step(event)
        if updated:
            self._update((theta_after - theta_before) / self._k1)
        else:
            self._run = 0
            self._hist.clear()
            r = self._r_hat()
            if r == r:
                self._excess += self._rho * r
        var = self._var_ss()
        if self._excess > 0.0 and var == var and self._excess < _EXCESS_TINY * var:
            self._excess = 0.0
        self._value = math.sqrt(var + self._excess) if var == var else math.nan
        return self._value

    def _update(self, e: float) -> None:
        """One innovation ``e`` (steady-state scale) into the sums."""
        alpha, beta = self._alpha, 1.0 - self._alpha
        hist = self._hist
        hist.append(e)
        self._run += 1
        self._updates += 1
        self._num_s = beta * self._num_s + alpha * e * e
        self._den_s = beta * self._den_s + alpha
        if self._run > LAGS and self._updates > self._warm:
            zv = zr = 0.0
            wl, mrl = self._wl, self._mrl
            for j in range(LAGS + 1):
                p = e * hist[LAGS - j]
                zv += wl[j] * p
                zr += mrl[j] * p
            self._num_v = beta * self._num_v + alpha * zv
            self._num_r = beta * self._num_r + alpha * zr
            self._den = beta * self._den + alpha
            self._complete += 1
        self._excess *= self._lam2

    def _event_step(self, event: StepEvent) -> float:
        """An event step (module docstring, "Event steps"): a single update continues the
        innovation sequence with ``e / sqrt(S)`` on the steady-state scale, ``sqrt(S_ss)``;
        none or several break it (each one's ``e² / S`` joins the σ̂v² mean). The variance is
        the filter's own ``P00`` times the estimate's steady variance per ``p1``."""
        if len(event.z) == 1:
            self._update(event.z[0] * self._sqrt_s)
        else:
            alpha, beta = self._alpha, 1.0 - self._alpha
            self._run = 0
            self._hist.clear()
            s_ss = self._sqrt_s * self._sqrt_s
            for z in event.z:
                self._num_s = beta * self._num_s + alpha * (z * z * s_ss)
                self._den_s = beta * self._den_s + alpha
                self._updates += 1
        self._excess = 0.0
        var = self._var_ss()
        self._value = math.sqrt(event.p00 / self._p1 * var) if var == var else math.nan
        return self._value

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
        ev = [] if events is None else [i for i, e in enumerate(events) if e is not None]
        if not ev:
            return self._run_plain(theta_before, theta, updated)
        assert events is not None
        out = np.empty(theta.size)
        i = 0
        for j in [*ev, theta.size]:
            if j > i:
                th0 = theta_before if i == 0 else float(theta[i - 1])
                out[i:j] = self._run_plain(th0, theta[i:j], updated[i:j])
            if j < theta.size:
                event = events[j]
                assert event is not None
                out[j] = self._event_step(event)
            i = j + 1
        return out

    def _run_plain(
        self, theta_before: float, theta: FloatArray, updated: npt.NDArray[np.bool_]
    ) -> FloatArray:
        """:meth:`run` without event steps."""
        n = theta.size
        if n == 0:
            return np.empty(0)
        if n <= 16:
            return self._run_steps(theta_before, theta, updated)
        upd = np.asarray(updated, dtype=bool)
        prev = np.concatenate(([theta_before], theta[:-1]))
        e_all = (theta - prev) / self._k1
        run, ext, comp = self._runs_and_history(upd, e_all)
        ci = np.flatnonzero(comp)
        zv, zr = self._lag_products(ext, ci, ext.size - n)
        ui = np.flatnonzero(upd)
        es = e_all[ui]
        sums = self._sums(zv, zr, es, int(ci.size), int(ui.size))
        r_hat, var = self._estimates(sums, comp, upd, int(ci.size), int(ui.size))
        excess, x = self._gap_excess(upd, r_hat, var)
        out: FloatArray = np.sqrt(var + excess)
        self._write_back(sums, int(ci.size), int(ui.size), x, int(run[-1]), ext, float(out[-1]))
        return out

    def _run_steps(self, theta_before: float, theta: FloatArray,
                   updated: npt.NDArray[np.bool_]) -> FloatArray:
        """:meth:`run` as a loop of :meth:`step` (for a few steps, where it is faster)."""
        few = np.empty(theta.size)
        th_prev = theta_before
        for i, (th, up) in enumerate(zip(theta.tolist(), updated.tolist())):
            few[i] = self.step(th_prev, th, bool(up))
            th_prev = th
        return few

    def _runs_and_history(
        self, upd: npt.NDArray[np.bool_], e_all: FloatArray,
    ) -> tuple[Int64Array, FloatArray, npt.NDArray[np.bool_]]:
        """Per step: the run of consecutive updates ending there (continuing the previous
        call's), the innovations with the previous call's history in front (for the lag
        products), and whether the step completes a lag product after the warm-up."""
        n = upd.size
        idx = np.arange(n)
        last_gap = np.maximum.accumulate(np.where(~upd, idx, -1))
        run = np.where(last_gap >= 0, idx - last_gap, idx + 1 + self._run)
        run = np.where(upd, run, 0)
        hist = list(self._hist)
        ext = np.concatenate((np.asarray(hist, dtype=np.float64), np.where(upd, e_all, 0.0)))
        n_upd = self._updates + np.cumsum(upd)  # innovations so far, at each step
        comp = (run > LAGS) & (n_upd > self._warm)
        return run, ext, comp

    def _lag_products(self, ext: FloatArray, ci: Int64Array,
                      off: int) -> tuple[FloatArray, FloatArray]:
        """The weighted lag products of the variance and noise fits at the complete steps
        ``ci`` (``off``: the history in front of ``ext``)."""
        zv = np.zeros(ci.size)
        zr = np.zeros(ci.size)
        if ci.size:
            ec = ext[ci + off]
            for j in range(LAGS + 1):
                p = ec * ext[ci + off - j]
                zv += self._wl[j] * p
                zr += self._mrl[j] * p
        return zv, zr

    def _sums(self, zv: FloatArray, zr: FloatArray, es: FloatArray, nc: int,
              nu: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Exponentially weighted sums (lfilter continues from the previous state): of the
        ``nc`` lag products and of the ``nu`` squared innovations ``es``."""
        alpha, beta = self._alpha, 1.0 - self._alpha
        fb, fa = [alpha], [1.0, -beta]
        num_v = lfilter(fb, fa, zv, zi=[beta * self._num_v])[0] if nc else zv
        num_r = lfilter(fb, fa, zr, zi=[beta * self._num_r])[0] if nc else zr
        den = lfilter(fb, fa, np.ones(nc), zi=[beta * self._den])[0] if nc else zv
        num_s = lfilter(fb, fa, es * es, zi=[beta * self._num_s])[0] if nu else es
        den_s = lfilter(fb, fa, np.ones(nu), zi=[beta * self._den_s])[0] if nu else es
        return num_v, num_r, den, num_s, den_s

    def _estimates(
        self, sums: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
        comp: npt.NDArray[np.bool_], upd: npt.NDArray[np.bool_], nc: int, nu: int,
    ) -> tuple[FloatArray, FloatArray]:
        """Per step: the sensor noise variance and θ̂'s variance (the fit, or the eq. 6c
        start value before it), each sum held from its last sample."""
        num_v, num_r, den, num_s, den_s = sums
        pos_c = np.cumsum(comp) - 1  # index into the complete samples, -1 = none yet
        pos_u = np.cumsum(upd) - 1
        complete = self._complete + pos_c + 1
        nv = np.where(pos_c >= 0, num_v[np.maximum(pos_c, 0)] if nc else 0.0, self._num_v)
        nr = np.where(pos_c >= 0, num_r[np.maximum(pos_c, 0)] if nc else 0.0, self._num_r)
        dn = np.where(pos_c >= 0, den[np.maximum(pos_c, 0)] if nc else 0.0, self._den)
        ns = np.where(pos_u >= 0, num_s[np.maximum(pos_u, 0)] if nu else 0.0, self._num_s)
        ds = np.where(pos_u >= 0, den_s[np.maximum(pos_u, 0)] if nu else 0.0, self._den_s)
        fitted = complete >= self._min
        with np.errstate(divide="ignore", invalid="ignore"):
            r_fit = np.maximum(nr / dn, 0.0)
            v_fit = np.maximum(nv / dn, self._gr * r_fit)
            s2 = ns / ds * (1.0 - self._k2)
        have_s = ds > 0.0
        r_hat: FloatArray = np.where(fitted, r_fit, np.where(have_s, s2, np.nan))
        var: FloatArray = np.where(fitted, v_fit, np.where(have_s, self._p1 * s2, np.nan))
        return r_hat, var

    def _gap_excess(self, upd: npt.NDArray[np.bool_], r_hat: FloatArray,
                    var: FloatArray) -> tuple[FloatArray, float]:
        """The variance θ̂ gains in sensor gaps, per step, and its value after the last: a
        loop only where it is non-zero (gaps and the decay after them)."""
        n = upd.size
        excess = np.zeros(n)
        x = self._excess
        gaps = np.flatnonzero(~upd)
        gi = 0
        i = 0
        lam2, rho = self._lam2, self._rho
        while i < n:
            if x == 0.0:
                while gi < gaps.size and gaps[gi] < i:
                    gi += 1
                if gi == gaps.size:
                    break
                i = int(gaps[gi])
            if upd[i]:
                x *= lam2
            else:
                r = r_hat[i]
                if r == r:
                    x += rho * r
            v = var[i]
            if x > 0.0 and v == v and x < _EXCESS_TINY * v:
                x = 0.0
            excess[i] = x
            i += 1
        return excess, x

    def _write_back(
        self, sums: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
        nc: int, nu: int, excess: float, run: int, ext: FloatArray, value: float,
    ) -> None:
        """Leave the state as the loop of :meth:`step` would."""
        num_v, num_r, den, num_s, den_s = sums
        if nc:
            self._num_v, self._num_r, self._den = float(num_v[-1]), float(num_r[-1]), float(den[-1])
            self._complete += nc
        if nu:
            self._num_s, self._den_s = float(num_s[-1]), float(den_s[-1])
            self._updates += nu
        self._excess = excess
        self._run = run
        keep = min(self._run, LAGS + 1)
        self._hist = deque(ext[ext.size - keep:].tolist() if keep else [], maxlen=LAGS + 1)
        self._value = value

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """The statistics (not the innovation history: a restored observer starts a new
        innovation sequence)."""
        return {
            "a": self._a, "noise_ratio": self._rho, "window": self._window,
            "num_v": self._num_v, "num_r": self._num_r, "den": self._den,
            "complete": self._complete, "num_s": self._num_s, "den_s": self._den_s,
            "updates": self._updates, "excess": self._excess,
        }

    def load_dict(self, d: object) -> bool:
        """Restore :meth:`to_dict` data if it belongs to this ``a`` and ``noise_ratio`` (and
        is sound); returns False (and changes nothing) otherwise."""
        if not isinstance(d, Mapping):
            return False
        try:
            same = (float(d["a"]), float(d["noise_ratio"])) == (self._a, self._rho)
            vals = {k: float(d[k]) for k in ("num_v", "num_r", "den", "num_s", "den_s",
                                               "excess")}
            counts = {k: d[k] for k in ("complete", "updates")}
        except (KeyError, TypeError, ValueError):
            return False
        if not same or not all(math.isfinite(v) for v in vals.values()):
            return False
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in counts.values()):
            return False
        if vals["den"] < 0 or vals["den_s"] < 0 or vals["num_s"] < 0 or vals["excess"] < 0:
            return False
        self._num_v, self._num_r, self._den = vals["num_v"], vals["num_r"], vals["den"]
        self._num_s, self._den_s, self._excess = vals["num_s"], vals["den_s"], vals["excess"]
        self._complete, self._updates = int(counts["complete"]), int(counts["updates"])
        self.restart()
        var = self._var_ss()
        self._value = math.sqrt(var + self._excess) if var == var else math.nan
        return True

