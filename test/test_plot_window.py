"""plot: the time window (--from/--to), the map row with and without a true map, and why a
map learned nothing (issue 16 item 5)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift_observer.cli import main
from drift_observer.io.bags import open_bag, read_series
from drift_observer.io.csv_table import format_iso_ns

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def benches(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An op-map bench replayed with the map (true map recorded), the same bench through CSV
    (no true map), and one replayed with a speed range that excludes every operating point
    (nothing learned)."""
    d = tmp_path_factory.mktemp("plotwin")
    raw = d / "raw"
    assert main(["synth", str(raw), "--scenario", "op-map", "--duration", "120",
                 "--seed", "2"]) == 0
    assert main(["replay", str(raw), str(d / "replayed"), "--drift-map"]) == 0
    assert main(["export", str(raw), str(d / "raw.csv")]) == 0
    assert main(["replay", str(d / "raw.csv"), str(d / "from_csv"), "--drift-map"]) == 0
    params = d / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    drift_map:\n      enabled: true\n"
                      "      speed_range: [0.0, 10.0]\n")
    assert main(["replay", str(raw), str(d / "nothing"), "--params", str(params)]) == 0
    return {"raw": raw, "replayed": d / "replayed", "from_csv": d / "from_csv",
            "nothing": d / "nothing", "params": params}


def _fig(bag: Path, **kw: Any) -> Any:
    from drift_observer.tools.plot import build_figure

    return build_figure(bag, **kw)


def _close(fig: Any) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


def _t0(bag: Path) -> int:
    return min(int(read_series(bag, t).t_ns[0]) for t in ("nox/model", "nox/sensor",
                                                           "nox/truth"))


def _heat_axes(fig: Any) -> list[Any]:
    return [ax for ax in fig.axes if ax.images]


