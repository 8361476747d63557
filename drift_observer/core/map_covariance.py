r"""The drift map's node covariance: :class:`NodeCovariance`, the full ``P`` of the learned nodes.

Owns the covariance the map learner (:class:`~.map_learner.MapLearner`) carries between its
block updates, its ageing (eq. P) and the block's measurement update (eqs. B1-B3), which it
writes into the table (:class:`~.map_table.DriftMap`: values, variances = the diagonal of
``P``, counts). The equations are in the learner's class docstring; docs/drift-map.md tells
why the covariance is full (the simplified filter's diagonal lost 3-7 % on the real-trace
benches).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from .map_table import DriftMap
from .units import FloatArray, Int64Array

__all__ = ["NodeCovariance"]


class NodeCovariance:
    r"""The full covariance ``P`` of a :class:`DriftMap`'s learned nodes ``L``.

    Random walk ``θ_k = θ_k-1 + η``, ``η ~ N(0, q_w I + q_c 11ᵀ)`` (``q_w`` = ``process_var``,
    ``q_c`` = ``q_w``: a wander of each node and one shared by all). Per update, after the
    ``s`` steps since the last (eq. P, each variance then scaled down to ``p_max`` by
    ``P <- D P D``, which keeps ``P`` positive semi-definite)::

        P <- D (P + s (q_w I + q_c 11ᵀ)) D

    A node ``P`` does not know yet (started, restored from a file) enters with the table's
    variance and no correlation, or, when it was started from its learned neighbours' value
    ``hᵀ θ_C`` (:meth:`link`), as that value plus an independent part: row ``hᵀ P_C·``,
    variance ``hᵀ P_CC h + initial_var``.

    Args:
        drift_map: the table whose learned nodes this is the covariance of.
    """

    def __init__(self, drift_map: DriftMap) -> None:
        self._map = drift_map
        self._cov: FloatArray = np.zeros((0, 0))
        self._nodes: Int64Array = np.empty(0, dtype=np.int64)
        self._pos: Int64Array = np.zeros(drift_map.size, dtype=np.int64)  # node -> row of P
        self._steps = 0
        self._links: dict[int, tuple[Int64Array, FloatArray]] = {}
        # The table's values array P's nodes were read from, None: read them again (a node
        # was started, or the table's nodes replaced: DriftMap.reset/load_state make a new one).
        self._values: FloatArray | None = None

    def age(self, steps: int) -> None:
        """``steps`` more filter steps of the random walk before the next update."""
        self._steps += steps

    def link(self, node: int, corners: Int64Array, h: FloatArray) -> None:
        """``node`` was just started at ``hᵀ θ_corners`` (the weights ``h`` sum to 1)."""
        self._links[node] = (corners, h)

    def nodes_started(self) -> None:
        """Nodes of the table were started (:meth:`DriftMap.start_nodes`) since the last
        update: the next one reads the learned nodes again."""
        self._values = None

    def forget(self) -> None:
        """The table's nodes were replaced (reset, restore): start again from its variances."""
        self._cov = np.zeros((0, 0))
        self._nodes = np.empty(0, dtype=np.int64)
        self._steps = 0
        self._links = {}
        self._values = None

    def update(self, act: Int64Array, gv: FloatArray, e: FloatArray,
               count_weight: float) -> bool:
        r"""(B1)-(B3) of a block: rows ``gv`` (``ny x |A|``) on the active nodes ``act``,
        ``e = y - z - G θ_A`` (the innovations), written into the table (every learned node
        moves; counts of the rows >= ``count_weight`` added). False, and nothing changed but
        ``P`` forgotten, if the solution is not finite::

            M = r I + Gᵀ G P_AA,  θ_L <- θ_L + P_LA M⁻¹ Gᵀ e,  P <- P - P_LA M⁻¹ Gᵀ G P_AL
        """
        m = self._map
        nodes, cov = self._aged()
        at = act if nodes.size == m.size else self._pos[act]
        na = act.size
        rhs = np.empty((na, nodes.size + 1))
        pa = cov[at]  # P_AL
        gt = gv.T
        np.matmul(gt @ gv, pa, out=rhs[:, 1:])  # Gᵀ G P_AL
        np.matmul(gt, e, out=rhs[:, 0])
        mm = rhs[:, at + 1]  # Gᵀ G P_AA
        mm.flat[:: na + 1] += m.settings.measurement_var  # M                           (B1)
        _lu, _piv, x, info = _dgesv()(mm, rhs, overwrite_a=1)
        if info:
            self.forget()
            return False
        delta = x[:, 0] @ pa  # P_LA M⁻¹ Gᵀ e                                            (B2)
        cov -= pa.T @ x[:, 1:]  # P - P_LA M⁻¹ Gᵀ G P_AL                                  (B3)
        pnew = cov.diagonal()
        if not math.isfinite(float(np.add.reduce(delta)) + float(np.add.reduce(pnew))):
            self.forget()
            return False
        # (count_nonzero(axis=) is slow)
        m.apply_update(nodes, delta, None, pnew, (gv >= count_weight).sum(axis=0), act)
        cov += cov.T  # kept symmetric against rounding
        cov *= 0.5
        return True

    def _aged(self) -> tuple[Int64Array, FloatArray]:
        """The learned nodes and their ``P`` aged by the steps since the last update (eq. P)."""
        m = self._map
        st = m.settings
        steps = self._steps
        self._steps = 0
        val = m.flat_values
        if val is self._values:  # the same learned nodes
            nodes, cov = self._nodes, self._cov
            if steps:
                q = steps * st.process_var
                cov.flat[:: nodes.size + 1] += q
                cov += q  # q_c 11ᵀ, q_c = q_w
        else:
            nodes, cov = self._read_nodes(steps)
        d = cov.diagonal()
        if d.size and d.max() > st.max_var:
            over = d > st.max_var
            sc = np.where(over, np.sqrt(st.max_var / np.where(over, d, 1.0)), 1.0)
            cov *= np.multiply.outer(sc, sc)
        return nodes, cov

    def _read_nodes(self, steps: int) -> tuple[Int64Array, FloatArray]:
        """The table's learned nodes, and ``P`` over them aged by ``steps`` (eq. P): what the
        carried ``P`` knows, the new nodes from the table (or their links)."""
        m = self._map
        st = m.settings
        val = m.flat_values
        nodes = np.flatnonzero(~np.isnan(val))
        old = self._nodes
        if old.size == nodes.size and (old.size == 0 or bool(np.array_equal(old, nodes))):
            cov = self._cov
            cov.flat[:: nodes.size + 1] += steps * st.process_var
        else:  # the learned set changed: carry what is known, the new nodes from the table
            cov = np.diag(m.prior_variances(nodes))
            keep = np.isin(nodes, old)
            if keep.any():
                ki = np.flatnonzero(keep)
                oi = np.searchsorted(old, nodes[ki])
                cov[np.ix_(ki, ki)] = self._cov[np.ix_(oi, oi)]
                cov[ki, ki] += steps * st.process_var
                self._link_started(nodes, keep, cov)
            self._links = {}
        if steps:
            cov += steps * st.process_var  # q_c 11ᵀ, q_c = q_w
        self._nodes, self._cov, self._values = nodes, cov, val
        self._pos[nodes] = np.arange(nodes.size)
        return nodes, cov

    def _link_started(self, nodes: Int64Array, keep: npt.NDArray[np.bool_],
                      cov: FloatArray) -> None:
        """The linked new nodes' rows of ``P`` (class docstring)."""
        for node, (corners, h) in self._links.items():
            ni = int(np.searchsorted(nodes, node))
            ci = np.searchsorted(nodes, corners)
            if ni >= nodes.size or nodes[ni] != node or keep[ni] or not keep[ci].all():
                continue
            row = h @ cov[ci]
            cov[ni] = row
            cov[:, ni] = row
            cov[ni, ni] = float(h @ row[ci]) + self._map.settings.initial_var


def _dgesv() -> Any:
    """LAPACK's general solver (scipy; imported at the first update, not at start-up)."""
    from scipy.linalg import lapack

    return lapack.dgesv
