"""``nox/drift_std``: the online standard deviation of θ̂ (drift_observer.core.drift_std).

* the autocovariance model (L1)-(L4) against a Monte-Carlo simulation of the fixed-gain filter
  on the paper's system with known noises, and (V) against eq. (6c) for the filter's own model;
* the per-step and vectorised forms agree, in any chunking, with gaps;
* start value, gaps, retune, checkpoints, bad window;
* coverage on the synthetic benches: the drift error within ±2 std about 95 % of the time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _arrays import lagged_sensor

from drift_observer.core.drift_std import LAGS, DriftStd, closed_loop_pole
from drift_observer.core.estimator import (
    DriftObserver,
    steady_state_covariance,
    steady_state_gain,
)
from drift_observer.core.sampling import Sampler
from drift_observer.io.bags import read_series
from drift_observer.tools.synth import Scenario, write_scenario_bag


def regressor(a: float, rho: float, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """H and g by brute force: iterate the covariance recursions of the fixed-gain filter to
    their fixed point (instead of solving the Lyapunov equation), then the autocovariances by
    propagating the cross-covariance step by step."""
    k1, k2 = steady_state_gain(a, rho)
    A = np.array([[1.0, 0.0], [1.0 - a, a]])
    C = np.array([[0.0, 1.0]])
    K = np.array([[k1], [k2]])
    ikc = np.eye(2) - K @ C
    cols, gs = [], []
    for q, r in ((np.diag([1.0, 0.0]), 0.0), (np.diag([0.0, 1.0]), 0.0), (np.zeros((2, 2)), 1.0)):
        post = np.zeros((2, 2))
        for _ in range(20000):  # P = (I-KC)(A P A' + Q)(I-KC)' + K r K' to its fixed point
            prior = A @ post @ A.T + q
            post = ikc @ prior @ ikc.T + K @ K.T * r
        prior = A @ post @ A.T + q
        s = (C @ prior @ C.T).item() + r
        col = [s]
        # E[eps-_{k+j} e_k]: start with E[eps-_k e_k] = P- C', then each step multiplies the
        # posterior error part: eps_k = (I-KC) eps-_k - K v_k, eps-_{k+1} = A eps_k + w.
        cross = A @ (ikc @ prior @ C.T - K * r)
        for _ in range(lags):
            col.append((C @ cross).item())
            cross = A @ ikc @ cross
        cols.append(col)
        gs.append(post[0, 0])
    return np.array(cols).T, np.array(gs)


@pytest.mark.parametrize("a, rho", [(0.9, 1.0), (0.9, 0.01), (0.7, 0.1), (0.98, 0.001)])
def test_closed_loop_pole_against_the_dare_and_the_warm_up(a: float, rho: float) -> None:
    """λ is the slowest mode of the closed loop with the gain of the DARE (scipy, not the
    package's eq. 19-21 replacement); the warm-up is where λ^k falls below 1 %, and a unit
    start error of the closed loop decays at that rate."""
    from scipy.linalg import solve_discrete_are

    A = np.array([[1.0, 0.0], [1.0 - a, a]])
    C = np.array([[0.0, 1.0]])
    pm = solve_discrete_are(A.T, C.T, np.diag([rho, 0.0]), np.array([[1.0]]))  # P⁻ (r = 1)
    K = pm @ C.T / ((C @ pm @ C.T).item() + 1.0)
    abar = A @ (np.eye(2) - K @ C)
    lam = closed_loop_pole(a, rho)
    assert lam == pytest.approx(max(abs(np.linalg.eigvals(abar))), rel=1e-9)
    assert 0.0 < lam < 1.0
    ds = DriftStd(a, rho, window=10_000)
    warm = ds.warmup_updates
    assert lam ** warm < 0.01 <= lam ** (warm - 1)
    # a unit start error of θ decays at λ a step over the long run (the modes may be complex)
    x = np.array([1.0, 0.0])
    norms = []
    for _ in range(600):
        x = abar @ x
        norms.append(float(np.linalg.norm(x)))
    rate = (max(norms[500:]) / max(norms[100:120])) ** (1.0 / 400)
    assert rate == pytest.approx(lam, rel=0.02)


def simulate(a: float, rho: float, q: tuple[float, float], r: float, n: int, seed: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's system with u = 0 and white noises (q_theta, q_f, r); the observer (model 0)
    on its output. Returns true theta, theta-hat, and the innovations computed here."""
    rng = np.random.default_rng(seed)
    wt = rng.normal(0.0, math.sqrt(q[0]), n)
    wf = rng.normal(0.0, math.sqrt(q[1]), n)
    v = rng.normal(0.0, math.sqrt(r), n)
    theta = np.cumsum(wt)
    xf = np.empty(n)
    prev_t = prev_f = 0.0
    for k in range(n):
        xf[k] = (1.0 - a) * prev_t + a * prev_f + wf[k]
        prev_t, prev_f = theta[k], xf[k]
    y = xf + v
    k1, k2 = steady_state_gain(a, rho)
    th_hat, xh = 0.0, y[0]
    est, innov = np.empty(n), np.empty(n)
    for k in range(n):  # eq. (5), written out
        xp = (1.0 - a) * th_hat + a * xh
        e = y[k] - xp
        th_hat += k1 * e
        xh = xp + k2 * e
        est[k], innov[k] = th_hat, e
    return theta, est, innov


@pytest.mark.parametrize("a, rho, q, r", [
    (0.9, 1.0, (0.0, 1.5), 16.0),       # drift constant, model noise: rho far too big
    (0.9, 0.01, (0.05, 0.3), 16.0),
    (0.8, 0.1, (0.5, 0.0), 9.0),
])
def test_model_against_monte_carlo(a: float, rho: float, q: tuple[float, float],
                                   r: float) -> None:
    n = 200_000
    theta, est, innov = simulate(a, rho, q, r, n, seed=3)
    h, g = regressor(a, rho, LAGS)
    qv = np.array([q[0], q[1], r])
    tail = innov[1000:]
    c_emp = np.array([np.mean(tail[j:] * tail[: tail.size - j]) for j in range(6)])
    c_mod = h[:6] @ qv
    np.testing.assert_allclose(c_emp, c_mod, atol=0.03 * c_mod[0])
    err_var = float(np.var((est - theta)[1000:]))
    assert err_var == pytest.approx(float(g @ qv), rel=0.05)
    # DriftStd, from theta-hat alone (innovations = its steps / k1), gets the error against
    # the drift the sensor saw (x_f at step k holds theta_{k-1} here), whether rho is right or
    # far off (the first case: the free q_theta replaces rho r).
    seen_var = float(np.var((est[1:] - theta[:-1])[1000:]))
    ds = DriftStd(a, rho, window=20_000)
    std = ds.run(0.0, est, np.ones(n, dtype=bool))
    assert std[-1] ** 2 == pytest.approx(seen_var, rel=0.15)


def loop(ds: DriftStd, theta0: float, theta: np.ndarray, upd: np.ndarray) -> np.ndarray:
    out, prev = [], theta0
    for th, u in zip(theta.tolist(), upd.tolist()):
        out.append(ds.step(prev, th, u))
        prev = th
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_equals_loop_in_any_chunking(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6000
    theta = np.cumsum(rng.normal(0.0, 0.5, n)) + 20.0
    upd = rng.random(n) > 0.02
    upd[100:160] = False  # a long gap
    upd[:30] = False  # warm-up
    ref = loop(DriftStd(0.9, 0.1, window=300), 20.0, theta, upd)
    ds = DriftStd(0.9, 0.1, window=300)
    cuts = np.sort(rng.choice(np.arange(1, n), 25, replace=False))
    parts, prev = [], 20.0
    for s0, s1 in zip([0, *cuts.tolist()], [*cuts.tolist(), n]):
        parts.append(ds.run(prev, theta[s0:s1], upd[s0:s1]))
        prev = float(theta[s1 - 1])
    got = np.concatenate(parts)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)
    assert ds.samples > ds.min_samples


def test_start_value_then_fit() -> None:
    a, rho = 0.9, 0.1
    k1, k2 = steady_state_gain(a, rho)
    p1 = steady_state_covariance(a, rho)[0, 0]
    ds = DriftStd(a, rho, window=500)
    assert math.isnan(ds.value)
    assert math.isnan(ds.step(0.0, 0.0, False))  # no innovation yet: unknown
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, 3.0, 200)
    theta = np.cumsum(k1 * e)
    prev, w_sum, e2, restarted = 0.0, 0.0, 0.0, False
    for i, th in enumerate(theta.tolist()):
        if ds.started and not restarted:  # the start transient has gone: the mean anew
            w_sum, e2, restarted = 0.0, 0.0, True
        got = ds.step(prev, th, True)
        prev = th
        w_sum = (1 - 1 / 500) * w_sum + 1 / 500
        e2 = (1 - 1 / 500) * e2 + e[i] ** 2 / 500
        if ds.samples < ds.min_samples:  # start value: the filter's own model, eq. (6c)
            assert got == pytest.approx(math.sqrt(p1 * e2 / w_sum * (1.0 - k2)), rel=1e-9)
    assert restarted and ds.min_samples == 100 and 0 < ds.samples <= 200 - LAGS


