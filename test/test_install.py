"""What the package installs for ROS, and what it declares it needs (package.xml).

* ``package.xml`` is a valid format 3 manifest (catkin_pkg, what colcon and rosdep read), and
  every third-party module the package's code and launch files import is an ``exec_depend``
  (or a documented exception: no rosdep key exists).
* A non-editable pip install into a prefix P (``pip install --prefix P .``) is usable by
  ``ros2 run`` and ``ros2 launch`` with P on ``AMENT_PREFIX_PATH``: the ament index marker,
  ``share/drift_observer`` (package.xml, launch, config) and an executable in
  ``lib/drift_observer`` (a wrapper of ``bin/drift_observer_node``; docs/install.md).
  Checked by hand with the real ros2 CLI; here the layout is checked and the wrapper run.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = "drift_observer"
WRAPPER = REPO / "resource" / "wheel" / f"{PACKAGE}_node"

#: Top-level module -> the rosdep key (or ROS package) that provides it.
MODULE_KEYS: dict[str, str] = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
    "zstandard": "python3-zstandard",
    "lz4": "python3-lz4",
    "rosbags": "python3-rosbags-pip",
    "tqdm": "python3-tqdm",
    **{
        ros: ros
        for ros in (
            "rclpy",
            "std_msgs",
            "std_srvs",
            "diagnostic_msgs",
            "rcl_interfaces",
            "rosgraph_msgs",
            "builtin_interfaces",
            "launch",
            "launch_ros",
        )
    },
}
#: Imported, but not an exec_depend: no rosdep key exists (package.xml says so in a comment).
NO_ROSDEP_KEY: dict[str, str] = {
    "mcap": "not in rosdistro's rosdep/python.yaml and not packaged by Debian/Ubuntu: pip",
    "asammdf": "the optional [mdf] extra; no rosdep key and no Debian/Ubuntu package: pip",
    "dask": "the optional [fleet] extra (drift-observer fleet): pip, as the cluster's workers",
    "distributed": "the optional [fleet] extra (drift-observer fleet), with dask: pip",
}
#: Declared but not imported by Python code: why each is needed.
NOT_IMPORTED: dict[str, str] = {
    "launch_xml": "the XML front end that reads drift_observer.launch.xml",
    "ros2launch": "the `ros2 launch` command",
    "std_srvs": "the node's Trigger services (DESIGN §5)",
    "builtin_interfaces": "time stamps of the message types the node uses",
}


def _imports(path: Path) -> set[str]:
    """Top-level names of the absolute imports in one file (also inside functions), and of
    the optional ones made through ``errors.import_extra("module", ...)``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id == "import_extra" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
    return names


def _third_party_imports() -> dict[str, list[str]]:
    """Module -> files importing it: the package's code and its launch files."""
    files = sorted((REPO / PACKAGE).rglob("*.py")) + sorted((REPO / "launch").glob("*.py"))
    found: dict[str, list[str]] = {}
    for f in files:
        for name in _imports(f):
            if name in sys.stdlib_module_names or name in {PACKAGE, "__future__"}:
                continue
            found.setdefault(name, []).append(str(f.relative_to(REPO)))
    return found


def _package() -> Any:
    catkin_pkg = pytest.importorskip("catkin_pkg.package", reason="catkin_pkg comes with colcon")
    return catkin_pkg.parse_package(str(REPO / "package.xml"))


def test_package_xml_is_valid_format_3() -> None:
    pkg = _package()
    pkg.validate()  # raises InvalidPackage with the reasons
    assert pkg.package_format == 3
    assert pkg.name == PACKAGE
    assert [e.tagname for e in pkg.exports] == ["build_type"]
    assert pkg.exports[0].content == "ament_python"
    setup = (REPO / "setup.py").read_text()
    assert re.search(rf'version="{re.escape(pkg.version)}"', setup), "same version as setup.py"


