"""The simulated world in 3D (no ROS): a vehicle flying a wavy loop among beacons in space.

The 3D counterpart of :class:`~orasis_uncertainty.simulation.simulator.Simulation`, with the
same scene settings (:class:`~orasis_uncertainty.simulation.simulator.SimConfig`) plus
:class:`SpatialConfig`: beacons also spread over ``height`` in z; the vehicle's body twist is
forward speed ``speed``, yaw rate ``speed / radius`` plus the wiggle, and a pitch rate that
makes the pitch swing by +-``pitch_amplitude`` every ``pitch_period`` seconds (it climbs and
dives). Start pose (radius, 0, 0) heading +y.

Noise, drawn and then reported with the same model:

- motion: each step's true motion is the commanded Exp(twist dt) times Exp(xi), xi ~ N(0, Q)
  with Q diagonal in the body frame: k_along d (x), k_lateral d (y, z), k_turn |angle about
  the axis| + k_drift d (each rotation axis), plus q_time dt, d the path of the step. The
  odometry reports the commanded motion integrated, with the first-order cumulative
  covariance (right perturbation);
- readings: range, azimuth and elevation with sigma_r = range_sigma0 + range_sigma_slope r,
  ``bearing_sigma`` and ``elevation_sigma``, turned into a point in the base frame with the
  covariance at the *measured* reading (as a real sensor reports it); full-pose beacons add
  their relative orientation with ``yaw_sigma`` on every rotation axis (right perturbation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.models.reading_model import (
    RangeBearingModel,
    range_bearing_elevation_to_point,
)
from orasis_uncertainty.simulation.simulator import SimConfig
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["Observation3D", "Simulation3D", "SpatialConfig", "Step3D"]


@dataclass(frozen=True)
class SpatialConfig:
    """What 3D adds to :class:`SimConfig` (units in the comments)."""

    height: float = 2.0  # m, beacons' z spread (uniform in [-height / 2, height / 2])
    pitch_amplitude: float = 0.15  # rad
    pitch_period: float = 25.0  # s
    elevation_sigma: float = 0.01  # rad

    def validate(self) -> None:
        for name in ("height", "pitch_period", "elevation_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        if not (math.isfinite(self.pitch_amplitude) and 0.0 <= self.pitch_amplitude < 1.0):
            raise ValueError(f"pitch_amplitude: must lie in [0, 1) rad, got {self.pitch_amplitude}")


@dataclass(frozen=True)
class Observation3D:
    """One reading D_base,beacon: the measured mean and its parent-frame covariance."""

    beacon: str
    mean: SE3
    parent_cov: np.ndarray  # (6, 6); rotation block unused for position-only
    full_pose: bool

    def transform(self) -> UncertainTransform:
        """The reading as a core transform (position-only: information form)."""
        if self.full_pose:
            return UncertainTransform.from_parent_cov(self.mean, self.parent_cov)
        info = np.zeros((6, 6))
        info[:3, :3] = np.linalg.inv(self.parent_cov[:3, :3])
        return UncertainTransform.from_parent_information(self.mean, info)


@dataclass
class Step3D:
    """What one 3D step produces."""

    stamp: float
    odometry: SE3  # base in odom (dead reckoning)
    odometry_right_cov: np.ndarray  # (6, 6)
    truth: SE3  # base in world
    observations: list[Observation3D] = field(default_factory=list)

    def odometry_transform(self) -> UncertainTransform:
        return UncertainTransform(self.odometry, self.odometry_right_cov)


class Simulation3D:
    """A deterministic function of (config, spatial, seed); see the module docstring."""

    def __init__(self, config: SimConfig | None = None, spatial: SpatialConfig | None = None):
        self.config = config or SimConfig()
        self.spatial = spatial or SpatialConfig()
        self.config.validate()
        self.spatial.validate()
        c = self.config
        self.rng = np.random.default_rng(c.seed)
        self.beacon_names, self.beacon_poses, self.beacon_full = self._scene()
        self.world_odom = SE3.from_xyz_rpy(c.radius, 0.0, 0.0, 0.0, 0.0, math.pi / 2.0)
        self.true_odom = SE3.identity()
        self.odom = SE3.identity()
        self.left_cov = np.eye(6) * 1e-9
        self.steps = 0
        self._obs_every = max(1, round(c.rate / c.observation_rate))
        self.sensor_model = RangeBearingModel(
            c.range_sigma0, c.range_sigma_slope, c.bearing_sigma, self.spatial.elevation_sigma
        )

    def _scene(self):
        c, h = self.config, self.spatial.height
        poses: list[SE3] = []
        attempts = 0
        while len(poses) < c.num_beacons:
            attempts += 1
            if attempts > 100_000:
                raise ValueError("num_beacons: cannot place that many beacons min_separation apart")
            p = np.r_[self.rng.uniform(-0.5 * c.area, 0.5 * c.area, 2), self.rng.uniform(-h, h) / 2]
            if all(np.linalg.norm(p - q.translation) >= c.min_separation for q in poses):
                rpy = self.rng.uniform(-math.pi, math.pi, 3) * np.array([0.5, 0.5, 1.0])
                poses.append(SE3.from_xyz_rpy(*p, *rpy))
        full = self.rng.random(c.num_beacons) < c.full_pose_fraction
        names = [f"{c.beacon_prefix}{i}" for i in range(c.num_beacons)]
        return names, poses, full

    @property
    def stamp(self) -> float:
        return self.config.start_stamp + self.steps / self.config.rate

    def truth_world(self) -> SE3:
        return self.world_odom @ self.true_odom

    def beacon_truth_in_odom(self) -> dict[str, SE3]:
        """True D_odom,beacon of every beacon."""
        inv = self.world_odom.inverse()
        return {n: inv @ p for n, p in zip(self.beacon_names, self.beacon_poses, strict=True)}

    def twist(self, t: float) -> np.ndarray:
        """Commanded body twist (vx, vy, vz, wx, wy, wz) at time t."""
        c, s = self.config, self.spatial
        w = 2.0 * math.pi / s.pitch_period
        yaw_rate = c.speed / c.radius + c.wiggle * math.sin(2.0 * math.pi * t / c.wiggle_period)
        return np.array([c.speed, 0.0, 0.0, 0.0, s.pitch_amplitude * w * math.cos(w * t), yaw_rate])

    def step(self) -> Step3D:
        """Advance by 1 / rate: move, integrate odometry, maybe observe."""
        c = self.config
        dt = 1.0 / c.rate
        xi = self.twist(self.steps * dt) * dt
        d = abs(xi[0])
        q = (
            np.array(
                [
                    c.k_along * d,
                    c.k_lateral * d,
                    c.k_lateral * d,
                    c.k_turn * abs(xi[3]) + c.k_drift * d,
                    c.k_turn * abs(xi[4]) + c.k_drift * d,
                    c.k_turn * abs(xi[5]) + c.k_drift * d,
                ]
            )
            + 1e-6 * dt
        )
        motion = SE3.exp(xi)
        noise = SE3.exp(self.rng.standard_normal(6) * np.sqrt(q))
        self.true_odom = self.true_odom @ motion @ noise
        self.odom = self.odom @ motion
        ad = self.odom.adjoint()
        self.left_cov = self.left_cov + (ad * q) @ ad.T
        self.steps += 1
        ad_inv = self.odom.inverse().adjoint()
        right = ad_inv @ self.left_cov @ ad_inv.T
        out = Step3D(self.stamp, self.odom, 0.5 * (right + right.T), self.truth_world())
        if self.steps % self._obs_every == 0:
            out.observations = self.observe()
        return out

    def observe(self) -> list[Observation3D]:
        """Noisy readings of every beacon within max_range of the true pose."""
        c = self.config
        inv = self.truth_world().inverse()
        out = []
        for name, pose, full in zip(
            self.beacon_names, self.beacon_poses, self.beacon_full, strict=True
        ):
            rel = inv @ pose
            p = np.asarray(rel.translation)
            r = float(np.linalg.norm(p))
            if r > c.max_range or r < 1e-3:
                continue
            b = math.atan2(p[1], p[0])
            e = math.asin(max(-1.0, min(1.0, p[2] / r)))
            rn = self.rng.standard_normal(3)
            r_noisy = max(r + float(self.sensor_model.range_sigma(r)) * rn[0], 1e-3)
            point, cov_t = range_bearing_elevation_to_point(
                r_noisy,
                b + c.bearing_sigma * rn[1],
                e + self.spatial.elevation_sigma * rn[2],
                self.sensor_model,
            )
            cov = np.zeros((6, 6))
            cov[:3, :3] = cov_t
            if full:
                phi = c.yaw_sigma * self.rng.standard_normal(3)
                rot = np.asarray(rel.rotation) @ so3.exp(phi)
                cov[3:, 3:] = np.eye(3) * c.yaw_sigma**2
            else:
                rot = np.eye(3)
                cov[3:, 3:] = np.eye(3) * 1.0e6  # not measured
            mean = SE3.from_rotation_translation(rot, point)
            out.append(Observation3D(name, mean, cov, bool(full)))
        return out
