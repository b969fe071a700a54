"""Throughput and latency of the ``estimator`` node beside a plain rclpy relay (issue 5).

Both peers run as subprocesses with the same message types and QoS: they subscribe
``observations`` (nav_msgs/Odometry, SensorDataQoS) and publish ``beacons`` (nav_msgs/Odometry,
reliable, depth 100) from a SingleThreadedExecutor. The relay republishes each message; the
estimator converts it, merges it into its store (50 beacons tracked) and publishes the touched
beacon's new estimate. This process is the load generator and the receiver (one rclpy node,
its executor in a thread); a beacons message is matched to the observation that caused it by
its stamp (the estimator stamps its output with the newest accepted input stamp).

Phases per peer:
1. seed: one observation for each of the 50 beacons (so 50 are tracked);
2. latency: observations paced at ``--rate`` (default 500/s) for ``--seconds``: p50/p99 of
   publish -> receive of the caused beacons message, and the fraction answered;
3. throughput: observations offered at ``--offered`` (default 3000/s, paced) for
   ``--seconds``: outputs received per second after a 0.5 s warm-up (sustained; overload
   drops at the best-effort subscription are part of the measurement).

Goal (issue 5): estimator throughput >= 80 % of the relay's, and p99 added latency (estimator
p99 - relay p99) <= 2 ms at 500 observations/s. Loopback only (ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST), own ROS_DOMAIN_ID (default 31; the node helper's ad-hoc range is 20-39).

    .venv/bin/python bench/bench_node_throughput.py [--rate 500] [--seconds 4] [--domain 31]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
N_BEACONS = 50
C_OBS = np.diag([0.04, 0.03, 0.01])


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _reliable(depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


# ---------------------------------------------------------------------------------------------
# the relay peer (run as a subprocess: `bench_node_throughput.py --relay`)


def relay_main() -> int:
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data

    rclpy.init()
    node = rclpy.create_node("relay")
    pub = node.create_publisher(Odometry, "beacons", _reliable(100))
    node.create_subscription(Odometry, "observations", pub.publish, qos_profile_sensor_data)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------------------------------------
# load generator and receiver


def observation_messages() -> list:
    """One nav_msgs/Odometry observation per beacon (position on a 5 m circle, C_OBS)."""
    from nav_msgs.msg import Odometry

    from orasis_uncertainty.ros import conversions as cv
    from orasis_uncertainty.se2 import SE2

    cov = np.zeros(36)
    cov[cv.FLAT_2D] = C_OBS.ravel()
    msgs = []
    for b in range(N_BEACONS):
        m = Odometry()
        m.header.frame_id = "base_link"
        m.child_frame_id = f"B{b:02d}"
        ang = 2 * np.pi * b / N_BEACONS
        cv.fill_pose(SE2(5 * np.cos(ang), 5 * np.sin(ang), ang), m.pose.pose)
        m.pose.covariance = cov
        msgs.append(m)
    return msgs


class Load:
    """Publishes observations and matches the beacons messages they cause (by stamp)."""

    def __init__(self, node) -> None:
        from nav_msgs.msg import Odometry

        from orasis_uncertainty.ros import conversions as cv

        self.cv = cv
        self.pub = node.create_publisher(Odometry, "observations", _reliable(100))
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}
        self.latency: list[float] = []
        self.received = 0
        self.recv_times: list[float] = []
        node.create_subscription(Odometry, "beacons", self._on_beacon, _reliable(1000))
        self.tick = 0
        self.templates = observation_messages()

    def _on_beacon(self, msg) -> None:
        now = time.perf_counter()
        key = msg.header.stamp.sec * 10_000 + round(msg.header.stamp.nanosec / 100_000)
        with self.lock:
            self.received += 1
            self.recv_times.append(now)
            t0 = self.sent.pop(key, None)
            if t0 is not None:
                self.latency.append(now - t0)

    def publish_one(self) -> None:
        """One observation of the next beacon (round robin), stamp on a 0.1 ms grid.

        Each beacon is observed at the same pose every time: every observation passes the
        gate and is merged (the work the estimator does per message does not depend on it).
        """
        self.tick += 1
        k = self.tick
        m = self.templates[k % N_BEACONS]
        sec, tenth_ms = 1000 + k // 10_000, k % 10_000
        m.header.stamp.sec = sec
        m.header.stamp.nanosec = tenth_ms * 100_000
        key = sec * 10_000 + tenth_ms
        with self.lock:
            self.sent[key] = time.perf_counter()
        self.pub.publish(m)

    def reset(self) -> None:
        with self.lock:
            self.sent.clear()
            self.latency.clear()
            self.received = 0
            self.recv_times.clear()


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        ev.wait(0.02)


def measure(kind: str, args, ros_node, executor) -> dict[str, float]:
    env = _env(args.domain)
    if kind == "estimator":
        exe = Path(sys.executable).parent / "estimator"
        params = REPO / "bench" / "out" / "bench_node_params.yaml"
        params.parent.mkdir(parents=True, exist_ok=True)
        params.write_text(
            "estimator:\n  ros__parameters:\n"
            "    publish_rate: 1.0\n    max_observation_rate: 100000.0\n"
            "    rate_burst: 1.0\n    diagnostics_period: 1.0\n    log_throttle_period: 5.0\n"
        )
        argv = [str(exe), "--ros-args", "--params-file", str(REPO / "config" / "estimator.yaml")]
        argv += ["--params-file", str(params)]
    else:
        argv = [sys.executable, str(Path(__file__).resolve()), "--relay"]
    proc = subprocess.Popen(
        argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    load = Load(ros_node)
    try:
        _wait(lambda: load.pub.get_subscription_count() > 0, 30.0, f"{kind} to subscribe")
        # prime until answers come back (both discovery directions matched)
        load.reset()
        _wait_prime(load, 20.0)
        # 1. seed the 50 beacons
        load.reset()
        for _ in range(N_BEACONS):
            load.publish_one()
            time.sleep(0.005)
        _wait(lambda: load.received >= N_BEACONS, 20.0, "the 50 seed answers")
        # 2. latency at the paced rate
        load.reset()
        period = 1.0 / args.rate
        n = int(args.rate * args.seconds)
        t0 = time.perf_counter()
        for i in range(n):
            target = t0 + i * period
            while True:
                dt = target - time.perf_counter()
                if dt <= 0:
                    break
                time.sleep(min(dt, 0.0005) if dt > 0.0002 else 0)
            load.publish_one()
        deadline = time.perf_counter() + 2.0
        while time.perf_counter() < deadline and load.received < n:
            time.sleep(0.01)
        with load.lock:
            lat = np.array(load.latency) * 1e3
            answered = len(load.latency) / n  # matched answers (periodic ones excluded)
        # 3. throughput: offered paced at --offered (beyond what either peer can take), so
        # this process's receiver thread is not starved by a flat-out publishing loop
        load.reset()
        period = 1.0 / args.offered
        n = int(args.offered * args.seconds)
        t_start = time.perf_counter()
        for i in range(n):
            target = t_start + i * period
            dt = target - time.perf_counter()
            if dt > 0:
                time.sleep(dt)
            load.publish_one()
        t_end = time.perf_counter()
        time.sleep(0.5)
        offered = n
        with load.lock:
            times = np.array(load.recv_times)
        window = times[(times >= t_start + 0.5) & (times <= t_end)]
        sustained = len(window) / max(t_end - t_start - 0.5, 1e-9)
        return {
            "p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "answered": answered,
            "offered_per_s": offered / (t_end - t_start),
            "sustained_per_s": sustained,
        }
    finally:
        proc.send_signal(2)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        if proc.returncode not in (0, None):
            print(f"{kind} exited {proc.returncode}: {proc.stderr.read()[-2000:]}", file=sys.stderr)


def in_process_cost() -> dict[str, float]:
    """Where the estimator's time goes: the same path as its observation callback, timed per
    step without rclpy (conversion, Estimator.observe = store update, estimate query, output
    message), 50 beacons tracked."""
    from nav_msgs.msg import Odometry

    from orasis_uncertainty.estimator import Estimator, EstimatorConfig
    from orasis_uncertainty.ros import conversions as cv

    est = Estimator(EstimatorConfig(max_observation_rate=1e5, burst=1.0))
    msgs = observation_messages()
    steps = {"conversion": [], "Estimator.observe (store update)": [], "estimate query": []}
    steps["output message"] = []
    k = 0
    for rep in range(6):
        acc = dict.fromkeys(steps, 0.0)
        for _ in range(200):
            k += 1
            m = msgs[k % N_BEACONS]
            cv.seconds_to_stamp(1000 + k * 1e-4, m.header.stamp)
            t0 = time.perf_counter()
            rel = cv.odometry_to_relation(m, 2)
            t1 = time.perf_counter()
            out = est.observe(rel.parent, rel.child, rel.transform, rel.stamp)
            t2 = time.perf_counter()
            ut = est.estimate(out.beacon)
            t3 = time.perf_counter()
            o = Odometry()
            cv.fill_odometry(o, "base_link", out.beacon, est.stamp, ut)
            t4 = time.perf_counter()
            for name, dt in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                acc[name] += dt
        if rep:  # the first round warms up (and seeds the 50 beacons)
            for name in steps:
                steps[name].append(acc[name] / 200 * 1e3)
    out = {name: float(np.median(v)) for name, v in steps.items()}
    out["total"] = sum(out.values())
    return out


def _wait_prime(load: Load, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while load.received == 0:
        if time.monotonic() > deadline:
            raise TimeoutError("no answer from the peer")
        load.publish_one()
        time.sleep(0.05)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--relay", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=500.0, help="paced observations/s")
    ap.add_argument("--seconds", type=float, default=4.0, help="duration of each phase")
    ap.add_argument(
        "--offered", type=float, default=3000.0, help="offered observations/s in phase 3"
    )
    ap.add_argument("--domain", type=int, default=31, help="ROS_DOMAIN_ID (default 31)")
    args = ap.parse_args(argv)
    if args.relay:
        return relay_main()
    os.environ.update(_env(args.domain))
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(domain_id=args.domain)
    results = {}
    for kind in ("relay", "estimator"):
        node = rclpy.create_node(f"bench_load_{kind}")
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        th = threading.Thread(target=ex.spin, daemon=True)
        th.start()
        try:
            results[kind] = measure(kind, args, node, ex)
        finally:
            ex.shutdown(timeout_sec=1.0)
            th.join(timeout=2.0)
            node.destroy_node()
    rclpy.try_shutdown()
    inproc = in_process_cost()
    r, e = results["relay"], results["estimator"]
    print(
        f"# bench_node_throughput: {N_BEACONS} beacons tracked, paced at {args.rate:g} obs/s "
        f"for {args.seconds:g} s, then offered at {args.offered:g} obs/s for {args.seconds:g} s"
    )
    print()
    print(
        "| peer | p50 latency (ms) | p99 latency (ms) | answered at pace | offered (obs/s) "
        "| sustained (obs/s) |"
    )
    print("|---|---|---|---|---|---|")
    for kind, x in results.items():
        print(
            f"| {kind} | {x['p50_ms']:.3f} | {x['p99_ms']:.3f} | {100 * x['answered']:.1f} % "
            f"| {x['offered_per_s']:.0f} | {x['sustained_per_s']:.0f} |"
        )
    ratio = e["sustained_per_s"] / r["sustained_per_s"]
    added = e["p99_ms"] - r["p99_ms"]
    print()
    print(
        f"throughput ratio estimator / relay: {100 * ratio:.1f} % (goal >= 80 %): "
        f"{'met' if ratio >= 0.8 else 'NOT met'}"
    )
    print(
        f"p99 added latency at {args.rate:g} obs/s: {added:.3f} ms (goal <= 2 ms): "
        f"{'met' if added <= 2.0 else 'NOT met'}"
    )
    print()
    print("estimator: in-process cost of one observation, no ROS graph (median of 5 x 200, ms):")
    for name, ms in inproc.items():
        print(f"  {name}: {ms:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
