"""Bags with a topic of another type than Float64 (nox/drift_map, Float64MultiArray)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drift_observer.io.bags import (
    FLOAT64_MULTI_ARRAY,
    BagError,
    BagWriter,
    Series,
    float64_multi_array,
    open_bag,
)


def test_arrays_interleaved_with_float64_in_time_order(tmp_path: Path) -> None:
    out = tmp_path / "b"
    msg = float64_multi_array((("speed", 2, 4), ("fuel_mass", 2, 2)), [1.0, math.nan, 3.0, 4.0])
    with BagWriter(out) as w:
        w.add_topic("x")
        w.add_topic("m", FLOAT64_MULTI_ARRAY)
        w.write_messages("m", [250, 600], [msg, msg])
        w.write({"x": Series(np.arange(100, dtype=np.int64) * 10, np.arange(100.0))},
                upto_ns=500)
        w.write_messages("m", [990], [msg])
    with open_bag(out) as b:
        # written fully qualified, as rosbag2 records topics
        assert b.topics["/m"].msgtype == FLOAT64_MULTI_ARRAY and b.topics["/m"].count == 3
        got = b.messages("m", FLOAT64_MULTI_ARRAY)
        assert [t for t, _ in got] == [250, 600, 990]
        m = got[0][1]
        assert [(d.label, d.size, d.stride) for d in m.layout.dim] == [
            ("speed", 2, 4), ("fuel_mass", 2, 2)]
        np.testing.assert_array_equal(m.data, [1.0, np.nan, 3.0, 4.0])
        np.testing.assert_array_equal(b.series("x").values, np.arange(100.0))
        assert b.messages("nope", FLOAT64_MULTI_ARRAY) == []
        with pytest.raises(BagError, match="expected std_msgs/msg/Float64MultiArray"):
            b.messages("x", FLOAT64_MULTI_ARRAY)


def test_undeclared_or_late_messages_refused(tmp_path: Path) -> None:
    msg = float64_multi_array((("speed", 2, 4), ("fuel_mass", 2, 2)), [0.0] * 4)
    with BagWriter(tmp_path / "b") as w:
        with pytest.raises(BagError, match="not declared"):
            w.write_messages("m", [1], [msg])
        w.add_topic("m", FLOAT64_MULTI_ARRAY)
        w.write({"x": Series(np.array([100], dtype=np.int64), np.array([1.0]))}, upto_ns=None)
        w.write_messages("m", [50], [msg])
        with pytest.raises(BagError, match="out of time order"):
            w.write({}, upto_ns=None)
