"""Numerical core of the relative-transform store: a stochastic map kept consistent with a
pose graph.

Conventions (docs/conventions.md): poses are homogeneous matrices (3x3 in SE(2), 4x4 in SE(3)),
relative to the anchor frame of their connected component; uncertainty is a right
perturbation, ``T = mean . Exp(delta)``, tangent translation first. The state of a component
is the joint Gaussian over all its frames (Smith, Self & Cheeseman 1990, "Estimating
uncertain spatial relationships in robotics": the stochastic map): mean poses ``T`` and one
dense covariance ``P`` over the stacked perturbations (the anchor's block is zero: it fixes
the gauge).

A relation factor between frames a and b with measurement ``Z`` is the residual
``r = Log(Z^-1 T_a^-1 T_b)`` (GTSAM's BetweenFactor), with Jacobians
``dr/d delta_a = -Jr^-1(r) Ad(T_ab^-1)`` and ``dr/d delta_b = Jr^-1(r)`` (Sola et al. 2018,
"A micro Lie theory", eqs. 41-44 and 163). A position-only factor (a beacon without
orientation) is ``r = R_Z^T (t_ab - t_Z)``: the translation of ``Z^-1 T_a^-1 T_b``, which
does not depend on the child's orientation (the Log would mix the unknown rotation into the
translation). Factors are whitened: ``y = W r`` with ``W^T W`` the factor information, so a
partial (rank-deficient) information is handled by the same code.

Operations and their cost in the number n of frames of the component:

- a frame observed for the first time is appended (``augment``), O(n);
- a relation between two frames already in the component is an iterated EKF update on the
  manifold (``iekf_update``), O(n^2), with the innovation's Mahalanobis distance for gating;
- a relation between two components joins them (``join``), O(n^2);
- moving a frame by an uncertain increment and marginalizing its old pose (``advance``) is
  O(n) (O(n^2) when the moving frame is the anchor: the gauge moves with it);
- marginalizing a frame drops its rows and columns (``remove_slot``), O(n) (plus O(n^2) for
  a change of gauge when it is the anchor);
- ``batch_solve`` re-runs Gauss-Newton on the manifold over the factors kept since the last
  marginalization (and the marginal prior that marginalization left), and replaces ``T`` and
  ``P`` by the optimum and the inverse information matrix there: the exact pose-graph
  marginals (what GTSAM's Marginals returns for the same graph), O(n^3), dense.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from operator import mul, sub

import numpy as np

from orasis_uncertainty.geometry import se2, se3, so3
from orasis_uncertainty.mapping.factors import whitening

__all__ = [
    "Component",
    "Factor",
    "Group",
    "SolveReport",
    "fuse_between",
    "fuse_between_many",
    "fuse_points",
    "whitening",
]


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


def _inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a small SPD matrix (closed form for 1x1 and 2x2)."""
    k = S.shape[0]
    if k == 2:
        a, b, c, d = S.ravel().tolist()
        det = a * d - b * c
        return np.array([d / det, -b / det, -c / det, a / det]).reshape(2, 2)
    if k == 1:
        return 1.0 / S
    return np.linalg.inv(S)


