"""The shared step loop (drift_observer.core.pipeline) against hand-written references."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from _reference_kf import reference_filter

from drift_observer.core.drift_map import DriftMap, MapLearner
from drift_observer.core.drift_std import DriftStd, StepEvent
from drift_observer.core.estimator import DriftObserver
from drift_observer.core.params import Params
from drift_observer.core.pipeline import MapOptions, StepPipeline

SBP = (1000.0, 2000.0, 3000.0)
FBP = (5.0, 25.0, 45.0)
P = 100_000_000  # 0.1 s


def inputs(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    model = 100.0 + rng.normal(0.0, 1.0, n)
    model[rng.random(n) < 0.03] = np.nan  # steps without a model value
    sensor = 130.0 + rng.normal(0.0, 2.0, n)
    sensor[:50] = np.nan  # warm-up
    sensor[rng.random(n) < 0.05] = np.nan
    speed = np.where(np.arange(n) < n // 2, 2000.0, 3000.0) + rng.normal(0.0, 3.0, n)
    fuel = np.full(n, 25.0) + rng.normal(0.0, 0.1, n)
    return {"t": np.arange(n, dtype=np.int64) * P, "model": model, "sensor": sensor,
            "speed": speed, "fuel": fuel}


def test_steps_equal_a_hand_loop_of_the_parts() -> None:
    """drift, aligned (eq. 26), drift_std and map value per step equal the parts looped by
    hand: skip a step without a model value; θ̂ of the independent per-sample Kalman filter
    (test/_reference_kf.py: the warm-up and the dropouts make P grow, DESIGN §12), u + theta,
    DriftStd.step, MapLearner.run one step at a time with the sensor value only where it
    updated θ̂ (and drift_std's warm-up as the combination's)."""
    x = inputs(1500)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    got = pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])

    valid = np.isfinite(x["model"])
    mv_ = x["model"][valid]
    fin = np.isfinite(x["sensor"]) & valid
    trace: list = []
    kf = reference_filter(x["t"][valid], mv_, x["t"][fin], x["sensor"][fin], 0.9, 1.0, 8, P,
                          trace=trace)
    delayed = np.concatenate((np.full(8, mv_[0]), mv_))[: mv_.size]  # u_k = m_{k-d}, padded
    ds = DriftStd(0.9, 1.0)
    dm = DriftMap(SBP, FBP)
    lr = MapLearner(dm, a=0.9, delay_steps=8)
    lr.combine_warmup = ds.warmup_updates  # θ̂'s start transient, out of λ's evidence (eq. C)
    ref: dict[str, list[float]] = {"t": [], "drift": [], "aligned": [], "std": [], "map": []}
    before = 0.0
    rows = zip(*(x[k][valid].tolist() for k in ("t", "sensor", "speed", "fuel")),
               kf.tolist(), delayed.tolist(), trace)
    for t, y, s, f, theta, u, tr in rows:
        updated = y == y
        mv = lr.run(np.array([theta]), np.array([u]),
                    np.array([y if updated else math.nan]), np.array([s]), np.array([f]))[0]
        ref["t"].append(t)
        ref["drift"].append(theta)
        ref["aligned"].append(u + theta)
        ev = None if tr is None else StepEvent(*tr)  # the filter's own P00 off the steady path
        ref["std"].append(ds.step(before, theta, updated, ev))
        ref["map"].append(float(mv[0]))
        before = theta
    np.testing.assert_array_equal(got.t_ns, ref["t"])
    np.testing.assert_allclose(got.drift, ref["drift"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.aligned, ref["aligned"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.drift_std, ref["std"], rtol=1e-9, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(got.map_value, ref["map"], rtol=0, atol=1e-9, equal_nan=True)
    assert pipe.learner is not None
    assert pipe.learner.counters == lr.counters
    assert pipe.learner.learned_steps > 500
    np.testing.assert_allclose(pipe.learner.map.values, dm.values, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("with_map", [False, True])
def test_chunked_equals_one_call(with_map: bool) -> None:
    x = inputs(2000, seed=1)

    def make() -> StepPipeline:
        return StepPipeline.from_params(
            Params(), drift_map=DriftMap(SBP, FBP) if with_map else None)

    one = make().run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    pipe = make()
    cuts = [0, 1, 2, 17, 400, 401, 1200, 2000]
    parts = [pipe.run_steps(*(x[k][a:b] for k in ("t", "model", "sensor", "speed", "fuel")))
             for a, b in itertools.pairwise(cuts)]
    for field in ("t_ns", "drift", "aligned", "drift_std", "map_value"):
        got = np.concatenate([getattr(p, field) for p in parts])
        np.testing.assert_allclose(got, getattr(one, field), rtol=1e-12, atol=1e-9,
                                   equal_nan=True, err_msg=field)


def test_hold_keeps_theta_and_predicts() -> None:
    x = inputs(400)
    pipe = StepPipeline.from_params(Params())
    pipe.run_steps(x["t"][:200], x["model"][:200], x["sensor"][:200])
    theta = pipe.drift
    std = pipe.drift_std.value
    pipe.hold = True
    out = pipe.run_steps(x["t"][200:], x["model"][200:], x["sensor"][200:])
    assert np.all(out.drift == theta)  # A's theta row is [1, 0]: held exactly
    assert pipe.observer.updates == np.count_nonzero(
        np.isfinite(x["sensor"][:200]) & np.isfinite(x["model"][:200]))
    assert np.all(np.diff(out.drift_std) > 0) and out.drift_std[0] > std  # uncertainty grows


def test_learning_from_the_sensor_at_a_tiny_noise_ratio() -> None:
    """Warm-up (sensor NaN) at a steady operating point: nothing is learned. Then at
    noise_ratio 1e-5 θ̂ gets less than half way in 150 steps, yet the map learns the 40 ppm the
    sensor shows at the point (the 0.2 learner waited for θ̂ to settle: nothing)."""
    n = 300
    t = np.arange(n, dtype=np.int64) * P
    model = np.full(n, 100.0)
    sensor = np.full(n, 140.0)
    sensor[:150] = np.nan
    pipe = StepPipeline.from_params(Params.create(noise_ratio=1e-5),
                                    drift_map=DriftMap(SBP, FBP))
    lr = pipe.learner
    assert lr is not None
    pipe.run_steps(t[:150], model[:150], sensor[:150], np.full(150, 2000.0), np.full(150, 25.0))
    assert lr.learned_steps == 0 and math.isnan(lr.map.values[1, 1])
    pipe.run_steps(t[150:], model[150:], sensor[150:], np.full(150, 2000.0), np.full(150, 25.0))
    assert abs(pipe.drift) < 20.0  # far from settled at 40
    assert lr.learned_steps > 100
    assert lr.map.values[1, 1] == pytest.approx(40.0, abs=1.0)


def test_estimates_use_the_last_step_at_or_before_and_fall_back() -> None:
    """A model message stamped t uses the steps t_k <= t (a tie counts as before: θ̂ₖ|ₖ)."""
    x = inputs(600)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    lr = pipe.learner
    assert lr is not None
    batch = pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    # Messages before, at and between steps.
    tm = np.array([-5, 0, 1, batch.t_ns[200], batch.t_ns[200] + 1, batch.t_ns[-1] + 7])
    m = np.full(tm.size, 50.0)
    est, est_map = pipe.estimates(batch, tm, m)
    j = np.searchsorted(batch.t_ns, tm, side="right") - 1
    assert j[3] == 200 and j[2] == 0  # at a step: that step's θ̂
    theta = np.where(j >= 0, batch.drift[np.maximum(j, 0)], batch.drift_before)
    np.testing.assert_allclose(est, 50.0 + theta)
    mv = np.where(j >= 0, batch.map_value[np.maximum(j, 0)], batch.map_value_before)
    np.testing.assert_allclose(est_map, np.where(np.isfinite(mv), 50.0 + mv, 50.0 + theta))
    assert np.isnan(mv[0]) and np.isfinite(mv[-1])  # first: before any step -> fallback
    assert lr.fallback_estimates >= 2 and lr.map_estimates >= 2
    # The scalar form after the last step gives the last entry.
    e1, e2 = pipe.estimate(50.0)
    assert (e1, e2) == (est[-1], est_map[-1])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -5.0])
def test_bad_operating_point_no_learning_and_fallback(bad: float) -> None:
    n = 400
    t = np.arange(n, dtype=np.int64) * P
    sensor = np.full(n, 140.0)
    model = np.full(n, 100.0)
    speed = np.full(n, 2000.0)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    lr = pipe.learner
    assert lr is not None
    pipe.run_steps(t[:200], model[:200], sensor[:200], speed[:200], np.full(200, 25.0))
    assert lr.learned_steps > 0
    speed[200:] = bad
    before = lr.map.values.copy()
    invalid = lr.invalid_op_steps
    out = pipe.run_steps(t[200:], model[200:], sensor[200:], speed[200:], np.full(200, 25.0))
    # Only the one node seen before learns (from the sensor's memory of it); no other starts.
    assert lr.map.coverage == pytest.approx(1 / 9)
    assert lr.map.values[1, 1] == pytest.approx(before[1, 1], abs=0.5)
    assert lr.invalid_op_steps - invalid >= 200 - lr.block_steps - pipe.observer.delay_steps
    assert np.isnan(out.map_value).all()
    _, est_map = pipe.estimate(100.0)
    assert est_map == 100.0 + pipe.drift  # the documented fallback
    assert lr.fallback_estimates == 1


def test_learning_off_freezes_but_estimates_use_the_map() -> None:
    x = inputs(800)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP),
                                    map_options=MapOptions(learning=False))
    lr = pipe.learner
    assert lr is not None
    out = pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    assert lr.learned_steps == 0 and lr.frozen_steps > 0
    assert np.isnan(out.map_value).all()  # an empty map stays empty


def test_retune_validates_everything_first() -> None:
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    lr = pipe.learner
    assert lr is not None
    with pytest.raises(ValueError, match="noise_ratio"):
        pipe.retune(a=0.5, noise_ratio=0.0)
    assert pipe.observer.a == 0.9 and lr.a == 0.9
    with pytest.raises(ValueError, match="drift_std_window"):
        pipe.retune(a=0.5, drift_std_window=1)
    assert pipe.observer.a == 0.9
    pipe.retune(a=0.8, delay_steps=5, noise_ratio=0.5)
    assert (pipe.observer.a, pipe.observer.delay_steps, pipe.observer.noise_ratio) == (0.8, 5, 0.5)
    assert lr.a == 0.8 and lr.delay_steps == 5


def test_checkpoint_is_json_and_restores_the_map() -> None:
    x = inputs(1500)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    text = json.dumps(pipe.to_checkpoint(), allow_nan=False)  # strict JSON: NaN as null
    doc = json.loads(text)
    assert doc["drift"] == pipe.drift
    fresh = StepPipeline.from_params(Params(), initial_drift=doc["drift"],
                                     drift_map=DriftMap(SBP, FBP))
    fresh.restore_map(doc["drift_map"])
    assert fresh.restore_drift_std(doc["drift_std"])
    assert pipe.learner is not None and fresh.learner is not None
    np.testing.assert_allclose(fresh.learner.map.values, pipe.learner.map.values,
                               equal_nan=True)
    assert fresh.learner.counters == pipe.learner.counters
    # λ's evidence (eq. C) goes with the map: the restored map estimate is weighed as before
    assert pipe.learner._weight.has_evidence
    assert fresh.learner.combine_weight == pipe.learner.combine_weight
    assert fresh.learner._weight.seen == pipe.learner._weight.seen
    # the last step may be an event step (P00 a hair above p1); the restored filter's P
    # starts at the steady state, so its band is the steady one
    assert fresh.drift_std.value == pytest.approx(pipe.drift_std.value, rel=1e-4)
    other = StepPipeline.from_params(Params(), drift_map=DriftMap((1000.0, 3000.0), FBP))
    with pytest.raises(ValueError, match="grid differs"):
        other.restore_map(doc["drift_map"])
    assert other.learner is not None and other.learner.map.coverage == 0.0


def test_checkpoint_of_the_map_refuses_edited_combination_sums() -> None:
    x = inputs(1500)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    doc = json.loads(json.dumps(pipe.to_checkpoint(), allow_nan=False))["drift_map"]
    old = {k: v for k, v in doc.items() if k != "combine"}  # a checkpoint of 0.3
    fresh = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    fresh.restore_map(old)
    assert fresh.learner is not None and fresh.learner.combine_weight == 1.0  # used at once
    assert doc["combine_form"] == 2 and pipe.learner is not None
    assert pipe.learner._weight.has_evidence
    earlier = {k: v for k, v in doc.items() if k != "combine_form"}  # lagged sums
    fresh = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    fresh.restore_map(earlier)  # the map comes back, the sums (of another quantity) do not
    assert fresh.learner is not None and fresh.learner.map.coverage == pipe.learner.map.coverage
    assert not fresh.learner._weight.has_evidence and fresh.learner._weight.seen == 0
    assert fresh.learner.combine_weight == 1.0  # a map with learned nodes, used at once
    for bad in ([1.0, 2.0], [1.0, -2.0, 3.0, 4.0, 5], [1.0, 2.0, None, 4.0, 5],
                [1.0, 2.0, 3.0, 4.0, 5.5], "12345", [True, 2.0, 3.0, 4.0, 5]):
        fresh = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
        with pytest.raises(ValueError, match="combine"):
            fresh.restore_map({**doc, "combine": bad})
        assert fresh.learner is not None and fresh.learner.map.coverage == 0.0


@pytest.mark.parametrize("one_step", [False, True])
def test_a_refused_step_never_reaches_the_map(one_step: bool) -> None:
    """A model value the observer refuses (its filter input u is NaN) drops that block of the
    learner, counted in numeric_skips; the map stays finite and learned (it was wiped)."""
    x = inputs(3000)
    x["model"] = np.nan_to_num(x["model"], nan=100.0)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    pipe.run_steps(x["t"][:2000], x["model"][:2000], x["sensor"][:2000], x["speed"][:2000],
                   x["fuel"][:2000])
    lr = pipe.learner
    assert lr is not None
    learned, skips = lr.map.learned.copy(), lr.numeric_skips
    assert learned.any() and pipe.observer.rejected_steps == 0
    x["model"][2100] = 1e306
    cols = [x[k][2000:] for k in ("t", "model", "sensor", "speed", "fuel")]
    if one_step:
        mv = np.concatenate([pipe.run_steps(*(c[i:i + 1] for c in cols)).map_value
                             for i in range(1000)])
    else:
        mv = pipe.run_steps(*cols).map_value
    assert pipe.observer.rejected_steps == 1
    assert lr.numeric_skips == skips + 1
    assert (lr.map.learned >= learned).all()
    assert np.isfinite(lr.map.values[lr.map.learned]).all()
    assert np.isfinite(mv).all()


def test_time_jump_puts_the_bands_filter_back_to_steady() -> None:
    """After a time jump the filter's P is the steady one, and so is drift_std's copy of it
    (the band's error model follows the filter's actual gains)."""
    x = inputs(1000)
    x["sensor"][600:700] = np.nan  # an outage: P grows off the steady state
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    pipe.run_steps(x["t"][:650], x["model"][:650], x["sensor"][:650], x["speed"][:650],
                   x["fuel"][:650])
    model = pipe.drift_std._model
    assert model.p != list(model.steady_p)
    pipe.time_jump()
    assert model.p == list(model.steady_p)


def test_reset_and_reset_map_and_time_jump() -> None:
    x = inputs(1000)
    pipe = StepPipeline.from_params(Params(), drift_map=DriftMap(SBP, FBP))
    pipe.run_steps(x["t"], x["model"], x["sensor"], x["speed"], x["fuel"])
    lr = pipe.learner
    assert lr is not None and lr.map.coverage > 0
    pipe.time_jump()
    assert not pipe.observer.initialized and pipe.drift != 0.0 and lr.map.coverage > 0
    pipe.reset(5.0)
    assert pipe.drift == 5.0 and math.isnan(pipe.drift_std.value) and lr.map.coverage > 0
    assert pipe.reset_map() and lr.map.coverage == 0.0 and math.isnan(pipe.map_value)
    assert not StepPipeline.from_params(Params()).reset_map()


def test_combination_leaves_out_the_observers_start_transient() -> None:
    """λ (eq. C of MapLearner) takes no evidence from θ̂'s start transient: the learner's
    warm-up is drift_std's (after a retune too); through it λ is 0 for a map that started
    empty (what it learns meanwhile comes from θ̂'s own samples) and 1 for one that has learned
    nodes (a reset of θ̂ starts the warm-up again)."""
    x = inputs(1000)
    pipe = StepPipeline.from_params(Params.create(noise_ratio=2e-4), drift_map=DriftMap(SBP, FBP))
    lr = pipe.learner
    assert lr is not None
    assert lr.combine_warmup == pipe.drift_std.warmup_updates > 300
    pipe.retune(noise_ratio=1.0)
    assert lr.combine_warmup == pipe.drift_std.warmup_updates
    pipe.retune(noise_ratio=2e-4)
    warm = lr.combine_warmup
    n = 32 * (warm // 32)  # whole blocks, all inside the warm-up
    pipe.run_steps(x["t"][:n], x["model"][:n], x["sensor"][:n], x["speed"][:n], x["fuel"][:n])
    assert lr.learned_steps > 0 and lr.combine_weight == 0.0 and not lr._weight.has_evidence
    pipe.run_steps(x["t"][n:], x["model"][n:], x["sensor"][n:], x["speed"][n:], x["fuel"][n:])
    assert lr._weight.has_evidence
    pipe.reset(0.0)
    assert lr.combine_weight == 1.0 and not lr._weight.has_evidence and lr._weight.seen == 0
    with pytest.raises(ValueError, match="combine_warmup"):
        lr.combine_warmup = -1


class _Poisoned(DriftObserver):
    """An observer whose state turns non-finite at the listed step counts (in step() and in
    run(), which goes through the scalar path for them)."""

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

    def run(self, model: object, sensor: object = None) -> object:  # type: ignore[override]
        out = super().run(model, sensor)  # type: ignore[arg-type]
        if any(self.steps - len(out.drift) < k <= self.steps for k in self.bad):
            self.poisoned = True
            out.drift[:] = math.inf
        return out

    def reset(self, initial_drift: float | None = None) -> None:
        self.poisoned = False
        super().reset(initial_drift)


def test_a_batch_with_a_non_finite_step_falls_back_to_the_loop() -> None:
    """A long batch (vectorised) whose result is not finite is redone step by step from the
    state before it: the bad step is dropped, θ̂ goes back to the last good value, the
    delay line restarts, and the rest of the batch runs on (the node's semantics)."""
    n = 200
    t = np.arange(n, dtype=np.int64) * P
    model = np.full(n, 70.0)
    sensor = np.full(n, 100.0)
    pipe = StepPipeline.from_params(Params())
    pipe.observer = _Poisoned({120}, a=0.9, delay_steps=8, noise_ratio=1.0, max_delay_steps=50)
    out = pipe.run_steps(t, model, sensor)
    assert pipe.bad_steps == 1 and out.size == n - 1
    assert 119 * P not in out.t_ns  # the 120th step (t = 119 P) is gone
    assert 118 * P in out.t_ns and 120 * P in out.t_ns
    assert np.isfinite(out.drift).all() and abs(pipe.drift - 30.0) < 0.5
    ref = StepPipeline.from_params(Params())
    ref.observer = _Poisoned({120}, a=0.9, delay_steps=8, noise_ratio=1.0, max_delay_steps=50)
    parts = [ref.run_steps(t[i:i + 1], model[i:i + 1], sensor[i:i + 1]) for i in range(n)]
    np.testing.assert_allclose(np.concatenate([p.drift for p in parts]), out.drift, atol=1e-9)
