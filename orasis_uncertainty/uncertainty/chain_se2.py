"""Chains of planar relative transforms: exact moments, the limit constant, Monte Carlo.

Convention of :func:`chain_moments` (Smith-Cheeseman, the paper's section 2): an increment
``D = (x, y, theta)`` first moves by ``(x, y)`` in the current frame, then turns by
``theta``; ``(x, y, theta)`` is jointly Gaussian with mean ``(3,)`` and covariance
``(3, 3)`` in that order. The chain ``D_1n = D_12 o ... o D_n,n+1`` of ``n`` i.i.d.
increments has position ``S_n = sum_k R(Theta_{k-1}) (x_k, y_k)`` with
``Theta_k = theta_1 + ... + theta_k`` (unwrapped, hence exactly Gaussian).

Method (no sampling, no linearization). Write ``z = x + i y`` and ``u = exp(i theta)``.
Splitting off the *first* increment, ``S_{n+1} = z_1 + u_1 S'_n`` with ``S'_n`` an
independent copy of ``S_n``. Taking moments gives a linear recursion with constant
coefficients for ``(1, p, conj p, p^2, |p|^2, V, W, C)`` with ``p = E S_n``,
``V = E|S_n - p|^2``, ``W = E (S_n - p)^2``, ``C = Cov(S_n, Theta_n)``. Its coefficients are
single-increment moments known in closed form from the Gaussian characteristic function,
``E[exp(i k theta)] = exp(i k mu - k^2 s^2 / 2)``, and from Gaussian conditioning,
``E[X exp(i t theta)] = E[exp(i t theta)] (E X + i t Cov(X, theta))``. The recursion is
solved by binary powering of its 8x8 transition matrix (O(log n), exact up to rounding,
no special case when the heading's ratio ``E[u]`` equals 1), and every coefficient is
formed without cancellation (``1 - |E u|^2 = -expm1(-s^2)`` etc.), so the covariance is
accurate even when it is tiny compared with the mean.

Re-exported by :mod:`.chain`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.geometry.validation import (
    check_covariance,
    check_finite,
    check_shape,
)

__all__ = [
    "ChainMoments",
    "chain_first_order",
    "chain_moments",
    "chain_moments_from_increments",
    "check_chain_length",
    "eigenvalue_ratio",
    "power_first_column",
    "se2_increment_nodes",
    "simulate_chains",
    "theta_limit",
]


class ChainMoments(NamedTuple):
    """Exact moments of the chain ``D_1n`` of ``n`` i.i.d. planar increments.

    Returned by :func:`chain_moments` (Smith-Cheeseman Gaussian increments) and
    :func:`chain_moments_from_increments` (any increment law). Leading dimensions equal the
    shape of the ``n`` passed in.
    Frame: the chain's first frame (the frame in which the first increment is expressed).
    """

    n: np.ndarray
    #: E[S_n], shape (..., 2).
    mean: np.ndarray
    #: Cov(S_n), shape (..., 2, 2).
    cov: np.ndarray
    #: E[exp(i Theta_n)], complex, shape (...,). Its modulus -> 0 is the Haar limit.
    heading_moment: np.ndarray
    #: E[Theta_n] = n mu_theta (unwrapped heading), shape (...,).
    heading_mean: np.ndarray
    #: Var(Theta_n) = n s^2 (the unwrapped heading is exactly Gaussian), shape (...,).
    heading_var: np.ndarray
    #: Cov(S_n, Theta_n), shape (..., 2).
    position_heading_cov: np.ndarray

    def pose_cov(self) -> np.ndarray:
        """Full (..., 3, 3) covariance of (x, y, Theta_n) with the unwrapped heading."""
        shape = self.cov.shape[:-2]
        out = np.empty((*shape, 3, 3))
        out[..., :2, :2] = self.cov
        out[..., :2, 2] = self.position_heading_cov
        out[..., 2, :2] = self.position_heading_cov
        out[..., 2, 2] = self.heading_var
        return out


def _check_increment(mean: object, cov: object) -> tuple[np.ndarray, np.ndarray]:
    m = check_finite("mean", check_shape("mean", mean, (3,)))
    C = check_covariance("cov", cov, 3)
    return m, C


def check_chain_length(n: object) -> np.ndarray:
    arr = np.asarray(n)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"n: expected integer chain length(s), got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
            raise ValueError("n: chain lengths must be whole numbers")
        if (np.abs(arr) >= 2.0**62).any():
            raise ValueError("n: chain length too large (>= 2**62)")
    arr = arr.astype(np.int64)
    if (arr < 1).any():
        raise ValueError(f"n: chain lengths must be >= 1, got minimum {int(arr.min())}")
    return arr


def _increment_coefficients(m: np.ndarray, C: np.ndarray) -> dict[str, complex | float]:
    """Single-increment moments (closed form, Gaussian) used by the moment recursion."""
    mt = float(m[2])
    s2 = float(C[2, 2])
    mu = complex(m[0], m[1])
    gamma = complex(C[0, 2], C[1, 2])  # Cov(z, theta)
    c = np.exp(complex(-0.5 * s2, mt))  # E[u]
    c2 = np.exp(complex(-2.0 * s2, 2.0 * mt))  # E[u^2]
    em1 = float(np.expm1(-s2))  # |c|^2 - 1, without cancellation
    return {
        "mu": mu,
        "c": complex(c),
        "c2": complex(c2),
        "r": float(np.exp(-s2)),  # |E u|^2
        "kappa": -em1,  # E|u - E u|^2 = 1 - |c|^2
        "lam": complex(c * c * em1),  # E[(u - E u)^2] = c2 - c^2
        "tau": float(C[0, 0] + C[1, 1]),  # E|z - E z|^2
        "omega": complex(C[0, 0] - C[1, 1], 2.0 * C[0, 1]),  # E[(z - E z)^2]
        "alpha": complex(c * 1j * gamma),  # E[(z - E z) u]
        "beta": complex(np.conj(c) * -1j * gamma),  # E[(z - E z) conj(u)]
        "gamma": gamma,
        "u_dtheta": complex(1j * s2 * c),  # E[u (theta - E theta)]
        "s2": s2,
        "mt": mt,
    }


def _transition(k: dict[str, complex | float]) -> np.ndarray:
    """8x8 map of (1, p, conj p, p^2, |p|^2, V, W, C) from n to n + 1 steps."""
    mu, c = k["mu"], k["c"]
    A = np.zeros((8, 8), dtype=np.complex128)
    A[0, 0] = 1.0
    A[1, 0], A[1, 1] = mu, c  # p' = mu + c p
    A[2, 0], A[2, 2] = np.conj(mu), np.conj(c)
    A[3, 0], A[3, 1], A[3, 3] = mu * mu, 2.0 * mu * c, c * c  # p'^2
    A[4, 0], A[4, 1], A[4, 2], A[4, 4] = abs(mu) ** 2, np.conj(mu) * c, mu * np.conj(c), k["r"]
    # V' = V + E|dz + (u - c) p|^2
    A[5, 0], A[5, 1], A[5, 2], A[5, 4], A[5, 5] = (
        k["tau"],
        np.conj(k["beta"]),
        k["beta"],
        k["kappa"],
        1.0,
    )
    # W' = c2 W + E[(dz + (u - c) p)^2]
    A[6, 0], A[6, 1], A[6, 3], A[6, 6] = k["omega"], 2.0 * k["alpha"], k["lam"], k["c2"]
    # C' = Cov(z, theta) + E[u dtheta] p + c C
    A[7, 0], A[7, 1], A[7, 7] = k["gamma"], k["u_dtheta"], c
    return A


def power_first_column(A: np.ndarray, n: np.ndarray) -> np.ndarray:
    """First column of A**n for every entry of the flat int array n, by binary powering."""
    v = np.zeros((n.size, A.shape[0]), dtype=np.complex128)
    v[:, 0] = 1.0
    P = A.copy()
    rest = n.copy()
    while True:
        bit = (rest & 1).astype(bool)
        if bit.all():
            v = v @ P.T
        elif bit.any():
            v[bit] = v[bit] @ P.T
        rest >>= 1
        if not rest.any():
            return v
        P = P @ P


def _moments_from_coefficients(k: dict, n_arr: np.ndarray, heading: np.ndarray) -> ChainMoments:
    shape = n_arr.shape
    flat = n_arr.ravel()
    v = power_first_column(_transition(k), flat)
    p, V, W, Cph = v[:, 1], v[:, 5].real, v[:, 6], v[:, 7]
    cov_out = np.empty((flat.size, 2, 2))
    cov_out[:, 0, 0] = 0.5 * (V + W.real)
    cov_out[:, 1, 1] = 0.5 * (V - W.real)
    cov_out[:, 0, 1] = cov_out[:, 1, 0] = 0.5 * W.imag
    nf = flat.astype(np.float64)
    return ChainMoments(
        n=n_arr,
        mean=np.stack([p.real, p.imag], axis=-1).reshape(*shape, 2),
        cov=cov_out.reshape(*shape, 2, 2),
        heading_moment=heading.reshape(shape),
        heading_mean=(nf * k["mt"]).reshape(shape),
        heading_var=(nf * k["s2"]).reshape(shape),
        position_heading_cov=np.stack([Cph.real, Cph.imag], axis=-1).reshape(*shape, 2),
    )


def chain_moments(mean: object, cov: object, n: object) -> ChainMoments:
    """Exact mean and covariance of the position of ``n`` compounded i.i.d. increments.

    ``mean`` (3,) and ``cov`` (3, 3) describe one increment ``(x, y, theta)`` (Gaussian,
    Smith-Cheeseman parameterization: move by ``(x, y)`` in the current frame, then turn by
    ``theta``; radians). ``n`` is an int >= 1 or an array of them; results are stacked
    over ``n``'s shape. Cost O(log max n); no sampling, no linearization.
    """
    m, C = _check_increment(mean, cov)
    n_arr = check_chain_length(n)
    k = _increment_coefficients(m, C)
    nf = n_arr.ravel().astype(np.float64)
    heading = np.exp(nf * complex(-0.5 * k["s2"], k["mt"]))
    return _moments_from_coefficients(k, n_arr, heading)


def chain_moments_from_increments(
    xy: object, theta: object, n: object, weights: object | None = None
) -> ChainMoments:
    """The same exact recursion as :func:`chain_moments` for ANY increment law on SE(2).

    The law of one increment is given by draws or cubature nodes: positions ``xy`` (m, 2)
    (the move, in the frame before the turn) and unwrapped turn angles ``theta`` (m,), with
    optional ``weights`` (m,) summing to 1 (default: equal). The recursion's coefficients are
    the weighted one-increment moments (each formed as a weighted sum of centred products,
    without cancellation); its only error is that of the given rule. For the canonical
    right-perturbation law use :func:`se2_increment_nodes`.
    """
    P = check_finite("xy", check_shape("xy", xy, (None, 2)))
    th = check_finite("theta", check_shape("theta", theta, (P.shape[0],)))
    if weights is None:
        w = np.full(P.shape[0], 1.0 / P.shape[0])
    else:
        w = check_finite("weights", check_shape("weights", weights, (P.shape[0],)))
        if abs(w.sum() - 1.0) > 1e-9 or (w < 0).any():
            raise ValueError("weights: must be non-negative and sum to 1")
    n_arr = check_chain_length(n)
    z = P[:, 0] + 1j * P[:, 1]
    u = np.exp(1j * th)
    mu, c, c2 = w @ z, w @ u, w @ (u * u)
    mt = float(w @ th)
    dz, du, dth = z - mu, u - c, th - mt
    k = {
        "mu": complex(mu),
        "c": complex(c),
        "c2": complex(c2),
        "r": float(abs(c) ** 2),
        "kappa": float(w @ (du * np.conj(du)).real),
        "lam": complex(w @ (du * du)),
        "tau": float(w @ (dz * np.conj(dz)).real),
        "omega": complex(w @ (dz * dz)),
        "alpha": complex(w @ (dz * u)),
        "beta": complex(w @ (dz * np.conj(u))),
        "gamma": complex(w @ (dz * dth)),
        "u_dtheta": complex(w @ (u * dth)),
        "s2": float(w @ (dth * dth)),
        "mt": mt,
    }
    heading = np.power(complex(c), n_arr.ravel().astype(np.float64))
    return _moments_from_coefficients(k, n_arr, heading)


def se2_increment_nodes(
    mean: object, cov: object, nodes_per_axis: int = 12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes of one SE(2) increment in the canonical convention.

    ``T = M Exp(xi)``, ``xi ~ N(0, cov)`` (right perturbation, tangent (x, y, theta)),
    ``mean`` = M as (x, y, theta). Returns ``(xy (m, 2), theta (m,), weights (m,))`` for
    :func:`chain_moments_from_increments`; ``theta = theta_M + xi_theta`` is kept unwrapped.
    Tensor rule with ``nodes_per_axis ** 3`` nodes.
    """
    from orasis_uncertainty.uncertainty.cubature import gauss_hermite

    m = check_finite("mean", check_shape("mean", mean, (3,)))
    C = check_covariance("cov", cov, 3)
    ev, U = np.linalg.eigh(C)
    L = U * np.sqrt(np.clip(ev, 0.0, None))
    z, w = gauss_hermite(3, int(nodes_per_axis))
    xi = z @ L.T
    d = se2.compose(m, se2.exp(xi))
    return d[:, :2], m[2] + xi[:, 2], w


