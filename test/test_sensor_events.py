"""Sensor samples at their own time (DESIGN §12): the package's per-sample filter against an
independent one (test/_reference_kf.py), and the grid case bit for bit the steady-state filter."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from _reference_kf import reference_filter, steady_posterior
from scipy.signal import lfilter

from drift_observer.core.estimator import filter_batch, steady_state_covariance
from drift_observer.core.params import Params
from drift_observer.core.pipeline import StepPipeline
from drift_observer.core.sampling import Sampler
from drift_observer.core.sensor_events import SampleCovariance, lag_factor
from drift_observer.io.bags import read_series
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

P = 100_000_000  # 0.1 s
K0 = 17_000_000_000  # first step: an epoch-like grid time index


def bench(n: int, rate: float, phase: float, jitter: float, seed: int = 0,
          dropouts: float = 0.0) -> tuple[np.ndarray, ...]:
    """Steps, model and sensor samples (stamps in ns) of a lagged, delayed, drifting truth."""
    rng = np.random.default_rng(seed)
    t = (K0 + np.arange(n, dtype=np.int64)) * P
    ts_rel = np.arange(0.0, n * 0.1 - 0.2, 1.0 / rate) + phase
    ts_rel = ts_rel + np.clip(rng.normal(0.0, jitter, ts_rel.size), -0.4 / rate, 0.4 / rate)
    ts_rel = np.sort(ts_rel[(ts_rel > 0.0) & (ts_rel < n * 0.1 - 0.1)])
    truth = lambda s: 200.0 + 80.0 * np.sin(s / 3.0) + 40.0 * (np.sin(s / 0.7) > 0)  # noqa: E731
    drift = lambda s: 30.0 * np.sin(s / 20.0)  # noqa: E731
    s_rel = np.arange(n) * 0.1
    model = truth(s_rel) - drift(s_rel) + rng.normal(0.0, 2.0, n)
    y = truth(ts_rel - 0.6) + rng.normal(0.0, 3.0, ts_rel.size)  # delay only; lag irrelevant
    keep = rng.random(ts_rel.size) >= dropouts
    ts = K0 * P + np.round(ts_rel[keep] * 1e9).astype(np.int64)
    return t, model, ts, y[keep]


def run_sampler(params: Params, t: np.ndarray, model: np.ndarray, ts: np.ndarray,
                ys: np.ndarray, cuts: int = 7) -> np.ndarray:
    """The package: Sampler + StepPipeline, fed in ``cuts`` chunks as replay feeds them."""
    sampler = Sampler(params.sample_period, params.sensor_timeout, params.model_timeout)
    pipe = StepPipeline.from_params(params)
    out = []
    edges = [int(t[0]) + (int(t[-1]) + 1 - int(t[0])) * i // cuts for i in range(cuts + 1)]
    for lo, hi in itertools.pairwise(edges):
        mm = (t >= lo) & (t < hi)
        ss = (ts >= lo) & (ts < hi)
        sampler.extend(t[mm], model[mm], ts[ss], ys[ss])
        st = sampler.advance(int(hi) - 1)
        out.append(pipe.run_steps(st.t_ns, st.model, st.sensor, samples=st.samples).drift)
    return np.concatenate(out)


@pytest.mark.parametrize(("rate", "phase", "jitter", "rho"), [
    (10.0, 0.05, 0.03, 1.0),   # 10 Hz, 50 ms phase, jitter
    (10.0, 0.0, 0.01, 0.2),    # 10 Hz near the grid: some on either side of t_k
    (1.0, 0.37, 0.1, 0.05),    # 1 Hz, jittered
    (3.3, 0.0, 0.02, 0.5),     # neither
])
def test_per_sample_filter_equals_the_reference(rate: float, phase: float, jitter: float,
                                                rho: float) -> None:
    params = Params.create(a=0.85, tau=0.6, noise_ratio=rho)
    t, model, ts, ys = bench(1200, rate, phase, jitter, seed=int(rate * 10))
    got = run_sampler(params, t, model, ts, ys)
    ref = reference_filter(t, model, ts, ys, 0.85, rho, params.delay_steps, P)
    assert got.size == t.size
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


def test_dropouts_use_the_exact_gain_and_return_to_the_steady_state() -> None:
    """On the grid with dropouts: P grows over a gap, the next updates use the exact gain
    (as the reference), and P is back at the steady state afterwards."""
    params = Params.create(a=0.9, tau=0.5, noise_ratio=0.5)
    t, model, _, _ = bench(800, 10.0, 0.0, 0.0)
    ys = 150.0 + np.random.default_rng(3).normal(0.0, 2.0, t.size)
    keep = np.ones(t.size, dtype=bool)
    keep[100:140] = False  # a 4 s gap
    keep[300::7] = False
    got = run_sampler(params, t, model, t[keep], ys[keep])
    ref = reference_filter(t, model, t[keep], ys[keep], 0.9, 0.5, params.delay_steps, P)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    # Not the steady-state filter: the gap's first update moves θ̂ more.
    steady = filter_batch(model, np.where(keep, ys, np.nan), 0.9, params.delay_steps, 0.5)
    assert abs(got[140] - steady[140]) > 0.1
    pipe = StepPipeline.from_params(params)
    pipe.run_steps(t[:240], model[:240], np.where(keep, ys, np.nan)[:240])  # 71 steps to settle
    assert pipe.covariance.steady  # back on the steady-state path after the gap


def test_on_the_grid_bit_for_bit_the_steady_state_filter() -> None:
    """One valid sample on every grid time: the steady-state filter of §2, bit for bit, in
    one batch (filter_batch) and in the node's one-step ticks (DriftObserver.step)."""
    params = Params.create(a=0.9, tau=0.75, noise_ratio=1.0)
    t, model, _, _ = bench(2000, 10.0, 0.0, 0.0)
    ys = 180.0 + np.random.default_rng(4).normal(0.0, 2.0, t.size)
    got = run_sampler(params, t, model, t, ys, cuts=1)
    np.testing.assert_array_equal(got, filter_batch(model, ys, 0.9, 8, 1.0))
    pipe = StepPipeline.from_params(params)
    ticks = [pipe.run_steps(t[i:i + 1], model[i:i + 1], ys[i:i + 1]).drift for i in range(300)]
    from drift_observer.core.estimator import DriftObserver
    obs = DriftObserver(0.9, 8, 1.0, max_delay_steps=params.max_delay_steps)
    np.testing.assert_array_equal(np.concatenate(ticks),
                                  [obs.step(m, y) for m, y in zip(model[:300], ys[:300])])
    assert pipe.covariance.steady


