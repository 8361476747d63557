r"""Operating-point drift map Θ(n, m_f): the look-up table the learner adapts (paper §6.2).

The drift observer's θ̂_k is late: the sensor shows the engine as it was ``d`` steps (and the
sensor's lag) ago, so after a change of operating point ``m + θ̂`` carries the old point's drift
for the delay, the lag and the filter's settling time. The paper's causal alternative (end of
its §6.2): learn the drift as a look-up table over engine speed ``n`` (rpm) and injected fuel
mass ``m_f`` (mg/stroke) and correct the model with the table's value at the *current* point::

    estimate_k = m_k + Θ̂(n_k, m_f,k)

This module owns :class:`DriftMap`, the table (numpy only, free of ROS): its grid, bilinear
interpolation (clamped outside the grid), each node's estimator state (value, variance and
count of a Kalman filter over the table with random-walk forgetting and a variance cap; the
learner carries the nodes' correlations), its dict form (the map file's content) and its
``std_msgs/Float64MultiArray`` form. :class:`~.map_learner.MapLearner` feeds it from the sensor.

Interpolation. Breakpoints ``n_0 < ... < n_{N-1}`` and ``f_0 < ... < f_{M-1}``; node values
``θ_{i,j}``. For a point ``(n, f)`` with ``n_i <= n <= n_{i+1}`` (the edge cell outside the grid)::

    t = clip((n - n_i) / (n_{i+1} - n_i), 0, 1),   s = clip((f - f_j) / (f_{j+1} - f_j), 0, 1)
    w = [(1-t)(1-s), (1-t)s, t(1-s), ts]            for nodes (i,j), (i,j+1), (i+1,j), (i+1,j+1)
    Θ̂(n, f) = Σ_q h_q θ_q,      var Θ̂(n, f) = Σ_q h_q² p_q    (node errors taken independent)

so outside the grid the edge value is used (clamping). The *support* of a point is the set ``Q``
of nodes with ``w_q > 0`` that have learned or are needed, and ``h_q = w_q / Σ_{Q} w`` its
renormalised weights. A node that has never learned is *needed* if ``w_q >= w_0``
(``init_weight``, default 0.05): then Θ̂ is NaN (the caller's fallback applies). Never-learned
nodes with ``0 < w_q < w_0`` are left out of the support, so a point a few rpm beside a learned
node does not lose the map because a neighbour has not learned yet. With ``w_0 = 0`` every node
of non-zero weight is needed. Where every node has learned, ``h = w`` (plain bilinear).

Node state. Each node carries a value ``θ_q`` (NaN: never learned), a variance ``p_q`` and
a count of updates. The table is a random walk, ``θ_k = θ_k-1 + η_k``, ``η ~ N(0, q_w I)``
(``process_var`` ``q_w``), so per filter step every node ages (eq. P)::

    p_q^- = min(p_q + q_w, p_max)                                                       (P)

Nodes not visited keep their value while their variance grows by ``q_w`` per step up to
``p_max`` (``max_var``), so when the engine comes back a node re-learns quickly, but one sample
never wipes it out. The measurement update of the nodes is the learner's
(:class:`~.map_learner.MapLearner`, eqs. B1-B4): the table offers it the node state
(:meth:`DriftMap.prior_variances`, :meth:`DriftMap.start_nodes`, :meth:`DriftMap.apply_update`).

The table keeps each node's own variance (the diagonal of the learner's covariance): what
a map file, a checkpoint and ``var Θ̂`` need. The learner
(:class:`~.map_learner.MapLearner`) carries the full covariance of the learned nodes between
its updates; the simplified Kalman filter of Guardiola, Pla, Blanco-Rodríguez and Eriksson
(2013, "A computationally efficient Kalman filter based estimator for updating look-up tables
applied to NOx estimation in diesel engines", Control Engineering Practice 21(11), 1455-1468),
which keeps only this diagonal, lost 3-7 % of map RMSE against the full filter on the
real-trace benches (docs/drift-map.md), at 25 nodes the full one is cheap.

The innovation is that of the interpolated value, not of each node: a neighbour of the point
with a small weight and a large (aged) variance is only corrected by what the table mispredicts,
so it is not dragged towards the drift of the point when the table already fits there.

The variance cap follows Höckerdal, Eriksson and Frisk (2012) on look-up-table adaptation
with locally unobservable nodes: a node the data do not excite must not have its variance grow
without bound (which would make one future sample replace its value entirely); the cap
``p_max`` bounds it.

The ageing (P) is evaluated lazily: a node's stored variance carries the step at which it was
last brought up to date, and ``min(p + n q_w, p_max)`` is the same as ``n`` capped additions, so
:meth:`DriftMap.age` is O(1).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from .map_settings import (
    DEFAULT_VALUE_LIMIT,
    VAR_MIN,
    MapSettings,
    finite_number,
    is_finite,
    real_number,
    validate_breakpoints,
)
from .units import FloatArray, Int64Array

__all__ = [
    "ARRAY_LABELS",
    "MAP_FORMAT",
    "DriftMap",
    "map_array",
    "values_from_array",
]

#: Value of the ``format`` key of a map file / dict.
MAP_FORMAT = "drift_observer/drift_map"
_MAP_VERSION = 1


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
        lim = real_number("value_limit", value_limit)
        if not (0.0 < lim <= 1e12):
            raise ValueError(f"value_limit must be in (0, 1e12] ppm, got {value_limit!r}")
        #: Every node value stays within ``±value_limit`` (ppm; the valid_range span).
        self.value_limit = lim
        self._nf = len(self._fbp)
        self._size = len(self._sbp) * self._nf
        self._sbp_a = np.asarray(self._sbp, dtype=np.float64)
        self._fbp_a = np.asarray(self._fbp, dtype=np.float64)
        # Each cell's width (corners() took these differences per point), the corners' offsets.
        self._sbp_w = self._sbp_a[1:] - self._sbp_a[:-1]
        self._fbp_w = self._fbp_a[1:] - self._fbp_a[:-1]
        self._corner_off = np.array([0, 1, self._nf, self._nf + 1], dtype=np.int64)
        self._val: FloatArray = np.empty(0)
        self._var: FloatArray = np.empty(0)
        self._cnt: Int64Array = np.empty(0, dtype=np.int64)
        self._t: Int64Array = np.empty(0, dtype=np.int64)
        self._now = 0
        # The last update of every node's variances and step, not yet in _var, _t: _settle().
        self._pending: FloatArray | None = None
        self._pending_at = 0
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
        self._pending = None

    # ----------------------------------------------------------------- node state

    def _settle(self) -> None:
        """:meth:`apply_update`'s pending variances, within ``[VAR_MIN, max_var]``, as of then."""
        p = self._pending
        if p is not None:
            self._pending = None
            self._var = np.minimum(np.maximum(p, VAR_MIN), self._settings.max_var)
            self._t.fill(self._pending_at)

    def _var_now(self, k: int) -> float:
        """Variance of node ``k`` after the ageing (P) accumulated since its last update."""
        self._settle()
        p = float(self._var[k])
        if self._val[k] != self._val[k]:  # never learned: the prior, not aged
            return p
        p += int(self._now - self._t[k]) * self._settings.process_var
        pmax = self._settings.max_var
        return pmax if p > pmax else p

    def _vars_now(self) -> FloatArray:
        """:meth:`_var_now` of every node (vectorised)."""
        self._settle()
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
    def counts(self) -> Int64Array:
        """Number of updates each node received (with non-zero weight); a copy."""
        out: Int64Array = self._cnt.reshape(self.shape).copy()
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
        s = finite_number("speed", speed)
        f = finite_number("fuel", fuel)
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
        if not (is_finite(speed) and is_finite(fuel)):
            return math.nan
        return float(self.values_at(np.array([float(speed)]), np.array([float(fuel)]))[0])

    def corners(
        self, speed: FloatArray, fuel: FloatArray
    ) -> tuple[Int64Array, FloatArray]:
        """Vectorised bilinear corners: node indices ``(n, 4)`` and weights ``(n, 4)`` of nodes
        ``(i, j), (i, j+1), (i+1, j), (i+1, j+1)`` (module docstring; clamped outside the
        grid). Non-finite points get weights 0 (and node 0)."""
        ok = np.isfinite(speed) & np.isfinite(fuel)
        s = np.where(ok, speed, self._sbp[0])
        f = np.where(ok, fuel, self._fbp[0])
        sb, fb = self._sbp_a, self._fbp_a
        i = np.minimum(np.maximum(np.searchsorted(sb, s, side="right") - 1, 0), sb.size - 2)
        j = np.minimum(np.maximum(np.searchsorted(fb, f, side="right") - 1, 0), fb.size - 2)
        t = np.minimum(np.maximum((s - sb[i]) / self._sbp_w[i], 0.0), 1.0)
        u = np.minimum(np.maximum((f - fb[j]) / self._fbp_w[j], 0.0), 1.0)
        k = (i * self._nf + j).astype(np.int64, copy=False)
        idx = k[:, None] + self._corner_off
        w = np.empty((k.size, 4))
        t1, u1 = 1.0 - t, 1.0 - u
        np.multiply(t1, u1, out=w[:, 0])
        np.multiply(t1, u, out=w[:, 1])
        np.multiply(t, u1, out=w[:, 2])
        np.multiply(t, u, out=w[:, 3])
        w[~ok] = 0.0
        return idx, w

    def corners_one(self, speed: float, fuel: float) -> tuple[list[int], list[float]]:
        """:meth:`corners` of one point in plain Python (the node's step): the same indices
        and weights, by the same arithmetic."""
        sbp, fbp = self._sbp, self._fbp
        ok = speed - speed == 0.0 and fuel - fuel == 0.0  # both finite
        s, f = (speed, fuel) if ok else (sbp[0], fbp[0])
        i = min(max(bisect.bisect_right(sbp, s) - 1, 0), len(sbp) - 2)
        j = min(max(bisect.bisect_right(fbp, f) - 1, 0), len(fbp) - 2)
        t = min(max((s - sbp[i]) / (sbp[i + 1] - sbp[i]), 0.0), 1.0)
        u = min(max((f - fbp[j]) / (fbp[j + 1] - fbp[j]), 0.0), 1.0)
        nf = self._nf
        k = i * nf + j
        if not ok:
            return [k, k + 1, k + nf, k + nf + 1], [0.0, 0.0, 0.0, 0.0]
        t1, u1 = 1.0 - t, 1.0 - u
        return [k, k + 1, k + nf, k + nf + 1], [t1 * u1, t1 * u, t * u1, t * u]

    def interpolate_one(self, v: Sequence[float], w: Sequence[float]) -> float:
        """:meth:`interpolate`'s Θ̂ of one point (corner values ``v``, weights ``w``, four
        each) in plain Python, by the same arithmetic."""
        v0, v1, v2, v3 = v
        q0, q1, q2, q3 = w
        if (q0 > 0.0 and q1 > 0.0 and q2 > 0.0 and q3 > 0.0  # the usual case, the same sums
                and v0 == v0 and v1 == v1 and v2 == v2 and v3 == v3):
            total = ((q0 + q1) + q2) + q3
            if total != 1.0:
                q0, q1, q2, q3 = q0 / total, q1 / total, q2 / total, q3 / total
            return ((q0 * v0 + q1 * v1) + q2 * v2) + q3 * v3
        w0 = self._settings.init_weight
        wu = [0.0, 0.0, 0.0, 0.0]
        for q in range(4):
            if w[q] > 0.0:
                if v[q] == v[q]:
                    wu[q] = w[q]
                elif w[q] >= w0:
                    return math.nan  # a needed node never learned
        total = ((wu[0] + wu[1]) + wu[2]) + wu[3]
        if total == 0.0:
            return math.nan
        h = wu if total == 1.0 else [x / total for x in wu]
        terms = [h[q] * v[q] if wu[q] > 0.0 else 0.0 for q in range(4)]
        return ((terms[0] + terms[1]) + terms[2]) + terms[3]

    def values_at(self, speed: FloatArray, fuel: FloatArray) -> FloatArray:
        """Vectorised :meth:`value`: Θ̂ at each point (NaN: not finite, or a needed node never
        learned). Element-wise, so one point gives the same number alone or in a batch."""
        if speed.size == 0:
            return np.empty(0)
        idx, w = self.corners(speed, fuel)
        return self.interpolate(self._val[idx], w)[0]

    def interpolate(self, v: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Θ̂ from the corner values ``v`` (NaN: never learned) and weights ``w`` (all 0: no
        point), both ``(n, 4)``: the support rule of the module docstring, element-wise; and
        the renormalised weights ``h`` (0 off the support)."""
        if not math.isnan(float(np.add.reduce(v, axis=None))):  # every corner learned
            # (the same numbers as below, but for the sign of a zero term)
            total = ((w[:, 0] + w[:, 1]) + w[:, 2]) + w[:, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                h = np.where((total != 1.0)[:, None], w / total[:, None], w)
            terms = h * v
            acc = ((terms[:, 0] + terms[:, 1]) + terms[:, 2]) + terms[:, 3]
            out: FloatArray = np.where(total == 0.0, math.nan, acc)
            return out, h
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
        out = np.where(missing | (total == 0.0), math.nan, acc)
        return out, h

    def std(self, speed: float, fuel: float) -> float:
        """Standard deviation of Θ̂(speed, fuel), ``sqrt(Σ h_q² p_q)``; NaN where
        :meth:`value` is NaN."""
        if not (is_finite(speed) and is_finite(fuel)):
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

    # ----------------------------------------------------------------- for the learner
    # The node state as the learner's measurement update (map_learner, eqs. B1-B4) reads and
    # writes it, without copies: node ``k = i * M + j`` of the flat, speed-major arrays.

    @property
    def size(self) -> int:
        """Number of nodes, ``N M``."""
        return self._size

    @property
    def flat_values(self) -> FloatArray:
        """Node values (ppm, NaN: never learned), flat: the map's own array, not a copy (read
        it; :meth:`start_nodes` and :meth:`apply_update` write it)."""
        return self._val

    def prior_variances(self, nodes: Int64Array) -> FloatArray:
        """Variances of ``nodes`` (learned ones) after their ageing (P) up to now."""
        self._settle()
        st = self._settings
        out: FloatArray = np.minimum(self._var[nodes] + (self._now - self._t[nodes])
                                     * st.process_var, st.max_var)
        return out

    def start_nodes(self, nodes: Int64Array, value: float) -> None:
        """Start never-learned ``nodes`` at ``value`` (kept within ``±value_limit``) with the
        prior variance ``initial_var``, as of now."""
        self._settle()
        lim = self.value_limit
        self._val[nodes] = min(max(value, -lim), lim)
        self._var[nodes] = self._settings.initial_var
        self._t[nodes] = self._now

    def apply_update(self, nodes: Int64Array, delta: FloatArray, variances: FloatArray,
                     counts: Int64Array | None) -> None:
        """A measurement update: ``delta`` added to ``nodes``; every value kept within
        ``±value_limit``; the posterior ``variances`` of ``nodes`` (kept within ``[VAR_MIN,
        max_var]``) as of now, and ``counts`` (if not None: :meth:`add_counts` later) added to
        their counts."""
        val = self._val
        lim = self.value_limit
        if nodes.size == self._size:  # every node (the learner's usual case): no indexing
            val += delta
            # (kept as they are until read: the next update of every node replaces them)
            self._pending, self._pending_at = variances.copy(), self._now
            if counts is not None:
                self._cnt += counts
        else:
            self._settle()
            pmax = self._settings.max_var
            val[nodes] = val[nodes] + delta
            self._var[nodes] = np.minimum(np.maximum(variances, VAR_MIN), pmax)
            self._t[nodes] = self._now
            if counts is not None:
                self._cnt[nodes] += counts
        np.minimum(np.maximum(val, -lim, out=val), lim, out=val)

    def add_counts(self, counts: Int64Array) -> None:
        """``counts`` (one per node) added to the nodes' counts of updates."""
        self._cnt += counts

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
        d = _checked_header(d)
        sbp, fbp = _checked_grid(d, expected_speed_bp, expected_fuel_bp)
        if settings is None:
            settings = MapSettings.from_mapping(d.get("settings", {}))
        shape = (len(sbp), len(fbp))
        values = _grid("values", d["values"], shape)
        variances = _grid("variances", d["variances"], shape)
        counts = _grid("counts", d["counts"], shape)
        _check_nodes(values, variances, counts, shape[1], value_limit)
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
        self._pending = None


