"""``orasis-demo``: the simulator and the estimator over ROS topics, judged against the truth.

Starts the installed ``simulator`` and ``estimator`` executables as subprocesses in one ROS
domain of their own (``--domain-id``, default $ROS_DOMAIN_ID or 47; discovery LOCALHOST),
listens to the estimator's ``beacons`` (asked for in the odometry frame, ``output_frame:
odom``) and ``relations`` (``odom:base_link``, the estimated robot pose), and to the
simulator's ground truth. While it runs it prints progress; at the end it prints one row per
beacon (error against the truth, the 3-sigma bound of the estimate, NEES of the position with
2 degrees of freedom) with the mean NEES and its chi-square 95 % band, and writes a PNG
figure (trajectories, beacons with 95 % ellipses against the truth, NEES over time).

Frames: everything is compared in the odometry frame (the robot's start pose), whose true
pose in the world the simulator publishes on ``ground_truth/odom``.
"""

from __future__ import annotations

import argparse
import json
import math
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

from . import evaluation as ev
from . import se2
from .statistics import chi2_quantile

__all__ = ["DemoResult", "main", "run_demo"]


class DemoResult:
    """What the demo collected and computed."""

    def __init__(self) -> None:
        self.beacons: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # odom frame
        self.beacon_yaw: dict[str, tuple[float, float]] = {}  # yaw, variance (full pose)
        self.truth_world: dict[str, np.ndarray] = {}  # (x, y, yaw)
        self.world_odom: np.ndarray | None = None
        self.truth_path: list[tuple[float, float, float]] = []  # stamp, x, y (world)
        self.odometry_path: list[tuple[float, float, float]] = []  # stamp, x, y (odom)
        self.estimate_path: list[tuple[float, float, float]] = []  # stamp, x, y (odom)
        self.history: list[tuple[float, float, int]] = []  # stamp, mean NEES, beacons
        self.rows: list[dict[str, Any]] = []
        self.summary: dict[str, Any] = {}
        self.lock = threading.Lock()

    def truth_in_odom(self) -> dict[str, np.ndarray]:
        if self.world_odom is None:
            return {}
        inv = se2.inverse(self.world_odom)
        return {n: se2.compose(inv, p) for n, p in self.truth_world.items()}

    def errors(self) -> list[ev.BeaconError]:
        truth = {n: p[:2] for n, p in self.truth_in_odom().items()}
        return ev.beacon_errors(dict(self.beacons), truth, np.zeros(3))


def _write_params(path: Path, params: dict[str, Any]) -> None:
    lines = ["estimator:", "  ros__parameters:"]
    for key, value in params.items():
        lines.append(f"    {key}: {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n")


def _ros_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    return env


