"""The lock file pins what setup.py asks for, and the Makefile installs from it alone.

A dependency added to setup.py without ``make lock`` fails here (no pin, or a pin outside its
range), before a fresh clone fails to install it in hash-checking mode.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "dev.lock"
PIN = re.compile(r"^([A-Za-z0-9_.\-]+)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$")


def _setup_requirements() -> list[str]:
    """install_requires and every extra of setup.py, read from its source (not executed)."""
    tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "install_requires":
            found += ast.literal_eval(node.value)
        if isinstance(node, ast.keyword) and node.arg == "extras_require":
            for reqs in ast.literal_eval(node.value).values():
                found += reqs
    assert found, "setup.py has no requirements?"
    return found


def _pins() -> dict[str, list[tuple[Version, str | None]]]:
    pins: dict[str, list[tuple[Version, str | None]]] = {}
    for line in LOCK.read_text(encoding="utf-8").splitlines():
        m = PIN.match(line)
        if m:
            name, version, marker = m.groups()
            pins.setdefault(canonicalize_name(name), []).append((Version(version), marker))
    return pins


def _pin_here(pins: dict[str, list[tuple[Version, str | None]]], name: str) -> Version | None:
    for version, marker in pins.get(canonicalize_name(name), []):
        if marker is None or Marker(marker).evaluate():
            return version
    return None


@pytest.mark.parametrize("requirement", _setup_requirements())
def test_every_requirement_of_setup_py_is_pinned_within_its_range(requirement: str) -> None:
    req = Requirement(requirement)
    version = _pin_here(_pins(), req.name)
    assert version is not None, f"{req.name} is not in {LOCK.name}: run `make lock`"
    assert req.specifier.contains(version, prereleases=True), (
        f"{LOCK.name} pins {req.name}=={version}, outside setup.py's {req.specifier}: "
        "run `make lock`"
    )


def test_every_pin_has_hashes() -> None:
    text = LOCK.read_text(encoding="utf-8")
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text)
    pinned = [b for b in blocks if PIN.match(b.splitlines()[0])]
    assert len(pinned) > 50
    for block in pinned:
        assert "--hash=sha256:" in block, block.splitlines()[0]


def test_the_installers_are_pinned_too() -> None:
    pins = _pins()
    for tool in ("pip", "setuptools", "wheel", "uv", "ruff", "mypy", "pytest"):
        assert _pin_here(pins, tool) is not None, tool


def test_this_venv_runs_the_locked_versions() -> None:
    """What `make setup` installed is what the lock says (a stale .venv fails here)."""
    from importlib.metadata import distributions

    pins = _pins()
    for dist in distributions():
        if "_vendor" in Path(str(dist.locate_file(""))).parts:
            continue  # a copy vendored inside another package (setuptools puts its on sys.path)
        name = canonicalize_name(dist.metadata["Name"])
        if name == "drift-observer":
            continue
        version = _pin_here(pins, name)
        if version is None:  # e.g. a tool the user added by hand
            continue
        assert Version(dist.version) == version, (name, dist.version, str(version))


def test_make_installs_only_from_the_lock() -> None:
    make = (ROOT / "Makefile").read_text(encoding="utf-8")
    setup = make.split("$(STAMP):", 1)[1].split("\n\n", 1)[0]
    installs = [line for line in setup.splitlines() if "pip install" in line]
    assert installs, setup
    for line in installs:
        assert "--require-hashes -r $(LOCK)" in line or "--no-deps" in line, line
    assert "make test" in (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert sys.version_info >= (3, 10)
