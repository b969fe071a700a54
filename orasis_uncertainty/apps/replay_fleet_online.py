"""The online cooperative replay: ``replay DATASET --robots 1,2,3,4,5`` (without --offline).

One fleet node (:class:`~orasis_uncertainty.ros.fleet_node.FleetNode`) per robot, in its
namespace ``/robot<N>``, all in this process and in the ROS domain of the environment
(``ROS_DOMAIN_ID``), exchanging their measurements over DDS on the fleet topic. A feeder node
publishes every robot's stream (``datasets.mrclam_fleet``: the offline replay's measurements,
in their order) on its node's ``odometry`` and ``observations`` topics, at most
:data:`WINDOW` messages ahead of what that node has taken (flow control: the best-effort inputs
drop nothing, whatever the machine's speed), after a handshake on each topic (messages of
frame :data:`HANDSHAKE_FRAME`, refused as ``unknown_frame`` and counted, until the node has
one: a best-effort sample sent before the node's reader matched the writer is lost). At the
end every node releases what it still
holds, the run waits until every node holds every robot's measurements, checks that every
node's map is the same, and evaluates the first robot's node's estimator as the offline replay
evaluates its own (``replay_fleet.fleet_summary_of``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from orasis_uncertainty.apps.replay_fleet import fleet_summary_of
from orasis_uncertainty.datasets.mrclam_fleet import FleetStream, fleet_config
from orasis_uncertainty.estimation.fleet import LandmarkReading, Measurement, Odometry

__all__ = ["STALL_TIMEOUT_S", "WINDOW", "run_fleet_online"]

#: Most messages published to a node ahead of what it has taken.
WINDOW = 4
#: Wall time without progress after which the run gives up [s].
STALL_TIMEOUT_S = 60.0
#: The frame of the messages sent before a node's stream (each refused: unknown_frame).
HANDSHAKE_FRAME = "replay_handshake"
#: How far behind its newest odometry a node releases its inputs in the replay [s]: the
#: feeder is in stamp order, so this only absorbs the two input topics' relative order.
REORDER_DELAY_S = 5.0


def _messages(m: Measurement, odom_frame: str, base_frame: str) -> tuple[str, Any]:
    """(input topic, message) of one of a robot's measurements."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry as OdometryMsg

    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.ros import conversions as conv

    cov36 = np.zeros(36)
    if isinstance(m, Odometry):
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = odom_frame
        conv.seconds_to_stamp(float(m.stamp), msg.header.stamp)
        conv.fill_pose(SE2(*(float(v) for v in m.pose)), msg.pose.pose)
        cov36[conv.FLAT_2D] = np.asarray(m.cov, dtype=float).ravel()
        msg.pose.covariance = cov36
        return "odometry", msg
    block = np.eye(3) * conv.NOT_MEASURED_VARIANCE
    block[:2, :2] = m.cov
    cov36[conv.FLAT_2D] = block.ravel()
    obs = OdometryMsg()
    obs.header.frame_id = base_frame
    conv.seconds_to_stamp(float(m.stamp), obs.header.stamp)
    obs.child_frame_id = m.landmark if isinstance(m, LandmarkReading) else f"robot{m.observed}"
    conv.fill_pose(SE2(float(m.point[0]), float(m.point[1]), 0.0), obs.pose.pose)
    obs.pose.covariance = cov36
    return "observations", obs


def _node_parameters(
    fs: FleetStream,
    robot: int,
    range_bias_sigma: float | None = None,
    odometry_gain_sigma: float | None = None,
) -> list[Any]:
    from rclpy.parameter import Parameter

    config = fleet_config(fs)
    model = config.reading_model
    values: dict[str, Any] = {
        "robot": int(robot),
        "robots": [int(r) for r in fs.robots],
        "start_poses": [float(v) for r in fs.robots for v in config.start_poses[r]],
        "start_variances": [float(v) for v in np.diag(config.start_cov)],
        "gate_probability": float(config.gate_probability),
        "keyframe_period": float(config.keyframe_period),
        "solve_period": float(config.solve_period),
        "reorder_delay": REORDER_DELAY_S,
        # the feeder paces every robot's stream, none drops out: wait for every robot always
        # (no rebuild of the map on a robot the load left silent for a while)
        "silent_after": 0.0,
        "odom_frame": "odom",
        "base_frame": "base_link",
        "range_bias_sigma": 0.0 if range_bias_sigma is None else float(range_bias_sigma),
        "odometry_gain_sigma": 0.0 if odometry_gain_sigma is None else float(odometry_gain_sigma),
    }
    if model is not None:
        values["range_sigma0"] = float(model.range_sigma0)
        values["range_sigma_slope"] = float(model.range_sigma_slope)
        values["bearing_sigma"] = float(model.bearing_sigma)
    return [Parameter(k, value=v) for k, v in values.items()]


