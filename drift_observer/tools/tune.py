"""``drift-observer tune``: choose the noise ratio ``rho = sigma_w^2 / sigma_v^2`` from data.

Innovation likelihood (no truth needed), on the per-sample filter replay and the node run
(mathematics.md, :mod:`~drift_observer.tools.tune_filter`): every sensor sample updates the state
once, at its own time, with the exact time-varying gain of the 2x2 Riccati recursion. Under
the model (eq. 1-4) its innovations ``e_j = y_j - x_f^-(t_j)`` are independent with variance
``S_j sigma_v^2`` (``S_j = P22^- + 1``, ``P`` in units of ``sigma_v^2``; on a sensor sampled on
the grid ``S = 1/(1 - k2)``, the steady-state variance of
:func:`~drift_observer.core.estimator.innovation_variance`). The Gaussian log-likelihood of
``n`` innovations is

    l(rho, sigma_v^2) = -1/2 sum(ln(2 pi S_j sigma_v^2) + e_j^2 / (S_j sigma_v^2)).

``sigma_v^2`` is profiled out in closed form, ``sigma_v^2 = mean(e_j^2 / S_j)``, leaving
``l(rho) = -n/2 (ln(2 pi sigma_v^2) + 1) - 1/2 sum(ln S_j)``: the maximum-likelihood ``rho`` is
the one whose filter predicts the sensor best (the prediction-error method). A 1 Hz or
jittered sensor is scored as the filter uses it: each sample once (not held over ten steps),
the lag and the drift's random walk exact over the time since the previous event.

``l`` is evaluated on a log grid of ``rho`` and refined by Brent's method around the best
grid point. The flatness of the optimum is the ``rho`` interval where ``l`` stays within one
unit of its maximum (a likelihood-ratio interval: ``2 * 1 = 2`` on ``chi2_1``, about 84%).

Sub-sample delay: the node must round ``tau`` to whole steps, and a half-step mismatch makes
innovations correlated with the model's slope, which a larger ``rho`` partly absorbs (on the
synthetic EUDC bags this alone inflates the choice 2-5x). So the likelihood's filter uses the
continuous delay ``tau / sample_period`` that identify fits (the held model delayed by it,
exactly; eq. 5 unchanged, only its input); ``--integer-delay`` turns that off.

Truth (when the bag has ``nox/truth``): the truth-optimal ``rho`` minimises the RMS error of
the aligned estimate of eq. (26), ``m_{k-d} + theta_k`` against the truth at step ``k - d``
(the node's per-sample filter, whole-step delay ``d``, θ̂ after every sample stamped ``<= t_k``);
its flatness is the interval within 5% of the minimum RMSE.

Start-up: both criteria start the filter from an initial drift estimated from the first
10 s of sensor data (median of sensor minus the lagged, delayed model), and skip ``d + 1``
steps plus 5 lag time constants after the first sensor sample, so a wrong initial drift (or a
sensor warm-up) does not favour a large ``rho``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ..core._iir import lfilter
from ..core.estimator import validate_a
from ..core.params import NOISE_RATIO_MAX, NOISE_RATIO_MIN, Params
from ..core.units import NS_PER_S, FloatArray
from ..errors import CliError, InputError
from ..io.params_file import param_values, value_error, with_fit
from .grid import SampleData, load_samples
from .identify_fit import identify_samples
from .inputs import add_input_arguments, input_bag
from .model_error import ModelErrorFit, colour_lines, fit_model_error
from .numerics import overflow_refused
from .options import add_topic_arguments
from .param_options import reporting_retired
from .report import add_report_arguments, check_report_output, emit_report
from .tune_filter import SampleInputs, event_walk, run_filter

__all__ = [
    "CurvePoint",
    "TuneResult",
    "TuningError",
    "add_arguments",
    "format_report",
    "run",
    "tune_arrays",
]

#: Default search range of rho (log10) and grid density.
LOG10_RHO_RANGE = (-9.0, 2.0)
POINTS_PER_DECADE = 4
#: Flatness thresholds: log-likelihood units, relative RMSE.
LOGLIK_DROP = 1.0
RMSE_RISE = 0.05
#: Innovations at or below this fraction of the data's largest value are rounding, not
#: sensor noise (see _require_identifiable).
ROUNDING_FLOOR = 1e-9
#: Widest searchable range of log10(rho): the domain of the noise_ratio parameter
#: (core/params.py: below 1e-12 the closed loop is no longer stable in double precision for
#: every allowed a, above 1e12 its covariance nears overflow), so a tuned value is always
#: one the node and replay accept.
LOG10_RHO_LIMITS = (math.log10(NOISE_RATIO_MIN), math.log10(NOISE_RATIO_MAX))


class TuningError(InputError):
    """``noise_ratio`` cannot be determined from these data."""


@dataclass(frozen=True)
class CurvePoint:
    """One evaluated ``rho``: profiled log-likelihood, ML ``sigma_v^2``, truth RMSE or None."""

    noise_ratio: float
    loglik: float
    sigma_v2: float
    rmse: float | None


@dataclass(frozen=True)
class TuneResult:
    """Result of :func:`tune_arrays`.

    Attributes:
        noise_ratio: the choice: the maximum-likelihood ``rho``, or where the model error is
            coloured, the ratio of least estimate error under it (:mod:`.model_error`).
        a, delay_steps, sample_period: the sensor model used.
        sigma_v2: ML sensor noise variance at ``noise_ratio`` (ppm^2).
        sigma_w2: implied drift random-walk variance per step, ``rho sigma_v^2`` (ppm^2).
        loglik: maximum profiled log-likelihood.
        flat_range: ``rho`` interval with log-likelihood within 1 unit of the maximum.
        at_bound: the optimum lies at the edge of the searched range.
        truth_optimal: ``rho`` minimising the aligned-estimate RMSE vs truth (None without).
        truth_rmse_min: that minimum RMSE (ppm).
        rmse_at_choice: RMSE of the likelihood choice vs truth (ppm).
        truth_flat_range: ``rho`` interval with RMSE within 5% of the minimum.
        n_innovations: innovations in the likelihood; initial_drift: the start value used.
        likelihood_delay: the (sub-sample) delay in steps the likelihood's filter used.
        curve: every evaluated point, ascending in ``rho``.
        likelihood_noise_ratio: the maximum-likelihood ``rho`` of the two-term model.
        model_error: the fit of a coloured model error (None: not fitted).
    """

    noise_ratio: float
    a: float
    delay_steps: int
    sample_period: float
    sigma_v2: float
    sigma_w2: float
    loglik: float
    flat_range: tuple[float, float]
    at_bound: bool
    truth_optimal: float | None
    truth_rmse_min: float | None
    rmse_at_choice: float | None
    truth_flat_range: tuple[float, float] | None
    n_innovations: int
    burn_in_steps: int
    likelihood_delay: float
    initial_drift: float
    curve: tuple[CurvePoint, ...] = field(repr=False)
    likelihood_noise_ratio: float = math.nan
    model_error: ModelErrorFit | None = None

    @property
    def ratio_to_truth_optimal(self) -> float | None:
        """``noise_ratio / truth_optimal`` (None without truth)."""
        if self.truth_optimal is None:
            return None
        return self.noise_ratio / self.truth_optimal

    def as_dict(self, with_curve: bool = True) -> dict[str, Any]:
        """JSON-ready dict."""
        out = asdict(self)
        out["ratio_to_truth_optimal"] = self.ratio_to_truth_optimal
        out["model_error"] = None if self.model_error is None else self.model_error.as_dict()
        if with_curve:
            out["curve"] = [asdict(c) for c in self.curve]
        else:
            out.pop("curve")
        return out


class _NoiseRatioCurve:
    """The curve over ``rho``: calling it runs the per-sample filter for one ``rho`` and
    scores it (each point computed once; ``points`` holds every one evaluated).

    The likelihood uses the filter with the delay ``lik_delay`` (steps, possibly fractional:
    :mod:`~drift_observer.tools.tune_filter`); the truth RMSE uses the node's filter, the
    integer delay ``d``. Both are the per-sample filter of docs/mathematics.md.
    """

    def __init__(self, inp: SampleInputs, raw_model: FloatArray, truth: FloatArray | None,
                 a: float, d: int, lik_delay: float, theta0: float, burn_in: int) -> None:
        self.inp, self.model, self.truth = inp, raw_model, truth
        self.a, self.d, self.lik_delay, self.theta0 = a, d, lik_delay, theta0
        self.burn_in = burn_in
        self.same = lik_delay == float(d)
        #: The filter's events with the likelihood's delay and (truth RMSE) the node's.
        self.walk = event_walk(inp, lik_delay)
        self._node_walk = self.walk if self.same else None
        n = raw_model.size
        fin = np.isfinite(raw_model)
        # A sample counts when its step has a model value (the node runs it) and its
        # inputs are real model values, not held over a gap.
        lo = math.floor(lik_delay + 1e-9)
        k = inp.step
        valid = (k >= burn_in) & fin[k] & fin[np.maximum(k - lo, 0)]
        if lik_delay - lo > 1e-6:
            valid &= fin[np.maximum(k - lo - 1, 0)]
        self.valid = valid
        self.n_innov = int(np.count_nonzero(self.valid))
        self.points: dict[float, CurvePoint] = {}
        #: mean square innovation at each rho evaluated (not floored, unlike the likelihood's)
        self.innovation_ms: dict[float, float] = {}
        self.truth_rows: npt.NDArray[np.intp] | None = None
        if truth is not None:
            k = np.arange(n)
            ok = (k >= burn_in + d) & fin
            ok[d:] &= np.isfinite(truth[: n - d]) & fin[: n - d]
            ok[:d] = False
            self.truth_rows = np.flatnonzero(ok)

    def __call__(self, rho: float) -> CurvePoint:
        hit = self.points.get(rho)
        if hit is not None:
            return hit
        run = run_filter(self.inp, self.a, rho, self.lik_delay, self.theta0, self.walk)
        e = run.innovation[self.valid]
        s = run.variance[self.valid]
        ms = float(e @ e) / max(1, e.size)
        self.innovation_ms[rho] = ms
        # sigma_v^2 profiled out: its ML value is mean(e^2 / S) (S in units of sigma_v^2).
        sigma_v2 = max(float(np.sum(e * e / s)) / max(1, e.size), 1e-300)
        loglik = -0.5 * (e.size * (math.log(2.0 * math.pi * sigma_v2) + 1.0)
                         + float(np.sum(np.log(s))))
        rmse = None
        if self.truth is not None and self.truth_rows is not None and self.truth_rows.size:
            if self._node_walk is None:
                self._node_walk = event_walk(self.inp, float(self.d))
            theta = run.theta if self.same else run_filter(
                self.inp, self.a, rho, float(self.d), self.theta0, self._node_walk).theta
            r = self.truth_rows
            err = self.model[r - self.d] + theta[r] - self.truth[r - self.d]  # eq. (26)
            rmse = float(np.sqrt(np.mean(err * err)))
        pt = CurvePoint(rho, loglik, sigma_v2, rmse)
        self.points[rho] = pt
        return pt

    def sorted_points(self) -> tuple[CurvePoint, ...]:
        """Every point evaluated, ascending in ``rho``."""
        return tuple(sorted(self.points.values(), key=lambda p: p.noise_ratio))


def _held(v: FloatArray) -> FloatArray:
    """``v`` held forward over its NaNs (a leading gap takes the first value)."""
    fin = np.isfinite(v)
    if not fin.any():
        raise InputError("no valid model samples")
    idx = np.where(fin, np.arange(v.size), -1)
    np.maximum.accumulate(idx, out=idx)
    out: FloatArray = v[np.where(idx >= 0, idx, int(np.argmax(fin)))]
    return out


def _initial_drift(mf: FloatArray, inp: SampleInputs, a: float, d: int, window: int) -> float:
    """Median of ``y - lag(m_{k-d})`` (eq. 1-2 without drift, at each sample's step) over the
    first ``window`` steps from the first sensor sample on: the drift when the filter first
    sees the sensor."""
    u = np.concatenate((np.full(d, mf[0]), mf))[: mf.size]
    x = lfilter([1.0 - a], [1.0, -a], u - u[0]) + u[0]
    if inp.values.size == 0:
        raise InputError("no valid sensor samples")
    first = inp.step < inp.step[0] + window
    return float(np.median(inp.values[first] - x[inp.step[first]]))


def _interval(xs: FloatArray, ok: npt.NDArray[np.bool_], i_best: int,
              values: FloatArray, level: float, above: bool) -> tuple[float, float]:
    """Contiguous ``x`` interval around ``i_best`` where ``ok``; ends interpolated in log x."""
    lo = i_best
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = i_best
    while hi < xs.size - 1 and ok[hi + 1]:
        hi += 1
    lx = np.log(xs)

    def cross(i_in: int, i_out: int) -> float:
        v_in, v_out = values[i_in], values[i_out]
        if not math.isfinite(v_out) or v_in == v_out:
            return float(xs[i_in])
        t = (level - v_in) / (v_out - v_in)
        return float(math.exp(lx[i_in] + t * (lx[i_out] - lx[i_in])))

    left = cross(lo, lo - 1) if lo > 0 else float(xs[0])
    right = cross(hi, hi + 1) if hi < xs.size - 1 else float(xs[-1])
    return left, right


def _optimise(ev: _NoiseRatioCurve, grid: FloatArray, score: Any) -> float:
    """Minimise ``score(point)`` over the grid, then Brent in log rho between neighbours."""
    vals = np.array([score(ev(float(r))) for r in grid])
    i = int(np.argmin(vals))
    if i in (0, grid.size - 1):
        return float(grid[i])
    lo, hi = math.log(grid[i - 1]), math.log(grid[i + 1])
    from scipy.optimize import minimize_scalar  # here, not at start-up (cli.py)

    res = minimize_scalar(lambda x: score(ev(math.exp(x))), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-3})
    best = math.exp(float(res.x))
    return best if score(ev(best)) <= vals[i] else float(grid[i])


def _check_inputs(model: npt.ArrayLike, sensor: npt.ArrayLike, truth: npt.ArrayLike | None,
                  delay_steps: int) -> tuple[int, FloatArray, FloatArray, FloatArray | None]:
    d = int(delay_steps)
    if d < 0:
        raise InputError(f"delay_steps must be >= 0, got {delay_steps!r}")
    m = np.asarray(model, dtype=np.float64).ravel()
    y = np.asarray(sensor, dtype=np.float64).ravel()
    tr = None
    if truth is not None:
        tr = np.asarray(truth, dtype=np.float64).ravel()
        if tr.shape != m.shape:
            raise InputError(f"truth must have the model's length {m.size}, got {tr.size}")
        if not np.isfinite(tr).any():
            tr = None
    return d, m, y, tr


def _samples(m: FloatArray, y: FloatArray, times: npt.ArrayLike | None,
             sample_period: float) -> SampleInputs:
    """The sensor samples of the filter: one per finite ``y`` at its grid time (``times``
    None: ``y`` on the grid) or at its own time (s; ``m[k]`` at ``k·sample_period``), each
    in the step whose interval ``((k-1)·P, k·P]`` holds it (those outside the model's steps
    are left out)."""
    if not (0.0 < sample_period < math.inf):
        raise InputError(f"sample_period must be in (0, inf) s, got {sample_period!r}")
    p = max(1, round(sample_period * NS_PER_S))
    if times is None:
        if m.shape != y.shape:
            raise InputError(f"model and sensor differ in length ({m.size} vs {y.size})")
        step = np.flatnonzero(np.isfinite(y)).astype(np.int64)
        t_ns, values = step * p, y[step]
    else:
        t = np.asarray(times, dtype=np.float64).ravel()
        if t.shape != y.shape:
            raise InputError(f"sensor values and times differ in length ({y.size} vs {t.size})")
        keep = np.isfinite(y) & np.isfinite(t)
        if np.any(np.diff(t[keep]) < 0.0):
            raise InputError("sensor sample times go backwards")
        t_ns = np.round(t[keep] * NS_PER_S).astype(np.int64)
        values = y[keep]
        step = -(-t_ns // p)  # t in ((k-1) P, k P]
        inside = (step >= 0) & (step < m.size)
        step, t_ns, values = step[inside], t_ns[inside], values[inside]
    return SampleInputs(_held(m), step, t_ns, values, p)


def _rho_grid(log10_range: tuple[float, float], points_per_decade: int) -> FloatArray:
    """The log grid of ``rho`` searched, within :data:`LOG10_RHO_LIMITS`."""
    lo10, hi10 = log10_range
    lim_lo, lim_hi = LOG10_RHO_LIMITS
    if not (lim_lo <= lo10 < hi10 <= lim_hi) or not (1 <= points_per_decade <= 1000):
        raise InputError(
            f"the search range of log10(noise_ratio) must lie within [{lim_lo:g}, {lim_hi:g}] "
            f"with LO below HI and 1..1000 points per decade, got {log10_range!r} / "
            f"{points_per_decade!r}"
        )
    n_pts = max(2, round((hi10 - lo10) * points_per_decade) + 1)
    grid: FloatArray = np.logspace(lo10, hi10, n_pts)
    return grid


def _curve(m: FloatArray, inp: SampleInputs, tr: FloatArray | None, a: float, d: int,
           sample_period: float, delay: float | None) -> _NoiseRatioCurve:
    """The likelihood's filter set up: burn-in, initial drift, delay."""
    settle = 0 if a <= 0.0 else math.ceil(-5.0 / math.log(a))
    first_y = int(inp.step[0]) if inp.step.size else 0
    burn_in = first_y + d + 1 + settle  # from the first sensor sample the filter sees
    window = max(d + 1 + settle + 10, round(10.0 / sample_period))
    theta0 = _initial_drift(inp.model, inp, a, d, window)
    lik_delay = float(d) if delay is None else float(delay)
    if not (0.0 <= lik_delay < math.inf):
        raise InputError(f"delay must be in [0, inf) steps, got {delay!r}")
    curve = _NoiseRatioCurve(inp, m, tr, a, d, lik_delay, theta0, burn_in)
    if curve.n_innov < 50:
        raise InputError(
            f"too few sensor samples ({curve.n_innov}) after the start-up to tune noise_ratio"
        )
    return curve


def _require_identifiable(curve: _NoiseRatioCurve, rho: float,
                          flat: tuple[float, float], grid: FloatArray, scale: float) -> None:
    """Refuse data that do not determine ``rho``.

    * Innovations at the rounding level of the data: a sensor that follows the model
      exactly (a constant or all-zero bag, a simulated sensor without noise). The filter's
      innovations are then its own rounding error (double precision, 1e-16, amplified by
      ``1/k1`` and accumulated over the steps), which ranks the ratios at random. The floor
      :data:`ROUNDING_FLOOR` (relative to the largest value) lies orders of magnitude below
      any sensor's noise (a 16-bit quantisation is 1.5e-5) and above that rounding.
    * A likelihood within :data:`LOGLIK_DROP` of its maximum over the whole searched range:
      no ``rho`` is preferred (a likelihood-ratio statement).
    """
    innov_rms = math.sqrt(curve.innovation_ms[rho])
    if not (innov_rms > ROUNDING_FLOOR * scale):
        raise TuningError(
            f"the sensor follows the model to rounding (innovations {innov_rms:.3g} ppm RMS "
            f"against values up to {scale:.3g} ppm; needs more than {ROUNDING_FLOOR:g} of "
            "them): without sensor noise there is nothing to weigh the drift against, "
            "noise_ratio is not identifiable from these data"
        )
    if flat[0] <= grid[0] and flat[1] >= grid[-1]:
        raise TuningError(
            f"the innovation likelihood is flat over the whole searched range "
            f"({grid[0]:.3g} .. {grid[-1]:.3g}, within {LOGLIK_DROP:g} of its maximum): "
            "these data do not determine noise_ratio"
        )


def _flat_range(curve: tuple[CurvePoint, ...], rho: float, values: FloatArray,
                level: float, within: npt.NDArray[np.bool_]) -> tuple[float, float]:
    xs = np.array([p.noise_ratio for p in curve])
    i = int(np.flatnonzero(xs == rho)[0])
    return _interval(xs, within, i, values, level, True)


def _out_of_range(m: FloatArray, y: FloatArray) -> Callable[[str], TuningError]:
    def refusal(what: str) -> TuningError:
        return TuningError(
            f"the data exceed the floating-point range of the likelihood ({what}; values up "
            f"to {_largest(m, y):.3g} ppm): no NOx recording holds such values, check the bag"
        )

    return refusal


def _largest(*arrays: FloatArray) -> float:
    """Largest finite magnitude in ``arrays`` (0 if none)."""
    return max(float(np.max(np.abs(v[np.isfinite(v)]), initial=0.0)) for v in arrays)


def tune_arrays(
    model: npt.ArrayLike,
    sensor: npt.ArrayLike,
    a: float,
    delay_steps: int,
    sample_period: float = 0.1,
    truth: npt.ArrayLike | None = None,
    *,
    log10_range: tuple[float, float] = LOG10_RHO_RANGE,
    points_per_decade: int = POINTS_PER_DECADE,
    delay: float | None = None,
    sample_times: npt.ArrayLike | None = None,
    coloured_error: bool = True,
) -> TuneResult:
    """Choose ``rho`` by the innovation likelihood of the per-sample filter (mathematics.md; and
    against ``truth`` if given).

    Args:
        model: the model at each step ``k`` (time ``k·sample_period``; NaN = no value).
        sensor: the sensor: at each step (NaN = no sample) when ``sample_times`` is None,
            else one value per entry of ``sample_times``.
        a, delay_steps: the sensor model (eq. 2).
        sample_period: step period (s), for the start-up window.
        truth: true NOx at each step (optional): adds the truth-optimal ``rho``.
        log10_range: searched range of ``log10(rho)``.
        points_per_decade: density of the log grid.
        delay: sub-sample delay (steps, e.g. identify's ``tau / sample_period``) for the
            likelihood (the held model delayed by it, :mod:`~drift_observer.tools.
            tune_filter`), so the rounding to ``delay_steps`` the node must do is not
            mistaken for drift. Default ``delay_steps``. The truth RMSE always uses the
            node's filter.
        sample_times: each sample's own time (s, on the model's time axis), non-decreasing;
            None: the sensor is on the grid.
        coloured_error: also fit an AR(1) model error (:mod:`.model_error`) and, where the
            data show it, choose the ratio of least estimate error under it.

    Raises:
        TuningError: the data do not determine ``rho`` (see :func:`_require_identifiable`),
            or overflow the likelihood's floating-point arithmetic.
        InputError: bad arguments, too little data.
    """
    a = validate_a(a)
    d, m, y, tr = _check_inputs(model, sensor, truth, delay_steps)
    grid = _rho_grid(log10_range, points_per_decade)
    inp = _samples(m, y, sample_times, sample_period)
    with overflow_refused(_out_of_range(m, y)):
        curve = _curve(m, inp, tr, a, d, sample_period, delay)
        rho_ml = _optimise(curve, grid, lambda p: -p.loglik)
        best = curve(rho_ml)
        points = curve.sorted_points()
        ll = np.array([p.loglik for p in points])
        level = best.loglik - LOGLIK_DROP
        flat = _flat_range(points, rho_ml, ll, level, ll >= level)
        _require_identifiable(curve, rho_ml, flat, grid, _largest(m, y))
        colour = _colour(curve, inp, a, d, grid) if coloured_error else None
        truth_fit = None if tr is None else _truth_optimum(curve, grid)
        if colour is not None and colour.coloured:
            best = curve(float(np.clip(colour.noise_ratio, grid[0], grid[-1])))
    return dataclasses.replace(_tune_result(curve, rho_ml, best.noise_ratio, best, flat, grid,
                                            truth_fit, a, d, sample_period), model_error=colour)


def _colour(curve: _NoiseRatioCurve, inp: SampleInputs, a: float, d: int,
            grid: FloatArray) -> ModelErrorFit:
    """The AR(1) model-error fit (:mod:`.model_error`) on the likelihood's samples."""
    rho_range = (max(float(np.log10(grid[0])), -9.0), min(float(np.log10(grid[-1])), 1.0))
    return fit_model_error(inp, curve.walk, a, curve.theta0, curve.valid, rho_range, d,
                           curve.burn_in)


def _tune_result(curve: _NoiseRatioCurve, rho_ml: float, rho: float, best: CurvePoint,
                 flat: tuple[float, float], grid: FloatArray,
                 truth_fit: tuple[float, float, tuple[float, float]] | None, a: float, d: int,
                 sample_period: float) -> TuneResult:
    """The :class:`TuneResult` of the choice ``rho`` (the likelihood's ``rho_ml``; and the
    truth's)."""
    t_min = t_flat = rho_truth = None
    if truth_fit is not None:
        rho_truth, t_min, t_flat = truth_fit
    return TuneResult(
        noise_ratio=rho,
        a=a,
        delay_steps=d,
        sample_period=float(sample_period),
        sigma_v2=best.sigma_v2,
        sigma_w2=rho * best.sigma_v2,
        loglik=best.loglik,
        flat_range=flat,
        at_bound=rho_ml in (float(grid[0]), float(grid[-1])),
        truth_optimal=rho_truth,
        truth_rmse_min=t_min,
        rmse_at_choice=None if truth_fit is None else best.rmse,
        truth_flat_range=t_flat,
        n_innovations=curve.n_innov,
        burn_in_steps=curve.burn_in,
        likelihood_delay=curve.lik_delay,
        initial_drift=curve.theta0,
        curve=curve.sorted_points(),
        likelihood_noise_ratio=rho_ml,
    )


def _truth_optimum(curve: _NoiseRatioCurve, grid: FloatArray) -> tuple[
        float, float, tuple[float, float]] | None:
    """``(rho, minimum RMSE, interval within RMSE_RISE of it)`` against the truth."""
    rho = _optimise(curve, grid, lambda p: p.rmse)
    t_min = curve(rho).rmse
    if t_min is None:
        return None
    points = curve.sorted_points()
    rm = np.array([p.rmse for p in points], dtype=np.float64)
    level = t_min * (1.0 + RMSE_RISE)
    return rho, t_min, _flat_range(points, rho, rm, level, rm <= level)


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer tune``."""
    parser.add_argument("input", metavar="IN", help="bag (directory or .mcap), or an "
                        "MDF4/MDF3 or CSV recording (see the channel options)")
    parser.add_argument("--params", metavar="YAML",
                        help="params file (a, tau, sample_period, timeouts), e.g. from identify")
    parser.add_argument("--a", type=float, help="sensor pole (overrides --params)")
    parser.add_argument("--tau", type=float, help="sensor delay in s (overrides --params)")
    parser.add_argument("--sample-period", type=float,
                        help="step period in s (default: the params file's, else 0.1)")
    add_topic_arguments(parser, "ground truth, used when present")
    add_input_arguments(parser)
    parser.add_argument("--range", nargs=2, type=float, metavar=("LO", "HI"),
                        default=list(LOG10_RHO_RANGE),
                        help="log10 range of noise_ratio searched (default: %(default)s)")
    parser.add_argument("--white-model-error", action="store_true",
                        help="take the noise_ratio of maximum likelihood even where the model "
                        "error is coloured (no AR(1) fit; the choice of 0.3)")
    parser.add_argument("--integer-delay", action="store_true",
                        help="evaluate the likelihood with the node's whole-step delay instead "
                        "of the sub-sample tau")
    add_report_arguments(parser, "write a params file: the complete parameter set used "
                         "(--params merged with a, tau and the chosen noise_ratio)")


class _SampleCache:
    """The bag read for a parameter set, once per grid (sample period and timeouts):
    identifying a and tau and tuning on the same grid read the bag once."""

    def __init__(self, args: argparse.Namespace, bag: Path) -> None:
        self.args = args
        self.bag = bag
        self.data: dict[tuple[float, float, float], SampleData] = {}

    def __call__(self, p: Params) -> SampleData:
        key = (p.sample_period, p.sensor_timeout, p.model_timeout)
        if key not in self.data:
            a = self.args
            self.data[key] = load_samples(self.bag, p, model_topic=a.model_topic,
                                          sensor_topic=a.sensor_topic,
                                          truth_topic=a.truth_topic)
        return self.data[key]


def _sensor_model(args: argparse.Namespace,
                  reads: _SampleCache) -> tuple[Params, dict[str, Any], str]:
    """Resolve (Params, node-only values of the params file, source) from
    --params/--a/--tau, identifying a and/or tau from the bag if absent."""
    values, node_only = param_values(args.params, sample_period=args.sample_period,
                                     a=args.a, tau=args.tau)
    source = "params" if args.params else "arguments"
    try:
        with reporting_retired():
            params = Params.create(**values)
    except ValueError as exc:
        given = {k for k, v in (("sample_period", args.sample_period), ("a", args.a),
                                ("tau", args.tau)) if v is not None}
        raise value_error(exc, args.params,
                          {k: v for k, v in values.items() if k not in given}) from None
    if "a" in values and "tau" in values:
        return params, node_only, source
    try:
        ident = identify_samples(reads(params), params, max_delay=params.max_delay)
    except InputError as exc:  # IdentificationError, too little data
        raise InputError(
            f"{args.input}: give --a and --tau (or --params): identifying them from the "
            f"bag failed: {exc}"
        ) from None
    source = "identified from the bag" if source == "arguments" else source + " + identified"
    if "tau" in values:
        return with_fit(params, ident.a, params.tau), node_only, source
    # The identified tau may lie up to a step beyond the delay range scanned.
    return with_fit(params, values.get("a", ident.a), ident.tau), node_only, source


#: Why a JSON field is null (its value is not finite).
NULL_REASONS = {
    "ratio_to_truth_optimal": "not finite: the truth-optimal noise_ratio is 0",
}


def run(args: argparse.Namespace) -> int:
    """``drift-observer tune``."""
    check_report_output(args, [args.input])
    lo, hi = args.range
    lim_lo, lim_hi = LOG10_RHO_LIMITS
    if not (lim_lo <= lo < hi <= lim_hi):
        raise CliError(f"--range: LO must be below HI, both within [{lim_lo:g}, {lim_hi:g}], "
                       f"got {lo:g} {hi:g}")
    with input_bag(args, "tune") as bag:
        reads = _SampleCache(args, bag)
        params, node_only, source = _sensor_model(args, reads)
        data = reads(params)
    delay = None if args.integer_delay else params.tau / params.sample_period
    try:
        res = tune_arrays(data.grid.model, data.samples.values, params.a, params.delay_steps,
                          params.sample_period, data.grid.truth, log10_range=(lo, hi),
                          delay=delay, sample_times=data.sample_times,
                          coloured_error=not args.white_model_error)
    except InputError as exc:  # TuningError, no valid samples, too few: name the bag
        raise InputError(f"{args.input}: {exc}") from None
    tuned = params.replace(noise_ratio=res.noise_ratio)
    payload = {**res.as_dict(), "tau": params.tau, "sensor_model_source": source,
               "input": str(args.input)}
    emit_report(args, payload, format_report(res, params.tau, source), tuned, node_only,
                NULL_REASONS)
    return 0


def format_report(res: TuneResult, tau: float, source: str) -> str:
    """Human-readable summary of a tuning."""
    lo, hi = res.flat_range
    lines = [
        f"sensor model     a = {res.a:.4f}, tau = {tau:.3f} s (d = {res.delay_steps}; "
        f"{source})",
        f"noise_ratio      {res.noise_ratio:.4g}  ("
        + (f"least estimate error under the coloured model error; max likelihood "
           f"{res.likelihood_noise_ratio:.4g}" if res.noise_ratio != res.likelihood_noise_ratio
           else "max innovation likelihood")
        + (", AT THE EDGE of the searched range" if res.at_bound else "") + ")",
        f"  flat within    {lo:.3g} .. {hi:.3g}  (log-likelihood within {LOGLIK_DROP:g})",
        f"  noise          sigma_v = {math.sqrt(res.sigma_v2):.3g} ppm, sigma_w = "
        f"{math.sqrt(res.sigma_w2):.3g} ppm/step",
    ]
    lines += colour_lines(res.model_error, res.sample_period)
    if res.truth_optimal is not None:
        tlo, thi = res.truth_flat_range or (math.nan, math.nan)
        lines += [
            f"truth-optimal    {res.truth_optimal:.4g}  (aligned-estimate RMSE "
            f"{res.truth_rmse_min:.3g} ppm; within 5%: {tlo:.3g} .. {thi:.3g})",
            f"  choice/truth   x{res.ratio_to_truth_optimal:.3g}, RMSE at the choice "
            f"{res.rmse_at_choice:.3g} ppm",
        ]
    lines.append("")
    lines.append("   noise_ratio        loglik" + ("     rmse" if res.truth_optimal else ""))
    for p in res.curve:
        mark = " <" if p.noise_ratio == res.noise_ratio else ""
        rm = f" {p.rmse:8.3f}" if p.rmse is not None else ""
        lines.append(f"  {p.noise_ratio:12.4g} {p.loglik:13.2f}{rm}{mark}")
    return "\n".join(lines)

