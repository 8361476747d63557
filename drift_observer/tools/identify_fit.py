"""The fit core of ``drift-observer identify``: ``a`` and ``tau`` on the per-sample model.

Owns the per-sample output-error fit (issue 25, docs/mathematics.md: ``identify`` and ``tune`` fit
on the same per-sample filter), its refusal thresholds and exceptions, and its result
(:class:`Identification`); :mod:`drift_observer.tools.identify` is the command line around it
and re-exports these names. The sensor model is the paper's, eq. (1)-(2), evaluated exactly at
each sample's own time as docs/mathematics.md prescribes:

* **Input** (docs/mathematics.md): the model ``m`` held backward, ``m(t) = m_k`` on
  ``((k-1)·P, k·P]``, delayed by a *continuous* ``tau = (d + phi)·P`` (``0 <= phi < 1``). Over
  ``((k-1)·P, k·P]`` the sensor then sees ``m_{k-d-1}`` for the first ``phi·P`` and
  ``m_{k-d}`` after it: an exact sub-step split, not a blend.
* **Lag** (eq. 2 in continuous time): ``T = -P/ln a``; over an interval ``h`` with the input
  ``u`` held, ``x <- e^{-h/T} x + (1 - e^{-h/T}) u``. On the grid this is the two-tap recursion
  ``x_k = a x_{k-1} + a^{1-phi}(1 - a^phi) m_{k-d-1} + (1 - a^{1-phi}) m_{k-d}``; a sample at
  ``t = (k-1)·P + h`` is ``e2 (e1 x_{k-1} + (1-e1) m_{k-d-1}) + (1-e2) m_{k-d}`` with
  ``e1 = a^{min(h/P, phi)}`` and ``e2 = a^{max(h/P - phi, 0)}``.
* **Drift** seen by the sensor: a slowly varying global term, piecewise linear in time with
  knots every ``drift_window`` seconds (not lagged: it varies much slower than ``T + tau``),
  plus, when the operating point is given, an operating-point term ``w(n, m_f)·g`` with the
  bilinear weights ``w`` of the drift map's grid (drift-map.md, ``drift_map.speed_breakpoints`` x
  ``fuel_breakpoints``), passed through the same delay and lag as the model (it is part of
  the NOx the sensor sees), with a small ridge penalty ``op_ridge·n_samples·|g|^2`` so that
  nodes the engine does not visit stay 0.
* **Fit**: nonlinear least squares in ``(a, tau)`` with the drift's linear coefficients solved
  in closed form (variable projection): an integer-delay scan on a coarse grid of ``a`` (global
  drift only, every delay at once), then a local trust-region refine of ``(a, tau)`` on the
  full model. Standard errors from the Jacobian of the projected residual at the optimum (the
  larger of the white Gauss-Newton value and a Newey-West sandwich, the residual being coloured
  by model error and drift misfit).

A recording on the grid (``sensor_times`` omitted, the sensor on the grid with NaN = no
sample) is the special case ``h = P`` of every sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ..core.drift_map import DEFAULT_FUEL_BREAKPOINTS, DEFAULT_SPEED_BREAKPOINTS
from ..core.estimator import tau_to_steps
from ..core.params import Params
from ..core.units import FloatArray, Int64Array
from ..errors import InputError
from .fit_verdict import count_steps
from .grid import SampleData
from .numerics import overflow_refused

if TYPE_CHECKING:  # scipy is imported where the fit needs it (start-up, see cli.py)
    from scipy import sparse

__all__ = [
    "A_MAX",
    "MAX_A_FIT",
    "MAX_A_STDERR",
    "MAX_FIT_ELEMENTS",
    "MIN_EXCITATION_SNR",
    "MIN_R2",
    "OP_RIDGE",
    "DelayFit",
    "Identification",
    "IdentificationError",
    "NoExcitationError",
    "identify_arrays",
    "identify_samples",
    "op_weights",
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
#: Most values in one work matrix of the fit (samples x delays scanned, float64): checked
#: before the fit allocates them.
MAX_FIT_ELEMENTS = 20_000_000
#: Default ridge on the operating-point nodes, per sample (ppm^2 of residual per ppm^2 of node).
OP_RIDGE = 1e-5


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
    """Result of :func:`identify_arrays` (all residuals after removing the drift).

    Attributes:
        a: discrete sensor pole at ``sample_period``.
        tau: pure delay (s), continuous; the node uses ``delay_steps``.
        delay_steps: ``tau`` in whole steps (halves up).
        sample_period: step period (s) of the fit.
        r2: fraction of the sensor's non-drift variation explained by the model.
        residual_rms: RMS of the fit residual (ppm) at the sensor samples.
        a_stderr: standard error of ``a`` (Jacobian of the projected residual).
        tau_stderr: standard error of ``tau`` (s), same way.
        delay_contrast: ``rss(d* +- 1)/rss(d*) - 1`` of the integer scan (global drift).
        excitation_snr: RMS of the fitted response orthogonal to the drift over the residual.
        steps_detected: step-like jumps in the model signal.
        n_samples: sensor samples fitted.
        drift_window: knot spacing (s) of the global drift.
        op_nodes: operating-point nodes in the drift model (0: global drift only).
        integer_fit: best integer-delay fit of the coarse scan.
        scan: coarse best ``a`` and RSS for every integer delay.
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
    op_nodes: int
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


