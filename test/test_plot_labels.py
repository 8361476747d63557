"""plot and fleet.png as a newcomer reads them (issue 26 item 13, issue 27 item 7): a window
without a sensor sample is refused, the legend names channels and units, the time axis
starts at the recording's start (given in the title), fleet.png's labels never overlap, and
names no font has are drawn without a "Glyph ... missing from font" warning."""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift_observer.cli import main
from drift_observer.io.bags import read_series
from drift_observer.io.csv_table import format_iso_ns

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A soi-steps bench (its sensor is invalid for the first 10 s), replayed, and the same
    bench as a CSV whose model and sensor channels have their own names and units."""
    d = tmp_path_factory.mktemp("labels")
    raw = d / "bench"
    assert main(["synth", str(raw), "--scenario", "soi-steps", "--duration", "40",
                 "--seed", "0"]) == 0
    assert main(["replay", str(raw), str(d / "replayed")]) == 0
    assert main(["export", str(raw), str(d / "raw.csv")]) == 0
    lines = (d / "raw.csv").read_text().splitlines(keepends=True)
    head = next(i for i, x in enumerate(lines) if x.startswith("time,"))
    lines[head] = lines[head].replace("/nox/model", "NOx_mod").replace("/nox/sensor",
                                                                        "NOx_sens")
    units = lines[head + 1].split(",")
    units[1] = "ppmv"
    lines[head + 1] = ",".join(units)
    (d / "own.csv").write_text("".join(lines))
    return {"raw": raw, "replayed": d / "replayed", "csv": d / "own.csv"}


def _labels(fig: Any) -> dict[str, str]:
    """What each line is (before ": ") -> the rest of its legend entry."""
    out = {}
    for ax in fig.axes:
        for artist in [*ax.get_lines(), *ax.collections]:
            what, sep, rest = str(artist.get_label()).partition(": ")
            if sep:
                out[what] = rest
    return out


def _close(fig: Any) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


@pytest.mark.parametrize("window", [("0", "5"), ("2", "9.5")])
def test_a_window_without_a_sensor_sample_is_one_line_and_no_png(
        bench: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        window: tuple[str, str]) -> None:
    """The sensor is invalid (NaN) for its first 10 s: a window there drew the model alone
    and looked like a plot; now it is refused, naming the input, for a replayed bag, a raw
    one and a CSV recording alike (both replayed in memory)."""
    for bag, opts in ((bench["replayed"], []), (bench["raw"], []),
                      (bench["csv"], ["--model", "NOx_mod", "--sensor", "NOx_sens"])):
        out = tmp_path / "w.png"
        code = main(["plot", str(bag), str(out), "--from", window[0], "--to", window[1],
                     *opts])
        notes = 1 if opts else 0  # the CSV's model unit ppmv is a note
        err = capsys.readouterr().err.split("\n", notes)[-1]
        assert code == 1 and err.count("\n") == 1 and "Traceback" not in err, err
        assert err.startswith(f"drift-observer plot: error: {bag}: no valid sensor sample "
                              f"on /nox/sensor in the time window [{window[0]}, "
                              f"{window[1]}]"), err
        assert not out.exists() and list(tmp_path.iterdir()) == []
    # A window with the sensor in it is drawn.
    assert main(["plot", str(bench["replayed"]), str(tmp_path / "ok.png"), "--from", "5",
                 "--to", "20"]) == 0


def test_the_legend_names_channels_and_units(bench: dict[str, Path]) -> None:
    from drift_observer.tools.plot import build_figure

    fig = build_figure(bench["replayed"])
    got = _labels(fig)
    assert got["model m"] == "/nox/model [ppm]"
    assert got["sensor y"] == "/nox/sensor [ppm]"
    assert got["estimate m + θ̂ (real time)"] == "/nox/estimate [ppm]"
    assert got["drift θ̂"] == "/nox/drift [ppm]"
    assert got["θ̂ ± 2 std"] == "/nox/drift_std [ppm]"
    assert got["true drift"] == "/nox/true_drift [ppm]"
    _close(fig)


def test_a_recordings_own_channel_names_and_units_in_the_legend(
        bench: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Through a CSV: the legend names the file's channels and their units (the outputs
    are in the model's unit), as does the y axis."""
    import matplotlib.pyplot as plt

    from drift_observer.tools import plot as plot_mod

    figs: list[Any] = []
    real = plot_mod.build_figure

    def keep(*a: Any, **kw: Any) -> Any:
        figs.append(real(*a, **kw))
        return figs[-1]

    monkeypatch.setattr(plot_mod, "build_figure", keep)
    monkeypatch.setattr(plt, "close", lambda fig: None)
    assert main(["plot", str(bench["csv"]), str(tmp_path / "c.png"), "--model", "NOx_mod",
                 "--sensor", "NOx_sens"]) == 0
    got = _labels(figs[0])
    assert got["model m"] == "NOx_mod@2 [ppmv]"  # as --model and convert --list name it
    assert got["sensor y"] == "NOx_sens@3 [ppm]"
    assert got["drift θ̂"] == "/nox/drift [ppmv]"
    assert figs[0].axes[0].get_ylabel() == "NOx [ppmv]"
    monkeypatch.undo()
    _close(figs[0])


