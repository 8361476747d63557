"""Output paths that may be written: never an input, never content that is not ours to replace.

Every command that writes a file or a bag (``replay``, ``plot``, ``identify``/``tune --out``,
``synth``, ``convert``, ``export``) checks its output with :func:`check_output` before it
writes anything. The rules:

* OUT is never one of the inputs, inside one (a rosbag2 directory), one of an input's data
  files (also through a symlink or a hard link), nor a directory that holds an input. Paths
  are compared after resolving symlinks and ``..``. This holds whether or not replacing is
  allowed.
* An existing OUT is replaced only when ``force`` is given, and only if it holds what the
  command writes (``replaceable``): by default a bag, i.e. a rosbag2 directory
  (``metadata.yaml`` and ``.mcap`` files, nothing else) or an ``.mcap`` file. Anything else
  (a directory with other files, a regular file of another kind, a device) is refused, so a
  mistyped OUT cannot delete data.
* A symlink loop (OUT itself, a folder above it, or an input) is one line naming it, never
  replaced (:mod:`.links`).
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path

from ..errors import OutputError
from .links import OutputSymlinkLoop, check_links, resolve
from .safe_read import open_binary

__all__ = ["Replaceable", "bag_content", "check_output", "file_with_suffix"]

#: First bytes of every MCAP file (the format's magic).
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: ``replaceable(path)``: None if an existing ``path`` may be replaced, else the reason why not.
Replaceable = Callable[[Path], str | None]


def _is_mcap_file(path: Path) -> bool:
    """An ``.mcap`` regular file that starts with the MCAP magic (or is empty)."""
    if path.suffix != ".mcap":
        return False
    try:
        with open_binary(path) as f:  # a FIFO named x.mcap is no MCAP file (and no hang)
            head = f.read(len(MCAP_MAGIC))
    except (OSError, ValueError):
        return False
    return head in (b"", MCAP_MAGIC)


def bag_content(path: Path) -> str | None:
    """Whether the existing ``path`` is a bag (replaceable by a bag): None, or why not.

    A bag is a rosbag2 directory holding ``metadata.yaml`` and ``.mcap`` files and nothing
    else, or an ``.mcap`` file. A dangling symlink holds nothing and may be replaced.
    """
    if path.is_symlink() and not path.exists():
        return None
    if path.is_dir():
        try:
            names = sorted(p.name for p in path.iterdir())
        except OSError as exc:
            return f"is a directory that cannot be listed ({exc.strerror or exc})"
        if "metadata.yaml" not in names:
            return "is a directory but not a rosbag2 bag (no metadata.yaml)"
        other = [n for n in names if n != "metadata.yaml" and not _is_mcap_file(path / n)]
        if other:
            shown = ", ".join(other[:3]) + (", ..." if len(other) > 3 else "")
            return f"is a directory that holds more than a bag ({shown})"
        return None
    if path.is_file():
        if path.suffix != ".mcap":
            return "is a file that is not a bag (.mcap)"
        if not _is_mcap_file(path):
            return "is not an MCAP file (no MCAP magic)"
        return None
    return "is neither a regular file nor a directory"


def file_with_suffix(*suffixes: str) -> Replaceable:
    """A ``replaceable`` rule for file outputs: a regular file whose name ends in a suffix."""
    wanted = tuple(s.lower() for s in suffixes)

    def check(path: Path) -> str | None:
        if path.is_symlink() and not path.exists():
            return None
        if not path.is_file():
            return "is not a regular file"
        if not path.name.lower().endswith(wanted):
            return f"is a file that is not {' or '.join(wanted)}"
        return None

    return check


def _identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of what ``path`` points to, or None if it does not exist."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino) if stat.S_ISREG(st.st_mode) else None


def _relation(out: Path, inp: Path) -> str | None:
    """How the output ``out`` would hit the input ``inp`` (None: it does not)."""
    target = resolve(out, error=OutputSymlinkLoop)
    source = resolve(inp)  # a looping input: one line naming it (io/links.py)
    if target == source:
        return "is the input"
    if source in target.parents:
        return "is inside the input"
    if target in source.parents:
        return "holds the input"
    data: list[Path] = [source]
    if source.is_dir():
        with contextlib.suppress(OSError):  # unreadable: the checks above still hold
            data += [resolve(p) for p in source.iterdir()]
    if any(target == p for p in data[1:]):  # a symlinked member of a bag directory
        return "is a data file of the input"
    out_id = _identity(out)
    if out_id is not None and any(_identity(p) == out_id for p in data):
        return "is a data file of the input (a hard link to it)"
    return None


def check_output(
    out: str | os.PathLike[str],
    inputs: Iterable[str | os.PathLike[str]],
    force: bool,
    replaceable: Replaceable = bag_content,
) -> Path:
    """Refuse an output path that would overwrite an input or content it may not replace.

    Args:
        out: the output path.
        inputs: every input path the command reads (bags, recordings).
        force: whether an existing ``out`` may be replaced at all.
        replaceable: which existing content ``force`` may replace (default: a bag, see
            :func:`bag_content`; :func:`file_with_suffix` for file outputs).

    Returns:
        ``out`` as a :class:`~pathlib.Path`.

    Raises:
        OutputError: one line naming ``out``, the input it hits and how, or why the existing
            content is not replaced; or ``out`` (or a folder above it) is a symlink loop.
    """
    path = Path(out)
    check_links(path, error=OutputSymlinkLoop)  # OUT or a folder above it loops: one line
    for inp in inputs:
        how = _relation(path, Path(inp))
        if how is not None:
            raise OutputError(f"{path} {how} {inp}: write the output to another path")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():  # before anything is written: a command commits all or none
        what = "does not exist" if not parent.exists() else "is not a directory"
        raise OutputError(f"{path}: directory {parent} {what}")
    if path.exists() or path.is_symlink():
        if not force:
            raise OutputError(f"{path} exists already (not replaced without --force)")
        reason = replaceable(path)
        if reason is not None:
            raise OutputError(f"{path} {reason}: refusing to replace it")
    return path
