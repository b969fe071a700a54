"""The ROS side of ``orasis-demo``: the simulated scene into an ``estimator`` node, in lock step.

The scene is the ``simulator``'s (:class:`~orasis_uncertainty.simulation.simulator.Simulation`,
a deterministic function of its seed), stepped here in simulated time and published into a
freshly started ``estimator`` executable over its topics. The estimator subscribes best effort,
and a message processed later or lost would change its answers, so the demo goes in lock step
(as the replay's online mode does): after each odometry message it waits until the node's
relation ``odom:base_link`` carries that stamp (resending a lost message), after the
observations of a step until the node's ``/diagnostics`` count of received observations has
reached them; a closing odometry message without motion marks the end, so the final state is
read from messages computed after every input. The node then sees exactly one sequence of
inputs for a given seed, whatever the machine's load, and two runs print the same table, equal
to the pure ``Estimator``'s on the same inputs. The pace is at most ``time_scale`` times real
time. This module holds everything that touches rclpy.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.apps.demo_report import (
    DemoResult,
    demo_figure,
    print_progress,
    record_history,
    summarize,
)
from orasis_uncertainty.apps.executables import find_executable
from orasis_uncertainty.geometry.se2 import SE2

__all__ = ["ECHO_TIMEOUT_S", "ESTIMATOR_PARAMETERS", "run_demo"]

#: The estimator's parameters for the demo: estimates in the odometry frame, the robot's pose
#: as a relation (the lock step's echo), and fast outputs so the lock step waits little.
ESTIMATOR_PARAMETERS: dict[str, Any] = {
    "base_frame": "base_link",
    "odom_frame": "odom",
    "output_frame": "odom",
    "publish_rate": 200.0,
    "relations": ["odom:base_link"],
    "diagnostics_period": 0.05,
}
#: Wait this long for the echo of an odometry message before sending it again (long: after the
#: handshake nothing is lost, and a copy of a message that was only late was seen to change
#: the node's estimates).
ECHO_TIMEOUT_S = 10.0
#: Frame of the handshake's probes (unknown to the estimator, so they are refused).
PROBE_FRAME = "orasis_demo_probe"
#: Give up on the observations of a step after this long (counted, the run goes on).
OBSERVATION_TIMEOUT_S = 10.0
#: Simulated seconds between two points of the NEES history.
HISTORY_PERIOD_S = 1.0


def _ros_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def _catch_stop_signals(stop: threading.Event) -> dict[int, Any]:
    """SIGINT and SIGTERM only set ``stop`` (installed before rclpy.init, whose own handler
    shuts the context down and then chains here). Python's default SIGINT handler would raise
    KeyboardInterrupt wherever the main thread is, also inside rclpy's C++ take of a message,
    where pybind11 turns it into a RuntimeError. Returns the previous handlers; nothing is
    installed outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous: dict[int, Any] = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, lambda _signum, _frame: stop.set())
    return previous


def _spin_once(executor: Any, context: Any, stop: threading.Event, timeout: float) -> None:
    """One executor slice; raises KeyboardInterrupt once a stop signal came (also when the
    slice failed because the signal shut the context down); other errors propagate."""
    try:
        executor.spin_once(timeout_sec=timeout)
    except Exception:
        if stop.is_set() or not context.ok():
            raise KeyboardInterrupt from None
        raise
    if stop.is_set():
        raise KeyboardInterrupt


def reading_model_parameters(cfg: Any) -> dict[str, Any]:
    """The estimator's reading model of base_link: the scene's sensor law (``cfg`` a
    SimConfig). The simulator reports covariances at the measured range; the estimator
    evaluates the law at its predicted range (``models.reading_model``)."""
    return {
        "reading_model_frames": [cfg.base_frame],
        "reading_models": ["range_bearing"],
        "reading_model_coefficients": [
            float(cfg.range_sigma0),
            float(cfg.range_sigma_slope),
            float(cfg.bearing_sigma),
            float(cfg.bearing_sigma),
        ],
    }


def _write_params(path: Path, params: dict[str, Any]) -> None:
    lines = ["estimator:", "  ros__parameters:"]
    for key, value in params.items():
        lines.append(f"    {key}: {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n")


