"""The batch solve of a dense component: Gauss-Newton on the manifold over its factors and
marginal prior, the covariance ``H^-1`` at the optimum, and the sliding-window
marginalization (a Schur complement at the optimum). Dense, O(n^3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orasis_uncertainty.mapping.component import StochasticMap
from orasis_uncertainty.mapping.dense_linalg import spd_inverse, spd_solve
from orasis_uncertainty.mapping.graph_factors import Factor, residuals, whiten_stacked

__all__ = ["BatchSolver", "SolveReport"]

#: of the information matrix) up to this many entries, by np.add.at above.
_BINCOUNT_MAX = 1_000_000


def _visible_columns(free_idx: np.ndarray, hidden: list[int], D: int) -> np.ndarray:
    """Positions in ``free_idx`` of the dims that do not belong to the ``hidden`` slots."""
    hid = np.zeros(int(free_idx.max(initial=-1)) + 1 if free_idx.size else 0, dtype=bool)
    for s in hidden:
        hid[s * D : (s + 1) * D] = True
    return np.flatnonzero(~hid[free_idx])


def _is_run(idx: np.ndarray) -> bool:
    """Whether the sorted distinct indices ``idx`` are one run a, a + 1, ..., b (not empty)."""
    return bool(idx.size) and int(idx[-1]) - int(idx[0]) + 1 == idx.size


def _free_block(H: np.ndarray, free_idx: np.ndarray) -> np.ndarray:
    """``H[free_idx][:, free_idx]``: a view when the free dims are one run (the usual case:
    the anchor first, no position-only frame), else a copy."""
    if _is_run(free_idx):
        a, b = int(free_idx[0]), int(free_idx[-1]) + 1
        return H[a:b, a:b]
    return H[np.ix_(free_idx, free_idx)]


@dataclass
class SolveReport:
    iterations: int
    cost: float
    converged: bool
    max_step: float


def _prior_is_leading(prior) -> bool:
    """Whether the prior (``Component._prior_setup``) covers slots 0 .. p-1 in order, so its
    Hessian block is the leading one (assembled without an index scatter)."""
    return prior is not None and np.array_equal(prior[0], np.arange(len(prior[0])))


class BatchSolver(StochasticMap):
    """The batch solve of ``pose_graph.Component`` (see the module docstring)."""

    def batch_solve(
        self,
        factors: list[Factor],
        max_iter: int = 100,
        tol: float = 1e-11,
        capped: bool = False,
        hidden: list[int] | None = None,
        gil_free: bool = False,
    ) -> SolveReport:
        """Gauss-Newton on the manifold over the component's factors and prior, then
        P = H^-1 at the optimum. Dense; O(n^3).

        ``capped`` (a relinearization of a few iterations, not a solve to convergence): the
        last of the ``max_iter`` iterations takes its step from H^-1, which then stays the
        covariance (H at the point before that step, as ``fuse_between``), instead of one
        more solve and one more assembly of H; its step search only evaluates the cost.
        ``hidden`` (with ``capped``): slots whose mutual covariance blocks nobody reads (the
        sliding window's keyframes: every update, query and motion reads the rows of the
        frames it involves, never a keyframe's block with another keyframe). Then only the
        columns of the other frames are computed, by the same LU solve as the step, with
        those right-hand sides (O(n^2 m) after the factorization instead of the O(n^3)
        inverse; no Cholesky check of H there: a full solve makes it), and the hidden x
        hidden blocks are set to NaN (``unknown_blocks``), so that a read of them could not
        go unnoticed; a full solve fills them again. ``gil_free``: the dense solves release
        the GIL (``dense_linalg.spd_solve``), for a solve on a worker thread."""
        self.settle()
        g = self.g
        n, D = self.size, g.dof
        free = ~self.frozen_mask()
        free[self.dims(self.anchor)] = False
        free_idx = np.flatnonzero(free)
        prior = self._prior_setup()
        contiguous_prior = _prior_is_leading(prior)
        T = self.T[:n].copy()
        groups = self._group_factors(factors)

        def assemble(T: np.ndarray, want_h: bool):
            return self._assemble(groups, prior, contiguous_prior, T, want_h)

        converged = False
        it = 0
        max_step = np.inf
        H, gvec, cost = assemble(T, True)
        cov = cols_cov = None
        for _ in range(max_iter):
            it += 1
            Hf = _free_block(H, free_idx)
            step = np.zeros(n * D)
            if capped and it == max_iter:
                if hidden:
                    cols = _visible_columns(free_idx, hidden, D)
                    if cols.size < free_idx.size:
                        cols_cov = self._cols_step(
                            Hf, gvec[free_idx], cols, step, free_idx, gil_free
                        )
                if cols_cov is None:
                    cov = spd_inverse(Hf, gil_free)
                    step[free_idx] = -(cov @ gvec[free_idx])
                alpha = 1.0
                for _ in range(12):
                    Tn = T @ g.exp((alpha * step).reshape(n, D))
                    c_new = assemble(Tn, False)[2]
                    if c_new <= cost * (1.0 + 1e-12) + 1e-300:
                        break
                    alpha *= 0.5
                T = Tn
                max_step = float(np.max(np.abs(alpha * step))) if step.size else 0.0
                cost = c_new
                converged = max_step < tol
                break
            step[free_idx] = -spd_solve(Hf, gvec[free_idx], gil_free)
            alpha = 1.0
            for _ in range(12):
                Tn = T @ g.exp((alpha * step).reshape(n, D))
                # the linearization at the trial point is built with its cost: the full
                # step is nearly always accepted and then needs no second assembly
                Hn, gn, c_new = assemble(Tn, True)
                if c_new <= cost * (1.0 + 1e-12) + 1e-300:
                    break
                alpha *= 0.5
            T = Tn
            max_step = float(np.max(np.abs(alpha * step))) if step.size else 0.0
            H, gvec, cost = Hn, gn, c_new
            if max_step < tol:
                converged = True
                break
        if cols_cov is not None:
            self._write_columns(n, free_idx, *cols_cov)
            self.T[:n] = g.normalize(T)
            self.T[self.anchor] = np.eye(g.n)
            self.dirty = False
            return SolveReport(iterations=it, cost=cost, converged=converged, max_step=max_step)
        if cov is None:
            cov = spd_inverse(_free_block(H, free_idx), gil_free)
        # cov is exactly symmetric (spd_inverse): written in place, no symmetrized copy
        self.P[: n * D, : n * D] = 0.0
        if _is_run(free_idx):
            a = int(free_idx[0])
            self.P[a : a + free_idx.size, a : a + free_idx.size] = cov
        else:
            self.P[np.ix_(free_idx, free_idx)] = cov
        self.T[:n] = g.normalize(T)
        self.T[self.anchor] = np.eye(g.n)
        self.dirty = False
        return SolveReport(iterations=it, cost=cost, converged=converged, max_step=max_step)

    def _cols_step(self, Hf, gf, cols, step, free_idx, gil_free: bool = False):
        """One LU solve of Hf against [the unit columns ``cols``, gf]: writes the Gauss-Newton
        step into ``step`` and returns (cols, X) with X = Hf^-1[:, cols]."""
        k = cols.size
        rhs = np.zeros((free_idx.size, k + 1))
        rhs[cols, np.arange(k)] = 1.0
        rhs[:, k] = gf
        X = spd_solve(Hf, rhs, gil_free)
        step[free_idx] = -X[:, k]
        return cols, X[:, :k]

    def _write_columns(self, n: int, free_idx: np.ndarray, cols: np.ndarray, X: np.ndarray):
        """P over the free dims from the columns X = H^-1[:, cols] (symmetrized on the
        cols x cols block); the other x other block is unknown (NaN). Assembled over the free
        dims first (two strided writes), then written into P as one block when the free dims
        are contiguous (the usual case: the anchor first, no position-only frame)."""
        m = n * self.g.dof
        P = self.P
        nf = free_idx.size
        F = np.full((nf, nf), np.nan)
        F[:, cols] = X
        F[cols, :] = X.T
        S = X[cols]
        F[np.ix_(cols, cols)] = 0.5 * (S + S.T)
        P[:m, :m] = 0.0
        if _is_run(free_idx):
            a = int(free_idx[0])
            P[a : a + nf, a : a + nf] = F
        else:
            P[np.ix_(free_idx, free_idx)] = F

    def slide(self, nodes: list[int], factors: list[Factor]) -> list[int]:
        """Sliding-window marginalization of the frames ``nodes`` (not the anchor) at the
        current map (call it at the optimum: right after ``batch_solve``).

        The prior and the factors that touch ``nodes`` are linearized at the map and the
        removed frames are eliminated from that Gaussian (Schur complement of their
        information, with its gradient: the linear term the rest of the window balances); the
        result becomes the new prior over the remaining frames it involves (the old prior's and
        those the removed factors touch), as a mean (the minimizer of that quadratic, as a right
        perturbation of the map) and a covariance, and the other factors stay factors
        (Sibley, Matthies & Sukhatme 2010, "Sliding window filter with application to planetary
        landing", JFR 27(5); Leutenegger et al. 2015, OKVIS, section IV-D). The map ``T``/``P``
        loses the frames' rows and columns (the exact marginal of the map's Gaussian). Returns
        the fids of the factors kept. ValueError (nothing changed) if the new prior's
        information is not positive definite on the frames it involves."""
        self.settle()
        g = self.g
        n, D = self.size, g.dof
        gone_nodes = set(nodes)
        if any(self.slot.get(nd) is None for nd in gone_nodes):
            raise ValueError("slide: unknown node")
        if self.nodes[self.anchor] in gone_nodes:
            raise ValueError("slide: the anchor cannot be marginalized this way")
        gone = [f for f in factors if f.parent in gone_nodes or f.child in gone_nodes]
        kept = [f.fid for f in factors if not (f.parent in gone_nodes or f.child in gone_nodes)]
        prior = self._prior_setup()
        contiguous = _prior_is_leading(prior)
        T = self.T[:n].copy()
        H, gvec, _cost = self._assemble(self._group_factors(gone), prior, contiguous, T, True)
        involved = set(self.prior_nodes) if self.prior_mode == "snapshot" else set()
        for f in gone:
            involved.update((f.parent, f.child))
        involved -= gone_nodes
        old_slot = {nd: self.slot[nd] for nd in self.nodes}
        free = ~self.frozen_mask()
        free[self.dims(self.anchor)] = False
        free = free.reshape(n, D)
        rm_idx = np.array(
            [old_slot[nd] * D + j for nd in nodes for j in np.flatnonzero(free[old_slot[nd]])],
            dtype=int,
        )
        # the new prior's frames in the slot order they will have after the removal (a
        # contiguous prior at slots 0 .. p-1 takes the faster path in the solves)
        order = [nd for nd in self._nodes_after(gone_nodes) if nd in involved]
        pr_rows, r_idx = [], []
        for i, nd in enumerate(order):
            for j in np.flatnonzero(free[old_slot[nd]]):
                pr_rows.append(i * D + j)
                r_idx.append(old_slot[nd] * D + j)
        r_idx = np.array(r_idx, dtype=int)
        Hmm = H[np.ix_(rm_idx, rm_idx)]
        Hmr = H[np.ix_(rm_idx, r_idx)]
        X = spd_solve(Hmm, np.column_stack([Hmr, gvec[rm_idx]]))
        Hs = H[np.ix_(r_idx, r_idx)] - Hmr.T @ X[:, :-1]
        gs = gvec[r_idx] - Hmr.T @ X[:, -1]
        Hs = 0.5 * (Hs + Hs.T)
        C = spd_inverse(Hs)  # raises ValueError (nothing changed yet) if not PD
        p = len(order)
        delta = np.zeros(p * D)
        delta[pr_rows] = -(C @ gs)
        prior_T = np.stack([T[old_slot[nd]] for nd in order]) @ g.exp(delta.reshape(p, D))
        prior_P = np.zeros((p * D, p * D))
        prior_P[np.ix_(pr_rows, pr_rows)] = C
        for nd in sorted(gone_nodes, key=lambda nd: -self.slot[nd]):
            self.remove_slot(self.slot[nd])
        self._compact()
        self.prior_mode = "snapshot"
        self.prior_nodes = order
        self.prior_T = prior_T
        self.prior_P = prior_P
        self.factors = kept
        self.history_gen += 1
        return kept

    def _nodes_after(self, gone: set[int]) -> list[int]:
        """The slot -> node list after ``remove_slot`` of the nodes ``gone`` in decreasing
        slot order (each removal moves the last slot into the hole)."""
        nodes = list(self.nodes)
        for s in sorted((self.slot[nd] for nd in gone), reverse=True):
            last = nodes.pop()
            if s < len(nodes):
                nodes[s] = last
        return nodes

    def _assemble(self, groups, prior, contiguous_prior, T: np.ndarray, want_h: bool):
        """(H, gradient, cost) of the factor groups (``_group_factors``) and the prior
        (``_prior_setup``) at the poses T, over all D dims of every slot (H None unless
        ``want_h``)."""
        g = self.g
        n, D = self.size, g.dof
        H = np.zeros((n * D, n * D)) if want_h else None
        gvec = np.zeros(n * D)
        cost = 0.0
        ar = np.arange(D)
        for (kind, _k), (ia, ib, Z, W) in groups.items():
            r, Ja, Jb = residuals(g, kind, Z, T[ia], T[ib])
            y = np.einsum("kij,kj->ki", W, r)
            cost += 0.5 * float(np.sum(y * y))
            if H is None:  # not want_h
                continue
            Ha = W @ Ja
            Hb = W @ Jb
            ra = ia[:, None] * D + ar
            rb = ib[:, None] * D + ar
            ga = np.einsum("kji,kj->ki", Ha, y)
            gb = np.einsum("kji,kj->ki", Hb, y)
            Haa = np.einsum("kji,kjl->kil", Ha, Ha)
            Hab = np.einsum("kji,kjl->kil", Ha, Hb)
            Hbb = np.einsum("kji,kjl->kil", Hb, Hb)
            N = n * D
            if N * N <= _BINCOUNT_MAX and 16 * len(ia) * D * D >= N * N:
                # scatter-add of many small blocks (at least a quarter of H's size): one
                # bincount (np.add.at is slow per element; bincount is dense in H)
                gvec += np.bincount(
                    np.concatenate([ra.ravel(), rb.ravel()]),
                    np.concatenate([ga.ravel(), gb.ravel()]),
                    N,
                )
                lin = [
                    (r1[:, :, None] * N + r2[:, None, :]).ravel()
                    for r1, r2 in ((ra, ra), (ra, rb), (rb, ra), (rb, rb))
                ]
                vals = (Haa, Hab, np.swapaxes(Hab, 1, 2), Hbb)
                H += np.bincount(
                    np.concatenate(lin), np.concatenate([v.ravel() for v in vals]), N * N
                ).reshape(N, N)
                continue
            np.add.at(gvec, ra, ga)
            np.add.at(gvec, rb, gb)
            np.add.at(H, (ra[:, :, None], ra[:, None, :]), Haa)
            np.add.at(H, (ra[:, :, None], rb[:, None, :]), Hab)
            np.add.at(H, (rb[:, :, None], ra[:, None, :]), np.swapaxes(Hab, 1, 2))
            np.add.at(H, (rb[:, :, None], rb[:, None, :]), Hbb)
        if prior is not None:
            ps, rows, Lam, T0inv, ppoint = prior
            E = T0inv @ T[ps]
            r = g.log(E)
            J = g.jr_inv(r)
            if ppoint.any():  # points: translation residual, identity Jacobian
                d = g.dim
                r[ppoint] = 0.0
                r[ppoint, :d] = (
                    np.einsum("kij,kj->ki", T0inv[ppoint][:, :d, :d], T[ps][ppoint][:, :d, d])
                    + T0inv[ppoint][:, :d, d]
                )
                J[ppoint] = np.eye(D)
            # Lam: the prior information over all D dims of each prior frame, zero on
            # the excluded ones (point rotations, the anchor); J is block diagonal, so
            # J^T Lam J is formed block by block, O((p D)^2 D) instead of O((p D)^3)
            p = len(ps)
            rv = r.reshape(-1)
            y = Lam @ rv
            cost += 0.5 * float(rv @ y)
            if H is not None:  # want_h
                gvec[rows] += np.einsum("kji,kj->ki", J, y.reshape(p, D)).reshape(-1)
                m = p * D
                # J^T Lam J = J^T (J^T Lam)^T (Lam symmetric): two row-block products
                # J_i^T X[i, :] (stacked matmuls) around one transpose
                Jt = np.ascontiguousarray(np.swapaxes(J, 1, 2))
                JL = np.matmul(Jt, Lam.reshape(p, D, m)).reshape(m, m)
                JLJ = np.matmul(Jt, np.ascontiguousarray(JL.T).reshape(p, D, m))
                if contiguous_prior:  # the prior's frames are slots 0 .. p-1, in order
                    H[:m, :m] += JLJ.reshape(m, m)
                else:
                    H[np.ix_(rows, rows)] += JLJ.reshape(m, m)
        return H, gvec, cost

    def _prior_setup(self):
        if self.prior_mode != "snapshot":
            return None
        assert self.prior_T is not None and self.prior_P is not None  # set with the mode
        g = self.g
        D = g.dof
        ps = np.array([self.slot[nd] for nd in self.prior_nodes], dtype=int)
        p = len(ps)
        # prior dims: frozen rotations of points and the anchor's dims excluded
        mask = np.zeros((p, D), dtype=bool)
        mask[:, g.dim :] = self.point[ps, None]
        anchor_node = self.nodes[self.anchor]
        for i, nd in enumerate(self.prior_nodes):
            if nd == anchor_node:
                mask[i, :] = True
        keep = np.flatnonzero(~mask.reshape(-1))
        # the prior's information is the same for every solve of one snapshot (a sliding
        # window re-solves it at each keyframe): cache it on (snapshot, kept dims)
        key = (id(self.prior_P), keep.tobytes())
        cache = getattr(self, "_prior_info_cache", None)
        if cache is not None and cache[0] == key and cache[1] is self.prior_P:
            Lam = cache[2]
        else:
            Lam = np.zeros((p * D, p * D))  # zero rows / columns on the excluded dims
            Lam[np.ix_(keep, keep)] = spd_inverse(self.prior_P[np.ix_(keep, keep)])
            self._prior_info_cache = (key, self.prior_P, Lam)
        rows = (ps[:, None] * D + np.arange(D)).reshape(-1)
        T0inv = g.inv(self.prior_T)
        return ps, rows, Lam, T0inv, self.point[ps].copy()

    def _group_factors(self, factors: list[Factor]):
        groups: dict[tuple[str, int], list] = {}
        for f in factors:
            if f.rank == 0:
                continue
            key = (f.kind, f.rank)
            groups.setdefault(key, []).append(f)
        out = {}
        for key, fs in groups.items():
            ia = np.array([self.slot[f.parent] for f in fs], dtype=int)
            ib = np.array([self.slot[f.child] for f in fs], dtype=int)
            Z = np.stack([f.Z for f in fs])
            whiten_stacked(fs)
            W = np.stack([f.W for f in fs])
            out[key] = (ia, ib, Z, W)
        return out
