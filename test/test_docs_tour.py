"""The small traps of a newcomer's day (issue 26 item 14): the README's words, the install
guide's message, what ``demo --help`` says it writes, ``--log-level`` on every command, and
the tour's outputs as the commands print them today."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from drift_observer.cli import COMMANDS, LOG_LEVELS, main, parse_arguments

ROOT = Path(__file__).resolve().parents[1]

#: A valid command line (after the command) of each command, for parsing only.
MINIMAL: dict[str, list[str]] = {
    "node": [], "play": ["bag"], "record": ["out"], "param": ["get", "a"],
    "replay": ["in", "out"], "synth": ["out", "--scenario", "eudc"], "identify": ["in"],
    "tune": ["in"], "plot": ["in", "out.png"], "demo": [], "convert": ["in"],
    "export": ["in", "out"], "fleet": ["in", "out"],
}
ROS_COMMANDS = {"node", "play", "record"}


def test_the_readme_says_what_it_means() -> None:
    """No "atomically" for what is one request (param set) or one rename (files)."""
    for page in (ROOT / "README.md", ROOT / "docs" / "tools.md"):
        text = page.read_text(encoding="utf-8")
        assert "atomically" not in text, page.name
    assert "both or neither" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_install_guides_message_is_the_real_one(tmp_path: Path) -> None:
    text = " ".join((ROOT / "docs" / "install.md").read_text(encoding="utf-8").split())
    m = re.search(r"the node stops at once: `(drift_observer_node: error: [^`]*)`", text)
    assert m, "install.md shows no message of the node for a missing params file"
    missing = tmp_path / "missing.yaml"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    res = subprocess.run([sys.executable, "-m", "drift_observer.ros.node", "--ros-args",
                          "--params-file", str(missing)], capture_output=True, text=True,
                         env=env, timeout=60, check=False)
    assert res.returncode == 2
    assert res.stderr == m.group(1).replace("/missing.yaml", str(missing)) + "\n"


def test_demo_help_says_what_it_writes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in ("bench/", "params.yaml", "replayed/", "live/", "demo.png", "op_map/",
                 "op_map_replayed/", "drift_map.yaml", "drift_map.png"):
        assert name in text, name
    assert "default demo_out" in text


def test_the_demo_writes_what_its_help_says_and_prints_what_the_docs_show(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The names the help gives are what an offline demo leaves in --out (the live part
    adds live/), and every line of docs/tools.md's demo output that does not need the live
    part is a line the demo prints today."""
    out = tmp_path / "demo_out"
    assert main(["demo", "--offline-only", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert sorted(p.name for p in out.iterdir()) == [
        "bench", "demo.png", "drift_map.png", "drift_map.yaml", "op_map", "op_map_replayed",
        "params.yaml", "replayed"]
    text = (ROOT / "docs" / "tools.md").read_text(encoding="utf-8")
    shown = [*_block_after(text, "A run here:"), *_block_after(text, "A run\nhere")]
    offline = [line.replace("demo_out/", f"{out}/") for line in shown
               if "live" not in line and line != "..." and not line.startswith("plot:")]
    assert len(offline) >= 10
    missing = [line for line in offline if line not in printed]
    assert missing == [], "\n".join(printed)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_accepts_every_log_level(command: str) -> None:
    assert set(MINIMAL) == set(COMMANDS)
    root = logging.getLogger()
    before = root.level
    try:
        for level in LOG_LEVELS:
            for spelled in (level, level.upper()):
                _, ns = parse_arguments(command, [*MINIMAL[command], "--log-level", spelled])
                assert ns.log_level == level
                assert root.level == {"warn": logging.WARNING, "fatal": logging.CRITICAL}.get(
                    level, getattr(logging, level.upper()))
                if command in ROS_COMMANDS:
                    assert ns.ros_args[-3:] == ["--ros-args", "--log-level", level]
        last = root.level
        _, ns = parse_arguments(command, MINIMAL[command])
        assert ns.log_level is None and root.level == last  # unchanged without it
    finally:
        root.setLevel(before)
    with pytest.raises(SystemExit) as exc:
        parse_arguments(command, [*MINIMAL[command], "--log-level", "loud"])
    assert exc.value.code == 2


@pytest.mark.parametrize("command", sorted(ROS_COMMANDS))
def test_rcl_keeps_its_own_log_level_after_ros_args(command: str) -> None:
    """After --ros-args everything is rcl's, e.g. a logger's own level."""
    rcl = ["--ros-args", "--log-level", "rcl:=debug", "-p", "a:=0.8"]
    _, ns = parse_arguments(command, [*MINIMAL[command], *rcl])
    assert ns.log_level is None and ns.ros_args == rcl
    _, ns = parse_arguments(command, [*MINIMAL[command], "--log-level", "warn", *rcl])
    assert ns.ros_args == [*rcl, "--ros-args", "--log-level", "warn"]


def _block_after(text: str, marker: str) -> list[str]:
    """The lines of the first fenced block after ``marker``."""
    tail = text[text.index(marker):]
    m = re.search(r"```\n(.*?)```", tail, re.S)
    assert m
    return m.group(1).splitlines()


def test_the_tours_replay_output_is_what_replay_prints(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """docs/tools.md's replay example: its commands run, and every line it shows is a line
    the command prints today."""
    text = (ROOT / "docs" / "tools.md").read_text(encoding="utf-8")
    synth = re.search(r"`drift-observer (synth b [^`]*)`", text)
    replay = re.search(r"`drift-observer (replay b b_out [^`]*)`", text)
    assert synth and replay
    monkeypatch.chdir(tmp_path)
    assert main(synth.group(1).split()) == 0
    capsys.readouterr()
    assert main(replay.group(1).split()) == 0
    printed = capsys.readouterr().out.splitlines()
    shown = _block_after(text, replay.group(0))
    assert len(shown) >= 5
    missing = [line for line in shown if line not in printed]
    assert missing == [], "\n".join(printed)
