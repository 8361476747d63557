"""Crash-safe checkpoint of the drift estimate θ̂ (the paper stores only θ in non-volatile memory).

The file is a small JSON document. :func:`save_state` writes it atomically: a temporary file
in the same directory is written and fsync'ed, renamed over the target (``os.replace`` is
atomic on POSIX), and the directory is fsync'ed so the rename itself survives a power cut.
A reader therefore sees either the previous checkpoint or the new one, never a torn file.

:func:`load_state` treats a missing file as normal (first start) and a corrupt one (unreadable,
not JSON, wrong format, a drift that is non-finite or outside the plausible bound) as a
problem to report: the file is renamed aside to ``<name>.corrupt-<UTC timestamp>`` for
inspection and the caller starts from ``initial_drift``. Only a regular file is read, and at
most :data:`MAX_STATE_BYTES` of it: a FIFO, a device (a symlink to ``/dev/zero``), a
directory or a socket is ``"unusable"`` (left alone, no persistence), so a wrong path can
neither hang the reader nor fill its memory.

:class:`StateStore` holds an advisory lock (``flock``) on ``<state_file>.lock`` while it
uses a state file, so two processes never write one file: the second is refused with
:class:`StateFileBusy`, which names the holder's pid.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import re
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import FileFormatError, InputError
from .atomic import atomic_file, fsync_dir
from .safe_read import (
    FileMissing,
    FileTooLarge,
    NotRegularFile,
    UnreadableFile,
    file_kind,
    parse_json,
    read_bytes,
)

__all__ = [
    "FORMAT",
    "LOCK_SUFFIX",
    "MAX_STATE_BYTES",
    "LoadResult",
    "StateFileBusy",
    "StateLock",
    "StateStore",
    "check_free",
    "copy_aside",
    "load_state",
    "remove_orphan_temporaries",
    "save_state",
    "unusable_reason",
]

#: ``format`` field of a checkpoint file.
FORMAT = "drift_observer.state/1"
#: A checkpoint is a few hundred bytes, a few hundred kB with a large drift map; a larger
#: file is not one (and is not read whole).
MAX_STATE_BYTES = 4 * 1024 * 1024
#: The advisory lock beside a state file: ``<state_file>.lock``.
LOCK_SUFFIX = ".lock"


class StateFileBusy(InputError):
    """The state file is locked by another process (another node uses it)."""


@dataclass(frozen=True)
class LoadResult:
    """Outcome of :func:`load_state`.

    ``status`` is ``"ok"`` (``drift`` holds the restored value), ``"missing"``, ``"corrupt"``
    (``reason`` says why, ``moved_to`` is where the bad file was kept) or ``"unusable"``
    (not a regular file: ``reason`` says what it is; left alone).
    """

    status: str
    drift: float | None = None
    reason: str = ""
    moved_to: Path | None = None
    saved_at: str = ""
    #: The checkpoint's other fields (e.g. ``drift_std``, ``drift_map``), for the caller to
    #: validate; empty unless ``status`` is ``"ok"``.
    extra: dict[str, Any] = field(default_factory=dict)


def unusable_reason(path: str | Path) -> str:
    """Why ``path`` cannot be a state file (it exists and is not a regular file, symlinks
    followed), or ``""`` if it can (a regular file, or nothing there yet)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return ""
    except OSError as exc:
        return f"{path}: {exc.strerror or exc}"
    if stat.S_ISREG(st.st_mode):
        return ""
    return f"{path} is {file_kind(st.st_mode)}, not a regular file"


def save_state(path: str | Path, drift: float, extra: dict[str, Any] | None = None) -> None:
    """Atomically write ``drift`` (and ``extra`` fields) to ``path``.

    Raises ``ValueError`` for a non-finite drift and ``OSError`` if the file cannot be written
    (the previous checkpoint is then left untouched).
    """
    if not math.isfinite(drift):
        raise ValueError(f"drift must be finite to be saved, got {drift!r}")
    target = Path(path)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "drift": float(drift),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if extra:
        doc.update({k: v for k, v in extra.items() if k not in doc})
    data = (json.dumps(doc, sort_keys=True) + "\n").encode()
    with atomic_file(target, durable=True) as tmp:
        tmp.write_bytes(data)


def _parse(data: bytes, drift_bound: float) -> tuple[float, str, dict[str, Any]]:
    try:
        doc = parse_json(data.decode(), "checkpoint")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not a JSON checkpoint ({exc})") from None
    except FileFormatError as exc:
        raise ValueError(f"not a JSON checkpoint ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} checkpoint")
    drift = doc.get("drift")
    if isinstance(drift, bool) or not isinstance(drift, (int, float)):
        raise ValueError(f"drift is not a number: {drift!r}")
    if not math.isfinite(drift):
        raise ValueError(f"drift is not finite: {drift!r}")
    if abs(drift) > drift_bound:
        raise ValueError(
            f"drift {drift:g} ppm is outside the plausible +-{drift_bound:g} ppm "
            "(the valid_range span)"
        )
    extra = {k: v for k, v in doc.items() if k not in ("format", "drift", "saved_at")}
    return float(drift), str(doc.get("saved_at", "")), extra