# --------------------------------------------------------------------------- building blocks


def op_weights(speed: npt.ArrayLike, fuel_mass: npt.ArrayLike,
               speed_breakpoints: tuple[float, ...] = DEFAULT_SPEED_BREAKPOINTS,
               fuel_breakpoints: tuple[float, ...] = DEFAULT_FUEL_BREAKPOINTS) -> FloatArray:
    """``(n, ns*nf)`` bilinear weights of the drift map's nodes (speed-major; docs/drift-map.md),
    clamped at the grid's edges."""
    def axis(x: FloatArray, bp: tuple[float, ...]) -> tuple[Int64Array, FloatArray]:
        b = np.asarray(bp, dtype=np.float64)
        xc = np.clip(x, b[0], b[-1])
        i = np.clip(np.searchsorted(b, xc, side="right") - 1, 0, b.size - 2).astype(np.int64)
        return i, (xc - b[i]) / (b[i + 1] - b[i])

    sp = np.asarray(speed, dtype=np.float64).ravel()
    i, fs = axis(sp, speed_breakpoints)
    j, ff = axis(np.asarray(fuel_mass, dtype=np.float64).ravel(), fuel_breakpoints)
    nf = len(fuel_breakpoints)
    w = np.zeros((sp.size, len(speed_breakpoints) * nf))
    rows = np.arange(sp.size)
    for di, wi in ((0, 1.0 - fs), (1, fs)):
        for dj, wj in ((0, 1.0 - ff), (1, ff)):
            np.add.at(w, (rows, (i + di) * nf + j + dj), wi * wj)
    return w


def _held(v: FloatArray) -> FloatArray:
    """``v`` held forward over its NaNs (a leading gap takes the first value)."""
    fin = np.isfinite(v)
    idx = np.where(fin, np.arange(v.size), -1)
    np.maximum.accumulate(idx, out=idx)
    out: FloatArray = v[np.where(idx >= 0, idx, int(np.argmax(fin)))]
    return out


def _hat_basis(t: FloatArray, spacing: float) -> sparse.csr_matrix:
    """Piecewise-linear (hat) functions of time ``t`` (s) with knots every ``spacing``;
    they sum to one (constants are in the span); knots without data are dropped."""
    from scipy import sparse

    n_knots = max(2, math.ceil((t[-1] - t[0]) / spacing) + 1)
    pos = (t - t[0]) / spacing
    j = np.minimum(np.floor(pos).astype(np.int64), n_knots - 2)
    frac = pos - j
    rows = np.repeat(np.arange(t.size), 2)
    cols = np.stack((j, j + 1), axis=1).ravel()
    vals = np.stack((1.0 - frac, frac), axis=1).ravel()
    basis = sparse.csr_matrix((vals, (rows, cols)), shape=(t.size, n_knots))
    used = np.flatnonzero(np.asarray(abs(basis).sum(axis=0)).ravel() > 0)
    out: sparse.csr_matrix = basis[:, used].tocsr()
    return out


