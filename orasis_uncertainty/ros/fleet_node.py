"""The fleet node (``ros2 run orasis_uncertainty fleet_node --ros-args -r __ns:=/robot1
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
- with ``estimator_process`` (the default), runs its estimator
  (:class:`~orasis_uncertainty.estimation.fleet_engine.FleetEngine`: adding, applying, the
  periodic solves, rebuilds, sync, announcements, the decoding of batches) in a child process
  (spawn), fed over a pipe in the order the callbacks queue: the executor's process only
  parses its own inputs, reads a batch's header (its own batches skipped), forwards, and
  publishes what the child hands back (batches, sync messages, beacons, /diagnostics from the
  child's snapshot), so it never waits for the estimator's interpreter. The child ignores
  SIGINT and SIGTERM (the node saves through it, then stops it) and ends when its pipe closes
  (the node gone); if it ends on its own, the node logs it and exits with code 3. Without it,
  ``estimator_thread`` (true) runs the same engine on a worker thread, false in the callbacks;
  the map is the same in every mode, a function of the measurements only;
- publishes (reliable) ``beacons`` (nav_msgs/Odometry per landmark, in ``world``, the map of
  each periodic solve, stamped with its stamp) and ``/diagnostics`` every
  ``diagnostics_period``.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import multiprocessing
import pickle
import queue
import signal
import struct
import sys
import threading
import time
import weakref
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
    CHECKPOINT_PERIOD,
    MAX_CHECKPOINTS,
    MAX_LOG,
    WORLD_FRAME,
    FleetConfig,
    FleetEstimator,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_engine import (
    HOUSEKEEPING_PERIOD,
    EngineSettings,
    FleetEngine,
    batch_scheduling,
    serve,
)
from orasis_uncertainty.estimation.fleet_wire import (
    HEADER_SIZE,
    MAGIC,
    WIRE_VERSION,
    encode_records,
)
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

__all__ = [
    "ESTIMATOR_DIED",
    "NODE_NAME",
    "PARAMETERS",
    "EstimatorGone",
    "FleetNode",
    "fleet_qos",
    "main",
    "sync_qos",
]

NODE_NAME = "fleet"

#: the exit code of a node whose estimator process ended on its own (the log file keeps its
#: last save; the node is restarted from it by whoever runs it)
ESTIMATOR_DIED = 3

#: the longest wait [s] for the estimator process to start and load the log file
PROCESS_START_TIMEOUT = 300.0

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
    (
        "odometry_gain_sigma",
        0.0,
        "prior sigma (dimensionless) of each robot's yaw-rate gain and speed gain, states "
        "estimated with the map; 0: no gain states",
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
        "checkpoint_period",
        CHECKPOINT_PERIOD,
        "stamp interval [s] between checkpoints of the map, from which a rebuild starts "
        "(the newest before its late arrivals); 0: none, a rebuild replays the whole log",
    ),
    ("max_checkpoints", MAX_CHECKPOINTS, "checkpoints kept (each a copy of the map)"),
    (
        "max_log",
        MAX_LOG,
        "most measurements of all robots in the measurement log (about 200 bytes each); at "
        "it new ones are refused (log_full), with one log line at 90 %",
    ),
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
        "estimator_process",
        True,
        "run the estimator (decoding, adding, solves, rebuilds, sync) in a child process, so "
        "the executor never waits for its interpreter; false: see estimator_thread",
    ),
    (
        "estimator_thread",
        True,
        "without estimator_process: run the estimator on a worker thread; false: in the "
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


class EstimatorGone(RuntimeError):
    """The estimator's process ended (or was stopped): nothing more can be asked of it."""


