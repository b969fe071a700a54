"""Moving and removing frames of the dense store: ``advance`` (a frame moves and its old
pose is marginalized, kept as a frame, or kept as a hidden keyframe of the sliding window),
the window's re-solves and its closing marginalization, and ``marginalize``.

Costs in the frames n of the component: ``advance`` O(n) (O(n^2) when the anchor moves),
``marginalize`` O(n) plus a change of gauge when it removes the anchor; one dense
Gauss-Newton per ``resolve_every`` keyframes and per closed window.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.store_core import KEYFRAME_PREFIX, check_name, check_stamp
from orasis_uncertainty.mapping.store_fusion import StoreFusion

__all__ = ["StoreWindow", "compose_factor"]

#: Step tolerance of the sliding window's intermediate re-solves (the closing solve of a
#: window uses the store's ``tolerance``).
_RESOLVE_TOLERANCE = 1e-8


class StoreWindow(StoreFusion):
    """``advance``, the sliding window and ``marginalize`` (see the module docstring)."""

    # ------------------------------------------------------------------ moving, removing
    def advance(
        self,
        frame: str,
        motion: Any,
        stamp: float | None = None,
        keep_as: str | None = None,
    ) -> None:
        """The frame moves: its new pose is old pose o motion (motion = D_old,new, a full
        UncertainTransform). The old pose is marginalized, or kept as frame ``keep_as``."""
        node = self._node(frame, "frame")
        check_stamp(stamp)
        if self._is_point_node(node):
            raise ValueError(f"frame: {frame!r} is position-only; it cannot move")
        _dim, M, kind, info = self._parse_relation(motion, "motion")
        if kind != "full":
            raise ValueError("motion: must have a full-rank covariance")
        if keep_as is not None:
            check_name("keep_as", keep_as)
            if keep_as in self._names:
                raise ValueError(f"keep_as: frame {keep_as!r} already exists")
            self._keep_old_pose(node, frame, keep_as, motion, stamp)
            return
        comp = self._node_comp[node]
        if self.auto_solve:
            self._solve_component(comp)
        if comp.slot[node] == comp.anchor:  # the gauge moves: it reads the whole covariance
            self._complete(comp)
        Q = np.linalg.inv(info)
        Q = 0.5 * (Q + Q.T)
        if self.window and comp.prior_mode != "map":
            fid = self._sole_odometry_factor(comp, node)
            if fid is None:  # the old pose observed something: keep it as a keyframe
                self._keep_keyframe(frame, node, motion, stamp)
                return
            # only its own odometry references the old pose: fold the motion into that
            # factor (exact marginalization of a chain, first order) and keep the history
            assert self._g is not None  # a component exists: the group is set
            self._factors[fid] = compose_factor(self._g, self._factors[fid], M, Q)
            comp.advance(comp.slot[node], M, Q)
            return
        comp.advance(comp.slot[node], M, Q)
        comp.collapse()
        self._forget_factors_not_in_use()

    def _sole_odometry_factor(self, comp: pg.Component, node: int) -> int | None:
        """The id of the only factor of the open window referencing ``node``, if that is a
        full relation with ``node`` as its child and ``node`` is not in the window's prior;
        else None."""
        if comp.prior_mode == "snapshot" and node in comp.prior_nodes:
            return None
        found = None
        for fid in comp.factors:
            f = self._factors[fid]
            if node in (f.parent, f.child):
                if found is not None or f.child != node or f.kind != "full":
                    return None
                found = fid
        return found

    def _keep_old_pose(
        self, node: int, frame: str, old: str, motion: Any, stamp: float | None
    ) -> None:
        """``frame``'s old pose (node ``node``) becomes the frame ``old`` and ``frame`` moves
        on by ``motion`` (one relation from ``old``, not gated); undone if it is refused."""
        self._rename(node, frame, old)
        try:
            self.add_relation(old, frame, motion, source="advance", stamp=stamp, gate=False)
        except Exception:
            self._rename(node, old, frame)
            raise

    def _keep_keyframe(self, frame: str, node: int, motion: Any, stamp: float | None) -> None:
        """advance(keep_as=hidden keyframe); closes the window after ``window`` keyframes."""
        kf = f"{KEYFRAME_PREFIX}{node}"
        self._keep_old_pose(node, frame, kf, motion, stamp)
        self._fuse_node_pairs(node)
        self._keyframes.append(kf)
        defer = self.window_resolve != "inline"
        open_keyframes = len(self._keyframes) - len(self._closing)
        if open_keyframes >= self.window:
            if defer:
                self.settle()  # a close still pending is taken over first
            if not (defer and self._defer_close()):
                self._close_window()
        elif open_keyframes % self.resolve_every == 0:
            # relinearize the open window; a step below 1e-8 (m, rad) is left to the next
            # solve (Gauss-Newton's next step would be ~1e-16: below round-off of the map)
            if defer:
                self.settle()  # the previous re-solve (or close) is taken over here
                self._defer_solve(
                    self._node_comp[node], _RESOLVE_TOLERANCE, self.window_resolve_iterations
                )
            else:
                self._solve_component(
                    self._node_comp[node], _RESOLVE_TOLERANCE, self.window_resolve_iterations
                )

    def _defer_close(self) -> bool:
        """Deferred modes: launch the closing solve of the full window as a deferred solve;
        its keyframes are marginalized when it is joined (:meth:`settle`, when the next
        re-solve is due, ``resolve_every`` keyframes later). The updates, moves and keyframes
        in between are merged by the filter and, at the join, replayed onto the optimum and
        folded into the next window's prior (the map at the marginalization), not kept as its
        factors; those keyframes stay hidden frames until the next close. False (nothing
        done) where the close must run now: a sliding ``window_step``, keyframes in several
        components."""
        if self.window_step is not None and self.window_step < len(self._keyframes):
            return False
        comps = {id(c): c for c in (self._node_comp[self._names[k]] for k in self._keyframes)}
        if len(comps) != 1:
            return False
        (comp,) = comps.values()
        comp.settle()
        if comp.unknown_blocks:  # capped re-solves left them: the closing solve fills them
            comp.dirty = True
        self._defer_solve(comp)
        self._closing = list(self._keyframes)
        return True

    def _close_window(self, everything: bool = False) -> None:
        """Gauss-Newton over the window (prior + relations since), then marginalize its
        keyframes: the optimum's map becomes the prior of the next window. With
        ``window_step`` < ``window`` (and not ``everything``) only the oldest
        ``window_step`` keyframes are marginalized (:meth:`_slide_window`)."""
        step = self.window_step or self.window
        if not everything and step < len(self._keyframes) and self._slide_window(step):
            return
        comps = {id(c): c for c in (self._node_comp[self._names[k]] for k in self._keyframes)}
        for comp in comps.values():
            self._solve_component(comp)  # only if a relation closed a loop (dirty)
        for kf in list(self._keyframes):
            self._marginalize_now(kf)  # (also drops it from self._keyframes)
        self._keyframes = []

    def _slide_window(self, step: int) -> bool:
        """Solve the window, then marginalize its oldest ``window_step`` keyframes into the
        prior and keep the factors of the others (``pg.Component.slide``). False (nothing
        changed but maybe the solve) where that does not apply: keyframes in several
        components, the anchor among them, or a prior that is not positive definite."""
        old = self._keyframes[:step]
        nodes = [self._names[k] for k in old]
        comp = self._node_comp[nodes[0]]
        if any(self._node_comp[nd] is not comp for nd in nodes):
            return False
        if comp.nodes[comp.anchor] in nodes:
            return False
        self._solve_component(comp)  # only if a relation closed a loop (dirty)
        try:
            comp.slide(nodes, [self._factors[f] for f in comp.factors])
        except ValueError:
            return False
        for kf, nd in zip(old, nodes, strict=True):
            del self._names[kf]
            del self._node_name[nd]
            del self._node_comp[nd]
        self._keyframes = self._keyframes[step:]
        self._forget_factors_not_in_use()
        return True

    def flush_window(self) -> None:
        """Close the open sliding window now (solve + marginalize all its keyframes); no-op
        without a window or keyframes."""
        self.settle()
        if self._keyframes:
            self._close_window(everything=True)

    def marginalize(self, frame: str) -> None:
        """Remove a frame, keeping what it told about the others (their joint covariance)."""
        self._node(frame, "frame")
        self.settle()
        self._marginalize_now(frame)

    def _marginalize_now(self, frame: str) -> None:
        """:meth:`marginalize` without the join of deferred re-solves."""
        node = self._node(frame, "frame")
        comp = self._node_comp[node]
        if self.auto_solve:
            self._solve_component(comp)
        self._complete(comp)
        s = comp.slot[node]
        if comp.size == 1:
            pass
        elif s == comp.anchor:
            others = [i for i in range(comp.size) if i != s]
            poses = [i for i in others if not comp.point[i]]
            comp.reanchor((poses or others)[0])
        if comp.size > 1:
            comp.remove_slot(s)
            comp.collapse()
        del self._names[frame]
        del self._node_name[node]
        del self._node_comp[node]
        if frame in self._keyframes:
            self._keyframes.remove(frame)
        self._forget_factors_not_in_use()

    def remove_frame(self, frame: str) -> None:
        """Same as :meth:`marginalize` (a stochastic map cannot un-learn what a frame told)."""
        self.marginalize(frame)


def compose_factor(g: pg.Group, f: pg.Factor, M: np.ndarray, Q: np.ndarray) -> pg.Factor:
    """The factor parent -> child o M: mean Z M, covariance Ad(M^-1) Sigma Ad(M^-1)^T + Q
    (first-order compounding of two independent relations, right perturbation)."""
    A = g.adjoint(g.inv(M))
    S = np.linalg.inv(f.info)
    C = A @ S @ A.T + Q
    C = 0.5 * (C + C.T)
    L = np.linalg.inv(C)
    return pg.Factor(
        fid=f.fid, parent=f.parent, child=f.child, kind=f.kind, Z=f.Z @ M,
        info=0.5 * (L + L.T), source=f.source, stamp=f.stamp,
    )  # fmt: skip
