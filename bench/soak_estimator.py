"""Soak test of the installed ``estimator`` node (not part of CI): hours-long behaviour in
minutes, under a multiple of the nominal load with hostile messages mixed in.

Nominal load (a robot with 10 Hz odometry and a 10 Hz landmark sensor seeing 5 of 50
beacons): odometry at 10 Hz, 5 observations per odometry step (50 observations/s), one
relations_in message per second; ``--load 2`` (default) doubles the rates. The robot drives
a circle of 4 m radius at 0.5 m/s; odometry is exact (the node's ``motion_model``
covariance applies), observations are the true relative poses with seeded Gaussian noise of
their stated covariance, all stamped with the wall clock.

Hostile messages (``--hostile`` of the observations, default 5 %), drawn from: stamps -5 s,
2^31-1, 100 s old; NaN / 1e308 coordinates; variances of 1e-300; names with a comma, with a
control character, 10 kB long, or new every time (then stamped 5 s old); truncated CDR; a
180 degree roll; odometry stamped in the far future. None of them may change the map: the
script fails (exit 1) if a time jump is counted, a beacon is lost or an internal error
counted.

Printed every ``--report`` seconds: elapsed time, the node's resident memory (RSS), the
observations it accepted per second (its /diagnostics), answer latency (publish of an
observation to receipt of the answer stamped with that observation's stamp on ``beacons``;
an answer stamped newer, because odometry of the next step was taken first, is not
matched, so "matched/s" is a lower bound of the answers) p50 / p99 / max, beacons tracked,
refusals. Memory is "flat after warm-up"
when the RSS of the last reports stays within a few MB.

    python bench/soak_estimator.py --minutes 30 --load 2
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from _common import node_env

REPO = Path(__file__).resolve().parent.parent
N_BEACONS = 50
SIGMA = np.array([0.05, 0.05, 0.02])  # observation noise: x, y [m], yaw [rad]


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def _qos(depth: int):
    """Reliable, volatile, keep last ``depth``: the node's output QoS."""
    from orasis_uncertainty.ros.estimator_outputs import reliable_qos

    return reliable_qos(depth)


