"""Progress of long work on stderr (``replay``, ``fleet``), drawn by tqdm.

One owner of what a progress display shows and how: on a terminal a tqdm bar; on a stream
that is not a terminal (a log file, a pipe) either nothing (:func:`message_bar`, replay) or
one plain line per completed unit of work (:class:`TaskProgress`, fleet), with the same
numbers tqdm computes (:meth:`tqdm.tqdm.format_meter`): done / total, failed, elapsed, ETA.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, TextIO

from tqdm import tqdm

__all__ = ["TaskProgress", "message_bar"]

#: The fleet's bar (terminal) and line (otherwise): ``failed`` is ours, the rest tqdm's.
_TASK_BAR = ("{desc} [{bar:24}] {n}/{total} done, {failed} failed, elapsed {elapsed}, "
             "ETA {remaining}")
_TASK_LINE = "{desc}: {n}/{total} done, {failed} failed, elapsed {elapsed}, ETA {remaining}"


class _CountingBar(tqdm):  # type: ignore[type-arg]
    """A tqdm bar that also shows a count of failures (``{failed}`` in its format)."""

    def __init__(self, *args: Any, failed: int = 0, **kwargs: Any) -> None:
        self.failed = failed  # before tqdm's first display
        super().__init__(*args, **kwargs)

    @property
    def format_dict(self) -> dict[str, Any]:
        d = dict(super().format_dict)
        d["failed"] = self.failed
        return d


def message_bar(stream: TextIO | None, total: int, desc: str = "replay") -> Any:
    """A tqdm bar of messages processed on ``stream`` (None: no bar): percentage,
    done/total, rate, elapsed and ETA. ``update(n)`` it, ``close()`` it at the end."""
    if stream is None:
        return None
    return tqdm(total=total, file=stream, desc=desc, unit=" msgs", unit_scale=False,
                ascii=True, dynamic_ncols=True, mininterval=0.1, smoothing=0,
                bar_format="{desc} [{bar:30}] {percentage:5.1f}% {n}/{total}{unit} "
                           "{rate_fmt}, elapsed {elapsed}, ETA {remaining}")


class TaskProgress:
    """done / total, failed, elapsed, ETA of tasks on ``stream`` (None: nothing): a tqdm bar
    on a terminal, one line per completed task otherwise (naming what it completed).

    ``total`` counts every unit, ``done`` and ``failed`` the ones finished before (a resumed
    run); the ETA counts only the units done since :meth:`running`.
    """

    def __init__(self, stream: TextIO | None, total: int, done: int, failed: int,
                 desc: str = "fleet") -> None:
        self.stream = stream
        self.desc = desc
        self.total, self.done, self.failed = total, done, failed
        self.start_done = done
        self.t0 = self.t_run = time.perf_counter()
        self.bar: _CountingBar | None = None
        self.tty = bool(stream is not None and stream.isatty())

    def running(self) -> None:
        """The work is submitted: the ETA counts from here (not the cluster's start)."""
        self.t_run = time.perf_counter()
        if self.tty:
            self.bar = _CountingBar(total=self.total, initial=self.done, file=self.stream,
                                    desc=self.desc, ascii=True, smoothing=0, mininterval=0,
                                    dynamic_ncols=True, bar_format=_TASK_BAR,
                                    failed=self.failed)

    def _line(self, last: str) -> str:
        now = time.perf_counter()
        new = self.done - self.start_done
        rate = new / max(now - self.t_run, 1e-9) if new else None
        text = tqdm.format_meter(self.done, self.total, now - self.t0, prefix=self.desc,
                                 rate=rate, bar_format=_TASK_LINE,
                                 failed=self.failed)  # type: ignore[call-arg]
        return f"{text}: {last}" if last else text

    def update(self, rows: Sequence[dict[str, Any]]) -> None:
        """Rows completed (``status`` ``ok`` or not, ``recording`` their name)."""
        self.done += len(rows)
        self.failed += sum(1 for r in rows if r["status"] != "ok")
        if self.bar is not None:
            self.bar.failed = self.failed
            self.bar.update(len(rows))
            return
        if self.stream is None:
            return
        last = ", ".join(f"{r['recording']} {r['status']}" for r in rows[:3])
        if len(rows) > 3:
            last += f", ... ({len(rows)} recordings)"
        self.stream.write(self._line(last) + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
