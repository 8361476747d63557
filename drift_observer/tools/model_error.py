r"""The model error's colour for ``tune`` (docs/mathematics.md, "Coloured model error").

Owns the maximum-likelihood fit of a model error that is not white and the noise ratio it
implies for the package's filter.

The package's filter (eq. 1-6) knows two noise terms: the drift's random walk and the sensor
noise. A real NOx model's error is coloured (autocorrelation 0.3-0.5 at 1 s): the sensor sees
it, through its delay and lag, as a disturbance that lasts. The two-term likelihood of
:mod:`~drift_observer.tools.tune` then explains it as drift and picks a noise ratio up to 100x
too large, and the estimate follows the model error instead of the drift (1.05-1.11x the RMSE
of the best ratio on the real-trace benches). Here the fit has a third term, an AR(1) model
error ``w`` on the sensor's input:

    θ_k = θ_k-1 + η_k,          Var η = ρ_θ σv²          (per step; over an interval h, ρ_θ h/P)
    w_k = φ w_k-1 + ζ_k,        Var w = s σv²            (stationary; Var ζ = s (1 - φ²) σv²)
    x_f(t) = e x_f(t') + (1 - e) (u_k + θ + w_k),   e = a^((t - t')/P),  t, t' in ((k-1)P, kP]
    y_j = x_f(t_j) + v_j,       Var v = σv²

(``u_k`` the held model delayed as in :mod:`~drift_observer.tools.tune_filter`). Its
innovation likelihood, per sample at the sample's own time, with σv² profiled out as there, is
evaluated by a three-state Kalman filter for a grid of ``(ρ_θ, φ, s)`` at once (numpy columns),
then on a finer grid around the best. The likelihood ratio to the best ``φ = 0`` (white model
error) says whether the colour is real: at or above :data:`COLOUR_LR` (χ²₂ at 0.999) it is.

The noise ratio for the package's two-state filter under the fitted model is the one that
minimises the RMS error of its published estimate ``m_k + θ̂_k`` against ``m_k + θ_k + w_k``.
The filter is linear, so that error does not depend on the model ``m``: it is measured on a
simulation of the fitted noise terms alone (fixed seed) at the recording's own sample times,
for a grid of ratios at once, the two-state filter being the three-state one with ``s = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..core.units import FloatArray
from .tune_filter import SampleInputs, Walk, event_walk

__all__ = ["COLOUR_LR", "ModelErrorFit", "colour_lines", "fit_model_error"]

#: Likelihood ratio ``2 (l - l_white)`` from which the model error counts as coloured
#: (χ² with 2 degrees of freedom, φ and the second variance, at 0.999).
COLOUR_LR = 13.8
#: The coarse grid of the fit: poles per step, stationary variances (log10, units of σv²).
PHIS = (0.0, 0.5, 0.7, 0.8, 0.87, 0.92, 0.95, 0.97, 0.985)
LOG10_S = tuple(x / 2.0 for x in range(-4, 4))
#: Ratios searched for the choice: from this many decades below the fitted ρ_θ to this many
#: above the larger of ρ_θ and the model error's drive ``s (1 - φ²)``; points per decade.
CHOICE_DECADES = (-3.0, 1.0)
CHOICE_PER_DECADE = 8
#: Prior variance of θ at the start (units of σv²): vague; the burn-in hides it.
P0 = 1e6


@dataclass(frozen=True)
class ModelErrorFit:
    """The fit of the module docstring.

    Attributes:
        drift_ratio: ρ_θ, the drift's random-walk variance per step over σv².
        phi: the model error's AR(1) pole per step.
        error_ratio: s, its stationary variance over σv².
        sigma_v2: the profiled sensor noise variance (ppm²).
        loglik, loglik_white: the best log-likelihood, and the best with ``φ = 0``.
        coloured: ``2 (loglik - loglik_white) >= COLOUR_LR``.
        noise_ratio: the two-state filter's RMSE-optimal ratio under the fit.
    """

    drift_ratio: float
    phi: float
    error_ratio: float
    sigma_v2: float
    loglik: float
    loglik_white: float
    coloured: bool
    noise_ratio: float

    @property
    def likelihood_ratio(self) -> float:
        """``2 (loglik - loglik_white)``."""
        return 2.0 * (self.loglik - self.loglik_white)

    @property
    def error_std(self) -> float:
        """The model error's stationary standard deviation (ppm)."""
        return math.sqrt(self.error_ratio * self.sigma_v2)

    def as_dict(self) -> dict[str, float | bool]:
        """JSON-ready dict."""
        return {"drift_ratio": self.drift_ratio, "phi": self.phi,
                "error_ratio": self.error_ratio, "error_std": self.error_std,
                "sigma_v2": self.sigma_v2, "likelihood_ratio": self.likelihood_ratio,
                "coloured": self.coloured, "noise_ratio": self.noise_ratio}


