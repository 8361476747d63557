"""The operating-point drift map (docs/drift-map.md) against independent truth.

* interpolation: a direct bilinear formula (numpy searchsorted), clamping, unlearned nodes;
* forgetting and the variance cap; which nodes a point starts;
* the learner (learning from the sensor's innovation through the delay and lag): each node
  learns its own drift from a noiseless sensor while the engine never dwells long enough for
  θ̂ to settle, at any noise ratio; the same numbers for any cut of the steps into calls;
  non-finite input, learning off, checkpoints; bounded values and variances at the extreme
  settings;
* an end-to-end bench: dwells and ramps over the grid, a true drift map plus ageing, a lagged
  delayed noisy sensor simulated on a fine time grid, ``DriftObserver`` and ``MapLearner``;
* bad input: breakpoints, NaN/inf, map files with another grid, corrupt or out of bounds.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _arrays import lagged_sensor
from hypothesis import given, settings
from hypothesis import strategies as st

from drift_observer.core.drift_map import (
    VAR_MAX,
    VAR_MIN,
    DriftMap,
    MapLearner,
    MapSettings,
    lag_steps,
)
from drift_observer.estimator import DriftObserver
from drift_observer.io.map_file import load_map_yaml, save_map_yaml

SBP = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0)
FBP = (5.0, 15.0, 25.0, 35.0, 45.0)
NAN = math.nan


def bilinear_ref(sbp: np.ndarray, fbp: np.ndarray, table: np.ndarray, n: float, f: float) -> float:
    """Direct bilinear interpolation, clamped, written independently of the module."""
    n = min(max(n, sbp[0]), sbp[-1])
    f = min(max(f, fbp[0]), fbp[-1])
    i = int(np.clip(np.searchsorted(sbp, n, side="right") - 1, 0, len(sbp) - 2))
    j = int(np.clip(np.searchsorted(fbp, f, side="right") - 1, 0, len(fbp) - 2))
    x0, x1, y0, y1 = sbp[i], sbp[i + 1], fbp[j], fbp[j + 1]
    q00, q01, q10, q11 = table[i, j], table[i, j + 1], table[i + 1, j], table[i + 1, j + 1]
    return float(
        (q00 * (x1 - n) * (y1 - f) + q10 * (n - x0) * (y1 - f)
         + q01 * (x1 - n) * (f - y0) + q11 * (n - x0) * (f - y0)) / ((x1 - x0) * (y1 - y0))
    )


def filled(values: np.ndarray, sbp: Any = SBP, fbp: Any = FBP, variances: Any = 1.0,
           settings: MapSettings | None = None) -> DriftMap:
    """A map whose nodes hold ``values`` and ``variances`` (through from_dict, the public
    way)."""
    shape = (len(sbp), len(fbp))
    d = {
        "speed_breakpoints": list(sbp), "fuel_breakpoints": list(fbp),
        "values": np.asarray(values).reshape(shape).tolist(),
        "variances": np.broadcast_to(variances, shape).tolist(),
        "counts": np.where(np.isfinite(values), 1, 0).reshape(shape).tolist(),
    }
    return DriftMap.from_dict(d, settings=settings)


# --------------------------------------------------------------------------- interpolation

grids = st.lists(
    st.floats(-1e4, 1e4, allow_nan=False), min_size=2, max_size=5, unique=True
).map(sorted).filter(lambda g: min(np.diff(g)) > 1e-3)


@settings(max_examples=200, deadline=None)
@given(
    sbp=grids, fbp=grids, seed=st.integers(0, 2**32 - 1),
    u=st.floats(-0.5, 1.5), v=st.floats(-0.5, 1.5),
)
def test_bilinear_matches_direct_formula_and_clamps(
    sbp: list[float], fbp: list[float], seed: int, u: float, v: float
) -> None:
    table = np.random.default_rng(seed).normal(0.0, 30.0, (len(sbp), len(fbp)))
    m = filled(table, sbp, fbp)
    n = sbp[0] + u * (sbp[-1] - sbp[0])  # u outside [0, 1]: outside the grid
    f = fbp[0] + v * (fbp[-1] - fbp[0])
    ref = bilinear_ref(np.array(sbp), np.array(fbp), table, n, f)
    assert m.value(n, f) == pytest.approx(ref, rel=1e-9, abs=1e-9)
    i, j, w = m.weights(n, f)
    assert min(w) >= 0.0 and sum(w) == pytest.approx(1.0)
    direct = w[0] * table[i, j] + w[1] * table[i, j + 1] + w[2] * table[i + 1, j] \
        + w[3] * table[i + 1, j + 1]
    assert direct == pytest.approx(ref, rel=1e-9, abs=1e-9)


def test_nodes_and_clamping() -> None:
    table = np.arange(25.0).reshape(5, 5)
    m = filled(table)
    for i, n in enumerate(SBP):
        for j, f in enumerate(FBP):
            assert m.value(n, f) == table[i, j]
    assert m.value(0.0, 0.0) == table[0, 0]  # below both: corner
    assert m.value(9999.0, 99.0) == table[4, 4]
    assert m.value(500.0, 20.0) == pytest.approx(0.5 * (table[0, 1] + table[0, 2]))
    assert m.value(1250.0, 1e9) == pytest.approx(0.5 * (table[0, 4] + table[1, 4]))
    assert math.isnan(m.value(NAN, 20.0)) and math.isnan(m.value(1500.0, math.inf))
    with pytest.raises(ValueError, match="speed"):
        m.weights(NAN, 10.0)


def test_unlearned_node_needed_gives_nan_else_left_out() -> None:
    table = np.ones((5, 5)) * 7.0
    table[1, 1] = NAN
    m = filled(table, settings=MapSettings(init_weight=0.25))
    assert math.isnan(m.value(1500.0, 15.0))  # at the node
    assert math.isnan(m.value(1400.0, 13.0))  # weight 0.8 * 0.8 on it
    assert math.isnan(m.std(1400.0, 13.0))
    # 1260 rpm, 14 mg: weight of node (1, 1) = 0.52 * 0.9 = 0.468: needed -> NaN.
    assert math.isnan(m.value(1260.0, 14.0))
    # 1100 rpm, 14 mg: weight 0.2 * 0.9 = 0.18 < 0.25: left out, the others renormalised.
    assert m.value(1100.0, 14.0) == pytest.approx(7.0)
    assert m.value(1000.0, 15.0) == 7.0  # weight exactly 0: not needed
    strict = DriftMap.from_dict(m.to_dict(), settings=MapSettings(init_weight=0.0))
    assert math.isnan(strict.value(1100.0, 14.0))  # any non-zero weight is needed
    assert strict.value(1000.0, 15.0) == 7.0


def test_std_of_interpolation() -> None:
    table = np.full((5, 5), NAN)
    table[:2, :2] = 1.0
    var = np.full((5, 5), 1.0)
    var[:2, :2] = [[4.0, 9.0], [16.0, 25.0]]
    m = filled(table, variances=var, settings=MapSettings(process_var=0.0))
    p = m.variances
    w = m.weights(1250.0, 10.0)[2]
    ref = math.sqrt(sum(wk * wk * pk for wk, pk in zip(w, (p[0, 0], p[0, 1], p[1, 0], p[1, 1]))))
    assert m.std(1250.0, 10.0) == pytest.approx(ref)
    assert m.std(1250.0, 10.0) == pytest.approx(math.sqrt(4.0 + 9.0 + 16.0 + 25.0) / 4.0)


# --------------------------------------------------------------------------- starting nodes


def learn_at(m: DriftMap, n: float, f: float, theta: float, steps: int = 32) -> MapLearner:
    """A learner without lag or delay, ``steps`` steps at one point whose sensor says the
    drift is ``theta`` (θ̂ = theta too): one block."""
    lr = MapLearner(m, a=0.0, delay_steps=0, valid_speed=(-math.inf, math.inf),
                    valid_fuel=(-math.inf, math.inf))
    ones = np.ones(steps)
    lr.run(theta * ones, 100.0 * ones, (100.0 + theta) * ones, n * ones, f * ones)
    return lr


@settings(max_examples=100, deadline=None)
@given(sbp=grids, fbp=grids, u=st.floats(-0.5, 1.5), v=st.floats(-0.5, 1.5))
def test_every_point_starts_its_nearest_node(
    sbp: list[float], fbp: list[float], u: float, v: float
) -> None:
    m = DriftMap(sbp, fbp)
    n = sbp[0] + u * (sbp[-1] - sbp[0])
    f = fbp[0] + v * (fbp[-1] - fbp[0])
    learn_at(m, n, f, 5.0)
    assert m.coverage > 0.0 and m.value(n, f) == pytest.approx(5.0)
    i, j, w = m.weights(n, f)
    q = int(np.argmax(w))
    assert m.values[i + q // 2, j + q % 2] == pytest.approx(5.0)


@pytest.mark.parametrize("weight", [0.06, 0.1, 0.2, 0.24])
def test_a_node_visited_only_at_a_small_weight_is_started(weight: float) -> None:
    # 1000 + weight * 500 rpm at 5 mg: node (1, 0) weighs `weight` (0.05 <= w < 0.25), never
    # more; node (0, 0) the rest. The sensor says 10 ppm; θ̂ stands at 0 (not yet settled).
    n = 1000.0 + weight * 500.0
    m = DriftMap(SBP, FBP)  # default init_weight
    assert m.settings.init_weight <= 0.05
    lr = MapLearner(m, a=0.0, delay_steps=0)
    ones = np.ones(320)
    lr.run(0.0 * ones, 100.0 * ones, 110.0 * ones, n * ones, 5.0 * ones)
    v = m.values
    assert m.learned[1, 0] and m.learned[0, 0] and m.coverage == pytest.approx(2 / 25)
    assert m.value(n, 5.0) == pytest.approx(10.0, abs=0.5)  # the sensor's drift at the point
    # One point cannot split its drift between the two nodes; both moved from θ̂ toward it.
    assert 0.0 < v[0, 0] < 20.0 and 0.0 < v[1, 0] < 20.0
    # At the largest init_weight, 1/4, the same node is never started.
    m25 = DriftMap(SBP, FBP, init_weight=0.25)
    MapLearner(m25, a=0.0, delay_steps=0).run(0.0 * ones, 100.0 * ones, 110.0 * ones,
                                              n * ones, 5.0 * ones)
    assert m25.learned[0, 0] and not m25.learned[1, 0]
    # Below init_weight it is left out (neither needed nor started).
    m4 = DriftMap(SBP, FBP)
    MapLearner(m4, a=0.0, delay_steps=0).run(0.0 * ones, 100.0 * ones, 110.0 * ones,
                                             (1000.0 + 0.04 * 500.0) * ones, 5.0 * ones)
    assert m4.learned[0, 0] and not m4.learned[1, 0]


def test_first_measurement_initialises_and_no_overshoot() -> None:
    m = DriftMap(SBP, FBP)
    assert m.coverage == 0.0 and np.isnan(m.values).all()
    learn_at(m, 1250.0, 10.0, 12.0)  # cell centre: all four weights 1/4
    v = m.values
    assert v[0, 0] == v[0, 1] == v[1, 0] == v[1, 1] == pytest.approx(12.0)
    assert m.coverage == pytest.approx(4 / 25)
    # Another drift moves the interpolated value towards it, never past it.
    before = m.value(1250.0, 10.0)
    learn_at(m, 1250.0, 10.0, 40.0)
    assert before < m.value(1250.0, 10.0) < 40.0


# --------------------------------------------------------------------------- forgetting


def test_forgetting_grows_variance_up_to_the_cap_and_keeps_the_value() -> None:
    q, pmax = 0.5, 30.0
    table = np.full((5, 5), NAN)
    table[0, 0] = 3.0
    s = MapSettings(process_var=q, measurement_var=25.0, initial_var=30.0, max_var=pmax)
    m = filled(table, variances=2.0, settings=s)
    p_start = m.variances[0, 0]
    for k in range(1, 200):
        m.age(1)
        assert m.values[0, 0] == 3.0
        assert m.variances[0, 0] == pytest.approx(min(p_start + k * q, pmax))
    assert m.variances[0, 0] == pmax
    assert np.isnan(m.values[2, 2]) and m.variances[2, 2] == 30.0  # never learned: prior
    # age(n) is n times age(1)
    a, b = filled(table, settings=s), filled(table, settings=s)
    a.age(37)
    for _ in range(37):
        b.age(1)
    np.testing.assert_allclose(a.variances, b.variances)
    with pytest.raises(ValueError, match="steps"):
        a.age(-1)


# --------------------------------------------------------------------------- windows


def test_lag_steps() -> None:
    assert lag_steps(0.9) == 9 and lag_steps(0.0) == 0 and lag_steps(0.5) == 1


# --------------------------------------------------------------------------- the learner


def run_learner(lr: MapLearner, theta: np.ndarray, model: np.ndarray, sensor: np.ndarray,
                speed: np.ndarray, fuel: np.ndarray, d: int) -> np.ndarray:
    u = np.concatenate((np.full(d, model[0]), model[:model.size - d])) if d else model
    return lr.run(theta, u, sensor, speed, fuel)[0]


def test_each_node_learns_its_own_drift_without_settling() -> None:
    """Two operating points at nodes, 2.5 s each in turn (shorter than the delay, lag and any
    settling of θ̂ at a small noise ratio: the 0.2 learner learned nothing here). The drift is
    +10 ppm at A and -20 ppm at B; the sensor is noiseless. θ̂ is held at the global mean (as
    a slow observer gives it). Each node converges to its own drift."""
    a, d, n = 0.9, 8, 6000
    k = np.arange(n)
    at_a = (k // 25) % 2 == 0
    speed = np.where(at_a, 1500.0, 2500.0)
    fuel = np.where(at_a, 15.0, 35.0)
    truth = 300.0 + 40.0 * np.sin(k / 37.0)
    drift = np.where(at_a, 10.0, -20.0)
    model = truth - drift
    sensor = lagged_sensor(truth, a, d)
    lr = MapLearner(DriftMap(SBP, FBP, process_var=1e-4, measurement_var=1.0), a=a,
                    delay_steps=d)
    run_learner(lr, np.full(n, -5.0), model, sensor, speed, fuel, d)
    v = lr.map.values
    assert v[1, 1] == pytest.approx(10.0, abs=0.05)
    assert v[3, 3] == pytest.approx(-20.0, abs=0.05)
    assert lr.map.coverage == pytest.approx(2 / 25)
    # every sensor sample but the first (it starts z) and those of the incomplete block
    assert lr.learned_steps == n - 1 - lr.pending_steps
    assert lr.no_sensor_steps == 0 and lr.invalid_op_steps == d  # the delay line at the start
    assert lr.status().startswith("2 of 25 nodes learned")


def test_interpolated_points_and_transients_learn_the_nodes() -> None:
    """A smooth trajectory across a cell (never at a node, always moving): the four corners
    learn the bilinear truth."""
    a, d, n = 0.85, 6, 20000
    k = np.arange(n)
    speed = 1750.0 + 200.0 * np.sin(k / 53.0)
    fuel = 20.0 + 4.0 * np.cos(k / 71.0)
    corners = np.array([[4.0, -6.0], [12.0, 1.0]])  # nodes (1,1) (1,2) (2,1) (2,2)
    tt = np.clip((speed - 1500.0) / 500.0, 0, 1)
    uu = np.clip((fuel - 15.0) / 10.0, 0, 1)
    drift = ((1 - tt) * (1 - uu) * corners[0, 0] + (1 - tt) * uu * corners[0, 1]
             + tt * (1 - uu) * corners[1, 0] + tt * uu * corners[1, 1])
    truth = 250.0 + 30.0 * np.sin(k / 11.0)
    sensor = lagged_sensor(truth, a, d) + np.random.default_rng(0).normal(0.0, 0.5, n)
    lr = MapLearner(DriftMap(SBP, FBP, process_var=1e-5, measurement_var=0.25), a=a,
                    delay_steps=d)
    run_learner(lr, np.zeros(n), truth - drift, sensor, speed, fuel, d)
    np.testing.assert_allclose(lr.map.values[1:3, 1:3], corners, atol=0.3)


def test_any_cut_of_the_steps_gives_the_same_numbers() -> None:
    rng = np.random.default_rng(4)
    n = 700
    speed = 2000.0 + 600.0 * np.sin(np.arange(n) / 40.0)
    speed[100:130] = np.nan
    fuel = 25.0 + 15.0 * np.cos(np.arange(n) / 61.0)
    theta = rng.normal(3.0, 0.5, n)
    u = 200.0 + rng.normal(0.0, 5.0, n)
    y = u + 3.0 + rng.normal(0.0, 2.0, n)
    y[rng.random(n) < 0.1] = np.nan

    def make() -> MapLearner:
        return MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)

    one = make()
    whole, snaps = one.run(theta, u, y, speed, fuel, marks=[0, 5, 300, 700])
    assert len(snaps) == 4
    pieces = make()
    cuts = [0, 1, 2, 3, 40, 41, 200, 333, 699, 700]
    got = np.concatenate([pieces.run(*(x[i:j] for x in (theta, u, y, speed, fuel)))[0]
                          for i, j in itertools.pairwise(cuts)])
    np.testing.assert_array_equal(got, whole)
    np.testing.assert_array_equal(pieces.map.values, one.map.values)
    np.testing.assert_array_equal(pieces.map.variances, one.map.variances)
    assert pieces.counters == one.counters
    stepwise = make()
    got1 = np.concatenate([stepwise.run(*(x[i:i + 1] for x in (theta, u, y, speed, fuel)))[0]
                           for i in range(n)])
    np.testing.assert_array_equal(got1, whole)
    np.testing.assert_array_equal(np.array(snaps[-1][1]), one.map.values.ravel())


def test_learner_bounds_at_the_extreme_settings() -> None:
    """Every allowed max_var / initial_var / measurement_var / process_var, and absurd sensor
    values: values stay within ±value_limit, variances finite within [VAR_MIN, max_var], no
    numpy warning (issue 15 item 4: 1e300 gave a math domain error and a -inf variance)."""
    rng = np.random.default_rng(5)
    n = 3000
    speed = 2000.0 + 900.0 * np.sin(np.arange(n) / 30.0)
    fuel = 25.0 + 19.0 * np.cos(np.arange(n) / 47.0)
    for kw in ({"max_var": VAR_MAX, "initial_var": VAR_MAX},
               {"max_var": VAR_MAX, "initial_var": VAR_MAX, "measurement_var": VAR_MIN},
               {"max_var": VAR_MIN, "initial_var": VAR_MIN, "measurement_var": VAR_MAX},
               {"process_var": VAR_MAX, "max_var": VAR_MAX, "initial_var": 1.0},
               {"measurement_var": VAR_MIN, "process_var": 0.0}):
        for y_scale in (1.0, 1e6, 1e300):
            m = DriftMap(SBP, FBP, value_limit=5500.0, **kw)  # type: ignore[arg-type]
            lr = MapLearner(m, a=0.9, delay_steps=8)
            y = y_scale * rng.choice([-1.0, 1.0], n) * rng.random(n)
            with np.errstate(all="raise"):
                lr.run(np.zeros(n), np.full(n, 100.0), y, speed, fuel)
            v = m.values[np.isfinite(m.values)]
            assert v.size and np.all(np.abs(v) <= 5500.0), kw
            p = m.variances
            assert np.all(np.isfinite(p)) and np.all(p >= VAR_MIN)
            assert np.all(p <= m.settings.max_var)
            DriftMap.from_dict(m.to_dict(), SBP, FBP)  # what --map-out writes, --map-in reads


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "bp,match",
    [
        ([1000.0], "at least 2"),
        ([], "at least 2"),
        ([1000.0, 1000.0, 2000.0], "strictly increasing"),
        ([2000.0, 1000.0], "strictly increasing"),
        ([1000.0, math.inf], "finite"),
        ([1000.0, NAN], "finite"),
        ([1000.0, "x"], "real number"),
        ([True, 2.0], "real number"),
        ("1000, 2000", "list of numbers"),
        (np.ones((2, 2)), "1-D"),
    ],
)
def test_bad_breakpoints_rejected(bp: Any, match: str) -> None:
    with pytest.raises(ValueError, match=f"speed_breakpoints.*{match}|{match}") as exc:
        DriftMap(bp, FBP)
    assert "speed_breakpoints" in str(exc.value)
    with pytest.raises(ValueError, match="fuel_breakpoints"):
        DriftMap(SBP, bp)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"process_var": -1.0}, "process_var"),
        ({"measurement_var": 0.0}, "measurement_var"),
        ({"max_var": math.inf}, "max_var"),
        ({"initial_var": 500.0, "max_var": 400.0}, "initial_var"),
        ({"init_weight": 0.3}, "init_weight"),
    ],
)
def test_bad_settings_rejected(kw: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DriftMap(SBP, FBP, **kw)


def test_non_finite_inputs_never_change_the_map() -> None:
    # No sensor sample -> nothing learned; an invalid operating point (NaN, inf,
    # negative = implausible) never enters the map (a clamped (-5, 25) would start node (0, 2),
    # a clamped (2000, inf) node (2, 4)).
    lr = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)
    n = 320
    ones = np.ones(n)
    lr.run(3.0 * ones, 100.0 * ones, np.full(n, NAN), 2000.0 * ones, 25.0 * ones)
    assert lr.map.coverage == 0.0 and lr.learned_steps == 0
    assert lr.no_sensor_steps == n  # counted as the steps arrive
    assert "no sensor sample" in lr.status()
    lr = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)
    for bad in [(NAN, 25.0), (2000.0, math.inf), (-5.0, 25.0), (2000.0, -1.0)]:
        out = lr.run(3.0 * ones, 100.0 * ones, 103.0 * ones, bad[0] * ones, bad[1] * ones)[0]
        assert lr.map.coverage == 0.0 and np.isnan(out).all()
    assert lr.invalid_op_steps >= 4 * n - 2 * 32
    assert "no valid operating point" in lr.status()
    lr.run(3.0 * ones, 100.0 * ones, 103.0 * ones, 2000.0 * ones, 25.0 * ones)
    assert lr.map.coverage == pytest.approx(1 / 25)
    assert lr.map.values[2, 2] == pytest.approx(3.0, abs=0.05)


def test_learning_off_freezes_the_map_but_it_is_still_used() -> None:
    lr = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)
    n = 320
    ones = np.ones(n)
    lr.run(0.0 * ones, 100.0 * ones, 104.0 * ones, 2000.0 * ones, 25.0 * ones)
    assert lr.map.values[2, 2] == pytest.approx(4.0, abs=0.05)
    lr.learning = False
    snap = lr.map.to_dict()
    out = lr.run(0.0 * ones, 100.0 * ones, 150.0 * ones, 2000.0 * ones, 25.0 * ones)[0]
    assert lr.map.to_dict() == snap  # values, variances (no ageing) and counts
    assert lr.frozen_steps >= n - 32
    assert np.isfinite(out).all()
    lr.learning = True
    lr.run(0.0 * ones, 100.0 * ones, 150.0 * ones, 2000.0 * ones, 25.0 * ones)
    assert lr.map.values[2, 2] > 4.0
    lr.reset()
    assert lr.map.coverage == 0.0 and lr.learned_steps > 0  # counters describe the steps


# --------------------------------------------------------------------------- map files


def learned_map() -> DriftMap:
    rng = np.random.default_rng(1)
    table = rng.normal(0.0, 3.0, (5, 5))
    table[3:, :] = NAN  # never visited
    m = filled(table, variances=rng.uniform(1.0, 300.0, (5, 5)),
               settings=MapSettings(process_var=0.01))
    m.age(50)
    return m


def test_dict_and_yaml_round_trip(tmp_path: Path) -> None:
    m = learned_map()
    assert 0.0 < m.coverage < 1.0  # some NaN nodes
    m2 = DriftMap.from_dict(m.to_dict(), SBP, FBP)
    np.testing.assert_array_equal(m2.values, m.values)
    np.testing.assert_allclose(m2.variances, m.variances)
    np.testing.assert_array_equal(m2.counts, m.counts)
    assert m2.settings == m.settings
    path = tmp_path / "map.yaml"
    save_map_yaml(path, m)
    text = path.read_text()
    assert ".nan" in text and "speed_breakpoints" in text
    assert os.listdir(tmp_path) == ["map.yaml"]  # no temporary left behind
    m3 = load_map_yaml(path, SBP, [5, 15, 25, 35, 45])  # ints compare equal
    np.testing.assert_array_equal(m3.values, m.values)
    np.testing.assert_allclose(m3.variances, m.variances)
    np.testing.assert_array_equal(m3.counts, m.counts)
    data = yaml.safe_load(text)
    assert len(data["values"]) == len(SBP) and len(data["values"][0]) == len(FBP)
    # both continue identically
    for x in (m, m3):
        x.age(3)
        learn_at(x, 1800.0, 20.0, 2.0)
    np.testing.assert_allclose(m3.values, m.values, rtol=1e-12)
    np.testing.assert_allclose(m3.variances, m.variances, rtol=1e-12)
    # overwrite keeps the mode of the existing file
    path.chmod(0o640)
    save_map_yaml(path, m)
    assert path.stat().st_mode & 0o777 == 0o640
    with pytest.raises(OSError):
        save_map_yaml(tmp_path / "missing" / "map.yaml", m)


def corrupt(edit: Any) -> dict[str, Any]:
    d = learned_map().to_dict()
    edit(d)
    return d


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda d: d.pop("values"), "lacks the keys: values"),
        (lambda d: d.pop("counts"), "counts"),
        (lambda d: d["values"].pop(), "values must have 5 rows"),
        (lambda d: d["variances"][1].append(1.0), r"variances\[1\] must have 5 values"),
        (lambda d: d["variances"][0].__setitem__(0, math.inf), "variances.*finite"),
        (lambda d: d["variances"][0].__setitem__(0, -1.0), "variances.*> 0"),
        (lambda d: d["variances"][0].__setitem__(0, NAN), "variances.*finite"),
        (lambda d: d["values"][0].__setitem__(0, math.inf), "values.*NaN or within"),
        (lambda d: d["values"][0].__setitem__(0, 1e308),
         r"values\[0\]\[0\] must be NaN or within ±5500"),
        (lambda d: d["values"][1].__setitem__(1, -5501.0), "within ±5500 ppm"),
        (lambda d: d["values"][2].__setitem__(3, "x"), "real number"),
        (lambda d: d["counts"][0].__setitem__(0, -2), "counts.*integer >= 0"),
        (lambda d: d["counts"][0].__setitem__(0, 1.5), "counts.*integer"),
        (lambda d: (d["values"][4].__setitem__(4, NAN), d["counts"][4].__setitem__(4, 3)),
         "NaN.*counts"),
        (lambda d: d.__setitem__("speed_breakpoints", [1000.0, 900.0, 2000, 2500, 3000]),
         "strictly increasing"),
        (lambda d: d.__setitem__("values", "garbage"), "values must be a list"),
        (lambda d: d.__setitem__("settings", {"max_var": -1.0}), "max_var"),
        (lambda d: d.__setitem__("settings", {"foo": 1.0}), "unknown keys: foo"),
        (lambda d: d.__setitem__("format", "something else"), "format"),
        (lambda d: d.__setitem__("version", 7), "version"),
    ],
)
def test_corrupt_map_rejected_with_reason(edit: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DriftMap.from_dict(corrupt(edit), SBP, FBP)


def test_other_grid_rejected(tmp_path: Path) -> None:
    m = learned_map()
    with pytest.raises(ValueError, match="grid differs: speed_breakpoints"):
        DriftMap.from_dict(m.to_dict(), expected_speed_bp=[1000, 2000, 3000])
    with pytest.raises(ValueError, match="grid differs: fuel_breakpoints"):
        DriftMap.from_dict(m.to_dict(), SBP, [5.0, 15.0, 25.0, 35.0, 46.0])
    path = tmp_path / "map.yaml"
    save_map_yaml(path, m)
    with pytest.raises(ValueError, match=f"{path}: drift map grid differs"):
        load_map_yaml(path, SBP[:-1], FBP)
    path.write_text("values: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_map_yaml(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        load_map_yaml(path)
    other = DriftMap([1000.0, 2000.0], [10.0, 20.0])
    with pytest.raises(ValueError, match="grid differs"):
        other.load_state(m.to_dict())
    assert other.coverage == 0.0


def test_learner_checkpoint_round_trip() -> None:
    lr = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)
    n = 400
    k = np.arange(n)
    sp = np.where(k < 200, 2000.0, 1000.0)
    fu = np.where(k < 200, 25.0, 45.0)
    lr.run(np.zeros(n), np.full(n, 100.0), np.where(k < 200, 103.0, 94.0), sp, fu)
    state = yaml.safe_load(yaml.safe_dump(lr.to_dict()))  # through YAML, as in a state file
    lr2 = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=8)
    lr2.load_dict(state)
    np.testing.assert_array_equal(lr2.map.values, lr.map.values)
    np.testing.assert_allclose(lr2.map.variances, lr.map.variances)
    np.testing.assert_array_equal(lr2.map.counts, lr.map.counts)
    assert lr2.counters == lr.counters
    assert lr2.map.values[0, 4] == pytest.approx(-6.0, abs=0.1)
    # A 0.2 checkpoint's counters load (the old names are ignored).
    old = dict(state, counters={"learned_steps": 5, "gated_steps": 7, "invalid_theta_steps": 1})
    lr2.load_dict(old)
    assert lr2.learned_steps == 5
    other = MapLearner(DriftMap(SBP[:3], FBP), a=0.9, delay_steps=8)
    with pytest.raises(ValueError, match="grid differs"):
        other.load_dict(state)
    bad = dict(state, counters={"learned_steps": -1})
    with pytest.raises(ValueError, match="learned_steps"):
        lr2.load_dict(bad)
    with pytest.raises(ValueError, match="lacks the key: map"):
        lr2.load_dict({"counters": {}})
    huge = yaml.safe_load(yaml.safe_dump(lr.to_dict()))
    huge["map"]["values"][2][2] = 1e308
    with pytest.raises(ValueError, match=r"values\[2\]\[2\] must be NaN or within"):
        lr2.load_dict(huge)


# --------------------------------------------------------------------------- end to end


def true_nodes(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1000)
    n = np.array(SBP)[:, None]
    f = np.array(FBP)[None, :]
    base = 25.0 * np.sin(n / 700.0) * np.cos(f / 12.0) + 0.3 * (f - 25.0)
    out: np.ndarray = base + rng.normal(0.0, 5.0, base.shape)
    return out


def bench(
    seed: int, model_noise: float, sensor_noise: float = 4.0, duration: float = 1200.0,
    ageing: float = 10.0, noise_ratio: float = 1.0,
) -> dict[str, float]:
    """Dwell 8-15 s at random grid nodes, 1-2 s ramps between them; true drift = bilinear of a
    true node table at the true point + a uniform ageing ramp of ``ageing`` ppm over the run.
    The sensor is simulated on a 10 ms grid: pure delay 0.75 s, first-order lag with the pole
    a = 0.9 at 0.1 s, sampled every 0.1 s, plus noise. The observer runs with a = 0.9, d = 8."""
    dt, a, sub = 0.1, 0.9, 10
    d = 8  # round(0.75 / 0.1), halves up
    rng = np.random.default_rng(seed)
    steps = round(duration / dt)
    nodes = true_nodes(seed)
    sp, fu = np.empty(steps), np.empty(steps)
    changes, dwelled = [], np.zeros(nodes.shape, dtype=bool)
    k, cur = 0, (int(rng.integers(5)), int(rng.integers(5)))
    while k < steps:
        nd = round(rng.uniform(8.0, 15.0) / dt)
        sp[k:k + nd], fu[k:k + nd] = SBP[cur[0]], FBP[cur[1]]
        dwelled[cur] = True
        k += nd
        if k >= steps:
            break
        nxt = cur
        while nxt == cur:
            nxt = (int(rng.integers(5)), int(rng.integers(5)))
        nr = round(rng.uniform(1.0, 2.0) / dt)
        x = np.linspace(0.0, 1.0, nr + 2)[1:-1]
        changes.append(k)
        sp[k:k + nr] = (SBP[cur[0]] + (SBP[nxt[0]] - SBP[cur[0]]) * x)[: steps - k]
        fu[k:k + nr] = (FBP[cur[1]] + (FBP[nxt[1]] - FBP[cur[1]]) * x)[: steps - k]
        k += nr
        cur = nxt
    t = np.arange(steps) * dt
    age = ageing * t / duration
    theta_true = np.array(
        [bilinear_ref(np.array(SBP), np.array(FBP), nodes, s, f) for s, f in zip(sp, fu)]
    ) + age
    truth = 150.0 + 4.0 * fu * np.sqrt(sp / 2000.0) + 8.0 * np.sin(2 * np.pi * t / 7.3)
    model = truth - theta_true + rng.normal(0.0, model_noise, steps)
    # Sensor on the fine grid: truth held per step, delayed 0.75 s (75 substeps), lagged.
    fine = np.repeat(truth, sub)
    delayed = np.concatenate((np.full(75, truth[0]), fine[:-75]))
    e = a ** (1.0 / sub)
    z, x_lag = np.empty(fine.size), truth[0]
    for i, u in enumerate(delayed.tolist()):
        x_lag = e * x_lag + (1.0 - e) * u
        z[i] = x_lag
    sensor = z[sub - 1::sub] + rng.normal(0.0, sensor_noise, steps)
    obs = DriftObserver(a=a, delay_steps=d, noise_ratio=noise_ratio)
    lr = MapLearner(DriftMap(SBP, FBP), a=a, delay_steps=d)
    sp_meas = sp + rng.normal(0.0, 3.0, steps)
    fu_meas = fu + rng.normal(0.0, 0.1, steps)
    thetas, us = np.empty(steps), np.empty(steps)
    for i in range(steps):
        thetas[i] = obs.step(float(model[i]), float(sensor[i]))
        us[i] = obs.delayed_model
    mv = lr.run(thetas, us, sensor, sp_meas, fu_meas)[0]
    # The estimate of step i's model value uses the state after step i - 1 (as the node).
    th_prev = np.concatenate(([0.0], thetas[:-1]))
    mv_prev = np.concatenate(([NAN], mv[:-1]))
    est_obs = model + th_prev
    est_map = np.where(np.isfinite(mv_prev), model + mv_prev, est_obs)
    half = steps // 2
    post = np.zeros(steps, dtype=bool)
    for c in changes:
        if c >= half:
            post[c:c + round(3.0 / dt)] = True
    err_obs, err_map = est_obs - truth, est_map - truth
    map_err = (lr.map.values - (nodes + age[-1]))[dwelled]

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x * x)))

    return {
        "rmse_obs": rms(err_obs[half:]), "rmse_map": rms(err_map[half:]),
        "post_obs": float(np.median(np.abs(err_obs[post]))),
        "post_map": float(np.median(np.abs(err_map[post]))),
        "map_rmse": rms(map_err), "map_nan": float(np.isnan(map_err).sum()),
        "learned_share": lr.learned_steps / steps, "dwelled": float(dwelled.sum()),
    }


@pytest.mark.parametrize("seed,rho", [(0, 1.0), (1, 1.0), (2, 1.0), (0, 7e-5)])
def test_end_to_end_map_beats_the_observer(seed: int, rho: float) -> None:
    """Also at the small noise ratio tune picks for a slow drift (7e-5: θ̂ settles over
    minutes, longer than any dwell), where the 0.2 learner learned 0 nodes."""
    r = bench(seed, model_noise=1.0, noise_ratio=rho)
    print(seed, {k: round(v, 3) for k, v in r.items()})
    assert r["map_nan"] == 0
    assert r["map_rmse"] < 5.0  # ppm, incl. ageing of nodes not visited lately
    assert r["rmse_map"] <= 0.5 * r["rmse_obs"]
    assert r["post_map"] <= 0.5 * r["post_obs"]


def test_end_to_end_with_the_synth_default_noise() -> None:
    """4 ppm white model noise is in both estimates alike: it floors both RMSEs, so the whole-run
    ratio cannot reach 1/2; the transients still halve."""
    r = bench(0, model_noise=4.0, ageing=0.0)
    print({k: round(v, 3) for k, v in r.items()})
    assert r["map_rmse"] < 1.5  # no ageing: the map is the drift to noise averaging
    assert r["rmse_map"] <= 0.65 * r["rmse_obs"]
    assert r["post_map"] <= 0.5 * r["post_obs"]


@pytest.mark.parametrize("a", [0.99999, 0.9999999, 1.0 - 1e-9])
def test_the_learner_stays_bounded_up_to_a_max(a: float) -> None:
    """A_MAX_MAP (0.99999) is a conservative bound (core/params.py): nothing numerical goes
    wrong above it, up to A_MAX = 1 - 1e-9. A random walk over a 20 x 20 grid with noisy
    sensor samples: values finite within ±value_limit, variances in [VAR_MIN, max_var], no
    block dropped, and the learner's memory (its delayed points) is d whatever a is."""
    from drift_observer.core.drift_map import VAR_MIN, MapLearner
    from drift_observer.core.params import A_MAX, A_MAX_MAP

    assert A_MAX_MAP < a <= A_MAX or a == A_MAX_MAP
    rng = np.random.default_rng(0)
    n = 4000
    m = DriftMap(list(np.linspace(1000, 3000, 20)), list(np.linspace(5, 45, 20)),
                 value_limit=5000.0)
    learner = MapLearner(m, a=a, delay_steps=5)
    speed = np.clip(2000 + np.cumsum(rng.normal(0, 15, n)), 1000, 3000)
    fuel = np.clip(25 + np.cumsum(rng.normal(0, 0.3, n)), 5, 45)
    y = np.full(n, np.nan)
    y[::2] = 310.0 + rng.normal(0, 2, n)[::2]
    for i in range(0, n, 400):
        s = slice(i, i + 400)
        est, _ = learner.run(np.full(400, 10.0), np.full(400, 300.0), y[s], speed[s], fuel[s])
        assert not np.any(np.isinf(est))
    learned = m.learned
    assert learned.sum() > 10 and learner.numeric_skips == 0
    v, var = m.values[learned], m.variances[learned]
    assert np.all(np.isfinite(v)) and np.all(np.abs(v) <= 5000.0)
    assert np.all(var >= VAR_MIN) and np.all(var <= m.settings.max_var)
    assert learner._hist_s.size == 5  # the d delayed operating points, not d + lag
