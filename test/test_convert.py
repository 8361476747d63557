"""``drift-observer convert`` and ``export``: recordings to bags and back, exactly; replay of a
recording; bad input as one line that leaves nothing behind.

Round trips compare log times with ``==`` on int64 ns (MDF4 stores float64 s relative to the
header's ns start, CSV 9 decimals: both are exact to the ns for recordings shorter than
weeks) and values with ``==`` (float64 in MDF; shortest round-trip text in CSV), NaN
positions included.
"""

from __future__ import annotations

import itertools
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from _recordings import START_NS, write_bench_mdf
from asammdf import MDF, Signal
from mcap_ros2.reader import read_ros2_messages

from drift_observer.cli import main
from drift_observer.core.params import Params
from drift_observer.io.bags import open_bag, read_custom_data, read_series
from drift_observer.io.mdf import MdfRecording, open_mdf
from drift_observer.tools.convert import (
    SOURCE_KEY,
    UNITS_KEY,
    RecordingOptions,
    bag_input,
    convert_recording,
    open_recording_as_bag,
)
from drift_observer.tools.export import export_bag
from drift_observer.tools.replay import replay_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

INPUTS = ("nox/model", "nox/sensor", "engine/speed", "engine/fuel_mass", "nox/truth")


@pytest.fixture(scope="module")
def synth_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic bench bag: jittered ns log times, NaN sensor warm-up, every input topic."""
    path = tmp_path_factory.mktemp("synth") / "syn"
    write_scenario_bag(path, Scenario(scenario="soi-steps", duration=40.0, seed=4, warmup=3.0))
    return path


@pytest.fixture(scope="module")
def bench_mf4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bench") / "run.mf4"
    write_bench_mdf(path, compression=2)
    return path


def _one_error_line(err: str, command: str = "convert") -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"drift-observer {command}: error: "), err
    return lines[0]


def _same_series(a: Path, b: Path, topic: str) -> None:
    sa, sb = read_series(a, topic), read_series(b, topic)
    np.testing.assert_array_equal(sa.t_ns, sb.t_ns)
    np.testing.assert_array_equal(sa.values, sb.values)  # NaN where NaN


# ----------------------------------------------------------------------------- convert


def test_convert_mdf(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "run.mf4"
    groups = write_bench_mdf(src, compression=2)
    out = tmp_path / "bag"
    rc = main(["convert", str(src), str(out), "--model", "NOx_mod", "--sensor", "NOx_sens@1",
               "--speed", "n_e.*", "--fuel", "m_fuel"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    # NOx channels in ppm: no warning; speed in 1/min and fuel in mg/hub are rpm and
    # mg/stroke, accepted with one note each saying so
    assert cap.err.splitlines() == [
        "drift-observer convert: note: --speed channel 'n_eng' (engine/speed): unit '1/min' "
        "taken as rpm (revolutions per minute)",
        "drift-observer convert: note: --fuel channel 'm_fuel' (engine/fuel_mass): unit "
        "'mg/hub' taken as mg/stroke (mg per Hub (stroke))"]
    assert "/nox/sensor       <- 'NOx_sens' [ppm] 200 samples (22 invalid)" in cap.out
    fast, slow, engine = groups["fast"], groups["slow"], groups["engine"]
    for topic, ch in (("nox/model", fast[0]), ("nox/sensor", slow[0]),
                      ("engine/speed", engine[0]), ("engine/fuel_mass", engine[1])):
        s = read_series(out, topic)
        # each channel on its own time base, absolute: the header's start + its time stamps
        np.testing.assert_array_equal(s.t_ns, START_NS + np.rint(ch.t * 1e9).astype(np.int64))
        np.testing.assert_array_equal(s.values, ch.values)
    sens = read_series(out, "nox/sensor").values
    assert np.isnan(sens[:20]).all() and not np.any(sens == 0)  # invalid -> NaN, never 0
    custom = read_custom_data(out)
    assert json.loads(custom[UNITS_KEY]) == {"/nox/model": "ppm", "/nox/sensor": "ppm",
                                             "/engine/speed": "1/min",
                                             "/engine/fuel_mass": "mg/hub"}
    source = json.loads(custom[SOURCE_KEY])
    assert source["channels"]["/nox/sensor"] == "NOx_sens@1"
    assert source["format"] == "MDF 4.10"
    assert source["start"] == "2023-11-14T22:13:20.123456789Z"
    with open_bag(out) as bag:
        assert sorted(bag.topics) == sorted(["/nox/model", "/nox/sensor", "/engine/speed",
                                             "/engine/fuel_mass"])  # fully qualified
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "run.mf4"]


def test_convert_to_bare_mcap_and_json(
    tmp_path: Path, bench_mf4: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.mcap"
    rc = main(["convert", str(bench_mf4), str(out), "--model", "NOx_mod", "--sensor",
               "NOx_sens@2", "--json"])
    cap = capsys.readouterr()
    assert rc == 0 and out.is_file()
    doc = json.loads(cap.out)
    assert doc["topics"]["/nox/sensor"]["channel"] == "NOx_sens"
    assert doc["topics"]["/nox/sensor"]["samples"] == 400  # the 20 Hz group's NOx_sens
    assert doc["start_ns"] == START_NS
    assert read_series(out, "nox/model").t_ns.size == 2000


def test_non_ppm_nox_channel_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "mg.mf4"
    mdf = MDF(version="4.10")
    t = np.arange(0, 5, 0.1)
    mdf.append([Signal(t * 2, t, name="NOx_mod", unit="mg/m3"),
                Signal(t * 3, t, name="NOx_sens")])
    mdf.save(src, overwrite=True)
    mdf.close()
    rc = main(["convert", str(src), str(tmp_path / "b"), "--model", "NOx_m.*", "--sensor",
               "NOx_sens"])
    cap = capsys.readouterr()
    assert rc == 0
    warn = cap.err.strip().splitlines()
    assert len(warn) == 2
    assert warn[0].startswith("drift-observer convert: warning: --model channel 'NOx_mod' "
                              "(nox/model) has unit 'mg/m3', not ppm")
    assert "--sensor channel 'NOx_sens' (nox/sensor) has no unit, not ppm" in warn[1]
    np.testing.assert_array_equal(read_series(tmp_path / "b", "nox/model").values, t * 2)


def test_convert_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "run.csv"
    src.write_text("# INCA export\nTime [s];NOx_mod;NOx_sens\n;ppm;ppm\n0,0;100;\n"
                   "0,05;101;n.a.\n0,1;102;99,5\n")
    out = tmp_path / "bag"
    rc = main(["convert", str(src), str(out), "--model", "NOx_mod", "--sensor", "NOx_sens",
               "--start", "2024-03-01T12:00:00+01:00"])
    cap = capsys.readouterr()
    assert rc == 0 and cap.err == ""
    t0 = 1_709_290_800 * 10**9
    m = read_series(out, "nox/model")
    np.testing.assert_array_equal(m.t_ns, t0 + np.array([0, 50_000_000, 100_000_000]))
    s = read_series(out, "nox/sensor")  # empty cell: no message; 'n.a.': a NaN message
    np.testing.assert_array_equal(s.t_ns, t0 + np.array([50_000_000, 100_000_000]))
    assert np.isnan(s.values[0]) and s.values[1] == 99.5
    # without --start: from the epoch, with a warning
    rc = main(["convert", str(src), str(tmp_path / "b2"), "--model", "NOx_mod", "--sensor",
               "NOx_sens"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "warning: the recording has no absolute start time" in cap.err
    assert read_series(tmp_path / "b2", "nox/model").t_ns[1] == 50_000_000


def test_convert_csv_timestamps_and_start_shift(tmp_path: Path) -> None:
    src = tmp_path / "ts.csv"
    src.write_text("timestamp,NOx_mod,NOx_sens\n2024-03-01T11:00:00Z,1,2\n"
                   "2024-03-01T11:00:00.5Z,3,\n")
    t0 = 1_709_290_800 * 10**9
    res = convert_recording(src, tmp_path / "a", RecordingOptions(
        {"model": "NOx_mod", "sensor": "NOx_sens"}))
    assert res.start_ns == t0
    np.testing.assert_array_equal(read_series(tmp_path / "a", "nox/model").t_ns,
                                  [t0, t0 + 500_000_000])
    res = convert_recording(src, tmp_path / "b", RecordingOptions(
        {"model": "NOx_mod", "sensor": "NOx_sens"}, start_ns=t0 + 10**9))
    np.testing.assert_array_equal(read_series(tmp_path / "b", "nox/model").t_ns,
                                  [t0 + 10**9, t0 + 1_500_000_000])  # --start moves it


def test_groups_merged_by_time_in_many_chunks(
    tmp_path: Path, bench_mf4: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three channel groups, each read in many record ranges: the bag's messages are in
    log-time order in the file and equal a one-piece read."""
    ref = tmp_path / "ref"
    opts = RecordingOptions({"model": "NOx_mod", "sensor": "NOx_sens@1", "speed": "n_eng"})
    convert_recording(bench_mf4, ref, opts)

    def small_ranges(self: MdfRecording, group: int) -> list[tuple[int, int]]:
        n = int(self._mdf.groups[group].channel_group.cycles_nr)
        return [(o, min(37, n - o)) for o in range(0, n, 37)]

    monkeypatch.setattr(MdfRecording, "_ranges", small_ranges)
    out = tmp_path / "out.mcap"
    convert_recording(bench_mf4, out, opts)
    for topic in ("nox/model", "nox/sensor", "engine/speed"):
        _same_series(ref, out, topic)
    times = [m.log_time_ns for m in read_ros2_messages(str(out), log_time_order=False)]
    assert len(times) == 2000 + 200 + 400
    assert all(b >= a for a, b in itertools.pairwise(times))


