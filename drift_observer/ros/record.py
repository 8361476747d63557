# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""``drift-observer record OUT``: record live topics into a rosbag2 MCAP bag.

The stand-in for ``ros2 bag record -s mcap`` where rosbag2 is not installed (it is not on
PyPI). ``OUT`` is a new rosbag2 directory (``OUT/OUT_0.mcap`` and, when the recording ends,
``OUT/metadata.yaml``, version 9) that ``replay``, ``plot``, ``export`` and ``ros2 bag info``
read (:mod:`drift_observer.io.live_bag`).

Topics: by default every input and output of the node (the table of
:mod:`drift_observer.core.topics`: ``nox/model``, ``nox/sensor``, ``engine/speed``,
``engine/fuel_mass``, ``nox/estimate``, ``nox/drift``, ``nox/estimate_aligned``,
``nox/drift_std``, ``nox/estimate_map``, ``nox/drift_map``, and ``/diagnostics``); relative
names resolve under the recorder's namespace (``--ros-args -r __ns:=/bench1``), and the bag
stores the fully qualified names, as ``ros2 bag record`` does. ``--topics`` records the
topics named instead, of any message type the typestore knows (rosbags' Jazzy store: the
standard message packages); the type is the one the topic's publishers offer.

A topic is subscribed once it has a publisher (the graph is looked at every 0.1 s, so a node
started after the recorder is recorded from its first messages on), with the publishers'
QoS: reliable if every publisher is reliable (then no message is lost while the recorder
keeps up; the queue holds :data:`RECORD_DEPTH` messages), best effort otherwise. Each
publisher's offered QoS goes into the bag (``offered_qos_profiles`` of ``metadata.yaml`` and
of the MCAP channel, as rosbag2 writes them), so ``ros2 bag play`` offers the recorded
reliability and durability again. The
subscriptions are raw: the middleware's serialised CDR bytes go into the bag as they are,
nothing is deserialised. Log times are the middleware's receive times (wall clock); with
``--use-sim-time`` the node clock under ``use_sim_time`` (the ``/clock`` time at receipt),
like ``ros2 bag record --use-sim-time``.

Ctrl-C, SIGTERM, SIGHUP and the end of ``--duration`` finish the bag (last chunk, MCAP
summary, metadata.yaml). A recorder killed with SIGKILL leaves the data up to its last
written chunk (chunks are written at least every second), which ``replay`` and the other
readers read with a warning.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import shutil
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import rclpy
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import ok, remove_ros_args, try_shutdown

from ..core.topics import DIAGNOSTIC_ARRAY, DIAGNOSTICS_TOPIC, TOPICS, find_topic, same_topic
from ..errors import CliError
from ..io.bag_qos import OfferedQos
from ..io.bags import BagError
from ..io.live_bag import LiveBagWriter
from .endpoints import take_pending
from .node import ros_error_text
from .parameters import override_type_error

__all__ = ["DEFAULT_TOPICS", "PASS_THROUGH", "RECORD_DEPTH", "Recorder", "add_arguments",
           "message_class", "offered_qos", "run"]

#: The CLI passes ``--ros-args ...`` through to rclpy.
PASS_THROUGH = True
#: Every input and output of the node (the truth topics of synthetic bags are not live).
DEFAULT_TOPICS: tuple[str, ...] = (
    *(t.name for t in TOPICS if t.name not in ("nox/truth", "nox/true_drift")),
    DIAGNOSTICS_TOPIC,
)
#: Depth of the subscriptions' queues (keep last): bursts of this many messages per topic are
#: held while the recorder is busy.
RECORD_DEPTH = 1000
#: How often (s) the graph is looked at for publishers of topics not yet subscribed.
DISCOVERY_PERIOD_S = 0.1
#: Longest wait (s) of one spin: the stop flag and the flush timer are checked this often.
SPIN_TIMEOUT_S = 0.05
#: Longest ``--duration``.
MAX_DURATION_S = 1e9
NODE_NAME = "drift_observer_recorder"


