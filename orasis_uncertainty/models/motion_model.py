"""Motion and range-bearing observation noise models for planar robots (pure numpy).

Conventions: poses are SE(2) (x, y, theta) in metres and radians; uncertainty is the
package's canonical right perturbation, T = mean . Exp(xi), xi ~ N(0, cov), tangent order
(x, y, theta) (see docs/conventions.md). ``parent_cov`` converts to the ROS / Smith-Cheeseman
convention C_parent = B C_right B^T, B = diag(R, 1).

Motion model
------------
A velocity command (v, omega) held for dt moves the robot along the exact arc
U = Exp((v dt, 0, omega dt)). Each step's error is a right perturbation of U with a
diagonal covariance that grows with distance and rotation, like the odometry model of
Thrun, Burgard and Fox, "Probabilistic Robotics" (2005), section 5.4, but written per unit of
path so that it does not depend on the sampling rate:

    var_x     = k_along   |d|          + q_time dt      (along-track, m^2)
    var_y     = k_lateral |d|          + q_time dt      (cross-track, m^2)
    var_theta = k_turn |dtheta| + k_drift |d| + q_time dt  (rad^2)

with d = v dt and dtheta = omega dt. ``q_time`` is a small floor that keeps a standing
robot's increment from being exactly certain. The errors add up as a random walk in the
tangent space; the cumulative covariance is propagated to first order (exactly, for the
linearized model) by a cumulative sum in the left (world) frame, vectorized over the steps.

The default constants are estimated from MRCLAM dataset 6 (Leung et al., IJRR 2011): the
commands of all five robots (delayed by 0.2 s, see ``mrclam.DEFAULT_COMMAND_DELAY``) were
integrated over non-overlapping windows and compared with the Vicon ground truth; the
constants are the least-squares fit of the squared window residuals (method of moments,
``fit_motion_noise``; ``replay DATASET --calibrate`` reruns it and prints the checks below).
The command errors are not white: a fit on 3 s windows is overconfident at 30-60 s (mean NEES
7 instead of 3), and the robots often drive 10-78 s without seeing a landmark. The defaults
are therefore the fit on 30 s windows (k_along 0.0137, k_turn 0.0128, k_drift 0.0102; the
lateral term vanishes at 30 s behind the heading term, so k_lateral is the 1 s fit, 0.00012).
With them the mean NEES of the dead-reckoned increment against the truth is 2.1 / 2.2 / 2.5 /
2.7 (3 dof) over half-overlapping 3 / 10 / 30 / 60 s windows: slightly conservative; over 1 s
windows the mean is 4.4 (median 0.9): heavy tails that no Gaussian random walk captures. They
were fitted on the odometry residuals alone, not adjusted to any result of the estimator.
Numbers and commands: ``replay DATASET --calibrate`` prints the fit and these checks
(docs/mrclam.md).

Observation model
-----------------
A range-bearing reading (r, b) of a point landmark is p = (r cos b, r sin b) in the robot
frame, with covariance J diag(sigma_r^2, sigma_b^2) J^T, J = d p / d (r, b) (first order;
the neglected second-order terms are of relative size sigma_b^2, below 1e-3 here; the
Monte Carlo test states the check). sigma_r grows linearly with range.

The MRCLAM camera's ranges carry a systematic error that depends on the bearing (the landmark's
place in the image): against the Vicon truth of dataset 6 the median relative range error is +3
% near the image centre and -6 % / -10 % at |b| = 0.45 / 0.55 rad, the same for all five robots
(at |b| > 0.4 rad the median range error is -0.44 m beyond 5 m). The "2 % of ranges off by more
than 0.5 m" that an unmodelled reading shows are almost all this effect.
:class:`RangeCalibration` models it as r_meas = d + r (1 + c0 + c2 b^2 + c4 b^4) and inverts it;
:func:`fit_range_calibration` is the robust least-squares fit against the true ranges. Defaults:
the fit pooled over the five robots of dataset 6 (15,181 readings): d 0.0422 m, c0 0.0207, c2
-0.485, c4 0.123; the fits that leave one robot out differ by at most 0.012 m / 0.006 / 0.037 /
0.13 (c4 is the least determined; ``replay DATASET --calibrate`` prints them). After the
correction the robust range sigma falls from 0.05-0.19 m to 0.014 / 0.032 / 0.047 / 0.061 /
0.088 m in the 1.3 / 2.0 / 3.0 / 4.2 / 5.6 m bins, and almost no range is off by more than 0.5 m
(pooled: 0.03 % instead of 2.1 %). Defaults of :class:`RangeBearingNoise`, the same robust
(1.4826 MAD) statistics of the corrected residuals: sigma_r = 0.01 + 0.0128 r [m] (the slope is
the weighted fit of the bins with the floor fixed at 0.01 m, which keeps short-range covariances
well conditioned), sigma_b = 0.010 rad (pooled 0.0083, bins 0.007 to 0.013; the correction does
not change the bearings). These were fitted on the sensor residuals alone, not adjusted to any
result of the estimator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orasis_uncertainty.geometry import se2

__all__ = [
    "MotionNoise",
    "OdometryTrack",
    "RangeBearingNoise",
    "RangeCalibration",
    "fit_motion_noise",
    "fit_range_calibration",
    "integrate_commands",
    "parent_cov",
    "range_bearing_to_point",
    "right_cov_from_left",
]


@dataclass(frozen=True)
class MotionNoise:
    """Per-unit-path noise of velocity-command integration (see the module docstring)."""

    k_along: float = 0.0137  # m^2 per m travelled
    k_lateral: float = 0.00012  # m^2 per m travelled
    k_turn: float = 0.0128  # rad^2 per rad turned
    k_drift: float = 0.0102  # rad^2 per m travelled
    q_time: float = 1e-6  # m^2/s and rad^2/s floor

    def __post_init__(self) -> None:
        for name in ("k_along", "k_lateral", "k_turn", "k_drift", "q_time"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0.0:
                raise ValueError(f"MotionNoise.{name} must be finite and >= 0, got {value}")

    def step_variances(self, distance: np.ndarray, rotation: np.ndarray, dt: np.ndarray):
        """(n, 3) diagonal variances of the step errors for |d|, |dtheta| and dt of each step."""
        d = np.abs(distance)
        r = np.abs(rotation)
        return np.stack(
            [
                self.k_along * d + self.q_time * dt,
                self.k_lateral * d + self.q_time * dt,
                self.k_turn * r + self.k_drift * d + self.q_time * dt,
            ],
            axis=-1,
        )


@dataclass(frozen=True)
class RangeBearingNoise:
    """Range-bearing sensor noise: sigma_r = range_sigma0 + range_sigma_slope * r."""

    range_sigma0: float = 0.01  # m
    range_sigma_slope: float = 0.0128  # m per m of range
    bearing_sigma: float = 0.010  # rad

    def __post_init__(self) -> None:
        for name in ("range_sigma0", "range_sigma_slope", "bearing_sigma"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0.0:
                raise ValueError(f"RangeBearingNoise.{name} must be finite and >= 0, got {value}")
        if self.range_sigma0 == 0.0 and self.range_sigma_slope == 0.0:
            raise ValueError("RangeBearingNoise: range noise must not be zero")
        if self.bearing_sigma == 0.0:
            raise ValueError("RangeBearingNoise: bearing_sigma must be > 0")

    def range_sigma(self, r: float | np.ndarray) -> np.ndarray:
        return self.range_sigma0 + self.range_sigma_slope * np.asarray(r, dtype=float)


@dataclass(frozen=True)
class RangeCalibration:
    """Bearing-dependent range error of a camera: r_meas = d + r (1 + c0 + c2 b^2 + c4 b^4).

    ``correct`` returns the range r that explains a reading (r_meas, b). The defaults are the
    dataset-6 fit (module docstring); ``RangeCalibration.none()`` is the identity.
    """

    offset: float = 0.0422  # d, m
    scale0: float = 0.0207  # c0
    scale2: float = -0.4850  # c2, per rad^2
    scale4: float = 0.1233  # c4, per rad^4

    def __post_init__(self) -> None:
        for name in ("offset", "scale0", "scale2", "scale4"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"RangeCalibration.{name} must be finite, got {value}")
        if not 1.0 + self.scale0 > 0.0:
            raise ValueError("RangeCalibration: 1 + scale0 must be > 0 (the on-axis range scale)")

    @classmethod
    def none(cls) -> RangeCalibration:
        return cls(0.0, 0.0, 0.0, 0.0)

    def scale(self, bearing: np.ndarray) -> np.ndarray:
        """The range scale 1 + c0 + c2 b^2 + c4 b^4 at each bearing."""
        b2 = np.asarray(bearing, dtype=float) ** 2
        return 1.0 + self.scale0 + self.scale2 * b2 + self.scale4 * b2 * b2

    def correct(self, measured_range: np.ndarray, bearing: np.ndarray) -> np.ndarray:
        """(r_meas - d) / scale(b); ValueError for non-finite input, differing shapes, or a
        bearing where the model's scale is not positive (outside the camera's field of view)."""
        r = np.asarray(measured_range, dtype=float)
        b = np.asarray(bearing, dtype=float)
        if r.shape != b.shape:
            raise ValueError("RangeCalibration.correct: range and bearing shapes differ")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(b))):
            raise ValueError("RangeCalibration.correct: non-finite range or bearing")
        scale = self.scale(b)
        if np.any(scale <= 0.0):
            worst = float(np.max(np.abs(b[scale <= 0.0])))
            raise ValueError(
                f"RangeCalibration.correct: bearing {worst:.3f} rad is outside the model's range"
            )
        return (r - self.offset) / scale


def fit_range_calibration(
    measured_range: np.ndarray,
    bearing: np.ndarray,
    true_range: np.ndarray,
    outlier_sigmas: float = 4.0,
    iterations: int = 5,
) -> tuple[RangeCalibration, np.ndarray]:
    """Robust least-squares fit of :class:`RangeCalibration` to readings with known true range.

    r_meas - r = d + r (c0 + c2 b^2 + c4 b^4) is linear in (d, c0, c2, c4). Readings off by more
    than 0.5 m start excluded; then ``iterations`` times the fit is repeated on the readings
    within ``outlier_sigmas`` robust sigmas (1.4826 MAD) of it. Returns the calibration and the
    residuals r_meas - model(r_true) of every reading.
    """
    rm = np.asarray(measured_range, dtype=float)
    b = np.asarray(bearing, dtype=float)
    rt = np.asarray(true_range, dtype=float)
    if rm.ndim != 1 or rm.shape != b.shape or rm.shape != rt.shape:
        raise ValueError("fit_range_calibration: need three 1-D arrays of one length")
    if rm.size < 8:
        raise ValueError(f"fit_range_calibration: need at least 8 readings, got {rm.size}")
    if not (np.all(np.isfinite(rm)) and np.all(np.isfinite(b)) and np.all(np.isfinite(rt))):
        raise ValueError("fit_range_calibration: non-finite input")
    b2 = b * b
    design = np.stack([np.ones_like(rt), rt, rt * b2, rt * b2 * b2], axis=1)
    err = rm - rt
    keep = np.abs(err) < 0.5
    k = np.zeros(4)
    for _ in range(max(int(iterations), 1)):
        if np.count_nonzero(keep) < 8:
            raise ValueError("fit_range_calibration: too few readings left after the outlier cut")
        k = np.linalg.lstsq(design[keep], err[keep], rcond=None)[0]
        res = err - design @ k
        sigma = 1.4826 * float(np.median(np.abs(res[keep])))
        keep = np.abs(res) < outlier_sigmas * max(sigma, 1e-9)
    cal = RangeCalibration(*(float(v) for v in k))
    return cal, rm - (cal.offset + rt * cal.scale(b))


_wrap = se2.wrap_angle
_adjoint = se2.adjoint
_inverse = se2.inverse
_compose = se2.compose


def right_cov_from_left(pose: np.ndarray, left_cov: np.ndarray) -> np.ndarray:
    """Right-perturbation covariance Ad(T^-1) C_left Ad(T^-1)^T of (..., 3) poses."""
    ad_inv = _adjoint(_inverse(pose))
    return ad_inv @ left_cov @ np.swapaxes(ad_inv, -1, -2)


def parent_cov(pose: np.ndarray, right_cov: np.ndarray) -> np.ndarray:
    """ROS / Smith-Cheeseman covariance B C_right B^T, B = diag(R, 1), of (..., 3) poses."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    b = np.zeros((*pose.shape[:-1], 3, 3))
    b[..., 0, 0] = c
    b[..., 0, 1] = -s
    b[..., 1, 0] = s
    b[..., 1, 1] = c
    b[..., 2, 2] = 1.0
    return b @ right_cov @ np.swapaxes(b, -1, -2)