class _LocalBackend:
    """The engine in this process: in the callbacks (``threaded`` false) or on one worker
    thread that runs the queued operations in order, each under the estimator lock."""

    def __init__(
        self, engine: FleetEngine, on_values: Callable[[dict[str, Any]], None], threaded: bool,
        on_error: Callable[[Exception], None],
    ) -> None:  # fmt: skip
        self.engine = engine
        self._on_values = on_values
        self._on_error = on_error
        self.lock = threading.RLock()
        self.fleet: Any = _LockedEstimator(engine.est, self.lock)
        self._jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        on_values(engine.values())
        if threaded:
            _SWITCH_INTERVAL.acquire()
            self._worker = threading.Thread(
                target=self._work, name=f"fleet{engine.robot}_estimator", daemon=True
            )
            self._worker.start()

    def _run(self, op: str, args: tuple[Any, ...]) -> Any:
        """One operation under the lock, the values refreshed after it (errors raised)."""
        with self.lock:
            try:
                return getattr(self.engine, op)(*args)
            finally:
                self._on_values(self.engine.values())

    def _job(self, op: str, args: tuple[Any, ...]) -> None:
        try:
            self._run(op, args)
        except Exception as exc:  # keep running; counted and logged
            self._on_error(exc)

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            job()

    def submit(self, op: str, *args: Any) -> None:
        """Run ``op`` on the worker after the operations queued before it (inline without a
        worker); an error is counted, not raised."""
        if self._worker is None:
            return self._job(op, args)
        self._jobs.put(lambda: self._job(op, args))

    def call_async(self, op: str, started: Callable[[], None]) -> None:
        """Queue ``op`` (no arguments); ``started()`` is called when it begins."""

        def run() -> None:
            started()
            self._job(op, ())

        if self._worker is None:
            return run()
        self._jobs.put(run)

    def call(self, op: str, *args: Any) -> Any:
        """Run ``op`` after every operation queued before it and wait for it: its value (its
        exception raised here)."""
        if self._worker is None:
            return self._run(op, args)
        box: dict[str, Any] = {}
        done = threading.Event()

        def run() -> None:
            try:
                box["value"] = self._run(op, args)
            except BaseException as exc:  # raised in the caller's thread
                box["error"] = exc
            finally:
                done.set()

        self._jobs.put(run)
        done.wait()
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def stop(self) -> None:
        """Run every queued operation, then stop the worker (operations run inline after)."""
        worker, self._worker = self._worker, None
        if worker is not None:
            self._jobs.put(None)
            worker.join()
            _SWITCH_INTERVAL.release()


class _RemoteEstimator:
    """The estimator of a child process seen from the node's process: an attribute read or
    a call is an operation queued after those before it, answered over the pipe."""

    def __init__(self, backend: _ProcessBackend) -> None:
        object.__setattr__(self, "_backend", backend)

    def __getattr__(self, name: str) -> Any:
        backend = self._backend
        is_callable, value = backend.call("est_get", name)
        if not is_callable:
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            return backend.call("est_call", name, args, kwargs)

        return call


#: the live process backends, stopped at interpreter exit before multiprocessing's own exit
#: handler joins its children (which would wait for a child that waits for its pipe)
_LIVE_PROCESSES: weakref.WeakSet[_ProcessBackend] = weakref.WeakSet()
_EXIT_HOOK = threading.Lock()
_exit_hook_installed = False


def _stop_live_processes() -> None:
    for backend in list(_LIVE_PROCESSES):
        backend.stop(timeout=5.0)


def _install_exit_hook() -> None:
    global _exit_hook_installed
    with _EXIT_HOOK:
        if not _exit_hook_installed:
            import multiprocessing.util  # noqa: F401 (its exit handler first: ours runs before it)

            atexit.register(_stop_live_processes)
            _exit_hook_installed = True


