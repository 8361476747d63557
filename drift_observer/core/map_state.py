"""The map learner's checkpoint entry, validated before anything changes
(:meth:`.map_learner.MapLearner.load_dict`; docs/drift-map.md), and its strict-JSON form
(NaN as None)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["learner_state", "map_from_jsonable", "map_to_jsonable"]

#: Counter names of the 0.2 learner (gating on a settled θ̂), accepted and ignored on restore.
_OLD_COUNTERS = frozenset({"gated_steps", "invalid_theta_steps"})


def learner_state(
    d: object, known: Mapping[str, int], combine_form: int,
) -> tuple[object, dict[str, int], list[float] | None]:
    """A :meth:`~.map_learner.MapLearner.to_dict` entry: its ``map`` (the table validates it),
    the counters (of the names in ``known``) and λ's sums of eq. (C), ``[Σ ẽ δ̃, Σ δ̃², Σ u²,
    N, samples seen]`` (None: a checkpoint of 0.3, which has none, or one whose
    ``combine_form`` is not ``combine_form``: its sums are of another quantity; they are
    validated all the same).

    Raises:
        ValueError: not such an entry, naming what is wrong.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"map learner state must be a mapping, got {type(d).__name__}")
    if "map" not in d:
        raise ValueError("map learner state lacks the key: map")
    counters = d.get("counters", {})
    if not isinstance(counters, Mapping):
        raise ValueError("map learner counters must be a mapping")
    new: dict[str, int] = {}
    for name, v in counters.items():
        if name in _OLD_COUNTERS:
            continue  # a checkpoint of the 0.2 learner
        if name not in known:
            raise ValueError(f"map learner counters: unknown name {name!r}")
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"map learner counter {name} must be an integer >= 0, got {v!r}")
        new[str(name)] = int(v)
    combine = _combine_sums(d.get("combine"))
    return d["map"], new, combine if d.get("combine_form") == combine_form else None


def _combine_sums(v: object) -> list[float] | None:
    """λ's sums, or None if absent.

    Raises:
        ValueError: not five finite numbers with all but the first >= 0 and the last whole.
    """
    if v is None:
        return None
    if not isinstance(v, Sequence) or isinstance(v, (str, bytes)) or len(v) != 5 or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
            or (i and x < 0) for i, x in enumerate(v)) or v[4] != int(v[4]):
        raise ValueError("map learner combine must be 5 finite numbers (all but the first >= 0, "
                         f"the last whole), got {v!r}")
    return [float(x) for x in v]


def map_to_jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    """A :meth:`MapLearner.to_dict` dict with NaN as None (strict JSON has no NaN)."""
    def conv(x: Any) -> Any:
        if isinstance(x, float) and x != x:
            return None
        if isinstance(x, list):
            return [conv(v) for v in x]
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        return x
    out: dict[str, Any] = conv(dict(d))
    return out


def map_from_jsonable(d: object) -> object:
    """Inverse of :func:`map_to_jsonable` (None in a list back to NaN)."""
    def conv(x: Any) -> Any:
        if isinstance(x, list):
            return [math.nan if v is None else conv(v) for v in x]
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        return x
    return conv(d)
