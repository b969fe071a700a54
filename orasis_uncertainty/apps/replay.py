"""``replay``: MRCLAM real-data replay through the estimator, offline or over ROS topics.

``replay DATASET_DIR --robot N [--offline] [--rate R] [--json PATH] [--figure PATH]``

Both modes build one message stream from the dataset (:func:`build_stream`):

- ``odometry`` (geometry_msgs/PoseWithCovarianceStamped, pose of base in odom): the
  velocity commands, delayed by ``--command-delay`` (see ``mrclam.DEFAULT_COMMAND_DELAY``),
  integrated exactly along arcs with the covariance of ``motion_model.MotionNoise``
  (ROS / parent convention), at every measurement stamp and every ``--odom-period`` s; the
  estimator anchors ``odom`` at the first one, so the odometry frame is the robot's pose at
  the start of the replay and beacon estimates can be asked for in ``odom``;
- ``observations`` (nav_msgs/Odometry, header.frame_id = base, child = ``landmark_<subject>``):
  range-bearing readings, their range corrected for the camera's bearing-dependent range
  error (``motion_model.RangeCalibration``), as a position with the covariance of
  ``motion_model.RangeBearingNoise``, yaw variance "not measured" (1e6).

``--offline`` turns each message into the same core types with the same conversion functions
the node uses (``ros/conversions.py``, on plain stand-in objects) and calls the pure
``Estimator`` directly: no rclpy is imported on that path. The online mode publishes the
real messages into a running ``estimator`` node (started with ``output_frame: odom`` and
``relations: [odom:base_link]`` at 50 Hz) at most ``--rate`` times faster than real time, in
lock step so that the node sees exactly the offline sequence over its best-effort
subscriptions: after each odometry message it waits until the node's relation odom -> base
carries that stamp (resending a dropped message; a repeated stamp is refused, harmlessly),
after each observation until the node's ``/diagnostics`` (every 0.05 s) count of received
observations has reached it (accepted or refused alike). At the end it waits for the node's
periodic round of every beacon at the last stamp, and reads the node's counters.

The estimator runs with the store window ``--store-window`` (default
:data:`DEFAULT_STORE_WINDOW` keyframes, one Gauss-Newton step per intermediate re-solve,
``--store-resolve-iterations``), in both modes (the online mode passes them to the node).

Evaluation (``orasis_uncertainty.evaluation.metrics``): beacon errors in the world frame after the
SE(2) alignment given by the robot's ground-truth pose at the first replayed stamp (the
odometry frame's origin), inter-landmark distance errors (no alignment), 2-dof NEES against
the chi-square 95 % band, and the dead-reckoning position RMSE over the same span; beside
them the information floor (:func:`placement_floor`) and the band of the mean NEES when the
landmarks share the placement error (from the joint covariance of :func:`batch_reference`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from orasis_uncertainty.apps.cli import HelpFormatter, description
from orasis_uncertainty.apps.executables import find_executable
from orasis_uncertainty.blas import bound_blas_threads
from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.evaluation import batch_reference as batch
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.evaluation.batch_reference import BatchReference, odometry_residual
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.models import motion_model as mm
from orasis_uncertainty.ros import conversions as conv

__all__ = [
    "ReplayOptions",
    "ReplayResult",
    "ReplayStream",
    "batch_reference",
    "batch_summary",
    "build_stream",
    "evaluate",
    "main",
    "node_parameters",
    "odometry_residual",
    "placement_floor",
    "run_offline",
    "run_online",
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
OBSERVATION_YAW_VARIANCE = conv.NOT_MEASURED_VARIANCE
#: The store's sliding window for the replay (keyframes) and the Gauss-Newton steps of its
#: intermediate re-solves (``EstimatorConfig.window_resolve_iterations``; None = to
#: convergence). Chosen by a criterion free of ground truth (docs/mrclam.md): the smallest
#: window whose landmarks are within 0.05 m RMS of the batch optimum of the same inputs for
#: every dataset-6 robot, covariance trace ratio in [0.8, 1.25], run time <= 20 s (else the
#: smallest worst-robot distance within 20 s). Window 200 with one step per re-solve: 0.019 /
#: 0.006 / 0.023 / 0.022 / 0.031 m from the batch optimum, ratio 0.95-1.01; window 150 misses
#: 0.05 m (robot 4: 0.09 m); window 10: 0.13 / 0.28 / 0.03 / 0.36 / 0.49 m.
DEFAULT_STORE_WINDOW = 200
DEFAULT_STORE_RESOLVE_ITERATIONS = 1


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
    store_window: int | None = DEFAULT_STORE_WINDOW  # keyframes; None: the estimator's default
    # Gauss-Newton steps per intermediate window re-solve; None: to convergence
    store_resolve_iterations: int | None = DEFAULT_STORE_RESOLVE_ITERATIONS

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
        if self.store_window is not None and (
            isinstance(self.store_window, bool)
            or int(self.store_window) != self.store_window
            or self.store_window < 0
        ):
            raise ValueError(f"store_window must be an integer >= 0, got {self.store_window}")
        k = self.store_resolve_iterations
        if k is not None and (isinstance(k, bool) or int(k) != k or k < 1):
            raise ValueError(f"store_resolve_iterations must be an integer >= 1 or None, got {k}")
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


def build_stream(options: ReplayOptions) -> ReplayStream:
    """Read the dataset and build the replay's odometry and observation streams."""
    data = mrclam.load_dataset(options.dataset)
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
    stamps = np.unique(np.concatenate([[t_begin], grid, m_t]))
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


# ------------------------------------------------------------------ message fields
def _covariance36(block: np.ndarray) -> list[float]:
    out = np.zeros(36)
    out[conv.FLAT_2D] = np.asarray(block, dtype=float).ravel()
    return out.tolist()


def _observation_block(cov2: np.ndarray) -> np.ndarray:
    block = np.zeros((3, 3))
    block[:2, :2] = cov2
    block[2, 2] = OBSERVATION_YAW_VARIANCE
    return block


def _fill_header(msg: Any, frame: str, stamp: float) -> None:
    msg.header.frame_id = frame
    conv.seconds_to_stamp(stamp, msg.header.stamp)


