"""The drift map and nox/drift_std on a real NOx trace (Bosch gengine1, issue 16 items 7 and 9).

The gasoline-engine bench recordings in ``../shared/data/bosch-gengine1`` (10 Hz, every column
standardised) are rescaled to plausible units: NOx ``600 + 350 z`` ppm (column 9), speed
``2600 + 900 z`` rpm (column 0), load as fuel mass ``25 + 12 z`` mg/stroke (column 1). The
measured NOx is the truth; the bench then builds, per recording and drift kind:

* ``model = truth - θ``: the NOx model, with the drift ``θ`` either **global** (15 ppm plus a
  slow 8 ppm sine, one period per run) or **op** (operating-point dependent: the bilinear
  interpolation of a true 5 x 5 map of ±20 ppm over the grid, at the operating point, plus an
  ageing of 10 ppm per hour), plus white model noise of 1 ppm;
* ``sensor``: the truth delayed by ``tau`` = 0.6 s, lagged (``a`` = 0.85 at 10 Hz), plus white
  noise of 3 ppm.

``tune`` (:func:`drift_observer.tools.tune.tune_arrays`, likelihood only) picks ``noise_ratio``
on each; then the node's step loop (:class:`drift_observer.core.pipeline.StepPipeline`, what
replay and the node run) with the drift map on, and from its outputs:

* RMSE of ``m + θ̂`` and of the map estimate ``m + Θ̂`` against the truth (the whole run, after
  the first 60 s) and their ratio (goal <= 0.6 on the op benches; <= 1 on the global ones);
* on the op benches, the same ratio for an **oracle** map, the best any causal map can do: the
  true map (with its ageing) at every node from 1 s after the engine first weighed it with at
  least ``init_weight`` (the sensor has shown it by then), ``m + θ̂`` where a needed node has
  not been seen yet. The model's white noise is in every estimate, so it bounds the ratio from
  below too;
* the nodes visited for at least 2 % of the run (a node's share of the interpolation weight over
  the run), how many of them learned, and the largest |learned - true| there at the end (goal
  <= 3 ppm);
* ``nox/drift_std`` coverage: share of steps after the first window with |θ̂ - θ| <= 2 std
  (goal 90-98 %; θ the drift at the operating point the sensor saw), and whether the band tracks
  the error: per tenth of those steps, the coverage (lowest and highest tenth) and the ratio of
  the band's RMS to the error's RMS (about 1 when the band has the error's size).

A third bench per recording, ``global+c``, adds to the global one a model error that is not
white (AR(1), 3 ppm, time constant 2 s): it reproduces the low drift_std coverage of issue 16
item 9 (the error model of core/drift_std.py assumes white noises).

    .venv/bin/python benchmarks/real_bench.py [--data DIR] [--json]

Skips with a message (exit 0) when the data folder is absent.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from trace_bench import FILES, find_data

DATA = find_data()
SPEED_BP = (1000.0, 1800.0, 2600.0, 3400.0, 4200.0)
FUEL_BP = (10.0, 20.0, 30.0, 40.0, 50.0)
A, TAU, PERIOD = 0.85, 0.6, 0.1
SENSOR_NOISE, MODEL_NOISE = 3.0, 1.0


def load_trace(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(nox ppm, speed rpm, fuel mg/stroke)`` of one recording, rescaled (module docstring)."""
    d = np.loadtxt(path, delimiter=",")
    return 600.0 + 350.0 * d[:, 9], 2600.0 + 900.0 * d[:, 0], 25.0 + 12.0 * d[:, 1]


def true_node_map(seed: int = 0, amplitude: float = 20.0) -> np.ndarray:
    """A smooth true map at the nodes (ppm), speed-major."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(-1.0, 1.0, 4)
    s = np.linspace(-1.0, 1.0, len(SPEED_BP))[:, None]
    f = np.linspace(-1.0, 1.0, len(FUEL_BP))[None, :]
    out: np.ndarray = amplitude * (0.3 * k[0] + 0.5 * k[1] * s + 0.5 * k[2] * f
                                    + 0.4 * k[3] * np.sin(np.pi * s) * np.cos(0.5 * np.pi * f))
    return out


def bilinear(values: np.ndarray, speed: np.ndarray, fuel: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of node ``values`` at the points, clamped (as the map does)."""
    from drift_observer.core.drift_map import DriftMap

    m = DriftMap(SPEED_BP, FUEL_BP)
    idx, w = m.corners(speed, fuel)
    out: np.ndarray = (values.ravel()[idx] * w).sum(axis=1)
    return out


