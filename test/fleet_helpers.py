"""Helpers shared by the fleet calibration tests (test_fleet_range_bias,
test_fleet_odometry_gain): a simulated scene's landmark error and the NEES of its map."""

from __future__ import annotations

import numpy as np

from orasis_uncertainty.estimation.fleet import WORLD_FRAME, FleetEstimator, keyframe_name
from orasis_uncertainty.geometry import se2 as g


def landmark_rmse(scene, est: FleetEstimator) -> float:
    """RMS distance [m] of the estimator's landmarks from the scene's true ones."""
    names, mean, _cov = est.landmark_map()
    truth = np.array([scene.landmarks[n] for n in names])
    return float(np.sqrt(np.mean(np.sum((mean - truth) ** 2, axis=1))))


def add_map_and_pose_nees(scene, est: FleetEstimator, robots, totals: dict) -> None:
    """Add to ``totals["landmarks"]`` the NEES of all landmarks jointly and to
    ``totals["poses"]`` that of each robot's final keyframe pose, each as ``[sum, dof]``."""
    names, mean, cov = est.landmark_map()
    e = (mean - np.array([scene.landmarks[n] for n in names])).ravel()
    totals["landmarks"][0] += float(e @ np.linalg.solve(cov, e))
    totals["landmarks"][1] += e.size
    for r in robots:
        stamps_kf = est.keyframes(r)[0]
        ut = est.store.relation(WORLD_FRAME, keyframe_name(r, len(stamps_kf) - 1))
        m = ut.mean
        stamps, true = scene.truth[r]
        true_pose = true[int(np.searchsorted(stamps, stamps_kf[-1]))]
        xi = g.log(g.compose(g.inverse(np.array([m.x, m.y, m.theta])), true_pose))
        totals["poses"][0] += float(xi @ np.linalg.solve(ut.cov, xi))
        totals["poses"][1] += 3
