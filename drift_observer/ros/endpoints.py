# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The node's endpoints as the ROS graph sees them: the QoS of the inputs, publishers and
subscriptions without QoS event callbacks, a Float64 in its serialized form for the 1 kHz
path, the graph check of the other nodes' endpoints that cannot match
(:func:`endpoint_mismatches`), the removal of rclpy's own /clock subscription, and the one
private rclpy call of the package (:func:`take_pending`)."""

from __future__ import annotations

import copy
import struct
from collections.abc import Sequence
from typing import Any

from rclpy.duration import Infinite
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
)
from rclpy.subscription import Subscription

from ..core.params import QOS_PARAM
from ..core.topics import CLOCK_TOPIC

__all__ = [
    "CLOCK_DEPTH",
    "INPUT_DEPTH",
    "NO_PUB_EVENTS",
    "NO_SUB_EVENTS",
    "SIM_INPUT_DEPTH",
    "drop_rclpy_clock_subscription",
    "endpoint_mismatches",
    "float64_cdr",
    "input_qos",
    "take_pending",
]

#: Depth of the input subscriptions' queues on the wall clock (a message is stamped when its
#: callback runs, so a backlog has no use).
INPUT_DEPTH = 10
#: ... and under sim time, where every message is stamped with the /clock value that arrived
#: before it, so a backlog is processed exactly: a keep-last queue of 10 lost messages
#: whenever the node fell ten messages behind (a loaded machine, the first steps), and live
#: then differed from replay. 1000 messages is 10 s of a 100 Hz input (a few tens of kB).
SIM_INPUT_DEPTH = 1000
#: No QoS event callbacks on the node's publishers and subscriptions. rclpy's defaults (an
#: incompatible-QoS and an incompatible-type warning) are two waitables per endpoint that the
#: executor walks in Python on every wake-up: at 1 kHz model input they took 14 % of a core
#: (52 -> 38 %) with the map off and 21 % with it on. The node finds the same mismatches in
#: the graph once a second instead (:func:`endpoint_mismatches`), and names the other node.
NO_PUB_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)
NO_SUB_EVENTS = SubscriptionEventCallbacks(use_default_callbacks=False)
#: :func:`float64_cdr`: the CDR little-endian encapsulation header (bytes 00 01 00 00) and a
#: double right after it (aligned: CDR aligns relative to the end of the header).
_CDR_LE = 0x0100
_F64_CDR = struct.Struct("<Id").pack
#: Depth of the node's own /clock subscription (sim time; best effort, so it matches both
#: best-effort and reliable clock publishers). Deep, so no update is lost while busy (a
#: lost update would stamp the input after it with the previous clock value).
CLOCK_DEPTH = 1000


def input_qos(reliability: str = "best_effort", depth: int = INPUT_DEPTH) -> QoSProfile:
    """QoS of the input subscriptions: keep last ``depth``, volatile, best effort or
    reliable. A best-effort subscription matches both best-effort and reliable publishers."""
    if reliability not in ("best_effort", "reliable"):
        raise ValueError(
            f"{QOS_PARAM} must be 'best_effort' or 'reliable', got {reliability!r}"
        )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=(
            ReliabilityPolicy.BEST_EFFORT
            if reliability == "best_effort"
            else ReliabilityPolicy.RELIABLE
        ),
        durability=DurabilityPolicy.VOLATILE,
    )



def drop_rclpy_clock_subscription(node: Node) -> None:
    """Sim time: remove the /clock subscription rclpy's TimeSource made (rclpy 7.1, Jazzy),
    so that only the node's own, validating one sees /clock. rclpy's raises out of the
    executor on an invalid message (sec < 0) and would end the node.

    Public API only (the node's subscriptions and their topics). The node sets its ROS
    clock from the valid /clock values itself. If a later rclpy no longer subscribes here,
    nothing is removed and nothing changes.
    """
    for sub in list(node.subscriptions):
        if sub.topic_name == CLOCK_TOPIC:
            node.destroy_subscription(sub)


def float64_cdr(value: float) -> bytes:
    """A ``std_msgs/Float64`` as its serialized form (CDR, little endian: the encapsulation
    header ``00 01 00 00`` and the double), what ``serialize_message(Float64(data=value))``
    gives. Published as is, it skips rclpy's conversion of a message object: 11.5 instead of
    17 µs of CPU a publish, on the 1 kHz path (``nox/estimate``, ``nox/estimate_map``)."""
    return _F64_CDR(_CDR_LE, value)


def _type_name(msg_type: Any) -> str:
    """``pkg/msg/Name`` of a generated message class, as the ROS graph names it."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


def _comparable(qos: QoSProfile) -> QoSProfile:
    """``qos`` as its endpoint runs with it, for ``qos_check_compatible``: unset durations
    (0: no deadline, lifespan or lease) as the graph reports them, infinite (an unset deadline
    against an infinite one reads as "subscription has a deadline, but publisher does not"),
    and the system-default liveliness as the middleware's, automatic (else a manual-liveliness
    peer, which cannot match, is only a warning)."""
    out = copy.copy(qos)
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        if getattr(out, name).nanoseconds == 0:
            setattr(out, name, Infinite)
    if out.liveliness == LivelinessPolicy.SYSTEM_DEFAULT:
        out.liveliness = LivelinessPolicy.AUTOMATIC
    return out


#: The node name the graph gives an endpoint whose node it does not know (yet, or a plain
#: DDS participant).
_UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"


def endpoint_mismatches(node: Node, inputs: Sequence[tuple[str, Any]],
                        outputs: Sequence[tuple[str, Any]]) -> list[str]:
    """The other nodes' publishers of ``inputs`` (subscriptions) and subscribers of ``outputs``
    (publishers) that cannot match them: another message type, or QoS that
    ``qos_check_compatible`` calls an error. Each entity comes with the topic it was created
    with (the graph query remaps it, as it remapped the entity's). One text per endpoint,
    naming the node, the topic and the reason (what rclpy's default incompatible-QoS/-type
    callbacks say, without the node's name, and at a cost per executor wake-up)."""
    found: list[str] = []
    for (name, ours), is_input in ([(e, True) for e in inputs]
                                   + [(e, False) for e in outputs]):
        topic = ours.topic_name
        want = _type_name(ours.msg_type)
        mine = _comparable(ours.qos_profile)
        if is_input:
            infos = node.get_publishers_info_by_topic(name)
            verb, gets = "publishes", "none of its messages reach this node"
        else:
            infos = node.get_subscriptions_info_by_topic(name)
            verb, gets = "subscribes to", "it gets none of this node's messages"
        for info in infos:
            if info.node_name == _UNKNOWN_NODE:
                who = "a DDS participant without a ROS node name"
            else:
                who = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
            if info.topic_type != want:
                why = f"as {info.topic_type}, not {want}"
            else:
                theirs = _comparable(info.qos_profile)
                compat, reason = qos_check_compatible(*((theirs, mine) if is_input
                                                        else (mine, theirs)))
                if compat != QoSCompatibility.ERROR:
                    continue
                why = f"with incompatible QoS ({reason.strip().rstrip(';')})"
            found.append(f"{who} {verb} {topic} {why}: {gets}")
    return found


def take_pending(sub: Subscription) -> list[tuple[Any, dict[str, int]]]:
    """Every message ``sub`` has received and the executor has not taken yet, with its info.

    The one private rclpy use of the package (checked against rclpy 7.1, ROS 2 Jazzy; see
    test_node_live.py): ``sub.handle.take_message``, what the executor itself calls. rclpy
    has no public "take everything pending"; the executor hands over one message per
    subscription and wait, in no particular order. If the call is missing (the adapter's
    check at activation: ``_drain`` false), the node processes each message as the executor
    hands it over (its reception time still orders a batch).
    """
    got: list[tuple[Any, dict[str, int]]] = []
    with sub.handle:
        while True:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return got
            got.append(taken)