@pytest.mark.parametrize(("rate", "phase", "jitter"), [
    (10.0, 0.0, 0.0),    # on the grid: the start is off the steady-state path too
    (1.0, 0.37, 0.1),    # 1 Hz, jittered
])
def test_initial_drift_ratio_is_the_reference_with_that_prior(rate: float, phase: float,
                                                             jitter: float) -> None:
    """``initial_drift_ratio`` r0: P starts at P_ss + diag(r0, 0), the reference with that
    prior to 1e-9, and the filter is back on the steady-state path once P settles. At a
    small rho a start value 40 ppm off is taken over by the first samples, where the
    steady-state start is still far off."""
    rho, r0 = 1e-3, 1e6
    params = Params.create(a=0.85, tau=0.6, noise_ratio=rho, initial_drift=-40.0,
                           initial_drift_ratio=r0)
    t, model, ts, ys = bench(3000, rate, phase, jitter, seed=5)
    got = run_sampler(params, t, model, ts, ys)
    ref = reference_filter(t, model, ts, ys, 0.85, rho, params.delay_steps, P, theta0=-40.0,
                           p0_extra=r0)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    steady = run_sampler(params.replace(initial_drift_ratio=0.0), t, model, ts, ys)
    np.testing.assert_allclose(
        steady, reference_filter(t, model, ts, ys, 0.85, rho, params.delay_steps, P,
                                 theta0=-40.0), rtol=0, atol=1e-9)
    # A sensor that is the model's lag (a = 0.85 at 0.1 s), delayed 0.6 s, plus a constant
    # 25 ppm drift: the vague start has it within a few seconds, the steady one not in 30 s.
    lagged = lfilter([0.15], [1.0, -0.85], np.concatenate((np.full(6, model[0]), model))
                     - model[0], zi=[0.0])[0][: t.size] + model[0]
    y = np.interp(ts, t, lagged) + 25.0 + np.random.default_rng(6).normal(0.0, 1.0, ts.size)
    slow = params.replace(noise_ratio=1e-6)  # steady-state gain: a time constant of minutes
    k = slice(100, 300)  # 10-30 s
    vague_err = np.abs(run_sampler(slow, t, model, ts, y)[k] - 25.0).max()
    steady_err = np.abs(run_sampler(slow.replace(initial_drift_ratio=0.0), t, model, ts,
                                    y)[k] - 25.0).min()
    assert vague_err < 4.0 < 20.0 < steady_err, (vague_err, steady_err)
    pipe = StepPipeline.from_params(params)
    assert not pipe.covariance.steady
    assert pipe.covariance.p11 == pytest.approx(steady_state_covariance(0.85, rho)[0, 0] + r0)
    if rate == 10.0:  # on the grid P settles, and the steady-state path resumes
        pipe.run_steps(t, model, np.interp(t, ts, ys))
        assert pipe.covariance.steady
    pipe.reset(-40.0, 0.0)
    assert pipe.covariance.steady
    pipe.reset(-40.0, 5.0)
    assert pipe.covariance.p11 == pytest.approx(steady_state_covariance(0.85, rho)[0, 0] + 5.0)
    restored = StepPipeline.from_params(params, initial_drift=12.0)  # a checkpoint's θ̂
    assert restored.covariance.steady and restored.drift == 12.0


