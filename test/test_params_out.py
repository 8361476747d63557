"""identify/tune --out: the params file is written under '/**' (as config/drift_observer.yaml)
and applies to the node under any namespace and name (issue 16 item 4, the tools side)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from drift_observer.cli import main
from drift_observer.io.params_file import load_params_yaml


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("paramsout")
    bag = d / "bench"
    assert main(["synth", str(bag), "--scenario", "soi-steps", "--duration", "120",
                 "--seed", "4", "--a", "0.85", "--tau", "0.6"]) == 0
    out = d / "params.yaml"
    assert main(["identify", str(bag), "--out", str(out)]) == 0
    assert main(["tune", str(bag), "--params", str(out), "--out", str(out),
                 "--range", "-3", "1"]) == 0
    return out


def test_written_under_the_wildcard_section(tuned: Path) -> None:
    doc = yaml.safe_load(tuned.read_text())
    assert list(doc) == ["/**"]
    values = doc["/**"]["ros__parameters"]
    assert abs(values["a"] - 0.85) < 0.02 and abs(values["tau"] - 0.6) < 0.1
    assert values["noise_ratio"] > 0


@pytest.mark.parametrize("node", ["drift_observer", "/bench1/drift_observer",
                                  "/plant/bench2/observer"])
def test_applies_under_any_namespace_and_name(tuned: Path, node: str) -> None:
    want = yaml.safe_load(tuned.read_text())["/**"]["ros__parameters"]
    got = load_params_yaml(tuned, node)
    assert got["a"] == want["a"] and got["tau"] == want["tau"]
    assert got["noise_ratio"] == want["noise_ratio"]


def test_rclpy_applies_it_to_a_namespaced_node(tuned: Path) -> None:
    """ROS's own params-file parser (rcl) gives the values to a node in a namespace, which
    a file keyed 'drift_observer:' would not (the node would run on its defaults)."""
    rclpy = pytest.importorskip("rclpy")
    want = yaml.safe_load(tuned.read_text())["/**"]["ros__parameters"]
    old = tuned.parent / "old.yaml"
    old.write_text(yaml.safe_dump({"drift_observer": {"ros__parameters": want}}))
    seen = {}
    for name, path in (("new", tuned), ("old", old)):
        ctx = rclpy.Context()
        rclpy.init(args=["x", "--ros-args", "--params-file", str(path)], context=ctx)
        try:
            node = rclpy.create_node("drift_observer", namespace="/bench1", context=ctx,
                                     automatically_declare_parameters_from_overrides=True)
            try:
                seen[name] = {p: node.get_parameter(p).value if node.has_parameter(p)
                              else None for p in ("a", "tau", "noise_ratio")}
            finally:
                node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)
    assert seen["new"] == {p: want[p] for p in ("a", "tau", "noise_ratio")}
    assert seen["old"] == {"a": None, "tau": None, "noise_ratio": None}  # the bug
