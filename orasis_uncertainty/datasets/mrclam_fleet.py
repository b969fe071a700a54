"""The cooperative MRCLAM replay's streams: several robots of one dataset, robot-robot readings
included, as the fleet estimator's measurements (``estimation.fleet``).

Each robot's odometry and landmark readings are those of the single-robot replay
(:func:`~orasis_uncertainty.datasets.mrclam_stream.build_stream`, the same options, models and
thinning), with an odometry message added at the stamp of every robot-robot reading that
involves the robot (as observer or as the robot read), so that both poses of such a reading
are odometry poses, not interpolations. A robot-robot reading (``mrclam.RobotRun.
robot_measurements``) is used when both robots are in the fleet and its stamp is inside both
robots' replayed spans; it is thinned like the landmark readings (at most one per observed
robot every ``observation_interval`` s: the camera's errors are correlated in time in the same
way), its range corrected by the same ``RangeCalibration``, and its covariance is the same
inflated ``RangeBearingNoise`` at the measured point (the estimator evaluates the same law at
its prediction). The barcode is taken at the observed robot's base origin.

Every robot's measurements are numbered ``(robot, 0, 1, ...)`` in stamp order (odometry
before readings at one stamp): the stable ids the fleet estimator de-duplicates by.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.datasets.mrclam_stream import (
    ANCHOR_VARIANCE,
    ReplayOptions,
    ReplayStream,
    build_stream,
    decimate,
    inflated_noise,
    reading_model,
)
from orasis_uncertainty.estimation.fleet import (
    FleetConfig,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.models import motion_model as mm

__all__ = ["FleetStream", "build_fleet_stream", "fleet_config"]

#: Reasons a robot-robot reading is not replayed (counted per observer).
ROBOT_NOT_IN_FLEET = "robot_not_in_fleet"
ROBOT_OUTSIDE_SPAN = "robot_reading_outside_span"
ROBOT_THINNED = "robot_readings_thinned"


@dataclass
class FleetStream:
    """Per robot its single-robot stream (with the extra odometry stamps), the robot-robot
    readings, and every measurement in stamp order."""

    options: ReplayOptions
    robots: tuple[int, ...]
    streams: dict[int, ReplayStream]
    rr_observer: np.ndarray  # (R,) int
    rr_observed: np.ndarray  # (R,) int
    rr_stamp: np.ndarray  # (R,) s
    rr_point: np.ndarray  # (R, 2) in the observer's base
    rr_cov: np.ndarray  # (R, 2, 2) at the measured point
    measurements: list[Measurement] = field(default_factory=list)
    robot_counts: dict[int, dict[str, int]] = field(default_factory=dict)

    @property
    def truth(self) -> dict[str, np.ndarray]:
        return self.streams[self.robots[0]].truth


def _span(run: mrclam.RobotRun, options: ReplayOptions) -> tuple[float, float]:
    """The replayed span [s] of a robot, as ``build_stream`` cuts it."""
    t_begin = float(run.odometry[0, 0]) + options.command_delay + options.start
    t_last = float(run.odometry[-1, 0]) + options.command_delay
    if t_begin >= t_last:
        raise ValueError(f"start {options.start} s is beyond the end of the commands")
    t_end = t_last if options.duration is None else min(t_last, t_begin + options.duration)
    return t_begin, t_end


def build_fleet_stream(options: ReplayOptions, robots: Sequence[int]) -> FleetStream:
    """Read the dataset and build every robot's stream and the robot-robot readings."""
    robots = tuple(int(r) for r in robots)
    if len(robots) < 1 or len(set(robots)) != len(robots):
        raise ValueError(f"robots: need distinct robot numbers, got {list(robots)}")
    data = mrclam.load_dataset(options.dataset)
    for r in robots:
        if r not in data.robot_subjects:
            raise ValueError(f"robot {r} is not a robot of this dataset {data.robot_subjects}")
    runs = {r: data.load_robot(r) for r in robots}
    spans = {r: _span(runs[r], options) for r in robots}
    noise = inflated_noise(options)
    rows: list[tuple[int, int, float, np.ndarray, np.ndarray]] = []
    counts: dict[int, dict[str, int]] = {}
    for r in robots:
        m = runs[r].robot_measurements
        assert m is not None
        in_fleet = np.isin(m.subject, robots)
        inside = np.zeros(len(m), dtype=bool)
        for k in np.flatnonzero(in_fleet):
            t = m.t[k]
            a, b = spans[r], spans[int(m.subject[k])]
            inside[k] = a[0] <= t <= a[1] and b[0] <= t <= b[1]
        idx = np.flatnonzero(inside)
        thinned = decimate(m.t[idx], m.subject[idx], options.observation_interval)
        use = idx[thinned]
        corrected = options.range_calibration.correct(m.range[use], m.bearing[use])
        points, covs = mm.range_bearing_to_point(corrected, m.bearing[use], noise)
        for j, k in enumerate(use):
            rows.append((r, int(m.subject[k]), float(m.t[k]), points[j], covs[j]))
        counts[r] = {
            "robot_readings": len(m),
            "robot_repeated": runs[r].robot_repeated,
            ROBOT_NOT_IN_FLEET: int(np.count_nonzero(~in_fleet)),
            ROBOT_OUTSIDE_SPAN: int(np.count_nonzero(in_fleet & ~inside)),
            ROBOT_THINNED: int(np.count_nonzero(~thinned)),
            "robot_readings_used": int(use.size),
        }
    rows.sort(key=lambda row: (row[2], row[0], row[1]))
    streams = {}
    for r in robots:
        extra = [row[2] for row in rows if r in (row[0], row[1])]
        s = build_stream(dataclasses.replace(options, robot=r), np.asarray(extra), data, runs[r])
        s.rejected.pop(mrclam.REJECT_OTHER_ROBOT, None)  # used here, not rejected
        streams[r] = s
    out = FleetStream(
        options=options,
        robots=robots,
        streams=streams,
        rr_observer=np.array([row[0] for row in rows], dtype=int),
        rr_observed=np.array([row[1] for row in rows], dtype=int),
        rr_stamp=np.array([row[2] for row in rows], dtype=float),
        rr_point=np.array([row[3] for row in rows], dtype=float).reshape(-1, 2),
        rr_cov=np.array([row[4] for row in rows], dtype=float).reshape(-1, 2, 2),
        robot_counts=counts,
    )
    out.measurements = _measurements(out)
    return out


