"""Accuracy and consistency metrics of beacon maps against ground truth (pure numpy).

Frames: the estimator's beacon estimates live in its anchor frame (for a replay, the odometry
frame = the robot's pose at its first odometry stamp). ``anchor_pose`` is that frame's true
pose (x, y, theta) in the world frame of the ground truth; estimates are carried into the
world frame with it (an SE(2) alignment fixed by the first ground-truth pose, never fitted to
the estimates). Beacon covariances are 2x2 position covariances in the anchor frame's axes
(the ROS / parent convention); they are rotated with the anchor.

NEES of a position-only landmark: e^T P^-1 e with 2 degrees of freedom; for n consistent
landmarks the mean NEES lies in ``statistics.nees_band(2, n)`` with probability 0.95.
Inter-landmark distances need no alignment at all. When the landmarks' errors are correlated
(a map that shares the robot's error at its first sighting), their NEES values are not
independent trials: ``mean_nees_band_shared`` gives the band of the mean under a joint
covariance (seeded Monte Carlo).

The placement of a map against the odometry frame is set by the robot's pose at its first
landmark reading: nothing but the odometry before that reading links the start pose to the
landmarks, so the error of that dead-reckoned pose moves the whole map rigidly, whatever the
later readings are. ``placement_errors`` gives the landmark errors this alone would cause.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from orasis_uncertainty.uncertainty.statistics import nees_band

__all__ = [
    "BeaconError",
    "align_points",
    "beacon_errors",
    "best_fit_alignment",
    "interlandmark_errors",
    "mean_nees_band_shared",
    "natural_key",
    "nees_summary",
    "nees_verdict",
    "placement_errors",
    "position_rmse",
    "rmse",
    "three_sigma_bound",
    "verdict_lines",
]


@dataclass(frozen=True)
class BeaconError:
    """Error of one beacon estimate against its truth, in the world frame."""

    name: str
    estimate: np.ndarray  # (2,) world frame
    truth: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2) world frame
    error: np.ndarray  # (2,) estimate - truth

    @property
    def distance(self) -> float:
        return float(np.hypot(self.error[0], self.error[1]))

    @property
    def nees(self) -> float:
        return float(self.error @ np.linalg.solve(self.cov, self.error))

    @property
    def bound_3sigma(self) -> float:
        return three_sigma_bound(self.cov)


def three_sigma_bound(cov: np.ndarray) -> float:
    """3 sqrt(largest eigenvalue): the semi-major axis of the 3-sigma ellipse, metres."""
    cov = np.asarray(cov, dtype=float)
    return 3.0 * math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1]), 0.0))


def _check_pose(pose: np.ndarray, name: str = "anchor_pose") -> np.ndarray:
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{name} must be a finite (x, y, theta), got {pose!r}")
    return pose


def align_points(anchor_pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World coordinates R p + t of (..., 2) anchor-frame points for anchor_pose (x, y, th)."""
    anchor_pose = _check_pose(anchor_pose)
    c, s = math.cos(anchor_pose[2]), math.sin(anchor_pose[2])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(points, dtype=float) @ rot.T + anchor_pose[:2]


