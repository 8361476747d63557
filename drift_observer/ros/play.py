# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""``drift-observer play IN``: publish a bag's std_msgs/Float64 topics into the ROS graph.

The stand-in for ``ros2 bag play`` where rosbag2 is not installed. Messages go out with their
recorded spacing divided by ``--rate``, on reliable publishers (keep last 1000).

With ``--clock``, ``/clock`` (rosgraph_msgs/Clock) carries the bag's time: before each message
the clock is set to that message's log time, at least ``--clock-lead`` (wall, default 2 ms)
before the message goes out; between messages it advances with the wall clock (times
``--rate``) at ``--clock-rate`` Hz (default 100), so nodes with ``use_sim_time:=true`` see
the recording's time line. The clock never passes the next message's log time and never goes
back (except on ``--loop``), and no clock update follows a message sooner than half the lead:
the middleware may swap two messages of different topics published back to back, so these
gaps keep /clock and the data in publishing order at the receiver. A receiver that stamps
each input with the clock value that arrived before it (the drift observer node) then
stamps it with exactly its log time.

``--rate`` is capped at what the machine can publish: when a pass (or the part of it played
before Ctrl-C) ran below :data:`RATE_SHORTFALL` of the rate asked over at least
:data:`RATE_CHECK_MIN_S` of bag time, one warning on stderr says so, with the rate achieved
and what to do (once per run).

``--loop`` starts over at the end (the clock then jumps back, like ``ros2 bag play --loop``).
``--wait-subscribers N`` holds the start until every topic that has subscribers (with
``--clock``, /clock too) has N matched subscribers (topics nobody subscribes to are left out
once the counts have been steady for :data:`SETTLE_S`; at most ``--wait-timeout`` s, default
60; then it warns on stderr, naming the topics still short of subscribers, and plays anyway),
``--delay S`` for S more seconds
(the clock stays at the bag's start meanwhile). Ctrl-C and SIGTERM stop cleanly. rclpy is
imported inside :func:`run` only, so the other commands stay ROS-free.

The bag is read through once before rclpy starts (chunk by chunk): a bag that cannot be read
fails with one line naming it, before anything joins the ROS graph. Arguments are checked
before anything is published too: rates within
[:data:`MIN_RATE`, :data:`MAX_RATE`], and with ``--clock`` every log time must fit a
``builtin_interfaces/Time`` (seconds are int32: up to 2038-01-19). Every wait is slept in
short slices, so no rate or time can overflow a sleep.
"""

from __future__ import annotations

import argparse
import heapq
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from ..core.topics import CLOCK_TOPIC, FLOAT64
from ..core.units import NS_PER_S
from ..errors import CliError
from ..io.bags import Bag, BagError, open_bag

__all__ = [
    "MAX_RATE",
    "MIN_RATE",
    "PASS_THROUGH",
    "WAIT_SUBSCRIBERS_S",
    "add_arguments",
    "iter_messages",
    "run",
]

#: The CLI passes ``--ros-args ...`` through to rclpy.
PASS_THROUGH = True

#: Default of ``--wait-timeout``: how long ``--wait-subscribers`` waits before it warns and
#: plays anyway (s).
WAIT_SUBSCRIBERS_S = 60.0
#: ``--wait-subscribers``: once the subscriber counts have not changed for this long (s), the
#: topics without any subscriber are no longer waited for.
SETTLE_S = 1.0
#: Range of ``--rate`` and ``--clock-rate``.
MIN_RATE = 1e-6
MAX_RATE = 1e9
#: The achieved rate of a pass is judged once it has played this much bag time (s) ...
RATE_CHECK_MIN_S = 3.0
#: ... and warned about below this fraction of ``--rate``.
RATE_SHORTFALL = 0.8
#: Largest log time a /clock message can carry (Time.sec is int32).
_MAX_CLOCK_NS = (2**31 - 1) * NS_PER_S + NS_PER_S - 1
#: Longest single sleep (s): long waits are sliced, so Ctrl-C is prompt and nothing overflows.
_SLICE_S = 0.5


def iter_messages(bag: Bag, topics: list[str]) -> Iterator[tuple[int, str, float]]:
    """``(log_time_ns, topic, value)`` of ``topics`` in log-time order, chunk by chunk."""
    held: list[tuple[int, int, str, float]] = []  # heap: (t, seq, topic, value)
    seq = 0
    for chunk in bag.chunks(topics, min_messages=20_000):
        for name in topics:
            s = chunk.series.get(name)
            if s is None:
                continue
            for t, v in zip(s.t_ns.tolist(), s.values.tolist()):
                heapq.heappush(held, (t, seq, name, v))
                seq += 1
        w = chunk.watermark_ns
        while held and (w is None or held[0][0] < w):
            t, _, name, v = heapq.heappop(held)
            yield t, name, v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer play``."""
    p = parser
    p.add_argument("input", type=Path, metavar="IN", help="bag (directory or .mcap)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--clock", action="store_true",
                   help=f"publish {CLOCK_TOPIC} with the bag's time")
    p.add_argument("--clock-rate", type=float, default=100.0,
                   help=f"{CLOCK_TOPIC} messages per second between bag messages (default 100)")
    p.add_argument("--clock-lead", type=float, default=0.002, metavar="S",
                   help="set /clock to a message's time at least S seconds (wall) before "
                        "publishing it, and update it no sooner than S/2 after a message, so "
                        "receivers stamp each message with its time (default 0.002)")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="wait S seconds after start-up before the first message (discovery)")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before playing, wait until every topic that has subscribers has N "
                        "(topics nobody subscribes to are not waited for; up to "
                        "--wait-timeout, then warn on stderr and play anyway)")
    p.add_argument("--wait-timeout", type=float, default=WAIT_SUBSCRIBERS_S, metavar="S",
                   help="longest wait for --wait-subscribers, s (default %(default)g)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC",
                   help=f"only these topics (default: every {FLOAT64} topic)")
    p.epilog = "ROS arguments go after --ros-args (e.g. --ros-args -r __ns:=/bench)."