@dataclass
class Factor:
    """One relation measurement between nodes ``parent`` and ``child``.

    ``kind``: "full" (Log residual, full-rank information), "partial" (Log residual,
    rank-deficient information) or "point" (translation residual, information d x d).
    ``info`` is the information of the residual, ``W`` its whitening (W^T W = info),
    computed on first use. ``cov`` (optional) is the residual's covariance ``info^-1`` when
    the caller already has it (full and position-only relations): the filter update then
    works with it directly (un-whitened form, the same update) and never needs ``W``.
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


#: ``batch_solve`` scatters factor blocks by one np.bincount (a dense temporary of the size
#: of the information matrix) up to this many entries, by np.add.at above.
_BINCOUNT_MAX = 1_000_000


def _visible_columns(free_idx: np.ndarray, hidden: list[int], D: int) -> np.ndarray:
    """Positions in ``free_idx`` of the dims that do not belong to the ``hidden`` slots."""
    hid = np.zeros(int(free_idx.max(initial=-1)) + 1 if free_idx.size else 0, dtype=bool)
    for s in hidden:
        hid[s * D : (s + 1) * D] = True
    return np.flatnonzero(~hid[free_idx])


def _whiten_stacked(factors: list[Factor]) -> None:
    """Compute the lazy whitening of many factors at once: one stacked Cholesky (the same
    per-matrix LAPACK call as ``whitening``; if any information is not positive definite,
    each factor takes ``whitening`` on first use instead)."""
    if len(factors) < 2:
        return
    try:
        L = np.linalg.cholesky(np.stack([f.info for f in factors]))
    except np.linalg.LinAlgError:
        return
    for f, Lf in zip(factors, L, strict=True):
        f._W = Lf.T


@dataclass
class SolveReport:
    iterations: int
    cost: float
    converged: bool
    max_step: float


def _prior_is_leading(prior) -> bool:
    """Whether the prior (``Component._prior_setup``) covers slots 0 .. p-1 in order, so its
    Hessian block is the leading one (assembled without an index scatter)."""
    return prior is not None and np.array_equal(prior[0], np.arange(len(prior[0])))


def _residuals(g: Group, kind: str, Z: np.ndarray, Ta: np.ndarray, Tb: np.ndarray):
    """Residuals and Jacobians of stacked factors of one kind: r (K, m), Ja, Jb (K, m, D)."""
    d, D = g.dim, g.dof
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


class Component:
    """The joint Gaussian (stochastic map) over one connected group of frames."""

    def __init__(self, g: Group, capacity: int = 8) -> None:
        self.g = g
        D, n = g.dof, g.n
        self.nodes: list[int] = []  # slot -> node id
        self.slot: dict[int, int] = {}  # node id -> slot
        self.point = np.zeros(capacity, dtype=bool)  # slot -> position-only frame
        self.T = np.zeros((capacity, n, n))
        self.P = np.zeros((capacity * D, capacity * D))
        self.anchor = 0  # slot of the gauge frame (zero covariance)
        # batch history: factors since the last marginalization, and the marginal prior
        # it left: "none" (factors are the whole history), "map" (the current map is the
        # prior, no factors since), "snapshot" (prior_* hold the map as it was then)
        self.prior_mode = "none"
        self.prior_nodes: list[int] = []
        self.prior_T: np.ndarray | None = None
        self.prior_P: np.ndarray | None = None
        self.factors: list[int] = []
        self.history_gen = 0  # +1 whenever ``factors`` restarts (snapshot_prior, collapse)
        self.dirty = False  # factors merged by EKF since the last batch solve
        self.updates_since_normalize = 0

    # -- bookkeeping --------------------------------------------------------------------
    @property
    def size(self) -> int:
        return len(self.nodes)

    def active_cov(self) -> np.ndarray:
        m = self.size * self.g.dof
        return self.P[:m, :m]

    def dims(self, s: int) -> slice:
        D = self.g.dof
        return slice(s * D, (s + 1) * D)

    def frozen_mask(self) -> np.ndarray:
        """Boolean mask over the active dims: True for the rotation dims of point frames."""
        D, d = self.g.dof, self.g.dim
        mask = np.zeros((self.size, D), dtype=bool)
        mask[:, d:] = self.point[: self.size, None]
        return mask.reshape(-1)

    def _grow(self, need: int) -> None:
        """Room for ``need`` frames (capacity doubles: building a store stays O(n^2))."""
        D = self.g.dof
        cap = self.T.shape[0]
        if need > cap:
            cap = max(need, 2 * cap)
            T = np.zeros((cap, *self.T.shape[1:]))
            T[: self.T.shape[0]] = self.T
            point = np.zeros(cap, dtype=bool)
            point[: self.point.shape[0]] = self.point
            self.T, self.point = T, point
        if need * D > self.P.shape[0]:  # (also after _compact left no spare room)
            P = np.zeros((cap * D, cap * D))
            m = self.size * D
            P[:m, :m] = self.P[:m, :m]
            self.P = P

    def _compact(self) -> None:
        """Make the covariance exactly the active block, one contiguous array: the filter
        update's in-place rank-k update of a strided view is ~5x slower (156 x 156: 24 vs
        4.7 us). O(m^2) once; the next frame added re-grows it."""
        m = self.size * self.g.dof
        if self.P.shape[0] != m:
            self.P = np.ascontiguousarray(self.P[:m, :m])

    def add_slot(self, node: int, T: np.ndarray, point: bool, cross: np.ndarray, block: np.ndarray):
        """Append a frame with mean T, covariance ``block`` (D, D) and ``cross`` (D, m) to
        the existing active dims. Returns the slot."""
        s = self.size
        self._grow(s + 1)
        D = self.g.dof
        m = s * D
        self.T[s] = T
        self.point[s] = point
        self.P[m : m + D, :m] = cross
        self.P[:m, m : m + D] = cross.T
        self.P[m : m + D, m : m + D] = 0.5 * (block + block.T)
        self.nodes.append(node)
        self.slot[node] = s
        return s

    def remove_slot(self, s: int) -> None:
        """Drop a frame (marginalization of a Gaussian: delete its rows and columns).

        The last slot moves into the hole. The anchor must not be removed (re-anchor first).
        """
        if s == self.anchor:
            raise RuntimeError("remove_slot: re-anchor before removing the anchor")
        last = self.size - 1
        D = self.g.dof
        node = self.nodes[s]
        if s != last:
            ds, dl = self.dims(s), self.dims(last)
            m = self.size * D
            self.P[ds, :m] = self.P[dl, :m]
            self.P[:m, ds] = self.P[:m, dl]
            self.P[ds, ds] = self.P[dl, dl]
            self.T[s] = self.T[last]
            self.point[s] = self.point[last]
            moved = self.nodes[last]
            self.nodes[s] = moved
            self.slot[moved] = s
            if self.anchor == last:
                self.anchor = s
        dl = self.dims(last)
        self.P[dl, :] = 0.0
        self.P[:, dl] = 0.0
        self.point[last] = False
        self.nodes.pop()
        del self.slot[node]

    def _zero_frozen(self) -> None:
        mask = self.frozen_mask()
        if mask.any():
            m = mask.size
            self.P[:m, :m][mask, :] = 0.0
            self.P[:m, :m][:, mask] = 0.0

    def reanchor(self, k: int) -> None:
        """Make slot k the gauge frame: T_i <- T_k^-1 T_i, delta_i <- delta_i - A_i delta_k
        with A_i = Ad((T_k^-1 T_i)^-1). O(n^2)."""
        g = self.g
        n, D = self.size, g.dof
        Tk_inv = g.inv(self.T[k])
        Tn = Tk_inv @ self.T[:n]
        A = g.adjoint(g.inv(Tn)).reshape(n * D, D)  # stacked (n D, D)
        P = self.active_cov()
        dk = self.dims(k)
        Pk = P[dk, :].copy()  # (D, nD)
        Pkk = P[dk, dk].copy()
        AP = thin_product(A, Pk)  # (nD, nD)
        P -= AP
        P -= AP.T
        P += thin_product(A @ Pkk, A.T)
        self.T[:n] = Tn
        self.T[k] = np.eye(g.n)
        self.anchor = k
        self._zero_frozen()
        P[dk, :] = 0.0
        P[:, dk] = 0.0
        self._symmetrize()

    def _symmetrize(self) -> None:
        P = self.active_cov()
        P += P.T
        P *= 0.5

    # -- queries ------------------------------------------------------------------------
    def relative(self, sa: int, sb: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean T_a^-1 T_b and covariance J [S_aa S_ab; S_ba S_bb] J^T, J = [-Ad(T_ab^-1), I]."""
        g = self.g
        Tab = g.inv1(self.T[sa]) @ self.T[sb]
        A = g.adjoint1(g.inv1(Tab))
        da, db = self.dims(sa), self.dims(sb)
        P = self.P
        APab = A @ P[da, db]
        C = A @ P[da, da] @ A.T - APab - APab.T + P[db, db]
        return Tab, 0.5 * (C + C.T)

    # -- measurement updates ------------------------------------------------------------
    def factor_terms(self, f: Factor, Ta: np.ndarray, Tb: np.ndarray):
        r, Ja, Jb = _residuals(self.g, f.kind, f.Z, Ta, Tb)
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
        the correction to every frame of the component as a rank-k update of P.
        """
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
        Sinv = _inv_small(H @ PHt + eye_k)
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
            Sinv = _inv_small(H @ PHt + eye_k)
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
        P -= thin_product(K, PH.T)
        n = self.size
        self.T[:n] = g.retract(self.T[:n], full_delta.reshape(n, D))
        self.T[self.anchor] = np.eye(g.n)
        self.updates_since_normalize += 1
        if self.updates_since_normalize >= 64:  # round-off housekeeping
            self.T[:n] = g.normalize(self.T[:n])
            self._symmetrize()
            self.updates_since_normalize = 0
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
        P = self.active_cov()
        Pcols = P[:, idx]  # (m, 3 + nb)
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
        P -= thin_product(K, PH.T)
        n = self.size
        g = self.g
        g.retract_inplace(self.T[:n], full_delta.reshape(n, 3))
        self.T[self.anchor] = _EYE3
        self.updates_since_normalize += 1
        if self.updates_since_normalize >= 64:  # round-off housekeeping
            self.T[:n] = g.normalize(self.T[:n])
            self._symmetrize()
            self.updates_since_normalize = 0
        return d2, k, True

    def iekf_update(self, f: Factor, sa: int, sb: int, max_iter: int = 10, tol: float = 1e-12):
        """Iterated EKF update with factor f between slots sa and sb (no gate), O(n^2)."""
        self.filter_update(f, sa, sb, None, max_iter, tol)

    def advance(self, s: int, M: np.ndarray, Q: np.ndarray) -> None:
        """Frame at slot s moves by M (right-perturbed covariance Q); the old pose is
        marginalized: delta_s <- Ad(M^-1) delta_s + xi. O(n); if s is the anchor, the gauge
        first moves to another oriented frame, O(n^2) once."""
        g = self.g
        ds = self.dims(s)
        if s == self.anchor:
            # hand the gauge to a frame that stays (O(n^2) once; later advances are O(n))
            others = [i for i in range(self.size) if i != s and not self.point[i]]
            if others:
                self.reanchor(others[0])
        if s == self.anchor:  # nothing else has an orientation: the gauge moves each time
            self.T[s] = M.copy()
            self.P[ds, ds] = Q
            self.reanchor(s)
            return
        A = g.adjoint(g.inv(M))
        m = self.size * g.dof
        row = thin_product(A, self.P[ds, :m])
        self.P[ds, :m] = row
        self.P[:m, ds] = row.T
        blk = row[:, ds] @ A.T + Q
        self.P[ds, ds] = 0.5 * (blk + blk.T)
        self.T[s] = g.normalize(self.T[s] @ M)

    # -- batch solve --------------------------------------------------------------------
    def snapshot_prior(self) -> None:
        """Freeze the current map as the marginal prior of later batch solves."""
        n, D = self.size, self.g.dof
        if self.unknown_blocks:
            raise RuntimeError("snapshot_prior: the map has unknown covariance blocks")
        self.prior_mode = "snapshot"
        self.prior_nodes = list(self.nodes)
        self.prior_T = self.T[:n].copy()
        self.prior_P = self.P[: n * D, : n * D].copy()
        self.factors = []
        self.history_gen += 1

    def collapse(self) -> None:
        """Forget the batch history: the current map becomes the prior (after a
        marginalization or a change of gauge, the old factors no longer apply)."""
        self.prior_mode = "map"
        self.prior_nodes = []
        self.prior_T = None
        self.prior_P = None
        self.factors = []
        self.history_gen += 1
        self.dirty = False

    def batch_solve(
        self,
        factors: list[Factor],
        max_iter: int = 100,
        tol: float = 1e-11,
        capped: bool = False,
        hidden: list[int] | None = None,
    ) -> SolveReport:
        """Gauss-Newton on the manifold over the component's factors and prior, then
        P = H^-1 at the optimum. Dense; O(n^3).

        ``capped`` (a relinearization of a few iterations, not a solve to convergence): the
        last of the ``max_iter`` iterations takes its step from H^-1, which then stays the
        covariance (H at the point before that step, as ``fuse_between``), instead of one
        more solve and one more assembly of H; its step search only evaluates the cost.
        ``hidden`` (with ``capped``): slots whose mutual covariance blocks nobody reads (the
        sliding window's keyframes: every update, query and motion reads the rows of the
        frames it involves, never a keyframe's block with another keyframe). Then only the
        columns of the other frames are computed, by the same LU solve as the step, with
        those right-hand sides (O(n^2 m) after the factorization instead of the O(n^3)
        inverse; no Cholesky check of H there: a full solve makes it), and the hidden x
        hidden blocks are set to NaN (``unknown_blocks``), so that a read of them could not
        go unnoticed; a full solve fills them again."""
        g = self.g
        n, D = self.size, g.dof
        free = ~self.frozen_mask()
        free[self.dims(self.anchor)] = False
        free_idx = np.flatnonzero(free)
        prior = self._prior_setup()
        contiguous_prior = _prior_is_leading(prior)
        T = self.T[:n].copy()
        groups = self._group_factors(factors)

        def assemble(T: np.ndarray, want_h: bool):
            return self._assemble(groups, prior, contiguous_prior, T, want_h)

        converged = False
        it = 0
        max_step = np.inf
        H, gvec, cost = assemble(T, True)
        cov = cols_cov = None
        for _ in range(max_iter):
            it += 1
            Hf = H[np.ix_(free_idx, free_idx)]
            step = np.zeros(n * D)
            if capped and it == max_iter:
                if hidden:
                    cols = _visible_columns(free_idx, hidden, D)
                    if cols.size < free_idx.size:
                        cols_cov = self._cols_step(Hf, gvec[free_idx], cols, step, free_idx)
                if cols_cov is None:
                    cov = _spd_inverse(Hf)
                    step[free_idx] = -(cov @ gvec[free_idx])
                alpha = 1.0
                for _ in range(12):
                    Tn = T @ g.exp((alpha * step).reshape(n, D))
                    c_new = assemble(Tn, False)[2]
                    if c_new <= cost * (1.0 + 1e-12) + 1e-300:
                        break
                    alpha *= 0.5
                T = Tn
                max_step = float(np.max(np.abs(alpha * step))) if step.size else 0.0
                cost = c_new
                converged = max_step < tol
                break
            step[free_idx] = -_spd_solve(Hf, gvec[free_idx])
            alpha = 1.0
            for _ in range(12):
                Tn = T @ g.exp((alpha * step).reshape(n, D))
                # the linearization at the trial point is built with its cost: the full
                # step is nearly always accepted and then needs no second assembly
                Hn, gn, c_new = assemble(Tn, True)
                if c_new <= cost * (1.0 + 1e-12) + 1e-300:
                    break
                alpha *= 0.5
            T = Tn
            max_step = float(np.max(np.abs(alpha * step))) if step.size else 0.0
            H, gvec, cost = Hn, gn, c_new
            if max_step < tol:
                converged = True
                break
        if cols_cov is not None:
            self._write_columns(n, free_idx, *cols_cov)
            self.T[:n] = g.normalize(T)
            self.T[self.anchor] = np.eye(g.n)
            self.dirty = False
            return SolveReport(iterations=it, cost=cost, converged=converged, max_step=max_step)
        if cov is None:
            cov = _spd_inverse(H[np.ix_(free_idx, free_idx)])
        # cov is exactly symmetric (_spd_inverse): written in place, no symmetrized copy
        self.P[: n * D, : n * D] = 0.0
        self.P[np.ix_(free_idx, free_idx)] = cov
        self.T[:n] = g.normalize(T)
        self.T[self.anchor] = np.eye(g.n)
        self.dirty = False
        return SolveReport(iterations=it, cost=cost, converged=converged, max_step=max_step)

    def _cols_step(self, Hf, gf, cols, step, free_idx):
        """One LU solve of Hf against [the unit columns ``cols``, gf]: writes the Gauss-Newton
        step into ``step`` and returns (cols, X) with X = Hf^-1[:, cols]."""
        k = cols.size
        rhs = np.zeros((free_idx.size, k + 1))
        rhs[cols, np.arange(k)] = 1.0
        rhs[:, k] = gf
        X = _spd_solve(Hf, rhs)
        step[free_idx] = -X[:, k]
        return cols, X[:, :k]

    def _write_columns(self, n: int, free_idx: np.ndarray, cols: np.ndarray, X: np.ndarray):
        """P over the free dims from the columns X = H^-1[:, cols] (symmetrized on the
        cols x cols block); the other x other block is unknown (NaN)."""
        m = n * self.g.dof
        P = self.P
        P[:m, :m] = 0.0
        rest = np.setdiff1d(np.arange(free_idx.size), cols)
        fc, fr = free_idx[cols], free_idx[rest]
        S = X[cols]
        P[np.ix_(fc, fc)] = 0.5 * (S + S.T)
        P[np.ix_(fr, fc)] = X[rest]
        P[np.ix_(fc, fr)] = X[rest].T
        P[np.ix_(fr, fr)] = np.nan

    @property
    def unknown_blocks(self) -> bool:
        """True if some covariance blocks are unknown (NaN: see ``batch_solve(hidden=)``).
        The unknown blocks are hidden x hidden, diagonal blocks included, so the diagonal
        tells (O(n))."""
        m = self.size * self.g.dof
        return bool(np.isnan(np.diagonal(self.P)[:m]).any())

    def slide(self, nodes: list[int], factors: list[Factor]) -> list[int]:
        """Sliding-window marginalization of the frames ``nodes`` (not the anchor) at the
        current map (call it at the optimum: right after ``batch_solve``).

        The prior and the factors that touch ``nodes`` are linearized at the map and the
        removed frames are eliminated from that Gaussian (Schur complement of their
        information, with its gradient: the linear term the rest of the window balances); the
        result becomes the new prior over the remaining frames it involves (the old prior's and
        those the removed factors touch), as a mean (the minimizer of that quadratic, as a right
        perturbation of the map) and a covariance, and the other factors stay factors
        (Sibley, Matthies & Sukhatme 2010, "Sliding window filter with application to planetary
        landing", JFR 27(5); Leutenegger et al. 2015, OKVIS, section IV-D). The map ``T``/``P``
        loses the frames' rows and columns (the exact marginal of the map's Gaussian). Returns
        the fids of the factors kept. ValueError (nothing changed) if the new prior's
        information is not positive definite on the frames it involves."""
        g = self.g
        n, D = self.size, g.dof
        gone_nodes = set(nodes)
        if any(self.slot.get(nd) is None for nd in gone_nodes):
            raise ValueError("slide: unknown node")
        if self.nodes[self.anchor] in gone_nodes:
            raise ValueError("slide: the anchor cannot be marginalized this way")
        gone = [f for f in factors if f.parent in gone_nodes or f.child in gone_nodes]
        kept = [f.fid for f in factors if not (f.parent in gone_nodes or f.child in gone_nodes)]
        prior = self._prior_setup()
        contiguous = _prior_is_leading(prior)
        T = self.T[:n].copy()
        H, gvec, _cost = self._assemble(self._group_factors(gone), prior, contiguous, T, True)
        involved = set(self.prior_nodes) if self.prior_mode == "snapshot" else set()
        for f in gone:
            involved.update((f.parent, f.child))
        involved -= gone_nodes
        old_slot = {nd: self.slot[nd] for nd in self.nodes}
        free = ~self.frozen_mask()
        free[self.dims(self.anchor)] = False
        free = free.reshape(n, D)
        rm_idx = np.array(
            [old_slot[nd] * D + j for nd in nodes for j in np.flatnonzero(free[old_slot[nd]])],
            dtype=int,
        )
        # the new prior's frames in the slot order they will have after the removal (a
        # contiguous prior at slots 0 .. p-1 takes the faster path in the solves)
        order = [nd for nd in self._nodes_after(gone_nodes) if nd in involved]
        pr_rows, r_idx = [], []
        for i, nd in enumerate(order):
            for j in np.flatnonzero(free[old_slot[nd]]):
                pr_rows.append(i * D + j)
                r_idx.append(old_slot[nd] * D + j)
        r_idx = np.array(r_idx, dtype=int)
        Hmm = H[np.ix_(rm_idx, rm_idx)]
        Hmr = H[np.ix_(rm_idx, r_idx)]
        X = _spd_solve(Hmm, np.column_stack([Hmr, gvec[rm_idx]]))
        Hs = H[np.ix_(r_idx, r_idx)] - Hmr.T @ X[:, :-1]
        gs = gvec[r_idx] - Hmr.T @ X[:, -1]
        Hs = 0.5 * (Hs + Hs.T)
        C = _spd_inverse(Hs)  # raises ValueError (nothing changed yet) if not PD
        p = len(order)
        delta = np.zeros(p * D)
        delta[pr_rows] = -(C @ gs)
        prior_T = np.stack([T[old_slot[nd]] for nd in order]) @ g.exp(delta.reshape(p, D))
        prior_P = np.zeros((p * D, p * D))
        prior_P[np.ix_(pr_rows, pr_rows)] = C
        for nd in sorted(gone_nodes, key=lambda nd: -self.slot[nd]):
            self.remove_slot(self.slot[nd])
        self._compact()
        self.prior_mode = "snapshot"
        self.prior_nodes = order
        self.prior_T = prior_T
        self.prior_P = prior_P
        self.factors = kept
        self.history_gen += 1
        return kept

    def _nodes_after(self, gone: set[int]) -> list[int]:
        """The slot -> node list after ``remove_slot`` of the nodes ``gone`` in decreasing
        slot order (each removal moves the last slot into the hole)."""
        nodes = list(self.nodes)
        for s in sorted((self.slot[nd] for nd in gone), reverse=True):
            last = nodes.pop()
            if s < len(nodes):
                nodes[s] = last
        return nodes

    def _assemble(self, groups, prior, contiguous_prior, T: np.ndarray, want_h: bool):
        """(H, gradient, cost) of the factor groups (``_group_factors``) and the prior
        (``_prior_setup``) at the poses T, over all D dims of every slot (H None unless
        ``want_h``)."""
        g = self.g
        n, D = self.size, g.dof
        H = np.zeros((n * D, n * D)) if want_h else None
        gvec = np.zeros(n * D)
        cost = 0.0
        ar = np.arange(D)
        for (kind, _k), (ia, ib, Z, W) in groups.items():
            r, Ja, Jb = _residuals(g, kind, Z, T[ia], T[ib])
            y = np.einsum("kij,kj->ki", W, r)
            cost += 0.5 * float(np.sum(y * y))
            if H is None:  # not want_h
                continue
            Ha = W @ Ja
            Hb = W @ Jb
            ra = ia[:, None] * D + ar
            rb = ib[:, None] * D + ar
            ga = np.einsum("kji,kj->ki", Ha, y)
            gb = np.einsum("kji,kj->ki", Hb, y)
            Haa = np.einsum("kji,kjl->kil", Ha, Ha)
            Hab = np.einsum("kji,kjl->kil", Ha, Hb)
            Hbb = np.einsum("kji,kjl->kil", Hb, Hb)
            N = n * D
            if N * N <= _BINCOUNT_MAX and 16 * len(ia) * D * D >= N * N:
                # scatter-add of many small blocks (at least a quarter of H's size): one
                # bincount (np.add.at is slow per element; bincount is dense in H)
                gvec += np.bincount(
                    np.concatenate([ra.ravel(), rb.ravel()]),
                    np.concatenate([ga.ravel(), gb.ravel()]),
                    N,
                )
                lin = [
                    (r1[:, :, None] * N + r2[:, None, :]).ravel()
                    for r1, r2 in ((ra, ra), (ra, rb), (rb, ra), (rb, rb))
                ]
                vals = (Haa, Hab, np.swapaxes(Hab, 1, 2), Hbb)
                H += np.bincount(
                    np.concatenate(lin), np.concatenate([v.ravel() for v in vals]), N * N
                ).reshape(N, N)
                continue
            np.add.at(gvec, ra, ga)
            np.add.at(gvec, rb, gb)
            np.add.at(H, (ra[:, :, None], ra[:, None, :]), Haa)
            np.add.at(H, (ra[:, :, None], rb[:, None, :]), Hab)
            np.add.at(H, (rb[:, :, None], ra[:, None, :]), np.swapaxes(Hab, 1, 2))
            np.add.at(H, (rb[:, :, None], rb[:, None, :]), Hbb)
        if prior is not None:
            ps, rows, Lam, T0inv, ppoint = prior
            E = T0inv @ T[ps]
            r = g.log(E)
            J = g.jr_inv(r)
            if ppoint.any():  # points: translation residual, identity Jacobian
                d = g.dim
                r[ppoint] = 0.0
                r[ppoint, :d] = (
                    np.einsum("kij,kj->ki", T0inv[ppoint][:, :d, :d], T[ps][ppoint][:, :d, d])
                    + T0inv[ppoint][:, :d, d]
                )
                J[ppoint] = np.eye(D)
            # Lam: the prior information over all D dims of each prior frame, zero on
            # the excluded ones (point rotations, the anchor); J is block diagonal, so
            # J^T Lam J is formed block by block, O((p D)^2 D) instead of O((p D)^3)
            p = len(ps)
            rv = r.reshape(-1)
            y = Lam @ rv
            cost += 0.5 * float(rv @ y)
            if H is not None:  # want_h
                gvec[rows] += np.einsum("kji,kj->ki", J, y.reshape(p, D)).reshape(-1)
                m = p * D
                # J^T Lam J = J^T (J^T Lam)^T (Lam symmetric): two row-block products
                # J_i^T X[i, :] (stacked matmuls) around one transpose
                Jt = np.ascontiguousarray(np.swapaxes(J, 1, 2))
                JL = np.matmul(Jt, Lam.reshape(p, D, m)).reshape(m, m)
                JLJ = np.matmul(Jt, np.ascontiguousarray(JL.T).reshape(p, D, m))
                if contiguous_prior:  # the prior's frames are slots 0 .. p-1, in order
                    H[:m, :m] += JLJ.reshape(m, m)
                else:
                    H[np.ix_(rows, rows)] += JLJ.reshape(m, m)
        return H, gvec, cost

    def _prior_setup(self):
        if self.prior_mode != "snapshot":
            return None
        assert self.prior_T is not None and self.prior_P is not None  # set with the mode
        g = self.g
        D = g.dof
        ps = np.array([self.slot[nd] for nd in self.prior_nodes], dtype=int)
        p = len(ps)
        # prior dims: frozen rotations of points and the anchor's dims excluded
        mask = np.zeros((p, D), dtype=bool)
        mask[:, g.dim :] = self.point[ps, None]
        anchor_node = self.nodes[self.anchor]
        for i, nd in enumerate(self.prior_nodes):
            if nd == anchor_node:
                mask[i, :] = True
        keep = np.flatnonzero(~mask.reshape(-1))
        # the prior's information is the same for every solve of one snapshot (a sliding
        # window re-solves it at each keyframe): cache it on (snapshot, kept dims)
        key = (id(self.prior_P), keep.tobytes())
        cache = getattr(self, "_prior_info_cache", None)
        if cache is not None and cache[0] == key and cache[1] is self.prior_P:
            Lam = cache[2]
        else:
            Lam = np.zeros((p * D, p * D))  # zero rows / columns on the excluded dims
            Lam[np.ix_(keep, keep)] = _spd_inverse(self.prior_P[np.ix_(keep, keep)])
            self._prior_info_cache = (key, self.prior_P, Lam)
        rows = (ps[:, None] * D + np.arange(D)).reshape(-1)
        T0inv = g.inv(self.prior_T)
        return ps, rows, Lam, T0inv, self.point[ps].copy()

    def _group_factors(self, factors: list[Factor]):
        groups: dict[tuple[str, int], list] = {}
        for f in factors:
            if f.rank == 0:
                continue
            key = (f.kind, f.rank)
            groups.setdefault(key, []).append(f)
        out = {}
        for key, fs in groups.items():
            ia = np.array([self.slot[f.parent] for f in fs], dtype=int)
            ib = np.array([self.slot[f.child] for f in fs], dtype=int)
            Z = np.stack([f.Z for f in fs])
            _whiten_stacked([f for f in fs if f._W is None])
            W = np.stack([f.W for f in fs])
            out[key] = (ia, ib, Z, W)
        return out


_EYE3 = np.eye(3)
_E_LAST_ROW = np.array([0.0, 0.0, 1.0])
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
    a00, a01, ax, a10, a11, ay = A
    b00, b01, bx, b10, b11, by = B
    z00, z01, zx, z10, z11, zy = Zs
    # T_ab = T_a^-1 T_b
    r00 = a00 * b00 + a10 * b10
    r01 = a00 * b01 + a10 * b11
    r10 = a01 * b00 + a11 * b10
    r11 = a01 * b01 + a11 * b11
    dx, dy = bx - ax, by - ay
    tx = a00 * dx + a10 * dy
    ty = a01 * dx + a11 * dy
    # E = Z^-1 T_ab
    e00 = z00 * r00 + z10 * r10
    e10 = z01 * r00 + z11 * r10
    ux, uy = tx - zx, ty - zy
    px, py, w = se2.log_float(e00, e10, z00 * ux + z10 * uy, z01 * ux + z11 * uy)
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


#: Above this many output entries, ``thin_product`` avoids BLAS (see there) unless BLAS was
#: started single-threaded.
_BLAS_MAX_OUTPUT = 300 * 300

#: OpenBLAS / OpenMP limited to one thread by the environment (OpenBLAS reads it when it
#: starts: set it before the process, or before numpy's first import): then BLAS is the
#: fast kernel at every size.
_BLAS_SINGLE_THREAD = (
    os.environ.get("OPENBLAS_NUM_THREADS", os.environ.get("OMP_NUM_THREADS")) == "1"
    or os.cpu_count() == 1
)


def thin_product(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X @ Y for a thin inner dimension ((m, k) @ (k, n), k <= 12).

    Small outputs go through BLAS (single-threaded at these sizes: 2-7x faster than einsum
    for m = n = 156); larger ones through einsum, because OpenBLAS turns multi-threaded
    there and on a shared 2-core machine that is 5-10x slower than einsum's loop
    (measured: m = n = 906, k = 3: 11.6 ms BLAS vs 1.4 ms einsum). With single-threaded
    BLAS (OPENBLAS_NUM_THREADS=1) BLAS is used at every size (measured: m = n = 306, k = 6:
    0.04 ms BLAS vs 0.43 ms einsum; m = n = 906, k = 3: 0.54 vs 3.4 ms)."""
    if _BLAS_SINGLE_THREAD or X.shape[0] * Y.shape[-1] <= _BLAS_MAX_OUTPUT:
        return X @ Y
    return np.einsum("ij,jk->ik", X, Y)


def _singular() -> ValueError:
    return ValueError(
        "the information matrix of the pose graph is singular: some frame is not fully "
        "determined by the relations"
    )


def _spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve H x = b for the SPD information matrix H (one LU, 2/3 n^3)."""
    if H.size == 0:
        return np.zeros(0)
    try:
        x = np.linalg.solve(H, b)
    except np.linalg.LinAlgError:
        raise _singular() from None
    if not np.isfinite(x).all():
        raise _singular()
    return x


def _spd_inverse(H: np.ndarray) -> np.ndarray:
    """Inverse of the SPD information matrix H, symmetrized; ValueError if not SPD."""
    if H.size == 0:
        return np.zeros((0, 0))
    try:
        np.linalg.cholesky(H)  # SPD check (cheap next to the inverse)
        C = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        raise _singular() from None
    C += C.T
    C *= 0.5
    return C
