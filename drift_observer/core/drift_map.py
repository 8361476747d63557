r"""Operating-point drift map Θ(n, m_f): an adaptive look-up table learned from θ̂ (DESIGN §8).

The drift observer's θ̂_k is late: the sensor shows the engine as it was ``d`` steps (and the
sensor's lag) ago, so after a change of operating point ``m + θ̂`` carries the old point's drift
for the delay, the lag and the filter's settling time. The paper's causal alternative (end of
its §6.2): learn the drift as a look-up table over engine speed ``n`` (rpm) and injected fuel
mass ``m_f`` (mg/stroke) and correct the model with the table's value at the *current* point::

    estimate_k = m_k + Θ̂(n_k, m_f,k)

Two classes, numpy only, free of ROS:

* :class:`DriftMap`, the table: bilinear interpolation, clamped outside the grid, a recursive
  estimator per node (a Kalman filter with diagonal covariance, the "simplified Kalman filter"
  of Guardiola et al. 2013), with random-walk forgetting and a variance cap.
* :class:`MapLearner`, which feeds the table causally from the observer's per-step θ̂_k and
  operating point: attribution to the operating point the sensor was seeing, steadiness gating
  with windows derived from ``a``, ``d`` and the observer gain ``K``, counters, the estimate with
  its fallback, checkpoints.

Interpolation. Breakpoints ``n_0 < ... < n_{N-1}`` and ``f_0 < ... < f_{M-1}``; node values
``θ_{i,j}``. For a point ``(n, f)`` with ``n_i <= n <= n_{i+1}`` (the edge cell outside the grid)::

    t = clip((n - n_i) / (n_{i+1} - n_i), 0, 1),   s = clip((f - f_j) / (f_{j+1} - f_j), 0, 1)
    w = [(1-t)(1-s), (1-t)s, t(1-s), ts]            for nodes (i,j), (i,j+1), (i+1,j), (i+1,j+1)
    Θ̂(n, f) = Σ_q h_q θ_q,      var Θ̂(n, f) = Σ_q h_q² p_q    (node errors taken independent)

so outside the grid the edge value is used (clamping). The *support* of a point is the set ``Q``
of nodes with ``w_q > 0`` that have learned or are needed, and ``h_q = w_q / Σ_{Q} w`` its
renormalised weights. A node that has never learned is *needed* if ``w_q >= w_0``
(``init_weight``, default 1/4): then Θ̂ is NaN (the caller's fallback applies). Never-learned
nodes with ``0 < w_q < w_0`` are left out of the support, so a point a few rpm beside a learned
node does not lose the map because a neighbour has not learned yet. With ``w_0 = 0`` every node
of non-zero weight is needed. Where every node has learned, ``h = w`` (plain bilinear).

Node estimator (the update law). The table is a random walk observed through θ̂ at the point::

    θ_k  = θ_k-1 + η_k,            η ~ N(0, q_w I)                       (process_var q_w)
    θ̂_k = h_k^T θ_k + v_k,        v ~ N(0, r / c)                       (measurement_var r)

(``c`` is the optional sample weight of :meth:`DriftMap.update`, 1 by default). Per step, for
every node (ageing, eq. P)::

    p_q^- = min(p_q + q_w, p_max)                                                       (P)

and when θ̂_k is attributed to the point, for the nodes of its support (eq. U)::

    S     = Σ_{Q} h_q² p_q^- + r / c                 innovation variance               (U1)
    e     = θ̂_k - Σ_{Q} h_q θ_q                     innovation                        (U2)
    K_q   = h_q p_q^- / S                                                               (U3)
    θ_q  <- θ_q + K_q e                                                                 (U4)
    p_q  <- p_q^- - K_q h_q p_q^- = p_q^- (1 - h_q² p_q^- / S)                          (U5)

A node that has never learned and is needed (``w_q >= w_0``) starts from the measurement: it
enters (U) with prior mean θ̂_k and prior variance ``initial_var``; a point at one node
(``h_q = 1``) so sets it to θ̂_k with variance ``initial_var r / (initial_var + r)``. Nodes not
visited keep their value while their variance grows by ``q_w`` per step up to ``p_max``
(``max_var``), so when the engine comes back a node re-learns quickly, but one sample never
wipes it out. Since ``Σ h_q K_q = Σ h² p / S < 1``, one update never overshoots θ̂_k.

This is the simplified Kalman filter (SKF) of Guardiola, Pla, Blanco-Rodríguez and Eriksson
(2013, "A computationally efficient Kalman filter based estimator for updating look-up tables
applied to NOx estimation in diesel engines", Control Engineering Practice 21(11), 1455-1468):
a Kalman filter over the whole table whose covariance is kept diagonal, so each node carries only
its own variance, its gain is its own variance times its own interpolation weight over the
shared innovation variance, and a step costs a few multiplications on the (at most) four active
nodes instead of ``O((N M)^2)``. Exactly: (P)-(U5) equal the full filter over all ``N M``
nodes with ``F = I``, ``Q = q_w I`` (variances capped at ``p_max``), the stacked row
``H_k = h_k^T`` (zeros off the support), ``R = r / c``, in which ``P`` is replaced by its
diagonal after each measurement update (the SKF's approximation; the tests check this against a
dense implementation). For a point at one node (``h_q = 1``) it is the exact scalar Kalman
filter of that node; without forgetting (``q_w = 0``) such a node's value is the weighted
least-squares mean of the measurements attributed to it::

    θ_q = (θ̂_first / p_0 + Σ_k c_k θ̂_k / r) / (1/p_0 + Σ_k c_k / r),     p_0 = initial_var

With forgetting, the steady-state gain of a node visited every step is about ``sqrt(q_w / r)``
(a memory of about ``sqrt(r / q_w)`` steps), which tracks ageing.

The innovation is that of the interpolated value, not of each node: a neighbour of the point
with a small weight and a large (aged) variance is only corrected by what the table mispredicts,
so it is not dragged towards the drift of the point when the table already fits there.

The variance cap follows Höckerdal, Eriksson and Frisk (2012) on look-up-table adaptation
with locally unobservable nodes: a node the data do not excite must not have its variance grow
without bound (which would make one future sample replace its value entirely); the cap
``p_max`` bounds it.

The ageing (P) is evaluated lazily: a node's stored variance carries the step at which it was
last brought up to date, and ``min(p + n q_w, p_max)`` is the same as ``n`` capped additions, so
:meth:`DriftMap.age` is O(1) and a learning step touches only the (at most) four active nodes.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "ARRAY_LABELS",
    "DEFAULT_FUEL_BREAKPOINTS",
    "DEFAULT_SPEED_BREAKPOINTS",
    "MAP_FORMAT",
    "DriftMap",
    "MapLearner",
    "MapSettings",
    "StepStatus",
    "lag_steps",
    "map_array",
    "settling_steps",
    "validate_breakpoints",
    "values_from_array",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Default grid (the ``drift_map.speed_breakpoints`` / ``fuel_breakpoints`` parameters and the
#: ``op-map`` synthetic bench): a passenger-car diesel's part-load range in steps a calibration
#: engineer would use for a first map, speed in rpm and injected fuel mass in mg/stroke.
DEFAULT_SPEED_BREAKPOINTS: tuple[float, ...] = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0)
DEFAULT_FUEL_BREAKPOINTS: tuple[float, ...] = (5.0, 15.0, 25.0, 35.0, 45.0)

#: Value of the ``format`` key of a map file / dict.
MAP_FORMAT = "drift_observer/drift_map"
_MAP_VERSION = 1

# settling_steps gives up (and returns this) for observers slower than this many steps.
_MAX_SETTLE_STEPS = 200_000


# --------------------------------------------------------------------------- validation


def _real(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    return float(value)


def _finite(name: str, value: object) -> float:
    x = _real(name, value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def _isfinite(x: object) -> bool:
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
        x = _real(f"{name}[{i}]", v)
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
    """Settings of the node estimators of a :class:`DriftMap` (units ppm², per filter step).

    Attributes:
        process_var: ``q_w``, random-walk variance added to every node per step (forgetting);
            ``>= 0``. The default, 0.003 ppm²/step, is a drift wander of about
            ``sqrt(0.003 * 36000) = 10`` ppm per hour at 10 Hz, and gives a node visited
            continuously a memory of about ``sqrt(r / q_w) = 91`` steps (9 s at 10 Hz).
        measurement_var: ``r``, variance of θ̂ as a measurement of the drift at the point it is
            attributed to; ``> 0``. Default 25 ppm² (θ̂ noise of 5 ppm std).
        initial_var: prior variance of a node that has never learned, around the first
            measurement attributed to it; ``0 < initial_var <= max_var``. Default 400 ppm².
        max_var: ``p_max``, cap of every node's variance (bounded forgetting); ``> 0``. Default
            400 ppm² (20 ppm std, the order of the drift itself).
        init_weight: ``w_0`` in [0, 0.25]: a never-learned node with interpolation weight
            ``>= w_0`` is needed by a point (Θ̂ is NaN there until it learns) and is started by a
            measurement at that point; with a smaller non-zero weight it is left out of the
            point's support (neither needed nor started). Default 0.25: one of the four weights
            is always >= 1/4, so every point starts at least its nearest node, while a point near
            one node neither starts its neighbours with that node's drift nor loses the map
            because they have not learned yet.
    """

    process_var: float = 0.003
    measurement_var: float = 25.0
    initial_var: float = 400.0
    max_var: float = 400.0
    init_weight: float = 0.25

    def __post_init__(self) -> None:
        q = _real("process_var", self.process_var)
        r = _real("measurement_var", self.measurement_var)
        p0 = _real("initial_var", self.initial_var)
        pmax = _real("max_var", self.max_var)
        w0 = _real("init_weight", self.init_weight)
        if not (0.0 <= w0 <= 0.25):
            raise ValueError(f"init_weight must be in [0, 0.25], got {self.init_weight!r}")
        if not (0.0 <= q < math.inf):
            raise ValueError(f"process_var must be in [0, inf), got {self.process_var!r}")
        if not (0.0 < r < math.inf):
            raise ValueError(f"measurement_var must be in (0, inf), got {self.measurement_var!r}")
        if not (0.0 < pmax < math.inf):
            raise ValueError(f"max_var must be in (0, inf), got {self.max_var!r}")
        if not (0.0 < p0 <= pmax):
            raise ValueError(
                f"initial_var must be in (0, max_var = {pmax!r}], got {self.initial_var!r}"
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


# --------------------------------------------------------------------------- the table


def _cell(bp: tuple[float, ...], x: float) -> tuple[int, float]:
    """Cell index ``i`` (``bp[i] <= x <= bp[i+1]``, edge cell outside) and clamped fraction."""
    if x <= bp[0]:
        return 0, 0.0
    last = len(bp) - 1
    if x >= bp[last]:
        return last - 1, 1.0
    i = bisect.bisect_right(bp, x) - 1
    return i, (x - bp[i]) / (bp[i + 1] - bp[i])


def _same_grid(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(
        math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-9) for x, y in zip(a, b)
    )


class DriftMap:
    """Look-up table Θ(n, m_f) of the drift with a recursive estimator per node.

    See the module docstring for the interpolation and the update law (eqs. P, U1-U5). Node
    arrays are speed-major: shape ``(len(speed_breakpoints), len(fuel_breakpoints))``, element
    ``[i, j]`` at ``(speed_breakpoints[i], fuel_breakpoints[j])``.

    Args:
        speed_breakpoints: engine speed grid (rpm), >= 2 finite strictly increasing values.
        fuel_breakpoints: fuel mass grid (mg/stroke), same rules.
        process_var, measurement_var, initial_var, max_var, init_weight: see
            :class:`MapSettings`.

    Raises:
        ValueError: a breakpoint list or a setting out of its domain (named in the message).
    """

    def __init__(
        self,
        speed_breakpoints: Sequence[float] | npt.NDArray[np.floating[Any]],
        fuel_breakpoints: Sequence[float] | npt.NDArray[np.floating[Any]],
        *,
        process_var: float = MapSettings.process_var,
        measurement_var: float = MapSettings.measurement_var,
        initial_var: float = MapSettings.initial_var,
        max_var: float = MapSettings.max_var,
        init_weight: float = MapSettings.init_weight,
    ) -> None:
        self._sbp = validate_breakpoints("speed_breakpoints", speed_breakpoints)
        self._fbp = validate_breakpoints("fuel_breakpoints", fuel_breakpoints)
        self._settings = MapSettings(
            process_var, measurement_var, initial_var, max_var, init_weight
        )
        self._nf = len(self._fbp)
        self._size = len(self._sbp) * self._nf
        self._val: list[float] = []
        self._var: list[float] = []
        self._cnt: list[int] = []
        self._t: list[int] = []
        self._now = 0
        self.reset()

    # ----------------------------------------------------------------- description

    @property
    def speed_breakpoints(self) -> tuple[float, ...]:
        """Speed grid (rpm)."""
        return self._sbp

    @property
    def fuel_breakpoints(self) -> tuple[float, ...]:
        """Fuel mass grid (mg/stroke)."""
        return self._fbp

    @property
    def shape(self) -> tuple[int, int]:
        """``(number of speed breakpoints, number of fuel breakpoints)``."""
        return len(self._sbp), self._nf

    @property
    def settings(self) -> MapSettings:
        """The node estimators' settings."""
        return self._settings

    def reset(self) -> None:
        """Empty the map: every node never learned (NaN), variance ``initial_var``, count 0."""
        n = self._size
        self._val = [math.nan] * n
        self._var = [self._settings.initial_var] * n
        self._cnt = [0] * n
        self._t = [0] * n
        self._now = 0

    # ----------------------------------------------------------------- node state

    def _var_now(self, k: int) -> float:
        """Variance of node ``k`` after the ageing (P) accumulated since its last update."""
        p = self._var[k]
        if self._val[k] != self._val[k]:  # never learned: the prior, not aged
            return p
        p += (self._now - self._t[k]) * self._settings.process_var
        pmax = self._settings.max_var
        return pmax if p > pmax else p

    @property
    def values(self) -> FloatArray:
        """Node values (ppm), NaN for nodes never learned; a copy, speed-major."""
        return np.array(self._val, dtype=np.float64).reshape(self.shape)

    @property
    def variances(self) -> FloatArray:
        """Node variances (ppm²) as of now (ageing included); a copy, speed-major."""
        return np.array(
            [self._var_now(k) for k in range(self._size)], dtype=np.float64
        ).reshape(self.shape)

    @property
    def counts(self) -> IntArray:
        """Number of updates each node received (with non-zero weight); a copy."""
        return np.array(self._cnt, dtype=np.int64).reshape(self.shape)

    @property
    def learned(self) -> npt.NDArray[np.bool_]:
        """True for nodes that have a value."""
        return np.isfinite(self.values)

    @property
    def coverage(self) -> float:
        """Share of nodes that have learned, in [0, 1]."""
        return sum(1 for v in self._val if v == v) / self._size

    # ----------------------------------------------------------------- interpolation

    def weights(
        self, speed: float, fuel: float
    ) -> tuple[int, int, tuple[float, float, float, float]]:
        """Lower-left node ``(i, j)`` of the point's cell and the bilinear weights.

        The weights are those of nodes ``(i, j)``, ``(i, j+1)``, ``(i+1, j)``, ``(i+1, j+1)``
        (module docstring); they are >= 0 and sum to 1. Outside the grid the point is clamped
        onto its edge.

        Raises:
            ValueError: ``speed`` or ``fuel`` is not a finite number.
        """
        s = _finite("speed", speed)
        f = _finite("fuel", fuel)
        i, t = _cell(self._sbp, s)
        j, u = _cell(self._fbp, f)
        return i, j, ((1.0 - t) * (1.0 - u), (1.0 - t) * u, t * (1.0 - u), t * u)

    def _active(self, speed: float, fuel: float) -> tuple[tuple[int, float], ...]:
        """``(node index, weight)`` of the four nodes around a finite point."""
        i, t = _cell(self._sbp, speed)
        j, u = _cell(self._fbp, fuel)
        k = i * self._nf + j
        nf = self._nf
        return (
            (k, (1.0 - t) * (1.0 - u)),
            (k + 1, (1.0 - t) * u),
            (k + nf, t * (1.0 - u)),
            (k + nf + 1, t * u),
        )

    def _support(self, speed: float, fuel: float) -> list[tuple[int, float]] | None:
        """``(node index, h_q)`` of the support of a finite point (module docstring), or
        None if a needed node has never learned."""
        w0 = self._settings.init_weight
        val = self._val
        out: list[tuple[int, float]] = []
        total = 0.0
        for k, w in self._active(speed, fuel):
            if w == 0.0:
                continue
            if val[k] != val[k]:
                if w >= w0:
                    return None
                continue
            out.append((k, w))
            total += w
        if not out:  # only never-learned nodes, all below w_0 (rounding at a cell centre)
            return None
        if total != 1.0:
            out = [(k, w / total) for k, w in out]
        return out

    def value(self, speed: float, fuel: float) -> float:
        """Θ̂(speed, fuel) = Σ h_q θ_q: bilinear, clamped; NaN if a needed node never learned
        or the point is not finite."""
        if not (_isfinite(speed) and _isfinite(fuel)):
            return math.nan
        sup = self._support(float(speed), float(fuel))
        if sup is None:
            return math.nan
        val = self._val
        acc = 0.0
        for k, h in sup:
            acc += h * val[k]
        return acc

    def std(self, speed: float, fuel: float) -> float:
        """Standard deviation of Θ̂(speed, fuel), ``sqrt(Σ h_q² p_q)``; NaN where
        :meth:`value` is NaN."""
        if not (_isfinite(speed) and _isfinite(fuel)):
            return math.nan
        sup = self._support(float(speed), float(fuel))
        if sup is None:
            return math.nan
        acc = 0.0
        for k, h in sup:
            acc += h * h * self._var_now(k)
        return math.sqrt(acc)

    # ----------------------------------------------------------------- estimation

    def age(self, steps: int = 1) -> None:
        """Ageing (P) over ``steps`` filter steps: ``p <- min(p + steps q_w, p_max)`` for every
        learned node. O(1) (evaluated lazily)."""
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
        self._now += int(steps)

    def update(self, speed: float, fuel: float, theta: float, weight: float = 1.0) -> bool:
        """Attribute the measurement ``theta`` (θ̂, ppm) to the point ``(speed, fuel)``: (U1)-(U5)
        on the nodes of its support, with sample weight ``weight`` (measurement variance
        ``r / weight``).

        Non-finite ``speed``, ``fuel`` or ``theta`` is no measurement: nothing changes and the
        result is False. Returns True if the map was updated.

        Raises:
            ValueError: ``weight`` is not a finite number ``>= 0``.
        """
        c = _finite("weight", weight)
        if c < 0.0:
            raise ValueError(f"weight must be >= 0, got {weight!r}")
        if not (_isfinite(speed) and _isfinite(fuel) and _isfinite(theta)) or c == 0.0:
            return False
        self._update(float(speed), float(fuel), float(theta), c)
        return True

    def _update(self, speed: float, fuel: float, theta: float, c: float) -> None:
        """(U1)-(U5) for finite inputs (no checks): the learner's fast path."""
        st = self._settings
        q, pmax, p0, w0 = st.process_var, st.max_var, st.initial_var, st.init_weight
        val, var, tt, now = self._val, self._var, self._t, self._now
        # Support with prior means and variances (P, lazily); needed never-learned nodes start
        # from the measurement with variance initial_var.
        nodes: list[tuple[int, float, float, float]] = []  # k, w, prior mean, prior variance
        total = 0.0
        for k, w in self._active(speed, fuel):
            if w == 0.0:
                continue
            v = val[k]
            if v != v:
                if w < w0:
                    continue
                v = theta
                p = p0
            else:
                p = var[k] + (now - tt[k]) * q
                if p > pmax:
                    p = pmax
            nodes.append((k, w, v, p))
            total += w
        if not nodes:  # cannot happen for w_0 <= 1/4 but for rounding at a cell centre
            return
        s = st.measurement_var / c  # (U1)
        e = theta  # (U2)
        for _, w, v, p in nodes:
            h = w / total
            s += h * h * p
            e -= h * v
        cnt = self._cnt
        for k, w, v, p in nodes:
            h = w / total
            hp = h * p
            val[k] = v + (hp / s) * e  # (U3), (U4)
            var[k] = p - hp * hp / s  # (U5)
            tt[k] = now
            cnt[k] += 1

    # ----------------------------------------------------------------- (de)serialisation

    def to_dict(self) -> dict[str, Any]:
        """The map as plain data (lists of rows, speed-major; NaN for nodes never learned).

        Keys: ``format``, ``version``, ``speed_breakpoints``, ``fuel_breakpoints``, ``values``,
        ``variances``, ``counts``, ``settings`` (the five :class:`MapSettings` values).
        """
        nf = self._nf
        var = [self._var_now(k) for k in range(self._size)]
        rows = range(len(self._sbp))
        return {
            "format": MAP_FORMAT,
            "version": _MAP_VERSION,
            "speed_breakpoints": list(self._sbp),
            "fuel_breakpoints": list(self._fbp),
            "values": [self._val[i * nf:(i + 1) * nf] for i in rows],
            "variances": [var[i * nf:(i + 1) * nf] for i in rows],
            "counts": [self._cnt[i * nf:(i + 1) * nf] for i in rows],
            "settings": self._settings.to_dict(),
        }

    @classmethod
    def from_dict(
        cls,
        d: object,
        expected_speed_bp: Sequence[float] | None = None,
        expected_fuel_bp: Sequence[float] | None = None,
        settings: MapSettings | None = None,
    ) -> DriftMap:
        """A map from :meth:`to_dict` data (e.g. a YAML map file), validated.

        Required keys: ``speed_breakpoints``, ``fuel_breakpoints``, ``values``, ``variances``,
        ``counts``. ``settings`` is optional (defaults for missing entries); an explicit
        ``settings`` argument replaces the file's. Values are finite or NaN (never learned);
        variances finite and > 0 (above ``max_var`` they are capped); counts integers >= 0, and
        0 where the value is NaN. Nodes never learned get variance ``initial_var``.

        Raises:
            ValueError: the grid differs from ``expected_speed_bp`` / ``expected_fuel_bp``, or
                the data are corrupt (missing keys, wrong shapes, bad numbers), with the reason.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"drift map must be a mapping, got {type(d).__name__}")
        fmt = d.get("format", MAP_FORMAT)
        if fmt != MAP_FORMAT:
            raise ValueError(f"drift map format must be {MAP_FORMAT!r}, got {fmt!r}")
        version = d.get("version", _MAP_VERSION)
        if version != _MAP_VERSION:
            raise ValueError(f"drift map version must be {_MAP_VERSION}, got {version!r}")
        required = ("speed_breakpoints", "fuel_breakpoints", "values", "variances", "counts")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"drift map lacks the keys: {', '.join(missing)}")
        sbp = validate_breakpoints("speed_breakpoints", d["speed_breakpoints"])
        fbp = validate_breakpoints("fuel_breakpoints", d["fuel_breakpoints"])
        for name, got, want in (("speed_breakpoints", sbp, expected_speed_bp),
                                ("fuel_breakpoints", fbp, expected_fuel_bp)):
            if want is not None and not _same_grid(got, [float(x) for x in want]):
                raise ValueError(
                    f"drift map grid differs: {name} {list(got)} in the map, "
                    f"{[float(x) for x in want]} expected"
                )
        if settings is None:
            settings = MapSettings.from_mapping(d.get("settings", {}))
        shape = (len(sbp), len(fbp))
        values = _grid("values", d["values"], shape)
        variances = _grid("variances", d["variances"], shape)
        counts = _grid("counts", d["counts"], shape)
        for k, v in enumerate(values):
            where = f"[{k // shape[1]}][{k % shape[1]}]"
            if math.isinf(v):
                raise ValueError(f"values{where} must be finite or NaN, got {v!r}")
            p = variances[k]
            if not (0.0 < p < math.inf):
                raise ValueError(f"variances{where} must be finite and > 0, got {p!r}")
            n = counts[k]
            if not (math.isfinite(n) and n >= 0 and n == int(n)):
                raise ValueError(f"counts{where} must be an integer >= 0, got {n!r}")
            if v != v and n != 0:
                raise ValueError(f"values{where} is NaN (never learned) but counts{where} is {n:g}")
        out = cls(sbp, fbp, **settings.to_dict())
        out._val = values
        out._var = [
            settings.initial_var if v != v else min(p, settings.max_var)
            for v, p in zip(values, variances)
        ]
        out._cnt = [int(n) for n in counts]
        return out

    def load_state(self, d: object) -> None:
        """Replace this map's nodes with those of ``d`` (:meth:`from_dict` data) on the same
        grid, keeping this map's settings. On ``ValueError`` nothing changes."""
        other = DriftMap.from_dict(d, self._sbp, self._fbp, settings=self._settings)
        self._val, self._var, self._cnt = other._val, other._var, other._cnt
        self._t = [0] * self._size
        self._now = 0


