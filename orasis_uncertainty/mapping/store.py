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
  frames n of a component. ``SparseTransformStore`` (``mapping.sparse_store``) is batch mode
  with the same API and answers on a sparse back end (``mapping.sparse_solver``), for maps of
  thousands of frames; it does not marginalize (yet), so filter mode, the sliding window and
  ``advance`` without ``keep_as`` stay here.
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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from orasis_uncertainty.errors import NotConnectedError, UnknownFrameError
from orasis_uncertainty.geometry.se2 import SE2 as _SE2
from orasis_uncertainty.geometry.se3 import SE3 as _SE3
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["ODOMETRY_SOURCE", "RelationResult", "TransformStore", "relation_result"]

#: ``source`` of an odometry edge: not gated unless ``gate`` is given for that call.
ODOMETRY_SOURCE = "odometry"

#: Name prefix of the sliding window's hidden keyframes (a NUL cannot occur in ROS names).
_KEYFRAME_PREFIX = "\x00keyframe:"

#: Step tolerance of the sliding window's intermediate re-solves (the closing solve of a
#: window uses the store's ``tolerance``).
_RESOLVE_TOLERANCE = 1e-8

#: Window mode: repeated observations of one (parent, child) pair from a frame that did not
#: move are fused into one factor once there are this many (and when the frame becomes a
#: keyframe). Amortizes the fusion's Gauss-Newton (~0.5 ms for a full pose in 2D, nearly
#: independent of the count) over that many observations: ~8 us per observation at 64.
_FUSE_AFTER = 64

#: Rotation information at or below this (relative to the translation block) is "absent":
#: the relation is position-only.
_ZERO_INFO_RTOL = 1e-12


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
def _chi2_threshold(probability: float, dof: int) -> float:
    """chi2_quantile, cached: the gate asks for the same few (probability, dof) pairs."""
    return chi2_quantile(probability, dof)


def _check_name(what: str, name: Any) -> str:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what}: frame names must be non-empty strings, got {name!r}")
    return name


