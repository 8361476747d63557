"""The managed node (``drift-observer node --lifecycle``), driven as a lifecycle manager or
``ros2 lifecycle set`` drives it: ``~/change_state`` and ``~/get_state`` service calls
(lifecycle_msgs) from another node, over loopback DDS, to the node in its own process.

Checked: it starts unconfigured; nothing is published before activation (inactive: inputs
are not taken, no output, no diagnostics); deactivate writes a checkpoint with the current
θ̂; cleanup releases the state file (another node can take it); a configure after cleanup
restores θ̂ from the checkpoint; once active it gives the plain node's results (against
offline ``replay`` of the same bag under sim time, the plain node's own criterion in
test_live_vs_replay.py); ``autostart`` configures and activates by itself; a bad parameter
fails the transition, not the process.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drift_observer.core.params import Params
from drift_observer.io.bags import read_series
from drift_observer.io.persistence import StateStore
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

pytest.importorskip("rclpy")
pytest.importorskip("lifecycle_msgs")
from _ros_probe import Recorder, recorder
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_msgs.msg import Float64

pytestmark = pytest.mark.ros
CLI = [sys.executable, "-m", "drift_observer.cli"]
OUTPUTS = ["nox/estimate", "nox/drift", "nox/estimate_aligned", "nox/drift_std"]


class Manager:
    """The lifecycle services of /drift_observer, called from the recorder's node."""

    def __init__(self, rec: Recorder, node: str = "/drift_observer") -> None:
        self.rec = rec
        self.change = rec.node.create_client(ChangeState, f"{node}/change_state")
        self.get = rec.node.create_client(GetState, f"{node}/get_state")

    def _call(self, client: Any, request: Any) -> Any:
        assert self.rec.spin_until(client.service_is_ready, 30.0), "no lifecycle service"
        future = client.call_async(request)
        assert self.rec.spin_until(future.done, 30.0), "no answer"
        return future.result()

    def state(self) -> str:
        return str(self._call(self.get, GetState.Request()).current_state.label)

    def set(self, transition: int) -> bool:
        return bool(self._call(self.change, ChangeState.Request(
            transition=Transition(id=transition))).success)