def _grid(name: str, rows: object, shape: tuple[int, int]) -> list[float]:
    """``rows`` (a list of ``shape[0]`` lists of ``shape[1]`` numbers) flattened, speed-major."""
    if not isinstance(rows, (Sequence, np.ndarray)) or isinstance(rows, (str, bytes)):
        raise ValueError(f"{name} must be a list of {shape[0]} rows, got {type(rows).__name__}")
    if len(rows) != shape[0]:
        raise ValueError(
            f"{name} must have {shape[0]} rows (one per speed breakpoint), got {len(rows)}"
        )
    out: list[float] = []
    for i, row in enumerate(rows):
        if not isinstance(row, (Sequence, np.ndarray)) or isinstance(row, (str, bytes)):
            raise ValueError(f"{name}[{i}] must be a list of {shape[1]} numbers, got {row!r}")
        if len(row) != shape[1]:
            raise ValueError(
                f"{name}[{i}] must have {shape[1]} values (one per fuel breakpoint), "
                f"got {len(row)}"
            )
        out.extend(_real(f"{name}[{i}][{j}]", v) for j, v in enumerate(row))
    return out


# --------------------------------------------------------------------------- as an array message

#: Labels of the two dimensions of ``nox/drift_map`` (std_msgs/Float64MultiArray).
ARRAY_LABELS = ("speed", "fuel_mass")


