"""The live node in-process over real DDS (loopback): fusion, QoS, parameters, diagnostics,
sim time with a backwards clock jump."""

from __future__ import annotations

import contextlib
import math
import re
import time
from collections.abc import Callable
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy")

from node_support import FAST, Harness, Lag, call, set_params  # noqa: E402
from node_support import param_msg as pmsg  # noqa: E402
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.srv import (  # noqa: E402
    GetParameters,
    SetParameters,
    SetParametersAtomically,
)
from rclpy.context import Context  # noqa: E402
from rclpy.qos import ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from drift_observer.ros.node import INPUT_DEPTH, SIM_INPUT_DEPTH  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

DRIFT = 25.0


def truth(t: float) -> float:
    return 100.0 + 15.0 * math.sin(2 * math.pi * 0.1 * t)


def feed(h: Harness, seconds: float, lag: Lag, sensor: bool = True, model: bool = True,
         model_hz: float = 100.0, sensor_hz: float = 20.0,
         until: Callable[[], bool] | None = None) -> None:
    """Publish model (= truth - drift) and lagged, delayed sensor on wall time, for
    ``seconds`` (or until ``until()`` is true, if given, at most ``seconds``)."""
    end = time.monotonic() + seconds
    next_m = next_s = time.monotonic()
    while (now := time.monotonic()) < end and not (until is not None and until()):
        y = lag(now, truth(now))
        if model and now >= next_m:
            h.probe.publish(model=truth(now) - DRIFT)
            next_m += 1.0 / model_hz
        if sensor and now >= next_s:
            h.probe.publish(sensor=y)
            next_s += 1.0 / sensor_hz
        h.executor.spin_once(timeout_sec=0.002)


def test_converges_tracks_truth_and_retunes_over_services(ctx: Context) -> None:
    h = Harness(ctx, FAST)
    try:
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])
        h.spin_until(lambda: h.probe.pub_model.get_subscription_count() > 0, 10, "discovery")
        p = h.probe
        # 4 s of inputs, and on a loaded machine on until the node has stepped 40 times
        # with a full second of estimates (its steps, not the wall time, are what converge)
        feed(h, 4.0, lag)
        feed(h, 30.0, lag, until=lambda: len(p.drift) > 40 and sum(
            t > time.monotonic() - 1.0 for t, _ in p.estimate) > 50)
        assert len(p.drift) > 40 and len(p.aligned) == len(p.drift)
        assert abs(p.drift[0]) < 10  # started from initial_drift 0 ...
        assert abs(p.drift[-1] - DRIFT) < 1.0  # ... and converged to the true drift
        first = [abs(v - truth(t)) for t, v in p.estimate[:5]]
        recent = [abs(v - truth(t)) for t, v in p.estimate if t > time.monotonic() - 1.0]
        assert max(first) > 15 and len(recent) > 50 and max(recent) < 2.0

        def fed(srv: Any, name: str, request: Any) -> Any:
            """A service call with the inputs flowing meanwhile (as a bench's would be): on
            a loaded machine the calls take long, and a gap of inputs moved the drift."""
            return call(h, srv, name, request, spin=lambda done, timeout: feed(
                h, timeout, lag, until=done))

        # Rejections change nothing; the reason names the domain / the max_delay limit.
        r = fed(SetParameters, "set_parameters",
                SetParameters.Request(parameters=[pmsg("a", 1.5)]))
        assert not r.results[0].successful
        assert r.results[0].reason == "a must be in [0, 0.999999999], got 1.5"
        r = fed(SetParameters, "set_parameters",
                SetParameters.Request(parameters=[pmsg("tau", 9.0)]))
        tau_reason = "tau must be in [0, 5] s (max_delay), got 9.0"
        assert not r.results[0].successful and r.results[0].reason == tau_reason
        r = fed(SetParametersAtomically, "set_parameters_atomically",
                SetParametersAtomically.Request(parameters=[pmsg("a", 0.5), pmsg("tau", 9.0)]))
        assert not r.result.successful and r.result.reason == tau_reason
        r = fed(SetParameters, "set_parameters",
                SetParameters.Request(parameters=[pmsg("sample_period", 0.2)]))
        assert not r.results[0].successful
        assert r.results[0].reason == "Trying to set a read-only parameter: sample_period."
        assert h.dut.live.observer.a == 0.8 and h.dut.live.observer.delay_steps == 4

        # An integer for a double (what `ros2 param set noise_ratio 2` sends) is accepted.
        r = fed(SetParameters, "set_parameters",
                SetParameters.Request(parameters=[pmsg("noise_ratio", 2)]))
        assert r.results[0].successful, r.results[0].reason
        g = fed(GetParameters, "get_parameters", GetParameters.Request(names=["noise_ratio"]))
        assert g.values[0].type == ParameterType.PARAMETER_DOUBLE
        assert g.values[0].double_value == 2.0 and h.dut.live.observer.noise_ratio == 2.0

        # a and tau together, atomically; theta-hat survives the retune.
        theta = h.dut.live.drift
        r = fed(SetParametersAtomically, "set_parameters_atomically",
                SetParametersAtomically.Request(parameters=[pmsg("a", 0.8), pmsg("tau", 0.25)]))
        assert r.result.successful, r.result.reason
        obs = h.dut.live.observer
        assert obs.delay_steps == 5 and obs.a == 0.8 and obs.initialized
        assert abs(h.dut.live.drift - theta) < 1.0
        n = len(p.drift)
        feed(h, 0.5, lag)
        assert len(p.drift) > n and abs(p.drift[n] - DRIFT) < 1.5
    finally:
        h.close()


