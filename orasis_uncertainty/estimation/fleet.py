"""Fleet estimation: several robots' measurement streams into one relative map (no ROS).

:class:`FleetEstimator` takes each robot's odometry, landmark readings and robot-robot
readings, each a measurement with a unique, stable id ``(robot, sequence)``, and keeps one
:class:`~orasis_uncertainty.mapping.sparse_store.SparseTransformStore` (batch mode: relations
are added, the map is re-solved on query) over every robot's whole trajectory and the shared
landmarks. Information is never counted twice: what enters the store are measurements, never
estimates, and a measurement id seen before is ignored (idempotent).

Frames (SE(2)): ``world``; per robot N its odometry frame ``robot<N>/odom`` (its start pose in
``world``, a prior of the configured placement covariance) and its keyframes
``robot<N>/kf<k>`` (the base at keyframe stamps); each landmark (a position-only point frame)
under its own name.

Keyframe policy: a keyframe at the robot's first odometry message, at the stamp of every
reading the robot makes or that another robot makes of it, and at the first odometry message
``keyframe_period`` s after the previous keyframe (so that the trajectory between readings is
carried by poses too). Consecutive keyframes are linked by the odometry between them, taken as
the difference of the two cumulative odometry poses, ``D = P_a^-1 P_b``, with the right
covariance ``C_b - Ad(D^-1) C_a Ad(D^-1)^T`` (the integrated odometry is a chain of
independent steps, so this is the exact marginal of the steps in between and no step is used
twice). The pose at a reading's stamp is the odometry interpolated at that stamp (exact when an
odometry message has that stamp, as in the MRCLAM stream; otherwise along the increment
between the two messages around it, the covariance interpolated linearly).

Readings: a landmark reading is a position-only relation from the keyframe at its stamp to
the landmark; a robot-robot reading is a position-only relation from the observer's keyframe
at the stamp to the observed robot's base origin at the same stamp: a point frame
``<keyframe>/base`` tied to the observed robot's keyframe there by the mount
(:data:`MOUNT_VARIANCE`). With a reading model (:class:`~orasis_uncertainty.models.reading_model.
RangeBearingModel`), a reading's covariance is that law evaluated at the *predicted* reading
(the map of the last periodic solve and the odometry since; the measured point for a landmark
not known yet), as the single-robot estimator does; without one, the reading's own covariance.
Re-observations and robot-robot readings are gated by the store (``gate_probability``); a
gated reading is counted (``gate``, ``robot_reading_gate``), not kept.

Range biases (``FleetConfig.range_bias_sigma``, metres; None: off): each robot's camera gets
one unknown range bias ``b_r``, a calibration of the store (:func:`range_bias_name`, prior
N(0, sigma^2)), estimated with the map: every reading robot r makes, of a landmark or of
another robot, predicts ``t + b_r t / |t|`` for the point t in the base frame. The predicted
reading (for the reading model's covariance) includes the bias of the last periodic solve,
and the store's gate the bias's mean, variance and correlations.

Odometry gains (``FleetConfig.odometry_gain_sigma``, dimensionless; None: off): each robot
gets a yaw-rate gain g_r and a speed gain k_r, calibrations of the store
(:func:`yaw_rate_gain_name`, :func:`speed_gain_name`, priors N(0, sigma^2)): the robot
executes its odometry as (1 + k_r) times the speed and (1 + g_r) times the yaw rate, so the
increment ``(t, theta)`` between two keyframes predicts ``((1 + k_r) R(g_r theta / 2) t,
(1 + g_r) theta)`` (``mapping.factors.odometry_gain_terms``; theta the increment's wrapped
angle: consecutive keyframes must turn less than pi). The predicted poses and the
trajectory between keyframes apply the gains of the last periodic solve.

Order: measurements are buffered and applied in stamp order (odometry before readings at one
stamp, then robot, then sequence) once every robot's odometry has passed their stamp (the
watermark). A robot numbers its measurements in stamp order, so the watermark of a robot is
the newest odometry stamp of the *contiguous prefix* of its ids (0 .. k all held): a
measurement that arrives out of its robot's order, or after a gap, waits until the gap is
filled, and any interleaving or reordering of the streams builds the same map.
:meth:`FleetEstimator.set_waiting` restricts the robots the watermark waits for (a fleet
node leaves out a robot that has gone silent, so the others' map goes on).
:meth:`FleetEstimator.flush` applies everything still buffered (the end of a run).

The measurement log: every measurement taken is kept, by id, in wire form
(:func:`~.fleet_wire.encode_record`, 85 bytes for odometry), up to ``max_log`` measurements
of all robots (then :class:`FleetLogFull`). The map is a function of the log: a measurement
that arrives after something later in the order was applied (after a flush, after a silent
robot was left out, after a partition heals) marks the map ``stale``; :meth:`FleetEstimator.
rebuild` then rebuilds the store from the log, applying it in order up to the watermark (a
reading left unplaced because its robot's odometry did not reach it yet marks the map stale
when that odometry comes). The rebuilt map is the map of one estimator fed the whole log in
order, bit for bit, whatever the arrival order: the same map on every node that holds the same
log. Checkpoints (``FleetConfig.checkpoint_period``): at a periodic solve every that many s
of data, a copy of the map is kept (``max_checkpoints`` of them); a late arrival drops those
at or after its place in the order, and a rebuild starts from the newest one left, so it
replays what follows it (about the partition's length plus a period), not the whole log;
without one it replays the whole log (the offline run's work). A robot's odometry is
kept decoded only from its last message at or before the last applied stamp on (dropped in
chunks of 256 messages); the rest is read from the log (the trajectory, a rebuild).

Bad input (a non-finite value, an unknown robot, a bad covariance, a conflicting reuse of an
id) raises :class:`FleetInputError` (a ValueError) naming the problem; the estimator is then
unchanged. Cost: a periodic solve (``solve_period`` s of data) is one sparse Gauss-Newton over
the whole graph; a measurement between solves costs what it touches.
"""

from __future__ import annotations

