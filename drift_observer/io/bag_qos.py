"""The publishers' offered QoS of a recorded topic, as rosbag2 (ROS 2 Jazzy) stores it.

``ros2 bag record`` stores, for each topic, the QoS profile every publisher offered when the
topic was subscribed; ``ros2 bag play`` offers them again (one profile if all publishers
agree on reliability, durability, deadline and liveliness). This module owns their two
serialisations, checked against rosbag2's Jazzy sources:

- ``rosbag2_storage/src/rosbag2_storage/qos.cpp`` (``convert<rclcpp::QoS>::encode`` at
  metadata version 9): keys ``history``, ``depth``, ``reliability``, ``durability``,
  ``deadline``, ``lifespan``, ``liveliness``, ``liveliness_lease_duration``,
  ``avoid_ros_namespace_conventions`` in that order; policies as the strings of rmw's
  ``rmw_qos_*_policy_to_str`` (``unknown`` for the UNKNOWN value); durations as
  ``rmw_time_t`` ``{sec, nsec}`` (infinite is ``RMW_DURATION_INFINITE``,
  ``{9223372036, 854775807}``).
- ``metadata.yaml`` (``yaml.hpp``, ``convert<TopicMetadata>::encode``, version 9): the
  profiles as a YAML sequence of those mappings (:func:`qos_entries`).
- the MCAP channel's ``offered_qos_profiles`` metadata (``rosbag2_storage_mcap``
  ``mcap_storage.cpp``: ``serialize_rclcpp_qos_vector``, i.e. yaml-cpp's ``YAML::Dump`` of
  that sequence, no final newline; ``[]`` for none) (:func:`channel_qos_text`).

The policies are rmw's enum values (``rmw/types.h``, the values of rclpy's
``HistoryPolicy`` etc.), so this module needs no ROS import.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["OfferedQos", "channel_qos_text", "qos_entries", "qos_entry"]

# rmw/types.h (Jazzy) enum value -> rmw_qos_*_policy_to_str (rmw/src/qos_string_conversions.c)
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 3: "manual_by_topic", 5: "best_available"}
_NS_PER_S = 1_000_000_000
#: The largest rmw duration (ns), RMW_DURATION_INFINITE; longer ones are written as it.
_INFINITE_NS = 9_223_372_036_854_775_807


@dataclass(frozen=True)
class OfferedQos:
    """One publisher's offered QoS: policies as rmw enum values, durations in ns."""

    history: int
    depth: int
    reliability: int
    durability: int
    deadline_ns: int
    lifespan_ns: int
    liveliness: int
    liveliness_lease_duration_ns: int
    avoid_ros_namespace_conventions: bool


def _time(ns: int) -> dict[str, int]:
    """An ``rmw_time_t`` as rosbag2 encodes it (``convert<rmw_time_t>::encode``)."""
    sec, nsec = divmod(min(max(int(ns), 0), _INFINITE_NS), _NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def qos_entry(q: OfferedQos) -> dict[str, Any]:
    """One profile as ``convert<rclcpp::QoS>::encode`` (version 9) writes it, keys in order."""
    return {
        "history": _HISTORY.get(int(q.history), "unknown"),
        "depth": int(q.depth),
        "reliability": _RELIABILITY.get(int(q.reliability), "unknown"),
        "durability": _DURABILITY.get(int(q.durability), "unknown"),
        "deadline": _time(q.deadline_ns),
        "lifespan": _time(q.lifespan_ns),
        "liveliness": _LIVELINESS.get(int(q.liveliness), "unknown"),
        "liveliness_lease_duration": _time(q.liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(q.avoid_ros_namespace_conventions),
    }


def qos_entries(profiles: Sequence[OfferedQos]) -> list[dict[str, Any]]:
    """``offered_qos_profiles`` of a topic in ``metadata.yaml`` (a sequence, version 9)."""
    return [qos_entry(q) for q in profiles]


def _scalar(v: object) -> str:
    return ("true" if v else "false") if isinstance(v, bool) else str(v)


def channel_qos_text(profiles: Sequence[OfferedQos]) -> str:
    """The MCAP channel's ``offered_qos_profiles``: ``YAML::Dump`` of the sequence, as
    yaml-cpp emits it (block style, two-space indents, no final newline; ``[]`` if empty)."""
    if not profiles:
        return "[]"
    lines: list[str] = []
    for entry in qos_entries(profiles):
        for i, (key, value) in enumerate(entry.items()):
            lead = "- " if i == 0 else "  "
            if isinstance(value, dict):
                lines.append(f"{lead}{key}:")
                lines += [f"    {k}: {_scalar(v)}" for k, v in value.items()]
            else:
                lines.append(f"{lead}{key}: {_scalar(value)}")
    return "\n".join(lines)
