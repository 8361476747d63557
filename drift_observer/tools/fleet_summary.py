"""``fleet``'s OUT: the rows of ``summary.csv`` (:data:`COLUMNS`, an empty and a failed row),
``summary.csv`` appended and flushed as rows come and read back on ``--resume``,
``summary.json`` (rows, options, versions), the carried maps, and the guard of OUT (never an
input; replaced only with ``force``, and only what its manifest lists: .fleet_manifest).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import platform
import time
from collections.abc import Iterable, Sequence
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Any, TextIO

from ..errors import DriftObserverError
from ..io.atomic import atomic_file
from ..io.outputs import check_output
from ..io.recording import one_line
from ..io.safe_read import describe, read_bytes, read_json
from .fleet_find import FleetItem
from .fleet_manifest import fleet_out, write_manifest
from .fleet_names import map_name, text_name
from .fleet_options import FleetOptions, usage
from .report import to_json

__all__ = [
    "COLUMNS",
    "MAX_SUMMARY_BYTES",
    "FleetOut",
    "check_out",
    "empty_row",
    "failed_row",
    "own_version",
    "read_summary",
]

#: The columns of ``summary.csv`` (and the keys of each row of ``summary.json``), docs/fleet.md.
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


def own_version() -> str:
    """This drift_observer's version (the installed distribution's)."""
    try:
        return package_version("drift_observer")
    except PackageNotFoundError:
        return "unknown"


def empty_row(rec: FleetItem) -> dict[str, Any]:
    """A row of ``rec`` with no values yet."""
    row: dict[str, Any] = dict.fromkeys(COLUMNS)
    row.update(recording=rec.name, group=rec.group, format=rec.format, reason="")
    return row


def failed_row(rec: FleetItem, reason: str) -> dict[str, Any]:
    """A failed row of ``rec``: its reason on one line, naming the recording (not its path)."""
    row = empty_row(rec)
    text = one_line(reason).replace(rec.path, rec.name)
    row.update(status="failed", reason=text)
    return row



def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return text_name(str(value))


def _parse(column: str, text: str) -> Any:
    if text == "":
        return "" if column == "reason" else None
    if column in _INT_COLUMNS:
        return int(text)
    if column in _FLOAT_COLUMNS:
        return float(text)
    return text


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
        raise usage(str(exc)) from None
    if raw and not raw.endswith(b"\r\n"):
        raw = raw[: raw.rfind(b"\r\n") + 2] if b"\r\n" in raw else b""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise usage(f"{where}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset "
                     f"{exc.start})") from None
    # strict: after the torn line is cut off every row is whole, so a quote left open or a
    # row of other length is a damaged file (refused, not silently redone)
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = next(reader, None)
        if header is None:
            return []
        if tuple(header) != COLUMNS:
            raise usage(f"{where}: not a fleet summary (other columns)")
        rows = []
        for r in reader:
            if len(r) != len(COLUMNS):
                raise usage(f"{where}:{reader.line_num}: {len(r)} fields, a fleet summary "
                             f"row has {len(COLUMNS)}")
            rows.append({c: _parse(c, v) for c, v in zip(COLUMNS, r)})
    except (csv.Error, ValueError, OverflowError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise usage(f"{where}:{reader.line_num}: not a fleet summary row: {reason}") from None
    return rows


class FleetOut:
    """OUT while the run goes on: rows appended and flushed, summary.json kept current."""

    def __init__(self, out: Path, root: Path, opts: FleetOptions, inputs: list[str],
                 entries: Sequence[str] = ()) -> None:
        self.dir = out
        self.entries = list(entries)  # what the run may write (the manifest, written first)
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
        self.dir.mkdir(parents=True, exist_ok=True)
        write_manifest(self.dir, self.entries)  # before anything else is written
        existing = self.csv_path.exists()
        if existing:
            self.rows = read_summary(self.csv_path)
            self.resumed = len(self.rows)
            self._rewrite_csv(self.rows)  # drops a torn last line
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
        path = self.dir / "maps" / map_name(group)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp:
            tmp.write_text(text)

    def document(self, complete: bool) -> dict[str, Any]:
        import numpy

        versions = {"drift_observer": own_version(), "python": platform.python_version(),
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


def check_out(out: Path, inputs: Sequence[str | os.PathLike[str]],
              opts: FleetOptions) -> dict[str, Any] | None:
    """Guard OUT (never an input, inside one or holding one; replaced only with ``force``,
    and only what fleet wrote: :func:`~drift_observer.tools.fleet_manifest.fleet_out`); a
    resumed OUT must have been made with the same row options. The interrupted run's
    ``summary.json`` (a mapping) if OUT is to be continued (``resume`` of an existing OUT),
    else None. Writes nothing."""
    if opts.resume and out.exists():  # nothing is removed: only never an input
        check_output(out, inputs, force=True, replaceable=_resumable)
        where = describe(out / "summary.json", "fleet summary")
        try:
            doc = read_json(out / "summary.json", "fleet summary")
        except DriftObserverError as exc:  # one line naming the file (safe_read)
            raise usage(f"cannot resume: {exc}") from None
        if not isinstance(doc, dict):
            raise usage(f"cannot resume: {where}: {_kind_of(doc)}, not a mapping (not a "
                        "fleet summary)")
        was = doc.get("options")
        if not isinstance(was, dict):
            what = "no options" if was is None else f"options {_kind_of(was)}, not a mapping"
            raise usage(f"cannot resume: {where}: {what} (not a fleet summary)")
        now = json.loads(json.dumps(opts.row_options()))
        if was != now:
            diff = sorted(k for k in set(now) | set(was) if was.get(k) != now.get(k))
            raise usage(f"{out} was made with other options ({', '.join(diff)}): resume "
                         "with the same options, or start anew with --force")
        return doc
    check_output(out, inputs, force=opts.force, replaceable=fleet_out)
    return None


def _resumable(path: Path) -> str | None:
    return None if path.is_dir() else "is not a fleet output directory"


def _kind_of(value: Any) -> str:
    """What a JSON value is, for a message."""
    names = {list: "a list", str: "a string", bool: "a boolean", int: "a number",
             float: "a number"}
    return names.get(type(value), type(value).__name__)