def _executable(name: str) -> str:
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def run_demo(
    duration: float = 60.0,
    time_scale: float = 4.0,
    seed: int = 1,
    num_beacons: int = 6,
    full_pose_fraction: float = 0.34,
    domain_id: int | None = None,
    figure: Path | None = Path("orasis_demo.png"),
    progress: bool = True,
    sim_params: dict[str, Any] | None = None,
) -> DemoResult:
    """Run simulator + estimator for ``duration`` simulated seconds; return the result."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from .ros import conversions as conv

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
            [_executable("estimator"), "--ros-args", "--params-file", str(params_file)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=(workdir / "estimator.log").open("w"),
        )
        procs.append(estimator)
        # wait until the estimator is on the graph (its beacons publisher is visible)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and node.count_publishers("beacons") == 0:
            if estimator.poll() is not None:
                raise RuntimeError(
                    f"estimator exited ({estimator.returncode}): "
                    + (workdir / "estimator.log").read_text()[-2000:]
                )
            executor.spin_once(timeout_sec=0.05)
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
        cmd = [_executable("simulator"), "--ros-args"]
        for key, value in params.items():
            cmd += ["-p", f"{key}:={value}"]
        simulator = subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=(workdir / "simulator.log").open("w")
        )
        procs.append(simulator)
        last_print = 0.0
        wall_limit = time.monotonic() + duration / time_scale + 60.0
        while simulator.poll() is None and time.monotonic() < wall_limit:
            executor.spin_once(timeout_sec=0.05)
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
            executor.spin_once(timeout_sec=0.05)
        _record_history(result)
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
    _summarize(result, time.monotonic() - started)
    if figure is not None:
        _figure(result, figure)
    return result


def _record_history(result: DemoResult) -> None:
    with result.lock:
        errors = result.errors()
        stamp = result.odometry_path[-1][0] if result.odometry_path else math.nan
    if errors and math.isfinite(stamp):
        result.history.append((stamp, float(np.mean([e.nees for e in errors])), len(errors)))


def _print_progress(result: DemoResult, duration: float) -> None:
    if not result.odometry_path:
        print("[demo] waiting for the simulator ...", file=sys.stderr, flush=True)
        return
    t = result.odometry_path[-1][0] - result.odometry_path[0][0]
    nees = f", mean NEES {result.history[-1][1]:.2f}" if result.history else ""
    print(
        f"[demo] simulated {t:5.1f} / {duration:g} s, {len(result.beacons)} beacons tracked{nees}",
        file=sys.stderr,
        flush=True,
    )


def _summarize(result: DemoResult, run_time: float) -> None:
    errors = result.errors()
    truth = result.truth_in_odom()
    rows = []
    for e in errors:
        row = {
            "beacon": e.name,
            "error_m": e.distance,
            "bound_3sigma_m": e.bound_3sigma,
            "nees": e.nees,
            # inside the 3-sigma (99.73 %) ellipse of its estimate
            "within_3sigma": bool(e.nees <= chi2_quantile(0.9973, 2)),
        }
        if e.name in result.beacon_yaw and e.name in truth:
            yaw, var = result.beacon_yaw[e.name]
            row["yaw_error_rad"] = float(se2.wrap_angle(yaw - truth[e.name][2]))
            row["yaw_bound_3sigma_rad"] = 3.0 * math.sqrt(var)
        rows.append(row)
    result.rows = rows
    nees = np.array([e.nees for e in errors])
    summary: dict[str, Any] = {
        "beacons_seen": len(errors),
        "beacons_in_scene": len(result.truth_world),
        "run_time_s": run_time,
    }
    summary.update(ev.nees_summary(nees, dof=2))
    summary["position_rmse_m"] = ev.rmse([e.distance for e in errors])
    if result.odometry_path and result.truth_path and result.world_odom is not None:
        summary["dead_reckoning_rmse_m"] = _path_rmse(result, result.odometry_path)
        if result.estimate_path:
            summary["estimator_trajectory_rmse_m"] = _path_rmse(result, result.estimate_path)
    result.summary = summary


def _path_rmse(result: DemoResult, path: list[tuple[float, float, float]]) -> float:
    p = np.array(sorted(path))
    tr = np.array(sorted(result.truth_path))
    inv = se2.inverse(result.world_odom)
    truth_odom = (
        tr[:, 1:3]
        @ np.array([[math.cos(inv[2]), math.sin(inv[2])], [-math.sin(inv[2]), math.cos(inv[2])]])
        + inv[:2]
    )
    t = tr[:, 0]
    keep = (t >= p[0, 0]) & (t <= p[-1, 0])
    if not keep.any():
        return math.nan
    x = np.interp(t[keep], p[:, 0], p[:, 1])
    y = np.interp(t[keep], p[:, 0], p[:, 2])
    return ev.position_rmse(np.stack([x, y], axis=1), truth_odom[keep])


def format_table(result: DemoResult) -> str:
    """The per-beacon table and the summary lines."""
    lines = [f"{'beacon':<12}{'error [m]':>10}{'3-sigma [m]':>13}{'NEES (2)':>10}{'yaw err':>9}"]
    for row in result.rows:
        yaw = f"{row['yaw_error_rad']:>9.3f}" if "yaw_error_rad" in row else f"{'-':>9}"
        lines.append(
            f"{row['beacon']:<12}{row['error_m']:>10.3f}{row['bound_3sigma_m']:>13.3f}"
            f"{row['nees']:>10.2f}{yaw}"
        )
    s = result.summary
    if s.get("nees_trials", 0):
        lo, hi = s["nees_band"]
        lines.append(
            f"mean NEES {s['mean_nees']:.2f} over {s['beacons_seen']} beacons; chi-square 95 % "
            f"band [{lo:.2f}, {hi:.2f}]: {'inside' if s['nees_consistent'] else 'OUTSIDE'}"
        )
        lines.append(f"beacon position RMSE {s['position_rmse_m']:.3f} m")
    else:
        lines.append("no beacon estimate received")
    if "dead_reckoning_rmse_m" in s:
        traj = s.get("estimator_trajectory_rmse_m", math.nan)
        lines.append(
            f"robot position RMSE: dead reckoning {s['dead_reckoning_rmse_m']:.3f} m, "
            f"estimator {traj:.3f} m"
        )
    return "\n".join(lines)


def _figure(result: DemoResult, path: Path) -> Path | None:
    try:
        from . import plotting

        plotting._pyplot()
    except ImportError as exc:
        print(f"[demo] no figure: {exc}", file=sys.stderr)
        return None
    if result.world_odom is None:
        return None
    wo = result.world_odom

    def to_world(path: list[tuple[float, float, float]]) -> np.ndarray | None:
        if not path:
            return None
        p = np.array(sorted(path))[:, 1:3]
        return ev.align_points(wo, p)

    errors = ev.beacon_errors(
        dict(result.beacons), {n: p[:2] for n, p in result.truth_in_odom().items()}, wo * 0.0
    )
    beacons = [
        plotting.BeaconPlot(
            e.name,
            ev.align_points(wo, e.estimate),
            _rotate_cov(e.cov, wo[2]),
            result.truth_world[e.name][:2],
        )
        for e in errors
    ]
    hist = np.array(result.history) if result.history else np.zeros((0, 3))
    t0 = result.odometry_path[0][0] if result.odometry_path else 0.0
    s = result.summary
    note = ""
    if s.get("nees_trials", 0):
        note = (
            f"mean NEES {s['mean_nees']:.2f} (95 % band {s['nees_band'][0]:.2f}-"
            f"{s['nees_band'][1]:.2f}), beacon RMSE {s['position_rmse_m']:.3f} m"
        )
    return plotting.map_figure(
        plotting.MapFigure(
            title="orasis demo: simulator + estimator over ROS",
            beacons=beacons,
            truth_path=np.array(sorted(result.truth_path))[:, 1:3] if result.truth_path else None,
            dead_reckoning_path=to_world(result.odometry_path),
            estimate_path=to_world(result.estimate_path),
            nees_t=hist[:, 0] - t0,
            nees_mean=hist[:, 1],
            nees_count=hist[:, 2].astype(int),
            note=note,
        ),
        path,
    )


def _rotate_cov(cov: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    r = np.array([[c, -s], [s, c]])
    return r @ cov @ r.T


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="orasis-demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    parser.add_argument("--time-scale", type=float, default=4.0, help="x real time")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--beacons", type=int, default=6)
    parser.add_argument("--full-pose-fraction", type=float, default=0.34)
    parser.add_argument("--domain-id", type=int, default=None)
    parser.add_argument("--figure", type=Path, default=Path("orasis_demo.png"))
    parser.add_argument("--json", type=Path, default=None, help="write the table as JSON")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.duration <= 0 or args.time_scale <= 0:
        print("orasis-demo: --duration and --time-scale must be > 0", file=sys.stderr)
        return 2
    try:
        result = run_demo(
            duration=args.duration,
            time_scale=args.time_scale,
            seed=args.seed,
            num_beacons=args.beacons,
            full_pose_fraction=args.full_pose_fraction,
            domain_id=args.domain_id,
            figure=args.figure,
            progress=not args.quiet,
        )
    except (RuntimeError, ValueError) as exc:
        print(f"orasis-demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(format_table(result))
    if args.figure is not None and args.figure.exists():
        print(f"figure: {args.figure}")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"beacons": result.rows, "summary": result.summary}, indent=2) + "\n"
        )
    return 0 if result.rows else 1


if __name__ == "__main__":
    sys.exit(main())
