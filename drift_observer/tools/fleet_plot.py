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

from ..io.atomic import atomic_file
from .pyplot import pyplot

__all__ = ["plot_fleet"]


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
                        label=f"{group} ({len(rs)})")
        final = [r["drift_final"] for r in rs]
        ax.plot(t, [float("nan") if v is None else v for v in final], "x", color=c, ms=5)
        axes[1].plot(t, [r["a"] for r in rs], "o-", color=c, ms=4, lw=1)
        axes[2].plot(t, [r["tau"] for r in rs], "o-", color=c, ms=4, lw=1)
    axes[0].set_ylabel("drift (ppm)")
    axes[0].set_title(f"drift per recording: mean (o) with min..max, final (x); "
                      f"{len(ok)} recordings, {len(groups)} groups")
    axes[0].legend(fontsize=8, ncol=min(4, len(groups)), loc="best")
    axes[1].set_ylabel("a (sensor pole)")
    axes[2].set_ylabel("tau (s)")
    axes[2].set_xlabel("recording start (UTC)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.autofmt_xdate()
    fig.tight_layout()
    try:
        with atomic_file(out, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return True
