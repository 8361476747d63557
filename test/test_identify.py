"""identify: the sensor's pole a and delay tau recovered from synthetic step tests with known
ground truth (arrays following eq. 1-2, and synthetic bags end to end)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _arrays import continuous_bench, paper_bench
from _bags import BagFactory, make_factory

from drift_observer.cli import main
from drift_observer.core.params import Params
from drift_observer.io.params_file import load_params_yaml
from drift_observer.tools.identify import (
    IdentificationError,
    NoExcitationError,
    identify_arrays,
)

PERIOD = 0.1

#: No RuntimeWarning (overflow, invalid value) anywhere in the fit: each one is an error.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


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


# --------------------------------------------------------------------------- synthetic bags


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> BagFactory:
    return make_factory(tmp_path_factory)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cli_recovers_the_synth_truth_across_seeds(
    bags: BagFactory, seed: int, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, sc = bags.get("soi-steps", seed)
    out = tmp_path / "p.yaml"
    assert main(["identify", str(path), "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert abs(res["a"] - sc.a) <= 0.01
    assert abs(res["tau"] - sc.tau) <= sc.sample_period
    assert res["delay_steps"] == round(sc.tau / sc.sample_period + 0.5 - 1e-9) or abs(
        res["delay_steps"] * sc.sample_period - sc.tau
    ) <= sc.sample_period
    assert res["r2"] > 0.95 and res["delay_contrast"] > 0.05
    # The params file is what the node and replay read.
    values = load_params_yaml(out)
    assert values == {**Params().as_dict(), "a": res["a"], "tau": res["tau"]}  # the full set
    p = Params.create(**values)
    assert p.delay_steps == res["delay_steps"]
    assert res["params"] == values


def test_cli_out_keeps_the_params_file_and_holds_a_long_delay(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--out writes every parameter used, not just a and tau: the --params file's timeouts,
    state_file, drift_limit and node-only values survive, and a tau beyond the file's
    max_delay (found with a wider --max-delay) comes with a max_delay that holds it."""
    path, sc = bags.get("soi-steps", 0, tau=6.3)
    given = tmp_path / "node.yaml"
    given.write_text(
        "drift_observer:\n  ros__parameters:\n"
        "    noise_ratio: 0.02\n    sensor_timeout: 2.5\n    model_timeout: 0.7\n"
        "    state_file: /var/lib/nox/theta.json\n    max_delay: 5.0\n"
        "    drift_limit: 80.0\n    initial_drift: 4.0\n    qos_reliability: reliable\n"
    )
    out = tmp_path / "out.yaml"
    assert main(["identify", str(path), "--params", str(given), "--max-delay", "10",
                 "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert abs(res["tau"] - sc.tau) <= sc.sample_period and res["tau"] > 5.0
    values = load_params_yaml(out)
    assert values == {
        "a": res["a"], "tau": res["tau"], "noise_ratio": 0.02, "sample_period": 0.1,
        "sensor_timeout": 2.5, "model_timeout": 0.7, "initial_drift": 4.0,
        "state_file": "/var/lib/nox/theta.json", "max_delay": 10.0, "drift_limit": 80.0,
        "valid_range": [-500.0, 5000.0], "hold_drift": False, "clock_jump_threshold": 1.0,
        # not in the file: written as the defaults (drift_std_window, initial_drift_ratio,
        # the drift_map table)
        **{k: v for k, v in Params().as_dict().items()
           if k in ("drift_std_window", "initial_drift_ratio") or k.startswith("drift_map.")},
    }
    assert load_params_yaml(out, node_only=True)["qos_reliability"] == "reliable"
    assert Params.create(**values).delay_steps == res["delay_steps"]  # node/replay accept it
    # Without --params: the defaults, with max_delay raised all the same.
    out2 = tmp_path / "out2.yaml"
    assert main(["identify", str(path), "--max-delay", "10", "--out", str(out2)]) == 0
    capsys.readouterr()
    v2 = load_params_yaml(out2)
    assert v2["max_delay"] == 10.0 and v2["tau"] == pytest.approx(res["tau"])
    assert Params.create(**v2).tau == v2["tau"]
    # Replay reads the file (it rejected it before: tau > max_delay 5).
    assert main(["replay", str(path), str(tmp_path / "replayed"), "--params", str(out)]) == 0


def test_cli_errors_name_the_input(bags: BagFactory, tmp_path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    from drift_observer.io.bags import BagWriter, Series

    short, _ = bags.get("soi-steps", 0, duration=2.0)
    assert main(["identify", str(short)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"drift-observer identify: error: {short}: too few usable sensor")
    assert len(err.splitlines()) == 1
    nan_bag = tmp_path / "nan_model"
    t = 1_700_000_000_000_000_000 + np.arange(600, dtype=np.int64) * 100_000_000
    with BagWriter(nan_bag) as w:
        w.write({"nox/model": Series(t, np.full(t.size, np.nan)),
                 "nox/sensor": Series(t, np.full(t.size, 100.0))})
    for cmd in (["identify", str(nan_bag)], ["tune", str(nan_bag), "--a", "0.9", "--tau", "0.8"]):
        assert main(cmd) == 1
        err = capsys.readouterr().err.strip()
        assert f"error: {nan_bag}: " in err and "no valid model samples" in err, err
        assert len(err.splitlines()) == 1


@pytest.mark.parametrize(("a", "tau"), [(0.95, 1.2), (0.85, 0.5)])
def test_cli_other_sensors(
    bags: BagFactory, a: float, tau: float, capsys: pytest.CaptureFixture[str]
) -> None:
    for seed in (0, 1, 2):
        path, sc = bags.get("soi-steps", seed, a=a, tau=tau)
        assert main(["identify", str(path), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert abs(res["a"] - a) <= 0.01, (seed, res["a"])
        assert abs(res["tau"] - tau) <= sc.sample_period, (seed, res["tau"])


def test_cli_text_report_and_topics(bags: BagFactory, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = bags.get("soi-steps", 0)
    assert main(["identify", str(path)]) == 0
    text = capsys.readouterr().out
    assert "a " in text and "tau" in text and "R2" in text
    assert main(["identify", str(path), "--sensor-topic", "nox/nothing"]) == 1
    err = capsys.readouterr().err
    assert "no topic 'nox/nothing'" in err and len(err.strip().splitlines()) == 1


def test_cli_refuses_a_bag_without_steps(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = bags.get("soi-steps", 0, step_period=1000.0)
    out = tmp_path / "p.yaml"
    assert main(["identify", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "identify: error:" in err and "no steps" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("kind", ["missing", "not-a-bag", "empty-dir"])
def test_cli_bad_inputs(kind: str, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / kind
    if kind == "not-a-bag":
        target = tmp_path / "x.txt"
        target.write_text("hello")
    elif kind == "empty-dir":
        target.mkdir()
    assert main(["identify", str(target)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("drift-observer identify: error:")
    assert len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------- extreme values


def _scaled_copy(src, dst, factor: float = 1.0, spike: float | None = None) -> None:
    """``src`` with every Float64 value times ``factor`` (and, with ``spike``, model values
    300..319 set to it)."""
    from drift_observer.io.bags import BagWriter, Series, open_bag

    with open_bag(src) as b:
        series = {t: b.series(t) for t in b.float64_topics()}
    out = {t: Series(s.t_ns, s.values * factor) for t, s in series.items()}
    if spike is not None:
        v = out["/nox/model"].values
        v[300:320] = spike
    with BagWriter(dst) as w:
        w.write(out)


def test_arrays_beyond_the_float_range_are_refused() -> None:
    """x1e300: the sums of squares overflow; refused with the reason, not an R2 = nan fit."""
    b = paper_bench(0)
    with pytest.raises(IdentificationError,
                       match="exceed the floating-point range of the least-squares fit"):
        identify_arrays(b.model * 1e300, b.sensor * 1e300, PERIOD)
    m = b.model.copy()
    m[300:320] = 1e308
    with pytest.raises(IdentificationError, match=r"values up to 1e\+308 ppm"):
        identify_arrays(m, b.sensor, PERIOD)


@pytest.mark.parametrize(("factor", "spike"), [(1e300, None), (1.0, 1e308)])
def test_cli_writes_no_params_file_from_an_overflowed_fit(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str], factor: float,
    spike: float | None,
) -> None:
    """(Was: `identify` on a x1e300 bag wrote a params file from an R2 = nan fit, with
    RuntimeWarnings.) The module refuses every RuntimeWarning (pytestmark)."""
    path, _ = bags.get("soi-steps", 0)
    bad = tmp_path / "bad"
    _scaled_copy(path, bad, factor, spike)
    out = tmp_path / "p.yaml"
    assert main(["identify", str(bad), "--out", str(out)]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert err.startswith(f"drift-observer identify: error: {bad}: the data exceed the "
                          "floating-point range of the least-squares fit ("), err
    assert len(err.splitlines()) == 1 and cap.out == ""
    assert not out.exists()


def test_json_is_strict(bags: BagFactory, capsys: pytest.CaptureFixture[str]) -> None:
    """Unbounded confidence measures (a zero residual) are null in --json with the reason
    (was: the Infinity token, which is not JSON)."""
    import dataclasses

    from drift_observer.tools.identify import NULL_REASONS, format_report
    from drift_observer.tools.report import to_json

    def strict(text: str) -> dict:
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"token {c}"))

    res = identify_arrays(*paper_bench(3)[:2], PERIOD)
    exact = dataclasses.replace(res, delay_contrast=math.inf, excitation_snr=math.inf)
    doc = strict(to_json(exact.as_dict(with_scan=False), NULL_REASONS))
    assert doc["delay_contrast"] is None and doc["excitation_snr"] is None
    assert doc["null_reasons"] == {k: NULL_REASONS[k]
                                   for k in ("delay_contrast", "excitation_snr")}
    assert doc["a"] == res.a and "null_reasons" not in strict(to_json(res.as_dict()))
    assert strict(to_json({"scan": [{"rss": math.nan}], "x": np.float64(-math.inf)})) == {
        "scan": [{"rss": None}], "x": None,
        "null_reasons": {"scan[0].rss": "not finite (nan)", "x": "not finite (-inf)"}}
    assert "delay contrast inf" in format_report(exact)
    path, _ = bags.get("soi-steps", 0)
    assert main(["identify", str(path), "--json"]) == 0
    strict(capsys.readouterr().out)


def test_cli_out_may_not_overwrite_the_input_or_other_files(
    bags: BagFactory, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--out is checked before the fit: never the input bag or a file in it, never a file
    that is not a params file; an existing params file is replaced."""
    import shutil

    path, _ = bags.get("soi-steps", 0)
    bag = tmp_path / "bag"
    shutil.copytree(path, bag)
    mcap = next(bag.glob("*.mcap"))
    size = mcap.stat().st_size
    notes = tmp_path / "notes.txt"
    notes.write_text("keep")
    other = tmp_path / "other"
    shutil.copytree(path, other)
    meta = other / "metadata.yaml"
    for out, why in ((mcap, f"{mcap} is inside the input {bag}"),
                     (meta, f"{meta} is the metadata of a rosbag2 bag: refusing"),
                     (bag / "p.yaml", f"{bag / 'p.yaml'} is inside the input {bag}"),
                     (notes, f"{notes} is a file that is not .yaml or .yml: refusing")):
        for cmd in ("identify", "tune"):
            assert main([cmd, str(bag), "--out", str(out)]) == 1
            err = capsys.readouterr().err
            assert why in err and len(err.strip().splitlines()) == 1, err
    assert mcap.stat().st_size == size and notes.read_text() == "keep"
    assert meta.read_text() == (path / "metadata.yaml").read_text()
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", mcap.name]
    old = tmp_path / "old.yaml"
    old.write_text("drift_observer:\n  ros__parameters:\n    a: 0.5\n")
    assert main(["identify", str(bag), "--out", str(old)]) == 0
    assert load_params_yaml(old)["a"] != 0.5
