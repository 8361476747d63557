"""Every command that reads a kind of file, against every hostile file of that kind.

The corpus (:mod:`hostile_corpus`) is made at test time in a temporary directory; the
command lines run as real processes (forked from a warm parent, :mod:`forkrun`, so ~350
runs take a minute or two, not ten). Each pair asserts the failure-behaviour promise
(docs/failure-behaviour.md):

* exit status not 0, and exactly one line on stderr, naming the file;
* no ``Traceback`` and no numpy ``RuntimeWarning`` (nor any other warning);
* bounded wall time (:data:`TIMEOUT_S`) and peak RSS (:data:`MAX_RSS_MB`, or the file's
  own tighter ``Hostile.max_rss_mb``; the child's ``ru_maxrss`` from ``wait4``; an
  address-space limit keeps a runaway child from hurting the machine);
* the inputs byte-identical afterwards, nothing new beside them;
* no output left behind (the command's working directory, where OUT goes, stays empty).

``HOSTILE_TIMEOUT`` (s) and ``HOSTILE_PARALLEL`` override the defaults.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hostile_corpus import COMMANDS, FILES, Base, Hostile, write_chunked_mcap

pytestmark = pytest.mark.slow

TIMEOUT_S = float(os.environ.get("HOSTILE_TIMEOUT", "60"))
MAX_RSS_MB = 600
HERE = Path(__file__).resolve().parent

CASES = [(h, name, argv) for h in FILES for name, argv in COMMANDS[h.surface]]


def _case_id(case: tuple[Hostile, str, list[str]]) -> str:
    return f"{case[0].name}-{case[1].replace(' --', '-')}"


def _tree_digest(p: Path) -> str:
    """What ``p`` is and holds: file contents hashed, FIFOs and symlinks by kind/target
    (never opened), directories recursively."""
    h = hashlib.sha256()
    if p.is_symlink():
        h.update(b"link:" + os.fsencode(os.readlink(p)))
        return h.hexdigest()
    st = p.lstat()
    if stat.S_ISDIR(st.st_mode):
        for child in sorted(p.iterdir()):
            h.update(os.fsencode(child.name) + b"=" + _tree_digest(child).encode())
    elif stat.S_ISREG(st.st_mode):
        with p.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    else:
        h.update(f"mode:{stat.S_IFMT(st.st_mode)}".encode())
    return h.hexdigest()


@dataclass
class Outcome:
    rc: int | None
    stderr: str
    wall_s: float
    maxrss_mb: float
    timed_out: bool
    left_behind: list[str]


@dataclass
class Run:
    outcomes: dict[str, Outcome]
    changed_inputs: dict[str, str]  # hostile name -> what changed


def _base(root: Path) -> Base:
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = root / "good_bag"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=30.0, seed=1))
    params = root / "good_params.yaml"
    params.write_text("drift_observer:\n  ros__parameters:\n    a: 0.9\n")
    chunked = {}
    for comp in ("none", "zstd", "lz4"):
        chunked[comp] = root / f"chunked_{comp}.mcap"
        write_chunked_mcap(chunked[comp], comp)
    return Base(bag, params, chunked)


def _selected(request: pytest.FixtureRequest) -> list[tuple[Hostile, str, list[str]]]:
    """The cases this session runs (``-k`` selects them: only those are executed)."""
    chosen = {id(item.callspec.params["case"]) for item in request.session.items
              if getattr(item, "originalname", "") == "test_hostile_file"
              and hasattr(item, "callspec")}
    return [c for c in CASES if id(c) in chosen]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Run:
    cases = _selected(request)
    root = tmp_path_factory.mktemp("hostile")
    (root / "base").mkdir()
    base = _base(root / "base")
    files: dict[str, Path] = {}
    homes: dict[str, Path] = {}
    for h in dict.fromkeys(c[0] for c in cases):
        home = root / "files" / h.name
        home.mkdir(parents=True)
        files[h.name] = h.make(home, base)
        homes[h.name] = home
    before = {n: {c.name: _tree_digest(c) for c in homes[n].iterdir()} for n in homes}
    jobs: list[dict[str, Any]] = []
    keys: list[str] = []
    for case in cases:
        h, _, argv = case
        cid = _case_id(case)
        cwd = root / "work" / cid
        cwd.mkdir(parents=True)
        subst = {"f": str(files[h.name]), "out": str(cwd / "OUT"), "bag": str(base.bag),
                 "params": str(base.params)}
        jobs.append({"argv": [a.format(**subst) for a in argv], "cwd": str(cwd),
                     "out": str(root / "work" / f"{cid}.stdout"),
                     "err": str(root / "work" / f"{cid}.stderr"), "timeout": TIMEOUT_S})
        keys.append(cid)
    env = dict(os.environ, HOSTILE_ADDRESS_SPACE=str(3 * 1024**3))
    proc = subprocess.run([sys.executable, str(HERE / "forkrun.py")], input=json.dumps(jobs),
                          capture_output=True, text=True, env=env, check=True,
                          timeout=TIMEOUT_S * len(jobs) + 600)
    results = json.loads(proc.stdout)
    outcomes = {}
    for cid, job, res in zip(keys, jobs, results, strict=True):
        outcomes[cid] = Outcome(
            rc=None if res.get("timed_out") else res["rc"],
            stderr=Path(job["err"]).read_text(errors="replace"),
            wall_s=res.get("wall_s", TIMEOUT_S),
            maxrss_mb=res.get("maxrss_kb", 0) / 1024,
            timed_out=bool(res.get("timed_out")),
            left_behind=sorted(os.listdir(job["cwd"])),
        )
    report = os.environ.get("HOSTILE_REPORT")
    if report:  # for the record: every outcome, as JSON
        Path(report).write_text(json.dumps({k: vars(o) for k, o in outcomes.items()},
                                           indent=1))
    changed = {}
    for n, home in homes.items():
        after = {c.name: _tree_digest(c) for c in home.iterdir()}
        if after != before[n]:
            new = sorted(set(after) - set(before[n]))
            changed[n] = f"new beside it: {new}" if new else "content changed"
    shutil.rmtree(root / "work", ignore_errors=True)
    return Run(outcomes, changed)


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_hostile_file(run: Run, case: tuple[Hostile, str, list[str]]) -> None:
    h, command, _ = case
    o = run.outcomes[_case_id(case)]
    lines = o.stderr.splitlines()
    what = f"{command} on {h.name}: rc {o.rc}, {o.wall_s:.1f} s, {o.maxrss_mb:.0f} MB, " \
           f"stderr {o.stderr[-600:]!r}"
    assert not o.timed_out, f"no answer within {TIMEOUT_S} s: {what}"
    assert "Traceback" not in o.stderr, what
    assert not re.search(r"\w+Warning\b", o.stderr), what
    assert o.maxrss_mb < (h.max_rss_mb or MAX_RSS_MB), what
    assert h.name not in run.changed_inputs, f"input {run.changed_inputs.get(h.name)}: {what}"
    if o.rc == 0 and (command in h.tolerated or "*" in h.tolerated):
        return  # it does not read the hostile part, and says nothing about it
    assert o.rc not in (0, None), what
    assert len(lines) == 1, what
    assert o.left_behind == [], f"left behind {o.left_behind}: {what}"
    assert _names_the_file(lines[0], h), what


def _names_the_file(line: str, h: Hostile) -> bool:
    """The line names the hostile input (its path, or the bag/file it is part of)."""
    return f"/files/{h.name}/" in line
