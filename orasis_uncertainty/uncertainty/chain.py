"""Chains of relative transforms: exact moments, the paper's limit theorem, and compounding.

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

Also here: :func:`theta_limit` (the paper's constant in closed form), the same recursion for
any increment law (:func:`chain_moments_from_increments`) and for SE(3)
(:func:`se3_chain_moments`), Monte Carlo references, Mardia's normality statistics, and
:func:`compound_chain` / :func:`compound_prefixes` for chains of UncertainTransforms.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from orasis_uncertainty.geometry import se2, se3
from orasis_uncertainty.geometry.validation import (
    check_covariance,
    check_finite,
    check_rotation,
    check_shape,
)

if TYPE_CHECKING:
    from orasis_uncertainty.uncertainty.propagation import Method

__all__ = [
    "ChainMoments",
    "MardiaStatistics",
    "chain_first_order",
    "chain_moments",
    "chain_moments_from_increments",
    "compound_chain",
    "compound_prefixes",
    "eigenvalue_ratio",
    "isotropic_rotation_mean",
    "mardia",
    "se2_increment_nodes",
    "se3_chain_moments",
    "se3_increment_nodes",
    "se3_theta_limit",
    "simulate_chains",
    "simulate_se3_chains",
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


def _check_n(n: object) -> np.ndarray:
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


def _power_first_column(A: np.ndarray, n: np.ndarray) -> np.ndarray:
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
    v = _power_first_column(_transition(k), flat)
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
    n_arr = _check_n(n)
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
    n_arr = _check_n(n)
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
    n_i = int(_check_n(n))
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
    cps = np.sort(_check_n(checkpoints).ravel())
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


# --------------------------------------------------------------------------------------
# compounding chains of uncertain relations (canonical convention: right perturbation)
# --------------------------------------------------------------------------------------


def _hs_scan(elems: tuple[np.ndarray, ...], combine) -> tuple[np.ndarray, ...]:
    """Inclusive Hillis-Steele prefix scan along axis 0: log2(n) batched ``combine`` calls.

    ``combine(earlier, later)`` must be associative; at every level it joins disjoint
    segments of the chain.
    """
    n = elems[0].shape[0]
    d = 1
    while d < n:
        joined = combine(tuple(e[:-d] for e in elems), tuple(e[d:] for e in elems))
        elems = tuple(
            np.concatenate([e[:d], j], axis=0) for e, j in zip(elems, joined, strict=True)
        )
        d *= 2
    return elems


def _identity_like(e: np.ndarray) -> np.ndarray | float:
    """Identity padding: I for (..., d, d) rotation / adjoint blocks, else 0."""
    return np.eye(e.shape[-1]) if e.ndim >= 3 and e.shape[-1] == e.shape[-2] else 0.0


def _blocked_scan(elems: tuple[np.ndarray, ...], combine, identity) -> tuple[np.ndarray, ...]:
    """Inclusive prefix scan along axis 0 in O(n) work: blocks of b ~ sqrt(n) elements.

    Scans all blocks at once position by position (b vectorized steps), scans the block
    totals with :func:`_hs_scan`, then joins each block with the total of the blocks before
    it (one vectorized step). ``identity(e)`` gives the padding value for array ``e``;
    covariance maps use the adjoint's identity (``X -> I X I + 0``).
    """
    n = elems[0].shape[0]
    if n < 64:
        return _hs_scan(elems, combine)
    b = int(np.ceil(np.sqrt(n)))
    nb = -(-n // b)
    pad = nb * b - n
    blocks = []
    for e in elems:
        if pad:
            fill = np.broadcast_to(identity(e), (pad, *e.shape[1:]))
            e = np.concatenate([e, fill], axis=0)
        # (b, nb, ...): position in block first, so each vectorized step is contiguous
        blocks.append(np.ascontiguousarray(np.swapaxes(e.reshape(nb, b, *e.shape[1:]), 0, 1)))
    for i in range(1, b):
        joined = combine(tuple(e[i - 1] for e in blocks), tuple(e[i] for e in blocks))
        for e, j in zip(blocks, joined, strict=True):
            e[i] = j
    totals = _hs_scan(tuple(e[-1] for e in blocks), combine)
    before = tuple(
        np.broadcast_to(t[None, :-1], e[:, 1:].shape) for t, e in zip(totals, blocks, strict=True)
    )
    joined = combine(before, tuple(e[:, 1:] for e in blocks))
    for e, j in zip(blocks, joined, strict=True):
        e[:, 1:] = j
    return tuple(np.swapaxes(e, 0, 1).reshape(nb * b, *e.shape[2:])[:n] for e in blocks)


def _tree_reduce(elems: tuple[np.ndarray, ...], combine) -> tuple[np.ndarray, ...]:
    """Pairwise reduction along axis 0 (depth log2(n), n - 1 combines in all)."""
    while elems[0].shape[0] > 1:
        m = elems[0].shape[0]
        joined = combine(tuple(e[0 : m - 1 : 2] for e in elems), tuple(e[1::2] for e in elems))
        if m % 2:
            joined = tuple(
                np.concatenate([j, e[-1:]], axis=0) for j, e in zip(joined, elems, strict=True)
            )
        elems = joined
    return tuple(e[0] for e in elems)


def _combine_cov_maps(a, b):
    """Compose covariance maps X -> A X A^T + B, ``a`` applied first, then ``b``."""
    A1, B1 = a
    A2, B2 = b
    A2t = np.swapaxes(A2, -1, -2)
    return A2 @ A1, A2 @ B1 @ A2t + B2


def _combine_se3(a, b):
    return se3.compose(a[0], a[1], b[0], b[1])


def _first_order_raw(group: str, means, covs, prefixes: bool):
    """First-order chain on raw arrays with the chain on axis 0 (batch dims after it).

    SE(2): ``means`` (n, ..., 3); SE(3): ``means = (R (n, ..., 3, 3), t (n, ..., 3))``.
    Covariances (n, ..., d, d), canonical right convention. For increment k the map
    ``X -> Ad(M_k^-1) X Ad(M_k^-1)^T + Sigma_k`` takes the right covariance of D_1,k-1 to
    that of D_1k (first order, Sola et al. 2018: d(XY)/dX = Ad(Y^-1), d(XY)/dY = I).
    """
    if group == "SE2":
        # Elementwise SE(2) scan: a segment is (its mean pose, its right covariance), stored
        # as 9 component arrays; Ad(M^-1) = [[c, s, s x - c y], [-s, c, c x + s y], [0, 0, 1]].
        elems = (
            means[..., 0],
            means[..., 1],
            means[..., 2],
            *(covs[..., i, j] for i, j in _UPPER3),
        )
        if prefixes:
            res = _blocked_scan(elems, _combine_se2_segments, lambda e: 0.0)
        else:
            res = _tree_reduce(elems, _combine_se2_segments)
        mean_out = np.stack(res[:3], axis=-1)
        mean_out[..., 2] = se2.wrap_angle(mean_out[..., 2])
        cov_out = np.empty((*res[0].shape, 3, 3))
        for (i, j), b in zip(_UPPER3, res[3:], strict=True):
            cov_out[..., i, j] = cov_out[..., j, i] = b
        return mean_out, cov_out
    R, t = means
    Ad_inv = se3.adjoint(*se3.inverse(R, t))
    if prefixes:
        mean_out = _blocked_scan((R, t), _combine_se3, _identity_like)
        cov_out = _blocked_scan((Ad_inv, covs), _combine_cov_maps, _identity_like)[1]
    else:
        mean_out = _tree_reduce((R, t), _combine_se3)
        cov_out = _tree_reduce((Ad_inv, covs), _combine_cov_maps)[1]
    return mean_out, 0.5 * (cov_out + np.swapaxes(cov_out, -1, -2))


_UPPER3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _combine_se2_segments(a, b):
    """Join SE(2) segments (earlier ``a``, later ``b``), first order, elementwise."""
    x1, y1, t1, *B1 = a
    x2, y2, t2, *B2 = b
    c1, s1 = np.cos(t1), np.sin(t1)
    c, s = np.cos(t2), np.sin(t2)
    A = ((c, s, s * x2 - c * y2), (-s, c, c * x2 + s * y2))  # rows 0, 1 of Ad(M2^-1)
    full = {}
    for (i, j), v in zip(_UPPER3, B1, strict=True):
        full[i, j] = full[j, i] = v
    # AB rows 0, 1 (row 2 of A is (0, 0, 1), so row 2 of AB is row 2 of B1)
    AB = [
        [A[r][0] * full[0, k] + A[r][1] * full[1, k] + A[r][2] * full[2, k] for k in range(3)]
        for r in range(2)
    ]
    AB.append([full[2, 0], full[2, 1], full[2, 2]])
    Arows = (A[0], A[1], (0.0, 0.0, 1.0))
    out = []
    for (i, j), b2 in zip(_UPPER3, B2, strict=True):
        if j == 2:
            v = AB[i][2]
        else:
            v = AB[i][0] * Arows[j][0] + AB[i][1] * Arows[j][1] + AB[i][2] * Arows[j][2]
        out.append(v + b2)
    return (x1 + c1 * x2 - s1 * y2, y1 + s1 * x2 + c1 * y2, t1 + t2, *out)


# --------------------------------------------------------------------------------------
# the limit theorem: normality statistic and SE(3) chains (Monte Carlo)
# --------------------------------------------------------------------------------------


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
    cps = np.sort(_check_n(checkpoints).ravel())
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
    n_arr = _check_n(n)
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
    v = _power_first_column(A.astype(np.complex128), n_arr.ravel()).real
    p = v[:, 1:4]
    M = v[:, 4:].reshape(-1, 3, 3)
    cov = M - np.einsum("ni,nj->nij", p, p)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return p.reshape(*n_arr.shape, 3), cov.reshape(*n_arr.shape, 3, 3)


def _raw_from_relations(relations):
    """Split the accepted inputs into (group, means on axis 0, covs on axis 0, kind).

    kind: "list" (sequence of UncertainTransform), "batch" (UncertainTransformBatch, or
    SE2Batch / SE3Batch with an (n, d, d) array) or "array" (raw arrays with optional
    leading batch dims).
    """
    from orasis_uncertainty.uncertainty.uncertain_transform import (
        UncertainTransform,
        UncertainTransformBatch,
    )

    if isinstance(relations, UncertainTransformBatch):  # validated on construction
        if len(relations) == 0:
            raise ValueError("relations: empty chain")
        mb = relations.means
        if isinstance(mb, se2.SE2Batch):
            return "SE2", mb.to_array(), relations.covs, "batch"
        return "SE3", (mb.rotation, mb.translation), relations.covs, "batch"
    if (
        isinstance(relations, tuple)
        and len(relations) == 2
        and not isinstance(relations[0], UncertainTransform)
    ):
        means, covs = relations
        if isinstance(means, se2.SE2Batch | se3.SE3Batch):
            group = "SE2" if isinstance(means, se2.SE2Batch) else "SE3"
            d = 3 if group == "SE2" else 6
            C = check_covariance("covs", check_shape("covs", covs, (None, d, d)), d)
            if C.shape[0] != len(means):
                raise ValueError(f"covs: {C.shape[0]} covariances for {len(means)} means")
            if len(means) == 0:
                raise ValueError("relations: empty chain")
            m = (
                means.to_array()
                if isinstance(means, se2.SE2Batch)
                else (means.rotation, means.translation)
            )
            return group, m, C, "batch"
        M = check_finite("means", means)
        if M.ndim >= 2 and M.shape[-1] == 3:
            group, d, chain_axis = "SE2", 3, M.ndim - 2
        elif M.ndim >= 3 and M.shape[-2:] == (4, 4):
            group, d, chain_axis = "SE3", 6, M.ndim - 3
        else:
            raise ValueError(
                f"means: expected (..., n, 3) SE(2) poses or (..., n, 4, 4) SE(3) matrices, "
                f"got {M.shape}"
            )
        C = check_covariance("covs", check_shape("covs", covs, (..., d, d)), d)
        if C.shape[:-2] != M.shape[: chain_axis + 1]:
            raise ValueError(
                f"covs: batch shape {C.shape[:-2]} does not match means {M.shape[: chain_axis + 1]}"
            )
        if M.shape[chain_axis] == 0:
            raise ValueError("relations: empty chain")
        C = np.moveaxis(C, -3, 0)
        if group == "SE2":
            return group, np.moveaxis(M, -2, 0), C, "array"
        if np.abs(M[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
            raise ValueError("means: last rows of the SE(3) matrices must be (0, 0, 0, 1)")
        R = check_rotation("means[..., :3, :3]", M[..., :3, :3])
        return group, (np.moveaxis(R, -3, 0), np.moveaxis(M[..., :3, 3], -2, 0)), C, "array"
    rel = list(relations)
    if not rel:
        raise ValueError("relations: empty chain")
    for i, r in enumerate(rel):
        if not isinstance(r, UncertainTransform):
            raise ValueError(f"relations[{i}]: expected UncertainTransform, got {type(r).__name__}")
    kinds = {type(r.mean) for r in rel}
    if len(kinds) != 1:
        raise ValueError("relations: mixes SE(2) and SE(3) relations")
    return ("SE2" if kinds == {se2.SE2} else "SE3"), rel, None, "list"


def _sequential(rel: list, method: Method, options: dict, prefixes: bool):
    out = [rel[0]]
    for r in rel[1:]:
        out.append(out[-1].compound(r, method=method, **options))
    return out if prefixes else out[-1]


def _pairwise(rel: list, method: Method, options: dict):
    """Tree reduction: each compound joins two disjoint (hence independent) sub-chains."""
    while len(rel) > 1:
        nxt = [
            a.compound(b, method=method, **options)
            for a, b in zip(rel[0::2], rel[1::2], strict=False)
        ]
        if len(rel) % 2:
            nxt.append(rel[-1])
        rel = nxt
    return rel[0]


def _to_transforms(group: str, means, covs) -> list:
    """Raw (axis-0) means and covariances of one chain as UncertainTransforms."""
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    if group == "SE2":
        return [
            UncertainTransform.unchecked(se2.SE2(*p), c) for p, c in zip(means, covs, strict=True)
        ]
    return [
        UncertainTransform.unchecked(se3.SE3.from_rotation_translation(R, t), c)
        for R, t, c in zip(means[0], means[1], covs, strict=True)
    ]


def _from_transforms(group: str, rel: list):
    """A list of full-covariance UncertainTransforms as raw (axis-0) means and covariances."""
    if group == "SE2":
        means = np.array([r.mean.to_array() for r in rel])
    else:
        means = (
            np.array([r.mean.rotation for r in rel]),
            np.array([r.mean.translation for r in rel]),
        )
    return means, np.array([r.cov for r in rel])


def _compound(relations, method: Method | None, options: dict, prefixes: bool):
    from orasis_uncertainty.uncertainty import propagation
    from orasis_uncertainty.uncertainty.uncertain_transform import (
        UncertainTransform,
        UncertainTransformBatch,
    )

    group, means, covs, kind = _raw_from_relations(relations)
    if method is None:
        method = propagation.DEFAULT_METHOD
    propagation.check_method(method)
    if kind == "list":
        rel = means
        if method == "first_order" and not any(r.is_partial for r in rel):
            means, covs = _from_transforms(group, rel)
            kind = "batch"
    elif method != "first_order":
        lead = (means[1] if group == "SE3" else means).ndim - 2
        if lead > 0:
            raise ValueError(
                f"method: {method!r} supports one chain at a time; batches of chains are "
                "vectorized with method='first_order'"
            )
        rel = _to_transforms(group, means, covs)

    if kind == "list" or method != "first_order":
        # general path: UncertainTransform.compound (any method, partial relations)
        if prefixes:
            out = _sequential(rel, method, options, True)
            res_m, res_c = [r.mean for r in out], _stack_cov(out)
            if kind == "array":
                return _array_of(res_m, group), res_c
            if res_c is None:
                return out  # partial prefixes have no covariance to stack
            return UncertainTransformBatch.unchecked(_batch_of(res_m, group), res_c)
        if any(r.is_partial for r in rel):
            res = _sequential(rel, method, options, False)
        else:
            res = _pairwise(rel, method, options)
        if kind == "array":
            return _array_of([res.mean], group)[0], np.array(res.cov)
        return res

    mean_out, cov_out = _first_order_raw(group, means, covs, prefixes)
    if kind == "array":
        if group == "SE3":
            mean_out = _homogeneous(*mean_out)
        if prefixes:
            return np.moveaxis(mean_out, 0, -3 if group == "SE3" else -2), np.moveaxis(
                cov_out, 0, -3
            )
        return mean_out, cov_out
    if prefixes:
        if group == "SE2":
            mb = se2.SE2Batch.unchecked(np.ascontiguousarray(mean_out))
        else:
            mb = se3.SE3Batch.unchecked(mean_out[0], mean_out[1])
        return UncertainTransformBatch.unchecked(mb, np.ascontiguousarray(cov_out))
    m = se2.SE2(*mean_out) if group == "SE2" else se3.SE3.from_rotation_translation(*mean_out)
    C = np.array(cov_out)
    C.flags.writeable = False
    return UncertainTransform.unchecked(m, C)


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.zeros((*R.shape[:-2], 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _batch_of(poses: list, group: str):
    return se2.SE2Batch.from_list(poses) if group == "SE2" else se3.SE3Batch.from_list(poses)


def _array_of(poses: list, group: str) -> np.ndarray:
    if group == "SE2":
        return np.array([p.to_array() for p in poses])
    return np.array([_homogeneous(p.rotation, p.translation) for p in poses])


def _stack_cov(rel: list) -> np.ndarray | None:
    if any(r.is_partial for r in rel):
        return None
    return np.array([r.cov for r in rel])


def compound_chain(relations, method: Method | None = None, **options):
    """``D_1n = D_12 o D_23 o ... o D_n,n+1`` of independent relations.

    ``relations``: a sequence of :class:`UncertainTransform` (SE(2) or SE(3)); an
    :class:`UncertainTransformBatch` of the n relations; a pair ``(means, covs)`` with
    ``means`` an SE2Batch / SE3Batch and ``covs`` (n, d, d); or raw arrays ``means``
    (..., n, 3) (SE(2) ``x, y, theta``) or (..., n, 4, 4) (SE(3)) with ``covs``
    (..., n, d, d), leading dims being independent chains. Covariances in the canonical
    right convention. Returns an UncertainTransform, except ``(mean, cov)`` arrays (chain
    axis removed) for raw arrays.

    ``method``: default ``propagation.DEFAULT_METHOD`` (the per-group default of ``a @ b``);
    ``first_order`` is vectorized (a pairwise tree of batched compose and covariance maps,
    no Python loop over n); the other methods compound pairwise in a tree (each step joins
    two disjoint, hence independent, sub-chains) with ``UncertainTransform.compound``.
    Partial relations (unknown axes) are compounded sequentially to first order.
    """
    return _compound(relations, method, options, prefixes=False)


def compound_prefixes(relations, method: Method | None = None, **options):
    """All prefixes ``D_11, D_12, ..., D_1n`` at once (same inputs as :func:`compound_chain`).

    ``first_order``: a prefix scan with O(n) work and log depth (blocks of ~sqrt(n)
    scanned position by position, vectorized across blocks, then a Hillis-Steele scan of
    the block totals), no Python loop over n. Means: batched compose (SE(2) elementwise);
    covariances: the maps ``X -> Ad(M_k^-1) X Ad(M_k^-1)^T + Sigma_k`` composed
    associatively (equivalent to the global cumulative sum
    ``sum_j Ad(M_1j) Sigma_j Ad(M_1j)^T`` brought to the right convention with
    ``Ad(M_1k^-1)``, without that form's cancellation far from the origin). Other methods:
    sequential ``UncertainTransform.compound``. Returns an :class:`UncertainTransformBatch`
    of the n prefixes (a list of UncertainTransforms if some prefix is partial), or
    ``(means, covs)`` arrays with the chain axis kept for raw arrays.
    """
    return _compound(relations, method, options, prefixes=True)