def message_class(msgtype: str) -> Any:
    """The Python message class of ``pkg/msg/Name`` (the generated module, public API)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise ValueError(f"not a message type name: {msgtype!r}")
    try:
        module = importlib.import_module(f"{parts[0]}.msg")
        return getattr(module, parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f"message type {msgtype} is not installed") from None


def _known_type(topic: str) -> str | None:
    """The message type of a package topic (default topics), None for others."""
    if same_topic(topic, DIAGNOSTICS_TOPIC):
        return DIAGNOSTIC_ARRAY
    t = find_topic(topic)
    return t.type if t is not None else None


def resolve_topics(node: Node, topics: Sequence[str]) -> dict[str, str | None]:
    """The fully qualified name of each topic (under the node's namespace) and its expected
    message type (the package's topics; None for others). Raises :class:`CliError` (exit 2)
    naming an invalid topic name."""
    wanted: dict[str, str | None] = {}
    for t in topics:
        try:
            fqn = node.resolve_topic_name(t)
        except Exception as exc:  # rclpy raises its own types for invalid names
            raise CliError(f"invalid topic name {t!r}: "
                           f"{' '.join(str(exc).split()) or type(exc).__name__}", 2) from None
        wanted.setdefault(fqn, _known_type(t))
    return wanted


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer record``."""
    p = parser
    p.add_argument("output", type=Path, metavar="OUT", help="the bag directory to create")
    p.add_argument("--topics", nargs="+", metavar="TOPIC",
                   help="record these topics, of any standard message type (default: the "
                        "node's inputs and outputs and /diagnostics)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C or SIGTERM)")
    p.add_argument("--use-sim-time", action="store_true",
                   help="stamp messages with /clock instead of the wall clock")
    p.epilog = ("ROS arguments go after --ros-args (e.g. --ros-args -r __ns:=/bench1). "
                f"Default topics: {', '.join(DEFAULT_TOPICS)}.")


def offered_qos(q: QoSProfile) -> OfferedQos:
    """A publisher's offered QoS (from the graph) as the bag stores it (:mod:`~..io.bag_qos`):
    the policies' rmw values and the durations in ns, as rclpy gives them."""
    return OfferedQos(
        history=int(q.history), depth=int(q.depth), reliability=int(q.reliability),
        durability=int(q.durability), deadline_ns=int(q.deadline.nanoseconds),
        lifespan_ns=int(q.lifespan.nanoseconds), liveliness=int(q.liveliness),
        liveliness_lease_duration_ns=int(q.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions))


class _StopFlag:
    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum


class Recorder:
    """Subscribes to the wanted topics as their publishers appear and writes every message.

    Args:
        node: the rclpy node to subscribe with.
        writer: the bag.
        topics: the topic names (relative or absolute).
        sim_time: stamp with the node clock (``use_sim_time``) instead of the receive time.
        say: where to report each subscription and warning (one line each).
    """

    def __init__(self, node: Node, writer: LiveBagWriter, topics: Sequence[str],
                 sim_time: bool, say: Callable[[str], None]) -> None:
        self.node = node
        self.writer = writer
        self.sim_time = sim_time
        self._say = say
        self._clock = node.get_clock()
        #: fully qualified name -> expected type
        self.wanted: dict[str, str | None] = resolve_topics(node, topics)
        self.subscribed: dict[str, Any] = {}
        self._refused: set[str] = set()

    def discover(self) -> None:
        """Subscribe to each wanted topic that now has publishers."""
        for fqn, expected in self.wanted.items():
            if fqn in self.subscribed or fqn in self._refused:
                continue
            infos = self.node.get_publishers_info_by_topic(fqn)
            if not infos:
                continue
            types = sorted({i.topic_type for i in infos})
            msgtype: str = expected if expected is not None and expected in types else types[0]
            if len(types) > 1:
                self._say(f"warning: {fqn} is published with {len(types)} types "
                          f"({', '.join(types)}): recording {msgtype} only")
            if expected is not None and expected not in types:
                self._say(f"warning: {fqn} is published as {msgtype}, not {expected}")
            pubs = [i.qos_profile for i in infos if i.topic_type == msgtype]
            try:
                cls = message_class(msgtype)
                cid = self.writer.add_topic(fqn, msgtype, [offered_qos(q) for q in pubs])
            except (ValueError, BagError) as exc:
                self._refused.add(fqn)
                self._say(f"warning: {fqn} not recorded: {exc}")
                continue
            reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in pubs)
            latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in pubs)
            # Reliable: keep all, so a burst the recorder is slow to take waits in the
            # middleware's queue instead of overwriting older messages (keep last would lose
            # them, reliable or not). Best effort: keep the last RECORD_DEPTH.
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_ALL if reliable else HistoryPolicy.KEEP_LAST,
                depth=RECORD_DEPTH,
                reliability=(ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                            else DurabilityPolicy.VOLATILE))
            holder: list[Any] = []
            sub = self.node.create_subscription(
                cls, fqn, self._callback(cid, holder), qos, raw=True)  # type: ignore[arg-type]
            holder.append(sub)
            self.subscribed[fqn] = sub
            self._say(f"recording {fqn} [{msgtype}, "
                      f"{'reliable' if reliable else 'best effort'}]")

    def _callback(self, cid: int, holder: list[Any]) -> Callable[[bytes, Any], None]:
        """The subscription's callback: this message, then every one already waiting in the
        subscription's queue, taken in one go with the package's one private rclpy call
        (:func:`drift_observer.ros.endpoints.take_pending`, where this rclpy has it): the
        executor's per-message overhead would otherwise cap the rate near 1 kHz on a loaded
        machine."""
        write = self.writer.write
        now = self._clock.now
        sim = self.sim_time

        def stamp(info: Any) -> int:
            if sim:
                return int(now().nanoseconds)
            t = info.get("received_timestamp", 0) if isinstance(info, dict) else 0
            return int(t) or time.time_ns()

        def on_message(data: bytes, info: Any) -> None:
            write(cid, stamp(info), data)
            if holder and callable(getattr(holder[0].handle, "take_message", None)):
                for more, more_info in take_pending(holder[0]):
                    write(cid, stamp(more_info), more)
        return on_message


