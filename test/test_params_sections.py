"""The node says which sections of its params files apply to it (INFO), and WARNs, naming the
file and its sections, when none does (a file keyed ``drift_observer:`` under ``ros2 launch
... namespace:=bench1`` would otherwise leave the node silently on defaults)."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from drift_observer.io.params_file import params_file_sections

pytest.importorskip("rclpy")
from node_support import Lines, node_process

pytestmark = pytest.mark.ros


def test_sections_that_apply(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("drift_observer:\n  ros__parameters: {a: 0.8}\n"
                 "/bench1:\n  drift_observer:\n    ros__parameters: {a: 0.7}\n"
                 "/**:\n  ros__parameters: {tau: 0.5}\n")
    assert params_file_sections(f, "/drift_observer") == (
        ["/drift_observer", "/**"], ["/drift_observer", "/bench1/drift_observer", "/**"])
    assert params_file_sections(f, "/bench1/drift_observer") == (
        ["/bench1/drift_observer", "/**"], ["/drift_observer", "/bench1/drift_observer", "/**"])
    assert params_file_sections(f, "/bench2/other")[0] == ["/**"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [unclosed\n")
    assert params_file_sections(bad, "/x") == ([], [])  # load_params_yaml says why
    assert params_file_sections(tmp_path / "missing.yaml", "/x") == ([], [])


def _start_lines(env: dict[str, str], *ros_args: str) -> str:
    with node_process(env, *ros_args) as proc:
        lines = Lines(proc)
        lines.until(lambda line: "noise_ratio=" in line, 60, "the start-up summary")
        proc.send_signal(signal.SIGINT)
        return lines.rest(30)


def test_node_warns_when_no_section_applies(tmp_path: Path, ros_env: dict[str, str]) -> None:
    keyed = tmp_path / "keyed.yaml"
    keyed.write_text("drift_observer:\n  ros__parameters:\n    a: 0.8\n")
    text = _start_lines(ros_env, "--params-file", str(keyed), "-r", "__ns:=/bench1")
    warn = [line for line in text.splitlines() if "has no section" in line]
    assert len(warn) == 1 and "WARN" in warn[0], text
    assert (f"params file {keyed} has no section that applies to /bench1/drift_observer "
            "(its sections: /drift_observer); key it '/**:' or '/bench1/drift_observer:'"
            ) in warn[0]
    assert "a=0.9 " in text  # the defaults, as the warning says


def test_node_says_which_sections_apply(tmp_path: Path, ros_env: dict[str, str],
                                        repo_root: Path) -> None:
    shipped = repo_root / "config" / "drift_observer.yaml"
    text = _start_lines(ros_env, "--params-file", str(shipped), "-r", "__ns:=/bench1")
    assert f"params file {shipped}: section(s) /** apply to /bench1/drift_observer" in text
    assert "has no section" not in text