def _check(args: argparse.Namespace) -> None:
    for name in ("rate", "clock_rate"):
        v = getattr(args, name)
        if not (MIN_RATE <= v <= MAX_RATE):
            raise CliError(f"--{name.replace('_', '-')} must be in [{MIN_RATE:g}, "
                           f"{MAX_RATE:g}], got {v!r}")
    if not (0.0 <= args.clock_lead < 1.0):
        raise CliError(f"--clock-lead must be in [0, 1) s, got {args.clock_lead!r}")
    if args.wait_subscribers < 0:
        raise CliError(f"--wait-subscribers must be >= 0, got {args.wait_subscribers!r}")
    if not (0.0 <= args.wait_timeout < 1e6):
        raise CliError(f"--wait-timeout must be >= 0, got {args.wait_timeout!r}")
    if not (0.0 <= args.delay < 1e6):
        raise CliError(f"--delay must be >= 0, got {args.delay!r}")
    extra = list(getattr(args, "ros_args", []) or [])
    if extra and extra[0] != "--ros-args":
        raise CliError(f"unrecognized arguments: {' '.join(extra)}")


@dataclass(frozen=True)
class _Plan:
    """What will be played: the topics and the bag's time span."""

    topics: list[str]
    start_ns: int
    end_ns: int


def _plan(args: argparse.Namespace) -> _Plan:
    with open_bag(args.input) as bag:
        topics = bag.float64_topics() if not args.topics else list(args.topics)
        if not topics:
            raise BagError(f"{args.input}: no {FLOAT64} topics to play")
        bag.require(topics)
        plan = _Plan(topics, bag.start_ns, bag.end_ns)
        # Read it through once before rclpy starts: a bag that cannot be read (a corrupt
        # chunk, time stamps going backwards) fails with one line before anything joins
        # the graph, not half-way through playing. Chunk by chunk, so memory stays bounded;
        # it costs about what a replay's reading does (~1 s for hours of 100 Hz data).
        for _ in bag.chunks(topics, min_messages=20_000):
            pass
    if args.clock and plan.end_ns > _MAX_CLOCK_NS:
        raise BagError(f"{args.input}: log times after 2038-01-19 ({plan.end_ns} ns) cannot "
                       f"be published on {CLOCK_TOPIC} (its seconds are int32)")
    return plan


def _sleep_until(deadline: float) -> None:
    """Sleep until ``time.perf_counter()`` reaches ``deadline``, in bounded slices."""
    while True:
        left = deadline - time.perf_counter()
        if left <= 0.0:
            return
        time.sleep(min(left, _SLICE_S))