def test_every_imported_third_party_module_is_an_exec_depend() -> None:
    exec_depends = {d.name for d in _package().exec_depends}
    imported = _third_party_imports()
    assert {"numpy", "rclpy", "rosbags", "mcap", "launch_ros"} <= set(imported)  # the scan works
    unmapped = sorted(set(imported) - set(MODULE_KEYS) - set(NO_ROSDEP_KEY))
    assert not unmapped, f"imported, no rosdep key known for: {unmapped} ({imported})"
    missing = {
        MODULE_KEYS[m]: imported[m]
        for m in imported
        if m in MODULE_KEYS and MODULE_KEYS[m] not in exec_depends
    }
    assert not missing, f"imported but not an exec_depend in package.xml: {missing}"
    # The exceptions are said in package.xml, for whoever runs rosdep and misses them.
    comments = " ".join(re.findall(r"<!--(.*?)-->", (REPO / "package.xml").read_text(), re.S))
    for module in NO_ROSDEP_KEY:
        assert f"`{module}`" in comments and f"pip install '{module}" in comments


def test_every_exec_depend_is_needed() -> None:
    exec_depends = {d.name for d in _package().exec_depends}
    needed = {MODULE_KEYS[m] for m in _third_party_imports() if m in MODULE_KEYS}
    unexplained = sorted(exec_depends - needed - set(NOT_IMPORTED))
    assert not unexplained, f"exec_depends nothing needs: {unexplained}"


# --- the lib/drift_observer wrapper of a wheel install -----------------------------------


def _fake_prefix(tmp_path: Path) -> Path:
    """A prefix laid out like a pip install, with a bin/ script that prints what it got."""
    prefix = tmp_path / "prefix"
    (prefix / "lib" / PACKAGE).mkdir(parents=True)
    (prefix / "lib" / "python3.11" / "site-packages" / PACKAGE).mkdir(parents=True)
    (prefix / "lib" / "python3.12" / "site-packages").mkdir(parents=True)  # not ours
    (prefix / "bin").mkdir()
    shutil.copy2(WRAPPER, prefix / "lib" / PACKAGE / WRAPPER.name)
    probe = prefix / "bin" / f"{PACKAGE}_node"
    probe.write_text(
        '#!/bin/sh\necho "PYTHONPATH=${PYTHONPATH-<unset>}"\nfor a do printf "%s\\n" "$a"; done\n'
    )
    probe.chmod(0o755)
    return prefix


