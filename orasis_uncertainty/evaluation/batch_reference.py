"""The batch optimum of an estimator's inputs: a diagnostic reference, not an estimator.

The same odometry and landmark readings an estimator got, solved as one full batch: the
robot's pose at the first stamp and at every reading, every landmark (a 2D point), all in the
odometry frame; Gauss-Newton to convergence with nothing marginalized; the estimator's gate
applied one reading at a time. Its landmarks are the optimum of the model (what the inputs
allow), and its joint landmark covariance gives the band of the mean NEES of landmarks that
share the robot's errors (:func:`~orasis_uncertainty.evaluation.metrics.mean_nees_band_shared`),
the test that fits one run. Pure numpy; cost: one dense (3 P + 2 L) solve per iteration for P
poses and L landmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from orasis_uncertainty.blas import small_matrix_blas
from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = ["BatchInputs", "BatchReference", "batch_reference", "odometry_residual"]

#: (landmarks name -> (mean (2,), cov (2, 2)) in the odometry frame, their names in the order
#: of the joint covariance, the joint (2n, 2n) covariance, the number of readings gated).
BatchReference = tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str], np.ndarray, int]

#: Variance of the prior that fixes the first pose (the odometry frame's origin).
ANCHOR_VARIANCE = 1e-9


@dataclass(frozen=True)
class BatchInputs:
    """What an estimator was fed: K odometry messages and M landmark readings.

    ``poses`` (K, 3) base in odom and ``parent_covs`` (K, 3, 3) their ROS (parent-frame)
    covariances; reading m follows odometry message ``obs_after[m]`` and is of landmark
    ``obs_name[m]``, at ``obs_point[m]`` (2,) in the base frame with covariance
    ``obs_cov[m]`` (2, 2). ``gate_probability`` is the estimator's chi-square gate.
    ``reading_model``: the estimator's reading model of the base frame, if it has one; the
    readings' information is then that law at the predicted reading of each iterate (instead
    of ``obs_cov``, the covariance at the measured reading)."""

    poses: np.ndarray
    parent_covs: np.ndarray
    obs_after: np.ndarray
    obs_name: list[str]
    obs_point: np.ndarray
    obs_cov: np.ndarray
    gate_probability: float
    reading_model: RangeBearingModel | None = None

    @classmethod
    def from_stream(
        cls, stream: Any, gate_probability: float, reading_model: RangeBearingModel | None = None
    ) -> BatchInputs:
        """From any object with the attributes of the same names (a replay's stream)."""
        return cls(
            np.asarray(stream.poses, dtype=float),
            np.asarray(stream.parent_covs, dtype=float),
            np.asarray(stream.obs_after, dtype=int),
            list(stream.obs_name),
            np.asarray(stream.obs_point, dtype=float).reshape(-1, 2),
            np.asarray(stream.obs_cov, dtype=float).reshape(-1, 2, 2),
            float(gate_probability),
            reading_model,
        )


@small_matrix_blas
def batch_reference(
    stream: BatchInputs,
    iterations: int = 30,
    gate_rounds: int = 50,
    anchor_variance: float = ANCHOR_VARIANCE,
) -> BatchReference:
    """Full-batch optimum of an estimator's inputs: a diagnostic reference, not the estimator.

    Unknowns: the robot's pose at the first stamp and at every observation stamp, and every
    landmark, all in the odometry frame. Factors: a prior fixing the first pose, the odometry
    increments between consecutive unknown poses exactly as the estimator derives them from two
    messages (``"difference"``: D = P_a^-1 P_b, right covariance C_b - Ad(D^-1) C_a Ad(D^-1)^T)
    with the residual the store's between factor uses, Log(D^-1 T_a^-1 T_b) (right covariance),
    and every observation with its covariance (or ``reading_model`` at the predicted reading of
    the iterate). Gauss-Newton to convergence, relinearizing
    everything (no marginalization); then the reading with the largest squared Mahalanobis
    distance, if it exceeds the estimator's gate, is dropped and the problem re-solved, up to
    ``gate_rounds`` times (one at a time, so that a gross error does not drag the good readings
    of its landmark out of the gate with it). Returns the landmarks (mean, covariance) as
    ``ReplayResult.beacons``, their names in the order of the joint covariance, the joint (2n,
    2n) landmark covariance and the number of readings gated.
    """
    if stream.obs_after.size == 0:
        raise ValueError("batch_reference: no landmark readings")
    idx = np.unique(np.concatenate([[0], stream.obs_after]))  # indices into stream.stamps
    n_pose = idx.size
    pose_of_obs = np.searchsorted(idx, stream.obs_after)
    names = sorted(set(stream.obs_name))
    slot = {n: k for k, n in enumerate(names)}
    lm_of_obs = np.array([slot[n] for n in stream.obs_name], dtype=int)
    # odometry factors: the increments and covariances the estimator would derive
    poses = stream.poses[idx]
    c, s_ = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    binv = np.zeros((n_pose, 3, 3))
    binv[:, 0, 0], binv[:, 0, 1], binv[:, 1, 0], binv[:, 1, 1] = c, s_, -s_, c
    binv[:, 2, 2] = 1.0
    right = binv @ stream.parent_covs[idx] @ np.swapaxes(binv, 1, 2)
    inc = g.compose(g.inverse(poses[:-1]), poses[1:])
    ad = g.adjoint(g.inverse(inc))
    inc_right = right[1:] - ad @ right[:-1] @ np.swapaxes(ad, 1, 2)
    inc_info = np.linalg.inv(0.5 * (inc_right + np.swapaxes(inc_right, 1, 2)) + np.eye(3) * 1e-15)
    given_info = np.linalg.inv(stream.obs_cov)
    model = stream.reading_model

    def observation_info(local: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """Information of the readings ``sel`` predicted at ``local`` (base frame)."""
        if model is None:
            return given_info[sel]
        return np.linalg.inv(model.planar_covariances(local))

    # initial values: dead reckoning, each landmark from its first reading
    x = poses.copy()
    lm = np.zeros((len(names), 2))
    seen = np.zeros(len(names), dtype=bool)
    for k in range(stream.obs_after.size):
        j = lm_of_obs[k]
        if not seen[j]:
            p = x[pose_of_obs[k]]
            cc, ss = math.cos(p[2]), math.sin(p[2])
            lm[j] = p[:2] + np.array([[cc, -ss], [ss, cc]]) @ stream.obs_point[k]
            seen[j] = True
    gate = chi2_quantile(min(stream.gate_probability, 0.999999999), 2)
    active = np.ones(stream.obs_after.size, dtype=bool)
    nx = 3 * n_pose + 2 * len(names)
    hessian = np.eye(nx)

    def observation_terms(x: np.ndarray, lm: np.ndarray, sel: np.ndarray):
        p = x[pose_of_obs[sel]]
        cc, ss = np.cos(p[:, 2]), np.sin(p[:, 2])
        d = lm[lm_of_obs[sel]] - p[:, :2]
        local = np.stack([cc * d[:, 0] + ss * d[:, 1], -ss * d[:, 0] + cc * d[:, 1]], axis=1)
        err = local - stream.obs_point[sel]
        info = observation_info(local, sel)
        jac = np.zeros((sel.size, 2, 5))
        rt = np.stack([np.stack([cc, ss], 1), np.stack([-ss, cc], 1)], 1)  # R^T
        jac[:, :, 0:2] = -rt
        jac[:, 0, 2] = -ss * d[:, 0] + cc * d[:, 1]
        jac[:, 1, 2] = -cc * d[:, 0] - ss * d[:, 1]
        jac[:, :, 3:5] = rt
        return err, jac, info

    for _round in range(max(gate_rounds, 1)):
        sel = np.flatnonzero(active)
        for _it in range(iterations):
            hessian = np.zeros((nx, nx))
            grad = np.zeros(nx)
            hessian[0:3, 0:3] += np.eye(3) / anchor_variance
            e0 = x[0] - poses[0]
            e0[2] = g.wrap_angle(e0[2])
            grad[0:3] += e0 / anchor_variance
            # the store's between factor (first order the same as the Euclidean D - Z with the
            # parent-rotated covariance, not beyond: ~0.07 m on robot 2's optimum)
            err, jac = odometry_residual(x[:-1], x[1:], inc)
            cols = 3 * np.arange(n_pose - 1)[:, None] + np.arange(6)[None, :]
            _accumulate(hessian, grad, cols, jac, inc_info, err)
            err, jac, info = observation_terms(x, lm, sel)
            cols = np.concatenate(
                [
                    3 * pose_of_obs[sel][:, None] + np.arange(3)[None, :],
                    3 * n_pose + 2 * lm_of_obs[sel][:, None] + np.arange(2)[None, :],
                ],
                axis=1,
            )
            _accumulate(hessian, grad, cols, jac, info, err)
            step = -np.linalg.solve(hessian, grad)
            x += step[: 3 * n_pose].reshape(n_pose, 3)
            x[:, 2] = g.wrap_angle(x[:, 2])
            lm += step[3 * n_pose :].reshape(-1, 2)
            if np.max(np.abs(step)) < 1e-7:
                break
        err, _, info = observation_terms(x, lm, sel)
        d2 = np.einsum("ki,kij,kj->k", err, info, err)
        worst = int(np.argmax(d2))
        if d2[worst] <= gate:
            break
        active[sel[worst]] = False
    cov = np.linalg.inv(hessian)[3 * n_pose :, 3 * n_pose :]
    cov = 0.5 * (cov + cov.T)
    beacons = {
        n: (lm[k].copy(), cov[2 * k : 2 * k + 2, 2 * k : 2 * k + 2].copy()) for n, k in slot.items()
    }
    return beacons, names, cov, int(np.count_nonzero(~active))


def _rotation_t(theta: np.ndarray) -> np.ndarray:
    """blockdiag(R(theta)^T, 1), (N, 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((theta.size, 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, s, -s, c
    out[:, 2, 2] = 1.0
    return out


def odometry_residual(
    xa: np.ndarray, xb: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The between factor's residual e = Log(Z^-1 T_a^-1 T_b) (the store's, for a measured
    increment Z with a right covariance) and its Jacobian (N, 3, 6) with respect to the poses
    (x_a, x_b) in additive (x, y, theta) coordinates, for (N, 3) arrays.

    D = T_a^-1 T_b = (R_a^T (p_b - p_a), th_b - th_a); M = Z^-1 D changes by
    blockdiag(R_z^T, 1) dD under an additive change dD, and an additive change dM is the
    right perturbation blockdiag(R_M^T, 1) dM, so de = Jr^-1(e) R_M^T R_z^T dD.
    """

    ca, sa = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    dp = xb[:, :2] - xa[:, :2]
    d_rel = np.stack(
        [ca * dp[:, 0] + sa * dp[:, 1], -sa * dp[:, 0] + ca * dp[:, 1], xb[:, 2] - xa[:, 2]],
        axis=1,
    )
    m_rel = g.compose(g.inverse(z), d_rel)
    err = g.log(m_rel)
    jac_d = np.zeros((xa.shape[0], 3, 6))  # dD / d(x_a, x_b)
    rt = np.stack([np.stack([ca, sa], 1), np.stack([-sa, ca], 1)], 1)
    jac_d[:, 0:2, 0:2] = -rt
    jac_d[:, 0, 2] = -sa * dp[:, 0] + ca * dp[:, 1]
    jac_d[:, 1, 2] = -ca * dp[:, 0] - sa * dp[:, 1]
    jac_d[:, 0:2, 3:5] = rt
    jac_d[:, 2, 2], jac_d[:, 2, 5] = -1.0, 1.0
    jac = g.inverse_right_jacobian(err) @ _rotation_t(m_rel[:, 2]) @ _rotation_t(z[:, 2]) @ jac_d
    return err, jac


def _accumulate(
    hessian: np.ndarray,
    grad: np.ndarray,
    cols: np.ndarray,
    jac: np.ndarray,
    info: np.ndarray,
    err: np.ndarray,
) -> None:
    """Add sum_k J_k^T W_k J_k and J_k^T W_k e_k at the columns ``cols[k]`` (scatter-add)."""
    jw = np.einsum("kri,krs->kis", jac, info)  # J^T W
    blocks = np.einsum("kis,ksj->kij", jw, jac)
    np.add.at(hessian, (cols[:, :, None], cols[:, None, :]), blocks)
    np.add.at(grad, cols, np.einsum("kis,ks->ki", jw, err))
