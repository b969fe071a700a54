"""The MRCLAM replay's message stream: one robot of a dataset folder as the estimator's inputs.

:func:`build_stream` turns a dataset (:mod:`orasis_uncertainty.datasets.mrclam`) into the
messages the estimator gets, identical offline and over ROS:

- ``odometry`` (pose of base in odom, ROS covariance): the velocity commands, delayed by
  ``command_delay`` (see ``mrclam.DEFAULT_COMMAND_DELAY``), integrated exactly along arcs with
  the covariance of ``motion_model.MotionNoise``, at every measurement stamp and every
  ``odom_period`` s; the estimator anchors ``odom`` at the first one, so the odometry frame
  is the robot's pose at the start of the replay;
- ``observations`` (base -> ``landmark_<subject>``): range-bearing readings, their range
  corrected for the camera's bearing-dependent error (``motion_model.RangeCalibration``), as
  a position with the covariance of ``motion_model.RangeBearingNoise`` (inflated for the
  readings' correlation in time) at the measured range, as a sensor reports it, yaw "not
  measured". The estimator gets that noise law as the base frame's reading model
  (:func:`reading_model`, ``models.reading_model``) and evaluates it at its predicted range.

Plus what the evaluation needs (ground truth, dead reckoning on the fine command grid). No ROS
here: the runners (:mod:`orasis_uncertainty.apps.replay_runners`) publish or call the
estimator.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.estimation.estimator import EstimatorConfig
from orasis_uncertainty.models import motion_model as mm
from orasis_uncertainty.models.reading_model import RangeBearingModel

__all__ = [
    "ANCHOR_VARIANCE",
    "DEFAULT_WINDOW",
    "DEFAULT_WINDOW_RESOLVE_ITERATIONS",
    "ReplayOptions",
    "ReplayStream",
    "build_stream",
    "correlation_inflation",
    "decimate",
    "estimator_config",
    "inflated_noise",
    "landmark_name",
    "reading_model",
]

#: Variance of the odometry at its first stamp (the odom origin), m^2 and rad^2.
ANCHOR_VARIANCE = 1e-9
#: Errors of successive readings of one landmark are strongly correlated in time. Measured on
#: dataset 6 (all robots, residuals against ground truth after the range calibration,
#: normalized by the sigmas of ``RangeBearingNoise``, |z| < 4, pairs of readings of one
#: landmark by one robot): range 0.86 / 0.86 / 0.81 / 0.77 / 0.69 / 0.62 / 0.55 at 0.25 / 1 /
#: 2 / 4 / 8 / 16 / 32 s lag, bearing 0.60 / 0.57 / 0.52 / 0.48 / 0.42 / 0.35 / 0.24
#: (``replay DATASET --calibrate`` prints them). Treating each reading as independent would
#: count the same error dozens of times. The replay therefore keeps at most one reading per
#: landmark every ``observation_interval`` seconds (5 s, kept from the first calibration) and
#: inflates the range and the bearing variance by the AR(1) factors (1 + rho) / (1 - rho) of
#: their own correlation at that interval, rho = exp(-interval / correlation_time); the
#: correlation times are set so that rho(5 s) is the measured one (range 0.75 -> 17.3 s,
#: bearing 0.46 -> 6.4 s; variance factors 7.0 and 2.7, sigma x 2.6 and x 1.6).
#: ``observation_interval = 0`` replays every reading as independent (factor 1): the naive
#: model, for comparison. (Before the range calibration the same measurement gave 0.97 / 0.87 /
#: 0.77 / 0.59 / 0.39 / 0.28 and one time, 7.4 s, for both.) The slow part of the corrected
#: range errors is mostly a bias per robot (medians after the leave-one-robot-out calibration
#: -0.03 / +0.06 / -0.05 / +0.04 / -0.01 m) that no thinning averages away.
DEFAULT_CORRELATION_TIME = 17.3
DEFAULT_BEARING_CORRELATION_TIME = 6.4
DEFAULT_OBSERVATION_INTERVAL = 5.0
#: Yaw variance of a position-only reading: the "not measured" value of the ROS messages
#: (``ros.conversions.NOT_MEASURED_VARIANCE``, docs/conventions.md).
OBSERVATION_YAW_VARIANCE = 1.0e6
#: The store's sliding window for the replay (keyframes) and the Gauss-Newton steps of its
#: intermediate re-solves (``EstimatorConfig.window_resolve_iterations``; None = to
#: convergence). Chosen by a criterion free of ground truth (docs/mrclam.md): the smallest
#: window whose landmarks are within 0.05 m RMS of the batch optimum of the same inputs for
#: every dataset-6 robot, covariance trace ratio in [0.8, 1.25], run time <= 20 s (else the
#: smallest worst-robot distance within 20 s). Window 200 with one step per re-solve: 0.019 /
#: 0.006 / 0.023 / 0.022 / 0.031 m from the batch optimum, ratio 0.95-1.01; window 150 misses
#: 0.05 m (robot 4: 0.09 m); window 10: 0.13 / 0.28 / 0.03 / 0.36 / 0.49 m.
DEFAULT_WINDOW = 200
DEFAULT_WINDOW_RESOLVE_ITERATIONS = 1


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay and how (defaults: the dataset-6 calibration, see motion_model)."""

    dataset: Path
    robot: int
    start: float = 0.0  # s after the first (delayed) command
    duration: float | None = None  # s; None = to the end of the commands
    odom_period: float = 0.1  # s between odometry messages (plus every measurement stamp)
    command_delay: float = mrclam.DEFAULT_COMMAND_DELAY
    motion_noise: mm.MotionNoise = field(default_factory=mm.MotionNoise)
    sensor_noise: mm.RangeBearingNoise = field(default_factory=mm.RangeBearingNoise)
    range_calibration: mm.RangeCalibration = field(default_factory=mm.RangeCalibration)
    gate_probability: float = 0.997
    observation_interval: float = DEFAULT_OBSERVATION_INTERVAL  # s per landmark; 0 = all
    correlation_time: float = DEFAULT_CORRELATION_TIME  # s, AR(1) time of the range errors
    bearing_correlation_time: float = DEFAULT_BEARING_CORRELATION_TIME  # s, of the bearings
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    checkpoint_period: float = 5.0  # s of data between snapshots of the estimates
    window: int | None = DEFAULT_WINDOW  # keyframes; None: the estimator's default
    # Gauss-Newton steps per intermediate window re-solve; None: to convergence
    window_resolve_iterations: int | None = DEFAULT_WINDOW_RESOLVE_ITERATIONS

    def __post_init__(self) -> None:
        for name in ("odom_period", "checkpoint_period"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.start >= 0.0:
            raise ValueError(f"start must be >= 0, got {self.start}")
        if self.duration is not None and not self.duration > 0.0:
            raise ValueError(f"duration must be > 0, got {self.duration}")
        if not self.gate_probability > 0.0:
            raise ValueError(f"gate_probability must be > 0, got {self.gate_probability}")
        if not self.observation_interval >= 0.0:
            raise ValueError(f"observation_interval must be >= 0, got {self.observation_interval}")
        for name in ("correlation_time", "bearing_correlation_time"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.window is not None and (
            isinstance(self.window, bool) or int(self.window) != self.window or self.window < 0
        ):
            raise ValueError(f"window must be an integer >= 0, got {self.window}")
        k = self.window_resolve_iterations
        if k is not None and (isinstance(k, bool) or int(k) != k or k < 1):
            raise ValueError(f"window_resolve_iterations must be an integer >= 1 or None, got {k}")
        if not self.command_delay >= 0.0:
            raise ValueError(f"command_delay must be >= 0, got {self.command_delay}")


@dataclass
class ReplayStream:
    """The message stream of one replay, plus what the evaluation needs."""

    options: ReplayOptions
    stamps: np.ndarray  # (K,) odometry stamps [s], strictly increasing
    poses: np.ndarray  # (K, 3) base in odom
    parent_covs: np.ndarray  # (K, 3, 3) ROS convention
    obs_after: np.ndarray  # (M,) index into stamps of the odometry each observation follows
    obs_stamp: np.ndarray  # (M,)
    obs_name: list[str]
    obs_point: np.ndarray  # (M, 2) in base
    obs_cov: np.ndarray  # (M, 2, 2)
    rejected: dict[str, int]  # by the reader, inside the replayed span
    anchor_pose: np.ndarray  # true pose (x, y, theta) of odom in the world
    truth: dict[str, np.ndarray]  # landmark name -> world (x, y)
    track_t: np.ndarray  # dead reckoning on the fine command grid
    track_pose: np.ndarray
    groundtruth: np.ndarray  # (G, 4) ground truth rows inside the span
    raw_counts: dict[str, int] = field(default_factory=dict)

    @property
    def inflation(self) -> tuple[float, float]:
        """The variance factors (1 + rho) / (1 - rho) of the range and of the bearing."""
        o = self.options
        return (
            correlation_inflation(o.observation_interval, o.correlation_time),
            correlation_inflation(o.observation_interval, o.bearing_correlation_time),
        )

    @property
    def t0(self) -> float:
        return float(self.stamps[0])

    def messages(self):
        """Yield ('odometry'|'observation', stamp, index) in publishing order."""
        j = 0
        m = self.obs_stamp.size
        for k in range(self.stamps.size):
            yield ("odometry", float(self.stamps[k]), k)
            while j < m and self.obs_after[j] == k:
                yield ("observation", float(self.obs_stamp[j]), j)
                j += 1


def correlation_inflation(interval: float, correlation_time: float) -> float:
    """(1 + rho) / (1 - rho) with rho = exp(-interval / correlation_time); 1 for interval 0."""
    if interval <= 0.0:
        return 1.0
    rho = math.exp(-interval / correlation_time)
    return (1.0 + rho) / (1.0 - rho)


def decimate(t: np.ndarray, subject: np.ndarray, interval: float) -> np.ndarray:
    """Mask keeping a reading when its landmark's last kept reading is >= interval s older."""
    keep = np.zeros(t.size, dtype=bool)
    last: dict[int, float] = {}
    for k in range(t.size):
        s = int(subject[k])
        if interval <= 0.0 or t[k] - last.get(s, -math.inf) >= interval:
            keep[k] = True
            last[s] = float(t[k])
    return keep


def inflated_noise(options: ReplayOptions) -> mm.RangeBearingNoise:
    """The sensor noise with the range and bearing sigmas scaled by sqrt of their AR(1)
    factors (exact for the range: its sigma is linear in the constants)."""
    n = options.sensor_noise
    f_range = math.sqrt(
        correlation_inflation(options.observation_interval, options.correlation_time)
    )
    f_bearing = math.sqrt(
        correlation_inflation(options.observation_interval, options.bearing_correlation_time)
    )
    return mm.RangeBearingNoise(
        n.range_sigma0 * f_range, n.range_sigma_slope * f_range, n.bearing_sigma * f_bearing
    )


def landmark_name(subject: int) -> str:
    return f"landmark_{int(subject)}"


def build_stream(
    options: ReplayOptions,
    extra_stamps: np.ndarray | None = None,
    data: mrclam.MrclamDataset | None = None,
    run: mrclam.RobotRun | None = None,
) -> ReplayStream:
    """Read the dataset and build the replay's odometry and observation streams.

    ``extra_stamps``: further stamps [s] that get an odometry message (those inside the
    replayed span; the cooperative replay's robot-robot readings). ``data`` / ``run``: the
    dataset and the robot's run, if already read."""
    if data is None:
        data = mrclam.load_dataset(options.dataset)
    if run is None:
        run = data.load_robot(options.robot)
    cmd = run.odometry.copy()
    cmd[:, 0] += options.command_delay
    t_begin = float(cmd[0, 0]) + options.start
    t_last = float(cmd[-1, 0])
    if t_begin >= t_last:
        raise ValueError(f"start {options.start} s is beyond the end of the commands")
    t_end = t_last if options.duration is None else min(t_last, t_begin + options.duration)

    def inside(t: np.ndarray) -> np.ndarray:
        return (t >= t_begin) & (t <= t_end)

    meas = run.measurements
    keep = inside(meas.t)
    outside = int(np.count_nonzero(~keep))
    in_span = np.flatnonzero(keep)
    thinned = decimate(meas.t[in_span], meas.subject[in_span], options.observation_interval)
    keep[in_span[~thinned]] = False
    rejected = {reason: int(np.count_nonzero(inside(t))) for reason, t in run.rejected_t.items()}
    if options.start == 0.0 and options.duration is None:
        # a full replay also counts the landmark readings outside the commands' span
        rejected["outside_odometry"] = outside
    m_t = meas.t[keep]
    grid = np.arange(t_begin, t_end + 1e-9, options.odom_period)
    extra = np.zeros(0) if extra_stamps is None else np.asarray(extra_stamps, dtype=float)
    stamps = np.unique(np.concatenate([[t_begin], grid, m_t, extra]))
    stamps = stamps[(stamps >= t_begin) & (stamps <= t_end)]
    # fine timeline: every command stamp inside the span plus every output stamp
    cmd_t = cmd[:, 0]
    fine = np.unique(np.concatenate([cmd_t[inside(cmd_t)], stamps]))
    idx = np.clip(np.searchsorted(cmd_t, fine, side="right") - 1, 0, len(cmd) - 1)
    track = mm.integrate_commands(
        fine,
        cmd[idx, 1],
        cmd[idx, 2],
        options.motion_noise,
        initial_left_cov=np.eye(3) * ANCHOR_VARIANCE,
    )
    at = np.searchsorted(fine, stamps)
    poses = track.pose[at]
    parent = mm.parent_cov(poses, track.right_cov(at))
    parent = 0.5 * (parent + np.swapaxes(parent, 1, 2))
    corrected = options.range_calibration.correct(meas.range[keep], meas.bearing[keep])
    points, covs = mm.range_bearing_to_point(corrected, meas.bearing[keep], inflated_noise(options))
    obs_after = np.searchsorted(stamps, m_t)  # stamps contains every m_t exactly
    anchor = run.groundtruth_pose(t_begin)
    gt = run.groundtruth
    gt = gt[(gt[:, 0] >= t_begin) & (gt[:, 0] <= t_end)]
    truth = {landmark_name(s): v[:2].copy() for s, v in data.landmarks.items()}
    return ReplayStream(
        options=options,
        stamps=stamps,
        poses=poses,
        parent_covs=parent,
        obs_after=obs_after,
        obs_stamp=m_t,
        obs_name=[landmark_name(s) for s in meas.subject[keep]],
        obs_point=points,
        obs_cov=covs,
        rejected=rejected,
        anchor_pose=anchor,
        truth=truth,
        track_t=fine,
        track_pose=track.pose,
        groundtruth=gt,
        raw_counts={
            "odometry_commands": int(np.count_nonzero(inside(cmd_t))),
            "odometry_messages": int(stamps.size),
            "observations": int(m_t.size),
            "readings_thinned": int(np.count_nonzero(~thinned)),
        },
    )


def reading_model(options: ReplayOptions) -> RangeBearingModel:
    """The readings' noise law (:func:`inflated_noise`) as the estimator's reading model."""
    n = inflated_noise(options)
    return RangeBearingModel(n.range_sigma0, n.range_sigma_slope, n.bearing_sigma)


def estimator_config(options: ReplayOptions) -> EstimatorConfig:
    config = EstimatorConfig(
        dim=2,
        base_frame=options.base_frame,
        odom_frame=options.odom_frame,
        output_frame=options.odom_frame,
        gate_probability=options.gate_probability,
        reading_models={options.base_frame: reading_model(options)},
    )
    if options.window is not None:
        config = dataclasses.replace(config, window=int(options.window))
    # unconditionally: None = to convergence, whatever EstimatorConfig's default (the node
    # gets 0 for it, node_parameters)
    k = options.window_resolve_iterations
    config = dataclasses.replace(config, window_resolve_iterations=None if k is None else int(k))
    # a re-solve at every keyframe: the schedule docs/mrclam.md's results were measured with
    return dataclasses.replace(config, window_resolve_every=1)
