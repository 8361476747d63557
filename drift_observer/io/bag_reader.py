"""Reading bags: rosbag2 directories (metadata.yaml + .mcap or SQLite) and bare ``.mcap`` files.

:func:`open_bag` gives a :class:`Bag`; :meth:`Bag.chunks` iterates its Float64 topics chunk
by chunk (memory flat in bag length), :meth:`Bag.messages` gives the few messages of other
types. MCAP storage is read through :mod:`._mcap_codec` (the official ``mcap`` library plus
bulk decoding of ``std_msgs/Float64``); SQLite storage goes through rosbags' public
:class:`~rosbags.rosbag2.Reader`, imported only for such a bag. The rules (order of the data,
topic names, errors) are those of :mod:`drift_observer.io.bags`, which re-exports every
public name here.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import warnings
from collections import defaultdict
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.topics import FLOAT64, bag_topic
from ..core.units import FloatArray
from ..errors import DriftObserverError, FileFormatError
from . import _mcap_codec as codec
from .bag_metadata import Metadata, custom_data_of, read_metadata, rosbag2_record
from .bag_types import (
    MAX_LOG_TIME,
    SCENARIO_KEY,
    BagChunk,
    BagError,
    BagWarning,
    Series,
    concat_series,
    describe_error,
    empty_series,
    topic_infos,
    typestore,
)
from .links import check_links
from .safe_read import parse_json

if TYPE_CHECKING:
    from rosbags.rosbag2 import Reader

__all__ = ["Bag", "open_bag", "read_custom_data", "read_scenario", "read_series",
           "unfinished_files"]

class _NotRaised(Exception):
    """Stands for rosbags' ``ReaderError`` until a SQLite bag needs rosbags' Reader (0.1 s
    to import; an MCAP bag never does): nothing raises it."""


ReaderError: type[Exception] = _NotRaised


def _rosbags_reader(path: Path) -> Reader:
    """rosbags' Reader for a SQLite3 bag (imported here; ``ReaderError`` becomes its)."""
    global ReaderError
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2 import ReaderError as RosbagsReaderError

    ReaderError = RosbagsReaderError
    return Reader(path)

def unfinished_files(path: Path) -> list[str]:
    """The ``.mcap`` files of a directory without metadata.yaml, if it holds nothing but
    them (an unfinished recording), else []."""
    try:
        entries = list(path.iterdir())
    except OSError:
        return []
    # A hidden temporary is a metadata.yaml that was being written when the kill came.
    entries = [e for e in entries if not (e.name.startswith(".metadata.yaml.")
                                          and e.name.endswith(".tmp"))]
    if not entries or any(not e.is_file() or e.suffix != ".mcap" for e in entries):
        return []
    return sorted(e.name for e in entries)



