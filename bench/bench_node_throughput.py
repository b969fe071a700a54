"""Throughput and latency of the ``estimator`` node beside plain rclpy relays.

Peers, each a subprocess in a ROS domain of its own (``--domain`` D, D + 1, D + 2), all with
the same message types and QoS: they subscribe ``observations`` (nav_msgs/Odometry, the
node's ``input_qos()``: best effort, depth 50) and publish ``beacons`` (nav_msgs/Odometry,
reliable, depth 100):

- ``relay``: the plain rclpy relay (SingleThreadedExecutor.spin(), republishes each message);
- ``relay_events``: the same relay on the node's executor (``estimator_node.make_executor``
  and ``estimator_node.spin``: rclpy's EventsExecutor in short slices, or what
  ``ORASIS_EXECUTOR`` selects), so the executor's share can be told apart;
- ``estimator``: the installed ``estimator`` (config/estimator.yaml, ``publish_rate`` from
  ``--publish-rate``, flood limits off): converts each observation, merges it into its store
  (``--beacons``, default 50, tracked) and publishes the touched beacon's new estimate.

This process is the load generator and the receiver (per domain one rclpy context and node,
its executor in a thread); a beacons message is matched to the observation that caused it by
its stamp (the estimator stamps its output with the newest accepted input stamp; periodic
republishing of all beacons is not counted). All peers stay up for the whole run; each of
``--rounds`` rounds measures every peer in turn (the order rotates), so the load of the
shared machine falls on all of them alike. Per peer and round:

1. latency: observations paced at ``--rate`` (default 500/s) for ``--seconds``: p50/p99 of
   publish -> receive of the caused beacons message, and the fraction answered;
2. throughput: observations offered at ``--offered`` (default 3000/s, paced) for
   ``--seconds``: answers received per second after a 0.5 s warm-up (sustained; overload
   drops at the best-effort subscription are part of the measurement).

In both phases the peer's CPU time (user + system, /proc) per answer is recorded too: on this
shared 2-core machine the wall-clock figures swing with the other processes' load, the CPU
cost per message much less, and relay CPU / estimator CPU per answer is what the throughput
ratio would be if each peer had a core of its own (a CPU-bound estimate, printed beside it).

Goal: estimator throughput >= 80 % of the relay's, and p99 added latency (estimator
p99 - relay p99) <= 2 ms at 500 observations/s; printed against both relays (medians over the
rounds). ``--odometry-rate`` adds odometry to the estimator's load (a robot standing still;
each odometry message after observations makes a keyframe of the store's sliding window);
the relays get none; with odometry the bench also prints the estimator's in-process CPU cost
per odometry message and per observation over ``window + 20`` keyframes (the node bench's own
~40 keyframes per round may not fill a long window). ``--window`` and
``--window-resolve-iterations`` set the estimator's store parameters (default: those of
config/estimator.yaml). Loopback only (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST); the three
domain ids are locked like the test harness's (test/ros_harness.py), so no test shares them.

    .venv/bin/python bench/bench_node_throughput.py [--rate 500] [--seconds 2] [--rounds 3]
        [--domain 21] [--publish-rate 1] [--odometry-rate 0] [--estimator-script FILE]
        [--window W] [--window-resolve-iterations K]
"""

from __future__ import annotations

import argparse
import fcntl
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _common import node_env

REPO = Path(__file__).resolve().parent.parent
N_BEACONS = 50  # default of --beacons
C_OBS = np.diag([0.04, 0.03, 0.01])
VARIANTS = 20  # noisy observations per beacon, cycled
SEED = 5
PEERS = ("relay", "relay_events", "estimator")
DOMAIN_LOCK_DIR = Path("/tmp/orasis-ros-domains")  # the test harness's lock files


