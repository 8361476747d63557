"""The ROS-free watchers of the live node's inputs: receipt times and rates of one input
(:class:`InputMonitor`) and the throttle of repeated log lines (:class:`Throttle`); the
validated ``/clock`` is :mod:`drift_observer.ros.sim_clock`'s.
:class:`~drift_observer.ros.live.LiveObserver` keeps them and reports them in its health."""

from __future__ import annotations

from ..core.units import NS_PER_S

__all__ = ["InputMonitor", "Throttle"]


class InputMonitor:
    """Receipt time of the latest sample and message rate of one input, on the node clock."""

    def __init__(self) -> None:
        self.count = 0
        self.last_valid_ns: int | None = None  # latest sample (valid message)
        self.rate_hz = 0.0
        self._rate_t: int | None = None
        self._rate_n = 0

    def add(self, now_ns: int, valid: bool) -> None:
        """One message received at ``now_ns``."""
        self.count += 1
        if valid:
            self.last_valid_ns = now_ns

    def age_s(self, now_ns: int) -> float | None:
        """Seconds since the latest valid message (None if there was none)."""
        if self.last_valid_ns is None:
            return None
        return max(0.0, (now_ns - self.last_valid_ns) / NS_PER_S)

    def update_rate(self, now_ns: int, min_window_s: float = 0.5) -> float:
        """Message rate (Hz) since the previous update at least ``min_window_s`` ago.

        While the clock stands still (paused sim time) the previous rate is kept.
        """
        if self._rate_t is None or now_ns < self._rate_t:
            self._rate_t, self._rate_n = now_ns, self.count
            return self.rate_hz
        dt = (now_ns - self._rate_t) / NS_PER_S
        if dt >= min_window_s:
            self.rate_hz = (self.count - self._rate_n) / dt
            self._rate_t, self._rate_n = now_ns, self.count
        return self.rate_hz

    def forget_times(self) -> None:
        """Drop the receipt times (after a clock jump they belong to another time line)."""
        self.last_valid_ns = None
        self._rate_t = None


class Throttle:
    """At most one log line per key and ``period_s`` of wall time; the rest are counted.

    ``__call__`` returns None to suppress, else how many were suppressed since the last
    line (so the line can say so).
    """

    def __init__(self, period_s: float) -> None:
        self.period_ns = round(period_s * NS_PER_S)
        self._last: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        #: Lines let through per key (tests and diagnostics).
        self.emitted: dict[str, int] = {}

    def __call__(self, key: str, wall_ns: int) -> int | None:
        last = self._last.get(key)
        if last is not None and wall_ns - last < self.period_ns:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = wall_ns
        self.emitted[key] = self.emitted.get(key, 0) + 1
        return self._suppressed.pop(key, 0)
