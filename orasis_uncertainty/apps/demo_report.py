"""What ``orasis-demo`` collects and how it judges it (no ROS here; the runner collects).

Frames: the estimator answers in the odometry frame (the robot's start pose); the truth of the
scene is in the world frame, and the odometry frame's true pose in it (``world_odom``) carries
one into the other. Errors are computed in the world frame (NEES does not depend on it).

The verdict: the beacons are seen from one moving robot, so their errors share the robot's
pose errors and their NEES values are not independent trials. The mean NEES is judged against
its 95 % band under the beacons' joint covariance, taken from the batch optimum of the same
readings (:mod:`orasis_uncertainty.evaluation.batch_reference`;
:func:`~orasis_uncertainty.evaluation.metrics.mean_nees_band_shared`, seeded); the chi-square
band of independent trials is shown beside it for comparison.
"""

from __future__ import annotations

import math
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.evaluation.batch_reference import BatchInputs, batch_reference
from orasis_uncertainty.geometry import se2
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = [
    "DemoInputs",
    "DemoResult",
    "demo_figure",
    "format_table",
    "print_progress",
    "record_history",
    "summarize",
]

#: Samples of the seeded Monte Carlo behind the band of the mean NEES (its seed is 0).
BAND_SAMPLES = 20000


@dataclass
class DemoInputs:
    """What the estimator was fed (for the batch reference): per odometry message its pose
    and ROS covariance, per position reading the index of the odometry message it follows,
    the beacon, the point in the base frame and its 2x2 covariance."""

    poses: list[np.ndarray] = field(default_factory=list)
    parent_covs: list[np.ndarray] = field(default_factory=list)
    obs_after: list[int] = field(default_factory=list)
    obs_name: list[str] = field(default_factory=list)
    obs_point: list[np.ndarray] = field(default_factory=list)
    obs_cov: list[np.ndarray] = field(default_factory=list)

    def batch_inputs(self, gate_probability: float) -> BatchInputs:
        return BatchInputs(
            np.array(self.poses).reshape(-1, 3),
            np.array(self.parent_covs).reshape(-1, 3, 3),
            np.array(self.obs_after, dtype=int),
            list(self.obs_name),
            np.array(self.obs_point).reshape(-1, 2),
            np.array(self.obs_cov).reshape(-1, 2, 2),
            gate_probability,
        )


class DemoResult:
    """What the demo collected and computed."""

    def __init__(self) -> None:
        self.beacons: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # odom frame
        self.beacon_stamps: dict[str, float] = {}
        self.beacon_yaw: dict[str, tuple[float, float]] = {}  # yaw, variance (full pose)
        self.truth_world: dict[str, np.ndarray] = {}  # (x, y, yaw)
        self.world_odom: np.ndarray | None = None
        self.truth_path: list[tuple[float, float, float]] = []  # stamp, x, y (world)
        self.odometry_path: list[tuple[float, float, float]] = []  # stamp, x, y (odom)
        self.estimate_path: list[tuple[float, float, float]] = []  # stamp, x, y (odom)
        self.history: list[tuple[float, float, int]] = []  # stamp, mean NEES, beacons
        self.inputs = DemoInputs()
        self.gate_probability = 0.997
        self.rows: list[dict[str, Any]] = []
        self.summary: dict[str, Any] = {}
        self.lock = threading.Lock()
        self.interrupted = False  # stopped by Ctrl-C / SIGTERM before the scene ended

    def truth_in_odom(self) -> dict[str, np.ndarray]:
        if self.world_odom is None:
            return {}
        inv = se2.inverse(self.world_odom)
        return {n: se2.compose(inv, p) for n, p in self.truth_world.items()}

    def errors(self) -> list[ev.BeaconError]:
        truth = {n: p[:2] for n, p in self.truth_in_odom().items()}
        with self.lock:
            beacons = dict(self.beacons)
        return ev.beacon_errors(beacons, truth, np.zeros(3))


def record_history(result: DemoResult, stamp: float) -> None:
    """Append the mean NEES of the beacons estimated so far, at the simulated ``stamp``."""
    errors = result.errors()
    if errors and math.isfinite(stamp):
        result.history.append((stamp, float(np.mean([e.nees for e in errors])), len(errors)))


def print_progress(result: DemoResult, duration: float) -> None:
    """One progress line on stderr."""
    if not result.odometry_path:
        print("[demo] waiting for the estimator ...", file=sys.stderr, flush=True)
        return
    t = result.odometry_path[-1][0] - result.odometry_path[0][0]
    nees = f", mean NEES {result.history[-1][1]:.2f}" if result.history else ""
    print(
        f"[demo] simulated {t:5.1f} / {duration:g} s, {len(result.beacons)} beacons tracked{nees}",
        file=sys.stderr,
        flush=True,
    )


