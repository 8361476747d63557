"""``drift-observer fleet IN... OUT``: every recording of a department through replay, on Dask.

DESIGN §10. The client walks the inputs (recordings of every format, folders searched
recursively), makes one task per recording (with ``--drift-map --group-by folder``: one task
per folder, its recordings replayed in start-time order with the map carried from one to the
next, as ``replay --map-out`` then ``--map-in``) and hands them to a Dask cluster: a
:class:`distributed.LocalCluster` of single-threaded worker processes that the command starts
and stops, or an existing cluster (``--scheduler tcp://HOST:PORT``).

A task takes paths and returns small rows: the worker reads the recording itself (MDF4/CSV
converted on the fly, exactly as ``replay`` does, :func:`~drift_observer.tools.convert.bag_input`)
and runs :func:`~drift_observer.tools.replay.replay_bag` on it, so a row's numbers are the ones
``drift-observer replay`` of that recording with the same options prints. With
``--identify`` / ``--tune``, ``a`` and ``tau`` (eq. 1-2, :func:`~drift_observer.tools.identify.
identify_arrays`) and ``noise_ratio`` (the innovation likelihood,
:func:`~drift_observer.tools.tune.tune_arrays`) are fitted per recording first, as ``identify
--out P1``, ``tune --params P1 --out P2`` and ``replay --params P2`` would do in turn.

OUT (a directory): ``summary.csv`` (RFC 4180, one row per recording, :data:`COLUMNS`),
appended and flushed as each task completes; ``summary.json`` (strict JSON: the rows, the
options, the versions), written at the start, at the end and when the run is stopped;
``fleet.png`` (with matplotlib); ``maps/<group>.yaml`` (the carried maps); ``runs/<name>``
(each replay's output bag, only with ``--keep-outputs``).

Faults: a recording that cannot be read is a ``failed`` row with its one-line reason; a worker
that dies is replaced (the nanny) and its task retried; a task whose workers die twice
(``distributed.scheduler.allowed-failures`` = 1 on the local cluster) is a ``failed`` row
"killed the worker twice". SIGINT/SIGTERM stop the run with the finished rows in OUT;
``--resume`` completes it, skipping the recordings that have a row.

Fault injection (documented in docs/fleet.md, for testing a deployment): a worker whose task
reaches a recording named as the environment variable ``DRIFT_OBSERVER_FLEET_FAULT_KILL`` says
(the file or folder name) kills itself with SIGKILL, every time.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import platform
import shutil
import signal
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Any, TextIO

from ..core.params import Params
from ..core.pipeline import MapConfig
from ..core.topics import FUEL_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC, TRUTH_TOPIC
from ..errors import CliError, DriftObserverError, InputError
from ..io.atomic import atomic_file, creating_temporary, termination_guard
from ..io.bags import open_bag
from ..io.csv_table import CsvOptions, format_iso_ns, is_csv_path, parse_start
from ..io.mdf import is_mdf_path
from ..io.outputs import check_output
from ..io.recording import one_line
from ..io.safe_read import describe, read_bytes, read_json
from .convert import ROLES, RecordingOptions, add_recording_arguments, bag_input
from .options import add_topic_arguments
from .report import to_json

__all__ = [
    "COLUMNS",
    "FAULT_KILL_ENV",
    "FleetItem",
    "FleetOptions",
    "FleetSummary",
    "add_arguments",
    "discover",
    "run",
    "run_fleet",
]

#: The columns of ``summary.csv`` (and the keys of each row of ``summary.json``), DESIGN §10.
COLUMNS: tuple[str, ...] = (
    "recording", "group", "format", "status", "reason", "start", "duration_s",
    "model_msgs", "sensor_msgs", "rejected_model", "rejected_sensor",
    "drift_final", "drift_mean", "drift_min", "drift_max", "drift_std_final",
    "rmse_model", "rmse_estimate", "rmse_estimate_map", "a", "tau", "noise_ratio",
    "map_learned_nodes",
)
_INT_COLUMNS = frozenset({"model_msgs", "sensor_msgs", "rejected_model", "rejected_sensor",
                          "map_learned_nodes"})
_FLOAT_COLUMNS = frozenset({"duration_s", "drift_final", "drift_mean", "drift_min", "drift_max",
                            "drift_std_final", "rmse_model", "rmse_estimate",
                            "rmse_estimate_map", "a", "tau", "noise_ratio"})
#: What OUT may hold (``--force`` replaces only such a directory; ``--resume`` continues it).
OUT_ENTRIES = frozenset({"summary.csv", "summary.json", "fleet.png", "maps", "runs"})
#: Environment variable of the fault injection (see the module docstring).
FAULT_KILL_ENV = "DRIFT_OBSERVER_FLEET_FAULT_KILL"
#: Retries of a task whose worker died (Dask's ``allowed-failures``) on the local cluster.
ALLOWED_FAILURES = 1
def _own_version() -> str:
    """This drift_observer's version (the installed distribution's)."""
    try:
        return package_version("drift_observer")
    except PackageNotFoundError:
        return "unknown"


#: Settings of the local cluster: one retry of a task whose worker died; each worker holds
#: only the task it runs (``worker-saturation`` 1: with more, a task queued behind one that
#: kills the worker would die with it, and twice is a failed row); and the workers' own
#: periodic chores (event-loop tick, system and memory monitors) woken less often, so they
#: take the GIL from the replay less (docs/fleet.md: up to 1.5x faster on a loaded machine).
#: config/dask-fleet.yaml holds the same for a cluster of one's own (a test keeps them equal).
LOCAL_CONFIG: dict[str, Any] = {"distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                                "distributed.scheduler.worker-saturation": 1.0,
                                "distributed.admin.tick.interval": "1s",
                                "distributed.admin.system-monitor.interval": "5s",
                                "distributed.worker.memory.monitor-interval": "1s",
                                # Dask's statistical profiler samples every thread's stack
                                # every 10 ms, holding the GIL the replay needs: 1 worker
                                # took ~1.25x the in-process loop with it on.
                                "distributed.worker.profile.enabled": False,
                                # Dask's default also sets MALLOC_TRIM_THRESHOLD_=65536 in each
                                # worker, which turns off glibc's dynamic mmap threshold: every
                                # large numpy array is then mmap'ed and page-faulted anew, and a
                                # replay took 1.7x as long (0.61 -> 1.02 s for a 6000 s bag).
                                # None: not set (Dask's own way of unsetting one).
                                "distributed.nanny.pre-spawn-environ": {
                                    "MALLOC_TRIM_THRESHOLD_": None,
                                    "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                                    "OPENBLAS_NUM_THREADS": 1}}
#: Most worker processes ``--workers`` may ask for.
MAX_WORKERS = 1024
#: Seconds to wait for an existing scheduler to answer.
CONNECT_TIMEOUT_S = 20.0


# ----------------------------------------------------------------------------- options


@dataclass(frozen=True)
class FleetOptions:
    """What ``fleet`` does (the command-line options; see :func:`add_arguments`).

    The first block decides the rows (``--resume`` requires it to equal the interrupted
    run's); the second only how the run is executed.
    """

    params: str | None = None
    a: float | None = None
    tau: float | None = None
    noise_ratio: float | None = None
    drift_map: bool = False
    identify: bool = False
    tune: bool = False
    model_topic: str = MODEL_TOPIC
    sensor_topic: str = SENSOR_TOPIC
    truth_topic: str = TRUTH_TOPIC
    speed_topic: str = SPEED_TOPIC
    fuel_topic: str = FUEL_TOPIC
    metrics_skip: float = 0.0
    channels: dict[str, str] = field(default_factory=dict)  # role -> channel selector
    csv: dict[str, str] = field(default_factory=dict)  # CsvOptions fields given
    start: str | None = None  # --start of a recording (ISO 8601 or epoch seconds)
    group_by: str = "folder"
    # execution
    workers: int | None = None
    scheduler: str | None = None
    resume: bool = False
    keep_outputs: bool = False
    force: bool = False

    def row_options(self) -> dict[str, Any]:
        """The options that decide the rows (recorded in summary.json, checked on resume)."""
        d = asdict(self)
        for k in ("workers", "scheduler", "resume", "keep_outputs", "force"):
            d.pop(k)
        return d


@dataclass(frozen=True)
class _Settings:
    """What a worker needs to replay a recording (small, pickled into every task)."""

    params: Params
    map_cfg: MapConfig | None
    recording: RecordingOptions
    options: FleetOptions
    runs_dir: str | None  # OUT/runs with --keep-outputs


def _usage(text: str) -> CliError:
    return CliError(text, exit_code=2)


def _settings(opts: FleetOptions, runs_dir: Path | None) -> _Settings:
    """Validate the options and read the params file (on the client, before any task)."""
    from .replay import MAX_METRICS_SKIP_S, map_config_from_args, params_from_args

    if opts.group_by not in ("folder", "none"):
        raise _usage(f"group_by must be 'folder' or 'none', got {opts.group_by!r}")
    if opts.workers is not None and opts.scheduler is not None:
        raise _usage("give either a number of workers or a scheduler address, not both")
    if opts.workers is not None and not (1 <= opts.workers <= MAX_WORKERS):
        raise _usage(f"workers must be in [1, {MAX_WORKERS}], got {opts.workers!r}")
    if not (0.0 <= opts.metrics_skip <= MAX_METRICS_SKIP_S):
        raise _usage(f"metrics_skip must be in [0, {MAX_METRICS_SKIP_S:.3g}] s, got "
                     f"{opts.metrics_skip!r}")
    ns = argparse.Namespace(params=None if opts.params is None else Path(opts.params),
                            a=opts.a, tau=opts.tau, noise_ratio=opts.noise_ratio,
                            drift_map=opts.drift_map, map_in=None, map_out=None)
    try:
        params = params_from_args(ns)
        map_cfg = map_config_from_args(ns, params)
        rec = RecordingOptions(
            {k: v for k, v in opts.channels.items()},
            CsvOptions(**opts.csv),
            None if opts.start is None else parse_start(opts.start))
    except (DriftObserverError, ValueError, OSError, TypeError) as exc:
        raise _usage(one_line(str(exc))) from None
    unknown = set(opts.channels) - {r.name for r in ROLES}
    if unknown:
        raise _usage(f"unknown channel roles: {', '.join(sorted(unknown))}")
    return _Settings(params, map_cfg, rec, opts, None if runs_dir is None else str(runs_dir))


# ----------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class FleetItem:
    """A recording found in the inputs: its path, name (relative to the common root of the
    inputs), group (its folder, relative; ``.`` for the root), format, and why it cannot be
    read at all (a FIFO, a device: never opened), if so. A recording directly in the root is
    in the group named as the root folder."""

    path: str
    name: str
    group: str
    format: str
    problem: str | None = None


def _format_of(p: Path, is_dir: bool) -> str:
    if is_dir:
        return "rosbag2"
    if p.suffix.lower() == ".mcap":
        return "mcap"
    if p.suffix.lower() == ".mf4":
        return "MDF4"
    if is_mdf_path(p):
        return "MDF"
    return "CSV"


def _is_recording_name(p: Path) -> bool:
    return p.suffix.lower() == ".mcap" or is_mdf_path(p) or is_csv_path(p)


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _walk(top: Path, seen: set[tuple[int, int]]) -> Iterator[tuple[Path, bool, str | None]]:
    """``(path, is_bag_directory, problem)`` of every recording under the folder ``top``, in
    name order; symlinked folders are followed once (a loop ends where it started)."""
    try:
        st = top.stat()
    except OSError:
        return
    ident = (st.st_dev, st.st_ino)
    if ident in seen:
        return
    seen.add(ident)
    if os.path.lexists(top / "metadata.yaml"):  # a bag (replay says if it is a bad one)
        yield top, True, None
        return
    try:
        with os.scandir(top) as it:
            entries = sorted(it, key=lambda e: e.name)
    except OSError as exc:
        yield top, True, f"cannot list the folder: {exc.strerror or exc}"
        return
    for e in entries:
        if e.name.startswith("."):  # hidden: temporaries of atomic writes, .git, ...
            continue
        p = Path(e.path)
        try:
            if e.is_dir():  # follows a symlink; loops are cut by ``seen``
                yield from _walk(p, seen)
                continue
            if not _is_recording_name(p):
                continue
            mode = e.stat().st_mode
        except OSError as exc:  # a dangling symlink, a vanished entry
            if _is_recording_name(p):
                yield p, False, f"cannot be read: {exc.strerror or exc}"
            continue
        yield p, False, None if stat.S_ISREG(mode) else f"is {_kind(mode)}, not a recording file"


def discover(inputs: Sequence[str | os.PathLike[str]]) -> tuple[Path, list[FleetItem]]:
    """The common root of ``inputs`` and every recording in them (folders searched
    recursively; a folder with ``metadata.yaml`` is a bag), each once, in name order.

    Raises:
        CliError: an input that does not exist (exit 2).
    """
    found: list[tuple[Path, bool, str | None]] = []
    seen: set[tuple[int, int]] = set()
    tops: list[Path] = []
    for raw in inputs:
        p = Path(raw)
        try:
            st = p.stat()
        except OSError as exc:
            raise _usage(f"{p}: {exc.strerror or 'cannot be read'}") from None
        a = Path(os.path.abspath(p))
        if stat.S_ISDIR(st.st_mode):
            is_bag = os.path.lexists(p / "metadata.yaml")
            tops.append(a.parent if is_bag else a)
            found += list(_walk(p, seen))
        else:
            tops.append(a.parent)
            found.append((p, False, None if stat.S_ISREG(st.st_mode)
                          else f"is {_kind(st.st_mode)}, not a recording file"))
    root = Path(os.path.commonpath([str(t) for t in tops])) if tops else Path.cwd()
    recs: dict[str, FleetItem] = {}
    real: set[str] = set()
    for p, is_dir, problem in found:
        a = Path(os.path.abspath(p))
        key = os.path.realpath(a)
        if problem is None and key in real:  # the same recording reached twice (symlinks,
            continue  # overlapping inputs); a FIFO or device gets its row under each name
        real.add(key)
        name = a.relative_to(root).as_posix()
        folder = a.parent.relative_to(root).as_posix()
        group = folder if folder != "." else (root.name or ".")
        recs.setdefault(name, FleetItem(str(a), name, group, _format_of(p, is_dir), problem))
    return root, sorted(recs.values(), key=lambda r: r.name)


# ----------------------------------------------------------------------------- worker side


@dataclass(frozen=True)
class _Task:
    """One Dask task: one recording, or one folder's recordings with the map carried."""

    recordings: tuple[FleetItem, ...]
    carry_map: bool


def _empty_row(rec: FleetItem) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(COLUMNS)
    row.update(recording=rec.name, group=rec.group, format=rec.format, reason="")
    return row


def _failed_row(rec: FleetItem, reason: str) -> dict[str, Any]:
    row = _empty_row(rec)
    text = one_line(reason).replace(rec.path, rec.name)
    row.update(status="failed", reason=text)
    return row


def _fault_injection(rec: FleetItem) -> None:
    """The documented fault injection: SIGKILL this worker at the named recording."""
    name = os.environ.get(FAULT_KILL_ENV)
    if name and Path(rec.path).name == name:
        os.kill(os.getpid(), signal.SIGKILL)


def _start_of(rec: FleetItem, settings: _Settings) -> int | None:
    """The recording's start (ns) for ordering a folder, or None if it cannot be read."""
    from .convert import is_recording_path, open_recording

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
    from .grid import load_grid
    from .identify import identify_arrays
    from .tune import tune_arrays

    grid = load_grid(bag, params, model_topic=opts.model_topic,
                     sensor_topic=opts.sensor_topic,
                     truth_topic=opts.truth_topic if opts.tune else None)
    if opts.identify:
        try:
            ident = identify_arrays(grid.model, grid.sensor, params.sample_period,
                                    max_delay=params.max_delay)
        except InputError as exc:
            raise InputError(f"identify: {exc}") from None
        params = with_fit(params, ident.a, ident.tau, params.max_delay)
    if opts.tune:
        try:
            res = tune_arrays(grid.model, grid.sensor, params.a, params.delay_steps,
                              params.sample_period, grid.truth,
                              delay=params.tau / params.sample_period)
        except InputError as exc:
            raise InputError(f"tune: {exc}") from None
        params = params.replace(noise_ratio=res.noise_ratio)
    return params


def _rmse(metrics: dict[str, Any] | None, name: str) -> float | None:
    if metrics is None or name not in metrics:
        return None
    value = metrics[name].as_dict()["rmse"]
    return None if value is None else float(value)


def _replay_one(rec: FleetItem, settings: _Settings, work: Path, map_in: Path | None,
                map_out: Path | None) -> dict[str, Any]:
    """Replay one recording (``replay IN OUT`` with the fleet's options) into a row."""
    from .replay import replay_bag

    opts = settings.options
    row = _empty_row(rec)
    if settings.runs_dir is not None:
        out = Path(settings.runs_dir) / f"{rec.name}.replay"
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        out = work / "out.replay"
    with bag_input(rec.path, settings.recording, tmpdir=work, warnings=None) as bag_path:
        with open_bag(bag_path) as bag:
            start, end = int(bag.start_ns), int(bag.end_ns)
            counts = []
            for topic in (opts.model_topic, opts.sensor_topic):
                name = bag.resolve(topic)
                counts.append(None if name is None else bag.topics[name].count)
        params = settings.params
        try:
            if opts.identify or opts.tune:
                params = _fit(bag_path, params, opts)
            res = replay_bag(
                bag_path, out, params, overwrite=True, metrics_skip_s=opts.metrics_skip,
                model_topic=opts.model_topic, sensor_topic=opts.sensor_topic,
                truth_topic=opts.truth_topic, drift_map=settings.map_cfg, map_in=map_in,
                map_out=map_out, speed_topic=opts.speed_topic, fuel_topic=opts.fuel_topic)
        except DriftObserverError as exc:  # name the recording, not its converted bag
            if str(bag_path) == rec.path or str(bag_path) not in str(exc):
                raise
            raise type(exc)(str(exc).replace(str(bag_path), rec.path)) from None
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


def _work_dir() -> str | None:
    """The worker's local directory (removed with a local cluster, even after a kill)."""
    try:
        from distributed import get_worker

        return str(get_worker().local_directory)
    except (ImportError, ValueError):
        return None


def run_task(task: _Task, settings: _Settings) -> dict[str, Any]:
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
                rows.append(_failed_row(rec, f"{rec.name} {rec.problem}"))
                continue
            carried = map_file if (task.carry_map and map_file.exists()) else None
            (work / "rec").mkdir()
            try:
                rows.append(_replay_one(rec, settings, work / "rec", carried,
                                        map_file if task.carry_map else None))
            except (DriftObserverError, ValueError, OSError) as exc:
                rows.append(_failed_row(rec, str(exc)))
            except Exception as exc:
                rows.append(_failed_row(rec, f"unexpected error {type(exc).__name__}: {exc}"))
            shutil.rmtree(work / "rec", ignore_errors=True)
        if task.carry_map and map_file.exists():
            map_text = map_file.read_text()
    return {"rows": rows, "map": map_text}


def worker_versions() -> dict[str, str]:
    """Runs on every worker first: imports the replay code (so the first tasks do not each
    pay for it) and says which drift_observer the worker has."""
    from . import replay  # noqa: F401

    return {"drift_observer": _own_version(), "python": platform.python_version()}


def _ignore_sigint_plugin() -> Any:
    """Worker plugin of the local cluster: Ctrl-C in the terminal reaches the whole process
    group; the workers leave it to the command, which stops them in order."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class IgnoreSigint(WorkerPlugin):  # type: ignore[misc]
        name = "drift-observer-ignore-sigint"

        def setup(self, worker: Any) -> None:
            with contextlib.suppress(ValueError):  # not the main thread: nothing to do
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreSigint()


# ----------------------------------------------------------------------------- OUT


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _parse(column: str, text: str) -> Any:
    if text == "":
        return "" if column == "reason" else None
    if column in _INT_COLUMNS:
        return int(text)
    if column in _FLOAT_COLUMNS:
        return float(text)
    return text


def _fleet_out(path: Path) -> str | None:
    """Whether an existing OUT may be replaced (``--force``): a fleet's OUT, nothing else."""
    if not path.is_dir():
        return "is not a fleet output directory"
    names = {p.name for p in path.iterdir() if not p.name.startswith(".summary")}
    other = sorted(names - OUT_ENTRIES)
    if other or "summary.csv" not in names:
        shown = ", ".join(other[:3]) or "no summary.csv"
        return f"is not a fleet output ({shown})"
    return None


#: Largest ``summary.csv`` read back (``--resume``): a row is about 300 bytes, so this holds
#: some 200 000 recordings. One byte more and the resume is refused, never read whole.
MAX_SUMMARY_BYTES = 64 * 1024 * 1024


def read_summary(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``summary.csv`` (typed as written); a torn last line is dropped.

    Read through :mod:`~drift_observer.io.safe_read` (a regular file of at most
    :data:`MAX_SUMMARY_BYTES`); anything else (not UTF-8, a cell the CSV reader refuses, a
    number that does not parse, a row of other length) is one line naming the file (and the
    line), exit 2."""
    where = describe(path, "fleet summary")
    try:
        raw = read_bytes(path, "fleet summary", cap=MAX_SUMMARY_BYTES)
    except DriftObserverError as exc:
        raise _usage(str(exc)) from None
    if raw and not raw.endswith(b"\r\n"):
        raw = raw[: raw.rfind(b"\r\n") + 2] if b"\r\n" in raw else b""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _usage(f"{where}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset "
                     f"{exc.start})") from None
    # strict: after the torn line is cut off every row is whole, so a quote left open or a
    # row of other length is a damaged file (refused, not silently redone)
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = next(reader, None)
        if header is None:
            return []
        if tuple(header) != COLUMNS:
            raise _usage(f"{where}: not a fleet summary (other columns)")
        rows = []
        for r in reader:
            if len(r) != len(COLUMNS):
                raise _usage(f"{where}:{reader.line_num}: {len(r)} fields, a fleet summary "
                             f"row has {len(COLUMNS)}")
            rows.append({c: _parse(c, v) for c, v in zip(COLUMNS, r)})
    except (csv.Error, ValueError, OverflowError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise _usage(f"{where}:{reader.line_num}: not a fleet summary row: {reason}") from None
    return rows


class _Out:
    """OUT while the run goes on: rows appended and flushed, summary.json kept current."""

    def __init__(self, out: Path, root: Path, opts: FleetOptions, inputs: list[str]) -> None:
        self.dir = out
        self.csv_path = out / "summary.csv"
        self.json_path = out / "summary.json"
        self.root = root
        self.opts = opts
        self.inputs = inputs
        self.rows: list[dict[str, Any]] = []
        self.t0 = time.time()
        self.resumed = 0
        self._f: TextIO | None = None
        self._writer: Any = None

    def open(self) -> None:
        existing = self.csv_path.exists()
        if existing:
            self.rows = read_summary(self.csv_path)
            self.resumed = len(self.rows)
            self._rewrite_csv(self.rows)  # drops a torn last line
        self.dir.mkdir(parents=True, exist_ok=True)
        self._append()
        if not existing:
            assert self._f is not None
            self._writer.writerow(COLUMNS)
            self._f.flush()
        self.write_json(complete=False)

    def _rewrite_csv(self, rows: list[dict[str, Any]]) -> None:
        with atomic_file(self.csv_path) as tmp, open(tmp, "w", newline="",
                                                     encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\r\n")
            w.writerow(COLUMNS)
            w.writerows([_cell(r[c]) for c in COLUMNS] for r in rows)

    def drop(self, names: set[str]) -> None:
        """Forget rows (of a folder that is redone as a whole)."""
        if not names:
            return
        self.rows = [r for r in self.rows if r["recording"] not in names]
        self.resumed = len(self.rows)
        self.close()
        self._rewrite_csv(self.rows)
        self._append()

    def _append(self) -> None:
        """Open summary.csv for appending (kept open: a row is written as it comes)."""
        self._f = open(self.csv_path, "a", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._f, lineterminator="\r\n")

    def add(self, rows: Iterable[dict[str, Any]]) -> None:
        assert self._f is not None
        for row in rows:
            self._writer.writerow([_cell(row[c]) for c in COLUMNS])
            self.rows.append({c: _parse(c, _cell(row[c])) for c in COLUMNS})
        self._f.flush()

    def write_map(self, group: str, text: str) -> None:
        path = self.dir / "maps" / f"{group}.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp:
            tmp.write_text(text)

    def document(self, complete: bool) -> dict[str, Any]:
        import numpy

        versions = {"drift_observer": _own_version(), "python": platform.python_version(),
                    "numpy": numpy.__version__}
        for dist in ("dask", "distributed"):
            with contextlib.suppress(PackageNotFoundError):
                versions[dist] = package_version(dist)
        ok = sum(1 for r in self.rows if r["status"] == "ok")
        rows = sorted(self.rows, key=lambda r: r["recording"])
        return {
            "complete": complete,
            "root": str(self.root),
            "inputs": self.inputs,
            "options": self.opts.row_options(),
            "versions": versions,
            "counts": {"rows": len(rows), "ok": ok, "failed": len(rows) - ok},
            "columns": list(COLUMNS),
            "rows": rows,
        }

    def write_json(self, complete: bool) -> None:
        text = to_json(self.document(complete))
        with atomic_file(self.json_path) as tmp:
            tmp.write_text(text + "\n")

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def finish(self, complete: bool) -> None:
        """summary.csv sorted by recording, summary.json (at the end and when stopped)."""
        self.close()
        self._rewrite_csv(sorted(self.rows, key=lambda r: r["recording"]))
        self.write_json(complete)


# ----------------------------------------------------------------------------- progress


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class _Progress:
    """done / total, failed, elapsed, ETA on stderr: a bar on a terminal, lines otherwise."""

    def __init__(self, stream: TextIO | None, total: int, done: int, failed: int) -> None:
        self.stream = stream
        self.tty = bool(stream is not None and stream.isatty())
        self.total, self.done, self.failed = total, done, failed
        self.start_done = done
        self.t0 = self.t_run = time.perf_counter()

    def running(self) -> None:
        """The tasks are submitted: the ETA counts from here (not the cluster's start)."""
        self.t_run = time.perf_counter()

    def line(self, last: str = "") -> str:
        elapsed = time.perf_counter() - self.t0
        new = self.done - self.start_done
        left = self.total - self.done
        eta = "-" if new == 0 else _clock((time.perf_counter() - self.t_run) / new * left)
        text = (f"{self.done}/{self.total} done, {self.failed} failed, elapsed "
                f"{_clock(elapsed)}, ETA {eta}")
        if self.tty:
            width = 24
            frac = self.done / self.total if self.total else 1.0
            bar = "#" * int(frac * width)
            return f"\rfleet [{bar:<{width}}] {text}"
        return f"fleet: {text}" + (f": {last}" if last else "")

    def update(self, rows: Sequence[dict[str, Any]]) -> None:
        self.done += len(rows)
        self.failed += sum(1 for r in rows if r["status"] != "ok")
        if self.stream is None:
            return
        last = ", ".join(f"{r['recording']} {r['status']}" for r in rows[:3])
        if len(rows) > 3:
            last += f", ... ({len(rows)} recordings)"
        self.stream.write(self.line(last) + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ----------------------------------------------------------------------------- client


@dataclass
class FleetSummary:
    """What a fleet run gave (``as_dict`` is summary.json's content)."""

    out: str
    total: int
    ok: int
    failed: int
    resumed: int
    elapsed_s: float  # the whole call: cluster start-up, tasks, summary, plot
    complete: bool
    plot: str | None
    document: dict[str, Any]
    tasks_s: float = 0.0  # from the first task submitted to the last result

    @property
    def exit_code(self) -> int:
        """0 when every row is ok, else 1."""
        return 0 if self.failed == 0 else 1


def _tasks(recs: list[FleetItem], carry: bool) -> list[_Task]:
    if not carry:
        return [_Task((r,), False) for r in recs]
    groups: dict[str, list[FleetItem]] = {}
    for r in recs:
        groups.setdefault(r.group, []).append(r)
    return [_Task(tuple(v), True) for _, v in sorted(groups.items())]


def _distributed() -> Any:
    """The ``distributed`` package (the ``fleet`` extra), or a one-line error."""
    try:
        import distributed
    except ImportError:
        raise InputError("fleet needs Dask: pip install 'drift_observer[fleet]' "
                         "(dask[distributed])") from None
    return distributed


@contextlib.contextmanager
def _then(close: Callable[[], object], what: str) -> Iterator[None]:
    """The block, then ``close()``, whatever happens. A close that fails (a ``TimeoutError()``
    with no text when a loaded machine shuts Dask down slowly) does not replace an exception
    already on its way: a SIGTERM's ``Terminated`` (exit 143), Ctrl-C, a task's error go on
    (it was: ``drift-observer fleet: error:`` and exit 1). Alone it is one line naming
    ``what``."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            close()
        raise
    try:
        close()
    except Exception as exc:
        text = one_line(str(exc))
        raise InputError(f"{what}: {type(exc).__name__}" + (f": {text}" if text else "")
                         ) from None


@contextlib.contextmanager
def _local_client(workers: int, local_dir: str) -> Iterator[Any]:
    """A LocalCluster of single-threaded worker processes on loopback (no dashboard), and
    its client; both closed on the way out, whatever happens."""
    import logging

    import dask

    d = _distributed()
    cluster: Any = None
    def close_cluster() -> None:
        if cluster is not None:
            cluster.close()

    with dask.config.set(LOCAL_CONFIG), _then(close_cluster, "closing the local Dask cluster"):
        with creating_temporary():  # a SIGTERM meanwhile is raised once it can be closed
            cluster = d.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None,
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.CRITICAL, local_directory=local_dir)
        client = d.Client(cluster)
        with _then(client.close, "closing the Dask client"):
            client.register_plugin(_ignore_sigint_plugin())
            yield client


@contextlib.contextmanager
def _remote_client(address: str) -> Iterator[Any]:
    try:
        client = _distributed().Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"scheduler {address}: cannot connect: {one_line(str(exc))}") from None
    with _then(client.close, f"scheduler {address}: closing the client"):
        yield client


def _check_workers(client: Any) -> None:
    """At least one worker, and every worker has this drift_observer (the tasks run its
    code)."""
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except (TimeoutError, OSError):
        raise InputError(f"the scheduler has no workers (none came within "
                         f"{CONNECT_TIMEOUT_S:g} s)") from None
    try:
        versions = client.run(worker_versions)
    except Exception as exc:
        raise InputError(f"the workers cannot run drift_observer: {one_line(str(exc))}") from None
    other = {w: v["drift_observer"] for w, v in versions.items()
             if v.get("drift_observer") != _own_version()}
    if other:
        w, v = next(iter(other.items()))
        raise InputError(f"worker {w} runs drift_observer {v}, this client {_own_version()}: "
                         "install the same version on every worker")


def _check_out(out: Path, inputs: Sequence[str | os.PathLike[str]], opts: FleetOptions) -> bool:
    """Guard OUT (never an input, inside one or holding one; replaced only with ``force``,
    and only a fleet's OUT); a resumed OUT must have been made with the same row options.
    True if OUT is to be continued (``resume`` of an existing OUT). Writes nothing."""
    if opts.resume and out.exists():
        check_output(out, inputs, force=True, replaceable=_fleet_out)
        try:
            doc = read_json(out / "summary.json", "fleet summary")
        except DriftObserverError as exc:  # one line naming the file (safe_read)
            raise _usage(f"cannot resume: {exc}") from None
        was = doc.get("options") if isinstance(doc, dict) else None
        now = json.loads(json.dumps(opts.row_options()))
        if was != now:
            diff = sorted(k for k in set(now) | set(was or {})
                          if (was or {}).get(k) != now.get(k))
            raise _usage(f"{out} was made with other options ({', '.join(diff)}): resume "
                         "with the same options, or start anew with force")
        return True
    check_output(out, inputs, force=opts.force, replaceable=_fleet_out)
    return False


def _clear_out(out: Path) -> None:
    """Remove a fleet's OUT that ``force`` replaces (checked by :func:`_check_out`)."""
    if out.is_dir() and not out.is_symlink():
        shutil.rmtree(out)
    elif out.exists() or out.is_symlink():
        out.unlink()


def run_fleet(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    options: FleetOptions | None = None,
    client: Any = None,
    *,
    progress: TextIO | None = None,
) -> FleetSummary:
    """Replay every recording of ``inputs`` on Dask into ``out`` (DESIGN §10).

    Args:
        inputs: recordings (bags, ``.mcap``, MDF, CSV) and folders (searched recursively).
        out: the output directory (summary.csv, summary.json, fleet.png, maps/, runs/).
        options: :class:`FleetOptions` (default: replay's defaults, a local cluster).
        client: a ``distributed.Client`` to run on; None starts (and stops) a LocalCluster of
            ``options.workers`` single-threaded processes (default one per core), or connects
            to ``options.scheduler``.
        progress: where progress goes (a bar on a terminal, lines otherwise), or None.

    Nothing is written to ``out`` before the cluster is up and its workers checked.

    Raises:
        CliError: a usage error (exit 2): options, an input that does not exist, no
            recordings found, an OUT to resume made with other options.
        OutputError: OUT is an input, inside one, holds one, or may not be replaced.
        InputError: the workers cannot run drift_observer; the scheduler cannot be reached.
    """
    opts = options or FleetOptions()
    if not inputs:
        raise _usage("no inputs given")
    out_p = Path(out)
    runs_dir = (out_p / "runs").resolve() if opts.keep_outputs else None
    settings = _settings(opts, runs_dir)
    root, recs = discover(inputs)
    if not recs:
        raise _usage("no recordings (bags, .mcap, MDF, CSV) found in "
                     f"{', '.join(map(str, inputs))}")
    resuming = _check_out(out_p, inputs, opts)
    before = read_summary(out_p / "summary.csv") if (
        resuming and (out_p / "summary.csv").exists()) else []
    done = {r["recording"] for r in before}
    carry = opts.drift_map and opts.group_by == "folder"
    todo = [t for t in _tasks(recs, carry) if not {r.name for r in t.recordings} <= done]
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if todo and client is None:
            client = stack.enter_context(_client_for(opts))
        if todo:
            _check_workers(client)
        if not resuming:
            _clear_out(out_p)
        state = _Out(out_p, root, opts, [str(p) for p in inputs])
        state.open()
        complete = False
        try:
            for t in todo:  # a folder is redone as a whole (its map is carried)
                state.drop({r.name for r in t.recordings} & done)
            known = {r.name for r in recs}
            kept = [r for r in state.rows if r["recording"] in known]
            bar = _Progress(progress, len(known), len(kept),
                            sum(1 for r in kept if r["status"] != "ok"))
            tasks_s = _run_tasks(todo, settings, state, bar, client) if todo else 0.0
            bar.close()
            complete = True
        finally:
            state.finish(complete)
    plot = _plot(state, progress) if complete else None
    doc = state.document(complete)
    counts = doc["counts"]
    return FleetSummary(str(out_p), counts["rows"], counts["ok"], counts["failed"],
                        state.resumed, time.perf_counter() - t0, complete, plot, doc, tasks_s)


@contextlib.contextmanager
def _client_for(opts: FleetOptions) -> Iterator[Any]:
    """The client of ``--scheduler``, or of a local cluster started (and stopped) here."""
    if opts.scheduler is not None:
        with _remote_client(opts.scheduler) as client:
            yield client
        return
    with tempfile.TemporaryDirectory(prefix="drift_observer_fleet_") as local:
        n = opts.workers or len(os.sched_getaffinity(0)) or 1
        with _local_client(n, local) as client:
            yield client


def _run_tasks(todo: list[_Task], settings: _Settings, state: _Out, bar: _Progress,
               client: Any) -> float:
    """Submit the tasks, collect the rows as they complete; the seconds that took."""
    d = _distributed()
    t0 = time.perf_counter()
    futures = {}
    run_id = f"{os.getpid()}-{time.time_ns()}"
    for i, task in enumerate(todo):
        fut = client.submit(run_task, task, settings, pure=False, retries=0,
                            key=f"drift-observer-fleet-{run_id}-{i}")
        futures[fut.key] = (fut, task)
    bar.running()

    def cancel_rest() -> None:
        if futures:
            client.cancel([f for f, _ in futures.values()], force=True)

    with _then(cancel_rest, "cancelling the tasks left"):
        for fut in d.as_completed([f for f, _ in futures.values()]):
            _, task = futures.pop(fut.key)
            rows, map_text = _collect(fut, task, d.KilledWorker)
            state.add(rows)
            if map_text is not None:
                state.write_map(task.recordings[0].group, map_text)
            bar.update(rows)
    return time.perf_counter() - t0


def _collect(fut: Any, task: _Task, killed: type[BaseException]) -> tuple[
        list[dict[str, Any]], str | None]:
    """A task's rows; a task that failed as a whole gives a failed row per recording."""
    try:
        result = fut.result()
        return list(result["rows"]), result["map"]
    except killed:
        reason = (f"killed the worker twice ({ALLOWED_FAILURES + 1} worker processes died "
                  "running it)")
    except Exception as exc:
        reason = f"the task failed: {type(exc).__name__}: {exc}"
    return [_failed_row(r, reason) for r in task.recordings], None


def _plot(state: _Out, progress: TextIO | None) -> str | None:
    """fleet.png with the plot extra; None (with a note) without matplotlib or rows."""
    try:
        from .fleet_plot import plot_fleet
    except ImportError:
        return None
    path = state.dir / "fleet.png"
    try:
        made = plot_fleet(state.rows, path)
    except ImportError:
        if progress is not None:
            progress.write("fleet: no fleet.png (matplotlib is not installed: the plot extra)\n")
        return None
    return str(path) if made else None


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer fleet``."""
    p = parser
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="IN... OUT: recordings (bags, .mcap, MDF4/MDF3, CSV) or folders "
                        "searched recursively, then the output directory OUT")
    p.add_argument("--params", metavar="YAML", help="the node's params file (as replay)")
    p.add_argument("--a", type=float, help="override the sensor pole a")
    p.add_argument("--tau", type=float, help="override the sensor delay tau (s)")
    p.add_argument("--noise-ratio", type=float, help="override noise_ratio")
    p.add_argument("--drift-map", action="store_true",
                   help="run the operating-point drift map; with --group-by folder the map is "
                        "carried through each folder's recordings in start-time order and "
                        "written to OUT/maps/<folder>.yaml")
    p.add_argument("--identify", action="store_true",
                   help="identify a and tau per recording (as identify) before the replay")
    p.add_argument("--tune", action="store_true",
                   help="choose noise_ratio per recording (as tune) before the replay")
    add_topic_arguments(p, "ground truth for the metrics, if a recording has it")
    p.add_argument("--speed-topic", default=SPEED_TOPIC, metavar="TOPIC",
                   help="engine speed input, rpm (default %(default)s)")
    p.add_argument("--fuel-topic", default=FUEL_TOPIC, metavar="TOPIC",
                   help="injected fuel mass input, mg/stroke (default %(default)s)")
    p.add_argument("--metrics-skip", type=float, default=0.0, metavar="S",
                   help="leave the first S seconds out of the metrics (default 0)")
    add_recording_arguments(p)
    p.add_argument("--group-by", choices=("folder", "none"), default="folder",
                   help="the group of a recording: its folder (default) or none")
    x = p.add_argument_group("execution (Dask)")
    x.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    x.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786")
    x.add_argument("--resume", action="store_true",
                   help="continue an interrupted OUT: skip the recordings that have a row")
    x.add_argument("--keep-outputs", action="store_true",
                   help="keep each replay's output bag in OUT/runs/<recording>.replay")
    x.add_argument("--json", action="store_true",
                   help="print summary.json's content (one JSON object) on stdout")
    x.add_argument("--force", action="store_true",
                   help="replace OUT if it is a fleet output (never an input)")


def options_from_args(args: argparse.Namespace) -> FleetOptions:
    """:class:`FleetOptions` of the parsed command line."""
    channels = {r.name: getattr(args, f"ch_{r.name}") for r in ROLES
                if getattr(args, f"ch_{r.name}", None) is not None}
    csv_opts = {k: getattr(args, k) for k in ("delimiter", "decimal", "time_column", "encoding")
                if getattr(args, k, None) is not None}
    return FleetOptions(
        params=None if args.params is None else str(args.params), a=args.a, tau=args.tau,
        noise_ratio=args.noise_ratio, drift_map=args.drift_map, identify=args.identify,
        tune=args.tune, model_topic=args.model_topic, sensor_topic=args.sensor_topic,
        truth_topic=args.truth_topic, speed_topic=args.speed_topic, fuel_topic=args.fuel_topic,
        metrics_skip=args.metrics_skip, channels=channels, csv=csv_opts, start=args.start,
        group_by=args.group_by, workers=args.workers, scheduler=args.scheduler,
        resume=args.resume, keep_outputs=args.keep_outputs, force=args.force)


def format_summary(s: FleetSummary) -> str:
    """Human-readable end of a run."""
    lines = [f"fleet: {s.total} recordings, {s.ok} ok, {s.failed} failed"
             + (f" ({s.resumed} from the interrupted run)" if s.resumed else "")
             + f", {s.elapsed_s:.1f} s -> {s.out}/summary.csv, summary.json"
             + (", fleet.png" if s.plot else "")]
    for r in s.document["rows"]:
        if r["status"] != "ok":
            reason = str(r["reason"])
            shown = reason if reason.startswith(str(r["recording"])) else (
                f"{r['recording']}: {reason}")
            lines.append(f"  failed {shown}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``drift-observer fleet``: exit 0 when every row is ok, 1 when any failed, 2 usage."""
    if len(args.paths) < 2:
        raise _usage("give at least one IN and the output directory OUT")
    *inputs, out = args.paths
    opts = options_from_args(args)
    with termination_guard():  # SIGTERM/SIGHUP: the finished rows stay in OUT, exit 143/129
        summary = run_fleet(inputs, out, opts, progress=sys.stderr)
    if args.json:
        print(to_json(summary.document))
    else:
        print(format_summary(summary))
    return summary.exit_code

