"""The dense store's state and bookkeeping: settings, the frame registry, the connected
components and the factors kept, the parsing of relations, the component solve, and the
state snapshot (``state`` / ``from_state``: ``store_state``).

:class:`StoreCore` is the base of :class:`~orasis_uncertainty.mapping.store.TransformStore`
(its constructor takes the store's settings: see there); ``store_fusion`` adds relations,
``store_window`` moves and removes frames (the sliding window), ``store`` answers queries.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Self

import numpy as np

from orasis_uncertainty.errors import UnknownFrameError
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.component_deferred import PendingSolve, clone_for_solve
from orasis_uncertainty.mapping.frames import frame_name_error
from orasis_uncertainty.mapping.store_conversions import parse_relation, ut_from
from orasis_uncertainty.mapping.store_state import (
    ComponentState,
    FactorState,
    FrameState,
    StoreSettings,
    StoreState,
    check_array,
    check_component_covariance,
    check_information,
    check_poses,
)
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = [
    "KEYFRAME_PREFIX",
    "ODOMETRY_SOURCE",
    "WINDOW_RESOLVE_MODES",
    "RelationResult",
    "StoreCore",
    "check_name",
    "check_stamp",
    "chi2_threshold",
]

#: ``source`` of an odometry edge: not gated unless ``gate`` is given for that call.
ODOMETRY_SOURCE = "odometry"

#: Where the sliding window's re-solves run: ``inline`` (in the call that makes the keyframe),
#: ``deferred`` (solved at once on a copy, handed over when the next re-solve is launched,
#: ``resolve_every`` keyframes later, or the window closes: the updates and moves in between
#: are replayed onto it) or ``background`` (the same, the solve and the replay on a worker
#: thread; bitwise the same answers as ``deferred``). See ``component_deferred``.
WINDOW_RESOLVE_MODES = ("inline", "deferred", "background")

#: Name prefix of the sliding window's hidden keyframes (a NUL cannot occur in ROS names).
KEYFRAME_PREFIX = "\x00keyframe:"


@dataclass(frozen=True)
class RelationResult:
    """Outcome of :meth:`TransformStore.add_relation`.

    ``kind``: "new_component" (both frames new), "new_frame" (one frame new), "joined" (the
    relation connected two components), "update" (an EKF update between known frames) or
    "rejected". ``distance2`` is the squared Mahalanobis distance of the innovation (NaN
    when no innovation exists: new frames, joins), ``dof`` its degrees of freedom and
    ``threshold2`` the chi-square quantile it was held against (NaN when not gated).
    """

    accepted: bool
    kind: str
    reason: str | None = None
    distance2: float = math.nan
    dof: int = 0
    threshold2: float = math.nan
    parent: str = ""
    child: str = ""

    @property
    def distance(self) -> float:
        return math.sqrt(self.distance2) if self.distance2 == self.distance2 else math.nan


@lru_cache(maxsize=256)
def chi2_threshold(probability: float, dof: int) -> float:
    """chi2_quantile, cached: the gate asks for the same few (probability, dof) pairs."""
    return chi2_quantile(probability, dof)


def check_name(what: str, name: Any) -> str:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what}: frame names must be non-empty strings, got {name!r}")
    return name


def check_stamp(stamp: Any) -> float | None:
    if stamp is None:
        return None
    try:
        value = float(stamp)
    except (TypeError, ValueError):
        raise ValueError(f"stamp: must be a number or None, got {stamp!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"stamp: must be finite, got {stamp!r}")
    return value


def _check_window_options(
    window: int, resolve_every: Any, window_step: Any, window_resolve_iterations: Any
) -> None:
    """ValueError naming the first invalid sliding-window setting (``window`` already
    checked)."""
    if not isinstance(resolve_every, int) or isinstance(resolve_every, bool) or resolve_every < 1:
        raise ValueError(f"resolve_every: must be an int >= 1, got {resolve_every!r}")
    if window_step is not None:
        if not isinstance(window_step, int) or isinstance(window_step, bool):
            raise ValueError(f"window_step: must be an int or None, got {window_step!r}")
        if not window:
            raise ValueError("window_step: needs a sliding window (window > 0)")
        if not 1 <= window_step <= window:
            raise ValueError(f"window_step: must lie in [1, window={window}], got {window_step!r}")
    if window_resolve_iterations is not None and (
        not isinstance(window_resolve_iterations, int)
        or isinstance(window_resolve_iterations, bool)
        or window_resolve_iterations < 1
    ):
        raise ValueError(
            "window_resolve_iterations: must be an int >= 1 or None, "
            f"got {window_resolve_iterations!r}"
        )


class StoreCore:
    """Settings, frame registry, components and factors of a dense store (the base of
    :class:`~orasis_uncertainty.mapping.store.TransformStore`, whose docstring describes the
    parameters)."""

    def __init__(
        self,
        dim: int | None = None,
        *,
        gate_probability: float = 0.997,
        auto_solve: bool = True,
        max_iterations: int = 100,
        tolerance: float = 1e-11,
        history: bool | None = None,
        window: int = 0,
        resolve_every: int = 1,
        window_step: int | None = None,
        window_resolve_iterations: int | None = None,
        window_resolve: str = "inline",
    ) -> None:
        if dim is not None and dim not in (2, 3):
            raise ValueError(f"dim: must be 2, 3 or None, got {dim!r}")
        if not (isinstance(gate_probability, float | int) and 0.0 < gate_probability < 1.0):
            raise ValueError(f"gate_probability: must lie in (0, 1), got {gate_probability!r}")
        if not isinstance(max_iterations, int) or max_iterations < 1:
            raise ValueError(f"max_iterations: must be a positive int, got {max_iterations!r}")
        if not (isinstance(tolerance, float | int) and tolerance > 0):
            raise ValueError(f"tolerance: must be positive, got {tolerance!r}")
        self._fixed_dim = dim
        self.gate_probability = float(gate_probability)
        self.auto_solve = bool(auto_solve)
        if not isinstance(window, int) or isinstance(window, bool) or window < 0:
            raise ValueError(f"window: must be an int >= 0, got {window!r}")
        if window and self.auto_solve:
            raise ValueError("window: sliding-window smoothing is a filter-mode option "
                             "(auto_solve=False)")  # fmt: skip
        if history is None:
            history = self.auto_solve or window > 0
        if self.auto_solve and not history:
            raise ValueError("history: batch mode (auto_solve=True) needs the history")
        if window and not history:
            raise ValueError("history: the sliding window (window > 0) needs the history")
        _check_window_options(window, resolve_every, window_step, window_resolve_iterations)
        self.window_resolve_iterations = window_resolve_iterations
        if window_resolve not in WINDOW_RESOLVE_MODES:
            raise ValueError(
                f"window_resolve: must be one of {', '.join(WINDOW_RESOLVE_MODES)}, "
                f"got {window_resolve!r}"
            )
        #: Where the window's re-solves run (``WINDOW_RESOLVE_MODES``; a setting of this
        #: process, not saved with the store: set it again after ``load``).
        self.window_resolve = window_resolve
        self.history = bool(history)
        self.window = window
        self.resolve_every = resolve_every
        self.window_step = window_step
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        #: window mode: combine repeated observations of one pair into one factor (a private
        #: switch for the tests / bench that compare with the factors kept separately)
        self._combine_repeated = True
        #: capped re-solves (window_resolve_iterations) skip the keyframes' mutual covariance blocks
        #: (a private switch for the tests that compare with the full inverse)
        self._skip_keyframe_blocks = True
        self.reset()

    # ------------------------------------------------------------------ basic state
    def reset(self) -> None:
        """Remove every frame and relation (the dimension given to the constructor stays)."""
        self._dim: int | None = self._fixed_dim
        self._g: pg.Group | None = pg.Group(self._dim) if self._dim else None
        self._names: dict[str, int] = {}
        self._node_name: dict[int, str] = {}
        self._node_comp: dict[int, pg.Component] = {}
        self._factors: dict[int, pg.Factor] = {}
        self._next_node = 0
        self._next_factor = 0
        self._keyframes: list[str] = []  # hidden keyframes of the open window, oldest first
        # deferred window close: the keyframes to marginalize once its solve is joined
        self._closing: list[str] = []
        # window mode: (parent node, child node, kind) -> (component, its history_gen, fids
        # of the open window's factors of that pair); valid while both still match
        self._pair_fid: dict[tuple[int, int, str], tuple[pg.Component, int, list[int]]] = {}

    clear = reset

    def __repr__(self) -> str:
        """Dimension, frames (the first few), connected components and mode, e.g.
        ``TransformStore(SE(2), 3 frames [O, B1, B2], 1 component, filter, window 10)``."""
        frames = self.frames()
        shown = ", ".join(frames[:6]) + (f", ... (+{len(frames) - 6})" if len(frames) > 6 else "")
        comps = {id(self._node_comp[node]) for node in self._names.values()}
        mode = "batch" if self.auto_solve else "filter"
        if self.window:
            mode += f", window {self.window}"
        dim = f"SE({self._dim})" if self._dim else "dimension unset"
        n, c = len(frames), len(comps)
        return (
            f"TransformStore({dim}, {n} frame{'s' * (n != 1)} [{shown}], "
            f"{c} component{'s' * (c != 1)}, {mode})"
        )

    @property
    def dim(self) -> int | None:
        """2 or 3 (None while the store is empty and no dimension was given)."""
        return self._dim

    def frames(self) -> list[str]:
        """Names of the frames in the store, in insertion order (without the hidden
        keyframes of the sliding window)."""
        return [n for n in self._names if not n.startswith(KEYFRAME_PREFIX)]

    def has_frame(self, frame: str) -> bool:
        return isinstance(frame, str) and frame in self._names

    def is_point(self, frame: str) -> bool:
        """True if the frame is position-only (no orientation in the state)."""
        node = self._node(frame, "frame")
        comp = self._node_comp[node]
        return bool(comp.point[comp.slot[node]])

    def connected(self, a: str, b: str) -> bool:
        """True if a relation (direct or through other frames) links a and b."""
        na, nb = self._node(a, "a"), self._node(b, "b")
        return self._node_comp[na] is self._node_comp[nb]

    def __len__(self) -> int:
        return len(self._names) - len(self._keyframes)

    def __contains__(self, frame: object) -> bool:
        return isinstance(frame, str) and frame in self._names

    def _node(self, frame: Any, what: str) -> int:
        check_name(what, frame)
        node = self._names.get(frame)
        if node is None:
            raise UnknownFrameError(
                f"{what}: unknown frame {frame!r} (known: {_some_frames(self)})"
            )
        return node

    def _components(self) -> list[pg.Component]:
        seen: dict[int, pg.Component] = {}  # in frame insertion order (deterministic)
        for node in self._names.values():
            comp = self._node_comp[node]
            seen.setdefault(id(comp), comp)
        return list(seen.values())

    # ------------------------------------------------------------------ conversions
    def _parse_relation(self, relation: Any, what: str):
        """(dim, Z matrix, kind, residual information) of an UncertainTransform."""
        return self._parse_relation_cov(relation, what)[:4]

    def _parse_relation_cov(self, relation: Any, what: str, fast: bool = True):
        """``store_conversions.parse_relation`` against this store's dimension."""
        return parse_relation(relation, what, self._dim, fast)

    def _make_ut(self, T: np.ndarray, cov: np.ndarray):
        assert self._dim is not None  # set by the first relation
        return ut_from(self._dim, T, cov=cov)

    def _is_point_node(self, node: int) -> bool:
        comp = self._node_comp[node]
        return bool(comp.point[comp.slot[node]])

    def _register(self, name: str, comp: pg.Component) -> int:
        node = self._next_node
        self._next_node += 1
        self._names[name] = node
        self._node_name[node] = name
        self._node_comp[node] = comp
        return node

    def _rename(self, node: int, old: str, new: str) -> None:
        del self._names[old]
        self._names[new] = node
        self._node_name[node] = new

    def _history_ready(self, comp: pg.Component) -> bool:
        """Prepare the component to record one more factor; False if history is off and
        the component's history was already collapsed (nothing to record it against)."""
        if comp.prior_mode != "map":
            return True
        if not self.history:
            return False
        comp.snapshot_prior()  # the map as it is now becomes the prior of later solves
        return True

    def _forget_factors_not_in_use(self) -> None:
        used = set()
        for comp in self._components():
            used.update(comp.factors)
        for fid in list(self._factors):
            if fid not in used:
                del self._factors[fid]

    def _gate_threshold(self, probability: float, dof: int) -> float:
        """The squared distance the gate holds an innovation of ``dof`` dims against."""
        return chi2_threshold(probability, dof)

    # ------------------------------------------------------------------ solving
    def solve(self) -> list[pg.SolveReport]:
        """Batch Gauss-Newton on every component changed since its last solve; returns one
        report per component solved."""
        return [r for c in self._components() if (r := self._solve_component(c)) is not None]

    def _solve_component(
        self, comp: pg.Component, tolerance: float | None = None, iterations: int | None = None
    ) -> pg.SolveReport | None:
        """Gauss-Newton on a dirty component (to ``tolerance``, at most ``iterations``
        iterations: a solve stopped by that cap leaves the component dirty, so that the next
        solve, e.g. the window's closing one, continues to convergence)."""
        comp.settle()
        if not comp.dirty:
            return None
        factors, tol, cap, hidden = self._solve_inputs(comp, tolerance, iterations)
        report = comp.batch_solve(factors, cap, tol, capped=iterations is not None, hidden=hidden)
        if iterations is not None and not report.converged:
            comp.dirty = True
        return report

    def _defer_solve(
        self, comp: pg.Component, tolerance: float | None = None, iterations: int | None = None
    ) -> None:
        """:meth:`_solve_component` launched as a deferred solve (``window_resolve``
        ``deferred`` or ``background``; ``component_deferred``): the component goes on with
        its filter updates, recorded, and takes the solved state with them replayed when it
        is next settled."""
        comp.settle()
        if not comp.dirty:
            return
        factors, tol, cap, hidden = self._solve_inputs(comp, tolerance, iterations)
        comp.pending = PendingSolve(
            clone_for_solve(comp), factors, cap, tol, iterations is not None, hidden,
            background=self.window_resolve == "background", owner=comp,
        )  # fmt: skip
        comp.dirty = False  # as after an inline solve; the updates since set it again

    def _solve_inputs(self, comp: pg.Component, tolerance: float | None, iterations: int | None):
        """(factors, tolerance, iteration cap, hidden slots) of a solve of ``comp``."""
        factors = [self._factors[f] for f in comp.factors]
        tol = self.tolerance if tolerance is None else max(tolerance, self.tolerance)
        cap = self.max_iterations if iterations is None else min(iterations, self.max_iterations)
        hidden = None
        if iterations is not None and self._skip_keyframe_blocks:  # blocks nobody reads
            nodes = (self._names[k] for k in self._keyframes)
            hidden = [comp.slot[nd] for nd in nodes if self._node_comp[nd] is comp]
        return factors, tol, cap, hidden

    def settle(self) -> None:
        """Join every deferred window re-solve (``window_resolve``) and finish a deferred
        window close (its keyframes marginalized): afterwards the state is that of a store
        whose re-solves had all been handed over. No-op in ``inline`` mode. Cost: the wait
        for the worker, the replay of the updates it has not replayed yet."""
        for comp in self._components():
            if isinstance(comp, pg.Component):
                comp.settle()
        closing, self._closing = self._closing, []
        for kf in closing:
            if kf in self._names:
                self._marginalize_now(kf)

    def _marginalize_now(self, frame: str) -> None:  # store_window's marginalize
        raise NotImplementedError

    def _complete(self, comp: pg.Component) -> None:
        """Fill the covariance blocks a capped re-solve left unknown (keyframe x keyframe, see
        ``window_resolve_iterations``) by a full solve, before an operation that reads or keeps the
        whole covariance (a change of gauge, a join, a marginalization that restarts the
        history). No-op (an O(n) check) otherwise."""
        if isinstance(comp, pg.Component):
            comp.settle()
        if self.window_resolve_iterations is not None and comp.unknown_blocks:
            comp.dirty = True
            self._solve_component(comp)

    # ------------------------------------------------------------------ state snapshot
    def _restore_counters(self, state: StoreState | Any, dim: int | None) -> None:
        """Dimension, group and id counters of a state being restored (ValueError naming a
        bad one); shared by the dense and the sparse ``from_state``."""
        for key, value in (("next_node", state.next_node), ("next_factor", state.next_factor)):
            if type(value) is not int or value < 0:
                raise ValueError(f"{key} {value!r}")
        self._dim = dim
        self._g = pg.Group(dim) if dim else None
        self._next_node = state.next_node
        self._next_factor = state.next_factor
        if state.components and self._g is None:
            raise ValueError("components without a dimension")

    def settings(self) -> StoreSettings:
        """The store's settings, as its state and its map files keep them."""
        return StoreSettings(
            dim=self._fixed_dim,
            gate_probability=self.gate_probability,
            auto_solve=self.auto_solve,
            history=self.history,
            window=self.window,
            resolve_every=self.resolve_every,
            window_step=self.window_step,
            window_resolve_iterations=self.window_resolve_iterations,
            max_iterations=self.max_iterations,
            tolerance=self.tolerance,
        )

    def state(self, copy: bool = True) -> StoreState:
        """The complete state of the store (``store_state.StoreState``): ``from_state`` of it
        gives a store that answers every query identically. ``copy=False`` gives views of the
        store's arrays instead of copies (no memory beyond the lists; valid until the store
        next changes: for writing it out). ValueError for a store whose components are not
        the dense ones (another back end). Cost O(frames + factors), plus the copies. A
        deferred re-solve is joined first (:meth:`settle`)."""
        self.settle()
        comps = self._components()
        for comp in comps:
            if not isinstance(comp, pg.Component):
                raise ValueError("state: only the dense store's components have a state snapshot")
        D = self._g.dof if self._g is not None else 0

        def own(a: np.ndarray | None) -> Any:
            return None if a is None else (a.copy() if copy else a)

        cid = {id(c): i for i, c in enumerate(comps)}
        return StoreState(
            settings=self.settings(),
            dim=self._dim,
            next_node=self._next_node,
            next_factor=self._next_factor,
            frames=[
                FrameState(
                    name, node, cid[id(self._node_comp[node])], self._node_comp[node].slot[node]
                )
                for name, node in self._names.items()
            ],
            components=[
                ComponentState(
                    anchor=c.anchor,
                    prior_mode=c.prior_mode,
                    dirty=bool(c.dirty),
                    updates=int(c.updates_since_normalize),
                    nodes=list(c.nodes),
                    T=own(c.T[: c.size]),
                    P=own(c.P[: c.size * D, : c.size * D]),
                    point=own(c.point[: c.size]),
                    prior_nodes=list(c.prior_nodes),
                    prior_T=own(c.prior_T),
                    prior_P=own(c.prior_P),
                    factors=list(c.factors),
                )
                for c in comps
            ],
            factors=[
                FactorState(
                    f.fid, f.parent, f.child, f.kind, own(f.Z), own(f.info), f.source, f.stamp
                )
                for f in self._factors.values()
            ],
        )

    @classmethod
    def from_state(cls, state: StoreState) -> Self:
        """The store whose :meth:`state` is ``state`` (arrays copied in). ValueError naming
        the first defect when ``state`` is not one a store can have: settings, ids, array
        shapes, rigid poses, frame names, frames consistent with their components, joint
        covariances symmetric and positive definite (the gauge, the rotation of position-only
        frames and the unknown blocks between hidden keyframes excepted), informations
        symmetric positive semi-definite. For the dense store only (another back end's
        subclass does not take it)."""
        if not isinstance(state, StoreState):
            raise ValueError("state: not a TransformStore state (a SparseTransformStore's "
                             "is read by SparseTransformStore.from_state)")  # fmt: skip
        s = state.settings
        dim = state.dim
        if s.dim not in (None, 2, 3) or dim not in (None, 2, 3):
            raise ValueError(f"dimension {dim!r}")
        try:
            store = cls(**dataclasses.asdict(s))
        except ValueError as exc:
            raise ValueError(f"settings: {exc}") from None
        store._restore_counters(state, dim)
        comps = [
            store._restore_component(c, f"component {i}") for i, c in enumerate(state.components)
        ]
        store._restore_frames(state.frames, comps)
        for i, c in enumerate(comps):
            hidden = [store._node_name[nd].startswith(KEYFRAME_PREFIX) for nd in c.nodes]
            n = c.size
            P = c.P[: n * c.g.dof, : n * c.g.dof]
            check_component_covariance(P, c.point[:n], c.anchor, hidden, c.g.dim, f"component {i}")
        for f in state.factors:
            if f.bias is not None or f.gains is not None:
                raise ValueError(f"factor {f.fid}: a calibration binding (a sparse store's only)")
            store._restore_factor(f)
        # hidden keyframes of an open sliding window, oldest first (insertion order kept)
        store._keyframes = [n for n in store._names if n.startswith(KEYFRAME_PREFIX)]
        return store

    def _restore_component(self, cs: ComponentState, what: str) -> pg.Component:
        """A component of :meth:`from_state` (checked; not yet linked to frames)."""
        g = self._g
        assert g is not None  # from_state refuses components without a dimension
        n, D, m = len(cs.nodes), g.dof, g.n
        c = pg.Component(g, capacity=max(1, n))
        c.nodes = list(cs.nodes)
        c.slot = {nd: s for s, nd in enumerate(c.nodes)}
        anchor = cs.anchor
        if len(c.slot) != n or type(anchor) is not int or not 0 <= anchor < max(n, 1):
            raise ValueError(f"{what}: nodes or anchor")
        c.T[:n] = check_array(cs.T, f"{what} poses", (n, m, m))
        check_poses(c.T[:n], f"{what} poses")
        c.point[:n] = check_array(cs.point, f"{what} point flags", (n,), np.bool_)
        c.P[: n * D, : n * D] = check_array(
            cs.P, f"{what} covariance", (n * D, n * D), finite=False
        )
        c.anchor = anchor
        if cs.prior_mode not in ("none", "map", "snapshot"):
            raise ValueError(f"{what}: prior mode {cs.prior_mode!r}")
        c.prior_mode = cs.prior_mode
        c.dirty = bool(cs.dirty)
        c.updates_since_normalize = int(cs.updates)
        c.prior_nodes = list(cs.prior_nodes)
        k = len(c.prior_nodes)
        if cs.prior_T is not None:
            c.prior_T = check_array(cs.prior_T, f"{what} prior poses", (k, m, m)).copy()
            check_poses(c.prior_T, f"{what} prior poses")
        if cs.prior_P is not None:
            c.prior_P = check_array(cs.prior_P, f"{what} prior covariance", (None, None)).copy()
            check_information(c.prior_P, f"{what} prior covariance")
        c.factors = list(cs.factors)
        return c

    def _restore_frames(self, frames: list[FrameState], comps: list[pg.Component]) -> None:
        """The frames of :meth:`from_state`, each checked against its component."""
        for fr in frames:
            name, node = fr.name, fr.node
            if not isinstance(name, str) or (
                not name.startswith(KEYFRAME_PREFIX) and frame_name_error(name) is not None
            ):
                raise ValueError(f"frame name {name!r}")
            comp = comps[fr.component] if 0 <= fr.component < len(comps) else None
            if comp is None or comp.slot.get(node) != fr.slot:
                raise ValueError(f"frame {name!r} is inconsistent with its component")
            self._names[name] = node
            self._node_name[node] = name
            self._node_comp[node] = comp
        if sum(c.size for c in comps) != len(self._names):
            raise ValueError("components hold frames that have no name")

    def _restore_factor(self, f: FactorState) -> None:
        """A factor of :meth:`from_state` (checked)."""
        what = f"factor {f.fid}"
        if f.kind not in ("full", "partial", "point"):
            raise ValueError(f"{what}: kind {f.kind!r}")
        g = self._g
        D = g.dof if g is not None else 0
        r = D if f.kind != "point" else (g.dim if g is not None else 0)
        Z = check_array(f.Z, f"{what} measurement", None).copy()
        info = check_array(f.info, f"{what} information", (r, r)).copy()
        check_information(info, f"{what} information")
        self._factors[f.fid] = pg.Factor(
            fid=f.fid, parent=f.parent, child=f.child, kind=f.kind, Z=Z, info=info,
            source=f.source, stamp=f.stamp,
        )  # fmt: skip


def _some_frames(store: StoreCore, limit: int = 8) -> str:
    """A short list of the store's visible frames, for error messages."""
    names = store.frames()
    shown = ", ".join(repr(n) for n in names[:limit])
    more = f", ... ({len(names)} in all)" if len(names) > limit else ""
    return f"[{shown}{more}]" if names else "none yet"