def map_array(drift_map: DriftMap) -> tuple[tuple[tuple[str, int, int], ...], list[float]]:
    """The map as the fields of a ``std_msgs/Float64MultiArray`` (DESIGN §8).

    Returns ``(dims, data)``: ``dims`` = ``(("speed", N, N*M), ("fuel_mass", M, M))`` as
    ``(label, size, stride)`` of ``layout.dim`` (``data_offset`` 0), ``data`` the node values
    row-major, speed-major (element ``[i, j]`` at ``i*M + j``), NaN for nodes never learned.
    """
    n, m = drift_map.shape
    dims = ((ARRAY_LABELS[0], n, n * m), (ARRAY_LABELS[1], m, m))
    return dims, [float(v) for v in drift_map.values.ravel()]


def values_from_array(dims: Sequence[tuple[str, int, int]], data: Sequence[float]) -> FloatArray:
    """Node values (shape ``(N, M)``) from :func:`map_array` fields.

    Raises:
        ValueError: labels, sizes or strides not those of :func:`map_array`, or the data of
            the wrong length.
    """
    if len(dims) != 2 or tuple(d[0] for d in dims) != ARRAY_LABELS:
        raise ValueError(f"drift map array must have dims labelled {list(ARRAY_LABELS)}, got "
                         f"{[d[0] for d in dims]}")
    (_, n, s0), (_, m, s1) = dims
    if n < 2 or m < 2 or s1 != m or s0 != n * m:
        raise ValueError(f"drift map array layout is not speed-major N x M: dims {list(dims)}")
    if len(data) != n * m:
        raise ValueError(f"drift map array has {len(data)} values, {n} x {m} expected")
    return np.asarray(data, dtype=np.float64).reshape(n, m)


