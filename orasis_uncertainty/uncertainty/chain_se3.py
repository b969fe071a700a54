"""The paper's limit theorem beyond the plane: Mardia's normality statistics and SE(3) chains
(exact moments by the same recursion as :mod:`.chain_se2`, the limit constant, Monte Carlo).

Re-exported by :mod:`.chain`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from orasis_uncertainty.geometry import se3
from orasis_uncertainty.geometry.validation import (
    check_covariance,
    check_finite,
    check_rotation,
    check_shape,
)
from orasis_uncertainty.uncertainty.chain_se2 import check_chain_length, power_first_column

__all__ = [
    "MardiaStatistics",
    "isotropic_rotation_mean",
    "mardia",
    "se3_chain_moments",
    "se3_increment_nodes",
    "se3_theta_limit",
    "simulate_se3_chains",
]


class MardiaStatistics(NamedTuple):
    """Mardia's (Biometrika 57, 1970) multivariate skewness and kurtosis of a sample.

    Under normality ``skewness`` -> 0 with ``N skewness / 6 ~ chi2(d (d+1) (d+2) / 6)``,
    and ``kurtosis`` -> d (d + 2) with standard error ``sqrt(8 d (d + 2) / N)``.
    ``kurtosis_z`` is ``(kurtosis - d (d + 2)) / sqrt(8 d (d + 2) / N)``.
    """

    skewness: float
    kurtosis: float
    kurtosis_z: float
    skewness_statistic: float
    skewness_dof: int


def mardia(samples: object, *, max_pairs: int = 20_000) -> MardiaStatistics:
    """Mardia's multivariate skewness b1 and kurtosis b2 of (N, d) samples (numpy only).

    ``b1 = mean_ij (y_i^T S^-1 y_j)^3``, ``b2 = mean_i (y_i^T S^-1 y_i)^2`` with ``y`` the
    centred samples and ``S`` their (biased) covariance. b1 is an O(N^2) double sum; it
    is evaluated exactly through third-order moment tensors in O(N d^3).
    """
    X = check_finite("samples", check_shape("samples", samples, (None, None)))
    N, d = X.shape
    if d >= N:
        raise ValueError(f"samples: need more samples than dimensions, got {X.shape}")
    Y = X - X.mean(axis=0)
    S = Y.T @ Y / N
    L = np.linalg.cholesky(S)
    Z = np.linalg.solve(L, Y.T).T  # whitened: y_i^T S^-1 y_j = z_i . z_j
    # sum_ij (z_i . z_j)^3 = N^2 * || mean_i z_i (x) z_i (x) z_i ||_F^2
    T3 = np.einsum("ni,nj,nk->ijk", Z, Z, Z) / N
    b1 = float(np.sum(T3 * T3))
    b2 = float(np.mean(np.sum(Z * Z, axis=1) ** 2))
    e2 = d * (d + 2)
    dof = d * (d + 1) * (d + 2) // 6
    return MardiaStatistics(
        skewness=b1,
        kurtosis=b2,
        kurtosis_z=(b2 - e2) / np.sqrt(8.0 * e2 / N),
        skewness_statistic=N * b1 / 6.0,
        skewness_dof=dof,
    )


def simulate_se3_chains(
    R_mean: object,
    t_mean: object,
    cov: object,
    checkpoints: object,
    n_chains: int,
    rng: np.random.Generator,
    *,
    block: int = 20_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo SE(3) chains of i.i.d. increments ``T = M Exp(xi)``, ``xi ~ N(0, cov)``.

    Canonical convention (right perturbation, tangent (x, y, z, rx, ry, rz)). Returns
    translations (len(checkpoints), n_chains, 3) and rotations (len(checkpoints),
    n_chains, 3, 3) of ``D_1n`` at the sorted chain lengths ``checkpoints``.
    """
    Rm = np.asarray(R_mean, dtype=np.float64)
    tm = check_finite("t_mean", check_shape("t_mean", t_mean, (3,)))
    C = check_covariance("cov", cov, 6)
    cps = np.sort(check_chain_length(checkpoints).ravel())
    ev, U = np.linalg.eigh(C)
    L = U * np.sqrt(np.clip(ev, 0.0, None))
    ts = np.empty((cps.size, n_chains, 3))
    Rs = np.empty((cps.size, n_chains, 3, 3))
    for start in range(0, n_chains, block):
        nb = min(block, n_chains - start)
        R = np.broadcast_to(np.eye(3), (nb, 3, 3)).copy()
        t = np.zeros((nb, 3))
        j = 0
        for step in range(1, int(cps[-1]) + 1):
            dR, dt = se3.exp(rng.standard_normal((nb, 6)) @ L.T)
            iR, it = se3.compose(Rm, tm, dR, dt)
            R, t = se3.compose(R, t, iR, it)
            while j < cps.size and cps[j] == step:
                ts[j, start : start + nb] = t
                Rs[j, start : start + nb] = R
                j += 1
    return ts, Rs


