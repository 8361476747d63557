"""plot of a bag replayed with the drift map: the map estimate on the time panel, the drift's
±2 std band, and the learned map beside the true one as heat maps (the plotted data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drift_observer.cli import main
from drift_observer.io.bags import read_scenario, read_series
from drift_observer.io.map_file import load_map_yaml
from drift_observer.tools.map_metrics import true_map
from drift_observer.tools.synth import Scenario, write_scenario_bag

matplotlib = pytest.importorskip("matplotlib")


def test_plot_with_the_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from drift_observer.tools.plot import build_figure

    bag, out, m = tmp_path / "bench", tmp_path / "replayed", tmp_path / "m.yaml"
    write_scenario_bag(bag, Scenario(scenario="op-map", duration=150.0, seed=5))
    assert main(["replay", str(bag), str(out), "--drift-map", "--map-out", str(m)]) == 0
    assert main(["plot", str(out), str(tmp_path / "fig.png")]) == 0
    capsys.readouterr()
    fig = build_figure(out)
    by_title = {ax.get_title(): ax for ax in fig.axes}
    top, bottom = fig.axes[0], fig.axes[1]
    # The map estimate on the time panel, every message (below max_points).
    t0 = min(read_series(out, t).t_ns[0] for t in ("nox/model", "nox/sensor", "nox/truth"))
    lines = {line.get_label().split(": ")[0]: line.get_data() for line in top.get_lines()}
    t, v = read_series(out, "nox/estimate_map")
    x, y = lines["map estimate m + Θ̂(n, m_f)"]
    np.testing.assert_allclose(x, (t - t0) * 1e-9, atol=1e-9)
    np.testing.assert_array_equal(y, v)
    # θ̂ ± 2 std as a band on the drift panel.
    bands = [c for c in bottom.collections if c.get_label().startswith("θ̂ ± 2 std: ")]
    assert len(bands) == 1
    std = read_series(out, "nox/drift_std")
    verts = bands[0].get_paths()[0].vertices
    assert verts[:, 1].max() <= read_series(out, "nox/drift").values.max() + \
        2 * std.values.max() + 1e-9
    # The learned map (the last nox/drift_map = the map file) and the true one with ageing.
    learned = load_map_yaml(m).values
    heat = by_title["learned drift map (at 150 s)"].images[0].get_array()
    np.testing.assert_array_equal(np.ma.filled(heat, np.nan).T, learned)
    sc = read_scenario(bag)
    tm = true_map(sc)
    assert tm is not None and sc is not None
    shown = by_title["true drift map (with ageing at the end)"].images[0].get_array()
    np.testing.assert_allclose(np.asarray(shown).T, tm.at(150.0))
    labels = [tl.get_text() for tl in by_title["learned drift map (at 150 s)"].get_xticklabels()]
    assert labels == ["1000", "1500", "2000", "2500", "3000"]
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_plot_without_a_true_map(tmp_path: Path) -> None:
    """A map but no true one (not an op-map bag): the learned map alone, with no half row
    saying there is no true map (issue 16 item 5)."""
    from drift_observer.tools.plot import build_figure

    bag, out = tmp_path / "bench", tmp_path / "replayed"
    write_scenario_bag(bag, Scenario(scenario="eudc", duration=120.0, seed=2))
    assert main(["replay", str(bag), str(out), "--drift-map"]) == 0
    fig = build_figure(out)
    titles = [ax.get_title() for ax in fig.axes]
    assert any(t.startswith("learned drift map") for t in titles)
    assert not any(t.startswith("true drift map") for t in titles)
    assert not any("true map" in txt.get_text() for ax in fig.axes for txt in ax.texts)
    import matplotlib.pyplot as plt

    plt.close(fig)
