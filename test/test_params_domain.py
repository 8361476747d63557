"""The numerical domain of a and noise_ratio (issue 15 item 3): over the whole domain the
parameters table allows, the closed-form gain and covariance are right (against DARE and
against 80-digit arithmetic), the closed loop is stable *in double precision*, the safe
region is a real Lyapunov ellipse, the map learner accepts the gain, and theta-hat stays
within the span that checkpoints accept. Just outside, the table refuses with the reason.

Truth is independent of the code under test: scipy's DARE solver, and the fixed point
derived again here in mpmath from the quartic of DESIGN §2, with no code shared."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from drift_observer.core._safe_region import STATE_LIMIT, safe_region
from drift_observer.core.drift_map import lag_steps
from drift_observer.core.drift_std import DriftStd
from drift_observer.core.estimator import (
    DriftObserver,
    steady_state_covariance,
    steady_state_gain,
)
from drift_observer.core.params import (
    A_MAX,
    A_MAX_MAP,
    MAP_MAX_LAG_STEPS,
    NOISE_RATIO_MAX,
    NOISE_RATIO_MIN,
    Params,
)
from drift_observer.core.pipeline import StepPipeline

LOG_RHO = (math.log10(NOISE_RATIO_MIN), math.log10(NOISE_RATIO_MAX))


def exact_gain(a: float, rho: float) -> tuple[mpmath.mpf, mpmath.mpf, mpmath.mpf]:
    """(k1, k2, p1) in 80 digits: u = sqrt(1 - k2) is the root in (0, 1] of
    a u^2 - beta u + 1 = 0, beta the larger root of t^2 - (1-a) sqrt(rho) t - (1+a)^2."""
    with mpmath.workdps(80):
        A, R = mpmath.mpf(a), mpmath.mpf(rho)
        s = mpmath.sqrt(R)
        beta = ((1 - A) * s + mpmath.sqrt((1 - A) ** 2 * R + 4 * (1 + A) ** 2)) / 2
        u = 2 / (beta + mpmath.sqrt(beta**2 - 4 * A))
        k1, k2 = s * u, 1 - u * u
        p1 = k1 * (1 / (1 - k2) - A) / (1 - A)
        # It is the fixed point of the Riccati recursion (6): one more step changes nothing.
        P = mpmath.matrix([[p1, k1], [k1, k2]])
        Am = mpmath.matrix([[1, 0], [1 - A, A]])
        M = Am * P * Am.T + mpmath.matrix([[R, 0], [0, 0]])
        k_next = (M[0, 1] / (M[1, 1] + 1), M[1, 1] / (M[1, 1] + 1))
        assert abs(k_next[0] - k1) <= mpmath.mpf(10) ** -60 * (1 + abs(k1))
        assert abs(k_next[1] - k2) <= mpmath.mpf(10) ** -60
        return k1, k2, p1


def closed_loop(a: float, k1: float, k2: float) -> np.ndarray:
    """F = (I - K C) A, computed in double as the filter's arithmetic sees it."""
    b = 1.0 - a
    return np.array([[1.0 - k1 * b, -k1 * a], [(1.0 - k2) * b, (1.0 - k2) * a]])


def check_point(a: float, rho: float, with_map: bool) -> None:
    k1, k2 = steady_state_gain(a, rho)
    e1, e2, ep1 = exact_gain(a, rho)
    assert abs(k1 - float(e1)) <= 1e-15 * float(e1)  # a few units of rounding
    assert abs(k2 - float(e2)) <= 1e-15 * float(e2)
    p = steady_state_covariance(a, rho, sigma_v2=(5500.0**2))  # the largest plausible noise
    assert np.isfinite(p).all()
    assert abs(p[0, 0] / 5500.0**2 - float(ep1)) <= 1e-15 * float(ep1)
    # Jury's test on F as double arithmetic computes it: stable in floating point.
    F = closed_loop(a, k1, k2)
    tr, det = F[0, 0] + F[1, 1], F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    assert abs(det) < 1.0 and abs(tr) < 1.0 + det, (a, rho, tr, det)
    # The safe region is a Lyapunov ellipse of this closed loop: every update step shrinks V
    # (F^T S F - S negative definite), so the state recovers from any excursion.
    r = safe_region(a, k1, k2)
    S = np.array([[r.s11, r.s12], [r.s12, r.s22]])
    assert 0.0 < r.inner <= STATE_LIMIT and np.linalg.eigvalsh(S).min() > 0.0
    assert np.linalg.eigvalsh(F.T @ S @ F - S).max() < 0.0, (a, rho)
    DriftStd(a, rho)  # its weights and covariance exist
    if with_map:
        assert lag_steps(a) <= MAP_MAX_LAG_STEPS