def se3_increment_nodes(
    R_mean: object, t_mean: object, cov: object, nodes_per_axis: int = 7
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes of ONE increment ``T = M Exp(xi)``, ``xi ~ N(0, cov)``.

    Tensor product rule over the whitened 6-D noise (``nodes_per_axis ** 6`` nodes,
    exact for polynomials of degree ``2 nodes_per_axis - 1`` in each coordinate; the
    integrands here are entire functions of ``xi``, so the rule converges fast for
    moderate rotation noise). Returns ``(t (m, 3), R (m, 3, 3), weights (m,))`` for
    :func:`se3_chain_moments` and :func:`se3_theta_limit`.
    """
    from orasis_uncertainty.uncertainty.cubature import gauss_hermite

    Rm = check_rotation("R_mean", check_shape("R_mean", R_mean, (3, 3)))
    tm = check_finite("t_mean", check_shape("t_mean", t_mean, (3,)))
    C = check_covariance("cov", cov, 6)
    ev, U = np.linalg.eigh(C)
    L = U * np.sqrt(np.clip(ev, 0.0, None))
    z, w = gauss_hermite(6, int(nodes_per_axis))
    dR, dt = se3.exp(z @ L.T)
    R, t = se3.compose(Rm, tm, dR, dt)
    return t, R, w


def _check_increment_draws(
    increment_t: object, increment_R: object, weights: object | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated single-increment draws ``t`` (N, 3), ``R`` (N, 3, 3) and their weights
    (N,) (``1 / N`` each when ``weights`` is None)."""
    t = check_finite("increment_t", check_shape("increment_t", increment_t, (None, 3)))
    R = check_finite("increment_R", check_shape("increment_R", increment_R, (None, 3, 3)))
    if weights is None:
        w = np.full(t.shape[0], 1.0 / t.shape[0])
    else:
        w = check_finite("weights", check_shape("weights", weights, (t.shape[0],)))
    return t, R, w


def se3_theta_limit(
    increment_t: object, increment_R: object, weights: object | None = None
) -> tuple[float, np.ndarray]:
    """The SE(3) limit constant from samples (or cubature nodes) of ONE increment.

    Splitting off the first increment, ``S_{n+1} = t_1 + R_1 S'_n``, so the trace of
    ``Cov(S_n)`` grows per step by ``E|t - E t + (R - E R) p_n|^2`` with
    ``p_n = E S_n -> p_inf = (I - E R)^-1 E t``; with the Haar limit of the rotation the
    covariance becomes isotropic, ``Cov(S_n) / n -> theta Id`` with
    ``theta = E|t - E t + (R - E R) p_inf|^2 / 3``. The expectations are sample means
    over the given single-increment draws (t (N, 3), R (N, 3, 3)), or weighted sums with
    cubature ``weights`` (:func:`se3_increment_nodes`); returns ``(theta, p_inf)``. No
    chain is simulated.
    """
    t, R, w = _check_increment_draws(increment_t, increment_R, weights)
    Et, ER = w @ t, np.einsum("n,nij->ij", w, R)
    p_inf = np.linalg.solve(np.eye(3) - ER, Et)
    dev = (t - Et) + np.einsum("nij,j->ni", R - ER, p_inf)
    return float(w @ np.sum(dev * dev, axis=1) / 3.0), p_inf


def isotropic_rotation_mean(sigma: float) -> float:
    """``a`` with ``E[Exp(phi)] = a I`` for ``phi ~ N(0, sigma^2 I_3)`` (closed form).

    ``Exp(phi) = I + sin|phi| K + (1 - cos|phi|) K^2`` with ``E[K] = 0``,
    ``E[K^2] = -2/3 I`` by isotropy, and ``E cos|phi| = (1 - sigma^2) exp(-sigma^2 / 2)``
    (|phi| / sigma is chi with 3 degrees of freedom), so
    ``a = (1 + 2 (1 - sigma^2) exp(-sigma^2 / 2)) / 3``. For i.i.d. increments
    ``E[R_1 ... R_n] = (E R)^n``, hence ``||E R_n||_F = sqrt(3) |a|^n`` -> 0 (Haar).
    """
    s2 = float(sigma) ** 2
    return (1.0 + 2.0 * (1.0 - s2) * np.exp(-0.5 * s2)) / 3.0


def se3_chain_moments(
    increment_t: object, increment_R: object, n: object, weights: object | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the translation of an SE(3) chain from ONE increment's law.

    The law of one increment is given by draws (or cubature nodes with ``weights``)
    ``t`` (N, 3), ``R`` (N, 3, 3). With ``S_{n+1} = t_1 + R_1 S'_n`` the pair
    ``(E S_n, E S_n S_n^T)`` obeys an exact linear recursion whose coefficients are the
    single-increment moments ``E t``, ``E R``, ``E t t^T``, ``E[t_i R_jk]`` and
    ``E[R_ik R_jl]``; it is solved by binary powering (O(log n)). The only error is that
    of the single-increment moments (no chain is simulated). Returns means (..., 3) and
    covariances (..., 3, 3) stacked over ``n``'s shape.
    """
    t, R, w = _check_increment_draws(increment_t, increment_R, weights)
    n_arr = check_chain_length(n)
    Et = w @ t
    ER = np.einsum("n,nij->ij", w, R)
    T2 = np.einsum("n,ni,nj->ij", w, t, t)
    TR = np.einsum("n,ni,njk->ijk", w, t, R)
    RR = np.einsum("n,nik,njl->ikjl", w, R, R)
    A = np.zeros((13, 13))
    A[0, 0] = 1.0
    A[1:4, 0], A[1:4, 1:4] = Et, ER
    # M' = T2 + TR.p + (TR.p)^T + E[R M R^T], M flattened row-major at 4 + 3 i + j
    A[4:, 0] = T2.ravel()
    A[4:, 1:4] = (TR + np.swapaxes(TR, 0, 1)).reshape(9, 3)
    A[4:, 4:] = np.transpose(RR, (0, 2, 1, 3)).reshape(9, 9)
    v = power_first_column(A.astype(np.complex128), n_arr.ravel()).real
    p = v[:, 1:4]
    M = v[:, 4:].reshape(-1, 3, 3)
    cov = M - np.einsum("ni,nj->nij", p, p)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return p.reshape(*n_arr.shape, 3), cov.reshape(*n_arr.shape, 3, 3)
