"""``drift-observer identify``: fit the sensor's pole ``a`` and pure delay ``tau`` from a bag.

The sensor model is the paper's, eq. (1)-(2), with the drift as a slowly varying offset::

    x_f,k = a x_f,k-1 + (1 - a) u_k,    u_k = m_{k-d},    y_k = x_f,k + theta~_k + v_k

(``theta~`` is the drift seen through the lag; it varies slowly, so it is modelled as a
piecewise-linear function of time with knots every ``drift_window`` seconds). The fit is an
output-error least-squares fit: the lagged, delayed *model* (noise-free) is simulated and
compared with the sensor, so sensor noise does not bias ``a`` the way an equation-error (ARX)
fit on noisy differenced data would. The offset is projected out in closed form (variable
projection), leaving a one-dimensional search over ``a`` for each delay:

1. integer scan: for every ``d`` in ``0 .. max_delay/sample_period`` the best ``a`` (coarse
   grid in the lag's time constant, then Brent), giving the residual curve over ``d``;
2. sub-sample refinement around the best ``d``: the input is the two-tap blend
   ``u_k = (1 - f) m_{k-d} + f m_{k-d-1}``, ``0 <= f <= 1``, with ``f`` solved in closed form
   (the residual is quadratic in it). For a first-order lag driven by a piecewise-constant
   input this blend is *exact* for a delay between ``d`` and ``d + 1`` steps: a lag whose
   response starts ``phi`` of a step late gives ``1 - a^(k+phi)``, which is the paper's
   discrete lag driven by weight ``w = (1 - a^phi)/(1 - a)`` on the first sample and 1 after.
   Inverting, the delay in the paper's step units is
   ``delta = d + 1 - ln(1 - (1 - f)(1 - a)) / ln(a)``, and ``tau = delta * sample_period``.

The node rounds ``tau`` to whole steps (halves up), so the fitted ``a`` with ``tau`` is what
it runs; the integer scan is reported alongside for transparency.

Confidence: the standard errors of ``a`` and ``tau`` from the Gauss-Newton curvature of the
residual (``tau``'s through the blend ``f``: the delta method on ``delta(a, f)``), the
relative residual increase at the neighbouring integer delays, and an excitation measure
(RMS of the simulated sensor response not explained by the offset, over the residual RMS). A
bag without excitation (no steps) is refused with :class:`NoExcitationError`. The command
ends with the verdict of :mod:`~drift_observer.tools.fit_verdict` (residual, uncertainty,
edges of the search ranges, excitation, what to do).
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # scipy is imported where the fit needs it (start-up, see cli.py)
    from scipy import sparse

from ..core._iir import lfilter
from ..core.estimator import tau_to_steps
from ..core.units import FloatArray, Int64Array
from ..errors import InputError
from ..io.params_file import base_params, with_fit
from .fit_verdict import NULL_REASONS as VERDICT_NULLS
from .fit_verdict import SearchRange, count_steps, judge
from .grid import load_grid
from .inputs import add_input_arguments, input_bag
from .numerics import overflow_refused
from .options import add_topic_arguments
from .report import add_report_arguments, check_report_output, emit_report

__all__ = [
    "DelayFit",
    "Identification",
    "IdentificationError",
    "NoExcitationError",
    "add_arguments",
    "format_report",
    "identify_arrays",
    "run",
]

#: Largest pole searched (time constant ~2000 steps).
A_MAX = 0.9995
#: Refusal thresholds: the fitted response must stand out of the residual by this factor
#: (RMS over RMS), pin ``a`` down to this standard error, explain this fraction of the
#: sensor's non-drift variation, and be faster than this pole (else it is indistinguishable
#: from the drift offset).
MIN_EXCITATION_SNR = 0.5
MAX_A_STDERR = 0.02
MIN_R2 = 0.3
MAX_A_FIT = 0.999
#: Most values in one work matrix of the fit (rows x delays scanned, float64): checked
#: before the fit allocates them.
MAX_FIT_ELEMENTS = 20_000_000
#: What to do about a recording that does not excite the sensor (the refusals say it).
STEP_TEST = ("record a step test (model steps well above the sensor noise, each held longer "
             "than the sensor settles) or fit a longer recording")


class IdentificationError(InputError):
    """``a`` and ``tau`` cannot be identified from these data."""


class NoExcitationError(IdentificationError):
    """The data do not excite the sensor dynamics enough to identify ``a`` and ``tau``."""


@dataclass(frozen=True)
class DelayFit:
    """Best fit at one integer delay: pole ``a`` and residual sum of squares (ppm^2)."""

    delay_steps: int
    a: float
    rss: float


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify_arrays` (all residuals after removing the drift offset).

    Attributes:
        a: discrete sensor pole at ``sample_period``.
        tau: pure delay (s), sub-sample; the node uses ``delay_steps = round(tau/period)``.
        delay_steps: ``tau`` in whole steps (halves up), what the node and replay run.
        sample_period: step period (s) of the fit.
        r2: fraction of the sensor's non-drift variation explained by the model.
        residual_rms: RMS of the fit residual (ppm), about the sensor noise level.
        a_stderr: standard error of ``a`` (white-residual Gauss-Newton estimate).
        tau_stderr: standard error of ``tau`` (s), the same way (NaN for a whole-step fit).
        delay_contrast: relative residual increase at the better neighbouring integer
            delay (``rss(d*+-1)/rss(d*) - 1``); large means the delay is well determined.
        excitation_snr: RMS of the simulated sensor response to the model's excursions
            (orthogonal to the drift offset) over ``residual_rms``.
        steps_detected: number of step-like jumps in the model signal.
        n_samples: number of sensor samples in the fit.
        drift_window: knot spacing (s) of the piecewise-linear drift offset.
        integer_fit: best fit with an integer delay.
        scan: best fit for each integer delay scanned.
    """

    a: float
    tau: float
    delay_steps: int
    sample_period: float
    r2: float
    residual_rms: float
    a_stderr: float
    tau_stderr: float
    delay_contrast: float
    excitation_snr: float
    steps_detected: int
    n_samples: int
    drift_window: float
    integer_fit: DelayFit
    scan: tuple[DelayFit, ...] = field(repr=False)

    @property
    def time_constant(self) -> float:
        """Equivalent continuous time constant ``-period/ln(a)`` (s); 0 for ``a = 0``."""
        return 0.0 if self.a <= 0.0 else -self.sample_period / math.log(self.a)

    def as_dict(self, with_scan: bool = True) -> dict[str, Any]:
        """JSON-ready dict (the scan as a list of ``{delay_steps, a, rss}``)."""
        out = asdict(self)
        out["time_constant"] = self.time_constant
        if not with_scan:
            out.pop("scan")
        else:
            out["scan"] = [asdict(s) for s in self.scan]
        return out


