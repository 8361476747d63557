"""The one table of topics: names (relative, so namespaces and remaps apply), types, units;
the name a bag records a topic under, and when two names are the same topic.

Every module that names a topic takes it from here: the node, replay, synth, play, plot,
identify, tune, the demo and the MDF/CSV converters (docs/node.md). The node's own names
stay relative (``nox/model``), so a namespace or a remap applies; every bag the package writes
names its topics fully qualified (:func:`recorded_name`: ``/nox/model``, as ``ros2 bag record``
does), so a viewer's layout, which takes a channel's topic verbatim, finds them. Readers take
both forms (:func:`same_topic`, :func:`bag_topic`): bags written before are read as they were.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import NamedTuple

__all__ = [
    "ALIGNED_TOPIC",
    "CLOCK_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "DIAGNOSTIC_ARRAY",
    "DRIFT_MAP_TOPIC",
    "DRIFT_STD_TOPIC",
    "DRIFT_TOPIC",
    "ESTIMATE_MAP_TOPIC",
    "ESTIMATE_TOPIC",
    "FLOAT64",
    "FLOAT64_MULTI_ARRAY",
    "FUEL_TOPIC",
    "MODEL_TOPIC",
    "SENSOR_TOPIC",
    "SPEED_TOPIC",
    "TOPICS",
    "TRUE_DRIFT_TOPIC",
    "TRUTH_TOPIC",
    "Topic",
    "bag_topic",
    "find_topic",
    "is_topic_name",
    "recorded_name",
    "same_topic",
]

FLOAT64 = "std_msgs/msg/Float64"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

# Inputs.
MODEL_TOPIC = "nox/model"
SENSOR_TOPIC = "nox/sensor"
SPEED_TOPIC = "engine/speed"
FUEL_TOPIC = "engine/fuel_mass"
# Outputs.
ESTIMATE_TOPIC = "nox/estimate"
DRIFT_TOPIC = "nox/drift"
ALIGNED_TOPIC = "nox/estimate_aligned"
DRIFT_STD_TOPIC = "nox/drift_std"
ESTIMATE_MAP_TOPIC = "nox/estimate_map"
DRIFT_MAP_TOPIC = "nox/drift_map"
# Ground truth in synthetic bags.
TRUTH_TOPIC = "nox/truth"
TRUE_DRIFT_TOPIC = "nox/true_drift"
# Absolute names of the ROS graph.
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"


class Topic(NamedTuple):
    """A topic of the package: relative name, message type, unit and what it carries."""

    name: str
    type: str
    unit: str
    description: str


#: Every data topic, inputs first.
TOPICS: tuple[Topic, ...] = (
    Topic(MODEL_TOPIC, FLOAT64, "ppm", "NOx model output m (fast, drifting)"),
    Topic(SENSOR_TOPIC, FLOAT64, "ppm", "NOx sensor measurement y (lagged, delayed)"),
    Topic(SPEED_TOPIC, FLOAT64, "rpm", "engine speed n (operating point)"),
    Topic(FUEL_TOPIC, FLOAT64, "mg/stroke", "injected fuel mass m_f (operating point)"),
    Topic(ESTIMATE_TOPIC, FLOAT64, "ppm", "causal estimate m + drift"),
    Topic(DRIFT_TOPIC, FLOAT64, "ppm", "drift estimate (theta)"),
    Topic(ALIGNED_TOPIC, FLOAT64, "ppm", "aligned estimate m[k-d] + drift (eq. 26)"),
    Topic(DRIFT_STD_TOPIC, FLOAT64, "ppm", "standard deviation of the drift estimate"),
    Topic(ESTIMATE_MAP_TOPIC, FLOAT64, "ppm", "causal estimate m + drift map at the op. point"),
    Topic(DRIFT_MAP_TOPIC, FLOAT64_MULTI_ARRAY, "ppm", "drift map values, speed-major"),
    Topic(TRUTH_TOPIC, FLOAT64, "ppm", "true NOx (synthetic benches)"),
    Topic(TRUE_DRIFT_TOPIC, FLOAT64, "ppm", "true drift (synthetic benches)"),
)


def recorded_name(name: str, namespace: str = "") -> str:
    """The fully qualified name of topic ``name``, as rosbag2 records it: a relative name is
    resolved in ``namespace`` (``nox/model`` -> ``/nox/model``; in ``bench1`` ->
    ``/bench1/nox/model``), an absolute one is kept (``/diagnostics``), as ROS resolves
    names. Every topic of a bag the package writes is named so."""
    if name.startswith("/"):
        return name
    ns = namespace.strip("/")
    return f"/{ns}/{name}" if ns else f"/{name}"


def same_topic(a: str, b: str) -> bool:
    """True if ``a`` and ``b`` name the same topic: ``x`` and ``/x`` alike (a bag written
    before names its topics relative, ``ros2 bag record`` fully qualified)."""
    return recorded_name(a) == recorded_name(b)


def bag_topic(topic: str, names: Iterable[str]) -> str | None:
    """The name in ``names`` (a bag's topics) of ``topic`` (:func:`same_topic`), or None;
    the exact name is preferred when a bag has both forms."""
    found = None
    for name in names:
        if name == topic:
            return name
        if found is None and same_topic(name, topic):
            found = name
    return found


def find_topic(topic: str) -> Topic | None:
    """The package topic ``topic`` names (``x``, ``/x``, ``/ns/x`` alike), or None."""
    name = recorded_name(topic)
    for t in TOPICS:
        if name.endswith(recorded_name(t.name)):
            return t
    return None


_TOPIC_NAME = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)+")


def is_topic_name(name: str) -> bool:
    """True for a ROS topic name with a namespace (``nox/estimate``, ``/bench/nox/drift``):
    how ``export`` names its channels, so ``convert`` carries such channels as topics."""
    return _TOPIC_NAME.fullmatch(name) is not None