def fill_message(stream: ReplayStream, kind: str, index: int, msg: Any) -> Any:
    """Fill a PoseWithCovarianceStamped ('odometry') or Odometry ('observation') in place."""
    o = stream.options
    if kind == "odometry":
        _fill_header(msg, o.odom_frame, float(stream.stamps[index]))
        x, y, th = stream.poses[index]
        conv.fill_pose(SE2(float(x), float(y), float(th)), msg.pose.pose)
        msg.pose.covariance = _covariance36(stream.parent_covs[index])
    elif kind == "observation":
        _fill_header(msg, o.base_frame, float(stream.obs_stamp[index]))
        msg.child_frame_id = stream.obs_name[index]
        px, py = stream.obs_point[index]
        conv.fill_pose(SE2(float(px), float(py), 0.0), msg.pose.pose)
        msg.pose.covariance = _covariance36(_observation_block(stream.obs_cov[index]))
    else:
        raise ValueError(f"unknown message kind {kind!r}")
    return msg


def _observation_done(diagnostics: list, sent: int) -> bool:
    """Whether the node has processed the ``sent``-th observation (online lock step): its
    /diagnostics count of received observations has reached ``sent`` (a callback counts and
    processes in one go; accepted or refused alike)."""
    if not diagnostics:
        return False
    return int(diagnostics[-1].get("observations_received", "-1")) >= sent


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _stand_in() -> SimpleNamespace:
    """A plain object with the fields of PoseWithCovarianceStamped / Odometry (no rclpy)."""

    def vec():
        return SimpleNamespace(x=0.0, y=0.0, z=0.0)

    return SimpleNamespace(
        header=SimpleNamespace(frame_id="", stamp=SimpleNamespace(sec=0, nanosec=0)),
        child_frame_id="",
        pose=SimpleNamespace(
            pose=SimpleNamespace(
                position=vec(), orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)
            ),
            covariance=[0.0] * 36,
        ),
    )


# ------------------------------------------------------------------ results
@dataclass
class ReplayResult:
    """Estimates at the end and along the way, and the counts of the run."""

    stream: ReplayStream
    mode: str
    beacons: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (mean (2,), parent cov) in odom
    history: list[tuple[float, dict[str, tuple[np.ndarray, np.ndarray]]]]
    trajectory: np.ndarray  # (n, 4): stamp, x, y, theta of the estimated base in odom
    rejected: dict[str, int]
    accepted: dict[str, int]
    run_time: float
    warnings: dict[str, int] = field(default_factory=dict)  # the estimator's (e.g. recovery)


def _beacon_from_transform(ut) -> tuple[np.ndarray, np.ndarray]:
    cov36 = np.asarray(conv.transform_to_covariance(ut))
    cov = cov36[[0, 1, 6, 7]].reshape(2, 2)
    return np.array([float(ut.mean.x), float(ut.mean.y)]), cov


def _estimator_config(options: ReplayOptions) -> EstimatorConfig:
    config = EstimatorConfig(
        dim=2,
        base_frame=options.base_frame,
        odom_frame=options.odom_frame,
        output_frame=options.odom_frame,
        gate_probability=options.gate_probability,
    )
    if options.store_window is not None:
        config = dataclasses.replace(config, window=int(options.store_window))
    # unconditionally: None = to convergence, whatever EstimatorConfig's default (the node
    # gets 0 for it, node_parameters)
    k = options.store_resolve_iterations
    config = dataclasses.replace(config, window_resolve_iterations=None if k is None else int(k))
    return config


def node_parameters(options: ReplayOptions) -> dict[str, Any]:
    """The ``estimator`` node's parameters for the online mode: the settings of
    :func:`_estimator_config` under the node's names, plus the replay's publishing needs."""
    params: dict[str, Any] = {
        "base_frame": options.base_frame,
        "odom_frame": options.odom_frame,
        "output_frame": options.odom_frame,
        "gate_probability": options.gate_probability,
        "publish_rate": 50.0,
        "relations": [f"{options.odom_frame}:{options.base_frame}"],
        "diagnostics_period": 0.05,
    }
    if options.store_window is not None:
        params["store_window"] = int(options.store_window)
    # the node's 0 means "to convergence" (None in EstimatorConfig)
    params["window_resolve_iterations"] = int(options.store_resolve_iterations or 0)
    return params


def _progress(done: int, total: int, started: float, last: list[float], label: str) -> None:
    now = time.monotonic()
    if now - last[0] < 2.0 and done < total:
        return
    last[0] = now
    print(
        f"[replay {label}] {done}/{total} messages ({100.0 * done / max(total, 1):.0f} %), "
        f"{now - started:.1f} s",
        file=sys.stderr,
        flush=True,
    )


def run_offline(stream: ReplayStream, progress: bool = True) -> ReplayResult:
    """Feed the stream to the pure Estimator through the node's conversion functions."""
    o = stream.options
    est = Estimator(_estimator_config(o))
    history: list = []
    trajectory: list = []
    rejected: dict[str, int] = dict(stream.rejected)
    total = stream.stamps.size + stream.obs_stamp.size
    started = time.monotonic()
    last = [started]
    next_checkpoint = stream.t0 + o.checkpoint_period
    for done, (kind, stamp, index) in enumerate(stream.messages(), start=1):
        msg = fill_message(stream, kind, index, _stand_in())
        if kind == "odometry":
            if stamp >= next_checkpoint:
                history.append((stamp, _snapshot(est, o)))
                next_checkpoint += o.checkpoint_period
            rel = conv.pose_stamped_to_relation(msg, o.base_frame, 2)
            est.odometry(rel.transform, rel.stamp)
            trajectory.append(_robot_pose(est, o, rel.stamp))
        else:
            rel = conv.odometry_to_relation(msg, 2)
            est.observe(rel.parent, rel.child, rel.transform, rel.stamp)
        if progress:
            _progress(done, total, started, last, "offline")
    final = _snapshot(est, o)
    history.append((float(stream.stamps[-1]), final))
    for reason, count in est.rejected.items():
        rejected[reason] = rejected.get(reason, 0) + int(count)
    traj = np.array([p for p in trajectory if p is not None]) if trajectory else np.zeros((0, 4))
    return ReplayResult(
        stream,
        "offline",
        final,
        history,
        traj.reshape(-1, 4),
        rejected,
        dict(est.accepted),
        time.monotonic() - started,
        {k: int(v) for k, v in est.warnings.items() if v},
    )


def _snapshot(est: Estimator, o: ReplayOptions) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name in est.beacons:
        try:
            out[name] = _beacon_from_transform(est.relation(o.odom_frame, name))
        except ValueError:
            continue
    return out


