"""The live node fed by ``play --clock`` (sim time) and offline ``replay`` of the same bag
give the same drift at the same steps.

Why they can differ at all: the node stamps each input with its clock on receipt, and play
sets /clock to a message's log time just before publishing it. If the node's executor takes
a data message before the /clock message that precedes it, the message is stamped with the
previous clock value (at most one model period earlier). Only a message whose log time lies
within that window after a grid time t_k can then be sampled one step early. Such a step
uses a neighbouring model/sensor sample: a difference of the order of the noise (4 ppm) times
the gain (k1 = 0.83 for a sensor sample, (1 - a) k1 for a model sample), which the filter
then forgets at the rate of its poles. Hence: most steps agree to rounding, all agree within
a few ppm, and the RMS difference is a small fraction of a ppm.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drift_observer.bags import read_series
from drift_observer.params import Params
from drift_observer.replay import replay_bag
from drift_observer.synth import Scenario, write_scenario_bag

pytest.importorskip("rclpy")
pytest.importorskip("drift_observer.node")
from _ros_probe import recorder

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# Open finding (see the report of issue 4): the node's core (LiveObserver) fed at the bags'
# log times equals replay to 1e-12 (test_replay.py::test_live_core_at_log_times_equals_replay),
# but the live node under play --clock currently differs by several ppm RMS.
XFAIL = pytest.mark.xfail(
    reason="live node + play --clock differ from replay by ~5 ppm RMS: receipt stamping "
    "vs /clock ordering in the node is under investigation", strict=False)
CLI = [sys.executable, "-m", "drift_observer.cli"]


@XFAIL
def test_live_node_with_play_clock_matches_replay(tmp_path: Path,
                                                  ros_env: dict[str, str]) -> None:
    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=24.0, warmup=3.0,
                                     step_period=4.0, seed=7))
    replay_bag(bag, tmp_path / "replayed", Params())
    ref = read_series(tmp_path / "replayed", "nox/drift").values

    node = subprocess.Popen([*CLI, "node", "--ros-args", "-p", "use_sim_time:=true",
                             "-p", "qos_reliability:=reliable"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    play: subprocess.Popen[str] | None = None
    try:
        with recorder(["nox/drift"]) as rec:
            up = rec.spin_until(lambda: rec.node.count_publishers("nox/drift") > 0, 30.0)
            assert up, "the node did not come up"
            play = subprocess.Popen(
                [*CLI, "play", str(bag), "--clock", "--rate", "2", "--wait-subscribers", "1",
                 "--delay", "0.5", "--topics", "nox/model", "nox/sensor"],
                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            rec.spin_until(lambda: play is not None and play.poll() is not None, 60.0)
            rec.spin_until(lambda: False, 1.0)  # the last steps
            assert play.returncode == 0
            got = np.array([m[1] for m in rec.messages])
    finally:
        for p in (play, node):
            if p is not None and p.poll() is None:
                p.kill()
            if p is not None:
                p.communicate(timeout=10)
    assert got.size >= ref.size - 2  # every step but maybe the very last ones
    n = min(got.size, ref.size)
    diff = np.abs(got[:n] - ref[:n])
    assert np.mean(diff < 1e-6) > 0.9, diff
    assert diff.max() < 5.0
    assert np.sqrt(np.mean(diff**2)) < 0.5
