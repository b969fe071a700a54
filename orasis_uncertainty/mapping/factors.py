"""Vectorized linearization of pose-graph factors, SE(2) and SE(3).

Conventions (as the store's): poses are homogeneous matrices ``(k, n, n)`` relative to the
anchor of their component, uncertainty a right perturbation ``T = mean . Exp(delta)`` with
the tangent translation first. A *point* variable (a position-only frame) is its position
``p`` (``(k, d)``) in the anchor's axes, perturbed additively ``p = mean + delta``.

Factors (residual ``r``, whitened by ``W`` with ``W^T W`` the factor's information, so that a
rank-deficient information is handled by the same code):

- between (``"full"`` / ``"partial"``): ``r = Log(Z^-1 T_a^-1 T_b)`` (GTSAM's BetweenFactor),
  ``dr/d delta_a = -Jr^-1(r) Ad(T_ab^-1)``, ``dr/d delta_b = Jr^-1(r)`` (Sola et al. 2018,
  "A micro Lie theory", eqs. 41-44);
- point (``"point"``): ``r = R_Z^T (R_a^T (p_b - t_a) - t_Z)``: the translation of
  ``Z^-1 T_a^-1 T_b``, independent of any orientation of b;
- range-biased point (:class:`RangeBiasBlock`): a point factor whose reading also carries
  an unknown range bias ``b`` (m, a scalar calibration parameter, additive perturbation):
  the reading predicts ``t + b t / |t|`` for ``t = R_a^T (p_b - t_a)``;
- odometry with gains (:class:`OdometryGainBlock`, SE(2)): a between factor whose increment
  ``Z = (t, theta)`` was executed with a yaw-rate gain ``g`` and a speed gain ``k`` (two
  calibration parameters, additive): it predicts ``Z(g, k) = ((1 + k) R(g theta / 2) t,
  (1 + g) theta)``, residual ``Log(Z(g, k)^-1 T_a^-1 T_b)``.

The group arithmetic is geometry's (``se2`` / ``se3`` kernels); this module only stacks it.
Cost: O(k) numpy work per call, no Python loop over factors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orasis_uncertainty.geometry import se2, se3, so3

__all__ = [
    "FactorBlock",
    "OdometryGainBlock",
    "PriorBlock",
    "RangeBiasBlock",
    "between_terms",
    "exp_retract",
    "gained_increment",
    "log_error",
    "odometry_gain_terms",
    "point_terms",
    "range_bias_terms",
    "relative_positions",
    "whitening",
]


def whitening(info: np.ndarray, rank_rtol: float = 1e-12) -> np.ndarray:
    """A ``(r, m)`` matrix W with ``W^T W = info`` (PSD), r = numerical rank of info."""
    m = info.shape[0]
    try:
        return np.linalg.cholesky(info).T
    except np.linalg.LinAlgError:
        pass
    w, U = np.linalg.eigh(0.5 * (info + info.T))
    keep = w > rank_rtol * max(float(w.max()), 0.0)
    if not keep.any():
        return np.zeros((0, m))
    return np.sqrt(w[keep])[:, None] * U[:, keep].T


def _inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of homogeneous matrices (k, n, n), through geometry's kernels."""
    d = T.shape[-1] - 1
    out = np.zeros_like(T)
    if d == 2:
        return se2.to_matrix(se2.inverse(se2.from_matrix(T)))
    R, t = se3.inverse(T[..., :3, :3], T[..., :3, 3])
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def log_error(E: np.ndarray) -> np.ndarray:
    """``Log`` of homogeneous matrices (k, n, n) -> tangents (k, dof)."""
    if E.shape[-1] == 3:
        return se2.log(se2.from_matrix(E))
    return se3.log(E[..., :3, :3], E[..., :3, 3])


