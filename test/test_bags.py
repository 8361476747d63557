"""Bag I/O: round trips, the bulk decoder vs rosbags/mcap readers, chunking, atomic writes."""

from __future__ import annotations

import itertools
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from drift_observer.core.topics import FLOAT64
from drift_observer.io.bags import (
    FLOAT64_SCHEMA,
    SCENARIO_KEY,
    BagError,
    BagWriter,
    Series,
    open_bag,
    read_custom_data,
    read_scenario,
    read_series,
)

TS = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000 * 10**9


def _series(n: int, step_ns: int, offset: int = 0, seed: int = 0) -> Series:
    rng = np.random.default_rng(seed)
    t = T0 + offset + np.arange(n, dtype=np.int64) * step_ns
    return Series(t, rng.normal(100.0, 30.0, n))


def _write(path: Path, data: dict[str, Series], **custom: str) -> None:
    with BagWriter(path) as w:
        for k, v in custom.items():
            w.set_custom_data(k, v)
        w.write(data)


@pytest.mark.parametrize("name", ["bag", "bag.mcap"])
def test_round_trip_and_reference_readers(tmp_path: Path, name: str) -> None:
    model = _series(60_000, 10_000_000)  # several MCAP chunks
    sensor = _series(6_000, 100_000_000, offset=3_000_000, seed=1)
    sensor.values[:10] = np.nan
    out = tmp_path / name
    _write(out, {"nox/model": model, "nox/sensor": sensor}, **{SCENARIO_KEY: '{"k": 1}'})
    assert out.is_dir() == (name == "bag")
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary left behind
    for topic, ref in (("nox/model", model), ("nox/sensor", sensor)):
        got = read_series(out, topic)
        np.testing.assert_array_equal(got.t_ns, ref.t_ns)
        np.testing.assert_array_equal(got.values, ref.values)
    assert read_scenario(out) == {"k": 1}
    assert read_custom_data(out)[SCENARIO_KEY] == '{"k": 1}'
    # rosbags with its own deserializer sees the same messages.
    with AnyReader([out], default_typestore=TS) as r:
        vals = [
            (c.topic, t, r.deserialize(raw, c.msgtype).data)  # type: ignore[attr-defined]
            for c, t, raw in r.messages()
        ]
    assert len(vals) == model.t_ns.size + sensor.t_ns.size
    got_m = np.array([v for topic, _, v in vals if topic == "/nox/model"])  # qualified
    np.testing.assert_array_equal(got_m, model.values)
    # The mcap reference reader, in file order: log times never go backwards.
    mcap = out if out.is_file() else next(out.glob("*.mcap"))
    times = [m.log_time_ns for m in read_ros2_messages(str(mcap), log_time_order=False)]
    assert len(times) == len(vals)
    assert all(b >= a for a, b in itertools.pairwise(times))


def test_chunks_cover_everything_and_watermarks_hold(tmp_path: Path) -> None:
    model = _series(80_000, 10_000_000)
    sensor = _series(8_000, 100_000_000, offset=1, seed=1)
    _write(tmp_path / "b", {"nox/model": model, "nox/sensor": sensor})
    with open_bag(tmp_path / "b") as bag:
        chunks = list(bag.chunks(["nox/model", "nox/sensor"], min_messages=5_000))
    assert len(chunks) > 3
    assert chunks[-1].watermark_ns is None
    assert all(c.watermark_ns is not None for c in chunks[:-1])
    for i, c in enumerate(chunks[:-1]):
        later = [s.t_ns for cc in chunks[i + 1 :] for s in cc.series.values() if s.t_ns.size]
        assert int(min(x.min() for x in later)) >= c.watermark_ns  # type: ignore[operator]
    for topic, ref in (("nox/model", model), ("nox/sensor", sensor)):
        t = np.concatenate([c.series[topic].t_ns for c in chunks])
        np.testing.assert_array_equal(t, ref.t_ns)


def _rosbags_bag(path: Path, msgs: list[tuple[str, str, int, bytes]],
                 plugin: StoragePlugin = StoragePlugin.MCAP) -> None:
    """A bag written message by message by plain rosbags (recording order as given)."""
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, typ, _, _ in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=TS)
        for topic, _, t, raw in msgs:
            w.write(conns[topic], t, raw)


def _f64(v: float, big_endian: bool = False) -> bytes:
    if big_endian:
        return b"\x00\x00\x00\x00" + struct.pack(">d", v)
    return b"\x00\x01\x00\x00" + struct.pack("<d", v)


