"""The viewer layouts (layouts/, docs/viewers.md) name only what the node publishes or
``record`` writes, under the default names, with fields the message types have.

PlotJuggler names a ROS 2 field ``<topic>/<field>`` (arrays ``<field>[i]``) and a
DiagnosticArray value ``/diagnostics/<hardware_id>/<status name>/<key>``; Lichtblick /
Foxglove message paths are ``<topic>.<field>``, and a user script's output topic
(``/studio_script/...``) is made from its ``inputs``. Both are parsed here and every name is
resolved against the package's own tables (core/topics.py, the record defaults, the node's
diagnostic name and keys, the typestore's field definitions).

Checked against Lichtblick's own source (github.com/lichtblick-suite/lichtblick, commit
66adecb99):

* ``packages/suite-base/src/util/layout.ts``: ``PANEL_TITLE_CONFIG_KEY =
  "lichtblickPanelTitle"``, the config key a panel's title is read from
  (``components/PanelToolbar/index.tsx`` and ``panels/Plot/utils/config.ts``'s
  ``PlotConfig`` use it; nothing reads ``title``). Foxglove's key is ``foxglovePanelTitle``
  (the key Lichtblick renamed); the layout carries both.
* ``packages/message-path/src/grammar.ne``: a slice is ``[i]``, ``[a:b]`` or ``[:]`` (all
  items); ``panels/Plot/builders/IndexDatasetsBuilder.ts`` (``xAxisVal: "index"``) plots the
  items of the path that are chart values (``isChartValue``), so the map's array is plotted
  as ``/nox/drift_map.data[:]`` (``.data`` alone is one item, an array, not a value), and it
  takes the series' topic verbatim (``lastMatchingTopic``): the bags name their topics fully
  qualified, as the layouts do.
* ``panels/index.ts`` (panel types ``Plot``, ``DiagnosticSummary``,
  ``DiagnosticStatusPanel``), ``panels/DiagnosticStatus/types.ts`` and
  ``panels/DiagnosticSummary/types.ts`` (their config keys), ``util/constants.ts``
  (``DEFAULT_STUDIO_SCRIPT_PREFIX = "/studio_script/"``).
"""

from __future__ import annotations

import ast
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _topics import (
    MAP_TOPICS,
    NODE_TOPICS,
    lichtblick_topics,
    missing_layout_topics,
    plotjuggler_topics,
    relative_copy,
)

from drift_observer.core.params import NODE_NAME, Params
from drift_observer.core.topics import DIAGNOSTIC_ARRAY, DIAGNOSTICS_TOPIC, TOPICS
from drift_observer.io.bags import open_bag, typestore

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
    name = re.sub(r"\[(\d+|:)\]$", "", path.split(".")[0])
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
    (drift_map,) = [c for c in panels.values() if "/nox/drift_map.data[:]" in
                    _lichtblick_paths(c)]
    assert drift_map["xAxisVal"] == "index"  # the latest map, node by node, every item
    # Titles where the apps read them (util/layout.ts: PANEL_TITLE_CONFIG_KEY), never "title".
    for pid, cfg in panels.items():
        assert "title" not in cfg, pid
        if pid.startswith("Plot"):
            assert cfg["lichtblickPanelTitle"] == cfg["foxglovePanelTitle"] != "", pid


def test_layouts_are_installed_with_the_package() -> None:
    """setup.py's data_files put layouts/ under share/drift_observer/layouts (colcon and a
    pip prefix install alike)."""
    tree = ast.parse((REPO / "setup.py").read_text())
    text = ast.unparse(tree).replace("'", "\"")
    assert 'f"share/{PACKAGE}/layouts"' in text
    assert 'glob("layouts/*.xml")' in text and 'glob("layouts/*.json")' in text
    assert sorted(p.name for p in LAYOUTS.iterdir()) == [
        "drift_observer.lichtblick.json", "drift_observer.plotjuggler.xml"]


# ------------------------------------------------ every bag the package writes, in both viewers

#: What a bag of inputs (a bench, a conversion) carries of the layouts.
INPUTS = frozenset({"/nox/model", "/nox/sensor"})


def _all_series() -> frozenset[str]:
    return frozenset(plotjuggler_topics() | lichtblick_topics())


def test_the_two_layouts_read_the_same_topics_and_the_node_names_them() -> None:
    assert plotjuggler_topics() == lichtblick_topics()
    assert plotjuggler_topics() <= set(PUBLISHED)


@pytest.fixture(scope="module")
def output_kinds(
        tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, frozenset[str]]]:
    """Every kind of bag the package writes offline -> (bag, the layout topics it must hold)."""
    from drift_observer.cli import main
    from drift_observer.tools.synth import SCENARIOS

    d = tmp_path_factory.mktemp("kinds")
    every = _all_series() - NODE_TOPICS
    kinds: dict[str, tuple[Path, frozenset[str]]] = {}
    for sc in SCENARIOS:
        assert main(["synth", str(d / sc), "--scenario", sc, "--duration", "60"]) == 0
        kinds[f"synth --scenario {sc}"] = (d / sc, INPUTS)
    bench = d / "op-map"
    assert main(["replay", str(bench), str(d / "replay")]) == 0
    kinds["replay"] = (d / "replay", every - MAP_TOPICS)
    assert main(["replay", str(bench), str(d / "replay_map"), "--drift-map"]) == 0
    kinds["replay --drift-map"] = (d / "replay_map", every)
    csv = d / "bench.csv"
    csv.write_text("time,nox/model,nox/sensor\ns,ppm,ppm\n0.0,1.0,2.0\n0.1,1.5,2.5\n")
    assert main(["convert", str(csv), str(d / "from_csv")]) == 0
    kinds["convert CSV"] = (d / "from_csv", INPUTS)
    for fmt in ("mf4", "csv"):
        exported = d / f"exported.{fmt}"  # a replay output: every Float64 topic
        assert main(["export", str(d / "replay_map"), str(exported)]) == 0
        assert main(["convert", str(exported), str(d / f"back_{fmt}")]) == 0
        kinds[f"export -> convert ({fmt})"] = (d / f"back_{fmt}", every - {"/nox/drift_map"})
    return kinds