def test_gap_grows_then_decays() -> None:
    a, rho = 0.9, 0.1
    ds = DriftStd(a, rho, window=200)
    rng = np.random.default_rng(2)
    k1, _ = steady_state_gain(a, rho)
    theta = np.cumsum(k1 * rng.normal(0.0, 2.0, 600))
    ds.run(0.0, theta, np.ones(600, dtype=bool))
    steady = ds.value
    q_theta = ds.noise_terms["q_theta"]
    assert ds.samples >= ds.min_samples and q_theta > 0.0
    gap = [ds.step(float(theta[-1]), float(theta[-1]), False) for _ in range(30)]
    # Without updates theta-hat's error is the drift's random walk: var grows by q_theta-hat
    # per step (the fit's, not the filter's rho r).
    expect = [math.sqrt(steady**2 + q_theta * (i + 1)) for i in range(30)]
    np.testing.assert_allclose(gap, expect, rtol=1e-9)
    th = float(theta[-1])
    after = []
    for _ in range(400):
        after.append(ds.step(th, th + 0.01, True))
        th += 0.01
    # The excess decays as the closed loop removes it (Lyapunov recursion on the gains).
    assert after[0] < gap[-1] and after[LAGS] < after[0]
    assert after[-1] < 1.2 * steady


def test_retune_resets_on_a_new_gain_keeps_on_a_new_window() -> None:
    ds = DriftStd(0.9, 1.0, window=100)
    rng = np.random.default_rng(0)
    theta = np.cumsum(rng.normal(0.0, 1.0, 300))
    ds.run(0.0, theta, np.ones(300, dtype=bool))
    v = ds.value
    ds.retune(window=200)
    n_fit = ds.samples
    assert ds.window == 200 and ds.value == v and n_fit > 0
    ds.run(float(theta[-1]), theta[-1] + np.cumsum(rng.normal(0.0, 1.0, 10)), np.ones(10, bool))
    assert ds.samples == n_fit + 10
    ds.retune(noise_ratio=0.5)
    assert math.isnan(ds.value) and ds.samples == 0
    with pytest.raises(ValueError, match="noise_ratio"):
        ds.retune(noise_ratio=-1.0)
    with pytest.raises(ValueError, match="drift_std_window"):
        ds.retune(window=5)
    assert ds.window == 200