def scenario(truth: np.ndarray, speed: np.ndarray, fuel: np.ndarray, kind: str,
             seed: int = 0, a: float = A, tau: float = TAU, period: float = PERIOD,
             sensor_noise: float = SENSOR_NOISE, model_noise: float = MODEL_NOISE,
             amplitude: float = 20.0, ageing_per_hour: float = 10.0,
             coloured: float = 0.0, coloured_tc: float = 20.0) -> dict[str, Any]:
    """Model, sensor and the true drift of a bench on the step grid (module docstring)."""
    from drift_observer.core.estimator import tau_to_steps

    n = truth.size
    t = np.arange(n) * period
    rng = np.random.default_rng(seed + 1)
    tmap = true_node_map(seed, amplitude)
    if kind == "global":
        theta = 15.0 + 8.0 * np.sin(2.0 * np.pi * t / t[-1])
        node_map = None
    elif kind == "op":
        ageing = ageing_per_hour * t / 3600.0
        theta = bilinear(tmap, speed, fuel) + ageing
        node_map = tmap + ageing_per_hour * t[-1] / 3600.0  # the true map at the end
    else:
        raise ValueError(f"kind must be global or op, got {kind!r}")
    model = truth - theta + rng.normal(0.0, model_noise, n)
    if coloured:  # a model error that is not white: AR(1), time constant coloured_tc steps
        from scipy.signal import lfilter as _lf

        b = 1.0 - math.exp(-1.0 / coloured_tc)
        col = _lf([b], [1.0, -(1.0 - b)], rng.normal(0.0, 1.0, n))
        model = model + coloured * col / col.std()
    d = tau_to_steps(tau, period)
    delayed = np.concatenate((np.full(d, truth[0]), truth[:n - d])) if d else truth.copy()
    from scipy.signal import lfilter

    lagged = lfilter([1.0 - a], [1.0, -a], delayed, zi=[a * delayed[0]])[0]
    sensor = lagged + rng.normal(0.0, sensor_noise, n)
    # The drift the sensor saw (at step k: theta at k - d), for drift_std coverage.
    theta_seen = np.concatenate((np.full(d, theta[0]), theta[:n - d])) if d else theta
    return {"model": model, "sensor": sensor, "truth": truth, "theta": theta,
            "theta_seen": theta_seen, "speed": speed, "fuel": fuel, "delay_steps": d,
            "a": a, "node_map": node_map, "period": period}


def evaluate(sc: dict[str, Any], noise_ratio: float, skip_s: float = 60.0) -> dict[str, Any]:
    """Run the step loop with the map on and score it (module docstring)."""
    from drift_observer.core.drift_map import DriftMap
    from drift_observer.core.pipeline import StepPipeline

    n = sc["model"].size
    dm = DriftMap(SPEED_BP, FUEL_BP)
    pipe = StepPipeline.create(a=sc["a"], delay_steps=sc["delay_steps"],
                               noise_ratio=noise_ratio, drift_map=dm)
    t_ns = np.arange(n, dtype=np.int64) * round(sc["period"] * 1e9)
    batch = pipe.run_steps(t_ns, sc["model"], sc["sensor"], sc["speed"], sc["fuel"])
    assert batch.size == n
    # Estimates of the model value at each step use the state after the step before it.
    theta_prev = np.concatenate(([batch.drift_before], batch.drift[:-1]))
    map_prev = np.concatenate(([batch.map_value_before], batch.map_value[:-1]))
    est = sc["model"] + theta_prev
    est_map = np.where(np.isfinite(map_prev), sc["model"] + map_prev, est)
    k0 = int(skip_s / sc["period"])
    err_obs = est[k0:] - sc["truth"][k0:]
    err_map = est_map[k0:] - sc["truth"][k0:]
    out: dict[str, Any] = {
        "noise_ratio": noise_ratio,
        "rmse_obs": float(np.sqrt(np.mean(err_obs ** 2))),
        "rmse_map": float(np.sqrt(np.mean(err_map ** 2))),
        "learned_nodes": int(np.count_nonzero(dm.learned)),
        "status": pipe.learner.status() if pipe.learner is not None else "",
    }
    out["ratio"] = out["rmse_map"] / out["rmse_obs"]
    # Visited share per node: the mean interpolation weight over the run.
    idx, w = dm.corners(sc["speed"], sc["fuel"])
    share = np.bincount(idx.ravel(), weights=w.ravel(), minlength=dm.values.size) / n
    visited = share >= 0.02
    out["visited_2pct"] = int(np.count_nonzero(visited))
    out["learned_of_visited"] = int(np.count_nonzero(visited & dm.learned.ravel()))
    if sc["node_map"] is not None:
        out["oracle_ratio"] = oracle_ratio(sc, dm, est, k0)
        diff = np.abs(dm.values.ravel() - sc["node_map"].ravel())[visited]
        out["map_max_abs_err"] = float(np.nanmax(diff)) if diff.size else math.nan
        out["map_rmse_visited"] = float(np.sqrt(np.nanmean(diff ** 2))) if diff.size else math.nan
    # drift_std coverage after the first window.
    w0 = pipe.drift_std.window
    err_d = batch.drift - sc["theta_seen"]
    ok = np.isfinite(batch.drift_std)
    ok[: min(n, w0)] = False
    out["drift_std_coverage"] = float(np.mean(np.abs(err_d[ok]) <= 2.0 * batch.drift_std[ok]))
    out["drift_std_median"] = float(np.median(batch.drift_std[ok]))
    out["drift_err_rms"] = float(np.sqrt(np.mean(err_d[ok] ** 2)))
    # Does the band track the error? Per tenth of the steps after the first window: coverage,
    # and the ratio of the band's RMS to the error's RMS (1: the band is the error's size).
    tenths = np.array_split(np.flatnonzero(ok), 10)
    cov = [float(np.mean(np.abs(err_d[i]) <= 2.0 * batch.drift_std[i])) for i in tenths]
    size = [float(np.sqrt(np.mean(batch.drift_std[i] ** 2) / np.mean(err_d[i] ** 2)))
            for i in tenths]
    out["coverage_tenths"] = (min(cov), max(cov))
    out["band_to_error_tenths"] = (min(size), max(size))
    return out


