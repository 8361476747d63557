"""``drift-observer fleet`` as a process: SIGTERM / Ctrl-C leave OUT with the finished rows
and nothing running, ``--resume`` completes it without redoing them; a real loopback cluster
(``dask scheduler`` + two ``dask worker`` processes) gives the same rows as the local one;
exit codes 0 / 1 / 2 and ``--json``.

Every process is on 127.0.0.1; the ones a test starts are stopped by their pid.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")
import distributed
import psutil
from _fleet import bad_recordings, children_of, env_for_cli, local_cluster, synth
from _signals import as_from_a_terminal

from drift_observer.cli import build_parser
from drift_observer.tools.fleet import FleetOptions, options_from_args, read_summary, run_fleet
from drift_observer.tools.fleet_names import run_name

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parent.parent
FLEET = [str(BIN / "drift-observer"), "fleet"]


@pytest.fixture(scope="module")
def benches(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cli") / "benches"
    for i in range(10):
        synth(root / f"bench{i % 2}" / f"r{i}.mcap", scenario="soi-steps", duration=240.0,
              seed=40 + i, start=1_700_000_000.0 + 3600.0 * i)
    return root


@pytest.fixture(scope="module")
def long_benches(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ten recordings of 3000 s (about 0.4 s of replay each on an idle core): the 8 a signal
    is to interrupt take seconds, so it lands mid-way also when a busy machine delays this
    process's polling."""
    root = tmp_path_factory.mktemp("cli-long") / "benches"
    for i in range(10):
        synth(root / f"bench{i % 2}" / f"r{i}.mcap", scenario="soi-steps", duration=3000.0,
              seed=40 + i, start=1_700_000_000.0 + 3600.0 * i)
    return root


@pytest.fixture(scope="module")
def client() -> Any:
    """A loopback cluster of this process's own (for the resumed runs and the comparisons)."""
    with local_cluster(2) as c:
        yield c