@pytest.mark.parametrize("bad", [0, LAGS, 2.5, "100", True, 10**8])
def test_bad_window(bad: object) -> None:
    with pytest.raises(ValueError, match="drift_std_window"):
        DriftStd(0.9, 1.0, window=bad)  # type: ignore[arg-type]


def test_checkpoint_round_trip_and_refusal() -> None:
    ds = DriftStd(0.9, 1.0, window=100)
    rng = np.random.default_rng(0)
    theta = np.cumsum(rng.normal(0.0, 1.0, 300))
    ds.run(0.0, theta, np.ones(300, dtype=bool))
    d = ds.to_dict()
    other = DriftStd(0.9, 1.0, window=100)
    assert other.load_dict(d)
    assert other.value == pytest.approx(ds.value, rel=1e-12)
    assert other.samples == ds.samples
    # The innovation sequence restarts: the next update makes no lag products yet.
    other.step(float(theta[-1]), float(theta[-1]) + 0.1, True)
    assert other.samples == ds.samples
    sums = d["sums"]
    for bad in ({**d, "a": 0.8}, {**d, "num_s": math.nan}, {**d, "complete": -1}, [1, 2],
                {k: v for k, v in d.items() if k != "sums"}, {**d, "sums": {**sums, "den": -1}},
                {**d, "sums": {**sums, "a": [[1.0]]}}, {**d, "q": [1.0, -1.0, 0.0]},
                {**d, "pole": 99},
                # sums of another pole grid (the one before 0.975: a checkpoint without the
                # key was summed on it) or an edited one
                {**d, "poles": [0.0, 0.5, 0.8, 0.9, 0.95, 0.98]},
                {k: v for k, v in d.items() if k != "poles"}, {**d, "poles": "abc"},
                {**d, "poles": None}):
        fresh = DriftStd(0.9, 1.0, window=100)
        assert not fresh.load_dict(bad)
        assert math.isnan(fresh.value)


