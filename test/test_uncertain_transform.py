"""UncertainTransform: construction, conventions, first-order compounding, inversion,
merging, parent conversions, partial information, bad input.

Monte Carlo references are seeded; each test states its sample count.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform as UT  # noqa: N817

# Smith-Cheeseman first order, docs/reference_values.md (re-derived, checked against central
# differences; gtsam 4.3.0 agrees): p1 = (1, 0.5, 0.4), p2 = (2, -0.3, 0.7).
P1 = SE2(1.0, 0.5, 0.4)
P2 = SE2(2.0, -0.3, 0.7)
S1 = np.diag([0.01, 0.02, 0.05])
S2 = np.diag([0.03, 0.01, 0.02])
REF_COMPOUND = np.array(
    [[0.159349, 0.106354, 0.075894], [0.106354, 0.115151, 0.066821], [0.075894, 0.066821, 0.07]]
)


def _random_cov(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    A = rng.standard_normal((d, d)) * scale
    return A @ A.T + 1e-3 * scale**2 * np.eye(d)


def _pose3(rng: np.random.Generator) -> SE3:
    return SE3.unchecked(so3.exp(rng.standard_normal(3)), rng.standard_normal(3) * 2.0)


def test_first_order_compound_matches_smith_cheeseman_reference():
    c = UT(P1, S1).compound(UT(P2, S2), method="first_order")
    assert c.mean.is_close(P1 @ P2, 1e-12)
    np.testing.assert_allclose(c.cov, REF_COMPOUND, atol=2e-6)


def test_first_order_compound_general_path_matches_hot_path():
    # the SE(2) first-order hot path and the generic dispatcher agree
    a, b = UT(P1, S1), UT(P2, S2)
    hot = a.compound(b, method="first_order")
    generic = a.compound(b, method="second_order")
    np.testing.assert_allclose(hot.cov, generic.cov, atol=1e-14)


def test_first_order_compound_se3_is_adjoint_sandwich():
    rng = np.random.default_rng(1)
    m1, m2 = _pose3(rng), _pose3(rng)
    C1, C2 = _random_cov(rng, 6, 0.1), _random_cov(rng, 6, 0.1)
    c = UT(m1, C1).compound(UT(m2, C2), method="first_order")
    A = m2.inverse().adjoint()
    np.testing.assert_allclose(c.cov, A @ C1 @ A.T + C2, atol=1e-14)
    assert c.mean.is_close(m1 @ m2, 1e-12)


def test_matmul_uses_default_method():
    a, b = UT(P1, S1), UT(P2, S2)
    from orasis_uncertainty.uncertainty.propagation import DEFAULT_METHOD

    np.testing.assert_allclose((a @ b).cov, a.compound(b, DEFAULT_METHOD).cov, atol=1e-15)


def test_heading_uncertainty_seen_20m_away():
    # docs/reference_values.md item 11 (GTSAM TransformCovariance test): Ad(T) C Ad(T)^T for
    # T = (20, 0, 0), C = diag(0, 0, 0.01) has diagonal (0, 4.0, 0.01); inverse() of a
    # transform with mean T applies exactly that sandwich.
    T = SE2(20.0, 0.0, 0.0)
    v = UT(T, np.diag([0.0, 0.0, 0.01])).inverse()
    np.testing.assert_allclose(np.diag(v.cov), [0.0, 4.0, 0.01], atol=1e-12)
    assert v.mean.is_close(T.inverse(), 1e-12)


def test_inverse_is_exact_against_monte_carlo_se2():
    # 200 000 seeded samples of T^-1, T = M Exp(xi) with large heading noise
    u = UT(SE2(0.7, 2.3, math.pi / 3), np.diag([0.04, 0.09, 0.25]))
    inv = u.inverse()
    assert inv.mean.is_close(SE2(-2.341858428704209, -0.543782217350893, -1.04719755119660), 1e-9)
    mc = u.inverse(method="monte_carlo", n_samples=200_000, seed=3)
    np.testing.assert_allclose(mc.cov, inv.cov, atol=0.01 * np.abs(inv.cov).max())
    assert mc.mean.between(inv.mean).log() == pytest.approx(np.zeros(3), abs=3e-3)


def test_inverse_every_method_gives_the_exact_covariance():
    u = UT(P1, S1)
    ref = u.inverse().cov
    for m in ("first_order", "second_order", "fourth_order", "sigma_point", "precise"):
        np.testing.assert_allclose(u.inverse(method=m).cov, ref, atol=1e-15)


def test_inverse_twice_is_identity_se3():
    rng = np.random.default_rng(2)
    u = UT(_pose3(rng), _random_cov(rng, 6, 0.2))
    w = u.inverse().inverse()
    assert w.mean.is_close(u.mean, 1e-12)
    np.testing.assert_allclose(w.cov, u.cov, atol=1e-13)


def test_merge_linear_case_is_kalman():
    # identical means: the residual is zero, Gauss-Newton is exact at once
    C1 = np.diag([0.04, 0.01, 0.02])
    C2 = np.array([[0.02, 0.005, 0.0], [0.005, 0.03, 0.001], [0.0, 0.001, 0.01]])
    m = UT(P1, C1).merge(UT(P1, C2))
    K = C1 @ np.linalg.inv(C1 + C2)
    np.testing.assert_allclose(m.cov, C1 - K @ C1, atol=1e-14)
    assert m.mean.is_close(P1, 1e-12)


def test_merge_small_difference_matches_kalman_to_second_order():
    C1 = np.diag([0.04, 0.01, 0.02])
    C2 = np.diag([0.01, 0.04, 0.02])
    d = np.array([1e-4, -2e-4, 1e-4])
    M2 = P1 @ SE2.exp(d)
    m = UT(P1, C1).merge(UT(M2, C2))
    K = C1 @ np.linalg.inv(C1 + C2)
    expect = P1 @ SE2.exp(K @ d)
    assert np.abs(expect.between(m.mean).log()).max() < 1e-7
    np.testing.assert_allclose(m.cov, C1 - K @ C1, atol=1e-6)


def test_merge_large_difference_is_a_stationary_point():
    # 1 rad apart: the result zeroes the gradient of the two Mahalanobis terms
    C1 = np.diag([0.5, 0.2, 0.3])
    C2 = np.diag([0.2, 0.4, 0.6])
    M2 = P1 @ SE2.exp(np.array([0.8, -0.5, 1.0]))
    m = UT(P1, C1).merge(UT(M2, C2))
    X = m.mean
    from orasis_uncertainty.geometry import se2

    r1 = P1.between(X).log()
    r2 = M2.between(X).log()
    g = se2.inverse_right_jacobian(r1).T @ np.linalg.solve(C1, r1)
    g += se2.inverse_right_jacobian(r2).T @ np.linalg.solve(C2, r2)
    assert np.abs(g).max() < 1e-9
    # symmetric in its arguments
    m2 = UT(M2, C2).merge(UT(P1, C1))
    assert m2.mean.is_close(X, 1e-8)
    np.testing.assert_allclose(m2.cov, m.cov, atol=1e-8)


def test_merge_se3_symmetric_and_stationary():
    rng = np.random.default_rng(4)
    M1 = _pose3(rng)
    M2 = M1 @ SE3.exp(rng.standard_normal(6) * 0.3)
    C1, C2 = _random_cov(rng, 6, 0.3), _random_cov(rng, 6, 0.3)
    a = UT(M1, C1).merge(UT(M2, C2))
    b = UT(M2, C2).merge(UT(M1, C1))
    assert a.mean.is_close(b.mean, 1e-8)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-8)
    from orasis_uncertainty.geometry import se3

    r1, r2 = M1.between(a.mean).log(), M2.between(a.mean).log()
    g = se3.inverse_right_jacobian(r1).T @ np.linalg.solve(C1, r1)
    g += se3.inverse_right_jacobian(r2).T @ np.linalg.solve(C2, r2)
    assert np.abs(g).max() < 1e-9


def test_parent_cov_round_trip_se2_and_se3():
    rng = np.random.default_rng(5)
    u2 = UT(P1, _random_cov(rng, 3, 0.1))
    np.testing.assert_allclose(UT.from_parent_cov(P1, u2.parent_cov()).cov, u2.cov, atol=1e-15)
    m3 = _pose3(rng)
    u3 = UT(m3, _random_cov(rng, 6, 0.1))
    np.testing.assert_allclose(UT.from_parent_cov(m3, u3.parent_cov()).cov, u3.cov, atol=1e-15)
    R = m3.rotation
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    np.testing.assert_allclose(u3.parent_cov(), B @ u3.cov @ B.T, atol=1e-15)


def test_parent_cov_means_additive_position_and_fixed_axis_rotation_se3():
    # 400 000 seeded samples drawn as the docstring says: t = t0 + dp, R = Exp(dphi) R0
    rng = np.random.default_rng(6)
    m = SE3.from_xyz_rpy(1.0, -2.0, 0.5, 0.4, -0.7, 1.2)
    Cp = _random_cov(rng, 6, 0.03)
    u = UT.from_parent_cov(m, Cp)
    n = 400_000
    z = rng.standard_normal((n, 6)) @ np.linalg.cholesky(Cp).T
    R = so3.exp(z[:, 3:]) @ m.rotation
    t = m.translation + z[:, :3]
    xi = SE3Batch.unchecked(R, t)
    xi = SE3Batch.unchecked(*_between_batch(m, xi))
    cov_mc = np.cov(xi.log().T)
    np.testing.assert_allclose(cov_mc, u.cov, atol=0.02 * np.abs(u.cov).max())
    # and the other way: samples of u (right perturbation) expressed as (dp, dphi)
    s = u.sample(n, rng=7)
    dp = s.translation - m.translation
    dphi = so3.log(s.rotation @ m.rotation.T)
    cov_parent = np.cov(np.concatenate([dp, dphi], axis=1).T)
    np.testing.assert_allclose(cov_parent, u.parent_cov(), atol=0.02 * np.abs(Cp).max())


def _between_batch(m: SE3, b: SE3Batch):
    from orasis_uncertainty.geometry import se3

    return se3.between(m.rotation, m.translation, b.rotation, b.translation)


def test_parent_cov_means_additive_position_se2():
    # 400 000 seeded samples: (x, y, theta) = mean + (dx, dy, dtheta) in the parent frame
    rng = np.random.default_rng(8)
    m = SE2(3.0, -1.0, 2.0)
    Cp = np.array([[0.01, 0.004, 0.001], [0.004, 0.02, -0.002], [0.001, -0.002, 0.005]])
    u = UT.from_parent_cov(m, Cp)
    n = 400_000
    z = rng.standard_normal((n, 3)) @ np.linalg.cholesky(Cp).T
    poses = SE2Batch.from_array(m.to_array() + z)
    xi = (m.inverse() @ poses).log()  # Log(m^-1 T)
    np.testing.assert_allclose(np.cov(xi.T), u.cov, atol=0.02 * np.abs(u.cov).max())
    s = u.sample(n, rng=9).to_array() - m.to_array()
    s[:, 2] = (s[:, 2] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(np.cov(s.T), Cp, atol=0.02 * np.abs(Cp).max())


def test_cov_means_right_perturbation_samples():
    # sample() draws mean Exp(xi); the covariance of Log(mean^-1 T) is cov (200 000 samples)
    rng = np.random.default_rng(10)
    m = _pose3(rng)
    C = _random_cov(rng, 6, 0.05)
    s = UT(m, C).sample(200_000, rng=11)
    xi = (m.inverse() @ s).log()
    np.testing.assert_allclose(np.cov(xi.T), C, atol=0.015 * np.abs(C).max())


def test_mahalanobis_of_a_known_offset():
    C = np.diag([0.04, 0.01, 0.25])
    u = UT(P1, C)
    d = np.array([0.2, 0.1, -0.5])
    pose = P1 @ SE2.exp(d)
    assert u.mahalanobis(pose, squared=True) == pytest.approx(1.0 + 1.0 + 1.0, rel=1e-12)
    assert u.mahalanobis(pose) == pytest.approx(math.sqrt(3.0), rel=1e-12)


def test_position_only_beacon_merges_into_full_prior():
    # a beacon observed with position only (no orientation information)
    prior = UT(SE2(2.0, 1.0, 0.3), np.diag([0.5, 0.5, 0.1]))
    L = np.diag([1 / 0.05, 1 / 0.05, 0.0])
    obs = UT.from_information(SE2(2.4, 0.8, -2.0), L)  # its heading is meaningless
    assert obs.is_partial
    with pytest.raises(ValueError, match="partial"):
        _ = obs.cov
    np.testing.assert_allclose(obs.unknown_basis[:, 0] ** 2, [0.0, 0.0, 1.0], atol=1e-12)
    fused = prior.merge(obs)
    assert not fused.is_partial
    assert np.all(np.isfinite(fused.cov))
    # the heading keeps the prior's, the position moves toward the observation
    assert abs(fused.mean.theta - 0.3) < 0.05
    assert fused.cov[0, 0] < 0.06
    assert fused.cov[1, 1] < 0.06
    assert fused.cov[2, 2] == pytest.approx(0.1, rel=0.05)
    # order does not matter
    other = obs.merge(prior)
    assert other.mean.is_close(fused.mean, 1e-8)


def test_partial_compound_propagates_unknown_axes():
    # world->beacon with unknown heading, composed with beacon->X at 1 m: X's position
    # depends on the unknown heading and becomes unknown (along the tangential axis)
    wb = UT.from_information(SE2(1.0, 0.0, 0.0), np.diag([100.0, 100.0, 0.0]))
    bx = UT(SE2(1.0, 0.0, 0.0), np.diag([0.01, 0.01, 0.01]))
    wx = wb @ bx
    assert wx.is_partial
    N = wx.unknown_basis
    assert N.shape[1] == 1
    A = SE2(1.0, 0.0, 0.0).inverse().adjoint()
    n = A @ np.array([0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    assert abs(abs(float(N[:, 0] @ n)) - 1.0) < 1e-9
    assert np.all(np.isfinite(wx.information))
    # beacon->X at zero offset: the unknown heading stays a heading
    wx0 = wb @ UT(SE2(0.0, 0.0, 0.0), np.diag([0.01, 0.01, 0.01]))
    assert abs(abs(wx0.unknown_basis[2, 0]) - 1.0) < 1e-9
    with pytest.raises(ValueError, match="first_order"):
        wb.compound(bx, method="precise")
    with pytest.raises(ValueError, match="sampled"):
        wb.sample(3)


def test_partial_inverse_is_exact():
    L = np.diag([100.0, 100.0, 0.0])
    wb = UT.from_information(SE2(1.0, 2.0, 0.5), L)
    inv = wb.inverse()
    Ai = wb.mean.inverse().adjoint()
    np.testing.assert_allclose(inv.information, Ai.T @ L @ Ai, atol=1e-12)
    back = inv.inverse()
    np.testing.assert_allclose(back.information, L, atol=1e-10)


@pytest.mark.parametrize(
    ("cov", "match"),
    [
        (np.diag([1.0, 1.0]), "shape"),
        (np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "symmetric"),
        (np.diag([1.0, -1.0, 1.0]), "semi-definite"),
        (np.diag([1.0, np.nan, 1.0]), "non-finite"),
    ],
)
def test_bad_covariance_raises_naming_the_defect(cov, match):
    with pytest.raises(ValueError, match=match):
        UT(P1, cov)


def test_bad_mean_and_mismatched_groups_raise():
    with pytest.raises(ValueError, match="mean"):
        UT(np.zeros(3), np.eye(3))
    a = UT(P1, S1)
    b = UT(SE3.identity(), np.eye(6))
    with pytest.raises(ValueError, match="group"):
        a.merge(b)
    with pytest.raises(ValueError, match="method"):
        a.compound(a, method="third_order")


def test_batch_first_order_compound_matches_single_se2_and_se3():
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransformBatch

    rng = np.random.default_rng(12)
    n = 50
    a = [UT(SE2(*rng.standard_normal(3)), _random_cov(rng, 3, 0.2)) for _ in range(n)]
    b = [UT(SE2(*rng.standard_normal(3)), _random_cov(rng, 3, 0.2)) for _ in range(n)]
    ba, bb = UncertainTransformBatch.from_list(a), UncertainTransformBatch.from_list(b)
    c = ba @ bb
    for i in (0, 17, n - 1):
        ref = a[i].compound(b[i], method="first_order")
        assert c[i].mean.is_close(ref.mean, 1e-12)
        np.testing.assert_allclose(c[i].cov, ref.cov, atol=1e-13)
    # a single transform broadcasts
    c1 = ba.compound(b[3])
    np.testing.assert_allclose(c1[5].cov, a[5].compound(b[3], "first_order").cov, atol=1e-13)
    a3 = [UT(_pose3(rng), _random_cov(rng, 6, 0.2)) for _ in range(n)]
    b3 = [UT(_pose3(rng), _random_cov(rng, 6, 0.2)) for _ in range(n)]
    c3 = UncertainTransformBatch.from_list(a3) @ UncertainTransformBatch.from_list(b3)
    for i in (0, 9, n - 1):
        ref = a3[i].compound(b3[i], method="first_order")
        assert c3[i].mean.is_close(ref.mean, 1e-12)
        np.testing.assert_allclose(c3[i].cov, ref.cov, atol=1e-12)
    # a single transform on the left broadcasts too
    left = b[3] @ ba
    np.testing.assert_allclose(left[7].cov, b[3].compound(a[7], "first_order").cov, atol=1e-13)
    left3 = b3[2] @ UncertainTransformBatch.from_list(a3)
    np.testing.assert_allclose(left3[5].cov, b3[2].compound(a3[5], "first_order").cov, atol=1e-12)
    inv = UncertainTransformBatch.from_list(a3).inverse()
    np.testing.assert_allclose(inv[4].cov, a3[4].inverse().cov, atol=1e-12)


def test_batch_rejects_bad_covariances_naming_the_row():
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransformBatch

    covs = np.tile(np.eye(3), (10, 1, 1))
    covs[7, 0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        UncertainTransformBatch(SE2Batch.identity(10), covs)
    with pytest.raises(ValueError, match="shape"):
        UncertainTransformBatch(SE2Batch.identity(9), np.tile(np.eye(3), (10, 1, 1)))


def test_position_only_observation_in_3d_from_parent_information():
    # a ROS-style observation: parent-frame information, zero on the rotation axes
    prior = UT(SE3.from_xyz_rpy(2.0, 1.0, 0.5, 0.1, -0.2, 0.3), np.diag([0.3] * 3 + [0.05] * 3))
    Lp = np.diag([100.0, 100.0, 100.0, 0.0, 0.0, 0.0])
    obs = UT.from_parent_information(SE3.from_xyz_rpy(2.2, 0.9, 0.4, 0.0, 0.0, 0.0), Lp)
    assert obs.is_partial
    assert obs.unknown_basis.shape[1] == 3
    np.testing.assert_allclose(obs.parent_information(), Lp, atol=1e-10)
    with pytest.raises(ValueError, match="partial"):
        obs.parent_cov()
    fused = prior.merge(obs)
    assert not fused.is_partial
    assert np.all(np.isfinite(fused.cov))
    # the position is pulled to the observation, the orientation keeps the prior's
    assert np.abs(fused.mean.translation - [2.2, 0.9, 0.4]).max() < 0.01
    np.testing.assert_allclose(fused.mean.rpy(), [0.1, -0.2, 0.3], atol=0.02)
    assert np.all(np.diag(fused.parent_cov())[:3] < 0.011)


def test_fully_unknown_relation_stays_unknown_without_nan():
    z = UT.from_information(SE2(1.0, 2.0, 0.3), np.zeros((3, 3)))
    assert z.unknown_basis.shape[1] == 3
    c = z @ UT(P2, S2)
    assert c.is_partial
    assert np.all(np.isfinite(c.information))
    m = z.merge(z)
    assert m.is_partial
    assert np.all(np.isfinite(m.information))
    assert np.isfinite(z.mahalanobis(P2))