@pytest.mark.parametrize("iso", [False, True])
def test_window_draws_exactly_the_messages_inside(benches: dict[str, Path], iso: bool) -> None:
    bag = benches["replayed"]
    t0 = _t0(bag)
    lo, hi = ("30", "60.5") if not iso else (format_iso_ns(t0 + 30 * 10**9),
                                               format_iso_ns(t0 + 60_500_000_000))
    fig = _fig(bag, time_from=lo, time_to=hi)
    drawn = {line.get_label().split(": ")[0]: line.get_data()
             for ax in fig.axes for line in ax.get_lines()}
    for label, topic in (("model m", "nox/model"), ("sensor y", "nox/sensor"),
                         ("drift θ̂", "nox/drift"), ("true drift", "nox/true_drift")):
        s = read_series(bag, topic)
        rel = (s.t_ns - t0) * 1e-9
        inside = (s.t_ns >= t0 + 30 * 10**9) & (s.t_ns <= t0 + 60_500_000_000)
        x, y = drawn[label]
        np.testing.assert_allclose(x, rel[inside], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(y, s.values[inside])
    assert fig.axes[1].get_xlim() == pytest.approx((30.0, 60.5))
    # The heat map is the last map up to the window's end.
    with open_bag(bag) as b:
        from drift_observer.io.bags import FLOAT64_MULTI_ARRAY

        stamps = [t for t, _ in b.messages("nox/drift_map", FLOAT64_MULTI_ARRAY)]
    last = max(t for t in stamps if t <= t0 + 60_500_000_000)
    titles = [ax.get_title() for ax in _heat_axes(fig)]
    assert titles[0] == f"learned drift map (at {(last - t0) / 1e9:.0f} s)"
    _close(fig)


def test_map_row_with_and_without_a_true_map(benches: dict[str, Path]) -> None:
    fig = _fig(benches["replayed"])
    heat = _heat_axes(fig)
    assert [ax.get_title() for ax in heat] == [
        heat[0].get_title(), "true drift map (with ageing at the end)"]
    _close(fig)
    # The same bench through CSV carries no true map: the learned map has the row alone.
    fig = _fig(benches["from_csv"])
    heat = _heat_axes(fig)
    assert len(heat) == 1 and heat[0].get_title().startswith("learned drift map")
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert not any("true map" in t for t in texts)
    width = heat[0].get_position().width
    top_width = fig.axes[0].get_position().width
    assert width > 0.7 * top_width  # the full row, not half of it
    assert len(fig.axes) == 2 + 2  # time panels, the heat map and its colour bar
    _close(fig)


def test_a_map_that_learned_nothing_says_why(benches: dict[str, Path],
                                             tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["replay", str(benches["raw"]), str(tmp_path / "again"), "--params",
               str(benches["params"]), "--json"])
    assert rc == 0
    counters = json.loads(capsys.readouterr().out)["drift_map"]["counters"]
    assert counters["invalid_op_steps"] > 0 and counters["learned_steps"] == 0
    fig = _fig(benches["nothing"])
    heat = _heat_axes(fig)[0]  # the learned map (the true one beside it)
    notes = [t.get_text() for t in heat.texts if t.get_text().startswith("no node learned")]
    assert len(notes) == 1
    note = notes[0]
    assert f"invalid op steps: {counters['invalid_op_steps']:g}" in note
    # every counter the note shows is replay's, with replay's value, largest first
    shown = [line.rsplit(": ", 1) for line in note.splitlines()[1:]]
    values = [float(v) for _, v in shown]
    assert values == sorted(values, reverse=True)
    for name, v in shown:
        assert counters[name.replace(" ", "_")] == float(v)
    _close(fig)


def test_nothing_learned_without_counters() -> None:
    from drift_observer.tools.plot import nothing_learned

    assert nothing_learned({}) == "no node learned (the bag records no replay counters)"
    assert nothing_learned({"drift_observer.tools.replay.summary": "{bad json"}) == \
        "no node learned (the bag records no replay counters)"
    doc = json.dumps({"drift_map": {"counters": {"a_steps": 0, "b_steps": 0}}})
    assert "every counter of the replay is zero" in nothing_learned(
        {"drift_observer.tools.replay.summary": doc})


@pytest.mark.parametrize(("extra", "message"), [
    (["--from", "yesterday"], "--from 'yesterday': neither seconds from the start"),
    (["--to", "nan"], "--to 'nan': seconds must be finite"),
    (["--from", "1e300"], "--from '1e300': seconds must be finite, within"),
    (["--from", "50", "--to", "20"], "the time window [50, 20] is empty"),
    (["--from", "5000"], "no input message in the time window [5000, end]"),
    (["--from", "9e9"], "no input message in the time window [9e9, end]"),
    (["--from", "9999-12-31T23:59:59Z"], "--from '9999-12-31T23:59:59Z': outside the time "
     "range of a recording"),
    (["--to", "1000-01-01T00:00:00Z"], "--to '1000-01-01T00:00:00Z': outside the time range"),
    (["--to", "1900-01-01T00:00:00Z"], "no input message in the time window [start, "
     "1900-01-01T00:00:00Z]"),
    (["--start", "30"], "--start: for an MDF/CSV recording"),
])
def test_bad_window_is_one_line(benches: dict[str, Path], tmp_path: Path,
                                capsys: pytest.CaptureFixture[str], extra: list[str],
                                message: str) -> None:
    out = tmp_path / "w.png"
    rc = main(["plot", str(benches["replayed"]), str(out), *extra])
    err = capsys.readouterr().err
    assert rc in (1, 2)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err
    if extra[0] == "--start":
        assert lines[0].endswith("; the time window is --from/--to")
    assert not out.exists()


def test_window_on_a_recording(benches: dict[str, Path], tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    """plot takes a CSV recording directly (replayed in memory), with the window."""
    out = tmp_path / "csv.png"
    rc = main(["plot", str(benches["raw"].parent / "raw.csv"), str(out), "--from", "10",
               "--to", "20"])
    assert rc == 0, capsys.readouterr().err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