def oracle_ratio(sc: dict[str, Any], dm: Any, est: np.ndarray, k0: int) -> float:
    """RMSE ratio of the oracle map (module docstring) to ``m + θ̂`` (``est``) after ``k0``."""
    n = sc["model"].size
    idx, w = dm.corners(sc["speed"], sc["fuel"])
    needed = w >= dm.settings.init_weight
    first = np.full(dm.values.size, np.iinfo(np.int64).max // 2, dtype=np.int64)
    steps = np.broadcast_to(np.arange(n)[:, None], idx.shape)
    np.minimum.at(first, idx[needed], steps[needed])
    seen = first[idx] + sc["delay_steps"] + round(1.0 / sc["period"]) <= steps
    known = np.all(seen | ~needed, axis=1)
    oracle = np.where(known, sc["model"] + sc["theta"], est)
    truth = sc["truth"]
    rms_o = float(np.sqrt(np.mean((oracle - truth)[k0:] ** 2)))
    return rms_o / float(np.sqrt(np.mean((est - truth)[k0:] ** 2)))


def tuned_rho(sc: dict[str, Any]) -> float:
    """``noise_ratio`` as ``drift-observer tune`` chooses it (likelihood)."""
    from drift_observer.tools.tune import tune_arrays

    res = tune_arrays(sc["model"], sc["sensor"], sc["a"], sc["delay_steps"], sc["period"],
                      delay=TAU / PERIOD)
    return float(res.noise_ratio)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not all((args.data / f).is_file() for f in FILES):
        print(f"real_bench: skipped, the data are not at {args.data}")
        return 0
    rows = []
    for f in FILES:
        truth, speed, fuel = load_trace(args.data / f)
        for kind, coloured in (("global", 0.0), ("op", 0.0), ("global", 3.0)):
            sc = scenario(truth, speed, fuel, kind, coloured=coloured)
            rho = tuned_rho(sc)
            name = kind if not coloured else f"{kind}+c"
            r = {"recording": f.split("_")[1], "drift": name, **evaluate(sc, rho)}
            rows.append(r)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"real-trace benches (gengine1, a {A}, tau {TAU} s, sensor noise {SENSOR_NOISE} ppm, "
          f"model noise {MODEL_NOISE} ppm; noise_ratio as tune picks it)")
    print(f"{'rec':>6} {'drift':>8} {'rho':>9} | {'RMSE m+θ̂':>9} {'map':>6} {'ratio':>6} "
          f"{'oracle':>6} | "
          f"{'learned/visited>=2%':>19} {'max|map-true|':>13} | {'drift_std cov':>13} "
          f"{'median std':>10} {'rms err':>8} {'cov tenths':>11} {'std/err tenths':>14}")
    for r in rows:
        mx = r.get("map_max_abs_err")
        orc = r.get("oracle_ratio")
        print(f"{r['recording']:>6} {r['drift']:>8} {r['noise_ratio']:9.2e} | "
              f"{r['rmse_obs']:9.2f} {r['rmse_map']:6.2f} {r['ratio']:6.3f} "
              f"{'-' if orc is None else f'{orc:.3f}':>6} | "
              f"{r['learned_of_visited']:>9}/{r['visited_2pct']:<9} "
              f"{'-' if mx is None else f'{mx:.2f}':>13} | "
              f"{100 * r['drift_std_coverage']:12.1f}% {r['drift_std_median']:10.2f} "
              f"{r['drift_err_rms']:8.2f} "
              f"{100 * r['coverage_tenths'][0]:5.0f}-{100 * r['coverage_tenths'][1]:3.0f}% "
              f"{r['band_to_error_tenths'][0]:8.2f}-{r['band_to_error_tenths'][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