def run_fleet_online(
    fs: FleetStream,
    batch_reference: bool = False,
    progress: bool = True,
    range_bias_sigma: float | None = None,
    odometry_gain_sigma: float | None = None,
) -> dict[str, Any]:
    """Replay ``fs`` through one fleet node per robot over DDS; the summary (JSON), with
    ``online_node_difference_m``: the largest landmark distance between two nodes' maps.
    ``range_bias_sigma`` (m): the nodes' ``range_bias_sigma`` (None: no bias state);
    ``odometry_gain_sigma``: the nodes' ``odometry_gain_sigma`` (None: no gain states)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from orasis_uncertainty.ros.fleet_node import FleetNode

    streams = {r: [m for m in fs.measurements if m.robot == r] for r in fs.robots}
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    nodes: dict[int, FleetNode] = {}
    feeder = None
    try:
        for r in fs.robots:
            nodes[r] = FleetNode(
                context=context,
                namespace=f"/robot{r}",
                parameter_overrides=_node_parameters(fs, r, range_bias_sigma, odometry_gain_sigma),
            )
            executor.add_node(nodes[r])
        feeder = rclpy.create_node("fleet_replay_feeder", context=context)
        executor.add_node(feeder)
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry as OdometryMsg

        pubs = {
            r: {
                "odometry": feeder.create_publisher(
                    PoseWithCovarianceStamped, f"/robot{r}/odometry", 10
                ),
                "observations": feeder.create_publisher(OdometryMsg, f"/robot{r}/observations", 10),
            }
            for r in fs.robots
        }
        started = time.monotonic()
        _handshake(executor, nodes, pubs)
        _feed(executor, fs, nodes, streams, pubs, started, progress)
        for node in nodes.values():
            node.flush()

        def holding() -> tuple[bool, int]:  # one read of each node's counts
            counts = [n.fleet.received_by_robot for n in nodes.values()]
            complete = all(c[r] == nodes[r].next_seq for c in counts for r in fs.robots)
            return complete, sum(c[r] for c in counts for r in fs.robots)

        _spin_until(executor, holding, "every node holding every robot's measurements")
        maps = {r: n.fleet.landmark_map() for r, n in nodes.items()}
        first = nodes[fs.robots[0]].fleet
        summary = fleet_summary_of(fs, first, started, batch_reference, "online")
        names, means, _cov = maps[fs.robots[0]]
        diff = 0.0
        for other, (o_names, o_means, _c) in maps.items():
            if o_names != names:
                raise RuntimeError(f"robot {other}'s node has other landmarks: {o_names}")
            if means.size:
                diff = max(diff, float(np.max(np.hypot(*(o_means - means).T))))
        summary["online_node_difference_m"] = diff
        summary["online_traffic"] = {str(r): dict(n.traffic) for r, n in nodes.items()}
        summary["online_refused"] = {str(r): dict(n.refused) for r, n in nodes.items()}
        return summary
    finally:
        executor.shutdown(timeout_sec=1.0)
        for node in nodes.values():
            node.destroy_node()
        if feeder is not None:
            feeder.destroy_node()
        rclpy.try_shutdown(context=context)


def _handshake(executor: Any, nodes: dict[int, Any], pubs: dict[int, dict[str, Any]]) -> None:
    """Publish messages of frame HANDSHAKE_FRAME on every input topic until each node has
    received one (refused by it as unknown_frame): a best-effort sample sent before the
    node's reader has matched the writer is lost, so the stream waits for that."""
    for r, node in nodes.items():
        for topic, key in (("odometry", "odometry_in"), ("observations", "observations_in")):
            deadline = time.monotonic() + STALL_TIMEOUT_S
            m: Measurement
            if topic == "odometry":
                m = Odometry(r, 0, 1.0, np.zeros(3), np.eye(3))
            else:
                m = LandmarkReading(r, 0, 1.0, "handshake", np.zeros(2), np.eye(2))
            msg = _messages(m, HANDSHAKE_FRAME, HANDSHAKE_FRAME)[1]
            while node.traffic[key] == 0:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"online replay: robot {r}'s node never got {topic}")
                pubs[r][topic].publish(msg)
                end = time.monotonic() + 0.05
                while node.traffic[key] == 0 and time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.01)


def _spin_until(executor: Any, state: Callable[[], tuple[bool, int]], what: str) -> None:
    """Spin until ``state()`` (``(done, progress)``: progress a count that grows while the
    nodes work towards done) says done; RuntimeError after STALL_TIMEOUT_S in which the
    count did not grow."""
    done, last = state()
    deadline = time.monotonic() + STALL_TIMEOUT_S
    while not done:
        executor.spin_once(timeout_sec=0.01)
        done, now = state()
        if now > last:
            last, deadline = now, time.monotonic() + STALL_TIMEOUT_S
        elif not done and time.monotonic() > deadline:
            raise RuntimeError(
                f"online replay: no {what} after {STALL_TIMEOUT_S:.0f} s without progress"
            )


def _feed(executor, fs, nodes, streams, pubs, started: float, progress: bool) -> None:
    """Publish every robot's stream to its node, at most WINDOW messages ahead of it."""
    sent = dict.fromkeys(fs.robots, 0)
    total = sum(len(s) for s in streams.values())
    last_progress = last_report = time.monotonic()
    done_before = 0

    def taken(r: int) -> int:  # the stream's messages received (not the handshake's)
        t = nodes[r].traffic
        return t["odometry_in"] + t["observations_in"] - nodes[r].refused["unknown_frame"]

    while True:
        for r in fs.robots:
            while sent[r] < len(streams[r]) and sent[r] - taken(r) < WINDOW:
                topic, msg = _messages(streams[r][sent[r]], "odom", "base_link")
                pubs[r][topic].publish(msg)
                sent[r] += 1
        done = sum(taken(r) for r in fs.robots)
        if done == total:
            return
        now = time.monotonic()
        if done > done_before:
            done_before, last_progress = done, now
        elif now - last_progress > STALL_TIMEOUT_S:
            raise RuntimeError(f"online replay: the nodes took {done} of {total} messages")
        if progress and now - last_report >= 2.0:
            last_report = now
            print(
                f"[replay fleet online] {done}/{total} messages ({100.0 * done / total:.0f} %), "
                f"{now - started:.1f} s",
                file=sys.stderr,
                flush=True,
            )
        executor.spin_once(timeout_sec=0.01)