def test_reliable_publisher_connects_to_default_best_effort(ctx: Context) -> None:
    h = Harness(ctx, reliable_inputs=True)
    try:
        info = h.probe_node.get_subscriptions_info_by_topic("/nox/model")
        h.spin_until(lambda: h.probe.pub_model.get_subscription_count() > 0, 10, "match")
        info = h.probe_node.get_subscriptions_info_by_topic("/nox/model")
        assert info and info[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT

        def got() -> bool:
            h.probe.publish(model=10.0)
            return len(h.probe.estimate) > 0

        h.spin_until(got, 10, "estimate from a reliable publisher")
        assert h.probe.estimate[-1][1] == 10.0
    finally:
        h.close()


def test_invalid_model_value_publishes_no_estimate(ctx: Context) -> None:
    h = Harness(ctx)
    p = h.probe
    try:
        def got() -> bool:
            p.publish(model=10.0)
            return len(p.estimate) > 0

        h.spin_until(lambda: p.pub_model.get_subscription_count() > 0, 10, "discovery")
        h.spin_until(got, 10, "first estimate")
        h.spin(0.3)  # drain the probes still in flight
        counters = h.dut.live.sampler.counters
        rejected = counters.rejected_model
        msgs = counters.model_msgs
        p.estimate.clear()
        for bad in (math.nan, 1e308, -1e308, math.inf, 5000.5):  # non-finite, implausible
            p.publish(model=bad)
        p.publish(model=20.0)  # a marker behind the NaNs (same publisher, in order)
        h.spin_until(lambda: any(v == 20.0 for _, v in p.estimate), 10, "marker estimate")
        h.spin(0.2)
        arrived = counters.model_msgs - msgs  # 6 unless best effort lost some
        assert 2 <= arrived <= 6
        assert counters.rejected_model - rejected == arrived - 1  # every one is rejected ...
        values = [v for _, v in p.estimate]  # ... and has no estimate
        assert values == [20.0], values
    finally:
        h.close()


def test_qos_reliability_parameter(ctx: Context) -> None:
    h = Harness(ctx, {"qos_reliability": "reliable"}, reliable_inputs=True)
    try:
        h.spin_until(lambda: bool(h.probe_node.get_subscriptions_info_by_topic("/nox/sensor")),
                     10, "subscription")
        info = h.probe_node.get_subscriptions_info_by_topic("/nox/sensor")
        assert info[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
    finally:
        h.close()
    with pytest.raises(ValueError, match="qos_reliability"):
        Harness(ctx, {"qos_reliability": "sometimes"})


def test_float64_cdr_is_the_serialized_message() -> None:
    """The node publishes nox/estimate(_map) as pre-serialized bytes: the same bytes as
    rclpy's serialization, and they read back as the value (bit for bit)."""
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64

    from drift_observer.ros.node import float64_cdr

    for v in (0.0, -0.0, 1.5, -123.456, 5e-324, 1.7976931348623157e308, math.inf, math.nan):
        raw = float64_cdr(v)
        assert raw == serialize_message(Float64(data=v)), v
        back = deserialize_message(raw, Float64).data
        assert (back == v and math.copysign(1, back) == math.copysign(1, v)) or (
            math.isnan(v) and math.isnan(back))


@pytest.mark.parametrize("managed", [False, True])
def test_the_nodes_endpoints_have_no_qos_event_handlers(ctx: Context, managed: bool) -> None:
    """Plain and lifecycle node, map on (every endpoint): none of the node's own publishers
    and subscriptions carries rclpy's default event handlers (their cost per wake-up); the
    only event waitables left are rclpy's own (its /parameter_events publisher)."""
    from rclpy.event_handler import EventHandler
    from rclpy.parameter import Parameter

    from drift_observer.ros.managed import ManagedDriftObserverNode
    from drift_observer.ros.node import DriftObserverNode

    cls = ManagedDriftObserverNode if managed else DriftObserverNode
    node = cls(context=ctx, parameter_overrides=[Parameter("drift_map.enabled", value=True)])
    try:
        if managed:
            node.trigger_configure()
            node.trigger_activate()
        ours = [*node._pubs, *(sub for _, sub in node._subs)]
        assert len(node._pubs) == 7 and len(node._subs) == 4
        assert all(e.event_handlers == [] for e in ours)
        handlers = [w for w in node.waitables if isinstance(w, EventHandler)]
        pe = [p for p in node.publishers if p.topic_name == "/parameter_events"]
        assert len(pe) == 1 and len(handlers) == len(pe[0].event_handlers)
    finally:
        node.close()
        node.destroy_node()


def test_mismatched_endpoints_are_named_in_the_log_and_diagnostics(ctx: Context) -> None:
    """The node has no QoS event callbacks (their cost per wake-up); the graph check finds what
    they would have: a publisher of an input with another type or incompatible QoS, and a
    subscriber of an output with incompatible QoS, each named once in the log and in the
    diagnostics while it lasts."""
    from node_support import ros_context
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, QoSProfile
    from std_msgs.msg import Float32, Float64

    h = Harness(ctx, {"qos_reliability": "reliable", **FAST}, reliable_inputs=True)
    p = h.probe
    with ros_context() as other:  # another participant: a second type on one topic
        bad = rclpy.create_node("bench_bridge", context=other)
        try:
            bad.create_publisher(Float32, "nox/model", 10)
            h.spin_until(lambda: p.last_diag() is not None, 5, "diagnostics")
            best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
            pub_be = p.node.create_publisher(Float64, "nox/sensor", best_effort)
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            sub_tl = p.node.create_subscription(Float64, "nox/estimate", lambda _m: None,
                                                latched)
            manual = QoSProfile(depth=1, liveliness=LivelinessPolicy.MANUAL_BY_TOPIC)
            sub_ml = p.node.create_subscription(Float64, "nox/drift", lambda _m: None, manual)
            probe = f"/{p.node.get_name()}"
            want = {
                "/bench_bridge publishes /nox/model as std_msgs/msg/Float32, not "
                "std_msgs/msg/Float64: none of its messages reach this node",
                f"{probe} publishes /nox/sensor with incompatible QoS",
                f"{probe} subscribes to /nox/estimate with incompatible QoS",
                f"{probe} subscribes to /nox/drift with incompatible QoS",  # liveliness
            }

            def named(texts: list[str]) -> set[str]:
                return {w for w in want if any(t.startswith(w) for t in texts)}

            h.spin_until(lambda: named(h.log.texts("warning")) == want, 10,
                         f"the three mismatches in the log: {h.log.texts('warning')}")
            h.spin_until(lambda: named(p.last_diag()[1].split("; ")) == want,  # type: ignore
                         5, "the three mismatches in the diagnostics")
            assert p.last_diag()[0] >= 1  # type: ignore[index]
            qos_texts = [t for t in h.log.texts("warning") if "incompatible QoS" in t]
            assert len(qos_texts) == 3, qos_texts  # with rcl's reason, the policy that fails
            assert any("Best effort publisher and reliable subscription" in t for t in qos_texts)
            assert any("Volatile publisher and transient local subscription" in t
                       for t in qos_texts)
            assert any("liveliness" in t.lower() for t in qos_texts), qos_texts
            h.spin(2.2)  # logged once, not once a second
            for w in want:
                assert sum(t.startswith(w) for t in h.log.texts("warning")) == 1, w
            # Gone from the diagnostics when the endpoints are gone.
            p.node.destroy_publisher(pub_be)
            p.node.destroy_subscription(sub_tl)
            p.node.destroy_subscription(sub_ml)
            bad.destroy_node()
            h.spin_until(lambda: not named(p.last_diag()[1].split("; ")),  # type: ignore
                         10, "the mismatches gone from the diagnostics")
        finally:
            with contextlib.suppress(Exception):
                bad.destroy_node()
            h.close()


def test_the_graph_check_follows_remapped_topics(ctx: Context) -> None:
    """Chained remap rules (``nox/sensor:=lab/sensor``, ``lab/sensor:=elsewhere``): the sensor
    subscription is on /lab/sensor, and the graph check looks there (the graph query remaps
    what it is given: given /lab/sensor it would look at /elsewhere)."""
    from node_support import ros_context
    from std_msgs.msg import Float32

    remap = ["--ros-args", "-r", "nox/sensor:=lab/sensor", "-r", "lab/sensor:=elsewhere"]
    h = Harness(ctx, FAST, cli_args=remap)
    with ros_context() as other:
        bad = rclpy.create_node("bench_bridge", context=other)
        try:
            assert {s.topic_name for _, s in h.dut._subs} == {"/nox/model", "/lab/sensor"}
            bad.create_publisher(Float32, "lab/sensor", 10)
            want = ("/bench_bridge publishes /lab/sensor as std_msgs/msg/Float32, not "
                    "std_msgs/msg/Float64")
            h.spin_until(lambda: any(t.startswith(want) for t in h.log.texts("warning")), 10,
                         f"the mismatch on /lab/sensor: {h.log.texts('warning')}")
        finally:
            bad.destroy_node()
            h.close()


def test_diagnostics_levels(ctx: Context) -> None:
    h = Harness(ctx, FAST)
    p = h.probe
    try:
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])
        h.spin_until(lambda: p.last_diag() is not None, 5, "diagnostics")
        level, msg, values = p.last_diag()  # type: ignore[misc]
        st = p.diagnostics[-1]
        assert st.name == "/drift_observer: NOx drift observer"
        assert st.hardware_id == "/drift_observer"
        assert level == 2 and msg == "no model input: no estimate; no sensor input: " \
            "prediction only"
        for key in ("a", "tau_s", "delay_steps", "noise_ratio", "k1", "k2", "drift_ppm",
                    "model_age_s", "model_rate_hz", "sensor_age_s", "sensor_rate_hz",
                    "rejected_model", "rejected_sensor", "implausible_model",
                    "implausible_sensor", "time_jumps", "clock_jitter", "valid_range_ppm"):
            assert key in values
        assert values["model_age_s"] == values["sensor_age_s"] == "never"  # not inf
        assert values["delay_steps"] == "4" and values["k1"].startswith("0.78")

        def feed_diag(count: int = 1, leaving: int | None = None,
                      **kw: Any) -> tuple[int, str, dict[str, str]]:
            """Feed until ``count`` more diagnostics arrived, and one whose level is not
            ``leaving`` (a diagnostic taken just before the node saw the change still has
            the old one: on a loaded machine it may be the next few); the latest one."""
            n = len(p.diagnostics)
            end = time.monotonic() + 3 * count + 10.0
            while len(p.diagnostics) < n + count or (
                    leaving is not None and p.last_diag()[0] == leaving):  # type: ignore[index]
                assert time.monotonic() < end, ("no such diagnostics", p.last_diag())
                feed(h, 0.05, lag, **kw)
            return p.last_diag()  # type: ignore[return-value]

        level, msg, values = feed_diag(sensor=False, leaving=2)  # model only: prediction only
        assert level == 1 and msg == "no sensor input: prediction only"
        level, msg, values = feed_diag(3, leaving=1)
        assert level == 0, msg
        assert float(values["model_age_s"]) < 0.3
        # Rates (on the node clock, here wall time): the messages received between two
        # diagnostics over their stamps' difference, and those are about what was published
        # (~100 and ~20 Hz, or less on a loaded machine: compared with what the probe
        # achieved, not with the nominal rates).
        since = len(p.diagnostics) - 3
        for name in ("model", "sensor"):
            win = p.rate_window(name, since)
            assert win is not None, (name, p.last_diag())
            i, j = win
            ti, tj = p.diag_times[i][0], p.diag_times[j][0]
            vals = {kv.key: kv.value for kv in p.diagnostics[j].values}
            received = round(float(vals[f"{name}_rate_hz"]) * (tj - ti))
            # Received in (ti, tj]: published before tj, and of those published before ti
            # at most a queue's worth (INPUT_DEPTH) not yet taken at ti. Drops and a
            # lagging executor may lose or defer some: half of what was sent is plenty.
            sent = p.published[name]
            assert received <= sum(ti < x <= tj for x in sent) + INPUT_DEPTH + 2, name
            assert received >= 0.5 * sum(ti < x <= tj - 0.1 for x in sent) >= 5, name
        h.dut.set_parameters([rclpy.parameter.Parameter("drift_limit", value=0.001)])
        level, msg, values = feed_diag(leaving=0)
        assert level == 1 and re.fullmatch(r"\|drift\| \S+ ppm > drift_limit", msg), msg
        level, msg, values = feed_diag(model=False, sensor=False, leaving=1)  # inputs stop
        assert level == 2 and msg.startswith("model stale: no estimate"), msg
    finally:
        h.close()


