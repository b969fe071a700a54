"""SE(3): rigid transforms in space, as single poses (:class:`SE3`), batches (:class:`SE3Batch`)
and vectorized module-level functions on raw arrays.

Conventions (docs/conventions.md; Sola, Deray, Atchuthan 2018, "A micro Lie theory for state
estimation in robotics", arXiv:1812.01537, Sec. 4 and App. D; Barfoot & Furgale, IEEE T-RO
30(3) 2014):

- A pose is a rotation ``R`` (3x3) and a translation ``t`` (3,): the child frame's
  orientation and origin in the parent frame, ``T = [[R, t], [0, 1]]``. Raw functions take
  and return the pair ``(R, t)`` with shapes ``(..., 3, 3)`` and ``(..., 3)``.
- Tangent vectors are ``xi = (rho, phi) = (x, y, z, rx, ry, rz)``, translation first (the
  ROS covariance order); ``Exp(xi) = (exp(phi), Jl(phi) rho)``. GTSAM orders Pose3 tangents
  (phi, rho); mrob and Barfoot-Furgale's paper order them (rho, phi) too but perturb on the
  left.
- Perturbations are on the right: ``T (+) xi = T Exp(xi)`` (``T.plus(xi)``) and
  ``T1 (-) T0 = Log(T0^-1 T1)`` (``T1.minus(T0)``); uncertainty is
  ``T = mean Exp(xi), xi ~ N(0, cov)``. The classes share :class:`~.transform.RigidTransform`.
- Jacobians (right, Sola 2018 Sec. IV and App. D): ``d(X Y)/dX = Ad(Y^-1)``, ``d(X Y)/dY = I``,
  ``d(X^-1)/dX = -Ad(X)``, ``Exp(xi + d) ~= Exp(xi) Exp(Jr(xi) d)``.
- ``Ad(T) = [[R, [t]x R], [0, R]]`` so that ``T Exp(xi) = Exp(Ad(T) xi) T``.
- ``ad(xi) = [[[phi]x, [rho]x], [0, [phi]x]]`` (the "curly wedge" of Barfoot-Furgale, in
  this translation-first order), ``ad(xi1) xi2 = vee([xi1^, xi2^])``.

Small angles use Taylor series (no 0/0); ``log`` is accurate up to and at pi.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any, Self, overload

import numpy as np

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.transform import RigidTransform
from orasis_uncertainty.geometry.validation import (
    check_finite,
    check_quaternion,
    check_rotation,
    check_shape,
)

__all__ = [
    "DOF",
    "SE3",
    "SE3Batch",
    "ad",
    "adjoint",
    "between",
    "between_adjoint_float",
    "between_terms_float",
    "compose",
    "exp",
    "from_matrix",
    "hat",
    "inverse",
    "inverse_adjoint",
    "inverse_adjoint_float",
    "inverse_left_jacobian",
    "inverse_right_jacobian",
    "inverse_right_jacobian_stacked",
    "left_jacobian",
    "log",
    "relative_adjoint_float",
    "right_jacobian",
    "right_jacobian_float",
    "to_matrix",
    "transform_points",
    "vee",
]

DOF = 6
_SERIES_T = 0.2
_EYE3 = np.eye(3)


# --------------------------------------------------------------------------------------
# vectorized functions on raw arrays: R (..., 3, 3), t (..., 3), xi (..., 6)
# --------------------------------------------------------------------------------------


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (broadcasting), component by component."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def compose(
    R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``T1 T2``: returns ``(R1 R2, R1 t2 + t1)`` (broadcasting over batch dims)."""
    R = np.matmul(R1, R2)
    t = np.einsum("...ij,...j->...i", R1, t2) + t1
    return R, t


