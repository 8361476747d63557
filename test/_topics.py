"""Bags with fully qualified topic names, as ``ros2 bag record`` writes them (``/nox/model``),
made by plain rosbags from one of our bags (whose names are relative)."""

from __future__ import annotations

import heapq
from pathlib import Path

from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from drift_observer.io.bags import FLOAT64, open_bag

TS = get_typestore(Stores.ROS2_JAZZY)


def absolute_copy(src: Path, dst: Path) -> list[str]:
    """Copy every Float64 topic of ``src`` to ``dst`` as ``/<topic>`` (rosbags Writer, message
    by message, in log-time order; custom_data kept). Returns the new topic names."""
    with open_bag(src) as bag:
        topics = bag.float64_topics()
        series = {t: bag.series(t) for t in topics}
        custom = dict(bag.custom_data)
    Float64 = TS.types[FLOAT64]
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for k, v in custom.items():
            w.set_custom_data(k, v)
        conns = {t: w.add_connection("/" + t.lstrip("/"), FLOAT64, typestore=TS)
                 for t in topics}
        streams = [[(tt, t, v) for tt, v in zip(s.t_ns.tolist(), s.values.tolist())]
                   for t, s in series.items()]
        for tt, t, v in heapq.merge(*streams):
            w.write(conns[t], tt, TS.serialize_cdr(Float64(data=v), FLOAT64))
    return ["/" + t.lstrip("/") for t in topics]


def relative_copy(src: Path, dst: Path) -> list[str]:
    """``src`` as a bag written before every topic was fully qualified: each topic (Float64
    and Float64MultiArray) renamed ``/x`` -> ``x`` (rosbags Writer, message by message, in
    log-time order; custom_data kept). Returns the new topic names."""
    with open_bag(src) as bag:
        msgs = [(t, topic, raw) for topic in bag.topics
                for t, raw in _raw_messages(bag.path, topic)]
        types = {topic: info.msgtype for topic, info in bag.topics.items()}
        custom = dict(bag.custom_data)
    msgs.sort(key=lambda m: m[0])
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for k, v in custom.items():
            w.set_custom_data(k, v)
        conns = {t: w.add_connection(t.lstrip("/"), types[t], typestore=TS) for t in types}
        for tt, topic, raw in msgs:
            w.write(conns[topic], tt, raw)
    return [t.lstrip("/") for t in types]


def _raw_messages(path: Path, topic: str) -> list[tuple[int, bytes]]:
    from rosbags.highlevel import AnyReader

    with AnyReader([path], default_typestore=TS) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [(t, bytes(raw)) for _, t, raw in r.messages(connections=conns)]


# ------------------------------------------------------------- the shipped viewer layouts

REPO = Path(__file__).resolve().parent.parent
LAYOUTS = REPO / "layouts"
#: Series of the layouts that only a bag replayed with the map (or the node with it) has.
MAP_TOPICS = frozenset({"/nox/estimate_map", "/nox/drift_map"})
#: ... and what only the live node publishes (``record`` of a running node).
NODE_TOPICS = frozenset({"/diagnostics"})


def plotjuggler_topics() -> set[str]:
    """Every topic a series of layouts/drift_observer.plotjuggler.xml reads (a curve's
    ``<topic>/<field>``, a custom series' sources), as the layout names it."""
    import xml.etree.ElementTree as ET

    from drift_observer.core.topics import DIAGNOSTICS_TOPIC, TOPICS

    root = ET.parse(LAYOUTS / "drift_observer.plotjuggler.xml").getroot()
    snippets = {s.get("name"): s for s in root.iter("snippet")}
    names = [c.get("name") or "" for c in root.iter("curve") if c.get("name") not in snippets]
    for s in snippets.values():
        names.append(s.findtext("linked_source") or "")
        names += [v.text or "" for v in (s.find("additional_sources") or [])]
    known = sorted({"/" + t.name for t in TOPICS} | {DIAGNOSTICS_TOPIC}, key=len, reverse=True)
    out = set()
    for name in names:
        topic = next((t for t in known if name.startswith(t + "/")), None)
        assert topic is not None, f"{name}: no topic of the package"
        out.add(topic)
    return out


def lichtblick_topics() -> set[str]:
    """Every topic a panel of layouts/drift_observer.lichtblick.json reads (a message path's
    topic, a user script's inputs, a diagnostics panel's topic), as the layout names it."""
    import json
    import re

    doc = json.loads((LAYOUTS / "drift_observer.lichtblick.json").read_text())
    out: set[str] = set()
    scripts = set()
    for node in doc["userNodes"].values():
        m = re.search(r"export const inputs = (\[.*?\]);", node["sourceCode"])
        assert m is not None
        out.update(json.loads(m[1]))
        o = re.search(r"export const output = \"(.*?)\";", node["sourceCode"])
        assert o is not None
        scripts.add(o[1])
    for cfg in doc["configById"].values():
        for p in cfg.get("paths", []):
            topic = p["value"].partition(".")[0]
            if topic not in scripts:
                out.add(topic)
        if "topicToRender" in cfg:
            out.add(cfg["topicToRender"])
    return out


def missing_layout_topics(bag_path: Path, expect: set[str] | frozenset[str]) -> dict[str, str]:
    """What the shipped layouts would miss in the bag: each layout topic of ``expect`` the
    bag does not hold verbatim, and each layout topic the bag holds only under another form
    (``nox/model`` for ``/nox/model``), with why. Empty when both layouts find everything."""
    from drift_observer.core.topics import bag_topic

    with open_bag(bag_path) as bag:
        have = set(bag.topics)
    wanted = plotjuggler_topics() | lichtblick_topics()
    assert expect <= wanted, expect - wanted
    why = {t: "not in the bag" for t in expect if t not in have}
    for t in wanted:
        other = bag_topic(t, have)
        if other is not None and other != t:
            why[t] = f"in the bag as {other!r}"
    return why
