r"""The drift map's learner: :class:`MapLearner` feeds a :class:`~.map_table.DriftMap` causally.

It learns from what the sensor says: the innovation of each sensor sample through the sensor's
delay and lag (paper eqs. 1-2), attributed to the operating points the sensor was seeing (a
block Kalman update over the nodes, eqs. M1-M2 and B1-B4 of the class docstring), combines the
map with θ̂ (eqs. C and E), counts what it did and checkpoints itself. The table, its
interpolation and its node state are :mod:`.map_table`'s; docs/drift-map.md tells the story.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from .map_blocks import BlockQueue, DelayRing, block_cells
from .map_combine import COMBINE_FORM, CombineWeight
from .map_covariance import NodeCovariance
from .map_settings import is_finite, lag_steps, real_number, value_pair
from .map_state import learner_state
from .map_table import DriftMap, map_array
from .units import FloatArray, Int64Array

__all__ = ["BLOCK_STEPS", "MapLearner", "lag_steps"]

#: Steps per learning block of :class:`MapLearner` (the map is updated once per block).
BLOCK_STEPS = 32
# Lag-filtered weights below this are folded into the known part of the prediction (exact: the
# node's value at that time), so the active set stays the recently visited nodes.
_G_TINY = 1e-9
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
    starts its ``x_f`` at the sensor, :class:`~.estimator.DriftObserver`).

    Update (a Kalman filter over the learned node values ``L``: a random walk
    ``θ_k = θ_k-1 + η``, ``η ~ N(0, q_w I + q_c 11ᵀ)``, each node's own wander ``q_w`` =
    ``process_var`` plus one shared by all nodes, ``q_c`` = ``q_w`` (ageing, a drift common to
    every operating point); measurement (M2) with noise ``r`` = ``measurement_var``). The
    covariance ``P`` over ``L`` is kept in full: the shared walk correlates the nodes, so what
    the sensor says at the visited nodes moves the others by their correlation (a plain joint
    Kalman filter over [θ, nodes], :mod:`benchmarks.reference_kf`, has the same structure).
    For speed the measurements are taken in blocks of ``B`` = :data:`BLOCK_STEPS` steps: per
    block, with ``G`` the rows ``g_k`` of its steps with a sensor sample (on the active nodes
    ``A``, those with a non-zero weight), ``e = y - z - G θ_A`` the innovations and ``P`` aged
    by the block's steps ``s`` (eq. P)::

        P   <- D (P + s (q_w I + q_c 11ᵀ)) D,   D scales every variance down to <= p_max   (P)
        M   = r I + Gᵀ G P_AA                                                           (B1)
        θ_L <- θ_L + P_LA M⁻¹ Gᵀ e                                                      (B2)
        P   <- P - P_LA M⁻¹ Gᵀ G P_AL                                                   (B3)

    the exact Kalman update of the block's measurements taken together (``Gᵀ (G P Gᵀ + r I)⁻¹
    = (r I + Gᵀ G P)⁻¹ Gᵀ``: an ``|A| x |A|`` system instead of ``ny x ny``). Every learned node
    is updated (B4): the nodes the engine does not visit follow the shared part of the drift.
    The map table keeps each node's variance (the diagonal of ``P``, for its files and its
    standard deviation); a node the carried ``P`` does not know yet (started, restored from a
    file) enters with that variance and no correlation. The variance cap ``p_max`` and the
    random-walk forgetting are those of Höckerdal, Eriksson and Frisk 2012. Values are kept
    within ``±value_limit`` and variances within ``[VAR_MIN, p_max]``, and a block whose
    solution is not finite is dropped (counted in ``numeric_skips``; ``P`` starts again from
    the table's variances), and so is a block whose inputs are not (a step the observer
    refused has no filter input ``u``; the carried prediction starts again).

    A node never learned starts when a step of the block weighs it with at least ``init_weight``
    (w_0): prior mean the map's value at the first such step from the node's learned neighbours
    there (θ̂ of that step if it has none), prior variance ``initial_var``. The map is updated
    at the end of each block (every ``B`` steps; at 10 Hz 3.2 s); :meth:`run` returns, for each
    step, Θ̂ at that step's own (current, not delayed) operating point from the map as it was
    before the step (blocks completed at earlier steps), the same for any way the steps are cut
    into calls, so the node (one step per call) and replay (thousands) give the same numbers.

    Combination with θ̂ (forecast combination, Bates and Granger 1969; docs/drift-map.md). Where
    the drift does not depend on the operating point the map only adds its estimation noise to
    what θ̂ has, so the estimate is ``Θ̃_k = λ Θ̂_k + (1 - λ) θ̂_k`` (E), with ``λ`` the
    least-squares weight of the two predictions of each sensor sample: the map's (M2) before the
    block's update, ``ŷ``, and ``z_o``, the same lag fed with ``m_{k-d} + θ̂_{k-d}``, each
    differenced from the previous sample (each judged by the sample's own news), shrunk by its
    standard error (eq. C, :mod:`.map_combine`; the sensor noise cancels in ``δ = ŷ - z_o``).
    Unshrunk, λ cost 0.2-0.8 % against ``m + θ̂`` on a global drift on the real-trace benches;
    undifferenced, 0.06-0.5 % more on their coloured model errors (1.0057 and 1.0006 against
    1.0010 and 1.0000). The first
    :attr:`combine_warmup` samples after the observer starts (its start transient,
    ``DriftStd.warmup_updates``) are left out of the sums, ``λ`` meanwhile 0 for a map that
    started empty and 1 for one with learned nodes (:meth:`_start_weight`): θ̂ is still
    converging then, and the transient's large differences would hold λ up for a whole window
    after θ̂ has converged (on a global drift the map estimate was 1-4 % worse than ``m + θ̂``
    for that).

    Cost: per block about 33 numpy calls on ``B x N M`` and ``|L| x |L|`` arrays (``|L|`` at
    most the grid's ``N M``, 25 by default; the inputs of a call's blocks built once): one
    matmul for the lag (M2) of every node, one for ``Gᵀ G`` and ``Gᵀ e``, a queue entry for
    (C) (differenced per call, :meth:`.CombineWeight.flush`),
    one ``|L| x |L|`` solve for (B1)-(B3) over every learned node (:mod:`.map_covariance`).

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
    ) -> None:
        if not isinstance(drift_map, DriftMap):
            raise ValueError(f"drift_map must be a DriftMap, got {type(drift_map).__name__}")
        self._map = drift_map
        self._speed_lo, self._speed_hi = value_pair("valid_speed", valid_speed)
        self._fuel_lo, self._fuel_hi = value_pair("valid_fuel", valid_fuel)
        if isinstance(block_steps, bool) or not isinstance(block_steps, (int, np.integer)) \
                or not 1 <= block_steps <= 100_000:
            raise ValueError(f"block_steps must be an integer in [1, 100000], got {block_steps!r}")
        self._block = int(block_steps)
        # Flat offsets of a block's steps in _lagged's input (rows 1.., N M + 3 columns).
        self._cells: Int64Array = np.arange(1, self._block + 1)[:, None] * (drift_map.size + 3)
        self._cov = NodeCovariance(drift_map)  # the learned nodes' P (eqs. P, B1-B4)
        self.learning = bool(learning)
        self._a = 0.0
        self._d = 0
        self._ring = DelayRing()  # the operating points and θ̂ of the last d steps
        self._weight = CombineWeight(self._block)  # λ of eqs. (C) and (E)
        self._retune(a, delay_steps)
        self._blocks = BlockQueue(self._block)
        self._started = False
        # The carried prediction (M2), a block's last row: g over every node, z, z_o (C), 0.
        self._state: FloatArray = np.zeros(drift_map.size + 3)
        self._live = False  # some weight in it (g ≠ 0)
        self._counted: list[FloatArray] = []  # rows g of the updates whose counts are pending
        self._learned: Int64Array | None = None  # _learned_nodes() of the values array:
        self._learned_of: FloatArray | None = None
        # eq. (C)'s previous sensor sample: its row g (a view; None: nothing to move, the
        # prediction started after it or the map was emptied) and g θ with its block's map
        self._prev_g: FloatArray | None = None
        self._prev_part = 0.0
        self._weight.lam = self._start_weight()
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
        a_ = real_number("a", a)
        if not (0.0 <= a_ < 1.0):
            raise ValueError(f"a must be in [0, 1), got {a!r}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)):
            raise ValueError(f"delay_steps must be an integer, got {delay_steps!r}")
        d = int(delay_steps)
        if d < 0:
            raise ValueError(f"delay_steps must be >= 0, got {d}")
        self._a, self._d = a_, d
        self._ring.resize(d)
        self._weight.set_pole(a_)
        b = self._block
        k = np.arange(b)
        lag = np.subtract.outer(k, k)
        with np.errstate(over="ignore", under="ignore"):
            pw = a_ ** (k + 1.0)  # a^(k+1): the carried row's share at each step
            tri = np.where(lag >= 0, (1.0 - a_) * a_ ** np.maximum(lag, 0), 0.0)
        self._lag: FloatArray = np.column_stack((pw, tri))  # the lag over a block (M2)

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
        return self._blocks.size

    @property
    def combine_warmup(self) -> int:
        """Sensor samples after the observer (re)starts left out of λ's sums (eq. C)."""
        return self._weight.warmup

    @combine_warmup.setter
    def combine_warmup(self, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"combine_warmup must be an integer >= 0, got {n!r}")
        self._weight.warmup = int(n)

    @property
    def combine_weight(self) -> float:
        """λ of eq. (E): the map's share in the estimate now."""
        return self._weight.lam

    def observer_restarted(self) -> None:
        """The observer's θ̂ started again (reset): λ's evidence is forgotten; through the new
        start transient λ is :meth:`_start_weight` (eq. C). The map and the carried prediction
        are kept."""
        self._weight.forget(self._start_weight(), restarted=True)

    def _start_weight(self) -> float:
        """λ before any evidence (θ̂'s start transient): 1 for a map that has learned nodes
        already (loaded, restored, or learned before θ̂ restarted: it is used at once), 0 for
        an empty one (what it learns meanwhile is learned from the same samples as θ̂, and on
        a drift that does not depend on the operating point only adds its noise)."""
        return 1.0 if bool(np.any(self._map.learned)) else 0.0

    @property
    def counters(self) -> dict[str, int]:
        """All counters by name."""
        return {name: getattr(self, name) for name in _COUNTERS}

    def status(self) -> str:
        """One line: what the map learned, and if nothing, why."""
        m = self._map
        n = int(np.count_nonzero(m.learned))
        if n:
            return f"{n} of {m.size} nodes learned from {self.learned_steps} sensor samples"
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
            is_finite(speed)
            and is_finite(fuel)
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
        if n == 1:
            return self._run_one(float(theta.item(0)), float(u.item(0)), float(y.item(0)),
                                 float(speed.item(0)), float(fuel.item(0)), marks)
        snaps = [map_array(self._map) for k in marks if k <= 0]
        todo = [min(int(k), n) for k in marks if k > 0]
        if n == 0:
            snaps += [map_array(self._map) for _ in todo]
            return np.empty(0), snaps
        m = self._map
        ok = self.valid_points(speed, fuel)
        sp = np.where(ok, speed, math.nan)
        fu = np.where(ok, fuel, math.nan)
        s_all, f_all, th_all = self._ring.shift(sp, fu, theta)  # the d steps before, these
        idx_all, w_all = m.corners(s_all, f_all)  # element-wise: the same as one by one
        d = s_all.size - n
        idx_now, w_now, idx_del, w_del = idx_all[d:], w_all[d:], idx_all[:n], w_all[:n]
        s_del, th_del = s_all[:n], th_all[:n]
        have_y = np.isfinite(y)
        self.steps += n  # counted as they arrive (the diagnostics are current)
        self.invalid_op_steps += n - int(np.count_nonzero(np.isfinite(s_del)))
        self.no_sensor_steps += n - int(np.count_nonzero(have_y))
        # The inputs of the known part z (eq. M2, every corner said) and of eq. (C)'s z_o: the
        # causal m + θ̂ of the time the sensor shows (θ̂ delayed by d); the steps' entries of
        # _lagged's input in a whole block.
        cells, flat = block_cells(idx_del, w_del, self._blocks.size, self._block, m.size)
        known = flat[:, 4:]
        known[:, 0] = u + (1.0 - np.add.reduce(w_del, axis=1)) * theta
        known[:, 1] = u + np.where(np.isnan(th_del), theta, th_del)
        corner_vals, lam = self._feed((theta, u, y, idx_del, w_del, have_y, known), idx_now,
                                      todo, snaps, (cells, flat))
        self._add_counts()
        value, _ = m.interpolate(corner_vals, w_now)
        out: FloatArray = np.where(lam == 1.0, value, lam * value + (1.0 - lam) * theta)  # (E)
        return out, snaps

    def _run_one(
        self, theta: float, u: float, y: float, speed: float, fuel: float,
        marks: Sequence[int],
    ) -> tuple[FloatArray, list[tuple[tuple[tuple[str, int, int], ...], list[float]]]]:
        """:meth:`run` of one step (the node's) in plain Python: the same numbers, the step
        queued as a row (its block's arrays are built when the block is complete)."""
        m = self._map
        snaps = [map_array(m) for k in marks if k <= 0] if marks else []
        if not (speed - speed == 0.0 and fuel - fuel == 0.0  # operating_point_valid
                and self._speed_lo <= speed <= self._speed_hi
                and self._fuel_lo <= fuel <= self._fuel_hi):
            speed = fuel = math.nan
        idx_now, w_now = m.corners_one(speed, fuel)
        s_del, f_del, th_del, corners_del = self._ring.shift_one(speed, fuel, theta,
                                                                 (idx_now, w_now))
        if corners_del is None:
            corners_del = m.corners_one(s_del, f_del)
        have_y = y - y == 0.0
        self.steps += 1
        self.invalid_op_steps += s_del - s_del != 0.0  # not finite
        self.no_sensor_steps += not have_y
        w = corners_del[1]  # the known inputs of run(), by numpy's arithmetic
        known = (u + (1.0 - (((w[0] + w[1]) + w[2]) + w[3])) * theta,
                 u + (theta if th_del != th_del else th_del))
        val = m.flat_values
        corner_vals = [val.item(k) for k in idx_now]  # the map before this step
        lam = self._weight.lam
        block = self._blocks.add_row((theta, u, y, *corners_del[0], *w, have_y, *known))
        if block is not None:
            with np.errstate(all="ignore"):
                self._learn_block(*block)
                self._weight.flush()
            self._add_counts()
        if marks:
            snaps += [map_array(m) for k in marks if k > 0]
        value = m.interpolate_one(corner_vals, w_now)
        out = value if lam == 1.0 else lam * value + (1.0 - lam) * theta  # (E)
        return np.array([out]), snaps

    def _feed(
        self, steps: tuple[Any, ...], idx_now: Int64Array, todo: list[int],
        snaps: list[tuple[tuple[tuple[str, int, int], ...], list[float]]],
        cells: tuple[Int64Array, FloatArray],
    ) -> tuple[FloatArray, FloatArray]:
        """Queue the ``steps`` (the columns of :meth:`_learn_block`) into blocks, learning each
        block as it completes (a whole one with its ``cells``). Returns, per step, the values
        of its current corners ``idx_now`` and λ from before the step; appends the map to
        ``snaps`` after the first ``k`` steps for each ``k`` of ``todo``."""
        n = idx_now.shape[0]
        m = self._map
        vals, sizes = [], []  # per part: the map before it, its steps
        queued = []  # per part: the blocks queued for λ (eq. C) before it
        lam0 = self._weight.lam  # λ before the first of them
        b = self._block
        i = ti = 0
        with np.errstate(all="ignore"):  # the block math's (NaN inputs, overflow)
            while i < n:
                end = n if ti == len(todo) else todo[ti]
                # The whole blocks (none pending) up to the next mark, learnt at once, or a part
                # for the queue; the columns' views of each, split at once (cheaper than slices).
                whole = 0 if self._blocks.size else (end - i) // b
                j, k = (i + whole * b, whole) if whole else (min(end, i + b - self._blocks.size), 1)
                for part in zip(*[list(c[i:j].reshape(k, -1, *c.shape[1:]))
                                  for c in (*steps, *cells)]):
                    vals.append(m.flat_values.copy())
                    queued.append(len(self._weight.queued))
                    if whole:
                        self._learn_block(*part[:-2], cells=part[-2:])
                    elif (block := self._blocks.add_part(part[:-2])) is not None:
                        self._learn_block(*block)  # the pending block completed
                sizes += [(j - i) // k] * k
                i = j
                while ti < len(todo) and todo[ti] <= i:
                    snaps.append(map_array(m))
                    ti += 1
            after = self._weight.flush()  # λ after each block (eq. C)
        lams = [after[k - 1] if k else lam0 for k in queued]
        at = np.repeat(np.arange(0, len(sizes) * m.size, m.size), sizes)  # each step's map
        return np.concatenate(vals)[idx_now + at[:, None]], np.repeat(lams, sizes)

    def _learn_block(
        self, th: FloatArray, u: FloatArray, y: FloatArray, idx: Int64Array, w: FloatArray,
        have_y: npt.NDArray[np.bool_], known: FloatArray, *,
        cells: tuple[Int64Array, FloatArray] | None = None,
    ) -> None:
        """Eqs. (M2), (B1)-(B4) and (C) over one block of ``B`` steps (class docstring);
        ``known``: per step the inputs of ``z`` (every corner said) and of ``z_o``; ``cells``:
        the block's entries of :meth:`_lagged`'s input if every corner is said (run())."""
        n = th.size
        sel = have_y.nonzero()[0]  # the steps with a sensor sample
        base = self._weight.steps  # the block's first step on eq. (C)'s clock
        self._weight.steps = base + n
        if not self._started:
            k0 = self._start_prediction(y, sel)
            if k0 is None or k0 == n:
                return
            th, u, y, idx, w, known = th[k0:], u[k0:], y[k0:], idx[k0:], w[k0:], known[k0:]
            sel, cells = sel[1:] - k0, None
            n -= k0
            base += k0
        ny = sel.size
        wm = self._mapped_weights(th, idx, w, n)
        lagged = self._lagged(th, u, idx, w, wm, known, n, cells if wm is w else None)
        if not math.isfinite(float(np.add.reduce(lagged, axis=None))):
            # A step without a filter input (u NaN: the observer refused it) or an overflow:
            # the block is dropped and the prediction starts again (never NaN in the map).
            self.numeric_skips += 1
            self.restart_prediction()
            return
        active = self._live or bool(np.count_nonzero(wm))  # some node weighed
        self._carry(lagged[n - 1].copy())
        if ny:
            self._learn_rows(lagged, y, sel if ny < n else None, active, base)

    def _start_prediction(self, y: FloatArray, sel: Int64Array) -> int | None:
        """Start the carried prediction at the block's first sensor sample (``z`` = it,
        ``g = 0``; ``sel``: the steps with one); the index of the step after it, or None if
        the block has no sample."""
        if sel.size == 0:
            return None
        k0 = int(sel[0])
        self._started = True
        self._state = np.zeros(self._map.size + 3)
        self._state[-3:-1] = y[k0]
        self._live = False
        self._weight.start()
        self._prev_g = None
        return k0 + 1

    def _learned_nodes(self) -> Int64Array | None:
        """The learned nodes, None: all (kept while the values array is the same, no start)."""
        val = self._map.flat_values
        if val is not self._learned_of:
            nodes = np.flatnonzero(~np.isnan(val))
            self._learned = None if nodes.size == val.size else nodes
            self._learned_of = val
        return self._learned

    def _mapped_weights(
        self, th: FloatArray, idx: Int64Array, w: FloatArray, n: int,
    ) -> FloatArray:
        """Age the map by the block's ``n`` steps (P), start the never-learned nodes the block
        needs (prior mean θ̂ of its first step) when learning; the weights of the corners the
        map can say (0 where a corner was never learned; ``w`` itself if none is)."""
        m = self._map
        if self.learning:
            m.age(n)  # ageing (P) of the block's steps, lazily
            self._cov.age(n)
        if self._learned_nodes() is None:
            return w
        val = m.flat_values
        unlearned = np.isnan(val[idx])
        if not np.count_nonzero(unlearned):
            return w
        if self.learning:
            need = (w >= m.settings.init_weight) & (w > 0.0) & unlearned
            if need.any():
                self._cov.start_nodes(th, idx, w, need, unlearned)
                self._learned_of = None
                unlearned = np.isnan(val[idx])
        return np.where(unlearned, 0.0, w)  # the weights are >= 0

    def _lagged(
        self, th: FloatArray, u: FloatArray, idx: Int64Array, w: FloatArray, wm: FloatArray,
        known: FloatArray, n: int, cells: tuple[Int64Array, FloatArray] | None,
    ) -> FloatArray:
        """Eq. (M2) over the block: per step, ``g`` over every node (0 off the nodes weighed),
        the known part ``z``, eq. (C)'s ``z_o`` (the lag of the causal m + θ̂ of the time the
        sensor shows) and a 0 (for :meth:`_learn_rows`); ``cells``: see :meth:`_learn_block`."""
        size = self._map.size
        h = np.zeros((n + 1, size + 3))  # the carried row, then each step's input
        h[0] = self._state
        flat = h.reshape(-1)  # a view
        if cells is not None:  # the entries below (every corner said), built by run()
            flat[cells[0]] = cells[1]
        elif wm is w:  # every corner said: known[:, 0] is z's input
            flat[self._cells[:n] + idx] = wm  # a step's four corners are distinct nodes
            h[1:, size:size + 2] = known
        else:  # θ̂ for the share the map lacks
            flat[self._cells[:n] + idx] = wm
            h[1:, size] = u + (1.0 - np.add.reduce(wm, axis=1)) * th
            h[1:, size + 1] = known[:, 1]
        lagged: FloatArray = (self._lag if n == self._block else self._lag[:n, :n + 1]).dot(h)
        return lagged

    def _learn_rows(self, lagged: FloatArray, y: FloatArray, sel: Int64Array | None,
                    active: bool, base: int) -> None:
        """The map's prediction of the block's sensor samples ``y`` (at the steps ``sel``,
        None: every step; before its update; ``lagged``: :meth:`_lagged`'s, overwritten: the
        innovations), λ's sums (C), then the update (B1)-(B4) over every learned node with
        their full covariance if learning and some node is active."""
        size = self._map.size
        nodes = self._learned_nodes()
        val = self._map.flat_values
        z, zo, dl = lagged[:, size], lagged[:, size + 1], lagged[:, size + 2]
        # Every step's, the rows of the sensor samples kept below (NaN in the others).
        vn = val if nodes is None else val[nodes]
        part = (lagged[:, :size] if nodes is None else lagged[:, nodes]).dot(vn)
        np.add(z, part, out=z)  # ŷ = z + g θ                                           (M2)
        np.subtract(z, zo, out=dl)  # δ = ŷ - z_o                                         (C)
        np.subtract(y, z, out=z)  # e = y - ŷ                                           (B2)
        np.subtract(y, zo, out=zo)  # e_o                                                (C)
        rows = lagged if sel is None else lagged.take(sel, axis=0)
        ny = rows.shape[0]
        g = rows[:, :size] if nodes is None else rows[:, nodes]
        pg = self._prev_g  # how far the last update moved the previous sample's ŷ (C)
        moved = 0.0 if pg is None else float(
            (pg if nodes is None else pg.take(nodes)).dot(vn)) - self._prev_part
        self._weight.queue(rows[:, size + 1:size + 3], sel, base, moved)
        self._prev_g = rows[-1, :size]  # (rows are not written after this)
        self._prev_part = part.item(-1 if sel is None else sel.item(-1))
        q = rows.T.dot(rows)  # the sums: Gᵀ G and Gᵀ e
        if not self.learning:
            self.frozen_steps += ny
        elif active:
            # [Gᵀ G; (Gᵀ e)ᵀ] (q is symmetric: Gᵀ e is its row size too)
            gg = q[:size + 1, :size] if nodes is None else q.take(
                np.append(nodes, size), axis=0).take(nodes, axis=1)
            if self._cov.update(gg, None if nodes is None else _counts(g)):
                self.learned_steps += ny
                if nodes is None:  # every node: counted with others (_add_counts)
                    self._counted.append(g)
                    if len(self._counted) == 16:  # (small arrays)
                        self._add_counts()
            else:
                self.numeric_skips += 1

    def _add_counts(self) -> None:
        """Add the pending updates' counts to the map's (a node's: its steps of weight at least
        :data:`_COUNT_WEIGHT`), all at once."""
        if self._counted:
            g = self._counted
            self._map.add_counts(_counts(g[0] if len(g) == 1 else np.concatenate(g)))
            self._counted = []

    def _carry(self, last: FloatArray) -> None:
        """Carry the block's last row of :meth:`_lagged`; tiny weights fold into ``z``."""
        g = last[:-3]
        nonzero = int(np.count_nonzero(g))
        small = g < _G_TINY
        tiny = int(np.count_nonzero(small)) - (g.size - nonzero)  # 0 < g < _G_TINY
        if tiny:
            fold = (small & (g != 0.0)).nonzero()[0]  # (indices: cheaper than a mask)
            last[-3] = float(last[-3]) + float(g.take(fold) @ self._map.flat_values.take(fold))
            g[fold] = 0.0
        self._state = last
        self._live = nonzero > tiny  # some weight carried

    def reset(self) -> None:
        """Empty the map (every node never learned); the carried prediction's map part moves
        to its known part. The counters are kept: they describe the steps, not the map."""
        st = self._state
        g = st[:-3]
        if self._started and g.any():
            val = self._map.flat_values
            fin = g != 0.0
            st[-3] += float(g[fin] @ val[fin])
        g[:] = 0.0
        self._prev_g = None  # likewise the previous sample's (eq. C)
        self._live = False
        self._map.reset()
        self._weight.forget(0.0)  # an empty map: no share until the sensor shows it (eq. C)
        self._cov.forget()

    def restart(self) -> None:
        """Forget the delayed operating points and the carried prediction (a clock jump: they
        belong to another time line); the next sensor sample starts the prediction again. The
        map and the counters are kept."""
        self._ring.clear()
        self._blocks.clear()
        self.restart_prediction()

    def restart_prediction(self) -> None:
        """The carried prediction (M2) only: the next sensor sample starts it again."""
        self._started = False
        self._state = np.zeros(self._map.size + 3)
        self._live = False
        self._prev_g = None

    # ----------------------------------------------------------------- checkpoints

    def to_dict(self) -> dict[str, Any]:
        """State needed to continue: the map (:meth:`DriftMap.to_dict`), the counters and
        λ's sums (C) with the samples seen since the observer started.

        Not included: the carried prediction (after a restore the next sensor sample starts
        it again, :meth:`restart`) and the nodes' correlations (they enter again with the
        table's variances)."""
        return {"map": self._map.to_dict(), "counters": self.counters,
                "combine": self._weight.to_list(), "combine_form": COMBINE_FORM}

    def load_dict(self, d: object) -> None:
        """Restore :meth:`to_dict` data into this learner (its grid and map settings stay).

        Raises:
            ValueError: the map's grid differs from this learner's, or the data are corrupt;
                nothing changes then.
        """
        table, counters, combine = learner_state(d, self.counters, COMBINE_FORM)
        self._map.load_state(table)  # validates fully before changing anything
        self._cov.forget()
        for name, v in counters.items():
            setattr(self, name, v)
        # λ from its sums (none: of 0.3, or of the lagged predictions of earlier builds: the
        # evidence starts again); without evidence yet, a restored map is used at once
        self._weight.restore(None if combine is None else combine[:4],
                             0 if combine is None else int(combine[4]), self._start_weight())
        self.restart()


def _counts(g: FloatArray) -> Int64Array:
    """Per node (column of the rows ``g``), the rows weighing it with at least
    :data:`_COUNT_WEIGHT` (a sum of ones and zeros as a matrix product: exact, faster)."""
    out: Int64Array = (np.ones(g.shape[0]) @ (g >= _COUNT_WEIGHT).astype(np.float64)
                       ).astype(np.int64)
    return out


#: The counters' names (:attr:`MapLearner.counters`), in order.
_COUNTERS = ("steps", "learned_steps", "no_sensor_steps", "invalid_op_steps", "frozen_steps",
             "numeric_skips", "map_estimates", "fallback_estimates")