class _Projector:
    """Removal of the global drift (the hat-function span) at the fitted samples."""

    def __init__(self, t: FloatArray, spacing: float) -> None:
        from scipy.linalg import cho_factor

        self.basis = _hat_basis(t, spacing)
        self.basis_t = self.basis.T.tocsr()
        gram = (self.basis_t @ self.basis).toarray()
        gram[np.diag_indices_from(gram)] += 1e-12 * float(np.max(np.diag(gram)))
        self.chol = cho_factor(gram)
        self.size = int(self.basis.shape[1])

    def __call__(self, v: FloatArray) -> FloatArray:
        """``v - B (B^T B)^-1 B^T v`` along axis 0."""
        from scipy.linalg import cho_solve

        rhs = self.basis_t @ v
        if not np.isfinite(rhs).all():
            raise FloatingPointError("overflow encountered in the drift projection")
        out: FloatArray = v - self.basis @ cho_solve(self.chol, rhs)
        return out


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class _Problem:
    """The data of one fit: inputs on the grid and the samples fitted.

    ``inputs[:, 0]`` is the held model, ``inputs[:, 1:]`` the node weights (if any); a
    sample ``j`` lies in ``((k_j - 1)·P, k_j·P]`` at ``h_j = frac_j·P`` into it.
    """

    inputs: FloatArray
    k: Int64Array
    frac: FloatArray
    y: FloatArray
    proj: _Projector
    yp: FloatArray  # y with the global drift projected out
    ridge: float  # lambda of the node penalty (ppm^2 of residual per ppm^2 of node)
    d_max: int


def _grid_response(inputs: FloatArray, a: float, d: int, phi: float) -> FloatArray:
    """Sensor state ``x_k`` on the grid for delay ``(d + phi)`` steps (module docstring),
    one column per input; rows ``-1 .. n-1`` (row 0 is ``x_{-1}``, at steady state).

    Rows ``j`` of the padded input ``V`` are ``U_{j-d-1}`` (``U_0`` before the start).
    """
    from scipy.signal import lfilter, lfilter_zi

    n = inputs.shape[0]
    pad = np.repeat(inputs[:1], d + 1, axis=0)
    v = np.concatenate((pad, inputs), axis=0)[: n + 1]
    if a <= 0.0:  # no lag: the state is the input of the interval's end
        return v
    b0 = 1.0 - a ** (1.0 - phi)
    b1 = a ** (1.0 - phi) * (1.0 - a ** phi)
    zi = lfilter_zi([b0, b1], [1.0, -a])[:, None] * v[:1]
    out: FloatArray = lfilter([b0, b1], [1.0, -a], v, axis=0, zi=zi)[0]
    return out


def _at_samples(prob: _Problem, a: float, tau_steps: float, cols: slice) -> FloatArray:
    """Sensor response of the inputs ``cols`` at every sample's own time (eq. 2 exact)."""
    d = math.floor(tau_steps)
    phi = tau_steps - d
    inp = prob.inputs[:, cols]
    s = _grid_response(inp, a, d, phi)  # s[k] = x_{k-1}
    pad = np.concatenate((np.repeat(inp[:1], d + 1, axis=0), inp), axis=0)
    k = prob.k
    e1 = (a ** np.minimum(prob.frac, phi))[:, None]
    e2 = (a ** np.maximum(prob.frac - phi, 0.0))[:, None]
    out: FloatArray = e2 * (e1 * s[k] + (1.0 - e1) * pad[k]) + (1.0 - e2) * pad[k + 1]
    return out