def _nan_list(values: FloatArray) -> list[float]:
    """``values`` as a list of floats, every NaN the one ``math.nan`` object (so two lists of
    the same map compare equal)."""
    return [math.nan if v != v else v for v in values.tolist()]


def _checked_header(d: object) -> Mapping[Any, Any]:
    """``d`` if it is a mapping of this format and version with the required keys."""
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
    return d


def _checked_grid(
    d: Mapping[Any, Any], expected_speed_bp: Sequence[float] | None,
    expected_fuel_bp: Sequence[float] | None,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The map data's breakpoints, validated and (if given) equal to the expected ones."""
    sbp = validate_breakpoints("speed_breakpoints", d["speed_breakpoints"])
    fbp = validate_breakpoints("fuel_breakpoints", d["fuel_breakpoints"])
    for name, got, want in (("speed_breakpoints", sbp, expected_speed_bp),
                            ("fuel_breakpoints", fbp, expected_fuel_bp)):
        if want is not None and not _same_grid(got, [float(x) for x in want]):
            raise ValueError(
                f"drift map grid differs: {name} {list(got)} in the map, "
                f"{[float(x) for x in want]} expected"
            )
    return sbp, fbp


def _check_nodes(values: list[float], variances: list[float], counts: list[float], ncol: int,
                 value_limit: float) -> None:
    """Each node's value, variance and count within its domain (:meth:`DriftMap.from_dict`)."""
    for k, v in enumerate(values):
        where = f"[{k // ncol}][{k % ncol}]"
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
        out.extend(real_number(f"{name}[{i}][{j}]", v) for j, v in enumerate(row))
    return out


# --------------------------------------------------------------------------- as an array message

#: Labels of the two dimensions of ``nox/drift_map`` (std_msgs/Float64MultiArray).
ARRAY_LABELS = ("speed", "fuel_mass")


def map_array(drift_map: DriftMap) -> tuple[tuple[tuple[str, int, int], ...], list[float]]:
    """The map as the fields of a ``std_msgs/Float64MultiArray`` (the ``nox/drift_map`` topic).

    Returns ``(dims, data)``: ``dims`` = ``(("speed", N, N*M), ("fuel_mass", M, M))`` as
    ``(label, size, stride)`` of ``layout.dim`` (``data_offset`` 0), ``data`` the node values
    row-major, speed-major (element ``[i, j]`` at ``i*M + j``), NaN for nodes never learned.
    """
    n, m = drift_map.shape
    dims = ((ARRAY_LABELS[0], n, n * m), (ARRAY_LABELS[1], m, m))
    return dims, _nan_list(drift_map.flat_values)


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


