"""Writing bags atomically: :class:`BagWriter`, a rosbag2 directory (version 9, MCAP) or one
``.mcap`` file, built beside the target and renamed into place only when complete.

On any error, ``KeyboardInterrupt``, SIGTERM or SIGHUP
(:func:`~drift_observer.io.atomic.termination_guard`) nothing is left behind. What an
existing OUT may be replaced with is the rule of every output,
:func:`~drift_observer.io.outputs.bag_content`. The metadata is
:mod:`.bag_metadata`'s document; :mod:`drift_observer.io.bags` re-exports :class:`BagWriter`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from ..core.topics import FLOAT64, recorded_name
from ..core.units import FloatArray, Int64Array
from ._mcap_writer import McapWriter
from .atomic import TerminationGuard, creating_temporary
from .bag_metadata import dump_metadata, finish_mcap, writer_library
from .bag_qos import channel_qos_text
from .bag_types import FLOAT64_SCHEMA, MAX_LOG_TIME, BagError, Series, concat_series, typestore
from .outputs import bag_content

__all__ = ["BagWriter"]


class BagWriter:
    """Atomic writer of a rosbag2 directory (version 9, MCAP) or, for ``*.mcap``, one file.

    Messages are given per topic with :meth:`write` and written in global log-time order;
    ``upto_ns`` says which of them may be flushed (all messages given later are stamped at or
    after it). Use as a context manager: on normal exit the bag is completed and renamed to
    ``out``; on an exception (including ``KeyboardInterrupt``, and SIGTERM/SIGHUP, which
    raise :class:`~drift_observer.io.atomic.Terminated` while the writer is open) the
    temporary bag is removed. Without ``with``, call :meth:`commit` or :meth:`abort`.

    Args:
        out: the target path; must not exist unless ``overwrite``.
        overwrite: replace an existing ``out`` (only once the new bag is complete), which
            must be a bag itself (:func:`~drift_observer.io.outputs.bag_content`, the rule
            every output follows): other content is refused, never deleted.
    """

    def __init__(self, out: str | os.PathLike[str], overwrite: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() or self.out.is_symlink():
            if not overwrite:
                raise BagError(f"{self.out} exists already (not replaced without --force)")
            why = bag_content(self.out)  # the one replace rule (io/outputs.py)
            if why is not None:
                raise BagError(f"{self.out} {why}: only a bag is replaced")
        parent = self.out.parent if str(self.out.parent) else Path(".")
        if not parent.is_dir():
            raise BagError(f"{self.out}: directory {parent} does not exist")
        self._overwrite = overwrite
        self._guard = TerminationGuard()
        self._tmp: Path | None = None
        self._mcap: McapWriter | None = None
        self._done = False
        self._custom: dict[str, str] = {}
        self._channels: dict[str, int] = {}
        self._pending: dict[str, list[Series]] = {}
        self._types: dict[str, str] = {}  # topic -> message type
        self._raw: list[tuple[int, str, bytes]] = []  # queued messages of other types
        self._flushed_ns = -(2**63)
        self._schemas: dict[str, int] = {}  # message type -> schema id
        self._digests: dict[str, str] = {}
        try:
            with creating_temporary():
                self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".tmp",
                                                  dir=parent))
            name = self.out.stem if self.out.suffix == ".mcap" else self.out.name
            self._bagdir = self._tmp / name
            self._bagdir.mkdir()
            self._file = self._bagdir / f"{name}.mcap"
            self._mcap = McapWriter(self._file, library=writer_library())
        except BaseException:
            self.abort()
            raise

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def set_custom_data(self, key: str, value: str) -> None:
        """Store ``key: value`` in the bag metadata's custom_data."""
        if not isinstance(key, str) or not isinstance(value, str):
            raise BagError(f"{self.out}: custom_data keys and values must be strings")
        self._custom[key] = value

    def add_topic(self, topic: str, msgtype: str = FLOAT64) -> None:
        """Declare a topic, std_msgs/Float64 unless ``msgtype`` says otherwise (channels
        appear in declaration order); other types are written with :meth:`write_messages`.
        Every topic is written fully qualified (``nox/model`` as ``/nox/model``)."""
        topic = recorded_name(topic)
        if topic in self._channels:
            return
        mcap = self._writer()
        schema = self._schemas.get(msgtype)
        if schema is None:
            if msgtype == FLOAT64:
                msgdef, self._digests[msgtype] = FLOAT64_SCHEMA
            else:
                ts = typestore()
                msgdef, _ = ts.generate_msgdef(msgtype, ros_version=2)
                self._digests[msgtype] = ts.hash_rihs01(msgtype)
            schema = self._schemas[msgtype] = mcap.add_schema(msgtype, "ros2msg",
                                                              msgdef.encode())
        self._channels[topic] = mcap.add_channel(topic, schema, {
            "offered_qos_profiles": channel_qos_text(()),
            "topic_type_hash": self._digests[msgtype],
        })
        self._types[topic] = msgtype
        if msgtype == FLOAT64:
            self._pending[topic] = []

    def write_messages(self, topic: str, t_ns: Sequence[int], msgs: Sequence[Any]) -> None:
        """Queue messages of a topic declared with another type than Float64 (e.g.
        std_msgs/Float64MultiArray), stamped ``t_ns``; they are serialised now and written
        with the Float64 messages in log-time order by the next flush of :meth:`write`."""
        topic = recorded_name(topic)
        msgtype = self._types.get(topic)
        if msgtype is None or msgtype == FLOAT64:
            raise BagError(f"{self.out}: topic '{topic}' was not declared with a message type "
                           "other than Float64")
        ts = typestore()
        for t, msg in zip(t_ns, msgs):
            if not 0 <= int(t) <= MAX_LOG_TIME:
                raise BagError(f"{self.out}: topic '{topic}': log time {int(t)} ns is outside "
                               "what a bag can hold")
            self._raw.append((int(t), topic, bytes(ts.serialize_cdr(msg, msgtype))))

    def _writer(self) -> McapWriter:
        if self._mcap is None or self._done:
            raise BagError(f"{self.out}: the bag is already complete or discarded")
        return self._mcap

    def write(self, series: Mapping[str, Series], upto_ns: int | None = None) -> None:
        """Queue messages per topic; flush all queued ones stamped ``< upto_ns`` (None: all).

        Raises :class:`BagError` on a log time before the epoch (< 0: MCAP cannot hold it)
        and on messages older than ones already flushed.
        """
        for topic, s in series.items():
            if s.t_ns.size and int(s.t_ns.min()) < 0:
                raise BagError(f"{self.out}: topic '{topic}': log time {int(s.t_ns.min())} ns is "
                               "before 1970 (negative), a bag cannot hold it")
        for topic, s in series.items():
            self.add_topic(topic)
            if s.t_ns.size:
                self._pending[recorded_name(topic)].append(s)
        self._flush(upto_ns)

    def _flush(self, upto_ns: int | None) -> None:
        ts: list[Int64Array] = []
        vs: list[FloatArray] = []
        cs: list[npt.NDArray[np.uint16]] = []
        for topic, parts in self._pending.items():
            if not parts:
                continue
            s = concat_series(parts)
            cut = s.t_ns.size if upto_ns is None else int(
                np.searchsorted(s.t_ns, upto_ns, side="left")
            )
            rest = Series(s.t_ns[cut:], s.values[cut:])
            self._pending[topic] = [rest] if rest.t_ns.size else []
            if cut:
                ts.append(s.t_ns[:cut])
                vs.append(s.values[:cut])
                cs.append(np.full(cut, self._channels[topic], dtype=np.uint16))
        raw: list[tuple[int, str, bytes]] = []
        if self._raw:
            self._raw.sort(key=lambda r: r[0])
            cut = len(self._raw) if upto_ns is None else sum(
                1 for r in self._raw if r[0] < upto_ns)
            raw, self._raw = self._raw[:cut], self._raw[cut:]
        if not ts and not raw:
            return
        t = np.concatenate(ts) if ts else np.empty(0, np.int64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        first = min(([int(t[0])] if t.size else []) + ([raw[0][0]] if raw else []))
        if first < self._flushed_ns:
            raise BagError(f"{self.out}: messages given out of time order (a message at "
                           f"{first} ns after one at {self._flushed_ns} ns was written)")
        mcap = self._writer()
        c = np.concatenate(cs)[order] if cs else np.empty(0, np.uint16)
        v = np.concatenate(vs)[order].astype(np.float64) if vs else np.empty(0)
        pos = 0
        for rt, topic, data in raw:  # few: interleaved by log time
            k = int(np.searchsorted(t, rt, side="right"))
            if k > pos:
                mcap.write_float64(c[pos:k], t[pos:k], v[pos:k])
            mcap.write_message(self._channels[topic], rt, data)
            pos = k
        if t.size > pos:
            mcap.write_float64(c[pos:], t[pos:], v[pos:])
        self._flushed_ns = max([self._flushed_ns, *([int(t[-1])] if t.size else []),
                                *([raw[-1][0]] if raw else [])])

    def _finish_storage(self) -> None:
        mcap = self._writer()
        counts = mcap.counts
        topics = [(topic, self._digests[self._types[topic]], counts.get(cid, 0),
                   self._types[topic]) for topic, cid in self._channels.items()]
        doc = finish_mcap(mcap, self._file.name, topics, self._custom)
        if self.out.suffix != ".mcap":
            text = dump_metadata({"rosbag2_bagfile_information": doc})
            (self._bagdir / "metadata.yaml").write_text(text, "utf8")

    def commit(self) -> None:
        """Flush, complete the bag and move it to ``out``."""
        if self._done:
            return
        try:
            self._flush(None)
            self._finish_storage()
            src = self._file if self.out.suffix == ".mcap" else self._bagdir
            assert self._tmp is not None
            old: Path | None = None
            if self._overwrite and (self.out.exists() or self.out.is_symlink()):
                old = self._tmp / "old"
                os.replace(self.out, old)
            try:
                os.replace(src, self.out)
            except BaseException:
                if old is not None:
                    os.replace(old, self.out)
                raise
            self._done = True
        except BaseException:
            self.abort()
            raise
        self._cleanup()

    def abort(self) -> None:
        """Discard everything written (idempotent)."""
        self._done = True
        if self._mcap is not None:
            self._mcap.abort()
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._guard.close()

