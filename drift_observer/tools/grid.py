"""A bag's inputs on the node's step grid, for the fits of ``identify`` and ``tune``.

Bag messages are put on the grid by :class:`~drift_observer.core.sampling.Sampler`, exactly
as the live node and ``replay`` do (grid times are integer multiples of the sample period,
zero-order hold, input timeouts, invalid samples dropped), so the parameters fitted on it are
the ones the filter sees: :func:`load_grid` holds the sensor on the grid,
:func:`load_samples` keeps every valid sensor sample at its own log time (docs/mathematics.md, the
samples the per-sample filter of replay uses) with the operating point held on the grid.
ROS-free.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..core.params import Params
from ..core.sampling import OperatingPointSampler, Sampler
from ..core.sensor_events import SensorSamples
from ..core.topics import FUEL_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC, TRUTH_TOPIC
from ..core.units import NS_PER_S, FloatArray, Int64Array
from ..errors import FileFormatError, InputError
from ..io.bags import Series, open_bag

__all__ = ["MAX_GRID_STEPS", "GridData", "SampleData", "load_grid", "load_samples"]

#: Most steps a grid may hold (three float64 arrays of this length, and the fits' work
#: matrices, must fit in memory): checked before anything is allocated.
MAX_GRID_STEPS = 10_000_000


@dataclass(frozen=True)
class GridData:
    """Inputs on the step grid: times (ns) and held values (NaN = no value at that step)."""

    t_ns: Int64Array
    model: FloatArray
    sensor: FloatArray
    truth: FloatArray | None
    sample_period: float


def _sampler(params: Params) -> Sampler:
    return Sampler(params.sample_period, params.sensor_timeout, params.model_timeout)


def _grid_size(model_t: Int64Array, end_ns: int, params: Params) -> int:
    """Most steps the sampler can produce for these model stamps up to ``end_ns``: the grid
    from the first model message on, and at most ``model_timeout`` worth of steps per model
    message (a step without a fresh model value has no value to fit)."""
    period_ns = max(1, round(params.sample_period * NS_PER_S))
    dense = (end_ns - int(model_t[0])) // period_ns + 1
    per_message = round(params.model_timeout * NS_PER_S) // period_ns + 1
    return int(min(dense, model_t.size * per_message))


def _on_grid(model: Series, other: Series, params: Params, end_ns: int) -> tuple[
        Int64Array, FloatArray, FloatArray, SensorSamples]:
    """Step times, held model, held ``other`` (sensor or truth) up to ``end_ns``, and the
    valid samples of ``other`` at their own times, each with its step."""
    sampler = _sampler(params)
    sampler.extend(model.t_ns, model.values, other.t_ns, other.values)
    steps = sampler.advance(end_ns, inclusive=True)
    return steps.t_ns, steps.model, steps.sensor, steps.samples


@dataclass(frozen=True)
class _Read:
    """The series of one bag read for a fit."""

    model: Series
    sensor: Series
    truth: Series | None
    speed: Series | None
    fuel: Series | None


def _read(path: str | os.PathLike[str], p: Params, model_topic: str, sensor_topic: str,
          truth_topic: str | None, op: bool) -> tuple[_Read, int]:
    """The bag's series (``op``: speed and fuel mass if both are there) and the end time."""
    with open_bag(path) as bag:
        bag.require([model_topic, sensor_topic])
        m = bag.series(model_topic)
        s = bag.series(sensor_topic)
        tr = bag.series(truth_topic) if truth_topic and bag.has(truth_topic) else None
        both = op and bag.has(SPEED_TOPIC) and bag.has(FUEL_TOPIC)
        sp = bag.series(SPEED_TOPIC) if both else None
        fu = bag.series(FUEL_TOPIC) if both else None
    for name, series in ((model_topic, m), (sensor_topic, s)):
        if series.t_ns.size == 0:  # the metadata counted messages the data does not hold
            raise FileFormatError(f"{path}: topic '{name}' has no messages")
    end_ns = max(int(m.t_ns[-1]), int(s.t_ns[-1]))
    size = _grid_size(m.t_ns, end_ns, p)
    if size > MAX_GRID_STEPS:
        raise InputError(
            f"{path}: sample_period {p.sample_period:g} s puts the bag on up to {size:.3g} "
            f"steps, more than the {MAX_GRID_STEPS:.0e} the fits hold: use a longer "
            "sample_period or a shorter recording"
        )
    return _Read(m, s, tr, sp, fu), end_ns