def theta_limit(mean: object, cov: object) -> float:
    """The paper's constant: ``lim Cov(S_n) / n = theta Id`` for Smith-Cheeseman increments.

    Closed form, with ``c = E[exp(i theta)] = exp(i mu_theta - s^2 / 2)``,
    ``mu = mu_x + i mu_y`` and ``gamma = Cov(x, theta) + i Cov(y, theta)``::

        theta = ( var x + var y + (1 - |c|^2) |mu|^2 / |1 - c|^2
                  + 2 Re[ -i conj(c) gamma conj(mu) / (1 - conj(c)) ] ) / 2

    It is the limit of the per-step growth of ``E|S_n - E S_n|^2`` (the trace), split
    equally between the axes because ``E (S_n - E S_n)^2`` stays bounded. Requires
    ``c != 1`` (a deterministic heading that is a multiple of 2 pi drifts without limit).
    """
    m, C = _check_increment(mean, cov)
    k = _increment_coefficients(m, C)
    one_minus_c = -np.expm1(complex(-0.5 * k["s2"], k["mt"]))
    if one_minus_c == 0:
        raise ValueError(
            "cov/mean: heading is deterministic with mean a multiple of 2 pi; no limit"
        )
    p_inf = k["mu"] / one_minus_c
    growth = k["tau"] + 2.0 * (k["beta"] * np.conj(p_inf)).real + k["kappa"] * abs(p_inf) ** 2
    return float(0.5 * growth)


