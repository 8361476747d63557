"""``drift-observer record`` stores the publishers' offered QoS as ``ros2 bag record`` does.

So that ``ros2 bag play`` offers the recorded reliability and durability again (issue 26
#12). The serialisation is checked against rosbag2's Jazzy sources (github.com/ros2/rosbag2,
branch ``jazzy``):

- ``rosbag2_storage/src/rosbag2_storage/qos.cpp``: ``convert<rclcpp::QoS>::encode`` (version
  9): the keys and their order, policies as the strings of rmw's
  ``rmw_qos_*_policy_to_str`` (github.com/ros2/rmw, ``rmw/src/qos_string_conversions.c``)
  and ``unknown`` for UNKNOWN, durations ``{sec, nsec}`` (``convert<rmw_time_t>``), infinite
  being ``RMW_DURATION_INFINITE`` ``{9223372036, 854775807}`` (``rmw/include/rmw/time.h``);
- ``rosbag2_storage/include/rosbag2_storage/yaml.hpp``: ``convert<TopicMetadata>::encode``
  writes ``offered_qos_profiles`` as a YAML sequence from version 9 on (a string before);
- ``rosbag2_storage_mcap/src/mcap_storage.cpp``: the channel metadata
  ``offered_qos_profiles`` is ``serialize_rclcpp_qos_vector`` (``YAML::Dump``, no final
  newline), read back with ``to_rclcpp_qos_vector``; the text layout is that of the bags in
  ``rosbag2_py/test/resources/mcap``.

Read with independent readers (``yaml``, the ``mcap`` library), not the package's own.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from drift_observer.io.bags import open_bag

pytest.importorskip("rclpy")

pytestmark = pytest.mark.ros
CLI = [sys.executable, "-m", "drift_observer.cli"]

#: Two publishers: the model reliable + transient local, the sensor best effort + volatile.
PUBLISHER = textwrap.dedent("""
    import time, rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy as R, DurabilityPolicy as D
    from std_msgs.msg import Float64
    rclpy.init()
    n = rclpy.create_node("qos_publisher")
    m = n.create_publisher(Float64, "nox/model", QoSProfile(
        depth=7, reliability=R.RELIABLE, durability=D.TRANSIENT_LOCAL))
    s = n.create_publisher(Float64, "nox/sensor", QoSProfile(
        depth=3, reliability=R.BEST_EFFORT, durability=D.VOLATILE))
    end = time.monotonic() + 30
    while (m.get_subscription_count() < 1 or s.get_subscription_count() < 1) \\
            and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(0.5)
    for i in range(200):
        m.publish(Float64(data=100.0 + i))
        if i % 5 == 0:
            s.publish(Float64(data=90.0 + i))
        time.sleep(0.01)
    time.sleep(1.0)
    n.destroy_node()
    rclpy.shutdown()
