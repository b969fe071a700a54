"""How the cooperative MRCLAM replay is judged, and the fleet's batch optimum (docs/fleet.md).

:func:`fleet_batch_reference` is a plain sparse Gauss-Newton over the same measurements the
fleet estimator got, written independently of the store: every robot's pose at its first
stamp and at the stamp of every reading that involves it (landmark readings it makes,
robot-robot readings it makes or is the object of), every landmark, all in ``world``; a prior
on each robot's first pose (its start pose and placement covariance), the odometry between
consecutive poses of a robot (the difference of the cumulative odometry, the store's between
residual, as the single-robot ``batch_reference``), the landmark readings and the robot-robot
readings (position of the observed base in the observer's base, with the barcode mount's
variance added: the mount point frame of the estimator, marginalized), their information the
reading model at each iterate's predicted reading. Gated one reading at a time with the
estimator's gate, as the single-robot reference. Cost: a sparse factorization per iteration.

With ``range_bias_sigma`` (m), the batch also has one unknown range bias per robot, b_r, with
a zero-mean prior of that sigma: robot r's camera reads a point at range d + b_r along the
true direction, so a reading predicts ``local + b_r local / |local|``. It applies to both kinds
of readings (the same camera): the model of the fleet estimator with its range-bias state
(``FleetConfig.range_bias_sigma``), whose reference it is then; without the state, a
diagnostic of the reading model (the slow part of MRCLAM's range errors is mostly a bias per
robot, ``datasets.mrclam_stream``).

With ``odometry_gain_sigma`` (dimensionless), the batch also has two unknown odometry gains per
robot, a yaw-rate gain g_r and a speed gain k_r, each with a zero-mean prior of that sigma: the
robot executes its velocity commands as (1 + k_r) v and (1 + g_r) omega, so an odometry
increment Z = (t, theta) between two poses predicts ``((1 + k_r) R(g_r theta / 2) t,
(1 + g_r) theta)`` (:func:`calibrated_increment`: exact for the speed gain, and for the yaw
gain to first order along an arc of constant curvature; theta is the increment's wrapped
angle, so two consecutive poses must be less than pi apart in heading).

:func:`robot_results` turns the fleet's map and trajectories into one single-robot
:class:`~orasis_uncertainty.evaluation.mrclam_evaluation.ReplayResult` per robot (the map in
that robot's odometry frame, the landmarks that robot read), so that every single-robot figure
(landmark RMSE, NEES and the band of landmarks sharing the errors, placement floor, trajectory
RMSE) is computed by the same code for the fleet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp  # type: ignore[import-untyped]
import scipy.sparse.linalg as spla  # type: ignore[import-untyped]

from orasis_uncertainty.blas import small_matrix_blas
from orasis_uncertainty.datasets.mrclam_fleet import FleetStream
from orasis_uncertainty.estimation.fleet import MOUNT_VARIANCE, FleetConfig
from orasis_uncertainty.evaluation.batch_reference import BatchReference, odometry_residual
from orasis_uncertainty.evaluation.mrclam_evaluation import ReplayResult
from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = [
    "FleetBatch",
    "calibrated_increment",
    "calibrated_odometry_residual",
    "fleet_batch_reference",
    "in_odometry_frame",
    "robot_results",
]


@dataclass
class FleetBatch:
    """The fleet's batch optimum: landmarks (names, world means (L, 2), joint world
    covariance (2L, 2L)), each robot's poses (stamps, world poses), readings gated."""

    names: list[str]
    means: np.ndarray
    cov: np.ndarray
    poses: dict[int, tuple[np.ndarray, np.ndarray]]
    gated: int
    iterations: int
    #: per robot its estimated range bias (m), when the batch had that unknown
    range_bias: dict[int, float] = field(default_factory=dict)
    #: per robot its estimated (yaw-rate gain, speed gain), when the batch had those unknowns
    odometry_gains: dict[int, tuple[float, float]] = field(default_factory=dict)


