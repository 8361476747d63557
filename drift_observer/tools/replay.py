"""``drift-observer replay IN OUT``: run the observer over a bag, offline, faster than real time.

Same estimator and the same sampling semantics as the live node: messages are stamped with
their log time and go through the one :class:`~drift_observer.core.sampling.Sampler` (step grid at
integer multiples of ``sample_period``, zero-order hold of the model, every sensor sample once
at its own log time, docs/mathematics.md), steps with no model value are skipped, and the
node's parameters come from its own params YAML. Outputs, as the node publishes them, each at
its time:

* ``nox/estimate`` at every valid model message: ``m + θ̂``, θ̂ after the last step at or
  before the message (``t_k <= t``: a model message stamped exactly ``t_k`` gets θ̂ₖ|ₖ, with
  every sensor sample stamped at or before it); an invalid model value has no estimate;
* ``nox/drift`` at every step ``t_k``: θ̂_k;
* ``nox/estimate_aligned`` (eq. 26) at ``t_k - d·sample_period``, the time it describes. The
  first ``d`` steps describe times before the recording started; those aligned values are
  not written (nor scored), so every output lies within the input's time span.

Topics: the inputs are ``--model-topic``/``--sensor-topic``/``--truth-topic`` (default
``nox/model``, ``nox/sensor``, ``nox/truth``), matched as
:meth:`~drift_observer.io.bags.Bag.resolve`
does (``x`` and ``/x`` alike, so bags from ``ros2 bag record`` work). The outputs are written in
the model topic's namespace (:func:`output_topics`): ``/nox/estimate`` etc. for ``nox/model``
and ``/nox/model``, ``/bench/nox/estimate`` for ``/bench/nox/model``; every topic of OUT is
named fully qualified (``/nox/model``, as ``ros2 bag record`` writes it).

No output value is ever NaN or infinite: like the node, replay publishes only finite values
(one that is not finite is counted in ``non_finite_outputs`` and not written).

OUT holds the input's Float64 topics plus these, in log-time order; outputs already in the
input (a replayed or recorded bag) are dropped and recomputed. Metrics against the truth
(when present) compare every value written to the truth at the time it describes
(zero-order hold of the truth messages). The bag is processed chunk by chunk (memory flat in
bag length) and written atomically; OUT may never be IN, inside it or hold it, and
``--force`` replaces only a bag (:func:`~drift_observer.io.outputs.check_output`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from ..core.drift_map import DriftMap
from ..core.params import Params
from ..core.pipeline import MapConfig
from ..core.topics import FUEL_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC, TRUTH_TOPIC
from ..errors import CliError, InputError, OutputError
from ..io.bags import FLOAT64_MULTI_ARRAY, Bag, BagWriter, open_bag
from ..io.outputs import check_output, file_with_suffix
from ..io.safe_read import is_same_file
from .inputs import add_input_arguments, input_bag, is_recording_path
from .options import add_topic_arguments
from .param_options import ParamOptions
from .progress import message_bar
from .replay_loop import MAP_PERIOD_S, ReplayRun, check_settings, load_start_map
from .replay_metrics import MAX_METRICS_SKIP_S, ErrorStats, ReplayResult
from .replay_topics import (
    ReplayTopics,
    extra_output_topics,
    output_topics,
    resolve_topics,
    same_topic,
)
from .report import to_json

__all__ = [
    "MAX_METRICS_SKIP_S",
    "REPLAY_KEY",
    "SUMMARY_KEY",
    "ErrorStats",
    "ReplayResult",
    "add_arguments",
    "extra_output_topics",
    "format_result",
    "output_topics",
    "replay_bag",
    "run",
    "same_topic",
]

#: custom_data key of the replay settings in OUT (JSON).
REPLAY_KEY = "drift_observer.tools.replay"
#: custom_data key of the replay's summary in OUT (strict JSON: ``drift_map`` as in
#: ``--json``, with the map's counters; what ``plot`` shows when the map learned nothing).
SUMMARY_KEY = "drift_observer.tools.replay.summary"


#: Why a field of the ``--json`` output is null when it is not finite.
NULL_REASONS = {
    "final_drift": "the drift estimate is not finite",
    "true_final_drift": "the bag's last true drift is not finite",
}



def replay_bag(
    bag_in: str | Path,
    bag_out: str | Path,
    params: Params,
    *,
    overwrite: bool = False,
    metrics_skip_s: float = 0.0,
    progress: TextIO | None = None,
    chunk_messages: int = 100_000,
    model_topic: str = MODEL_TOPIC,
    sensor_topic: str = SENSOR_TOPIC,
    truth_topic: str = TRUTH_TOPIC,
    drift_map: MapConfig | None = None,
    map_in: str | Path | None = None,
    map_out: str | Path | None = None,
    speed_topic: str = SPEED_TOPIC,
    fuel_topic: str = FUEL_TOPIC,
    map_period_s: float = MAP_PERIOD_S,
    inputs: Sequence[str | Path] = (),
) -> ReplayResult:
    """Replay ``bag_in`` through the observer, write ``bag_out``; see the module docstring.

    ``overwrite``: replace an existing ``bag_out`` if it is a bag (never the input, see
    :func:`~drift_observer.io.outputs.check_output`).
    ``chunk_messages``: input messages processed together (memory vs per-chunk overhead).
    ``model_topic``, ``sensor_topic``, ``truth_topic``: the input topics (``x`` matches
    ``/x``); the truth is optional (no metrics without it).
    ``drift_map``: run the drift map with this configuration (None: the parameters' if
    ``drift_map.enabled``, else no map), starting from the map file ``map_in`` (default the
    parameters' ``drift_map.file``; on the same grid) or empty, learning from ``speed_topic`` and
    ``fuel_topic``; the learned map is written to ``map_out`` (atomically; it may be
    ``map_in`` only with ``overwrite``) and to ``nox/drift_map`` every ``map_period_s`` of log
    time and at the end. ``inputs``: other files the run reads (the params file), which no
    output may replace. Every output path is checked before anything is written.

    Raises:
        InputError: bad settings (``metrics_skip_s``, a grid too fine for ``model_timeout``),
            topics, a ``map_in`` on another grid or corrupt; ``BagError``: an unreadable bag.
        OutputError: ``bag_out`` is (or holds, or is inside) the input, or exists and may not
            be replaced; the same for ``map_out``.
    """
    t_start = time.perf_counter()
    check_settings(params, metrics_skip_s)
    maps = _map_setup(params, drift_map, map_in, map_out, map_period_s, overwrite,
                      [bag_in, bag_out, *inputs])
    with open_bag(bag_in) as bag:
        check_output(bag_out, [bag_in, *inputs, *maps.files_in], overwrite)
        result = ReplayResult(str(bag_in), str(bag_out), params.as_dict(),
                              metrics_skip_s=metrics_skip_s)
        topics = resolve_topics(bag, model_topic, sensor_topic, truth_topic, result,
                                None if maps.cfg is None else (speed_topic, fuel_topic))
        with BagWriter(bag_out, overwrite=overwrite) as writer:
            _start_output(bag, bag_in, writer, topics, params, maps)
            run = ReplayRun(bag, writer, topics, params, result, maps.cfg, maps.start,
                            map_period_s)
            _write_messages(bag, run, writer, chunk_messages, progress)
        if maps.out is not None:  # the bag is complete: a failed replay keeps the old map
            run.save_map(maps.out)
    result.elapsed_s = time.perf_counter() - t_start
    return result


@dataclass(frozen=True)
class _Maps:
    """The drift map of one replay: its configuration (None: no map), the map file it starts
    from (``map_in`` or ``drift_map.file``), the map, and where the learned map goes."""

    cfg: MapConfig | None
    map_in: str | Path | None
    start: DriftMap | None
    out: Path | None

    @property
    def files_in(self) -> list[str | Path]:
        return [] if self.map_in is None else [self.map_in]


def _map_setup(params: Params, drift_map: MapConfig | None, map_in: str | Path | None,
               map_out: str | Path | None, map_period_s: float, overwrite: bool,
               others: Sequence[str | Path]) -> _Maps:
    """The drift map's configuration (the parameters' when ``drift_map.enabled``) and the map
    it starts from; map files without the map, a bad ``map_period_s``, a ``map_out`` that is
    one of ``others`` (the bags, the params file) or the map it starts from (without
    ``overwrite``) are refused."""
    if drift_map is None and params.drift_map_enabled:
        drift_map = MapConfig.from_params(params)
    if drift_map is None and (map_in is not None or map_out is not None):
        raise InputError("map_in / map_out need the drift map (enable it)")
    if not (0.0 < map_period_s < math.inf):
        raise InputError(f"map_period_s must be in (0, inf) s, got {map_period_s!r}")
    if drift_map is None:
        return _Maps(None, map_in, None, None)
    label = "map_in"
    if map_in is None and params.drift_map_file:  # the node's drift_map.file
        map_in, label = params.drift_map_file, "drift_map.file"
    start_map = load_start_map(drift_map, map_in, label)
    if map_out is not None:
        # Never an input (the params file, the bags); the map it starts from only with
        # ``overwrite`` (learning carried on in place, a deliberate choice).
        if map_in is not None and is_same_file(map_out, map_in) and not overwrite:
            raise OutputError(f"map_out {map_out} is {label} (not replaced without "
                              "--force)")
        check_output(map_out, others, overwrite,
                     replaceable=file_with_suffix(".yaml", ".yml"))
    return _Maps(drift_map, map_in, start_map, None if map_out is None else Path(map_out))


def _start_output(bag: Bag, bag_in: str | Path, writer: BagWriter, topics: ReplayTopics,
                  params: Params, maps: _Maps) -> None:
    """OUT's custom_data (the input's, and :data:`REPLAY_KEY`: the replay's settings, the
    input named ``bag_in``) and its topics, before any message."""
    for key, value in bag.custom_data.items():
        if key not in (REPLAY_KEY, SUMMARY_KEY):
            writer.set_custom_data(key, value)
    settings: dict[str, Any] = {
        "input": str(bag_in), "params": params.as_dict(),
        "topics": {"model": topics.model, "sensor": topics.sensor,
                   "truth": topics.truth,
                   "outputs": [*topics.outputs, topics.extra[0]]}}
    if maps.cfg is not None:
        settings["drift_map"] = {
            **maps.cfg.grid_dict(), "map_in": None if maps.map_in is None else str(maps.map_in),
            "speed": topics.speed, "fuel": topics.fuel,
            "outputs": list(topics.extra[1:]),
        }
    writer.set_custom_data(REPLAY_KEY, json.dumps(settings, sort_keys=True))
    for name in (*topics.inputs, *topics.outputs, topics.extra[0]):
        writer.add_topic(name)
    if maps.cfg is not None:
        writer.add_topic(topics.extra[1])
        writer.add_topic(topics.extra[2], FLOAT64_MULTI_ARRAY)


def _write_messages(bag: Bag, run: ReplayRun, writer: BagWriter, chunk_messages: int,
                    progress: TextIO | None) -> None:
    """Every chunk of the input through the loop (a bar on ``progress``), then the totals
    and the summary (:data:`SUMMARY_KEY`)."""
    bar = message_bar(progress, run.total)
    try:
        for chunk in bag.chunks(run.topics.inputs, min_messages=chunk_messages):
            before = run.done
            run.chunk(chunk)
            if bar is not None:
                bar.update(run.done - before)
        run.finish()
        writer.set_custom_data(SUMMARY_KEY, to_json({"drift_map": run.result.drift_map}))
    finally:
        if bar is not None:
            bar.close()


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer replay``."""
    p = parser
    p.add_argument("input", type=Path, metavar="IN",
                   help="input bag (directory or .mcap), or an MDF4/MDF3 or CSV bench recording "
                        "(converted on the fly, see the channel options)")
    p.add_argument("output", type=Path, metavar="OUT", help="output bag (directory or .mcap)")
    p.add_argument("--params", type=Path, metavar="YAML",
                   help="the node's params file (config/drift_observer.yaml format)")
    p.add_argument("--a", type=float, help="override the sensor pole a")
    p.add_argument("--tau", type=float, help="override the sensor delay tau (s)")
    p.add_argument("--noise-ratio", type=float, help="override noise_ratio")
    add_topic_arguments(p, "ground truth for the metrics, if the bag has it")
    p.add_argument("--metrics-skip", type=float, default=0.0, metavar="S",
                   help="leave the first S seconds out of the metrics (default 0)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--force", action="store_true",
                   help="replace OUT (and --map-out) if it exists and is a bag (a map file); "
                        "never an input")
    m = p.add_argument_group("drift map (docs/drift-map.md)")
    m.add_argument("--drift-map", action="store_true",
                   help="run the operating-point drift map (also on with drift_map.enabled "
                        "in --params, or with --map-in)")
    m.add_argument("--map-in", type=Path, metavar="MAP.yaml",
                   help="start from this map file (same grid as the parameters)")
    m.add_argument("--map-out", type=Path, metavar="MAP.yaml",
                   help="write the learned map here (may be --map-in, to update it)")
    m.add_argument("--speed-topic", default=SPEED_TOPIC, metavar="TOPIC",
                   help="engine speed input, rpm (default %(default)s)")
    m.add_argument("--fuel-topic", default=FUEL_TOPIC, metavar="TOPIC",
                   help="injected fuel mass input, mg/stroke (default %(default)s)")
    add_input_arguments(p)


