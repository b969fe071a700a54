"""Measurement updates of a dense component: the innovation (the gate's statistic) and the
iterated EKF on the manifold, with the SE(2) scalar kernels of its hot path.

A factor between slots a and b is linearized at the map (Bell & Cathey 1993, on the manifold:
the iterate is ``T (+) delta`` and the Jacobian includes ``Jr(delta)``); the gain spreads the
correction to every frame of the component as a rank-k update of ``P``, O(n^2).
"""

from __future__ import annotations

import math
from operator import mul, sub

import numpy as np

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.mapping.component import StochasticMap
from orasis_uncertainty.mapping.dense_linalg import inv_small, subtract_low_rank
from orasis_uncertainty.mapping.graph_factors import Factor, residuals

__all__ = ["FilterUpdates", "index_pair"]


class FilterUpdates(StochasticMap):
    """The measurement updates of ``pose_graph.Component`` (see the module docstring)."""

    # -- measurement updates ------------------------------------------------------------
    def factor_terms(self, f: Factor, Ta: np.ndarray, Tb: np.ndarray):
        r, Ja, Jb = residuals(self.g, f.kind, f.Z, Ta, Tb)
        return f.W @ r, f.W @ Ja, f.W @ Jb

    def innovation(self, f: Factor, sa: int, sb: int) -> tuple[float, int]:
        """Mahalanobis d^2 of the factor's innovation against the map, and its dof."""
        y, Ha, Hb = self.factor_terms(f, self.T[sa], self.T[sb])
        H = np.hstack([Ha, Hb])
        idx = np.r_[self.dims(sa), self.dims(sb)]
        Pab = self.P[np.ix_(idx, idx)]
        S = H @ Pab @ H.T + np.eye(f.rank)
        return float(y @ np.linalg.solve(S, y)), f.rank

    def _free_dims(self, s: int) -> list[int]:
        """State dims of slot s that are not frozen (a point frame has no rotation dims)."""
        D = self.g.dof
        return list(range(s * D, s * D + (self.g.dim if self.point[s] else D)))

    def _single_terms(self, f: Factor, Ta: np.ndarray, Tb: np.ndarray, point_b: bool):
        """Whitened residual and Jacobians of one factor: y (k,), Ha (k, D), Hb (k, D or d)
        (for a point child only the translation columns: its rotation is frozen)."""
        g = self.g
        d = g.dim
        if f.kind == "point":
            Rat = Ta[:d, :d].T
            t = Rat @ (Tb[:d, d] - Ta[:d, d])
            WR = f.W @ f.Z[:d, :d].T
            y = WR @ (t - f.Z[:d, d])
            Ha = np.empty((WR.shape[0], g.dof))
            Ha[:, :d] = -WR
            Ha[:, d:] = WR @ g.rot_derivative(t)
            if point_b:
                return y, Ha, WR @ (Rat @ Tb[:d, :d])
            Hb = np.zeros((WR.shape[0], g.dof))
            Hb[:, :d] = WR @ (Rat @ Tb[:d, :d])
            return y, Ha, Hb
        Tab = g.inv1(Ta) @ Tb
        r = g.log1(g.inv1(f.Z) @ Tab)
        Jri = g.jr_inv1(r)
        WJ = f.W @ Jri
        return f.W @ r, -(WJ @ g.adjoint1(g.inv1(Tab))), WJ

    def filter_update(
        self,
        f: Factor,
        sa: int,
        sb: int,
        threshold: float | None = None,
        max_iter: int = 10,
        tol: float = 1e-12,
    ) -> tuple[float, int, bool]:
        """Gate, then merge factor f between slots sa and sb by an iterated EKF, O(n^2).

        Returns (d2, dof, applied): the innovation's squared Mahalanobis distance at the
        current map (the gate's statistic, as :meth:`innovation`), its dof, and whether the
        update was applied (``d2 <= threshold``, or no threshold). Nothing changes when it
        is not applied.

        The iteration (Bell & Cathey 1993, on the manifold: the iterate is T (+) delta and
        the Jacobian includes Jr(delta)) only involves the joint of (a, b) restricted to
        their free dims (a point frame's frozen rotation is left out); the gain then spreads
        the correction to every frame of the component as a rank-k update of P. While a
        deferred solve is pending, an applied update is recorded for it.
        """
        out = self._filter_update(f, sa, sb, threshold, max_iter, tol)
        if out[2]:
            self._record(("update", f, sa, sb, max_iter, tol))
        return out

    def _filter_update(
        self, f: Factor, sa: int, sb: int, threshold: float | None, max_iter: int, tol: float
    ) -> tuple[float, int, bool]:
        """:meth:`filter_update` without the recording."""
        g = self.g
        D, d = g.dof, g.dim
        pb = bool(self.point[sb])
        if f.cov is not None and f.kind in ("full", "point") and d == 2:
            return self._filter_update_se2(f, sa, sb, pb, threshold, max_iter, tol)
        ia, ib = self._free_dims(sa), self._free_dims(sb)
        na = len(ia)
        idx = np.array(ia + ib)
        self._compact()
        P = self.active_cov()
        Pcols = P[:, idx]  # (m, p)
        Pab = Pcols[idx, :]
        Ta0, Tb0 = self.T[sa], self.T[sb]
        y, Ha, Hb = self._single_terms(f, Ta0, Tb0, pb)
        k = f.rank
        H = np.empty((k, len(idx)))
        H[:, :na] = Ha
        H[:, na:] = Hb
        eye_k = np.eye(k)
        PHt = Pab @ H.T
        Sinv = inv_small(H @ PHt + eye_k)
        d2 = float(y @ Sinv @ y)
        if threshold is not None and not d2 <= threshold:
            return d2, k, False
        v = -y
        delta = PHt @ (Sinv @ v)
        converged = float(np.max(np.abs(delta))) < tol
        for _ in range(0 if converged else max_iter - 1):
            da, db = delta[:na], delta[na:]
            Ea, Ja = g.exp_jr1(da)
            Ta = Ta0 @ Ea
            if pb:
                Tb = Tb0.copy()
                Tb[:d, d] += Tb0[:d, :d] @ db
            else:
                Eb, Jb = g.exp_jr1(db)
                Tb = Tb0 @ Eb
            y, Ha, Hb = self._single_terms(f, Ta, Tb, pb)
            H[:, :na] = Ha @ Ja
            H[:, na:] = Hb if pb else Hb @ Jb
            PHt = Pab @ H.T
            Sinv = inv_small(H @ PHt + eye_k)
            v = H @ delta - y
            new = PHt @ (Sinv @ v)
            step = float(np.max(np.abs(new - delta)))
            delta = new
            if step < tol:
                break
        # final gain with the last linearization, applied to the whole component
        PH = Pcols @ H.T  # (m, k)
        K = PH @ Sinv
        full_delta = K @ v
        n = self.size
        subtract_low_rank(self.P, n * D, K, PH)  # P -= K PH^T, in place
        self.T[:n] = g.retract(self.T[:n], full_delta.reshape(n, D))
        self.T[self.anchor] = np.eye(g.n)
        self._count_update(n)
        return d2, k, True

    def _filter_update_se2(
        self, f: Factor, sa: int, sb: int, pb: bool, threshold, max_iter: int, tol: float
    ) -> tuple[float, int, bool]:
        """:meth:`filter_update` for SE(2) full and position-only factors with a known
        residual covariance ``R = f.cov``: the same iteration, written with the un-whitened
        residual (``S = H P H^T + R``, ``d2 = r^T S^-1 r``, ``delta = P H^T S^-1 (H delta -
        r)``: identical to the whitened form ``y = W r``, ``H_w = W H`` with ``W^T W = R^-1``)
        and the residual, Jacobians and 2x2 / 3x3 inverses in float arithmetic."""
        point = f.kind == "point"
        k = 2 if point else 3
        nb = 2 if pb else 3
        oa, ob = 3 * sa, 3 * sb
        idx = index_pair(oa, ob, nb)
        self._compact()
        Pcols = self._cov_rows(idx).T  # (m, 3 + nb): the columns of the symmetric P
        Pab = Pcols[idx, :]
        (a00, a01, ax), (a10, a11, ay), _ = self.T[sa].tolist()
        (b00, b01, bx), (b10, b11, by), _ = self.T[sb].tolist()
        (z00, z01, zx), (z10, z11, zy), _ = f.Z.tolist()
        assert f.cov is not None  # the scalar path is taken for factors with a covariance
        Rl = f.cov.ravel().tolist()
        A0 = (a00, a01, ax, a10, a11, ay)
        B0 = (b00, b01, bx, b10, b11, by)
        Zs = (z00, z01, zx, z10, z11, zy)
        if point:
            r, H = _point_terms_se2(A0, B0, Zs, pb)
        else:
            r, H = _full_terms_se2(A0, B0, Zs)
        Ha_flat = H  # rows of (3 + nb) entries, row-major
        Hn = np.array(Ha_flat).reshape(k, 3 + nb)
        PHt = Pab @ Hn.T
        Sinv = _inv_sym_plus(Hn @ PHt, Rl, k)
        d2 = _quad(Sinv, r, k)
        if threshold is not None and not d2 <= threshold:
            return d2, k, False
        v = [-ri for ri in r]
        delta = (PHt @ np.array(_matvec(Sinv, v, k))).tolist()
        converged = max(map(abs, delta)) < tol
        for _ in range(0 if converged else max_iter - 1):
            A, Ja = _retract1_se2(A0, delta[0], delta[1], delta[2])
            if pb:
                da0, da1 = delta[3], delta[4]
                B = (b00, b01, bx + b00 * da0 + b01 * da1, b10, b11, by + b10 * da0 + b11 * da1)
                Jb = None
            else:
                B, Jb = _retract1_se2(B0, delta[3], delta[4], delta[5])
            if point:
                r, H0 = _point_terms_se2(A, B, Zs, pb)
            else:
                r, H0 = _full_terms_se2(A, B, Zs)
            H = _chain_jr_se2(H0, Ja, Jb, k, nb)
            Hn = np.array(H).reshape(k, 3 + nb)
            PHt = Pab @ Hn.T
            Sinv = _inv_sym_plus(Hn @ PHt, Rl, k)
            v = _hv_minus_r(H, delta, r, k, 3 + nb)
            new = (PHt @ np.array(_matvec(Sinv, v, k))).tolist()
            step = max(map(abs, map(sub, new, delta)))
            delta = new
            if step < tol:
                break
        # final gain with the last linearization, applied to the whole component
        Sn = np.array(Sinv).reshape(k, k)
        PH = Pcols @ Hn.T  # (m, k)
        K = PH @ Sn
        full_delta = K @ np.array(v)
        n = self.size
        self._subtract_pending(3 * n, K, PH)  # P -= K PH^T (applied with the next ones)
        g = self.g
        g.retract_inplace(self.T[:n], full_delta.reshape(n, 3))
        self.T[self.anchor] = _EYE3
        self._count_update(n)
        return d2, k, True

    def _count_update(self, n: int) -> None:
        """Count one applied update; every 64th re-orthonormalizes the n poses and
        symmetrizes P (round-off housekeeping)."""
        self.updates_since_normalize += 1
        if self.updates_since_normalize >= 64:
            self.T[:n] = self.g.normalize(self.T[:n])
            self._symmetrize()
            self.updates_since_normalize = 0

    def iekf_update(self, f: Factor, sa: int, sb: int, max_iter: int = 10, tol: float = 1e-12):
        """Iterated EKF update with factor f between slots sa and sb (no gate), O(n^2)."""
        self.filter_update(f, sa, sb, None, max_iter, tol)


