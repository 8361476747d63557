"""The recordings of ``fleet``'s inputs: folders walked recursively (a folder with
``metadata.yaml`` is a bag; symlinked folders followed once), each recording once, named
relative to the common root of the inputs and grouped by its folder.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..io.formats import find_format
from ..io.links import link_problem
from .fleet_options import usage

__all__ = ["FleetItem", "discover"]


@dataclass(frozen=True)
class FleetItem:
    """A recording found in the inputs: its path, name (relative to the common root of the
    inputs), group (its folder, relative; ``.`` for the root), format, and why it cannot be
    read at all (a FIFO, a device: never opened), if so. A recording directly in the root is
    in the group named as the root folder (``.`` if a subfolder has that name: distinct
    folders are distinct groups)."""

    path: str
    name: str
    group: str
    format: str
    problem: str | None = None


def _format_of(p: Path, is_dir: bool) -> str:
    """The registry's name of the format (io/formats.py); a named input no format claims is
    read as CSV, the one format without a fixed suffix."""
    fmt = find_format(p, is_dir)
    return fmt.name if fmt is not None else "CSV"


def _is_recording_name(p: Path) -> bool:
    return find_format(p, is_dir=False) is not None


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _walk(top: Path, seen: set[tuple[int, int]]) -> Iterator[tuple[Path, bool, str | None]]:
    """``(path, is_bag_directory, problem)`` of every recording under the folder ``top``, in
    name order; symlinked folders are followed once (a loop ends where it started)."""
    try:
        st = top.stat()
    except OSError:
        return
    ident = (st.st_dev, st.st_ino)
    if ident in seen:
        return
    seen.add(ident)
    if os.path.lexists(top / "metadata.yaml"):  # a bag (replay says if it is a bad one)
        yield top, True, None
        return
    try:
        with os.scandir(top) as it:
            entries = sorted(it, key=lambda e: e.name)
    except OSError as exc:
        yield top, True, f"cannot list the folder: {exc.strerror or exc}"
        return
    for e in entries:
        if e.name.startswith("."):  # hidden: temporaries of atomic writes, .git, ...
            continue
        p = Path(e.path)
        try:
            if e.is_dir():  # follows a symlink; loops are cut by ``seen``
                yield from _walk(p, seen)
                continue
            if not _is_recording_name(p):
                continue
            mode = e.stat().st_mode
        except OSError as exc:  # a dangling symlink, a vanished entry, a symlink loop
            if _is_recording_name(p):
                yield p, False, link_problem(p) or f"cannot be read: {exc.strerror or exc}"
            continue
        yield p, False, None if stat.S_ISREG(mode) else f"is {_kind(mode)}, not a recording file"


def discover(inputs: Sequence[str | os.PathLike[str]]) -> tuple[Path, list[FleetItem]]:
    """The common root of ``inputs`` and every recording in them (folders searched
    recursively; a folder with ``metadata.yaml`` is a bag), each once, in name order.

    Raises:
        CliError: an input that does not exist (exit 2).
    """
    found: list[tuple[Path, bool, str | None]] = []
    seen: set[tuple[int, int]] = set()
    tops: list[Path] = []
    for raw in inputs:
        p = Path(raw)
        try:
            st = p.stat()
        except OSError as exc:
            raise usage(f"{p}: {link_problem(p) or exc.strerror or 'cannot be read'}") from None
        a = Path(os.path.abspath(p))
        if stat.S_ISDIR(st.st_mode):
            is_bag = os.path.lexists(p / "metadata.yaml")
            tops.append(a.parent if is_bag else a)
            found += list(_walk(p, seen))
        else:
            tops.append(a.parent)
            found.append((p, False, None if stat.S_ISREG(st.st_mode)
                          else f"is {_kind(st.st_mode)}, not a recording file"))
    root = Path(os.path.commonpath([str(t) for t in tops])) if tops else Path.cwd()
    recs: dict[str, tuple[Path, bool, str | None]] = {}
    real: set[str] = set()
    for p, is_dir, problem in found:
        a = Path(os.path.abspath(p))
        key = os.path.realpath(a)
        if problem is None and key in real:  # the same recording reached twice (symlinks,
            continue  # overlapping inputs); a FIFO or device gets its row under each name
        real.add(key)
        recs.setdefault(a.relative_to(root).as_posix(), (p, is_dir, problem))
    folders = {Path(n).parent.as_posix() for n in recs}
    # the root's own recordings are in the group named as the root, unless a subfolder has
    # that name too (benches/benches/): then "." (two folders are never one group)
    root_group = root.name if root.name and root.name not in folders else "."
    items = []
    for name, (p, is_dir, problem) in recs.items():
        folder = Path(name).parent.as_posix()
        group = folder if folder != "." else root_group
        items.append(FleetItem(str(Path(os.path.abspath(p))), name, group,
                               _format_of(p, is_dir), problem))
    return root, sorted(items, key=lambda r: r.name)
