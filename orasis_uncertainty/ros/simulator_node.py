"""``simulator``: the ROS translation of :mod:`orasis_uncertainty.simulation.simulator`.

The simulation itself (the seeded scene, the robot's loop, the motion and sensor noise and
how it is reported; every parameter is a field of ``SimConfig``) is described in that module;
this node declares those fields as parameters and publishes each step. Readings carry their
covariance evaluated at the measured reading, as a real sensor reports it.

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
``odometry``. SIGINT / SIGTERM, at any moment once ``main`` runs, exit 0
(:mod:`orasis_uncertainty.ros.stop_signals`).
"""

from __future__ import annotations

import sys
from dataclasses import fields
from typing import Any

import numpy as np

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.simulation.simulator import Observation, SimConfig, Simulation
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["Observation", "SimConfig", "Simulation", "main"]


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
    """Entry point of the ``simulator`` executable: 0 at the end of ``duration`` or after
    SIGINT / SIGTERM (at any moment, :mod:`orasis_uncertainty.ros.stop_signals`), 2 for a bad
    params file or bad parameters."""
    from orasis_uncertainty.ros import cli
    from orasis_uncertainty.ros.stop_signals import (
        begin_shutdown,
        end_shutdown,
        init_ros,
        install_stop_handlers,
        stop_requested,
    )

    install_stop_handlers()
    argv = list(argv) if argv is not None else list(sys.argv)
    if (
        code := cli.early_exit("simulator", argv, SIMULATOR_USAGE, simulator_help_rows)
    ) is not None:
        return code

    import rclpy

    if not init_ros("simulator", argv):
        return 2
    try:
        return 0 if stop_requested() else _run(rclpy, argv)
    finally:
        begin_shutdown()
        end_shutdown()


def _run(rclpy: Any, argv: list[str]) -> int:
    """Build the node and publish until ``duration`` is done or a stop signal; the exit code.
    An error raised because a signal shut the context down (a publish or the node's
    construction on the shut-down context) is the requested stop."""
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from orasis_uncertainty.ros import cli
    from orasis_uncertainty.ros import conversions as conv
    from orasis_uncertainty.ros.stop_signals import begin_shutdown, spin_until_stopped, stopped

    node = None
    executor = None
    try:
        # The executor first: a signal that lands while the node is being built then only
        # interrupts the node's construction (handled below as a clean stop).
        executor = SingleThreadedExecutor()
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
            if stopped():
                return 0
            print(f"simulator: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        problems = cli.override_warnings(argv, node.get_fully_qualified_name(), node.has_parameter)
        if problems:
            node.get_logger().warning("; ".join(problems))
        try:
            sim = Simulation(_config_from_node(node))
        except ValueError as exc:
            node.get_logger().error(f"invalid parameter: {exc}")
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
            conv.fill_odometry(
                msg, c.world_frame, c.odom_frame, c.start_stamp, exact(sim.world_odom)
            )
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
        executor.add_node(node)
        node.get_logger().info(
            f"simulator: {c.num_beacons} beacons (seed {c.seed}), {c.rate:g} Hz odometry, "
            f"x{c.time_scale:g} real time"
        )
        spin_until_stopped(executor, 0.1, keep_going=lambda: not done["flag"])
        if done["flag"] and not stopped():
            # the reliable subscribers have every message before the process exits (bounded)
            for pub in (pub_odom, pub_obs, pub_truth):
                pub.wait_for_all_acked(Duration(seconds=2.0))
    except Exception:
        if not stopped():
            raise
    finally:
        begin_shutdown()
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
    return 0


if __name__ == "__main__":
    sys.exit(main())