def _wait_rows(csv_path: Path, n: int, proc: subprocess.Popen[str], timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if csv_path.exists():
            rows = len(read_summary(csv_path))
            if rows >= n:
                return rows
        time.sleep(0.1)
    raise AssertionError(f"fewer than {n} rows after {timeout} s")


def _gone(procs: list[Any], timeout: float = 60.0) -> None:
    """Every process has exited (none left running, none a zombie of ours)."""
    _, alive = psutil.wait_procs(procs, timeout=timeout)
    alive = [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]
    assert not alive, [(p.pid, p.cmdline()) for p in alive]


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_leaves_finished_rows_nothing_running_and_resume_completes(
        long_benches: Path, tmp_path: Path, client: Any, sig: signal.Signals, code: int) -> None:
    benches = long_benches
    out = tmp_path / "out"
    # Ctrl-C goes to the process group; started as from a terminal (SIGINT at its default,
    # also when the suite itself runs under nohup, where fleet keeps an ignored SIGINT).
    proc = subprocess.Popen([*FLEET, str(benches), str(out), "--workers", "1",
                             "--keep-outputs"], env=env_for_cli(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=as_from_a_terminal)
    try:
        _wait_rows(out / "summary.csv", 2, proc, timeout=240)
        kids = children_of(proc.pid)
        assert kids, "the local cluster's worker processes"
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # what a terminal's Ctrl-C does
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err, err
    _gone(kids)
    before = read_summary(out / "summary.csv")
    assert 2 <= len(before) < 10, "the run was to be stopped mid-way"
    doc = json.loads((out / "summary.json").read_text())
    assert doc["complete"] is False and len(doc["rows"]) == len(before)
    assert all(r["status"] == "ok" for r in before)
    # The last words: done and left, and the exact line that goes on (issue 26 item 9).
    stop = [ln for ln in err.splitlines() if ln.startswith("fleet: stopped: ")]
    assert len(stop) == 1, err
    assert f"{len(before)} of 10 recordings done, {10 - len(before)} left; to go on: " in stop[0]
    line = shlex.split(stop[0].split("; to go on: ", 1)[1])
    assert line[:4] == ["drift-observer", "fleet", str(benches), str(out)], line
    _, parser = build_parser("fleet")
    again = options_from_args(parser.parse_args(line[2:]))
    assert again == FleetOptions(workers=1, keep_outputs=True, resume=True), line
    stamps = {r["recording"]: (out / "runs" / run_name(r["recording"]) / "metadata.yaml")
              .stat().st_mtime_ns for r in before}
    # Resume (here on a cluster of this process's own): only the missing rows are made.
    s = run_fleet([benches], out, FleetOptions(keep_outputs=True, resume=True), client=client)
    assert s.complete and s.total == 10 and s.failed == 0 and s.resumed == len(before)
    after = {r["recording"]: r for r in read_summary(out / "summary.csv")}
    assert len(after) == 10
    for r in before:
        assert after[r["recording"]] == r
        meta = out / "runs" / run_name(r["recording"]) / "metadata.yaml"
        assert meta.stat().st_mtime_ns == stamps[r["recording"]], "redone"
    # Resuming with other row options is refused (exit 2), OUT untouched.
    r = subprocess.run([*FLEET, str(benches), str(out), "--resume", "--a", "0.8"],
                       env=env_for_cli(), text=True, capture_output=True, timeout=120)
    assert r.returncode == 2 and "other options (a)" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_loopback_scheduler_and_two_workers_give_the_local_rows(benches: Path, tmp_path: Path,
                                                                client: Any) -> None:
    sched_file = tmp_path / "scheduler.json"
    env = env_for_cli()
    env["DASK_CONFIG"] = str(REPO / "config" / "dask-fleet.yaml")  # as docs/fleet.md says
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 120
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--host", "127.0.0.1", "--no-dashboard",
                 "--local-directory", str(tmp_path / f"w{i}")],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        src = benches / "bench0"
        bad_recordings(tmp_path / "in" / "bad", next(src.iterdir()))
        shutil.copytree(src, tmp_path / "in" / "bench0")
        out = tmp_path / "out"
        r = subprocess.run([*FLEET, str(tmp_path / "in"), str(out), "--scheduler", address,
                            "--json"], env=env, text=True, capture_output=True, timeout=600)
        assert r.returncode == 1, r.stderr  # the bad recordings failed
        doc = json.loads(r.stdout)
        assert doc["counts"] == {"rows": 8, "ok": 5, "failed": 3}
        remote = {x["recording"]: x for x in doc["rows"]}
        with distributed.Client(address, timeout=60) as remote_client:
            facts = remote_client.run(lambda: (
                __import__("os").environ.get("MALLOC_TRIM_THRESHOLD_"),
                __import__("dask").config.get("distributed.worker.profile.enabled"),
                __import__("dask").config.get("distributed.scheduler.allowed-failures")))
        assert list(facts.values()) == [(None, False, 1)] * 2, facts
        kids = [psutil.Process(p.pid) for p in procs]
        for p in kids:
            assert p.is_running()  # fleet leaves a cluster it did not start running
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    local = tmp_path / "local"
    run_fleet([tmp_path / "in"], local, FleetOptions(), client=client)
    for row in read_summary(local / "summary.csv"):
        other = remote[row["recording"]]
        # asammdf names an open file by its descriptor number ("name=9"): not ours to compare
        fd = re.compile(r"name=\d+")
        assert fd.sub("name=N", other.pop("reason")) == fd.sub("name=N", row.pop("reason"))
        assert other == row


def test_exit_codes_and_one_line_errors(benches: Path, tmp_path: Path) -> None:
    cases = [
        ([str(benches)], 2, "at least one IN"),
        ([str(tmp_path / "missing"), str(tmp_path / "o")], 2, "No such file"),
        ([str(benches), str(tmp_path / "o"), "--workers", "0"], 2, "workers"),
        ([str(benches), str(benches / "bench0" / "o")], 1, "inside the input"),
    ]
    for args, code, text in cases:
        r = subprocess.run([*FLEET, *args], env=env_for_cli(), text=True,
                           capture_output=True, timeout=120)
        assert r.returncode == code, (args, r.stderr)
        assert text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o").exists()
    # All ok: exit 0, the summary on stdout.
    one = tmp_path / "one"
    shutil.copytree(benches / "bench1", one)
    for extra in list(one.iterdir())[1:]:
        extra.unlink()
    r = subprocess.run([*FLEET, str(one), str(tmp_path / "ok"), "--workers", "1"],
                       env=env_for_cli(), text=True, capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "1 recordings, 1 ok, 0 failed" in r.stdout
    assert "fleet: 1/1 done, 0 failed" in r.stderr  # plain lines: stderr is a pipe