import bisect
import copy as _copy
import heapq
import math
from array import array
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from orasis_uncertainty.estimation.fleet_measurements import (
    FleetInputError,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_wire import (
    KIND_LANDMARK,
    KIND_ODOMETRY,
    KIND_ROBOT,
    decode_record,
    encode_record,
    odometry_poses,
    record_head,
)
from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.factors import gained_increment
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "WORLD_FRAME",
    "FleetConfig",
    "FleetEstimator",
    "FleetInputError",
    "FleetLogFull",
    "LandmarkReading",
    "Measurement",
    "Odometry",
    "RobotReading",
    "keyframe_name",
    "odom_name",
    "range_bias_name",
    "speed_gain_name",
    "yaw_rate_gain_name",
]

WORLD_FRAME = "world"
#: Order of the measurement kinds at one stamp (odometry first: a reading is applied after the
#: motion up to its own time).
_KIND_ORDER = {"odometry": 0, "landmark": 1, "robot": 2}
#: the same order by the wire's kind codes
_WIRE_KIND_ORDER = {KIND_ODOMETRY: 0, KIND_LANDMARK: 1, KIND_ROBOT: 2}
#: Variance (m^2, per axis) of the position of a robot's reading target (its barcode) in its
#: base frame, taken at the base origin: a robot-robot reading is a position-only relation to
#: a point frame ``<keyframe>/base`` that this near-rigid mount ties to the observed keyframe
#: (the sparse back end's position-only factors end at a point frame).
MOUNT_VARIANCE = 1e-6
#: Most measurements of all robots in the log (``FleetConfig.max_log``): 2 million, about
#: 0.4 GB of wire records with their index (about 200 bytes a measurement).
MAX_LOG = 2_000_000
#: s of data between two checkpoints of the map (``FleetConfig.checkpoint_period``)
CHECKPOINT_PERIOD = 60.0
#: checkpoints kept (``FleetConfig.max_checkpoints``)
MAX_CHECKPOINTS = 3
#: Eigenvalue floor (m^2, rad^2) of a keyframe increment's covariance: a robot at rest has an
#: increment of (numerically) zero covariance.
_INCREMENT_VARIANCE_FLOOR = 1e-12


class FleetLogFull(FleetInputError):
    """The measurement log holds ``max_log`` measurements: a new one is refused."""


@dataclass(frozen=True)
class FleetConfig:
    """The fleet: its robots, their start poses (the world pose of each odometry frame's
    origin, (x, y, theta)) and the placement covariance of those (3, 3, world axes, the same
    for every robot), the readings' noise law, the store's gate, and the keyframe and
    re-solve periods [s of data]; ``keep_solved_map``: see the field."""

    robots: tuple[int, ...]
    start_poses: dict[int, np.ndarray]
    start_cov: np.ndarray = field(default_factory=lambda: np.eye(3) * 1e-9)
    reading_model: RangeBearingModel | None = None
    gate_probability: float = 0.997
    keyframe_period: float = 10.0
    solve_period: float = 10.0
    #: keep the landmark map of every periodic solve (``FleetEstimator.solved_map`` and
    #: ``take_solved_maps``: means and each landmark's marginal covariance, kept until
    #: taken): what a node publishes without a solve of its own, which would change the
    #: store's iterates
    keep_solved_map: bool = False
    #: most measurements (of all robots) in the measurement log
    max_log: int = MAX_LOG
    #: s of data between two checkpoints of the map (taken at a periodic solve): a rebuild
    #: starts from the newest one before its earliest late arrival instead of replaying the
    #: whole log; 0: none
    checkpoint_period: float = CHECKPOINT_PERIOD
    #: checkpoints kept (each a copy of the map: the store, the keyframes, the counts)
    max_checkpoints: int = MAX_CHECKPOINTS
    #: prior sigma [m] of each robot's camera range bias (a state estimated with the map,
    #: see the module docstring); None: no bias state (the readings' model as it is)
    range_bias_sigma: float | None = None
    #: prior sigma (dimensionless) of each robot's yaw-rate gain and speed gain (states
    #: estimated with the map, see the module docstring); None: no gain states
    odometry_gain_sigma: float | None = None

    def __post_init__(self) -> None:
        robots = tuple(self.robots)
        if not robots or len(set(robots)) != len(robots):
            raise FleetInputError(f"robots: need distinct robot numbers, got {self.robots!r}")
        for r in robots:
            if isinstance(r, bool) or not isinstance(r, int | np.integer) or r < 0:
                raise FleetInputError(f"robots: {r!r} is not a robot number (an int >= 0)")
            pose = self.start_poses.get(r)
            if pose is None:
                raise FleetInputError(f"start_poses: robot {r} has no start pose")
            _vector(pose, 3, f"start_poses[{r}]")
        _covariance(self.start_cov, 3, "start_cov", definite=True)
        if not 0.0 < self.gate_probability < 1.0:
            raise FleetInputError(
                f"gate_probability must lie in (0, 1), got {self.gate_probability}"
            )
        if isinstance(self.max_log, bool) or not int(self.max_log) >= 1:
            raise FleetInputError(f"max_log must be an int >= 1, got {self.max_log!r}")
        for name, unit in (("range_bias_sigma", " of metres"), ("odometry_gain_sigma", "")):
            sigma = getattr(self, name)
            if sigma is not None and (
                isinstance(sigma, bool)
                or not isinstance(sigma, float | int)
                or not (math.isfinite(sigma) and sigma > 0)
            ):
                raise FleetInputError(
                    f"{name} must be None or a positive number{unit}, got {sigma!r}"
                )
        for name in ("keyframe_period", "solve_period"):
            if not getattr(self, name) > 0.0:
                raise FleetInputError(f"{name} must be > 0, got {getattr(self, name)}")
        period = self.checkpoint_period
        if (
            isinstance(period, bool)
            or not isinstance(period, float | int)
            or not (math.isfinite(period) and period >= 0.0)
        ):
            raise FleetInputError(f"checkpoint_period must be a number >= 0, got {period!r}")
        kept = self.max_checkpoints
        if isinstance(kept, bool) or not isinstance(kept, int) or kept < 1:
            raise FleetInputError(f"max_checkpoints must be an int >= 1, got {kept!r}")


def odom_name(robot: int) -> str:
    return f"robot{int(robot)}/odom"


def keyframe_name(robot: int, k: int) -> str:
    return f"robot{int(robot)}/kf{int(k)}"


