"""Issue 26 §5-§7 in process: nothing the node is given is silently ignored (one WARN each,
naming the setting and what to do), the managed node declares its parameters at
construction (``ros2 param list`` on an unconfigured node shows them) and validates them at
configure, and the read-only ones get rcl's own refusal."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rclpy")
from node_support import LogSpy, SpiedNode, make_node
from rclpy.context import Context
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from drift_observer.core.params import PARAMS, SPECS
from drift_observer.ros.managed import ManagedDriftObserverNode

pytestmark = pytest.mark.ros


class SpiedManaged(ManagedDriftObserverNode):
    """The managed node with its log lines recorded from the first one on."""

    def get_logger(self) -> Any:
        if "spy" not in self.__dict__:
            self.__dict__["spy"] = LogSpy(super().get_logger())
        return self.__dict__["spy"]


def _managed(ctx: Context, overrides: dict[str, Any] | None = None,
             **kwargs: Any) -> SpiedManaged:
    params = [Parameter(k, value=v) for k, v in (overrides or {}).items()]
    return SpiedManaged(context=ctx, parameter_overrides=params, **kwargs)


def _warnings(node: Any) -> list[str]:
    return list(node.get_logger().texts("warning"))


def _close(node: Any) -> None:
    node.close()
    node.destroy_node()


def test_drift_map_file_without_the_map_is_a_warning(ctx: Context, tmp_path: Path) -> None:
    node = make_node(ctx, {"drift_map.file": str(tmp_path / "map.yaml")})
    try:
        (w,) = [t for t in _warnings(node) if "drift_map.file" in t]
        assert w == (f"drift_map.file {tmp_path / 'map.yaml'} is not used: drift_map.enabled "
                     "is false (set drift_map.enabled:=true to start the map from it, or "
                     "leave drift_map.file out)")
    finally:
        _close(node)
    node = make_node(ctx, {"drift_map.file": str(tmp_path / "map.yaml"),
                           "drift_map.enabled": True})
    try:
        assert not [t for t in _warnings(node) if "is not used" in t]
    finally:
        _close(node)


def test_autostart_on_the_plain_node_is_a_warning(ctx: Context) -> None:
    node = make_node(ctx, {"autostart": True})
    try:
        assert ("autostart is ignored: it applies to the managed node only (drift-observer "
                "node --lifecycle); this node is configured and active from its start "
                "(leave autostart out, or add --lifecycle)") in _warnings(node)
    finally:
        _close(node)
    node = make_node(ctx)
    try:
        assert not [t for t in _warnings(node) if "autostart" in t]
    finally:
        _close(node)


def test_unknown_names_of_a_shared_section_are_a_warning(ctx: Context, tmp_path: Path) -> None:
    """``/**`` applies to every node: a name the node does not declare is not an error
    (another node's), but rcl drops it silently, so a typo of ours would go unseen."""
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n    tua: 0.5\n    noise_ratio: 2.0\n"
                    "    drift_map:\n      enabeld: true\n")
    node = SpiedNode(context=ctx, params_files=[str(path)])
    try:
        (w,) = [t for t in _warnings(node) if "does not declare" in t]
        assert w == (f"params file {path}: section '/**' sets drift_map.enabeld (did you mean "
                     "drift_map.enabled?), tua (did you mean tau?), which /drift_observer "
                     "does not declare: ignored (fix the name, or move it to the section of "
                     "the node it is for)")
    finally:
        _close(node)


def test_managed_node_declares_its_parameters_at_construction(ctx: Context) -> None:
    node = _managed(ctx, {"noise_ratio": 10.0, "sample_period": 0.2})
    try:
        names = set(node.list_parameters([], 0).names)
        assert set(SPECS) | {"qos_reliability", "autostart", "use_sim_time"} <= names
        # The overrides are the values, before any configure (read-only ones too).
        assert node.get_parameter("noise_ratio").value == 10.0
        assert node.get_parameter("sample_period").value == 0.2
        for spec in PARAMS:
            d = node.describe_parameter(spec.name)
            assert d.read_only == spec.read_only, spec.name
        r = node.set_parameters([Parameter("sample_period", value=0.5)])[0]
        assert not r.successful
        assert r.reason == "Trying to set a read-only parameter: sample_period."
        assert node.set_parameters([Parameter("a", value=0.8)])[0].successful
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.live.params.a == 0.8 and node.live.params.sample_period == 0.2
        assert node.live.params.noise_ratio == 10.0
    finally:
        _close(node)


def test_managed_node_validates_at_configure(ctx: Context) -> None:
    """An invalid start value is declared as given and refused by configure; set right, the
    next configure takes it. A set is checked against the other values before configure."""
    node = _managed(ctx, {"a": 2.0})
    try:
        assert node.get_parameter("a").value == 2.0
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "a must be in [0, 0.999999999], got 2.0" in str(node._failure)
        r = node.set_parameters([Parameter("tau", value=-1.0)])[0]
        assert not r.successful and "must be" in r.reason
        assert node.set_parameters([Parameter("a", value=0.5)])[0].successful
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.live.params.a == 0.5
    finally:
        _close(node)
