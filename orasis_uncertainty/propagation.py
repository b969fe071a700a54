"""Propagation of Gaussian uncertainty through SE(2) / SE(3) compounding.

Everything here works in the canonical convention of :mod:`orasis_uncertainty`: right
perturbation ``T = mean Exp(xi)``, ``xi ~ N(0, cov)``, tangent translation first
((x, y, theta) on SE(2); (x, y, z, rx, ry, rz) on SE(3)).

Compounding ``T1 T2`` with ``T_k = M_k Exp(xi_k)`` gives

    T1 T2 = M1 M2 Exp(a) Exp(b),   a = Ad(M2^-1) xi1 ~ N(0, Ca),  b = xi2 ~ N(0, Cb),

so every method reduces to the moments of ``xi = Log(Exp(a) Exp(b))`` for independent
zero-mean Gaussians ``a`` and ``b``: :func:`exp_product_moments` returns the mean shift
``mu`` (the result's mean is ``M1 M2 Exp(mu)``) and the covariance about that mean.

Methods (``METHODS``):

``first_order``
    Lie Jacobians / Smith-Cheeseman: ``C = Ca + Cb``, ``mu = 0``.
``second_order``
    Barfoot & Furgale (IEEE T-RO 30(3), 2014, Sec. III-B) keep the BCH series
    ``xi = a + b + ad(a) b / 2 + ...`` to second order. For independent zero-mean inputs the
    second-order terms have zero mean and no covariance contribution at that order, so the
    covariance equals the first-order one (as in their paper and in mrob); ``mu = 0``.
``fourth_order``
    Barfoot & Furgale's fourth-order covariance, ``Ca + Cb + B / 4 + (A_a Cb + Cb A_a^T +
    A_b Ca + Ca A_b^T) / 12`` with ``A_a = E[ad(a) ad(a)]`` and ``B = E[ad(a) Cb ad(a)^T]``,
    evaluated here for any group from the structure constants ``ad(e_i)``; the same series
    on se(2) is the SE(2) counterpart. ``mu = 0`` (as in the paper).
``sigma_point``
    Unscented transform on the stacked noise ``(a, b)`` (``4 d + 1`` points,
    ``kappa = 3 - 2 d``), weighted mean on the manifold, covariance about it. Each point
    perturbs only one of ``a``, ``b``, so the cross terms ``ad(a) b`` are missed and the
    covariance is only second-order accurate for compounding (CONVENTIONS.md).
``monte_carlo``
    ``n_samples`` seeded samples (``seed``), chunked; mean on the manifold (Gauss-Newton
    iterations of the sample mean of ``Log``) and the covariance about it.
``cubature`` (the default) and ``precise``
    Rao-Blackwellized Gauss-Hermite cubature, exact in the translations. Given the two
    rotation perturbations, ``Exp(a) Exp(b)`` has translation ``V_a rho_a + R_a V_b rho_b``,
    which is linear in the translation noise ``(rho_a, rho_b)``; conditioned on the
    rotations that noise is Gaussian, so the translation part of the moments is integrated
    in closed form, and only the rotation part (2 dims on SE(2), 6 on SE(3)) is integrated
    numerically with a tensor Gauss-Hermite rule. The mean is corrected: it is moved by
    Gauss-Newton steps to the point where the expected ``Log`` vanishes, and the
    covariance is taken about it. ``cubature`` uses a smaller rule and 2 evaluations (about
    1 ms on SE(3)), ``precise`` a larger rule and 3 evaluations.

Inversion is exact for every method in this convention: ``(M Exp(xi))^-1 = M^-1
Exp(-Ad(M) xi)``, so the covariance of the inverse is ``Ad(M) C Ad(M)^T`` with no
approximation (:func:`inverse_cov`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import se2, se3, so3
from .cubature import gauss_hermite, unscented

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "SE2_GROUP",
    "SE3_GROUP",
    "Group",
    "check_method",
    "exp_product_moments",
    "inverse_cov",
]

METHODS = (
    "first_order",
    "second_order",
    "fourth_order",
    "sigma_point",
    "monte_carlo",
    "cubature",
    "precise",
)
DEFAULT_METHOD = "cubature"

# Gauss-Hermite nodes per rotation axis, pruning threshold, and number of evaluations
# (the first at the nominal mean, the next ones re-centred at the corrected mean).
_RULES = {
    # group dof -> method -> (nodes per axis, prune, evaluations)
    3: {"cubature": (10, 0.0, 2), "precise": (24, 0.0, 3)},
    6: {"cubature": (3, 0.0, 2), "precise": (5, 1e-7, 3)},
}

_MC_CHUNK = 200_000


def check_method(method: str) -> str:
    """Return ``method`` if it is a known method name, else raise ValueError naming it."""
    if method not in METHODS:
        raise ValueError(
            f"method: unknown propagation method {method!r}; expected one of {METHODS}"
        )
    return method


# --------------------------------------------------------------------------------------
# group adapters on (R, t) pairs: R (..., k, k), t (..., k)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Group:
    """Minimal view of SE(2) / SE(3) on rotation-translation pairs (R, t).

    ``rdim`` is the dimension of the rotation tangent (1 or 3), ``tdim`` of the
    translation (2 or 3); tangents are ``[rho (tdim), phi (rdim)]``. The functions are
    built from :mod:`so3` / :mod:`se2`.
    """

    name: str
    dof: int
    tdim: int
    rdim: int
    generators: np.ndarray  # (dof, dof, dof): generators[i] = ad(e_i)

    def rexp(self, phi: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return so3.exp(phi)
        th = phi[..., 0]
        c, s = np.cos(th), np.sin(th)
        out = np.empty((*th.shape, 2, 2))
        out[..., 0, 0] = c
        out[..., 0, 1] = -s
        out[..., 1, 0] = s
        out[..., 1, 1] = c
        return out

    def rlog(self, R: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return so3.log(R)
        return np.arctan2(R[..., 1, 0], R[..., 0, 0])[..., None]

    def vmat(self, phi: np.ndarray) -> np.ndarray:
        """Translation part of the left Jacobian: ``Exp([rho, phi]).t = V(phi) rho``."""
        if self.rdim == 3:
            return so3.left_jacobian(phi)
        xi = np.zeros((*phi.shape[:-1], 3))
        xi[..., 2] = phi[..., 0]
        return se2.left_jacobian(xi)[..., :2, :2]

    def vmat_inv(self, phi: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return so3.inverse_left_jacobian(phi)
        xi = np.zeros((*phi.shape[:-1], 3))
        xi[..., 2] = phi[..., 0]
        return se2.inverse_left_jacobian(xi)[..., :2, :2]

    def exp(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.rdim == 3:
            return se3.exp(xi)
        rho, phi = xi[..., : self.tdim], xi[..., self.tdim :]
        return self.rexp(phi), np.einsum("...ij,...j->...i", self.vmat(phi), rho)

    def log(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        if self.rdim == 3:
            return se3.log(R, t)
        phi = self.rlog(R)
        rho = np.einsum("...ij,...j->...i", self.vmat_inv(phi), t)
        return np.concatenate([rho, phi], axis=-1)

    @staticmethod
    def compose(
        R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return R1 @ R2, t1 + np.einsum("...ij,...j->...i", R1, t2)

    @staticmethod
    def inverse(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Rt = np.swapaxes(R, -1, -2)
        return Rt, -np.einsum("...ij,...j->...i", Rt, t)

    def adjoint(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``Ad(T)`` (..., dof, dof), ``T Exp(xi) T^-1 = Exp(Ad(T) xi)``."""
        if self.rdim == 3:
            return se3.adjoint(R, t)
        out = np.zeros((*R.shape[:-2], self.dof, self.dof))
        k = self.tdim
        out[..., :k, :k] = R
        out[..., 0, 2] = t[..., 1]
        out[..., 1, 2] = -t[..., 0]
        out[..., 2, 2] = 1.0
        return out


