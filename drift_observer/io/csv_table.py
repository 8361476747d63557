"""CSV recordings as bench software exports them, read and written.

Reading (:class:`CsvRecording`) detects the dialect from the file and takes overrides
(:class:`CsvOptions`):

* **Comment lines** (first non-blank character ``#``) and blank lines are skipped anywhere. A
  comment ``# start: <ISO 8601>`` gives the absolute start of relative times (what
  :class:`CsvTableWriter` writes).
* **Header**: the first line that is not a comment. A header cell ``Name [unit]`` is channel
  ``Name`` with unit ``unit``.
* **Delimiter**: ``;``, tab or ``,``, the first that splits the header into more than one
  field and every sampled data line into as many; else the one giving the most header fields.
* **Units row**: the line right after the header, if it has a non-empty cell and none of its
  cells is a number or a time stamp (``s;ppm;[rpm]``: brackets are stripped). It beats the
  header's ``[unit]``.
* **Decimal separator**: ``.``, or ``,`` when the delimiter is not ``,`` and the sampled cells
  written with a decimal comma outnumber those with a decimal point.
* **Time column**: the one named ``--time-column`` (name, or header text), else the first whose
  name is a time name (``time``, ``t``, ``Time [s]``, ``Zeit``, ``timestamp``, ``datetime`` ...),
  else the first column. Its first cell decides its kind: a number is seconds relative to the
  start (a ``[ms]``/``[us]``/``[ns]``/``[min]``/``[h]`` unit scales it), else an ISO 8601 time
  stamp (``2024-03-01T12:00:00.123456789+01:00``; no zone means UTC), absolute, and the first
  one is the start.

Cells: an empty cell is no sample of that channel at that row (outer-joined exports leave the
channels that were not sampled empty); a cell that is not a number (``nan``, ``---``,
``ERR``) is an invalid sample, NaN. A row with fewer fields than the header, or more non-empty
ones, is an error naming its line, and so is a line longer than :data:`MAX_LINE_CHARS` (1 MiB;
at most that much of it is read) or a cell past ``csv.field_size_limit()`` (128 KiB). The table
is parsed once when opened (8 bytes per cell).

Writing (:class:`CsvTableWriter`): ``,`` delimiter, ``.`` decimal, header ``time,<names>``, a
units row, ``# start:`` comment, time in s since the start with exactly 9 decimals' worth of ns
(exact), values in shortest round-trip form, empty cells where a channel has no sample.
"""

from __future__ import annotations

import calendar
import contextlib
import csv
import decimal
import io
import os
import re
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from .atomic import atomic_file
from .recording import (
    NS_PER_S,
    ChannelInfo,
    Recording,
    RecordingError,
    Samples,
    check_recording_file,
    check_time_ns,
    one_line,
    open_recording_file,
)

__all__ = [
    "CSV_SUFFIXES",
    "MAX_LINE_CHARS",
    "CsvOptions",
    "CsvRecording",
    "CsvTableWriter",
    "format_iso_ns",
    "is_csv_path",
    "open_csv",
    "parse_iso_ns",
    "parse_start",
]

#: File name suffixes read as CSV (case-insensitive).
CSV_SUFFIXES = (".csv", ".tsv", ".txt")
#: Rows per :class:`Samples` run of :meth:`CsvRecording.streams`.
CHUNK_ROWS = 200_000
_SNIFF_LINES = 50
#: Longest line read (characters, end of line included): 1 MiB, some 40 000 channels of
#: 25 characters. A longer line is refused with one line naming the file and the line
#: number, after reading at most this much of it (a cell is capped lower, at
#: ``csv.field_size_limit()``, 128 KiB).
MAX_LINE_CHARS = 1024 * 1024
#: Cells parsed as text before they are converted to arrays (bounds the memory of a wide
#: table's block of rows: Python strings take ~50 bytes a cell, the arrays 9).
CHUNK_CELLS = 2_000_000
_DELIMITERS = (";", "\t", ",")
_TIME_NAME = re.compile(
    r"^(t|time|zeit|timestamp|time[ _]?stamp|date[ _/]?time|abs[ _]?time|time[ _]?s|t[ _]?s"
    r"|seconds|sec|time[ _]?\[?s\]?)$",
    re.IGNORECASE,
)
_HEADER_UNIT = re.compile(r"^(.*?)\s*[\[(]([^\[\]()]*)[\])]\s*$")
_TIME_SCALE = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6,
               "ns": 1e-9, "min": 60.0, "h": 3600.0}
