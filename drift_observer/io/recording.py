"""A bench recording (MDF or CSV, as a test bench writes it): channels on their own time bases.

A recording has an absolute start time, :attr:`Recording.start_ns` (ns since the epoch, UTC;
``None`` when the file does not say, e.g. a CSV with relative seconds only), and channels
(:class:`ChannelInfo`: name, unit, comment and where the channel lives in the file). A
channel's samples come in runs (:class:`Samples`): time stamps on the channel's own time base
(float64 seconds relative to the start, or int64 ns since the epoch) and float64 values.
A value is NaN where the file marks the sample invalid (MDF invalidation bits, a non-numeric
CSV cell): a sample that exists but says "no valid value", never a zero.

Channels sharing a time base (an MDF channel group, a CSV file's time column) are read
together: :meth:`Recording.streams` gives one time-ordered iterator per time base, so a
consumer can merge them by time with flat memory.

Channels are chosen by exact name or regular expression (:func:`select_channel`): the exact
name wins; otherwise ``NAME@N`` names the channel ``NAME`` of group ``N`` (MDF) or column
``N`` (CSV, 1-based), which disambiguates a name the file holds twice; otherwise the selector
is a regular expression that must match exactly one channel (a full match first, then a
search). Anything else is a one-line :class:`ChannelSelectionError` naming the closest
channel names.
"""

from __future__ import annotations

import abc
import contextlib
import difflib
import os
import re
import signal
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from ..errors import DriftObserverError, FileFormatError, InputError
from .safe_read import open_binary

__all__ = [
    "MAX_TIME_NS",
    "NS_PER_S",
    "ChannelInfo",
    "ChannelSelectionError",
    "Recording",
    "RecordingError",
    "Samples",
    "check_recording_file",
    "check_time_ns",
    "concat_samples",
    "one_line",
    "open_recording_file",
    "select_channel",
]

NS_PER_S = 1_000_000_000
#: The latest time a bag holds: log times are ns since the epoch in an int64 (and >= 0).
MAX_TIME_NS = 2**63 - 1
#: The range of :data:`MAX_TIME_NS`, for messages.
TIME_RANGE = "1970-01-01 .. 2262-04-11 (int64 ns since the epoch)"


def check_time_ns(ns: float, what: str) -> int:
    """``ns`` as an int if a bag can hold it (0 <= ns <= :data:`MAX_TIME_NS`), else a
    one-line :class:`RecordingError` starting with ``what`` (the file, the channel).

    Any number is accepted (an int beyond int64, a float such as 1e400 or NaN), and
    nothing is converted before it is checked, so no OverflowError and no numpy warning.
    """
    ok = isinstance(ns, int) or (isinstance(ns, float) and ns == ns and abs(ns) != float("inf"))
    if not ok or not 0 <= ns <= MAX_TIME_NS:
        shown = f"{ns:.6g}" if isinstance(ns, float) else str(ns)
        raise RecordingError(f"{what}: time {shown} ns is outside {TIME_RANGE}")
    return int(ns)

FloatArray = npt.NDArray[np.float64]
Int64Array = npt.NDArray[np.int64]

#: closest names listed in a selection error
_CLOSEST = 6


class RecordingError(FileFormatError):
    """A recording that cannot be read (not an MDF file, truncated, a ragged CSV): one line."""


class ChannelSelectionError(InputError):
    """A channel selector that names no channel, or several (one line, closest names)."""


def open_recording_file(path: str | os.PathLike[str]) -> BinaryIO:
    """A recording opened for reading after the one reader's checks (:mod:`safe_read`): a
    regular file (a FIFO, a device, a directory, a symlink to one: one line, never a hang).

    Raises:
        RecordingError: missing, not a regular file, unreadable; one line naming the file.
    """
    try:
        return open_binary(path)
    except DriftObserverError as exc:
        raise RecordingError(str(exc)) from None


def check_recording_file(path: str | os.PathLike[str]) -> None:
    """:func:`open_recording_file`'s checks, for a library that opens the path itself."""
    open_recording_file(path).close()


