"""Conversions between :class:`~orasis_uncertainty.UncertainTransform` and the dense store's
arrays: parsing a relation (mean matrix, kind, residual information) and building the
``UncertainTransform`` a query returns, with the SE(2) scalar fast paths of both.

Conventions as the store's: right perturbation ``D = mean . Exp(xi)``, tangent translation
first; a position-only relation has zero information on the rotation block.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf  # type: ignore[import-untyped]
from scipy.linalg.lapack import dtrtri as _trtri

from orasis_uncertainty.geometry import se2_arrays
from orasis_uncertainty.geometry.se2 import SE2 as _SE2
from orasis_uncertainty.geometry.se3 import SE3 as _SE3
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "CLEAR_RTOL",
    "ZERO_INFO_RTOL",
    "clearly_full_rank",
    "parse_relation",
    "parse_se2",
    "parse_se3",
    "parse_se3_many",
    "relation_result",
    "relation_se2",
    "ut_cov",
    "ut_from",
    "ut_info",
    "ut_internal",
    "ut_parts",
]

#: Rotation information at or below this (relative to the translation block) is "absent":
#: the relation is position-only.
ZERO_INFO_RTOL = 1e-12


def parse_relation(relation: Any, what: str, store_dim: int | None, fast: bool = True):
    """(dim, Z, kind, residual information, residual covariance or None) of an
    UncertainTransform entering a store of dimension ``store_dim`` (None: not set yet).

    The covariance is returned only where it is exact and cheap: the relation's own
    covariance for a full relation whose information is clearly full rank, or the inverse
    of a position-only block (2D). SE(2) relations take a scalar path with the same
    decisions as the general one (it falls back to it near every decision boundary)."""
    if not isinstance(relation, UncertainTransform):
        raise ValueError(f"{what}: expected an UncertainTransform, got {type(relation).__name__}")
    if fast and type(relation._mean) is _SE2 and store_dim != 3:
        fast = parse_se2(relation)
        if fast is not None:
            return fast
    elif fast and type(relation._mean) is _SE3 and store_dim != 2:
        fast = parse_se3(relation)
        if fast is not None:
            return fast
    dim, Z, info = ut_parts(relation)
    if store_dim is not None and dim != store_dim:
        raise ValueError(
            f"{what}: an SE({dim}) relation cannot enter an SE({store_dim}) store "
            "(mismatched dimensions)"
        )
    if not np.isfinite(Z).all():
        raise ValueError(f"{what}: the mean contains non-finite values")
    if not np.isfinite(info).all():
        raise ValueError(f"{what}: the covariance/information contains non-finite values")
    scale = float(np.abs(info).max())
    if scale == 0.0:
        raise ValueError(f"{what}: the relation carries no information (zero information)")
    if float(np.abs(info[dim:, :]).max()) <= ZERO_INFO_RTOL * scale:
        tt = info[:dim, :dim]
        if dim == 2:  # smallest eigenvalue of a symmetric 2x2, closed form
            a, b, c = float(tt[0, 0]), float(tt[0, 1]), float(tt[1, 1])
            w0 = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
        else:
            w0 = float(np.linalg.eigvalsh(tt)[0])
        if w0 <= ZERO_INFO_RTOL * scale:
            raise ValueError(
                f"{what}: position information of rank < {dim} without rotation "
                "information is not supported"
            )
        return dim, Z, "point", tt.copy(), None
    if dim == 3 and relation._cov is not None and clearly_full_rank(info, relation._cov):
        return dim, Z, "full", info.copy(), relation._cov
    w = np.linalg.eigvalsh(info)
    kind = "full" if w[0] > ZERO_INFO_RTOL * float(w[-1]) else "partial"
    return dim, Z, kind, info.copy(), None


def relation_result(dim: int, g: pg.Group, Tab: np.ndarray, C: np.ndarray, point_b: bool):
    """The UncertainTransform ``relation`` returns for mean ``Tab`` and right-perturbation
    covariance ``C`` of the relative pose: full, or for a position-only child b the
    information of its position (``inv(R C_t R^T)``, zero on the rotation, identity
    rotation)."""
    if not point_b:
        return ut_internal(dim, Tab, C)
    d = g.dim
    R = Tab[:d, :d]
    Ct = R @ C[:d, :d] @ R.T
    Lt = np.linalg.inv(Ct)
    info = np.zeros((g.dof, g.dof))
    info[:d, :d] = Lt
    info[:d, :d] += Lt.T
    info[:d, :d] *= 0.5
    T = np.eye(g.n)
    T[:d, d] = Tab[:d, d]
    return ut_internal(dim, T, info=info)


def ut_parts(ut: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """(dim, homogeneous mean, right-perturbation information) of an UncertainTransform."""
    mean = ut.mean
    M = np.asarray(mean.matrix(), dtype=np.float64)
    dim = M.shape[0] - 1
    info = ut_info(ut)
    return dim, M, info


#: ``clearly_full_rank`` accepts an eigenvalue ratio bound above this (the rank decision
#: itself is at ``ZERO_INFO_RTOL``; the margin makes round-off irrelevant to it).
CLEAR_RTOL = 1e-6


def clearly_full_rank(info: np.ndarray, cov: np.ndarray | None = None) -> bool:
    """True if the SPD ``info`` certainly has eigenvalue ratio min/max >= ``CLEAR_RTOL``.

    With eigenvalues l_1 <= ... <= l_k: det <= l_1 l_k^(k-1), and l_k <= the largest
    absolute row sum (Gershgorin), so l_1 / l_k >= det / l_k^k >= det / rowsum^k. Given
    ``cov = info^-1`` as well, also l_1 / l_k = 1 / (|info|_2 |cov|_2), at least 1 / (|info|_F
    |cov|_F) and 1 / (rowsum(info) rowsum(cov)) (within a factor k of the truth for nearly
    diagonal matrices of any anisotropy). This decides "full" (the kind the
    eigen-decomposition would give) without one; otherwise the caller decides with one."""
    if cov is not None and _frobenius_bound(info, cov):
        return True
    top = _max_row_sum(info)
    if not top > 0.0:
        return False
    if cov is not None and top * _max_row_sum(cov) * CLEAR_RTOL <= 1.0:
        return True
    return float(np.linalg.det(info)) > CLEAR_RTOL * top ** info.shape[0]


def _frobenius_bound(info: np.ndarray, cov: np.ndarray) -> bool:
    """True if ``|info|_F |cov|_F <= 1 / CLEAR_RTOL`` (False for anything not finite)."""
    return bool(float(np.vdot(info, info)) * float(np.vdot(cov, cov)) * CLEAR_RTOL**2 <= 1.0)


def _max_row_sum(A: np.ndarray) -> float:
    """The largest absolute row sum of a small matrix (its infinity norm), NaN-propagating."""
    return max(sum(map(abs, row)) for row in A.tolist())


def parse_se2(ut: Any):
    """Scalar version of ``parse_relation`` for an SE(2) relation, or None to use the
    general path (a boundary case, or an input the general path must judge: it raises the
    errors). Same decisions; values equal to round-off (the 3x3 Cholesky and inverse
    written out)."""
    m = ut._mean
    x, y, t = m._x, m._y, m._t
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(t)):
        return None
    c, s = math.cos(t), math.sin(t)
    Z = np.array([c, -s, x, s, c, y, 0.0, 0.0, 1.0]).reshape(3, 3)
    C = ut._cov
    if C is None:  # information form: position-only (or partial, general path)
        (l00, l01, l02), (l10, l11, l12), (l20, l21, l22) = ut._info.tolist()
        vals = (l00, l01, l02, l10, l11, l12, l20, l21, l22)
        if not all(map(math.isfinite, vals)):
            return None
        scale = max(map(abs, vals))
        if scale == 0.0 or max(abs(l20), abs(l21), abs(l22)) > ZERO_INFO_RTOL * scale:
            return None
        w0 = 0.5 * (l00 + l11) - math.hypot(0.5 * (l00 - l11), l01)
        if not w0 > 2.0 * ZERO_INFO_RTOL * scale:
            return None
        # residual covariance of the whitening the general path would use (its Cholesky
        # reads the lower triangle): inverse of [[l00, l10], [l10, l11]]
        det = l00 * l11 - l10 * l10
        if not det > 0.0:
            return None
        tt = np.array([l00, l01, l10, l11]).reshape(2, 2)
        R = np.array([l11 / det, -l10 / det, -l10 / det, l00 / det]).reshape(2, 2)
        return 2, Z, "point", tt, R
    (c00, _c01, _c02), (c10, c11, _c12), (c20, c21, c22) = C.tolist()
    # Cholesky C = L L^T (lower triangle, as LAPACK's), pivots well away from zero
    if not c00 > 0.0:
        return None
    L00 = math.sqrt(c00)
    L10 = c10 / L00
    L20 = c20 / L00
    p11 = c11 - L10 * L10
    if not p11 > 1e-8 * c11:
        return None
    L11 = math.sqrt(p11)
    L21 = (c21 - L20 * L10) / L11
    p22 = c22 - L20 * L20 - L21 * L21
    if not p22 > 1e-8 * c22:
        return None
    L22 = math.sqrt(p22)
    # info = L^-T L^-1
    i00, i11, i22 = 1.0 / L00, 1.0 / L11, 1.0 / L22
    i10 = -L10 * i00 * i11
    i21 = -L21 * i11 * i22
    i20 = -(L20 * i00 + L21 * i10) * i22
    f00 = i00 * i00 + i10 * i10 + i20 * i20
    f01 = i10 * i11 + i20 * i21
    f02 = i20 * i22
    f11 = i11 * i11 + i21 * i21
    f12 = i21 * i22
    f22 = i22 * i22
    if not all(map(math.isfinite, (f00, f01, f02, f11, f12, f22))):
        return None
    # clearly full rank (see clearly_full_rank): then the rotation row is not ~0 either
    a01, a02, a12 = abs(f01), abs(f02), abs(f12)
    top = max(f00 + a01 + a02, a01 + f11 + a12, a02 + a12 + f22)
    if not (i00 * i11 * i22) ** 2 > CLEAR_RTOL * top**3:
        return None  # not clearly full rank: the general path decides
    info = np.array([f00, f01, f02, f01, f11, f12, f02, f12, f22]).reshape(3, 3)
    return 2, Z, "full", info, C


def parse_se3(ut: Any):
    """``parse_relation`` of an SE(3) relation given by a covariance (the same results), or
    None to use the general path (information form, a singular covariance, anything not
    finite, no rotation information: the general path judges and raises). The same
    information (``ut_info``'s arithmetic), kind and covariance, with fewer checks: the
    covariance is finite, symmetric and PSD by construction of the UncertainTransform. A
    clearly full-rank information (``clearly_full_rank``: its norm bound, or its determinant
    bound read off the Cholesky factor of the covariance, ``det(info) = prod(diag L)^-2``,
    with a margin of 2 for the round-off of either determinant) has a rotation block far
    from zero, so the relation is not position-only; otherwise the general path's tests
    run here."""
    C = ut._cov
    if C is None:
        return None
    mean = ut._mean
    tx, ty, tz = mean._t.tolist()
    if not math.isfinite(tx + ty + tz):
        return None
    got = cov_information(C)
    if got is None:
        return None
    L, info = got
    (r0, r1, r2), (r3, r4, r5), (r6, r7, r8) = mean._R.tolist()
    Z = np.array([r0, r1, r2, tx, r3, r4, r5, ty, r6, r7, r8, tz, 0.0, 0.0, 0.0, 1.0])
    Z = Z.reshape(4, 4)
    if _frobenius_bound(info, C):  # clearly full rank (info finite, nonzero)
        return 3, Z, "full", info, C
    top = _max_row_sum(info)
    if not (math.isfinite(top) and top > 0.0):
        return None
    if top * _max_row_sum(C) * CLEAR_RTOL <= 1.0:  # clearly full rank, the row-sum bound
        return 3, Z, "full", info, C
    det_inv = float(L.diagonal().prod()) ** 2  # 1 / det(info)
    if 2.0 * CLEAR_RTOL * top**6 * det_inv < 1.0 or clearly_full_rank(info, C):
        return 3, Z, "full", info, C
    scale = float(np.abs(info).max())
    if float(np.abs(info[3:, :]).max()) <= ZERO_INFO_RTOL * scale:
        return None  # position-only, or refused: the general path
    w = np.linalg.eigvalsh(info)
    return 3, Z, "full" if w[0] > ZERO_INFO_RTOL * float(w[-1]) else "partial", info, None


def parse_se3_many(relations: list[Any]) -> list[Any]:
    """:func:`parse_se3` of many relations at once: per relation its result, or None where
    the single-relation parser is to judge (anything but an UncertainTransform of SE(3)
    given by a covariance clearly full rank by the norm bound, or a stack with a singular
    covariance). The same arithmetic per relation (stacked Cholesky, inverse and product:
    LAPACK per matrix)."""
    out: list[Any] = [None] * len(relations)
    idx = [
        k
        for k, rel in enumerate(relations)
        if type(rel) is UncertainTransform and type(rel._mean) is _SE3 and rel._cov is not None
    ]
    if not idx:
        return out
    C = np.stack([relations[k]._cov for k in idx])
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return out
    Linv = np.linalg.inv(L)
    info = np.swapaxes(Linv, 1, 2) @ Linv
    Z = np.zeros((len(idx), 4, 4))
    Z[:, :3, :3] = np.stack([relations[k]._mean._R for k in idx])
    Z[:, :3, 3] = np.stack([relations[k]._mean._t for k in idx])
    Z[:, 3, 3] = 1.0
    top = np.abs(info).sum(axis=2).max(axis=1)
    top_c = np.abs(C).sum(axis=2).max(axis=1)
    ok = np.isfinite(top) & (top > 0.0) & np.isfinite(Z).all(axis=(1, 2))
    fro = np.array([_frobenius_bound(a, c) for a, c in zip(info, C, strict=True)], dtype=bool)
    ok &= fro | (top * top_c * CLEAR_RTOL <= 1.0)
    for j in np.flatnonzero(ok).tolist():
        k = idx[j]
        out[k] = (3, Z[j], "full", info[j], relations[k]._cov)
    return out


def cov_information(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(L, info)`` of a symmetric covariance: its lower Cholesky factor (``cov = L L^T``)
    and the information ``L^-T L^-1``, by LAPACK's ``potrf`` and triangular inverse called
    directly (no numpy.linalg wrapping: a few microseconds for 6 x 6); None if ``cov`` is not
    positive definite (a pivot not > 0, or not finite)."""
    L, fail = _potrf(cov, lower=1, clean=1)
    if fail:
        return None
    Linv, fail = _trtri(L, lower=1)
    if fail:
        return None
    return L, Linv.T @ Linv


def ut_info(ut: Any) -> np.ndarray:
    """The right-perturbation information of an UncertainTransform (its own for an
    information-form one, else :func:`cov_information`'s; ValueError if the covariance is
    singular)."""
    if getattr(ut, "is_partial", False):
        return np.array(ut.information, dtype=np.float64)
    got = cov_information(np.asarray(ut.cov, dtype=np.float64))
    if got is None:
        raise ValueError(
            "relation: the covariance is singular; give partial relations in information form"
        )
    return got[1]


def ut_cov(ut: Any) -> np.ndarray:
    return np.asarray(ut.cov, dtype=np.float64)


def relation_se2(comp: pg.Component, sa: int, sb: int):
    """``relation`` for SE(2) in float arithmetic: mean T_a^-1 T_b and covariance
    J [S_aa S_ab; S_ba S_bb] J^T, J = [-Ad(T_ab^-1), I] (as Component.relative); for a point
    child the information of its position, inv(R C_t R^T), zero on the rotation (None if
    that covariance is not positive definite: the general code handles it)."""
    mean, A, (r00, r10, tx, ty) = se2_relative(comp.T[sa], comp.T[sb])
    J = np.hstack((-A, _EYE3))
    idx = pg.index_pair(3 * sa, 3 * sb, 3)
    Pj = comp._cov_block(idx)  # (pending filter updates included, not applied)
    C = J @ Pj @ J.T
    if not comp.point[sb]:
        C += C.T
        C *= 0.5
        return ut_internal(2, None, C, mean=mean)
    return se2_point_result(C, r00, r10, tx, ty)


_EYE3 = np.eye(3)


def se2_relative(Ta: np.ndarray, Tb: np.ndarray) -> tuple[Any, np.ndarray, tuple[float, ...]]:
    """``(mean, A, (c, s, tx, ty))`` of the SE(2) relation ``T_a^-1 T_b`` in float
    arithmetic: its mean (an SE2), ``A = Ad(T_ab^-1)`` (3, 3) and the first column (c, s) of
    its rotation with its translation, for :func:`se2_point_result`."""
    a0, a1, _ = Ta.tolist()
    b0, b1, _ = Tb.tolist()
    r00, r01, tx, r10, r11, ty = se2_arrays.between_entries((*a0, *a1), (*b0, *b1))
    th = math.atan2(r10, r00)
    mean = _SE2.unchecked(tx, ty, math.pi if th == -math.pi else th)
    mx = -(r00 * tx + r10 * ty)
    my = -(r01 * tx + r11 * ty)
    A = np.array([r00, -r01, my, r01, r00, -mx, 0.0, 0.0, 1.0]).reshape(3, 3)
    return mean, A, (r00, r10, tx, ty)


def se2_point_result(C: np.ndarray, c: float, s: float, tx: float, ty: float):
    """The position-only relation to a point at ``(tx, ty)`` whose relative pose has the
    right-perturbation covariance C (3, 3) and rotation first column (c, s): the information
    of the position, ``inv(R C_t R^T)``, zero on the rotation (None if that covariance is not
    positive definite)."""
    (c00, c01, _), (c10, c11, _), _ = C.tolist()
    b = 0.5 * (c01 + c10)
    cs = c * s
    v00 = c00 * c * c - 2.0 * b * cs + c11 * s * s
    v01 = (c00 - c11) * cs + b * (c * c - s * s)
    v11 = c00 * s * s + 2.0 * b * cs + c11 * c * c
    det = v00 * v11 - v01 * v01
    if not det > 0.0:
        return None
    info = np.array([v11 / det, -v01 / det, 0.0, -v01 / det, v00 / det, 0.0, 0.0, 0.0, 0.0])
    return ut_internal(2, None, info=info.reshape(3, 3), mean=_SE2.unchecked(tx, ty, 0.0))


def ut_internal(
    dim: int, T: np.ndarray | None, cov: np.ndarray | None = None, info=None, mean=None
):
    """UncertainTransform of a store result, through the unchecked constructors: T is a
    homogeneous matrix with an orthonormal rotation (the store keeps them so), ``cov`` a
    symmetric PSD covariance or ``info`` a symmetric PSD information matrix (ownership of
    the arrays passes to the result)."""
    if mean is None:
        assert T is not None  # the matrix when no mean is given
        if dim == 2:
            th = math.atan2(T[1, 0], T[0, 0])
            mean = _SE2.unchecked(float(T[0, 2]), float(T[1, 2]), math.pi if th == -math.pi else th)
        else:
            mean = _SE3.unchecked(T[:3, :3].copy(), T[:3, 3].copy())
    if info is not None:
        return UncertainTransform.unchecked(mean, None, info)
    return UncertainTransform.unchecked(mean, cov)


def ut_from(dim: int, T: np.ndarray, cov: np.ndarray | None = None, info=None):
    from orasis_uncertainty.geometry import se2, se3
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
    if info is not None:
        return UncertainTransform.from_information(mean, info)
    return UncertainTransform(mean, cov)
