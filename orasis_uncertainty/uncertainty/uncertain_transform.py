"""Uncertain relative transforms on SE(2) and SE(3).

An :class:`UncertainTransform` is a mean pose and a Gaussian on its tangent space, in the
canonical convention of this package (right perturbation, translation first); the
conventions, and the parent-frame (Smith-Cheeseman / ROS) one, are tabulated in the
:class:`UncertainTransform` docstring.

Operations (``method`` is a :data:`~.propagation.Method`, one of :data:`~.propagation.METHODS`,
default ``"default"``, see :mod:`.propagation`): ``a.compound(b)`` (``D_ik = D_ij o D_jk``,
``a`` and ``b`` independent),
``a.inverse()`` (exact for every method), ``a.merge(b)`` (two independent estimates of the
same relation, iterated Gauss-Newton on the manifold), ``sample``, ``mahalanobis``.

Partial information: :meth:`UncertainTransform.from_information` accepts a singular
information matrix; such a transform :attr:`is_partial`, has no ``cov`` (it raises), and
:attr:`unknown_basis` spans the axes with no information. It can be merged (the merge works
in information form), inverted (exact), and compounded to first order: the unknown axes are
carried through ``Ad``, so anything that depends on them becomes unknown. Higher-order
methods and sampling need a proper distribution and raise ``ValueError`` for it.

``a @ b`` means one thing: ``a.compound(b)`` with the method ``"default"``, for singles and
batches alike. ``"default"`` resolves to the most accurate method within about 1 ms per
compound for two single transforms (``propagation.DEFAULTS``: cubature on SE(2), fourth order
on SE(3)), and to first order wherever a batch is involved (``batch @ batch``, ``u @ batch``,
``batch @ u``), the one method batches have. Use ``compound(b, method)`` to choose.
"""

from __future__ import annotations

import math
from typing import Any, cast, overload

import numpy as np

from orasis_uncertainty.geometry import se2 as _se2
from orasis_uncertainty.geometry import se3 as _se3
from orasis_uncertainty.geometry.pairs import SE2_PAIRS, SE3_PAIRS, PairGroup
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.geometry.validation import check_covariance, check_covariance_eigh
from orasis_uncertainty.uncertainty import propagation as _prop
from orasis_uncertainty.uncertainty.propagation import Method

__all__ = ["UncertainTransform", "UncertainTransformBatch"]

# Relative threshold (on the largest eigenvalue) below which an information eigenvalue
# counts as "no information" and a covariance eigenvalue as "perfectly known".
RANK_RTOL = 1e-12

_MERGE_MAX_ITERS = 50
_MERGE_TOL = 1e-12


def _group(mean: Any) -> PairGroup:
    return SE2_PAIRS if type(mean) is SE2 else SE3_PAIRS


def _check_mean(mean: Any) -> None:
    if not isinstance(mean, SE2 | SE3):
        raise ValueError(f"mean: expected an SE2 or SE3 pose, got {type(mean).__name__}")


def _rt(mean: SE2 | SE3) -> tuple[np.ndarray, np.ndarray]:
    return mean.rotation, mean.translation


def _exp(mean: SE2 | SE3, xi: np.ndarray) -> SE2 | SE3:
    """Pose ``Exp(xi)`` of the same group as ``mean`` (no validation)."""
    if type(mean) is SE2:
        p = _se2.exp(xi)
        return SE2.unchecked(float(p[0]), float(p[1]), float(p[2]))
    return SE3.unchecked(*_se3.exp(xi))


def _jr_inv(mean: SE2 | SE3, xi: np.ndarray) -> np.ndarray:
    return (_se2 if type(mean) is SE2 else _se3).inverse_right_jacobian(xi)


def _jr(mean: SE2 | SE3, xi: np.ndarray) -> np.ndarray:
    return (_se2 if type(mean) is SE2 else _se3).right_jacobian(xi)


def _parent_b(mean: SE2 | SE3) -> np.ndarray:
    """``B`` with ``parent = B right`` (orthogonal): diag(R, 1) or diag(R, R)."""
    R = mean.rotation
    if type(mean) is SE2:
        B = np.eye(3)
        B[:2, :2] = R
        return B
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    return B


