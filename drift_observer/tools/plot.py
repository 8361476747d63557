"""``drift-observer plot IN OUT.png``: the paper's Figs. 7/8 for a replayed bag.

Top panel: model ``m``, sensor ``y``, causal estimate ``m + theta``, the drift map's estimate
``m + Θ̂(n, m_f)`` when the bag has it, and the aligned estimate of eq. (26) (at the time it
describes), plus the truth when the bag has it; next panel: the drift ``theta`` with its
±2 ``nox/drift_std`` band (and the true drift when present). A bag with ``nox/drift_map``
(replayed with the map) gets a bottom row of heat maps: the last learned map and, for a
synthetic ``op-map`` bag, the true one (with its ageing at the end of the run) beside it.
A raw bag (no ``nox/drift``) is replayed in memory first with the parameters given
(``--params``/``--a``/``--tau``/``--noise-ratio``, default the node's). matplotlib is an
optional extra (``pip install drift_observer[plot]``); it is imported only here, with the Agg
backend.

Topics: ``--model-topic``/``--sensor-topic``/``--truth-topic`` (default ``nox/model`` etc.;
``x`` and ``/x`` are the same topic, so bags from ``ros2 bag record`` work); the outputs are
looked up in the model topic's namespace, as ``replay`` writes them
(:func:`~drift_observer.tools.replay.output_topics`). Time is in seconds from the recording's
start, its first input message (model, sensor or truth), which the title gives as a UTC
time. The legend names each line's channel (a converted recording's own channel name, else
the topic) and unit. A window (or a bag) without a sensor sample is refused: there is nothing
to compare the model with. A name's characters no font has are replaced
(:func:`~drift_observer.tools.pyplot.drawable`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ..core.drift_map import values_from_array
from ..core.topics import (
    DRIFT_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    TRUE_DRIFT_TOPIC,
    TRUTH_TOPIC,
    same_topic,
)
from ..core.units import NS_PER_S, FloatArray
from ..errors import CliError, InputError
from ..io.bags import FLOAT64_MULTI_ARRAY, Bag, BagError, Series, open_bag
from ..io.csv_table import format_iso_ns, parse_iso_ns
from ..io.outputs import check_output, file_with_suffix
from ..io.safe_read import parse_json
from .conversion import SOURCE_KEY, UNITS_KEY
from .inputs import add_input_arguments, input_bag
from .map_metrics import TrueMap, true_map
from .options import add_topic_arguments
from .param_options import ParamOptions
from .pyplot import drawable, pyplot, quiet_glyphs, save_png
from .replay import REPLAY_KEY, SUMMARY_KEY, extra_output_topics, output_topics
from .scenario import scenario_in

__all__ = ["add_arguments", "build_figure", "plot_bag", "run"]

#: What plot_bag draws, by role (a replayed bag's topics, see _roles).
_INPUTS = ("model", "sensor", "truth")
_NO_STEPS = "no filter steps (no valid model samples)"
#: Largest magnitude drawn: matplotlib's axis scaling overflows for values near the largest
#: double (1.8e308); such values (no NOx signal has them) are gaps, counted in the title.
PLOT_LIMIT = 1e300
#: Largest |--from| / |--to| in seconds (the int64 ns range of a log time).
MAX_WINDOW_S = 9e9


def _drawable(v: FloatArray) -> npt.NDArray[np.bool_]:
    return np.isfinite(v) & (np.abs(v) <= PLOT_LIMIT)


def _roles(bag: Bag, model: str, sensor: str, truth: str) -> dict[str, str]:
    """Role -> the bag's topic name, for the roles the bag has."""
    bag.require([model, sensor])
    real_model = bag.resolve(model)
    assert real_model is not None
    estimate, drift, aligned = output_topics(real_model)
    drift_std, estimate_map, _ = extra_output_topics(real_model)
    wanted = {"model": model, "sensor": sensor, "truth": truth, "estimate": estimate,
              "drift": drift, "aligned": aligned, "true_drift": TRUE_DRIFT_TOPIC,
              "drift_std": drift_std, "estimate_map": estimate_map}
    return {role: real for role, t in wanted.items() if (real := bag.resolve(t)) is not None}


