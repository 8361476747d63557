"""First-order IIR filters in numpy (private): ``scipy.signal.lfilter`` without importing it.

``scipy.signal`` takes 1-2 s to import (it pulls in ``scipy.stats``), and every command, the
node included, would pay it for a handful of first-order recursions: the exponentially
weighted sums of :mod:`.drift_std`, the sensor lag of eq. (2) in ``identify``/``tune`` and
``synth``. :func:`lfilter` computes those,

    y_k = b0 x_k + z_{k-1},   z_k = c y_k,   c = -a1 / a0,   z_{-1} = zi

(``lfilter([b0], [a0, a1], x, zi=[zi])`` of scipy's transposed direct form II), block by
block: within a block of :data:`BLOCK` samples the response from a zero start is a product
with the lower-triangular Toeplitz matrix ``T[k, j] = c^(k-j)``; the blocks' end values form
the same recursion with pole ``c^BLOCK``, solved the same way. Each output is a sum of at most
:data:`BLOCK` terms plus the carried state, so the rounding stays that of the scalar loop
(the filters here have ``|c| < 1``).

Anything else (higher orders, ``|c| >= 1``, an input that is not finite, whose NaN a matrix
product would smear over its whole block) goes to ``scipy.signal.lfilter``, imported then.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import numpy.typing as npt

from .units import FloatArray

__all__ = ["BLOCK", "lfilter"]

#: Block length of the Toeplitz products.
BLOCK = 16
_SMALL = 2 * BLOCK


def _scan(h: FloatArray, c: float) -> FloatArray:
    """``y_k = c y_{k-1} + h_k`` from ``y_{-1} = 0`` (``h`` finite, ``|c| < 1``)."""
    n = h.size
    if n <= _SMALL:
        out = np.empty(n)
        acc = 0.0
        for i, v in enumerate(h.tolist()):
            acc = c * acc + v
            out[i] = acc
        return out
    nb = -(-n // BLOCK)
    hb = np.zeros(nb * BLOCK)
    hb[:n] = h
    powers = c ** np.arange(BLOCK + 1, dtype=np.float64)
    k = np.arange(BLOCK)
    lag = k[:, None] - k[None, :]
    toeplitz = np.where(lag >= 0, powers[np.maximum(lag, 0)], 0.0)
    r = hb.reshape(nb, BLOCK) @ toeplitz.T  # each block from a zero start
    ends = _scan(np.ascontiguousarray(r[:, -1]), float(powers[BLOCK]))
    carry = np.concatenate(([0.0], ends[:-1]))  # y just before each block
    r += carry[:, None] * powers[1:][None, :]
    y: FloatArray = r.reshape(-1)[:n]
    return y


def _filter(b0: float, c: float, x: FloatArray, zi: float) -> tuple[FloatArray, float]:
    h = b0 * x
    if h.size:
        h[0] += zi
    y = _scan(h, c)
    return y, (c * float(y[-1]) if y.size else zi)


@overload
def lfilter(b: Sequence[float], a: Sequence[float], x: npt.ArrayLike) -> FloatArray: ...
@overload
def lfilter(b: Sequence[float], a: Sequence[float], x: npt.ArrayLike,
            zi: Sequence[float]) -> tuple[FloatArray, FloatArray]: ...


def lfilter(b: Sequence[float], a: Sequence[float], x: npt.ArrayLike,
            zi: Sequence[float] | None = None) -> Any:
    """``scipy.signal.lfilter(b, a, x[, zi])`` for 1-D ``x`` (same results to rounding)."""
    xs = np.asarray(x, dtype=np.float64)
    bb = [float(v) for v in b]
    aa = [float(v) for v in a]
    simple = (len(bb) == 1 and len(aa) == 2 and aa[0] != 0.0 and xs.ndim == 1
              and (zi is None or len(zi) == 1))
    if simple:
        b0, c = bb[0] / aa[0], -aa[1] / aa[0]
        z0 = 0.0 if zi is None else float(zi[0])
        if abs(c) < 1.0 and np.isfinite(b0) and np.isfinite(z0) and bool(
                np.isfinite(xs).all()):
            y, zf = _filter(b0, c, xs, z0)
            return y if zi is None else (y, np.array([zf]))
    from scipy.signal import lfilter as scipy_lfilter  # the general case

    if zi is None:
        return scipy_lfilter(b, a, xs)
    return scipy_lfilter(b, a, xs, zi=zi)