@dataclass
class _Columns:
    """The three-state filter's state and covariance (units of σv²), one column per
    parameter set."""

    th: FloatArray
    w: FloatArray
    x: FloatArray
    p00: FloatArray
    p01: FloatArray
    p02: FloatArray
    p11: FloatArray
    p12: FloatArray
    p22: FloatArray

    def predict(self, h: float, period: float, lag_t: float, u: float, rho: FloatArray) -> None:
        """Over ``h`` ns within an interval: θ's random walk, the exact lag (module eqs.)."""
        e = math.exp(-h / lag_t)
        g = 1.0 - e
        self.x = e * self.x + g * (u + self.th + self.w)
        n02 = g * (self.p00 + self.p01) + e * self.p02
        n12 = g * (self.p01 + self.p11) + e * self.p12
        self.p22 = (g * g * (self.p00 + 2.0 * self.p01 + self.p11)
                    + 2.0 * g * e * (self.p02 + self.p12) + e * e * self.p22)
        self.p02, self.p12 = n02, n12
        self.p00 = self.p00 + rho * (h / period)

    def ar_step(self, phi: FloatArray, q: FloatArray) -> None:
        """The model error's step at the start of an interval: ``w <- φ w + ζ``."""
        self.w = phi * self.w
        self.p01 = phi * self.p01
        self.p12 = phi * self.p12
        self.p11 = phi * phi * self.p11 + q

    def update(self, y: float) -> tuple[FloatArray, FloatArray]:
        """The sample ``y`` (``H = [0, 0, 1]``); returns the innovation and its variance."""
        s = self.p22 + 1.0
        e = y - self.x
        k0, k1, k2 = self.p02 / s, self.p12 / s, self.p22 / s
        self.th = self.th + k0 * e
        self.w = self.w + k1 * e
        self.x = self.x + k2 * e
        self.p00 = self.p00 - k0 * self.p02
        self.p01 = self.p01 - k0 * self.p12
        self.p11 = self.p11 - k1 * self.p12
        self.p02 = self.p02 - k0 * self.p22
        self.p12 = self.p12 - k1 * self.p22
        self.p22 = self.p22 - k2 * self.p22
        return e, s


@dataclass(frozen=True)
class _Run:
    """What one pass scores: per column, Σ e²/S, Σ ln S, the count, and Σ (θ̂_k - target_k)²
    over the scored steps (when a target is given)."""

    e2s: FloatArray
    lns: FloatArray
    count: int
    sq_err: FloatArray


