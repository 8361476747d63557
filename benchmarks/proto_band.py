r"""Standard deviation of θ̂ under coloured noise (prototype of ``nox/drift_std``, issue 25 §5).

A drop-in for :class:`drift_observer.core.drift_std.DriftStd` (same constructor, ``step``, ``run``,
``retune``, ``reset``, ``restart``, checkpoints and properties), written as a core module: numpy
only, causal, O(L · candidates) per step, no look-ahead.

Why. DriftStd fits three *white* noise terms to the innovations' autocovariance. A real NOx
model's error is coloured (autocorrelation 0.27-0.45 at 1 s on the gengine1 traces); a coloured
error that the fit has to explain with white terms leaves the band too narrow (85 % coverage at
±2σ under AR(1) error on the real-trace benches). Here the fit has an AR(1) model-error term.

The true system (the paper's eqs. 1-4, ``x = [θ, x_f]``) with coloured noise: the model value
``u_k = m_{k-d}`` carries an error ``ε``, which enters the sensor state through ``B = [0, 1-a]ᵀ``
(``ξ_k = (1-a) ε_{k-d}`` is AR(1) when ``ε`` is), and the sensor value a coloured error ``ν``
(a sample held over several steps, or taken between grid times, errs coherently)::

    θ_k   = θ_{k-1} + w_θ,k                                   w_θ ~ (0, q_θ)
    x_f,k = (1-a) θ_{k-1} + a x_f,k-1 + B u_k + ξ_k
    ξ_k   = φ ξ_{k-1} + η_k                                   η ~ (0, q_φ)  (white at φ = 0)
    ν_k   = φ_v ν_{k-1} + μ_k                                 μ ~ (0, q_ν)
    y_k   = x_f,k + ν_k + v_k                                 v ~ (0, r)

The observer is the fixed-gain filter of eq. (5) with the gain ``K`` of ``(a, ρ)``. With
``Ā = A (I - K C)`` its prior error ``ε⁻_k = x_k - x̂⁻_k``, ``ξ_k`` and ``ν_k`` form the state
``ζ_k = [ε⁻_k; ξ_k; ν_k]`` of a linear system driven by white noise (``e₂ = [0, 1]ᵀ``)::

    ζ_{k+1} = M ζ_k + D v_k + G n_{k+1},   M = [[Ā, φ e₂, -A K], [0, 0, φ, 0], [0, 0, 0, φ_v]]
    D = [-A K; 0; 0],   G n = [w_θ, η, η, μ]ᵀ,   e_k = C_ζ ζ_k + v_k,   C_ζ = [0, 1, 0, 1]

so that (Odelson, Rajamani and Rawlings 2006, "A new autocovariance least-squares method for
estimating noise covariances", Automatica 42(2) 303-308, with the
measurement noise's cross term ``D``)::

    Σ   = M Σ Mᵀ + D r Dᵀ + G Q_n Gᵀ                       stationary cov of ζ       (A1)
    c_0 = C_ζ Σ C_ζᵀ + r                                                              (A2)
    c_j = C_ζ M^{j-1} (M Σ C_ζᵀ + D r),   j >= 1           innovation autocovariance (A3)
    P_θ = t Σ tᵀ + k1² r,   t = [(I - K C)_0, 0, -k1]         posterior var of θ - θ̂    (A4)

For fixed poles every quantity is linear in ``q = (q_θ, r, q_φ, q_ν)`` (:data:`TERMS`):
``c = H(φ, φ_v) q`` over the lags ``0..L`` and ``P_θ = g(φ, φ_v) · q``. With ``φ = 0`` and
``q_ν = 0``, (A1)-(A4) are DriftStd's (L1)-(L4) (its white ``q_f`` is ``q_φ`` at ``φ = 0``).

The fit (ALS). ``ĉ`` is DriftStd's exponentially weighted mean of the lag products
``e_k e_{k-j}`` over complete samples (the window ``N``), kept as the whole vector (``L + 1``
numbers instead of two). At every :data:`REFIT`-th complete sample the fit is the non-negative
least squares ``min_{q >= 0, φ ∈ PHIS, φ_v ∈ PHIS_V} |ĉ - H(φ, φ_v) q|²`` over fixed grids of
the poles (per step), held until the next fit. It is solved exactly: the NNLS optimum is the
smallest residual among the unconstrained least-squares fits on subsets of the columns whose
coefficients are all >= 0; with four columns there are 15 subsets per pole pair, whose
pseudo-inverses are computed once per ``(a, ρ)`` (:class:`AlsFit`). Then::

    var θ̂ = g(φ̂) · q̂                                                                  (V')

which is >= ``g_r r̂`` (every term is >= 0: the floor DriftStd applies holds by construction).

Start-up transient. The start error of θ̂ (θ̂ = initial_drift, the drift elsewhere) is no
noise, and with a small ρ it lasts minutes (DriftStd leaves it out of the band). Its size is
fitted from the innovations by least squares (:class:`StartTransient`, O(1) a step) and its
square added to the variance while it decays.

Everything else is DriftStd's: NaN before the first innovation; the start-up transient
(:attr:`BandStd.warmup_updates` innovations) left out of ĉ; the start value ``sqrt(p1 σ̂v²)``
(eq. 6c, 12f) until :attr:`BandStd.min_samples` complete samples; the gap excess
``x_k = x_{k-1} + q̂_θ`` per step without update (``ρ r̂`` before the fit) and ``x_k = λ² x_{k-1}``
per update (``λ`` the spectral radius of ``Ā``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from itertools import combinations
from typing import Any

import numpy as np
import numpy.typing as npt

from drift_observer.core._iir import lfilter
from drift_observer.core.drift_std import DEFAULT_WINDOW, validate_window
from drift_observer.core.estimator import (
    steady_state_covariance,
    steady_state_gain,
    validate_a,
    validate_noise_ratio,
)
from drift_observer.core.units import FloatArray

__all__ = ["LAGS", "PHIS", "AlsFit", "BandStd", "augmented_columns"]

#: Number of innovation lags ``L`` fitted (lags 0..L).
LAGS = 20
#: AR(1) poles per step of the model-error term (0 = white only). At 10 Hz, φ^10 is the
#: autocorrelation at 1 s: 0.9 -> 0.35, 0.95 -> 0.60, 0.8 -> 0.11.
PHIS = (0.0, 0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99)
#: Noise terms of ``q``: drift wander, sensor noise, AR(1) model error (white at φ = 0),
#: AR(1) sensor noise.
TERMS = ("q_theta", "r", "q_phi", "q_nu")
#: AR(1) poles per step of the coloured sensor-noise term ``ν`` (``y = C x + ν + v``): a
#: sensor sample held over several steps, or taken between grid times, errs coherently.
PHIS_V = (0.3, 0.6, 0.8, 0.9, 0.95)
NT = len(TERMS)
_QT, _R = TERMS.index("q_theta"), TERMS.index("r")
#: The fit runs at every REFIT-th complete sample from min_samples on (held in between): the
#: window's statistics move by about REFIT / N between fits.
REFIT = 10
_EXCESS_TINY = 1e-12
_TRANSIENT_TINY = 1e-6


def augmented_columns(
    a: float, noise_ratio: float, phi: float, phi_v: float = 0.0, lags: int = LAGS
) -> tuple[FloatArray, FloatArray, float]:
    """``(H, g, λ)``: ``c = H q`` (A1)-(A3) for ``q`` = :data:`TERMS`, ``P_θ = g · q`` (A4),
    ``λ`` the spectral radius of ``Ā``; for the gain of ``(a, noise_ratio)``, the model-error
    pole ``phi`` and the sensor-noise pole ``phi_v``."""
    k1, k2 = steady_state_gain(validate_a(a), validate_noise_ratio(noise_ratio))
    A = np.array([[1.0, 0.0], [1.0 - a, a]])
    K = np.array([[k1], [k2]])
    ikc = np.eye(2) - K @ np.array([[0.0, 1.0]])
    M = np.zeros((4, 4))
    M[:2, :2] = A @ ikc
    M[1, 2] = M[2, 2] = phi
    M[:2, 3] = -(A @ K)[:, 0]
    M[3, 3] = phi_v
    D = np.array([-(A @ K)[0, 0], -(A @ K)[1, 0], 0.0, 0.0])
    cz = np.array([0.0, 1.0, 0.0, 1.0])
    # θ - θ̂ after the update: t · ζ - k1 v (A4).
    t = np.array([ikc[0, 0], ikc[0, 1], 0.0, -k1])
    lyap = np.eye(16) - np.kron(M, M)
    drive = {"q_theta": np.diag([1.0, 0.0, 0.0, 0.0]), "r": np.zeros((4, 4)),
             "q_phi": np.outer([0.0, 1.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0]),
             "q_nu": np.diag([0.0, 0.0, 0.0, 1.0])}
    cols, gs = [], []
    for term in TERMS:
        r = 1.0 if term == "r" else 0.0
        rhs = np.outer(D, D) * r + drive[term]
        sig = np.linalg.solve(lyap, rhs.reshape(-1)).reshape(4, 4)  # (A1)
        col = [float(cz @ sig @ cz) + r]  # (A2)
        vec = M @ sig @ cz + D * r
        for _ in range(lags):  # (A3)
            col.append(float(cz @ vec))
            vec = M @ vec
        cols.append(col)
        gs.append(float(t @ sig @ t) + k1 * k1 * r)  # (A4)
    lam = float(max(abs(np.linalg.eigvals(M[:2, :2]))))
    return np.array(cols).T, np.array(gs), lam


class AlsFit:
    """The non-negative ALS fit over :data:`PHIS` x :data:`PHIS_V` (module docstring),
    precomputed for a gain.

    Candidates are (φ, φ_v, subset of the columns); for each, ``W`` maps ``ĉ`` to the
    least-squares ``q`` (zero outside the subset), ``H`` gives the residual
    ``|ĉ|² - ĉᵀ H q`` and ``g`` the posterior weights (A4).
    """

    def __init__(self, a: float, noise_ratio: float, lags: int = LAGS) -> None:
        ws: list[FloatArray] = []
        hs_all: list[FloatArray] = []
        gs: list[FloatArray] = []
        phis: list[tuple[float, float]] = []
        nt = len(TERMS)
        seen: set[tuple[float, float, tuple[int, ...]]] = set()
        for phi in PHIS:
            for phi_v in PHIS_V:
                h, g, self.lam = augmented_columns(a, noise_ratio, phi, phi_v, lags)
                for size in range(1, nt + 1):
                    for sub in combinations(range(nt), size):
                        # A subset without the q_nu term is the same for every phi_v.
                        key = (phi, phi_v if 3 in sub else -1.0, sub)
                        if key in seen:
                            continue
                        seen.add(key)
                        idx = list(sub)
                        w = np.zeros((nt, lags + 1))
                        w[idx] = np.linalg.pinv(h[:, idx])
                        ws.append(w)
                        hs_all.append(h)
                        gs.append(g)
                        phis.append((phi, phi_v if 3 in sub else math.nan))
        self.w: FloatArray = np.array(ws)  # (m, terms, L+1)
        self.wflat: FloatArray = self.w.reshape(-1, lags + 1)
        self.hflat: FloatArray = np.array(hs_all).transpose(0, 2, 1).reshape(-1, lags + 1)
        self.g: FloatArray = np.array(gs)  # (m, terms)
        self.phi: FloatArray = np.array(phis)  # (m, 2)
        self.lags = lags

    def fit_many(self, c: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For rows ``ĉ`` of ``c`` (n, L+1): ``(var θ̂, q̂ (n, terms), (φ̂, φ̂_v) (n, 2))``;
        NaN where no candidate is feasible (every ``q`` has a negative term)."""
        n = c.shape[0]
        m, nt = self.w.shape[:2]
        q = (c @ self.wflat.T).reshape(n, m, nt)
        # At a least-squares fit |ĉ - Hq|² = |ĉ|² - ĉᵀ H q: the largest ĉᵀ H q wins.
        explained = (q * (c @ self.hflat.T).reshape(n, m, nt)).sum(axis=2)
        feasible = (q >= 0.0).all(axis=2)
        score = np.where(feasible, -explained, np.inf)
        best = np.argmin(score, axis=1)
        rows = np.arange(n)
        ok = feasible[rows, best]
        qb = q[rows, best]
        var = np.where(ok, np.einsum("ni,ni->n", qb, self.g[best]), np.nan)
        qb = np.where(ok[:, None], qb, np.nan)
        return var, qb, np.where(ok[:, None], self.phi[best], np.nan)

    def fit(self, c: FloatArray) -> tuple[float, FloatArray, FloatArray]:
        """:meth:`fit_many` of one ``ĉ``."""
        var, q, phi = self.fit_many(c[None, :])
        return float(var[0]), q[0], phi[0]


