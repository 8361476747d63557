"""Symlink loops and over-long chains are one line naming the path (issue 27, class 4).

One check (drift_observer/io/links.py) used by the reader (io/safe_read.py), the bag reader,
the format registry, the tools' IN (tools/inputs.py), the output checks (io/outputs.py) and
atomic writes (io/atomic.py). Before it, pathlib's ``resolve()`` raised ``RuntimeError:
Symlink loop`` from every tool, and ``exists()`` made a loop "no such file".
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drift_observer.errors import InputError, OutputError
from drift_observer.io import links
from drift_observer.io.atomic import atomic_file
from drift_observer.io.outputs import check_output
from drift_observer.io.safe_read import read_text


def _chain(d: Path, n: int, end: Path, tag: str) -> Path:
    """The head of a chain of ``n`` symlinks ending at ``end``."""
    prev = str(end)
    for i in range(n):
        (d / f"{tag}{i}").symlink_to(prev)
        prev = f"{tag}{i}"
    return d / prev


def test_link_problem_says_loop_or_chain(tmp_path: Path) -> None:
    good = tmp_path / "good.txt"
    good.write_text("x")
    (tmp_path / "self").symlink_to("self")
    (tmp_path / "b").symlink_to("a")
    (tmp_path / "a").symlink_to("b")
    (tmp_path / "dir").symlink_to("dir")
    assert links.link_problem(good) is None
    assert links.link_problem(tmp_path / "missing") is None
    (tmp_path / "dangling").symlink_to("nowhere")
    assert links.link_problem(tmp_path / "dangling") is None  # missing, not a loop
    assert links.link_problem(tmp_path / "self") == (
        f"symlink loop ({tmp_path}/self -> {tmp_path}/self)")
    assert links.link_problem(tmp_path / "a") == (
        f"symlink loop ({tmp_path}/a -> {tmp_path}/b -> {tmp_path}/a)")
    assert links.link_problem(tmp_path / "dir" / "x.yaml") == (
        f"symlink loop ({tmp_path}/dir -> {tmp_path}/dir)")
    assert links.link_problem(_chain(tmp_path, 40, good, "c")) is None  # the kernel's limit
    long = _chain(tmp_path, 41, good, "d")
    assert links.link_problem(long) == (
        "symlink chain longer than 40 links (treated as a symlink loop)")
    assert Path(long).resolve() == good  # pathlib follows it; the kernel does not


def test_every_layer_says_it_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "p.yaml").symlink_to("p.yaml")
    (tmp_path / "loop").symlink_to("loop")
    with pytest.raises(links.SymlinkLoop) as info:
        read_text(tmp_path / "p.yaml", "params file")
    assert str(info.value) == (f"params file {tmp_path}/p.yaml: symlink loop "
                               f"({tmp_path}/p.yaml -> {tmp_path}/p.yaml)")
    assert isinstance(info.value, InputError) and isinstance(info.value, OSError)
    with pytest.raises(OutputError, match=r"OUT: symlink loop") as out_info:
        check_output(tmp_path / "loop" / "OUT", [], force=True)
    assert str(out_info.value).startswith(f"{tmp_path}/loop/OUT: symlink loop")
    with pytest.raises(OutputError, match="symlink loop"):
        check_output(tmp_path / "loop", [], force=True)  # never replaced, even with force
    with pytest.raises(InputError, match=f"^{tmp_path}/p.yaml: symlink loop"):
        check_output(tmp_path / "out.mcap", [tmp_path / "p.yaml"], force=False)
    with pytest.raises(links.OutputSymlinkLoop, match="symlink loop"), \
            atomic_file(tmp_path / "loop" / "state.json"):
        pass  # pragma: no cover - never reached
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop", "p.yaml"]


@pytest.mark.parametrize("command", [
    ["replay", "{loop}", "OUT"], ["identify", "{loop}"], ["export", "{loop}", "o.csv"],
    ["convert", "{loop}", "o"], ["replay", "{bag}", "{loop}/OUT"],
    ["identify", "{bag}", "--params", "{loop}/p.yaml"],
])
def test_the_tools_name_a_looping_folder(tmp_path: Path, command: list[str]) -> None:
    """A loop without a recording suffix (a folder, as a bag or above a file)."""
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = tmp_path / "bag"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=5.0, seed=1))
    loop = tmp_path / "loopdir"
    loop.symlink_to("loopdir")
    argv = [a.format(loop=loop, bag=bag) for a in command]
    r = subprocess.run([sys.executable, "-m", "drift_observer.cli", *argv], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and len(r.stderr.splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert f"{loop}: symlink loop" in r.stderr or f"{loop}/" in r.stderr, r.stderr
    assert "symlink loop" in r.stderr
