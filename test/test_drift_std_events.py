"""``nox/drift_std`` on event steps (the per-sample filter's own P00 and normalised innovations):
the grid case unchanged bit for bit, run equal to looping step, and the band's coverage on
synthetic benches with a jittered 1 Hz sensor and at the default sensor."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift_observer.cli import main
from drift_observer.core.drift_std import DriftStd, StepEvent
from drift_observer.core.pipeline import StepPipeline
from drift_observer.core.sensor_events import SensorSamples
from drift_observer.io.bags import read_series


def test_grid_recording_keeps_the_steady_state_band_bit_for_bit() -> None:
    """One sample on every grid time: every step is on the steady-state path, and
    ``drift_std`` is the innovation estimator of theta-hat's steps alone (today's)."""
    rng = np.random.default_rng(3)
    n = 3000
    t = (np.arange(1, n + 1) * 100_000_000).astype(np.int64)
    model = 200.0 + 20.0 * np.sin(np.arange(n) / 50.0)
    sensor = model + 30.0 + rng.normal(0.0, 5.0, n)
    pipe = StepPipeline.create(a=0.9, delay_steps=3, noise_ratio=0.1)
    batch = pipe.run_steps(t, model, sensor)
    ref = DriftStd(0.9, 0.1).run(0.0, batch.drift, np.isfinite(batch.aligned))
    assert np.isfinite(batch.drift_std[100:]).all()
    assert np.array_equal(batch.drift_std, ref, equal_nan=True)


def test_a_vague_start_is_mirrored_by_the_error_model() -> None:
    """With ``initial_drift_ratio`` the filter starts from P_ss + diag(r0, 0) and runs event
    steps until P settles; the error model's mirrored P (which turns the normalised
    innovations back into ppm and gives the gains its variance follows) starts and stays
    there with it, and the start transient is over sooner than at the steady gain."""
    rng = np.random.default_rng(4)
    n = 3000
    t = (np.arange(1, n + 1) * 100_000_000).astype(np.int64)
    model = 200.0 + 20.0 * np.sin(np.arange(n) / 50.0)
    sensor = model + 30.0 + rng.normal(0.0, 5.0, n)
    pipe = StepPipeline.create(a=0.9, delay_steps=3, noise_ratio=1e-4, initial_ratio=1e6)
    steady = StepPipeline.create(a=0.9, delay_steps=3, noise_ratio=1e-4)
    started_at = {}
    for name, p in (("vague", pipe), ("steady", steady)):
        for k in range(n):
            p.run_steps(t[k:k + 1], model[k:k + 1], sensor[k:k + 1])
            mirror = p.drift_std._model.p  # the error model's copy of the filter's P
            cov = p.covariance
            np.testing.assert_allclose(mirror, [cov.p11, cov.p12, cov.p22], rtol=1e-9)
            if p.drift_std.started and name not in started_at:
                started_at[name] = k
    assert pipe.covariance.steady  # settled: the steady-state path again
    assert started_at["vague"] < 0.6 * started_at["steady"], started_at
    assert abs(pipe.drift - 30.0) < 2.0  # (the sensor here is not lagged: a small bias)


@pytest.mark.parametrize("initial_ratio", [0.0, 1e6])
def test_the_mirror_follows_the_filter_past_a_dropped_event_step(
        initial_ratio: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """A step whose state is not finite is dropped and the filter's P goes back to its steady
    state; with the sensor off the grid the next steps are event steps, and the error model's
    mirror of P must go there with it (it was left where it was for 300 steps and more)."""
    rng = np.random.default_rng(4)
    n = 400
    t = (np.arange(1, n + 1) * 100_000_000).astype(np.int64)
    model = 200.0 + 20.0 * np.sin(np.arange(n) / 50.0)
    sensor = model + 30.0 + rng.normal(0.0, 5.0, n)
    pipes = [StepPipeline.create(a=0.9, delay_steps=3, noise_ratio=1e-4,
                                 initial_ratio=initial_ratio) for _ in range(2)]
    calls = [0, 0]
    for i, p in enumerate(pipes):
        def step(*args: object, _real: Any = p.covariance.step, _i: int = i,
                 **kw: object) -> object:  # the 60th event step: not finite
            calls[_i] += 1
            r = _real(*args, **kw)
            return r._replace(theta=math.nan) if calls[_i] == 60 else r

        monkeypatch.setattr(p.covariance, "step", step)
    late = t - 37_000_000  # each sample 37 ms before its step's grid time
    apart, band = [], []
    pipe = pipes[0]  # one step a call (the node)
    for k in range(n):
        s = SensorSamples(late[k:k + 1], sensor[k:k + 1], np.zeros(1, dtype=np.int64))
        batch = pipe.run_steps(t[k:k + 1], model[k:k + 1], sensor[k:k + 1], samples=s)
        band += batch.drift_std.tolist()
        cov = pipe.covariance
        if not np.allclose(pipe.drift_std._model.p, [cov.p11, cov.p12, cov.p22], rtol=1e-9):
            apart.append(k)
        if k == 59:
            assert pipe.bad_steps == 1 and batch.t_ns.size == 0  # dropped, not published
    assert calls[0] == n
    assert apart == [59]  # only inside the dropped step (nothing published from it)
    whole = pipes[1].run_steps(t, model, sensor, samples=SensorSamples(
        late, sensor, np.arange(n, dtype=np.int64)))  # one call (replay)
    assert pipes[1].bad_steps == 1 and whole.t_ns.size == n - 1
    np.testing.assert_allclose(whole.drift_std, band, rtol=1e-12)

def test_run_with_events_equals_the_loop() -> None:
    rng = np.random.default_rng(5)
    n = 600
    theta = np.cumsum(rng.normal(0.0, 0.3, n))
    upd = rng.random(n) > 0.1
    events: list[StepEvent | None] = [None] * n
    for i in rng.choice(n, 120, replace=False).tolist():
        k = int(rng.integers(0, 3))
        events[i] = StepEvent(tuple(rng.normal(0.0, 1.0, k).tolist()), 0.3 + rng.random())
    ref = DriftStd(0.9, 0.1, window=200)
    loop = np.array([ref.step(float(theta[i - 1]) if i else 0.0, float(theta[i]),
                              bool(upd[i]), events[i]) for i in range(n)])
    ds = DriftStd(0.9, 0.1, window=200)
    parts = [ds.run(0.0, theta[:250], upd[:250], events[:250]),
             ds.run(float(theta[249]), theta[250:], upd[250:], events[250:])]
    np.testing.assert_allclose(np.concatenate(parts), loop, rtol=1e-9)
    got, want = ds.to_dict(), ref.to_dict()
    for key in ("a", "b"):
        np.testing.assert_allclose(got["sums"][key], want["sums"][key], rtol=1e-9)
    np.testing.assert_allclose(got["q"], want["q"], rtol=1e-9)
    assert got["poles"] == want["poles"]
    assert {k: v for k, v in got.items() if k not in ("sums", "q", "poles")} == pytest.approx(
        {k: v for k, v in want.items() if k not in ("sums", "q", "poles")}, rel=1e-9)


def test_event_steps_use_the_filters_own_p00() -> None:
    """Before the fit the band of an event step is sqrt(P00 sigma_v^2), sigma_v^2 the mean of
    e^2 / S; samples off the grid reach the pipeline's event path."""
    ds = DriftStd(0.9, 1.0)
    ds.step(0.0, 0.0, False, StepEvent((2.0,), 0.5))
    assert ds.value == pytest.approx(np.sqrt(0.5 * 4.0))
    pipe = StepPipeline.create(a=0.9, delay_steps=0, noise_ratio=1.0)
    t = (np.arange(1, 41) * 100_000_000).astype(np.int64)
    model = np.full(40, 100.0)
    ts = t[::10] - 30_000_000  # a 1 Hz sensor, off the grid
    samples = SensorSamples(ts, np.full(ts.size, 110.0), np.arange(0, 40, 10, dtype=np.int64))
    batch = pipe.run_steps(t, model, np.full(40, np.nan), samples=samples)
    std = batch.drift_std
    assert np.isfinite(std).all()
    # between samples sigma_v^2 is kept and the filter's P00 grows by rho each step
    assert (np.diff(std[10:20]) > 0.0).all() and (np.diff(std[20:30]) > 0.0).all()