def inverse(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T^-1``: returns ``(R^T, -R^T t)``."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def between(
    R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``T1^-1 T2``: returns ``(R1^T R2, R1^T (t2 - t1))``."""
    R1t = np.swapaxes(R1, -1, -2)
    return np.matmul(R1t, R2), np.einsum("...ij,...j->...i", R1t, t2 - t1)


def _cross3(a: tuple, b: tuple) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _exp_single(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scalar-code :func:`exp` of one tangent (6,)."""
    x, y, z, wx, wy, wz = xi.tolist()
    _, B, C = so3.exp_coeffs_float(wx * wx + wy * wy + wz * wz)
    phi, rho = (wx, wy, wz), (x, y, z)
    pr = _cross3(phi, rho)
    ppr = _cross3(phi, pr)
    R = np.array(so3.exp_rows(wx, wy, wz))
    t = np.array([rho[i] + B * pr[i] + C * ppr[i] for i in range(3)])
    return R, t


def _log_single(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Scalar-code :func:`log` of one pose."""
    phi = so3.log_float(R.ravel().tolist())
    D = so3.log_coeff_float(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    tt = tuple(t.tolist())
    pt = _cross3(phi, tt)
    ppt = _cross3(phi, pt)
    return np.array([tt[i] - 0.5 * pt[i] + D * ppt[i] for i in range(3)] + list(phi))


def exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exponential map of tangents (..., 6) ``(rho, phi)`` -> ``(R, t)``.

    ``R = exp(phi)``, ``t = Jl(phi) rho = rho + B phi x rho + C phi x (phi x rho)``.
    """
    xi = np.asarray(xi, dtype=np.float64)
    if xi.ndim == 1:
        return _exp_single(xi)
    rho, phi = xi[..., :3], xi[..., 3:]
    t2 = np.einsum("...i,...i->...", phi, phi)
    A, B, C = so3.exp_coeffs(t2, np.sqrt(t2))
    K = so3.hat(phi)
    R = _EYE3 + A[..., None, None] * K + B[..., None, None] * (K @ K)
    pr = _cross(phi, rho)
    ppr = _cross(phi, pr)
    t = rho + B[..., None] * pr + C[..., None] * ppr
    return R, t


def log(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Logarithm ``(R, t)`` -> tangents (..., 6) ``(rho, phi)``, ``|phi| <= pi``.

    ``phi = so3.log(R)``, ``rho = Jl(phi)^-1 t = t - phi x t / 2 + D phi x (phi x t)``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim == 2 and t.ndim == 1:
        return _log_single(R, t)
    phi = so3.log(R)
    t2 = np.einsum("...i,...i->...", phi, phi)
    D = so3.log_coeff(t2, np.sqrt(t2))
    pt = _cross(phi, t)
    rho = t - 0.5 * pt + D[..., None] * _cross(phi, pt)
    return np.concatenate([rho, phi], axis=-1)


def adjoint(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Adjoint (..., 6, 6) ``[[R, [t]x R], [0, R]]`` in tangent order (rho, phi)."""
    R = np.asarray(R, dtype=np.float64)
    out = np.zeros((*R.shape[:-2], 6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    if R.ndim == 2:
        tx, ty, tz = np.asarray(t, dtype=np.float64).tolist()
        out[:3, 3:] = np.array([0.0, -tz, ty, tz, 0.0, -tx, -ty, tx, 0.0]).reshape(3, 3) @ R
    else:
        out[..., :3, 3:] = so3.hat(t) @ R
    return out


def inverse_adjoint(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``Ad(T^-1) = Ad(T)^-1 = [[R^T, -R^T [t]x], [0, R^T]]`` (..., 6, 6).

    This is the right Jacobian ``d(X T)/dX`` of a composition (Sola 2018, Sec. IV).
    """
    R = np.asarray(R, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros((*R.shape[:-2], 6, 6))
    out[..., :3, :3] = Rt
    out[..., 3:, 3:] = Rt
    if R.ndim == 2:
        tx, ty, tz = np.asarray(t, dtype=np.float64).tolist()
        out[:3, 3:] = Rt @ np.array([0.0, tz, -ty, -tz, 0.0, tx, ty, -tx, 0.0]).reshape(3, 3)
    else:
        out[..., :3, 3:] = np.swapaxes(so3.hat(t) @ R, -1, -2)  # ([t]x R)^T = -R^T [t]x
    return out


def ad(xi: np.ndarray) -> np.ndarray:
    """Curly wedge (..., 6, 6) ``[[[phi]x, [rho]x], [0, [phi]x]]`` of tangents (..., 6)."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 6, 6))
    P = so3.hat(xi[..., 3:])
    out[..., :3, :3] = P
    out[..., 3:, 3:] = P
    out[..., :3, 3:] = so3.hat(xi[..., :3])
    return out


def hat(xi: np.ndarray) -> np.ndarray:
    """Wedge: tangents (..., 6) -> Lie algebra matrices (..., 4, 4) ``[[[phi]x, rho], [0, 0]]``."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 4, 4))
    out[..., :3, :3] = so3.hat(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def vee(X: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (..., 4, 4) -> (..., 6)."""
    X = np.asarray(X, dtype=np.float64)
    return np.concatenate([X[..., :3, 3], so3.vee(X[..., :3, :3])], axis=-1)


def _series_q2(t2: Any) -> Any:
    """(t^2 + 2 cos t - 2) / (2 t^4) by its Taylor series."""
    return 1.0 / 24.0 - t2 / 720.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0 * (1.0 - t2 / 132.0)))


def _series_q3(t2: Any) -> Any:
    """(2 t - 3 sin t + t cos t) / (2 t^5) by its Taylor series."""
    return 1.0 / 120.0 - t2 / 2520.0 * (1.0 - t2 / 48.0 * (1.0 - t2 / 82.5 * (1.0 - t2 / 124.8)))


def q_coeffs(t2: Any) -> tuple[Any, Any, Any]:
    """Coefficients of Barfoot's Q: c1 = (t - sin t)/t^3, c2 = (t^2 + 2 cos t - 2)/(2 t^4),
    c3 = (2 t - 3 sin t + t cos t)/(2 t^5); Taylor series below |t| = 0.2."""
    if np.ndim(t2) == 0:
        t2 = float(t2)
        t = math.sqrt(t2)
        if t < _SERIES_T:
            c1, c2, c3 = so3.series_c(t2), _series_q2(t2), _series_q3(t2)
        else:
            s, c = math.sin(t), math.cos(t)
            c1 = (t - s) / (t2 * t)
            c2 = (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2)
            c3 = (2.0 * t - 3.0 * s + t * c) / (2.0 * t2 * t2 * t)
        return np.float64(c1), np.float64(c2), np.float64(c3)
    t = np.sqrt(t2)
    small = t < _SERIES_T
    ts = np.where(small, 1.0, t)
    s, c = np.sin(ts), np.cos(ts)
    ts2 = ts * ts
    c1 = np.where(small, so3.series_c(t2), (ts - s) / (ts2 * ts))
    c2 = np.where(small, _series_q2(t2), (ts2 + 2.0 * c - 2.0) / (2.0 * ts2 * ts2))
    c3 = np.where(small, _series_q3(t2), (2.0 * ts - 3.0 * s + ts * c) / (2.0 * ts2 * ts2 * ts))
    return c1, c2, c3


def _q_matrix(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Barfoot's Q(rho, phi) (Barfoot & Furgale, T-RO 2014; Sola 2018 App. D), (..., 3, 3)."""
    t2 = np.einsum("...i,...i->...", phi, phi)
    c1, c2, c3 = q_coeffs(t2)
    P = so3.hat(rho)
    F = so3.hat(phi)
    FP = F @ P
    PF = P @ F
    FPF = FP @ F
    FFP = F @ FP
    PFF = PF @ F
    FPFF = FPF @ F
    FFPF = F @ FPF
    e = (..., None, None)
    return (
        0.5 * P + c1[e] * (FP + PF + FPF) + c2[e] * (FFP + PFF - 3.0 * FPF) + c3[e] * (FPFF + FFPF)
    )


def _block_jacobian(xi: np.ndarray, diagonal: Any) -> np.ndarray:
    """``[[D(phi), Q(rho, phi)], [0, D(phi)]]`` (..., 6, 6) with ``D = diagonal(phi)`` (the
    SO(3) left Jacobian or its inverse) and Barfoot-Furgale's ``Q`` top right."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, phi = xi[..., :3], xi[..., 3:]
    out = np.zeros((*xi.shape[:-1], 6, 6))
    D = diagonal(phi)
    out[..., :3, :3] = D
    out[..., 3:, 3:] = D
    out[..., :3, 3:] = _q_matrix(rho, phi)
    return out


def left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian (..., 6, 6) ``[[Jl(phi), Q(rho, phi)], [0, Jl(phi)]]``."""
    return _block_jacobian(xi, so3.left_jacobian)


def right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian (..., 6, 6) ``[[Jr(phi), Q(-rho, -phi)], [0, Jr(phi)]] = Jl(-xi)``."""
    xi = np.asarray(xi, dtype=np.float64)
    return left_jacobian(-xi)


def _inverse_block(J: np.ndarray) -> np.ndarray:
    """Inverse of ``[[A, Q], [0, A]]`` given ``A^-1`` in both diagonal blocks and Q top right."""
    Ai = J[..., :3, :3]
    J[..., :3, 3:] = -Ai @ J[..., :3, 3:] @ Ai
    return J


def inverse_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """``Jl(xi)^-1 = [[Jl^-1, -Jl^-1 Q Jl^-1], [0, Jl^-1]]`` (valid for ``|phi| < 2 pi``)."""
    return _inverse_block(_block_jacobian(xi, so3.inverse_left_jacobian))


def inverse_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """``Jr(xi)^-1 = Jl(-xi)^-1`` (valid for ``|phi| < 2 pi``)."""
    xi = np.asarray(xi, dtype=np.float64)
    return inverse_left_jacobian(-xi)


def inverse_right_jacobian_stacked(xi: np.ndarray) -> np.ndarray:
    """:func:`inverse_right_jacobian` of tangents (k, 6), from the expanded Q of
    :func:`right_jacobian_float` (element-wise on the stack, two stacked 3x3 products: the
    pose graph's per-factor linearization). ``Jr^-1 = [[D, -D Q D], [0, D]]`` with
    ``D = Jl(-phi)^-1`` and ``Q = Q(-rho, -phi)``."""
    xi = np.asarray(xi, dtype=np.float64)
    r, f = -xi[:, :3], -xi[:, 3:]
    t2 = np.einsum("ki,ki->k", f, f)
    c1, c2, c3 = q_coeffs(t2)
    sdot = np.einsum("ki,ki->k", f, r)
    u = _cross(f, r)
    e = (slice(None), None, None)
    rf = r[:, :, None] * f[:, None, :]
    uf = u[:, :, None] * f[:, None, :]
    ff = f[:, :, None] * f[:, None, :]
    F = so3.hat(f)
    Q = 0.5 * so3.hat(r)
    Q += ((c2 - c1) * sdot)[e] * F
    Q += c1[e] * (rf + np.swapaxes(rf, 1, 2))
    Q += c2[e] * (uf - np.swapaxes(uf, 1, 2))
    Q += (-2.0 * c3 * sdot)[e] * ff
    Q += ((-2.0 * c1 + 2.0 * c3 * t2) * sdot)[e] * _EYE3
    b = so3.log_coeff(t2, np.sqrt(t2))[e]
    D = b * ff
    D -= 0.5 * F
    D += _EYE3 - b * t2[e] * _EYE3
    out = np.zeros((len(xi), 6, 6))
    out[:, :3, :3] = D
    out[:, 3:, 3:] = D
    out[:, :3, 3:] = -(D @ Q @ D)
    return out


def _hat_tuple(v: tuple) -> tuple:
    x, y, z = v
    return (0.0, -z, y, z, 0.0, -x, -y, x, 0.0)


def _matmul3_tuple(A: tuple, B: tuple) -> tuple:
    """Product of two 3x3 matrices given as flat row-major tuples."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )  # fmt: skip


def right_jacobian_float(xi: np.ndarray, inverse: bool = False) -> np.ndarray:
    """:func:`right_jacobian` (or, ``inverse``, :func:`inverse_right_jacobian`) of one
    tangent (6,) in scalar float arithmetic (the per-factor hot path of the pose graph):
    Jr(xi) = Jl(-xi) = [[D, Q], [0, D]] with D = Jl(-phi) (or Jl(-phi)^-1 and top right
    -D Q D), Q = Q(-rho, -phi) of Barfoot & Furgale (2014), expanded with
    [a]x [b]x = b a^T - (a . b) I (s = phi . rho, u = phi x rho, t2 = |phi|^2):
    Q(r, f) = P/2 + c1 (r f^T + f r^T - 2 s I - s F) + c2 (u f^T - f u^T + s F)
    - 2 c3 s (f f^T - t2 I), with P = [r]x, F = [f]x and se3's coefficients c1, c2, c3."""
    Dm, Q = _jacobian_blocks(xi.tolist(), inverse)
    d0, d1, d2, d3, d4, d5, d6, d7, d8 = Dm
    q0, q1, q2, q3, q4, q5, q6, q7, q8 = Q
    return np.array(
        [
            d0, d1, d2, q0, q1, q2, d3, d4, d5, q3, q4, q5, d6, d7, d8, q6, q7, q8,
            0.0, 0.0, 0.0, d0, d1, d2, 0.0, 0.0, 0.0, d3, d4, d5, 0.0, 0.0, 0.0, d6, d7, d8,
        ]
    ).reshape(6, 6)  # fmt: skip


def _q_coeffs_float(t2: float) -> tuple[float, float, float]:
    """:func:`q_coeffs` of a Python float, as Python floats (the same arithmetic)."""
    t = math.sqrt(t2)
    if t < _SERIES_T:
        return so3.series_c(t2), _series_q2(t2), _series_q3(t2)
    s, c = math.sin(t), math.cos(t)
    return (
        (t - s) / (t2 * t),
        (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2),
        (2.0 * t - 3.0 * s + t * c) / (2.0 * t2 * t2 * t),
    )


def _jacobian_blocks(xi: Sequence[float], inverse: bool) -> tuple[tuple, tuple]:
    """The blocks ``(D, Q)`` (flat row-major 3x3 tuples) of :func:`right_jacobian_float`,
    ``[[D, Q], [0, D]]``, of the tangent ``xi`` (6 floats), written out: with r = -rho,
    f = -phi, s = f . r, t2 = |f|^2, Q's antisymmetric part c1-free terms are one skew
    matrix, ``P/2 + kF F + c2 (u f^T - f u^T) = [w]x`` with ``u f^T - f u^T = [f x u]x`` and
    ``f x u = s f - t2 r``: ``w = (1/2 - c2 t2) r + (c2 - c1 + c2) s f``; its symmetric part
    is ``c1 (r f^T + f r^T) - 2 c3 s f f^T + kd I``."""
    x, y, z, wx, wy, wz = xi
    r0, r1, r2 = -x, -y, -z
    f0, f1, f2 = -wx, -wy, -wz
    t2 = f0 * f0 + f1 * f1 + f2 * f2
    c1, c2, c3 = _q_coeffs_float(t2)
    sdot = f0 * r0 + f1 * r1 + f2 * r2
    kd = -2.0 * c1 * sdot + 2.0 * c3 * sdot * t2
    kff = -2.0 * c3 * sdot
    kr = 0.5 - c2 * t2
    kf = (c2 - c1 + c2) * sdot
    w0, w1, w2 = kr * r0 + kf * f0, kr * r1 + kf * f1, kr * r2 + kf * f2
    g0, g1, g2 = c1 * r0 + kff * f0, c1 * r1 + kff * f1, c1 * r2 + kff * f2  # S = g f^T + c1 f r^T
    s00 = g0 * f0 + c1 * f0 * r0 + kd
    s11 = g1 * f1 + c1 * f1 * r1 + kd
    s22 = g2 * f2 + c1 * f2 * r2 + kd
    s01 = g0 * f1 + c1 * f0 * r1
    s02 = g0 * f2 + c1 * f0 * r2
    s12 = g1 * f2 + c1 * f1 * r2
    Q = (s00, s01 - w2, s02 + w1, s01 + w2, s11, s12 - w0, s02 - w1, s12 + w0, s22)
    if inverse:
        a, b = -0.5, so3.log_coeff_float(t2)
    else:
        _, a, b = so3.exp_coeffs_float(t2)
    bf0, bf1 = b * f0, b * f1
    p01, p02, p12 = bf0 * f1, bf0 * f2, bf1 * f2
    af0, af1, af2 = a * f0, a * f1, a * f2
    Dm = (
        1.0 + b * (f0 * f0 - t2), p01 - af2, p02 + af1,
        p01 + af2, 1.0 + b * (f1 * f1 - t2), p12 - af0,
        p02 - af1, p12 + af0, 1.0 + b * (f2 * f2 - t2),
    )  # fmt: skip
    if inverse:
        return Dm, tuple(-q for q in _matmul3_tuple(_matmul3_tuple(Dm, Q), Dm))
    return Dm, Q


def inverse_adjoint_float(M: np.ndarray) -> np.ndarray:
    """:func:`inverse_adjoint` of one homogeneous matrix (4, 4), in scalar float code:
    ``[[R^T, -R^T [t]x], [0, R^T]]`` (6, 6)."""
    (r0, r1, r2, tx), (r3, r4, r5, ty), (r6, r7, r8, tz), _ = M.tolist()
    Rt = (r0, r3, r6, r1, r4, r7, r2, r5, r8)
    u0, u1, u2, u3, u4, u5, u6, u7, u8 = _matmul3_tuple(Rt, _hat_tuple((tx, ty, tz)))
    return np.array(
        [
            r0, r3, r6, -u0, -u1, -u2, r1, r4, r7, -u3, -u4, -u5, r2, r5, r8, -u6, -u7, -u8,
            0.0, 0.0, 0.0, r0, r3, r6, 0.0, 0.0, 0.0, r1, r4, r7, 0.0, 0.0, 0.0, r2, r5, r8,
        ]
    ).reshape(6, 6)  # fmt: skip


def relative_adjoint_float(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """``Ad(T_a^-1 T_b)`` (6, 6) of two homogeneous matrices (4, 4), in scalar float code:
    ``[[R, [t]x R], [0, R]]`` for ``R = R_a^T R_b``, ``t = R_a^T (t_b - t_a)``."""
    (a0, a1, a2, ax), (a3, a4, a5, ay), (a6, a7, a8, az), _ = Ta.tolist()
    (b0, b1, b2, bx), (b3, b4, b5, by), (b6, b7, b8, bz), _ = Tb.tolist()
    R = _matmul3_tuple((a0, a3, a6, a1, a4, a7, a2, a5, a8), (b0, b1, b2, b3, b4, b5, b6, b7, b8))
    dx, dy, dz = bx - ax, by - ay, bz - az
    t = (a0 * dx + a3 * dy + a6 * dz, a1 * dx + a4 * dy + a7 * dz, a2 * dx + a5 * dy + a8 * dz)
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
    u0, u1, u2, u3, u4, u5, u6, u7, u8 = _matmul3_tuple(_hat_tuple(t), R)
    return np.array(
        [
            r0, r1, r2, u0, u1, u2, r3, r4, r5, u3, u4, u5, r6, r7, r8, u6, u7, u8,
            0.0, 0.0, 0.0, r0, r1, r2, 0.0, 0.0, 0.0, r3, r4, r5, 0.0, 0.0, 0.0, r6, r7, r8,
        ]
    ).reshape(6, 6)  # fmt: skip


def _between_parts(Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray):
    """``(R, t, rho, phi, Dm, Q)`` of one between factor in scalar float code: ``T_ab = (R,
    t)`` (flat tuples), ``r = (rho, phi) = Log(Z^-1 T_ab)`` and the blocks of ``Jr^-1(r) =
    [[Dm, Q], [0, Dm]]`` (flat row-major 3x3 tuples)."""
    (a0, a1, a2, ax), (a3, a4, a5, ay), (a6, a7, a8, az), _ = Ta.tolist()
    (b0, b1, b2, bx), (b3, b4, b5, by), (b6, b7, b8, bz), _ = Tb.tolist()
    (z0, z1, z2, zx), (z3, z4, z5, zy), (z6, z7, z8, zz), _ = Z.tolist()
    # T_ab = T_a^-1 T_b: R = Ra^T Rb, t = Ra^T (tb - ta)
    R = _matmul3_tuple((a0, a3, a6, a1, a4, a7, a2, a5, a8), (b0, b1, b2, b3, b4, b5, b6, b7, b8))
    dx, dy, dz = bx - ax, by - ay, bz - az
    t = (a0 * dx + a3 * dy + a6 * dz, a1 * dx + a4 * dy + a7 * dz, a2 * dx + a5 * dy + a8 * dz)
    # E = Z^-1 T_ab: Rz^T R, Rz^T (t - tz)
    E = _matmul3_tuple((z0, z3, z6, z1, z4, z7, z2, z5, z8), R)
    ex, ey, ez = t[0] - zx, t[1] - zy, t[2] - zz
    te = (z0 * ex + z3 * ey + z6 * ez, z1 * ex + z4 * ey + z7 * ez, z2 * ex + z5 * ey + z8 * ez)
    phi = so3.log_float(E)
    Dl = so3.log_coeff_float(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    pt = _cross3(phi, te)
    ppt = _cross3(phi, pt)
    rho = (
        te[0] - 0.5 * pt[0] + Dl * ppt[0],
        te[1] - 0.5 * pt[1] + Dl * ppt[1],
        te[2] - 0.5 * pt[2] + Dl * ppt[2],
    )
    Dm, Q = _jacobian_blocks((*rho, *phi), True)
    return R, t, rho, phi, Dm, Q


def _jr_array(Dm: tuple, Q: tuple) -> np.ndarray:
    """``[[Dm, Q], [0, Dm]]`` (6, 6) of two flat row-major 3x3 tuples."""
    d0, d1, d2, d3, d4, d5, d6, d7, d8 = Dm
    q0, q1, q2, q3, q4, q5, q6, q7, q8 = Q
    return np.array(
        [
            d0, d1, d2, q0, q1, q2, d3, d4, d5, q3, q4, q5, d6, d7, d8, q6, q7, q8,
            0.0, 0.0, 0.0, d0, d1, d2, 0.0, 0.0, 0.0, d3, d4, d5, 0.0, 0.0, 0.0, d6, d7, d8,
        ]
    ).reshape(6, 6)  # fmt: skip


def between_terms_float(
    Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, Ja, Jb)`` of one between factor, homogeneous (4, 4) inputs, in scalar float
    arithmetic: ``r = Log(Z^-1 T_a^-1 T_b)`` (6,), ``Jb = Jr^-1(r)`` and ``Ja = -Jr^-1(r)
    Ad(T_ab^-1)`` (6, 6), right perturbations (the per-relation hot path of the store's
    gate). With ``Jr^-1 = [[D, Q], [0, D]]``: ``Ja = -[[D R^T, Q R^T - D R^T [t]x],
    [0, D R^T]]`` for ``T_ab = (R, t)``."""
    R, t, rho, phi, Dm, Q = _between_parts(Ta, Tb, Z)
    Rt = (R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8])
    DR = _matmul3_tuple(Dm, Rt)
    QR = _matmul3_tuple(Q, Rt)
    DRt = _matmul3_tuple(DR, _hat_tuple(t))
    u = [DRt[k] - QR[k] for k in range(9)]  # -(Q R^T - D R^T [t]x)
    v = [-x for x in DR]
    Ja = np.array(
        [
            v[0], v[1], v[2], u[0], u[1], u[2], v[3], v[4], v[5], u[3], u[4], u[5],
            v[6], v[7], v[8], u[6], u[7], u[8],
            0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, v[3], v[4], v[5],
            0.0, 0.0, 0.0, v[6], v[7], v[8],
        ]
    ).reshape(6, 6)  # fmt: skip
    return np.array([*rho, *phi]), Ja, _jr_array(Dm, Q)


def between_adjoint_float(
    Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, Jb, A)`` of one between factor in scalar float code: ``r`` and ``Jb =
    Jr^-1(r)`` as :func:`between_terms_float`, and ``A = Ad(T_ab^-1) = [[R^T, -R^T [t]x],
    [0, R^T]]`` (6, 6), so that its ``Ja = -Jb A`` (the innovation's covariance is then ``Jb
    Cov(delta_b - A delta_a) Jb^T``, without forming Ja)."""
    R, t, rho, phi, Dm, Q = _between_parts(Ta, Tb, Z)
    r0, r3, r6, r1, r4, r7, r2, r5, r8 = R  # R^T = (r0, r1, ..., r8) row-major
    u0, u1, u2, u3, u4, u5, u6, u7, u8 = _matmul3_tuple(
        (r0, r1, r2, r3, r4, r5, r6, r7, r8), _hat_tuple(t)
    )
    A = np.array(
        [
            r0, r1, r2, -u0, -u1, -u2, r3, r4, r5, -u3, -u4, -u5, r6, r7, r8, -u6, -u7, -u8,
            0.0, 0.0, 0.0, r0, r1, r2, 0.0, 0.0, 0.0, r3, r4, r5, 0.0, 0.0, 0.0, r6, r7, r8,
        ]
    ).reshape(6, 6)  # fmt: skip
    return np.array([*rho, *phi]), _jr_array(Dm, Q), A


def to_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(R, t)`` -> homogeneous (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    out = np.zeros((*R.shape[:-2], 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def from_matrix(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous (..., 4, 4) -> ``(R, t)`` copies (no validation; see SE3.from_matrix)."""
    M = np.asarray(M, dtype=np.float64)
    return M[..., :3, :3].copy(), M[..., :3, 3].copy()


def transform_points(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply poses to points (..., 3): ``R p + t`` (broadcasting)."""
    return np.einsum("...ij,...j->...i", R, np.asarray(pts, dtype=np.float64)) + t


# --------------------------------------------------------------------------------------
# single pose
# --------------------------------------------------------------------------------------


def _check_translation(name: str, t: Any) -> np.ndarray:
    return check_finite(name, check_shape(name, t, (3,))).copy()


class _RotationTranslation(RigidTransform):
    """The unchecked constructor, the accessors and log / adjoints shared by :class:`SE3` and
    :class:`SE3Batch`, which hold a rotation ``_R`` ((3, 3) or (N, 3, 3)) and a translation
    ``_t`` ((3,) or (N, 3)); shapes below are given for one pose, a batch adds the leading N."""

    __slots__ = ("_R", "_t")
    _R: np.ndarray
    _t: np.ndarray

    @classmethod
    def unchecked(cls, R: np.ndarray, t: np.ndarray) -> Self:
        """Unchecked constructor for internal results; takes ownership of the arrays."""
        obj = object.__new__(cls)
        obj._R = R
        obj._t = t
        return obj

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation(s) (a read-only view)."""
        v = self._R.view()
        v.flags.writeable = False
        return v

    @property
    def translation(self) -> np.ndarray:
        """(3,) translation(s) (a read-only view)."""
        v = self._t.view()
        v.flags.writeable = False
        return v

    def quaternion(self) -> np.ndarray:
        """(4,) unit quaternion(s) (x, y, z, w) with ``w >= 0``."""
        return so3.to_quaternion(self._R)

    def rpy(self) -> np.ndarray:
        """(3,) fixed-axis (roll, pitch, yaw), ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
        return so3.to_rpy(self._R)

    def log(self) -> np.ndarray:
        """(6,) tangent(s) ``(x, y, z, rx, ry, rz)`` with ``Exp(log(T)) = T``."""
        return log(self._R, self._t)

    def adjoint(self) -> np.ndarray:
        """(6, 6) adjoint(s) ``[[R, [t]x R], [0, R]]`` in tangent order (rho, phi)."""
        return adjoint(self._R, self._t)

    def inverse_adjoint(self) -> np.ndarray:
        """(6, 6) ``Ad(T^-1)``: the Jacobian ``d(X T)/dX`` of a composition."""
        return inverse_adjoint(self._R, self._t)


class SE3(_RotationTranslation):
    """A rigid transform in space: rotation ``R`` (3x3) and translation ``t`` (3,).

    ``SE3(rotation=None, translation=None)`` validates (orthonormal rotation within 1e-6,
    det +1, finite translation); missing parts are identity / zero. Results of operations
    use :meth:`unchecked` (no validation). Right perturbation ``T Exp(xi)``, tangent
    ``(x, y, z, rx, ry, rz)``. Quaternions are (x, y, z, w) as in ROS.
    """

    __slots__ = ()
    dof = DOF
    group = "SE3"

    def __init__(self, rotation: Any = None, translation: Any = None) -> None:
        if rotation is None:
            R = np.eye(3)
        else:
            R = check_rotation("rotation", check_shape("rotation", rotation, (3, 3))).copy()
        t = np.zeros(3) if translation is None else _check_translation("translation", translation)
        self._R = R
        self._t = t

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def identity(cls) -> SE3:
        return cls.unchecked(np.eye(3), np.zeros(3))

    @classmethod
    def from_rotation_translation(cls, R: Any, t: Any) -> SE3:
        """From a 3x3 rotation (validated) and a translation (3,)."""
        return cls(R, t)

    @classmethod
    def from_matrix(cls, M: Any) -> SE3:
        """From a 4x4 homogeneous matrix (rotation block validated, last row (0, 0, 0, 1))."""
        M = check_finite("M", check_shape("M", M, (4, 4)))
        if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
            raise ValueError(f"M: last row must be (0, 0, 0, 1), got {M[3].tolist()}")
        R = check_rotation("M[:3, :3]", M[:3, :3]).copy()
        return cls.unchecked(R, M[:3, 3].copy())

    @classmethod
    def from_xyz_rpy(
        cls, x: float, y: float, z: float, roll: float, pitch: float, yaw: float
    ) -> SE3:
        """From a position and fixed-axis angles (ROS): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
        v = check_finite("xyz_rpy", [x, y, z, roll, pitch, yaw])
        return cls.unchecked(so3.from_rpy(v[3], v[4], v[5]), v[:3].copy())

    @classmethod
    def from_quaternion(cls, translation: Any, quaternion: Any) -> SE3:
        """From a translation (3,) and a unit quaternion (x, y, z, w) (ROS order).

        The quaternion must satisfy ``| |q| - 1 | <= 1e-3``; it is then renormalized
        (to build an exactly orthonormal matrix), never accepted if further off.
        """
        t = _check_translation("translation", translation)
        q = check_quaternion("quaternion", check_shape("quaternion", quaternion, (4,)))
        q = q / np.sqrt(q @ q)
        return cls.unchecked(so3.from_quaternion(q), t)

    @classmethod
    def exp(cls, xi: Any) -> SE3:
        """``Exp(xi)`` of a tangent (6,) ``(x, y, z, rx, ry, rz)`` (validated)."""
        xi = check_finite("xi", check_shape("xi", xi, (6,)))
        R, t = exp(xi)
        return cls.unchecked(R, t)

    # -- properties: rotation, translation, quaternion(), rpy() from _RotationTranslation
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self._R
        M[:3, 3] = self._t
        return M

    # -- group operations ---------------------------------------------------------------
    def compose(self, other: SE3) -> SE3:
        """``self other`` (also ``self @ other``)."""
        if not isinstance(other, SE3):
            self._check_operand(other, "compose", SE3)
        R = self._R
        return SE3.unchecked(R @ other._R, R @ other._t + self._t)

    def __matmul__(self, other: Any) -> Any:
        """``SE3 @ SE3`` -> SE3; ``SE3 @ SE3Batch`` -> SE3Batch; ``SE3 @ points`` for (..., 3)."""
        if isinstance(other, SE3):
            return self.compose(other)
        if isinstance(other, SE3Batch):
            R, t = compose(self._R, self._t, other._R, other._t)
            return SE3Batch.unchecked(R, t)
        if isinstance(other, np.ndarray | list | tuple):
            pts = check_finite("point", other)
            if pts.ndim == 0 or pts.shape[-1] != 3:
                raise ValueError(f"point: expected shape (..., 3), got {pts.shape}")
            return transform_points(self._R, self._t, pts)
        return NotImplemented

    def inverse(self) -> SE3:
        Rt = self._R.T.copy()
        return SE3.unchecked(Rt, -(Rt @ self._t))

    def between(self, other: SE3) -> SE3:
        """``self^-1 other``."""
        if not isinstance(other, SE3):
            self._check_operand(other, "between", SE3)
        Rt = self._R.T
        return SE3.unchecked(Rt @ other._R, Rt @ (other._t - self._t))

    # log(), adjoint(), inverse_adjoint(): from _RotationTranslation
    def is_close(self, other: SE3, atol: float = 1e-9) -> bool:
        """Whether rotations and translations agree element-wise within ``atol``."""
        return bool(
            np.abs(self._R - other._R).max() <= atol and np.abs(self._t - other._t).max() <= atol
        )

    def __repr__(self) -> str:
        t = self._t
        r = self.rpy()
        return (
            f"SE3(xyz=({t[0]:.6g}, {t[1]:.6g}, {t[2]:.6g}), "
            f"rpy=({r[0]:.6g}, {r[1]:.6g}, {r[2]:.6g}))"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SE3):
            return NotImplemented
        return bool(np.array_equal(self._R, other._R) and np.array_equal(self._t, other._t))

    def __hash__(self) -> int:
        return hash((*self._R.ravel().tolist(), *self._t.tolist()))

    def __reduce__(self) -> tuple:
        return (SE3.unchecked, (self._R.copy(), self._t.copy()))


# --------------------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------------------


class SE3Batch(_RotationTranslation):
    """N poses held as rotations (N, 3, 3) and translations (N, 3); operations vectorized.

    Same conventions as :class:`SE3`. ``batch[i]`` gives an :class:`SE3`, slices and masks
    an :class:`SE3Batch`. An :class:`SE3` broadcasts against a batch in composition.
    """

    __slots__ = ()
    dof = DOF
    group = "SE3"

    def __init__(self, rotation: Any, translation: Any) -> None:
        R = check_rotation("rotation", check_shape("rotation", rotation, (None, 3, 3))).copy()
        t = check_finite("translation", check_shape("translation", translation, (None, 3))).copy()
        if R.shape[0] != t.shape[0]:
            raise ValueError(f"translation: length {t.shape[0]} != rotation length {R.shape[0]}")
        self._R = R
        self._t = t

    @classmethod
    def identity(cls, n: int) -> SE3Batch:
        n = int(n)
        return cls.unchecked(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3)))

    @classmethod
    def exp(cls, xi: Any) -> SE3Batch:
        """``Exp`` of (N, 6) tangents (validated)."""
        xi = check_finite("xi", check_shape("xi", xi, (None, 6)))
        R, t = exp(xi)
        return cls.unchecked(R, t)

    @classmethod
    def from_matrix(cls, M: Any) -> SE3Batch:
        """From (N, 4, 4) homogeneous matrices (validated)."""
        M = check_finite("M", check_shape("M", M, (None, 4, 4)))
        if M.shape[0] and np.abs(M[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
            raise ValueError("M: last rows must be (0, 0, 0, 1)")
        R = check_rotation("M[:, :3, :3]", M[:, :3, :3]).copy()
        return cls.unchecked(R, M[:, :3, 3].copy())

    @classmethod
    def from_quaternion(cls, translation: Any, quaternion: Any) -> SE3Batch:
        """From translations (N, 3) and unit quaternions (N, 4) (x, y, z, w), validated."""
        t = check_finite("translation", check_shape("translation", translation, (None, 3))).copy()
        q = check_quaternion("quaternion", check_shape("quaternion", quaternion, (None, 4)))
        if q.shape[0] != t.shape[0]:
            raise ValueError(f"quaternion: length {q.shape[0]} != translation length {t.shape[0]}")
        q = q / np.sqrt(np.einsum("ni,ni->n", q, q))[:, None]
        return cls.unchecked(so3.from_quaternion(q), t)

    @classmethod
    def from_xyz_rpy(cls, xyz_rpy: Any) -> SE3Batch:
        """From an (N, 6) array of rows (x, y, z, roll, pitch, yaw) (fixed axes, ROS)."""
        v = check_finite("xyz_rpy", check_shape("xyz_rpy", xyz_rpy, (None, 6)))
        return cls.unchecked(so3.from_rpy(v[:, 3], v[:, 4], v[:, 5]), v[:, :3].copy())

    @classmethod
    def from_list(cls, poses: Iterable[SE3]) -> SE3Batch:
        Rs, ts = [], []
        for i, p in enumerate(poses):
            if not isinstance(p, SE3):
                raise ValueError(f"poses[{i}]: expected SE3, got {type(p).__name__}")
            Rs.append(p._R)
            ts.append(p._t)
        if not Rs:
            return cls.unchecked(np.empty((0, 3, 3)), np.empty((0, 3)))
        return cls.unchecked(np.stack(Rs), np.stack(ts))

    @classmethod
    def stack(cls, items: Sequence[SE3 | SE3Batch]) -> SE3Batch:
        """Concatenate singles and batches in order."""
        Rs, ts = [], []
        for i, it in enumerate(items):
            if isinstance(it, SE3Batch):
                Rs.append(it._R)
                ts.append(it._t)
            elif isinstance(it, SE3):
                Rs.append(it._R[None])
                ts.append(it._t[None])
            else:
                raise ValueError(f"items[{i}]: expected SE3 or SE3Batch, got {type(it).__name__}")
        if not Rs:
            return cls.unchecked(np.empty((0, 3, 3)), np.empty((0, 3)))
        return cls.unchecked(np.concatenate(Rs), np.concatenate(ts))

    # -- access -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._t.shape[0]

    @overload
    def __getitem__(self, idx: int | np.integer) -> SE3: ...
    @overload
    def __getitem__(self, idx: slice | np.ndarray | list[int]) -> SE3Batch: ...
    def __getitem__(self, idx: Any) -> SE3 | SE3Batch:
        if isinstance(idx, int | np.integer):
            return SE3.unchecked(self._R[idx].copy(), self._t[idx].copy())
        return SE3Batch.unchecked(self._R[idx].reshape(-1, 3, 3), self._t[idx].reshape(-1, 3))

    def __iter__(self):
        for i in range(len(self)):
            yield SE3.unchecked(self._R[i].copy(), self._t[i].copy())

    # rotation, translation, quaternion(), rpy(): from _RotationTranslation
    def matrix(self) -> np.ndarray:
        """(N, 4, 4) homogeneous matrices."""
        return to_matrix(self._R, self._t)

    # -- operations ---------------------------------------------------------------------
    def compose(self, other: SE3 | SE3Batch) -> SE3Batch:
        """Element-wise ``self[i] other[i]`` (an SE3 ``other`` broadcasts)."""
        self._check_operand(other, "compose", SE3, SE3Batch)
        if isinstance(other, SE3Batch) and len(other) != len(self):
            raise ValueError(f"other: batch length {len(other)} != {len(self)}")
        R, t = compose(self._R, self._t, other._R, other._t)
        return SE3Batch.unchecked(R, t)

    def __matmul__(self, other: Any) -> Any:
        if isinstance(other, SE3 | SE3Batch):
            return self.compose(other)
        return NotImplemented

    def __rmatmul__(self, other: Any) -> Any:
        if isinstance(other, SE3):
            R, t = compose(other._R, other._t, self._R, self._t)
            return SE3Batch.unchecked(R, t)
        return NotImplemented

    def inverse(self) -> SE3Batch:
        R, t = inverse(self._R, self._t)
        return SE3Batch.unchecked(np.ascontiguousarray(R), t)

    def between(self, other: SE3 | SE3Batch) -> SE3Batch:
        """Element-wise ``self[i]^-1 other[i]`` (an SE3 ``other`` broadcasts)."""
        self._check_operand(other, "between", SE3, SE3Batch)
        R, t = between(self._R, self._t, other._R, other._t)
        return SE3Batch.unchecked(R, t)

    # log(), adjoint(), inverse_adjoint(): from _RotationTranslation
    def is_close(self, other: SE3Batch, atol: float = 1e-9) -> bool:
        if len(other) != len(self):
            return False
        if len(self) == 0:
            return True
        return bool(
            np.abs(self._R - other._R).max() <= atol and np.abs(self._t - other._t).max() <= atol
        )

    def __repr__(self) -> str:
        return f"SE3Batch(n={len(self)})"