def eigenvalue_ratio(cov: object) -> np.ndarray:
    """Ratio largest / smallest eigenvalue of (..., 2, 2) covariances (1 = isotropic)."""
    C = check_shape("cov", cov, (..., 2, 2))
    ev = np.linalg.eigvalsh(C)
    with np.errstate(divide="ignore"):
        return ev[..., -1] / ev[..., 0]


def chain_first_order(mean: object, cov: object, n: int) -> np.ndarray:
    """First-order (Smith-Cheeseman Jacobian) covariance (3, 3) of the chain of n increments.

    Parent (Smith-Cheeseman) convention, the same parameterization as
    :func:`chain_moments`: linearized about the mean chain, increment k enters through
    ``M_k = [[R(Theta_{k-1}), J (S_n - S_k)], [0, 1]]`` with ``J`` the +90 degree rotation.
    O(n) memory and time, vectorized over k (a reference for how wrong first order is).
    """
    m, C = _check_increment(mean, cov)
    n_i = int(check_chain_length(n))
    ks = np.arange(n_i + 1)
    th = ks * m[2]  # Theta_k of the mean chain, k = 0..n
    z = complex(m[0], m[1]) * np.exp(1j * th[:-1])  # R(Theta_{k-1}) v, k = 1..n
    S = np.concatenate([[0.0], np.cumsum(z)])  # S_k, k = 0..n
    lever = S[-1] - S[1:]  # S_n - S_k, k = 1..n
    M = np.zeros((n_i, 3, 3))
    cth, sth = np.cos(th[:-1]), np.sin(th[:-1])
    M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = cth, -sth, sth, cth
    M[:, 0, 2], M[:, 1, 2] = -lever.imag, lever.real
    M[:, 2, 2] = 1.0
    return np.einsum("kij,jl,kml->im", M, C, M)


