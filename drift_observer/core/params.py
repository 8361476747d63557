"""The node's parameters, their domains and validation, free of ROS.

One table serves the live node (parameter descriptors, start-up and runtime validation) and
the offline tools (``replay --params YAML``), so both accept and reject exactly the same
values, with the same words. Every rejection reads ``NAME must be ..., got VALUE``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from .drift_std import LAGS
from .map_settings import (
    DEFAULT_FUEL_BREAKPOINTS,
    DEFAULT_SPEED_BREAKPOINTS,
    VAR_MAX,
    VAR_MIN,
    MapSettings,
    validate_breakpoints,
)
from .sampling import VALID_RANGE
from .steady_state import tau_to_steps

__all__ = [
    "AUTOSTART_PARAM",
    "A_MAX",
    "A_MAX_MAP",
    "DRIFT_STD_MAX_STEPS",
    "MAP_MAX_LAG_STEPS",
    "MAX_BREAKPOINTS",
    "MAX_DELAY_LIMIT",
    "MAX_HISTORY_STEPS",
    "NODE_NAME",
    "NODE_ONLY_PARAMS",
    "NOISE_RATIO_MAX",
    "NOISE_RATIO_MIN",
    "PARAMS",
    "QOS_PARAM",
    "READ_ONLY",
    "RETIRED",
    "SENSOR_STAMPS",
    "SENSOR_STAMP_PARAM",
    "SPECS",
    "Bounds",
    "ParamSpec",
    "Params",
    "RetiredParameterWarning",
    "field_name",
    "retired_warnings",
    "sensor_stamp_mode",
    "type_name",
]

#: Default node name; also the top-level key of the params YAML.
NODE_NAME = "drift_observer"

#: Largest ``max_delay`` (s): the model history the node keeps for ``tau`` (one place for
#: the node, replay and identify).
MAX_DELAY_LIMIT = 60.0
#: Largest model history in steps (``max_delay / sample_period``): bounds the node's memory.
MAX_HISTORY_STEPS = 1_000_000

#: Longest nox/drift_std window in steps (drift_std_window is clamped to it).
DRIFT_STD_MAX_STEPS = 10_000_000
#: Most breakpoints per axis of the drift map (a 100 x 100 map checkpoints in ~1 MB).
MAX_BREAKPOINTS = 100

# The numerical domain of a and noise_ratio (docs/node.md#numerical-domain). The paper's
# mathematical domain is 0 <= a < 1, rho > 0; in double precision the observer needs
# margins, and these bounds are where it keeps every guarantee (test_params_domain.py checks
# them against DARE in 80-digit arithmetic):
# * 1 - a >= 1e-9: a double next to 1 is known to +-1.1e-16, so 1 - a (the sensor's step
#   response per step, and the only path from the drift to the sensor model, eq. 1) keeps a
#   relative precision of at least 1e-7;
# * rho >= 1e-12: the closed loop's slowest pole is 1 - O(k1 (1 - a)) with k1 ~ sqrt(rho);
#   with both bounds k1 (1 - a) >= 1e-15, about 5 units of rounding of 1, so the closed loop
#   is stable in double (below it, 1 - k1 (1 - a) rounds to 1: the gain of rho = 1e-300 or of
#   a = 0.99999999999999989 "does not give a stable observer" in floating point);
# * rho <= 1e12: the posterior covariance p1 grows like rho; scaled by a sensor noise
#   variance up to the valid_range span squared it stays 1e280 below overflow, and k2 stays
#   distinguishable from 1 (1 - k2 ~ 1 / ((1 - a)^2 rho) >= 1e-12 for a <= 0.9).
#: Largest ``a`` (also without the drift map).
A_MAX = 1.0 - 1e-9
#: Smallest and largest ``noise_ratio``.
NOISE_RATIO_MIN = 1e-12
NOISE_RATIO_MAX = 1e12
#: With the drift map: the longest sensor time constant, ``round(-1 / ln a)`` steps
#: (``drift_map.lag_steps``), the map accepts; it is ``lag_steps(A_MAX_MAP)``.
MAP_MAX_LAG_STEPS = 100_000
#: Largest ``a`` with the drift map: ``lag_steps(0.99999)`` is 100000 (a test checks it).
#:
#: A conservative bound, not a numerical one. The map learner (``core/drift_map.py``,
#: ``MapLearner``) carries the sensor's lag recursively (its rows ``g_k = a g_k-1 + (1 - a)
#: h_k``) and keeps only the ``d`` delayed operating points, so no memory grows with ``a``;
#: up to ``A_MAX`` (1 - 1e-9) the map stays finite, within ±valid_range span, with variances
#: in [VAR_MIN, max_var] and no dropped block. What goes wrong near 1 is learning itself: a
#: lag of 1e5 steps (2.8 h at 10 Hz; a NOx sensor has about 1 s) is far longer than a node's
#: memory (``sqrt(measurement_var / process_var)``, about 91 steps by default), so the sensor
#: cannot tell the operating points apart and the map learns next to nothing, while every
#: node visited in the last ~21 / (1 - a) steps stays in the learner's active set (each
#: block's solve grows with it). The bound keeps the map to sensors it can learn from.
A_MAX_MAP = 0.99999

#: The node's read-only QoS parameter (declared by the node, not part of :class:`Params`).
QOS_PARAM = "qos_reliability"
#: Parameters the live node declares besides :data:`PARAMS` (its own ``qos_reliability`` and
#: the ones rclpy declares on every node). A params file may set them; the offline tools
#: accept and ignore them.
#: The managed node's (``--lifecycle``) read-only switch: configure and activate at start-up.
AUTOSTART_PARAM = "autostart"
#: The node's read-only choice of a sensor sample's time: ``receive`` (default: when the node
#: receives it, on the node clock) or ``source`` (the DDS source timestamp of the message,
#: the publisher's wall clock).
SENSOR_STAMP_PARAM = "sensor_stamp"
SENSOR_STAMPS = ("receive", "source")
NODE_ONLY_PARAMS = frozenset({QOS_PARAM, AUTOSTART_PARAM, SENSOR_STAMP_PARAM, "use_sim_time",
                              "start_type_description_service"})


def sensor_stamp_mode(value: object) -> str:
    """``sensor_stamp`` checked: one of :data:`SENSOR_STAMPS`; ``ValueError`` otherwise."""
    if not isinstance(value, str) or value not in SENSOR_STAMPS:
        raise ValueError(f"{SENSOR_STAMP_PARAM} must be 'receive' or 'source', got {value!r}")
    return value


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, type, default, unit, description, read-only flag and, for a
    number, its static domain ``[lo, hi]`` with open ends marked (``hi`` may come from
    another parameter, see :meth:`Params.bounds`)."""

    name: str
    type: type
    default: Any
    unit: str
    description: str
    read_only: bool = False
    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False


