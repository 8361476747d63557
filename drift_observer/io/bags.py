"""Bag I/O: rosbag2 directories (metadata.yaml + .mcap) and bare ``.mcap`` files.

Reading (:func:`open_bag`, :func:`read_series`, :meth:`Bag.chunks`): the rosbag2 metadata
(``metadata.yaml``, versions 1 to 9) is read here; MCAP storage is read through the official
``mcap`` library (:mod:`._mcap_codec` adds the bulk decoding of ``std_msgs/Float64``); SQLite
storage goes through rosbags' public :class:`~rosbags.rosbag2.Reader`. Payloads other than
little-endian CDR Float64 are decoded by rosbags' ``ROS2_JAZZY`` typestore. Iteration is
chunked (one MCAP chunk at a time), so memory stays flat in bag length.

One rule for the order of the data, whatever the compression: every topic's log times must
not go backwards in recording order (the order ``ros2 bag record`` wrote the messages, which
is their arrival order). Different topics may interleave in any way. A topic that goes
backwards is refused with one line, never silently re-sorted: in a bag of this package's
topics it means a clock that jumped, and replay must not invent an order the node never saw.
(SQLite storage is read in log-time order, which rosbags imposes.)

Writing (:class:`BagWriter`) is atomic: the bag is built in a temporary directory beside the
target and renamed into place only when complete; on any error, ``KeyboardInterrupt``,
SIGTERM or SIGHUP (:func:`~drift_observer.io.atomic.termination_guard`) nothing is left
behind. It writes rosbag2 version 9 (``metadata.yaml`` as ``ros2 bag record`` on Jazzy writes
it) with MCAP storage. Log times must be ``>= 0`` (MCAP stores unsigned nanoseconds since the
epoch); the bag names ``jazzy`` as its ROS distro (the typestore its messages follow).

Topic names: ``x`` and ``/x`` name the same topic (:meth:`Bag.resolve`). Our tools use
relative names (``nox/model``, like the node), while ``ros2 bag record`` stores fully
qualified ones (``/nox/model``); a name given to a reading method matches either form in the
bag, the exact one first if the bag has both.

Every failure on user input is a :class:`BagError`: one line, no traceback in the CLI.
Suspicious but readable bags (``.mcap`` files the metadata does not list) give a
:class:`BagWarning`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import struct
import tempfile
import warnings
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from types import TracebackType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import numpy.typing as npt

from ..core.topics import FLOAT64, MODEL_TOPIC, SENSOR_TOPIC, TRUTH_TOPIC, bag_topic, recorded_name
from ..core.units import FloatArray, Int64Array
from ..errors import DriftObserverError, FileFormatError
from . import _mcap_codec as codec
from .atomic import TerminationGuard, creating_temporary
from .safe_read import dump_yaml, parse_json, parse_yaml, read_yaml

if TYPE_CHECKING:  # the typestore is built (and rosbags.typesys imported) on first use
    from rosbags.rosbag2 import Reader
    from rosbags.typesys.store import Typestore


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

__all__ = [
    "FLOAT64",
    "FLOAT64_MULTI_ARRAY",
    "MAX_LOG_TIME",
    "MODEL_TOPIC",
    "ROS_DISTRO",
    "SCENARIO_KEY",
    "SENSOR_TOPIC",
    "TRUTH_TOPIC",
    "Bag",
    "BagChunk",
    "BagError",
    "BagWarning",
    "BagWriter",
    "Series",
    "TopicInfo",
    "float64_multi_array",
    "open_bag",
    "read_custom_data",
    "read_scenario",
    "read_series",
]

# FLOAT64 and the topic names are defined in core.topics; they stay importable from here
# for the modules that still take them from bags.

#: custom_data key of a synthetic bag's scenario (JSON: parameters, true a, tau, drift).
SCENARIO_KEY = "drift_observer.scenario"
#: ``ros_distro`` of the bags we write.
ROS_DISTRO = "jazzy"
#: Largest log time a ROS time can hold (int64 ns, the year 2262).
MAX_LOG_TIME = 2**63 - 1
_ROSBAG2_VERSION = 9

_TYPESTORE: Typestore | None = None


def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (created once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


#: The ros2msg schema text and RIHS01 type hash of std_msgs/msg/Float64, as the typestore
#: generates them (a test checks): a bag of Float64 topics is written without building it.
FLOAT64_SCHEMA = ("float64 data\n",
                  "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a")

#: std_msgs/msg/Float64MultiArray (``nox/drift_map``).
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"


def float64_multi_array(dims: Sequence[tuple[str, int, int]], data: Sequence[float]) -> Any:
    """A std_msgs/Float64MultiArray message (typestore class) with ``layout.dim`` from
    ``(label, size, stride)`` triples, ``data_offset`` 0."""
    types = typestore().types
    dim = types["std_msgs/msg/MultiArrayDimension"]
    layout = types["std_msgs/msg/MultiArrayLayout"]
    return types[FLOAT64_MULTI_ARRAY](
        layout=layout(dim=[dim(label=lab, size=n, stride=st) for lab, n, st in dims],
                      data_offset=0),
        data=np.asarray(data, dtype=np.float64),
    )


class BagError(FileFormatError):
    """A bag that cannot be read or written as asked (one-line message)."""


class BagWarning(UserWarning):
    """A bag that is read, but perhaps not as its author meant (e.g. files left out)."""


class Series(NamedTuple):
    """One topic's messages: log times (ns, int64, non-decreasing) and Float64 values."""

    t_ns: Int64Array
    values: FloatArray


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, message type(s) and message count.

    ``msgtype`` is None when the topic was recorded with more than one type; ``msgtypes``
    lists them all (sorted).
    """

    name: str
    msgtype: str | None
    count: int
    msgtypes: tuple[str, ...] = ()

    def describe_type(self) -> str:
        if self.msgtype is not None:
            return f"type {self.msgtype}"
        return f"{len(self.msgtypes)} types ({', '.join(self.msgtypes)})"


@dataclass(frozen=True)
class BagChunk:
    """Messages of the selected topics read together.

    ``watermark_ns``: every message still to come is stamped ``>= watermark_ns``; ``None`` on
    the last chunk.
    """

    series: dict[str, Series]
    watermark_ns: int | None


def _empty() -> Series:
    return Series(np.empty(0, np.int64), np.empty(0, np.float64))


def _describe(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) if exc.args else type(exc).__name__
    return text.strip().rstrip(".") or type(exc).__name__


def _topic_infos(entries: Iterable[tuple[str, str, int]]) -> dict[str, TopicInfo]:
    types: dict[str, set[str]] = defaultdict(set)
    counts: dict[str, int] = defaultdict(int)
    for name, msgtype, count in entries:
        types[name].add(msgtype)
        counts[name] += count
    out = {}
    for name in sorted(types):
        ts = tuple(sorted(types[name]))
        out[name] = TopicInfo(name, ts[0] if len(ts) == 1 else None, counts[name], ts)
    return out


# ----------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class _Metadata:
    """What this package needs of a rosbag2 ``metadata.yaml``."""

    version: int
    storage: str
    files: list[str]
    compression_mode: str
    compression_format: str
    topics: list[tuple[str, str, int, str]]  # name, type, count, serialization format
    message_count: int
    start_ns: int
    duration_ns: int
    custom_data: dict[str, str]


def _read_metadata(bagdir: Path) -> _Metadata:
    """Parse and check ``bagdir/metadata.yaml``; one-line :class:`BagError` otherwise."""
    path = bagdir / "metadata.yaml"
    where = f"{path}"
    try:  # regular file, capped, strict UTF-8, safe YAML (aliases, depth, integers)
        doc = read_yaml(path)
    except DriftObserverError as exc:
        raise BagError(str(exc)) from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{where}: not rosbag2 metadata (no 'rosbag2_bagfile_information')")

    def need(d: Mapping[str, Any], key: str, kind: type | tuple[type, ...], ctx: str = "") -> Any:
        if key not in d:
            raise BagError(f"{where}: '{ctx}{key}' is missing")
        v = d[key]
        if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
            raise BagError(f"{where}: '{ctx}{key}' has the wrong type ({v!r})")
        return v

    ver = need(info, "version", int)
    if not 1 <= ver <= _ROSBAG2_VERSION:
        raise BagError(f"{where}: rosbag2 metadata version {ver} is not supported (1 to 9)")
    storage = need(info, "storage_identifier", str)
    if storage not in ("mcap", "sqlite3"):
        raise BagError(f"{where}: storage '{storage}' is not supported (mcap, sqlite3)")
    files = need(info, "relative_file_paths", list)
    if not all(isinstance(f, str) for f in files):
        raise BagError(f"{where}: 'relative_file_paths' must list file names")
    mode = str(info.get("compression_mode") or "").lower()
    fmt = str(info.get("compression_format") or "").lower()
    if mode in ("none",):
        mode = ""
    if mode not in ("", "file", "message"):
        raise BagError(f"{where}: compression mode '{mode}' is not supported")
    if mode and fmt != "zstd":
        raise BagError(f"{where}: compression format '{fmt}' is not supported (zstd)")
    topics = []
    for i, entry in enumerate(need(info, "topics_with_message_count", list)):
        ctx = f"topics_with_message_count[{i}]."
        if not isinstance(entry, dict):
            raise BagError(f"{where}: '{ctx[:-1]}' is not a mapping")
        meta = need(entry, "topic_metadata", dict, ctx)
        topics.append((
            need(meta, "name", str, ctx + "topic_metadata."),
            need(meta, "type", str, ctx + "topic_metadata."),
            need(entry, "message_count", int, ctx),
            str(meta.get("serialization_format", "cdr")),
        ))
    odd = sorted({t[3] for t in topics} - {"cdr"})
    if odd:
        raise BagError(f"{where}: serialization format {', '.join(odd)} is not supported (cdr)")
    count = need(info, "message_count", int)
    start = need(need(info, "starting_time", dict), "nanoseconds_since_epoch", int,
                 "starting_time.")
    duration = need(need(info, "duration", dict), "nanoseconds", int, "duration.")
    for label, v in (("message_count", count), ("starting_time", start),
                     ("duration", duration), *((f"message_count of '{t[0]}'", t[2])
                                                for t in topics)):
        if not 0 <= v <= MAX_LOG_TIME:
            raise BagError(f"{where}: {label} {v} is out of range [0, 2^63)")
    if start + duration > MAX_LOG_TIME:
        raise BagError(f"{where}: starting_time + duration is beyond the largest ROS time")
    custom = info.get("custom_data") or {}
    if not isinstance(custom, dict):
        raise BagError(f"{where}: 'custom_data' must be a mapping")
    return _Metadata(
        version=ver, storage=storage, files=[PurePath(f).name for f in files],
        compression_mode=mode, compression_format=fmt, topics=topics, message_count=count,
        start_ns=start, duration_ns=duration,
        custom_data={str(k): str(v) for k, v in custom.items()},
    )


def _finish_mcap(mcap: Any, file_name: str, topics: list[tuple[str, str, int, str]],
                 custom: dict[str, str]) -> dict[str, Any]:
    """Embed the rosbag2 metadata document in ``mcap`` (as ``ros2 bag record`` does), write
    its summary, and return the document for ``metadata.yaml``. ``topics`` are
    ``(name, type digest, message count, type)``."""
    n = sum(t[2] for t in topics)
    t0 = mcap.start_ns if n else 0
    dur = mcap.end_ns - t0 if n else 0
    doc = _metadata_document([(file_name, t0, dur, n)], topics, custom)
    mcap.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(doc)})
    mcap.finish()
    return doc


def _metadata_document(
    files: list[tuple[str, int, int, int]],
    topics: list[tuple[str, str, int, str]],
    custom_data: Mapping[str, str],
) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a version 9 MCAP bag, keys in rosbag2's order.

    ``files``: (name, start ns, duration ns, messages); ``topics``: (name, type hash, count,
    message type).
    """
    count = sum(f[3] for f in files)
    start = min((f[1] for f in files if f[3]), default=0)
    end = max((f[1] + f[2] for f in files if f[3]), default=0)
    return {
        "version": _ROSBAG2_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": name,
                    "type": msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": [],
                    "type_description_hash": digest,
                },
                "message_count": n,
            }
            for name, digest, n, msgtype in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f[0] for f in files],
        "files": [
            {
                "path": name,
                "starting_time": {"nanoseconds_since_epoch": t0},
                "duration": {"nanoseconds": dur},
                "message_count": n,
            }
            for name, t0, dur, n in files
        ],
        "custom_data": dict(custom_data) or None,
        "ros_distro": ROS_DISTRO,
    }


