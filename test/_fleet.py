"""Fleets of recordings for the fleet tests: several benches, every format, bad files."""

from __future__ import annotations

import io
import json
import logging
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np

from drift_observer.cli import main
from drift_observer.io.bags import BagWriter, open_bag
from drift_observer.tools.export import export_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

#: Name of the recording whose task kills its worker (the documented fault injection).
KILL_NAME = "kills-its-worker.mcap"
#: The numeric columns a row shares with ``replay --json`` (column -> how to read it there).
NUMERIC = ("rejected_model", "rejected_sensor", "drift_final", "drift_mean", "drift_min",
           "drift_max", "drift_std_final", "rmse_model", "rmse_estimate", "rmse_estimate_map",
           "a", "tau", "noise_ratio", "map_learned_nodes")


def synth(path: Path, **kw: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_scenario_bag(path, Scenario(**kw))
    return path


def without_truth(src: Path, dst: Path) -> Path:
    """``src`` with only the model and sensor topics (a bench recording has no truth)."""
    with open_bag(src) as bag:
        series = {t: bag.series(t) for t in ("nox/model", "nox/sensor")}
    dst.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(dst) as w:
        for t in series:
            w.add_topic(t)
        w.write(series)
    return dst


def mixed_fleet(root: Path, duration: float = 60.0) -> dict[str, Path]:
    """Three benches with sensors of different a and tau, every format, with and without the
    truth; start times a day apart. Returns name (relative to ``root``) -> path."""
    day = 86_400.0
    t0 = 1_700_000_000.0
    tmp = root.parent / f"{root.name}-src"
    out: dict[str, Path] = {}
    a_dir, b_dir, c_dir = root / "benchA", root / "benchB", root / "benchC"
    out["benchA/a1.mcap"] = synth(a_dir / "a1.mcap", scenario="soi-steps", duration=duration,
                                  seed=1, start=t0, a=0.9, tau=0.75)
    out["benchA/a2"] = synth(a_dir / "a2", scenario="soi-steps", duration=duration, seed=2,
                             start=t0 + day, a=0.9, tau=0.75)
    b_src = synth(tmp / "b1", scenario="eudc", duration=duration, seed=3, start=t0, a=0.85,
                  tau=0.5)
    b_dir.mkdir(parents=True)
    export_bag(b_src, b_dir / "b1.mf4")
    out["benchB/b1.mf4"] = b_dir / "b1.mf4"
    b2 = synth(tmp / "b2", scenario="eudc", duration=duration, seed=4, start=t0 + day, a=0.85,
               tau=0.5)
    export_bag(b2, b_dir / "b2.csv")
    out["benchB/b2.csv"] = b_dir / "b2.csv"
    c_src = synth(tmp / "c1", scenario="soi-steps", duration=duration, seed=5, start=t0,
                  a=0.95, tau=1.0)
    out["benchC/c1.mcap"] = without_truth(c_src, c_dir / "c1.mcap")
    c2 = without_truth(synth(tmp / "c2", scenario="eudc", duration=duration, seed=6,
                             start=t0 + day, a=0.95, tau=1.0), tmp / "c2-bag")
    export_bag(c2, c_dir / "c2.csv")
    out["benchC/c2.csv"] = c_dir / "c2.csv"
    return out


def bad_recordings(folder: Path, good: Path) -> dict[str, str]:
    """A truncated bag, a text file named .mf4, an empty CSV: name -> what the reason says."""
    folder.mkdir(parents=True, exist_ok=True)
    data = good.read_bytes()
    (folder / "truncated.mcap").write_bytes(data[: len(data) // 2])
    (folder / "text.mf4").write_text("this is not an MDF file\n")
    (folder / "empty.csv").write_bytes(b"")
    return {"truncated.mcap": "truncated.mcap", "text.mf4": "MDF", "empty.csv": "empty"}


def replay_json(path: Path, out: Path, *args: str) -> dict[str, Any]:
    """``drift-observer replay IN OUT --json ...`` in this process (its printed result)."""
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = main(["replay", str(path), str(out), "--json", *args])
    assert code == 0
    doc: dict[str, Any] = json.loads(buf.getvalue())
    return doc


def replay_numbers(doc: dict[str, Any]) -> dict[str, Any]:
    """The row's numbers as ``replay --json`` reports them."""
    metrics = doc["metrics"] or {}

    def rmse(name: str) -> float | None:
        m = metrics.get(name)
        return None if m is None else m["rmse"]

    p = doc["params"]
    return {
        "rejected_model": doc["rejected"]["model"], "rejected_sensor": doc["rejected"]["sensor"],
        "drift_final": doc["final_drift"], "drift_mean": doc["drift_stats"]["mean"],
        "drift_min": doc["drift_stats"]["min"], "drift_max": doc["drift_stats"]["max"],
        "drift_std_final": doc["final_drift_std"], "rmse_model": rmse("model"),
        "rmse_estimate": rmse("estimate"), "rmse_estimate_map": rmse("estimate_map"),
        "a": p["a"], "tau": p["tau"], "noise_ratio": p["noise_ratio"],
        "map_learned_nodes": None if doc["drift_map"] is None
        else doc["drift_map"]["learned_nodes"],
    }


def assert_close(row: dict[str, Any], expected: dict[str, Any], tol: float = 1e-9) -> None:
    for k, v in expected.items():
        got = row[k]
        if v is None or got is None:
            assert got is None and v is None, (row["recording"], k, got, v)
        else:
            assert math.isclose(float(got), float(v), rel_tol=tol, abs_tol=tol), (
                row["recording"], k, got, v)


@contextmanager
def local_cluster(workers: int = 2, **env: str) -> Iterator[Any]:
    """A loopback LocalCluster like the command's (single-threaded processes, no dashboard,
    one retry of a task whose worker died) and its client."""
    import dask
    from distributed import Client, LocalCluster

    from drift_observer.tools.fleet import LOCAL_CONFIG

    with dask.config.set(LOCAL_CONFIG):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.CRITICAL, env=env)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def drift_of(bag: Path) -> np.ndarray:
    """The ``nox/drift`` values a replay wrote."""
    with open_bag(bag) as b:
        return np.asarray(b.series("nox/drift").values)


def children_of(pid: int) -> list[Any]:
    import psutil

    try:
        return list(psutil.Process(pid).children(recursive=True))
    except psutil.NoSuchProcess:
        return []


def env_for_cli() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env