def simulate_chains(
    mean: object,
    cov: object,
    checkpoints: object,
    n_chains: int,
    rng: np.random.Generator,
    *,
    block: int = 20_000,
    law: str = "smith_cheeseman",
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo reference: sample ``n_chains`` chains of i.i.d. Gaussian increments.

    ``law="smith_cheeseman"`` (default): the law of :func:`chain_moments`,
    ``(x, y, theta) ~ N(mean, cov)``. ``law="right"``: the canonical convention,
    increment ``M Exp(xi)``, ``xi ~ N(0, cov)``, ``M = mean`` (the law of
    :func:`se2_increment_nodes`). Returns ``(positions, headings)`` of shapes
    (len(checkpoints), n_chains, 2) and (len(checkpoints), n_chains) (unwrapped heading)
    at the sorted chain lengths ``checkpoints``. Vectorized over chains and over chunks of
    steps (cumulative sums within a chunk); chains processed in blocks of ``block``.
    """
    m, C = _check_increment(mean, cov)
    cps = np.sort(check_chain_length(checkpoints).ravel())
    if law not in ("smith_cheeseman", "right"):
        raise ValueError(f"law: expected 'smith_cheeseman' or 'right', got {law!r}")
    right = law == "right"
    ev, U = np.linalg.eigh(C)
    L = U * np.sqrt(np.clip(ev, 0.0, None))  # works for singular (e.g. heading-only) cov
    pos = np.empty((cps.size, n_chains, 2))
    head = np.empty((cps.size, n_chains))
    n_max = int(cps[-1])
    for start in range(0, n_chains, block):
        nb = min(block, n_chains - start)
        S = np.zeros(nb, dtype=np.complex128)
        Th = np.zeros(nb)
        j = 0
        k_chunk = max(1, min(n_max, 100_000 // nb))  # steps drawn at once
        done = 0
        while done < n_max:
            K = min(k_chunk, n_max - done)
            e = rng.standard_normal((K, nb, 3)) @ L.T
            if right:
                d = se2.compose(m, se2.exp(e))
                d[..., 2] = m[2] + e[..., 2]  # unwrapped turn
            else:
                d = m + e
            th_after = Th + np.cumsum(d[..., 2], axis=0)  # heading after each step
            th_before = np.concatenate([Th[None], th_after[:-1]], axis=0)
            S_after = S + np.cumsum(np.exp(1j * th_before) * (d[..., 0] + 1j * d[..., 1]), axis=0)
            while j < cps.size and cps[j] <= done + K:
                i = int(cps[j]) - done - 1
                pos[j, start : start + nb, 0] = S_after[i].real
                pos[j, start : start + nb, 1] = S_after[i].imag
                head[j, start : start + nb] = th_after[i]
                j += 1
            S, Th = S_after[-1], th_after[-1]
            done += K
    return pos, head
