"""``drift-observer fleet IN... OUT``: every recording of a department through replay, on Dask.

docs/fleet.md. The client walks the inputs (recordings of every format, folders searched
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
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from ..core.topics import FUEL_TOPIC, SPEED_TOPIC
from ..errors import MissingExtraError, exception_text
from ..io.atomic import Terminated, termination_guard
from .conversion import ROLES, add_recording_arguments
from .fleet_cluster import (
    ALLOWED_FAILURES,
    LOCAL_CONFIG,
    check_workers,
    client_for,
    distributed,
    then,
)
from .fleet_find import FleetItem, discover
from .fleet_manifest import MANIFEST, clear_out, planned_entries
from .fleet_options import (
    DEFAULT_CONNECT_TIMEOUT_S,
    FleetOptions,
    TaskSettings,
    task_settings,
    usage,
)
from .fleet_resume import ResumeCheck, check_rows, resume_note, stop_note
from .fleet_summary import COLUMNS, FleetOut, check_out, failed_row, read_summary
from .fleet_task import FAULT_KILL_ENV, FleetTask, make_tasks, run_task, worker_versions
from .options import add_topic_arguments
from .progress import TaskProgress
from .report import to_json

__all__ = [
    "COLUMNS",
    "FAULT_KILL_ENV",
    "LOCAL_CONFIG",
    "FleetItem",
    "FleetOptions",
    "FleetSummary",
    "add_arguments",
    "discover",
    "read_summary",
    "run",
    "run_fleet",
    "worker_versions",
]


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
    rerun: int = 0  # rows of the resumed summary that did not stand and were redone

    @property
    def exit_code(self) -> int:
        """0 when every row is ok, else 1."""
        return 0 if self.failed == 0 else 1


def run_fleet(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    options: FleetOptions | None = None,
    client: Any = None,
    *,
    progress: TextIO | None = None,
) -> FleetSummary:
    """Replay every recording of ``inputs`` on Dask into ``out`` (docs/fleet.md).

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
    t0 = time.perf_counter()
    out_p = Path(out)
    settings = task_settings(opts, (out_p / "runs").resolve() if opts.keep_outputs else None)
    plan = _plan(inputs, out_p, opts)
    note = resume_note(plan.check)
    if note is not None and progress is not None:
        progress.write(note + "\n")
    with _stop_noted(plan, inputs, out_p, opts, progress), contextlib.ExitStack() as stack:
        if plan.todo and client is None:
            client = stack.enter_context(client_for(opts))
        if plan.todo:
            check_workers(client)
        if not plan.resuming:
            clear_out(out_p)
        state = FleetOut(out_p, plan.root, opts, [str(p) for p in inputs], plan.entries)
        plan.state = state
        state.open()
        complete = False
        try:
            tasks_s = _run_all(plan, settings, state, client, progress)
            complete = True
        finally:
            state.finish(complete)
    plot = _plot(state, progress) if complete else None
    doc = state.document(complete)
    counts = doc["counts"]
    return FleetSummary(str(out_p), counts["rows"], counts["ok"], counts["failed"],
                        state.resumed, time.perf_counter() - t0, complete, plot, doc, tasks_s,
                        len(plan.check.rerun))


@dataclass
class _Plan:
    """What a run does: the inputs' root and recordings, the tasks still to run (a resumed
    OUT's standing rows left out), whether OUT is resumed, what the resume keeps, what OUT
    will hold (the manifest's entries), and OUT while it runs."""

    root: Path
    recs: list[FleetItem]
    todo: list[FleetTask]
    resuming: bool
    check: ResumeCheck
    entries: list[str]
    state: FleetOut | None = None


def _plan(inputs: Sequence[str | os.PathLike[str]], out: Path, opts: FleetOptions) -> _Plan:
    """What the run does (:class:`_Plan`). Writes nothing."""
    if not inputs:
        raise usage("no inputs given")
    root, recs = discover(inputs)
    if not recs:
        raise usage("no recordings (bags, .mcap, MDF, CSV) found in "
                    f"{', '.join(map(str, inputs))}")
    doc = check_out(out, inputs, opts)
    check = ResumeCheck()
    if doc is not None and (out / "summary.csv").exists():
        check = check_rows(read_summary(out / "summary.csv"), doc.get("root"), root, recs)
    carry = opts.drift_map and opts.group_by == "folder"
    todo = [t for t in make_tasks(recs, carry)
            if not {r.name for r in t.recordings} <= check.done]
    entries = planned_entries((r.group for r in recs), (r.name for r in recs), carry,
                              opts.keep_outputs)
    return _Plan(root, recs, todo, doc is not None, check, entries)


