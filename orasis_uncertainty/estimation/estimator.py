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
  - a stamp more than ``time_jump`` seconds away from the newest accepted stamp (either
    way) is ``"bad_stamp"``; it is evidence of a time jump when it is ahead, or behind and
    older than the last accepted input of its own stream (odometry, one beacon's
    observations, one relation pair: a stream that went back); the jump is believed once
    ``time_jump_evidence`` such inputs agree (same direction, stamps within ``time_jump`` of
    each other, no input accepted on the old timeline in between) and, when the epoch has
    accepted more than one input kind (odometry, observations, relations), come from at
    least two kinds. A believed jump back (a bag loop) resets the store (``"time_jump"``
    warning) and the input that completed the evidence is the first of the new epoch; a
    believed jump ahead (all streams silent for a while) is accepted as it is
    (``"time_leap"`` warning). A jump ahead that the clock vouches for (the stamp within
    ``time_jump`` of it) needs no evidence. Overload cannot fake a jump: an input late in
    its queue is newer than its stream's last one, so it is refused but is no evidence,
    and the accepted inputs of the other streams clear the evidence;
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
  tested, at most two sets (~4 ms per gated reading with 15 beacons and 8 candidates on the
  2-core development machine).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.frames import MAX_FRAME_NAME, frame_name_error, short_name
from orasis_uncertainty.mapping.store import RelationResult, TransformStore
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "MAX_FRAME_NAME",
    "REJECT_REASONS",
    "Estimator",
    "EstimatorConfig",
    "Outcome",
    "frame_name_error",
    "motion_noise_covariance",
]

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
    "bad_stamp",
    "bad_frame_name",
    "too_many_beacons",
    "too_many_frames",
    "too_many_relation_pairs",
)

ODOMETRY_COVARIANCE_MODES = ("difference", "motion_model")

#: At most this many gated observations are kept for a recovery (the newest ones): bounds the
#: cost of the joint test (one copy of the store and a few updates per pass) and of carrying
#: them along with the odometry.
RECOVERY_MAX_READINGS = 8

#: Name of the trial frame of the joint compatibility test (only in a copy of the store).
_TRIAL_FRAME = "__recovery_trial__"

#: Standard deviations of the (diffuse) prior of the base-pose offset in the joint test, per
#: translation axis [m] and rotation axis [rad]. The prior is centred on the previous pass's
#: estimate, so its pull on the test statistic is of the order of (offset sigma / prior
#: sigma)^2, i.e. ~1e-4 for a 0.1 m / 0.01 rad well-determined offset: the test is that of a
#: free offset.
_TRIAL_SIGMA_T = 10.0
_TRIAL_SIGMA_R = 1.0

