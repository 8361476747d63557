"""Issue 25 §4 (c) alone: the map's combination weight λ (MapLearner eq. C), studied offline.

Owns the offline loop over λ's rules on the 8 real-trace benches of :mod:`map_study` (10 Hz
grid sensor). Each bench is replayed once (``identify`` → ``tune`` → ``replay --drift-map``,
the cached bag and params of ``map_study --cache``) with λ held at 1, so ``nox/estimate_map``
is the raw map estimate ``m + Θ̂`` and ``nox/estimate`` is ``m + θ̂``; the learner's map does
not depend on λ, so any causal rule for λ is then scored in milliseconds: ``m + θ̂ + λ (Θ̂ -
θ̂)`` against the truth (RMSE after 60 s, over that of ``m + θ̂``). λ is updated at the end of
each 32-step block from the samples up to it, after the warm-up ``DriftStd.warmup_updates``,
over an exponential window of 10 000 samples, as in the learner. The sensor compares the two
published estimates ``E = m + θ̂`` and ``E_map = m + Θ̂`` (``D = E_map - E``), ``d`` steps
back, through the lag ``a``:

* ``lagged``: ``e_o = y - lag(E)``, ``δ = lag(D)`` (the lag over the whole history, as eq. C
  compared them before the differences, here with the published estimates), λ̂ less one
  i.i.d. standard error;
* ``previous``: the same differenced from the previous sample, ``ẽ = e_o - a e_o'``,
  ``δ̃ = δ - a δ'`` (``y_k - a y_k-1`` against ``(1 - a) E``: each estimate judged by the
  sensor's next sample alone, not by its lagged past), the standard error with the blocks as
  clusters, shrunk linearly (``lin``) or positive-part James-Stein (``js``);
* ``best``: the best constant λ, chosen against the truth afterwards (not causal: a bound).

The ``(a)`` column is goal (a)'s limit on ``map / m + θ̂`` (1.1 x the joint KF's RMSE).

    PYTHONPATH=. .venv/bin/python benchmarks/combine_study.py --cache DIR

with ``DIR`` that of ``map_study.py --cache`` (its ``fixed.json`` give the joint KF). Skips with
one line (exit 0) when the data folder is absent.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import map_study
import real_trace as rt
import trace_bench as tb
from trace_bench import FloatArray

BLOCK = 32
WINDOW = 10_000


@contextmanager
def raw_map() -> Iterator[None]:
    """λ held at 1 in every MapLearner while in the block (the map itself is unchanged)."""
    from drift_observer.core import map_combine as mc
    from drift_observer.core import map_learner as ml

    saved = mc.shrunk_weight, ml.MapLearner._start_weight
    mc.shrunk_weight = lambda *args: 1.0  # type: ignore[assignment]
    ml.MapLearner._start_weight = lambda self: 1.0  # type: ignore[method-assign]
    try:
        yield
    finally:
        mc.shrunk_weight, ml.MapLearner._start_weight = saved  # type: ignore[method-assign]


def raw_bench(bench: tb.Bench, work: Path) -> dict[str, Any]:
    """The bench's replay with λ = 1 (cached in ``work/raw.npz``) and what scoring needs."""
    from drift_observer.core.drift_std import DriftStd

    fixed = map_study.fixed_part(bench, work)
    cache = work / "raw.npz"
    if not cache.is_file():
        params = map_study.with_settings(work / "tuned.yaml", work / "study.yaml", [])
        with raw_map():
            res = rt.replay_map(bench, work, params, work / "out_raw", [])
        np.savez(cache, est=res["estimate"], est_map=res["estimate_map"])
    z = np.load(cache)
    a = float(fixed["a"])
    return {"name": bench.name, "E": z["est"], "Em": z["est_map"], "T": bench.truth,
            "y": tb.sensor_on_grid(bench),
            "a": a, "warm": DriftStd(a, float(fixed["rho"])).warmup_updates,
            "joint": float(fixed["joint"][2])}


def _lag(x: FloatArray, a: float) -> FloatArray:
    from scipy.signal import lfilter

    out: FloatArray = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])[0]
    return out


def series(b: dict[str, Any], form: str) -> tuple[FloatArray, FloatArray]:
    """Per step, the sensor's error of E's prediction and the two predictions' difference."""
    d, a = tb.DELAY_STEPS, b["a"]
    e, dm = b["E"], b["Em"] - b["E"]
    first = int(np.flatnonzero(np.isfinite(e))[0])
    eh = np.where(np.isfinite(e), e, e[first])
    dh = np.where(np.isfinite(dm), dm, 0.0)
    eo = np.full(e.size, np.nan)
    dl = np.full(e.size, np.nan)
    eo[d:] = b["y"][d:] - _lag(eh[:-d], a)
    dl[d:] = _lag(dh[:-d], a)
    if form == "previous":
        eo[1:] = eo[1:] - a * eo[:-1]
        dl[1:] = dl[1:] - a * dl[:-1]
    return eo, dl