def test_covariance_pieces() -> None:
    """The steady state is the Riccati fixed point of the reference; the lag is exact."""
    np.testing.assert_allclose(steady_state_covariance(0.85, 0.3), steady_posterior(0.85, 0.3),
                               rtol=1e-12)
    assert lag_factor(0.9, P, P) == 0.9
    assert lag_factor(0.9, 0, P) == 1.0
    assert lag_factor(0.0, 5, P) == 0.0
    assert lag_factor(0.9, P // 2, P) == pytest.approx(math.sqrt(0.9), rel=1e-15)
    # Two half-period predictions with no sample: the mean is the one-period lag.
    cov = SampleCovariance(0.9, 1.0, P)
    xf = cov.predict(2.0, 10.0, 100.0, P // 2)
    xf = cov.predict(2.0, xf, 100.0, P // 2)
    assert xf == pytest.approx(0.9 * 10.0 + 0.1 * 102.0, rel=1e-14)
    assert not cov.steady


def test_late_samples_are_applied_or_counted_never_dropped() -> None:
    s = Sampler(0.1, 1.0)
    s.add_model(0, 1.0)
    s.add_sensor(0, 5.0)
    assert s.advance(2 * P).samples.values.tolist() == [5.0]
    assert s.add_sensor(2 * P - P // 2, 6.0)  # late by half a period: applied next step
    assert not s.add_sensor(P // 2, 7.0)  # late by more than a period: rejected, counted
    s.add_model(3 * P, 1.0)
    st = s.advance(3 * P)
    assert st.samples.values.tolist() == [6.0]
    assert st.samples.t_ns.tolist() == [2 * P + 1]  # just after the last computed step
    c = s.counters
    assert (c.late_sensor, c.late_rejected_sensor, c.sensor_samples) == (2, 1, 2)


# --------------------------------------------------------------------------- synth + replay


def _bag(tmp_path: Path, name: str, **kw: object) -> Path:
    bag = tmp_path / name
    write_scenario_bag(bag, Scenario(**{"scenario": "soi-steps", "duration": 90.0, "seed": 11,
                                        "sensor_timing": "events", **kw}))  # type: ignore[arg-type]
    return bag


def _steps(bag: Path, params: Params) -> tuple[np.ndarray, ...]:
    tm, vm = read_series(bag, "nox/model")
    ts, vs = read_series(bag, "nox/sensor")
    s = Sampler(params.sample_period, params.sensor_timeout, params.model_timeout)
    s.extend(tm, vm, ts, vs)
    st = s.advance(int(max(tm[-1], ts[-1])))
    ok = np.isfinite(st.model)
    fin = np.isfinite(vs)
    return st.t_ns[ok], st.model[ok], st.sensor[ok], ts[fin], vs[fin]


def test_synth_sensor_timing_rate_phase_jitter(tmp_path: Path) -> None:
    """synth --sensor-rate/--sensor-phase/--sensor-jitter: the stamps; on the grid the values
    are the paper's discrete lag of the truth at t_{k-d} exactly (plus noise)."""
    bag = _bag(tmp_path, "b", sensor_rate=2.0, sensor_phase=0.13, sensor_jitter=0.02,
               duration=30.0, warmup=0.0)
    ts, _ = read_series(bag, "nox/sensor")
    start = read_series(bag, "nox/model")[0][0]
    rel = (ts - start) / 1e9 - 0.13 - np.arange(ts.size) / 2.0
    assert ts.size == 60 and 0.005 < np.std(rel) < 0.04 and np.abs(rel).max() <= 0.2 + 1e-9
    grid = _bag(tmp_path, "g", sensor_noise=0.0, duration=20.0, warmup=0.0, jitter=0.0)
    tg, yg = read_series(grid, "nox/sensor")
    tt, truth = read_series(grid, "nox/truth")
    assert np.all(tg % P == 0)
    u = np.interp(tg - 8 * P, tt, truth, left=truth[0])  # jitter 0: truth on the grid times
    x = [u[0]]
    for uk in u[1:]:
        x.append(0.9 * x[-1] + 0.1 * uk)
    np.testing.assert_allclose(yg[1:], x[1:], rtol=0, atol=1e-9)


def test_replay_on_the_grid_is_the_steady_state_filter_bit_for_bit(tmp_path: Path) -> None:
    """A bag whose sensor is on the grid with a valid sample at every step: replay's
    nox/drift is filter_batch of the grid values, bit for bit (today's filter)."""
    bag = _bag(tmp_path, "grid", sensor_rate=10.0, warmup=0.0)
    params = Params()
    replay_bag(bag, tmp_path / "out", params, chunk_messages=10**8)
    t, drift = read_series(tmp_path / "out", "nox/drift")
    t_k, m_k, y_k, _, _ = _steps(bag, params)
    assert np.isfinite(y_k).all()
    np.testing.assert_array_equal(t, t_k)
    np.testing.assert_array_equal(drift, filter_batch(m_k, y_k, 0.9, 8, 1.0))


@pytest.mark.parametrize(("rate", "phase", "jitter"), [(1.0, 0.37, 0.1), (10.0, 0.05, 0.03)])
def test_replay_is_within_1_1_of_the_reference_filter(tmp_path: Path, rate: float,
                                                      phase: float, jitter: float) -> None:
    """A jittered, off-grid sensor (synth --sensor-rate/-phase/-jitter): replay's drift RMSE
    against the truth is within 1.1x of the exact per-sample Kalman filter's that knows the
    true a and delay and has its best noise ratio (it is that filter: ratio 1 to 1e-9)."""
    bag = _bag(tmp_path, "b", sensor_rate=rate, sensor_phase=phase, sensor_jitter=jitter)
    t_k, m_k, _, ts, ys = _steps(bag, Params())
    tt, true = read_series(bag, "nox/true_drift")
    ok = (t_k - t_k[0]) / 1e9 > 20.0
    truth_k = np.interp(t_k, tt, true)

    def rmse(d: np.ndarray) -> float:
        return float(np.sqrt(np.mean((d[ok] - truth_k[ok]) ** 2)))

    rhos = (0.003, 0.01, 0.03, 0.1, 0.3, 1.0)
    refs = [rmse(reference_filter(t_k, m_k, ts, ys, 0.9, r, 8, P)) for r in rhos]
    best = rhos[int(np.argmin(refs))]
    replay_bag(bag, tmp_path / "out", Params.create(noise_ratio=best), chunk_messages=3000)
    t, drift = read_series(tmp_path / "out", "nox/drift")
    np.testing.assert_array_equal(t[: t_k.size], t_k)
    ratio = rmse(drift[: t_k.size]) / min(refs)
    assert ratio <= 1.1 and abs(ratio - 1.0) < 1e-9, (ratio, best, refs)


@pytest.mark.parametrize("jitter", [0.0, 0.1])
def test_live_core_equals_replay_on_a_1_hz_sensor(tmp_path: Path, jitter: float) -> None:
    """The node's sim-time core (ArrivalOrder, /clock at each message's log time before it,
    inputs stamped with it) and replay of the same 1 Hz bag (on the grid, or jittered and
    off it): the same drift at the same steps and the same estimate at every model message
    (model stamps on the grid included: each gets the θ̂ of its own step)."""
    from drift_observer.ros.live import CLOCK, MODEL, SENSOR, ArrivalOrder, LiveObserver

    bag = _bag(tmp_path, "b", sensor_rate=1.0, sensor_phase=0.3 if jitter else 0.0,
               sensor_jitter=jitter, duration=40.0, warmup=3.0, jitter=0.0)
    params = Params.create(noise_ratio=0.05)
    replay_bag(bag, tmp_path / "out", params)
    ref_t, ref_d = read_series(tmp_path / "out", "nox/drift")
    _, ref_e = read_series(tmp_path / "out", "nox/estimate")
    tm, vm = read_series(bag, "nox/model")
    ts, vs = read_series(bag, "nox/sensor")
    assert np.count_nonzero(tm % P == 0) > 300
    msgs = sorted(itertools.chain(((t, SENSOR, v) for t, v in zip(ts.tolist(), vs.tolist())),
                                  ((t, MODEL, v) for t, v in zip(tm.tolist(), vm.tolist()))))
    arrivals = ArrivalOrder(LiveObserver(params))
    received = itertools.count()
    clock = -1
    for t, kind, v in msgs:
        if t != clock:
            arrivals.add(CLOCK, next(received), int(t))
            clock = t
        arrivals.add(kind, next(received), v)
    arrivals.add(CLOCK, next(received), int(max(tm[-1], ts[-1])) + 1_000_000)
    estimates, out = arrivals.process()
    np.testing.assert_array_equal(np.array(out.t_ns), ref_t)
    np.testing.assert_allclose(np.array(out.drift), ref_d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(estimates), ref_e, rtol=0, atol=1e-9)


def test_wall_clock_estimate_uses_the_step_just_past() -> None:
    """Wall clock: a model message received just after t_k, before the step timer ran step
    k, gets θ̂ₖ|ₖ (the step runs first); the step's outputs come with the next tick, once."""
    from drift_observer.ros.live import LiveObserver

    live, ref = LiveObserver(Params()), LiveObserver(Params())
    drift: list[float] = []
    ref_drift: list[float] = []
    for k in range(1, 60):
        t = k * P - 30_000_000
        for obs in (live, ref):
            obs.on_model(t, 80.0)
            obs.on_sensor(t, 100.0 + k % 3)
        ref_drift += ref.tick(k * P).drift  # the timer runs step k before the message below
        est = live.on_model(k * P + 1_000_000, 80.0)  # 1 ms after t_k, the timer late
        ref.on_model(k * P + 1_000_000, 80.0)
        assert est == 80.0 + ref.drift and live.drift == ref.drift
        drift += live.tick(k * P + 2_000_000).drift
    assert drift == ref_drift and len(drift) == 59


@pytest.mark.parametrize("one_by_one", [False, True])
def test_samples_in_no_step_are_counted_unused(one_by_one: bool) -> None:
    """A sample before the first step's interval, or in a step without a model value (the
    model timed out), is in no step: counted ``unused_sensor``, never given to the filter."""
    s = Sampler(0.1, 1.0, model_timeout=0.25)
    s.add_sensor(-P, 1.0)  # before the first model message's step
    s.add_model(P // 2, 1.0)
    got: list[float] = []
    for k in range(1, 9):
        if k <= 2 or k >= 7:
            s.add_model(k * P - 1, 1.0)
        s.add_sensor(k * P - 2, float(k))
        if one_by_one:
            got += s.advance(k * P).samples.values.tolist()
    if not one_by_one:
        got = s.advance(8 * P).samples.values.tolist()
    # Steps 5 and 6 have no model value (timed out 0.25 s after 0.4 s - 1 ns): no step.
    assert got == [1.0, 2.0, 3.0, 4.0, 7.0, 8.0]
    assert (s.counters.sensor_samples, s.counters.unused_sensor) == (6, 3)