class _MapPanel:
    """The last ``nox/drift_map`` of a bag: grid and values (NaN: never learned)."""

    def __init__(self, t_ns: int, values: FloatArray, sbp: list[float] | None,
                 fbp: list[float] | None) -> None:
        self.t_ns, self.values, self.sbp, self.fbp = t_ns, values, sbp, fbp


def _last_map(bag: Bag, model: str, custom: dict[str, str],
              end_ns: int | None = None) -> _MapPanel | None:
    """The last map message of the bag, or the last one at or before ``end_ns`` (None without
    one; a malformed one is an error)."""
    real_model = bag.resolve(model)
    assert real_model is not None
    msgs = bag.messages(extra_output_topics(real_model)[2], FLOAT64_MULTI_ARRAY)
    if end_ns is not None:
        msgs = [m for m in msgs if m[0] <= end_ns] or msgs[:1]
    if not msgs:
        return None
    t, msg = msgs[-1]
    dims = [(d.label, int(d.size), int(d.stride)) for d in msg.layout.dim]
    try:
        values = values_from_array(dims, list(msg.data))
    except ValueError as exc:
        raise InputError(f"{bag.path}: nox/drift_map: {exc}") from None
    grid: dict[str, Any] = {}
    # The grid replay recorded (the message itself carries sizes only).
    with contextlib.suppress(KeyError, ValueError, TypeError, AttributeError):
        grid = dict(parse_json(custom[REPLAY_KEY], REPLAY_KEY).get("drift_map", {}))
    sbp, fbp = grid.get("speed_breakpoints"), grid.get("fuel_breakpoints")
    if not (isinstance(sbp, list) and len(sbp) == values.shape[0]):
        sbp = None
    if not (isinstance(fbp, list) and len(fbp) == values.shape[1]):
        fbp = None
    return _MapPanel(t, values, sbp, fbp)


def _read(
    path: str | os.PathLike[str], model: str, sensor: str, truth: str,
    window: tuple[str | None, str | None] = (None, None), label: str | None = None,
) -> tuple[dict[str, Series], dict[str, str], dict[str, str], _MapPanel | None, int,
           tuple[int, int]]:
    """Series by role (those with messages, cut to the time window), custom_data, the roles
    the bag names (role -> topic), the last learned map in the window (if the bag has one),
    the time axis' origin (ns) and the window (ns). ``label`` names the input in errors."""
    with open_bag(path) as bag:
        roles = _roles(bag, model, sensor, truth)
        series = {r: bag.series(t) for r, t in roles.items() if bag.has(t)}
        custom = dict(bag.custom_data)
        firsts = [series[r].t_ns[0] for r in _INPUTS if r in series and series[r].t_ns.size]
        t0 = int(min(firsts)) if firsts else int(bag.start_ns)
        lo, hi = _window_ns(window, t0)
        if window != (None, None):
            series = {r: _cut(x, lo, hi) for r, x in series.items()}
            if not any(x.t_ns.size for r, x in series.items() if r in _INPUTS):
                raise InputError(f"{path}: no input message in the time window "
                                 f"{_describe_window(window)}")
        _require_sensor(series, roles, label or str(path), window, t0)
        try:
            panel = _last_map(bag, model, custom, None if window[1] is None else hi)
        except BagError as exc:
            raise InputError(str(exc)) from None
        return series, custom, roles, panel, t0, (lo, hi)


