"""The viewer layouts (layouts/, docs/viewers.md) name only what the node publishes or
``record`` writes, under the default names, with fields the message types have.

PlotJuggler names a ROS 2 field ``<topic>/<field>`` (arrays ``<field>[i]``) and a
DiagnosticArray value ``/diagnostics/<hardware_id>/<status name>/<key>``; Lichtblick /
Foxglove message paths are ``<topic>.<field>``, and a user script's output topic
(``/studio_script/...``) is made from its ``inputs``. Both are parsed here and every name is
resolved against the package's own tables (core/topics.py, the record defaults, the node's
diagnostic name and keys, the typestore's field definitions).
"""

from __future__ import annotations

import ast
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from drift_observer.core.params import NODE_NAME, Params
from drift_observer.core.topics import DIAGNOSTIC_ARRAY, DIAGNOSTICS_TOPIC, TOPICS
from drift_observer.io.bags import typestore

REPO = Path(__file__).resolve().parent.parent
LAYOUTS = REPO / "layouts"
FQN = f"/{NODE_NAME}"
#: What the node publishes and ``record`` writes by default (fully qualified, default names).
PUBLISHED = {f"/{t.name}": t.type for t in TOPICS if t.name not in ("nox/truth",
                                                                      "nox/true_drift")}
PUBLISHED[DIAGNOSTICS_TOPIC] = DIAGNOSTIC_ARRAY
GRID = (len(Params().drift_map_speed_breakpoints) * len(Params().drift_map_fuel_breakpoints))


def _diagnostic_keys() -> set[str]:
    """The keys the node's status carries (ROS-free: the node's own health report, with the
    map, plus the keys node.py adds)."""
    import pytest

    pytest.importorskip("drift_observer.ros.live")
    from drift_observer.ros.live import LiveObserver

    live = LiveObserver(Params.create(**{"drift_map.enabled": True}), initial_drift=0.0,
                        sim_time=False)
    keys = set(live.health(1_000_000_000, 0).values)
    return keys | {"level", "message", "state_file", "checkpoints_written",
                   "nodes_with_this_name"}


def _field_ok(msgtype: str, path: str) -> bool:
    """``path`` (``data``, ``data[3]``, ``layout.dim``) names a field of ``msgtype``."""
    fields = typestore().fielddefs[msgtype][1]
    name = re.sub(r"\[\d+\]$", "", path.split(".")[0])
    return any(f[0] == name for f in fields)


def _index(path: str) -> int | None:
    m = re.search(r"\[(\d+)\]$", path)
    return int(m.group(1)) if m else None


def _resolve_pj(name: str) -> tuple[str, str]:
    """A PlotJuggler series name as (topic, field path): the longest published topic that
    prefixes it."""
    for topic in sorted(PUBLISHED, key=len, reverse=True):
        if name.startswith(topic + "/"):
            return topic, name[len(topic) + 1:]
    raise AssertionError(f"{name}: no published topic")


def test_plotjuggler_layout_names_published_topics_only() -> None:
    root = ET.parse(LAYOUTS / "drift_observer.plotjuggler.xml").getroot()
    assert root.tag == "root" and root.find("tabbed_widget") is not None
    snippets = {s.get("name"): s for s in root.iter("snippet")}
    curves = [c.get("name") or "" for c in root.iter("curve")]
    assert curves and all(curves)
    keys = _diagnostic_keys()
    topics: set[str] = set()
    for name in curves:
        if name in snippets:  # a custom math series: its sources are checked below
            continue
        topic, field = _resolve_pj(name)
        topics.add(topic)
        if topic == DIAGNOSTICS_TOPIC:
            hw_name_key = field.split("/")
            # /diagnostics/<hardware_id>/<name>/<key>, hardware_id and name begin with "/".
            assert field.startswith(f"{FQN}/{FQN}: NOx drift observer/"), field
            assert hw_name_key[-1] in keys, hw_name_key[-1]
            continue
        assert _field_ok(PUBLISHED[topic], field), name
        i = _index(field)
        assert i is None or 0 <= i < GRID, name
    for name, s in snippets.items():
        assert name in curves, f"snippet {name} is not plotted"
        assert s.get("language") == "lua"
        sources = [s.findtext("linked_source") or ""] + [
            v.text or "" for v in (s.find("additional_sources") or [])]
        for src in sources:
            topic, field = _resolve_pj(src)
            topics.add(topic)
            assert _field_ok(PUBLISHED[topic], field), src
        # The band: drift +- 2 * drift_std, v1 being the std (PlotJuggler's calc(time,
        # value, v1)).
        assert sources == ["/nox/drift/data", "/nox/drift_std/data"]
        assert re.fullmatch(r"return value [+-] 2 \* v1", s.findtext("function") or "")
    fns = sorted(s.findtext("function") or "" for s in snippets.values())
    assert fns == ["return value + 2 * v1", "return value - 2 * v1"]
    # Everything the issue asks for is on the layout.
    assert {"/nox/model", "/nox/sensor", "/nox/estimate", "/nox/estimate_map", "/nox/drift",
            "/nox/drift_std", "/nox/drift_map", DIAGNOSTICS_TOPIC} <= topics
    model_plot = [p for p in root.iter("plot")
                  if any(c.get("name") == "/nox/model/data" for c in p.iter("curve"))]
    (plot,) = model_plot  # model, sensor, estimate and map estimate on one plot
    assert {c.get("name") for c in plot.iter("curve")} >= {
        "/nox/model/data", "/nox/sensor/data", "/nox/estimate/data", "/nox/estimate_map/data"}
    map_curves = [c for c in curves if c.startswith("/nox/drift_map/")]
    assert sorted(_index(c) for c in map_curves) == list(range(GRID))  # every map node


