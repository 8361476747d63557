"""The topics of a replay: the input topics as the bag names them (``x`` and ``/x`` alike,
:func:`same_topic`) and the outputs in the model topic's namespace (:func:`output_topics`,
:func:`extra_output_topics`), fully qualified: ``/nox/estimate`` for ``nox/model`` and
``/nox/model``, ``/bench/nox/estimate`` for ``/bench/nox/model``.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..core.topics import (
    ALIGNED_TOPIC,
    DRIFT_MAP_TOPIC,
    DRIFT_STD_TOPIC,
    DRIFT_TOPIC,
    ESTIMATE_MAP_TOPIC,
    ESTIMATE_TOPIC,
    MODEL_TOPIC,
    TRUE_DRIFT_TOPIC,
    recorded_name,
    same_topic,
)
from ..errors import InputError
from ..io.bags import Bag
from .replay_metrics import ReplayResult

__all__ = ["ReplayTopics", "extra_output_topics", "output_topics", "resolve_topics",
           "same_topic"]


def _namespace(model_topic: str) -> str:
    full, tail = recorded_name(model_topic), recorded_name(MODEL_TOPIC)
    return full[: len(full) - len(tail) + 1] if full.endswith(tail) else "/"


def output_topics(model_topic: str) -> tuple[str, str, str]:
    """Names of the estimate, drift and aligned-estimate outputs for a bag whose model topic
    is named ``model_topic``: the node's ``nox/estimate``, ``nox/drift``,
    ``nox/estimate_aligned`` in the model topic's namespace, fully qualified
    (``nox/model`` -> ``/nox/estimate``, ``/bench/nox/model`` -> ``/bench/nox/estimate``;
    another model name: ``/nox/estimate``)."""
    ns = _namespace(model_topic)
    return (ns + ESTIMATE_TOPIC, ns + DRIFT_TOPIC, ns + ALIGNED_TOPIC)


def extra_output_topics(model_topic: str) -> tuple[str, str, str]:
    """``nox/drift_std``, ``nox/estimate_map`` and ``nox/drift_map`` in the same namespace as
    :func:`output_topics`."""
    ns = _namespace(model_topic)
    return (ns + DRIFT_STD_TOPIC, ns + ESTIMATE_MAP_TOPIC, ns + DRIFT_MAP_TOPIC)


@dataclass(frozen=True)
class ReplayTopics:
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


def resolve_topics(bag: Bag, model: str, sensor: str, truth: str, result: ReplayResult,
                   engine: tuple[str, str] | None) -> ReplayTopics:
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
    return ReplayTopics(m, s, tr, td, outputs, extra, inputs, sp, fu)

