"""Pose-graph factors of the dense store: the ``Factor`` record, stacked residuals and
Jacobians, and the fusion of repeated measurements of one pair.

Conventions as ``pose_graph``: a between factor's residual is ``r = Log(Z^-1 T_a^-1 T_b)``
(GTSAM's BetweenFactor), with ``dr/d delta_a = -Jr^-1(r) Ad(T_ab^-1)`` and
``dr/d delta_b = Jr^-1(r)``; a position-only factor's is ``r = R_Z^T (t_ab - t_Z)``. Factors
are whitened, ``y = W r`` with ``W^T W`` the information.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.mapping.factors import whitening
from orasis_uncertainty.mapping.group import Group

__all__ = [
    "Factor",
    "fuse_between",
    "fuse_between_many",
    "fuse_points",
    "residuals",
    "whiten_stacked",
    "whitening",
]


@dataclass
class Factor:
    """One relation measurement between nodes ``parent`` and ``child``.

    ``kind``: "full" (Log residual, full-rank information), "partial" (Log residual,
    rank-deficient information) or "point" (translation residual, information d x d).
    ``info`` is the information of the residual, ``W`` its whitening (W^T W = info),
    computed on first use. ``cov`` (optional) is the residual's covariance ``info^-1`` when
    the caller already has it (full and position-only relations): the filter update then
    works with it directly (un-whitened form, the same update) and never needs ``W``.
    ``bias`` (sparse store, position-only factors only): the id of the calibration parameter
    read as this reading's range bias (``SparseTransformStore.add_calibration``), or None.
    ``gains`` (sparse store, SE(2) between factors only): the ids of the calibration
    parameters read as this odometry increment's yaw-rate gain and speed gain, or None.
    """

    fid: int
    parent: int
    child: int
    kind: str
    Z: np.ndarray
    info: np.ndarray
    source: str | None = None
    stamp: float | None = None
    cov: np.ndarray | None = field(default=None, repr=False)
    bias: int | None = None
    gains: tuple[int, int] | None = None
    _W: np.ndarray | None = field(default=None, init=False, repr=False)

    @property
    def W(self) -> np.ndarray:  # noqa: N802 (the whitening matrix, named as in the docs)
        W = self._W
        if W is None:
            W = self._W = whitening(self.info)
        return W

    @property
    def rank(self) -> int:
        if self._W is None and self.cov is not None:
            return int(self.cov.shape[0])  # a covariance is given only for full-rank info
        return int(self.W.shape[0])


def _between_terms_se2(Z: np.ndarray, Ta: np.ndarray, Tb: np.ndarray):
    """:func:`residuals` of stacked SE(2) between factors (Z, Ta, Tb: (K, 3, 3)), element-wise
    on the matrix entries: ``r = Log(Z^-1 T_a^-1 T_b)``, ``Ja = -Jr^-1(r) Ad(T_ab^-1)``,
    ``Jb = Jr^-1(r)`` (the filter's scalar kernel's formulas, :func:`se2.between_entries`
    included, one array operation per entry instead of stacked 3 x 3 products). O(K)."""

    def entries(T: np.ndarray) -> tuple:
        return T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 1, 0], T[..., 1, 1], T[..., 1, 2]

    # T_ab = T_a^-1 T_b: rotation (r00, r01; r10, r11), translation (tx, ty)
    Tab = se2.between_entries(entries(Ta), entries(Tb))
    r00, r01, tx, r10, r11, ty = Tab
    # E = Z^-1 T_ab: first rotation column (e00, e10), translation (ex, ey); Log of E
    e00, _e01, ex, e10, _e11, ey = se2.between_entries(entries(Z), Tab)
    w = np.arctan2(e10, e00)
    w = np.where(w == -np.pi, np.pi, w)  # keep (-pi, pi], as se2.log
    half = 0.5 * w
    al = se2.half_angle_cot(w)
    px = al * ex + half * ey
    py = al * ey - half * ex
    # Jr^-1(r) = [[ia, ib, j02], [-ib, ia, j12], [0, 0, 1]] (the inverse of Jr's top rows
    # [[a, b, m0], [-b, a, m1]])
    a, b, c2, dd = se2.jacobian_coeffs(w)
    m0 = dd * px - c2 * py
    m1 = c2 * px + dd * py
    den = a * a + b * b
    ia = a / den
    ib = -b / den
    j02 = -(ia * m0 + ib * m1)
    j12 = ib * m0 - ia * m1
    K = w.shape
    r = np.empty((*K, 3))
    r[..., 0], r[..., 1], r[..., 2] = px, py, w
    Jb = np.zeros((*K, 3, 3))
    Jb[..., 0, 0], Jb[..., 0, 1], Jb[..., 0, 2] = ia, ib, j02
    Jb[..., 1, 0], Jb[..., 1, 1], Jb[..., 1, 2] = -ib, ia, j12
    Jb[..., 2, 2] = 1.0
    # Ad(T_ab^-1) = [[c, -s, my], [s, c, -mx], [0, 0, 1]], (c, s) = (r00, r01)
    mx = -(r00 * tx + r10 * ty)
    my = -(r01 * tx + r11 * ty)
    Ja = np.zeros((*K, 3, 3))
    Ja[..., 0, 0] = -(ia * r00 + ib * r01)
    Ja[..., 0, 1] = ia * r01 - ib * r00
    Ja[..., 0, 2] = ib * mx - ia * my - j02
    Ja[..., 1, 0] = ib * r00 - ia * r01
    Ja[..., 1, 1] = -(ib * r01 + ia * r00)
    Ja[..., 1, 2] = ia * mx + ib * my - j12
    Ja[..., 2, 2] = -1.0
    return r, Ja, Jb


def fuse_between(
    g: Group, Zs: np.ndarray, Ls: np.ndarray, max_iter: int = 20, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """(X, L): one Gaussian for K independent measurements ``Zs`` (K, n, n) with
    informations ``Ls`` (K, D, D) (any may be singular) of the same transform, right
    perturbation.

    Minimizes ``sum_i |Log(Z_i^-1 X)|^2_{L_i}`` by Gauss-Newton on the manifold
    (``X <- X Exp(step)``, ``d Log(Z^-1 X Exp(e)) / de = Jr^-1``), started at ``Z_0``, to a
    step below ``tol`` (the iteration converges linearly, ~1e-3 per step at observation noise:
    the point left is ~1e-13 from the optimum); L is the Gauss-Newton information at the
    point before that last step. For K = 2 this is the fusion
    of ``UncertainTransform.merge`` (test_store_window_idle.py checks them equal). A singular
    sum (an axis none of them measures) is solved in its range: the step has no component
    along the unmeasured axes, so X keeps ``Z_0``'s value there.
    """
    Zinv = g.inv(Zs)
    X = Zs[0]
    full = any(_is_pd(L) for L in Ls)  # the sum is PD if one of them is
    for _ in range(max_iter):
        r = g.log(Zinv @ X)
        J = g.jr_inv(r)
        A = np.swapaxes(J, 1, 2) @ Ls
        H = np.einsum("kij,kjl->il", A, J)
        H = 0.5 * (H + H.T)
        grad = np.einsum("kij,kj->i", A, r)
        if full:
            step = -np.linalg.solve(H, grad)
        else:
            w, U = np.linalg.eigh(H)
            keep = w > 1e-12 * max(float(w[-1]), 0.0)
            Uk = U[:, keep]
            step = -(Uk @ ((Uk.T @ grad) / w[keep]))
        X = X @ g.exp1(step)
        if float(np.max(np.abs(step))) < tol:
            break
    return g.normalize(X[None])[0], H


def fuse_between_many(
    g: Group, groups: list[tuple[np.ndarray, np.ndarray]], max_iter: int = 20, tol: float = 1e-10
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`fuse_between` of several independent groups ``(Zs, Ls)`` at once (one stacked
    Gauss-Newton: each group's iterates are those of its own call; all stop together, when
    every group's step is below ``tol``). Groups whose informations are all singular take
    :func:`fuse_between` one by one."""
    out: list = [None] * len(groups)
    full = [i for i, (_z, Ls) in enumerate(groups) if any(_is_pd(L) for L in Ls)]
    for i, (Zs, Ls) in enumerate(groups):
        if i not in full:
            out[i] = fuse_between(g, Zs, Ls, max_iter, tol)
    if not full:
        return out
    Zs = np.concatenate([groups[i][0] for i in full])
    Ls = np.concatenate([groups[i][1] for i in full])
    idx = np.concatenate([np.full(len(groups[i][0]), j) for j, i in enumerate(full)])
    first = np.concatenate([[0], np.cumsum([len(groups[i][0]) for i in full])[:-1]])
    P, D = len(full), g.dof
    Zinv = g.inv(Zs)
    X = Zs[first].copy()
    for _ in range(max_iter):
        r = g.log(Zinv @ X[idx])
        J = g.jr_inv(r)
        A = np.swapaxes(J, 1, 2) @ Ls
        H = np.zeros((P, D, D))
        np.add.at(H, idx, A @ J)
        H = 0.5 * (H + np.swapaxes(H, 1, 2))
        grad = np.zeros((P, D))
        np.add.at(grad, idx, np.einsum("kij,kj->ki", A, r))
        step = -np.linalg.solve(H, grad[..., None])[..., 0]
        X = X @ g.exp(step)
        if float(np.max(np.abs(step))) < tol:
            break
    X = g.normalize(X)
    for j, i in enumerate(full):
        out[i] = (X[j], H[j])
    return out


