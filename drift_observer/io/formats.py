"""The input formats: one registry that says which reader opens which path.

Every tool that takes an input (``convert``, ``replay``, ``identify``, ``tune``, ``plot``,
``export``, ``fleet``) asks this module what a path is, the way rosbags looks its storage
plugins up in one table: a format is one :class:`InputFormat` entry of :data:`FORMATS`, which
says how the format is recognised from a path (its name: suffixes, or a directory) and, for a
bench recording, how it is opened as a :class:`~drift_observer.io.recording.Recording`.

=========== ====== ================================= ============================
name        kind   recognised by                     opened by
=========== ====== ================================= ============================
``rosbag2`` bag    a directory                       :func:`~.bags.open_bag`
``mcap``    bag    ``.mcap``                         :func:`~.bags.open_bag`
``MDF4``    record ``.mf4``                          :func:`~.mdf.open_mdf`
``MDF``     record ``.mdf``, ``.dat``; the MDF magic :func:`~.mdf.open_mdf`
``CSV``     record ``.csv``, ``.tsv``, ``.txt``      :func:`~.csv_table.open_csv`
=========== ====== ================================= ============================

The names are the ``format`` column of ``drift-observer fleet``'s summary. A bag is read by
:mod:`.bags` as it is; a recording is converted into a bag first (``tools/inputs.py``), so
the tools read every format the same way.

Public API:

* :func:`find_format` -- the entry that claims a path by its name (None: no format does);
* :func:`format_of` -- its name (a one-line :class:`UnknownFormatError` if none);
* :func:`is_recording_path` -- a path a recording format claims (not a bag);
* :func:`open_recording` -- a recording opened by its format (by name, else by its first
  bytes: the MDF magic);
* :func:`register` -- add a format (tests, plugins); see docs/architecture.md, "How to add a
  reader format".
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import FileFormatError
from .csv_table import CSV_SUFFIXES, CsvOptions, open_csv
from .links import check_links
from .mdf import MDF_SUFFIXES, open_mdf
from .recording import Recording, RecordingError, open_recording_file

__all__ = [
    "FORMATS",
    "InputFormat",
    "UnknownFormatError",
    "find_format",
    "format_of",
    "is_recording_path",
    "open_recording",
    "register",
]

#: ``open(path, csv_options)``: a recording of the format.
RecordingOpener = Callable[[Path, CsvOptions | None], Recording]


class UnknownFormatError(FileFormatError):
    """A path that no format of :data:`FORMATS` claims (one-line message)."""


@dataclass(frozen=True)
class InputFormat:
    """One input format of the registry.

    Attributes:
        name: what the format is called (fleet's ``format`` column, messages).
        kind: ``"bag"`` (read by :mod:`.bags` as it is) or ``"recording"`` (opened by
            ``opener`` and converted into a bag by the tools).
        suffixes: the file name suffixes that say the format (lower case); empty for
            ``directory`` formats.
        directory: the format is a directory (a rosbag2 bag), not a file.
        opener: how a recording format is opened (None for a bag format).
        magic: first bytes of a file of the format, to recognise it under another name.
    """

    name: str
    kind: Literal["bag", "recording"]
    suffixes: tuple[str, ...] = ()
    directory: bool = False
    opener: RecordingOpener | None = None
    magic: tuple[bytes, ...] = ()

    def claims(self, path: Path, is_dir: bool) -> bool:
        """Whether this format reads ``path`` by its name (``is_dir``: it is a directory)."""
        if self.directory or is_dir:
            return self.directory and is_dir
        return path.suffix.lower() in self.suffixes


def _open_mdf(path: Path, _csv: CsvOptions | None) -> Recording:
    return open_mdf(path)


def _open_csv(path: Path, csv: CsvOptions | None) -> Recording:
    return open_csv(path, csv)


_MDF_MAGIC = (b"MDF     ", b"UnFinMF ")

#: The registry, in the order paths are matched (the first format that claims a path wins).
FORMATS: list[InputFormat] = [
    InputFormat("rosbag2", "bag", directory=True),
    InputFormat("mcap", "bag", suffixes=(".mcap",)),
    InputFormat("MDF4", "recording", suffixes=(".mf4",), opener=_open_mdf),
    InputFormat("MDF", "recording", suffixes=tuple(s for s in MDF_SUFFIXES if s != ".mf4"),
                opener=_open_mdf, magic=_MDF_MAGIC),
    InputFormat("CSV", "recording", suffixes=CSV_SUFFIXES, opener=_open_csv),
]


def register(fmt: InputFormat) -> None:
    """Add ``fmt`` to :data:`FORMATS` (after the others: an earlier claim wins)."""
    if any(f.name == fmt.name for f in FORMATS):
        raise ValueError(f"a format named {fmt.name!r} is registered already")
    if fmt.kind == "recording" and fmt.opener is None:
        raise ValueError(f"format {fmt.name!r}: a recording format needs an opener")
    FORMATS.append(fmt)


def find_format(path: str | os.PathLike[str], is_dir: bool | None = None) -> InputFormat | None:
    """The format that claims ``path`` by its name (a directory: rosbag2), or None.

    ``is_dir``: whether ``path`` is a directory, if the caller knows (None: asked of the file
    system; False: judge the name alone, e.g. of an output path).
    """
    p = Path(path)
    is_dir = p.is_dir() if is_dir is None else is_dir
    return next((f for f in FORMATS if f.claims(p, is_dir)), None)


def _known_names() -> str:
    return ", ".join(f"{f.name} ({'directory' if f.directory else ', '.join(f.suffixes)})"
                     for f in FORMATS)


def format_of(path: str | os.PathLike[str], is_dir: bool | None = None) -> str:
    """The name of ``path``'s format (``rosbag2``, ``mcap``, ``MDF4``, ``MDF``, ``CSV``);
    ``is_dir`` as for :func:`find_format`.

    Raises:
        UnknownFormatError: no format claims the path's name.
    """
    fmt = find_format(path, is_dir)
    if fmt is None:
        raise UnknownFormatError(f"{path}: not a known input format (known: {_known_names()})")
    return fmt.name


def is_recording_path(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a file to read as a bench recording (MDF or CSV), not a bag."""
    fmt = find_format(path)
    return fmt is not None and fmt.kind == "recording"


def open_recording(path: str | os.PathLike[str], csv: CsvOptions | None = None) -> Recording:
    """Open a recording by its format: its name, else its first bytes (the MDF magic).

    ``csv`` is the CSV dialect override (formats other than CSV ignore it).

    Raises:
        RecordingError: a directory, or a file no recording format claims (one line).
    """
    p = Path(path)
    check_links(p, error=RecordingError)  # a loop is one line, not "not a recording"
    if p.is_dir():
        raise RecordingError(f"{p}: a directory, not a recording (MDF or CSV file)")
    fmt = find_format(p)
    if fmt is None or fmt.opener is None:
        with open_recording_file(p) as f:  # regular files only (io/safe_read.py)
            head = f.read(max((len(m) for g in FORMATS for m in g.magic), default=0))
        fmt = next((g for g in FORMATS if g.opener is not None
                    and any(head == m for m in g.magic)), None)
    if fmt is None or fmt.opener is None:
        raise RecordingError(
            f"{p}: not a recording: expected an MDF file ({', '.join(MDF_SUFFIXES)}) or a CSV "
            "file (.csv)"
        )
    return fmt.opener(p, csv)
