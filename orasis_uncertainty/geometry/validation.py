"""Input validation shared by the public constructors.

Every check raises ``ValueError`` (a wrong shape: its subclass ``DimensionError``) whose
message starts with the argument's name and says what is wrong (non-finite entries, wrong
shape, asymmetry, a negative eigenvalue, a non-orthonormal rotation, an unnormalized
quaternion). Nothing is repaired silently: an unnormalized quaternion or a slightly
non-symmetric covariance is rejected, not fixed.

All checks accept stacked inputs (any leading batch shape) and report the first offending
batch index, so they double as the vectorized variants for batches.  Internal hot paths
(results of group operations) skip validation; only data coming from users is checked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import EllipsisType

import numpy as np

from orasis_uncertainty.errors import DimensionError

__all__ = [
    "as_float_array",
    "check_covariance",
    "check_finite",
    "check_quaternion",
    "check_rotation",
    "check_shape",
]

#: Orthonormality tolerance of :func:`check_rotation` (max |R^T R - I|).
ROTATION_TOL = 1e-6
#: Tolerance on | |q| - 1 | of :func:`check_quaternion`.
QUATERNION_TOL = 1e-3
_EYE = {2: np.eye(2), 3: np.eye(3)}


def _where(bad: np.ndarray) -> str:
    """Describe the first offending batch index of a boolean array (empty for scalars)."""
    if bad.ndim == 0:
        return ""
    idx = np.argwhere(bad)[0]
    return f" (first at batch index {tuple(int(i) for i in idx)}, {int(bad.sum())} in all)"


def as_float_array(name: str, value: object) -> np.ndarray:
    """Convert ``value`` to a float64 ndarray, raising ValueError naming ``name`` if impossible."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be converted to a float array ({exc})") from None
    return arr


def check_finite(name: str, array: object) -> np.ndarray:
    """Return ``array`` as float64; raise ValueError if any entry is NaN or infinite."""
    arr = as_float_array(name, array)
    if not np.isfinite(arr).all():
        n_bad = int(arr.size - np.isfinite(arr).sum())
        raise ValueError(f"{name}: contains {n_bad} non-finite value(s) (NaN or inf)")
    return arr


def check_shape(name: str, array: object, shape: Sequence[int | EllipsisType | None]) -> np.ndarray:
    """Return ``array`` as float64; raise DimensionError (a ValueError) unless its shape
    matches ``shape``.

    ``None`` in ``shape`` matches any length; a leading ``...`` (Ellipsis) matches any
    number of leading batch dimensions, e.g. ``(..., 3, 3)``.
    """
    arr = as_float_array(name, array)
    spec = tuple(shape)
    if spec and spec[0] is Ellipsis:
        tail = spec[1:]
        ok = arr.ndim >= len(tail) and all(
            s is None or s == d
            for s, d in zip(tail, arr.shape[arr.ndim - len(tail) :], strict=False)
        )
    else:
        ok = arr.ndim == len(spec) and all(
            s is None or s == d for s, d in zip(spec, arr.shape, strict=False)
        )
    if not ok:
        want = "(" + ", ".join(
            "..." if s is Ellipsis else ("N" if s is None else str(s)) for s in spec
        )
        want += ",)" if len(spec) == 1 else ")"
        raise DimensionError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def _check_one_covariance(
    name: str, arr: np.ndarray, sym_rtol: float, psd_rtol: float, atol: float
) -> np.ndarray:
    """Single-matrix version of :func:`check_covariance` (same rules, fewer numpy calls)."""
    _check_finite_symmetric(name, arr, sym_rtol, atol)
    if arr.size:
        eig = np.linalg.eigvalsh(arr)
        _check_smallest_eigenvalue(name, float(eig[0]), float(eig[-1]), psd_rtol, atol)
    return arr


def _check_finite_symmetric(name: str, arr: np.ndarray, sym_rtol: float, atol: float) -> None:
    """One matrix: finite, and ``|C - C^T| <= sym_rtol * max|C| + atol``; else ValueError."""
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: covariance contains non-finite values")
    scale = float(np.abs(arr).max()) if arr.size else 0.0
    asym = float(np.abs(arr - arr.T).max()) if arr.size else 0.0
    if asym > sym_rtol * scale + atol:
        raise ValueError(f"{name}: covariance is not symmetric (max |C - C^T| = {asym:.3g})")