class Bag:
    """An open bag (use :func:`open_bag`; a context manager).

    Attributes:
        path: the bag as given.
        topics: topic name -> :class:`TopicInfo`.
        message_count, start_ns, end_ns: totals of the bag (``end_ns`` is the last log time).
        custom_data: the rosbag2 metadata's ``custom_data`` mapping (empty if none).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._files: list[codec.McapFile] = []
        self._sqlite: Reader | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._message_compression = False
        check_links(self.path, error=BagError)  # a loop is not "no such file" (io/links.py)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such file or directory")
        #: A bag directory without metadata.yaml read from its storage files (see
        #: :meth:`_open_unfinished`): a recorder that was killed.
        self.unfinished = False
        if self.path.is_dir():
            check_links(self.path / "metadata.yaml", error=BagError)
            if not (self.path / "metadata.yaml").is_file():
                if not unfinished_files(self.path):
                    raise BagError(f"{self.path}: not a rosbag2 directory (no metadata.yaml)")
                self.unfinished = True
        elif self.path.suffix != ".mcap":
            raise BagError(
                f"{self.path}: not a bag (expected a rosbag2 directory or an .mcap file)"
            )
        try:
            if self.unfinished:
                self._open_unfinished()
            elif self.path.is_dir():
                self._open_directory()
            else:
                self._open_mcap()
        except BaseException:
            self.close()
            raise

    def _open_mcap(self) -> None:
        mcap = self._open_file(self.path)
        self.topics = topic_infos(
            (c.topic, c.msgtype, mcap.counts.get(c.id, 0)) for c in mcap.channels.values()
        )
        self.message_count = mcap.message_count
        self.start_ns, self.end_ns = mcap.start_ns, mcap.end_ns
        info = rosbag2_record(mcap)
        self.custom_data = custom_data_of(info)
        # A storage file of a bag recorded with per-message compression.
        self._message_compression = str(info.get("compression_mode", "")).lower() == "message"

    def _open_directory(self) -> None:
        meta = read_metadata(self.path)
        self._warn_unlisted(meta)
        self.topics = topic_infos((t[0], t[1], t[2]) for t in meta.topics)
        self.message_count = meta.message_count
        self.start_ns = meta.start_ns if meta.message_count else 0
        self.end_ns = meta.start_ns + meta.duration_ns if meta.message_count else 0
        self.custom_data = dict(meta.custom_data)
        missing = [f for f in meta.files if not os.path.lexists(self.path / f)]
        if missing:
            raise BagError(f"{self.path}: files listed in metadata.yaml are missing: "
                           f"{', '.join(missing)}")
        if meta.storage == "sqlite3":
            try:
                self._sqlite = _rosbags_reader(self.path)
                self._sqlite.open()
            except (ReaderError, OSError, ValueError, KeyError) as exc:
                self._sqlite = None
                raise BagError(f"{self.path}: cannot read bag: {describe_error(exc)}") from None
            return
        self._message_compression = meta.compression_mode == "message"
        for name in meta.files:
            src = self.path / name
            if meta.compression_mode == "file":
                src = self._decompressed(src)
            self._open_file(src, name)

    def _open_unfinished(self) -> None:
        """A bag directory with MCAP files and no metadata.yaml: what ``drift-observer
        record`` (or ``ros2 bag record``) leaves when it is killed before it finishes. Each
        file is read up to its last complete chunk (:class:`~._mcap_codec.McapFile` in salvage
        mode), with a :class:`BagWarning` saying so; ``ros2 bag reindex`` is rosbag2's tool
        for the same situation."""
        names = unfinished_files(self.path)
        lost = 0
        for name in names:
            try:
                mcap = codec.McapFile(self.path / name, salvage=True)
            except (codec.CorruptMcap, OSError) as exc:
                raise BagError(f"{self.path / name}: cannot read bag: "
                               f"{describe_error(exc)}") from None
            self._files.append(mcap)
            lost += mcap.salvaged_tail
        counts: dict[tuple[str, str], int] = defaultdict(int)
        for mcap in self._files:
            for c in mcap.channels.values():
                counts[(c.topic, c.msgtype)] += mcap.counts.get(c.id, 0)
        self.topics = topic_infos((t, m, n) for (t, m), n in counts.items())
        self.message_count = sum(m.message_count for m in self._files)
        if not self.message_count:
            raise BagError(f"{self.path}: no metadata.yaml and no complete chunk in "
                           f"{', '.join(names)} (a recording killed before its first chunk, "
                           "or not a bag)")
        have = [m for m in self._files if m.message_count]
        self.start_ns = min((m.start_ns for m in have), default=0)
        self.end_ns = max((m.end_ns for m in have), default=0)
        info = rosbag2_record(self._files[0]) if self._files else {}
        self.custom_data = custom_data_of(info)
        warnings.warn(
            f"{self.path}: no metadata.yaml (a recorder that did not finish): read "
            f"{', '.join(names)} up to the last complete chunk, {self.message_count} "
            f"message(s)" + (f"; {lost} byte(s) of a cut-off chunk at the end skipped"
                             if lost else ""),
            BagWarning, stacklevel=3)

    def _decompressed(self, src: Path) -> Path:
        """A file-compressed storage file (``x.mcap.zstd``), decompressed to a temporary."""
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="drift_observer_bag.")
        dst = Path(self._tmp.name) / (src.stem if src.suffix == ".zstd" else src.name)
        try:
            codec.decompress_stream(src, dst)
        except (codec.CorruptMcap, DriftObserverError) as exc:
            raise BagError(f"{self.path}: {exc}") from None
        return dst

    def _open_file(self, path: Path, name: str | None = None) -> codec.McapFile:
        label = self.path if name is None else self.path / name
        try:
            mcap = codec.McapFile(path)
        except (codec.CorruptMcap, OSError, DriftObserverError) as exc:
            raise BagError(f"{label}: cannot read bag: {describe_error(exc)}") from None
        self._files.append(mcap)
        return mcap

    def _warn_unlisted(self, meta: Metadata) -> None:
        listed = set(meta.files)
        extra = sorted(
            p.name for p in self.path.iterdir()
            if p.is_file() and p.name not in listed
            and (p.name.endswith(".mcap") or p.name.endswith(".mcap.zstd"))
        )
        if extra:
            warnings.warn(
                f"{self.path}: {', '.join(extra)} {'is' if len(extra) == 1 else 'are'} in the "
                "bag directory but not listed in metadata.yaml: not read (a split bag with "
                "incomplete metadata?)",
                BagWarning,
                stacklevel=4,
            )

    def close(self) -> None:
        """Close the bag (idempotent)."""
        files, self._files = self._files, []
        for f in files:
            f.close()
        if self._sqlite is not None:
            with contextlib.suppress(ReaderError):
                self._sqlite.close()
            self._sqlite = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Bag:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------- validation

    def resolve(self, topic: str) -> str | None:
        """The bag's name of ``topic``, or None if the bag has no such topic.

        ``x`` and ``/x`` are the same topic (a relative name, as our command line takes
        them, matches the fully qualified name ``ros2 bag record`` writes, and vice versa);
        if the bag has both, the exact name is preferred.
        """
        if topic in self.topics:
            return topic
        return bag_topic(topic, self.topics)

    def require(self, topics: Iterable[str], msgtype: str = FLOAT64) -> None:
        """Raise :class:`BagError` unless each topic exists with ``msgtype`` and messages
        (names as in :meth:`resolve`)."""
        if self.message_count == 0:
            raise BagError(f"{self.path}: the bag is empty (no messages)")
        for name in topics:
            real = self.resolve(name)
            if real is None:
                have = ", ".join(sorted(self.topics)) or "none"
                raise BagError(f"{self.path}: no topic '{name}' (topics: {have})")
            info = self.topics[real]
            if info.msgtype != msgtype:
                raise BagError(
                    f"{self.path}: topic '{real}' has {info.describe_type()}, "
                    f"expected {msgtype}"
                )
            if info.count == 0:
                raise BagError(f"{self.path}: topic '{real}' has no messages")

    def has(self, topic: str, msgtype: str = FLOAT64) -> bool:
        """True if ``topic`` (see :meth:`resolve`) exists with ``msgtype`` and messages."""
        real = self.resolve(topic)
        info = None if real is None else self.topics[real]
        return info is not None and info.msgtype == msgtype and info.count > 0

    def float64_topics(self) -> list[str]:
        """Names of the bag's std_msgs/Float64 topics."""
        return [n for n, i in self.topics.items() if i.msgtype == FLOAT64]

    # ------------------------------------------------------------- iteration

    def chunks(
        self, topics: Sequence[str], min_messages: int = 100_000
    ) -> Iterator[BagChunk]:
        """Messages of ``topics`` (Float64, see :meth:`require`) in chunks of about
        ``min_messages`` or more, each topic's series in log-time order.

        The chunks' series are keyed by the names given (matched as in :meth:`resolve`); a
        topic the bag does not have gives empty series.

        Raises :class:`BagError` on corrupt data, on a topic whose log times go backwards
        in recording order and on log times a ROS time cannot hold (``>= 2^63`` ns).
        """
        real = {name: self.resolve(name) or name for name in topics}
        wanted = set(real.values())
        for name in sorted(wanted):
            info = self.topics.get(name)
            if info is not None and info.msgtype != FLOAT64:
                raise BagError(
                    f"{self.path}: topic '{name}' has {info.describe_type()}, "
                    f"expected {FLOAT64}"
                )
        last_t: dict[str, int] = {}
        acc: dict[str, list[Series]] = {n: [] for n in wanted}
        count = 0
        for part, watermark in self._parts(sorted(wanted), min_messages):
            for name, s in part.items():
                if s.t_ns.size == 0:
                    continue
                prev = last_t.get(name)
                if (prev is not None and int(s.t_ns[0]) < prev) or bool(
                    np.any(s.t_ns[1:] < s.t_ns[:-1])
                ):
                    raise BagError(
                        f"{self.path}: timestamps of topic '{name}' are not monotonic"
                        " (they go backwards in recording order)"
                    )
                last_t[name] = int(s.t_ns[-1])
                acc[name].append(s)
                count += s.t_ns.size
            if watermark is None or count >= min_messages:
                merged = {n: concat_series(v) for n, v in acc.items()}
                yield BagChunk({n: merged[r] for n, r in real.items()}, watermark)
                acc = {n: [] for n in wanted}
                count = 0

    def _parts(
        self, names: list[str], min_messages: int
    ) -> Iterator[tuple[dict[str, Series], int | None]]:
        if self._sqlite is not None:
            try:
                yield from _sqlite_parts(self._sqlite, names, min_messages)
            except (ReaderError, OSError, ValueError, KeyError, struct.error) as exc:
                raise BagError(f"{self.path}: corrupt bag data: {describe_error(exc)}") from None
            return
        # One part per chunk (or per unindexed file), in recording order: file by file.
        plan: list[tuple[codec.McapFile, int | None, int, dict[int, str]]] = []
        for mcap in self._files:
            cids = {c.id: c.topic for c in mcap.channels.values()
                    if c.topic in names and c.msgtype == FLOAT64}
            if not cids:
                continue
            if mcap.indexed:
                plan += [(mcap, i, t0, cids) for i, t0 in mcap.chunk_plan(set(cids))]
            else:
                plan.append((mcap, None, mcap.start_ns, cids))
        suffix_min = [p[2] for p in plan]
        for i in range(len(suffix_min) - 2, -1, -1):
            suffix_min[i] = min(suffix_min[i], suffix_min[i + 1])
        if not plan:
            yield {n: empty_series() for n in names}, None
        for i, (mcap, index, _, cids) in enumerate(plan):
            watermark = suffix_min[i + 1] if i + 1 < len(plan) else None
            try:
                msgs = (mcap.read_unindexed(set(cids)) if index is None
                        else mcap.read_chunk(index, set(cids)))
                part = self._decode(msgs, cids, names)
            except codec.CorruptMcap as exc:
                raise BagError(f"{self.path}: corrupt bag data: {exc}") from None
            yield part, watermark

    def _decode(
        self, msgs: codec.ChunkMessages, cids: dict[int, str], names: list[str]
    ) -> dict[str, Series]:
        out: dict[str, list[Series]] = defaultdict(list)
        for cid, topic in cids.items():
            t, values = msgs.records(cid)
            if t.size == 0:
                continue
            if int(t.max()) > MAX_LOG_TIME:
                bad = int(t.max())
                raise BagError(
                    f"{self.path}: topic '{topic}' has a log time of {bad} ns, beyond the "
                    f"largest ROS time ({MAX_LOG_TIME} ns, the year 2262)"
                )
            if values is None or self._message_compression:
                raw = msgs.payloads(cid)
                if self._message_compression:
                    raw = [codec.decompress_payload(p) for p in raw]
                values = _decode_float64(raw)
            out[topic].append(Series(t.astype(np.int64), values))
        result: dict[str, Series] = {}
        for name in names:
            parts = out.get(name, [])
            s = concat_series(parts)
            if len(parts) > 1:  # several channels of one topic: merge by time
                order = np.argsort(s.t_ns, kind="stable")
                s = Series(s.t_ns[order], s.values[order])
            result[name] = s
        return result

    def series(self, topic: str) -> Series:
        """All messages of one Float64 topic (name matched as in :meth:`resolve`)."""
        self.require([topic])
        parts = [c.series[topic] for c in self.chunks([topic])]
        return concat_series(parts)

    def messages(self, topic: str, msgtype: str) -> list[tuple[int, Any]]:
        """All messages of a topic of another type, deserialised (rosbags' iterator and the
        Jazzy typestore; for the few messages of e.g. ``nox/drift_map``), as
        ``(log time ns, message)`` in log-time order. No topic: an empty list.

        Raises :class:`BagError` if the topic has another type or its data are corrupt.
        """
        real = self.resolve(topic)
        if real is None:
            return []
        info = self.topics[real]
        if info.msgtype != msgtype:
            raise BagError(
                f"{self.path}: topic '{real}' has type {info.msgtype}, expected {msgtype}"
            )
        ts = typestore()
        out: list[tuple[int, Any]] = []
        try:
            if self._sqlite is not None:
                conns = [c for c in self._sqlite.connections if c.topic == real]
                out = [(int(t), ts.deserialize_cdr(bytes(data), msgtype))
                       for _, t, data in self._sqlite.messages(connections=conns)]
                return out
            for mcap in self._files:
                cids = {c.id for c in mcap.channels.values() if c.topic == real}
                if not cids:
                    continue
                parts = ([mcap.read_unindexed(cids)] if not mcap.indexed
                         else [mcap.read_chunk(i, cids) for i, _ in mcap.chunk_plan(cids)])
                for msgs in parts:
                    for cid in cids:
                        t, _ = msgs.records(cid)
                        raw = msgs.payloads(cid)
                        if self._message_compression:
                            raw = [codec.decompress_payload(p) for p in raw]
                        out += [(int(ti), ts.deserialize_cdr(p, msgtype))
                                for ti, p in zip(t.tolist(), raw)]
        except (codec.CorruptMcap, ReaderError, struct.error, ValueError, IndexError,
                KeyError, TypeError) as exc:
            raise BagError(f"{self.path}: corrupt data on '{real}': "
                           f"{describe_error(exc)}") from None
        out.sort(key=lambda m: m[0])
        return out