_COMMA_NUM = re.compile(r"^\s*[+-]?\d*,\d+([eE][+-]?\d+)?\s*$")
_DOT_NUM = re.compile(r"^\s*[+-]?\d*\.\d+([eE][+-]?\d+)?\s*$")
_ISO = re.compile(
    r"^\s*(\d{4})-(\d{2})-(\d{2})(?:[T ](\d{2}):(\d{2})(?::(\d{2})(?:[.,](\d+))?)?)?"
    r"\s*(Z|[+-]\d{2}(?::?\d{2})?)?\s*$",
    re.IGNORECASE,
)
_EPOCH = datetime(1970, 1, 1)
_START_COMMENT = re.compile(r"^#\s*start(?:[ _]?time)?\s*[:=]\s*(\S.*?)\s*$", re.IGNORECASE)

FloatArray = npt.NDArray[np.float64]
Int64Array = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def is_csv_path(path: str | os.PathLike[str]) -> bool:
    """True if the file name says CSV (``.csv``, ``.tsv``, ``.txt``)."""
    return Path(path).suffix.lower() in CSV_SUFFIXES


# ----------------------------------------------------------------------------- times


def parse_iso_ns(text: str) -> int | None:
    """ns since the epoch of an ISO 8601 date/time (``T`` or space; fraction to the ns;
    ``Z``/``+hh:mm``/``+hhmm``/``+hh``; no zone = UTC), or None if it is not one."""
    m = _ISO.match(text)
    if m is None:
        return None
    y, mo, d, hh, mm, ss, frac, zone = m.groups()
    try:
        datetime(int(y), int(mo), int(d), int(hh or 0), int(mm or 0), int(ss or 0))
    except ValueError:
        return None
    secs = calendar.timegm((int(y), int(mo), int(d), int(hh or 0), int(mm or 0), int(ss or 0)))
    if zone and zone.upper() != "Z":
        sign = -1 if zone[0] == "-" else 1
        digits = zone[1:].replace(":", "")
        offset = int(digits[:2]) * 3600 + (int(digits[2:4]) * 60 if len(digits) > 2 else 0)
        secs -= sign * offset
    ns = int((frac or "0")[:9].ljust(9, "0"))
    return secs * NS_PER_S + ns


def parse_start(text: str) -> int:
    """``--start``: an ISO 8601 time (no zone = UTC) or seconds since the epoch, as ns.

    Raises ValueError (one line) otherwise.
    """
    ns = parse_iso_ns(text)
    if ns is not None:
        return check_time_ns(ns, f"--start {text!r}")
    try:
        secs = decimal.Decimal(text.strip())  # exact: a float would round epoch ns
    except decimal.InvalidOperation:
        secs = decimal.Decimal("nan")
    if not secs.is_finite():
        raise ValueError(
            f"--start {text!r}: not an ISO 8601 time (2024-03-01T12:00:00Z) nor epoch seconds"
        )
    ns = int((secs * NS_PER_S).to_integral_value(decimal.ROUND_HALF_EVEN))
    return check_time_ns(ns, f"--start {text!r}")


def format_iso_ns(t_ns: int) -> str:
    """``YYYY-MM-DDTHH:MM:SS.fffffffffZ`` (UTC, to the ns) of ns since the epoch."""
    secs, ns = divmod(int(t_ns), NS_PER_S)
    dt = _EPOCH + timedelta(seconds=secs)
    return f"{dt:%Y-%m-%dT%H:%M:%S}.{ns:09d}Z"


# ----------------------------------------------------------------------------- reading


def _rows_or_where(path: Path, reader: Any, numbers: list[int], skipped: int
                   ) -> Iterator[list[str]]:
    """The rows of csv's ``reader``; its errors (a cell past ``csv.field_size_limit()``, a NUL
    byte) as a :class:`RecordingError` naming the file's line (``numbers``: the file line of
    each line given to the reader, ``skipped`` of them taken before it started)."""
    try:
        yield from reader
    except csv.Error as exc:
        k = min(skipped + reader.line_num, len(numbers)) - 1
        where = f"{path}:{numbers[k]}" if k >= 0 else str(path)
        raise RecordingError(f"{where}: not a readable CSV line: {one_line(str(exc))}"
                             ) from None


