"""MCAP reading for :mod:`drift_observer.io.bags` (private), and the format's constants.

Built on the official ``mcap`` library's public API: :func:`mcap.reader.make_reader` and its
summary (channels, schemas, statistics, chunk indexes), :class:`mcap.stream_reader.StreamReader`
for files without a summary, and the record classes of :mod:`mcap.records` with
:class:`mcap.data_stream.RecordBuilder` / :class:`~mcap.data_stream.ReadDataStream` for every
record this module reads or writes. What this module adds is bulk work on the bytes the MCAP
specification fixes (https://mcap.dev/spec), with numpy instead of one Python object per
message:

* reading: a chunk is decompressed once; its message index (or, without one, a walk over its
  records) gives every message's offset, and the log times and payloads of one channel are
  gathered with numpy;
* writing (:mod:`._mcap_writer`, with the record layout defined here): the message records of
  ``std_msgs/msg/Float64`` messages (a CDR payload of a 4-byte encapsulation header and one
  double) are laid out as one numpy structured array per chunk, their message index with it.

Everything malformed in a file raises :class:`CorruptMcap` (one line, no offsets in it).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader

from ..core.units import FloatArray, Int64Array
from .safe_read import open_binary

__all__ = [
    "CDR_LE",
    "CHUNK_SIZE",
    "ENC_LE",
    "F64_PAYLOAD",
    "F64_RECORD",
    "INDEX_DTYPE",
    "MAGIC",
    "MSG_LEN_F64",
    "ChannelInfo",
    "ChunkMessages",
    "CorruptMcap",
    "McapFile",
    "decompress_payload",
    "decompress_stream",
]

MAGIC = b"\x89MCAP0\r\n"
CDR_LE = b"\x00\x01"  # CDR encapsulation, little endian
F64_PAYLOAD = 12  # 4-byte encapsulation header + one double
# Message record: opcode, record length, channel, sequence, log time, publish time, payload.
_MSG_HEAD = 1 + 8 + 2 + 4 + 8 + 8
MSG_LEN_F64 = _MSG_HEAD - 9 + F64_PAYLOAD  # record length field of a Float64 message
INDEX_DTYPE = np.dtype([("t", "<u8"), ("off", "<u8")])
F64_RECORD = np.dtype(
    [
        ("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"), ("log", "<u8"),
        ("pub", "<u8"), ("enc", "<u4"), ("val", "<f8"),
    ]
)
assert F64_RECORD.itemsize == _MSG_HEAD + F64_PAYLOAD
#: The first 4 payload bytes as a little-endian uint32: 00 01 00 00.
ENC_LE = 0x100  # the bytes 00 01 00 00: CDR little endian, no options
#: Uncompressed size at which the writer closes a chunk (what rosbag2 and rosbags use).
CHUNK_SIZE = 1 << 20
_MAX_CHUNK = 1 << 32  # larger chunks in a file we read are refused, not allocated


class CorruptMcap(ValueError):
    """A file that is not valid MCAP (the message says what is wrong, in one line)."""


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of an MCAP file: id, topic, message type (schema name) and encoding."""

    id: int
    topic: str
    msgtype: str
    encoding: str


@dataclass
class ChunkMessages:
    """The messages of some channels in one chunk (or a whole unchunked file).

    ``buf`` holds the message records; ``off`` per channel the offsets of its records in
    ``buf``, in recording order (each checked to start a record that fits in ``buf``).
    """

    buf: npt.NDArray[np.uint8]
    off: dict[int, Int64Array] = field(default_factory=dict)

    def records(self, cid: int) -> tuple[npt.NDArray[np.uint64], FloatArray | None]:
        """Log times of channel ``cid``'s messages and, if every one is a little-endian
        CDR Float64 payload (the bulk path), their values (else None: decode
        :meth:`payloads` one by one)."""
        buf, off = self.buf, self.off.get(cid, np.empty(0, np.int64))
        if off.size == 0:
            return np.empty(0, np.uint64), np.empty(0, np.float64)
        size = F64_RECORD.itemsize
        if int(off.max()) + size <= buf.size:
            # One gather of whole rows through a sliding window, read as Float64 records.
            rows = np.lib.stride_tricks.sliding_window_view(buf, size)[off]
            rec = rows.view(F64_RECORD).ravel()
            _check_records(rec["op"], rec["len"], off, buf.size)
            t = rec["log"].astype(np.uint64)
            if bool(np.all(rec["len"] == MSG_LEN_F64)) and bool(
                np.all((rec["enc"] & 0xFFFF) == ENC_LE)
            ):
                return t, rec["val"].astype(np.float64)
            return t, None
        lens = _gather(buf, off + 1, 8).view("<u8").ravel()
        _check_records(buf[off], lens, off, buf.size)
        return _gather(buf, off + 15, 8).view("<u8").ravel(), None

    def payloads(self, cid: int) -> list[bytes]:
        """The payloads of channel ``cid``'s messages, in order."""
        buf, off = self.buf, self.off.get(cid, np.empty(0, np.int64))
        lens = _gather(buf, off + 1, 8).view("<u8").ravel()
        raw = buf.tobytes()
        return [raw[o + _MSG_HEAD : o + 9 + int(n)] for o, n in zip(off.tolist(), lens.tolist())]


