"""``OUT/fleet.png`` of ``drift-observer fleet``: a department's sensors at a glance.

Three panels over the recordings' start times, one colour per group (bench folder):

* the drift per recording: its mean as a marker, its min..max as a bar, and the final drift
  as a cross, the recordings of a group joined in start-time order, so a drift that ages (a
  sensor or a model going off with the months) shows as a trend per bench;
* ``a`` and ``tau`` per recording: those used (identified with ``--identify``, otherwise the
  given ones), so benches whose sensors differ stand apart.

Reads only the summary rows (never a recording). matplotlib (the ``plot`` extra) is imported
here, with the Agg backend; without it :func:`plot_fleet` raises
:class:`~drift_observer.errors.MissingExtraError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from .pyplot import drawable, matplotlib_module, pyplot, quiet_glyphs, save_png

__all__ = ["MAX_LEGEND", "plot_fleet"]

#: Most groups the legend names (the others are counted in its last entry); it stands to the
#: right of the panels, so no group count covers the data or the axes' labels.
MAX_LEGEND = 12


def _when(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def plot_fleet(rows: Sequence[dict[str, Any]], out: str | Path, dpi: int = 110) -> bool:
    """Draw the ok rows of a fleet summary into ``out`` (PNG, atomically); False (nothing
    written) when no row is ok."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get("start")]
    if not ok:
        return False
    plt = pyplot("fleet.png")

    groups: dict[str, list[dict[str, Any]]] = {}
    for r in sorted(ok, key=lambda r: (r["group"], r["start"])):
        groups.setdefault(str(r["group"]), []).append(r)
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                             gridspec_kw={"height_ratios": [2.2, 1, 1]})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (group, rs) in enumerate(groups.items()):
        c = colours[i % len(colours)]
        t = [_when(r["start"]) for r in rs]
        mean = [r["drift_mean"] for r in rs]
        ax = axes[0]
        if all(v is not None for v in mean):
            lo = [r["drift_mean"] - r["drift_min"] for r in rs]
            hi = [r["drift_max"] - r["drift_mean"] for r in rs]
            ax.errorbar(t, mean, yerr=[lo, hi], fmt="o-", color=c, ms=4, lw=1, capsize=2,
                        label=f"{drawable(group, 40)} ({len(rs)})")
        final = [r["drift_final"] for r in rs]
        ax.plot(t, [float("nan") if v is None else v for v in final], "x", color=c, ms=5)
        axes[1].plot(t, [r["a"] for r in rs], "o-", color=c, ms=4, lw=1)
        axes[2].plot(t, [r["tau"] for r in rs], "o-", color=c, ms=4, lw=1)
    axes[0].set_ylabel("drift (ppm)")
    axes[0].set_title(f"drift per recording: mean (o) with min..max, final (x); "
                      f"{len(ok)} recordings, {len(groups)} groups")
    _legend(axes[0])
    axes[1].set_ylabel("a (sensor pole)")
    axes[2].set_ylabel("tau (s)")
    axes[2].set_xlabel("recording start (UTC)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.autofmt_xdate()
    with quiet_glyphs():
        fig.tight_layout()
    save_png(plt, fig, out, dpi)
    return True


def _legend(ax: Any) -> None:
    """The groups' legend right of the panel: the first :data:`MAX_LEGEND` groups, then a
    count of the others."""
    line_2d = matplotlib_module("matplotlib.lines").Line2D
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    if len(handles) > MAX_LEGEND:
        more = len(handles) - (MAX_LEGEND - 1)
        handles, labels = handles[: MAX_LEGEND - 1], labels[: MAX_LEGEND - 1]
        handles.append(line_2d([], [], ls="none"))
        labels.append(f"… and {more} more groups")
    ax.legend(handles, labels, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              borderaxespad=0.0, frameon=False)