def _sigterm(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


class _Player:
    """Publishes one bag's messages (and /clock) through an rclpy node."""

    def __init__(self, node: Any, args: argparse.Namespace, plan: _Plan) -> None:
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64

        self.args, self.plan = args, plan
        qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {t: node.create_publisher(Float64, t, qos) for t in plan.topics}
        self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE)) if args.clock else None
        self.msg = Float64()
        self.clock_msg = Clock()
        self.clock_period = 1.0 / args.clock_rate
        self.lead = args.clock_lead
        self.published = 0
        #: (wall start, state) of the pass being played, for :meth:`check_rate`.
        self.pass_state: tuple[float, _ClockState] | None = None
        self.rate_warned = False

    def send_clock(self, t_ns: int) -> None:
        if self.clock_pub is not None:
            self.clock_msg.clock.sec, self.clock_msg.clock.nanosec = divmod(int(t_ns), NS_PER_S)
            self.clock_pub.publish(self.clock_msg)

    def _waited(self) -> dict[str, Any]:
        """The publishers ``--wait-subscribers`` counts: the bag's topics and, with
        ``--clock``, /clock (a sim-time node that has not matched it yet would miss the
        bag's start)."""
        if self.clock_pub is None:
            return self.pubs
        return {**self.pubs, CLOCK_TOPIC: self.clock_pub}

    def _short(self, ignore: frozenset[str] = frozenset()) -> list[str]:
        n = self.args.wait_subscribers
        return [t for t, p in self._waited().items()
                if t not in ignore and p.get_subscription_count() < n]

    def wait_for_subscribers(self) -> None:
        """``--wait-subscribers N``: hold the start (the clock at the bag's start) until every
        topic that has subscribers has N, at most ``--wait-timeout``, then warn and play
        anyway.

        A topic nobody subscribes to (a bag's ``nox/truth`` with only the node listening) is
        not waited for: once some topic of the bag has a subscriber and no topic's count has
        changed for :data:`SETTLE_S` (discovery of one node's subscriptions takes well under
        that), the topics still at 0 are left out (said once on stderr). A subscriber of
        /clock alone (``record --use-sim-time`` started before the node) does not start that:
        on a busy machine the node's inputs were matched over a second after it, and play left
        them out and started without the node."""
        args = self.args
        give_up = time.perf_counter() + args.wait_timeout
        self.send_clock(self.plan.start_ns)
        counts = self._counts()
        stable_since = time.perf_counter()
        ignore: frozenset[str] = frozenset()
        while args.wait_subscribers and self._short(ignore):
            now = time.perf_counter()
            if now >= give_up:
                waited = self._waited()
                lacking = ", ".join(f"{t} ({waited[t].get_subscription_count()})"
                                    for t in self._short(ignore))
                print(f"drift-observer play: warning: gave up waiting after "
                      f"{args.wait_timeout:g} s for {args.wait_subscribers} subscriber(s) "
                      f"on: {lacking}; playing anyway", file=sys.stderr)
                return
            time.sleep(min(self.clock_period, _SLICE_S))
            self.send_clock(self.plan.start_ns)
            new = self._counts()
            if new != counts:
                counts, stable_since = new, time.perf_counter()
            elif not ignore and any(counts[t] for t in self.pubs) and \
                    time.perf_counter() - stable_since >= SETTLE_S:  # (docstring: not /clock)
                ignore = frozenset(t for t, c in counts.items() if c == 0)
                if ignore:
                    print(f"drift-observer play: no subscriber on {', '.join(sorted(ignore))}"
                          f": not waiting for them", file=sys.stderr)

    def _counts(self) -> dict[str, int]:
        return {t: p.get_subscription_count() for t, p in self._waited().items()}

    def hold(self, seconds: float) -> None:
        """``--delay``: wait with the clock at the bag's start."""
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            time.sleep(min(self.clock_period, _SLICE_S, max(end - time.perf_counter(), 0.0)))
            self.send_clock(self.plan.start_ns)

    def play_once(self) -> None:
        """One pass through the bag, with the recorded spacing divided by ``--rate``; then
        :meth:`check_rate`."""
        rate, start_ns = self.args.rate, self.plan.start_ns
        wall0 = time.perf_counter()
        state = _ClockState()
        self.pass_state = (wall0, state)
        with open_bag(self.args.input) as bag:
            for t, name, v in iter_messages(bag, self.plan.topics):
                due = wall0 + (t - start_ns) / NS_PER_S / rate
                if self.clock_pub is not None and t != state.last:
                    due = self._clock_up_to(t, due, wall0, state)
                _sleep_until(due)
                self.msg.data = float(v)
                self.pubs[name].publish(self.msg)
                state.sent = time.perf_counter()
                state.played_ns = t
                self.published += 1
        self.check_rate()

    def check_rate(self) -> None:
        """Warn once (stderr) when the pass so far ran clearly slower than ``--rate``: the
        machine publishes no faster. Judged over at least :data:`RATE_CHECK_MIN_S` of bag
        time, below :data:`RATE_SHORTFALL` of the rate asked."""
        if self.rate_warned or self.pass_state is None:
            return
        wall0, state = self.pass_state
        bag_s = (state.played_ns - self.plan.start_ns) / NS_PER_S
        wall_s = state.sent - wall0
        if state.played_ns < 0 or bag_s < RATE_CHECK_MIN_S or wall_s <= 0.0:
            return
        achieved, asked = bag_s / wall_s, self.args.rate
        if achieved < RATE_SHORTFALL * asked:
            self.rate_warned = True
            print(f"drift-observer play: warning: --rate {asked:g} asked, {achieved:.3g} "
                  f"achieved over {bag_s:.3g} s of the bag ({self.published} messages in "
                  f"{wall_s:.3g} s): this machine publishes no faster; ask for --rate "
                  f"{achieved:.3g} or less, play fewer --topics, or process the bag offline "
                  "with 'drift-observer replay' (no pacing)", file=sys.stderr)

    def _clock_up_to(self, t: int, due: float, wall0: float, state: _ClockState) -> float:
        """Advance /clock towards message time ``t`` and set it to ``t``; returns when the
        message may go out.

        The clock runs with the wall clock (never reaching ``t``), then is set to ``t`` at
        least ``lead`` before the message goes out (subscribers stamp it with ``t``); clock
        updates come at least ``lead / 2`` after a message.
        """
        rate, start_ns, lead = self.args.rate, self.plan.start_ns, self.lead
        guard = lead / 2
        while True:
            now = time.perf_counter()
            if now >= due - lead:
                break
            sim = start_ns + int((now - wall0) * rate * NS_PER_S)
            if state.last < sim < t and now >= state.sent + guard:
                self.send_clock(sim)
                state.last = sim
            time.sleep(max(min(self.clock_period, due - lead - now, _SLICE_S), 0.0))
        _sleep_until(state.sent + guard)
        self.send_clock(t)
        state.last = t
        return max(due, time.perf_counter() + float(lead))


