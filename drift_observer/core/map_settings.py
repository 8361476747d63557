"""Settings and argument checks of the drift map: the grid, the node estimators' settings.

Owns the default grid, the variance and value domains (:data:`VAR_MIN`, :data:`VAR_MAX`,
:data:`DEFAULT_VALUE_LIMIT`), :func:`validate_breakpoints`, :class:`MapSettings` and the small
number checks the map (:mod:`.drift_map`) and its learner (:mod:`.map_learner`) share. The
settings' meaning is in docs/drift-map.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_FUEL_BREAKPOINTS",
    "DEFAULT_SPEED_BREAKPOINTS",
    "DEFAULT_VALUE_LIMIT",
    "VAR_MAX",
    "VAR_MIN",
    "MapSettings",
    "finite_number",
    "is_finite",
    "lag_steps",
    "real_number",
    "validate_breakpoints",
    "value_pair",
]

#: Default grid (the ``drift_map.speed_breakpoints`` / ``fuel_breakpoints`` parameters and the
#: ``op-map`` synthetic bench): a passenger-car diesel's part-load range in steps a calibration
#: engineer would use for a first map, speed in rpm and injected fuel mass in mg/stroke.
DEFAULT_SPEED_BREAKPOINTS: tuple[float, ...] = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0)
DEFAULT_FUEL_BREAKPOINTS: tuple[float, ...] = (5.0, 15.0, 25.0, 35.0, 45.0)


#: Domain of every variance setting and node variance (ppm²). Above ``VAR_MAX`` (a standard
#: deviation of 10 000 ppm, beyond any valid_range span) a variance says nothing more than
#: "unknown", and ``1 / p`` must stay far from underflow; below ``VAR_MIN`` the inverse
#: ``1 / p`` of the information form (the learner's block update, eq. B1 of
#: :class:`~.map_learner.MapLearner`) loses its precision. Both bounds keep the update finite
#: and > 0 for every allowed setting.
VAR_MIN = 1e-6
VAR_MAX = 1e8
#: Default bound of a node value, ``±`` the default valid_range span (ppm).
DEFAULT_VALUE_LIMIT = 5500.0


# --------------------------------------------------------------------------- validation


def real_number(name: str, value: object) -> float:
    """``value`` as a float if it is a real number (not a bool); else ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    return float(value)