def _keep_aside(target: Path) -> Path | None:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = target.with_name(f"{target.name}.corrupt-{stamp}")
    n = 1
    while aside.exists():
        aside = target.with_name(f"{target.name}.corrupt-{stamp}-{n}")
        n += 1
    try:
        os.replace(target, aside)
    except OSError:
        return None
    fsync_dir(target.parent if str(target.parent) else Path("."))
    return aside


def _read_capped(target: Path) -> bytes:
    """The content of a regular file of at most MAX_STATE_BYTES (:mod:`safe_read`, the one
    reader of every file: opened without blocking, checked with ``fstat``, capped)."""
    return read_bytes(target, "state file", MAX_STATE_BYTES)


def load_state(path: str | Path, drift_bound: float = math.inf) -> LoadResult:
    """Read a checkpoint; a corrupt file (or one whose ``|drift|`` exceeds ``drift_bound``)
    is moved aside, a file that is not a regular one is left alone (see the module
    docstring)."""
    target = Path(path)
    reason = unusable_reason(target)  # before opening: a device is never opened
    if reason:
        return LoadResult("unusable", reason=reason)
    try:
        data = _read_capped(target)
    except FileMissing:
        return LoadResult("missing")
    except NotRegularFile as exc:
        return LoadResult("unusable", reason=str(exc))
    except FileTooLarge as exc:
        return LoadResult("corrupt", reason=str(exc), moved_to=_keep_aside(target))
    except UnreadableFile as exc:
        return LoadResult("corrupt", reason=str(exc))
    try:
        drift, saved_at, extra = _parse(data, drift_bound)
    except ValueError as exc:
        return LoadResult("corrupt", reason=str(exc), moved_to=_keep_aside(target))
    return LoadResult("ok", drift=drift, saved_at=saved_at, extra=extra)


def copy_aside(path: str | Path, label: str) -> Path | None:
    """Copy the checkpoint ``path`` to ``<name>.<label>-<UTC timestamp>`` (kept for
    inspection while the file itself stays in use); None if that fails."""
    target = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = target.with_name(f"{target.name}.{label}-{stamp}")
    n = 1
    while aside.exists():
        aside = target.with_name(f"{target.name}.{label}-{stamp}-{n}")
        n += 1
    try:
        data = _read_capped(target)
        with atomic_file(aside, durable=True) as tmp:
            tmp.write_bytes(data)
    except (OSError, ValueError):
        return None
    return aside


