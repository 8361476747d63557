"""Every parameter at its bounds and at points inside and just outside its domain, through
the node's real parameter services, with the drift map off and on (issue 15 items 3, 8).

Runtime parameters: each value is set over ``set_parameters`` while inputs flow; the node
must stay alive (nothing raises out of a callback: the executor would re-raise it here),
keep publishing, and the set is applied (the node's parameter and its live value change) or
rejected with ``NAME must be ..., got VALUE`` changing nothing. After each value the
parameter goes back, and the outputs must keep coming. Read-only parameters: each value at
start-up; the node starts and runs, or refuses with exactly the words replay's ``--params``
uses (one validation function, ``Params.create``).

Also the hostile cases of these surfaces (named for the hostile-input suite): the reproducers
``noise_ratio 1e-300``, ``a 0.99999999999999989`` and ``a 0.9999999999``, an empty
breakpoint list, a type mismatch, NaN and inf for every double."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy")

from node_support import Harness, make_node, node_process, ros_context  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402

from drift_observer.core.params import PARAMS, Params  # noqa: E402
from drift_observer.tools.synth import Scenario, write_scenario_bag  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

BASE = {"sample_period": 0.05, "a": 0.8, "tau": 0.2, "model_timeout": 0.3,
        "sensor_timeout": 0.5}
MAP = {"drift_map.enabled": True}
RUNTIME = [p for p in PARAMS if p.type is float and not p.read_only]
READ_ONLY = [p for p in PARAMS if p.type is float and p.read_only]


@pytest.fixture
def ctx() -> Iterator[Context]:
    with ros_context() as c:
        yield c


def _msg(name: str, value: Any) -> ParameterMsg:
    if isinstance(value, bool):
        v = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    elif isinstance(value, float):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    elif isinstance(value, list):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=value)
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    return ParameterMsg(name=name, value=v)


def values_for(name: str, params: Params) -> list[float]:
    """Both bounds (a huge or tiny finite value for an infinite or open end), a point
    inside, the first doubles outside, NaN and inf."""
    b = params.bounds(name)
    assert b is not None
    lo = b.lo if math.isfinite(b.lo) else -1e300
    hi = b.hi if math.isfinite(b.hi) else 1e300
    ins_lo = math.nextafter(lo, math.inf) if b.lo_open else lo
    if b.lo_open and lo == 0.0:
        ins_lo = 1e-300
    ins_hi = math.nextafter(hi, -math.inf) if b.hi_open and math.isfinite(b.hi) else hi
    mid = math.sqrt(ins_lo * ins_hi) if ins_lo > 0 else 0.5 * (ins_lo + ins_hi)
    out = [ins_lo, mid, ins_hi, math.nan, math.inf]
    if math.isfinite(b.lo):
        out.append(b.lo if b.lo_open else math.nextafter(b.lo, -math.inf))
    if math.isfinite(b.hi):
        out.append(b.hi if b.hi_open else math.nextafter(b.hi, math.inf))
    return out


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


def set_one(h: Harness, name: str, value: Any) -> Any:
    client = h.probe_node.create_client(SetParameters, "/drift_observer/set_parameters")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(SetParameters.Request(parameters=[_msg(name, value)]))
    h.spin_until(future.done, 10.0, f"set {name}")
    h.probe_node.destroy_client(client)
    return future.result().results[0]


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
        # The reproducers of issue 15 and a type mismatch: rejected with the reason.
        for name, value, reason in (
            ("noise_ratio", 1e-300, "noise_ratio must be in [1e-12, 1e+12], got 1e-300"),
            ("a", 0.99999999999999989, "a must be in [0, 0.99999"),
            ("a", 0.9999999999, "a must be in [0, 0.99999"),
            ("a", "0.5", "a must be a number (double), got a string: '0.5'"),
        ):
            res = set_one(h, name, value)
            assert not res.successful and res.reason.startswith(reason), res.reason
        if map_on:
            res = set_one(h, "a", 0.999995)
            assert not res.successful and "(drift map: sensor time constant" in res.reason
            assert set_one(h, "a", 0.99999).successful  # its bound: the learner's windows
        for flag in ("hold_drift", "drift_map.learning"):
            for v in (True, False):
                assert set_one(h, flag, v).successful
                publishing(h, bench, map_on)
        res = set_one(h, "drift_map.speed_breakpoints", [])  # read-only: refused
        assert not res.successful and "read-only" in res.reason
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


@pytest.mark.parametrize("how", ["-p", "params_file"])
def test_an_empty_breakpoint_list_is_refused_by_node_and_replay(
    how: str, tmp_path: Path, ros_env: dict[str, str]
) -> None:
    """Issue 15 item 8: rcl cannot type ``[]``, so the node saw "not set" and started with
    the default grid, while replay refused. Both now refuse, with the same words."""
    reason = "drift_map.speed_breakpoints must have at least 2 values, got 0"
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
