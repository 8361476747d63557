"""ROS_DOMAIN_ID claims: two processes never get the same id, and a dead one frees its id."""

from __future__ import annotations

import subprocess
import sys

from drift_observer.io import domain_lock

_CLAIM = ("import sys, time; from drift_observer.io.domain_lock import claim_domain; "
          "print(claim_domain(int(sys.argv[1]), int(sys.argv[2])), flush=True); time.sleep(30)")


def _claimer(first: int, last: int) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, "-c", _CLAIM, str(first), str(last)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    return proc, int(proc.stdout.readline())


def test_concurrent_claimants_get_distinct_ids_and_a_killed_one_frees_its_id() -> None:
    # A range no real run uses, so this test never steals a live suite's domain.
    first, last = 220, 222
    procs = []
    try:
        ids = []
        for _ in range(3):
            proc, domain = _claimer(first, last)
            procs.append(proc)
            ids.append(domain)
        assert sorted(ids) == [220, 221, 222]
        # The range is full: a fourth claimant is refused with the lock directory named.
        res = subprocess.run([sys.executable, "-c", _CLAIM, str(first), str(last)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode != 0 and "no free ROS_DOMAIN_ID in 220..222" in res.stderr
        # kill -9 drops the lock: the id is free again at once.
        victim = procs[ids.index(221)]
        victim.kill()
        victim.wait()
        proc, domain = _claimer(first, last)
        procs.append(proc)
        assert domain == 221
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def test_a_process_keeps_its_own_claim() -> None:
    domain = domain_lock.claim_domain(223, 224)
    try:
        assert domain_lock.claim_domain(223, 224) == domain
    finally:
        domain_lock.release_domain(domain)