@contextmanager
def managed_node(env: dict[str, str], *ros_args: str) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen([*CLI, "node", "--lifecycle", "--ros-args", *ros_args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        proc.communicate(timeout=10)


def _feed(rec: Recorder, pubs: tuple[Any, Any], seconds: float, drift: float) -> None:
    """Model 100 ppm at 50 Hz, sensor 100 + drift (so θ̂ moves towards ``drift``)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pubs[0].publish(Float64(data=100.0))
        pubs[1].publish(Float64(data=100.0 + drift))
        rec.spin_until(lambda: False, 0.02)


def _count(rec: Recorder) -> int:
    return len(rec.messages)


def test_transitions_by_service_calls(tmp_path: Path, ros_env: dict[str, str]) -> None:
    state_file = tmp_path / "state.yaml"
    with managed_node(ros_env, "-p", f"state_file:={state_file}", "-p", "noise_ratio:=10.0",
                      "-p", "qos_reliability:=reliable") as proc, \
            recorder(OUTPUTS) as rec:
        diags: list[Any] = []
        from diagnostic_msgs.msg import DiagnosticArray

        rec.node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
        pubs = (rec.node.create_publisher(Float64, "nox/model", 10),
                rec.node.create_publisher(Float64, "nox/sensor", 10))
        mgr = Manager(rec)
        assert mgr.state() == "unconfigured"
        # Unconfigured: parameters declared, no publishers, nothing taken.
        assert rec.node.count_publishers("nox/drift") == 0
        assert mgr.set(Transition.TRANSITION_CONFIGURE)
        assert mgr.state() == "inactive"
        assert rec.spin_until(lambda: rec.node.count_publishers("nox/drift") == 1, 10.0)
        _feed(rec, pubs, 1.5, drift=30.0)
        assert _count(rec) == 0 and diags == []  # inactive: no output, no diagnostics
        assert rec.node.count_subscribers("nox/model") == 0  # inputs not taken
        assert not state_file.exists()  # no checkpoint before the first step

        assert mgr.set(Transition.TRANSITION_ACTIVATE)
        assert mgr.state() == "active"
        assert rec.spin_until(lambda: rec.node.count_subscribers("nox/model") == 1, 10.0)
        _feed(rec, pubs, 3.0, drift=30.0)
        assert rec.spin_until(lambda: len(rec.values("nox/drift")) > 10 and len(diags) > 0,
                              5.0)
        drift_active = rec.values("nox/drift")[-1]
        assert 5.0 < drift_active < 40.0  # it has learned (most of) the 30 ppm offset

        assert mgr.set(Transition.TRANSITION_DEACTIVATE)
        assert mgr.state() == "inactive"
        rec.spin_until(lambda: False, 0.5)  # what was in flight
        n, n_diag, n_drift = _count(rec), len(diags), len(rec.values("nox/drift"))
        saved = yaml.safe_load(state_file.read_text())  # the checkpoint of deactivate
        assert saved["drift"] == pytest.approx(rec.values("nox/drift")[-1], abs=1e-9)
        _feed(rec, pubs, 1.5, drift=30.0)
        assert _count(rec) == n and len(diags) == n_diag  # stopped stepping and publishing

        # The state file is held while configured ...
        with pytest.raises(ValueError, match="in use by pid"):
            StateStore(str(state_file), 1e6).load()
        assert mgr.set(Transition.TRANSITION_CLEANUP)
        assert mgr.state() == "unconfigured"
        assert rec.spin_until(lambda: rec.node.count_publishers("nox/drift") == 0, 10.0)
        # ... and released by cleanup.
        other = StateStore(str(state_file), 1e6)
        assert other.load().drift == pytest.approx(saved["drift"], abs=1e-12)
        other.close()

        # Configure again: θ̂ restored from the checkpoint; active again: outputs resume.
        assert mgr.set(Transition.TRANSITION_CONFIGURE)
        assert mgr.set(Transition.TRANSITION_ACTIVATE)
        assert rec.spin_until(lambda: rec.node.count_subscribers("nox/model") == 1, 10.0)
        _feed(rec, pubs, 1.0, drift=saved["drift"])
        assert rec.spin_until(lambda: len(rec.values("nox/drift")) > n_drift + 3, 5.0)
        first_again = rec.values("nox/drift")[n_drift]
        assert first_again == pytest.approx(saved["drift"], abs=0.5)
        # An invalid transition is refused (active -> cleanup), the state stays.
        assert not mgr.set(Transition.TRANSITION_CLEANUP)
        assert mgr.state() == "active"
        assert mgr.set(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert rec.spin_until(lambda: rec.node.count_publishers("nox/drift") == 0, 10.0)
        proc.wait(timeout=20)  # finalized: the process ends by itself
    assert proc.returncode == 0
    final = yaml.safe_load(state_file.read_text())
    assert np.isfinite(final["drift"])


def test_bad_parameter_fails_the_configure_not_the_process(
        tmp_path: Path, ros_env: dict[str, str]) -> None:
    with managed_node(ros_env, "-p", "a:=2.0") as proc, recorder([]) as rec:
        mgr = Manager(rec)
        assert mgr.state() == "unconfigured"
        assert not mgr.set(Transition.TRANSITION_CONFIGURE)
        assert mgr.state() == "unconfigured"
        assert proc.poll() is None
    assert proc.returncode == 0


def test_autostart_bad_parameter_is_one_line(ros_env: dict[str, str]) -> None:
    res = subprocess.run([*CLI, "node", "--lifecycle", "--ros-args", "-p", "autostart:=true",
                          "-p", "a:=2.0"], env=ros_env, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        "drift-observer node: error: invalid parameter: a must be in [0, 0.999999999], got 2.0"]


def test_active_managed_node_matches_replay_like_the_plain_node(
        tmp_path: Path, ros_env: dict[str, str]) -> None:
    """Configured and activated by service calls, under sim time with ``play --clock``: the
    drift step by step and the estimate message by message equal offline replay's, the
    criterion the plain node meets (test_live_vs_replay.py)."""
    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=16.0, warmup=3.0,
                                     step_period=4.0, seed=7, jitter=0.0))
    replay_bag(bag, tmp_path / "replayed", Params())
    ref = read_series(tmp_path / "replayed", "nox/drift").values
    ref_est = read_series(tmp_path / "replayed", "nox/estimate").values
    with managed_node(ros_env, "-p", "use_sim_time:=true", "-p", "qos_reliability:=reliable"
                      ), recorder(["nox/drift", "nox/estimate"]) as rec:
        mgr = Manager(rec)
        assert mgr.set(Transition.TRANSITION_CONFIGURE)
        assert mgr.set(Transition.TRANSITION_ACTIVATE)
        assert mgr.state() == "active"
        play = subprocess.Popen(
            [*CLI, "play", str(bag), "--clock", "--rate", "2", "--wait-subscribers", "1",
             "--delay", "0.5", "--topics", "nox/model", "nox/sensor"],
            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            rec.spin_until(lambda: play.poll() is not None, 90.0)  # taking every output
            # taking every output: until the last estimates arrive (a loaded machine delivers
            # them late), at most 10 s, then 1 s more for anything after them
            rec.spin_until(lambda: len(rec.values("nox/estimate")) >= ref_est.size - 1, 10.0)
            rec.spin_until(lambda: False, 1.0)
        finally:
            if play.poll() is None:
                play.kill()
            _, err = play.communicate(timeout=10)
        # (a busy machine may hold play below --rate, which it says: not a failure here)
        assert play.returncode == 0 and "gave up waiting" not in err, err
        got = np.array(rec.values("nox/drift"))
        got_est = np.array(rec.values("nox/estimate"))
    assert ref.size - 1 <= got.size <= ref.size
    assert np.abs(got - ref[: got.size]).max() < 1e-9
    # A model message on a grid time gets its estimate once the clock has passed that time
    # (its own step, as replay: docs/node.md): the bag's last one is still pending.
    assert ref_est.size - 1 <= got_est.size <= ref_est.size
    assert np.abs(got_est - ref_est[: got_est.size]).max() < 1e-9


def test_autostart_is_active_at_once(ros_env: dict[str, str]) -> None:
    with managed_node(ros_env, "-p", "autostart:=true") as proc, recorder([]) as rec:
        mgr = Manager(rec)
        assert mgr.state() == "active"
        assert rec.spin_until(lambda: rec.node.count_subscribers("nox/model") == 1, 10.0)
    assert proc.returncode == 0
    assert State.PRIMARY_STATE_ACTIVE == 3


@pytest.mark.parametrize("value, kind", [("hello", "string"), ("1", "integer")])
def test_autostart_of_another_type_is_one_line(ros_env: dict[str, str], value: str,
                                               kind: str) -> None:
    """Hostile values of the managed node's own parameter: one line, exit 1, no traceback."""
    res = subprocess.run([*CLI, "node", "--lifecycle", "--ros-args", "-p",
                          f"autostart:={value}"], env=ros_env, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        "drift-observer node: error: invalid parameter: autostart must be true or false "
        f"(bool), got {kind}: '{value}'"]


def test_the_nav2_lifecycle_manager_sequence(tmp_path: Path, ros_env: dict[str, str]) -> None:
    """What ``nav2_lifecycle_manager`` does with ``node_names: [drift_observer]``,
    ``autostart: true``, ``bond_timeout: 0.0`` (launch/nav2_lifecycle.launch.py), call by
    call, as in navigation2's nav2_lifecycle_manager/src/lifecycle_manager.cpp
    (``startup``: ``changeStateForAllNodes`` CONFIGURE then ACTIVATE; ``shutdownAllNodes``:
    DEACTIVATE, CLEANUP, UNCONFIGURED_SHUTDOWN; ``changeStateForNode``: ``change_state``,
    then ``get_state`` must be the transition's goal state, else "Failed to change state";
    with ``bond_timeout`` 0 no bond is made). Before configure the parameters are declared
    (issue 26 §5), the overrides are their values and a read-only one gets rcl's refusal
    (§7)."""
    from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters

    from drift_observer.core.params import SPECS

    state_file = tmp_path / "state.yaml"
    with managed_node(ros_env, "-p", f"state_file:={state_file}", "-p",
                      "sample_period:=0.2") as proc, recorder([]) as rec:
        mgr = Manager(rec)
        assert mgr.state() == "unconfigured"  # LifecycleServiceClient: the node is there
        names = mgr._call(rec.node.create_client(ListParameters,
                                                 "/drift_observer/list_parameters"),
                          ListParameters.Request()).result.names
        assert set(SPECS) <= set(names)
        got = mgr._call(rec.node.create_client(GetParameters, "/drift_observer/get_parameters"),
                        GetParameters.Request(names=["sample_period"])).values
        assert got[0].double_value == 0.2
        from node_support import param_msg

        r = mgr._call(rec.node.create_client(SetParameters, "/drift_observer/set_parameters"),
                      SetParameters.Request(parameters=[param_msg("sample_period", 0.5)]))
        assert r.results[0].reason == "Trying to set a read-only parameter: sample_period."
        goals = [(Transition.TRANSITION_CONFIGURE, "inactive"),
                 (Transition.TRANSITION_ACTIVATE, "active"),
                 (Transition.TRANSITION_DEACTIVATE, "inactive"),
                 (Transition.TRANSITION_CLEANUP, "unconfigured"),
                 (Transition.TRANSITION_UNCONFIGURED_SHUTDOWN, "finalized")]
        for transition, goal in goals:
            assert mgr.set(transition), transition
            assert mgr.state() == goal, transition
        proc.wait(timeout=20)
    assert proc.returncode == 0
    assert yaml.safe_load(state_file.read_text())["drift"] == 0.0
