"""``drift-observer convert IN OUT``: a bench recording (MDF4/MDF3 or CSV) as a rosbag2 bag.

Each selected channel becomes the std_msgs/Float64 messages of its topic, one message per
sample, stamped (log time) with the recording's absolute start plus the sample's time on the
channel's own time base:

=========== ================== ==============================================
option      topic              default
=========== ================== ==============================================
``--model``  ``nox/model``      a channel named ``nox/model`` (required)
``--sensor`` ``nox/sensor``     a channel named ``nox/sensor`` (required)
``--speed``  ``engine/speed``   a channel named ``engine/speed``, if any
``--fuel``   ``engine/fuel_mass`` a channel named ``engine/fuel_mass``, if any
``--truth``  ``nox/truth``      a channel named ``nox/truth``, if any
=========== ================== ==============================================

(the defaults are what ``drift-observer export`` names its channels, so an exported file
converts back without options). A channel is named exactly or by a regular expression
(:func:`~drift_observer.io.recording.select_channel`); an unknown or ambiguous one is a
one-line error listing the closest names. An invalid sample (MDF invalidation bit, a
non-numeric CSV cell) is written as a NaN message: the node and ``replay`` count it as a
rejected sample and hold nothing. Channel units go into the bag's custom_data under
:data:`UNITS_KEY` (JSON ``{"nox/model": "ppm", ...}``), the source file and channel names under
:data:`SOURCE_KEY`; a NOx channel whose unit is not ppm is a warning (values are copied as
they are). The absolute start is the file's (MDF header; CSV time stamps or ``# start:``),
replaced by ``--start``; a CSV with relative seconds and no start counts from the epoch, with a
warning.

The channel groups are read in parallel, record range by record range, and merged by time
into the bag, so memory stays flat in the recording's length. OUT (a rosbag2 directory, or a
bare ``.mcap``) is written atomically: on any error nothing is left behind; OUT may not be IN.

:func:`open_recording_as_bag` converts into a temporary directory, for ``replay`` to take a
recording as its input directly.

This module is the command line; the conversion is :mod:`.conversion` (whose names, with
:func:`~drift_observer.io.formats.open_recording` and the bag inputs of :mod:`.inputs`, stay
importable from here).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import CliError
from ..io.csv_table import format_iso_ns
from ..io.formats import is_recording_path, open_recording
from ..io.recording import Recording
from .conversion import (
    ROLES,
    SOURCE_KEY,
    UNITS_KEY,
    ChannelRole,
    ConvertResult,
    RecordingOptions,
    add_recording_arguments,
    convert_recording,
    recording_options_from_args,
)
from .inputs import bag_input, open_recording_as_bag

__all__ = [
    "ROLES",
    "SOURCE_KEY",
    "UNITS_KEY",
    "ChannelRole",
    "ConvertResult",
    "RecordingOptions",
    "add_arguments",
    "add_recording_arguments",
    "bag_input",
    "convert_recording",
    "is_recording_path",
    "open_recording",
    "open_recording_as_bag",
    "recording_options_from_args",
    "run",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer convert``."""
    p = parser
    p.add_argument("input", type=Path, metavar="IN",
                   help="bench recording: MDF4/MDF3 (.mf4, .mdf, .dat) or CSV (.csv)")
    p.add_argument("output", type=Path, metavar="OUT", nargs="?",
                   help="output bag (directory; or a file ending in .mcap)")
    add_recording_arguments(p)
    p.add_argument("--list", action="store_true",
                   help="list the recording's channels (name, unit, group/column) and exit")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--force", action="store_true",
                   help="replace OUT if it exists and is a bag; never an input")


def format_channels(rec: Recording) -> str:
    """The ``--list`` table."""
    where = "column" if rec.kind == "CSV" else "group"
    lines = [f"{rec.path}: {rec.kind}, start "
             + ("-" if rec.start_ns is None else format_iso_ns(rec.start_ns))
             + f", {len(rec.channels)} channels",
             f"  {where:>6}  {'unit':<12} name (comment)"]
    for c in rec.channels:
        comment = f" ({c.comment})" if c.comment else ""
        lines.append(f"  {c.qualifier:>6}  {c.unit or '-':<12} {c.name}{comment}")
    return "\n".join(lines)


def channels_dict(rec: Recording) -> dict[str, object]:
    """The ``--list --json`` document: the file, its format and start, and every channel."""
    where = "column" if rec.kind == "CSV" else "group"
    return {
        "input": str(rec.path), "format": rec.kind,
        "start": None if rec.start_ns is None else format_iso_ns(rec.start_ns),
        "start_ns": rec.start_ns,
        "channels": [{"name": c.name, "unit": c.unit, "comment": c.comment,
                      where: c.qualifier, "qualified": c.qualified} for c in rec.channels],
    }


def format_result(res: ConvertResult) -> str:
    """Human-readable summary of a conversion."""
    lines = [f"converted {res.input} ({res.format}, start {format_iso_ns(res.start_ns)}) -> "
             f"{res.output} in {res.elapsed_s:.2f} s"]
    for t in res.topics:
        lines.append(f"  {t.topic:<17} <- {t.channel!r} [{t.unit or '-'}] {t.samples} samples"
                     + (f" ({t.invalid} invalid)" if t.invalid else ""))
    if res.skipped:
        lines.append(f"  {res.skipped} other channel(s) not converted: no channel option names "
                     "them and their names are no topics (a/b)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``drift-observer convert``."""
    options = recording_options_from_args(args)
    if args.list:
        with open_recording(args.input, options.csv) as rec:
            print(json.dumps(channels_dict(rec), allow_nan=False) if args.json
                  else format_channels(rec))
        return 0
    if args.output is None:
        raise CliError("OUT is required (or give --list to see the channels)")
    res = convert_recording(args.input, args.output, options, overwrite=args.force,
                            warnings=sys.stderr)
    print(json.dumps(res.as_dict()) if args.json else format_result(res))
    return 0