@dataclass(frozen=True)
class CsvOptions:
    """Overrides of the detected dialect (None: detect).

    ``delimiter``: ``,`` ``;`` ``\\t`` (or ``tab``); ``decimal``: ``.`` or ``,``;
    ``time_column``: its name or header text; ``encoding``: the file's text encoding
    (default UTF-8, falling back to Latin-1/cp1252).
    """

    delimiter: str | None = None
    decimal: str | None = None
    time_column: str | None = None
    encoding: str | None = None

    def __post_init__(self) -> None:
        if self.delimiter is not None:
            d = {"tab": "\t", "\\t": "\t", "semicolon": ";", "comma": ","}.get(
                self.delimiter.lower(), self.delimiter
            )
            if len(d) != 1:
                raise ValueError(f"--delimiter {self.delimiter!r}: give one character (or tab)")
            object.__setattr__(self, "delimiter", d)
        if self.decimal is not None and self.decimal not in (".", ","):
            raise ValueError(f"--decimal {self.decimal!r}: give '.' or ','")


@dataclass
class _Column:
    info: ChannelInfo
    values: list[FloatArray] = field(default_factory=list)
    present: list[BoolArray] = field(default_factory=list)


def _is_number(cell: str) -> bool:
    s = cell.strip()
    if not s:
        return False
    try:
        float(s.replace(",", ".", 1) if s.count(",") == 1 and "." not in s else s)
    except ValueError:
        return False
    return True


def _split_unit(header: str) -> tuple[str, str]:
    m = _HEADER_UNIT.match(header.strip())
    if m and m.group(1):
        return m.group(1).strip(), m.group(2).strip()
    return header.strip(), ""


def _clean_unit(cell: str) -> str:
    u = cell.strip()
    if len(u) >= 2 and u[0] in "[(" and u[-1] in "])":
        u = u[1:-1].strip()
    return "" if u == "-" else u


def _float_cells(cells: Sequence[str], decimal: str) -> tuple[FloatArray, BoolArray]:
    """Values and presence of one column's cells: empty -> absent, non-numeric -> NaN."""
    if decimal == ",":
        cells = [c.replace(",", ".") for c in cells]
    try:
        vals: FloatArray = np.array(cells, dtype=np.float64)
        return vals, np.ones(vals.size, dtype=bool)
    except ValueError:
        pass
    out = np.empty(len(cells), dtype=np.float64)
    present = np.ones(len(cells), dtype=bool)
    for i, c in enumerate(cells):
        s = c.strip()
        if not s:
            present[i] = False
            out[i] = np.nan
            continue
        try:
            out[i] = float(s)
        except ValueError:
            out[i] = np.nan
    return out, present


