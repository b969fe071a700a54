"""Refitting the replay's motion and sensor models against the MRCLAM ground truth
(``replay DATASET --calibrate``): the checks of docs/mrclam.md's "The inputs"."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.datasets.mrclam_stream import DEFAULT_OBSERVATION_INTERVAL
from orasis_uncertainty.models import motion_model as mm

__all__ = ["calibrate"]


def calibrate(
    dataset: Path,
    robots: list[int] | None = None,
    windows: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0),
    horizons: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0, 60.0),
    command_delay: float = mrclam.DEFAULT_COMMAND_DELAY,
) -> str:
    """Refit the motion noise on each window length (pooled over the robots) and report the
    mean / median NEES of dead-reckoned increments against the truth for each horizon."""
    from orasis_uncertainty.geometry import se2 as _se2

    data = mrclam.load_dataset(dataset)
    robots = robots or [int(s) for s in data.robot_subjects]
    runs = []
    lines = []
    for robot in robots:
        run = data.load_robot(robot)
        delay, _ = mrclam.estimate_command_delay(run)
        lines.append(f"robot {robot}: command delay estimate {delay:.1f} s")
        cmd = run.odometry.copy()
        cmd[:, 0] += command_delay
        gt = run.groundtruth
        cmd = cmd[(cmd[:, 0] >= gt[0, 0]) & (cmd[:, 0] <= gt[-1, 0])]
        runs.append((cmd, run.groundtruth_pose(cmd[:, 0])))
    lines += _calibrate_sensor(data, robots)
    keys = ("k_along", "k_lateral", "k_turn", "k_drift")
    for window in windows:
        fits = [
            mm.fit_motion_noise(mm.integrate_commands(c[:, 0], c[:, 1], c[:, 2]), g, window)
            for c, g in runs
        ]
        n = sum(f["windows"] for f in fits)
        pooled = {k: sum(f[k] * f["windows"] for f in fits) / n for k in keys}
        noise = mm.MotionNoise(**pooled)
        row = []
        for horizon in horizons:
            nees = []
            for c, g in runs:
                track = mm.integrate_commands(c[:, 0], c[:, 1], c[:, 2], noise)
                starts = np.arange(track.t[0], track.t[-1] - horizon, 0.5 * horizon)
                for a, b in zip(
                    track.index_at(starts), track.index_at(starts + horizon), strict=True
                ):
                    if b <= a:
                        continue
                    rel, cov = track.increment(int(a), int(b))
                    err = _se2.log(_se2.compose(_se2.inverse(rel), _se2.between(g[a], g[b])))
                    nees.append(float(err @ np.linalg.solve(cov, err)))
            row.append(f"{horizon:g}s {np.mean(nees):.2f}/{np.median(nees):.2f}")
        fitted = ", ".join(f"{k} {pooled[k]:.5f}" for k in keys)
        lines.append(f"fit on {window:g} s windows ({n}): {fitted}")
        lines.append("    mean/median NEES (3 dof) by horizon: " + "  ".join(row))
    return "\n".join(lines)


def _se2_wrap(angle: np.ndarray) -> np.ndarray:
    from orasis_uncertainty.geometry import se2 as _se2

    return _se2.wrap_angle(angle)


def _sensor_residuals(data: mrclam.MrclamDataset, robot: int) -> dict[str, np.ndarray]:
    """Landmark readings of one robot inside its ground truth, with the true range / bearing."""
    run = data.load_robot(robot)
    m = run.measurements
    gt = run.groundtruth
    sel = (m.t >= gt[0, 0]) & (m.t <= gt[-1, 0])
    pose = run.groundtruth_pose(m.t[sel])
    lm = np.array([data.landmarks[int(s)][:2] for s in m.subject[sel]]).reshape(-1, 2)
    d = lm - pose[:, :2]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return {
        "t": m.t[sel],
        "subject": m.subject[sel],
        "range": m.range[sel],
        "bearing": m.bearing[sel],
        "true_range": np.hypot(lx, ly),
        "bearing_error": _se2_wrap(m.bearing[sel] - np.arctan2(ly, lx)),
    }


def _lag_correlation(groups: list[tuple[np.ndarray, np.ndarray]], lag: float) -> float:
    """Correlation of z(t) and z(t + lag) over pairs of readings of one landmark by one robot
    (lag tolerance max(0.15 s, 15 %))."""
    a, b = [], []
    for t, z in groups:
        j = np.searchsorted(t, t + lag)
        i = np.flatnonzero(j < t.size)
        j = j[i]
        ok = np.abs(t[j] - t[i] - lag) < max(0.15, 0.15 * lag)
        a.append(z[i[ok]])
        b.append(z[j[ok]])
    a, b = np.concatenate(a), np.concatenate(b)
    return float(np.corrcoef(a, b)[0, 1]) if a.size > 2 else math.nan


def _calibrate_sensor(data: mrclam.MrclamDataset, robots: list[int]) -> list[str]:
    """Range calibration (pooled and leave-one-robot-out), residual sigmas, time correlation."""
    per = {r: _sensor_residuals(data, r) for r in robots}
    cat = {k: np.concatenate([per[r][k] for r in robots]) for k in per[robots[0]]}
    robot_of = np.concatenate([np.full(per[r]["t"].size, r) for r in robots])

    def robust(x: np.ndarray) -> float:
        return 1.4826 * float(np.median(np.abs(x - np.median(x))))

    cal, res = mm.fit_range_calibration(cat["range"], cat["bearing"], cat["true_range"])
    raw = cat["range"] - cat["true_range"]
    lines = [
        f"range calibration, pooled ({raw.size} readings): d {cal.offset:.4f} m, "
        f"c0 {cal.scale0:.4f}, c2 {cal.scale2:.4f}, c4 {cal.scale4:.4f}; "
        f"|error| > 0.5 m: {np.mean(np.abs(raw) > 0.5):.2%} raw, {np.mean(np.abs(res) > 0.5):.2%} "
        "corrected"
    ]
    if len(robots) > 1:
        for r in robots:
            out = robot_of != r
            loo, _ = mm.fit_range_calibration(
                cat["range"][out], cat["bearing"][out], cat["true_range"][out]
            )
            mine = robot_of == r
            res_r = cat["range"][mine] - (
                loo.offset + cat["true_range"][mine] * loo.scale(cat["bearing"][mine])
            )
            lines.append(
                f"    without robot {r}: d {loo.offset:.4f}, c0 {loo.scale0:.4f}, "
                f"c2 {loo.scale2:.4f}, c4 {loo.scale4:.4f}; robot {r} robust sigma "
                f"{robust(raw[mine]):.3f} -> {robust(res_r):.3f} m, median "
                f"{np.median(raw[mine]):+.3f} -> {np.median(res_r):+.3f} m"
            )
    bins = ((0.0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 5.0), (5.0, 9.0))
    row = []
    for lo, hi in bins:
        q = (cat["true_range"] >= lo) & (cat["true_range"] < hi)
        if np.count_nonzero(q) > 10:
            row.append(
                f"{np.median(cat['true_range'][q]):.1f} m "
                f"{robust(raw[q]):.3f}->{robust(res[q]):.3f}"
            )
    lines.append("    robust range sigma by range bin (raw -> corrected): " + ", ".join(row))
    # sigma_r = floor + slope r: weighted (by readings) fit of the bins, floor fixed
    centre, sd, weight = [], [], []
    for lo, hi in bins:
        q = (cat["true_range"] >= lo) & (cat["true_range"] < hi)
        if np.count_nonzero(q) > 10:
            centre.append(float(np.median(cat["true_range"][q])))
            sd.append(robust(res[q]))
            weight.append(float(np.count_nonzero(q)))
    centre, sd, weight = np.array(centre), np.array(sd), np.array(weight)
    floor = mm.RangeBearingNoise().range_sigma0
    slope = float(np.sum(weight * centre * (sd - floor)) / np.sum(weight * centre**2))
    lines.append(f"    range sigma fit {floor:g} m + {slope:.4f} r")
    lines.append(f"    robust bearing sigma {robust(cat['bearing_error']):.4f} rad")
    noise = mm.RangeBearingNoise()
    z_r = res / noise.range_sigma(cat["true_range"])
    z_b = cat["bearing_error"] / noise.bearing_sigma
    for name, z in (("range (corrected)", z_r), ("bearing", z_b)):
        groups = []
        for r in robots:
            for lm in np.unique(cat["subject"]):
                q = np.flatnonzero((robot_of == r) & (cat["subject"] == lm) & (np.abs(z) < 4.0))
                if q.size >= 3:
                    groups.append((cat["t"][q], z[q]))
        corr = [
            f"{lag:g}s {_lag_correlation(groups, lag):.2f}" for lag in (0.25, 1, 2, 4, 5, 8, 16, 32)
        ]
        lines.append(f"    time correlation of {name} errors: " + " ".join(corr))
        rho = _lag_correlation(groups, DEFAULT_OBSERVATION_INTERVAL)
        lines.append(
            f"    -> AR(1) correlation time with that rho at {DEFAULT_OBSERVATION_INTERVAL:g} s: "
            f"{-DEFAULT_OBSERVATION_INTERVAL / math.log(rho):.1f} s"
        )
    return lines