def _require_sensor(series: dict[str, Series], roles: dict[str, str], label: str,
                    window: tuple[str | None, str | None], t0: int) -> None:
    """Refuse a window (or a bag) without a valid sensor sample (none, or only invalid ones):
    a figure of the model alone would look like a plot and show nothing of the observer."""
    if "sensor" in series and bool(np.isfinite(series["sensor"].values).any()):
        return
    where = ("" if window == (None, None)
             else f" in the time window {_describe_window(window)} (seconds from the "
                  f"recording's start, {_iso_ms(t0)})")
    raise InputError(f"{label}: no valid sensor sample on "
                     f"{roles.get('sensor', 'the sensor topic')}"
                     f"{where}: nothing to compare the model with")


def _iso_ms(t_ns: int) -> str:
    """A log time as ISO 8601 UTC, to the millisecond."""
    return format_iso_ns(t_ns)[:23] + "Z"


def _window_bound(text: str, t0: int, option: str) -> int:
    """A window bound as ns: seconds from the time axis' origin (a plain number), or an ISO
    8601 time (no zone = UTC)."""
    try:
        secs = float(text)
    except ValueError:
        ns = parse_iso_ns(text)
        if ns is None:
            raise InputError(f"{option} {text!r}: neither seconds from the start (300) nor an "
                             "ISO 8601 time (2024-03-01T12:05:00Z)") from None
        if not -(2**63) <= ns < 2**63:
            raise InputError(f"{option} {text!r}: outside the time range of a recording "
                             "(1677-09-21 .. 2262-04-11, int64 ns)") from None
        return ns
    if not math.isfinite(secs) or abs(secs) > MAX_WINDOW_S:
        raise InputError(f"{option} {text!r}: seconds must be finite, within "
                         f"±{MAX_WINDOW_S:.0e}")
    return t0 + round(secs * NS_PER_S)


def _window_ns(window: tuple[str | None, str | None], t0: int) -> tuple[int, int]:
    lo = -(2**63) if window[0] is None else _window_bound(window[0], t0, "--from")
    hi = 2**63 - 1 if window[1] is None else _window_bound(window[1], t0, "--to")
    if None not in window and hi <= lo:
        raise InputError(f"the time window {_describe_window(window)} is empty (--to must be "
                         "later than --from)")
    return lo, hi


def _describe_window(window: tuple[str | None, str | None]) -> str:
    return f"[{window[0] or 'start'}, {window[1] or 'end'}]"


def _cut(s: Series, lo: int, hi: int) -> Series:
    i = int(np.searchsorted(s.t_ns, lo, side="left"))
    j = int(np.searchsorted(s.t_ns, hi, side="right"))
    return Series(s.t_ns[i:j], s.values[i:j])


def _true_map(custom: dict[str, str]) -> tuple[TrueMap, float] | None:
    """The true map a synthetic bag records and the run's length (s), or None."""
    sc = scenario_in(custom)
    if sc is None:
        return None
    try:
        tm = true_map(sc)
        return (tm, float(sc["duration"])) if tm is not None else None
    except (KeyError, ValueError, TypeError):
        return None