SE2_GROUP = Group("SE2", 3, 2, 1, se2.ad(np.eye(3)))
SE3_GROUP = Group("SE3", 6, 3, 3, se3.ad(np.eye(6)))


def inverse_cov(Ad_M: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Exact covariance of ``T^-1`` for ``T = M Exp(xi)``: ``Ad(M) C Ad(M)^T``."""
    return Ad_M @ C @ np.swapaxes(Ad_M, -1, -2)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _sqrt_psd(C: np.ndarray) -> np.ndarray:
    """A square root ``L`` with ``L L^T = C`` for a PSD ``C`` (eigen-decomposition, tiny
    negative round-off eigenvalues treated as 0)."""
    w, U = np.linalg.eigh(0.5 * (C + C.T))
    return U * np.sqrt(np.clip(w, 0.0, None))


def _pinv_psd(C: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a small PSD matrix on its numerical range (no inversion of null
    directions)."""
    w, U = np.linalg.eigh(0.5 * (C + C.T))
    tol = max(float(w.max(initial=0.0)), 0.0) * 1e-12 * C.shape[0]
    inv = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)
    return (U * inv) @ U.T


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def _fourth_order_cov(g: Group, Ca: np.ndarray, Cb: np.ndarray) -> np.ndarray:
    """Barfoot-Furgale fourth-order covariance of ``Log(Exp(a) Exp(b))``."""
    G = g.generators
    # E[ad(a) ad(a)] = sum_ij Ca_ij G_i G_j
    Aa = np.einsum("ij,ikl,jlm->km", Ca, G, G)
    Ab = np.einsum("ij,ikl,jlm->km", Cb, G, G)
    # E[ad(a) Cb ad(a)^T] = sum_ij Ca_ij G_i Cb G_j^T
    B = np.einsum("ij,ikl,lm,jnm->kn", Ca, G, Cb, G)
    C = Ca + Cb + 0.25 * B + (Aa @ Cb + Cb @ Aa.T + Ab @ Ca + Ca @ Ab.T) / 12.0
    return _sym(C)