def _robot_pose(est: Estimator, o: ReplayOptions, stamp: float):
    try:
        ut = est.relation(o.odom_frame, o.base_frame)
    except ValueError:
        return None
    return (stamp, float(ut.mean.x), float(ut.mean.y), float(ut.mean.theta))


# ------------------------------------------------------------------ online
def run_online(
    stream: ReplayStream,
    rate: float = 20.0,
    estimator_params: dict[str, Any] | None = None,
    start_estimator: bool = True,
    echo_timeout: float = 0.5,
    progress: bool = True,
    domain_id: int | None = None,
    final_wait: float = 5.0,
    resend_attempts: int = 5,
) -> ReplayResult:
    """Publish the stream into an ``estimator`` node and collect its ``beacons``.

    With ``start_estimator`` the installed ``estimator`` executable is started as a
    subprocess in the same ROS domain (``domain_id``, default $ROS_DOMAIN_ID; discovery
    LOCALHOST) with ``output_frame`` = odom, and stopped at the end.
    """
    import os
    import subprocess
    import tempfile

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not rate > 0.0:
        raise ValueError(f"rate must be > 0, got {rate}")
    o = stream.options
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    # this process joins the graph too: never beyond this machine (docs/conventions.md)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    proc = None
    params_file = None
    if start_estimator:
        params = node_parameters(o)
        params.update(estimator_params or {})
        fd, params_name = tempfile.mkstemp(suffix=".yaml", prefix="orasis-replay-")
        with open(fd, "w") as handle:
            handle.write("estimator:\n  ros__parameters:\n")
            for key, value in params.items():
                handle.write(f"    {key}: {json.dumps(value)}\n")
        params_file = Path(params_name)
        proc = subprocess.Popen(
            [
                find_executable("estimator"),
                "--ros-args",
                "--params-file",
                str(params_file),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("orasis_replay", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
    )
    pub_odom = node.create_publisher(PoseWithCovarianceStamped, "odometry", reliable)
    pub_obs = node.create_publisher(Odometry, "observations", reliable)
    received: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    latest_ns: dict[str, int] = {}

    def on_beacon(msg: Odometry) -> None:
        try:
            rel = conv.odometry_to_relation(msg, 2)
        except conv.InvalidMessage:
            return
        ns = _stamp_ns(msg.header.stamp)
        mean, cov = _beacon_from_transform(rel.transform)
        if ns >= latest_ns.get(rel.child, -1):
            received[rel.child] = (rel.stamp, mean, cov)
            latest_ns[rel.child] = ns

    anchored_flag: list[bool] = []
    relation_ns = [-1]

    def on_relation(msg: Odometry) -> None:
        if msg.header.frame_id == o.odom_frame and msg.child_frame_id == o.base_frame:
            anchored_flag.append(True)
            relation_ns[0] = max(relation_ns[0], _stamp_ns(msg.header.stamp))

    node.create_subscription(Odometry, "beacons", on_beacon, reliable)
    node.create_subscription(Odometry, "relations", on_relation, reliable)
    diagnostics: list[dict[str, str]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "rejected_total" in values:
                diagnostics.append(values)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)
    started = time.monotonic()
    history: list = []
    unconfirmed = 0
    unconfirmed_obs = 0
    obs_sent = 0
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and (
            pub_odom.get_subscription_count() == 0 or pub_obs.get_subscription_count() == 0
        ):
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"estimator exited early: {proc.stderr.read()[-2000:]}")
            executor.spin_once(timeout_sec=0.05)
        if pub_odom.get_subscription_count() == 0:
            raise RuntimeError("no estimator subscribed to odometry within 30 s")
        # handshake: the first odometry message anchors odom, so it must not be lost to a
        # subscription still matching. Resend it (a repeated stamp is refused as out of order)
        # until the node publishes the relation odom -> base it creates.
        first = fill_message(stream, "odometry", 0, PoseWithCovarianceStamped())
        deadline = time.monotonic() + 30.0
        next_send = 0.0
        while not anchored_flag and time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                pub_odom.publish(first)
                next_send = time.monotonic() + 0.2
            executor.spin_once(timeout_sec=0.02)
        if not anchored_flag:
            raise RuntimeError("the estimator did not anchor odom on the first odometry in 30 s")
        total = stream.stamps.size + stream.obs_stamp.size
        last = [started]
        data_start = stream.t0
        wall_start = time.monotonic()
        next_checkpoint = stream.t0 + o.checkpoint_period
        for done, (kind, stamp, index) in enumerate(stream.messages(), start=1):
            if done == 1:
                continue  # the first odometry message went out in the handshake
            target = wall_start + (stamp - data_start) / rate
            while time.monotonic() < target:
                executor.spin_once(timeout_sec=max(0.0, min(0.01, target - time.monotonic())))
            if kind == "odometry":
                if stamp >= next_checkpoint:
                    history.append((stamp, {k: (v[1], v[2]) for k, v in received.items()}))
                    next_checkpoint += o.checkpoint_period
                msg = fill_message(stream, kind, index, PoseWithCovarianceStamped())
                stamp_ns = _stamp_ns(msg.header.stamp)
                for _attempt in range(resend_attempts):
                    pub_odom.publish(msg)
                    # lock step: the node's relation odom -> base reaches this stamp
                    wait_until = time.monotonic() + echo_timeout
                    while relation_ns[0] < stamp_ns and time.monotonic() < wait_until:
                        executor.spin_once(timeout_sec=0.002)
                    if relation_ns[0] >= stamp_ns:
                        break
                else:
                    unconfirmed += 1
            else:
                msg = fill_message(stream, kind, index, Odometry())
                pub_obs.publish(msg)
                obs_sent += 1

                wait_until = time.monotonic() + max(echo_timeout, 10.0)
                while not _observation_done(diagnostics, obs_sent) and (
                    time.monotonic() < wait_until
                ):
                    executor.spin_once(timeout_sec=0.002)
                if not _observation_done(diagnostics, obs_sent):
                    unconfirmed_obs += 1
            if progress:
                _progress(done, total, started, last, f"online x{rate:g}")
        # the final state: the node publishes every beacon at publish_rate, stamped with its
        # newest input (the last odometry); wait for that round for every beacon seen
        final_ns = _stamp_ns(
            fill_message(stream, "odometry", stream.stamps.size - 1, _stand_in()).header.stamp
        )
        wait_until = time.monotonic() + final_wait
        while time.monotonic() < wait_until and not (
            received and all(ns >= final_ns for ns in latest_ns.values())
        ):
            executor.spin_once(timeout_sec=0.02)
        # the node's counters after everything was processed: the next /diagnostics report
        seen_reports = len(diagnostics)
        wait_until = time.monotonic() + final_wait
        while len(diagnostics) < seen_reports + 2 and time.monotonic() < wait_until:
            executor.spin_once(timeout_sec=0.02)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        if proc is not None:
            proc.send_signal(2)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if params_file is not None:
            params_file.unlink(missing_ok=True)
    final = {k: (v[1], v[2]) for k, v in received.items()}
    history.append((float(stream.stamps[-1]), final))
    rejected = dict(stream.rejected)
    accepted: dict[str, int] = {}
    warnings: dict[str, int] = {}
    if diagnostics:
        # the node's refusals, as the offline Estimator counts them; "out_of_order" can only
        # come from this protocol's resent odometry (the stream's stamps strictly increase)
        for key, value in diagnostics[-1].items():
            if key.startswith("rejected.") and int(value):
                reason = key[len("rejected.") :]
                if reason == "out_of_order":
                    reason = "online_resent_odometry"
                rejected[reason] = rejected.get(reason, 0) + int(value)
            elif key.startswith("accepted.") and int(value):
                accepted[key[len("accepted.") :]] = int(value)
            elif key.startswith("warnings.") and int(value):
                warnings[key[len("warnings.") :]] = int(value)
    else:
        rejected["online_no_diagnostics"] = 1
    if unconfirmed:
        rejected["online_unconfirmed_odometry"] = unconfirmed
    if unconfirmed_obs:
        rejected["online_unconfirmed_observation"] = unconfirmed_obs
    return ReplayResult(
        stream,
        f"online x{rate:g}",
        final,
        history,
        np.zeros((0, 4)),
        rejected,
        accepted,
        time.monotonic() - started,
        warnings,
    )


# ------------------------------------------------------------------ evaluation


def evaluate(result: ReplayResult, batch: BatchReference | None = None) -> dict[str, Any]:
    """The summary: landmark, inter-landmark, NEES and dead-reckoning figures, the placement
    floor (:func:`placement_floor`) and the band of the mean NEES under the landmarks' shared
    errors (from the joint covariance of ``batch``, the :func:`batch_reference` of the same
    stream, solved here when not given)."""
    s = result.stream
    errors = ev.beacon_errors(result.beacons, s.truth, s.anchor_pose)
    nees = np.array([e.nees for e in errors])
    world = {e.name: e.estimate for e in errors}
    inter = ev.interlandmark_errors(world, s.truth)
    summary: dict[str, Any] = {
        "dataset": str(s.options.dataset),
        "robot": s.options.robot,
        "mode": result.mode,
        "span_s": float(s.stamps[-1] - s.stamps[0]),
        "landmarks_seen": len(errors),
        "landmark_rmse_m": ev.rmse([e.distance for e in errors]),
        "landmark_max_error_m": max((e.distance for e in errors), default=math.nan),
        "interlandmark_rmse_m": ev.rmse(inter),
        "interlandmark_pairs": int(inter.size),
    }
    if len(errors) >= 2:
        # diagnostic only: the map's shape after the least-squares rigid fit to the truth
        est_xy = np.array([e.estimate for e in errors])
        true_xy = np.array([e.truth for e in errors])
        fit = ev.best_fit_alignment(est_xy, true_xy)
        moved = ev.align_points(fit, est_xy)
        summary["landmark_rmse_best_fit_m"] = ev.position_rmse(moved, true_xy)
        summary["best_fit_rotation_rad"] = float(fit[2])
    summary.update(ev.nees_summary(nees, dof=2))
    if errors and s.obs_stamp.size:
        if batch is None:
            batch = batch_reference(s)
        band = ev.mean_nees_band_shared(_joint_world(s, batch, [e.name for e in errors]), seed=0)
        summary["nees_band_shared"] = list(band)
        summary["nees_consistent_shared"] = bool(band[0] <= summary["mean_nees"] <= band[1])
        summary["nees_verdict"] = ev.nees_verdict(summary["mean_nees"], band)
        summary.update(placement_floor(s, [e.name for e in errors], result.beacons))
    summary["dead_reckoning_rmse_m"] = _trajectory_rmse(s, s.track_t, s.track_pose)
    if result.trajectory.size:
        summary["estimator_trajectory_rmse_m"] = _trajectory_rmse(
            s, result.trajectory[:, 0], result.trajectory[:, 1:]
        )
    summary["rejected"] = {k: int(v) for k, v in sorted(result.rejected.items())}
    summary["accepted"] = {k: int(v) for k, v in sorted(result.accepted.items())}
    summary["warnings"] = {k: int(v) for k, v in sorted(result.warnings.items())}
    summary["counts"] = dict(s.raw_counts)
    summary["run_time_s"] = result.run_time
    summary["landmarks"] = [
        {
            "name": e.name,
            "error_m": e.distance,
            "bound_3sigma_m": e.bound_3sigma,
            "nees": e.nees,
            "estimate": e.estimate.tolist(),
            "truth": e.truth.tolist(),
        }
        for e in errors
    ]
    o = s.options
    summary["model"] = {
        "command_delay_s": o.command_delay,
        "odom_period_s": o.odom_period,
        "motion_noise": dataclasses.asdict(o.motion_noise),
        "sensor_noise": dataclasses.asdict(o.sensor_noise),
        "gate_probability": o.gate_probability,
        "observation_interval_s": o.observation_interval,
        "range_calibration": dataclasses.asdict(o.range_calibration),
        "correlation_time_s": o.correlation_time,
        "bearing_correlation_time_s": o.bearing_correlation_time,
        "observation_inflation": list(s.inflation),
        "store_window": _estimator_config(o).window,
        "store_resolve_iterations": _estimator_config(o).window_resolve_iterations,
    }
    return summary


def batch_reference(
    stream: ReplayStream, iterations: int = 30, gate_rounds: int = 50
) -> BatchReference:
    """Full-batch optimum of the replay's own inputs (:func:`evaluation.batch_reference.
    batch_reference` of the stream, with the replay's gate and anchor variance)."""
    return batch.batch_reference(
        batch.BatchInputs.from_stream(stream, stream.options.gate_probability),
        iterations=iterations,
        gate_rounds=gate_rounds,
        anchor_variance=ANCHOR_VARIANCE,
    )


def _joint_world(stream: ReplayStream, batch: BatchReference, order: list[str]) -> np.ndarray:
    """The batch's joint landmark covariance, rotated into the world frame (the anchor's
    rotation per block) and restricted to the landmarks ``order`` (in that order)."""
    _, names, joint, _ = batch
    order = [n for n in order if n in names]
    c, s_ = math.cos(stream.anchor_pose[2]), math.sin(stream.anchor_pose[2])
    big = np.kron(np.eye(len(names)), np.array([[c, -s_], [s_, c]]))
    idx = [names.index(n) for n in order]
    sel = np.concatenate([[2 * k, 2 * k + 1] for k in idx]) if idx else np.zeros(0, int)
    return (big @ joint @ big.T)[np.ix_(sel, sel)]


def batch_summary(
    stream: ReplayStream,
    result: ReplayResult | None = None,
    batch: BatchReference | None = None,
) -> dict[str, Any]:
    """The batch reference's landmark metrics, beside the estimator's (``--batch-reference``).

    ``batch`` is :func:`batch_reference` of ``stream`` (solved here when not given). With the
    estimator's ``result`` it also reports how far the estimator is from the batch (no ground
    truth involved): the RMS distance of the landmark estimates in the odometry frame and the
    mean ratio of their covariance traces (estimator / batch).
    """
    if batch is None:
        batch = batch_reference(stream)
    beacons, names, _, gated = batch
    errors = ev.beacon_errors(beacons, stream.truth, stream.anchor_pose)
    world = {e.name: e.estimate for e in errors}
    out = {
        "landmark_rmse_m": ev.rmse([e.distance for e in errors]),
        "interlandmark_rmse_m": ev.rmse(ev.interlandmark_errors(world, stream.truth)),
        "mean_nees": float(np.mean([e.nees for e in errors])) if errors else math.nan,
        "gated": gated,
    }
    if errors:
        joint_world = _joint_world(stream, batch, [e.name for e in errors])
        out["mean_nees_band_shared"] = list(ev.mean_nees_band_shared(joint_world, seed=0))
        out["nees_band"] = list(ev.nees_summary(np.array([e.nees for e in errors]))["nees_band"])
    common = [n for n in names if result is not None and n in result.beacons]
    if common:
        diff = [result.beacons[n][0] - beacons[n][0] for n in common]
        out["estimator_minus_batch_rms_m"] = ev.rmse(np.linalg.norm(diff, axis=1))
        out["covariance_trace_ratio"] = float(
            np.mean([np.trace(result.beacons[n][1]) / np.trace(beacons[n][1]) for n in common])
        )
    return out


def _groundtruth_in_odom(s: ReplayStream, t: float) -> np.ndarray:
    """The robot's true pose (x, y, theta) at ``t`` in the odometry frame (interpolated, the
    heading unwrapped; clamped to the ground truth of the span)."""
    from orasis_uncertainty.geometry import se2 as g

    gt = s.groundtruth
    if gt.shape[0] == 0:
        raise ValueError("no ground truth inside the replayed span")
    x, y, heading = mrclam.interpolate_groundtruth(gt, t)
    world = np.array([x, y, g.wrap_angle(float(heading))], dtype=float)
    return g.compose(g.inverse(np.asarray(s.anchor_pose, dtype=float)), world)


def placement_floor(
    s: ReplayStream,
    names: list[str] | None = None,
    estimates: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """The landmark RMSE that the dead-reckoning error at the first kept reading alone causes.

    The odometry frame is the robot's pose at the first stamp; the only factor between that
    pose and the rest of the problem is the odometry up to the first kept landmark reading
    (every later factor links poses and landmarks that the first reading already ties
    together, and is unchanged by moving all of them rigidly). Whatever an estimator does with
    the readings, its map is therefore placed in the odometry frame by the dead-reckoned pose
    at that reading: a map exact relative to the robot there would still carry the errors
    ``evaluation.placement_errors(DR pose, true pose, landmarks)``. Their RMS over the
    landmarks ``names`` (default: every landmark read) is ``placement_floor_m``: the error the
    model's own optimum (``--batch-reference``) has when its map is exact relative to the
    robot at that reading. A diagnostic against the truth, like the landmark RMSE itself; the
    z-score compares the dead-reckoned heading error with the motion model's sigma there.
    With the landmark ``estimates`` (odometry frame, as ``ReplayResult.beacons``) it also gives
    ``placement.landmark_rmse_placement_removed_m``: their RMSE after undoing that rigid
    placement (E^-1 applied, E = DR pose . true pose^-1 at the first reading), i.e. the error
    of the map relative to the robot's true pose at its first reading.
    """
    if s.obs_stamp.size == 0:
        return {}
    k = int(s.obs_after[0])
    t1 = float(s.obs_stamp[0])
    dr = np.asarray(s.poses[k], dtype=float)
    true = _groundtruth_in_odom(s, t1)
    if names is None:
        names = sorted(set(s.obs_name))
    names = [n for n in names if n in s.truth]
    from orasis_uncertainty.geometry import se2 as g

    inv_anchor = g.inverse(np.asarray(s.anchor_pose, dtype=float))
    lm = np.array([g.compose(inv_anchor, np.array([*s.truth[n], 0.0]))[:2] for n in names]).reshape(
        -1, 2
    )
    errors = ev.placement_errors(dr, true, lm)
    removed = math.nan
    if estimates is not None:
        # E^-1 = true . DR^-1: placing the estimated map from the true pose instead of DR
        est = np.array([np.asarray(estimates[n][0], dtype=float)[:2] for n in names]).reshape(-1, 2)
        moved = est + ev.placement_errors(true, dr, est)
        removed = ev.rmse(np.linalg.norm(moved - lm, axis=1))
    cov = s.parent_covs[k]
    heading_error = float(g.wrap_angle(dr[2] - true[2]))
    heading_sigma = math.sqrt(max(float(cov[2, 2]), 0.0))
    return {
        "placement_floor_m": ev.rmse(np.linalg.norm(errors, axis=1)),
        "placement": {
            "first_reading_s": t1 - s.t0,
            "first_reading_landmark": s.obs_name[0],
            "dead_reckoning_heading_error_rad": heading_error,
            "dead_reckoning_heading_sigma_rad": heading_sigma,
            "dead_reckoning_heading_z": heading_error / heading_sigma
            if heading_sigma > 0
            else math.nan,
            "dead_reckoning_position_error_m": float(np.hypot(*(dr[:2] - true[:2]))),
            "dead_reckoning_position_sigma_m": math.sqrt(max(float(cov[0, 0] + cov[1, 1]), 0.0)),
            "landmarks": len(names),
            "landmark_rmse_placement_removed_m": removed,
        },
    }


def _trajectory_rmse(s: ReplayStream, t: np.ndarray, pose: np.ndarray) -> float:
    """Position RMSE of an odom-frame trajectory against ground truth, on the GT stamps."""
    gt = s.groundtruth
    if gt.shape[0] == 0 or t.size == 0:
        return math.nan
    gt = gt[(gt[:, 0] >= t[0]) & (gt[:, 0] <= t[-1])]
    if gt.shape[0] == 0:
        return math.nan
    x = np.interp(gt[:, 0], t, pose[:, 0])
    y = np.interp(gt[:, 0], t, pose[:, 1])
    world = ev.align_points(s.anchor_pose, np.stack([x, y], axis=1))
    return ev.position_rmse(world, gt[:, 1:3])


def format_summary(summary: dict[str, Any]) -> str:
    """A human-readable table of the summary."""
    lines = [
        f"MRCLAM replay: robot {summary['robot']} ({summary['mode']}), "
        f"{summary['span_s']:.0f} s of data, {summary['run_time_s']:.1f} s",
        f"{'landmark':<14}{'error [m]':>10}{'3-sigma [m]':>13}{'NEES':>9}",
    ]
    for row in summary["landmarks"]:
        lines.append(
            f"{row['name']:<14}{row['error_m']:>10.3f}{row['bound_3sigma_m']:>13.3f}"
            f"{row['nees']:>9.2f}"
        )
    band = summary["nees_band"]
    lines += [
        f"landmarks seen        {summary['landmarks_seen']}",
        f"landmark RMSE         {summary['landmark_rmse_m']:.3f} m",
        f"inter-landmark RMSE   {summary['interlandmark_rmse_m']:.3f} m "
        f"({summary['interlandmark_pairs']} pairs)",
        f"after best rigid fit  {summary.get('landmark_rmse_best_fit_m', math.nan):.3f} m "
        f"(diagnostic; rotation {summary.get('best_fit_rotation_rad', math.nan):+.3f} rad)",
        f"mean NEES (2 dof)     {summary['mean_nees']:.2f} (2 on average when the covariances "
        "are right)",
    ]
    if "nees_band_shared" in summary:
        shared = summary["nees_band_shared"]
        verdict = summary.get("nees_verdict", "none")
        lines.append(
            f"verdict               {verdict} the 95 % band [{shared[0]:.2f}, {shared[1]:.2f}] "
            "of landmarks with a shared placement error (batch joint covariance)"
        )
        lines.append(f"                      {ev.VERDICT_MEANING.get(verdict, '')}")
    lines.append(
        f"                      (chi-square band if the landmarks were independent: "
        f"[{band[0]:.2f}, {band[1]:.2f}])"
    )
    if "placement_floor_m" in summary:
        p = summary["placement"]
        lines.append(
            f"placement floor       {summary['placement_floor_m']:.3f} m (the landmark RMSE that "
            "the dead-reckoned pose at the first kept reading alone causes: no estimator does "
            f"better; at {p['first_reading_s']:.1f} s: heading error "
            f"{p['dead_reckoning_heading_error_rad']:+.3f} rad, model sigma "
            f"{p['dead_reckoning_heading_sigma_rad']:.3f}, z {p['dead_reckoning_heading_z']:+.2f};"
            f" position error {p['dead_reckoning_position_error_m']:.3f} m)"
        )
        lines.append(
            f"placement removed     {p['landmark_rmse_placement_removed_m']:.3f} m (the map's "
            "RMSE placed from the true pose at the first kept reading: the quality of its shape)"
        )
    lines.append(f"dead reckoning RMSE   {summary['dead_reckoning_rmse_m']:.3f} m")
    if "estimator_trajectory_rmse_m" in summary:
        lines.append(f"estimator traj. RMSE  {summary['estimator_trajectory_rmse_m']:.3f} m")
    lines.append(
        "rejected              " + ", ".join(f"{k} {v}" for k, v in summary["rejected"].items())
    )
    if summary.get("warnings"):
        lines.append(
            "warnings              " + ", ".join(f"{k} {v}" for k, v in summary["warnings"].items())
        )
    if "batch_reference" in summary:
        b = summary["batch_reference"]
        band = b.get("mean_nees_band_shared", [math.nan, math.nan])
        lines.append(
            f"batch optimum         landmark RMSE {b['landmark_rmse_m']:.3f} m, inter-landmark "
            f"{b['interlandmark_rmse_m']:.3f} m, mean NEES {b['mean_nees']:.2f} (band with the "
            f"shared errors [{band[0]:.2f}, {band[1]:.2f}]), gated {b['gated']}"
        )
        if "estimator_minus_batch_rms_m" in b:
            lines.append(
                f"estimator vs batch    landmarks {b['estimator_minus_batch_rms_m']:.3f} m RMS "
                f"apart, covariance trace ratio {b['covariance_trace_ratio']:.2f}"
            )
    return "\n".join(lines)


def calibrate(
    dataset: Path,
    robots: list[int] | None = None,
    windows: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0),
    horizons: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0, 60.0),
    command_delay: float = mrclam.DEFAULT_COMMAND_DELAY,
) -> str:
    """Refit the motion noise on each window length (pooled over the robots) and report the
    mean / median NEES of dead-reckoned increments against the truth for each horizon."""
    from orasis_uncertainty.geometry import se2 as _se2

    data = mrclam.load_dataset(dataset)
    robots = robots or [int(s) for s in data.robot_subjects]
    runs = []
    lines = []
    for robot in robots:
        run = data.load_robot(robot)
        delay, _ = mrclam.estimate_command_delay(run)
        lines.append(f"robot {robot}: command delay estimate {delay:.1f} s")
        cmd = run.odometry.copy()
        cmd[:, 0] += command_delay
        gt = run.groundtruth
        cmd = cmd[(cmd[:, 0] >= gt[0, 0]) & (cmd[:, 0] <= gt[-1, 0])]
        runs.append((cmd, run.groundtruth_pose(cmd[:, 0])))
    lines += _calibrate_sensor(data, robots)
    keys = ("k_along", "k_lateral", "k_turn", "k_drift")
    for window in windows:
        fits = [
            mm.fit_motion_noise(mm.integrate_commands(c[:, 0], c[:, 1], c[:, 2]), g, window)
            for c, g in runs
        ]
        n = sum(f["windows"] for f in fits)
        pooled = {k: sum(f[k] * f["windows"] for f in fits) / n for k in keys}
        noise = mm.MotionNoise(**pooled)
        row = []
        for horizon in horizons:
            nees = []
            for c, g in runs:
                track = mm.integrate_commands(c[:, 0], c[:, 1], c[:, 2], noise)
                starts = np.arange(track.t[0], track.t[-1] - horizon, 0.5 * horizon)
                for a, b in zip(
                    track.index_at(starts), track.index_at(starts + horizon), strict=True
                ):
                    if b <= a:
                        continue
                    rel, cov = track.increment(int(a), int(b))
                    err = _se2.log(_se2.compose(_se2.inverse(rel), _se2.between(g[a], g[b])))
                    nees.append(float(err @ np.linalg.solve(cov, err)))
            row.append(f"{horizon:g}s {np.mean(nees):.2f}/{np.median(nees):.2f}")
        fitted = ", ".join(f"{k} {pooled[k]:.5f}" for k in keys)
        lines.append(f"fit on {window:g} s windows ({n}): {fitted}")
        lines.append("    mean/median NEES (3 dof) by horizon: " + "  ".join(row))
    return "\n".join(lines)