def range_bias_name(robot: int) -> str:
    """The store's calibration of robot N's camera range bias (``range_bias_sigma``)."""
    return f"robot{int(robot)}/range_bias"


def yaw_rate_gain_name(robot: int) -> str:
    """The store's calibration of robot N's yaw-rate gain (``odometry_gain_sigma``)."""
    return f"robot{int(robot)}/yaw_rate_gain"


def speed_gain_name(robot: int) -> str:
    """The store's calibration of robot N's speed gain (``odometry_gain_sigma``)."""
    return f"robot{int(robot)}/speed_gain"


def _vector(v: Any, n: int, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise FleetInputError(f"{what}: expected {n} values, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FleetInputError(f"{what}: non-finite value")
    return a


def _covariance(c: Any, n: int, what: str, definite: bool) -> np.ndarray:
    """The covariance ``c`` (n, n) symmetrized; FleetInputError unless it is finite, symmetric
    and positive definite (``definite``) or semi-definite (to 1e-9 of its scale)."""
    a = np.asarray(c, dtype=float)
    if a.shape != (n, n):
        raise FleetInputError(f"{what}: expected a ({n}, {n}) covariance, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise FleetInputError(f"{what}: non-finite covariance")
    scale = max(float(np.abs(a).max()), 1e-300)
    if float(np.abs(a - a.T).max()) > 1e-9 * scale:
        raise FleetInputError(f"{what}: covariance is not symmetric")
    sym = 0.5 * (a + a.T)
    try:  # a Cholesky factorization exists exactly for positive definite matrices
        np.linalg.cholesky(sym if definite else sym + np.eye(n) * (1e-9 * scale))
    except np.linalg.LinAlgError:
        kind = "definite" if definite else "semi-definite"
        raise FleetInputError(f"{what}: covariance is not positive {kind}") from None
    if definite and not float(np.min(np.diag(sym))) > 0.0:
        raise FleetInputError(f"{what}: covariance is not positive definite")
    return sym


def _right_cov(pose: np.ndarray, parent_cov: np.ndarray) -> np.ndarray:
    """Parent-convention covariance of ``pose`` in the right convention, B C B^T."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    B = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return B @ parent_cov @ B.T


def _floored(cov: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return (v * np.maximum(w, _INCREMENT_VARIANCE_FLOOR)) @ v.T


def _point_relation(point: np.ndarray, cov: np.ndarray) -> UncertainTransform:
    """A position-only relation: ``point`` with information ``cov^-1``, none on rotation."""
    info = np.zeros((3, 3))
    info[:2, :2] = np.linalg.inv(cov)
    return UncertainTransform.from_information(SE2(float(point[0]), float(point[1]), 0.0), info)


#: Odometry messages of a robot before the application front, at least, before they are
#: dropped from its decoded odometry (they stay in the log).
_PRUNE_CHUNK = 256


@dataclass
class _Robot:
    """One robot's received odometry from the application front on (sorted by stamp; the
    rest is in the log), the stamps of all of it, and its keyframes."""

    #: every odometry stamp received, sorted (8 bytes each: the check for a second message
    #: at one stamp)
    all_stamps: array = field(default_factory=lambda: array("d"))
    stamps: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    covs: list[np.ndarray] = field(default_factory=list)
    kf_stamps: list[float] = field(default_factory=list)
    kf_poses: list[np.ndarray] = field(default_factory=list)  # odometry pose at the keyframe
    kf_covs: list[np.ndarray] = field(default_factory=list)  # right covariance there
    # prediction base: (world pose of a keyframe at the last solve, its odometry pose)
    predicted_world: np.ndarray | None = None
    predicted_odom: np.ndarray | None = None
    #: odometry before the front was dropped from ``stamps``
    pruned: bool = False

    def prune(self, front: float) -> None:
        """Drop the odometry before the last message at or before ``front`` (the stamp of
        the last measurement applied: nothing is placed before it any more), in chunks."""
        i = bisect.bisect_right(self.stamps, front) - 1
        if i >= _PRUNE_CHUNK:
            del self.stamps[:i], self.poses[:i], self.covs[:i]
            self.pruned = True

    def keyframe_state(self) -> tuple:
        """The keyframes and the prediction base (what a checkpoint keeps of a robot)."""
        return (self.kf_stamps, self.kf_poses, self.kf_covs, self.predicted_world,
                self.predicted_odom)  # fmt: skip

    def set_keyframe_state(self, state: tuple) -> None:
        (self.kf_stamps, self.kf_poses, self.kf_covs, self.predicted_world,
         self.predicted_odom) = state  # fmt: skip

    def reset_keyframes(self) -> None:
        """Forget the keyframes and predictions (the odometry stays)."""
        self.kf_stamps, self.kf_poses, self.kf_covs = [], [], []
        self.predicted_world = self.predicted_odom = None

    def odometry_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The odometry pose and parent covariance at ``t``, interpolated; None if ``t`` is
        outside the received odometry."""
        i = bisect.bisect_left(self.stamps, t)
        if i < len(self.stamps) and self.stamps[i] == t:
            return self.poses[i], self.covs[i]
        if i == 0 or i == len(self.stamps):
            return None
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        a = (t - t0) / (t1 - t0)
        p0, p1 = self.poses[i - 1], self.poses[i]
        step = g.log(g.compose(g.inverse(p0), p1))
        pose = g.compose(p0, g.exp(a * step))
        return pose, (1.0 - a) * self.covs[i - 1] + a * self.covs[i]


#: The estimator's attributes derived from the log that a checkpoint copies (besides the
#: store and each robot's keyframes; the decoded odometry and the pending measurements are
#: read from the log again at a restore).
_MAP_FIELDS = ("_landmarks", "_last_applied", "_unplaced", "_next_solve", "_next_checkpoint",
               "accepted", "rejected", "accepted_by_robot", "rejected_by_robot", "solves",
               "solved_map", "_bias", "_gains")  # fmt: skip


@dataclass
class _Checkpoint:
    """The map of the log's measurements up to ``key`` (the order key of the last one
    applied), as an in-order run left it after a periodic solve."""

    key: tuple[float, int, int, int]
    fields: dict[str, Any]
    store: SparseTransformStore
    keyframes: dict[int, tuple]


class FleetEstimator:
    """Several robots' measurements into one map (see the module docstring)."""

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self._robots: dict[int, _Robot] = {int(r): _Robot() for r in config.robots}
        #: the measurement log: robot -> seq -> its wire record (encode_record)
        self._log: dict[int, dict[int, bytes]] = {int(r): {} for r in config.robots}
        self._log_size = 0
        #: per robot: ids 0 .. prefix - 1 are all held; the newest odometry stamp among them
        self._prefix: dict[int, int] = dict.fromkeys(self._robots, 0)
        self._prefix_odometry: dict[int, float] = dict.fromkeys(self._robots, -math.inf)
        self._beyond: dict[int, set[int]] = {r: set() for r in self._robots}  # held past a gap
        self._waiting: frozenset[int] = frozenset(self._robots)
        #: the map needs a rebuild from the log (see the module docstring)
        self.stale = False
        self.duplicates = 0
        self.rebuilds = 0
        #: measurements that made the map stale (arrived after later ones were applied)
        self.late_arrivals = 0
        #: the stamp of the checkpoint the last rebuild started from (None: a replay of the
        #: whole log, or no rebuild yet)
        self.last_rebuild_from: float | None = None
        #: the checkpoints of the map, oldest first (see FleetConfig.checkpoint_period); only
        #: those before every late arrival since are kept
        self._checkpoints: list[_Checkpoint] = []
        #: the maps of the periodic solves not taken yet (take_solved_maps), oldest first
        self._untaken_maps: list[tuple[float, list[str], np.ndarray, np.ndarray]] = []
        self._last_taken_stamp = -math.inf
        self._reset_map()

    def _reset_map(self) -> None:
        """Everything derived from the log (the store, keyframes, counts) back to the start."""
        config = self.config
        self.store = SparseTransformStore(dim=2, gate_probability=config.gate_probability)
        for robot in self._robots.values():
            robot.reset_keyframes()
        self._pending: list[tuple[float, int, int, int, Measurement]] = []
        self._landmarks: dict[str, np.ndarray] = {}  # name -> predicted world position
        self._last_applied: tuple[float, int, int, int] | None = None
        #: per robot, the earliest stamp of a reading left unplaced: its odometry did not
        #: reach that stamp when it was applied
        self._unplaced: dict[int, float] = {}
        self._next_solve: float | None = None
        self._next_checkpoint: float | None = None
        self.accepted: dict[str, int] = {"odometry": 0, "landmark": 0, "robot": 0}
        self.rejected: dict[str, int] = {}
        self.accepted_by_robot: dict[int, dict[str, int]] = {
            int(r): {"odometry": 0, "landmark": 0, "robot": 0} for r in config.robots
        }
        #: the refusals by the robot whose measurement it was
        self.rejected_by_robot: dict[int, dict[str, int]] = {int(r): {} for r in config.robots}
        self.solves = 0
        #: (stamp, names, means (L, 2), covariances (L, 2, 2): each landmark's marginal) in
        #: ``world`` at the last periodic solve, with ``keep_solved_map``; None before the first
        self.solved_map: tuple[float, list[str], np.ndarray, np.ndarray] | None = None
        #: each robot's range bias [m] at the last periodic solve (with range_bias_sigma)
        self._bias: dict[int, float] = {}
        if config.range_bias_sigma is not None:
            for r in config.robots:
                self.store.add_calibration(range_bias_name(r), float(config.range_bias_sigma))
                self._bias[int(r)] = 0.0
        #: each robot's (yaw-rate gain, speed gain) at the last periodic solve (with
        #: odometry_gain_sigma)
        self._gains: dict[int, tuple[float, float]] = {}
        if config.odometry_gain_sigma is not None:
            for r in config.robots:
                for name in (yaw_rate_gain_name(r), speed_gain_name(r)):
                    self.store.add_calibration(name, float(config.odometry_gain_sigma))
                self._gains[int(r)] = (0.0, 0.0)
        for r in config.robots:
            pose = np.asarray(config.start_poses[r], dtype=float)
            self.store.add_relation(
                WORLD_FRAME,
                odom_name(r),
                UncertainTransform(SE2(*pose), np.asarray(config.start_cov, dtype=float)),
            )

    # ------------------------------------------------------------------ input
    def add(self, m: Measurement, apply: bool = True) -> bool:
        """Take one measurement; False if its id was seen before (nothing changes then).

        The measurement is kept in the log in wire form, and used as it decodes from there
        (its covariance symmetrized by its upper part), so that a map rebuilt from the log is
        the same bit for bit. With ``apply`` (the default), what the watermark allows is
        applied now (:meth:`apply_due`, rebuilding a stale map first); without it, the caller
        calls :meth:`apply_due` (after a batch, say).

        FleetInputError if it is bad input (see the module docstring), or if it is out of its
        robot's stamp order against the neighbouring ids held; FleetLogFull if the log is
        full. Nothing changes then.
        """
        r, seq = self._validate(m)
        record = encode_record(m)
        log = self._log[r]
        held = log.get(seq)
        if held is not None:
            if held != record:
                raise FleetInputError(
                    f"measurement id (robot {r}, seq {seq}) reused for a different measurement"
                )
            self.duplicates += 1
            return False
        m = decode_record(record, r)
        stamp = float(m.stamp)
        for other, later in ((seq - 1, False), (seq + 1, True)):
            near = log.get(other)
            if near is None:
                continue
            near_stamp = record_head(near)[2]
            if (near_stamp < stamp) if later else (near_stamp > stamp):
                raise FleetInputError(
                    f"robot {r}, seq {seq} at stamp {stamp} is out of its robot's stamp order "
                    f"(seq {other} is at {near_stamp})"
                )
        robot = self._robots[r]
        if isinstance(m, Odometry):
            k = bisect.bisect_left(robot.all_stamps, stamp)
            if k < len(robot.all_stamps) and robot.all_stamps[k] == stamp:
                raise FleetInputError(f"odometry of robot {r}: a second message at stamp {stamp}")
        if self._log_size >= self.config.max_log:
            raise FleetLogFull(f"the measurement log holds max_log = {self.config.max_log}")
        log[seq] = record
        self._log_size += 1
        self._advance_prefix(r, seq)
        if isinstance(m, Odometry):
            robot.all_stamps.insert(k, stamp)
            if not robot.pruned or stamp > robot.stamps[0]:  # else older than the front: stale
                i = bisect.bisect_left(robot.stamps, stamp)
                robot.stamps.insert(i, stamp)
                robot.poses.insert(i, np.asarray(m.pose, dtype=float).copy())
                robot.covs.insert(i, np.asarray(m.cov, dtype=float).copy())
            if stamp >= self._unplaced.get(r, math.inf):
                self._mark_stale((self._unplaced[r],))  # before the reading left unplaced
        order = (stamp, _KIND_ORDER[_kind(m)], r, seq)
        if self._last_applied is not None and order < self._last_applied:
            self._mark_stale(order)
        if not self.stale:
            heapq.heappush(self._pending, (*order, m))
        if apply:
            self.apply_due()
        return True

    def _mark_stale(self, key: tuple) -> None:
        """A measurement the applied map lacks, at order ``key``: the map is stale, and the
        checkpoints at or after ``key`` are dropped (they lack it too)."""
        self.stale = True
        self.late_arrivals += 1
        self._checkpoints = [c for c in self._checkpoints if c.key < key]

    def _advance_prefix(self, r: int, seq: int) -> None:
        """Note that robot r's ``seq`` is held; move its contiguous prefix on."""
        log = self._log[r]
        if seq != self._prefix[r]:
            self._beyond[r].add(seq)
            return
        k = seq
        beyond = self._beyond[r]
        while k in log:
            beyond.discard(k)
            kind, _seq, stamp = record_head(log[k])
            if kind == 0:
                self._prefix_odometry[r] = max(self._prefix_odometry[r], stamp)
            k += 1
        self._prefix[r] = k

    def apply_due(self, rebuild: bool = True) -> None:
        """Apply what the watermark allows; a stale map is rebuilt first (with ``rebuild``)
        or left as it is, nothing applied (without: the caller rebuilds later)."""
        if self.stale:
            if rebuild:
                self.rebuild()
            return
        self._apply(self._watermark(), strict=True)

    def flush(self) -> None:
        """Apply every buffered measurement now (the end of a run, or before a query); a
        stale map is rebuilt first."""
        if self.stale:
            self.rebuild()
        self._apply(math.inf)

    def rebuild(self, full: bool = False) -> None:
        """Rebuild the map from the log: from the newest checkpoint (every one kept is before
        every late arrival), or from a fresh store without one or with ``full``; then every
        logged measurement after that applied in order up to the watermark (the rest
        buffered). The map is bit for bit the one a full replay gives. Cost: the copy of the
        checkpoint, one pass over the log's record heads, the replay of what follows the
        checkpoint (of the whole log without one)."""
        if full:
            self._checkpoints = []
        start = self._checkpoints[-1] if self._checkpoints else None
        if start is None:
            self._reset_map()
        else:
            self._restore(start)
        self.last_rebuild_from = None if start is None else start.key[0]
        front = self._last_applied
        pending = []
        for r, log in self._log.items():
            odometry: list[tuple[float, int, bytes]] = []  # (stamp, seq, record)
            after: dict[int, Measurement] = {}  # those after the front, decoded once
            for seq, record in log.items():
                kind, _seq, stamp = record_head(record)
                key = (stamp, _WIRE_KIND_ORDER[kind], r, seq)
                if kind == KIND_ODOMETRY:
                    odometry.append((stamp, seq, record))
                if front is None or key > front:
                    m = after[seq] = decode_record(record, r)
                    pending.append((*key, m))
            odometry.sort(key=lambda o: o[0])
            # decoded from the last message at or before the front on (none is placed before)
            first = 0
            if front is not None:
                first = max(0, bisect.bisect_right([o[0] for o in odometry], front[0]) - 1)
            decoded = [
                cast(Odometry, after.get(seq) or decode_record(rec, r))
                for _stamp, seq, rec in odometry[first:]
            ]
            robot = self._robots[r]
            robot.stamps = [float(o.stamp) for o in decoded]
            robot.poses = [np.asarray(o.pose, dtype=float) for o in decoded]
            robot.covs = [np.asarray(o.cov, dtype=float) for o in decoded]
            robot.pruned = first > 0
        heapq.heapify(pending)
        self._pending = pending
        self.stale = False
        self.rebuilds += 1
        self._untaken_maps.clear()
        self._apply(self._watermark(), strict=True)
        # the replay solves again at every period: keep the maps of the solves not taken
        # before, or else the rebuilt map's latest (so it is published again)
        newer = [m for m in self._untaken_maps if m[0] > self._last_taken_stamp]
        self._untaken_maps[:] = newer or self._untaken_maps[-1:]

    @property
    def checkpoint_stamps(self) -> list[float]:
        """The stamps of the checkpoints kept, oldest first (FleetConfig.checkpoint_period)."""
        return [c.key[0] for c in self._checkpoints]

    def _take_checkpoint(self) -> None:
        """Keep a copy of the map as it is now (after a periodic solve of an in-order run)."""
        assert self._last_applied is not None
        self._checkpoints.append(
            _Checkpoint(
                self._last_applied,
                _copy.deepcopy({name: getattr(self, name) for name in _MAP_FIELDS}),
                self.store.copy(),
                {r: _copy.deepcopy(robot.keyframe_state()) for r, robot in self._robots.items()},
            )
        )
        del self._checkpoints[: -self.config.max_checkpoints]

    def _restore(self, cp: _Checkpoint) -> None:
        """The map of checkpoint ``cp`` (copied: it stays for later rebuilds)."""
        for name, value in _copy.deepcopy(cp.fields).items():
            setattr(self, name, value)
        self.store = cp.store.copy()
        for r, state in cp.keyframes.items():
            self._robots[r].set_keyframe_state(_copy.deepcopy(state))

    def set_waiting(self, robots: Any) -> None:
        """The robots the watermark waits for (all by default): measurements are applied
        once the odometry of each of these is beyond their stamp. Applies nothing by itself
        (call :meth:`apply_due`)."""
        chosen = frozenset(int(r) for r in robots)
        if not chosen <= set(self._robots):
            raise FleetInputError(f"set_waiting: {sorted(chosen)} is not within the fleet")
        self._waiting = chosen

    @property
    def waiting(self) -> frozenset[int]:
        return self._waiting

    def _watermark(self) -> float:
        return min((self._prefix_odometry[r] for r in self._waiting), default=math.inf)

    # ------------------------------------------------------------------ the log
    @property
    def received_by_robot(self) -> dict[int, int]:
        """Distinct measurement ids held per robot (duplicates and refusals not counted)."""
        return {r: len(log) for r, log in self._log.items()}

    def decoded_odometry(self, robot: int) -> int:
        """Odometry messages of ``robot`` kept decoded (from the application front on)."""
        return len(self._robots[int(robot)].stamps)

    @property
    def log_size(self) -> int:
        """Measurements in the log (all robots)."""
        return self._log_size

    def held_ranges(self, robot: int) -> list[tuple[int, int]]:
        """The ids of ``robot`` held, as sorted inclusive ranges (first, last) of seq."""
        r = int(robot)
        out: list[tuple[int, int]] = []
        if self._prefix[r]:
            out.append((0, self._prefix[r] - 1))
        for seq in sorted(self._beyond[r]):
            if out and out[-1][1] == seq - 1:
                out[-1] = (out[-1][0], seq)
            else:
                out.append((seq, seq))
        return out

    def next_seq(self, robot: int) -> int:
        """One past the highest seq of ``robot`` held (0 if none)."""
        r = int(robot)
        return max(self._beyond[r], default=self._prefix[r] - 1) + 1

    def records(self, robot: int, first: int, last: int) -> list[bytes]:
        """The wire records of ``robot``'s ids ``first .. last`` held, in seq order."""
        log = self._log[int(robot)]
        if last - first < len(log):
            return [log[s] for s in range(int(first), int(last) + 1) if s in log]
        return [log[s] for s in sorted(log) if first <= s <= last]

    def measurement(self, robot: int, seq: int) -> Measurement | None:
        """The measurement ``(robot, seq)`` of the log, None if it is not held."""
        record = self._log.get(int(robot), {}).get(int(seq))
        return None if record is None else decode_record(record, int(robot))

    def _validate(self, m: Any) -> tuple[int, int]:
        if not isinstance(m, Odometry | LandmarkReading | RobotReading):
            raise FleetInputError(f"not a fleet measurement: {type(m).__name__}")
        if isinstance(m.robot, bool) or not isinstance(m.robot, int | np.integer):
            raise FleetInputError(f"robot: expected a robot number, got {m.robot!r}")
        if int(m.robot) not in self._robots:
            raise FleetInputError(f"robot {m.robot} is not in the fleet {self.config.robots}")
        if isinstance(m.seq, bool) or not isinstance(m.seq, int | np.integer) or m.seq < 0:
            raise FleetInputError(f"seq: expected an int >= 0, got {m.seq!r}")
        if not isinstance(m.stamp, float | int) or not math.isfinite(m.stamp):
            raise FleetInputError(f"stamp: expected a finite number, got {m.stamp!r}")
        if isinstance(m, Odometry):
            _vector(m.pose, 3, "odometry pose")
            _covariance(m.cov, 3, "odometry covariance", definite=False)
        else:
            _vector(m.point, 2, "reading point")
            _covariance(m.cov, 2, "reading covariance", definite=True)
        if isinstance(m, LandmarkReading):
            if not isinstance(m.landmark, str) or not m.landmark:
                raise FleetInputError(f"landmark: expected a non-empty name, got {m.landmark!r}")
            if m.landmark == WORLD_FRAME or m.landmark.startswith("robot"):
                raise FleetInputError(f"landmark {m.landmark!r}: the name of a fleet frame")
        if isinstance(m, RobotReading):
            if isinstance(m.observed, bool) or int(m.observed) not in self._robots:
                raise FleetInputError(
                    f"observed robot {m.observed!r} is not in the fleet {self.config.robots}"
                )
            if int(m.observed) == int(m.robot):
                raise FleetInputError(f"robot {m.robot} cannot read itself")
        return int(m.robot), int(m.seq)

    def _count(self, reason: str, robot: int) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        mine = self.rejected_by_robot[int(robot)]
        mine[reason] = mine.get(reason, 0) + 1

    # ------------------------------------------------------------------ applying
    def _apply(self, until: float, strict: bool = False) -> None:
        """Apply the buffered measurements stamped before ``until`` (or at it, unless
        ``strict``), in stamp order."""
        while self._pending and (
            self._pending[0][0] < until or (not strict and self._pending[0][0] == until)
        ):
            stamp, kind, robot, seq, m = heapq.heappop(self._pending)
            self._last_applied = (stamp, kind, robot, seq)
            if isinstance(m, Odometry):
                self._apply_odometry(m)
            elif isinstance(m, LandmarkReading):
                self._apply_landmark(m)
            else:
                self._apply_robot(m)
            if self._next_solve is None:
                self._next_solve = stamp + self.config.solve_period
            elif stamp >= self._next_solve:
                self._next_solve = stamp + self.config.solve_period
                self._solve(stamp)
                period = self.config.checkpoint_period
                if period > 0 and (self._next_checkpoint is None or stamp >= self._next_checkpoint):
                    self._next_checkpoint = stamp + period
                    self._take_checkpoint()
        if self._last_applied is not None:
            for state in self._robots.values():
                state.prune(self._last_applied[0])

    def _unplaced_reading(self, r: int, t: float, reader: int) -> None:
        """A reading of ``reader`` at ``t`` cannot be placed: robot r's odometry does not
        reach ``t`` (or r has a keyframe after it). Counted ``late``; odometry of r at or
        after ``t`` arriving later marks the map stale (a rebuild places the reading)."""
        self._count("late", reader)
        stamps = self._robots[r].stamps
        if stamps and t > stamps[-1]:  # placeable once odometry at or after t arrives
            self._unplaced[r] = min(self._unplaced.get(r, math.inf), t)

    def _apply_odometry(self, m: Odometry) -> None:
        robot = self._robots[m.robot]
        if not robot.kf_stamps or m.stamp >= robot.kf_stamps[-1] + self.config.keyframe_period:
            self._keyframe(m.robot, float(m.stamp))
        self.accepted["odometry"] += 1
        self.accepted_by_robot[m.robot]["odometry"] += 1

    def _keyframe(self, r: int, t: float) -> str | None:
        """The name of robot r's keyframe at ``t`` (made now if ``t`` is after its last one);
        None if ``t`` is before its last keyframe or outside its odometry."""
        robot = self._robots[r]
        n = len(robot.kf_stamps)
        if n and robot.kf_stamps[-1] == t:
            return keyframe_name(r, n - 1)
        if n and t < robot.kf_stamps[-1]:
            return None
        at = robot.odometry_at(t)
        if at is None:
            return None
        pose, parent_cov = at
        right = _right_cov(pose, parent_cov)
        name = keyframe_name(r, n)
        if n == 0:
            rel = UncertainTransform(SE2(*pose), _floored(right))
            self.store.add_relation(odom_name(r), name, rel, source="odometry", stamp=t)
            robot.predicted_world = g.compose(np.asarray(self.config.start_poses[r]), pose)
            robot.predicted_odom = pose
        else:
            pa, ca = robot.kf_poses[-1], robot.kf_covs[-1]
            inc = g.compose(g.inverse(pa), pose)
            ad = g.adjoint(g.inverse(inc))
            cov = _floored(right - ad @ ca @ ad.T)
            rel = UncertainTransform(SE2(*inc), cov)
            gains = None
            if self._gains:
                gains = (yaw_rate_gain_name(r), speed_gain_name(r))
            self.store.add_relation(
                keyframe_name(r, n - 1), name, rel, source="odometry", stamp=t, odometry_gains=gains
            )
        robot.kf_stamps.append(t)
        robot.kf_poses.append(pose)
        robot.kf_covs.append(right)
        return name

    def _predicted_pose(self, r: int, t: float) -> np.ndarray | None:
        """Robot r's world pose at ``t`` predicted from the last solve and the odometry since."""
        robot = self._robots[r]
        at = robot.odometry_at(t)
        if at is None or robot.predicted_world is None or robot.predicted_odom is None:
            return None
        inc = self._executed(r, g.compose(g.inverse(robot.predicted_odom), at[0]))
        return g.compose(robot.predicted_world, inc)

    def _executed(self, r: int, inc: np.ndarray) -> np.ndarray:
        """Odometry increments (..., 3) of robot r as executed with its gains of the last
        periodic solve (unchanged without ``odometry_gain_sigma``)."""
        gains = self._gains.get(int(r))
        if gains is None:
            return inc
        flat = np.asarray(inc, dtype=float).reshape(-1, 3)
        out, _jac = gained_increment(g.to_matrix(flat), np.tile(gains, (flat.shape[0], 1)))
        return g.from_matrix(out).reshape(np.shape(inc))

    def _reading_cov(
        self, m: LandmarkReading | RobotReading, predicted: np.ndarray | None
    ) -> np.ndarray:
        """The reading's covariance: the reading model at the predicted point (with the
        observer's range bias, if any; at the measured one without a prediction), or the
        reading's own covariance without a model."""
        model = self.config.reading_model
        if model is None:
            return np.asarray(m.cov, dtype=float)
        if predicted is None:
            at = np.asarray(m.point, dtype=float)
        else:
            b = self._bias.get(int(m.robot), 0.0)
            at = predicted * (1.0 + b / max(float(np.linalg.norm(predicted)), 1e-12))
        return model.planar_covariances(at[None, :])[0]

    def _unbiased(self, m: LandmarkReading | RobotReading) -> np.ndarray:
        """The reading's point with the observer's current range bias taken off."""
        p = np.asarray(m.point, dtype=float)
        b = self._bias.get(int(m.robot), 0.0)
        rng = float(np.linalg.norm(p))
        return p * (max(rng - b, 0.1 * rng) / rng) if b and rng > 0 else p

    def _range_bias(self, robot: int) -> str | None:
        return None if self.config.range_bias_sigma is None else range_bias_name(robot)

    def _apply_landmark(self, m: LandmarkReading) -> None:
        kf = self._keyframe(m.robot, float(m.stamp))
        if kf is None:
            self._unplaced_reading(m.robot, float(m.stamp), m.robot)
            return
        pose = self._predicted_pose(m.robot, float(m.stamp))
        known = self._landmarks.get(m.landmark)
        predicted = None
        if pose is not None and known is not None:
            predicted = g.transform_points(g.inverse(pose), known[None, :])[0]
        cov = self._reading_cov(m, predicted)
        result = self.store.add_relation(
            kf,
            m.landmark,
            _point_relation(np.asarray(m.point), cov),
            stamp=float(m.stamp),
            range_bias=self._range_bias(m.robot),
        )
        if not result.accepted:
            self._count(str(result.reason or "gate"), m.robot)
            return
        if known is None and pose is not None:
            self._landmarks[m.landmark] = g.transform_points(pose, self._unbiased(m)[None, :])[0]
        self.accepted["landmark"] += 1
        self.accepted_by_robot[m.robot]["landmark"] += 1

    def _apply_robot(self, m: RobotReading) -> None:
        t = float(m.stamp)
        observed = int(m.observed)
        # both keyframes must be placeable before either is made
        for r in (m.robot, observed):
            robot = self._robots[r]
            if robot.odometry_at(t) is None or (robot.kf_stamps and t < robot.kf_stamps[-1]):
                self._unplaced_reading(r, t, m.robot)
                return
        kf_a = self._keyframe(m.robot, t)
        kf_b = self._keyframe(observed, t)
        assert kf_a is not None and kf_b is not None
        pa = self._predicted_pose(m.robot, t)
        pb = self._predicted_pose(observed, t)
        predicted = None
        if pa is not None and pb is not None:
            predicted = g.transform_points(g.inverse(pa), pb[None, :2])[0]
        cov = self._reading_cov(m, predicted)
        target = f"{kf_b}/base"
        if not self.store.has_frame(target):
            mount = _point_relation(np.zeros(2), np.eye(2) * MOUNT_VARIANCE)
            self.store.add_relation(kf_b, target, mount, stamp=t)
        result = self.store.add_relation(
            kf_a,
            target,
            _point_relation(np.asarray(m.point), cov),
            stamp=t,
            range_bias=self._range_bias(m.robot),
        )
        if not result.accepted:
            self._count(f"robot_reading_{result.reason or 'gate'}", m.robot)
            return
        self.accepted["robot"] += 1
        self.accepted_by_robot[m.robot]["robot"] += 1

    def _solve(self, stamp: float) -> None:
        """Re-solve the map and refresh the predictions (the landmarks, each robot's latest
        keyframe); keep the landmark map with ``keep_solved_map``."""
        self.store.solve()
        self.solves += 1
        if self.config.keep_solved_map and self._landmarks:
            names = list(self._landmarks)
            # each landmark's own 2 x 2 block: a sparse solve per landmark (cached for the
            # gate's next use of it), where the joint (2L, 2L) would cost L^2 blocks
            blocks = [self.store.joint_positions([n], WORLD_FRAME) for n in names]
            lm_means = np.array([b[0][0] for b in blocks]).reshape(-1, 2)
            covs = np.array([b[1] for b in blocks]).reshape(-1, 2, 2)
            self.solved_map = (stamp, names, lm_means, covs)
            self._untaken_maps.append(self.solved_map)
        means = self.store.mean_poses(WORLD_FRAME)
        for name in self._landmarks:
            self._landmarks[name] = means[name][:2, 2].copy()
        for r in self._bias:
            self._bias[r] = self.store.calibration(range_bias_name(r))[0]
        for r in self._gains:
            self._gains[r] = (
                self.store.calibration(yaw_rate_gain_name(r))[0],
                self.store.calibration(speed_gain_name(r))[0],
            )
        for r, robot in self._robots.items():
            if robot.kf_stamps:
                k = len(robot.kf_stamps) - 1
                robot.predicted_world = _pose_of(means[keyframe_name(r, k)])
                robot.predicted_odom = robot.kf_poses[k]

    def take_solved_maps(self) -> list[tuple[float, list[str], np.ndarray, np.ndarray]]:
        """The maps of the periodic solves since the last call, oldest first (each as
        ``solved_map``; with ``keep_solved_map``). After a rebuild: the rebuilt map's solves
        past the last one taken, or else its latest solve again. Applying many periods at
        once (a backlog, a rebuild) gives one map per solve, none skipped."""
        maps, self._untaken_maps = self._untaken_maps, []
        if maps:
            self._last_taken_stamp = max(self._last_taken_stamp, maps[-1][0])
        return maps

    # ------------------------------------------------------------------ queries
    @property
    def landmarks(self) -> list[str]:
        """The landmarks in the map, in the order they were first read."""
        return list(self._landmarks)

    def landmark_map(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(names, means (L, 2), joint covariance (2L, 2L)) of the landmarks in ``world``, at
        the batch optimum of everything applied (buffered measurements are applied first)."""
        self.flush()
        names = self.landmarks
        if not names:
            return [], np.zeros((0, 2)), np.zeros((0, 0))
        mean, cov = self.store.joint_positions(names, WORLD_FRAME)
        return names, np.asarray(mean), np.asarray(cov)

    def range_biases(self) -> dict[int, tuple[float, float]]:
        """Each robot's camera range bias [m], (mean, variance), at the batch optimum of
        everything applied (buffered measurements are applied first); empty without
        ``range_bias_sigma``."""
        self.flush()
        return {r: self.store.calibration(range_bias_name(r)) for r in self._bias}

    def odometry_gains(self) -> dict[int, tuple[tuple[float, float], tuple[float, float]]]:
        """Each robot's ((yaw-rate gain, variance), (speed gain, variance)) at the batch
        optimum of everything applied (buffered measurements are applied first); empty
        without ``odometry_gain_sigma``."""
        self.flush()
        return {
            r: (
                self.store.calibration(yaw_rate_gain_name(r)),
                self.store.calibration(speed_gain_name(r)),
            )
            for r in self._gains
        }

    def keyframes(self, robot: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps (K,), world poses (K, 3)) of a robot's keyframes at the batch optimum."""
        self.flush()
        r = self._robots[int(robot)]
        means = self.store.mean_poses(WORLD_FRAME)
        poses = [_pose_of(means[keyframe_name(robot, k)]) for k in range(len(r.kf_stamps))]
        return np.asarray(r.kf_stamps), np.asarray(poses).reshape(-1, 3)

    def trajectory(self, robot: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps (N,), world poses (N, 3)) at every received odometry stamp from the first
        keyframe on: the latest keyframe at or before the stamp, moved by the odometry since."""
        kf_t, kf_pose = self.keyframes(robot)
        r = self._robots[int(robot)]
        if kf_t.size == 0:
            return np.zeros(0), np.zeros((0, 3))
        stamps, odom = odometry_poses(
            [rec for rec in self._log[int(robot)].values() if rec[0] == 0]  # kind 0: odometry
        )
        order = np.argsort(stamps, kind="stable")
        stamps, odom = stamps[order], odom[order]
        keep = stamps >= kf_t[0]
        stamps = stamps[keep]
        odom = odom[keep]
        k = np.searchsorted(kf_t, stamps, side="right") - 1
        kf_odom = np.asarray(r.kf_poses)[k]
        poses = g.compose(kf_pose[k], self._executed(robot, g.compose(g.inverse(kf_odom), odom)))
        return stamps, poses

    def counts(self) -> dict[str, Any]:
        """Accepted and refused measurements, duplicates ignored, solves, keyframes."""
        return {
            "accepted": dict(self.accepted),
            "rejected": dict(sorted(self.rejected.items())),
            "duplicates": self.duplicates,
            "solves": self.solves,
            "keyframes": {r: len(v.kf_stamps) for r, v in self._robots.items()},
            "pending": len(self._pending),
            "log_size": self._log_size,
        }


def _kind(m: Measurement) -> str:
    if isinstance(m, Odometry):
        return "odometry"
    return "landmark" if isinstance(m, LandmarkReading) else "robot"


def _pose_of(T: np.ndarray) -> np.ndarray:
    """(x, y, theta) of a homogeneous 3 x 3 pose."""
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])