""")

_INF = {"sec": 9223372036, "nsec": 854775807}


def _profile(reliability: str, durability: str) -> dict[str, Any]:
    # The graph carries no history: rmw reports UNKNOWN and depth 0 for a remote endpoint
    # (what rosbag2 Jazzy records too); the durations a default publisher offers are infinite.
    return {"history": "unknown", "depth": 0, "reliability": reliability,
            "durability": durability, "deadline": _INF, "lifespan": _INF,
            "liveliness": "automatic", "liveliness_lease_duration": _INF,
            "avoid_ros_namespace_conventions": False}


EXPECTED = {"/nox/model": _profile("reliable", "transient_local"),
            "/nox/sensor": _profile("best_effort", "volatile")}
KEYS = ["history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
        "liveliness_lease_duration", "avoid_ros_namespace_conventions"]


def _yaml_cpp_text(p: dict[str, Any]) -> str:
    """``YAML::Dump`` of a one-profile sequence, as in rosbag2_py/test/resources/mcap."""
    def d(k: str) -> str:
        return f"  {k}:\n    sec: {p[k]['sec']}\n    nsec: {p[k]['nsec']}\n"
    return (f"- history: {p['history']}\n  depth: {p['depth']}\n"
            f"  reliability: {p['reliability']}\n  durability: {p['durability']}\n"
            + d("deadline") + d("lifespan") + f"  liveliness: {p['liveliness']}\n"
            + d("liveliness_lease_duration") + "  avoid_ros_namespace_conventions: false")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # conftest set this run's ROS_DOMAIN_ID and loopback discovery in os.environ.
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    out = tmp_path_factory.mktemp("qos") / "rec"
    rec = subprocess.Popen([*CLI, "record", str(out), "--topics", "nox/model", "nox/sensor"],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pub = subprocess.run([sys.executable, "-c", PUBLISHER], env=env, capture_output=True,
                             text=True, timeout=120)
        assert pub.returncode == 0, pub.stderr
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=60)
    assert rec.returncode == 0, err
    return out


def test_metadata_yaml_holds_each_publishers_qos(recorded: Path) -> None:
    info = yaml.safe_load((recorded / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    topics = {e["topic_metadata"]["name"]: e["topic_metadata"]
              for e in info["topics_with_message_count"]}
    assert sorted(topics) == sorted(EXPECTED)
    for name, want in EXPECTED.items():
        profiles = topics[name]["offered_qos_profiles"]
        assert isinstance(profiles, list) and len(profiles) == 1  # one publisher each
        assert list(profiles[0]) == KEYS  # rosbag2's key order
        assert profiles[0] == want, name
        assert type(profiles[0]["depth"]) is int
        assert type(profiles[0]["avoid_ros_namespace_conventions"]) is bool


def test_mcap_channels_and_embedded_record_hold_the_same_qos(recorded: Path) -> None:
    from mcap.reader import make_reader

    with (recorded / "rec_0.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c.metadata for c in summary.channels.values()}
        (record,) = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    for name, want in EXPECTED.items():
        text = channels[name]["offered_qos_profiles"]
        assert text == _yaml_cpp_text(want)  # byte for byte as yaml-cpp dumps it
        assert yaml.safe_load(text) == [want]
    # The embedded copy is the BagMetadata itself (mcap_storage.cpp, update_metadata).
    embedded = yaml.safe_load(record.metadata["serialized_metadata"])
    topics = {e["topic_metadata"]["name"]: e["topic_metadata"]["offered_qos_profiles"]
              for e in embedded["topics_with_message_count"]}
    assert topics == {name: [want] for name, want in EXPECTED.items()}


def test_the_package_reads_and_replays_the_bag(recorded: Path, tmp_path: Path) -> None:
    with open_bag(recorded) as b:
        model = b.series("nox/model").values
        assert model.tolist() == [100.0 + i for i in range(200)]  # reliable: every message
        assert b.series("nox/sensor").values.size > 0
    res = subprocess.run([*CLI, "replay", str(recorded), str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    with open_bag(tmp_path / "out") as o:
        assert o.series("nox/drift").values.size > 0


def test_a_bag_without_publishers_qos_still_reads(tmp_path: Path) -> None:
    """Bags the package wrote before (``[]`` in metadata.yaml and the channel) and bags of
    topics declared without QoS read as before."""
    import struct

    from drift_observer.core.topics import FLOAT64
    from drift_observer.io.live_bag import LiveBagWriter

    w = LiveBagWriter(tmp_path / "old")
    cid = w.add_topic("/nox/model", FLOAT64)
    for i in range(10):
        w.write(cid, 1_000 + i, b"\x00\x01\x00\x00" + struct.pack("<d", float(i)))
    w.finish()
    info = yaml.safe_load((tmp_path / "old" / "metadata.yaml").read_text())
    (entry,) = info["rosbag2_bagfile_information"]["topics_with_message_count"]
    assert entry["topic_metadata"]["offered_qos_profiles"] == []
    from mcap.reader import make_reader

    with (tmp_path / "old" / "old_0.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert [c.metadata["offered_qos_profiles"] for c in summary.channels.values()] == ["[]"]
    with open_bag(tmp_path / "old") as b:
        assert b.series("/nox/model").values.tolist() == [float(i) for i in range(10)]