def _heat_map(fig: Any, ax: Any, values: FloatArray, sbp: list[float] | None,
              fbp: list[float] | None, title: str, vmin: float, vmax: float) -> None:
    """One map as a heat map: speed on x, fuel mass on y, never-learned nodes blank."""
    n, m = values.shape
    img = ax.imshow(np.ma.masked_invalid(values.T), origin="lower", aspect="auto",
                    cmap="coolwarm", vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_xticks(range(n), [f"{x:g}" for x in sbp] if sbp else [str(i) for i in range(n)],
                  fontsize=7)
    ax.set_yticks(range(m), [f"{x:g}" for x in fbp] if fbp else [str(j) for j in range(m)],
                  fontsize=7)
    ax.set_xlabel("speed [rpm]" if sbp else "speed node", fontsize=8)
    ax.set_ylabel("fuel [mg/stroke]" if fbp else "fuel node", fontsize=8)
    for i in range(n):
        for j in range(m):
            v = values[i, j]
            ax.text(i, j, "–" if not np.isfinite(v) else f"{v:.1f}", ha="center",
                    va="center", fontsize=6)
    ax.set_title(title, fontsize=9)
    fig.colorbar(img, ax=ax, label="drift [ppm]", shrink=0.9)


def _decimate(s: Series, t0: int, max_points: int) -> tuple[FloatArray, FloatArray]:
    """Seconds since ``t0`` and values, thinned to about ``max_points`` (min/max kept).

    A value that is not finite (an invalid input sample), or beyond :data:`PLOT_LIMIT`, is
    a gap in the line.
    """
    t = (s.t_ns - t0).astype(np.float64) / NS_PER_S
    v = np.where(_drawable(s.values), s.values, np.nan)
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


def _title(name: str, custom: dict[str, str]) -> str:
    """The bag's name and, for a replayed bag, the parameters replay recorded in it."""
    try:
        params = dict(parse_json(custom[REPLAY_KEY], REPLAY_KEY).get("params", {}))
        return (f"{name}: a = {float(params['a']):.3f}, τ = {float(params['tau']):.2f} s, "
                f"σw²/σv² = {float(params['noise_ratio']):.3g}, "
                f"T = {float(params['sample_period']):g} s")
    except (KeyError, ValueError, TypeError, AttributeError):  # absent or not replay's
        return name


def build_figure(
    path: str | os.PathLike[str],
    *,
    title: str | None = None,
    name: str | None = None,
    max_points: int = 20_000,
    model_topic: str = MODEL_TOPIC,
    sensor_topic: str = SENSOR_TOPIC,
    truth_topic: str = TRUTH_TOPIC,
    time_from: str | None = None,
    time_to: str | None = None,
    source: str | None = None,
) -> Any:
    """The Figs. 7/8 panels of a replayed bag as a matplotlib Figure (close it after use).

    The time axis starts at the first input message (model, sensor or truth; the aligned
    estimate describes earlier times than it is computed at, so it does not set it), the
    recording's start, which the title gives as a UTC time. ``time_from``/``time_to``
    (``--from``/``--to``) show a window of it: seconds on that axis, or ISO 8601 times; the
    heat map is then the last map in the window. Raises :class:`InputError` for a window (or
    a bag) without a sensor sample, naming ``source`` (default ``path``).
    """
    plt = pyplot("plotting")
    series, custom, named, panel, t0, (w_lo, w_hi) = _read(
        path, model_topic, sensor_topic, truth_topic, (time_from, time_to), source)
    if "drift" not in series:
        if "drift" in named:  # replayed, but no step had a model value
            raise InputError(f"{name or path}: {_NO_STEPS}")
        raise InputError(f"{path}: no '{DRIFT_TOPIC}' topic: replay the bag first (or plot "
                         "the raw bag through 'drift-observer plot', which replays it in "
                         "memory)")
    fig, ax1, ax2, grid = _axes(plt, panel is not None)
    channels = _channels(named, custom)
    _draw_signals(ax1, series, t0, max_points, channels)
    _draw_drift(ax2, series, t0, max_points, channels)
    if time_from is not None or time_to is not None:
        ax2.set_xlim((w_lo - t0) / NS_PER_S if time_from is not None else None,
                     (w_hi - t0) / NS_PER_S if time_to is not None else None)
    if panel is not None:
        _map_row(fig, grid, panel, custom, t0)
    title = drawable(_title(name or Path(path).name, custom) if title is None else title, 200)
    title += f"\nrecording start (t = 0 s): {_iso_ms(t0)}"
    beyond = sum(int(np.count_nonzero(np.isfinite(x.values) & ~_drawable(x.values)))
                 for x in series.values())
    if beyond:
        title += f"\n({beyond} value(s) beyond ±{PLOT_LIMIT:.0e} ppm not drawn)"
    fig.suptitle(title, fontsize=10)
    with quiet_glyphs():
        fig.tight_layout()
    return fig


def _channels(roles: dict[str, str], custom: dict[str, str]) -> dict[str, tuple[str, str]]:
    """Role -> (channel, unit) for the legend: a converted recording's own channel name
    (:data:`~drift_observer.tools.conversion.SOURCE_KEY`) and unit
    (:data:`~drift_observer.tools.conversion.UNITS_KEY`), else the bag's topic and ppm; the
    outputs (estimate, drift, ...) are in the model's unit."""
    source = _json_object(custom, SOURCE_KEY).get("channels")
    channels = source if isinstance(source, dict) else {}
    units = _json_object(custom, UNITS_KEY)

    def lookup(table: dict[str, Any], topic: str) -> str | None:
        found = next((v for k, v in table.items() if same_topic(str(k), topic)), None)
        return found if isinstance(found, str) and found else None

    model_unit = lookup(units, roles.get("model", MODEL_TOPIC)) or "ppm"
    return {role: (drawable(lookup(channels, topic) or topic, 48),
                   drawable(lookup(units, topic) or model_unit, 16))
            for role, topic in roles.items()}


def _named(what: str, channels: dict[str, tuple[str, str]], role: str) -> str:
    """A legend entry: what the line is, its channel and unit."""
    channel, unit = channels[role]
    return f"{what}: {channel} [{unit}]"


def _json_object(custom: dict[str, str], key: str) -> dict[str, Any]:
    """custom_data ``key`` as a JSON object ({} when absent or not an object)."""
    with contextlib.suppress(KeyError, ValueError, TypeError, InputError):
        doc = parse_json(custom[key], key)
        if isinstance(doc, dict):
            return doc
    return {}


def _axes(plt: Any, with_map: bool) -> tuple[Any, Any, Any, Any]:
    """The figure, its signal and drift axes, and (with the map row) its grid."""
    if not with_map:
        fig, (ax1, ax2) = plt.subplots(
            2, 1, figsize=(11, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]}
        )
        return fig, ax1, ax2, None
    fig = plt.figure(figsize=(11, 10.5))
    grid = fig.add_gridspec(3, 2, height_ratios=[3, 1.4, 2.2])
    ax1 = fig.add_subplot(grid[0, :])
    ax2 = fig.add_subplot(grid[1, :], sharex=ax1)
    return fig, ax1, ax2, grid


