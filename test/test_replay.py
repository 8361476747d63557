"""Offline replay: accuracy on synthetic benches, equivalence with the step loop, output
format and timing, and clean failures on bad input."""

from __future__ import annotations

import itertools
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _reference_kf import reference_filter
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from drift_observer.core.params import Params
from drift_observer.core.sampling import Sampler
from drift_observer.errors import InputError
from drift_observer.io.bags import FLOAT64, BagWriter, Series, open_bag, read_series
from drift_observer.io.params_file import write_params_yaml
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

TS = get_typestore(Stores.ROS2_JAZZY)
CLI = [sys.executable, "-m", "drift_observer.cli"]
OUT_TOPICS = ("nox/estimate", "nox/drift", "nox/estimate_aligned")


@pytest.fixture(scope="module")
def benches(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("benches")
    bags = {
        "soi0": Scenario(scenario="soi-steps", duration=60.0, seed=0),
        "soi1": Scenario(scenario="soi-steps", duration=60.0, seed=1),
        "eudc": Scenario(scenario="eudc", duration=400.0, seed=2),
    }
    for name, sc in bags.items():
        write_scenario_bag(root / name, sc)
    return {name: root / name for name in bags}


def _replay_cli(bag: Path, out: Path, *extra: str) -> dict[str, Any]:
    proc = subprocess.run([*CLI, "replay", str(bag), str(out), "--json", *extra],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # no progress bar when stderr is not a TTY
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


@pytest.mark.parametrize("name", ["soi0", "soi1", "eudc"])
def test_accuracy_vs_truth(benches: dict[str, Path], tmp_path: Path, name: str) -> None:
    res = _replay_cli(benches[name], tmp_path / "out", "--metrics-skip", "15")
    m = res["metrics"]
    model, aligned, est = m["model"]["rmse"], m["aligned"]["rmse"], m["estimate"]["rmse"]
    assert model > 20.0  # the drift (40 ppm amplitude) dominates the raw model error
    # The aligned estimate (eq. 26) and the causal estimate are far closer to the truth.
    assert aligned < 0.3 * model and aligned < 9.0
    assert est < 0.33 * model and est < 10.0
    assert abs(m["aligned"]["mean_error"]) < 1.5 and abs(m["estimate"]["mean_error"]) < 2.5
    assert m["sensor"]["rmse"] > aligned  # the lagged sensor alone is worse too
    assert res["rejected"]["sensor"] == 100  # the 10 s NaN warm-up at 10 Hz
    # The drift estimate tracks the true drift (theta = truth - model).
    t, drift = read_series(tmp_path / "out", "nox/drift")
    tt, true = read_series(tmp_path / "out", "nox/true_drift")
    ok = (t - t[0]) / 1e9 > 15.0
    true_at = np.interp(t[ok], tt, true)
    # (soi1: 8.06 for the per-sample filter, equal to test/_reference_kf.py; 6.58 for the
    # grid-snapped one it replaced, with the same parameters - a noise realisation at the
    # bench's half-step delay mismatch, tau 0.75 s = 7.5 steps; soi0 and eudc improved)
    assert np.sqrt(np.mean((drift[ok] - true_at) ** 2)) < 8.5


def test_estimate_has_no_sensor_lag(benches: dict[str, Path], tmp_path: Path) -> None:
    """Right after each SOI step the estimate follows the truth; the sensor lags behind."""
    replay_bag(benches["soi0"], tmp_path / "out", Params())
    te, est = read_series(tmp_path / "out", "nox/estimate")
    tt, truth = read_series(tmp_path / "out", "nox/truth")
    np.testing.assert_array_equal(te, tt)
    ts, sensor = read_series(tmp_path / "out", "nox/sensor")
    jumps = np.flatnonzero(np.abs(np.diff(truth)) > 40.0) + 1
    checked = 0
    for j in jumps:
        t_step = tt[j]
        if (t_step - tt[0]) / 1e9 < 15.0:
            continue
        win = (tt >= t_step) & (tt < t_step + 1_000_000_000)
        jump = abs(truth[j] - truth[j - 1])
        est_err = np.sqrt(np.mean((est[win] - truth[win]) ** 2))
        sw = (ts >= t_step) & (ts < t_step + 1_000_000_000)
        sens_err = np.sqrt(np.mean((sensor[sw] - np.interp(ts[sw], tt, truth)) ** 2))
        assert est_err < 12.0 and est_err < 0.25 * jump
        assert sens_err > 0.5 * jump  # the sensor has not even started to respond
        checked += 1
    assert checked >= 4


def _loop_reference(bag: Path, p: Params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Message by message: Sampler.advance before each message gives the steps and their
    model values (the last steps are those up to the bag's last message, on any topic, as
    ``play --clock`` ends); θ̂ from the independent per-sample Kalman filter
    (test/_reference_kf.py) with every valid sensor sample at its log time (DESIGN §12)."""
    tm, vm = read_series(bag, "nox/model")
    ts, vs = read_series(bag, "nox/sensor")
    msgs = sorted(itertools.chain(((t, 0, v) for t, v in zip(tm.tolist(), vm.tolist())),
                                  ((t, 1, v) for t, v in zip(ts.tolist(), vs.tolist()))))
    sampler = Sampler(p.sample_period, p.sensor_timeout, p.model_timeout)
    out_t: list[int] = []
    out_m: list[float] = []

    def steps(now: int, inclusive: bool) -> None:
        st = sampler.advance(now, inclusive=inclusive)
        for t, m in zip(st.t_ns.tolist(), st.model.tolist()):
            if np.isfinite(m):
                out_t.append(t)
                out_m.append(m)

    for t, kind, v in msgs:
        steps(t, inclusive=False)
        if kind == 0:
            sampler.add_model(t, v)
        else:
            sampler.add_sensor(t, v)
    with open_bag(bag) as b:  # the end of the bag: its last message on any topic
        steps(b.end_ns, inclusive=True)
    t_k, m_k = np.array(out_t), np.array(out_m)
    fin = np.isfinite(vs)
    theta = reference_filter(t_k, m_k, ts[fin], vs[fin], p.a, p.noise_ratio, p.delay_steps,
                             round(p.sample_period * 1e9), p.initial_drift)
    d = p.delay_steps
    u = np.concatenate((np.full(d, m_k[0]), m_k))[: m_k.size]  # u_k = m_{k-d}, padded
    return t_k, theta, u + theta


def test_replay_equals_the_per_sample_reference(benches: dict[str, Path], tmp_path: Path) -> None:
    p = Params.create(a=0.85, tau=0.6, noise_ratio=0.2, sensor_timeout=0.5)
    res = replay_bag(benches["eudc"], tmp_path / "out", p, chunk_messages=5_000)
    ref_t, ref_d, ref_a = _loop_reference(benches["eudc"], p)
    t, drift = read_series(tmp_path / "out", "nox/drift")
    np.testing.assert_array_equal(t, ref_t)
    np.testing.assert_allclose(drift, ref_d, rtol=0, atol=1e-9)
    # The aligned estimate at the time it describes; the first d steps describe times before
    # the recording and are not written.
    ta, aligned = read_series(tmp_path / "out", "nox/estimate_aligned")
    with open_bag(benches["eudc"]) as b:
        start = b.start_ns
    ref_ta = ref_t - p.delay_steps * 100_000_000
    inside = ref_ta >= start
    assert 0 < np.count_nonzero(~inside) <= p.delay_steps
    np.testing.assert_array_equal(ta, ref_ta[inside])
    np.testing.assert_allclose(aligned, ref_a[inside], rtol=0, atol=1e-9)
    assert res.steps == ref_t.size
    # nox/estimate: every model message, m + theta after the last step at or before it
    # (the live node under sim time, see test_live_core_at_log_times_equals_replay).
    tm, vm = read_series(benches["eudc"], "nox/model")
    te, est = read_series(tmp_path / "out", "nox/estimate")
    np.testing.assert_array_equal(te, tm)
    idx = np.searchsorted(ref_t, tm, side="right") - 1
    theta = np.where(idx >= 0, ref_d[np.maximum(idx, 0)], p.initial_drift)
    np.testing.assert_allclose(est, vm + theta, rtol=0, atol=1e-9)
    # One chunk at a time or all at once: the same result.
    replay_bag(benches["eudc"], tmp_path / "out2", p)
    # (block-parallel scan: equal to rounding)
    np.testing.assert_allclose(read_series(tmp_path / "out2", "nox/drift").values, drift,
                               rtol=0, atol=1e-9)


def test_output_is_readable_by_rosbags_and_mcap(benches: dict[str, Path],
                                                tmp_path: Path) -> None:
    out = tmp_path / "out"
    replay_bag(benches["soi1"], out, Params())
    ours = {t: read_series(out, t) for t in (*OUT_TOPICS, "nox/model", "nox/sensor")}
    with AnyReader([out], default_typestore=TS) as r:
        conns = [c for c in r.connections if c.topic.removeprefix("/") in ours]
        got: dict[str, list[tuple[int, float]]] = {t: [] for t in ours}
        for c, t, raw in r.messages(connections=conns):
            got[c.topic.removeprefix("/")].append((t, r.deserialize(raw, c.msgtype).data))  # type: ignore[attr-defined]
    for topic, (t, v) in ours.items():
        np.testing.assert_array_equal(np.array([x[0] for x in got[topic]]), t)
        np.testing.assert_array_equal(np.array([x[1] for x in got[topic]]), v)
    mcap = next(out.glob("*.mcap"))
    counts: dict[str, int] = {}
    last = 0
    for msg in read_ros2_messages(str(mcap), log_time_order=False):
        assert msg.log_time_ns >= last  # written in log-time order
        last = msg.log_time_ns
        counts[msg.channel.topic] = counts.get(msg.channel.topic, 0) + 1
        if msg.channel.topic == "/nox/drift":
            assert msg.log_time_ns % 100_000_000 == 0  # on the step grid
    assert {t: counts["/" + t] for t in ours} == {t: s.t_ns.size for t, s in ours.items()}
    with open_bag(out) as bag:  # inputs copied, scenario metadata kept
        assert {"/nox/truth", "/engine/speed", "/nox/true_drift"} <= set(bag.topics)
        assert "drift_observer.scenario" in bag.custom_data


def test_params_yaml_and_overrides(benches: dict[str, Path], tmp_path: Path) -> None:
    yml = tmp_path / "p.yaml"
    write_params_yaml(yml, {"a": 0.8, "tau": 0.5, "noise_ratio": 0.3, "sensor_timeout": 2.0})
    res = _replay_cli(benches["soi0"], tmp_path / "o1", "--params", str(yml))
    assert res["params"]["a"] == 0.8 and res["params"]["tau"] == 0.5
    assert res["params"]["sensor_timeout"] == 2.0
    res = _replay_cli(benches["soi0"], tmp_path / "o2", "--params", str(yml), "--a", "0.85",
                      "--noise-ratio", "0.5")
    assert res["params"]["a"] == 0.85 and res["params"]["noise_ratio"] == 0.5
    again = _replay_cli(benches["soi0"], tmp_path / "o3", "--params", str(yml), "--a", "0.85",
                        "--noise-ratio", "0.5")
    assert again["final_drift"] == res["final_drift"]  # deterministic
    assert again["metrics"] == res["metrics"]


# ----------------------------------------------------------------------------- bad input


def _float64(v: float) -> bytes:
    return b"\x00\x01\x00\x00" + np.float64(v).tobytes()


def _plain_bag(path: Path, msgs: list[tuple[str, str, int, bytes]],
               topics: tuple[tuple[str, str], ...] = ()) -> None:
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, typ in (*topics, *((m[0], m[1]) for m in msgs)):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=TS)
        for topic, _, t, raw in msgs:
            w.write(conns[topic], t, raw)


def _make_bad(kind: str, d: Path, good: Path) -> Path:
    t0 = 1_700_000_000 * 10**9
    if kind == "missing":
        return d / "nope"
    if kind == "text-file":
        (d / "notes.md").write_text("not a bag\n")
        return d / "notes.md"
    if kind == "text-as-csv":  # .txt is a CSV export's suffix too: read as a recording
        (d / "notes.txt").write_text("not a bag\n")
        return d / "notes.txt"
    if kind == "dir-without-metadata":
        (d / "dir").mkdir()
        return d / "dir"
    if kind == "garbage-mcap":
        (d / "g.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 100)
        return d / "g.mcap"
    if kind in ("truncated-dir", "truncated-mcap", "corrupt-mcap"):
        bag = d / "bag"
        shutil.copytree(good, bag)
        mcap = next(bag.glob("*.mcap"))
        data = bytearray(mcap.read_bytes())
        if kind == "corrupt-mcap":
            n = len(data)
            data[int(0.3 * n): int(0.6 * n)] = b"\xff" * (int(0.6 * n) - int(0.3 * n))
        else:
            data = data[: len(data) // 2]
        mcap.write_bytes(bytes(data))
        return bag if kind != "truncated-mcap" else mcap
    msgs: list[tuple[str, str, int, bytes]] = []
    topics: tuple[tuple[str, str], ...] = ()
    if kind == "missing-topic":
        msgs = [("nox/model", FLOAT64, t0 + i * 10**7, _float64(1.0)) for i in range(100)]
    elif kind == "wrong-type":
        msgs = [("nox/model", FLOAT64, t0 + i * 10**7, _float64(1.0)) for i in range(100)]
        msgs.append(("nox/sensor", "std_msgs/msg/String", t0 + 5, b"\x00\x01\x00\x00" +
                     b"\x01\x00\x00\x00\x00"))
    elif kind == "empty":
        topics = (("nox/model", FLOAT64), ("nox/sensor", FLOAT64))
    elif kind == "no-topics":
        pass
    elif kind == "non-monotonic":
        msgs = [("nox/model", FLOAT64, t0 + i * 10**7, _float64(1.0)) for i in range(100)]
        msgs += [("nox/sensor", FLOAT64, t0 + t * 10**8, _float64(2.0)) for t in (1, 3, 2, 4)]
    else:
        raise AssertionError(kind)
    _plain_bag(d / "bag", msgs, topics)
    return d / "bag"


BAD = ["missing", "text-file", "text-as-csv", "dir-without-metadata", "garbage-mcap",
       "truncated-dir",
       "truncated-mcap", "corrupt-mcap", "missing-topic", "wrong-type", "empty", "no-topics",
       "non-monotonic"]
EXPECT = {
    "missing": "no such file", "text-file": "not a bag", "dir-without-metadata": "metadata",
    "text-as-csv": "a recording needs a time column and at least one channel",
    "garbage-mcap": "cannot read bag", "truncated-dir": "cannot read bag",
    "truncated-mcap": "cannot read bag", "corrupt-mcap": "corrupt", "missing-topic":
    "no topic 'nox/sensor'", "wrong-type": "has type std_msgs/msg/String", "empty": "empty",
    "no-topics": "empty", "non-monotonic": "not monotonic",
}


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_fails_cleanly(benches: dict[str, Path], tmp_path: Path, kind: str) -> None:
    src = tmp_path / "src"
    src.mkdir()
    bad = _make_bad(kind, src, benches["soi0"])
    outdir = tmp_path / "outdir"
    outdir.mkdir()
    proc = subprocess.run([*CLI, "replay", str(bad), str(outdir / "OUT")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("drift-observer replay: error: ")
    assert EXPECT[kind] in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert list(outdir.iterdir()) == []  # nothing half-written, no temporary left


def test_existing_output_is_not_overwritten(benches: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    with BagWriter(out) as w:
        w.write({"x": Series(np.array([1], dtype=np.int64), np.array([1.0]))})
    proc = subprocess.run([*CLI, "replay", str(benches["soi0"]), str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "exists" in proc.stderr
    assert set(open_bag(out).topics) == {"/x"}
    _replay_cli(benches["soi0"], out, "--force")
    assert "/nox/drift" in open_bag(out).topics


def test_live_core_at_log_times_equals_replay(benches: dict[str, Path], tmp_path: Path) -> None:
    """The live node's ROS-free core, fed each message at its log time and ticked at every
    message time (what the node sees under play --clock), gives replay's drift."""
    from drift_observer.ros.live import LiveObserver

    replay_bag(benches["soi0"], tmp_path / "out", Params())
    ref = read_series(tmp_path / "out", "nox/drift").values
    tm, vm = read_series(benches["soi0"], "nox/model")
    ts, vs = read_series(benches["soi0"], "nox/sensor")
    msgs = sorted(itertools.chain(((t, 0, v) for t, v in zip(tm.tolist(), vm.tolist())),
                                  ((t, 1, v) for t, v in zip(ts.tolist(), vs.tolist()))))
    live = LiveObserver(Params())
    got: list[float] = []
    for t, kind, v in msgs:
        got += live.tick(t).drift  # the clock reaches t before the message arrives
        if kind == 0:
            live.on_model(t, v)
        else:
            live.on_sensor(t, v)
    with open_bag(benches["soi0"]) as b:
        got += live.tick(b.end_ns).drift
    np.testing.assert_allclose(np.array(got), ref, rtol=0, atol=1e-9)


def test_sim_time_arrival_order_equals_replay_on_grid_stamps(tmp_path: Path) -> None:
    """Model stamps exactly on the step grid (no jitter): the node's sim-time core
    (ArrivalOrder: /clock set to each message's log time just before it) publishes replay's
    nox/estimate value by value, i.e. m + theta of the steps at or before the message (a
    model message on a grid time gets that step's θ̂ₖ|ₖ, with the sensor sample of the same
    time, DESIGN §12), and replay's nox/drift."""
    from drift_observer.ros.live import CLOCK, MODEL, SENSOR, ArrivalOrder, LiveObserver

    bag = tmp_path / "grid"
    write_scenario_bag(bag, Scenario(duration=20.0, warmup=3.0, step_period=4.0, jitter=0.0,
                                     seed=5))
    replay_bag(bag, tmp_path / "out", Params())
    ref_t, ref_d = read_series(tmp_path / "out", "nox/drift")
    te, ref_e = read_series(tmp_path / "out", "nox/estimate")
    tm, vm = read_series(bag, "nox/model")
    ts, vs = read_series(bag, "nox/sensor")
    on_grid = np.isin(tm, ref_t)
    assert on_grid.sum() >= 150  # every 10th model message lies on a step time
    # The test has teeth: "steps at or before" the message would give other estimates there.
    right = np.searchsorted(ref_t, tm, side="right")
    left = np.searchsorted(ref_t, tm, side="left")
    assert np.count_nonzero(right != left) == on_grid.sum()

    msgs = sorted(itertools.chain(((t, MODEL, v) for t, v in zip(tm.tolist(), vm.tolist())),
                                  ((t, SENSOR, v) for t, v in zip(ts.tolist(), vs.tolist()))))
    arrivals = ArrivalOrder(LiveObserver(Params()))
    received = itertools.count()
    clock = -1
    for t, kind, v in msgs:
        if t != clock:  # play --clock: the clock is set to the message's time before it
            arrivals.add(CLOCK, next(received), int(t))
            clock = t
        arrivals.add(kind, next(received), v)
    with open_bag(bag) as b:
        # The steps up to the end (a clock past the last message; ArrivalOrder takes clock
        # values as floats, 256 ns resolution at these times, so not just end + 1 ns).
        arrivals.add(CLOCK, next(received), int(b.end_ns + 1_000_000))
    estimates, out = arrivals.process()
    np.testing.assert_array_equal(np.array(out.t_ns), ref_t)
    np.testing.assert_allclose(np.array(out.drift), ref_d, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(te, tm)
    np.testing.assert_allclose(np.array(estimates), ref_e, rtol=0, atol=1e-9)
    # Replay's estimate on a grid time is m + θ̂ of that very step (not of the one before).
    j = right - 1
    np.testing.assert_allclose(ref_e, vm + np.where(j >= 0, ref_d[np.maximum(j, 0)], 0.0),
                               rtol=0, atol=1e-9)


def test_bag_starting_at_time_zero(tmp_path: Path) -> None:
    """synth --start 0: the first d aligned values describe times before 0 (before the
    recording); they are not written, and nothing crashes (was: struct.error traceback)."""
    bag, out = tmp_path / "x", tmp_path / "out"
    proc = subprocess.run([*CLI, "synth", str(bag), "--scenario", "soi-steps", "--duration",
                           "20", "--start", "0"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    res = _replay_cli(bag, out)
    assert res["steps"] == 201
    ta, _ = read_series(out, "nox/estimate_aligned")
    td, _ = read_series(out, "nox/drift")
    d = Params().delay_steps
    assert ta[0] == 0 and ta.size == td.size - d  # t_k - d*T >= 0 only
    np.testing.assert_array_equal(ta, td[d:] - d * 100_000_000)
    assert res["metrics"]["aligned"]["n"] == ta.size
    with open_bag(out) as b:
        assert b.start_ns == 0


def test_absolute_topic_names_through_replay_identify_and_tune(benches: dict[str, Path],
                                                                tmp_path: Path) -> None:
    """A bag as ``ros2 bag record`` writes it (/nox/model, /nox/sensor, ...): replay writes
    /nox/estimate etc. with the same values as for the relative-name bag; identify and tune
    read it too."""
    from _topics import absolute_copy

    from drift_observer.cli import main

    bag = tmp_path / "abs"
    assert "/nox/model" in absolute_copy(benches["soi0"], bag)
    res = _replay_cli(bag, tmp_path / "out")
    ref = _replay_cli(benches["soi0"], tmp_path / "ref")
    assert res["metrics"] == ref["metrics"] and res["final_drift"] == ref["final_drift"]
    assert res["truth_topic"] == "/nox/truth"
    with open_bag(tmp_path / "out") as b:
        names = set(b.topics)
    assert {"/nox/model", "/nox/estimate", "/nox/drift", "/nox/estimate_aligned"} <= names
    assert not names & {"nox/estimate", "nox/drift", "nox/estimate_aligned"}
    for t in OUT_TOPICS:
        got, want = read_series(tmp_path / "out", "/" + t), read_series(tmp_path / "ref", t)
        np.testing.assert_array_equal(got.t_ns, want.t_ns)
        np.testing.assert_array_equal(got.values, want.values)
    # Explicit names, either form.
    again = _replay_cli(bag, tmp_path / "out2", "--model-topic", "/nox/model",
                        "--sensor-topic", "nox/sensor", "--truth-topic", "nox/truth")
    assert again["metrics"] == ref["metrics"]
    # identify and tune go through the same topic matching.
    params = tmp_path / "p.yaml"
    assert main(["identify", str(bag), "--json", "--out", str(params)]) == 0
    assert main(["tune", str(bag), "--params", str(params), "--json"]) == 0


def test_other_topic_names_and_namespaced_outputs(benches: dict[str, Path],
                                                 tmp_path: Path) -> None:
    """--model-topic etc. choose the inputs; outputs go to the model topic's namespace."""
    from drift_observer.tools.replay import output_topics

    assert output_topics("nox/model") == tuple("/" + t for t in OUT_TOPICS)  # fully qualified
    assert output_topics("/nox/model") == tuple("/" + t for t in OUT_TOPICS)
    assert output_topics("/bench/nox/model") == tuple("/bench/" + t for t in OUT_TOPICS)
    assert output_topics("bench/nox/model") == tuple("/bench/" + t for t in OUT_TOPICS)
    assert output_topics("engine/m") == tuple("/" + t for t in OUT_TOPICS)
    with open_bag(benches["soi1"]) as b:
        src = {t: b.series(t) for t in b.float64_topics()}
    bag = tmp_path / "ns"
    with BagWriter(bag) as w:
        w.write({"/bench" + t: s for t, s in src.items()})  # t: /nox/model, ...
    ref = _replay_cli(benches["soi1"], tmp_path / "ref")
    res = _replay_cli(bag, tmp_path / "out", "--model-topic", "/bench/nox/model",
                      "--sensor-topic", "bench/nox/sensor", "--truth-topic", "/bench/nox/truth")
    assert res["metrics"] == ref["metrics"]
    with open_bag(tmp_path / "out") as b:
        assert {"/bench/" + t for t in OUT_TOPICS} <= set(b.topics)
    proc = subprocess.run([*CLI, "replay", str(bag), str(tmp_path / "o3")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "no topic 'nox/model'" in proc.stderr


def test_replaying_a_replayed_bag_recomputes_the_outputs(benches: dict[str, Path],
                                                        tmp_path: Path) -> None:
    first, second = tmp_path / "r1", tmp_path / "r2"
    _replay_cli(benches["soi0"], first)
    proc = subprocess.run([*CLI, "replay", str(first), str(second)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert ("recomputed (the input's old outputs dropped): /nox/drift, /nox/drift_std, "
            "/nox/estimate, /nox/estimate_aligned") in proc.stdout
    assert "not copied" not in proc.stdout
    for t in (*OUT_TOPICS, "nox/drift_std"):  # once each, the same values
        a, b = read_series(first, t), read_series(second, t)
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_array_equal(a.values, b.values)
    with open_bag(second) as b2, open_bag(first) as b1:
        assert {t: i.count for t, i in b2.topics.items()} == {
            t: i.count for t, i in b1.topics.items()}


def test_output_may_not_be_the_input(benches: dict[str, Path], tmp_path: Path) -> None:
    """OUT is never IN, inside IN, IN's data file or a directory holding IN, however it is
    spelled (``..``, a symlink): one line naming how, --force or not, and nothing changes.
    (Was: ``replay bench bench/bench.mcap --force`` exited 0 and replaced the data file.)"""
    bag = tmp_path / "b"
    shutil.copytree(benches["soi0"], bag)
    mcap = next(bag.glob("*.mcap"))
    (tmp_path / "link").symlink_to(bag)
    (tmp_path / "sub").mkdir()
    before = sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in bag.iterdir())
    cases = [
        ([bag, bag], "is the input"),
        ([bag, tmp_path / "sub" / ".." / "b"], "is the input"),
        ([bag, tmp_path / "link"], "is the input"),
        ([bag, mcap], "is inside the input"),  # the bag's data file
        ([bag, tmp_path / "link" / mcap.name], "is inside the input"),
        ([bag, bag / "new.mcap"], "is inside the input"),
        ([mcap, bag], "holds the input"),
        ([bag, tmp_path], "holds the input"),
        ([mcap, mcap], "is the input"),
    ]
    for (src, out), how in cases:
        for force in ([], ["--force"]):
            proc = subprocess.run([*CLI, "replay", str(src), str(out), *force],
                                  capture_output=True, text=True, timeout=60)
            assert proc.returncode == 1, (src, out, force)
            assert proc.stderr == (f"drift-observer replay: error: {out} {how} {src}: write "
                                   "the output to another path\n"), proc.stderr
            assert proc.stdout == ""
    assert sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns)
                  for p in bag.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "link", "sub"]
    assert list((tmp_path / "sub").iterdir()) == []


def test_output_may_not_be_a_hard_link_to_the_input(benches: dict[str, Path],
                                                     tmp_path: Path) -> None:
    src = tmp_path / "in.mcap"
    shutil.copy(next(benches["soi0"].glob("*.mcap")), src)
    size = src.stat().st_size
    (tmp_path / "alias.mcap").hardlink_to(src)
    proc = subprocess.run([*CLI, "replay", str(src), str(tmp_path / "alias.mcap"), "--force"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "is a data file of the input (a hard link to it)" in proc.stderr
    assert src.stat().st_size == size and src.stat().st_nlink == 2


def test_force_replaces_only_a_bag(benches: dict[str, Path], tmp_path: Path) -> None:
    """--force may replace a bag (a rosbag2 directory or an .mcap file), nothing else: a
    directory with other files, a regular file, are refused and left as they were."""
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "thesis.tex").write_text("years of work")
    text = tmp_path / "report.txt"
    text.write_text("keep me")
    fake = tmp_path / "fake.mcap"
    fake.write_text("not mcap")
    mixed = tmp_path / "mixed"
    shutil.copytree(benches["soi1"], mixed)
    (mixed / "calibration.csv").write_text("1,2,3")
    refused = {
        notes: "is a directory but not a rosbag2 bag (no metadata.yaml)",
        text: "is a file that is not a bag (.mcap)",
        fake: "is not an MCAP file (no MCAP magic)",
        mixed: "is a directory that holds more than a bag (calibration.csv)",
    }
    for out, why in refused.items():
        proc = subprocess.run([*CLI, "replay", str(benches["soi0"]), str(out), "--force"],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1
        assert proc.stderr == (f"drift-observer replay: error: {out} {why}: refusing to "
                               "replace it\n")
    assert (notes / "thesis.tex").read_text() == "years of work"
    assert text.read_text() == "keep me" and fake.read_text() == "not mcap"
    assert (mixed / "calibration.csv").exists()
    # A bag directory and an .mcap file are replaced.
    for out in (tmp_path / "bagdir", tmp_path / "single.mcap"):
        _replay_cli(benches["soi1"], out)
        res = _replay_cli(benches["soi0"], out, "--force")
        assert res["output"] == str(out)
        with open_bag(out) as b:
            assert b.custom_data["drift_observer.tools.replay"].count(str(benches["soi0"]))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "bagdir", "fake.mcap", "mixed", "notes", "report.txt", "single.mcap"]


# ----------------------------------------------------------------------------- extreme values


def _modified_copy(src: Path, dst: Path, topic: str, change: Any) -> None:
    """``src`` with ``change(values)`` applied to one topic's values (others as they are)."""
    with open_bag(src) as b:
        series = {t: b.series(t) for t in b.float64_topics()}
        topic = b.resolve(topic) or topic
    s = series[topic]
    series[topic] = Series(s.t_ns, change(s.values.copy()))
    with BagWriter(dst) as w:
        w.write(series)


def _strict_json(text: str) -> dict[str, Any]:
    """RFC 8259 JSON: Infinity/NaN tokens refused."""
    def refuse(token: str) -> None:
        raise AssertionError(f"non-standard JSON token {token}")

    out: dict[str, Any] = json.loads(text, parse_constant=refuse)
    return out


def _spikes(v: np.ndarray) -> np.ndarray:
    v[300:320] = 1e308
    return v


def test_extreme_model_values_never_give_non_finite_output(benches: dict[str, Path],
                                                          tmp_path: Path) -> None:
    """Model values of 1e308 (finite): no NaN/inf is written, --json is strict JSON with
    finite metrics or a reason, the summary prints sane numbers, and no RuntimeWarning.
    (Was: inf in the metrics, `Infinity` in --json, a 190-digit final drift, warnings.)"""
    bag = tmp_path / "huge"
    _modified_copy(benches["soi0"], bag, "nox/model", _spikes)
    cmd = [sys.executable, "-W", "error::RuntimeWarning", "-m", "drift_observer.cli", "replay"]
    proc = subprocess.run([*cmd, str(bag), str(tmp_path / "o1"), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    res = _strict_json(proc.stdout)
    for topic in OUT_TOPICS:
        values = read_series(tmp_path / "o1", topic).values
        assert values.size > 0 and np.isfinite(values).all(), topic
    for name, m in res["metrics"].items():
        if m["rmse"] is None:
            assert m["not_available"], name
        else:
            assert math.isfinite(m["rmse"]) and math.isfinite(m["mean_error"]), name
    assert res["metrics"]["sensor"]["rmse"] is not None  # the sensor is untouched
    assert res["final_drift"] is None or math.isfinite(res["final_drift"])
    text = subprocess.run([*cmd, str(bag), str(tmp_path / "o2")], capture_output=True,
                          text=True, timeout=120)
    assert text.returncode == 0 and text.stderr == "", text.stderr
    assert not re.search(r"\d{12}", text.stdout), text.stdout  # no 250-digit numbers
    assert re.search(r"final drift (-?\d+\.\d{3}|-?\d\.\d{3}e[+-]\d+|-) ppm", text.stdout)
    assert not re.search(r"\b(inf|nan)\b", text.stdout), text.stdout


def test_invalid_model_values_have_no_estimate_as_in_the_node(tmp_path: Path) -> None:
    """NaN and +-inf model values: replay writes no estimate for them, exactly as the live
    node's sim-time core publishes none (was: 20 NaN/inf estimates written)."""
    from drift_observer.ros.live import CLOCK, MODEL, SENSOR, ArrivalOrder, LiveObserver

    src, bag = tmp_path / "grid", tmp_path / "bad"
    write_scenario_bag(src, Scenario(duration=20.0, warmup=3.0, step_period=4.0, jitter=0.0,
                                     seed=5))

    def spoil(v: np.ndarray) -> np.ndarray:
        v[500:510] = np.nan
        v[700:705] = np.inf
        v[900:905] = -np.inf
        return v

    _modified_copy(src, bag, "nox/model", spoil)
    res = replay_bag(bag, tmp_path / "out", Params())
    assert res.rejected_model == 20 and res.non_finite_outputs == 0
    te, est = read_series(tmp_path / "out", "nox/estimate")
    tm, vm = read_series(bag, "nox/model")
    ts, vs = read_series(bag, "nox/sensor")
    assert te.size == tm.size - 20 and np.isfinite(est).all()
    np.testing.assert_array_equal(te, tm[np.isfinite(vm)])
    msgs = sorted(itertools.chain(((t, MODEL, v) for t, v in zip(tm.tolist(), vm.tolist())),
                                  ((t, SENSOR, v) for t, v in zip(ts.tolist(), vs.tolist()))))
    arrivals = ArrivalOrder(LiveObserver(Params()))
    received = itertools.count()
    clock = -1
    for t, kind, v in msgs:
        if t != clock:
            arrivals.add(CLOCK, next(received), int(t))
            clock = t
        arrivals.add(kind, next(received), v)
    with open_bag(bag) as b:
        arrivals.add(CLOCK, next(received), int(b.end_ns + 1_000_000))
    estimates, out = arrivals.process()
    np.testing.assert_allclose(np.array(estimates), est, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(out.drift),
                               read_series(tmp_path / "out", "nox/drift").values,
                               rtol=0, atol=1e-9)


def test_json_is_strict_when_a_value_is_not_finite(benches: dict[str, Path],
                                                   tmp_path: Path) -> None:
    """A non-finite value in the result (here the bag's last true drift) is null in --json,
    and null_reasons says why."""
    bag = tmp_path / "td"

    def last_nan(v: np.ndarray) -> np.ndarray:
        v[-1] = np.nan
        return v

    _modified_copy(benches["soi0"], bag, "nox/true_drift", last_nan)
    proc = subprocess.run([*CLI, "replay", str(bag), str(tmp_path / "out"), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    res = _strict_json(proc.stdout)
    assert res["true_final_drift"] is None
    assert res["null_reasons"] == {"true_final_drift": "the bag's last true drift is not finite"}
    assert math.isfinite(res["final_drift"])


@pytest.mark.parametrize("skip", ["1e300", "inf", "nan", "-1"])
def test_metrics_skip_out_of_range_is_one_line(benches: dict[str, Path], tmp_path: Path,
                                                skip: str) -> None:
    proc = subprocess.run([*CLI, "replay", str(benches["soi0"]), str(tmp_path / "out"),
                           "--metrics-skip", skip], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.startswith("drift-observer replay: error: --metrics-skip must be in "
                                  "[0, 9.22e+09] s, got ")
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match=r"metrics_skip_s must be in \[0, 9.22e\+09\] s"):
        replay_bag(benches["soi0"], tmp_path / "out", Params(), metrics_skip_s=float(skip))
    # The largest skip is accepted: no samples are scored, and says so.
    res = replay_bag(benches["soi0"], tmp_path / "all", Params(), metrics_skip_s=9e9)
    assert res.metrics is not None
    assert res.metrics["model"].as_dict() == {"rmse": None, "mean_error": None, "n": 0,
                                              "not_available": "no samples"}


def test_a_grid_too_fine_for_the_model_timeout_is_refused(benches: dict[str, Path],
                                                         tmp_path: Path) -> None:
    """sample_period 1e-9 s with the default model_timeout (0.5 s) would give 5e8 steps per
    model message: the parameter table refuses it (model_timeout at most 1e6 steps of
    sample_period), so nothing is read or written."""
    with pytest.raises(ValueError, match=r"model_timeout must be in \(0, 0\.001\] s"):
        Params.create(sample_period=1e-9, max_delay=1e-4, tau=0.0)
    with pytest.raises(ValueError, match="model_timeout"):
        replay_bag(benches["soi0"], tmp_path / "out", Params.create(model_timeout=1e300))
    assert list(tmp_path.iterdir()) == []


def test_a_fine_grid_is_stepped_in_slices(benches: dict[str, Path], tmp_path: Path) -> None:
    """A chunk that can give more steps than one advance call may hold is stepped in slices
    at model messages: the same output as one call (the slices are made tiny here)."""
    from drift_observer.tools import replay_loop as replay_mod

    p = Params.create(a=0.85, tau=0.6, noise_ratio=0.2)
    replay_bag(benches["soi1"], tmp_path / "whole", p)
    old = replay_mod.MAX_STEPS_PER_CALL
    replay_mod.MAX_STEPS_PER_CALL = 40  # 6 steps per model message: slices of 5 messages
    try:
        res = replay_bag(benches["soi1"], tmp_path / "sliced", p, chunk_messages=3_000)
    finally:
        replay_mod.MAX_STEPS_PER_CALL = old
    assert res.steps > 500
    for topic in OUT_TOPICS:
        a, b = read_series(tmp_path / "whole", topic), read_series(tmp_path / "sliced", topic)
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_allclose(a.values, b.values, rtol=0, atol=1e-9)
    with open_bag(tmp_path / "whole") as w, open_bag(tmp_path / "sliced") as s:
        assert {t: i.count for t, i in w.topics.items()} == {
            t: i.count for t, i in s.topics.items()}