class _ProcessBackend:
    """The engine in a child process (spawn context; :func:`~orasis_uncertainty.estimation.
    fleet_engine.serve`), fed over a pipe by a writer thread (so no callback waits for a full
    pipe); a reader thread here dispatches its outputs in order. The child ignores SIGINT and
    SIGTERM and ends when the pipe closes."""

    def __init__(
        self,
        settings: EngineSettings,
        on_output: Callable[..., None],
        on_death: Callable[[int | None], None],
        start_timeout: float,
    ) -> None:
        _SWITCH_INTERVAL.acquire()  # the reader thread beside the executor's
        self._switch_held = True
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        self._on_output = on_output
        self._on_death = on_death
        #: the pickled messages to the child, written by the writer thread
        self._outbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        #: the calls waiting for their reply: (done, box, called with the reply or None)
        self._pending: dict[int, tuple[threading.Event, dict[str, Any], Any]] = {}
        self._pending_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._stopping = False
        self._gone = False
        self.fleet: Any = _RemoteEstimator(self)
        self.process = ctx.Process(
            target=serve,
            args=(child_conn, settings),
            name=f"fleet{settings.robot}_estimator",
            daemon=True,
        )
        _install_exit_hook()
        # the child starts with SIGINT and SIGTERM blocked (a Ctrl-C to the process group
        # before it ignores them must not stop it; serve() unblocks them once ignored)
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            self.process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        child_conn.close()
        _LIVE_PROCESSES.add(self)
        try:
            first = self._first_message(start_timeout)
        except BaseException:
            self.stop(timeout=5.0)
            raise
        if first[0] == "error":
            self.stop(timeout=5.0)
            raise ValueError(first[1])
        self._reader = threading.Thread(
            target=self._read, name=f"fleet{settings.robot}_estimator_in", daemon=True
        )
        self._reader.start()
        self._writer = threading.Thread(
            target=self._write, name=f"fleet{settings.robot}_estimator_out", daemon=True
        )
        self._writer.start()

    def _first_message(self, timeout: float) -> tuple[Any, ...]:
        if not self._conn.poll(timeout):
            raise RuntimeError(f"the estimator process did not start in {timeout} s")
        try:
            outputs = self._conn.recv()
        except (EOFError, OSError):
            self.process.join(timeout=5.0)
            raise RuntimeError(
                f"the estimator process ended at its start (exit code {self.process.exitcode})"
            ) from None
        for output in outputs[:-1]:  # the log lines of the start
            self._on_output(*output)
        first = outputs[-1]  # ("ready", values) or ("error", message)
        if first[0] == "ready":
            self._on_output("values", first[1])
        return first

    def _read(self) -> None:
        """Dispatch the child's outputs until its pipe closes; then fail the calls still
        waiting and, unless stopped, report the child's death."""
        batch_scheduling()  # this thread's wake-ups do not preempt the executor's thread
        while True:
            try:
                outputs = self._conn.recv()
            except (EOFError, OSError):
                break
            for output in outputs:
                if output[0] == "reply":
                    _kind, call_id, ok, value = output
                    with self._pending_lock:
                        done, box, then = self._pending.pop(call_id)
                    box["value" if ok else "error"] = value
                    done.set()
                    if then is not None:
                        then()
                        if not ok:  # nobody waits for it: counted as the jobs' errors are
                            self._on_output(
                                "refuse", "internal_error", f"{type(value).__name__}: {value}"
                            )
                    continue
                try:
                    self._on_output(*output)
                except Exception as exc:  # keep dispatching; counted and logged
                    self._on_output("refuse", "internal_error", f"{type(exc).__name__}: {exc}")
        self._gone = True
        with self._pending_lock:
            waiting, self._pending = list(self._pending.values()), {}
        for done, box, _then in waiting:
            box["error"] = EstimatorGone("the estimator process ended")
            done.set()
        if not self._stopping:
            self.process.join(timeout=5.0)
            self._on_death(self.process.exitcode)

    def _send(self, message: tuple[Any, ...]) -> bool:
        """Queue ``message`` for the writer thread (pickled here; never blocks on the pipe,
        however far behind the child is); False if the child is gone."""
        if self._gone:
            return False
        self._outbox.put(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))
        return True

    def _write(self) -> None:
        """The writer thread: the queued messages to the pipe, in order, until the stop mark
        (None) or the pipe closes (the reader reports the death)."""
        batch_scheduling()  # this thread's wake-ups do not preempt the executor's thread
        while True:
            data = self._outbox.get()
            if data is None:
                return
            try:
                self._conn.send_bytes(data)
            except (OSError, ValueError):
                return

    def submit(self, op: str, *args: Any) -> None:
        """Queue ``op`` in the child (after those sent before); its errors are counted there."""
        self._send((op, None, args))

    def _post(self, op: str, args: tuple[Any, ...], then: Any) -> tuple[threading.Event, dict]:
        call_id = next(self._ids)
        done = threading.Event()
        box: dict[str, Any] = {}
        with self._pending_lock:
            if self._gone:
                raise EstimatorGone("the estimator process ended")
            self._pending[call_id] = (done, box, then)
        if not self._send((op, call_id, args)):
            with self._pending_lock:
                self._pending.pop(call_id, None)
            raise EstimatorGone("the estimator process ended")
        return done, box

    def call(self, op: str, *args: Any) -> Any:
        """Run ``op`` in the child after those sent before and wait for it: its value (its
        exception raised here; EstimatorGone if the child ended)."""
        done, box = self._post(op, args, None)
        done.wait()
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def stop(self, timeout: float = 60.0) -> None:
        """Stop the child after the operations sent before (killed if it does not end within
        ``timeout`` s), and the reader."""
        if self._stopping:
            return
        self._stopping = True
        _LIVE_PROCESSES.discard(self)
        if self._switch_held:
            self._switch_held = False
            _SWITCH_INTERVAL.release()
        reader = getattr(self, "_reader", None)
        if reader is not None and self.process.is_alive() and not self._gone:
            with contextlib.suppress(EstimatorGone, OSError):
                self.call("stop")
        else:  # not started (no reader): the closed pipe ends it
            self._conn.close()
        self.process.join(timeout=timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=5.0)
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=5.0)
        writer = getattr(self, "_writer", None)
        if writer is not None:
            self._outbox.put(None)
            writer.join(timeout=5.0)
        self._conn.close()


