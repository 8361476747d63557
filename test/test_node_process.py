"""The node as a real process: params file, param client, kill -9 persistence, SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rclpy")

from node_support import Lines, Probe, node_cmd, node_process, param_cli, ros_context
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

pytestmark = [pytest.mark.ros, pytest.mark.slow]

_EXECUTORS: dict[Node, SingleThreadedExecutor] = {}


@pytest.fixture
def probe() -> Iterator[tuple[Context, Node, Probe]]:
    import rclpy

    with ros_context() as ctx:
        node = rclpy.create_node("process_probe", context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        _EXECUTORS[node] = executor
        try:
            yield ctx, node, Probe(node)
        finally:
            executor.shutdown()
            del _EXECUTORS[node]
            node.destroy_node()


def spin_until(node: Node, cond: object, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < end, f"timed out waiting for {what}"
        _EXECUTORS[node].spin_once(timeout_sec=0.01)


def test_params_file_and_param_client(ros_env: dict[str, str], repo_root: Path,
                                      probe: tuple[Context, Node, Probe]) -> None:
    _, node, p = probe
    cfg = repo_root / "config" / "drift_observer.yaml"
    with node_process(ros_env, "--params-file", str(cfg), "-p", "a:=0.8") as proc:
        spin_until(node, lambda: p.pub_model.get_subscription_count() > 0, 20, "node")
        r = param_cli(ros_env, "get", "a")
        assert r.returncode == 0 and r.stdout.strip() == "a = 0.8 (double)", r
        r = param_cli(ros_env, "get", "max_delay")
        assert r.stdout.strip() == "max_delay = 5.0 (double)"
        r = param_cli(ros_env, "set", "noise_ratio", "2")  # integer for a double
        assert r.returncode == 0, r.stderr
        r = param_cli(ros_env, "set", "tau", "9")
        assert r.returncode == 1 and r.stderr == (
            "drift-observer param: error: /drift_observer rejected tau=9: tau must be in "
            "[0, 5] s (max_delay), got 9.0\n")
        r = param_cli(ros_env, "set", "a", "'0.5'")  # a quoted string is not a double
        assert r.returncode == 1 and r.stderr == (
            "drift-observer param: error: /drift_observer rejected a='0.5': a must be a "
            "number (double), got a string: '0.5'\n")
        r = param_cli(ros_env, "set", "valid_range", "[0, 10]")  # integers for doubles
        assert r.returncode == 1 and r.stderr.endswith(
            "rejected valid_range=[0, 10]: Trying to set a read-only parameter: "
            "valid_range.\n")
        r = param_cli(ros_env, "set", "a", "0.7", "tau", "6")  # atomic: all or nothing
        assert r.returncode == 1
        r = param_cli(ros_env, "set", "a", "0.7", "tau", "0.4")
        assert r.returncode == 0 and "a=0.7, tau=0.4" in r.stdout, r.stderr
        r = param_cli(ros_env, "get", "a")
        assert r.stdout.strip() == "a = 0.7 (double)"
        r = param_cli(ros_env, "set", "sample_period", "0.2")
        assert r.returncode == 1 and r.stderr.endswith(
            "rejected sample_period=0.2: Trying to set a read-only parameter: "
            "sample_period.\n")
        r = param_cli(ros_env, "get", "no_such")
        assert r.returncode == 1 and "no parameter 'no_such'" in r.stderr
        r = param_cli(ros_env, "set", "nosuch", "1")
        assert r.returncode == 1, r
        assert r.stderr.strip() == (
            "drift-observer param: error: node /drift_observer has no parameter 'nosuch'")
        r = param_cli(ros_env, "set", "a", "0.6", "nosuch", "1", "tau", "0.5", "bad", "2")
        assert r.returncode == 1 and "has no parameters 'nosuch', 'bad'" in r.stderr, r
        r = param_cli(ros_env, "get", "a")
        assert r.stdout.strip() == "a = 0.7 (double)"  # nothing was set
        r = param_cli(ros_env, "get", "a", "--node", "/nobody", "--timeout", "1")
        assert r.returncode == 3 and r.stderr == (
            "drift-observer param: error: node /nobody not found (no get_parameters service "
            "within 1 s; check the name, ROS_DOMAIN_ID and discovery range)\n")
        # The node's estimate answers a model message.
        def got() -> bool:
            p.publish(model=42.0)
            return bool(p.estimate)
        spin_until(node, got, 10, "estimate")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out
        assert "Traceback" not in out
        assert "parameters changed: a=0.7, tau=0.4" in out


def test_bad_start_parameter_is_one_line_error(ros_env: dict[str, str]) -> None:
    with node_process(ros_env, "-p", "a:=1.5") as proc:
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert out.strip().splitlines()[-1].endswith("a must be in [0, 0.999999999], got 1.5")
    assert "Traceback" not in out


_BAD_YAML = "drift_observer:\n  ros__parameters:\n    a: [0.5, 1\n    tau: 2\n"


@pytest.mark.parametrize("entry", ["drift-observer node", "drift_observer_node"])
@pytest.mark.parametrize(
    ("ros_args", "expected"),
    [
        (["--params-file", "/nonexistent/p.yaml"],
         "params file /nonexistent/p.yaml: no such file"),
        (["-p", "a"], "invalid ROS arguments: Couldn't parse parameter override rule: '-p a'"),
        (["-p", "a:=[1,"], "invalid ROS arguments: Couldn't parse parameter override rule"),
        # read by the one reader before rcl sees it: the file, the line and the column
        (["--params-file", "{bad}"], "bad.yaml: not valid YAML: did not find expected ',' or ']'"),
        (["--params-file"], "invalid ROS arguments: Couldn't parse trailing --params-file"),
        (["-r", "foo"], "invalid ROS arguments: Couldn't parse remap rule"),
    ],
)
def test_bad_ros_args_are_one_line_and_exit_2(
    ros_env: dict[str, str], tmp_path: Path, entry: str, ros_args: list[str], expected: str
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(_BAD_YAML)
    args = [str(bad) if a == "{bad}" else a for a in ros_args]
    if entry == "drift-observer node":
        cmd = node_cmd(*args)
    else:  # the console script ros2 run starts: drift_observer.ros.node:main
        cmd = [sys.executable, "-c", "import sys; from drift_observer.ros.node import main; "
               "sys.exit(main())", "--ros-args", *args]
    r = subprocess.run(cmd, env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    prog = "drift-observer node" if entry == "drift-observer node" else "drift_observer_node"
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), r.stderr
    assert expected.replace("{bad}", str(bad)) in lines[0] and ".c:" not in lines[0]


def test_unknown_start_parameter_is_warned_about(ros_env: dict[str, str]) -> None:
    with node_process(ros_env, "-p", "noise_raito:=2.0") as proc:
        assert proc.stdout is not None
        seen = []
        for line in proc.stdout:
            seen.append(line)
            if "noise_ratio=" in line:  # the start-up summary
                break
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    text = "".join(seen) + out
    assert "WARN" in text and "ignoring unknown parameter(s) noise_raito" in text, text
    assert proc.returncode == 0


def test_checkpoint_survives_kill_9_and_sigterm(ros_env: dict[str, str], tmp_path: Path,
                                                 probe: tuple[Context, Node, Probe]) -> None:
    _, node, p = probe
    state = tmp_path / "theta.json"
    args = ("-p", f"state_file:={state}", "-p", "sample_period:=0.05")
    with node_process(ros_env, *args) as proc:
        spin_until(node, lambda: p.pub_model.get_subscription_count() > 0, 20, "node")

        def converged() -> bool:
            p.publish(model=70.0, sensor=100.0)  # drift 30
            time.sleep(0.01)
            return state.exists() and abs(json.loads(state.read_text())["drift"] - 30) < 0.5
        spin_until(node, converged, 20, "checkpoint near 30")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    saved = json.loads(state.read_text())["drift"]
    with node_process(ros_env, *args) as proc:
        spin_until(node, lambda: p.pub_model.get_subscription_count() > 0, 20, "restart")
        drain_killed(node, p.estimate)

        def estimate() -> bool:
            p.publish(model=10.0)  # no sensor: the estimate is model + restored drift
            return bool(p.estimate)
        spin_until(node, estimate, 10, "estimate")
        assert p.estimate[-1][1] == pytest.approx(10.0 + saved, abs=1e-9)
        for _ in range(20):  # move theta-hat to ~50, then SIGTERM: final checkpoint
            p.publish(model=50.0, sensor=100.0)
            rclpy_spin(node, 0.05)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
    assert proc.returncode == 0 and "Traceback" not in out
    assert f"restored drift {saved:g} ppm" in out
    assert "checkpoint written" in out
    final = json.loads(state.read_text())["drift"]
    assert final != saved and final > saved
    # A corrupt checkpoint is kept aside and the node starts from initial_drift.
    state.write_text("garbage")
    with node_process(ros_env, *args, "-p", "initial_drift:=3.0") as proc:
        p.diagnostics.clear()
        spin_until(node, lambda: p.last_diag() is not None
                   and p.last_diag()[2]["drift_ppm"] == "3", 20, "restart")  # type: ignore[index]
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    assert "is corrupt" in out and "WARN" in out
    assert len(list(tmp_path.glob("theta.json.corrupt-*"))) == 1
    assert json.loads(state.read_text())["drift"] == 3.0


def rclpy_spin(node: Node, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _EXECUTORS[node].spin_once(timeout_sec=0.01)


def drain_killed(node: Node, *stores: list[Any], quiet: float = 0.5,
                 timeout: float = 20.0) -> None:
    """Take what a killed node sent until ``stores`` have had no message for ``quiet``
    seconds, then empty them. (A fixed drain time lost the race on a loaded machine: the
    probe's queues still held the killed node's estimates, which then passed for the
    restarted node's.)"""
    end = time.monotonic() + timeout
    sizes = [len(s) for s in stores]
    last_change = time.monotonic()
    while time.monotonic() - last_change < quiet and time.monotonic() < end:
        _EXECUTORS[node].spin_once(timeout_sec=0.01)
        now = [len(s) for s in stores]
        if now != sizes:
            sizes, last_change = now, time.monotonic()
    for s in stores:
        s.clear()


def _started(line: str) -> bool:
    return "noise_ratio=" in line and "k1=" in line  # the start-up summary


@pytest.mark.parametrize(("value", "kind"), [("hello", "string"), ("1", "integer")])
def test_use_sim_time_that_is_not_a_bool_is_one_line(ros_env: dict[str, str], value: str,
                                                     kind: str) -> None:
    """Issue 8.8: was a traceback (rclpy's InvalidParameterTypeException)."""
    r = subprocess.run(node_cmd("-p", f"use_sim_time:={value}"), env=ros_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == ("drift-observer node: error: invalid parameter: use_sim_time must be "
                        f"true or false (bool), got {kind}: '{value}'\n")


def test_params_file_typo_in_the_node_section_stops_the_node(ros_env: dict[str, str],
                                                             tmp_path: Path) -> None:
    """Issue 11.6: the node used to warn and run on the default tau while replay exits 1.
    Now both refuse, naming the closest name; '/**' names may be other nodes' business, so
    they are a WARN naming the closest name (issue 26 §6), not an error."""
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters: {other_gain: 3}\n"
                 "drift_observer:\n  ros__parameters: {typo_tau: 0.5}\n")
    r = subprocess.run(node_cmd("--params-file", str(f)), env=ros_env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == (f"drift-observer node: error: invalid parameter: params file {f}: "
                        "unknown parameter(s) typo_tau (did you mean tau?) in section "
                        "'drift_observer'\n")
    rp = subprocess.run([sys.executable, "-m", "drift_observer.cli", "replay", "in", "out",
                         "--params", str(f)], env=ros_env, capture_output=True, text=True,
                        timeout=60)
    assert rp.returncode == 1 and "typo_tau (did you mean tau?)" in rp.stderr
    f.write_text("/**:\n  ros__parameters: {other_gain: 3, tau: 0.5}\n")
    with node_process(ros_env, "--params-file", str(f)) as proc:
        lines = Lines(proc)
        line = lines.until(_started, 30, "the start-up summary")
        assert "tau=0.5 s" in line
        proc.send_signal(signal.SIGINT)
        out = lines.rest(15)
    assert proc.returncode == 0
    (warn,) = [ln for ln in out.splitlines() if "other_gain" in ln]
    assert "WARN" in warn and warn.endswith(
        f"params file {f}: section '/**' sets other_gain, which /drift_observer does not "
        "declare: ignored (fix the name, or move it to the section of the node it is for)")


@pytest.mark.parametrize("kind", ["fifo", "dev_zero"])
def test_state_file_that_is_not_a_regular_file_is_a_warning(
    ros_env: dict[str, str], tmp_path: Path, kind: str
) -> None:
    """Issue 8.6: a FIFO hung the node before its first log line, deaf to SIGINT and
    SIGTERM; a symlink to /dev/zero grew its memory ~300 MB/s."""
    state = tmp_path / "theta.json"
    if kind == "fifo":
        os.mkfifo(state)
    else:
        state.symlink_to("/dev/zero")
    with node_process(ros_env, "-p", f"state_file:={state}") as proc:
        lines = Lines(proc)
        warn = lines.until(lambda s: "state_file" in s and "WARN" in s, 30, "the warning")
        what = "a FIFO" if kind == "fifo" else "a character device"
        assert (f"state_file: {state} is {what}, not a regular file: not read or written "
                "(no persistence)") in warn
        lines.until(_started, 30, "the start-up summary")
        proc.send_signal(signal.SIGTERM)
        out = lines.rest(15)
    assert proc.returncode == 0 and "Traceback" not in out
    assert "checkpoint written" not in out
    assert state.is_symlink() or stat.S_ISFIFO(os.stat(state).st_mode)  # left alone


def test_one_state_file_has_one_writer_and_a_missing_directory_is_said_once(
    ros_env: dict[str, str], tmp_path: Path, probe: tuple[Context, Node, Probe]
) -> None:
    """Issue 8.7 (two processes, one state file: the second is refused at start) and
    issue 8.13 (a state_file in a directory that does not exist: said once, at start)."""
    _, node, p = probe
    state = tmp_path / "theta.json"
    with node_process(ros_env, "-p", f"state_file:={state}") as first:
        lines = Lines(first)
        lines.until(_started, 30, "the first node")
        r = subprocess.run(node_cmd("-r", "__node:=second", "-p", f"state_file:={state}"),
                           env=ros_env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and r.stdout == ""
        assert r.stderr == (f"drift-observer node: error: state_file {state} is in use by "
                            f"pid {first.pid} (it holds {state}.lock); give each node its "
                            "own state_file\n")
        first.send_signal(signal.SIGINT)
        lines.rest(15)
    assert first.returncode == 0
    missing = tmp_path / "later" / "theta.json"
    with node_process(ros_env, "-p", f"state_file:={missing}", "-p",
                      "sample_period:=0.05") as proc:
        lines = Lines(proc)
        lines.until(_started, 30, "the start-up summary")
        spin_until(node, lambda: p.pub_model.get_subscription_count() > 0, 20, "node")
        p.diagnostics.clear()
        for i in range(60):  # the drift moves: a checkpoint is due every second
            p.publish(model=70.0 + i, sensor=100.0)
            rclpy_spin(node, 0.05)
        spin_until(node, lambda: len(p.diagnostics) >= 3, 20, "three checkpoint periods")
        level, msg, _ = p.last_diag()  # type: ignore[misc]
        notice = (f"cannot write {missing}: directory {missing.parent} does not exist (no "
                  "checkpoint is written until it does)")
        assert level == 1 and notice in msg
        proc.send_signal(signal.SIGINT)
        out = lines.rest(15)
    said = [line for line in lines.seen if "does not exist" in line]
    assert len(said) == 1 and notice in said[0] and "WARN" in said[0], out
    start = next(i for i, line in enumerate(lines.seen) if _started(line))
    assert lines.seen.index(said[0]) < start  # at start, before the summary


def test_drift_map_survives_kill_9(ros_env: dict[str, str], tmp_path: Path,
                                   probe: tuple[Context, Node, Probe]) -> None:
    """The map is checkpointed with θ̂ (every second): after kill -9 the restarted node has
    it, and its nox/estimate_map uses it at once."""
    _, node, p = probe
    state = tmp_path / "state.json"
    args = ("-p", f"state_file:={state}", "-p", "sample_period:=0.05",
            "-p", "drift_map.enabled:=true", "-p", "a:=0.8", "-p", "tau:=0.2")
    with node_process(ros_env, *args) as proc:
        spin_until(node, lambda: p.pub_speed.get_subscription_count() > 0, 20, "node")

        def learned() -> bool:
            p.publish(model=70.0, sensor=100.0, speed=2000.0, fuel=25.0)  # drift 30
            time.sleep(0.01)
            if not state.exists():
                return False
            v = json.loads(state.read_text()).get("drift_map", {}).get("map", {})
            node_value = v.get("values", [[None] * 5] * 5)[2][2]
            return node_value is not None and abs(node_value - 30.0) < 0.5
        spin_until(node, learned, 30, "a learned map in the checkpoint")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    saved = json.loads(state.read_text())["drift_map"]["map"]["values"][2][2]
    with node_process(ros_env, *args) as proc:
        spin_until(node, lambda: p.pub_speed.get_subscription_count() > 0, 20, "restart")
        drain_killed(node, p.estimate_map)

        def estimate() -> bool:  # model and operating point, no sensor: steps run, the
            p.publish(model=10.0, speed=2000.0, fuel=25.0)  # map is used (no learning)
            rclpy_spin(node, 0.02)
            return len(p.estimate_map) > 20
        spin_until(node, estimate, 10, "estimate_map")
        assert p.estimate_map[-1] == pytest.approx(10.0 + saved, abs=1e-9)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
    assert proc.returncode == 0 and "Traceback" not in out
    assert "restored the drift map (1 node(s) learned)" in out


def test_sigint_stops_the_node_even_if_inherited_as_ignored(ros_env: dict[str, str]) -> None:
    """Issue 15 item 10: a node started from a script in the background or under nohup
    inherits SIGINT ignored, and ros2 launch stops its nodes with SIGINT: the node installs
    its handler regardless and shuts down cleanly (SIGHUP stays ignored)."""
    from _signals import as_under_nohup

    proc = subprocess.Popen(node_cmd(), env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=as_under_nohup)
    try:
        lines = Lines(proc)
        lines.until(lambda s: "noise_ratio=" in s, 30, "the start-up line")
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert proc.poll() is None, "SIGHUP was not ignored"
        proc.send_signal(signal.SIGINT)
        out = lines.rest(15)
        assert proc.wait(timeout=15) == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert "SIGINT received, shutting down" in out and "Traceback" not in out
