"""``drift-observer replay IN OUT``: run the observer over a bag, offline, faster than real time.

Same estimator and the same sampling semantics as the live node: messages are stamped with
their log time and go through the one :class:`~drift_observer.core.sampling.Sampler` (step grid at
integer multiples of ``sample_period``, zero-order hold of the model, every sensor sample once
at its own log time, DESIGN §12), steps with no model value are skipped, and the node's
parameters come from its own params YAML. Outputs, as the node publishes them, each at its
time:

* ``nox/estimate`` at every valid model message: ``m + θ̂``, θ̂ after the last step at or
  before the message (``t_k <= t``: a model message stamped exactly ``t_k`` gets θ̂ₖ|ₖ, with
  every sensor sample stamped at or before it, DESIGN §12); an invalid model value has no
  estimate;
* ``nox/drift`` at every step ``t_k``: θ̂_k;
* ``nox/estimate_aligned`` (eq. 26) at ``t_k - d·sample_period``, the time it describes. The
  first ``d`` steps describe times before the recording started; those aligned values are
  not written (nor scored), so every output lies within the input's time span.

Topics: the inputs are ``--model-topic``/``--sensor-topic``/``--truth-topic`` (default
``nox/model``, ``nox/sensor``, ``nox/truth``), matched as
:meth:`~drift_observer.io.bags.Bag.resolve`
does (``x`` and ``/x`` alike, so bags from ``ros2 bag record`` work). The outputs are written in
the model topic's namespace (:func:`output_topics`): ``nox/estimate`` etc. for ``nox/model``,
``/nox/estimate`` for ``/nox/model``, ``/bench/nox/estimate`` for ``/bench/nox/model``.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..core.drift_map import DriftMap, map_array
from ..core.params import Params
from ..core.pipeline import MapConfig, StepBatch, StepPipeline
from ..core.sampling import OperatingPointSampler, SampledSteps, Sampler
from ..core.topics import (
    ALIGNED_TOPIC,
    DRIFT_MAP_TOPIC,
    DRIFT_STD_TOPIC,
    DRIFT_TOPIC,
    ESTIMATE_MAP_TOPIC,
    ESTIMATE_TOPIC,
    FUEL_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    SPEED_TOPIC,
    TRUE_DRIFT_TOPIC,
    TRUTH_TOPIC,
)
from ..core.units import NS_PER_S, FloatArray, Int64Array
from ..errors import CliError, InputError, OutputError
from ..io.bags import (
    FLOAT64_MULTI_ARRAY,
    SCENARIO_KEY,
    Bag,
    BagChunk,
    BagWriter,
    Series,
    float64_multi_array,
    open_bag,
)
from ..io.map_file import load_map, save_map_yaml
from ..io.outputs import check_output, file_with_suffix
from ..io.params_file import load_params_yaml, value_error
from ..io.recording import check_time_ns
from ..io.safe_read import is_same_file, parse_json
from .inputs import add_input_arguments, input_bag, is_recording_path
from .map_metrics import map_error, true_map
from .options import add_topic_arguments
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
    "params_from_args",
    "replay_bag",
    "run",
    "same_topic",
]

#: custom_data key of the replay settings in OUT (JSON).
REPLAY_KEY = "drift_observer.tools.replay"
#: custom_data key of the replay's summary in OUT (strict JSON: ``drift_map`` as in
#: ``--json``, with the map's counters; what ``plot`` shows when the map learned nothing).
SUMMARY_KEY = "drift_observer.tools.replay.summary"
METRIC_STREAMS = ("model", "sensor", "estimate", "aligned")
#: Largest ``metrics_skip_s``: the int64 nanosecond range of a log time.
MAX_METRICS_SKIP_S = (2**63 - 1) / NS_PER_S
#: Log time (s) between two ``nox/drift_map`` messages replay writes (and one at the end).
MAP_PERIOD_S = 5.0
#: Most filter steps one Sampler.advance call may produce (memory per call); a chunk of the
#: bag that can produce more is stepped in slices (see _Replay._ends).
MAX_STEPS_PER_CALL = 1_000_000


@dataclass
class ErrorStats:
    """Running error statistics of one signal against the truth.

    Errors are accumulated scaled by the largest one seen (``scale``), so the sums cannot
    overflow however large the errors are: RMSE and mean stay finite for every finite error.
    A difference that is itself beyond the floating-point range (a value of 1e308 against a
    truth of -1e308) cannot be scored: it is counted in ``overflow`` and the statistics of
    this signal are then not available.
    """

    n: int = 0
    scale: float = 0.0
    sum: float = 0.0  # of err / scale
    sum_sq: float = 0.0  # of (err / scale)^2
    overflow: int = 0

    def add(self, values: FloatArray, truth: FloatArray) -> None:
        """Score ``values`` against ``truth`` (pairs where either has no value are skipped)."""
        both = np.isfinite(values) & np.isfinite(truth)
        with np.errstate(over="ignore"):  # a difference beyond the range: counted below
            err = values[both] - truth[both]
        fin = np.isfinite(err)
        self.overflow += int(err.size - np.count_nonzero(fin))
        e = err[fin]
        if e.size == 0:
            return
        big = float(np.max(np.abs(e)))
        if big > self.scale:
            if self.scale > 0.0:
                r = self.scale / big
                self.sum *= r
                self.sum_sq *= r * r
            self.scale = big
        if self.scale > 0.0:
            q = e / self.scale
            self.sum += float(q.sum())
            self.sum_sq += float(q @ q)
        self.n += int(e.size)

    def as_dict(self) -> dict[str, Any]:
        """``{"rmse", "mean_error", "n"}``; without them (None) ``"not_available"`` says why."""
        if self.overflow:
            return {"rmse": None, "mean_error": None, "n": self.n,
                    "not_available": f"{self.overflow} error(s) beyond the floating-point "
                                     "range"}
        if self.n == 0:
            return {"rmse": None, "mean_error": None, "n": 0, "not_available": "no samples"}
        return {
            "rmse": self.scale * math.sqrt(self.sum_sq / self.n),
            "mean_error": self.scale * (self.sum / self.n),
            "n": self.n,
        }


@dataclass
class ReplayResult:
    """What a replay computed (``as_dict`` is the ``--json`` output)."""

    input: str
    output: str
    params: dict[str, Any]
    messages_in: int = 0
    messages_out: int = 0
    steps: int = 0
    sensor_updates: int = 0
    rejected_model: int = 0
    rejected_sensor: int = 0
    non_finite_outputs: int = 0  # computed but not finite: not written
    final_drift: float | None = None
    true_final_drift: float | None = None
    metrics: dict[str, ErrorStats] | None = None
    metrics_skip_s: float = 0.0
    elapsed_s: float = 0.0
    skipped_topics: list[str] = field(default_factory=list)  # not std_msgs/Float64
    replaced_topics: list[str] = field(default_factory=list)  # old outputs, recomputed
    truth_topic: str | None = None  # as named in the input, if it has one
    final_drift_std: float | None = None
    #: ``nox/drift_std`` against the true drift (a bag with ``nox/true_drift``): the share of
    #: steps with ``|θ̂ - θ| <= 2 std`` (after ``metrics_skip_s``).
    drift_std_coverage: dict[str, Any] | None = None
    #: The drift map (None when it is off): grid, files, counters, coverage, and the learned
    #: map's error at the visited nodes when the bag carries the true map.
    drift_map: dict[str, Any] | None = None
    #: ``nox/drift`` as written (finite values): ``{"n", "mean", "min", "max"}`` (the fleet
    #: summary's drift columns); mean/min/max are None without a written value.
    drift_stats: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable dict."""
        return {
            "input": self.input,
            "output": self.output,
            "params": self.params,
            "messages_in": self.messages_in,
            "messages_out": self.messages_out,
            "steps": self.steps,
            "sensor_updates": self.sensor_updates,
            "rejected": {"model": self.rejected_model, "sensor": self.rejected_sensor},
            "non_finite_outputs": self.non_finite_outputs,
            "final_drift": self.final_drift,
            "true_final_drift": self.true_final_drift,
            "metrics": None
            if self.metrics is None
            else {k: v.as_dict() for k, v in self.metrics.items()},
            "metrics_skip_s": self.metrics_skip_s,
            "elapsed_s": self.elapsed_s,
            "skipped_topics": self.skipped_topics,
            "replaced_topics": self.replaced_topics,
            "truth_topic": self.truth_topic,
            "final_drift_std": self.final_drift_std,
            "drift_std_coverage": self.drift_std_coverage,
            "drift_map": self.drift_map,
            "drift_stats": self.drift_stats,
        }