def coverage(tmp_path: Path, extra: list[str]) -> float:
    bag, out = tmp_path / "in", tmp_path / "out"
    assert main(["synth", str(bag), "--scenario", "soi-steps", "--seed", "0", *extra]) == 0
    assert main(["replay", str(bag), str(out), "--metrics-skip", "15"]) == 0
    td, dr, sd = (read_series(out if n != "true_drift" else bag, f"nox/{n}")
                  for n in ("true_drift", "drift", "drift_std"))
    t, i1, i2 = np.intersect1d(dr.t_ns, sd.t_ns, return_indices=True)
    keep = t >= td.t_ns[0] + 15 * 10**9
    err = dr.values[i1][keep] - np.interp(t[keep], td.t_ns, td.values)
    std = sd.values[i2][keep]
    assert keep.sum() > 500 and np.isfinite(std).all()
    return float(np.mean(np.abs(err) <= 2.0 * std))


@pytest.mark.parametrize("extra", [[], ["--sensor-rate", "1", "--sensor-jitter", "0.03"]])
def test_coverage_on_synth_benches(tmp_path: Path, extra: list[str]) -> None:
    """On soi-steps at the default sensor (dropouts) and a jittered 1 Hz one (every step an
    event step; the band was 6.5x the error with theta-hat's steps / k1), ±2 std covers
    90-99 % of the steps after 15 s."""
    cov = coverage(tmp_path, extra)
    assert 0.9 <= cov <= 0.99, cov


