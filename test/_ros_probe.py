"""A recording rclpy node in a private context, for the play and live-vs-replay tests."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray


class Recorder:
    """Records Float64 topics as (topic, value, wall time, latest /clock ns) and /clock."""

    def __init__(self, ctx: Context, topics: list[str], arrays: list[str] | None = None,
                 clock: bool = True) -> None:
        self.node = rclpy.create_node("recorder", context=ctx)
        self.messages: list[tuple[str, float, float, int]] = []
        self.clock: list[tuple[int, float]] = []  # (clock ns, wall time)
        #: Float64MultiArray messages by topic (``arrays``).
        self.arrays: dict[str, list[Any]] = {t: [] for t in arrays or []}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for t in topics:
            self.node.create_subscription(Float64, t, self._cb(t), qos)
        for t in arrays or []:
            self.node.create_subscription(Float64MultiArray, t, self.arrays[t].append, 10)
        if clock:  # without: /clock's subscribers are the device's under test alone
            self.node.create_subscription(Clock, "/clock", self._on_clock, qos)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)

    def _cb(self, topic: str) -> Callable[[Float64], None]:
        def cb(msg: Float64) -> None:
            now = self.clock[-1][0] if self.clock else -1
            self.messages.append((topic, msg.data, time.monotonic(), now))
        return cb

    def _on_clock(self, msg: Any) -> None:
        self.clock.append((msg.clock.sec * 1_000_000_000 + msg.clock.nanosec, time.monotonic()))

    def spin_until(self, cond: Callable[[], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.005)
        return cond()

    def values(self, topic: str) -> list[float]:
        return [m[1] for m in self.messages if m[0] == topic]


@contextmanager
def recorder(topics: list[str], arrays: list[str] | None = None,
             clock: bool = True) -> Iterator[Recorder]:
    ctx = Context()
    rclpy.init(args=[], context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    rec = Recorder(ctx, topics, arrays, clock)
    try:
        yield rec
    finally:
        rec.executor.shutdown()
        rec.node.destroy_node()
        ctx.try_shutdown()
