"""The rosbag2 metadata of a bag: ``metadata.yaml`` read and checked, and written.

Reading (:func:`read_metadata`): what this package needs of a ``metadata.yaml`` of versions 1
to 9, checked field by field (one-line :class:`~.bag_types.BagError` otherwise); the copy
``ros2 bag record`` embeds in an MCAP file (:func:`rosbag2_record`). Writing
(:func:`metadata_document`, :func:`finish_mcap`, :func:`dump_metadata`): the version 9
document as ``ros2 bag record`` on Jazzy writes it, shared by
:class:`~.bag_writer.BagWriter` and :class:`~.live_bag.LiveBagWriter`; :func:`writer_library`
is the MCAP header's library of both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

from ..errors import DriftObserverError, FileFormatError
from . import _mcap_codec as codec
from .bag_qos import OfferedQos, qos_entries
from .bag_types import MAX_LOG_TIME, ROS_DISTRO, BagError
from .safe_read import dump_yaml, parse_yaml, read_yaml

__all__ = [
    "ROSBAG2_VERSION",
    "Metadata",
    "custom_data_of",
    "dump_metadata",
    "finish_mcap",
    "metadata_document",
    "read_metadata",
    "rosbag2_record",
    "writer_library",
]

#: The rosbag2 metadata version written (and the newest read).
ROSBAG2_VERSION = 9


@dataclass(frozen=True)
class Metadata:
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


def _need(d: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str,
          ctx: str = "") -> Any:
    """``d[key]``, which must be of ``kind`` (a bool is no int); :class:`BagError` naming
    ``where`` and the key (``ctx`` its path) otherwise."""
    if key not in d:
        raise BagError(f"{where}: '{ctx}{key}' is missing")
    v = d[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise BagError(f"{where}: '{ctx}{key}' has the wrong type ({v!r})")
    return v


def read_metadata(bagdir: Path) -> Metadata:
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
    ver = _need(info, "version", int, where)
    if not 1 <= ver <= ROSBAG2_VERSION:
        raise BagError(f"{where}: rosbag2 metadata version {ver} is not supported (1 to 9)")
    storage = _need(info, "storage_identifier", str, where)
    if storage not in ("mcap", "sqlite3"):
        raise BagError(f"{where}: storage '{storage}' is not supported (mcap, sqlite3)")
    files = _need(info, "relative_file_paths", list, where)
    if not all(isinstance(f, str) for f in files):
        raise BagError(f"{where}: 'relative_file_paths' must list file names")
    mode, fmt = _compression(info, where)
    topics = _topics(info, where)
    count, start, duration = _times(info, topics, where)
    custom = info.get("custom_data") or {}
    if not isinstance(custom, dict):
        raise BagError(f"{where}: 'custom_data' must be a mapping")
    return Metadata(
        version=ver, storage=storage, files=[PurePath(f).name for f in files],
        compression_mode=mode, compression_format=fmt, topics=topics, message_count=count,
        start_ns=start, duration_ns=duration,
        custom_data={str(k): str(v) for k, v in custom.items()},
    )


def _compression(info: Mapping[str, Any], where: str) -> tuple[str, str]:
    """The compression mode (``""``, ``file``, ``message``) and format (zstd) of a bag."""
    mode = str(info.get("compression_mode") or "").lower()
    fmt = str(info.get("compression_format") or "").lower()
    if mode in ("none",):
        mode = ""
    if mode not in ("", "file", "message"):
        raise BagError(f"{where}: compression mode '{mode}' is not supported")
    if mode and fmt != "zstd":
        raise BagError(f"{where}: compression format '{fmt}' is not supported (zstd)")
    return mode, fmt


def _topics(info: Mapping[str, Any], where: str) -> list[tuple[str, str, int, str]]:
    """``topics_with_message_count`` as (name, type, count, serialization format); CDR only."""
    topics = []
    for i, entry in enumerate(_need(info, "topics_with_message_count", list, where)):
        ctx = f"topics_with_message_count[{i}]."
        if not isinstance(entry, dict):
            raise BagError(f"{where}: '{ctx[:-1]}' is not a mapping")
        meta = _need(entry, "topic_metadata", dict, where, ctx)
        topics.append((
            _need(meta, "name", str, where, ctx + "topic_metadata."),
            _need(meta, "type", str, where, ctx + "topic_metadata."),
            _need(entry, "message_count", int, where, ctx),
            str(meta.get("serialization_format", "cdr")),
        ))
    odd = sorted({t[3] for t in topics} - {"cdr"})
    if odd:
        raise BagError(f"{where}: serialization format {', '.join(odd)} is not supported (cdr)")
    return topics


def _times(info: Mapping[str, Any], topics: list[tuple[str, str, int, str]], where: str
           ) -> tuple[int, int, int]:
    """The message count, starting time and duration (ns), each (and every topic's count)
    within what a ROS time can hold."""
    count = _need(info, "message_count", int, where)
    start = _need(_need(info, "starting_time", dict, where), "nanoseconds_since_epoch", int,
                  where, "starting_time.")
    duration = _need(_need(info, "duration", dict, where), "nanoseconds", int, where,
                     "duration.")
    for label, v in (("message_count", count), ("starting_time", start),
                     ("duration", duration), *((f"message_count of '{t[0]}'", t[2])
                                                for t in topics)):
        if not 0 <= v <= MAX_LOG_TIME:
            raise BagError(f"{where}: {label} {v} is out of range [0, 2^63)")
    if start + duration > MAX_LOG_TIME:
        raise BagError(f"{where}: starting_time + duration is beyond the largest ROS time")
    return count, start, duration


def finish_mcap(mcap: Any, file_name: str, topics: list[tuple[str, str, int, str]],
                custom: dict[str, str],
                qos: Mapping[str, Sequence[OfferedQos]] | None = None) -> dict[str, Any]:
    """Embed the rosbag2 metadata document in ``mcap`` (as ``ros2 bag record`` does), write
    its summary, and return the document for ``metadata.yaml``. ``topics`` are
    ``(name, type digest, message count, type)``; ``qos`` the publishers' offered QoS by
    topic name (none for a topic not in it)."""
    n = sum(t[2] for t in topics)
    t0 = mcap.start_ns if n else 0
    dur = mcap.end_ns - t0 if n else 0
    doc = metadata_document([(file_name, t0, dur, n)], topics, custom, qos)
    mcap.add_metadata("rosbag2", {"serialized_metadata": dump_metadata(doc)})
    mcap.finish()
    return doc


def metadata_document(
    files: list[tuple[str, int, int, int]],
    topics: list[tuple[str, str, int, str]],
    custom_data: Mapping[str, str],
    qos: Mapping[str, Sequence[OfferedQos]] | None = None,
) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a version 9 MCAP bag, keys in rosbag2's order.

    ``files``: (name, start ns, duration ns, messages); ``topics``: (name, type hash, count,
    message type); ``qos``: the publishers' offered QoS by topic name
    (:func:`~.bag_qos.qos_entries`; ``[]`` for a topic not in it).
    """
    offered = qos or {}
    count = sum(f[3] for f in files)
    start = min((f[1] for f in files if f[3]), default=0)
    end = max((f[1] + f[2] for f in files if f[3]), default=0)
    return {
        "version": ROSBAG2_VERSION,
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
                    "offered_qos_profiles": qos_entries(offered.get(name, ())),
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


def dump_metadata(doc: Mapping[str, Any]) -> str:
    """A metadata document as YAML text, keys in the order given (as rosbag2 writes it)."""
    return dump_yaml(dict(doc), sort_keys=False, default_flow_style=False, width=1000)


def rosbag2_record(mcap: codec.McapFile) -> dict[str, Any]:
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


def custom_data_of(info: Mapping[str, Any]) -> dict[str, str]:
    """The ``custom_data`` of a metadata mapping as strings (empty if none)."""
    custom = info.get("custom_data")
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def writer_library() -> str:
    """The MCAP header's library: this package and its version (``__version__``, which
    ``test_install`` checks against the installed distribution's)."""
    from .. import __version__

    return f"drift_observer-{__version__}"