#: The signals of the upper panel: role, label, line style (drawn in this order).
_SIGNAL_STYLES: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("model", "model m", {"color": "0.55", "lw": 0.8}),
    ("sensor", "sensor y", {"color": "tab:orange", "lw": 1.0}),
    ("estimate", "estimate m + θ̂ (real time)", {"color": "tab:blue", "lw": 0.9}),
    ("estimate_map", "map estimate m + Θ̂(n, m_f)", {"color": "tab:purple", "lw": 0.9}),
    ("aligned", "aligned estimate, eq. (26)", {"color": "tab:green", "lw": 1.2}),
    ("truth", "truth", {"color": "black", "lw": 1.0, "ls": "--", "zorder": 5}),
)


def _draw_signals(ax: Any, series: dict[str, Series], t0: int, max_points: int,
                  channels: dict[str, tuple[str, str]]) -> None:
    """Model, sensor, the estimates (eq. 26's aligned one among them) and the truth, each
    labelled with its channel and unit."""
    for role, label, kw in _SIGNAL_STYLES:
        if role in series and series[role].t_ns.size:
            t, v = _decimate(series[role], t0, max_points)
            ax.plot(t, v, label=_named(label, channels, role), gid=role, **kw)
    ax.set_ylabel(f"NOx [{channels['model'][1]}]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), fontsize=7.5, ncol=3,
              frameon=False)


