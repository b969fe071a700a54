"""The state of one connected component of the dense store: frames, mean poses, the joint
covariance and the batch history.

Conventions as ``pose_graph``: mean poses ``T`` relative to the anchor (the gauge, zero
covariance), one dense covariance ``P`` over the stacked right perturbations (D dims per
frame; the rotation dims of a position-only frame are frozen at zero).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orasis_uncertainty.mapping.dense_linalg import subtract_low_rank, thin_product
from orasis_uncertainty.mapping.group import Group

__all__ = ["LOW_RANK_COLUMNS", "StochasticMap"]

#: Columns of filter updates (3 per SE(2) observation) held as a low-rank correction of the
#: covariance before it is rewritten (see :attr:`StochasticMap.P`): one rank-24 pass over the
#: 456 x 456 matrix of 100 beacons for 8 observations instead of 8 rank-3 passes (each pass
#: reads and writes the whole matrix: the filter update's main cost at message rate, when
#: the matrix is no longer in cache).
LOW_RANK_COLUMNS = 24


def _slack(frames: int) -> int:
    """Spare frames of covariance room beyond ``frames`` (about 6 %, at least 4)."""
    return max(4, frames // 16)


class StochasticMap:
    """The joint Gaussian (stochastic map) over one connected group of frames: its state and
    the operations that rewrite it exactly (append, remove, re-anchor, move a frame).

    ``pose_graph.Component`` adds the measurement updates (``component_filter``) and the
    batch solve (``component_solver``)."""

    def __init__(self, g: Group, capacity: int = 8) -> None:
        self.g = g
        D, n = g.dof, g.n
        self.nodes: list[int] = []  # slot -> node id
        self.slot: dict[int, int] = {}  # node id -> slot
        self.point = np.zeros(capacity, dtype=bool)  # slot -> position-only frame
        self.T = np.zeros((capacity, n, n))
        self.P = np.zeros((capacity * D, capacity * D))
        # pending filter updates: P = _P - _lr_U[:, :c] _lr_V[:, :c]^T, c = _lr_cols
        self._lr_U = np.zeros((0, 0))
        self._lr_V = np.zeros((0, 0))
        self._lr_m = 0  # the active dimension they apply to
        self.anchor = 0  # slot of the gauge frame (zero covariance)
        # batch history: factors since the last marginalization, and the marginal prior
        # it left: "none" (factors are the whole history), "map" (the current map is the
        # prior, no factors since), "snapshot" (prior_* hold the map as it was then)
        self.prior_mode = "none"
        self.prior_nodes: list[int] = []
        self.prior_T: np.ndarray | None = None
        self.prior_P: np.ndarray | None = None
        self.factors: list[int] = []
        self.history_gen = 0  # +1 whenever ``factors`` restarts (snapshot_prior, collapse)
        self.dirty = False  # factors merged by EKF since the last batch solve
        self.updates_since_normalize = 0
        #: A deferred batch solve (``component_deferred.PendingSolve``) or None; while one
        #: is pending, the replayable operations are recorded for it.
        self.pending: Any = None

    # -- deferred solves ------------------------------------------------------------------
    def settle(self) -> None:
        """Join a pending deferred solve (``component_deferred``): afterwards the state is
        the solved one with every operation since replayed on it. No-op without one. Every
        operation that cannot be replayed calls it first."""
        pending = self.pending
        if pending is not None:
            self.pending = None
            pending.join(self)

    def _record(self, op: tuple) -> None:
        if self.pending is not None:
            self.pending.record(op)

    # -- the covariance and its pending low-rank updates ---------------------------------
    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the covariance, named as in the docs)
        """The joint covariance buffer (the active block is ``[:m, :m]``, m = size * dof),
        with the pending filter updates applied first (:meth:`_subtract_pending`). Every
        read or in-place write goes through here, so none sees the stored matrix without
        them; setting it drops them (the new matrix is the whole state)."""
        if self._lr_cols:
            self._apply_pending()
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:  # noqa: N802
        self._P = value
        self._lr_cols = 0

    def _apply_pending(self) -> None:
        """Rewrite the stored matrix with the pending updates (one rank-c product), O(m^2 c)."""
        c, m = self._lr_cols, self._lr_m
        self._lr_cols = 0
        subtract_low_rank(self._P, m, self._lr_U[:m, :c], self._lr_V[:m, :c])

    def _cov_rows(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` of the active covariance (m columns), pending updates included,
        without rewriting the matrix: O(m (len(idx) + c)). The rows of the symmetric
        matrix are its columns; rows are read contiguously."""
        m = self.size * self.g.dof
        rows = self._P[idx, :m]
        c = self._lr_cols
        if c:
            if self._lr_m != m:
                self._apply_pending()
                return self._P[idx, :m]
            # (P0 - U V^T)[idx, :] with the product's exact transpose (V U^T)[idx, :] = the
            # rows of the rewritten matrix's columns, as the update writes them
            rows -= self._lr_V[idx, :c] @ self._lr_U[:m, :c].T
        return rows

    def _cov_block(self, idx: np.ndarray) -> np.ndarray:
        """The block ``P[idx][:, idx]`` of the active covariance, pending updates included,
        without rewriting the matrix: O(len(idx)^2 c)."""
        c = self._lr_cols
        if c and self._lr_m != self.size * self.g.dof:
            self._apply_pending()
            c = 0
        block = self._P[idx][:, idx]
        if c:
            block -= self._lr_V[idx, :c] @ self._lr_U[idx, :c].T
        return block

    def _subtract_pending(self, m: int, X: np.ndarray, Y: np.ndarray) -> None:
        """``P[:m, :m] -= X Y^T`` (X, Y of shape (m, k)), held as a pending low-rank update
        while there is room for its k columns in :data:`LOW_RANK_COLUMNS` (then applied
        together with the earlier ones by the next read of :attr:`P`); at once otherwise."""
        k = X.shape[1]
        c = self._lr_cols
        if c and (self._lr_m != m or c + k > LOW_RANK_COLUMNS):
            self._apply_pending()
            c = 0
        if k > LOW_RANK_COLUMNS:
            subtract_low_rank(self._P, m, X, Y)
            return
        if self._lr_U.shape[0] < m:
            rows = self._P.shape[0]
            self._lr_U = np.zeros((rows, LOW_RANK_COLUMNS), order="F")
            self._lr_V = np.zeros((rows, LOW_RANK_COLUMNS), order="F")
        self._lr_U[:m, c : c + k] = X
        self._lr_V[:m, c : c + k] = Y
        self._lr_cols = c + k
        self._lr_m = m

    # -- bookkeeping --------------------------------------------------------------------
    @property
    def size(self) -> int:
        return len(self.nodes)

    def active_cov(self) -> np.ndarray:
        m = self.size * self.g.dof
        return self.P[:m, :m]

    def dims(self, s: int) -> slice:
        D = self.g.dof
        return slice(s * D, (s + 1) * D)

    def frozen_mask(self) -> np.ndarray:
        """Boolean mask over the active dims: True for the rotation dims of point frames."""
        D, d = self.g.dof, self.g.dim
        mask = np.zeros((self.size, D), dtype=bool)
        mask[:, d:] = self.point[: self.size, None]
        return mask.reshape(-1)

    def _grow(self, need: int) -> None:
        """Room for ``need`` frames. The pose arrays double; the covariance grows by a small
        margin (``_slack``): it is rewritten in place by every update, which is as fast on a
        view with a few spare rows as on a compact array, while doubling it cost an
        allocation and a copy of 4 times the map at every new frame after ``_compact``
        (6 ms at 150 frames). Building a store stays O(n^2)."""
        D = self.g.dof
        cap = self.T.shape[0]
        if need > cap:
            cap = max(need, 2 * cap)
            T = np.zeros((cap, *self.T.shape[1:]))
            T[: self.T.shape[0]] = self.T
            point = np.zeros(cap, dtype=bool)
            point[: self.point.shape[0]] = self.point
            self.T, self.point = T, point
        if need * D > self.P.shape[0]:  # (also after _compact left no spare room)
            dim = (need + _slack(need)) * D
            P = np.zeros((dim, dim))
            m = self.size * D
            P[:m, :m] = self.P[:m, :m]
            self.P = P

    def _compact(self) -> None:
        """Make the covariance one contiguous array close to the active block, when it has
        much more room than that: the filter update's in-place rank-k update of a view with
        many spare rows is several times slower (156 x 156 in 312 x 312: 24 vs 4.7 us), with
        the few of ``_grow``'s margin about as fast (456 in 480: 0.40 vs 0.37 ms). O(m^2)
        when it copies."""
        m = self.size * self.g.dof
        if self._P.shape[0] > m + _slack(self.size) * self.g.dof:
            self.P = np.ascontiguousarray(self.P[:m, :m])

    def augment(
        self, node: int, sk: int, G: np.ndarray, N: np.ndarray, Trel: np.ndarray, point: bool
    ) -> int:
        """Append a frame whose perturbation is ``G delta_sk + noise(N)`` and whose mean is
        ``T_sk @ Trel`` (a frame seen for the first time, from the known slot ``sk``), O(n).
        Returns the slot."""
        P = self.active_cov()
        dk = self.dims(sk)
        cross = G @ P[dk, :]
        block = G @ P[dk, dk] @ G.T + N
        s = self.add_slot(node, self.T[sk] @ Trel, point, cross, block)
        self._record(("augment", node, sk, G, N, Trel, point))
        return s

    def add_slot(self, node: int, T: np.ndarray, point: bool, cross: np.ndarray, block: np.ndarray):
        """Append a frame with mean T, covariance ``block`` (D, D) and ``cross`` (D, m) to
        the existing active dims. Returns the slot."""
        s = self.size
        self._grow(s + 1)
        D = self.g.dof
        m = s * D
        self.T[s] = T
        self.point[s] = point
        self.P[m : m + D, :m] = cross
        self.P[:m, m : m + D] = cross.T
        self.P[m : m + D, m : m + D] = 0.5 * (block + block.T)
        self.nodes.append(node)
        self.slot[node] = s
        return s

    def remove_slot(self, s: int) -> None:
        """Drop a frame (marginalization of a Gaussian: delete its rows and columns).

        The last slot moves into the hole. The anchor must not be removed (re-anchor first).
        """
        self.settle()
        if s == self.anchor:
            raise RuntimeError("remove_slot: re-anchor before removing the anchor")
        last = self.size - 1
        D = self.g.dof
        node = self.nodes[s]
        if s != last:
            ds, dl = self.dims(s), self.dims(last)
            m = self.size * D
            self.P[ds, :m] = self.P[dl, :m]
            self.P[:m, ds] = self.P[:m, dl]
            self.P[ds, ds] = self.P[dl, dl]
            self.T[s] = self.T[last]
            self.point[s] = self.point[last]
            moved = self.nodes[last]
            self.nodes[s] = moved
            self.slot[moved] = s
            if self.anchor == last:
                self.anchor = s
        dl = self.dims(last)
        self.P[dl, :] = 0.0
        self.P[:, dl] = 0.0
        self.point[last] = False
        self.nodes.pop()
        del self.slot[node]

    def _zero_frozen(self) -> None:
        mask = self.frozen_mask()
        if mask.any():
            m = mask.size
            self.P[:m, :m][mask, :] = 0.0
            self.P[:m, :m][:, mask] = 0.0

    def reanchor(self, k: int) -> None:
        """Make slot k the gauge frame: T_i <- T_k^-1 T_i, delta_i <- delta_i - A_i delta_k
        with A_i = Ad((T_k^-1 T_i)^-1). O(n^2)."""
        self.settle()
        g = self.g
        n, D = self.size, g.dof
        Tk_inv = g.inv(self.T[k])
        Tn = Tk_inv @ self.T[:n]
        A = g.adjoint(g.inv(Tn)).reshape(n * D, D)  # stacked (n D, D)
        P = self.active_cov()
        dk = self.dims(k)
        Pk = P[dk, :].copy()  # (D, nD)
        Pkk = P[dk, dk].copy()
        AP = thin_product(A, Pk)  # (nD, nD)
        P -= AP
        P -= AP.T
        P += thin_product(A @ Pkk, A.T)
        self.T[:n] = Tn
        self.T[k] = np.eye(g.n)
        self.anchor = k
        self._zero_frozen()
        P[dk, :] = 0.0
        P[:, dk] = 0.0
        self._symmetrize()

    def _symmetrize(self) -> None:
        P = self.active_cov()
        P += P.T
        P *= 0.5

    # -- queries ------------------------------------------------------------------------
    def relative(self, sa: int, sb: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean T_a^-1 T_b and covariance J [S_aa S_ab; S_ba S_bb] J^T, J = [-Ad(T_ab^-1), I]."""
        g = self.g
        Tab = g.inv1(self.T[sa]) @ self.T[sb]
        A = g.adjoint1(g.inv1(Tab))
        da, db = self.dims(sa), self.dims(sb)
        P = self.P
        APab = A @ P[da, db]
        C = A @ P[da, da] @ A.T - APab - APab.T + P[db, db]
        return Tab, 0.5 * (C + C.T)

    def advance(self, s: int, M: np.ndarray, Q: np.ndarray) -> None:
        """Frame at slot s moves by M (right-perturbed covariance Q); the old pose is
        marginalized: delta_s <- Ad(M^-1) delta_s + xi. O(n); if s is the anchor, the gauge
        first moves to another oriented frame, O(n^2) once."""
        g = self.g
        ds = self.dims(s)
        if s == self.anchor:
            self.settle()
            # hand the gauge to a frame that stays (O(n^2) once; later advances are O(n))
            others = [i for i in range(self.size) if i != s and not self.point[i]]
            if others:
                self.reanchor(others[0])
        if s == self.anchor:  # nothing else has an orientation: the gauge moves each time
            self.T[s] = M.copy()
            self.P[ds, ds] = Q
            self.reanchor(s)
            return
        A = g.adjoint(g.inv(M))
        m = self.size * g.dof
        row = thin_product(A, self.P[ds, :m])
        self.P[ds, :m] = row
        self.P[:m, ds] = row.T
        blk = row[:, ds] @ A.T + Q
        self.P[ds, ds] = 0.5 * (blk + blk.T)
        self.T[s] = g.normalize(self.T[s] @ M)
        self._record(("advance", s, M, Q))

    # -- batch history ------------------------------------------------------------------
    def snapshot_prior(self) -> None:
        """Freeze the current map as the marginal prior of later batch solves."""
        self.settle()
        n, D = self.size, self.g.dof
        if self.unknown_blocks:
            raise RuntimeError("snapshot_prior: the map has unknown covariance blocks")
        self.prior_mode = "snapshot"
        self.prior_nodes = list(self.nodes)
        self.prior_T = self.T[:n].copy()
        self.prior_P = self.P[: n * D, : n * D].copy()
        self.factors = []
        self.history_gen += 1

    def collapse(self) -> None:
        """Forget the batch history: the current map becomes the prior (after a
        marginalization or a change of gauge, the old factors no longer apply)."""
        self.settle()
        self.prior_mode = "map"
        self.prior_nodes = []
        self.prior_T = None
        self.prior_P = None
        self.factors = []
        self.history_gen += 1
        self.dirty = False

    @property
    def unknown_blocks(self) -> bool:
        """True if some covariance blocks are unknown (NaN: see ``batch_solve(hidden=)``).
        The unknown blocks are hidden x hidden, diagonal blocks included, so the diagonal
        tells (O(n))."""
        m = self.size * self.g.dof
        return bool(np.isnan(np.diagonal(self.P)[:m]).any())