def _pass(inp: SampleInputs, walk: Walk, a: float, cols: tuple[FloatArray, ...],
          theta0: float, valid: npt.NDArray[np.bool_], target: FloatArray | None,
          first_step: int) -> _Run:
    """The three-state filter over the recording's events ``walk`` (those of ``tune``'s
    filter, :func:`~.tune_filter.event_walk`) for the parameter columns ``(ρ_θ, φ, s)``:
    innovations scored where ``valid``; θ̂ against ``target`` from ``first_step`` on."""
    rho, phi, s = cols
    m_cnt = rho.size
    p = inp.period_ns
    lag_t = -p / math.log(a) if a > 0.0 else 1e-300
    n = inp.model.size
    values, ok = inp.values.tolist(), valid.tolist()
    z = np.zeros(m_cnt)
    x0 = values[0] if walk.starts_at_sample else float(inp.model[0]) + theta0
    c = _Columns(z + theta0, z.copy(), z + x0, z + P0, z.copy(), z.copy(), s.copy(), z.copy(),
                 z.copy())
    q = s * (1.0 - phi * phi)
    e2s, lns, sq = z.copy(), z.copy(), z.copy()
    count = 0
    for h, u, j, end in zip(walk.h, walk.u, walk.j, walk.end):
        if h > 0:
            c.predict(h, p, lag_t, u, rho)
        if j >= 0:
            e, var = c.update(values[j])
            if ok[j]:
                e2s += e * e / var
                lns += np.log(var)
                count += 1
        elif end >= 0:
            if target is not None and end >= first_step:
                err = c.th - target[end]
                sq += err * err
            if end + 1 < n:
                c.ar_step(phi, q)  # the model error's step at the next interval's start
    return _Run(e2s, lns, count, sq)


def _loglik(run: _Run) -> tuple[FloatArray, FloatArray]:
    """Profiled log-likelihood and σv² per column (:mod:`~drift_observer.tools.tune`)."""
    n = max(1, run.count)
    sig = np.maximum(run.e2s / n, 1e-300)
    ll: FloatArray = -0.5 * (n * (np.log(2.0 * np.pi * sig) + 1.0) + run.lns)
    return ll, sig


def _grid(rhos: FloatArray, phis: FloatArray, ss: FloatArray) -> tuple[FloatArray, ...]:
    r, f, s = np.meshgrid(rhos, phis, ss, indexing="ij")
    return r.ravel(), f.ravel(), s.ravel()


def _best(cols: tuple[FloatArray, ...], ll: FloatArray, sig: FloatArray,
          mask: npt.NDArray[np.bool_] | None = None) -> tuple[float, float, float, float, float]:
    """``(ρ_θ, φ, s, loglik, σv²)`` of the best column (within ``mask``)."""
    scored = ll if mask is None else np.where(mask, ll, -np.inf)
    i = int(np.argmax(np.where(np.isfinite(scored), scored, -np.inf)))
    return (float(cols[0][i]), float(cols[1][i]), float(cols[2][i]), float(ll[i]),
            float(sig[i]))


def fit_model_error(inp: SampleInputs, walk: Walk, a: float, theta0: float,
                    valid: npt.NDArray[np.bool_], rho_range: tuple[float, float],
                    d: int, burn_in: int) -> ModelErrorFit:
    """The fit of the module docstring over ``ρ_θ`` in ``10**rho_range``; ``walk`` the
    likelihood's events (:func:`~.tune_filter.event_walk` with its fractional delay), ``d``
    the node's whole steps; innovations counted where ``valid``; θ̂'s error scored from
    ``burn_in`` on."""
    lo, hi = rho_range
    rhos = 10.0 ** np.arange(lo, hi + 1e-9, 0.5)
    cols = _grid(rhos, np.asarray(PHIS), 10.0 ** np.asarray(LOG10_S))
    ll, sig = _loglik(_pass(inp, walk, a, cols, theta0, valid, None, 0))
    white = _best(cols, ll, sig, cols[1] == 0.0)
    rho, phi, s, _, _ = _best(cols, ll, sig)
    # A finer grid around the best: quarter decades, the neighbouring poles.
    i_phi = PHIS.index(phi)
    fine = _grid(np.clip(rho * 10.0 ** np.array([-0.25, 0.0, 0.25]), 10.0 ** lo, 10.0 ** hi),
                 np.asarray(PHIS[max(0, i_phi - 1): i_phi + 2]),
                 s * 10.0 ** np.array([-0.25, 0.0, 0.25]))
    ll_f, sig_f = _loglik(_pass(inp, walk, a, fine, theta0, valid, None, 0))
    rho, phi, s, loglik, sigma_v2 = _best(fine, ll_f, sig_f)
    coloured = phi > 0.0 and 2.0 * (loglik - white[3]) >= COLOUR_LR
    choice = _choice(inp, a, d, rho, phi, s, burn_in) if coloured else math.nan
    return ModelErrorFit(rho, phi, s, sigma_v2, loglik, white[3], coloured, choice)