def _num(x: float | int | None, width: int = 0, decimals: int = 3) -> str:
    """A number for the summary: fixed point up to 1e6, else 4 significant digits (a
    diverged or implausible value must not print as hundreds of digits); "-" for None."""
    if x is None:
        text = "-"
    elif math.isfinite(x) and abs(x) >= 1e6:
        text = format(x, f".{decimals + 1}g")
    else:
        text = format(x, f".{decimals}f")
    return text.rjust(width)


def format_result(res: ReplayResult) -> str:
    """Human-readable summary of a replay."""
    p = res.params
    lines = [
        f"replayed {res.input} -> {res.output} in {res.elapsed_s:.2f} s "
        f"({res.messages_in / max(res.elapsed_s, 1e-9):,.0f} msg/s)",
        f"  a={p['a']:g} tau={p['tau']:g} s noise_ratio={p['noise_ratio']:g} "
        f"sample_period={p['sample_period']:g} s",
        f"  messages in {res.messages_in}, out {res.messages_out}; steps {res.steps}, "
        f"sensor updates {res.sensor_updates}; rejected model {res.rejected_model}, "
        f"sensor {res.rejected_sensor}",
        f"  final drift {_num(res.final_drift)} ppm"
        + ("" if res.true_final_drift is None else f" (true {_num(res.true_final_drift)} ppm)"),
    ]
    if res.non_finite_outputs:
        lines.append(f"  not written: {res.non_finite_outputs} output value(s) that were not "
                     "finite")
    truth = res.truth_topic or TRUTH_TOPIC
    if res.metrics is None:
        lines.append(f"  no {truth} in the bag: no accuracy metrics")
    else:
        lines.append(f"  vs {truth:<16} RMSE ppm   mean err ppm        n")
        for name, st in res.metrics.items():
            d = st.as_dict()
            note = f"  ({d['not_available']})" if "not_available" in d else ""
            lines.append(
                f"  {name:<16} {_num(d['rmse'], 10)} {_num(d['mean_error'], 14)}"
                f" {d['n']:>8}{note}"
            )
    if res.final_drift_std is not None:
        cov = res.drift_std_coverage or {}
        share = cov.get("within_2_std")
        lines.append(f"  final drift_std {_num(res.final_drift_std)} ppm"
                     + ("" if share is None else
                        f"; |drift error| <= 2 std at {100.0 * share:.1f} % of {cov['n']} "
                        "steps"))
    dm = res.drift_map
    if dm is not None:
        c = dm["counters"]
        lines.append(
            f"  drift map {len(dm['speed_breakpoints'])} x {len(dm['fuel_breakpoints'])}: "
            f"{dm['status']}; steps learned from {c['learned_steps']}, without a sensor "
            f"sample {c['no_sensor_steps']}, invalid operating point {c['invalid_op_steps']}, "
            f"frozen {c['frozen_steps']}; estimates from the map {c['map_estimates']}, "
            f"fallback {c['fallback_estimates']}")
        err = dm.get("error_vs_true_map")
        if err is not None and err.get("rmse") is not None:
            lines.append(f"  learned map vs the true one: RMSE {err['rmse']:.3f} ppm at "
                         f"{err['learned_nodes']} of {err['visited_nodes']} visited nodes")
        if dm.get("map_out"):
            lines.append(f"  map written to {dm['map_out']}")
    if res.replaced_topics:
        lines.append("  recomputed (the input's old outputs dropped): "
                     f"{', '.join(res.replaced_topics)}")
    if res.skipped_topics:
        lines.append(f"  not copied (not std_msgs/Float64): {', '.join(res.skipped_topics)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``drift-observer replay``."""
    source = ParamOptions.from_args(args)
    params = source.load_params()
    if not (0.0 <= args.metrics_skip <= MAX_METRICS_SKIP_S):
        raise CliError(f"--metrics-skip must be in [0, {MAX_METRICS_SKIP_S:.3g}] s, got "
                       f"{args.metrics_skip!r}")
    progress = sys.stderr if sys.stderr.isatty() else None
    recording = is_recording_path(args.input)
    if recording:
        # The converted bag lives in a temporary folder: guard OUT against the recording itself.
        check_output(args.output, [args.input], args.force)
    map_cfg = source.map_config(params)
    with input_bag(args, "replay") as bag_in:
        res = replay_bag(
            bag_in, args.output, params, overwrite=args.force,
            metrics_skip_s=args.metrics_skip, progress=progress,
            model_topic=args.model_topic, sensor_topic=args.sensor_topic,
            truth_topic=args.truth_topic, drift_map=map_cfg, map_in=args.map_in,
            map_out=args.map_out, speed_topic=args.speed_topic, fuel_topic=args.fuel_topic,
            inputs=[] if args.params is None else [args.params],
        )
    if recording:
        res.input = str(args.input)
    print(to_json(res.as_dict(), NULL_REASONS) if args.json else format_result(res))
    return 0