#: Why a field of the ``--json`` output is null when it is not finite.
NULL_REASONS = {
    "final_drift": "the drift estimate is not finite",
    "true_final_drift": "the bag's last true drift is not finite",
}


class _Buffer:
    """Time-ordered (t, v) pairs waiting for something later (truth, steps)."""

    def __init__(self) -> None:
        self.t: Int64Array = np.empty(0, np.int64)
        self.v: FloatArray = np.empty(0, np.float64)

    def add(self, t: Int64Array, v: FloatArray) -> None:
        if t.size:
            self.t = np.concatenate((self.t, t)) if self.t.size else t
            self.v = np.concatenate((self.v, v)) if self.v.size else v

    def take(self, before: int | None) -> tuple[Int64Array, FloatArray]:
        """Remove and return the pairs stamped ``< before`` (all if None)."""
        cut = self.t.size if before is None else int(np.searchsorted(self.t, before, "left"))
        t, v = self.t[:cut], self.v[:cut]
        self.t, self.v = self.t[cut:], self.v[cut:]
        return t, v

    def first(self) -> int | None:
        return int(self.t[0]) if self.t.size else None


class _Truth:
    """Zero-order hold of the truth messages, for times whose truth is complete."""

    def __init__(self) -> None:
        self.buf = _Buffer()

    def at(self, t: Int64Array) -> FloatArray:
        if t.size == 0:
            return np.empty(0)
        idx = np.searchsorted(self.buf.t, t, side="right") - 1
        vals = self.buf.v[np.maximum(idx, 0)] if self.buf.t.size else np.full(t.size, np.nan)
        out: FloatArray = np.where(idx >= 0, vals, np.nan)
        return out

    def forget_before(self, t: int) -> None:
        """Keep what a query at ``>= t`` can still need (the last message at or before t)."""
        keep = int(np.searchsorted(self.buf.t, t, side="right")) - 1
        if keep > 0:
            self.buf.t, self.buf.v = self.buf.t[keep:], self.buf.v[keep:]