def _grid_of(path: str | os.PathLike[str], p: Params, r: _Read,
             end_ns: int) -> tuple[GridData, SensorSamples]:
    """The inputs on the grid and the sensor's samples at their own times."""
    try:
        t_ns, model, sensor, samples = _on_grid(r.model, r.sensor, p, end_ns)
        truth = None if r.truth is None else _on_grid(r.model, r.truth, p, end_ns)[2]
    except ValueError as exc:  # the Sampler's "timestamps go backwards"
        raise FileFormatError(f"{path}: {exc}") from None
    if t_ns.size == 0:
        raise InputError(f"{path}: no filter steps (the bag spans less than one sample period)")
    return GridData(t_ns, model, sensor, truth, float(p.sample_period)), samples


def load_grid(
    path: str | os.PathLike[str],
    params: Params | None = None,
    *,
    model_topic: str = MODEL_TOPIC,
    sensor_topic: str = SENSOR_TOPIC,
    truth_topic: str | None = TRUTH_TOPIC,
) -> GridData:
    """Read a bag's model and sensor (and truth, if present) and put them on the step grid
    of ``params`` (``sample_period``, timeouts; default the node's defaults).

    The truth topic, when present, is held on the same grid (timeout: ``sensor_timeout``).

    Raises:
        FileFormatError: the bag cannot be read, lacks a topic, or its stamps go backwards
            (:class:`~drift_observer.io.bags.BagError` is one).
        InputError: the bag holds no step, or more than :data:`MAX_GRID_STEPS` steps of
            ``sample_period``.
    """
    p = Params() if params is None else params
    r, end_ns = _read(path, p, model_topic, sensor_topic, truth_topic, op=False)
    return _grid_of(path, p, r, end_ns)[0]


@dataclass(frozen=True)
class SampleData:
    """A recording as the per-sample fits read it (docs/mathematics.md).

    ``grid``: the model (and the held sensor, the truth) on the step grid, as
    :func:`load_grid`; ``samples``: every valid sensor sample at its own log time (ns), with
    the index of the grid step whose interval ``((k-1) period, k period]`` holds it (samples
    in a step without a model value, or before the first step, are not in it); ``speed``,
    ``fuel``: the operating point held on the grid (timeout ``drift_map.op_timeout``), None
    unless the recording holds both engine topics.
    """

    grid: GridData
    samples: SensorSamples
    speed: FloatArray | None
    fuel: FloatArray | None

    @property
    def sample_times(self) -> FloatArray:
        """Each sample's time (s) on the grid's axis: ``grid.model[k]`` is at ``k·period``."""
        out: FloatArray = (self.samples.t_ns - int(self.grid.t_ns[0])).astype(np.float64)
        return out / NS_PER_S


def load_samples(
    path: str | os.PathLike[str],
    params: Params | None = None,
    *,
    model_topic: str = MODEL_TOPIC,
    sensor_topic: str = SENSOR_TOPIC,
    truth_topic: str | None = TRUTH_TOPIC,
) -> SampleData:
    """Read a bag for the per-sample fits: :func:`load_grid`'s grid plus the sensor's
    samples at their own times (the one :class:`~drift_observer.core.sampling.Sampler`,
    invalid samples dropped) and the operating point (``engine/speed``, ``engine/fuel_mass``)
    held on the grid when both are recorded.

    Raises:
        FileFormatError, InputError: as :func:`load_grid`.
    """
    p = Params() if params is None else params
    r, end_ns = _read(path, p, model_topic, sensor_topic, truth_topic, op=True)
    grid, samples = _grid_of(path, p, r, end_ns)
    speed = fuel = None
    if r.speed is not None and r.fuel is not None:
        ops = OperatingPointSampler(p.drift_map_op_timeout)
        try:
            ops.extend(r.speed.t_ns, r.speed.values, r.fuel.t_ns, r.fuel.values)
        except ValueError as exc:  # stamps going backwards
            raise FileFormatError(f"{path}: {exc}") from None
        speed, fuel = ops.hold(grid.t_ns)
    return SampleData(grid, samples, speed, fuel)
