"""The worker side of ``fleet``: a :class:`FleetTask` (one recording, or one folder's
recordings with the drift map carried in start-time order) run on a Dask worker into rows.

A task takes paths and returns small rows: the worker reads the recording itself (MDF4/CSV
converted on the fly, exactly as ``replay`` does,
:func:`~drift_observer.tools.convert.bag_input`) and runs
:func:`~drift_observer.tools.replay.replay_bag` on it; with ``identify`` / ``tune``, ``a`` and
``tau`` (eq. 1-2) and ``noise_ratio`` are fitted per recording first.

Fault injection (docs/fleet.md): a worker whose task reaches a recording named as the
environment variable :data:`FAULT_KILL_ENV` says (the file or folder name) kills itself with
SIGKILL, every time.
"""

from __future__ import annotations

import contextlib
import os
import platform
import shutil
import signal
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.params import Params
from ..errors import (
    DriftObserverError,
    InputError,
    MissingExtraError,
    exception_text,
    import_extra,
)
from ..io.bags import open_bag
from ..io.csv_table import format_iso_ns
from .fleet_find import FleetItem
from .fleet_names import derived_name, run_name
from .fleet_options import FleetOptions, TaskSettings
from .fleet_summary import empty_row, failed_row, own_version
from .inputs import bag_input

__all__ = ["FAULT_KILL_ENV", "FleetTask", "make_tasks", "run_task", "worker_versions"]

#: Environment variable of the fault injection (see the module docstring).
FAULT_KILL_ENV = "DRIFT_OBSERVER_FLEET_FAULT_KILL"


@dataclass(frozen=True)
class FleetTask:
    """One Dask task: one recording, or one folder's recordings with the map carried."""

    recordings: tuple[FleetItem, ...]
    carry_map: bool



def make_tasks(recs: list[FleetItem], carry: bool) -> list[FleetTask]:
    """One task per recording, or (``carry``) one per group, in group order."""
    if not carry:
        return [FleetTask((r,), False) for r in recs]
    groups: dict[str, list[FleetItem]] = {}
    for r in recs:
        groups.setdefault(r.group, []).append(r)
    return [FleetTask(tuple(v), True) for _, v in sorted(groups.items())]


def _fault_injection(rec: FleetItem) -> None:
    """The documented fault injection: SIGKILL this worker at the named recording."""
    name = os.environ.get(FAULT_KILL_ENV)
    if name and Path(rec.path).name == name:
        os.kill(os.getpid(), signal.SIGKILL)


def _start_of(rec: FleetItem, settings: TaskSettings) -> int | None:
    """The recording's start (ns) for ordering a folder, or None if it cannot be read."""
    from ..io.formats import is_recording_path, open_recording

    try:
        if not is_recording_path(rec.path):
            with open_bag(rec.path) as bag:
                return int(bag.start_ns)
        if settings.recording.start_ns is not None:
            return settings.recording.start_ns
        with open_recording(rec.path, settings.recording.csv) as r:
            return None if r.start_ns is None else int(r.start_ns)
    except (DriftObserverError, ValueError, OSError):
        return None


def _fit(bag: Path, params: Params, opts: FleetOptions) -> Params:
    """``a`` and ``tau`` identified (``identify --out``), then ``noise_ratio`` tuned (``tune
    --params``), as the two commands compute them."""
    from ..io.params_file import with_fit
    from .grid import load_samples
    from .identify_fit import identify_samples
    from .tune import tune_arrays

    data = load_samples(bag, params, model_topic=opts.model_topic,
                        sensor_topic=opts.sensor_topic,
                        truth_topic=opts.truth_topic if opts.tune else None)
    if opts.identify:
        try:
            ident = identify_samples(data, params, max_delay=params.max_delay)
        except InputError as exc:
            raise InputError(f"identify: {exc}") from None
        params = with_fit(params, ident.a, ident.tau, params.max_delay)
    if opts.tune:
        try:
            res = tune_arrays(data.grid.model, data.samples.values, params.a,
                              params.delay_steps, params.sample_period, data.grid.truth,
                              delay=params.tau / params.sample_period,
                              sample_times=data.sample_times)
        except InputError as exc:
            raise InputError(f"tune: {exc}") from None
        params = params.replace(noise_ratio=res.noise_ratio)
    return params


def _rmse(metrics: dict[str, Any] | None, name: str) -> float | None:
    if metrics is None or name not in metrics:
        return None
    value = metrics[name].as_dict()["rmse"]
    return None if value is None else float(value)


@contextlib.contextmanager
def _naming(real: str, shown: list[str]) -> Iterator[None]:
    """An error of the block names the recording ``real``, not what stood in for it
    (``shown``: its scratch link, its converted bag)."""
    try:
        yield
    except (DriftObserverError, ValueError, OSError) as exc:
        text = str(exc)
        for stand_in in sorted((x for x in shown if x != real), key=len, reverse=True):
            text = text.replace(stand_in, real)
        if text == str(exc):
            raise
        if isinstance(exc, DriftObserverError):
            raise type(exc)(text) from None
        raise InputError(text) from None


