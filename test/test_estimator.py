"""The estimator core against independent truth: DARE, the Riccati recursion (eq. 6), mpmath,
filterpy's Kalman filter, and synthetic data with a known drift."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from drift_observer.core import estimator as est
from drift_observer.core.estimator import (
    DriftObserver,
    filter_batch,
    innovation_variance,
    steady_state_covariance,
    steady_state_gain,
    tau_to_steps,
)

# --------------------------------------------------------------------------- references


def system(a: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, C of eq. (2)."""
    return (
        np.array([[1.0, 0.0], [1.0 - a, a]]),
        np.array([0.0, 1.0 - a]),
        np.array([[0.0, 1.0]]),
    )


def dare_gain_cov(a: float, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Gain and posterior covariance from scipy's DARE (sigma_v^2 = 1)."""
    A, _, C = system(a)
    Q = np.diag([rho, 0.0])
    M = scipy.linalg.solve_discrete_are(A.T, C.T, Q, np.array([[1.0]]))  # prior P
    K = (M @ C.T / (C @ M @ C.T + 1.0)).ravel()
    P = (np.eye(2) - np.outer(K, C)) @ M
    return K, P


def riccati_iterate(a: np.ndarray, rho: np.ndarray, iters: int) -> tuple[np.ndarray, ...]:
    """Eq. (6a)-(6c) iterated (vectorised over parameter pairs) from P = I."""
    n = a.size
    p1, p2, p4 = np.ones(n), np.zeros(n), np.ones(n)
    b = 1.0 - a
    for _ in range(iters):
        # (6a): M = A P A^T + Q
        m1 = p1 + rho
        m2 = b * p1 + a * p2
        m4 = b * (b * p1 + a * p2) + a * (b * p2 + a * p4)
        # (6b), (6c)
        s = m4 + 1.0
        k1, k2 = m2 / s, m4 / s
        p1, p2, p4 = m1 - k1 * m2, (1.0 - k2) * m2, (1.0 - k2) * m4
    return k1, k2, p1, p2, p4


def mp_gain(a: float, rho: float) -> tuple[mpmath.mpf, mpmath.mpf]:
    """The fixed point of eq. (6) itself, solved by Newton's method in 50-digit arithmetic.

    Unknowns: the prior covariance M = [[m1, m2], [m2, m4]]; equation: one pass of
    (6c) then (6a) maps M to itself. Starts from scipy's DARE; independent of the quartic.
    """
    A, _, C = system(a)
    M0 = scipy.linalg.solve_discrete_are(A.T, C.T, np.diag([rho, 0.0]), np.array([[1.0]]))
    with mpmath.workdps(50):
        a_, r_ = mpmath.mpf(a), mpmath.mpf(rho)
        b_ = 1 - a_

        def residual(m1: mpmath.mpf, m2: mpmath.mpf, m4: mpmath.mpf) -> list[mpmath.mpf]:
            s = m4 + 1
            k1, k2 = m2 / s, m4 / s
            p1, p2, p4 = m1 - k1 * m2, (1 - k2) * m2, (1 - k2) * m4  # (6c)
            n1 = p1 + r_  # (6a)
            n2 = b_ * p1 + a_ * p2
            n4 = b_ * (b_ * p1 + a_ * p2) + a_ * (b_ * p2 + a_ * p4)
            return [n1 - m1, n2 - m2, n4 - m4]

        m1, m2, m4 = mpmath.findroot(
            residual, (mpmath.mpf(M0[0, 0]), mpmath.mpf(M0[0, 1]), mpmath.mpf(M0[1, 1])),
            tol=mpmath.mpf(10) ** -45, maxsteps=200,
        )
        assert max(abs(r) for r in residual(m1, m2, m4)) < mpmath.mpf(10) ** -40
        return m2 / (m4 + 1), m4 / (m4 + 1)


A_GRID = np.concatenate([np.linspace(0.0, 0.99, 34), [0.995, 0.999]])
RHO_GRID = np.logspace(-6, 4, 41)


# --------------------------------------------------------------------------- the gain


def test_gain_matches_dare_on_dense_grid() -> None:
    worst = 0.0
    for a in A_GRID:
        for rho in RHO_GRID:
            k = np.array(steady_state_gain(float(a), float(rho)))
            ref, _ = dare_gain_cov(float(a), float(rho))
            worst = max(worst, float(np.max(np.abs(k - ref) / np.abs(ref))))
    assert worst <= 1e-9


@settings(max_examples=300, deadline=None)
@given(
    a=st.floats(0.0, 0.999),
    log_rho=st.floats(-6.0, 4.0),
)
def test_gain_matches_dare_random(a: float, log_rho: float) -> None:
    rho = 10.0**log_rho
    k = np.array(steady_state_gain(a, rho))
    ref, _ = dare_gain_cov(a, rho)
    np.testing.assert_allclose(k, ref, rtol=1e-9, atol=0)


def test_gain_is_the_fixed_point_of_the_riccati_recursion() -> None:
    aa, rr = np.meshgrid(np.linspace(0.0, 0.95, 20), np.logspace(-2, 4, 25))
    a, rho = aa.ravel(), rr.ravel()
    k1, k2, *_ = riccati_iterate(a, rho, 20000)
    for i in range(a.size):
        g = steady_state_gain(float(a[i]), float(rho[i]))
        assert g[0] == pytest.approx(k1[i], rel=1e-9)
        assert g[1] == pytest.approx(k2[i], rel=1e-9)


@pytest.mark.parametrize(
    ("a", "rho"),
    [
        (0.0, 1e-12), (0.0, 1.0), (0.0, 1e8), (0.5, 1e-12), (0.999999, 1e-12),
        (0.999999, 1.0), (0.999999, 1e8), (1e-12, 1e-6), (0.9, 1.0), (0.9, 2.0),
        (0.999, 1e-6), (0.999, 1e4), (0.3, 3e-9),
    ],
)
def test_gain_full_precision_at_the_ends(a: float, rho: float) -> None:
    k1, k2 = steady_state_gain(a, rho)
    ref1, ref2 = mp_gain(a, rho)
    assert math.isfinite(k1) and math.isfinite(k2)
    assert k1 == pytest.approx(float(ref1), rel=1e-13)
    assert k2 == pytest.approx(float(ref2), rel=1e-13)
    # eq. (22a) holds at the true fixed point (checked in 50 digits: 1 - k2 cancels in floats)
    assert float(ref1) == pytest.approx(float(mpmath.sqrt(rho * (1 - ref2))), rel=1e-13)
    assert 0.0 < k2 < 1.0


@pytest.mark.parametrize("a", [0.0, 0.5, 0.9, 1.0 - 1e-15])
@pytest.mark.parametrize("rho", [1e-300, 1e-30, 1e30, 1e300])
def test_gain_finite_far_outside_the_tested_range(a: float, rho: float) -> None:
    k1, k2 = steady_state_gain(a, rho)
    P = steady_state_covariance(a, rho)
    assert math.isfinite(k1) and math.isfinite(k2) and np.all(np.isfinite(P))
    assert 0.0 <= k2 <= 1.0 and k1 > 0.0
    # monotone in rho (to the last few ulps)
    assert k2 <= steady_state_gain(a, rho * 10 if rho < 1e300 else rho)[1] * (1 + 1e-15)


def test_paper_fig6_example_and_the_erratum() -> None:
    """a = 0.9, sigma_v^2 = 1, sigma_w^2 in {1, 2} (the paper's Fig. 6)."""
    k1, k2 = steady_state_gain(0.9, 1.0)
    assert (round(k1, 6), round(k2, 6)) == (0.832120, 0.307576)
    k1b, k2b = steady_state_gain(0.9, 2.0)
    ref, _ = dare_gain_cov(0.9, 2.0)
    np.testing.assert_allclose([k1b, k2b], ref, rtol=1e-12)

    def printed_closed_form(a: float, rho: float) -> tuple[float, float]:
        # Iterate the printed eqs. (21) and (22b) to their own fixed point.
        k2 = 0.5
        for _ in range(10000):
            s = (1 - a) * math.sqrt(rho / (1 - k2) * (1 + a - a * k2) + a * a * k2)
            k2 = s / (s + 1)
        return math.sqrt((1 - k2) * rho), k2

    p1, p2 = printed_closed_form(0.9, 1.0)
    assert (round(p1, 4), round(p2, 4)) == (0.9339, 0.1279)
    assert abs(p2 - k2) > 0.1  # the printed closed form is not the fixed point of eq. (6)

    # The corrected eq. (19)/(21): a^2 k2 stands outside the square root,
    # s = (1-a)(1+a-a k2) sqrt(rho/(1-k2)) + a^2 k2; with (22b) its fixed point is the truth.
    for rho in (1.0, 2.0):
        a, q = 0.9, 0.5
        for _ in range(20000):
            s = (1 - a) * (1 + a - a * q) * math.sqrt(rho / (1 - q)) + a * a * q
            q = s / (s + 1)
        assert q == pytest.approx(steady_state_gain(a, rho)[1], rel=1e-12)
    # The printed (23a) takes the square root of (1 + a k2/(1-a)) too; the truth does not.
    P = steady_state_covariance(0.9, 1.0)
    printed_23a = math.sqrt(1.0 / (1 - k2) * (1 + 0.9 * k2 / 0.1))
    assert P[0, 0] == pytest.approx(math.sqrt(1.0 / (1 - k2)) * (1 + 0.9 * k2 / 0.1), rel=1e-12)
    assert abs(P[0, 0] - printed_23a) > 2.0
    assert (round(P[0, 0], 6), round(printed_23a, 4)) == (4.528419, 2.3328)


# --------------------------------------------------------------------------- covariance


def test_covariance_matches_dare_and_recursion() -> None:
    worst = 0.0
    for a in A_GRID:
        for rho in RHO_GRID[::2]:
            P = steady_state_covariance(float(a), float(rho))
            _, ref = dare_gain_cov(float(a), float(rho))
            ref = 0.5 * (ref + ref.T)
            worst = max(worst, float(np.max(np.abs(P - ref) / np.abs(ref))))
    assert worst <= 1e-9
    a = np.array([0.9, 0.9, 0.5])
    rho = np.array([1.0, 2.0, 0.1])
    *_, p1, p2, p4 = riccati_iterate(a, rho, 5000)
    for i in range(3):
        P = steady_state_covariance(float(a[i]), float(rho[i]), sigma_v2=2.5)
        np.testing.assert_allclose(
            P / 2.5, [[p1[i], p2[i]], [p2[i], p4[i]]], rtol=1e-10
        )


def test_innovation_variance() -> None:
    a, rho = 0.8, 0.3
    A, _, C = system(a)
    M = scipy.linalg.solve_discrete_are(A.T, C.T, np.diag([rho, 0.0]), np.array([[1.0]]))
    assert innovation_variance(a, rho, 4.0) == pytest.approx(4.0 * (M[1, 1] + 1.0), rel=1e-10)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize("a", [1.0, -0.1, 1.5, math.nan, math.inf, "0.5", None, True])
def test_invalid_a(a: object) -> None:
    with pytest.raises(ValueError, match=r"^a must"):
        steady_state_gain(a, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^a must"):
        DriftObserver(a=a)  # type: ignore[arg-type]


@pytest.mark.parametrize("rho", [0.0, -1.0, math.nan, math.inf])
def test_invalid_noise_ratio(rho: float) -> None:
    with pytest.raises(ValueError, match=r"noise_ratio must be in \(0, inf\)"):
        steady_state_gain(0.9, rho)
    with pytest.raises(ValueError, match="noise_ratio"):
        filter_batch([1.0], [1.0], noise_ratio=rho)


def test_invalid_delay_and_drift() -> None:
    with pytest.raises(ValueError, match="delay_steps must be an integer"):
        DriftObserver(delay_steps=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"delay_steps must be in \[0, 10\]"):
        DriftObserver(delay_steps=11, max_delay_steps=10)
    with pytest.raises(ValueError, match="delay_steps"):
        DriftObserver(delay_steps=-1)
    with pytest.raises(ValueError, match="initial_drift must be finite"):
        DriftObserver(initial_drift=math.nan)
    with pytest.raises(ValueError, match="sigma_v2"):
        steady_state_covariance(0.9, 1.0, sigma_v2=0.0)


def test_tau_to_steps_rounds_halves_up_and_survives_float_error() -> None:
    assert tau_to_steps(0.75, 0.1) == 8  # the paper's case (round() would give 8 too)
    assert tau_to_steps(0.65, 0.1) == 7  # 6.5 -> 7 (round(6.5) == 6)
    assert tau_to_steps(0.6, 0.1) == 6  # 0.6 / 0.1 == 5.999...
    assert tau_to_steps(0.3, 0.1) == 3  # 2.9999999999999996
    assert tau_to_steps(0.05, 0.1) == 1
    assert tau_to_steps(0.0, 0.1) == 0
    assert tau_to_steps(0.04, 0.1) == 0
    with pytest.raises(ValueError, match="tau"):
        tau_to_steps(-0.1, 0.1)
    with pytest.raises(ValueError, match="sample_period"):
        tau_to_steps(0.5, 0.0)


# --------------------------------------------------------------------------- streaming filter


def test_startup_state_and_delay_padding() -> None:
    a, k = 0.8, steady_state_gain(0.8, 1.0)
    obs = DriftObserver(a=a, delay_steps=3, noise_ratio=1.0, initial_drift=2.0)
    theta = obs.step(10.0, 15.0)
    # x0 = [2, 15]; u_0 = m_0 = 10 (padded); prior x_f = 0.2*2 + 0.8*15 + 0.2*10
    xp = (1 - a) * 2.0 + a * 15.0 + (1 - a) * 10.0
    assert theta == pytest.approx(2.0 + k[0] * (15.0 - xp), rel=1e-15)
    assert obs.delayed_model == 10.0
    for m in (20.0, 30.0):
        obs.step(m, None)
        assert obs.delayed_model == 10.0  # still padding with the first model value
    obs.step(40.0, None)
    assert obs.delayed_model == 10.0  # m_{3-3} = m_0
    obs.step(50.0, None)
    assert obs.delayed_model == 20.0  # m_{4-3}
    assert obs.estimate_aligned == pytest.approx(20.0 + obs.drift)

    obs2 = DriftObserver(a=a, delay_steps=0, initial_drift=2.0)
    obs2.step(10.0, math.nan)  # no sensor: x0 = [2, m0 + 2]
    assert obs2.state == pytest.approx((2.0, (1 - a) * 2 + a * 12.0 + (1 - a) * 10.0))


def test_invalid_samples_never_enter_the_state() -> None:
    obs = DriftObserver(a=0.9, delay_steps=2, noise_ratio=1.0)
    for _ in range(5):
        obs.step(100.0, 110.0)
    state = obs.state
    for bad in (math.nan, math.inf, -math.inf):
        assert obs.step(bad, 110.0) == state[0]
        assert obs.state == state
    assert obs.rejected_model == 3
    theta = obs.drift
    for bad_y in (math.nan, math.inf, None):
        assert obs.step(100.0, bad_y) == theta  # prediction only: theta unchanged
    assert obs.rejected_sensor == 2  # None is "no sample", not a rejection
    assert all(math.isfinite(v) for v in obs.state)


def test_retune_keeps_theta_and_history_and_is_atomic() -> None:
    obs = DriftObserver(a=0.9, delay_steps=2, noise_ratio=1.0, max_delay_steps=6)
    for k in range(10):
        obs.step(float(k), float(k) + 5.0)
    theta = obs.drift
    obs.retune(delay_steps=5)
    assert obs.drift == theta
    obs.step(10.0, None)
    assert obs.delayed_model == 5.0  # m_{10-5}, from history already held
    obs.retune(delay_steps=6)
    obs.step(11.0, None)
    assert obs.delayed_model == 5.0
    before = (obs.a, obs.delay_steps, obs.noise_ratio, obs.gain, obs.state)
    with pytest.raises(ValueError, match="noise_ratio"):
        obs.retune(a=0.5, noise_ratio=-1.0)
    with pytest.raises(ValueError, match=r"delay_steps must be in \[0, 6\]"):
        obs.retune(a=0.5, delay_steps=7)
    assert (obs.a, obs.delay_steps, obs.noise_ratio, obs.gain, obs.state) == before
    obs.retune(a=0.5, noise_ratio=4.0)
    assert obs.gain == steady_state_gain(0.5, 4.0)
    assert obs.drift == before[4][0]


def test_matches_filterpy_kalman_filter_in_steady_state() -> None:
    filterpy = pytest.importorskip("filterpy.kalman")
    a, rho, d = 0.85, 0.5, 4
    rng = np.random.default_rng(7)
    n = 400
    m = 200 + 50 * np.sin(np.arange(n) / 20) + rng.normal(0, 3, n)
    y = m + 30 + rng.normal(0, 1, n)
    y[rng.random(n) < 0.2] = np.nan
    obs = DriftObserver(a=a, delay_steps=d, noise_ratio=rho)
    ours = [obs.step(mm, yy) for mm, yy in zip(m, y)]
    A, B, C = system(a)
    kf = filterpy.KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H = A, B.reshape(2, 1), C
    kf.Q, kf.R = np.diag([rho, 0.0]), np.array([[1.0]])
    kf.x = np.array([[0.0], [y[0] if np.isfinite(y[0]) else m[0]]])
    kf.P = steady_state_covariance(a, rho)  # start in steady state: constant gain
    u = np.concatenate([np.full(d, m[0]), m])[:n]
    theirs = []
    for k in range(n):
        kf.predict(u=np.array([[u[k]]]))
        if np.isfinite(y[k]):
            kf.update(np.array([[y[k]]]))
        else:
            kf.P = steady_state_covariance(a, rho)  # our filter keeps the steady-state gain
        theirs.append(float(kf.x[0, 0]))
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)


def test_converges_to_a_known_drift_on_eq1_data() -> None:
    """Sensor from the paper's model, eq. (1): first-order lag a and delay d of the truth."""
    rng = np.random.default_rng(3)
    a, d, n, drift = 0.9, 8, 6000, -37.5
    truth = 400 + 150 * (np.sin(np.arange(n) / 80) > 0) + 20 * np.sin(np.arange(n) / 7)
    lagged = np.empty(n)
    xf = truth[0]
    src = np.concatenate([np.full(d, truth[0]), truth])
    for k in range(n):
        xf = a * xf + (1 - a) * src[k]
        lagged[k] = xf
    sensor = lagged + rng.normal(0, 2.0, n)
    sensor[:200] = np.nan  # warm-up
    model = truth - drift + rng.normal(0, 1.0, n)
    theta = filter_batch(model, sensor, a=a, delay_steps=d, noise_ratio=0.01)
    assert abs(np.mean(theta[-2000:]) - drift) < 0.5
    aligned = np.concatenate([np.full(d, np.nan), model[:-d]]) + theta
    err_aligned = aligned[2000:] - truth[2000 - d : n - d]
    err_model = model[2000:] - truth[2000:]
    assert np.sqrt(np.mean(err_aligned**2)) < 0.1 * np.sqrt(np.mean(err_model**2))


# --------------------------------------------------------------------------- batch == stream


def loop(model: np.ndarray, sensor: np.ndarray, **kw: float) -> tuple[np.ndarray, DriftObserver]:
    obs = DriftObserver(**kw)  # type: ignore[arg-type]
    out = np.array([obs.step(mm, yy) for mm, yy in zip(model.tolist(), sensor.tolist())])
    return out, obs


@st.composite
def signals(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    n = draw(st.integers(1, 3000))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    level = draw(st.floats(0.0, 2000.0))
    m = level + np.cumsum(rng.normal(0, 5, n)) + rng.normal(0, 2, n)
    y = m + draw(st.floats(-300.0, 300.0)) + rng.normal(0, 3, n)
    y[: draw(st.integers(0, n))] = np.nan  # start-up: sensor not valid yet
    y[rng.random(n) < draw(st.floats(0.0, 0.5))] = np.nan
    for _ in range(draw(st.integers(0, 5))):  # gaps
        s = int(rng.integers(0, n))
        y[s : s + int(rng.integers(1, 400))] = np.nan
    y[rng.random(n) < 0.002] = np.inf
    m[: draw(st.integers(0, 5))] = np.nan  # start-up: no model yet
    m[rng.random(n) < draw(st.floats(0.0, 0.05))] = np.nan
    kw = {
        "a": draw(st.floats(0.0, 0.99)),
        "noise_ratio": 10.0 ** draw(st.floats(-4.0, 2.0)),
        "delay_steps": draw(st.integers(0, 30)),
        "initial_drift": draw(st.floats(-100.0, 100.0)),
    }
    return m, y, kw


@settings(max_examples=150, deadline=None)
@given(signals())
def test_batch_equals_streaming(sig: tuple[np.ndarray, np.ndarray, dict[str, float]]) -> None:
    m, y, kw = sig
    ref, obs = loop(m, y, **kw)
    out = filter_batch(m, y, **kw)  # type: ignore[arg-type]
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
    # chunked run() continues exactly where the loop would be
    obs2 = DriftObserver(**kw)  # type: ignore[arg-type]
    parts = [obs2.run(m[i : i + 777], y[i : i + 777]).drift for i in range(0, m.size, 777)]
    np.testing.assert_allclose(np.concatenate(parts), ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(obs2.state, obs.state, rtol=0, atol=1e-9)
    assert (obs2.steps, obs2.updates, obs2.rejected_model, obs2.rejected_sensor) == (
        obs.steps, obs.updates, obs.rejected_model, obs.rejected_sensor
    )


def test_batch_equals_streaming_long_signal_across_chunks() -> None:
    rng = np.random.default_rng(11)
    n = est._CHUNK + 60_000
    t = np.arange(n)
    m = 300 + 120 * np.sin(t / 900) + 60 * (np.sin(t / 53) > 0.3) + rng.normal(0, 4, n)
    y = m + 25 * np.sin(t / 20000) + rng.normal(0, 2, n)
    y[:600] = np.nan
    for s in rng.integers(0, n, 40):
        y[s : s + rng.integers(1, 3000)] = np.nan
    m[:4] = np.nan
    m[rng.random(n) < 1e-4] = np.nan
    kw = {"a": 0.9, "delay_steps": 8, "noise_ratio": 1e-3, "initial_drift": 0.0}
    ref, obs = loop(m, y, **kw)
    o2 = DriftObserver(**kw)  # type: ignore[arg-type]
    res = o2.run(m, y)
    np.testing.assert_allclose(res.drift, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(o2.state, obs.state, rtol=0, atol=1e-9)
    ok = np.isfinite(m)
    assert np.all(np.isnan(res.delayed_model[~ok]))
    # delayed model: m_{k-d} over the compacted (valid-model) sequence, padded with m_0
    mc = m[ok]
    expect = np.concatenate([np.full(8, mc[0]), mc[:-8]])
    np.testing.assert_array_equal(res.delayed_model[ok], expect)


def test_run_continues_after_step_and_vice_versa() -> None:
    rng = np.random.default_rng(5)
    m = 100 + rng.normal(0, 5, 5000)
    y = m + 10 + rng.normal(0, 1, 5000)
    y[1000:1500] = np.nan
    ref, _ = loop(m, y, a=0.7, delay_steps=5, noise_ratio=0.2)
    obs = DriftObserver(a=0.7, delay_steps=5, noise_ratio=0.2)
    a = [obs.step(mm, yy) for mm, yy in zip(m[:100], y[:100])]
    b = obs.run(m[100:4000], y[100:4000]).drift.tolist()
    c = [obs.step(mm, yy) for mm, yy in zip(m[4000:], y[4000:])]
    np.testing.assert_allclose(a + b + c, ref, rtol=0, atol=1e-9)


def test_run_rejects_mismatched_lengths() -> None:
    with pytest.raises(ValueError, match="length"):
        DriftObserver().run([1.0, 2.0], [1.0])


def test_api_edge_cases() -> None:
    assert filter_batch([], []).size == 0
    assert filter_batch(np.full(5, np.nan), np.full(5, np.nan)).tolist() == [0.0] * 5
    np.testing.assert_allclose(filter_batch([100, 101], [110, 111]),
                               filter_batch([100.0, 101.0], [110.0, 111.0]))
    with pytest.raises(ValueError, match=r"model must be a 1-D array.*\(2, 3\)"):
        filter_batch(np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="sensor must be a 1-D array"):
        filter_batch([1.0], ["x"])
    obs = DriftObserver()
    with pytest.raises(ValueError, match="model must be a real number"):
        obs.step("abc")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sensor must be a real number"):
        obs.step(1.0, "x")  # type: ignore[arg-type]
    assert obs.steps == 0 and obs.rejected_model == 0
    with pytest.raises(ValueError, match=r"delay_steps must be in \[0, 100\]"):
        DriftObserver(delay_steps=-1)
    state = obs.state
    obs.retune()  # nothing given: nothing changes
    assert obs.state == state and obs.gain == steady_state_gain(0.9, 1.0)


# --------------------------------------------------------------------------- the invariant


def loop_all(obs: DriftObserver, model: np.ndarray, sensor: np.ndarray) -> tuple[np.ndarray, ...]:
    """Step through the inputs; theta-hat, x_f and the aligned estimate after each step.

    x_f has no value before the start (NaN); from the start on it must be finite, so it is
    returned as 0 before the start and the caller can check that all of it is finite."""
    theta, xf, aligned = [], [], []
    for mm, yy in zip(model.tolist(), sensor.tolist()):
        obs.step(mm, yy)
        theta.append(obs.drift)
        xf.append(obs.state[1] if obs.initialized else 0.0)
        aligned.append(obs.estimate_aligned)
    return np.array(theta), np.array(xf), np.array(aligned)


def counters(obs: DriftObserver) -> tuple[int, ...]:
    return (obs.steps, obs.updates, obs.rejected_steps, obs.rejected_model, obs.rejected_sensor)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("warm", [0, 30])
def test_extreme_finite_inputs_never_poison_the_state(warm: int) -> None:
    """The reported case: (1e308, -1e308) x 20, then 1000 normal steps, left drift NaN forever.
    Now every extreme step is rejected (counted), the state stays finite and the drift
    converges to the truth (sensor = model + 20) as soon as normal input resumes."""
    kw = {"a": 0.9, "delay_steps": 8, "noise_ratio": 1.0}
    model = np.concatenate([np.full(warm, 100.0), np.full(20, 1e308), np.full(1000, 100.0)])
    sensor = np.concatenate([np.full(warm, 120.0), np.full(20, -1e308), np.full(1000, 120.0)])
    obs = DriftObserver(**kw)  # type: ignore[arg-type]
    theta, xf, aligned = loop_all(obs, model, sensor)
    assert np.all(np.isfinite(theta)) and np.all(np.isfinite(xf))
    assert obs.drift == pytest.approx(20.0, abs=1e-9)
    # Before a start, an extreme pair is no safe start; after one, the 20 sensor values and
    # the 20 model values (8 steps later, through the delay line) are rejected.
    assert obs.rejected_steps == (20 if warm == 0 else 28)
    assert np.isnan(aligned[warm : warm + 20]).all()
    # Same answer vectorised, in one call or in chunks, and from filter_batch.
    out = filter_batch(model, sensor, **kw)  # type: ignore[arg-type]
    np.testing.assert_allclose(out, theta, rtol=1e-12, atol=1e-9)
    obs2 = DriftObserver(**kw)  # type: ignore[arg-type]
    parts = [obs2.run(model[i : i + 7], sensor[i : i + 7]) for i in range(0, model.size, 7)]
    np.testing.assert_allclose(np.concatenate([p.drift for p in parts]), theta, atol=1e-9)
    np.testing.assert_array_equal(
        np.isnan(np.concatenate([p.delayed_model + p.drift for p in parts])), np.isnan(aligned)
    )
    assert counters(obs2) == counters(obs)


finite = st.floats(allow_nan=False, allow_infinity=False)  # the whole double range


@st.composite
def attacks(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, dict[str, float], float, float]:
    n = draw(st.integers(1, 40))
    model = draw(st.lists(st.one_of(finite, st.floats(-1e3, 1e3)), min_size=n, max_size=n))
    sensor = draw(st.lists(st.one_of(finite, st.just(math.nan), st.floats(-1e3, 1e3)),
                           min_size=n, max_size=n))
    warm = draw(st.integers(0, 20))
    level = draw(st.floats(0.0, 2000.0))
    truth = draw(st.floats(-300.0, 300.0))
    m = np.concatenate([np.full(warm, level), model])
    y = np.concatenate([np.full(warm, level + truth), sensor])
    kw = {
        "a": draw(st.floats(0.0, 0.95)),
        "noise_ratio": 10.0 ** draw(st.floats(-1.0, 1.0)),
        "delay_steps": draw(st.integers(0, 10)),
        "initial_drift": draw(st.floats(-100.0, 100.0)),
    }
    return m, y, kw, level, truth


def _rounding_envelope(m: np.ndarray, y: np.ndarray, theta: np.ndarray, kw: dict[str, float]
                       ) -> np.ndarray:
    """Per step, the largest magnitude the filter has handled, decayed as its closed loop
    forgets (spectral radius of ``A (I - K C)`` per step): the scale of the rounding error two
    correct implementations may differ by. After inputs of 1e121 the state's transient is a
    sum of two modes of 1e115 that decays and cancels; where it has decayed to 3e72 the loop
    and run() differed by 2e-9 of that value (found by this test on a loaded CI machine), while
    eps x 1e115 is 1e99. Once the transient is gone the envelope is the values' own scale."""
    a, rho, d = kw["a"], kw["noise_ratio"], int(kw["delay_steps"])
    k1, k2 = steady_state_gain(a, rho)
    big_a = np.array([[1.0, 0.0], [1.0 - a, a]])
    closed = big_a @ (np.eye(2) - np.array([[k1], [k2]]) @ np.array([[0.0, 1.0]]))
    lam = float(max(abs(np.linalg.eigvals(closed))))
    am = np.abs(np.where(np.isfinite(m), m, 0.0))
    ay = np.abs(np.where(np.isfinite(y), y, 0.0))
    at = np.abs(theta)
    out = np.empty(theta.size)
    p = 0.0
    for k in range(theta.size):
        p = max(lam * p, at[k], ay[k], float(am[max(0, k - d) : k + 1].max()))
        out[k] = p
    return out


def _assert_close_to_rounding(actual: np.ndarray, desired: np.ndarray, env: np.ndarray) -> None:
    """``actual`` = ``desired`` to 1e-9 (relative and absolute), or to 1e-11 of the rounding
    envelope (:func:`_rounding_envelope`): a real difference is of the values' own size."""
    diff = np.abs(actual - desired)
    tol = 1e-9 * np.abs(desired) + 1e-9 + 1e-11 * env
    bad = np.flatnonzero(~(diff <= tol))
    assert bad.size == 0, (f"{bad.size} steps differ, first {bad[0]}: {actual[bad[0]]!r} vs "
                           f"{desired[bad[0]]!r} (envelope {env[bad[0]]:.3g})")


@pytest.mark.filterwarnings("error")
@settings(max_examples=40, deadline=None)
@given(attacks())
def test_any_finite_input_keeps_the_state_finite_and_recovering(
    case: tuple[np.ndarray, np.ndarray, dict[str, float], float, float],
) -> None:
    """Random finite values across the whole double range, then normal input: step() and
    run()/filter_batch agree (rejections included), the state is finite throughout, no step
    is rejected once the delay line holds normal values again, and the drift converges."""
    m, y, kw, level, truth = case
    n_normal = 40_000
    obs = DriftObserver(**kw)  # type: ignore[arg-type]
    theta, xf, aligned = loop_all(obs, m, y)
    assert np.all(np.isfinite(theta)) and np.all(np.isfinite(xf))
    obs_b = DriftObserver(**kw)  # type: ignore[arg-type]
    res = obs_b.run(m, y)
    env = _rounding_envelope(m, y, theta, kw)
    _assert_close_to_rounding(res.drift, theta, env)
    np.testing.assert_array_equal(np.isnan(res.delayed_model + res.drift), np.isnan(aligned))
    assert counters(obs_b) == counters(obs)
    _assert_close_to_rounding(filter_batch(m, y, **kw), theta, env)  # type: ignore[arg-type]

    # Normal input resumes: the loop and run() (in chunks) go on alike and converge.
    mn, yn = np.full(n_normal, level), np.full(n_normal, level + truth)
    d = int(kw["delay_steps"])
    rej = obs.rejected_steps
    theta_n, _, _ = loop_all(obs, mn[: d + 1], yn[: d + 1])
    rej_flush = obs.rejected_steps
    theta_rest = np.array([obs.step(mm, yy) for mm, yy in zip(mn[d + 1 :], yn[d + 1 :])])
    assert obs.rejected_steps == rej_flush, "a step was rejected after normal input resumed"
    assert rej_flush - rej <= d + 1
    assert np.all(np.isfinite(theta_rest))
    assert obs.drift == pytest.approx(truth, abs=1e-6 * (1.0 + abs(level)))
    batch = np.concatenate([obs_b.run(mn[i : i + 9_000], yn[i : i + 9_000]).drift
                            for i in range(0, n_normal, 9_000)])
    loop = np.concatenate([theta_n, theta_rest])
    env_all = _rounding_envelope(np.concatenate([m, mn]), np.concatenate([y, yn]),
                                 np.concatenate([theta, loop]), kw)
    _assert_close_to_rounding(batch, loop, env_all[m.size :])
    assert counters(obs_b) == counters(obs)


@pytest.mark.filterwarnings("error")
@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(0.0, 0.999), log_rho=st.floats(-4.0, 4.0), d=st.integers(0, 5),
    values=st.lists(finite, min_size=2, max_size=60),
)
def test_no_rejection_once_normal_input_resumes(
    a: float, log_rho: float, d: int, values: list[float]
) -> None:
    """Wide parameter range: whatever finite values came before, after d + 1 normal steps
    no step is rejected (the filter is then the linear, stable recursion of eq. 5)."""
    obs = DriftObserver(a=a, delay_steps=d, noise_ratio=10.0**log_rho)
    half = len(values) // 2
    for mm, yy in zip(values[:half], values[half:]):
        obs.step(mm, yy)
    # Finite (x_f has no value yet if no pair allowed a safe start).
    assert math.isfinite(obs.drift) and (math.isfinite(obs.state[1]) or not obs.initialized)
    for _ in range(d + 1):
        obs.step(500.0, 480.0)
    before = obs.rejected_steps
    for _ in range(300):
        obs.step(500.0, 480.0)
    assert obs.rejected_steps == before
    assert all(math.isfinite(v) for v in obs.state)


@pytest.mark.filterwarnings("error")
def test_huge_initial_drift_and_retune_stay_finite() -> None:
    """A state outside the safe region (a huge initial drift) may only move towards it."""
    obs = DriftObserver(a=0.5, delay_steps=2, noise_ratio=1.0, initial_drift=1e300)
    drift = [obs.step(100.0, 90.0) for _ in range(3000)]
    assert all(math.isfinite(v) for v in drift)
    assert abs(drift[-1]) < 1e-6 * abs(drift[0])
    obs.retune(a=0.99, noise_ratio=1e4)
    for _ in range(20):
        obs.step(1e308, -1.7e308)
    assert all(math.isfinite(v) for v in obs.state)


def test_normal_input_stays_on_the_vectorised_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The certificate does not send ordinary input to the scalar loop (speed)."""
    calls: list[int] = []
    orig = DriftObserver._loop

    def spy(self: DriftObserver, u: np.ndarray, *args: object) -> tuple[float, float]:
        calls.append(u.size)
        return orig(self, u, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(DriftObserver, "_loop", spy)
    rng = np.random.default_rng(2)
    n = 100_000
    m = 300 + 100 * np.sin(np.arange(n) / 500) + rng.normal(0, 3, n)
    y = m + 40 + rng.normal(0, 2, n)
    y[rng.random(n) < 0.3] = np.nan
    y[20_000:30_000] = np.nan
    DriftObserver(a=0.95, delay_steps=8, noise_ratio=0.01).run(m, y)
    assert all(c <= est._SHORT_RUN for c in calls)
    # Control: one extreme value sends its stretch (and only that one) to the loop.
    m[60_000] = 1e300
    DriftObserver(a=0.95, delay_steps=8, noise_ratio=0.01).run(m, y)
    assert len([c for c in calls if c > est._SHORT_RUN]) == 1


@pytest.mark.filterwarnings("error")
def test_helpers_refuse_results_that_overflow() -> None:
    """Finite but extreme arguments: one ValueError, never inf, OverflowError or a warning."""
    with pytest.raises(ValueError, match="tau / sample_period must be below 2"):
        tau_to_steps(1e308, 1e-300)  # the quotient is inf: math.floor raised OverflowError
    assert tau_to_steps(1e6, 1e-3) == 10**9  # was 10**9 + 1 (a relative slack of 1 step)
    assert tau_to_steps(123456.75, 1.0) == 123457 and tau_to_steps(1e6, 1.0) == 10**6
    with pytest.raises(ValueError, match=r"sigma_v2 1e\+308 is too large"):
        steady_state_covariance(0.9, 1.0, 1e308)
    with pytest.raises(ValueError, match=r"sigma_v2 1e\+308 is too large"):
        innovation_variance(0.999, 1e300, 1e308)


@pytest.mark.filterwarnings("error")
def test_long_input_with_sporadic_extremes_equals_the_loop() -> None:
    """Vectorised runs and scalar blocks interleave around extreme values (and a diverging
    stretch of huge but accepted values); the result is the loop's, rejections included."""
    rng = np.random.default_rng(8)
    n = 300_000
    t = np.arange(n)
    m = 300 + 100 * np.sin(t / 700) + rng.normal(0, 3, n)
    y = m + 15 + rng.normal(0, 2, n)
    y[rng.random(n) < 0.2] = np.nan
    y[50_000:51_000] = np.nan
    for i in rng.integers(0, n, 30):
        (m if i % 2 else y)[i] = rng.choice([1e300, -1e308, 1e140, 1.7976931348623157e308])
    m[200_000:200_100] = 1e120  # accepted (inside the safe region), far beyond ordinary
    kw = {"a": 0.9, "delay_steps": 8, "noise_ratio": 0.05}
    ref, obs = loop(m, y, **kw)
    o2 = DriftObserver(**kw)  # type: ignore[arg-type]
    res = np.concatenate([o2.run(m[i : i + 100_000], y[i : i + 100_000]).drift
                          for i in range(0, n, 100_000)])
    assert np.all(np.isfinite(res))
    scale = np.maximum(1.0, np.abs(ref))
    np.testing.assert_array_less(np.abs(res - ref) / scale, 1e-9)
    assert counters(o2) == counters(obs) and obs.rejected_steps > 0
    assert obs.drift == pytest.approx(15.0, abs=2.0)


def test_integers_beyond_the_double_range_are_handled() -> None:
    """Python ints too large for a double: a rejected sample or a ValueError, never an
    OverflowError traceback."""
    obs = DriftObserver()
    obs.step(100.0, 110.0)
    state = obs.state
    assert obs.step(10**400, 110.0) == state[0] and obs.rejected_model == 1
    obs.step(100.0, -(10**400))
    assert obs.rejected_sensor == 1 and all(math.isfinite(v) for v in obs.state)
    with pytest.raises(ValueError, match="a is out of the range of a double"):
        DriftObserver(a=10**400)
    with pytest.raises(ValueError, match="model must be a 1-D array of numbers"):
        filter_batch([10**400], [1.0])