def _se2_wrap(angle: np.ndarray) -> np.ndarray:
    from orasis_uncertainty.geometry import se2 as _se2

    return _se2.wrap_angle(angle)


def _sensor_residuals(data: mrclam.MrclamDataset, robot: int) -> dict[str, np.ndarray]:
    """Landmark readings of one robot inside its ground truth, with the true range / bearing."""
    run = data.load_robot(robot)
    m = run.measurements
    gt = run.groundtruth
    sel = (m.t >= gt[0, 0]) & (m.t <= gt[-1, 0])
    pose = run.groundtruth_pose(m.t[sel])
    lm = np.array([data.landmarks[int(s)][:2] for s in m.subject[sel]]).reshape(-1, 2)
    d = lm - pose[:, :2]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return {
        "t": m.t[sel],
        "subject": m.subject[sel],
        "range": m.range[sel],
        "bearing": m.bearing[sel],
        "true_range": np.hypot(lx, ly),
        "bearing_error": _se2_wrap(m.bearing[sel] - np.arctan2(ly, lx)),
    }


def _lag_correlation(groups: list[tuple[np.ndarray, np.ndarray]], lag: float) -> float:
    """Correlation of z(t) and z(t + lag) over pairs of readings of one landmark by one robot
    (lag tolerance max(0.15 s, 15 %))."""
    a, b = [], []
    for t, z in groups:
        j = np.searchsorted(t, t + lag)
        i = np.flatnonzero(j < t.size)
        j = j[i]
        ok = np.abs(t[j] - t[i] - lag) < max(0.15, 0.15 * lag)
        a.append(z[i[ok]])
        b.append(z[j[ok]])
    a, b = np.concatenate(a), np.concatenate(b)
    return float(np.corrcoef(a, b)[0, 1]) if a.size > 2 else math.nan


