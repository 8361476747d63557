"""``nox/drift_std`` against independent truth: a synthetic recording with known AR(1) model
error, sensor noise and drift wander (issue 25 §5).

The system, the observer (eq. 5 with its gains from the Riccati recursion iterated here) and
the Lyapunov variance of its error are written out in numpy in this file, not taken from the
package. The band must cover 90-98 % of the steps at ±2σ and match that variance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift_observer.core.drift_std import DriftStd

A, PHI = 0.85, 0.9
Q_THETA, R, AR_VAR = 0.0025, 9.0, 4.0  # ppm²: drift wander per step, sensor, model error
RHO = Q_THETA / R  # the filter's noise ratio (as tune would find it)


def gains(a: float, rho: float) -> tuple[float, float]:
    """Steady-state Kalman gain of the paper's model, the Riccati recursion iterated."""
    f = np.array([[1.0, 0.0], [1.0 - a, a]])
    p = np.eye(2)
    for _ in range(100_000):
        m = f @ p @ f.T + np.diag([rho, 0.0])
        k = m[:, 1] / (m[1, 1] + 1.0)
        new = m - np.outer(k, m[1, :])
        if np.allclose(new, p, rtol=1e-14, atol=0.0):
            break
        p = new
    return float(k[0]), float(k[1])


def simulate(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(drift the sensor saw, θ̂ after each step): θ a random walk, x_k = a x_{k-1} +
    (1 - a)(θ_k - ξ_k) with ξ AR(1), y = x + v; the observer of eq. (5) written out."""
    rng = np.random.default_rng(seed)
    k1, k2 = gains(A, RHO)
    w = rng.normal(0.0, math.sqrt(Q_THETA), n)
    eta = rng.normal(0.0, math.sqrt(AR_VAR * (1.0 - PHI**2)), n)
    v = rng.normal(0.0, math.sqrt(R), n)
    theta, x, xi = 0.0, 0.0, 0.0
    th_hat, x_hat = 0.0, 0.0
    seen, est = np.empty(n), np.empty(n)
    for k in range(n):
        theta += w[k]
        xi = PHI * xi + eta[k]
        x = A * x + (1.0 - A) * (theta - xi)
        x_pred = (1.0 - A) * th_hat + A * x_hat
        e = x + v[k] - x_pred
        th_hat += k1 * e
        x_hat = x_pred + k2 * e
        seen[k], est[k] = theta, th_hat
    return seen, est


def lyapunov_var() -> float:
    """Stationary var(θ - θ̂) of the error [θ - θ̂, x - x̂, ξ]: its covariance recursion (one
    step of the simulation above in error form) iterated to its fixed point."""
    k1, k2 = gains(A, RHO)
    # error after the step = G (F D err + noise) - K v, written from simulate()'s equations
    fd = np.array([[1.0, 0.0, 0.0], [1.0 - A, A, -(1.0 - A) * PHI], [0.0, 0.0, PHI]])
    noise_in = np.array([[1.0, 0.0], [1.0 - A, -(1.0 - A)], [0.0, 1.0]])  # (w, η)
    g = np.array([[1.0, -k1, 0.0], [0.0, 1.0 - k2, 0.0], [0.0, 0.0, 1.0]])
    kv = np.array([k1, k2, 0.0])
    qn = np.diag([Q_THETA, AR_VAR * (1.0 - PHI**2)])
    s = np.zeros((3, 3))
    for _ in range(200_000):
        new = g @ (fd @ s @ fd.T + noise_in @ qn @ noise_in.T) @ g.T + R * np.outer(kv, kv)
        if np.allclose(new, s, rtol=1e-13, atol=0.0):
            break
        s = new
    return float(s[0, 0])


def test_lyapunov_is_the_simulated_error() -> None:
    seen, est = simulate(200_000, seed=11)
    emp = float(np.var((est - seen)[5000:]))
    assert emp == pytest.approx(lyapunov_var(), rel=0.05)


@pytest.mark.parametrize("seed", [1, 2])
def test_band_covers_and_matches_the_lyapunov_variance(seed: int) -> None:
    n = 36_000  # one hour at 10 Hz
    seen, est = simulate(n, seed)
    ds = DriftStd(A, RHO)  # the default window (1000 updates)
    std = ds.run(0.0, est, np.ones(n, dtype=bool))
    skip = 3000
    err = (est - seen)[skip:]
    band = std[skip:]
    cov = float(np.mean(np.abs(err) <= 2.0 * band))
    assert 0.90 <= cov <= 0.98, cov
    assert float(np.median(band**2)) == pytest.approx(lyapunov_var(), rel=0.2)
    ratio = math.sqrt(float(np.mean(band**2) / np.mean(err**2)))
    assert 0.9 <= ratio <= 1.4, ratio