@dataclass(frozen=True)
class OdometryTrack:
    """Integrated commands at the command stamps.

    ``pose[k]`` is the robot's pose at ``t[k]`` in the frame of its pose at ``t[0]``;
    ``left_cov[k]`` is the covariance of the left (world-frame) perturbation of pose[k].
    """

    t: np.ndarray  # (N,)
    pose: np.ndarray  # (N, 3)
    left_cov: np.ndarray  # (N, 3, 3)
    distance: np.ndarray  # (N,) path length so far, m

    def right_cov(self, index: np.ndarray | slice | None = None) -> np.ndarray:
        """Right-perturbation covariance of the poses at ``index`` (all if None)."""
        sel = slice(None) if index is None else index
        return right_cov_from_left(self.pose[sel], self.left_cov[sel])

    def index_at(self, stamps: np.ndarray) -> np.ndarray:
        """Index of the last command stamp <= each of ``stamps`` (clamped to [0, N-1])."""
        idx = np.searchsorted(self.t, np.asarray(stamps, dtype=float), side="right") - 1
        return np.clip(idx, 0, self.t.size - 1)

    def increment(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean (3,) and right covariance (3, 3) of D_ij = pose_i^-1 pose_j, i <= j.

        Only the noise of steps i..j-1 enters (first order): the left covariance
        difference seen from pose i, C = Ad(T_i^-1) (C_j - C_i) Ad(T_i^-1)^T, then mapped to
        the right perturbation of D_ij.
        """
        if not 0 <= i <= j < self.t.size:
            raise ValueError(f"increment indices must satisfy 0 <= i <= j < {self.t.size}")
        inv_i = _inverse(self.pose[i])
        rel = _compose(inv_i, self.pose[j])
        ad = _adjoint(inv_i)
        left = ad @ (self.left_cov[j] - self.left_cov[i]) @ ad.T
        right = right_cov_from_left(rel, left)
        return rel, 0.5 * (right + right.T)


def integrate_commands(
    t: np.ndarray,
    v: np.ndarray,
    omega: np.ndarray,
    noise: MotionNoise | None = None,
    initial_left_cov: np.ndarray | None = None,
) -> OdometryTrack:
    """Integrate velocity commands (command k held on [t_k, t_k+1)) into poses + covariance.

    Vectorized: poses by a cumulative product of arcs (computed as cumulative sums of the
    heading and of rotated arc chords), the covariance as a cumulative sum of
    Ad(T_k+1) Q_k Ad(T_k+1)^T (left perturbations injected after each step).
    """
    noise = noise or MotionNoise()
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    omega = np.asarray(omega, dtype=float)
    if t.ndim != 1 or t.shape != v.shape or t.shape != omega.shape:
        raise ValueError("integrate_commands: t, v and omega must be 1-D arrays of one length")
    if t.size < 1:
        raise ValueError("integrate_commands: no commands")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.isfinite(omega))):
        raise ValueError("integrate_commands: non-finite command or stamp")
    dt = np.diff(t)
    if np.any(dt < 0.0):
        raise ValueError("integrate_commands: stamps go backwards")
    d = v[:-1] * dt
    dth = omega[:-1] * dt
    steps = se2.exp(np.stack([d, np.zeros_like(d), dth], axis=-1))  # exact arcs
    heading = np.concatenate([[0.0], np.cumsum(dth)])
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    dx = c * steps[:, 0] - s * steps[:, 1]
    dy = s * steps[:, 0] + c * steps[:, 1]
    pose = np.stack(
        [
            np.concatenate([[0.0], np.cumsum(dx)]),
            np.concatenate([[0.0], np.cumsum(dy)]),
            _wrap(heading),
        ],
        axis=-1,
    )
    q = noise.step_variances(d, dth, dt)  # (n, 3) diagonal, right perturbation of step k
    ad = _adjoint(pose[1:])  # perturbation after step k lives at pose k+1
    injected = np.einsum("nij,nj,nkj->nik", ad, q, ad)
    left = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(injected, axis=0)], axis=0)
    if initial_left_cov is not None:
        left = left + np.asarray(initial_left_cov, dtype=float)[None]
    distance = np.concatenate([[0.0], np.cumsum(np.abs(d))])
    return OdometryTrack(t=t, pose=pose, left_cov=left, distance=distance)


def range_bearing_to_point(
    r: np.ndarray, bearing: np.ndarray, noise: RangeBearingNoise | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Point (..., 2) in the sensor frame and its covariance (..., 2, 2), first order."""
    noise = noise or RangeBearingNoise()
    r = np.asarray(r, dtype=float)
    bearing = np.asarray(bearing, dtype=float)
    if r.shape != bearing.shape:
        raise ValueError("range_bearing_to_point: range and bearing shapes differ")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(bearing))):
        raise ValueError("range_bearing_to_point: non-finite range or bearing")
    if np.any(r < 0.0):
        raise ValueError("range_bearing_to_point: negative range")
    c, s = np.cos(bearing), np.sin(bearing)
    point = np.stack([r * c, r * s], axis=-1)
    sr2 = noise.range_sigma(r) ** 2
    sb2 = noise.bearing_sigma**2
    cov = np.empty((*r.shape, 2, 2))
    # J = [[c, -r s], [s, r c]]; J diag(sr2, sb2) J^T
    cov[..., 0, 0] = c * c * sr2 + r * r * s * s * sb2
    cov[..., 1, 1] = s * s * sr2 + r * r * c * c * sb2
    cov[..., 0, 1] = cov[..., 1, 0] = c * s * (sr2 - r * r * sb2)
    return point, cov


