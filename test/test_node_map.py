"""The node's drift map and drift_std over real DDS (loopback): inputs engine/speed and
engine/fuel_mass, outputs nox/drift_std, nox/estimate_map and nox/drift_map, the service
~/reset_drift_map, the map in state_file, drift_map.file, diagnostics, bad input."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from node_support import FAST, Harness, Lag, call, set_params  # noqa: E402
from rclpy.context import Context  # noqa: E402

from drift_observer.core.drift_map import DriftMap  # noqa: E402
from drift_observer.io.map_file import save_map_yaml  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

MAP = {**FAST, "drift_map.enabled": True}
DRIFT = 25.0
SPEED, FUEL = 2000.0, 25.0  # a grid node: (2, 2) of the default 5 x 5 grid, index 12


def truth(t: float) -> float:
    return 150.0 + 10.0 * math.sin(2 * math.pi * 0.2 * t)


def feed(h: Harness, seconds: float, lag: Lag, speed: float | None = SPEED,
         fuel: float | None = FUEL, drift: float = DRIFT) -> None:
    """Model (truth - drift) at 100 Hz, the lagged delayed sensor and the operating point at
    20 Hz, on wall time (None: that input is not published)."""
    end = time.monotonic() + seconds
    next_m = next_s = time.monotonic()
    while (now := time.monotonic()) < end:
        y = lag(now, truth(now))
        if now >= next_m:
            h.probe.publish(model=truth(now) - drift)
            next_m += 0.01
        if now >= next_s:
            h.probe.publish(sensor=y, speed=speed, fuel=fuel)
            next_s += 0.05
        h.executor.spin_once(timeout_sec=0.002)


def discovered(h: Harness) -> None:
    p = h.probe
    h.spin_until(lambda: p.pub_model.get_subscription_count() > 0
                 and p.pub_speed.get_subscription_count() > 0
                 and p.pub_fuel.get_subscription_count() > 0, 10, "discovery")


def test_map_learns_publishes_and_resets(ctx: Context, tmp_path: Path) -> None:
    from std_srvs.srv import Trigger

    state = tmp_path / "state.json"
    h = Harness(ctx, {**MAP, "state_file": str(state)})
    p = h.probe
    try:
        discovered(h)
        feed(h, 5.0, Lag(FAST["a"], FAST["sample_period"], FAST["tau"]))
        live = h.dut.live
        lr = live.pipeline.learner
        assert lr is not None and lr.learned_steps > 20
        # The node at the operating point learned the drift.
        assert lr.map.values[2, 2] == pytest.approx(DRIFT, abs=1.5)
        # nox/drift_std: every step from the first sensor update on, finite and positive.
        assert len(p.drift_std) > 50 and all(0.0 < s < 50.0 for s in p.drift_std)
        # nox/estimate_map on every valid model message, like nox/estimate; late ones from
        # the map (not the fallback): m + Θ̂ = m + the node's value.
        h.spin(0.3)
        assert len(p.estimate_map) == len(p.estimate) > 300
        # estimate_map - estimate = Θ̃(n, m_f) - θ̂ at each message: small, since the map node
        # learned θ̂'s drift (on this one-point bench the map and θ̂ predict the sensor alike,
        # so the combination of eq. E may give θ̂ itself: the source is in the counters). (Not
        # compared with the final θ̂: queued messages and steps under load move it.)
        tail = np.array(p.estimate_map[-50:]) - np.array([v for _, v in p.estimate[-50:]])
        assert np.all(np.abs(tail) < 5.0)
        assert lr.map_estimates >= 50
        # nox/drift_map at 1 Hz: the layout of DESIGN §8, NaN for nodes never learned.
        h.spin_until(lambda: len(p.maps) >= 2, 5, "nox/drift_map")
        msg = p.maps[-1]
        dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
        assert dims == [("speed", 5, 25), ("fuel_mass", 5, 5)]
        data = np.array(msg.data)
        assert data.size == 25 and np.isnan(data).sum() >= 16
        assert data[12] == pytest.approx(lr.map.values[2, 2], abs=0.5)
        # Diagnostics: coverage, operating point, map value and std, learning, counters.
        h.spin_until(lambda: "map_coverage" in ((p.last_diag() or (0, "", {}))[2]), 5, "diag")
        level, message, values = p.last_diag()  # type: ignore[misc]
        assert level == 0, message
        assert float(values["map_coverage"]) == pytest.approx(
            np.isfinite(lr.map.values).mean())
        assert float(values["op_speed_rpm"]) == pytest.approx(SPEED)
        assert float(values["map_value_ppm"]) == pytest.approx(DRIFT, abs=1.5)
        assert 0.0 < float(values["map_std_ppm"]) < 20.0
        assert values["map_learning"] == "true" and int(values["map_learned_steps"]) > 20
        assert float(values["drift_std_ppm"]) > 0.0
        # The map is in the checkpoint, with θ̂.
        h.spin(1.2)
        doc = json.loads(state.read_text())
        assert doc["drift_map"]["map"]["values"][2][2] == pytest.approx(DRIFT, abs=1.5)
        assert doc["drift_map"]["map"]["values"][0][0] is None  # never learned: null
        # Learning off at runtime: frozen, still used.
        r = set_params(h, **{"drift_map.learning": False})
        assert r[0].successful, r[0].reason
        frozen = lr.map.values.copy()
        # (2.5 s: the learner counts a block of 32 steps, 1.6 s at 0.05 s, when it completes)
        feed(h, 2.5, Lag(FAST["a"], FAST["sample_period"], FAST["tau"]), drift=DRIFT + 10)
        np.testing.assert_array_equal(lr.map.values, frozen)
        assert lr.frozen_steps > 0
        # ~/reset_drift_map: emptied, answered, published, checkpointed.
        n_maps = len(p.maps)
        resp = call(h, Trigger, "reset_drift_map", Trigger.Request())
        assert resp.success
        assert resp.message == (
            "drift map 5 x 5 emptied (1 learned node(s) cleared); nox/estimate_map falls "
            f"back to m + drift until nodes learn again; checkpoint written to {state}")
        assert lr.map.coverage == 0.0
        # A periodic map published before the reset may still arrive during the call (a
        # loaded machine): the reset's own publication is the first empty one after it.
        def emptied() -> bool:
            return any(np.isnan(np.array(m.data)).all() for m in p.maps[n_maps:])

        h.spin_until(emptied, 5, "empty map after reset")
        assert json.loads(state.read_text())["drift_map"]["map"]["values"][2][2] is None
    finally:
        h.close()


def learned_state(ctx: Context, state: Path) -> float:
    """Run a map node on ``state`` until it learned the node at (SPEED, FUEL); its value."""
    h = Harness(ctx, {**MAP, "state_file": str(state)})
    try:
        discovered(h)
        feed(h, 4.0, Lag(FAST["a"], FAST["sample_period"], FAST["tau"]))
        lr = h.dut.live.pipeline.learner
        assert lr is not None and math.isfinite(lr.map.values[2, 2])
        value = float(lr.map.values[2, 2])
    finally:
        h.close()  # the final checkpoint (a kill -9 keeps the last 1 Hz one)
    return value


def test_map_checkpoint_restored_and_another_grid_set_aside(ctx: Context,
                                                             tmp_path: Path) -> None:
    state = tmp_path / "state.json"
    value = learned_state(ctx, state)
    again = Harness(ctx, {**MAP, "state_file": str(state)})
    try:
        lr = again.dut.live.pipeline.learner
        assert lr is not None and lr.map.values[2, 2] == pytest.approx(value, abs=1e-9)
        assert lr.learned_steps > 0  # the counters too
        assert any("restored the drift map (1 node(s) learned)" in t
                   for t in again.log.texts("info"))
    finally:
        again.close()
    other = Harness(ctx, {**MAP, "state_file": str(state),
                          "drift_map.speed_breakpoints": [1000.0, 3000.0]})
    try:
        lr = other.dut.live.pipeline.learner
        assert lr is not None and lr.map.coverage == 0.0
        warn = [t for t in other.log.texts("warning") if "its drift map is not used" in t]
        assert len(warn) == 1 and "grid differs" in warn[0]
        aside = list(tmp_path.glob("state.json.map-aside-*"))
        assert len(aside) == 1 and aside[0].name in warn[0]
        assert json.loads(aside[0].read_text())["drift_map"]["map"]["values"][2][2] == \
            pytest.approx(value)
        assert other.dut.live.drift == pytest.approx(DRIFT, abs=2.0)  # θ̂ is restored
    finally:
        other.close()


def test_edited_checkpoint_map_and_band_entries_are_refused(ctx: Context,
                                                             tmp_path: Path) -> None:
    """A state file whose map entry's λ sums (``combine``) or band entry's start-transient
    flag was edited: the map is set aside with one WARN naming the reason, the band starts
    afresh, θ̂ is restored; the node runs on."""
    state = tmp_path / "state.json"
    learned_state(ctx, state)
    doc = json.loads(state.read_text())
    assert len(doc["drift_map"]["combine"]) == 5 and isinstance(doc["drift_std"]["started"], bool)
    doc["drift_map"]["combine"] = "x"
    doc["drift_std"]["started"] = 1
    state.write_text(json.dumps(doc))
    h = Harness(ctx, {**MAP, "state_file": str(state)})
    try:
        lr = h.dut.live.pipeline.learner
        assert lr is not None and lr.map.coverage == 0.0
        warn = [t for t in h.log.texts("warning") if "its drift map is not used" in t]
        assert len(warn) == 1 and "combine" in warn[0], h.log.texts("warning")
        assert len(list(tmp_path.glob("state.json.map-aside-*"))) == 1
        assert math.isnan(h.dut.live.pipeline.drift_std.value)
        assert h.dut.live.drift == pytest.approx(DRIFT, abs=2.0)
    finally:
        h.close()


def test_drift_map_file_and_bad_grids(ctx: Context, tmp_path: Path) -> None:
    good = tmp_path / "map.yaml"
    d = DriftMap([1000.0, 1500.0, 2000.0, 2500.0, 3000.0], [5.0, 15.0, 25.0, 35.0, 45.0]).to_dict()
    d["values"][2][2], d["counts"][2][2] = 12.0, 1  # node (2000 rpm, 25 mg) learned
    dm = DriftMap.from_dict(d)
    save_map_yaml(good, dm)
    h = Harness(ctx, {**MAP, "drift_map.file": str(good)})
    try:
        lr = h.dut.live.pipeline.learner
        assert lr is not None and lr.map.values[2, 2] == pytest.approx(12.0)
    finally:
        h.close()
    for content, why in (("values: [1, 2", "not valid YAML"),
                         (None, "grid differs")):
        bad = tmp_path / "bad.yaml"
        if content is None:
            save_map_yaml(bad, DriftMap([0.0, 1.0], [0.0, 1.0]))
        else:
            bad.write_text(content)
        h = Harness(ctx, {**MAP, "drift_map.file": str(bad)})
        try:
            lr = h.dut.live.pipeline.learner
            assert lr is not None and lr.map.coverage == 0.0
            warn = [t for t in h.log.texts("warning") if t.startswith("drift_map.file")]
            assert len(warn) == 1 and why in warn[0] and "starting with an empty map" in warn[0]
        finally:
            h.close()
    for grid, reason in (([1000.0, 1000.0], "strictly increasing"),
                         ([1000.0], "at least 2 values"),
                         ([1000.0, math.inf], "must be finite")):
        with pytest.raises(ValueError, match=f"drift_map.speed_breakpoints .*{reason}"):
            Harness(ctx, {**MAP, "drift_map.speed_breakpoints": grid})


def test_bad_or_stale_operating_point_falls_back_and_warns(ctx: Context) -> None:
    h = Harness(ctx, MAP)
    p = h.probe
    lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])
    try:
        discovered(h)
        feed(h, 4.0, lag)
        lr = h.dut.live.pipeline.learner
        assert lr is not None and lr.learned_steps > 0
        # Non-finite (no sample: the last valid one goes stale), implausible (speed_range).
        for bad, why in ((math.nan, "operating point stale"), (-100.0, "implausible"),
                         (1e9, "implausible")):
            fallback = lr.fallback_estimates
            n = len(p.estimate_map)
            # (the sensor's delay and lag still show the good point before: the map may go on
            # learning it for a while, but no bad point enters the map)
            coverage, invalid = lr.map.coverage, lr.invalid_op_steps
            feed(h, 1.0, lag, speed=bad)
            assert lr.map.coverage == coverage
            assert lr.invalid_op_steps > invalid
            assert lr.fallback_estimates > fallback
            # The documented fallback: m + θ̂, message by message (matched by value: under load
            # a best-effort message of one topic may be lost and not of the other).
            est = {v for _, v in p.estimate[-60:]}
            assert all(v in est for v in p.estimate_map[-20:]), bad
            assert len(p.estimate_map) > n
            h.spin_until(lambda w=why: w in (p.last_diag() or (0, ""))[1], 5, "op diag")
            level, message, _ = p.last_diag()  # type: ignore[misc]
            assert level == 1 and "no map learning, nox/estimate_map falls back to m + " \
                "drift" in message
            feed(h, 1.0, lag)  # good again
        # Stale: no operating point for longer than op_timeout.
        feed(h, 1.0, lag, speed=None, fuel=None)
        h.spin_until(lambda: "operating point stale" in (p.last_diag() or (0, ""))[1], 5,
                     "stale diag")
        est = {v for _, v in p.estimate[-60:]}
        assert all(v in est for v in p.estimate_map[-20:])
        assert int(p.last_diag()[2]["map_invalid_op_steps"]) > 0  # type: ignore[index]
    finally:
        h.close()


def test_without_the_map_only_drift_std(ctx: Context) -> None:
    h = Harness(ctx, FAST)
    p = h.probe
    try:
        h.spin_until(lambda: p.pub_model.get_subscription_count() > 0, 10, "discovery")
        feed(h, 2.0, Lag(FAST["a"], FAST["sample_period"], FAST["tau"]))
        assert len(p.drift_std) > 10 and p.estimate_map == [] and p.maps == []
        assert p.pub_speed.get_subscription_count() == 0
        names = [n for n, _ in h.dut.get_service_names_and_types()]
        assert "/drift_observer/reset" in names and "/drift_observer/reset_drift_map" not in names
        assert h.dut.count_publishers("nox/estimate_map") == 0
    finally:
        h.close()
