"""The package's layers, enforced: what each subpackage may import (docs/architecture.md).

The tree is the architecture: ``core`` (the paper's filter, sampling, parameters; numpy only),
``io`` (bags, recordings, files), ``ros`` (the rclpy adapter), ``tools`` (offline commands),
and on top ``cli`` and ``demo`` (which drives the node and the tools end to end). Each
module's imports are read from its source (AST, including imports inside functions), so a
lazy import breaks a rule just as a top-level one does.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "drift_observer"

#: ROS 2 client library and message packages (only the ``ros`` layer may import them).
ROS_PACKAGES = frozenset(
    {
        "rclpy",
        "std_msgs",
        "std_srvs",
        "diagnostic_msgs",
        "rcl_interfaces",
        "rosgraph_msgs",
        "builtin_interfaces",
    }
)

#: layer -> the package layers it may import (besides itself and ``errors``).
ALLOWED: dict[str, frozenset[str]] = {
    "core": frozenset(),
    "io": frozenset({"core"}),
    "ros": frozenset({"core", "io"}),
    "tools": frozenset({"core", "io"}),
}

#: Third-party modules the ROS-free core may use.
CORE_THIRD_PARTY = frozenset({"numpy", "scipy", "yaml"})

#: Private modules of third-party libraries: never imported (public APIs only).
PRIVATE_MODULES = ("rosbags.rosbag2.storage_mcap", "rclpy.impl", "mcap._")
#: Known exceptions, each to be removed: module -> the private module it still imports.
PRIVATE_EXCEPTIONS: dict[str, str] = {}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``, relative ones resolved."""
    tree = ast.parse(path.read_text(), str(path))
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # ``from . import x`` / ``from .. import x``: x may be a module
            if node.module is None:
                found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
    return found


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "drift_observer":
        return None
    return parts[1] if len(parts) > 1 else ""


def _sources() -> list[Path]:
    return sorted(PKG.rglob("*.py"))


def test_every_module_is_in_a_layer() -> None:
    """Only the entry points sit at the top: the rest lives in a layer's subpackage."""
    top = sorted(p.name for p in PKG.glob("*.py"))
    assert top == ["__init__.py", "cli.py", "demo.py", "errors.py", "estimator.py"]
    for sub in PKG.iterdir():
        if sub.is_dir() and sub.name != "__pycache__":
            assert sub.name in ALLOWED, f"{sub.name}: not a known layer"
            assert (sub / "__init__.py").is_file()


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(PKG)))
def test_layer_rules(path: Path) -> None:
    mod = _module_name(path)
    layer = _layer(mod)
    for line, target in _imports(path):
        where = f"{path.relative_to(PKG.parent)}:{line} imports {target}"
        top = target.split(".")[0]
        if PRIVATE_EXCEPTIONS.get(mod) != target:
            assert not any(target.startswith(p) for p in PRIVATE_MODULES), where
        if layer == "ros" or mod == "drift_observer.demo":
            continue  # may import ROS and every lower layer
        assert top not in ROS_PACKAGES, f"{where}: only drift_observer.ros may import ROS"
        tlayer = _layer(target)
        if layer in ALLOWED:
            if tlayer is not None:
                # the package root's __version__ (the root imports no layer: below)
                assert tlayer in ALLOWED[layer] | {layer, "errors", "", "__version__"}, \
                    f"{where}: upward import"
            if layer == "core" and tlayer is None and top not in sys.stdlib_module_names:
                assert top in CORE_THIRD_PARTY, f"{where}: core is numpy/scipy/yaml only"
        elif mod == "drift_observer.estimator":
            assert tlayer == "core", where
        elif mod in ("drift_observer.errors", "drift_observer"):
            assert tlayer is None, where


def test_cli_imports_commands_lazily() -> None:
    """``cli`` names its commands as strings; importing it loads no command module (the
    package root, for ``--version``, imports nothing: ``test_layer_rules``)."""
    src = (PKG / "cli.py").read_text()
    for _, target in _imports(PKG / "cli.py"):
        assert _layer(target) in (None, "errors", "", "__version__"), target
    assert "importlib" in src


def test_ros_free_imports_do_not_load_rclpy() -> None:
    """The public estimator path, the ros package itself and the tools never pull in rclpy."""
    code = (
        "import sys\n"
        "import drift_observer.estimator, drift_observer.ros, drift_observer.ros.live\n"
        "import drift_observer.tools.replay, drift_observer.tools.synth\n"
        "import drift_observer.io.bags, drift_observer.cli\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {sorted(ROS_PACKAGES)!r})\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_public_estimator_path_is_the_core() -> None:
    import drift_observer.core.estimator as core
    import drift_observer.estimator as public

    for name in public.__all__:
        assert getattr(public, name) is getattr(core, name)