def _draw_drift(ax: Any, series: dict[str, Series], t0: int, max_points: int,
                channels: dict[str, tuple[str, str]]) -> None:
    """The drift θ̂, its ±2 std band where ``nox/drift_std`` has a value, the true drift."""
    t, v = _decimate(series["drift"], t0, max_points)
    ax.plot(t, v, color="tab:red", lw=1.2, label=_named("drift θ̂", channels, "drift"), gid="drift")
    std = series.get("drift_std")
    if std is not None and std.t_ns.size:
        # The band at the drift's steps that have a std (from the first sensor update on).
        d = series["drift"]
        i = np.searchsorted(d.t_ns, std.t_ns)
        ok = (i < d.t_ns.size) & (d.t_ns[np.minimum(i, d.t_ns.size - 1)] == std.t_ns)
        if bool(ok.any()):
            band = Series(std.t_ns[ok], d.values[i[ok]])
            tb, lo = _decimate(Series(band.t_ns, band.values - 2.0 * std.values[ok]), t0,
                               max_points)
            _, hi = _decimate(Series(band.t_ns, band.values + 2.0 * std.values[ok]), t0,
                              max_points)
            if lo.size == hi.size:
                ax.fill_between(tb, lo, hi, color="tab:red", alpha=0.15, lw=0,
                                label=_named("θ̂ ± 2 std", channels, "drift_std"))
    if "true_drift" in series and series["true_drift"].t_ns.size:
        t, v = _decimate(series["true_drift"], t0, max_points)
        ax.plot(t, v, color="black", lw=1.0, ls="--",
                label=_named("true drift", channels, "true_drift"), gid="true_drift")
    ax.axhline(0.0, color="0.7", lw=0.6)
    ax.set_ylabel(f"drift θ [{channels['drift'][1]}]")
    ax.set_xlabel("time since the recording's start [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def _map_row(fig: Any, grid: Any, panel: _MapPanel, custom: dict[str, str], t0: int) -> None:
    """The bottom row: the learned map and, when the bag records it, the true one beside it
    (without a true map the learned one has the row to itself)."""
    truth = _true_map(custom)
    true_vals = None
    if truth is not None:
        tm, duration = truth
        if tm.values.shape == panel.values.shape:
            true_vals = tm.at(duration)
    both = [panel.values] + ([true_vals] if true_vals is not None else [])
    fin = np.concatenate([x[np.isfinite(x)] for x in both])
    lim = float(np.max(np.abs(fin))) if fin.size else 1.0
    t_s = (panel.t_ns - t0) / NS_PER_S
    ax = fig.add_subplot(grid[2, 0] if true_vals is not None else grid[2, :])
    _heat_map(fig, ax, panel.values, panel.sbp, panel.fbp,
              f"learned drift map (at {t_s:.0f} s)", -lim, lim)
    if not bool(np.isfinite(panel.values).any()):
        ax.text(0.5, 0.5, nothing_learned(custom), transform=ax.transAxes, ha="center",
                va="center", fontsize=8, wrap=True,
                bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.9})
    if true_vals is not None:
        ax_t = fig.add_subplot(grid[2, 1])
        _heat_map(fig, ax_t, true_vals, panel.sbp, panel.fbp,
                  "true drift map (with ageing at the end)", -lim, lim)


def nothing_learned(custom: dict[str, str]) -> str:
    """Why a map has no learned node, from the counters replay records in its output
    (``drift_map.counters`` of :data:`~drift_observer.tools.replay.SUMMARY_KEY`, read
    generically: every non-zero counter, largest first)."""
    counters: dict[str, Any] = {}
    with contextlib.suppress(KeyError, ValueError, TypeError, AttributeError, InputError):
        counters = dict(parse_json(custom[SUMMARY_KEY], SUMMARY_KEY)["drift_map"]["counters"])
    shown = sorted(((k, v) for k, v in counters.items()
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and v),
                   key=lambda kv: (-float(kv[1]), kv[0]))
    if not shown:
        if counters:
            return "no node learned (every counter of the replay is zero)"
        return "no node learned (the bag records no replay counters)"
    lines = [f"{drawable(k.replace('_', ' '), 40)}: {v:g}" for k, v in shown[:6]]
    return "no node learned; the replay counted\n" + "\n".join(lines)