def _shared_band(result: DemoResult, names: list[str]) -> tuple[float, float] | None:
    """The 95 % band of the mean NEES of ``names`` under the batch optimum's joint covariance."""
    if not result.inputs.obs_after:
        return None
    try:
        _, order, joint, _ = batch_reference(result.inputs.batch_inputs(result.gate_probability))
    except (ValueError, np.linalg.LinAlgError):
        return None
    keep = [order.index(n) for n in names if n in order]
    if len(keep) != len(names):
        return None
    sel = np.concatenate([[2 * k, 2 * k + 1] for k in keep])
    return ev.mean_nees_band_shared(joint[np.ix_(sel, sel)], samples=BAND_SAMPLES, seed=0)


def summarize(result: DemoResult, run_time: float) -> None:
    """Fill ``result.rows`` (one per beacon) and ``result.summary`` (means, bands, verdict)."""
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
    band = _shared_band(result, [e.name for e in errors]) if errors else None
    if band is not None:
        summary["nees_band_shared"] = list(band)
        summary["nees_band_shared_samples"] = BAND_SAMPLES
    summary["nees_verdict"] = ev.nees_verdict(summary["mean_nees"], band or (math.nan, math.nan))
    summary["position_rmse_m"] = ev.rmse([e.distance for e in errors])
    if result.odometry_path and result.truth_path and result.world_odom is not None:
        summary["dead_reckoning_rmse_m"] = _path_rmse(result, result.odometry_path)
        if result.estimate_path:
            summary["estimator_trajectory_rmse_m"] = _path_rmse(result, result.estimate_path)
    result.summary = summary


def _path_rmse(result: DemoResult, path: list[tuple[float, float, float]]) -> float:
    assert result.world_odom is not None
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


def verdict_lines(summary: dict[str, Any]) -> list[str]:
    """The verdict and what it means, as printed under the table."""
    lines = [
        f"mean NEES {summary['mean_nees']:.2f} over {summary['beacons_seen']} beacons "
        "(2 dof each: 2 on average when the covariances are right)"
    ]
    return lines + ev.verdict_lines(
        summary,
        label="verdict: ",
        indent="  ",
        shared="for beacons that share the robot's errors (joint covariance of the batch "
        "optimum of the same readings)",
        independent="the chi-square band if the beacons were independent",
        missing="none (no joint covariance of the beacons to judge by)",
    )


def format_table(result: DemoResult) -> str:
    """The per-beacon table, the verdict and the summary lines."""
    lines = [f"{'beacon':<12}{'error [m]':>10}{'3-sigma [m]':>13}{'NEES (2)':>10}{'yaw err':>9}"]
    for row in result.rows:
        yaw = f"{row['yaw_error_rad']:>9.3f}" if "yaw_error_rad" in row else f"{'-':>9}"
        lines.append(
            f"{row['beacon']:<12}{row['error_m']:>10.3f}{row['bound_3sigma_m']:>13.3f}"
            f"{row['nees']:>10.2f}{yaw}"
        )
    s = result.summary
    if s.get("nees_trials", 0):
        lines += verdict_lines(s)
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


def demo_figure(result: DemoResult, path: Path) -> Path | None:
    """The demo's PNG (trajectories, beacons with 95 % ellipses, mean NEES over time with the
    final band and verdict); None without matplotlib or without a scene."""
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

    beacons = [
        plotting.BeaconPlot(e.name, e.estimate, e.cov, e.truth)
        for e in ev.beacon_errors(
            dict(result.beacons), {n: p[:2] for n, p in result.truth_world.items()}, wo
        )
    ]
    hist = np.array(result.history) if result.history else np.zeros((0, 3))
    t0 = result.odometry_path[0][0] if result.odometry_path else 0.0
    s = result.summary
    note = ""
    if s.get("nees_trials", 0):
        note = f"mean NEES {s['mean_nees']:.2f}"
        if "nees_band_shared" in s:
            lo, hi = s["nees_band_shared"]
            note += f", 95 % band (shared errors) {lo:.2f}-{hi:.2f}: {s['nees_verdict']}"
        note += f"\nbeacon RMSE {s['position_rmse_m']:.3f} m"
    return plotting.map_figure(
        plotting.MapFigure(
            title="orasis demo: the simulated scene into the estimator node over ROS",
            beacons=beacons,
            truth_path=np.array(sorted(result.truth_path))[:, 1:3] if result.truth_path else None,
            dead_reckoning_path=to_world(result.odometry_path),
            estimate_path=to_world(result.estimate_path),
            nees_t=hist[:, 0] - t0,
            nees_mean=hist[:, 1],
            nees_count=hist[:, 2].astype(int),
            note=note,
            shared_band=tuple(s["nees_band_shared"]) if "nees_band_shared" in s else None,
        ),
        path,
    )
