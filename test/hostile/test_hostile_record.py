"""``record`` with wrong options (issue 27 §8): every option is checked before the first byte
is written, so a refusal is one line naming the option, no traceback, and no OUT left behind
(nor anything else in its folder); an existing OUT is left as it was."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
pytestmark = pytest.mark.ros
CLI = [sys.executable, "-m", "drift_observer.cli"]

#: (id, argv after ``record OUT``, words of the one line)
RECORD_OPTIONS: list[tuple[str, list[str], str]] = [
    ("topic_space", ["--topics", "bad topic!"], "invalid topic name 'bad topic!'"),
    ("topic_second_bad", ["--topics", "nox/model", "1nox"], "invalid topic name '1nox'"),
    ("topic_tilde_twice", ["--topics", "~~/x"], "invalid topic name"),
    ("duration_negative", ["--duration", "-1"], "--duration must be in"),
    ("duration_nan", ["--duration", "nan"], "--duration must be in"),
    ("duration_huge", ["--duration", "1e400"], "--duration must be in"),
    ("sim_time_maybe", ["--ros-args", "-p", "use_sim_time:=maybe"],
     "invalid parameter: use_sim_time must be true or false (bool), got string: 'maybe'"),
    ("sim_time_int", ["--ros-args", "-p", "use_sim_time:=1"],
     "invalid parameter: use_sim_time must be true or false (bool), got integer: '1'"),
    ("ros_args_bad_remap", ["--ros-args", "-r", "nox/model"], "invalid ROS arguments"),
    ("qos_override_file_missing", ["--ros-args", "--params-file", "/nonexistent.yaml"],
     "invalid ROS arguments"),
]


@pytest.mark.parametrize("argv, words", [c[1:] for c in RECORD_OPTIONS],
                         ids=[c[0] for c in RECORD_OPTIONS])
def test_wrong_options_leave_nothing(tmp_path: Path, ros_env: dict[str, str],
                                     argv: list[str], words: str) -> None:
    out = tmp_path / "out"
    res = subprocess.run([*CLI, "record", str(out), *argv], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], res.stderr
    assert "Traceback" not in res.stderr + res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == []
