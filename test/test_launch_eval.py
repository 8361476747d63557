"""The launch files evaluated without ``launch`` (not on PyPI): stand-in ``launch`` and
``launch_ros`` modules record each action, and a small interpreter applies the rules of
ros2/launch that matter here (launch arguments from the command line set in the root
context; ``DeclareLaunchArgument`` sets its default when unset; ``IncludeLaunchDescription``
sets its ``launch_arguments`` in the current context, unscoped; ``GroupAction(scoped=True)``
keeps its changes inside, ``forwarding=False`` starts it from its ``launch_configurations``
only; ``IfCondition``/``UnlessCondition`` on "true"/"false"). What it yields is each node
action's arguments: issue 26 §11 (the two-bench launch leaked its launch arguments to the
nodes) and the nav2 example (§4)."""

from __future__ import annotations

import importlib.util
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

LAUNCH = Path(__file__).resolve().parent.parent / "launch"
SHARE = "<share drift_observer>"


class _Action:
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


_NAMES = {
    "launch": ["LaunchDescription"],
    "launch.actions": ["DeclareLaunchArgument", "GroupAction", "IncludeLaunchDescription",
                       "OpaqueFunction"],
    "launch.conditions": ["IfCondition", "UnlessCondition"],
    "launch.launch_description_sources": ["PythonLaunchDescriptionSource"],
    "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
    "launch_ros": [],
    "launch_ros.actions": ["Node"],
    "launch_ros.substitutions": ["FindPackageShare"],
}


@contextmanager
def _stand_ins() -> Iterator[None]:
    saved = {m: sys.modules.get(m) for m in _NAMES}
    for module, names in _NAMES.items():
        mod = types.ModuleType(module)
        for name in names:
            setattr(mod, name, type(name, (_Action,), {}))
        sys.modules[module] = mod
    try:
        yield
    finally:
        for m, old in saved.items():
            if old is None:
                sys.modules.pop(m, None)
            else:
                sys.modules[m] = old


def _description(name: str) -> list[Any]:
    spec = importlib.util.spec_from_file_location(name.replace(".", "_"), LAUNCH / name)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return list(mod.generate_launch_description().args[0])


def _value(x: Any, conf: dict[str, str]) -> Any:
    kind = type(x).__name__
    if kind == "LaunchConfiguration":
        return conf[x.args[0]]  # KeyError: launch's "launch configuration ... not set"
    if kind == "PathJoinSubstitution":
        return "/".join(_value(e, conf) for e in x.args[0])
    if kind == "FindPackageShare":
        return f"<share {x.args[0]}>"
    if isinstance(x, list):
        return [_value(e, conf) for e in x]
    if isinstance(x, dict):
        return {k: _value(v, conf) for k, v in x.items()}
    return x


def _run(actions: list[Any], conf: dict[str, str], nodes: list[dict[str, Any]]) -> None:
    for a in actions:
        kind, kw = type(a).__name__, a.kwargs
        if kind == "DeclareLaunchArgument":
            conf.setdefault(a.args[0], _value(kw["default_value"], conf))
        elif kind == "GroupAction":
            inner = dict(conf) if kw.get("forwarding", True) else {}
            inner.update(_value(kw.get("launch_configurations") or {}, conf))
            _run(list(a.args[0]), inner, nodes)
            if not kw.get("scoped", True):
                conf.update(inner)
        elif kind == "IncludeLaunchDescription":
            conf.update({k: _value(v, conf) for k, v in kw.get("launch_arguments", ())})
            path = _value(a.args[0].args[0], conf)
            assert path.startswith(SHARE + "/launch/"), path
            _run(_description(path.rsplit("/", 1)[1]), conf, nodes)
        elif kind == "Node":
            cond = kw.get("condition")
            if cond is not None:
                on = _value(cond.args[0], conf) == "true"
                if on != (type(cond).__name__ == "IfCondition"):
                    continue
            nodes.append({k: _value(v, conf) for k, v in kw.items() if k != "condition"})


def launch(name: str, **arguments: str) -> list[dict[str, Any]]:
    """The node actions ``ros2 launch drift_observer NAME k:=v ...`` starts, evaluated."""
    nodes: list[dict[str, Any]] = []
    with _stand_ins():
        _run(_description(name), dict(arguments), nodes)
    return nodes


def _bench(namespace: str, params: str) -> dict[str, Any]:
    return {"package": "drift_observer", "executable": "drift_observer_node",
            "name": "drift_observer", "namespace": namespace,
            "parameters": [params, {"use_sim_time": "false"}],
            "ros_arguments": ["--log-level", "info"], "output": "screen",
            "emulate_tty": True}


def test_two_benches_pass_only_their_own_arguments() -> None:
    """Arguments two_benches does not declare (node_name, lifecycle, namespace) stay out of
    the nodes; each bench gets its own params file, not the other's."""
    nodes = launch("two_benches.launch.py", bench1_params="/b1.yaml", node_name="intruder",
                   lifecycle="true", namespace="elsewhere", params_file="/wrong.yaml")
    assert nodes == [_bench("bench1", "/b1.yaml"),
                     _bench("bench2", f"{SHARE}/config/drift_observer.yaml")]


def test_single_node_launch_takes_its_arguments() -> None:
    (node,) = launch("drift_observer.launch.py", node_name="n2", lifecycle="true",
                     autostart="false")
    assert node["name"] == "n2" and node["arguments"] == ["--lifecycle"]
    assert node["parameters"][1] == {"use_sim_time": "false", "autostart": "false"}


def test_nav2_example_starts_the_node_under_the_lifecycle_manager() -> None:
    """The node unconfigured (``--lifecycle``, autostart false), the manager with its node
    names, autostart and ``bond_timeout: 0.0`` (docs/node.md: nav2 would wait for a bond)."""
    node, manager = launch("nav2_lifecycle.launch.py")
    assert node["executable"] == "drift_observer_node" and node["arguments"] == ["--lifecycle"]
    assert node["parameters"] == [f"{SHARE}/config/drift_observer.yaml",
                                  {"use_sim_time": "false", "autostart": False}]
    assert manager["package"] == "nav2_lifecycle_manager"
    assert manager["executable"] == "lifecycle_manager"
    assert manager["parameters"] == [{"use_sim_time": "false",
                                      "node_names": [node["name"]], "autostart": True,
                                      "bond_timeout": 0.0}]
