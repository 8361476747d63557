"""What the drift map learner keeps of past steps between its calls: the ring of the delayed
operating points and the pending block.

:class:`~drift_observer.core.map_learner.MapLearner` sees the operating point (and θ̂) of ``d``
steps before each step (:class:`DelayRing`), and learns once per block of ``B`` steps
(:class:`BlockQueue`). Its steps come as column arrays (replay: thousands of steps a call) or
one at a time as plain Python values (the node: one step a call, where building arrays per
step would cost more than the step). Both classes keep the two in arrival order and give the
same numbers whichever way the steps came.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .units import FloatArray, Int64Array

__all__ = ["BlockQueue", "Corners", "DelayRing", "block_cells"]

#: The corners of a point (:meth:`~drift_observer.core.map_table.DriftMap.corners_one`):
#: four node indices and four weights.
Corners = tuple[list[int], list[float]]

# The columns of a block (the learner's ``_learn_block`` arguments): θ̂, u, y, corner indices
# (n, 4), weights (n, 4), has y, the known inputs (n, 2); a row: the 14 values in this order.


class BlockQueue:
    """Steps of the block being filled (module docstring).

    Args:
        block: ``B``, the steps of a block.
    """

    def __init__(self, block: int) -> None:
        self.block = block
        self._parts: list[tuple[Any, ...]] = []
        self._rows: list[tuple[float, ...]] = []
        #: Steps queued (fewer than ``block``).
        self.size = 0

    def clear(self) -> None:
        """Forget the queued steps."""
        self._parts = []
        self._rows = []
        self.size = 0

    def _flush_rows(self) -> None:
        if self._rows:
            a = np.array(self._rows, dtype=np.float64)  # the indices are small integers: exact
            self._parts.append((a[:, 0], a[:, 1], a[:, 2], a[:, 3:7].astype(np.int64),
                                a[:, 7:11], a[:, 11] != 0.0, a[:, 12:14]))
            self._rows = []

    def add_part(self, part: tuple[Any, ...]) -> tuple[Any, ...] | None:
        """Queue consecutive steps as column arrays (at most the rest of the block); returns
        the block's columns once it is complete, else None."""
        self._flush_rows()
        self._parts.append(part)
        self.size += part[0].size
        return self._complete()

    def add_row(self, row: tuple[float, ...]) -> tuple[Any, ...] | None:
        """Queue one step as a row of 14 plain numbers (the columns' values
        in order, the corners and weights four each, has y 1 or 0); returns the block's
        columns once it is complete, else None."""
        self._rows.append(row)
        self.size += 1
        return self._complete()

    def _complete(self) -> tuple[Any, ...] | None:
        if self.size < self.block:
            return None
        self._flush_rows()
        parts = self._parts
        self.clear()
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate([p[c] for p in parts]) for c in range(len(parts[0])))


def block_cells(idx: Int64Array, w: FloatArray, pending: int, block: int,
                size: int) -> tuple[Int64Array, FloatArray]:
    """Consecutive steps' entries of the learner's lag input (its ``_lagged``: a block's
    ``block + 1`` rows of ``size + 3``, flat, the carried row first), the first step
    ``pending`` steps into its block: per step the flat offsets of its corners ``idx`` and of
    the two known inputs, and the values, ``w`` then two columns for the caller to fill."""
    n = w.shape[0]
    cells = np.empty((n, 6), dtype=np.int64)
    cells[:, 4] = ((np.arange(n) + pending) % block + 1) * (size + 3)  # each step's row
    cells[:, :4] = idx + cells[:, 4:5]
    cells[:, 4] += size
    cells[:, 5] = cells[:, 4] + 1
    flat = np.empty((n, 6))
    flat[:, :4] = w
    return cells, flat


class DelayRing:
    """The operating point and θ̂ of the last ``d`` steps (NaN: unknown), a ring whose oldest
    entry is at :attr:`pos`; with each entry, the corners of its point once known (a point's
    corners d steps later are the same).

    Args:
        d: the delay (steps), >= 0.
    """

    def __init__(self, d: int = 0) -> None:
        self.speed: FloatArray = np.empty(0)
        self.fuel: FloatArray = np.empty(0)
        self.theta: FloatArray = np.empty(0)
        self.pos = 0
        #: Per entry: the corners of its point, None: not known.
        self.corners: list[Corners | None] = []
        self.clear(d)

    @property
    def size(self) -> int:
        """``d``."""
        return int(self.speed.size)

    def clear(self, d: int | None = None) -> None:
        """Every entry unknown (``d``: with a new delay, default the same)."""
        d = self.size if d is None else d
        self.speed = np.full(d, math.nan)
        self.fuel = np.full(d, math.nan)
        self.theta = np.full(d, math.nan)
        self.pos = 0
        self.corners = [None] * d

    def _oldest_first(self) -> None:
        j = self.pos
        if j:
            self.speed = np.roll(self.speed, -j)
            self.fuel = np.roll(self.fuel, -j)
            self.theta = np.roll(self.theta, -j)
            self.pos = 0

    def resize(self, d: int) -> None:
        """A new delay: the entries kept are ``a[a.size - d:]`` of the oldest-first arrays
        (none for ``d = 0``), the rest unknown."""
        self._oldest_first()
        out = []
        for a in (self.speed, self.fuel, self.theta):
            keep = a[a.size - d:] if d else a[:0]
            out.append(np.concatenate((np.full(d - keep.size, math.nan), keep)))
        self.speed, self.fuel, self.theta = out
        self.corners = [None] * d

    def shift(self, sp: FloatArray, fu: FloatArray,
              th: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The ring's ``d`` values, oldest first, then these steps' (``n + d`` each: the first
        ``n`` are the values ``d`` steps before each of these steps); the ring moves on by
        them."""
        d = self.size
        if not d:
            return sp, fu, th
        self._oldest_first()
        n = th.size
        hs = np.concatenate((self.speed, sp))
        hf = np.concatenate((self.fuel, fu))
        ht = np.concatenate((self.theta, th))
        self.speed, self.fuel, self.theta = hs[n:], hf[n:], ht[n:]
        self.corners = [None] * d
        return hs, hf, ht

    def shift_one(self, sp: float, fu: float,
                  th: float, corners: Corners) -> tuple[float, float, float, Corners | None]:
        """:meth:`shift` of one step whose point has ``corners``: the values ``d`` steps
        before it and their corners if known (``d = 0``: this step's own)."""
        d = self.size
        if not d:
            return sp, fu, th, corners
        j = self.pos
        out = (self.speed.item(j), self.fuel.item(j), self.theta.item(j), self.corners[j])
        self.speed[j], self.fuel[j], self.theta[j] = sp, fu, th
        self.corners[j] = corners
        self.pos = j + 1 if j + 1 < d else 0
        return out