def natural_key(name: str) -> tuple:
    """Sort key that orders the digit runs of a name by value: ``landmark_6`` before
    ``landmark_10`` (plain text order puts ``landmark_10`` first)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def beacon_errors(
    estimates: dict[str, tuple[np.ndarray, np.ndarray]],
    truth: dict[str, np.ndarray],
    anchor_pose: np.ndarray,
) -> list[BeaconError]:
    """Per-beacon errors for every estimated beacon that has a truth, in the natural order of
    their names (:func:`natural_key`).

    ``estimates`` maps a name to (mean (2,), cov (2, 2)) in the anchor frame; ``truth`` maps
    a name to its world position (2,). A covariance that is not symmetric positive definite
    raises ValueError naming the beacon.
    """
    anchor_pose = _check_pose(anchor_pose)
    c, s = math.cos(anchor_pose[2]), math.sin(anchor_pose[2])
    rot = np.array([[c, -s], [s, c]])
    out = []
    for name in sorted(estimates, key=natural_key):
        if name not in truth:
            continue
        mean, cov = estimates[name]
        mean = np.asarray(mean, dtype=float).reshape(2)
        cov = np.asarray(cov, dtype=float).reshape(2, 2)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError(f"beacon {name}: non-finite estimate")
        if not np.allclose(cov, cov.T, atol=1e-9 * max(1.0, float(np.abs(cov).max()))):
            raise ValueError(f"beacon {name}: covariance is not symmetric")
        if np.linalg.eigvalsh(cov)[0] <= 0.0:
            raise ValueError(f"beacon {name}: covariance is not positive definite")
        world = rot @ mean + anchor_pose[:2]
        world_cov = rot @ cov @ rot.T
        true = np.asarray(truth[name], dtype=float).reshape(2)
        out.append(BeaconError(name, world, true, world_cov, world - true))
    return out


def best_fit_alignment(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The SE(2) pose (x, y, theta) minimizing sum |R e_i + t - g_i|^2 (2-D Kabsch, no scale).

    A diagnostic of the map's shape only (it uses the truth to align): the metrics of the
    replay align with the first ground-truth pose instead.
    """
    e = np.asarray(estimated, dtype=float).reshape(-1, 2)
    g = np.asarray(truth, dtype=float).reshape(-1, 2)
    if e.shape != g.shape or e.shape[0] < 2:
        raise ValueError("best_fit_alignment: need two matching (N >= 2, 2) point arrays")
    ce, cg = e.mean(axis=0), g.mean(axis=0)
    de, dg = e - ce, g - cg
    theta = math.atan2(
        float(np.sum(de[:, 0] * dg[:, 1] - de[:, 1] * dg[:, 0])),
        float(np.sum(de[:, 0] * dg[:, 0] + de[:, 1] * dg[:, 1])),
    )
    c, s = math.cos(theta), math.sin(theta)
    t = cg - np.array([[c, -s], [s, c]]) @ ce
    return np.array([t[0], t[1], theta])


def placement_errors(
    estimated_pose: np.ndarray, true_pose: np.ndarray, landmarks: np.ndarray
) -> np.ndarray:
    """Landmark position errors (n, 2) caused by placing a perfect map from a wrong pose.

    ``true_pose`` and ``estimated_pose`` are the robot's true and estimated SE(2) poses
    (x, y, theta) in one frame F (a replay's odometry frame), ``landmarks`` the true (n, 2)
    landmark positions in F. A map that is exact relative to the robot, placed in F from the
    estimated pose, puts each landmark at E l with the rigid motion E = estimated . true^-1;
    the result is E l - l. (A pure heading error d about the robot's position p gives
    |E l - l| = 2 sin(|d| / 2) |l - p|; a pure position error e gives e for every landmark.)
    """
    est = _check_pose(estimated_pose, "estimated_pose")
    true = _check_pose(true_pose, "true_pose")
    pts = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    if not np.all(np.isfinite(pts)):
        raise ValueError("placement_errors: landmarks must be finite (n, 2)")
    # E l = R_e R_t^T (l - t_t) + t_e
    ct, st = math.cos(true[2]), math.sin(true[2])
    local = (pts - true[:2]) @ np.array([[ct, -st], [st, ct]])  # R_t^T (l - t_t), row-wise
    return align_points(est, local) - pts


def interlandmark_errors(
    estimates: dict[str, np.ndarray], truth: dict[str, np.ndarray]
) -> np.ndarray:
    """Estimated minus true distance for every pair of estimated beacons with a truth."""
    names = sorted(n for n in estimates if n in truth)
    errors = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            est = np.linalg.norm(np.asarray(estimates[a])[:2] - np.asarray(estimates[b])[:2])
            true = np.linalg.norm(np.asarray(truth[a])[:2] - np.asarray(truth[b])[:2])
            errors.append(est - true)
    return np.asarray(errors, dtype=float)


def rmse(values: ArrayLike) -> float:
    """Root mean square of the values (NaN for an empty array)."""
    values = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(values**2))) if values.size else math.nan


def position_rmse(estimated_xy: np.ndarray, true_xy: np.ndarray) -> float:
    """RMS of the Euclidean position error of matched (N, 2) arrays."""
    estimated_xy = np.asarray(estimated_xy, dtype=float)
    true_xy = np.asarray(true_xy, dtype=float)
    if estimated_xy.shape != true_xy.shape or estimated_xy.shape[-1] != 2:
        raise ValueError("position_rmse: arrays must both be (N, 2)")
    return rmse(np.linalg.norm(estimated_xy - true_xy, axis=-1))