def _rt(theta: np.ndarray) -> np.ndarray:
    """R(theta)^T, (N, 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], 1), np.stack([-s, c], 1)], 1)


def _position_terms(xa: np.ndarray, pb: np.ndarray, z: np.ndarray):
    """Residual R_a^T (p_b - p_a) - z (N, 2), the predicted reading (N, 2), and the Jacobians
    on pose a (N, 2, 3) and on position b (N, 2, 2)."""
    c, s = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    d = pb - xa[:, :2]
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    rt = _rt(xa[:, 2])
    ja = np.zeros((xa.shape[0], 2, 3))
    ja[:, :, :2] = -rt
    ja[:, 0, 2] = -s * d[:, 0] + c * d[:, 1]
    ja[:, 1, 2] = -c * d[:, 0] - s * d[:, 1]
    return local - z, local, ja, rt


def calibrated_increment(z: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Odometry increments ``z`` (N, 3: x, y, theta) as executed with gains (N, 2: yaw-rate
    gain g, speed gain k): ``((1 + k) R(g theta / 2) t, (1 + g) theta)`` (N, 3), and its
    derivative in (g, k) (N, 3, 2), additive (x, y, theta) coordinates."""
    z = np.asarray(z, dtype=float)
    gg, kk = gains[:, 0], gains[:, 1]
    th = z[:, 2]
    half = 0.5 * gg * th
    c, s = np.cos(half), np.sin(half)
    rot = np.stack([c * z[:, 0] - s * z[:, 1], s * z[:, 0] + c * z[:, 1]], axis=1)
    out = np.column_stack([(1.0 + kk)[:, None] * rot, (1.0 + gg) * th])
    jac = np.zeros((z.shape[0], 3, 2))
    jac[:, 0, 0] = -(1.0 + kk) * 0.5 * th * rot[:, 1]
    jac[:, 1, 0] = (1.0 + kk) * 0.5 * th * rot[:, 0]
    jac[:, 2, 0] = th
    jac[:, :2, 1] = rot
    return out, jac


def calibrated_odometry_residual(
    xa: np.ndarray, xb: np.ndarray, z: np.ndarray, gains: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The between residual ``Log(Z(gains)^-1 T_a^-1 T_b)`` (N, 3) of increments executed with
    ``gains`` (N, 2: yaw-rate, speed; :func:`calibrated_increment`), its Jacobian in the poses
    (N, 3, 6: additive (x_a, x_b)) and in the gains (N, 3, 2). With M = Z^-1 D, an additive
    change dZ moves M by [[-R_Z^T, (M_y, -M_x)], [0, 0, -1]] dZ, and de = Jr^-1(e)
    blockdiag(R_M^T, 1) dM (as ``odometry_residual``)."""
    zc, dz = calibrated_increment(z, gains)
    err, jac = odometry_residual(xa, xb, zc)
    ca, sa = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    dp = xb[:, :2] - xa[:, :2]
    d_rel = np.stack(
        [ca * dp[:, 0] + sa * dp[:, 1], -sa * dp[:, 0] + ca * dp[:, 1], xb[:, 2] - xa[:, 2]],
        axis=1,
    )
    m_rel = g.compose(g.inverse(zc), d_rel)
    dm = np.zeros((z.shape[0], 3, 3))
    dm[:, :2, :2] = -_rt(zc[:, 2])
    dm[:, 0, 2] = m_rel[:, 1]
    dm[:, 1, 2] = -m_rel[:, 0]
    dm[:, 2, 2] = -1.0
    rm = np.zeros((z.shape[0], 3, 3))
    rm[:, :2, :2] = _rt(m_rel[:, 2])
    rm[:, 2, 2] = 1.0
    jac_c = g.inverse_right_jacobian(err) @ rm @ dm @ dz
    return err, jac, jac_c


class _Assembly:
    """Triplets of a sparse normal system H dx = -grad."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.grad = np.zeros(n)

    def add(self, cols: np.ndarray, jac: np.ndarray, info: np.ndarray, err: np.ndarray) -> None:
        jw = np.einsum("kri,krs->kis", jac, info)
        blocks = np.einsum("kis,ksj->kij", jw, jac)
        self.rows.append(np.broadcast_to(cols[:, :, None], blocks.shape).ravel())
        self.cols.append(np.broadcast_to(cols[:, None, :], blocks.shape).ravel())
        self.vals.append(blocks.ravel())
        np.add.at(self.grad, cols, np.einsum("kis,ks->ki", jw, err))

    def matrix(self) -> sp.csc_matrix:
        return sp.csc_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=(self.n, self.n),
        )


