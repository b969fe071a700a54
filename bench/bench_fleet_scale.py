"""The fleet at its scale goal's point: latency per node and bandwidth per robot, beside the plain
rclpy relay of the same batches.

The scene (``FleetSceneConfig.at_scale``, seeded): 10 robots at 10 Hz odometry with 5 landmark
readings a second each among 200 landmarks, robot-robot readings once a second when in range,
``--seconds`` of data. Three parts:

1. **In process** (no ROS): one ``FleetEstimator`` fed every robot's measurements in stamp
   order; the time of each ``add`` (what it releases applied, and the periodic solve it
   triggers), p50 / p99 / max, and the periodic solves alone.
2. **Bandwidth**: every robot's measurements as the fleet node sends them (one wire batch per
   ``--batch-period`` s of stamps, a serialized std_msgs/UInt8MultiArray, RTPS headers left
   out; ``bench_fleet_bandwidth.py``'s count), bytes per second of data per robot, and what the
   nodes actually sent in part 3.
3. **Over DDS** (loopback, the domain of ``ROS_DOMAIN_ID`` or ``--domain``; every ROS process
   a child of its own): ``--nodes K`` fleet nodes (robots 1..K, ``ros.fleet_node.FleetNode``,
   each in its own process with a SingleThreadedExecutor, or ``--executor events``; its
   estimator in a child process of its own, ``--estimator process``, the node's default, or on
   a worker thread, ``--estimator thread``), fed in
   real time by a feeder process: robots 1..K's inputs on their ``odometry`` /
   ``observations`` topics, and the other robots' batches on the fleet topic, pre-encoded as
   their nodes would send them (one per ``--batch-period``). The peer: the plain rclpy relay
   (one process: subscribes the fleet topic with the fleet QoS, republishes each batch), fed
   the same fleet traffic in the same run, before the nodes.

Latency (of a node, per measurement it receives from the fleet topic), from the ``publish``
of its batch (by the feeder or by another robot's node), wall time to two ends:

- **taken**: the end of the node's fleet-topic callback (the batch's header read and the
  batch queued for the estimator's process or worker thread; with ``--inline``, the node's
  ``estimator_thread`` false, this callback also gives the batch to the estimator, and taken
  is applied). It contains the DDS transport and any wait behind the node's other callbacks;
- **applied**: the end of the estimator's work on the batch (``FleetEstimator.add`` returned
  for each of its measurements and what they release in stamp order applied, a periodic
  solve they trigger included), so it also contains the wait behind the estimator's earlier
  jobs (a solve, a rebuild).

The map then still waits, by design, for the watermark (not counted). Also per node: the
longest callbacks (every guarded callback: the two inputs, the fleet topic, the batch timer).
The relay's latency (publish to taken) is the same interval to the end of its callback;
"added" is node minus relay. Clocks: ``time.monotonic`` (CLOCK_MONOTONIC, one clock for
every process of the machine).

Run: ``python bench/bench_fleet_scale.py [--seconds 60] [--seed 1] [--nodes 1]
[--solve-period 10] [--estimator process|thread] [--inline] [--executor single_threaded|events]
[--skip-dds] [--json PATH]``
(``--executor events``: the nodes on rclpy's EventsExecutor, as the estimator node runs).
Long parts print progress lines.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _common import node_env
from bench_fleet_bandwidth import _fleet_bytes

from orasis_uncertainty.estimation.fleet import WORLD_FRAME, FleetEstimator, Measurement
from orasis_uncertainty.simulation.fleet_scene import FleetScene, FleetSceneConfig, simulate_fleet

SCRIPT = Path(__file__).resolve()
GOAL_LATENCY_MS = 10.0
GOAL_BANDWIDTH = 20_000.0  # B/s per robot
STARTUP_TIMEOUT_S = 60.0
DRAIN_S = 3.0


def _scene(args: argparse.Namespace) -> FleetScene:
    return simulate_fleet(FleetSceneConfig.at_scale(seed=args.seed, duration=args.seconds))


def _stats(ms: Sequence[float], weights: Sequence[int] | None = None) -> dict[str, float]:
    """p50 / p99 / max (and count) of ``ms``, each value counted ``weights`` times."""
    a = np.asarray(ms, dtype=float)
    if weights is not None:
        a = np.repeat(a, np.asarray(weights, dtype=int))
    if a.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def _batch_key(data: bytes) -> tuple[int, int, int]:
    """(sender, seq of the first record, records) from a wire batch's header."""
    if len(data) < 13:
        return -1, -1, 0
    robot, count = struct.unpack_from("<HH", data, 4)
    (seq,) = struct.unpack_from("<I", data, 9)
    return int(robot), int(seq), int(count)


