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
* :class:`MapLearner`, which feeds the table causally from what the sensor says: its
  innovation through the sensor's delay and lag, attributed to the operating points the sensor
  was seeing (a block Kalman update over the nodes), the combination of the map with θ̂,
  counters, the estimate with its fallback, checkpoints. (The 0.2 learner fed it from a settled
  θ̂, with steadiness gating; that is gone.)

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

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

#: Domain of every variance setting and node variance (ppm²). Above ``VAR_MAX`` (a standard
#: deviation of 10 000 ppm, beyond any valid_range span) a variance says nothing more than
#: "unknown", and ``1 / p`` must stay far from underflow; below ``VAR_MIN`` the inverse
#: ``1 / p`` of the information form (:meth:`DriftMap._learn_block`) loses its precision. Both
#: bounds keep the update finite and > 0 for every allowed setting (issue 15 item 4).
VAR_MIN = 1e-6
VAR_MAX = 1e8
#: Default bound of a node value, ``±`` the default valid_range span (ppm).
DEFAULT_VALUE_LIMIT = 5500.0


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
        value_limit: float = DEFAULT_VALUE_LIMIT,
    ) -> None:
        self._sbp = validate_breakpoints("speed_breakpoints", speed_breakpoints)
        self._fbp = validate_breakpoints("fuel_breakpoints", fuel_breakpoints)
        self._settings = MapSettings(
            process_var, measurement_var, initial_var, max_var, init_weight
        )
        lim = _real("value_limit", value_limit)
        if not (0.0 < lim <= 1e12):
            raise ValueError(f"value_limit must be in (0, 1e12] ppm, got {value_limit!r}")
        #: Every node value stays within ``±value_limit`` (ppm; the valid_range span).
        self.value_limit = lim
        self._nf = len(self._fbp)
        self._size = len(self._sbp) * self._nf
        self._sbp_a = np.asarray(self._sbp, dtype=np.float64)
        self._fbp_a = np.asarray(self._fbp, dtype=np.float64)
        self._val: FloatArray = np.empty(0)
        self._var: FloatArray = np.empty(0)
        self._cnt: IntArray = np.empty(0, dtype=np.int64)
        self._t: IntArray = np.empty(0, dtype=np.int64)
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
        self._val = np.full(n, math.nan)
        self._var = np.full(n, self._settings.initial_var)
        self._cnt = np.zeros(n, dtype=np.int64)
        self._t = np.zeros(n, dtype=np.int64)
        self._now = 0

    # ----------------------------------------------------------------- node state

    def _var_now(self, k: int) -> float:
        """Variance of node ``k`` after the ageing (P) accumulated since its last update."""
        p = float(self._var[k])
        if self._val[k] != self._val[k]:  # never learned: the prior, not aged
            return p
        p += int(self._now - self._t[k]) * self._settings.process_var
        pmax = self._settings.max_var
        return pmax if p > pmax else p

    def _vars_now(self) -> FloatArray:
        """:meth:`_var_now` of every node (vectorised)."""
        st = self._settings
        aged = np.minimum(self._var + (self._now - self._t) * st.process_var, st.max_var)
        out: FloatArray = np.where(np.isnan(self._val), self._var, aged)
        return out

    @property
    def values(self) -> FloatArray:
        """Node values (ppm), NaN for nodes never learned; a copy, speed-major."""
        out: FloatArray = self._val.reshape(self.shape).copy()
        return out

    @property
    def variances(self) -> FloatArray:
        """Node variances (ppm²) as of now (ageing included); a copy, speed-major."""
        return self._vars_now().reshape(self.shape)

    @property
    def counts(self) -> IntArray:
        """Number of updates each node received (with non-zero weight); a copy."""
        out: IntArray = self._cnt.reshape(self.shape).copy()
        return out

    @property
    def learned(self) -> npt.NDArray[np.bool_]:
        """True for nodes that have a value."""
        return np.isfinite(self.values)

    @property
    def coverage(self) -> float:
        """Share of nodes that have learned, in [0, 1]."""
        return int(np.count_nonzero(np.isfinite(self._val))) / self._size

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
        return float(self.values_at(np.array([float(speed)]), np.array([float(fuel)]))[0])

    def corners(
        self, speed: FloatArray, fuel: FloatArray
    ) -> tuple[IntArray, FloatArray]:
        """Vectorised bilinear corners: node indices ``(n, 4)`` and weights ``(n, 4)`` of nodes
        ``(i, j), (i, j+1), (i+1, j), (i+1, j+1)`` (module docstring; clamped outside the
        grid). Non-finite points get weights 0 (and node 0)."""
        ok = np.isfinite(speed) & np.isfinite(fuel)
        s = np.where(ok, speed, self._sbp[0])
        f = np.where(ok, fuel, self._fbp[0])
        sb, fb = self._sbp_a, self._fbp_a
        i = np.minimum(np.maximum(np.searchsorted(sb, s, side="right") - 1, 0), sb.size - 2)
        j = np.minimum(np.maximum(np.searchsorted(fb, f, side="right") - 1, 0), fb.size - 2)
        t = np.minimum(np.maximum((s - sb[i]) / (sb[i + 1] - sb[i]), 0.0), 1.0)
        u = np.minimum(np.maximum((f - fb[j]) / (fb[j + 1] - fb[j]), 0.0), 1.0)
        k = (i * self._nf + j).astype(np.int64)
        nf = self._nf
        idx = np.empty((k.size, 4), dtype=np.int64)
        idx[:, 0] = k
        idx[:, 1] = k + 1
        idx[:, 2] = k + nf
        idx[:, 3] = k + nf + 1
        w = np.empty((k.size, 4))
        t1, u1 = 1.0 - t, 1.0 - u
        w[:, 0] = t1 * u1
        w[:, 1] = t1 * u
        w[:, 2] = t * u1
        w[:, 3] = t * u
        w[~ok] = 0.0
        return idx, w

    def values_at(self, speed: FloatArray, fuel: FloatArray) -> FloatArray:
        """Vectorised :meth:`value`: Θ̂ at each point (NaN: not finite, or a needed node never
        learned). Element-wise, so one point gives the same number alone or in a batch."""
        if speed.size == 0:
            return np.empty(0)
        idx, w = self.corners(speed, fuel)
        return self._interpolate(self._val[idx], w)[0]

    def _interpolate(self, v: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Θ̂ from the corner values ``v`` (NaN: never learned) and weights ``w`` (all 0: no
        point), both ``(n, 4)``: the support rule of the module docstring, element-wise; and
        the renormalised weights ``h`` (0 off the support)."""
        unlearned = np.isnan(v)
        pos = w > 0.0
        used = pos & ~unlearned
        missing = (pos & unlearned & (w >= self._settings.init_weight)).any(axis=1)
        wu = np.where(used, w, 0.0)
        total = ((wu[:, 0] + wu[:, 1]) + wu[:, 2]) + wu[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where((total != 1.0)[:, None], wu / total[:, None], wu)
            terms = np.where(used, h * v, 0.0)
        acc = ((terms[:, 0] + terms[:, 1]) + terms[:, 2]) + terms[:, 3]
        out: FloatArray = np.where(missing | (total == 0.0), math.nan, acc)
        return out, h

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
            lim = self.value_limit
            val[k] = min(max(v + (hp / s) * e, -lim), lim)  # (U3), (U4), bounded
            var[k] = max(p - hp * hp / s, VAR_MIN)  # (U5), > 0
            tt[k] = now
            cnt[k] += 1

    # ----------------------------------------------------------------- (de)serialisation

    def to_dict(self) -> dict[str, Any]:
        """The map as plain data (lists of rows, speed-major; NaN for nodes never learned).

        Keys: ``format``, ``version``, ``speed_breakpoints``, ``fuel_breakpoints``, ``values``,
        ``variances``, ``counts``, ``settings`` (the five :class:`MapSettings` values).
        """
        nf = self._nf
        var = self._vars_now().tolist()
        val = _nan_list(self._val)
        cnt = self._cnt.tolist()
        rows = range(len(self._sbp))
        return {
            "format": MAP_FORMAT,
            "version": _MAP_VERSION,
            "speed_breakpoints": list(self._sbp),
            "fuel_breakpoints": list(self._fbp),
            "values": [val[i * nf:(i + 1) * nf] for i in rows],
            "variances": [var[i * nf:(i + 1) * nf] for i in rows],
            "counts": [cnt[i * nf:(i + 1) * nf] for i in rows],
            "settings": self._settings.to_dict(),
        }

    @classmethod
    def from_dict(
        cls,
        d: object,
        expected_speed_bp: Sequence[float] | None = None,
        expected_fuel_bp: Sequence[float] | None = None,
        settings: MapSettings | None = None,
        value_limit: float = DEFAULT_VALUE_LIMIT,
    ) -> DriftMap:
        """A map from :meth:`to_dict` data (e.g. a YAML map file), validated.

        Required keys: ``speed_breakpoints``, ``fuel_breakpoints``, ``values``, ``variances``,
        ``counts``. ``settings`` is optional (defaults for missing entries); an explicit
        ``settings`` argument replaces the file's. Values are NaN (never learned) or finite and
        within ``±value_limit`` (the valid_range span); variances finite and > 0 (outside
        ``[VAR_MIN, max_var]`` they are clamped into it); counts integers >= 0, and 0 where the
        value is NaN. Nodes never learned get variance ``initial_var``.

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
            if math.isinf(v) or abs(v) > value_limit:
                raise ValueError(f"values{where} must be NaN or within ±{value_limit:g} ppm "
                                 f"(the valid_range span), got {v!r}")
            p = variances[k]
            if not (0.0 < p < math.inf):
                raise ValueError(f"variances{where} must be finite and > 0, got {p!r}")
            n = counts[k]
            if not (math.isfinite(n) and n >= 0 and n == int(n)):
                raise ValueError(f"counts{where} must be an integer >= 0, got {n!r}")
            if v != v and n != 0:
                raise ValueError(f"values{where} is NaN (never learned) but counts{where} is {n:g}")
        out = cls(sbp, fbp, **settings.to_dict(), value_limit=value_limit)
        out._val = np.array(values, dtype=np.float64)
        out._var = np.array([
            settings.initial_var if v != v else min(max(p, VAR_MIN), settings.max_var)
            for v, p in zip(values, variances)
        ], dtype=np.float64)
        out._cnt = np.array([int(n) for n in counts], dtype=np.int64)
        return out

    def load_state(self, d: object) -> None:
        """Replace this map's nodes with those of ``d`` (:meth:`from_dict` data) on the same
        grid, keeping this map's settings. On ``ValueError`` nothing changes."""
        other = DriftMap.from_dict(d, self._sbp, self._fbp, settings=self._settings,
                                   value_limit=self.value_limit)
        self._val, self._var, self._cnt = other._val, other._var, other._cnt
        self._t = np.zeros(self._size, dtype=np.int64)
        self._now = 0


def _nan_list(values: FloatArray) -> list[float]:
    """``values`` as a list of floats, every NaN the one ``math.nan`` object (so two lists of
    the same map compare equal)."""
    return [math.nan if v != v else v for v in values.tolist()]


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
    return dims, _nan_list(drift_map._val)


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


#: Steps per learning block of :class:`MapLearner` (the map is updated once per block).
BLOCK_STEPS = 32
# Lag-filtered weights below this are folded into the known part of the prediction (exact: the
# node's value at that time), so the active set stays the recently visited nodes.
_G_TINY = 1e-9
#: Sensor samples in the exponential window of the combination weight λ (eq. C).
_COMBINE_WINDOW = 1000
# A step counts as an update of a node when its lag-filtered weight is at least this.
_COUNT_WEIGHT = 1e-3


class MapLearner:
    r"""Learns a :class:`DriftMap` causally from what the sensor says (the innovation through
    the sensor's delay and lag; Guardiola, Pla, Blanco-Rodríguez, Eriksson 2013).

    Call :meth:`run` with consecutive filter steps ``k``: the observer's θ̂_k, its filter input
    ``u_k = m_{k-d}`` (the delayed model), the sensor value ``y_k`` where it updated the observer
    (NaN elsewhere) and the operating point ``(n_k, m_f,k)`` sampled at step ``k`` (NaN when
    unknown, stale or implausible). Nothing looks ahead.

    Measurement model. The sensor shows, through its pure delay ``d`` and its first-order lag
    ``a`` (paper eqs. 1-2), the true NOx of step ``k - d``, which is the model value plus the
    drift at the operating point the engine had then::

        x_f,k = a x_f,k-1 + (1 - a) (m_{k-d} + Θ(op_{k-d})),     y_k = x_f,k + v_k       (M1)

    With the map's node values ``θ`` (vector over all nodes) and the bilinear weights
    ``h_k = h(op_{k-d})`` (zeros off the four corners), ``Θ(op_{k-d}) = h_kᵀ θ``. Where the map
    cannot say (the operating point invalid, or a corner never learned) the observer's θ̂_k
    stands in for that share ``s_k = 1 - Σ h_k`` (it is known, not estimated). Taking θ constant
    over the lag's memory, (M1) is linear in θ::

        ŷ_k = z_k + g_kᵀ θ                                                              (M2)
        z_k = a z_k-1 + (1 - a) (m_{k-d} + s_k θ̂_k)          known part
        g_k = a g_k-1 + (1 - a) h_k                           lag-filtered weights (the row)

    so the measurement row of the sensor at step ``k`` is ``g_k``: the weights of the operating
    points of the last few lag time constants, each with its share of the sensor's response.
    A point the engine only passed through in a transient still gets its share; nothing needs
    the engine to dwell or θ̂ to settle, and the noise ratio of the observer does not enter.
    Start (and after a clock jump): ``z`` = the first sensor value, ``g = 0`` (as the observer
    starts its ``x_f`` at the sensor, DESIGN §3).

    Update (a Kalman filter over the node values, random walk ``θ_k = θ_k-1 + η``,
    ``η ~ N(0, q_w I)``; measurement (M2) with noise ``r`` = ``measurement_var``). For speed the
    measurements are taken in blocks of ``B`` = :data:`BLOCK_STEPS` steps: per block, with ``G``
    the rows ``g_k`` of its steps with a sensor sample (restricted to the active nodes ``A``,
    those with a non-zero weight), ``e = y - z - G θ_A`` the innovations and ``P`` the prior
    (diagonal, aged: ``p <- min(p + n q_w, p_max)``, eq. P of the module docstring)::

        J   = P⁻¹ + Gᵀ G / r                      information                         (B1)
        θ_A <- θ_A + J⁻¹ Gᵀ e / r                                                      (B2)
        p_A <- diag(J⁻¹)                          covariance kept diagonal (SKF)       (B3)

    (B1)-(B3) are the exact Kalman update of the block's measurements taken together from a
    diagonal prior; keeping only the diagonal afterwards is the simplified Kalman filter of
    Guardiola et al. 2013 (each node carries its own variance), the variance cap ``p_max`` and the
    random-walk forgetting are those of Höckerdal, Eriksson and Frisk 2012. Numerically (B1) is
    solved in the scaled form ``J' = I + D Gᵀ G D / r``, ``D = P^½`` (eigenvalues >= 1); values
    are kept within ``±value_limit`` and variances within ``[VAR_MIN, p_max]``, and a block whose
    solution is not finite is dropped (counted in ``numeric_skips``).

    A node never learned starts when a step of the block weighs it with at least
    ``init_weight`` (w_0): prior mean θ̂ (the observer's drift at the block's first step, the
    best global guess), prior variance ``initial_var``. The map is updated at the end of each
    block (every ``B`` steps; at 10 Hz 3.2 s); :meth:`run` returns, for each step, Θ̂ at that
    step's own (current, not delayed) operating point from the map as it was before the step
    (blocks completed at earlier steps), the same for any way the steps are cut into calls, so
    the node (one step per call) and replay (thousands) give the same numbers.

    Combination with θ̂ (forecast combination, Bates and Granger 1969; docs/drift-map.md). Where
    the drift does not depend on the operating point the map only adds its estimation noise to
    what θ̂ has, so the estimate is ``Θ̃_k = λ Θ̂_k + (1 - λ) θ̂_k`` (E), with ``λ`` the
    least-squares weight of the two predictions of each sensor sample: the map's (M2) before the
    block's update, ``ŷ``, and ``z_o``, the same lag fed with ``m_{k-d} + θ̂_{k-d}``::

        λ = clip(Σ e_o (ŷ - z_o) / Σ (ŷ - z_o)², 0, 1),   e_o = y - z_o                 (C)

    exponentially weighted over :data:`_COMBINE_WINDOW` samples and updated per block (the
    sensor noise cancels in ``ŷ - z_o``). The first :attr:`combine_warmup` samples after the
    observer starts (its start transient, ``DriftStd.warmup_updates``) are left out of the sums,
    ``λ = 1`` meanwhile: θ̂ is still converging then, and the transient's large differences would
    hold λ up for a whole window after θ̂ has converged (on a global drift the map estimate was
    1-4 % worse than ``m + θ̂`` for that).

    Cost: per block a handful of numpy operations on ``B x |A|`` arrays (``|A|`` about 4-12
    nodes), independent of the grid's size but for an O(N M) scaling of the carried weights.

    Args:
        drift_map: the table to learn into (shared: the learner updates it in place).
        a: sensor pole, ``0 <= a < 1``.
        delay_steps: the observer's delay ``d`` (steps), ``>= 0``.
        learning: learn (True) or keep the map frozen (the prediction is still carried).
        valid_speed, valid_fuel: inclusive plausible ranges; points outside are invalid.
        block_steps: ``B``, >= 1.

    Raises:
        ValueError: any argument out of its domain, naming it.
    """

    def __init__(
        self,
        drift_map: DriftMap,
        *,
        a: float,
        delay_steps: int,
        learning: bool = True,
        valid_speed: tuple[float, float] = (0.0, math.inf),
        valid_fuel: tuple[float, float] = (0.0, math.inf),
        block_steps: int = BLOCK_STEPS,
        common_var: float | None = None,
    ) -> None:
        if not isinstance(drift_map, DriftMap):
            raise ValueError(f"drift_map must be a DriftMap, got {type(drift_map).__name__}")
        self._map = drift_map
        self._speed_lo, self._speed_hi = _range("valid_speed", valid_speed)
        self._fuel_lo, self._fuel_hi = _range("valid_fuel", valid_fuel)
        if isinstance(block_steps, bool) or not isinstance(block_steps, (int, np.integer)) \
                or not 1 <= block_steps <= 100_000:
            raise ValueError(f"block_steps must be an integer in [1, 100000], got {block_steps!r}")
        self._block = int(block_steps)
        cv = drift_map.settings.process_var if common_var is None else _real("common_var",
                                                                               common_var)
        if not (0.0 <= cv <= VAR_MAX):
            raise ValueError(f"common_var must be in [0, {VAR_MAX:g}], got {common_var!r}")
        self._common_var = cv
        self.learning = bool(learning)
        self._a = 0.0
        self._d = 0
        self._hist_s: FloatArray = np.empty(0)
        self._hist_th: FloatArray = np.empty(0)
        self._hist_f: FloatArray = np.empty(0)
        self._retune(a, delay_steps)
        self._pending: list[tuple[Any, ...]] = []
        self._n_pending = 0
        self._started = False
        self._z = 0.0
        self._g: FloatArray = np.zeros(drift_map._size)
        self._zo = 0.0  # the observer-like predictor of eq. (C)
        self._ca = 0.0  # the sums of eq. (C)
        self._cb = 0.0
        self._lam = 1.0  # λ of eq. (E)
        self._combine_seen = 0  # sensor samples since the observer (re)started
        self._combine_warmup = 0
        #: Steps seen.
        self.steps = 0
        #: Steps whose sensor sample entered the map.
        self.learned_steps = 0
        #: Steps without a sensor sample (warm-up, outage, hold_drift): nothing to learn from.
        self.no_sensor_steps = 0
        #: Steps whose delayed operating point was missing, stale or implausible (θ̂ stands in).
        self.invalid_op_steps = 0
        #: Steps with a sensor sample while learning was off.
        self.frozen_steps = 0
        #: Blocks dropped because their solution was not finite.
        self.numeric_skips = 0
        #: Estimates answered from the map / with the fallback (counted by the pipeline).
        self.map_estimates = 0
        self.fallback_estimates = 0

    # ----------------------------------------------------------------- configuration

    def _retune(self, a: object, delay_steps: object) -> None:
        a_ = _real("a", a)
        if not (0.0 <= a_ < 1.0):
            raise ValueError(f"a must be in [0, 1), got {a!r}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)):
            raise ValueError(f"delay_steps must be an integer, got {delay_steps!r}")
        d = int(delay_steps)
        if d < 0:
            raise ValueError(f"delay_steps must be >= 0, got {d}")
        self._a, self._d = a_, d
        # The operating points of the last d steps (NaN: unknown), oldest first.
        keep_s, keep_f = self._hist_s[self._hist_s.size - d:], self._hist_f[self._hist_f.size - d:]
        keep_t = self._hist_th[self._hist_th.size - d:]
        if d == 0:
            keep_s = keep_f = keep_t = np.empty(0)
        pad = d - keep_s.size
        self._hist_s = np.concatenate((np.full(pad, math.nan), keep_s))
        self._hist_f = np.concatenate((np.full(pad, math.nan), keep_f))
        self._hist_th = np.concatenate((np.full(d - keep_t.size, math.nan), keep_t))
        b = self._block
        k = np.arange(b)
        lag = np.subtract.outer(k, k)
        with np.errstate(over="ignore", under="ignore"):
            self._pow = a_ ** (k + 1.0)  # a^(k+1)
            self._tri = np.where(lag >= 0, (1.0 - a_) * a_ ** np.maximum(lag, 0), 0.0)

    def retune(self, a: float | None = None, delay_steps: int | None = None) -> None:
        """Change ``a`` and/or ``delay_steps``; the map and the carried prediction are kept.
        Validated first: on ``ValueError`` nothing changes."""
        self._retune(self._a if a is None else a, self._d if delay_steps is None else delay_steps)

    @property
    def map(self) -> DriftMap:
        """The table being learned."""
        return self._map

    @property
    def a(self) -> float:
        """Sensor pole of the measurement model (M1)."""
        return self._a

    @property
    def delay_steps(self) -> int:
        """The sensor's delay ``d`` (steps)."""
        return self._d

    @property
    def block_steps(self) -> int:
        """``B``: steps per map update."""
        return self._block

    @property
    def pending_steps(self) -> int:
        """Steps waiting for the current block to complete."""
        return self._n_pending

    @property
    def combine_warmup(self) -> int:
        """Sensor samples after the observer (re)starts left out of λ's sums (eq. C)."""
        return self._combine_warmup

    @combine_warmup.setter
    def combine_warmup(self, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"combine_warmup must be an integer >= 0, got {n!r}")
        self._combine_warmup = int(n)

    def observer_restarted(self) -> None:
        """The observer's θ̂ started again (reset): λ's evidence is forgotten, λ = 1 through
        the new start transient (eq. C). The map and the carried prediction are kept."""
        self._ca = self._cb = 0.0
        self._lam = 1.0
        self._combine_seen = 0

    @property
    def counters(self) -> dict[str, int]:
        """All counters by name."""
        return {
            "steps": self.steps,
            "learned_steps": self.learned_steps,
            "no_sensor_steps": self.no_sensor_steps,
            "invalid_op_steps": self.invalid_op_steps,
            "frozen_steps": self.frozen_steps,
            "numeric_skips": self.numeric_skips,
            "map_estimates": self.map_estimates,
            "fallback_estimates": self.fallback_estimates,
        }

    def status(self) -> str:
        """One line: what the map learned, and if nothing, why."""
        m = self._map
        n = int(np.count_nonzero(m.learned))
        if n:
            return f"{n} of {m._size} nodes learned from {self.learned_steps} sensor samples"
        if not self.learning and self.frozen_steps:
            return "nothing learned: learning is off (drift_map.learning false)"
        seen = self.steps
        if self.invalid_op_steps >= seen > 0:
            return ("nothing learned: no valid operating point (engine/speed, engine/fuel_mass "
                    "missing, stale or outside drift_map.speed_range / fuel_range)")
        if self.no_sensor_steps >= seen > 0:
            return "nothing learned: no sensor sample updated the observer (outage or hold)"
        return "nothing learned yet"

    # ----------------------------------------------------------------- per step

    def operating_point_valid(self, speed: float, fuel: float) -> bool:
        """True if ``(speed, fuel)`` is finite and within ``valid_speed`` x ``valid_fuel``."""
        return (
            _isfinite(speed)
            and _isfinite(fuel)
            and self._speed_lo <= speed <= self._speed_hi
            and self._fuel_lo <= fuel <= self._fuel_hi
        )

    def valid_points(self, speed: FloatArray, fuel: FloatArray) -> npt.NDArray[np.bool_]:
        """Vectorised :meth:`operating_point_valid`."""
        with np.errstate(invalid="ignore"):
            out: npt.NDArray[np.bool_] = (
                np.isfinite(speed) & np.isfinite(fuel)
                & (speed >= self._speed_lo) & (speed <= self._speed_hi)
                & (fuel >= self._fuel_lo) & (fuel <= self._fuel_hi)
            )
        return out

    def run(
        self, theta: FloatArray, u: FloatArray, y: FloatArray, speed: FloatArray,
        fuel: FloatArray, marks: Sequence[int] = (),
    ) -> tuple[FloatArray, list[tuple[tuple[tuple[str, int, int], ...], list[float]]]]:
        """Consecutive steps (class docstring); returns Θ̂ at each step's operating point from
        the map before the step (NaN: invalid point, or a needed node never learned), and the
        map (:func:`map_array` fields) after the first ``k`` steps for each ``k`` in the
        sorted ``marks``."""
        n = theta.size
        snaps: list[tuple[tuple[tuple[str, int, int], ...], list[float]]] = []
        pend = [k for k in marks if k <= 0]
        for _ in pend:
            snaps.append(map_array(self._map))
        todo = [min(int(k), n) for k in marks if k > 0]
        if n == 0:
            for _ in todo:
                snaps.append(map_array(self._map))
            return np.empty(0), snaps
        m = self._map
        ok = self.valid_points(speed, fuel)
        sp = np.where(ok, speed, math.nan)
        fu = np.where(ok, fuel, math.nan)
        d = self._d
        if d:
            hs = np.concatenate((self._hist_s, sp))
            hf = np.concatenate((self._hist_f, fu))
            ht = np.concatenate((self._hist_th, theta))
            s_del, f_del, th_del = hs[:n], hf[:n], ht[:n]
            self._hist_s, self._hist_f, self._hist_th = hs[n:], hf[n:], ht[n:]
        else:
            s_del, f_del, th_del = sp, fu, theta
        idx_now, w_now = m.corners(sp, fu)
        idx_del, w_del = m.corners(s_del, f_del)
        have_y = np.isfinite(y)
        op_ok = np.isfinite(s_del)
        self.steps += n  # counted as they arrive (the diagnostics are current)
        self.invalid_op_steps += n - int(np.count_nonzero(op_ok))
        self.no_sensor_steps += n - int(np.count_nonzero(have_y))
        # Eq. (C)'s input: the causal m + θ̂ of the time the sensor shows (θ̂ delayed by d).
        xo = u + np.where(np.isnan(th_del), theta, th_del)
        corner_vals = np.empty((n, 4))
        lam = np.empty(n)
        b = self._block
        i = 0
        ti = 0
        while i < n:
            j = min(n, i + b - self._n_pending)
            if ti < len(todo):
                j = min(j, todo[ti])
            ci = idx_now[i:j]
            corner_vals[i:j] = m._val[ci]  # the map before these steps
            lam[i:j] = self._lam
            self._pending.append((theta[i:j], u[i:j], y[i:j], idx_del[i:j], w_del[i:j],
                                  have_y[i:j], op_ok[i:j], xo[i:j]))
            self._n_pending += j - i
            if self._n_pending == b:
                parts = self._pending
                self._pending = []
                self._n_pending = 0
                if len(parts) == 1:
                    self._learn_block(*parts[0])
                else:
                    self._learn_block(*(np.concatenate([p[c] for p in parts])
                                        for c in range(8)))
            i = j
            while ti < len(todo) and todo[ti] <= i:
                snaps.append(map_array(m))
                ti += 1
        value, _ = m._interpolate(corner_vals, w_now)
        out: FloatArray = np.where(lam == 1.0, value, lam * value + (1.0 - lam) * theta)  # (E)
        return out, snaps

    def _learn_block(
        self, th: FloatArray, u: FloatArray, y: FloatArray, idx: IntArray, w: FloatArray,
        have_y: npt.NDArray[np.bool_], op_ok: npt.NDArray[np.bool_], xo: FloatArray,
    ) -> None:
        """Eqs. (M2), (B1)-(B3) over one block of ``B`` steps (class docstring)."""
        m = self._map
        st = m._settings
        n = th.size
        ny = int(np.count_nonzero(have_y))
        if not self._started:
            first = np.flatnonzero(have_y)
            if first.size == 0:
                return
            k0 = int(first[0])
            self._started = True
            self._z = self._zo = float(y[k0])
            self._g = np.zeros(m._size)
            ny -= 1
            k0 += 1
            if k0 == n:
                return
            th, u, y, idx, w, have_y = th[k0:], u[k0:], y[k0:], idx[k0:], w[k0:], have_y[k0:]
            xo = xo[k0:]
            n -= k0
        val = m._val
        learning = self.learning
        vi = val[idx]
        unlearned = np.isnan(vi)
        some_unlearned = bool(unlearned.any())
        if learning:
            m._now += n  # ageing (P) of the block's steps, lazily
            if some_unlearned:
                need = (w >= st.init_weight) & (w > 0.0) & unlearned
                if need.any():
                    new = np.unique(idx[need])
                    val[new] = min(max(float(th[0]), -m.value_limit), m.value_limit)
                    m._var[new] = st.initial_var
                    m._t[new] = m._now
                    vi = val[idx]
                    unlearned = np.isnan(vi)
        mapped = (w > 0.0) & ~unlearned if some_unlearned else w > 0.0
        wm = np.where(mapped, w, 0.0)
        # Known input: θ̂ for the share the map lacks.
        x = u + (1.0 - np.add.reduce(wm, axis=1)) * th
        g = self._g
        mask = g != 0.0
        mi = idx[mapped]
        mask[mi] = True
        act = np.flatnonzero(mask)
        tri = self._tri[:n, :n]
        pw = self._pow[:n]
        na = act.size
        # One lag filter for the rows g (na columns), the known part z and, eq. (C), the same
        # lag fed with the causal m + θ̂ of the time the sensor shows.
        h = np.zeros((n, na + 2))
        if na:
            h[np.nonzero(mapped)[0], np.searchsorted(act, mi)] = wm[mapped]
        h[:, na] = x
        h[:, na + 1] = xo
        start = np.empty(na + 2)
        start[:na] = g[act]
        start[na] = self._z
        start[na + 1] = self._zo
        lagged = np.multiply.outer(pw, start) + tri @ h
        last = lagged[-1]
        ly = lagged[have_y] if ny < n else lagged  # the rows of the sensor samples
        yv = y[have_y] if ny < n else y
        zz_y = ly[:, na]
        zo_y = ly[:, na + 1]
        g_end = g * pw[-1]
        pred_y = zz_y
        if na:
            gv = ly[:, :na]
            pred_y = zz_y + gv @ val[act]  # the map's prediction before the block's update
            if ny and learning:
                self._update(act, gv, yv - zz_y, ny, n)
            elif ny:
                self.frozen_steps += ny
            g_end[act] = last[:na]
        elif not learning:
            self.frozen_steps += ny
        z_end = float(last[na])
        tiny = (g_end != 0.0) & (g_end < _G_TINY)
        if tiny.any():
            z_end += float(g_end[tiny] @ val[tiny])
            g_end[tiny] = 0.0
        self._z = z_end
        self._g = g_end
        self._zo = float(last[na + 1])
        self._combine_seen += ny
        if ny and self._combine_seen > self._combine_warmup:
            e_obs = yv - zo_y
            diff = pred_y - zo_y  # = e_obs - e_map: the sensor noise cancels
            beta = (1.0 - 1.0 / _COMBINE_WINDOW) ** ny
            ca = beta * self._ca + float(e_obs @ diff)
            cb = beta * self._cb + float(diff @ diff)
            if math.isfinite(ca) and math.isfinite(cb):
                self._ca, self._cb = ca, cb
                self._lam = min(max(ca / cb, 0.0), 1.0) if cb > 0.0 else 1.0

    def _update(self, act: IntArray, gv: FloatArray, ey: FloatArray, ny: int, n: int) -> None:
        """(B1)-(B3) on the active nodes ``act`` and the block's common offset ``c``: rows
        ``gv``, ``ey = y - z``, ``n`` steps in the block (class docstring)."""
        m = self._map
        st = m._settings
        val = m._val
        va = val[act]
        e = ey - gv @ va
        p = np.minimum(m._var[act] + (m._now - m._t[act]) * st.process_var, st.max_var)
        na = act.size
        pc = n * self._common_var
        sq = np.empty(na + 1)
        sq[:na] = p
        sq[na] = pc
        np.sqrt(sq, out=sq)
        gs = np.empty((gv.shape[0], na + 1))
        gs[:, :na] = gv
        gs[:, na] = np.add.reduce(gv, axis=1)  # the common offset: the row's whole weight
        gs *= sq
        r = st.measurement_var
        jj = gs.T @ gs
        jj /= r
        jj.flat[:: na + 2] += 1.0  # J' = I + D Gᵀ G D / r
        with np.errstate(all="ignore"):
            try:
                jinv = np.linalg.inv(jj)
            except np.linalg.LinAlgError:
                self.numeric_skips += 1
                return
            delta = sq * (jinv @ (gs.T @ e)) / r  # (B2)
            pnew = p * jinv.diagonal()[:na]  # (B3)
        if not math.isfinite(float(np.add.reduce(delta)) + float(np.add.reduce(pnew))):
            self.numeric_skips += 1
            return
        lim = m.value_limit
        if pc > 0.0:  # (B4): the common offset moves every node that has a value (NaN stays)
            val += delta[na]
            va = val[act]
        val[act] = va + delta[:na]
        np.minimum(np.maximum(val, -lim, out=val), lim, out=val)
        m._var[act] = np.minimum(np.maximum(pnew, VAR_MIN), st.max_var)
        m._t[act] = m._now
        m._cnt[act] += (gv >= _COUNT_WEIGHT).sum(axis=0)  # (count_nonzero(axis=) is slow)
        self.learned_steps += ny

    def reset(self) -> None:
        """Empty the map (every node never learned); the carried prediction's map part moves
        to its known part. The counters are kept: they describe the steps, not the map."""
        g = self._g
        if self._started and g.any():
            val = self._map._val
            fin = g != 0.0
            self._z += float(g[fin] @ val[fin])
        self._g = np.zeros(self._map._size)
        self._ca = self._cb = 0.0
        self._lam = 1.0
        self._map.reset()

    def restart(self) -> None:
        """Forget the delayed operating points and the carried prediction (a clock jump: they
        belong to another time line); the next sensor sample starts the prediction again. The
        map and the counters are kept."""
        self._hist_s = np.full(self._d, math.nan)
        self._hist_f = np.full(self._d, math.nan)
        self._hist_th = np.full(self._d, math.nan)
        self._pending = []
        self._n_pending = 0
        self._started = False
        self._z = 0.0
        self._g = np.zeros(self._map._size)

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """State needed to continue: the map (:meth:`DriftMap.to_dict`) and the counters.

        The carried prediction is not included: after a restore, the next sensor sample starts
        it again (:meth:`restart`)."""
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
            if name in _OLD_COUNTERS:
                continue  # a checkpoint of the 0.2 learner
            if name not in known:
                raise ValueError(f"map learner counters: unknown name {name!r}")
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"map learner counter {name} must be an integer >= 0, got {v!r}")
            new[str(name)] = int(v)
        self._map.load_state(d["map"])  # validates fully before changing anything
        for name, v in new.items():
            setattr(self, name, v)
        self.restart()


#: Counter names of the 0.2 learner (gating on a settled θ̂), accepted and ignored on restore.
_OLD_COUNTERS = frozenset({"gated_steps", "invalid_theta_steps"})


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
