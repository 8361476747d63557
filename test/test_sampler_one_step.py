"""The sampler's one-step path (the node's tick: :meth:`Sampler.advance` producing one step, in
plain Python) gives what its vectorised path gives for the same messages: the held model and
sensor values, the samples with their steps and every counter; :meth:`Sampler.due` says
exactly when an advance has a step to produce."""

from __future__ import annotations

import math

import numpy as np

from drift_observer.core.sampling import OperatingPointSampler, Sampler

P = 100_000_000  # 0.1 s


def _messages(seed: int) -> list[tuple[int, str, float]]:
    """Model at ~50 Hz, sensor at ~7 Hz (jittered, some on grid times, invalid and
    implausible values, a silence longer than the timeouts), speed at ~10 Hz."""
    rng = np.random.default_rng(seed)
    out: list[tuple[int, str, float]] = []
    t0 = 10**12  # on the grid: every fifth model message is stamped on a grid time
    for i in range(3000):
        t = t0 + i * 20_000_000 + (0 if i % 5 == 0 else int(rng.integers(1, 5_000_000)))
        if 1200 <= i < 1300:  # 2 s without a model or a sensor message
            continue
        out.append((t, "model", float(rng.normal(400.0, 5.0))))
        if i % 7 == 3:
            v = float(rng.normal(410.0, 5.0))
            v = math.nan if i % 91 == 3 else 9e9 if i % 133 == 3 else v
            out.append((t + (0 if i % 5 == 0 else int(rng.integers(1, 3_000_000))), "sensor", v))
        if i % 5 == 1:
            out.append((t + 1_000, "speed", float(rng.normal(2000.0, 300.0))))
    return out


def _run(batch: int) -> tuple[list[list[float]], dict[str, int]]:
    sampler = Sampler(0.1, 0.3, 0.25, valid_range=(-500.0, 5000.0))
    ops = OperatingPointSampler(0.25)
    rows: list[list[float]] = []

    def take(t: int) -> None:
        due = sampler.due(t, inclusive=False)
        steps = sampler.advance(t, inclusive=False)
        assert due == (steps.t_ns.size > 0)
        sp, _ = ops.hold(steps.t_ns)
        for k in range(steps.t_ns.size):
            own = steps.samples.step == k
            rows.append([float(steps.t_ns[k]), float(steps.model[k]), float(steps.sensor[k]),
                         float(sp[k]), *steps.samples.t_ns[own].tolist(),
                         *steps.samples.values[own].tolist()])

    messages = _messages(3)
    for i, (t, kind, v) in enumerate(messages):
        if i % batch == 0:
            take(t)
        if kind == "model":
            sampler.add_model(t, v)
        elif kind == "sensor":
            sampler.add_sensor(t, v)
        else:
            ops.add_speed(t, v)
    take(messages[-1][0] + P)
    return rows, dict(vars(sampler.counters))


def test_one_step_advances_equal_batch_advances() -> None:
    one, c_one = _run(1)
    many, c_many = _run(400)
    assert len(one) > 500
    assert [len(r) for r in one] == [len(r) for r in many]
    np.testing.assert_array_equal(np.concatenate([np.array(r) for r in one]),
                                  np.concatenate([np.array(r) for r in many]))
    assert c_one == c_many
    assert c_one["rejected_sensor"] > 0 and c_one["implausible_sensor"] > 0
    held = np.array([r[2] for r in one])
    assert np.isnan(held).any() and np.isfinite(held).sum() > 300  # timeouts, and values


def test_due_is_what_advance_does() -> None:
    s = Sampler(0.1, 1.0)
    assert not s.due(10**12) and s.next_step_ns == math.inf
    s.add_model(10**12 + 1, 1.0)  # the first step is the first grid time at or after it
    g = 10**12 + P
    assert s.next_step_ns == g
    assert not s.due(g, inclusive=False) and s.due(g, inclusive=True)
    assert s.due(g + 1, inclusive=False)
    assert s.advance(g, inclusive=False).t_ns.size == 0
    assert s.advance(g + 1, inclusive=False).t_ns.tolist() == [g]
    assert s.next_step_ns == g + P and not s.due(g + P - 1) and s.due(g + P)
    s.reset()
    assert s.next_step_ns == math.inf
