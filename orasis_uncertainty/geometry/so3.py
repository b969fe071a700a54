"""Vectorized SO(3) helpers on stacked numpy arrays.

Every function accepts any leading batch shape: a rotation vector is ``(..., 3)``, a matrix
``(..., 3, 3)``, a quaternion ``(..., 4)`` in the order (x, y, z, w) (the ROS order).
No Python loop over the batch. These raw functions do not validate their input (they
are the hot path); the public classes in :mod:`orasis_uncertainty.geometry.se3` do, through
:mod:`orasis_uncertainty.geometry.validation`.

Conventions (Sola, Deray, Atchuthan 2018, "A micro Lie theory for state estimation in
robotics", arXiv:1812.01537, Sec. 4 and App. B):

- ``exp(phi) = I + sin(t)/t [phi]x + (1 - cos t)/t^2 [phi]x^2``, ``t = |phi|``;
  ``log`` returns the rotation vector with ``|phi| <= pi``.
- Right Jacobian: ``exp(phi + d) ~= exp(phi) exp(Jr(phi) d)``;
  left Jacobian: ``exp(phi + d) ~= exp(Jl(phi) d) exp(phi)``; ``Jl(phi) = Jr(-phi)``.
- Roll-pitch-yaw are fixed-axis angles (ROS, REP 103): ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

Small angles use Taylor series (no 0/0); ``log`` near pi takes the axis from the
symmetric part of R, so it stays accurate where ``sin(t)`` vanishes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "exp",
    "from_quaternion",
    "from_rpy",
    "hat",
    "inverse_left_jacobian",
    "inverse_right_jacobian",
    "left_jacobian",
    "log",
    "right_jacobian",
    "rotx",
    "roty",
    "rotz",
    "to_quaternion",
    "to_rpy",
    "vee",
]

# Below this angle the Taylor series replace the closed forms that cancel (t - sin t, ...).
_SERIES_T = 0.1


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix ``[w]x`` of ``w`` (..., 3) -> (..., 3, 3), with ``[w]x v = w x v``."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros((*w.shape[:-1], 3, 3))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3). Uses the antisymmetric part."""
    W = np.asarray(W, dtype=np.float64)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def _angle(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (t^2, t) of rotation vectors (..., 3)."""
    t2 = np.einsum("...i,...i->...", w, w)
    return t2, np.sqrt(t2)


def series_a(t2: Any) -> Any:
    """sin t / t by its Taylor series in t^2 (floats or arrays)."""
    return 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)))


def series_b(t2: Any) -> Any:
    """(1 - cos t) / t^2 by its Taylor series."""
    return 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0)))


def series_c(t2: Any) -> Any:
    """(t - sin t) / t^3 by its Taylor series."""
    return 1.0 / 6.0 - t2 / 120.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0)))


def series_d(t2: Any) -> Any:
    """1/t^2 - (1 + cos t) / (2 t sin t) by its Taylor series."""
    return 1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 / 1209600.0))


def exp_coeffs_float(t2: float) -> tuple[float, float, float]:
    """Python-float version of :func:`exp_coeffs` from t^2 (scalar hot paths)."""
    t = math.sqrt(t2)
    if t < _SERIES_T:
        return series_a(t2), series_b(t2), series_c(t2)
    s = math.sin(t)
    h = math.sin(0.5 * t)
    return s / t, 2.0 * h * h / t2, (t - s) / (t2 * t)


def log_coeff_float(t2: float) -> float:
    """Python-float version of :func:`log_coeff` from t^2."""
    t = math.sqrt(t2)
    if t < _SERIES_T:
        return series_d(t2)
    h = 0.5 * t  # (1 + cos t) / sin t = cot(t/2), accurate up to t = pi
    return 1.0 / t2 - math.cos(h) / (2.0 * t * math.sin(h))


def exp_coeffs(t2: Any, t: Any) -> tuple[Any, Any, Any]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, all series-safe.

    0-d inputs take a scalar path (math module) and return numpy float64 scalars.
    """
    if np.ndim(t) == 0:
        A, B, C = exp_coeffs_float(float(t2))
        return np.float64(A), np.float64(B), np.float64(C)
    small = t < _SERIES_T
    ts = np.where(small, 1.0, t)  # avoid 0/0 in the unused branch
    s = np.sin(ts)
    half = np.sin(0.5 * ts)
    A = np.where(small, series_a(t2), s / ts)
    B = np.where(small, series_b(t2), 2.0 * half * half / (ts * ts))
    C = np.where(small, series_c(t2), (ts - s) / (ts * ts * ts))
    return A, B, C


def exp_rows(wx: float, wy: float, wz: float) -> list[list[float]]:
    """Rodrigues' formula in scalar code: rows of exp(w) for one rotation vector."""
    xx, yy, zz = wx * wx, wy * wy, wz * wz
    A, B, _ = exp_coeffs_float(xx + yy + zz)
    bxy, bxz, byz = B * wx * wy, B * wx * wz, B * wy * wz
    ax, ay, az = A * wx, A * wy, A * wz
    return [
        [1.0 - B * (yy + zz), bxy - az, bxz + ay],
        [bxy + az, 1.0 - B * (xx + zz), byz - ax],
        [bxz - ay, byz + ax, 1.0 - B * (xx + yy)],
    ]


def exp(w: np.ndarray) -> np.ndarray:
    """Exponential map (Rodrigues): rotation vectors (..., 3) -> rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 1:
        return np.array(exp_rows(*w.tolist()))
    t2, t = _angle(w)
    A, B, _ = exp_coeffs(t2, t)
    K = hat(w)
    KK = K @ K
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * KK


def log(R: np.ndarray) -> np.ndarray:
    """Logarithm: rotation matrices (..., 3, 3) -> rotation vectors (..., 3), ``|w| <= pi``.

    The angle is ``atan2(|a|, (tr R - 1)/2)`` with ``a = vee(R - R^T)/2 = sin(t) n``, which is
    accurate over the whole range. Away from pi, ``w = a t / sin t`` (series for small t).
    Near pi (cos t < -0.9), the axis comes from the symmetric part
    ``(R + R^T)/2 - cos(t) I = (1 - cos t) n n^T`` (its largest column), its sign from ``a``.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        return log_one(R)
    a = vee(R)
    s = np.sqrt(np.einsum("...i,...i->...", a, a))
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    t = np.arctan2(s, c)
    # regular branch: w = a * t / sin t
    small = s < 1e-6
    ratio = np.where(small, 1.0 + s * s / 6.0, t / np.where(small, 1.0, s))
    w = a * ratio[..., None]
    near_pi = c < -0.9
    if np.any(near_pi):
        # only the near-pi elements (no 0/0 on the others, e.g. the identity)
        Rn, cn, an, tn = R[near_pi], c[near_pi], a[near_pi], t[near_pi]
        S = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        d = np.stack([S[:, 0, 0], S[:, 1, 1], S[:, 2, 2]], axis=-1)
        k = np.argmax(d, axis=-1)
        col = np.take_along_axis(S, k[:, None, None], axis=-1)[..., 0]  # (K, 3)
        n = col / np.sqrt(np.einsum("ki,ki->k", col, col))[:, None]
        sign = np.where(np.einsum("ki,ki->k", n, an) < 0.0, -1.0, 1.0)
        w[near_pi] = n * (sign * tn)[:, None]
    return w


def log_one(R: np.ndarray) -> np.ndarray:
    """Scalar-code version of :func:`log` for one (3, 3) matrix (same algorithm)."""
    return np.array(log_float(R.ravel().tolist()))


def log_float(R: tuple[float, ...] | list[float]) -> tuple[float, float, float]:
    """:func:`log_one` of a rotation given by its 9 entries (row-major), as Python floats."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    ax, ay, az = 0.5 * (r21 - r12), 0.5 * (r02 - r20), 0.5 * (r10 - r01)
    s = math.sqrt(ax * ax + ay * ay + az * az)
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    t = math.atan2(s, c)
    if c >= -0.9:
        ratio = 1.0 + s * s / 6.0 if s < 1e-6 else t / s
        return (ax * ratio, ay * ratio, az * ratio)
    # near pi: axis from the symmetric part (1 - cos t) n n^T
    d = (r00 - c, r11 - c, r22 - c)
    k = max(range(3), key=d.__getitem__)
    S = (
        (r00 - c, 0.5 * (r01 + r10), 0.5 * (r02 + r20)),
        (0.5 * (r01 + r10), r11 - c, 0.5 * (r12 + r21)),
        (0.5 * (r02 + r20), 0.5 * (r12 + r21), r22 - c),
    )
    nx, ny, nz = S[k]
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    f = (-t if nx * ax + ny * ay + nz * az < 0.0 else t) / norm
    return (nx * f, ny * f, nz * f)


def right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian ``Jr(w) = I - B [w]x + C [w]x^2`` (Sola 2018, App. B), (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    t2, t = _angle(w)
    _, B, C = exp_coeffs(t2, t)
    K = hat(w)
    return np.eye(3) - B[..., None, None] * K + C[..., None, None] * (K @ K)


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian ``Jl(w) = I + B [w]x + C [w]x^2 = Jr(-w)`` (Sola 2018, App. B)."""
    w = np.asarray(w, dtype=np.float64)
    t2, t = _angle(w)
    _, B, C = exp_coeffs(t2, t)
    K = hat(w)
    return np.eye(3) + B[..., None, None] * K + C[..., None, None] * (K @ K)


def log_coeff(t2: Any, t: Any) -> Any:
    """D = 1/t^2 - (1 + cos t) / (2 t sin t) = 1/t^2 - cot(t/2) / (2 t), series for small t
    (singular at t = 2 pi)."""
    if np.ndim(t) == 0:
        return np.float64(log_coeff_float(float(t2)))
    small = t < _SERIES_T
    ts = np.where(small, 1.0, t)
    h = 0.5 * ts  # (1 + cos t) / sin t = cot(t/2), accurate up to t = pi
    direct = 1.0 / (ts * ts) - np.cos(h) / (2.0 * ts * np.sin(h))
    return np.where(small, series_d(t2), direct)


def inverse_right_jacobian(w: np.ndarray) -> np.ndarray:
    """``Jr(w)^-1 = I + [w]x / 2 + D [w]x^2`` (Sola 2018, App. B), valid for ``|w| < 2 pi``."""
    w = np.asarray(w, dtype=np.float64)
    t2, t = _angle(w)
    D = log_coeff(t2, t)
    K = hat(w)
    return np.eye(3) + 0.5 * K + D[..., None, None] * (K @ K)


def inverse_left_jacobian(w: np.ndarray) -> np.ndarray:
    """``Jl(w)^-1 = I - [w]x / 2 + D [w]x^2`` (Sola 2018, App. B), valid for ``|w| < 2 pi``."""
    w = np.asarray(w, dtype=np.float64)
    t2, t = _angle(w)
    D = log_coeff(t2, t)
    K = hat(w)
    return np.eye(3) - 0.5 * K + D[..., None, None] * (K @ K)


def from_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order -> rotation matrices (..., 3, 3).

    Assumes ``|q| = 1`` (check it first with ``validation.check_quaternion``; it is not
    normalized here). ``q`` and ``-q`` give the same matrix.
    """
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1.0 - 2.0 * (yy + zz)
    out[..., 0, 1] = 2.0 * (xy - wz)
    out[..., 0, 2] = 2.0 * (xz + wy)
    out[..., 1, 0] = 2.0 * (xy + wz)
    out[..., 1, 1] = 1.0 - 2.0 * (xx + zz)
    out[..., 1, 2] = 2.0 * (yz - wx)
    out[..., 2, 0] = 2.0 * (xz - wy)
    out[..., 2, 1] = 2.0 * (yz + wx)
    out[..., 2, 2] = 1.0 - 2.0 * (xx + yy)
    return out


def _to_quaternion_single(R: np.ndarray) -> np.ndarray:
    """Scalar-code :func:`to_quaternion` for one matrix (same pivot rule)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    piv = (tr, r00, r11, r22)
    k = max(range(4), key=piv.__getitem__)
    if k == 0:
        q = (r21 - r12, r02 - r20, r10 - r01, 1.0 + tr)
    elif k == 1:
        q = (1.0 + 2.0 * r00 - tr, r01 + r10, r02 + r20, r21 - r12)
    elif k == 2:
        q = (r01 + r10, 1.0 + 2.0 * r11 - tr, r12 + r21, r02 - r20)
    else:
        q = (r02 + r20, r12 + r21, 1.0 + 2.0 * r22 - tr, r10 - r01)
    f = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0.0:
        f = -f
    return np.array([q[0] * f, q[1] * f, q[2] * f, q[3] * f])


def to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) (x, y, z, w) with ``w >= 0``.

    Shepperd's method: of the four equivalent formulas, each element uses the one whose
    pivot (4 w^2, 4 x^2, 4 y^2 or 4 z^2) is largest, so no division by a small number.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        return _to_quaternion_single(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    piv = np.stack([tr, r00, r11, r22], axis=-1)
    k = np.argmax(piv, axis=-1)
    d21 = R[..., 2, 1] - R[..., 1, 2]
    d02 = R[..., 0, 2] - R[..., 2, 0]
    d10 = R[..., 1, 0] - R[..., 0, 1]
    s01 = R[..., 0, 1] + R[..., 1, 0]
    s02 = R[..., 0, 2] + R[..., 2, 0]
    s12 = R[..., 1, 2] + R[..., 2, 1]
    # candidate unnormalized quaternions (x, y, z, w), each scaled by 4 * its pivot element
    cw = np.stack([d21, d02, d10, 1.0 + tr], axis=-1)
    cx = np.stack([1.0 + 2.0 * r00 - tr, s01, s02, d21], axis=-1)
    cy = np.stack([s01, 1.0 + 2.0 * r11 - tr, s12, d02], axis=-1)
    cz = np.stack([s02, s12, 1.0 + 2.0 * r22 - tr, d10], axis=-1)
    cand = np.stack([cw, cx, cy, cz], axis=-2)  # (..., 4, 4)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]
    return np.where(q[..., 3:4] < 0.0, -q, q)


def _axis_rotation(a: Any, axis: int) -> np.ndarray:
    """Rotation about coordinate axis ``axis`` (0, 1, 2) by angle(s) ``a`` -> (..., 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    i, j = (axis + 1) % 3, (axis + 2) % 3  # the rotated plane, in right-handed order
    out = np.zeros((*a.shape, 3, 3))
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., i, j], out[..., j, i], out[..., j, j] = c, -s, s, c
    return out


def rotx(a: np.ndarray) -> np.ndarray:
    """Rotation about x by angle(s) ``a`` (...,) -> (..., 3, 3)."""
    return _axis_rotation(a, 0)


def roty(a: np.ndarray) -> np.ndarray:
    """Rotation about y by angle(s) ``a`` (...,) -> (..., 3, 3)."""
    return _axis_rotation(a, 1)


def rotz(a: np.ndarray) -> np.ndarray:
    """Rotation about z by angle(s) ``a`` (...,) -> (..., 3, 3)."""
    return _axis_rotation(a, 2)


def from_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Fixed-axis roll, pitch, yaw (ROS) -> ``R = Rz(yaw) Ry(pitch) Rx(roll)``, (..., 3, 3).

    The three angle arrays broadcast against each other.
    """
    if np.ndim(roll) == 0 and np.ndim(pitch) == 0 and np.ndim(yaw) == 0:
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        return np.array(
            [
                [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr],
            ]
        )
    roll, pitch, yaw = np.broadcast_arrays(
        np.asarray(roll, dtype=np.float64),
        np.asarray(pitch, dtype=np.float64),
        np.asarray(yaw, dtype=np.float64),
    )
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    out = np.empty((*roll.shape, 3, 3))
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def to_rpy(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> (..., 3) fixed-axis (roll, pitch, yaw).

    ``pitch`` is in [-pi/2, pi/2], roll and yaw in (-pi, pi]. At gimbal lock
    (``|cos pitch| < 1e-9``) only roll -+ yaw is defined; roll is set to 0 there.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        (r00, r01, _), (r10, r11, _), (r20, r21, r22) = R.tolist()
        cp = math.hypot(r00, r10)
        pitch = math.atan2(-r20, cp)
        if cp < 1e-9:
            return np.array([0.0, pitch, math.atan2(-r01, r11)])
        return np.array([math.atan2(r21, r22), pitch, math.atan2(r10, r00)])
    cp = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(-R[..., 2, 0], cp)
    lock = cp < 1e-9
    yaw = np.where(
        lock, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0])
    )
    roll = np.where(lock, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return np.stack([roll, pitch, yaw], axis=-1)