class Bounds(NamedTuple):
    """The domain of a number parameter in a given parameter set."""

    lo: float
    hi: float
    lo_open: bool
    hi_open: bool
    #: Where a bound that depends on another parameter comes from, e.g. ``"max_delay"``.
    note: str = ""

    def contains(self, x: float) -> bool:
        """True if ``x`` lies in the domain (NaN never does)."""
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def text(self) -> str:
        """``[0, 1)`` style."""
        return (f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}"
                f"{')' if self.hi_open else ']'}")

    def excluded(self) -> list[str]:
        """The finite ends the domain excludes (an infinite end is never a value)."""
        return [_num(x) for x, o in ((self.lo, self.lo_open), (self.hi, self.hi_open))
                if o and math.isfinite(x)]


def _num(x: float) -> str:
    if x == math.inf:
        return "inf"
    if x == -math.inf:
        return "-inf"
    short = f"{x:g}"
    return short if float(short) == x else repr(x)  # 0.999999999 is not "1"


#: The drift map estimator's defaults (core/drift_map.py), taken over by its parameters.
_MAP_SETTINGS = MapSettings()

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("a", float, 0.9, "",
              "Discrete sensor pole at sample_period (first-order lag), eq. (2); at most "
              "1 - 1e-9 (double precision), with the drift map at most 0.99999 (its "
              "operating-point history).",
              lo=0.0, hi=A_MAX),  # with drift_map.enabled: hi = A_MAX_MAP
    ParamSpec("tau", float, 0.75, "s",
              "Sensor pure delay; rounded to whole steps of sample_period, halves up.",
              lo=0.0),  # hi: max_delay
    ParamSpec("noise_ratio", float, 1.0, "",
              "sigma_w^2 / sigma_v^2: drift random-walk variance over sensor noise variance; "
              "1e-12 .. 1e12 (double precision).",
              lo=NOISE_RATIO_MIN, hi=NOISE_RATIO_MAX),
    ParamSpec("sample_period", float, 0.1, "s",
              "Filter step period on the node clock; steps at integer multiples of it "
              "(1 ns to 1 h).",
              read_only=True, lo=1e-9, hi=3600.0),
    ParamSpec("sensor_timeout", float, 1.0, "s",
              "A sensor sample older than this is not used (prediction only).",
              lo=0.0, lo_open=True, hi_open=True),
    ParamSpec("model_timeout", float, 0.5, "s",
              "A model sample older than this stops the filter (no estimate); at most 1e6 "
              "steps of sample_period (the steps one model message can feed).",
              lo=0.0, lo_open=True, hi_open=True),  # hi: MAX_HISTORY_STEPS * sample_period
    ParamSpec("initial_drift", float, 0.0, "ppm",
              "Drift estimate at start-up when no state_file checkpoint is restored, and "
              "after ~/reset."),  # bounds: +-(valid_range span)
    ParamSpec("initial_drift_ratio", float, 0.0, "",
              "Variance of initial_drift's error over sigma_v^2 (like noise_ratio), added to "
              "the steady-state variance of the drift at start-up without a checkpoint and "
              "after ~/reset: the first sensor samples then correct it with the exact "
              "time-varying gain; 0 starts with the steady-state gain (the paper's filter from "
              "the first step), 1e6 leaves the start to the samples (a vague prior); "
              "0 .. 1e12.",
              lo=0.0, hi=NOISE_RATIO_MAX),
    ParamSpec("state_file", str, "", "",
              "File to checkpoint the drift estimate in; empty disables persistence."),
    ParamSpec("max_delay", float, 5.0, "s",
              "Depth of the model history; the largest tau accepted at runtime.",
              read_only=True, lo=0.0, hi=MAX_DELAY_LIMIT, lo_open=True),
    ParamSpec("drift_limit", float, 200.0, "ppm",
              "Diagnostics warn when |drift| exceeds this.", lo=0.0, lo_open=True, hi_open=True),
    ParamSpec("valid_range", tuple, VALID_RANGE, "ppm",
              "[lo, hi]: plausible model and sensor values; a value outside is rejected "
              "like NaN (counted, diagnosed). A drift outside +-(hi - lo) is implausible.",
              read_only=True),
    ParamSpec("hold_drift", bool, False, "",
              "While true the drift estimate is held (no sensor updates; estimates are "
              "still published): for a sensor that is warming up or known bad."),
    ParamSpec("clock_jump_threshold", float, 1.0, "s",
              "A clock that goes back by more than this resets the delay line (a bag loop); "
              "a smaller step back is jitter: time is held until the clock passes it again.",
              lo=0.0, hi_open=True),
    ParamSpec("drift_std_window", float, 100.0, "s",
              "Window of the online estimate of nox/drift_std: an exponential window of "
              "drift_std_window / sample_period sensor updates (clamped to 21 .. 1e7).",
              lo=0.0, lo_open=True, hi_open=True),
    # The operating-point drift map (docs/drift-map.md). ROS nests dotted names in params
    # files (drift_map: {enabled: true}); both forms are read.
    ParamSpec("drift_map.enabled", bool, False, "",
              "Learn the drift map over engine speed and fuel mass and publish "
              "nox/estimate_map and nox/drift_map.", read_only=True),
    ParamSpec("drift_map.speed_breakpoints", list, DEFAULT_SPEED_BREAKPOINTS, "rpm",
              "Engine speed grid of the map.", read_only=True),
    ParamSpec("drift_map.fuel_breakpoints", list, DEFAULT_FUEL_BREAKPOINTS, "mg/stroke",
              "Injected fuel mass grid of the map.", read_only=True),
    ParamSpec("drift_map.learning", bool, True, "",
              "Learn; false freezes the map (still used for nox/estimate_map)."),
    ParamSpec("drift_map.file", str, "", "",
              "Map file (YAML, e.g. from replay --map-out) to start from; empty = an empty "
              "map. Another grid or a corrupt file: WARN, empty map.", read_only=True),
    ParamSpec("drift_map.op_timeout", float, 0.5, "s",
              "A speed or fuel sample older than this is stale: no learning, the estimate "
              "falls back to m + drift.", lo=0.0, lo_open=True, hi_open=True),
    ParamSpec("drift_map.process_var", float, _MAP_SETTINGS.process_var, "ppm^2",
              "Random-walk variance added to every node per filter step (forgetting: how "
              "fast the map follows ageing); also the common offset's per step. At most 1e8 "
              "ppm^2 (a variance beyond the valid_range span squared says nothing more).",
              read_only=True, lo=0.0, hi=VAR_MAX),
    ParamSpec("drift_map.measurement_var", float, _MAP_SETTINGS.measurement_var, "ppm^2",
              "Variance of a sensor sample about the map's prediction (sensor noise and model "
              "error through the lag); 1e-6 .. 1e8 ppm^2 keeps the update's information form "
              "finite.", read_only=True, lo=VAR_MIN, hi=VAR_MAX),
    ParamSpec("drift_map.initial_var", float, _MAP_SETTINGS.initial_var, "ppm^2",
              "Prior variance of a node's first value (1e-6 .. max_var).", read_only=True,
              lo=VAR_MIN),  # hi: max_var
    ParamSpec("drift_map.max_var", float, _MAP_SETTINGS.max_var, "ppm^2",
              "Cap of every node's variance (bounded forgetting), 1e-6 .. 1e8 ppm^2.",
              read_only=True, lo=VAR_MIN, hi=VAR_MAX),
    ParamSpec("drift_map.init_weight", float, _MAP_SETTINGS.init_weight, "",
              "Interpolation weight from which a node that has never learned is needed "
              "(the map estimate then falls back) and is started by a measurement.",
              read_only=True, lo=0.0, hi=0.25),
    ParamSpec("drift_map.steady_tol", float, 0.1, "",
              "Unused since 0.3 (the map learns from the sensor's innovation, without "
              "steadiness gating); accepted so older params files load.", read_only=True,
              lo=0.0, lo_open=True, hi_open=True),
    ParamSpec("drift_map.settle_tol", float, 0.02, "",
              "Unused since 0.3 (no settling window); accepted so older params files load.",
              read_only=True,
              lo=0.0, hi=1.0, lo_open=True, hi_open=True),
    ParamSpec("drift_map.speed_range", tuple, (0.0, 10000.0), "rpm",
              "[lo, hi]: plausible engine speeds; others: no learning, fallback (counted).",
              read_only=True),
    ParamSpec("drift_map.fuel_range", tuple, (0.0, 500.0), "mg/stroke",
              "[lo, hi]: plausible fuel masses; others: no learning, fallback (counted).",
              read_only=True),
)

