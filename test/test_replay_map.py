"""replay with nox/drift_std and the drift map: outputs, metrics, map files across bags, bad
input (map files, parameters, operating point), synth's op-map bench."""

from __future__ import annotations

import itertools
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drift_observer.core.drift_map import DriftMap
from drift_observer.core.params import Params
from drift_observer.core.pipeline import MapConfig
from drift_observer.io.bags import (
    FLOAT64_MULTI_ARRAY,
    BagWriter,
    Series,
    open_bag,
    read_scenario,
    read_series,
)
from drift_observer.io.map_file import load_map_yaml, save_map_yaml
from drift_observer.tools.map_metrics import map_error, true_map
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

CLI = [sys.executable, "-m", "drift_observer.cli"]
MAP_TOPICS = ("nox/drift_std", "nox/estimate_map")


@pytest.fixture(scope="module")
def benches(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("opmap")
    out = {}
    for name, sc in {
        "a": Scenario(scenario="op-map", duration=600.0, seed=11),
        "b": Scenario(scenario="op-map", duration=300.0, seed=12),
        "soi": Scenario(scenario="soi-steps", duration=300.0, seed=4),
    }.items():
        write_scenario_bag(root / name, sc)
        out[name] = root / name
    return out


def cli(*args: str, ok: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=180)
    if ok:
        assert proc.returncode == 0, proc.stderr
    return proc


def replay_json(*args: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(cli("replay", *args, "--json").stdout)
    return doc


def test_outputs_metrics_and_the_learned_map(benches: dict[str, Path], tmp_path: Path) -> None:
    out, m = tmp_path / "out", tmp_path / "m.yaml"
    res = replay_json(str(benches["a"]), str(out), "--drift-map", "--map-out", str(m),
                      "--metrics-skip", "60")
    metrics = res["metrics"]
    # The map estimate beats m + theta-hat on a bench whose drift follows the operating point.
    assert metrics["estimate_map"]["rmse"] < 0.7 * metrics["estimate"]["rmse"]
    assert metrics["estimate_map"]["n"] == metrics["estimate"]["n"]
    dm = res["drift_map"]
    assert dm["map_out"] == str(m) and dm["coverage"] > 0.8
    c = dm["counters"]
    assert c["learned_steps"] > 1000 and c["no_sensor_steps"] > 0
    assert c["invalid_op_steps"] == res["drift_map"]["learner"]["delay_steps"]  # the start
    assert dm["status"].startswith(f"{dm['learned_nodes']} of 25 nodes learned")
    with open_bag(benches["a"]) as bag:
        n_model = bag.topics["/nox/model"].count
    assert c["map_estimates"] + c["fallback_estimates"] == n_model  # one per model message
    assert read_series(out, "nox/estimate_map").t_ns.size == n_model
    # The learned map against the true one, recomputed here from the map file.
    learned = load_map_yaml(m)
    sc = read_scenario(benches["a"])
    tm = true_map(sc)
    assert tm is not None and sc is not None
    with open_bag(out) as bag:
        t_last = bag.series("nox/drift").t_ns[-1]
        maps = bag.messages("nox/drift_map", FLOAT64_MULTI_ARRAY)
    err = map_error(learned, tm, (t_last - sc["start_ns"]) / 1e9)
    assert dm["error_vs_true_map"]["rmse"] == pytest.approx(err.rmse)
    assert err.rmse is not None and err.rmse < 2.0
    # nox/drift_map every 5 s of log time and at the end; the last one is the map file's.
    t = np.array([ts for ts, _ in maps])
    assert len(maps) >= 600 / 5 - 2 and np.all(np.diff(t) >= 5e9 - 1e8)
    last = np.array(maps[-1][1].data).reshape(learned.shape)
    np.testing.assert_array_equal(last, learned.values)
    assert t[-1] == t_last
    # nox/drift_std at every step from the first sensor update on; coverage recomputed.
    drift = read_series(out, "nox/drift")
    std = read_series(out, "nox/drift_std")
    true = read_series(benches["a"], "nox/true_drift")
    sensor = read_series(benches["a"], "nox/sensor")
    first = sensor.t_ns[np.isfinite(sensor.values)][0]  # the warm-up: no update before
    np.testing.assert_array_equal(std.t_ns, drift.t_ns[drift.t_ns >= first])
    i = np.searchsorted(drift.t_ns, std.t_ns)
    j = np.searchsorted(true.t_ns, std.t_ns, side="right") - 1
    err_d = drift.values[i] - true.values[j]
    with open_bag(benches["a"]) as bag:
        keep = std.t_ns >= bag.start_ns + 60 * 10**9  # --metrics-skip 60
    share = float(np.mean(np.abs(err_d[keep]) <= 2.0 * std.values[keep]))
    cov = res["drift_std_coverage"]
    assert cov["within_2_std"] == pytest.approx(share) and cov["n"] == int(keep.sum())
    assert res["final_drift_std"] == pytest.approx(std.values[-1])


def test_learning_carries_across_bags(benches: dict[str, Path], tmp_path: Path) -> None:
    m = tmp_path / "m.yaml"
    replay_json(str(benches["a"]), str(tmp_path / "o1"), "--drift-map", "--map-out", str(m))
    before = load_map_yaml(m).values
    cold = replay_json(str(benches["b"]), str(tmp_path / "o2"), "--drift-map")
    proc = cli("replay", str(benches["b"]), str(tmp_path / "o3"), "--map-in", str(m),
               "--map-out", str(m), ok=False)  # an input: replaced only with --force
    assert proc.returncode == 1 and "is map_in (not replaced without --force)" in proc.stderr
    assert not (tmp_path / "o3").exists() and load_map_yaml(m).values.tobytes() == \
        before.tobytes()
    warm = replay_json(str(benches["b"]), str(tmp_path / "o3"), "--map-in", str(m),
                       "--map-out", str(m), "--force")  # updated in place
    # Bag b's bench has another map (another seed): the map from a does not fit b, so the
    # warm start is not better; what carries is the state. Here: the map file is the
    # start, every node learned in a starts learned in b (no fallback for them).
    assert warm["drift_map"]["counters"]["fallback_estimates"] < \
        cold["drift_map"]["counters"]["fallback_estimates"]
    after = load_map_yaml(m)
    assert np.isfinite(after.values).sum() >= np.isfinite(before).sum()
    assert not np.allclose(after.values[np.isfinite(before)], before[np.isfinite(before)])


def test_same_bench_warm_start_beats_cold(tmp_path: Path) -> None:
    """The same engine (same seed: the same true map) on two days: day 2 starts from day 1's
    map and is right from the first transients on."""
    day1, day2 = tmp_path / "d1", tmp_path / "d2"
    write_scenario_bag(day1, Scenario(scenario="op-map", duration=600.0, seed=21))
    write_scenario_bag(day2, Scenario(scenario="op-map", duration=200.0, seed=21,
                                      start=1_700_100_000.0))
    m = tmp_path / "m.yaml"
    p = Params()
    cfg = MapConfig.from_params(p)
    replay_bag(day1, tmp_path / "o1", p, drift_map=cfg, map_out=m)
    cold = replay_bag(day2, tmp_path / "o2", p, drift_map=cfg, metrics_skip_s=15.0)
    warm = replay_bag(day2, tmp_path / "o3", p, drift_map=cfg, map_in=m, metrics_skip_s=15.0)
    assert cold.metrics is not None and warm.metrics is not None
    rc = cold.metrics["estimate_map"].as_dict()["rmse"]
    rw = warm.metrics["estimate_map"].as_dict()["rmse"]
    assert rw is not None and rc is not None and rw < 0.8 * rc


def test_map_files_refused_with_a_reason(benches: dict[str, Path], tmp_path: Path) -> None:
    other = tmp_path / "other.yaml"
    save_map_yaml(other, DriftMap([0.0, 1.0], [0.0, 1.0]))
    corrupt = tmp_path / "corrupt.yaml"
    corrupt.write_text("speed_breakpoints: [1, 2]\nvalues: [")
    huge = tmp_path / "huge.yaml"  # issue 15: 1e308 was accepted, estimate_map -1.8e308
    d = MapConfig().new_map().to_dict()
    d["values"][1][2], d["counts"][1][2] = 1e308, 1
    huge.write_text(yaml.safe_dump(d))
    for path, why in ((other, "drift map grid differs: speed_breakpoints [0.0, 1.0] in the "
                              "map"),
                      (corrupt, "not valid YAML"),
                      (huge, "values[1][2] must be NaN or within ±5500 ppm"),
                      (tmp_path / "missing.yaml", "missing.yaml: no such file")):
        proc = cli("replay", str(benches["b"]), str(tmp_path / "o"), "--map-in", str(path),
                   ok=False)
        assert proc.returncode == 1 and why in proc.stderr, proc.stderr
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
        assert not (tmp_path / "o").exists()
    proc = cli("replay", str(benches["b"]), str(tmp_path / "o"), "--map-out", "m.yaml",
               ok=False)
    assert proc.returncode != 0 and "--map-out needs the drift map" in proc.stderr
    # An existing map file is replaced only with --force (also when it is --map-in).
    m = tmp_path / "m.yaml"
    save_map_yaml(m, MapConfig().new_map())
    proc = cli("replay", str(benches["b"]), str(tmp_path / "o"), "--drift-map", "--map-out",
               str(m), ok=False)
    assert proc.returncode != 0 and "exists" in proc.stderr and not (tmp_path / "o").exists()
    cli("replay", str(benches["b"]), str(tmp_path / "o"), "--map-in", str(m), "--map-out",
        str(m), "--force")
    assert np.isfinite(load_map_yaml(m).values).any()


def test_variance_settings_outside_their_domain_refused(benches: dict[str, Path],
                                                        tmp_path: Path) -> None:
    """Issue 15: max_var = initial_var = 1e300 gave a math domain error and a -inf variance;
    now outside the domain, refused in one line naming the parameter."""
    params = tmp_path / "p.yaml"
    params.write_text("drift_observer:\n  ros__parameters:\n    drift_map:\n      enabled: true\n"
                      "      max_var: 1.0e+300\n      initial_var: 1.0e+300\n")
    before = params.read_bytes()
    proc = cli("replay", str(benches["b"]), str(tmp_path / "o"), "--params", str(params),
               ok=False)
    assert proc.returncode != 0 and "max_var" in proc.stderr and "1e+08" in proc.stderr, \
        proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists() and params.read_bytes() == before


def test_drift_map_file_in_the_params(benches: dict[str, Path], tmp_path: Path) -> None:
    """The node's drift_map.file is replay's start map too; another grid is refused."""
    m = tmp_path / "m.yaml"
    replay_json(str(benches["a"]), str(tmp_path / "o1"), "--drift-map", "--map-out", str(m))
    f = tmp_path / "p.yaml"
    f.write_text(f"drift_observer:\n  ros__parameters:\n    drift_map:\n      enabled: true\n"
                 f"      file: {m}\n")
    res = replay_json(str(benches["b"]), str(tmp_path / "o2"), "--params", str(f))
    assert res["drift_map"]["counters"]["learned_steps"] > 0
    cold = replay_json(str(benches["b"]), str(tmp_path / "o3"), "--drift-map")
    assert res["drift_map"]["counters"]["fallback_estimates"] < \
        cold["drift_map"]["counters"]["fallback_estimates"]
    other = tmp_path / "other.yaml"
    save_map_yaml(other, DriftMap([0.0, 1.0], [0.0, 1.0]))
    f.write_text(f.read_text().replace(str(m), str(other)))
    proc = cli("replay", str(benches["b"]), str(tmp_path / "o4"), "--params", str(f), ok=False)
    assert proc.returncode == 1 and proc.stderr.startswith(
        "drift-observer replay: error: drift_map.file: map file ") and "grid differs" in proc.stderr


def test_params_file_nested_or_dotted_and_bad_grid(benches: dict[str, Path],
                                                   tmp_path: Path) -> None:
    nested = tmp_path / "nested.yaml"
    nested.write_text("drift_observer:\n  ros__parameters:\n    drift_map:\n"
                      "      enabled: true\n      speed_breakpoints: [1000.0, 2000.0, 3000.0]\n"
                      "      fuel_breakpoints: [5.0, 25.0, 45.0]\n")
    dotted = tmp_path / "dotted.yaml"
    dotted.write_text("drift_observer:\n  ros__parameters:\n    drift_map.enabled: true\n"
                      "    drift_map.speed_breakpoints: [1000.0, 2000.0, 3000.0]\n"
                      "    drift_map.fuel_breakpoints: [5.0, 25.0, 45.0]\n")
    results = [replay_json(str(benches["b"]), str(tmp_path / f"o{i}"), "--params", str(f))
               for i, f in enumerate((nested, dotted))]
    for r in results:
        assert r["drift_map"]["speed_breakpoints"] == [1000.0, 2000.0, 3000.0]
        assert r["params"]["drift_map.enabled"] is True
    assert results[0]["drift_map"]["counters"] == results[1]["drift_map"]["counters"]
    for bad, why in (("[1000.0, 900.0]", "drift_map.speed_breakpoints must be strictly "
                                         "increasing, got 1000.0 then 900.0 at index 1"),
                     ("[1000.0]", "drift_map.speed_breakpoints must have at least 2 values"),
                     ("[1000.0, .inf]", "drift_map.speed_breakpoints must be finite")):
        f = tmp_path / "bad.yaml"
        f.write_text(f"drift_observer:\n  ros__parameters:\n    drift_map:\n      enabled: true"
                     f"\n      speed_breakpoints: {bad}\n")
        proc = cli("replay", str(benches["b"]), str(tmp_path / "ob"), "--params", str(f),
                   ok=False)
        assert proc.returncode == 1 and why in proc.stderr, proc.stderr


def test_bad_operating_point_no_learning_and_fallback(benches: dict[str, Path],
                                                      tmp_path: Path) -> None:
    """A bag whose speed channel goes NaN, implausible (negative) and silent (stale) for a
    while: no learning from those stretches, the fallback m + θ̂ there, all counted."""
    src = benches["b"]
    bad = tmp_path / "bad"
    with open_bag(src) as bag:
        series = {t: bag.series(t) for t in bag.float64_topics()}
    sp = series["/engine/speed"]
    t_rel = (sp.t_ns - sp.t_ns[0]) / 1e9
    v = sp.values.copy()
    v[(t_rel >= 100) & (t_rel < 130)] = math.nan
    v[(t_rel >= 150) & (t_rel < 180)] = -50.0
    silent = (t_rel >= 200) & (t_rel < 230)
    series["/engine/speed"] = Series(sp.t_ns[~silent], v[~silent])
    with BagWriter(bad) as w:
        for t in series:
            w.add_topic(t)
        w.write(series)
    res = replay_json(str(bad), str(tmp_path / "o"), "--drift-map")
    dm = res["drift_map"]
    assert dm["rejected_speed"] == int(np.count_nonzero(np.isnan(v[~silent])))
    c = dm["counters"]
    assert c["invalid_op_steps"] >= 3 * 300 - 3 * 40  # 3 x 30 s, less the windows' edges
    est = read_series(tmp_path / "o", "nox/estimate")
    em = read_series(tmp_path / "o", "nox/estimate_map")
    rel = (est.t_ns - est.t_ns[0]) / 1e9
    for a, b in ((100.5, 130), (150.5, 180), (200.6, 230)):
        sel = (rel >= a) & (rel < b)
        np.testing.assert_array_equal(em.values[sel], est.values[sel])  # the fallback
    ok = (rel >= 60) & (rel < 95)
    assert np.mean(em.values[ok] != est.values[ok]) > 0.5  # the map elsewhere


def test_drift_std_only_without_map_and_its_coverage(benches: dict[str, Path],
                                                     tmp_path: Path) -> None:
    res = replay_json(str(benches["soi"]), str(tmp_path / "o"), "--metrics-skip", "60")
    assert res["drift_map"] is None
    cov = res["drift_std_coverage"]
    # 0.961 with the grid-snapped filter; 0.996 with the per-sample one (DESIGN §12): drift_std
    # reads innovations as Δθ̂ / k1 of the steady-state gain, and this bench's sensor, 2 ms
    # jitter around the grid, has about half its samples off the grid (exact, larger gains):
    # the band is too wide until drift_std follows §12 (issue 25 §5).
    assert 0.88 <= cov["within_2_std"] <= 0.998 and cov["n"] > 2000
    with open_bag(tmp_path / "o") as bag:
        assert "/nox/drift_std" in bag.topics and not bag.has("nox/estimate_map")
        assert bag.resolve("nox/drift_map") is None
    text = cli("replay", str(benches["soi"]), str(tmp_path / "o2"), "--metrics-skip", "60")
    assert f"|drift error| <= 2 std at {100 * cov['within_2_std']:.1f} %" in text.stdout


def test_synth_op_map_cli(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = cli("synth", str(out), "--scenario", "op-map", "--duration", "120", "--seed", "3",
               "--ageing-rate", "36", "--map-amplitude", "15")
    assert "scenario op-map, 120 s" in proc.stdout and "ageing 36 ppm/h" in proc.stdout
    sc = read_scenario(out)
    assert sc is not None and sc["scenario"] == "op-map" and sc["model_noise"] == 1.0
    assert sc["ageing"]["rate"] == 36.0 and sc["op_map"]["map_amplitude"] == 15.0
    tm = true_map(sc)
    assert tm is not None and tm.values.shape == (5, 5)
    # The true drift on the step grid is the true map at the operating point + ageing at
    # the dwells (the engine topics are measured with noise: compare at the true schedule).
    td = read_series(out, "nox/true_drift")
    t_rel = (td.t_ns - sc["start_ns"]) / 1e9
    sched = sc["op_schedule"]
    sbp, fbp = list(tm.speed_breakpoints), list(tm.fuel_breakpoints)
    for (t0, s, f), (t1, s1, f1) in itertools.pairwise(sched):
        if (s, f) != (s1, f1) or t1 > 120:
            continue
        sel = (t_rel >= t0) & (t_rel <= t1)
        expect = tm.values[sbp.index(s), fbp.index(f)] + 36.0 * t_rel[sel] / 3600.0
        np.testing.assert_allclose(td.values[sel], expect, atol=1e-9)
    with open_bag(out) as bag:
        assert {"/engine/speed", "/engine/fuel_mass", "/nox/true_drift"} <= set(bag.topics)
    shutil.rmtree(out)
