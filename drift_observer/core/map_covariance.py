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
        _dgesv()  # imported now: not as a pause at the first update (the node's step)
        self._map = drift_map
        self._cov: FloatArray = np.zeros((0, 0))
        self._nodes: Int64Array = np.empty(0, dtype=np.int64)
        self._steps = 0
        self._links: dict[int, tuple[Int64Array, FloatArray]] = {}
        # The table's values array P's nodes were read from, None: read them again (a node
        # was started, or the table's nodes replaced: DriftMap.reset/load_state make a new one).
        self._values: FloatArray | None = None
        # The block update's two buffers (:meth:`update`), the first one's P being self._cov;
        # None: not made yet for this P.
        self._bufs: tuple[_Buffer, _Buffer] | None = None
        self._walk_key: tuple[int, float] = (-1, 0.0)
        self._walk_q: FloatArray = np.zeros((0, 0))

    def __getstate__(self) -> dict[str, Any]:
        # (a copy makes its own buffers: the views into one would not be copied as such)
        return {**self.__dict__, "_bufs": None}

    def age(self, steps: int) -> None:
        """``steps`` more filter steps of the random walk before the next update."""
        self._steps += steps

    def link(self, node: int, corners: Int64Array, h: FloatArray) -> None:
        """``node`` was just started at ``hᵀ θ_corners`` (the weights ``h`` sum to 1)."""
        self._links[node] = (corners, h)

    def start_nodes(self, th: FloatArray, idx: Int64Array, w: FloatArray,
                    need: npt.NDArray[np.bool_], unlearned: npt.NDArray[np.bool_]) -> None:
        """Start the table's never-learned nodes ``need`` marks among the corners ``idx``
        (weights ``w``, per step) of a block's steps, each at the first step that needs it:
        prior mean the map's value there from its learned corners (:meth:`link`), or that
        step's θ̂ ``th`` if it has none."""
        rows, cols = np.nonzero(need)
        nodes, first = np.unique(idx[rows, cols], return_index=True)
        m = self._map
        for node, row in zip(nodes.tolist(), rows[first].tolist()):
            known = ~unlearned[row] & (w[row] > 0.0)
            sw = float(w[row][known].sum())
            if sw > 0.0:
                corners, h = idx[row][known], w[row][known] / sw
                m.start_nodes(np.array([node]), float(h @ m.flat_values[corners]))
                self.link(node, corners, h)
            else:
                m.start_nodes(np.array([node]), float(th[row]))
        self.nodes_started()

    def nodes_started(self) -> None:
        """Nodes of the table were started (:meth:`DriftMap.start_nodes`) since the last
        update: the next one reads the learned nodes again."""
        self._values = None

    def forget(self) -> None:
        """The table's nodes were replaced (reset, restore): start again from its variances."""
        self._cov = np.zeros((0, 0))
        self._bufs = None
        self._nodes = np.empty(0, dtype=np.int64)
        self._steps = 0
        self._links = {}
        self._values = None

    def update(self, gg: FloatArray, counts: Int64Array | None) -> bool:
        r"""(B1)-(B3) of a block over the learned nodes ``L`` (in node order): ``gg`` =
        ``[Gᵀ G; (Gᵀ e)ᵀ]`` (``|L| + 1`` rows) of its rows ``G`` (0 off the active nodes ``A``)
        and innovations ``e = y - z - G θ``, written into the table (every learned node moves;
        ``counts`` added unless None). False, and nothing changed but ``P`` forgotten, if the
        solution is not finite::

            M = r I + Gᵀ G P,  θ_L <- θ_L + P M⁻¹ Gᵀ e,  P <- P - P M⁻¹ Gᵀ G P = r P M⁻¹

        (the rows and columns of the nodes off ``A`` are 0 in ``Gᵀ G``: the same as the
        ``|A| x |A|`` system of the learner's class docstring, eqs. B1-B3; over every learned
        node ``M⁻¹ Gᵀ G P = M⁻¹ (M - r I) = I - r M⁻¹``, so one solve, ``Y = P M⁻¹``, gives
        both). One LAPACK solve with ``Mᵀ = r I + P Gᵀ G`` gives ``Y`` (``Mᵀ Yᵀ = P``) and the
        step (``P M⁻¹ = Mᵀ⁻¹ P``: ``Mᵀ⁻¹ P Gᵀ e``), in place in a buffer that holds
        ``[Gᵀ G P; (P Gᵀ e)ᵀ; P]`` (:class:`_Buffer`; two: the new ``P`` goes into the other).
        """
        m = self._map
        nodes, cov = self._aged()
        r = m.settings.measurement_var
        if self._bufs is None or cov is not self._bufs[0].cov:  # a new P (or a copy's)
            self._bufs = (_Buffer(cov), _Buffer(cov))
            cov = self._cov = self._bufs[0].cov
        cur, nxt = self._bufs
        np.dot(gg, cov, out=cur.head)  # [Gᵀ G P; (P Gᵀ e)ᵀ]
        cur.diag += r  # M = r I + Gᵀ G P (LAPACK's order: Mᵀ)                          (B1)
        # Mᵀ [X | Yᵀ] = [P Gᵀ e | P] in place (LAPACK's Fortran-ordered arrays are the
        # transposes of the buffer's rows): the step X = P M⁻¹ Gᵀ e and Y.
        _lu, _piv, x, info = _dgesv()(cur.mt, cur.rhs, overwrite_a=1, overwrite_b=1)
        if x is not cur.rhs:  # (not in place: a LAPACK wrapper that copies)
            cur.rhs[...] = x
        if info or not math.isfinite(float(np.add.reduce(cur.tail, axis=None))):
            self.forget()
            return False
        y = cur.cov  # now Y
        cov = np.add(y, y.T, out=nxt.cov)  # (B3): P - P M⁻¹ Gᵀ G P = r P M⁻¹, kept symmetric
        cov *= 0.5 * r
        m.apply_update(nodes, cur.step, cov.diagonal(), counts)  # (B2)
        self._cov = cov
        self._bufs = (nxt, cur)
        return True

    def _walk(self, steps: int, size: int) -> FloatArray:
        """The random walk's covariance over ``steps`` steps, ``steps (q_w I + q_c 11ᵀ)`` with
        ``q_c = q_w`` (eq. P; kept between blocks)."""
        q = steps * self._map.settings.process_var
        key = (size, q)
        if self._walk_key != key:
            self._walk_key, self._walk_q = key, (np.eye(size) + 1.0) * q
        return self._walk_q

    def _aged(self) -> tuple[Int64Array, FloatArray]:
        """The learned nodes and their ``P`` aged by the steps since the last update (eq. P)."""
        m = self._map
        st = m.settings
        steps = self._steps
        self._steps = 0
        if m.flat_values is self._values:  # the same learned nodes
            nodes, cov = self._nodes, self._cov
            if steps:
                cov += self._walk(steps, nodes.size)
        else:
            nodes, cov = self._read_nodes(steps)
        d = cov.diagonal()
        if d.size and max(d.tolist()) > st.max_var:  # (a Python max: faster at this size)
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


