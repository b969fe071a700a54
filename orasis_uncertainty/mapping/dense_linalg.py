"""Dense linear algebra of the pose graph: thin products, SPD solves and inverses.

``thin_product`` picks BLAS or einsum by size (see there); ``subtract_low_rank`` rewrites a
covariance by a rank-k update in place (one BLAS call, no temporary); ``spd_solve`` /
``spd_inverse`` raise a ValueError naming a singular pose graph (a frame the relations do not
determine).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
from scipy.linalg.blas import dgemm as _dgemm  # type: ignore[import-untyped]
from scipy.linalg.lapack import dpotrf as _potrf  # type: ignore[import-untyped]
from scipy.linalg.lapack import dpotri as _potri
from scipy.linalg.lapack import dpotrs as _potrs

__all__ = ["inv_small", "spd_inverse", "spd_solve", "subtract_low_rank", "thin_product"]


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


#: How long the answer of :func:`blas_single_thread` is reused [s] (a threadpoolctl query
#: costs 0.4-2 ms: too much per message, negligible once in that period).
_POOL_CHECK_PERIOD = 2.0
_pool_state = [-math.inf, False]  # [monotonic time of the last check, single-threaded]


def blas_single_thread() -> bool:
    """Whether numpy's BLAS runs on one thread: set by the environment before the start
    (``OPENBLAS_NUM_THREADS=1``), or bounded at run time (``orasis_uncertainty.blas``,
    threadpoolctl; checked at most once per ``_POOL_CHECK_PERIOD``)."""
    if _BLAS_SINGLE_THREAD:
        return True
    now = time.monotonic()
    if now - _pool_state[0] < _POOL_CHECK_PERIOD:
        return bool(_pool_state[1])
    try:
        import threadpoolctl

        counts = [
            i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"
        ]
    except Exception:  # threadpoolctl missing or failing: keep the safe choice (einsum)
        counts = []
    _pool_state[0] = now
    _pool_state[1] = bool(counts) and max(counts) == 1
    return bool(_pool_state[1])


def thin_product(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X @ Y for a thin inner dimension ((m, k) @ (k, n), k <= 12).

    Small outputs go through BLAS (single-threaded at these sizes: 2-7x faster than einsum
    for m = n = 156); larger ones through einsum, because OpenBLAS turns multi-threaded
    there and on a shared 2-core machine that is 5-10x slower than einsum's loop
    (measured: m = n = 906, k = 3: 11.6 ms BLAS vs 1.4 ms einsum). With single-threaded
    BLAS (``OPENBLAS_NUM_THREADS=1``, or the pool bounded at run time as every entry point
    does: :func:`blas_single_thread`) BLAS is used at every size (measured: m = n = 306,
    k = 6: 0.04 ms BLAS vs 0.43 ms einsum; m = n = 456, k = 3: 0.12 vs 1.4 ms on a loaded
    machine)."""
    if X.shape[0] * Y.shape[-1] <= _BLAS_MAX_OUTPUT or blas_single_thread():
        return X @ Y
    return np.einsum("ij,jk->ik", X, Y)


def subtract_low_rank(buf: np.ndarray, m: int, X: np.ndarray, Y: np.ndarray) -> None:
    """``buf[:m, :m] -= X @ Y.T`` in place, for X, Y of shape (m, k), k small (a filter
    update's gain times its innovation columns).

    With single-threaded BLAS (see :func:`thin_product`) and ``buf`` a C-contiguous float64
    array, one BLAS ``dgemm`` with beta = 1 on the first m rows of the buffer (its spare
    columns beyond m get a zero update): no (m, m) temporary and one pass over the matrix
    instead of three (measured m = 456, k = 3: 0.12 ms against 0.30 ms for ``P -= X @ Y.T``).
    Otherwise ``thin_product`` and a subtraction. The same values to round-off (the kernel
    adds the product into the matrix as it forms it)."""
    if (
        buf.dtype == np.float64
        and buf.ndim == 2
        and buf.flags.c_contiguous
        and buf.flags.writeable
        and m <= buf.shape[0]
        and (m * m <= _BLAS_MAX_OUTPUT or blas_single_thread())
    ):
        cols = buf.shape[1]
        if cols == m:
            Yp = Y
        else:
            Yp = np.zeros((cols, Y.shape[1]))
            Yp[:m] = Y
        rows = buf[:m].T  # (cols, m), Fortran order: the layout dgemm writes in place
        out = _dgemm(-1.0, Yp, X, beta=1.0, c=rows, trans_b=1, overwrite_c=1)
        if out.ctypes.data != rows.ctypes.data:  # the wrapper had to copy: write it back
            rows[...] = out
        return
    buf[:m, :m] -= thin_product(X, Y.T)


def _singular() -> ValueError:
    return ValueError(
        "the information matrix of the pose graph is singular: some frame is not fully "
        "determined by the relations"
    )


def _lapack_order(H: np.ndarray) -> np.ndarray:
    """The symmetric H as LAPACK reads it best: its transpose (the same matrix, column-major)
    when H is stored row by row, so that the wrapper's column-major copy is a plain copy
    rather than a transposition (0.8 ms less at 456 x 456). The factorization then reads
    H's lower triangle instead of its upper one: the same values for a symmetric H."""
    return H.T if H.ndim == 2 and H.strides[1] == H.itemsize else H


def spd_solve(H: np.ndarray, b: np.ndarray, gil_free: bool = False) -> np.ndarray:
    """Solve H x = b for the SPD information matrix H: one Cholesky (1/3 n^3, LAPACK potrf /
    potrs), or one LU (2/3 n^3) when round-off makes H not numerically positive definite.
    ``gil_free``: always the LU of ``numpy.linalg``, which releases the GIL while it runs
    (scipy's LAPACK wrappers hold it): for solves on a worker thread beside a thread that
    answers messages."""
    if H.size == 0:
        return np.zeros(b.shape)
    info = 1
    if not gil_free:
        c, info = _potrf(_lapack_order(H), lower=False, clean=False, overwrite_a=False)
        if info == 0:
            x, info = _potrs(c, b, lower=False)
    if info != 0:
        try:
            x = np.linalg.solve(H, b)
        except np.linalg.LinAlgError:
            raise _singular() from None
    if not np.isfinite(x).all():
        raise _singular()
    return x


def spd_inverse(H: np.ndarray, gil_free: bool = False) -> np.ndarray:
    """Inverse of the SPD information matrix H, exactly symmetric; ValueError if not SPD.
    One Cholesky and its inverse (LAPACK potrf / potri: about n^3 in all, a third of an LU
    inverse); ``gil_free`` (see :func:`spd_solve`): numpy's Cholesky as the check and its
    LU inverse, both without the GIL."""
    if H.size == 0:
        return np.zeros((0, 0))
    if gil_free:
        try:
            np.linalg.cholesky(H)  # SPD check (cheap next to the inverse)
            C = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            raise _singular() from None
        C += C.T
        C *= 0.5
        return C
    c, info = _potrf(_lapack_order(H), lower=False, clean=False, overwrite_a=False)
    if info != 0:
        raise _singular()
    C, info = _potri(c, lower=False)
    if info != 0 or not np.isfinite(np.diagonal(C)).all():
        raise _singular()
    upper = np.triu(C)
    return upper + np.triu(C, 1).T