# --------------------------------------------------------------------------- fit core


def _lag(u: FloatArray, a: float) -> FloatArray:
    """Eq. (2) sensor lag ``x_k = a x_{k-1} + (1-a) u_k`` from rest (``x_{-1} = 0``)."""
    out: FloatArray = lfilter([1.0 - a], [1.0, -a], u)
    return out


def _hat_basis(k: Int64Array, spacing: int) -> sparse.csr_matrix:
    """Piecewise-linear (hat) functions of step index ``k`` with knots every ``spacing``.

    Sparse (two non-zeros per row); the functions sum to one, so constants are in the span.
    """
    from scipy import sparse

    k0, k1 = int(k[0]), int(k[-1])
    n_knots = max(2, -(-(k1 - k0) // spacing) + 1)
    pos = (k - k0) / spacing
    j = np.minimum(np.floor(pos).astype(np.int64), n_knots - 2)
    frac = pos - j
    rows = np.repeat(np.arange(k.size), 2)
    cols = np.stack((j, j + 1), axis=1).ravel()
    vals = np.stack((1.0 - frac, frac), axis=1).ravel()
    basis = sparse.csr_matrix((vals, (rows, cols)), shape=(k.size, n_knots))
    used = np.flatnonzero(np.asarray(abs(basis).sum(axis=0)).ravel() > 0)
    # Knots without data (long gaps) would make the normal equations singular.
    out: sparse.csr_matrix = basis[:, used].tocsr()
    return out


class _ProjectedFit:
    """Projected least-squares problem on fixed rows, shared by all delays and poles."""

    def __init__(self, um: FloatArray, y_rows: FloatArray, rows: Int64Array,
                 spacing: int, d_max: int) -> None:
        from scipy.linalg import cho_factor

        self.um = um
        self.rows = rows
        self.d_max = d_max
        self.basis = _hat_basis(rows, spacing)
        self.basis_t = self.basis.T.tocsr()
        gram = (self.basis_t @ self.basis).toarray()
        # Tiny ridge: a knot touched only by near-zero weights keeps the Gram matrix SPD.
        gram[np.diag_indices_from(gram)] += 1e-12 * float(np.max(np.diag(gram)))
        self.chol = cho_factor(gram)
        self.n_basis = int(self.basis.shape[1])
        self.yp = self.proj(y_rows)
        self.tss = float(self.yp @ self.yp)
        # idx[:, d] = rows - d: the simulated response delayed by d steps at each row.
        self.idx = rows[:, None] - np.arange(d_max + 2)[None, :]

    def proj(self, v: FloatArray) -> FloatArray:
        """Remove the drift offset (the hat-function span) from ``v`` (along axis 0).

        ``v - B (B^T B)^-1 B^T v`` with the sparse basis ``B``: no dense matrix products.
        """
        from scipy.linalg import cho_solve

        # Sparse products are not checked by numpy's floating-point state: check here.
        rhs = self.basis_t @ v
        if not np.isfinite(rhs).all():
            raise FloatingPointError("overflow encountered in the drift-offset projection")
        out: FloatArray = v - self.basis @ cho_solve(self.chol, rhs)
        if not np.isfinite(out).all():
            raise FloatingPointError("overflow encountered in the drift-offset projection")
        return out

    def delayed(self, a: float, delays: Int64Array) -> FloatArray:
        """Projected simulated sensor response for pole ``a``, one column per delay."""
        s = _lag(self.um, a)
        idx = self.idx[:, delays]
        cols = np.where(idx >= 0, s[np.maximum(idx, 0)], 0.0)
        return self.proj(cols)

    def rss_all(self, a: float) -> FloatArray:
        """RSS for every integer delay ``0 .. d_max`` at pole ``a``."""
        sp = self.delayed(a, np.arange(self.d_max + 1))
        r = self.yp[:, None] - sp
        out: FloatArray = np.einsum("ij,ij->j", r, r)
        return out

    def rss_int(self, a: float, d: int) -> float:
        r = self.yp - self.delayed(a, np.array([d]))[:, 0]
        return float(r @ r)

    def frac_fit(self, a: float, d: int) -> tuple[float, float]:
        """Best blend ``f`` in [0, 1] between delays ``d`` and ``d + 1`` at pole ``a``; RSS."""
        sp = self.delayed(a, np.array([d, d + 1]))
        base = self.yp - sp[:, 0]
        diff = sp[:, 1] - sp[:, 0]
        dd = float(diff @ diff)
        f = 0.0 if dd <= 0.0 else min(1.0, max(0.0, float(base @ diff) / dd))
        r = base - f * diff
        return f, float(r @ r)

    def frac_rss(self, a: float, d: int) -> float:
        """RSS of the best blend between delays ``d`` and ``d + 1`` at pole ``a``."""
        return self.frac_fit(a, d)[1]

    def residual(self, a: float, d: int, f: float) -> FloatArray:
        sp = self.delayed(a, np.array([d, d + 1]))
        out: FloatArray = self.yp - (1.0 - f) * sp[:, 0] - f * sp[:, 1]
        return out


def _a_grid() -> FloatArray:
    """Poles on a log grid of the lag's time constant (0.2 .. 1000 steps), plus ``a = 0``."""
    tc = np.logspace(math.log10(0.2), math.log10(1000.0), 48)
    return np.concatenate(([0.0], np.exp(-1.0 / tc)))


def _refine(fun: Callable[[float], float], grid: FloatArray, i: int) -> tuple[float, float]:
    """Bounded Brent search of ``fun`` between the grid neighbours of ``grid[i]``."""
    lo = float(grid[max(i - 1, 0)])
    hi = float(grid[min(i + 1, grid.size - 1)]) if i + 1 < grid.size else A_MAX
    hi = min(hi, A_MAX)
    if hi <= lo:
        return float(grid[i]), float(fun(float(grid[i])))
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(fun, bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-7})
    best_a, best_v = float(res.x), float(res.fun)
    v_grid = float(fun(float(grid[i])))
    if v_grid < best_v:
        return float(grid[i]), v_grid
    return best_a, best_v


def _stderr(jac: FloatArray, resid: FloatArray, sigma: float, a: float,
            grad: FloatArray | None = None) -> float:
    """Standard error of ``a`` (first column of the Jacobian ``jac``; the others are nuisance
    parameters fitted with it, e.g. the sub-sample delay blend), or of ``grad . theta`` (a
    function of the parameters, linearised: the delta method).

    The larger of the white-noise Gauss-Newton value ``sigma sqrt((J^T J)^-1)_00`` and a
    Newey-West (Bartlett) sandwich estimate that allows for residuals correlated over a few lag
    time constants and larger at the transients (e.g. from time-stamp jitter against the step
    grid): ``(J^T J)^-1 (sum_l w_l sum_k g_k g_{k+l}^T) (J^T J)^-1`` with ``g_k = J_k r_k``.
    """
    jtj = jac.T @ jac
    try:
        inv = np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return math.inf
    g0 = np.eye(jac.shape[1])[0] if grad is None else grad
    white = sigma * math.sqrt(max(float(g0 @ inv @ g0), 0.0))
    g = jac * resid[:, None]
    lags = 5 if a <= 0.0 else max(5, min(200, math.ceil(-3.0 / math.log(a))))
    lags = min(lags, g.shape[0] - 1)
    meat = g.T @ g
    for lag in range(1, lags + 1):
        c = g[lag:].T @ g[:-lag]
        meat += (1.0 - lag / (lags + 1)) * (c + c.T)
    cov = inv @ meat @ inv
    robust = math.sqrt(max(float(g0 @ cov @ g0), 0.0))
    return max(white, robust)


def _frac_to_delay(d: int, f: float, a: float) -> float:
    """Delay in steps of the blend ``(1-f) m_{k-d} + f m_{k-d-1}`` through pole ``a``.

    ``delta = d + 1 - ln(1 - (1-f)(1-a)) / ln(a)`` (see the module docstring); linear in ``f``
    in the limit ``a -> 0`` (no lag, where a fractional delay is only a blend).
    """
    if f <= 0.0:
        return float(d)
    if f >= 1.0:
        return float(d + 1)
    if a < 1e-6:
        return d + f
    return d + 1.0 - math.log1p(-(1.0 - f) * (1.0 - a)) / math.log(a)


def _steps_at_most(seconds: float, sample_period: float, cap: int) -> int:
    """``seconds`` in whole steps (halves up), at most ``cap`` (no overflow for huge ones)."""
    return cap if seconds / sample_period >= cap else min(cap, tau_to_steps(seconds, sample_period))


def _check_inputs(model: npt.ArrayLike, sensor: npt.ArrayLike, sample_period: float,
                  max_delay: float, drift_window: float) -> tuple[FloatArray, FloatArray]:
    m = np.asarray(model, dtype=np.float64).ravel()
    y = np.asarray(sensor, dtype=np.float64).ravel()
    if m.shape != y.shape:
        raise InputError(f"model and sensor differ in length ({m.size} vs {y.size})")
    if not (0.0 < sample_period < math.inf):
        raise InputError(f"sample_period must be in (0, inf) s, got {sample_period!r}")
    if not (0.0 <= max_delay < math.inf):
        raise InputError(f"max_delay must be in [0, inf) s, got {max_delay!r}")
    if not (0.0 < drift_window < math.inf):
        raise InputError(f"drift_window must be in (0, inf) s, got {drift_window!r}")
    if not np.isfinite(m).any():
        raise InputError("no valid model samples")
    return m, y


@dataclass(frozen=True)
class _FitData:
    """The rows fitted and the held model: what every step of the fit works on."""

    held_model: FloatArray  # the model held over its gaps (leading gap: first value)
    fit: _ProjectedFit
    d_max: int  # largest integer delay scanned (steps)


def _prepare(m: FloatArray, y: FloatArray, sample_period: float, max_delay: float,
             drift_window: float) -> _FitData:
    """Hold the model over gaps and choose the rows: sensor samples whose delayed inputs
    (up to ``d_max + 1`` steps back) are all real model values."""
    n = m.size
    fin_m = np.isfinite(m)
    idx = np.where(fin_m, np.arange(n), -1)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(fin_m))
    mf = m[np.where(idx >= 0, idx, first)]
    spacing = max(2, _steps_at_most(drift_window, sample_period, n))
    d_max = _steps_at_most(max_delay, sample_period, max(0, n // 4))
    ok = np.isfinite(y) & (np.arange(n) > d_max)
    if not fin_m.all():
        miss = np.convolve(~fin_m, np.ones(d_max + 2), mode="full")[:n] > 0
        ok &= ~miss
    rows = np.flatnonzero(ok).astype(np.int64)
    n_basis_est = max(2, math.ceil(n / spacing) + 1)
    if rows.size < max(30, 3 * n_basis_est):
        raise InputError(
            f"too few usable sensor samples ({rows.size}) for the fit: record a longer test"
        )
    if rows.size * (d_max + 2) > MAX_FIT_ELEMENTS:
        raise InputError(
            f"the fit of {rows.size} samples over {d_max + 1} delays needs "
            f"{rows.size * (d_max + 2):.3g} work values, more than {MAX_FIT_ELEMENTS:.0e}: "
            "fit a shorter recording or a smaller max_delay"
        )
    return _FitData(mf, _ProjectedFit(mf - mf[0], y[rows], rows, spacing, d_max), d_max)


def _require_excitation(data: _FitData, drift_window: float) -> None:
    """Refuse a model without excursions faster than the drift window (nothing to fit)."""
    fit = data.fit
    m_rows = data.held_model[fit.rows]
    m_exc = fit.proj(fit.um[fit.rows])
    m_rms = float(np.sqrt(m_exc @ m_exc / fit.rows.size))
    # Excursions at the rounding level of the values fitted are none.
    if m_rms <= 1e-9 * (1.0 + float(np.max(np.abs(m_rows)))):
        raise NoExcitationError(
            "the model signal has no excursions faster than the drift window "
            f"({drift_window:g} s): no steps to identify a and tau from; {STEP_TEST}"
        )


def _integer_scan(fit: _ProjectedFit, d_max: int) -> list[DelayFit]:
    """Best pole for every integer delay ``0 .. d_max``: a coarse grid in ``a`` for all
    delays at once, then Brent for the delays near the best one."""
    grid = _a_grid()
    table = np.array([fit.rss_all(float(a)) for a in grid])  # (n_a, d_max + 1)
    best_i = np.argmin(table, axis=0)
    coarse = table[best_i, np.arange(d_max + 1)]
    d_star = int(np.argmin(coarse))
    refine = {d_star - 1, d_star, d_star + 1} | set(
        np.flatnonzero(coarse <= 1.1 * coarse[d_star]).tolist()
    )
    scan: list[DelayFit] = []
    for d in range(d_max + 1):
        if d in refine:
            a_d, r_d = _refine(functools.partial(fit.rss_int, d=d), grid, int(best_i[d]))
        else:
            a_d, r_d = float(grid[best_i[d]]), float(coarse[d])
        scan.append(DelayFit(d, a_d, r_d))
    return scan


def _delay_contrast(scan: list[DelayFit], best: DelayFit) -> float:
    """``rss(d* +- 1) / rss(d*) - 1`` at the better neighbour (inf for a zero residual)."""
    nb = [s.rss for s in scan if abs(s.delay_steps - best.delay_steps) == 1]
    if not nb:
        return math.inf
    return min(nb) / best.rss - 1.0 if best.rss > 0 else math.inf


@dataclass(frozen=True)
class _Blend:
    """A fitted sub-sample delay: pole ``a``, input ``(1-f) m_{k-d} + f m_{k-d-1}``, RSS."""

    a: float
    d: int
    f: float
    rss: float


def _subsample_fit(fit: _ProjectedFit, int_best: DelayFit, d_max: int) -> _Blend:
    """Refine the delay between ``d* - 1`` and ``d* + 1`` (the blend of the module
    docstring): a bounded Brent search in ``a`` between the grid neighbours of the integer
    fit, the blend ``f`` in closed form."""
    best = _Blend(int_best.a, int_best.delay_steps, 0.0, int_best.rss)
    grid = _a_grid()
    i0 = int(np.argmin(np.abs(grid - int_best.a)))
    for d in (int_best.delay_steps - 1, int_best.delay_steps):
        if d < 0 or d + 1 > d_max + 1:
            continue
        a_d, r_d = _refine(functools.partial(fit.frac_rss, d=d), grid, i0)
        if r_d < best.rss:
            best = _Blend(a_d, d, fit.frac_fit(a_d, d)[0], r_d)
    return best


def _delay_gradient(best: _Blend) -> FloatArray:
    """``(d delta/d a, d delta/d f)`` of :func:`_frac_to_delay` at ``best`` (central
    differences, one-sided at the ends of the ranges)."""
    ha = 1e-6 * max(1e-3, 1.0 - best.a)
    a0, a1 = max(0.0, best.a - ha), min(A_MAX, best.a + ha)
    f0, f1 = max(0.0, best.f - 1e-6), min(1.0, best.f + 1e-6)
    return np.array([
        (_frac_to_delay(best.d, best.f, a1) - _frac_to_delay(best.d, best.f, a0)) / (a1 - a0),
        (_frac_to_delay(best.d, f1, best.a) - _frac_to_delay(best.d, f0, best.a)) / (f1 - f0)])


@dataclass(frozen=True)
class _Confidence:
    a_stderr: float
    delay_stderr: float  # of tau in steps (NaN: a whole-step fit)
    excitation_rms: float  # sensor response to the model's excursions (ppm RMS)
    residual_rms: float
    excitation_snr: float
    r2: float


def _confidence(fit: _ProjectedFit, best: _Blend, subsample: bool) -> _Confidence:
    """Standard error of ``a`` (numerical Jacobian in ``a``, exact in ``f``), the excitation
    measure and R2 of the fit ``best``."""
    n = fit.rows.size
    dof = max(1, n - fit.n_basis - 2)
    sigma = math.sqrt(best.rss / dof)
    h = 1e-5 * max(1e-3, 1.0 - best.a)
    lo, hi = max(0.0, best.a - h), min(A_MAX, best.a + h)
    resid = fit.residual(best.a, best.d, best.f)
    cols = [(fit.residual(hi, best.d, best.f) - fit.residual(lo, best.d, best.f)) / (hi - lo)]
    if subsample:  # the blend f is fitted too: its Jacobian column is exact (r is linear in f)
        cols.append(fit.residual(best.a, best.d, 1.0) - fit.residual(best.a, best.d, 0.0))
    jac = np.stack(cols, axis=1)
    a_se = _stderr(jac, resid, sigma, best.a)
    d_se = _stderr(jac, resid, sigma, best.a, _delay_gradient(best)) if subsample else math.nan
    resp = fit.yp - resid
    exc_rms = float(np.sqrt(resp @ resp / n))
    res_rms = math.sqrt(best.rss / n)
    snr = exc_rms / res_rms if res_rms > 0 else math.inf
    r2 = 1.0 - best.rss / fit.tss if fit.tss > 0 else 0.0
    return _Confidence(a_se, d_se, exc_rms, res_rms, snr, r2)


def _require_identified(best: _Blend, conf: _Confidence, tau: float, steps: int,
                        y_scale: float) -> None:
    """Refuse a fit that leaves ``a`` undetermined or does not explain the sensor.

    The comparisons are written so that a NaN statistic refuses too.
    """
    if not (conf.excitation_snr >= MIN_EXCITATION_SNR and conf.a_stderr <= MAX_A_STDERR):
        what = "no steps in the model" if steps == 0 else f"only {steps} step(s) in the model"
        raise NoExcitationError(
            f"not enough excitation to identify a and tau ({what}): the sensor's response to the "
            f"model's steps is {conf.excitation_rms:.3g} ppm RMS against "
            f"{conf.residual_rms:.3g} ppm residual (needs {MIN_EXCITATION_SNR:g}x), a = "
            f"{best.a:.3f} +- {conf.a_stderr:.3g}; sensor variation {y_scale:.3g} ppm RMS; "
            f"{STEP_TEST}"
        )
    if not (conf.r2 >= MIN_R2 and best.a <= MAX_A_FIT and math.isfinite(tau)):
        raise IdentificationError(
            "the sensor does not follow the model as a first-order lag plus delay "
            f"(best fit a = {best.a:.4f}, tau = {tau:.3g} s explains R2 = {conf.r2:.2f} of the "
            f"non-drift variation; needs {MIN_R2:g} and a <= {MAX_A_FIT:g}): check the "
            "topics, max delay and drift window"
        )


def _out_of_range(m: FloatArray, y: FloatArray) -> Callable[[str], IdentificationError]:
    def refusal(what: str) -> IdentificationError:
        big = max(float(np.max(np.abs(v[np.isfinite(v)]), initial=0.0)) for v in (m, y))
        return IdentificationError(
            f"the data exceed the floating-point range of the least-squares fit ({what}; "
            f"values up to {big:.3g} ppm): no NOx recording holds such values, check the bag"
        )

    return refusal


def identify_arrays(
    model: npt.ArrayLike,
    sensor: npt.ArrayLike,
    sample_period: float,
    *,
    max_delay: float = 5.0,
    drift_window: float = 20.0,
    subsample: bool = True,
) -> Identification:
    """Fit ``a`` and ``tau`` of the sensor model (eq. 1-2) to step-grid samples.

    Args:
        model: model value at each step (NaN = no value; held over short gaps).
        sensor: sensor value at each step (NaN = no sample; such steps are not fitted).
        sample_period: step period (s) the pole ``a`` refers to.
        max_delay: largest delay scanned (s).
        drift_window: knot spacing (s) of the piecewise-linear drift offset; must be well
            above the sensor's settling time and below the time scale of the drift.
        subsample: refine the delay between whole steps (see the module docstring).

    Raises:
        NoExcitationError: the model has no excursions the sensor's response can be fitted to
            (e.g. no steps), or the fit leaves ``a`` undetermined.
        IdentificationError: the fit does not explain the sensor, or the data overflow its
            floating-point arithmetic (values far beyond any NOx value).
        InputError: bad arguments, too little data.
    """
    m, y = _check_inputs(model, sensor, sample_period, max_delay, drift_window)
    with overflow_refused(_out_of_range(m, y)):
        data = _prepare(m, y, sample_period, max_delay, drift_window)
        _require_excitation(data, drift_window)
        fit = data.fit
        scan = _integer_scan(fit, data.d_max)
        int_best = min(scan, key=lambda s: s.rss)
        best = _Blend(int_best.a, int_best.delay_steps, 0.0, int_best.rss)
        if subsample:
            best = _subsample_fit(fit, int_best, data.d_max)
        conf = _confidence(fit, best, subsample)
        steps = count_steps(data.held_model)
        y_scale = float(np.sqrt(fit.tss / fit.rows.size))
    tau = _frac_to_delay(best.d, best.f, best.a) * sample_period
    _require_identified(best, conf, tau, steps, y_scale)
    return Identification(
        a=best.a,
        tau=tau,
        delay_steps=tau_to_steps(tau, sample_period),
        sample_period=float(sample_period),
        r2=conf.r2,
        residual_rms=conf.residual_rms,
        a_stderr=conf.a_stderr,
        tau_stderr=conf.delay_stderr * sample_period,
        delay_contrast=_delay_contrast(scan, int_best),
        excitation_snr=conf.excitation_snr,
        steps_detected=steps,
        n_samples=int(fit.rows.size),
        drift_window=float(drift_window),
        integer_fit=int_best,
        scan=tuple(scan),
    )


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer identify``."""
    parser.add_argument("input", metavar="IN", help="bag (directory or .mcap), or an "
                        "MDF4/MDF3 or CSV recording (see the channel options)")
    add_topic_arguments(parser)
    add_input_arguments(parser)
    parser.add_argument("--params", metavar="YAML",
                        help="params file of the node (sample period, timeouts, max delay); "
                        "its other values are kept in --out")
    parser.add_argument("--sample-period", type=float, default=None,
                        help="node step period (s) the pole a refers to (default: the params "
                        "file's, else 0.1)")
    parser.add_argument("--sensor-timeout", type=float, default=None,
                        help="sensor samples older than this are not used (s, default: the "
                        "params file's, else 1.0), as in the node")
    parser.add_argument("--max-delay", type=float, default=None,
                        help="largest delay scanned (s, default: the params file's max_delay, "
                        "else 5.0)")
    parser.add_argument("--drift-window", type=float, default=20.0,
                        help="knot spacing of the slowly varying drift offset (s, default: "
                        "%(default)s)")
    parser.add_argument("--no-subsample", action="store_true",
                        help="fit whole-step delays only")
    add_report_arguments(parser, "write a params file for the node/replay: the complete "
                         "parameter set used (--params merged with the fitted a and tau, "
                         "max_delay raised if tau needs it)")


#: Why a JSON field is null (its value is not finite).
NULL_REASONS = {
    "delay_contrast": "unbounded: the fit's residual is zero (noise-free data) or no "
                      "neighbouring delay was scanned",
    "excitation_snr": "unbounded: the fit's residual is zero (noise-free data)",
    "tau_stderr": VERDICT_NULLS["tau_stderr"],
    **{f"verdict.{k}": v for k, v in VERDICT_NULLS.items()},
}


def run(args: argparse.Namespace) -> int:
    """``drift-observer identify``."""
    check_report_output(args, [args.input])
    base, node_only = base_params(
        args.params, sample_period=args.sample_period, sensor_timeout=args.sensor_timeout
    )
    scan = base.max_delay if args.max_delay is None else args.max_delay
    with input_bag(args, "identify") as bag:
        grid = load_grid(bag, base, model_topic=args.model_topic,
                         sensor_topic=args.sensor_topic, truth_topic=None)
    try:
        res = identify_arrays(grid.model, grid.sensor, base.sample_period, max_delay=scan,
                              drift_window=args.drift_window, subsample=not args.no_subsample)
    except InputError as exc:  # IdentificationError, too little data: name the bag
        raise InputError(f"{args.input}: {exc}") from None
    try:
        params = with_fit(base, res.a, res.tau, scan)
    except InputError as exc:
        raise InputError(f"{args.input}: the fit is not a valid parameter set: {exc}") from None
    # the sub-sample blend reaches one step beyond the last whole delay scanned
    top = (tau_to_steps(scan, res.sample_period) + (not args.no_subsample)) * res.sample_period
    verdict = judge(res, grid.model, SearchRange(0.0, A_MAX, top), args.drift_window)
    payload = {**res.as_dict(), "input": str(args.input), "verdict": verdict.as_dict()}
    text = "\n".join([format_report(res), *verdict.lines()])
    emit_report(args, payload, text, params, node_only, NULL_REASONS)
    return 0


def format_report(res: Identification) -> str:
    """Human-readable summary of an identification."""
    p = res.sample_period
    lines = [
        f"a               {res.a:.4f}  (+- {res.a_stderr:.2g}; time constant "
        f"{res.time_constant:.3f} s at {p:g} s steps)",
        f"tau             {res.tau:.3f} s  ("
        + ("whole steps" if math.isnan(res.tau_stderr) else f"+- {res.tau_stderr:.2g} s")
        + f"; {res.tau / p:.2f} steps; node uses "
        f"{res.delay_steps} steps = {res.delay_steps * p:.3f} s)",
        f"integer fit     d = {res.integer_fit.delay_steps}, a = {res.integer_fit.a:.4f}",
        f"fit             R2 = {res.r2:.4f} (of the non-drift variation), residual "
        f"{res.residual_rms:.3g} ppm RMS over {res.n_samples} samples",
        f"confidence      delay contrast {res.delay_contrast:.3g} (residual increase at "
        f"d +- 1), excitation {res.excitation_snr:.3g}x residual, {res.steps_detected} "
        "step(s) in the model",
    ]
    return "\n".join(lines)