def test_list_channels(bench_mf4: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["convert", str(bench_mf4), "--list"]) == 0
    out = capsys.readouterr().out
    assert "MDF 4.10, start 2023-11-14T22:13:20.123456789Z, 7 channels" in out
    assert "      1  ppm          NOx_sens (NOx sensor)" in out


# ----------------------------------------------------------------------------- round trips


def test_round_trip_bag_mdf4_bag(tmp_path: Path, synth_bag: Path) -> None:
    mf4 = tmp_path / "syn.mf4"
    res = export_bag(synth_bag, mf4)
    with open_bag(synth_bag) as bag:
        topics = bag.float64_topics()
        start = bag.start_ns
    assert sorted(res.samples) == sorted(topics)
    with open_mdf(mf4) as rec:  # every topic is a channel on its own time base, exact
        assert rec.start_ns == start
        assert len({c.group for c in rec.channels}) == len(topics)
        for topic in topics:
            ch = rec.select(topic)
            assert ch.unit == {"/engine/speed": "rpm", "/engine/fuel_mass": "mg/stroke"}.get(
                topic, "ppm")
            assert f"topic {topic} of bag syn" in ch.comment
            s, ref = rec.read(ch), read_series(synth_bag, topic)
            np.testing.assert_array_equal(s.time_ns(start), ref.t_ns)
            np.testing.assert_array_equal(s.values, ref.values)
    back = tmp_path / "back"
    assert main(["convert", str(mf4), str(back)]) == 0  # channel names default to the topics
    for topic in INPUTS:
        _same_series(synth_bag, back, topic)
    assert json.loads(read_custom_data(back)[UNITS_KEY])["/engine/speed"] == "rpm"


