"""MCAP writing for :mod:`drift_observer.io.bags` and :mod:`drift_observer.io.live_bag`
(private): :class:`McapWriter`, a chunked, indexed file as rosbag2's MCAP storage writes it.

Built on the record classes of :mod:`mcap.records` and :class:`mcap.data_stream.
RecordBuilder` (https://mcap.dev/spec); the Float64 message records are laid out in bulk
with numpy (:data:`~._mcap_codec.F64_RECORD`, the layout the reader checks).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from ..core.units import FloatArray, Int64Array
from ._mcap_codec import CHUNK_SIZE, ENC_LE, F64_RECORD, INDEX_DTYPE, MAGIC, MSG_LEN_F64

__all__ = ["McapWriter"]


def _encode(*records: Any) -> bytes:
    """The bytes of MCAP records (mcap's own serialisation)."""
    builder = RecordBuilder()
    for rec in records:
        rec.write(builder)
    data: bytes = builder.end()  # type: ignore[no-untyped-call]
    return data


class McapWriter:
    """Writes a chunked, indexed MCAP file of ``std_msgs/msg/Float64`` CDR messages (and a
    few of other types, :meth:`write_message`).

    The layout follows what rosbag2's MCAP storage writes (profile ``ros2``, ``ros2msg``
    schemas, ``cdr`` channels, a ``rosbag2`` metadata record, chunk and message indexes,
    statistics and summary offsets), so ``ros2 bag``, rosbags and the ``mcap`` tools read it.
    Messages come in time order through :meth:`write_float64`.
    """

    def __init__(self, path: Path, library: str, compression: str = "") -> None:
        if compression not in ("", "zstd"):
            raise ValueError(f"unsupported chunk compression {compression!r}")
        self._f: BinaryIO = path.open("xb")
        self._compression = compression
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._t_min, self._t_max = 2**64, -1
        self._parts: list[bytes] = []
        self._size = 0
        # The pending chunk's message index, in write order: channel ids, log times, offsets
        # (split per channel once, when the chunk is closed).
        self._ix_c: list[npt.NDArray[np.uint16]] = []
        self._ix_t: list[Int64Array] = []
        self._ix_o: list[Int64Array] = []
        self._chunk_t = (2**64, -1)
        self._f.write(MAGIC)
        self._record(Header(profile="ros2", library=library))

    def _record(self, rec: Any) -> int:
        """Write one record to the data section; returns its offset."""
        pos = self._f.tell()
        self._f.write(_encode(rec))
        return pos

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._record(schema)
        return schema.id

    def add_channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> int:
        """A channel (written at once, so before any chunk that holds its messages)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding="cdr",
                          metadata=dict(metadata), schema_id=schema_id)
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._record(channel)
        return channel.id

    def write_float64(
        self, cids: npt.NDArray[np.uint16], t_ns: Int64Array, values: FloatArray
    ) -> None:
        """Append Float64 messages (log-time order, times >= 0) to the pending chunks."""
        n = t_ns.size
        rec = np.empty(n, dtype=F64_RECORD)
        rec["op"] = Opcode.MESSAGE
        rec["len"] = MSG_LEN_F64
        rec["cid"] = cids
        rec["seq"] = 0
        rec["log"] = t_ns
        rec["pub"] = t_ns
        rec["enc"] = ENC_LE
        rec["val"] = values
        size = F64_RECORD.itemsize
        i = 0
        while i < n:
            k = min(n - i, max(1, (CHUNK_SIZE - self._size) // size))
            ts, cs = t_ns[i : i + k], cids[i : i + k]
            self._parts.append(rec[i : i + k].tobytes())
            self._ix_c.append(cs)
            self._ix_t.append(ts)
            self._ix_o.append(self._size + np.arange(k, dtype=np.int64) * size)
            per = np.bincount(cs)
            for cid in np.flatnonzero(per).tolist():
                self._counts[cid] += int(per[cid])
            t0, t1 = int(ts[0]), int(ts[-1])
            self._chunk_t = (min(self._chunk_t[0], t0), max(self._chunk_t[1], t1))
            self._t_min, self._t_max = min(self._t_min, t0), max(self._t_max, t1)
            self._size += k * size
            i += k
            if self._size >= CHUNK_SIZE:
                self._close_chunk()

    def write_message(self, cid: int, t_ns: int, payload: bytes) -> None:
        """Append one message of any type (its serialised CDR ``payload``, log-time order,
        ``t_ns >= 0``) to the pending chunk: for the few messages of other types than
        Float64 (e.g. ``nox/drift_map``)."""
        body = struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(payload), cid, 0, t_ns,
                           t_ns) + payload
        self._parts.append(body)
        self._ix_c.append(np.array([cid], dtype=np.uint16))
        self._ix_t.append(np.array([t_ns], dtype=np.int64))
        self._ix_o.append(np.array([self._size], dtype=np.int64))
        self._counts[cid] += 1
        self._chunk_t = (min(self._chunk_t[0], t_ns), max(self._chunk_t[1], t_ns))
        self._t_min, self._t_max = min(self._t_min, t_ns), max(self._t_max, t_ns)
        self._size += len(body)
        if self._size >= CHUNK_SIZE:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if not self._size:
            return
        data = b"".join(self._parts)
        if self._compression == "zstd":
            import zstandard

            payload = zstandard.ZstdCompressor().compress(data)
        else:
            payload = data
        t0, t1 = self._chunk_t
        start = self._record(Chunk(
            compression=self._compression, data=payload, message_start_time=t0,
            message_end_time=t1, uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        ))
        index_start = self._f.tell()
        offsets: dict[int, int] = {}
        c = np.concatenate(self._ix_c)
        order = np.argsort(c, kind="stable")  # per channel, in write (= log-time) order
        c = c[order]
        t = np.concatenate(self._ix_t)[order]
        o = np.concatenate(self._ix_o)[order]
        cut = np.flatnonzero(np.diff(c)) + 1
        for lo, hi in zip([0, *cut.tolist()], [*cut.tolist(), c.size]):
            cid = int(c[lo])
            entries = np.empty(hi - lo, dtype=INDEX_DTYPE)
            entries["t"] = t[lo:hi]
            entries["off"] = o[lo:hi]
            offsets[cid] = self._f.tell()
            self._f.write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + entries.nbytes,
                                      cid, entries.nbytes))
            self._f.write(entries.tobytes())
        end = self._f.tell()
        self._chunk_indexes.append(ChunkIndex(
            chunk_length=index_start - start, chunk_start_offset=start,
            compression=self._compression, compressed_size=len(payload),
            message_end_time=t1, message_index_length=end - index_start,
            message_index_offsets=offsets, message_start_time=t0,
            uncompressed_size=len(data),
        ))
        self._parts, self._size = [], 0
        self._ix_c, self._ix_t, self._ix_o = [], [], []
        self._chunk_t = (2**64, -1)

    def close_chunk(self) -> None:
        """Write the pending chunk now and hand the file's buffer to the OS: what is
        written up to here survives the process being killed (a recorder's periodic flush)."""
        self._close_chunk()
        self._f.flush()

    @property
    def pending_bytes(self) -> int:
        """Size of the chunk not yet written."""
        return self._size

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._close_chunk()
        raw = _encode(Metadata(name=name, metadata=dict(data)))
        pos = self._f.tell()
        self._f.write(raw)
        self._metadata.append(MetadataIndex(offset=pos, length=len(raw), name=name))

    @property
    def counts(self) -> dict[int, int]:
        """Messages written per channel id."""
        return dict(self._counts)

    @property
    def start_ns(self) -> int:
        """Earliest log time written (0 before the first message)."""
        return self._t_min if self._t_max >= 0 else 0

    @property
    def end_ns(self) -> int:
        """Latest log time written (0 before the first message)."""
        return max(self._t_max, 0)

    def finish(self) -> None:
        """Close the last chunk, write the summary and the footer, close the file."""
        self._close_chunk()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._f.tell()
        builder = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[Any]) -> None:
            if not records:
                return
            first = builder.count
            for r in records:
                r.write(builder)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + first,
                                        group_length=builder.count - first))

        n = sum(self._counts.values())
        stats = Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts=dict(sorted(self._counts.items())),
            chunk_count=len(self._chunk_indexes), message_count=n,
            message_end_time=self._t_max if n else 0,
            message_start_time=self._t_min if n else 0,
            metadata_count=len(self._metadata), schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        group(Opcode.METADATA_INDEX, list(self._metadata))
        offsets_start = summary_start + builder.count
        for g in groups:
            g.write(builder)
        summary: bytes = builder.end()  # type: ignore[no-untyped-call]
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start),
                         crc)
        self._f.write(summary)
        self._record(Footer(summary_start=summary_start, summary_offset_start=offsets_start,
                            summary_crc=crc))
        self._f.write(MAGIC)
        self._f.close()

    def abort(self) -> None:
        """Close without finishing (the caller removes the file)."""
        self._f.close()
