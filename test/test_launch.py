"""The launch files, checked without ``launch`` (not on PyPI, so ``ros2 launch`` cannot run here).

What can be checked from the files alone: the XML is well formed and declares exactly the
documented arguments, the Python launch file declares the same arguments with the same
defaults (read from its AST: ``DeclareLaunchArgument("name", default_value=...)``), both
start the same executable of the same package, every argument they use is declared, and
the two-bench example includes the single-node file with declared arguments only. That
colcon and pip install them is ``test/colcon_check.sh`` and ``test/test_install.py``.
"""

from __future__ import annotations

import ast
import configparser
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "launch"
PACKAGE = "drift_observer"
EXECUTABLE = "drift_observer_node"

#: The documented arguments (docs/install.md, the launch files' docstrings) and defaults;
#: the params file default is the installed config, in the XML's substitution syntax.
ARGUMENTS: dict[str, str] = {
    "params_file": f"$(find-pkg-share {PACKAGE})/config/drift_observer.yaml",
    "namespace": "",
    "node_name": PACKAGE,
    "use_sim_time": "false",
    "log_level": "info",
    "lifecycle": "false",
    "autostart": "true",
}


# --- XML ---------------------------------------------------------------------------------


def _xml() -> ET.Element:
    return ET.parse(LAUNCH / "drift_observer.launch.xml").getroot()


def test_xml_declares_exactly_the_documented_arguments_and_defaults() -> None:
    root = _xml()
    assert root.tag == "launch"
    args = {a.get("name"): a.get("default") for a in root.iter("arg")}
    assert args == ARGUMENTS
    assert all(a.get("description") for a in root.iter("arg")), "every argument is described"


def test_xml_node_uses_every_argument() -> None:
    plain, managed = _xml().iter("node")
    for node in (plain, managed):
        assert node.get("pkg") == PACKAGE
        assert node.get("exec") == EXECUTABLE
        assert node.get("name") == "$(var node_name)"
        assert node.get("namespace") == "$(var namespace)"
        # The params file as a ROS argument, not <param from=...>: launch_ros drops a
        # missing param file with a warning (the node then silently ran on defaults, found
        # with the real ros2 launch); as --params-file the node refuses it with one line.
        assert node.get("ros_args") == (
            "--log-level $(var log_level) --params-file $(var params_file)")
    # The plain node unless lifecycle, the managed one (--lifecycle) if it: never both.
    assert plain.get("unless") == "$(var lifecycle)" and plain.get("if") is None
    assert managed.get("if") == "$(var lifecycle)" and managed.get("unless") is None
    assert plain.get("args") is None and managed.get("args") == "--lifecycle"
    # use_sim_time as a param element: launch_ros passes those after the ROS arguments, so
    # the argument overrides a use_sim_time in the file; autostart for the managed node.
    assert [p.attrib for p in plain.iter("param")] == [
        {"name": "use_sim_time", "value": "$(var use_sim_time)"},
    ]
    assert [p.attrib for p in managed.iter("param")] == [
        {"name": "use_sim_time", "value": "$(var use_sim_time)"},
        {"name": "autostart", "value": "$(var autostart)"},
    ]
    text = (LAUNCH / "drift_observer.launch.xml").read_text()
    used = set(re.findall(r"\$\(var (\w+)\)", text))
    assert used == set(ARGUMENTS), "every argument is used, and only declared ones"


# --- Python launch files (AST) -----------------------------------------------------------


