"""Adding relations to the dense store: the four cases of a new relation (a new component,
a new frame, a join of two components, an update between connected frames), the gate, and
the fusion of a window's repeated observations of one pair into one factor.

Costs in the frames n of the component: a new frame O(n), a join or an update O(n^2)
(filter mode; batch mode keeps the relation for the next solve, O(1) after the gate).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.store_conversions import parse_se3_many
from orasis_uncertainty.mapping.store_core import (
    ODOMETRY_SOURCE,
    RelationResult,
    StoreCore,
    check_name,
    check_stamp,
    chi2_threshold,
)

__all__ = ["StoreFusion"]

#: Window mode: repeated observations of one (parent, child) pair from a frame that did not
#: move are fused into one factor once there are this many (and when the frame becomes a
#: keyframe). Amortizes the fusion's Gauss-Newton (~0.5 ms for a full pose in 2D, nearly
#: independent of the count) over that many observations: ~8 us per observation at 64.
_FUSE_AFTER = 64


class StoreFusion(StoreCore):
    """``add_relation`` and what it rests on (see the module docstring)."""

    # ------------------------------------------------------------------ adding
    def add_relation(
        self,
        parent: str,
        child: str,
        relation: Any,
        source: str | None = None,
        stamp: float | None = None,
        gate: bool | float | None = None,
    ) -> RelationResult:
        """Add one independent measurement of D_parent,child (see the module docstring).

        ``gate``: None uses ``gate_probability`` (but no gate for ``source="odometry"``: see
        the gating policy in the module docstring), False disables gating, a float in (0, 1)
        is the probability for this call. Returns a :class:`RelationResult`; a gating
        rejection returns ``accepted=False`` and leaves the store unchanged.
        """
        stamp_v, prob = self._relation_args(parent, child, source, stamp, gate)
        dim, Z, kind, info, cov = self._parse_relation_cov(relation, "relation")
        return self._add(parent, child, dim, Z, kind, info, source, stamp_v, prob, cov)

    def add_relations(
        self,
        relations: Iterable[tuple[Any, ...]],
        source: str | None = None,
        stamp: float | None = None,
        gate: bool | float | None = None,
    ) -> list[RelationResult]:
        """:meth:`add_relation` of each item of ``relations``, in order: the same results and
        the same store as that loop, faster (SE(3) relations given by a covariance are
        parsed in one stacked batch; the rest one by one). An item is ``(parent, child,
        relation)``, optionally followed by its own ``source``, ``stamp`` and ``gate``
        (else the arguments given here). A refused item raises the ValueError
        :meth:`add_relation` raises, prefixed with ``relations[k]: ``; the items before it
        stay added (the store is that of the loop stopped there)."""
        items = list(relations)
        rels = [it[2] if isinstance(it, tuple) and len(it) >= 3 else None for it in items]
        parsed = parse_se3_many(rels) if self._dim != 2 else [None] * len(items)
        results = []
        for k, item in enumerate(items):
            try:
                if not isinstance(item, tuple) or not 3 <= len(item) <= 6:
                    raise ValueError(
                        "expected a tuple (parent, child, relation[, source[, stamp[, gate]]])"
                    )
                parent, child, relation = item[:3]
                opts: list[Any] = [source, stamp, gate]
                opts[: len(item) - 3] = item[3:]
                src, stp, gt = opts
                stamp_v, prob = self._relation_args(parent, child, src, stp, gt)
                got = parsed[k]
                if got is None or (self._dim is not None and got[0] != self._dim):
                    got = self._parse_relation_cov(relation, "relation")
                dim, Z, kind, info, cov = got
                result = self._add(parent, child, dim, Z, kind, info, src, stamp_v, prob, cov)
                results.append(result)
            except ValueError as exc:
                raise type(exc)(f"relations[{k}]: {exc}") from None
        return results

    def _relation_args(self, parent: Any, child: Any, source: Any, stamp: Any, gate: Any):
        """(stamp, gate probability or None) of :meth:`add_relation`'s arguments, checked."""
        check_name("parent", parent)
        check_name("child", child)
        if parent == child:
            raise ValueError(f"child: a relation of frame {parent!r} to itself is not allowed")
        if source is not None and not isinstance(source, str):
            raise ValueError(f"source: must be a string or None, got {source!r}")
        stamp_v = check_stamp(stamp)
        prob = None if gate is None and source == ODOMETRY_SOURCE else self._gate_probability(gate)
        return stamp_v, prob

    def _gate_probability(self, gate: Any) -> float | None:
        if gate is None or gate is True:
            return self.gate_probability
        if gate is False:
            return None
        if isinstance(gate, float | int) and 0.0 < float(gate) < 1.0:
            return float(gate)
        raise ValueError(
            f"gate: must be None, True, False or a probability in (0, 1), got {gate!r}"
        )

    def _add(
        self, parent, child, dim, Z, kind, info, source, stamp, prob, cov=None
    ) -> RelationResult:
        npar = self._names.get(parent)
        nchi = self._names.get(child)
        g = self._g if self._g is not None else pg.Group(dim)
        # -- validate the combination before touching anything --
        if npar is not None and self._is_point_node(npar):
            raise ValueError(
                f"parent: frame {parent!r} is position-only (no orientation); it cannot be "
                "the parent of a relation"
            )
        if nchi is not None and self._is_point_node(nchi) and kind != "point":
            raise ValueError(
                f"child: frame {child!r} is position-only; only position-only relations to it "
                "are supported"
            )
        if kind == "point" and npar is None and nchi is not None:
            raise ValueError(
                f"parent: a position-only relation cannot introduce its parent frame {parent!r}"
                f" to a known frame {child!r} (its orientation would be unknown)"
            )
        if kind == "partial" and not (
            npar is not None and nchi is not None and self._node_comp[npar] is self._node_comp[nchi]
        ):
            raise ValueError(
                "relation: a partial relation (rank-deficient information) must link two frames "
                "that are already connected"
            )
        if (
            kind == "point"
            and npar is not None
            and nchi is not None
            and self._node_comp[npar] is not self._node_comp[nchi]
        ):
            raise ValueError(
                "relation: a position-only relation cannot join two unconnected groups of frames"
            )
        factor = pg.Factor(
            fid=self._next_factor, parent=-1, child=-1, kind=kind, Z=Z, info=info,
            source=source, stamp=stamp, cov=cov,
        )  # fmt: skip
        if factor.rank == 0:
            raise ValueError("relation: the information matrix is zero")
        # -- the four cases --
        if npar is None and nchi is None:
            result = self._new_component(g, parent, child, factor)
        elif npar is None or nchi is None:
            result = self._new_frame(g, parent, child, npar, nchi, factor)
        elif self._node_comp[npar] is not self._node_comp[nchi]:
            result = self._join(parent, child, npar, nchi, factor)
        else:
            result = self._update(parent, child, npar, nchi, factor, prob)
        if result.accepted:
            if self._g is None:
                self._dim, self._g = dim, g
            recorded = self._node_comp[factor.parent].factors
            if recorded and recorded[-1] == factor.fid:
                self._factors[factor.fid] = factor
            self._next_factor += 1
        return result

    def _augment_terms(self, g: pg.Group, factor: pg.Factor, new_is_child: bool):
        """(G, N, T_rel): the new frame's perturbation is G delta_known + noise(N) and its
        mean is T_known @ T_rel (linearized where the factor's residual is zero)."""
        D, d = g.dof, g.dim
        Z = factor.Z
        if factor.kind == "point":
            # child new, rotation frozen at R_parent R_Z: rho_b = nu + R_Z^T (rho_a - S(t_Z) phi_a)
            RZt = Z[:d, :d].T
            G = np.zeros((D, D))
            G[:d, :d] = RZt
            G[:d, d:] = -RZt @ g.rot_derivative(Z[:d, d])
            N = np.zeros((D, D))
            N[:d, :d] = np.linalg.inv(factor.info)
            return G, N, Z
        Sigma = np.linalg.inv(factor.info)
        if new_is_child:
            return g.adjoint(g.inv(Z)), Sigma, Z
        AdZ = g.adjoint(Z)
        return AdZ, AdZ @ Sigma @ AdZ.T, g.inv(Z)

    def _new_component(self, g, parent, child, factor) -> RelationResult:
        comp = pg.Component(g)
        _G, N, Trel = self._augment_terms(g, factor, True)
        D = g.dof
        npar = self._register(parent, comp)
        comp.add_slot(npar, np.eye(g.n), False, np.zeros((D, 0)), np.zeros((D, D)))
        comp.anchor = 0
        nchi = self._register(child, comp)
        comp.add_slot(nchi, Trel.copy(), factor.kind == "point", np.zeros((D, D)), N)
        factor.parent, factor.child = npar, nchi
        comp.factors.append(factor.fid)
        return RelationResult(True, "new_component", parent=parent, child=child)

    def _new_frame(self, g, parent, child, npar, nchi, factor) -> RelationResult:
        new_is_child = nchi is None
        known = npar if new_is_child else nchi
        comp = self._node_comp[known]
        keep = self._history_ready(comp)
        G, N, Trel = self._augment_terms(g, factor, new_is_child)
        name = child if new_is_child else parent
        node = self._register(name, comp)
        comp.augment(node, comp.slot[known], G, N, Trel, factor.kind == "point")
        if new_is_child:
            factor.parent, factor.child = known, node
        else:
            factor.parent, factor.child = node, known
        if keep and not (self.window and self._combine_repeated and self._combine(comp, factor)):
            comp.factors.append(factor.fid)
        return RelationResult(True, "new_frame", parent=parent, child=child)

    def _join(self, parent, child, npar, nchi, factor) -> RelationResult:
        """Join the child's component into the parent's one through a full relation."""
        c1, c2 = self._node_comp[npar], self._node_comp[nchi]
        c1.settle()
        c2.settle()
        if self.auto_solve:
            self._solve_component(c1)
            self._solve_component(c2)
        self._complete(c1)
        self._complete(c2)
        g = c1.g
        D = g.dof
        # pivot x = child (in c2), known k = parent (in c1)
        G, N, Trel = self._augment_terms(g, factor, True)
        sk, sx = c1.slot[npar], c2.slot[nchi]
        n1, n2 = c1.size, c2.size
        P1, P2 = c1.active_cov(), c2.active_cov()
        dk, dx = c1.dims(sk), c2.dims(sx)
        Tx_new = c1.T[sk] @ Trel
        Txj = g.inv(c2.T[sx]) @ c2.T[:n2]  # (n2, n, n)
        B = g.adjoint(g.inv(Txj)).reshape(n2 * D, D)
        BP = pg.thin_product(B, P2[dx, :])
        cov22 = P2 - BP - BP.T + pg.thin_product(B @ P2[dx, dx], B.T)
        cov22 += pg.thin_product(B @ (G @ P1[dk, dk] @ G.T + N), B.T)
        cross = pg.thin_product(B @ G, P1[dk, :])  # (n2 D, n1 D)
        # build the merged map in c1
        new_T = Tx_new @ Txj
        history_ok = c1.prior_mode == "none" and c2.prior_mode == "none"
        c1._grow(n1 + n2)
        m1 = n1 * D
        c1.P[m1 : m1 + n2 * D, :m1] = cross
        c1.P[:m1, m1 : m1 + n2 * D] = cross.T
        c1.P[m1 : m1 + n2 * D, m1 : m1 + n2 * D] = cov22
        for j, node in enumerate(c2.nodes):
            s = n1 + j
            c1.T[s] = new_T[j]
            c1.point[s] = c2.point[j]
            c1.nodes.append(node)
            c1.slot[node] = s
            self._node_comp[node] = c1
        c1._zero_frozen()
        c1._symmetrize()
        factor.parent, factor.child = npar, nchi
        if history_ok:
            c1.factors = c1.factors + c2.factors + [factor.fid]
            c1.dirty = c1.dirty or c2.dirty
        else:
            c1.collapse()
            self._forget_factors_not_in_use()
        return RelationResult(True, "joined", parent=parent, child=child)

    def _update(self, parent, child, npar, nchi, factor, prob) -> RelationResult:
        comp = self._node_comp[npar]
        sa, sb = comp.slot[npar], comp.slot[nchi]
        thr = math.nan if prob is None else chi2_threshold(prob, factor.rank)
        if self.auto_solve or (self.history and comp.prior_mode == "map"):
            # batch mode, or the map must be snapshotted as a prior before it changes
            d2, dof = comp.innovation(factor, sa, sb)
            if prob is not None and not d2 <= thr:
                return RelationResult(
                    False, "rejected", "gate", d2, dof, thr, parent=parent, child=child
                )
            keep = self._history_ready(comp)
            if not self.auto_solve:
                comp.iekf_update(factor, sa, sb)
        else:  # filter mode: gate and merge at once (one linearization shared), O(n^2)
            d2, dof, accepted = comp.filter_update(factor, sa, sb, None if prob is None else thr)
            if not accepted:
                return RelationResult(
                    False, "rejected", "gate", d2, dof, thr, parent=parent, child=child
                )
            keep = self._history_ready(comp)
        factor.parent, factor.child = npar, nchi
        if keep and not (self.window and self._combine_repeated and self._combine(comp, factor)):
            comp.factors.append(factor.fid)
            comp.dirty = True
        return RelationResult(True, "update", None, d2, dof, thr, parent=parent, child=child)

    def _combine(self, comp: pg.Component, factor: pg.Factor) -> bool:
        """Window mode: record ``factor`` among the open window's factors of the same
        (parent node, child node, kind); once that pair has ``_FUSE_AFTER`` of them, fuse them
        into one (:meth:`_fuse_pairs`). Returns True if it did (the caller then does not record
        ``factor`` itself). Bounds the window by the number of pairs, not of messages, however
        long a frame that does not move keeps re-observing the same targets."""
        key = (factor.parent, factor.child, factor.kind)
        entry = self._pair_fid.get(key)
        if entry is None or entry[0] is not comp or entry[1] != comp.history_gen:
            if len(self._pair_fid) > 64 + 2 * len(self._factors):
                self._prune_pair_index()
            self._pair_fid[key] = (comp, comp.history_gen, [factor.fid])
            return False
        fids = entry[2]
        fids.append(factor.fid)
        if len(fids) < _FUSE_AFTER:
            return False
        self._factors[factor.fid] = factor
        comp.factors.append(factor.fid)
        self._fuse_pairs(comp, [key])
        comp.dirty = True
        return True

    def _fuse_pairs(self, comp: pg.Component, keys: list[tuple[int, int, str]]) -> None:
        """Replace the open window's factors of each pair by one factor (the first one's fid,
        parent, child, kind and source; the newest stamp). Poses of several pairs are fused
        in one stacked Gauss-Newton."""
        g = self._g
        assert g is not None  # set by the first relation
        stacks = []
        for key in keys:
            fs = [self._factors[f] for f in self._pair_fid[key][2]]
            stacks.append((fs, np.stack([f.Z for f in fs]), np.stack([f.info for f in fs])))
        poses = [i for i, key in enumerate(keys) if key[2] != "point"]
        fused = dict(
            zip(poses, pg.fuse_between_many(g, [stacks[i][1:] for i in poses]), strict=True)
        )
        gone: set[int] = set()
        for i, key in enumerate(keys):
            fs, Zs, Ls = stacks[i]
            Z, L = fused[i] if i in fused else pg.fuse_points(g, Zs, Ls)
            stamps = [f.stamp for f in fs if f.stamp is not None]
            f0 = fs[0]
            self._factors[f0.fid] = pg.Factor(
                fid=f0.fid, parent=f0.parent, child=f0.child, kind=f0.kind, Z=Z, info=L,
                source=f0.source, stamp=max(stamps) if stamps else None,
            )  # fmt: skip
            gone.update(f.fid for f in fs[1:])
            self._pair_fid[key] = (comp, comp.history_gen, [f0.fid])
        comp.factors = [f for f in comp.factors if f not in gone]
        for f in gone:
            del self._factors[f]

    def _fuse_node_pairs(self, node: int) -> None:
        """Fuse every pair of the open window whose parent is ``node`` (before it becomes a
        keyframe: a closed keyframe keeps one factor per target)."""
        comp = self._node_comp[node]
        keys = [
            key
            for key, (c, gen, fids) in self._pair_fid.items()
            if key[0] == node and c is comp and gen == comp.history_gen and len(fids) > 1
        ]
        if keys:
            self._fuse_pairs(comp, keys)

    def _prune_pair_index(self) -> None:
        """Drop the pair index's entries whose window has closed (amortized O(1))."""
        self._pair_fid = {
            key: e
            for key, e in self._pair_fid.items()
            if self._node_comp.get(key[0]) is e[0] and e[1] == e[0].history_gen
        }
