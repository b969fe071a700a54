"""Numeric helpers shared by the geometry tests (test_so3, test_se2, test_se3)."""

from __future__ import annotations

from typing import Any

import numpy as np


def assert_close(actual, desired, atol: float = 1e-12) -> None:
    """Absolute-tolerance comparison (no hidden relative slack)."""
    np.testing.assert_allclose(actual, desired, rtol=0, atol=atol)


def numeric_jacobian(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central differences of f: R^n -> R^m at x0, as an (m, n) matrix."""
    x0 = np.asarray(x0, dtype=float)
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = eps
        cols.append((np.asarray(f(x0 + e)) - np.asarray(f(x0 - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by its Taylor series (fine for the small norms used here)."""
    term, acc = np.eye(m.shape[0]), np.eye(m.shape[0])
    for k in range(1, 60):
        term = term @ m / k
        acc = acc + term
    return acc


def right_minus(a: Any, b: Any) -> np.ndarray:
    """a (-) b = Log(b^-1 a): the right-perturbation difference (SE2 or SE3), the library's."""
    return a.minus(b)


def assert_batch_matches_singles(a: Any, b: Any, atol: float = 1e-13) -> None:
    """Batch operations equal the single-pose ones element-wise: ``a @ b``, ``a.inverse()``,
    ``a.between(b)``, ``a.log()`` and ``a.adjoint()`` (SE2Batch or SE3Batch)."""
    ab, ainv, betw, alog, aad = a @ b, a.inverse(), a.between(b), a.log(), a.adjoint()
    for i in range(len(a)):
        ai, bi = a[i], b[i]
        assert ab[i].is_close(ai @ bi, atol=atol)
        assert ainv[i].is_close(ai.inverse(), atol=atol)
        assert betw[i].is_close(ai.between(bi), atol=atol)
        assert_close(alog[i], ai.log(), atol=atol)
        assert_close(aad[i], ai.adjoint(), atol=atol)