SPECS = {p.name: p for p in PARAMS}

#: Retired parameters and what replaces them: still accepted (older params files load) and
#: without effect since 0.3; setting one to a value other than its current one warns with a
#: ``DeprecationWarning`` (the node passes every parameter, so the mere presence of the name
#: cannot be the sign).
RETIRED = {
    "drift_map.steady_tol": "drift_map.measurement_var (the map learns from the sensor's "
                            "innovation, without steadiness gating)",
    "drift_map.settle_tol": "drift_map.process_var (the map has no settling window; its "
                            "memory is sqrt(measurement_var / process_var) steps)",
}


class RetiredParameterWarning(DeprecationWarning):
    """A retired parameter (:data:`RETIRED`) set to a new value: accepted, without effect."""


@contextlib.contextmanager
def retired_warnings(report: Callable[[str], None], said: set[str]) -> Iterator[None]:
    """Within: each :class:`RetiredParameterWarning` goes to ``report`` (its text, once per
    text: ``said`` holds the texts already reported, e.g. per node start) instead of Python's
    warnings, which a node's user never sees (a DeprecationWarning is hidden by default).
    Other warnings raised within are passed on as they came."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RetiredParameterWarning)
        try:
            yield
        finally:
            others = [w for w in caught if not issubclass(w.category, RetiredParameterWarning)]
            texts = [str(w.message) for w in caught
                     if issubclass(w.category, RetiredParameterWarning)]
    for w in others:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    for text in texts:
        if text not in said:
            said.add(text)
            report(text)


def field_name(name: str) -> str:
    """The :class:`Params` field of a parameter (``drift_map.enabled`` ->
    ``drift_map_enabled``)."""
    return name.replace(".", "_")

#: Parameters that only take a value at start-up.
READ_ONLY = frozenset(p.name for p in PARAMS if p.read_only)


def type_name(value: object) -> str:
    """The parameter type a value has, in the words ROS uses (``'0.5'`` is a string)."""
    if isinstance(value, bool):
        return "a bool"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a double"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
        return "an array"
    return f"a {type(value).__name__}"


def _real(name: str, value: object) -> float:
    # Integers are accepted for doubles (what `ros2 param set ... 2` sends).
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number (double), got {type_name(value)}: {value!r}")
    return float(value)


def _pair(name: str, value: object) -> tuple[float, float]:
    if hasattr(value, "tolist"):  # array.array('d') from rclpy, numpy arrays
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name} must be [lo, hi] (two numbers), got {value!r}")
    lo, hi = (_real(name, v) for v in value)
    return lo, hi


def _breakpoints(name: str, value: object) -> tuple[float, ...]:
    if hasattr(value, "tolist"):  # array.array('d') from rclpy, numpy arrays
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        value = [_real(name, v) for v in value]
    out = validate_breakpoints(name, value)
    if len(out) > MAX_BREAKPOINTS:
        raise ValueError(f"{name} must have at most {MAX_BREAKPOINTS} values, got {len(out)}")
    return out


def _clean(spec: ParamSpec, value: object) -> Any:
    if spec.type is str:
        if not isinstance(value, str):
            raise ValueError(f"{spec.name} must be a string, got {type_name(value)}: {value!r}")
        return value
    if spec.type is bool:
        if not isinstance(value, bool):
            raise ValueError(
                f"{spec.name} must be true or false (bool), got {type_name(value)}: {value!r}"
            )
        return value
    if spec.type is tuple:
        return _pair(spec.name, value)
    if spec.type is list:
        return _breakpoints(spec.name, value)
    return _real(spec.name, value)


def _same_path(a: str, b: str) -> bool:
    """Whether two non-empty paths name one file (symlinks and hard links seen through when
    both exist, else compared as absolute normalised paths)."""
    if not a or not b:
        return False
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return os.path.normpath(os.path.abspath(a)) == os.path.normpath(os.path.abspath(b))


@dataclass(frozen=True)
class Params:
    """A complete, validated parameter set (construct with :meth:`create` or :meth:`replace`).

    Field defaults are the :data:`PARAMS` table's (one table per fact)."""

    a: float = SPECS["a"].default
    tau: float = SPECS["tau"].default
    noise_ratio: float = SPECS["noise_ratio"].default
    sample_period: float = SPECS["sample_period"].default
    sensor_timeout: float = SPECS["sensor_timeout"].default
    model_timeout: float = SPECS["model_timeout"].default
    initial_drift: float = SPECS["initial_drift"].default
    initial_drift_ratio: float = SPECS["initial_drift_ratio"].default
    state_file: str = SPECS["state_file"].default
    max_delay: float = SPECS["max_delay"].default
    drift_limit: float = SPECS["drift_limit"].default
    valid_range: tuple[float, float] = SPECS["valid_range"].default
    hold_drift: bool = SPECS["hold_drift"].default
    clock_jump_threshold: float = SPECS["clock_jump_threshold"].default
    drift_std_window: float = SPECS["drift_std_window"].default
    drift_map_enabled: bool = SPECS["drift_map.enabled"].default
    drift_map_speed_breakpoints: tuple[float, ...] = SPECS["drift_map.speed_breakpoints"].default
    drift_map_fuel_breakpoints: tuple[float, ...] = SPECS["drift_map.fuel_breakpoints"].default
    drift_map_learning: bool = SPECS["drift_map.learning"].default
    drift_map_file: str = SPECS["drift_map.file"].default
    drift_map_op_timeout: float = SPECS["drift_map.op_timeout"].default
    drift_map_process_var: float = SPECS["drift_map.process_var"].default
    drift_map_measurement_var: float = SPECS["drift_map.measurement_var"].default
    drift_map_initial_var: float = SPECS["drift_map.initial_var"].default
    drift_map_max_var: float = SPECS["drift_map.max_var"].default
    drift_map_init_weight: float = SPECS["drift_map.init_weight"].default
    drift_map_steady_tol: float = SPECS["drift_map.steady_tol"].default
    drift_map_settle_tol: float = SPECS["drift_map.settle_tol"].default
    drift_map_speed_range: tuple[float, float] = SPECS["drift_map.speed_range"].default
    drift_map_fuel_range: tuple[float, float] = SPECS["drift_map.fuel_range"].default

    @classmethod
    def create(cls, **values: Any) -> Params:
        """Defaults overridden by ``values``, validated; ``ValueError`` names the culprit."""
        return cls().replace(**values)

    def replace(self, **changes: Any) -> Params:
        """A validated copy with ``changes``; raises ``ValueError`` (self is unchanged)."""
        unknown = sorted(set(changes) - set(SPECS))
        if unknown:
            raise ValueError(f"unknown parameter(s): {', '.join(unknown)}")
        clean = {field_name(name): _clean(SPECS[name], value) for name, value in changes.items()}
        for name in sorted(RETIRED.keys() & changes.keys()):
            if clean[field_name(name)] != self.value(name):
                warnings.warn(f"{name} is deprecated and has no effect; use {RETIRED[name]}",
                              RetiredParameterWarning, stacklevel=3)
        new = dataclasses.replace(self, **clean)
        new.validate()
        return new

    def value(self, name: str) -> Any:
        """The value of the parameter ``name`` (dotted names too)."""
        if name not in SPECS:
            raise KeyError(name)
        return getattr(self, field_name(name))

    def runtime_change(self, **changes: Any) -> Params:
        """Like :meth:`replace`, for a running node: a read-only parameter
        (:data:`READ_ONLY`) may not change. The one place that rule is checked."""
        new = self.replace(**changes)
        for name in sorted(READ_ONLY):
            if new.value(name) != self.value(name):
                raise ValueError(f"{name} is read-only: it is set at start-up only")
        return new

    def bounds(self, name: str) -> Bounds | None:
        """The domain of the number parameter ``name`` in this set (None for others)."""
        spec = SPECS[name]
        if spec.type is not float:
            return None
        if name == "tau":
            return Bounds(0.0, self.max_delay, False, False, "max_delay")
        if name == "initial_drift":
            b = self.drift_bound
            return Bounds(-b, b, False, False, "valid_range span")
        if name == "model_timeout":
            # One model message feeds the steps within model_timeout of it: a clock that
            # jumps ahead (a gap in a bag, a paused simulation) enumerates them all, so they
            # are bounded like the model history (1e300 s hung the node and replay).
            return Bounds(0.0, MAX_HISTORY_STEPS * self.sample_period, True, False,
                          f"{MAX_HISTORY_STEPS} steps of sample_period")
        if name == "drift_map.initial_var":
            return Bounds(VAR_MIN, self.drift_map_max_var, False, False, "drift_map.max_var")
        if name == "a" and self.drift_map_enabled:
            return Bounds(0.0, A_MAX_MAP, False, False,
                          f"drift map: sensor time constant at most {MAP_MAX_LAG_STEPS} steps")
        return Bounds(spec.lo, spec.hi, spec.lo_open, spec.hi_open)

    def validate(self) -> None:
        """Raise ``ValueError`` with a reason if any value is outside its domain."""
        lo, hi = self.valid_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(
                f"valid_range must be [lo, hi] ppm with finite lo < hi, got [{lo!r}, {hi!r}]"
            )
        for name in ("drift_map.speed_range", "drift_map.fuel_range"):
            lo, hi = self.value(name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be [lo, hi] with finite lo < hi, got "
                                 f"[{lo!r}, {hi!r}]")
        # The static domains first: a dynamic one (tau's) is only meaningful once its
        # source (max_delay) is valid.
        dynamic = ("tau", "initial_drift", "drift_map.initial_var", "model_timeout")
        for spec in sorted(PARAMS, key=lambda s: s.name in dynamic):
            b = self.bounds(spec.name)
            v = self.value(spec.name)
            if b is not None and not b.contains(v):
                unit = f" {spec.unit}" if spec.unit else ""
                note = f" ({b.note})" if b.note else ""
                raise ValueError(f"{spec.name} must be in {b.text()}{unit}{note}, got {v!r}")
        if self.max_delay_steps > MAX_HISTORY_STEPS:
            raise ValueError(
                f"max_delay / sample_period must be at most {MAX_HISTORY_STEPS} steps, got "
                f"{self.max_delay_steps}"
            )
        if _same_path(self.state_file, self.drift_map_file):  # an input is never an output
            raise ValueError(
                f"state_file {self.state_file} is drift_map.file: the checkpoints would "
                "overwrite the map it starts from; give state_file a path of its own"
            )

    @property
    def delay_steps(self) -> int:
        """``d = round(tau / sample_period)``, halves up."""
        return tau_to_steps(self.tau, self.sample_period)

    @property
    def max_delay_steps(self) -> int:
        """History depth in steps: ``round(max_delay / sample_period)``, halves up."""
        return tau_to_steps(self.max_delay, self.sample_period)

    @property
    def drift_bound(self) -> float:
        """Largest plausible ``|θ̂|`` (ppm): the span ``hi - lo`` of ``valid_range``. A drift
        is sensor minus model, so with both inside the range it cannot be larger."""
        lo, hi = self.valid_range
        return hi - lo

    @property
    def drift_std_steps(self) -> int:
        """``drift_std_window`` in steps (the window ``N`` of nox/drift_std), halves up,
        clamped to ``[LAGS + 1, DRIFT_STD_MAX_STEPS]`` (so every valid ``sample_period``
        has a valid window)."""
        ratio = self.drift_std_window / self.sample_period
        n = math.floor(ratio + 0.5) if ratio < DRIFT_STD_MAX_STEPS else DRIFT_STD_MAX_STEPS
        return max(LAGS + 1, n)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict of all values by parameter name (arrays as lists, as YAML and JSON
        write them)."""
        return {p.name: list(v) if isinstance(v := self.value(p.name), tuple) else v
                for p in PARAMS}
