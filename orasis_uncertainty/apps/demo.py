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
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.apps.cli import HelpFormatter, description
from orasis_uncertainty.blas import bound_blas_threads
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.geometry import se2
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = ["DemoResult", "format_table", "main"]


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
        self.interrupted = False  # stopped by Ctrl-C / SIGTERM before the simulator finished

    def truth_in_odom(self) -> dict[str, np.ndarray]:
        if self.world_odom is None:
            return {}
        inv = se2.inverse(self.world_odom)
        return {n: se2.compose(inv, p) for n, p in self.truth_world.items()}

    def errors(self) -> list[ev.BeaconError]:
        truth = {n: p[:2] for n, p in self.truth_in_odom().items()}
        return ev.beacon_errors(dict(self.beacons), truth, np.zeros(3))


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
        from orasis_uncertainty.evaluation import plotting

        plotting.pyplot()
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


#: The demo's output folder unless --output names one (in the current directory; the
#: repository's .gitignore covers it).
DEFAULT_OUTPUT = Path("orasis_demo")


def main(argv: list[str] | None = None) -> int:
    bound_blas_threads()
    parser = argparse.ArgumentParser(
        prog="orasis-demo", description=description(__doc__), formatter_class=HelpFormatter
    )
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    parser.add_argument(
        "--time-scale", type=float, default=4.0, help="at most this many times real time"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the scene and its noise")
    parser.add_argument("--beacons", type=int, default=6, help="beacons in the scene")
    parser.add_argument(
        "--full-pose-fraction",
        type=float,
        default=0.34,
        help="share of the beacons whose orientation is measured too",
    )
    parser.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS domain of the demo's nodes (default: $ROS_DOMAIN_ID, else 47)",
    )
    parser.add_argument(
        "--output",
        type=Path,
        default=DEFAULT_OUTPUT,
        metavar="DIR",
        help="folder for demo.png and demo.json (created)",
    )
    parser.add_argument(
        "--figure", type=Path, default=None, help="the PNG's path (default: DIR/demo.png)"
    )
    parser.add_argument("--no-figure", action="store_true", help="write no PNG")
    parser.add_argument(
        "--json", type=Path, default=None, help="the JSON's path (default: DIR/demo.json)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    if args.figure is None:
        args.figure = args.output / "demo.png"
    if args.json is None:
        args.json = args.output / "demo.json"
    if args.duration <= 0 or args.time_scale <= 0:
        print("orasis-demo: --duration and --time-scale must be > 0", file=sys.stderr)
        return 2
    from orasis_uncertainty.apps.demo_runner import run_demo

    def on_term(signum, frame):  # SIGTERM ends the demo like Ctrl-C: children stopped too
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)

    try:
        result = run_demo(
            duration=args.duration,
            time_scale=args.time_scale,
            seed=args.seed,
            num_beacons=args.beacons,
            full_pose_fraction=args.full_pose_fraction,
            domain_id=args.domain_id,
            figure=None if args.no_figure else args.figure,
            progress=not args.quiet,
        )
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"orasis-demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    if result.interrupted:
        print("orasis-demo: interrupted; the estimates so far:", file=sys.stderr)
    print(format_table(result))
    if not args.no_figure and args.figure.exists():
        print(f"figure: {args.figure}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"beacons": result.rows, "summary": result.summary}, indent=2) + "\n"
        )
    if result.interrupted:
        return 130
    return 0 if result.rows else 1


if __name__ == "__main__":
    sys.exit(main())
