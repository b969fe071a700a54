"""The relative-transform store on the sparse back end: ``SparseTransformStore``.

The same public API and answers as :class:`~orasis_uncertainty.mapping.store.TransformStore`
in batch mode (``auto_solve=True``), without its dense joint covariance: memory and time grow
with the factors and the fill of a sparse factorization, not with N^2 / N^3. Incremental mode
(``auto_solve=False``, see the class docstring and ``mapping.incremental``) folds each loop
closure into the last factorization at once.

State of a connected component (:class:`SparseComponent`): the mean poses of its frames
(relative to its anchor, the gauge), the factors, and

- the last batch solve (a :class:`~orasis_uncertainty.mapping.sparse_solver.SparseGraph`
  with its factorization): the joint covariance of the frames it solved, recovered a few
  blocks at a time (selected columns of H^-1), never as a dense matrix;
- the frames added since, as a tree hanging from solved frames: a frame seen for the first
  time enters through one relation (its only link), ``delta_new = G delta_known + noise(N)``
  (first order, right perturbations, as the dense store's augmentation), so the joint
  covariance of any two frames is ``Phi_a S(r_a, r_b) Phi_b^T`` plus the noise of their
  shared tree path, with ``Phi`` the product of the ``G`` from the solved root
  (``Ad(T_x^-1 T_root)`` for full frames). A query costs the two tree paths, O(depth).

Batch semantics (those of ``TransformStore`` with ``auto_solve=True``): a relation between
two frames already connected is gated against this map (the last solve plus the frames added
since: lenient for a second inconsistent relation added before a query, never stricter), then
kept and the component marked dirty; ``relation``, ``joint_positions``,
``passable_probability`` and ``solve`` re-solve a dirty component first (Gauss-Newton to the
store's tolerance, from the current means). Joining two components solves both first and
then the merged one (a join is the joining relation's only use: the optimum does not move).

Marginalizing a frame (``marginalize``, ``remove_frame``, ``advance`` without ``keep_as``)
solves the component, then turns the frame's relations into one Gaussian prior on its
neighbours (a Schur complement at the optimum, formed with no frame fixed: relative
information only), and drops the frame: the state stays linear in the frames and factors
kept. Later solves relinearize every relation but those priors (the dense store instead
freezes the whole map as its prior: the two agree right after a marginalization and to first
order in the later change of linearization point).

Map files: ``save`` / ``load`` (``mapping.persistence``, its sparse format) and ``state`` /
``from_state`` (``store_state.SparseStoreState``, ``mapping.sparse_snapshot``) keep the
representation (linearization points, tree, priors, low-rank part, where the factorization
was formed, the calibration parameters), never a covariance: a loaded store forms its
factorizations again and answers and goes on bit for bit as the saved one.

Calibration parameters (batch mode): ``add_calibration(name, sigma, mean)`` makes a scalar
parameter with a Gaussian prior ``N(mean, sigma^2)``; a position-only relation added with
``range_bias=name`` is a reading whose range carries that bias (m): measuring the point
``t = R_a^T (t_b - t_a)`` it predicts ``t + b t / |t|`` (``factors.range_bias_terms``; b
perturbed additively). A batch solve estimates the parameters with the frames (their columns
in the same sparse system), ``calibration(name)`` answers (mean, variance), and every
covariance is marginal over them. A range-biased relation is gated with its predicted
reading at the current bias and the bias's variance and correlations in the innovation
covariance; a frame it introduces is placed at the current bias, the bias's variance added
to its tree noise (its correlation with the bias counts from the next solve on). A
calibration serves one connected group of frames. An SE(2) odometry step added with
``odometry_gains=(yaw_name, speed_name)`` (a full relation from a known frame to a new one)
is an increment ``Z = (t, theta)`` executed with a yaw-rate gain g and a speed gain k: it
predicts ``((1 + k) R(g theta / 2) t, (1 + g) theta)`` (``factors.odometry_gain_terms``);
the new frame is placed at the current gains, their variances added to its tree noise. Map
files (sparse schema 3) and ``state()`` keep the calibrations (values, priors, the component
that reads each, the ids each calibrated relation reads, the values a kept factorization
was formed at): a loaded store answers ``calibration(name)`` and goes on bit for bit as the
saved one. Not supported with calibrations (a ValueError, the store unchanged): incremental
mode, marginalizing a frame that a calibrated relation touches.

Not supported on this back end (a ValueError naming the operation, the store unchanged):
the sliding window.
"""

from __future__ import annotations

import copy as _copy
import dataclasses
import math
from typing import Any, cast

import numpy as np
from scipy.linalg.lapack import dgesv as _gesv  # type: ignore[import-untyped]

from orasis_uncertainty.errors import NotConnectedError
from orasis_uncertainty.geometry import se3
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping import persistence
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.graph_factors import whiten_stacked
from orasis_uncertainty.mapping.incremental import (
    IncrementalComponent,
    IncrementalStore,
    LowRankUpdate,
    TreeView,
)
from orasis_uncertainty.mapping.sparse_snapshot import component_state, restore_component
from orasis_uncertainty.mapping.sparse_solver import SparseGraph
from orasis_uncertainty.mapping.store import (
    RelationResult,
    TransformStore,
    joint_relation_errors,
    relation_result,
)
from orasis_uncertainty.mapping.store_conversions import (
    se2_point_result,
    se2_relative,
    ut_internal,
)
from orasis_uncertainty.mapping.store_state import (
    CalibrationState,
    FactorState,
    FrameState,
    SparseStoreState,
    check_poses,
)

__all__ = ["SparseComponent", "SparseTransformStore"]

#: Name of a moving frame's old pose while ``advance`` marginalizes it (NUL: not a ROS name).
_MOVED_PREFIX = "\x00moved:"


def _by_rank(factors: list[pg.Factor]) -> dict[int, list[pg.Factor]]:
    """``factors`` grouped by the rank of their whitening (rows of ``W``), in order."""
    by_rank: dict[int, list[pg.Factor]] = {}
    for f in factors:
        by_rank.setdefault(f.W.shape[0], []).append(f)
    return by_rank


