"""The Dask side of ``fleet``: a :class:`distributed.LocalCluster` of single-threaded worker
processes started and stopped here (:data:`LOCAL_CONFIG`), or a client of an existing
cluster (``--scheduler``), its workers checked, and every close bounded so that it never
replaces an exception already on its way. ``dask`` and ``distributed`` (the ``fleet`` extra)
are imported only through :func:`distributed` (one line when they are missing).
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from collections.abc import Callable, Iterator
from typing import Any

from ..errors import InputError, exception_text, import_extra
from ..io.atomic import creating_temporary
from ..io.recording import one_line
from .fleet_options import DEFAULT_CONNECT_TIMEOUT_S, FleetOptions
from .fleet_probe import probe_scheduler
from .fleet_summary import own_version
from .fleet_task import worker_versions

__all__ = [
    "ALLOWED_FAILURES",
    "CONNECT_TIMEOUT_S",
    "LOCAL_CONFIG",
    "check_workers",
    "client_for",
    "distributed",
    "local_client",
    "then",
]

#: Retries of a task whose worker died (Dask's ``allowed-failures``) on the local cluster.
ALLOWED_FAILURES = 1


#: Settings of the local cluster: one retry of a task whose worker died; each worker holds
#: only the task it runs (``worker-saturation`` 1: with more, a task queued behind one that
#: kills the worker would die with it, and twice is a failed row); and the workers' own
#: periodic chores (event-loop tick, system and memory monitors) woken less often, so they
#: take the GIL from the replay less (docs/fleet.md: up to 1.5x faster on a loaded machine).
#: config/dask-fleet.yaml holds the same for a cluster of one's own (a test keeps them equal).
LOCAL_CONFIG: dict[str, Any] = {"distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                                "distributed.scheduler.worker-saturation": 1.0,
                                "distributed.admin.tick.interval": "1s",
                                "distributed.admin.system-monitor.interval": "5s",
                                "distributed.worker.memory.monitor-interval": "1s",
                                # Dask's statistical profiler samples every thread's stack
                                # every 10 ms, holding the GIL the replay needs: 1 worker
                                # took ~1.25x the in-process loop with it on.
                                "distributed.worker.profile.enabled": False,
                                # Dask's default also sets MALLOC_TRIM_THRESHOLD_=65536 in each
                                # worker, which turns off glibc's dynamic mmap threshold: every
                                # large numpy array is then mmap'ed and page-faulted anew, and a
                                # replay took 1.7x as long (0.61 -> 1.02 s for a 6000 s bag).
                                # None: not set (Dask's own way of unsetting one).
                                "distributed.nanny.pre-spawn-environ": {
                                    "MALLOC_TRIM_THRESHOLD_": None,
                                    "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                                    "OPENBLAS_NUM_THREADS": 1}}
#: Seconds to wait for the first worker (a loaded machine starts a local one slowly); an
#: existing scheduler has ``--connect-timeout`` to answer.
CONNECT_TIMEOUT_S = 20.0


def distributed() -> Any:
    """The ``distributed`` package (the ``fleet`` extra), or
    :class:`~drift_observer.errors.MissingExtraError` (one line)."""
    import_extra("dask", "fleet", "fleet", "Dask")
    return import_extra("distributed", "fleet", "fleet", "Dask")


@contextlib.contextmanager
def then(close: Callable[[], object], what: str) -> Iterator[None]:
    """The block, then ``close()``, whatever happens. A close that fails (a ``TimeoutError()``
    with no text when a loaded machine shuts Dask down slowly) does not replace an exception
    already on its way: a SIGTERM's ``Terminated`` (exit 143), Ctrl-C, a task's error go on
    (it was: ``drift-observer fleet: error:`` and exit 1). Alone it is one line naming
    ``what``."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            close()
        raise
    try:
        close()
    except Exception as exc:
        raise InputError(f"{what}: {exception_text(exc)}") from None


@contextlib.contextmanager
def local_client(workers: int, local_dir: str) -> Iterator[Any]:
    """A LocalCluster of single-threaded worker processes on loopback (no dashboard), and
    its client; both closed on the way out, whatever happens."""
    import logging

    d = distributed()
    dask = import_extra("dask", "fleet", "fleet", "Dask")
    cluster: Any = None
    def close_cluster() -> None:
        if cluster is not None:
            cluster.close()

    with dask.config.set(LOCAL_CONFIG), then(close_cluster, "closing the local Dask cluster"):
        with creating_temporary():  # a SIGTERM meanwhile is raised once it can be closed
            cluster = d.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None,
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.CRITICAL, local_directory=local_dir)
        client = d.Client(cluster)
        with then(client.close, "closing the Dask client"):
            client.register_plugin(ignore_sigint_plugin())
            yield client


@contextlib.contextmanager
def remote_client(address: str, timeout: float = DEFAULT_CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """The client of the scheduler at ``address``, after the handshake of
    :func:`~drift_observer.tools.fleet_probe.probe_scheduler` found one there (each within
    ``timeout`` seconds)."""
    d = distributed()
    probe_scheduler(address, timeout)
    try:
        client = d.Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"scheduler {address}: cannot connect: {one_line(str(exc))}") from None
    with then(client.close, f"scheduler {address}: closing the client"):
        yield client


def check_workers(client: Any) -> None:
    """At least one worker, and every worker has this drift_observer (the tasks run its
    code)."""
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except (TimeoutError, OSError):
        raise InputError(f"the scheduler has no workers (none came within "
                         f"{CONNECT_TIMEOUT_S:g} s)") from None
    try:
        versions = client.run(worker_versions)
    except Exception as exc:
        raise InputError(f"the workers cannot run drift_observer: {one_line(str(exc))}") from None
    other = {w: v["drift_observer"] for w, v in versions.items()
             if v.get("drift_observer") != own_version()}
    if other:
        w, v = next(iter(other.items()))
        raise InputError(f"worker {w} runs drift_observer {v}, this client {own_version()}: "
                         "install the same version on every worker")



@contextlib.contextmanager
def client_for(opts: FleetOptions) -> Iterator[Any]:
    """The client of ``--scheduler``, or of a local cluster started (and stopped) here."""
    if opts.scheduler is not None:
        with remote_client(opts.scheduler, opts.connect_timeout) as client:
            yield client
        return
    with tempfile.TemporaryDirectory(prefix="drift_observer_fleet_") as local:
        n = opts.workers or len(os.sched_getaffinity(0)) or 1
        with local_client(n, local) as client:
            yield client


def ignore_sigint_plugin() -> Any:
    """Worker plugin of the local cluster: Ctrl-C in the terminal reaches the whole process
    group; the workers leave it to the command, which stops them in order."""
    base: Any = import_extra("distributed.diagnostics.plugin", "fleet", "fleet",
                             "Dask").WorkerPlugin

    class IgnoreSigint(base):  # type: ignore[misc]
        name = "drift-observer-ignore-sigint"

        def setup(self, worker: Any) -> None:
            with contextlib.suppress(ValueError):  # not the main thread: nothing to do
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreSigint()
