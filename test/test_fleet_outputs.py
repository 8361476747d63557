"""What ``fleet`` writes and reads back in OUT, against a user on a bad day (issue 27 classes
1, 2, 5): the manifest and ``--force`` (only what fleet wrote is replaced), the derived names
(within the file system's limits and distinct, whatever the recordings are called), and
``--resume`` of a summary that is not what this run would have written (rows of another input
tree, of recordings that are not there, not whole, duplicated: redone or dropped, and said).

The hostile ``--force`` OUTs and ``summary.json`` documents run as processes in
test/hostile/ (the corpus's ``fleet_force`` and ``fleet_out`` tables).
"""

from __future__ import annotations

import csv
import io
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")

from _fleet import local_cluster, synth

from drift_observer.errors import OutputError
from drift_observer.tools.export import export_bag
from drift_observer.tools.fleet import COLUMNS, FleetOptions, read_summary, run_fleet
from drift_observer.tools.fleet_manifest import MANIFEST, fleet_out, read_manifest
from drift_observer.tools.fleet_names import derived_name, map_name, run_name
from drift_observer.tools.fleet_resume import resume_command


@pytest.fixture(scope="module")
def client() -> Any:
    with local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four short recordings in two folders."""
    root = tmp_path_factory.mktemp("outputs") / "benches"
    for i in range(4):
        synth(root / f"bench{i % 2}" / f"r{i}.mcap", scenario="op-map", duration=40.0,
              seed=60 + i, start=1_700_000_000.0 + 3600.0 * i)
    return root


def _rows(out: Path) -> dict[str, dict[str, Any]]:
    return {r["recording"]: r for r in read_summary(out / "summary.csv")}


def _tree(p: Path) -> dict[str, bytes | None]:
    return {str(q.relative_to(p)): None if q.is_dir() else q.read_bytes()
            for q in sorted(p.rglob("*"))}


# ------------------------------------------------------------------ class 1: --force


def test_manifest_lists_all_fleet_wrote_and_force_replaces_only_that(
        tree: Path, client: Any, tmp_path: Path) -> None:
    out = tmp_path / "out"
    opts = FleetOptions(drift_map=True, keep_outputs=True)
    run_fleet([tree], out, opts, client=client)
    listed = read_manifest(out)
    assert listed is not None
    assert {"summary.csv", "summary.json", f"maps/{map_name('bench0')}",
            f"runs/{run_name('bench1/r3.mcap')}"} <= listed
    assert fleet_out(out) is None  # everything in OUT is in the manifest
    # a temporary an atomic write left behind (a killed client) is fleet's too
    (out / ".summary.csv.x1y2.tmp").write_text("torn")
    (out / "maps" / f".{map_name('bench0')}.abc.tmp").write_text("torn")
    s = run_fleet([tree], out, FleetOptions(drift_map=True, force=True), client=client)
    assert s.complete and s.ok == 4
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [MANIFEST, "fleet.png", "maps", "summary.csv", "summary.json"])  # runs/ went
    # the user's own file beside: refused, naming it, nothing touched
    (out / "notes.txt").write_text("mine")
    before = _tree(out)
    with pytest.raises(OutputError, match=r"holds notes\.txt, which fleet did not write"):
        run_fleet([tree], out, FleetOptions(force=True), client=client)
    assert _tree(out) == before
    # without --force an existing OUT is never replaced
    with pytest.raises(OutputError, match="not replaced without --force"):
        run_fleet([tree], out, FleetOptions(), client=client)


def test_force_replaces_an_empty_folder_and_a_dangling_link(tree: Path, client: Any,
                                                            tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    for out in (tmp_path / "empty", tmp_path / "link"):
        s = run_fleet([tree / "bench0"], out, FleetOptions(force=True), client=client)
        assert s.ok == 2 and (out / MANIFEST).is_file()


# ------------------------------------------------------------------ class 2: names


def test_derived_names_are_short_distinct_and_never_hidden() -> None:
    names = ["a/b.mcap", "a_b.mcap", "A/b.mcap", "a/B.mcap", "a/b.mcap ", "x" * 4000,
             "x" * 3999 + "y", ".hidden", "..", "ü/ü.csv", "u\u0308/u\u0308.csv", "a:b",
             "a\\b", "a\udcff"]
    derived = [derived_name(n) for n in names]
    assert len(set(derived)) == len(names)
    assert len({d.casefold() for d in derived}) == len(names)  # also where case folds
    for d in derived:
        assert len(d.encode()) <= 80 and "/" not in d and not d.startswith("."), d
    assert derived_name("benchA/a1.mcap").startswith("benchA_a1.mcap-")
    assert run_name("x").endswith(".replay") and map_name("x").endswith(".yaml")


def _renamed(p: Path, name: str) -> Path:
    return p.rename(p.with_name(name))


def test_long_names_folding_names_and_a_subfolder_named_as_the_root(
        client: Any, tmp_path: Path) -> None:
    root = tmp_path / "benches"
    long_stem = "n" * 250
    t0 = 1_700_000_000.0
    made = {  # written short, then renamed (the writers' own temporaries would not fit)
        f"{long_stem}.mcap": _renamed(synth(root / "l.mcap", scenario="op-map",
                                            duration=30.0, seed=1, start=t0),
                                      f"{long_stem}.mcap"),  # 255 characters
        f"{'d' * 255}/r.mcap": synth(root / ("d" * 255) / "r.mcap", scenario="op-map",
                                     duration=30.0, seed=2, start=t0),
        "benches/r.mcap": synth(root / "benches" / "r.mcap", scenario="op-map",
                                duration=30.0, seed=3, start=t0),  # named as the root
        "a_b/r.mcap": synth(root / "a_b" / "r.mcap", scenario="op-map", duration=30.0,
                            seed=4, start=t0),
        "a/b/r.mcap": synth(root / "a" / "b" / "r.mcap", scenario="op-map", duration=30.0,
                            seed=5, start=t0),  # folds with a_b/r.mcap as a_b_r
        "Bench/r.mcap": synth(root / "Bench" / "r.mcap", scenario="op-map", duration=30.0,
                              seed=6, start=t0),
        "bench/r.mcap": synth(root / "bench" / "r.mcap", scenario="op-map", duration=30.0,
                              seed=7, start=t0),  # folds with Bench/ where case does
    }
    src = synth(tmp_path / "src" / "c", scenario="op-map", duration=30.0, seed=8, start=t0)
    csv_name = "c" * 251 + ".csv"  # converted on the worker: <name>.bag would be 259
    export_bag(src, root / "c.csv")
    made[csv_name] = _renamed(root / "c.csv", csv_name)
    out = tmp_path / "out"
    s = run_fleet([root], out, FleetOptions(drift_map=True, keep_outputs=True),
                  client=client)
    rows = _rows(out)
    assert sorted(rows) == sorted(made)
    assert all(r["status"] == "ok" for r in rows.values()), [
        r["reason"] for r in rows.values() if r["status"] != "ok"]
    assert s.ok == len(made)
    groups = {r["group"] for r in rows.values()}
    # the root's own recordings and benches/ are two groups, each with its own map
    assert rows["benches/r.mcap"]["group"] == "benches"
    assert rows[f"{long_stem}.mcap"]["group"] == rows[csv_name]["group"] == "."
    assert len(groups) == 7
    maps = sorted(p.name for p in (out / "maps").iterdir())
    assert maps == sorted(map_name(g) for g in groups)
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == sorted(run_name(n) for n in made)
    assert len({n.casefold() for n in runs + maps}) == len(runs) + len(maps)
    assert all(len(n.encode()) <= 100 for n in runs + maps)
    # the worker's scratch link never shows: no row names a temporary
    assert not any("drift_observer_fleet_" in str(r["reason"]) for r in rows.values())


# ------------------------------------------------------------------ class 5: --resume


def _edit_summary(out: Path, change: Any) -> None:
    """Rewrite OUT/summary.csv with ``change(rows)`` (lists of cells) applied."""
    with open(out / "summary.csv", newline="", encoding="utf-8") as f:
        cells = list(csv.reader(f))
    cells = [cells[0], *change(cells[1:])]
    with open(out / "summary.csv", "w", newline="", encoding="utf-8") as f:
        csv.writer(f, lineterminator="\r\n").writerows(cells)


def _col(name: str) -> int:
    return COLUMNS.index(name)


@pytest.fixture()
def done(tree: Path, client: Any, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    assert run_fleet([tree], out, FleetOptions(), client=client).ok == 4
    return out


def test_resume_redoes_rows_not_whole_duplicated_or_of_another_group(
        tree: Path, client: Any, done: Path) -> None:
    good = _rows(done)

    def damage(rows: list[list[str]]) -> list[list[str]]:
        rows[0][_col("a")] = ""  # an ok row without a
        rows[1][_col("status")] = "maybe"
        rows[2][_col("group")] = "elsewhere"
        return [*rows, list(rows[3])]  # the last one twice

    _edit_summary(done, damage)
    note = io.StringIO()
    s = run_fleet([tree], done, FleetOptions(resume=True), client=client, progress=note)
    assert s.complete and s.rerun == 4 and s.ok == 4
    assert "fleet: --resume: 4 rows redone (" in note.getvalue(), note.getvalue()
    for why in ("ok without a", "status 'maybe'", "another group", "several rows"):
        assert why in note.getvalue(), note.getvalue()
    assert _rows(done) == good and len(read_summary(done / "summary.csv")) == 4


def test_resume_drops_rows_of_recordings_that_are_not_there(tree: Path, client: Any,
                                                            done: Path) -> None:
    def ghost(rows: list[list[str]]) -> list[list[str]]:
        extra = list(rows[0])
        extra[_col("recording")] = "bench9/ghost.mcap"
        return [*rows, extra]

    _edit_summary(done, ghost)
    note = io.StringIO()
    s = run_fleet([tree], done, FleetOptions(resume=True), client=client, progress=note)
    assert s.total == 4 and s.rerun == 0
    assert "1 rows dropped" in note.getvalue() and "bench9/ghost.mcap" in note.getvalue()
    assert "bench9/ghost.mcap" not in _rows(done)


def test_resume_of_another_input_trees_summary_redoes_every_row(
        tree: Path, client: Any, done: Path, tmp_path: Path) -> None:
    was = _rows(done)["bench0/r0.mcap"]
    other = tmp_path / "other" / "benches"
    shutil.copytree(tree, other)
    # same names, other content: the rows must be this tree's, not the summary's
    (other / "bench0" / "r0.mcap").unlink()
    synth(other / "bench0" / "r0.mcap", scenario="op-map", duration=40.0, seed=99,
          start=1_700_000_000.0)
    note = io.StringIO()
    s = run_fleet([other], done, FleetOptions(resume=True), client=client, progress=note)
    assert s.rerun == 4 and "4 rows redone (4 from another input tree" in note.getvalue()
    fresh = tmp_path / "fresh"
    run_fleet([other], fresh, FleetOptions(), client=client)
    assert _rows(done) == _rows(fresh)
    assert _rows(done)["bench0/r0.mcap"]["drift_final"] != was["drift_final"]


def test_resume_command_reads_back_to_the_same_options(tmp_path: Path) -> None:
    import shlex

    from drift_observer.cli import build_parser
    from drift_observer.tools.fleet import options_from_args

    opts = FleetOptions(params="p s.yaml", a=0.9, tau=-0.5, noise_ratio=1e-3, drift_map=True,
                        identify=True, tune=True, model_topic="/m", metrics_skip=2.5,
                        channels={"model": "NOx model", "sensor": "-x"},
                        csv={"delimiter": ";", "decimal": ",", "encoding": "cp1252"},
                        start="2024-01-01T00:00:00Z", group_by="none",
                        scheduler="tcp://127.0.0.1:8786", connect_timeout=2.5,
                        keep_outputs=True, force=True)
    line = resume_command(["in one", "-dash"], "out dir", opts)
    argv = shlex.split(line)
    assert argv[:2] == ["drift-observer", "fleet"] and "--force" not in argv
    _, parser = build_parser("fleet")
    args = parser.parse_args(argv[2:])
    assert args.paths == ["in one", "./-dash", "out dir"]
    again = options_from_args(args)
    assert again == FleetOptions(**{**vars(opts), "resume": True, "force": False})


# ------------------------------------------------------------------ issue 26 item 9: wording

#: --force help of every tool: "replace OUT if it exists and <is what it writes>; never an
#: input" (the rule of io/outputs.py, said once, the same way).
FORCE_HELP = (r"^replace OUT(\.png| \(and --map-out\))? if it exists and (is|holds) .+; "
              r"never an input$")


@pytest.mark.parametrize("command", [
    "replay", "plot", "convert", "export", "fleet", "synth",
])
def test_every_force_help_reads_the_same(command: str) -> None:
    import re

    from drift_observer.cli import build_parser

    _, parser = build_parser(command)
    force = next(a for a in parser._actions if "--force" in a.option_strings)
    text = " ".join(str(force.help).split())
    assert re.match(FORCE_HELP, text), text


def test_a_name_that_is_not_utf8_is_written_as_text_and_resumed(
        client: Any, tmp_path: Path) -> None:
    """A recording's file name in Latin-1 bytes (an old bench PC's share): summary.csv holds
    it as UTF-8 text (the byte as \\xfc), and --resume finds its row done."""
    root = tmp_path / "benches"
    name = os.fsdecode(b"m\xfcller.mcap")
    synth(root / "b" / "m.mcap", scenario="op-map", duration=40.0, seed=61,
          start=1_700_000_000.0).rename(root / "b" / name)
    out = tmp_path / "out"
    assert run_fleet([root], out, FleetOptions(), client=client).ok == 1
    rows = read_summary(out / "summary.csv")
    assert [r["recording"] for r in rows] == ["b/m\\xfcller.mcap"]
    s = run_fleet([root], out, FleetOptions(resume=True), client=client)
    assert s.complete and s.rerun == 0 and s.ok == 1
    assert len(read_summary(out / "summary.csv")) == 1