_EYE3 = np.eye(3)
_INDEX_CACHE: dict[tuple[int, int, int], np.ndarray] = {}


def index_pair(oa: int, ob: int, nb: int) -> np.ndarray:
    """State dims [oa, oa + 3) and [ob, ob + nb) as one index array (cached)."""
    key = (oa, ob, nb)
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        if len(_INDEX_CACHE) > 4096:
            _INDEX_CACHE.clear()
        idx = _INDEX_CACHE[key] = np.array([*range(oa, oa + 3), *range(ob, ob + nb)])
    return idx


def _full_terms_se2(A, B, Zs):
    """Residual Log(Z^-1 T_a^-1 T_b) (3,) and its Jacobian [-Jr^-1 Ad(T_ab^-1), Jr^-1] as a
    flat row-major (3 x 6) list; poses as (r00, r01, x, r10, r11, y)."""
    Tab = se2.between_entries(A, B)  # T_ab = T_a^-1 T_b
    r00, r01, tx, r10, r11, ty = Tab
    e00, _e01, ex, e10, _e11, ey = se2.between_entries(Zs, Tab)  # E = Z^-1 T_ab
    px, py, w = se2.log_float(e00, e10, ex, ey)
    # Jr^-1(r), as Group.jr_inv1
    a, b, c2, dd = se2.jacobian_coeffs_float(w)
    m0, m1 = dd * px - c2 * py, c2 * px + dd * py
    den = a * a + b * b
    ia, ib = a / den, -b / den
    j02 = -(ia * m0 + ib * m1)
    j12 = -(-ib * m0 + ia * m1)
    # Ad(T_ab^-1) = [[c, -s, my], [s, c, -mx], [0, 0, 1]], (c, s) = first column of R_ab^T
    c, s = r00, r01
    mx = -(r00 * tx + r10 * ty)
    my = -(r01 * tx + r11 * ty)
    H = [
        -(ia * c + ib * s), -(ib * c - ia * s), -(ia * my - ib * mx + j02), ia, ib, j02,
        -(ia * s - ib * c), -(ib * s + ia * c), -(-ib * my - ia * mx + j12), -ib, ia, j12,
        0.0, 0.0, -1.0, 0.0, 0.0, 1.0,
    ]  # fmt: skip
    return [px, py, w], H


