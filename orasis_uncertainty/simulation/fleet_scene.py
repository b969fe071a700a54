"""A small simulated fleet (no ROS): several robots on circles among landmarks, reading the
landmarks and each other (the fleet estimator's measurements, ``estimation.fleet``).

Seeded. Robot i drives a circle of radius ``radius`` around its own centre (the centres on a
ring of radius ``spread``, at the angles 2 pi (i - 1) / n), at ``speed``, starting on its
circle at the angle of its centre; its start pose is known up to ``start_sigma`` (the
true start is drawn from that Gaussian around the configured one). Noise, drawn and then
reported with the same model:

- motion: each odometry step's true motion is the commanded arc times Exp(w), w ~ N(0,
  diag(``step_sigma``^2)); the odometry reports the commanded arcs integrated, with the
  first-order cumulative covariance (right perturbation, reported in the parent convention);
- readings (every ``reading_period`` s, of each landmark within ``max_range``, or of the
  ``max_landmark_readings`` of them drawn at random; every ``robot_reading_period`` s, by default
  ``reading_period``, of each other robot's base within ``max_range``): the true position in
  the observer's base frame plus N(0, ``point_sigma``^2 I), reported with that covariance.

``FleetSceneConfig.at_scale()`` is the fleet scale goal's point: 10 robots, 200 landmarks,
odometry at 10 Hz, 5 landmark readings a second per robot (one of those in range every 0.2 s)
and robot readings once a second.

Every robot's measurements are numbered ``(robot, 0, 1, ...)`` in stamp order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orasis_uncertainty.estimation.fleet import (
    FleetConfig,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.geometry import se2 as g

__all__ = ["FleetScene", "FleetSceneConfig", "simulate_fleet"]


@dataclass(frozen=True)
class FleetSceneConfig:
    """The scene's settings (lengths in m, angles in rad, times in s)."""

    seed: int = 1
    robots: int = 3
    landmarks: int = 6
    area: float = 10.0  # side of the square holding the landmarks
    spread: float = 2.0  # radius of the ring of the robots' circle centres
    radius: float = 1.5
    speed: float = 0.3
    duration: float = 60.0
    rate: float = 10.0  # Hz, odometry
    reading_period: float = 1.0
    max_range: float = 4.0
    step_sigma: tuple[float, float, float] = (0.004, 0.002, 0.004)  # per odometry step
    point_sigma: float = 0.05
    start_sigma: tuple[float, float, float] = (0.01, 0.01, 0.005)
    #: read only so many of the landmarks in range at a reading stamp, drawn at random (None:
    #: all)
    max_landmark_readings: int | None = None
    #: period of the robot-robot readings [s] (None: ``reading_period``)
    robot_reading_period: float | None = None

    @classmethod
    def at_scale(cls, **overrides: Any) -> FleetSceneConfig:
        """The fleet scale goal's point: 10 robots among 200 landmarks on a 26 m square (robots on
        circles of 3.5 m around a ring of 8 m, at 0.5 m/s), odometry at 10 Hz, one landmark in
        range read every 0.2 s (5 readings/s), the robots in range read every second."""
        values: dict[str, Any] = {
            "robots": 10,
            "landmarks": 200,
            "area": 26.0,
            "spread": 8.0,
            "radius": 3.5,
            "speed": 0.5,
            "reading_period": 0.2,
            "max_landmark_readings": 1,
            "robot_reading_period": 1.0,
        }
        values.update(overrides)
        return cls(**values)


@dataclass
class FleetScene:
    """The simulated truth and measurements."""

    config: FleetSceneConfig
    landmarks: dict[str, np.ndarray]  # name -> true world (x, y)
    start_poses: dict[int, np.ndarray]  # configured (known) start poses
    true_start: dict[int, np.ndarray]
    truth: dict[int, tuple[np.ndarray, np.ndarray]]  # robot -> (stamps, true world poses)
    measurements: list[Measurement] = field(default_factory=list)

    def fleet_config(self, robots: tuple[int, ...] | None = None, **kwargs) -> FleetConfig:
        """The fleet estimator's configuration for (a subset of) the scene's robots."""
        robots = tuple(self.start_poses) if robots is None else tuple(robots)
        return FleetConfig(
            robots=robots,
            start_poses={r: self.start_poses[r] for r in robots},
            start_cov=np.diag(np.square(self.config.start_sigma)),
            **kwargs,
        )

    def measurements_of(self, robots: tuple[int, ...]) -> list[Measurement]:
        """The measurements of the robots ``robots`` only (robot-robot readings among them),
        renumbered per robot in the same order."""
        keep = set(robots)
        out: list[Measurement] = []
        seq = dict.fromkeys(robots, 0)
        for m in self.measurements:
            if m.robot not in keep or (isinstance(m, RobotReading) and m.observed not in keep):
                continue
            out.append(_renumbered(m, seq[m.robot]))
            seq[m.robot] += 1
        return out


def _renumbered(m: Measurement, seq: int) -> Measurement:
    import dataclasses

    return dataclasses.replace(m, seq=seq)


