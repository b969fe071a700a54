"""The estimator's decisions, without ROS: what the ``estimator`` node and the offline replay share.

An :class:`Estimator` holds a :class:`~orasis_uncertainty.mapping.store.TransformStore` and decides
what goes into it. It takes core types (``UncertainTransform``, ``SE2``/``SE3``) and stamps in
float seconds, never messages; the node (``orasis_uncertainty.ros.estimator_node``) only
translates messages into these calls and the answers back into messages.

Frames (REP 105): ``odom_frame`` and ``base_frame``; the base frame *moves* (robot-centric:
odometry advances it and the store marginalizes the old pose); beacons are named by
observations; any other frame can come from :meth:`Estimator.add_relation`.

Conventions: every covariance here is the core's right perturbation ``T = mean . Exp(xi)``,
tangent (x, y, theta) in 2D and (x, y, z, rx, ry, rz) in 3D. Stamps are float seconds.

Rules (each one a counted reason, see :data:`REJECT_REASONS`): every refused input leaves the
store unchanged.

- Stamps per stream must not go backwards (``"out_of_order"``; odometry must strictly
  increase). Time policy (no single message can reset the store or move its time):

  - a negative stamp, or one more than ``max_stamp_lead`` seconds ahead of the clock
    (:attr:`Estimator.clock`, when set: the node's ROS clock) is ``"bad_stamp"``;
  - a stamp more than ``time_jump_threshold`` seconds away from the newest accepted stamp
    (either way) is ``"bad_stamp"``; it is evidence of a time jump when it is ahead, or
    behind and older than the last accepted input of its own stream (odometry, one beacon's
    observations, one relation pair: a stream that went back); the jump is believed once
    ``time_jump_evidence`` such inputs agree (same direction, stamps within
    ``time_jump_threshold`` of each other, no input accepted on the old timeline in between)
    and, when the epoch has accepted more than one input kind (odometry, observations,
    relations), come from at least two kinds. A believed jump back (a bag loop) resets the
    store (``"time_jump"`` warning) and the input that completed the evidence is the first
    of the new epoch; a believed jump ahead (all streams silent for a while) is accepted as
    it is (``"time_leap"`` warning). A jump ahead that the clock vouches for (the stamp
    within ``time_jump_threshold`` of it) needs no evidence. Overload cannot fake a jump: an
    input late in its queue is newer than its stream's last one, so it is refused but is no
    evidence, and the accepted inputs of the other streams clear the evidence;
  - :meth:`Estimator.clock_jumped` (the node calls it when /clock goes back under
    ``use_sim_time``) resets at once.
- An observation older than the newest odometry by more than ``max_observation_delay`` is
  ``"stale"``: the base has moved since (within the delay it is applied to the current base,
  an approximation the docstring of :meth:`Estimator.observe` states).
- Flood protection: a token bucket per stream (odometry; each observed beacon; each relation
  pair) driven by the stamps, refilling at ``max_*_rate`` with a burst of ``rate_burst`` seconds'
  worth (at least 2 tokens); excess inputs are ``"rate_limited"``.
- Limits: at most ``max_beacons`` beacons, ``max_frames`` frames in the store and
  ``max_relation_pairs`` distinct ``add_relation`` pairs tracked (``"too_many_beacons"``,
  ``"too_many_frames"``, ``"too_many_relation_pairs"``); frame names must pass
  :func:`frame_name_error` (``"bad_frame_name"``: ROS-style names, at most
  ``MAX_FRAME_NAME`` characters, no control characters, nothing starting with ``__``, so the
  store's internal frames cannot be named from outside). A refused input leaves no trace
  beyond its counter (no per-name state is kept for it).
- Gating: an observation of a known beacon whose squared Mahalanobis distance exceeds the
  chi-square quantile of ``gate_probability`` (degrees of freedom of the observation) is
  ``"gated"`` and not merged at the time.
- Recovery (``recovery``, on by default; see :meth:`Estimator._try_recovery`): gated
  observations are kept for ``recovery_span`` seconds (at most ``RECOVERY_MAX_READINGS``),
  carried to the current base by the odometry since. When they cover at least
  ``recovery_min_beacons`` distinct beacons and agree on one common correction of the base
  pose (a joint compatibility test, Neira & Tardos 2001: the squared residual after the best
  base-pose offset, with the store's joint covariance, within the chi-square quantile of
  ``recovery_probability`` at sum(ranks) - pose dof degrees of freedom), that is taken as
  evidence of unmodelled motion (a wheel slip, a kidnap): the base gets one extra
  process-noise step of the posterior second moment of that offset and the kept readings
  are re-applied through the normal gated update. Counted as ``warnings["recovery"]``
  (events) and ``warnings["recovered_observation"]`` (readings admitted by them); the
  observation that completed the evidence returns ``Outcome(True, "recovery", ...)``. A lone
  outlier, or readings that do not agree on one offset, stay rejected. Cost: nothing while
  no observation is gated; a gated one, once the candidates cover enough beacons, costs one
  to three passes (a copy of the store and one update per candidate each) per candidate set
  tested, at most two sets.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from orasis_uncertainty.estimation.config import (
    ODOMETRY_COVARIANCE_MODES,
    REJECT_REASONS,
    EstimatorConfig,
    Outcome,
    motion_noise_covariance,
    pose_dim,
)
from orasis_uncertainty.estimation.recovery import (
    RECOVERY_MAX_READINGS,
    GatedReading,
    Recovery,
    is_point,
)
from orasis_uncertainty.estimation.time_policy import TimePolicy, TokenBucket
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.frames import MAX_FRAME_NAME, frame_name_error, short_name
from orasis_uncertainty.mapping.store import RelationResult, TransformStore
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "MAX_FRAME_NAME",
    "ODOMETRY_COVARIANCE_MODES",
    "RECOVERY_MAX_READINGS",
    "REJECT_REASONS",
    "Estimator",
    "EstimatorConfig",
    "Outcome",
    "frame_name_error",
    "motion_noise_covariance",
    "short_name",
]


def _floor_psd(C: np.ndarray, floor: float) -> np.ndarray:
    """Symmetrize and clip eigenvalues to at least ``floor``."""
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    if w[0] >= floor:
        return C
    w = np.maximum(w, floor)
    return (V * w) @ V.T


class Estimator(TimePolicy, Recovery):
    """Robot-centric estimator of beacons relative to a moving base (see module docstring).

    Inputs (each returns an :class:`Outcome`; a refused one leaves the store unchanged):

    - :meth:`odometry` (pose of base in odom, absolute, as an odometry source publishes it),
      or :meth:`odometry_increment` (D_base_old,base_new directly, for sources that integrate
      themselves, e.g. the MRCLAM replay);
    - :meth:`observe` (D_frame,beacon from the base or a mounted sensor);
    - :meth:`add_relation` (any known relation D_parent,child);
    - :meth:`reject` (count a refusal decided elsewhere, e.g. a malformed message).

    Queries: :meth:`estimate` (D_output,beacon), :meth:`relation`, :attr:`beacons`,
    :attr:`rejected`, :attr:`accepted`, :attr:`warnings`, :attr:`stamp`.
    """

    def __init__(self, config: EstimatorConfig | None = None, store: TransformStore | None = None):
        self.config = config or EstimatorConfig()
        self.config.validate()
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.warnings: Counter[str] = Counter()
        #: The current time [s] for the far-future check (the node's ROS clock), or None;
        #: a callable returning None (no time yet, e.g. no /clock) disables the check.
        self.clock: Callable[[], float | None] | None = None
        self._new_epoch(store)

    # ------------------------------------------------------------------ state
    def _new_epoch(self, store: TransformStore | None = None) -> None:
        if store is None:
            store = TransformStore(
                dim=self.config.dim,
                gate_probability=min(self.config.gate_probability, 0.999999999),
                auto_solve=False,
                window=self.config.window,
                window_resolve_iterations=self.config.window_resolve_iterations,
                resolve_every=self.config.window_resolve_every,
            )
        store.window_resolve = self.config.window_resolve  # not saved with a map file
        self.store = store
        self._beacons: dict[str, None] = {}  # ordered set
        for frame in self._store_frames():
            if frame not in self._reserved():
                self._beacons[frame] = None
        self._prev_odom: UncertainTransform | SE2 | SE3 | None = None
        self._odom_stamp: float | None = None
        self._stream_stamps: dict[tuple, float] = {}
        self._buckets: dict[tuple, TokenBucket] = {}
        self._newest: float | None = None
        self._jump_evidence: list[tuple[str, float, bool]] = []  # (kind, stamp, ahead)
        self._kinds: set[str] = set()  # input kinds accepted in this epoch
        self._pending: list[GatedReading] = []  # recovery candidates, oldest first
        self._accepted_seq = 0  # accepted observations of the epoch (candidates after the last)
        self.last_update: float | None = None
        #: Incremented by every change of the store (accepted input, reset, load, set_config).
        self.version = getattr(self, "version", 0) + 1
        self._estimates_cache: tuple[int, list] | None = None

    def _reserved(self) -> set[str]:
        """The robot's own frame names (cached per config object; configs are frozen)."""
        cfg = self.config
        cache = getattr(self, "_reserved_cache", None)
        if cache is None or cache[0] is not cfg:
            cache = self._reserved_cache = (
                cfg,
                {cfg.base_frame, cfg.odom_frame, *cfg.sensor_mounts},
            )
        return cache[1]

    def reset(self) -> None:
        """Empty the store and forget stamps (counters are kept; ``resets`` counts it)."""
        self.warnings["reset"] += 1
        self._new_epoch()

    def set_config(self, **changes) -> None:
        """Change settings at run time (validated first; the store is kept).

        Frames, ``dim``, ``window``, ``window_resolve_iterations``, ``window_resolve`` and
        ``window_resolve_every`` (the store is built with them) cannot change without a reset
        (ValueError).
        """
        new = replace(self.config, **changes)
        new.validate()
        fixed = ("dim", "base_frame", "odom_frame", "window", "window_resolve_iterations")
        for name in (*fixed, "window_resolve", "window_resolve_every"):
            if getattr(new, name) != getattr(self.config, name):
                raise ValueError(f"{name}: cannot change at run time (reset the estimator)")
        self.config = new
        self._buckets.clear()
        if not new.recovery:
            self._pending.clear()
        self.version += 1

    @property
    def stamp(self) -> float | None:
        """The newest accepted stamp (the time the store's state refers to)."""
        return self.last_update

    @property
    def beacons(self) -> list[str]:
        """Beacon names in the order they were first seen (or loaded)."""
        return list(self._beacons)

    # ------------------------------------------------------------------ store adapter
    def _store_frames(self) -> list[str]:
        return list(self.store.frames())

    def _store_add(self, parent: str, child: str, ut: UncertainTransform, stamp: float):
        """add_relation with the configured gate; returns the store's RelationResult."""
        p = self.config.gate_probability
        gate = False if p >= 1.0 else p
        return self.store.add_relation(parent, child, ut, stamp=stamp, gate=gate)

    def _store_advance(self, increment: UncertainTransform, stamp: float) -> None:
        self.store.advance(self.config.base_frame, increment, stamp=stamp)
        if self._pending:
            self._carry_pending(increment, stamp)

    # ------------------------------------------------------------------ helpers
    def reject(self, reason: str, detail: str = "") -> Outcome:
        """Count a refused input under ``reason`` and return the refusal."""
        self.rejected[reason] += 1
        return Outcome(False, reason, detail)

    def clock_jumped(self) -> None:
        """The clock went back (e.g. /clock under use_sim_time: a bag loop): reset at once."""
        self.warnings["time_jump"] += 1
        self._new_epoch()

    def _check_dim(self, pose: SE2 | SE3) -> Outcome | None:
        if pose_dim(pose) != self.config.dim:
            return self.reject("wrong_dimension", f"expected {self.config.dim}D")
        return None

    # ------------------------------------------------------------------ odometry
    def odometry(self, pose: UncertainTransform | SE2 | SE3, stamp: float) -> Outcome:
        """Pose of ``base_frame`` in ``odom_frame`` at ``stamp`` (right-perturbation covariance).

        A bare SE2/SE3 (or a partial transform) means "covariance unknown": the increment's
        covariance then comes from the motion-noise model. The first message of an epoch adds
        D_odom,base (its covariance floored to PSD; an odom frame left from a loaded map is
        marginalized first, since odometry restarts); each later one advances the base by
        D = P_prev^-1 P_new with covariance ``Ad(D^-1) C_prev Ad(D^-1)^T`` subtracted from
        ``C_new`` and floored to PSD
        (``"difference"``, exact to first order when P_new = P_prev D with D independent of
        P_prev), or the motion-noise model (``"motion_model"``).
        """
        mean = pose.mean if isinstance(pose, UncertainTransform) else pose
        if (bad := self._check_dim(mean)) is not None:
            return bad
        key = ("odometry",)
        pre = self._check_time(key, stamp, strict=True)
        if not pre.accepted:
            return pre
        prev = self._prev_odom
        try:
            if prev is None:
                self._anchor(UncertainTransform(mean, self._anchor_covariance(pose)), stamp)
            else:
                self._store_advance(self._increment(prev, pose), stamp)
        except ValueError as exc:
            return self.reject("store_error", str(exc))
        self._prev_odom = pose
        self._odom_stamp = stamp
        self._commit_time(key, stamp)
        self.accepted["odometry"] += 1
        return pre

    def _anchor(self, odom_base: UncertainTransform, stamp: float) -> None:
        """First odometry of an epoch: D_odom,base enters the store (odom is re-anchored)."""
        odom = self.config.odom_frame
        if self.store.has_frame(odom):
            self.store.remove_frame(odom)
        self._store_add(odom, self.config.base_frame, odom_base, stamp)

    def _identity_floor(self) -> UncertainTransform:
        n = 3 if self.config.dim == 2 else 6
        ident = SE2.identity() if self.config.dim == 2 else SE3.identity()
        return UncertainTransform(ident, np.eye(n) * self.config.motion_noise_floor)

    def _anchor_covariance(self, pose) -> np.ndarray:
        n = 3 if self.config.dim == 2 else 6
        floor = self.config.motion_noise_floor
        if self._has_cov(pose):
            return _floor_psd(np.asarray(pose.cov, dtype=float), floor)
        return np.eye(n) * floor

    def _has_cov(self, pose) -> bool:
        return isinstance(pose, UncertainTransform) and not getattr(pose, "is_partial", False)

    def _increment(self, prev, new) -> UncertainTransform:
        pm = prev.mean if isinstance(prev, UncertainTransform) else prev
        nm = new.mean if isinstance(new, UncertainTransform) else new
        D = pm.inverse() @ nm
        floor = self.config.motion_noise_floor
        if (
            self.config.odometry_covariance == "difference"
            and self._has_cov(prev)
            and self._has_cov(new)
        ):
            A = D.inverse().adjoint()
            C = np.asarray(new.cov) - A @ np.asarray(prev.cov) @ A.T
            cov = _floor_psd(C, floor)
        else:
            if self.config.odometry_covariance == "difference":
                self.warnings["odometry_covariance_unknown"] += 1
            cov = motion_noise_covariance(D, self.config.motion_noise, floor)
        return UncertainTransform(D, cov)

    def odometry_increment(self, increment: UncertainTransform, stamp: float) -> Outcome:
        """Advance the base by D_base_old,base_new = ``increment`` (covariance as given).

        For sources that integrate motion themselves (offline replay). The first call of an
        epoch anchors D_odom,base at the identity (floor covariance).
        """
        if (bad := self._check_dim(increment.mean)) is not None:
            return bad
        key = ("odometry",)
        pre = self._check_time(key, stamp, strict=True)
        if not pre.accepted:
            return pre
        try:
            if self._prev_odom is None:
                anchor = self._identity_floor()
                self._anchor(anchor, stamp)
                self._prev_odom = anchor.mean
            self._store_advance(increment, stamp)
        except ValueError as exc:
            return self.reject("store_error", str(exc))
        self._odom_stamp = stamp
        self._commit_time(key, stamp)
        self.accepted["odometry"] += 1
        return pre

    # ------------------------------------------------------------------ observations
    def observe(
        self, frame: str, beacon: str, observation: UncertainTransform, stamp: float
    ) -> Outcome:
        """Observation D_frame,beacon at ``stamp``; ``frame`` is the base or a mounted sensor.

        A frame with a reading model (``config.reading_models``) has its reading's translation
        covariance replaced by the model evaluated at the predicted point in that frame (the
        store's D_base,beacon carried into the frame by the mount's mean; the measured point
        for a beacon not known yet). The prediction is the map's before this reading, so it
        does not depend on the reading's own noise; the store's iterated update then
        relinearizes the relation with that covariance.
        A sensor observation becomes D_base,beacon = D_base,sensor o D_sensor,beacon (the
        mount's covariance is compounded in each time, i.e. treated as independent per
        observation). It is applied to the *current* base: an observation up to
        ``max_observation_delay`` older than the newest odometry is accepted with that
        approximation, an older one is ``"stale"``. Gated against the store's prediction.
        """
        cfg = self.config
        if (bad := self._check_dim(observation.mean)) is not None:
            return bad
        if not frame or not beacon:
            return self.reject("empty_frame", "observing frame or beacon name is empty")
        if frame != cfg.base_frame and frame not in cfg.sensor_mounts:
            return self.reject("unknown_frame", f"observing frame {short_name(frame)} is not known")
        if beacon in self._reserved():
            return self.reject("frame_conflict", f"beacon {beacon!r} is a robot frame")
        if beacon not in self._beacons and (bad := self._new_frames_error((beacon,), True)):
            return bad
        key = ("observation", beacon)
        pre = self._check_time(key, stamp, strict=False)
        if not pre.accepted:
            return pre
        if self._odom_stamp is not None and stamp < self._odom_stamp - cfg.max_observation_delay:
            return self.reject(
                "stale", f"observation {self._odom_stamp - stamp:.3f} s older than odometry"
            )
        rel = observation
        model = cfg.reading_models.get(frame)
        if model is not None:
            try:
                rel = self._modelled(frame, beacon, observation, model)
            except ValueError as exc:
                return self.reject("store_error", f"reading model: {exc}")
        if frame != cfg.base_frame:
            rel = cfg.sensor_mounts[frame].compound(rel, **self._method())
        try:
            if rel.is_partial and not self.store.has_frame(cfg.base_frame):
                # a position-only relation cannot introduce its parent: until odometry
                # arrives, the base sits at the odom origin (re-anchored by the first odometry)
                self._anchor(self._identity_floor(), stamp)
            result = self._store_add(cfg.base_frame, beacon, rel, stamp)
        except ValueError as exc:
            return self.reject("store_error", str(exc))
        if not result.accepted:
            if cfg.recovery and result.reason == "gate":
                self._pending.append(GatedReading(beacon, rel, stamp, self._accepted_seq))
                self._prune_pending(stamp)
                recovered = self._try_recovery(key, stamp, pre.reset)
                if recovered is not None:
                    return recovered
            return self._gated(result, beacon, pre.reset)
        self._commit_time(key, stamp)
        self._beacons[beacon] = None
        self.accepted["observation"] += 1
        self._accepted_seq += 1
        d2 = float(result.distance2)
        return Outcome(True, pre.reason, "", beacon, None if math.isnan(d2) else d2, pre.reset)

    def _new_frames_error(self, names: tuple[str, ...], beacon: bool = False) -> Outcome | None:
        """Refusal of an input that would add the frames among ``names`` the store does not
        have yet: a bad name, or beyond ``max_frames`` (and ``max_beacons`` when the new
        frame is a ``beacon``); None if fine.
        Costs one name check per name; the limits are counted only when a frame is new."""
        cfg = self.config
        new = []
        for name in names:
            if (err := frame_name_error(name)) is not None:
                return self.reject("bad_frame_name", f"frame {short_name(name)} {err}")
            if name not in self._beacons and not self.store.has_frame(name):
                new.append(name)
        if not new:
            return None
        if beacon and len(self._beacons) + len(new) > cfg.max_beacons:
            return self.reject(
                "too_many_beacons", f"already {len(self._beacons)} beacons (max_beacons)"
            )
        frames = len(self._store_frames())
        if frames + len(new) > cfg.max_frames:
            return self.reject("too_many_frames", f"already {frames} frames (max_frames)")
        return None

    def _modelled(
        self, frame: str, beacon: str, reading: UncertainTransform, model: RangeBearingModel
    ) -> UncertainTransform:
        """The reading with its translation covariance from ``model`` at the predicted point."""
        cfg = self.config
        d = cfg.dim
        point = is_point(reading, d)
        if reading.is_partial and not point:
            return reading  # a rank-deficient pose reading: the law does not describe it
        mean = reading.mean
        predicted = np.asarray(mean.translation, dtype=float)
        store = self.store
        base = cfg.base_frame
        if store.has_frame(beacon) and store.has_frame(base) and store.connected(base, beacon):
            seen = store.relation(base, beacon).mean
            if frame != base:
                seen = cfg.sensor_mounts[frame].mean.inverse() @ seen
            predicted = np.asarray(seen.translation, dtype=float)
        cov_t = model.point_covariance(predicted)
        if point:
            info = np.zeros((mean.dof, mean.dof))
            info[:d, :d] = np.linalg.inv(cov_t)
            return UncertainTransform.from_parent_information(mean, info)
        cov = np.array(reading.parent_cov(), dtype=float)
        cov[:d, :] = 0.0
        cov[:, :d] = 0.0
        cov[:d, :d] = cov_t
        return UncertainTransform.from_parent_cov(mean, cov)

    def _gated(self, result: RelationResult, beacon: str | None, reset: bool) -> Outcome:
        """Count a gating rejection; the detail names the Mahalanobis distance and the bound."""
        d2 = float(result.distance2)
        self.rejected["gated"] += 1
        detail = f"d^2 = {d2:.3g} > {float(result.threshold2):.3g} (dof {result.dof})"
        return Outcome(False, "gated", detail, beacon, d2, reset)

    def _method(self) -> dict:
        return {} if self.config.method is None else {"method": self.config.method}

    # ------------------------------------------------------------------ relations
    def add_relation(
        self, parent: str, child: str, relation: UncertainTransform, stamp: float
    ) -> Outcome:
        """Any known relation D_parent,child (a surveyed D_B1B2, a calibration) into the store.

        Gated like observations when the store already relates the two frames; a relation of
        a frame to itself is ``"self_relation"``.
        """
        if (bad := self._check_dim(relation.mean)) is not None:
            return bad
        if not parent or not child:
            return self.reject("empty_frame", "parent or child frame is empty")
        for name in (parent, child):
            if (err := frame_name_error(name)) is not None:
                return self.reject("bad_frame_name", f"frame {short_name(name)} {err}")
        if parent == child:
            return self.reject("self_relation", f"relation of {parent!r} to itself")
        key = ("relation", parent, child)
        if key not in self._stream_stamps:
            pairs = sum(1 for k in self._stream_stamps if k[0] == "relation")
            if pairs >= self.config.max_relation_pairs:
                return self.reject(
                    "too_many_relation_pairs",
                    f"already {pairs} relation pairs (max_relation_pairs)",
                )
        if (bad := self._new_frames_error((parent, child))) is not None:
            return bad
        pre = self._check_time(key, stamp, strict=False)
        if not pre.accepted:
            return pre
        try:
            result = self._store_add(parent, child, relation, stamp)
        except ValueError as exc:
            return self.reject("store_error", str(exc))
        if not result.accepted:
            return self._gated(result, None, pre.reset)
        self._commit_time(key, stamp)
        self.accepted["relation"] += 1
        return pre

    # ------------------------------------------------------------------ queries
    def relation(self, a: str, b: str) -> UncertainTransform:
        """Best estimate of D_a,b from the store (ValueError if not connected / unknown)."""
        return self.store.relation(a, b)

    def estimate(self, beacon: str) -> UncertainTransform:
        """D_output,beacon with output = ``config.publish_frame``."""
        return self.store.relation(self.config.publish_frame, beacon)

    def estimates(self) -> list[tuple[str, UncertainTransform]]:
        """(beacon, D_output,beacon) for every beacon the store can relate to the output frame.

        Cached until the store changes (:attr:`version`), so periodic publishing of an idle
        estimator costs no store queries.
        """
        cache = self._estimates_cache
        if cache is not None and cache[0] == self.version:
            return list(cache[1])
        out = []
        for b in self._beacons:
            try:
                out.append((b, self.estimate(b)))
            except ValueError:
                continue
        self._estimates_cache = (self.version, out)
        return list(out)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str) -> None:
        """Save the store (atomic, by the store's persistence)."""
        self.store.save(path)

    def load(self, path: str) -> None:
        """Replace the store by the one saved at ``path``; beacons = its non-robot frames."""
        store = TransformStore.load(path)
        if store.dim != self.config.dim:
            raise ValueError(f"{path}: map is {store.dim}D, the estimator is {self.config.dim}D")
        self._new_epoch(store)
