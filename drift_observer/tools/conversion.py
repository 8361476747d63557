"""Converting a bench recording (MDF/CSV) into a rosbag2 bag: the engine of ``convert``.

What ``drift-observer convert`` runs, and what every tool given an MDF/CSV IN runs first
(``tools/inputs.py``): the channel roles and their options (:data:`ROLES`,
:func:`add_recording_arguments`, :class:`RecordingOptions`), the choice of channels, the
absolute time of every sample, and the merge of the channel groups by time into a
:class:`~drift_observer.io.bags.BagWriter` (:func:`convert_recording`). The behaviour is
described for users in :mod:`drift_observer.tools.convert`, which re-exports these names.

The recording is opened through the format registry (:func:`~drift_observer.io.formats.
open_recording`), so a format added there converts without a change here.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import numpy.typing as npt

from ..core.topics import (
    FUEL_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    SPEED_TOPIC,
    TRUE_DRIFT_TOPIC,
    TRUTH_TOPIC,
    is_topic_name,
    recorded_name,
    same_topic,
)
from ..core.unit_names import unit_status
from ..errors import CliError
from ..io.bags import BagWriter, Series
from ..io.csv_table import CsvOptions, format_iso_ns, parse_start
from ..io.formats import find_format, open_recording
from ..io.outputs import check_output
from ..io.recording import (
    ChannelInfo,
    Recording,
    RecordingError,
    Samples,
    check_time_ns,
)

__all__ = [
    "CONVERT_PROG",
    "ROLES",
    "SOURCE_KEY",
    "UNITS_KEY",
    "ChannelRole",
    "ConvertResult",
    "RecordingOptions",
    "TopicSummary",
    "add_recording_arguments",
    "convert_recording",
    "recording_options_from_args",
]

#: custom_data key of the topics' units (JSON object topic -> unit).
UNITS_KEY = "drift_observer.units"
#: custom_data key of where a converted bag comes from (JSON: file, format, start, channels).
SOURCE_KEY = "drift_observer.source"
#: The program named in the warnings of a conversion (``drift-observer convert: warning: ...``).
CONVERT_PROG = "drift-observer convert"


@dataclass(frozen=True)
class ChannelRole:
    """A topic a recording's channel can feed, and the option that names the channel."""

    name: str  # attribute of the argparse namespace / RecordingOptions.channels key
    option: str
    topic: str
    required: bool
    nox: bool  # a NOx signal: expected in ppm


ROLES: tuple[ChannelRole, ...] = (
    ChannelRole("model", "--model", MODEL_TOPIC, True, True),
    ChannelRole("sensor", "--sensor", SENSOR_TOPIC, True, True),
    ChannelRole("speed", "--speed", SPEED_TOPIC, False, False),
    ChannelRole("fuel", "--fuel", FUEL_TOPIC, False, False),
    ChannelRole("truth", "--truth", TRUTH_TOPIC, False, True),
    ChannelRole("true_drift", "--true-drift", TRUE_DRIFT_TOPIC, False, True),
)


@dataclass(frozen=True)
class RecordingOptions:
    """How to read a recording: channel selectors per role (``ROLES`` names; absent = the
    default), the CSV dialect overrides and an absolute start (ns since the epoch) replacing
    the file's."""

    channels: dict[str, str] = field(default_factory=dict)
    csv: CsvOptions = field(default_factory=CsvOptions)
    start_ns: int | None = None


@dataclass
class TopicSummary:
    """One converted channel."""

    topic: str
    channel: str
    unit: str
    samples: int = 0
    invalid: int = 0


@dataclass
class ConvertResult:
    """What :func:`convert_recording` wrote (``as_dict`` is the ``--json`` output)."""

    input: str
    output: str
    format: str
    start_ns: int
    topics: list[TopicSummary] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: remarks that are not problems (a unit accepted as a known equivalent)
    notices: list[str] = field(default_factory=list)
    #: channels not converted (no channel option names them and their name is no topic)
    skipped: int = 0
    elapsed_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        """Plain, JSON-serialisable dict."""
        return {
            "input": self.input,
            "output": self.output,
            "format": self.format,
            "start": format_iso_ns(self.start_ns),
            "start_ns": self.start_ns,
            "topics": {
                t.topic: {"channel": t.channel, "unit": t.unit, "samples": t.samples,
                          "invalid": t.invalid}
                for t in self.topics
            },
            "warnings": self.warnings,
            "notices": self.notices,
            "skipped_channels": self.skipped,
            "elapsed_s": self.elapsed_s,
        }


