"""The simulated world (no ROS): a differential-drive robot among beacons.

A seeded scene: ``num_beacons`` beacons at random positions in a square of side ``area``
(at least ``min_separation`` apart), a fraction ``full_pose_fraction`` of them with an
orientation that the sensor measures too. The robot drives a loop: forward speed ``speed``,
yaw rate ``speed / radius`` plus ``wiggle`` sin(2 pi t / ``wiggle_period``), starting at
(radius, 0) heading +y, so it circles the middle of the scene.

Noise (drawn, then reported honestly with the same model):

- motion: each step's true motion is the commanded arc times Exp(xi), xi ~ N(0, Q) with Q
  from :class:`~orasis_uncertainty.models.motion_model.MotionNoise` (``k_along`` ... ``k_drift``
  parameters, per unit of path); the odometry reports the commanded arcs integrated, with the
  first-order cumulative covariance of that model, which grows without bound;
- observations (``observation_rate``, beacons within ``max_range``): range-bearing with
  sigma_r = ``range_sigma0`` + ``range_sigma_slope`` r and ``bearing_sigma``, turned into a
  position in the base frame with covariance J diag(sigma_r^2, sigma_b^2) J^T evaluated at the
  *measured* range and bearing, as a real sensor reports it (an estimator that knows the noise
  law re-evaluates it at its prediction: ``models.reading_model``); full-pose beacons add the
  relative yaw with ``yaw_sigma``.

Stamps are simulated time: ``start_stamp`` + steps / ``rate``. The ``simulator`` node
(``orasis_uncertainty.ros.simulator_node``) publishes these steps as ROS messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.models import motion_model as mm
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["Observation", "SimConfig", "Simulation", "Step"]


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings (the node's parameters have these names and defaults)."""

    seed: int = 1
    num_beacons: int = 6
    area: float = 8.0  # m, side of the square holding the beacons
    min_separation: float = 1.0  # m
    full_pose_fraction: float = 0.0  # share of beacons with a measured orientation
    speed: float = 0.3  # m/s
    radius: float = 2.5  # m
    wiggle: float = 0.15  # rad/s
    wiggle_period: float = 20.0  # s
    rate: float = 20.0  # Hz, odometry
    observation_rate: float = 4.0  # Hz
    max_range: float = 5.0  # m
    k_along: float = 0.004  # m^2/m
    k_lateral: float = 0.001  # m^2/m
    k_turn: float = 0.005  # rad^2/rad
    k_drift: float = 0.002  # rad^2/m
    range_sigma0: float = 0.03  # m
    range_sigma_slope: float = 0.02  # m/m
    bearing_sigma: float = 0.01  # rad
    yaw_sigma: float = 0.05  # rad (full-pose beacons)
    duration: float = 0.0  # s of simulated time, 0 = forever
    time_scale: float = 1.0  # x real time
    start_stamp: float = 1000.0  # s
    wait_for_subscribers: int = 0  # start once this many subscribe to odometry
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    world_frame: str = "world"
    beacon_prefix: str = "beacon_"

    def validate(self) -> None:
        """Raise ValueError naming the first unusable setting."""
        positive = (
            "area",
            "speed",
            "radius",
            "wiggle_period",
            "rate",
            "observation_rate",
            "max_range",
            "range_sigma0",
            "bearing_sigma",
            "yaw_sigma",
            "time_scale",
            "start_stamp",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        for name in (
            "min_separation",
            "wiggle",
            "k_along",
            "k_lateral",
            "k_turn",
            "k_drift",
            "range_sigma_slope",
            "duration",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")
        if not 0.0 <= self.full_pose_fraction <= 1.0:
            raise ValueError(
                f"full_pose_fraction: must lie in [0, 1], got {self.full_pose_fraction}"
            )
        if not 1 <= self.num_beacons <= 1000:
            raise ValueError(f"num_beacons: must lie in [1, 1000], got {self.num_beacons}")
        if self.observation_rate > self.rate:
            raise ValueError("observation_rate: must not exceed rate")
        names = {self.odom_frame, self.base_frame, self.world_frame}
        if len(names) != 3 or "" in names:
            raise ValueError("odom_frame, base_frame and world_frame must be distinct, non-empty")
        if self.wait_for_subscribers < 0:
            raise ValueError("wait_for_subscribers: must be >= 0")
        if not self.beacon_prefix:
            raise ValueError("beacon_prefix: must not be empty")

    @property
    def motion_noise(self) -> mm.MotionNoise:
        return mm.MotionNoise(self.k_along, self.k_lateral, self.k_turn, self.k_drift)

    @property
    def sensor_noise(self) -> mm.RangeBearingNoise:
        return mm.RangeBearingNoise(self.range_sigma0, self.range_sigma_slope, self.bearing_sigma)


@dataclass(frozen=True)
class Observation:
    """One beacon observation D_base,beacon with its parent-frame covariance."""

    beacon: str
    mean: np.ndarray  # (3,) x, y in base; yaw (0 for position-only)
    parent_cov: np.ndarray  # (3, 3); yaw row/column unused for position-only
    full_pose: bool

    def transform(self) -> UncertainTransform:
        """The observation as a core transform (position-only: information form)."""
        mean = SE2(*(float(v) for v in self.mean))
        if self.full_pose:
            return UncertainTransform.from_parent_cov(mean, self.parent_cov)
        info = np.zeros((3, 3))
        info[:2, :2] = np.linalg.inv(self.parent_cov[:2, :2])
        return UncertainTransform.from_parent_information(mean, info)


@dataclass
class Step:
    """What one simulation step produces."""

    stamp: float
    odometry: np.ndarray  # (3,) base in odom (dead reckoning)
    odometry_parent_cov: np.ndarray  # (3, 3)
    truth: np.ndarray  # (3,) base in world
    observations: list[Observation] = field(default_factory=list)

    def odometry_transform(self) -> UncertainTransform:
        """The odometry as the message carries it: base in odom, parent-frame covariance."""
        return UncertainTransform.from_parent_cov(
            SE2(*(float(v) for v in self.odometry)), self.odometry_parent_cov
        )


def _exp(vx: float, vy: float, w: float) -> np.ndarray:
    """SE(2) Exp of one tangent vector (scalar math: the simulator's hot path)."""
    a, b, _, _ = se2.jacobian_coeffs_float(w)
    return np.array([a * vx - b * vy, b * vx + a * vy, w])


def _compose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    th = p[2] + q[2]
    th = math.atan2(math.sin(th), math.cos(th))
    return np.array([p[0] + c * q[0] - s * q[1], p[1] + s * q[0] + c * q[1], th])


class Simulation:
    """The pure simulation (no ROS): a deterministic function of the config and its seed."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.config.validate()
        c = self.config
        self.rng = np.random.default_rng(c.seed)
        self.beacon_names, self.beacon_poses, self.beacon_full = self._scene()
        self.world_odom = np.array([c.radius, 0.0, math.pi / 2.0])  # start pose = odom origin
        self.true_odom = np.zeros(3)  # true base pose in the odom frame
        self.odom = np.zeros(3)  # dead-reckoned base pose in odom
        self.left_cov = np.eye(3) * 1e-9  # first-order cumulative covariance (left perturbation)
        self.steps = 0
        self._obs_every = max(1, round(c.rate / c.observation_rate))

    def _scene(self):
        c = self.config
        poses: list[np.ndarray] = []
        attempts = 0
        while len(poses) < c.num_beacons:
            attempts += 1
            if attempts > 100_000:
                raise ValueError("num_beacons: cannot place that many beacons min_separation apart")
            p = self.rng.uniform(-0.5 * c.area, 0.5 * c.area, size=2)
            if all(np.hypot(*(p - q[:2])) >= c.min_separation for q in poses):
                poses.append(np.array([p[0], p[1], self.rng.uniform(-math.pi, math.pi)]))
        full = self.rng.random(c.num_beacons) < c.full_pose_fraction
        names = [f"{c.beacon_prefix}{i}" for i in range(c.num_beacons)]
        return names, np.array(poses), full

    @property
    def stamp(self) -> float:
        return self.config.start_stamp + self.steps / self.config.rate

    def truth_world(self) -> np.ndarray:
        return se2.compose(self.world_odom, self.true_odom)

    def beacons_in_odom(self) -> dict[str, np.ndarray]:
        """True beacon poses (x, y, yaw) in the odometry frame."""
        inv = se2.inverse(self.world_odom)
        return {
            n: se2.compose(inv, p)
            for n, p in zip(self.beacon_names, self.beacon_poses, strict=True)
        }

    def beacon_truth_in_odom(self) -> dict[str, SE2]:
        """True D_odom,beacon of every beacon (SE2; position-only beacons keep their yaw)."""
        return {n: SE2(*(float(v) for v in p)) for n, p in self.beacons_in_odom().items()}

    def commands(self, t: float) -> tuple[float, float]:
        c = self.config
        return c.speed, c.speed / c.radius + c.wiggle * math.sin(
            2.0 * math.pi * t / c.wiggle_period
        )

    def step(self) -> Step:
        """Advance by 1 / rate: move, integrate odometry, maybe observe."""
        c = self.config
        dt = 1.0 / c.rate
        v, w = self.commands(self.steps * dt)
        arc = _exp(v * dt, 0.0, w * dt)
        q = c.motion_noise.step_variances(np.array(v * dt), np.array(w * dt), np.array(dt))
        xi = self.rng.standard_normal(3) * np.sqrt(q)
        self.true_odom = _compose(self.true_odom, _compose(arc, _exp(*xi)))
        self.odom = _compose(self.odom, arc)
        ad = se2.adjoint(self.odom)
        self.left_cov = self.left_cov + (ad * q) @ ad.T
        self.steps += 1
        right = mm.right_cov_from_left(self.odom, self.left_cov)
        parent = mm.parent_cov(self.odom, right)
        out = Step(self.stamp, self.odom.copy(), 0.5 * (parent + parent.T), self.truth_world())
        if self.steps % self._obs_every == 0:
            out.observations = self.observe()
        return out

    def observe(self) -> list[Observation]:
        """Noisy observations of every beacon within max_range of the true pose."""
        c = self.config
        truth = self.truth_world()
        inv = se2.inverse(truth)
        out = []
        for name, pose, full in zip(
            self.beacon_names, self.beacon_poses, self.beacon_full, strict=True
        ):
            rel = se2.compose(inv, pose)
            r = math.hypot(rel[0], rel[1])
            if r > c.max_range or r < 1e-3:
                continue
            b = math.atan2(rel[1], rel[0])
            r_noisy = max(r + c.sensor_noise.range_sigma(r) * self.rng.standard_normal(), 1e-3)
            b_noisy = b + c.bearing_sigma * self.rng.standard_normal()
            point, cov2 = mm.range_bearing_to_point(
                np.array(r_noisy), np.array(b_noisy), c.sensor_noise
            )
            cov = np.zeros((3, 3))
            cov[:2, :2] = cov2
            yaw = 0.0
            if full:
                yaw = float(se2.wrap_angle(rel[2] + c.yaw_sigma * self.rng.standard_normal()))
                cov[2, 2] = c.yaw_sigma**2
            else:
                cov[2, 2] = 1.0e6  # not measured
            out.append(Observation(name, np.array([point[0], point[1], yaw]), cov, bool(full)))
        return out
