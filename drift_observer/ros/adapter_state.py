"""What the node adapter holds between its phases (configure, activate, deactivate,
release): the attributes its parts (:mod:`.parameters`, :mod:`.checkpoint`, :mod:`.steps`,
:mod:`.diagnostics`, :mod:`.adapter`) share, declared once. :class:`~.adapter.Adapter` sets
them; nothing here runs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.node import Node
from rclpy.subscription import Subscription
from rclpy.time import Time

from ..io.persistence import StateStore
from .live import ArrivalOrder, LiveObserver, Throttle

__all__ = ["AdapterState"]


class AdapterState(Node):  # type: ignore[misc]
    """The shared state of the ``drift_observer`` node adapter (annotations only)."""

    _store: StateStore | None
    _params_files: tuple[str, ...]
    _given: tuple[str, ...]
    _declared: bool
    #: The managed node (parameters declared at construction, validated at configure).
    _managed: bool
    #: Why every configure fails (a params file that cannot be used), "" if none.
    _start_error: str
    #: Start-up values rclpy could not declare (an empty list): validated at configure.
    _undeclarable: dict[str, Any]
    #: The retired-parameter warnings already logged (once per start).
    _retired_said: set[str]
    _configured: bool
    _pubs: list[Any]
    _subs: list[tuple[int, Subscription]]
    #: The topic each publisher and subscription was created with (before remapping):
    #: what the graph queries take (they remap it themselves).
    _topic_of: dict[Any, str]
    _timers: list[Any]
    _triggers: dict[str, Any]
    _fqn: str
    _sim: bool
    _reliability: str
    #: ``sensor_stamp: source`` on the wall clock: sensor samples at their DDS source stamp.
    _source_stamp: bool
    _throttle: Throttle
    _logged_error: str
    _live: LiveObserver
    _arrivals: ArrivalOrder
    _drain: bool
    _map_on: bool
    _duplicates: int
    _mismatches: set[str]
    _mismatch_seen: set[str]
    _diag_name: str
    _start_line: str
    #: The node clock's ``now`` (ROS time: sim time under ``use_sim_time``).
    _now: Callable[[], Time]
    _pub_estimate: Any
    _pub_drift: Any
    _pub_aligned: Any
    _pub_diag: Any
    _pub_std: Any
    _pub_estimate_map: Any
    _pub_map: Any
