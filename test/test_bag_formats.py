"""Reading bags this package did not write, and the rules that hold for every kind of bag.

Writers: rosbags (directories, message- and file-level zstd compression), the official
``mcap`` writer (chunked with zstd or lz4, unchunked, without statistics or message indexes,
bare files), and a ``ros2 bag record``-style directory (metadata.yaml version 9 with QoS
profiles, absolute topic names, full schema text). Rules: one order check for compressed and
uncompressed bags alike; one-line errors for bad metadata; a warning for storage files the
metadata leaves out; a topic of two types names both; log times beyond a ROS time are named.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.writer import CompressionType, IndexType, Writer
from rosbags.rosbag2 import Writer as RosbagsWriter
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from drift_observer.core.topics import FLOAT64
from drift_observer.io.bags import (
    BagError,
    BagWarning,
    BagWriter,
    Series,
    open_bag,
    read_custom_data,
    read_series,
)

TS = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000 * 10**9
STRING = "std_msgs/msg/String"


def f64(v: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", v)


def messages(n: int, topics: tuple[str, ...] = ("nox/model", "nox/sensor")
             ) -> list[tuple[str, int, float]]:
    """Interleaved messages of ``topics``, time-ordered: (topic, log time, value)."""
    out = []
    for i in range(n):
        for j, topic in enumerate(topics):
            out.append((topic, T0 + i * 10_000_000 + j * 1000, float(i * 10 + j)))
    return out


def expected(msgs: list[tuple[str, int, float]], topic: str) -> tuple[list[int], list[float]]:
    sel = [(t, v) for tp, t, v in msgs if tp == topic]
    return [t for t, _ in sel], [v for _, v in sel]


def assert_reads(path: Path, msgs: list[tuple[str, int, float]], **topics: str) -> None:
    """Every topic of ``msgs`` reads back exactly (name in the bag: ``topics`` or as is)."""
    for topic in sorted({m[0] for m in msgs}):
        t, v = expected(msgs, topic)
        got = read_series(path, topics.get(topic, topic))
        assert got.t_ns.tolist() == t
        assert got.values.tolist() == v


def rosbags_bag(path: Path, msgs: list[tuple[str, int, float]],
                mode: CompressionMode = CompressionMode.NONE) -> None:
    w = RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(mode, CompressionFormat.ZSTD)
    w.open()
    conns = {}
    for topic, t, v in msgs:
        if topic not in conns:
            conns[topic] = w.add_connection(topic, FLOAT64, typestore=TS)
        w.write(conns[topic], t, f64(v))
    w.close()


def mcap_file(path: Path, msgs: list[tuple[str, int, float]], **kw: object) -> None:
    """A file of the official ``mcap`` writer (ros2 profile)."""
    with path.open("wb") as f:
        w = Writer(f, **kw)  # type: ignore[arg-type]
        w.start(profile="ros2", library="mcap-test")
        sid = w.register_schema(FLOAT64, "ros2msg", b"float64 data\n")
        cids: dict[str, int] = {}
        for topic, t, v in msgs:
            if topic not in cids:
                cids[topic] = w.register_channel(topic, "cdr", sid)
            w.add_message(cids[topic], log_time=t, data=f64(v), publish_time=t)
        w.finish()


# --------------------------------------------------------------------------- other writers


@pytest.mark.parametrize("kw", [
    {"compression": CompressionType.ZSTD},
    {"compression": CompressionType.LZ4, "chunk_size": 4096},
    {"compression": CompressionType.NONE, "chunk_size": 1000},
    {"use_chunking": False},
    {"use_statistics": False, "chunk_size": 2048},
    {"index_types": IndexType.CHUNK, "chunk_size": 2048},  # chunks without message index
    {"index_types": IndexType.NONE, "use_summary_offsets": False, "repeat_channels": False,
     "repeat_schemas": False, "use_statistics": False},  # no summary at all
    {"repeat_channels": False, "repeat_schemas": False},  # channels only in the data
], ids=["zstd", "lz4", "plain", "unchunked", "no-stats", "no-msg-index", "no-summary",
        "no-channels-in-summary"])
def test_bare_mcap_of_the_official_writer(tmp_path: Path, kw: dict[str, object]) -> None:
    msgs = messages(3000)
    path = tmp_path / "b.mcap"
    mcap_file(path, msgs, **kw)
    with open_bag(path) as bag:
        assert bag.topics["nox/model"].count == 3000
        assert bag.message_count == 6000
        assert (bag.start_ns, bag.end_ns) == (msgs[0][1], msgs[-1][1])
        chunks = list(bag.chunks(["nox/model", "nox/sensor"], min_messages=500))
    assert chunks[-1].watermark_ns is None
    for i, c in enumerate(chunks[:-1]):  # the watermark promise
        later = [s.t_ns for cc in chunks[i + 1 :] for s in cc.series.values() if s.t_ns.size]
        assert c.watermark_ns is not None and int(min(x.min() for x in later)) >= c.watermark_ns
    assert_reads(path, msgs)


def record_style_bag(path: Path, msgs: list[tuple[str, int, float]]) -> None:
    """What ``ros2 bag record -s mcap`` (Jazzy) writes: absolute topics, QoS in the channel
    metadata and in metadata.yaml (version 9 layout), a type hash, ros_distro jazzy."""
    path.mkdir()
    name = "rosbag2_2024_01_01-00_00_00_0.mcap"
    qos_yaml = ("- history: keep_last\n  depth: 10\n  reliability: reliable\n"
                "  durability: volatile\n  deadline:\n    sec: 9223372036\n"
                "    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
                "  liveliness: automatic\n  liveliness_lease_duration:\n    sec: 9223372036\n"
                "    nsec: 854775807\n  avoid_ros_namespace_conventions: false\n")
    digest = TS.hash_rihs01(FLOAT64)
    with (path / name).open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="libmcap 1.4.0")
        sid = w.register_schema(FLOAT64, "ros2msg", b"# A double\nfloat64 data\n")
        cids: dict[str, int] = {}
        for topic, t, v in msgs:
            if topic not in cids:
                cids[topic] = w.register_channel(
                    topic, "cdr", sid,
                    {"offered_qos_profiles": qos_yaml, "topic_type_hash": digest})
            w.add_message(cids[topic], log_time=t, data=f64(v), publish_time=t)
        w.add_metadata("rosbag2", {"ROS_DISTRO": "jazzy"})
        w.finish()
    topics = sorted({m[0] for m in msgs})
    doc = {"rosbag2_bagfile_information": {
        "version": 9, "storage_identifier": "mcap",
        "duration": {"nanoseconds": msgs[-1][1] - msgs[0][1]},
        "starting_time": {"nanoseconds_since_epoch": msgs[0][1]},
        "message_count": len(msgs),
        "topics_with_message_count": [
            {"topic_metadata": {"name": t, "type": FLOAT64, "serialization_format": "cdr",
                                "offered_qos_profiles": yaml.safe_load(qos_yaml),
                                "type_description_hash": digest},
             "message_count": sum(m[0] == t for m in msgs)} for t in topics],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [name],
        "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": msgs[0][1]},
                   "duration": {"nanoseconds": msgs[-1][1] - msgs[0][1]},
                   "message_count": len(msgs)}],
        "custom_data": None, "ros_distro": "jazzy"}}
    (path / "metadata.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def test_a_ros2_bag_record_style_directory_and_its_bare_mcap(tmp_path: Path) -> None:
    msgs = messages(2000, ("/nox/model", "/nox/sensor"))
    record_style_bag(tmp_path / "rec", msgs)
    with open_bag(tmp_path / "rec") as bag:
        assert bag.resolve("nox/model") == "/nox/model"
        bag.require(["nox/model", "nox/sensor"])
        assert bag.custom_data == {}
    assert_reads(tmp_path / "rec", msgs)
    bare = next((tmp_path / "rec").glob("*.mcap"))
    assert_reads(bare, msgs)
    assert read_custom_data(bare) == {}


@pytest.mark.parametrize("mode", [CompressionMode.NONE, CompressionMode.FILE,
                                  CompressionMode.MESSAGE, CompressionMode.STORAGE])
def test_rosbags_directories_with_every_compression(tmp_path: Path, mode: CompressionMode
                                                    ) -> None:
    msgs = messages(4000)
    rosbags_bag(tmp_path / "b", msgs, mode)
    assert_reads(tmp_path / "b", msgs)
    if mode != CompressionMode.FILE:  # its storage file alone, as a bare .mcap
        assert_reads(next((tmp_path / "b").glob("*.mcap")), msgs)
    with open_bag(tmp_path / "b") as bag:
        assert len(list(bag.chunks(["nox/model"], min_messages=100))) >= 1
    assert not any(p.name.startswith("drift_observer_bag.") for p in tmp_path.iterdir())


# --------------------------------------------------------------------------- one order rule


@pytest.mark.parametrize("mode", [CompressionMode.NONE, CompressionMode.FILE,
                                  CompressionMode.MESSAGE, CompressionMode.STORAGE])
def test_backwards_log_times_are_refused_with_and_without_compression(
    tmp_path: Path, mode: CompressionMode
) -> None:
    """A topic going backwards in recording order is refused, never re-sorted (compressed
    bags used to be re-sorted silently); topics may interleave in any order."""
    msgs = [("nox/model", T0 + t, 1.0) for t in (0, 10, 5, 20)]
    rosbags_bag(tmp_path / "back", msgs, mode)
    with pytest.raises(BagError, match="timestamps of topic 'nox/model' are not monotonic"):
        read_series(tmp_path / "back", "nox/model")
    # Across topics, recording order may go back and forth: that is how bags are recorded.
    mixed = [("nox/model", T0 + 10, 1.0), ("nox/sensor", T0 + 5, 2.0),
             ("nox/model", T0 + 20, 3.0), ("nox/sensor", T0 + 15, 4.0)]
    rosbags_bag(tmp_path / "mixed", mixed, mode)
    with open_bag(tmp_path / "mixed") as bag:
        got = next(iter(bag.chunks(["nox/model", "nox/sensor"]))).series
    assert got["nox/model"].t_ns.tolist() == [T0 + 10, T0 + 20]
    assert got["nox/sensor"].t_ns.tolist() == [T0 + 5, T0 + 15]


# --------------------------------------------------------------------------- clear messages


def test_metadata_that_is_not_yaml_is_one_line(tmp_path: Path) -> None:
    BagWriter(tmp_path / "b").commit()
    (tmp_path / "b" / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  - [a\n  b: }")
    with pytest.raises(BagError) as info:
        open_bag(tmp_path / "b")
    msg = str(info.value)
    assert "\n" not in msg and "metadata.yaml: not valid YAML: " in msg and "at line" in msg


@pytest.mark.parametrize(("text", "reason"), [
    ("[1, 2]", "not rosbag2 metadata"),
    ("rosbag2_bagfile_information: {version: 9}", "'storage_identifier' is missing"),
    ("rosbag2_bagfile_information: {version: 12}", "version 12 is not supported"),
    ("rosbag2_bagfile_information: {version: 9, storage_identifier: db}", "storage 'db'"),
    (b"\xff\xfe\x00\x81", "not UTF-8 text"),
    ("rosbag2_bagfile_information: {version: 9, storage_identifier: mcap, "
     "relative_file_paths: [], topics_with_message_count: [], message_count: -1, "
     "starting_time: {nanoseconds_since_epoch: 0}, duration: {nanoseconds: 0}}",
     r"message_count -1 is out of range \[0, 2\^63\)"),
    ("rosbag2_bagfile_information: {version: 9, storage_identifier: mcap, "
     "relative_file_paths: [], topics_with_message_count: [], message_count: 0, "
     f"starting_time: {{nanoseconds_since_epoch: {10**30}}}, duration: {{nanoseconds: 0}}}}",
     "starting_time 1000000000000000000000000000000 is out of range"),
])
def test_bad_metadata_fields_are_named(tmp_path: Path, text: str | bytes, reason: str) -> None:
    (tmp_path / "b").mkdir()
    meta = tmp_path / "b" / "metadata.yaml"
    meta.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(BagError, match=reason) as info:
        open_bag(tmp_path / "b")
    assert "\n" not in str(info.value)


def test_storage_files_the_metadata_leaves_out_are_warned_about(tmp_path: Path) -> None:
    """A split bag whose metadata lists one of two files used to replay half the data
    silently."""
    msgs = messages(100)
    rosbags_bag(tmp_path / "split", msgs[:100])
    other = tmp_path / "other"
    rosbags_bag(other, msgs[100:])
    (next(other.glob("*.mcap"))).rename(tmp_path / "split" / "split_1.mcap")
    with pytest.warns(BagWarning, match=r"split_1\.mcap .*not listed in metadata\.yaml"):
        bag = open_bag(tmp_path / "split")
    bag.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        open_bag(other.parent / "split" / "split.mcap").close()  # a bare file: no check
    (tmp_path / "split" / "split_1.mcap").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        open_bag(tmp_path / "split").close()  # complete: no warning


def test_missing_listed_file_is_an_error(tmp_path: Path) -> None:
    rosbags_bag(tmp_path / "b", messages(10))
    next((tmp_path / "b").glob("*.mcap")).unlink()
    with pytest.raises(BagError, match=r"files listed in metadata\.yaml are missing: b\.mcap"):
        open_bag(tmp_path / "b")


def test_a_topic_with_two_types_names_both(tmp_path: Path) -> None:
    with RosbagsWriter(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c1 = w.add_connection("nox/model", FLOAT64, typestore=TS)
        c2 = w.add_connection("nox/model", STRING, typestore=TS)
        w.write(c1, T0, f64(1.0))
        w.write(c2, T0 + 1, b"\x00\x01\x00\x00\x02\x00\x00\x00a\x00")
    with open_bag(tmp_path / "b") as bag:
        assert bag.topics["nox/model"].msgtypes == (FLOAT64, STRING)
        for call in (lambda: bag.require(["nox/model"]), lambda: list(bag.chunks(["nox/model"]))):
            with pytest.raises(BagError) as info:
                call()
            assert f"has 2 types ({FLOAT64}, {STRING}), expected {FLOAT64}" in str(info.value)
            assert "None" not in str(info.value)


def test_log_times_beyond_a_ros_time_are_named(tmp_path: Path) -> None:
    path = tmp_path / "far.mcap"
    mcap_file(path, [("nox/model", T0, 1.0), ("nox/model", 2**63 + 5, 2.0)])
    with pytest.raises(BagError) as info:
        read_series(path, "nox/model")
    msg = str(info.value)
    assert f"log time of {2**63 + 5} ns, beyond the largest ROS time" in msg
    assert "monotonic" not in msg


def test_corrupt_and_truncated_files_are_one_line(tmp_path: Path) -> None:
    msgs = messages(5000)
    path = tmp_path / "b.mcap"
    mcap_file(path, msgs, compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(BagError, match="cannot read bag") as info:
        open_bag(cut)
    assert "\n" not in str(info.value)
    flipped = tmp_path / "flip.mcap"
    data[len(data) // 3] ^= 0xFF  # inside the first chunk's records: fails its CRC
    flipped.write_bytes(bytes(data))
    with pytest.raises(BagError, match="corrupt bag data: a chunk fails its CRC check"):
        read_series(flipped, "nox/model")


def test_writer_refuses_disorder_with_a_bag_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="out of time order"), BagWriter(tmp_path / "c") as w:
        w.write({"a": Series(np.array([T0 + 5]), np.array([1.0]))})
        w.write({"a": Series(np.array([T0 + 1]), np.array([1.0]))})
    assert list(tmp_path.iterdir()) == []
