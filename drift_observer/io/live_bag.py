"""A rosbag2 bag written while messages arrive: the storage of ``drift-observer record``.

Unlike :class:`~drift_observer.io.bags.BagWriter` (atomic: a temporary renamed into place
when complete), a live recording is written where it will stay, as ``ros2 bag record`` does:
``OUT/`` holds ``OUT_0.mcap`` from the first moment, and ``metadata.yaml`` is written when the
recording finishes (Ctrl-C, SIGTERM, ``--duration``). The MCAP file is the package's own
chunked, indexed writer (:class:`~._mcap_McapWriter`); messages arrive already
serialised (CDR bytes from the middleware) and are written as they are, without decoding.

What survives a crash: a chunk is written when it reaches 1 MiB or ``flush_interval_s``
(default 1 s) after its first message, and the file's buffer is handed to the OS with it. A
recorder killed with SIGKILL leaves ``OUT/OUT_0.mcap`` without summary or footer and no
``metadata.yaml``; :func:`~drift_observer.io.bags.open_bag` reads such a directory up to the
last complete chunk (with a warning), so at most the last ``flush_interval_s`` is lost.

``metadata.yaml`` is rosbag2 version 9 (ROS 2 Jazzy), the document
:class:`~drift_observer.io.bags.BagWriter` writes, checked field by field against the decoder
of rosbag2_storage (``yaml.hpp``: ``convert<BagMetadata>::decode``) in
``test/test_record.py``. Each topic carries its publishers' offered QoS (in ``metadata.yaml``
and in the MCAP channel), serialised as rosbag2 does (:mod:`~.bag_qos`), so ``ros2 bag play``
offers the recorded reliability and durability again.

Log times are what the caller gives (the recorder: the middleware's receive time, or the sim
clock). Per topic they never go backwards in the file: a time earlier than the topic's last
one (a wall clock stepped back) is written as that last time and counted in
:attr:`LiveBagWriter.clamped`, since readers refuse topics whose times go backwards.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

from ._mcap_writer import McapWriter
from .atomic import atomic_file, fsync_dir
from .bag_metadata import dump_metadata, finish_mcap, writer_library
from .bag_qos import OfferedQos, channel_qos_text
from .bag_types import MAX_LOG_TIME, BagError, typestore

__all__ = ["FLUSH_INTERVAL_S", "LiveBagWriter"]

#: Longest time (s) a message waits in memory before its chunk is written.
FLUSH_INTERVAL_S = 1.0


class LiveBagWriter:
    """A rosbag2 directory (version 9, MCAP storage) filled message by message.

    Args:
        out: the bag directory to create; it must not exist (its parent must).
        flush_interval_s: write the pending chunk at the latest this long (monotonic
            seconds) after its first message.

    Raises :class:`~drift_observer.io.bags.BagError` (one line) if ``out`` exists or cannot
    be created.
    """

    def __init__(self, out: str | os.PathLike[str],
                 flush_interval_s: float = FLUSH_INTERVAL_S) -> None:
        self.out = Path(out)
        if self.out.exists() or self.out.is_symlink():
            raise BagError(f"{self.out} exists already: record writes a new bag")
        parent = self.out.parent if str(self.out.parent) else Path(".")
        if not parent.is_dir():
            raise BagError(f"{self.out}: directory {parent} does not exist")
        if not self.out.name or self.out.name in (".", ".."):
            raise BagError(f"{self.out}: not a name for a bag directory")
        self._flush_s = float(flush_interval_s)
        try:
            self.out.mkdir()
        except OSError as exc:
            raise BagError(f"{self.out}: cannot create: {exc.strerror or exc}") from None
        self.file = self.out / f"{self.out.name}_0.mcap"
        try:
            self._mcap = McapWriter(self.file, library=writer_library())
        except OSError as exc:
            raise BagError(f"{self.file}: cannot create: {exc.strerror or exc}") from None
        self._done = False
        self._topics: dict[str, tuple[int, str, str]] = {}  # topic -> channel, type, hash
        self._schemas: dict[str, int] = {}
        self._last: dict[int, int] = {}
        self._chunk_started: float | None = None
        self.clamped = 0
        self._custom: dict[str, str] = {}
        self._qos: dict[str, tuple[OfferedQos, ...]] = {}

    # ------------------------------------------------------------------ topics

    @staticmethod
    def known_type(msgtype: str) -> bool:
        """Whether the typestore (rosbags, Jazzy) knows ``msgtype``, so its schema can be
        written."""
        return msgtype in typestore().fielddefs

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[OfferedQos] = ()) -> int:
        """Declare ``topic`` of ``msgtype`` (a type the typestore knows), offered by
        publishers with ``qos`` (one profile each, stored as ``ros2 bag record`` stores them:
        :mod:`~.bag_qos`); returns the channel id to :meth:`write` with. Declaring a topic
        again returns its channel."""
        have = self._topics.get(topic)
        if have is not None:
            if have[1] != msgtype:
                raise BagError(f"{self.out}: topic '{topic}' is recorded as {have[1]}, "
                               f"not {msgtype}")
            return have[0]
        if not self.known_type(msgtype):
            raise BagError(f"topic '{topic}': message type {msgtype} is unknown to the "
                           "typestore (ROS 2 Jazzy's standard messages)")
        self._check_open()
        ts = typestore()
        digest = ts.hash_rihs01(msgtype)
        sid = self._schemas.get(msgtype)
        if sid is None:
            msgdef, _ = ts.generate_msgdef(msgtype, ros_version=2)
            sid = self._schemas[msgtype] = self._mcap.add_schema(msgtype, "ros2msg",
                                                                 msgdef.encode())
        cid = self._mcap.add_channel(topic, sid, {"offered_qos_profiles": channel_qos_text(qos),
                                                  "topic_type_hash": digest})
        self._topics[topic] = (cid, msgtype, digest)
        self._qos[topic] = tuple(qos)
        return cid

    def set_custom_data(self, key: str, value: str) -> None:
        """``key: value`` in the metadata's custom_data."""
        self._custom[str(key)] = str(value)

    # ------------------------------------------------------------------ messages

    def write(self, cid: int, t_ns: int, payload: bytes) -> None:
        """One serialised message (CDR bytes as the middleware delivers them) at ``t_ns``."""
        self._check_open()
        t = min(max(int(t_ns), 0), MAX_LOG_TIME)
        last = self._last.get(cid)
        if last is not None and t < last:
            t = last
            self.clamped += 1
        self._last[cid] = t
        if self._chunk_started is None:
            self._chunk_started = time.monotonic()
        self._mcap.write_message(cid, t, payload)
        if not self._mcap.pending_bytes:  # the chunk was written (1 MiB)
            self._chunk_started = None

    def flush_due(self, now: float | None = None) -> bool:
        """Write the pending chunk if its first message is ``flush_interval_s`` old; True
        if it was written."""
        if self._chunk_started is None or self._done:
            return False
        now = time.monotonic() if now is None else now
        if now - self._chunk_started < self._flush_s:
            return False
        self._mcap.close_chunk()
        self._chunk_started = None
        return True

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        by_cid = self._mcap.counts
        return {topic: by_cid.get(cid, 0) for topic, (cid, _, _) in self._topics.items()}

    # ------------------------------------------------------------------ finishing

    def finish(self) -> None:
        """Write the last chunk, the MCAP summary and ``metadata.yaml`` (idempotent)."""
        if self._done:
            return
        self._done = True
        mcap = self._mcap
        counts = mcap.counts
        topics = [(topic, digest, counts.get(cid, 0), msgtype)
                  for topic, (cid, msgtype, digest) in self._topics.items()]
        doc = finish_mcap(mcap, self.file.name, topics, self._custom, self._qos)
        with atomic_file(self.out / "metadata.yaml") as tmp:
            tmp.write_text(dump_metadata({"rosbag2_bagfile_information": doc}), "utf8")
        fsync_dir(self.out)

    def _check_open(self) -> None:
        if self._done:
            raise BagError(f"{self.out}: the recording is finished")
