"""What ``fleet`` wrote in OUT: its manifest (``OUT/.drift_observer_fleet.json``, written
before anything else) and the ``--force`` rule that follows from it.

The manifest lists every entry a run writes or may write, relative to OUT: ``summary.csv``,
``summary.json``, ``fleet.png``, ``maps/<map>.yaml`` of every group, ``runs/<run>.replay`` of
every recording (with ``--keep-outputs``; names from :mod:`.fleet_names`). ``--resume`` adds
to it. ``--force`` replaces an existing OUT only if everything in it is in its manifest (or is
a temporary an atomic write of such an entry left behind, ``.<entry>.*``), and then removes
only those entries: a folder that holds anything else (the user's ``maps/``, ``runs/``, a
``summary.csv`` of their own, hidden files, an OUT without a manifest) is refused, naming the
first foreign entry, and nothing in it is touched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..errors import DriftObserverError
from ..io.atomic import atomic_file
from ..io.safe_read import read_json
from .fleet_names import map_name, run_name
from .report import to_json

__all__ = ["MANIFEST", "SUMMARY_FILES", "clear_out", "fleet_out", "planned_entries",
           "read_manifest", "write_manifest"]

#: The manifest's file name in OUT.
MANIFEST = ".drift_observer_fleet.json"
#: What the manifest says it is.
KIND = "drift_observer fleet output"
#: The files directly in OUT.
SUMMARY_FILES = ("summary.csv", "summary.json", "fleet.png")
#: The folders of OUT whose entries are listed one by one.
FOLDERS = ("maps", "runs")


def planned_entries(groups: Iterable[str], recordings: Iterable[str], maps: bool,
                    runs: bool) -> list[str]:
    """Every entry a run with these groups and recordings writes or may write."""
    out = list(SUMMARY_FILES)
    if maps:
        out += [f"maps/{map_name(g)}" for g in sorted(set(groups))]
    if runs:
        out += [f"runs/{run_name(r)}" for r in sorted(set(recordings))]
    return out


def read_manifest(out: Path) -> set[str] | None:
    """The entries OUT's manifest lists; None without a manifest.

    Raises:
        DriftObserverError: one line naming the manifest (not a fleet manifest, unreadable).
    """
    path = out / MANIFEST
    if not (path.exists() or path.is_symlink()):
        return None
    doc: Any = read_json(path, "fleet manifest")
    entries = doc.get("entries") if isinstance(doc, dict) else None
    if (not isinstance(doc, dict) or doc.get("kind") != KIND or not isinstance(entries, list)
            or not all(isinstance(e, str) for e in entries)):
        raise DriftObserverError(f"{path}: not a fleet manifest")
    return set(entries)


def write_manifest(out: Path, entries: Iterable[str]) -> None:
    """Write (or add to) OUT's manifest; OUT exists."""
    try:
        was = read_manifest(out) or set()
    except DriftObserverError:
        was = set()
    doc = {"kind": KIND, "entries": sorted(was | set(entries))}
    with atomic_file(out / MANIFEST) as tmp:
        tmp.write_text(to_json(doc) + "\n")


def _is_ours(name: str, listed: set[str]) -> bool:
    """A listed entry, or a temporary an atomic write of one left behind."""
    return name in listed or (name.startswith(".") and any(
        name.startswith(f".{x}.") for x in listed))


def _foreign(out: Path, listed: set[str]) -> str | None:
    """The first entry of OUT (in name order, folders walked) that is not ``listed``."""
    top = {e for e in listed if "/" not in e} | {MANIFEST}
    for entry in sorted(os.listdir(out)):
        if entry in FOLDERS and (out / entry).is_dir() and not (out / entry).is_symlink():
            inner = {e.split("/", 1)[1] for e in listed if e.startswith(f"{entry}/")}
            for name in sorted(os.listdir(out / entry)):
                if not _is_ours(name, inner):
                    return f"{entry}/{name}"
        elif not _is_ours(entry, top):
            return entry
    return None


def fleet_out(path: Path) -> str | None:
    """Whether an existing OUT may be replaced (``--force``): None, or why not (naming the
    first entry fleet did not write)."""
    if path.is_symlink() and not path.exists():
        return None
    if not path.is_dir():
        return "is not a fleet output directory"
    try:
        if not os.listdir(path):
            return None
        listed = read_manifest(path)
        if listed is None:
            first = sorted(os.listdir(path))[0]
            return (f"holds {first} and no fleet manifest ({MANIFEST}): it is not a fleet "
                    "output, or one made before fleet kept a manifest")
        foreign = _foreign(path, listed)
    except OSError as exc:
        return f"cannot be listed ({exc.strerror or exc})"
    except DriftObserverError as exc:
        return f"has a damaged manifest ({exc})"
    if foreign is not None:
        return f"holds {foreign}, which fleet did not write (not in {MANIFEST})"
    return None


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def clear_out(out: Path) -> None:
    """Remove what fleet wrote in OUT (which :func:`fleet_out` found to hold nothing else);
    OUT itself stays. A dangling symlink as OUT is removed."""
    if out.is_symlink() and not out.exists():
        out.unlink()
        return
    if not out.is_dir():
        return
    listed = read_manifest(out) or set()
    for folder in FOLDERS:
        if (out / folder).is_dir() and not (out / folder).is_symlink():
            for name in os.listdir(out / folder):
                _remove(out / folder / name)
            with contextlib.suppress(OSError):
                (out / folder).rmdir()
    for name in os.listdir(out):
        if name != MANIFEST and _is_ours(name, listed | {MANIFEST}):
            _remove(out / name)
    (out / MANIFEST).unlink(missing_ok=True)