def _weighted_manifold_moments(
    g: Group, R: np.ndarray, t: np.ndarray, w: np.ndarray, iters: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``mu`` (tangent at the identity, the set's frame) and covariance about
    ``Exp(mu)`` of weighted poses ``(R, t)``: Gauss-Newton on ``sum_k w_k Log(Exp(mu)^-1 X_k) = 0``.
    """
    mu = np.zeros(g.dof)
    e = g.log(R, t)
    for _ in range(iters):
        delta = w @ e
        if not np.any(np.abs(delta) > 1e-14):
            break
        Rm, tm = g.exp(mu)
        Rn, tn = g.compose(Rm, tm, *g.exp(delta))
        mu = g.log(Rn, tn)
        Ri, ti = g.inverse(Rn, tn)
        e = g.log(*g.compose(Ri, ti, R, t))
    delta = w @ e
    d = e - delta
    C = np.einsum("k,ki,kj->ij", w, d, d)
    if np.any(np.abs(delta) > 1e-14):
        Rm, tm = g.exp(mu)
        mu = g.log(*g.compose(Rm, tm, *g.exp(delta)))
    return mu, _sym(C)


def _pair_points(g: Group, Ca: np.ndarray, Cb: np.ndarray, z: np.ndarray):
    """Poses ``Exp(a_k) Exp(b_k)`` for standard-normal rows ``z`` (m, 2 dof)."""
    d = g.dof
    a = z[:, :d] @ _sqrt_psd(Ca).T
    b = z[:, d:] @ _sqrt_psd(Cb).T
    return g.compose(*g.exp(a), *g.exp(b))


def _sigma_point(g: Group, Ca: np.ndarray, Cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z, w = unscented(2 * g.dof)
    R, t = _pair_points(g, Ca, Cb, np.asarray(z))
    return _weighted_manifold_moments(g, R, t, np.asarray(w))


def monte_carlo_samples(
    g: Group, Ca: np.ndarray, Cb: np.ndarray, n_samples: int, rng: np.random.Generator
) -> np.ndarray:
    """Tangent samples ``Log(Exp(a) Exp(b))`` (n, dof), drawn in chunks."""
    out = np.empty((n_samples, g.dof))
    La, Lb = _sqrt_psd(Ca), _sqrt_psd(Cb)
    for s in range(0, n_samples, _MC_CHUNK):
        m = min(_MC_CHUNK, n_samples - s)
        a = rng.standard_normal((m, g.dof)) @ La.T
        b = rng.standard_normal((m, g.dof)) @ Lb.T
        out[s : s + m] = g.log(*g.compose(*g.exp(a), *g.exp(b)))
    return out


def tangent_moments(
    g: Group, f: np.ndarray, iters: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moments of equally weighted tangent samples ``f`` (n, dof) taken about the identity.

    Returns ``(mu, C, S0)``: the manifold mean ``Exp(mu)`` (Gauss-Newton on the sample mean
    of ``Log``), the covariance about it, and the raw second moment ``E[f f^T]`` about the
    identity (what a method that does not move the mean should be compared with).
    Chunked, so ``f`` may hold millions of samples.
    """
    n = f.shape[0]
    S0 = np.zeros((g.dof, g.dof))
    for s in range(0, n, _MC_CHUNK):
        c = f[s : s + _MC_CHUNK]
        S0 += c.T @ c
    S0 /= n
    mu = f.mean(axis=0)
    for it in range(iters + 1):
        Ri, ti = g.inverse(*g.exp(mu))
        tot = np.zeros(g.dof)
        S = np.zeros((g.dof, g.dof))
        for s in range(0, n, _MC_CHUNK):
            e = g.log(*g.compose(Ri, ti, *g.exp(f[s : s + _MC_CHUNK])))
            tot += e.sum(axis=0)
            S += e.T @ e
        delta = tot / n
        if it == iters or not np.any(np.abs(delta) > 1e-12):
            C = S / n - np.outer(delta, delta)
            break
        mu = g.log(*g.compose(*g.exp(mu), *g.exp(delta)))
    return mu, _sym(C), _sym(S0)


def _monte_carlo(
    g: Group, Ca: np.ndarray, Cb: np.ndarray, n_samples: int, seed: Any
) -> tuple[np.ndarray, np.ndarray]:
    n = int(n_samples)
    if n < 2:
        raise ValueError(f"n_samples: need at least 2 Monte Carlo samples, got {n_samples}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    f = monte_carlo_samples(g, Ca, Cb, n, rng)
    mu, C, _ = tangent_moments(g, f)
    return mu, C


# --------------------------------------------------------------------------------------
# Rao-Blackwellized cubature
# --------------------------------------------------------------------------------------


class _RBParts:
    """Per-input pieces of the conditional Gaussian of the translation given the rotation."""

    __slots__ = ("F", "G", "P")

    def __init__(self, g: Group, C: np.ndarray) -> None:
        k = g.tdim
        Cpp, Crp, Crr = C[k:, k:], C[:k, k:], C[:k, :k]
        self.F = _sqrt_psd(Cpp)  # phi = F u, u ~ N(0, I)
        self.G = Crp @ _pinv_psd(Cpp)  # E[rho | phi] = G phi
        self.P = _sym(Crr - self.G @ Crp.T)  # Cov[rho | phi]


def _rb_eval(
    g: Group,
    pa: _RBParts,
    pb: _RBParts,
    u: np.ndarray,
    w: np.ndarray,
    Rc: np.ndarray,
    tc: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """First and second moments of ``e = Log(C Exp(a) Exp(b))`` for the fixed pose
    ``C = (Rc, tc)``: rotations from the rule ``(u, w)``, translations in closed form."""
    r = g.rdim
    phia = u[:, :r] @ pa.F.T
    phib = u[:, r:] @ pb.F.T
    Ra, Rb = g.rexp(phia), g.rexp(phib)
    Va, Vb = g.vmat(phia), g.vmat(phib)
    RcRa = Rc @ Ra
    ephi = g.rlog(RcRa @ Rb)
    Vi = g.vmat_inv(ephi)
    Ba = Vi @ (Rc @ Va)  # d rho / d rho_a
    Bb = Vi @ (RcRa @ Vb)  # d rho / d rho_b
    ma = phia @ pa.G.T
    mb = phib @ pb.G.T
    m = np.einsum("kij,j->ki", Vi, tc)
    m += np.einsum("kij,kj->ki", Ba, ma)
    m += np.einsum("kij,kj->ki", Bb, mb)
    # E[P] = sum_k w_k (Ba Pa Ba^T + Bb Pb Bb^T)
    EP = np.einsum("k,kij,jl,kml->im", w, Ba, pa.P, Ba)
    EP += np.einsum("k,kij,jl,kml->im", w, Bb, pb.P, Bb)
    e = np.concatenate([m, ephi], axis=1)
    mean = w @ e
    S = np.einsum("k,ki,kj->ij", w, e, e)
    k = g.tdim
    S[:k, :k] += EP
    return mean, S


def _rb_cubature(
    g: Group, Ca: np.ndarray, Cb: np.ndarray, nodes: int, prune: float, evals: int
) -> tuple[np.ndarray, np.ndarray]:
    u, w = gauss_hermite(2 * g.rdim, nodes, prune)
    pa, pb = _RBParts(g, Ca), _RBParts(g, Cb)
    k = g.tdim
    Rc = np.eye(k)
    tc = np.zeros(k)
    mu = np.zeros(g.dof)
    for it in range(evals):
        mean, S = _rb_eval(g, pa, pb, u, w, Rc, tc)
        if it == evals - 1:
            break
        # move the centre to Exp(mu) Exp(mean) and re-evaluate about it
        mu = g.log(*g.compose(*g.exp(mu), *g.exp(mean)))
        Rc, tc = g.inverse(*g.exp(mu))
    C = S - np.outer(mean, mean)
    if np.any(np.abs(mean) > 1e-14):
        mu = g.log(*g.compose(*g.exp(mu), *g.exp(mean)))
    return mu, _sym(C)


# --------------------------------------------------------------------------------------
# dispatcher
# --------------------------------------------------------------------------------------


def exp_product_moments(
    g: Group,
    Ca: np.ndarray,
    Cb: np.ndarray,
    method: str = DEFAULT_METHOD,
    *,
    n_samples: int = 100_000,
    seed: Any = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean shift ``mu`` and covariance of ``xi = Log(Exp(a) Exp(b))``.

    ``a ~ N(0, Ca)``, ``b ~ N(0, Cb)`` independent, tangents in the group's order. The
    distribution is summarized as ``Exp(a) Exp(b) = Exp(mu) Exp(e)``, ``e ~ N(0, C)``;
    ``mu`` is zero for the methods that do not correct the mean. ``n_samples`` and
    ``seed`` (an int or a ``numpy.random.Generator``) apply to ``monte_carlo`` only.
    """
    if method == "first_order" or method == "second_order":
        return np.zeros(g.dof), Ca + Cb
    if method == "fourth_order":
        return np.zeros(g.dof), _fourth_order_cov(g, Ca, Cb)
    if method == "cubature" or method == "precise":
        nodes, prune, evals = _RULES[g.dof][method]
        return _rb_cubature(g, Ca, Cb, nodes, prune, evals)
    if method == "sigma_point":
        return _sigma_point(g, Ca, Cb)
    if method == "monte_carlo":
        return _monte_carlo(g, Ca, Cb, n_samples, seed)
    check_method(method)
    raise AssertionError("unreachable")
