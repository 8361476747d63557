"""``drift-observer fleet`` on a loopback LocalCluster (DESIGN §10).

Every row of a mixed fleet (bags, .mcap, MDF4, CSV, with and without truth) equals what
``drift-observer replay`` of that recording prints (to 1e-9), and the drift columns equal the
``nox/drift`` the replay wrote; the carried map equals a chain of ``replay --map-out`` /
``--map-in`` in start-time order; ``--identify --tune`` equal ``identify --out``, ``tune
--params --out``, ``replay --params``. Faults: unreadable recordings are failed rows with
one-line reasons; a worker SIGKILLed mid-task is replaced and the run completes; a
recording that kills its worker twice is a failed row; OUT is never an input. Hostile inputs:
a FIFO among the inputs, a folder symlink loop, 10^4 empty files.

The SIGTERM/--resume, loopback-scheduler and process-leak tests are in test_fleet_cli.py.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")

from _fleet import (
    KILL_NAME,
    assert_close,
    bad_recordings,
    drift_of,
    local_cluster,
    mixed_fleet,
    replay_json,
    replay_numbers,
    synth,
)

from drift_observer.cli import main
from drift_observer.errors import CliError, InputError, OutputError
from drift_observer.io.bags import open_bag
from drift_observer.tools.fleet import (
    COLUMNS,
    FAULT_KILL_ENV,
    FleetOptions,
    discover,
    read_summary,
    run_fleet,
)
from drift_observer.tools.fleet_names import map_name, run_name


@pytest.fixture(scope="module")
def client() -> Any:
    """Two single-threaded worker processes on loopback, with the fault injection armed for
    recordings named KILL_NAME (nothing else is named so)."""
    with local_cluster(2, **{FAULT_KILL_ENV: KILL_NAME}) as c:
        yield c


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fleet") / "benches"
    return {"root": root, **mixed_fleet(root)}


def _rows(out: Path) -> dict[str, dict[str, Any]]:
    return {r["recording"]: r for r in read_summary(out / "summary.csv")}


def test_every_row_equals_replay_of_that_recording(fleet: dict[str, Path], client: Any,
                                                   tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = run_fleet([fleet["root"]], out, FleetOptions(keep_outputs=True), client=client)
    assert res.exit_code == 0 and res.complete
    rows = _rows(out)
    names = sorted(k for k in fleet if k != "root")
    assert sorted(rows) == names
    formats = {r["format"] for r in rows.values()}
    assert formats == {"mcap", "rosbag2", "MDF4", "CSV"}
    for name in names:
        row = rows[name]
        assert row["status"] == "ok" and row["reason"] == "", row
        assert row["group"] == name.split("/")[0]
        doc = replay_json(fleet[name], tmp_path / f"{name.replace('/', '_')}.mcap")
        assert_close(row, replay_numbers(doc))
        # Independent of replay's own summary: the drift it wrote.
        drift = drift_of(out / "runs" / run_name(name))
        assert row["drift_mean"] == pytest.approx(float(drift.mean()), rel=1e-9, abs=1e-9)
        assert row["drift_min"] == float(drift.min()) and row["drift_max"] == float(drift.max())
        assert row["drift_final"] == float(drift[-1])
        with open_bag(out / "runs" / run_name(name)) as b:
            assert row["model_msgs"] == b.topics["/nox/model"].count
            assert row["sensor_msgs"] == b.topics["/nox/sensor"].count
            assert row["duration_s"] == pytest.approx((b.end_ns - b.start_ns) / 1e9, abs=1e-9)
    # With truth: the RMSE columns are filled; without (benchC): empty.
    assert rows["benchA/a1.mcap"]["rmse_estimate"] is not None
    assert rows["benchB/b1.mf4"]["rmse_estimate"] is not None
    assert rows["benchC/c1.mcap"]["rmse_estimate"] is None
    assert rows["benchC/c2.csv"]["rmse_model"] is None
    # The start column is the recording's first message, ISO 8601 UTC; a day apart.
    assert rows["benchA/a1.mcap"]["start"].startswith("2023-11-14T22:13:20")
    assert rows["benchA/a2"]["start"].startswith("2023-11-15T22:13:20")
    # summary.json: strict JSON, the same rows, options and versions.
    doc = json.loads((out / "summary.json").read_text(),
                     parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert doc["complete"] is True and doc["counts"] == {"rows": 6, "ok": 6, "failed": 0}
    assert {r["recording"]: r for r in doc["rows"]} == rows
    assert "distributed" in doc["versions"] and doc["options"]["group_by"] == "folder"
    assert (out / "fleet.png").stat().st_size > 10_000


def test_unreadable_recordings_are_failed_rows(fleet: dict[str, Path], client: Any,
                                               tmp_path: Path) -> None:
    root = tmp_path / "in"
    shutil.copytree(fleet["root"] / "benchA", root / "benchA")
    expect = bad_recordings(root / "bad", fleet["benchA/a1.mcap"])
    out = tmp_path / "out"
    res = run_fleet([root], out, FleetOptions(), client=client)
    assert res.exit_code == 1 and res.complete
    rows = _rows(out)
    assert rows["benchA/a1.mcap"]["status"] == rows["benchA/a2"]["status"] == "ok"
    for name, word in expect.items():
        row = rows[f"bad/{name}"]
        assert row["status"] == "failed"
        reason = row["reason"]
        assert word in reason and "\n" not in reason and "Traceback" not in reason, reason
        assert str(tmp_path) not in reason  # names the recording, not a worker's temporary
        assert all(row[c] is None for c in ("drift_final", "a", "model_msgs"))
    # RFC 4180: CRLF line ends, a reason with quotes and commas survives the round trip.
    raw = (out / "summary.csv").read_bytes()
    assert raw.count(b"\r\n") == 6 and b"\n" not in raw.replace(b"\r\n", b"")
    back = list(csv.reader(io.StringIO(raw.decode(), newline="")))
    assert tuple(back[0]) == COLUMNS and len(back) == 6


def test_worker_killed_mid_task_is_replaced_and_the_task_retried(
        fleet: dict[str, Path], client: Any, tmp_path: Path) -> None:
    import psutil

    root = tmp_path / "in"
    for i in range(4):
        synth(root / f"long{i}.mcap", scenario="soi-steps", duration=400.0, seed=10 + i)
    out = tmp_path / "out"
    result: dict[str, Any] = {}

    def go() -> None:
        result["s"] = run_fleet([root], out, FleetOptions(), client=client)

    th = threading.Thread(target=go)
    th.start()
    deadline = time.monotonic() + 120
    busy: list[str] = []
    while not busy and time.monotonic() < deadline:
        busy = [w for w, keys in client.processing().items() if keys]
        time.sleep(0.05)
    assert busy, "no task started"
    time.sleep(0.3)  # well inside the task (a 400 s recording replays for seconds)
    pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
    os.kill(pid, signal.SIGKILL)
    th.join(timeout=300)
    assert not th.is_alive()
    s = result["s"]
    assert s.complete and s.total == 4 and s.failed == 0, s.document["rows"]
    with pytest.raises(psutil.NoSuchProcess):
        psutil.Process(pid).status()
    client.wait_for_workers(2, timeout=120)  # the nanny replaced it
    assert pid not in client.run(os.getpid).values()


def test_a_recording_that_kills_its_worker_twice_is_a_failed_row(
        fleet: dict[str, Path], client: Any, tmp_path: Path) -> None:
    root = tmp_path / "in"
    root.mkdir()
    shutil.copy(fleet["benchA/a1.mcap"], root / "good.mcap")
    shutil.copy(fleet["benchA/a1.mcap"], root / KILL_NAME)
    out = tmp_path / "out"
    s = run_fleet([root], out, FleetOptions(), client=client)
    rows = _rows(out)
    assert rows["good.mcap"]["status"] == "ok"
    bad = rows[KILL_NAME]
    assert bad["status"] == "failed" and "killed the worker twice" in bad["reason"]
    assert s.exit_code == 1
    client.wait_for_workers(2, timeout=120)


def test_drift_map_carried_through_a_folder_in_start_order(client: Any, tmp_path: Path) -> None:
    root = tmp_path / "in"
    # Names against the start order: the fleet must order by start, not by name.
    starts = {"z_first.mcap": 1_700_000_000.0, "a_second.mcap": 1_700_100_000.0,
              "m_third": 1_700_200_000.0}
    for i, (name, t0) in enumerate(starts.items()):
        synth(root / "bench1" / name, scenario="op-map", duration=150.0, seed=20 + i,
              start=t0)
    synth(root / "bench2" / "only.mcap", scenario="op-map", duration=150.0, seed=30)
    out = tmp_path / "out"
    run_fleet([root], out, FleetOptions(drift_map=True), client=client)
    rows = _rows(out)
    # The same as replay --map-out, then --map-in/--map-out, in start order.
    chain = tmp_path / "chain.yaml"
    for i, name in enumerate(starts):
        extra = ["--drift-map", "--map-out", str(chain)] + (
            ["--map-in", str(chain), "--force"] if i else [])  # in place: --force
        doc = replay_json(root / "bench1" / name, tmp_path / f"r{i}.mcap", *extra)
        assert_close(rows[f"bench1/{name}"], replay_numbers(doc))
    assert (out / "maps" / map_name("bench1")).read_text() == chain.read_text()
    first = replay_json(root / "bench2" / "only.mcap", tmp_path / "o.mcap", "--drift-map")
    assert_close(rows["bench2/only.mcap"], replay_numbers(first))
    assert rows["bench1/m_third"]["map_learned_nodes"] >= rows["bench1/z_first.mcap"][
        "map_learned_nodes"] > 0
    # --group-by none: each recording from an empty map, no map files.
    out2 = tmp_path / "out2"
    run_fleet([root], out2, FleetOptions(drift_map=True, group_by="none"), client=client)
    alone = replay_json(root / "bench1" / "m_third", tmp_path / "x.mcap", "--drift-map")
    assert_close(_rows(out2)["bench1/m_third"], replay_numbers(alone))
    assert not (out2 / "maps").exists()


def test_identify_and_tune_per_recording_equal_the_commands(client: Any,
                                                            tmp_path: Path) -> None:
    bag = synth(tmp_path / "in" / "step.mcap", scenario="soi-steps", duration=240.0, seed=7,
                a=0.85, tau=0.55)
    out = tmp_path / "out"
    run_fleet([bag], out, FleetOptions(identify=True, tune=True), client=client)
    row = _rows(out)["step.mcap"]
    assert row["status"] == "ok", row
    p1, p2 = tmp_path / "p1.yaml", tmp_path / "p2.yaml"
    assert main(["identify", str(bag), "--out", str(p1)]) == 0
    assert main(["tune", str(bag), "--params", str(p1), "--out", str(p2)]) == 0
    doc = replay_json(bag, tmp_path / "r.mcap", "--params", str(p2))
    assert_close(row, replay_numbers(doc), tol=1e-9)
    assert abs(row["a"] - 0.85) < 0.02 and abs(row["tau"] - 0.55) < 0.1


def test_out_is_never_an_input(fleet: dict[str, Path], tmp_path: Path) -> None:
    root = fleet["root"]
    for out in (root, root / "benchA" / "out", root.parent, fleet["benchA/a2"]):
        with pytest.raises(OutputError):
            run_fleet([root], out, FleetOptions(force=True))
    assert sorted(p.name for p in (root / "benchA").iterdir()) == ["a1.mcap", "a2"]
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(OutputError, match="not a fleet output"):
        run_fleet([root], other, FleetOptions(force=True))
    assert (other / "mine.txt").read_text() == "keep"


@pytest.mark.parametrize("opts, match", [
    (FleetOptions(workers=0), "workers"),
    (FleetOptions(workers=2, scheduler="tcp://127.0.0.1:1"), "not both"),
    (FleetOptions(group_by="bench"), "group_by"),
    (FleetOptions(metrics_skip=-1.0), "metrics_skip"),
    (FleetOptions(a=1.5), "a"),
])
def test_bad_options_are_usage_errors(fleet: dict[str, Path], tmp_path: Path,
                                      opts: FleetOptions, match: str) -> None:
    with pytest.raises(CliError, match=match) as info:
        run_fleet([fleet["root"]], tmp_path / "out", opts)
    assert info.value.exit_code == 2
    assert not (tmp_path / "out").exists()


def test_missing_input_and_no_recordings_are_usage_errors(tmp_path: Path) -> None:
    with pytest.raises(CliError, match="No such file") as info:
        run_fleet([tmp_path / "nope"], tmp_path / "out")
    assert info.value.exit_code == 2
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.md").write_text("x")
    with pytest.raises(CliError, match="no recordings") as info:
        run_fleet([tmp_path / "empty"], tmp_path / "out")
    assert info.value.exit_code == 2


# ------------------------------------------------------------------ hostile inputs


def test_hostile_fifo_among_inputs_is_a_failed_row_without_a_hang(
        fleet: dict[str, Path], client: Any, tmp_path: Path) -> None:
    root = tmp_path / "in"
    root.mkdir()
    shutil.copy(fleet["benchA/a1.mcap"], root / "good.mcap")
    os.mkfifo(root / "pipe.csv")  # nobody writes: opening it for reading would block
    os.mkfifo(tmp_path / "given.mf4")
    out = tmp_path / "out"
    t0 = time.monotonic()
    s = run_fleet([root, tmp_path / "given.mf4"], out, FleetOptions(), client=client)
    assert time.monotonic() - t0 < 120
    rows = _rows(out)
    assert rows["in/good.mcap"]["status"] == "ok"
    for name in ("in/pipe.csv", "given.mf4"):
        assert rows[name]["status"] == "failed" and "FIFO" in rows[name]["reason"], rows[name]
    assert s.exit_code == 1


def test_hostile_folder_symlink_loop_and_many_empty_files(tmp_path: Path,
                                                          fleet: dict[str, Path]) -> None:
    root = tmp_path / "in"
    (root / "a" / "b").mkdir(parents=True)
    shutil.copy(fleet["benchA/a1.mcap"], root / "a" / "b" / "r.mcap")
    os.symlink(root, root / "a" / "b" / "loop")  # a -> b -> loop -> root -> a ...
    os.symlink(root / "a", root / "also-a")
    junk = root / "junk"
    junk.mkdir()
    for i in range(10_000):
        (junk / f"f{i:05d}").touch()
    t0 = time.monotonic()
    found_root, recs = discover([root])
    assert time.monotonic() - t0 < 30
    assert found_root == root
    assert [r.name for r in recs] == ["a/b/r.mcap"]  # once, whichever way it is reached


def test_progress_lines_when_piped_and_a_bar_on_a_terminal(fleet: dict[str, Path],
                                                           client: Any, tmp_path: Path) -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    piped, tty = io.StringIO(), Tty()
    run_fleet([fleet["root"] / "benchA"], tmp_path / "o1", client=client, progress=piped)
    run_fleet([fleet["root"] / "benchA"], tmp_path / "o2", client=client, progress=tty)
    lines = piped.getvalue().splitlines()
    assert len(lines) == 2 and lines[-1].startswith("fleet: 2/2 done, 0 failed, elapsed ")
    assert "ETA" in lines[0] and "\r" not in piped.getvalue()
    assert {line.rsplit(": ", 1)[1] for line in lines} == {"a1.mcap ok", "a2 ok"}, lines
    bar = tty.getvalue()  # tqdm's: redrawn in place (\r), once at the start and per task
    assert bar.count("\r") >= 3 and bar.endswith("\n") and "\n" not in bar[:-1], repr(bar)
    assert "fleet [" in bar and "] 2/2 done, 0 failed, elapsed " in bar and "ETA" in bar


def test_without_the_fleet_extra_one_line_and_nothing_written(
        fleet: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """No dask/distributed: one line naming the extra, exit 1, no traceback, no OUT."""
    from drift_observer.cli import main

    for name in ("dask", "distributed", "distributed.diagnostics.plugin"):
        monkeypatch.setitem(sys.modules, name, None)  # as if it were not installed
    out = tmp_path / "out"
    assert main(["fleet", str(fleet["root"] / "benchA"), str(out)]) == 1
    err = capsys.readouterr().err
    assert err == ("drift-observer fleet: error: fleet needs Dask: pip install "
                   "'drift_observer[fleet]'\n")
    assert not out.exists()


def test_synth_fleet_demo_ages_per_bench_and_fleet_shows_it(client: Any,
                                                           tmp_path: Path) -> None:
    from drift_observer.io.bags import read_scenario
    from drift_observer.tools.synth_fleet import write_fleet

    root = tmp_path / "dept"
    # Ten weeks between recordings: each bench's offset steps by 10 x its weekly ageing.
    plan = write_fleet(root, 6, benches=2, duration=120.0, interval_days=70.0)
    assert sorted(p.relative_to(root).as_posix() for p, _ in plan) == [
        "bench-a/run-00000.mcap", "bench-a/run-00001.mcap", "bench-a/run-00002.mcap",
        "bench-b/run-00000.mcap", "bench-b/run-00001.mcap", "bench-b/run-00002.mcap"]
    sc = {p.relative_to(root).as_posix(): read_scenario(p) for p, _ in plan}
    assert sc["bench-a/run-00002.mcap"]["drift"]["offset"] == pytest.approx(30.0)
    assert sc["bench-b/run-00002.mcap"]["drift"]["offset"] == pytest.approx(-20.0)
    assert sc["bench-a/run-00000.mcap"]["a"] != sc["bench-b/run-00000.mcap"]["a"]
    out = tmp_path / "out"
    run_fleet([root], out, FleetOptions(identify=True), client=client)
    rows = _rows(out)
    for bench, sign in (("bench-a", 1.0), ("bench-b", -1.0)):
        means = [rows[f"{bench}/run-{j:05d}.mcap"]["drift_mean"] for j in range(3)]
        assert sign * (means[1] - means[0]) > 5 and sign * (means[2] - means[1]) > 5, means
        truth = sc[f"{bench}/run-00000.mcap"]
        for j in range(3):
            row = rows[f"{bench}/run-{j:05d}.mcap"]
            assert abs(row["a"] - truth["a"]) < 0.03 and abs(row["tau"] - truth["tau"]) < 0.15
    starts = [rows[f"bench-a/run-{j:05d}.mcap"]["start"] for j in range(3)]
    assert starts == sorted(starts)
    assert main(["synth", str(root), "--scenario", "soi-steps", "--fleet", "2",
                 "--duration", "20", "--force"]) == 0
    assert sorted(p.name for p in root.iterdir()) == ["bench-a", "bench-b"]


def test_an_unreachable_scheduler_is_one_line_and_writes_nothing(
        fleet: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import drift_observer.tools.fleet_cluster as cluster_mod

    monkeypatch.setattr(cluster_mod, "CONNECT_TIMEOUT_S", 2.0)
    with pytest.raises(InputError, match=r"scheduler tcp://127\.0\.0\.1:1: cannot connect"):
        run_fleet([fleet["root"]], tmp_path / "out",
                  FleetOptions(scheduler="tcp://127.0.0.1:1"))  # loopback, nobody listens
    assert not (tmp_path / "out").exists()


def _flat(doc: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dask's dotted keys of a config document (pre-spawn-environ, a dict value, whole)."""
    out: dict[str, Any] = {}
    for key, value in doc.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and not path.endswith("pre-spawn-environ"):
            out.update(_flat(value, path + "."))
        else:
            out[path] = value
    return out