def test_sim_time_and_backwards_clock_jump(ctx: Context) -> None:
    h = Harness(ctx, {**FAST, "use_sim_time": True})
    p = h.probe
    clock_pub = h.probe_node.create_publisher(Clock, "/clock", 10)
    try:
        h.spin_until(lambda: p.pub_model.get_subscription_count() > 0
                     and clock_pub.get_subscription_count() > 0, 10, "discovery")
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])

        def run_sim(t0: float, seconds: float, dt: float = 0.01, speed: float = 2.0) -> None:
            """Sim time at ``speed`` times the wall rate at most (a loaded machine makes it
            slower): model and sensor at exactly 100 Hz of sim time."""
            start = time.monotonic()
            for i in range(round(seconds / dt)):
                while time.monotonic() < start + i * dt / speed:
                    h.executor.spin_once(timeout_sec=0.001)
                t = t0 + i * dt
                msg = Clock()
                msg.clock.sec, msg.clock.nanosec = int(t), round((t % 1) * 1e9) % 1_000_000_000
                clock_pub.publish(msg)
                h.executor.spin_once(timeout_sec=0.001)
                p.publish(model=truth(t) - DRIFT, sensor=lag(t, truth(t)))
                for _ in range(3):
                    h.executor.spin_once(timeout_sec=0.001)

        run_sim(100.0, 6.0)
        assert len(p.drift) > 50 and abs(p.drift[-1] - DRIFT) < 1.0
        live = h.dut.live
        # Rates are measured on the sim clock. Sim time at half the wall rate (or slower,
        # under load): 100 Hz of sim time is at most 50 Hz of wall time, so a wall-clock
        # measurement cannot pass, whatever the load.
        n_diag = len(p.diagnostics)
        run_sim(106.0, 3.0, speed=0.5)
        win = p.rate_window("model", since=n_diag - 1)
        assert win is not None, p.last_diag()  # a count over a sim-time window
        i, j = win
        (ti, wi), (tj, wj) = p.diag_times[i], p.diag_times[j]
        rate = float({kv.key: kv.value for kv in p.diagnostics[j].values}["model_rate_hz"])
        received = rate * (tj - ti)
        assert received <= 100 * (tj - ti) + 1 + SIM_INPUT_DEPTH + 2  # 100 Hz of sim time sent
        assert rate >= 1.5 * received / (wj - wi)  # not the wall-clock rate (<= half of it)
        assert rate >= 50  # most of what was sent arrived
        n = len(p.drift)
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])  # the bag loops
        run_sim(50.0, 3.0)
        assert live.time_jumps >= 1
        assert re.fullmatch(r"clock went back \d+\.\d{3} s", live.last_jump), live.last_jump
        after = p.drift[n:]
        assert len(after) > 30  # stepping resumed on the new time line
        assert max(abs(v - DRIFT) for v in after) < 2.0  # no garbage, theta-hat kept
        h.spin_until(lambda: any(s.values and any(kv.key == "time_jumps" and kv.value != "0"
                                                  for kv in s.values)
                                 for s in p.diagnostics), 3, "jump in diagnostics")
    finally:
        h.close()


