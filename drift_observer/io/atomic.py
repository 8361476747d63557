"""Atomic outputs: readers see the old file or the complete new one, never half of it.

:func:`atomic_file` writes one file through a temporary beside it. :func:`termination_guard`
keeps any atomic write's promise when the process is told to stop: while a guard is open,
SIGTERM and SIGHUP (whose default action kills the process on the spot, leaving the
temporary behind) raise :class:`Terminated` in the main thread instead, so the write's
cleanup runs like it does for Ctrl-C; the exit status is still ``128 + signal``.
:class:`~drift_observer.io.bags.BagWriter` holds a guard while its bag is open.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

from .links import OutputSymlinkLoop, check_links

__all__ = [
    "Terminated",
    "TerminationGuard",
    "atomic_file",
    "creating_temporary",
    "fsync_dir",
    "named_os_error",
    "termination_guard",
]

#: Signals a guard turns into :class:`Terminated` (those that ``kill``, service managers and
#: a closing terminal send; SIGINT already raises ``KeyboardInterrupt``).
GUARDED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGHUP)


class Terminated(SystemExit):
    """SIGTERM or SIGHUP arrived during an atomic write.

    A ``SystemExit`` (exit status ``128 + signum``, like a process killed by the signal), so
    it passes ``except Exception`` handlers, runs every cleanup on its way out and ends the
    process without a traceback.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum


class _Guards:
    """Process-wide state of the open guards (main thread only)."""

    def __init__(self) -> None:
        self.depth = 0
        self.previous: dict[int, Any] = {}
        self.fired = False
        self.held = False
        self.pending: int | None = None

    def handler(self, signum: int, frame: FrameType | None) -> None:
        prev = self.previous.get(signum)
        if callable(prev):  # someone (the node, play) handles it: let them
            prev(signum, frame)
            return
        if self.fired:  # a second signal during the cleanup of the first: let it finish
            return
        if self.held:  # creating a temporary: raise once its name is known
            self.pending = signum
            return
        self.fired = True
        raise Terminated(signum)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Defer a signal until the block is done (creating a temporary and keeping its
        name must not be split by the exception)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        self.held, self.pending = True, None
        try:
            yield
        finally:
            self.held = False
        if self.pending is not None and not self.fired:
            self.fired = True
            raise Terminated(self.pending)

    def enter(self) -> bool:
        if threading.current_thread() is not threading.main_thread():
            return False
        if self.depth == 0:
            self.previous = {}
            self.fired = False
            for sig in GUARDED_SIGNALS:
                prev = signal.getsignal(sig)
                # SIG_IGN is respected; None means a handler installed outside Python
                # (e.g. by a C library), which we must not replace.
                if prev is None or prev == signal.SIG_IGN:
                    continue
                self.previous[sig] = prev
                signal.signal(sig, self.handler)
        self.depth += 1
        return True

    def exit(self) -> None:
        self.depth -= 1
        if self.depth == 0:
            for sig, prev in self.previous.items():
                signal.signal(sig, prev)
            self.previous = {}


_GUARDS = _Guards()


class TerminationGuard:
    """An open guard; :meth:`close` it once the write is complete or cleaned up (idempotent).

    Opening it in a thread other than the main one does nothing (only the main thread
    receives signals in Python).
    """

    def __init__(self) -> None:
        self._open = _GUARDS.enter()

    def close(self) -> None:
        if self._open:
            self._open = False
            _GUARDS.exit()


def creating_temporary() -> contextlib.AbstractContextManager[None]:
    """Wrap the creation of a temporary and the assignment of its name in this: a guarded
    signal arriving meanwhile is raised right after the block (once cleanup can find it)."""
    return _GUARDS.hold()


@contextlib.contextmanager
def termination_guard() -> Iterator[None]:
    """While open, SIGTERM and SIGHUP raise :class:`Terminated` (see the module).

    Guards nest; the previous handlers come back when the last one closes. A signal whose
    handler is a Python function (e.g. a node's shutdown handler) still goes to it, and an
    ignored signal stays ignored.
    """
    guard = TerminationGuard()
    try:
        yield
    finally:
        guard.close()


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """Flush a directory entry (a completed rename) to disk, where the OS allows it."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def named_os_error(exc: OSError, path: Path, tmp: Path | None = None) -> OSError:
    """``exc`` naming ``path`` (a full disk's ``write`` error names no file, and one about
    the temporary would name a path the user never gave); the same type (errno kept)."""
    if exc.filename not in (None, str(tmp) if tmp is not None else None):
        return exc
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(
    target: str | os.PathLike[str], suffix: str = ".tmp", durable: bool = False
) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it over ``target`` on success.

    On any exception (including ``KeyboardInterrupt``, and SIGTERM/SIGHUP through
    :func:`termination_guard`) the temporary file is removed and ``target`` is left as it
    was. With ``durable`` the file and the directory entry are also fsynced, so the new
    content survives a crash or power loss once this returns.

    Raises:
        FileNotFoundError: the target's directory does not exist (the CLI reports it as one
            line; the node's checkpointing counts it as a failed write).
        OutputSymlinkLoop: the target or a folder above it is a symlink loop (an
            ``OSError`` too, counted the same way; :mod:`.links`).
    """
    path = Path(target)
    directory = path.parent if str(path.parent) else Path(".")
    check_links(path, error=OutputSymlinkLoop)  # the target or its folder loops: one line
    if not directory.is_dir():
        raise FileNotFoundError(f"{path}: directory {directory} does not exist")
    with termination_guard():
        tmp: Path | None = None
        try:
            with creating_temporary():
                fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix,
                                            dir=directory)
                tmp = Path(name)
                os.close(fd)
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
            yield tmp
            if durable:
                with open(tmp, "rb+") as f:
                    os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as exc:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise named_os_error(exc, path, tmp) from None
        except BaseException:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise
    if durable:
        fsync_dir(directory)