# --------------------------------------------------------------------------- learning windows


def lag_steps(a: float) -> int:
    """The sensor lag's time constant in steps, ``round(-1 / ln a)`` (halves up); 0 for a = 0.

    For the paper's ``a = 0.9`` it is 9 (T = 9.49 steps).

    Raises:
        ValueError: ``a`` outside [0, 1).
    """
    a = _real("a", a)
    if not (0.0 <= a < 1.0):
        raise ValueError(f"a must be in [0, 1), got {a!r}")
    if a == 0.0:
        return 0
    return math.floor(-1.0 / math.log(a) + 0.5)


def _check_gain(a: float, gain: object) -> tuple[float, float]:
    if not isinstance(gain, (Sequence, np.ndarray)) or len(gain) != 2:
        raise ValueError(f"gain must be a pair (k1, k2), got {gain!r}")
    k1 = _finite("gain k1", gain[0])
    k2 = _finite("gain k2", gain[1])
    # Closed loop of the error, F = (I - K C) A: trace and determinant; Jury's test for 2x2.
    b = 1.0 - a
    tr = 1.0 - k1 * b + (1.0 - k2) * a
    det = a * (1.0 - k2)
    if not (abs(det) < 1.0 and abs(tr) < 1.0 + det):
        raise ValueError(
            f"gain (k1, k2) = ({k1!r}, {k2!r}) does not give a stable observer for a = {a!r}"
        )
    return k1, k2


