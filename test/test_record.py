"""``drift-observer record``: live topics into a rosbag2 MCAP bag, as a ROS user runs it.

Real processes on loopback DDS (this run's domain): ``play`` publishes a synthetic bench,
``record`` records it, and the recorded bag is read back by ``replay``, ``export`` and
``plot``. The values must come back bit for bit. Ctrl-C and SIGTERM finish the bag; after
SIGKILL the readers get what was written up to the last complete chunk. ``metadata.yaml`` is
checked against what rosbag2's own decoder (rosbag2_storage ``yaml.hpp``,
``convert<BagMetadata>::decode`` for version 9, ROS 2 Jazzy) requires, since ``ros2 bag info``
cannot be installed here.
"""

from __future__ import annotations

import ast
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drift_observer.io.bags import BagWarning, open_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

pytest.importorskip("rclpy")

pytestmark = pytest.mark.ros
CLI = [sys.executable, "-m", "drift_observer.cli"]
REPO = Path(__file__).resolve().parent.parent


def _bench(tmp_path: Path, duration: float = 6.0) -> Path:
    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(duration=duration, model_rate=50.0, engine_rate=5.0,
                                     warmup=1.0, seed=5))
    return bag


class _Proc:
    """A CLI subprocess whose stdout lines are read as they come."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.p = subprocess.Popen([*CLI, *args], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []

    def wait_line(self, prefix: str, count: int = 1, timeout: float = 30.0) -> None:
        """Read stdout until ``count`` lines start with ``prefix``."""
        assert self.p.stdout is not None
        deadline = time.monotonic() + timeout
        while sum(line.startswith(prefix) for line in self.lines) < count:
            assert time.monotonic() < deadline, f"no {prefix!r} in {self.lines}"
            line = self.p.stdout.readline()
            if not line:
                raise AssertionError(f"exited ({self.p.wait()}): {self.p.stderr.read()}")  # type: ignore[union-attr]
            self.lines.append(line)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> tuple[int, str, str]:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        out, err = self.p.communicate(timeout=timeout)
        return self.p.returncode, out, err


def _play(bag: Path, env: dict[str, str], *extra: str) -> None:
    res = subprocess.run([*CLI, "play", str(bag), "--rate", "4", "--wait-subscribers", "1",
                          "--wait-timeout", "20", *extra],
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


# rosbag2_storage yaml.hpp (Jazzy, version 9): what convert<BagMetadata>::decode reads, and
# the YAML kind each field must have (yaml-cpp's as<T>() throws on anything else).
_INT, _STR, _MAP, _SEQ = "int", "str", "map", "seq"
_BAG_FIELDS = {
    "version": _INT, "storage_identifier": _STR, "duration": _MAP, "starting_time": _MAP,
    "message_count": _INT, "topics_with_message_count": _SEQ, "relative_file_paths": _SEQ,
    "compression_format": _STR, "compression_mode": _STR, "files": _SEQ, "ros_distro": _STR,
}
_TOPIC_FIELDS = {"name": _STR, "type": _STR, "serialization_format": _STR,
                 "offered_qos_profiles": _SEQ, "type_description_hash": _STR}


def _kind(v: Any, kind: str) -> bool:
    return {_INT: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
            _STR: isinstance(v, str), _MAP: isinstance(v, dict),
            _SEQ: isinstance(v, list)}[kind]


def check_rosbag2_metadata(bagdir: Path) -> dict[str, Any]:
    """metadata.yaml as rosbag2's decoder (version 9) reads it; returns the document."""
    doc = yaml.safe_load((bagdir / "metadata.yaml").read_text())
    info = doc["rosbag2_bagfile_information"]
    for key, kind in _BAG_FIELDS.items():
        assert key in info and _kind(info[key], kind), (key, info.get(key))
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert "custom_data" in info and (info["custom_data"] is None
                                      or isinstance(info["custom_data"], dict))
    assert _kind(info["duration"]["nanoseconds"], _INT)
    assert _kind(info["starting_time"]["nanoseconds_since_epoch"], _INT)
    for entry in info["topics_with_message_count"]:
        assert _kind(entry["message_count"], _INT)
        for key, kind in _TOPIC_FIELDS.items():
            assert _kind(entry["topic_metadata"][key], kind), key
        assert entry["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    for f in info["files"]:
        assert _kind(f["path"], _STR) and _kind(f["message_count"], _INT)
        assert _kind(f["starting_time"]["nanoseconds_since_epoch"], _INT)
        assert _kind(f["duration"]["nanoseconds"], _INT)
        assert (bagdir / f["path"]).is_file()
    assert [f["path"] for f in info["files"]] == info["relative_file_paths"]
    assert sum(e["message_count"] for e in info["topics_with_message_count"]) == \
        info["message_count"] == sum(f["message_count"] for f in info["files"])
    return dict(info)


def test_record_play_round_trip_is_bit_exact(tmp_path: Path, ros_env: dict[str, str]) -> None:
    bench = _bench(tmp_path)
    out = tmp_path / "rec"
    rec = _Proc(["record", str(out)], ros_env)
    try:
        rec.wait_line("recording into")
        _play(bench, ros_env)
        time.sleep(1.0)  # the last messages in flight
    finally:
        code, _, err = rec.stop(signal.SIGINT)
    assert code == 0, err
    assert "Traceback" not in err and "SIGINT: recorded" in err
    info = check_rosbag2_metadata(out)
    assert info["relative_file_paths"] == ["rec_0.mcap"]
    with open_bag(bench) as b, open_bag(out) as r:
        live = [t for t in b.float64_topics() if t not in ("/nox/truth", "/nox/true_drift")]
        assert sorted(r.topics) == sorted(live)  # fully qualified names, as synth's
        for t in live:
            want, got = b.series(t), r.series(t)
            # Every message (reliable, loopback), in order, bit for bit.
            assert got.values.tobytes() == want.values.tobytes(), t
            assert np.all(np.diff(got.t_ns) >= 0)
    from _topics import missing_layout_topics  # both viewers' layouts find its series

    assert not missing_layout_topics(out, frozenset({"/nox/model", "/nox/sensor"}))
    # The tools read the recorded bag (as IN) like any other.
    for cmd in (["replay", str(out), str(tmp_path / "replayed"), "--json"],
                ["export", str(out), str(tmp_path / "rec.csv")],
                ["plot", str(tmp_path / "replayed"), str(tmp_path / "rec.png")]):
        res = subprocess.run([*CLI, *cmd], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, (cmd, res.stderr)
    with open_bag(tmp_path / "replayed") as rp:
        assert rp.series("nox/drift").values.size > 0


def test_sigterm_finishes_the_bag_and_other_types_are_recorded(
        tmp_path: Path, ros_env: dict[str, str]) -> None:
    bench = _bench(tmp_path, duration=3.0)
    out = tmp_path / "rec"
    rec = _Proc(["record", str(out), "--topics", "nox/model", "/clock", "no/such/topic"],
                ros_env)
    try:
        rec.wait_line("recording into")
        _play(bench, ros_env, "--clock", "--topics", "nox/model")
        time.sleep(1.0)
    finally:
        code, out_text, err = rec.stop(signal.SIGTERM)
    assert code == 0, err
    assert "SIGTERM: recorded" in err and "no publisher seen for /no/such/topic" in err
    assert "recording /clock [rosgraph_msgs/msg/Clock, reliable]" in out_text + "".join(rec.lines)
    check_rosbag2_metadata(out)
    with open_bag(bench) as b, open_bag(out) as r:
        assert r.topics["/clock"].msgtype == "rosgraph_msgs/msg/Clock"
        clocks = r.messages("/clock", "rosgraph_msgs/msg/Clock")
        ns = [c.clock.sec * 10**9 + c.clock.nanosec for _, c in clocks]
        model_t = b.series("nox/model").t_ns
        # play --clock: the bag's time from its start to the last message played.
        assert ns[0] == b.start_ns and ns[-1] == model_t[-1] and ns == sorted(ns)
        assert r.series("nox/model").values.tobytes() == b.series("nox/model").values.tobytes()


def test_killed_recorder_leaves_a_bag_replay_reads(tmp_path: Path,
                                                   ros_env: dict[str, str]) -> None:
    bench = _bench(tmp_path, duration=20.0)
    out = tmp_path / "rec"
    rec = _Proc(["record", str(out), "--topics", "nox/model", "nox/sensor"], ros_env)
    play = None
    try:
        rec.wait_line("recording into")
        play = subprocess.Popen([*CLI, "play", str(bench), "--rate", "2", "--wait-subscribers",
                                 "1", "--wait-timeout", "20"], env=ros_env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rec.wait_line("recording /nox/", count=2)
        time.sleep(4.0)  # a few seconds of data, several chunks flushed (every 1 s)
        rec.p.kill()  # SIGKILL: no finishing
        rec.p.wait(timeout=10)
    finally:
        if play is not None:
            play.kill()
            play.wait()
        rec.stop()
    assert not (out / "metadata.yaml").exists()
    assert (out / "rec_0.mcap").is_file()
    before = (out / "rec_0.mcap").read_bytes()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open_bag(out) as r, open_bag(bench) as b:
            got = r.series("nox/model").values
            want = b.series("nox/model").values
            assert r.unfinished
    assert any(issubclass(w.category, BagWarning) and "no metadata.yaml" in str(w.message)
               for w in caught)
    # Some seconds at 2x of 50 Hz were recorded; what is there is the start of what was
    # played, bit for bit (nothing invented, nothing out of order).
    assert got.size >= 100
    assert got.tobytes() == want[: got.size].tobytes()
    res = subprocess.run([*CLI, "replay", str(out), str(tmp_path / "replayed")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "no metadata.yaml" in res.stderr and "Traceback" not in res.stderr
    assert (out / "rec_0.mcap").read_bytes() == before  # the input is untouched


def test_truncated_last_chunk_is_skipped(tmp_path: Path) -> None:
    """The reader's side of a kill: a file cut anywhere (inside a chunk, inside a record
    header) gives the complete chunks before the cut, never an error or a partial chunk."""
    import struct

    from drift_observer.core.topics import FLOAT64
    from drift_observer.io import _mcap_codec as codec
    from drift_observer.io.live_bag import LiveBagWriter

    src = tmp_path / "full"
    w = LiveBagWriter(src)
    cid = w.add_topic("/nox/model", FLOAT64)
    n = 200_000  # several 1 MiB chunks
    for i in range(n):
        w.write(cid, 1_000_000 + i, b"\x00\x01\x00\x00" + struct.pack("<d", float(i)))
    w.finish()
    data = (src / "full_0.mcap").read_bytes()
    with codec.McapFile(src / "full_0.mcap") as f:
        starts = sorted(c.chunk_start_offset for c in f._chunks)
    assert len(starts) >= 3
    for cut in (starts[2] + 5, starts[2] + 100, starts[1] - 3, len(data) - 10):
        d = tmp_path / f"cut{cut}"
        d.mkdir()
        (d / "cut_0.mcap").write_bytes(data[:cut])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BagWarning)
            with open_bag(d) as b:
                v = b.series("/nox/model").values
        assert v.size > 0 and np.array_equal(v, np.arange(v.size, dtype=float))
        assert v.size < n or cut == len(data) - 10


def test_refusals_are_one_line(tmp_path: Path, ros_env: dict[str, str]) -> None:
    exists = tmp_path / "exists"
    exists.mkdir()
    (exists / "keep.txt").write_text("mine")
    cases = [
        (["record", str(exists)], "exists already"),
        (["record", str(tmp_path / "nodir" / "out")], "does not exist"),
        (["record", str(tmp_path / "a"), "--duration", "-1"], "--duration"),
        (["record", str(tmp_path / "b"), "--duration", "nan"], "--duration"),
        (["record", str(tmp_path / "c"), "--duration", "inf"], "--duration"),
        (["record", str(tmp_path / "d"), "--topics", "/"], "--topics"),
        (["record", str(tmp_path / "e"), "--topics", "bad topic!"], "invalid topic name"),
        (["record", str(tmp_path / "f"), "stray"], "unrecognized arguments"),
    ]
    for args, words in cases:
        res = subprocess.run([*CLI, *args], env=ros_env, capture_output=True, text=True,
                             timeout=60)
        assert res.returncode != 0, args
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], (args, res.stderr)
    assert (exists / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in exists.iterdir()) == ["keep.txt"]


def test_duration_stops_by_itself_with_an_empty_but_valid_bag(
        tmp_path: Path, ros_env: dict[str, str]) -> None:
    out = tmp_path / "quiet"
    res = subprocess.run([*CLI, "record", str(out), "--duration", "1"], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "--duration reached: recorded 0 message(s)" in res.stderr
    info = check_rosbag2_metadata(out)
    assert info["message_count"] == 0


def test_demo_records_with_record_and_imports_no_rclpy() -> None:
    """The demo's live outputs come from ``drift-observer record`` (no rclpy in demo.py)."""
    tree = ast.parse((REPO / "drift_observer" / "demo.py").read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    imported |= {(n.module or "").split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom) and n.level == 0}
    assert not imported & {"rclpy", "std_msgs", "rosgraph_msgs"}
    assert '"record"' in (REPO / "drift_observer" / "demo.py").read_text()
