"""identify: the sensor's pole a and delay tau recovered from synthetic step tests with known
ground truth (arrays following eq. 1-2, and synthetic bags end to end)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _arrays import continuous_bench, paper_bench

from drift_observer.identify import (
    IdentificationError,
    NoExcitationError,
    identify_arrays,
)

PERIOD = 0.1


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("a", "d"), [(0.9, 8), (0.8, 3), (0.95, 12)])
def test_recovers_a_and_delay_of_the_paper_model(seed: int, a: float, d: int) -> None:
    b = paper_bench(seed, a=a, d=d)
    res = identify_arrays(b.model, b.sensor, PERIOD)
    assert abs(res.a - a) <= 0.01
    assert abs(res.tau - d * PERIOD) <= PERIOD
    assert res.delay_steps == d
    assert res.integer_fit.delay_steps == d
    assert res.r2 > 0.99
    assert res.residual_rms == pytest.approx(2.0, rel=0.15)  # the sensor noise
    assert res.a_stderr < 0.005
    assert res.delay_contrast > 0.1


@pytest.mark.parametrize("seed", range(3))
def test_drift_as_slow_sine_does_not_bias(seed: int) -> None:
    b = paper_bench(seed, drift="sine")
    assert np.ptp(b.drift) > 25  # a large drift over the test
    res = identify_arrays(b.model, b.sensor, PERIOD)
    assert abs(res.a - 0.9) <= 0.01
    assert res.delay_steps == 8


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("tau", [0.70, 0.73, 0.78])
def test_subsample_delay_of_a_continuous_sensor(seed: int, tau: float) -> None:
    """Continuous lag + delay, steps at off-grid times: the paper-model delay is the
    continuous one plus the model's zero-order hold (half a step on average); the pole is
    exp(-T/time_constant). The sub-sample fit gets a much closer than whole steps would."""
    m, y = continuous_bench(seed, tau=tau)
    a_true = math.exp(-PERIOD / 0.95)
    res = identify_arrays(m, y, PERIOD)
    assert abs(res.a - a_true) <= 0.003
    assert abs(res.tau - (tau + PERIOD / 2)) <= 0.3 * PERIOD
    whole = identify_arrays(m, y, PERIOD, subsample=False)
    assert abs(res.a - a_true) < abs(whole.a - a_true) + 1e-4


def test_gaps_in_sensor_and_model_are_tolerated() -> None:
    b = paper_bench(1)
    y = b.sensor.copy()
    m = b.model.copy()
    rng = np.random.default_rng(5)
    y[rng.random(y.size) < 0.2] = np.nan
    m[1000:1010] = np.nan
    res = identify_arrays(m, y, PERIOD)
    assert abs(res.a - 0.9) <= 0.01
    assert res.delay_steps == 8
    assert res.n_samples < 0.81 * y.size


def test_noisier_sensor_widens_the_confidence() -> None:
    quiet = identify_arrays(*paper_bench(2, noise=2.0)[:2], PERIOD)
    loud = identify_arrays(*paper_bench(2, noise=30.0)[:2], PERIOD)
    assert loud.a_stderr > 5 * quiet.a_stderr
    assert loud.excitation_snr < quiet.excitation_snr / 5
    assert abs(loud.a - 0.9) <= 4 * loud.a_stderr + 0.002


def _flat(n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return np.full(n, 300.0), 320.0 + rng.normal(0.0, 2.0, n)


def test_refuses_a_constant_model() -> None:
    m, y = _flat()
    with pytest.raises(NoExcitationError, match="no steps"):
        identify_arrays(m, y, PERIOD)


def test_refuses_a_slow_model_without_steps() -> None:
    n = 3000
    k = np.arange(n)
    rng = np.random.default_rng(1)
    m = 300.0 + 50.0 * np.sin(2 * np.pi * k / 3000.0)
    y = 20 + 300.0 + 50.0 * np.sin(2 * np.pi * (k - 8) / 3000.0) + rng.normal(0, 2, n)
    with pytest.raises(NoExcitationError, match="not enough excitation"):
        identify_arrays(m, y, PERIOD)


def test_refuses_a_step_buried_in_noise() -> None:
    n = 3000
    rng = np.random.default_rng(2)
    m = np.where(np.arange(n) > 1500, 305.0, 300.0)
    y = 320.0 + rng.normal(0.0, 2.0, n)
    with pytest.raises(NoExcitationError):
        identify_arrays(m, y, PERIOD)


def test_refuses_a_sensor_that_does_not_follow_the_model() -> None:
    m = paper_bench(1).model
    y = paper_bench(2).sensor  # another step sequence entirely
    with pytest.raises(IdentificationError):
        identify_arrays(m, y, PERIOD)


def test_bad_arguments() -> None:
    b = paper_bench(0)
    with pytest.raises(ValueError, match="differ in length"):
        identify_arrays(b.model, b.sensor[:-1], PERIOD)
    with pytest.raises(ValueError, match="sample_period"):
        identify_arrays(b.model, b.sensor, 0.0)
    with pytest.raises(ValueError, match="too few"):
        identify_arrays(b.model[:40], b.sensor[:40], PERIOD)
    with pytest.raises(ValueError, match="no valid model"):
        identify_arrays(np.full(100, np.nan), b.sensor[:100], PERIOD)