def plot_bag(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    title: str | None = None,
    name: str | None = None,
    max_points: int = 20_000,
    dpi: int = 120,
    model_topic: str = MODEL_TOPIC,
    sensor_topic: str = SENSOR_TOPIC,
    truth_topic: str = TRUTH_TOPIC,
    time_from: str | None = None,
    time_to: str | None = None,
    source: str | None = None,
) -> Path:
    """Draw :func:`build_figure` of a replayed bag into ``out`` (PNG, written atomically; an
    existing PNG is replaced, never the input nor anything that is not a ``.png`` file)."""
    target = check_output(out, [path], force=True, replaceable=file_with_suffix(".png"))
    plt = pyplot("plotting")
    fig = build_figure(path, title=title, name=name, max_points=max_points,
                       model_topic=model_topic, sensor_topic=sensor_topic,
                       truth_topic=truth_topic, time_from=time_from, time_to=time_to,
                       source=source)
    save_png(plt, fig, target, dpi)
    return target


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer plot``."""
    parser.add_argument("input", metavar="IN", help="replayed (or raw) bag, or an MDF4/MDF3 "
                        "or CSV recording (replayed in memory; see the channel options)")
    parser.add_argument("output", metavar="OUT.png", help="PNG file to write")
    parser.add_argument("--params", metavar="YAML", help="params for replaying a raw bag")
    parser.add_argument("--a", type=float, help="sensor pole (raw bag)")
    parser.add_argument("--tau", type=float, help="sensor delay, s (raw bag)")
    parser.add_argument("--noise-ratio", type=float, help="noise ratio (raw bag)")
    parser.add_argument("--title", help="figure title (default: bag name and parameters)")
    parser.add_argument("--force", action="store_true",
                        help="replace OUT.png if it exists and is a .png file; never an input")
    parser.add_argument("--from", dest="time_from", metavar="T",
                        help="show from T: seconds on the plot's time axis (from the first "
                        "input message), or an ISO 8601 time (no zone = UTC)")
    parser.add_argument("--to", dest="time_to", metavar="T",
                        help="show up to T (as --from); the heat map is the last map up to T")
    add_topic_arguments(parser, "ground truth, drawn if present")
    add_input_arguments(parser)


def _replay_in_memory(args: argparse.Namespace, bag: Path, tmpdir: str) -> Path:
    from .replay import replay_bag

    out = Path(tmpdir) / "replayed"
    params = ParamOptions.from_args(args).load_params()
    res = replay_bag(bag, out, params, model_topic=args.model_topic,
                     sensor_topic=args.sensor_topic, truth_topic=args.truth_topic)
    if res.steps == 0:
        raise InputError(f"{args.input}: {_NO_STEPS}")
    return out


def run(args: argparse.Namespace) -> int:
    """``drift-observer plot``."""
    pyplot("plotting")  # fail early, before any work, if matplotlib is missing
    if not str(args.output).lower().endswith(".png"):
        raise CliError(f"{args.output}: the output must be a .png file")
    inputs = [args.input, *([] if args.params is None else [args.params])]
    check_output(args.output, inputs, force=args.force, replaceable=file_with_suffix(".png"))
    topics: dict[str, Any] = {
        "model_topic": args.model_topic, "sensor_topic": args.sensor_topic,
        "truth_topic": args.truth_topic, "time_from": args.time_from, "time_to": args.time_to,
        "source": str(args.input)}
    with input_bag(args, "plot", hint="; the time window is --from/--to") as src:
        with open_bag(src) as bag:
            replayed = "drift" in {r for r, t in _roles(bag, args.model_topic,
                                                        args.sensor_topic,
                                                        args.truth_topic).items()
                                   if bag.has(t)}
        if replayed:
            plot_bag(src, args.output, title=args.title, name=Path(args.input).name, **topics)
        else:
            with tempfile.TemporaryDirectory(prefix="drift_observer_plot_") as tmp:
                bag_path = _replay_in_memory(args, src, tmp)
                plot_bag(bag_path, args.output, title=args.title,
                         name=f"{Path(args.input).name} (replayed)", **topics)
    print(f"wrote {args.output}")
    return 0
