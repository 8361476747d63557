"""plot: the Figs. 7/8 PNG of a replayed bag and of a raw bag (replayed in memory)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _bags import BagFactory, make_factory

from drift_observer.cli import main

matplotlib = pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> BagFactory:
    return make_factory(tmp_path_factory)


def _png(path: Path) -> np.ndarray:
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = np.asarray(mpimg.imread(path))
    assert img.ndim == 3 and img.shape[0] > 500 and img.shape[1] > 1000
    return img


def test_plot_replayed_bag(bags: BagFactory, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    """The PNG is written, and the figure draws the bag's data: every line is a series of
    the bag, in seconds from the first input message (was: a count of pixel colours, which
    depends on the renderer)."""
    from drift_observer.io.bags import read_series
    from drift_observer.tools.plot import build_figure

    path, _ = bags.get("soi-steps", 0)
    replayed = tmp_path / "replayed"
    assert main(["replay", str(path), str(replayed), "--a", "0.9", "--tau", "0.8",
                 "--noise-ratio", "0.05"]) == 0
    out = tmp_path / "fig.png"
    assert main(["plot", str(replayed), str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    _png(out)
    fig = build_figure(replayed)
    top, bottom = fig.axes
    t0 = min(read_series(replayed, t).t_ns[0] for t in ("nox/model", "nox/sensor",
                                                         "nox/truth"))
    drawn = {line.get_label().split(": ")[0]: line.get_data()
             for ax in fig.axes for line in ax.get_lines()}
    for label, topic in (("model m", "nox/model"), ("sensor y", "nox/sensor"),
                         ("estimate m + θ̂ (real time)", "nox/estimate"),
                         ("aligned estimate, eq. (26)", "nox/estimate_aligned"),
                         ("truth", "nox/truth"), ("drift θ̂", "nox/drift"),
                         ("true drift", "nox/true_drift")):
        t, v = read_series(replayed, topic)
        x, y = drawn[label]
        assert len(x) == t.size <= 20_000, label  # below max_points: every message drawn
        np.testing.assert_allclose(x, (t - t0) * 1e-9, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(y, v)
    assert len(top.get_lines()) == 5 and len(bottom.get_lines()) == 3  # + the zero line
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_long_series_are_thinned_keeping_the_extremes(tmp_path: Path) -> None:
    """Beyond max_points a line keeps each block's minimum and maximum (spikes stay visible);
    invalid samples are gaps (NaN), not +-inf."""
    from drift_observer.io.bags import BagWriter, Series
    from drift_observer.tools.plot import build_figure

    t = 1_700_000_000 * 10**9 + np.arange(0, 200 * 10**9, 10**7, dtype=np.int64)
    v = np.sin(np.arange(t.size) / 500.0)
    v[7777] = 50.0
    v[12345] = -40.0
    v[3000:3200] = np.inf  # whole blocks of invalid samples
    bag = tmp_path / "long"
    with BagWriter(bag) as w:
        w.write({"nox/model": Series(t, v), "nox/sensor": Series(t[::10], v[::10]),
                 "nox/drift": Series(t[::10], np.zeros(t[::10].size))})
    fig = build_figure(bag, max_points=1000)
    x, y = fig.axes[0].get_lines()[0].get_data()
    assert 900 <= len(x) <= 1100
    assert np.nanmax(y) == 50.0 and np.nanmin(y) == -40.0
    assert not np.isinf(y).any() and np.isnan(y).any()
    assert np.all(np.diff(x) >= 0)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_plot_raw_bag_replays_in_memory(bags: BagFactory, tmp_path: Path) -> None:
    path, _ = bags.get("eudc", 0)
    out = tmp_path / "raw.png"
    assert main(["plot", str(path), str(out), "--a", "0.9", "--tau", "0.85",
                 "--noise-ratio", "0.01", "--title", "EUDC"]) == 0
    _png(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.png"]  # no leftovers


def test_plot_figure_content(bags: BagFactory, tmp_path: Path) -> None:
    """The axes carry the series, units and parameters asked for."""
    import matplotlib.pyplot as plt

    from drift_observer.tools import plot as plot_mod

    path, _ = bags.get("soi-steps", 0)
    replayed = tmp_path / "r"
    assert main(["replay", str(path), str(replayed), "--noise-ratio", "0.05"]) == 0
    fig = plot_mod.build_figure(replayed)
    top, bottom = fig.axes
    labels = [line.get_label().split(": ")[0] for line in top.get_lines()]
    assert labels == ["model m", "sensor y", "estimate m + θ̂ (real time)",
                      "aligned estimate, eq. (26)", "truth"]
    assert [line.get_label().split(": ")[0]
            for line in bottom.get_lines()][:2] == ["drift θ̂", "true drift"]
    assert "ppm" in top.get_ylabel() and "ppm" in bottom.get_ylabel()
    assert bottom.get_xlabel() == "time since the recording's start [s]"
    title = fig._suptitle.get_text()
    assert "a = 0.900" in title and "0.05" in title
    # Times in seconds from the start, and the drift follows the true drift after start-up.
    t_drift, drift = bottom.get_lines()[0].get_data()
    t_true, true = bottom.get_lines()[1].get_data()
    assert 110 < t_drift[-1] < 125
    late = t_drift > 30
    err = drift[late] - np.interp(t_drift[late], t_true, true)
    assert np.sqrt(np.mean(err**2)) < 8.0
    plt.close("all")


def test_plot_errors(bags: BagFactory, tmp_path: Path,
                     capsys: pytest.CaptureFixture[str],
                     monkeypatch: pytest.MonkeyPatch) -> None:
    path, _ = bags.get("soi-steps", 0)
    assert main(["plot", str(path), str(tmp_path / "x.jpg")]) == 1
    assert "must be a .png" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "missing"), str(tmp_path / "x.png")]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["plot", str(path), str(tmp_path / "no" / "dir" / "x.png")]) == 1
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    out = tmp_path / "x.png"
    assert main(["plot", str(path), str(out)]) == 1
    err = capsys.readouterr().err
    assert err == ("drift-observer plot: error: plotting needs matplotlib: pip install "
                   "'drift_observer[plot]'\n")
    assert not out.exists()


def _figure(bag: Path, **kw: object) -> object:
    from drift_observer.tools.plot import build_figure

    return build_figure(bag, **kw)  # type: ignore[arg-type]


def test_time_axis_starts_at_the_inputs(tmp_path: Path) -> None:
    """t = 0 is the first input message, not the aligned estimate (stamped t_k - d*T, which
    shifted every curve by d*T)."""
    from drift_observer.io.bags import BagWriter, Series

    t0 = 1_700_000_000 * 10**9
    ms = np.arange(0, 10 * 10**9, 10**7, dtype=np.int64) + t0
    steps = np.arange(0, 10 * 10**9, 10**8, dtype=np.int64) + t0
    aligned_t = steps - 8 * 10**8  # as an older replay wrote it
    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        w.write({"nox/model": Series(ms, np.ones(ms.size)),
                 "nox/sensor": Series(steps, np.ones(steps.size)),
                 "nox/drift": Series(steps, np.zeros(steps.size)),
                 "nox/estimate_aligned": Series(aligned_t, np.ones(steps.size))})
    fig = _figure(bag)
    top, bottom = fig.axes  # type: ignore[attr-defined]
    lines = {line.get_label().split(": ")[0]: line.get_xdata() for line in top.get_lines()}
    assert lines["model m"][0] == 0.0 and lines["sensor y"][0] == 0.0
    assert lines["aligned estimate, eq. (26)"][0] == pytest.approx(-0.8)
    assert bottom.get_lines()[0].get_xdata()[0] == 0.0
    import matplotlib.pyplot as plt

    plt.close("all")


def test_no_valid_model_samples(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A bag whose model values are all invalid: one line naming the input, not the
    in-memory replay's temporary directory."""
    from drift_observer.io.bags import BagWriter, Series

    t = 1_700_000_000 * 10**9 + np.arange(0, 5 * 10**9, 10**7, dtype=np.int64)
    bag = tmp_path / "nan"
    with BagWriter(bag) as w:
        w.write({"nox/model": Series(t, np.full(t.size, np.nan)),
                 "nox/sensor": Series(t[::10], np.ones(t[::10].size))})
    assert main(["plot", str(bag), str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"drift-observer plot: error: {bag}: no filter steps (no valid model " \
                          "samples)"
    assert not (tmp_path / "x.png").exists()
    # The same bag replayed first (its drift topic has no messages): the same reason.
    assert main(["replay", str(bag), str(tmp_path / "r")]) == 0
    capsys.readouterr()
    assert main(["plot", str(tmp_path / "r"), str(tmp_path / "x.png")]) == 1
    assert "no filter steps (no valid model samples)" in capsys.readouterr().err


def test_plot_absolute_topic_names(bags: BagFactory, tmp_path: Path) -> None:
    """Bags as ros2 bag record writes them (/nox/model ...), raw and replayed."""
    from _topics import absolute_copy

    path, _ = bags.get("soi-steps", 0)
    bag = tmp_path / "abs"
    absolute_copy(path, bag)
    assert main(["plot", str(bag), str(tmp_path / "raw.png")]) == 0
    _png(tmp_path / "raw.png")
    assert main(["replay", str(bag), str(tmp_path / "r")]) == 0
    fig = _figure(tmp_path / "r")
    top, bottom = fig.axes  # type: ignore[attr-defined]
    assert len(top.get_lines()) == 5 and len(bottom.get_lines()) >= 2
    assert main(["plot", str(tmp_path / "r"), str(tmp_path / "r2.png"), "--model-topic",
                 "/nox/model", "--sensor-topic", "/nox/sensor", "--truth-topic",
                 "/nox/truth"]) == 0
    assert main(["plot", str(bag), str(tmp_path / "x.png"), "--sensor-topic",
                 "nox/none"]) == 1
    import matplotlib.pyplot as plt

    plt.close("all")


def test_plot_output_is_checked_like_every_output(bags: BagFactory, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Never inside the input bag, never over something that is not a PNG file; an existing
    PNG is replaced with --force only."""
    import shutil

    path, _ = bags.get("soi-steps", 0)
    bag = tmp_path / "bag"
    shutil.copytree(path, bag)
    assert main(["plot", str(bag), str(bag / "fig.png")]) == 1
    err = capsys.readouterr().err
    assert err == (f"drift-observer plot: error: {bag / 'fig.png'} is inside the input {bag}: "
                   "write the output to another path\n")
    folder = tmp_path / "dir.png"
    folder.mkdir()
    assert main(["plot", str(bag), str(folder)]) == 1
    assert f"{folder} exists already (not replaced without --force)" in capsys.readouterr().err
    assert main(["plot", str(bag), str(folder), "--force"]) == 1
    assert f"{folder} is not a regular file: refusing to replace it" in capsys.readouterr().err
    old = tmp_path / "old.png"
    old.write_bytes(b"old")
    assert main(["plot", str(bag), str(old)]) == 1
    assert capsys.readouterr().err == (f"drift-observer plot: error: {old} exists already "
                                       "(not replaced without --force)\n")
    assert old.read_bytes() == b"old"
    assert main(["plot", str(bag), str(old), "--force"]) == 0
    _png(old)
    assert sorted(p.name for p in bag.iterdir()) == sorted(p.name for p in path.iterdir())


def test_values_beyond_the_axis_range_are_gaps_and_counted(tmp_path: Path) -> None:
    """A model spike of 1e308 (matplotlib's axis scaling overflows near the largest double):
    a gap, and the title says how many values were not drawn (was: RuntimeWarning)."""
    import warnings

    from drift_observer.io.bags import BagWriter, Series
    from drift_observer.tools.plot import build_figure

    t = 1_700_000_000 * 10**9 + np.arange(0, 10 * 10**9, 10**7, dtype=np.int64)
    v = np.full(t.size, 300.0)
    v[100:120] = 1e308
    bag = tmp_path / "spike"
    with BagWriter(bag) as w:
        w.write({"nox/model": Series(t, v), "nox/sensor": Series(t[::10], v[::10]),
                 "nox/drift": Series(t[::10], np.zeros(t[::10].size))})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = build_figure(bag)
        fig.savefig(tmp_path / "f.png")
    y = fig.axes[0].get_lines()[0].get_ydata()
    assert np.isnan(y[100:120]).all() and np.nanmax(y) == 300.0
    assert "(22 value(s) beyond ±1e+300 ppm not drawn)" in fig._suptitle.get_text()
    import matplotlib.pyplot as plt

    plt.close(fig)