def _progress(out: TextIO, done: int, total: int, t0: float) -> None:
    frac = done / total if total else 1.0
    width = 30
    bar = "#" * int(frac * width)
    rate = done / max(time.perf_counter() - t0, 1e-9)
    out.write(f"\rreplay [{bar:<{width}}] {frac:6.1%} {done}/{total} msgs {rate:,.0f} msg/s")
    out.flush()


def same_topic(a: str, b: str) -> bool:
    """``x`` and ``/x`` are the same topic (see :meth:`~drift_observer.io.bags.Bag.resolve`)."""
    return a == b or a.lstrip("/") == b.lstrip("/")


def _namespace(model_topic: str) -> str:
    tail = MODEL_TOPIC
    if model_topic == tail or model_topic.endswith("/" + tail):
        return model_topic[: -len(tail)]
    return "/" if model_topic.startswith("/") else ""


def output_topics(model_topic: str) -> tuple[str, str, str]:
    """Names of the estimate, drift and aligned-estimate outputs for a bag whose model topic
    is named ``model_topic``: the node's ``nox/estimate``, ``nox/drift``,
    ``nox/estimate_aligned`` in the model topic's namespace (``/bench/nox/model`` ->
    ``/bench/nox/estimate``; another model name: absolute iff it is)."""
    ns = _namespace(model_topic)
    return (ns + ESTIMATE_TOPIC, ns + DRIFT_TOPIC, ns + ALIGNED_TOPIC)


def extra_output_topics(model_topic: str) -> tuple[str, str, str]:
    """``nox/drift_std``, ``nox/estimate_map`` and ``nox/drift_map`` in the same namespace as
    :func:`output_topics`."""
    ns = _namespace(model_topic)
    return (ns + DRIFT_STD_TOPIC, ns + ESTIMATE_MAP_TOPIC, ns + DRIFT_MAP_TOPIC)


@dataclass(frozen=True)
class _Topics:
    """The topics of one replay, as named in the input bag (outputs: as written)."""

    model: str
    sensor: str
    truth: str | None
    true_drift: str | None
    outputs: tuple[str, str, str]  # estimate, drift, aligned
    extra: tuple[str, str, str]  # drift_std, estimate_map, drift_map
    inputs: list[str]  # Float64 topics copied to OUT
    speed: str | None  # with the map
    fuel: str | None


def _topics(bag: Bag, model: str, sensor: str, truth: str, result: ReplayResult,
            engine: tuple[str, str] | None) -> _Topics:
    """The input and output topics; ``engine``: the speed and fuel topics the map needs."""
    bag.require([model, sensor, *(engine or ())])
    m = bag.resolve(model)
    s = bag.resolve(sensor)
    assert m is not None and s is not None
    outputs = output_topics(m)
    extra = extra_output_topics(m)
    written = (*outputs, extra[0], *((extra[1],) if engine else ()))
    sp = fu = None
    if engine is not None:
        sp, fu = bag.resolve(engine[0]), bag.resolve(engine[1])
    for role, name in (("model", m), ("sensor", s), ("speed", sp), ("fuel", fu)):
        if name is not None and any(same_topic(name, o) for o in (*outputs, *extra)):
            raise InputError(f"{bag.path}: the {role} topic '{name}' is an output topic of "
                             "replay; name the input topics (model_topic, sensor_topic, "
                             "speed_topic, fuel_topic)")
    floats = bag.float64_topics()
    old = [t for t in floats if any(same_topic(t, o) for o in written)]
    result.replaced_topics = sorted(old)
    # An old map (a replayed bag) is recomputed when the map is on, else not copied.
    dropped = {t for t in bag.topics if same_topic(t, extra[2])} if engine else set()
    result.replaced_topics += sorted(dropped)
    result.skipped_topics = sorted(t for t in bag.topics if t not in floats and t not in dropped)
    inputs = [t for t in floats if t not in old]
    tr = bag.resolve(truth) if bag.has(truth) else None
    td = bag.resolve(TRUE_DRIFT_TOPIC) if bag.has(TRUE_DRIFT_TOPIC) else None
    result.truth_topic = tr
    return _Topics(m, s, tr, td, outputs, extra, inputs, sp, fu)