def _check_smallest_eigenvalue(
    name: str, lo: float, hi: float, psd_rtol: float, atol: float
) -> None:
    """The positive semi-definite rule on the extreme eigenvalues ``lo <= hi``."""
    if lo < -(psd_rtol * max(-lo, hi) + atol):
        raise ValueError(
            f"{name}: covariance is not positive semi-definite (smallest eigenvalue {lo:.3g})"
        )


def check_covariance(
    name: str,
    cov: object,
    dim: int,
    *,
    sym_rtol: float = 1e-9,
    psd_rtol: float = 1e-9,
    atol: float = 1e-12,
) -> np.ndarray:
    """Validate a covariance (or a stack of them, shape ``(..., dim, dim)``) and return it.

    Requirements: finite; symmetric, ``|C - C^T| <= sym_rtol * max|C| + atol``; positive
    semi-definite, smallest eigenvalue (``eigvalsh``) ``>= -(psd_rtol * max|eig| + atol)``.
    The matrix is returned unchanged (not symmetrized, not clipped).
    """
    arr = check_shape(name, cov, (..., dim, dim))
    if arr.ndim == 2:
        return _check_one_covariance(name, arr, sym_rtol, psd_rtol, atol)
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr).all(axis=(-2, -1))
        raise ValueError(f"{name}: covariance contains non-finite values{_where(bad)}")
    scale = np.abs(arr).max(axis=(-2, -1))
    asym = np.abs(arr - np.swapaxes(arr, -1, -2)).max(axis=(-2, -1))
    bad = asym > sym_rtol * scale + atol
    if bad.any():
        worst = float(np.max(asym))
        raise ValueError(
            f"{name}: covariance is not symmetric (max |C - C^T| = {worst:.3g}){_where(bad)}"
        )
    eig = np.linalg.eigvalsh(arr)
    lo = eig[..., 0]
    bad = lo < -(psd_rtol * np.abs(eig).max(axis=-1) + atol)
    if bad.any():
        raise ValueError(
            f"{name}: covariance is not positive semi-definite "
            f"(smallest eigenvalue {float(np.min(lo)):.3g}){_where(bad)}"
        )
    return arr


def _exactly_symmetric(cov: np.ndarray, dim: int) -> bool:
    """Whether ``cov`` is a float64 ndarray of shape (dim, dim), dim <= 6, finite, exactly
    symmetric and below 1e300 in magnitude (so ``0.5 (C + C^T)`` is C itself, bit for bit);
    scalar code, a fast path of the checks that accept it (False: the full checks decide)."""
    if type(cov) is not np.ndarray or cov.dtype != np.float64 or cov.shape != (dim, dim):
        return False
    if dim > 6:
        return False
    rows = cov.tolist()
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            if not abs(v) < 1e300 or v != rows[j][i]:  # (NaN fails both)
                return False
    return True