# --------------------------------------------------------------------------- issues 8, 11


def clock_msg(sec: int, nanosec: int = 0) -> Clock:
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = sec, nanosec
    return msg


def test_sim_time_survives_invalid_clock_and_treats_small_steps_back_as_jitter(
    ctx: Context,
) -> None:
    """Issue 8.4: one /clock with sec = -10 ended a sim-time node (rclpy's time source
    raised out of the executor). Issue 8.5: a clock stepping back 1 ns after every tick
    reset the state on every message (no drift output, a WARN per message). Issue 11.5:
    without /clock the node says so; use_sim_time cannot be switched at runtime."""
    import importlib.metadata

    h = Harness(ctx, {**FAST, "use_sim_time": True})
    p = h.probe
    clock_pub = h.probe_node.create_publisher(Clock, "/clock", 10)
    try:
        # The one /clock subscription is the node's own (rclpy's is removed: checked
        # against rclpy 7.1, Jazzy; with another rclpy the behaviour below is what counts).
        print("rclpy", importlib.metadata.version("ros-jazzy-rclpy"))
        clock_subs = [s for s in h.dut.subscriptions if s.topic_name == "/clock"]
        assert len(clock_subs) == 1 and clock_subs[0] is h.dut._subs[0][1]
        h.spin_until(lambda: p.last_diag() is not None, 10, "diagnostics")
        level, msg, values = p.last_diag()  # type: ignore[misc]
        assert level == 2
        assert msg == "waiting for /clock (use_sim_time is true): no filter steps"
        assert values["clock_s"] == "never"
        h.spin_until(lambda: clock_pub.get_subscription_count() > 0, 10, "discovery")
        clock_pub.publish(clock_msg(-10))
        clock_pub.publish(clock_msg(3, 2_000_000_000))
        h.spin_until(lambda: h.dut.live.clock.invalid == 2, 10,  # type: ignore[union-attr]
                     "the invalid clock messages")
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])
        started = time.monotonic()
        for i in range(400):  # 4 s of sim time, the clock 1 ns back after every tick
            t = 100.0 + i * 0.01
            ns = round(t * 1e9)
            clock_pub.publish(clock_msg(ns // 10**9, ns % 10**9))
            p.publish(model=truth(t) - DRIFT, sensor=lag(t, truth(t)))
            clock_pub.publish(clock_msg((ns - 1) // 10**9, (ns - 1) % 10**9))
            for _ in range(3):
                h.executor.spin_once(timeout_sec=0.002)
        h.spin(0.3)
        live = h.dut.live
        n_jitter = live.clock_jitter
        assert live.time_jumps == 0 and n_jitter >= 100  # best effort may drop a few
        assert len(p.drift) > 50 and abs(p.drift[-1] - DRIFT) < 1.0
        from drift_observer.ros.node import THROTTLE_S

        warns = [t for t in h.log.texts("warning") if "jitter" in t]
        allowed = 1 + int((time.monotonic() - started) // THROTTLE_S)  # one per period
        assert 1 <= len(warns) <= allowed and h.dut._throttle.emitted["jitter"] == len(warns)
        assert warns[0] == ("clock went back 1 ns (<= clock_jump_threshold): treated as "
                            "jitter, time held")
        h.spin_until(lambda: p.last_diag() is not None
                     and p.last_diag()[2]["clock_invalid"] == "2", 5,  # type: ignore[index]
                     "diagnostics with the invalid clock count")
        assert int(p.last_diag()[2]["clock_jitter"]) >= 100  # type: ignore[index]
        # use_sim_time is fixed at start.
        r = set_params(h, use_sim_time=False)
        assert not r[0].successful
        assert r[0].reason == ("use_sim_time is read-only: it is set at start-up only "
                               "(restart the node with -p use_sim_time:=false)")
        assert h.dut.get_parameter("use_sim_time").value is True and h.dut._sim
    finally:
        h.close()


def test_wall_clock_node_does_not_subscribe_clock_and_refuses_sim_time(ctx: Context) -> None:
    h = Harness(ctx)
    try:
        assert not [s for s in h.dut.subscriptions if s.topic_name == "/clock"]
        r = set_params(h, use_sim_time=True)
        assert r[0].reason == ("use_sim_time is read-only: it is set at start-up only "
                               "(restart the node with -p use_sim_time:=true)")
        assert not r[0].successful
        # A string is not a bool: the type is named (not a hint to restart with the opposite).
        r = set_params(h, use_sim_time="hello")
        assert not r[0].successful
        assert r[0].reason == "use_sim_time must be true or false (bool), got str 'hello'"
        assert not h.dut.get_clock().ros_time_is_active
    finally:
        h.close()


def test_reset_service_and_hold_drift(ctx: Context, tmp_path: Any) -> None:
    from std_srvs.srv import Trigger

    state = tmp_path / "theta.json"
    h = Harness(ctx, {**FAST, "state_file": str(state), "initial_drift": 2.0})
    p = h.probe
    try:
        lag = Lag(FAST["a"], FAST["sample_period"], FAST["tau"])
        h.spin_until(lambda: p.pub_model.get_subscription_count() > 0, 10, "discovery")
        feed(h, 3.0, lag)
        assert abs(h.dut.live.drift - DRIFT) < 1.0
        # hold_drift: θ̂ frozen, estimates still published, diagnostics WARN.
        r = set_params(h, hold_drift=True)
        assert r[0].successful, r[0].reason
        held = h.dut.live.drift
        n_est, n_drift = len(p.estimate), len(p.drift)
        feed(h, 1.5, lag)  # (the model runs on: the same drift, so nothing would move
        assert h.dut.live.drift == held  # ... but the sensor updates are off anyway)
        assert len(p.estimate) > n_est + 50 and p.drift[n_drift:] == [held] * len(
            p.drift[n_drift:])
        h.spin_until(lambda: "drift held" in (p.last_diag() or (0, ""))[1], 5, "held diag")
        level, msg, values = p.last_diag()  # type: ignore[misc]
        assert level == 1 and msg == "drift held (hold_drift is true): no sensor updates"
        assert values["hold_drift"] == "true"
        # ~/reset: θ̂ back to initial_drift, delay line cleared, checkpoint rewritten.
        # The state is taken as the reset leaves it: the node's next step (50 ms later; on a
        # loaded machine before the response reaches us) starts the observer again from the
        # inputs it holds, as it should.
        before = h.dut.live.drift
        live, at_reset = h.dut.live, []
        real_reset = live.reset

        def spied_reset() -> str:
            text = real_reset()
            at_reset.append((live.drift, live.observer.initialized))
            return text

        live.reset = spied_reset  # type: ignore[method-assign]
        resp = call(h, Trigger, "reset", Trigger.Request())
        assert resp.success
        assert resp.message == (
            f"drift {before:g} -> 2 ppm (initial_drift); delay line and start-up state "
            f"cleared; drift_std restarted; checkpoint written to {state}")
        assert at_reset == [(2.0, False)]
        assert h.dut.live.drift == 2.0  # held (hold_drift): the steps since leave it
        import json

        assert json.loads(state.read_text())["drift"] == 2.0
        r = set_params(h, hold_drift=False)
        assert r[0].successful
        feed(h, 3.0, lag)
        assert abs(h.dut.live.drift - DRIFT) < 1.0  # learns again
    finally:
        h.close()


def test_descriptors_ranges_units_and_one_rejection_wording(ctx: Context) -> None:
    """Issue 11.7, checked through the DescribeParameters service as ros2 param describe
    sees it; issue 8.13: a quoted string for a double is rejected naming the type; issue
    11.8: only real changes are logged."""
    from rcl_interfaces.srv import DescribeParameters

    from drift_observer.core.params import PARAMS

    h = Harness(ctx)
    try:
        names = [s.name for s in PARAMS]
        r = call(h, DescribeParameters, "describe_parameters",
                 DescribeParameters.Request(names=names))
        desc = {d.name: d for d in r.descriptors}
        assert set(desc) == set(names)
        for spec in PARAMS:
            d = desc[spec.name]
            if spec.type is float:
                unit = spec.unit or "-"
                assert d.description.startswith(f"[{unit}] "), d.description
                assert len(d.floating_point_range) == 1, spec.name
                assert d.additional_constraints, spec.name
            assert d.read_only == spec.read_only
        expected = {
            "a": ((0.0, 1.0 - 1e-9), "[0, 0.999999999]"),
            "max_delay": ((0.0, 60.0), "(0, 60] s: 0 is excluded"),
            "tau": ((0.0, 5.0), "[0, 5] s: bounds from max_delay"),
            "noise_ratio": ((1e-12, 1e12), "[1e-12, 1e+12]"),
            "sensor_timeout": ((0.0, math.inf), "(0, inf) s: 0 is excluded"),
            "model_timeout": ((0.0, 1e5), "(0, 100000] s: 0 is excluded; bounds from 1000000 "
                                              "steps of sample_period"),
            "drift_limit": ((0.0, math.inf), "(0, inf) ppm: 0 is excluded"),
            "initial_drift": ((-5500.0, 5500.0),
                              "[-5500, 5500] ppm: bounds from valid_range span"),
            "clock_jump_threshold": ((0.0, math.inf), "[0, inf) s"),
        }
        for name, ((lo, hi), text) in expected.items():
            fr = desc[name].floating_point_range[0]
            assert (fr.from_value, fr.to_value) == (lo, hi), name
            assert desc[name].additional_constraints == text
        assert desc["valid_range"].read_only
        # One wording for every rejection: inside rclpy's closed range or outside it.
        for value in (1.0, 1.5, -0.1):
            res = set_params(h, a=value)[0]
            assert not res.successful
            assert res.reason == f"a must be in [0, 0.999999999], got {value!r}"
        res = set_params(h, a="0.5")[0]
        assert res.reason == "a must be a number (double), got a string: '0.5'"
        res = set_params(h, noise_ratio=0)[0]  # an integer is a double; 0 is excluded
        assert res.reason == "noise_ratio must be in [1e-12, 1e+12], got 0.0"
        assert h.dut.live.params.a == 0.9 and h.dut.get_parameter("a").value == 0.9
        # Setting every parameter to its value (param load of a dump) logs nothing.
        h.log.lines.clear()
        values = {s.name: h.dut.get_parameter(s.name).value for s in PARAMS
                  if not s.read_only}
        r = call(h, SetParametersAtomically, "set_parameters_atomically",
                 SetParametersAtomically.Request(
                     parameters=[pmsg(k, v) for k, v in values.items()]))
        assert r.result.successful, r.result.reason
        assert not [t for t in h.log.texts() if "parameters changed" in t]
        assert set_params(h, a=0.85, tau=0.75)[0].successful
        changed = [t for t in h.log.texts() if "parameters changed" in t]
        assert len(changed) == 1 and changed[0].startswith("parameters changed: a=0.85 ->")
    finally:
        h.close()


def test_diagnostics_name_is_the_fully_qualified_node_name(ctx: Context) -> None:
    """Issue 11.8: /bench1/drift_observer and /drift_observer publish different names."""
    h = Harness(ctx, namespace="bench1")
    p = h.probe
    try:
        h.spin_until(lambda: p.last_diag() is not None, 10, "diagnostics")
        st = p.diagnostics[-1]
        assert st.name == "/bench1/drift_observer: NOx drift observer"
        assert st.hardware_id == "/bench1/drift_observer"
    finally:
        h.close()


def test_duplicate_names_are_diagnosed_and_one_state_file_has_one_writer(
    ctx: Context, tmp_path: Any,
) -> None:
    """Issue 8.7: a second node with the same fully qualified name is an ERROR in the
    diagnostics (logged once); a second user of one state_file is refused."""
    from node_support import make_node

    from drift_observer.io.persistence import StateFileBusy

    state = tmp_path / "theta.json"
    h = Harness(ctx, {"state_file": str(state)})
    p = h.probe
    twin = make_node(ctx)  # same name, no state file
    h.executor.add_node(twin)
    try:
        with pytest.raises(StateFileBusy) as exc:
            make_node(ctx, {"state_file": str(state)}, node_name="other")
        assert str(exc.value).startswith(f"state_file {state} is in use by pid ")
        # At runtime too: the twin may not take the file.
        twin_res = twin.set_parameters([rclpy.parameter.Parameter("state_file",
                                                                  value=str(state))])[0]
        assert not twin_res.successful and twin_res.reason == str(exc.value)

        def duplicate_reported() -> bool:
            d = p.last_diag()
            return d is not None and "2 nodes named /drift_observer" in d[1]
        h.spin_until(duplicate_reported, 15, "the duplicate in the diagnostics")
        level, msg, values = p.last_diag()  # type: ignore[misc]
        assert level == 2 and values["nodes_with_this_name"] == "2"
        assert ("2 nodes named /drift_observer in the graph: parameter sets reach all of "
                "them and their outputs mix") in msg
        h.spin(1.5)
        errors = [t for t in h.log.texts("error") if "nodes named" in t]
        assert len(errors) == 1  # logged once, not every second
    finally:
        h.executor.remove_node(twin)
        twin.close()
        twin.destroy_node()
        h.close()


def test_take_pending_the_one_private_rclpy_call(ctx: Context) -> None:
    """``take_pending`` (``sub.handle.take_message``) was checked against rclpy 7.1.x
    (ROS 2 Jazzy; the installed version is printed). If this fails after an rclpy upgrade,
    re-check it; the node's fallback (``_drain`` false: each message as the executor hands
    it over) is exercised below."""
    import importlib.metadata

    from drift_observer.ros.endpoints import take_pending
    from drift_observer.ros.live import MODEL as KIND_MODEL

    print("checked against rclpy 7.1; installed", importlib.metadata.version("ros-jazzy-rclpy"))
    h = Harness(ctx, {"use_sim_time": True})
    p = h.probe
    clock_pub = h.probe_node.create_publisher(Clock, "/clock", 10)
    try:
        sub = dict(h.dut._subs)[KIND_MODEL]
        assert h.dut._drain
        h.spin_until(lambda: p.pub_model.get_subscription_count() > 0
                     and clock_pub.get_subscription_count() > 0, 10, "discovery")
        h.executor.remove_node(h.dut)  # nothing takes the node's messages but us
        for v in (1.0, 2.0, 3.0):
            p.publish(model=v)
        got: list[Any] = []
        end = time.monotonic() + 10
        while len(got) < 3 and time.monotonic() < end:
            got += take_pending(sub)
            time.sleep(0.01)
        assert [m.data for m, _ in got] == [1.0, 2.0, 3.0]
        stamps = [info["received_timestamp"] for _, info in got]
        assert all(isinstance(t, int) and t > 0 for t in stamps) and stamps == sorted(stamps)
        assert take_pending(sub) == []
        # The fallback: the executor's one message per callback, still in arrival order.
        h.dut._drain = False
        h.executor.add_node(h.dut)
        clock_pub.publish(clock_msg(7))

        def estimate() -> bool:
            p.publish(model=5.0)
            clock_pub.publish(clock_msg(7, 500_000_000))
            return any(v == 5.0 for _, v in p.estimate)
        h.spin_until(estimate, 10, "an estimate without draining")
        assert h.dut.live.sampler.counters.model_msgs >= 1
    finally:
        h.close()


def test_implausible_checkpoint_is_set_aside_not_restored(ctx: Context, tmp_path: Any) -> None:
    """Issue 8.1: the last checkpoint of a poisoned node held -1.36e308 and the next start
    restored it. Now a drift beyond +-(valid_range span) is set aside like a corrupt file."""
    from drift_observer.io.persistence import FORMAT

    state = tmp_path / "theta.json"
    state.write_text(f'{{"format": "{FORMAT}", "drift": -1.36e308}}')
    h = Harness(ctx, {"state_file": str(state), "initial_drift": 3.0})
    try:
        assert h.dut.live.drift == 3.0
        aside = list(tmp_path.glob("theta.json.corrupt-*"))
        assert len(aside) == 1 and not state.exists()
        warn = [t for t in h.log.texts("warning") if "is corrupt" in t]
        assert warn == [f"state file {state} is corrupt (drift -1.36e+308 ppm is outside the "
                        "plausible +-5500 ppm (the valid_range span)); kept aside as "
                        f"{aside[0]}; starting from initial_drift"]
    finally:
        h.close()
    import json

    assert json.loads(state.read_text())["drift"] == 3.0  # the final checkpoint is sane