def _residual(prob: _Problem, theta: FloatArray) -> FloatArray:
    """Projected residual at ``(a, tau_steps) = theta``, the node coefficients solved in
    closed form (ridge); the ridge rows ``sqrt(lambda)·g`` appended (so ``|r|^2`` is the
    penalised RSS)."""
    a, tau_steps = float(theta[0]), float(theta[1])
    x = _at_samples(prob, a, tau_steps, slice(None))
    xp = prob.proj(x)
    r = prob.yp - xp[:, 0]
    if x.shape[1] == 1:
        return r
    w = xp[:, 1:]
    gram = w.T @ w
    gram[np.diag_indices_from(gram)] += prob.ridge
    g = np.linalg.solve(gram, w.T @ r)
    out: FloatArray = np.concatenate((r - w @ g, math.sqrt(prob.ridge) * g))
    return out


# --------------------------------------------------------------------------- preparation


def _sample_grid(times: FloatArray, sample_period: float, n: int) -> tuple[Int64Array,
                                                                            FloatArray]:
    """Grid interval ``k`` (``t`` in ``((k-1)·P, k·P]``) and ``h/P`` of each sample time."""
    pos = times / sample_period
    k = np.ceil(pos - 1e-9).astype(np.int64)  # a stamp on a grid time belongs to its step
    frac = np.clip(pos - (k - 1), 0.0, 1.0)
    return k, frac


def _check(model: npt.ArrayLike, sensor: npt.ArrayLike, sensor_times: npt.ArrayLike | None,
           sample_period: float, max_delay: float, drift_window: float) -> tuple[
               FloatArray, FloatArray, FloatArray]:
    """Arrays of the fit: the model on the grid, the sensor values and their times (s)."""
    m = np.asarray(model, dtype=np.float64).ravel()
    y = np.asarray(sensor, dtype=np.float64).ravel()
    for name, v in (("sample_period", sample_period), ("drift_window", drift_window)):
        if not (0.0 < v < math.inf):
            raise InputError(f"{name} must be in (0, inf) s, got {v!r}")
    if not (0.0 <= max_delay < math.inf):
        raise InputError(f"max_delay must be in [0, inf) s, got {max_delay!r}")
    if not np.isfinite(m).any():
        raise InputError("no valid model samples")
    if sensor_times is None:
        if m.shape != y.shape:
            raise InputError(f"model and sensor differ in length ({m.size} vs {y.size})")
        t = np.arange(m.size) * float(sample_period)
    else:
        t = np.asarray(sensor_times, dtype=np.float64).ravel()
        if t.shape != y.shape:
            raise InputError(f"sensor values and times differ in length ({y.size} vs {t.size})")
        if np.any(np.diff(t) < 0.0):
            raise InputError("sensor sample times go backwards")
    keep = np.isfinite(y) & np.isfinite(t)
    return m, y[keep], t[keep]