class CsvRecording(Recording):
    """A CSV file opened for reading (see the module docstring).

    Attributes:
        delimiter, decimal: the dialect used.
        time_column: header text of the time column; ``time_unit`` its unit.
        units_row: True if the file has a units row.
        absolute_time: True for an ISO time stamp column (absolute), False for seconds.
        rows: number of data rows.
        notes: remarks a converter should pass on.

    Raises:
        RecordingError: unreadable file, ragged rows, bad time cells, no channels.
        ChannelSelectionError: ``--time-column`` names no column.
    """

    def __init__(self, path: str | os.PathLike[str], options: CsvOptions | None = None) -> None:
        opts = options or CsvOptions()
        p = Path(path)
        check_recording_file(p)  # a regular file (a FIFO named .csv is said so, not read)
        encodings = [opts.encoding] if opts.encoding else ["utf-8-sig", "cp1252"]
        for enc in encodings:
            self.notes: list[str] = []
            self.encoding = enc
            try:
                with io.TextIOWrapper(open_recording_file(p), encoding=enc,
                                      newline="") as f:
                    start, channels = self._parse(p, f, opts)
                break
            except UnicodeDecodeError:
                if enc == encodings[-1]:
                    raise RecordingError(
                        f"{p}: cannot decode the file as {' or '.join(encodings)} text"
                        + ("" if opts.encoding else " (is it a CSV file?)")
                    ) from None
            except LookupError:
                raise ValueError(f"--encoding {opts.encoding!r}: unknown encoding") from None
            except OSError as exc:
                raise RecordingError(f"{p}: cannot read: {exc.strerror or exc}") from None
            except csv.Error as exc:  # a cell past csv.field_size_limit(), a NUL byte, ...
                raise RecordingError(f"{p}: not a readable CSV file: {one_line(str(exc))}"
                                     ) from None
            except (OverflowError, MemoryError, RecursionError) as exc:
                why = "too large to read" if isinstance(exc, MemoryError) else one_line(
                    str(exc) or type(exc).__name__)
                raise RecordingError(f"{p}: not a readable CSV file: {why}") from None
        super().__init__(p, "CSV", start, channels)

    # ------------------------------------------------------------- parsing

    def _lines(self, path: Path, f: IO[str], numbers: list[int],
               start: list[int | None]) -> Iterator[str]:
        no = 0
        while True:
            # never more than MAX_LINE_CHARS (+1) characters in memory for one line, so a
            # file without newlines is refused after 1 MiB, not read whole
            line = f.readline(MAX_LINE_CHARS + 1)
            if not line:
                return
            no += 1
            if len(line) > MAX_LINE_CHARS:
                raise RecordingError(
                    f"{path}:{no}: a line longer than {MAX_LINE_CHARS} characters (the most a "
                    "CSV line may have; not read further)")
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                m = _START_COMMENT.match(s)
                if m and start[0] is None:
                    start[0] = parse_iso_ns(m.group(1))
                continue
            numbers.append(no)
            yield line

    def _parse(
        self, path: Path, f: IO[str], opts: CsvOptions
    ) -> tuple[int | None, list[ChannelInfo]]:
        """Read the whole table (header, units row, dialect, time column, every column's
        values); returns the absolute start (ns, or None) and the channels."""
        numbers: list[int] = []
        start_comment: list[int | None] = [None]
        lines = self._lines(path, f, numbers, start_comment)
        head: list[str] = []
        for line in lines:
            head.append(line)
            if len(head) >= _SNIFF_LINES:
                break
        if not head:
            raise RecordingError(f"{path}: no header line (the file is empty or all comments)")
        delim = opts.delimiter or self._sniff_delimiter(head)
        self.delimiter = delim
        sample = list(_rows_or_where(path, csv.reader(head, delimiter=delim), numbers, 0))
        names, units, first_data, tcol = self._layout(path, sample, numbers, opts)
        infos: list[ChannelInfo] = []
        for i, name in enumerate(names):
            if i != tcol:
                infos.append(ChannelInfo(name or f"column {i + 1}", units[i], "", 0, i, i + 1))
        cols = {c.index: _Column(c) for c in infos}
        reader = csv.reader(_chain(head[first_data:], lines), delimiter=delim)
        times, absolute = self._read_rows(path, reader, numbers, first_data, len(names), tcol,
                                          cols)
        self._store(times, absolute, cols)
        if self.absolute_time:
            return (int(self._time[0]) if self.rows else None), infos
        return start_comment[0], infos

    def _layout(self, path: Path, sample: list[list[str]], numbers: list[int],
                opts: CsvOptions) -> tuple[list[str], list[str], int, int]:
        """The columns' names and units (of the header, or of a units row), the sample's
        first data row and the time column; sets the dialect attributes (units row,
        decimal separator, time column and its unit)."""
        header = sample[0]
        width = len(header)
        while width and not header[width - 1].strip():  # trailing delimiters (linear)
            width -= 1
        header = header[:width]
        if width < 2:
            raise RecordingError(
                f"{path}:{numbers[0]}: the header has {width} column(s); a recording needs a "
                "time column and at least one channel (give --delimiter if it is not ; , or tab)"
            )
        names_units = [_split_unit(h) for h in header]
        self.units_row = len(sample) > 1 and self._is_units_row(sample[1][:width])
        units = [u for _, u in names_units]
        if self.units_row:
            row = sample[1] + [""] * (width - len(sample[1]))
            units = [_clean_unit(c) or u for c, u in zip(row[:width], units)]
        first_data = 2 if self.units_row else 1
        tcol = self._time_column(path, header, names_units, opts)
        data_sample = [r[:width] for r in sample[first_data:]]
        self.decimal = opts.decimal or self._sniff_decimal(data_sample)
        self.time_column = header[tcol].strip()
        self.time_unit = units[tcol]
        return [n for n, _ in names_units], units, first_data, tcol

    def _read_rows(self, path: Path, reader: Any, numbers: list[int], skipped: int,
                   width: int, tcol: int, cols: dict[int, _Column]
                   ) -> tuple[list[Any], bool | None]:
        """Every data row of ``reader`` (csv's, ``skipped`` lines after the first) into
        ``cols``, block by block; returns the time blocks and whether times are absolute."""
        times: list[Any] = []
        absolute: bool | None = None
        row_lines: list[int] = []
        block: list[list[str]] = []
        for row in _rows_or_where(path, reader, numbers, skipped):
            line_no = numbers[skipped + reader.line_num - 1]
            n = len(row)
            if n != width:
                if n < width or any(c.strip() for c in row[width:]):
                    raise RecordingError(
                        f"{path}:{line_no}: {n} fields, the header has {width} (ragged row; "
                        f"delimiter {self.delimiter!r})"
                    )
                row = row[:width]
            block.append(row)
            row_lines.append(line_no)
            if len(block) >= CHUNK_ROWS or len(block) * width >= CHUNK_CELLS:
                absolute = self._take(path, block, row_lines, tcol, cols, times, absolute)
                block, row_lines = [], []
        if block:
            absolute = self._take(path, block, row_lines, tcol, cols, times, absolute)
        return times, absolute

    def _store(self, times: list[Any], absolute: bool | None, cols: dict[int, _Column]) -> None:
        """The time column and every channel's values and presence, as whole arrays."""
        self.absolute_time = bool(absolute)
        self._time: Any = (
            np.concatenate(times) if times
            else np.empty(0, np.int64 if absolute else np.float64)
        )
        self.rows = int(self._time.size)
        self._cols = {
            i: (np.concatenate(c.values) if c.values else np.empty(0),
                np.concatenate(c.present) if c.present else np.empty(0, bool))
            for i, c in cols.items()
        }

    @staticmethod
    def _sniff_delimiter(head: list[str]) -> str:
        best, best_n = ",", 0
        for d in _DELIMITERS:
            try:
                rows = list(csv.reader(head, delimiter=d))
            except csv.Error:  # e.g. a wide line is one field past the limit under this one
                continue
            n = len(rows[0])
            while n > 1 and not rows[0][n - 1].strip():
                n -= 1
            if n > 1 and all(len(r) == n or (len(r) > n and not any(c.strip() for c in r[n:]))
                             for r in rows[1:]):
                return d
            if n > best_n:
                best, best_n = d, n
        return best

    @staticmethod
    def _is_units_row(row: list[str]) -> bool:
        cells = [c for c in row if c.strip()]
        return bool(cells) and not any(
            _is_number(c) or parse_iso_ns(c) is not None for c in cells
        )

    @staticmethod
    def _sniff_decimal(rows: list[list[str]]) -> str:
        comma = dot = 0
        for r in rows:
            for c in r:
                if _COMMA_NUM.match(c):
                    comma += 1
                elif _DOT_NUM.match(c):
                    dot += 1
        return "," if comma > dot else "."

    def _time_column(
        self,
        path: Path,
        header: list[str],
        names_units: list[tuple[str, str]],
        opts: CsvOptions,
    ) -> int:
        if opts.time_column is not None:
            want = opts.time_column.strip()
            for i, h in enumerate(header):
                if h.strip() == want:
                    return i
            for i, (name, _) in enumerate(names_units):
                if name == want:
                    return i
            shown = ", ".join(one_line(h.strip()) for h in header[:8])
            raise RecordingError(f"{path}: --time-column {want!r}: no such column ({shown})")
        for i, (name, _) in enumerate(names_units):
            if _TIME_NAME.match(name) or _TIME_NAME.match(header[i].strip()):
                return i
        return 0

    def _take(
        self,
        path: Path,
        block: list[list[str]],
        lines: list[int],
        tcol: int,
        cols: dict[int, _Column],
        times: list[Any],
        absolute: bool | None,
    ) -> bool:
        columns = list(zip(*block))
        tcells = columns[tcol]
        if absolute is None:
            first = tcells[0].strip()
            if not first:
                raise RecordingError(f"{path}:{lines[0]}: empty time cell")
            absolute = not _is_number(first) and parse_iso_ns(first) is not None
            if not absolute and not _is_number(first):
                raise RecordingError(
                    f"{path}:{lines[0]}: time {one_line(first)!r} in column "
                    f"{self.time_column!r} is neither seconds nor an ISO 8601 time stamp"
                )
        if absolute:
            t_ns = np.empty(len(tcells), dtype=np.int64)
            for k, cell in enumerate(tcells):
                ns = parse_iso_ns(cell)
                if ns is None:
                    raise RecordingError(
                        f"{path}:{lines[k]}: time {one_line(cell.strip())!r} in column "
                        f"{self.time_column!r} is not an ISO 8601 time stamp"
                    )
                t_ns[k] = check_time_ns(ns, f"{path}:{lines[k]}: column {self.time_column!r}")
            times.append(t_ns)
        else:
            t, ok = _float_cells(tcells, self.decimal)
            bad = ~ok | ~np.isfinite(t)
            if bad.any():
                k = int(np.argmax(bad))
                raise RecordingError(
                    f"{path}:{lines[k]}: time {one_line(tcells[k].strip())!r} in column "
                    f"{self.time_column!r} is not a number of seconds"
                )
            scale = _TIME_SCALE.get(self.time_unit.lower().replace("[", "").replace("]", ""))
            if scale is None:
                if self.time_unit and "unit" not in " ".join(self.notes):
                    self.notes.append(
                        f"time column {self.time_column!r} has unit {self.time_unit!r}; "
                        "read as seconds"
                    )
                scale = 1.0
            times.append(t * scale if scale != 1.0 else t)
        for i, col in cols.items():
            v, present = _float_cells(columns[i], self.decimal)
            col.values.append(v)
            col.present.append(present)
        return absolute

    # ------------------------------------------------------------- samples

    def streams(
        self, channels: Sequence[ChannelInfo]
    ) -> list[Iterator[dict[ChannelInfo, Samples]]]:
        """One iterator (the file's one time base): runs of :data:`CHUNK_ROWS` rows; a
        channel's run holds the rows where its cell is not empty."""
        chans = list(dict.fromkeys(channels))
        return [self._stream(chans)] if chans else []

    def _stream(self, chans: list[ChannelInfo]) -> Iterator[dict[ChannelInfo, Samples]]:
        for lo in range(0, max(self.rows, 1), CHUNK_ROWS):
            hi = min(self.rows, lo + CHUNK_ROWS)
            t = self._time[lo:hi]
            item: dict[ChannelInfo, Samples] = {}
            for c in chans:
                values, present = self._cols[c.index]
                v, keep = values[lo:hi], present[lo:hi]
                item[c] = Samples(t, v) if keep.all() else Samples(t[keep], v[keep])
            yield item


