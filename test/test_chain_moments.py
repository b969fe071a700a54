"""chain_moments: exact chain moments against independent references and Monte Carlo.

Monte Carlo references are seeded (numpy PCG64) and state their chain counts; tolerances
are z-scores against each moment's own Monte Carlo standard error.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.uncertainty.chain import (
    chain_first_order,
    chain_moments,
    chain_moments_from_increments,
    eigenvalue_ratio,
    se2_increment_nodes,
    simulate_chains,
    theta_limit,
)

Z_MAX = 4.5  # z-score bound per moment (about 60 moments compared in all)

MEAN = np.array([1.0, 0.2, 0.1])


def _cov(s_theta: float) -> np.ndarray:
    """A full (x, y, theta) covariance with position-heading correlation."""
    sx, sy = 0.1, 0.15
    rho_xy, rho_xt, rho_yt = 0.3, 0.4, -0.35
    sd = np.array([sx, sy, s_theta])
    R = np.array([[1.0, rho_xy, rho_xt], [rho_xy, 1.0, rho_yt], [rho_xt, rho_yt, 1.0]])
    return R * np.outer(sd, sd)


def _zscores(moments, i, pos, head):
    """z-scores of mean, covariance, heading moment and cross covariance at checkpoint i."""
    P = pos[i]
    N = P.shape[0]
    out = []
    m = P.mean(axis=0)
    out += list((m - moments.mean[i]) / (P.std(axis=0) / np.sqrt(N)))
    D = P - m
    for a, b in ((0, 0), (1, 1), (0, 1)):
        q = D[:, a] * D[:, b]
        out.append((q.mean() - moments.cov[i][a, b]) / (q.std() / np.sqrt(N)))
    u = np.exp(1j * head[i])
    for part in (np.real, np.imag):
        out.append(
            (part(u).mean() - part(moments.heading_moment[i])) / (part(u).std() / np.sqrt(N))
        )
    dh = head[i] - head[i].mean()
    for a in (0, 1):
        q = D[:, a] * dh
        out.append((q.mean() - moments.position_heading_cov[i][a]) / (q.std() / np.sqrt(N)))
    return np.array(out)


def _reference_by_double_sums(mean, cov, n):
    """Independent O(n^2) reference: forward expansion S_n = sum_k e^{i Phi_{k-1}} z_k.

    E[S^2] and E|S|^2 are summed term by term over pairs (j, k) with the Gaussian
    characteristic function, then centred. Independent of the recursion in chain.py.
    """
    mt, s2 = mean[2], cov[2, 2]
    mu = complex(mean[0], mean[1])
    g = complex(cov[0, 2], cov[1, 2])

    def cf(t):  # E exp(i t theta)
        return np.exp(1j * t * mt - 0.5 * t * t * s2)

    Ez2 = mu * mu + complex(cov[0, 0] - cov[1, 1], 2 * cov[0, 1])
    Eabs2 = abs(mu) ** 2 + cov[0, 0] + cov[1, 1]
    a = cf(1) * (mu + 1j * g)  # E[z e^{i theta}]
    b = cf(-1) * (mu - 1j * g)  # E[z e^{-i theta}]
    ES = sum(cf(1) ** (k - 1) * mu for k in range(1, n + 1))
    ES2 = 0j
    EA2 = 0.0
    for j in range(1, n + 1):
        ES2 += cf(2) ** (j - 1) * Ez2
        EA2 += Eabs2
        for k in range(j + 1, n + 1):
            ES2 += 2 * cf(2) ** (j - 1) * a * cf(1) ** (k - 1 - j) * mu
            EA2 += 2 * (b * cf(-1) ** (k - 1 - j) * np.conj(mu)).real
    V = EA2 - abs(ES) ** 2
    W = ES2 - ES**2
    C = np.array([[V + W.real, W.imag], [W.imag, V - W.real]]) / 2
    return np.array([ES.real, ES.imag]), C


@pytest.mark.parametrize("s_theta", [0.01, 0.3, 1.5])
def test_chain_moments_equal_independent_double_sum_reference(s_theta):
    C = _cov(s_theta)
    ns = [1, 2, 3, 7, 40]
    r = chain_moments(MEAN, C, ns)
    for i, n in enumerate(ns):
        m_ref, C_ref = _reference_by_double_sums(MEAN, C, n)
        np.testing.assert_allclose(r.mean[i], m_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.cov[i], C_ref, rtol=1e-8, atol=1e-10 * np.abs(C_ref).max())


def test_chain_mean_is_the_closed_form_geometric_sum():
    C = _cov(0.2)
    n = np.array([1, 5, 50, 5000])
    c = np.exp(1j * MEAN[2] - 0.5 * C[2, 2])
    expect = complex(MEAN[0], MEAN[1]) * (1 - c**n) / (1 - c)
    r = chain_moments(MEAN, C, n)
    np.testing.assert_allclose(r.mean[:, 0] + 1j * r.mean[:, 1], expect, rtol=1e-12)
    np.testing.assert_allclose(r.heading_moment, c**n, rtol=1e-12)
    np.testing.assert_allclose(r.heading_var, n * C[2, 2])


@pytest.mark.parametrize("s_theta", [0.01, 0.1, 0.5])
def test_chain_moments_match_monte_carlo_1e5_chains(s_theta):
    # 1e5 seeded chains, checkpoints up to n = 100.
    C = _cov(s_theta)
    ns = [1, 2, 10, 100]
    pos, head = simulate_chains(MEAN, C, ns, 100_000, np.random.default_rng(7))
    r = chain_moments(MEAN, C, ns)
    for i in range(len(ns)):
        z = _zscores(r, i, pos, head)
        assert np.abs(z).max() < Z_MAX, (ns[i], z)


@pytest.mark.parametrize(
    ("s_theta", "n", "chains"), [(0.5, 1000, 10_000), (0.1, 10_000, 1_000), (0.01, 10_000, 1_000)]
)
def test_long_chain_moments_match_monte_carlo(s_theta, n, chains):
    # Fewer seeded chains for the long chains (cost n * chains); the z-score tolerance
    # scales with the Monte Carlo standard error, so it widens accordingly.
    C = _cov(s_theta)
    pos, head = simulate_chains(MEAN, C, [n], chains, np.random.default_rng(11))
    r = chain_moments(MEAN, C, [n])
    z = _zscores(r, 0, pos, head)
    assert np.abs(z).max() < Z_MAX, z


def test_first_order_is_wrong_by_orders_of_magnitude_where_exact_matches_monte_carlo():
    # A straight mean path (odometry driving ahead) with 0.5 rad heading noise per step.
    mean = np.array([1.0, 0.0, 0.0])
    C = _cov(0.5)
    n = 1000
    first = chain_first_order(mean, C, n)[:2, :2]
    exact = chain_moments(mean, C, n).cov
    # First order grows like n^3 (a rigid lever arm), the truth like n (a random walk).
    assert np.trace(first) / np.trace(exact) > 1000
    pos, _ = simulate_chains(mean, C, [n], 10_000, np.random.default_rng(3))
    mc = np.cov(pos[0].T)
    assert abs(np.trace(mc) / np.trace(exact) - 1) < 0.05


def test_first_order_agrees_with_exact_for_tiny_noise():
    C = _cov(1e-4) * 1e-4
    n = 50
    first = chain_first_order(MEAN, C, n)
    r = chain_moments(MEAN, C, n)
    np.testing.assert_allclose(r.pose_cov(), first, rtol=2e-3, atol=1e-12)


def test_deterministic_straight_heading_ratio_one_is_exact():
    # E[exp(i theta)] = 1 exactly (mean heading 2 pi, no heading noise): the ratio-1 case.
    Cxy = np.diag([0.04, 0.01, 0.0])
    for mt in (0.0, 2 * np.pi):
        r = chain_moments([1.0, 0.5, mt], Cxy, [1, 10, 1_000_000])
        n = np.array([1, 10, 1_000_000])
        np.testing.assert_allclose(r.mean, np.outer(n, [1.0, 0.5]), rtol=1e-9)
        np.testing.assert_allclose(r.cov[:, 0, 0], 0.04 * n, rtol=1e-9)
        np.testing.assert_allclose(r.cov[:, 1, 1], 0.01 * n, rtol=1e-9)
        # float 2 pi is off by 2.4e-16 rad: after 1e6 steps a true 2.4e-10 rad rotation.
        assert np.all(np.abs(r.cov[:, 0, 1]) <= 1e-9 * 0.04 * n)


def test_tiny_noise_covariance_is_accurate_despite_large_mean():
    # No cancellation E|S|^2 - |E S|^2: a 1e-12 position variance next to a mean of 1e3.
    C = np.diag([1e-12, 1e-12, 0.0])
    r = chain_moments([1.0, 0.0, 0.0], C, 1000)
    np.testing.assert_allclose(np.diag(r.cov), [1e-9, 1e-9], rtol=1e-9)


def test_theta_limit_is_the_freely_rotating_chain_ratio():
    # Uncorrelated straight steps of length l: theta = (tr C_xy + l^2 (1 + c)/(1 - c)) / 2,
    # c = E cos(theta) -- Flory's freely rotating chain, C_inf = (1 + cos)/(1 - cos).
    s = 0.3
    C = np.diag([0.01, 0.02, s * s])
    c = np.exp(-s * s / 2)
    expect = 0.5 * (0.03 + 4.0 * (1 + c) / (1 - c))
    assert theta_limit([2.0, 0.0, 0.0], C) == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize("s_theta", [0.05, 0.5, 2.0])
def test_cov_over_n_tends_to_theta_identity(s_theta):
    C = _cov(s_theta)
    th = theta_limit(MEAN, C)
    r = chain_moments(MEAN, C, [10**3, 10**7])
    err = np.abs(r.cov / r.n[:, None, None] - th * np.eye(2)).max(axis=(1, 2)) / th
    assert err[1] < 1e-4
    assert err[1] < err[0]
    ratio = eigenvalue_ratio(r.cov)
    assert ratio[1] < 1 + 1e-4


def test_batched_n_gives_stacked_results_equal_to_single_calls():
    C = _cov(0.2)
    n = np.array([[1, 17, 3], [1000, 2, 65537]])
    r = chain_moments(MEAN, C, n)
    assert r.mean.shape == (2, 3, 2)
    assert r.cov.shape == (2, 3, 2, 2)
    assert r.heading_moment.shape == (2, 3)
    assert r.pose_cov().shape == (2, 3, 3, 3)
    for idx in np.ndindex(n.shape):
        single = chain_moments(MEAN, C, int(n[idx]))
        np.testing.assert_allclose(r.cov[idx], single.cov, rtol=1e-12)
        np.testing.assert_allclose(r.mean[idx], single.mean, rtol=1e-12)


@pytest.mark.parametrize(
    ("mean", "cov", "n", "match"),
    [
        (MEAN, _cov(0.1), 0, "n"),
        (MEAN, _cov(0.1), [3, -1], "n"),
        (MEAN, _cov(0.1), 2.5, "n"),
        (MEAN, _cov(0.1), True, "n"),
        (MEAN[:2], _cov(0.1), 3, "mean"),
        ([1.0, np.nan, 0.0], _cov(0.1), 3, "mean"),
        (MEAN, -_cov(0.1), 3, "cov"),
        (MEAN, _cov(0.1) + np.triu(np.ones((3, 3)), 1) * 0.01, 3, "cov"),
    ],
)
def test_bad_input_raises_value_error_naming_it(mean, cov, n, match):
    with pytest.raises(ValueError, match=match):
        chain_moments(mean, cov, n)


@pytest.mark.parametrize("s_theta", [0.05, 0.5, 1.2])
def test_node_based_recursion_equals_closed_form_for_the_smith_cheeseman_law(s_theta):
    # Gauss-Hermite nodes of the Smith-Cheeseman Gaussian (20^3 nodes) in the general
    # recursion reproduce the closed-form coefficients.
    from orasis_uncertainty.uncertainty.cubature import gauss_hermite

    C = _cov(s_theta)
    z, w = gauss_hermite(3, 20)
    d = MEAN + z @ np.linalg.cholesky(C).T
    ns = [1, 7, 300]
    got = chain_moments_from_increments(d[:, :2], d[:, 2], ns, w)
    want = chain_moments(MEAN, C, ns)
    np.testing.assert_allclose(got.mean, want.mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.cov, want.cov, rtol=1e-8, atol=1e-10 * want.cov.max())
    np.testing.assert_allclose(got.heading_moment, want.heading_moment, atol=1e-12)
    np.testing.assert_allclose(got.position_heading_cov, want.position_heading_cov, atol=1e-9)


def test_canonical_right_perturbation_chain_moments_match_monte_carlo():
    # The core's law T = M Exp(xi) with position and large heading noise; 1e5 seeded chains.
    mean = np.array([1.0, 0.1, 0.2])
    C = np.diag([0.01, 0.02, 0.36])
    C[0, 2] = C[2, 0] = 0.02
    ns = [1, 5, 50]
    xy, th, w = se2_increment_nodes(mean, C, 12)
    r = chain_moments_from_increments(xy, th, ns, w)
    pos, head = simulate_chains(mean, C, ns, 100_000, np.random.default_rng(21), law="right")
    for i in range(len(ns)):
        z = _zscores(r, i, pos, head)
        assert np.abs(z).max() < Z_MAX, (ns[i], z)
    # The check has the power to tell the laws apart: Smith-Cheeseman moments with the
    # same numbers are rejected by the same Monte Carlo.
    sc = chain_moments(mean, C, ns)
    z_sc = np.concatenate([_zscores(sc, i, pos, head) for i in range(len(ns))])
    assert np.abs(z_sc).max() > 2 * Z_MAX