def causal_lambda(b: dict[str, Any], form: str, shrink: str, kappa: float) -> FloatArray:
    """λ at each step from the blocks before it (module docstring)."""
    eo, dl = series(b, form)
    n = eo.size
    lam_t = np.zeros(n)
    lam = 0.0
    ca = cb = cc = cn = 0.0
    seen = 0
    beta1 = 1.0 - 1.0 / WINDOW
    first = int(np.flatnonzero(np.isfinite(b["E"]))[0])
    for s in range(first, n, BLOCK):
        lam_t[s:s + BLOCK] = lam
        sl = slice(s, min(s + BLOCK, n))
        m = np.isfinite(eo[sl]) & np.isfinite(dl[sl])
        ny = int(m.sum())
        seen += ny
        if seen <= b["warm"] or ny == 0:
            continue
        e_, d_ = eo[sl][m], dl[sl][m]
        beta = beta1 ** ny
        ba, bb = float(e_ @ d_), float(d_ @ d_)
        ca, cb, cn = beta * ca + ba, beta * cb + bb, beta * cn + ny
        if not cb > 0.0:
            continue
        lh = ca / cb
        if form == "lagged":  # i.i.d. standard error
            cc = beta * cc + float(e_ @ e_)
            s2 = max(cc - ca * lh, 0.0) / max(cn - 1.0, 1.0) / cb
        else:  # the blocks as clusters
            u = ba - lh * bb
            cc = beta * cc + u * u
            s2 = cc / (cb * cb)
        if shrink == "lin":
            lam = lh - kappa * math.sqrt(s2)
        else:
            lam = lh - kappa * kappa * s2 / lh if lh > 0.0 else 0.0
        lam = min(max(lam, 0.0), 1.0)
    return lam_t


def ratio(b: dict[str, Any], lam: FloatArray | float) -> float:
    """RMSE of ``m + θ̂ + λ (Θ̂ - θ̂)`` over that of ``m + θ̂`` (after 60 s)."""
    est = b["E"] + lam * (b["Em"] - b["E"])
    return rt.rmse(est, b["T"]) / rt.rmse(b["E"], b["T"])


RULES: dict[str, Callable[[dict[str, Any]], float]] = {
    "lagged lin 1": lambda b: ratio(b, causal_lambda(b, "lagged", "lin", 1.0)),
    "previous lin 1": lambda b: ratio(b, causal_lambda(b, "previous", "lin", 1.0)),
    "previous js 1": lambda b: ratio(b, causal_lambda(b, "previous", "js", 1.0)),
    "previous js 1.5": lambda b: ratio(b, causal_lambda(b, "previous", "js", 1.5)),
    "best": lambda b: min(ratio(b, float(v)) for v in np.linspace(0.0, 1.0, 101)),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--data", type=Path, default=tb.find_data())
    ap.add_argument("--cache", type=Path, required=True, help="map_study.py's --cache")
    args = ap.parse_args()
    if not all((args.data / f).is_file() for f in tb.FILES):
        print(f"combine_study: skipped, the data are not at {args.data}")
        return 0
    print("§4 (c): map / m + θ̂ with λ from each rule (the raw map: λ = 1); (a): goal (a)'s "
          "limit")
    print(f"{'bench':<20}" + "".join(f"{k:>16}" for k in RULES) + f"{'λ = 1':>9}{'(a)':>8}")
    for f in tb.FILES:
        trace = tb.load_trace(args.data / f)
        for drift in ("global", "op"):
            for error in ("white", "ar1"):
                bench = tb.make_bench(trace, drift, error, tb.TIMINGS[0])
                work = args.cache / f"{trace.name}-{drift}-{error}"
                work.mkdir(parents=True, exist_ok=True)
                b = raw_bench(bench, work)
                limit = 1.1 * b["joint"] / rt.rmse(b["E"], b["T"])
                print(f"{bench.name:<20}" + "".join(f"{rule(b):>16.4f}" for rule in
                                                     RULES.values())
                      + f"{ratio(b, 1.0):>9.4f}{limit:>8.4f}", flush=True)
    print(json.dumps({"window": WINDOW, "block": BLOCK}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
