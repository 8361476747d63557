"""Every tool that reads a recording reads every format alike (issue 16 items 1-3, 6).

One synthetic op-map bench (model, sensor, speed, fuel, truth and the true drift) as a
rosbag2 directory, a bare ``.mcap``, MDF4, CSV and a German-dialect CSV (';' separator,
decimal comma, its own channel names and the units a German bench writes: ``1/min``,
``mg/Hub``). ``replay``, ``identify``, ``tune``, ``plot`` and ``export`` must give the same
result for each; the independent truth is the tool's own result on the synthetic bag.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift_observer.cli import COMMANDS, build_parser, main
from drift_observer.io.bags import open_bag, read_series

pytest.importorskip("asammdf")

#: German names of the channels (the CSV), and the options naming them.
GERMAN = {"nox/model": "NOx_Modell", "nox/sensor": "NOx_Sonde", "engine/speed": "Drehzahl",
          "engine/fuel_mass": "Kraftstoffmasse", "nox/truth": "NOx_wahr",
          "nox/true_drift": "Drift_wahr"}
GERMAN_UNITS = {"engine/speed": "1/min", "engine/fuel_mass": "mg/Hub"}
GERMAN_OPTIONS = ["--model", "NOx_Modell", "--sensor", "NOx_Sonde", "--speed", "Drehzahl",
                  "--fuel", "Kraftstoff.*", "--truth", "NOx_wahr", "--true-drift",
                  "Drift_wahr"]
FORMATS = ("bag", "mcap", "mf4", "csv", "csv_de")


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _german(src: Path, dst: Path) -> None:
    """The exported CSV as a German bench writes it: ';', decimal comma, German names."""
    out: list[str] = []
    topics: list[str] = []
    for line in src.read_text().splitlines():
        if line.startswith("#"):
            out.append(line)
            continue
        cells = line.split(",")
        if not topics:  # the header
            topics = cells
            cells = ["Zeit"] + [GERMAN[c.removeprefix("/")] for c in cells[1:]]
        elif cells[0] == "s":  # the units row
            cells = ["s"] + [GERMAN_UNITS.get(t.removeprefix("/"), u)
                           for t, u in zip(topics[1:], cells[1:])]
        else:
            cells = [c.replace(".", ",") for c in cells]
        out.append(";".join(cells))
    dst.write_text("\n".join(out) + "\n", encoding="utf-8")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, list[str]]]:
    """format -> (IN, the channel options it needs)."""
    d = tmp_path_factory.mktemp("formats")
    bag = d / "bench"
    assert main(["synth", str(bag), "--scenario", "op-map", "--duration", "150",
                 "--seed", "5"]) == 0
    assert main(["export", str(bag), str(d / "bench.mf4")]) == 0
    assert main(["export", str(bag), str(d / "bench.csv")]) == 0
    assert main(["convert", str(d / "bench.csv"), str(d / "bench.mcap")]) == 0
    _german(d / "bench.csv", d / "bench_de.csv")
    return {"bag": (bag, []), "mcap": (d / "bench.mcap", []), "mf4": (d / "bench.mf4", []),
            "csv": (d / "bench.csv", []), "csv_de": (d / "bench_de.csv", GERMAN_OPTIONS)}


def test_the_german_csv_is_german(recordings: dict[str, tuple[Path, list[str]]]) -> None:
    text = recordings["csv_de"][0].read_text()
    assert "Zeit;NOx_Modell;NOx_Sonde;Drehzahl" in text
    assert re.search(r"\n\d+,\d+;", text)  # decimal comma, ';' separator
    assert "1/min" in text and "mg/Hub" in text


def _json(out: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(out)
    return doc


def _without(doc: dict[str, Any], *keys: str) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k not in keys}


def test_replay_same_for_every_format(recordings: dict[str, tuple[Path, list[str]]],
                                      tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    results: dict[str, dict[str, Any]] = {}
    estimates: dict[str, np.ndarray] = {}
    for fmt in FORMATS:
        src, opts = recordings[fmt]
        out = tmp_path / f"out_{fmt}"
        rc, text, err = _run(capsys, "replay", str(src), str(out), "--drift-map", "--json",
                             *opts)
        assert rc == 0, err
        doc = _json(text)
        assert doc["input"] == str(src)
        results[fmt] = _without(doc, "input", "output", "elapsed_s")
        # The true map is the synthetic bag's scenario record (custom_data), which MDF/CSV
        # files do not carry: the learned map's error against it exists for the bag only.
        err_map = results[fmt]["drift_map"].pop("error_vs_true_map")
        assert (err_map is not None) == (fmt == "bag"), fmt
        estimates[fmt] = read_series(out, "nox/estimate_map").values
        if fmt == "csv_de":  # German units are rpm and mg/stroke: a note each, no warning
            assert "warning" not in err
            assert "drift-observer replay: note: --speed channel 'Drehzahl' (engine/speed): "\
                   "unit '1/min' taken as rpm" in err
            assert "unit 'mg/Hub' taken as mg/stroke" in err
    ref = results["bag"]
    assert ref["metrics"] is not None and ref["drift_std_coverage"]["n"] > 1000  # true drift
    assert ref["drift_map"]["learned_nodes"] > 0
    for fmt in FORMATS[1:]:
        assert results[fmt] == ref, fmt
        np.testing.assert_array_equal(estimates[fmt], estimates["bag"])


def test_identify_same_for_every_format(recordings: dict[str, tuple[Path, list[str]]],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    results = {}
    for fmt in FORMATS:
        src, opts = recordings[fmt]
        # the failure: "identify ... --sensor" was an "ambiguous option"
        rc, text, err = _run(capsys, "identify", str(src), "--json", *opts)
        assert rc == 0, err
        results[fmt] = _without(_json(text), "input")
    # a fit of the sensor (a = 0.9, tau = 0.75 s) on a short op-map bench, not noise
    assert 0.85 < results["bag"]["a"] < 0.95 and 0.5 < results["bag"]["tau"] < 1.0
    for fmt in FORMATS[1:]:
        assert results[fmt] == results["bag"], fmt


def test_tune_same_for_every_format(recordings: dict[str, tuple[Path, list[str]]],
                                    tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    results = {}
    for fmt in FORMATS:
        src, opts = recordings[fmt]
        out = tmp_path / f"{fmt}.yaml"
        rc, text, err = _run(capsys, "tune", str(src), "--a", "0.9", "--tau", "0.75",
                             "--range", "-3", "2", "--json", "--out", str(out), *opts)
        assert rc == 0, err
        doc = _json(text)
        results[fmt] = _without(doc, "input", "params_file")
        assert out.read_text().startswith("/**:\n")
    assert results["bag"]["truth_optimal"] is not None  # the truth channel came through
    for fmt in FORMATS[1:]:
        assert results[fmt] == results["bag"], fmt


def test_plot_same_for_every_format(recordings: dict[str, tuple[Path, list[str]]],
                                    tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Every line drawn is the same for every format (the legend names each recording's own
    channels, so the pixels of the legend differ: issue 26 item 13)."""
    mpimg = pytest.importorskip("matplotlib.image")
    import matplotlib.pyplot as plt

    from drift_observer.tools import plot as plot_mod

    images, drawn, figs = {}, {}, []
    real = plot_mod.build_figure

    def keep(*a: Any, **kw: Any) -> Any:
        figs.append(real(*a, **kw))
        return figs[-1]

    monkeypatch.setattr(plot_mod, "build_figure", keep)
    monkeypatch.setattr(plt, "close", lambda fig: None)
    for fmt in FORMATS:
        src, opts = recordings[fmt]
        png = tmp_path / f"{fmt}.png"
        rc, _, err = _run(capsys, "plot", str(src), str(png), "--title", "bench", *opts)
        assert rc == 0, err
        images[fmt] = mpimg.imread(png)
        drawn[fmt] = [(str(line.get_label()).split(": ")[0], line.get_xydata())
                      for ax in figs[-1].axes for line in ax.get_lines()]
    monkeypatch.undo()
    plt.close("all")
    assert images["bag"].std() > 0.01  # a figure, not a blank
    for fmt in FORMATS[1:]:
        assert images[fmt].shape == images["bag"].shape, fmt
        assert [x[0] for x in drawn[fmt]] == [x[0] for x in drawn["bag"]], fmt
        for (label, got), (_, ref) in zip(drawn[fmt], drawn["bag"], strict=True):
            np.testing.assert_array_equal(got, ref, err_msg=f"{fmt}: {label}")