def _calibrate_sensor(data: mrclam.MrclamDataset, robots: list[int]) -> list[str]:
    """Range calibration (pooled and leave-one-robot-out), residual sigmas, time correlation."""
    per = {r: _sensor_residuals(data, r) for r in robots}
    cat = {k: np.concatenate([per[r][k] for r in robots]) for k in per[robots[0]]}
    robot_of = np.concatenate([np.full(per[r]["t"].size, r) for r in robots])

    def robust(x: np.ndarray) -> float:
        return 1.4826 * float(np.median(np.abs(x - np.median(x))))

    cal, res = mm.fit_range_calibration(cat["range"], cat["bearing"], cat["true_range"])
    raw = cat["range"] - cat["true_range"]
    lines = [
        f"range calibration, pooled ({raw.size} readings): d {cal.offset:.4f} m, "
        f"c0 {cal.scale0:.4f}, c2 {cal.scale2:.4f}, c4 {cal.scale4:.4f}; "
        f"|error| > 0.5 m: {np.mean(np.abs(raw) > 0.5):.2%} raw, {np.mean(np.abs(res) > 0.5):.2%} "
        "corrected"
    ]
    if len(robots) > 1:
        for r in robots:
            out = robot_of != r
            loo, _ = mm.fit_range_calibration(
                cat["range"][out], cat["bearing"][out], cat["true_range"][out]
            )
            mine = robot_of == r
            res_r = cat["range"][mine] - (
                loo.offset + cat["true_range"][mine] * loo.scale(cat["bearing"][mine])
            )
            lines.append(
                f"    without robot {r}: d {loo.offset:.4f}, c0 {loo.scale0:.4f}, "
                f"c2 {loo.scale2:.4f}, c4 {loo.scale4:.4f}; robot {r} robust sigma "
                f"{robust(raw[mine]):.3f} -> {robust(res_r):.3f} m, median "
                f"{np.median(raw[mine]):+.3f} -> {np.median(res_r):+.3f} m"
            )
    bins = ((0.0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 5.0), (5.0, 9.0))
    row = []
    for lo, hi in bins:
        q = (cat["true_range"] >= lo) & (cat["true_range"] < hi)
        if np.count_nonzero(q) > 10:
            row.append(
                f"{np.median(cat['true_range'][q]):.1f} m "
                f"{robust(raw[q]):.3f}->{robust(res[q]):.3f}"
            )
    lines.append("    robust range sigma by range bin (raw -> corrected): " + ", ".join(row))
    # sigma_r = floor + slope r: weighted (by readings) fit of the bins, floor fixed
    centre, sd, weight = [], [], []
    for lo, hi in bins:
        q = (cat["true_range"] >= lo) & (cat["true_range"] < hi)
        if np.count_nonzero(q) > 10:
            centre.append(float(np.median(cat["true_range"][q])))
            sd.append(robust(res[q]))
            weight.append(float(np.count_nonzero(q)))
    centre, sd, weight = np.array(centre), np.array(sd), np.array(weight)
    floor = mm.RangeBearingNoise().range_sigma0
    slope = float(np.sum(weight * centre * (sd - floor)) / np.sum(weight * centre**2))
    lines.append(f"    range sigma fit {floor:g} m + {slope:.4f} r")
    lines.append(f"    robust bearing sigma {robust(cat['bearing_error']):.4f} rad")
    noise = mm.RangeBearingNoise()
    z_r = res / noise.range_sigma(cat["true_range"])
    z_b = cat["bearing_error"] / noise.bearing_sigma
    for name, z in (("range (corrected)", z_r), ("bearing", z_b)):
        groups = []
        for r in robots:
            for lm in np.unique(cat["subject"]):
                q = np.flatnonzero((robot_of == r) & (cat["subject"] == lm) & (np.abs(z) < 4.0))
                if q.size >= 3:
                    groups.append((cat["t"][q], z[q]))
        corr = [
            f"{lag:g}s {_lag_correlation(groups, lag):.2f}" for lag in (0.25, 1, 2, 4, 5, 8, 16, 32)
        ]
        lines.append(f"    time correlation of {name} errors: " + " ".join(corr))
        rho = _lag_correlation(groups, DEFAULT_OBSERVATION_INTERVAL)
        lines.append(
            f"    -> AR(1) correlation time with that rho at {DEFAULT_OBSERVATION_INTERVAL:g} s: "
            f"{-DEFAULT_OBSERVATION_INTERVAL / math.log(rho):.1f} s"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    bound_blas_threads()
    parser = argparse.ArgumentParser(
        prog="replay", description=description(__doc__), formatter_class=HelpFormatter
    )
    parser.add_argument(
        "dataset", type=Path, help="MRCLAM dataset folder (holding Robot<N>_*.dat, Barcodes.dat)"
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--robot", type=int, metavar="N", help="replay this robot (1-5)")
    which.add_argument(
        "--calibrate",
        type=int,
        nargs="*",
        metavar="ROBOT",
        help="instead of replaying: refit the sensor and motion models against the ground "
        "truth of these robots (none given: all) and print the checks",
    )
    parser.add_argument(
        "--offline",
        action="store_true",
        help="no ROS graph: feed the pure Estimator in-process (otherwise a fresh estimator "
        "node is started and fed over ROS topics)",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=20.0,
        help="online: at most this many times real time (the lock step may be slower)",
    )
    parser.add_argument(
        "--json", type=Path, help="write the summary as JSON to this file (default: none)"
    )
    parser.add_argument(
        "--figure", type=Path, help="write a PNG figure to this file (matplotlib; default: none)"
    )
    parser.add_argument(
        "--start", type=float, default=0.0, help="s after the first command to start at"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="s of data to replay (default: all)"
    )
    parser.add_argument(
        "--odom-period",
        type=float,
        default=0.1,
        help="s between odometry messages (besides one at every reading)",
    )
    parser.add_argument(
        "--command-delay",
        type=float,
        default=mrclam.DEFAULT_COMMAND_DELAY,
        help="s by which the robots execute a velocity command after its stamp",
    )
    parser.add_argument(
        "--gate-probability",
        type=float,
        default=0.997,
        help="probability mass of the estimator's chi-square gate on each reading",
    )
    parser.add_argument(
        "--observation-interval",
        type=float,
        default=DEFAULT_OBSERVATION_INTERVAL,
        help="s between used readings of one landmark (0: all, as independent)",
    )
    parser.add_argument(
        "--correlation-time",
        type=float,
        default=DEFAULT_CORRELATION_TIME,
        help="s, AR(1) correlation time of the range errors",
    )
    parser.add_argument(
        "--bearing-correlation-time",
        type=float,
        default=DEFAULT_BEARING_CORRELATION_TIME,
        help="s, AR(1) correlation time of the bearing errors",
    )
    parser.add_argument(
        "--range-calibration",
        type=str,
        default=None,
        help="d,c0,c2,c4 of r_meas = d + r (1 + c0 + c2 b^2 + c4 b^4) (default: the dataset-6 "
        "fit of motion_model.RangeCalibration; 'none' for raw ranges)",
    )
    parser.add_argument(
        "--store-window",
        type=int,
        default=DEFAULT_STORE_WINDOW,
        help="the store's sliding window in keyframes (the replay's own default; the "
        "estimator node has its own)",
    )
    parser.add_argument(
        "--store-resolve-iterations",
        type=int,
        default=DEFAULT_STORE_RESOLVE_ITERATIONS,
        help="Gauss-Newton steps per intermediate window re-solve (0: to convergence)",
    )
    parser.add_argument(
        "--batch-reference",
        action="store_true",
        help="also solve the same inputs as one full batch (diagnostic: the model's optimum)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    if args.calibrate is not None:
        try:
            print(calibrate(args.dataset, args.calibrate or None))
        except ValueError as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 2
        return 0
    try:
        options = ReplayOptions(
            dataset=args.dataset,
            robot=args.robot,
            start=args.start,
            duration=args.duration,
            odom_period=args.odom_period,
            command_delay=args.command_delay,
            gate_probability=args.gate_probability,
            observation_interval=args.observation_interval,
            correlation_time=args.correlation_time,
            bearing_correlation_time=args.bearing_correlation_time,
            range_calibration=_parse_calibration(args.range_calibration),
            store_window=args.store_window,
            store_resolve_iterations=None
            if args.store_resolve_iterations == 0
            else args.store_resolve_iterations,
        )
        stream = build_stream(options)
    except ValueError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    if args.offline:
        result = run_offline(stream, progress=not args.quiet)
    else:
        result = run_online(stream, rate=args.rate, progress=not args.quiet)
    batch = batch_reference(stream) if stream.obs_stamp.size else None
    summary = evaluate(result, batch)
    if args.batch_reference and batch is not None:
        summary["batch_reference"] = batch_summary(stream, result, batch)
    print(format_summary(summary))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    if args.figure:
        from orasis_uncertainty.evaluation import plotting

        try:
            plotting.replay_figure(result, summary, args.figure)
        except ImportError as exc:
            print(f"replay: no figure: {exc}", file=sys.stderr)
            return 1
        print(f"figure: {args.figure}")
    return 0


def _parse_calibration(text: str | None) -> mm.RangeCalibration:
    if text is None:
        return mm.RangeCalibration()
    if text.strip().lower() == "none":
        return mm.RangeCalibration.none()
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--range-calibration: not numbers: {text!r}") from None
    if len(values) != 4:
        raise ValueError(f"--range-calibration: need 4 values d,c0,c2,c4, got {len(values)}")
    return mm.RangeCalibration(*values)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value)}")


if __name__ == "__main__":
    sys.exit(main())