def _simulated(inp: SampleInputs, a: float, d: int, rho: float, phi: float,
               s: float) -> tuple[SampleInputs, FloatArray]:
    """The fitted noise terms alone (σv = 1, model 0) at the recording's sample times: the
    sensor samples and the target ``θ_k + w_k``, with a fixed seed."""
    rng = np.random.default_rng(20250625)
    n = inp.model.size
    theta = np.cumsum(rng.normal(0.0, math.sqrt(rho), n))
    from scipy.signal import lfilter  # here, not at start-up (cli.py)

    w = lfilter([1.0], [1.0, -phi], rng.normal(0.0, math.sqrt(s * (1.0 - phi * phi)), n),
                zi=[phi * rng.normal(0.0, math.sqrt(s))])[0]
    target = theta + w
    u = np.concatenate((np.full(d, target[0]), target[: n - d]))
    x = lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])[0]
    p = inp.period_ns
    k = inp.step
    e = a ** ((inp.t_ns - (k - 1) * p) / p)
    y = e * x[np.maximum(k - 1, 0)] + (1.0 - e) * u[k] + rng.normal(0.0, 1.0, k.size)
    return SampleInputs(np.zeros(n), k, inp.t_ns, y, p), target


def _choice(inp: SampleInputs, a: float, d: int, rho: float, phi: float, s: float,
            burn_in: int) -> float:
    """The two-state filter's ratio of least RMS error under the fit (module docstring)."""
    sim, target = _simulated(inp, a, d, rho, phi, s)
    lo, hi = CHOICE_DECADES
    top = math.log10(max(rho, s * (1.0 - phi * phi))) + hi
    rhos = rho * 10.0 ** np.arange(lo, top - math.log10(rho) + 1e-9, 1.0 / CHOICE_PER_DECADE)
    z = np.zeros(rhos.size)
    run = _pass(sim, event_walk(sim, float(d)), a, (rhos, z, z), 0.0,
                np.zeros(sim.step.size, dtype=bool), target, burn_in)
    i = int(np.argmin(run.sq_err))
    if 0 < i < rhos.size - 1:  # the parabola's vertex in log rho through the three points
        y0, y1, y2 = run.sq_err[i - 1: i + 2]
        den = y0 - 2.0 * y1 + y2
        if den > 0.0:
            return float(rhos[i] * 10.0 ** (0.5 * (y0 - y2) / den / CHOICE_PER_DECADE))
    return float(rhos[i])


def colour_lines(fit: ModelErrorFit | None, period: float) -> list[str]:
    """``tune``'s report lines on the model error's colour (none when it was not fitted)."""
    if fit is None:
        return []
    lr = fit.likelihood_ratio
    if not fit.coloured:
        return [f"model error      white (likelihood ratio of an AR(1) fit {lr:.3g} < "
                f"{COLOUR_LR:g})"]
    r1 = fit.phi ** (1.0 / period) if period > 0.0 else math.nan
    return [f"model error      coloured: AR(1), autocorrelation {r1:.2f} at 1 s "
            f"(pole {fit.phi:.3g} a step), {fit.error_std:.3g} ppm; likelihood ratio "
            f"{lr:.3g} >= {COLOUR_LR:g}"]