# --------------------------------------------------------------------------- synthetic benches


def run_bag(bag: Path, rho: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampler + observer + DriftStd on a synthetic bag; (t, error of theta-hat, std)."""
    m = read_series(bag, "nox/model")
    s = read_series(bag, "nox/sensor")
    td = read_series(bag, "nox/true_drift")
    sm = Sampler(0.1, 1.0, 0.5)
    sm.extend(m.t_ns, m.values, s.t_ns, s.values)
    st = sm.advance(int(m.t_ns[-1]))
    ok = np.isfinite(st.model)
    obs = DriftObserver(0.9, 8, rho)
    ds = DriftStd(0.9, rho)
    out = obs.run(st.model[ok], st.sensor[ok])
    std = ds.run(0.0, out.drift, np.isfinite(st.sensor[ok]))
    t = st.t_ns[ok]
    truth = td.values[np.searchsorted(td.t_ns, t, side="right") - 1]
    return t, out.drift - truth, std


@pytest.mark.slow
@pytest.mark.parametrize("scenario, rho", [("soi-steps", 1.0), ("soi-steps", 0.01),
                                           ("eudc", 1.0), ("eudc", 0.001)])
def test_coverage_on_synthetic_benches(tmp_path: Path, scenario: str, rho: float) -> None:
    """After convergence (60 s: warm-up, filter and the window's first fifth) the drift error
    lies within ±2 std about 95 % of the time, whether or not noise_ratio matches the bench
    (rho = 1 assumes a drift wandering as fast as the sensor noise, the benches' drift is a
    slow sine: p1 * sigma_v^2 alone would cover 99.5 %; rho = 0.001 is too slow for the
    sine, p1 * sigma_v^2 would cover 35-80 %).

    Why a band of 88-99 % and not 95 % exactly: the error is autocorrelated (a few hundred
    independent samples in 540 s), the std is itself estimated from a finite window, and the
    benches' drift is a deterministic sine and their model noise enters through the delay
    line, neither of them the white noise the error model assumes."""
    covs = []
    for seed in (0, 1, 2):
        bag = tmp_path / f"{scenario}-{seed}"
        write_scenario_bag(bag, Scenario(scenario=scenario, duration=600.0, seed=seed))
        t, err, std = run_bag(bag, rho)
        conv = (t - t[0]) > 60e9
        assert np.isfinite(std[conv]).all()
        cov = float(np.mean(np.abs(err[conv]) <= 2.0 * std[conv]))
        covs.append(cov)
        assert 0.88 <= cov <= 0.99, (seed, cov)
    assert 0.92 <= float(np.mean(covs)) <= 0.98, covs


def test_band_tracks_the_error_after_a_start_transient() -> None:
    """Issue 16 item 9: θ̂ starts 15 ppm off at a small noise ratio (as tune picks it for a slow
    drift); the start-up transient decays over minutes. Its innovations are left out of the
    fit, so after it the band is the size of the actual error (it was 6x wider for a window)."""
    from drift_observer.core.estimator import DriftObserver

    a, d, rho, n = 0.85, 6, 2e-4, 6000
    rng = np.random.default_rng(3)
    k = np.arange(n)
    truth = 400.0 + 100.0 * np.sin(k / 50.0)
    drift = 15.0 + 2.0 * np.sin(2 * np.pi * k / n)
    model = truth - drift
    sensor = lagged_sensor(truth, a, d) + rng.normal(0.0, 3.0, n)
    obs = DriftObserver(a=a, delay_steps=d, noise_ratio=rho)
    ds = DriftStd(a, rho, window=1000)
    assert 0 < ds.warmup_updates <= 1000
    std, err = np.empty(n), np.empty(n)
    for i in range(n):
        before = obs.drift
        obs.step(float(model[i]), float(sensor[i]))
        std[i] = ds.step(before, obs.drift, True)
        err[i] = obs.drift - drift[max(i - d, 0)]
    after = slice(ds.warmup_updates + 300, n)
    ratio = float(np.median(std[after]) / np.sqrt(np.mean(err[after] ** 2)))
    assert 0.6 < ratio < 2.0, ratio
    assert np.mean(np.abs(err[after]) <= 2 * std[after]) >= 0.9


def test_bad_inputs_never_enter_the_state() -> None:
    """NaN, inf and overflowing steps of θ̂ (and bad event values) break the innovation
    sequence instead of entering the sums: the band stays finite, run equals the loop, and the
    checkpoint stays loadable."""
    from drift_observer.core.drift_std import StepEvent

    rng = np.random.default_rng(9)
    n = 3000
    theta = np.cumsum(rng.normal(0.0, 0.2, n))
    for i, bad in ((700, math.nan), (1500, math.inf), (2200, 1e300)):
        theta[i] = bad
    upd = np.ones(n, dtype=bool)
    events: list[StepEvent | None] = [None] * n
    events[2600] = StepEvent((math.nan, 1e200), math.inf, (math.nan, 2.0))
    events[2601] = StepEvent((0.5,), 0.3, (0.5,))
    ref = DriftStd(0.9, 0.1, window=200)
    prev, loop = 0.0, []
    for i in range(n):
        loop.append(ref.step(prev, float(theta[i]), True, events[i]))
        prev = float(theta[i])
    ds = DriftStd(0.9, 0.1, window=200)
    got = np.concatenate([ds.run(0.0, theta[:1000], upd[:1000], events[:1000]),
                          ds.run(float(theta[999]), theta[1000:], upd[1000:], events[1000:])])
    np.testing.assert_allclose(got, np.array(loop), rtol=1e-9)
    assert np.isfinite(got[50:]).all() and math.isfinite(ds.value)
    d = ds.to_dict()
    assert all(math.isfinite(float(x)) for x in np.ravel(d["sums"]["a"]))
    assert DriftStd(0.9, 0.1, window=200).load_dict(d)


def test_sums_at_once_and_the_one_fit_equal_the_step_by_step_ones() -> None:
    """The normal equations (N1) of consecutive updates at once (``AlsSums.add_many``, what
    DriftStd does at a fit) against ``add`` update by update, for stationary and event
    updates mixed; the plain-float ``fit_terms`` against the batched ``fit_many``."""
    from drift_observer.core.error_band import AlsSums, ErrorModel, fit_many, fit_terms

    rng = np.random.default_rng(3)
    model = ErrorModel(0.9, 0.3)
    model.started = True
    hist = rng.normal(0.0, 3.0, LAGS).tolist()
    es = rng.normal(0.0, 3.0, 120).tolist()
    at_once, one_by_one = AlsSums(200), AlsSums(200)
    rows: list[np.ndarray | None] = []
    ext = hist[::-1] + es
    for k, e in enumerate(es):
        p = np.array([e * ext[LAGS + k - j] for j in range(LAGS + 1)])
        if k % 3 == 0:  # a stationary update
            rows.append(None)
            one_by_one.add_fixed(model.stat_hth, model.stat_h, p)
        else:  # an event update a random fraction into the step
            model.begin_step()
            model.advance(float(rng.uniform(0.05, 0.95)))
            rows.append(model.regressor_rows())
            one_by_one.add(model.regressors(), p)
            model.update(e)
            model.advance(0.5)
    at_once.add_many(hist, es, rows, model.stat_hth, model.stat_h)
    for x, y in ((at_once.a, one_by_one.a), (at_once.b, one_by_one.b)):
        assert np.max(np.abs(x - y)) <= 1e-12 * np.max(np.abs(y))
    assert at_once.ss == pytest.approx(one_by_one.ss, rel=1e-12)
    assert at_once.den == pytest.approx(one_by_one.den, rel=1e-12)
    for rho in (0.3, 1e-3, 30.0):
        s = one_by_one
        q, ip = fit_terms(s.a, s.b, s.ss, s.den, rho, s.alpha)
        qm, ipm, ok = fit_many(s.a[None], s.b[None], np.array([s.ss]), np.array([s.den]), rho,
                               s.alpha)
        assert bool(ok[0]) and q is not None and ip == int(ipm[0])
        np.testing.assert_allclose(q, qm[0], rtol=1e-12, atol=0.0)


def test_checkpoint_keeps_the_start_transient_gone() -> None:
    """A checkpoint taken after θ̂'s start transient restores it as gone: the restored band
    goes on counting complete samples as the uninterrupted one (before, a restored band took
    its converged θ̂ for a fresh start and left the next ~transient of innovations out)."""
    rng = np.random.default_rng(3)
    n = 4000
    theta = np.cumsum(rng.normal(0.0, 0.3, n))
    upd = np.ones(n, dtype=bool)
    ds = DriftStd(0.9, 0.05, window=500)
    ds.run(0.0, theta[:3000], upd[:3000])
    assert ds.started
    other = DriftStd(0.9, 0.05, window=500)
    assert other.load_dict(ds.to_dict())
    assert other.started
    ds.restart()  # the restored one starts a new innovation sequence: so does this one
    a = ds.run(float(theta[2999]), theta[3000:], upd[3000:])
    b = other.run(float(theta[2999]), theta[3000:], upd[3000:])
    assert other.samples == ds.samples
    np.testing.assert_allclose(b, a, rtol=1e-12)
    # a checkpoint of 0.3 (no such keys) still loads, the transient then not gone
    old = {k: v for k, v in ds.to_dict().items() if k not in ("started", "clean")}
    fresh = DriftStd(0.9, 0.05, window=500)
    assert fresh.load_dict(old)
    assert not fresh.started
    for bad in ({**ds.to_dict(), "started": 1}, {**ds.to_dict(), "clean": "yes"}):
        fresh = DriftStd(0.9, 0.05, window=500)
        assert not fresh.load_dict(bad)
        assert math.isnan(fresh.value)
