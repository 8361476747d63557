"""ASAM MDF recordings (MDF4 ``.mf4``, MDF3 ``.mdf``/``.dat``), read and written with asammdf.

Reading (:class:`MdfRecording`): every non-master channel of every channel group can be
selected; each keeps its own time base (its group's master channel: MDF groups at different
rates are normal). Samples are read per channel group, only the selected channels, a range of
records at a time (ranges follow the file's data blocks, so a compressed block is inflated
once), from an open file rather than asammdf's memory map of the whole file, which keeps
memory flat in the file's length. Values are the physical values (the
channel's conversion applied; value-to-text conversions are left out, the raw number is kept)
as float64; a sample whose invalidation bit is set becomes NaN, never zero. The absolute start
is the header's start time: MDF4 ``hd_start_time_ns`` (UTC; a header flagged "local time"
carries no time zone and is taken as UTC, with a note in :attr:`MdfRecording.notes`), MDF3
the header's ns time stamp (version 3.20 on) or else its date and time fields.

Writing (:class:`Mdf4Writer`): MDF 4.10, one channel group per time base, float64 channels
with name, unit and comment, invalidation bits where a value is NaN, the start time in the
header as UTC ns; written to a temporary file and renamed into place (atomic).

asammdf is an optional dependency (the ``mdf`` extra), imported only when an MDF file is
read or written; without it the error names the extra (:data:`MISSING_ASAMMDF`).
"""

from __future__ import annotations

import contextlib
import gc
import html
import logging
import os
import re
import sys
import warnings
from collections.abc import Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from ..errors import MissingExtraError, import_extra, missing_extra_text
from .atomic import atomic_file
from .recording import (
    NS_PER_S,
    ChannelInfo,
    Recording,
    RecordingError,
    Samples,
    check_recording_file,
    one_line,
    open_recording_file,
)

__all__ = [
    "MAX_INFLATED_BLOCK",
    "MDF_SUFFIXES",
    "MISSING_ASAMMDF",
    "Mdf4Writer",
    "MdfRecording",
    "is_mdf_path",
    "open_mdf",
    "require_asammdf",
]

#: File name suffixes read as MDF (case-insensitive).
MDF_SUFFIXES = (".mf4", ".mdf", ".dat")
#: The largest compressed MDF4 data block inflated (asammdf writes blocks of at most 4 MiB).
MAX_INFLATED_BLOCK = 64 * 1024 * 1024
#: What a missing asammdf says: the one missing-extra message of :func:`errors.import_extra`.
MISSING_ASAMMDF = missing_extra_text("asammdf", "mdf", "MDF support")
#: Records read per channel group at a time (at least one data block).
CHUNK_RECORDS = 200_000

_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
_FLAG_HD_LOCAL_TIME = 1  # MDF4 hd_time_flags bit 0: start time is local time, no zone
_FLAG_HD_TIME_OFFSET_VALID = 2  # bit 1: tz/dst offsets valid (we write UTC: both 0)
_SYNC_TIME = 1  # MDF4 cn_sync_type of a time master channel (MDF3 masters are time)
_SYNC_NAMES = {0: "none", 2: "angle", 3: "distance", 4: "index"}
_XML_TX = re.compile(r"<TX>(.*?)</TX>", re.DOTALL)

FloatArray = npt.NDArray[np.float64]


def require_asammdf() -> ModuleType:
    """The asammdf module, or a one-line :class:`RecordingError` naming the ``mdf`` extra."""
    try:
        return import_extra("asammdf", "mdf", "MDF support")
    except MissingExtraError as exc:  # a recording that cannot be read: a RecordingError
        raise RecordingError(str(exc)) from None


def is_mdf_path(path: str | os.PathLike[str]) -> bool:
    """True if the file name says MDF (``.mf4``, ``.mdf``, ``.dat``)."""
    return Path(path).suffix.lower() in MDF_SUFFIXES


#: How asammdf names a stream it was given: ``<_io.BufferedReader name='x.mf4'>``, or with
#: a descriptor number (``name=7``) that changes from run to run.
_STREAM_REPR = re.compile(r"""<_io\.\w+ name=(?:'[^']*'|"[^"]*"|-?\d+)(?: mode='\w+')?>""")