def _lichtblick_paths(cfg: dict[str, Any]) -> list[str]:
    return [p["value"] for p in cfg.get("paths", [])]


def test_lichtblick_layout_names_published_topics_only() -> None:
    doc = json.loads((LAYOUTS / "drift_observer.lichtblick.json").read_text())
    assert set(doc) >= {"configById", "layout", "userNodes", "globalVariables"}
    panels = doc["configById"]
    # Every panel id in the mosaic tree has a config, and every config is in the tree.
    ids: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, str):
            ids.append(node)
        else:
            assert node["direction"] in ("row", "column")
            walk(node["first"])
            walk(node["second"])
    walk(doc["layout"])
    assert sorted(ids) == sorted(panels)
    assert {i.split("!")[0] for i in ids} == {"Plot", "DiagnosticSummary",
                                              "DiagnosticStatusPanel"}
    # User scripts: inputs published, output under /studio_script/.
    scripts: dict[str, list[str]] = {}
    for node in doc["userNodes"].values():
        src = node["sourceCode"]
        inputs = ast.literal_eval(re.search(r"export const inputs = (\[.*?\]);", src)[1])  # type: ignore[index]
        output = ast.literal_eval(re.search(r"export const output = (\".*?\");", src)[1])  # type: ignore[index]
        assert output.startswith("/studio_script/")
        assert set(inputs) <= set(PUBLISHED), inputs
        scripts[output] = inputs
        assert "value + 2 * std" in src and "value - 2 * std" in src
    topics: set[str] = set()
    for pid, cfg in panels.items():
        for path in _lichtblick_paths(cfg):
            topic, _, field = path.partition(".")
            if topic in scripts:
                assert field in ("upper", "lower", "drift", "std"), path
                topics.update(scripts[topic])
                continue
            assert topic in PUBLISHED, path
            assert _field_ok(PUBLISHED[topic], field), path
            topics.add(topic)
        if "topicToRender" in cfg:
            assert cfg["topicToRender"] == DIAGNOSTICS_TOPIC
            topics.add(DIAGNOSTICS_TOPIC)
        if pid.startswith("DiagnosticStatusPanel"):
            assert cfg["selectedHardwareId"] == FQN
            assert cfg["selectedName"] == f"{FQN}: NOx drift observer"
    assert {"/nox/model", "/nox/sensor", "/nox/estimate", "/nox/estimate_map", "/nox/drift",
            "/nox/drift_std", "/nox/drift_map", DIAGNOSTICS_TOPIC} <= topics
    nox = [c for c in panels.values() if "/nox/model.data" in _lichtblick_paths(c)]
    (plot,) = nox
    assert set(_lichtblick_paths(plot)) == {"/nox/model.data", "/nox/sensor.data",
                                            "/nox/estimate.data", "/nox/estimate_map.data"}
    (band,) = [c for c in panels.values() if "/nox/drift.data" in _lichtblick_paths(c)]
    assert {"/studio_script/drift_band.upper", "/studio_script/drift_band.lower"} <= set(
        _lichtblick_paths(band))
    (drift_map,) = [c for c in panels.values() if "/nox/drift_map.data" in
                    _lichtblick_paths(c)]
    assert drift_map["xAxisVal"] == "index"  # the latest map, node by node


def test_layouts_are_installed_with_the_package() -> None:
    """setup.py's data_files put layouts/ under share/drift_observer/layouts (colcon and a
    pip prefix install alike)."""
    tree = ast.parse((REPO / "setup.py").read_text())
    text = ast.unparse(tree).replace("'", "\"")
    assert 'f"share/{PACKAGE}/layouts"' in text
    assert 'glob("layouts/*.xml")' in text and 'glob("layouts/*.json")' in text
    assert sorted(p.name for p in LAYOUTS.iterdir()) == [
        "drift_observer.lichtblick.json", "drift_observer.plotjuggler.xml"]
