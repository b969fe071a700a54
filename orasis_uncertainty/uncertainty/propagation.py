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
    covariance is only second-order accurate for compounding (docs/conventions.md).
``monte_carlo``
    ``n_samples`` seeded samples (``seed``), chunked; mean on the manifold (Gauss-Newton
    iterations of the sample mean of ``Log``) and the covariance about it.
``cubature`` and ``precise``
    Rao-Blackwellized cubature, exact in the translations. Given the two rotation
    perturbations, ``Exp(a) Exp(b)`` has translation ``V_a rho_a + R_a V_b rho_b``, which is
    linear in the translation noise ``(rho_a, rho_b)``; conditioned on the rotations that
    noise is Gaussian, so the translation part of the moments is integrated in closed
    form, and only the rotations (2 dims on SE(2), 6 on SE(3)) are integrated numerically
    with positive-weight rules. The mean is corrected: Gauss-Newton steps move it to the
    point where the expected ``Log`` vanishes (re-evaluating about it until the shift is
    below ``_MEAN_TOL``, at most ``evals`` times; the last residual shift is applied to
    first order), and the covariance is taken about it.

    SE(2): the headings add exactly, so the wrap-around of ``Log`` at +-pi is a jump in
    the single variable ``s = theta_a + theta_b``; ``s`` is integrated by composite
    Gauss-Legendre panels split at the jumps (:func:`_se2_heading_rule`), the other heading
    direction by Gauss-Hermite. ``cubature``: panels of 1 std, 4 x 8 nodes per panel, at
    most 2 evaluations; ``precise``: panels of 0.5 std, 6 x 12 nodes, at most 6.
    SE(3): tensor Gauss-Hermite over the six rotation coordinates, ``cubature`` 3^6 = 729
    nodes; ``precise`` 4^6 pruned to the 2688 nodes of weight >= 1e-3 of the largest,
    averaged over two fixed orthogonal transforms of the node set (5376 nodes,
    :func:`_rotated_rule`); one evaluation (the wrap-around surface of ``Log`` is not
    aligned with any coordinate there, which the averaged copies decorrelate from the grid).
``default``
    What ``a @ b`` uses: :data:`DEFAULTS`, chosen as the most accurate method within about
    1 ms per compound: ``cubature`` on SE(2) (it corrects the mean), ``fourth_order`` on
    SE(3) (it keeps the nominal mean).

Costs, per compound of two transforms: ``first_order`` / ``second_order`` O(d^2);
``fourth_order`` O(d^5) from the structure constants (d = 3 or 6); ``sigma_point`` 4 d + 1
group evaluations; ``cubature`` / ``precise`` the node counts above, each a fixed number of
numpy passes; ``monte_carlo`` O(n_samples). The measured accuracy and time of every method
against seeded Monte Carlo, and why the defaults are what they are, are in
docs/propagation.md (``bench/bench_propagation_accuracy.py``).

Inversion is exact for every method in this convention: ``(M Exp(xi))^-1 = M^-1
Exp(-Ad(M) xi)``, so the covariance of the inverse is ``Ad(M) C Ad(M)^T`` with no
approximation (:func:`inverse_cov`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Literal, get_args

import numpy as np

from orasis_uncertainty.geometry import se2, se3, so3
from orasis_uncertainty.geometry.pairs import PairGroup, product_log, quat_exp, quat_product
from orasis_uncertainty.uncertainty.cubature import gauss_hermite, unscented

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "Method",
    "check_method",
    "exp_product_moments",
    "first_order_batch_se2",
    "first_order_batch_se3",
    "inverse_cov",
    "se2_first_order_cov",
]

#: A propagation method's name (a plain string at run time; a typed name for the checker).
Method = Literal[
    "default",
    "first_order",
    "second_order",
    "fourth_order",
    "sigma_point",
    "monte_carlo",
    "cubature",
    "precise",
]
METHODS: tuple[Method, ...] = get_args(Method)
#: The name ``a @ b`` uses; it resolves per group through :data:`DEFAULTS`.
DEFAULT_METHOD: Method = "default"
#: The method ``"default"`` resolves to, per group (module docstring; docs/propagation.md).
DEFAULTS: dict[str, Method] = {"SE2": "cubature", "SE3": "fourth_order"}