def _lock_domain(domain: int) -> int:
    """Hold the harness's flock on ``domain`` for the life of this process (fd returned)."""
    DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    fd = os.open(DOMAIN_LOCK_DIR / f"{domain}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SystemExit(f"ROS domain {domain} is in use (locked); pick another --domain") from None
    return fd


def _reliable(depth: int):
    """Reliable, volatile, keep last ``depth``: the node's output QoS."""
    from orasis_uncertainty.ros.estimator_outputs import reliable_qos

    return reliable_qos(depth)


# ---------------------------------------------------------------------------------------------
# the relay peers (run as subprocesses: `bench_node_throughput.py --relay plain|events`)


def _store_params(args) -> dict[str, int | str]:
    """The store parameters given on the command line (unset: config/estimator.yaml's)."""
    out = {}
    if args.window is not None:
        out["window"] = args.window
    if args.window_resolve_iterations is not None:
        out["window_resolve_iterations"] = args.window_resolve_iterations
    if args.window_resolve is not None:
        out["window_resolve"] = args.window_resolve
    if args.window_resolve_every is not None:
        out["window_resolve_every"] = args.window_resolve_every
    return out


def relay_main(kind: str) -> int:
    """A relay: subscribe observations, republish each message on beacons. ``plain`` spins a
    SingleThreadedExecutor; ``events`` the executor the estimator node uses, the same way."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from orasis_uncertainty.ros import estimator_node

    rclpy.init()
    node = rclpy.create_node("relay")
    pub = node.create_publisher(Odometry, "beacons", _reliable(100))
    sub_qos = estimator_node.input_qos()
    node.create_subscription(Odometry, "observations", pub.publish, sub_qos)
    ex = SingleThreadedExecutor() if kind == "plain" else estimator_node.make_executor()
    ex.add_node(node)
    try:
        if kind == "plain":
            ex.spin()
        else:
            estimator_node.spin(ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------------------------------------
# load generator and receiver


def observation_messages(n_beacons: int = N_BEACONS) -> list:
    """VARIANTS noisy nav_msgs/Odometry observations of each of ``n_beacons`` beacons (true
    poses on a 5 m circle; x, y, yaw perturbed by seeded N(0, C_OBS) noise, covariance
    C_OBS), ordered so that message k observes beacon k % n_beacons. With noise the store's
    iterated update iterates as on real data (identical observations stop it after the
    first step)."""
    from nav_msgs.msg import Odometry

    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.ros import conversions as cv

    rng = np.random.default_rng(SEED)
    cov = np.zeros(36)
    cov[cv.FLAT_2D] = C_OBS.ravel()
    msgs = []
    for _ in range(VARIANTS):
        noise = rng.multivariate_normal(np.zeros(3), C_OBS, size=n_beacons)
        for b in range(n_beacons):
            m = Odometry()
            m.header.frame_id = "base_link"
            m.child_frame_id = f"B{b:02d}"
            ang = 2 * np.pi * b / n_beacons
            x, y, yaw = np.array([5 * np.cos(ang), 5 * np.sin(ang), ang]) + noise[b]
            cv.fill_pose(SE2(x, y, yaw), m.pose.pose)
            m.pose.covariance = cov
            msgs.append(m)
    return msgs


class Load:
    """Publishes observations and matches the beacons messages they cause (by stamp)."""

    def __init__(self, node, odometry_rate: float = 0.0, n_beacons: int = N_BEACONS) -> None:
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry

        from orasis_uncertainty.ros import conversions as cv

        self.pub = node.create_publisher(Odometry, "observations", _reliable(100))
        # optional odometry (a robot standing still: identity pose, small covariance)
        self.odometry_period = 1.0 / odometry_rate if odometry_rate > 0 else None
        self.next_odometry = 0.0
        if self.odometry_period is not None:
            self.pub_odometry = node.create_publisher(
                PoseWithCovarianceStamped, "odometry", _reliable(100)
            )
            self.odometry_msg = PoseWithCovarianceStamped()
            self.odometry_msg.header.frame_id = "odom"
            self.odometry_msg.pose.pose.orientation.w = 1.0
            cov = np.zeros(36)
            cov[cv.FLAT_2D] = (np.eye(3) * 1e-6).ravel()
            self.odometry_msg.pose.covariance = cov
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}
        self.latency: list[float] = []
        self.received = 0
        self.answer_times: list[float] = []
        node.create_subscription(Odometry, "beacons", self._on_beacon, _reliable(1000))
        self.tick = 0
        self.templates = observation_messages(n_beacons)

    def _on_beacon(self, msg) -> None:
        now = time.perf_counter()
        key = msg.header.stamp.sec * 10_000 + round(msg.header.stamp.nanosec / 100_000)
        with self.lock:
            self.received += 1
            t0 = self.sent.pop(key, None)
            if t0 is not None:
                self.latency.append(now - t0)
                self.answer_times.append(now)

    def publish_one(self) -> None:
        """One observation of the next beacon (round robin, cycling through its noisy
        variants), stamp on a 0.1 ms grid. A few (about 0.3 %, the chi-square gate's share)
        are refused by the estimator's gate and get no answer."""
        self.tick += 1
        k = self.tick
        m = self.templates[k % len(self.templates)]
        sec, tenth_ms = 1000 + k // 10_000, k % 10_000
        m.header.stamp.sec = sec
        m.header.stamp.nanosec = tenth_ms * 100_000
        key = sec * 10_000 + tenth_ms
        with self.lock:
            self.sent[key] = time.perf_counter()
        self.pub.publish(m)
        if self.odometry_period is not None and time.perf_counter() >= self.next_odometry:
            # stamped just after this observation (the next one is not older than it)
            self.next_odometry = time.perf_counter() + self.odometry_period
            self.odometry_msg.header.stamp.sec = sec
            self.odometry_msg.header.stamp.nanosec = tenth_ms * 100_000 + 50_000
            self.pub_odometry.publish(self.odometry_msg)

    def reset(self) -> None:
        with self.lock:
            self.sent.clear()
            self.latency.clear()
            self.received = 0
            self.answer_times.clear()


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        ev.wait(0.02)


def _wait_prime(load: Load, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while load.received == 0:
        if time.monotonic() > deadline:
            raise TimeoutError("no answer from the peer")
        load.publish_one()
        time.sleep(0.05)


class Peer:
    """One peer process, its domain's rclpy context, load node and receiver thread."""

    def __init__(self, kind: str, domain: int, args) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.kind = kind
        self.proc = subprocess.Popen(
            self._argv(kind, args),
            env=node_env(domain),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(f"bench_load_{kind}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.n_beacons = args.beacons
        self.load = Load(
            self.node, args.odometry_rate if kind == "estimator" else 0.0, args.beacons
        )
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    @staticmethod
    def _argv(kind: str, args) -> list[str]:
        if kind == "estimator":
            exe = Path(sys.executable).parent / "estimator"
            params = REPO / "bench" / "out" / "bench_node_params.yaml"
            params.parent.mkdir(parents=True, exist_ok=True)
            params.write_text(
                "estimator:\n  ros__parameters:\n"
                f"    publish_rate: {float(args.publish_rate)}\n"
                "    max_observation_rate: 100000.0\n    max_odometry_rate: 100000.0\n"
                "    rate_burst: 1.0\n    diagnostics_period: 1.0\n    log_throttle_period: 5.0\n"
                + "".join(f"    {k}: {v}\n" for k, v in _store_params(args).items())
            )
            argv = [str(exe)] if not args.estimator_script else [sys.executable]
            if args.estimator_script:  # another version of the node, for an A/B
                argv.append(str(Path(args.estimator_script).resolve()))
            argv.append("--ros-args")
            argv += ["--params-file", str(REPO / "config" / "estimator.yaml")]
            return [*argv, "--params-file", str(params)]
        relay = "plain" if kind == "relay" else "events"
        return [sys.executable, str(Path(__file__).resolve()), "--relay", relay]

    def prepare(self) -> None:
        """Wait for the match both ways, then seed the beacons (one observation each)."""
        load = self.load
        _wait(lambda: load.pub.get_subscription_count() > 0, 30.0, f"{self.kind} to subscribe")
        load.reset()
        _wait_prime(load, 20.0)
        load.reset()
        n = self.n_beacons
        for _ in range(n):
            load.publish_one()
            time.sleep(0.005)
        _wait(lambda: load.received >= n, 20.0, f"the {n} seed answers of {self.kind}")

    def measure(self, args) -> dict[str, float]:
        """The latency phase, then the throughput phase (see the module docstring)."""
        load = self.load
        load.reset()
        cpu0 = _cpu_seconds(self.proc.pid)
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
        while time.perf_counter() < deadline and len(load.latency) < n:
            time.sleep(0.01)
        with load.lock:
            lat = np.array(load.latency) * 1e3
            answered = len(load.latency) / n
        cpu_paced = (_cpu_seconds(self.proc.pid) - cpu0) / max(len(lat), 1)
        # throughput: offered paced at --offered (beyond what either peer can take), so this
        # process's receiver thread is not starved by a flat-out publishing loop
        load.reset()
        cpu0 = _cpu_seconds(self.proc.pid)
        period = 1.0 / args.offered
        n = int(args.offered * args.seconds)
        t_start = time.perf_counter()
        for i in range(n):
            dt = t_start + i * period - time.perf_counter()
            if dt > 0:
                time.sleep(dt)
            load.publish_one()
        t_end = time.perf_counter()
        time.sleep(0.5)
        with load.lock:
            times = np.array(load.answer_times)
        cpu_loaded = (_cpu_seconds(self.proc.pid) - cpu0) / max(times.size, 1)
        window = times[(times >= t_start + 0.5) & (times <= t_end)]
        return {
            "p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "answered": answered,
            "offered_per_s": n / (t_end - t_start),
            "sustained_per_s": len(window) / max(t_end - t_start - 0.5, 1e-9),
            "cpu_ms_paced": 1e3 * cpu_paced,
            "cpu_ms_loaded": 1e3 * cpu_loaded,
        }

    def close(self) -> None:
        self.proc.send_signal(2)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            print(f"{self.kind} did not stop on SIGINT (killed)", file=sys.stderr)
        if self.proc.returncode != 0:
            err = self.proc.stderr.read()[-2000:]
            print(f"{self.kind} exited {self.proc.returncode}: {err}", file=sys.stderr)
        self.executor.shutdown(timeout_sec=1.0)
        self.thread.join(timeout=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc; 10 ms resolution)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def in_process_cost(n_beacons: int = N_BEACONS) -> dict[str, float]:
    """Where the estimator's time goes: the same path as its observation callback, timed per
    step without rclpy (conversion, Estimator.observe = store update, estimate query, output
    message), ``n_beacons`` beacons tracked; median over 5 x 200 observations, plus the p99
    of the total per observation (a preemption by another process on a loaded machine shows
    up there)."""
    from nav_msgs.msg import Odometry

    from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
    from orasis_uncertainty.ros import conversions as cv

    est = Estimator(EstimatorConfig(max_observation_rate=1e5, rate_burst=1.0))
    msgs = observation_messages(n_beacons)
    steps = {"conversion": [], "Estimator.observe (store update)": [], "estimate query": []}
    steps["output message"] = []
    totals: list[float] = []
    o = Odometry()
    k = 0
    refused = 0
    for rep in range(6):
        acc = dict.fromkeys(steps, 0.0)
        n = 0
        for _ in range(200):
            k += 1
            m = msgs[k % len(msgs)]
            cv.seconds_to_stamp(1000 + k * 1e-4, m.header.stamp)
            t0 = time.perf_counter()
            rel = cv.odometry_to_relation(m, 2)
            t1 = time.perf_counter()
            out = est.observe(rel.parent, rel.child, rel.transform, rel.stamp)
            t2 = time.perf_counter()
            if not out.accepted:  # gated: the node answers nothing
                refused += 1
                continue
            ut = est.estimate(out.beacon)
            t3 = time.perf_counter()
            cv.fill_odometry(o, "base_link", out.beacon, est.stamp, ut)
            t4 = time.perf_counter()
            for name, dt in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                acc[name] += dt
            n += 1
            if rep:
                totals.append(t4 - t0)
        if rep:  # the first round warms up (and seeds the beacons)
            for name in steps:
                steps[name].append(acc[name] / n * 1e3)
    out = {name: float(np.median(v)) for name, v in steps.items()}
    out["total"] = sum(out.values())
    out["p99 of the total per observation"] = float(np.percentile(totals, 99) * 1e3)
    out["refused by the gate (of 1200)"] = float(refused)
    return out


def in_process_keyframes(args) -> dict[str, float]:
    """The estimator with odometry, no ROS graph: the bench's observation stream (``--beacons``,
    ``--rate`` obs/s of stamps) with a standing robot's odometry at ``--odometry-rate`` (every
    message after observations is a keyframe of the store's window), for ``window + 20``
    keyframes (at least 60), so every window size closes at least once, paced in wall time at
    ``--rate``. CPU time
    (``time.thread_time``) per odometry message (mean, p99, max: the worst is a window's
    closing solve) and per observation (mean over the stream, and over the last 25 % of it,
    when the window holds the most keyframes); the wall time of both on this thread (a wait
    for a background re-solve included), and the process's CPU time per answer (the worker
    thread's included)."""
    from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.ros import conversions as cv
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    store = {}
    if args.window is not None:
        store["window"] = args.window
    if args.window_resolve_iterations is not None:
        store["window_resolve_iterations"] = args.window_resolve_iterations or None
    if args.window_resolve is not None:
        store["window_resolve"] = args.window_resolve
    from orasis_uncertainty.ros.estimator_parameters import SPECS

    # unset: the node's defaults (config/estimator.yaml's), as the node bench above runs
    store.setdefault("window_resolve", SPECS["window_resolve"].default)
    store["window_resolve_every"] = (
        args.window_resolve_every
        if args.window_resolve_every is not None
        else SPECS["window_resolve_every"].default
    )
    cfg = EstimatorConfig(max_observation_rate=1e5, max_odometry_rate=1e5, rate_burst=1.0, **store)
    est = Estimator(cfg)
    switch = sys.getswitchinterval()
    if getattr(cfg, "window_resolve", "inline") == "background":  # as the node does
        from orasis_uncertainty.ros.estimator_node import BACKGROUND_SWITCH_INTERVAL

        sys.setswitchinterval(BACKGROUND_SWITCH_INTERVAL)
    msgs = observation_messages(args.beacons)
    for m in msgs:
        m.header.stamp.sec = 1  # the stamp is the stream's (below), not the message's
    rels = [cv.odometry_to_relation(m, 2) for m in msgs]
    per_keyframe = max(1, round(args.rate / args.odometry_rate))
    n_keyframes = max(60, cfg.window + 20)
    odom = UncertainTransform(SE2.identity(), np.eye(3) * 1e-6)
    t_odom: list[float] = []
    t_obs: list[float] = []
    w_odom: list[float] = []  # wall time (a wait for the worker included)
    w_obs: list[float] = []
    cpu0 = time.process_time()
    stamp = 1000.0
    est.odometry(odom, stamp)
    k = 0
    start = time.perf_counter()
    for _ in range(n_keyframes):
        for _ in range(per_keyframe):
            k += 1
            stamp += 1.0 / args.rate
            # paced at --rate, as in the node: the idle time between inputs is what a
            # background re-solve runs in
            while (idle := start + (stamp - 1000.0) - time.perf_counter()) > 0:
                time.sleep(idle)
            rel = rels[k % len(rels)]
            t0, w0 = time.thread_time(), time.perf_counter()
            out = est.observe(rel.parent, rel.child, rel.transform, stamp)
            if out.accepted:
                est.estimate(out.beacon)
            t_obs.append(time.thread_time() - t0)
            w_obs.append(time.perf_counter() - w0)
        stamp += 0.5 / args.rate
        t0, w0 = time.thread_time(), time.perf_counter()
        est.odometry(odom, stamp)
        t_odom.append(time.thread_time() - t0)
        w_odom.append(time.perf_counter() - w0)
    if (settle := getattr(est.store, "settle", None)) is not None:  # (an older store: none)
        settle()
    cpu_all = time.process_time() - cpu0
    sys.setswitchinterval(switch)
    odo = np.array(t_odom[1:]) * 1e3  # the first keyframe seeds the window
    obs = np.array(t_obs) * 1e3
    return {
        "window": float(cfg.window),
        "window_resolve_iterations (0 = to convergence)": float(cfg.window_resolve_iterations or 0),
        "keyframes": float(n_keyframes),
        "observations per keyframe": float(per_keyframe),
        "odometry mean": float(odo.mean()),
        "odometry p50": float(np.percentile(odo, 50)),
        "odometry p99": float(np.percentile(odo, 99)),
        "odometry max": float(odo.max()),
        "observation mean": float(obs.mean()),
        "observation mean, last 25 %": float(obs[3 * obs.size // 4 :].mean()),
        "observation p99": float(np.percentile(obs, 99)),
        "odometry wall p99": float(np.percentile(np.array(w_odom[1:]) * 1e3, 99)),
        "odometry wall max": float(np.max(np.array(w_odom[1:]) * 1e3)),
        "observation wall p99": float(np.percentile(np.array(w_obs) * 1e3, 99)),
        "CPU per answer at --rate (observations + odometry)": float(
            (obs.sum() + odo.sum()) / obs.size
        ),
        "CPU per answer, all threads (with the background re-solves)": float(
            1e3 * cpu_all / obs.size
        ),
    }


def _row(kind: str, rnd: str, x: dict[str, float]) -> str:
    return (
        f"| {kind} | {rnd} | {x['p50_ms']:.3f} | {x['p99_ms']:.3f} | {100 * x['answered']:.1f} % "
        f"| {x['offered_per_s']:.0f} | {x['sustained_per_s']:.0f} | {x['cpu_ms_paced']:.3f} "
        f"| {x['cpu_ms_loaded']:.3f} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--relay", choices=("plain", "events"), help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=500.0, help="paced observations/s")
    ap.add_argument("--seconds", type=float, default=2.0, help="duration of each phase")
    ap.add_argument(
        "--offered", type=float, default=3000.0, help="offered observations/s in phase 2"
    )
    ap.add_argument("--rounds", type=int, default=3, help="rounds over all peers")
    ap.add_argument(
        "--beacons",
        type=int,
        default=N_BEACONS,
        help=f"beacons observed in turn (default {N_BEACONS}; the goal is at 100)",
    )
    ap.add_argument(
        "--publish-rate", type=float, default=1.0, help="the estimator's publish_rate (Hz)"
    )
    ap.add_argument(
        "--domain", type=int, default=21, help="first of three ROS_DOMAIN_IDs (default 21)"
    )
    ap.add_argument(
        "--odometry-rate",
        type=float,
        default=0.0,
        help="also send the estimator odometry at this rate (Hz; default 0: none)",
    )
    ap.add_argument(
        "--estimator-script",
        default="",
        help="run this Python file (e.g. an older estimator_node.py) as the estimator instead "
        "of the installed `estimator`, for an A/B in the same conditions",
    )
    ap.add_argument(
        "--window",
        type=int,
        default=None,
        help="the estimator's window (default: config/estimator.yaml's)",
    )
    ap.add_argument(
        "--window-resolve",
        choices=("inline", "deferred", "background"),
        default=None,
        help="the estimator's window_resolve (default: config/estimator.yaml's)",
    )
    ap.add_argument(
        "--window-resolve-every",
        type=int,
        default=None,
        help="the estimator's window_resolve_every (default: config/estimator.yaml's)",
    )
    ap.add_argument(
        "--window-resolve-iterations",
        type=int,
        default=None,
        help="the estimator's window_resolve_iterations (0 = to convergence; default: "
        "config/estimator.yaml's)",
    )
    args = ap.parse_args(argv)
    if args.relay:
        return relay_main(args.relay)
    from orasis_uncertainty.allocator import retain_freed_memory
    from orasis_uncertainty.blas import bound_blas_threads

    bound_blas_threads()  # as the estimator executable does: the in-process costs are its
    retain_freed_memory()  # (likewise)
    for d in range(args.domain, args.domain + len(PEERS)):
        _lock_domain(d)
    os.environ.update(node_env(args.domain))
    peers: dict[str, Peer] = {}
    results: dict[str, list[dict[str, float]]] = {kind: [] for kind in PEERS}
    try:
        for i, kind in enumerate(PEERS):
            peers[kind] = Peer(kind, args.domain + i, args)
        for peer in peers.values():
            peer.prepare()
        for r in range(args.rounds):
            order = PEERS[r % len(PEERS) :] + PEERS[: r % len(PEERS)]
            for kind in order:
                results[kind].append(peers[kind].measure(args))
    finally:
        for peer in peers.values():
            peer.close()
    inproc = in_process_cost(args.beacons)
    keyframes = in_process_keyframes(args) if args.odometry_rate > 0 else None

    print(
        f"# bench_node_throughput: {args.beacons} beacons tracked, paced at {args.rate:g} obs/s "
        f"for {args.seconds:g} s, then offered at {args.offered:g} obs/s for {args.seconds:g} s; "
        f"{args.rounds} round(s); estimator publish_rate {args.publish_rate:g} Hz; executor "
        f"{os.environ.get('ORASIS_EXECUTOR') or 'events'} (estimator, relay_events); odometry "
        f"to the estimator {args.odometry_rate:g} Hz; estimator "
        f"{args.estimator_script or 'installed'}; store "
        f"{_store_params(args) or 'as in config/estimator.yaml'}"
    )
    print()
    print(
        "| peer | round | p50 latency (ms) | p99 latency (ms) | answered at pace "
        "| offered (obs/s) | sustained (obs/s) | CPU ms / answer at pace | CPU ms / answer loaded |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    med: dict[str, dict[str, float]] = {}
    for kind in PEERS:
        for r, x in enumerate(results[kind]):
            print(_row(kind, str(r + 1), x))
        med[kind] = {k: float(np.median([x[k] for x in results[kind]])) for k in results[kind][0]}
        print(_row(kind, "median", med[kind]))
    est = results["estimator"]
    print()
    for relay in ("relay", "relay_events"):
        pairs = list(zip(est, results[relay], strict=True))
        ratios = [e["sustained_per_s"] / r["sustained_per_s"] for e, r in pairs]
        added = [e["p99_ms"] - r["p99_ms"] for e, r in pairs]
        ratio, add = float(np.median(ratios)), float(np.median(added))
        print(
            f"vs {relay}: throughput ratio {100 * ratio:.1f} % (rounds: "
            f"{', '.join(f'{100 * x:.0f}' for x in ratios)}; goal >= 80 %: "
            f"{'met' if ratio >= 0.8 else 'NOT met'}), p99 added at {args.rate:g} obs/s "
            f"{add:.3f} ms (rounds: {', '.join(f'{x:.1f}' for x in added)}; goal <= 2 ms: "
            f"{'met' if add <= 2.0 else 'NOT met'}) [medians of the rounds]"
        )
    for relay in ("relay", "relay_events"):
        cpu = [
            r["cpu_ms_loaded"] / e["cpu_ms_loaded"]
            for e, r in zip(est, results[relay], strict=True)
        ]
        print(
            f"CPU per answer under load, {relay} / estimator: {100 * float(np.median(cpu)):.1f} % "
            f"(rounds: {', '.join(f'{100 * x:.0f}' for x in cpu)}; the CPU-bound estimate "
            "of the throughput ratio)"
        )
    print()
    print("estimator: in-process cost of one observation, no ROS graph (ms):")
    for name, ms in inproc.items():
        print(f"  {name}: {ms:g}" if name.startswith("refused") else f"  {name}: {ms:.3f}")
    if keyframes is not None:
        print()
        print(
            f"estimator with odometry at {args.odometry_rate:g} Hz, no ROS graph (CPU ms; "
            "thread_time):"
        )
        for name, ms in keyframes.items():
            count = not name.startswith(("odometry ", "observation ", "CPU"))
            print(f"  {name}: {ms:g}" if count else f"  {name}: {ms:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
