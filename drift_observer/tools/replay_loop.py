"""The replay loop: one bag, chunk by chunk, through the node's one
:class:`~drift_observer.core.pipeline.StepPipeline`, the outputs written as the node publishes
them (only finite values) and scored against the truth as it becomes complete.

:class:`ReplayRun` is the loop; :func:`check_settings` refuses what it cannot run before
anything is read; :func:`load_start_map` the map it starts from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..core.drift_map import DriftMap, map_array
from ..core.params import Params
from ..core.pipeline import MapConfig, StepBatch, StepPipeline
from ..core.sampling import OperatingPointSampler, SampledSteps, Sampler
from ..core.units import NS_PER_S, FloatArray, Int64Array
from ..errors import InputError, OutputError
from ..io.bags import Bag, BagChunk, BagWriter, Series, float64_multi_array
from ..io.map_file import load_map, save_map_yaml
from ..io.recording import check_time_ns
from .map_metrics import map_error, true_map
from .replay_metrics import (
    MAX_METRICS_SKIP_S,
    METRIC_STREAMS,
    Coverage,
    ErrorStats,
    Extremes,
    HeldTruth,
    ReplayResult,
    TimedBuffer,
)
from .replay_topics import ReplayTopics
from .scenario import scenario_in

__all__ = ["MAP_PERIOD_S", "MAX_STEPS_PER_CALL", "ReplayRun", "check_settings",
           "load_start_map"]

#: Log time (s) between two ``nox/drift_map`` messages replay writes (and one at the end).
MAP_PERIOD_S = 5.0
#: Most filter steps one Sampler.advance call may produce (memory per call); a chunk of the
#: bag that can produce more is stepped in slices (see ReplayRun._ends).
MAX_STEPS_PER_CALL = 1_000_000


def check_settings(params: Params, metrics_skip_s: float) -> None:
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



def load_start_map(cfg: MapConfig, map_in: str | Path | None, label: str = "map_in") -> DriftMap:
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



class ReplayRun:
    """One replay, chunk by chunk: the sampler's steps through the one
    :class:`~drift_observer.core.pipeline.StepPipeline` (the node's), the outputs written as
    the node publishes them, and the metrics against the truth.

    The step path (:meth:`_step`) turns the steps of one :meth:`Sampler.advance` call into
    the output series by topic; an output is written only where it is finite, as the node
    publishes no NaN/inf.
    """

    def __init__(self, bag: Bag, writer: BagWriter, topics: ReplayTopics, params: Params,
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
        self.truth = HeldTruth()
        has_truth = topics.truth is not None
        streams = METRIC_STREAMS + (("estimate_map",) if map_cfg is not None else ())
        self.stats = {k: ErrorStats() for k in streams} if has_truth else None
        self.pending = {k: TimedBuffer() for k in streams}  # values waiting for truth
        self.model_wait = TimedBuffer()  # model messages waiting for the steps before them
        # Drift and its std at the steps, waiting for the true drift (if the bag has it).
        self.true_drift = HeldTruth()
        self.coverage = Coverage() if topics.true_drift is not None else None
        self.std_wait = TimedBuffer()
        self.err_wait = TimedBuffer()
        skip_ns = round(result.metrics_skip_s * NS_PER_S)
        self.skip_before = min(bag.start_ns + skip_ns, 2**63 - 1)
        self.total = sum(bag.topics[t].count for t in topics.inputs)
        self.done = 0
        self.last_in = bag.start_ns
        self.true_drift_last: float | None = None
        self.last_step_ns: int | None = None
        self.drift_acc = Extremes()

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
            sc = scenario_in(self.bag.custom_data)
            tm = true_map(sc)
            if sc is not None and tm is not None and self.last_step_ns is not None:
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

