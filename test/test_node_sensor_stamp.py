"""``sensor_stamp``: a sensor sample at its receive time (default) or at the DDS source
timestamp of the message (``sensor_stamp: source``), in-process over loopback DDS.

Samples received late relative to their source stamp: the node's executor is held for a
second while the probe keeps publishing, so the queued samples are taken (and received by
the node) up to a second after they were published. With ``receive`` they are stamped when
taken, never late (the node's time line only moves forward); with ``source`` they keep their
publish times, which lie before the steps the node has run by then: the late-sample handling
counts them (``late_sensor``, ``late_rejected_sensor`` in the diagnostics).
"""

from __future__ import annotations

import time
from typing import Any

import pytest

pytest.importorskip("rclpy")
from node_support import FAST, Harness
from rclpy.context import Context

pytestmark = pytest.mark.ros


def _feed(h: Harness, seconds: float, spin: bool) -> None:
    """Model and sensor every 50 ms for ``seconds``; the node spun meanwhile or not."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        h.probe.publish(model=200.0, sensor=205.0)
        if spin:
            h.spin(0.05)
        else:
            time.sleep(0.05)


def _late_counts(ctx: Context, stamp: str | None) -> tuple[dict[str, str], list[str]]:
    overrides: dict[str, Any] = dict(FAST)
    if stamp is not None:
        overrides["sensor_stamp"] = stamp
    h = Harness(ctx, overrides)
    try:
        assert h.dut.get_parameter("sensor_stamp").value == (stamp or "receive")
        _feed(h, 1.0, spin=True)
        _feed(h, 1.0, spin=False)  # queued: taken up to 1 s after their source stamps
        _feed(h, 1.0, spin=True)
        n = len(h.probe.diagnostics)
        h.spin_until(lambda: len(h.probe.diagnostics) > n, 5, "diagnostics")
        last = h.probe.last_diag()
        assert last is not None
        return last[2], h.log.texts("warning")
    finally:
        h.close()


def test_receive_stamps_are_never_late(ctx: Context) -> None:
    values, _ = _late_counts(ctx, None)
    assert int(values["sensor_msgs"]) > 20
    assert values["late_sensor"] == values["late_rejected_sensor"] == "0"


def test_source_stamps_keep_the_publish_time(ctx: Context) -> None:
    values, warnings = _late_counts(ctx, "source")
    assert int(values["sensor_msgs"]) > 20
    # The queued samples (up to the subscription's depth, 10) carry stamps up to 1 s before
    # the steps already run when they are taken: more than one period late, rejected.
    late = int(values["late_sensor"]) + int(values["late_rejected_sensor"])
    assert int(values["late_rejected_sensor"]) >= 3, values
    assert late <= int(values["sensor_msgs"])
    assert warnings == []


def test_sensor_stamp_is_read_only_and_checked(ctx: Context) -> None:
    from rclpy.parameter import Parameter

    h = Harness(ctx, {**FAST, "sensor_stamp": "source"})
    try:
        res = h.dut.set_parameters([Parameter("sensor_stamp", value="receive")])
        assert not res[0].successful and "read-only" in res[0].reason
        desc = h.dut.describe_parameter("sensor_stamp")
        assert desc.read_only and "receive" in desc.additional_constraints
    finally:
        h.close()
    with pytest.raises(ValueError, match="sensor_stamp must be 'receive' or 'source', got "
                                         "'arrival'"):
        Harness(ctx, {**FAST, "sensor_stamp": "arrival"})


def test_source_under_sim_time_is_a_warning(ctx: Context) -> None:
    h = Harness(ctx, {**FAST, "sensor_stamp": "source", "use_sim_time": True})
    try:
        (line,) = [t for t in h.log.texts("warning") if "sensor_stamp" in t]
        assert "use_sim_time" in line and "receive time" in line
    finally:
        h.close()
