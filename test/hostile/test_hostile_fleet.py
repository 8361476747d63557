"""``fleet`` over the whole hostile-recording corpus at once (the ``recording`` surface of
:mod:`hostile_corpus`).

For ``fleet`` a hostile recording is not the end of the command: it is a ``failed`` row, and
the rest of the fleet goes on (docs/fleet.md). One fleet on a loopback cluster reads every
hostile recording of the corpus beside a good bag, and each must be a failed row whose
reason is one line naming it (no traceback, no warning text; an ok row where the corpus
tolerates a clean success for replay), in bounded time, with the
inputs byte-identical afterwards and the good bag's row ok. A hostile *directory* without
``metadata.yaml`` is a folder, not a recording: it gives no row. (``fleet --params`` is in
the corpus's ``params`` table, run by test_hostile_files.py.)
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from hostile_corpus import FILES, Base, write_chunked_mcap
from test_hostile_files import _tree_digest

pytest.importorskip("distributed")

pytestmark = pytest.mark.slow

#: Wall time for the whole fleet (every hostile recording, two loaded workers).
FLEET_TIMEOUT_S = 900.0


def _base(root: Path) -> Base:
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = root / "good_bag"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=30.0, seed=1))
    params = root / "good_params.yaml"
    params.write_text("drift_observer:\n  ros__parameters:\n    a: 0.9\n")
    chunked = {c: root / f"chunked_{c}.mcap" for c in ("none", "zstd", "lz4")}
    for comp, path in chunked.items():
        write_chunked_mcap(path, comp)
    return Base(bag, params, chunked)


def test_every_hostile_recording_is_a_failed_row_and_the_fleet_goes_on(
        tmp_path: Path) -> None:
    import logging

    import dask
    from distributed import Client, LocalCluster

    from drift_observer.tools.fleet import LOCAL_CONFIG, FleetOptions, read_summary, run_fleet

    (tmp_path / "base").mkdir()
    base = _base(tmp_path / "base")
    files = tmp_path / "files"
    made: dict[str, Path] = {}
    h_tolerated = {h.name: h.tolerated for h in FILES}
    for h in FILES:
        if h.surface == "recording":
            home = files / h.name
            home.mkdir(parents=True)
            made[h.name] = h.make(home, base)
    good = files / "zz_good" / "good_bag"
    good.parent.mkdir()
    shutil.copytree(base.bag, good)
    before = {n: _tree_digest(p.parent) for n, p in made.items()}
    with dask.config.set(LOCAL_CONFIG):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.CRITICAL, memory_limit="3GiB")
    client: Any = Client(cluster)
    try:
        t0 = time.monotonic()
        s = run_fleet([files], tmp_path / "out", FleetOptions(), client=client)
        took = time.monotonic() - t0
    finally:
        client.close()
        cluster.close()
    assert took < FLEET_TIMEOUT_S
    rows = {r["recording"]: r for r in read_summary(tmp_path / "out" / "summary.csv")}
    assert rows["zz_good/good_bag"]["status"] == "ok"
    by_home: dict[str, list[dict[str, Any]]] = {}
    for name, row in rows.items():
        by_home.setdefault(name.split("/")[0], []).append(row)
    problems = []
    for name, path in made.items():
        got = by_home.get(name, [])
        if path.is_dir() and not path.is_symlink() and not (path / "metadata.yaml").exists() \
                and not any(True for _ in path.glob("*.mcap")):
            if got:  # a folder of non-recordings: nothing to read
                problems.append(f"{name}: rows for a folder without recordings: {got}")
            continue
        if not got:
            problems.append(f"{name}: no row")
            continue
        for row in got:
            reason = row["reason"]
            if row["status"] == "ok" and ({"*", "replay"} & h_tolerated[name]):
                continue  # it does not read the hostile part (the corpus says so)
            if row["status"] != "failed":
                problems.append(f"{name}: {row['recording']} is {row['status']}")
            elif ("\n" in reason or "Traceback" in reason or re.search(r"\w+Warning\b", reason)
                  or name not in reason):
                problems.append(f"{name}: reason {reason!r}")
            elif str(tmp_path / "out") in reason or "dask-scratch" in reason:
                problems.append(f"{name}: names a temporary: {reason!r}")
    assert not problems, "\n".join(problems)
    after = {n: _tree_digest(p.parent) for n, p in made.items()}
    assert after == before, sorted(n for n in made if after[n] != before[n])
    assert s.total == len(rows) and s.failed == sum(r["status"] != "ok" for r in rows.values())