class StateLock:
    """An exclusive advisory lock (``flock``) on ``<path>.lock``, held until :meth:`release`.

    ``flock`` locks belong to the open file, so a second holder is refused even in the same
    process, and the lock goes away with the process (``kill -9`` leaves no stale lock).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = f"{path}{LOCK_SUFFIX}"
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock (no-op if held). Raises :class:`StateFileBusy` if another holder
        has it and ``OSError`` if the lock file cannot be created (e.g. no directory)."""
        if self._fd is not None:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NONBLOCK | os.O_NOCTTY
                     | os.O_CLOEXEC, 0o666)
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OSError(errno.EINVAL, f"{self.path} is not a regular file")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip()
                who = f"pid {holder}" if holder.isdigit() else "another process"
                raise StateFileBusy(
                    f"state_file {str(self.path)[:-len(LOCK_SUFFIX)]} is in use by {who} "
                    f"(it holds {self.path}); give each node its own state_file"
                ) from None
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def release(self) -> None:
        """Give the lock up (the lock file stays: removing it would race a new holder)."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


#: errno of a lock file that cannot be created because the disk takes no writes.
_NO_WRITE_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOSPC,
                              errno.EDQUOT})
#: How old an orphan temporary must be before it is removed (s): a writer that was killed
#: (``kill -9`` during a checkpoint) left it; one that is alive holds the lock anyway.
ORPHAN_AGE_S = 60.0


def remove_orphan_temporaries(path: str | Path, min_age_s: float = ORPHAN_AGE_S) -> list[Path]:
    """Remove the temporaries a killed checkpoint writer left beside ``path``; call it only
    while holding the state file's lock (so no live writer of this file exists).

    Only our own pattern (``.<name>.<8 random characters>.tmp``, what
    :func:`~drift_observer.io.atomic.atomic_file` creates), only regular files (never a
    symlink), only those of this user, only those older than ``min_age_s``. Returns them.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    pattern = re.compile(rf"\.{re.escape(target.name)}\.[A-Za-z0-9_]{{8}}\.tmp")
    removed: list[Path] = []
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        if not pattern.fullmatch(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if (stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid()
                    and now - st.st_mtime >= min_age_s):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def check_free(path: str | Path) -> None:
    """Raise :class:`StateFileBusy` if another holder has the lock of ``path``."""
    probe = StateLock(path)
    with contextlib.suppress(OSError):
        probe.acquire()
    probe.release()


class StateStore:
    """A locked checkpoint file that is only rewritten when θ̂ changed since the last save.

    ``path`` empty means persistence is disabled: :meth:`open` returns ``"missing"`` and
    :meth:`save` does nothing. So does a path that is not a regular file (:attr:`problem`).
    A drift outside ``+-drift_bound`` is neither restored nor saved.
    """

    def __init__(self, path: str | Path, drift_bound: float = math.inf) -> None:
        self.path = str(path)
        self.drift_bound = drift_bound
        self.saves = 0
        self.failures = 0
        self.last_error = ""
        #: Why persistence is off although a path is set ("" if it is on).
        self.problem = ""
        self._last_saved: float | None = None
        self._lock = StateLock(self.path)
        #: Why the state file is only read (a read-only or full disk), "" if it is not.
        self.read_only = ""
        #: Orphan temporaries of a killed writer removed when the file was taken.
        self.removed_orphans: list[Path] = []

    @property
    def enabled(self) -> bool:
        """True if a usable state file is configured."""
        return bool(self.path) and not self.problem

    def _take(self, path: str) -> None:
        """Lock and check ``path`` and make it the state file (raises StateFileBusy, and
        then nothing changed)."""
        if path == self.path and self._lock.held:
            self.problem, self._last_saved, self.last_error = "", None, ""
            return
        lock = StateLock(path)
        problem = unusable_reason(path) if path else ""
        read_only = ""
        if path and not problem:
            try:
                lock.acquire()
            except FileNotFoundError:  # no directory (yet): locked once it exists
                pass
            except StateFileBusy:
                raise
            except OSError as exc:
                why = f"cannot lock {lock.path}: {exc.strerror or exc}"
                if exc.errno in _NO_WRITE_ERRNOS and os.path.isfile(path):
                    # A read-only or full disk: the checkpoint there is still restored;
                    # the writes fail (counted, said once) until the disk allows them.
                    read_only = why
                else:  # a lock that is no regular file
                    problem = why
        self._lock.release()
        self._lock = lock
        self.path, self.problem, self._last_saved, self.last_error = path, problem, None, ""
        self.read_only = read_only
        if lock.held:
            self.removed_orphans = remove_orphan_temporaries(path)

    def load(self) -> LoadResult:
        """Lock the state file and restore its checkpoint (see :func:`load_state`).

        Raises :class:`StateFileBusy` if another process holds it. ``"unusable"`` turns
        persistence off (:attr:`problem`)."""
        self._take(self.path)
        if not self.path:
            return LoadResult("missing")
        if self.problem:
            return LoadResult("unusable", reason=self.problem)
        result = load_state(self.path, self.drift_bound)
        if result.status == "ok":
            self._last_saved = result.drift
        elif result.status == "unusable":
            self.problem = result.reason
        return result

    def check(self, path: str | Path) -> None:
        """Raise :class:`StateFileBusy` if ``path`` is held by another store or process
        (what :meth:`set_path` would refuse), without taking it."""
        if str(path) and not (str(path) == self.path and self._lock.held):
            check_free(path)

    def set_path(self, path: str | Path) -> None:
        """Checkpoint to another file from now on (the next save writes it). Raises
        :class:`StateFileBusy` if another process holds it (then nothing changes)."""
        self._take(str(path))

    @staticmethod
    def directory_missing(path: str | Path) -> str:
        """A one-line notice if the directory of ``path`` does not exist, else ``""``."""
        if not str(path):
            return ""
        directory = Path(path).parent
        if directory.is_dir():
            return ""
        return (f"cannot write {path}: directory {directory} does not exist (no checkpoint "
                "is written until it does)")

    def save(self, drift: float, extra: dict[str, Any] | None = None, force: bool = False) -> bool:
        """Checkpoint ``drift`` if it changed (or ``force``); returns True if written.

        A failed write is counted and its reason kept in :attr:`last_error` (no exception),
        so a full disk does not stop the filter. A non-finite or implausible drift is not
        written (its reason is in :attr:`last_error`).
        """
        if not self.enabled:
            return False
        if not force and self._last_saved == drift:
            return False
        if not (abs(drift) <= self.drift_bound):  # False for NaN
            self.last_error = (f"drift {drift:g} ppm is outside the plausible "
                               f"+-{self.drift_bound:g} ppm: not checkpointed")
            return False
        try:
            self._lock.acquire()  # a no-op once held; the directory may exist by now
            save_state(self.path, drift, extra)
        except StateFileBusy as exc:
            self.failures += 1
            self.last_error = str(exc)
            return False
        except OSError as exc:
            self.failures += 1
            self.last_error = (self.directory_missing(self.path)
                               or f"cannot write {self.path}: {exc.strerror or exc}")
            return False
        self._last_saved = drift
        self.saves += 1
        self.last_error = ""
        return True

    def close(self) -> None:
        """Release the lock (after the final checkpoint)."""
        self._lock.release()