def _batches(
    robot: int, ms: Sequence[Measurement], period: float, t0: float
) -> list[tuple[float, bytes]]:
    """(due stamp, wire batch) of one robot's measurements: one batch per ``period`` s of
    stamps from ``t0``, due at the end of its period (as a node sends what it released)."""
    from orasis_uncertainty.estimation.fleet_wire import encode_batch

    bins: dict[int, list[Measurement]] = {}
    for m in ms:
        bins.setdefault(int((m.stamp - t0) // period), []).append(m)
    return [(t0 + (k + 1) * period, encode_batch(robot, chunk)) for k, chunk in bins.items()]


# ---------------------------------------------------------------------------------- part 1
def in_process(scene: FleetScene, solve_period: float) -> dict[str, Any]:
    """One FleetEstimator fed the whole scene in stamp order; per-add and per-solve times."""
    fleet = FleetEstimator(scene.fleet_config(solve_period=solve_period))
    adds: list[float] = []
    solves: list[float] = []
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    last_print = t_start
    for i, m in enumerate(scene.measurements):
        before = fleet.solves
        t0 = time.perf_counter()
        fleet.add(m)
        dt = (time.perf_counter() - t0) * 1e3
        adds.append(dt)
        if fleet.solves != before:
            solves.append(dt)
        if time.perf_counter() - last_print > 10.0:
            last_print = time.perf_counter()
            print(f"  in process: {i + 1} of {len(scene.measurements)} measurements", flush=True)
    fleet.flush()
    wall = time.perf_counter() - t_start
    cpu = time.process_time() - cpu_start
    counts = fleet.counts()
    # the landmark map's covariance after a solve: every landmark's 2 x 2 block (what the
    # node publishes, kept as the solved map), against the joint (2L, 2L) of all of them
    fleet.store.solve()
    names = fleet.landmarks
    t0 = time.perf_counter()
    for n in names:
        fleet.store.joint_positions([n], WORLD_FRAME)
    marginals = time.perf_counter() - t0
    fleet.store.solve()
    t0 = time.perf_counter()
    fleet.store.joint_positions(names, WORLD_FRAME)
    joint = time.perf_counter() - t0
    return {
        "add_ms": _stats(adds),
        "solve_ms": _stats(solves),
        "last_solve_ms": solves[-1] if solves else float("nan"),
        "wall_s": wall,
        "cpu_s": cpu,
        "measurements": len(scene.measurements),
        "marginals_s": marginals,
        "joint_s": joint,
        "landmarks": len(fleet.landmarks),
        "keyframes": int(sum(counts["keyframes"].values())),
        "accepted": counts["accepted"],
        "rejected": counts["rejected"],
    }


# ---------------------------------------------------------------------------------- part 2
def bandwidth(scene: FleetScene, period: float) -> dict[str, Any]:
    """Bytes per second of data per robot on the fleet topic (serialized batches)."""
    rates = {}
    for r in scene.start_poses:
        ms = [m for m in scene.measurements if m.robot == r]
        span = ms[-1].stamp - ms[0].stamp
        total, batches = _fleet_bytes(r, ms, period)
        rates[r] = {"bytes_per_s": total / span, "batches_per_s": batches / span,
                    "measurements_per_s": len(ms) / span}  # fmt: skip
    return rates


# ---------------------------------------------------------------------------------- children
def _fleet_parameters(scene: FleetScene, robot: int, args: argparse.Namespace) -> list[Any]:
    from rclpy.parameter import Parameter

    config = scene.fleet_config()
    values: dict[str, Any] = {
        "robot": int(robot),
        "robots": [int(r) for r in config.robots],
        "start_poses": [float(v) for r in config.robots for v in config.start_poses[r]],
        "start_variances": [float(v) for v in np.diag(config.start_cov)],
        "solve_period": float(args.solve_period),
        "batch_period": float(args.batch_period),
        # number its own measurements at once: the fleet's ids start at 0 in this run
        "join_wait": 0.2,
        "estimator_thread": not args.inline,
        "estimator_process": args.estimator == "process" and not args.inline,
    }
    return [Parameter(k, value=v) for k, v in values.items()]


def child_node(args: argparse.Namespace) -> int:
    """A fleet node of robot ``--robot``, its callbacks and fleet publications timed."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from orasis_uncertainty.ros.estimator_executor import make_executor
    from orasis_uncertainty.ros.fleet_node import FleetNode

    received: list[tuple[int, int, int, float]] = []  # sender, seq0, records, end
    applied: list[tuple[int, int, int, float]] = []  # the same, when the estimator is done
    published: list[tuple[int, int, int, float]] = []
    callbacks: dict[str, list[float]] = {}
    slow: list[tuple[str, float, float, int]] = []  # callbacks over 20 ms: name, start, ms, solves

    class TimedPublisher:
        def __init__(self, pub: Any) -> None:
            self.pub = pub

        def publish(self, msg: Any) -> None:
            self.pub.publish(msg)
            published.append((*_batch_key(bytes(msg.data[:13])), time.monotonic()))

    class TimedFleetNode(FleetNode):
        def _guard(self, callback: Any) -> Any:
            inner = super()._guard(callback)
            name = getattr(callback, "__name__", "callback").strip("_<>")
            name = "send" if name == "lambda" else name

            def run(*cb_args: Any) -> None:
                t0 = time.monotonic()
                inner(*cb_args)
                t1 = time.monotonic()
                callbacks.setdefault(name, []).append((t1 - t0) * 1e3)
                if t1 - t0 > 0.02:
                    solves = int(self.diagnostics_values()["solves"])
                    slow.append((name, t0, (t1 - t0) * 1e3, solves))
                if name == "on_batch":
                    received.append((*_batch_key(bytes(cb_args[0].data[:13])), t1))

            return run

    scene = _scene(args)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop: list[int] = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    node = TimedFleetNode(
        record_applied=True,
        namespace=f"/robot{args.robot}",
        parameter_overrides=_fleet_parameters(scene, args.robot, args),
    )
    node._pub_fleet = TimedPublisher(node._pub_fleet)  # type: ignore[assignment]
    executor = make_executor(args.executor)
    executor.add_node(node)
    print("READY", flush=True)
    cpu0 = time.process_time()
    with contextlib.suppress(ExternalShutdownException):
        while not stop:
            executor.spin_once(timeout_sec=0.1)
    cpu = time.process_time() - cpu0
    applied = node.applied_times()
    child_cpu = _child_cpu(node)
    out = {
        "robot": args.robot,
        "received": received,
        "published": published,
        "applied": applied,
        "callbacks": callbacks,
        "slow": slow,
        "traffic": dict(node.traffic),
        "refused": dict(node.refused),
        "counts": {k: v for k, v in node.fleet.counts().items() if k != "keyframes"},
        "landmarks": len(node.fleet.landmarks),
        "cpu_s": cpu,
        "child_cpu_s": child_cpu,
    }
    Path(args.out).write_text(json.dumps(out))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _child_cpu(node: Any) -> float:
    """CPU time [s] of the node's estimator process so far (0 without one; Linux /proc)."""
    proc = getattr(node, "_backend", None)
    pid = getattr(getattr(proc, "process", None), "pid", None)
    if pid is None:
        return 0.0
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child_relay(args: argparse.Namespace) -> int:
    """The plain rclpy relay of the fleet topic: republishes each batch, times each callback."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import UInt8MultiArray

    from orasis_uncertainty.ros.fleet_node import fleet_qos

    received: list[tuple[int, int, int, float]] = []
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop: list[int] = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    node = rclpy.create_node("relay")
    qos = fleet_qos(2000)
    pub = node.create_publisher(UInt8MultiArray, "/fleet/relayed", qos)

    def on_batch(msg: Any) -> None:
        pub.publish(msg)
        received.append((*_batch_key(bytes(msg.data[:13])), time.monotonic()))

    node.create_subscription(UInt8MultiArray, "/fleet/measurements", on_batch, qos)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    print("READY", flush=True)
    with contextlib.suppress(ExternalShutdownException):
        while not stop:
            executor.spin_once(timeout_sec=0.1)
    Path(args.out).write_text(json.dumps({"received": received, "published": []}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def child_feeder(args: argparse.Namespace) -> int:
    """Publish, in real time, robots 1..K's inputs and the other robots' batches."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry as OdometryMsg
    from std_msgs.msg import UInt8MultiArray

    from orasis_uncertainty.apps.replay_fleet_online import _messages
    from orasis_uncertainty.ros.estimator_outputs import input_qos
    from orasis_uncertainty.ros.fleet_node import fleet_qos

    scene = _scene(args)
    own = set(range(1, args.inputs + 1))  # robots whose node runs: their inputs
    t0 = min(m.stamp for m in scene.measurements)
    events: list[tuple[float, int, int, Any]] = []  # due stamp, order, robot, message/bytes
    for r in scene.start_poses:
        ms = [m for m in scene.measurements if m.robot == r]
        if r in own:
            for m in ms:
                events.append((m.stamp, 0, r, _messages(m, "odom", "base_link")))
        elif r > args.nodes:  # the robots without a node: their batches
            for due, data in _batches(r, ms, args.batch_period, t0):
                events.append((due, 1, r, data))
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    rclpy.init()
    node = rclpy.create_node("fleet_scale_feeder")
    fleet = node.create_publisher(UInt8MultiArray, "/fleet/measurements", fleet_qos(2000))
    inputs = {
        r: {
            "odometry": node.create_publisher(
                PoseWithCovarianceStamped, f"/robot{r}/odometry", input_qos()
            ),
            "observations": node.create_publisher(
                OdometryMsg, f"/robot{r}/observations", input_qos()
            ),
        }
        for r in own
    }
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if fleet.get_subscription_count() >= args.subscribers and all(
            p.get_subscription_count() >= 1 for pubs in inputs.values() for p in pubs.values()
        ):
            break
        time.sleep(0.1)
    else:
        print("feeder: the subscribers did not match", file=sys.stderr)
        return 1
    time.sleep(2.0)  # let both sides of every match settle
    published: list[tuple[int, int, int, float]] = []
    lags: list[float] = []
    start = time.monotonic() + 0.5
    next_print = 10.0
    for due, kind, r, payload in events:
        when = start + (due - t0)
        now = time.monotonic()
        if when > now:
            time.sleep(when - now)
        lags.append((time.monotonic() - when) * 1e3)
        if kind == 0:
            topic, msg = payload
            inputs[r][topic].publish(msg)
        else:
            msg = UInt8MultiArray()
            msg.data = payload
            fleet.publish(msg)
            published.append((*_batch_key(payload), time.monotonic()))
        if due - t0 >= next_print:
            print(f"  feeder: {next_print:.0f} of {args.seconds:.0f} s of data", flush=True)
            next_print += 10.0
    out = {
        "published": published,
        "lag_ms": _stats(lags),
        "wall_s": time.monotonic() - start,
        "start": start,
    }
    Path(args.out).write_text(json.dumps(out))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------------------------- part 3
def _child_argv(kind: str, args: argparse.Namespace, out: Path, **extra: Any) -> list[str]:
    argv = [sys.executable, str(SCRIPT), "--child", kind, "--out", str(out)]
    argv += ["--seconds", str(args.seconds), "--seed", str(args.seed)]
    argv += ["--nodes", str(args.nodes), "--batch-period", str(args.batch_period)]
    argv += ["--solve-period", str(args.solve_period), "--executor", args.executor]
    argv += ["--estimator", args.estimator]
    if args.inline:
        argv.append("--inline")
    for k, v in extra.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return argv


def _feeder_argv(peer: str, args: argparse.Namespace, out: Path, receivers: int) -> list[str]:
    """The feeder of a run: for the relay, robots 2..10's batches (what robot 1's node gets
    from the fleet when it is the only node); for the nodes, robots 1..K's inputs and the
    other robots' batches."""
    if peer == "relay":
        one = argparse.Namespace(**{**vars(args), "nodes": 1})
        return _child_argv("feeder", one, out, subscribers=receivers, inputs=0)
    return _child_argv("feeder", args, out, subscribers=receivers, inputs=args.nodes)


def _wait_ready(proc: subprocess.Popen, what: str) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.strip() == "READY":
            return
        if not line and proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before it was ready")
    raise RuntimeError(f"{what} was not ready in {STARTUP_TIMEOUT_S} s")


def run_dds(peer: str, args: argparse.Namespace, env: dict[str, str]) -> dict[str, Any]:
    """One DDS run: the receivers (``relay``: one relay; ``nodes``: K fleet nodes), then the
    feeder; the logs of every process."""
    with tempfile.TemporaryDirectory() as tmp:
        receivers: list[tuple[subprocess.Popen, Path]] = []
        robots = [1] if peer == "relay" else list(range(1, args.nodes + 1))
        for r in robots:
            out = Path(tmp) / f"{peer}{r}.json"
            kind = "relay" if peer == "relay" else "node"
            proc = subprocess.Popen(
                _child_argv(kind, args, out, robot=r), env=env, stdout=subprocess.PIPE, text=True
            )
            receivers.append((proc, out))
        for proc, _out in receivers:
            _wait_ready(proc, peer)
        feeder_out = Path(tmp) / "feeder.json"
        t_start = time.monotonic()
        load_start = os.getloadavg()
        feeder = subprocess.run(_feeder_argv(peer, args, feeder_out, len(receivers)), env=env)
        if feeder.returncode != 0:
            raise RuntimeError(f"the feeder failed ({feeder.returncode})")
        time.sleep(DRAIN_S)
        load_end = os.getloadavg()
        wall = time.monotonic() - t_start
        for proc, _out in receivers:
            proc.send_signal(signal.SIGINT)
        logs = []
        for proc, out in receivers:
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                raise RuntimeError(f"a {peer} process did not stop in 120 s") from None
            logs.append(json.loads(out.read_text()))
        feed = json.loads(feeder_out.read_text())
    return {"logs": logs, "feeder": feed, "wall_s": wall, "load": [load_start, load_end]}


def latencies(run: dict[str, Any]) -> list[dict[str, Any]]:
    """Per receiver: the latency (ms) of every measurement received on the fleet topic."""
    sent: dict[tuple[int, int], float] = {}
    for r, s, _n, t in run["feeder"]["published"]:
        sent[(r, s)] = t
    for log in run["logs"]:
        for r, s, _n, t in log["published"]:
            sent[(r, s)] = t
    out = []
    for log in run["logs"]:
        own = log.get("robot")
        stats = {}
        for key in ("received", "applied"):
            values, weights, unmatched = [], [], 0
            for r, s, n, t_end in log.get(key, []):
                if r == own:
                    continue  # its own batch coming back: skipped by the node
                t_pub = sent.get((r, s))
                if t_pub is None:
                    unmatched += 1  # a sync answer, say: not a batch of the fleet topic
                    continue
                values.append((t_end - t_pub) * 1e3)
                weights.append(n)
            stats[key] = (_stats(values, weights), unmatched)
        callbacks = {k: _stats(v) for k, v in log.get("callbacks", {}).items()}
        out.append({"robot": own, "latency": stats["received"][0],
                    "unmatched": stats["received"][1], "applied": stats["applied"][0],
                    "callbacks": callbacks})  # fmt: skip
    return out


# ---------------------------------------------------------------------------------- main
def _print_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")


def _cpu(log: dict[str, Any]) -> str:
    child = log.get("child_cpu_s", 0.0)
    return f"{log['cpu_s']:.1f}" + (f" + {child:.1f}" if child else "")


def _ms(x: float) -> str:
    return f"{x:.2f}" if x < 100 else f"{x:.0f}"


def main(argv: Sequence[str] | None = None) -> int:  # noqa: PLR0915 (one table after another)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="s of data (default 60)")
    parser.add_argument("--seed", type=int, default=1, help="the scene's seed (default 1)")
    parser.add_argument("--nodes", type=int, default=1, help="fleet nodes over DDS, 1..10")
    parser.add_argument("--batch-period", type=float, default=0.2, help="s of data a batch")
    parser.add_argument("--solve-period", type=float, default=10.0, help="s of data a solve")
    parser.add_argument("--domain", type=int, default=None, help="ROS domain (ROS_DOMAIN_ID)")
    parser.add_argument(
        "--inline", action="store_true", help="the nodes with estimator_thread false"
    )
    parser.add_argument(
        "--executor",
        choices=("events", "single_threaded"),
        default="single_threaded",
        help="the fleet nodes' executor (default single_threaded, the fleet node's own)",
    )
    parser.add_argument(
        "--estimator",
        choices=("process", "thread"),
        default="process",
        help="where the nodes' estimator runs (estimator_process true / false; default process)",
    )
    parser.add_argument("--skip-dds", action="store_true", help="parts 1 and 2 only")
    parser.add_argument("--json", default=None, help="write every figure to this file")
    parser.add_argument("--child", choices=("node", "relay", "feeder"), help=argparse.SUPPRESS)
    parser.add_argument("--robot", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--subscribers", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--inputs", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child == "node":
        return child_node(args)
    if args.child == "relay":
        return child_relay(args)
    if args.child == "feeder":
        return child_feeder(args)
    if not 1 <= args.nodes <= 10:
        parser.error("--nodes: 1 to 10")

    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    scene = _scene(args)
    report: dict[str, Any] = {"seconds": args.seconds, "seed": args.seed, "nodes": args.nodes}
    print(f"scene: 10 robots, 200 landmarks, {args.seconds:.0f} s of data, seed {args.seed}, "
          f"{len(scene.measurements)} measurements")  # fmt: skip

    print("\n1. in process: one FleetEstimator, every robot's measurements in stamp order")
    ip = in_process(scene, args.solve_period)
    report["in_process"] = ip
    _print_table(
        ["", "n", "p50 ms", "p99 ms", "max ms"],
        [[k, ip[key]["n"], _ms(ip[key]["p50"]), _ms(ip[key]["p99"]), _ms(ip[key]["max"])]
         for k, key in (("add", "add_ms"), ("periodic solve", "solve_ms"))],
    )  # fmt: skip
    print(f"landmarks {ip['landmarks']}, keyframes {ip['keyframes']}, accepted {ip['accepted']}, "
          f"rejected {ip['rejected']}; last solve {_ms(ip['last_solve_ms'])} ms; "
          f"{ip['wall_s']:.1f} s wall, {ip['cpu_s']:.1f} s CPU; after a solve, the landmarks' "
        f"covariance blocks {ip['marginals_s'] * 1e3:.0f} ms, their joint "
        f"{ip['joint_s'] * 1e3:.0f} ms")  # fmt: skip

    print(f"\n2. bandwidth per robot on the fleet topic (a batch per {args.batch_period} s)")
    bw = bandwidth(scene, args.batch_period)
    report["bandwidth"] = {str(k): v for k, v in bw.items()}
    rates = np.array([v["bytes_per_s"] for v in bw.values()])
    meas = np.array([v["measurements_per_s"] for v in bw.values()])
    _print_table(
        ["", "measurements/s", "B/s", "goal B/s", "ratio to goal"],
        [
            ["least", f"{meas.min():.1f}", f"{rates.min():,.0f}", f"{GOAL_BANDWIDTH:,.0f}",
             f"{rates.min() / GOAL_BANDWIDTH:.3f}"],
            ["most", f"{meas.max():.1f}", f"{rates.max():,.0f}", f"{GOAL_BANDWIDTH:,.0f}",
             f"{rates.max() / GOAL_BANDWIDTH:.3f}"],
        ],
    )  # fmt: skip
    if args.skip_dds:
        _dump(args.json, report)
        return 0

    domain = args.domain if args.domain is not None else int(os.environ.get("ROS_DOMAIN_ID", 0))
    env = node_env(domain)
    mode = (
        "inline"
        if args.inline
        else "in a child process"
        if args.estimator == "process"
        else "on a worker thread"
    )
    print(f"\n3. over DDS, domain {domain}: the relay, then {args.nodes} fleet node(s) (the "
          f"estimator {mode}), each {args.seconds:.0f} s in real time; latency to the "
          f"batch taken by the node (and applied by its estimator)")  # fmt: skip
    runs = {}
    for peer in ("relay", "nodes"):
        print(f"  {peer}: starting", flush=True)
        runs[peer] = run_dds(peer, args, env)
    relay = latencies(runs["relay"])[0]["latency"]
    rows = [["relay (plain rclpy)", "-", relay["n"], _ms(relay["p50"]), _ms(relay["p99"]),
             _ms(relay["max"]), "-", "-", "-"]]  # fmt: skip
    per_node = latencies(runs["nodes"])
    for log, lat in zip(runs["nodes"]["logs"], per_node, strict=True):
        x = lat["latency"]
        cb = max(lat["callbacks"].values(), key=lambda s: s["max"]) if lat["callbacks"] else {}
        rows.append([
            f"fleet node, robot {lat['robot']}",
            _cpu(log), x["n"], _ms(x["p50"]),
            _ms(x["p99"]), _ms(x["max"]), _ms(x["p99"] - relay["p99"]),
            f"{x['p99'] / relay['p99']:.1f}", _ms(cb.get("max", float("nan"))),
        ])  # fmt: skip
        a = lat["applied"]
        if a["n"]:
            rows.append([f"  robot {lat['robot']}: applied", "", a["n"], _ms(a["p50"]),
                         _ms(a["p99"]), _ms(a["max"]), "", "", ""])  # fmt: skip
    _print_table(
        ["receiver", "CPU s (+ estimator process)", "measurements", "p50 ms", "p99 ms",
         "max ms", "p99 added ms",
         "p99 ratio", "longest callback ms"],
        rows,
    )  # fmt: skip
    print("callbacks of the nodes (ms, p99 / max):")
    for lat in per_node:
        parts = [f"{k} {_ms(v['p99'])} / {_ms(v['max'])} (n {v['n']})"
                 for k, v in sorted(lat["callbacks"].items())]  # fmt: skip
        print(f"  robot {lat['robot']}: " + "; ".join(parts))
    start = runs["nodes"]["feeder"]["start"]
    for log in runs["nodes"]["logs"]:
        worst_cb = sorted(log["slow"], key=lambda x: -x[2])[:8]
        text = ", ".join(f"{n} at {t - start:.1f} s: {_ms(d)} ms (solves {k})"
                         for n, t, d, k in worst_cb)  # fmt: skip
        print(f"  robot {log['robot']}: {len(log['slow'])} callbacks over 20 ms; longest: {text}")
    sent = []
    for log in runs["nodes"]["logs"]:
        t = log["traffic"]
        sent.append(t.get("bytes_sent", 0) / args.seconds)
        print(f"  robot {log['robot']}: sent {t.get('batches_sent', 0)} batches, "
              f"{t.get('bytes_sent', 0):,} B ({sent[-1]:,.0f} B/s of payload); received "
              f"{t.get('batches_received', 0)} batches; refused {log['refused']}; "
              f"landmarks {log['landmarks']}; estimator {log['counts']}")  # fmt: skip
    for peer, run in runs.items():
        lag = run["feeder"]["lag_ms"]
        print(f"  {peer} run: {run['wall_s']:.0f} s wall; feeder behind schedule p99 "
              f"{_ms(lag['p99'])} ms, max {_ms(lag['max'])} ms; load average "
              f"{run['load'][0][0]:.1f} -> {run['load'][1][0]:.1f}")  # fmt: skip
    report["dds"] = {
        "relay": relay,
        "nodes": per_node,
        "sent_payload_bytes_per_s": sent,
        "load": {k: v["load"] for k, v in runs.items()},
        "feeder_lag_ms": {k: v["feeder"]["lag_ms"] for k, v in runs.items()},
    }
    worst = max(lat["latency"]["p99"] for lat in per_node)
    print(f"\ngoal: per-node p99 latency <= {GOAL_LATENCY_MS:.0f} ms: worst node {_ms(worst)} ms "
          f"({'met' if worst <= GOAL_LATENCY_MS else 'NOT met'}); bandwidth per robot <= "
          f"{GOAL_BANDWIDTH:,.0f} B/s: most {rates.max():,.0f} B/s "
          f"({'met' if rates.max() <= GOAL_BANDWIDTH else 'NOT met'})")  # fmt: skip
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    _dump(args.json, report)
    return 0


def _dump(path: str | None, report: dict[str, Any]) -> None:
    if path:
        Path(path).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    raise SystemExit(main())
