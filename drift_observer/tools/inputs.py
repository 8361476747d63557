"""The one input path of every tool that reads a recording (docs/recordings.md, last paragraph).

``replay``, ``identify``, ``tune``, ``plot`` and ``export`` take as IN a rosbag2 bag (a
directory), a bare ``.mcap``, an MDF4/MDF3 file or a CSV file, with the same options:

* the channel options of ``convert`` (``--model``, ``--sensor``, ``--speed``, ``--fuel``,
  ``--truth``, ``--true-drift``: a channel of an MDF/CSV recording, exact name or regular
  expression) and its CSV and start options (``--delimiter``, ``--decimal``,
  ``--time-column``, ``--encoding``, ``--start``);
* the topic options (``--model-topic``, ``--sensor-topic``, ``--truth-topic``): a topic of a
  bag.

What a path is comes from the format registry (:mod:`drift_observer.io.formats`). A recording
is converted (:func:`~drift_observer.tools.conversion.convert_recording`, the code ``convert``
runs) into a temporary bag that the tool reads exactly as it reads a bag, and
that is removed when the tool is done; so a tool gives the same result for a recording as
for the bag ``convert`` makes of it. Options that do not apply to IN are refused with one
line rather than ignored: a channel or CSV option with a bag, a topic option other than the
default with a recording (the converted bag has the default topics). Error messages name IN,
never the temporary bag.

This module is the one owner of "the bag to read for an IN": :func:`bag_input` (a path and
:class:`~.conversion.RecordingOptions`, for ``fleet``) and :func:`input_bag` (the command
line's ``args``, for the other tools) both open a recording through
:func:`open_recording_as_bag`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from ..core.topics import (
    FUEL_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    SPEED_TOPIC,
    TRUTH_TOPIC,
    same_topic,
)
from ..errors import CliError, DriftObserverError
from ..io.formats import is_recording_path
from ..io.links import check_links
from .conversion import (
    CONVERT_PROG,
    ROLES,
    RecordingOptions,
    add_recording_arguments,
    convert_recording,
    recording_options_from_args,
)

__all__ = [
    "CSV_OPTIONS",
    "add_input_arguments",
    "bag_input",
    "input_bag",
    "is_recording_path",
    "open_recording_as_bag",
    "scratch_bag_name",
]

#: The CSV/start options: (argparse dest, option).
CSV_OPTIONS: tuple[tuple[str, str], ...] = (
    ("delimiter", "--delimiter"), ("decimal", "--decimal"), ("time_column", "--time-column"),
    ("encoding", "--encoding"), ("start", "--start"),
)
_TOPIC_OPTIONS = (("model_topic", "--model-topic", MODEL_TOPIC),
                  ("sensor_topic", "--sensor-topic", SENSOR_TOPIC),
                  ("truth_topic", "--truth-topic", TRUTH_TOPIC),
                  ("speed_topic", "--speed-topic", SPEED_TOPIC),
                  ("fuel_topic", "--fuel-topic", FUEL_TOPIC))


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """The channel, CSV and start options of an MDF/CSV IN (the same as ``convert``'s)."""
    add_recording_arguments(p)


def _given(args: argparse.Namespace) -> list[str]:
    """The recording options given on the command line."""
    given = [r.option for r in ROLES if getattr(args, f"ch_{r.name}", None) is not None]
    given += [opt for dest, opt in CSV_OPTIONS if getattr(args, dest, None) is not None]
    return given


def _check_options(args: argparse.Namespace, recording: bool, hint: str) -> None:
    if recording:
        for dest, opt, default in _TOPIC_OPTIONS:
            value = getattr(args, dest, default)
            if value is not None and not same_topic(value, default):
                role = opt.removesuffix("-topic")
                raise CliError(f"{opt} names a topic of a bag; {args.input} is an MDF/CSV "
                               f"recording: name its channel with {role}", exit_code=2)
        return
    given = _given(args)
    if given:
        raise CliError(f"{', '.join(given)}: for an MDF/CSV recording; {args.input} is a bag "
                       f"(name its topics with --model-topic, --sensor-topic, --truth-topic)"
                       + hint, exit_code=2)


def open_recording_as_bag(
    path: str | os.PathLike[str],
    options: RecordingOptions,
    tmpdir: str | os.PathLike[str],
    warnings: TextIO | None = sys.stderr,
    prog: str = CONVERT_PROG,
) -> Path:
    """Convert a recording into a bag inside ``tmpdir`` (which the caller removes) and return
    the bag's path: how ``replay`` takes an MDF/CSV file as IN (same channel options)."""
    out = Path(tmpdir) / scratch_bag_name(path)
    convert_recording(path, out, options, overwrite=True, warnings=warnings, prog=prog)
    return out


def scratch_bag_name(path: str | os.PathLike[str]) -> str:
    """``<name>.bag`` for the bag a recording is converted into. A name of over 200 bytes is
    cut to its first 200 at a character boundary (a file system takes 255 at most, and the
    bag's own .mcap inside adds its suffix); a name that is not UTF-8 (the bag stores its
    file names as UTF-8) becomes ``recording.bag``."""
    try:
        raw = Path(path).name.encode("utf-8")
    except UnicodeEncodeError:
        return "recording.bag"
    return f"{raw[:200].decode('utf-8', errors='ignore')}.bag"


@contextlib.contextmanager
def bag_input(
    path: str | os.PathLike[str],
    options: RecordingOptions | None = None,
    tmpdir: str | os.PathLike[str] | None = None,
    warnings: TextIO | None = sys.stderr,
    prog: str = CONVERT_PROG,
) -> Iterator[Path]:
    """The bag to read for an IN that may be a recording: a bag (directory or ``.mcap``) as it
    is; an MDF/CSV file converted (:func:`open_recording_as_bag`) into a temporary directory
    (in ``tmpdir``, default the system's) that is removed on exit. For ``fleet``::

        with bag_input(rec.path, RecordingOptions(), tmpdir=work) as bag:
            replay_bag(bag, out, ...)
    """
    p = Path(path)
    check_links(p)  # a symlink loop: one line naming IN (io/links.py)
    if not is_recording_path(p):
        yield p
        return
    with tempfile.TemporaryDirectory(prefix="drift_observer_", dir=tmpdir) as tmp:
        yield open_recording_as_bag(p, options or RecordingOptions(), tmp, warnings=warnings,
                                    prog=prog)


@contextlib.contextmanager
def input_bag(
    args: argparse.Namespace,
    command: str,
    *,
    warnings: TextIO | None = None,
    hint: str = "",
) -> Iterator[Path]:
    """The bag a tool reads for ``args.input`` (see the module docstring).

    ``command`` names the tool in the conversion's warnings and notes (``drift-observer
    identify: warning: ...``), written to ``warnings`` (default: ``sys.stderr`` at the
    time of the call); ``hint`` is added to the refusal of recording options with a
    bag (``plot``: where its time window options are).

    Raises:
        SymlinkLoop: IN is a symlink loop (one line naming it).
        CliError: an option that does not apply to IN (a usage error: exit code 2).
        DriftObserverError: what reading or converting IN raises, naming IN.
    """
    src = Path(args.input)
    check_links(src)  # a symlink loop: one line naming IN, before its format is asked
    recording = is_recording_path(src)
    _check_options(args, recording, hint)
    if not recording:
        yield src
        return
    options = recording_options_from_args(args)
    with bag_input(src, options, warnings=sys.stderr if warnings is None else warnings,
                   prog=f"drift-observer {command}") as bag:
        try:
            yield bag
        except DriftObserverError as exc:
            text = str(exc)
            if str(bag) not in text:
                raise
            err = type(exc)(text.replace(str(bag), str(src)))
            err.exit_code = exc.exit_code
            raise err from None