class FleetNode(Node):
    """Translates one robot's topics and the fleet topic into FleetEngine operations
    (``record_applied=True``: the engine keeps when each batch was applied, for benches)."""

    def __init__(self, record_applied: bool = False, **kwargs: Any) -> None:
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
            odometry_gain_sigma=float(p("odometry_gain_sigma")) or None,
            checkpoint_period=float(p("checkpoint_period")),
            max_checkpoints=int(p("max_checkpoints")),
            max_log=int(p("max_log")),
        )
        self.log_file = str(p("log_file"))
        settings = EngineSettings(
            robot=self.robot,
            config=config,
            log_file=self.log_file,
            reorder_delay=float(p("reorder_delay")),
            max_batch=int(p("max_batch")),
            max_sync=int(p("max_sync")),
            sync_retry=float(p("sync_retry")),
            silent_after=float(p("silent_after")),
            rebuild_delay=float(p("rebuild_delay")),
            join_wait=float(p("join_wait")),
            announce_period=float(p("announce_period")),
            record_applied=record_applied,
        )
        self.odom_frame = str(p("odom_frame"))
        self.base_frame = str(p("base_frame"))
        self._max_batch = int(p("max_batch"))
        self._throttle = float(p("log_throttle_period"))
        self._unsent: list[bytes] = []
        self._send_lock = threading.Lock()
        self._refuse_lock = threading.Lock()
        self.refused: Counter[str] = Counter()
        self._traffic: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self._fleet_values: dict[str, Any] = {}
        #: set if the estimator's process ended on its own: main stops the node (exit code 3)
        self.estimator_failed = False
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
        sync_topic = str(p("sync_topic"))
        self._pub_sync = self.create_publisher(UInt8MultiArray, sync_topic, sync_qos())
        self._pub_beacons = self.create_publisher(OdometryMsg, "beacons", reliable_qos(100))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))
        # the estimator (its log file loaded) before any subscription of the fleet: a refused
        # log file stops the node before it takes anything
        self._backend: _LocalBackend | _ProcessBackend
        self.estimator_process = bool(p("estimator_process"))
        if self.estimator_process:
            self._backend = _ProcessBackend(
                settings, self._on_output, self._on_estimator_death, PROCESS_START_TIMEOUT
            )
        else:
            engine = FleetEngine(settings, self._on_output)
            self._backend = _LocalBackend(
                engine, self._set_values, bool(p("estimator_thread")), self._on_job_error
            )
        try:
            self._finish_construction(p, topic, qos, sync_topic, robots)
        except BaseException:  # the context went away under the construction, say
            self.stop_worker()
            raise

    def _finish_construction(
        self, p: Callable[[str], Any], topic: str, qos: QoSProfile, sync_topic: str,
        robots: tuple[int, ...],
    ) -> None:  # fmt: skip
        """The rest of the construction, once the estimator runs: the fleet's subscriptions,
        the save service, the timers."""
        #: the estimator for other threads (tests, tools): each access after the operations
        #: queued before it (a child's estimator: its values copied over the pipe)
        self.fleet: FleetEstimator = self._backend.fleet
        self.create_subscription(UInt8MultiArray, topic, self._guard(self._on_batch), qos)
        self.create_subscription(
            UInt8MultiArray, sync_topic, self._guard(self._on_sync), sync_qos()
        )
        self.create_service(Trigger, "~/save", self._on_save)
        self.create_timer(float(p("batch_period")), self._guard(lambda: self._send()))
        self.create_timer(float(p("diagnostics_period")), self._publish_diagnostics)
        self._housekeeping_queued = threading.Event()
        if not self.estimator_process:  # the child process keeps these times itself
            self.create_timer(float(p("announce_period")), self._guard(self._announce))
            self.create_timer(HOUSEKEEPING_PERIOD, self._guard(self._queue_housekeeping))
        where = (
            f"in a child process (pid {self.estimator_pid})"
            if self.estimator_process
            else "on a worker thread"
            if p("estimator_thread")
            else "in the callbacks"
        )
        self.get_logger().info(
            f"fleet node of robot {self.robot} ready, fleet {list(robots)}, estimator {where}"
        )

    @property
    def estimator_pid(self) -> int | None:
        """The process id of the estimator's child process (None without one)."""
        if isinstance(self._backend, _ProcessBackend):
            return self._backend.process.pid
        return None

    @property
    def next_seq(self) -> int:
        """The sequence number of this robot's next measurement (so many have been sent or
        are queued to be), as of the estimator's last operation."""
        return int(self._fleet_values.get("next_seq", 0))

    @property
    def traffic(self) -> Counter[str]:
        """Messages and bytes in and out (a copy): the node's and the estimator's counts."""
        with self._refuse_lock:
            out = Counter(self._traffic)
        out.update(self._fleet_values.get("traffic", {}))
        return out

    def _count(self, key: str, n: int = 1) -> None:
        with self._refuse_lock:
            self._traffic[key] += n

    def param(self, name: str) -> Any:
        return self.get_parameter(name).value

    # -- the estimator's side --------------------------------------------------------------

    def _set_values(self, values: dict[str, Any]) -> None:
        self._fleet_values = values

    def _on_job_error(self, exc: Exception) -> None:
        self._refuse("internal_error", f"{type(exc).__name__}: {exc}")

    def _on_output(self, kind: str, *payload: Any) -> None:
        """One output of the engine (:mod:`~orasis_uncertainty.estimation.fleet_engine`)."""
        if kind == "own":
            with self._send_lock:
                self._unsent.append(payload[0])
        elif kind == "sync":
            sync_kind, data = payload
            msg = UInt8MultiArray()
            msg.data = data
            self._pub_sync.publish(msg)
            self._count(f"sync_{sync_kind}s_sent")
            self._count("sync_bytes_sent", len(data))
        elif kind == "beacons":
            self._publish_beacons(*payload)
        elif kind == "refuse":
            self._refuse(*payload)
        elif kind == "log":
            self.get_logger().info(payload[0])
        elif kind == "values":
            self._fleet_values = payload[0]

    def _on_estimator_death(self, exitcode: int | None) -> None:
        self.estimator_failed = True
        self.get_logger().error(
            f"the estimator process ended unexpectedly (exit code {exitcode}): the node stops"
        )

    def stop_worker(self) -> None:
        """Run every queued operation, then stop the estimator's worker thread or process
        (without a process, the estimator is used inline after)."""
        self._backend.stop()

    def destroy_node(self) -> None:
        self.stop_worker()
        super().destroy_node()

    def applied_times(self) -> list[tuple[int, int, int, float]]:
        """(sender, first seq, records, time.monotonic()) of every batch the estimator
        ingested, if the node was made with ``record_applied``."""
        return list(self._backend.call("applied_times"))

    # -- the log file ----------------------------------------------------------------------

    def save_log(self) -> int:
        """Write the measurement log to ``log_file`` after the operations queued before; the
        bytes written (OSError if it cannot be written, ValueError without a log_file)."""
        return int(self._backend.call("save")[0])

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Save the log as it is once the operations queued before the request have run (the
        executor waits for them: the one call that does)."""
        try:
            size, held = self._backend.call("save")
        except (OSError, ValueError, EstimatorGone) as exc:
            response.success = False
            response.message = f"save failed: {exc}"
            return response
        response.success = True
        response.message = f"saved {held} measurements ({size} bytes)"
        return response

    def save_on_shutdown(self) -> bool:
        """Release the held own inputs into the log and save it (if log_file is set), then
        stop the estimator's worker or process; called after the executor has stopped. False
        (and one line on stderr) if the save failed."""
        ok = True
        try:
            self._backend.call("shutdown_save")
        except (OSError, EstimatorGone) as exc:
            print(f"fleet_node: saving {self.log_file} failed: {exc}", file=sys.stderr)
            ok = False
        self.stop_worker()
        return ok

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
        self._count("odometry_in")
        if msg.header.frame_id != self.odom_frame:
            return self._refuse("unknown_frame", f"odometry in {msg.header.frame_id!r}")
        try:
            stamp = conv.stamp_to_seconds(msg.header.stamp)
            pose = conv.parse_pose(msg.pose.pose, 2)
            cov = _position_block(msg.pose.covariance)
        except conv.InvalidMessage as exc:
            return self._refuse(exc.reason, exc.detail)
        self._backend.submit(
            "own", Odometry(self.robot, 0, stamp, np.array([pose.x, pose.y, pose.theta]), cov)
        )

    def _on_observation(self, msg: OdometryMsg) -> None:
        self._count("observations_in")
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
        self._backend.submit("own", m)

    def flush(self) -> None:
        """Release every held own input and send it now (the end of a run); returns once the
        estimator has taken them (after every operation queued before)."""
        self._backend.call("flush")
        self._send()

    def _send(self) -> None:
        while True:
            with self._send_lock:
                if not self._unsent:
                    return
                chunk = self._unsent[: self._max_batch]
                self._unsent = self._unsent[self._max_batch :]
            msg = UInt8MultiArray()
            msg.data = encode_records(self.robot, chunk)
            self._pub_fleet.publish(msg)
            self._count("batches_sent")
            self._count("bytes_sent", len(msg.data))

    # -- the fleet's messages --------------------------------------------------------------

    def _on_batch(self, msg: UInt8MultiArray) -> None:
        """Skip this node's own batches (by their header); give the others' to the
        estimator, which decodes them (a decode costs about 0.4 ms of Python per batch)."""
        data = bytes(msg.data)
        if _batch_sender(data) == self.robot:
            self._count("own_batches")  # our own publication, already applied
            return
        self._backend.submit("batch", data)

    def _on_sync(self, msg: UInt8MultiArray) -> None:
        self._backend.submit("sync", bytes(msg.data))

    def _announce(self) -> None:
        self._backend.submit("announce")

    def _queue_housekeeping(self) -> None:
        """Queue one housekeeping operation (not another while one waits; without the
        child process, which runs its own)."""
        if self._housekeeping_queued.is_set() or not isinstance(self._backend, _LocalBackend):
            return
        self._housekeeping_queued.set()
        self._backend.call_async("housekeeping", self._housekeeping_queued.clear)

    # -- outputs ---------------------------------------------------------------------------

    def _publish_beacons(self, stamp: float, names: Sequence[str], means: Any, cov: Any) -> None:
        """Publish the map of a periodic solve: each landmark a position-only beacon in the
        world frame (yaw 0, not measured), its position covariance the solved map's block."""
        flat = conv.position_covariances_36(cov)
        for k, name in enumerate(names):
            msg = OdometryMsg()
            msg.header.frame_id = WORLD_FRAME
            conv.seconds_to_stamp(stamp, msg.header.stamp)
            msg.child_frame_id = name
            msg.pose.pose.position.x = float(means[k][0])
            msg.pose.pose.position.y = float(means[k][1])
            msg.pose.pose.orientation.w = 1.0
            msg.pose.covariance = flat[k]
            self._pub_beacons.publish(msg)

    def diagnostics_values(self) -> dict[str, str]:
        """The /diagnostics values: the estimator's as of its last operation, the node's now."""
        with self._refuse_lock:
            refused = dict(self.refused)
        fleet = self._fleet_values
        values = {k: v for k, v in fleet.items() if k.startswith(("accepted_", "rejected_"))}
        values.update({f"refused_{k}": str(v) for k, v in sorted(refused.items())})
        values.update({k: str(v) for k, v in sorted(self.traffic.items())})
        values["refused_total"] = str(sum(refused.values()))
        for key in ("duplicates", "solves", "pending", "held", "next_seq"):
            values[key] = fleet[key]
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
    1 if saving the log failed); 2 for bad parameters or a refused log file; 3
    (ESTIMATOR_DIED) if the estimator's process ended on its own (logged; no save)."""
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
            alive = node
            spin_until_stopped(executor, keep_going=lambda: not alive.estimator_failed)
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
            if node.estimator_failed:
                node.stop_worker()
                code = ESTIMATOR_DIED
            elif not node.save_on_shutdown():
                code = 1
            node.destroy_node()
        end_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