def _select(rec: Recording, options: RecordingOptions) -> dict[ChannelInfo, list[ChannelRole]]:
    chosen: dict[ChannelInfo, list[ChannelRole]] = {}
    for role in ROLES:
        given = options.channels.get(role.name)
        if given is None and not role.required:
            ch = next((c for c in rec.channels if same_topic(c.name, role.topic)), None)
            if ch is None:
                continue
        else:
            selector = role.topic if given is None else given
            try:
                ch = rec.select(selector, option=role.option)
            except ValueError as exc:
                if given is None:
                    raise type(exc)(
                        f"{exc} (no {role.option} given: name the {role.topic} channel)"
                    ) from None
                raise
        chosen.setdefault(ch, []).append(role)
    return chosen


def _extras(rec: Recording, chosen: dict[ChannelInfo, list[ChannelRole]]
            ) -> tuple[dict[ChannelInfo, list[ChannelRole]], list[str]]:
    """The channels carried on their own name as a topic: every channel named like a ROS
    topic (``a/b``: what ``export`` writes, e.g. ``nox/estimate``, ``/bench/nox/drift``) that
    no channel option took and whose topic no option feeds. Returns them and why others
    named like a topic were left out."""
    taken = {recorded_name(r.topic) for roles in chosen.values() for r in roles}
    extras: dict[ChannelInfo, list[ChannelRole]] = {}
    why: list[str] = []
    seen: set[str] = set()
    for ch in rec.channels:
        if ch in chosen or not is_topic_name(ch.name):
            continue
        bare = recorded_name(ch.name)
        if bare in taken:
            why.append(f"channel {ch.qualified!r} not converted: its topic {ch.name} is fed by "
                       "a channel option")
            continue
        if bare in seen:
            why.append(f"channel {ch.qualified!r} not converted: the recording has another "
                       f"channel named {ch.name!r} (name it with a channel option)")
            continue
        seen.add(bare)
        extras[ch] = [ChannelRole(f"topic:{ch.name}", "", ch.name, False, False)]
    return extras, why


def _warn(out: TextIO | None, text: str, prog: str = CONVERT_PROG, kind: str = "warning") -> None:
    if out is not None:
        out.write(f"{prog}: {kind}: {text}\n")
        out.flush()


