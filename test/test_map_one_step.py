"""The map learner's one-step path (the node's, ``MapLearner.run`` with one step a call, in plain
Python) gives the numbers of its vectorised path bit for bit: for any mix of one-step and
longer calls, with and without a delay, across a retune of the delay and a restart (the
delayed operating points are a ring then), with points off the grid, invalid and missing, and
with map snapshots taken inside the calls."""

from __future__ import annotations

import copy
import itertools
import math
import pickle

import numpy as np
import pytest

from drift_observer.core.drift_map import DriftMap, MapLearner

SBP = (1000.0, 1800.0, 2600.0, 3400.0, 4200.0)
FBP = (10.0, 20.0, 30.0, 40.0, 50.0)


def _inputs(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    speed = 2600.0 + 1900.0 * np.sin(k / 37.0)  # beyond both ends of the grid
    fuel = 30.0 + 24.0 * np.cos(k / 53.0)
    speed[60:75] = np.nan  # missing
    fuel[200:210] = -5.0  # implausible (below valid_fuel)
    speed[300] = math.inf
    speed[400:420] = SBP[2]  # exactly on a breakpoint
    fuel[400:420] = FBP[1]
    theta = 3.0 + np.cumsum(rng.normal(0.0, 0.05, n))
    u = 250.0 + rng.normal(0.0, 5.0, n)
    y = u + theta + 0.002 * (np.nan_to_num(speed) - 2600.0) + rng.normal(0.0, 2.0, n)
    y[rng.random(n) < 0.15] = np.nan
    return theta, u, y, speed, fuel


def _drive(learner: MapLearner, cols: tuple[np.ndarray, ...], cuts: list[int],
           events: dict[int, str]) -> tuple[np.ndarray, list[list[float]]]:
    """Run the steps cut at ``cuts``; before the step of each key of ``events`` a retune of
    the delay or a restart; a snapshot in the middle of every call."""
    out, snaps = [], []
    for i, j in itertools.pairwise(cuts):
        if i in events:
            if events[i] == "restart":
                learner.restart()
            else:
                learner.retune(delay_steps=int(events[i]))
        est, s = learner.run(*(c[i:j] for c in cols), marks=[(j - i + 1) // 2])
        out.append(est)
        snaps += [data for _, data in s]
    return np.concatenate(out), snaps


@pytest.mark.parametrize("delay", [0, 1, 8])
def test_one_step_calls_equal_the_vectorised_path(delay: int) -> None:
    n = 900
    cols = _inputs(n, delay)
    events = {330: "3", 560: "restart", 700: "11"}
    # The reference: one call between the events (vectorised throughout).
    bounds = [0, 330, 560, 700, n]
    ref = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=delay, valid_fuel=(0.0, 100.0))
    want, _ = _drive(ref, cols, bounds, events)
    rng = np.random.default_rng(7)
    cuts = [0]
    while cuts[-1] < n:
        nxt = cuts[-1] + int(rng.choice([1] * 30 + [2, 5, 31, 32, 33, 90]))
        nxt = min([nxt, n, *(b for b in bounds if b > cuts[-1])])
        cuts.append(nxt)
    assert sum(1 for i, j in itertools.pairwise(cuts) if j - i == 1) > 80
    sub = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=delay, valid_fuel=(0.0, 100.0))
    got, snaps = _drive(sub, cols, cuts, events)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(sub.map.values, ref.map.values)
    np.testing.assert_array_equal(sub.map.variances, ref.map.variances)
    assert sub.counters == ref.counters
    assert sub.pending_steps == ref.pending_steps
    assert int(np.count_nonzero(ref.map.learned)) >= 4  # it did learn
    assert 0 < ref.invalid_op_steps < n and 0 < ref.no_sensor_steps < n
    # Every step one call: the snapshots are the map after each step.
    step = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=delay, valid_fuel=(0.0, 100.0))
    got1, snaps1 = _drive(step, cols, list(range(n + 1)), events)
    np.testing.assert_array_equal(got1, want)
    assert len(snaps1) == n
    np.testing.assert_array_equal(np.array(snaps1[-1]), ref.map.values.ravel())
    assert len(snaps) == len(cuts) - 1


@pytest.mark.parametrize("unlearned", [0.3, 0.0])
def test_one_step_values_at_the_corners_equal_the_vectorised_interpolation(
        unlearned: float) -> None:
    m = DriftMap(SBP, FBP)
    rng = np.random.default_rng(3)
    vals = rng.normal(0.0, 10.0, m.size)
    vals[rng.random(m.size) < unlearned] = np.nan  # (none: interpolate's every-corner path)
    speed = np.concatenate((rng.uniform(0.0, 5000.0, 300), SBP, [np.nan, np.inf, -np.inf]))
    fuel = np.concatenate((rng.uniform(0.0, 60.0, 300), FBP, [20.0, 20.0, np.nan]))
    idx, w = m.corners(speed, fuel)
    v = vals[idx]
    value, h = m.interpolate(v, w)
    for k in range(speed.size):
        i1, w1 = m.corners_one(float(speed[k]), float(fuel[k]))
        assert i1 == idx[k].tolist() and w1 == w[k].tolist()
        got = m.interpolate_one(v[k].tolist(), w1)
        assert got == value[k] or (math.isnan(got) and math.isnan(value[k]))
    assert np.isnan(value).any() and np.isfinite(value).sum() > 50
    # The support rule's weights where every corner is learned: w, renormalised.
    full = ~np.isnan(v).any(axis=1) & (w > 0.0).any(axis=1)
    np.testing.assert_allclose(h[full], w[full] / w[full].sum(axis=1, keepdims=True), rtol=1e-15)


def test_a_copy_taken_mid_run_continues_as_the_learner() -> None:
    """A deep copy (and a pickle) of a learner with a covariance carried continues bit for bit
    as the learner does (the covariance's update buffers are made again, not shared)."""
    cols = _inputs(900, 5)
    lr = MapLearner(DriftMap(SBP, FBP), a=0.9, delay_steps=3, valid_fuel=(0.0, 100.0))
    lr.run(*(c[:300] for c in cols))
    assert lr.learned_steps > 0
    twins = [copy.deepcopy(lr), pickle.loads(pickle.dumps(lr))]
    want, _ = lr.run(*(c[300:] for c in cols))
    for twin in twins:
        got, _ = twin.run(*(c[300:] for c in cols))
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(twin.map.variances, lr.map.variances)