def test_time_axis_from_the_recordings_start_given_in_the_title(
        bench: dict[str, Path]) -> None:
    from drift_observer.tools.plot import build_figure

    bag = bench["replayed"]
    t0 = min(int(read_series(bag, t).t_ns[0]) for t in ("nox/model", "nox/sensor",
                                                          "nox/truth"))
    fig = build_figure(bag)
    title = fig._suptitle.get_text()
    assert title.splitlines()[-1] == \
        f"recording start (t = 0 s): {format_iso_ns(t0)[:23]}Z"
    assert fig.axes[1].get_xlabel() == "time since the recording's start [s]"
    x = fig.axes[0].get_lines()[0].get_xdata()
    assert x[0] == 0.0 and 39 < x[-1] < 41
    _close(fig)
    fig = build_figure(bag, title="my title")
    assert fig._suptitle.get_text().splitlines() == [
        "my title", f"recording start (t = 0 s): {format_iso_ns(t0)[:23]}Z"]
    _close(fig)


# --------------------------------------------------------------------------- fleet.png


def _rows(n: int, groups: int, name: str = "bench") -> list[dict[str, Any]]:
    return [{"status": "ok", "start": f"2024-01-{1 + i % 28:02d}T{i % 24:02d}:00:00Z",
             "group": f"{name}-{i % groups:02d}", "drift_mean": float(i),
             "drift_min": i - 5.0, "drift_max": i + 5.0, "drift_final": float(i),
             "a": 0.9, "tau": 0.8} for i in range(n)]


def _overlaps(fig: Any) -> list[tuple[str, str]]:
    """Pairs of drawn texts (tick labels, axis labels, titles, legend entries) whose boxes
    overlap, and texts that overlap an axes' plotting area they do not belong to."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    texts = []
    for ax in fig.axes:
        ticks = [tick.label1 for axis, lim in ((ax.xaxis, ax.get_xlim()),
                                               (ax.yaxis, ax.get_ylim()))
                 for tick in axis.get_major_ticks()
                 if min(lim) <= tick.get_loc() <= max(lim)]  # those drawn
        for t in [*ticks, ax.title, ax.xaxis.label, ax.yaxis.label]:
            if t.get_visible() and t.get_text():
                texts.append((t.get_text(), t.get_window_extent(renderer)))
        legend = ax.get_legend()
        if legend is not None:
            box = legend.get_window_extent(renderer)
            for other in fig.axes:
                if other.get_window_extent(renderer).overlaps(box):
                    texts.append(("<legend over an axes>", box))
            texts += [(t.get_text(), t.get_window_extent(renderer))
                      for t in legend.get_texts()]
    bad = [(a[0], b[0]) for a, b in itertools.combinations(texts, 2)
           if a[1].width and b[1].width and a[1].overlaps(b[1])]
    bad += [(t, "axes") for t, _ in texts if t == "<legend over an axes>"]
    return bad


@pytest.mark.parametrize(("n", "groups"), [(13, 13), (40, 20), (30, 3)])
def test_fleet_png_labels_never_overlap(tmp_path: Path, n: int, groups: int) -> None:
    """More than 12 recordings (and groups): the legend stood over the data, its entries
    over each other; now it is right of the panels and names at most MAX_LEGEND groups."""
    import matplotlib.pyplot as plt

    from drift_observer.tools import fleet_plot

    figs: list[Any] = []
    real_close = plt.close
    try:
        plt.close = figs.append  # type: ignore[assignment]  # keep the figure
        assert fleet_plot.plot_fleet(_rows(n, groups), tmp_path / "fleet.png")
    finally:
        plt.close = real_close  # type: ignore[assignment]
    fig = figs[0]
    assert _overlaps(fig) == []
    entries = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert len(entries) == min(groups, fleet_plot.MAX_LEGEND)
    if groups > fleet_plot.MAX_LEGEND:
        assert entries[-1] == f"… and {groups - fleet_plot.MAX_LEGEND + 1} more groups"
    plt.close(fig)
    assert (tmp_path / "fleet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- glyphs

#: Names no figure font draws whole (CJK, emoji beyond DejaVu Sans, format characters),
#: mathtext, and a name too long for a figure.
HOSTILE_NAMES = ["測定_ベンチ一", "bench 🧪🔥🛠", r"bench $\frac{x}$", "bench\u202egnp\u200b",
                 "b" * 255, "tab\there"]


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_drawable_keeps_what_the_font_has_and_replaces_the_rest(name: str) -> None:
    from drift_observer.tools.pyplot import MAX_TEXT, REPLACEMENT, drawable, pyplot

    pyplot("test")
    got = drawable(name)
    assert len(got.replace("\\$", "$")) <= MAX_TEXT
    assert got.count("\\$") == name.count("$")
    for ch in got.replace("\\$", ""):
        assert ch.isprintable() and ch not in "\t\u202e\u200b", repr(got)
    assert drawable("bench-a θ̂ ppm µ") == "bench-a θ̂ ppm µ"  # DejaVu Sans has these
    if "測" in name:
        assert REPLACEMENT in got  # DejaVu Sans has no CJK (nor does this machine)


def test_plot_and_fleet_png_draw_hostile_names_without_a_glyph_warning(
        bench: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from drift_observer.tools.fleet_plot import plot_fleet
    from drift_observer.tools.plot import plot_bag

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        for i, name in enumerate(HOSTILE_NAMES):
            plot_bag(bench["replayed"], tmp_path / f"p{i}.png", name=name)
            plot_bag(bench["replayed"], tmp_path / f"t{i}.png", title=name)
            rows = [dict(r, group=f"{name}{r['group']}") for r in _rows(14, 14)]
            assert plot_fleet(rows, tmp_path / f"f{i}.png")
    out, err = capfd.readouterr()
    assert "Glyph" not in err + out and "Warning" not in err + out
    for p in tmp_path.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert np.all([p.stat().st_size > 10_000 for p in tmp_path.iterdir()])