@contextlib.contextmanager
def _stop_noted(plan: _Plan, inputs: Sequence[str | os.PathLike[str]], out: Path,
                opts: FleetOptions, progress: TextIO | None) -> Iterator[None]:
    """After Ctrl-C or SIGTERM once OUT is open: the recordings done and left, and the
    exact command line that goes on (docs/fleet.md)."""
    try:
        yield
    except (KeyboardInterrupt, Terminated):
        if progress is not None and plan.state is not None:
            known = {r.name for r in plan.recs}
            done = len({r["recording"] for r in plan.state.rows} & known)
            progress.write(stop_note(len(known), done, inputs, out, opts) + "\n")
        raise


def _run_all(plan: _Plan, settings: TaskSettings, state: FleetOut, client: Any,
             progress: TextIO | None) -> float:
    """Forget the rows of the tasks to redo (and those of recordings not in the inputs), run
    them with progress; the seconds the tasks took."""
    todo, recs = plan.todo, plan.recs
    state.drop(set(plan.check.dropped))
    names = {r["recording"] for r in state.rows}
    for t in todo:  # a folder is redone as a whole (its map is carried)
        state.drop({r.name for r in t.recordings} & names)
    known = {r.name for r in recs}
    kept = [r for r in state.rows if r["recording"] in known]
    bar = TaskProgress(progress, len(known), len(kept),
                       sum(1 for r in kept if r["status"] != "ok"))
    tasks_s = _run_tasks(todo, settings, state, bar, client) if todo else 0.0
    bar.close()
    return tasks_s


def _run_tasks(todo: list[FleetTask], settings: TaskSettings, state: FleetOut,
               bar: TaskProgress, client: Any) -> float:
    """Submit the tasks, collect the rows as they complete; the seconds that took."""
    d = distributed()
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

    with then(cancel_rest, "cancelling the tasks left"):
        for fut in d.as_completed([f for f, _ in futures.values()]):
            _, task = futures.pop(fut.key)
            rows, map_text = _collect(fut, task, d.KilledWorker)
            state.add(rows)
            if map_text is not None:
                state.write_map(task.recordings[0].group, map_text)
            bar.update(rows)
    return time.perf_counter() - t0


def _collect(fut: Any, task: FleetTask, killed: type[BaseException]) -> tuple[
        list[dict[str, Any]], str | None]:
    """A task's rows; a task that failed as a whole gives a failed row per recording."""
    try:
        result = fut.result()
        return list(result["rows"]), result["map"]
    except killed:
        reason = (f"killed the worker twice ({ALLOWED_FAILURES + 1} worker processes died "
                  "running it)")
    except Exception as exc:
        reason = f"the task failed: {exception_text(exc)}"
    return [failed_row(r, reason) for r in task.recordings], None


def _plot(state: FleetOut, progress: TextIO | None) -> str | None:
    """fleet.png with the plot extra; None (with a note) without matplotlib or rows."""
    from .fleet_plot import plot_fleet

    path = state.dir / "fleet.png"
    try:
        made = plot_fleet(state.rows, path)
    except MissingExtraError as exc:
        if progress is not None:
            progress.write(f"fleet: no fleet.png ({exc})\n")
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
                   help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 "
                        "(tcp:// or tls://)")
    x.add_argument("--connect-timeout", type=float, default=DEFAULT_CONNECT_TIMEOUT_S,
                   metavar="S", help="seconds the scheduler has to accept the connection "
                                     "and to say its first words (default %(default)g)")
    x.add_argument("--resume", action="store_true",
                   help="continue an interrupted OUT: skip the recordings whose rows stand "
                        "(rows of other inputs, or not whole, are redone)")
    x.add_argument("--keep-outputs", action="store_true",
                   help="keep each replay's output bag in OUT/runs/<recording>.replay")
    x.add_argument("--json", action="store_true",
                   help="print summary.json's content (one JSON object) on stdout")
    x.add_argument("--force", action="store_true",
                   help="replace OUT if it exists and holds only what fleet wrote (its "
                        f"manifest {MANIFEST}); never an input")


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
        connect_timeout=args.connect_timeout, resume=args.resume,
        keep_outputs=args.keep_outputs, force=args.force)


def format_summary(s: FleetSummary) -> str:
    """Human-readable end of a run."""
    lines = [f"fleet: {s.total} recordings, {s.ok} ok, {s.failed} failed"
             + (f" ({s.resumed} from the interrupted run)" if s.resumed else "")
             + (f" ({s.rerun} of its rows redone)" if s.rerun else "")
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
        raise usage("give at least one IN and the output directory OUT")
    *inputs, out = args.paths
    opts = options_from_args(args)
    with termination_guard():  # SIGTERM/SIGHUP: the finished rows stay in OUT, exit 143/129
        summary = run_fleet(inputs, out, opts, progress=sys.stderr)
    if args.json:
        print(to_json(summary.document))
    else:
        print(format_summary(summary))
    return summary.exit_code

