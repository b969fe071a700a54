"""Vectorized SE(2) / SE(3) arithmetic on homogeneous matrices, as the dense pose graph uses it.

Conventions (docs/conventions.md): poses are homogeneous matrices (3x3 in SE(2), 4x4 in SE(3)),
uncertainty a right perturbation ``T = mean . Exp(delta)`` with the tangent translation first.
The stacked methods take ``(..., n, n)`` arrays; the ``...1`` methods one element (the hot
path of the filter update, scalar code in 2D). The group arithmetic is geometry's kernels.
"""

from __future__ import annotations

import math

import numpy as np

from orasis_uncertainty.geometry import se2, se3, so3

__all__ = ["Group"]

_E_LAST_ROW = np.array([0.0, 0.0, 1.0])


class Group:
    """Vectorized SE(2) / SE(3) operations on homogeneous matrices (..., n, n)."""

    def __init__(self, dim: int) -> None:
        if dim not in (2, 3):
            raise ValueError(f"dim: must be 2 or 3, got {dim!r}")
        self.dim = dim
        self.dof = 3 if dim == 2 else 6
        self.rot_dof = 1 if dim == 2 else 3
        self.n = dim + 1
        if dim == 3:
            from orasis_uncertainty.geometry import se3

            self._se3 = se3

    # -- group --------------------------------------------------------------------------
    def inv(self, M: np.ndarray) -> np.ndarray:
        d = self.dim
        out = np.zeros_like(M)
        out[..., :d, :d], out[..., :d, d] = se3.inverse(M[..., :d, :d], M[..., :d, d])
        out[..., d, d] = 1.0
        return out

    def exp(self, xi: np.ndarray) -> np.ndarray:
        if self.dim == 2:
            return se2.to_matrix(se2.exp(xi))
        return self._se3.to_matrix(*self._se3.exp(xi))

    def log(self, M: np.ndarray) -> np.ndarray:
        if self.dim == 2:
            return se2.log(se2.from_matrix(M))
        return self._se3.log(M[..., :3, :3], M[..., :3, 3])

    def adjoint(self, M: np.ndarray) -> np.ndarray:
        if self.dim == 2:
            return se2.adjoint(se2.from_matrix(M))
        return self._se3.adjoint(M[..., :3, :3], M[..., :3, 3])

    def jr(self, xi: np.ndarray) -> np.ndarray:
        if self.dim == 2:
            return se2.right_jacobian(xi)
        return self._se3.right_jacobian(xi)

    def jr_inv(self, xi: np.ndarray) -> np.ndarray:
        if self.dim == 2:
            return se2.inverse_right_jacobian(xi)
        return self._se3.inverse_right_jacobian(xi)

    # -- single elements (hot path of the filter update; 2D in scalar code) -------------
    def inv1(self, M: np.ndarray) -> np.ndarray:
        """Inverse of one homogeneous matrix."""
        d = self.dim
        out = np.empty_like(M)
        Rt = M[:d, :d].T
        out[:d, :d] = Rt
        out[:d, d] = -(Rt @ M[:d, d])
        out[d, :d] = 0.0
        out[d, d] = 1.0
        return out

    def retract(self, T: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """T @ Exp(delta) for stacked poses (n, n_h, n_h) and tangents (n, dof).

        2D: Exp(delta) = [[c, -s, ex], [s, c, ey], [0, 0, 1]] with ex + i ey = V(w) (px + i
        py), V(w) = (e^{iw} - 1) / (iw) (= a + ib, a = sin w / w, b = (1 - cos w) / w;
        complex expm1 has no cancellation; V(0) = 1), then one stacked matmul."""
        if self.dim == 3:
            return T @ self.exp(delta)
        n = T.shape[0]
        delta = np.ascontiguousarray(delta, dtype=np.float64)
        rho = np.ndarray((n,), np.complex128, delta, 0, (delta.strides[0],))  # px + i py
        w = delta[:, 2]
        iw = w * 1j
        em1 = np.expm1(iw)  # (cos w - 1) + i sin w
        q = np.divide(em1, iw, out=np.ones(n, np.complex128), where=w != 0.0)
        q *= rho
        E = np.empty((n, 3, 3))
        E[:, 2] = _E_LAST_ROW
        c = em1.real + 1.0
        s = em1.imag
        E[:, 0, 0] = c
        E[:, 1, 1] = c
        E[:, 1, 0] = s
        np.negative(s, out=E[:, 0, 1])
        E[:, 0, 2] = q.real
        E[:, 1, 2] = q.imag
        return T @ E

    def retract_inplace(self, T: np.ndarray, delta: np.ndarray) -> None:
        """T <- T @ Exp(delta) in place (T a C-contiguous (n, n_h, n_h) stack).

        2D in complex arithmetic: row i of the rotation as r_i = R_i0 + i R_i1, so
        r_i <- r_i conj(e^{iw}) and t_i <- t_i + Re(r_i conj(q)) with q = V(w) (px + i py)
        (the same products as ``retract``, no temporary stack of matrices)."""
        if self.dim == 3:
            T[...] = T @ self.exp(delta)
            return
        n = T.shape[0]
        delta = np.ascontiguousarray(delta, dtype=np.float64)
        rho = delta[:, :2].view(np.complex128)[:, 0]  # px + i py
        w = delta[:, 2]
        iw = w * 1j
        em1 = np.expm1(iw)  # (cos w - 1) + i sin w
        q = np.divide(em1, iw, out=np.ones(n, np.complex128), where=w != 0.0)
        q *= rho
        np.conjugate(q, out=q)
        em1 += 1.0
        np.conjugate(em1, out=em1)  # e^{-iw}
        rows = T[:, :2, :2].view(np.complex128)[..., 0]  # (n, 2): R_i0 + i R_i1
        T[:, :2, 2] += (rows * q[:, None]).real
        rows *= em1[:, None]

    def exp1(self, xi: np.ndarray) -> np.ndarray:
        """Exp of one tangent vector as a homogeneous matrix."""
        if self.dim == 3:
            R, t = self._se3.exp(xi)
            return self._se3.to_matrix(R, t)
        px, py, w = xi.tolist()
        a, b, _, _ = se2.jacobian_coeffs_float(w)
        c, s = math.cos(w), math.sin(w)
        return np.array([c, -s, a * px - b * py, s, c, b * px + a * py, 0.0, 0.0, 1.0]).reshape(
            3, 3
        )

    def exp_jr1(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Exp(xi) as a matrix, Jr(xi)) of one tangent vector."""
        if self.dim == 3:
            R, t = self._se3.exp(xi)
            return self._se3.to_matrix(R, t), se3.right_jacobian_float(xi)
        px, py, w = xi.tolist()
        a, b, c2, d = se2.jacobian_coeffs_float(w)
        c, s = math.cos(w), math.sin(w)
        E = np.array([c, -s, a * px - b * py, s, c, b * px + a * py, 0.0, 0.0, 1.0])
        J = np.array([a, b, d * px - c2 * py, -b, a, c2 * px + d * py, 0.0, 0.0, 1.0])
        return E.reshape(3, 3), J.reshape(3, 3)

    def log1(self, M: np.ndarray) -> np.ndarray:
        if self.dim == 3:
            return self._se3.log(M[:3, :3], M[:3, 3])
        w = math.atan2(M[1, 0], M[0, 0])
        return se2.log(np.array([M[0, 2], M[1, 2], w]))

    def adjoint1(self, M: np.ndarray) -> np.ndarray:
        if self.dim == 3:
            return self._se3.adjoint(M[:3, :3], M[:3, 3])
        c, s, x, y = M[0, 0], M[1, 0], M[0, 2], M[1, 2]
        return np.array([c, -s, y, s, c, -x, 0.0, 0.0, 1.0]).reshape(3, 3)

    def jr1(self, xi: np.ndarray) -> np.ndarray:
        if self.dim == 3:
            return se3.right_jacobian_float(xi)
        px, py, w = xi.tolist()
        a, b, c, d = se2.jacobian_coeffs_float(w)
        return np.array([a, b, d * px - c * py, -b, a, c * px + d * py, 0.0, 0.0, 1.0]).reshape(
            3, 3
        )

    def jr_inv1(self, xi: np.ndarray) -> np.ndarray:
        if self.dim == 3:
            return se3.right_jacobian_float(xi, inverse=True)
        px, py, w = xi.tolist()
        a, b, c, d = se2.jacobian_coeffs_float(w)
        m0, m1 = d * px - c * py, c * px + d * py
        den = a * a + b * b
        ia, ib = a / den, -b / den
        return np.array(
            [ia, ib, -(ia * m0 + ib * m1), -ib, ia, -(-ib * m0 + ia * m1), 0.0, 0.0, 1.0]
        ).reshape(3, 3)

    def relative_adjoint1(self, Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
        """``Ad(T_a^-1 T_b)`` of two homogeneous matrices (scalar float arithmetic)."""
        if self.dim == 3:
            return se3.relative_adjoint_float(Ta, Tb)
        (ca, _, xa), (sa, _, ya), _ = Ta.tolist()
        (cb, _, xb), (sb, _, yb), _ = Tb.tolist()
        c = ca * cb + sa * sb
        s = ca * sb - sa * cb
        dx, dy = xb - xa, yb - ya
        x = ca * dx + sa * dy
        y = -sa * dx + ca * dy
        return np.array([c, -s, y, s, c, -x, 0.0, 0.0, 1.0]).reshape(3, 3)

    def inverse_adjoint1(self, M: np.ndarray) -> np.ndarray:
        """``Ad(M^-1)`` of one homogeneous matrix (scalar float code)."""
        if self.dim == 3:
            return se3.inverse_adjoint_float(M)
        (c, _, x), (s, _, y), _ = M.tolist()
        # M^-1 = (R^T, -R^T t): Ad = [[c, s, py], [-s, c, -px]], p = -R^T t
        px = -(c * x + s * y)
        py = s * x - c * y
        return np.array([c, s, py, -s, c, -px, 0.0, 0.0, 1.0]).reshape(3, 3)

    def between1(
        self, Ta: np.ndarray, Tb: np.ndarray, Z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r, Ja, Jb) of one between factor: ``r = Log(Z^-1 T_a^-1 T_b)``, ``Ja = dr/d
        delta_a = -Jr^-1(r) Ad(T_ab^-1)``, ``Jb = dr/d delta_b = Jr^-1(r)`` (right
        perturbations; unwhitened). In scalar float arithmetic."""
        if self.dim == 3:
            return se3.between_terms_float(Ta, Tb, Z)
        (ca, _, xa), (sa, _, ya), _ = Ta.tolist()
        (cb, _, xb), (sb, _, yb), _ = Tb.tolist()
        (cz, _, xz), (sz, _, yz), _ = Z.tolist()
        cab = ca * cb + sa * sb  # R_ab = R_a^T R_b (columns (c, s) of unit rotations)
        sab = ca * sb - sa * cb
        dx, dy = xb - xa, yb - ya
        tx = ca * dx + sa * dy  # t_ab = R_a^T (t_b - t_a)
        ty = -sa * dx + ca * dy
        ce = cz * cab + sz * sab  # Z^-1 T_ab
        se = cz * sab - sz * cab
        ex, ey = tx - xz, ty - yz
        r0, r1, w = se2.log_float(ce, se, cz * ex + sz * ey, -sz * ex + cz * ey)
        a, b, c, d = se2.jacobian_coeffs_float(w)
        m0, m1 = d * r0 - c * r1, c * r0 + d * r1
        den = a * a + b * b
        ia, ib = a / den, -b / den
        j02, j12 = -(ia * m0 + ib * m1), -(-ib * m0 + ia * m1)
        # Ad(T_ab^-1) = [[cab, sab, ux], [-sab, cab, uy], [0, 0, 1]], u = (-ty', tx') of
        # t' = -R_ab^T t_ab
        px = -(cab * tx + sab * ty)
        py = sab * tx - cab * ty
        ux, uy = py, -px
        Jb = np.array([ia, ib, j02, -ib, ia, j12, 0.0, 0.0, 1.0]).reshape(3, 3)
        Ja = np.array(
            [
                -(ia * cab - ib * sab), -(ia * sab + ib * cab), -(ia * ux + ib * uy + j02),
                -(-ib * cab - ia * sab), -(-ib * sab + ia * cab), -(-ib * ux + ia * uy + j12),
                0.0, 0.0, -1.0,
            ]
        ).reshape(3, 3)  # fmt: skip
        return np.array([r0, r1, w]), Ja, Jb

    def rot_derivative(self, t: np.ndarray) -> np.ndarray:
        """d/dphi of Exp(-phi) t at phi = 0, (..., d) -> (..., d, rot_dof)."""
        if self.dim == 2:
            out = np.empty((*t.shape[:-1], 2, 1))
            out[..., 0, 0] = t[..., 1]
            out[..., 1, 0] = -t[..., 0]
            return out
        return so3.hat(t)

    def normalize(self, M: np.ndarray) -> np.ndarray:
        """Re-orthonormalize the rotation blocks (removes round-off drift), in a copy."""
        if self.dim == 2:
            return se2.to_matrix(se2.from_matrix(M))
        out = M.copy()
        u, _, vt = np.linalg.svd(M[..., :3, :3])
        out[..., :3, :3] = u @ vt
        return out