def test_round_trip_bag_csv_bag(tmp_path: Path, synth_bag: Path) -> None:
    csv = tmp_path / "syn.csv"
    res = export_bag(synth_bag, csv)
    lines = csv.read_text().splitlines()
    assert lines[2].startswith("time,/nox/model,/nox/sensor,/engine/speed,/engine/fuel_mass,")
    assert lines[3].startswith("s,ppm,ppm,rpm,mg/stroke,")
    with open_bag(synth_bag) as bag:
        assert res.rows >= max(i.count for i in bag.topics.values())
    back = tmp_path / "back.mcap"
    assert main(["convert", str(csv), str(back)]) == 0
    for topic in INPUTS:
        _same_series(synth_bag, back, topic)


def test_csv_export_outer_join_duplicate_times(tmp_path: Path) -> None:
    from drift_observer.io.bags import BagWriter, Series

    bag = tmp_path / "b"
    t0 = 1_000 * 10**9
    with BagWriter(bag) as w:
        w.write({"nox/a": Series(np.array([t0, t0 + 5, t0 + 5], np.int64),
                                 np.array([1.0, 2.0, 3.0])),
                 "nox/b": Series(np.array([t0 + 5, t0 + 9], np.int64), np.array([np.nan, 4.0]))})
    out = tmp_path / "b.csv"
    export_bag(bag, out, chunk_messages=1)  # chunk by chunk: same-time rows meet anyway
    assert out.read_text().splitlines()[2:] == [
        "time,/nox/a,/nox/b", "s,ppm,ppm", "0.0,1.0,", "0.000000005,2.0,nan",
        "0.000000005,3.0,", "0.000000009,,4.0"]