def _check_stamp(stamp: Any) -> float | None:
    if stamp is None:
        return None
    try:
        value = float(stamp)
    except (TypeError, ValueError):
        raise ValueError(f"stamp: must be a number or None, got {stamp!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"stamp: must be finite, got {stamp!r}")
    return value


class TransformStore:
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

    ``resolve_iterations`` (default None: each intermediate re-solve runs Gauss-Newton to a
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
    the window's optimum either way. With ``resolve_iterations=1`` a window of 200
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
        resolve_iterations: int | None = None,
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
        if (
            not isinstance(resolve_every, int)
            or isinstance(resolve_every, bool)
            or resolve_every < 1
        ):
            raise ValueError(f"resolve_every: must be an int >= 1, got {resolve_every!r}")
        if window_step is not None:
            if not isinstance(window_step, int) or isinstance(window_step, bool):
                raise ValueError(f"window_step: must be an int or None, got {window_step!r}")
            if not window:
                raise ValueError("window_step: needs a sliding window (window > 0)")
            if not 1 <= window_step <= window:
                raise ValueError(
                    f"window_step: must lie in [1, window={window}], got {window_step!r}"
                )
        if resolve_iterations is not None and (
            not isinstance(resolve_iterations, int)
            or isinstance(resolve_iterations, bool)
            or resolve_iterations < 1
        ):
            raise ValueError(
                f"resolve_iterations: must be an int >= 1 or None, got {resolve_iterations!r}"
            )
        self.resolve_iterations = resolve_iterations
        self.history = bool(history)
        self.window = window
        self.resolve_every = resolve_every
        self.window_step = window_step
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        #: window mode: combine repeated observations of one pair into one factor (a private
        #: switch for the tests / bench that compare with the factors kept separately)
        self._combine_repeated = True
        #: capped re-solves (resolve_iterations) skip the keyframes' mutual covariance blocks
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
        return [n for n in self._names if not n.startswith(_KEYFRAME_PREFIX)]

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
        _check_name(what, frame)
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
        """(dim, Z, kind, residual information, residual covariance or None).

        The covariance is returned only where it is exact and cheap: the relation's own
        covariance for a full relation whose information is clearly full rank, or the inverse
        of a position-only block (2D). SE(2) relations take a scalar path with the same
        decisions as the general one (it falls back to it near every decision boundary)."""
        if not isinstance(relation, UncertainTransform):
            raise ValueError(
                f"{what}: expected an UncertainTransform, got {type(relation).__name__}"
            )
        if fast and type(relation._mean) is _SE2 and self._dim != 3:
            fast = _parse_se2(relation)
            if fast is not None:
                return fast
        dim, Z, info = _ut_parts(relation)
        if self._dim is not None and dim != self._dim:
            raise ValueError(
                f"{what}: an SE({dim}) relation cannot enter an SE({self._dim}) store "
                "(mismatched dimensions)"
            )
        if not np.isfinite(Z).all():
            raise ValueError(f"{what}: the mean contains non-finite values")
        if not np.isfinite(info).all():
            raise ValueError(f"{what}: the covariance/information contains non-finite values")
        scale = float(np.abs(info).max())
        if scale == 0.0:
            raise ValueError(f"{what}: the relation carries no information (zero information)")
        if float(np.abs(info[dim:, :]).max()) <= _ZERO_INFO_RTOL * scale:
            tt = info[:dim, :dim]
            if dim == 2:  # smallest eigenvalue of a symmetric 2x2, closed form
                a, b, c = float(tt[0, 0]), float(tt[0, 1]), float(tt[1, 1])
                w0 = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
            else:
                w0 = float(np.linalg.eigvalsh(tt)[0])
            if w0 <= _ZERO_INFO_RTOL * scale:
                raise ValueError(
                    f"{what}: position information of rank < {dim} without rotation "
                    "information is not supported"
                )
            return dim, Z, "point", tt.copy(), None
        if dim == 3 and relation._cov is not None and _clearly_full_rank(info):
            return dim, Z, "full", info.copy(), relation._cov
        w = np.linalg.eigvalsh(info)
        kind = "full" if w[0] > _ZERO_INFO_RTOL * float(w[-1]) else "partial"
        return dim, Z, kind, info.copy(), None

    def _make_ut(self, T: np.ndarray, cov: np.ndarray):
        assert self._dim is not None  # set by the first relation
        return _ut_from(self._dim, T, cov=cov)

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
        _check_name("parent", parent)
        _check_name("child", child)
        if parent == child:
            raise ValueError(f"child: a relation of frame {parent!r} to itself is not allowed")
        if source is not None and not isinstance(source, str):
            raise ValueError(f"source: must be a string or None, got {source!r}")
        stamp_v = _check_stamp(stamp)
        prob = None if gate is None and source == ODOMETRY_SOURCE else self._gate_probability(gate)
        dim, Z, kind, info, cov = self._parse_relation_cov(relation, "relation")
        return self._add(parent, child, dim, Z, kind, info, source, stamp_v, prob, cov)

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
        sk = comp.slot[known]
        P = comp.active_cov()
        dk = comp.dims(sk)
        cross = G @ P[dk, :]
        block = G @ P[dk, dk] @ G.T + N
        name = child if new_is_child else parent
        node = self._register(name, comp)
        comp.add_slot(node, comp.T[sk] @ Trel, factor.kind == "point", cross, block)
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
        thr = math.nan if prob is None else _chi2_threshold(prob, factor.rank)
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

    def mahalanobis(self, parent: str, child: str, relation: Any) -> tuple[float, int]:
        """Squared Mahalanobis distance of a relation's innovation against the store, and its
        dof, without adding it (both frames must be connected)."""
        npar, nchi = self._node(parent, "parent"), self._node(child, "child")
        if npar == nchi:
            raise ValueError(f"child: a relation of frame {parent!r} to itself is not allowed")
        comp = self._node_comp[npar]
        if comp is not self._node_comp[nchi]:
            raise ValueError(f"frames {parent!r} and {child!r} are not connected")
        if self.resolve_iterations is not None and _KEYFRAME_PREFIX[0] in (parent[0], child[0]):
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
        if self.resolve_iterations is not None and _KEYFRAME_PREFIX[0] in (a[0], b[0]):
            self._complete(comp)  # a hidden keyframe: its blocks may be unknown
        if self.auto_solve and comp.dirty:
            self._solve_component(comp)
        sb = comp.slot[nb]
        if self._dim == 2 and (fast := _relation_se2(comp, comp.slot[na], sb)) is not None:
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

    def _gate_threshold(self, probability: float, dof: int) -> float:
        """The squared distance the gate holds an innovation of ``dof`` dims against."""
        return _chi2_threshold(probability, dof)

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
        if self.resolve_iterations is not None and any(
            n.startswith(_KEYFRAME_PREFIX) for n in [reference, *frames]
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
        if self.resolve_iterations is not None and any(
            n[0] == _KEYFRAME_PREFIX[0] for n in (a, *frames)
        ):
            self._complete(comp)
        if self.auto_solve and comp.dirty:
            self._solve_component(comp)
        g = self._g
        assert g is not None  # known frames: the group is set
        D, d = g.dof, g.dim
        sa = comp.slot[na]
        slots = [sa] + [comp.slot[nd] for nd in nodes]
        idx = np.concatenate([np.arange(s * D, (s + 1) * D) for s in slots])
        P = comp.active_cov()[np.ix_(idx, idx)]
        rows = []
        means = []
        Ta_inv = g.inv(comp.T[sa])
        k = len(nodes)
        for i, s in enumerate(slots[1:]):
            Tab = Ta_inv @ comp.T[s]
            J = np.zeros((D, (k + 1) * D))
            J[:, :D] = -g.adjoint(g.inv(Tab))
            J[:, (i + 1) * D : (i + 2) * D] = np.eye(D)
            if comp.point[s]:
                J = Tab[:d, :d] @ J[:d]  # translation error, rotated into a's coordinates
                T = np.eye(g.n)
                T[:d, d] = Tab[:d, d]
                Tab = T
            rows.append(J)
            means.append(_SE2.from_matrix(Tab) if d == 2 else _SE3.from_matrix(Tab))
        Jall = np.vstack(rows) if rows else np.zeros((0, (k + 1) * D))
        C = Jall @ P @ Jall.T
        return means, 0.5 * (C + C.T)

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
        _, T, info = _ut_parts(rel)
        rng = np.random.default_rng(seed)
        if np.abs(info[d:, :]).max(initial=0.0) == 0.0 and np.abs(info[:d, :d]).max() > 0:
            cov_t = np.linalg.inv(info[:d, :d])
            t = T[:d, d] + rng.multivariate_normal(np.zeros(d), cov_t, size=samples) @ T[:d, :d].T
        else:
            cov = _ut_cov(rel)
            xi = rng.multivariate_normal(np.zeros(g.dof), cov, size=samples)
            t = (T @ g.exp(xi))[:, :d, d]
        return float(np.mean(np.linalg.norm(t, axis=1) > breadth))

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
        if not comp.dirty:
            return None
        factors = [self._factors[f] for f in comp.factors]
        tol = self.tolerance if tolerance is None else max(tolerance, self.tolerance)
        cap = self.max_iterations if iterations is None else min(iterations, self.max_iterations)
        hidden = None
        if iterations is not None and self._skip_keyframe_blocks:  # blocks nobody reads
            nodes = (self._names[k] for k in self._keyframes)
            hidden = [comp.slot[nd] for nd in nodes if self._node_comp[nd] is comp]
        report = comp.batch_solve(factors, cap, tol, capped=iterations is not None, hidden=hidden)
        if iterations is not None and not report.converged:
            comp.dirty = True
        return report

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
        _check_stamp(stamp)
        if self._is_point_node(node):
            raise ValueError(f"frame: {frame!r} is position-only; it cannot move")
        _dim, M, kind, info = self._parse_relation(motion, "motion")
        if kind != "full":
            raise ValueError("motion: must have a full-rank covariance")
        if keep_as is not None:
            _check_name("keep_as", keep_as)
            if keep_as in self._names:
                raise ValueError(f"keep_as: frame {keep_as!r} already exists")
            self._rename(node, frame, keep_as)
            try:
                self.add_relation(keep_as, frame, motion, source="advance", stamp=stamp, gate=False)
            except Exception:
                self._rename(node, keep_as, frame)
                raise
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
            self._factors[fid] = _compose_factor(self._g, self._factors[fid], M, Q)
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

    def _keep_keyframe(self, frame: str, node: int, motion: Any, stamp: float | None) -> None:
        """advance(keep_as=hidden keyframe); closes the window after ``window`` keyframes."""
        kf = f"{_KEYFRAME_PREFIX}{node}"
        self._rename(node, frame, kf)
        try:
            self.add_relation(kf, frame, motion, source="advance", stamp=stamp, gate=False)
        except Exception:
            self._rename(node, kf, frame)
            raise
        self._fuse_node_pairs(node)
        self._keyframes.append(kf)
        if len(self._keyframes) >= self.window:
            self._close_window()
        elif len(self._keyframes) % self.resolve_every == 0:
            # relinearize the open window; a step below 1e-8 (m, rad) is left to the next
            # solve (Gauss-Newton's next step would be ~1e-16: below round-off of the map)
            self._solve_component(
                self._node_comp[node], _RESOLVE_TOLERANCE, self.resolve_iterations
            )

    def _complete(self, comp: pg.Component) -> None:
        """Fill the covariance blocks a capped re-solve left unknown (keyframe x keyframe, see
        ``resolve_iterations``) by a full solve, before an operation that reads or keeps the
        whole covariance (a change of gauge, a join, a marginalization that restarts the
        history). No-op (an O(n) check) otherwise."""
        if self.resolve_iterations is not None and comp.unknown_blocks:
            comp.dirty = True
            self._solve_component(comp)

    def _rename(self, node: int, old: str, new: str) -> None:
        del self._names[old]
        self._names[new] = node
        self._node_name[node] = new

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
            self.marginalize(kf)  # (also drops it from self._keyframes)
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
        if self._keyframes:
            self._close_window(everything=True)

    def marginalize(self, frame: str) -> None:
        """Remove a frame, keeping what it told about the others (their joint covariance)."""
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

    # ------------------------------------------------------------------ copies
    def copy(self) -> TransformStore:
        """An independent copy of the store (frames, relations, map, window), e.g. for a
        trial update that is then thrown away. The geometry helpers (``pose_graph.Group``,
        stateless) are shared; everything else is copied, so nothing done to one changes the
        other."""
        import copy

        memo: dict[int, Any] = {}
        for g in [self._g, *(c.g for c in self._components())]:
            if g is not None:
                memo[id(g)] = g
        return copy.deepcopy(self, memo)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str) -> None:
        """Write the store to an SQLite file (atomic: a crash leaves the old file intact)."""
        from orasis_uncertainty.mapping.persistence import save_store

        save_store(self, path)

    @classmethod
    def load(cls, path: str) -> TransformStore:
        """Read a store written by :meth:`save` (exact round trip)."""
        from orasis_uncertainty.mapping.persistence import load_store

        return load_store(path)


# ---------------------------------------------------------------------- UT adapters
def relation_result(dim: int, g: pg.Group, Tab: np.ndarray, C: np.ndarray, point_b: bool):
    """The UncertainTransform ``relation`` returns for mean ``Tab`` and right-perturbation
    covariance ``C`` of the relative pose: full, or for a position-only child b the
    information of its position (``inv(R C_t R^T)``, zero on the rotation, identity
    rotation)."""
    if not point_b:
        return _ut_internal(dim, Tab, C)
    d = g.dim
    R = Tab[:d, :d]
    Ct = R @ C[:d, :d] @ R.T
    Lt = np.linalg.inv(Ct)
    info = np.zeros((g.dof, g.dof))
    info[:d, :d] = Lt
    info[:d, :d] += Lt.T
    info[:d, :d] *= 0.5
    T = np.eye(g.n)
    T[:d, d] = Tab[:d, d]
    return _ut_internal(dim, T, info=info)


def _ut_parts(ut: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """(dim, homogeneous mean, right-perturbation information) of an UncertainTransform."""
    mean = ut.mean
    M = np.asarray(mean.matrix(), dtype=np.float64)
    dim = M.shape[0] - 1
    info = _ut_info(ut)
    return dim, M, info


#: ``_clearly_full_rank`` accepts an eigenvalue ratio bound above this (the rank decision
#: itself is at ``_ZERO_INFO_RTOL``; the margin makes round-off irrelevant to it).
_CLEAR_RTOL = 1e-6


def _clearly_full_rank(info: np.ndarray) -> bool:
    """True if the SPD ``info`` certainly has eigenvalue ratio min/max >= ``_CLEAR_RTOL``.

    With eigenvalues l_1 <= ... <= l_k: det <= l_1 l_k^(k-1), and l_k <= the largest
    absolute row sum (Gershgorin), so l_1 / l_k >= det / l_k^k >= det / rowsum^k. This
    decides "full" (the kind the eigen-decomposition would give) without one; otherwise the
    caller decides with one."""
    top = float(np.abs(info).sum(axis=1).max())
    if not top > 0.0:
        return False
    return float(np.linalg.det(info)) > _CLEAR_RTOL * top ** info.shape[0]


def _parse_se2(ut: Any):
    """Scalar version of ``_parse_relation_cov`` for an SE(2) relation, or None to use the
    general path (a boundary case, or an input the general path must judge: it raises the
    errors). Same decisions; values equal to round-off (the 3x3 Cholesky and inverse
    written out)."""
    m = ut._mean
    x, y, t = m._x, m._y, m._t
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(t)):
        return None
    c, s = math.cos(t), math.sin(t)
    Z = np.array([c, -s, x, s, c, y, 0.0, 0.0, 1.0]).reshape(3, 3)
    C = ut._cov
    if C is None:  # information form: position-only (or partial, general path)
        (l00, l01, l02), (l10, l11, l12), (l20, l21, l22) = ut._info.tolist()
        vals = (l00, l01, l02, l10, l11, l12, l20, l21, l22)
        if not all(map(math.isfinite, vals)):
            return None
        scale = max(map(abs, vals))
        if scale == 0.0 or max(abs(l20), abs(l21), abs(l22)) > _ZERO_INFO_RTOL * scale:
            return None
        w0 = 0.5 * (l00 + l11) - math.hypot(0.5 * (l00 - l11), l01)
        if not w0 > 2.0 * _ZERO_INFO_RTOL * scale:
            return None
        # residual covariance of the whitening the general path would use (its Cholesky
        # reads the lower triangle): inverse of [[l00, l10], [l10, l11]]
        det = l00 * l11 - l10 * l10
        if not det > 0.0:
            return None
        tt = np.array([l00, l01, l10, l11]).reshape(2, 2)
        R = np.array([l11 / det, -l10 / det, -l10 / det, l00 / det]).reshape(2, 2)
        return 2, Z, "point", tt, R
    (c00, _c01, _c02), (c10, c11, _c12), (c20, c21, c22) = C.tolist()
    # Cholesky C = L L^T (lower triangle, as LAPACK's), pivots well away from zero
    if not c00 > 0.0:
        return None
    L00 = math.sqrt(c00)
    L10 = c10 / L00
    L20 = c20 / L00
    p11 = c11 - L10 * L10
    if not p11 > 1e-8 * c11:
        return None
    L11 = math.sqrt(p11)
    L21 = (c21 - L20 * L10) / L11
    p22 = c22 - L20 * L20 - L21 * L21
    if not p22 > 1e-8 * c22:
        return None
    L22 = math.sqrt(p22)
    # info = L^-T L^-1
    i00, i11, i22 = 1.0 / L00, 1.0 / L11, 1.0 / L22
    i10 = -L10 * i00 * i11
    i21 = -L21 * i11 * i22
    i20 = -(L20 * i00 + L21 * i10) * i22
    f00 = i00 * i00 + i10 * i10 + i20 * i20
    f01 = i10 * i11 + i20 * i21
    f02 = i20 * i22
    f11 = i11 * i11 + i21 * i21
    f12 = i21 * i22
    f22 = i22 * i22
    if not all(map(math.isfinite, (f00, f01, f02, f11, f12, f22))):
        return None
    # clearly full rank (see _clearly_full_rank): then the rotation row is not ~0 either
    a01, a02, a12 = abs(f01), abs(f02), abs(f12)
    top = max(f00 + a01 + a02, a01 + f11 + a12, a02 + a12 + f22)
    if not (i00 * i11 * i22) ** 2 > _CLEAR_RTOL * top**3:
        return None  # not clearly full rank: the general path decides
    info = np.array([f00, f01, f02, f01, f11, f12, f02, f12, f22]).reshape(3, 3)
    return 2, Z, "full", info, C


def _ut_info(ut: Any) -> np.ndarray:
    if getattr(ut, "is_partial", False):
        return np.array(ut.information, dtype=np.float64)
    cov = np.asarray(ut.cov, dtype=np.float64)
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(
            "relation: the covariance is singular; give partial relations in information form"
        ) from None
    Linv = np.linalg.inv(L)
    return Linv.T @ Linv


def _ut_cov(ut: Any) -> np.ndarray:
    return np.asarray(ut.cov, dtype=np.float64)


def _compose_factor(g: pg.Group, f: pg.Factor, M: np.ndarray, Q: np.ndarray) -> pg.Factor:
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


def _relation_se2(comp: pg.Component, sa: int, sb: int):
    """``relation`` for SE(2) in float arithmetic: mean T_a^-1 T_b and covariance
    J [S_aa S_ab; S_ba S_bb] J^T, J = [-Ad(T_ab^-1), I] (as Component.relative); for a point
    child the information of its position, inv(R C_t R^T), zero on the rotation (None if
    that covariance is not positive definite: the general code handles it)."""
    (a00, a01, ax), (a10, a11, ay), _ = comp.T[sa].tolist()
    (b00, b01, bx), (b10, b11, by), _ = comp.T[sb].tolist()
    r00 = a00 * b00 + a10 * b10
    r10 = a01 * b00 + a11 * b10
    dx, dy = bx - ax, by - ay
    tx = a00 * dx + a10 * dy
    ty = a01 * dx + a11 * dy
    th = math.atan2(r10, r00)
    mean = _SE2.unchecked(tx, ty, math.pi if th == -math.pi else th)
    # Ad(T_ab^-1) = [[c, -s, my], [s, c, -mx], [0, 0, 1]] with (c, s) = (r00, r01), the
    # first column of R_ab^T (as Group.adjoint1 reads it), m = -R_ab^T t_ab
    r01 = a00 * b01 + a10 * b11
    r11 = a01 * b01 + a11 * b11
    mx = -(r00 * tx + r10 * ty)
    my = -(r01 * tx + r11 * ty)
    J = np.array([-r00, r01, -my, 1.0, 0.0, 0.0, -r01, -r00, mx, 0.0, 1.0, 0.0,
                  0.0, 0.0, -1.0, 0.0, 0.0, 1.0]).reshape(3, 6)  # fmt: skip
    idx = pg.index_pair(3 * sa, 3 * sb, 3)
    Pj = comp.P[idx][:, idx]
    C = J @ Pj @ J.T
    if not comp.point[sb]:
        C += C.T
        C *= 0.5
        return _ut_internal(2, None, C, mean=mean)
    # translation block R C_t R^T (R = R_ab), its inverse as the information
    (c00, c01, _), (c10, c11, _), _ = C.tolist()
    c, s = r00, r10
    b = 0.5 * (c01 + c10)
    cs = c * s
    v00 = c00 * c * c - 2.0 * b * cs + c11 * s * s
    v01 = (c00 - c11) * cs + b * (c * c - s * s)
    v11 = c00 * s * s + 2.0 * b * cs + c11 * c * c
    det = v00 * v11 - v01 * v01
    if not det > 0.0:
        return None
    info = np.array([v11 / det, -v01 / det, 0.0, -v01 / det, v00 / det, 0.0, 0.0, 0.0, 0.0])
    return _ut_internal(2, None, info=info.reshape(3, 3), mean=_SE2.unchecked(tx, ty, 0.0))


def _ut_internal(
    dim: int, T: np.ndarray | None, cov: np.ndarray | None = None, info=None, mean=None
):
    """UncertainTransform of a store result, through the unchecked constructors: T is a
    homogeneous matrix with an orthonormal rotation (the store keeps them so), ``cov`` a
    symmetric PSD covariance or ``info`` a symmetric PSD information matrix (ownership of
    the arrays passes to the result)."""
    if mean is None:
        assert T is not None  # the matrix when no mean is given
        if dim == 2:
            th = math.atan2(T[1, 0], T[0, 0])
            mean = _SE2.unchecked(float(T[0, 2]), float(T[1, 2]), math.pi if th == -math.pi else th)
        else:
            mean = _SE3.unchecked(T[:3, :3].copy(), T[:3, 3].copy())
    if info is not None:
        return UncertainTransform.unchecked(mean, None, info)
    return UncertainTransform.unchecked(mean, cov)


def _ut_from(dim: int, T: np.ndarray, cov: np.ndarray | None = None, info=None):
    from orasis_uncertainty.geometry import se2, se3
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
    if info is not None:
        return UncertainTransform.from_information(mean, info)
    return UncertainTransform(mean, cov)


def _some_frames(store: TransformStore, limit: int = 8) -> str:
    """A short list of the store's visible frames, for error messages."""
    names = store.frames()
    shown = ", ".join(repr(n) for n in names[:limit])
    more = f", ... ({len(names)} in all)" if len(names) > limit else ""
    return f"[{shown}{more}]" if names else "none yet"
