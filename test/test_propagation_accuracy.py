"""Accuracy of the propagation methods against published values and seeded Monte Carlo.

Sources: docs/reference_values.md (Smith-Cheeseman first order; mrob's Barfoot-Furgale second
and fourth order, mrobpy/tests/se3cov_test.py; the banana distribution of Long, Wolfe,
Mashner and Chirikjian, RSS 2012); Barfoot & Furgale, IEEE T-RO 30(3) 2014 for the
large-angle regime. Every Monte Carlo reference is seeded and states its sample count.
Covariance errors are Frobenius norms; a method that does not move the mean is compared
with the Monte Carlo second moment about its own (nominal) mean, a method that corrects
the mean with the Monte Carlo covariance about the Monte Carlo mean.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry import pairs, se2
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.uncertainty import propagation as prop
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

G3 = pairs.SE3_PAIRS
G2 = pairs.SE2_PAIRS


def _reorder_phi_rho(C: np.ndarray) -> np.ndarray:
    """mrob / GTSAM order [phi; rho] <-> ours [rho; phi] (the permutation is its own
    inverse)."""
    idx = [3, 4, 5, 0, 1, 2]
    return C[np.ix_(idx, idx)]


@pytest.mark.parametrize(
    ("method", "expected"),
    [
        ("second_order", [0.1, 0.1, 0.1, 0.7, 0.2, 0.2]),
        ("fourth_order", [0.1, 0.1, 0.1, 0.683333, 0.2125, 0.2125]),
    ],
)
def test_barfoot_furgale_compounding_matches_mrob(method, expected):
    # mrob (tangent [phi; rho], left perturbation T = Exp(xi) T_mean): Sigma1 =
    # diag(.1,.1,.1,.2,.2,.2) at the identity compounded with a pure translation (1, 0, 0)
    # with Sigma2 = diag(0,0,0,.5,0,0). Ours: reorder, convert left -> right with
    # Ad(M^-1) (exact), compound, convert back with Ad(M), reorder.
    S1_left = _reorder_phi_rho(np.diag([0.1, 0.1, 0.1, 0.2, 0.2, 0.2]))
    S2_left = _reorder_phi_rho(np.diag([0.0, 0.0, 0.0, 0.5, 0.0, 0.0]))
    M1 = SE3.identity()
    M2 = SE3.from_xyz_rpy(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def to_right(M, C):
        A = M.inverse().adjoint()
        return A @ C @ A.T

    a = UncertainTransform(M1, to_right(M1, S1_left))
    b = UncertainTransform(M2, to_right(M2, S2_left))
    c = a.compound(b, method=method)
    Ad = c.mean.adjoint()
    C_left = _reorder_phi_rho(Ad @ c.cov @ Ad.T)
    np.testing.assert_allclose(np.diag(C_left), expected, atol=1e-6)


def test_sigma_point_on_stacked_noise_only_reaches_second_order():
    # docs/conventions.md: each sigma point perturbs one pose, so the cross terms ad(a) b are
    # missed; for compounding the result equals the first-order covariance.
    rng = np.random.default_rng(20)
    X = rng.standard_normal((6, 6)) * 0.3
    Ca = X @ X.T
    X = rng.standard_normal((6, 6)) * 0.3
    Cb = X @ X.T
    _, C_sp = prop.exp_product_moments(G3, Ca, Cb, "sigma_point")
    _, C_fo = prop.exp_product_moments(G3, Ca, Cb, "first_order")
    _, C_4 = prop.exp_product_moments(G3, Ca, Cb, "fourth_order")
    assert np.linalg.norm(C_sp - C_fo) < 1e-3 * np.linalg.norm(C_4 - C_fo)


# -- large angular errors on SE(3) ------------------------------------------------------

M1 = SE3.from_xyz_rpy(1.0, 0.5, -0.2, 0.3, -0.2, 0.5)
M2 = SE3.from_xyz_rpy(2.0, -0.5, 0.3, -0.4, 0.2, 0.8)
LARGE_CASES = {
    # rotation std 0.7 rad on both poses (translation std 0.1 and 0.2 m); 1.5e6 samples
    "rot0.7_both": (
        np.diag([0.1**2] * 3 + [0.7**2] * 3),
        np.diag([0.2**2] * 3 + [0.7**2] * 3),
        1_500_000,
    ),
    # rotation std 1.0 rad on the first pose, 0.1 rad on the second; 1e6 samples
    "rot1.0_first": (
        np.diag([0.1**2] * 3 + [1.0**2] * 3),
        np.diag([0.2**2] * 3 + [0.1**2] * 3),
        1_000_000,
    ),
    # rotation std 0.85 and 1.0 rad on both poses (wide: the product's rotation angle
    # passes pi for 6-14 % of the samples); the gaps are larger, 400 000 samples each
    "rot0.85_both": (
        np.diag([0.1**2] * 3 + [0.85**2] * 3),
        np.diag([0.2**2] * 3 + [0.85**2] * 3),
        400_000,
    ),
    "rot1.0_both": (
        np.diag([0.1**2] * 3 + [1.0**2] * 3),
        np.diag([0.2**2] * 3 + [1.0**2] * 3),
        400_000,
    ),
}


def _mc_reference(Ca, Cb, n, seed):
    f = prop.monte_carlo_samples(G3, Ca, Cb, n, np.random.default_rng(seed))
    mu, C, S0 = prop.tangent_moments(G3, f, iters=1)
    # Monte Carlo noise of the second moment, from 10 batch means (Frobenius norm)
    parts = np.array([b.T @ b / b.shape[0] for b in np.array_split(f, 10)])
    noise = float(np.linalg.norm(parts.std(axis=0, ddof=1) / np.sqrt(10)))
    return mu, C, S0, noise


@pytest.fixture(scope="module")
def large_angle_results():
    out = {}
    for name, (C1, C2, n) in LARGE_CASES.items():
        A = M2.inverse().adjoint()
        Ca, Cb = A @ C1 @ A.T, C2
        mu_mc, C_mc, S0, noise = _mc_reference(Ca, Cb, n, seed=100)
        errs, dmean = {}, {}
        for m in ("first_order", "second_order", "fourth_order", "default", "precise"):
            mu, C = prop.exp_product_moments(G3, Ca, Cb, m)
            ref = S0 if not np.any(mu) else C_mc
            errs[m] = float(np.linalg.norm(C - ref))
            dmean[m] = float(np.linalg.norm(pairs.product_log(G3, -mu_mc[None], mu[None], None)))
        out[name] = (errs, dmean, noise)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", list(LARGE_CASES))
def test_precise_halves_fourth_order_error_at_large_angles(large_angle_results, case):
    errs, _, noise = large_angle_results[case]
    assert errs["precise"] <= 0.5 * errs["fourth_order"], errs
    # the Monte Carlo noise floor is well below the gap being tested
    assert noise < 0.25 * (errs["fourth_order"] - errs["precise"]), (noise, errs)
    assert errs["precise"] <= 0.25 * min(errs["first_order"], errs["second_order"]), errs


@pytest.mark.slow
@pytest.mark.parametrize("case", list(LARGE_CASES))
def test_default_is_no_worse_than_fourth_order(large_angle_results, case):
    errs, _, _ = large_angle_results[case]
    assert errs["default"] <= errs["fourth_order"] * (1 + 1e-9), errs


@pytest.mark.slow
def test_default_far_below_first_order_at_0p7_rad(large_angle_results):
    errs, _, noise = large_angle_results["rot0.7_both"]
    assert errs["default"] <= 0.25 * min(errs["first_order"], errs["second_order"]), errs
    assert noise < 0.25 * (errs["first_order"] - errs["default"])


@pytest.mark.slow
def test_precise_moves_the_mean_toward_monte_carlo(large_angle_results):
    # rotation std 0.7 rad: the Monte Carlo mean is about 0.066 away from M1 M2; the
    # methods that keep the nominal mean are that far off, precise much less
    _, dmean, _ = large_angle_results["rot0.7_both"]
    assert dmean["fourth_order"] > 0.04
    assert dmean["precise"] < 0.5 * dmean["fourth_order"], dmean


def test_inverse_exact_at_large_angles_se3():
    # 300 000 seeded samples of T^-1 with rotation std 0.8 rad
    u = UncertainTransform(M1, np.diag([0.04, 0.04, 0.04, 0.64, 0.64, 0.64]))
    exact = u.inverse()
    mc = u.inverse(method="monte_carlo", n_samples=300_000, seed=5)
    np.testing.assert_allclose(mc.cov, exact.cov, atol=0.02 * np.abs(exact.cov).max())


# -- the banana distribution (SE(2)) ------------------------------------------------------

R_WHEEL, L_BASE, V = 0.033, 0.2, 1.0
STEPS_LOG2 = 8  # 256 steps over T = 1 s (dt = 1/256 s; the reference uses 1e-3)


def _banana_increment(D: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean tangent and tangent covariance of one step of the differential drive with
    wheel-speed noise D (Long et al. 2012): xi = (v dt + r/2 (dW_r + dW_l), 0,
    r/l (dW_r - dW_l)) sqrt(D)."""
    mean = np.array([V * dt, 0.0, 0.0])
    cov = D * dt * np.diag([R_WHEEL**2 / 2.0, 0.0, 2.0 * R_WHEEL**2 / L_BASE**2])
    return mean, cov


