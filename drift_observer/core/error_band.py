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
here, σv² = 1, every update at its step's grid time). Its error and the model error,
``ζ = [θ - θ̂, x_f - x̂_f, ξ]``, obey, per step and per update (``e₃`` the ξ axis)::

    predict:  ζ <- F D_φ ζ + [w, 0, η]ᵀ,   F = [[1, 0, 0], [1-a, a, -(1-a)], [0, 0, 1]],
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

and the fit is the non-negative least squares ``min_{q >= 0, φ} |p - h q|²`` over the window,
solved exactly over the subsets of the three terms (the residual ``s - qᵀb`` at each subset's
optimum). The variance of θ̂ after a step is then ``Σ_t q̂_t Σ_{φ̂,t}[0, 0]``: on the grid with
the steady gain the stationary Lyapunov solution, after a gap or at a slow sensor the
variance the filter actually has there (it grows with ``q̂_θ``, not with the filter's ``ρ``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .steady_state import steady_state_covariance
from .units import FloatArray

__all__ = ["LAGS", "PHIS", "REFIT", "TERMS", "TRANSIENT_LEFT", "AlsSums", "ErrorModel", "fit_terms"]

#: Innovation lags ``L`` fitted (lags 0..L, over updates).
LAGS = 20
#: AR(1) poles per step of the model error (0: white). At 10 Hz, φ^10 is the autocorrelation
#: at 1 s (0.9 -> 0.35, 0.95 -> 0.60).
PHIS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.98)
#: The noise terms ``q``: drift wander, sensor noise, model-error drive.
TERMS = ("q_theta", "r", "q_eta")
#: The start transient (θ̂'s start error, 1 at the start) is left out of the fit until it is
#: below this share.
TRANSIENT_LEFT = 0.01
#: The fit runs at every REFIT-th complete sample from min_samples on (held in between).
REFIT = 10
_NP, _NT = len(PHIS), len(TERMS)
_PHI = np.asarray(PHIS)