class StartTransient:
    r"""The start error still in θ̂ (module docstring, "Start-up transient"), estimated online.

    The prior error at the ``k``-th step after the first update is ``Φ_k ε₁`` plus noise, with
    ``Φ₁ = I``, ``Φ_{k+1} = Ā Φ_k`` after an update and ``A Φ_k`` after a prediction, so the
    innovations are ``e_k = C Φ_k ε₁ + noise``: ``ε̂₁`` is their least-squares fit (2x2 normal
    equations, O(1) a step) and the transient in θ - θ̂ is ``t_k = [(I - K C) Φ_k]_0 · ε̂₁``
    (``[Φ_k]_0 · ε̂₁`` after a prediction); ``t_k²`` is added to the variance until ``Φ_k`` has
    decayed below :data:`_TRANSIENT_TINY`.
    """

    def __init__(self, a: float, k1: float, k2: float) -> None:
        self._a, self._k1, self._k2 = a, k1, k2
        self.active = True
        self._started = False
        self._phi = [1.0, 0.0, 0.0, 1.0]  # Φ row-major
        self._s = [0.0, 0.0, 0.0]  # normal matrix [s00, s01, s11]
        self._b = [0.0, 0.0]

    def stop(self) -> None:
        """No transient to follow (a restored or retuned filter)."""
        self.active = False

    def advance(self, updated: bool, e: float) -> float:
        """One step (``e`` the innovation if ``updated``); returns ``t_k²``."""
        if not self.active or not (updated or self._started):
            return 0.0
        self._started = True
        p00, p01, p10, p11 = self._phi
        a, k1, k2 = self._a, self._k1, self._k2
        if updated:
            s, b = self._s, self._b
            s[0] += p10 * p10
            s[1] += p10 * p11
            s[2] += p11 * p11
            b[0] += p10 * e
            b[1] += p11 * e
            # (I - K C) Φ: rows [p0 - k1 p1, (1 - k2) p1].
            p00, p01 = p00 - k1 * p10, p01 - k1 * p11
            p10, p11 = (1.0 - k2) * p10, (1.0 - k2) * p11
        t = p00 * self._eps(0) + p01 * self._eps(1)
        # A · (posterior or prior): rows [p0, (1 - a) p0 + a p1].
        self._phi = [p00, p01, (1.0 - a) * p00 + a * p10, (1.0 - a) * p01 + a * p11]
        if max(abs(x) for x in self._phi) < _TRANSIENT_TINY:
            self.active = False
        return t * t

    def _eps(self, i: int) -> float:
        s00, s01, s11 = self._s
        det = s00 * s11 - s01 * s01
        b0, b1 = self._b
        if det > 1e-12 * (s00 + s11) ** 2:
            return (s11 * b0 - s01 * b1) / det if i == 0 else (s00 * b1 - s01 * b0) / det
        # Rank one (the first updates): the minimum-norm solution.
        tr = s00 + s11
        if tr <= 0.0:
            return 0.0
        proj = (b0 * (s00 if i == 0 else s01) + b1 * (s01 if i == 0 else s11)) / (tr * tr)
        return proj