def one_line(text: str) -> str:
    """``text`` with line breaks replaced by spaces (error messages stay one line)."""
    return " ".join(text.splitlines()) if ("\n" in text or "\r" in text) else text


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of a recording.

    Attributes:
        name: the channel name as the file spells it (CSV: the header without ``[unit]``).
        unit: physical unit (``""`` if the file gives none).
        comment: the channel's comment or description (``""`` if none).
        group: MDF data group index (CSV: 0).
        index: channel index within its group (CSV: 0-based column index).
        qualifier: ``N`` of the unambiguous form ``NAME@N`` (MDF: the group; CSV: the
            1-based column).
    """

    name: str
    unit: str = ""
    comment: str = ""
    group: int = 0
    index: int = 0
    qualifier: int = 0

    @property
    def qualified(self) -> str:
        """``NAME@N``: names this channel even if the file holds the name twice."""
        return f"{self.name}@{self.qualifier}"


@dataclass(frozen=True)
class Samples:
    """A run of one channel's samples, time-ordered.

    ``time`` is the channel's own time base: float64 seconds relative to the recording's
    start, or int64 ns since the epoch (absolute). ``values`` are float64, NaN where the
    sample is invalid.
    """

    time: FloatArray | Int64Array
    values: FloatArray

    @property
    def absolute(self) -> bool:
        """True if ``time`` is absolute int64 ns, False if float64 seconds from the start."""
        return bool(self.time.dtype == np.int64)

    def __len__(self) -> int:
        return int(self.values.size)

    def time_ns(self, start_ns: int, what: str = "time stamps") -> Int64Array:
        """Absolute time stamps (int64 ns since the epoch); ``start_ns`` anchors relative ones.

        Relative seconds are rounded to the nearest ns: float64 seconds resolve a ns exactly
        for offsets below about 26 days (2**52 ns / 2), far beyond any one recording. A time
        a bag cannot hold (before 1970, after 2262, e.g. 1e12 s) is a one-line
        :class:`RecordingError` starting with ``what`` (checked before any conversion).
        """
        if self.absolute:
            return self.time.astype(np.int64, copy=False)
        start_ns = check_time_ns(start_ns, what)
        sec = self.time.astype(np.float64, copy=False)
        if sec.size:
            lo, hi = float(sec.min()), float(sec.max())
            for s in (lo, hi):  # in exact Python arithmetic: no overflow, no warning
                check_time_ns(start_ns + s * 1e9, what)
        rel = np.rint(sec * 1e9)
        out: Int64Array = rel.astype(np.int64) + np.int64(start_ns)
        return out


def concat_samples(parts: Sequence[Samples]) -> Samples:
    """One run of consecutive runs (empty float64 run if none)."""
    if not parts:
        return Samples(np.empty(0, np.float64), np.empty(0, np.float64))
    if len(parts) == 1:
        return parts[0]
    values: FloatArray = np.concatenate([p.values for p in parts])
    time: FloatArray | Int64Array
    if all(p.absolute for p in parts):
        time = np.concatenate([p.time.astype(np.int64, copy=False) for p in parts])
    else:  # what concatenating mixed int64 and float64 times gives: float64
        time = np.concatenate([p.time.astype(np.float64, copy=False) for p in parts])
    return Samples(time, values)


class Recording(abc.ABC):
    """An open recording (a context manager; see the module docstring).

    Attributes:
        path: the file.
        kind: what the file is, for messages (``"MDF 4.10"``, ``"CSV"``).
        start_ns: absolute start of the recording (ns since the epoch, UTC) or None.
        channels: every channel that can be selected (MDF master/time channels excluded).
    """

    def __init__(
        self,
        path: Path,
        kind: str,
        start_ns: int | None,
        channels: Sequence[ChannelInfo],
    ) -> None:
        self.path = path
        self.kind = kind
        if start_ns is not None:
            check_time_ns(start_ns, f"{path}: the recording's start time")
        self.start_ns = start_ns
        self.channels: tuple[ChannelInfo, ...] = tuple(channels)

    def select(self, selector: str, option: str = "channel") -> ChannelInfo:
        """The channel ``selector`` names (:func:`select_channel`)."""
        return select_channel(self.channels, selector, option=option, source=str(self.path))

    @abc.abstractmethod
    def streams(
        self, channels: Sequence[ChannelInfo]
    ) -> list[Iterator[dict[ChannelInfo, Samples]]]:
        """One iterator per time base of ``channels``; each yields runs of its channels in
        time order (a run per channel per item, channels sharing the time base together).

        Raises :class:`RecordingError` on unreadable data or a channel that is not numeric.
        """

    def read(self, channel: ChannelInfo) -> Samples:
        """All samples of one channel."""
        parts = [item[channel] for s in self.streams([channel]) for item in s]
        return concat_samples(parts)

    def close(self) -> None:  # noqa: B027 - readers that hold nothing open need no close
        """Release the file (idempotent)."""

    def __enter__(self) -> Recording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _closest(selector: str, channels: Sequence[ChannelInfo]) -> str:
    names = list(dict.fromkeys(c.name for c in channels))
    if not names:
        return "the file has no channels"
    lower: dict[str, str] = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    close = difflib.get_close_matches(selector.lower(), list(lower), n=_CLOSEST, cutoff=0.4)
    if close:
        return "closest: " + ", ".join(one_line(lower[c]) for c in close)
    shown = ", ".join(one_line(n) for n in names[:_CLOSEST])
    more = f" (+{len(names) - _CLOSEST} more)" if len(names) > _CLOSEST else ""
    return f"channels: {shown}{more}"


def _ambiguous(
    option: str, selector: str, found: Sequence[ChannelInfo], how: str
) -> ChannelSelectionError:
    counts: dict[str, int] = {}
    for c in found:
        counts[c.name] = counts.get(c.name, 0) + 1
    shown = [one_line(c.qualified if counts[c.name] > 1 else c.name) for c in found[:_CLOSEST]]
    more = f", +{len(found) - _CLOSEST} more" if len(found) > _CLOSEST else ""
    if len(counts) == 1:
        hint = "give NAME@N"
    elif any(n > 1 for n in counts.values()):
        hint = "give the exact name (NAME@N for a repeated one) or a narrower regular expression"
    else:
        hint = "give the exact name or a narrower regular expression"
    return ChannelSelectionError(
        f"{option} {one_line(selector)!r} is ambiguous: {how} {len(found)} channels "
        f"({', '.join(shown)}{more}); {hint}"
    )


#: A channel selector's regular expression sees at most this many characters of a name.
MAX_MATCHED_NAME = 1024
#: Wall time (s) the regular-expression matching of one selector may take (main thread).
REGEX_BUDGET_S = 2.0


def _after_class(pattern: str, i: int) -> int:
    """The index after the character class that opens at ``pattern[i]`` (``[``)."""
    n = len(pattern)
    j = i + 1
    if j < n and pattern[j] == "^":
        j += 1
    if j < n and pattern[j] == "]":
        j += 1
    while j < n and pattern[j] != "]":
        j += 2 if pattern[j] == "\\" else 1
    return j + 1


def _quantifier(pattern: str, i: int) -> tuple[int, bool] | None:
    """The index after the quantifier at ``pattern[i]`` (``*``, ``+`` or ``{m,n}``, with a
    lazy or possessive modifier) and whether it repeats (may match more than once); None if
    the ``{`` is a literal brace."""
    repeat = True
    if pattern[i] == "{":
        m = re.match(r"\{(\d*)(,?)(\d*)\}", pattern[i:])
        if m is None:
            return None
        lo, comma, _ = m.groups()
        repeat = bool(comma) or (lo not in ("", "0", "1"))
        i += m.end()
    else:
        i += 1
    if i < len(pattern) and pattern[i] in "?+":  # lazy or possessive modifier
        i += 1
    return i, repeat


def risky_pattern(pattern: str) -> str:
    """Why a channel selector's regular expression is refused, or ``""``.

    Catastrophic backtracking needs a repeated group that can itself match in many ways: a
    quantified group holding a quantifier or an alternation (``(a+)+``, ``(a|aa)*``,
    ``(\\w+\\s?)*``). Those are refused before matching (a static check: the pattern's
    groups, character classes and escapes are scanned). What remains is polynomial, and
    :func:`regex_budget` bounds it in time.
    """
    stack: list[list[bool]] = [[False, False]]  # per open group: [has repetition, has |]
    last_group: list[bool] | None = None
    i, n = 0, len(pattern)
    while i < n:
        c = pattern[i]
        atom_group: list[bool] | None = None
        if c == "\\":
            i += 2
        elif c == "[":
            i = _after_class(pattern, i)
        elif c == "(":
            stack.append([False, False])
            i += 1
            if i < n and pattern[i] == "?":  # (?:, (?P<name>, lookarounds: not a quantifier
                i += 1
        elif c == ")":
            frame = stack.pop() if len(stack) > 1 else [False, False]
            atom_group = frame
            i += 1
        elif c == "|":
            stack[-1][1] = True
            i += 1
        elif c in "*+{":
            quantifier = _quantifier(pattern, i)
            if quantifier is None:  # a literal brace
                i += 1
                continue
            i, repeat = quantifier
            if repeat and last_group is not None and (last_group[0] or last_group[1]):
                return ("a repeated group that holds a repetition or an alternation can take "
                        "exponential time to match; refused (write it without the nesting)")
            if repeat:
                stack[-1][0] = True
            last_group = None
            continue
        else:
            i += 1
        if atom_group is not None and atom_group[0]:  # counts in its parent group too
            stack[-1][0] = True
        last_group = atom_group
    return ""


@contextlib.contextmanager
def regex_budget(what: str, seconds: float = REGEX_BUDGET_S) -> Iterator[None]:
    """Bound the time of regular-expression matching to ``seconds`` (main thread: an
    interval timer's SIGALRM interrupts the match, which checks for signals as it runs;
    another thread relies on :func:`risky_pattern` alone)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getitimer(signal.ITIMER_REAL)[0] > 0):  # someone else's timer
        yield
        return

    def expired(signum: int, frame: object) -> None:
        raise _BudgetExpired

    previous = signal.signal(signal.SIGALRM, expired)
    try:
        signal.setitimer(signal.ITIMER_REAL, seconds)
        try:
            yield
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
    except _BudgetExpired:
        raise ChannelSelectionError(f"{what}: the regular expression takes more than "
                                    f"{seconds:g} s to match the channel names") from None
    finally:
        signal.signal(signal.SIGALRM, previous)


class _BudgetExpired(Exception):
    pass


def select_channel(
    channels: Sequence[ChannelInfo],
    selector: str,
    option: str = "channel",
    source: str = "the recording",
) -> ChannelInfo:
    """The one channel ``selector`` names: exact name, else ``NAME@N``, else a regular
    expression matching exactly one channel (full match preferred over a search).

    ``option`` (e.g. ``"--model"``) and ``source`` (the file) go into the error message.

    Raises:
        ChannelSelectionError: no channel or several; one line listing the closest names.
    """
    exact = [c for c in channels if c.name == selector]
    if len(exact) == 1:
        return exact[0]
    if exact:
        raise _ambiguous(option, selector, exact, "the name is held by")
    qualified = [c for c in channels if c.qualified == selector]
    if len(qualified) == 1:
        return qualified[0]
    try:
        pattern: re.Pattern[str] | None = re.compile(selector)
    except (re.error, RecursionError, OverflowError):
        pattern = None
    if pattern is not None:
        why = risky_pattern(selector)
        if why:
            raise ChannelSelectionError(f"{option} {one_line(selector)!r}: {why}")
        tries = (("matches", pattern.fullmatch), ("is found in the names of", pattern.search))
        with regex_budget(f"{option} {one_line(selector)!r}"):
            for how, match in tries:
                found = [c for c in channels if match(c.name[:MAX_MATCHED_NAME])]
                if len(found) == 1:
                    return found[0]
                if found:
                    raise _ambiguous(option, selector, found, how)
    raise ChannelSelectionError(
        f"{option} {one_line(selector)!r}: no such channel in {one_line(source)} (neither its "
        f"name nor a regular expression matching one); {_closest(selector, channels)}"
    )