def test_export_same_for_every_format(recordings: dict[str, tuple[Path, list[str]]],
                                      tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    bodies = {}
    for fmt in FORMATS:
        src, opts = recordings[fmt]
        out = tmp_path / f"{fmt}.csv"
        rc, _, err = _run(capsys, "export", str(src), str(out), *opts)
        assert rc == 0, err
        lines = out.read_text().splitlines()
        assert lines[0].startswith("# drift_observer export of bag")  # names its input
        bodies[fmt] = lines[1:]
    assert bodies["bag"][1].split(",") == ["time", "/nox/model", "/nox/sensor", "/engine/speed",
                                           "/engine/fuel_mass", "/nox/truth", "/nox/true_drift"]
    for fmt in FORMATS[1:]:
        units = bodies[fmt][2]
        if fmt == "csv_de":  # the recording's own units are kept, as convert keeps them
            assert units == "s,ppm,ppm,1/min,mg/Hub,ppm,ppm"
            assert bodies[fmt][3:] == bodies["bag"][3:]
        else:
            assert bodies[fmt] == bodies["bag"], fmt


# ------------------------------------------------------------- the export -> convert round trip


def test_export_convert_round_trip_carries_every_float64_topic(
        recordings: dict[str, tuple[Path, list[str]]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = recordings["bag"]
    replayed = tmp_path / "replayed"
    assert main(["replay", str(bag), str(replayed), "--drift-map"]) == 0
    with open_bag(replayed) as b:
        float64 = sorted(t for t in b.float64_topics() if b.topics[t].count)
        want = {t: b.series(t) for t in float64}
        other = sorted(set(b.topics) - set(b.float64_topics()))
    assert {"/nox/estimate", "/nox/drift", "/nox/estimate_aligned", "/nox/drift_std",
            "/nox/estimate_map"} <= set(float64)
    assert other == ["/nox/drift_map"]
    for fmt in ("mf4", "csv"):
        exported = tmp_path / f"replayed.{fmt}"
        rc, text, _ = _run(capsys, "export", str(replayed), str(exported))
        assert rc == 0
        # What export leaves out is said, with why.
        assert ("not exported: /nox/drift_map (std_msgs/msg/Float64MultiArray, not "
                "std_msgs/msg/Float64)") in text
        back = tmp_path / f"back_{fmt}"
        rc, text, err = _run(capsys, "convert", str(exported), str(back), "--json")
        assert rc == 0, err
        assert _json(text)["skipped_channels"] == 0
        with open_bag(back) as b:
            assert sorted(b.float64_topics()) == float64
            for t in float64:
                got = b.series(t)
                np.testing.assert_array_equal(got.t_ns, want[t].t_ns, err_msg=t)
                np.testing.assert_array_equal(got.values, want[t].values, err_msg=t)


def test_convert_says_which_channels_it_left_out(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "rec.csv"
    csv.write_text("time,nox/model,nox/sensor,NOx_other,lambda,nox/estimate\n"
                   "s,ppm,ppm,ppm,-,ppm\n0.0,1.0,2.0,3.0,1.0,5.0\n0.1,1.5,2.5,3.5,1.0,5.5\n")
    rc, text, err = _run(capsys, "convert", str(csv), str(tmp_path / "b"), "--json",
                         "--model", "NOx_other")
    assert rc == 0, err
    doc = _json(text)
    # nox/model is fed by --model: the channel named nox/model is not converted, and said so
    assert "channel 'nox/model@2' not converted: its topic nox/model is fed by a channel " \
           "option" in err
    assert set(doc["topics"]) == {"/nox/model", "/nox/sensor", "/nox/estimate"}
    assert doc["topics"]["/nox/model"]["channel"] == "NOx_other"
    assert doc["skipped_channels"] == 2  # nox/model (the channel) and lambda
    np.testing.assert_array_equal(read_series(tmp_path / "b", "nox/estimate").values,
                                  [5.0, 5.5])


# ------------------------------------------------------------------------------------ units


@pytest.mark.parametrize(("speed_unit", "fuel_unit", "notes", "warnings"), [
    ("rpm", "mg/stroke", [], []),
    ("U/min", "mg/str", ["unit 'U/min' taken as rpm", "unit 'mg/str' taken as mg/stroke"], []),
    ("min^-1", "mg/cyc", ["unit 'min^-1' taken as rpm", "unit 'mg/cyc' taken as mg/stroke"],
     []),
    ("1/min", "mg/ASP", ["unit '1/min' taken as rpm", "unit 'mg/ASP' taken as mg/stroke"],
     []),
    ("rad/s", "kg/h", [], ["--speed channel 'n' (engine/speed) has unit 'rad/s', not rpm",
                           "--fuel channel 'mf' (engine/fuel_mass) has unit 'kg/h', not "
                           "mg/stroke"]),
    ("", "mm3/Hub", [], ["--speed channel 'n' (engine/speed) has no unit, not rpm",
                         "--fuel channel 'mf' (engine/fuel_mass) has unit 'mm3/Hub', not "
                         "mg/stroke"]),
])
def test_speed_and_fuel_units(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              speed_unit: str, fuel_unit: str, notes: list[str],
                              warnings: list[str]) -> None:
    csv = tmp_path / "rec.csv"
    su = f" [{speed_unit}]" if speed_unit else ""
    csv.write_text("# start: 2024-03-01T12:00:00Z\n"
                   f"time [s],m [ppm],y [ppm],n{su},mf [{fuel_unit}]\n"
                   "0.0,1,2,1500,20\n0.1,1,2,1500,20\n")
    rc, text, err = _run(capsys, "convert", str(csv), str(tmp_path / "b"), "--json",
                         "--model", "m", "--sensor", "y", "--speed", "n", "--fuel", "mf")
    assert rc == 0, err
    doc = _json(text)
    assert len(doc["warnings"]) == len(warnings)
    for w in warnings:
        assert any(x.startswith(w) and "copied as they are" in x for x in doc["warnings"]), w
        assert f"drift-observer convert: warning: {w}" in err
    got_notes = [n for n in doc["notices"] if "taken as" in n]
    assert len(got_notes) == len(notes)
    for n in notes:
        assert any(n in x for x in got_notes), n
        assert "drift-observer convert: note:" in err
    # values are never rescaled
    np.testing.assert_array_equal(read_series(tmp_path / "b", "engine/speed").values,
                                  [1500.0, 1500.0])


def test_unit_spellings() -> None:
    from drift_observer.core.unit_names import unit_status

    assert unit_status("engine/speed", " [ U/min ] ") == (
        True, "unit ' [ U/min ] ' taken as rpm (Umdrehungen pro Minute (rpm))")
    assert unit_status("/bench/engine/fuel_mass", "MG/HUB")[0] is True
    assert unit_status("nox/model", "ppm") == (True, None)
    assert unit_status("nox/model", "mg/m3") == (False, "has unit 'mg/m3', not ppm")
    assert unit_status("some/topic", "V") == (True, None)  # no unit expected


# ------------------------------------------------------------------ one vocabulary of options

READERS = ("replay", "identify", "tune", "plot", "export")
CHANNEL_OPTIONS = ("--model", "--sensor", "--speed", "--fuel", "--truth", "--true-drift")
CSV_OPTIONS = ("--delimiter", "--decimal", "--time-column", "--encoding", "--start")


def _actions(command: str) -> dict[str, argparse.Action]:
    _, parser = build_parser(command)
    return {o: a for a in parser._actions for o in a.option_strings}


@pytest.mark.parametrize("command", [*READERS, "convert"])
def test_channel_options_mean_the_same_everywhere(command: str) -> None:
    ref = _actions("convert")
    acts = _actions(command)
    for opt in (*CHANNEL_OPTIONS, *CSV_OPTIONS):
        assert opt in acts, (command, opt)
        assert (acts[opt].dest, acts[opt].help) == (ref[opt].dest, ref[opt].help), opt


def _positionals(command: str) -> list[str]:
    _, parser = build_parser(command)
    out = []
    for a in parser._actions:
        value = str(next(iter(a.choices))) if a.choices else "x"
        if a.option_strings:
            if a.required:  # a required option (synth --scenario)
                out += [a.option_strings[0], value]
        elif a.nargs not in ("?", "*"):
            out.append(value)
    return out


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "node"])
def test_no_command_takes_an_abbreviated_option(command: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Every proper prefix of every long option that is not an option itself is refused as
    an unrecognized argument (not taken as the option it abbreviates)."""
    options = set(_actions(command))
    longs = sorted(o for o in options if o.startswith("--") and o != "--help")
    assert longs or command == "demo"
    tried = 0
    for opt in longs:
        for cut in range(3, len(opt)):
            prefix = opt[:cut]
            if prefix in options:
                continue
            try:  # argparse exits 2; play (which passes --ros-args on) refuses with exit 1
                rc = main([command, *_positionals(command), prefix, "1"])
            except SystemExit as exc:
                rc = int(exc.code or 0)
            assert rc in (1, 2), (command, prefix)
            assert f"unrecognized arguments: {prefix}" in capsys.readouterr().err
            tried += 1
            break  # the shortest one is enough per option
    assert tried >= len(longs) - 1  # (an option whose every prefix is an option is rare)


def test_model_is_never_model_topic(recordings: dict[str, tuple[Path, list[str]]],
                                    tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--model`` with a bag is refused (it names a recording's channel), not taken as
    ``--model-topic``; a topic option with a recording is refused too."""
    bag, _ = recordings["bag"]
    for command in READERS:
        out = [str(tmp_path / f"{command}.png")] if command == "plot" else (
            [str(tmp_path / f"{command}.csv")] if command == "export" else (
                [str(tmp_path / command)] if command == "replay" else []))
        rc, _, err = _run(capsys, command, str(bag), *out, "--model", "nox/model")
        assert rc == 2, (command, err)
        assert err.strip().splitlines() == [
            f"drift-observer {command}: error: --model: for an MDF/CSV recording; {bag} is a "
            "bag (name its topics with --model-topic, --sensor-topic, --truth-topic)"
            + ("; the time window is --from/--to" if command == "plot" else "")]
        assert not any(Path(p).exists() for p in out)
    csv, _ = recordings["csv"]
    rc, _, err = _run(capsys, "identify", str(csv), "--sensor-topic", "/bench/nox/sensor")
    assert rc == 2
    assert ("--sensor-topic names a topic of a bag; " + str(csv) + " is an MDF/CSV recording: "
            "name its channel with --sensor") in err
    rc, _, err = _run(capsys, "replay", str(csv), str(tmp_path / "r"), "--drift-map",
                      "--fuel-topic", "/bench/engine/fuel_mass")
    assert rc == 2 and "name its channel with --fuel" in err
    assert not (tmp_path / "r").exists()


def test_bad_channel_options_on_every_reader(recordings: dict[str, tuple[Path, list[str]]],
                                             tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Hostile: a channel that does not exist (--true-drift too), a bad CSV option, with
    every reader: one line naming the option and the file, nothing written, IN untouched."""
    src, opts = recordings["csv_de"]
    before = src.read_bytes()
    cases = [
        (["--true-drift", "Drift_falsch"], "--true-drift 'Drift_falsch': no such channel in "
         f"{src}"),
        (["--decimal", ";"], "argument --decimal: invalid choice"),
        (["--start", "yesterday"], "--start 'yesterday': not an ISO 8601 time"),
    ]
    for command in READERS:
        for extra, msg in cases:
            out = {"plot": ["o.png"], "export": ["o.csv"], "replay": ["o"]}.get(command, [])
            outs = [str(tmp_path / o) for o in out]
            argv = [command, str(src), *outs, *opts, *extra]
            try:
                rc, _, err = _run(capsys, *argv)
            except SystemExit as exc:  # argparse: usage error
                rc, err = int(exc.code or 0), capsys.readouterr().err
            assert rc in (1, 2), (command, extra)
            lines = err.strip().splitlines()
            assert msg in lines[-1], (command, extra, err)
            assert "Traceback" not in err
            assert not any(Path(o).exists() for o in outs)
    assert src.read_bytes() == before


# ----------------------------------------------------------------------------- the registry


def test_the_registry_names_every_format(tmp_path: Path) -> None:
    """io/formats.py is the one owner of which reader opens which path: its names are fleet's
    ``format`` column, and fleet finds exactly the files it claims."""
    from drift_observer.io import formats
    from drift_observer.tools.fleet import discover

    bag = tmp_path / "bench"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("{}\n")
    names = {"bench": "rosbag2", "x.mcap": "mcap", "a.mf4": "MDF4", "b.MDF": "MDF",
             "c.dat": "MDF", "d.csv": "CSV", "e.tsv": "CSV", "f.TXT": "CSV"}
    for name in names:
        if name != "bench":
            (tmp_path / name).write_bytes(b"")
    (tmp_path / "notes.md").write_text("not a recording")
    assert {n: formats.format_of(tmp_path / n) for n in names} == names
    assert formats.find_format(tmp_path / "notes.md") is None
    with pytest.raises(formats.UnknownFormatError, match=r"notes\.md: not a known input format"):
        formats.format_of(tmp_path / "notes.md")
    _, items = discover([tmp_path])
    assert {i.name: i.format for i in items} == names
    assert [n for n in names if formats.is_recording_path(tmp_path / n)] == [
        "a.mf4", "b.MDF", "c.dat", "d.csv", "e.tsv", "f.TXT"]
    # A directory is a bag whatever its name; judged by the name alone it is the name's.
    (tmp_path / "odd.csv").mkdir()
    assert formats.format_of(tmp_path / "odd.csv") == "rosbag2"
    assert formats.format_of(tmp_path / "odd.csv", is_dir=False) == "CSV"


def test_a_registered_format_is_read_by_every_tool(
        recordings: dict[str, tuple[Path, list[str]]], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Adding a format is one registry entry: convert and the tools (tools/inputs.py) then
    read it, so neither dispatches on its own."""
    from drift_observer.io import formats
    from drift_observer.io.csv_table import open_csv

    monkeypatch.setattr(formats, "FORMATS", list(formats.FORMATS))
    src = tmp_path / "bench.bench"
    src.write_bytes(recordings["csv"][0].read_bytes())
    assert not formats.is_recording_path(src)
    formats.register(formats.InputFormat("bench table", "recording", suffixes=(".bench",),
                                         opener=lambda p, csv: open_csv(p, csv)))
    with pytest.raises(ValueError, match="registered already"):
        formats.register(formats.InputFormat("CSV", "recording", opener=open_csv))
    assert formats.format_of(src) == "bench table"
    rc, out, _ = _run(capsys, "convert", str(src), str(tmp_path / "b.mcap"), "--json")
    assert rc == 0 and _json(out)["format"] == "CSV"
    want = read_series(tmp_path / "b.mcap", "nox/model")
    rc, _, err = _run(capsys, "replay", str(src), str(tmp_path / "r"))
    assert rc == 0, err
    got = read_series(tmp_path / "r", "nox/model")
    assert np.array_equal(got.t_ns, want.t_ns) and np.array_equal(got.values, want.values)