def _banana_chain(D: float, method: str) -> UncertainTransform:
    dt = 1.0 / 2**STEPS_LOG2
    xm, xc = _banana_increment(D, dt)
    J = se2.right_jacobian(xm)  # Exp(xm + d) = Exp(xm) Exp(Jr(xm) d)
    u = UncertainTransform(SE2.exp(xm), J @ xc @ J.T)
    for _ in range(STEPS_LOG2):  # i.i.d. increments: T_2k = T_k o T_k' (independent copies)
        u = u.compound(u, method=method)
    return u


def _banana_monte_carlo(D: float, n: int, seed: int) -> np.ndarray:
    """n seeded sample paths of the 256-step chain T = Exp(xi_1) ... Exp(xi_256);
    returns the final poses (n, 3). Composed in closed form per chunk of paths: heading
    theta_k = sum of the step angles, position = sum_k R(theta_(k-1)) V(dtheta_k) rho_k."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / 2**STEPS_LOG2
    xm, xc = _banana_increment(D, dt)
    sd = np.sqrt(np.diag(xc))
    k = 2**STEPS_LOG2
    out = np.empty((n, 3))
    for s in range(0, n, 4_000):
        m = min(4_000, n - s)
        rho = xm[0] + rng.standard_normal((m, k)) * sd[0]
        dth = rng.standard_normal((m, k)) * sd[2]
        th = np.cumsum(dth, axis=1)
        prev = th - dth  # heading before each step
        # V(dth) (rho, 0) = (a rho, b rho), a = sin d / d, b = (1 - cos d) / d
        a = np.sinc(dth / np.pi)
        b = 0.5 * dth * np.sinc(dth / (2 * np.pi)) ** 2
        tx, ty = a * rho, b * rho
        c, sn = np.cos(prev), np.sin(prev)
        out[s : s + m, 0] = np.sum(c * tx - sn * ty, axis=1)
        out[s : s + m, 1] = np.sum(sn * tx + c * ty, axis=1)
        out[s : s + m, 2] = se2.wrap_angle(th[:, -1])
    return out


@pytest.fixture(scope="module")
def banana_mc():
    # 100 000 seeded paths of 256 steps, D = 7 (the largest of the reference range), T = 1 s
    return _banana_monte_carlo(7.0, 100_000, seed=42)


@pytest.mark.slow
def test_banana_default_matches_monte_carlo_within_5_percent(banana_mc):
    u = _banana_chain(7.0, "default")
    f = se2.log(se2.between(u.mean.to_array(), banana_mc))
    _, C_mc, _ = prop.tangent_moments(G2, f)
    big = np.abs(C_mc) > 0.01 * np.abs(C_mc).max()
    rel = np.abs(u.cov - C_mc)[big] / np.abs(C_mc)[big]
    assert rel.max() <= 0.05, (u.cov, C_mc)


@pytest.mark.slow
def test_banana_first_order_is_the_closed_form_and_understates_along_track(banana_mc):
    D, t, r, lb, v = 7.0, 1.0, R_WHEEL, L_BASE, V
    closed = D * np.array(
        [
            [r**2 * t / 2, 0.0, 0.0],
            [0.0, 2 * r**2 * v**2 * t**3 / (3 * lb**2), r**2 * v * t**2 / lb**2],
            [0.0, r**2 * v * t**2 / lb**2, 2 * r**2 * t / lb**2],
        ]
    )
    u = _banana_chain(D, "first_order")
    np.testing.assert_allclose(u.cov, closed, rtol=0.01, atol=1e-6)
    f = se2.log(se2.between(u.mean.to_array(), banana_mc))
    _, C_mc, _ = prop.tangent_moments(G2, f)
    # docs/reference_values.md: the first-order closed form under-states v1 by 30-45 % once
    # D T >= 4
    under = 1.0 - closed[0, 0] / C_mc[0, 0]
    assert 0.30 <= under <= 0.45, under


@pytest.mark.slow
def test_se2_cubature_handles_the_heading_wrap_at_1_rad():
    # heading std 1 rad on both poses: the compounded heading (std 1.41) wraps at +-pi in
    # about 3 % of 1 000 000 seeded samples; cubature and precise integrate the heading sum
    # piecewise at the wrap and match Monte Carlo, the series do not
    m2 = SE2(2.0, -0.3, 0.7)
    A = m2.inverse().adjoint()
    Ca = A @ np.diag([0.01, 0.02, 1.0]) @ A.T
    Cb = np.diag([0.03, 0.01, 1.0])
    f = prop.monte_carlo_samples(G2, Ca, Cb, 1_000_000, np.random.default_rng(8))
    mu_mc, C_mc, S0 = prop.tangent_moments(G2, f)
    _, C4 = prop.exp_product_moments(G2, Ca, Cb, "fourth_order")
    err4 = np.linalg.norm(C4 - S0)
    for m in ("cubature", "precise"):
        mu, C = prop.exp_product_moments(G2, Ca, Cb, m)
        assert np.linalg.norm(C - C_mc) < 0.1 * err4, m
        assert np.linalg.norm(pairs.product_log(G2, -mu_mc[None], mu[None], None)) < 0.01


@pytest.mark.parametrize("method", [m for m in prop.METHODS if m != "monte_carlo"])
def test_exact_rotations_make_every_method_first_order(method):
    # with no rotation noise the composition is linear in the translation noise, so every
    # method must give the first-order covariance; zero covariances must stay zero (no NaN)
    cases = [
        (SE2(1, 2, 0.3), np.diag([0.1, 0.2, 0.0]), SE2(-1, 0.5, 2.0), np.diag([0.3, 0.1, 0.0])),
        (SE2(1, 2, 0.3), np.zeros((3, 3)), SE2(-1, 0.5, 2.0), np.zeros((3, 3))),
        (
            SE3.from_xyz_rpy(1, 2, 3, 0.1, 0.2, 0.3),
            np.diag([0.1, 0.2, 0.1, 0, 0, 0]),
            SE3.from_xyz_rpy(-1, 0.5, 2, 0.3, 0.2, 0.1),
            np.diag([0.3, 0.1, 0.1, 0, 0, 0]),
        ),
    ]
    for m1, C1, m2, C2 in cases:
        a, b = UncertainTransform(m1, C1), UncertainTransform(m2, C2)
        c = a.compound(b, method=method)
        ref = a.compound(b, method="first_order")
        assert np.all(np.isfinite(c.cov))
        np.testing.assert_allclose(c.cov, ref.cov, atol=1e-9)
        assert c.mean.is_close(ref.mean, 1e-9)