def test_replay_takes_a_recording(tmp_path: Path, synth_bag: Path) -> None:
    """open_recording_as_bag (what replay calls for an MDF/CSV IN): same drift as replaying
    the bag the recording was exported from."""
    mf4 = tmp_path / "syn.mf4"
    export_bag(synth_bag, mf4)
    work = tmp_path / "work"
    work.mkdir()
    bag = open_recording_as_bag(mf4, RecordingOptions({"model": "nox/model"}), work,
                                warnings=None)
    assert bag.parent == work
    params = Params()
    replay_bag(synth_bag, tmp_path / "r1", params)
    replay_bag(bag, tmp_path / "r2", params)
    for topic in ("nox/drift", "nox/estimate"):
        _same_series(tmp_path / "r1", tmp_path / "r2", topic)
    # aligned values start at the bag's first log time: the original also holds
    # nox/true_drift (stamped from the grid's first step), so it starts one value earlier
    a1 = read_series(tmp_path / "r1", "nox/estimate_aligned")
    a2 = read_series(tmp_path / "r2", "nox/estimate_aligned")
    np.testing.assert_array_equal(a1.t_ns[-a2.t_ns.size:], a2.t_ns)
    np.testing.assert_array_equal(a1.values[-a2.t_ns.size:], a2.values)


def test_bag_input_for_replay(tmp_path: Path, synth_bag: Path) -> None:
    """bag_input: a recording converted into a temporary directory that is gone afterwards;
    a bag taken as it is."""
    from drift_observer.tools import replay

    csv = tmp_path / "syn.csv"
    export_bag(synth_bag, csv)
    work = tmp_path / "work"
    work.mkdir()
    opts = RecordingOptions({"model": "nox/model", "sensor": "nox/sens.*"})
    with bag_input(csv, opts, tmpdir=work) as bag:
        assert bag.parent.parent == work
        res = replay.replay_bag(bag, tmp_path / "out", Params())
    assert list(work.iterdir()) == []  # the converted bag is removed
    assert res.steps > 0
    with bag_input(synth_bag) as same:  # a bag is taken as it is
        assert same == synth_bag


