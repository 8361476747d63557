r"""The weight ``λ`` of the drift map against θ̂ (eq. C of :class:`~.map_learner.MapLearner`).

The map learner predicts each sensor sample twice through the sensor's lag (eq. M2): ``ŷ`` from
the map and ``z_o`` from the causal ``m + θ̂``. ``λ`` is the least-squares weight of the map in
the combination ``Θ̃ = λ Θ̂ + (1 - λ) θ̂`` (eq. E; Bates and Granger 1969), judged on each
sample's own news: every quantity is differenced from the previous sample ``Δ`` steps before,
which undoes the lag's memory (``x_k - a^Δ x_k-Δ`` is ``(1 - a)`` times the newest input when
``Δ = 1``)::

    ẽ = e_o - a^Δ e_o',   δ̃ = δ - a^Δ δ',   e_o = y - z_o,   δ = ŷ - z_o
    λ̂ = Σ ẽ δ̃ / Σ δ̃²,   σ² = Σ_blocks u² / (Σ δ̃²)²,   u = Σ_block (ẽ δ̃ - λ̂ δ̃²)
    λ = clip(λ̂ (1 - κ² σ² / λ̂²), 0, 1)                                               (C)

the sums exponentially weighted over :data:`COMBINE_WINDOW` samples, ``σ`` with the learner's
blocks as clusters (a coloured model error correlates the samples of a block) and ``λ̂`` shrunk
positive-part James-Stein with ``κ`` = :data:`COMBINE_CONFIDENCE`: the map's share only as far
as the sensor's evidence goes. Without the differences the lag weighs the errors' slow part,
where a map looks better than θ̂ on a coloured model error, and not their fast part, where it
is worse (docs/drift-map.md). The sensor noise cancels in ``δ``.

Cost: a block only queues its samples' ``(e_o, δ)`` (a view of the learner's rows) with their
steps; the queue is differenced and summed at once at the end of each call of the learner
(:meth:`CombineWeight.flush`, about twenty numpy calls), then ``λ`` follows block by block in
plain Python: the same numbers however the calls cut the blocks (the node flushes each one).
"""

from __future__ import annotations

import math

import numpy as np

from .units import FloatArray, Int64Array

__all__ = ["COMBINE_CONFIDENCE", "COMBINE_FORM", "COMBINE_WINDOW", "CombineWeight",
           "shrunk_weight"]

#: Sensor samples in the exponential window of λ's sums (eq. C).
COMBINE_WINDOW = 10_000
#: ``κ`` of λ's shrinkage (eq. C): the map's share only where the sensor's evidence is clear.
COMBINE_CONFIDENCE = 1.0
#: What λ's sums in a checkpoint are of: 2, the differences from the previous sample (one
#: without it has none (0.3) or sums of the lagged predictions (builds before this form):
#: those are not restored, the evidence starts again).
COMBINE_FORM = 2


def shrunk_weight(ca: float, cb: float, cc: float) -> float:
    """λ of eq. (C) from its sums ``Σ ẽ δ̃``, ``Σ δ̃²`` and the blocks' squared scores ``Σ u²``:
    ``λ̂ = ca / cb`` shrunk positive-part James-Stein, ``λ̂ (1 - κ² σ² / λ̂²)`` with
    ``σ² = Σ u² / (Σ δ̃²)²``, clipped to [0, 1]; 1 without evidence (``cb`` 0)."""
    if not cb > 0.0:
        return 1.0
    lam = ca / cb
    if not lam > 0.0:
        return 0.0
    lam -= COMBINE_CONFIDENCE ** 2 * cc / (cb * cb * lam)
    return min(max(lam, 0.0), 1.0)


