"""Test-wide setup: every DDS participant stays on loopback, in a domain of this run's own.

ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID derived from this pytest
process are set before anything imports rclpy; subprocesses inherit them (use ``ros_env``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drift_observer.io.domain_lock import claim_domain

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_STATIC_PEERS", None)
if "DRIFT_OBSERVER_TEST_DOMAIN" in os.environ:
    os.environ["ROS_DOMAIN_ID"] = os.environ["DRIFT_OBSERVER_TEST_DOMAIN"]
else:
    # 1..49 (the demo uses 50..59, bench_node 60..79, the colcon check 101..200): a domain
    # of this run's own, claimed with a lock file, so parallel runs can never share one.
    os.environ["ROS_DOMAIN_ID"] = str(claim_domain(1, 49))
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")
# The hostile-input tables (test/hostile/hostile_corpus.py: FILES, COMMANDS, PARAMS) are
# iterated by tests outside test/hostile too (test_node_params_domain.py).
sys.path.insert(0, str(Path(__file__).resolve().parent / "hostile"))


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for subprocesses that join this run's DDS domain (loopback only)."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def ctx() -> Iterator[Any]:
    """A private rclpy context for in-process node tests (``node_support.ros_context``)."""
    pytest.importorskip("rclpy")
    from node_support import ros_context

    with ros_context() as c:
        yield c


@pytest.fixture
def repo_root() -> Path:
    """The repository root (for config files)."""
    return Path(__file__).resolve().parent.parent