#: Passes of the joint test (each relinearizes every reading at the previous pass's offset).
_TRIAL_PASSES = 3


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of an :class:`Estimator` (the node maps its ROS parameters onto these).

    ``motion_noise`` = (a1, a2, a3, a4): per odometry increment of translation d [m] and
    rotation angle a [rad], variance of each translation axis ``a1 d + a2 a`` [m^2] and of
    each rotation axis ``a3 d + a4 a`` [rad^2], plus ``motion_noise_floor`` on every axis
    (right perturbation of the increment). Used when ``odometry_covariance ==
    "motion_model"``, and as the fallback when an odometry message has no usable covariance.
    ``sensor_mounts`` maps a sensor frame to D_base,sensor (an UncertainTransform).
    ``reading_models`` maps an observing frame (``base_frame`` or a sensor frame) to the noise
    law of its readings (:class:`~orasis_uncertainty.models.reading_model.RangeBearingModel`):
    the translation covariance of each reading is then that law evaluated at the *predicted*
    reading (see :meth:`Estimator.observe`); a frame without an entry takes readings' covariances
    as given (``models.reading_model`` says when each applies).
    ``gate_probability`` >= 1 disables gating. ``window``: the store's sliding-window
    smoothing (``TransformStore(window=...)``): base poses that observed something are kept
    as keyframes and every ``window`` keyframes the window is re-solved by Gauss-Newton and
    marginalized (against the EKF's linearization overconfidence); 0 = plain iterated EKF.
    ``window_resolve_iterations``: the store's ``resolve_iterations`` (None: every keyframe
    re-solves the window to convergence; 1: one Gauss-Newton step per keyframe, which makes
    windows of a few hundred keyframes affordable; the closing solve of a window converges
    either way). Defaults 50 and 1, the node's (docs/node.md says how they were chosen):
    with 50 beacons and odometry at 20 Hz the node is no slower than with window 10
    re-solved to convergence, and on MRCLAM dataset 6 the estimates end closer to the batch
    optimum; the MRCLAM replay uses 200 and 1.

    Time policy and limits (module docstring): ``time_jump`` [s], ``time_jump_evidence``
    (inputs that must agree before a jump is believed), ``max_stamp_lead`` [s] (how far
    ahead of the clock a stamp may be), ``max_beacons``, ``max_frames``,
    ``max_relation_pairs``.

    Recovery from unmodelled motion (see the module docstring): ``recovery`` switches it;
    ``recovery_probability`` is the probability of the chi-square joint compatibility test
    (default the gate's 0.997: a set of readings that does agree on one base offset is
    refused as often as a single consistent reading is gated); ``recovery_span`` [s] how long
    a gated observation stays a candidate (the test includes the odometry noise over that
    time, so the span changes how much evidence is pooled, not the test's false-acceptance
    probability); ``recovery_min_beacons`` the distinct beacons the evidence must cover
    (default 3: with position-only beacons in 2D, the fewest for which the agreement does
    not hinge on any one beacon, since any two of them still over-determine the 3-dof
    correction).
    """

    dim: int = 2
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    output_frame: str = ""
    sensor_mounts: dict[str, UncertainTransform] = field(default_factory=dict)
    reading_models: dict[str, RangeBearingModel] = field(default_factory=dict)
    odometry_covariance: str = "difference"
    motion_noise: tuple[float, float, float, float] = (0.01, 0.001, 0.001, 0.01)
    motion_noise_floor: float = 1e-9
    gate_probability: float = 0.997
    max_odometry_rate: float = 500.0
    max_observation_rate: float = 100.0
    max_relation_rate: float = 100.0
    rate_burst: float = 0.5
    time_jump: float = 1.0
    time_jump_evidence: int = 3
    max_stamp_lead: float = 1.0
    max_observation_delay: float = 0.5
    max_beacons: int = 1000
    max_frames: int = 2000
    max_relation_pairs: int = 1000
    method: str | None = None
    window: int = 50
    window_resolve_iterations: int | None = 1
    recovery: bool = True
    recovery_probability: float = 0.997
    recovery_span: float = 5.0
    recovery_min_beacons: int = 3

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
            "rate_burst",
            "time_jump",
            "max_stamp_lead",
            "max_observation_delay",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        for name in ("time_jump_evidence", "max_beacons", "max_frames", "max_relation_pairs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be an int >= 1, got {v!r}")
        if not isinstance(self.window, int) or isinstance(self.window, bool) or self.window < 0:
            raise ValueError(f"window: must be an int >= 0, got {self.window!r}")
        k = self.window_resolve_iterations
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or k < 1):
            raise ValueError(f"window_resolve_iterations: must be an int >= 1 or None, got {k!r}")
        if not self.gate_probability > 0.0:
            raise ValueError(f"gate_probability: must be > 0, got {self.gate_probability}")
        if not isinstance(self.recovery, bool):
            raise ValueError(f"recovery: must be a bool, got {self.recovery!r}")
        p = self.recovery_probability
        if isinstance(p, bool) or not isinstance(p, float | int) or not 0.0 < p < 1.0:
            raise ValueError(f"recovery_probability: must lie in (0, 1), got {p!r}")
        span = self.recovery_span
        if isinstance(span, bool) or not isinstance(span, float | int):
            raise ValueError(f"recovery_span: must be a number, got {span!r}")
        if not math.isfinite(span) or span <= 0:
            raise ValueError(f"recovery_span: must be finite and > 0, got {span!r}")
        n = self.recovery_min_beacons
        if not isinstance(n, int) or isinstance(n, bool) or n < 2:
            raise ValueError(f"recovery_min_beacons: must be an int >= 2, got {n!r}")
        for frame, mount in self.sensor_mounts.items():
            if not frame or frame in (self.base_frame, self.odom_frame):
                raise ValueError(f"sensor_mounts: bad sensor frame name {frame!r}")
            if _dim_of(mount.mean) != self.dim:
                raise ValueError(f"sensor_mounts[{frame!r}]: mount is not {self.dim}D")
        for frame, model in self.reading_models.items():
            if frame != self.base_frame and frame not in self.sensor_mounts:
                raise ValueError(
                    f"reading_models: frame {frame!r} is neither base_frame nor a sensor frame"
                )
            if not isinstance(model, RangeBearingModel):
                raise ValueError(
                    f"reading_models[{frame!r}]: expected a RangeBearingModel, "
                    f"got {type(model).__name__}"
                )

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


class _Gated:
    """A gated observation kept as a recovery candidate: D_base,beacon at the base pose of its
    time, and ``motion`` = D_base_then,base_now accumulated from the odometry since (None
    while the base has not moved)."""

    __slots__ = ("beacon", "motion", "relation", "seq", "stamp")

    def __init__(self, beacon: str, relation: UncertainTransform, stamp: float, seq: int) -> None:
        self.beacon = beacon
        self.relation = relation
        self.stamp = stamp
        self.seq = seq  # accepted observations before it (Estimator._accepted_seq)
        self.motion: UncertainTransform | None = None


def _is_point(ut: UncertainTransform, dim: int) -> bool:
    """A position-only relation: information form with exactly zero rotation rows."""
    if not ut.is_partial:
        return False
    return not np.any(np.asarray(ut.information)[dim:, :])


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
                resolve_iterations=self.config.window_resolve_iterations,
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
        self._jump_evidence: list[tuple[str, float, bool]] = []  # (kind, stamp, ahead)
        self._kinds: set[str] = set()  # input kinds accepted in this epoch
        self._pending: list[_Gated] = []  # recovery candidates, oldest first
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

        Frames, ``dim``, ``window`` and ``window_resolve_iterations`` (the store is built with
        them) cannot change without a reset (ValueError).
        """
        new = replace(self.config, **changes)
        new.validate()
        for name in ("dim", "base_frame", "odom_frame", "window", "window_resolve_iterations"):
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

    def _now(self) -> float | None:
        clock = self.clock
        return None if clock is None else clock()

    def _check_time(self, key: tuple, stamp: float, strict: bool) -> Outcome:
        """Stamp rules for one stream (module docstring): bad stamps, time jumps (evidence,
        reset), out of order, flood."""
        cfg = self.config
        if not math.isfinite(stamp):
            return self.reject("non_finite", "stamp is not finite")
        if stamp < 0.0:
            return self.reject("bad_stamp", f"stamp {stamp:.9f} is negative")
        now = self._now()
        if now is not None and stamp > now + cfg.max_stamp_lead:
            return self.reject("bad_stamp", f"stamp {stamp - now:.3g} s ahead of the clock")
        reset = leap = False
        newest = self._newest
        last = self._stream_stamps.get(key)
        if newest is not None and abs(stamp - newest) > cfg.time_jump:
            ahead = stamp > newest
            vouched = ahead and now is not None and stamp >= now - cfg.time_jump
            # evidence of a jump back: the input's own stream went back (a queue lagging
            # under overload is late, never older than its stream's last input)
            evidence = ahead or (last is not None and stamp < last)
            if not vouched and not (evidence and self._believe_jump(key[0], stamp, ahead)):
                gap = stamp - newest
                return self.reject(
                    "bad_stamp",
                    f"stamp {gap:+.3g} s from the newest input; a time jump needs "
                    f"{cfg.time_jump_evidence} agreeing inputs",
                )
            if ahead:
                self.warnings["time_leap"] += 1
                leap = True
            else:
                self.warnings["time_jump"] += 1
                self._new_epoch()
                reset = True
                last = None
        if last is not None and (stamp < last or (strict and stamp == last)):
            return self.reject("out_of_order", f"stamp {stamp:.9f} after {last:.9f}")
        bucket = self._bucket(key)
        if not bucket.peek(stamp):
            return self.reject("rate_limited", f"{key[0]} faster than {bucket.rate:g} Hz")
        if reset:
            return Outcome(True, "time_jump", reset=True)
        return Outcome(True, "time_leap") if leap else _PASSED

    def _believe_jump(self, kind: str, stamp: float, ahead: bool) -> bool:
        """Add one input to the evidence of a time jump; True once it is enough (module
        docstring), which also clears it."""
        cfg = self.config
        evidence = self._jump_evidence
        if evidence and (evidence[0][2] != ahead or abs(stamp - evidence[0][1]) > cfg.time_jump):
            evidence.clear()  # not the same new timeline: start over
        evidence.append((kind, stamp, ahead))
        del evidence[: -4 * cfg.time_jump_evidence]  # bounded under a one-kind flood
        kinds_needed = 2 if len(self._kinds) > 1 else 1
        if (
            len(evidence) >= cfg.time_jump_evidence
            and len({k for k, _, _ in evidence}) >= kinds_needed
        ):
            evidence.clear()
            return True
        return False

    def _bucket(self, key: tuple) -> _Bucket:
        """The flood bucket of a stream (a new one is kept only once an input is accepted)."""
        bucket = self._buckets.get(key)
        if bucket is None:
            rate = {
                "odometry": self.config.max_odometry_rate,
                "observation": self.config.max_observation_rate,
            }.get(key[0], self.config.max_relation_rate)
            bucket = _Bucket(rate, max(2.0, rate * self.config.rate_burst))
        return bucket

    def _commit_time(self, key: tuple, stamp: float) -> None:
        self.version += 1
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = self._buckets[key] = self._bucket(key)
        bucket.take(stamp)
        self._stream_stamps[key] = stamp
        self._kinds.add(key[0])
        if self._jump_evidence:
            self._jump_evidence.clear()  # the old timeline is alive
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
                self._pending.append(_Gated(beacon, rel, stamp, self._accepted_seq))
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
        point = _is_point(reading, d)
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

    # ------------------------------------------------------------------ recovery
    def _prune_pending(self, stamp: float) -> None:
        """Forget candidates older than ``recovery_span`` before ``stamp`` (and all but the
        newest ``RECOVERY_MAX_READINGS``)."""
        oldest = stamp - self.config.recovery_span
        pending = [g for g in self._pending if g.stamp >= oldest]
        self._pending = pending[-RECOVERY_MAX_READINGS:]

    def _carry_pending(self, increment: UncertainTransform, stamp: float) -> None:
        """The base moved by ``increment``: extend every candidate's motion since its time."""
        self._prune_pending(stamp)
        for g in self._pending:
            if g.motion is None:
                g.motion = increment
            else:
                g.motion = g.motion.compound(increment, method="first_order")

    def _carried(self, g: _Gated) -> UncertainTransform:
        """A candidate as a relation from the current base: D_now,beacon = M^-1 o D_then,beacon
        (first order; the odometry noise of M is added to the reading's, i.e. treated as
        independent of the base's current error: the conservative side)."""
        z = g.relation
        if g.motion is None:
            return z
        out = g.motion.inverse().compound(z, method="first_order")
        d = self.config.dim
        if _is_point(z, d):  # keep a point a point (clear round-off in the rotation rows)
            info = np.zeros_like(np.asarray(out.information))
            info[:d, :d] = np.asarray(out.information)[:d, :d]
            info[:d, :d] = 0.5 * (info[:d, :d] + info[:d, :d].T)
            out = UncertainTransform.from_information(out.mean, info)
        return out

    def _joint_test(
        self,
        readings: list[tuple[str, UncertainTransform]],
        start: SE2 | SE3,
        bound: float = math.inf,
    ) -> tuple[float, int, UncertainTransform] | None:
        """One pass of the joint compatibility test in a copy of the store.

        A trial frame X = base o Exp(offset), offset ~ N(Log(start), diffuse), takes every
        reading ungated; the sum of their sequential squared innovations is the joint
        squared innovation of all readings (chain rule of the Gaussian likelihood), which,
        with the offset's prior diffuse, is the squared residual after the best offset (the
        store's joint covariance of the map, correlations included). Returns (chi^2, summed
        reading dof, D_base,X after the readings) or None if a reading does not update or the
        partial sum exceeds ``bound`` (the sum only grows)."""
        cfg = self.config
        trial = self.store.copy()
        n = 3 if cfg.dim == 2 else 6
        d = cfg.dim
        prior = np.empty(n)
        prior[:d] = _TRIAL_SIGMA_T**2
        prior[d:] = _TRIAL_SIGMA_R**2
        trial.add_relation(
            cfg.base_frame, _TRIAL_FRAME, UncertainTransform(start, np.diag(prior)), gate=False
        )
        chi2 = 0.0
        dof = 0
        for beacon, z in readings:
            r = trial.add_relation(_TRIAL_FRAME, beacon, z, gate=False)
            if r.kind != "update" or not math.isfinite(r.distance2):
                return None
            chi2 += float(r.distance2)
            dof += int(r.dof)
            if chi2 > bound:
                return None
        return chi2, dof, trial.relation(cfg.base_frame, _TRIAL_FRAME)

    def _compatible(
        self, readings: list[tuple[str, UncertainTransform]]
    ) -> tuple[float, float, int, UncertainTransform] | None:
        """The joint compatibility test of ``readings``: (chi^2, threshold, dof, offset
        D_base,X) if they agree on one base offset, else None. The first pass linearizes at
        the current base, later ones at the previous pass's offset (up to ``_TRIAL_PASSES``,
        until the offset moves by less than 1 % of its standard deviation); a later pass
        stops as soon as its partial sum exceeds the threshold."""
        cfg = self.config
        start = SE2.identity() if cfg.dim == 2 else SE3.identity()
        first = self._joint_test(readings, start)
        if first is None:
            return None
        chi2, reading_dof, offset = first
        dof = reading_dof - (3 if cfg.dim == 2 else 6)
        if dof < 1:
            return None
        threshold = chi2_quantile(cfg.recovery_probability, dof)
        for _ in range(_TRIAL_PASSES - 1):
            step = (start.inverse() @ offset.mean).log()
            if float(step @ np.linalg.solve(offset.cov, step)) < 1e-4:
                break
            start = offset.mean
            again = self._joint_test(readings, start, threshold)
            if again is None:
                return None
            chi2, _, offset = again
        return (chi2, threshold, dof, offset) if chi2 <= threshold else None

    def _try_recovery(self, key: tuple, stamp: float, reset: bool) -> Outcome | None:
        """Recover from unmodelled motion if gated candidates agree (module docstring).

        Candidate sets: all kept candidates (the most evidence), else those gated since the
        last accepted observation (an older candidate, gated by chance or before a slip that
        came between, breaks the premise of one offset since the oldest reading, while the
        observations accepted until the slip agreed with the estimate). A set needs
        ``recovery_min_beacons`` distinct beacons and a residual of at least one dof; it
        passes if its squared residual after the best offset is within
        ``chi2_quantile(recovery_probability, sum(dof) - pose dof)``. Consecutive tests while
        nothing is accepted are of nested sets (each a superset of the previous one until
        the span or ``RECOVERY_MAX_READINGS`` drops old candidates), so readings that do not
        agree are not given one chance per reading to agree by chance.

        Admission: the base takes one unmodelled-motion step ``N(d, d d^T + P)`` (d, P: the
        offset's posterior mean and covariance; the covariance is the offset's posterior
        second moment, so the old pose lies within one standard deviation of the step along
        d, and the step's mean relinearizes the updates at the joint optimum, as the IEKF
        relinearizes at its iterate; linearized at the old pose a 0.3 rad offset leaves ~0.2 m
        of second-order error at 4.5 m, beyond the gate of 5 cm readings). Then every
        candidate (the passing set first, then any older ones) is re-applied through the
        normal gated update. Returns the outcome of the current observation, or None.
        """
        cfg = self.config
        pending = self._pending
        if len({g.beacon for g in pending}) < cfg.recovery_min_beacons:
            return None
        store = self.store
        if any(not store.has_frame(g.beacon) for g in pending):
            return None
        readings = [(g.beacon, self._carried(g)) for g in pending]
        used = len(readings)
        current = used - 1  # the current observation is the newest candidate
        test = self._compatible(readings)
        if test is None:
            first = next(i for i, g in enumerate(pending) if g.seq == self._accepted_seq)
            recent = {g.beacon for g in pending[first:]}
            if first == 0 or len(recent) < cfg.recovery_min_beacons:
                return None
            test = self._compatible(readings[first:])
            if test is None:
                return None
            used = len(readings) - first
            readings = readings[first:] + readings[:first]
            current = used - 1
        chi2, threshold, dof, offset = test
        delta = offset.mean.log()
        Q = np.outer(delta, delta) + offset.cov
        Q = 0.5 * (Q + Q.T)
        self._pending = []
        self.version += 1
        self.warnings["recovery"] += 1
        admitted = 0
        results = {}
        try:
            store.advance(cfg.base_frame, UncertainTransform(offset.mean, Q), stamp=stamp)
            for n, (beacon, z) in enumerate(readings):
                results[n] = self._store_add(cfg.base_frame, beacon, z, stamp)
                admitted += bool(results[n].accepted)
        except ValueError as exc:
            return self.reject("store_error", f"recovery: {exc}")
        last = results[current]
        beacon = readings[current][0]
        if not last.accepted:
            self.warnings["recovered_observation"] += admitted
            return self._gated(last, beacon, reset)
        self.warnings["recovered_observation"] += admitted - 1
        self._commit_time(key, stamp)
        self.accepted["observation"] += 1
        self._accepted_seq += 1
        detail = (
            f"{used} of {len(pending)} gated readings agree on one base offset (chi^2 "
            f"{chi2:.3g} <= {threshold:.3g}, dof {dof}; offset "
            f"{np.array2string(delta, precision=3)}); {admitted} of {len(pending)} re-applied"
        )
        d2 = float(last.distance2)
        return Outcome(True, "recovery", detail, beacon, None if math.isnan(d2) else d2, reset)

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
