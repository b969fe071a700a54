"""The fleet node (``python -m orasis_uncertainty.ros.fleet_node --ros-args -r __ns:=/robot1
-p robot:=1 -p robots:=[1,2] -p start_poses:=[...]``): one per robot, each in its own
namespace, all sharing one relative map over one fleet topic.

The node only translates; every decision is :class:`~orasis_uncertainty.estimation.fleet.
FleetEstimator`'s (docs/fleet.md):

- subscribes ``odometry`` (geometry_msgs/PoseWithCovarianceStamped, base_frame in
  odom_frame, cumulative covariance; all zeros is read as exact) and ``observations``
  (nav_msgs/Odometry from base_frame: child ``robot<N>`` is a reading of robot N, any other
  child a landmark; the position and its 2 x 2 covariance are used), best effort, depth 50
  (the estimator node's inputs);
- holds its own inputs in a :class:`~orasis_uncertainty.estimation.fleet_outbox.FleetOutbox`
  (``reorder_delay``), numbers what it releases ``(robot, 0, 1, ...)``, gives each to its own
  estimator in the wire's form, and publishes the accepted ones every ``batch_period`` as
  batches (:mod:`~orasis_uncertainty.estimation.fleet_wire`, in a std_msgs/UInt8MultiArray)
  on ``fleet_topic``: reliable, transient local, keep last ``fleet_history`` batches, so a
  node that joins late receives the last ``fleet_history`` batches of every robot;
- ingests the other robots' batches from ``fleet_topic`` (a repeated id is a duplicate and
  changes nothing; a batch that does not decode and a measurement the estimator refuses are
  refused: counted by reason in /diagnostics and logged at most once per
  ``log_throttle_period`` per reason);
- publishes (reliable) ``beacons`` (nav_msgs/Odometry per landmark, in ``world``, the map of
  each periodic solve, stamped with its stamp) and ``/diagnostics`` every
  ``diagnostics_period``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry as OdometryMsg
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray

from orasis_uncertainty.estimation.fleet import (
    WORLD_FRAME,
    FleetConfig,
    FleetEstimator,
    FleetInputError,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_outbox import FleetOutbox
from orasis_uncertainty.estimation.fleet_wire import (
    WireFormatError,
    canonical,
    decode_batch,
    encode_batch,
)
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.estimator_outputs import input_qos, reliable_qos
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["NODE_NAME", "PARAMETERS", "FleetNode", "fleet_qos", "main"]

NODE_NAME = "fleet"

#: (name, default, meaning): every parameter of the node.
PARAMETERS: tuple[tuple[str, Any, str], ...] = (
    ("robot", 0, "this node's robot number (a member of robots)"),
    ("robots", [0], "every robot of the fleet"),
    ("start_poses", [0.0, 0.0, 0.0], "x, y [m], theta [rad] per robot of robots: its odom frame"),
    (
        "start_variances",
        [1e-9, 1e-9, 1e-9],
        "x, y, theta variance of every start pose [m^2, rad^2]",
    ),
    ("odom_frame", "odom", "frame_id of the odometry"),
    ("base_frame", "base_link", "child of the odometry, frame_id of the observations"),
    ("range_sigma0", 0.0, "reading model: range sigma at 0 m [m]; 0: the readings' covariance"),
    ("range_sigma_slope", 0.0, "reading model: range sigma per m of range"),
    ("bearing_sigma", 0.0, "reading model: bearing sigma [rad]"),
    ("gate_probability", 0.997, "the store's gate on re-observations and robot readings"),
    ("keyframe_period", 10.0, "longest stamp interval between keyframes [s]"),
    ("solve_period", 10.0, "stamp interval between map solves (and beacon publishing) [s]"),
    ("reorder_delay", 0.5, "own inputs are released this far [s] behind the newest odometry"),
    ("fleet_topic", "/fleet/measurements", "the shared topic of every robot's batches"),
    ("fleet_history", 2000, "batches kept per robot for late joiners (transient local)"),
    ("batch_period", 0.2, "wall time between this node's batches [s]"),
    ("max_batch", 500, "most measurements per batch"),
    ("diagnostics_period", 1.0, "wall time between /diagnostics messages [s]"),
    ("log_throttle_period", 5.0, "at most one refusal log line per reason per period [s]"),
)


def fleet_qos(history: int) -> QoSProfile:
    """QoS of the fleet topic: reliable, transient local, keep last ``history`` batches."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(history),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def _position_block(flat: Any) -> np.ndarray:
    """The (x, y) block of a ROS 36-covariance; InvalidMessage if it is not finite."""
    values = np.asarray(flat, dtype=float)
    if values.shape != (36,) or not np.isfinite(values).all():
        raise conv.InvalidMessage("non_finite", "covariance is not 36 finite values")
    return values[conv.FLAT_2D].reshape(3, 3)