def test_big_endian_and_sqlite_fall_back_to_the_typestore(tmp_path: Path) -> None:
    msgs = [("nox/model", FLOAT64, T0 + i, _f64(i * 1.5, big_endian=i % 2 == 1))
            for i in range(50)]
    _rosbags_bag(tmp_path / "be", msgs)
    np.testing.assert_array_equal(read_series(tmp_path / "be", "nox/model").values,
                                  np.arange(50) * 1.5)
    _rosbags_bag(tmp_path / "db", msgs, StoragePlugin.SQLITE3)
    got = read_series(tmp_path / "db", "nox/model")
    np.testing.assert_array_equal(got.values, np.arange(50) * 1.5)
    np.testing.assert_array_equal(got.t_ns, T0 + np.arange(50))


def test_non_monotonic_recording_is_an_error(tmp_path: Path) -> None:
    msgs = [("nox/model", FLOAT64, T0 + t, _f64(1.0)) for t in (0, 10, 5, 20)]
    _rosbags_bag(tmp_path / "b", msgs)
    with pytest.raises(BagError, match="not monotonic"):
        read_series(tmp_path / "b", "nox/model")


def test_validation_messages(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such file"):
        open_bag(tmp_path / "missing")
    (tmp_path / "d").mkdir()
    with pytest.raises(BagError, match=r"no metadata\.yaml"):
        open_bag(tmp_path / "d")
    (tmp_path / "f.txt").write_text("hello")
    with pytest.raises(BagError, match="not a bag"):
        open_bag(tmp_path / "f.txt")
    _rosbags_bag(tmp_path / "s", [("nox/sensor", "std_msgs/msg/String", T0, b"\x00" * 8)])
    with open_bag(tmp_path / "s") as bag, pytest.raises(BagError, match="has type"):
        bag.require(["nox/sensor"])
    with open_bag(tmp_path / "s") as bag, pytest.raises(BagError, match="no topic 'nox/model'"):
        bag.require(["nox/model"])


def test_writer_is_atomic(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for exc in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc), BagWriter(out) as w:
            w.write({"nox/model": _series(50_000, 1000)})
            raise exc
        assert list(tmp_path.iterdir()) == []
    _write(out, {"nox/model": _series(10, 1000)})
    with pytest.raises(BagError, match="exists"):
        BagWriter(out)
    with BagWriter(out, overwrite=True) as w:
        w.write({"nox/model": _series(20, 1000)})
    assert read_series(out, "nox/model").t_ns.size == 20
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_writer_orders_across_calls_and_rejects_disorder(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "b") as w:
        w.write({"a": Series(np.array([T0 + 5, T0 + 30]), np.array([1.0, 2.0]))}, upto_ns=T0 + 10)
        w.write({"b": Series(np.array([T0 + 10, T0 + 20]), np.array([3.0, 4.0]))})
    mcap = next((tmp_path / "b").glob("*.mcap"))
    order = [(m.channel.topic, m.log_time_ns - T0)
             for m in read_ros2_messages(str(mcap), log_time_order=False)]
    assert order == [("/a", 5), ("/b", 10), ("/b", 20), ("/a", 30)]  # fully qualified
    with pytest.raises(BagError, match="out of time order"), BagWriter(tmp_path / "c") as w:
        w.write({"a": Series(np.array([T0 + 5]), np.array([1.0]))})
        w.write({"a": Series(np.array([T0 + 1]), np.array([1.0]))})
    assert not (tmp_path / "c").exists()


def test_relative_and_absolute_names_are_the_same_topic(tmp_path: Path) -> None:
    """``ros2 bag record`` stores /nox/model; our tools ask for nox/model (and vice versa)."""
    model = _series(30, 10_000_000)
    _rosbags_bag(tmp_path / "abs", [
        *(("/nox/model", FLOAT64, t, _f64(v)) for t, v in zip(model.t_ns.tolist(),
                                                               model.values.tolist())),
        *(("/nox/sensor", FLOAT64, T0 + 10**9 + i, _f64(float(i))) for i in range(3)),
    ])
    with open_bag(tmp_path / "abs") as bag:
        assert bag.resolve("nox/model") == "/nox/model"
        assert bag.resolve("/nox/model") == "/nox/model"
        assert bag.resolve("nox/other") is None
        bag.require(["nox/model", "nox/sensor"])
        assert bag.has("nox/model") and not bag.has("nox/truth")
        np.testing.assert_array_equal(bag.series("nox/model").values, model.values)
        chunks = list(bag.chunks(["nox/model", "/nox/sensor", "nox/none"]))
        got = chunks[-1].series if len(chunks) == 1 else None
        assert got is not None and set(got) == {"nox/model", "/nox/sensor", "nox/none"}
        np.testing.assert_array_equal(got["nox/model"].t_ns, model.t_ns)
        assert got["/nox/sensor"].t_ns.size == 3 and got["nox/none"].t_ns.size == 0
        with pytest.raises(BagError, match="no topic 'nox/truth'"):
            bag.require(["nox/truth"])
    # Relative names in the bag answer absolute requests too; with both, the exact one wins.
    _rosbags_bag(tmp_path / "both", [  # an old bag (relative names) cannot be made by BagWriter
        *(("nox/model", FLOAT64, t, _f64(v)) for t, v in zip(model.t_ns.tolist(),
                                                              model.values.tolist())),
        *(("/nox/model", FLOAT64, T0 + 10**9 + i, _f64(float(i))) for i in range(3)),
    ])
    with open_bag(tmp_path / "both") as bag:
        assert bag.resolve("nox/model") == "nox/model"
        assert bag.resolve("/nox/model") == "/nox/model"
        assert bag.series("/nox/model").t_ns.size == 3
        assert bag.series("nox/model").t_ns.size == 30
    _rosbags_bag(tmp_path / "rel", [("nox/model", FLOAT64, t, _f64(v))
                                    for t, v in zip(model.t_ns.tolist(), model.values.tolist())])
    assert read_series(tmp_path / "rel", "/nox/model").t_ns.size == 30


def test_writer_rejects_negative_log_times(tmp_path: Path) -> None:
    """MCAP log times are unsigned: a negative one is one BagError, and nothing is left."""
    out = tmp_path / "neg"
    with pytest.raises(BagError, match="before 1970") as info, BagWriter(out) as w:
        w.write({"ok": Series(np.array([5, 10]), np.array([1.0, 2.0]))}, upto_ns=10)
        w.write({"nox/estimate_aligned": Series(np.array([-800, 20]), np.array([1.0, 2.0]))})
    assert "\n" not in str(info.value) and "nox/estimate_aligned" in str(info.value)
    assert list(tmp_path.iterdir()) == []
    # Log time 0 is fine.
    _write(out, {"a": Series(np.array([0, 1]), np.array([1.0, 2.0]))})
    assert read_series(out, "a").t_ns.tolist() == [0, 1]


@pytest.mark.parametrize("name", ["bag", "bag.mcap"])
def test_written_bags_name_the_jazzy_distro(tmp_path: Path, name: str) -> None:
    """metadata.yaml and the MCAP's rosbag2 record say ros_distro: jazzy (what
    ``ros2 bag info`` shows), not rosbags' placeholder."""
    import yaml
    from mcap.reader import make_reader

    out = tmp_path / name
    _write(out, {"nox/model": _series(10, 1000)})
    mcap = out if name.endswith(".mcap") else next(out.glob("*.mcap"))
    with mcap.open("rb") as f:
        recs = [r for r in make_reader(f).iter_metadata() if r.name == "rosbag2"]
    assert len(recs) == 1
    meta = yaml.safe_load(recs[0].metadata["serialized_metadata"])
    assert meta["ros_distro"] == "jazzy"
    assert meta["topics_with_message_count"][0]["message_count"] == 10
    if out.is_dir():
        doc = yaml.safe_load((out / "metadata.yaml").read_text())
        assert doc["rosbag2_bagfile_information"]["ros_distro"] == "jazzy"
        assert doc["rosbag2_bagfile_information"]["message_count"] == 10
    assert read_series(out, "nox/model").t_ns.size == 10  # still readable


#: The keys of rosbag2's metadata (rosbag2_storage/yaml.hpp, BagMetadata encode), in order.
ROSBAG2_KEYS = ["version", "storage_identifier", "duration", "starting_time", "message_count",
                "topics_with_message_count", "compression_format", "compression_mode",
                "relative_file_paths", "files", "custom_data", "ros_distro"]


def test_written_metadata_follows_the_rosbag2_version_9_layout(tmp_path: Path) -> None:
    """What ``ros2 bag info`` parses: every field of version 9, with the types rosbag2's
    decoder reads (offered_qos_profiles a sequence, custom_data a map of strings)."""
    import yaml
    from rosbags.rosbag2 import Reader

    model, sensor = _series(3000, 10_000_000), _series(300, 100_000_000, offset=5, seed=1)
    _write(tmp_path / "b", {"nox/model": model, "nox/sensor": sensor}, k="v")
    text = (tmp_path / "b" / "metadata.yaml").read_text()
    info = yaml.safe_load(text)["rosbag2_bagfile_information"]
    assert list(info) == ROSBAG2_KEYS
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["b.mcap"]
    t0, t1 = int(model.t_ns[0]), int(max(model.t_ns[-1], sensor.t_ns[-1]))
    assert info["starting_time"] == {"nanoseconds_since_epoch": t0}
    assert info["duration"] == {"nanoseconds": t1 - t0}
    assert info["message_count"] == 3300
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["files"] == [{"path": "b.mcap", "starting_time": {"nanoseconds_since_epoch": t0},
                              "duration": {"nanoseconds": t1 - t0}, "message_count": 3300}]
    assert info["custom_data"] == {"k": "v"} and info["ros_distro"] == "jazzy"
    digest = TS.hash_rihs01(FLOAT64)
    assert info["topics_with_message_count"] == [
        {"topic_metadata": {"name": name, "type": FLOAT64, "serialization_format": "cdr",
                            "offered_qos_profiles": [], "type_description_hash": digest},
         "message_count": n}
        for name, n in (("/nox/model", 3000), ("/nox/sensor", 300))
    ]
    # rosbags' reader (which checks the metadata) agrees.
    with Reader(tmp_path / "b") as r:
        assert r.message_count == 3300 and r.duration == t1 - t0 + 1
        assert {c.topic: c.msgcount for c in r.connections} == {"/nox/model": 3000,
                                                                 "/nox/sensor": 300}


@pytest.mark.parametrize("name", ["bag", "bag.mcap"])
def test_written_mcap_is_valid_for_the_official_reader(tmp_path: Path, name: str) -> None:
    """Chunk CRCs, the summary CRC of the footer, statistics, the ros2 profile, schema and
    channel records as rosbag2 writes them."""
    import zlib

    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    model = _series(70_000, 10_000_000)
    sensor = _series(7_000, 100_000_000, offset=1, seed=1)
    _write(tmp_path / name, {"nox/model": model, "nox/sensor": sensor})
    path = tmp_path / name
    path = path if path.is_file() else next(path.glob("*.mcap"))
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 77_000
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 1
        (schema,) = summary.schemas.values()
        assert (schema.name, schema.encoding, schema.data) == (FLOAT64, "ros2msg",
                                                               b"float64 data\n")
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert ch.metadata["topic_type_hash"] == TS.hash_rihs01(FLOAT64)
            assert ch.metadata["offered_qos_profiles"] == "[]"
        got = [(c.topic, m.log_time) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert len(got) == 77_000
    assert [t for tp, t in got if tp == "/nox/model"] == model.t_ns.tolist()
    # Footer summary CRC: crc32 of the summary section and the footer's first fields.
    data = path.read_bytes()
    footer = data[-8 - 29 : -8]
    op, length, s_start, _offsets_start, crc = struct.unpack("<BQQQI", footer)
    assert (op, length) == (0x02, 20) and crc != 0
    assert zlib.crc32(footer[:-4], zlib.crc32(data[s_start : len(data) - 8 - 29])) == crc
    # A linear read of every record (data-section order) succeeds too.
    with path.open("rb") as f:
        assert sum(1 for r in StreamReader(f, validate_crcs=True).records
                   if type(r).__name__ == "Message") == 77_000


def test_overwrite_replaces_only_a_bag(tmp_path: Path) -> None:
    """--force used to delete whatever OUT held; now only a bag is replaced."""
    data = {"nox/model": _series(5, 1000)}
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    results = tmp_path / "results"
    results.mkdir()
    (results / "metadata.yaml").write_text("x: 1")
    (results / "thesis.tex").write_text("keep me too")
    plain = tmp_path / "plain"
    plain.mkdir()
    for out, why in ((notes, r"is a file that is not a bag \(\.mcap\)"),
                     (results, r"is a directory that holds more than a bag \(thesis\.tex\)"),
                     (plain, r"is a directory but not a rosbag2 bag \(no metadata\.yaml\)")):
        with pytest.raises(BagError, match=f"{why}: only a bag is replaced"):
            BagWriter(out, overwrite=True)
    assert notes.read_text() == "keep me" and (results / "thesis.tex").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "plain", "results"]
    # Bags (a directory and a bare file) are replaced.
    for name in ("bag", "bag.mcap"):
        _write(tmp_path / name, data)
        with BagWriter(tmp_path / name, overwrite=True) as w:
            w.write({"nox/model": _series(7, 1000)})
        assert read_series(tmp_path / name, "nox/model").t_ns.size == 7


def test_float64_schema_is_the_typestores() -> None:
    """The Float64 schema written without the typestore is the one rosbags generates."""
    msgdef, _ = TS.generate_msgdef(FLOAT64, ros_version=2)
    assert (msgdef, TS.hash_rihs01(FLOAT64)) == FLOAT64_SCHEMA