def _decode_float64(payloads: list[bytes]) -> FloatArray:
    """Values of CDR Float64 payloads; fast path for little-endian, typestore otherwise."""
    if all(len(p) == codec.F64_PAYLOAD and p[:2] == codec.CDR_LE for p in payloads):
        buf = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(-1, codec.F64_PAYLOAD)
        return np.ascontiguousarray(buf[:, 4:]).view("<f8").ravel().astype(np.float64)
    ts = typestore()
    try:
        return np.fromiter(
            (float(getattr(ts.deserialize_cdr(p, FLOAT64), "data")) for p in payloads),  # noqa: B009
            dtype=np.float64, count=len(payloads),
        )
    except (struct.error, ValueError, IndexError) as exc:
        raise codec.CorruptMcap(f"a message is not a std_msgs/msg/Float64 ({exc})") from None


def _sqlite_parts(
    reader: Reader, names: list[str], min_messages: int
) -> Iterator[tuple[dict[str, Series], int | None]]:
    """SQLite storage: rosbags' (time-ordered) message iterator."""
    conns = [c for c in reader.connections if c.topic in names and c.msgtype == FLOAT64]
    topic_of = {c.id: c.topic for c in conns}

    def flush(buf: dict[str, tuple[list[int], list[bytes]]]) -> dict[str, Series]:
        out = {}
        for n, (t, d) in buf.items():
            try:
                out[n] = Series(np.asarray(t, dtype=np.int64), _decode_float64(d)) if t \
                    else empty_series()
            except codec.CorruptMcap as exc:
                raise ValueError(str(exc)) from None
        return out

    buf: dict[str, tuple[list[int], list[bytes]]] = {n: ([], []) for n in names}
    n = 0
    last = 0
    if conns:
        for conn, t, data in reader.messages(connections=conns):
            if n >= min_messages and t > last:
                yield flush(buf), t
                buf = {k: ([], []) for k in names}
                n = 0
            tl, dl = buf[topic_of[conn.id]]
            tl.append(t)
            dl.append(bytes(data))
            n += 1
            last = t
    yield flush(buf), None


def open_bag(path: str | os.PathLike[str]) -> Bag:
    """Open a bag for reading; raises :class:`BagError` with a one-line reason."""
    return Bag(path)


def read_series(path: str | os.PathLike[str], topic: str) -> Series:
    """``(t_ns, values)`` of one std_msgs/Float64 topic of a bag."""
    with open_bag(path) as bag:
        return bag.series(topic)


def read_custom_data(path: str | os.PathLike[str]) -> dict[str, str]:
    """The bag's rosbag2 ``custom_data`` (empty if none)."""
    with open_bag(path) as bag:
        return dict(bag.custom_data)


def read_scenario(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The scenario a synthetic bag records (see :mod:`drift_observer.tools.synth`), or None."""
    text = read_custom_data(path).get(SCENARIO_KEY)
    if text is None:
        return None
    try:
        doc = parse_json(text, f"{path}: custom_data '{SCENARIO_KEY}'")
    except FileFormatError as exc:
        raise BagError(str(exc)) from None
    return doc if isinstance(doc, dict) else None