def check_covariance_eigh(
    name: str,
    cov: object,
    dim: int,
    *,
    sym_rtol: float = 1e-9,
    psd_rtol: float = 1e-9,
    atol: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`check_covariance` of one ``(dim, dim)`` matrix, with its eigen-decomposition:
    returns ``(C, w, U)``, C as given (not symmetrized) and ``w`` (ascending), ``U`` those of
    its symmetric part ``0.5 (C + C^T)``, whose smallest eigenvalue the positive
    semi-definite rule reads (the same rule and messages; one decomposition serves the
    check and the caller)."""
    arr: np.ndarray
    if isinstance(cov, np.ndarray) and _exactly_symmetric(cov, dim):  # (no temporaries)
        arr = cov
        w, U = np.linalg.eigh(arr)
    else:
        arr = check_shape(name, cov, (dim, dim))
        _check_finite_symmetric(name, arr, sym_rtol, atol)
        w, U = np.linalg.eigh(0.5 * (arr + arr.T))
    if arr.size:
        _check_smallest_eigenvalue(name, float(w[0]), float(w[-1]), psd_rtol, atol)
    return arr, w, U


def check_rotation(name: str, R: object, *, tol: float = ROTATION_TOL) -> np.ndarray:
    """Validate a rotation matrix (2x2 or 3x3, or a stack ``(..., n, n)``) and return it.

    Requirements: finite, ``max |R^T R - I| <= tol`` (default 1e-6) and ``det R = +1``
    (within ``tol``); a reflection is rejected.
    """
    arr = as_float_array(name, R)
    if arr.ndim < 2 or arr.shape[-1] != arr.shape[-2] or arr.shape[-1] not in (2, 3):
        raise ValueError(f"{name}: expected a (..., 3, 3) or (..., 2, 2) rotation, got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr).all(axis=(-2, -1))
        raise ValueError(f"{name}: rotation contains non-finite values{_where(bad)}")
    n = arr.shape[-1]
    if arr.ndim == 2 and n == 2:  # scalar code: the entries of R^T R - I, and det R
        (a, b), (c, d) = arr.tolist()
        err1 = max(abs(a * a + c * c - 1.0), abs(a * b + c * d), abs(b * b + d * d - 1.0))
        if err1 > tol:
            raise ValueError(
                f"{name}: rotation is not orthonormal (max |R^T R - I| = {err1:.3g}, "
                f"tolerance {tol:g})"
            )
        det1 = a * d - b * c
        if abs(det1 - 1.0) > tol:
            raise ValueError(f"{name}: rotation has det {det1:.6g}, expected +1 (a reflection)")
        return arr
    if arr.ndim == 2:
        err1 = float(np.abs(arr.T @ arr - _EYE[n]).max())
        if err1 > tol:
            raise ValueError(
                f"{name}: rotation is not orthonormal (max |R^T R - I| = {err1:.3g}, "
                f"tolerance {tol:g})"
            )
        if n == 3:
            (a, b, c), (d, e, f), (g, h, i) = arr.tolist()
            det1 = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        else:
            (a, b), (c, d) = arr.tolist()
            det1 = a * d - b * c
        if abs(det1 - 1.0) > tol:
            raise ValueError(f"{name}: rotation has det {det1:.6g}, expected +1 (a reflection)")
        return arr
    err = np.abs(np.swapaxes(arr, -1, -2) @ arr - np.eye(n)).max(axis=(-2, -1))
    bad = err > tol
    if bad.any():
        raise ValueError(
            f"{name}: rotation is not orthonormal (max |R^T R - I| = {float(np.max(err)):.3g}, "
            f"tolerance {tol:g}){_where(bad)}"
        )
    det = np.linalg.det(arr)
    bad = np.abs(det - 1.0) > tol
    if bad.any():
        raise ValueError(
            f"{name}: rotation has det {float(det.flat[np.argmax(bad.ravel())]):.6g}, "
            f"expected +1 (a reflection){_where(bad)}"
        )
    return arr


def check_quaternion(name: str, q: object, *, tol: float = QUATERNION_TOL) -> np.ndarray:
    """Validate a quaternion (x, y, z, w) or a stack ``(..., 4)`` and return it unchanged.

    Requirements: finite, nonzero, and ``| |q| - 1 | <= tol`` (default 1e-3). An
    unnormalized quaternion raises; it is never normalized silently.
    """
    arr = check_shape(name, q, (..., 4))
    if arr.ndim == 1:
        x, y, z, w = arr.tolist()
        if not all(math.isfinite(v) for v in (x, y, z, w)):
            raise ValueError(f"{name}: quaternion contains non-finite values")
        n1 = math.sqrt(x * x + y * y + z * z + w * w)
        if n1 == 0.0:
            raise ValueError(f"{name}: quaternion is zero")
        if abs(n1 - 1.0) > tol:
            raise ValueError(
                f"{name}: quaternion is not normalized (|q| = {n1:.6g}, tolerance {tol:g})"
            )
        return arr
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr).all(axis=-1)
        raise ValueError(f"{name}: quaternion contains non-finite values{_where(bad)}")
    norm = np.sqrt(np.sum(arr * arr, axis=-1))
    bad = norm == 0.0
    if bad.any():
        raise ValueError(f"{name}: quaternion is zero{_where(bad)}")
    bad = np.abs(norm - 1.0) > tol
    if bad.any():
        worst = float(norm[bad].flat[0]) if norm.ndim else float(norm)
        raise ValueError(
            f"{name}: quaternion is not normalized (|q| = {worst:.6g}, tolerance {tol:g})"
            f"{_where(bad)}"
        )
    return arr