def test_bounds_are_where_double_precision_says() -> None:
    assert A_MAX == 1.0 - 1e-9 and (NOISE_RATIO_MIN, NOISE_RATIO_MAX) == (1e-12, 1e12)
    assert lag_steps(A_MAX_MAP) <= MAP_MAX_LAG_STEPS
    # The corners of the domain (the hardest points) keep every guarantee.
    for a in (0.0, 0.5, 0.9, 0.999, A_MAX_MAP, A_MAX):
        for rho in (NOISE_RATIO_MIN, 1.0, NOISE_RATIO_MAX):
            check_point(a, rho, with_map=a <= A_MAX_MAP)
    # Just outside, the reproducers of issue 15: the closed loop is no longer stable in
    # double, which is why the domain ends there.
    for a, rho in ((0.9, 1e-300), (0.99999999999999989, 1.0), (1.0 - 1e-12, 1e-12)):
        k1, k2 = steady_state_gain(a, rho)
        F = closed_loop(a, k1, k2)
        tr, det = F[0, 0] + F[1, 1], F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
        assert not abs(tr) < 1.0 + det


@settings(max_examples=150, deadline=None)
@given(a=st.floats(0.0, A_MAX), log_rho=st.floats(*LOG_RHO))
def test_gain_is_exact_and_stable_over_the_domain(a: float, log_rho: float) -> None:
    check_point(a, 10.0**log_rho, with_map=a <= A_MAX_MAP)


@settings(max_examples=60, deadline=None)
@given(a=st.floats(0.0, 0.999999), log_rho=st.floats(-6.0, 6.0))
def test_gain_matches_dare(a: float, log_rho: float) -> None:
    """scipy's DARE (where it converges well: away from the corners, which the 80-digit
    fixed point covers)."""
    rho = 10.0**log_rho
    A = np.array([[1.0, 0.0], [1.0 - a, a]])
    C = np.array([[0.0, 1.0]])
    M = scipy.linalg.solve_discrete_are(A.T, C.T, np.diag([rho, 0.0]), np.array([[1.0]]))
    K = (M @ C.T / (C @ M @ C.T + 1.0)).ravel()
    k1, k2 = steady_state_gain(a, rho)
    assert k1 == pytest.approx(K[0], rel=1e-6) and k2 == pytest.approx(K[1], rel=1e-6)


@pytest.mark.parametrize(("changes", "reason"), [
    ({"noise_ratio": 1e-300}, "noise_ratio must be in [1e-12, 1e+12], got 1e-300"),
    ({"noise_ratio": 1e13}, "noise_ratio must be in [1e-12, 1e+12], got 10000000000000.0"),
    ({"a": 0.99999999999999989}, "a must be in [0, 0.999999999], got 0.9999999999999999"),
    ({"a": 0.9999999999}, "a must be in [0, 0.999999999], got 0.9999999999"),
    ({"drift_map.enabled": True, "a": 0.999999},
     "a must be in [0, 0.99999] (drift map: sensor time constant at most 100000 steps), "
     "got 0.999999"),
])
def test_outside_the_domain_the_table_says_why(changes: dict[str, object], reason: str) -> None:
    with pytest.raises(ValueError) as exc:
        Params.create(**changes)
    assert str(exc.value) == reason
    Params.create(a=A_MAX, noise_ratio=NOISE_RATIO_MIN)  # the bounds themselves are in
    Params.create(**{"drift_map.enabled": True, "a": A_MAX_MAP, "noise_ratio": NOISE_RATIO_MAX})