def _check_settings(params: Params, metrics_skip_s: float) -> None:
    """Refuse settings replay cannot run before anything is read or written."""
    if not (0.0 <= metrics_skip_s <= MAX_METRICS_SKIP_S):
        raise InputError(f"metrics_skip_s must be in [0, {MAX_METRICS_SKIP_S:.3g}] s (the "
                         f"range of a log time), got {metrics_skip_s!r}")
    per_message = _steps_per_model_message(params)
    if per_message > MAX_STEPS_PER_CALL:
        raise InputError(
            f"model_timeout {params.model_timeout:g} s spans {per_message:.3g} steps of "
            f"sample_period {params.sample_period:g} s; replay holds at most "
            f"{MAX_STEPS_PER_CALL:.0e} steps per model message: use a longer sample_period "
            "or a shorter model_timeout"
        )


def _steps_per_model_message(params: Params) -> int:
    """Most steps one model message can give a value to (its ``model_timeout``)."""
    period_ns = max(1, round(params.sample_period * NS_PER_S))
    return round(params.model_timeout * NS_PER_S) // period_ns + 1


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
            topics, a ``map_in`` on another grid or corrupt;
            :class:`~drift_observer.io.bags.BagError` for a bag that cannot be read.
        OutputError: ``bag_out`` is (or holds, or is inside) the input, or exists and may not
            be replaced; the same for ``map_out``.
    """
    t_start = time.perf_counter()
    _check_settings(params, metrics_skip_s)
    if drift_map is None and params.drift_map_enabled:
        drift_map = MapConfig.from_params(params)
    if drift_map is None and (map_in is not None or map_out is not None):
        raise InputError("map_in / map_out need the drift map (enable it)")
    if not (0.0 < map_period_s < math.inf):
        raise InputError(f"map_period_s must be in (0, inf) s, got {map_period_s!r}")
    start_map = None
    if drift_map is not None:
        label = "map_in"
        if map_in is None and params.drift_map_file:  # the node's drift_map.file
            map_in, label = params.drift_map_file, "drift_map.file"
        start_map = _load_map(drift_map, map_in, label)
        if map_out is not None:
            # Never an input (the params file, the bags); the map it starts from only with
            # ``overwrite`` (learning carried on in place, a deliberate choice).
            if map_in is not None and is_same_file(map_out, map_in) and not overwrite:
                raise OutputError(f"map_out {map_out} is {label} (not replaced without "
                                  "--force)")
            check_output(map_out, [bag_in, bag_out, *inputs], overwrite,
                         replaceable=file_with_suffix(".yaml", ".yml"))
    with open_bag(bag_in) as bag:
        check_output(bag_out, [bag_in, *inputs, *([] if map_in is None else [map_in])],
                     overwrite)
        result = ReplayResult(str(bag_in), str(bag_out), params.as_dict())
        result.metrics_skip_s = metrics_skip_s
        engine = (speed_topic, fuel_topic) if drift_map is not None else None
        topics = _topics(bag, model_topic, sensor_topic, truth_topic, result, engine)
        with BagWriter(bag_out, overwrite=overwrite) as writer:
            for key, value in bag.custom_data.items():
                if key not in (REPLAY_KEY, SUMMARY_KEY):
                    writer.set_custom_data(key, value)
            settings: dict[str, Any] = {
                "input": str(bag_in), "params": params.as_dict(),
                "topics": {"model": topics.model, "sensor": topics.sensor,
                           "truth": topics.truth,
                           "outputs": [*topics.outputs, topics.extra[0]]}}
            if drift_map is not None:
                settings["drift_map"] = {
                    **drift_map.grid_dict(), "map_in": None if map_in is None else str(map_in),
                    "speed": topics.speed, "fuel": topics.fuel,
                    "outputs": list(topics.extra[1:]),
                }
            writer.set_custom_data(REPLAY_KEY, json.dumps(settings, sort_keys=True))
            for name in (*topics.inputs, *topics.outputs, topics.extra[0]):
                writer.add_topic(name)
            if drift_map is not None:
                writer.add_topic(topics.extra[1])
                writer.add_topic(topics.extra[2], FLOAT64_MULTI_ARRAY)
            run = _Replay(bag, writer, topics, params, result, drift_map, start_map,
                          map_period_s)
            for chunk in bag.chunks(topics.inputs, min_messages=chunk_messages):
                run.chunk(chunk)
                if progress is not None:
                    _progress(progress, run.done, run.total, t_start)
            run.finish()
            writer.set_custom_data(SUMMARY_KEY, to_json({"drift_map": result.drift_map}))
            if progress is not None:
                progress.write("\n")
        # The bag is complete: only now the map file (a failed replay leaves the old one).
        if drift_map is not None and map_out is not None:
            run.save_map(Path(map_out))
    result.elapsed_s = time.perf_counter() - t_start
    return result


def _load_map(cfg: MapConfig, map_in: str | Path | None, label: str = "map_in") -> DriftMap:
    """The map to start from: ``map_in`` (refused with the reason, named ``label``, if it is
    on another grid or corrupt) or an empty one."""
    if map_in is None:
        return cfg.new_map()
    try:
        return load_map(cfg, map_in)
    except ValueError as exc:
        raise InputError(f"{label}: {exc}") from None
    except OSError as exc:
        raise InputError(f"{label} {map_in}: cannot read: {exc.strerror or exc}") from None


def _sampler_for(params: Params) -> Sampler:
    """The node's step grid for ``params``."""
    return Sampler(params.sample_period, params.sensor_timeout, params.model_timeout,
                   params.valid_range)


