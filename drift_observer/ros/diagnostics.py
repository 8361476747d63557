# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The node's ``/diagnostics`` at 1 Hz: the health of :class:`~.live.LiveObserver`, the
persistence, other nodes of the same name, and the other nodes' endpoints that cannot
match this node's (:func:`~.endpoints.endpoint_mismatches`); each problem is logged once."""

from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.time import Time

from .checkpoint import NodeCheckpoint
from .endpoints import endpoint_mismatches
from .steps import NodeSteps

__all__ = ["DIAGNOSTICS_PERIOD", "DIAGNOSTIC_NAME", "NodeDiagnostics"]

#: Task part of the diagnostic status name, ``"<fully qualified node name>: NOx drift observer"``.
DIAGNOSTIC_NAME = "NOx drift observer"
#: Wall-clock period (s) of /diagnostics, the state_file checkpoint and the graph check.
DIAGNOSTICS_PERIOD = 1.0


class NodeDiagnostics(NodeCheckpoint, NodeSteps):
    """The diagnostics of the node adapter (:class:`~.adapter.Adapter`)."""

    def _graph_duplicates(self) -> int:
        """How many nodes in the graph have this node's fully qualified name (>= 1)."""
        me = (self.get_name(), self.get_namespace())
        n = sum(1 for entry in self.get_node_names_and_namespaces() if entry == me)
        return max(n, 1)

    def _on_diagnostics(self) -> None:
        self.checkpoint()
        if self._map_on:
            self.publish_map()
        wall = time.monotonic_ns()
        now = None if self._sim else self._now().nanoseconds
        health = self._live.health(now, wall)
        values = dict(health.values)
        store = self._store
        assert store is not None
        values["state_file"] = store.path
        values["checkpoints_written"] = str(store.saves)
        message, level = health.message, health.level
        problems = []
        if store.problem:
            problems.append((1, f"no persistence: {store.problem}"))
        elif store.last_error:
            problems.append((1, store.last_error))
        dup = self._graph_duplicates()
        values["nodes_with_this_name"] = str(dup)
        if dup > 1:
            text = (f"{dup} nodes named {self._fqn} in the graph: parameter sets reach all "
                    "of them and their outputs mix")
            problems.append((2, text))
            if self._duplicates == 1:
                self.get_logger().error(text)
        self._duplicates = dup
        # Said when seen by two checks in a row: an endpoint found while its node's discovery
        # is under way has no node name yet (or a passing state); it is named a second later.
        topic_of = self._topic_of
        seen = set(endpoint_mismatches(self, [(topic_of[sub], sub) for _, sub in self._subs],
                                       [(topic_of[pub], pub) for pub in self._pubs]))
        confirmed = seen & self._mismatch_seen
        for text in sorted(confirmed):
            problems.append((1, text))
            if text not in self._mismatches:
                self.get_logger().warning(text)
        self._mismatch_seen, self._mismatches = seen, confirmed
        for lv, text in problems:
            level = max(level, lv)
            message = text if message == "ok" else f"{message}; {text}"
        status = DiagnosticStatus(
            level=bytes([level]),
            name=self._diag_name,
            message=message,
            hardware_id=self._fqn,
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        arr = DiagnosticArray(status=[status])
        t = now if now is not None else self._live.now_ns or 0
        arr.header.stamp = Time(nanoseconds=t).to_msg()
        self._pub_diag.publish(arr)