def _prepare(m: FloatArray, y: FloatArray, t: FloatArray, op: FloatArray | None,
             sample_period: float, max_delay: float, drift_window: float,
             op_ridge: float) -> _Problem:
    """Hold the model over gaps and choose the samples: those whose delayed inputs (up to
    ``d_max + 1`` steps back) are all real model values."""
    n = m.size
    fin_m = np.isfinite(m)
    d_max = min(max(0, n // 4), tau_to_steps(min(max_delay, n * sample_period), sample_period))
    k, frac = _sample_grid(t, sample_period, n)
    ok = (k >= d_max + 1) & (k <= n - 1)
    if not fin_m.all():
        miss = np.convolve(~fin_m, np.ones(d_max + 2), mode="full")[:n] > 0
        ok[ok] &= ~miss[k[ok]]
    inputs = _held(m)[:, None] - _held(m)[0]
    if op is not None:
        inputs = np.concatenate((inputs, op), axis=1)
    proj = _Projector(t[ok], drift_window) if ok.sum() >= 2 else None
    n_lin = 0 if proj is None else proj.size
    if proj is None or ok.sum() < max(30, 3 * n_lin):
        raise InputError(f"too few usable sensor samples ({int(ok.sum())}) for the fit: "
                         "record a longer test")
    if int(ok.sum()) * (d_max + 2) > MAX_FIT_ELEMENTS:
        raise InputError(
            f"the fit of {int(ok.sum())} samples over {d_max + 1} delays needs "
            f"{int(ok.sum()) * (d_max + 2):.3g} work values, more than {MAX_FIT_ELEMENTS:.0e}: "
            "fit a shorter recording or a smaller max_delay")
    yp = proj(y[ok])
    return _Problem(inputs, k[ok], frac[ok], y[ok], proj, yp, op_ridge * float(ok.sum()), d_max)


# --------------------------------------------------------------------------- the fit


def _a_grid() -> FloatArray:
    """Poles on a log grid of the lag's time constant (0.2 .. 1000 steps), plus ``a = 0``."""
    tc = np.logspace(math.log10(0.2), math.log10(1000.0), 48)
    return np.concatenate(([0.0], np.exp(-1.0 / tc)))


def _integer_scan(prob: _Problem) -> list[DelayFit]:
    """Best pole on the coarse grid for every integer delay ``0 .. d_max`` (global drift only):
    the delays are shifts of one undelayed response, so each pole costs one filter."""
    grid = _a_grid()
    mcol = prob.inputs[:, :1]
    idx = prob.k[:, None] - np.arange(prob.d_max + 1)[None, :]  # k - d (>= 1)
    e2 = grid[None, :] ** prob.frac[:, None]
    table = np.empty((grid.size, prob.d_max + 1))
    for i, a in enumerate(grid):
        s = _grid_response(mcol, float(a), 0, 0.0)[:, 0]  # s[j] = x_{j-1}
        x = e2[:, i:i + 1] * s[idx] + (1.0 - e2[:, i:i + 1]) * mcol[idx, 0]
        r = prob.yp[:, None] - prob.proj(x)
        table[i] = np.einsum("ij,ij->j", r, r)
    best = np.argmin(table, axis=0)
    return [DelayFit(d, float(grid[best[d]]), float(table[best[d], d]))
            for d in range(prob.d_max + 1)]


def _jacobian(prob: _Problem, theta: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Central-difference Jacobian of :func:`_residual` (absolute steps, kept in bounds)."""
    steps = np.array([1e-5 * max(1e-3, 1.0 - float(theta[0])), 1e-3])
    cols = []
    for i in range(theta.size):
        up, dn = theta.copy(), theta.copy()
        up[i] = min(hi[i], theta[i] + steps[i])
        dn[i] = max(lo[i], theta[i] - steps[i])
        cols.append((_residual(prob, up) - _residual(prob, dn)) / (up[i] - dn[i]))
    return np.stack(cols, axis=1)


def _refine(prob: _Problem, starts: list[tuple[float, float]],
            fixed_delay: float | None) -> tuple[float, float, float]:
    """Trust-region least squares from each start; the best ``(a, tau_steps, cost)``.

    ``fixed_delay``: fit ``a`` only, at that delay (steps).
    """
    from scipy.optimize import least_squares

    lo = np.array([0.0, 0.0])
    hi = np.array([A_MAX, float(prob.d_max)])
    best = (math.nan, math.nan, math.inf)
    for a0, d0 in starts:
        if fixed_delay is None:
            x0 = np.clip(np.array([a0, d0]), lo, hi)
            res = least_squares(lambda th: _residual(prob, th), x0,
                                jac=lambda th: _jacobian(prob, th, lo, hi), bounds=(lo, hi),
                                x_scale=np.array([0.01, 0.1]), method="trf")
            a, tau_s = float(res.x[0]), float(res.x[1])
        else:
            res = least_squares(
                lambda th: _residual(prob, np.array([th[0], fixed_delay])), [min(a0, A_MAX)],
                bounds=([0.0], [A_MAX]), x_scale=[0.01], method="trf")
            a, tau_s = float(res.x[0]), fixed_delay
        cost = float(np.sum(_residual(prob, np.array([a, tau_s])) ** 2))
        if cost < best[2]:
            best = (a, tau_s, cost)
    return best


def _stderr(jac: FloatArray, resid: FloatArray, sigma: float, a: float) -> FloatArray:
    """Standard errors of ``(a, tau_steps)``: the larger of the white Gauss-Newton value
    ``sigma sqrt(diag (J^T J)^-1)`` and a Newey-West (Bartlett) sandwich over a few lag time
    constants (the residual is coloured by model error and drift misfit)."""
    try:
        inv = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full(jac.shape[1], math.inf)
    white = sigma * np.sqrt(np.maximum(np.diag(inv), 0.0))
    g = jac * resid[:, None]
    lags = 5 if a <= 0.0 else max(5, min(200, math.ceil(-3.0 / math.log(a))))
    lags = min(lags, g.shape[0] - 1)
    meat = g.T @ g
    for lag in range(1, lags + 1):
        c = g[lag:].T @ g[:-lag]
        meat += (1.0 - lag / (lags + 1)) * (c + c.T)
    robust = np.sqrt(np.maximum(np.diag(inv @ meat @ inv), 0.0))
    out: FloatArray = np.maximum(white, robust)
    return out


@dataclass(frozen=True)
class _Quality:
    a_stderr: float
    tau_steps_stderr: float
    residual_rms: float
    excitation_rms: float
    excitation_snr: float
    r2: float


def _quality(prob: _Problem, a: float, tau_steps: float) -> _Quality:
    """Standard errors (Jacobian of the projected residual at the optimum), residual RMS,
    excitation and R2 of the fit (R2 of the variation the global drift leaves)."""
    theta = np.array([a, tau_steps])
    ns = prob.y.size
    full = _residual(prob, theta)
    resid = full[:ns]
    rss = float(resid @ resid)
    n_nodes = prob.inputs.shape[1] - 1
    sigma = math.sqrt(rss / max(1, ns - prob.proj.size - n_nodes - 2))
    jac = _jacobian(prob, theta, np.array([0.0, 0.0]), np.array([A_MAX, float(prob.d_max)]))
    se = _stderr(jac[:ns], resid, sigma, a)
    resp = prob.yp - resid
    exc = float(np.sqrt(resp @ resp / ns))
    res_rms = math.sqrt(rss / ns)
    tss = float(prob.yp @ prob.yp)
    return _Quality(float(se[0]), float(se[1]), res_rms, exc,
                    exc / res_rms if res_rms > 0 else math.inf,
                    1.0 - rss / tss if tss > 0 else 0.0)


def _require_identified(a: float, q: _Quality, tau: float, steps: int) -> None:
    """Refuse a fit that leaves ``a`` undetermined or does not explain the sensor (today's
    thresholds; a NaN statistic refuses too)."""
    if not (q.excitation_snr >= MIN_EXCITATION_SNR and q.a_stderr <= MAX_A_STDERR):
        what = "no steps in the model" if steps == 0 else f"only {steps} step(s) in the model"
        raise NoExcitationError(
            f"not enough excitation to identify a and tau ({what}): the sensor's response to "
            f"the model's steps is {q.excitation_rms:.3g} ppm RMS against "
            f"{q.residual_rms:.3g} ppm residual (needs {MIN_EXCITATION_SNR:g}x), a = "
            f"{a:.3f} +- {q.a_stderr:.3g}")
    if not (q.r2 >= MIN_R2 and a <= MAX_A_FIT and math.isfinite(tau)):
        raise IdentificationError(
            "the sensor does not follow the model as a first-order lag plus delay "
            f"(best fit a = {a:.4f}, tau = {tau:.3g} s explains R2 = {q.r2:.2f} of the "
            f"non-drift variation; needs {MIN_R2:g} and a <= {MAX_A_FIT:g}): check the "
            "topics, max delay and drift window")


def _op_inputs(speed: npt.ArrayLike | None, fuel_mass: npt.ArrayLike | None, n: int,
               speed_breakpoints: tuple[float, ...],
               fuel_breakpoints: tuple[float, ...]) -> FloatArray | None:
    """Node weights at each grid step (operating point held over gaps), or None."""
    if speed is None or fuel_mass is None:
        return None
    sp = np.asarray(speed, dtype=np.float64).ravel()
    fu = np.asarray(fuel_mass, dtype=np.float64).ravel()
    if sp.size != n or fu.size != n:
        raise InputError(f"speed and fuel mass must have the model's length {n} "
                         f"(got {sp.size}, {fu.size})")
    if not (np.isfinite(sp).any() and np.isfinite(fu).any()):
        return None
    w = op_weights(_held(sp), _held(fu), speed_breakpoints, fuel_breakpoints)
    # Nodes the engine never comes near carry no information (the ridge holds them at 0):
    # dropping their columns is the same fit, cheaper.
    out: FloatArray = w[:, np.max(w, axis=0) > 0.0]
    return out


def _delay_contrast(scan: list[DelayFit], best: DelayFit) -> float:
    nb = [s.rss for s in scan if abs(s.delay_steps - best.delay_steps) == 1]
    return min(nb) / best.rss - 1.0 if nb and best.rss > 0 else math.inf


def _require_excitation(prob: _Problem, m: FloatArray, drift_window: float) -> None:
    """Refuse a model without excursions faster than the drift window (nothing to fit)."""
    rows = prob.inputs[prob.k, 0]
    exc = prob.proj(rows)
    rms = math.sqrt(float(exc @ exc) / exc.size)  # overflows (refused) for absurd values
    # Excursions at the rounding level of the values fitted are none.
    if rms <= 1e-9 * (1.0 + float(np.max(np.abs(rows + _held(m)[0])))):
        raise NoExcitationError("the model signal has no excursions faster than the drift "
                                f"window ({drift_window:g} s): no steps to identify a and tau")


def _out_of_range(m: FloatArray, y: FloatArray) -> Callable[[str], IdentificationError]:
    """The refusal of data beyond the fit's floating-point range (as today's identify)."""
    def refusal(what: str) -> IdentificationError:
        big = max(float(np.max(np.abs(v[np.isfinite(v)]), initial=0.0)) for v in (m, y))
        return IdentificationError(
            f"the data exceed the floating-point range of the least-squares fit ({what}; "
            f"values up to {big:.3g} ppm): no NOx recording holds such values, check the bag")

    return refusal


def _fit(prob: _Problem, subsample: bool) -> tuple[list[DelayFit], DelayFit, float, float]:
    """Coarse integer scan, then the local refine of ``(a, tau)`` (continuous delay) or of
    ``a`` at the best whole delay and its neighbours; the scan, its best, ``a``, delay in
    steps."""
    scan = _integer_scan(prob)
    int_best = min(scan, key=lambda s: s.rss)
    d0 = float(int_best.delay_steps)
    if subsample:
        starts = [(int_best.a, d0), (int_best.a, d0 + 0.5), (int_best.a, max(0.0, d0 - 0.5))]
        a, tau_steps, _ = _refine(prob, starts, None)
    else:
        cands = [s for s in scan if abs(s.delay_steps - int_best.delay_steps) <= 1]
        fits = [_refine(prob, [(s.a, float(s.delay_steps))], float(s.delay_steps))
                for s in cands]
        a, tau_steps, _ = min(fits, key=lambda f: f[2])
    return scan, int_best, a, tau_steps


def identify_arrays(
    model: npt.ArrayLike,
    sensor: npt.ArrayLike,
    sample_period: float,
    *,
    sensor_times: npt.ArrayLike | None = None,
    speed: npt.ArrayLike | None = None,
    fuel_mass: npt.ArrayLike | None = None,
    max_delay: float = 5.0,
    drift_window: float = 20.0,
    subsample: bool = True,
    speed_breakpoints: tuple[float, ...] = DEFAULT_SPEED_BREAKPOINTS,
    fuel_breakpoints: tuple[float, ...] = DEFAULT_FUEL_BREAKPOINTS,
    op_ridge: float = OP_RIDGE,
) -> Identification:
    """Fit ``a`` and ``tau`` of the sensor model (eq. 1-2) at every sample's own time
    (docs/mathematics.md), with a drift that may depend on the operating point (docs/drift-map.md).

    Args:
        model: model value at each step ``k`` (time ``k·sample_period``; NaN = no value, held
            over short gaps).
        sensor: sensor values: at each step (NaN = no sample) when ``sensor_times`` is None,
            else one per entry of ``sensor_times``.
        sample_period: step period (s) the pole ``a`` refers to.
        sensor_times: each sample's own time (s, on the model's time axis: ``model[k]`` is at
            ``k·sample_period``), non-decreasing. None: the sensor is on the grid.
        speed, fuel_mass: operating point at each step (rpm, mg/stroke); both given: the
            drift has an operating-point term on the map's nodes.
        max_delay: largest delay searched (s).
        drift_window: knot spacing (s) of the global drift.
        subsample: fit a continuous delay (else whole steps).
        speed_breakpoints, fuel_breakpoints: the map's grid (``drift_map.*`` parameters).
        op_ridge: ridge on the nodes per sample (ppm^2 per ppm^2).

    Raises:
        NoExcitationError: nothing to fit (no excursions), or ``a`` left undetermined.
        IdentificationError: the fit does not explain the sensor.
        InputError: bad arguments, too little data.
    """
    m, y, t = _check(model, sensor, sensor_times, sample_period, max_delay, drift_window)
    op = _op_inputs(speed, fuel_mass, m.size, speed_breakpoints, fuel_breakpoints)
    with overflow_refused(_out_of_range(m, y)):
        prob = _prepare(m, y, t, op, sample_period, max_delay, drift_window, op_ridge)
        _require_excitation(prob, m, drift_window)
        scan, int_best, a, tau_steps = _fit(prob, subsample)
        q = _quality(prob, a, tau_steps)
    tau = tau_steps * sample_period
    steps = count_steps(_held(m))
    _require_identified(a, q, tau, steps)
    return Identification(
        a=a, tau=tau, delay_steps=tau_to_steps(tau, sample_period),
        sample_period=float(sample_period), r2=q.r2, residual_rms=q.residual_rms,
        a_stderr=q.a_stderr,
        tau_stderr=q.tau_steps_stderr * sample_period if subsample else math.nan,
        delay_contrast=_delay_contrast(scan, int_best), excitation_snr=q.excitation_snr,
        steps_detected=steps, n_samples=int(prob.y.size), drift_window=float(drift_window),
        op_nodes=0 if op is None else int(op.shape[1]), integer_fit=int_best, scan=tuple(scan))


def identify_samples(data: SampleData, params: Params, *, max_delay: float,
                     drift_window: float = 20.0, subsample: bool = True) -> Identification:
    """:func:`identify_arrays` on a recording read by :func:`~drift_observer.tools.grid.
    load_samples`: every sensor sample at its own time, with the operating-point drift term
    on the ``drift_map.*`` breakpoints of ``params`` whenever the recording holds both engine
    topics (``data.speed`` and ``data.fuel``)."""
    grid = data.grid
    return identify_arrays(
        grid.model, data.samples.values, grid.sample_period, sensor_times=data.sample_times,
        speed=data.speed, fuel_mass=data.fuel, max_delay=max_delay, drift_window=drift_window,
        subsample=subsample, speed_breakpoints=params.drift_map_speed_breakpoints,
        fuel_breakpoints=params.drift_map_fuel_breakpoints)
