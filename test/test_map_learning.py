"""The drift map on a transient, real-trace-like synthetic bench (issue 16 item 7), and its
bounds (issue 15 item 4), through the node's and replay's step loop (StepPipeline).

The synthetic equivalent of ``benchmarks/real_bench.py`` (which needs the Bosch gengine1 data the
product tests must not): an operating point that wanders smoothly over the grid like a bench
transient cycle (rarely still), a NOx truth with its own dynamics, and

* an **op** drift: the bilinear interpolation of a known true node map at the operating point,
  plus ageing; at the noise ratio ``tune`` picks for a slow drift (7e-5, where θ̂ needs minutes
  to settle and the 0.2 learner learned 0 nodes, "gated 12976"), every node the engine visited
  for >= 2 % of the run is learned, within 3 ppm of the truth, and the map estimate's RMSE is
  <= 0.6 of that of m + θ̂;
* a **global** drift: the map estimate is no worse than m + θ̂ (within 0.1 %; 1.02-1.045 before
  the combination left θ̂'s start transient out of its evidence, 1.000-1.005 before λ was
  shrunk by its standard error, eq. C of MapLearner);
* against an independent **joint Kalman filter** over [θ, the 25 nodes, the sensor's lag state]
  written here (noise variances of the bench: sensor 3 ppm and model 1 ppm, r = 10 ppm²; θ's
  random walk 1e-4 ppm² per step, nodes 1e-6), the map estimate's RMSE is within 1.2x of
  the joint filter's (measured 1.115x-1.14x; the rest is the learner's 32-step blocks: the
  same joint filter whose estimate uses its state of the last block end loses 9 %).

The sensor: delay 0.6 s, lag a = 0.85 at 10 Hz, noise 3 ppm; model noise 1 ppm.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _arrays import lagged_sensor

from drift_observer.core.drift_map import DriftMap
from drift_observer.core.params import Params
from drift_observer.core.pipeline import MapConfig, StepPipeline

SBP = (1000.0, 1800.0, 2600.0, 3400.0, 4200.0)
FBP = (10.0, 20.0, 30.0, 40.0, 50.0)
A, D, N = 0.85, 6, 14000


def wander(n: int, rng: np.random.Generator, lo: float, hi: float, tc: float) -> np.ndarray:
    """A smooth random path in [lo, hi]: low-passed noise (time constant ``tc`` steps),
    scaled onto the range, with short holds (a driver holding the pedal)."""
    x = np.empty(n)
    v = 0.0
    w = rng.normal(0.0, 1.0, n)
    for k in range(n):
        v += (w[k] - v) / tc
        x[k] = v
    x = (x - x.min()) / (x.max() - x.min())
    out: np.ndarray = lo + (hi - lo) * x
    return out


def bilinear(values: np.ndarray, sp: np.ndarray, fu: np.ndarray) -> np.ndarray:
    """Clamped bilinear interpolation of node values, written independently of the module."""
    s = np.clip(sp, SBP[0], SBP[-1])
    f = np.clip(fu, FBP[0], FBP[-1])
    i = np.clip(np.searchsorted(SBP, s, side="right") - 1, 0, len(SBP) - 2)
    j = np.clip(np.searchsorted(FBP, f, side="right") - 1, 0, len(FBP) - 2)
    sb, fb = np.array(SBP), np.array(FBP)
    t = (s - sb[i]) / (sb[i + 1] - sb[i])
    u = (f - fb[j]) / (fb[j + 1] - fb[j])
    out: np.ndarray = ((1 - t) * (1 - u) * values[i, j] + (1 - t) * u * values[i, j + 1]
                       + t * (1 - u) * values[i + 1, j] + t * u * values[i + 1, j + 1])
    return out


def bench(kind: str, seed: int) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    k = np.arange(N)
    speed = wander(N, rng, 1200.0, 4100.0, 150.0)
    fuel = wander(N, rng, 11.0, 49.0, 90.0)
    truth = 500.0 + 150.0 * np.sin(k / 97.0) + 60.0 * np.sin(k / 13.0) + 3.0 * (fuel - 30.0)
    node_map = 20.0 * np.sin(np.array(SBP)[:, None] / 900.0) * np.cos(np.array(FBP)[None, :] / 17.0)
    ageing = 10.0 * k * 0.1 / 3600.0
    if kind == "op":
        theta = bilinear(node_map, speed, fuel) + ageing
    else:
        theta = 15.0 + 8.0 * np.sin(2.0 * np.pi * k / N)
    model = truth - theta + rng.normal(0.0, 1.0, N)
    sensor = lagged_sensor(truth, A, D) + rng.normal(0.0, 3.0, N)
    return {"speed": speed, "fuel": fuel, "truth": truth, "model": model, "sensor": sensor,
            "node_map": node_map + ageing[-1]}


def node_weights(sp: np.ndarray, fu: np.ndarray) -> np.ndarray:
    """``(n, 25)`` bilinear weights of each node (speed-major), from :func:`bilinear`."""
    out = np.empty((sp.size, 25))
    for q in range(25):
        unit = np.zeros((5, 5))
        unit.flat[q] = 1.0
        out[:, q] = bilinear(unit, sp, fu)
    return out


def joint_kf(b: dict[str, object], q_theta: float, q_node: float, prior: float,
             r: float) -> np.ndarray:
    """A plain Kalman filter over x = [θ, nodes, x_f] on the grid, written from eqs. 1-2:
    ``x_f,k = a x_f,k-1 + (1 - a)(m_{k-d} + θ + w(op_{k-d})·nodes)``, ``y_k = x_f,k + v``,
    θ and each node a random walk. Returns ``m_k + θ̂ + w(op_k)·nodeŝ`` after step k."""
    model, y = np.asarray(b["model"]), np.asarray(b["sensor"])
    w = node_weights(np.asarray(b["speed"]), np.asarray(b["fuel"]))
    n, g = w.shape
    u = np.concatenate((np.full(D, model[0]), model[: n - D]))
    wd = np.concatenate((np.repeat(w[:1], D, axis=0), w[: n - D]))
    x = np.zeros(g + 2)
    x[-1] = y[0]
    p = np.diag([1e4] + [prior] * g + [r])
    q = np.diag([q_theta] + [q_node] * g + [0.0])
    f = np.eye(g + 2)
    out = np.empty(n)
    for k in range(n):
        if k:
            f[-1, 0], f[-1, 1:-1], f[-1, -1] = 1.0 - A, (1.0 - A) * wd[k], A
            x = f @ x
            x[-1] += (1.0 - A) * u[k]
            p = f @ p @ f.T + q
        gain = p[:, -1] / (p[-1, -1] + r)
        x = x + gain * (y[k] - x[-1])
        p = p - np.outer(gain, p[-1])
        out[k] = model[k] + x[0] + w[k] @ x[1:-1]
    return out


def run(b: dict[str, object], noise_ratio: float) -> tuple[StepPipeline, dict[str, float]]:
    params = Params.create(**{"a": A, "tau": D * 0.1, "noise_ratio": noise_ratio,
                              "drift_map.enabled": True,
                              "drift_map.speed_breakpoints": list(SBP),
                              "drift_map.fuel_breakpoints": list(FBP)})
    cfg = MapConfig.from_params(params)
    pipe = StepPipeline.from_params(params, drift_map=cfg.new_map())
    t = np.arange(N, dtype=np.int64) * 100_000_000
    model = b["model"]
    assert isinstance(model, np.ndarray)
    out = pipe.run_steps(t, model, b["sensor"], b["speed"], b["fuel"])  # type: ignore[arg-type]
    # Each step's model value is estimated with the state after the step before (the node).
    est, est_map = pipe.estimates(out, t, model)
    truth = b["truth"]
    assert isinstance(truth, np.ndarray)
    k0 = 600  # the first minute
    rms = {"obs": float(np.sqrt(np.mean((est - truth)[k0:] ** 2))),
           "map": float(np.sqrt(np.mean((est_map - truth)[k0:] ** 2)))}
    return pipe, rms


@pytest.mark.parametrize("seed", [0, 1])
def test_op_drift_learned_at_the_tuned_small_noise_ratio(seed: int) -> None:
    b = bench("op", seed)
    pipe, rms = run(b, 7e-5)
    lr = pipe.learner
    assert lr is not None
    m = lr.map
    idx, w = m.corners(b["speed"], b["fuel"])  # type: ignore[arg-type]
    share = np.bincount(idx.ravel(), weights=w.ravel(), minlength=25) / N
    visited = share >= 0.02
    assert visited.sum() >= 8
    learned = m.learned.ravel()
    err = np.abs(m.values.ravel() - np.asarray(b["node_map"]).ravel())
    print(seed, rms, int(visited.sum()), np.round(err[visited], 2), lr.status())
    assert learned[visited].all()
    assert err[visited].max() <= 3.0
    assert rms["map"] <= 0.6 * rms["obs"]
    assert lr.learned_steps > 0.9 * N


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_global_drift_the_map_is_no_worse(seed: int) -> None:
    b = bench("global", seed)
    _, rms = run(b, 2e-4)
    print(seed, rms)
    assert rms["map"] <= 1.001 * rms["obs"]


@pytest.mark.parametrize("seed", [1, 3, 4])
def test_global_drift_under_coloured_model_error_the_map_is_no_worse(seed: int) -> None:
    """An AR(1) model error (pole 0.9 a step, 2 ppm) on the global drift, at a small noise
    ratio: the map learns some of the error's recent past, and a combination weight taken from
    the lagged predictions of the sensor saw that as evidence for the map (1.0045, 1.0062,
    1.0058 of m + θ̂ on these seeds). From the previous sample (eq. C) it is 1.0012, 1.0027,
    1.0025."""
    b = bench("global", seed)
    rng = np.random.default_rng([seed, 7])
    phi, sd = 0.9, 2.0
    drive = rng.normal(0.0, sd * math.sqrt(1.0 - phi * phi), N)
    xi = np.empty(N)
    acc = 0.0
    for k in range(N):
        acc = phi * acc + drive[k]
        xi[k] = acc
    b["model"] = np.asarray(b["model"]) + xi
    _, rms = run(b, 2e-5)
    print(seed, rms, rms["map"] / rms["obs"])
    assert rms["map"] <= 1.004 * rms["obs"]


@pytest.mark.parametrize("seed", [0, 1])
def test_op_drift_map_within_a_factor_of_a_joint_kalman_filter(seed: int) -> None:
    b = bench("op", seed)
    _, rms = run(b, 7e-5)
    truth = np.asarray(b["truth"])
    joint = joint_kf(b, q_theta=1e-4, q_node=1e-6, prior=400.0, r=10.0)
    rms_joint = float(np.sqrt(np.mean((joint - truth)[600:] ** 2)))
    print(seed, rms, rms_joint, rms["map"] / rms_joint)
    assert rms_joint < 0.5 * rms["obs"]  # the reference does learn the map
    assert rms["map"] <= 1.2 * rms_joint


def test_estimate_map_stays_in_valid_range() -> None:
    """A map at its bound (±valid_range span) and a model value at the top of valid_range:
    nox/estimate_map is kept within valid_range (issue 15: it reached -1.8e308)."""
    params = Params.create(**{"drift_map.enabled": True})
    lo, hi = params.valid_range
    span = hi - lo
    cfg = MapConfig.from_params(params)
    assert cfg.value_limit == span
    d = cfg.new_map().to_dict()
    d["values"] = [[span] * 5 for _ in range(5)]
    d["counts"] = [[1] * 5 for _ in range(5)]
    pipe = StepPipeline.from_params(params, drift_map=DriftMap.from_dict(d, value_limit=span))
    t = np.arange(50, dtype=np.int64) * 100_000_000
    ones = np.ones(50)
    out = pipe.run_steps(t, hi * ones, hi * ones, 2000.0 * ones, 25.0 * ones)
    _, em = pipe.estimates(out, t + 1, hi * ones)
    assert np.all(em <= hi) and np.all(em >= lo)
    assert lo <= pipe.estimate(hi)[1] <= hi
    d["values"][0][0] = -1e308
    with pytest.raises(ValueError, match=r"values\[0\]\[0\] must be NaN or within"):
        pipe.restore_map({"map": d})
    assert pipe.learner is not None and pipe.learner.map.values[0, 0] > 0  # unchanged


@pytest.mark.parametrize("name,value", [
    ("drift_map.max_var", 1e300), ("drift_map.initial_var", 1e300),
    ("drift_map.measurement_var", 0.0), ("drift_map.measurement_var", 1e-300),
    ("drift_map.process_var", 1e300), ("drift_map.max_var", math.inf),
])
def test_variance_domains_refuse_what_cannot_work(name: str, value: float) -> None:
    """The issue-15 reproducer (max_var = initial_var = 1e300) is outside the domain now, with
    the reason; every value inside it keeps the map bounded (test_drift_map)."""
    with pytest.raises(ValueError, match=name.split(".")[1]):
        Params.create(**{"drift_map.enabled": True, name: value})