def fuse_points(g: Group, Zs: np.ndarray, Ls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Z, L): one position-only factor for K position-only factors of the same pair
    (residuals ``r_i = R_i^T (t_ab - t_i)``, informations ``L_i`` (K, d, d)).

    Exact up to a constant of the cost: in ``Z_0``'s rotated frame, factor i has information
    ``A_i L_i A_i^T`` (``A_i = R_0^T R_i``) about ``u_i = R_0^T (t_i - t_0)``; the sum is the
    residual ``R_0^T (t_ab - t)`` with ``L = sum A_i L_i A_i^T`` and
    ``t = t_0 + R_0 L^-1 sum A_i L_i A_i^T u_i`` (L is positive definite: the store accepts
    position-only relations with full-rank position information only).
    """
    d = g.dim
    R0 = Zs[0, :d, :d]
    A = R0.T @ Zs[:, :d, :d]
    Li = A @ Ls @ np.swapaxes(A, 1, 2)
    Li = 0.5 * (Li + np.swapaxes(Li, 1, 2))
    u = (Zs[:, :d, d] - Zs[0, :d, d]) @ R0  # rows R0^T (t_i - t_0)
    L = Li.sum(axis=0)
    Z = Zs[0].copy()
    Z[:d, d] += R0 @ np.linalg.solve(L, np.einsum("kij,kj->i", Li, u))
    return Z, L


def _is_pd(L: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(L)
    except np.linalg.LinAlgError:
        return False
    return True


def whiten_stacked(factors: list[Factor]) -> None:
    """Compute the lazy whitening of the factors not whitened yet, at once: one stacked
    Cholesky (the same per-matrix LAPACK call as ``whitening``; if any information is not
    positive definite, each factor takes ``whitening`` on first use instead)."""
    factors = [f for f in factors if f._W is None]
    if len(factors) < 2:
        return
    try:
        L = np.linalg.cholesky(np.stack([f.info for f in factors]))
    except np.linalg.LinAlgError:
        return
    for f, Lf in zip(factors, L, strict=True):
        f._W = Lf.T


def residuals(g: Group, kind: str, Z: np.ndarray, Ta: np.ndarray, Tb: np.ndarray):
    """Residuals and Jacobians of stacked factors of one kind: r (K, m), Ja, Jb (K, m, D)."""
    d, D = g.dim, g.dof
    if d == 2 and kind != "point":
        return _between_terms_se2(Z, Ta, Tb)
    Tab = g.inv(Ta) @ Tb
    if kind == "point":
        RZt = np.swapaxes(Z[..., :d, :d], -1, -2)
        t = Tab[..., :d, d]
        r = np.einsum("...ij,...j->...i", RZt, t - Z[..., :d, d])
        K = r.shape[:-1]
        Ja = np.zeros((*K, d, D))
        Ja[..., :, :d] = -RZt
        Ja[..., :, d:] = RZt @ g.rot_derivative(t)
        Jb = np.zeros((*K, d, D))
        Jb[..., :, :d] = RZt @ Tab[..., :d, :d]
        return r, Ja, Jb
    E = g.inv(Z) @ Tab
    r = g.log(E)
    Jri = g.jr_inv(r)
    Ja = -Jri @ g.adjoint(g.inv(Tab))
    return r, Ja, Jri