def _bench(n: int, seed: int, a: float) -> tuple[np.ndarray, np.ndarray]:
    """Model and sensor inside valid_range with steps, noise and dropouts: the worst the
    plausibility check lets through (values at the range's ends included)."""
    rng = np.random.default_rng(seed)
    lo, hi = Params().valid_range
    m = np.repeat(rng.uniform(lo, hi, n // 50 + 1), 50)[:n]
    y = np.repeat(rng.uniform(lo, hi, n // 37 + 1), 37)[:n] + rng.normal(0, 50, n)
    y = np.clip(y, lo, hi)
    y[rng.random(n) < 0.1] = np.nan
    return m, y


@settings(max_examples=25, deadline=None)
@given(a=st.sampled_from([0.0, 0.9, 0.999, A_MAX_MAP, 1.0 - 1e-7, 0.9999999999 + 0.0, A_MAX]),
       log_rho=st.floats(*LOG_RHO), seed=st.integers(0, 2**16))
def test_theta_stays_within_the_span_checkpoints_accept(a: float, log_rho: float,
                                                       seed: int) -> None:
    """The reproducer 'a:=0.9999999999 lets theta-hat run past the +- span that later marks
    checkpoints corrupt' (0.9999999999 is now outside; A_MAX is the worst allowed)."""
    if a > A_MAX:
        a = A_MAX
    params = Params.create(a=a, noise_ratio=10.0**log_rho)
    span = params.drift_bound
    m, y = _bench(3000, seed, a)
    pipe = StepPipeline.from_params(params)
    t = np.arange(m.size, dtype=np.int64) * 100_000_000
    batch = pipe.run_steps(t, m, y)  # vectorised
    assert np.isfinite(batch.drift).all() and np.abs(batch.drift).max() <= span
    # One step at a time (the node's ticks) gives the same, clamps included (dropouts make
    # the per-sample filter's gain grow: the same on both paths).
    one = StepPipeline.from_params(params)
    loop = np.concatenate([one.run_steps(t[k:k + 1], m[k:k + 1], y[k:k + 1]).drift
                           for k in range(m.size)])
    assert np.abs(loop).max() <= span
    np.testing.assert_allclose(batch.drift, loop, rtol=0, atol=1e-6 * span)


def test_without_the_bound_theta_overshoots_and_the_clamp_counts() -> None:
    """The overshoot is real (so the bound is not vacuous): a = 0.999, rho = 1e6 and a 4000
    ppm sensor step take theta-hat to about 4000 * sqrt(rho / (2 (1 - a))) ~ 9e7 ppm."""
    n = 400
    m = np.zeros(n)
    y = np.where(np.arange(n) < 50, 0.0, 4000.0)
    free = DriftObserver(0.999, 0, 1e6)
    assert np.abs(free.run(m, y).drift).max() > 1e6
    bounded = DriftObserver(0.999, 0, 1e6, drift_bound=5500.0)
    d = bounded.run(m, y).drift
    assert np.abs(d).max() == 5500.0 and bounded.clamped_steps > 0
    assert bounded.updates == n  # a clamped step is still an update


def test_a_clock_jump_enumerates_a_bounded_number_of_steps() -> None:
    """model_timeout 1e300 was allowed: one model message then fed every step of a clock
    jumping ahead (3e8 steps for a jump of a year at 10 Hz: the node and replay hung, the
    memory grew by gigabytes). Its domain ends at 1e6 steps of sample_period."""
    from drift_observer.core.sampling import Sampler

    p = Params()
    with pytest.raises(ValueError, match=r"model_timeout must be in \(0, 100000\] s"):
        p.replace(model_timeout=1e300)
    hi = p.bounds("model_timeout").hi  # type: ignore[union-attr]
    s = Sampler(p.sample_period, p.sensor_timeout, hi, p.valid_range)
    s.add_model(0, 100.0)
    steps = s.advance(365 * 86400 * 10**9)  # a year later
    assert steps.t_ns.size == 1_000_001 and np.isfinite(steps.model).all()
