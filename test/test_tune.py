"""tune: the innovation-likelihood choice of noise_ratio against the known random-walk
variance ratio and the truth-optimal ratio, on arrays following eq. (1)-(4)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _arrays import paper_bench
from _bags import BagFactory, make_factory

from drift_observer.cli import main
from drift_observer.core.estimator import DriftObserver, innovation_variance, steady_state_gain
from drift_observer.core.params import Params
from drift_observer.io.params_file import load_params_yaml
from drift_observer.tools.tune import TuningError, tune_arrays

#: No RuntimeWarning (overflow, invalid value) anywhere in the tuning: each one is an error.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("sigma_w", [0.01, 0.05, 0.2])
def test_likelihood_choice_near_true_ratio_and_truth_optimum(seed: int, sigma_w: float) -> None:
    noise = 2.0
    b = paper_bench(seed, n=6000, sigma_w=sigma_w, noise=noise)
    res = tune_arrays(b.model, b.sensor, 0.9, 8, 0.1, b.truth)
    rho_true = (sigma_w / noise) ** 2
    assert res.truth_optimal is not None
    assert 1 / 3 <= res.noise_ratio / res.truth_optimal <= 3
    assert 1 / 3 <= res.noise_ratio / rho_true <= 3
    assert res.flat_range[0] <= res.noise_ratio <= res.flat_range[1]
    assert res.flat_range[0] < rho_true < res.flat_range[1] or (
        1 / 2 <= res.noise_ratio / rho_true <= 2
    )
    assert res.sigma_v2 == pytest.approx(noise**2, rel=0.1)
    # The random-walk variance itself: within a factor 2 of the truth (8 seeds per sigma_w
    # measured 0.51x .. 1.65x; a 6000-step walk pins it down no better), and consistent.
    assert abs(math.log(res.sigma_w2 / sigma_w**2)) <= math.log(2.0)
    assert res.sigma_w2 == pytest.approx(res.noise_ratio * res.sigma_v2, rel=1e-12)
    assert not res.at_bound
    # The choice costs little against the truth-optimal filter.
    assert res.rmse_at_choice is not None and res.truth_rmse_min is not None
    assert res.rmse_at_choice <= 1.05 * res.truth_rmse_min


def test_slow_sine_drift_likelihood_tracks_truth() -> None:
    """Not a random walk: the agreement is empirical, but holds for a smooth drift."""
    for seed in range(3):
        b = paper_bench(seed, n=6000, drift="sine")
        res = tune_arrays(b.model, b.sensor, 0.9, 8, 0.1, b.truth)
        assert res.truth_optimal is not None
        assert 1 / 3 <= res.noise_ratio / res.truth_optimal <= 3


def test_likelihood_is_the_exact_gaussian_innovation_likelihood() -> None:
    """The curve's value equals the Gaussian log-likelihood of the filter's innovations
    (computed here by an explicit eq. 5 loop) with sigma_v^2 at its closed-form optimum."""
    b = paper_bench(4, n=2000, sigma_w=0.1)
    res = tune_arrays(b.model, b.sensor, 0.9, 8, 0.1)
    pt = res.curve[len(res.curve) // 2]
    rho = pt.noise_ratio
    _, k2 = steady_state_gain(0.9, rho)
    obs = DriftObserver(0.9, 8, rho, initial_drift=res.initial_drift)
    innov = []
    for k, (m, y) in enumerate(zip(b.model, b.sensor)):
        if k == 0:
            obs.step(m, y)  # start-up step: state [theta0, y0]
            innov.append(math.nan)
            continue
        theta, xf = obs.state
        u = b.model[max(0, k - 8)]
        xp = 0.1 * theta + 0.9 * xf + 0.1 * u  # (5a)
        innov.append(y - xp)
        obs.step(m, y)
    e = np.asarray(innov)[res.burn_in_steps :]
    s2 = innovation_variance(0.9, rho, pt.sigma_v2)
    ll = float(np.sum(-0.5 * np.log(2 * np.pi * s2) - e * e / (2 * s2)))
    assert pt.loglik == pytest.approx(ll, rel=1e-9)
    assert pt.sigma_v2 == pytest.approx((1 - k2) * np.mean(e * e), rel=1e-9)
    # sigma_v^2 is at its optimum: any other value gives a lower likelihood.
    for scale in (0.8, 1.25):
        s2b = innovation_variance(0.9, rho, pt.sigma_v2 * scale)
        llb = float(np.sum(-0.5 * np.log(2 * np.pi * s2b) - e * e / (2 * s2b)))
        assert llb < ll


def test_curve_is_sorted_and_peaks_at_the_choice() -> None:
    b = paper_bench(0, n=4000)
    res = tune_arrays(b.model, b.sensor, 0.9, 8)
    rhos = [p.noise_ratio for p in res.curve]
    assert rhos == sorted(rhos)
    assert max(p.loglik for p in res.curve) == pytest.approx(res.loglik)
    assert res.truth_optimal is None and res.rmse_at_choice is None
    lo, hi = res.flat_range
    inside = [p for p in res.curve if lo <= p.noise_ratio <= hi]
    outside = [p for p in res.curve if p.noise_ratio < lo or p.noise_ratio > hi]
    assert all(p.loglik >= res.loglik - 1.0 - 1e-9 for p in inside)
    assert all(p.loglik < res.loglik - 1.0 + 1e-9 for p in outside)


def test_sensor_gaps_and_the_range_edge() -> None:
    b = paper_bench(1, n=5000, sigma_w=0.05)
    y = b.sensor.copy()
    y[np.random.default_rng(0).random(y.size) < 0.3] = np.nan
    res = tune_arrays(b.model, y, 0.9, 8, 0.1, b.truth)
    assert res.truth_optimal is not None
    assert 1 / 3 <= res.noise_ratio / res.truth_optimal <= 3
    assert res.n_innovations < 0.75 * y.size
    edge = tune_arrays(b.model, b.sensor, 0.9, 8, log10_range=(0.0, 2.0))
    assert edge.at_bound and edge.noise_ratio == pytest.approx(1.0)


def test_bad_arguments() -> None:
    b = paper_bench(0, n=500)
    with pytest.raises(ValueError, match="a must be"):
        tune_arrays(b.model, b.sensor, 1.0, 8)
    with pytest.raises(ValueError, match="differ in length"):
        tune_arrays(b.model, b.sensor[:-1], 0.9, 8)
    with pytest.raises(ValueError, match="too few"):
        tune_arrays(b.model[:40], b.sensor[:40], 0.9, 8)


# --------------------------------------------------------------------------- synthetic bags


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> BagFactory:
    return make_factory(tmp_path_factory)


def _identify(path: object, capsys: pytest.CaptureFixture[str], out: object) -> dict:
    assert main(["identify", str(path), "--json", "--out", str(out)]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize(("scenario", "seed"), [
    ("soi-steps", 0), ("soi-steps", 1), ("soi-steps", 2),
    ("eudc", 0), ("eudc", 1), ("eudc", 2),
])
def test_cli_identify_then_tune_lands_near_the_truth_optimum(
    bags: BagFactory, scenario: str, seed: int, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The chain a user runs: identify -> params file -> tune -> params file. The synth's
    drift is a slow sine, not the random walk the likelihood assumes (eq. 3), so agreement
    is empirical."""
    path, _ = bags.get(scenario, seed)
    p1, p2 = tmp_path / "ident.yaml", tmp_path / "tuned.yaml"
    ident = _identify(path, capsys, p1)
    assert main(["tune", str(path), "--params", str(p1), "--json", "--out", str(p2)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["a"] == pytest.approx(ident["a"]) and res["tau"] == pytest.approx(ident["tau"])
    assert res["truth_optimal"] is not None
    ratio = res["noise_ratio"] / res["truth_optimal"]
    assert 1 / 3 <= ratio <= 3, ratio
    assert res["ratio_to_truth_optimal"] == pytest.approx(ratio)
    lo, hi = res["flat_range"]
    assert lo <= res["noise_ratio"] <= hi
    assert res["rmse_at_choice"] <= 1.1 * res["truth_rmse_min"]
    assert math.sqrt(res["sigma_v2"]) == pytest.approx(4.0, rel=0.35)  # synth sensor noise
    assert len(res["curve"]) >= 40
    values = load_params_yaml(p2)
    assert values["noise_ratio"] == res["noise_ratio"] and values["a"] == ident["a"]


def test_cli_tune_out_over_its_params_file_keeps_every_value(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """tune --params P --out P: only noise_ratio changes; the file's timeouts, state_file,
    max_delay, drift_limit and node-only values are written back, not dropped."""
    path, _ = bags.get("soi-steps", 0)
    p = tmp_path / "node.yaml"
    p.write_text(
        "drift_observer:\n  ros__parameters:\n"
        "    a: 0.9\n    tau: 0.8\n    noise_ratio: 1.0\n    sample_period: 0.1\n"
        "    sensor_timeout: 2.5\n    model_timeout: 0.7\n    initial_drift: 4.0\n"
        "    state_file: /var/lib/nox/theta.json\n    max_delay: 8.0\n"
        "    drift_limit: 80.0\n    use_sim_time: true\n"
    )
    before = load_params_yaml(p)
    assert main(["tune", str(path), "--params", str(p), "--json", "--out", str(p)]) == 0
    res = json.loads(capsys.readouterr().out)
    after = load_params_yaml(p)
    assert res["noise_ratio"] != 1.0
    new_params = {"valid_range": [-500.0, 5000.0], "hold_drift": False,
                  "clock_jump_threshold": 1.0,  # not in the file: written as the defaults
                  **{k: v for k, v in Params().as_dict().items()
                     if k in ("drift_std_window", "initial_drift_ratio")
                     or k.startswith("drift_map.")}}
    assert after == {**before, "noise_ratio": res["noise_ratio"], **new_params}
    assert res["params"] == {**after, "use_sim_time": True}
    assert load_params_yaml(p, node_only=True)["use_sim_time"] is True


def test_cli_tune_identified_long_delay_is_held_by_max_delay(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, sc = bags.get("soi-steps", 0, tau=6.3)
    p = tmp_path / "node.yaml"
    p.write_text("drift_observer:\n  ros__parameters:\n    max_delay: 10.0\n"
                 "    sensor_timeout: 1.5\n")
    out = tmp_path / "tuned.yaml"
    assert main(["tune", str(path), "--params", str(p), "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["sensor_model_source"] == "params + identified"
    assert abs(res["tau"] - sc.tau) <= sc.sample_period
    values = load_params_yaml(out)
    assert values["max_delay"] == 10.0 and values["sensor_timeout"] == 1.5
    assert values["tau"] == res["tau"] and values["noise_ratio"] == res["noise_ratio"]


def test_cli_tune_identifies_when_no_model_is_given(
    bags: BagFactory, capsys: pytest.CaptureFixture[str]
) -> None:
    path, sc = bags.get("soi-steps", 0)
    assert main(["tune", str(path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["sensor_model_source"] == "identified from the bag"
    assert abs(res["a"] - sc.a) <= 0.01
    assert main(["tune", str(path), "--a", "0.9", "--tau", "0.8", "--json",
                 "--integer-delay"]) == 0
    res2 = json.loads(capsys.readouterr().out)
    assert res2["sensor_model_source"] == "arguments" and res2["delay_steps"] == 8
    assert res2["likelihood_delay"] == 8.0
    assert main(["tune", str(path), "--a", "0.9", "--tau", "0.8"]) == 0
    text = capsys.readouterr().out
    assert "noise_ratio" in text and "truth-optimal" in text


def test_cli_tune_bad_inputs(bags: BagFactory, tmp_path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = bags.get("soi-steps", 0)
    assert main(["tune", str(path), "--a", "1.5", "--tau", "0.8"]) == 1
    err = capsys.readouterr().err
    assert "a must be in [0, 0.999999999]" in err and len(err.strip().splitlines()) == 1
    assert main(["tune", str(tmp_path / "nope"), "--a", "0.9", "--tau", "0.8"]) == 1
    assert "no such file" in capsys.readouterr().err
    flat, _ = bags.get("soi-steps", 0, step_period=1000.0)
    assert main(["tune", str(flat)]) == 1  # cannot identify: asks for --a/--tau
    err = capsys.readouterr().err
    assert "give --a and --tau" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sensor_stamps_straddling_the_grid_do_not_bias_the_choice(
    bags: BagFactory, seed: int, capsys: pytest.CaptureFixture[str]
) -> None:
    """The synth's 10 Hz sensor is stamped at the grid instants +- 2 ms jitter. On the grid
    (today's grid-held sensor) each sample was randomly 0 or 1 step old, a random delay the
    likelihood absorbed with a larger rho (up to ~4x for a fast sensor, a = 0.85). The
    per-sample filter (DESIGN §12) takes each sample at its own time: the choice is within 2x
    of the truth-optimal ratio."""
    path, _ = bags.get("soi-steps", seed, a=0.85, tau=0.5)
    assert main(["tune", str(path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 1 / 2 <= res["noise_ratio"] / res["truth_optimal"] <= 2


# --------------------------------------------------------------------------- degenerate data


def test_a_sensor_that_follows_the_model_to_rounding_is_refused() -> None:
    """Constant or all-zero data: the innovations are the filter's rounding (or exactly 0),
    which ranks the ratios at random. (Was: noise_ratio 64 with sigma_v = 1e-14, or 1e-9
    with sigma_v = 1e-150.)"""
    n = 3000
    for level in (300.0, 0.0):
        m = np.full(n, level)
        with pytest.raises(TuningError, match="the sensor follows the model to rounding"):
            tune_arrays(m, m.copy(), 0.9, 8)
    # Noise far below any sensor's but above rounding (1e-7 of 300 ppm) is still tuned.
    rng = np.random.default_rng(0)
    b = paper_bench(1, n=4000, noise=3e-5, sigma_w=3e-6)
    res = tune_arrays(b.model, b.sensor + rng.normal(0.0, 1e-12, b.sensor.size), 0.9, 8)
    assert math.sqrt(res.sigma_v2) == pytest.approx(3e-5, rel=0.2)


def test_a_likelihood_flat_over_the_searched_range_is_refused() -> None:
    """A range too narrow for the data to tell its ends apart: no rho is preferred."""
    b = paper_bench(0, n=4000)
    with pytest.raises(TuningError, match="flat over the whole searched range"):
        tune_arrays(b.model, b.sensor, 0.9, 8, log10_range=(-2.0, -1.999))


def test_arrays_beyond_the_float_range_are_refused() -> None:
    b = paper_bench(0, n=3000)
    with pytest.raises(TuningError, match="exceed the floating-point range of the likelihood"):
        tune_arrays(b.model * 1e300, b.sensor * 1e300, 0.9, 8)


def _copy(src: object, dst: object, change: object) -> None:
    from drift_observer.io.bags import BagWriter, Series, open_bag

    with open_bag(src) as bag:  # type: ignore[arg-type]
        series = {t: bag.series(t) for t in bag.float64_topics()}
    with BagWriter(dst) as w:  # type: ignore[arg-type]
        w.write({t: Series(s.t_ns, change(s.values)) for t, s in series.items()})  # type: ignore[operator]


@pytest.mark.parametrize(("kind", "reason"), [
    ("constant", "the sensor follows the model to rounding"),
    ("zero", "the sensor follows the model to rounding"),
    ("x1e300", "the data exceed the floating-point range of the likelihood"),
])
def test_cli_refuses_degenerate_bags(bags: BagFactory, tmp_path,
                                     capsys: pytest.CaptureFixture[str],
                                     kind: str, reason: str) -> None:
    path, _ = bags.get("soi-steps", 0)
    bad = tmp_path / kind
    change = {"constant": lambda v: np.where(np.isfinite(v), 300.0, v),
              "zero": lambda v: np.where(np.isfinite(v), 0.0, v),
              "x1e300": lambda v: v * 1e300}[kind]
    _copy(path, bad, change)
    out = tmp_path / "p.yaml"
    assert main(["tune", str(bad), "--a", "0.9", "--tau", "0.8", "--out", str(out),
                 "--json"]) == 1
    cap = capsys.readouterr()
    assert cap.err.startswith(f"drift-observer tune: error: {bad}: {reason}"), cap.err
    assert len(cap.err.strip().splitlines()) == 1 and cap.out == ""
    assert not out.exists()


def test_cli_uses_the_shared_topic_options(bags: BagFactory, tmp_path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """tune takes --model-topic etc. from the shared definition (x and /x alike)."""
    from drift_observer.io.bags import BagWriter, open_bag

    path, _ = bags.get("soi-steps", 0)
    with open_bag(path) as b:
        series = {t: b.series(t) for t in b.float64_topics()}
    bag = tmp_path / "renamed"
    with BagWriter(bag) as w:
        w.write({f"/rig/{t.lstrip('/')}": s for t, s in series.items()})
    args = ["--a", "0.9", "--tau", "0.8", "--json"]
    assert main(["tune", str(path), *args]) == 0
    ref = json.loads(capsys.readouterr().out)
    assert main(["tune", str(bag), *args, "--model-topic", "rig/nox/model", "--sensor-topic",
                 "/rig/nox/sensor", "--truth-topic", "/rig/nox/truth"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["noise_ratio"] == ref["noise_ratio"]
    assert res["truth_optimal"] == ref["truth_optimal"] is not None


def test_search_range_stays_where_the_likelihood_is_computable(
    bags: BagFactory, capsys: pytest.CaptureFixture[str]
) -> None:
    """(Was: --range 300 400 overflowed numpy.logspace with a RuntimeWarning.)"""
    b = paper_bench(0, n=2000)
    for bad in ((300.0, 400.0), (-400.0, -300.0), (-16.0, 0.0), (1.0, 1.0),
                (math.nan, 1.0)):
        with pytest.raises(ValueError, match=r"must lie within \[-12, 12\]"):
            tune_arrays(b.model, b.sensor, 0.9, 8, log10_range=bad)
    res = tune_arrays(b.model, b.sensor, 0.9, 8, log10_range=(-12.0, 12.0))
    assert res.curve[0].noise_ratio == pytest.approx(1e-12)
    assert res.curve[-1].noise_ratio == pytest.approx(1e12)
    path, _ = bags.get("soi-steps", 0)
    assert main(["tune", str(path), "--a", "0.9", "--tau", "0.8", "--range", "300",
                 "400"]) == 1
    assert capsys.readouterr().err == ("drift-observer tune: error: --range: LO must be "
                                       "below HI, both within [-12, 12], got 300 400\n")
