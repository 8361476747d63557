"""Every parameter at its bounds and at points inside and just outside its domain, through
the node's real parameter services, with the drift map off and on (issue 15 items 3, 8).

Runtime parameters: each value is set over ``set_parameters`` while inputs flow; the node
must stay alive (nothing raises out of a callback: the executor would re-raise it here),
keep publishing, and the set is applied (the node's parameter and its live value change) or
rejected with ``NAME must be ..., got VALUE`` changing nothing. After each value the
parameter goes back, and the outputs must keep coming. Read-only parameters: each value at
start-up; the node starts and runs, or refuses with exactly the words replay's ``--params``
uses (one validation function, ``Params.create``).

The hostile values are the hostile-input suite's: ``hostile_corpus.PARAMS`` (the reproducers
``noise_ratio 1e-300``, ``a 0.99999999999999989`` and ``a 0.9999999999``, a type mismatch, a
read-only set, an empty breakpoint list, variances of 1e300) and ``domain_values`` (the sweep,
with NaN and inf for every double)."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from hostile_corpus import PARAMS as HOSTILE  # noqa: E402
from hostile_corpus import HostileParam, domain_values  # noqa: E402
from node_support import FAST, Harness, make_node, node_process, set_one  # noqa: E402
from rclpy.context import Context  # noqa: E402

from drift_observer.core.params import PARAMS, Params  # noqa: E402
from drift_observer.tools.synth import Scenario, write_scenario_bag  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

BASE = FAST
MAP = {"drift_map.enabled": True}
RUNTIME = [p for p in PARAMS if p.type is float and not p.read_only]
READ_ONLY = [p for p in PARAMS if p.type is float and p.read_only]


def values_for(name: str, params: Params) -> list[float]:
    """:func:`hostile_corpus.domain_values` of the parameter's domain in ``params``."""
    b = params.bounds(name)
    assert b is not None
    return domain_values(b.lo, b.hi, b.lo_open, b.hi_open)


def hostile(when: str, map_on: bool) -> list[HostileParam]:
    """The corpus's hostile values that apply (``when``; the map-only ones with the map)."""
    return [p for p in HOSTILE if p.when == when and (map_on or not p.map_only)]


class Bench:
    """Inputs (model, sensor and the operating point) at 100/20 Hz of wall time."""

    def __init__(self, h: Harness) -> None:
        self.h = h
        self.t = time.monotonic()

    def run(self, seconds: float) -> None:
        h, end = self.h, time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            if now - self.t >= 0.01:
                self.t = now
                m = 100.0 + 20.0 * math.sin(now)
                h.probe.publish(model=m, speed=1500.0 + 300.0 * math.sin(now / 3),
                                fuel=40.0)
                if int(now * 100) % 5 == 0:
                    h.probe.publish(sensor=m + 25.0)
            h.executor.spin_once(timeout_sec=0.002)  # re-raises anything a callback raised


def publishing(h: Harness, bench: Bench, map_on: bool) -> None:
    """New nox/drift, nox/estimate (and nox/estimate_map) arrive, theta-hat finite and
    within the span checkpoints accept."""
    p = h.probe
    n_drift, n_est, n_map = len(p.drift), len(p.estimate), len(p.estimate_map)
    end = time.monotonic() + 10.0
    while not (len(p.drift) > n_drift and len(p.estimate) > n_est
               and (not map_on or len(p.estimate_map) > n_map)):
        assert time.monotonic() < end, "the node stopped publishing"
        bench.run(0.05)
    live = h.dut.live
    assert math.isfinite(live.drift) and abs(live.drift) <= live.params.drift_bound


@pytest.mark.parametrize("map_on", [False, True], ids=["map_off", "map_on"])
def test_every_runtime_parameter_over_its_domain(ctx: Context, map_on: bool) -> None:
    h = Harness(ctx, {**BASE, **(MAP if map_on else {})})
    try:
        h.spin_until(lambda: h.probe.pub_model.get_subscription_count() > 0, 10, "discovery")
        bench = Bench(h)
        publishing(h, bench, map_on)
        tried = 0
        for spec in RUNTIME:
            name = spec.name
            original = h.dut.get_parameter(name).value
            for v in values_for(name, h.dut.live.params):
                before = h.dut.live.params
                try:
                    expected: str | None = None
                    before.replace(**{name: v})
                except ValueError as exc:
                    expected = str(exc)
                res = set_one(h, name, v)
                bench.run(0.1)  # steps with the new value (or the old one)
                tried += 1
                if expected is None:
                    assert res.successful, (name, v, res.reason)
                    got = h.dut.live.params.value(name)
                    assert got == v and h.dut.get_parameter(name).value == v, (name, v)
                else:
                    assert not res.successful and res.reason == expected, (name, v)
                    assert res.reason.startswith(f"{name} must be ") and "got " in res.reason
                    assert h.dut.live.params == before  # nothing changed
                    assert h.dut.get_parameter(name).value == before.value(name)
                assert set_one(h, name, original).successful
                publishing(h, bench, map_on)
        assert tried >= 6 * len(RUNTIME)
        # The corpus's hostile values (the reproducers of issue 15, a type mismatch, a
        # read-only parameter): rejected with the reason, nothing changed, still publishing.
        cases = hostile("runtime", map_on)
        assert len(cases) >= (6 if map_on else 5)
        for hp in cases:
            before = h.dut.live.params
            res = set_one(h, hp.name, hp.value)
            assert not res.successful and re.match(hp.reason, res.reason), (hp, res.reason)
            assert h.dut.live.params == before
            publishing(h, bench, map_on)
        if map_on:
            assert set_one(h, "a", 0.99999).successful  # A_MAX_MAP itself is inside
        for flag in ("hold_drift", "drift_map.learning"):
            for v in (True, False):
                assert set_one(h, flag, v).successful
                publishing(h, bench, map_on)
        assert not h.log.texts("error"), h.log.texts("error")
    finally:
        h.close()