class ErrorModel:
    """``Σ`` and the innovation cross covariances per pole and unit term (module docstring),
    with the mirrored filter ``P`` (σv² = 1) that gives the gains."""

    def __init__(self, a: float, noise_ratio: float) -> None:
        self.a, self.rho = float(a), float(noise_ratio)
        ss = steady_state_covariance(self.a, self.rho)
        self.steady_p = (float(ss[0, 0]), float(ss[0, 1]), float(ss[1, 1]))
        self.f = np.array([[1.0, 0.0, 0.0], [1.0 - a, a, -(1.0 - a)], [0.0, 0.0, 1.0]])
        self.ft = np.ascontiguousarray(self.f.T)
        self.stat_s, self.stat_c = self._stationary()
        self.c = np.zeros((_NP, _NT, LAGS, 3))
        self.snap()
        self.stat_h = self.regressors_after_step()
        self.stat_hth: FloatArray = self.stat_h.transpose(0, 2, 1) @ self.stat_h
        self.reset()

    def reset(self) -> None:
        """Stationary state (the filter at its steady state), no innovation history, the
        start transient at its start."""
        self.snap()
        self.hist: list[float] = []
        self.tr = [1.0, 1.0]
        self.started = False

    def transient_step(self, frac: float, k1: float = 0.0, k2: float = 0.0,
                       update: bool = False) -> None:
        """The start error ``[θ̂ - θ, x̂_f - x_f]`` (1 at the start) over ``frac`` of a
        period, then an update with gains ``k1, k2``; :attr:`started` once below 1 %."""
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

    def snap(self) -> None:
        """``Σ``, the cross covariances and ``P`` to the stationary state of the steady gain
        (:attr:`stationary`)."""
        self.p = list(self.steady_p)
        self.s = self.stat_s.copy()
        self.c[:] = self.stat_c
        self.stationary = True

    def near_stationary(self, tol: float = 1e-9) -> bool:
        """Whether ``Σ`` is within ``tol`` (relative, per entry of the largest) of stationary."""
        return bool(np.all(np.abs(self.s - self.stat_s)
                           <= tol * np.abs(self.stat_s).max(axis=(2, 3), keepdims=True)))

    def regressors_after_step(self) -> FloatArray:
        """The regressors of an update after one whole step from the present state (the
        state is not changed)."""
        keep = (self.s.copy(), self.c.copy(), list(self.p), list(getattr(self, "hist", [])),
                getattr(self, "started", True))
        self.hist, self.started = [0.0], True
        self.predict()
        h = self.regressors()
        self.s, self.c, self.p, self.hist, self.started = keep
        return h

    def restart(self) -> None:
        """The innovation sequence breaks (no cross covariance spans it)."""
        self.hist = []

    def _stationary(self) -> tuple[FloatArray, FloatArray]:
        """``Σ⁺`` and the cross covariances ``E[ζ⁺_i e_{i-j}]`` (j = 0..L-1) at the steady gain,
        per pole and term: ``Σ⁺ = T Σ⁺ Tᵀ + G F Q_t Fᵀ Gᵀ + K Kᵀ δ_r``, ``T = G F D_φ``."""
        p11, p12, p22 = self.steady_p
        a = self.a
        pm12 = (1.0 - a) * p11 + a * p12
        pm22 = (1.0 - a) ** 2 * p11 + 2 * a * (1.0 - a) * p12 + a * a * p22
        sv = pm22 + 1.0
        k = np.array([pm12 / sv, pm22 / sv, 0.0])
        g = np.eye(3) - np.outer(k, [0.0, 1.0, 0.0])
        f = self.f
        sig = np.zeros((_NP, _NT, 3, 3))
        cc = np.zeros((_NP, _NT, LAGS, 3))
        for ip, phi in enumerate(PHIS):
            fd = f @ np.diag([1.0, 1.0, phi])
            t = g @ fd
            lyap = np.eye(9) - np.kron(t, t)
            for it in range(_NT):
                q = np.zeros((3, 3))
                if it != 1:
                    q[0 if it == 0 else 2, 0 if it == 0 else 2] = 1.0
                rhs = g @ f @ q @ f.T @ g.T + (np.outer(k, k) if it == 1 else 0.0)
                s_post = np.linalg.solve(lyap, rhs.reshape(-1)).reshape(3, 3)
                sig[ip, it] = s_post
                s_prior = fd @ s_post @ fd.T + f @ q @ f.T
                c = g @ s_prior[:, 1] - (k if it == 1 else 0.0)
                for j in range(LAGS):
                    cc[ip, it, j] = c
                    c = t @ c
        return sig, cc

    # ----------------------------------------------------------------- per step

    def predict(self) -> None:
        """One whole step without a sample (:meth:`begin_step`, :meth:`advance` by 1)."""
        self.begin_step()
        self.advance(1.0)

    def begin_step(self) -> None:
        """The step's noise: ``ξ <- φ ξ + η``, ``θ <- θ + w`` (unit terms)."""
        self.stationary = False
        s = self.s
        s[:, :, 2, :] *= _PHI[:, None, None]
        s[:, :, :, 2] *= _PHI[:, None, None]
        s[:, 0, 0, 0] += 1.0
        s[:, 2, 2, 2] += 1.0
        if self.hist:
            self.c[..., 2] *= _PHI[:, None, None]

    def advance(self, frac: float) -> None:
        """The lag over ``frac`` of a period (input held): ``Σ``, cross covariances, ``P``."""
        if frac <= 0.0:
            return
        if frac == 1.0:
            a, ft = self.a, self.ft
        else:
            a = self.a ** frac
            ft = np.array([[1.0, 1.0 - a, 0.0], [0.0, a, 0.0], [0.0, -(1.0 - a), 1.0]])
        self.s = _sandwich(self.s, ft)
        if self.hist:
            c = self.c
            self.c = (c.reshape(-1, 3) @ ft).reshape(c.shape)
        if not self.started:
            self.transient_step(frac)
        p11, p12, p22 = self.p
        b = 1.0 - a
        self.p = [p11 + self.rho * frac, b * p11 + a * p12,
                  b * (b * p11 + a * p12) + a * (b * p12 + a * p22)]

    def regressors(self) -> FloatArray:
        """``h`` (poles, lags 0..L, terms) of the next update; valid with L innovations behind."""
        h = np.empty((_NP, LAGS + 1, _NT))
        h[:, 0, :] = self.s[:, :, 1, 1]
        h[:, 0, 1] += 1.0
        h[:, 1:, :] = self.c[:, :, :, 1].transpose(0, 2, 1)
        return h

    def innovation_scale(self) -> float:
        """``sqrt(S)`` of the next update (σv² = 1): ``e = z sqrt(S)``."""
        return math.sqrt(self.p[2] + 1.0)

    def update(self, e: float) -> None:
        """An update with innovation ``e`` (ppm): ``Σ``, cross covariances, ``P``, history."""
        p11, p12, p22 = self.p
        sv = p22 + 1.0
        k1, k2 = p12 / sv, p22 / sv
        self.p = [p11 - p12 * k1, k1, k2]
        if not self.started:
            self.transient_step(0.0, k1, k2, True)
        gt = np.array([[1.0, 0.0, 0.0], [-k1, 1.0 - k2, 0.0], [0.0, 0.0, 1.0]])
        new_c = self.s[:, :, :, 1] @ gt
        new_c[:, 1, 0] -= k1
        new_c[:, 1, 1] -= k2
        c = self.c
        if self.hist:
            c[:, :, 1:, :] = (c[:, :, :-1, :].reshape(-1, 3) @ gt).reshape(
                _NP, _NT, LAGS - 1, 3)
        c[:, :, 0, :] = new_c
        s = _sandwich(self.s, gt)
        s[:, 1, 0, 0] += k1 * k1
        s[:, 1, 0, 1] += k1 * k2
        s[:, 1, 1, 0] += k1 * k2
        s[:, 1, 1, 1] += k2 * k2
        self.s = s
        self.hist.insert(0, e)
        del self.hist[LAGS:]

    def steady(self) -> None:
        """``P`` at the steady state (the pipeline's steady path)."""
        self.p = list(self.steady_p)

    def variance(self, q: FloatArray, ip: int) -> float:
        """var θ̂ after the step for the terms ``q`` at pole index ``ip``."""
        return float(self.s[ip, :, 0, 0] @ q)

    def p00(self) -> float:
        """The mirrored filter's own ``P[0, 0]`` (σv² = 1)."""
        return self.p[0]