class CombineWeight:
    """λ of eq. (C) from the learner's blocks: :meth:`queue` a block's samples, :meth:`flush`
    the queue at the end of the learner's call (λ after each of its blocks); :meth:`start`
    where the carried prediction starts (the next sample has no previous one).

    Args:
        block_steps: the learner's ``B``.
    """

    def __init__(self, block_steps: int) -> None:
        self._a = 0.0
        self._every: Int64Array = np.arange(block_steps)  # a block's steps, a sample at each
        #: Per queued block: its samples' (e_o, δ) rows, their steps in the block (None:
        #: every step), the step of the block's first one, how far the map's update moved the
        #: previous sample's δ, and whether its first sample starts the chain (no previous).
        self.queued: list[tuple[FloatArray, Int64Array | None, int, float, bool]] = []
        self._chain = True  # the next sample queued has no previous one
        self._prev_eo = self._prev_delta = 0.0  # the last sample flushed: e_o, δ, its step
        self._prev_step = 0
        self.steps = 0  # the steps the learner has given its blocks (the samples' clock)
        self.sums = [0.0, 0.0, 0.0, 0.0]  # Σ ẽ δ̃, Σ δ̃², Σ u², N (exponentially weighted)
        self.seen = 0  # samples since the observer (re)started
        self.warmup = 0  # samples after a start left out of the sums
        self.lam = 0.0  # λ of eq. (E)

    def set_pole(self, a: float) -> None:
        """The sensor's pole ``a`` (eq. 1)."""
        self._a = a

    @property
    def has_evidence(self) -> bool:
        """Whether the sums hold some evidence (Σ δ̃² > 0)."""
        return self.sums[1] > 0.0

    def start(self) -> None:
        """The carried prediction starts at a sensor sample (``z = z_o = y``, ``g = 0``
        there): the next sample is not differenced (its previous one is ``(0, 0)``)."""
        self._chain = True

    def queue(self, pair: FloatArray, sel: Int64Array | None, base: int, moved: float) -> None:
        """A block's samples: ``pair`` their ``(e_o, δ)`` rows (kept as they are until
        :meth:`flush`) at the steps ``base + sel`` (``sel`` None: every step from ``base``);
        ``moved``: how far the map's update since the previous sample moved that sample's
        ``ŷ`` (its ``δ`` is taken with this block's map)."""
        self.queued.append((pair, sel, base, moved, self._chain))
        self._chain = False

    def flush(self) -> list[float]:
        """Eq. (C) over the queued blocks: each sample differenced from the previous one
        ``Δ`` steps before (``ẽ = e_o - a^Δ e_o'``, ``δ̃ = δ - a^Δ δ'``), each block's sums
        into λ's window; returns λ after each block, and empties the queue."""
        q = self.queued
        if not q:
            return []
        self.queued = []
        pairs, sels, bases, moved, chains = zip(*q)
        ny = [p.shape[0] for p in pairs]
        every = self._every
        pair = np.concatenate(pairs) if len(q) > 1 else pairs[0]
        step = np.concatenate([every[:k] if s is None else s for s, k in zip(sels, ny)])
        step += np.repeat(bases, ny)
        before = np.empty_like(step)  # the previous sample's step and (e_o, δ)
        before[0] = self._prev_step
        before[1:] = step[:-1]
        prev = np.empty_like(pair)
        prev[0] = self._prev_eo, self._prev_delta
        prev[1:] = pair[:-1]
        first = np.cumsum([0, *ny[:-1]])  # each block's first sample
        prev[first, 1] += moved
        with np.errstate(under="ignore"):
            w = np.power(self._a, np.subtract(step, before, dtype=float))
        if any(chains):
            w[first[np.flatnonzero(chains)]] = 0.0
        d = pair - w[:, None] * prev
        ed = np.add.reduceat(d[:, 0] * d[:, 1], first).tolist()
        dd = np.add.reduceat(d[:, 1] * d[:, 1], first).tolist()
        self._prev_eo, self._prev_delta = pair.item(-1, 0), pair.item(-1, 1)
        self._prev_step = int(step[-1])
        # λ block by block, after the warm-up (a few hundred blocks a call: plain floats)
        out = []
        lam, seen, warm = self.lam, self.seen, self.warmup
        ca, cb, cc, cn = self.sums
        b1 = 1.0 - 1.0 / COMBINE_WINDOW
        isfinite = math.isfinite
        for k, a, b in zip(ny, ed, dd):
            seen += k
            if seen > warm:
                beta = b1 ** k
                na, nb = beta * ca + a, beta * cb + b
                if isfinite(na) and isfinite(nb) and nb > 0.0:
                    u = a - na / nb * b  # the block's score at the window's λ̂
                    nc = beta * cc + u * u
                    if isfinite(nc):
                        ca, cb, cc, cn = na, nb, nc, beta * cn + k
                        lam = shrunk_weight(ca, cb, cc)
            out.append(lam)
        self.sums = [ca, cb, cc, cn]
        self.lam, self.seen = lam, seen
        return out

    def forget(self, lam: float, *, restarted: bool = False) -> None:
        """The evidence starts again (the map or, ``restarted``, the observer started again;
        then its warm-up too): λ is ``lam`` until new evidence."""
        self.sums = [0.0, 0.0, 0.0, 0.0]
        self.lam = lam
        if restarted:
            self.seen = 0

    def restore(self, sums: list[float] | None, seen: int, lam: float) -> None:
        """Sums and samples seen from a checkpoint (None: none kept); λ from them, or ``lam``
        without evidence."""
        self.sums = [0.0, 0.0, 0.0, 0.0] if sums is None else [float(x) for x in sums]
        self.seen = seen if sums is not None else 0
        self.lam = shrunk_weight(*self.sums[:3]) if self.has_evidence else lam

    def to_list(self) -> list[float]:
        """The checkpoint's ``combine`` entry: the sums and the samples seen."""
        return [*self.sums, self.seen]