@pytest.mark.parametrize("map_on", [False, True], ids=["map_off", "map_on"])
def test_read_only_parameters_at_start_up(ctx: Context, map_on: bool) -> None:
    """Each read-only double at its bounds, inside and just outside: the node starts (and
    steps) or refuses with Params.create's words, the rule replay's --params applies."""
    base = {**BASE, **(MAP if map_on else {})}
    started = refused = 0
    for spec in READ_ONLY:
        if spec.name.startswith("drift_map.") and not map_on:
            continue
        for v in values_for(spec.name, Params.create(**base)):
            over = {**base, spec.name: v}
            if spec.name == "max_delay":  # tau must fit into it
                over["tau"] = 0.0
            if spec.name == "sample_period" and v < 1e-3:  # max_delay / sample_period steps
                over.update(max_delay=v * 1000.0, tau=0.0)
            try:
                Params.create(**over)
                want: str | None = None
            except ValueError as exc:
                want = str(exc)
            if want is not None:
                with pytest.raises(ValueError) as got:
                    make_node(ctx, over)
                assert str(got.value) == want
                refused += 1
                continue
            node = make_node(ctx, over)
            try:
                assert node.live.params.value(spec.name) == v
                if spec.name != "sample_period":  # a 1 ns wall-clock timer: not stepped here
                    node.live.on_model(1_000_000_000, 100.0)
                    node.live.on_sensor(1_000_000_000, 120.0)
                    node.live.tick(3_000_000_000)
                    assert math.isfinite(node.live.drift)
                started += 1
            finally:
                node.close()
                node.destroy_node()
    assert started >= 3 and refused >= 3


@pytest.mark.parametrize("map_on", [False, True], ids=["map_off", "map_on"])
def test_hostile_start_up_values_are_refused_with_the_reason(ctx: Context,
                                                             map_on: bool) -> None:
    """The corpus's start-up values: the node refuses to start with the words replay's
    ``--params`` uses (Params.create), and a good node starts after each in the context."""
    base = {**BASE, **(MAP if map_on else {})}
    cases = hostile("startup", map_on)
    assert len(cases) >= (4 if map_on else 0)
    for hp in cases:
        with pytest.raises(ValueError) as want:
            Params.create(**{**base, hp.name: hp.value})
        assert re.match(hp.reason, str(want.value)), (hp, str(want.value))
        with pytest.raises(ValueError) as got:
            make_node(ctx, {**base, hp.name: hp.value})
        assert str(got.value) == str(want.value)
    node = make_node(ctx, base)
    node.close()
    node.destroy_node()


@pytest.mark.parametrize("how", ["-p", "params_file"])
def test_an_empty_breakpoint_list_is_refused_by_node_and_replay(
    how: str, tmp_path: Path, ros_env: dict[str, str]
) -> None:
    """Issue 15 item 8: rcl cannot type ``[]``, so the node saw "not set" and started with
    the default grid, while replay refused. Both now refuse, with the same words."""
    (hp,) = [p for p in HOSTILE if p.when == "startup" and p.value == []]
    reason = "drift_map.speed_breakpoints must have at least 2 values, got 0"
    assert re.match(hp.reason, reason)  # the corpus's entry, end to end
    yaml_file = tmp_path / "p.yaml"
    yaml_file.write_text("drift_observer:\n  ros__parameters:\n    drift_map:\n"
                         "      enabled: true\n      speed_breakpoints: []\n")
    before = yaml_file.read_bytes()
    args = (["-p", "drift_map.enabled:=true", "-p", "drift_map.speed_breakpoints:=[]"]
            if how == "-p" else ["--params-file", str(yaml_file)])
    with node_process(ros_env, *args) as proc:
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1, out
    last = out.strip().splitlines()[-1]
    assert last == f"drift-observer node: error: invalid parameter: {reason}", out
    assert "Traceback" not in out
    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(scenario="op-map", duration=5.0, seed=1))
    res = subprocess.run([sys.executable, "-m", "drift_observer.cli", "replay", str(bag),
                          str(tmp_path / "out"), "--params", str(yaml_file), "--drift-map"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and res.stderr == (
        f"drift-observer replay: error: params file {yaml_file}: {reason}\n")
    assert not (tmp_path / "out").exists() and yaml_file.read_bytes() == before