def simulate_fleet(config: FleetSceneConfig) -> FleetScene:
    """Draw one scene (see the module docstring)."""
    rng = np.random.default_rng(config.seed)
    c = config
    half = 0.5 * c.area
    landmarks = {f"landmark_{k}": rng.uniform(-half, half, size=2) for k in range(c.landmarks)}
    n_steps = round(c.duration * c.rate)
    dt = 1.0 / c.rate
    q = np.diag(np.square(c.step_sigma))
    u = np.array([c.speed * dt, 0.0, c.speed * dt / c.radius])
    ad_inv = g.adjoint(g.inverse(u))
    start_cov = np.diag(np.square(c.start_sigma))
    starts, true_start, truth = {}, {}, {}
    odo: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for i in range(1, c.robots + 1):
        phi = 2.0 * math.pi * (i - 1) / c.robots
        centre = c.spread * np.array([math.cos(phi), math.sin(phi)])
        # each robot starts on its circle at the angle of its centre, heading along it
        start = np.array(
            [
                centre[0] + c.radius * math.cos(phi),
                centre[1] + c.radius * math.sin(phi),
                g.wrap_angle(phi + 0.5 * math.pi),
            ]
        )
        starts[i] = start
        true_start[i] = g.compose(start, rng.multivariate_normal(np.zeros(3), start_cov))
        poses = np.zeros((n_steps + 1, 3))
        covs = np.zeros((n_steps + 1, 3, 3))
        true = np.zeros((n_steps + 1, 3))
        true[0] = true_start[i]
        covs[0] = np.eye(3) * 1e-12
        for k in range(n_steps):
            poses[k + 1] = g.compose(poses[k], u)
            covs[k + 1] = ad_inv @ covs[k] @ ad_inv.T + q
            w = rng.multivariate_normal(np.zeros(3), q)
            true[k + 1] = g.compose(g.compose(true[k], u), g.exp(w))
        stamps = np.arange(n_steps + 1) * dt
        odo[i] = (stamps, poses, covs)
        truth[i] = (stamps, true)
    rows = _measurement_rows(c, rng, odo, truth, landmarks)
    rows.sort(key=lambda row: (row[0], row[1], row[2]))
    seq = dict.fromkeys(odo, 0)
    measurements = []
    for _t, _kind, i, m in rows:
        measurements.append(_renumbered(m, seq[i]))
        seq[i] += 1
    return FleetScene(c, landmarks, starts, true_start, truth, measurements)


def _measurement_rows(
    c: FleetSceneConfig,
    rng: np.random.Generator,
    odo: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    truth: dict[int, tuple[np.ndarray, np.ndarray]],
    landmarks: dict[str, np.ndarray],
) -> list[tuple[float, int, int, Measurement]]:
    """(stamp, kind, robot, measurement) of every robot's odometry and readings, unsorted and
    not numbered yet (the readings' noise drawn from ``rng`` robot after robot)."""
    n_steps = round(c.duration * c.rate)
    rows: list[tuple[float, int, int, Measurement]] = []
    every = max(1, round(c.reading_period * c.rate))
    robot_period = c.reading_period if c.robot_reading_period is None else c.robot_reading_period
    every_robot = max(1, round(robot_period * c.rate))
    names = list(landmarks)
    points = np.array([landmarks[n] for n in names]).reshape(-1, 2)
    for i, (stamps, poses, covs) in odo.items():
        for k in range(n_steps + 1):
            ct, st = math.cos(poses[k, 2]), math.sin(poses[k, 2])
            b = np.array([[ct, st, 0.0], [-st, ct, 0.0], [0.0, 0.0, 1.0]])
            parent = b.T @ covs[k] @ b
            rows.append((stamps[k], 0, i, Odometry(i, 0, float(stamps[k]), poses[k], parent)))
            if k == 0:
                continue
            inv = g.inverse(truth[i][1][k])
            cov = np.eye(2) * c.point_sigma**2
            if k % every == 0:
                local = g.transform_points(inv, points)
                ranges = np.hypot(local[:, 0], local[:, 1])
                seen = np.flatnonzero(ranges <= c.max_range)
                if c.max_landmark_readings is not None and seen.size > c.max_landmark_readings:
                    seen = np.sort(rng.choice(seen, c.max_landmark_readings, replace=False))
                for n in seen:
                    z = local[n] + rng.normal(0.0, c.point_sigma, 2)
                    reading = LandmarkReading(i, 0, float(stamps[k]), names[n], z, cov)
                    rows.append((stamps[k], 1, i, reading))
            if k % every_robot:
                continue
            for j in odo:
                if j == i:
                    continue
                local_j = g.transform_points(inv, truth[j][1][k, :2])
                if np.hypot(*local_j) <= c.max_range:
                    z = local_j + rng.normal(0.0, c.point_sigma, 2)
                    rows.append((stamps[k], 2, i, RobotReading(i, 0, float(stamps[k]), j, z, cov)))
    return rows
