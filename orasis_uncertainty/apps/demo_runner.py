"""The ROS side of ``orasis-demo``: start simulator and estimator, listen, collect.

See :mod:`orasis_uncertainty.apps.demo` for what the demo shows; this module holds everything that
touches rclpy (the package keeps rclpy under ``orasis_uncertainty/ros/``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.apps.demo import (
    DemoResult,
    _figure,
    _print_progress,
    _record_history,
    _summarize,
)
from orasis_uncertainty.apps.executables import find_executable

__all__ = ["run_demo"]


def _ros_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    return env


def _catch_stop_signals(stop: threading.Event) -> dict[int, Any]:
    """SIGINT and SIGTERM only set ``stop`` (installed before rclpy.init, whose own handler
    shuts the context down and then chains here). Python's default SIGINT handler would raise
    KeyboardInterrupt wherever the main thread is, also inside rclpy's C++ take of a message,
    where pybind11 turns it into a RuntimeError (seen on Kilted 9.1). Returns the previous
    handlers; nothing is installed outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, lambda _signum, _frame: stop.set())
    return previous


def _spin_once(executor: Any, context: Any, stop: threading.Event) -> None:
    """One executor slice; raises KeyboardInterrupt once a stop signal came (also when the
    slice failed because the signal shut the context down); other errors propagate."""
    try:
        executor.spin_once(timeout_sec=0.05)
    except Exception:
        if stop.is_set() or not context.ok():
            raise KeyboardInterrupt from None
        raise
    if stop.is_set():
        raise KeyboardInterrupt


def _write_params(path: Path, params: dict[str, Any]) -> None:
    lines = ["estimator:", "  ros__parameters:"]
    for key, value in params.items():
        lines.append(f"    {key}: {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n")


def run_demo(
    duration: float = 60.0,
    time_scale: float = 4.0,
    seed: int = 1,
    num_beacons: int = 6,
    full_pose_fraction: float = 0.34,
    domain_id: int | None = None,
    figure: Path | None = None,
    progress: bool = True,
    sim_params: dict[str, Any] | None = None,
) -> DemoResult:
    """Run simulator + estimator for ``duration`` simulated seconds; return the result."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from orasis_uncertainty.ros import conversions as conv

    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "47"))
    env = _ros_env(domain_id)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    result = DemoResult()
    workdir = Path(tempfile.mkdtemp(prefix="orasis-demo-"))
    params_file = workdir / "estimator.yaml"
    _write_params(
        params_file,
        {
            "base_frame": "base_link",
            "odom_frame": "odom",
            "output_frame": "odom",
            "publish_rate": 2.0,
            "relations": ["odom:base_link"],
        },
    )
    procs: list[subprocess.Popen] = []
    stop = threading.Event()
    previous_handlers = _catch_stop_signals(stop)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("orasis_demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    best_effort = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )

    def on_beacon(msg: Odometry) -> None:
        try:
            rel = conv.odometry_to_relation(msg, 2)
        except conv.InvalidMessage:
            return
        cov36 = np.asarray(conv.transform_to_covariance(rel.transform))
        with result.lock:
            result.beacons[rel.child] = (
                np.array([rel.transform.mean.x, rel.transform.mean.y]),
                cov36[[0, 1, 6, 7]].reshape(2, 2),
            )
            if cov36[35] < conv.NOT_MEASURED_VARIANCE:
                result.beacon_yaw[rel.child] = (float(rel.transform.mean.theta), float(cov36[35]))

    def on_relation(msg: Odometry) -> None:
        if msg.header.frame_id == "odom" and msg.child_frame_id == "base_link":
            p = msg.pose.pose.position
            result.estimate_path.append((conv.stamp_to_seconds(msg.header.stamp), p.x, p.y))

    def on_truth_beacon(msg: Odometry) -> None:
        pose = conv.parse_pose(msg.pose.pose, 2)
        result.truth_world[msg.child_frame_id] = np.array([pose.x, pose.y, pose.theta])

    def on_truth_odom(msg: Odometry) -> None:
        pose = conv.parse_pose(msg.pose.pose, 2)
        result.world_odom = np.array([pose.x, pose.y, pose.theta])

    def on_truth_pose(msg: PoseStamped) -> None:
        p = msg.pose.position
        result.truth_path.append((conv.stamp_to_seconds(msg.header.stamp), p.x, p.y))

    def on_odometry(msg: PoseWithCovarianceStamped) -> None:
        p = msg.pose.pose.position
        result.odometry_path.append((conv.stamp_to_seconds(msg.header.stamp), p.x, p.y))

    node.create_subscription(Odometry, "beacons", on_beacon, reliable)
    node.create_subscription(Odometry, "relations", on_relation, reliable)
    node.create_subscription(Odometry, "ground_truth/beacons", on_truth_beacon, latched)
    node.create_subscription(Odometry, "ground_truth/odom", on_truth_odom, latched)
    node.create_subscription(PoseStamped, "ground_truth/pose", on_truth_pose, best_effort)
    node.create_subscription(PoseWithCovarianceStamped, "odometry", on_odometry, best_effort)
    started = time.monotonic()
    try:
        estimator = subprocess.Popen(
            [find_executable("estimator"), "--ros-args", "--params-file", str(params_file)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=(workdir / "estimator.log").open("w"),
        )
        procs.append(estimator)
        # wait until the estimator is on the graph (its beacons publisher is visible)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and node.count_publishers("beacons") == 0:
            if stop.is_set() or not context.ok():
                raise KeyboardInterrupt
            if estimator.poll() is not None:
                raise RuntimeError(
                    f"estimator exited ({estimator.returncode}): "
                    + (workdir / "estimator.log").read_text()[-2000:]
                )
            _spin_once(executor, context, stop)
        if node.count_publishers("beacons") == 0:
            raise RuntimeError("the estimator did not appear on the ROS graph within 30 s")
        params = {
            "duration": float(duration),
            "time_scale": float(time_scale),
            "seed": int(seed),
            "num_beacons": int(num_beacons),
            "full_pose_fraction": float(full_pose_fraction),
            "wait_for_subscribers": 2,  # the estimator and this node
        }
        params.update(sim_params or {})
        cmd = [find_executable("simulator"), "--ros-args"]
        for key, value in params.items():
            cmd += ["-p", f"{key}:={value}"]
        simulator = subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=(workdir / "simulator.log").open("w")
        )
        procs.append(simulator)
        last_print = 0.0
        wall_limit = time.monotonic() + duration / time_scale + 60.0
        while simulator.poll() is None and time.monotonic() < wall_limit:
            if stop.is_set() or not context.ok():  # Ctrl-C or SIGTERM
                raise KeyboardInterrupt
            _spin_once(executor, context, stop)
            now = time.monotonic()
            if now - last_print >= 1.0:
                last_print = now
                _record_history(result)
                if progress:
                    _print_progress(result, duration)
        if simulator.poll() is None:
            raise RuntimeError("the simulator did not finish in time")
        if simulator.returncode != 0:
            raise RuntimeError(
                f"simulator exited {simulator.returncode}: "
                + (workdir / "simulator.log").read_text()[-2000:]
            )
        # the last answers of the estimator
        settle = time.monotonic() + 1.5
        while time.monotonic() < settle:
            _spin_once(executor, context, stop)
        _record_history(result)
    except KeyboardInterrupt:
        # Ctrl-C (or SIGTERM): stop the children, then report what was collected so far
        result.interrupted = True
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for signum, handler in previous_handlers.items():
            signal.signal(signum, handler)
    _summarize(result, time.monotonic() - started)
    if figure is not None:
        _figure(result, figure)
    return result