def _replay_one(rec: FleetItem, settings: TaskSettings, work: Path, map_in: Path | None,
                map_out: Path | None) -> dict[str, Any]:
    """Replay one recording (``replay IN OUT`` with the fleet's options) into a row."""
    from .replay import replay_bag

    opts = settings.options
    row = empty_row(rec)
    if settings.runs_dir is not None:
        out = Path(settings.runs_dir) / run_name(rec.name)
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        out = work / "out.replay"
    source = _short_source(rec, work)
    shown = [source]
    with _naming(rec.path, shown), \
            bag_input(source, settings.recording, tmpdir=work, warnings=None) as bag_path:
        shown.append(str(bag_path))
        with open_bag(bag_path) as bag:
            start, end = int(bag.start_ns), int(bag.end_ns)
            counts = []
            for topic in (opts.model_topic, opts.sensor_topic):
                name = bag.resolve(topic)
                counts.append(None if name is None else bag.topics[name].count)
        params = settings.params
        if opts.identify or opts.tune:
            params = _fit(bag_path, params, opts)
        res = replay_bag(
            bag_path, out, params, overwrite=True, metrics_skip_s=opts.metrics_skip,
            model_topic=opts.model_topic, sensor_topic=opts.sensor_topic,
            truth_topic=opts.truth_topic, drift_map=settings.map_cfg, map_in=map_in,
            map_out=map_out, speed_topic=opts.speed_topic, fuel_topic=opts.fuel_topic)
    if settings.runs_dir is None:
        shutil.rmtree(out, ignore_errors=True)
    stats = res.drift_stats
    p = res.params
    row.update(
        status="ok", start=format_iso_ns(start), duration_s=(end - start) / 1e9,
        model_msgs=counts[0], sensor_msgs=counts[1],
        rejected_model=res.rejected_model, rejected_sensor=res.rejected_sensor,
        drift_final=res.final_drift, drift_mean=stats.get("mean"),
        drift_min=stats.get("min"), drift_max=stats.get("max"),
        drift_std_final=res.final_drift_std,
        rmse_model=_rmse(res.metrics, "model"), rmse_estimate=_rmse(res.metrics, "estimate"),
        rmse_estimate_map=_rmse(res.metrics, "estimate_map"),
        a=float(p["a"]), tau=float(p["tau"]), noise_ratio=float(p["noise_ratio"]),
        map_learned_nodes=None if res.drift_map is None else int(res.drift_map["learned_nodes"]),
    )
    return row


#: A recording's file name longer than this (bytes) is read through a short scratch link:
#: the conversion names its bag and MCAP files after the recording (``<name>.bag/...``),
#: which would pass the file system's 255.
LONG_NAME_BYTES = 128


def _short_source(rec: FleetItem, work: Path) -> str:
    """The path to read ``rec`` by: its own, or a symlink with a derived name in ``work``
    (same suffix, so the format is the same) when its file name is long."""
    p = Path(rec.path)
    if len(os.fsencode(p.name)) <= LONG_NAME_BYTES:
        return rec.path
    link = work / f"{derived_name(rec.name)}{''.join(p.suffixes[-1:])[:16]}"
    link.symlink_to(p)
    return str(link)


def _work_dir() -> str | None:
    """The worker's local directory (removed with a local cluster, even after a kill)."""
    try:
        distributed = import_extra("distributed", "fleet", "fleet")
        return str(distributed.get_worker().local_directory)
    except (MissingExtraError, ValueError):
        return None


def run_task(task: FleetTask, settings: TaskSettings) -> dict[str, Any]:
    """A Dask task (on a worker): the rows of the task's recordings, and the carried map's
    YAML text (None without one). Paths in, small rows out: nothing of a recording is sent."""
    rows: list[dict[str, Any]] = []
    map_text: str | None = None
    with tempfile.TemporaryDirectory(prefix="drift_observer_fleet_", dir=_work_dir()) as tmp:
        work = Path(tmp)
        recs = list(task.recordings)
        if task.carry_map:
            starts = {r.name: _start_of(r, settings) for r in recs}
            recs.sort(key=lambda r: (starts[r.name] is None, starts[r.name] or 0, r.name))
        map_file = work / "map.yaml"
        for rec in recs:
            _fault_injection(rec)
            if rec.problem is not None:
                rows.append(failed_row(rec, f"{rec.name} {rec.problem}"))
                continue
            carried = map_file if (task.carry_map and map_file.exists()) else None
            (work / "rec").mkdir()
            try:
                rows.append(_replay_one(rec, settings, work / "rec", carried,
                                        map_file if task.carry_map else None))
            except (DriftObserverError, ValueError, OSError) as exc:
                rows.append(failed_row(rec, str(exc)))
            except Exception as exc:
                rows.append(failed_row(rec, f"unexpected error {exception_text(exc)}"))
            shutil.rmtree(work / "rec", ignore_errors=True)
        if task.carry_map and map_file.exists():
            map_text = map_file.read_text()
    return {"rows": rows, "map": map_text}


def worker_versions() -> dict[str, str]:
    """Runs on every worker first: imports the replay code (so the first tasks do not each
    pay for it) and says which drift_observer the worker has."""
    from . import replay  # noqa: F401

    return {"drift_observer": own_version(), "python": platform.python_version()}
