"""The paper's limit theorem (section 4): isotropy of Cov(S_n)/n, Gaussianity, SE(3) chains.

Monte Carlo references are seeded (numpy PCG64); chain counts are stated per test.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry import se3, so3
from orasis_uncertainty.uncertainty.chain import (
    chain_moments,
    eigenvalue_ratio,
    isotropic_rotation_mean,
    mardia,
    se3_chain_moments,
    se3_increment_nodes,
    se3_theta_limit,
    simulate_chains,
    simulate_se3_chains,
    theta_limit,
)

Z_MAX = 4.5


def test_mardia_equals_brute_force_double_sum():
    X = np.random.default_rng(0).standard_normal((300, 3)) @ np.array(
        [[1.0, 0.3, 0.0], [0.0, 2.0, 0.5], [0.0, 0.0, 0.7]]
    )
    Y = X - X.mean(axis=0)
    G = Y @ np.linalg.solve(Y.T @ Y / len(Y), Y.T)
    m = mardia(X)
    assert m.skewness == pytest.approx(np.mean(G**3), rel=1e-10)
    assert m.kurtosis == pytest.approx(np.mean(np.diag(G) ** 2), rel=1e-10)


def test_mardia_accepts_normal_and_rejects_uniform_samples():
    rng = np.random.default_rng(1)
    normal = mardia(rng.standard_normal((20_000, 2)))
    assert abs(normal.kurtosis_z) < 4
    uniform = mardia(rng.uniform(size=(20_000, 2)))
    assert uniform.kurtosis_z < -20  # platykurtic: b2 = 5.6 against 8


def test_short_chains_are_not_gaussian_long_chains_are():
    # Heading noise 0.5 rad per step, straight mean: the short chain is a banana.
    # 10 000 seeded chains.
    mean, cov = np.array([1.0, 0.0, 0.0]), np.diag([1e-4, 1e-4, 0.25])
    ns = [5, 500]
    pos, _ = simulate_chains(mean, cov, ns, 10_000, np.random.default_rng(5))
    short = mardia(pos[0] / np.sqrt(ns[0]))
    long = mardia(pos[1] / np.sqrt(ns[1]))
    assert abs(short.kurtosis_z) > 10 or short.skewness_statistic > 100
    assert abs(long.kurtosis_z) < Z_MAX
    assert long.skewness_statistic < 30  # chi2(4) 0.99999 quantile is about 28.5


def test_isotropy_ratio_decays_like_one_over_n():
    mean, cov = np.array([1.0, 0.0, 0.05]), np.diag([0.01, 0.04, 0.09])
    n = np.array([10**3, 10**4, 10**5, 10**6])
    excess = eigenvalue_ratio(chain_moments(mean, cov, n).cov) - 1
    # Cov(S_n) = n theta Id + O(1): the anisotropy is bounded, so excess * n is constant.
    np.testing.assert_allclose(excess * n, (excess * n)[-1], rtol=0.02)


@pytest.mark.slow
def test_theta_limit_matches_monte_carlo_growth_of_trace():
    # 1e5 seeded chains to n = 200: the per-step growth of tr Cov between n = 100 and 200.
    mean = np.array([1.0, 0.1, 0.2])
    cov = np.array([[0.02, 0.0, 0.01], [0.0, 0.02, 0.0], [0.01, 0.0, 0.16]])
    pos, _ = simulate_chains(mean, cov, [100, 200], 100_000, np.random.default_rng(9))
    growth_mc = (np.trace(np.cov(pos[1].T)) - np.trace(np.cov(pos[0].T))) / 100
    exact = chain_moments(mean, cov, [100, 200]).cov
    growth_exact = (np.trace(exact[1]) - np.trace(exact[0])) / 100
    assert growth_exact == pytest.approx(2 * theta_limit(mean, cov), rel=1e-3)
    assert growth_mc == pytest.approx(growth_exact, rel=0.05)


def _se3_increments(rng, n_draws):
    R_mean = so3.exp(np.array([0.0, 0.05, 0.1]))
    t_mean = np.array([1.0, 0.0, 0.2])
    cov = np.diag([0.01, 0.02, 0.01, 0.04, 0.04, 0.04])
    dR, dt = se3.exp(rng.standard_normal((n_draws, 6)) @ np.sqrt(cov))
    R, t = se3.compose(R_mean, t_mean, dR, dt)
    return R_mean, t_mean, cov, R, t


def test_se3_increment_nodes_reproduce_the_closed_form_rotation_mean():
    R_mean, t_mean, cov, _, _ = _se3_increments(np.random.default_rng(2), 10)
    t, R, w = se3_increment_nodes(R_mean, t_mean, cov, 7)
    ER = np.einsum("n,nij->ij", w, R)
    np.testing.assert_allclose(ER, isotropic_rotation_mean(0.2) * R_mean, atol=1e-12)
    np.testing.assert_allclose(w @ t, t_mean, atol=1e-12)  # E[V(phi) rho] = 0


SE3_NS = [1, 10, 100]


@pytest.fixture(scope="module")
def se3_mc_chains():
    # 10 000 seeded chains to n = 100, shared by the two sources below.
    R_mean, t_mean, cov, _, _ = _se3_increments(np.random.default_rng(2), 10)
    ts, _ = simulate_se3_chains(R_mean, t_mean, cov, SE3_NS, 10_000, np.random.default_rng(3))
    return ts


@pytest.mark.slow
@pytest.mark.parametrize("source", ["draws", "cubature"])
def test_se3_chain_moments_match_monte_carlo_chains(source, se3_mc_chains):
    # One-increment moments from 1e6 seeded draws or from a 7^6 Gauss-Hermite rule.
    R_mean, t_mean, cov, R1, t1 = _se3_increments(np.random.default_rng(2), 1_000_000)
    w1 = None
    if source == "cubature":
        t1, R1, w1 = se3_increment_nodes(R_mean, t_mean, cov, 7)
    ns = SE3_NS
    ts = se3_mc_chains
    p, C = se3_chain_moments(t1, R1, ns, w1)
    for i in range(len(ns)):
        X = ts[i]
        N = len(X)
        z = (X.mean(axis=0) - p[i]) / (X.std(axis=0) / np.sqrt(N))
        assert np.abs(z).max() < Z_MAX, (ns[i], z)
        D = X - X.mean(axis=0)
        for a in range(3):
            for b in range(a, 3):
                q = D[:, a] * D[:, b]
                zc = (q.mean() - C[i][a, b]) / (q.std() / np.sqrt(N))
                assert abs(zc) < Z_MAX, (ns[i], a, b, zc)


def test_se3_rotation_mean_tends_to_haar_zero_at_the_closed_form_rate():
    # E[R_1 ... R_n] = (E R)^n = a^n R_mean^n for isotropic rotation noise (closed form a).
    # 10 000 seeded chains.
    R_mean, t_mean, cov, _, _ = _se3_increments(np.random.default_rng(2), 10)
    a = isotropic_rotation_mean(0.2)
    ns = [1, 5, 30]
    _, Rs = simulate_se3_chains(R_mean, t_mean, cov, ns, 10_000, np.random.default_rng(4))
    for i, n in enumerate(ns):
        expect = a**n * np.linalg.matrix_power(R_mean, n)
        se = Rs[i].std(axis=0) / np.sqrt(Rs.shape[1])
        z = (Rs[i].mean(axis=0) - expect) / se
        assert np.abs(z).max() < Z_MAX, (n, z)
    assert np.sqrt(3) * a**1000 < 1e-8


def test_se3_covariance_over_n_tends_to_theta_identity():
    R_mean, t_mean, cov, _, _ = _se3_increments(np.random.default_rng(6), 10)
    t1, R1, w1 = se3_increment_nodes(R_mean, t_mean, cov, 5)
    theta, _ = se3_theta_limit(t1, R1, w1)
    _, C = se3_chain_moments(t1, R1, [10**2, 10**6], w1)
    assert np.abs(C[1] / 1e6 - theta * np.eye(3)).max() < 1e-4 * theta
    ev = np.linalg.eigvalsh(C)
    assert ev[1, -1] / ev[1, 0] < 1 + 1e-4
    assert ev[0, -1] / ev[0, 0] > ev[1, -1] / ev[1, 0]


def test_se3_moments_of_planar_increments_equal_chain_moments():
    # The SE(3) recursion fed with planar Smith-Cheeseman increments reproduces the
    # closed-form SE(2) result (1e6 seeded draws of one increment).
    rng = np.random.default_rng(8)
    mean = np.array([1.0, 0.2, 0.3])
    cov = np.array([[0.02, 0.005, 0.01], [0.005, 0.03, -0.01], [0.01, -0.01, 0.2]])
    d = mean + rng.standard_normal((1_000_000, 3)) @ np.linalg.cholesky(cov).T
    t = np.column_stack([d[:, 0], d[:, 1], np.zeros(len(d))])
    R = so3.rotz(d[:, 2])
    ns = [3, 50]
    p, C = se3_chain_moments(t, R, ns)
    ref = chain_moments(mean, cov, ns)
    np.testing.assert_allclose(p[:, :2], ref.mean, rtol=0.01, atol=0.01)
    np.testing.assert_allclose(C[:, :2, :2], ref.cov, rtol=0.02, atol=0.01 * ref.cov.max())
