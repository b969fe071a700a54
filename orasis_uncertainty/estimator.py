"""The estimator's decisions, without ROS: what the ``estimator`` node and the offline replay share.

An :class:`Estimator` holds a :class:`~orasis_uncertainty.store.TransformStore` and decides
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
  increase). A stamp more than ``time_jump`` seconds older than the newest stamp seen is a
  time jump (a bag loop): the store is reset (``"time_jump"`` warning) and the input is then
  processed as the first one of the new epoch.
- An observation older than the newest odometry by more than ``max_observation_delay`` is
  ``"stale"``: the base has moved since (within the delay it is applied to the current base,
  an approximation the docstring of :meth:`Estimator.observe` states).
- Flood protection: a token bucket per stream (odometry; each observed beacon; each relation
  pair) driven by the stamps, refilling at ``max_*_rate`` with a burst of ``burst`` seconds'
  worth (at least 2 tokens); excess inputs are ``"rate_limited"``.
- Gating: an observation of a known beacon whose squared Mahalanobis distance exceeds the
  chi-square quantile of ``gate_probability`` (degrees of freedom of the observation) is
  ``"gated"`` and never merged.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from orasis_uncertainty.se2 import SE2
from orasis_uncertainty.se3 import SE3
from orasis_uncertainty.store import RelationResult, TransformStore
from orasis_uncertainty.uncertain_transform import UncertainTransform

__all__ = ["REJECT_REASONS", "Estimator", "EstimatorConfig", "Outcome", "motion_noise_covariance"]

#: Reasons the estimator itself refuses an input for (conversions add message-level ones).
REJECT_REASONS = (
    "unknown_frame",
    "frame_conflict",
    "self_relation",
    "wrong_dimension",
    "out_of_order",
    "stale",
    "rate_limited",
    "gated",
    "store_error",
)

ODOMETRY_COVARIANCE_MODES = ("difference", "motion_model")


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of an :class:`Estimator` (the node maps its ROS parameters onto these).

    ``motion_noise`` = (a1, a2, a3, a4): per odometry increment of translation d [m] and
    rotation angle a [rad], variance of each translation axis ``a1 d + a2 a`` [m^2] and of
    each rotation axis ``a3 d + a4 a`` [rad^2], plus ``motion_noise_floor`` on every axis
    (right perturbation of the increment). Used when ``odometry_covariance ==
    "motion_model"``, and as the fallback when an odometry message has no usable covariance.
    ``sensor_mounts`` maps a sensor frame to D_base,sensor (an UncertainTransform).
    ``gate_probability`` >= 1 disables gating. ``window``: the store's sliding-window
    smoothing (``TransformStore(window=...)``): base poses that observed something are kept
    as keyframes and every ``window`` keyframes the window is re-solved by Gauss-Newton and
    marginalized (against the EKF's linearization overconfidence); 0 = plain iterated EKF.
    """

    dim: int = 2
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    output_frame: str = ""
    sensor_mounts: dict[str, UncertainTransform] = field(default_factory=dict)
    odometry_covariance: str = "difference"
    motion_noise: tuple[float, float, float, float] = (0.01, 0.001, 0.001, 0.01)
    motion_noise_floor: float = 1e-9
    gate_probability: float = 0.997
    max_odometry_rate: float = 500.0
    max_observation_rate: float = 100.0
    max_relation_rate: float = 100.0
    burst: float = 0.5
    time_jump: float = 1.0
    max_observation_delay: float = 0.5
    method: str | None = None
    window: int = 10

    def validate(self) -> None:
        """Raise ValueError naming the first unusable setting."""
        if self.dim not in (2, 3):
            raise ValueError(f"dim: must be 2 or 3, got {self.dim}")
        for name in ("base_frame", "odom_frame"):
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")
        if self.base_frame == self.odom_frame:
            raise ValueError("base_frame and odom_frame must differ")
        if self.odometry_covariance not in ODOMETRY_COVARIANCE_MODES:
            raise ValueError(
                f"odometry_covariance: must be one of {ODOMETRY_COVARIANCE_MODES}, "
                f"got {self.odometry_covariance!r}"
            )
        if len(self.motion_noise) != 4 or any(
            not math.isfinite(v) or v < 0 for v in self.motion_noise
        ):
            raise ValueError(f"motion_noise: need 4 finite values >= 0, got {self.motion_noise}")
        for name in (
            "motion_noise_floor",
            "max_odometry_rate",
            "max_observation_rate",
            "max_relation_rate",
            "burst",
            "time_jump",
            "max_observation_delay",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        if not isinstance(self.window, int) or isinstance(self.window, bool) or self.window < 0:
            raise ValueError(f"window: must be an int >= 0, got {self.window!r}")
        if not self.gate_probability > 0.0:
            raise ValueError(f"gate_probability: must be > 0, got {self.gate_probability}")
        for frame, mount in self.sensor_mounts.items():
            if not frame or frame in (self.base_frame, self.odom_frame):
                raise ValueError(f"sensor_mounts: bad sensor frame name {frame!r}")
            if _dim_of(mount.mean) != self.dim:
                raise ValueError(f"sensor_mounts[{frame!r}]: mount is not {self.dim}D")

    @property
    def publish_frame(self) -> str:
        """The frame beacon estimates are expressed in (output_frame, else base_frame)."""
        return self.output_frame or self.base_frame


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened to one input.

    ``accepted``: it changed the store. ``reason``: the machine key when refused (also set to a
    warning key, e.g. ``"time_jump"``, on an accepted input). ``beacon``: the beacon an
    accepted observation touched. ``distance``: squared Mahalanobis distance when gated or
    checked against the store. ``reset``: the store was reset (time jump) before this input.
    """

    accepted: bool
    reason: str | None = None
    detail: str = ""
    beacon: str | None = None
    distance: float | None = None
    reset: bool = False


#: The outcome of a passed stamp check (immutable, so one shared instance).
_PASSED = Outcome(True)


def _dim_of(pose: SE2 | SE3) -> int:
    return 2 if isinstance(pose, SE2) else 3


def motion_noise_covariance(
    increment: SE2 | SE3, noise: tuple[float, float, float, float], floor: float
) -> np.ndarray:
    """Diagonal right-perturbation covariance of an odometry increment (see EstimatorConfig)."""
    a1, a2, a3, a4 = noise
    if isinstance(increment, SE2):
        d = math.hypot(increment.x, increment.y)
        a = abs(increment.theta)
        vt = a1 * d + a2 * a + floor
        vr = a3 * d + a4 * a + floor
        return np.diag([vt, vt, vr])
    xi = increment.log()
    d = float(np.linalg.norm(increment.translation))
    a = float(np.linalg.norm(xi[3:]))
    vt = a1 * d + a2 * a + floor
    vr = a3 * d + a4 * a + floor
    return np.diag([vt, vt, vt, vr, vr, vr])


def _floor_psd(C: np.ndarray, floor: float) -> np.ndarray:
    """Symmetrize and clip eigenvalues to at least ``floor``."""
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    if w[0] >= floor:
        return C
    w = np.maximum(w, floor)
    return (V * w) @ V.T


class _Bucket:
    """Token bucket on stamps: ``rate`` tokens/s, capacity ``cap``."""

    __slots__ = ("cap", "last", "rate", "tokens")

    def __init__(self, rate: float, cap: float) -> None:
        self.rate = rate
        self.cap = cap
        self.tokens = cap
        self.last: float | None = None

    def peek(self, stamp: float) -> bool:
        """Whether a token is available at ``stamp`` (does not take it)."""
        tokens = self.tokens
        if self.last is not None and stamp > self.last:
            tokens = min(self.cap, tokens + (stamp - self.last) * self.rate)
        return tokens >= 1.0

    def take(self, stamp: float) -> None:
        if self.last is not None and stamp > self.last:
            self.tokens = min(self.cap, self.tokens + (stamp - self.last) * self.rate)
        if self.last is None or stamp > self.last:
            self.last = stamp
        self.tokens -= 1.0


class Estimator:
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
        self._new_epoch(store)

    # ------------------------------------------------------------------ state
    def _new_epoch(self, store: TransformStore | None = None) -> None:
        if store is None:
            store = TransformStore(
                dim=self.config.dim,
                gate_probability=min(self.config.gate_probability, 0.999999999),
                auto_solve=False,
                window=self.config.window,
            )
        self.store = store
        self._beacons: dict[str, None] = {}  # ordered set
        for frame in self._store_frames():
            if frame not in self._reserved():
                self._beacons[frame] = None
        self._prev_odom: UncertainTransform | SE2 | SE3 | None = None
        self._odom_stamp: float | None = None
        self._stream_stamps: dict[tuple, float] = {}
        self._buckets: dict[tuple, _Bucket] = {}
        self._newest: float | None = None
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

        Frames, ``dim`` and ``window`` cannot change without a reset (ValueError).
        """
        new = replace(self.config, **changes)
        new.validate()
        for name in ("dim", "base_frame", "odom_frame", "window"):
            if getattr(new, name) != getattr(self.config, name):
                raise ValueError(f"{name}: cannot change at run time (reset the estimator)")
        self.config = new
        self._buckets.clear()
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

    # ------------------------------------------------------------------ helpers
    def reject(self, reason: str, detail: str = "") -> Outcome:
        """Count a refused input under ``reason`` and return the refusal."""
        self.rejected[reason] += 1
        return Outcome(False, reason, detail)

    def _check_time(self, key: tuple, stamp: float, strict: bool) -> Outcome | None:
        """Stamp rules for one stream: time jump (reset), out of order, flood."""
        if not math.isfinite(stamp):
            return self.reject("non_finite", "stamp is not finite")
        reset = False
        if self._newest is not None and stamp < self._newest - self.config.time_jump:
            self.warnings["time_jump"] += 1
            self._new_epoch()
            reset = True
        last = self._stream_stamps.get(key)
        if last is not None and (stamp < last or (strict and stamp == last)):
            return self.reject("out_of_order", f"stamp {stamp:.9f} after {last:.9f}")
        bucket = self._buckets.get(key)
        if bucket is None:
            rate = {
                "odometry": self.config.max_odometry_rate,
                "observation": self.config.max_observation_rate,
            }.get(key[0], self.config.max_relation_rate)
            bucket = _Bucket(rate, max(2.0, rate * self.config.burst))
            self._buckets[key] = bucket
        if not bucket.peek(stamp):
            return self.reject("rate_limited", f"{key[0]} faster than {bucket.rate:g} Hz")
        return Outcome(True, "time_jump", reset=True) if reset else _PASSED

    def _commit_time(self, key: tuple, stamp: float) -> None:
        self.version += 1
        self._buckets[key].take(stamp)
        self._stream_stamps[key] = stamp
        if self._newest is None or stamp > self._newest:
            self._newest = stamp
        if self.last_update is None or stamp > self.last_update:
            self.last_update = stamp

    def _check_dim(self, pose: SE2 | SE3) -> Outcome | None:
        if _dim_of(pose) != self.config.dim:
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
            return self.reject("unknown_frame", f"observing frame {frame!r} is not known")
        if beacon in self._reserved():
            return self.reject("frame_conflict", f"beacon {beacon!r} is a robot frame")
        key = ("observation", beacon)
        pre = self._check_time(key, stamp, strict=False)
        if not pre.accepted:
            return pre
        if self._odom_stamp is not None and stamp < self._odom_stamp - cfg.max_observation_delay:
            return self.reject(
                "stale", f"observation {self._odom_stamp - stamp:.3f} s older than odometry"
            )
        rel = observation
        if frame != cfg.base_frame:
            rel = cfg.sensor_mounts[frame].compound(observation, **self._method())
        try:
            if rel.is_partial and not self.store.has_frame(cfg.base_frame):
                # a position-only relation cannot introduce its parent: until odometry
                # arrives, the base sits at the odom origin (re-anchored by the first odometry)
                self._anchor(self._identity_floor(), stamp)
            result = self._store_add(cfg.base_frame, beacon, rel, stamp)
        except ValueError as exc:
            return self.reject("store_error", str(exc))
        if not result.accepted:
            return self._gated(result, beacon, pre.reset)
        self._commit_time(key, stamp)
        self._beacons[beacon] = None
        self.accepted["observation"] += 1
        d2 = float(result.distance2)
        return Outcome(True, pre.reason, "", beacon, None if math.isnan(d2) else d2, pre.reset)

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
        if parent == child:
            return self.reject("self_relation", f"relation of {parent!r} to itself")
        key = ("relation", parent, child)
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