def _finite(t: Int64Array, v: FloatArray) -> tuple[Series, int]:
    """The finite values of a computed output (what is written) and how many were not."""
    ok = np.isfinite(v)
    if bool(ok.all()):
        return Series(t, v), 0
    return Series(t[ok], v[ok]), int(ok.size - np.count_nonzero(ok))


class _Extremes:
    """Count, mean, min and max of the finite values seen (mean by a scaled running sum, as
    :class:`ErrorStats` does, so it cannot overflow)."""

    def __init__(self) -> None:
        self.stats = ErrorStats()
        self.lo = math.inf
        self.hi = -math.inf

    def add(self, values: FloatArray) -> None:
        if values.size:
            self.stats.add(values, np.zeros(values.size))
            self.lo = min(self.lo, float(values.min()))
            self.hi = max(self.hi, float(values.max()))

    def as_dict(self) -> dict[str, Any]:
        d = self.stats.as_dict()
        n = int(d["n"])
        return {"n": n, "mean": d["mean_error"],
                "min": self.lo if n else None, "max": self.hi if n else None}


class _Coverage:
    """Share of steps whose drift error lies within ±2 ``nox/drift_std``."""

    def __init__(self) -> None:
        self.n = 0
        self.inside = 0

    def add(self, err: FloatArray, std: FloatArray) -> None:
        ok = np.isfinite(err) & np.isfinite(std)
        self.n += int(np.count_nonzero(ok))
        self.inside += int(np.count_nonzero(np.abs(err[ok]) <= 2.0 * std[ok]))

    def as_dict(self) -> dict[str, Any]:
        share = self.inside / self.n if self.n else None
        return {"within_2_std": share, "n": self.n}