def _check_records(ops: npt.NDArray[np.uint8], lens: npt.NDArray[np.uint64], off: Int64Array,
                   size: int) -> None:
    if bool(np.any(ops != Opcode.MESSAGE)):
        raise CorruptMcap("a message index does not point at messages")
    if bool(np.any(lens < _MSG_HEAD - 9)) or bool(np.any(lens > size)) or int(
        (off + 9 + lens.astype(np.int64)).max()
    ) > size:
        raise CorruptMcap("a message runs past the end of its chunk")


# ----------------------------------------------------------------------------- helpers


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    """A chunk's records, never more than ``size`` bytes (its header's uncompressed size).

    The decompressors' errors as the installed libraries raise them: ``zstandard.ZstdError``
    (an ``Exception``, not a ``RuntimeError``, in zstandard 0.26), lz4's ``RuntimeError``;
    ``ValueError``/``MemoryError``/``OverflowError`` of either; all one :class:`CorruptMcap`.
    """
    if compression == "":
        return data
    import zstandard

    try:
        if compression == "zstd":
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]

            dec = lz4.frame.LZ4FrameDecompressor()
            out: bytes = dec.decompress(data, max_length=size)
            if not dec.eof and len(out) >= size:
                raise CorruptMcap(f"an lz4 chunk inflates past its {size} bytes")
            return out
    except (zstandard.ZstdError, RuntimeError, ValueError, MemoryError, OverflowError,
            EOFError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise CorruptMcap(f"a {compression} chunk does not decompress ({reason})") from None
    raise CorruptMcap(f"unsupported chunk compression '{compression}'")


def decompress_payload(data: bytes) -> bytes:
    """One message compressed by rosbag2 (``compression_mode: message``, zstd)."""
    import zstandard

    try:
        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    except (zstandard.ZstdError, ValueError, MemoryError, OverflowError) as exc:
        raise CorruptMcap(f"a zstd-compressed message does not decompress ({exc})") from None


def decompress_stream(src: Path, dst: Path) -> None:
    """Decompress a zstd file (rosbag2 ``compression_mode: file``) into ``dst``."""
    import zstandard

    try:
        with open_binary(src, "compressed bag file") as fin, dst.open("wb") as fout:
            zstandard.ZstdDecompressor().copy_stream(fin, fout)
    except (zstandard.ZstdError, ValueError, MemoryError, OverflowError) as exc:
        raise CorruptMcap(f"{src.name} does not decompress as zstd ({exc})") from None


def _gather(buf: npt.NDArray[np.uint8], start: Int64Array, n: int) -> npt.NDArray[np.uint8]:
    idx = start[:, None] + np.arange(n, dtype=np.int64)[None, :]
    out: npt.NDArray[np.uint8] = np.ascontiguousarray(buf[idx])
    return out


def _walk_records(data: bytes, wanted: set[int]) -> tuple[
    dict[int, list[int]], dict[int, list[int]]
]:
    """Offsets and log times of the messages of ``wanted`` channels in a chunk's records."""
    offs: dict[int, list[int]] = defaultdict(list)
    times: dict[int, list[int]] = defaultdict(list)
    pos, end = 0, len(data)
    unpack = struct.unpack_from
    while pos < end:
        if pos + 9 > end:
            raise CorruptMcap("a chunk ends inside a record header")
        op, length = unpack("<BQ", data, pos)
        if pos + 9 + length > end:
            raise CorruptMcap("a record runs past the end of its chunk")
        if op == Opcode.MESSAGE:
            if length < _MSG_HEAD - 9:
                raise CorruptMcap("a message record is too short")
            cid, _, log_time = unpack("<HIQ", data, pos + 9)
            if cid in wanted:
                offs[cid].append(pos)
                times[cid].append(log_time)
        pos += 9 + length
    return offs, times


class _Census:
    """What a walk over a file's records finds: schemas, channels (into ``channels``),
    message counts per channel and the range of log times."""

    def __init__(self, channels: dict[int, ChannelInfo]) -> None:
        self.schemas: dict[int, str] = {}
        self.channels = channels
        self.counts: dict[int, int] = defaultdict(int)
        self.t_min, self.t_max = 2**64, -1

    def schema(self, rec: Schema) -> None:
        self.schemas[rec.id] = rec.name

    def channel(self, rec: Channel) -> None:
        self.channels[rec.id] = ChannelInfo(
            rec.id, rec.topic, self.schemas.get(rec.schema_id, ""), rec.message_encoding
        )

    def message(self, cid: int, log_time: int) -> None:
        self.counts[cid] += 1
        self.t_min, self.t_max = min(self.t_min, log_time), max(self.t_max, log_time)

    def chunk(self, data: bytes) -> None:
        """A chunk's records (decompressed and checked): its definitions, then its messages."""
        for r in _chunk_definitions(data):
            if isinstance(r, Schema):
                self.schema(r)
            else:
                self.channel(r)
        _, times = _walk_records(data, set(range(65536)))
        for cid, ts in times.items():
            self.counts[cid] += len(ts)
            self.t_min, self.t_max = min(self.t_min, min(ts)), max(self.t_max, max(ts))

    def totals(self) -> tuple[dict[int, int], int, int, int]:
        """Counts per channel, message count, first and last log time (0, 0 if none)."""
        counts = dict(self.counts)
        n = sum(counts.values())
        start, end = (self.t_min, self.t_max) if n else (0, 0)
        return counts, n, start, end


# ----------------------------------------------------------------------------- reading


class McapFile:
    """One MCAP file opened for reading (a context manager).

    Attributes:
        channels: channel id -> :class:`ChannelInfo`.
        counts: channel id -> message count.
        message_count, start_ns, end_ns: totals (log times, ns; 0 when empty).
        indexed: the file has chunk indexes (read chunk by chunk, memory flat); otherwise
            it is read whole.
    """

    def __init__(self, path: Path, salvage: bool = False) -> None:
        self.path = path
        #: Bytes at the end of the file that salvage mode left unread (a cut-off record).
        self.salvaged_tail = 0
        self._f: BinaryIO = open_binary(path)  # regular files only (safe_read)
        try:
            self._open(salvage)
        except BaseException:
            self._f.close()
            raise

    def _open(self, salvage: bool) -> None:
        try:
            reader = make_reader(self._f)
            summary = reader.get_summary()
        except (McapError, struct.error, UnicodeDecodeError, ValueError, OSError) as exc:
            if salvage:
                self._salvage()
                return
            raise CorruptMcap(_reason(exc, "cannot read its summary")) from None
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.counts: dict[int, int] = {}
        self._chunks: list[ChunkIndex] = []
        if summary is None or (not summary.channels and summary.chunk_indexes):
            # No summary, or one without the channels (they are optional there): one pass.
            self.indexed = False
            self._scan()
            return
        schemas = {sid: s.name for sid, s in summary.schemas.items()}
        self.channels = {
            cid: ChannelInfo(cid, c.topic, schemas.get(c.schema_id, ""), c.message_encoding)
            for cid, c in summary.channels.items()
        }
        self._chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self.indexed = bool(self._chunks)
        stats = summary.statistics
        try:
            for rec in reader.iter_metadata():
                self.metadata[rec.name] = dict(rec.metadata)
            if stats is not None:
                self.counts = {cid: int(n) for cid, n in stats.channel_message_counts.items()}
                self.message_count = int(stats.message_count)
                self.start_ns = int(stats.message_start_time) if self.message_count else 0
                self.end_ns = int(stats.message_end_time) if self.message_count else 0
            elif self.indexed:
                self._count_from_indexes()
            else:
                self._scan()
        except (McapError, struct.error, UnicodeDecodeError, ValueError, OSError) as exc:
            raise CorruptMcap(_reason(exc, "cannot read its summary")) from None
        for cid in self.channels:
            self.counts.setdefault(cid, 0)

    def _count_from_indexes(self) -> None:
        """Message counts from the message index records (a file without statistics)."""
        counts: dict[int, int] = defaultdict(int)
        for ci in self._chunks:
            for cid, off in ci.message_index_offsets.items():
                head = self._read_at(off, 15)
                if head[0] != Opcode.MESSAGE_INDEX:
                    raise CorruptMcap("a chunk index points at no message index")
                (nbytes,) = struct.unpack_from("<I", head, 11)
                counts[cid] += nbytes // INDEX_DTYPE.itemsize
        self.counts = dict(counts)
        self.message_count = sum(counts.values())
        if self.message_count:
            self.start_ns = min(c.message_start_time for c in self._chunks)
            self.end_ns = max(c.message_end_time for c in self._chunks)
        else:
            self.start_ns = self.end_ns = 0

    def _records(self) -> Iterator[Any]:
        self._f.seek(0)
        try:
            yield from StreamReader(self._f, emit_chunks=True).records
        except (McapError, struct.error, UnicodeDecodeError, ValueError, OSError) as exc:
            raise CorruptMcap(_reason(exc, "cannot read its records")) from None

    def _scan(self) -> None:
        """A file without a summary: one pass for channels, counts and metadata."""
        census = _Census(self.channels)
        for rec in self._records():
            if isinstance(rec, Schema):
                census.schema(rec)
            elif isinstance(rec, Channel):
                census.channel(rec)
            elif isinstance(rec, Metadata):
                self.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                census.message(rec.channel_id, rec.log_time)
            elif isinstance(rec, Chunk):
                census.chunk(self._chunk_data(rec))
        self.counts, self.message_count, self.start_ns, self.end_ns = census.totals()

    def _salvage(self) -> None:
        """A file whose writer was killed (no summary, no footer, maybe a record cut off):
        walk its top-level records from the start and keep every complete chunk.

        Each chunk is checked (length, decompression, CRC) and indexed here, so the file is
        then read chunk by chunk like an indexed one (memory flat in its length). The walk
        stops at the first record that runs past the end of the file or does not check out;
        :attr:`salvaged_tail` is how many bytes that left unread.
        """
        self.metadata, self.channels, self.counts, self._chunks = {}, {}, {}, []
        census = _Census(self.channels)
        f = self._f
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            raise CorruptMcap("not an MCAP file (no magic bytes)")
        pos = len(MAGIC)
        while pos + 9 <= size:
            f.seek(pos)
            op, length = struct.unpack("<BQ", f.read(9))
            end = pos + 9 + length
            if end > size or length > _MAX_CHUNK:
                break
            if op in (Opcode.DATA_END, Opcode.FOOTER):
                pos = size
                break
            if not self._salvage_record(op, f.read(length), pos, census):
                break
            pos = end
        self.salvaged_tail = max(size - pos, 0)
        self.indexed = True
        counts, self.message_count, self.start_ns, self.end_ns = census.totals()
        self.counts = counts
        for cid in self.channels:
            self.counts.setdefault(cid, 0)

    def _salvage_record(self, op: int, body: bytes, pos: int, census: _Census) -> bool:
        """Take one top-level record (opcode ``op``, at offset ``pos``) of a file being
        salvaged; False where the walk ends (the record is cut off or garbled by the kill).
        A message outside a chunk cannot be salvaged (:class:`CorruptMcap`)."""
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if op == Opcode.SCHEMA:
                census.schema(Schema.read(stream))
            elif op == Opcode.CHANNEL:
                census.channel(Channel.read(stream))
            elif op == Opcode.METADATA:
                md = Metadata.read(stream)
                self.metadata[md.name] = dict(md.metadata)
            elif op == Opcode.MESSAGE:
                raise CorruptMcap("messages outside chunks cannot be salvaged")
            elif op == Opcode.CHUNK:
                chunk = Chunk.read(stream)
                census.chunk(self._chunk_data(chunk))
                self._chunks.append(ChunkIndex(
                    chunk_length=9 + len(body), chunk_start_offset=pos,
                    compression=chunk.compression, compressed_size=len(chunk.data),
                    message_end_time=chunk.message_end_time, message_index_length=0,
                    message_index_offsets={}, message_start_time=chunk.message_start_time,
                    uncompressed_size=chunk.uncompressed_size))
        except CorruptMcap:
            if op == Opcode.MESSAGE:
                raise
            return False
        except (McapError, struct.error, UnicodeDecodeError, ValueError, EOFError):
            return False
        return True

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ messages

    def _read_at(self, offset: int, size: int) -> bytes:
        self._f.seek(offset)
        data = self._f.read(size)
        if len(data) != size:
            raise CorruptMcap("unexpected end of file")
        return data

    def _chunk_data(self, chunk: Chunk) -> bytes:
        if chunk.uncompressed_size > _MAX_CHUNK:
            raise CorruptMcap(f"a chunk claims {chunk.uncompressed_size} bytes")
        data = _decompress(chunk.data, chunk.compression, chunk.uncompressed_size)
        if len(data) != chunk.uncompressed_size:
            raise CorruptMcap("a chunk's size does not match its header")
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            raise CorruptMcap("a chunk fails its CRC check")
        return data

    def chunk_plan(self, channel_ids: set[int]) -> list[tuple[int, int]]:
        """``(index, message_start_time)`` of the chunks holding messages of the channels,
        in file order (an indexed file only)."""
        plan = []
        for i, ci in enumerate(self._chunks):
            known = ci.message_index_offsets
            if not known or any(cid in known for cid in channel_ids):
                plan.append((i, int(ci.message_start_time)))
        return plan

    def read_chunk(self, index: int, channel_ids: set[int]) -> ChunkMessages:
        """The messages of ``channel_ids`` in chunk ``index`` of :meth:`chunk_plan`."""
        ci = self._chunks[index]
        try:
            self._f.seek(ci.chunk_start_offset)
            head = self._f.read(9)
            if len(head) != 9 or head[0] != Opcode.CHUNK:
                raise CorruptMcap("a chunk index points at no chunk")
            chunk = Chunk.read(ReadDataStream(self._f))
        except (McapError, struct.error, UnicodeDecodeError, OSError) as exc:
            raise CorruptMcap(_reason(exc, "cannot read a chunk")) from None
        data = self._chunk_data(chunk)
        buf = np.frombuffer(data, dtype=np.uint8)
        out = ChunkMessages(buf)
        known = ci.message_index_offsets
        if not known:  # chunk without message index: walk its records
            offs, _ = _walk_records(data, channel_ids)
            for cid in offs:
                out.off[cid] = np.asarray(offs[cid], dtype=np.int64)
            return out
        for cid in channel_ids:
            pos = known.get(cid)
            if pos is None:
                continue
            head = self._read_at(pos, 15)
            if head[0] != Opcode.MESSAGE_INDEX:
                raise CorruptMcap("a chunk index points at no message index")
            (nbytes,) = struct.unpack_from("<I", head, 11)
            if nbytes % INDEX_DTYPE.itemsize or nbytes > _MAX_CHUNK:
                raise CorruptMcap("a message index has a bad length")
            entries = np.frombuffer(self._read_at(pos + 15, nbytes), dtype=INDEX_DTYPE)
            off = entries["off"].astype(np.int64)
            if off.size > 1 and bool(np.any(off[1:] < off[:-1])):
                off = np.sort(off)  # recording order
            if off.size and (int(off.min()) < 0 or int(off.max()) + _MSG_HEAD > buf.size):
                raise CorruptMcap("a message index points outside its chunk")
            # Log times come from the records themselves (ChunkMessages.records).
            out.off[cid] = off
        return out

    def read_unindexed(self, channel_ids: set[int]) -> ChunkMessages:
        """All messages of ``channel_ids`` of a file without chunk indexes, in file order."""
        parts: list[bytes] = []
        offs: dict[int, list[int]] = defaultdict(list)
        base = 0
        for rec in self._records():
            if isinstance(rec, Message):
                if rec.channel_id in channel_ids:
                    body = struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(rec.data),
                                       rec.channel_id, rec.sequence, rec.log_time,
                                       rec.publish_time) + rec.data
                    offs[rec.channel_id].append(base)
                    parts.append(body)
                    base += len(body)
            elif isinstance(rec, Chunk):
                data = self._chunk_data(rec)
                o, _ = _walk_records(data, channel_ids)
                for cid in o:
                    offs[cid] += [x + base for x in o[cid]]
                parts.append(data)
                base += len(data)
        buf = np.frombuffer(b"".join(parts), dtype=np.uint8)
        out = ChunkMessages(buf)
        for cid in offs:
            out.off[cid] = np.asarray(offs[cid], dtype=np.int64)
        return out


def _chunk_definitions(data: bytes) -> list[Schema | Channel]:
    """Schema and channel records inside a chunk's records."""
    out: list[Schema | Channel] = []
    stream = ReadDataStream(io.BytesIO(data))
    pos, end = 0, len(data)
    while pos + 9 <= end:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            stream = ReadDataStream(io.BytesIO(data[pos + 9 : pos + 9 + length]))
            out.append(Schema.read(stream) if op == Opcode.SCHEMA else Channel.read(stream))
        pos += 9 + length
    return out


def _reason(exc: BaseException, what: str) -> str:
    text = " ".join(str(a) for a in exc.args).strip().rstrip(".")
    return f"{what}: {text}" if text else f"{what} ({type(exc).__name__})"
