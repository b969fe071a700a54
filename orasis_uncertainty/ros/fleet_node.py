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
- syncs on ``sync_topic`` (reliable, volatile): announces every ``announce_period`` the ids
  it holds, asks the announcer of ids it lacks for them, answers the requests addressed to
  it (:mod:`~orasis_uncertainty.estimation.fleet_sync`); a robot with no new measurement for
  ``silent_after`` s is not waited for, and a map made stale by what arrives late is rebuilt
  from the log ``rebuild_delay`` s after the last late arrival;
- keeps its measurement log in ``log_file`` (if set): loaded at start (a bad file: exit code
  2, the file untouched), saved on shutdown and by the ``~/save`` service (std_srvs/Trigger);
- with ``estimator_thread`` (the default), gives every estimator call (adding, applying, the
  periodic solves, rebuilds, sync requests and answers, announcements, beacons) to one worker
  thread, in the order the callbacks queue it, the fleet topic's batches decoded there too:
  the executor thread only parses its own inputs, reads a batch's header (its own batches
  skipped), queues, and publishes batches and /diagnostics (from a snapshot the worker
  refreshes after each job), so a solve does not hold up the fleet topic; the map is the
  same, a function of the measurements only;
- publishes (reliable) ``beacons`` (nav_msgs/Odometry per landmark, in ``world``, the map of
  each periodic solve, stamped with its stamp) and ``/diagnostics`` every
  ``diagnostics_period``.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry as OdometryMsg
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from orasis_uncertainty.estimation.fleet import (
    WORLD_FRAME,
    FleetConfig,
    FleetEstimator,
    FleetInputError,
    FleetLogFull,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_log import load_fleet_log, save_fleet_log
from orasis_uncertainty.estimation.fleet_outbox import FleetOutbox
from orasis_uncertainty.estimation.fleet_sync import SyncPlanner, announcement
from orasis_uncertainty.estimation.fleet_wire import (
    HEADER_SIZE,
    MAGIC,
    WIRE_VERSION,
    SyncMessage,
    WireFormatError,
    canonical,
    decode_batch,
    decode_sync,
    encode_batch,
    encode_sync,
)
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.estimator_outputs import input_qos, reliable_qos
from orasis_uncertainty.ros.stop_signals import (
    begin_shutdown,
    end_shutdown,
    init_ros,
    install_stop_handlers,
    spin_until_stopped,
    stop_requested,
    stopped,
)
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["NODE_NAME", "PARAMETERS", "FleetNode", "fleet_qos", "main", "sync_qos"]

NODE_NAME = "fleet"

#: the GIL switch interval [s] with the worker thread: the executor thread waits at most about
#: this long for the interpreter while the worker computes (Python's default is 5 ms;
#: bench/bench_fleet_scale.py: p99 26 ms at 0.5 ms, 16 ms at 0.1 ms, at other loads: docs/fleet.md)
WORKER_SWITCH_INTERVAL = 1e-4


class _ShortSwitchInterval:
    """Holds the process's GIL switch interval at most WORKER_SWITCH_INTERVAL while any fleet
    node's worker runs, and gives the interval it found back when the last one stops (several
    nodes may share a process: the online replay, the tests)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._users = 0
        self._saved = 0.0

    def acquire(self) -> None:
        with self._lock:
            if self._users == 0:
                self._saved = sys.getswitchinterval()
                sys.setswitchinterval(min(self._saved, WORKER_SWITCH_INTERVAL))
            self._users += 1

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0:
                sys.setswitchinterval(self._saved)


_SWITCH_INTERVAL = _ShortSwitchInterval()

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
    (
        "range_bias_sigma",
        0.0,
        "prior sigma [m] of each robot's camera range bias, a state estimated with the map; "
        "0: no bias state",
    ),
    ("gate_probability", 0.997, "the store's gate on re-observations and robot readings"),
    ("keyframe_period", 10.0, "longest stamp interval between keyframes [s]"),
    ("solve_period", 10.0, "stamp interval between map solves (and beacon publishing) [s]"),
    ("reorder_delay", 0.5, "own inputs are released this far [s] behind the newest odometry"),
    ("fleet_topic", "/fleet/measurements", "the shared topic of every robot's batches"),
    ("fleet_history", 2000, "batches kept per robot for late joiners (transient local)"),
    ("batch_period", 0.2, "wall time between this node's batches [s]"),
    ("max_batch", 500, "most measurements per batch"),
    ("sync_topic", "/fleet/sync", "the shared topic of announcements, sync requests, answers"),
    ("announce_period", 1.0, "wall time between announcements of the ids held [s]"),
    ("sync_retry", 2.0, "ids asked for are not asked for again before this [s]"),
    ("max_sync", 5000, "most ids in one sync request and in its answer"),
    (
        "silent_after",
        10.0,
        "a robot with no new measurement for this long [s] is not waited for; 0: always",
    ),
    ("rebuild_delay", 1.0, "a stale map is rebuilt this long [s] after the last late arrival"),
    (
        "join_wait",
        2.0,
        "own measurements are numbered from the first announcement heard this long [s] after "
        "the start (it tells the ids of this robot the others hold), or alone after 10 times it",
    ),
    ("log_file", "", "the measurement log: loaded at start if it exists, saved on shutdown"),
    ("diagnostics_period", 1.0, "wall time between /diagnostics messages [s]"),
    ("log_throttle_period", 5.0, "at most one refusal log line per reason per period [s]"),
    (
        "estimator_thread",
        True,
        "run the estimator (adding, solves, rebuilds, sync) on a worker thread; false: in the "
        "executor's callbacks",
    ),
)


def fleet_qos(history: int) -> QoSProfile:
    """QoS of the fleet topic: reliable, transient local, keep last ``history`` batches."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(history),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def sync_qos() -> QoSProfile:
    """QoS of the sync topic: reliable, volatile, keep last 200 messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=200,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def _position_block(flat: Any) -> np.ndarray:
    """The (x, y) block of a ROS 36-covariance; InvalidMessage if it is not finite."""
    values = np.asarray(flat, dtype=float)
    if values.shape != (36,) or not np.isfinite(values).all():
        raise conv.InvalidMessage("non_finite", "covariance is not 36 finite values")
    return values[conv.FLAT_2D].reshape(3, 3)


def _batch_sender(data: bytes) -> int | None:
    """The sender of a batch by its header (magic and version checked), None if the header
    is not one (the full check is the decoder's)."""
    if len(data) < HEADER_SIZE or data[:2] != MAGIC or data[2] != WIRE_VERSION:
        return None
    return int(struct.unpack_from("<H", data, 4)[0])


class _LockedEstimator:
    """The node's estimator seen from other threads: every attribute read and every call
    holds the node's estimator lock (so it waits for the worker's current job)."""

    def __init__(self, est: FleetEstimator, lock: threading.RLock) -> None:
        object.__setattr__(self, "_est", est)
        object.__setattr__(self, "_lock", lock)

    def __getattr__(self, name: str) -> Any:
        est, lock = self._est, self._lock
        with lock:
            value = getattr(est, name)
        if not callable(value):
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            with lock:
                return value(*args, **kwargs)

        return call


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
        config = FleetConfig(
            robots=robots,
            start_poses={r: starts[3 * i : 3 * i + 3] for i, r in enumerate(robots)},
            start_cov=np.diag(np.asarray(p("start_variances"), dtype=float)),
            reading_model=model,
            gate_probability=float(p("gate_probability")),
            keyframe_period=float(p("keyframe_period")),
            solve_period=float(p("solve_period")),
            keep_solved_map=True,
            range_bias_sigma=float(p("range_bias_sigma")) or None,
        )
        self.log_file = str(p("log_file"))
        #: the estimator: used only under ``_lock`` (by the worker's jobs, or inline)
        self._est = self._load_log(config)
        self._init_locks()
        self.outbox = FleetOutbox(float(p("reorder_delay")))
        self.odom_frame = str(p("odom_frame"))
        self.base_frame = str(p("base_frame"))
        self._max_batch = int(p("max_batch"))
        self._throttle = float(p("log_throttle_period"))
        self._next_seq = self._est.next_seq(self.robot)
        last_own = self._est.measurement(self.robot, self._next_seq - 1)
        if last_own is not None:  # restarted from the log: its stream goes on after that
            self.outbox.released_until = float(last_own.stamp)
        self._unsent: list[Measurement] = []
        self._published_solve: tuple[int, float] | None = None
        self._started = time.monotonic()
        self._joined = False
        self._join_wait = float(p("join_wait"))
        self._heard_announcement = False
        self._announced_next = 0  # one past the highest id of this robot others announced
        self._silent_after = float(p("silent_after"))
        self._rebuild_delay = float(p("rebuild_delay"))
        self._last_heard = dict.fromkeys(robots, self._started)
        self._last_late = self._started
        self.sync = SyncPlanner(
            self.robot, int(p("max_sync")), float(p("sync_retry")), self._max_batch
        )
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
        sync_topic = str(p("sync_topic"))
        self._pub_sync = self.create_publisher(UInt8MultiArray, sync_topic, sync_qos())
        self.create_subscription(
            UInt8MultiArray, sync_topic, self._guard(self._on_sync), sync_qos()
        )
        self.create_service(Trigger, "~/save", self._on_save)
        self._pub_beacons = self.create_publisher(OdometryMsg, "beacons", reliable_qos(100))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))
        self.create_timer(float(p("batch_period")), self._guard(lambda: self._send()))
        self.create_timer(float(p("diagnostics_period")), self._publish_diagnostics)
        self.create_timer(float(p("announce_period")), self._guard(self._announce))
        self.create_timer(0.1, self._guard(self._queue_housekeeping))
        self._start_worker(bool(p("estimator_thread")))
        self.get_logger().info(f"fleet node of robot {self.robot} ready, fleet {list(robots)}")

    def _init_locks(self) -> None:
        self._lock = threading.RLock()
        #: the estimator for other threads (tests, tools): each access under the lock
        locked: Any = _LockedEstimator(self._est, self._lock)
        self.fleet: FleetEstimator = locked
        self._outbox_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._refuse_lock = threading.Lock()
        self._jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._housekeeping_queued = threading.Event()
        self._worker: threading.Thread | None = None
        self._fleet_values: dict[str, str] = {}

    @property
    def next_seq(self) -> int:
        """The sequence number of this robot's next measurement (so many have been sent or
        are queued to be)."""
        return self._next_seq

    def param(self, name: str) -> Any:
        return self.get_parameter(name).value

    # -- the estimator's thread ------------------------------------------------------------

    def _submit(self, job: Callable[[], None]) -> None:
        """Run ``job`` (estimator work) on the worker, after the jobs queued before it; inline
        under the lock without a worker (``estimator_thread`` false, or after it stopped)."""
        if self._worker is not None:
            self._jobs.put(job)
        else:
            self._run(job)

    def _run(self, job: Callable[[], None]) -> None:
        """One job under the estimator lock; an exception is counted as internal_error; the
        diagnostics snapshot is refreshed after it."""
        with self._lock:
            try:
                job()
            except Exception as exc:  # keep running; counted and logged
                self._refuse("internal_error", f"{type(exc).__name__}: {exc}")
            self._refresh_values()

    def _work(self) -> None:
        """The worker: run the queued jobs in order until the stop mark (None)."""
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._run(job)

    def _call(self, job: Callable[[], Any]) -> Any:
        """Run ``job`` after every job queued before it, and wait for it: its value (its
        exception raised here)."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def run() -> None:
            try:
                box["value"] = job()
            except BaseException as exc:  # raised in the caller's thread
                box["error"] = exc
            finally:
                done.set()

        self._submit(run)
        done.wait()
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def _start_worker(self, threaded: bool) -> None:
        """The first diagnostics snapshot; the worker thread if ``threaded``."""
        self._refresh_values()
        if not threaded:
            return
        _SWITCH_INTERVAL.acquire()
        self._worker = threading.Thread(
            target=self._work, name=f"fleet{self.robot}_estimator", daemon=True
        )
        self._worker.start()

    def stop_worker(self) -> None:
        """Run every queued job, then stop the worker (the estimator is used inline after)."""
        worker, self._worker = self._worker, None
        if worker is not None:
            self._jobs.put(None)
            worker.join()
            _SWITCH_INTERVAL.release()

    def destroy_node(self) -> None:
        self.stop_worker()
        super().destroy_node()

    # -- the log file ----------------------------------------------------------------------

    def _load_log(self, config: FleetConfig) -> FleetEstimator:
        """The estimator, from ``log_file`` if it exists (ValueError if it is refused or
        cannot be read: the node does not start, the file is left as it is)."""
        if not self.log_file:
            return FleetEstimator(config)
        tmp = self.log_file + ".tmp"
        if os.path.isfile(tmp):  # a save cut short: the file itself is the last whole one
            os.remove(tmp)
        if not os.path.exists(self.log_file):
            return FleetEstimator(config)
        try:
            est = load_fleet_log(self.log_file, config)
        except OSError as exc:
            raise ValueError(f"log_file {self.log_file}: {exc}") from None
        self.get_logger().info(
            f"loaded {est.log_size} measurements from {self.log_file} ({est.rebuilds} rebuilds)"
        )
        return est

    def save_log(self) -> int:
        """Write the measurement log to ``log_file``; the bytes written (OSError if it
        cannot be written, ValueError without a log_file)."""
        if not self.log_file:
            raise ValueError("log_file is not set")
        return save_fleet_log(self.log_file, self._est)

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Save the log as it is once the jobs queued before the request have run (the
        executor waits for them: the one call that does)."""

        def save() -> tuple[int, int]:
            return self.save_log(), self._est.log_size

        try:
            size, held = self._call(save) if self._worker is not None else save()
        except (OSError, ValueError) as exc:
            response.success = False
            response.message = f"save failed: {exc}"
            return response
        response.success = True
        response.message = f"saved {held} measurements ({size} bytes)"
        return response

    def save_on_shutdown(self) -> bool:
        """Release the held own inputs into the log and save it (if log_file is set); called
        after the executor has stopped. False (and one line on stderr) if the save failed."""
        self.stop_worker()
        if not self.log_file:
            return True
        with self._lock:
            self._join()
            self._release(flush=True, send=False)
        try:
            with self._lock:
                self.save_log()
        except OSError as exc:
            print(f"fleet_node: saving {self.log_file} failed: {exc}", file=sys.stderr)
            return False
        return True

    # -- refusals --------------------------------------------------------------------------

    def _refuse(self, reason: str, detail: str) -> None:
        """Count a refusal and log it, at most once per log_throttle_period per reason."""
        with self._refuse_lock:
            self.refused[reason] += 1
            so_far = self.refused[reason]
            now = time.monotonic()
            last = self._last_log.get(reason)
            log = last is None or now - last >= self._throttle
            if log:
                self._last_log[reason] = now
        if log:
            self.get_logger().warning(f"refused: {reason}: {detail} ({so_far} so far)")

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
        with self._outbox_lock:
            pushed = self.outbox.push(m)
        if not pushed:
            return self._refuse("late", f"stamp {m.stamp} is behind the released stream")
        if self._joined:
            self._submit(lambda: self._release(flush=False))

    def _join(self) -> None:
        """Start numbering own measurements: after the ids of this robot held here and those
        the others announced (a node restarted without its whole log goes on after them)."""
        if self._joined:
            return
        self._joined = True
        self._next_seq = max(self._next_seq, self._est.next_seq(self.robot), self._announced_next)
        self.get_logger().info(f"robot {self.robot} numbers its measurements from {self._next_seq}")

    def _release(self, flush: bool, send: bool = True) -> None:
        """Number the due own measurements, apply the accepted ones, queue them to send."""
        if not self._joined:
            return
        with self._outbox_lock:
            due = self.outbox.release(flush=flush)
        for m in due:
            numbered = canonical(dataclasses.replace(m, seq=self._next_seq))
            try:
                self._est.add(numbered, apply=False)
            except FleetInputError as exc:
                self._refuse("bad_input", str(exc))
                continue
            self._next_seq += 1
            if send:
                with self._send_lock:
                    self._unsent.append(numbered)
        self._last_heard[self.robot] = time.monotonic()
        self._apply()

    def flush(self) -> None:
        """Release every held own input and send it now (the end of a run); returns once the
        estimator has taken them (after every job queued before)."""

        def release() -> None:
            self._join()
            self._release(flush=True)

        if self._worker is not None:
            self._call(release)
        else:
            self._run(release)
        self._send()

    def _send(self) -> None:
        while True:
            with self._send_lock:
                if not self._unsent:
                    return
                chunk = self._unsent[: self._max_batch]
                self._unsent = self._unsent[self._max_batch :]
            msg = UInt8MultiArray()
            msg.data = encode_batch(self.robot, chunk)
            self._pub_fleet.publish(msg)
            self.traffic["batches_sent"] += 1
            self.traffic["bytes_sent"] += len(msg.data)

    # -- the others' batches ---------------------------------------------------------------

    def _on_batch(self, msg: UInt8MultiArray) -> None:
        """Skip this node's own batches (by their header); queue the others' for the worker,
        which decodes them (a decode costs about 0.4 ms of Python per batch)."""
        data = bytes(msg.data)
        if _batch_sender(data) == self.robot:
            self.traffic["own_batches"] += 1  # our own publication, already applied
            return
        self._submit(lambda: self._take_batch(data))

    def _take_batch(self, data: bytes) -> None:
        """Decode a batch of the fleet topic and ingest it (a worker job)."""
        try:
            sender, measurements = decode_batch(data)
        except WireFormatError as exc:
            self.traffic["batches_refused"] += 1
            return self._refuse(f"wire_{exc.reason}", exc.detail)
        if sender == self.robot:
            self.traffic["own_batches"] += 1
            return
        self.traffic["batches_received"] += 1
        self.traffic["bytes_received"] += len(data)
        self._ingest(sender, measurements)

    def _ingest(self, sender: int, measurements: Sequence[Measurement]) -> None:
        """Give decoded measurements to the estimator, then apply what is due."""
        late = self._est.late_arrivals
        now = time.monotonic()
        heard = set()
        for m in measurements:
            try:
                if self._est.add(m, apply=False):
                    heard.add(int(m.robot))
            except FleetLogFull as exc:
                self._refuse("log_full", str(exc))
            except FleetInputError as exc:
                self._refuse("bad_measurement", f"robot {sender}: {exc}")
        for r in heard:
            self._last_heard[r] = now
        back = heard - self._est.waiting
        if back and self._silent_after > 0:  # a silent robot is back: wait for it again
            self._est.set_waiting(self._est.waiting | back)
        if self._est.late_arrivals != late:
            self._last_late = now
        self._apply()

    def _apply(self) -> None:
        """Apply what the watermark allows (a stale map waits for its rebuild)."""
        self._est.apply_due(rebuild=False)
        self._after_update()

    # -- sync ------------------------------------------------------------------------------

    def _publish_sync(self, message: SyncMessage) -> None:
        msg = UInt8MultiArray()
        msg.data = encode_sync(message)
        self._pub_sync.publish(msg)
        self.traffic[f"sync_{message.kind}s_sent"] += 1
        self.traffic["sync_bytes_sent"] += len(msg.data)

    def _announce(self) -> None:
        self._submit(lambda: self._publish_sync(announcement(self._est, self.robot)))

    def _on_sync(self, msg: UInt8MultiArray) -> None:
        data = bytes(msg.data)
        try:
            message = decode_sync(data)
            if message.kind == "answer":
                if message.sender == self.robot:
                    return  # our own answer coming back
                sender, measurements = decode_batch(message.batch)
        except WireFormatError as exc:
            self.traffic["sync_refused"] += 1
            return self._refuse(f"sync_{exc.reason}", exc.detail)
        if message.sender == self.robot:
            return  # our own announcement or request
        self.traffic["sync_bytes_received"] += len(data)
        if message.kind == "answer":
            self.traffic["sync_answers_received"] += 1
            return self._submit(lambda: self._ingest(sender, measurements))
        if message.kind == "announce":
            self._heard_announcement = True
            for robot, _first, last in message.ranges:
                if robot == self.robot:
                    self._announced_next = max(self._announced_next, last + 1)
            self._submit(lambda: self._ask_for(message))
            return
        self._submit(lambda: self._answer(message))

    def _ask_for(self, announced: SyncMessage) -> None:
        """Request what an announcement tells that this node lacks (a worker job)."""
        request = self.sync.wanted(self._est, announced, time.monotonic())
        if request is not None:
            self._publish_sync(request)

    def _answer(self, request: SyncMessage) -> None:
        """Answer a sync request addressed to this node (a worker job)."""
        for answer in self.sync.answer(self._est, request):
            self._publish_sync(answer)

    def _queue_housekeeping(self) -> None:
        """Queue one housekeeping job (not another while one waits)."""
        if self._worker is None:
            return self._run(self._housekeeping)
        if self._housekeeping_queued.is_set():
            return
        self._housekeeping_queued.set()

        def run() -> None:
            self._housekeeping_queued.clear()
            self._housekeeping()

        self._jobs.put(run)

    def _housekeeping(self) -> None:
        """Join (see join_wait); leave silent robots out of the watermark; rebuild a stale
        map rebuild_delay after the last late arrival."""
        now = time.monotonic()
        waited = now - self._started
        if not self._joined and (
            (waited >= self._join_wait and self._heard_announcement)
            or waited >= 10.0 * self._join_wait
        ):
            self._join()
            self._release(flush=False)
        if self._silent_after > 0:
            waiting = {self.robot} | {
                r for r, t in self._last_heard.items() if now - t < self._silent_after
            }
            if waiting != set(self._est.waiting):
                gone = sorted(set(self._est.waiting) - waiting)
                if gone:
                    self.get_logger().info(f"not waiting for silent robots {gone}")
                self._est.set_waiting(waiting)
                self._apply()
        if self._est.stale and now - self._last_late >= self._rebuild_delay:
            self._est.rebuild()
            self._after_update()

    # -- outputs ---------------------------------------------------------------------------

    def _after_update(self) -> None:
        """Publish the map of a periodic solve not published yet."""
        solved = self._est.solved_map
        if solved is None or (self._est.rebuilds, solved[0]) == self._published_solve:
            return
        stamp, names, means, cov = solved
        self._published_solve = (self._est.rebuilds, stamp)
        for k, name in enumerate(names):
            info = np.zeros((3, 3))
            info[:2, :2] = np.linalg.inv(cov[k])
            mean = SE2(float(means[k][0]), float(means[k][1]), 0.0)
            ut = UncertainTransform.from_information(mean, info)
            msg = OdometryMsg()
            conv.fill_odometry(msg, WORLD_FRAME, name, stamp, ut)
            self._pub_beacons.publish(msg)

    def _refresh_values(self) -> None:
        """Snapshot the estimator's diagnostics (under the lock, after each job)."""
        counts = self._est.counts()
        values = {f"accepted_{k}": str(v) for k, v in counts["accepted"].items()}
        values.update({f"rejected_{k}": str(v) for k, v in counts["rejected"].items()})
        values["duplicates"] = str(counts["duplicates"])
        values["solves"] = str(counts["solves"])
        values["pending"] = str(counts["pending"])
        values["log_size"] = str(self._est.log_size)
        values["rebuilds"] = str(self._est.rebuilds)
        values["late_arrivals"] = str(self._est.late_arrivals)
        values["stale"] = str(self._est.stale).lower()
        values["waiting_for"] = ",".join(str(r) for r in sorted(self._est.waiting))
        values["landmarks"] = str(len(self._est.landmarks))
        self._fleet_values = values

    def diagnostics_values(self) -> dict[str, str]:
        """The /diagnostics values: the estimator's as of its last job, the node's now."""
        with self._refuse_lock:
            refused = dict(self.refused)
        fleet = self._fleet_values
        values = {k: v for k, v in fleet.items() if k.startswith(("accepted_", "rejected_"))}
        values.update({f"refused_{k}": str(v) for k, v in sorted(refused.items())})
        values.update({k: str(v) for k, v in sorted(self.traffic.items())})
        values["refused_total"] = str(sum(refused.values()))
        for key in ("duplicates", "solves", "pending"):
            values[key] = fleet[key]
        values["held"] = str(len(self.outbox))
        values["next_seq"] = str(self._next_seq)
        for key in ("log_size", "rebuilds", "late_arrivals", "stale", "waiting_for", "landmarks"):
            values[key] = fleet[key]
        return values

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: fleet robot {self.robot}"
        status.hardware_id = f"robot{self.robot}"
        values = self.diagnostics_values()
        refused = int(values["refused_total"])
        status.level = DiagnosticStatus.WARN if refused else DiagnosticStatus.OK
        status.message = f"{refused} refused" if refused else "ok"
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self._pub_diag.publish(msg)


def main(args: Sequence[str] | None = None) -> int:
    """Run one fleet node until SIGINT/SIGTERM (at any moment, :mod:`.stop_signals`: exit 0;
    1 if saving the log failed); 2 for bad parameters or a refused log file."""
    install_stop_handlers()
    argv = list(args) if args is not None else list(sys.argv)
    if "-h" in argv or "--help" in argv:
        print(__doc__)
        for name, default, meaning in PARAMETERS:
            print(f"  {name} (default {default!r}): {meaning}")
        return 0
    if not init_ros("fleet_node", argv):
        return 2
    node = None
    executor = None
    code = 0
    try:
        if not stop_requested():
            # The executor first: a signal that lands while the node is being built then
            # only interrupts the node's construction (handled below as a clean stop).
            executor = SingleThreadedExecutor()
            node = FleetNode()
            executor.add_node(node)
            spin_until_stopped(executor)
    except ValueError as exc:
        if not stopped():
            print(f"fleet_node: {exc}", file=sys.stderr)
            code = 2
    except Exception:
        if not stopped():  # else the context went away under the node's construction
            raise
    finally:
        begin_shutdown()  # a second signal must not cut the save short
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            if not node.save_on_shutdown():
                code = 1
            node.destroy_node()
        end_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