class FleetNode(Node):
    """Translates one robot's topics and the fleet topic into FleetEstimator calls."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, default, meaning in PARAMETERS:
            self.declare_parameter(
                name, default, ParameterDescriptor(name=name, description=meaning, read_only=True)
            )
        p = self.param
        self.robot = int(p("robot"))
        robots = tuple(int(r) for r in p("robots"))
        if self.robot not in robots:
            raise ValueError(f"robot {self.robot} is not one of robots {list(robots)}")
        starts = np.asarray(p("start_poses"), dtype=float)
        if starts.shape != (3 * len(robots),):
            raise ValueError(f"start_poses: need 3 values per robot ({3 * len(robots)})")
        model = None
        if float(p("range_sigma0")) > 0.0:
            model = RangeBearingModel(
                float(p("range_sigma0")), float(p("range_sigma_slope")), float(p("bearing_sigma"))
            )
        self.fleet = FleetEstimator(
            FleetConfig(
                robots=robots,
                start_poses={r: starts[3 * i : 3 * i + 3] for i, r in enumerate(robots)},
                start_cov=np.diag(np.asarray(p("start_variances"), dtype=float)),
                reading_model=model,
                gate_probability=float(p("gate_probability")),
                keyframe_period=float(p("keyframe_period")),
                solve_period=float(p("solve_period")),
                keep_solved_map=True,
            )
        )
        self.outbox = FleetOutbox(float(p("reorder_delay")))
        self.odom_frame = str(p("odom_frame"))
        self.base_frame = str(p("base_frame"))
        self._max_batch = int(p("max_batch"))
        self._throttle = float(p("log_throttle_period"))
        self._next_seq = 0
        self._unsent: list[Measurement] = []
        self._published_solve: float | None = None
        self.refused: Counter[str] = Counter()
        self.traffic: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        sensor = input_qos()
        self.create_subscription(
            PoseWithCovarianceStamped, "odometry", self._guard(self._on_odometry), sensor
        )
        self.create_subscription(
            OdometryMsg, "observations", self._guard(self._on_observation), sensor
        )
        qos = fleet_qos(int(p("fleet_history")))
        topic = str(p("fleet_topic"))
        self._pub_fleet = self.create_publisher(UInt8MultiArray, topic, qos)
        self.create_subscription(UInt8MultiArray, topic, self._guard(self._on_batch), qos)
        self._pub_beacons = self.create_publisher(OdometryMsg, "beacons", reliable_qos(100))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))
        self.create_timer(float(p("batch_period")), self._guard(lambda: self._send()))
        self.create_timer(float(p("diagnostics_period")), self._publish_diagnostics)
        self.get_logger().info(f"fleet node of robot {self.robot} ready, fleet {list(robots)}")

    @property
    def next_seq(self) -> int:
        """The sequence number of this robot's next measurement (so many have been sent or
        are queued to be)."""
        return self._next_seq

    def param(self, name: str) -> Any:
        return self.get_parameter(name).value

    # -- refusals --------------------------------------------------------------------------

    def _refuse(self, reason: str, detail: str) -> None:
        """Count a refusal and log it, at most once per log_throttle_period per reason."""
        self.refused[reason] += 1
        now = time.monotonic()
        last = self._last_log.get(reason)
        if last is None or now - last >= self._throttle:
            self._last_log[reason] = now
            self.get_logger().warning(
                f"refused: {reason}: {detail} ({self.refused[reason]} so far)"
            )

    def _guard(self, callback: Callable[..., None]) -> Callable[..., None]:
        """A callback that cannot stop the node: an unexpected exception (a bug; bad input is
        refused by reason) is counted as internal_error and logged."""

        def run(*args: Any) -> None:
            try:
                callback(*args)
            except Exception as exc:  # keep running; counted and logged
                self._refuse("internal_error", f"{type(exc).__name__}: {exc}")

        return run

    # -- own inputs ------------------------------------------------------------------------

    def _on_odometry(self, msg: PoseWithCovarianceStamped) -> None:
        self.traffic["odometry_in"] += 1
        if msg.header.frame_id != self.odom_frame:
            return self._refuse("unknown_frame", f"odometry in {msg.header.frame_id!r}")
        try:
            stamp = conv.stamp_to_seconds(msg.header.stamp)
            pose = conv.parse_pose(msg.pose.pose, 2)
            cov = _position_block(msg.pose.covariance)
        except conv.InvalidMessage as exc:
            return self._refuse(exc.reason, exc.detail)
        self._own(Odometry(self.robot, 0, stamp, np.array([pose.x, pose.y, pose.theta]), cov))

    def _on_observation(self, msg: OdometryMsg) -> None:
        self.traffic["observations_in"] += 1
        if msg.header.frame_id != self.base_frame:
            return self._refuse("unknown_frame", f"observation from {msg.header.frame_id!r}")
        try:
            stamp = conv.stamp_to_seconds(msg.header.stamp)
            point = msg.pose.pose.position
            xy = np.array([point.x, point.y])
            cov = _position_block(msg.pose.covariance)[:2, :2].copy()
        except conv.InvalidMessage as exc:
            return self._refuse(exc.reason, exc.detail)
        child = msg.child_frame_id
        number = child[len("robot") :]
        m: Measurement
        if child.startswith("robot") and number.isdigit():
            m = RobotReading(self.robot, 0, stamp, int(number), xy, cov)
        else:
            m = LandmarkReading(self.robot, 0, stamp, child, xy, cov)
        self._own(m)

    def _own(self, m: Measurement) -> None:
        if not self.outbox.push(m):
            return self._refuse("late", f"stamp {m.stamp} is behind the released stream")
        self._release(flush=False)

    def _release(self, flush: bool) -> None:
        """Number the due own measurements, apply the accepted ones, queue them to send."""
        for m in self.outbox.release(flush=flush):
            numbered = canonical(dataclasses.replace(m, seq=self._next_seq))
            try:
                self.fleet.add(numbered)
            except FleetInputError as exc:
                self._refuse("bad_input", str(exc))
                continue
            self._next_seq += 1
            self._unsent.append(numbered)
        self._after_update()

    def flush(self) -> None:
        """Release every held own input and send it now (the end of a run)."""
        self._release(flush=True)
        self._send()

    def _send(self) -> None:
        while self._unsent:
            chunk, self._unsent = self._unsent[: self._max_batch], self._unsent[self._max_batch :]
            msg = UInt8MultiArray()
            msg.data = encode_batch(self.robot, chunk)
            self._pub_fleet.publish(msg)
            self.traffic["batches_sent"] += 1
            self.traffic["bytes_sent"] += len(msg.data)

    # -- the others' batches ---------------------------------------------------------------

    def _on_batch(self, msg: UInt8MultiArray) -> None:
        data = bytes(msg.data)
        try:
            sender, measurements = decode_batch(data)
        except WireFormatError as exc:
            self.traffic["batches_refused"] += 1
            return self._refuse(f"wire_{exc.reason}", exc.detail)
        if sender == self.robot:
            self.traffic["own_batches"] += 1  # our own publication, already applied
            return
        self.traffic["batches_received"] += 1
        self.traffic["bytes_received"] += len(data)
        for m in measurements:
            try:
                self.fleet.add(m)
            except FleetInputError as exc:
                self._refuse("bad_measurement", f"robot {sender}: {exc}")
        self._after_update()

    # -- outputs ---------------------------------------------------------------------------

    def _after_update(self) -> None:
        """Publish the map of a periodic solve not published yet."""
        solved = self.fleet.solved_map
        if solved is None or solved[0] == self._published_solve:
            return
        stamp, names, means, cov = solved
        self._published_solve = stamp
        for k, name in enumerate(names):
            info = np.zeros((3, 3))
            info[:2, :2] = np.linalg.inv(cov[k])
            mean = SE2(float(means[k][0]), float(means[k][1]), 0.0)
            ut = UncertainTransform.from_information(mean, info)
            msg = OdometryMsg()
            conv.fill_odometry(msg, WORLD_FRAME, name, stamp, ut)
            self._pub_beacons.publish(msg)

    def diagnostics_values(self) -> dict[str, str]:
        counts = self.fleet.counts()
        values = {f"accepted_{k}": str(v) for k, v in counts["accepted"].items()}
        values.update({f"rejected_{k}": str(v) for k, v in counts["rejected"].items()})
        values.update({f"refused_{k}": str(v) for k, v in sorted(self.refused.items())})
        values.update({k: str(v) for k, v in sorted(self.traffic.items())})
        values["refused_total"] = str(sum(self.refused.values()))
        values["duplicates"] = str(counts["duplicates"])
        values["solves"] = str(counts["solves"])
        values["pending"] = str(counts["pending"])
        values["held"] = str(len(self.outbox))
        values["next_seq"] = str(self._next_seq)
        values["landmarks"] = str(len(self.fleet.landmarks))
        return values

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: fleet robot {self.robot}"
        status.hardware_id = f"robot{self.robot}"
        status.level = DiagnosticStatus.WARN if self.refused else DiagnosticStatus.OK
        status.message = f"{sum(self.refused.values())} refused" if self.refused else "ok"
        status.values = [KeyValue(key=k, value=v) for k, v in self.diagnostics_values().items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self._pub_diag.publish(msg)


def main(args: Sequence[str] | None = None) -> int:
    """Run one fleet node until SIGINT/SIGTERM (exit 0); 2 for bad parameters."""
    argv = list(args) if args is not None else list(sys.argv)
    if "-h" in argv or "--help" in argv:
        print(__doc__)
        for name, default, meaning in PARAMETERS:
            print(f"  {name} (default {default!r}): {meaning}")
        return 0
    rclpy.init(args=argv)
    node = None
    code = 0
    try:
        node = FleetNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        print(f"fleet_node: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
