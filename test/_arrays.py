"""Small generators of step-grid data following the paper's sensor model (eq. 1-2), for the
tuning tools' tests: pure delay + discrete first-order pole + unknown slowly varying drift."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.signal import lfilter


class Bench(NamedTuple):
    model: np.ndarray
    sensor: np.ndarray
    truth: np.ndarray
    drift: np.ndarray


def step_levels(rng: np.random.Generator, n: int, lo: int = 100, hi: int = 200) -> np.ndarray:
    """Piecewise-constant NOx (ppm): a new level every lo..hi steps (a SOI step test)."""
    out = np.empty(n)
    k, level = 0, 300.0
    while k < n:
        length = int(rng.integers(lo, hi))
        out[k : k + length] = level
        k += length
        level = float(rng.uniform(100.0, 600.0))
    return out


def paper_bench(
    seed: int,
    n: int = 3000,
    a: float = 0.9,
    d: int = 8,
    noise: float = 2.0,
    drift: str = "rw",
    sigma_w: float = 0.05,
    truth: np.ndarray | None = None,
) -> Bench:
    """Eq. (1): theta random walk (or a slow sine), ``m = truth - theta``,
    ``x_f,k = a x_f,k-1 + (1-a) truth_{k-d}``, ``y = x_f + v``."""
    rng = np.random.default_rng(seed)
    tr = step_levels(rng, n) if truth is None else truth
    if drift == "rw":
        theta = 20.0 + np.cumsum(rng.normal(0.0, sigma_w, n))
    else:
        k = np.arange(n)
        theta = 20.0 + 15.0 * np.sin(2 * np.pi * k / 2000.0)
    model = tr - theta
    u = np.concatenate((np.full(d, tr[0]), tr))[:n]
    x = lfilter([1.0 - a], [1.0, -a], u - u[0]) + u[0]
    y = x + rng.normal(0.0, noise, n)
    return Bench(model, y, tr, theta)


def continuous_bench(
    seed: int, duration: float = 300.0, time_constant: float = 0.95, tau: float = 0.75,
    noise: float = 2.0, period: float = 0.1, fine: int = 100,
) -> tuple[np.ndarray, np.ndarray]:
    """A continuous first-order lag plus continuous delay simulated ``fine`` times faster than
    the grid, with steps at arbitrary (off-grid) times, sampled onto the grid."""
    rng = np.random.default_rng(seed)
    dt = period / fine
    n = round(duration / dt)
    tr = step_levels(rng, n, 10 * fine, 20 * fine)
    t = np.arange(n) * dt
    theta = 20.0 + 15.0 * np.sin(2 * np.pi * t / 200.0)
    dn = round(tau / dt)
    u = np.concatenate((np.full(dn, tr[0]), tr))[:n]
    al = np.exp(-dt / time_constant)
    x = lfilter([1.0 - al], [1.0, -al], u - u[0]) + u[0]
    g = np.arange(0, n, fine)
    return (tr - theta)[g], x[g] + rng.normal(0.0, noise, g.size)


def lagged_sensor(truth: np.ndarray, a: float, d: int) -> np.ndarray:
    """The sensor of the paper's model (eqs. 1-2) on the step grid, written independently:
    y_k = a y_k-1 + (1 - a) truth_{k-d}, starting in steady state (no noise)."""
    y = np.empty(truth.size)
    prev = truth[0]
    for k in range(truth.size):
        prev = a * prev + (1.0 - a) * truth[max(k - d, 0)]
        y[k] = prev
    return y
