"""Bounding the BLAS thread pool for the package's small matrices (threadpoolctl).

The store, the estimator and the batch references work on matrices of a few to a few hundred
rows. A multi-threaded BLAS spends more on waking and synchronizing its threads than on such
products, and on a machine whose cores are busy with other processes it is several times
slower than one thread. These helpers bound the pool at run time through threadpoolctl, after
numpy has loaded its BLAS, so no environment variable has to be set before the import.

- :func:`bound_blas_threads` bounds the pool for the rest of the process (entry points call
  it first);
- :func:`small_matrix_blas` is a context manager / decorator for one heavy call.

A limit the user chose wins: when ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` or
``MKL_NUM_THREADS`` is set, nothing is changed. Without threadpoolctl installed (an optional
dependency under colcon) both are no-ops.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

__all__ = ["SMALL_MATRIX_THREADS", "blas_threads", "bound_blas_threads", "small_matrix_blas"]

#: BLAS threads for the package's matrices (one: their products are too small to share).
SMALL_MATRIX_THREADS = 1

#: Variables by which a user states a BLAS thread count; any of them set means hands off.
USER_LIMIT_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_F = TypeVar("_F", bound=Callable[..., Any])
_process_limit: Any = None  # keeps the process-wide limiter alive


def _user_chose() -> bool:
    return any(os.environ.get(name) for name in USER_LIMIT_VARIABLES)


def _threadpoolctl() -> Any:
    """threadpoolctl with numpy's BLAS loaded (threadpoolctl sees only loaded libraries), or
    None without threadpoolctl."""
    try:
        import threadpoolctl
    except ImportError:
        return None
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl reads and adjusts)

    return threadpoolctl


def blas_threads() -> int | None:
    """The largest thread count of the loaded BLAS libraries (None: unknown)."""
    tpc = _threadpoolctl()
    if tpc is None:
        return None
    counts = [info["num_threads"] for info in tpc.threadpool_info() if info["user_api"] == "blas"]
    return max(counts) if counts else None


def bound_blas_threads(limit: int = SMALL_MATRIX_THREADS) -> bool:
    """Bound the BLAS pool to ``limit`` threads for the rest of the process.

    Returns whether a limit was applied (False when the user set one of
    :data:`USER_LIMIT_VARIABLES` or threadpoolctl is missing). Imports numpy, as every helper
    here does (its BLAS must be loaded for threadpoolctl to find it). Idempotent."""
    global _process_limit
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    tpc = _threadpoolctl()
    if tpc is None or _user_chose():
        return False
    _process_limit = tpc.threadpool_limits(limits=limit, user_api="blas")
    return True


@contextlib.contextmanager
def _bounded(limit: int) -> Iterator[None]:
    tpc = _threadpoolctl()
    if tpc is None or _user_chose():
        yield
        return
    with tpc.threadpool_limits(limits=limit, user_api="blas"):
        yield


def small_matrix_blas(func: _F | None = None, *, limit: int = SMALL_MATRIX_THREADS) -> Any:
    """Run a call with the BLAS pool bounded to ``limit`` threads, restored afterwards.

    As a decorator (``@small_matrix_blas``) or a context manager (``with
    small_matrix_blas():``). Costs two threadpoolctl calls (1-2 ms): meant for calls that take
    seconds (a batch solve, a replay), not for per-message paths."""
    if func is None:
        return _bounded(limit)

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _bounded(limit):
            return func(*args, **kwargs)

    return wrapper