class BandStd:
    """Online standard deviation of θ̂ with an AR(1) model-error term (module docstring).

    The interface of :class:`drift_observer.core.drift_std.DriftStd`.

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
        self._fit = AlsFit(self._a, self._rho)
        lam = self._fit.lam
        self._lam2 = lam * lam
        self._warm = (min(self._window, math.ceil(math.log(0.01) / math.log(lam)))
                      if 0.0 < lam < 1.0 else 0)
        self._p1 = float(steady_state_covariance(self._a, self._rho)[0, 0])
        self._alpha = 1.0 / self._window
        self._min = max(LAGS + 1, self._window // 5)

    def reset(self) -> None:
        """Forget everything: NaN until the next innovation."""
        self._hist: deque[float] = deque(maxlen=LAGS + 1)  # newest last
        self._run = 0
        self._num_c = np.zeros(LAGS + 1)  # weighted sums of e_k e_{k-j}, complete samples
        self._den = 0.0
        self._complete = 0
        self._num_s = 0.0
        self._den_s = 0.0
        self._updates = 0
        self._excess = 0.0
        self._fitted = (math.nan, np.full(NT, math.nan), np.full(2, math.nan))
        self._start = StartTransient(self._a, self._k1, self._k2)
        self._value = math.nan

    def restart(self) -> None:
        """The innovation sequence breaks: no lag product spans the break; statistics kept."""
        self._hist.clear()
        self._run = 0

    # ----------------------------------------------------------------- configuration

    @property
    def window(self) -> int:
        """``N`` (complete samples)."""
        return self._window

    @property
    def warmup_updates(self) -> int:
        """Innovations at the start (after a reset) left out of the fit."""
        return self._warm

    @property
    def min_samples(self) -> int:
        """Complete samples needed before the fit (V') replaces the start value."""
        return self._min

    def retune(
        self,
        a: float | None = None,
        noise_ratio: float | None = None,
        window: int | None = None,
    ) -> None:
        """As :meth:`DriftStd.retune`: a new gain starts the statistics again."""
        new_a = self._a if a is None else validate_a(a)
        new_rho = self._rho if noise_ratio is None else validate_noise_ratio(noise_ratio)
        new_w = self._window if window is None else validate_window(window)
        gain_changed = (new_a, new_rho) != (self._a, self._rho)
        self._a, self._rho, self._window = new_a, new_rho, new_w
        self._setup()
        if gain_changed:
            self.reset()
            self._start.stop()  # θ̂ is kept: no start error to follow
        else:
            self._refit()

    # ----------------------------------------------------------------- estimates

    @property
    def value(self) -> float:
        """Standard deviation of θ̂ after the last step (ppm); NaN before the first innovation."""
        return self._value

    @property
    def sensor_noise_var(self) -> float:
        """``r̂`` (ppm²), start value ``σ̂v²`` before :attr:`min_samples`."""
        return self._r_hat()

    @property
    def noise_terms(self) -> dict[str, float]:
        """The fitted ``q̂`` (:data:`TERMS`) and ``φ̂`` (NaN before the fit)."""
        d = {k: float(v) for k, v in zip(TERMS, self._fitted[1].tolist())}
        d["phi"], d["phi_v"] = (float(x) for x in self._fitted[2])
        return d

    @property
    def samples(self) -> int:
        """Complete samples seen (since the last reset)."""
        return self._complete

    @property
    def updates(self) -> int:
        """Innovations seen (since the last reset)."""
        return self._updates

    def _start_r(self) -> float:
        return self._num_s / self._den_s * (1.0 - self._k2) if self._den_s > 0.0 else math.nan

    def _use_fit(self) -> bool:
        return self._complete >= self._min and self._fitted[0] == self._fitted[0]

    def _r_hat(self) -> float:
        return float(self._fitted[1][_R]) if self._use_fit() else self._start_r()

    def _var_ss(self) -> float:
        return self._fitted[0] if self._use_fit() else self._p1 * self._start_r()

    def _gap_growth(self) -> float:
        if self._use_fit():
            return float(self._fitted[1][_QT])
        return self._rho * self._start_r()

    def _refit(self) -> None:
        if self._complete >= self._min and self._den > 0.0:
            self._fitted = self._fit.fit(self._num_c / self._den)

    # ----------------------------------------------------------------- per step

    def step(self, theta_before: float, theta_after: float, updated: bool) -> float:
        """One filter step: θ̂ before and after it, and whether the sensor updated it.

        Returns the standard deviation of θ̂ after the step (also :attr:`value`).
        """
        beta = 1.0 - self._alpha
        e = (theta_after - theta_before) / self._k1 if updated else 0.0
        trans = self._start.advance(updated, e)
        if updated:
            hist = self._hist
            hist.append(e)
            self._run += 1
            self._updates += 1
            self._num_s = beta * self._num_s + self._alpha * e * e
            self._den_s = beta * self._den_s + self._alpha
            if self._run > LAGS and self._updates > self._warm:
                prods = e * np.array(hist)[::-1]
                self._num_c = beta * self._num_c + self._alpha * prods
                self._den = beta * self._den + self._alpha
                self._complete += 1
                if self._complete >= self._min and (self._complete - self._min) % REFIT == 0:
                    self._refit()
            self._excess *= self._lam2
        else:
            self._run = 0
            self._hist.clear()
            growth = self._gap_growth()
            if growth == growth:
                self._excess += growth
        var = self._var_ss()
        if self._excess > 0.0 and var == var and self._excess < _EXCESS_TINY * var:
            self._excess = 0.0
        self._value = math.sqrt(var + self._excess + trans) if var == var else math.nan
        return self._value

    # ----------------------------------------------------------------- vectorised

    def run(
        self, theta_before: float, theta: FloatArray, updated: npt.NDArray[np.bool_]
    ) -> FloatArray:
        """Vectorised :meth:`step` over consecutive steps: ``theta`` is θ̂ after each step,
        ``theta_before`` θ̂ before the first one, ``updated`` whether the sensor updated it.

        Returns the standard deviation after each step; the state ends as the loop leaves it.
        """
        n = theta.size
        if n <= 16:
            out = np.empty(n)
            prev = theta_before
            for i, (th, up) in enumerate(zip(theta.tolist(), updated.tolist())):
                out[i] = self.step(prev, th, bool(up))
                prev = th
            return out
        upd = np.asarray(updated, dtype=bool)
        e_all = (theta - np.concatenate(([theta_before], theta[:-1]))) / self._k1
        var, growth = self._run_fits(e_all, upd)
        excess = self._run_excess(upd, var, growth)
        trans = np.zeros(n)
        i = 0
        while self._start.active and i < n:
            trans[i] = self._start.advance(bool(upd[i]), float(e_all[i]) if upd[i] else 0.0)
            i += 1
        res: FloatArray = np.sqrt(var + excess + trans)
        self._value = float(res[-1])
        return res

    def _run_fits(
        self, e_all: FloatArray, upd: npt.NDArray[np.bool_]
    ) -> tuple[FloatArray, FloatArray]:
        """Steady variance and gap growth at every step; advances the statistics."""
        n = e_all.size
        alpha, beta = self._alpha, 1.0 - self._alpha
        idx = np.arange(n)
        last_gap = np.maximum.accumulate(np.where(~upd, idx, -1))
        run = np.where(upd, np.where(last_gap >= 0, idx - last_gap, idx + 1 + self._run), 0)
        hist = list(self._hist)
        off = len(hist)
        ext = np.concatenate((np.asarray(hist, dtype=np.float64), np.where(upd, e_all, 0.0)))
        n_upd = self._updates + np.cumsum(upd)
        comp = (run > LAGS) & (n_upd > self._warm)
        ci = np.flatnonzero(comp)
        fb, fa = [alpha], [1.0, -beta]
        sums = np.empty((ci.size, LAGS + 1))
        den = np.empty(0)
        if ci.size:
            ec = ext[ci + off]
            for j in range(LAGS + 1):
                sums[:, j] = lfilter(fb, fa, ec * ext[ci + off - j],
                                     zi=[beta * self._num_c[j]])[0]
            den = lfilter(fb, fa, np.ones(ci.size), zi=[beta * self._den])[0]
        es = e_all[upd]
        num_s = lfilter(fb, fa, es * es, zi=[beta * self._num_s])[0] if es.size else es
        den_s = lfilter(fb, fa, np.ones(es.size), zi=[beta * self._den_s])[0] if es.size else es
        fvar, fq, fphi = self._fits_at(sums, den)
        # Hold every statistic from its last sample to each step.
        pos_c = np.cumsum(comp) - 1
        pos_u = np.cumsum(upd) - 1
        have_c = pos_c >= 0
        pc = np.maximum(pos_c, 0)
        cnt = np.where(have_c, self._complete + pos_c + 1, self._complete)
        f_var = np.where(have_c, fvar[pc + 1], self._fitted[0])
        f_qt = np.where(have_c, fq[pc + 1, _QT], self._fitted[1][_QT])
        pu = np.maximum(pos_u, 0)
        ns = np.where(pos_u >= 0, num_s[pu] if es.size else 0.0, self._num_s)
        ds = np.where(pos_u >= 0, den_s[pu] if es.size else 0.0, self._den_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            s2 = np.where(ds > 0.0, ns / ds * (1.0 - self._k2), np.nan)
        use = (cnt >= self._min) & (f_var == f_var)
        var = np.where(use, f_var, self._p1 * s2)
        growth = np.where(use, f_qt, self._rho * s2)
        # Write back the state the loop would leave.
        if ci.size:
            self._num_c, self._den = sums[-1].copy(), float(den[-1])
            self._complete += int(ci.size)
            self._fitted = (float(fvar[-1]), fq[-1].copy(), fphi[-1].copy())
        if es.size:
            self._num_s, self._den_s = float(num_s[-1]), float(den_s[-1])
            self._updates += int(es.size)
        self._run = int(run[-1])
        keep = min(self._run, LAGS + 1)
        self._hist = deque(ext[ext.size - keep:].tolist() if keep else [], maxlen=LAGS + 1)
        return var, growth

    def _fits_at(
        self, sums: FloatArray, den: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The fit in force after each complete sample (index 0: before the first): step()
        refits at every REFIT-th one from min_samples on and holds it to the next."""
        m = den.size
        complete = self._complete + np.arange(1, m + 1)
        fit_at = np.flatnonzero((complete >= self._min) & ((complete - self._min) % REFIT == 0))
        fvar = np.full(m + 1, self._fitted[0])
        fq = np.tile(self._fitted[1], (m + 1, 1))
        fphi = np.tile(self._fitted[2], (m + 1, 1))
        for lo in range(0, fit_at.size, 2048):
            sel = fit_at[lo:lo + 2048]
            fvar[sel + 1], fq[sel + 1], fphi[sel + 1] = self._fit.fit_many(
                sums[sel] / den[sel, None])
        last = np.zeros(m + 1, dtype=np.int64)
        last[fit_at + 1] = fit_at + 1
        last = np.maximum.accumulate(last)
        return fvar[last], fq[last], fphi[last]

    def _run_excess(
        self, upd: npt.NDArray[np.bool_], var: FloatArray, growth: FloatArray
    ) -> FloatArray:
        """The gap excess at every step (a loop only where it is non-zero)."""
        n = upd.size
        excess = np.zeros(n)
        x = self._excess
        gaps = np.flatnonzero(~upd)
        gi = i = 0
        lam2 = self._lam2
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
                gr = growth[i]
                if gr == gr:
                    x += gr
            v = var[i]
            if x > 0.0 and v == v and x < _EXCESS_TINY * v:
                x = 0.0
            excess[i] = x
            i += 1
        self._excess = x
        return excess

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """The statistics (not the innovation history): ``c`` is the ``L + 1`` weighted lag
        sums (DriftStd's ``num_v``/``num_r`` are two linear combinations of it)."""
        return {
            "a": self._a, "noise_ratio": self._rho, "window": self._window,
            "c": self._num_c.tolist(), "den": self._den, "complete": self._complete,
            "num_s": self._num_s, "den_s": self._den_s, "updates": self._updates,
            "excess": self._excess,
        }

    def load_dict(self, d: object) -> bool:
        """Restore :meth:`to_dict` data if it belongs to this ``a`` and ``noise_ratio`` (and
        is sound); returns False (and changes nothing) otherwise."""
        if not isinstance(d, Mapping):
            return False
        try:
            same = (float(d["a"]), float(d["noise_ratio"])) == (self._a, self._rho)
            vals = {k: float(d[k]) for k in ("den", "num_s", "den_s", "excess")}
            c = np.asarray(d["c"], dtype=np.float64)
            counts = {k: d[k] for k in ("complete", "updates")}
        except (KeyError, TypeError, ValueError):
            return False
        if not same or c.shape != (LAGS + 1,) or not np.isfinite(c).all():
            return False
        if not all(math.isfinite(v) and v >= 0.0 for v in vals.values()):
            return False
        if any(isinstance(k, bool) or not isinstance(k, int) or k < 0 for k in counts.values()):
            return False
        self._num_c, self._den = c, vals["den"]
        self._num_s, self._den_s, self._excess = vals["num_s"], vals["den_s"], vals["excess"]
        self._complete, self._updates = int(counts["complete"]), int(counts["updates"])
        self._fitted = (math.nan, np.full(NT, math.nan), np.full(2, math.nan))
        self._refit()
        self._start.stop()
        self.restart()
        var = self._var_ss()
        self._value = math.sqrt(var + self._excess) if var == var else math.nan
        return True