def _point_terms_se2(A, B, Zs, pb: bool):
    """Position-only residual R_Z^T (t_ab - t_Z) (2,) and its Jacobian (2 x (3 + nb)), flat
    (for a point child only its translation columns)."""
    a00, a01, ax, a10, a11, ay = A
    b00, b01, bx, b10, b11, by = B
    z00, z01, zx, z10, z11, zy = Zs
    dx, dy = bx - ax, by - ay
    tx = a00 * dx + a10 * dy
    ty = a01 * dx + a11 * dy
    ux, uy = tx - zx, ty - zy
    r = [z00 * ux + z10 * uy, z01 * ux + z11 * uy]
    # R_Z^T R_a^T R_b
    q00 = a00 * b00 + a10 * b10
    q01 = a00 * b01 + a10 * b11
    q10 = a01 * b00 + a11 * b10
    q11 = a01 * b01 + a11 * b11
    h03 = z00 * q00 + z10 * q10
    h04 = z00 * q01 + z10 * q11
    h13 = z01 * q00 + z11 * q10
    h14 = z01 * q01 + z11 * q11
    row0 = [-z00, -z10, z00 * ty - z10 * tx, h03, h04]
    row1 = [-z01, -z11, z01 * ty - z11 * tx, h13, h14]
    if not pb:
        row0.append(0.0)
        row1.append(0.0)
    return r, row0 + row1