def _check(args: argparse.Namespace) -> None:
    d = args.duration
    if d is not None and not (0.0 < d <= MAX_DURATION_S and math.isfinite(d)):
        raise CliError(f"--duration must be in (0, {MAX_DURATION_S:g}] s, got {d!r}", 2)
    if args.topics is not None:
        bad = [t for t in args.topics if not t.strip("/")]
        if bad:
            raise CliError(f"--topics: not a topic name: {bad[0]!r}", 2)


def run(args: argparse.Namespace) -> int:
    """``drift-observer record OUT [--topics T ...] [--duration S] [--use-sim-time]``."""
    _check(args)
    ros_args = list(getattr(args, "ros_args", []))
    if ros_args and ros_args[0] != "--ros-args":
        raise CliError(f"unrecognized arguments: {' '.join(ros_args)} (ROS arguments go "
                       "after --ros-args)", 2)
    topics = list(args.topics or DEFAULT_TOPICS)
    stop = _StopFlag()
    guarded = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    old = {s: signal.signal(s, stop) for s in guarded}
    try:
        node = _start_ros(args, ros_args)
        try:
            resolve_topics(node, topics)  # every option checked before OUT is made
            writer = LiveBagWriter(args.output)
            try:
                return _record(args, node, topics, writer, stop)
            except BaseException:
                _abandon(writer)
                raise
            finally:
                writer.finish()
        finally:
            node.destroy_node()
            try_shutdown()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _start_ros(args: argparse.Namespace, ros_args: list[str]) -> Node:
    """rclpy and the recorder's node; bad ROS arguments and a mistyped ``use_sim_time``
    (``-p use_sim_time:=maybe``) are one line (exit 2), nothing written."""
    argv = ["drift-observer-record", *ros_args]
    try:
        remove_ros_args(argv)  # parses them without rcl's own ERROR line
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except RuntimeError as exc:
        raise CliError(f"invalid ROS arguments: {ros_error_text(exc)}", 2) from None
    overrides = [Parameter("use_sim_time", value=True)] if args.use_sim_time else []
    try:
        return rclpy.create_node(NODE_NAME, parameter_overrides=overrides)
    except InvalidParameterTypeException as exc:
        try_shutdown()
        raise CliError(f"invalid parameter: {override_type_error(exc)}", 2) from None
    except BaseException:
        try_shutdown()
        raise


def _abandon(writer: LiveBagWriter) -> None:
    """A recording that failed before its first message: its folder is removed (record made
    it, so nothing of the user's goes); one with messages is kept (finished as usual)."""
    if sum(writer.counts.values()) == 0:
        with contextlib.suppress(Exception):
            writer.finish()
        shutil.rmtree(writer.out, ignore_errors=True)


def _say(text: str) -> None:
    print(text, flush=True)


def _record(args: argparse.Namespace, node: Node, topics: list[str],
            writer: LiveBagWriter, stop: _StopFlag) -> int:
    rec = Recorder(node, writer, topics, args.use_sim_time, _say)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    start = time.monotonic()
    end = None if args.duration is None else start + args.duration
    next_discovery = start
    _say(f"recording into {writer.out} ({len(rec.wanted)} topic(s); Ctrl-C to stop)")
    try:
        with contextlib.suppress(ExternalShutdownException):
            while stop.signal is None and ok():
                now = time.monotonic()
                if end is not None and now >= end:
                    break
                if now >= next_discovery:
                    rec.discover()
                    next_discovery = now + DISCOVERY_PERIOD_S
                executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
                writer.flush_due()
    finally:
        executor.shutdown(timeout_sec=0)  # before rclpy's shutdown (ros/node.py's _spin)
    counts = writer.counts
    why = (signal.Signals(stop.signal).name if stop.signal is not None
           else "--duration reached" if end is not None else "shutdown")
    missing = sorted(set(rec.wanted) - set(rec.subscribed))
    print(f"{why}: recorded {sum(counts.values())} message(s) on {len(counts)} topic(s) "
          f"into {writer.out}" + (f"; no publisher seen for {', '.join(missing)}"
                                  if missing else ""), file=sys.stderr, flush=True)
    if writer.clamped:
        print(f"warning: {writer.clamped} receive time(s) went backwards and were held "
              "at the topic's last time", file=sys.stderr)
    return 0