class SparseComponent(IncrementalComponent):
    """One connected group of frames on the sparse back end (see the module docstring).

    Slots index the frames in insertion order; ``slot``/``point``/``nodes`` are read by the
    store's bookkeeping as for the dense component. Perturbations follow the dense store's
    convention (D dims per frame; a point frame's position perturbation is in its frozen
    axes ``T[:d, :d]``, its rotation dims are zero)."""

    def __init__(self, g: pg.Group) -> None:
        self.g = g
        self.nodes: list[int] = []
        self.slot: dict[int, int] = {}
        self._T: list[np.ndarray] = []
        self._point: list[bool] = []
        self._point_arr = np.zeros(8, dtype=bool)  # _point as a growing array (point view)
        self.anchor = 0
        self.factors: list[int] = []
        self.dirty = False
        # the tree of frames added since the last solve: parent slot (-1: solved), G of the
        # edge, cumulative noise N (relative to the solved root), the root's slot
        self._tparent: list[int] = []
        self._G: list[np.ndarray | None] = []
        self._N: list[np.ndarray] = []
        self._Ne: list[np.ndarray] = []  # the edge's own noise
        self._tree: list[int] = []  # the tree's slots, in insertion order
        self._root: list[int] = []
        self._depth: list[int] = []  # depth in the tree (0: solved)
        self._up: list[list[int]] = []  # binary lifting: the 2^k-th tree ancestors
        self.graph: SparseGraph | None = None  # last solve (slots = its nodes, then)
        self.factorized_count = 0  # the first this many of ``factors`` are in ``graph``
        #: Gaussians left by marginalizations (nodes as node ids, graph conventions)
        self.priors: list[fg.PriorBlock] = []
        #: incremental mode: the loop closures folded in since the last factorization
        self.low: LowRankUpdate | None = None
        self.converged = True  # the last solve ran to its tolerance
        self._stacked: tuple[int, int, dict] | None = None  # see _blocks
        #: the store's calibration ids read by this component's range-biased factors, and
        #: those of them in the last solve's ``graph`` (its parameters, in that order)
        self.bias_params: list[int] = []
        self.graph_params: list[int] = []
        self._view: tuple[Any, Any, TreeView] | None = None  # see tree_view

    # -- bookkeeping ----------------------------------------------------------------------
    @property
    def size(self) -> int:
        return len(self.nodes)

    @property
    def point(self) -> np.ndarray:
        return self._point_arr[: len(self._point)]

    def pose(self, s: int) -> np.ndarray:
        """The current mean pose of slot ``s`` (relative to the anchor; :meth:`mean`)."""
        return self.mean(s)

    def means(self) -> np.ndarray:
        """The frames' mean poses (size, n, n), relative to the anchor."""
        return np.stack(self._T) if self._T else np.zeros((0, self.g.n, self.g.n))

    def add_root(self, node: int) -> None:
        """The first frame: the anchor (identity pose, zero covariance)."""
        self._append(node, np.eye(self.g.n), False, -1, None, np.zeros((self.g.dof,) * 2), 0)

    def add_frame(
        self, node: int, T: np.ndarray, point: bool, known: int, G: np.ndarray, N: np.ndarray
    ) -> None:
        """A frame entering through one relation to slot ``known``:
        ``delta_new = G delta_known + noise(N)``."""
        cum = G @ self._N[known] @ G.T
        cum += N
        cum += cum.T
        cum *= 0.5
        self._append(node, T, point, known, G, cum, self._root[known])
        self._Ne[-1] = N
        self._tree.append(len(self.nodes) - 1)
        if self.low is not None:
            self.low.new_frame(self.tree_view(), len(self.nodes) - 1)

    def _append(self, node, T, point, tparent, G, N, root) -> None:
        """Record a frame with its own copy of the pose ``T`` (n x n): a caller's array may be
        a view of, or shared with, another frame's pose or be written to later."""
        self.slot[node] = len(self.nodes)
        self.nodes.append(node)
        self._T.append(np.array(T, dtype=np.float64))
        self._point.append(bool(point))
        n = len(self._point)
        if n > len(self._point_arr):
            self._point_arr = np.concatenate([self._point_arr, np.zeros(n, dtype=bool)])
        self._point_arr[n - 1] = bool(point)
        self._tparent.append(tparent)
        self._G.append(G)
        self._N.append(N)
        self._Ne.append(N)
        self._root.append(root if tparent >= 0 else len(self.nodes) - 1)
        self._depth.append(self._depth[tparent] + 1 if tparent >= 0 else 0)
        up = [tparent]
        while up[-1] >= 0 and len(self._up[up[-1]]) >= len(up):
            up.append(self._up[up[-1]][len(up) - 1])
        self._up.append(up)

    # -- covariances ------------------------------------------------------------------------
    def _solved_cov(self, sa: int, sb: int) -> np.ndarray:
        """Covariance block (D, D) between two solved slots, in the store's convention."""
        D = self.g.dof
        if self.graph is None:  # never solved: the only solved slot is the anchor
            return np.zeros((D, D))
        S = self.graph.covariance_block(sa, sb)
        if self.low is not None:  # incremental mode: the embeddings the low-rank part reads
            solved = self.tree_view().solved
            return solved(sa)[2] @ S @ solved(sb)[2].T
        return self._embed(sa) @ S @ self._embed(sb).T

    def _embed(self, s: int) -> np.ndarray:
        """(D, w): the store's perturbation of solved slot s from the graph's (w dims: none
        for the anchor; a point's graph perturbation is additive in anchor axes, the
        store's in the point's frozen axes R: rho = R^T delta)."""
        g = self.g
        assert self.graph is not None
        w = int(self.graph.dims[s])
        E = np.zeros((g.dof, w))
        if w and self._point[s]:
            E[: g.dim, :] = self._T[s][: g.dim, : g.dim].T
        elif w:
            E[:, :] = np.eye(w)
        return E

    def _ancestor(self, s: int, k: int) -> int:
        """The k-th tree ancestor of slot s (k <= its depth)."""
        bit = 0
        while k:
            if k & 1:
                s = self._up[s][bit]
            k >>= 1
            bit += 1
        return s

    def _lca(self, a: int, b: int) -> int:
        """The lowest common ancestor of two slots of one tree (their solved root if they
        share no unsolved frame), O(log depth)."""
        da, db = self._depth[a], self._depth[b]
        if da > db:
            a = self._ancestor(a, da - db)
        elif db > da:
            b = self._ancestor(b, db - da)
        if a == b:
            return a
        for k in range(len(self._up[a]) - 1, -1, -1):
            ua, ub = self._up[a], self._up[b]
            if k < len(ua) and k < len(ub) and ua[k] != ub[k]:
                a, b = ua[k], ub[k]
        return self._up[a][0]

    def _phi(self, s: int, c: int) -> np.ndarray:
        """The map from the perturbation of tree ancestor c (or c = s) to that of s."""
        g = self.g
        if s == c:
            return np.eye(g.dof)
        if self._point[s]:  # a leaf: its G, then its parent's full-frame path
            p = self._tparent[s]
            return self._G[s] @ self._phi(p, c)
        return g.relative_adjoint1(self._T[s], self._T[c])

    def _path_maps(
        self, x: int, path: list[int], cache: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """``TreeView.path_maps``: for tree frame x and its tree path (x first, up to its
        factorized root r, excluded), the stacks (k, D, D) of ``Phi_t = _phi(t, r)`` and of
        ``M_t = N_t Phi_t^-T`` (``Phi_t^-1 = Ad(T_r^-1 T_t)``), so that S0's tree part of
        (t, x) is ``M_t Phi_x^T``; a point frame is a leaf (only x can be one: then its M is
        its own noise N_x, and the flag is True). Each frame's maps are kept in ``cache``
        (the view's, until the next factorization)."""
        g = self.g
        root = self._tparent[path[-1]]
        for t in path:
            if t not in cache:
                if self._point[t]:
                    Gt = self._G[t]
                    assert Gt is not None  # a tree frame
                    cache[t] = (Gt @ self._phi(self._tparent[t], root), self._N[t])
                else:
                    Tt, Tr = self._T[t], self._T[root]
                    inverse = g.relative_adjoint1(Tr, Tt)
                    cache[t] = (g.relative_adjoint1(Tt, Tr), self._N[t] @ inverse.T)
        Phi = np.stack([cache[t][0] for t in path])
        M = np.stack([cache[t][1] for t in path])
        return Phi, M, self._point[x]

    def cov_block(self, sa: int, sb: int) -> np.ndarray:
        """Joint covariance block (D, D) of slots a and b (see the module docstring):
        ``Phi_a S(r_a, r_b) Phi_b^T``, plus the noise of the shared tree path from their
        lowest common ancestor c: ``Psi_a(c) N_c Psi_b(c)^T``."""
        C = self._prior_block(sa, sb)
        if self.low is not None and self.low.m:
            C = C - self.low.correction(self.tree_view(), sa, sb)
        return C

    def _prior_block(
        self, sa: int, sb: int, phi_a: np.ndarray | None = None, phi_b: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`cov_block` without the loop closures folded in since the last
        factorization (``phi_a``, ``phi_b``: ``_phi`` of each slot to its root, if known)."""
        ra, rb = self._root[sa], self._root[sb]
        D = self.g.dof
        if self.graph is None or self.anchor in (ra, rb):
            C = np.zeros((D, D))  # the anchor's covariance is zero
        else:
            pa = self._phi(sa, ra) if phi_a is None else phi_a
            pb = self._phi(sb, rb) if phi_b is None else phi_b
            C = pa @ self._solved_cov(ra, rb) @ pb.T
        if sa == sb:
            C += self._N[sa]  # the frame's own tree noise
        elif ra == rb:
            c = self._lca(sa, sb)
            if c != ra:
                C += self._phi(sa, c) @ self._N[c] @ self._phi(sb, c).T
        return C

    def joint_cov(self, slots: list[int]) -> np.ndarray:
        """Joint covariance (k D, k D) of the slots, in the order given: the prior's blocks,
        less the loop closures' correction ``U C^-1 U^T`` over the slots' rows U of Z (one
        product)."""
        D = self.g.dof
        k = len(slots)
        if self.graph is not None:  # the solved roots' restricted solves, in one
            self.graph.solve_nodes([self._root[s] for s in slots])
        phis = [self._phi(s, self._root[s]) for s in slots]
        P = np.zeros((k * D, k * D))
        for i in range(k):
            for j in range(i, k):
                B = self._prior_block(slots[i], slots[j], phis[i], phis[j])
                P[i * D : (i + 1) * D, j * D : (j + 1) * D] = B
                P[j * D : (j + 1) * D, i * D : (i + 1) * D] = B.T
        low = self.low
        if low is not None and low.m:
            view = self.tree_view()
            rows = [low.u(view, s) for s in slots]
            U = np.zeros((k * D, low.m))
            for i, u in enumerate(rows):
                if u is not None:
                    U[i * D : (i + 1) * D] = u
            P -= U @ (low.Cinv @ U.T)
        P += P.T
        P *= 0.5
        return P

    def param_cross(self, s: int, pid: int) -> np.ndarray:
        """(D,): the covariance of slot s's perturbation with calibration ``pid`` (zero
        until a solve has both: a frame's tree path times its solved root's)."""
        D = self.g.dof
        r = self._root[s]
        if self.graph is None or pid not in self.graph_params or r == self.anchor:
            return np.zeros(D)
        B = self.graph.covariance_block(r, -1 - self.graph_params.index(pid))
        return (self._phi(s, r) @ self._embed(r) @ B)[:, 0]

    def param_variance(self, pid: int, prior_variance: float) -> float:
        """Calibration ``pid``'s variance: from the last solve, else its prior's."""
        if self.graph is None or pid not in self.graph_params:
            return float(prior_variance)
        k = -1 - self.graph_params.index(pid)
        return float(self.graph.covariance_block(k, k)[0, 0])

    def biased_innovation(
        self, f: pg.Factor, sa: int, sb: int, bias: float, prior_variance: float
    ) -> tuple[float, int]:
        """:meth:`innovation` of a range-biased factor at the bias ``bias``: the joint
        covariance of (a, b, the bias) in the innovation's."""
        assert f.bias is not None
        y, Ha, Hb, Hc = self.bias_terms(f, self.mean(sa), self.mean(sb), bias)
        D = self.g.dof
        C = np.zeros((2 * D + 1, 2 * D + 1))
        C[: 2 * D, : 2 * D] = self.joint_cov([sa, sb])
        cross = np.concatenate([self.param_cross(sa, f.bias), self.param_cross(sb, f.bias)])
        C[: 2 * D, -1] = cross
        C[-1, : 2 * D] = cross
        C[-1, -1] = self.param_variance(f.bias, prior_variance)
        H = np.hstack([Ha, Hb, Hc])
        S = H @ C @ H.T + np.eye(f.rank)
        return float(y @ np.linalg.solve(S, y)), f.rank

    def bias_terms(self, f: pg.Factor, Ta: np.ndarray, Tb: np.ndarray, bias: float):
        """Whitened residual and Jacobians (store convention: D columns for a and b, one for
        the bias) of a range-biased factor at poses Ta, Tb and the bias ``bias``."""
        d, D = self.g.dim, self.g.dof
        r, Ja, Jb, Jc = fg.range_bias_terms(Ta[None], Tb[None, :d, d], f.Z[None], np.array([bias]))
        W = f.W
        Hb = np.zeros((W.shape[0], D))
        Hb[:, :d] = W @ Jb[0] @ Tb[:d, :d]  # the store's b perturbation is in b's axes
        return W @ r[0], W @ Ja[0], Hb, W @ Jc[0]

    def pair_cov(self, sa: int, sb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P_aa, P_ab, P_bb): the blocks of :meth:`joint_cov` ``([sa, sb])`` (sa != sb),
        without forming it."""
        pa = pb = None
        if self.graph is not None:
            ra, rb = self._root[sa], self._root[sb]
            self.graph.solve_nodes([ra, rb])
            pa, pb = self._phi(sa, ra), self._phi(sb, rb)
        Paa = self._prior_block(sa, sa, pa, pa)
        Pab = self._prior_block(sa, sb, pa, pb)
        Pbb = self._prior_block(sb, sb, pb, pb)
        if self.low is not None and self.low.m:
            view = self.tree_view()
            Paa = Paa - self.low.correction(view, sa, sa)
            Pab = Pab - self.low.correction(view, sa, sb)
            Pbb = Pbb - self.low.correction(view, sb, sb)
        Paa += Paa.T
        Paa *= 0.5
        Pbb += Pbb.T
        Pbb *= 0.5
        return Paa, Pab, Pbb

    def _tree_relative_cov(self, sa: int, sb: int, A: np.ndarray) -> np.ndarray:
        """:meth:`relative_cov` of two full frames of a component never solved (batch mode
        before its first solve: the anchor's covariance is zero, the blocks are the tree's
        noises): ``A N_a A^T - A P_ab - P_ab^T A^T + N_b`` with ``P_ab = Psi_a(c) N_c
        Psi_b(c)^T`` for their lowest common ancestor c (zero if c is the anchor). When a is
        b's tree ancestor, ``Psi_b(a) = Ad(T_b^-1 T_a) = A`` and the sum is ``N_b - A N_a
        A^T``; when b is a's, ``Psi_a(b) = A^-1`` and it is ``A N_a A^T - N_b``."""
        N = self._N
        C = A @ N[sa] @ A.T
        c = self._lca(sa, sb) if self._root[sa] == self._root[sb] else self._root[sa]
        if c == self._root[sa]:  # no shared unsolved path
            C += N[sb]
        elif c == sa:
            C = N[sb] - C
        elif c == sb:
            C -= N[sb]
        else:
            APab = A @ self._phi(sa, c) @ N[c] @ self._phi(sb, c).T
            C -= APab
            C -= APab.T
            C += N[sb]
        return C  # symmetric to round-off (the innovation's LU solve needs no more)

    def relative_cov(self, sa: int, sb: int, A: np.ndarray) -> np.ndarray:
        """Covariance (D, D) of ``A delta_a - delta_b`` (sa != sb; with ``A = Ad(T_ab^-1)``
        the relation (a, b)'s right perturbation, up to its sign): ``M P M^T`` for the pair's
        joint covariance P and ``M = [A, -I]``, the loop closures' correction as one product
        ``K C^-1 K^T`` with ``K = A U_a - U_b`` (D, m) from the two frames' rows of Z."""
        pa = pb = None
        if self.graph is not None:
            ra, rb = self._root[sa], self._root[sb]
            self.graph.solve_nodes([ra, rb])
            pa, pb = self._phi(sa, ra), self._phi(sb, rb)
        low = self.low
        if low is not None:  # incremental mode: a frame's own prior block kept in the view
            diag = self.tree_view().diag
            Paa, Pbb = diag.get(sa), diag.get(sb)
            if Paa is None:
                Paa = diag[sa] = self._prior_block(sa, sa, pa, pa)
            if Pbb is None:
                Pbb = diag[sb] = self._prior_block(sb, sb, pb, pb)
        else:
            Paa = self._prior_block(sa, sa, pa, pa)
            Pbb = self._prior_block(sb, sb, pb, pb)
        APab = A @ self._prior_block(sa, sb, pa, pb)
        C = A @ Paa @ A.T
        C -= APab
        C -= APab.T
        C += Pbb
        if low is not None and low.m:
            view = self.tree_view()
            ua, ub = low.u(view, sa), low.u(view, sb)
            K = None if ua is None else A @ ua
            if ub is not None:
                K = -ub if K is None else K - ub
            if K is not None:
                C -= (K @ low.Cinv) @ K.T  # ((D, m) @ (m, m): the faster product)
        C += C.T
        C *= 0.5
        return C

    def innovation(self, f: pg.Factor, sa: int, sb: int) -> tuple[float, int]:
        """Mahalanobis d^2 of the factor's innovation against this map, and its dof:
        ``r^T (J P J^T + Sigma)^-1 r`` with the relation's own covariance Sigma when it came
        with one (then no whitening is formed), else the whitened ``y^T (H P H^T + I)^-1 y``
        (the same value to round-off). Cost: the two frames' tree paths, a few (D, D)
        products."""
        noise = f.cov
        if self.g.dim == 3 and f.kind != "point":
            # Ja = -Jb A: S = Jb C Jb^T + noise, C = Cov(A delta_a - delta_b) (D, D)
            r, Jb, A = se3.between_adjoint_float(self.mean(sa), self.mean(sb), f.Z)
            if self.graph is None and self.low is None:
                C = self._tree_relative_cov(sa, sb, A)
            else:
                C = self.relative_cov(sa, sb, A)
            if noise is None:
                W = f.W
                r, Jb = W @ r, W @ Jb
                noise = np.eye(W.shape[0])
            S = Jb @ C @ Jb.T
        else:
            Paa, Pab, Pbb = self.pair_cov(sa, sb)
            r, Ja, Jb = self._raw_terms(f, self.mean(sa), self.mean(sb))
            if noise is None:
                W = f.W
                r, Ja, Jb = W @ r, W @ Ja, W @ Jb
                noise = np.eye(W.shape[0])
            m = Ja.shape[1]  # S = J P J^T + noise over the stacked pair, J = [Ja Jb]
            P = np.empty((2 * m, 2 * m))
            P[:m, :m] = Paa
            P[:m, m:] = Pab
            P[m:, :m] = Pab.T
            P[m:, m:] = Pbb
            J = np.empty((Ja.shape[0], 2 * m))
            J[:, :m] = Ja
            J[:, m:] = Jb
            S = J @ P @ J.T
        S += noise
        _lu, _piv, x, info = _gesv(S, r)  # LAPACK's LU solve, without numpy's wrapping
        if info != 0:  # singular: numpy's error, as before
            x = np.linalg.solve(S, r)
        return float(r @ x), int(r.shape[0])

    def _raw_terms(self, f: pg.Factor, Ta: np.ndarray, Tb: np.ndarray):
        """Unwhitened residual and Jacobians (r, D) of one factor at poses Ta, Tb (those of
        :meth:`_terms` before the whitening W)."""
        g = self.g
        if f.kind != "point":
            return g.between1(Ta, Tb, f.Z)
        d, D = g.dim, g.dof
        Rat = Ta[:d, :d].T
        t = Rat @ (Tb[:d, d] - Ta[:d, d])
        RZt = f.Z[:d, :d].T
        Ja = np.empty((d, D))
        Ja[:, :d] = -RZt
        Ja[:, d:] = RZt @ g.rot_derivative(t)
        Jb = np.zeros((d, D))
        Jb[:, :d] = RZt @ (Rat @ Tb[:d, :d])
        return RZt @ (t - f.Z[:d, d]), Ja, Jb

    def _terms(self, f: pg.Factor, sa: int, sb: int, Ta=None, Tb=None):
        """Whitened residual and Jacobians (rank, D) of one factor at poses Ta, Tb (default:
        the linearization points; the residuals of ``factors``; single-element kernels: this
        runs once per relation)."""
        g = self.g
        d, D = g.dim, g.dof
        Ta = self._T[sa] if Ta is None else Ta
        Tb = self._T[sb] if Tb is None else Tb
        W = f.W
        if f.kind == "point" and d == 2 and W.shape[0] == 2:
            return _point_terms_se2(Ta, Tb, f.Z, W)
        if f.kind == "point":
            Rat = Ta[:d, :d].T
            t = Rat @ (Tb[:d, d] - Ta[:d, d])
            WR = W @ f.Z[:d, :d].T
            Ha = np.empty((W.shape[0], D))
            Ha[:, :d] = -WR
            Ha[:, d:] = WR @ g.rot_derivative(t)
            Hb = np.zeros((W.shape[0], D))
            Hb[:, :d] = WR @ (Rat @ Tb[:d, :d])
            return WR @ (t - f.Z[:d, d]), Ha, Hb
        Tab = g.inv1(Ta) @ Tb
        r = g.log1(g.inv1(f.Z) @ Tab)
        WJ = W @ g.jr_inv1(r)
        return W @ r, -(WJ @ g.adjoint1(g.inv1(Tab))), WJ

    # -- solving ----------------------------------------------------------------------------
    def solve(
        self,
        factors: list[pg.Factor],
        max_iterations: int,
        tolerance: float,
        calibrations: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        """Gauss-Newton over every factor of the component from the current means; then
        every frame is solved (the tree is empty). ``calibrations``: the values (P,) and
        priors (P, 2: mean, sigma) of ``bias_params``, solved with the frames (read the
        result from ``graph.params``). ValueError if H is singular (nothing changed then)."""
        priors = [p.remap(self.slot) for p in self.priors]
        plain = [f for f in factors if f.bias is None and f.gains is None]
        biased = [f for f in factors if f.bias is not None]
        gained = [f for f in factors if f.gains is not None]
        extra: dict[str, Any] = {}
        if self.bias_params:
            assert calibrations is not None
            extra = {
                "params": calibrations[0],
                "param_prior": calibrations[1],
                "bias_blocks": [*self._bias_blocks(biased), *self._gain_blocks(gained)],
            }
        graph = SparseGraph(
            self.means(), self.point, self._blocks(plain), anchor=self.anchor, priors=priors,
            **extra,
        )  # fmt: skip
        if gained:
            # no chord steps: an odometry step with gains moves its Jacobians in the gains'
            # columns with the gains, and a stiff step (a floored covariance, information up
            # to 1e12) then changes H by far more than its smallest eigenvalue between two
            # iterates; a chord step with the older factorization can leave the optimum
            graph.CHORD_BELOW = 0.0
        report = graph.solve(max_iterations=max_iterations, tolerance=tolerance)
        self.graph_params = list(self.bias_params)
        self._T = list(graph.T.copy())  # (a point's rotation is left as it was)
        self.graph = graph
        self.factorized_count = len(factors)
        self.converged = report.converged
        self._no_tree()
        self.dirty = False
        return report

    def _no_tree(self) -> None:
        """Every frame factorized: no tree, no low-rank part."""
        n, D = self.size, self.g.dof
        self._tparent = [-1] * n
        self._G = [None] * n
        self._N = [np.zeros((D, D))] * n  # (shared: never written in place)
        self._Ne = list(self._N)
        self._tree = []
        self.low = None
        self._root = list(range(n))
        self._depth = [0] * n
        self._up = [[-1] for _ in range(n)]

    def _blocks(self, factors: list[pg.Factor]) -> list[fg.FactorBlock]:
        """The factors stacked by kind and rank (``FactorBlock`` per group). The stacks of the
        last call are kept and extended when ``factors`` starts with the same factors (slots
        do not change between marginalizations)."""
        cache = self._stacked
        done = 0
        if (
            cache is not None
            and len(factors) >= cache[0]
            and (cache[0] == 0 or factors[cache[0] - 1].fid == cache[1])
        ):
            done = cache[0]
        groups = {} if done == 0 or cache is None else cache[2]
        _whiten_stacked(factors[done:])
        fresh: dict[tuple[bool, int], list[pg.Factor]] = {}
        for f in factors[done:]:
            fresh.setdefault((f.kind == "point", f.W.shape[0]), []).append(f)
        slot = self.slot
        out = dict(groups)
        for key, fs in fresh.items():
            ia = np.array([slot[f.parent] for f in fs], dtype=np.int64)
            ib = np.array([slot[f.child] for f in fs], dtype=np.int64)
            Z = np.stack([f.Z for f in fs]).astype(np.float64)
            W = np.stack([f.W for f in fs]).astype(np.float64)
            if key in out:
                old = out[key]
                ia, ib = np.concatenate([old[0], ia]), np.concatenate([old[1], ib])
                Z, W = np.concatenate([old[2], Z]), np.concatenate([old[3], W])
            out[key] = (ia, ib, Z, W)
        self._stacked = (len(factors), factors[-1].fid if factors else -1, out)
        return [
            fg.FactorBlock("point" if key[0] else "between", *arrays) for key, arrays in out.items()
        ]

    def _gain_blocks(self, factors: list[pg.Factor]) -> list[fg.OdometryGainBlock]:
        """The odometry factors with gains stacked by rank (``OdometryGainBlock`` per rank)."""
        by_rank = _by_rank(factors)
        index = {pid: i for i, pid in enumerate(self.bias_params)}
        slot = self.slot
        return [
            fg.OdometryGainBlock(
                np.array([slot[f.parent] for f in fs], dtype=np.int64),
                np.array([slot[f.child] for f in fs], dtype=np.int64),
                np.array([[index[p] for p in cast(tuple, f.gains)] for f in fs], dtype=np.int64),
                np.stack([f.Z for f in fs]).astype(np.float64),
                np.stack([f.W for f in fs]).astype(np.float64),
            )
            for fs in by_rank.values()
        ]

    def _bias_blocks(self, factors: list[pg.Factor]) -> list[fg.RangeBiasBlock]:
        """The range-biased factors stacked by rank (``RangeBiasBlock`` per rank)."""
        by_rank = _by_rank(factors)
        index = {pid: i for i, pid in enumerate(self.bias_params)}
        slot = self.slot
        return [
            fg.RangeBiasBlock(
                np.array([slot[f.parent] for f in fs], dtype=np.int64),
                np.array([slot[f.child] for f in fs], dtype=np.int64),
                np.array([index[cast(int, f.bias)] for f in fs], dtype=np.int64),
                np.stack([f.Z for f in fs]).astype(np.float64),
                np.stack([f.W for f in fs]).astype(np.float64),
            )
            for fs in by_rank.values()
        ]

    def absorb(self, other: SparseComponent, Tx: np.ndarray, sx: int) -> None:
        """Append ``other``'s frames, re-expressed so that its slot ``sx`` is at ``Tx``
        (the caller then solves the merged component: covariances are stale until then)."""
        g = self.g
        Tinv = g.inv1(other._T[sx])
        for node, T, pt in zip(other.nodes, other._T, other._point, strict=True):
            self._append(node, Tx @ Tinv @ T, pt, -1, None, np.zeros((g.dof, g.dof)), 0)
        # (stale until the caller's solve: every frame is marked solved, with no graph)
        self.factors = self.factors + other.factors
        self.priors = self.priors + other.priors
        self.bias_params = self.bias_params + other.bias_params
        self.graph_params = []
        self.graph = None
        self.low = None
        self.dirty = True

    def has_tree(self) -> bool:
        """True if frames were added since the last solve."""
        return any(p >= 0 for p in self._tparent)

    def marginalize(self, s: int, factors: list[pg.Factor]) -> None:
        """Remove slot s, keeping what it told about the others: its factors (``factors``,
        every one that references it) and the priors on it, linearized at the current means,
        become one Gaussian prior on its neighbours (Schur complement with its gradient term,
        formed with no frame fixed, so it carries relative information only; if s is the
        anchor, the gauge moves to the first other full frame). Call on a solved component
        (no tree); ValueError if the frame's own information is singular (nothing changed
        then)."""
        node = self.nodes[s]
        touching = [p for p in self.priors if node in p.nodes]
        local = [s]
        for f in factors:
            for nd in (f.parent, f.child):
                if self.slot[nd] not in local:
                    local.append(self.slot[nd])
        for p in touching:
            for nd in p.nodes:
                if self.slot[int(nd)] not in local:
                    local.append(self.slot[int(nd)])
        li = {sl: i for i, sl in enumerate(local)}
        by_node = {self.nodes[sl]: i for sl, i in li.items()}
        rows = [(by_node[f.parent], by_node[f.child], f.kind, f.Z, f.info) for f in factors]
        Tl = np.stack([self._T[sl] for sl in local])
        pl = np.array([self._point[sl] for sl in local], dtype=bool)
        # no node fixed: the prior stays gauge-free (relative), so that fixing any anchor
        # later gives covariances relative to it, as the dense store's re-anchoring does
        graph = SparseGraph.from_factors(
            Tl, pl, rows, anchor=None, priors=[p.remap(by_node) for p in touching]
        )
        Hu, grad, _cost = graph.linear_system()
        H = Hu.toarray()
        H = H + np.triu(H, 1).T
        w0 = int(graph.dims[0])  # Schur complement of the frame's own dims
        Hmm, Hmr = H[:w0, :w0], H[:w0, w0:]
        try:
            np.linalg.cholesky(Hmm)
        except np.linalg.LinAlgError:
            raise ValueError(
                "frame: its information is singular; it cannot be marginalized"
            ) from None
        K = np.linalg.solve(Hmm, np.hstack([Hmr, grad[:w0, None]]))
        Hp = H[w0:, w0:] - Hmr.T @ K[:, :-1]
        gp = grad[w0:] - Hmr.T @ K[:, -1]
        Hp = 0.5 * (Hp + Hp.T)
        W = fg.whitening(Hp)
        new_prior = None
        if W.shape[0]:
            y0 = np.linalg.lstsq(W.T, gp, rcond=None)[0]
            keep = local[1:]
            new_prior = fg.PriorBlock(
                np.array([self.nodes[sl] for sl in keep], dtype=np.int64),
                Tl[1:].copy(),
                pl[1:].copy(),
                np.array([int(graph.dims[i]) for i in range(1, len(local))], dtype=np.int64),
                W,
                y0,
            )
        # -- nothing fails below: change the component --
        self.priors = [p for p in self.priors if node not in p.nodes]
        if new_prior is not None:
            self.priors.append(new_prior)
        if s == self.anchor:
            a = next(sl for sl in range(self.size) if sl != s and not self._point[sl])
            self._reanchor(a)
        order = [sl for sl in range(self.size) if sl != s]
        anchor_node = self.nodes[self.anchor]
        self.nodes = [self.nodes[sl] for sl in order]
        self.slot = {nd: i for i, nd in enumerate(self.nodes)}
        self._T = [self._T[sl] for sl in order]
        self._point = [self._point[sl] for sl in order]
        self._point_arr = np.array([*self._point, False], dtype=bool)
        self.anchor = self.slot[anchor_node]
        self._stacked = None
        self._no_tree()
        self.graph = None
        self.dirty = True

    def _reanchor(self, a: int) -> None:
        """Express every mean (and the priors' linearization points) relative to slot a."""
        g = self.g
        d = g.dim
        Ta_inv = g.inv1(self._T[a])
        Ra = self._T[a][:d, :d].copy()
        self._T = [Ta_inv @ T for T in self._T]
        moved = []
        for p in self.priors:
            W = p.W.copy()
            c = 0
            for k, w in enumerate(p.widths):  # additive point columns: delta_old = R_a delta
                if p.point[k] and w:
                    W[:, c : c + w] = W[:, c : c + w] @ Ra
                c += int(w)
            T0 = np.stack([Ta_inv @ T for T in p.T0])
            moved.append(fg.PriorBlock(p.nodes, T0, p.point, p.widths, W, p.y0))
        self.priors = moved
        self.anchor = a

    def __deepcopy__(self, memo: dict) -> SparseComponent:
        out = SparseComponent.__new__(SparseComponent)
        memo[id(self)] = out
        for k, v in self.__dict__.items():
            out.__dict__[k] = v if k == "g" else None if k == "_view" else _copy.deepcopy(v, memo)
        return out


def _point_terms_se2(Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray, W: np.ndarray):
    """``SparseComponent._terms`` of an SE(2) position-only factor with a (2, 2) whitening W,
    in scalar code: the residual ``W R_Z^T (t - t_Z)`` of the point ``t = R_a^T (t_b - t_a)``
    and its Jacobians (2, 3) in a's right perturbation and b's frozen axes."""
    (a00, a01, ax), (a10, a11, ay), _ = Ta.tolist()
    (b00, b01, bx), (b10, b11, by), _ = Tb.tolist()
    (z00, z01, zx), (z10, z11, zy), _ = Z.tolist()
    (w00, w01), (w10, w11) = W.tolist()
    dx, dy = bx - ax, by - ay
    t0 = a00 * dx + a10 * dy
    t1 = a01 * dx + a11 * dy
    # WR = W R_Z^T
    p00, p01 = w00 * z00 + w01 * z01, w00 * z10 + w01 * z11
    p10, p11 = w10 * z00 + w11 * z01, w10 * z10 + w11 * z11
    # R_a^T R_b
    q00, q01 = a00 * b00 + a10 * b10, a00 * b01 + a10 * b11
    q10, q11 = a01 * b00 + a11 * b10, a01 * b01 + a11 * b11
    e0, e1 = t0 - zx, t1 - zy
    y = np.array([p00 * e0 + p01 * e1, p10 * e0 + p11 * e1])
    Ha = np.array([[-p00, -p01, p00 * t1 - p01 * t0], [-p10, -p11, p10 * t1 - p11 * t0]])
    Hb = np.array(
        [[p00 * q00 + p01 * q10, p00 * q01 + p01 * q11, 0.0],
         [p10 * q00 + p11 * q10, p10 * q01 + p11 * q11, 0.0]]
    )  # fmt: skip
    return y, Ha, Hb


def _whiten_stacked(factors: list[pg.Factor]) -> None:
    """Form the whitening W (``Factor.W``: the transposed Cholesky factor of the information)
    of the factors that came with a covariance and have none yet, one stacked Cholesky per
    shape (the same LAPACK factorization per matrix as ``whitening``: the same W); a stack
    that is not numerically positive definite is left to ``whitening`` one by one."""
    todo: dict[int, list[pg.Factor]] = {}
    for f in factors:
        if f._W is None and f.cov is not None:
            todo.setdefault(f.info.shape[0], []).append(f)
    for fs in todo.values():
        whiten_stacked(fs)


class SparseTransformStore(IncrementalStore, TransformStore):
    """``TransformStore`` on the sparse back end (see the module docstring). Parameters as
    ``TransformStore`` (``window`` and ``history=False`` are refused), and:

    - ``auto_solve=True`` (default): batch mode, the dense store's answers.
    - ``auto_solve=False``: incremental mode. Every relation is merged at once: one between
      two frames already connected (a loop closure) is gated against the current posterior,
      then folded into the last factorization as a low-rank update (``mapping.incremental``),
      which moves the means of every frame, old ones included. ``relation``,
      ``joint_positions`` and ``joint_relations`` are then the exact posterior (means and
      joint covariance, correlations included) of every relation linearized at the current
      linearization points. After ``relinearize_every`` loop closures, or when a frame a loop
      closure touches turned by more than ``relinearize_threshold`` (rad) from its
      linearization point, the component is relinearized at its current means (one
      sparse factorization there; its Gauss-Newton step, not taken, becomes the linear
      model's prior mean, as iSAM2's delta); ``solve()`` runs Gauss-Newton to
      ``tolerance``, the batch optimum. Cost of a loop closure: the elimination-tree paths of
      the frames it touches (restricted solves, cached per factorization) times the low-rank
      rows m (m <= ``relinearize_every`` * D), no solve over the whole map; of a frame added
      or queried O(m) more; of a relinearization: one sparse factorization. A new frame
      costs what batch mode's does.
    """

    def __init__(
        self,
        dim: int | None = None,
        *,
        relinearize_every: int = 64,
        relinearize_threshold: float = 0.1,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("window", 0):
            raise ValueError("window: the sliding window is a dense filter-mode option")
        if kwargs.get("history") is False:
            raise ValueError("history: the sparse back end keeps every relation")
        if not (
            isinstance(relinearize_every, int)
            and not isinstance(relinearize_every, bool)
            and relinearize_every >= 1
        ):
            raise ValueError(f"relinearize_every: must be an int >= 1, got {relinearize_every!r}")
        if not (
            isinstance(relinearize_threshold, float | int)
            and math.isfinite(relinearize_threshold)
            and relinearize_threshold > 0
        ):
            raise ValueError(
                f"relinearize_threshold: must be positive, got {relinearize_threshold!r}"
            )
        kwargs["history"] = True
        super().__init__(dim, **kwargs)
        self.relinearize_every = relinearize_every
        self.relinearize_threshold = float(relinearize_threshold)
        #: calibration parameters: name -> id; per id its value, prior (mean, sigma) and
        #: the component its range-biased relations are in (None: none yet)
        self._calib_ids: dict[str, int] = {}
        self._calib_values: list[float] = []
        self._calib_prior: list[tuple[float, float]] = []
        self._calib_owner: list[SparseComponent | None] = []
        self._range_bias_next: int | None = None  # the calibration of the relation being added
        self._gains_next: tuple[int, int] | None = None  # its odometry gains' calibrations

    # -- calibration parameters ---------------------------------------------------------------
    def add_calibration(self, name: str, sigma: float, mean: float = 0.0) -> None:
        """A scalar calibration parameter ``name`` with the Gaussian prior N(mean, sigma^2)
        (units those of its use: metres for a range bias; ``sigma`` > 0), read by the
        relations added with ``range_bias=name`` (see the module docstring). ValueError for a
        name in use or a bad value (the store unchanged)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"name: a calibration needs a non-empty name, got {name!r}")
        if name in self._calib_ids:
            raise ValueError(f"name: calibration {name!r} exists already")
        for what, v in (("sigma", sigma), ("mean", mean)):
            if isinstance(v, bool) or not isinstance(v, float | int) or not math.isfinite(v):
                raise ValueError(f"{what}: must be a finite number, got {v!r}")
        if not sigma > 0:
            raise ValueError(f"sigma: must be > 0, got {sigma!r}")
        self._calib_ids[name] = len(self._calib_values)
        self._calib_values.append(float(mean))
        self._calib_prior.append((float(mean), float(sigma)))
        self._calib_owner.append(None)

    def calibrations(self) -> list[str]:
        """The calibration parameters' names, in the order they were added."""
        return list(self._calib_ids)

    def calibration(self, name: str) -> tuple[float, float]:
        """(mean, variance) of calibration ``name`` at the batch optimum of everything added
        (its component re-solved first if relations were added since; the prior until a
        relation reads it)."""
        pid = self._calib_id(name, "name")
        comp = self._calib_owner[pid]
        if comp is not None:
            self._solve_component(comp)
        return self._calib_values[pid], self._calib_variance(pid)

    def _calib_id(self, name: Any, what: str) -> int:
        pid = self._calib_ids.get(name) if isinstance(name, str) else None
        if pid is None:
            raise ValueError(f"{what}: no calibration named {name!r} (add_calibration)")
        return pid

    def add_relation(
        self,
        parent: str,
        child: str,
        relation: Any,
        source: str | None = None,
        stamp: float | None = None,
        gate: bool | float | None = None,
        range_bias: str | None = None,
        odometry_gains: tuple[str, str] | None = None,
    ) -> RelationResult:
        """As ``TransformStore.add_relation``; ``range_bias``: the name of a calibration read
        as the range bias of this reading (a position-only relation; batch mode; see the
        module docstring); ``odometry_gains``: the names of the calibrations read as the
        yaw-rate gain and the speed gain of this odometry step (an SE(2) relation with full
        information from a known frame to a new one; batch mode)."""
        if odometry_gains is not None:
            if range_bias is not None:
                raise ValueError("odometry_gains: a relation has a range bias or gains, not both")
            return self._add_gained(parent, child, relation, source, stamp, odometry_gains)
        if range_bias is None:
            return super().add_relation(parent, child, relation, source, stamp, gate)
        pid = self._calib_id(range_bias, "range_bias")
        if not self.auto_solve:
            raise ValueError("range_bias: calibrations are supported in batch mode only")
        _dim, Z, kind, _info, _cov = self._parse_relation_cov(relation, "relation")
        if kind != "point":
            raise ValueError(
                "range_bias: only a position-only relation (a reading of a point) has a range"
            )
        d = Z.shape[0] - 1
        if not float(np.linalg.norm(Z[:d, d])) > 0.0:
            raise ValueError("relation: a range-biased reading needs a non-zero range")
        owner = self._calib_owner[pid]
        known = self._names.get(parent)
        if known is None:
            known = self._names.get(child)
        if owner is not None and (known is None or self._sparse(known) is not owner):
            raise ValueError(
                f"range_bias: calibration {range_bias!r} serves another connected group of frames"
            )
        self._range_bias_next = pid
        try:
            return super().add_relation(parent, child, relation, source, stamp, gate)
        finally:
            self._range_bias_next = None

    def _add_gained(self, parent, child, relation, source, stamp, names) -> RelationResult:
        """``add_relation`` of an odometry step with gains (see :meth:`add_relation`)."""
        if not (isinstance(names, tuple | list) and len(names) == 2):
            raise ValueError(
                f"odometry_gains: need (yaw-rate gain, speed gain) calibration names, got {names!r}"
            )
        pids = (
            self._calib_id(names[0], "odometry_gains"),
            self._calib_id(names[1], "odometry_gains"),
        )
        if pids[0] == pids[1]:
            raise ValueError("odometry_gains: the yaw-rate and the speed gain must differ")
        if not self.auto_solve:
            raise ValueError("odometry_gains: calibrations are supported in batch mode only")
        _dim, Z, kind, _info, _cov = self._parse_relation_cov(relation, "relation")
        if Z.shape[0] != 3 or kind != "full":
            raise ValueError(
                "odometry_gains: only an SE(2) relation with full information (an odometry "
                "step) has gains"
            )
        known = self._names.get(parent)
        if known is None or self._names.get(child) is not None:
            raise ValueError(
                "odometry_gains: the relation must go from a known frame to a new one "
                f"(parent {parent!r} known, child {child!r} new)"
            )
        comp = self._sparse(known)
        for name, pid in zip(names, pids, strict=True):
            owner = self._calib_owner[pid]
            if owner is not None and owner is not comp:
                raise ValueError(
                    f"odometry_gains: calibration {name!r} serves another connected group of frames"
                )
        self._gains_next = pids
        try:
            return super().add_relation(parent, child, relation, source, stamp)
        finally:
            self._gains_next = None

    def _bind_bias(self, comp: SparseComponent, factor: pg.Factor) -> None:
        """Mark an accepted relation's calibrations as read by ``comp``."""
        pids = [factor.bias] if factor.bias is not None else list(factor.gains or ())
        for pid in pids:
            if self._calib_owner[pid] is None:
                self._calib_owner[pid] = comp
                comp.bias_params.append(pid)

    def _is_point_node(self, node: int) -> bool:
        comp = self._node_comp[node]
        return cast(SparseComponent, comp)._point[comp.slot[node]]

    def _sparse(self, node: int) -> SparseComponent:
        """The component of a node (this store's components are all sparse)."""
        return cast(SparseComponent, self._node_comp[node])

    def _group(self) -> pg.Group:
        assert self._g is not None, "the dimension is set by the first relation"
        return self._g

    # -- adding ------------------------------------------------------------------------------
    def _augment_terms(self, g: pg.Group, factor: pg.Factor, new_is_child: bool):
        """As ``TransformStore._augment_terms`` (the same G, N, T_rel), with the single-element
        kernels and the relation's own covariance when it came with one."""
        if factor.kind == "point" and factor.bias is not None:
            # placed at the current bias: the measured point moved back along its ray
            d = g.dim
            Z = factor.Z.copy()
            rng = float(np.linalg.norm(Z[:d, d]))
            u = Z[:d, d] / rng
            Z[:d, d] = u * max(rng - self._calib_values[factor.bias], 0.1 * rng)
            G, N, Trel = super()._augment_terms(g, dataclasses.replace(factor, Z=Z), new_is_child)
            v = Z[:d, :d].T @ u
            N = N.copy()
            N[:d, :d] += self._calib_variance(factor.bias) * np.outer(v, v)
            return G, N, Trel
        if factor.kind == "point":
            return super()._augment_terms(g, factor, new_is_child)
        if factor.gains is not None:
            # placed at the current gains, their variances in the edge's noise
            pg_, pk = factor.gains
            gains = np.array([[self._calib_values[pg_], self._calib_values[pk]]])
            Zc, J = fg.gained_increment(factor.Z[None], gains)
            var = np.diag([self._calib_variance(pg_), self._calib_variance(pk)])
            Sigma = factor.cov if factor.cov is not None else np.linalg.inv(factor.info)
            assert new_is_child
            return g.inverse_adjoint1(Zc[0]), Sigma + J[0] @ var @ J[0].T, Zc[0]
        Z = factor.Z
        Sigma = factor.cov if factor.cov is not None else np.linalg.inv(factor.info)
        if new_is_child:
            return g.inverse_adjoint1(Z), Sigma, Z
        AdZ = g.adjoint1(Z)
        return AdZ, AdZ @ Sigma @ AdZ.T, g.inv1(Z)

    def _calib_variance(self, pid: int) -> float:
        """Calibration pid's current variance (its component's last solve, else its prior)."""
        prior = self._calib_prior[pid][1] ** 2
        owner = self._calib_owner[pid]
        return prior if owner is None else owner.param_variance(pid, prior)

    def _new_component(self, g, parent, child, factor) -> RelationResult:
        factor.bias = self._range_bias_next
        comp = SparseComponent(g)
        _G, N, Trel = self._augment_terms(g, factor, True)
        npar = self._register(parent, cast(Any, comp))
        comp.add_root(npar)
        nchi = self._register(child, cast(Any, comp))
        G0 = np.zeros((g.dof, g.dof))  # the anchor has no perturbation
        comp.add_frame(nchi, Trel.copy(), factor.kind == "point", 0, G0, N)
        factor.parent, factor.child = npar, nchi
        comp.factors.append(factor.fid)
        self._bind_bias(comp, factor)
        return RelationResult(True, "new_component", parent=parent, child=child)

    def _new_frame(self, g, parent, child, npar, nchi, factor) -> RelationResult:
        factor.bias = self._range_bias_next
        factor.gains = self._gains_next
        new_is_child = nchi is None
        known = npar if new_is_child else nchi
        comp = self._sparse(known)
        G, N, Trel = self._augment_terms(g, factor, new_is_child)
        sk = comp.slot[known]
        node = self._register(child if new_is_child else parent, cast(Any, comp))
        comp.add_frame(node, comp._T[sk] @ Trel, factor.kind == "point", sk, G, N)
        factor.parent, factor.child = (known, node) if new_is_child else (node, known)
        comp.factors.append(factor.fid)
        self._bind_bias(comp, factor)
        return RelationResult(True, "new_frame", parent=parent, child=child)

    def _join(self, parent, child, npar, nchi, factor) -> RelationResult:
        c1, c2 = self._sparse(npar), self._sparse(nchi)
        self._solve_component(c1)
        self._solve_component(c2)
        c1.fold_deltas()  # incremental mode: start the merged solve from the current means
        c2.fold_deltas()
        g = c1.g
        _G, _N, Trel = self._augment_terms(g, factor, True)
        sk, sx = c1.slot[npar], c2.slot[nchi]
        c1.absorb(c2, c1._T[sk] @ Trel, sx)
        for node in c2.nodes:
            self._node_comp[node] = cast(Any, c1)
        for pid in c2.bias_params:
            self._calib_owner[pid] = c1
        factor.parent, factor.child = npar, nchi
        c1.factors.append(factor.fid)
        self._factors[factor.fid] = factor  # the solve below reads it
        self._solve_component(c1)
        return RelationResult(True, "joined", parent=parent, child=child)

    def _update(self, parent, child, npar, nchi, factor, prob) -> RelationResult:
        comp = self._sparse(npar)
        sa, sb = comp.slot[npar], comp.slot[nchi]
        thr = math.nan if prob is None else self._gate_threshold(prob, factor.rank)
        if not self.auto_solve:
            accepted, d2 = self._fold(comp, npar, nchi, factor, thr)
            return RelationResult(
                accepted, "update" if accepted else "rejected", None if accepted else "gate",
                d2, factor.rank, thr, parent=parent, child=child,
            )  # fmt: skip
        factor.bias = pid = self._range_bias_next
        if pid is None:
            d2, dof = comp.innovation(factor, sa, sb)
        else:
            d2, dof = comp.biased_innovation(
                factor, sa, sb, self._calib_values[pid], self._calib_prior[pid][1] ** 2
            )
        if prob is not None and not d2 <= thr:
            return RelationResult(
                False, "rejected", "gate", d2, dof, thr, parent=parent, child=child
            )
        factor.parent, factor.child = npar, nchi
        comp.factors.append(factor.fid)
        comp.dirty = True
        self._bind_bias(comp, factor)
        return RelationResult(True, "update", None, d2, dof, thr, parent=parent, child=child)

    # -- queries -----------------------------------------------------------------------------
    def _solve_component(self, comp, tolerance=None, iterations=None):
        if not comp.dirty:
            return None
        comp.fold_deltas()
        factors = [self._factors[f] for f in comp.factors]
        cap = self.max_iterations if iterations is None else iterations
        tol = self.tolerance if tolerance is None else tolerance
        if not comp.bias_params:
            return comp.solve(factors, cap, tol)
        pids = comp.bias_params
        values = np.array([self._calib_values[p] for p in pids])
        prior = np.array([self._calib_prior[p] for p in pids])
        report = comp.solve(factors, cap, tol, calibrations=(values, prior))
        assert comp.graph is not None
        for p, v in zip(pids, comp.graph.params, strict=True):
            self._calib_values[p] = float(v)
        return report

    def solve(self) -> list[pg.SolveReport]:
        """Batch Gauss-Newton to convergence on every component changed since its last solve
        (incremental mode: on every component with relations folded in or frames added since
        its last factorization); one report per component solved."""
        if not self.auto_solve:
            for c in self._components():
                sc = cast(SparseComponent, c)
                if sc.low is not None or sc.has_tree() or not sc.converged:
                    sc.dirty = True
        return super().solve()

    def relation(self, a: str, b: str):
        na, nb = self._node(a, "a"), self._node(b, "b")
        g = self._group()
        if na == nb:
            return self._make_ut(np.eye(g.n), np.zeros((g.dof, g.dof)))
        comp = self._sparse(na)
        if comp is not self._sparse(nb):
            raise NotConnectedError(
                f"frames {a!r} and {b!r} are not connected (no relation links them)"
            )
        sa, sb = comp.slot[na], comp.slot[nb]
        if comp._point[sa]:
            raise ValueError(
                f"a: frame {a!r} is position-only (no orientation): relations from it are undefined"
            )
        self._solve_component(comp)
        Ta, Tb = comp.mean(sa), comp.mean(sb)
        if g.dim == 2:  # scalar code for the mean, A and a point's information
            mean, A, (c, s, tx, ty) = se2_relative(Ta, Tb)
            C = comp.relative_cov(sa, sb, A)
            if not comp._point[sb]:
                return ut_internal(2, None, C, mean=mean)
            got = se2_point_result(C, c, s, tx, ty)
            if got is not None:
                return got
        Tab = g.inv1(Ta) @ Tb
        A = g.adjoint1(g.inv1(Tab))
        return relation_result(g.dim, g, Tab, comp.relative_cov(sa, sb, A), comp._point[sb])

    def joint_relations(self, a: str, frames: list[str]) -> tuple[list[Any], np.ndarray]:
        """As ``TransformStore.joint_relations`` (the same errors and stacking), from this
        back end's joint covariance."""
        nodes, na, comp = self._joint_relations_args(a, frames)
        self._solve_component(comp)
        slots = [comp.slot[na]] + [comp.slot[nd] for nd in nodes]
        poses = [comp.pose(s) for s in slots[1:]]
        P = comp.joint_cov(slots)
        return joint_relation_errors(
            self._group(), comp.pose(slots[0]), poses, comp.point[slots[1:]], P
        )

    def joint_positions(self, frames: Any, reference: str) -> tuple[np.ndarray, np.ndarray]:
        frames, nodes, nr, _comp = self._joint_positions_args(frames, reference)
        comp = self._sparse(nr)
        self._solve_component(comp)
        g = self._group()
        d, D = g.dim, g.dof
        k = len(frames)
        if k == 0:
            return np.zeros((0, d)), np.zeros((0, 0))
        slots = [comp.slot[nd] for nd in nodes]
        sr = comp.slot[nr]
        T = np.stack([comp.mean(s) for s in slots])
        mean, Ji, Jr = fg.relative_positions(T, T[:, :d, :d], comp.mean(sr))
        J = np.zeros((k * d, (k + 1) * D))
        for i in range(k):
            J[i * d : (i + 1) * d, i * D : i * D + d] = Ji[i]
            J[i * d : (i + 1) * d, k * D :] = Jr[i]
        cov = J @ comp.joint_cov([*slots, sr]) @ J.T
        cov += cov.T
        cov *= 0.5
        return mean, cov

    def mean_poses(self, reference: str) -> dict[str, np.ndarray]:
        """The mean pose (homogeneous, n x n) of every frame connected to ``reference``, in
        ``reference``'s frame, without covariances: O(frames), no solve (a component with
        relations not yet solved in batch mode is solved first)."""
        nr = self._node(reference, "reference")
        comp = self._sparse(nr)
        if comp._point[comp.slot[nr]]:
            raise ValueError(f"reference: frame {reference!r} is position-only (no axes)")
        self._solve_component(comp)
        g = self._group()
        T = comp.current_means()
        Tr_inv = g.inv1(T[comp.slot[nr]])
        return {self._node_name[nd]: Tr_inv @ T[s] for s, nd in enumerate(comp.nodes)}

    # -- moving and removing frames --------------------------------------------------------
    def advance(self, frame, motion, stamp=None, keep_as=None) -> None:
        """As ``TransformStore.advance``: the frame moves (new pose = old pose o motion); the
        old pose is kept as ``keep_as``, or marginalized (:meth:`marginalize`). The frame keeps
        its place in ``frames()``."""
        if keep_as is not None:
            super().advance(frame, motion, stamp=stamp, keep_as=keep_as)
            return
        self._node(frame, "frame")
        order = list(self._names)
        old = f"{_MOVED_PREFIX}{frame}"
        super().advance(frame, motion, stamp=stamp, keep_as=old)
        self.marginalize(old)
        place = order.index(frame)
        names = [n for n in self._names if n != frame]
        names.insert(place, frame)
        self._names = {n: self._names[n] for n in names}

    def marginalize(self, frame: str) -> None:
        """Remove a frame, keeping what it told about the others: its relations become one
        Gaussian prior on its neighbours, linearized at the batch optimum (a component with
        relations added since its last solve is solved first). Later solves relinearize every
        relation but that prior (the dense store instead keeps the whole map as the prior)."""
        node = self._node(frame, "frame")
        comp = self._sparse(node)
        if self._calib_ids and any(
            (self._factors[fid].bias is not None or self._factors[fid].gains is not None)
            and node in (self._factors[fid].parent, self._factors[fid].child)
            for fid in comp.factors
        ):
            raise ValueError(
                f"frame: {frame!r} is read by calibrated (range-biased or odometry-gain) "
                "relations; marginalizing it is not supported"
            )
        if comp.size > 1:
            if comp.dirty or comp.has_tree() or comp.low is not None:
                comp.dirty = True
                self._solve_component(comp)
            fids = [
                fid
                for fid in comp.factors
                if node in (self._factors[fid].parent, self._factors[fid].child)
            ]
            comp.marginalize(comp.slot[node], [self._factors[f] for f in fids])
            gone = set(fids)
            comp.factors = [f for f in comp.factors if f not in gone]
            for fid in gone:
                del self._factors[fid]
        del self._names[frame]
        del self._node_name[node]
        del self._node_comp[node]
        if comp.size > 1:
            self._solve_component(comp)

    def remove_frame(self, frame: str) -> None:
        """Same as :meth:`marginalize`."""
        self.marginalize(frame)

    def flush_window(self) -> None:
        return None

    # -- state and map files ----------------------------------------------------------------
    def state(self, copy: bool = True) -> SparseStoreState:  # type: ignore[override]
        """The complete state of the store (``store_state.SparseStoreState``: settings,
        frames, factors and per component its linearization points, tree, priors, where its
        factorization was formed and the low-rank part): :meth:`from_state` of it gives a
        store that answers every query, and goes on, bit for bit as this one. ``copy=False``:
        views of the arrays the store holds whole (for writing out; valid until the store
        next changes). Cost O(frames + factors + low-rank rows + calibrations), no
        covariance. Calibration parameters are kept with their values, priors and the
        component that reads them, each calibrated relation with the ids it reads."""
        comps = self._components()
        cid = {id(c): i for i, c in enumerate(comps)}
        own = (lambda a: a.copy()) if copy else (lambda a: a)
        return SparseStoreState(
            settings=self.settings(),
            relinearize_every=self.relinearize_every,
            relinearize_threshold=self.relinearize_threshold,
            dim=self._dim,
            next_node=self._next_node,
            next_factor=self._next_factor,
            frames=[
                FrameState(
                    name, node, cid[id(self._node_comp[node])], self._node_comp[node].slot[node]
                )
                for name, node in self._names.items()
            ],
            components=[component_state(c, copy) for c in comps],
            factors=[
                FactorState(
                    f.fid,
                    f.parent,
                    f.child,
                    f.kind,
                    own(f.Z),
                    own(f.info),
                    f.source,
                    f.stamp,
                    f.bias,
                    f.gains,
                )
                for f in self._factors.values()
            ],
            calibrations=[
                CalibrationState(
                    name,
                    self._calib_values[pid],
                    *self._calib_prior[pid],
                    None if (o := self._calib_owner[pid]) is None else cid[id(o)],
                )
                for name, pid in self._calib_ids.items()
            ],
        )

    @classmethod
    def from_state(cls, state: Any) -> Any:
        """The store whose :meth:`state` is ``state`` (arrays copied in): its factorizations
        formed again where they were. ValueError naming the first defect when ``state`` is
        not one a sparse store can have (a dense ``StoreState`` included): settings, ids,
        frame names, shapes, finite values, rigid poses, factors on their frames, the
        calibrations (names, finite values, positive prior sigmas, ids the relations and
        components name, the component that reads each), the checks of ``sparse_snapshot``
        (positive definite information, consistent low-rank part)."""
        if not isinstance(state, SparseStoreState):
            raise ValueError(
                "state: not a SparseTransformStore state (a TransformStore's state is read by "
                "TransformStore.from_state)"
            )
        s = state.settings
        dim = state.dim
        if s.dim not in (None, 2, 3) or dim not in (None, 2, 3) or (s.dim and s.dim != dim):
            raise ValueError(f"dimension {dim!r}")
        try:
            store = cls(
                **dataclasses.asdict(s), relinearize_every=state.relinearize_every,
                relinearize_threshold=state.relinearize_threshold,
            )  # fmt: skip
        except (ValueError, TypeError) as exc:
            raise ValueError(f"settings: {exc}") from None
        store._restore_counters(state, dim)
        store._restore_sparse(state)
        return store

    def _restore_calibrations(self, calibrations: list[CalibrationState]) -> None:
        """The calibration parameters of :meth:`from_state` (checked; owners set later)."""
        for pid, c in enumerate(calibrations):
            what = f"calibration {pid}"
            if not isinstance(c, CalibrationState):
                raise ValueError(f"{what}: not a CalibrationState")
            if not isinstance(c.name, str) or not c.name:
                raise ValueError(f"{what}: name {c.name!r}")
            if c.name in self._calib_ids:
                raise ValueError(f"{what}: name {c.name!r} repeated")
            for key in ("value", "prior_mean", "prior_sigma"):
                v = getattr(c, key)
                if type(v) is not float or not math.isfinite(v):
                    raise ValueError(f"{what} ({c.name!r}): {key} {v!r} is not a finite number")
            if not c.prior_sigma > 0:
                raise ValueError(f"{what} ({c.name!r}): prior_sigma {c.prior_sigma!r} is not > 0")
            self._calib_ids[c.name] = pid
            self._calib_values.append(c.value)
            self._calib_prior.append((c.prior_mean, c.prior_sigma))
            self._calib_owner.append(None)

    def _restore_binding(self, f: FactorState) -> None:
        """A restored factor's calibration ids (checked against the calibrations)."""
        what = f"factor {f.fid}"
        count = len(self._calib_values)
        factor = self._factors[f.fid]
        if f.bias is not None:
            if type(f.bias) is not int or not 0 <= f.bias < count:
                raise ValueError(f"{what}: range bias {f.bias!r}: unknown calibration id")
            if f.kind != "point" or f.gains is not None:
                raise ValueError(f"{what}: a range bias on a relation that is not a reading")
            factor.bias = f.bias
        if f.gains is not None:
            gains = f.gains
            if not (
                isinstance(gains, tuple)
                and len(gains) == 2
                and all(type(p) is int and 0 <= p < count for p in gains)
            ):
                raise ValueError(f"{what}: odometry gains {gains!r}: unknown calibration ids")
            if gains[0] == gains[1]:
                raise ValueError(f"{what}: odometry gains {gains!r}: the same calibration twice")
            if f.kind != "full" or self._dim != 2:
                raise ValueError(f"{what}: odometry gains on a relation that is not an SE(2) step")
            factor.gains = (gains[0], gains[1])

    def _restore_sparse(self, state: SparseStoreState) -> None:
        """The calibrations, factors, components and frames of :meth:`from_state`
        (checked)."""
        self._restore_calibrations(list(state.calibrations))
        for f in state.factors:
            if type(f.fid) is not int or not 0 <= f.fid < state.next_factor:
                raise ValueError(f"factor id {f.fid!r}")
            if f.fid in self._factors:
                raise ValueError(f"factor {f.fid}: repeated")
            self._restore_factor(f)
            check_poses(self._factors[f.fid].Z[None], f"factor {f.fid} measurement")
            self._restore_binding(f)
        g = self._g
        comps: list[SparseComponent] = []
        rows = self.relinearize_every * (g.dof if g is not None else 0)
        owner: dict[int, int] = {}
        for i, c in enumerate(state.components):
            assert g is not None  # from_state refuses components without a dimension
            comp = SparseComponent(g)
            restore_component(comp, c, self._factors, rows, f"component {i}", self._calib_prior)
            for fid in comp.factors:
                if owner.setdefault(fid, i) != i:
                    raise ValueError(f"factor {fid}: in two components")
            comps.append(comp)
        for fr in state.frames:
            if not isinstance(fr.node, int) or not 0 <= fr.node < state.next_node:
                raise ValueError(f"frame {fr.name!r}: node {fr.node!r}")
        self._restore_frames(state.frames, cast(Any, comps))
        if set(self._factors) != set(owner):
            raise ValueError("factors that no component holds")
        for pid, c in enumerate(state.calibrations):
            k = c.component
            holder = next((i for i, comp in enumerate(comps) if pid in comp.bias_params), None)
            if k is not None and (type(k) is not int or not 0 <= k < len(comps)):
                raise ValueError(f"calibration {pid} ({c.name!r}): component {k!r}")
            if k != holder:
                raise ValueError(
                    f"calibration {pid} ({c.name!r}): component {k!r}, but "
                    + ("no component reads it" if holder is None else f"component {holder} does")
                )
            self._calib_owner[pid] = None if k is None else comps[k]

    def save(self, path: str) -> None:
        """Write the store to an SQLite map file (atomic, ``mapping.persistence``, from
        :meth:`state`; no covariance is formed): :meth:`load` gives the same store back."""
        persistence.save_store(self, path)

    @classmethod
    def load(cls, path: str) -> SparseTransformStore:
        """Read a map file :meth:`save` wrote (ValueError naming the file and the defect for
        anything else, a dense store's file included; ``persistence.load_store`` reads
        either kind)."""
        return persistence.load_store(path, kind=cls)

    def copy(self) -> SparseTransformStore:
        """An independent copy (frames, relations, map, the last solve's factorization)."""
        memo: dict[int, Any] = {}
        if self._g is not None:
            memo[id(self._g)] = self._g
        return _copy.deepcopy(self, memo)


persistence.register_store_class(SparseTransformStore, persistence.SPARSE_FORMAT)
