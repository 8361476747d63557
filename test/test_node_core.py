"""The node's ROS-free core (LiveObserver): steps, clock jumps, runtime retune, health."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift_observer.estimator import DriftObserver
from drift_observer.live import ERROR, OK, WARN, LiveObserver, forward_jump_ns
from drift_observer.params import Params
from drift_observer.sampling import Sampler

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


def test_converges_and_matches_offline_replay() -> None:
    p = Params.create()
    live = LiveObserver(p)
    t = np.arange(0, 60, 0.1)
    model, sensor = bench(t)
    stamps = [round(x * NS) + 3_000_000 for x in t]  # messages 3 ms after the grid times
    drift = []
    for s, m, y in zip(stamps, model, sensor):
        est = live.on_model(s, float(m))
        assert est == pytest.approx(m + live.drift)
        live.on_sensor(s, float(y))
        out = live.tick(s + 50_000_000)  # timer ticks between messages
        drift += out.drift
        assert len(out.drift) == len(out.aligned) == len(out.t_ns)
    assert abs(live.drift - DRIFT) < 0.05
    # The same messages through one Sampler + DriftObserver.run: identical steps and drift.
    smp = Sampler(p.sample_period, p.sensor_timeout, p.model_timeout)
    smp.extend(stamps, model, stamps, sensor)
    steps = smp.advance(stamps[-1] + 50_000_000)
    ref = DriftObserver(0.9, p.delay_steps, 1.0, max_delay_steps=p.max_delay_steps)
    np.testing.assert_allclose(drift, ref.run(steps.model, steps.sensor).drift, rtol=0, atol=1e-9)


def test_model_nan_gives_nan_estimate_and_no_step() -> None:
    live = LiveObserver(Params.create())
    assert math.isnan(live.on_model(NS, math.nan))
    assert live.tick(2 * NS).drift == []
    assert live.sampler.counters.rejected_model == 1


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
    assert live.time_jumps == 1 and "back" in jumps[0]
    assert live.drift == theta and not live.observer.initialized
    out = live.tick(4 * NS // 10)
    assert out.t_ns == [3 * NS // 10, 4 * NS // 10] and live.observer.initialized
    # A tick earlier than the previous tick is a jump too.
    live.tick(2 * NS // 10)
    assert live.time_jumps == 2


def test_forward_jump_resets() -> None:
    p = Params.create()
    live = LiveObserver(p)
    live.on_model(NS, 1.0)
    live.tick(NS)
    live.tick(NS + forward_jump_ns(p.sample_period) // 2)
    assert live.time_jumps == 0
    live.tick(10 * NS + forward_jump_ns(p.sample_period))
    assert live.time_jumps == 1 and "forward" in live.last_jump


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
    assert h.level == ERROR and "no model input" in h.message
    for k in range(10, 31):  # model and sensor at 10 Hz for 2 s
        live.on_model(k * NS // 10, 50.0)
        live.on_sensor(k * NS // 10, 50.0)
    h = live.health(3 * NS)
    assert h.level == OK and h.message == "ok"
    assert set(h.values) >= {"a", "tau", "delay_steps", "noise_ratio", "k1", "k2", "drift",
                             "model_age", "model_rate", "sensor_age", "sensor_rate",
                             "rejected_model", "rejected_sensor", "time_jumps"}
    h = live.health(4 * NS)  # rate over the last second of node-clock time: none arrived
    assert float(h.values["model_rate"]) == 0.0
    for k in range(31, 52):
        live.on_model(k * NS // 10, 50.0)
        live.on_sensor(k * NS // 10, math.nan)  # sensor reports invalid
    h = live.health(52 * NS // 10)
    assert float(h.values["model_rate"]) == pytest.approx(21 / 1.2, rel=0.01)
    assert h.level == WARN and "sensor stale: prediction only" in h.message
    assert h.values["rejected_sensor"] == "21"
    h = live.health(7 * NS)  # model stale too
    assert h.level == ERROR and "model stale" in h.message
    live.observer.reset(20.0)
    live.on_model(7 * NS, 1.0)
    live.on_sensor(7 * NS, 1.0)
    h = live.health(7 * NS)
    assert h.level == WARN and "drift_limit" in h.message
