"""The vocabulary of bags: their errors, a topic's series, topic infos and the typestore.

Shared by reading (:mod:`.bag_reader`), writing (:mod:`.bag_writer`, :mod:`.live_bag`) and the
rosbag2 metadata (:mod:`.bag_metadata`); every name here is importable from :mod:`.bags`.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ..core.units import FloatArray, Int64Array
from ..errors import FileFormatError

if TYPE_CHECKING:  # the typestore is built (and rosbags.typesys imported) on first use
    from rosbags.typesys.store import Typestore

__all__ = [
    "FLOAT64_MULTI_ARRAY",
    "FLOAT64_SCHEMA",
    "MAX_LOG_TIME",
    "ROS_DISTRO",
    "SCENARIO_KEY",
    "BagChunk",
    "BagError",
    "BagWarning",
    "Series",
    "TopicInfo",
    "concat_series",
    "describe_error",
    "empty_series",
    "float64_multi_array",
    "topic_infos",
    "typestore",
]

#: custom_data key of a synthetic bag's scenario (JSON: parameters, true a, tau, drift).
SCENARIO_KEY = "drift_observer.scenario"
#: ``ros_distro`` of the bags we write.
ROS_DISTRO = "jazzy"
#: Largest log time a ROS time can hold (int64 ns, the year 2262).
MAX_LOG_TIME = 2**63 - 1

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


def empty_series() -> Series:
    """A series of no messages."""
    return Series(np.empty(0, np.int64), np.empty(0, np.float64))


def describe_error(exc: BaseException) -> str:
    """An exception as the one-line reason of a :class:`BagError`."""
    text = " ".join(str(a) for a in exc.args) if exc.args else type(exc).__name__
    return text.strip().rstrip(".") or type(exc).__name__


def topic_infos(entries: Iterable[tuple[str, str, int]]) -> dict[str, TopicInfo]:
    """:class:`TopicInfo` per topic name (sorted) of ``(name, type, count)`` entries (a topic
    may come several times: its counts add up, its types are collected)."""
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


def concat_series(parts: list[Series]) -> Series:
    """The series of ``parts`` one after the other (no copy for one part)."""
    if not parts:
        return empty_series()
    if len(parts) == 1:
        return parts[0]
    return Series(
        np.concatenate([p.t_ns for p in parts]), np.concatenate([p.values for p in parts])
    )

