"""What ``fleet --resume`` keeps of an interrupted OUT, and how to go on after a stop.

:func:`check_rows` judges every row of the summary it finds against these inputs: a row
stands only if the summary was made from the same input tree (``summary.json``'s ``root``),
names a recording that is there with the same group and format, is whole (``ok`` with the
numbers every ok row has, ``failed`` with a reason) and is the only row of its recording.
Every other row is redone (or, naming a recording that is not in the inputs, dropped), and
:func:`resume_note` says how many and why. (The options are compared before, by
:func:`~drift_observer.tools.fleet_summary.check_out`: other options are refused.)

:func:`resume_command` is the exact command line that continues a stopped run, printed with
the count of done and left recordings by :func:`stop_note`.
"""

from __future__ import annotations

import os
import shlex
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .conversion import ROLES
from .fleet_find import FleetItem
from .fleet_names import text_name
from .fleet_options import FleetOptions

__all__ = ["OK_REQUIRED", "ResumeCheck", "check_rows", "resume_command", "resume_note",
           "stop_note"]

#: Columns every ``ok`` row has a value in (what the worker always writes).
OK_REQUIRED = ("start", "duration_s", "rejected_model", "rejected_sensor", "a", "tau",
               "noise_ratio")


@dataclass(frozen=True)
class ResumeCheck:
    """The rows of a resumed summary: those that stand, those redone (and why), those
    dropped (their recording is not in the inputs)."""

    done: frozenset[str] = frozenset()
    rerun: dict[str, str] = field(default_factory=dict)  # recording -> why
    dropped: tuple[str, ...] = ()


def _row_problem(row: dict[str, Any], rec: FleetItem) -> str | None:
    """Why a row of ``rec`` does not stand (None: it does)."""
    if row["group"] != rec.group or row["format"] != rec.format:
        return "of another group or format"
    if row["status"] == "ok":
        if row["reason"]:
            return "not whole (ok with a reason)"
        missing = [c for c in OK_REQUIRED if row[c] is None]
        return f"not whole (ok without {missing[0]})" if missing else None
    if row["status"] == "failed":
        return None if row["reason"] else "not whole (failed without a reason)"
    return f"not whole (status {str(row['status'])[:20]!r})"


def _same_tree(was: Any, root: Path) -> bool:
    if not isinstance(was, str):
        return False
    return was == str(root) or os.path.realpath(was) == os.path.realpath(root)


def check_rows(rows: list[dict[str, Any]], root_was: Any, root: Path,
               recs: Sequence[FleetItem]) -> ResumeCheck:
    """Judge the rows of a resumed summary (see the module docstring). Rows name their
    recordings as :func:`~.fleet_names.text_name` does."""
    known = {text_name(r.name): r for r in recs}
    counts = Counter(str(r["recording"]) for r in rows)
    dropped = tuple(sorted({n for n in counts if n not in known}))
    rerun: dict[str, str] = {}
    same = _same_tree(root_was, root)
    for row in rows:
        name = str(row["recording"])
        if name not in known:
            continue
        if not same:
            rerun[name] = f"from another input tree ({str(root_was)[:200]})"
        elif counts[name] > 1:
            rerun[name] = "one of several rows of its recording"
        else:
            why = _row_problem(row, known[name])
            if why is not None:
                rerun[name] = why
    done = frozenset(known[n].name for n in counts if n in known and n not in rerun)
    return ResumeCheck(done, rerun, dropped)


def resume_note(check: ResumeCheck) -> str | None:
    """One line: how many rows of the summary are redone or dropped, and why; None if every
    row stands."""
    if not check.rerun and not check.dropped:
        return None
    parts = []
    if check.rerun:
        why = Counter(check.rerun.values())
        reasons = ", ".join(f"{n} {w}" for w, n in sorted(why.items(), key=lambda x: -x[1]))
        parts.append(f"{len(check.rerun)} rows redone ({reasons})")
    if check.dropped:
        parts.append(f"{len(check.dropped)} rows dropped (their recordings are not in the "
                     f"inputs: {', '.join(check.dropped[:3])}"
                     f"{', ...' if len(check.dropped) > 3 else ''})")
    return "fleet: --resume: " + "; ".join(parts)


def _path_arg(p: str | os.PathLike[str]) -> str:
    text = os.fspath(p)
    return f"./{text}" if text.startswith("-") else text


def _option_args(opts: FleetOptions) -> list[str]:
    """The options of ``opts`` that differ from the defaults, as command-line arguments."""
    d = FleetOptions()
    valued = {"params": "--params", "a": "--a", "tau": "--tau", "noise_ratio": "--noise-ratio",
              "model_topic": "--model-topic", "sensor_topic": "--sensor-topic",
              "truth_topic": "--truth-topic", "speed_topic": "--speed-topic",
              "fuel_topic": "--fuel-topic", "metrics_skip": "--metrics-skip",
              "start": "--start", "group_by": "--group-by", "workers": "--workers",
              "scheduler": "--scheduler", "connect_timeout": "--connect-timeout"}
    flags = {"drift_map": "--drift-map", "identify": "--identify", "tune": "--tune",
             "keep_outputs": "--keep-outputs"}
    out: list[str] = []
    for key, flag in valued.items():
        value = getattr(opts, key)
        if value is not None and value != getattr(d, key):
            out.append(f"{flag}={value!r}" if isinstance(value, float) else f"{flag}={value}")
    out += [flag for key, flag in flags.items() if getattr(opts, key)]
    options = {r.name: r.option for r in ROLES}
    out += [f"{options[k]}={v}" for k, v in sorted(opts.channels.items()) if k in options]
    out += [f"--{k.replace('_', '-')}={v}" for k, v in sorted(opts.csv.items())]
    return out


def resume_command(inputs: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
                   opts: FleetOptions) -> str:
    """The command line that continues this run (shell-quoted): the same inputs, OUT and
    options, with ``--resume`` (and without ``--force``)."""
    argv = ["drift-observer", "fleet", *map(_path_arg, inputs), _path_arg(out),
            *_option_args(opts), "--resume"]
    return shlex.join(argv)


def stop_note(total: int, done: int, inputs: Sequence[str | os.PathLike[str]],
              out: str | os.PathLike[str], opts: FleetOptions) -> str:
    """After a stop: the recordings done and left, and the line that goes on."""
    return (f"fleet: stopped: {done} of {total} recordings done, {total - done} left; to go "
            f"on: {resume_command(inputs, out, opts)}")