# Gauss-Hermite nodes per rotation axis, pruning threshold, and number of evaluations
# (1: one evaluation at the nominal mean, the chart moved to the corrected mean to first
# order; k > 1: re-evaluated about the corrected mean k - 1 times).
_RULES: dict[int, dict[str, tuple[tuple[float, ...], int]]] = {
    3: {"cubature": ((1.0, 4, 8), 2), "precise": ((0.5, 6, 12), 6)},
    6: {"cubature": ((3, 0.0), 1), "precise": ((4, 1e-3, 2), 1)},
}

_MC_CHUNK = 200_000
_MEAN_TOL = 1e-4


def check_method(method: str) -> Method:
    """Return ``method`` if it is a known method name, else raise ValueError naming it."""
    if method not in METHODS:
        raise ValueError(
            f"method: unknown propagation method {method!r}; expected one of {METHODS}"
        )
    return method


def inverse_cov(Ad_M: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Exact covariance of ``T^-1`` for ``T = M Exp(xi)``: ``Ad(M) C Ad(M)^T``."""
    return Ad_M @ C @ np.swapaxes(Ad_M, -1, -2)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def sqrt_psd(C: np.ndarray) -> np.ndarray:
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


def _fourth_order_cov(g: PairGroup, Ca: np.ndarray, Cb: np.ndarray) -> np.ndarray:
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
    g: PairGroup, R: np.ndarray, t: np.ndarray, w: np.ndarray, iters: int = 4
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


def _pair_points(g: PairGroup, Ca: np.ndarray, Cb: np.ndarray, z: np.ndarray):
    """Poses ``Exp(a_k) Exp(b_k)`` for standard-normal rows ``z`` (m, 2 dof)."""
    d = g.dof
    a = z[:, :d] @ sqrt_psd(Ca).T
    b = z[:, d:] @ sqrt_psd(Cb).T
    return g.compose(*g.exp(a), *g.exp(b))


def _sigma_point(g: PairGroup, Ca: np.ndarray, Cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z, w = unscented(2 * g.dof)
    R, t = _pair_points(g, Ca, Cb, np.asarray(z))
    return _weighted_manifold_moments(g, R, t, np.asarray(w))


def monte_carlo_samples(
    g: PairGroup, Ca: np.ndarray, Cb: np.ndarray, n_samples: int, rng: np.random.Generator
) -> np.ndarray:
    """Tangent samples ``Log(Exp(a) Exp(b))`` (n, dof), ``a ~ N(0, Ca)``, ``b ~ N(0, Cb)``,
    drawn in chunks from ``rng``."""
    out = np.empty((n_samples, g.dof))
    La, Lb = sqrt_psd(Ca), sqrt_psd(Cb)
    for s in range(0, n_samples, _MC_CHUNK):
        m = min(_MC_CHUNK, n_samples - s)
        a = rng.standard_normal((m, g.dof)) @ La.T
        b = rng.standard_normal((m, g.dof)) @ Lb.T
        out[s : s + m] = product_log(g, a, b, None)
    return out


def tangent_moments(
    g: PairGroup, f: np.ndarray, iters: int = 10
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moments of equally weighted tangent samples ``f`` (n, dof) taken about the identity.

    Returns ``(mu, C, S0)``: the manifold mean ``Exp(mu)`` (Gauss-Newton on the sample mean
    of ``Log(Exp(mu)^-1 Exp(f))``), the covariance about it, and the raw second moment
    ``E[f f^T]`` about the identity (what a method that keeps the mean should be compared
    with). Chunked, so ``f`` may hold millions of samples.
    """
    n = f.shape[0]
    S0 = np.zeros((g.dof, g.dof))
    for s in range(0, n, _MC_CHUNK):
        c = f[s : s + _MC_CHUNK]
        S0 += c.T @ c
    S0 /= n
    mu = f.mean(axis=0)
    for it in range(iters + 1):
        tot = np.zeros(g.dof)
        S = np.zeros((g.dof, g.dof))
        for s in range(0, n, _MC_CHUNK):
            e = product_log(g, f[s : s + _MC_CHUNK], None, -mu)
            tot += e.sum(axis=0)
            S += e.T @ e
        delta = tot / n
        if it == iters or not np.any(np.abs(delta) > 1e-9):
            C = S / n - np.outer(delta, delta)
            break
        mu = product_log(g, mu[None, :], delta[None, :], None)[0]
    return mu, _sym(C), _sym(S0)


def _monte_carlo(
    g: PairGroup, Ca: np.ndarray, Cb: np.ndarray, n_samples: int, seed: Any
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

    __slots__ = ("F", "G", "L", "P")

    def __init__(self, g: PairGroup, C: np.ndarray) -> None:
        k = g.tdim
        Cpp, Crp, Crr = C[k:, k:], C[:k, k:], C[:k, :k]
        if g.rdim == 1:  # SE(2): a scalar heading variance
            v = float(Cpp[0, 0])
            self.F = np.array([[np.sqrt(max(v, 0.0))]])
            self.G = Crp / v if v > 0.0 else np.zeros_like(Crp)
        else:
            self.F = sqrt_psd(Cpp)  # phi = F u, u ~ N(0, I)
            self.G = Crp @ _pinv_psd(Cpp)  # E[rho | phi] = G phi
        self.P = _sym(Crr - self.G @ Crp.T)  # Cov[rho | phi]
        self.L = sqrt_psd(self.P)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis 0 of stacked vectors (3, ...) (broadcasting)."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _rb_eval3(
    pa: _RBParts,
    pb: _RBParts,
    u: np.ndarray,
    w: np.ndarray,
    left: np.ndarray,
):
    """SE(3) Rao-Blackwellized evaluation, element-wise on stacked (3, K, m) vectors.

    For ``e = Log(Exp(left) Exp(a) Exp(b))`` with rotations ``phi_a = F_a u_a``,
    ``phi_b = F_b u_b`` from the rule, the translation part is ``Vi (t_c + R_c (V_a rho_a +
    R_a V_b rho_b))`` with ``rho ~ N(G phi, L L^T)`` given the rotation; its conditional mean
    and the columns ``Vi R_c V_a L_a``, ``Vi R_c R_a V_b L_b`` go through one pipeline.
    Returns the weighted first moment (6,) and second moment (6, 6) of ``e``.
    """
    m = u.shape[0]
    phia = pa.F @ u[:, :3].T  # (3, m)
    phib = pb.F @ u[:, 3:].T
    t2a = np.einsum("im,im->m", phia, phia)
    t2b = np.einsum("im,im->m", phib, phib)
    _, Ba, Ca = so3.exp_coeffs(t2a, np.sqrt(t2a))
    _, Bb, Cb = so3.exp_coeffs(t2b, np.sqrt(t2b))
    # V_a [G_a phi_a, L_a]   and   V_b [G_b phi_b, L_b]
    Xa = np.empty((3, 4, m))
    Xa[:, 0] = pa.G @ phia
    Xa[:, 1:] = pa.L[:, :, None]
    Xb = np.empty((3, 4, m))
    Xb[:, 0] = pb.G @ phib
    Xb[:, 1:] = pb.L[:, :, None]
    pa1, pb1 = phia[:, None, :], phib[:, None, :]
    c = _cross3(pa1, Xa)
    Za = Xa + Ba * c + Ca * _cross3(pa1, c)
    c = _cross3(pb1, Xb)
    Zb = Xb + Bb * c + Cb * _cross3(pb1, c)
    # quaternions of the rotations; R_a applied to Zb
    ta, tb = np.sqrt(t2a), np.sqrt(t2b)
    sa = np.where(ta < 1e-3, 0.5 - t2a / 48.0, np.sin(0.5 * ta) / np.where(ta < 1e-3, 1.0, ta))
    sb = np.where(tb < 1e-3, 0.5 - t2b / 48.0, np.sin(0.5 * tb) / np.where(tb < 1e-3, 1.0, tb))
    qav, qaw = phia * sa, np.cos(0.5 * ta)
    qbv, qbw = phib * sb, np.cos(0.5 * tb)
    qa1 = qav[:, None, :]
    c = _cross3(qa1, Zb)
    Zb = Zb + 2.0 * (qaw * c + _cross3(qa1, c))
    # stack: [conditional mean, V_a L_a columns, R_a V_b L_b columns], then R_c and t_c
    Z = np.empty((3, 7, m))
    Z[:, 0] = Za[:, 0] + Zb[:, 0]
    Z[:, 1:4] = Za[:, 1:]
    Z[:, 4:] = Zb[:, 1:]
    Rc, tc = se3.exp(left)
    Z = np.tensordot(Rc, Z, axes=(1, 0))
    Z[:, 0] += tc[:, None]
    # rotation: q = q_c q_a q_b, e_phi = log
    lq = quat_exp(left[None, :])
    qc = tuple(float(v[0]) for v in lq[:4])
    d = quat_product(qc, (*qav, qaw))  # q_c q_a
    qx, qy, qz, qw = quat_product(d, (*qbv, qbw))  # (q_c q_a) q_b
    sgn = np.where(qw < 0.0, -1.0, 1.0)
    qv = np.stack([qx, qy, qz]) * sgn
    qw = qw * sgn
    nv = np.sqrt(np.einsum("im,im->m", qv, qv))
    th = 2.0 * np.arctan2(nv, qw)
    small = nv < 1e-8
    ratio = np.where(small, 2.0 / np.where(small, qw, 1.0), th / np.where(small, 1.0, nv))
    ephi = qv * ratio
    D = so3.log_coeff(th * th, th)
    e1 = ephi[:, None, :]
    c1 = _cross3(e1, Z)
    c2 = _cross3(e1, c1)
    return _rb_moments(Z - 0.5 * c1 + D * c2, ephi, w)


def _rb_moments(Z: np.ndarray, ephi: np.ndarray, w: np.ndarray):
    """First and second moments from the stacked translation pipeline ``Z`` (3, 7, m)
    (conditional mean, then the conditional-covariance factor columns) and the rotation
    parts ``ephi`` (r, m)."""
    k = Z.shape[0]
    E = np.concatenate([Z[:, 0], ephi], axis=0)
    Y = (Z[:, 1:] * np.sqrt(w)).reshape(k, -1)
    mean = E @ w
    S = (E * w) @ E.T
    S[:k, :k] += Y @ Y.T
    return mean, S


def _rb_eval2(
    pa: _RBParts,
    pb: _RBParts,
    tha: np.ndarray,
    thb: np.ndarray,
    w: np.ndarray,
    left: np.ndarray,
):
    """SE(2) Rao-Blackwellized evaluation at heading perturbations ``tha``, ``thb`` (m,)
    with weights ``w``, element-wise on stacked (2, K, m) vectors (planar rotations
    commute: the headings add). Same quantities as :func:`_rb_eval3`."""
    m = tha.shape[0]
    lc = se2.exp(left)
    cc, sc = float(np.cos(lc[2])), float(np.sin(lc[2]))
    eth = se2.wrap_angle(lc[2] + tha + thb)
    h = 0.5 * eth
    al = se2.half_angle_cot(eth)
    aa, ba, _, _ = se2.jacobian_coeffs(tha)
    ab, bb, _, _ = se2.jacobian_coeffs(thb)
    ca, sa = np.cos(tha), np.sin(tha)
    # [G_a tha, L_a] and [G_b thb, L_b] as (2, 3, m)
    Xa = np.empty((2, 3, m))
    Xa[:, 0] = pa.G[:, :1] * tha
    Xa[:, 1:] = pa.L[:, :, None]
    Xb = np.empty((2, 3, m))
    Xb[:, 0] = pb.G[:, :1] * thb
    Xb[:, 1:] = pb.L[:, :, None]
    # V(tha) Xa ; R(tha) V(thb) Xb
    Za = np.stack([aa * Xa[0] - ba * Xa[1], ba * Xa[0] + aa * Xa[1]])
    y0, y1 = ab * Xb[0] - bb * Xb[1], bb * Xb[0] + ab * Xb[1]
    Zb = np.stack([ca * y0 - sa * y1, sa * y0 + ca * y1])
    Z = np.empty((2, 5, m))
    Z[:, 0] = Za[:, 0] + Zb[:, 0]
    Z[:, 1:3] = Za[:, 1:]
    Z[:, 3:] = Zb[:, 1:]
    # R_c, + t_c on the mean, then V(e)^-1 = [[al, h], [-h, al]]
    z0 = cc * Z[0] - sc * Z[1]
    z1 = sc * Z[0] + cc * Z[1]
    z0[0] += lc[0]
    z1[0] += lc[1]
    Z = np.stack([al * z0 + h * z1, al * z1 - h * z0])
    return _rb_moments(Z, eth[None, :], w)


@lru_cache(maxsize=8)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(n)


def _se2_heading_rule(
    sa: float, sb: float, theta_c: float, panel: float, gl: int, zn: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integration rule for independent headings ``tha ~ N(0, sa^2)``, ``thb ~ N(0, sb^2)``
    that respects the wrap-around of ``theta_c + tha + thb`` at +-pi.

    The sum ``s = tha + thb ~ N(0, ss^2)`` carries the discontinuity: it is integrated by
    composite Gauss-Legendre (``gl`` nodes per panel of width about ``panel * ss`` over
    +-8 ss, panels split at every ``s = +-pi - theta_c + 2 pi k``) against the normal density;
    ``tha`` given ``s`` is normal, ``tha = (sa^2 / ss^2) s + (sa sb / ss) z``, and ``z`` is
    integrated by ``zn``-node Gauss-Hermite. Returns ``(tha, thb, weights)``.
    """
    ss2 = sa * sa + sb * sb
    if ss2 == 0.0:
        return np.zeros(1), np.zeros(1), np.ones(1)
    ss = float(np.sqrt(ss2))
    lo, hi = -8.0 * ss, 8.0 * ss
    k0 = int(np.floor((lo + np.pi + theta_c) / (2 * np.pi)))
    k1 = int(np.ceil((hi + np.pi + theta_c) / (2 * np.pi)))
    cuts = -np.pi - theta_c + 2 * np.pi * np.arange(k0, k1 + 1)
    grid = np.linspace(lo, hi, int(np.ceil(16.0 / panel)) + 1)
    edges = np.unique(np.concatenate([grid, cuts[(cuts > lo) & (cuts < hi)]]))
    x, wx = _gauss_legendre(gl)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    pts = [(mid[:, None] + half[:, None] * x[None, :]).ravel()]
    wts = [(half[:, None] * wx[None, :]).ravel()]
    sv = np.concatenate(pts)
    ws = np.concatenate(wts) * np.exp(-0.5 * sv * sv / ss2)
    ws /= ws.sum()
    zu, zw = gauss_hermite(1, zn)
    z = zu[:, 0]
    tha = (sa * sa / ss2) * sv[:, None] + (sa * sb / ss) * z[None, :]
    thb = sv[:, None] - tha
    return tha.ravel(), thb.ravel(), (ws[:, None] * zw[None, :]).ravel()


@lru_cache(maxsize=8)
def _rotated_rule(nodes: int, prune: float, copies: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The tensor Gauss-Hermite rule in 6 dims, or (``copies`` > 1) the average of
    ``copies`` copies of it under fixed orthogonal transforms of R^6 (drawn once from
    ``default_rng(0)``). Each copy is exact for the same total polynomial degree; averaging
    them decorrelates the node grid from the wrap-around surface of the principal ``Log``
    (a jump the rule cannot resolve).
    """
    u, w = gauss_hermite(6, nodes, prune)
    if copies == 1:
        return u, w
    rng = np.random.default_rng(0)
    Qs = [np.linalg.qr(rng.standard_normal((6, 6)))[0] for _ in range(copies)]
    pts = np.concatenate([u @ Q.T for Q in Qs])
    wts = np.concatenate([w] * copies) / copies
    pts.setflags(write=False)
    wts.setflags(write=False)
    return pts, wts


def _rb_cubature(
    g: PairGroup, Ca: np.ndarray, Cb: np.ndarray, rule: tuple, evals: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rao-Blackwellized cubature (module docstring): ``evals`` evaluations, the first
    about the nominal mean, each next one about the mean corrected by the previous; with
    one evaluation the chart is moved to the corrected mean to first order. ``rule``:
    SE(3) ``(nodes, prune[, copies])`` of :func:`_rotated_rule`; SE(2) ``(panel, gl, zn)``
    of :func:`_se2_heading_rule`. ``evals`` is a maximum: the iteration stops once the
    mean shift found is below ``_MEAN_TOL``."""
    pa, pb = _RBParts(g, Ca), _RBParts(g, Cb)
    mu = np.zeros(g.dof)
    if g.rdim == 3:
        u, w = _rotated_rule(*rule)
    for it in range(evals):
        if g.rdim == 3:
            mean, S = _rb_eval3(pa, pb, u, w, -mu)
        else:
            tha, thb, w2 = _se2_heading_rule(pa.F[0, 0], pb.F[0, 0], -float(mu[2]), *rule)
            mean, S = _rb_eval2(pa, pb, tha, thb, w2, -mu)
        if it == evals - 1 or float(np.max(np.abs(mean))) < _MEAN_TOL:
            break
        mu = product_log(g, mu[None, :], mean[None, :], None)[0]
    C = S - np.outer(mean, mean)
    if np.any(np.abs(mean) > 1e-14):
        mu = product_log(g, mu[None, :], mean[None, :], None)[0]
        # the residual shift: move the chart to the corrected mean to first order,
        # Exp(mean + d) ~= Exp(mean) Exp(Jr(mean) d)
        J = (se3 if g.rdim == 3 else se2).right_jacobian(mean)
        C = J @ C @ J.T
    return mu, _sym(C)


# --------------------------------------------------------------------------------------
# vectorized first-order compounding of batches (chunked so temporaries stay in cache)
# --------------------------------------------------------------------------------------

_BATCH_CHUNK = 4096
_BATCH_CHUNK_SE3 = 1024


def se2_first_order_cov(c: Any, s: Any, u: Any, v: Any, a: Any, b: Any) -> tuple:
    """Upper triangle ``(r00, r01, r02, r11, r12, r22)`` of ``A C1 A^T + C2``, ``A =
    Ad(p2^-1) = [[c, s, u], [-s, c, v], [0, 0, 1]]`` (``c, s`` of p2's heading, ``u = s x2 -
    c y2``, ``v = c x2 + s y2``), from the upper triangles ``a`` of C1 and ``b`` of C2 in the
    same order. Floats (one pair, the scalar hot path) or arrays (a batch, element-wise)."""
    a00, a01, a02, a11, a12, a22 = a
    b00, b01, b02, b11, b12, b22 = b
    # rows of A C1 (the third is C1's third row)
    p00 = c * a00 + s * a01 + u * a02
    p01 = c * a01 + s * a11 + u * a12
    p02 = c * a02 + s * a12 + u * a22
    p10 = c * a01 - s * a00 + v * a02
    p11 = c * a11 - s * a01 + v * a12
    p12 = c * a12 - s * a02 + v * a22
    return (
        c * p00 + s * p01 + u * p02 + b00,
        c * p01 - s * p00 + v * p02 + b01,
        p02 + b02,
        c * p11 - s * p10 + v * p12 + b11,
        p12 + b12,
        a22 + b22,
    )


def first_order_batch_se2(
    p1: np.ndarray, C1: np.ndarray, p2: np.ndarray, C2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """First-order compounding of N SE(2) pairs: poses (N, 3), covariances (N, 3, 3).

    ``C = A C1 A^T + C2`` with ``A = Ad(p2^-1) = [[c, s, s x2 - c y2], [-s, c, c x2 + s y2],
    [0, 0, 1]]`` written out element-wise on contiguous (component, chunk) copies (no
    small-matrix products); ``C1``, ``C2`` are read as symmetric (upper triangle). Returns
    the composed poses and the covariances (new arrays).
    """
    n = p1.shape[0]
    P = np.empty((n, 3))
    C = np.empty((n, 3, 3))
    for s0 in range(0, n, _BATCH_CHUNK):
        sl = slice(s0, min(n, s0 + _BATCH_CHUNK))
        k = sl.stop - s0
        P[sl] = se2.compose(p1[sl], p2[sl])
        q = p2[sl].T.copy()
        A1 = C1[sl].reshape(k, 9).T.copy()
        A2 = C2[sl].reshape(k, 9).T
        x2, y2, th = q
        c, s = np.cos(th), np.sin(th)
        u = s * x2
        u -= c * y2
        v = c * x2
        v += s * y2
        upper = (0, 1, 2, 4, 5, 8)
        r = se2_first_order_cov(c, s, u, v, [A1[i] for i in upper], [A2[i] for i in upper])
        out = np.empty((9, k))
        for i, ri in zip(upper, r, strict=True):
            out[i] = ri
        out[3] = out[1]
        out[6] = out[2]
        out[7] = out[5]
        C[sl].reshape(k, 9)[:] = out.T
    return P, C


def first_order_batch_se3(
    R1: np.ndarray,
    t1: np.ndarray,
    C1: np.ndarray,
    R2: np.ndarray,
    t2: np.ndarray,
    C2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order compounding of N SE(3) pairs: ``C = A C1 A^T + C2``,
    ``A = Ad(T2^-1) = [[R2^T, -R2^T [t2]x], [0, R2^T]]``, applied chunk by chunk. ``A^T =
    [[R2, 0], [[t2]x R2, R2]]`` is filled from contiguous copies, then ``M = C1 A^T`` and
    ``C = (A^T)^T M`` (two batched 6x6 products per pair). Returns the composed rotations
    (N, 3, 3), translations (N, 3) and the covariances (N, 6, 6)."""
    n = R1.shape[0]
    R = np.empty((n, 3, 3))
    t = np.empty((n, 3))
    C = np.empty((n, 6, 6))
    K = min(n, _BATCH_CHUNK_SE3)
    At = np.zeros((K, 6, 6))
    M = np.empty((K, 6, 6))
    for s0 in range(0, n, K):
        e0 = min(n, s0 + K)
        k = e0 - s0
        sl = slice(s0, e0)
        r2, q = R2[sl], t2[sl]
        np.matmul(R1[sl], r2, out=R[sl])
        np.einsum("kij,kj->ki", R1[sl], q, out=t[sl])
        t[sl] += t1[sl]
        Atk = At[:k]
        Atk[:, :3, :3] = r2
        Atk[:, 3:, 3:] = r2
        np.matmul(so3.hat(q), r2, out=Atk[:, 3:, :3])  # [t2]x R2
        Mk = M[:k]
        np.matmul(C1[sl], Atk, out=Mk)
        Ck = C[sl]
        np.matmul(np.swapaxes(Atk, 1, 2), Mk, out=Ck)
        Ck += C2[sl]
    return R, t, C


# --------------------------------------------------------------------------------------
# dispatcher
# --------------------------------------------------------------------------------------


def exp_product_moments(
    g: PairGroup,
    Ca: np.ndarray,
    Cb: np.ndarray,
    method: Method = DEFAULT_METHOD,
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
    if method == "default":
        method = DEFAULTS[g.name]
    if method in ("first_order", "second_order"):
        return np.zeros(g.dof), Ca + Cb
    if method == "fourth_order":
        return np.zeros(g.dof), _fourth_order_cov(g, Ca, Cb)
    if method in ("cubature", "precise"):
        rule, evals = _RULES[g.dof][method]
        return _rb_cubature(g, Ca, Cb, rule, evals)
    if method == "sigma_point":
        return _sigma_point(g, Ca, Cb)
    if method == "monte_carlo":
        return _monte_carlo(g, Ca, Cb, n_samples, seed)
    check_method(method)
    raise AssertionError("unreachable")
