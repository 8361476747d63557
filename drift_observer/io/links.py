"""Symbolic links that cannot be followed: a symlink loop, or a chain longer than the OS allows.

The one check of the I/O layer for them (issue 27, class 4). A path whose symlinks loop
(``a -> b -> a``, ``x -> x``), or that passes more than :data:`MAX_LINKS` of them (the
kernel's own limit, ``ELOOP``), is never opened, listed or resolved: every path the package
reads (:mod:`.safe_read`, :mod:`.bag_reader`, :mod:`.formats`, ``tools/inputs.py``, the fleet
walk) or writes (:mod:`.outputs`, :mod:`.atomic`) is checked here first, and what would have
been ``RuntimeError: Symlink loop from ...`` (``Path.resolve``), ``OSError: [Errno 40] Too
many levels of symbolic links`` (``os.open``, ``os.scandir``) or a silent "no such file"
(``Path.exists`` swallows ``ELOOP``) is one line naming the path::

    replay: error: /data/run.mcap: symlink loop (/data/run.mcap -> /data/b.mcap -> ...)
    replay: error: params file /p.yaml: symlink chain longer than 40 links

Public API: :func:`link_problem` (the reason, or None), :func:`check_links` (raise it, as
:class:`SymlinkLoop` for an input or the ``error`` class given, e.g. :class:`OutputSymlinkLoop`)
and :func:`resolve` (``Path.resolve`` with the check), :func:`is_loop_error` (an exception that
says ``ELOOP``).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from ..errors import InputError, OutputError

__all__ = [
    "MAX_LINKS",
    "OutputSymlinkLoop",
    "SymlinkLoop",
    "check_links",
    "is_loop_error",
    "link_problem",
    "resolve",
]

#: The most symbolic links one path resolution follows (Linux's MAXSYMLINKS).
MAX_LINKS = 40


class SymlinkLoop(InputError, OSError):
    """An input path whose symlinks loop or chain too long (an ``OSError`` too)."""


class OutputSymlinkLoop(OutputError, OSError):
    """An output path whose symlinks loop or chain too long (an ``OSError`` too)."""


def is_loop_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a symlink loop: ``ELOOP``, or pathlib's ``RuntimeError``."""
    if isinstance(exc, OSError):
        return exc.errno == errno.ELOOP
    return isinstance(exc, RuntimeError) and str(exc).startswith("Symlink loop")


def _walk(path: str) -> str:
    """Why following ``path`` fails with ELOOP: the loop it enters, or a chain too long."""
    seen: list[str] = []
    todo = os.path.abspath(path)
    done = "/"
    parts = [p for p in todo.split("/") if p]
    while parts and len(seen) <= MAX_LINKS:
        here = os.path.join(done, parts.pop(0))
        try:
            target = os.readlink(here)
        except OSError:  # not a link (or gone): go on below it
            done = here
            continue
        if here in seen:
            cycle = [*seen[seen.index(here):], here]
            more = " -> ..." if len(cycle) > 4 else ""
            return f"symlink loop ({' -> '.join(cycle[:4])}{more})"
        seen.append(here)
        target = os.path.normpath(os.path.join(done, target))
        parts = [p for p in target.split("/") if p] + parts
        done = "/"
    return f"symlink chain longer than {MAX_LINKS} links (treated as a symlink loop)"


def link_problem(path: str | os.PathLike[str]) -> str | None:
    """``"symlink loop (...)"`` or ``"symlink chain longer than 40 links ..."`` if following
    ``path`` (any of its components) fails with ``ELOOP``; None otherwise (a missing or
    dangling path too: saying so is the caller's job)."""
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return _walk(os.fspath(path))
    except ValueError:  # a NUL byte: not a path the caller can use either way
        return None
    return None


def check_links(path: str | os.PathLike[str], what: str = "",
                error: type[Exception] = SymlinkLoop) -> None:
    """Raise ``error("<what> <path>: symlink loop (...)")`` if ``path`` cannot be followed.

    ``error``: :class:`SymlinkLoop` for an input (default), :class:`OutputSymlinkLoop` for an
    output, or any exception class taking one message (a reader's own, e.g. ``BagError``).
    """
    reason = link_problem(path)
    if reason is not None:
        where = f"{what} {os.fspath(path)}" if what else os.fspath(path)
        raise error(f"{where}: {reason}")


def resolve(path: str | os.PathLike[str], what: str = "",
            error: type[Exception] = SymlinkLoop) -> Path:
    """``Path(path).resolve()`` (not strict), with a loop as :func:`check_links` says it,
    never pathlib's ``RuntimeError``."""
    check_links(path, what, error)
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError) as exc:  # a loop made between the check and here
        if not is_loop_error(exc):
            raise
        where = f"{what} {os.fspath(path)}" if what else os.fspath(path)
        raise error(f"{where}: symlink loop") from None
