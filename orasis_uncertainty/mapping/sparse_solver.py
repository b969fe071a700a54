"""Sparse information-form pose-graph solver with selective covariance recovery.

A graph of N nodes (frames): pose nodes (``D`` = 3 in 2D, 6 in 3D, right perturbation) and
point nodes (position only, ``d`` dims, additive perturbation in the anchor's axes), one
anchor node fixed at its mean (the gauge: its covariance is zero, as in the store), and
stacked factors (:class:`~orasis_uncertainty.mapping.factors.FactorBlock`).

- :meth:`SparseGraph.solve`: Gauss-Newton on the manifold; each iteration linearizes every
  factor (vectorized), assembles the sparse information matrix ``H = J^T J`` and gradient,
  and solves with a sparse LDL^T factorization (QDLDL with AMD ordering, ``qdldl``: see
  requirements/dev.txt for why); the symbolic analysis is done once per graph. Cost per
  iteration: O(factors) numpy work plus the factorization, O(nnz(L)); memory O(nnz(L)),
  never a dense N x N matrix.
- :meth:`SparseGraph.joint_covariance`: the joint marginal covariance of a few nodes,
  correlations included (the blocks of ``H^-1``), never a dense inverse: with
  ``H = P (I + L) D (I + L)^T P^T``, ``H^-1[i, j] = Y_i^T D^-1 Y_j`` where
  ``Y_i = (I + L)^-1 P^T E_i`` is nonzero only on the elimination-tree ancestors of node i's
  columns; each node's ``Y`` is one triangular solve restricted to them (a product with a
  dense block per segment of the path: ``_Factor``), cached until the next factorization (a
  node asked for every message costs one solve per solve of the graph), and a pair is a
  product over their common ancestors.
- Calibration parameters (optional): scalars appended after the nodes' columns (additive
  perturbation, each with a Gaussian prior ``N(mean, sigma^2)``), read by range-biased point
  factors (:class:`~orasis_uncertainty.mapping.factors.RangeBiasBlock`) and by SE(2)
  odometry factors with gains (:class:`~orasis_uncertainty.mapping.factors.OdometryGainBlock`);
  :meth:`SparseGraph.parameter_covariance` gives their joint covariance with nodes.

The factorization kept is the one of the last Gauss-Newton iteration, i.e. ``H`` at the
point before the last step (below ``tolerance`` at convergence).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
import qdldl  # type: ignore[import-not-found]
import scipy.sparse as sp  # type: ignore[import-untyped]
import scipy.sparse.linalg as spla  # type: ignore[import-untyped]
from scipy.linalg import blas  # type: ignore[import-untyped]

from orasis_uncertainty.mapping.factors import (
    FactorBlock,
    OdometryGainBlock,
    PriorBlock,
    RangeBiasBlock,
    exp_retract,
    relative_positions,
    whitening,
)

__all__ = ["SolveReport", "SparseGraph"]


@dataclass(frozen=True)
class SolveReport:
    """Outcome of :meth:`SparseGraph.solve`: iterations run, whether the last step was below
    the tolerance, the cost ``0.5 |y|^2`` at the linearization point of the last iteration,
    and the numeric factorizations formed (the kept one included)."""

    iterations: int
    converged: bool
    cost: float
    factorizations: int = 0


def _singular() -> ValueError:
    return ValueError(
        "the information matrix of the pose graph is singular: some frame is not fully "
        "determined by the relations"
    )


class SparseGraph:
    """Nodes, factors and a solver (see the module docstring).

    ``T`` (N, n, n): node means (a point node's rotation block is ignored, its position is
    ``T[:, :d, d]``); ``point`` (N,) bool; ``blocks``: factor stacks indexing nodes; ``anchor``:
    the node fixed as the gauge. Calibration parameters (optional): ``params`` (P,) their
    values, ``param_prior`` (P, 2) each one's prior (mean, sigma > 0), ``bias_blocks`` the
    range-biased factors reading them; their columns follow the nodes' (``param_offset``).
    """

    #: :meth:`solve` reuses its last factorization after a step whose largest component is
    #: below this (m, rad): H then moves by about that much relative, and the chord steps
    #: contract at Gauss-Newton's own rate. Measured (tolerance 1e-11): the same iteration
    #: counts as a factorization per step on sphere400, grid3d:2000, manhattanOlson3500 and
    #: grid2d:10000 (11 / 9 / 10 / 9), with 6 / 5 / 6 / 6 factorizations instead of
    #: 11 / 9 / 10 / 9; from 0.1 up, one or two more iterations.
    CHORD_BELOW = 1e-2

    def __init__(
        self,
        T: np.ndarray,
        point: np.ndarray,
        blocks: list[FactorBlock],
        anchor: int | None = 0,
        priors: list[PriorBlock] | None = None,
        params: np.ndarray | None = None,
        param_prior: np.ndarray | None = None,
        bias_blocks: list[RangeBiasBlock | OdometryGainBlock] | None = None,
    ) -> None:
        self.T = np.array(T, dtype=np.float64)
        self.n = self.T.shape[-1]
        self.d = self.n - 1
        self.D = 3 if self.d == 2 else 6
        self.point = np.asarray(point, dtype=bool).copy()
        if anchor is not None and self.point[anchor]:
            raise ValueError("anchor: a position-only node cannot be the gauge")
        self.blocks = blocks
        self.priors = list(priors or [])
        self.anchor = None if anchor is None else int(anchor)
        dims = np.where(self.point, self.d, self.D)
        if self.anchor is not None:
            dims[self.anchor] = 0  # fixed: no columns in the system
        self.dims = dims
        self.offset = np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(np.int64)
        self.params = np.array(params if params is not None else [], dtype=np.float64).ravel()
        self.param_prior = np.array(
            param_prior if param_prior is not None else np.zeros((0, 2)), dtype=np.float64
        ).reshape(len(self.params), 2)
        self.bias_blocks = list(bias_blocks or [])
        #: the first parameter's column (the parameters follow every node's columns)
        self.param_offset = int(dims.sum())
        self.size = self.param_offset + len(self.params)
        self._factor: qdldl.Solver | None = None
        self._factor_pattern: np.ndarray | None = None
        self._slot: np.ndarray | None = None
        self._ldl: _Factor | None = None
        self._columns: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._pairs: dict[tuple[int, int], np.ndarray] = {}  # covariance_block's, (a <= b)
        #: the means at which the kept factorization was formed (None: none yet); after
        #: :meth:`solve`, the point before the last step (a map file rebuilds the factor there)
        self.T_linearized: np.ndarray | None = None
        #: the parameters' values where the kept factorization was formed (as ``T_linearized``)
        self.params_linearized: np.ndarray | None = None

    @classmethod
    def from_factors(
        cls,
        T: np.ndarray,
        point: np.ndarray,
        factors: list[tuple[int, int, str, np.ndarray, np.ndarray]],
        anchor: int | None = 0,
        priors: list[PriorBlock] | None = None,
    ) -> SparseGraph:
        """A graph from factors ``(parent node, child node, kind, Z, information)`` (kind
        "full" / "partial": between, "point": position-only; information D x D, or d x d for
        a point), stacked by kind and rank."""
        by_kind: dict[str, list] = {}
        for row in factors:
            by_kind.setdefault("point" if row[2] == "point" else "between", []).append(row)
        blocks = []
        for kind, rows in by_kind.items():
            info = np.stack([np.asarray(r[4], dtype=np.float64) for r in rows])
            try:  # all full rank: one stacked Cholesky
                Ws = list(np.swapaxes(np.linalg.cholesky(info), 1, 2))
            except np.linalg.LinAlgError:
                Ws = [whitening(L) for L in info]
            groups: dict[int, list] = {}
            for r, W in zip(rows, Ws, strict=True):
                if W.shape[0]:
                    groups.setdefault(W.shape[0], []).append((r[0], r[1], r[3], W))
            blocks += [
                FactorBlock(
                    kind,
                    np.array([f[0] for f in fs], dtype=np.int64),
                    np.array([f[1] for f in fs], dtype=np.int64),
                    np.stack([f[2] for f in fs]).astype(np.float64),
                    np.stack([f[3] for f in fs]),
                )
                for fs in groups.values()
            ]
        return cls(T, point, blocks, anchor, priors)

    def positions(self, nodes: list[int], reference: int) -> tuple[np.ndarray, np.ndarray]:
        """``(mean (k, d), cov (k d, k d))`` of the nodes' positions in the reference node's
        axes and origin (the store's ``joint_positions`` contract), correlations included."""
        if self.point[reference]:
            raise ValueError("reference: a position-only node has no axes")
        nodes = list(nodes)
        k, d, D = len(nodes), self.d, self.D
        idx = np.array(nodes, dtype=np.int64)
        axes = np.where(self.point[idx][:, None, None], np.eye(d), self.T[idx, :d, :d])
        mean, Ji, Jr = relative_positions(self.T[idx], axes, self.T[reference])
        S = self.joint_covariance([*nodes, reference])
        starts = np.concatenate(
            [[0], np.cumsum([d if self.point[nd] else D for nd in [*nodes, reference]])]
        )
        J = np.zeros((k * d, S.shape[0]))
        for i in range(k):
            J[i * d : (i + 1) * d, starts[i] : starts[i] + d] = Ji[i]
            J[i * d : (i + 1) * d, starts[k] :] = Jr[i]
        cov = J @ S @ J.T
        cov += cov.T
        cov *= 0.5
        return mean, cov

    def __deepcopy__(self, memo: dict) -> SparseGraph:
        """A copy without the solver object (its L, D and permutation are kept: covariance
        queries need only them; the next solve factorizes anew)."""
        import copy

        out = SparseGraph.__new__(SparseGraph)
        memo[id(self)] = out
        for k, v in self.__dict__.items():
            out.__dict__[k] = (
                None if k in ("_factor", "_factor_pattern") else copy.deepcopy(v, memo)
            )
        if self._factor is not None and out._ldl is None:
            out._ldl = copy.deepcopy(self._factors(), memo)
        return out

    # ------------------------------------------------------------------ assembly
    def _block_entries(self, blk: FactorBlock):
        """Row and column indices of the Hessian entries of one factor block, in the order
        :meth:`linear_system` emits their values: (aa, bb, ab) blocks, each (k, m1, m2)."""
        da = self.D
        db = self.d if blk.kind == "point" else self.D
        ra = self.offset[blk.ia][:, None] + np.arange(da)
        rb = self.offset[blk.ib][:, None] + np.arange(db)
        out = []
        for r1, r2 in ((ra, ra), (rb, rb), (ra, rb)):
            out.append(
                (
                    np.broadcast_to(r1[:, :, None], (len(r1), r1.shape[1], r2.shape[1])),
                    np.broadcast_to(r2[:, None, :], (len(r1), r1.shape[1], r2.shape[1])),
                )
            )
        return out

    def _pattern(self) -> None:
        """The upper triangle of H in CSC form (indptr, indices) and, for every entry the
        assembly emits, its slot in the CSC data (or the dummy slot nnz for the entries of
        the anchor and of the lower triangle). Computed once per graph structure (by node
        blocks when the graph has factor blocks only: :meth:`_node_block_pattern`)."""
        if self._node_block_pattern():
            return
        live = self.dims > 0
        rows, cols, ok = [], [], []
        for blk in self.blocks:
            fa, fb = live[blk.ia], live[blk.ib]
            for (r, c), m in zip(self._block_entries(blk), (fa, fb, fa & fb), strict=True):
                # (ab blocks: the entry (i, j) or, if below the diagonal, its mirror (j, i))
                lo, hi = np.minimum(r, c), np.maximum(r, c)
                rows.append(lo.ravel())
                cols.append(hi.ravel())
                ok.append(np.broadcast_to(m[:, None, None], r.shape).ravel().copy())
        rows_a = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols_a = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        ok_a = np.concatenate(ok) if ok else np.zeros(0, bool)
        # diagonal blocks: keep only their upper triangle once (their lower entries mirror
        # onto the same slot and would count twice)
        diag_lower = (
            np.concatenate([m for blk in self.blocks for m in self._diag_lower_masks(blk)])
            if self.blocks
            else np.zeros(0, bool)
        )
        ok_a &= ~diag_lower
        # priors: dense blocks over their nodes' columns, upper triangle only
        prow, pcol, pok = [], [], []
        for pr in self.priors:
            idx = self._prior_columns(pr)
            r, c = np.meshgrid(idx, idx, indexing="ij")
            prow.append(r.ravel())
            pcol.append(c.ravel())
            pok.append(((r >= 0) & (c >= 0) & (r <= c)).ravel())
        if self.priors:
            rows_a = np.concatenate([rows_a, *prow])
            cols_a = np.concatenate([cols_a, *pcol])
            ok_a = np.concatenate([ok_a, *pok])
        if self.bias_blocks or len(self.params):
            brow, bcol, bok = self._bias_pattern()
            rows_a = np.concatenate([rows_a, brow])
            cols_a = np.concatenate([cols_a, bcol])
            ok_a = np.concatenate([ok_a, bok])
        n = self.size
        key = cols_a[ok_a] * n + rows_a[ok_a]
        uniq, inv = np.unique(key, return_inverse=True)
        slot = np.full(len(rows_a), len(uniq), dtype=np.int64)
        slot[ok_a] = inv
        ucol = uniq // n
        self._indices = (uniq - ucol * n).astype(np.int64)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(ucol, minlength=n))])
        self._slot = slot
        self._nnz = len(uniq)

    def _node_block_pattern(self) -> bool:
        """:meth:`_pattern` of a graph of factor blocks only (no priors, no parameters),
        formed from the pairs of nodes the factors join rather than from every scalar entry
        (one sort of the node pairs instead of one of the entries: the same indptr, indices,
        slots). A node's columns are contiguous, so a column's rows are the row nodes of its
        node, each a run of rows (the diagonal node's run ending at the column). False (nothing
        done) for the other graphs."""
        if self.priors or self.bias_blocks or len(self.params) or not self.blocks:
            return False
        if any(bool(np.any(blk.ia == blk.ib)) for blk in self.blocks):
            return False
        N = len(self.dims)
        live = self.dims > 0
        off, w = self.offset, self.dims
        # node pairs (row node <= column node) of every factor block: aa, bb, ab
        pa = np.concatenate([blk.ia for blk in self.blocks])
        pb = np.concatenate([blk.ib for blk in self.blocks])
        lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
        ends = np.concatenate([pa, pb])
        cand_r = np.concatenate([ends, lo])
        cand_c = np.concatenate([ends, hi])
        keep = live[cand_r] & live[cand_c]
        keys, inv = np.unique(cand_c[keep] * N + cand_r[keep], return_inverse=True)
        kc, kr = keys // N, keys % N
        # a column node's row runs, in row order: start of each run within the column
        wr = w[kr]
        wr_off = np.where(kr == kc, 0, wr)  # the diagonal run is the last one
        first = np.concatenate([[True], kc[1:] != kc[:-1]])
        group_start = np.flatnonzero(first)
        csum = np.cumsum(wr_off) - wr_off
        start = csum - np.repeat(csum[group_start], np.diff(np.append(group_start, len(kc))))
        above = np.zeros(N, dtype=np.int64)  # rows above the diagonal run, per column node
        np.add.at(above, kc, wr_off)
        # column counts: node J's column q holds above[J] + q + 1 rows
        col_node = np.repeat(np.arange(N), w)
        q = np.arange(self.size) - off[col_node]
        counts = above[col_node] + q + 1
        counts[~live[col_node]] = 0
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        nnz = int(indptr[-1])
        indices = np.empty(nnz, dtype=np.int64)
        # fill each run: pair u's rows off[kr] + p at the columns off[kc] + q (p <= q on the
        # diagonal), grouped by the two widths
        for diagonal in (False, True):
            runs = np.flatnonzero((kr == kc) == diagonal)
            widths = w[kc[runs]] * 16 + w[kr[runs]]
            for key in np.unique(widths).tolist():
                sel = runs[widths == key]
                qq = np.arange(key // 16)[None, :, None]
                pp = np.arange(key % 16)[None, None, :]
                pos = indptr[off[kc[sel]][:, None, None] + qq] + start[sel][:, None, None] + pp
                rows = np.broadcast_to(off[kr[sel]][:, None, None] + pp, pos.shape)
                if diagonal:
                    ok = np.broadcast_to(pp <= qq, pos.shape)
                    indices[pos[ok]] = rows[ok]
                else:
                    indices[pos] = rows
        slot_of = np.full(len(cand_r), -1, dtype=np.int64)  # each candidate's pair
        slot_of[np.flatnonzero(keep)] = inv
        slots = self._node_block_slots(slot_of, indptr, start, nnz)
        self._indices = indices
        self._indptr = indptr
        self._slot = slots
        self._nnz = nnz
        return True

    def _node_block_slots(
        self, slot_of: np.ndarray, indptr: np.ndarray, start: np.ndarray, nnz: int
    ) -> np.ndarray:
        """The CSC slot of every entry :meth:`linear_system` emits (per block: aa, bb, ab),
        nnz for those not kept (a fixed node's, a diagonal block's lower part); ``slot_of``:
        each factor end's / pair's node-pair index (-1: not live), in
        :meth:`_node_block_pattern`'s candidate order."""
        off = self.offset
        slots = []
        k_all = 0
        n_ends = sum(len(blk.ia) for blk in self.blocks)
        for blk in self.blocks:
            k = len(blk.ia)
            da = self.D
            db = self.d if blk.kind == "point" else self.D
            u_a = slot_of[k_all : k_all + k]
            u_b = slot_of[n_ends + k_all : n_ends + k_all + k]
            u_ab = slot_of[2 * n_ends + k_all : 2 * n_ends + k_all + k]
            for u, w1, w2, node_r, node_c in (
                (u_a, da, da, blk.ia, blk.ia),
                (u_b, db, db, blk.ib, blk.ib),
                (u_ab, da, db, blk.ia, blk.ib),
            ):
                p = np.arange(w1)[None, :, None]
                qd = np.arange(w2)[None, None, :]
                swap = (off[node_r] > off[node_c])[:, None, None]
                # the kept entry (row, column) of H's upper triangle, local to its run
                pr = np.where(swap, qd, p)
                qc = np.where(swap, p, qd)
                cnode = np.where(swap[:, 0, 0], node_r, node_c)
                col = off[cnode][:, None, None] + qc
                valid = (u >= 0)[:, None, None] & (pr <= qc if node_r is node_c else True)
                us = np.maximum(u, 0)
                pos = indptr[np.minimum(col, self.size - 1)] + start[us][:, None, None] + pr
                slots.append(np.where(valid, pos, nnz).ravel())
            k_all += k
        return np.concatenate(slots)

    def _bias_columns(self, blk: RangeBiasBlock | OdometryGainBlock) -> list[np.ndarray]:
        """Columns (k, w) of each calibrated factor's three variables: pose a (D), b (a
        range-biased factor's point: d; an odometry factor's pose: D) and its parameters (a
        range bias: 1; odometry gains: 2)."""
        k = len(blk.ia)
        return [
            self.offset[blk.ia][:, None] + np.arange(self.D),
            self.offset[blk.ib][:, None] + np.arange(self.D if blk.b_pose else self.d),
            self.param_offset + np.asarray(blk.ic).reshape(k, -1),
        ]

    def _bias_pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, keep) of the Hessian entries the range-biased factors and the
        parameter priors emit, in :meth:`linear_system`'s order: per block the pairs
        (aa, bb, cc, ab, ac, bc), each (k, w1, w2) raveled, then one diagonal entry per
        parameter. Kept: the upper triangle of live columns (an ``ab`` entry below the
        diagonal is kept as its mirror; a diagonal block's lower part is dropped)."""
        live = self.dims > 0
        rows, cols, ok = [], [], []
        for blk in self.bias_blocks:
            cs = self._bias_columns(blk)
            lv = [live[blk.ia], live[blk.ib], np.ones(len(blk.ia), dtype=bool)]
            for i, j in _BIAS_PAIRS:
                shape = (len(blk.ia), cs[i].shape[1], cs[j].shape[1])
                r = np.broadcast_to(cs[i][:, :, None], shape)
                c = np.broadcast_to(cs[j][:, None, :], r.shape)
                keep = np.broadcast_to((lv[i] & lv[j])[:, None, None], r.shape)
                if i == j:
                    keep = keep & (r <= c)
                rows.append(np.minimum(r, c).ravel())
                cols.append(np.maximum(r, c).ravel())
                ok.append(keep.ravel().copy())
        pc = self.param_offset + np.arange(len(self.params), dtype=np.int64)
        rows.append(pc)
        cols.append(pc)
        ok.append(np.ones(len(pc), dtype=bool))
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(ok)

    def _prior_columns(self, pr: PriorBlock) -> np.ndarray:
        """Global column of each of the prior's columns (-1 where the node is fixed now)."""
        out = []
        for nd, w in zip(pr.nodes, pr.widths, strict=True):
            w = int(w)
            if self.dims[nd]:
                out.append(self.offset[nd] + np.arange(w))
            else:
                out.append(np.full(w, -1, dtype=np.int64))
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def _diag_lower_masks(self, blk: FactorBlock):
        da = self.D
        db = self.d if blk.kind == "point" else self.D
        k = len(blk.ia)
        low_a = np.broadcast_to(np.tril(np.ones((da, da), bool), -1), (k, da, da)).ravel()
        low_b = np.broadcast_to(np.tril(np.ones((db, db), bool), -1), (k, db, db)).ravel()
        return [low_a, low_b, np.zeros(k * da * db, bool)]

    def linear_system(self) -> tuple[sp.csc_matrix, np.ndarray, float]:
        """(upper triangle of H as CSC, gradient J^T y, cost) at the current means."""
        if self._slot is None:
            self._pattern()
        vals: list[np.ndarray] = []
        gidx: list[np.ndarray] = []
        gval: list[np.ndarray] = []
        cost = 0.0
        live = self.dims > 0
        for blk in self.blocks:
            y, A, B = blk.linearize(self.T, self.T[:, : self.d, self.d], self.point)
            cost += 0.5 * float(np.einsum("ki,ki->", y, y))
            At = np.swapaxes(A, 1, 2)
            Bt = np.swapaxes(B, 1, 2)
            vals += [(At @ A).ravel(), (Bt @ B).ravel(), (At @ B).ravel()]
            for J, nodes in ((At, blk.ia), (Bt, blk.ib)):
                m = live[nodes]
                gidx.append((self.offset[nodes[m]][:, None] + np.arange(J.shape[1])).ravel())
                gval.append(np.einsum("kij,kj->ki", J[m], y[m]).ravel())
        for pr in self.priors:
            y, J = pr.linearize(self.T)
            cost += 0.5 * float(y @ y)
            vals.append((J.T @ J).ravel())
            idx = self._prior_columns(pr)
            keep = idx >= 0
            gidx.append(idx[keep])
            gval.append((J.T @ y)[keep])
        cost += self._bias_system(vals, gidx, gval)
        n = self.size
        assert self._slot is not None
        if vals:
            data = np.bincount(self._slot, np.concatenate(vals), minlength=self._nnz + 1)
            grad = np.bincount(np.concatenate(gidx), np.concatenate(gval), minlength=n)
        else:
            data, grad = np.zeros(1), np.zeros(n)
        H = sp.csc_matrix((data[: self._nnz], self._indices, self._indptr), shape=(n, n))
        return H, grad, cost

    def _bias_system(self, vals: list, gidx: list, gval: list) -> float:
        """Append the Hessian values and gradient entries of the range-biased factors and the
        parameter priors (in :meth:`_bias_pattern`'s order); their cost."""
        cost = 0.0
        live = self.dims > 0
        P = self.T[:, : self.d, self.d]
        for blk in self.bias_blocks:
            y, A, B, C = blk.linearize(self.T, P, self.params, self.point)
            cost += 0.5 * float(np.einsum("ki,ki->", y, y))
            Js = (A, B, C)
            Jt = [np.swapaxes(J, 1, 2) for J in Js]
            for i, j in _BIAS_PAIRS:
                vals.append((Jt[i] @ Js[j]).ravel())
            cs = self._bias_columns(blk)
            lv = [live[blk.ia], live[blk.ib], np.ones(len(blk.ia), dtype=bool)]
            for J, c, m in zip(Jt, cs, lv, strict=True):
                gidx.append(c[m].ravel())
                gval.append(np.einsum("kij,kj->ki", J[m], y[m]).ravel())
        if len(self.params):
            mean, sigma = self.param_prior[:, 0], self.param_prior[:, 1]
            y = (self.params - mean) / sigma
            cost += 0.5 * float(y @ y)
            vals.append(1.0 / sigma**2)
            gidx.append(self.param_offset + np.arange(len(self.params), dtype=np.int64))
            gval.append(y / sigma)
        return cost

    def _factorize(self, H: sp.csc_matrix) -> qdldl.Solver | None:
        """LDL^T of the upper triangle H (AMD ordering; the symbolic analysis of the first
        factorization of a graph is reused by the next ones). ValueError on a zero pivot;
        the positive definiteness of the kept factorization is checked by
        :meth:`_factors`."""
        self._ldl = None
        if self.size == 0:
            return None
        try:
            if self._factor is not None and self._factor_pattern is self._indices:
                self._factor.update(H, upper=True)
                fac = self._factor
            else:
                fac = qdldl.Solver(H, upper=True)
        except (ValueError, RuntimeError):
            raise _singular() from None
        self._factor_pattern = self._indices
        return fac

    def _factors(self) -> _Factor:
        """The kept factorization's L, D and permutation (extracted once per factorization);
        ValueError if a pivot is not positive (H not positive definite)."""
        if self._ldl is None:
            if self._factor is None:
                self.factorize()
            if self._factor is None:
                raise _singular()  # an empty system has no factors
            L, dvec, perm = self._factor.factors()
            if not (np.all(dvec > 0) and np.all(np.isfinite(dvec))):
                raise _singular()
            self._ldl = _Factor(L, dvec, perm)
        return self._ldl

    def _solve_with(self, fac: qdldl.Solver, b: np.ndarray) -> np.ndarray:
        if b.ndim == 1:
            x = fac.solve(b)
        else:
            x = np.empty_like(b)
            for c in range(b.shape[1]):
                x[:, c] = fac.solve(np.ascontiguousarray(b[:, c]))
        if not np.isfinite(x).all():
            raise _singular()
        return x

    # ------------------------------------------------------------------ solving
    def _retract(self, step: np.ndarray) -> None:
        live = self.dims > 0
        pose = live & ~self.point
        if pose.any():
            idx = np.flatnonzero(pose)
            delta = step[self.offset[idx][:, None] + np.arange(self.D)]
            self.T[idx] = exp_retract(self.T[idx], delta)
        pts = live & self.point
        if pts.any():
            idx = np.flatnonzero(pts)
            self.T[idx, : self.d, self.d] += step[self.offset[idx][:, None] + np.arange(self.d)]
        if len(self.params):
            self.params = self.params + step[self.param_offset :]

    def solve(self, max_iterations: int = 100, tolerance: float = 1e-11) -> SolveReport:
        """Gauss-Newton until the means are within ``tolerance`` (m, rad, largest component)
        of the optimum, or ``max_iterations``; keeps a factorization for the covariances.
        ValueError if the information matrix is singular.

        Within tolerance: the last step is below it, or the iteration contracts (rate
        ``q < 0.5``, the larger of the last two ratios of successive steps) and the geometric
        bound on what is left after the last step, ``|s| q / (1 - q)``, is below it (which
        saves the last, smallest step where the contraction is fast).

        Once a step is below ``CHORD_BELOW`` (the iterate then changes H by that little), the
        next steps reuse the last factorization with the gradient at the current means (chord
        steps: the same fixed point, the gradient's zero; Gauss-Newton's own linear rate
        here, since H barely moves); a chord step that does not halve the previous one
        factorizes again. The factorization kept is then formed once more at the final
        means; without chord steps it is the last iteration's (at the point before the last
        step, below ``tolerance`` at convergence)."""
        self._columns.clear()
        self._pairs.clear()
        it, converged, cost = 0, False, 0.0
        last = math.inf  # the largest component of the previous step
        previous = math.inf  # the same, kept through a factorization
        ratio = math.inf  # the previous step's size over the one before it
        chord = False  # the last step reused an older factorization
        formed = 0
        while it < max_iterations:
            it += 1
            if last < self.CHORD_BELOW and self._factor is not None:
                grad, cost = self.gradient()
                fac = self._factor
                chord = True
            else:
                H, grad, cost = self.linear_system()
                fac = self._factorize(H)
                self._factor = fac
                self.T_linearized = self.T.copy()
                self.params_linearized = self.params.copy()
                chord = False
                formed += 1
            if self.size == 0:
                converged = True
                break
            step = -self._solve_with(fac, grad)
            self._retract(step)
            size = float(np.max(np.abs(step)))
            rate = max(size / previous, ratio)  # (inf until two ratios are known)
            if size < tolerance or (rate < 0.5 and size * rate < tolerance * (1.0 - rate)):
                converged = True
                break
            ratio = size / previous if previous < math.inf else math.inf
            # a chord step that does not halve the previous one: factorize again
            last = math.inf if chord and size > 0.5 * last else size
            previous = size
        if chord:
            self.factorize()  # at the final means
            formed += 1
        if self.size:
            self._factors()  # positive definite, else ValueError
        return SolveReport(it, converged, cost, formed)

    def gradient(self) -> tuple[np.ndarray, float]:
        """(gradient ``J^T y`` (size,), cost ``0.5 |y|^2``) at the current means, without the
        information matrix (:meth:`linear_system`'s gradient and cost)."""
        gidx: list[np.ndarray] = []
        gval: list[np.ndarray] = []
        cost = 0.0
        live = self.dims > 0
        for blk in self.blocks:
            y, ga, gb = blk.gradient_terms(self.T, self.T[:, : self.d, self.d], self.point)
            cost += 0.5 * float(np.einsum("ki,ki->", y, y))
            for g, nodes in ((ga, blk.ia), (gb, blk.ib)):
                m = live[nodes]
                gidx.append((self.offset[nodes[m]][:, None] + np.arange(g.shape[1])).ravel())
                gval.append(g[m].ravel())
        for pr in self.priors:
            y, J = pr.linearize(self.T)
            cost += 0.5 * float(y @ y)
            idx = self._prior_columns(pr)
            keep = idx >= 0
            gidx.append(idx[keep])
            gval.append((J.T @ y)[keep])
        cost += self._bias_system([], gidx, gval)
        if gidx:
            grad = np.bincount(np.concatenate(gidx), np.concatenate(gval), minlength=self.size)
        else:
            grad = np.zeros(self.size)
        return grad, cost

    def cost(self) -> float:
        """``0.5 sum |W r|^2`` over all factors at the current means."""
        total = sum(0.5 * float(np.einsum("ki,ki->", y, y)) for y, _a, _b in self._linearized())
        return float(total + self._bias_system([], [], []))

    def _linearized(self):
        for blk in self.blocks:
            yield blk.linearize(self.T, self.T[:, : self.d, self.d], self.point)

    def factorize(self) -> None:
        """Factorize ``H`` at the current means (no step): the covariances are then those of
        the linearization at this point (GTSAM's ``Marginals`` of these values)."""
        self._columns.clear()
        self._pairs.clear()
        H, _grad, _cost = self.linear_system()
        self._factor = self._factorize(H)
        self.T_linearized = self.T.copy()
        self.params_linearized = self.params.copy()

    def gauss_newton_step(self) -> np.ndarray:
        """Factorize ``H`` at the current means and return the Gauss-Newton step
        ``-H^-1 g`` (size,) without taking it: the kept factorization is that of these means.
        ValueError if H is not positive definite."""
        self._columns.clear()
        self._pairs.clear()
        H, grad, _cost = self.linear_system()
        self._factor = self._factorize(H)
        self.T_linearized = self.T.copy()
        self.params_linearized = self.params.copy()
        if self.size == 0:
            return np.zeros(0)
        self._factors()  # positive definite, else ValueError
        return -self._solve_with(self._factor, grad)

    def solve_information(self, B: np.ndarray) -> np.ndarray:
        """``H^-1 B`` (size, k) with the kept factorization (one forward and one backward
        sparse triangular solve per column: O(nnz(L)) each); ValueError if H is singular."""
        B = np.asarray(B, dtype=np.float64).reshape(self.size, -1)
        if self.size == 0:
            return np.zeros_like(B)
        if self._factor is not None:
            return self._solve_with(self._factor, B)
        return self._factors().solve(B)  # a copy: no solver object, its factors only

    # ------------------------------------------------------------------ covariances
    def _node_solution(self, nd: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R, Y)`` of a node, cached until the next factorization: ``Y = (I + L)^-1 P^T E``
        for the node's columns E, nonzero only on the rows R (the node's elimination-tree
        ancestors), so that ``H^-1[i, j] = Y_i^T D^-1 Y_j`` over the common rows."""
        got: tuple[np.ndarray, np.ndarray] | None = self._columns.get(nd)
        if got is None:
            if nd < 0:  # parameter -1 - nd (see parameter_covariance)
                cols = np.array([self.param_offset - 1 - nd], dtype=np.int64)
            else:
                cols = self.offset[nd] + np.arange(int(self.dims[nd]))
            got = self._columns[nd] = self._factors().forward_unit(cols)
        return got

    def solve_nodes(self, nodes: list[int]) -> None:
        """Cache the ``(R, Y)`` of the nodes not cached yet: one restricted solve per node, so
        that a node's numbers, bit for bit, do not depend on the nodes asked with it nor on
        what was cached before (a store and its reloaded copy answer alike)."""
        for nd in dict.fromkeys(nodes):
            if self.dims[nd]:
                self._node_solution(nd)

    def node_solution(self, nd: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R, Y)`` of a node (see :meth:`covariance_block`): ``Y = (I + L)^-1 P^T E`` for
        its columns E, on the rows R (sorted, eliminated order) where it can be nonzero;
        cached until the next factorization."""
        return self._node_solution(nd)

    def back_substitute(self, f: np.ndarray) -> np.ndarray:
        """``H^-1 b`` (size,) from its forward half ``f = D^-1 (I + L)^-1 P^T b``
        (eliminated order; see :meth:`node_solution`)."""
        return self._factors().backward(f)

    def pivots_inverse(self) -> np.ndarray:
        """``D^-1`` of the kept factorization (eliminated order)."""
        return self._factors().dinv

    def covariance_block(self, a: int, b: int) -> np.ndarray:
        """``H^-1`` between the dims of nodes a and b, (dims(a), dims(b)); empty for the
        anchor. (A negative index -1 - p stands for parameter p, one dim.) Cached until the
        next factorization (read-only)."""
        if a > b:
            return self.covariance_block(b, a).T
        got = self._pairs.get((a, b))
        if got is not None:
            return got
        wa = 1 if a < 0 else int(self.dims[a])
        wb = 1 if b < 0 else int(self.dims[b])
        if not (wa and wb):
            return np.zeros((wa, wb))
        Ra, Ya = self._node_solution(a)
        Rb, Yb = self._node_solution(b)
        dinv = self._factors().dinv
        if a == b:
            out = (Ya.T * dinv[Ra]) @ Ya
        else:
            ia, ib = self._factors().common(Ra, Rb)
            out = (Ya[ia].T * dinv[Ra[ia]]) @ Yb[ib]
        out.flags.writeable = False
        self._pairs[(a, b)] = out
        return out

    def parameter_covariance(
        self, nodes: list[int], params: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(cross, P)``: the covariance of the nodes' perturbations (stacked as
        :meth:`joint_covariance`) with the parameters ``params`` (indices into ``params``),
        ``(sum of widths, len(params))``, and the parameters' joint covariance
        ``(len(params), len(params))``. Cost: one restricted solve per node and
        parameter not cached, a product per pair."""
        keys = [-1 - int(p) for p in params]
        full = [self.d if self.point[nd] else self.D for nd in nodes]
        starts = np.concatenate([[0], np.cumsum(full)]).astype(int)
        cross = np.zeros((int(starts[-1]), len(keys)))
        for i, nd in enumerate(nodes):
            for j, kp in enumerate(keys):
                B = self.covariance_block(int(nd), kp)
                cross[starts[i] : starts[i] + B.shape[0], j] = B[:, 0]
        P = np.array([[self.covariance_block(a, b)[0, 0] for b in keys] for a in keys])
        return cross, 0.5 * (P + P.T)

    def joint_covariance(self, nodes: list[int]) -> np.ndarray:
        """Joint covariance of the nodes' perturbations, stacked in the order given (each
        node D dims, a point d, the anchor D zeros), correlations included. Per node not
        cached: one triangular solve restricted to its elimination-tree ancestors (a product
        per segment of the path, about the entries of L in those columns); per pair of
        nodes: a product over their common ancestors."""
        nodes = [int(nd) for nd in nodes]
        self.solve_nodes(nodes)
        full = [self.d if self.point[nd] else self.D for nd in nodes]
        starts = np.concatenate([[0], np.cumsum(full)]).astype(int)
        out = np.zeros((starts[-1], starts[-1]))
        for i, ni in enumerate(nodes):
            for j in range(i, len(nodes)):
                B = self.covariance_block(ni, nodes[j])
                si, sj = starts[i], starts[j]
                out[si : si + B.shape[0], sj : sj + B.shape[1]] = B
                out[sj : sj + B.shape[1], si : si + B.shape[0]] = B.T
        out += out.T
        out *= 0.5
        return out


#: The variable pairs of a range-biased factor's Hessian blocks (0: pose a, 1: point b,
#: 2: parameter), in assembly order.
_BIAS_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


class _Factor:
    """``H = P (I + L) D (I + L)^T P^T`` (QDLDL's factors: ``L`` strictly lower CSC, ``P``
    with ``P[perm[k], k] = 1``), with its elimination tree for restricted solves.

    A restricted solve (:meth:`forward_unit`) walks the tree by chains, the runs of columns
    ``k, k + 1, ...`` with ``parent[k] == k + 1`` (a node's columns, most of the dense top of
    the factor): a path is a few column ranges. Each chain is cut into segments (fundamental
    supernodes of at most ``SEGMENT_WIDTH`` columns, merged while their dense blocks hold at
    most ``SEGMENT_FILL`` times the entries of ``I + L`` in their columns); a segment's block
    ``[T^-1; B T^-1]`` (``T`` its unit lower triangle, ``B`` its rows below, over the rows its
    columns reach) is formed the first time a solve reaches it and kept with the
    factorization, so that a path's solve is one matrix product per segment."""

    #: the largest ratio of a segment's dense block to the entries of ``I + L`` in its columns
    SEGMENT_FILL = 2.0
    #: the most columns of a segment (the cost of forming its block grows as its cube)
    SEGMENT_WIDTH = 128

    def __init__(self, L: sp.csc_matrix, d: np.ndarray, perm: np.ndarray) -> None:
        L = sp.csc_matrix(L)
        L.sort_indices()
        n = L.shape[0]
        self.dinv = 1.0 / np.asarray(d, dtype=np.float64)
        self.pinv = np.empty(n, dtype=np.int64)
        self.pinv[np.asarray(perm, dtype=np.int64)] = np.arange(n)
        self.indptr = L.indptr.astype(np.int64)
        self.indices = L.indices.astype(np.int64)
        self.data = L.data
        counts = np.diff(self.indptr)
        self._counts = counts
        head = self.indices[np.minimum(self.indptr[:-1], max(L.nnz - 1, 0))] if L.nnz else 0
        # the elimination tree: the parent of column j is its first subdiagonal row
        parent = np.where(counts > 0, head, -1).astype(np.int64)
        # its chains: column ranges [start, end) linked by parent[k] == k + 1
        last = np.ones(n, dtype=bool)
        last[:-1] = parent[:-1] != np.arange(1, n)
        ends = np.flatnonzero(last) + 1
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64) if n else ends
        self._chain = np.repeat(np.arange(len(ends)), ends - starts).tolist()
        self._chain_start = starts.tolist()
        self._chain_end = ends.tolist()
        self._chain_up = parent[ends - 1].tolist()  # the parent of a chain's last column
        self._bounds: dict[int, list[int]] = {}  # chain -> its segments' bounds
        self._blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # segment start -> block
        self._pos = np.full(n, -1, dtype=np.int64)
        self._unit: sp.csr_matrix | None = None
        self._unit_t: sp.csr_matrix | None = None

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``H^-1 B`` for B (n, k), by triangular solves with ``I + L``."""
        if self._unit is None:
            n = len(self.dinv)
            self._unit = sp.csr_matrix(
                sp.csc_matrix((self.data, self.indices, self.indptr), shape=(n, n))
                + sp.identity(n, format="csc")
            )
        A = self._unit
        Y = spla.spsolve_triangular(A, B[self.pinv.argsort()], lower=True, unit_diagonal=True)
        Y = np.asarray(Y).reshape(B.shape) * self.dinv[:, None]
        X = spla.spsolve_triangular(A.T.tocsr(), Y, lower=False, unit_diagonal=True)
        out = np.empty_like(B)
        out[self.pinv.argsort()] = np.asarray(X).reshape(B.shape)
        return out

    def backward(self, f: np.ndarray) -> np.ndarray:
        """``P (I + L)^-T f`` for f (n,) in eliminated order: the second half of a solve,
        ``H^-1 b`` for ``f = D^-1 (I + L)^-1 P^T b`` (one sparse triangular solve)."""
        if self._unit_t is None:
            n = len(self.dinv)
            L = sp.csc_matrix((self.data, self.indices, self.indptr), shape=(n, n))
            self._unit_t = sp.csr_matrix((L + sp.identity(n, format="csc")).T)
        X = spla.spsolve_triangular(self._unit_t, f, lower=False, unit_diagonal=True)
        out = np.empty_like(f)
        out[self.pinv.argsort()] = np.asarray(X).reshape(f.shape)
        return out

    def common(self, Ra: np.ndarray, Rb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions in Ra and in Rb (sorted row sets) of their common rows, ascending:
        O(|Ra| + |Rb|) with a scratch index over the rows."""
        pos = self._pos
        pos[Ra] = np.arange(len(Ra))
        at = pos[Rb]
        pos[Ra] = -1
        keep = at >= 0
        return at[keep], np.flatnonzero(keep)

    def _entries(self, starts: list[int]) -> dict[int, int]:
        """The union of the elimination-tree paths from ``starts`` to the root, as the lowest
        column at which it enters each chain (the path holds that column to the chain's end):
        O(chains on the paths)."""
        chain, up = self._chain, self._chain_up
        entry: dict[int, int] = {}
        for k in starts:
            while k >= 0:
                c = chain[k]
                got = entry.get(c)
                if got is not None:  # the rest of the path is there already
                    if k < got:
                        entry[c] = k
                    break
                entry[c] = k
                k = up[c]
        return entry

    def _rows(self, entry: dict[int, int]) -> tuple[list[int], np.ndarray]:
        """(chains in ascending order, the sorted rows R of the paths ``entry`` describes)."""
        order = sorted(entry)
        end = self._chain_end
        if not order:
            return order, np.zeros(0, dtype=np.int64)
        R = np.concatenate([np.arange(entry[c], end[c], dtype=np.int64) for c in order])
        return order, R

    def _segment_bounds(self, c: int) -> list[int]:
        """Bounds ``[s0, s1, ..., end]`` of chain c's segments (formed once): its fundamental
        supernodes (column j + 1 holds j's rows below j + 1), cut to at most
        ``SEGMENT_WIDTH`` columns, merged bottom up while the merged block stays within
        ``SEGMENT_WIDTH`` columns and ``SEGMENT_FILL`` times the entries."""
        got = self._bounds.get(c)
        if got is None:
            s, e = self._chain_start[c], self._chain_end[c]
            cnt, ip, wmax = self._counts, self.indptr, self.SEGMENT_WIDTH
            cuts = s + 1 + np.flatnonzero(cnt[s : e - 1] != cnt[s + 1 : e] + 1)
            edges = np.concatenate([[s], cuts, [e]])
            pieces = -(-np.diff(edges) // wmax)  # a supernode wider than wmax: in pieces
            firsts = (
                np.repeat(edges[:-1], pieces)
                + (np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)) * wmax
            ).tolist()
            got = [s]
            for b0, b in zip(firsts[1:], [*firsts[1:], e][1:], strict=True):
                width = b - got[-1]
                dense = width * (width + 1) // 2 + width * int(cnt[b - 1])
                if width > wmax or dense > self.SEGMENT_FILL * (int(ip[b] - ip[got[-1]]) + width):
                    got.append(b0)  # merging [b0, b) into the segment would exceed a bound
            got.append(e)
            self._bounds[c] = got
        return got

    def _block(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """``(G, below)`` of the segment of columns [a, b): ``G = [T^-1; B T^-1]``
        (b - a + len(below), b - a), ``T`` the segment's rows and columns of ``I + L``, ``B``
        its rows ``below`` (sorted, all past b: ancestors of the segment); kept. One
        triangular solve ``G T = [I; B]``."""
        got = self._blocks.get(a)
        if got is None:
            width = b - a
            lo, last, hi = int(self.indptr[a]), int(self.indptr[b - 1]), int(self.indptr[b])
            rows = self.indices[lo:hi]
            # the rows below a segment are those of its last column (each column's rows
            # below its parent are the parent's); any other rows: their union
            below = self.indices[last:hi]
            every = np.concatenate([np.arange(a, b), below])
            at = np.searchsorted(every, rows)
            if not np.array_equal(every[np.minimum(at, len(every) - 1)], rows):
                below = np.unique(rows[rows >= b])
                every = np.concatenate([np.arange(a, b), below])
                at = np.searchsorted(every, rows)
            # [T; I; B] (T's unit diagonal implied)
            at += width * (at >= width)
            M = np.zeros((2 * width + len(below), width))
            M.ravel()[at * width + np.repeat(np.arange(width), self._counts[a:b])] = self.data[
                lo:hi
            ]
            diag = np.arange(width)
            M[width + diag, diag] = 1.0
            G = blas.dtrsm(1.0, M[:width], M[width:], side=1, lower=1, diag=1)
            got = self._blocks[a] = (G, below)
        return got

    def forward_unit(self, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(R, Y)``: ``(I + L) y = P^T e_c`` solved for each original column c, on the
        rows R (sorted) where the solutions can be nonzero; Y is (|R|, len(cols)). Cost: per
        segment on the paths one product with its block (formed on first use)."""
        ks = self.pinv[cols]
        entry = self._entries(ks.tolist())
        order, R = self._rows(entry)
        m, k = len(R), len(cols)
        pos = self._pos
        pos[R] = np.arange(m)
        Y = np.zeros((m, k))
        Y[pos[ks], np.arange(k)] = 1.0
        for c in order:
            p = entry[c]
            shift = int(pos[p]) - p  # the chain's rows from p on are R's from p + shift on
            bounds = self._segment_bounds(c)
            i = bisect.bisect_right(bounds, p) - 1
            for a, b in zip(bounds[i:-1], bounds[i + 1 :], strict=True):
                G, below = self._block(a, b)
                q = max(p - a, 0)
                lo, hi = a + q + shift, b + shift
                out = G[q:, q:] @ Y[lo:hi]
                Y[lo:hi] = out[: hi - lo]
                if len(below):
                    Y[pos[below]] -= out[hi - lo :]
        pos[R] = -1
        return R, Y
