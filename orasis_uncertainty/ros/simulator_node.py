"""``simulator``: a differential-drive robot among beacons, publishing what the estimator eats.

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
  position in the base frame with covariance J diag(sigma_r^2, sigma_b^2) J^T; full-pose
  beacons add the relative yaw with ``yaw_sigma``.

Topics (relative names, remappable):

- ``odometry`` (geometry_msgs/PoseWithCovarianceStamped, ``odom_frame``): base in odom;
- ``observations`` (nav_msgs/Odometry, header.frame_id = ``base_frame``, child = beacon):
  position-only beacons carry yaw variance 1e6 ("not measured", docs/conventions.md);
- ``ground_truth/pose`` (geometry_msgs/PoseStamped, ``world_frame``): the true base pose;
- ``ground_truth/odom`` (nav_msgs/Odometry ``world_frame`` -> ``odom_frame``, latched): where
  the odometry frame is (the robot's start pose);
- ``ground_truth/beacons`` (nav_msgs/Odometry ``world_frame`` -> beacon, latched, one each).

Stamps are simulated time: ``start_stamp`` + steps / ``rate``; the node publishes
``time_scale`` times faster than real time and, with ``duration`` > 0, shuts down cleanly
(exit code 0) once that much simulated time has been published. With
``wait_for_subscribers`` = n it starts driving only once n subscribers listen to
``odometry``. SIGINT / SIGTERM exit 0.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, fields

import numpy as np

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.models import motion_model as mm
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["Observation", "SimConfig", "Simulation", "main"]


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


def _exp(vx: float, vy: float, w: float) -> np.ndarray:
    """SE(2) Exp of one tangent vector (scalar math: the simulator's hot path)."""
    if abs(w) < 1e-9:
        a, b = 1.0 - w * w / 6.0, 0.5 * w
    else:
        a, b = math.sin(w) / w, (1.0 - math.cos(w)) / w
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


# ------------------------------------------------------------------ ROS node
_DESCRIPTIONS = {
    "seed": "random seed of scene and noise",
    "num_beacons": "number of beacons",
    "area": "side of the square holding the beacons [m]",
    "min_separation": "minimum distance between beacons [m]",
    "full_pose_fraction": "share of beacons whose orientation is observed too",
    "speed": "forward speed [m/s]",
    "radius": "radius of the nominal loop [m]",
    "wiggle": "amplitude of the yaw-rate wiggle [rad/s]",
    "wiggle_period": "period of the yaw-rate wiggle [s]",
    "rate": "odometry rate [Hz, simulated time]",
    "observation_rate": "observation rate [Hz, simulated time]",
    "max_range": "sensor range [m]",
    "k_along": "along-track motion noise [m^2 per m]",
    "k_lateral": "cross-track motion noise [m^2 per m]",
    "k_turn": "heading noise per rotation [rad^2 per rad]",
    "k_drift": "heading noise per distance [rad^2 per m]",
    "range_sigma0": "range noise at zero range [m]",
    "range_sigma_slope": "range noise growth [m per m]",
    "bearing_sigma": "bearing noise [rad]",
    "yaw_sigma": "relative-yaw noise of full-pose beacons [rad]",
    "duration": "simulated seconds to run, 0 = forever",
    "time_scale": "speed-up over real time",
    "start_stamp": "stamp of the first step [s]",
    "wait_for_subscribers": "start driving once this many subscribers listen to odometry",
    "odom_frame": "odometry frame",
    "base_frame": "robot frame",
    "world_frame": "ground-truth frame",
    "beacon_prefix": "beacon names are prefix + index",
}


def _config_from_node(node) -> SimConfig:
    values = {}
    for f in fields(SimConfig):
        values[f.name] = node.get_parameter(f.name).value
    return SimConfig(**values)


SIMULATOR_USAGE = """usage: simulator [-h] [--ros-args [--params-file FILE] [-p NAME:=VALUE] ...]

The simulator node: a robot driving a loop among beacons, publishing odometry, range-bearing
beacon observations and the ground truth (topics in the module docstring and docs/node.md).
Exit codes: 0 at the end of `duration` or after SIGINT / SIGTERM, 2 for a bad params file or
bad parameters."""


def simulator_help_rows() -> list[tuple[str, str, str, str, str]]:
    """The parameter table of ``--help``: (name, type, default, unit, meaning); the unit is
    the bracketed part of the description."""
    import json
    import re

    types = {bool: "bool", int: "integer", float: "double", str: "string"}
    rows = []
    defaults = SimConfig()
    for f in fields(SimConfig):
        default = getattr(defaults, f.name)
        text = _DESCRIPTIONS[f.name]
        m = re.search(r"\s*\[([^\]]*)\]\s*$", text)
        unit = m.group(1) if m else ""
        meaning = text[: m.start()] if m else text
        rows.append((f.name, types[type(default)], json.dumps(default), unit, meaning))
    return rows


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``simulator`` executable."""
    from orasis_uncertainty.ros import cli

    argv = list(argv) if argv is not None else list(sys.argv)
    if cli.help_requested(argv):
        cli.print_help(SIMULATOR_USAGE, simulator_help_rows())
        return 0
    if (err := cli.params_file_error(argv)) is not None:
        print(f"simulator: {err}", file=sys.stderr)
        return 2

    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from orasis_uncertainty.ros import conversions as conv

    try:
        rclpy.init(args=argv)
    except Exception as exc:  # rcl refused the ROS arguments (it logs its own line too)
        print(f"simulator: bad ROS arguments: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    node = rclpy.create_node("simulator")
    defaults = SimConfig()
    try:
        for f in fields(SimConfig):
            node.declare_parameter(
                f.name,
                getattr(defaults, f.name),
                ParameterDescriptor(description=_DESCRIPTIONS[f.name]),
            )
    except Exception as exc:  # a value of the wrong type (rclpy's parameter exceptions)
        print(f"simulator: {type(exc).__name__}: {exc}", file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    problems = cli.override_warnings(argv, node.get_fully_qualified_name(), node.has_parameter)
    if problems:
        node.get_logger().warning("; ".join(problems))
    try:
        sim = Simulation(_config_from_node(node))
    except ValueError as exc:
        node.get_logger().error(f"invalid parameter: {exc}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    c = sim.config
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(
        depth=max(10, c.num_beacons),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    pub_odom = node.create_publisher(PoseWithCovarianceStamped, "odometry", reliable)
    pub_obs = node.create_publisher(Odometry, "observations", reliable)
    pub_truth = node.create_publisher(PoseStamped, "ground_truth/pose", reliable)
    pub_truth_odom = node.create_publisher(Odometry, "ground_truth/odom", latched)
    pub_truth_beacons = node.create_publisher(Odometry, "ground_truth/beacons", latched)

    def exact(pose: np.ndarray) -> UncertainTransform:
        return UncertainTransform(SE2(*(float(v) for v in pose)), np.eye(3) * 1e-12)

    def publish_truth_static() -> None:
        msg = Odometry()
        conv.fill_odometry(msg, c.world_frame, c.odom_frame, c.start_stamp, exact(sim.world_odom))
        pub_truth_odom.publish(msg)
        for name, pose in zip(sim.beacon_names, sim.beacon_poses, strict=True):
            msg = Odometry()
            conv.fill_odometry(msg, c.world_frame, name, c.start_stamp, exact(pose))
            pub_truth_beacons.publish(msg)

    publish_truth_static()
    done = {"flag": False}

    def tick() -> None:
        if done["flag"]:
            return
        if sim.steps == 0 and pub_odom.get_subscription_count() < c.wait_for_subscribers:
            return
        step = sim.step()
        odom = PoseWithCovarianceStamped()
        odom.header.frame_id = c.odom_frame
        conv.seconds_to_stamp(step.stamp, odom.header.stamp)
        conv.fill_pose(SE2(*(float(v) for v in step.odometry)), odom.pose.pose)
        cov = np.zeros(36)
        cov[conv.FLAT_2D] = step.odometry_parent_cov.ravel()
        odom.pose.covariance = cov.tolist()
        pub_odom.publish(odom)
        truth = PoseStamped()
        truth.header.frame_id = c.world_frame
        conv.seconds_to_stamp(step.stamp, truth.header.stamp)
        conv.fill_pose(SE2(*(float(v) for v in step.truth)), truth.pose)
        pub_truth.publish(truth)
        for ob in step.observations:
            msg = Odometry()
            conv.fill_odometry(msg, c.base_frame, ob.beacon, step.stamp, ob.transform())
            pub_obs.publish(msg)
        if c.duration > 0.0 and step.stamp - c.start_stamp >= c.duration - 1e-9:
            done["flag"] = True
            node.get_logger().info(f"simulated {c.duration:g} s: done")

    node.create_timer(1.0 / (c.rate * c.time_scale), tick)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    node.get_logger().info(
        f"simulator: {c.num_beacons} beacons (seed {c.seed}), {c.rate:g} Hz odometry, "
        f"x{c.time_scale:g} real time"
    )
    try:
        while rclpy.ok() and not done["flag"]:
            executor.spin_once(timeout_sec=0.1)
        if done["flag"]:
            # the reliable subscribers have every message before the process exits (bounded)
            for pub in (pub_odom, pub_obs, pub_truth):
                pub.wait_for_all_acked(Duration(seconds=2.0))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