def _sandwich(s: FloatArray, mt: FloatArray) -> FloatArray:
    """``M Σ Mᵀ`` for every symmetric ``Σ`` of ``s`` (..., 3, 3), ``mt = Mᵀ``: two 2-D
    products (``(Σ Mᵀ)ᵀ = M Σ``)."""
    shape = s.shape
    m = (s.reshape(-1, 3) @ mt).reshape(-1, 3, 3)
    out: FloatArray = (m.transpose(0, 2, 1).reshape(-1, 3) @ mt).reshape(shape)
    return out


class AlsSums:
    """The weighted normal equations (N1) of the module docstring, window ``N``."""

    def __init__(self, window: int) -> None:
        self.alpha = 1.0 / window
        self.a = np.zeros((_NP, _NT, _NT))
        self.b = np.zeros((_NP, _NT))
        self.ss = 0.0
        self.den = 0.0

    def add(self, h: FloatArray, p: FloatArray) -> None:
        """One update's regressors ``h`` (poles, lags, terms) and lag products ``p``."""
        al, be = self.alpha, 1.0 - self.alpha
        ht = h.transpose(0, 2, 1)
        self.a = be * self.a + al * (ht @ h)
        self.b = be * self.b + al * (ht @ p)
        self.ss = be * self.ss + al * float(p @ p)
        self.den = be * self.den + al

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
        if a.shape != (_NP, _NT, _NT) or b.shape != (_NP, _NT):
            return None
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and math.isfinite(ss)
                and math.isfinite(den) and den >= 0.0 and ss >= 0.0):
            return None
        out = cls(window)
        out.a, out.b, out.ss, out.den = a, b, ss, den
        return out


def fit_terms(a: FloatArray, b: FloatArray, ss: float,
              rho: float) -> tuple[FloatArray | None, int]:
    """The fit of the module docstring: ``(q̂, pole index)`` of the smallest residual
    ``ss - qᵀb`` of the non-negative least squares over the poles, with the drift wander tied
    to the filter's own assumption ``q_θ = ρ r`` (free terms ``r, q_η``); None if no
    non-negative solution exists."""
    t = np.array([[rho, 0.0], [1.0, 0.0], [0.0, 1.0]])
    a2 = t.T @ a @ t
    b2 = b @ t
    best_res, best_q, best_ip = math.inf, None, 0
    for sub in ([0], [0, 1]):
        asub = a2[:, sub][:, :, sub]
        bsub = b2[:, sub]
        try:
            qs = np.linalg.solve(asub, bsub[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            continue
        res = np.where(np.all(qs >= 0.0, axis=1), ss - np.sum(qs * bsub, axis=1), np.inf)
        ip = int(np.argmin(res))
        if res[ip] < best_res:
            best_res, best_ip = float(res[ip]), ip
            q2 = np.zeros(2)
            q2[sub] = qs[ip]
            best_q = t @ q2
    return best_q, best_ip