class _FleetProblem:
    """The batch problem's variables, factors and initial values (see the module docstring)."""

    def __init__(
        self,
        fs: FleetStream,
        config: FleetConfig,
        range_bias_sigma: float | None = None,
        odometry_gain_sigma: float | None = None,
    ) -> None:
        self.fs, self.config = fs, config
        robots = fs.robots
        # the pose variables: per robot, its first stamp and every reading stamp involving it
        self.var_t: dict[int, np.ndarray] = {}
        self.offset: dict[int, int] = {}
        start = 0
        for r in robots:
            s = fs.streams[r]
            mine = fs.rr_stamp[(fs.rr_observer == r) | (fs.rr_observed == r)]
            self.var_t[r] = np.unique(np.concatenate([[s.stamps[0]], s.obs_stamp, mine]))
            self.offset[r] = start
            start += self.var_t[r].size
        self.n_pose = start
        self.names = sorted({n for r in robots for n in fs.streams[r].obs_name})
        self.nx = 3 * self.n_pose + 2 * len(self.names)
        self.x = np.zeros((self.n_pose, 3))
        self._odometry()
        slot = {n: k for k, n in enumerate(self.names)}
        self.lm_pose = np.concatenate([self.index(r, fs.streams[r].obs_stamp) for r in robots])
        self.lm_of = np.concatenate(
            [[slot[n] for n in fs.streams[r].obs_name] for r in robots]
        ).astype(int)
        self.lm_z = np.concatenate([fs.streams[r].obs_point for r in robots]).reshape(-1, 2)
        self.lm_cov = np.concatenate([fs.streams[r].obs_cov for r in robots]).reshape(-1, 2, 2)
        pairs = zip(fs.rr_observer, fs.rr_observed, fs.rr_stamp, strict=True)
        ab = [(self.index(int(a), t), self.index(int(b), t)) for a, b, t in pairs]
        self.rr_a = np.array([int(p[0]) for p in ab], dtype=int)
        self.rr_b = np.array([int(p[1]) for p in ab], dtype=int)
        self.lm = np.zeros((len(self.names), 2))
        # the range biases (one per robot, after the poses and the landmarks), if any
        self.bias_sigma = range_bias_sigma
        self.bias = np.zeros(len(robots) if range_bias_sigma is not None else 0)
        self.bias_col = self.nx
        self.nx += self.bias.size
        # the odometry gains (yaw-rate, speed) per robot, after the biases, if any
        self.gain_sigma = odometry_gain_sigma
        self.gains = np.zeros((len(robots) if odometry_gain_sigma is not None else 0, 2))
        self.gain_col = self.nx
        self.nx += self.gains.size
        slot_of = {r: k for k, r in enumerate(robots)}
        #: the robot (slot) of each odometry factor
        self.odo_robot = np.concatenate(
            [np.full(self.var_t[r].size - 1, slot_of[r], dtype=int) for r in robots]
        )
        self.reader = np.concatenate(
            [np.full(fs.streams[r].obs_stamp.size, slot_of[r], dtype=int) for r in robots]
            + [np.array([slot_of[int(a)] for a in fs.rr_observer], dtype=int)]
        )
        seen = np.zeros(len(self.names), dtype=bool)
        for k in range(self.lm_pose.size):
            j = self.lm_of[k]
            if not seen[j]:
                self.lm[j] = g.transform_points(self.x[self.lm_pose[k]], self.lm_z[k])
                seen[j] = True

    def index(self, r: int, t: Any) -> Any:
        return self.offset[r] + np.searchsorted(self.var_t[r], t)

    def _odometry(self) -> None:
        """The odometry factors, the start priors and the initial values (dead reckoning)."""
        fs, config = self.fs, self.config
        odo_a, odo_b, odo_z, odo_info = [], [], [], []
        prior_mean, prior_info = [], []
        for r in fs.robots:
            s = fs.streams[r]
            k = np.searchsorted(s.stamps, self.var_t[r])
            poses = s.poses[k]
            o = self.offset[r]
            self.x[o : o + k.size] = g.compose(np.asarray(config.start_poses[r]), poses)
            c, sn = np.cos(poses[:, 2]), np.sin(poses[:, 2])
            b = np.zeros((k.size, 3, 3))
            b[:, 0, 0], b[:, 0, 1], b[:, 1, 0], b[:, 1, 1], b[:, 2, 2] = c, sn, -sn, c, 1.0
            right = b @ s.parent_covs[k] @ np.swapaxes(b, 1, 2)
            inc = g.compose(g.inverse(poses[:-1]), poses[1:])
            ad = g.adjoint(g.inverse(inc))
            inc_cov = right[1:] - ad @ right[:-1] @ np.swapaxes(ad, 1, 2)
            w, v = np.linalg.eigh(0.5 * (inc_cov + np.swapaxes(inc_cov, 1, 2)))
            odo_info.append(np.einsum("kij,kj,klj->kil", v, 1.0 / np.maximum(w, 1e-12), v))
            idx = o + np.arange(k.size)
            odo_a.append(idx[:-1])
            odo_b.append(idx[1:])
            odo_z.append(inc)
            prior_mean.append(self.x[o].copy())
            prior_info.append(np.linalg.inv(np.asarray(config.start_cov) + right[0]))
        self.oa, self.ob = np.concatenate(odo_a), np.concatenate(odo_b)
        self.oz, self.oinfo = np.concatenate(odo_z), np.concatenate(odo_info)
        self.p_idx = np.array([self.offset[r] for r in fs.robots])
        self.p_mean, self.p_info = np.array(prior_mean), np.array(prior_info)

    def _info(self, local: np.ndarray, given: np.ndarray, extra: np.ndarray | None) -> np.ndarray:
        model = self.config.reading_model
        cov = given if model is None else model.planar_covariances(local)
        if extra is not None:
            cov = cov + extra
        return np.linalg.inv(cov)

    def readings(self):
        """(errors, Jacobians (N, 2, C), columns (N, C), information) of every reading:
        the landmark readings, then the robot-robot ones; C = 5 (pose, point), 6 with the
        reader's range bias."""
        x, lm, n_pose = self.x, self.lm, self.n_pose
        e1, loc1, ja1, rt1 = _position_terms(x[self.lm_pose], lm[self.lm_of], self.lm_z)
        e2, loc2, ja2, rt2 = _position_terms(x[self.rr_a], x[self.rr_b, :2], self.fs.rr_point)
        jac = np.concatenate([np.concatenate([ja1, rt1], 2), np.concatenate([ja2, rt2], 2)])
        c1 = np.concatenate(
            [
                3 * self.lm_pose[:, None] + np.arange(3),
                3 * n_pose + 2 * self.lm_of[:, None] + [0, 1],
            ],
            1,
        )
        c2 = np.concatenate(
            [3 * self.rr_a[:, None] + np.arange(3), 3 * self.rr_b[:, None] + [0, 1]], 1
        )
        info = np.concatenate(
            [
                self._info(loc1, self.lm_cov, None),
                self._info(loc2, self.fs.rr_cov, np.eye(2) * MOUNT_VARIANCE),
            ]
        ).reshape(-1, 2, 2)
        cols = np.concatenate([c1, c2]).astype(int)
        err = np.concatenate([e1, e2]).reshape(-1, 2)
        jac = jac.reshape(-1, 2, 5)
        if self.bias.size:
            err, jac, cols = self._with_range_bias(np.concatenate([loc1, loc2]), err, jac, cols)
        return err, jac, cols, info

    def _with_range_bias(self, local: np.ndarray, err: np.ndarray, jac: np.ndarray, cols):
        """The readings' residuals, Jacobians and columns with the reader's range bias b:
        prediction local + b u, u = local / |local|, so d(pred)/d(local) = I + b (I - u u^T)
        / |local| and d(pred)/db = u."""
        d = np.linalg.norm(local, axis=1)
        u = local / d[:, None]
        b = self.bias[self.reader]
        uu = u[:, :, None] * u[:, None, :]
        dlocal = np.eye(2) + (b / d)[:, None, None] * (np.eye(2) - uu)
        jac = np.concatenate([np.einsum("kij,kjl->kil", dlocal, jac), u[:, :, None]], 2)
        cols = np.concatenate([cols, (self.bias_col + self.reader)[:, None]], 1)
        return err + b[:, None] * u, jac, cols

    def step(self, sel: np.ndarray):
        """One Gauss-Newton step with the readings ``sel``; (largest |step|, factorization)."""
        asm = _Assembly(self.nx)
        e0 = self.x[self.p_idx] - self.p_mean
        e0[:, 2] = g.wrap_angle(e0[:, 2])
        eye = np.broadcast_to(np.eye(3), (self.p_idx.size, 3, 3))
        asm.add(3 * self.p_idx[:, None] + np.arange(3), eye, self.p_info, e0)
        cols = np.concatenate(
            [3 * self.oa[:, None] + np.arange(3), 3 * self.ob[:, None] + np.arange(3)], 1
        )
        if self.gains.size:
            xa, xb, gains = self.x[self.oa], self.x[self.ob], self.gains[self.odo_robot]
            err, jac, jac_c = calibrated_odometry_residual(xa, xb, self.oz, gains)
            jac = np.concatenate([jac, jac_c], 2)
            gcols = self.gain_col + 2 * self.odo_robot[:, None] + np.arange(2)
            cols = np.concatenate([cols, gcols], 1)
        else:
            err, jac = odometry_residual(self.x[self.oa], self.x[self.ob], self.oz)
        asm.add(cols, jac, self.oinfo, err)
        err, jac, cols, info = self.readings()
        asm.add(cols[sel], jac[sel], info[sel], err[sel])
        if self.bias.size:
            assert self.bias_sigma is not None
            nb = self.bias.size
            asm.add(
                (self.bias_col + np.arange(nb))[:, None],
                np.ones((nb, 1, 1)),
                np.full((nb, 1, 1), self.bias_sigma**-2),
                self.bias[:, None],
            )
        if self.gains.size:
            assert self.gain_sigma is not None
            ng = self.gains.size
            asm.add(
                (self.gain_col + np.arange(ng))[:, None],
                np.ones((ng, 1, 1)),
                np.full((ng, 1, 1), self.gain_sigma**-2),
                self.gains.reshape(-1, 1),
            )
        # H is symmetric positive definite: a symmetric fill-reducing ordering, no pivoting
        factor = spla.splu(
            asm.matrix().tocsc(),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        dx = -factor.solve(asm.grad)
        n = 3 * self.n_pose
        self.x += dx[:n].reshape(-1, 3)
        self.x[:, 2] = g.wrap_angle(self.x[:, 2])
        self.lm += dx[n : self.bias_col].reshape(-1, 2)
        self.bias += dx[self.bias_col : self.gain_col]
        self.gains += dx[self.gain_col :].reshape(-1, 2)
        return float(np.max(np.abs(dx))), factor


@small_matrix_blas
def fleet_batch_reference(
    fs: FleetStream,
    config: FleetConfig,
    iterations: int = 50,
    gate_rounds: int = 50,
    initial: tuple[dict[int, Any], dict[str, np.ndarray]] | None = None,
    range_bias_sigma: float | None = None,
    odometry_gain_sigma: float | None = None,
) -> FleetBatch:
    """The batch optimum of the fleet's measurements (see the module docstring).

    ``range_bias_sigma`` (m, > 0): also estimate one range bias per robot with that prior
    sigma (``FleetBatch.range_bias``); None: no bias (the estimator's model).
    ``odometry_gain_sigma`` (> 0): also estimate each robot's yaw-rate and speed gains with
    that prior sigma (``FleetBatch.odometry_gains``); None: none.

    ``initial``: initial values (per robot a function of stamps (K,) -> world poses (K, 3),
    landmark name -> world position), e.g. an estimator's solution; default: dead reckoning
    from the start poses and each landmark from its first reading (Gauss-Newton from there may
    need many iterations on long runs)."""
    if range_bias_sigma is not None and not (
        math.isfinite(range_bias_sigma) and range_bias_sigma > 0.0
    ):
        raise ValueError(
            f"range_bias_sigma must be a finite positive number (m), got {range_bias_sigma}"
        )
    if odometry_gain_sigma is not None and not (
        math.isfinite(odometry_gain_sigma) and odometry_gain_sigma > 0.0
    ):
        raise ValueError(
            f"odometry_gain_sigma must be a finite positive number, got {odometry_gain_sigma}"
        )
    pb = _FleetProblem(fs, config, range_bias_sigma, odometry_gain_sigma)
    if initial is not None:
        pose_at, landmarks = initial
        for r in fs.robots:
            o = pb.offset[r]
            pb.x[o : o + pb.var_t[r].size] = pose_at[r](pb.var_t[r])
        for k, n in enumerate(pb.names):
            if n in landmarks:
                pb.lm[k] = landmarks[n]
    active = np.ones(pb.lm_pose.size + pb.rr_a.size, dtype=bool)
    gate = chi2_quantile(min(config.gate_probability, 0.999999999), 2)
    total = 0
    factor = None
    for _round in range(max(gate_rounds, 1)):
        sel = np.flatnonzero(active)
        for _it in range(iterations):
            total += 1
            size, factor = pb.step(sel)
            if size < 1e-7:
                break
        err, _jac, _cols, info = pb.readings()
        d2 = np.einsum("ki,kij,kj->k", err[sel], info[sel], err[sel])
        worst = int(np.argmax(d2)) if d2.size else 0
        if not d2.size or d2[worst] <= gate:
            break
        active[sel[worst]] = False
    assert factor is not None
    lm_cols = 3 * pb.n_pose + np.arange(2 * len(pb.names))
    unit = np.zeros((pb.nx, lm_cols.size))
    unit[lm_cols, np.arange(lm_cols.size)] = 1.0
    cov = factor.solve(unit)[lm_cols]
    poses = {
        r: (pb.var_t[r], pb.x[pb.offset[r] : pb.offset[r] + pb.var_t[r].size].copy())
        for r in fs.robots
    }
    return FleetBatch(
        pb.names,
        pb.lm.copy(),
        0.5 * (cov + cov.T),
        poses,
        int(np.count_nonzero(~active)),
        total,
        {r: float(pb.bias[k]) for k, r in enumerate(fs.robots)} if pb.bias.size else {},
        {r: (float(pb.gains[k, 0]), float(pb.gains[k, 1])) for k, r in enumerate(fs.robots)}
        if pb.gains.size
        else {},
    )


def in_odometry_frame(
    anchor: np.ndarray, names: list[str], means: np.ndarray, cov: np.ndarray
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """World landmarks (means (L, 2), joint covariance (2L, 2L)) in the odometry frame of a
    robot whose odometry origin is at ``anchor`` (x, y, theta) in the world (taken as exact:
    the placement variance is the replay's anchor variance): per landmark (mean, covariance),
    and the joint covariance."""
    c, s = math.cos(anchor[2]), math.sin(anchor[2])
    rt = np.array([[c, s], [-s, c]])
    local = (np.asarray(means) - anchor[:2]) @ rt.T
    big = np.kron(np.eye(len(names)), rt)
    joint = big @ cov @ big.T
    out = {
        n: (local[k].copy(), joint[2 * k : 2 * k + 2, 2 * k : 2 * k + 2].copy())
        for k, n in enumerate(names)
    }
    return out, 0.5 * (joint + joint.T)


def robot_results(
    fs: FleetStream,
    fleet_map: tuple[list[str], np.ndarray, np.ndarray],
    trajectories: dict[int, tuple[np.ndarray, np.ndarray]],
    counts: tuple[dict[int, dict[str, int]], dict[int, dict[str, int]]],
    run_time: float,
    mode: str = "offline, cooperative",
) -> dict[int, ReplayResult]:
    """One :class:`ReplayResult` per robot from the fleet's world map ``(names, means (L, 2),
    joint covariance)`` and world trajectories: the landmarks that robot read, in its
    odometry frame; ``counts``: the refusals and acceptances by robot."""
    names, means, cov = fleet_map
    rejected, accepted = counts
    out = {}
    for r in fs.robots:
        s = fs.streams[r]
        beacons, _joint = in_odometry_frame(s.anchor_pose, names, means, cov)
        own = set(s.obs_name)
        beacons = {n: v for n, v in beacons.items() if n in own}
        t, world = trajectories[r]
        local = g.compose(g.inverse(np.asarray(s.anchor_pose)), world) if t.size else world
        traj = np.column_stack([t, local]) if t.size else np.zeros((0, 4))
        merged = dict(s.rejected)
        for k, v in rejected.get(r, {}).items():
            merged[k] = merged.get(k, 0) + int(v)
        out[r] = ReplayResult(
            s, mode, beacons, [], traj, merged, dict(accepted.get(r, {})), run_time
        )
    return out


def robot_batch(fs: FleetStream, batch: FleetBatch, robot: int) -> BatchReference:
    """The fleet batch optimum as a single-robot ``BatchReference`` in that robot's odometry
    frame (the landmarks it read)."""
    s = fs.streams[robot]
    own = [n for n in batch.names if n in set(s.obs_name)]
    idx = [batch.names.index(n) for n in own]
    sel = np.concatenate([[2 * k, 2 * k + 1] for k in idx]) if idx else np.zeros(0, int)
    beacons, joint = in_odometry_frame(
        s.anchor_pose, own, batch.means[idx], batch.cov[np.ix_(sel, sel)]
    )
    return beacons, own, joint, batch.gated


def fleet_summary(batch: FleetBatch | None, truth: dict[str, np.ndarray]) -> dict[str, Any]:
    """The fleet batch optimum's world landmark RMSE (all landmarks)."""
    if batch is None:
        return {}
    err = [float(np.hypot(*(batch.means[k] - truth[n]))) for k, n in enumerate(batch.names)]
    out: dict[str, Any] = {
        "landmark_rmse_m": float(np.sqrt(np.mean(np.square(err)))) if err else math.nan,
        "gated": batch.gated,
        "iterations": batch.iterations,
    }
    if batch.range_bias:
        out["range_bias_m"] = {str(r): b for r, b in batch.range_bias.items()}
    if batch.odometry_gains:
        out["yaw_rate_gain"] = {str(r): v[0] for r, v in batch.odometry_gains.items()}
        out["speed_gain"] = {str(r): v[1] for r, v in batch.odometry_gains.items()}
    return out
