"""Integration rules for expectations under a standard normal law.

Each rule returns ``(points, weights)``: ``points`` is ``(m, dim)``, ``weights`` is ``(m,)``
and sums to 1, so ``E[g(u)] ~= sum_k weights[k] g(points[k])`` for ``u ~ N(0, I_dim)``.
Rules are cached (they are built once per parameter set).

- :func:`gauss_hermite`: tensor product of the ``n``-point probabilists' Gauss-Hermite rule
  (exact for every monomial whose degree in each coordinate is at most ``2 n - 1``), with
  optional pruning of the points whose product weight is negligible. All weights are
  positive, so a covariance built from it is positive semi-definite.
- :func:`unscented`: the symmetric ``2 dim + 1`` sigma-point set of Julier and Uhlmann
  (points ``0`` and ``+- sqrt(dim + kappa) e_i``); exact up to degree 3, and for
  ``kappa = 3 - dim`` it also matches the fourth moment of each coordinate.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.polynomial.hermite_e import hermegauss

__all__ = ["gauss_hermite", "unscented"]


@lru_cache(maxsize=32)
def _gh_1d(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = hermegauss(n)
    return x, w / w.sum()


@lru_cache(maxsize=32)
def gauss_hermite(dim: int, n: int, prune: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Tensor-product Gauss-Hermite rule for ``N(0, I_dim)`` with ``n`` nodes per axis.

    ``prune`` drops the points whose weight is below ``prune * max(weight)`` and
    renormalizes the rest (0 keeps the full ``n**dim`` grid). Returned arrays are read-only.
    """
    if dim < 1 or n < 1:
        raise ValueError(f"gauss_hermite: need dim >= 1 and n >= 1, got dim={dim}, n={n}")
    x, w = _gh_1d(n)
    grids = np.meshgrid(*([np.arange(n)] * dim), indexing="ij")
    idx = np.stack([g.ravel() for g in grids], axis=-1)  # (n**dim, dim)
    pts = x[idx]
    wts = np.prod(w[idx], axis=-1)
    if prune > 0.0:
        keep = wts >= prune * wts.max()
        pts, wts = pts[keep], wts[keep]
    wts = wts / wts.sum()
    pts.setflags(write=False)
    wts.setflags(write=False)
    return pts, wts


@lru_cache(maxsize=32)
def unscented(dim: int, kappa: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Julier-Uhlmann sigma points for ``N(0, I_dim)``; ``kappa`` defaults to ``3 - dim``.

    Weights: ``kappa / (dim + kappa)`` at the origin, ``1 / (2 (dim + kappa))`` at each of
    the ``2 dim`` axis points ``+- sqrt(dim + kappa) e_i`` (the center weight is negative when
    ``dim > 3`` with the default ``kappa``).
    """
    if kappa is None:
        kappa = 3.0 - dim
    lam = dim + kappa
    if lam <= 0.0:
        raise ValueError(f"unscented: dim + kappa must be > 0, got {lam}")
    r = np.sqrt(lam)
    pts = np.zeros((2 * dim + 1, dim))
    pts[1 : dim + 1] = r * np.eye(dim)
    pts[dim + 1 :] = -r * np.eye(dim)
    wts = np.full(2 * dim + 1, 0.5 / lam)
    wts[0] = kappa / lam
    pts.setflags(write=False)
    wts.setflags(write=False)
    return pts, wts
