"""How a MRCLAM replay is judged against the ground truth (pure numpy; docs/mrclam.md).

:func:`evaluate` gives the landmark, inter-landmark, NEES and dead-reckoning figures of a
:class:`ReplayResult`, the placement floor (:func:`placement_floor`: the landmark error the
dead-reckoned pose at the first kept reading alone causes) and the band of the mean NEES for
landmarks that share that placement error (from the joint covariance of the batch optimum of
the same inputs, :func:`batch_reference`), with the verdict. :func:`batch_summary` compares
the estimator with that batch optimum.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.datasets.mrclam_stream import (
    ANCHOR_VARIANCE,
    ReplayStream,
    estimator_config,
    reading_model,
)
from orasis_uncertainty.evaluation import batch_reference as batch
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.evaluation.batch_reference import BatchReference

__all__ = [
    "ReplayResult",
    "batch_reference",
    "batch_summary",
    "evaluate",
    "placement_floor",
]


@dataclass
class ReplayResult:
    """Estimates at the end and along the way, and the counts of the run."""

    stream: ReplayStream
    mode: str
    beacons: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (mean (2,), parent cov) in odom
    history: list[tuple[float, dict[str, tuple[np.ndarray, np.ndarray]]]]
    trajectory: np.ndarray  # (n, 4): stamp, x, y, theta of the estimated base in odom
    rejected: dict[str, int]
    accepted: dict[str, int]
    run_time: float
    warnings: dict[str, int] = field(default_factory=dict)  # the estimator's (e.g. recovery)


# ------------------------------------------------------------------ evaluation


def evaluate(result: ReplayResult, batch: BatchReference | None = None) -> dict[str, Any]:
    """The summary: landmark, inter-landmark, NEES and dead-reckoning figures, the placement
    floor (:func:`placement_floor`) and the band of the mean NEES under the landmarks' shared
    errors (from the joint covariance of ``batch``, the :func:`batch_reference` of the same
    stream, solved here when not given)."""
    s = result.stream
    errors = ev.beacon_errors(result.beacons, s.truth, s.anchor_pose)
    nees = np.array([e.nees for e in errors])
    world = {e.name: e.estimate for e in errors}
    inter = ev.interlandmark_errors(world, s.truth)
    summary: dict[str, Any] = {
        "dataset": str(s.options.dataset),
        "robot": s.options.robot,
        "mode": result.mode,
        "span_s": float(s.stamps[-1] - s.stamps[0]),
        "landmarks_seen": len(errors),
        "landmark_rmse_m": ev.rmse([e.distance for e in errors]),
        "landmark_max_error_m": max((e.distance for e in errors), default=math.nan),
        "interlandmark_rmse_m": ev.rmse(inter),
        "interlandmark_pairs": int(inter.size),
    }
    if len(errors) >= 2:
        # diagnostic only: the map's shape after the least-squares rigid fit to the truth
        est_xy = np.array([e.estimate for e in errors])
        true_xy = np.array([e.truth for e in errors])
        fit = ev.best_fit_alignment(est_xy, true_xy)
        moved = ev.align_points(fit, est_xy)
        summary["landmark_rmse_best_fit_m"] = ev.position_rmse(moved, true_xy)
        summary["best_fit_rotation_rad"] = float(fit[2])
    summary.update(ev.nees_summary(nees, dof=2))
    if errors and s.obs_stamp.size:
        if batch is None:
            batch = batch_reference(s)
        band = ev.mean_nees_band_shared(_joint_world(s, batch, [e.name for e in errors]), seed=0)
        summary["nees_band_shared"] = list(band)
        summary["nees_consistent_shared"] = bool(band[0] <= summary["mean_nees"] <= band[1])
        summary["nees_verdict"] = ev.nees_verdict(summary["mean_nees"], band)
        summary.update(placement_floor(s, [e.name for e in errors], result.beacons))
    summary["dead_reckoning_rmse_m"] = _trajectory_rmse(s, s.track_t, s.track_pose)
    if result.trajectory.size:
        summary["estimator_trajectory_rmse_m"] = _trajectory_rmse(
            s, result.trajectory[:, 0], result.trajectory[:, 1:]
        )
    summary["rejected"] = {k: int(v) for k, v in sorted(result.rejected.items())}
    summary["accepted"] = {k: int(v) for k, v in sorted(result.accepted.items())}
    summary["warnings"] = {k: int(v) for k, v in sorted(result.warnings.items())}
    summary["counts"] = dict(s.raw_counts)
    summary["run_time_s"] = result.run_time
    summary["landmarks"] = [
        {
            "name": e.name,
            "error_m": e.distance,
            "bound_3sigma_m": e.bound_3sigma,
            "nees": e.nees,
            "estimate": e.estimate.tolist(),
            "truth": e.truth.tolist(),
        }
        for e in errors
    ]
    o = s.options
    summary["model"] = {
        "command_delay_s": o.command_delay,
        "odom_period_s": o.odom_period,
        "motion_noise": dataclasses.asdict(o.motion_noise),
        "sensor_noise": dataclasses.asdict(o.sensor_noise),
        "gate_probability": o.gate_probability,
        "observation_interval_s": o.observation_interval,
        "range_calibration": dataclasses.asdict(o.range_calibration),
        "correlation_time_s": o.correlation_time,
        "bearing_correlation_time_s": o.bearing_correlation_time,
        "observation_inflation": list(s.inflation),
        "window": estimator_config(o).window,
        "window_resolve_iterations": estimator_config(o).window_resolve_iterations,
    }
    return summary


def batch_reference(
    stream: ReplayStream, iterations: int = 30, gate_rounds: int = 50
) -> BatchReference:
    """Full-batch optimum of the replay's own inputs (:func:`evaluation.batch_reference.
    batch_reference` of the stream, with the replay's gate, anchor variance and reading
    model)."""
    return batch.batch_reference(
        batch.BatchInputs.from_stream(
            stream, stream.options.gate_probability, reading_model(stream.options)
        ),
        iterations=iterations,
        gate_rounds=gate_rounds,
        anchor_variance=ANCHOR_VARIANCE,
    )


def _joint_world(stream: ReplayStream, batch: BatchReference, order: list[str]) -> np.ndarray:
    """The batch's joint landmark covariance, rotated into the world frame (the anchor's
    rotation per block) and restricted to the landmarks ``order`` (in that order)."""
    _, names, joint, _ = batch
    order = [n for n in order if n in names]
    c, s_ = math.cos(stream.anchor_pose[2]), math.sin(stream.anchor_pose[2])
    big = np.kron(np.eye(len(names)), np.array([[c, -s_], [s_, c]]))
    idx = [names.index(n) for n in order]
    sel = np.concatenate([[2 * k, 2 * k + 1] for k in idx]) if idx else np.zeros(0, int)
    return (big @ joint @ big.T)[np.ix_(sel, sel)]


def batch_summary(
    stream: ReplayStream,
    result: ReplayResult | None = None,
    batch: BatchReference | None = None,
) -> dict[str, Any]:
    """The batch reference's landmark metrics, beside the estimator's (``--batch-reference``).

    ``batch`` is :func:`batch_reference` of ``stream`` (solved here when not given). With the
    estimator's ``result`` it also reports how far the estimator is from the batch (no ground
    truth involved): the RMS distance of the landmark estimates in the odometry frame and the
    mean ratio of their covariance traces (estimator / batch).
    """
    if batch is None:
        batch = batch_reference(stream)
    beacons, names, _, gated = batch
    errors = ev.beacon_errors(beacons, stream.truth, stream.anchor_pose)
    world = {e.name: e.estimate for e in errors}
    out: dict[str, Any] = {
        "landmark_rmse_m": ev.rmse([e.distance for e in errors]),
        "interlandmark_rmse_m": ev.rmse(ev.interlandmark_errors(world, stream.truth)),
        "mean_nees": float(np.mean([e.nees for e in errors])) if errors else math.nan,
        "gated": gated,
    }
    if errors:
        joint_world = _joint_world(stream, batch, [e.name for e in errors])
        out["mean_nees_band_shared"] = list(ev.mean_nees_band_shared(joint_world, seed=0))
        out["nees_band"] = list(ev.nees_summary(np.array([e.nees for e in errors]))["nees_band"])
    common = [n for n in names if n in result.beacons] if result is not None else []
    if common and result is not None:
        diff = [result.beacons[n][0] - beacons[n][0] for n in common]
        out["estimator_minus_batch_rms_m"] = ev.rmse(np.linalg.norm(diff, axis=1))
        out["covariance_trace_ratio"] = float(
            np.mean([np.trace(result.beacons[n][1]) / np.trace(beacons[n][1]) for n in common])
        )
    return out


def _groundtruth_in_odom(s: ReplayStream, t: float) -> np.ndarray:
    """The robot's true pose (x, y, theta) at ``t`` in the odometry frame (interpolated, the
    heading unwrapped; clamped to the ground truth of the span)."""
    from orasis_uncertainty.geometry import se2 as g

    gt = s.groundtruth
    if gt.shape[0] == 0:
        raise ValueError("no ground truth inside the replayed span")
    x, y, heading = mrclam.interpolate_groundtruth(gt, t)
    world = np.array([x, y, g.wrap_angle(float(heading))], dtype=float)
    return g.compose(g.inverse(np.asarray(s.anchor_pose, dtype=float)), world)


def placement_floor(
    s: ReplayStream,
    names: list[str] | None = None,
    estimates: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """The landmark RMSE that the dead-reckoning error at the first kept reading alone causes.

    The odometry frame is the robot's pose at the first stamp; the only factor between that
    pose and the rest of the problem is the odometry up to the first kept landmark reading
    (every later factor links poses and landmarks that the first reading already ties
    together, and is unchanged by moving all of them rigidly). Whatever an estimator does with
    the readings, its map is therefore placed in the odometry frame by the dead-reckoned pose
    at that reading: a map exact relative to the robot there would still carry the errors
    ``evaluation.placement_errors(DR pose, true pose, landmarks)``. Their RMS over the
    landmarks ``names`` (default: every landmark read) is ``placement_floor_m``: the error the
    model's own optimum (``--batch-reference``) has when its map is exact relative to the
    robot at that reading. A diagnostic against the truth, like the landmark RMSE itself; the
    z-score compares the dead-reckoned heading error with the motion model's sigma there.
    With the landmark ``estimates`` (odometry frame, as ``ReplayResult.beacons``) it also gives
    ``placement.landmark_rmse_placement_removed_m``: their RMSE after undoing that rigid
    placement (E^-1 applied, E = DR pose . true pose^-1 at the first reading), i.e. the error
    of the map relative to the robot's true pose at its first reading.
    """
    if s.obs_stamp.size == 0:
        return {}
    k = int(s.obs_after[0])
    t1 = float(s.obs_stamp[0])
    dr = np.asarray(s.poses[k], dtype=float)
    true = _groundtruth_in_odom(s, t1)
    if names is None:
        names = sorted(set(s.obs_name))
    names = [n for n in names if n in s.truth]
    from orasis_uncertainty.geometry import se2 as g

    inv_anchor = g.inverse(np.asarray(s.anchor_pose, dtype=float))
    lm = np.array([g.compose(inv_anchor, np.array([*s.truth[n], 0.0]))[:2] for n in names]).reshape(
        -1, 2
    )
    errors = ev.placement_errors(dr, true, lm)
    removed = math.nan
    if estimates is not None:
        # E^-1 = true . DR^-1: placing the estimated map from the true pose instead of DR
        est = np.array([np.asarray(estimates[n][0], dtype=float)[:2] for n in names]).reshape(-1, 2)
        moved = est + ev.placement_errors(true, dr, est)
        removed = ev.rmse(np.linalg.norm(moved - lm, axis=1))
    cov = s.parent_covs[k]
    heading_error = float(g.wrap_angle(dr[2] - true[2]))
    heading_sigma = math.sqrt(max(float(cov[2, 2]), 0.0))
    return {
        "placement_floor_m": ev.rmse(np.linalg.norm(errors, axis=1)),
        "placement": {
            "first_reading_s": t1 - s.t0,
            "first_reading_landmark": s.obs_name[0],
            "dead_reckoning_heading_error_rad": heading_error,
            "dead_reckoning_heading_sigma_rad": heading_sigma,
            "dead_reckoning_heading_z": heading_error / heading_sigma
            if heading_sigma > 0
            else math.nan,
            "dead_reckoning_position_error_m": float(np.hypot(*(dr[:2] - true[:2]))),
            "dead_reckoning_position_sigma_m": math.sqrt(max(float(cov[0, 0] + cov[1, 1]), 0.0)),
            "landmarks": len(names),
            "landmark_rmse_placement_removed_m": removed,
        },
    }


def _trajectory_rmse(s: ReplayStream, t: np.ndarray, pose: np.ndarray) -> float:
    """Position RMSE of an odom-frame trajectory against ground truth, on the GT stamps."""
    gt = s.groundtruth
    if gt.shape[0] == 0 or t.size == 0:
        return math.nan
    gt = gt[(gt[:, 0] >= t[0]) & (gt[:, 0] <= t[-1])]
    if gt.shape[0] == 0:
        return math.nan
    x = np.interp(gt[:, 0], t, pose[:, 0])
    y = np.interp(gt[:, 0], t, pose[:, 1])
    world = ev.align_points(s.anchor_pose, np.stack([x, y], axis=1))
    return ev.position_rmse(world, gt[:, 1:3])