def test_a_refused_event_step_grows_p_and_the_mirror_follows(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The observer refuses a step (its state is kept): the per-sample filter's P grows over
    the step's period all the same (the drift walks on), as drift_std's mirror of it does;
    before, P stood still and the mirror stayed apart for 340 steps."""
    rng = np.random.default_rng(4)
    n = 400
    t = (np.arange(1, n + 1) * 100_000_000).astype(np.int64)
    model = 200.0 + 20.0 * np.sin(np.arange(n) / 50.0)
    sensor = model + 30.0 + rng.normal(0.0, 5.0, n)
    pipe = StepPipeline.create(a=0.9, delay_steps=3, noise_ratio=1e-4)
    obs = pipe.observer
    real = obs.step
    calls = [0]

    def step(m: float, y: float | None) -> float:  # the 60th step: refused
        calls[0] += 1
        if calls[0] == 60:
            obs.rejected_steps += 1
            return obs.drift
        return real(m, y)

    monkeypatch.setattr(obs, "step", step)
    apart = []
    p11 = []
    for k in range(n):  # each sample 37 ms before its step's grid time: event steps
        s = SensorSamples(t[k:k + 1] - 37_000_000, sensor[k:k + 1], np.zeros(1, dtype=np.int64))
        pipe.run_steps(t[k:k + 1], model[k:k + 1], sensor[k:k + 1], samples=s)
        cov = pipe.covariance
        p11.append(cov.p11)
        if not np.allclose(pipe.drift_std._model.p, [cov.p11, cov.p12, cov.p22], rtol=1e-9):
            apart.append(k)
    assert obs.rejected_steps == 1
    assert p11[59] == pytest.approx(p11[58] + 1e-4, rel=1e-9)  # + ρ over the refused period
    assert apart == []