def _measurements(fs: FleetStream) -> list[Measurement]:
    """Every robot's messages as fleet measurements, in stamp order, numbered per robot."""
    keyed: list[tuple[float, int, int, int, str, int]] = []
    for r, s in fs.streams.items():
        keyed += [(float(t), 0, r, k, "odometry", k) for k, t in enumerate(s.stamps)]
        keyed += [(float(t), 1, r, k, "landmark", k) for k, t in enumerate(s.obs_stamp)]
    for j in range(fs.rr_stamp.size):
        keyed.append((float(fs.rr_stamp[j]), 2, int(fs.rr_observer[j]), j, "robot", j))
    keyed.sort()
    seq = dict.fromkeys(fs.robots, 0)
    out: list[Measurement] = []
    for stamp, _order, r, _k, kind, i in keyed:
        s = fs.streams[r]
        n = seq[r]
        seq[r] += 1
        if kind == "odometry":
            out.append(Odometry(r, n, stamp, s.poses[i].copy(), s.parent_covs[i].copy()))
        elif kind == "landmark":
            out.append(
                LandmarkReading(r, n, stamp, s.obs_name[i], s.obs_point[i].copy(), s.obs_cov[i])
            )
        else:
            out.append(
                RobotReading(
                    r, n, stamp, int(fs.rr_observed[i]), fs.rr_point[i].copy(), fs.rr_cov[i]
                )
            )
    return out


def fleet_config(fs: FleetStream, **overrides: Any) -> FleetConfig:
    """The fleet estimator's configuration for the stream: each robot's odometry frame at its
    true pose at its first replayed stamp (as the single-robot replay aligns it), with the
    replay's anchor variance as placement covariance; the readings' model and the gate of the
    single-robot replay."""
    o = fs.options
    config = FleetConfig(
        robots=fs.robots,
        start_poses={r: np.asarray(fs.streams[r].anchor_pose, dtype=float) for r in fs.robots},
        start_cov=np.eye(3) * ANCHOR_VARIANCE,
        reading_model=reading_model(o),
        gate_probability=o.gate_probability,
    )
    return dataclasses.replace(config, **overrides) if overrides else config
