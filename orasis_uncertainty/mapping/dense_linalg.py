"""Dense linear algebra of the pose graph: thin products, SPD solves and inverses.

``thin_product`` picks BLAS or einsum by size (see there); ``spd_solve`` / ``spd_inverse``
raise a ValueError naming a singular pose graph (a frame the relations do not determine).
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["inv_small", "spd_inverse", "spd_solve", "thin_product"]


def inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a small SPD matrix (closed form for 1x1 and 2x2)."""
    k = S.shape[0]
    if k == 2:
        a, b, c, d = S.ravel().tolist()
        det = a * d - b * c
        return np.array([d / det, -b / det, -c / det, a / det]).reshape(2, 2)
    if k == 1:
        return 1.0 / S
    return np.linalg.inv(S)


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


def spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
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


def spd_inverse(H: np.ndarray) -> np.ndarray:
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