def _describe(exc: BaseException, path: str | os.PathLike[str] | None = None) -> str:
    """asammdf's reason as one line; a stream's repr in it becomes ``path`` (stable text)."""
    text = " ".join(str(a) for a in exc.args) if exc.args else ""
    if path is not None:
        text = _STREAM_REPR.sub(lambda m: os.fspath(path), text)
    return one_line(text.strip().rstrip(".")) or type(exc).__name__


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """asammdf's log records, warnings and "Exception ignored in __del__" reports off stderr:
    its failures become our one-line errors."""
    logger = logging.getLogger("asammdf")
    disabled = logger.disabled
    hook = sys.unraisablehook
    logger.disabled = True
    sys.unraisablehook = _ignore_unraisable
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.disabled = disabled
        sys.unraisablehook = hook


def _ignore_unraisable(unraisable: Any) -> None:
    del unraisable


def _text(value: object) -> str:
    """A unit or comment as plain one-line text (MDF4 XML comments: their ``<TX>``)."""
    if isinstance(value, bytes):
        value = value.decode("latin-1", "replace")
    text = str(value or "").strip().strip("\x00")
    if text.startswith("<"):
        m = _XML_TX.search(text)
        text = html.unescape(m.group(1)).strip() if m else ""
    return one_line(text)


def _datetime_ns(dt: datetime) -> int:
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    delta = dt - _EPOCH
    return (delta.days * 86_400 + delta.seconds) * NS_PER_S + delta.microseconds * 1000