def _dump_yaml(doc: Mapping[str, Any]) -> str:
    return dump_yaml(dict(doc), sort_keys=False, default_flow_style=False, width=1000)


# ----------------------------------------------------------------------------- reading


def _rosbag2_record(mcap: codec.McapFile) -> dict[str, Any]:
    """The bag metadata rosbag2 stores in an .mcap ('rosbag2' record), or {} if none."""
    text = mcap.metadata.get("rosbag2", {}).get("serialized_metadata")
    if not text:
        return {}
    try:
        doc = parse_yaml(text, "the rosbag2 record")
    except FileFormatError:  # the record is optional: unreadable means none
        return {}
    info = doc.get("rosbag2_bagfile_information", doc) if isinstance(doc, dict) else None
    return info if isinstance(info, dict) else {}


def _custom_data_of(info: Mapping[str, Any]) -> dict[str, str]:
    custom = info.get("custom_data")
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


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
        if not self.path.exists():
            raise BagError(f"{self.path}: no such file or directory")
        #: A bag directory without metadata.yaml read from its storage files (see
        #: :meth:`_open_unfinished`): a recorder that was killed.
        self.unfinished = False
        if self.path.is_dir():
            if not (self.path / "metadata.yaml").is_file():
                if not _unfinished_files(self.path):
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
        self.topics = _topic_infos(
            (c.topic, c.msgtype, mcap.counts.get(c.id, 0)) for c in mcap.channels.values()
        )
        self.message_count = mcap.message_count
        self.start_ns, self.end_ns = mcap.start_ns, mcap.end_ns
        info = _rosbag2_record(mcap)
        self.custom_data = _custom_data_of(info)
        # A storage file of a bag recorded with per-message compression.
        self._message_compression = str(info.get("compression_mode", "")).lower() == "message"

    def _open_directory(self) -> None:
        meta = _read_metadata(self.path)
        self._warn_unlisted(meta)
        self.topics = _topic_infos((t[0], t[1], t[2]) for t in meta.topics)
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
                raise BagError(f"{self.path}: cannot read bag: {_describe(exc)}") from None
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
        names = _unfinished_files(self.path)
        lost = 0
        for name in names:
            try:
                mcap = codec.McapFile(self.path / name, salvage=True)
            except (codec.CorruptMcap, OSError) as exc:
                raise BagError(f"{self.path / name}: cannot read bag: {_describe(exc)}") from None
            self._files.append(mcap)
            lost += mcap.salvaged_tail
        counts: dict[tuple[str, str], int] = defaultdict(int)
        for mcap in self._files:
            for c in mcap.channels.values():
                counts[(c.topic, c.msgtype)] += mcap.counts.get(c.id, 0)
        self.topics = _topic_infos((t, m, n) for (t, m), n in counts.items())
        self.message_count = sum(m.message_count for m in self._files)
        if not self.message_count:
            raise BagError(f"{self.path}: no metadata.yaml and no complete chunk in "
                           f"{', '.join(names)} (a recording killed before its first chunk, "
                           "or not a bag)")
        have = [m for m in self._files if m.message_count]
        self.start_ns = min((m.start_ns for m in have), default=0)
        self.end_ns = max((m.end_ns for m in have), default=0)
        info = _rosbag2_record(self._files[0]) if self._files else {}
        self.custom_data = _custom_data_of(info)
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
            raise BagError(f"{label}: cannot read bag: {_describe(exc)}") from None
        self._files.append(mcap)
        return mcap

    def _warn_unlisted(self, meta: _Metadata) -> None:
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
                merged = {n: _concat(v) for n, v in acc.items()}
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
                raise BagError(f"{self.path}: corrupt bag data: {_describe(exc)}") from None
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
            yield {n: _empty() for n in names}, None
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
            s = _concat(parts)
            if len(parts) > 1:  # several channels of one topic: merge by time
                order = np.argsort(s.t_ns, kind="stable")
                s = Series(s.t_ns[order], s.values[order])
            result[name] = s
        return result

    def series(self, topic: str) -> Series:
        """All messages of one Float64 topic (name matched as in :meth:`resolve`)."""
        self.require([topic])
        parts = [c.series[topic] for c in self.chunks([topic])]
        return _concat(parts)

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
            raise BagError(f"{self.path}: corrupt data on '{real}': {_describe(exc)}") from None
        out.sort(key=lambda m: m[0])
        return out


