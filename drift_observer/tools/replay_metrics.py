"""What a replay computes and scores: :class:`ReplayResult` (the ``--json`` output) and the
running statistics behind it: errors against the truth (:class:`ErrorStats`, RMSE and mean
that cannot overflow), the drift's count/mean/min/max (:class:`Extremes`), the share of
steps within ±2 ``nox/drift_std`` (:class:`Coverage`), and the time-ordered buffers that
hold values until their truth is complete (:class:`TimedBuffer`, :class:`HeldTruth`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.units import NS_PER_S, FloatArray, Int64Array

__all__ = [
    "MAX_METRICS_SKIP_S",
    "METRIC_STREAMS",
    "Coverage",
    "ErrorStats",
    "Extremes",
    "HeldTruth",
    "ReplayResult",
    "TimedBuffer",
]

METRIC_STREAMS = ("model", "sensor", "estimate", "aligned")
#: Largest ``metrics_skip_s``: the int64 nanosecond range of a log time.
MAX_METRICS_SKIP_S = (2**63 - 1) / NS_PER_S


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



class TimedBuffer:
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


class HeldTruth:
    """Zero-order hold of the truth messages, for times whose truth is complete."""

    def __init__(self) -> None:
        self.buf = TimedBuffer()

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


class Extremes:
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


class Coverage:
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
