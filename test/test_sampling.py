"""The shared sampling semantics: step grid, zero-order hold, timeouts, invalid samples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drift_observer.core.params import Params
from drift_observer.core.sampling import Sampler

MS = 1_000_000


def brute_force(
    mt: np.ndarray, mv: np.ndarray, stt: np.ndarray, sv: np.ndarray,
    period: int, s_to: int, m_to: int, t_end: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The documented semantics, written as plainly as possible."""
    k0 = -(-int(mt[0]) // period)
    ts, ms, ss = [], [], []
    k = k0
    while k * period <= t_end:
        t = k * period
        m = math.nan
        idx = [i for i in range(mt.size) if mt[i] <= t]
        if idx and t - mt[idx[-1]] <= m_to:
            m = float(mv[idx[-1]])
        s = math.nan
        idx = [i for i in range(stt.size) if stt[i] <= t]
        if idx and t - stt[idx[-1]] <= s_to:
            s = float(sv[idx[-1]])
        ts.append(t)
        ms.append(m)
        ss.append(s)
        k += 1
    return np.array(ts), np.array(ms), np.array(ss)


def test_grid_hold_and_timeouts() -> None:
    s = Sampler(sample_period=0.1, sensor_timeout=0.25, model_timeout=0.15)
    s.add_model(130 * MS, 1.0)  # first grid time at or after 130 ms is 200 ms
    s.add_sensor(50 * MS, 10.0)
    s.add_model(210 * MS, 2.0)
    out = s.advance(305 * MS)
    assert out.t_ns.tolist() == [200 * MS, 300 * MS]
    assert out.model.tolist() == [1.0, 2.0]  # latest stamped <= t_k
    # sensor from 50 ms: 150 ms old at 200 ms (used), 250 ms old at 300 ms (== timeout: used)
    assert out.sensor.tolist() == [10.0, 10.0]
    out = s.advance(400 * MS)
    assert out.t_ns.tolist() == [400 * MS]
    assert math.isnan(out.model[0])  # 190 ms old > model_timeout
    assert math.isnan(out.sensor[0])  # 350 ms old > sensor_timeout
    assert s.advance(400 * MS).t_ns.size == 0  # nothing new


def test_messages_after_the_step_stay_pending() -> None:
    s = Sampler(0.1, 1.0)
    s.add_model(0, 1.0)
    s.add_model(150 * MS, 2.0)  # stamped after the 100 ms step
    out = s.advance(100 * MS)
    assert out.model.tolist() == [1.0, 1.0]
    assert s.advance(200 * MS).model.tolist() == [2.0]


def test_invalid_sample_replaces_the_held_value_and_is_counted() -> None:
    s = Sampler(0.1, 1.0)
    s.add_model(0, 5.0)
    assert s.add_sensor(0, 7.0)
    assert not s.add_sensor(110 * MS, math.nan)
    assert not s.add_model(110 * MS, math.inf)
    out = s.advance(200 * MS)
    assert out.sensor[:2].tolist() == [7.0, 7.0]
    assert math.isnan(out.sensor[2]) and math.isnan(out.model[2])
    assert (s.counters.rejected_sensor, s.counters.rejected_model) == (1, 1)
    assert (s.counters.sensor_msgs, s.counters.model_msgs) == (2, 2)


def test_backwards_stamps_are_refused_and_reset_recovers() -> None:
    s = Sampler(0.1, 1.0)
    s.add_model(500 * MS, 1.0)
    with pytest.raises(ValueError, match="backwards"):
        s.add_model(400 * MS, 1.0)
    with pytest.raises(ValueError, match="backwards"):
        s.extend(np.array([600, 550]) * MS, [1.0, 2.0], [], [])
    s.reset()
    s.add_model(0, 3.0)
    assert s.advance(0).model.tolist() == [3.0]


def test_invalid_construction() -> None:
    with pytest.raises(ValueError, match="sample_period"):
        Sampler(0.0, 1.0)
    with pytest.raises(ValueError, match="sensor_timeout"):
        Sampler(0.1, -1.0)
    s = Sampler(0.1, 1.0)
    with pytest.raises(ValueError, match="model_timeout"):
        s.set_timeouts(model_timeout=math.nan)


@st.composite
def streams(draw: st.DrawFn) -> tuple[np.ndarray, ...]:
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    nm, ns = draw(st.integers(1, 120)), draw(st.integers(0, 60))
    mt = np.sort(rng.integers(0, 5000 * MS, nm))
    stt = np.sort(rng.integers(0, 5000 * MS, ns))
    mv = rng.normal(100, 10, nm)
    sv = rng.normal(100, 10, ns)
    mv[rng.random(nm) < 0.1] = np.nan
    sv[rng.random(ns) < 0.1] = np.nan
    return mt, mv, stt, sv


@settings(max_examples=60, deadline=None)
@given(streams(), st.integers(1, 10))
def test_streaming_batch_and_brute_force_agree(sig: tuple[np.ndarray, ...], pieces: int) -> None:
    mt, mv, stt, sv = sig
    period, s_to, m_to = 100 * MS, 400 * MS, 250 * MS
    t_end = int(max(mt[-1], stt[-1] if stt.size else 0))
    ref = brute_force(mt, mv, stt, sv, period, s_to, m_to, t_end)

    batch = Sampler(0.1, 0.4, 0.25)
    # replay-style: chunks of messages, steps strictly before the chunk's last stamp
    cuts = np.linspace(0, t_end, pieces + 1)[1:-1].astype(np.int64)
    got: list[tuple[np.ndarray, ...]] = []
    lo = -1
    for c in [*cuts.tolist(), t_end]:
        fm = (mt > lo) & (mt <= c)
        fs = (stt > lo) & (stt <= c)
        batch.extend(mt[fm], mv[fm], stt[fs], sv[fs])
        got.append(tuple(batch.advance(c, inclusive=(c == t_end))))
        lo = c
    bt = np.concatenate([g[0] for g in got])
    bm = np.concatenate([g[1] for g in got])
    bs = np.concatenate([g[2] for g in got])
    np.testing.assert_array_equal(bt, ref[0])
    np.testing.assert_array_equal(bm, ref[1])
    np.testing.assert_array_equal(bs, ref[2])

    # node-style: one message at a time, advance whenever the clock passes a grid time
    live = Sampler(0.1, 0.4, 0.25)
    events = sorted(
        [(int(t), 0, float(v)) for t, v in zip(mt, mv)]
        + [(int(t), 1, float(v)) for t, v in zip(stt, sv)]
    )
    lt: list[int] = []
    lm: list[float] = []
    ls: list[float] = []
    for t, kind, v in events:
        o = live.advance(t - 1) if t > 0 else None  # timer fired before this message
        if o is not None:
            lt += o.t_ns.tolist()
            lm += o.model.tolist()
            ls += o.sensor.tolist()
        (live.add_model if kind == 0 else live.add_sensor)(t, v)
    o = live.advance(t_end)
    lt += o.t_ns.tolist()
    lm += o.model.tolist()
    ls += o.sensor.tolist()
    np.testing.assert_array_equal(lt, ref[0])
    np.testing.assert_array_equal(lm, ref[1])
    np.testing.assert_array_equal(ls, ref[2])


def test_params_validation_and_yaml(tmp_path: object, repo_root: object) -> None:
    from pathlib import Path

    from drift_observer.io.params_file import load_params_yaml, write_params_yaml

    p = Params.create(a=0.8, tau=2)  # an integer for a double is accepted
    assert (p.a, p.tau, p.delay_steps) == (0.8, 2.0, 20)
    assert Params(tau=0.65).delay_steps == 7
    for bad, match in [
        ({"a": 1.0}, r"a must be in \[0, 0\.999999999\]"),
        ({"noise_ratio": 0}, "noise_ratio"),
        ({"tau": 6.0}, r"tau must be in \[0, 5\] s \(max_delay\)"),
        ({"sensor_timeout": -1}, "sensor_timeout"),
        ({"initial_drift": math.inf}, "initial_drift"),
        ({"state_file": 3}, "state_file must be a string"),
        ({"bogus": 1}, "unknown parameter"),
        ({"a": "0.5"}, "a must be a number"),
    ]:
        with pytest.raises(ValueError, match=match):
            p.replace(**bad)
    assert p.a == 0.8  # unchanged after rejections
    cfg = load_params_yaml(Path(str(repo_root)) / "config" / "drift_observer.yaml")
    assert Params.create(**cfg) == Params()  # the shipped config is the defaults
    out = Path(str(tmp_path)) / "p.yaml"
    write_params_yaml(out, {"a": 0.85, "tau": 0.9})
    assert load_params_yaml(out) == {"a": 0.85, "tau": 0.9}
    out.write_text("drift_observer: [1, 2]\n")
    with pytest.raises(ValueError, match="ros__parameters"):
        load_params_yaml(out)
    out.write_text("other_node:\n  ros__parameters: {a: 0.5}\n")
    with pytest.raises(ValueError, match="no section for node"):
        load_params_yaml(out)
    out.write_text("/**:\n  ros__parameters: {a: 0.5}\n")
    assert load_params_yaml(out) == {"a": 0.5}


def test_params_yaml_rejects_unknown_names_and_allows_node_only_ones(tmp_path: object) -> None:
    from pathlib import Path

    from drift_observer.core.params import NODE_ONLY_PARAMS
    from drift_observer.io.params_file import load_params_yaml

    out = Path(str(tmp_path)) / "p.yaml"
    # A typo must not silently fall back to the default.
    out.write_text("drift_observer:\n  ros__parameters: {a: 0.5, noise_raito: 2.0}\n")
    with pytest.raises(ValueError) as exc:
        load_params_yaml(out)
    msg = str(exc.value)
    assert "unknown parameter(s) noise_raito" in msg and str(out) in msg and "\n" not in msg
    out.write_text("/**:\n  ros__parameters: {bogus: 1}\n"
                   "drift_observer:\n  ros__parameters: {a: 0.5}\n")
    assert load_params_yaml(out) == {"a": 0.5}  # '/**' is shared with other nodes
    out.write_text("a: 0.5\nnoise_raito: 2.0\n")  # flat mapping
    with pytest.raises(ValueError, match=r"unknown parameter.*noise_raito"):
        load_params_yaml(out)
    # What the node declares besides Params is accepted (and not returned).
    assert {"qos_reliability", "use_sim_time", "start_type_description_service"} <= (
        NODE_ONLY_PARAMS)
    out.write_text("drift_observer:\n  ros__parameters:\n    a: 0.5\n"
                   "    qos_reliability: reliable\n    use_sim_time: true\n"
                   "    start_type_description_service: false\n")
    assert load_params_yaml(out) == {"a": 0.5}


def test_params_yaml_that_is_not_yaml_is_one_line_with_the_line_number(tmp_path: object) -> None:
    from pathlib import Path

    from drift_observer.io.params_file import load_params_yaml

    out = Path(str(tmp_path)) / "p.yaml"
    out.write_text("drift_observer:\n  ros__parameters:\n    a: [0.5, 1\n    tau: 2\n")
    with pytest.raises(ValueError) as exc:
        load_params_yaml(out)
    msg = str(exc.value)
    assert "\n" not in msg and ": not valid YAML" in msg and str(out) in msg
    assert "line 4" in msg
    out.write_text("a: b: c\n")
    # libyaml's wording ("in this context"; PyYAML's own parser says "here")
    with pytest.raises(ValueError, match=r"mapping values are not allowed (here|in this "
                                         r"context) at line 1, column 5$"):
        load_params_yaml(out)


def test_huge_clock_jumps_are_not_enumerated_but_give_the_same_steps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from drift_observer.core import sampling

    def run(limit: int) -> tuple[list[int], list[float], list[float]]:
        monkeypatch.setattr(sampling, "_DENSE_LIMIT", limit)
        s = Sampler(0.1, 1.0, 0.35)
        out: list[tuple[int, float, float]] = []
        s.add_model(0, 1.0)
        s.add_sensor(0, 5.0)
        for o in (s.advance(250 * MS),):
            out += zip(o.t_ns.tolist(), o.model.tolist(), o.sensor.tolist())
        base = 3_600 * 1000 * MS  # an hour later
        for i in range(40):  # a 20 Hz model after the jump, with a gap in it
            if not 10 <= i < 25:
                s.add_model(base + i * 50 * MS, float(i))
            if i % 4 == 0:
                s.add_sensor(base + i * 50 * MS, 100.0 + i)
        o = s.advance(base + 2_000 * MS)
        out += zip(o.t_ns.tolist(), o.model.tolist(), o.sensor.tolist())
        keep = [(t, m, y) for t, m, y in out if m == m]  # steps with a model value
        return [k[0] for k in keep], [k[1] for k in keep], [k[2] for k in keep]

    dense = run(10**9)
    sparse = run(0)
    assert sparse == dense
    assert len(dense[0]) > 10


def test_params_yaml_wildcard_section_may_hold_other_nodes_parameters(tmp_path: object) -> None:
    from pathlib import Path

    from drift_observer.io.params_file import load_params_yaml

    f = Path(str(tmp_path)) / "shared.yaml"
    f.write_text("/**:\n  ros__parameters: {use_sim_time: true, other_node_gain: 3, a: 0.7}\n"
                 "drift_observer:\n  ros__parameters: {tau: 0.5}\n")
    assert load_params_yaml(f) == {"a": 0.7, "tau": 0.5}
    f.write_text("/**:\n  ros__parameters: {other_node_gain: 3}\n"
                 "drift_observer:\n  ros__parameters: {noise_raito: 2.0}\n")
    with pytest.raises(ValueError, match=r"unknown parameter.*noise_raito"):
        load_params_yaml(f)


def test_values_outside_valid_range_are_rejected_like_nan_and_counted() -> None:
    """Issue 8.1: one plausibility rule for node and replay, in the sampler."""
    s = Sampler(0.1, 1.0, 0.5, valid_range=(-500.0, 5000.0))
    assert s.add_model(0, 100.0)
    assert not s.add_model(50 * MS, 1e308)  # replaces the held value, like NaN
    assert s.add_sensor(0, 5000.0)  # the bounds are plausible
    assert not s.add_sensor(50 * MS, -500.1)
    assert not s.add_sensor(60 * MS, math.nan)
    out = s.advance(100 * MS)
    assert out.t_ns.tolist() == [0, 100 * MS]
    assert out.model[0] == 100.0 and math.isnan(out.model[1])
    assert out.sensor[0] == 5000.0 and math.isnan(out.sensor[1])
    c = s.counters
    assert (c.model_msgs, c.rejected_model, c.implausible_model) == (2, 1, 1)
    assert (c.sensor_msgs, c.rejected_sensor, c.implausible_sensor) == (3, 2, 1)
    # Batches (replay) the same; the caller's array is not modified.
    b = Sampler(0.1, 1.0, 0.5, valid_range=(-500.0, 5000.0))
    mv = np.array([100.0, 1e308])
    b.extend([0, 50 * MS], mv, [0, 50 * MS, 60 * MS], [5000.0, -500.1, math.nan])
    ob = b.advance(100 * MS)
    np.testing.assert_array_equal(ob.model, out.model)
    np.testing.assert_array_equal(ob.sensor, out.sensor)
    assert b.counters == c and mv[1] == 1e308
    assert s.plausible(-500.0) and not s.plausible(math.inf) and not s.plausible(math.nan)
    with pytest.raises(ValueError, match=r"valid_range must be \[lo, hi\] with finite lo < hi"):
        Sampler(0.1, 1.0, 0.5, valid_range=(1.0, 1.0))
    # Without a range (other users of the grid) only non-finite values are rejected.
    free = Sampler(0.1, 1.0, 0.5)
    assert free.add_model(0, 1e308) and not free.add_model(1, math.inf)
    assert free.plausible_mask([1e308, -math.inf, math.nan]).tolist() == [True, False, False]


def test_every_rejection_has_one_wording_and_names_the_type() -> None:
    """Issue 11.7 / 8.13: 'NAME must be in DOMAIN [unit] [(note)], got VALUE' for every
    domain, 'NAME must be a number (double), got a string: ...' for a quoted string."""
    p = Params.create()
    cases = {
        "a": (1.0, "a must be in [0, 0.999999999], got 1.0"),
        "noise_ratio": (0.0, "noise_ratio must be in [1e-12, 1e+12], got 0.0"),
        "sample_period": (math.nan, "sample_period must be in [1e-09, 3600] s, got nan"),
        "sensor_timeout": (-1.0, "sensor_timeout must be in (0, inf) s, got -1.0"),
        "model_timeout": (math.inf, "model_timeout must be in (0, 100000] s (1000000 steps of "
                                     "sample_period), got inf"),
        "max_delay": (0.0, "max_delay must be in (0, 60] s, got 0.0"),
        "tau": (6.0, "tau must be in [0, 5] s (max_delay), got 6.0"),
        "drift_limit": (0.0, "drift_limit must be in (0, inf) ppm, got 0.0"),
        "initial_drift": (6000.0,
                          "initial_drift must be in [-5500, 5500] ppm (valid_range span), "
                          "got 6000.0"),
        "clock_jump_threshold": (-1.0, "clock_jump_threshold must be in [0, inf) s, got -1.0"),
    }
    for name, (value, text) in cases.items():
        with pytest.raises(ValueError) as exc:
            p.replace(**{name: value})
        assert str(exc.value) == text
    # Times are int64 ns: a period below 1 ns or one that overflows is refused with a
    # reason (was a ZeroDivisionError / OverflowError in the sampler); a huge timeout is
    # "never".
    for value in (1e-10, 1e300):
        with pytest.raises(ValueError) as exc:
            p.replace(sample_period=value, max_delay=1e-10)
        assert str(exc.value) == f"sample_period must be in [1e-09, 3600] s, got {value!r}"
    huge = Sampler(1e-9, 1e300, 1e300)
    huge.add_model(0, 1.0)
    assert huge.advance(3).model.tolist() == [1.0] * 4
    for value, text in (
        ("0.5", "a must be a number (double), got a string: '0.5'"),
        (True, "a must be a number (double), got a bool: True"),
    ):
        with pytest.raises(ValueError) as exc:
            p.replace(a=value)
        assert str(exc.value) == text
    with pytest.raises(ValueError) as exc:
        p.replace(valid_range=[5.0, 1.0])
    assert str(exc.value) == "valid_range must be [lo, hi] ppm with finite lo < hi, got [5.0, 1.0]"
    with pytest.raises(ValueError) as exc:
        p.replace(valid_range=[1.0])
    assert str(exc.value) == "valid_range must be [lo, hi] (two numbers), got [1.0]"
    assert p.replace(valid_range=[-10, 10]).valid_range == (-10.0, 10.0)  # integers fine
    assert p.replace(valid_range=[-10, 10]).drift_bound == 20.0
    # One constant for the max_delay limit (the node, replay and identify share it).
    from drift_observer.core.params import MAX_DELAY_LIMIT

    assert p.replace(max_delay=MAX_DELAY_LIMIT).max_delay == 60.0
    assert p.as_dict()["valid_range"] == [-500.0, 5000.0]


def test_params_file_typo_in_own_section_names_the_closest_name(tmp_path: object) -> None:
    """Issue 11.6: one rule for the node and replay: an unknown name in this node's own
    section is an error naming the closest known name; '/**' and other wildcard sections
    belong to other nodes as well and are ignored silently."""
    from pathlib import Path

    from drift_observer.io.params_file import load_params_yaml

    f = Path(str(tmp_path)) / "p.yaml"
    f.write_text("/drift_observer:\n  ros__parameters: {typo_tau: 0.5, a: 0.8}\n")
    with pytest.raises(ValueError) as exc:
        load_params_yaml(f)
    assert str(exc.value) == (f"params file {f}: unknown parameter(s) typo_tau (did you mean "
                              "tau?) in section '/drift_observer'")
    # A namespaced node: its fully qualified section, a nested namespace, '**' and '*'.
    f.write_text("/**:\n  ros__parameters: {a: 0.7, other_gain: 3}\n"
                 "/bench1/*:\n  ros__parameters: {tau: 0.4, something_else: 1}\n"
                 "bench1:\n  drift_observer:\n    ros__parameters: {noise_ratio: 2.0}\n"
                 "/bench2/drift_observer:\n  ros__parameters: {a: 0.1}\n")
    assert load_params_yaml(f, "/bench1/drift_observer") == {
        "a": 0.7, "tau": 0.4, "noise_ratio": 2.0}
    assert load_params_yaml(f, "/bench2/drift_observer") == {"a": 0.1}
    f.write_text("/**/drift_observer:\n  ros__parameters: {noise_raito: 2.0}\n")
    with pytest.raises(ValueError, match=r"noise_raito \(did you mean noise_ratio\?\) in "
                                         r"section '/\*\*/drift_observer'$"):
        load_params_yaml(f, "/bench1/drift_observer")
    # The node reads a file without a section for it: no error (it may be for others).
    f.write_text("other_node:\n  ros__parameters: {gain: 1}\n")
    assert load_params_yaml(f, "/drift_observer", require_section=False) == {}
    # The shipped config applies under any namespace and node name.
    from drift_observer.core.params import Params as P

    cfg = Path(__file__).resolve().parent.parent / "config" / "drift_observer.yaml"
    for name in ("drift_observer", "/bench1/drift_observer", "/x/other_name"):
        assert P.create(**load_params_yaml(cfg, name)) == P()


def test_params_file_nested_names_are_dotted_like_rcl(tmp_path: object) -> None:
    from pathlib import Path

    from drift_observer.io.params_file import load_params_yaml

    f = Path(str(tmp_path)) / "p.yaml"
    f.write_text("drift_observer:\n  ros__parameters:\n    a: 0.5\n    bogus:\n      x: 1\n")
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) bogus\.x in section"):
        load_params_yaml(f)
    f.write_text("/**:\n  ros__parameters:\n    other:\n      x: 1\n    a: 0.5\n")
    assert load_params_yaml(f) == {"a": 0.5}


def test_params_fields_are_the_table() -> None:
    """Every parameter of the table is one Params field, and the field defaults are the
    table's (one table per fact: a default written twice cannot drift apart)."""
    import dataclasses

    from drift_observer.core.drift_map import MapSettings
    from drift_observer.core.params import PARAMS, SPECS, Params, field_name

    assert [f.name for f in dataclasses.fields(Params)] == [field_name(p.name) for p in PARAMS]
    p = Params()
    for spec in PARAMS:
        assert p.value(spec.name) == spec.default, spec.name
    m = MapSettings()
    for k in ("process_var", "measurement_var", "initial_var", "max_var", "init_weight"):
        assert SPECS[f"drift_map.{k}"].default == getattr(m, k)