def _concat(parts: list[Series]) -> Series:
    if not parts:
        return _empty()
    if len(parts) == 1:
        return parts[0]
    return Series(
        np.concatenate([p.t_ns for p in parts]), np.concatenate([p.values for p in parts])
    )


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
                    else _empty()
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


# ----------------------------------------------------------------------------- writing


#: Files a rosbag2 directory may hold (storage files, compressed or not, SQLite journals).
_BAG_FILE_SUFFIXES = (".mcap", ".db3", ".zstd", ".db3-shm", ".db3-wal", ".db3-journal")


def _unfinished_files(path: Path) -> list[str]:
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


def _not_a_bag(path: Path) -> str | None:
    """Why ``path`` is not a bag that ``--force`` may replace (None: it is one).

    A bag is an MCAP file (by its magic bytes) or a directory of ``metadata.yaml`` and
    storage files only: anything else there (a results folder, a source tree) is refused,
    so that replacing OUT can never delete other work.
    """
    target = path.resolve()
    if target.is_file():
        with target.open("rb") as f:
            magic = f.read(len(codec.MAGIC))
        return None if magic == codec.MAGIC else "a file that is not MCAP"
    if target.is_dir():
        if not (target / "metadata.yaml").is_file():
            return "a directory without metadata.yaml"
        for entry in target.iterdir():
            if entry.name == "metadata.yaml":
                continue
            if entry.is_dir() or not entry.name.endswith(_BAG_FILE_SUFFIXES):
                return f"a directory that also holds {entry.name!r}"
        return None
    return "neither a file nor a directory"


