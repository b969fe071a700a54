"""SE(2) and SE(3) as the numerical methods use them: on rotation-translation pairs
(:class:`PairGroup`, :data:`SE2_PAIRS`, :data:`SE3_PAIRS`) and, for SE(3) element-wise, as unit
quaternion + translation component arrays (:func:`quat_exp`, :func:`quat_compose`,
:func:`quat_log`; no (N, 3, 3) products), with :func:`product_log` for
``Log(Exp(left) Exp(x) Exp(y))`` on tangent batches.

Conventions as in the package (right perturbation, tangents translation first); quaternions
are (x, y, z, w) with ``w >= 0`` after ``quat_log``'s sign fix. Kernels: no validation, a
fixed number of numpy passes over the batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from orasis_uncertainty.geometry import se2, se3, so3

__all__ = [
    "SE2_PAIRS",
    "SE3_PAIRS",
    "PairGroup",
    "product_log",
    "quat_compose",
    "quat_exp",
    "quat_log",
    "quat_product",
]


# --------------------------------------------------------------------------------------
# both groups on (R, t) pairs: R (..., k, k), t (..., k)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairGroup:
    """SE(2) / SE(3) on rotation-translation pairs ``(R (..., k, k), t (..., k))``.

    ``rdim`` is the dimension of the rotation tangent (1 or 3), ``tdim`` of the
    translation (2 or 3); tangents are ``[rho (tdim), phi (rdim)]``, right perturbation.
    Built from :mod:`.so3`, :mod:`.se2` and :mod:`.se3`; no validation.
    """

    name: str
    dof: int
    tdim: int
    rdim: int
    generators: np.ndarray  # (dof, dof, dof): generators[i] = ad(e_i)

    def rexp(self, phi: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return so3.exp(phi)
        th = phi[..., 0]
        c, s = np.cos(th), np.sin(th)
        out = np.empty((*th.shape, 2, 2))
        out[..., 0, 0] = c
        out[..., 0, 1] = -s
        out[..., 1, 0] = s
        out[..., 1, 1] = c
        return out

    def rlog(self, R: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return so3.log(R)
        return np.arctan2(R[..., 1, 0], R[..., 0, 0])[..., None]

    def vmat(self, phi: np.ndarray) -> np.ndarray:
        """Translation part of the left Jacobian: ``Exp([rho, phi]).t = V(phi) rho``."""
        if self.rdim == 3:
            return so3.left_jacobian(phi)
        return _heading_block(se2.left_jacobian, phi)

    def vmat_inv(self, phi: np.ndarray) -> np.ndarray:
        """``V(phi)^-1``."""
        if self.rdim == 3:
            return so3.inverse_left_jacobian(phi)
        return _heading_block(se2.inverse_left_jacobian, phi)

    def exp(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.rdim == 3:
            return se3.exp(xi)
        rho, phi = xi[..., : self.tdim], xi[..., self.tdim :]
        return self.rexp(phi), np.einsum("...ij,...j->...i", self.vmat(phi), rho)

    def log(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return se3.log(R, t)
        phi = self.rlog(R)
        rho = np.einsum("...ij,...j->...i", self.vmat_inv(phi), t)
        return np.concatenate([rho, phi], axis=-1)

    @staticmethod
    def compose(
        R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``T1 T2`` on pairs: :func:`.se3.compose`, which holds for any dimension."""
        return se3.compose(R1, t1, R2, t2)

    @staticmethod
    def inverse(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T^-1`` on pairs: :func:`.se3.inverse`, which holds for any dimension."""
        return se3.inverse(R, t)


def _heading_block(jacobian: Any, phi: np.ndarray) -> np.ndarray:
    """The translation block (..., 2, 2) of an SE(2) Jacobian at tangents ``(0, 0, phi)``."""
    xi = np.zeros((*phi.shape[:-1], 3))
    xi[..., 2] = phi[..., 0]
    return jacobian(xi)[..., :2, :2]


SE2_PAIRS = PairGroup("SE2", 3, 2, 1, se2.ad(np.eye(3)))
SE3_PAIRS = PairGroup("SE3", 6, 3, 3, se3.ad(np.eye(6)))


def pairs_of(name: str) -> PairGroup:
    """The pair view of the group named ``name`` ("SE2" or "SE3")."""
    return SE2_PAIRS if name == "SE2" else SE3_PAIRS


# --------------------------------------------------------------------------------------
# element-wise kernels (unit quaternion + translation on SE(3); the raw (x, y, theta)
# functions of se2 on SE(2)); no (N, 3, 3) matrix products
# --------------------------------------------------------------------------------------


def _cross_tuple(a: tuple, b: tuple) -> tuple:
    ax, ay, az = a
    bx, by, bz = b
    return (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)


def quat_exp(xi: np.ndarray) -> tuple:
    """SE(3) ``Exp`` of tangents (N, 6) as (qx, qy, qz, qw, tx, ty, tz) component arrays."""
    rho = (xi[:, 0], xi[:, 1], xi[:, 2])
    phi = (xi[:, 3], xi[:, 4], xi[:, 5])
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    t = np.sqrt(t2)
    small = t < 1e-3
    ts = np.where(small, 1.0, t)
    sh = np.where(small, 0.5 * so3.series_a(0.25 * t2), np.sin(0.5 * ts) / ts)
    qw = np.cos(0.5 * t)
    B = np.where(small, so3.series_b(t2), (1.0 - np.cos(ts)) / (ts * ts))
    C = np.where(small, so3.series_c(t2), (ts - np.sin(ts)) / (ts * ts * ts))
    pr = _cross_tuple(phi, rho)
    ppr = _cross_tuple(phi, pr)
    tr = tuple(rho[i] + B * pr[i] + C * ppr[i] for i in range(3))
    return (sh * phi[0], sh * phi[1], sh * phi[2], qw, *tr)


def quat_product(a: tuple, b: tuple) -> tuple:
    """Hamilton product ``a b`` of quaternions given as (x, y, z, w) components (arrays or
    floats, broadcasting): the rotation ``R(a) R(b)``."""
    ax, ay, az, aw = a[:4]
    bx, by, bz, bw = b[:4]
    qx = aw * bx + ax * bw + ay * bz - az * by
    qy = aw * by - ax * bz + ay * bw + az * bx
    qz = aw * bz + ax * by - ay * bx + az * bw
    qw = aw * bw - ax * bx - ay * by - az * bz
    return qx, qy, qz, qw


def quat_compose(a: tuple, b: tuple) -> tuple:
    """Product of two SE(3) element arrays (quaternion, translation components)."""
    ax, ay, az, aw = a[:4]
    qx, qy, qz, qw = quat_product(a, b)
    v = (ax, ay, az)
    tb = b[4:]
    c1 = _cross_tuple(v, tb)
    c2 = _cross_tuple(v, c1)
    t = tuple(a[4 + i] + tb[i] + 2.0 * (aw * c1[i] + c2[i]) for i in range(3))
    return (qx, qy, qz, qw, *t)


def quat_log(p: tuple) -> np.ndarray:
    """SE(3) ``Log`` of element arrays -> tangents (N, 6), ``|phi| <= pi``."""
    qx, qy, qz, qw = p[:4]
    sgn = np.where(qw < 0.0, -1.0, 1.0)
    qx, qy, qz, qw = qx * sgn, qy * sgn, qz * sgn, qw * sgn
    n = np.sqrt(qx * qx + qy * qy + qz * qz)
    th = 2.0 * np.arctan2(n, qw)
    small = n < 1e-8
    ratio = np.where(small, 2.0 / np.where(small, qw, 1.0), th / np.where(small, 1.0, n))
    phi = (qx * ratio, qy * ratio, qz * ratio)
    t2 = th * th
    smallt = th < 1e-3
    ths = np.where(smallt, 1.0, th)
    half = 0.5 * ths
    D = np.where(
        smallt,
        so3.series_d(t2),
        1.0 / (ths * ths) - np.cos(half) / (2.0 * ths * np.sin(half)),
    )
    t = p[4:]
    pt = _cross_tuple(phi, t)
    ppt = _cross_tuple(phi, pt)
    out = np.empty((qx.shape[0], 6))
    for i in range(3):
        out[:, i] = t[i] - 0.5 * pt[i] + D * ppt[i]
        out[:, 3 + i] = phi[i]
    return out


def product_log(g: PairGroup, x: np.ndarray, y: np.ndarray | None, left: np.ndarray | None):
    """``Log(Exp(left) Exp(x) Exp(y))`` for tangent batches ``x``, ``y`` (N, dof) and a
    single tangent ``left`` (or None), with the element-wise kernels."""
    if g.dof == 3:
        p = se2.exp(x)
        if y is not None:
            p = se2.compose(p, se2.exp(y))
        if left is not None:
            p = se2.compose(se2.exp(left), p)
        return se2.log(p)
    p = quat_exp(x)
    if y is not None:
        p = quat_compose(p, quat_exp(y))
    if left is not None:
        lq = quat_exp(left[None, :])
        p = quat_compose(lq, p)
    return quat_log(p)