def test_shipped_dask_config_is_the_local_clusters() -> None:
    """config/dask-fleet.yaml (for a cluster of one's own, docs/fleet.md) is LOCAL_CONFIG."""
    import yaml

    from drift_observer.tools.fleet import LOCAL_CONFIG

    shipped = Path(__file__).resolve().parent.parent / "config" / "dask-fleet.yaml"
    assert _flat(yaml.safe_load(shipped.read_text())) == LOCAL_CONFIG


def test_local_cluster_workers_run_without_the_profiler_and_malloc_trim(
        tmp_path: Path) -> None:
    """The command's own cluster: no MALLOC_TRIM_THRESHOLD_ (Dask's default sets 65536) and
    no statistical profiler in the workers (docs/benchmarks.md: both slowed a replay)."""
    from drift_observer.tools.fleet_cluster import local_client

    with local_client(1, str(tmp_path)) as c:
        facts = c.run(lambda: (
            __import__("os").environ.get("MALLOC_TRIM_THRESHOLD_"),
            __import__("os").environ.get("OMP_NUM_THREADS"),
            __import__("dask").config.get("distributed.worker.profile.enabled")))
    assert list(facts.values()) == [(None, "1", False)]


class _SlowToClose:
    """A Dask client or cluster whose close times out, as on a loaded machine
    (``TimeoutError()``, no text)."""

    closed = 0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def register_plugin(self, plugin: Any) -> None:
        pass

    def close(self) -> None:
        type(self).closed += 1
        raise TimeoutError()


def test_a_close_that_times_out_does_not_replace_the_signal(monkeypatch: pytest.MonkeyPatch,
                                                             tmp_path: Path) -> None:
    """A SIGTERM's Terminated (exit 143) or Ctrl-C goes on when closing the client and the
    cluster then times out (the loaded suite's fleet run exited 1 with "fleet: error:" and no
    text); both are still closed. Without a signal the timeout is one line naming what."""
    import types

    from drift_observer.io.atomic import Terminated
    from drift_observer.tools import fleet_cluster

    fake = types.SimpleNamespace(LocalCluster=_SlowToClose, Client=_SlowToClose)
    monkeypatch.setattr(fleet_cluster, "distributed", lambda: fake)
    for exc in (Terminated(signal.SIGTERM), KeyboardInterrupt()):
        _SlowToClose.closed = 0
        with pytest.raises(type(exc)), fleet_cluster.local_client(1, str(tmp_path)):
            raise exc
        assert _SlowToClose.closed == 2  # the client and the cluster
    _SlowToClose.closed = 0
    with pytest.raises(InputError, match=r"^closing the Dask client: TimeoutError$"), \
            fleet_cluster.local_client(1, str(tmp_path)):
        pass
    assert _SlowToClose.closed == 2