def _library() -> str:
    """The MCAP header's library: this package and its version (``__version__``, which
    ``test_install`` checks against the installed distribution's)."""
    from .. import __version__

    return f"drift_observer-{__version__}"


class BagWriter:
    """Atomic writer of a rosbag2 directory (version 9, MCAP) or, for ``*.mcap``, one file.

    Messages are given per topic with :meth:`write` and written in global log-time order;
    ``upto_ns`` says which of them may be flushed (all messages given later are stamped at or
    after it). Use as a context manager: on normal exit the bag is completed and renamed to
    ``out``; on an exception (including ``KeyboardInterrupt``, and SIGTERM/SIGHUP, which
    raise :class:`~drift_observer.io.atomic.Terminated` while the writer is open) the
    temporary bag is removed. Without ``with``, call :meth:`commit` or :meth:`abort`.

    Args:
        out: the target path; must not exist unless ``overwrite``.
        overwrite: replace an existing ``out`` (only once the new bag is complete), which
            must be a bag itself (an MCAP file or a rosbag2 directory of nothing but its
            metadata and storage files): other content is refused, never deleted.
    """

    def __init__(self, out: str | os.PathLike[str], overwrite: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() or self.out.is_symlink():
            if not overwrite:
                raise BagError(f"{self.out} exists already (use --force to replace it)")
            why = _not_a_bag(self.out)
            if why is not None:
                raise BagError(f"{self.out} exists and is {why}: only a bag is replaced")
        parent = self.out.parent if str(self.out.parent) else Path(".")
        if not parent.is_dir():
            raise BagError(f"{self.out}: directory {parent} does not exist")
        self._overwrite = overwrite
        self._guard = TerminationGuard()
        self._tmp: Path | None = None
        self._mcap: codec.McapWriter | None = None
        self._done = False
        self._custom: dict[str, str] = {}
        self._channels: dict[str, int] = {}
        self._pending: dict[str, list[Series]] = {}
        self._types: dict[str, str] = {}  # topic -> message type
        self._raw: list[tuple[int, str, bytes]] = []  # queued messages of other types
        self._flushed_ns = -(2**63)
        self._schemas: dict[str, int] = {}  # message type -> schema id
        self._digests: dict[str, str] = {}
        try:
            with creating_temporary():
                self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".tmp",
                                                  dir=parent))
            name = self.out.stem if self.out.suffix == ".mcap" else self.out.name
            self._bagdir = self._tmp / name
            self._bagdir.mkdir()
            self._file = self._bagdir / f"{name}.mcap"
            self._mcap = codec.McapWriter(self._file, library=_library())
        except BaseException:
            self.abort()
            raise

    def __enter__(self) -> BagWriter:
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

    def set_custom_data(self, key: str, value: str) -> None:
        """Store ``key: value`` in the bag metadata's custom_data."""
        if not isinstance(key, str) or not isinstance(value, str):
            raise BagError(f"{self.out}: custom_data keys and values must be strings")
        self._custom[key] = value

    def add_topic(self, topic: str, msgtype: str = FLOAT64) -> None:
        """Declare a topic, std_msgs/Float64 unless ``msgtype`` says otherwise (channels
        appear in declaration order); other types are written with :meth:`write_messages`.
        Every topic is written fully qualified (``nox/model`` as ``/nox/model``)."""
        topic = recorded_name(topic)
        if topic in self._channels:
            return
        mcap = self._writer()
        schema = self._schemas.get(msgtype)
        if schema is None:
            if msgtype == FLOAT64:
                msgdef, self._digests[msgtype] = FLOAT64_SCHEMA
            else:
                ts = typestore()
                msgdef, _ = ts.generate_msgdef(msgtype, ros_version=2)
                self._digests[msgtype] = ts.hash_rihs01(msgtype)
            schema = self._schemas[msgtype] = mcap.add_schema(msgtype, "ros2msg",
                                                              msgdef.encode())
        self._channels[topic] = mcap.add_channel(topic, schema, {
            "offered_qos_profiles": "[]", "topic_type_hash": self._digests[msgtype],
        })
        self._types[topic] = msgtype
        if msgtype == FLOAT64:
            self._pending[topic] = []

    def write_messages(self, topic: str, t_ns: Sequence[int], msgs: Sequence[Any]) -> None:
        """Queue messages of a topic declared with another type than Float64 (e.g.
        std_msgs/Float64MultiArray), stamped ``t_ns``; they are serialised now and written
        with the Float64 messages in log-time order by the next flush of :meth:`write`."""
        topic = recorded_name(topic)
        msgtype = self._types.get(topic)
        if msgtype is None or msgtype == FLOAT64:
            raise BagError(f"{self.out}: topic '{topic}' was not declared with a message type "
                           "other than Float64")
        ts = typestore()
        for t, msg in zip(t_ns, msgs):
            if not 0 <= int(t) <= MAX_LOG_TIME:
                raise BagError(f"{self.out}: topic '{topic}': log time {int(t)} ns is outside "
                               "what a bag can hold")
            self._raw.append((int(t), topic, bytes(ts.serialize_cdr(msg, msgtype))))

    def _writer(self) -> codec.McapWriter:
        if self._mcap is None or self._done:
            raise BagError(f"{self.out}: the bag is already complete or discarded")
        return self._mcap

    def write(self, series: Mapping[str, Series], upto_ns: int | None = None) -> None:
        """Queue messages per topic; flush all queued ones stamped ``< upto_ns`` (None: all).

        Raises :class:`BagError` on a log time before the epoch (< 0: MCAP cannot hold it)
        and on messages older than ones already flushed.
        """
        for topic, s in series.items():
            if s.t_ns.size and int(s.t_ns.min()) < 0:
                raise BagError(f"{self.out}: topic '{topic}': log time {int(s.t_ns.min())} ns is "
                               "before 1970 (negative), a bag cannot hold it")
        for topic, s in series.items():
            self.add_topic(topic)
            if s.t_ns.size:
                self._pending[recorded_name(topic)].append(s)
        self._flush(upto_ns)

    def _flush(self, upto_ns: int | None) -> None:
        ts: list[Int64Array] = []
        vs: list[FloatArray] = []
        cs: list[npt.NDArray[np.uint16]] = []
        for topic, parts in self._pending.items():
            if not parts:
                continue
            s = _concat(parts)
            cut = s.t_ns.size if upto_ns is None else int(
                np.searchsorted(s.t_ns, upto_ns, side="left")
            )
            rest = Series(s.t_ns[cut:], s.values[cut:])
            self._pending[topic] = [rest] if rest.t_ns.size else []
            if cut:
                ts.append(s.t_ns[:cut])
                vs.append(s.values[:cut])
                cs.append(np.full(cut, self._channels[topic], dtype=np.uint16))
        raw: list[tuple[int, str, bytes]] = []
        if self._raw:
            self._raw.sort(key=lambda r: r[0])
            cut = len(self._raw) if upto_ns is None else sum(
                1 for r in self._raw if r[0] < upto_ns)
            raw, self._raw = self._raw[:cut], self._raw[cut:]
        if not ts and not raw:
            return
        t = np.concatenate(ts) if ts else np.empty(0, np.int64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        first = min(([int(t[0])] if t.size else []) + ([raw[0][0]] if raw else []))
        if first < self._flushed_ns:
            raise BagError(f"{self.out}: messages given out of time order (a message at "
                           f"{first} ns after one at {self._flushed_ns} ns was written)")
        mcap = self._writer()
        c = np.concatenate(cs)[order] if cs else np.empty(0, np.uint16)
        v = np.concatenate(vs)[order].astype(np.float64) if vs else np.empty(0)
        pos = 0
        for rt, topic, data in raw:  # few: interleaved by log time
            k = int(np.searchsorted(t, rt, side="right"))
            if k > pos:
                mcap.write_float64(c[pos:k], t[pos:k], v[pos:k])
            mcap.write_message(self._channels[topic], rt, data)
            pos = k
        if t.size > pos:
            mcap.write_float64(c[pos:], t[pos:], v[pos:])
        self._flushed_ns = max([self._flushed_ns, *([int(t[-1])] if t.size else []),
                                *([raw[-1][0]] if raw else [])])

    def _finish_storage(self) -> None:
        mcap = self._writer()
        counts = mcap.counts
        topics = [(topic, self._digests[self._types[topic]], counts.get(cid, 0),
                   self._types[topic]) for topic, cid in self._channels.items()]
        doc = _finish_mcap(mcap, self._file.name, topics, self._custom)
        if self.out.suffix != ".mcap":
            text = _dump_yaml({"rosbag2_bagfile_information": doc})
            (self._bagdir / "metadata.yaml").write_text(text, "utf8")

    def commit(self) -> None:
        """Flush, complete the bag and move it to ``out``."""
        if self._done:
            return
        try:
            self._flush(None)
            self._finish_storage()
            src = self._file if self.out.suffix == ".mcap" else self._bagdir
            assert self._tmp is not None
            old: Path | None = None
            if self._overwrite and (self.out.exists() or self.out.is_symlink()):
                old = self._tmp / "old"
                os.replace(self.out, old)
            try:
                os.replace(src, self.out)
            except BaseException:
                if old is not None:
                    os.replace(old, self.out)
                raise
            self._done = True
        except BaseException:
            self.abort()
            raise
        self._cleanup()

    def abort(self) -> None:
        """Discard everything written (idempotent)."""
        self._done = True
        if self._mcap is not None:
            self._mcap.abort()
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._guard.close()

