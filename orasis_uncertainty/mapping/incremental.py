"""Loop closures folded into a kept sparse factorization as a low-rank update (the sparse
store's incremental mode).

The linear model, at the linearization point ``x_bar`` (the frames' means when the component
was last factorized, and for frames added since, chained from it through the relation that
introduced them):

- the prior ``delta ~ N(mu0, S0)``: ``S0`` is the covariance of the last factorization's
  frames (``H0^-1``, kept as a sparse LDL^T) with the frames added since hanging from them as
  a tree (``delta_t = G_t delta_parent + noise(Ne_t)``); ``mu0`` is the Gauss-Newton step of
  that factorization, not taken (``-H0^-1 g0``; zero after a solve to convergence; a tree
  frame's is ``G_t`` times its parent's);
- the loop closures since (relations between frames already connected), each linearized at
  ``x_bar``: whitened residual ``y_i + V_i delta``, ``V_i`` a few rows on two frames.

Its posterior, by the Woodbury identity with ``C = I + V S0 V^T`` (m x m, m = the rows of the
loop closures folded in, at most ``capacity``), is exact for this model:

- mean ``mu = mu0 - S0 V^T C^-1 (y + V mu0)``;
- covariance ``S = S0 - (S0 V^T) C^-1 (S0 V^T)^T``.

The state is ``Z = S0 V^T`` (one row block per frame; for the factorized frames the columns
are ``H0^-1`` times the loop closures' Jacobians carried up the tree, kept as their forward
halves on the elimination-tree paths they reach, a frame's rows formed when read: see
``LowRankUpdate``), ``C`` and ``w = C^-1 (y + V mu0)``. A frame's mean and a pair's joint
covariance are then O(m) from its rows of Z plus the prior's block (the
selected inverse of the sparse solver and the tree), never a dense N x N matrix. The
component moves its linearization points to the current means and refactorizes there (its
Gauss-Newton step the new ``mu0``) when the low-rank part is full or the linearization no
longer describes the map (see ``SparseTransformStore``).

Conventions: perturbations as the store's (D dims per frame; right perturbation of a pose;
a point frame's position perturbation in its frozen axes, its rotation dims zero). The
factorized frames' rows of Z are kept in the sparse graph's coordinates (``embed`` maps them
to the store's).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.linalg.blas import dger as _ger  # type: ignore[import-untyped]

from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping.sparse_solver import SparseGraph
from orasis_uncertainty.mapping.store_core import chi2_threshold

__all__ = [
    "IncrementalComponent",
    "IncrementalStore",
    "LowRankUpdate",
    "TreeView",
    "inverse_cholesky",
]

#: a loop closure that turns a frame it touches by more than this fraction of
#: ``relinearize_threshold``, or whose innovation is outside this probability of its
#: chi-square distribution, has every frame's rotation checked against the threshold (the
#: frames between the ends of a loop move most, and their moves add up over loop closures)
MOVED_FRACTION = 0.1
SURPRISE_PROBABILITY = 0.95

#: a loop closure's forward half on the factorized frames (see ``LowRankUpdate._forward``):
#: ``(its first column in F, its width r, the elimination-tree paths where it is nonzero)``
Forward = tuple[int, int, list[np.ndarray]]
#: a new loop closure's column of ``S0 V^T``: its forward half, and the tree frames' rows
#: (slot -> (D, r))
Columns = tuple[Forward, dict[int, np.ndarray]]


def inverse_cholesky(S: np.ndarray) -> np.ndarray:
    """``L^-1`` for the Cholesky factor L of a symmetric positive definite S (lower
    triangular; (2, 2) in scalar code); LinAlgError if S is not positive definite."""
    if S.shape[0] != 2:
        return np.linalg.inv(np.linalg.cholesky(S))
    (s00, s01), (_s10, s11) = S.tolist()
    if not s00 > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l00 = math.sqrt(s00)
    l10 = s01 / l00
    d = s11 - l10 * l10
    if not d > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l11 = math.sqrt(d)
    return np.array([[1.0 / l00, 0.0], [-l10 / (l00 * l11), 1.0 / l11]])


class TreeView:
    """What the low-rank update reads of a component (lists indexed by frame slot, shared,
    not copied): ``parents`` (-1: factorized), the edge Jacobian ``G`` and edge noise ``Ne``
    of a tree frame; ``solved(s)``: a factorized slot's graph columns and embedding
    ``(offset, width, E (D, width))``; ``graph``: the kept ``SparseGraph`` (None: not
    factorized yet), whose ``node_solution(s)`` gives ``(R, Y)`` of a factorized slot
    (``H0^-1[i, j] = Y_i^T D^-1 Y_j`` over common rows R), ``pivots_inverse()`` ``D^-1`` and
    ``back_substitute(f)`` ``H0^-1 b`` from its forward half f; ``path_maps(x, path,
    maps)`` (None: not available): for a tree frame x and its tree ancestors ``path`` (x
    first, up to its factorized root r, excluded), ``(Phi, M, point)``: the stacks (k, D, D)
    of the maps ``Phi_t`` from r's perturbation to t's, and of ``M_t`` with S0's tree part of
    (t, x) ``= M_t Phi_x^T`` (``point``: x is a point frame, whose M is its own tree noise:
    that part is ``M_x`` itself); ``maps`` keeps each frame's until the next
    factorization."""

    def __init__(
        self,
        parents: list[int],
        G: list,
        Ne: list,
        solved: Callable[[int], tuple[int, int, np.ndarray]],
        graph: SparseGraph | None,
        path_maps: Callable[[int, list[int], dict], tuple[np.ndarray, np.ndarray, bool]]
        | None = None,
    ) -> None:
        self.parents = parents
        self.G = G
        self.Ne = Ne
        self.solved = solved
        self.graph = graph
        self.graph_size = 0 if graph is None else graph.size
        self.path_maps = path_maps
        self.maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        #: a tree frame's path, root and ``path_maps`` (kept as ``maps``)
        self.paths: dict[int, tuple[list[int], int, np.ndarray, np.ndarray, bool]] = {}
        #: a frame's prior covariance block (D, D) (S0's, the store keeps it here)
        self.diag: dict[int, np.ndarray] = {}

    def tree_path(self, x: int) -> tuple[list[int], int]:
        """Tree frame x and its tree ancestors (x first), and their factorized root."""
        parents = self.parents
        path = [x]
        r = parents[x]
        while parents[r] >= 0:
            path.append(r)
            r = parents[r]
        return path, r

    def parent(self, s: int) -> int:
        return self.parents[s]


class LowRankUpdate:
    """``Z = S0 V^T``, ``C``, ``y`` and ``w = C^-1 y`` of the loop closures folded in since
    the last factorization (see the module docstring). ``capacity``: rows of V kept at most;
    ``prior_step``: the prior mean ``mu0`` of the factorized frames (graph coordinates: the
    Gauss-Newton step of the last factorization, not taken; None: zero).

    The factorized frames' rows of Z are not kept whole: with ``H0 = P (I + L) D (I + L)^T
    P^T``, a loop closure keeps its forward half ``F_i = D^-1 (I + L)^-1 P^T V_i^T`` (nonzero
    only on the elimination-tree paths of the two frames it reaches, from their cached
    restricted solves ``Y``), and a frame's rows are ``Y_s^T F`` over its own path, computed
    when first read and extended as loop closures arrive (the posterior mean of all of them,
    ``Z w``, is one back substitution of ``F w``). A loop closure then costs what its two
    frames' paths cost, not a solve over the whole map."""

    def __init__(
        self, dof: int, graph_size: int, capacity: int, prior_step: np.ndarray | None = None
    ) -> None:
        self.D = dof
        self.capacity = int(capacity)
        self.mu0g = np.zeros(graph_size) if prior_step is None else prior_step
        self.mu0t: dict[int, np.ndarray] = {}  # tree slot -> its prior mean (D,)
        self.m = 0
        # the forward halves F (eliminated order), one column per loop-closure row; the
        # columns past m are zero (a new loop closure's are formed there before it is folded
        # in; the last dof columns hold one that does not fit, until the relinearization)
        self.F = np.zeros((graph_size, self.capacity + dof))
        self._zg: dict[int, list] = {}  # factorized slot -> [columns done, Z rows (w, cap)]
        self._seeded: list[int] = []  # slots whose rows of the column being formed are kept
        self._path_at: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.Zt: dict[int, np.ndarray] = {}  # tree slot -> (D, capacity)
        self.C = np.zeros((self.capacity, self.capacity))
        self.y = np.zeros(self.capacity)
        self.w = np.zeros(0)
        self.rows: list[tuple[int, int, np.ndarray, np.ndarray, int]] = []  # (sa, sb, Ha, Hb, row0)
        self._cinv = np.zeros((self.capacity, self.capacity))  # C^-1 in [:m, :m]
        # a frame's rows of Z and its posterior delta at the current m (slot -> (m, value))
        self._rows_at: dict[int, tuple[int, np.ndarray | None]] = {}
        self._delta_at: dict[int, tuple[int, np.ndarray]] = {}

    @property
    def Cinv(self) -> np.ndarray:  # noqa: N802 (C^-1, named as in the docs)
        """``C^-1`` (m, m), kept by bordered updates as loop closures arrive (a view: it
        changes with the next loop closure)."""
        return self._cinv[: self.m, : self.m]

    @Cinv.setter
    def Cinv(self, value: np.ndarray) -> None:  # noqa: N802
        k = value.shape[0]
        self._cinv[:k, :k] = value

    # -- rows of Z ------------------------------------------------------------------------
    def u(self, tree: TreeView, s: int) -> np.ndarray | None:
        """Frame s's rows of ``Z`` (D, m): ``S0[s, :] V^T``; None where they are zero (the
        anchor); kept until the next loop closure."""
        m = self.m
        got = self._rows_at.get(s)
        if got is not None and got[0] == m:
            return got[1]
        out: np.ndarray | None
        if tree.parent(s) >= 0:
            z = self.Zt.get(s)
            out = None if z is None else z[:, :m]
        else:
            _off, w, E = tree.solved(s)
            out = E @ self.graph_rows(tree, s) if w else None
        self._rows_at[s] = (m, out)
        return out

    def graph_rows(self, tree: TreeView, s: int) -> np.ndarray:
        """Factorized slot s's rows of Z in graph coordinates (w, m): ``Y_s^T F`` over its
        elimination-tree path, the columns not computed yet added to the cached ones."""
        m = self.m
        got = self._zg.get(s)
        if got is None:
            w = tree.solved(s)[1]
            got = self._zg[s] = [0, np.zeros((w, self.capacity))]
        done, rows = got
        if done < m:
            assert tree.graph is not None  # a factorized frame has a graph
            R, Y = tree.graph.node_solution(s)
            # (einsum: each entry summed in the same order however the columns are chunked,
            # so the rows do not depend on when they were read; a loaded map's are the same)
            rows[:, done:m] = np.einsum("ki,kj->ij", Y, self.F[R, done:m])
            got[0] = m
        return rows[:, :m]

    def prior_delta(self, tree: TreeView, s: int) -> np.ndarray:
        """Frame s's prior mean ``mu0`` (D,): ``G_s`` times its parent's for a tree frame."""
        if tree.parent(s) >= 0:
            got = self.mu0t.get(s)
            return np.zeros(self.D) if got is None else got
        off, w, E = tree.solved(s)
        return E @ self.mu0g[off : off + w] if w else np.zeros(self.D)

    def new_frame(self, tree: TreeView, s: int) -> None:
        """A tree frame s just added: no loop closure touches it yet, so its rows are
        ``G_s`` times its parent's (and so is its prior mean)."""
        self.mu0t[s] = tree.G[s] @ self.prior_delta(tree, tree.parent(s))
        if self.m == 0:
            return
        up = self.u(tree, tree.parent(s))
        if up is None:
            return
        z = np.zeros((self.D, self.capacity))
        z[:, : self.m] = tree.G[s] @ up
        self.Zt[s] = z

    def delta(self, tree: TreeView, s: int) -> np.ndarray:
        """The posterior mean of frame s's perturbation from ``x_bar`` (D,):
        ``mu0 - Z C^-1 (y + V mu0)``; kept until the next loop closure (read-only)."""
        m = self.m
        got = self._delta_at.get(s)
        if got is not None and got[0] == m:
            return got[1]
        u = self.u(tree, s) if m else None
        mu0 = self.prior_delta(tree, s)
        out = mu0 if u is None else mu0 - u @ self.w
        self._delta_at[s] = (m, out)
        return out

    def correction(self, tree: TreeView, a: int, b: int) -> np.ndarray:
        """``(S0 V^T)_a C^-1 (S0 V^T)_b^T`` (D, D): what the loop closures took from the
        prior's block (a, b)."""
        ua = self.u(tree, a) if self.m else None
        ub = ua if a == b else self.u(tree, b) if self.m else None
        if ua is None or ub is None:
            return np.zeros((self.D, self.D))
        return ua @ (self.Cinv @ ub.T)

    # -- adding a loop closure --------------------------------------------------------------
    def columns(
        self, tree: TreeView, tree_slots: list[int], sa: int, sb: int, Ha: np.ndarray,
        Hb: np.ndarray,
    ) -> Columns:  # fmt: skip
        """``S0 V_i^T`` for a new loop closure on slots (sa, sb) with Jacobians (r, D): the
        factorized frames' part as its forward half ``F_i`` (eliminated order, nonzero only on
        the elimination-tree paths of the factorized frames it reaches), and the tree frames'
        rows (D, r) each. The forward half is formed in F's zero columns past m (the last
        ``dof`` ones if it does not fit): :meth:`fold` keeps it there, :meth:`discard` drops
        it.

        Up the tree: ``a_t`` = the Jacobians' transposes carried from each touched frame to
        its tree ancestors (``a_parent += G_t^T a_t``), then onto the factorized roots, where
        ``H0^-1`` applies; down the tree: ``z_t = G_t z_parent + Ne_t a_t``. Cost: the paths
        of the factorized frames reached, plus one small product per tree frame."""
        r = Ha.shape[0]
        col0 = self.m if self.m + r <= self.capacity else self.capacity
        self._seeded = []
        one = self._one_tree_frame(tree, sa, sb, Ha, Hb)
        if one is not None:
            return self._columns_one(tree, tree_slots, one, r, col0)
        acc = self._accumulated(tree, sa, sb, Ha, Hb)
        fwd = self._forward(tree, acc, r, col0)
        parents, Gs, Nes = tree.parents, tree.G, tree.Ne
        zt: dict[int, np.ndarray] = {}
        try:
            for t in tree_slots:  # parents before children
                p = parents[t]
                zp = zt.get(p)
                if zp is None:  # a factorized parent
                    zp = zt[p] = self._new_rows(tree, p, fwd, r)
                a = acc.get(t)
                zt[t] = Gs[t] @ zp if a is None else Gs[t] @ zp + Nes[t] @ a
        except BaseException:
            self.discard(fwd)
            raise
        for s in [s for s in zt if parents[s] < 0]:
            del zt[s]
        return fwd, zt

    @staticmethod
    def _one_tree_frame(
        tree: TreeView, sa: int, sb: int, Ha: np.ndarray, Hb: np.ndarray
    ) -> tuple[int, np.ndarray, list[int], np.ndarray, np.ndarray, dict[int, np.ndarray]] | None:
        """For a loop closure that touches one tree frame x (the other frame factorized):
        ``(x, H_x, path, Phi, tree part, acc)`` (see ``TreeView.path_maps``; Phi over the
        path, the tree part ``M_t Phi_x^T H_x^T`` (k, D, r) of S0's rows of the path times
        ``H_x^T``, acc the Jacobians' transposes on the factorized frames, x's carried to its
        root as ``Phi_x^T H_x^T``); None otherwise (or without ``path_maps``)."""
        if tree.path_maps is None:
            return None
        ta, tb = tree.parents[sa] >= 0, tree.parents[sb] >= 0
        if ta == tb:
            return None
        x, Hx, y, Hy = (sa, Ha, sb, Hb) if ta else (sb, Hb, sa, Ha)
        got = tree.paths.get(x)
        if got is None:
            path, root = tree.tree_path(x)
            got = tree.paths[x] = (path, root, *tree.path_maps(x, path, tree.maps))
        path, root, Phi, M, point = got
        Ht = Hx.T
        carried = Phi[0].T @ Ht
        noise = M @ carried  # (k, D, r)
        if point:
            noise[0] = M[0] @ Ht
        acc = {y: Hy.T.copy()}
        acc[root] = acc[root] + carried if root in acc else carried
        return x, Hx, path, Phi, noise, acc

    def _columns_one(
        self, tree: TreeView, tree_slots: list[int], one: tuple, r: int, col0: int
    ) -> Columns:
        """:meth:`columns` of a loop closure that touches one tree frame x: the frames on
        x's tree path in one batch, ``z_t = Phi_t z_root + M_t Phi_x^T H_x^T`` (S0's block of
        t and x, the root's rows from the forward half), the other tree frames down the tree
        (``z_t = G_t z_parent``: no Jacobian reaches them)."""
        _x, _Hx, path, Phi, noise, acc = one
        fwd = self._forward(tree, acc, r, col0)
        try:
            root = tree.parents[path[-1]]
            zr = self._new_rows(tree, root, fwd, r)
            Zp = Phi @ zr
            Zp += noise
            zt: dict[int, np.ndarray] = dict(zip(path, Zp, strict=True))
            parents, Gs = tree.parents, tree.G
            roots: dict[int, np.ndarray] = {root: zr}
            for t in tree_slots:  # parents before children
                if t in zt:
                    continue
                p = parents[t]
                zp = zt.get(p)
                if zp is None:
                    zp = roots.get(p)
                    if zp is None:  # another factorized parent
                        zp = roots[p] = self._new_rows(tree, p, fwd, r)
                zt[t] = Gs[t] @ zp
        except BaseException:
            self.discard(fwd)
            raise
        return fwd, zt

    def _carried(
        self, tree: TreeView, sa: int, sb: int, Ha: np.ndarray, Hb: np.ndarray
    ) -> dict[int, np.ndarray]:
        """The Jacobians' transposes on the factorized frames, as :meth:`columns` forms
        them (the same numbers: a map file's load forms the forward halves again)."""
        one = self._one_tree_frame(tree, sa, sb, Ha, Hb)
        return one[5] if one is not None else self._accumulated(tree, sa, sb, Ha, Hb)

    def _forward(self, tree: TreeView, acc: dict[int, np.ndarray], r: int, col0: int) -> Forward:
        """``D^-1 (I + L)^-1 P^T b`` for ``b = V_i^T`` on the factorized frames in ``acc``
        (graph coordinates ``E^T a``): the sum of their restricted solves (in slot order),
        each scaled by ``D^-1`` on its path, written into the zero columns ``col0 : col0 + r``
        of F on those paths (the rows R of each frame's solve): O(paths), nothing over the
        map. Returns ``(col0, r, paths)``; :meth:`discard` zeroes them again."""
        graph = tree.graph
        paths: list[np.ndarray] = []
        if graph is None:
            return col0, r, paths
        dinv = graph.pivots_inverse()
        flat = self._flat_forward()
        for s in sorted(acc):
            if tree.parents[s] < 0:
                _off, w, E = tree.solved(s)
                if w:
                    R, Y = graph.node_solution(s)
                    # (transposed, (r, |R|): numpy's fast layout for these steps)
                    vt = (E.T @ acc[s]).T @ Y.T
                    dr, base = self._path_terms(s, R, dinv)
                    vt *= dr
                    at = (col0 + np.arange(r))[:, None] + base
                    if paths:  # (the paths overlap near the root: there the values add)
                        vt += np.take(flat, at)
                    flat[at] = vt
                    paths.append(R)
        return col0, r, paths

    def _flat_forward(self) -> np.ndarray:
        """F as a flat view (np.take and flat positions: faster than fancy indexing)."""
        F = self.F
        assert F.flags.c_contiguous  # a view: writes through it change F
        return F.reshape(-1)

    def _path_terms(self, s: int, R: np.ndarray, dinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A factorized slot's ``D^-1`` on its path R and the flat offsets of those rows in F
        (``R * F.shape[1]``), kept until the next factorization (as R is)."""
        got = self._path_at.get(s)
        if got is None or got[0] is not R:
            got = self._path_at[s] = (R, np.take(dinv, R), R * self.F.shape[1])
        return got[1], got[2]

    def _positions(self, R: np.ndarray, col0: int, r: int) -> np.ndarray:
        """Flat positions (r, |R|) in F of the rows R, columns ``col0 : col0 + r``."""
        return (col0 + np.arange(r))[:, None] + R * self.F.shape[1]

    def _on_path(self, fwd: Forward, R: np.ndarray) -> np.ndarray:
        """A forward half's rows R, transposed (r, |R|)."""
        col0, r, _paths = fwd
        return np.take(self._flat_forward(), self._positions(R, col0, r))

    def discard(self, fwd: Forward) -> None:
        """Zero a forward half formed by :meth:`columns` and not folded in (F's columns
        past m stay zero)."""
        col0, r, paths = fwd
        flat = self._flat_forward()
        for R in paths:
            flat[self._positions(R, col0, r)] = 0.0

    def _new_rows(
        self, tree: TreeView, s: int, fwd: Forward, r: int, own: bool = False
    ) -> np.ndarray:
        """A factorized slot's rows (D, r) of the new loop closure's column ``Y_s^T f``.
        ``own``: s is one of the loop closure's frames, whose rows are formed as
        :meth:`graph_rows` forms them (the same numbers, whatever was read before) and kept
        past m when its rows of Z are current (:meth:`fold` counts them done: the next read
        of s needs no product)."""
        _off, w, E = tree.solved(s)
        if not w or not fwd[2]:
            return np.zeros((self.D, r))
        assert tree.graph is not None  # a factorized slot
        R, Y = tree.graph.node_solution(s)
        if not own:
            return E @ (Y.T @ self._on_path(fwd, R).T)
        col0 = fwd[0]
        g = np.einsum("ki,kj->ij", Y, self.F[R, col0 : col0 + r])
        got = self._zg.get(s)
        if got is not None and got[0] == self.m == col0 and col0 + r <= self.capacity:
            got[1][:, col0 : col0 + r] = g
            self._seeded.append(s)
        return E @ g

    def replay_graph_columns(self, tree: TreeView) -> None:
        """``F`` of the loop closures in ``rows`` formed again from the tree and the
        factorization (the same numbers as when they were folded in: a map file's load)."""
        for sa, sb, Ha, Hb, r0 in self.rows:
            acc = self._carried(tree, sa, sb, Ha, Hb)
            self._forward(tree, acc, Ha.shape[0], r0)

    @staticmethod
    def _accumulated(
        tree: TreeView, sa: int, sb: int, Ha: np.ndarray, Hb: np.ndarray
    ) -> dict[int, np.ndarray]:
        """The Jacobians' transposes (D, r) on the touched frames, carried up the tree to
        their ancestors and factorized roots (``a_parent += G_t^T a_t``)."""
        acc: dict[int, np.ndarray] = {}
        for s, H in ((sa, Ha), (sb, Hb)):
            acc[s] = acc[s] + H.T if s in acc else H.T.copy()
        up = set()
        for s in (sa, sb):
            while tree.parent(s) >= 0 and s not in up:
                up.add(s)
                s = tree.parent(s)
        parents, Gs = tree.parents, tree.G
        for s in sorted(up, reverse=True):  # children before parents
            p = parents[s]
            carried = Gs[s].T @ acc[s]
            acc[p] = acc[p] + carried if p in acc else carried
        return acc

    def candidate(
        self, tree: TreeView, sa: int, sb: int, Ha: np.ndarray, Hb: np.ndarray,
        cols: Columns,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """``(V S0 V_i^T (m, r), V_i S0 V_i^T + I (r, r))`` for the new loop closure; the
        first as ``(V_i Z)^T`` (S0 is symmetric): the two frames' rows of Z only."""
        fwd, zt = cols
        r = Ha.shape[0]
        parents = tree.parents

        def new_rows(s: int) -> np.ndarray:
            return zt[s] if parents[s] >= 0 else self._new_rows(tree, s, fwd, r, own=True)

        cross = np.zeros((r, self.m))
        if self.m:
            for s, J in ((sa, Ha), (sb, Hb)):
                u = self.u(tree, s)
                if u is not None:
                    cross += J @ u
        corner = Ha @ new_rows(sa)
        corner += Hb @ new_rows(sb)
        corner.flat[:: r + 1] += 1.0  # + I
        corner += corner.T
        corner *= 0.5
        return cross.T, corner

    def innovation_cov(
        self, cross: np.ndarray, corner: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The new loop closure's whitened innovation covariance given the ones folded in:
        the Schur complement ``S = corner - cross^T C^-1 cross``, and ``B = C^-1 cross`` (m,
        r) that :meth:`fold` reuses."""
        B = self.Cinv @ cross
        if self.m == 0:
            return corner, B
        S = corner - cross.T @ B
        S += S.T
        S *= 0.5
        return S, B

    def fold(
        self, sa: int, sb: int, Ha: np.ndarray, Hb: np.ndarray, y: np.ndarray,
        cols: Columns, cand: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ) -> None:  # fmt: skip
        """Append the loop closure (``y``: its linearized residual at the prior mean, ``y0 +
        V_i mu0``; ``cand``: :meth:`candidate`'s ``(cross, corner)``, the inverse Cholesky
        factor of their :meth:`innovation_cov` S (:func:`inverse_cholesky`) and its ``B =
        C^-1 cross``); the caller checked ``m + r <= capacity``."""
        cross, corner, Li, B = cand
        fwd, zt = cols
        m, r = self.m, Ha.shape[0]
        assert fwd[0] == m  # formed in place (see columns)
        # C^-1 of the bordered matrix [[C, c], [c^T, k]], updated in place: with S = k -
        # c^T C^-1 c = L L^T and B = C^-1 c, [[C^-1 + W W^T, -W L^-1], [-(W L^-1)^T, S^-1]],
        # W = B L^-T (the update W W^T exactly symmetric, as C^-1 stays); formed before
        # anything changes
        Cinv = self._cinv
        W = B @ Li.T
        BS = W @ Li
        Sinv = Li.T @ Li
        for t, z in zt.items():
            Z = self.Zt.get(t)
            if Z is None:
                Z = self.Zt[t] = np.zeros((self.D, self.capacity))
            Z[:, m : m + r] = z
        self.C[:m, m : m + r] = cross
        self.C[m : m + r, :m] = cross.T
        self.C[m : m + r, m : m + r] = corner
        self.y[m : m + r] = y
        self.rows.append((sa, sb, Ha, Hb, m))
        for s in self._seeded:  # their rows of this column, formed by _new_rows
            got = self._zg[s]
            if got[0] == m:
                got[0] = m + r
        self._seeded = []
        if m:
            self._add_outer(W)
        Cinv[:m, m : m + r] = -BS
        Cinv[m : m + r, :m] = -BS.T
        Cinv[m : m + r, m : m + r] = 0.5 * (Sinv + Sinv.T)
        self.m = m + r
        self.w = self.Cinv @ self.y[: self.m]

    def _add_outer(self, W: np.ndarray) -> None:
        """``C^-1[:m, :m] += W W^T`` (W (m, r)) in place: one BLAS rank-one update per
        column on the first m columns of the kept buffer's transpose (contiguous; C^-1 is
        symmetric, and each entry gets the same products as its mirror, so it stays exactly
        symmetric), no (m, m) temporary."""
        m = W.shape[0]
        Ct = self._cinv.T[:, :m]  # (capacity, m), Fortran-contiguous: updated in place
        x = np.zeros(self.capacity)  # rows past m get zero
        for k in range(W.shape[1]):
            x[:m] = W[:, k]
            out = _ger(1.0, x, x[:m], a=Ct, overwrite_a=1)
            if not np.may_share_memory(out, Ct):  # (not expected: BLAS copied the buffer)
                Ct[...] = out

    def graph_step(self, tree: TreeView) -> np.ndarray:
        """The factorized frames' posterior mean (graph coordinates): ``mu0 - Z w``, with
        ``Z w`` the back substitution of ``F w`` (one sparse triangular solve)."""
        if not self.m or not tree.graph_size:
            return self.mu0g
        assert tree.graph is not None  # graph_size > 0
        return self.mu0g - tree.graph.back_substitute(self.F[:, : self.m] @ self.w)


class IncrementalComponent:
    """The incremental mode of a sparse store's component (a mixin of
    ``sparse_store.SparseComponent``, whose state it reads: the linearization points ``_T``,
    the tree, the last factorization ``graph`` and the low-rank part ``low``)."""

    g: Any
    graph: Any
    factorized_count: int
    low: LowRankUpdate | None
    _T: list[np.ndarray]
    _point: list[bool]
    _tparent: list[int]
    _G: list[np.ndarray | None]
    _Ne: list[np.ndarray]
    _tree: list[int]
    _view: tuple[Any, Any, TreeView] | None
    slot: dict[int, int]
    priors: list[Any]
    anchor: int
    converged: bool
    dirty: bool

    def means(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def point(self) -> np.ndarray:
        raise NotImplementedError

    def _embed(self, s: int) -> np.ndarray:
        raise NotImplementedError

    def _path_maps(
        self, x: int, path: list[int], cache: dict
    ) -> tuple[np.ndarray, np.ndarray, bool]:  # see TreeView
        raise NotImplementedError

    def _terms(self, f: Any, sa: int, sb: int, Ta: Any = None, Tb: Any = None) -> Any:
        raise NotImplementedError

    def _blocks(self, factors: list[Any]) -> list[fg.FactorBlock]:
        raise NotImplementedError

    def _no_tree(self) -> None:
        raise NotImplementedError

    def relinearize(self, factors: list[Any], rows: int, tolerance: float) -> None:
        """Factorize every relation at the current linearization points (the caller moved
        them to the current means) and keep the Gauss-Newton step from there as the prior
        mean of the linear model, not taken; ``rows``: the low-rank capacity. ValueError if
        the information matrix is singular (nothing changed then)."""
        priors = [p.remap(self.slot) for p in self.priors]
        graph = SparseGraph(
            self.means(), self.point, self._blocks(factors), anchor=self.anchor, priors=priors
        )
        step = graph.gauss_newton_step()
        self.graph = graph
        self.factorized_count = len(factors)
        self._no_tree()
        self.low = LowRankUpdate(self.g.dof, graph.size, rows, prior_step=step)
        self.converged = bool(step.size == 0 or float(np.abs(step).max()) < tolerance)
        self.dirty = False

    def tree_view(self) -> TreeView:
        """The tree and the factorized frames as ``LowRankUpdate`` reads them (kept until
        the next factorization)."""
        graph = self.graph
        view = self._view
        if view is not None and view[0] is graph and view[1] is self._tparent:
            return view[2]
        embedded: dict[int, tuple[int, int, np.ndarray]] = {}
        empty = (0, 0, np.zeros((self.g.dof, 0)))

        def solved(s: int) -> tuple[int, int, np.ndarray]:
            got = embedded.get(s)
            if got is None:
                if graph is None or s >= len(graph.dims):
                    return empty
                got = embedded[s] = (int(graph.offset[s]), int(graph.dims[s]), self._embed(s))
            return got

        out = TreeView(self._tparent, self._G, self._Ne, solved, graph, self._path_maps)
        self._view = (graph, self._tparent, out)
        return out

    def tree_slots(self) -> list[int]:
        """The slots added since the last factorization, in insertion order."""
        return self._tree

    def delta(self, s: int) -> np.ndarray:
        """Slot s's posterior perturbation from its linearization point (D,)."""
        if self.low is None:
            return np.zeros(self.g.dof)
        return self.low.delta(self.tree_view(), s)

    def mean(self, s: int) -> np.ndarray:
        """Slot s's current mean pose: its linearization point moved by :meth:`delta`."""
        if self.low is None:
            return self._T[s]
        return self._moved(s, self.delta(s))

    def _moved(self, s: int, mu: np.ndarray) -> np.ndarray:
        g = self.g
        d = g.dim
        T = self._T[s]
        if self._point[s]:
            out = T.copy()
            out[:d, d] += T[:d, :d] @ mu[:d]
            return out
        return T @ g.exp1(mu)

    def current_means(self) -> list[np.ndarray]:
        """Every slot's current mean (:meth:`mean`), O(frames): the factorized frames' moves
        are one product with the low-rank state, the tree frames' one each."""
        low = self.low
        if low is None:
            return list(self._T)
        g = self.g
        d, D = g.dim, g.dof
        view = self.tree_view()
        out = list(self._T)
        graph = self.graph
        if graph is not None:
            step = low.graph_step(view)
            n_solved = len(graph.dims)
            live = np.flatnonzero(graph.dims[:n_solved] > 0).tolist()
            poses = [s for s in live if not self._point[s]]
            if poses:
                idx = np.array(poses)
                xi = step[graph.offset[idx][:, None] + np.arange(D)]
                Tn = fg.exp_retract(np.stack([self._T[s] for s in poses]), xi)
                for k, s in enumerate(poses):
                    out[s] = Tn[k]
            for s in live:
                if self._point[s]:
                    T = self._T[s].copy()
                    T[:d, d] += step[graph.offset[s] + np.arange(d)]
                    out[s] = T
        for t in self._tree:
            out[t] = self._moved(t, low.delta(view, t))
        return out

    def fold_deltas(self) -> None:
        """Move every linearization point to the current mean and drop the low-rank part
        (the covariances are stale until the next factorization)."""
        self._T = self.current_means()
        self.low = None

    def rotations(self, sa: int, sb: int) -> np.ndarray:
        """The rotation parts (rad) of two slots' current means' perturbations from their
        linearization points, stacked (zero for a point frame)."""
        rot = slice(self.g.dim, self.g.dof)
        return np.concatenate([self.delta(sa)[rot], self.delta(sb)[rot]])

    def largest_turn(self) -> float:
        """The largest rotation (rad, largest component) of any frame's current mean from its
        linearization point: O(map) (the factorized frames' posterior mean is one back
        substitution; a tree frame's O(m))."""
        low = self.low
        if low is None:
            return 0.0
        d, D = self.g.dim, self.g.dof
        view = self.tree_view()
        graph = self.graph
        out = 0.0
        if graph is not None and graph.size:
            step = low.graph_step(view)
            n = len(graph.dims)
            poses = (graph.dims > 0) & ~np.asarray(self._point[:n], dtype=bool)
            idx = graph.offset[poses][:, None] + np.arange(d, D)
            if idx.size:
                out = float(np.abs(step[idx]).max())
        for t in self._tree:
            if not self._point[t]:
                out = max(out, float(np.abs(low.delta(view, t)[d:]).max()))
        return out

    def fold_relation(
        self, f: Any, sa: int, sb: int, threshold2: float, rows: int
    ) -> tuple[str, float]:
        """Gate a relation between two slots against the current posterior (``threshold2``:
        the chi-square bound of its whitened innovation, NaN for none) and fold it into the
        low-rank part (``rows``: its capacity). Returns ``("rejected" | "full" | "folded",
        d2)``: "full" changes nothing (the caller relinearizes and folds again)."""
        low = self.low
        if low is None:
            size = 0 if self.graph is None else self.graph.size
            low = LowRankUpdate(self.g.dof, size, rows)
        view = self.tree_view()
        y0, Ha, Hb = self._terms(f, sa, sb)  # at the linearization points
        pred = y0 + Ha @ self.delta(sa) + Hb @ self.delta(sb)  # at the current means
        y_prior = y0 + Ha @ low.prior_delta(view, sa) + Hb @ low.prior_delta(view, sb)
        cols = low.columns(view, self._tree, sa, sb, Ha, Hb)
        try:
            cross, corner = low.candidate(view, sa, sb, Ha, Hb, cols)
            S, B = low.innovation_cov(cross, corner)
            Li = inverse_cholesky(S)
            e = Li @ pred
            d2 = float(e @ e)
            if not math.isnan(threshold2) and not d2 <= threshold2:
                low.discard(cols[0])
                return "rejected", d2
            if low.m + Ha.shape[0] > low.capacity:
                low.discard(cols[0])
                return "full", d2
            low.fold(sa, sb, Ha, Hb, y_prior, cols, (cross, corner, Li, B))
        except BaseException:
            if cols[0][0] == low.m:  # not folded in
                low.discard(cols[0])
            raise
        self.low = low
        return "folded", d2


class IncrementalStore:
    """The incremental mode of ``sparse_store.SparseTransformStore`` (a mixin: it reads the
    store's factors, options and solver)."""

    relinearize_every: int
    relinearize_threshold: float
    tolerance: float
    _factors: dict[int, Any]

    def _group(self) -> Any:
        raise NotImplementedError

    def _fold(self, comp: Any, npar: int, nchi: int, factor: Any, thr: float) -> tuple[bool, float]:
        """Gate a loop closure against the current posterior, then fold it into the low-rank
        part (relinearizing first when that is full, and after it when a frame turned by more
        than ``relinearize_threshold``: a frame it touches, or, after a loop closure that
        moved the map noticeably (see ``MOVED_FRACTION``), any frame). Returns (accepted,
        d2)."""
        if comp.dirty:
            self._relinearize(comp)
        sa, sb = comp.slot[npar], comp.slot[nchi]
        rows = self.relinearize_every * self._group().dof
        before = comp.rotations(sa, sb)
        outcome, d2 = comp.fold_relation(factor, sa, sb, thr, rows)
        if outcome == "rejected":
            return False, d2
        if outcome == "full":
            self._relinearize(comp)
            before = comp.rotations(sa, sb)
            comp.fold_relation(factor, sa, sb, math.nan, rows)
        factor.parent, factor.child = npar, nchi
        comp.factors.append(factor.fid)
        after = comp.rotations(sa, sb)
        limit = self.relinearize_threshold
        moved = float(np.abs(after - before).max()) > MOVED_FRACTION * limit or not (
            d2 <= chi2_threshold(SURPRISE_PROBABILITY, factor.rank)
        )
        if float(np.abs(after).max()) > limit or (moved and comp.largest_turn() > limit):
            self._factors[factor.fid] = factor  # the relinearization reads it
            self._relinearize(comp)
        return True, d2

    def _relinearize(self, comp: Any) -> None:
        """Move the component's linearization points to its current means and refactorize
        there (every relation); the Gauss-Newton step from there becomes the prior mean of
        the linear model (iSAM2's linearization point and delta), not taken."""
        comp.fold_deltas()
        factors = [self._factors[f] for f in comp.factors]
        comp.relinearize(factors, self.relinearize_every * self._group().dof, self.tolerance)