def _nonnegative_least_squares(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """min |A k - y| over k >= 0, two columns (unconstrained, else the best single column)."""
    k = np.linalg.lstsq(design, target, rcond=None)[0]
    if np.all(k >= 0.0):
        return k
    best, best_cost = np.zeros(2), float(np.sum(target**2))
    for col in range(2):
        a = design[:, col]
        denom = float(a @ a)
        if denom <= 0.0:
            continue
        trial = np.zeros(2)
        trial[col] = max(float(a @ target) / denom, 0.0)
        cost = float(np.sum((design @ trial - target) ** 2))
        if cost < best_cost:
            best, best_cost = trial, cost
    return best


def fit_motion_noise(
    track: OdometryTrack,
    truth_pose: np.ndarray,
    window: float = 3.0,
) -> dict[str, float]:
    """Method-of-moments fit of the MotionNoise constants against ground truth.

    ``truth_pose`` (N, 3) is the true pose at each command stamp of ``track``. The run is cut
    into non-overlapping windows of ``window`` seconds; for each, the error of the integrated
    relative motion against the true one (in the window's start frame) is computed, and the
    squared errors are regressed on path length and rotation of the window (least squares
    with non-negative constants). Lateral error is taken from the short-window residual directly.
    Returns the fitted constants and the number of windows.
    """
    t = track.t
    starts = np.arange(t[0], t[-1] - window, window)
    i0 = track.index_at(starts)
    i1 = track.index_at(starts + window)
    keep = i1 > i0
    i0, i1 = i0[keep], i1[keep]

    def relative(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        rel = _compose(_inverse(p0), p1)
        return rel

    est = relative(track.pose[i0], track.pose[i1])
    tru = relative(truth_pose[i0], truth_pose[i1])
    err = tru - est
    err[:, 2] = _wrap(err[:, 2])
    dist = track.distance[i1] - track.distance[i0]
    rot = np.abs(np.diff(np.unwrap(track.pose[:, 2])))
    rot_cum = np.concatenate([[0.0], np.cumsum(rot)])
    turn = rot_cum[i1] - rot_cum[i0]
    # heading: var = k_turn * turn + k_drift * dist
    k_heading = _nonnegative_least_squares(np.stack([turn, dist], axis=1), err[:, 2] ** 2)
    k_along = float(np.sum(err[:, 0] ** 2) / max(np.sum(dist), 1e-12))
    # lateral: subtract the part explained by the heading error (about dist^2 var_th / 3)
    lateral_heading = dist**2 * (k_heading[0] * turn + k_heading[1] * dist) / 3.0
    k_lateral = float(max(np.sum(err[:, 1] ** 2 - lateral_heading), 0.0) / max(np.sum(dist), 1e-12))
    return {
        "k_along": k_along,
        "k_lateral": k_lateral,
        "k_turn": float(k_heading[0]),
        "k_drift": float(k_heading[1]),
        "windows": int(i0.size),
    }
