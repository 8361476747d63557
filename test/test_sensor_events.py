"""Sensor samples at their own time (DESIGN §12): the package's per-sample filter against an
independent one (test/_reference_kf.py), and the grid case bit for bit the steady-state filter."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from _reference_kf import reference_filter, steady_posterior

from drift_observer.core.estimator import filter_batch, steady_state_covariance
from drift_observer.core.params import Params
from drift_observer.core.pipeline import StepPipeline
from drift_observer.core.sampling import Sampler
from drift_observer.core.sensor_events import SampleCovariance, lag_factor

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
