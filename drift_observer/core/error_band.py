r"""The actual error variance of θ̂ under an identified noise model, and its online fit (ALS).

What this module owns: the error model behind ``nox/drift_std`` (issue 25 §5) and the
autocovariance least-squares fit of its noise terms (Odelson, Rajamani and Rawlings 2006,
Automatica 42(2) 303-308), on the observer's actual (suboptimal, fixed-model) gain sequence.

The noise model. The drift the sensor sees is a random walk, the model error an AR(1) with pole
``φ`` (white at ``φ = 0``), the sensor noise white::

    θ_k = θ_{k-1} + w_k              w ~ (0, q_θ)
    ξ_k = φ ξ_{k-1} + η_k            η ~ (0, q_η)      model error of the step's input u_k
    x_k = a x_{k-1} + (1 - a)(u_k + θ_k - ξ_k),   y = x + v,   v ~ (0, r)

The filter (eq. 5, or the per-sample filter of :mod:`~drift_observer.core.sensor_events`) runs
its own model (``ρ``, white) and gains ``K_i = P⁻H/(HP⁻Hᵀ + 1)`` from its own ``P`` (mirrored
here, σv² = 1, every update at its own time within the step, ``StepEvent.offsets``). Its
error and the model error, ``ζ = [θ - θ̂, x_f - x̂_f, ξ]``, obey, per step and per update
(``e₃`` the ξ axis)::

    predict:  ζ <- F (D_φ ζ + [w, 0, η]ᵀ),   F = [[1, 0, 0], [1-a, a, -(1-a)], [0, 0, 1]],
              D_φ = diag(1, 1, φ)
    update:   e_i = H ζ⁻ + v_i,   ζ⁺ = G ζ⁻ - K v_i,   G = I - K H,   H = [0, 1, 0]

so ``Σ = E[ζ ζᵀ]`` (a time-varying Lyapunov recursion) and the innovations' autocovariance
``E[e_i e_{i-j}] = H E[ζ⁻_i e_{i-j}]`` are linear in ``q = (q_θ, r, q_η)``. :class:`ErrorModel`
propagates, for each pole of :data:`PHIS` and each unit term, ``Σ`` and the cross covariances
``E[ζ e_{i-j}]`` of the last :data:`LAGS` innovations (after an update ``E[ζ⁺ e_i] = G Σ⁻ Hᵀ -
K r``; each later prediction and update applies its map to them). At an update with ``L``
innovations behind it the regressors ``h_{t,j}`` (row ``j``: lag ``j``, column ``t``: term)
meet the lag products ``p_j = e_i e_{i-j}`` in exponentially weighted normal equations
(:class:`AlsSums`, the window ``N``)::

    A_φ <- β A_φ + α hᵀh,   b_φ <- β b_φ + α hᵀp,   s <- β s + α pᵀp,   β = 1 - 1/N     (N1)

(an update only keeps its innovation and regressor rows; the sums are brought up to date at
once when they are read, :meth:`AlsSums.add_many`, equal to the recursion to rounding) and
the fit is the non-negative least squares ``min_{q >= 0, φ} |p - h q|²`` over the window,
solved exactly over the subsets of the three terms (the residual ``s - qᵀb`` at each subset's
optimum). The variance of θ̂ after a step is then ``Σ_t q̂_t Σ_{φ̂,t}[0, 0]``: on the grid with
the steady gain the stationary Lyapunov solution, after a gap or at a slow sensor the
variance the filter actually has there (it grows with ``q̂_θ``, not with the filter's ``ρ``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from .steady_state import steady_state_covariance
from .units import FloatArray, Int64Array

__all__ = ["LAGS", "PHIS", "REFIT", "TRANSIENT_LEFT", "AlsSums", "ErrorModel", "fit_many",
           "fit_terms"]

#: Innovation lags ``L`` fitted (lags 0..L, over updates).
LAGS = 20
#: AR(1) poles per step of the model error (0: white). At 10 Hz, φ^10 is the autocorrelation
#: at 1 s (0.9 -> 0.35, 0.95 -> 0.60, 0.975 -> 0.78). From 0.8 on each pole's time constant is
#: twice the one before (1 - φ halves: 0.2, 0.1, 0.05, 0.025).
PHIS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.975)
#: The start transient (θ̂'s start error, 1 at the start) is left out of the fit until it is
#: below this share.
TRANSIENT_LEFT = 0.01
#: The fit runs at every REFIT-th complete sample from min_samples on (held in between).
REFIT = 50
_NP = len(PHIS)
#: The free drift wander replaces the tied one ``q_θ = ρ r`` when it differs from it by more
#: than this many standard errors (:meth:`fit_terms`).
SIGNIFICANCE = 2.0
#: Channels of the error model: 0 the drift wander, 1 the sensor noise, 2.. the model error
#: at each pole of :data:`PHIS`.
_PHI_CH = np.asarray((0.0, 0.0, *PHIS))
_NC = _PHI_CH.size
#: The channels of each pole's terms (q_θ, r, q_η).
_POLE_CH = np.array([[0, 1, 2 + k] for k in range(_NP)])


class ErrorModel:
    """``Σ`` and the innovation cross covariances per channel (module docstring), with the
    mirrored filter ``P`` (σv² = 1) that gives the gains and the start transient."""

    def __init__(self, a: float, noise_ratio: float) -> None:
        self.a, self.rho = float(a), float(noise_ratio)
        ss = steady_state_covariance(self.a, self.rho)
        self.steady_p = (float(ss[0, 0]), float(ss[0, 1]), float(ss[1, 1]))
        self.f = np.array([[1.0, 0.0, 0.0], [1.0 - a, a, -(1.0 - a)], [0.0, 0.0, 1.0]])
        self.ft = np.ascontiguousarray(self.f.T)
        self.stat_s, self.stat_c = self._stationary()
        self.stat_x: FloatArray = np.concatenate((self.stat_s, self.stat_c), axis=1)
        self.x = self.stat_x.copy()
        self._m1 = self.f[1].copy()  # F's row 1 (advance), of a whole period
        self._m = self.f[1].copy()  # and of a fraction
        self._gt = np.eye(3)  # Gᵀ of an update
        # begin_step: Σ <- D_φ Σ D_φ, C <- C D_φ (one product), then the step's noise.
        d = np.ones((_NC, 3))
        d[:, 2] = _PHI_CH
        self._d_phi = np.concatenate((d[:, :, None] * d[:, None, :],
                                      np.repeat(d[:, None, :], LAGS, axis=1)), axis=1)
        self.hist: list[float] = []
        self.started = True
        self.snap()
        self.stat_h = self.regressors_after_step()
        self.stat_hth: FloatArray = self.stat_h.transpose(0, 2, 1) @ self.stat_h
        self.reset()

    def reset(self, initial_ratio: float = 0.0) -> None:
        """Stationary state (the filter at its steady state), no innovation history, the
        start transient at its start. ``initial_ratio`` > 0: the filter starts from
        ``P_ss + diag(initial_ratio, 0)`` (``initial_drift_ratio``), so does the mirror."""
        self.snap()
        self.hist = []
        self.tr = [1.0, 1.0]
        self.started = False
        if initial_ratio > 0.0:
            self.p[0] += float(initial_ratio)
            self.stationary = False

    def restart(self) -> None:
        """The innovation sequence breaks (no cross covariance spans it)."""
        self.hist = []

    def snap(self) -> None:
        """``Σ``, the cross covariances and ``P`` to the stationary state of the steady gain
        (:attr:`stationary`)."""
        self.p = list(self.steady_p)
        self.x = self.stat_x.copy()
        self.stationary = True

    @property
    def s(self) -> FloatArray:
        """``Σ`` per channel (channels, 3, 3): a view of :attr:`x`."""
        s: FloatArray = self.x[:, :3, :]
        return s

    @property
    def c(self) -> FloatArray:
        """The cross covariances ``E[ζ e_{i-j}]`` per channel (channels, L, 3), newest first
        (rows of :attr:`x` after ``Σ``'s; valid for the last ``len(hist)``)."""
        c: FloatArray = self.x[:, 3:, :]
        return c

    def near_stationary(self, tol: float = 1e-9) -> bool:
        """Whether ``Σ`` is within ``tol`` (relative to each channel's largest entry) of the
        stationary state."""
        scale = np.abs(self.stat_s).max(axis=(1, 2), keepdims=True)
        return bool(np.all(np.abs(self.x[:, :3, :] - self.stat_s) <= tol * scale))

    def regressors_after_step(self) -> FloatArray:
        """The regressors of an update one whole step after the present state (the state is
        not changed)."""
        keep = (self.x.copy(), list(self.p), self.hist, self.started)
        self.hist, self.started = [0.0], True
        self.predict()
        h = self.regressors()
        self.x, self.p, self.hist, self.started = keep
        return h

    def _stationary(self) -> tuple[FloatArray, FloatArray]:
        """``Σ⁺`` and the cross covariances ``E[ζ⁺_i e_{i-j}]`` (j = 0..L-1) at the steady gain,
        per channel: ``Σ⁺ = T Σ⁺ Tᵀ + G F Q Fᵀ Gᵀ + K Kᵀ δ``, ``T = G F D_φ``."""
        p11, p12, p22 = self.steady_p
        a = self.a
        pm12 = (1.0 - a) * p11 + a * p12
        pm22 = (1.0 - a) ** 2 * p11 + 2 * a * (1.0 - a) * p12 + a * a * p22
        sv = pm22 + 1.0
        k = np.array([pm12 / sv, pm22 / sv, 0.0])
        self.k_steady = (float(k[0]), float(k[1]))
        self.sqrt_s_steady = math.sqrt(sv)
        g = np.eye(3) - np.outer(k, [0.0, 1.0, 0.0])
        f = self.f
        sig = np.zeros((_NC, 3, 3))
        cc = np.zeros((_NC, LAGS, 3))
        for ch, phi in enumerate(_PHI_CH.tolist()):
            fd = f @ np.diag([1.0, 1.0, phi])
            t = g @ fd
            q = np.diag([1.0 if ch == 0 else 0.0, 0.0, 1.0 if ch >= 2 else 0.0])
            rhs = g @ f @ q @ f.T @ g.T + (np.outer(k, k) if ch == 1 else 0.0)
            lyap = np.eye(9) - np.kron(t, t)
            s_post = np.linalg.solve(lyap, rhs.reshape(-1)).reshape(3, 3)
            sig[ch] = 0.5 * (s_post + s_post.T)
            s_prior = fd @ sig[ch] @ fd.T + f @ q @ f.T
            c = g @ s_prior[:, 1] - (k if ch == 1 else 0.0)
            for j in range(LAGS):
                cc[ch, j] = c
                c = t @ c
        return sig, cc

    # ----------------------------------------------------------------- per step

    def predict(self) -> None:
        """One whole step without a sample (:meth:`begin_step`, :meth:`advance` by 1)."""
        self.begin_step()
        self.advance(1.0)

    def begin_step(self) -> None:
        """The step's noise: ``ξ <- φ ξ + η``, ``θ <- θ + w``."""
        self.stationary = False
        x = self.x
        np.multiply(x, self._d_phi, out=x)
        x[0, 0, 0] += 1.0
        x[2:, 2, 2] += 1.0

    def advance(self, frac: float) -> None:
        """The lag over ``frac`` of a period (input held): ``Σ``, cross covariances, ``P``."""
        if frac <= 0.0:
            return
        if frac == 1.0:
            a, m = self.a, self._m1
        else:
            a = self.a ** frac
            m = self._m
            m[0], m[1], m[2] = 1.0 - a, a, -(1.0 - a)
        # Σ <- F Σ Fᵀ, C <- C Fᵀ: only column 1 of every row (times F's row 1, ``m``) and
        # then row 1 of Σ change.
        x = self.x
        x2 = x.view()
        x2.shape = (-1, 3)  # a view of x (raises rather than copy)
        x2[:, 1] = np.dot(x2, m)
        x[:, 1, :] = np.dot(m, x[:, :3, :])
        if not self.started:
            self.transient_step(frac)
        p11, p12, p22 = self.p
        b = 1.0 - a
        self.p = [p11 + self.rho * frac, b * p11 + a * p12,
                  b * (b * p11 + a * p12) + a * (b * p12 + a * p22)]

    def transient_step(self, frac: float, k1: float = 0.0, k2: float = 0.0,
                       update: bool = False) -> None:
        """The start error ``[θ̂ - θ, x̂_f - x_f]`` (1 at the start) over ``frac`` of a
        period, then an update with gains ``k1, k2``; :attr:`started` once below
        :data:`TRANSIENT_LEFT`."""
        t, f = self.tr
        if frac > 0.0:
            a = self.a if frac == 1.0 else self.a ** frac
            f = a * f + (1.0 - a) * t
        if update:
            t -= k1 * f
            f -= k2 * f
        self.tr = [t, f]
        if abs(t) <= TRANSIENT_LEFT:
            self.started = True

    def regressors(self) -> FloatArray:
        """``h`` (poles, lags 0..L, terms ``q_θ, r, q_η``) of the next update; valid with L
        innovations behind."""
        h: FloatArray = regressors_of([self.regressor_rows()])[0]
        return h

    def regressor_rows(self) -> FloatArray:
        """What :meth:`regressors` is made of (a copy): ``x[:, :, 1]`` (``Σ[:, :, 1]`` and
        ``C[:, :, 1]`` per channel)."""
        rows: FloatArray = self.x[:, :, 1].copy()
        return rows

    def innovation_scale(self) -> float:
        """``sqrt(S)`` of the next update (σv² = 1): ``e = z sqrt(S)``."""
        return math.sqrt(self.p[2] + 1.0)

    def push(self, e: float) -> None:
        """An update at the stationary state (it stays there): the history and the start
        transient only."""
        if not self.started:
            self.transient_step(1.0, self.k_steady[0], self.k_steady[1], True)
        self.hist.insert(0, e)
        del self.hist[LAGS:]

    def update(self, e: float) -> None:
        """An update with innovation ``e`` (ppm): ``Σ``, cross covariances, ``P``, history."""
        p11, p12, p22 = self.p
        sv = p22 + 1.0
        k1, k2 = p12 / sv, p22 / sv
        self.p = [p11 - p12 * k1, k1, k2]
        if not self.started:
            self.transient_step(0.0, k1, k2, True)
        gt = self._gt
        gt[1, 0], gt[1, 1] = -k1, 1.0 - k2
        x = self.x
        x[:, 4:, :] = x[:, 3:-1, :]  # the cross covariances one innovation older
        x = x @ gt  # every row times Gᵀ: C <- C Gᵀ, Σ <- Σ Gᵀ
        x[:, 3, :] = x[:, 1, :]  # E[ζ⁺ e_i] = G Σ⁻ Hᵀ (- K r)
        x[1, 3, 0] -= k1
        x[1, 3, 1] -= k2
        x[:, :3, :] = np.matmul(gt.T, x[:, :3, :])  # Σ <- G Σ Gᵀ (+ K Kᵀ r)
        x[1, 0, 0] += k1 * k1
        x[1, 0, 1] += k1 * k2
        x[1, 1, 0] += k1 * k2
        x[1, 1, 1] += k2 * k2
        self.x = x
        self.hist.insert(0, e)
        del self.hist[LAGS:]

    def steady(self) -> None:
        """``P`` at the steady state (the pipeline's steady path)."""
        self.p = list(self.steady_p)

    def variance(self, q: FloatArray, ip: int, stationary: bool = False) -> float:
        """var θ̂ after the step for ``q = (q_θ, r, q_η)`` at pole index ``ip``
        (``stationary``: of the stationary state)."""
        s = self.stat_s if stationary else self.x
        return float(q[0] * s[0, 0, 0] + q[1] * s[1, 0, 0] + q[2] * s[2 + ip, 0, 0])

    def p00(self) -> float:
        """The mirrored filter's own ``P[0, 0]`` (σv² = 1)."""
        return self.p[0]


def regressors_of(rows: list[FloatArray]) -> FloatArray:
    """:meth:`ErrorModel.regressors` (m, poles, lags 0..L, terms) of updates given by their
    :meth:`ErrorModel.regressor_rows`."""
    r = np.stack(rows)
    s11, c1 = r[:, :, 1], r[:, :, 3:]
    h = np.empty((len(rows), _NP, LAGS + 1, 3))
    h[:, :, 0, 0] = s11[:, 0, None]
    h[:, :, 1:, 0] = c1[:, None, 0, :]
    h[:, :, 0, 1] = s11[:, 1, None] + 1.0
    h[:, :, 1:, 1] = c1[:, None, 1, :]
    h[:, :, 0, 2] = s11[:, 2:]
    h[:, :, 1:, 2] = c1[:, 2:, :]
    return h


class AlsSums:
    """The weighted normal equations (N1) of the module docstring, window ``N``."""

    def __init__(self, window: int) -> None:
        self.alpha = 1.0 / window
        self.a = np.zeros((_NP, 3, 3))
        self.b = np.zeros((_NP, 3))
        self.ss = 0.0
        self.den = 0.0

    def add_fixed(self, hth: FloatArray, h: FloatArray, p: FloatArray) -> None:
        """:meth:`add` with ``hᵀh`` given (the stationary regressors)."""
        al, be = self.alpha, 1.0 - self.alpha
        self.a = be * self.a + al * hth
        self.b = be * self.b + al * (p @ h)
        self.ss = be * self.ss + al * float(p @ p)
        self.den = be * self.den + al

    def add(self, h: FloatArray, p: FloatArray) -> None:
        """One update's regressors ``h`` (poles, lags, 2) and lag products ``p``."""
        self.add_fixed(h.transpose(0, 2, 1) @ h, h, p)

    def add_many(self, hist: list[float], es: list[float],
                 hs: list[FloatArray | None],
                 stat_hth: FloatArray, stat_h: FloatArray) -> None:
        """(N1) for consecutive complete updates at once, in closed form: innovations ``es``
        (in time order) after the history ``hist`` (the last :data:`LAGS`, newest first),
        each update's regressor rows (``Σ[:, 1, 1]`` and ``C[:, :, 1]`` per channel, as
        :meth:`ErrorModel.regressor_rows` gives them) or None (the stationary ones, ``hᵀh``
        = ``stat_hth``, ``h`` = ``stat_h``). Equal to :meth:`add` update by update to
        rounding."""
        n = len(es)
        if n == 0:
            return
        be = 1.0 - self.alpha
        ext = np.asarray(hist[::-1] + es, dtype=np.float64)
        p = ext[LAGS:, None] * ext[np.arange(n)[:, None] + LAGS - np.arange(LAGS + 1)]
        w = self.alpha * np.power(be, np.arange(n - 1, -1, -1, dtype=np.float64))
        decay = be ** n
        ev = [k for k, h in enumerate(hs) if h is not None]
        if len(ev) < n:
            ws = w.copy()
            ws[ev] = 0.0
            a = decay * self.a + float(ws.sum()) * stat_hth
            b = decay * self.b + (ws @ p) @ stat_h
        else:
            a, b = decay * self.a, decay * self.b
        if ev:
            # Each update's regressor rows R (channels, lags) make every pole's hᵀh and hᵀp:
            # the channels' weighted Gram matrix and R p, at the pole's three channels.
            r = np.stack([h for h in hs if h is not None])
            rr = np.concatenate((r[:, :, 1:2], r[:, :, 3:]), axis=2)
            rr[:, 1, 0] += 1.0
            rf = rr.transpose(1, 0, 2).reshape(_NC, -1)
            we = np.repeat(w[ev], LAGS + 1)
            gram = (rf * we) @ rf.T
            g = rf @ (we * p[ev].reshape(-1))
            a = a + gram[_POLE_CH[:, :, None], _POLE_CH[:, None, :]]
            b = b + g[_POLE_CH]
        self.a, self.b = a, b
        self.ss = decay * self.ss + float(w @ np.einsum("kj,kj->k", p, p))
        self.den = decay * self.den + float(w.sum())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready sums."""
        return {"a": self.a.tolist(), "b": self.b.tolist(), "ss": self.ss, "den": self.den}

    @classmethod
    def from_dict(cls, d: object, window: int) -> AlsSums | None:
        """:meth:`to_dict` data if sound (finite, the right shapes), else None."""
        if not isinstance(d, dict):
            return None
        try:
            a = np.asarray(d["a"], dtype=np.float64)
            b = np.asarray(d["b"], dtype=np.float64)
            ss, den = float(d["ss"]), float(d["den"])
        except (KeyError, TypeError, ValueError):
            return None
        if a.shape != (_NP, 3, 3) or b.shape != (_NP, 3):
            return None
        if not (bool(np.all(np.isfinite(a))) and bool(np.all(np.isfinite(b)))
                and math.isfinite(ss) and math.isfinite(den) and den >= 0.0 and ss >= 0.0):
            return None
        out = cls(window)
        out.a, out.b, out.ss, out.den = a, b, ss, den
        return out


def _inv3(a: FloatArray) -> FloatArray:
    """The inverses of symmetric 3x3 matrices ``a`` (..., 3, 3) by their adjugates (NaN/inf
    for a singular one, no exception)."""
    a00, a01, a02 = a[..., 0, 0], a[..., 0, 1], a[..., 0, 2]
    a11, a12, a22 = a[..., 1, 1], a[..., 1, 2], a[..., 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    adj = np.stack([np.stack([c00, c01, c02], -1), np.stack([c01, c11, c12], -1),
                    np.stack([c02, c12, c22], -1)], -2)
    out: FloatArray = adj / det[..., None, None]
    return out


def _tied(a: FloatArray, b: FloatArray,
          ss: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Per pole, the non-negative least squares ``(r, q_η)`` of two columns (``a`` (n, poles,
    2, 2), ``b`` (n, poles, 2)) over the supports ``r`` alone and both, in closed form:
    ``(q (n, poles, 2), residual (n, poles))``, the residual inf without a solution."""
    a00, a01, a11 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 1]
    b0, b1 = b[..., 0], b[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        r_only = b0 / a00
        det = a00 * a11 - a01 * a01
        r_both = (a11 * b0 - a01 * b1) / det
        e_both = (a00 * b1 - a01 * b0) / det
    ok1 = (a00 > 0.0) & (r_only > 0.0)
    ok2 = (det > 0.0) & (r_both > 0.0) & (e_both >= 0.0)
    ssb = ss if ss.ndim == 2 else ss[:, None]
    res1 = np.where(ok1, ssb - r_only * b0, np.inf)
    res2 = np.where(ok2, ssb - r_both * b0 - e_both * b1, np.inf)
    both = res2 < res1
    q = np.stack([np.where(both, r_both, r_only), np.where(both, e_both, 0.0)], axis=-1)
    return q, np.where(both, res2, res1), ok1 | ok2


def fit_many(a: FloatArray, b: FloatArray, ss: FloatArray, den: FloatArray, rho: float,
             alpha: float) -> tuple[FloatArray, Int64Array, npt.NDArray[np.bool_]]:
    """The fit of the module docstring for sums ``a`` (n, poles, 3, 3), ``b`` (n, poles, 3),
    ``ss``, ``den`` (n): the tied fit (``q_θ = ρ r``; ``r, q_η`` non-negative least squares),
    and the free one (``q_θ, r, q_η``), taken where its ``q_θ`` differs from ``ρ r`` by more
    than :data:`SIGNIFICANCE` standard errors. Returns ``q`` (n, 3), the pole index (n) and
    whether a solution exists (n)."""
    n = a.shape[0]
    rows = np.arange(n)
    t = np.array([[rho, 0.0], [1.0, 0.0], [0.0, 1.0]])
    q2, res2, _ = _tied(t.T @ a @ t, b @ t, ss)
    ip = np.argmin(res2, axis=1)
    q = q2[rows, ip] @ t.T
    ok = np.isfinite(res2[rows, ip])
    # The free fit: its r and q_η at q_θ's least-squares value (kept >= 0).
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = _inv3(a)
        qf = (inv @ b[..., None])[..., 0]
        sig2 = np.maximum(ss[:, None] - np.sum(qf * b, axis=-1), 0.0) / (den[:, None]
                                                                           * (LAGS + 1))
        se = np.sqrt(sig2 * 0.5 * alpha * np.abs(inv[..., 0, 0]))
    qf_theta = np.maximum(qf[..., 0], 0.0)
    b_rest = b[..., 1:] - a[..., 1:, 0] * qf_theta[..., None]
    ss_rest = ss[:, None] - 2.0 * qf_theta * b[..., 0] + qf_theta ** 2 * a[..., 0, 0]
    qr, resr, okr = _tied(a[..., 1:, 1:], b_rest, ss_rest)
    jp = np.argmin(np.where(okr, resr, np.inf), axis=1)
    theta_f = qf_theta[rows, jp]
    r_f = qr[rows, jp, 0]
    free = okr[rows, jp] & (np.abs(theta_f - rho * r_f) > SIGNIFICANCE * se[rows, jp])
    qfree = np.stack([theta_f, r_f, qr[rows, jp, 1]], axis=1)
    q = np.where(free[:, None], qfree, q)
    ip = np.where(free, jp, ip)
    return q, ip, ok | free


def _tied_one(a00: float, a01: float, a11: float, b0: float, b1: float,
              ss: float) -> tuple[float, float, float]:
    """:func:`_tied` of one pole in plain floats: ``(r, q_η, residual)``, the residual inf
    without a solution."""
    res, r, e = math.inf, math.nan, 0.0
    if a00 > 0.0:
        r = b0 / a00
        if r > 0.0:
            res = ss - r * b0
    det = a00 * a11 - a01 * a01
    if det > 0.0:
        r2 = (a11 * b0 - a01 * b1) / det
        e2 = (a00 * b1 - a01 * b0) / det
        if r2 > 0.0 and e2 >= 0.0:
            res2 = ss - r2 * b0 - e2 * b1
            if res2 < res:
                res, r, e = res2, r2, e2
    return r, e, res


def _free_one(a: list[list[float]], b: list[float], ss: float, den: float,
              alpha: float) -> tuple[float, float, float, float, float]:
    """The free fit of one pole (:func:`fit_many`) in plain floats: ``(q_θ, r, q_η,
    residual, standard error of q_θ)``, the residual inf without a solution."""
    (a00, a01, a02), (a10, a11, a12), (a20, _, a22) = a
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or math.isnan(det):
        return math.nan, math.nan, 0.0, math.inf, math.nan
    i00, i01, i02 = c00 / det, c01 / det, c02 / det
    i11 = (a00 * a22 - a02 * a02) / det
    i12 = (a01 * a02 - a00 * a12) / det
    i22 = (a00 * a11 - a01 * a01) / det
    b0, b1, b2 = b
    q0 = i00 * b0 + i01 * b1 + i02 * b2
    q1 = i01 * b0 + i11 * b1 + i12 * b2
    q2 = i02 * b0 + i12 * b1 + i22 * b2
    dd = den * (LAGS + 1)
    sig2 = max(ss - (q0 * b0 + q1 * b1 + q2 * b2), 0.0) / dd if dd > 0.0 else math.nan
    se2 = sig2 * 0.5 * alpha * abs(i00)
    qt = q0 if not q0 < 0.0 else 0.0
    r, e, res = _tied_one(a11, a12, a22, b1 - a10 * qt, b2 - a20 * qt,
                          ss - 2.0 * qt * b0 + qt * qt * a00)
    return qt, r, e, res, math.sqrt(se2) if se2 >= 0.0 else math.nan


def fit_terms(a: FloatArray, b: FloatArray, ss: float, den: float, rho: float,
              alpha: float) -> tuple[FloatArray | None, int]:
    """:func:`fit_many` of one set of sums in plain floats (equal to it to rounding):
    ``(q, pole index)``, q None without a solution."""
    al, bl = a.tolist(), b.tolist()
    best, ip, q = math.inf, 0, (math.nan, math.nan, 0.0)
    best_f, jp, qf, se_f = math.inf, -1, (math.nan, math.nan, 0.0), math.nan
    for k in range(_NP):
        (a00, a01, a02), (_, a11, a12), (_, _, a22) = al[k]
        b0, b1, b2 = bl[k]
        r, e, res = _tied_one(rho * rho * a00 + rho * a01 + rho * a01 + a11,
                              rho * a02 + a12, a22, rho * b0 + b1, b2, ss)
        if res < best or k == 0:
            best, ip, q = res, k, (rho * r, r, e)
        ft, fr, fe, fres, fse = _free_one(al[k], bl[k], ss, den, alpha)
        if fres < best_f:
            best_f, jp, qf, se_f = fres, k, (ft, fr, fe), fse
    ok = math.isfinite(best)
    if jp >= 0 and abs(qf[0] - rho * qf[1]) > SIGNIFICANCE * se_f:
        return np.array(qf), jp
    return (np.array(q) if ok else None), ip