class Soak:
    """The load: publishers, the scene, the latency bookkeeping and the hostile mix."""

    def __init__(self, node, args) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry

        self.args = args
        self.rng = np.random.default_rng(args.seed)
        self.pub_odo = node.create_publisher(PoseWithCovarianceStamped, "odometry", _qos(100))
        self.pub_obs = node.create_publisher(Odometry, "observations", _qos(1000))
        self.pub_rel = node.create_publisher(Odometry, "relations_in", _qos(100))
        node.create_subscription(Odometry, "beacons", self._on_beacon, _qos(1000), raw=True)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, _qos(10))
        angles = np.linspace(0.0, 2 * np.pi, N_BEACONS, endpoint=False)
        radii = 4.0 + self.rng.uniform(-2.0, 2.0, N_BEACONS)
        self.beacons = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
        self.lock = threading.Lock()
        self.sent: dict[tuple[str, int], float] = {}  # (beacon, stamp ns) -> publish time
        self.latencies: list[float] = []
        self.answers = 0
        self.values: dict[str, str] = {}
        self.hostile_sent = 0
        self.messages_sent = 0

    # -- outputs ----------------------------------------------------------------------------
    def _on_beacon(self, data: bytes) -> None:
        from orasis_uncertainty.ros.odometry_cdr import odometry_view

        now = time.perf_counter()
        view = odometry_view(data)
        if view is None:
            return
        key = (view.child_frame_id, view.header.stamp.sec * 10**9 + view.header.stamp.nanosec)
        with self.lock:
            sent = self.sent.pop(key, None)
            if sent is not None:
                self.latencies.append(now - sent)
                self.answers += 1

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name.endswith(": estimator"):
                self.values = {kv.key: kv.value for kv in st.values}

    # -- inputs -----------------------------------------------------------------------------
    def base_pose(self, t: float) -> tuple[float, float, float]:
        a = 0.125 * t  # 0.5 m/s on a 4 m circle
        return 4.0 * math.sin(a), 4.0 - 4.0 * math.cos(a), a

    def step(self, t_wall: float, k: int) -> None:
        """One odometry message and its observations, stamped ``t_wall``."""
        from geometry_msgs.msg import PoseWithCovarianceStamped

        from orasis_uncertainty.geometry.se2 import SE2
        from orasis_uncertainty.ros import conversions as conv
        from orasis_uncertainty.ros.odometry_cdr import odometry_bytes
        from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

        x, y, th = self.base_pose(t_wall - self.t0)
        odo = PoseWithCovarianceStamped()
        odo.header.frame_id = "odom"
        conv.seconds_to_stamp(t_wall, odo.header.stamp)
        conv.fill_pose(SE2(x, y, th), odo.pose.pose)
        cov = np.zeros(36)
        cov[[0, 7, 35]] = 1e-4
        odo.pose.covariance = cov
        self.pub_odo.publish(odo)
        self.messages_sent += 1
        base = SE2(x, y, th)
        C = np.diag(SIGMA**2)
        for j in range(self.args.per_step):
            i = (k * self.args.per_step + j) % N_BEACONS
            bx, by = self.beacons[i]
            rel = base.inverse() @ SE2(bx, by, 0.0)
            noisy = SE2(*(rel.to_array() + self.rng.normal(0.0, SIGMA)))
            stamp = t_wall + 1e-4 * (j + 1)
            st = conv.seconds_to_stamp
            holder = type("S", (), {})()
            st(stamp, holder)
            name = f"b{i}"
            data = odometry_bytes("base_link", name, stamp, UncertainTransform(noisy, C))
            with self.lock:
                self.sent[(name, holder.sec * 10**9 + holder.nanosec)] = time.perf_counter()
            self.pub_obs.publish(data)
            self.messages_sent += 1
            if self.rng.random() < self.args.hostile:
                self.hostile(t_wall)

    def relation(self, t_wall: float) -> None:
        from orasis_uncertainty.geometry.se2 import SE2
        from orasis_uncertainty.ros.odometry_cdr import odometry_bytes
        from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

        d = self.beacons[1] - self.beacons[0]
        ut = UncertainTransform(SE2(d[0], d[1], 0.0), np.diag([0.01, 0.01, 0.01]))
        self.pub_rel.publish(odometry_bytes("b0", "b1", t_wall, ut))
        self.messages_sent += 1

    def hostile(self, t_wall: float) -> None:
        from geometry_msgs.msg import PoseWithCovarianceStamped

        from orasis_uncertainty.geometry.se2 import SE2
        from orasis_uncertainty.ros import conversions as conv
        from orasis_uncertainty.ros.odometry_cdr import odometry_bytes
        from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

        C = np.diag(SIGMA**2)
        kind = int(self.rng.integers(0, 13))
        self.hostile_sent += 1
        self.messages_sent += 1
        good = UncertainTransform(SE2(1.0, 1.0, 0.0), C)
        if kind == 0:
            data = odometry_bytes("base_link", "b3", -5.0, good)
        elif kind == 1:
            data = odometry_bytes("base_link", "b3", 2.0**31 - 1, good)
        elif kind == 2:
            data = odometry_bytes("base_link", "b3", t_wall - 100.0, good)
        elif kind in (3, 11):
            from nav_msgs.msg import Odometry
            from rclpy.serialization import serialize_message

            m = Odometry()
            conv.fill_odometry(m, "base_link", "b4", t_wall, good)
            if kind == 3:
                m.pose.pose.position.x = math.nan
            else:  # a roll of 180 degrees in 2D
                o = m.pose.pose.orientation
                o.x, o.y, o.z, o.w = 1.0, 0.0, 0.0, 0.0
            data = serialize_message(m)
        elif kind == 4:
            data = odometry_bytes(
                "base_link", "b4", t_wall, UncertainTransform(SE2(1e308, 0, 0), C)
            )
        elif kind == 5:
            data = odometry_bytes(
                "base_link", "b5", t_wall, UncertainTransform(SE2(1, 1, 0), np.eye(3) * 1e-300)
            )
        elif kind == 6:
            data = odometry_bytes("base_link", "ctl\x07name", t_wall, good)
        elif kind == 7:
            data = odometry_bytes("base_link", "a,b", t_wall, good)
        elif kind == 8:
            data = odometry_bytes("base_link", "x" * 10_000, t_wall, good)
        elif kind == 9:  # a new name each time, stamped 5 s old
            data = odometry_bytes("base_link", f"n{self.hostile_sent}", t_wall - 5.0, good)
        elif kind == 10:
            data = odometry_bytes("base_link", "b6", t_wall, good)[:380]
        else:
            odo = PoseWithCovarianceStamped()
            odo.header.frame_id = "odom"
            odo.header.stamp.sec = 2**31 - 1
            odo.pose.pose.orientation.w = 1.0
            self.pub_odo.publish(odo)
            return
        self.pub_obs.publish(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        epilog="Exit code 0 when the node kept every beacon, counted no time jump and no "
        "internal error, and exited 0 with its map saved; 1 otherwise.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--minutes", type=float, default=30.0, help="run time [min]")
    ap.add_argument(
        "--load", type=float, default=2.0, help="multiple of the nominal rates (1 = a 10 Hz robot)"
    )
    ap.add_argument(
        "--per-step", type=int, default=5, help="observations per odometry step (at --load 1)"
    )
    ap.add_argument(
        "--hostile", type=float, default=0.05, help="share of the observations that are hostile"
    )
    ap.add_argument("--report", type=float, default=60.0, help="seconds between report rows")
    ap.add_argument(
        "--domain",
        type=int,
        default=int(os.environ.get("ROS_DOMAIN_ID", "77")),
        help="ROS_DOMAIN_ID of the node and the script ($ROS_DOMAIN_ID if set, else 77)",
    )
    ap.add_argument("--seed", type=int, default=13, help="seed of the noise and hostile draws")
    args = ap.parse_args(argv)

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    workdir = Path(tempfile.mkdtemp(prefix="orasis-soak-"))
    params = workdir / "soak.yaml"
    params.write_text(
        "estimator:\n  ros__parameters:\n    odometry_covariance: motion_model\n"
        f"    map_file: {str(workdir / 'map.db')!r}\n    diagnostics_period: 1.0\n"
    )
    exe = Path(sys.executable).parent / "estimator"
    cmd = [str(exe), "--ros-args", "--params-file", str(REPO / "config" / "estimator.yaml")]
    proc = subprocess.Popen(
        [*cmd, "--params-file", str(params)],
        env=node_env(args.domain),
        stdout=subprocess.DEVNULL,
        stderr=open(workdir / "estimator.log", "w"),  # noqa: SIM115 (lives with the process)
    )
    context = Context()
    rclpy.init(context=context, domain_id=args.domain)
    node = rclpy.create_node("soak_load", context=context)
    soak = Soak(node, args)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    deadline = time.time() + 60.0
    while soak.pub_obs.get_subscription_count() == 0 or not soak.values:
        if time.time() > deadline or proc.poll() is not None:
            print("soak: the estimator did not come up", file=sys.stderr)
            return 1
        time.sleep(0.1)

    rate = 10.0 * args.load
    print(
        f"soak: {args.minutes:g} min at {args.load:g}x nominal (odometry {rate:g} Hz, "
        f"{rate * args.per_step:g} observations/s of {N_BEACONS} beacons, "
        f"{100 * args.hostile:g} % hostile); estimator pid {proc.pid}, log {workdir}"
    )
    print(
        "| t [min] | RSS [MB] | accepted obs/s | matched/s | latency p50 [ms] | p99 [ms] "
        "| max [ms] | beacons | refused | time jumps | internal errors |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    soak.t0 = time.time()
    end = soak.t0 + 60.0 * args.minutes
    next_report = soak.t0 + args.report
    k = 0
    failed = []
    last_answers = 0
    last_accepted = int(soak.values.get("accepted.observation", "0"))
    last_report_t = soak.t0
    try:
        while time.time() < end and proc.poll() is None:
            t_next = soak.t0 + k / rate
            delay = t_next - time.time()
            if delay > 0:
                time.sleep(delay)
            now = time.time()
            soak.step(now, k)
            if k % int(rate) == 0:
                soak.relation(now)
            k += 1
            if now >= next_report:
                with soak.lock:
                    lat = np.array(soak.latencies) * 1e3
                    soak.latencies.clear()
                    answers = soak.answers
                    # forget observations whose answer never came (refused, or out-raced)
                    old = time.perf_counter() - 10.0
                    soak.sent = {key: t for key, t in soak.sent.items() if t > old}
                v = soak.values
                rss = _rss_mb(proc.pid)
                p50, p99, pmax = (
                    (np.percentile(lat, 50), np.percentile(lat, 99), lat.max())
                    if lat.size
                    else (math.nan,) * 3
                )
                accepted = int(v.get("accepted.observation", "0"))
                span = now - last_report_t
                print(
                    f"| {(now - soak.t0) / 60:.1f} | {rss:.1f} | "
                    f"{(accepted - last_accepted) / span:.1f} | "
                    f"{(answers - last_answers) / span:.1f} | {p50:.2f} | "
                    f"{p99:.2f} | {pmax:.1f} | {v.get('beacons_tracked')} | "
                    f"{v.get('rejected_total')} | {v.get('warnings.time_jump', '0')} | "
                    f"{v.get('rejected.internal_error', '0')} |",
                    flush=True,
                )
                last_answers, last_accepted, last_report_t = answers, accepted, now
                next_report += args.report
                if v.get("warnings.time_jump", "0") != "0":
                    failed.append("a time jump was believed")
                if v.get("rejected.internal_error", "0") != "0":
                    failed.append("internal errors")
                if int(v.get("beacons_tracked", "0")) < N_BEACONS and now - soak.t0 > 30:
                    failed.append(f"beacons lost ({v.get('beacons_tracked')})")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = -9
        executor.shutdown(timeout_sec=1.0)
        spinner.join(timeout=5.0)  # a thread left spinning aborts the interpreter at exit
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    v = soak.values
    print(
        f"soak: {soak.messages_sent} messages sent ({soak.hostile_sent} hostile); refusals "
        + ", ".join(f"{k[9:]} {n}" for k, n in sorted(v.items()) if k.startswith("rejected."))
    )
    print(f"soak: estimator exit code {code}; map saved: {(workdir / 'map.db').exists()}")
    if code != 0:
        failed.append(f"exit code {code}")
    for reason in dict.fromkeys(failed):
        print(f"soak: FAILED: {reason}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