def _retract1_se2(A, px: float, py: float, w: float):
    """(T Exp(delta) as (r00, r01, x, r10, r11, y), Jr(delta) as (a, b, m0, m1): the top
    rows [[a, b, m0], [-b, a, m1]] of the right Jacobian)."""
    a00, a01, ax, a10, a11, ay = A
    a, b, c2, dd = se2.jacobian_coeffs_float(w)
    cw, sw = math.cos(w), math.sin(w)
    ex, ey = a * px - b * py, b * px + a * py
    T = (
        a00 * cw + a01 * sw, a01 * cw - a00 * sw, ax + a00 * ex + a01 * ey,
        a10 * cw + a11 * sw, a11 * cw - a10 * sw, ay + a10 * ex + a11 * ey,
    )  # fmt: skip
    return T, (a, b, dd * px - c2 * py, c2 * px + dd * py)


def _chain_jr_se2(H0, Ja, Jb, k: int, nb: int) -> list:
    """H0 (k x (3 + nb), flat) with its pose-a block times Jr(delta_a) and its pose-b block
    times Jr(delta_b) (a point child: no factor)."""
    p = 3 + nb
    a, b, m0, m1 = Ja
    out = list(H0)
    for i in range(k):
        o = i * p
        h0, h1, h2 = H0[o], H0[o + 1], H0[o + 2]
        out[o] = h0 * a - h1 * b
        out[o + 1] = h0 * b + h1 * a
        out[o + 2] = h0 * m0 + h1 * m1 + h2
        if Jb is not None:
            a2, b2, n0, n1 = Jb
            g0, g1, g2 = H0[o + 3], H0[o + 4], H0[o + 5]
            out[o + 3] = g0 * a2 - g1 * b2
            out[o + 4] = g0 * b2 + g1 * a2
            out[o + 5] = g0 * n0 + g1 * n1 + g2
    return out


def _inv_sym_plus(M: np.ndarray, R: list, k: int) -> list:
    """Inverse of M + R (k = 2 or 3; M and R symmetric) as a flat row-major list; read from
    the upper triangle."""
    if k == 2:
        (m00, m01), (_, m11) = M.tolist()
        a = m00 + R[0]
        b = m01 + R[1]
        d = m11 + R[3]
        det = a * d - b * b
        return [d / det, -b / det, -b / det, a / det]
    (m00, m01, m02), (_, m11, m12), (_, _, m22) = M.tolist()
    a, b, c = m00 + R[0], m01 + R[1], m02 + R[2]
    d, e, f = m11 + R[4], m12 + R[5], m22 + R[8]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    return [A / det, B / det, C / det, B / det, D / det, E / det, C / det, E / det, F / det]


def _matvec(M: list, v: list, k: int) -> list:
    """M v for a flat row-major (k x k) list, k = 2 or 3."""
    if k == 2:
        v0, v1 = v
        return [M[0] * v0 + M[1] * v1, M[2] * v0 + M[3] * v1]
    v0, v1, v2 = v
    return [
        M[0] * v0 + M[1] * v1 + M[2] * v2,
        M[3] * v0 + M[4] * v1 + M[5] * v2,
        M[6] * v0 + M[7] * v1 + M[8] * v2,
    ]


def _quad(M: list, v: list, k: int) -> float:
    """v^T M v."""
    return sum(map(mul, v, _matvec(M, v, k)))


def _hv_minus_r(H: list, delta: list, r: list, k: int, p: int) -> list:
    """H delta - r for a flat row-major (k x p) H."""
    return [sum(map(mul, H[i * p : (i + 1) * p], delta)) - r[i] for i in range(k)]
