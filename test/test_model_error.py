"""``tune`` under coloured model error (tools/model_error.py): the AR(1) fit finds the colour
the data were made with, and the noise ratio it chooses gives the published estimate an RMS
error within a few per cent of the best ratio, which an independent per-sample filter
(test/_reference_kf.py, none of the package's code) finds against the known truth. With white
model error the choice stays the likelihood's."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _reference_kf import reference_filter
from scipy.signal import lfilter

from drift_observer.tools.tune import TuneResult, tune_arrays

A, D, PERIOD_NS = 0.85, 6, 100_000_000
N = 15_000  # 1500 s at 10 Hz
SKIP = 600


def bench(error: str, rate: float = 10.0, jitter: float = 0.0,
          seed: int = 3) -> dict[str, np.ndarray]:
    """Truth = model + θ - e: θ a random walk, e white or AR(1) (pole 0.9 a step, 2 ppm), the
    sensor through the delay and the exact lag at its own times, 2 ppm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * 0.1
    truth = 300.0 + 120.0 * np.sin(2 * np.pi * t / 97.0) + 60.0 * np.sin(2 * np.pi * t / 13.0)
    theta = 20.0 + np.cumsum(rng.normal(0.0, 0.04, N))
    if error == "ar1":
        phi = 0.9
        e = lfilter([1.0], [1.0, -phi], rng.normal(0.0, 2.0 * math.sqrt(1 - phi * phi), N))
    else:
        e = rng.normal(0.0, 2.0, N)
    model = truth - theta + e
    nominal = np.arange(0.0, (N - 1) * 0.1, 1.0 / rate) + (0.05 if jitter else 0.0)
    nominal = nominal + rng.uniform(-jitter, jitter, nominal.size)
    t_ns = np.sort(np.round(nominal * 1e9).astype(np.int64))
    t_ns = t_ns[(t_ns > 0) & (t_ns <= (N - 1) * PERIOD_NS)]
    u = np.concatenate((np.full(D, truth[0]), truth[: N - D]))
    x = lfilter([1.0 - A], [1.0, -A], u, zi=[A * u[0]])[0]
    k = -(-t_ns // PERIOD_NS)
    lag = A ** ((t_ns - (k - 1) * PERIOD_NS) / PERIOD_NS)
    y = lag * x[k - 1] + (1.0 - lag) * u[k] + rng.normal(0.0, 2.0, k.size)
    return {"model": model, "truth": truth, "t_ns": t_ns, "y": y}


def estimate_rmse(b: dict[str, np.ndarray], rho: float) -> float:
    """RMSE of the published estimate m_k + θ̂_k of the reference filter at ``rho``."""
    steps = np.arange(N, dtype=np.int64) * PERIOD_NS
    th = reference_filter(steps, b["model"], b["t_ns"], b["y"], A, rho, D, PERIOD_NS,
                          theta0=20.0)
    err = (b["model"] + th - b["truth"])[SKIP:]
    return float(np.sqrt(np.mean(err ** 2)))


def best_rmse(b: dict[str, np.ndarray], around: float) -> float:
    """The reference's least RMSE over ratios from 1/100 to 100 times ``around``."""
    return min(estimate_rmse(b, around * 10.0 ** (i / 4)) for i in range(-8, 9))


def tune(b: dict[str, np.ndarray], coloured: bool = True) -> TuneResult:
    return tune_arrays(b["model"], b["y"], A, D, 0.1, sample_times=b["t_ns"] / 1e9,
                       coloured_error=coloured)


@pytest.mark.parametrize(("rate", "jitter"), [(10.0, 0.0), (2.0, 0.03)])
def test_coloured_error_is_found_and_the_choice_is_near_the_best(rate: float,
                                                                 jitter: float) -> None:
    b = bench("ar1", rate, jitter)
    res = tune(b)
    fit = res.model_error
    assert fit is not None and fit.coloured, fit
    assert fit.phi == pytest.approx(0.9, abs=0.06)
    assert fit.error_std == pytest.approx(2.0, rel=0.35)
    assert res.likelihood_noise_ratio != res.noise_ratio
    best = best_rmse(b, res.noise_ratio)
    assert estimate_rmse(b, res.noise_ratio) <= 1.03 * best
    if rate == 10.0:  # the two-term likelihood alone follows the model error: it costs
        assert estimate_rmse(b, res.likelihood_noise_ratio) > 1.05 * best


def test_white_error_keeps_the_likelihood_choice() -> None:
    b = bench("white")
    res = tune(b)
    assert res.model_error is not None and not res.model_error.coloured
    assert res.noise_ratio == res.likelihood_noise_ratio
    plain = tune(b, coloured=False)
    assert plain.model_error is None and plain.noise_ratio == res.noise_ratio
    assert estimate_rmse(b, res.noise_ratio) <= 1.03 * best_rmse(b, res.noise_ratio)
