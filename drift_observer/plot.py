"""``drift-observer plot IN OUT.png``: the paper's Figs. 7/8 for a replayed bag.

Top panel: model ``m``, sensor ``y``, causal estimate ``m + theta`` and the aligned estimate
of eq. (26) (at the time it describes), plus the truth when the bag has it; bottom panel: the
drift ``theta`` (and the true drift when present). A raw bag (no ``nox/drift``) is replayed in
memory first with the parameters given (``--params``/``--a``/``--tau``/``--noise-ratio``,
default the node's). matplotlib is an optional extra (``pip install drift_observer[plot]``); it
is imported only here, with the Agg backend.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .atomic import atomic_file
from .bags import MODEL_TOPIC, SENSOR_TOPIC, TRUTH_TOPIC, Series, open_bag
from .errors import CliError

__all__ = ["add_arguments", "plot_bag", "run"]

ESTIMATE_TOPIC = "nox/estimate"
DRIFT_TOPIC = "nox/drift"
ALIGNED_TOPIC = "nox/estimate_aligned"
TRUE_DRIFT_TOPIC = "nox/true_drift"
REPLAY_KEY = "drift_observer.replay"


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise CliError(
            "plotting needs matplotlib: pip install 'drift_observer[plot]' (or matplotlib)"
        ) from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _read(path: str | os.PathLike[str]) -> tuple[dict[str, Series], dict[str, str]]:
    with open_bag(path) as bag:
        bag.require([MODEL_TOPIC, SENSOR_TOPIC])
        names = [t for t in (MODEL_TOPIC, SENSOR_TOPIC, TRUTH_TOPIC, ESTIMATE_TOPIC,
                             DRIFT_TOPIC, ALIGNED_TOPIC, TRUE_DRIFT_TOPIC) if bag.has(t)]
        series = {t: bag.series(t) for t in names}
        return series, dict(bag.custom_data)


def _decimate(s: Series, t0: int, max_points: int) -> tuple[npt.NDArray[np.float64],
                                                           npt.NDArray[np.float64]]:
    """Seconds since ``t0`` and values, thinned to about ``max_points`` (min/max kept)."""
    t = (s.t_ns - t0).astype(np.float64) * 1e-9
    v = s.values
    n = t.size
    if n <= max_points:
        return t, v
    step = math.ceil(n / (max_points // 2))
    m = (n // step) * step
    tb = t[:m].reshape(-1, step)
    vb = v[:m].reshape(-1, step)
    lo = np.nanargmin(np.where(np.isfinite(vb), vb, np.inf), axis=1)
    hi = np.nanargmax(np.where(np.isfinite(vb), vb, -np.inf), axis=1)
    rows = np.arange(tb.shape[0])
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    tt = np.stack((tb[rows, first], tb[rows, second]), axis=1).ravel()
    vv = np.stack((vb[rows, first], vb[rows, second]), axis=1).ravel()
    return np.concatenate((tt, t[m:])), np.concatenate((vv, v[m:]))


def plot_bag(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    title: str | None = None,
    name: str | None = None,
    max_points: int = 20_000,
    dpi: int = 120,
) -> Path:
    """Draw the Figs. 7/8 panels of a replayed bag into ``out`` (PNG, written atomically)."""
    plt = _pyplot()
    series, custom = _read(path)
    if DRIFT_TOPIC not in series:
        raise CliError(f"{path}: no '{DRIFT_TOPIC}' topic: replay the bag first (or plot the "
                       "raw bag through 'drift-observer plot', which replays it in memory)")
    t0 = int(min(s.t_ns[0] for s in series.values() if s.t_ns.size))
    params: dict[str, Any] = {}
    if REPLAY_KEY in custom:
        try:
            params = dict(json.loads(custom[REPLAY_KEY]).get("params", {}))
        except (ValueError, AttributeError):
            params = {}
    fig, (ax1, ax2) = plt.subplots(
        2, 1, figsize=(11, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]}
    )
    styles = [
        (MODEL_TOPIC, "model m", {"color": "0.55", "lw": 0.8}),
        (SENSOR_TOPIC, "sensor y", {"color": "tab:orange", "lw": 1.0}),
        (ESTIMATE_TOPIC, "estimate m + θ̂ (real time)", {"color": "tab:blue", "lw": 0.9}),
        (ALIGNED_TOPIC, "aligned estimate, eq. (26)", {"color": "tab:green", "lw": 1.2}),
        (TRUTH_TOPIC, "truth", {"color": "black", "lw": 1.0, "ls": "--", "zorder": 5}),
    ]
    for topic, label, kw in styles:
        if topic in series and series[topic].t_ns.size:
            t, v = _decimate(series[topic], t0, max_points)
            ax1.plot(t, v, label=label, **kw)
    ax1.set_ylabel("NOx [ppm]")
    ax1.grid(True, alpha=0.3)
    ax1.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), fontsize=8, ncol=5,
               frameon=False)
    t, v = _decimate(series[DRIFT_TOPIC], t0, max_points)
    ax2.plot(t, v, color="tab:red", lw=1.2, label="drift θ̂")
    if TRUE_DRIFT_TOPIC in series and series[TRUE_DRIFT_TOPIC].t_ns.size:
        t, v = _decimate(series[TRUE_DRIFT_TOPIC], t0, max_points)
        ax2.plot(t, v, color="black", lw=1.0, ls="--", label="true drift")
    ax2.axhline(0.0, color="0.7", lw=0.6)
    ax2.set_ylabel("drift θ [ppm]")
    ax2.set_xlabel("time [s]")
    ax2.grid(True, alpha=0.3)
    ax2.legend(loc="upper right", fontsize=8)
    if title is None:
        name = name or Path(path).name
        if params:
            title = (f"{name}: a = {float(params.get('a', math.nan)):.3f}, "
                     f"τ = {float(params.get('tau', math.nan)):.2f} s, "
                     f"σw²/σv² = {float(params.get('noise_ratio', math.nan)):.3g}, "
                     f"T = {float(params.get('sample_period', math.nan)):g} s")
        else:
            title = name
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    target = Path(out)
    try:
        with atomic_file(target, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return target


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer plot``."""
    parser.add_argument("input", metavar="IN", help="replayed (or raw) bag")
    parser.add_argument("output", metavar="OUT.png", help="PNG file to write")
    parser.add_argument("--params", metavar="YAML", help="params for replaying a raw bag")
    parser.add_argument("--a", type=float, help="sensor pole (raw bag)")
    parser.add_argument("--tau", type=float, help="sensor delay, s (raw bag)")
    parser.add_argument("--noise-ratio", type=float, help="noise ratio (raw bag)")
    parser.add_argument("--title", help="figure title (default: bag name and parameters)")