def _eigh_sym(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.linalg.eigh(0.5 * (M + M.T))


def _split_rank(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigen-split of a PSD matrix: (eigenvalues above the rank threshold, their vectors,
    the vectors of the numerically null eigenvalues)."""
    return _split_eig(*_eigh_sym(M))


def _split_eig(w: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_split_rank` from the eigen-decomposition (ascending) of the matrix."""
    top = float(w[-1])
    # eigh's eigenvalues ascend, so those kept (w > RANK_RTOL * top) are a suffix
    k = int(np.searchsorted(w, RANK_RTOL * top, side="right")) if top > 0.0 else len(w)
    return w[k:], U[:, k:], U[:, :k]


def _inv_checked(name: str, M: np.ndarray, what: str) -> np.ndarray:
    """Inverse of a symmetric PSD matrix, refusing a (numerically) singular one."""
    w, U, N = _split_rank(M)
    if N.shape[1]:
        raise ValueError(f"{name}: {what} is singular (rank {w.size} of {M.shape[0]})")
    return (U / w) @ U.T


def _first_order_se2(m1: SE2, C1: np.ndarray, m2: SE2, C2: np.ndarray) -> UncertainTransform:
    """Hot path: SE(2) first-order compound, ``C = A C1 A^T + C2`` with ``A = Ad(m2^-1) =
    [[c, s, s x2 - c y2], [-s, c, c x2 + s y2], [0, 0, 1]]`` in float arithmetic (covariances
    read as symmetric, from their upper triangles; no validation, no temporaries)."""
    th = m2._t
    c = math.cos(th)
    s = math.sin(th)
    x2 = m2._x
    y2 = m2._y
    u = s * x2 - c * y2
    v = c * x2 + s * y2
    a00, a01, a02, _, a11, a12, _, _, a22 = C1.ravel().tolist()
    b00, b01, b02, _, b11, b12, _, _, b22 = C2.ravel().tolist()
    r00, r01, r02, r11, r12, r22 = _prop.se2_first_order_cov(
        c, s, u, v, (a00, a01, a02, a11, a12, a22), (b00, b01, b02, b11, b12, b22)
    )
    C = np.array([r00, r01, r02, r01, r11, r12, r02, r12, r22]).reshape(3, 3)
    return UncertainTransform.unchecked(m1 @ m2, C)


class UncertainTransform:
    """A relation ``T = mean Exp(xi)``, ``xi ~ N(0, cov)`` (right perturbation, translation
    first).

    ==========================  ===============================================================
    quantity                    convention
    ==========================  ===============================================================
    group, mean                 :class:`~orasis_uncertainty.geometry.se2.SE2` ``(x, y, theta)`` or
                                :class:`~.se3.SE3`; the child frame in the
                                parent frame
    perturbation (``cov``)      right: ``T = mean Exp(xi)``, ``xi ~ N(0, cov)``; ``xi`` is
                                expressed in the *child* frame (manif; GTSAM too)
    tangent order               SE(2) ``(x, y, theta)``; SE(3) ``(x, y, z, rx, ry, rz)``,
                                translation first (ROS order; GTSAM Pose3 is rotation first)
    information                 ``information = cov^-1`` in the same convention; may be singular
                                (axes with no information, e.g. a position-only beacon)
    parent (``parent_cov``)     Smith-Cheeseman / ROS: position ``t = t_mean + dp`` (additive,
                                parent frame); rotation ``R = Exp(dphi) R_mean`` (a rotation about
                                the parent's fixed axes); ``(dp, dphi) ~ N(0, parent_cov)``.
                                SE(2): ``theta = theta_mean + dtheta``
    conversion                  ``parent_cov = B cov B^T``, ``B = diag(R, 1)`` (SE(2)) or
                                ``diag(R, R)`` (SE(3)), ``R`` the mean's rotation; exact for the
                                rotation block, first order in the position (``Exp``'s ``V``)
    ==========================  ===============================================================

    In SE(2) a heading error is the same angle in both frames; in SE(3) a rotation error
    about the child's axes ``xi_phi`` equals ``R^T dphi``, so the rotation block is rotated
    too. The Monte Carlo tests in test/test_uncertain_transform.py draw samples exactly as
    the table says and recover ``cov`` and ``parent_cov()``.

    ``UncertainTransform(mean, cov)``: ``mean`` an SE2 or SE3, ``cov`` a symmetric PSD
    (dof, dof) array (validated; a ValueError names the defect). Zero variances (perfectly
    known axes) are allowed; for axes with *no* information use :meth:`from_information`.
    Instances are immutable; ``cov`` and ``information`` are read-only arrays.
    """

    __slots__ = ("_cov", "_info", "_mean")
    _mean: SE2 | SE3
    _cov: np.ndarray | None
    _info: np.ndarray | None

    def __init__(self, mean: SE2 | SE3, cov: Any) -> None:
        _check_mean(mean)
        C = check_covariance("cov", cov, mean.dof).copy()
        C.flags.writeable = False
        self._mean = mean
        self._cov = C
        self._info = None

    @classmethod
    def unchecked(
        cls, mean: SE2 | SE3, cov: np.ndarray | None, info: np.ndarray | None = None
    ) -> UncertainTransform:
        """Unchecked constructor for internal results (takes ownership of the arrays and
        makes them read-only)."""
        if cov is not None:
            cov.flags.writeable = False
        if info is not None:
            info.flags.writeable = False
        obj = object.__new__(cls)
        obj._mean = mean
        obj._cov = cov
        obj._info = info
        return obj

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def from_information(cls, mean: SE2 | SE3, info: Any) -> UncertainTransform:
        """From an information matrix (right perturbation); it may be singular.

        A full-rank ``info`` gives an ordinary transform (``cov = info^-1``); a singular one
        a partial transform with :attr:`unknown_basis` = its null space.
        """
        _check_mean(mean)
        L, w, U = check_covariance_eigh("info", info, mean.dof)
        L = L.copy()
        w, U, N = _split_eig(w, U)
        L.flags.writeable = False
        if N.shape[1] == 0:
            C = (U / w) @ U.T
            C = 0.5 * (C + C.T)
            C.flags.writeable = False
            return cls.unchecked(mean, C, L)
        return cls.unchecked(mean, None, L)

    @classmethod
    def from_parent_cov(cls, mean: SE2 | SE3, cov: Any) -> UncertainTransform:
        """From a covariance in the Smith-Cheeseman / ROS parent convention (module table):
        ``cov_right = B^T cov B`` with ``B = diag(R, 1)`` / ``diag(R, R)``."""
        _check_mean(mean)
        Cp = check_covariance("cov", cov, mean.dof)
        B = _parent_b(mean)
        C = B.T @ Cp @ B
        C = 0.5 * (C + C.T)
        C.flags.writeable = False
        return cls.unchecked(mean, C)

    @classmethod
    def from_parent_information(cls, mean: SE2 | SE3, info: Any) -> UncertainTransform:
        """From an information matrix in the parent convention (may be singular, e.g. zero
        on the axes a ROS message marks as not measured): ``info_right = B^T info B``."""
        _check_mean(mean)
        Lp = check_covariance("info", info, mean.dof)
        B = _parent_b(mean)
        return cls.from_information(mean, 0.5 * (B.T @ Lp @ B + (B.T @ Lp @ B).T))

    # -- properties ---------------------------------------------------------------------
    @property
    def mean(self) -> SE2 | SE3:
        return self._mean

    @property
    def dof(self) -> int:
        return self._mean.dof

    @property
    def is_partial(self) -> bool:
        """True if some axes carry no information (then there is no ``cov``)."""
        return self._cov is None

    @property
    def cov(self) -> np.ndarray:
        """Covariance (dof, dof), right perturbation; raises for a partial transform."""
        if self._cov is None:
            raise ValueError(
                "cov: this transform has no information along "
                f"{self.unknown_basis.shape[1]} axis/axes (partial); use .information"
            )
        return self._cov

    @property
    def information(self) -> np.ndarray:
        """Information matrix (dof, dof), right perturbation; raises if ``cov`` is singular
        (a perfectly known axis has infinite information)."""
        if self._info is None:
            assert self._cov is not None  # one of the two is always set
            L = _inv_checked("information", self._cov, "the covariance")
            L = 0.5 * (L + L.T)
            L.flags.writeable = False
            self._info = L
        return self._info

    @property
    def unknown_basis(self) -> np.ndarray:
        """Orthonormal basis (dof, k) of the tangent directions with no information
        (k = 0 for an ordinary transform)."""
        if self._cov is not None:
            return np.zeros((self.dof, 0))
        assert self._info is not None  # a partial transform keeps its information
        return _split_rank(self._info)[2]

    def parent_cov(self) -> np.ndarray:
        """Covariance in the parent (Smith-Cheeseman / ROS) convention: ``B cov B^T``."""
        B = _parent_b(self._mean)
        C = B @ self.cov @ B.T
        return 0.5 * (C + C.T)

    def parent_information(self) -> np.ndarray:
        """Information in the parent convention: ``B information B^T`` (B is orthogonal)."""
        B = _parent_b(self._mean)
        L = B @ self.information @ B.T
        return 0.5 * (L + L.T)

    # -- internal pieces ----------------------------------------------------------------
    def _known_part(self) -> tuple[np.ndarray, np.ndarray]:
        """(covariance restricted to the informative axes, basis of the unknown axes)."""
        if self._cov is not None:
            return self._cov, np.zeros((self.dof, 0))
        assert self._info is not None  # a partial transform keeps its information
        w, U, N = _split_rank(self._info)
        return (U / w) @ U.T, N

    def _check_other(self, other: Any) -> None:
        if not isinstance(other, UncertainTransform):
            raise ValueError(f"other: expected an UncertainTransform, got {type(other).__name__}")
        if type(other._mean) is not type(self._mean):
            raise ValueError(
                f"other: group mismatch ({type(self._mean).__name__} vs "
                f"{type(other._mean).__name__})"
            )

    # -- operations ---------------------------------------------------------------------
    def compound(
        self, other: UncertainTransform, method: Method | None = None, **options: Any
    ) -> UncertainTransform:
        """``self o other`` (``D_ik = D_ij o D_jk``) for independent ``self`` and ``other``.

        ``method``: one of ``propagation.METHODS``; None or ``"default"`` means
        ``propagation.DEFAULTS[group]`` (``cubature`` on SE(2), ``fourth_order`` on SE(3)),
        and ``first_order`` for partial inputs, the only method defined for them.
        ``options``: ``n_samples``, ``seed`` for ``monte_carlo``.
        """
        if method == "first_order" and type(other) is UncertainTransform:
            m1 = self._mean
            m2 = other._mean
            C1 = self._cov
            C2 = other._cov
            if type(m1) is type(m2) and C1 is not None and C2 is not None:
                if type(m1) is SE2 and isinstance(m2, SE2):
                    return _first_order_se2(m1, C1, m2, C2)
                A = m2.inverse_adjoint()
                C = A @ C1 @ A.T
                C += C2
                return UncertainTransform.unchecked(m1 @ m2, C)
        self._check_other(other)
        if method is None or method == "default":
            partial = self._cov is None or other._cov is None
            method = "first_order" if partial else _prop.DEFAULTS[_group(self._mean).name]
        else:
            _prop.check_method(method)
        m1, m2 = self._mean, other._mean
        mean = m1 @ m2
        A = m2.inverse().adjoint()
        if self._cov is None or other._cov is None:
            if method != "first_order":
                raise ValueError(
                    f"method: {method!r} needs proper distributions; a partial transform "
                    "(unknown axes) compounds only with method='first_order'"
                )
            return self._compound_partial(other, mean, A)
        Ca = A @ self._cov @ A.T
        Ca = 0.5 * (Ca + Ca.T)
        g = _group(m1)
        mu, C = _prop.exp_product_moments(g, Ca, other._cov, method, **options)
        if np.any(mu != 0.0):
            mean = mean @ _exp(mean, mu)
        return UncertainTransform.unchecked(mean, C)

    def _compound_partial(
        self, other: UncertainTransform, mean: SE2 | SE3, A: np.ndarray
    ) -> UncertainTransform:
        """First-order compounding with unknown axes: ``xi = A xi1 + xi2`` with ``xi1``,
        ``xi2`` of infinite variance along their unknown bases; the result has infinite
        variance along ``span(A N1, N2)`` and, on the complement ``W``, information
        ``W (W^T C W)^-1 W^T`` (the limit of ``(C + s N N^T)^-1`` as ``s -> inf``)."""
        C1, N1 = self._known_part()
        C2, N2 = other._known_part()
        C = A @ C1 @ A.T + C2
        N = np.concatenate([A @ N1, N2], axis=1)
        d = C.shape[0]
        # orthonormal basis of span(N) and of its complement
        U, s, _ = np.linalg.svd(N, full_matrices=True)
        r = int(np.sum(s > 1e-9 * max(float(s.max(initial=0.0)), 1.0)))
        W = U[:, r:]
        if W.shape[1] == 0:
            return UncertainTransform.unchecked(mean, None, np.zeros((d, d)))
        Cww = W.T @ C @ W
        Lww = _inv_checked("compound", Cww, "the covariance of the informative axes of the result")
        L = W @ Lww @ W.T
        L = 0.5 * (L + L.T)
        L.flags.writeable = False
        return UncertainTransform.unchecked(mean, None, L)

    def __matmul__(self, other: Any) -> UncertainTransform:
        """``a @ b`` is ``a.compound(b)``: the default method (see the module docstring)."""
        if not isinstance(other, UncertainTransform):
            return NotImplemented
        return self.compound(other)

    def inverse(self, method: Method | None = None, **options: Any) -> UncertainTransform:
        """``self^-1``. Exact for every method: ``(M Exp(xi))^-1 = M^-1 Exp(-Ad(M) xi)``,
        so the covariance is ``Ad(M) cov Ad(M)^T`` (information ``Ad(M^-1)^T info
        Ad(M^-1)``). ``method`` is validated; ``monte_carlo`` samples the inverse and
        returns the sample moments (``n_samples``, ``seed``)."""
        if method is not None:
            _prop.check_method(method)
        M = self._mean
        Minv = M.inverse()
        if self._cov is None:
            if method not in (None, "first_order"):
                raise ValueError(
                    f"method: {method!r} needs a proper distribution; invert a partial "
                    "transform with the default or 'first_order' (it is exact)"
                )
            Ai = Minv.adjoint()  # Ad(M)^-1
            L = Ai.T @ self._info @ Ai
            L = 0.5 * (L + L.T)
            L.flags.writeable = False
            return UncertainTransform.unchecked(Minv, None, L)
        if method == "monte_carlo":
            return self._inverse_monte_carlo(**options)
        C = _prop.inverse_cov(M.adjoint(), self._cov)
        C = 0.5 * (C + C.T)
        C.flags.writeable = False
        return UncertainTransform.unchecked(Minv, C)

    def _inverse_monte_carlo(self, n_samples: int = 100_000, seed: Any = 0) -> UncertainTransform:
        g = _group(self._mean)
        n = int(n_samples)
        if n < 2:
            raise ValueError(f"n_samples: need at least 2 Monte Carlo samples, got {n_samples}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        xi = rng.standard_normal((n, g.dof)) @ _prop.sqrt_psd(self.cov).T
        # samples of Log(M Exp(-xi) M^-1) ... i.e. of the inverse's right perturbation
        Minv = self._mean.inverse()
        R0, t0 = _rt(Minv)
        Ri, ti = g.inverse(R0, t0)  # = M
        Rs, ts = g.compose(*g.exp(-xi), R0, t0)  # T^-1 = Exp(-xi) M^-1
        f = g.log(*g.compose(Ri, ti, Rs, ts))  # Log(M T^-1), tangent at M^-1
        mu, C, _ = _prop.tangent_moments(g, f)
        mean = Minv @ _exp(Minv, mu)
        C.flags.writeable = False
        return UncertainTransform.unchecked(mean, C)

    def between(self, other: UncertainTransform, method: Method | None = None, **options: Any):
        """``self^-1 o other`` for independent ``self`` and ``other``."""
        return self.inverse().compound(other, method, **options)

    def merge(self, other: UncertainTransform) -> UncertainTransform:
        """Fuse two independent estimates of the same relation (the paper's ``n``).

        Minimizes ``|Log(M1^-1 X)|^2_{L1} + |Log(M2^-1 X)|^2_{L2}`` over ``X`` by Gauss-Newton
        on the tangent at ``M1`` with the exact right Jacobians, and returns ``X`` with the
        inverse Hessian (information) re-expressed at ``X``. In the linear (small-error)
        limit this is the Kalman update ``K = C1 (C1 + C2)^-1``, ``C = C1 - K C1``; the
        iteration keeps it right for large differences. With two covariances it works in
        covariance form (an iterated Kalman update, zero variances allowed); if either is
        partial, in information form.
        """
        self._check_other(other)
        if self._cov is not None and other._cov is not None:
            return self._merge_cov(other)
        return self._merge_info(other)

    def _merge_cov(self, other: UncertainTransform) -> UncertainTransform:
        M1, M2 = self._mean, other._mean
        C1, C2 = self.cov, other.cov
        d = C1.shape[0]
        D = M2.inverse() @ M1  # r2(delta) = Log(D Exp(delta))
        delta = np.zeros(d)
        for _ in range(_MERGE_MAX_ITERS):
            r2 = (D @ _exp(M1, delta)).log()
            H = _jr_inv(M1, r2) @ _jr(M1, delta)
            S = H @ C1 @ H.T + C2
            S = 0.5 * (S + S.T)
            Sinv = _inv_checked("merge", S, "the innovation covariance (both estimates exact?)")
            K = C1 @ H.T @ Sinv
            new = K @ (H @ delta - r2)
            step = new - delta
            delta = new
            if float(np.max(np.abs(step))) < _MERGE_TOL:
                break
        r2 = (D @ _exp(M1, delta)).log()
        H = _jr_inv(M1, r2) @ _jr(M1, delta)
        S = H @ C1 @ H.T + C2
        K = C1 @ H.T @ _inv_checked("merge", 0.5 * (S + S.T), "the innovation covariance")
        IKH = np.eye(d) - K @ H
        P = IKH @ C1 @ IKH.T + K @ C2 @ K.T  # Joseph form
        J = _jr(M1, delta)
        C = J @ P @ J.T
        C = 0.5 * (C + C.T)
        C.flags.writeable = False
        return UncertainTransform.unchecked(M1 @ _exp(M1, delta), C)

    def _merge_info(self, other: UncertainTransform) -> UncertainTransform:
        M1, M2 = self._mean, other._mean
        L1 = self.information if self._cov is None else None
        L2 = other.information if other._cov is None else None
        if L1 is None:
            L1 = _inv_checked("merge", self.cov, "self.cov (needed as information)")
        if L2 is None:
            L2 = _inv_checked("merge", other.cov, "other.cov (needed as information)")
        d = L1.shape[0]
        D = M2.inverse() @ M1
        delta = np.zeros(d)
        for _ in range(_MERGE_MAX_ITERS):
            r2 = (D @ _exp(M1, delta)).log()
            J2 = _jr_inv(M1, r2) @ _jr(M1, delta)
            H = L1 + J2.T @ L2 @ J2
            g = L1 @ delta + J2.T @ L2 @ r2
            w, U, _ = _split_rank(H)
            step = -(U @ ((U.T @ g) / w))  # no move along directions without information
            delta = delta + step
            if float(np.max(np.abs(step))) < _MERGE_TOL:
                break
        r2 = (D @ _exp(M1, delta)).log()
        J2 = _jr_inv(M1, r2) @ _jr(M1, delta)
        H = L1 + J2.T @ L2 @ J2
        Ji = _jr_inv(M1, delta)
        L = Ji.T @ H @ Ji
        L = 0.5 * (L + L.T)
        return UncertainTransform.from_information(M1 @ _exp(M1, delta), L)

    # -- statistics ---------------------------------------------------------------------
    def sample(self, n: int, rng: Any = None) -> SE2Batch | SE3Batch:
        """``n`` poses ``mean Exp(xi_k)``, ``xi_k ~ N(0, cov)`` as an SE2Batch / SE3Batch.

        ``rng``: a ``numpy.random.Generator``, an int seed, or None (fresh entropy).
        """
        n = int(n)
        if n < 0:
            raise ValueError(f"n: number of samples must be >= 0, got {n}")
        if self._cov is None:
            raise ValueError("sample: a partial transform (unknown axes) cannot be sampled")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        xi = rng.standard_normal((n, self.dof)) @ _prop.sqrt_psd(self._cov).T
        m = self._mean
        if isinstance(m, SE2):
            return SE2Batch.unchecked(_se2.compose(m.to_array(), _se2.exp(xi)))
        R, t = _se3.exp(xi)
        return SE3Batch.unchecked(*_se3.compose(m.rotation, m.translation, R, t))

    def mahalanobis(self, pose: SE2 | SE3, squared: bool = False) -> float:
        """Mahalanobis distance of ``pose`` from this distribution, ``r = Log(mean^-1 pose)``,
        ``d^2 = r^T information r`` (``squared=True`` returns ``d^2``). For a partial
        transform the unknown axes do not count; along a perfectly known axis (zero
        variance) any offset gives ``inf``."""
        if type(pose) is not type(self._mean):
            raise ValueError(
                f"pose: expected {type(self._mean).__name__}, got {type(pose).__name__}"
            )
        r = cast(Any, self._mean).between(pose).log()  # same group, checked above
        if self._cov is None:
            d2 = float(r @ self._info @ r)
        else:
            w, U, N = _split_rank(self._cov)
            y = U.T @ r
            d2 = float(np.sum(y * y / w))
            if N.shape[1] and float(np.max(np.abs(N.T @ r))) > 1e-12 * (1.0 + np.abs(r).max()):
                d2 = math.inf
        d2 = max(d2, 0.0)
        return d2 if squared else math.sqrt(d2)

    def __repr__(self) -> str:
        if self._cov is None:
            k = self.unknown_basis.shape[1]
            return f"UncertainTransform({self._mean!r}, partial: {k} unknown axis/axes)"
        sd = np.sqrt(np.clip(np.diag(self._cov), 0.0, None))
        return f"UncertainTransform({self._mean!r}, std={np.array2string(sd, precision=4)})"


_VALIDATE_CHUNK = 65536


def _check_covs_chunked(name: str, covs: np.ndarray, dim: int) -> None:
    """check_covariance on (N, dim, dim) in chunks (bounded temporary memory)."""
    n = covs.shape[0]
    for s in range(0, n, _VALIDATE_CHUNK):
        try:
            check_covariance(name, covs[s : s + _VALIDATE_CHUNK], dim)
        except ValueError as exc:
            raise ValueError(f"{exc} [batch rows {s} and after]") from None


class UncertainTransformBatch:
    """N independent uncertain transforms: means as an SE2Batch / SE3Batch, covariances
    (N, dof, dof), same convention as :class:`UncertainTransform` (right perturbation,
    translation first). Full covariances only (no partial information).

    ``UncertainTransformBatch(means, covs)`` validates ``covs`` (in chunks, so the
    temporary memory stays small) and keeps a reference to a float64 C-contiguous ``covs``
    without copying it: do not modify the array afterwards. Compounding is vectorized to
    first order (no Python loop over N); :meth:`inverse` is exact.
    """

    __slots__ = ("_covs", "_means")

    def __init__(self, means: SE2Batch | SE3Batch, covs: Any) -> None:
        if not isinstance(means, SE2Batch | SE3Batch):
            raise ValueError(f"means: expected an SE2Batch or SE3Batch, got {type(means).__name__}")
        d = means.dof
        C = np.asarray(covs, dtype=np.float64)
        if C.ndim != 3 or C.shape[1:] != (d, d) or C.shape[0] != len(means):
            raise ValueError(f"covs: expected shape ({len(means)}, {d}, {d}), got {C.shape}")
        C = np.ascontiguousarray(C)
        _check_covs_chunked("covs", C, d)
        self._means = means
        self._covs = C

    @classmethod
    def unchecked(cls, means: SE2Batch | SE3Batch, covs: np.ndarray) -> UncertainTransformBatch:
        obj = object.__new__(cls)
        obj._means = means
        obj._covs = covs
        return obj

    @classmethod
    def from_list(cls, items: list[UncertainTransform]) -> UncertainTransformBatch:
        """Stack full-covariance UncertainTransforms of one group."""
        if not items:
            raise ValueError("items: need at least one UncertainTransform")
        for i, it in enumerate(items):
            if not isinstance(it, UncertainTransform) or it.is_partial:
                raise ValueError(f"items[{i}]: expected a full-covariance UncertainTransform")
            if type(it.mean) is not type(items[0].mean):
                raise ValueError(f"items[{i}]: group mismatch")
        B: Any = SE2Batch if type(items[0].mean) is SE2 else SE3Batch
        means = B.from_list([it.mean for it in items])
        return cls.unchecked(means, np.array([it.cov for it in items]))

    # -- access -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._means)

    @property
    def dof(self) -> int:
        return self._means.dof

    @property
    def means(self) -> SE2Batch | SE3Batch:
        return self._means

    @property
    def covs(self) -> np.ndarray:
        """(N, dof, dof) covariances (the stored array; do not modify)."""
        return self._covs

    @overload
    def __getitem__(self, idx: int | np.integer) -> UncertainTransform: ...
    @overload
    def __getitem__(self, idx: slice | np.ndarray | list[int]) -> UncertainTransformBatch: ...
    def __getitem__(self, idx: Any) -> UncertainTransform | UncertainTransformBatch:
        if isinstance(idx, int | np.integer):
            C = self._covs[idx].copy()
            C.flags.writeable = False
            return UncertainTransform.unchecked(self._means[idx], C)
        m = self._means[idx]
        return UncertainTransformBatch.unchecked(m, self._covs[idx].reshape(len(m), self.dof, -1))

    def to_list(self) -> list[UncertainTransform]:
        return [self[i] for i in range(len(self))]

    # -- operations ---------------------------------------------------------------------
    def _pair(self, other: Any):
        if isinstance(other, UncertainTransform):
            if other.is_partial:
                raise ValueError("other: batch compounding needs full covariances")
            if type(other.mean) is not (SE2 if isinstance(self._means, SE2Batch) else SE3):
                raise ValueError("other: group mismatch")
            n = len(self)
            if isinstance(self._means, SE2Batch):
                mp = np.broadcast_to(cast(SE2, other.mean).to_array(), (n, 3))
                return mp, np.broadcast_to(other.cov, (n, 3, 3))
            Rm = np.broadcast_to(other.mean.rotation, (n, 3, 3))
            tm = np.broadcast_to(other.mean.translation, (n, 3))
            return (Rm, tm), np.broadcast_to(other.cov, (n, 6, 6))
        if not isinstance(other, UncertainTransformBatch):
            raise ValueError(
                f"other: expected an UncertainTransformBatch or UncertainTransform, "
                f"got {type(other).__name__}"
            )
        if type(other._means) is not type(self._means):
            raise ValueError("other: group mismatch")
        if len(other) != len(self):
            raise ValueError(f"other: batch length {len(other)} != {len(self)}")
        if isinstance(self._means, SE2Batch):
            return cast(SE2Batch, other._means).to_array(), other._covs
        return (other._means.rotation, other._means.translation), other._covs

    def compound(self, other: Any, method: Method = "default") -> UncertainTransformBatch:
        """Element-wise ``self[i] o other[i]`` (an UncertainTransform broadcasts), to first
        order: ``C = Ad(M2^-1) C1 Ad(M2^-1)^T + C2``; ``"default"`` is ``"first_order"``,
        the one batched method. Other methods: compound single transforms
        (``UncertainTransform.compound``). Cost: O(N) numpy passes, chunked."""
        if method not in ("first_order", "default"):
            _prop.check_method(method)
            raise ValueError(
                f"method: batches compound with 'first_order' only (got {method!r}); use "
                "UncertainTransform.compound for the other methods"
            )
        m2, C2 = self._pair(other)
        if isinstance(self._means, SE2Batch):
            P, C = _prop.first_order_batch_se2(self._means.to_array(), self._covs, m2, C2)
            return UncertainTransformBatch.unchecked(SE2Batch.unchecked(P), C)
        R1, t1 = self._means.rotation, self._means.translation
        R, t, C = _prop.first_order_batch_se3(R1, t1, self._covs, m2[0], m2[1], C2)
        return UncertainTransformBatch.unchecked(SE3Batch.unchecked(R, t), C)

    def __matmul__(self, other: Any) -> UncertainTransformBatch:
        """``a @ b`` is ``a.compound(b)``: the default method, first order for batches."""
        if not isinstance(other, UncertainTransform | UncertainTransformBatch):
            return NotImplemented
        return self.compound(other)

    def __rmatmul__(self, other: Any) -> UncertainTransformBatch:
        """``u @ batch`` for a single UncertainTransform ``u``: element-wise ``u o batch[i]``
        with the default method of batches (first order)."""
        if not isinstance(other, UncertainTransform):
            return NotImplemented
        single_means, single_covs = self._pair(other)
        if isinstance(self._means, SE2Batch):
            P, C = _prop.first_order_batch_se2(
                single_means, single_covs, self._means.to_array(), self._covs
            )
            return UncertainTransformBatch.unchecked(SE2Batch.unchecked(P), C)
        R, t, C = _prop.first_order_batch_se3(
            single_means[0],
            single_means[1],
            single_covs,
            self._means.rotation,
            self._means.translation,
            self._covs,
        )
        return UncertainTransformBatch.unchecked(SE3Batch.unchecked(R, t), C)

    def inverse(self) -> UncertainTransformBatch:
        """Exact element-wise inverse: covariances ``Ad(M) C Ad(M)^T``."""
        Ad = self._means.adjoint()
        C = np.matmul(np.matmul(Ad, self._covs), np.swapaxes(Ad, 1, 2))
        return UncertainTransformBatch.unchecked(self._means.inverse(), C)

    def __repr__(self) -> str:
        return f"UncertainTransformBatch({type(self._means).__name__}, n={len(self)})"