class _Replay:
    """One replay, chunk by chunk: the sampler's steps through the one
    :class:`~drift_observer.core.pipeline.StepPipeline` (the node's), the outputs written as
    the node publishes them, and the metrics against the truth.

    The step path (:meth:`_step`) turns the steps of one :meth:`Sampler.advance` call into
    the output series by topic; an output is written only where it is finite, as the node
    publishes no NaN/inf.
    """

    def __init__(self, bag: Bag, writer: BagWriter, topics: _Topics, params: Params,
                 result: ReplayResult, map_cfg: MapConfig | None, start_map: DriftMap | None,
                 map_period_s: float) -> None:
        self.bag, self.writer, self.topics, self.result = bag, writer, topics, result
        self.sampler = _sampler_for(params)
        self.pipe = StepPipeline.from_params(
            params, drift_map=start_map,
            map_options=None if map_cfg is None else map_cfg.options)
        self.pipe.hold = params.hold_drift
        self.obs = self.pipe.observer
        self.map_cfg = map_cfg
        self.ops = None if map_cfg is None else OperatingPointSampler(map_cfg.op_timeout)
        self.map_period_ns = round(map_period_s * NS_PER_S)
        self.next_map_ns: int | None = None  # stamp of the next nox/drift_map snapshot
        self.last_map_ns: int | None = None
        self.period_ns = round(params.sample_period * NS_PER_S)
        self.shift_ns = params.delay_steps * self.period_ns  # aligned values: t_k - d*T
        self.per_message = _steps_per_model_message(params)
        self.truth = _Truth()
        has_truth = topics.truth is not None
        streams = METRIC_STREAMS + (("estimate_map",) if map_cfg is not None else ())
        self.stats = {k: ErrorStats() for k in streams} if has_truth else None
        self.pending = {k: _Buffer() for k in streams}  # values waiting for truth
        self.model_wait = _Buffer()  # model messages waiting for the steps before them
        # Drift and its std at the steps, waiting for the true drift (if the bag has it).
        self.true_drift = _Truth()
        self.coverage = _Coverage() if topics.true_drift is not None else None
        self.std_wait = _Buffer()
        self.err_wait = _Buffer()
        skip_ns = round(result.metrics_skip_s * NS_PER_S)
        self.skip_before = min(bag.start_ns + skip_ns, 2**63 - 1)
        self.total = sum(bag.topics[t].count for t in topics.inputs)
        self.done = 0
        self.last_in = bag.start_ns
        self.true_drift_last: float | None = None
        self.last_step_ns: int | None = None
        self.drift_acc = _Extremes()

    # ----------------------------------------------------------------- per chunk

    def chunk(self, chunk: BagChunk) -> None:
        """Feed one chunk of input messages and run every step it completes."""
        names = self.topics
        empty = Series(np.empty(0, np.int64), np.empty(0))
        m = chunk.series.get(names.model, empty)
        s = chunk.series.get(names.sensor, empty)
        self.sampler.extend(m.t_ns, m.values, s.t_ns, s.values)
        if self.ops is not None:
            sp = chunk.series.get(names.speed or "", empty)
            fu = chunk.series.get(names.fuel or "", empty)
            self.ops.extend(sp.t_ns, sp.values, fu.t_ns, fu.values)
        for ser in chunk.series.values():
            if ser.t_ns.size:
                self.last_in = max(self.last_in, int(ser.t_ns[-1]))
                self.done += ser.t_ns.size
        self.model_wait.add(m.t_ns, m.values)
        if self.stats is not None:
            tr = None if names.truth is None else chunk.series.get(names.truth)
            if tr is not None:
                self.truth.buf.add(tr.t_ns, tr.values)
            self.pending["model"].add(m.t_ns, m.values)
            self.pending["sensor"].add(s.t_ns, s.values)
        td = None if names.true_drift is None else chunk.series.get(names.true_drift)
        if td is not None and td.t_ns.size:
            self.true_drift_last = float(td.values[-1])
            self.true_drift.buf.add(td.t_ns, td.values)
        w = chunk.watermark_ns
        inputs = {k: v for k, v in chunk.series.items() if k in names.inputs}
        for now, inclusive in self._ends(m.t_ns, w):
            self._step(now, inclusive, w, inputs)
            inputs = {}  # queued with the first slice
        if self.stats is not None and w is not None:
            # Later queries: the pending values, and aligned times >= w - d*T.
            firsts = [f for f in (b.first() for b in self.pending.values()) if f is not None]
            self.truth.forget_before(min([*firsts, w - self.shift_ns - self.period_ns]))
        if self.coverage is not None:
            self._score_std(w)

    def _ends(self, model_t: Int64Array, w: int | None) -> list[tuple[int, bool]]:
        """``(now, inclusive)`` of the advance calls for this chunk: up to the watermark (all
        steps before it; on the last chunk every step up to the last message). A chunk whose
        model messages can give more than :data:`MAX_STEPS_PER_CALL` steps (a very fine
        grid) is stepped in slices that end at every k-th model message, so memory stays
        bounded by the slice and the number of calls by the messages."""
        last: tuple[int, bool] = (self.last_in, True) if w is None else (w, False)
        if (model_t.size + 1) * self.per_message <= MAX_STEPS_PER_CALL:
            return [last]
        k = max(1, MAX_STEPS_PER_CALL // self.per_message - 1)
        cuts = [int(t) for t in model_t[k - 1 :: k].tolist() if t < last[0]]
        return [(t, True) for t in cuts] + [last]

    def _step(self, now: int, inclusive: bool, w: int | None,
              inputs: dict[str, Series]) -> None:
        """Run the steps due at ``now``; write the outputs and score them."""
        steps = self.sampler.advance(now, inclusive=inclusive)
        batch = self._run(steps)
        outputs = self._step_outputs(batch)
        # Model messages all of whose steps are done: up to now (inclusive) or before it.
        before = None if (w is None and now == self.last_in) else now + int(inclusive)
        est, est_map = self._estimates(before, batch)
        estimate_topic = self.topics.outputs[0]
        series = {**inputs, **outputs, estimate_topic: est}
        if est_map is not None:
            series[self.topics.extra[1]] = est_map
        for topic in (*self.topics.outputs, *self.topics.extra[:2]):
            if topic in series:
                series[topic], bad = _finite(series[topic].t_ns, series[topic].values)
                if topic != self.topics.extra[0]:  # drift_std is NaN (unknown) by design
                    self.result.non_finite_outputs += bad  # before the first sensor update
        self.drift_acc.add(series[self.topics.outputs[1]].values)
        if before is None and self.last_step_ns is not None:
            self._write_map(self.last_step_ns)  # the end: the final map, at the last step
        # Every later message is stamped >= now (later aligned values: >= now - d*T).
        upto = None if before is None else now - self.shift_ns
        self.writer.write(series, upto_ns=upto)
        self.result.messages_out += sum(x.t_ns.size for x in series.values())
        if self.stats is not None:
            self.pending["estimate"].add(series[estimate_topic].t_ns,
                                         series[estimate_topic].values)
            aligned = series[self.topics.outputs[2]]
            self.pending["aligned"].add(aligned.t_ns, aligned.values)
            if est_map is not None:
                em = series[self.topics.extra[1]]
                self.pending["estimate_map"].add(em.t_ns, em.values)
            self._score(w)

    def _run(self, steps: SampledSteps) -> StepBatch:
        """The steps through the pipeline; with the map, ``nox/drift_map`` snapshots every
        ``map_period_s`` of log time (each at the first grid time at or after its time,
        the map as it is after the steps up to it)."""
        speed = fuel = None
        snaps: list[int] = []
        if self.ops is not None and steps.t_ns.size:
            speed, fuel = self.ops.hold(steps.t_ns)
            t = steps.t_ns
            if self.next_map_ns is None:
                self.next_map_ns = int(t[0]) + self.map_period_ns
            while True:
                k = int(np.searchsorted(t, self.next_map_ns, side="left"))
                if k >= t.size:
                    break
                snaps.append(int(t[k]))
                self.next_map_ns = max(self.next_map_ns + self.map_period_ns,
                                       int(t[k]) + self.period_ns)
        batch = self.pipe.run_steps(steps.t_ns, steps.model, steps.sensor, speed, fuel,
                                    snapshot_ns=snaps, samples=steps.samples)
        for snap in batch.snapshots:
            self._queue_map(snap.t_ns, snap.dims, snap.data)
        return batch

    def _write_map(self, t_ns: int) -> None:
        """Queue ``nox/drift_map`` (the map as it is now) stamped ``t_ns``."""
        lr = self.pipe.learner
        if lr is not None:
            self._queue_map(t_ns, *map_array(lr.map))

    def _queue_map(self, t_ns: int, dims: Sequence[tuple[str, int, int]],
                   data: Sequence[float]) -> None:
        if self.last_map_ns is not None and t_ns <= self.last_map_ns:
            return
        self.writer.write_messages(self.topics.extra[2], [t_ns],
                                   [float64_multi_array(dims, data)])
        self.last_map_ns = t_ns
        self.result.messages_out += 1

    def _step_outputs(self, batch: StepBatch) -> dict[str, Series]:
        """``nox/drift`` and ``nox/drift_std`` at ``t_k``, ``nox/estimate_aligned`` (eq. 26) at
        ``t_k - d*T``, the latter only for times within the recording."""
        step_t = batch.t_ns
        if step_t.size:
            self.last_step_ns = int(step_t[-1])
        aligned_t = step_t - self.shift_ns
        inside = aligned_t >= self.bag.start_ns  # the first d steps describe earlier times
        _, drift_topic, aligned_topic = self.topics.outputs
        if self.coverage is not None:
            self.std_wait.add(step_t, batch.drift_std)
            self.err_wait.add(step_t, batch.drift)
        return {drift_topic: Series(step_t, batch.drift),
                aligned_topic: Series(aligned_t[inside], batch.aligned[inside]),
                self.topics.extra[0]: Series(step_t, batch.drift_std)}

    def _estimates(self, before: int | None, batch: StepBatch) -> tuple[Series, Series | None]:
        """``m + θ̂`` (and, with the map, ``m + Θ̂`` or its fallback) of each valid model
        message stamped ``< before`` (all if None), from the state after the last step at or
        before it (:meth:`StepPipeline.estimates`). An invalid model value has no estimate:
        the node publishes none for it."""
        et, ev = self.model_wait.take(before)
        valid = self.sampler.plausible_mask(ev)  # the node's rule: no estimate for no sample
        et, ev = et[valid], ev[valid]
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite: not written
            est, est_map = self.pipe.estimates(batch, et, ev)
        return Series(et, est), (Series(et, est_map) if self.pipe.map_enabled else None)

    def _score(self, w: int | None) -> None:
        """Score the values whose truth is complete (stamped before the watermark)."""
        assert self.stats is not None
        for name, buf in self.pending.items():
            t, v = buf.take(w)
            keep = t >= self.skip_before
            self.stats[name].add(v[keep], self.truth.at(t[keep]))

    def _score_std(self, w: int | None) -> None:
        """Coverage of ``nox/drift_std`` at the steps whose true drift is complete."""
        assert self.coverage is not None
        t, std = self.std_wait.take(w)
        _, drift = self.err_wait.take(w)
        keep = t >= self.skip_before
        with np.errstate(over="ignore", invalid="ignore"):
            err = drift[keep] - self.true_drift.at(t[keep])
        self.coverage.add(err, std[keep])
        if w is not None:
            self.true_drift.forget_before(w)

    def finish(self) -> None:
        """Fill in the result's totals (the last map snapshot at the last step)."""
        c = self.sampler.counters
        r = self.result
        r.messages_in = self.done
        r.steps = self.obs.steps
        r.sensor_updates = self.obs.updates
        r.rejected_model = c.rejected_model
        r.rejected_sensor = c.rejected_sensor
        r.true_final_drift = self.true_drift_last
        r.metrics = self.stats
        theta = self.obs.drift
        r.final_drift = theta if math.isfinite(theta) else None
        std = self.pipe.drift_std.value
        r.final_drift_std = std if math.isfinite(std) else None
        r.drift_stats = self.drift_acc.as_dict()
        if self.coverage is not None:
            r.drift_std_coverage = self.coverage.as_dict()
        lr = self.pipe.learner
        if lr is not None and self.map_cfg is not None:
            assert self.ops is not None
            m = lr.map
            info: dict[str, Any] = {
                **self.map_cfg.grid_dict(),
                "coverage": m.coverage,
                "learned_nodes": int(np.count_nonzero(m.learned)),
                "counters": lr.counters,
                "status": lr.status(),
                "learner": {"block_steps": lr.block_steps, "a": lr.a,
                            "delay_steps": lr.delay_steps},
                "speed_msgs": self.ops.speed_msgs, "fuel_msgs": self.ops.fuel_msgs,
                "rejected_speed": self.ops.rejected_speed,
                "rejected_fuel": self.ops.rejected_fuel,
                "map_out": None, "error_vs_true_map": None,
            }
            tm = true_map(read_scenario_of(self.bag))
            if tm is not None and self.last_step_ns is not None:
                sc = read_scenario_of(self.bag) or {}
                start = check_time_ns(sc.get("start_ns", self.bag.start_ns),
                                      f"{self.bag.path}: custom_data scenario 'start_ns'")
                info["error_vs_true_map"] = map_error(
                    m, tm, (self.last_step_ns - start) / NS_PER_S).as_dict()
            r.drift_map = info

    def save_map(self, path: Path) -> None:
        """Write the learned map to ``path`` (atomically)."""
        lr = self.pipe.learner
        assert lr is not None
        try:
            save_map_yaml(path, lr.map)
        except OSError as exc:
            raise OutputError(f"map_out {path}: cannot write: {exc.strerror or exc}") from None
        if self.result.drift_map is not None:
            self.result.drift_map["map_out"] = str(path)


def read_scenario_of(bag: Bag) -> dict[str, Any] | None:
    """The scenario a synthetic bag records in its custom_data, or None."""
    text = bag.custom_data.get(SCENARIO_KEY)
    if text is None:
        return None
    try:
        doc = parse_json(text, SCENARIO_KEY)  # depth, size and integers capped
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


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


def map_config_from_args(args: argparse.Namespace, params: Params) -> MapConfig | None:
    """The drift map's configuration if it is on (``drift_map.enabled``, ``--drift-map`` or
    ``--map-in``), from the parameters; else None (``--map-out`` alone is an error)."""
    on = params.drift_map_enabled or args.drift_map or args.map_in is not None
    if not on:
        if args.map_out is not None:
            raise CliError("--map-out needs the drift map: add --drift-map (or --map-in, or "
                           "drift_map.enabled: true in --params)")
        return None
    return MapConfig.from_params(params)


def params_from_args(args: argparse.Namespace) -> Params:
    """``--params YAML`` overridden by ``--a/--tau/--noise-ratio``, validated.

    Raises:
        InputError: a value outside its domain (naming the parameter); a params file that
            cannot be read raises what :func:`~drift_observer.io.params_file.load_params_yaml`
            raises.
    """
    values: dict[str, Any] = {}
    if args.params is not None:
        values.update(load_params_yaml(args.params))
    from_file = dict(values)
    for name, arg in (("a", args.a), ("tau", args.tau), ("noise_ratio", args.noise_ratio)):
        if arg is not None:
            values[name] = arg
            from_file.pop(name, None)
    try:
        return Params.create(**values)
    except ValueError as exc:
        raise value_error(exc, args.params, from_file) from None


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
    params = params_from_args(args)
    if not (0.0 <= args.metrics_skip <= MAX_METRICS_SKIP_S):
        raise CliError(f"--metrics-skip must be in [0, {MAX_METRICS_SKIP_S:.3g}] s, got "
                       f"{args.metrics_skip!r}")
    progress = sys.stderr if sys.stderr.isatty() else None
    recording = is_recording_path(args.input)
    if recording:
        # The converted bag lives in a temporary folder: guard OUT against the recording itself.
        check_output(args.output, [args.input], args.force)
    map_cfg = map_config_from_args(args, params)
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