@pytest.mark.skipif(not Path("/bin/sh").exists(), reason="POSIX shell wrapper")
def test_wheel_wrapper_runs_bin_with_the_prefix_site_packages(tmp_path: Path) -> None:
    assert os.access(WRAPPER, os.X_OK), "the wrapper must be executable in the source tree"
    prefix = _fake_prefix(tmp_path)
    site = prefix / "lib" / "python3.11" / "site-packages"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run(
        [str(prefix / "lib" / PACKAGE / WRAPPER.name), "--ros-args", "-p", "a:=0.8 b"],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    assert run.stdout.splitlines() == [f"PYTHONPATH={site}", "--ros-args", "-p", "a:=0.8 b"]
    # An existing PYTHONPATH is kept, after the prefix's; a relative invocation works too.
    env["PYTHONPATH"] = "/elsewhere"
    run = subprocess.run(
        [f"./lib/{PACKAGE}/{WRAPPER.name}"],
        cwd=prefix,
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    assert run.stdout.splitlines() == [f"PYTHONPATH={site}:/elsewhere"]


# --- a real non-editable install into a prefix -------------------------------------------

_IGNORE = shutil.ignore_patterns(
    ".git",
    ".venv",
    "build",
    "install",
    "log",
    "*.egg-info",
    "__pycache__",
    ".*_cache",
    ".hypothesis",
    "demo_out",
)


def _can_build_wheels_offline() -> bool:
    """Whether this Python can build a wheel without pip's isolated build environment."""
    for module in ("setuptools.command.bdist_wheel", "wheel.bdist_wheel"):
        try:
            __import__(module)
        except ImportError:
            continue
        return True
    return False


def _installed_location() -> str:
    """Where this environment's own drift_observer distribution is installed (or 'none')."""
    code = (
        "import importlib.metadata as m\n"
        "try:\n    print(m.distribution('drift_observer')._path)\n"
        "except m.PackageNotFoundError:\n    print('none')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd="/",
    )
    return out.stdout.strip()


@pytest.fixture(scope="module")
def pip_prefix(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``pip install --no-deps --ignore-installed --prefix P`` of a copy of the source tree.

    ``--ignore-installed``: without it pip uninstalls the environment's own drift_observer
    (e.g. the project venv's editable install) before installing into the prefix.
    """
    tmp = tmp_path_factory.mktemp("pip_prefix")
    src, prefix = tmp / "src", tmp / "prefix"
    shutil.copytree(REPO, src, ignore=_IGNORE)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--quiet",
        "--no-deps",
        "--ignore-installed",
        "--prefix",
        str(prefix),
    ]
    if _can_build_wheels_offline():
        cmd.append("--no-build-isolation")
    before = _installed_location()
    subprocess.run([*cmd, str(src)], check=True, timeout=300, cwd=tmp)
    assert _installed_location() == before, "the environment's own install was touched"
    return prefix


def _site_packages(prefix: Path) -> Path:
    (site,) = [p for p in prefix.glob("lib/python3*/*-packages") if (p / PACKAGE).is_dir()]
    return site


@pytest.mark.slow
def test_pip_prefix_install_has_the_ament_layout(pip_prefix: Path) -> None:
    share = pip_prefix / "share" / PACKAGE
    marker = pip_prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    assert marker.is_file()
    assert (share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    assert (share / "config" / "drift_observer.yaml").read_bytes() == (
        REPO / "config" / "drift_observer.yaml"
    ).read_bytes()
    launch = sorted(p.name for p in (REPO / "launch").glob("*.launch.*"))
    assert len(launch) >= 3
    for name in launch:
        assert (share / "launch" / name).read_bytes() == (REPO / "launch" / name).read_bytes()
    exe = pip_prefix / "lib" / PACKAGE / f"{PACKAGE}_node"
    assert exe.read_bytes() == WRAPPER.read_bytes()
    assert exe.stat().st_mode & stat.S_IXUSR, "ros2 run only lists executable files"
    assert (pip_prefix / "bin" / f"{PACKAGE}_node").stat().st_mode & stat.S_IXUSR
    assert (_site_packages(pip_prefix) / PACKAGE / "ros" / "node.py").is_file()


@pytest.mark.slow
@pytest.mark.ros
def test_pip_prefix_executable_runs_the_node_from_the_prefix(
    pip_prefix: Path, ros_env: dict[str, str]
) -> None:
    """What ``ros2 run drift_observer drift_observer_node`` starts: the wrapper in
    lib/drift_observer runs the node from the prefix's own copy of the package (Python's
    import trace names the file), which rejects a bad parameter with one line and exit 1."""
    env = {k: v for k, v in ros_env.items() if k != "PYTHONPATH"}
    env["PYTHONVERBOSE"] = "1"
    exe = pip_prefix / "lib" / PACKAGE / f"{PACKAGE}_node"
    run = subprocess.run(
        [str(exe), "--ros-args", "-p", "a:=5.0"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd="/",
    )
    assert run.returncode == 1, run.stderr[-2000:]
    node_py = _site_packages(pip_prefix) / PACKAGE / "ros" / "node.py"
    assert str(node_py) in run.stderr, "the node did not come from the prefix"
    errors = [ln for ln in run.stderr.splitlines() if ln.startswith("drift_observer_node:")]
    assert len(errors) == 1, run.stderr[-2000:]
    assert "invalid parameter" in errors[0] and re.search(r"\ba\b", errors[0]), errors



def test_version_is_the_packages() -> None:
    """``__version__`` (written into every bag's MCAP header) is setup.py's version."""
    import drift_observer

    setup = (REPO / "setup.py").read_text()
    assert re.search(rf'version="{re.escape(drift_observer.__version__)}"', setup)