def exp_retract(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``T Exp(delta)`` for poses (k, n, n) and tangents (k, dof); rotations re-orthonormalized
    (2D: exactly, through the heading; 3D: one Newton step towards the polar factor,
    ``R (3 I - R^T R) / 2``, which squares the departure from orthonormality: a product of
    two rotations departs by round-off, so the result is the polar factor to round-off, at
    a tenth of an SVD's cost)."""
    if T.shape[-1] == 3:
        return se2.to_matrix(se2.compose(se2.from_matrix(T), se2.exp(delta)))
    out = T @ se3.to_matrix(*se3.exp(delta))
    R = out[..., :3, :3]
    out[..., :3, :3] = R @ (_HALF_3I - 0.5 * (np.swapaxes(R, -1, -2) @ R))
    return out


_HALF_3I = 1.5 * np.eye(3)


def _inv_jr(r: np.ndarray) -> np.ndarray:
    if r.shape[-1] == 3:
        return se2.inverse_right_jacobian(r)
    return se3.inverse_right_jacobian_stacked(r)


def _inv_adjoint(T: np.ndarray) -> np.ndarray:
    if T.shape[-1] == 3:
        return se2.inverse_adjoint(se2.from_matrix(T))
    return se3.inverse_adjoint(T[..., :3, :3], T[..., :3, 3])


def between_terms(
    Ta: np.ndarray, Tb: np.ndarray, Zinv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual ``Log(Z^-1 T_a^-1 T_b)`` (k, D) and its Jacobians (k, D, D) in delta_a and
    delta_b (right perturbations). ``Zinv`` is the stack of ``Z^-1``."""
    r, Jinv, Adinv = _between_parts(Ta, Tb, Zinv)
    return r, -Jinv @ Adinv, Jinv


def _between_parts(
    Ta: np.ndarray, Tb: np.ndarray, Zinv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, Jr^-1(r), Ad(T_ab^-1))`` of stacked between factors (``J_a = -Jr^-1 Ad``)."""
    Tab = _inverse(Ta) @ Tb
    r = log_error(Zinv @ Tab)
    return r, _inv_jr(r), _inv_adjoint(Tab)


def point_terms(
    Ta: np.ndarray, pb: np.ndarray, Z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual ``R_Z^T (R_a^T (p_b - t_a) - t_Z)`` (k, d) and its Jacobians in delta_a
    (k, d, D: right perturbation of pose a) and in delta_b (k, d, d: additive on the point).

    With ``T_a Exp(rho, phi)``: ``R_a^T (p_b - t_a)`` moves by ``-rho + [t_ab]x phi`` (3D;
    2D: ``phi (t_y, -t_x)``), and by ``R_a^T delta_b`` for the point."""
    d = Z.shape[-1] - 1
    Ra = Ta[:, :d, :d]
    RZt = np.swapaxes(Z[:, :d, :d], 1, 2)
    RaT = np.swapaxes(Ra, 1, 2)
    tab = np.einsum("kij,kj->ki", RaT, pb - Ta[:, :d, d])
    r = np.einsum("kij,kj->ki", RZt, tab - Z[:, :d, d])
    k = Ta.shape[0]
    J0 = np.empty((k, d, d + (1 if d == 2 else 3)))
    J0[:, :, :d] = -np.eye(d)
    if d == 2:
        J0[:, 0, 2] = tab[:, 1]
        J0[:, 1, 2] = -tab[:, 0]
    else:
        J0[:, :, 3:] = so3.hat(tab)
    Ja = RZt @ J0
    Jb = RZt @ RaT
    return r, Ja, Jb


@dataclass
class FactorBlock:
    """Stacked factors of one kind and one rank: variable indices ``ia``/``ib`` (k,), the
    measurements ``Z`` (k, n, n) and whitenings ``W`` (k, r, m) (m = D, or d for points)."""

    kind: str  # "between" (full or partial information) or "point"
    ia: np.ndarray
    ib: np.ndarray
    Z: np.ndarray
    W: np.ndarray

    def __post_init__(self) -> None:
        self.Zinv = _inverse(self.Z) if self.kind != "point" else None

    def linearize(
        self, T: np.ndarray, P: np.ndarray, point: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whitened residuals (k, r) and Jacobians ``W J_a``, ``W J_b`` at poses ``T``
        (homogeneous, indexed by pose variable) and points ``P`` (indexed by point
        variable; ``ib`` indexes them for a point block). ``point`` (by variable): which
        variables are points; a point block's ``b`` that is a pose (a position-only
        relation to a full frame) is then perturbed on the right, its translation moving by
        ``R_b rho`` (``J_b`` on its translation dims; None: every ``b`` a point)."""
        if self.kind == "point":
            r, Ja, Jb = point_terms(T[self.ia], P[self.ib], self.Z)
            if point is not None:
                poses = ~point[self.ib]
                if poses.any():
                    d = Jb.shape[-1]
                    Jb = Jb.copy()
                    Jb[poses] = Jb[poses] @ T[self.ib[poses], :d, :d]
        else:
            assert self.Zinv is not None
            r, Ja, Jb = between_terms(T[self.ia], T[self.ib], self.Zinv)
        W = self.W
        return np.einsum("kij,kj->ki", W, r), W @ Ja, W @ Jb

    def gradient_terms(
        self, T: np.ndarray, P: np.ndarray, point: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(y, J_a^T y, J_b^T y)``: the whitened residuals (k, r) and each factor's
        gradient in its two variables ((k, D); a point block's b (k, d)), as
        :meth:`linearize` gives them; a between block without forming ``W J``:
        ``J_b^T y = Jr^-T W^T y``, ``J_a^T y = -Ad(T_ab^-1)^T J_b^T y``."""
        if self.kind == "point":
            y, A, B = self.linearize(T, P, point)
            return y, np.einsum("kji,kj->ki", A, y), np.einsum("kji,kj->ki", B, y)
        assert self.Zinv is not None
        r, Jinv, Adinv = _between_parts(T[self.ia], T[self.ib], self.Zinv)
        W = self.W
        y = np.einsum("kij,kj->ki", W, r)
        gb = np.einsum("kji,kj->ki", Jinv, np.einsum("kji,kj->ki", W, y))
        return y, -np.einsum("kji,kj->ki", Adinv, gb), gb


def range_bias_terms(
    Ta: np.ndarray, pb: np.ndarray, Z: np.ndarray, bias: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual and Jacobians of range-biased point factors (k stacked).

    The reading ``Z`` (its translation ``t_Z`` in a's axes, rotated by ``R_Z``) of the point
    ``t = R_a^T (p_b - t_a)`` seen with a range bias ``bias`` (k,) [m] predicts
    ``h = t + bias u``, ``u = t / |t|``; residual ``r = R_Z^T (h - t_Z)`` (k, d). Jacobians:
    ``dh/dt = M = I + bias (I - u u^T) / |t|`` applied to those of ``t`` (in delta_a, right
    perturbation of pose a, (k, d, D); in delta_b, additive on the point, (k, d, d)), and
    ``dr/d bias = R_Z^T u`` (k, d, 1). ``|t|`` is floored at 1e-12 m."""
    d = Z.shape[-1] - 1
    k = Ta.shape[0]
    eye = np.broadcast_to(np.eye(d + 1), (k, d + 1, d + 1))
    t, Jt_a, Jt_b = point_terms(Ta, pb, eye)  # t itself and its Jacobians
    rng = np.maximum(np.linalg.norm(t, axis=1), 1e-12)
    u = t / rng[:, None]
    bias = np.asarray(bias, dtype=float).reshape(k)
    M = np.eye(d) + (bias / rng)[:, None, None] * (np.eye(d) - u[:, :, None] * u[:, None, :])
    RZt = np.swapaxes(Z[:, :d, :d], 1, 2)
    RZtM = RZt @ M
    r = np.einsum("kij,kj->ki", RZt, t + bias[:, None] * u - Z[:, :d, d])
    Jc = np.einsum("kij,kj->ki", RZt, u)[:, :, None]
    return r, RZtM @ Jt_a, RZtM @ Jt_b, Jc


@dataclass
class RangeBiasBlock:
    """Stacked range-biased point factors (:func:`range_bias_terms`): pose variables ``ia``,
    point variables ``ib`` (a pose variable there: a position-only reading of a full frame,
    see ``point`` below), calibration parameters ``ic`` (indices into the graph's parameter
    vector), readings ``Z`` (k, n, n) and whitenings ``W`` (k, r, d)."""

    ia: np.ndarray
    ib: np.ndarray
    ic: np.ndarray
    Z: np.ndarray
    W: np.ndarray
    b_pose = False  # variable b: its translation columns only

    def linearize(
        self, T: np.ndarray, P: np.ndarray, params: np.ndarray, point: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Whitened residuals (k, r) and Jacobians ``W J_a`` (k, r, D), ``W J_b`` (k, r, d:
        on the translation dims of a pose ``b``, whose translation moves by ``R_b rho``),
        ``W J_c`` (k, r, 1), at poses ``T``, points ``P`` and parameter values ``params``."""
        r, Ja, Jb, Jc = range_bias_terms(T[self.ia], P[self.ib], self.Z, params[self.ic])
        if point is not None:
            poses = ~point[self.ib]
            if poses.any():
                d = Jb.shape[-1]
                Jb[poses] = Jb[poses] @ T[self.ib[poses], :d, :d]
        W = self.W
        return np.einsum("kij,kj->ki", W, r), W @ Ja, W @ Jb, W @ Jc


def gained_increment(Z: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SE(2) increments ``Z`` (k, 3, 3) as executed with ``gains`` (k, 2: yaw-rate gain g,
    speed gain k): ``Z(g, k) = ((1 + k) R(g theta / 2) t, (1 + g) theta)`` (k, 3, 3), theta
    the increment's (wrapped) angle; exact for the speed gain, for the yaw-rate gain to first
    order along an arc of constant curvature. Also its right-perturbation derivative in
    (g, k), (k, 3, 2): ``Z(c + dc) = Z(c) Exp(J dc)`` to first order."""
    x = se2.from_matrix(Z)
    gg, kk = gains[:, 0], gains[:, 1]
    th = x[:, 2]
    half = 0.5 * gg * th
    c, s = np.cos(half), np.sin(half)
    rot = np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]], axis=1)
    xc = np.column_stack([(1.0 + kk)[:, None] * rot, (1.0 + gg) * th])
    dp = np.zeros((Z.shape[0], 3, 2))  # additive (x, y, theta) derivative
    dp[:, 0, 0] = -(1.0 + kk) * 0.5 * th * rot[:, 1]
    dp[:, 1, 0] = (1.0 + kk) * 0.5 * th * rot[:, 0]
    dp[:, 2, 0] = th
    dp[:, :2, 1] = rot
    cc, sc = np.cos(xc[:, 2]), np.sin(xc[:, 2])
    J = dp.copy()
    J[:, 0] = cc[:, None] * dp[:, 0] + sc[:, None] * dp[:, 1]
    J[:, 1] = -sc[:, None] * dp[:, 0] + cc[:, None] * dp[:, 1]
    return se2.to_matrix(xc), J


def odometry_gain_terms(
    Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray, gains: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual ``Log(Z(g, k)^-1 T_a^-1 T_b)`` (k, 3) of SE(2) odometry increments ``Z``
    executed with ``gains`` (k, 2; :func:`gained_increment`) and its Jacobians in delta_a,
    delta_b (right perturbations, (k, 3, 3)) and in the gains (k, 3, 2): with
    ``Z(c + dc) = Z(c) Exp(J dc)``, ``dr/dc = -Jl^-1(r) J``, ``Jl^-1(r) = Jr^-1(-r)``."""
    Zc, J = gained_increment(Z, gains)
    r, Ja, Jb = between_terms(Ta, Tb, _inverse(Zc))
    Jc = -se2.inverse_right_jacobian(-r) @ J
    return r, Ja, Jb, Jc


@dataclass
class OdometryGainBlock:
    """Stacked SE(2) odometry factors with gains (:func:`odometry_gain_terms`): pose
    variables ``ia``, ``ib``, the calibration parameters ``ic`` (k, 2: the yaw-rate gain's and
    the speed gain's indices into the graph's parameter vector), increments ``Z`` (k, 3, 3)
    and whitenings ``W`` (k, r, 3). ``b_pose``: variable b is a pose (all its columns)."""

    ia: np.ndarray
    ib: np.ndarray
    ic: np.ndarray
    Z: np.ndarray
    W: np.ndarray
    b_pose = True

    def linearize(
        self, T: np.ndarray, P: np.ndarray, params: np.ndarray, point: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Whitened residuals (k, r) and Jacobians ``W J_a``, ``W J_b`` (k, r, 3), ``W J_c``
        (k, r, 2) at poses ``T`` and parameter values ``params`` (``P``, ``point``: unused)."""
        r, Ja, Jb, Jc = odometry_gain_terms(T[self.ia], T[self.ib], self.Z, params[self.ic])
        W = self.W
        return np.einsum("kij,kj->ki", W, r), W @ Ja, W @ Jb, W @ Jc


def relative_positions(
    T: np.ndarray, axes: np.ndarray, Tr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions of frames in a reference frame, and their first-order Jacobians.

    ``T`` (k, n, n): the frames (anchor coordinates); ``axes`` (k, d, d): the rotation that
    maps each frame's position perturbation to anchor axes (``R_i`` for a right perturbation,
    the identity for an additive point); ``Tr`` (n, n): the reference (right perturbation).
    Returns ``p`` (k, d) = ``R_r^T (t_i - t_r)``, ``Ji`` (k, d, d) on each frame's position
    perturbation (``R_r^T axes_i``) and ``Jr`` (k, d, D) on the reference's perturbation
    (``[-I, [p]x]``; 2D: ``[-I, (p_y, -p_x)]``)."""
    d = Tr.shape[-1] - 1
    RrT = Tr[:d, :d].T
    p = (T[:, :d, d] - Tr[:d, d]) @ RrT.T
    Ji = RrT @ axes
    k = T.shape[0]
    Jr = np.zeros((k, d, 3 if d == 2 else 6))
    Jr[:, :, :d] = -np.eye(d)
    if d == 2:
        Jr[:, 0, 2] = p[:, 1]
        Jr[:, 1, 2] = -p[:, 0]
    else:
        Jr[:, :, 3:] = so3.hat(p)
    return p, Ji, Jr


@dataclass
class PriorBlock:
    """A Gaussian on several nodes left by a marginalization (a Schur complement, linearized
    at ``T0``): whitened residual ``y = W [l_1; ...; l_k] + y0`` with ``l_i = Log(T0_i^-1 T_i)``
    for a pose node (Jacobian ``Jr^-1(l_i)``) and ``l_i = p_i - p0_i`` for a point node
    (additive, anchor axes). ``widths[i]`` columns of W belong to node i (0: the node was
    the fixed anchor then, and does not enter)."""

    nodes: np.ndarray
    T0: np.ndarray
    point: np.ndarray
    widths: np.ndarray
    W: np.ndarray
    y0: np.ndarray

    def remap(self, index: dict[int, int]) -> PriorBlock:
        """The same prior with its nodes renamed through ``index``."""
        nodes = np.array([index[int(n)] for n in self.nodes], dtype=np.int64)
        return PriorBlock(nodes, self.T0, self.point, self.widths, self.W, self.y0)

    def linearize(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual (r,) and Jacobian (r, sum widths) at the nodes' means ``T``."""
        d = T.shape[-1] - 1
        locs, jacs = [], []
        for k, nd in enumerate(self.nodes):
            w = int(self.widths[k])
            if not w:
                continue
            if self.point[k]:
                locs.append(T[nd, :d, d] - self.T0[k, :d, d])
                jacs.append(np.eye(w))
            else:
                E = _inverse(self.T0[k][None]) @ T[nd][None]
                r = log_error(E)
                locs.append(r[0])
                jacs.append(_inv_jr(r)[0])
        local = np.concatenate(locs) if locs else np.zeros(0)
        J = np.zeros((len(local), len(local)))
        c = 0
        for Jk in jacs:
            w = Jk.shape[0]
            J[c : c + w, c : c + w] = Jk
            c += w
        return self.W @ local + self.y0, self.W @ J
