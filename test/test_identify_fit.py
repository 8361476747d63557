"""The per-sample identify core (drift_observer.tools.identify_fit, issue 25 §2-§3) recovers known
a and tau from sensors on and off the grid, with a global or an operating-point drift.

The data are generated here, independently of the fit: the truth held backward on the 0.1 s
grid, delayed by tau and lagged on a 1 ms grid (exact exponential steps), the sensor read at
its own (1 ms-rounded) times.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from _reference_kf import reference_filter
from scipy.signal import lfilter

from drift_observer.cli import main
from drift_observer.core.params import Params
from drift_observer.io.bags import read_series
from drift_observer.tools import identify_fit as proto
from drift_observer.tools.grid import load_grid
from drift_observer.tools.identify import NoExcitationError

FloatArray = npt.NDArray[np.float64]


def _cli(argv: list[str]) -> dict[str, Any]:
    """``drift-observer ARGV --json`` in this process; its JSON output."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main([*argv, "--json"]) == 0, argv
    out: dict[str, Any] = json.loads(buf.getvalue())
    return out
P = 0.1
N = 3000  # 300 s


def _engine(rng: np.random.Generator) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Operating point dwelling 1-4 s at random points, the model's level following it (NOx
    rises with speed and load, so the drift of an operating point steps with the model)."""
    speed_l: list[float] = []
    fuel_l: list[float] = []
    while len(speed_l) < N:
        dwell = int(rng.integers(10, 40))
        speed_l += [float(rng.uniform(1000.0, 3000.0))] * dwell
        fuel_l += [float(rng.uniform(5.0, 45.0))] * dwell
    speed, fuel = np.array(speed_l[:N]), np.array(fuel_l[:N])
    level = 100.0 + 0.1 * (speed - 1000.0) + 6.0 * (fuel - 5.0)
    m = level * rng.uniform(0.8, 1.2) + rng.normal(0.0, 1.0, N)
    return m, speed, fuel


def _op_drift(speed: FloatArray, fuel: FloatArray, rng: np.random.Generator) -> FloatArray:
    """A drift on the default 5 x 5 map (bilinear, written here) plus ageing."""
    sb = np.array([1000.0, 1500.0, 2000.0, 2500.0, 3000.0])
    fb = np.array([5.0, 15.0, 25.0, 35.0, 45.0])
    nodes = rng.uniform(-25.0, 25.0, (5, 5))
    i = np.clip(np.searchsorted(sb, speed, side="right") - 1, 0, 3)
    j = np.clip(np.searchsorted(fb, fuel, side="right") - 1, 0, 3)
    fs = (speed - sb[i]) / (sb[i + 1] - sb[i])
    ff = (fuel - fb[j]) / (fb[j + 1] - fb[j])
    out: FloatArray = ((1 - fs) * (1 - ff) * nodes[i, j] + fs * (1 - ff) * nodes[i + 1, j]
                       + (1 - fs) * ff * nodes[i, j + 1] + fs * ff * nodes[i + 1, j + 1])
    return out + 20.0 * np.arange(N) * P / 3600.0


def _sensor(truth: FloatArray, a: float, tau: float, times: FloatArray) -> FloatArray:
    """Noise-free sensor at ``times`` (s, multiples of 1 ms): lag of the delayed truth."""
    fine = np.arange(1, (N - 1) * 100 + 1) * 1e-3
    src = np.ceil(np.round((fine - tau) / P, 9)).astype(np.int64)  # held backward
    u = truth[np.clip(src, 0, N - 1)]
    e = math.exp(-1e-3 / (-P / math.log(a)))
    x = lfilter([1.0 - e], [1.0, -e], u, zi=[e * truth[0]])[0]
    out: FloatArray = x[np.round(times * 1000.0).astype(np.int64) - 1]
    return out


def _times(rate: float, phase: float, jitter: float, rng: np.random.Generator) -> FloatArray:
    t = np.arange(0.0, (N - 1) * P, 1.0 / rate) + phase
    if jitter:
        t = t + rng.uniform(-jitter, jitter, t.size)
    t = np.round(t, 3)
    out: FloatArray = t[(t >= 1e-3) & (t <= (N - 1) * P)]
    return out


def _bench(seed: int, a: float, tau: float, rate: float, phase: float, jitter: float,
           op: bool, noise: float = 3.0) -> dict[str, FloatArray]:
    rng = np.random.default_rng(seed)
    m, speed, fuel = _engine(rng)
    theta = (_op_drift(speed, fuel, rng) if op
             else 20.0 + np.cumsum(rng.normal(0.0, 0.05, N)))
    t = _times(rate, phase, jitter, rng)
    y = _sensor(m + theta, a, tau, t) + rng.normal(0.0, noise, t.size)
    return {"model": m, "sensor": y, "times": t, "speed": speed, "fuel": fuel}


def _fit(b: dict[str, FloatArray], op: bool) -> proto.Identification:
    return proto.identify_arrays(b["model"], b["sensor"], P, sensor_times=b["times"],
                                 speed=b["speed"] if op else None,
                                 fuel_mass=b["fuel"] if op else None)


def test_noise_free_recovery_is_exact_off_the_grid() -> None:
    """Constant drift, no noise: the per-sample model is exact, so is the fit (fractional
    delay 0.63 s, jittered 1 Hz samples)."""
    rng = np.random.default_rng(5)
    m, _, _ = _engine(rng)
    t = _times(1.0, 0.05, 0.03, rng)
    y = _sensor(m + 20.0, 0.85, 0.63, t)
    r = proto.identify_arrays(m, y, P, sensor_times=t)
    assert r.a == pytest.approx(0.85, abs=1e-5)
    assert r.tau == pytest.approx(0.63, abs=1e-4)
    assert r.residual_rms < 1e-3


@pytest.mark.parametrize(("rate", "phase", "jitter", "tau"), [
    (10.0, 0.0, 0.0, 0.6), (10.0, 0.05, 0.03, 0.63), (1.0, 0.05, 0.03, 0.63),
    (1.0, 0.0, 0.0, 0.47)])
def test_global_drift_every_timing(rate: float, phase: float, jitter: float,
                                   tau: float) -> None:
    r = _fit(_bench(1, 0.85, tau, rate, phase, jitter, op=False), op=False)
    assert abs(r.a - 0.85) <= 0.01
    assert abs(r.tau - tau) <= 0.05
    assert abs(r.a - 0.85) <= 5.0 * r.a_stderr + 1e-4  # the error is within its stated band
    assert r.residual_rms == pytest.approx(3.0, rel=0.15)


@pytest.mark.parametrize(("rate", "jitter"), [(10.0, 0.03), (1.0, 0.03)])
def test_operating_point_drift(rate: float, jitter: float) -> None:
    """With a drift on the map's nodes that steps with the model, the op term recovers a
    within 0.005 and tau within 0.05 s; the global drift alone is biased and leaves a larger
    residual."""
    b = _bench(2, 0.9, 0.74, rate, 0.05, jitter, op=True)
    r = _fit(b, op=True)
    assert abs(r.a - 0.9) <= 0.005
    assert abs(r.tau - 0.74) <= 0.05
    assert r.op_nodes == 25
    glob = _fit(b, op=False)
    assert r.residual_rms < 0.8 * glob.residual_rms
    if rate == 10.0:  # the global drift alone is biased (clear at 10 Hz)
        assert abs(glob.tau - 0.74) > 0.02 > 0.01 > abs(r.tau - 0.74)


def test_grid_sensor_matches_its_sample_times() -> None:
    """A sensor on the grid (NaN = no sample, today's arrays) is the same fit as its samples
    given with their times ``k·P``."""
    b = _bench(3, 0.8, 0.4, 10.0, 0.0, 0.0, op=False)
    k = np.round(b["times"] / P).astype(np.int64)
    on_grid = np.full(N, np.nan)
    on_grid[k] = b["sensor"]
    r1 = proto.identify_arrays(b["model"], on_grid, P)
    r2 = _fit(b, op=False)
    assert r1.a == pytest.approx(r2.a, abs=1e-9)
    assert r1.tau == pytest.approx(r2.tau, abs=1e-9)


def test_flat_model_is_refused() -> None:
    t = np.arange(1, N) * P
    with pytest.raises(NoExcitationError):
        proto.identify_arrays(np.full(N, 100.0), np.full(t.size, 120.0), P, sensor_times=t)


def test_whole_step_delays_without_subsample() -> None:
    """``subsample=False`` (today's ``--no-subsample``) fits whole-step delays only."""
    b = _bench(4, 0.85, 0.6, 1.0, 0.05, 0.03, op=False)
    r = proto.identify_arrays(b["model"], b["sensor"], P, sensor_times=b["times"],
                              subsample=False)
    assert r.tau == pytest.approx(0.6, abs=1e-12)
    assert abs(r.a - 0.85) <= 0.01


def test_chain_on_a_jittered_1hz_synth_bench_lands_on_the_reference(tmp_path: Path) -> None:
    """End to end on ``drift-observer synth --sensor-rate 1 --sensor-jitter ...`` (EUDC, a
    0.85, tau 0.6 s, the sensor at its own jittered log times): identify recovers a and tau,
    and identify -> tune -> replay puts ``nox/estimate`` within 1.1x of the RMSE of the
    independent per-sample Kalman filter (test/_reference_kf.py) with the true a and delay and
    its best noise ratio (both scored on every model message after 60 s)."""
    bag, w = tmp_path / "in", tmp_path
    assert main(["synth", str(bag), "--scenario", "eudc", "--duration", "400",
                 "--sensor-rate", "1", "--sensor-phase", "0.35", "--sensor-jitter", "0.05",
                 "--a", "0.85", "--tau", "0.6"]) == 0
    ident = _cli(["identify", str(bag), "--out", str(w / "id.yaml")])
    assert abs(ident["a"] - 0.85) <= 0.01 and abs(ident["tau"] - 0.6) <= 0.1
    assert ident["op_nodes"] > 0 and ident["tau_stderr"] > 0.0
    tune = _cli(["tune", str(bag), "--params", str(w / "id.yaml"), "--out", str(w / "t.yaml")])
    _cli(["replay", str(bag), str(w / "out"), "--params", str(w / "t.yaml")])
    grid = load_grid(bag, Params(), truth_topic=None)
    tm, vm = read_series(bag, "nox/model")
    tt, tv = read_series(bag, "nox/truth")
    te, est = read_series(w / "out", "nox/estimate")
    assert np.array_equal(tt, tm) and np.array_equal(te, tm)
    after = tm >= grid.t_ns[0] + 60 * 10**9
    chain = float(np.sqrt(np.mean((est - tv)[after] ** 2)))
    ts, vs = read_series(bag, "nox/sensor")
    ok = np.isfinite(vs)
    fin = np.isfinite(grid.model)
    step = np.searchsorted(grid.t_ns[fin], tm[after], side="right") - 1
    ref = math.inf
    for rho in np.logspace(-4.0, 0.0, 13):
        theta = reference_filter(grid.t_ns[fin], grid.model[fin], ts[ok], vs[ok], 0.85, rho, 6,
                                 100_000_000, float(tune["initial_drift"]))
        ref = min(ref, float(np.sqrt(np.mean((vm[after] + theta[step] - tv[after]) ** 2))))
    assert chain <= 1.1 * ref, (chain, ref)