class MdfRecording(Recording):
    """An MDF4/MDF3 file opened for reading (see the module docstring).

    Args:
        path: the file.
        chunk_records: records read per channel group at a time, rounded up to whole data
            blocks (default :data:`CHUNK_RECORDS`).

    Attributes:
        version: the MDF version (``"4.10"``, ``"3.30"``, ...).
        notes: remarks a converter should pass on (e.g. a local-time start).

    Raises:
        RecordingError: asammdf missing, no such file, not an MDF file, unreadable.
    """

    def __init__(self, path: str | os.PathLike[str], chunk_records: int | None = None) -> None:
        asammdf = require_asammdf()
        p = Path(path)
        check_recording_file(p)  # regular files only: asammdf never sees a FIFO or device
        self.chunk_records = max(1, int(CHUNK_RECORDS if chunk_records is None else chunk_records))
        self.notes: list[str] = []
        self._mdf: Any = None
        self._stream: BinaryIO | None = None
        error: str | None = None
        with _quiet():
            try:
                self._mdf = asammdf.MDF(self._source(p))
            except Exception as exc:  # asammdf raises many kinds for a file it cannot parse
                error = _describe(exc, p)
            if error is not None:
                self.close()
                gc.collect()  # the half-built reader's __del__ fails: keep it off stderr
        if error is not None:
            raise RecordingError(f"{p}: not a readable MDF file: {error}")
        try:
            self._check_blocks(p)
        except RecordingError:
            self.close()
            raise
        try:
            self.version = str(self._mdf.version)
            start = self._start_ns()
            channels = self._channel_list()
        except Exception as exc:
            self.close()
            raise RecordingError(f"{p}: corrupt MDF file ({_describe(exc, p)})") from None
        super().__init__(p, f"MDF {self.version}", start, channels)

    def _source(self, path: Path) -> Path | BinaryIO:
        """What asammdf opens: an open file (read as it goes), not the path, which asammdf
        would memory-map whole (resident pages grow with the file); unfinalised MDF4 files
        (``UnFinMF``) by path, as asammdf finalises a copy of those."""
        try:
            with open_recording_file(path) as f:
                magic = f.read(8)
        except OSError as exc:
            raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if magic.startswith(b"UnFinMF"):
            return path
        self._stream = open_recording_file(path)
        return self._stream

    # ------------------------------------------------------------- structure

    def _check_blocks(self, path: Path) -> None:
        """Refuse a compressed data block that would inflate past :data:`MAX_INFLATED_BLOCK`
        (asammdf inflates a ``##DZ`` block whole, whatever part of it is read: a 1.6 MB file
        whose one block inflates to 768 MB took 5.5 GB). Uncompressed blocks are read in
        record ranges and need no cap."""
        for gi, grp in enumerate(getattr(self._mdf, "groups", ()) or ()):
            for info in getattr(grp, "data_blocks", None) or ():
                for block in (info, getattr(info, "invalidation_block", None)):
                    if block is None or not int(getattr(block, "block_type", 0) or 0):
                        continue
                    size = int(getattr(block, "original_size", 0) or 0)
                    if size > MAX_INFLATED_BLOCK:
                        raise RecordingError(
                            f"{path}: a compressed data block of channel group {gi} inflates "
                            f"to {size} bytes, more than {MAX_INFLATED_BLOCK} (not read)")

    def _start_ns(self) -> int:
        header = self._mdf.header
        abs_time = int(getattr(header, "abs_time", 0) or 0)
        if self.version >= "4":
            if int(getattr(header, "time_flags", 0) or 0) & _FLAG_HD_LOCAL_TIME:
                self.notes.append(
                    "the MDF header's start time is local time without a time zone; taken as UTC"
                )
            return abs_time
        if abs_time:  # MDF 3.20+: ns since the epoch, UTC
            return abs_time
        with _quiet():
            return _datetime_ns(header.start_time)

    def _channel_list(self) -> list[ChannelInfo]:
        masters: dict[int, int] = dict(getattr(self._mdf, "masters_db", {}) or {})
        out: list[ChannelInfo] = []
        self._time_base: dict[int, str | None] = {}  # group -> why it has no time, or None
        for gi, grp in enumerate(self._mdf.groups):
            master = masters.get(gi)
            if master is None:
                self._time_base[gi] = "no master channel"
            else:
                sync = getattr(grp.channels[master], "sync_type", _SYNC_TIME)
                self._time_base[gi] = None if sync == _SYNC_TIME else (
                    f"its master channel is {_SYNC_NAMES.get(sync, sync)}-based, not time")
            for ci, ch in enumerate(grp.channels):
                if masters.get(gi) == ci or not ch.name:
                    continue
                unit = _text(getattr(ch, "unit", ""))
                conv = getattr(ch, "conversion", None)
                if not unit and conv is not None:
                    unit = _text(getattr(conv, "unit", ""))
                comment = _text(getattr(ch, "comment", "")) or _text(
                    getattr(ch, "description", "")
                )
                out.append(ChannelInfo(str(ch.name), unit, comment, gi, ci, gi))
        return out

    def _ranges(self, group: int) -> list[tuple[int, int]]:
        """(record_offset, record_count) ranges covering the group, on data-block bounds."""
        grp = self._mdf.groups[group]
        cycles = int(grp.channel_group.cycles_nr)
        target = self.chunk_records
        ends: list[int] = []
        with contextlib.suppress(Exception):  # block layout unknown: fixed-size ranges
            cg = grp.channel_group
            rec = int(cg.samples_byte_nr)
            if not getattr(grp, "uses_ld", False):
                rec += int(getattr(cg, "invalidation_bytes_nr", 0) or 0)
            total = 0
            for info in grp.data_blocks:
                size = int(info.original_size)
                if info.block_limit is not None:
                    size = min(size, int(info.block_limit))
                total += size
                ends.append(total // rec)
            if not ends or ends[-1] != cycles:
                ends = []
        if not ends:
            ends = [*range(target, cycles, target), cycles]
        ranges: list[tuple[int, int]] = []
        start = 0
        for end in ends:
            if end - start >= target or end == cycles:
                if end > start:
                    ranges.append((start, end - start))
                start = end
        return ranges

    # ------------------------------------------------------------- samples

    def streams(
        self, channels: Sequence[ChannelInfo]
    ) -> list[Iterator[dict[ChannelInfo, Samples]]]:
        """One iterator per channel group of ``channels`` (see :meth:`Recording.streams`)."""
        by_group: dict[int, list[ChannelInfo]] = {}
        for ch in dict.fromkeys(channels):
            by_group.setdefault(ch.group, []).append(ch)
        return [self._group_stream(g, chans) for g, chans in by_group.items()]

    def _group_stream(
        self, group: int, chans: list[ChannelInfo]
    ) -> Iterator[dict[ChannelInfo, Samples]]:
        names = ", ".join(repr(c.name) for c in chans)
        why = self._time_base.get(group)
        if why is not None:
            raise RecordingError(
                f"{self.path}: channel(s) {names} of group {group} have no time base ({why})"
            )
        for offset, count in self._ranges(group):
            try:
                with _quiet():
                    sigs = self._mdf.select(
                        [(None, group, c.index) for c in chans],
                        record_offset=offset,
                        record_count=count,
                        ignore_value2text_conversions=True,
                        copy_master=False,
                    )
            except Exception as exc:
                raise RecordingError(
                    f"{self.path}: cannot read channel(s) {names} of group {group} (corrupt or "
                    f"truncated MDF data: {_describe(exc, self.path)})"
                ) from None
            yield {c: self._samples(c, s) for c, s in zip(chans, sigs)}

    def _samples(self, ch: ChannelInfo, sig: Any) -> Samples:
        raw = np.asarray(sig.samples)
        if raw.ndim != 1 or raw.dtype.kind not in "fiub":
            raise RecordingError(
                f"{self.path}: channel {ch.name!r} is not a numeric scalar channel "
                f"(samples of type {raw.dtype}{'' if raw.ndim == 1 else f', shape {raw.shape}'})"
            )
        values: FloatArray = raw.astype(np.float64)
        inv = sig.invalidation_bits
        if inv is not None:
            bad = np.asarray(inv, dtype=bool)
            if bad.shape == values.shape and bad.any():
                values[bad] = np.nan
        t: FloatArray = np.asarray(sig.timestamps, dtype=np.float64)
        if t.shape != values.shape:
            raise RecordingError(
                f"{self.path}: channel {ch.name!r}: {t.size} time stamps for {values.size} samples"
            )
        return Samples(t, values)

    def close(self) -> None:
        """Close the file (idempotent)."""
        mdf = getattr(self, "_mdf", None)
        if mdf is not None:
            with contextlib.suppress(Exception), _quiet():
                mdf.close()
            self._mdf = None
        stream = getattr(self, "_stream", None)
        if stream is not None:
            stream.close()
            self._stream = None


def open_mdf(path: str | os.PathLike[str], chunk_records: int | None = None) -> MdfRecording:
    """Open an MDF4/MDF3 recording (:class:`MdfRecording`)."""
    return MdfRecording(path, chunk_records=chunk_records)


class Mdf4Writer:
    """Atomic writer of an MDF 4.10 file: one channel group per channel (its own time base).

    Give each channel's samples in time order with :meth:`write` (several calls per channel
    extend its group). On normal exit of the ``with`` block the file is saved beside ``out``
    and renamed over it; on an exception nothing is left behind.

    Args:
        out: the target file; must not exist unless ``overwrite``.
        start_ns: absolute start of the recording (ns since the epoch, UTC), written to the
            header; time stamps are stored as float64 seconds relative to it.
        comment: the header's comment (what the file is).
        compression: asammdf's data block compression (0 none, 1 deflate, 2 transposed
            deflate).
        overwrite: replace an existing ``out``.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        start_ns: int,
        comment: str = "",
        compression: int = 0,
        overwrite: bool = False,
    ) -> None:
        self._asammdf = require_asammdf()
        self.out = Path(out)
        if (self.out.exists() or self.out.is_symlink()) and not overwrite:
            raise RecordingError(f"{self.out} exists already (not replaced without --force)")
        parent = self.out.parent if str(self.out.parent) else Path(".")
        if not parent.is_dir():
            raise RecordingError(f"{self.out}: directory {parent} does not exist")
        self.start_ns = int(start_ns)
        self.compression = compression
        self._groups: dict[str, int] = {}
        with _quiet():
            self._mdf: Any = self._asammdf.MDF(version="4.10")
            header = self._mdf.header
            header.abs_time = self.start_ns
            header.time_flags = _FLAG_HD_TIME_OFFSET_VALID
            header.tz_offset = 0
            header.daylight_save_time = 0
            if comment:
                header.description = comment

    def __enter__(self) -> Mdf4Writer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def write(
        self,
        name: str,
        t_ns: npt.NDArray[np.int64],
        values: FloatArray,
        unit: str = "",
        comment: str = "",
    ) -> None:
        """Append samples (absolute ns, time-ordered) to channel ``name`` (created on first
        use with ``unit`` and ``comment``). NaN values get their invalidation bit set."""
        if t_ns.size == 0:
            return
        t = (t_ns - np.int64(self.start_ns)).astype(np.float64) / 1e9
        v = np.ascontiguousarray(values, dtype=np.float64)
        inv = np.isnan(v)
        with _quiet():
            if name not in self._groups:
                sig = self._asammdf.Signal(
                    v, t, name=name, unit=unit, comment=comment, invalidation_bits=inv
                )
                self._mdf.append(sig, comment=f"{name} ({comment})" if comment else name)
                self._groups[name] = len(self._mdf.groups) - 1
            else:
                self._mdf.extend(self._groups[name], [(t, None), (v, inv)])

    def commit(self) -> None:
        """Save the file and move it to ``out``."""
        try:
            with atomic_file(self.out, suffix=".mf4") as tmp, _quiet():
                saved = Path(self._mdf.save(tmp, overwrite=True, compression=self.compression))
                if saved != tmp:
                    os.replace(saved, tmp)
        except OSError:
            raise
        except Exception as exc:
            raise RecordingError(f"{self.out}: cannot write MDF file ({_describe(exc)})") from None
        finally:
            self.abort()

    def abort(self) -> None:
        """Discard the file (idempotent)."""
        mdf = getattr(self, "_mdf", None)
        if mdf is not None:
            with contextlib.suppress(Exception), _quiet():
                mdf.close()
            self._mdf = None

