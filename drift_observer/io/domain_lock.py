"""A ROS_DOMAIN_ID of this process's own, claimed with a lock file (no ROS needed).

Two test suites, demos or benchmarks started on one machine must never share a DDS domain:
their nodes would see each other's topics. A random draw from a small range collides (two
draws from 1..49 meet with 2 % probability), so each claimant takes the first id in its range
whose lock file it can ``flock`` exclusively, and holds that lock while it runs. The kernel
drops the lock when the process exits, however it exits (kill -9 included), so a crashed run
never leaves an id taken.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

from ..errors import DriftObserverError

#: Where the lock files live: one ``<id>.lock`` per claimable domain id.
LOCK_DIR = Path(tempfile.gettempdir()) / "drift_observer-ros-domains"

_held: dict[int, int] = {}  # domain id -> the open, locked file descriptor


def claim_domain(first: int, last: int) -> int:
    """Claim the first free ROS_DOMAIN_ID in ``first..last`` for this process's lifetime.

    An id this process holds already is returned again. Raises ``DriftObserverError`` when
    every id of the range is held by another live process.
    """
    for domain in _held:
        if first <= domain <= last:
            return domain
    LOCK_DIR.mkdir(mode=0o1777, parents=True, exist_ok=True)
    for domain in range(first, last + 1):
        path = LOCK_DIR / f"{domain}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held[domain] = fd
        return domain
    raise DriftObserverError(
        f"no free ROS_DOMAIN_ID in {first}..{last}: every one is held by another run "
        f"(lock files in {LOCK_DIR})")


def release_domain(domain: int) -> None:
    """Give a claimed id back before the process exits (e.g. between benchmark runs)."""
    fd = _held.pop(domain, None)
    if fd is not None:
        os.close(fd)