def _exact() -> Any:
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    return UncertainTransform(SE2(1.0, 0.0, 0.0), np.eye(3) * 1e-6)


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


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
    """Run the scene for ``duration`` simulated seconds through a fresh estimator node and
    return what was collected, summarized (``DemoResult.rows`` / ``.summary``)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from orasis_uncertainty.ros import conversions as conv
    from orasis_uncertainty.simulation.simulator import SimConfig, Simulation

    sim = Simulation(
        SimConfig(
            seed=int(seed),
            num_beacons=int(num_beacons),
            full_pose_fraction=float(full_pose_fraction),
            duration=float(duration),
            **(sim_params or {}),
        )
    )
    cfg = sim.config
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "47"))
    env = _ros_env(domain_id)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    result = DemoResult()
    result.world_odom = np.array(sim.world_odom, dtype=float)
    result.truth_world = {
        n: np.array(p, dtype=float) for n, p in zip(sim.beacon_names, sim.beacon_poses, strict=True)
    }
    workdir = Path(tempfile.mkdtemp(prefix="orasis-demo-"))
    params_file = workdir / "estimator.yaml"
    _write_params(params_file, {**ESTIMATOR_PARAMETERS, **reading_model_parameters(cfg)})
    procs: list[subprocess.Popen] = []
    stop = threading.Event()
    previous_handlers = _catch_stop_signals(stop)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("orasis_demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub_odom = node.create_publisher(PoseWithCovarianceStamped, "odometry", reliable)
    pub_obs = node.create_publisher(Odometry, "observations", reliable)
    relation_ns = [-1]
    received_obs = [-1]
    received_odom = [-1]

    def on_beacon(msg: Odometry) -> None:
        # the node's own output, read as it is (the input limits of the conversions are for
        # what comes in: a beacon estimate with a "not measured" yaw is no bad input)
        cov36 = np.asarray(msg.pose.covariance, dtype=float)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        if not (np.all(np.isfinite(cov36)) and math.isfinite(p.x) and math.isfinite(p.y)):
            return
        stamp = _stamp_ns(msg.header.stamp) * 1e-9
        with result.lock:
            name = msg.child_frame_id
            if stamp < result.beacon_stamps.get(name, -math.inf):
                return
            result.beacon_stamps[name] = stamp
            result.beacons[name] = (np.array([p.x, p.y]), cov36[[0, 1, 6, 7]].reshape(2, 2))
            if cov36[35] < conv.NOT_MEASURED_VARIANCE:
                yaw = 2.0 * math.atan2(q.z, q.w)
                result.beacon_yaw[name] = (math.atan2(math.sin(yaw), math.cos(yaw)), cov36[35])

    def on_relation(msg: Odometry) -> None:
        if msg.header.frame_id == "odom" and msg.child_frame_id == "base_link":
            ns = _stamp_ns(msg.header.stamp)
            if ns > relation_ns[0]:  # the first answer at each stamp: its pose after that input
                relation_ns[0] = ns
                p = msg.pose.pose.position
                result.estimate_path.append((ns * 1e-9, p.x, p.y))

    node_counters: dict[str, int] = {}

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "observations_received" in values:
                received_obs[0] = max(received_obs[0], int(values["observations_received"]))
                received_odom[0] = max(received_odom[0], int(values.get("odometry_received", -1)))
                node_counters.clear()
                node_counters.update(
                    {
                        k: int(v)
                        for k, v in values.items()
                        if k.startswith(("accepted.", "rejected.", "warnings.")) and v.isdigit()
                    }
                )

    node.create_subscription(Odometry, "beacons", on_beacon, reliable)
    node.create_subscription(Odometry, "relations", on_relation, reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)

    def spin_until(done: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not done():
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            _spin_once(executor, context, stop, min(0.005, left))
        return True

    def odometry_message(stamp: float, pose: np.ndarray, parent_cov: np.ndarray) -> Any:
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = cfg.odom_frame
        conv.seconds_to_stamp(stamp, msg.header.stamp)
        conv.fill_pose(SE2(*(float(v) for v in pose)), msg.pose.pose)
        cov = np.zeros(36)
        cov[conv.FLAT_2D] = parent_cov.ravel()
        msg.pose.covariance = cov.tolist()
        return msg

    def send_odometry(msg: Any, timeout: float, attempts: int = 2) -> bool:
        ns = _stamp_ns(msg.header.stamp)
        for _ in range(attempts):
            pub_odom.publish(msg)
            if spin_until(lambda: relation_ns[0] >= ns, timeout):
                return True
        return False

    started = time.monotonic()
    unconfirmed = {"odometry": 0, "observations": 0}
    try:
        estimator = subprocess.Popen(
            [find_executable("estimator"), "--ros-args", "--params-file", str(params_file)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=(workdir / "estimator.log").open("w"),
        )
        procs.append(estimator)
        if progress:
            print_progress(result, duration)

        def subscribed() -> bool:
            if estimator.poll() is not None:
                raise RuntimeError(
                    f"estimator exited ({estimator.returncode}): "
                    + (workdir / "estimator.log").read_text()[-2000:]
                )
            return pub_odom.get_subscription_count() > 0 and pub_obs.get_subscription_count() > 0

        if not spin_until(subscribed, 30.0):
            raise RuntimeError("the estimator did not subscribe to odometry within 30 s")
        # Handshake: until both of the node's subscriptions have matched this node's
        # publishers, a message can be lost. Probes from a frame the node does not know are
        # refused (counted as rejected.unknown_frame, the store untouched) but counted as
        # received in its /diagnostics: once both counts move, nothing is lost any more, and
        # no input of the scene is ever sent twice (a late copy was seen to change the node's
        # estimates).
        probe_odom = odometry_message(sim.stamp, sim.odom, np.eye(3) * 1e-9)
        probe_odom.header.frame_id = PROBE_FRAME
        probe_obs = Odometry()
        conv.fill_odometry(probe_obs, PROBE_FRAME, PROBE_FRAME + "_target", sim.stamp, _exact())
        deadline = time.monotonic() + 30.0
        while received_odom[0] < 1 or received_obs[0] < 1:
            if time.monotonic() > deadline:
                raise RuntimeError("the estimator did not receive this node's messages in 30 s")
            pub_odom.publish(probe_odom)
            pub_obs.publish(probe_obs)
            spin_until(lambda: received_odom[0] >= 1 and received_obs[0] >= 1, 0.2)
        # let probes still in flight land (six diagnostics periods), then count from there:
        # the probes count as received observations
        spin_until(lambda: False, 0.3)
        sent_obs = received_obs[0]
        # the first odometry message anchors odom
        anchor = odometry_message(sim.stamp, sim.odom, np.eye(3) * 1e-9)
        result.inputs.poses.append(sim.odom.copy())
        result.inputs.parent_covs.append(np.eye(3) * 1e-9)
        result.odometry_path.append((sim.stamp, 0.0, 0.0))
        result.truth_path.append((sim.stamp, *sim.truth_world()[:2]))
        if not send_odometry(anchor, 30.0, attempts=1):
            raise RuntimeError("the estimator did not answer the first odometry within 30 s")
        wall_start = time.monotonic()
        t_start = sim.stamp
        next_history = t_start + HISTORY_PERIOD_S
        last_print = time.monotonic()
        while sim.stamp - t_start < duration - 1e-9:
            step = sim.step()
            # pace: at most time_scale times real time
            target = wall_start + (step.stamp - t_start) / time_scale
            while time.monotonic() < target:
                _spin_once(executor, context, stop, min(0.01, target - time.monotonic()))
            k = len(result.inputs.poses)
            result.inputs.poses.append(step.odometry.copy())
            result.inputs.parent_covs.append(step.odometry_parent_cov.copy())
            result.odometry_path.append((step.stamp, *step.odometry[:2]))
            result.truth_path.append((step.stamp, *step.truth[:2]))
            msg = odometry_message(step.stamp, step.odometry, step.odometry_parent_cov)
            if not send_odometry(msg, ECHO_TIMEOUT_S):
                unconfirmed["odometry"] += 1
            for ob in step.observations:
                out = Odometry()
                conv.fill_odometry(out, cfg.base_frame, ob.beacon, step.stamp, ob.transform())
                pub_obs.publish(out)
                sent_obs += 1
                result.inputs.obs_after.append(k)
                result.inputs.obs_name.append(ob.beacon)
                result.inputs.obs_point.append(np.array(ob.mean[:2], dtype=float))
                result.inputs.obs_cov.append(np.array(ob.parent_cov[:2, :2], dtype=float))
            if step.observations and not spin_until(
                lambda n=sent_obs: received_obs[0] >= n, OBSERVATION_TIMEOUT_S
            ):
                unconfirmed["observations"] += 1
            if step.stamp >= next_history:
                record_history(result, step.stamp)
                next_history += HISTORY_PERIOD_S
            if progress and time.monotonic() - last_print >= 1.0:
                last_print = time.monotonic()
                print_progress(result, duration)
        # The final state. A periodic message stamped with the last step's stamp may have
        # been computed before that step's observations were processed, and under load this
        # node can lag far behind the node's 200 Hz rounds, so counting messages proves
        # nothing. A closing odometry message one step later with the same pose (no motion)
        # moves the node's stamp past everything: a message with that stamp was computed
        # after every input.
        closing_stamp = sim.stamp + 1.0 / cfg.rate
        last_pose, last_cov = result.inputs.poses[-1], result.inputs.parent_covs[-1]
        result.inputs.poses.append(last_pose.copy())
        result.inputs.parent_covs.append(last_cov.copy())
        if not send_odometry(odometry_message(closing_stamp, last_pose, last_cov), ECHO_TIMEOUT_S):
            unconfirmed["odometry"] += 1
        final = closing_stamp

        def final_round() -> bool:
            with result.lock:
                stamps = list(result.beacon_stamps.values())
            return bool(stamps) and all(st >= final - 1e-6 for st in stamps)

        if not spin_until(final_round, 10.0):
            unconfirmed["final_round"] = 1
        record_history(result, final)
    except KeyboardInterrupt:
        # Ctrl-C (or SIGTERM): stop the estimator, then report what was collected so far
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
    summarize(result, time.monotonic() - started)
    result.summary["unconfirmed"] = dict(unconfirmed)
    result.summary["estimator_counters"] = {k: v for k, v in sorted(node_counters.items()) if v}
    if figure is not None:
        demo_figure(result, figure)
    return result