@pytest.mark.parametrize("suffix", [".mf4", ".csv"])
def test_replay_cli_takes_a_recording(
    tmp_path: Path, synth_bag: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """`drift-observer replay run.mf4 out --model CH --sensor CH` in one command: the same
    drift as replaying the bag the recording came from; OUT may not be the recording."""
    rec = tmp_path / f"run{suffix}"
    export_bag(synth_bag, rec)
    assert main(["replay", str(synth_bag), str(tmp_path / "ref")]) == 0
    out = tmp_path / "out"
    assert main(["replay", str(rec), str(out), "--model", "nox/model",
                 "--sensor", "nox/sens.*", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["input"] == str(rec)
    for topic in ("nox/drift", "nox/estimate"):
        _same_series(tmp_path / "ref", out, topic)
    # OUT is the recording itself: refused, with --force too, and the recording is intact
    before = rec.read_bytes()
    assert main(["replay", str(rec), str(rec), "--force", "--model", "nox/model"]) != 0
    assert "error" in capsys.readouterr().err
    assert rec.read_bytes() == before
    # an unknown channel: one line, nothing written
    bad = tmp_path / "bad"
    assert main(["replay", str(rec), str(bad), "--model", "NOx_nope"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "NOx_nope" in err[0]
    assert not bad.exists()


# ----------------------------------------------------------------------------- bad input


def _truncated(tmp_path: Path, bench_mf4: Path) -> Path:
    p = tmp_path / "cut.mf4"
    data = bench_mf4.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _ragged(tmp_path: Path, bench_mf4: Path) -> Path:
    p = tmp_path / "ragged.csv"
    p.write_text("time;NOx_mod;NOx_sens\n0;1;2\n# note\n0,1;1\n")
    return p


def _text_mf4(tmp_path: Path, bench_mf4: Path) -> Path:
    p = tmp_path / "notes.mf4"
    p.write_text("this is not MDF\n")
    return p


def _bench(tmp_path: Path, bench_mf4: Path) -> Path:
    p = tmp_path / "run.mf4"
    p.write_bytes(bench_mf4.read_bytes())
    return p


def _backwards(tmp_path: Path, bench_mf4: Path) -> Path:
    p = tmp_path / "back.mf4"
    mdf = MDF(version="4.10")
    t = np.arange(0, 10, 0.1)
    t[60] = 1.0  # the logger's clock jumps back
    mdf.append([Signal(t, t, name="NOx_mod", unit="ppm"), Signal(t, t, name="NOx_sens",
                                                                  unit="ppm")])
    mdf.save(p, overwrite=True)
    mdf.close()
    return p


CHANNELS = ["--model", "NOx_mod", "--sensor", "NOx_sens@1"]


@pytest.mark.parametrize(
    ("make", "extra", "expect"),
    [
        (_text_mf4, CHANNELS, r"notes\.mf4: not a readable MDF file"),
        (_truncated, CHANNELS, r"cut\.mf4: not a readable MDF file"),
        (_bench, ["--model", "NOx_model", "--sensor", "NOx_sens@1"],
         r"--model 'NOx_model': no such channel .*closest: NOx_mod"),
        (_bench, ["--model", "NOx.*", "--sensor", "NOx_sens@1"],
         r"--model 'NOx\.\*' is ambiguous: matches 4 channels"),
        (_bench, ["--model", "NOx_mod", "--sensor", "NOx_sens"],
         r"--sensor 'NOx_sens' is ambiguous: the name is held by 2 channels"),
        (_bench, [*CHANNELS, "--truth", "truth"], r"--truth 'truth': no such channel"),
        (_bench, [], r"--model 'nox/model': no such channel .*\(no --model given"),
        (_ragged, [], r"ragged\.csv:4: 2 fields, the header has 3"),
        (_backwards, ["--model", "NOx_mod", "--sensor", "NOx_sens"],
         r"channel 'NOx_mod': time stamps go backwards \(at 1 s\)"),
    ],
)
def test_bad_input_is_one_line_and_leaves_nothing(
    tmp_path: Path, bench_mf4: Path, capsys: pytest.CaptureFixture[str],
    make, extra: list[str], expect: str,  # type: ignore[no-untyped-def]
) -> None:
    src = make(tmp_path, bench_mf4)
    before = sorted(p.name for p in tmp_path.iterdir())
    for out in (tmp_path / "out", tmp_path / "out.mcap"):
        rc = main(["convert", str(src), str(out), *extra])
        line = _one_error_line(capsys.readouterr().err)
        assert rc != 0
        assert re.search(expect, line), line
        assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing left behind


def test_existing_out_kept_on_failure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bench_mf4: Path
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep").write_text("old")
    src = _backwards(tmp_path, bench_mf4)
    chans = ["--model", "NOx_mod", "--sensor", "NOx_sens"]
    assert main(["convert", str(src), str(out), *chans]) != 0
    assert "exists already" in _one_error_line(capsys.readouterr().err)
    assert main(["convert", str(src), str(out), *chans, "--force"]) != 0
    _one_error_line(capsys.readouterr().err)
    assert (out / "keep").read_text() == "old"


def test_out_is_in_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "run.mcap"
    src.write_text("x")
    assert main(["convert", str(tmp_path / "rec.csv"), str(tmp_path / "x.csv")]) != 0
    assert "not .csv" in _one_error_line(capsys.readouterr().err)
    csv = tmp_path / "r.csv"
    csv.write_text("t,a\n0,1\n")
    assert main(["convert", str(csv), str(csv), "--force"]) != 0
    assert f"{csv} is the input {csv}" in _one_error_line(capsys.readouterr().err)
    assert main(["convert", str(csv), str(tmp_path), "--force"]) != 0  # a directory holding IN
    assert f"{tmp_path} holds the input {csv}" in _one_error_line(capsys.readouterr().err)
    assert csv.read_text() == "t,a\n0,1\n"
    unknown = tmp_path / "run.xlsx"
    unknown.write_bytes(b"PK\x03\x04")
    assert main(["convert", str(unknown), str(tmp_path / "o")]) != 0
    assert "not a recording" in _one_error_line(capsys.readouterr().err)


def test_missing_asammdf_one_line(
    tmp_path: Path, bench_mf4: Path, synth_bag: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "asammdf", None)
    assert main(["convert", str(bench_mf4), str(tmp_path / "o")]) != 0
    line = _one_error_line(capsys.readouterr().err)
    assert line.endswith("MDF support needs asammdf: pip install 'drift_observer[mdf]'")
    assert main(["export", str(synth_bag), str(tmp_path / "o.mf4")]) != 0
    assert "drift_observer[mdf]" in _one_error_line(capsys.readouterr().err, "export")
    assert list(tmp_path.iterdir()) == []
    assert main(["export", str(synth_bag), str(tmp_path / "o.csv")]) == 0  # CSV needs no asammdf


# ----------------------------------------------------------------------------- export


def test_export_errors(tmp_path: Path, synth_bag: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(synth_bag), str(tmp_path / "o.xlsx")]) != 0
    assert "OUT must end in .mf4 (MDF4) or .csv" in _one_error_line(
        capsys.readouterr().err, "export")
    (tmp_path / "o.mf4").write_text("keep")
    assert main(["export", str(synth_bag), str(tmp_path / "o.mf4")]) != 0
    assert "exists already" in _one_error_line(capsys.readouterr().err, "export")
    assert (tmp_path / "o.mf4").read_text() == "keep"
    assert main(["export", str(tmp_path / "nobag"), str(tmp_path / "n.csv")]) != 0
    _one_error_line(capsys.readouterr().err, "export")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.mf4"]
    # --force replaces only a file export wrote (its mark), never another .mf4/.csv
    for name, content in (("o.mf4", "MDF     4.10 not ours"), ("notes.csv", "my notes\n")):
        (tmp_path / name).write_text(content)
        assert main(["export", str(synth_bag), str(tmp_path / name), "--force"]) != 0
        assert "is not a file that export wrote" in _one_error_line(
            capsys.readouterr().err, "export")
        assert (tmp_path / name).read_text() == content
    (tmp_path / "o.mf4").unlink()
    assert main(["export", str(synth_bag), str(tmp_path / "notes.csv.csv")]) == 0
    assert main(["export", str(synth_bag), str(tmp_path / "notes.csv.csv"), "--force"]) == 0
    capsys.readouterr()
    assert main(["export", str(synth_bag), str(tmp_path / "o.mf4")]) == 0
    assert main(["export", str(synth_bag), str(tmp_path / "o.mf4"), "--force",
                 "--compression", "2"]) == 0
    with open_mdf(tmp_path / "o.mf4") as rec:
        assert rec.select("nox/model").unit == "ppm"


def test_export_keeps_recorded_units(tmp_path: Path, bench_mf4: Path) -> None:
    bag = tmp_path / "b"
    convert_recording(bench_mf4, bag, RecordingOptions(
        {"model": "NOx_mod", "sensor": "NOx_sens@1", "speed": "n_eng", "fuel": "m_fuel"}))
    export_bag(bag, tmp_path / "b.mf4")
    with open_mdf(tmp_path / "b.mf4") as rec:
        assert rec.select("engine/speed").unit == "1/min"  # the bench's unit, not rpm
        assert rec.select("engine/fuel_mass").unit == "mg/hub"