def finite_number(name: str, value: object) -> float:
    """``value`` as a float if it is a finite real number; else ``ValueError``."""
    x = real_number(name, value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def is_finite(x: object) -> bool:
    """True for a finite real number; False for NaN, +-inf and anything that is not a number."""
    if isinstance(x, float):
        return x - x == 0.0
    if isinstance(x, bool) or not isinstance(x, (int, np.integer, np.floating)):
        return False
    return math.isfinite(x)


def validate_breakpoints(name: str, values: object) -> tuple[float, ...]:
    """Return ``values`` as a tuple of floats if they are >= 2 finite, strictly increasing numbers.

    Raises:
        ValueError: naming ``name`` and the rule broken.
    """
    if isinstance(values, (str, bytes, Mapping)) or not isinstance(
        values, (Sequence, np.ndarray)
    ):
        raise ValueError(f"{name} must be a list of numbers, got {values!r}")
    if isinstance(values, np.ndarray) and values.ndim != 1:
        raise ValueError(f"{name} must be a 1-D list of numbers, got shape {values.shape}")
    out: list[float] = []
    for i, v in enumerate(values):
        x = real_number(f"{name}[{i}]", v)
        if not math.isfinite(x):
            raise ValueError(f"{name} must be finite, got {v!r} at index {i}")
        if out and not x > out[-1]:
            raise ValueError(
                f"{name} must be strictly increasing, got {out[-1]!r} then {x!r} at index {i}"
            )
        out.append(x)
    if len(out) < 2:
        raise ValueError(f"{name} must have at least 2 values, got {len(out)}")
    return tuple(out)


@dataclass(frozen=True)
class MapSettings:
    """Settings of the node estimators of a :class:`~.map_table.DriftMap` (ppm², per filter step).

    Attributes:
        process_var: ``q_w``, random-walk variance added to every node per step (forgetting),
            and that of the walk all nodes share (ageing); ``>= 0``. The default, 0.003
            ppm²/step, is a drift wander of about ``sqrt(0.003 * 36000) = 10`` ppm per hour at
            10 Hz, and gives a node visited continuously a memory of about ``sqrt(r / q_w) =
            91`` steps (9 s at 10 Hz). A joint Kalman filter given these defaults did as well
            as with variances searched against the truth on the real-trace benches
            (docs/drift-map.md), so they do not follow the observer's noise ratio.
        measurement_var: ``r``, variance of a sensor sample about the map's prediction (the
            sensor's and the model's noise); ``> 0``. Default 25 ppm² (5 ppm std).
        initial_var: prior variance of a node that has never learned, around the first
            measurement attributed to it; ``0 < initial_var <= max_var``. Default 400 ppm².
        max_var: ``p_max``, cap of every node's variance (bounded forgetting); ``> 0``. Default
            400 ppm² (20 ppm std, the order of the drift itself).
        init_weight: ``w_0`` in [0, 0.25]: a never-learned node with interpolation weight
            ``>= w_0`` is needed by a point (Θ̂ is NaN there until it learns) and is started by a
            measurement at that point; with a smaller non-zero weight it is left out of the
            point's support (neither needed nor started). Default 0.05: every node the engine
            comes near learns (at 1/4, the largest allowed, a node whose weight never exceeds
            1/4 is never started: 2 of 18 such nodes on a real-trace bench), while a point
            within 5 % of a cell's edge does not need the far side's nodes.
    """

    process_var: float = 0.003
    measurement_var: float = 25.0
    initial_var: float = 400.0
    max_var: float = 400.0
    init_weight: float = 0.05

    def __post_init__(self) -> None:
        q = real_number("process_var", self.process_var)
        r = real_number("measurement_var", self.measurement_var)
        p0 = real_number("initial_var", self.initial_var)
        pmax = real_number("max_var", self.max_var)
        w0 = real_number("init_weight", self.init_weight)
        if not (0.0 <= w0 <= 0.25):
            raise ValueError(f"init_weight must be in [0, 0.25], got {self.init_weight!r}")
        if not (0.0 <= q <= VAR_MAX):
            raise ValueError(f"process_var must be in [0, {VAR_MAX:g}], got {self.process_var!r}")
        if not (VAR_MIN <= r <= VAR_MAX):
            raise ValueError(f"measurement_var must be in [{VAR_MIN:g}, {VAR_MAX:g}], "
                             f"got {self.measurement_var!r}")
        if not (VAR_MIN <= pmax <= VAR_MAX):
            raise ValueError(f"max_var must be in [{VAR_MIN:g}, {VAR_MAX:g}], got {self.max_var!r}")
        if not (VAR_MIN <= p0 <= pmax):
            raise ValueError(
                f"initial_var must be in [{VAR_MIN:g}, max_var = {pmax!r}], "
                f"got {self.initial_var!r}"
            )
        for field_name, v in (("process_var", q), ("measurement_var", r),
                              ("initial_var", p0), ("max_var", pmax), ("init_weight", w0)):
            object.__setattr__(self, field_name, v)

    def to_dict(self) -> dict[str, float]:
        """The settings as a plain dict (the ``settings`` entry of a map file)."""
        return {
            "process_var": self.process_var,
            "measurement_var": self.measurement_var,
            "initial_var": self.initial_var,
            "max_var": self.max_var,
            "init_weight": self.init_weight,
        }

    @classmethod
    def from_mapping(cls, d: object) -> MapSettings:
        """Settings from a mapping with (a subset of) the five keys; others are an error."""
        if not isinstance(d, Mapping):
            raise ValueError(f"settings must be a mapping, got {type(d).__name__}")
        known = ("process_var", "measurement_var", "initial_var", "max_var", "init_weight")
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise ValueError(f"settings has unknown keys: {', '.join(unknown)}")
        return cls(**{str(k): v for k, v in d.items()})


def value_pair(name: str, value: object) -> tuple[float, float]:
    """``value`` as ``(low, high)`` floats with ``low < high`` (a plausible range).

    Raises:
        ValueError: not a pair of real numbers with low < high, naming ``name``.
    """
    if not isinstance(value, (Sequence, np.ndarray)) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}")
    lo = real_number(f"{name} low", value[0])
    hi = real_number(f"{name} high", value[1])
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ValueError(f"{name} must be a pair with low < high, got {value!r}")
    return lo, hi


def lag_steps(a: float) -> int:
    """The sensor lag's time constant in steps, ``round(-1 / ln a)`` (halves up); 0 for a = 0.

    For the paper's ``a = 0.9`` it is 9 (T = 9.49 steps).

    Raises:
        ValueError: ``a`` outside [0, 1).
    """
    a = real_number("a", a)
    if not (0.0 <= a < 1.0):
        raise ValueError(f"a must be in [0, 1), got {a!r}")
    if a == 0.0:
        return 0
    return math.floor(-1.0 / math.log(a) + 0.5)
