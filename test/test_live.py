"""The node's ROS-free core (drift_observer.ros.live): steps, clock jumps and jitter, runtime
retune, hold and reset, implausible inputs, non-finite steps, /clock validation, health."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift_observer.core.params import Params
from drift_observer.core.pipeline import StepPipeline
from drift_observer.core.sampling import Sampler
from drift_observer.core.sensor_events import EventObserver
from drift_observer.ros.live import (
    CLOCK,
    ERROR,
    MODEL,
    OK,
    SENSOR,
    WARN,
    ArrivalOrder,
    LiveObserver,
)

NS = 1_000_000_000
DRIFT = 25.0


def bench(t: np.ndarray, a: float = 0.9, d: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Truth on a 10 Hz grid, sensor = first-order lag + delay of it, model = truth - drift."""
    truth = 100.0 + 30.0 * np.sin(2 * np.pi * 0.05 * t) + 20.0 * (t % 20 > 10)
    lagged = np.empty_like(truth)
    x = truth[0]
    for i in range(truth.size):
        x = a * x + (1 - a) * truth[max(i - d, 0)]
        lagged[i] = x
    return truth - DRIFT, lagged


def replay_drift(p: Params, tm: object, model: object, ts: object, sensor: object,
                 end_ns: int) -> np.ndarray:
    """Replay's semantics: one Sampler over all messages (log times), the steps up to
    ``end_ns`` through one StepPipeline with every sensor sample at its own time."""
    smp = Sampler(p.sample_period, p.sensor_timeout, p.model_timeout)
    smp.extend(tm, model, ts, sensor)  # type: ignore[arg-type]
    st = smp.advance(end_ns)
    pipe = StepPipeline.from_params(p)
    return pipe.run_steps(st.t_ns, st.model, st.sensor, samples=st.samples).drift


def test_converges_and_matches_offline_replay() -> None:
    p = Params.create()
    live = LiveObserver(p)
    t = np.arange(0, 60, 0.1)
    model, sensor = bench(t)
    # Messages 3 ms before the grid times: the sensor sample of step k at (nearly) its time.
    # (3 ms after them, the model's zero-order hold would lag the sensor's own time by 97 ms
    # and θ̂ settle 0.8 ppm off: the sensor is used at its own time, the model on the grid.)
    stamps = [round(x * NS) + 97_000_000 for x in t]
    drift = []
    for s, m, y in zip(stamps, model, sensor):
        est = live.on_model(s, float(m))
        assert est == pytest.approx(m + live.drift)
        live.on_sensor(s, float(y))
        out = live.tick(s + 50_000_000)  # timer ticks between messages
        drift += out.drift
        assert len(out.drift) == len(out.aligned) == len(out.t_ns)
    assert abs(live.drift - DRIFT) < 0.05
    # The same messages through one Sampler + StepPipeline (replay): identical steps and drift.
    ref = replay_drift(p, stamps, model, stamps, sensor, stamps[-1] + 50_000_000)
    np.testing.assert_allclose(drift, ref, rtol=0, atol=1e-9)