def nees_summary(nees: np.ndarray, dof: int = 2, confidence: float = 0.95) -> dict[str, Any]:
    """Mean NEES, its chi-square band for len(nees) trials and whether the mean lies inside."""
    nees = np.asarray(nees, dtype=float)
    if nees.size == 0:
        return {
            "mean_nees": math.nan,
            "nees_dof": dof,
            "nees_band": [math.nan, math.nan],
            "nees_consistent": False,
            "nees_trials": 0,
        }
    low, high = nees_band(dof, int(nees.size), confidence)
    mean = float(nees.mean())
    return {
        "mean_nees": mean,
        "nees_dof": dof,
        "nees_band": [low, high],
        "nees_consistent": bool(low <= mean <= high),
        "nees_trials": int(nees.size),
    }


#: What a mean NEES against its band means, in one sentence each.
VERDICT_MEANING = {
    "inside": "inside: the covariances the estimator claims fit the errors it makes.",
    "below": "below: the estimator is more cautious than its errors (its covariances are "
    "larger than its errors).",
    "above": "above: the estimator is overconfident (its errors are larger than its "
    "covariances claim).",
}


def nees_verdict(mean_nees: float, band: tuple[float, float] | list[float]) -> str:
    """'inside', 'below' or 'above' the (low, high) band ('none' for a NaN mean or band);
    :data:`VERDICT_MEANING` says what each means."""
    low, high = float(band[0]), float(band[1])
    if not (math.isfinite(mean_nees) and math.isfinite(low) and math.isfinite(high)):
        return "none"
    if mean_nees < low:
        return "below"
    if mean_nees > high:
        return "above"
    return "inside"


def verdict_lines(
    summary: dict,
    *,
    label: str,
    indent: str,
    shared: str,
    independent: str,
    missing: str | None = None,
) -> list[str]:
    """The verdict of a summary (``nees_verdict`` against ``nees_band_shared``), what it means,
    and the chi-square band ``nees_band`` of independent errors, as printed lines: ``label`` +
    the verdict + the shared band + ``shared`` (what the band is of); ``indent`` + the meaning;
    ``indent`` + ``(independent: [low, high])``. Without a shared band, ``label`` + ``missing``
    (when given) stands for the first two lines."""
    lines = []
    if "nees_band_shared" in summary:
        low, high = summary["nees_band_shared"]
        verdict = summary.get("nees_verdict", "none")
        lines.append(f"{label}{verdict} the 95 % band [{low:.2f}, {high:.2f}] {shared}")
        lines.append(indent + VERDICT_MEANING.get(verdict, ""))
    elif missing is not None:
        lines.append(label + missing)
    low, high = summary["nees_band"]
    lines.append(f"{indent}({independent}: [{low:.2f}, {high:.2f}])")
    return lines


def mean_nees_band_shared(
    joint_cov: np.ndarray,
    samples: int = 20000,
    seed: int = 0,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """Two-sided band of the mean 2-dof NEES of n landmarks whose errors are jointly Gaussian.

    ``joint_cov`` (2n, 2n) is the joint covariance of the n stacked position errors (x, y per
    landmark); each landmark's NEES uses its own 2x2 marginal block, as the per-landmark NEES
    does. With a block-diagonal ``joint_cov`` the band is the chi-square band
    ``statistics.nees_band(2, n)`` (up to the Monte Carlo error of ``samples`` draws); shared
    errors widen it. Seeded (``seed``), so the result is reproducible. The band depends only
    on the correlations between the landmarks (whitening each landmark by its own block leaves
    every NEES unchanged), so the band from one model's joint covariance (the replay's batch
    optimum) holds for any estimator whose errors have those correlations and whose marginal
    covariances are right.
    """
    joint = np.asarray(joint_cov, dtype=float)
    if joint.ndim != 2 or joint.shape[0] != joint.shape[1] or joint.shape[0] % 2 or joint.size == 0:
        raise ValueError(f"joint_cov must be (2n, 2n), got shape {joint.shape}")
    if not np.all(np.isfinite(joint)) or not np.allclose(joint, joint.T, atol=1e-12):
        raise ValueError("joint_cov must be finite and symmetric")
    if samples < 100:
        raise ValueError(f"samples must be >= 100, got {samples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    n = joint.shape[0] // 2
    try:
        chol = np.linalg.cholesky(joint)
    except np.linalg.LinAlgError:
        raise ValueError("joint_cov is not positive definite") from None
    rng = np.random.default_rng(seed)
    errors = (rng.standard_normal((samples, 2 * n)) @ chol.T).reshape(samples, n, 2)
    blocks = np.stack([joint[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(n)])
    info = np.linalg.inv(blocks)
    mean = np.einsum("sni,nij,snj->s", errors, info, errors) / n
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(mean, [tail, 100.0 - tail])
    return float(low), float(high)
