# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The node's data path: the input callbacks (stamped on receipt on the wall clock, in
arrival order under sim time), the step timer, and the outputs of every step and model
message (``nox/estimate``, ``nox/drift``, ``nox/estimate_aligned``, ``nox/drift_std``,
``nox/estimate_map``, ``nox/drift_map``); the throttled warnings of clock faults."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.clock import ROSClock
from rclpy.clock_type import ClockType
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from ..core.drift_map import map_array
from .adapter_state import AdapterState
from .endpoints import NO_SUB_EVENTS, float64_cdr, take_pending
from .live import CLOCK, FUEL, MODEL, SENSOR, SPEED, StepOutputs

__all__ = ["THROTTLE_S", "NodeSteps"]

#: Repeated warnings of one kind (clock jitter, jumps, invalid /clock) at most this often (s).
THROTTLE_S = 10.0


class NodeSteps(AdapterState):
    """The data path of the node adapter (:class:`~.adapter.Adapter`)."""

    def _subscribe(self, msg_type: Any, topic: str,
                   callback: Callable[[Any, dict[str, int]], None],
                   qos: QoSProfile) -> Subscription:
        """A subscription whose callback also gets the message info (reception time)."""
        # rclpy passes (msg, info) to a two-argument callback; its annotation knows one only.
        sub = self.create_subscription(msg_type, topic, callback, qos,  # type: ignore[arg-type]
                                       event_callbacks=NO_SUB_EVENTS)
        self._topic_of[sub] = topic
        return sub

    def _on_model(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(MODEL, msg, info)
            return
        estimate = self._live.on_model(self._now().nanoseconds, msg.data)
        if estimate is None:  # no sample: no estimate (counted)
            return
        self._pub_estimate.publish(float64_cdr(estimate))
        if self._map_on:
            em = self._live.estimate_map(msg.data)
            if em is not None:
                self._pub_estimate_map.publish(float64_cdr(em))

    def _on_speed(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(SPEED, msg, info)
            return
        self._live.on_speed(self._now().nanoseconds, msg.data)

    def _on_fuel(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(FUEL, msg, info)
            return
        self._live.on_fuel(self._now().nanoseconds, msg.data)

    def _on_sensor(self, msg: Float64, info: dict[str, int]) -> None:
        if self._sim:
            self._take_arrivals(SENSOR, msg, info)
            return
        source = info.get("source_timestamp", 0) if self._source_stamp else 0
        self._live.on_sensor(self._now().nanoseconds, msg.data, int(source) or None)

    def _on_clock(self, msg: ClockMsg, info: dict[str, int]) -> None:
        self._take_arrivals(CLOCK, msg, info)

    def _add_arrival(self, kind: int, msg: Any, info: dict[str, int]) -> None:
        if kind != CLOCK:
            self._arrivals.add(kind, info["received_timestamp"], msg.data)
            return
        clock = self._live.clock
        assert clock is not None
        t = clock.accept(msg.clock.sec, msg.clock.nanosec, time.monotonic_ns())
        if t is None:
            self._warn("clock_invalid", f"ignoring invalid /clock message {clock.last_invalid} "
                                        f"({clock.invalid} so far)")
            return
        self._arrivals.add(CLOCK, info["received_timestamp"], t)

    def _take_arrivals(self, kind: int, msg: Any, info: dict[str, int]) -> None:
        """Sim time: this message and every one already received on /clock and the inputs
        (the executor hands over one per subscription and wait, in no particular order),
        applied in arrival order; publish the estimates and the steps.

        The subscriptions are drained one after the other, so a message can arrive on one
        already drained while a later one is taken from the next: an input taken without the
        /clock update that arrived just before it would be stamped with the previous clock
        value (used one step early). So the drain is repeated until a whole pass finds
        nothing: every message received before the newest one taken is then in the batch
        (the middleware makes messages takeable in the order they are received)."""
        self._add_arrival(kind, msg, info)
        if self._drain:
            took = True
            while took:
                took = False
                for k, sub in self._subs:
                    for m, i in take_pending(sub):
                        self._add_arrival(k, m, i)
                        took = True
        estimates, out = self._arrivals.process()
        for e in estimates:
            self._pub_estimate.publish(float64_cdr(e))
        if self._map_on:
            for e in self._arrivals.map_estimates:
                self._pub_estimate_map.publish(float64_cdr(e))
        self._publish_steps(out)
        clock = self._live.clock
        ros_clock = self.get_clock()
        if clock is not None and clock.latest_ns is not None and isinstance(ros_clock, ROSClock):
            # The node's ROS clock follows the valid /clock values (parameter events etc.).
            ros_clock.set_ros_time_override(
                Time(nanoseconds=clock.latest_ns, clock_type=ClockType.ROS_TIME))

    def _on_step(self) -> None:
        now = self._now().nanoseconds
        if now == 0:
            return
        self._publish_steps(self._live.tick(now))

    def _publish_steps(self, out: StepOutputs) -> None:
        """Per step: nox/drift, nox/estimate_aligned and nox/drift_std, each where it is
        finite (an aligned value of a rejected step, a std before the first sensor update,
        are not published: the node publishes no NaN)."""
        if out.drift:
            d, al, sd = Float64(), Float64(), Float64()
            for drift, aligned, std in zip(out.drift, out.aligned, out.drift_std):
                d.data = drift
                self._pub_drift.publish(d)
                if aligned == aligned:
                    al.data = aligned
                    self._pub_aligned.publish(al)
                if std == std:
                    sd.data = std
                    self._pub_std.publish(sd)

    def publish_map(self) -> None:
        """nox/drift_map: the map as it is now (layout in :func:`map_array`)."""
        lr = self._live.pipeline.learner
        if lr is None:
            return
        dims, data = map_array(lr.map)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=lab, size=n, stride=st)
                          for lab, n, st in dims]
        msg.layout.data_offset = 0
        msg.data = data
        self._pub_map.publish(msg)

    def _warn(self, key: str, text: str) -> None:
        """A warning of kind ``key``, at most one per THROTTLE_S."""
        suppressed = self._throttle(key, time.monotonic_ns())
        if suppressed is not None:
            more = f" ({suppressed} more like it since the last)" if suppressed else ""
            self.get_logger().warning(text + more)

    def _on_jump(self, why: str) -> None:
        self._warn("jump", f"time jump ({why}): delay line and start-up state reset, drift "
                           f"{self._live.drift:g} ppm kept (jump #{self._live.time_jumps})")

    def _on_jitter(self, back_ns: int) -> None:
        self._warn("jitter", f"clock went back {back_ns} ns (<= clock_jump_threshold): "
                             "treated as jitter, time held")