def test_steps_run_by_a_model_message_are_taken_once() -> None:
    """A model message after a grid time runs that step (its estimate needs θ̂ₖ|ₖ); its
    outputs wait for the next tick, or for take_computed when the node stops stepping (the
    node publishes them before its deactivate checkpoint: last nox/drift == checkpoint θ̂)."""
    live = LiveObserver(Params.create())
    t = np.arange(0, 3, 0.1)
    model, sensor = bench(t)
    for k, (m, y) in enumerate(zip(model, sensor)):
        s = k * NS // 10 + 20_000_000
        live.on_sensor(s, float(y))
        live.on_model(s + 10_000_000, float(m))  # runs the step at k * 100 ms
    taken = live.take_computed()
    assert taken.t_ns == [k * NS // 10 for k in range(1, t.size)]
    assert taken.drift[-1] == live.drift  # the state a checkpoint saves
    assert live.take_computed().drift == []
    assert live.tick(t.size * NS // 10 - 1).drift == []  # not returned again


def test_invalid_model_value_has_no_estimate_and_no_step() -> None:
    """NaN is "no sample" (docs/node.md): no estimate at all, not a NaN estimate; counted."""
    live = LiveObserver(Params.create())
    for bad in (math.nan, math.inf, -math.inf):
        assert live.on_model(NS, bad) is None
    assert live.tick(2 * NS).drift == []
    assert live.sampler.counters.rejected_model == 3
    assert live.on_model(2 * NS, 10.0) == 10.0


def test_arrival_order_gives_no_estimate_for_an_invalid_model_value() -> None:
    from drift_observer.ros.live import CLOCK, MODEL, ArrivalOrder

    live = LiveObserver(Params.create(initial_drift=2.0))
    arr = ArrivalOrder(live)
    arr.add(MODEL, 0, math.nan)  # before the first clock value
    arr.add(MODEL, 1, 5.0)
    arr.add(CLOCK, 2, NS)
    arr.add(MODEL, 3, math.nan)
    arr.add(MODEL, 4, 7.0)  # on a grid time: its estimate waits for the step of 1 s
    est, _ = arr.process()
    assert est == [7.0]
    arr.add(CLOCK, 5, NS + 1)
    est, _ = arr.process()
    assert est == [9.0]
    assert live.sampler.counters.rejected_model == 1  # the one after the clock is sampled


def test_backwards_jump_resets_delay_line_keeps_drift() -> None:
    live = LiveObserver(Params.create(initial_drift=5.0))
    jumps: list[str] = []
    live.on_jump = jumps.append
    for k in range(1, 50):
        live.on_model(k * NS // 10, 80.0)
        live.on_sensor(k * NS // 10, 100.0)
        live.tick(k * NS // 10)
    theta = live.drift
    assert live.observer.initialized and theta != 5.0
    # Bag loop: the clock goes back to 0.3 s. The message must not raise in the sampler.
    live.on_model(3 * NS // 10, 80.0)
    assert live.time_jumps == 1 and jumps == ["clock went back 4.600 s"]
    assert live.drift == theta and not live.observer.initialized
    out = live.tick(4 * NS // 10)
    assert out.t_ns == [3 * NS // 10, 4 * NS // 10] and live.observer.initialized
    # A tick earlier than the previous tick by more than clock_jump_threshold (1 s) is a
    # jump too; one less far back is jitter (no reset).
    live.tick(3 * NS)
    live.tick(2 * NS)
    assert live.time_jumps == 1 and live.clock_jitter == 1
    live.tick(NS // 2)  # measured from the latest time (3 s): jitter does not move it back
    assert live.time_jumps == 2 and jumps[1] == "clock went back 2.500 s"


def test_forward_clock_jump_is_no_reset_and_matches_replay_across_the_gap() -> None:
    """A bag with a gap, its clock jumping with the data (ros2 bag play --clock-topics-all):
    no reset; the live steps and drift equal replay's (one Sampler over all messages, the
    steps without a model value skipped) across gaps of 30 s and of ~3 years (1e9 steps,
    which must not be enumerated)."""
    p = Params.create()
    t1 = np.arange(0, 40, 0.1)
    m1, y1 = bench(t1)
    gaps = (30.0, 1e8)
    segments = [t1, t1 + 40 + gaps[0], t1 + 80 + gaps[0] + gaps[1]]
    stamps = np.concatenate([np.round(seg * NS).astype(np.int64) + 97_000_000
                             for seg in segments])  # 3 ms before the grid times
    model = np.concatenate([m1] * 3)
    sensor = np.concatenate([y1 + 5.0 * i for i in range(3)])  # drift changes in the gaps
    live = LiveObserver(p)
    jumps: list[str] = []
    live.on_jump = jumps.append
    t_live: list[int] = []
    drift: list[float] = []
    for s, m, y in zip(stamps.tolist(), model.tolist(), sensor.tolist()):
        out = live.tick(s)  # the clock arrives with the message (and jumps with it)
        live.on_model(s, m)
        live.on_sensor(s, y)
        t_live += out.t_ns
        drift += out.drift
    out = live.tick(int(stamps[-1]) + 50_000_000)
    t_live += out.t_ns
    drift += out.drift
    assert live.time_jumps == 0 and jumps == []
    smp = Sampler(p.sample_period, p.sensor_timeout, p.model_timeout)
    smp.extend(stamps, model, stamps, sensor)
    steps = smp.advance(int(stamps[-1]) + 50_000_000)
    ok = np.isfinite(steps.model)
    np.testing.assert_array_equal(t_live, steps.t_ns[ok])
    ref = replay_drift(p, stamps, model, stamps, sensor, int(stamps[-1]) + 50_000_000)
    np.testing.assert_allclose(drift, ref, rtol=0, atol=1e-9)
    # Per segment the steps 0.1 .. 40.0 s after its start (messages at 0.097 .. 39.997 s),
    # then (not for the last) the 4 steps 40.1 .. 40.4 s the last model value is held for
    # (model_timeout 0.5 s): nothing in the gaps, nothing lost around them.
    assert len(t_live) == 3 * 400 + 2 * 4
    assert abs(live.drift - (DRIFT + 10.0)) < 0.5


def test_update_validates_and_keeps_drift() -> None:
    live = LiveObserver(Params.create(initial_drift=3.0))
    before = live.params
    for bad in ({"a": 1.0}, {"tau": 5.5}, {"noise_ratio": 0}, {"sensor_timeout": -1},
                {"a": 0.5, "tau": 99.0}, {"sample_period": 0.2}, {"max_delay": 2.0}):
        with pytest.raises(ValueError):
            live.update(**bad)
        assert live.params == before and live.observer.a == 0.9  # nothing changed
    with pytest.raises(ValueError, match=r"\[0, 5\]"):
        live.update(tau=7.0)
    new = live.update(a=0.5, tau=0.3, noise_ratio=2, sensor_timeout=3)  # int accepted
    assert new.delay_steps == 3 and live.observer.delay_steps == 3
    assert live.observer.a == 0.5 and live.observer.noise_ratio == 2.0
    assert live.sampler.sensor_timeout_ns == 3 * NS
    assert live.drift == 3.0


def test_health_levels() -> None:
    live = LiveObserver(Params.create(drift_limit=10.0))
    h = live.health(NS)
    assert h.level == ERROR
    assert h.message == "no model input: no estimate; no sensor input: prediction only"
    assert h.values["model_age_s"] == h.values["sensor_age_s"] == "never"  # not "inf"
    for k in range(10, 31):  # model and sensor at 10 Hz for 2 s
        live.on_model(k * NS // 10, 50.0)
        live.on_sensor(k * NS // 10, 50.0)
    h = live.health(3 * NS)
    assert h.level == OK and h.message == "ok"
    # Keys carry their units.
    assert set(h.values) >= {"a", "tau_s", "delay_steps", "noise_ratio", "k1", "k2",
                             "drift_ppm", "drift_limit_ppm", "sample_period_s", "model_age_s",
                             "model_rate_hz", "sensor_age_s", "sensor_rate_hz",
                             "rejected_model", "rejected_sensor", "implausible_model",
                             "implausible_sensor", "time_jumps", "clock_jitter",
                             "valid_range_ppm", "hold_drift", "bad_steps"}
    assert h.values["model_age_s"] == "0" and h.values["valid_range_ppm"] == "[-500, 5000]"
    assert not any(k.endswith("_age") or k.endswith("_rate") for k in h.values)
    h = live.health(4 * NS)  # rate over the last second of node-clock time: none arrived
    assert float(h.values["model_rate_hz"]) == 0.0
    for k in range(31, 52):
        live.on_model(k * NS // 10, 50.0)
        live.on_sensor(k * NS // 10, math.nan)  # sensor reports invalid
    h = live.health(52 * NS // 10)
    assert float(h.values["model_rate_hz"]) == pytest.approx(21 / 1.2, rel=0.01)
    assert h.level == WARN and h.message == "sensor stale: prediction only"
    assert h.values["rejected_sensor"] == "21" and h.values["implausible_sensor"] == "0"
    h = live.health(7 * NS)  # model stale too
    assert h.level == ERROR
    assert h.message == "model stale: no estimate; sensor stale: prediction only"
    live.observer.reset(20.0)
    live.on_model(7 * NS, 1.0)
    live.on_sensor(7 * NS, 1.0)
    h = live.health(7 * NS)
    assert h.level == WARN and h.message == "|drift| 20 ppm > drift_limit"


def test_arrival_order_stamps_with_clock_before_each_input_and_equals_replay() -> None:
    """Sim time: /clock set to each message's log time just before it (play --clock), the
    messages handed over in a scrambled order and in batches (a lagging executor): stamps are
    the log times and the drift equals replay's step loop (the Sampler at log times)."""
    from drift_observer.ros.live import CLOCK, MODEL, SENSOR, ArrivalOrder

    rng = np.random.default_rng(3)
    p = Params.create()
    t = np.arange(0, 30, 0.01)
    tm = np.round((t + rng.normal(0, 0.002, t.size).clip(-0.004, 0.004)) * NS).astype(np.int64)
    tm[0] = 0  # the first model message exactly on a grid time
    tm.sort()
    model = 100.0 + 20.0 * (t % 8 > 4) - DRIFT + rng.normal(0, 1, t.size)
    ts = tm[::10] + 1_000_000  # sensor messages
    sensor = model[::10] + DRIFT + rng.normal(0, 1, ts.size)
    msgs = sorted([(int(a), MODEL, float(v)) for a, v in zip(tm, model)]
                  + [(int(a), SENSOR, float(v)) for a, v in zip(ts, sensor)])
    # Arrival sequence: clock = log time, the message, a clock tick part-way to the next one.
    events: list[tuple[int, float]] = []
    for i, (lt, kind, v) in enumerate(msgs):
        events += [(CLOCK, lt), (kind, v)]
        if i + 1 < len(msgs) and msgs[i + 1][0] > lt + 1:
            events.append((CLOCK, lt + (msgs[i + 1][0] - lt) // 2))
    live = LiveObserver(p)
    arr = ArrivalOrder(live)
    stamped: list[int] = []
    on_model, on_sensor = live.on_model, live.on_sensor
    live.on_model = lambda now, v: (stamped.append(now), on_model(now, v))[1]  # type: ignore
    live.on_sensor = lambda now, v: (stamped.append(now), on_sensor(now, v))[1]  # type: ignore
    got: list[float] = []
    n_est = 0
    i = 0
    while i < len(events):
        batch = [(k, rcv, v) for rcv, (k, v) in enumerate(events[i:i + 7], start=i)]
        i += 7
        rng.shuffle(batch)  # handed over in no particular order
        for k, rcv, v in batch:
            arr.add(k, rcv, v)
        est, out = arr.process()
        n_est += len(est)
        got += out.drift
    assert stamped == [m[0] for m in msgs]
    assert n_est == tm.size
    # Reference: replay's semantics (Sampler at the log times, all at once).
    s = Sampler(p.sample_period, p.sensor_timeout, p.model_timeout)
    s.extend(tm, model, ts, sensor)
    steps = s.advance(msgs[-1][0] - 1)  # the steps before the last clock value
    ref = replay_drift(p, tm, model, ts, sensor, msgs[-1][0] - 1)
    assert steps.t_ns[0] == 0
    np.testing.assert_allclose(np.array(got), ref, rtol=0, atol=1e-9)
    assert abs(got[-1] - DRIFT) < 3.0
    assert live.time_jumps == 0


# --------------------------------------------------------------------------- issue 8


def _feed(live: LiveObserver, k0: int, k1: int, model: float, sensor: float) -> list[float]:
    """Model and sensor at 10 Hz from step k0 to k1 (exclusive), ticking at each; drift out."""
    drift: list[float] = []
    for k in range(k0, k1):
        live.on_model(k * NS // 10, model)
        live.on_sensor(k * NS // 10, sensor)
        drift += live.tick(k * NS // 10).drift
    return drift


def test_extreme_finite_inputs_are_rejected_and_cannot_poison_the_drift() -> None:
    """Issue 8.1: 2 s of model 1e308 / sensor -1e308 used to leave drift NaN for good
    (health still "ok"). Now they are no samples (counted per input), no estimate, the
    diagnostics warn, and the drift stays finite and keeps converging."""
    live = LiveObserver(Params.create(initial_drift=0.0))
    _feed(live, 1, 50, 70.0, 100.0)
    before = live.drift
    assert 0 < before < 31
    live.health(5 * NS)  # a report: what follows counts since
    for k in range(50, 70):
        assert live.on_model(k * NS // 10, 1e308) is None  # no estimate
        live.on_sensor(k * NS // 10, -1e308)
        assert live.tick(k * NS // 10).drift == []  # no model value: no step
    c = live.sampler.counters
    assert (c.rejected_model, c.implausible_model) == (20, 20)
    assert (c.rejected_sensor, c.implausible_sensor) == (20, 20)
    assert live.drift == before
    h = live.health(7 * NS)
    assert h.level == ERROR  # no model sample for 2 s
    assert h.message == (
        "model stale: no estimate; sensor stale: prediction only; "
        "20 model value(s) outside valid_range [-500, 5000] ppm rejected; "
        "20 sensor value(s) outside valid_range [-500, 5000] ppm rejected")
    assert h.values["implausible_model"] == "20"
    drift = _feed(live, 70, 200, 70.0, 100.0)
    assert all(math.isfinite(d) for d in drift) and abs(live.drift - 30.0) < 0.5
    h = live.health(20 * NS)
    assert h.level == OK and h.message == "ok"  # the warning is about new rejections
    # The boundaries themselves are plausible; a custom range moves them.
    assert live.estimate(5000.0) == 5000.0 + live.drift and live.estimate(5000.1) is None
    wide = LiveObserver(Params.create(valid_range=[-1e6, 1e6]))
    assert wide.on_model(NS, 2e5) == 2e5


class _Poisoned(EventObserver):
    """A filter whose state turns non-finite on the steps listed in ``bad`` (a stand-in
    for any overflow the estimator might meet)."""

    def __init__(self, bad: set[int], **kw: float) -> None:
        super().__init__(**kw)  # type: ignore[arg-type]
        self.bad = bad
        self.poisoned = False

    def step(self, model: float, sensor: float | None = None) -> float:
        theta = super().step(model, sensor)
        self.poisoned = self.steps in self.bad
        return math.inf if self.poisoned else theta

    @property
    def state(self) -> tuple[float, float]:
        theta, xf = super().state
        return (math.inf, math.nan) if self.poisoned else (theta, xf)

    def reset(self, initial_drift: float | None = None) -> None:
        self.poisoned = False
        super().reset(initial_drift)


def test_a_non_finite_step_is_never_published_and_the_drift_stays_good() -> None:
    live = LiveObserver(Params.create())
    live.observer = _Poisoned({30, 31}, a=0.9, delay_steps=8, noise_ratio=1.0,
                              max_delay_steps=50)
    drift = _feed(live, 1, 30, 70.0, 100.0)
    good = live.drift
    assert len(drift) == 29
    live.health(3 * NS)
    out = live.tick(3 * NS)  # nothing due
    live.on_model(3 * NS, 70.0)
    live.on_sensor(3 * NS, 100.0)
    out = live.tick(31 * NS // 10)  # steps 30 (poisoned) and 31 (poisoned again)
    assert live.bad_steps == 2 and out.drift == [] and out.aligned == []
    assert live.drift == good  # back to the last good value, delay line restarted
    assert not live.observer.initialized
    h = live.health(31 * NS // 10)
    assert h.level == ERROR
    assert h.message == ("2 filter step(s) not finite: not published, drift kept at the last "
                         "good value")
    drift = _feed(live, 32, 80, 70.0, 100.0)
    assert all(math.isfinite(d) for d in drift) and len(drift) == 48


def test_clock_jitter_is_no_reset_and_matches_the_clean_clock() -> None:
    """Issue 8.5: a clock that steps back 1 ns after every tick used to reset the state on
    every message (no drift output). Now a step back up to clock_jump_threshold is jitter:
    the same steps and drift as the clean clock; only a larger one resets."""
    def run(jitter: bool) -> tuple[LiveObserver, list[int], list[float], list[int]]:
        live = LiveObserver(Params.create())
        backs: list[int] = []
        live.on_jitter = backs.append
        arr = ArrivalOrder(live)
        rcv = 0
        for k in range(1, 301):  # 30 s, model + sensor every 100 ms, clock first
            t = k * NS // 10 + 3_000_000
            for kind, value in ((CLOCK, t), (MODEL, 70.0), (SENSOR, 100.0)):
                arr.add(kind, rcv, value)
                rcv += 1
            if jitter:
                arr.add(CLOCK, rcv, t - 1)
                rcv += 1
        _, out = arr.process()
        return live, out.t_ns, out.drift, backs

    _, t_ref, d_ref, _ = run(False)
    live, t, d, backs = run(True)
    assert live.time_jumps == 0 and live.clock_jitter == 300 and backs == [1] * 300
    assert t == t_ref and d == d_ref and len(d) == 299
    assert abs(live.drift - 30.0) < 0.1
    # clock_jump_threshold 0: every step back is a jump (the old behaviour, on request).
    strict = LiveObserver(Params.create(clock_jump_threshold=0.0))
    strict.tick(2 * NS)
    strict.tick(2 * NS - 1)
    assert strict.time_jumps == 1 and strict.last_jump == "clock went back 0.000 s"
    # The threshold changes at runtime.
    live.update(clock_jump_threshold=0.5)
    live.tick(live.now_ns - 600_000_000)  # type: ignore[operator]
    assert live.time_jumps == 1


def test_invalid_clock_messages_are_counted_and_diagnosed() -> None:
    from drift_observer.ros.live import ClockMonitor

    live = LiveObserver(Params.create(), sim_time=True)
    assert live.clock is not None
    h = live.health(None, wall_ns=0)
    assert h.level == ERROR
    assert h.message == "waiting for /clock (use_sim_time is true): no filter steps"
    assert h.values["clock_s"] == "never" and h.values["clock_msgs"] == "0"
    clock: ClockMonitor = live.clock
    assert clock.accept(-10, 0, wall_ns=0) is None
    assert clock.accept(5, 1_000_000_000, wall_ns=0) is None
    assert clock.invalid == 2 and clock.last_invalid == "sec=5 nanosec=1000000000"
    assert clock.accept(3, 5, wall_ns=10) == 3 * NS + 5
    live.tick(3 * NS + 5, inclusive=False)
    live.on_model(3 * NS + 5, 50.0)
    live.on_sensor(3 * NS + 5, 50.0)
    h = live.health(None, wall_ns=NS)
    assert h.level == WARN
    assert h.message == "2 invalid /clock message(s) ignored (last: sec=5 nanosec=1000000000)"
    assert h.values["clock_invalid"] == "2" and h.values["clock_s"] == "3.000000005"
    # The clock stops (a paused player, a dead publisher): said after CLOCK_STOPPED_S.
    from drift_observer.ros.live import CLOCK_STOPPED_S

    h = live.health(None, wall_ns=10 + round((CLOCK_STOPPED_S + 1) * NS))
    assert h.level == WARN and h.message == "clock stopped: /clock has not advanced for 4 s"
    clock.accept(3, 5, wall_ns=20 * NS)  # the same value again is no advance
    assert clock.stopped_s(20 * NS) == pytest.approx(20.0, abs=1e-6)
    clock.accept(4, 0, wall_ns=20 * NS)
    assert clock.stopped_s(20 * NS) == 0.0


def test_throttle_lets_one_line_through_per_period_and_counts_the_rest() -> None:
    from drift_observer.ros.live import Throttle

    th = Throttle(10.0)
    got = [th("jitter", i * NS // 10) for i in range(300)]  # 30 s of one warning per 0.1 s
    assert [i for i, g in enumerate(got) if g is not None] == [0, 100, 200]
    assert [g for g in got if g is not None] == [0, 99, 99]
    assert th("jump", 0) == 0 and th.emitted == {"jitter": 3, "jump": 1}


# --------------------------------------------------------------------------- issue 11


def test_hold_drift_holds_theta_and_keeps_estimates() -> None:
    live = LiveObserver(Params.create())
    _feed(live, 1, 40, 70.0, 100.0)
    held = live.drift
    updates = live.observer.updates
    live.update(hold_drift=True)
    drift = _feed(live, 40, 80, 50.0, 100.0)  # the sensor says the drift moved to 50
    assert drift == [held] * 40 and live.observer.updates == updates
    assert live.on_model(8 * NS, 50.0) == 50.0 + held  # estimates keep flowing
    h = live.health(8 * NS)
    assert h.level == WARN and h.message == "drift held (hold_drift is true): no sensor updates"
    assert h.values["hold_drift"] == "true"
    live.update(hold_drift=False)
    drift = _feed(live, 81, 200, 50.0, 100.0)
    assert abs(drift[-1] - 50.0) < 0.5 and live.health(20 * NS).message == "ok"
    with pytest.raises(ValueError, match=r"^hold_drift must be true or false \(bool\), got a "
                                         r"string: 'yes'$"):
        live.update(hold_drift="yes")


def test_reset_returns_theta_to_initial_drift_and_clears_the_delay_line() -> None:
    live = LiveObserver(Params.create(initial_drift=4.0))
    _feed(live, 1, 40, 70.0, 100.0)
    assert live.observer.initialized and abs(live.drift - 4.0) > 10
    before = live.drift
    text = live.reset()
    assert text == (f"drift {before:g} -> 4 ppm (initial_drift); delay line and start-up "
                    "state cleared; drift_std restarted")
    assert live.drift == 4.0 and not live.observer.initialized
    drift = _feed(live, 40, 41, 70.0, 100.0)  # stepping goes on from the new start
    assert len(drift) == 1 and live.observer.initialized


def test_initial_drift_ratio_at_start_and_reset_not_after_a_checkpoint() -> None:
    """``initial_drift_ratio`` raises θ̂'s start variance at a start without a checkpoint
    and on ``~/reset`` (a runtime change counts from the next reset); a restored θ̂ starts
    with the steady-state P; a change of another parameter keeps P (the start goes on)."""
    p = Params.create(initial_drift=4.0, initial_drift_ratio=100.0)
    live = LiveObserver(p)
    cov = live.pipeline.covariance
    assert not cov.steady and cov.p11 == pytest.approx(cov.steady_p[0] + 100.0)
    _feed(live, 1, 5, 70.0, 100.0)
    p11 = live.pipeline.covariance.p11
    live.update(drift_limit=300.0)  # not a or noise_ratio: P kept
    assert live.pipeline.covariance.p11 == p11 and not live.pipeline.covariance.steady
    live.update(initial_drift_ratio=7.0)
    live.reset()
    cov = live.pipeline.covariance
    assert cov.p11 == pytest.approx(cov.steady_p[0] + 7.0) and live.drift == 4.0
    restored = LiveObserver(p, initial_drift=12.0)
    assert restored.pipeline.covariance.steady and restored.drift == 12.0
    assert LiveObserver(p.replace(initial_drift_ratio=0.0)).pipeline.covariance.steady


def test_read_only_parameters_are_checked_in_one_place() -> None:
    from drift_observer.core.params import READ_ONLY

    map_read_only = {"drift_map.enabled", "drift_map.speed_breakpoints",
                     "drift_map.fuel_breakpoints", "drift_map.file", "drift_map.process_var",
                     "drift_map.measurement_var", "drift_map.initial_var", "drift_map.max_var",
                     "drift_map.init_weight", "drift_map.steady_tol", "drift_map.settle_tol",
                     "drift_map.speed_range", "drift_map.fuel_range"}
    assert {"sample_period", "max_delay", "valid_range"} | map_read_only == READ_ONLY
    live = LiveObserver(Params.create())
    for name, value in (("sample_period", 0.2), ("max_delay", 2.0),
                        ("valid_range", [0.0, 10.0]), ("drift_map.enabled", True),
                        ("drift_map.speed_breakpoints", [1.0, 2.0]),
                        ("drift_map.file", "m.yaml")):
        with pytest.raises(ValueError, match=f"^{name} is read-only: it is set at start-up "
                                             "only$"):
            live.update(**{name: value})
    live.update(sample_period=0.1)  # its own value is no change