def test_every_output_kind_names_every_layout_series_verbatim(
        output_kinds: dict[str, tuple[Path, frozenset[str]]]) -> None:
    """PlotJuggler and Lichtblick take a channel's topic verbatim: a bag naming ``nox/model``
    leaves ``/nox/model`` empty. Every bag the package writes names its topics fully
    qualified, so both layouts find every series the bag carries."""
    bad = {kind: why for kind, (bag, expect) in output_kinds.items()
           if (why := missing_layout_topics(bag, expect))}
    assert not bad, bad
    with open_bag(output_kinds["replay"][0]) as b:  # the map's series only with the map
        assert not MAP_TOPICS & set(b.topics)
        assert all(t.startswith("/") for t in b.topics), sorted(b.topics)


def test_fleet_outputs_and_synth_fleet_name_every_layout_series_verbatim(
        tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    from _fleet import local_cluster

    from drift_observer.cli import main
    from drift_observer.tools.fleet import FleetOptions, run_fleet

    benches, out = tmp_path / "benches", tmp_path / "out"
    assert main(["synth", str(benches), "--scenario", "soi-steps", "--fleet", "2",
                 "--benches", "1", "--duration", "60"]) == 0
    made = [p for p in benches.rglob("*") if p.is_dir() and (p / "metadata.yaml").exists()]
    made += [p for p in benches.rglob("*.mcap") if p.parent.name != p.stem]
    assert made
    for bag in made:
        assert not missing_layout_topics(bag, INPUTS), bag
    with local_cluster(1) as client:
        res = run_fleet([benches], out, FleetOptions(keep_outputs=True), client=client)
    assert res.exit_code == 0
    runs = sorted((out / "runs").rglob("*.replay"))
    assert len(runs) == len(made)
    for bag in runs:
        assert not missing_layout_topics(bag, _all_series() - NODE_TOPICS - MAP_TOPICS), bag


def test_a_bag_with_the_old_relative_names_replays_and_plots_the_same(tmp_path: Path) -> None:
    """Bags written before every topic was fully qualified (``nox/model``) still work: the
    same replay, bit for bit, and the same plot."""
    pytest.importorskip("matplotlib")
    from drift_observer.cli import main

    new, old = tmp_path / "new", tmp_path / "old"
    new.mkdir()
    old.mkdir()
    assert main(["synth", str(new / "bench"), "--scenario", "op-map", "--duration", "90"]) == 0
    assert "nox/model" in relative_copy(new / "bench", old / "bench")
    with open_bag(old / "bench") as b:
        assert not any(t.startswith("/") for t in b.topics)
    for d in (new, old):
        assert main(["replay", str(d / "bench"), str(d / "out"), "--drift-map"]) == 0
    with open_bag(new / "out") as a, open_bag(old / "out") as b:
        assert set(a.topics) == set(b.topics)  # the old bag's output is qualified too
        for t in a.float64_topics():
            sa, sb = a.series(t), b.series(t)
            assert sa.t_ns.tobytes() == sb.t_ns.tobytes(), t
            assert sa.values.tobytes() == sb.values.tobytes(), t
        ma = a.messages("/nox/drift_map", "std_msgs/msg/Float64MultiArray")
        mb = b.messages("/nox/drift_map", "std_msgs/msg/Float64MultiArray")
        assert ma and [(t, bytes(m.data)) for t, m in ma] == [(t, bytes(m.data)) for t, m in mb]
    # A replay output with the old names (as 0.3 wrote it) plots as the new one does: every
    # line drawn the same (the legend names each bag's own channels, so its text differs).
    import matplotlib.pyplot as plt

    from drift_observer.tools import plot as plot_mod

    (old / "rel").mkdir()
    relative_copy(new / "out", old / "rel" / "out")
    drawn: list[list[tuple[str, np.ndarray]]] = []
    real = plot_mod.build_figure

    def keep(*a: Any, **kw: Any) -> Any:
        fig = real(*a, **kw)
        drawn.append([(str(line.get_label()).split(": ")[0], line.get_xydata())
                      for ax in fig.axes for line in ax.get_lines()])
        return fig

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plot_mod, "build_figure", keep)
        for d, src in ((new, new / "out"), (old, old / "rel" / "out")):
            (d / "p").mkdir()
            assert main(["plot", str(src), str(d / "p" / "plot.png")]) == 0
    plt.close("all")
    assert len(drawn) == 2 and len(drawn[0]) >= 5
    assert [x[0] for x in drawn[0]] == [x[0] for x in drawn[1]]
    for (label, got), (_, ref) in zip(drawn[0], drawn[1], strict=True):
        assert np.array_equal(got, ref, equal_nan=True), label