@dataclass
class _ClockState:
    """Within one pass: the last /clock value sent, when the latest message went out and its
    log time."""

    last: int = -1
    sent: float = -1.0
    #: log time of the latest message published (-1: none yet)
    played_ns: int = -1


def run(args: argparse.Namespace) -> int:
    """``drift-observer play``."""
    _check(args)
    plan = _plan(args)

    import rclpy
    import rclpy.utilities
    from rclpy.signals import SignalHandlerOptions

    ros_args = list(getattr(args, "ros_args", []) or [])
    # SIGINT and SIGTERM stop playing, also where SIGINT was inherited as ignored (a
    # background job of a script, nohup): ros2 launch stops its processes with SIGINT.
    previous = {s: signal.signal(s, _sigterm) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=["drift-observer-play", *ros_args],
               signal_handler_options=SignalHandlerOptions.NO)
    node: Any = None
    player: _Player | None = None
    t_wall0 = time.perf_counter()
    try:
        node = rclpy.create_node("drift_observer_play")
        player = _Player(node, args, plan)
        player.wait_for_subscribers()
        player.hold(args.delay)
        player.play_once()
        while args.loop:
            player.play_once()
        # Let reliable publishers deliver the tail before the process goes away.
        time.sleep(0.2)
    except KeyboardInterrupt:
        if player is not None:
            player.check_rate()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if node is not None:
            node.destroy_node()
        rclpy.utilities.try_shutdown()
    elapsed = time.perf_counter() - t_wall0
    published = player.published if player is not None else 0
    print(f"published {published} messages on {len(plan.topics)} topics in {elapsed:.2f} s",
          file=sys.stderr)
    return 0
