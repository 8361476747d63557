"""Sim time's ``/clock``, validated before anything uses it (:class:`ClockMonitor`).

The live node (:mod:`drift_observer.ros.live`) applies only the values this accepts, and its
diagnostics say when the clock has stopped (:data:`CLOCK_STOPPED_S`).
"""

from __future__ import annotations

from ..core.units import NS_PER_S

__all__ = ["CLOCK_STOPPED_S", "ClockMonitor"]

#: Sim time: a /clock that has not advanced for this long (wall time, s) is "stopped".
CLOCK_STOPPED_S = 3.0


class ClockMonitor:
    """Sim time: the ``/clock`` messages, validated before anything uses them.

    A message with ``sec < 0`` or ``nanosec >= 1e9`` is not a time (rclpy's own time source
    raises on it, which would end the node): it is ignored and counted.
    """

    def __init__(self) -> None:
        self.msgs = 0
        self.invalid = 0
        self.last_invalid = ""
        #: Latest valid clock value (ns) and the wall time (ns) it last moved forward.
        self.latest_ns: int | None = None
        self.advanced_wall_ns: int | None = None

    def accept(self, sec: int, nanosec: int, wall_ns: int) -> int | None:
        """The clock value of a message in ns, or None (counted) if it is invalid."""
        self.msgs += 1
        if sec < 0 or not (0 <= nanosec < NS_PER_S):
            self.invalid += 1
            self.last_invalid = f"sec={sec} nanosec={nanosec}"
            return None
        t = sec * NS_PER_S + nanosec
        if self.latest_ns is None or t > self.latest_ns:
            self.advanced_wall_ns = wall_ns
        self.latest_ns = t
        return t

    def stopped_s(self, wall_ns: int) -> float:
        """Wall seconds since the clock last moved forward (0 before the first value)."""
        if self.advanced_wall_ns is None:
            return 0.0
        return max(0.0, (wall_ns - self.advanced_wall_ns) / NS_PER_S)