class _Module:
    """A launch file's AST and the names bound once in it (``PACKAGE = "..."``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tree = ast.parse(path.read_text(), filename=str(path))
        # Names bound once (module constants, locals such as ``share = FindPackageShare(...)``).
        self.bindings: dict[str, ast.expr] = {}
        seen: set[str] = set()
        for stmt in ast.walk(self.tree):
            if (
                isinstance(stmt, ast.Assign)
                and len(stmt.targets) == 1
                and isinstance(stmt.targets[0], ast.Name)
            ):
                name = stmt.targets[0].id
                if name in seen:
                    self.bindings.pop(name, None)  # rebound: not a single value
                else:
                    self.bindings[name] = stmt.value
                seen.add(name)

    def calls(self, name: str) -> list[ast.Call]:
        """Every call of ``name(...)`` (a plain name, as the launch files import them)."""
        return [
            n
            for n in ast.walk(self.tree)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == name
        ]

    def render(self, node: ast.expr) -> str:
        """The value of a launch expression, in the XML's substitution syntax.

        Covers what the launch files use: string constants, names bound once,
        ``LaunchConfiguration("x")``, ``FindPackageShare(pkg)`` and
        ``PathJoinSubstitution([...])``; anything else fails the test (so a new construct
        gets a rendering here instead of going unchecked).
        """
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        if isinstance(node, ast.Name) and node.id in self.bindings:
            return self.render(self.bindings[node.id])
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            func, args = node.func.id, node.args
            if func == "LaunchConfiguration" and len(args) == 1:
                return f"$(var {self.render(args[0])})"
            if func == "FindPackageShare" and len(args) == 1:
                return f"$(find-pkg-share {self.render(args[0])})"
            if func == "PathJoinSubstitution" and len(args) == 1 and isinstance(args[0], ast.List):
                return "/".join(self.render(e) for e in args[0].elts)
        raise AssertionError(
            f"{self.path.name}:{getattr(node, 'lineno', '?')}: cannot render {ast.dump(node)}"
        )

    def declared(self) -> dict[str, str]:
        """``DeclareLaunchArgument`` name -> rendered default (a missing default fails)."""
        out: dict[str, str] = {}
        for call in self.calls("DeclareLaunchArgument"):
            name = self.render(call.args[0])
            kw = {k.arg: k.value for k in call.keywords}
            assert "default_value" in kw, f"{name}: no default"
            assert "description" in kw, f"{name}: no description"
            assert name not in out, f"{name} declared twice"
            out[name] = self.render(kw["default_value"])
        return out

    def used(self) -> set[str]:
        """The names of every ``LaunchConfiguration(...)``."""
        return {self.render(c.args[0]) for c in self.calls("LaunchConfiguration")}


def _keywords(call: ast.Call) -> dict[str, Any]:
    return {k.arg: k.value for k in call.keywords}


def test_py_declares_the_same_arguments_and_defaults_as_the_xml() -> None:
    mod = _Module(LAUNCH / "drift_observer.launch.py")
    assert mod.declared() == ARGUMENTS
    assert mod.used() == set(ARGUMENTS)


def test_py_and_xml_start_the_same_executable_with_the_same_arguments() -> None:
    mod = _Module(LAUNCH / "drift_observer.launch.py")
    plain, managed = mod.calls("Node")
    for node in (plain, managed):
        kw = _keywords(node)
        assert mod.render(kw["package"]) == PACKAGE
        assert mod.render(kw["executable"]) == EXECUTABLE
        assert mod.render(kw["name"]) == "$(var node_name)"
        assert mod.render(kw["namespace"]) == "$(var namespace)"
        assert [mod.render(e) for e in kw["ros_arguments"].elts] == [
            "--log-level",
            "$(var log_level)",
        ]
        params = kw["parameters"].elts
        assert len(params) == 2
        assert mod.render(params[0]) == "$(var params_file)"
        assert isinstance(params[1], ast.Dict)
    conditions = {}
    for node in (plain, managed):
        cond = _keywords(node)["condition"]
        assert isinstance(cond, ast.Call) and isinstance(cond.func, ast.Name)
        conditions[cond.func.id] = mod.render(cond.args[0])
    assert conditions == {"UnlessCondition": "$(var lifecycle)",
                          "IfCondition": "$(var lifecycle)"}
    assert _keywords(plain)["condition"].func.id == "UnlessCondition"  # type: ignore[attr-defined]
    assert "arguments" not in _keywords(plain)
    assert [mod.render(e) for e in _keywords(managed)["arguments"].elts] == ["--lifecycle"]

    def sim(node: ast.Call) -> dict[str, str]:
        d = _keywords(node)["parameters"].elts[1]
        return {mod.render(k): mod.render(v) for k, v in zip(d.keys, d.values)}
    assert sim(plain) == {"use_sim_time": "$(var use_sim_time)"}
    assert sim(managed) == {"use_sim_time": "$(var use_sim_time)",
                            "autostart": "$(var autostart)"}
    # The missing params file check runs before the nodes (an OpaqueFunction).
    (opaque,) = mod.calls("OpaqueFunction")
    func = _keywords(opaque)["function"]
    assert isinstance(func, ast.Name) and func.id == "check_params_file"
    first_node = min(n.lineno for n in (plain, managed))
    assert opaque.lineno < first_node
    # And the XML agrees (its own test checks the XML side in full).
    for xml_node in _xml().iter("node"):
        assert (xml_node.get("pkg"), xml_node.get("exec")) == (PACKAGE, EXECUTABLE)


def test_py_params_file_check_refuses_a_missing_file(tmp_path: Path) -> None:
    """The .launch.py's check, run as launch runs it (the function, with a context whose
    launch configuration has the argument): a missing or unreadable file is one line."""
    import types

    src = (LAUNCH / "drift_observer.launch.py").read_text()
    tree = ast.parse(src)
    (func,) = [f for f in tree.body if isinstance(f, ast.FunctionDef)
               and f.name == "check_params_file"]
    ns: dict[str, Any] = {"os": __import__("os")}

    class _Config:
        def __init__(self, name: str) -> None:
            self.name = name

        def perform(self, context: Any) -> str:
            return str(context.launch_configurations[self.name])

    ns["LaunchConfiguration"] = _Config
    exec(compile(ast.Module(body=[func], type_ignores=[]), "launch", "exec"), ns)
    check = ns["check_params_file"]
    good = tmp_path / "p.yaml"
    good.write_text("/**:\n  ros__parameters: {}\n")
    assert check(types.SimpleNamespace(launch_configurations={"params_file": str(good)})) == []
    for path, words in ((tmp_path / "missing.yaml", "no such file"),
                        (tmp_path, "not a regular file")):
        ctx = types.SimpleNamespace(launch_configurations={"params_file": str(path)})
        with pytest.raises(RuntimeError) as err:
            check(ctx)
        assert str(err.value) == f"params_file {path}: {words}"


def test_the_executable_is_a_console_script_installed_where_ros2_run_looks() -> None:
    """``drift_observer_node`` is an entry point of setup.py, installed (by colcon, setup.cfg)
    into lib/drift_observer, the directory ``ros2 run`` and ``Node(executable=...)`` search."""
    setup = ast.parse((REPO / "setup.py").read_text())
    scripts = [
        c.value
        for c in ast.walk(setup)
        if isinstance(c, ast.Constant) and isinstance(c.value, str) and "=" in c.value
    ]
    entry = {s.split("=")[0].strip(): s.split("=")[1].strip() for s in scripts if ":" in s}
    assert entry.get(EXECUTABLE) == "drift_observer.ros.node:main"
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    assert cfg["install"]["install_scripts"] == f"$base/lib/{PACKAGE}"
    assert cfg["develop"]["script_dir"] == f"$base/lib/{PACKAGE}"


def test_two_benches_includes_the_single_node_file_in_two_namespaces() -> None:
    single = _Module(LAUNCH / "drift_observer.launch.py").declared()
    mod = _Module(LAUNCH / "two_benches.launch.py")
    (include,) = mod.calls("IncludeLaunchDescription")
    (source,) = mod.calls("PythonLaunchDescriptionSource")
    target = mod.render(source.args[0])
    assert target == f"$(find-pkg-share {PACKAGE})/launch/drift_observer.launch.py"
    assert (LAUNCH / target.rsplit("/", 1)[1]).is_file()
    # launch_arguments={...}.items(): every key is an argument of the included file.
    items = _keywords(include)["launch_arguments"]
    assert isinstance(items, ast.Call) and isinstance(items.func, ast.Attribute)
    passed = items.func.value
    assert isinstance(passed, ast.Dict)
    keys = [mod.render(k) for k in passed.keys]
    assert set(keys) <= set(single), f"not arguments of drift_observer.launch.py: {keys}"
    assert "namespace" in keys and "params_file" in keys
    # The namespaces: two distinct benches, looped over.
    benches = mod.tree.body
    (bench_tuple,) = [
        s.value
        for s in benches
        if isinstance(s, ast.Assign)
        and isinstance(s.targets[0], ast.Name)
        and s.targets[0].id == "BENCHES"
    ]
    assert isinstance(bench_tuple, ast.Tuple)
    names = [mod.render(e) for e in bench_tuple.elts]
    assert len(names) == 2 and len(set(names)) == 2
    # Every LaunchConfiguration it reads is declared there (f-strings: one per bench).
    declared = {
        c.args[0].value
        for c in mod.calls("DeclareLaunchArgument")
        if isinstance(c.args[0], ast.Constant)
    }
    assert {"use_sim_time", "log_level"} <= declared
    per_bench = [
        c for c in mod.calls("DeclareLaunchArgument") if isinstance(c.args[0], ast.JoinedStr)
    ]
    assert len(per_bench) == 1, "one params-file argument per bench"


@pytest.mark.parametrize("path", sorted(LAUNCH.glob("*.launch.py")), ids=lambda p: p.name)
def test_python_launch_files_define_generate_launch_description(path: Path) -> None:
    tree = ast.parse(path.read_text())
    funcs = [f.name for f in tree.body if isinstance(f, ast.FunctionDef)]
    assert "generate_launch_description" in funcs


def test_shipped_config_applies_under_any_namespace_and_node_name() -> None:
    """A params file keyed by the node name (``drift_observer:``) does not apply to
    ``/bench1/drift_observer`` nor to a renamed node (checked with the real ``ros2 launch``:
    the values silently stay at their defaults); the shipped config is the launch files'
    default, so it must use the ``/**`` wildcard key."""
    import yaml

    doc = yaml.safe_load((REPO / "config" / "drift_observer.yaml").read_text())
    assert list(doc) == ["/**"], f"top-level keys {list(doc)}: use '/**:'"
    assert set(doc["/**"]) == {"ros__parameters"}