def _chain(first: Iterable[str], rest: Iterable[str]) -> Iterator[str]:
    yield from first
    yield from rest


def open_csv(path: str | os.PathLike[str], options: CsvOptions | None = None) -> CsvRecording:
    """Open a CSV recording (:class:`CsvRecording`)."""
    return CsvRecording(path, options)


# ----------------------------------------------------------------------------- writing


def _fmt_time(rel_ns: Int64Array) -> list[str]:
    out = []
    for x in rel_ns.tolist():
        sign = "-" if x < 0 else ""
        s, ns = divmod(abs(x), NS_PER_S)
        frac = f"{ns:09d}".rstrip("0") or "0"
        out.append(f"{sign}{s}.{frac}")
    return out


def _fmt_values(values: FloatArray, present: BoolArray) -> list[str]:
    return [repr(v) if p else "" for v, p in zip(values.tolist(), present.tolist())]


class CsvTableWriter:
    """Atomic writer of a CSV table: one time column (s since ``start_ns``) and one column
    per channel, a units row and a ``# start:`` comment (see the module docstring).

    Use as a context manager; rows go in with :meth:`write_rows` in time order. On an
    exception nothing is left behind.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        names: Sequence[str],
        units: Sequence[str],
        start_ns: int,
        overwrite: bool = False,
        comment: str = "",
    ) -> None:
        self.out = Path(out)
        if (self.out.exists() or self.out.is_symlink()) and not overwrite:
            raise RecordingError(f"{self.out} exists already (not replaced without --force)")
        self.start_ns = int(start_ns)
        self._stack = contextlib.ExitStack()
        try:
            tmp = self._stack.enter_context(atomic_file(self.out, suffix=".csv"))
            self._f = self._stack.enter_context(tmp.open("w", encoding="utf-8", newline=""))
            self._w = csv.writer(self._f, delimiter=",", lineterminator="\n")
            if comment:
                self._f.write(f"# {one_line(comment)}\n")
            self._f.write(f"# start: {format_iso_ns(self.start_ns)}\n")
            self._w.writerow(["time", *names])
            self._w.writerow(["s", *units])
        except BaseException:
            self._stack.__exit__(*sys.exc_info())
            raise

    def write_rows(
        self,
        t_ns: Int64Array,
        columns: Sequence[tuple[FloatArray, BoolArray]],
    ) -> None:
        """Rows at absolute times ``t_ns``; ``columns[i]`` = (values, present) of channel
        ``i`` at those rows (absent cells stay empty; a present NaN is written ``nan``)."""
        cells = [_fmt_time(t_ns - np.int64(self.start_ns))]
        cells += [_fmt_values(v, p) for v, p in columns]
        self._w.writerows(zip(*cells))

    def __enter__(self) -> CsvTableWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stack.__exit__(exc_type, exc, tb)