def settling_steps(a: float, gain: Sequence[float], tol: float = 0.02) -> int:
    r"""Settling time (steps) of θ̂ after a step of the drift the sensor sees.

    The observer (eq. 5, model input 0) is driven by the sensor's response to a unit drift step
    entering at step 0, ``y_n = a y_{n-1} + (1 - a)``, ``y_{-1} = 0`` (first-order lag ``a``, the
    delay taken off); the result is the smallest ``S`` with ``|θ̂_n - 1| <= tol`` for all
    ``n >= S``. This covers both the sensor's lag and the closed-loop error dynamics
    ``(I - K C) A`` (including their overshoot), so it needs no other tuning than ``tol``. The
    recursion stops once ``θ̂``, ``x̂_f`` and ``y`` are all within ``tol / 1000`` of 1 (the
    error can no longer leave the band). For the paper's ``a = 0.9``, ``ρ = 1``
    (``K = (0.8321, 0.3076)``) and ``tol = 0.02`` it is 17.

    Raises:
        ValueError: ``a`` outside [0, 1), ``gain`` not a stabilising pair, ``tol`` outside (0, 1).
    """
    a = _real("a", a)
    if not (0.0 <= a < 1.0):
        raise ValueError(f"a must be in [0, 1), got {a!r}")
    k1, k2 = _check_gain(a, gain)
    tol = _real("settle_tol", tol)
    if not (0.0 < tol < 1.0):
        raise ValueError(f"settle_tol must be in (0, 1), got {tol!r}")
    b = 1.0 - a
    y = theta = xf = 0.0
    last_out = -1
    fine = tol * 1e-3
    for n in range(_MAX_SETTLE_STEPS):
        y = a * y + b
        xp = b * theta + a * xf  # (5a), u = 0
        e = y - xp
        theta += k1 * e  # (5b)
        xf = xp + k2 * e
        if abs(theta - 1.0) > tol:
            last_out = n
        elif abs(theta - 1.0) < fine and abs(xf - 1.0) < fine and abs(y - 1.0) < fine:
            return last_out + 1
    return _MAX_SETTLE_STEPS