class _Anchor:
    """Absolute ns of a run: relative seconds from ``start_ns``; absolute stamps shifted by
    ``shift_ns`` (``--start`` minus the file's start)."""

    def __init__(self, start_ns: int, shift_ns: int) -> None:
        self.start_ns = start_ns
        self.shift_ns = shift_ns

    def __call__(self, s: Samples, what: str = "time stamps"
                 ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        values = s.values
        time_ = s.time
        if not s.absolute:
            ok = np.isfinite(time_)
            if not bool(ok.all()):  # refused, as a CSV time cell that is not a number is
                k = int(np.argmin(ok))
                raise RecordingError(f"{what}: time stamp {float(time_[k])!r} of sample {k} "
                                     "is not a finite number of seconds")
        t = Samples(time_, values).time_ns(self.start_ns, what)
        if s.absolute and self.shift_ns and t.size:
            for end in (int(t.min()), int(t.max())):
                check_time_ns(end + self.shift_ns, what)
            t = t + np.int64(self.shift_ns)
        return t, values


def convert_recording(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    options: RecordingOptions | None = None,
    *,
    overwrite: bool = False,
    warnings: TextIO | None = None,
    prog: str = CONVERT_PROG,
) -> ConvertResult:
    """Convert a recording to a bag (see :mod:`drift_observer.tools.convert`); warnings
    (non-ppm NOx unit, no start time, an empty channel) go to ``warnings`` as they arise and
    into the result.

    Raises:
        RecordingError, ChannelSelectionError, BagError, CliError: one-line reasons; OUT is
        then left as it was.
    """
    t0 = time.perf_counter()
    opts = options or RecordingOptions()
    src_p, out_p = Path(src), Path(out)
    _check_out(src_p, out_p, overwrite)
    with open_recording(src_p, opts.csv) as rec:
        chosen = _select(rec, opts)
        notes: list[str] = list(getattr(rec, "notes", []))
        start, shift = _start(rec, opts, notes)
        notices = _unit_remarks(chosen, notes)
        extras, left_out = _extras(rec, chosen)
        result = ConvertResult(str(src_p), str(out_p), rec.kind, start, warnings=notes,
                               notices=notices + left_out)
        result.skipped = len(rec.channels) - len(chosen) - len(extras)
        chosen = {**chosen, **extras}
        summary = {ch: [TopicSummary(recorded_name(r.topic), ch.name, ch.unit) for r in roles]
                   for ch, roles in chosen.items()}
        for text in notes:
            _warn(warnings, text, prog)
        for text in result.notices:
            _warn(warnings, text, prog, "note")
        with BagWriter(out_p, overwrite=overwrite) as writer:
            _write_bag(rec, chosen, summary, _Anchor(start, shift), writer, src_p)
        _collect_topics(result, summary, warnings, prog)
    result.elapsed_s = time.perf_counter() - t0
    return result


def _check_out(src: Path, out: Path, overwrite: bool) -> None:
    """Refuse an OUT that is an input or not ours to replace, or that names a recording."""
    check_output(out, [src], overwrite)
    fmt = find_format(out, is_dir=False)  # by the name alone: OUT may not exist yet
    if fmt is not None and fmt.kind == "recording":
        raise CliError(f"{out}: OUT is a bag (a directory, or a .mcap file), not "
                       f"{out.suffix}; to write MDF or CSV use 'drift-observer export'")


def _start(rec: Recording, opts: RecordingOptions, notes: list[str]) -> tuple[int, int]:
    """The absolute start (ns) of the bag and the shift of absolute stamps (``--start``
    minus the file's start); a note in ``notes`` if the recording has no start."""
    if opts.start_ns is not None:
        start = opts.start_ns
        return start, 0 if rec.start_ns is None else start - rec.start_ns
    if rec.start_ns is not None:
        return rec.start_ns, 0
    notes.append("the recording has no absolute start time (relative seconds only); "
                 "log times count from 1970-01-01T00:00:00Z (give --start)")
    return 0, 0


def _unit_remarks(chosen: dict[ChannelInfo, list[ChannelRole]], notes: list[str]) -> list[str]:
    """Each chosen channel's unit checked for its topic: a unit that is wrong goes to
    ``notes`` (a warning); a known equivalent is returned (a notice)."""
    notices: list[str] = []
    for ch, roles in chosen.items():
        for r in roles:
            ok, reason = unit_status(r.topic, ch.unit)
            if reason is None:
                continue
            what = f"{r.option} channel {ch.name!r} ({r.topic})"
            if ok:
                notices.append(f"{what}: {reason}")
            else:
                notes.append(f"{what} {reason}; its values are copied as they are")
    return notices


def _write_bag(
    rec: Recording,
    chosen: dict[ChannelInfo, list[ChannelRole]],
    summary: dict[ChannelInfo, list[TopicSummary]],
    anchor: _Anchor,
    writer: BagWriter,
    src: Path,
) -> None:
    """The bag's custom_data (units, source), its topics and every sample (:func:`_merge`)."""
    units = {recorded_name(r.topic): ch.unit for ch, roles in chosen.items()
             for r in roles}
    source = {"file": str(src), "format": rec.kind, "start": format_iso_ns(anchor.start_ns),
              "channels": {recorded_name(r.topic): ch.qualified for ch, roles in chosen.items()
                           for r in roles}}
    writer.set_custom_data(UNITS_KEY, json.dumps(units, sort_keys=True))
    writer.set_custom_data(SOURCE_KEY, json.dumps(source, sort_keys=True))
    for topic in units:
        writer.add_topic(topic)
    _merge(rec, chosen, summary, anchor, writer)
    if not any(t.samples for items in summary.values() for t in items):
        # before the bag is committed: a recording of no samples (a header-only
        # CSV) is refused naming the file, never an empty bag nor a temporary path
        raise RecordingError(f"{src}: the selected channels hold no samples "
                             f"({rec.kind}: header only?)")


def _collect_topics(result: ConvertResult, summary: dict[ChannelInfo, list[TopicSummary]],
                    warnings: TextIO | None, prog: str) -> None:
    """The converted topics into ``result``, in the order of :data:`ROLES` (then by name);
    a warning for each channel of no samples."""
    for ch, items in summary.items():
        result.topics += items
        if items and items[0].samples == 0:
            text = f"channel {ch.name!r} ({items[0].topic}) has no samples"
            result.warnings.append(text)
            _warn(warnings, text, prog)
    order = {recorded_name(r.topic): i for i, r in enumerate(ROLES)}
    result.topics.sort(key=lambda t: (order.get(t.topic, len(order)), t.topic))


def _merge(
    rec: Recording,
    chosen: dict[ChannelInfo, list[ChannelRole]],
    summary: dict[ChannelInfo, list[TopicSummary]],
    anchor: _Anchor,
    writer: BagWriter,
) -> None:
    """Read every time base's stream, the one furthest behind first, into ``writer``.

    A stream's later samples are stamped at or after the last one read from it (checked), so
    everything before the minimum over the streams still open is complete and is flushed.
    Only the run being written is held (memory flat in the recording's length).
    """
    streams: list[Iterator[dict[ChannelInfo, Samples]]] = rec.streams(list(chosen))
    last: dict[int, int] = dict.fromkeys(range(len(streams)), -(2**63))
    chan_last: dict[ChannelInfo, int] = {}
    while last:
        i = min(last, key=last.__getitem__)
        batch = _next_batch(rec, streams[i], chosen, summary, anchor, chan_last)
        if batch is None:
            del last[i]
            writer.write({}, upto_ns=min(last.values()) if last else None)
            continue
        for s in batch.values():
            last[i] = max(last[i], int(s.t_ns[-1]))
        writer.write(batch, upto_ns=min(last.values()))
        del batch  # before the next run is read


def _next_batch(
    rec: Recording,
    stream: Iterator[dict[ChannelInfo, Samples]],
    chosen: dict[ChannelInfo, list[ChannelRole]],
    summary: dict[ChannelInfo, list[TopicSummary]],
    anchor: _Anchor,
    chan_last: dict[ChannelInfo, int],
) -> dict[str, Series] | None:
    """The next run of a stream as topic -> messages (None at its end); times checked."""
    item = next(stream, None)
    if item is None:
        return None
    batch: dict[str, Series] = {}
    for ch, s in item.items():
        t, v = anchor(s, f"{rec.path}: channel {ch.name!r}")
        if t.size == 0:
            continue
        prev = chan_last.get(ch)
        back = np.flatnonzero(t[1:] < t[:-1])
        if (prev is not None and int(t[0]) < prev) or back.size:
            at = int(t[0]) if back.size == 0 else int(t[back[0] + 1])
            raise RecordingError(
                f"{rec.path}: channel {ch.name!r}: time stamps go backwards (at "
                f"{(at - anchor.start_ns) / 1e9:.9g} s); a channel's time base must be "
                "non-decreasing"
            )
        chan_last[ch] = int(t[-1])
        invalid = int(np.count_nonzero(np.isnan(v)))
        for topic_summary, role in zip(summary[ch], chosen[ch]):
            topic_summary.samples += int(t.size)
            topic_summary.invalid += invalid
            batch[role.topic] = Series(t, v)
    return batch


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    """The channel options (``--model`` ...) and the CSV/start options (convert, replay)."""
    g = p.add_argument_group("channels of an MDF/CSV recording (exact name or regular "
                             "expression; NAME@N picks group/column N)")
    for role in ROLES:
        need = f"default: a channel named {role.topic}" + ("" if role.required else ", if any")
        g.add_argument(role.option, dest=f"ch_{role.name}", metavar="CH", default=None,
                       help=f"channel for {role.topic} ({need})")
    c = p.add_argument_group("CSV dialect (detected; these override) and start time")
    c.add_argument("--delimiter", metavar="C", help="field separator: ',' ';' or tab")
    c.add_argument("--decimal", metavar="C", choices=(".", ","), help="decimal separator")
    c.add_argument("--time-column", metavar="NAME", help="the time column's name")
    c.add_argument("--encoding", metavar="ENC", help="text encoding (default UTF-8, else cp1252)")
    c.add_argument("--start", metavar="ISO",
                   help="absolute start of the recording, ISO 8601 (no zone = UTC) or epoch "
                        "seconds; replaces the file's (needed for a CSV with relative seconds)")


def recording_options_from_args(args: argparse.Namespace) -> RecordingOptions:
    """:class:`RecordingOptions` of :func:`add_recording_arguments`' options (ValueError)."""
    channels = {r.name: getattr(args, f"ch_{r.name}") for r in ROLES
                if getattr(args, f"ch_{r.name}", None) is not None}
    csv = CsvOptions(delimiter=args.delimiter, decimal=args.decimal,
                     time_column=args.time_column, encoding=args.encoding)
    start = None if args.start is None else parse_start(args.start)
    return RecordingOptions(channels, csv, start)

