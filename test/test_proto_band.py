"""benchmarks/proto_band.py against synthetic ground truth (no /work/shared data needed).

The simulated system is the paper's (eqs. 1-4) with AR(1) model error, white sensor noise and a
random-walk drift, filtered by the fixed-gain observer of eq. (5) written out here in a few
lines (not the package's code). Its true steady-state error variance is the Lyapunov solution
(A1)-(A4) of proto_band's docstring, checked here against the simulation's empirical variance
and against an independent brute-force propagation of the 4-state error covariance.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import proto_band as pb

from drift_observer.core.drift_std import DriftStd
from drift_observer.core.estimator import steady_state_gain

A, RHO = 0.85, 0.01


def simulate(q_theta: float, r: float, q_phi: float, phi: float, n: int, seed: int,
             start_error: float = 0.0, rho: float = RHO) -> tuple[np.ndarray, np.ndarray]:
    """(θ, θ̂) of the fixed-gain filter on the system with AR(1) model error."""
    rng = np.random.default_rng(seed)
    k1, k2 = steady_state_gain(A, rho)
    wt = rng.normal(0.0, math.sqrt(q_theta), n)
    eta = rng.normal(0.0, math.sqrt(q_phi), n)
    v = rng.normal(0.0, math.sqrt(r), n)
    th, s, xi = start_error, 0.0, 0.0
    th_hat, s_hat = 0.0, 0.0
    theta, est = np.empty(n), np.empty(n)
    for k in range(n):
        xi = phi * xi + eta[k]
        s = (1.0 - A) * th + A * s + xi
        th = th + wt[k]
        th_p, s_p = th_hat, (1.0 - A) * th_hat + A * s_hat
        e = s + v[k] - s_p
        th_hat, s_hat = th_p + k1 * e, s_p + k2 * e
        theta[k], est[k] = th, th_hat
    return theta, est


def brute_force_var(q_theta: float, r: float, q_phi: float, phi: float) -> float:
    """Posterior var of θ - θ̂ by iterating the joint covariance of (x, x̂, ξ) to steady state."""
    k1, k2 = steady_state_gain(A, RHO)
    # z = [θ, s, ξ, θ̂, ŝ]; one step, noises (w_θ, η, v).
    F = np.zeros((5, 5))
    F[0, 0] = 1.0
    F[1, :3] = [1.0 - A, A, phi]
    F[2, 2] = phi
    pred = np.array([[1.0, 0.0], [1.0 - A, A]])
    K = np.array([k1, k2])
    # x̂ = pred x̂_prev + K (s_new + v - [0 1] pred x̂_prev)
    F[3:, 3:] = pred - np.outer(K, pred[1])
    F[3:, :3] = np.outer(K, F[1, :3])
    G = np.zeros((5, 3))
    G[0, 0] = 1.0
    G[1, 1] = G[2, 1] = 1.0
    G[3:, 1] = K
    G[3:, 2] = K
    # θ_new = θ + w uses the previous θ in s: F row 1 takes θ_prev, matching the simulation.
    Qn = np.diag([q_theta, q_phi, r])
    P = np.zeros((5, 5))
    for _ in range(20000):
        P = F @ P @ F.T + G @ Qn @ G.T
    t = np.array([1.0, 0.0, 0.0, -1.0, 0.0])
    return float(t @ P @ t)


@pytest.mark.parametrize("phi", [0.0, 0.9])
def test_lyapunov_matches_brute_force(phi: float) -> None:
    q = (0.0025, 9.0, 0.4, 0.0)  # q_theta, r, q_phi, q_nu
    _, g, _ = pb.augmented_columns(A, RHO, phi)
    assert float(g @ np.array(q)) == pytest.approx(brute_force_var(0.0025, 9.0, 0.4, phi),
                                                   rel=1e-6)


def test_white_terms_equal_drift_std_weights() -> None:
    """At φ = 0 the columns are DriftStd's (L1)-(L4): the same fitted variance for a ĉ."""
    from drift_observer.core.drift_std import als_weights

    h, g, lam = pb.augmented_columns(A, RHO, 0.0, 0.6)
    w, _, g_r, lam0 = als_weights(A, RHO)
    assert lam == pytest.approx(lam0)
    assert g[1] == pytest.approx(g_r)
    # DriftStd's variance of a noise mix it models exactly (q_theta, white q_f, r).
    q = np.array([0.003, 9.0, 0.2, 0.0])
    assert float(w @ (h @ q)) == pytest.approx(float(g @ q), rel=1e-9)


@pytest.fixture(scope="module")
def ar1_run() -> tuple[np.ndarray, np.ndarray, float]:
    phi, q_phi = 0.9, 0.4 * (1.0 - 0.9 ** 2)
    theta, est = simulate(0.0025, 9.0, q_phi, phi, 40000, seed=1)
    _, g, _ = pb.augmented_columns(A, RHO, phi)
    true_std = math.sqrt(float(g @ np.array([0.0025, 9.0, q_phi, 0.0])))
    return theta, est, true_std