# --------------------------------------------------------------------------- learner


class StepStatus(str, Enum):
    """What :meth:`MapLearner.step` did with a step's θ̂ (each step has exactly one)."""

    LEARNED = "learned"  #: attributed to the map
    GATED = "gated"  #: the operating point was not steady over the window (or warm-up)
    INVALID_OP = "invalid_op"  #: no / invalid / implausible operating point in the window
    INVALID_THETA = "invalid_theta"  #: θ̂ not finite
    FROZEN = "frozen"  #: would have learned, but learning is off


_Entry = tuple[float, float, int, int]  # speed, fuel, steady run length, valid run length
_NEVER_INVALID = 1 << 62


class MapLearner:
    r"""Learns a :class:`DriftMap` causally from the drift observer's per-step output.

    Call :meth:`step` once per filter step ``k`` with θ̂_k and the operating point ``(n_k, m_f,k)``
    sampled at that step (NaN when unknown or stale). Nothing looks ahead.

    Attribution. θ̂_k describes the engine as the sensor saw it: ``d`` steps earlier and through
    the sensor's lag. It is attributed to the operating point at ``k - d - L``, with ``L`` =
    :func:`lag_steps` ``(a)`` the lag's time constant in steps.

    Steadiness gating. A change of operating point at step ``j`` reaches θ̂ at ``j + d`` and has
    settled (to ``settle_tol``) ``S`` = :func:`settling_steps` ``(a, K, settle_tol)`` steps later.
    θ̂_k is learned only if the operating point was steady over the whole window that influences
    it, steps ``k - d - L - S .. k - d`` (``W = L + S + 1`` samples; ``S`` alone would do for a
    sensor exactly as modelled, ``L`` is a margin of one lag time constant for a slower sensor or
    a delay off by a fraction of a step). "Steady" means: every point of the window is finite,
    within ``valid_speed`` / ``valid_fuel``, and within ``±steady_tol`` times the grid spacing
    of the point that started the current steady run (per axis; the spacing is the smaller of
    the two cells next to the breakpoint nearest to that point). For ``a = 0.9``, ``d = 8``,
    ``ρ = 1``: ``L = 9``, ``S = 17``, ``W = 27`` steps, and learning at the new point starts
    ``d + L + S = 34`` steps (3.4 s at 10 Hz) after a change. The windows follow from ``a``,
    ``d`` and ``K``; :meth:`retune` recomputes them.

    Per step, with ``learning`` on, the map first ages by one step (eq. P), then is updated
    (eqs. U) if the step qualifies. With ``learning`` off the map is frozen (no ageing, no
    update) but :meth:`estimate` still uses it.

    Args:
        drift_map: the table to learn into (shared: the learner updates it in place).
        a: sensor pole, ``0 <= a < 1``.
        delay_steps: the observer's delay ``d`` (steps), ``>= 0``.
        gain: the observer's steady-state gain ``(k1, k2)``.
        steady_tol: steadiness tolerance as a fraction of the grid spacing, ``> 0``
            (default 0.1).
        settle_tol: residual share of a drift step accepted as settled, in (0, 1)
            (default 0.02).
        learning: learn (True) or keep the map frozen.
        valid_speed, valid_fuel: inclusive plausible ranges; points outside are invalid
            (default ``[0, inf)``: negative speed or fuel is implausible).

    Raises:
        ValueError: any argument out of its domain, naming it.
    """

    def __init__(
        self,
        drift_map: DriftMap,
        *,
        a: float,
        delay_steps: int,
        gain: Sequence[float],
        steady_tol: float = 0.1,
        settle_tol: float = 0.02,
        learning: bool = True,
        valid_speed: tuple[float, float] = (0.0, math.inf),
        valid_fuel: tuple[float, float] = (0.0, math.inf),
    ) -> None:
        if not isinstance(drift_map, DriftMap):
            raise ValueError(f"drift_map must be a DriftMap, got {type(drift_map).__name__}")
        self._map = drift_map
        tol = _real("steady_tol", steady_tol)
        if not (0.0 < tol < math.inf):
            raise ValueError(f"steady_tol must be in (0, inf), got {steady_tol!r}")
        self._steady_tol = tol
        self._speed_lo, self._speed_hi = _range("valid_speed", valid_speed)
        self._fuel_lo, self._fuel_hi = _range("valid_fuel", valid_fuel)
        self._tol_speed = _node_tolerances(drift_map.speed_breakpoints, tol)
        self._tol_fuel = _node_tolerances(drift_map.fuel_breakpoints, tol)
        self.learning = bool(learning)
        self._a = 0.0
        self._d = 0
        self._gain = (0.0, 0.0)
        self._settle_tol = 0.02
        self._lag = 0
        self._settle = 0
        self._window = 1
        self._hist: deque[_Entry] = deque(maxlen=1)
        self._retune(a, delay_steps, gain, settle_tol)
        # Steady-run tracker of the newest operating point.
        self._anchor_ok = False
        self._anchor_speed = math.nan
        self._anchor_fuel = math.nan
        self._anchor_tol_speed = 0.0
        self._anchor_tol_fuel = 0.0
        self._run = 0
        self._valid_run = _NEVER_INVALID
        self.last_status = StepStatus.GATED
        #: Steps whose θ̂ entered the map.
        self.learned_steps = 0
        #: Steps refused because the operating point was not steady over the window (or the
        #: history was still too short).
        self.gated_steps = 0
        #: Steps refused because the window held a missing/non-finite/implausible point.
        self.invalid_op_steps = 0
        #: Steps with a non-finite θ̂.
        self.invalid_theta_steps = 0
        #: Steps that qualified while learning was off.
        self.frozen_steps = 0
        #: :meth:`estimate` calls answered from the map / with the fallback.
        self.map_estimates = 0
        self.fallback_estimates = 0

    # ----------------------------------------------------------------- configuration

    def _retune(self, a: object, delay_steps: object, gain: object, settle_tol: object) -> None:
        a_ = _real("a", a)
        if not (0.0 <= a_ < 1.0):
            raise ValueError(f"a must be in [0, 1), got {a!r}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)):
            raise ValueError(f"delay_steps must be an integer, got {delay_steps!r}")
        d = int(delay_steps)
        if d < 0:
            raise ValueError(f"delay_steps must be >= 0, got {d}")
        k = _check_gain(a_, gain)
        stol = _real("settle_tol", settle_tol)
        lag = lag_steps(a_)
        settle = settling_steps(a_, k, stol)
        self._a, self._d, self._gain = a_, d, k
        self._settle_tol = stol
        self._lag, self._settle = lag, settle
        self._window = lag + settle + 1
        self._hist = deque(self._hist, maxlen=d + lag + 1)

    def retune(
        self,
        a: float | None = None,
        delay_steps: int | None = None,
        gain: Sequence[float] | None = None,
    ) -> None:
        """Change any subset of ``a``, ``delay_steps``, ``gain`` and recompute the windows.

        The map and the recent operating points are kept. All values are checked first: on
        ``ValueError`` nothing changes.
        """
        self._retune(
            self._a if a is None else a,
            self._d if delay_steps is None else delay_steps,
            self._gain if gain is None else gain,
            self._settle_tol,
        )

    @property
    def map(self) -> DriftMap:
        """The table being learned."""
        return self._map

    @property
    def a(self) -> float:
        """Sensor pole the windows were derived from."""
        return self._a

    @property
    def delay_steps(self) -> int:
        """The observer's delay ``d`` (steps)."""
        return self._d

    @property
    def gain(self) -> tuple[float, float]:
        """The observer gain ``(k1, k2)`` the windows were derived from."""
        return self._gain

    @property
    def settle_tol(self) -> float:
        """Residual share of a drift step accepted as settled (:func:`settling_steps`)."""
        return self._settle_tol

    @property
    def lag_steps(self) -> int:
        """``L``: the sensor lag's time constant in steps."""
        return self._lag

    @property
    def settle_steps(self) -> int:
        """``S``: θ̂'s settling time after a drift step, in steps."""
        return self._settle

    @property
    def window_steps(self) -> int:
        """``W = L + S + 1``: samples that must be steady (steps ``k-d-L-S .. k-d``)."""
        return self._window

    @property
    def attribution_steps(self) -> int:
        """``d + L``: θ̂_k is attributed to the operating point of step ``k - d - L``."""
        return self._d + self._lag

    @property
    def counters(self) -> dict[str, int]:
        """All counters by name."""
        return {
            "learned_steps": self.learned_steps,
            "gated_steps": self.gated_steps,
            "invalid_op_steps": self.invalid_op_steps,
            "invalid_theta_steps": self.invalid_theta_steps,
            "frozen_steps": self.frozen_steps,
            "map_estimates": self.map_estimates,
            "fallback_estimates": self.fallback_estimates,
        }

    # ----------------------------------------------------------------- per step

    def operating_point_valid(self, speed: float, fuel: float) -> bool:
        """True if ``(speed, fuel)`` is finite and within ``valid_speed`` x ``valid_fuel``."""
        return (
            _isfinite(speed)
            and _isfinite(fuel)
            and self._speed_lo <= speed <= self._speed_hi
            and self._fuel_lo <= fuel <= self._fuel_hi
        )

    def step(self, theta: float, speed: float, fuel: float) -> StepStatus:
        """One filter step: θ̂_k and the operating point at step k (NaN if unknown/stale).

        Returns what was done (also in :attr:`last_status`, and counted).
        """
        # 1. The newest operating point and its steady run.
        if self.operating_point_valid(speed, fuel):
            sp, fu = float(speed), float(fuel)
            if (
                self._anchor_ok
                and abs(sp - self._anchor_speed) <= self._anchor_tol_speed
                and abs(fu - self._anchor_fuel) <= self._anchor_tol_fuel
            ):
                self._run += 1
            else:
                self._anchor_ok = True
                self._anchor_speed, self._anchor_fuel = sp, fu
                self._anchor_tol_speed = _nearest_tol(
                    self._map.speed_breakpoints, self._tol_speed, sp
                )
                self._anchor_tol_fuel = _nearest_tol(
                    self._map.fuel_breakpoints, self._tol_fuel, fu
                )
                self._run = 1
            self._valid_run += 1
        else:
            sp = fu = math.nan
            self._anchor_ok = False
            self._run = 0
            self._valid_run = 0
        hist = self._hist
        hist.append((sp, fu, self._run, self._valid_run))
        if self.learning:
            self._map._now += 1  # ageing (P) of one step, lazily (DriftMap.age(1))
        # 2. What to do with theta-hat.
        if not _isfinite(theta):
            self.invalid_theta_steps += 1
            status = StepStatus.INVALID_THETA
        elif len(hist) <= self._d + self._lag:
            self.gated_steps += 1
            status = StepStatus.GATED
        else:
            _, _, run, valid_run = hist[-1 - self._d]
            if valid_run < self._window:
                self.invalid_op_steps += 1
                status = StepStatus.INVALID_OP
            elif run < self._window:
                self.gated_steps += 1
                status = StepStatus.GATED
            elif not self.learning:
                self.frozen_steps += 1
                status = StepStatus.FROZEN
            else:
                s_att, f_att, _, _ = hist[-1 - self._d - self._lag]
                self._map._update(s_att, f_att, float(theta), 1.0)
                self.learned_steps += 1
                status = StepStatus.LEARNED
        self.last_status = status
        return status

    def estimate(
        self, model: float, speed: float, fuel: float, theta_fallback: float
    ) -> tuple[float, bool]:
        """The causal map estimate ``m + Θ̂(n, m_f)`` at the current point, and whether it came
        from the map.

        Fallback (documented): where the operating point is invalid (non-finite, implausible,
        stale = NaN) or Θ̂ is NaN there (a needed node never learned), the result is
        ``m + θ_fallback`` (the caller passes θ̂, so the fallback is the observer's ``m + θ̂``)
        and the flag is False. Both cases are counted.
        """
        if self.operating_point_valid(speed, fuel):
            v = self._map.value(speed, fuel)
            if v == v:
                self.map_estimates += 1
                return model + v, True
        self.fallback_estimates += 1
        return model + theta_fallback, False

    def reset(self) -> None:
        """Empty the map (every node never learned). The recent operating points (gating) and
        the counters are kept: they describe the steps, not the map."""
        self._map.reset()

    def restart(self) -> None:
        """Forget the recent operating points (a clock jump: they belong to another time
        line); learning resumes once a window of steady points has been seen again. The map
        and the counters are kept."""
        self._hist.clear()
        self._anchor_ok = False
        self._run = 0
        self._valid_run = _NEVER_INVALID

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """State needed to continue: the map (:meth:`DriftMap.to_dict`) and the counters.

        The operating-point history is not included: after a restore, learning resumes once a
        window of steady points has been seen again.
        """
        return {"map": self._map.to_dict(), "counters": self.counters}

    def load_dict(self, d: object) -> None:
        """Restore :meth:`to_dict` data into this learner (its grid and map settings stay).

        Raises:
            ValueError: the map's grid differs from this learner's, or the data are corrupt;
                nothing changes then.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"map learner state must be a mapping, got {type(d).__name__}")
        if "map" not in d:
            raise ValueError("map learner state lacks the key: map")
        counters = d.get("counters", {})
        if not isinstance(counters, Mapping):
            raise ValueError("map learner counters must be a mapping")
        known = self.counters
        new: dict[str, int] = {}
        for name, v in counters.items():
            if name not in known:
                raise ValueError(f"map learner counters: unknown name {name!r}")
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"map learner counter {name} must be an integer >= 0, got {v!r}")
            new[str(name)] = int(v)
        self._map.load_state(d["map"])  # validates fully before changing anything
        for name, v in new.items():
            setattr(self, name, v)


def _range(name: str, value: object) -> tuple[float, float]:
    if not isinstance(value, (Sequence, np.ndarray)) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}")
    lo = _real(f"{name} low", value[0])
    hi = _real(f"{name} high", value[1])
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ValueError(f"{name} must be a pair with low < high, got {value!r}")
    return lo, hi


def _node_tolerances(bp: tuple[float, ...], tol: float) -> tuple[float, ...]:
    """Per breakpoint: ``tol`` times the smaller of the two adjacent cell widths."""
    widths = [b - a for a, b in itertools.pairwise(bp)]
    out = [tol * widths[0]]
    out += [tol * min(widths[i - 1], widths[i]) for i in range(1, len(bp) - 1)]
    out.append(tol * widths[-1])
    return tuple(out)


def _nearest_tol(bp: tuple[float, ...], tols: tuple[float, ...], x: float) -> float:
    """Tolerance of the breakpoint nearest to ``x`` (clamped onto the grid)."""
    i, t = _cell(bp, x)
    return tols[i] if t < 0.5 else tols[i + 1]
