"""ORACLE band of issue 25 §5: the package's filter's actual error variance under the TRUE noise.

Owns the bounding reference of the band study (:mod:`band_bench`). The package's filter is the
per-sample Kalman filter of :mod:`drift_observer.core.sensor_events` with its own ``(a, ρ)``
(its gains follow from its own ``P`` recursion, at each sample's time). Its error
``ε = [θ - θ̂, x_f - x̂_f]`` and the model error ``ξ`` of the step's input (AR(1), pole ``φ``;
white at ``φ = 0``) form a linear time-varying system driven by white noise, whose covariance
``Σ`` is propagated exactly (a time-varying Lyapunov recursion; on the grid with a steady gain
it converges to the stationary Lyapunov solution)::

    step start:  ξ <- φ ξ + η (var q_η),  θ <- θ + w (var q_θ)
    interval h:  ε_f <- φ_h ε_f + (1 - φ_h)(ε_θ - ξ),   φ_h = a^(h / period)
    sample:      ε <- (I - K H) ε - K v (var r),         K from the filter's own P (σv² = 1)

The oracle band is ``sqrt(Σ[0, 0])`` at each grid time, with the bench's TRUE ``q_θ`` (mean
square step of the drift the sensor saw), ``r``, ``φ`` and ``q_η``; its start ``Σ[0, 0]`` is the
square of the true start error (θ̂ starts at 0). A bench where it misses a goal cannot be met by
any band of this filter's error variance: the measured reference the issue asks for.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import trace_bench as tb
from trace_bench import FloatArray

from drift_observer.core.sensor_events import SampleCovariance, lag_factor


def true_terms(case: Any) -> dict[str, float]:
    """``q_θ, r, φ, q_η`` of the bench (module docstring)."""
    info = case.info
    truth = case.truth[np.isfinite(case.truth)]
    q_theta = float(np.mean(np.diff(truth) ** 2))
    if info["kind"] == "real":
        if info["error"] == "ar1":
            phi, var = tb.AR_PHI, tb.AR_ERROR ** 2
        else:
            phi, var = 0.0, tb.WHITE_ERROR ** 2
        return {"q_theta": q_theta, "r": info["sensor_var"], "phi": phi,
                "q_eta": var * (1.0 - phi * phi)}
    model_sd = 1.0 if "op-map" in case.name else 4.0  # synth's defaults (sensor noise 4 ppm)
    return {"q_theta": q_theta, "r": 16.0, "phi": 0.0, "q_eta": model_sd ** 2}


def sample_offsets(case: Any, on_grid: bool = False) -> list[list[int]]:
    """Per grid step, the offsets (ns after the step's start) of the samples that updated θ̂:
    the bench's own sample times for the real traces, else the grid time for each update."""
    n = case.drift.size
    per = tb.PERIOD_NS
    out: list[list[int]] = [[] for _ in range(n)]
    if case.info["kind"] == "real" and not on_grid:
        t = case.info["sensor_ns"]
        k = -(-t // per)
        for ti, ki in zip(t.tolist(), k.tolist()):
            if 0 <= ki < n:
                out[ki].append(ti - (ki - 1) * per)
        return out
    counts = updates_per_step(case)
    for i, c in enumerate(counts.tolist()):
        out[i] = [per] * c
    return out


def updates_per_step(case: Any) -> Any:
    """How many samples updated θ̂ at each grid step (from the recorded DriftStd inputs)."""
    cnt: list[int] = []
    for _, th, upd, ev in case.calls:
        for i in range(th.size):
            e = None if ev is None else ev[i]
            cnt.append(len(e.z) if e is not None else int(bool(upd[i])))
    flat = np.asarray(cnt, dtype=np.int64)
    out = np.zeros(case.drift.size, dtype=np.int64)
    fin = np.flatnonzero(np.isfinite(case.drift))
    m = min(flat.size, fin.size)
    out[fin[fin.size - m:]] = flat[flat.size - m:]
    return out


def oracle_band(case: Any, on_grid: bool = False) -> FloatArray:
    """sqrt(Σ[0, 0]) of the module docstring at every grid step (NaN before θ̂ exists);
    ``on_grid``: every update taken at its step's grid time (what a band that does not know
    the sample times can do)."""
    terms = true_terms(case)
    a, per = case.a, tb.PERIOD_NS
    cov = SampleCovariance(a, case.rho, per)
    phi = terms["phi"]
    s = np.zeros((3, 3))
    t0 = case.truth[np.isfinite(case.truth)][0]
    s[0, 0] = t0 * t0
    s[2, 2] = terms["q_eta"] / (1.0 - phi * phi)
    offs = sample_offsets(case, on_grid)
    used = updates_per_step(case)
    out = np.full(case.drift.size, np.nan)
    fin = np.isfinite(case.drift)
    r = terms["r"]
    for k in range(case.drift.size):
        s[2, :] *= phi
        s[:, 2] *= phi
        s[2, 2] += terms["q_eta"]
        s[0, 0] += terms["q_theta"]
        times = offs[k][: int(used[k])] if len(offs[k]) >= used[k] else [per] * int(used[k])
        t_prev = 0
        for t in times:
            s = _predict(s, cov, a, t - t_prev, per)
            t_prev = max(t_prev, t)
            sk = cov.p22 + 1.0
            k1, k2 = cov.p12 / sk, cov.p22 / sk
            cov.update(0.0, 0.0, 0.0)
            g = np.array([[1.0, -k1, 0.0], [0.0, 1.0 - k2, 0.0], [0.0, 0.0, 1.0]])
            kv = np.array([k1, k2, 0.0])
            s = g @ s @ g.T + r * np.outer(kv, kv)
        s = _predict(s, cov, a, per - t_prev, per)
        cov.settle()
        if fin[k]:
            out[k] = math.sqrt(s[0, 0])
    return out


def _predict(s: FloatArray, cov: SampleCovariance, a: float, h: int, per: int) -> FloatArray:
    """Both covariances over ``h`` ns (the filter's ``P`` and the oracle's ``Σ``)."""
    if h <= 0:
        return s
    ph = lag_factor(a, h, per)
    cov.predict(0.0, 0.0, 0.0, h)
    f = np.array([[1.0, 0.0, 0.0], [1.0 - ph, ph, -(1.0 - ph)], [0.0, 0.0, 1.0]])
    out: FloatArray = f @ s @ f.T
    return out


def scaled_to_coverage(case: Any, band: FloatArray, target: float = 0.95) -> tuple[float,
                                                                                   FloatArray]:
    """``(c, c · band)`` with ``c`` chosen with hindsight so that ±2 ``c · band`` covers
    ``target`` of the scored steps: the best any band of this shape can do (its worst tenth
    and band/err at the goal's centre)."""
    err = case.drift - case.truth
    ok = np.flatnonzero(np.isfinite(err) & np.isfinite(band) & (band > 0.0))
    ok = ok[ok >= case.skip]
    ratio = np.abs(err[ok]) / (2.0 * band[ok])
    c = float(np.quantile(ratio, target))
    return c, c * band
