"""The operating-point drift map Θ(n, m_f) (the paper's §6.2 proposal): its public import path.

``from drift_observer.core.drift_map import ...`` gives the whole map: its settings and
checks (:mod:`.map_settings`), the table with its interpolation, node state and file form
(:mod:`.map_table`), and the learner that feeds it from the sensor (:mod:`.map_learner`).
docs/drift-map.md describes it for users, docs/mathematics.md derives it.
"""

from __future__ import annotations

from .map_learner import BLOCK_STEPS, MapLearner, lag_steps
from .map_settings import (
    DEFAULT_FUEL_BREAKPOINTS,
    DEFAULT_SPEED_BREAKPOINTS,
    DEFAULT_VALUE_LIMIT,
    VAR_MAX,
    VAR_MIN,
    MapSettings,
    validate_breakpoints,
)
from .map_table import ARRAY_LABELS, MAP_FORMAT, DriftMap, map_array, values_from_array

__all__ = [
    "ARRAY_LABELS",
    "BLOCK_STEPS",
    "DEFAULT_FUEL_BREAKPOINTS",
    "DEFAULT_SPEED_BREAKPOINTS",
    "DEFAULT_VALUE_LIMIT",
    "MAP_FORMAT",
    "VAR_MAX",
    "VAR_MIN",
    "DriftMap",
    "MapLearner",
    "MapSettings",
    "lag_steps",
    "map_array",
    "validate_breakpoints",
    "values_from_array",
]