class _Buffer:
    """The arrays of a block update over ``n`` learned nodes (:meth:`NodeCovariance.update`):
    one ``(2 n + 1) x n`` array, its rows ``Gᵀ G P`` (then ``M``), ``(P Gᵀ e)ᵀ`` (then the
    step) and ``P`` (then ``Y``), and the views of it that the update uses.

    Args:
        cov: ``P``, copied in.
    """

    def __init__(self, cov: FloatArray) -> None:
        n = cov.shape[0]
        buf = np.empty((2 * n + 1, n))
        buf[n + 1:] = cov
        self.head = buf[:n + 1]  # the product's rows
        self.diag = buf.reshape(-1)[:n * n:n + 1]  # the diagonal of its first n rows
        self.mt = buf[:n].T  # Mᵀ (Fortran order)
        self.rhs = buf[n:].T  # [P Gᵀ e | P] (Fortran order), then the solution
        self.tail = buf[n:]
        self.step = buf[n]
        self.cov = buf[n + 1:]


def _dgesv() -> Any:
    """LAPACK's general solver (scipy; imported with the first covariance, not at start-up
    of the package)."""
    global _SOLVER
    if _SOLVER is None:
        from scipy.linalg import lapack

        _SOLVER = lapack.dgesv
    return _SOLVER


_SOLVER: Any = None
