"""Test-wide setup: every DDS participant stays on loopback, in a domain of this run's own.

ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID derived from this pytest
process are set before anything imports rclpy; subprocesses inherit them (use ``ros_env``).
"""

from __future__ import annotations

import os
from pathlib import Path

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


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for subprocesses that join this run's DDS domain (loopback only)."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def repo_root() -> Path:
    """The repository root (for config files)."""
    return Path(__file__).resolve().parent.parent