def _replay_in_memory(args: argparse.Namespace, tmpdir: str) -> Path:
    from .params import Params, load_params_yaml
    from .replay import replay_bag

    values: dict[str, Any] = {}
    if args.params:
        values.update(load_params_yaml(args.params))
    for key in ("a", "tau", "noise_ratio"):
        v = getattr(args, key)
        if v is not None:
            values[key] = v
    out = Path(tmpdir) / "replayed"
    replay_bag(args.input, out, Params.create(**values))
    return out


def run(args: argparse.Namespace) -> int:
    """``drift-observer plot``."""
    _pyplot()  # fail early, before any work, if matplotlib is missing
    if not str(args.output).lower().endswith(".png"):
        raise CliError(f"{args.output}: the output must be a .png file")
    with open_bag(args.input) as bag:
        bag.require([MODEL_TOPIC, SENSOR_TOPIC])
        replayed = bag.has(DRIFT_TOPIC)
    if replayed:
        plot_bag(args.input, args.output, title=args.title)
    else:
        with tempfile.TemporaryDirectory(prefix="drift_observer_plot_") as tmp:
            bag_path = _replay_in_memory(args, tmp)
            plot_bag(bag_path, args.output, title=args.title,
                     name=f"{Path(args.input).name} (replayed)")
    print(f"wrote {args.output}")
    return 0