def test_true_std_is_the_simulated_error(ar1_run: tuple[np.ndarray, np.ndarray, float]) -> None:
    theta, est, true_std = ar1_run
    assert float(np.std((est - theta)[2000:])) == pytest.approx(true_std, rel=0.05)


def test_band_converges_to_true_std(ar1_run: tuple[np.ndarray, np.ndarray, float]) -> None:
    theta, est, true_std = ar1_run
    band = pb.BandStd(A, RHO, 2000).run(0.0, est, np.ones(est.size, dtype=bool))
    late = band[10000:]
    assert float(np.median(late)) == pytest.approx(true_std, rel=0.08)
    err = (est - theta)[10000:]
    cov = float(np.mean(np.abs(err) <= 2.0 * late))
    assert 0.92 <= cov <= 0.98
    # The product's DriftStd (an AR(1) model-error term since issue 25 §5) gets it too; the
    # white-noise fit it had before was narrower under the same error.
    today = DriftStd(A, RHO, 2000).run(0.0, est, np.ones(est.size, dtype=bool))[10000:]
    assert float(np.median(today)) == pytest.approx(true_std, rel=0.08)


def test_white_noise_band_is_the_true_std() -> None:
    _, est = simulate(0.0025, 9.0, 0.0, 0.0, 20000, seed=2)
    _, g, _ = pb.augmented_columns(A, RHO, 0.0)
    true_std = math.sqrt(float(g @ np.array([0.0025, 9.0, 0.0, 0.0])))
    band = pb.BandStd(A, RHO, 1000).run(0.0, est, np.ones(est.size, dtype=bool))
    assert float(np.median(band[5000:])) == pytest.approx(true_std, rel=0.08)


def test_start_transient_is_covered() -> None:
    """A start error of 30 ppm (θ̂ starts at 0): the band covers it while it decays."""
    rho = 1e-6  # a slow filter: the start error takes ~1000 steps to go
    theta, est = simulate(1e-6, 9.0, 0.0, 0.0, 3000, seed=3, start_error=30.0, rho=rho)
    err = est - theta
    big = np.flatnonzero(np.abs(err) > 3.0)  # the transient, well above the noise
    big = big[big >= 50]
    assert big.size > 200
    band = pb.BandStd(A, rho, 1000).run(0.0, est, np.ones(est.size, dtype=bool))
    assert float(np.mean(np.abs(err[big]) <= 2.0 * band[big])) >= 0.9
    today = DriftStd(A, rho, 1000).run(0.0, est, np.ones(est.size, dtype=bool))
    # DriftStd leaves the transient out of its fit and does not size it (issue 25 §5 left it).
    assert float(np.mean(np.abs(err[big]) <= 2.0 * today[big])) < 0.5


def test_run_equals_step_with_gaps_and_chunks() -> None:
    rng = np.random.default_rng(4)
    n = 3000
    upd = rng.random(n) > 0.02
    moves = np.where(upd, rng.normal(0.0, 0.1, n), 0.0)
    th = np.cumsum(moves)
    a, b = pb.BandStd(A, RHO, 300), pb.BandStd(A, RHO, 300)
    ra = np.concatenate((a.run(0.0, th[:1200], upd[:1200]),
                         a.run(float(th[1199]), th[1200:], upd[1200:])))
    rb = np.empty(n)
    prev = 0.0
    for i in range(n):
        rb[i] = b.step(prev, float(th[i]), bool(upd[i]))
        prev = float(th[i])
    assert np.array_equal(np.isnan(ra), np.isnan(rb))
    ok = np.isfinite(rb)
    np.testing.assert_allclose(ra[ok], rb[ok], rtol=1e-9)
    assert a.to_dict()["complete"] == b.to_dict()["complete"] > 0


def test_checkpoint_round_trip() -> None:
    rng = np.random.default_rng(5)
    th = np.cumsum(rng.normal(0.0, 0.1, 2000))
    a = pb.BandStd(A, RHO, 300)
    a.run(0.0, th, np.ones(th.size, dtype=bool))
    b = pb.BandStd(A, RHO, 300)
    assert b.load_dict(a.to_dict())
    # Restored, b refits on the latest statistics (a holds its last REFIT-th fit).
    assert b.value == pytest.approx(a.value, rel=0.05)
    a.restart()  # the restored observer starts a new innovation sequence
    more = th[-1] + np.cumsum(rng.normal(0.0, 0.1, 500))
    ra = a.run(float(th[-1]), more, np.ones(more.size, dtype=bool))
    rb = b.run(float(th[-1]), more, np.ones(more.size, dtype=bool))
    np.testing.assert_allclose(ra[-100:], rb[-100:], rtol=1e-9)
    assert not pb.BandStd(0.8, RHO, 300).load_dict(a.to_dict())
    assert not b.load_dict({"a": A})
