"""The live node fed by ``play --clock`` (sim time) and offline ``replay`` of the same bag
give the same drift at the same steps, and the same estimate at every model message, to
rounding.

The bag has no timestamp jitter, so every 10th model message (and every sensor message) lies
exactly on a step time: the case where "the steps before the message" and "the steps at or
before it" differ. The estimate of such a message uses its own step (DESIGN §12); the node
publishes it once a clock value past that time has arrived and the step has run.

How that holds by construction: play sets /clock to a message's log time before publishing
it (never past the next message's log time, with a gap on both sides so the two arrive in
order), and the node applies /clock and the inputs in their order of arrival
(``drift_observer.ros.live.ArrivalOrder``), stamping each input with the clock value that arrived
before it - exactly its log time - and running step t_k once a clock value past t_k has
arrived. So the node makes replay's steps from replay's samples, however far its executor
lags. (Stamping with the node's ROS clock when the callback ran instead, as before, gave
stamps up to tens of ms late: that clock keeps only the newest /clock value, which had often
moved past a message still waiting in the queue; ~5-7 ppm RMS difference.)
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drift_observer.core.params import Params
from drift_observer.core.pipeline import MapConfig
from drift_observer.io.bags import read_series
from drift_observer.io.map_file import load_map_yaml
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

pytest.importorskip("rclpy")
pytest.importorskip("drift_observer.ros.node")
from _ros_probe import recorder

pytestmark = [pytest.mark.ros, pytest.mark.slow]

CLI = [sys.executable, "-m", "drift_observer.cli"]


@pytest.mark.parametrize("initial_ratio", [0.0, 1e6])  # the steady start, a vague one
def test_live_node_with_play_clock_matches_replay(tmp_path: Path, ros_env: dict[str, str],
                                                  initial_ratio: float) -> None:
    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=24.0, warmup=3.0,
                                     step_period=4.0, seed=7, jitter=0.0))
    replay_bag(bag, tmp_path / "replayed", Params(initial_drift_ratio=initial_ratio))
    ref_t, ref = read_series(tmp_path / "replayed", "nox/drift")
    tm, _ = read_series(bag, "nox/model")
    assert np.isin(tm, ref_t).sum() >= 200  # model stamps on the step grid
    ref_est = read_series(tmp_path / "replayed", "nox/estimate").values

    node = subprocess.Popen([*CLI, "node", "--ros-args", "-p", "use_sim_time:=true",
                             "-p", "qos_reliability:=reliable",
                             "-p", f"initial_drift_ratio:={initial_ratio!r}"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    play: subprocess.Popen[str] | None = None
    try:
        # No /clock subscription of the recorder's own: play --wait-subscribers 1 then waits
        # for the node's (a /clock the recorder alone had matched let play start before the
        # node had it, and the node missed the first steps)
        with recorder(["nox/drift", "nox/estimate"], clock=False) as rec:
            up = rec.spin_until(lambda: rec.node.count_publishers("nox/drift") > 0, 30.0)
            assert up, "the node did not come up"
            play = subprocess.Popen(
                [*CLI, "play", str(bag), "--clock", "--rate", "2", "--wait-subscribers", "1",
                 "--delay", "0.5", "--topics", "nox/model", "nox/sensor"],
                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            rec.spin_until(lambda: play is not None and play.poll() is not None, 60.0)
            rec.spin_until(lambda: False, 1.0)  # the last steps
            assert play.returncode == 0
            got = np.array(rec.values("nox/drift"))
            got_est = np.array(rec.values("nox/estimate"))
            _, play_err = play.communicate(timeout=10)
            assert "warning" not in play_err  # the node subscribed before playing
    finally:
        for p in (play, node):
            if p is not None and p.poll() is None:
                p.kill()
            if p is not None:
                p.communicate(timeout=10)
    # Every step (the node may miss only a last grid time that only replay's other topics
    # reach), the first one included, equal to rounding.
    assert ref.size - 1 <= got.size <= ref.size
    n = got.size
    diff = np.abs(got - ref[:n])
    assert np.mean(diff < 1e-6) == 1.0, diff
    assert diff.max() < 1e-9
    assert np.sqrt(np.mean(diff**2)) < 1e-9
    # nox/estimate at every model message (reliable, loopback: none lost), value by value;
    # one on a grid time is published once the clock has passed it (its step, with every
    # input of that time, DESIGN §12), so the bag's last one, on a grid time, is not.
    assert got_est.size == ref_est.size - 1 and tm[-1] % 100_000_000 == 0
    diff = np.abs(got_est - ref_est[:-1])
    assert diff.max() < 1e-9, (np.flatnonzero(diff >= 1e-9), diff.max())


def test_live_node_with_the_map_matches_replay(tmp_path: Path, ros_env: dict[str, str]) -> None:
    """The same with the drift map on, on the op-map bench: nox/drift, nox/drift_std and
    nox/estimate_map step by step and message by message, and the learned map."""
    bag = tmp_path / "bench"
    # (seed 4: the map is used from 9.6 s, at 64 % of the steps; on seed 3 eq. C's λ finds
    # the evidence for it at 41.6 s only)
    write_scenario_bag(bag, Scenario(scenario="op-map", duration=50.0, warmup=3.0, seed=4,
                                     jitter=0.0, op_map={"dwell_min": 5.0, "dwell_max": 7.0}))
    params = Params.create(**{"drift_map.enabled": True})
    res = replay_bag(bag, tmp_path / "replayed", params, drift_map=MapConfig.from_params(params),
                     map_out=tmp_path / "map.yaml")
    assert res.drift_map is not None and res.drift_map["counters"]["learned_steps"] > 50
    out = tmp_path / "replayed"
    ref = {t: read_series(out, t).values
           for t in ("nox/drift", "nox/drift_std", "nox/estimate", "nox/estimate_map")}
    ref_map = load_map_yaml(tmp_path / "map.yaml").values

    node = subprocess.Popen([*CLI, "node", "--ros-args", "-p", "use_sim_time:=true",
                             "-p", "qos_reliability:=reliable",
                             "-p", "drift_map.enabled:=true"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    play: subprocess.Popen[str] | None = None
    try:
        with recorder(list(ref), arrays=["nox/drift_map"], clock=False) as rec:  # (as above)
            up = rec.spin_until(lambda: rec.node.count_publishers("nox/estimate_map") > 0, 30.0)
            assert up, "the node did not come up"
            play = subprocess.Popen(
                [*CLI, "play", str(bag), "--clock", "--rate", "2", "--wait-subscribers", "1",
                 "--delay", "0.5", "--topics", "nox/model", "nox/sensor", "engine/speed",
                 "engine/fuel_mass"],
                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            rec.spin_until(lambda: play is not None and play.poll() is not None, 90.0)
            n_maps = len(rec.arrays["nox/drift_map"])
            rec.spin_until(lambda: len(rec.arrays["nox/drift_map"]) > n_maps + 1, 5.0)
            assert play.returncode == 0
            got = {t: np.array(rec.values(t)) for t in ref}
            last_map = rec.arrays["nox/drift_map"][-1]
    finally:
        for p in (play, node):
            if p is not None and p.poll() is None:
                p.kill()
            if p is not None:
                p.communicate(timeout=10)
    for topic in ("nox/drift", "nox/drift_std"):
        r, g = ref[topic], got[topic]
        assert r.size - 1 <= g.size <= r.size, topic
        assert np.abs(g - r[: g.size]).max() < 1e-9, topic
    for topic in ("nox/estimate", "nox/estimate_map"):  # (the last on a grid time: pending)
        r, g = ref[topic], got[topic]
        assert g.size == r.size - 1, topic
        assert np.abs(g - r[:-1]).max() < 1e-9, topic
    # The map estimate differs from m + theta-hat where the map is used.
    assert np.mean(np.abs(ref["nox/estimate_map"] - ref["nox/estimate"]) > 1e-6) > 0.3
    live_map = np.array(last_map.data).reshape(ref_map.shape)
    np.testing.assert_array_equal(np.isnan(live_map), np.isnan(ref_map))
    assert np.nanmax(np.abs(live_map - ref_map)) < 1e-9
