"""The relative-transform store: uncertain relations between any two named frames.

``TransformStore`` keeps independent measurements ``D_parent,child`` (each an
:class:`~orasis_uncertainty.UncertainTransform`, full or partial) and
answers ``relation(a, b)``: the best estimate of ``D_ab`` from everything in the store, with
the correlations right. Conventions: right perturbation ``D = mean . Exp(xi)``, tangent
translation first ((x, y, theta) in 2D, (x, y, z, rx, ry, rz) in 3D); a store is one
dimension (the first relation or the ``dim`` argument fixes it).

Design (and why)
----------------
Compounding each path and merging the results as if independent counts shared information
twice; it is overconfident as soon as two paths share a relation, and for graphs that are not
series-parallel (a robot chain O1 -> O2 -> O3 seeing beacons B1, B2 from every pose) there
is no closed form at all. The two exact references are the stochastic map of Smith, Self &
Cheeseman (1990), a joint Gaussian over all frames, and the marginals of a pose graph
(GTSAM's ``Marginals``). This store is both at once (see ``pose_graph``):

- State: per connected component, an anchor frame (the gauge), the mean pose of every frame
  relative to it and one dense joint covariance (right perturbations). ``relation(a, b)`` is
  an O(1) read of the joint block of (a, b) and the first-order relative covariance
  ``J [S_aa S_ab; S_ba S_bb] J^T``, ``J = [-Ad(D_ab^-1), I]``: exact correlations, whatever
  the graph's shape, and independent of the gauge.
- ``add_relation``: a frame seen for the first time is appended to the map (exact: its
  only relation is satisfied), O(n); a relation between two components joins them, O(n^2);
  a relation between two frames already connected is gated against the map and then
  (filter mode) merged by an iterated EKF update on the manifold, O(n^2), or (batch mode)
  kept for the next batch solve, O(1).
- Every relation is also kept as a pose-graph factor (residual ``Log(Z^-1 T_a^-1 T_b)``, as
  GTSAM's BetweenFactor; position-only factors use the translation of ``Z^-1 T_a^-1 T_b``).
  ``solve()`` runs Gauss-Newton on the manifold over them to convergence and replaces the
  map by the optimum and the inverse information matrix there: the exact pose-graph
  marginals (bench/bench_store.py checks them against GTSAM 4.3). Two modes:

  * ``auto_solve=True`` (default, "batch mode"): loop-closing relations only mark the
    component dirty; ``relation``, ``passable_probability``, ``advance`` and
    ``marginalize`` first re-solve a dirty component (lazy dirty flag, O(n^3) dense, once
    per batch of additions). Answers are the batch optimum. The gate of a relation sees the
    map as of the last solve (it is lenient for a second inconsistent relation added before
    any query, never stricter).
  * ``auto_solve=False`` ("filter mode", for the estimator node): every relation is merged
    at once by the iterated EKF, O(n^2), queries are O(1), and ``solve()`` brings the map to
    the batch optimum whenever the caller wants (the EKF linearizes each relation once, at
    the map of that moment; the Monte Carlo tests show it consistent at robot noise levels).
- A moving robot: ``advance(frame, motion)`` moves a frame (its new pose = old pose o motion)
  and marginalizes the old pose: in covariance form this is a rewrite of one block row,
  O(n) (O(n^2) if the frame is the anchor: the gauge moves). The state stays bounded by the
  number of frames alive, not by the trajectory length. Marginalization turns the factors so
  far into a dense Gaussian prior on the remaining frames (the map at that moment), so later
  batch solves stay exact for the factors added after it (a sliding window of length 0).
- Partial relations: a relation whose information is zero on the rotation block
  (a position-only beacon) makes its new child a *point* frame: only its position is in the
  state; ``relation(x, point)`` is then partial (zero information on rotation), and a point
  cannot be the parent of a relation or the first frame of a query. Other rank-deficient
  relations are accepted between frames already connected (an EKF update of the measured
  subspace).
- Scale: the joint covariance is dense, O(n^2) memory and O(n^3) per batch solve in the
  frames n of a component. ``SparseTransformStore`` (``mapping.sparse_store``) has the same
  API on a sparse back end (``mapping.sparse_solver``), for maps of thousands of frames: batch
  mode with the same answers, and an incremental mode (``auto_solve=False``,
  ``mapping.incremental``) in place of filter mode; the sliding window stays here.
- ``joint_positions(frames, reference)``: the joint Gaussian of several frames' positions in
  one reference (point and full frames), correlations included, for outside checks of
  relative positions (``mean[1] - mean[0]``, ``C11 + C00 - C01 - C10``).
- Series-parallel closed forms are not special-cased: with the covariance form, a query is
  O(1) on any graph, so they would only add a second code path to keep consistent.

Gating: a relation between two frames already in one component is checked before it is
merged: the innovation's squared Mahalanobis distance ``d2`` (in the measured subspace, dof =
its rank) against ``chi2_quantile(gate_probability, dof)``. An inconsistent relation is not
merged; ``add_relation`` returns a :class:`RelationResult` with ``accepted=False``,
``reason="gate"`` and the distance (it does not raise: a rejection is an outcome, not bad
input). Bad input raises ``ValueError`` naming the problem, and the store is unchanged.

Gating policy (what is never gated, in both modes, so that the gate cannot silently discard
what nothing else carries): a relation that introduces a frame (its only link at that point)
or joins two components (nothing to test it against); the motion of ``advance``; a relation
added with ``source="odometry"`` (``ODOMETRY_SOURCE``: an edge of the robot's own chain; an
odometry step dropped by a nominal false alarm would leave the chain's later poses resting on
loop closures alone) unless a ``gate`` is given explicitly for that call; and any call with
``gate=False``. Everything else (loop closures, re-observations) is gated at
``gate_probability``, whose complement is the gate's nominal false-alarm rate (0.3 % at the
default 0.997).

Modules: this one (``TransformStore``: the queries, copies and files), ``store_core`` (settings,
frame registry, components), ``store_fusion`` (adding relations, the gate), ``store_window``
(``advance``, the sliding window, ``marginalize``) and ``store_conversions``
(``UncertainTransform`` in and out).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from orasis_uncertainty.errors import NotConnectedError
from orasis_uncertainty.geometry.se2 import SE2 as _SE2
from orasis_uncertainty.geometry.se3 import SE3 as _SE3
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping import persistence
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.store_conversions import (
    relation_result,
    relation_se2,
    ut_cov,
    ut_parts,
)
from orasis_uncertainty.mapping.store_core import KEYFRAME_PREFIX, ODOMETRY_SOURCE, RelationResult
from orasis_uncertainty.mapping.store_window import StoreWindow

__all__ = [
    "ODOMETRY_SOURCE",
    "RelationResult",
    "TransformStore",
    "joint_relation_errors",
    "relation_result",
]


class TransformStore(StoreWindow):
    """Uncertain relative transforms between named frames (see the module docstring).

    Parameters: ``dim`` 2 (SE(2)) or 3 (SE(3)), or None to take it from the first relation;
    ``gate_probability`` the chi-square probability of the gate (a relation whose innovation
    is beyond that quantile is rejected); ``auto_solve`` re-solve the pose graph lazily
    before queries and marginalizations; ``max_iterations``/``tolerance`` of Gauss-Newton;
    ``history`` (default: ``auto_solve``) keeps the factors added after a marginalization
    for later solves, which costs one O(n^2) copy of the map at the first relation after
    each marginalization; without it, a filter-mode store's ``solve()`` only covers what
    was added before the first marginalization (the map itself is the same).

    ``window`` (filter mode only; default 0 = off, the pure iterated EKF): sliding-window
    smoothing against the EKF's linearization error. When a moving frame's old pose is
    referenced by a relation other than its own odometry (it observed something), ``advance``
    keeps that old pose as an internal keyframe (a hidden frame, not listed by ``frames()``)
    instead of marginalizing it; a pose referenced only by its odometry is marginalized
    exactly as before (its odometry factor absorbs the motion). After ``window`` keyframes,
    the store re-solves the window by Gauss-Newton on the manifold (prior = the map at the
    window's start, plus every relation since, all relinearized at the new optimum) and
    marginalizes the window's keyframes into the new prior. ``resolve_every`` (default 1)
    also re-solves the open window every that many keyframes (only if a relation closed a
    loop since the last solve), so the live map is the window's optimum up to the relations
    of the newest keyframe. Between solves every relation is still merged at once by the
    iterated EKF, so queries stay O(1). Cost: the state holds at most ``window`` extra
    poses; one dense Gauss-Newton (warm-started, O((frames + window)^3)) per
    ``resolve_every`` keyframes; nothing grows with the trajectory.

    ``window_resolve_iterations`` (default None: each intermediate re-solve runs Gauss-Newton to a
    1e-8 step; without a window there are none and it has no effect) caps the Gauss-Newton
    iterations of the intermediate re-solves: with 1, each keyframe relinearizes the open
    window by one Gauss-Newton step whose H^-1 is also the new covariance (H at the point
    before that step), so a long window costs one assembly
    and one LU solve per keyframe instead of 5-40 solves and a dense inverse (the window
    converges only slowly here: Gauss-Newton's rate in the weakly observed directions is
    ~0.6 per step). That solve computes only the covariance columns of the frames that are
    not keyframes: the keyframe x keyframe blocks, which no update, query or motion reads,
    are left unknown (NaN) and filled by a full solve before anything that reads the whole
    covariance (a marginalization, a join, a moving anchor, a query of a hidden keyframe;
    the hidden keyframes are internal: relations to them from outside are not supported).
    A capped re-solve that did not converge leaves the component dirty, and the window's
    closing solve (and ``solve()``) still runs to ``tolerance``, so what is marginalized is
    the window's optimum either way. With ``window_resolve_iterations=1`` a window of 200
    keyframes follows MRCLAM dataset 6 within 0.006-0.031 m of the full batch optimum (the
    replay's ``--batch-reference``, whose odometry residual is this store's Log; 0.02-0.06 m
    from the earlier Euclidean-residual reference) in 1.1-1.7 times the run time of
    ``window=10`` (docs/store.md has the table); each observation's EKF update grows with
    the state (O(state^2)).

    ``window_step`` (default None = ``window``: when the window is full, all its keyframes
    are marginalized and the next window starts empty) marginalizes only the oldest
    ``window_step`` keyframes and keeps the factors of the others: a sliding window that
    always holds at least ``window - window_step`` keyframes (1: the classic sliding
    window). The prior and the factors of the removed keyframes, linearized at the window's
    optimum, are reduced to a Gaussian on the frames they involve by a Schur complement
    with its gradient term (``pose_graph.Component.slide``; exact for a linear problem,
    test_store_window_options.py checks it against the batch optimum to second order in
    the noise). Caveat measured on MRCLAM: each marginalization fixes a linearization that
    later relinearized factors on the same frames no longer share (the inconsistency that
    first-estimate Jacobians address: Huang, Mourikis & Roumeliotis 2010), and a slide
    marginalizes ``window / window_step`` times as often as the block window; with
    ``window=100, window_step=10`` the estimator ended 0.14-0.72 m from the batch optimum
    (measured against the earlier Euclidean-residual reference) and overconfident
    (covariance trace ratio 0.62), worse than the block window of 100.

    A frame that does not move (no ``advance``) and re-observes the same target keeps one
    window factor per (pose, target) pair, not one per message: the repeated factors of a
    pair are fused every ``_FUSE_AFTER`` (64) and when the pose becomes a keyframe. Position-
    only observations fuse exactly (information form: the window's solves are those of the
    separate factors to round-off); full / partial poses by the Gauss-Newton fusion of
    ``UncertainTransform.merge`` (not exact: second order in the observations' spread,
    ~3e-4 standard deviations at 0.1 m / 0.05 rad in test_store_window_idle.py). The
    iterated EKF update of each observation is unchanged; so are the results whenever each
    pair is observed once per pose (a moving robot).
    """

    def mahalanobis(self, parent: str, child: str, relation: Any) -> tuple[float, int]:
        """Squared Mahalanobis distance of a relation's innovation against the store, and its
        dof, without adding it (both frames must be connected)."""
        npar, nchi = self._node(parent, "parent"), self._node(child, "child")
        if npar == nchi:
            raise ValueError(f"child: a relation of frame {parent!r} to itself is not allowed")
        comp = self._node_comp[npar]
        if comp is not self._node_comp[nchi]:
            raise ValueError(f"frames {parent!r} and {child!r} are not connected")
        if self.window_resolve_iterations is not None and KEYFRAME_PREFIX[0] in (
            parent[0],
            child[0],
        ):
            self._complete(comp)
        _dim, Z, kind, info = self._parse_relation(relation, "relation")
        if self._is_point_node(npar) or (self._is_point_node(nchi) and kind != "point"):
            raise ValueError("relation: incompatible with a position-only frame")
        factor = pg.Factor(fid=-1, parent=npar, child=nchi, kind=kind, Z=Z, info=info)
        return comp.innovation(factor, comp.slot[npar], comp.slot[nchi])

    # ------------------------------------------------------------------ queries
    def relation(self, a: str, b: str):
        """Best UncertainTransform of D_ab from everything in the store.

        Full covariance when b has an orientation; if b is position-only, a partial
        transform with the rotation set to identity and zero rotation information.
        """
        na, nb = self._node(a, "a"), self._node(b, "b")
        if na == nb:
            assert self._g is not None  # a known frame: the group is set
            D = self._g.dof
            return self._make_ut(np.eye(self._g.n), np.zeros((D, D)))
        comp = self._node_comp[na]
        if comp is not self._node_comp[nb]:
            raise NotConnectedError(
                f"frames {a!r} and {b!r} are not connected (no relation links them)"
            )
        if comp.point[comp.slot[na]]:
            raise ValueError(
                f"a: frame {a!r} is position-only (no orientation): relations from it are undefined"
            )
        if self.window_resolve_iterations is not None and KEYFRAME_PREFIX[0] in (a[0], b[0]):
            self._complete(comp)  # a hidden keyframe: its blocks may be unknown
        if self.auto_solve and comp.dirty:
            self._solve_component(comp)
        sb = comp.slot[nb]
        if self._dim == 2 and (fast := relation_se2(comp, comp.slot[na], sb)) is not None:
            return fast
        Tab, C = comp.relative(comp.slot[na], sb)
        g = self._g
        assert g is not None  # a store with frames has its dimension
        return relation_result(g.dim, g, Tab, C, bool(comp.point[sb]))

    def _joint_positions_args(self, frames: Any, reference: str):
        """Checked (frames, their nodes, the reference's node, the component) of a
        ``joint_positions`` call."""
        if isinstance(frames, str) or not hasattr(frames, "__iter__"):
            raise ValueError(f"frames: must be a sequence of frame names, got {frames!r}")
        frames = list(frames)
        nr = self._node(reference, "reference")
        nodes = [self._node(f, "frames") for f in frames]
        comp = self._node_comp[nr]
        for f, nd in zip(frames, nodes, strict=True):
            if self._node_comp[nd] is not comp:
                raise NotConnectedError(
                    f"frames: {f!r} and the reference {reference!r} are not connected"
                )
        if comp.point[comp.slot[nr]]:
            raise ValueError(
                f"reference: frame {reference!r} is position-only (no axes to express positions in)"
            )
        return frames, nodes, nr, comp

    def joint_positions(self, frames: Any, reference: str) -> tuple[np.ndarray, np.ndarray]:
        """Joint Gaussian of the positions of ``frames`` in ``reference``'s axes and origin.

        Returns ``(mean, cov)``: ``mean`` (k, dim), row i the position of ``frames[i]`` in
        ``reference``; ``cov`` (k*dim, k*dim), their joint covariance (first order, right
        perturbations), position blocks in the order given, correlations included. Point
        (position-only) frames and full frames alike; ``reference`` itself gives a zero row
        and zero covariance. The relative position of two frames is ``mean[1] - mean[0]``
        with covariance ``C11 + C00 - C01 - C10``. ``reference`` must have an orientation
        and be connected to every frame (UnknownFrameError / NotConnectedError / ValueError
        otherwise). Cost: O(k^2) reads of the joint covariance (batch mode: after the lazy
        solve of a changed component)."""
        frames, nodes, nr, comp = self._joint_positions_args(frames, reference)
        if self.window_resolve_iterations is not None and any(
            n.startswith(KEYFRAME_PREFIX) for n in [reference, *frames]
        ):
            self._complete(comp)
        if self.auto_solve and comp.dirty:
            self._solve_component(comp)
        g = self._g
        assert g is not None  # a store with frames has its dimension
        d, D = g.dim, g.dof
        k = len(frames)
        if k == 0:
            return np.zeros((0, d)), np.zeros((0, 0))
        slots = np.array([comp.slot[nd] for nd in nodes], dtype=int)
        sr = comp.slot[nr]
        T = comp.T[slots]
        mean, Ji, Jr = fg.relative_positions(T, T[:, :d, :d], comp.T[sr])
        # J over the stacked perturbations [frame_0 .. frame_k-1, reference] (D dims each)
        J = np.zeros((k * d, (k + 1) * D))
        for i in range(k):
            J[i * d : (i + 1) * d, i * D : i * D + d] = Ji[i]
            J[i * d : (i + 1) * d, k * D :] = Jr[i]
        idx = (np.append(slots, sr)[:, None] * D + np.arange(D)).reshape(-1)
        cov = J @ comp.P[np.ix_(idx, idx)] @ J.T
        cov += cov.T
        cov *= 0.5
        return mean, cov

    def joint_relations(self, a: str, frames: list[str]) -> tuple[list[Any], np.ndarray]:
        """Means of D_a,f for every f in ``frames`` and the joint covariance of their errors.

        The error vector stacks, per frame, the right perturbation of D_a,f (D = 3 / 6 values)
        or, for a position-only frame, its translation error in a's coordinates (2 / 3 values,
        the perturbation of ``relation(a, f)``'s translation); the covariance is that of the
        whole stack, correlations included (what a joint NEES needs). The means are SE2 / SE3.
        Same errors as :meth:`relation` (:meth:`joint_positions` gives the positions alone,
        in a's axes); cost O(k^2) for k frames.
        """
        nodes, na, comp = self._joint_relations_args(a, frames)
        if self.window_resolve_iterations is not None and any(
            n[0] == KEYFRAME_PREFIX[0] for n in (a, *frames)
        ):
            self._complete(comp)
        if self.auto_solve and comp.dirty:
            self._solve_component(comp)
        g = self._g
        assert g is not None  # known frames: the group is set
        D = g.dof
        slots = [comp.slot[na]] + [comp.slot[nd] for nd in nodes]
        idx = np.concatenate([np.arange(s * D, (s + 1) * D) for s in slots])
        P = comp.active_cov()[np.ix_(idx, idx)]
        return joint_relation_errors(
            g, comp.T[slots[0]], [comp.T[s] for s in slots[1:]], comp.point[slots[1:]], P
        )

    def _joint_relations_args(self, a: str, frames: list[str]) -> tuple[list[int], int, Any]:
        """Checked (nodes of ``frames``, node of ``a``, their component) of a
        ``joint_relations`` call."""
        na = self._node(a, "a")
        nodes = [self._node(f, "frames") for f in frames]
        if len(set(nodes)) != len(nodes) or na in nodes:
            raise ValueError("frames: must be distinct and must not contain a")
        comp = self._node_comp[na]
        for f, nd in zip(frames, nodes, strict=True):
            if self._node_comp[nd] is not comp:
                raise NotConnectedError(f"frames {a!r} and {f!r} are not connected")
        if comp.point[comp.slot[na]]:
            raise ValueError(f"a: frame {a!r} is position-only: relations from it are undefined")
        return nodes, na, comp

    def passable_probability(
        self, a: str, b: str, breadth: float, samples: int = 200_000, seed: int = 0
    ) -> float:
        """Probability that the distance between the origins of a and b exceeds ``breadth``,
        from the relative relation D_ab (not from two absolute ones).

        Monte Carlo on the exact right-perturbation model (``samples`` draws, seeded; the
        standard error is below 0.5 / sqrt(samples)).
        """
        try:
            breadth = float(breadth)
        except (TypeError, ValueError):
            raise ValueError(f"breadth: must be a number, got {breadth!r}") from None
        if not math.isfinite(breadth) or breadth < 0:
            raise ValueError(f"breadth: must be finite and >= 0, got {breadth!r}")
        if not isinstance(samples, int) or samples < 100:
            raise ValueError(f"samples: must be an int >= 100, got {samples!r}")
        rel = self.relation(a, b)
        g = self._g
        assert g is not None  # relation() found both frames
        d = g.dim
        _, T, info = ut_parts(rel)
        rng = np.random.default_rng(seed)
        if np.abs(info[d:, :]).max(initial=0.0) == 0.0 and np.abs(info[:d, :d]).max() > 0:
            cov_t = np.linalg.inv(info[:d, :d])
            t = T[:d, d] + rng.multivariate_normal(np.zeros(d), cov_t, size=samples) @ T[:d, :d].T
        else:
            cov = ut_cov(rel)
            xi = rng.multivariate_normal(np.zeros(g.dof), cov, size=samples)
            t = (T @ g.exp(xi))[:, :d, d]
        return float(np.mean(np.linalg.norm(t, axis=1) > breadth))

    # ------------------------------------------------------------------ copies
    def copy(self) -> TransformStore:
        """An independent copy of the store (frames, relations, map, window), e.g. for a
        trial update that is then thrown away. The geometry helpers (``pose_graph.Group``,
        stateless) are shared; everything else is copied, so nothing done to one changes the
        other."""
        import copy

        self.settle()  # a pending re-solve (a worker's future) is not copied
        memo: dict[int, Any] = {}
        for g in [self._g, *(c.g for c in self._components())]:
            if g is not None:
                memo[id(g)] = g
        return copy.deepcopy(self, memo)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str) -> None:
        """Write the store to an SQLite file (atomic: a crash leaves the old file intact;
        ``mapping.persistence``, from :meth:`state`)."""
        persistence.save_store(self, path)

    @classmethod
    def load(cls, path: str) -> TransformStore:
        """Read a store written by :meth:`save` (exact round trip; :meth:`from_state` checks
        what the file holds)."""
        return persistence.load_store(path)


persistence.register_store_class(TransformStore)


def joint_relation_errors(
    g: pg.Group, Ta: np.ndarray, poses: list[np.ndarray], points: Any, P: np.ndarray
) -> tuple[list[Any], np.ndarray]:
    """What :meth:`TransformStore.joint_relations` returns, from the mean pose ``Ta`` of a, the
    mean poses ``poses`` of the k frames (all relative to one anchor), their point flags and
    ``P``, the joint covariance of the stacked right perturbations [a, frame_0, ...,
    frame_k-1] (D dims each). Per frame the error is ``-Ad(D_af^-1) delta_a + delta_f`` (the
    right perturbation of D_af), or for a point frame its translation rows rotated into a's
    axes; returns (means as SE2 / SE3, covariance ``J P J^T`` of the stack), O(k^2 D^2)."""
    D, d = g.dof, g.dim
    rows = []
    means = []
    Ta_inv = g.inv(Ta)
    k = len(poses)
    for i, Tf in enumerate(poses):
        Tab = Ta_inv @ Tf
        J = np.zeros((D, (k + 1) * D))
        J[:, :D] = -g.adjoint(g.inv(Tab))
        J[:, (i + 1) * D : (i + 2) * D] = np.eye(D)
        if points[i]:
            J = Tab[:d, :d] @ J[:d]  # translation error, rotated into a's coordinates
            T = np.eye(g.n)
            T[:d, d] = Tab[:d, d]
            Tab = T
        rows.append(J)
        means.append(_SE2.from_matrix(Tab) if d == 2 else _SE3.from_matrix(Tab))
    Jall = np.vstack(rows) if rows else np.zeros((0, (k + 1) * D))
    C = Jall @ P @ Jall.T
    return means, 0.5 * (C + C.T)
