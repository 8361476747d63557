"""``drift-observer export IN OUT.mf4|OUT.csv``: a bag's Float64 topics for MDF/CSV tools.

Every std_msgs/Float64 topic of the bag IN (e.g. a replay output: ``nox/estimate``,
``nox/estimate_aligned``, ``nox/drift``, ``nox/drift_std``, ``nox/estimate_map``, plus the
inputs) is written, so the bench's own viewers (asammdf GUI, INCA/MDA-style tools) overlay the
results with the original channels:

* ``OUT.mf4``: MDF 4.10, one channel group per topic (each keeps its own time base), the
  channel named as the topic, with its unit and a comment; the bag's start (its first log
  time) is the header's start time (UTC ns) and time stamps are float64 s relative to it
  (exact to the ns for recordings shorter than weeks). A NaN value (an invalid sample) has
  its invalidation bit set.
* ``OUT.csv``: one time column (s since the bag's start, to the ns, the start in a
  ``# start:`` comment) outer-joined over all topics, one column per topic, a units row; a
  cell is empty where the topic has no message at that time (a NaN message is ``nan``).

Units: those the bag records in custom_data (``drift_observer.units``, what ``convert``
writes), else ppm for ``nox/*``, rpm for ``engine/speed``, mg/stroke for ``engine/fuel_mass``.
The bag is read chunk by chunk (memory flat in its length) and OUT is written atomically.
Both outputs read back with ``drift-observer convert`` (channel names default to the topics).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..core.topics import FLOAT64, TOPICS, find_topic, recorded_name, same_topic
from ..errors import CliError
from ..io.bags import Bag, BagChunk, Series, open_bag
from ..io.csv_table import CsvTableWriter
from ..io.mdf import Mdf4Writer
from ..io.outputs import Replaceable, check_output, file_with_suffix
from ..io.safe_read import open_binary, parse_json
from .conversion import UNITS_KEY
from .inputs import add_input_arguments, input_bag

__all__ = ["ExportResult", "add_arguments", "export_bag", "run", "topic_comment", "topic_unit"]

Int64Array = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_FORMATS = (".mf4", ".csv")


def topic_unit(topic: str, recorded: dict[str, str] | None = None) -> str:
    """Unit of ``topic``: the bag's recorded one, else the package's (ppm for ``nox/*``)."""
    if recorded:
        for name in (topic, *(n for n in recorded if same_topic(n, topic))):
            if recorded.get(name):
                return recorded[name]
    known = find_topic(topic)
    if known is not None:
        return known.unit
    return "ppm" if recorded_name(topic).startswith("/nox/") else ""


def topic_comment(topic: str, bag_name: str) -> str:
    """A channel comment: what the topic carries, and where it comes from."""
    known = find_topic(topic)
    what = known.description if known is not None else "std_msgs/Float64 topic"
    return f"{what}; topic {topic} of bag {bag_name}"


@dataclass
class ExportResult:
    """What :func:`export_bag` wrote."""

    input: str
    output: str
    format: str
    start_ns: int
    samples: dict[str, int] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    rows: int = 0  # CSV only
    #: topics not written, and why (another message type, or no messages)
    skipped: dict[str, str] = field(default_factory=dict)
    elapsed_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        """Plain, JSON-serialisable dict."""
        return {"input": self.input, "output": self.output, "format": self.format,
                "start_ns": self.start_ns, "samples": self.samples, "units": self.units,
                "rows": self.rows, "skipped": self.skipped, "elapsed_s": self.elapsed_s}


def _order(topics: list[str]) -> list[str]:
    rank = {recorded_name(t.name): i for i, t in enumerate(TOPICS)}
    return sorted(topics, key=lambda t: (rank.get(recorded_name(t), len(rank)), t))


def _recorded_units(bag: Bag) -> dict[str, str]:
    text = bag.custom_data.get(UNITS_KEY)
    if not text:
        return {}
    with contextlib.suppress(ValueError):
        doc = parse_json(text, f"{bag.path}: custom_data {UNITS_KEY!r}")
        if isinstance(doc, dict):
            return {str(k): str(v) for k, v in doc.items()}
    return {}


#: How an export marks its output: the CSV's first line, the MDF4 header comment.
EXPORT_MARK = "drift_observer export of bag"


def _written_by_export(fmt: str) -> Replaceable:
    """``--force`` replaces only a file this command wrote: a ``.csv`` whose first line is
    the export's comment, an MDF4 file whose header comment (in its first 64 KiB) is."""
    by_suffix = file_with_suffix(fmt)

    def check(path: Path) -> str | None:
        why = by_suffix(path)
        if why is not None or not path.exists():
            return why
        try:
            with open_binary(path, "export output") as f:
                head = f.read(64 * 1024)
        except (OSError, ValueError):
            return "cannot be read"
        mark = EXPORT_MARK.encode()
        ours = head.startswith(b"# " + mark) if fmt == ".csv" else (
            head.startswith(b"MDF ") and mark in head)
        return None if ours else "is not a file that export wrote"

    return check


def export_bag(
    bag_in: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    compression: int = 0,
    chunk_messages: int = 200_000,
) -> ExportResult:
    """Write the Float64 topics of ``bag_in`` to ``out`` (``.mf4`` or ``.csv``); see the module
    docstring. ``compression``: MDF data block compression (0 none, 1 deflate, 2 transposed).

    Raises BagError, RecordingError or CliError with a one-line reason; ``out`` is then left
    as it was.
    """
    t0 = time.perf_counter()
    out_p = Path(out)
    fmt = out_p.suffix.lower()
    if fmt not in _FORMATS:
        raise CliError(f"{out_p}: OUT must end in .mf4 (MDF4) or .csv, not "
                       f"{out_p.suffix or 'no suffix'}")
    check_output(out_p, [bag_in], overwrite, replaceable=_written_by_export(fmt))
    with open_bag(bag_in) as bag:
        topics = _order([t for t in bag.float64_topics() if bag.topics[t].count > 0])
        if not topics:
            raise CliError(f"{bag_in}: the bag has no std_msgs/Float64 messages to export")
        recorded = _recorded_units(bag)
        units = {t: topic_unit(t, recorded) for t in topics}
        res = ExportResult(str(bag_in), str(out_p), "MDF4" if fmt == ".mf4" else "CSV",
                           bag.start_ns, dict.fromkeys(topics, 0), units)
        for name, info in sorted(bag.topics.items()):
            if name in res.samples:
                continue
            kinds = info.msgtype or " and ".join(info.msgtypes)
            res.skipped[name] = (f"{kinds}, not std_msgs/msg/Float64" if info.msgtype != FLOAT64
                                 else "no messages")
        comment = f"{EXPORT_MARK} {Path(bag_in).name}"
        chunks = bag.chunks(topics, min_messages=chunk_messages)
        if fmt == ".mf4":
            with Mdf4Writer(out_p, bag.start_ns, comment=comment, compression=compression,
                            overwrite=overwrite) as mw:
                for chunk in chunks:
                    for t in topics:
                        s = chunk.series[t]
                        mw.write(t, s.t_ns, s.values, units[t], topic_comment(t, bag.path.name))
                        res.samples[t] += int(s.t_ns.size)
        else:
            with CsvTableWriter(out_p, topics, [units[t] for t in topics], bag.start_ns,
                                overwrite=overwrite, comment=comment) as cw:
                for rows_t, cols in _joined(chunks, topics):
                    cw.write_rows(rows_t, cols)
                    res.rows += int(rows_t.size)
                    for t, (_, present) in zip(topics, cols):
                        res.samples[t] += int(np.count_nonzero(present))
    res.elapsed_s = time.perf_counter() - t0
    return res


def _joined(
    chunks: Iterator[BagChunk], topics: list[str]
) -> Iterator[tuple[Int64Array, list[tuple[FloatArray, BoolArray]]]]:
    """Outer join of the topics' messages on their log times, chunk by chunk.

    Messages stamped at or after a chunk's watermark wait for the next chunk (a later one may
    hold messages at the same time). Several messages of one topic at one time take a row
    each (``k``-th message at time t -> the ``k``-th row at t).
    """
    carry = {t: Series(np.empty(0, np.int64), np.empty(0)) for t in topics}
    for chunk in chunks:
        series, w = chunk.series, chunk.watermark_ns
        ready: dict[str, Series] = {}
        for t in topics:
            c, s = carry[t], series[t]
            tt = np.concatenate((c.t_ns, s.t_ns)) if c.t_ns.size else s.t_ns
            vv = np.concatenate((c.values, s.values)) if c.t_ns.size else s.values
            cut = tt.size if w is None else int(np.searchsorted(tt, w, side="left"))
            ready[t] = Series(tt[:cut], vv[:cut])
            carry[t] = Series(tt[cut:], vv[cut:])
        if any(s.t_ns.size for s in ready.values()):
            yield _join(ready, topics)
    if any(s.t_ns.size for s in carry.values()):
        yield _join(carry, topics)


def _join(
    series: dict[str, Series], topics: list[str]
) -> tuple[Int64Array, list[tuple[FloatArray, BoolArray]]]:
    times = np.unique(np.concatenate([series[t].t_ns for t in topics]))
    per_time = np.zeros(times.size, dtype=np.int64)  # rows needed at each time
    where: dict[str, tuple[Int64Array, Int64Array]] = {}
    for t in topics:
        ts = series[t].t_ns
        idx = np.searchsorted(times, ts)
        occ = np.arange(ts.size, dtype=np.int64) - np.searchsorted(ts, ts, side="left")
        where[t] = (idx, occ)
        if ts.size:
            np.maximum.at(per_time, idx, occ + 1)
    first_row = np.concatenate(([0], np.cumsum(per_time)[:-1])).astype(np.int64)
    n = int(per_time.sum())
    rows_t = np.repeat(times, per_time)
    cols: list[tuple[FloatArray, BoolArray]] = []
    for t in topics:
        idx, occ = where[t]
        values = np.full(n, np.nan)
        present = np.zeros(n, dtype=bool)
        rows = first_row[idx] + occ
        values[rows] = series[t].values
        present[rows] = True
        cols.append((values, present))
    return rows_t, cols


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer export``."""
    p = parser
    p.add_argument("input", type=Path, metavar="IN",
                   help="bag (directory or .mcap), or an MDF4/MDF3 or CSV recording")
    p.add_argument("output", type=Path, metavar="OUT", help="OUT.mf4 (MDF4) or OUT.csv")
    p.add_argument("--compression", type=int, choices=(0, 1, 2), default=0,
                   help="MDF4 data blocks: 0 none (default), 1 deflate, 2 transposed deflate")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--force", action="store_true",
                   help="replace OUT if it exists and is a file export wrote; never an input")
    add_input_arguments(p)


def format_result(res: ExportResult) -> str:
    """Human-readable summary of an export."""
    lines = [f"exported {res.input} -> {res.output} ({res.format}) in {res.elapsed_s:.2f} s"
             + (f", {res.rows} rows" if res.format == "CSV" else "")]
    for t, n in res.samples.items():
        lines.append(f"  {t:<22} [{res.units[t] or '-'}] {n} samples")
    for t, why in res.skipped.items():
        lines.append(f"  not exported: {t} ({why})")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``drift-observer export``."""
    fmt = Path(args.output).suffix.lower()
    if fmt in _FORMATS:  # before a recording is converted (export_bag checks the rest)
        check_output(args.output, [args.input], args.force, replaceable=file_with_suffix(fmt))
    with input_bag(args, "export") as bag:
        res = export_bag(bag, args.output, overwrite=args.force,
                         compression=args.compression)
    res.input = str(args.input)
    print(json.dumps(res.as_dict()) if args.json else format_result(res))
    return 0
