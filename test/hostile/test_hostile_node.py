"""The node's file inputs against the hostile corpus, as short real node processes.

* ``--params-file`` (read before rcl sees it): exit 2 with one line naming the file, no hang.
* ``drift_map.file`` and ``state_file``: the node keeps running with one WARN naming the
  file (an empty map / no persistence), ends cleanly on SIGTERM, and the file is untouched.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from hostile_corpus import FILES, Base, Hostile
from node_support import Lines

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TIMEOUT_S = 60.0
#: The kinds a node reads as a params file, a map file and a state file (each a few s).
PARAMS_KINDS = ["params_yaml_fifo", "params_yaml_dev_zero", "params_yaml_directory",
                "params_alias_bomb", "params_deep_nesting", "params_int_400_digits",
                "params_non_utf8", "params_oversize"]
MAP_KINDS = ["map_yaml_fifo", "map_yaml_dev_zero", "map_alias_bomb_list", "map_non_utf8",
             "map_values_int_400"]
STATE_KINDS = ["map_yaml_fifo", "map_yaml_dev_zero", "map_yaml_directory"]
BY_NAME = {h.name: h for h in FILES}


def _make(h: Hostile, tmp_path: Path) -> Path:
    home = tmp_path / h.name
    home.mkdir()
    return h.make(home, Base(Path("/nonexistent"), Path("/nonexistent"), {}))


def _node(env: dict[str, str], *ros_args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "drift_observer.cli", "node", "--ros-args",
                             *ros_args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize("kind", PARAMS_KINDS)
def test_params_file(ros_env: dict[str, str], tmp_path: Path, kind: str) -> None:
    path = _make(BY_NAME[kind], tmp_path)
    proc = _node(ros_env, "--params-file", str(path))
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = out.strip().splitlines()
    assert proc.returncode == 2, out
    assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in out, out


def _alive_with_one_warning(env: dict[str, str], path: Path, *ros_args: str) -> str:
    proc = _node(env, *ros_args)
    try:
        lines = Lines(proc)
        lines.until(lambda line: "drift=" in line, TIMEOUT_S, "the start-up line")
        proc.send_signal(signal.SIGTERM)
        out = lines.rest(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "Traceback" not in out, out
    warns = [line for line in out.splitlines() if "WARN" in line and str(path.name) in line]
    assert len(warns) == 1, out
    return warns[0]


@pytest.mark.parametrize("kind", MAP_KINDS)
def test_drift_map_file(ros_env: dict[str, str], tmp_path: Path, kind: str) -> None:
    path = _make(BY_NAME[kind], tmp_path)
    before = path.read_bytes() if path.is_file() and not path.is_symlink() else None
    warn = _alive_with_one_warning(ros_env, path, "-p", "drift_map.enabled:=true",
                                   "-p", f"drift_map.file:={path}")
    assert "starting with an empty map" in warn
    if before is not None:
        assert path.read_bytes() == before


@pytest.mark.parametrize("kind", STATE_KINDS)
def test_state_file(ros_env: dict[str, str], tmp_path: Path, kind: str) -> None:
    path = _make(BY_NAME[kind], tmp_path)
    warn = _alive_with_one_warning(ros_env, path, "-p", f"state_file:={path}")
    assert "not a regular file" in warn and "no persistence" in warn
