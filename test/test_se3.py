"""SE(3) geometry: reference values, Jacobians against central differences, exp/log round
trips (tiny angles, near pi), batch/single agreement, constructors and input validation.

Tangent order here is (x, y, z, rx, ry, rz) (translation first, docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numeric_helpers import (
    assert_batch_matches_singles,
    assert_close,
    expm,
    numeric_jacobian,
    right_minus,
)

from orasis_uncertainty.geometry import se3, so3
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch

PI = math.pi


# --------------------------------------------------------------------------------------
# reference values
# --------------------------------------------------------------------------------------


def test_exp_reference_value():
    # docs/reference_values.md SE(3): Exp(rho = (0.3, 0, 1), phi = (0, 0, 0.3)) has R = Rz(0.3),
    # t = (0.29552, 0.0446635, 1); bench_geometry_speed.py also cross-checks Pose3.Expmap of gtsam.
    T = SE3.exp([0.3, 0.0, 1.0, 0.0, 0.0, 0.3])
    assert_close(T.rotation, so3.rotz(0.3), atol=1e-15)
    assert_close(T.translation, [0.29552, 0.0446635, 1.0], atol=5e-7)
    assert_close(T.log(), [0.3, 0.0, 1.0, 0.0, 0.0, 0.3], atol=1e-14)


def test_adjoint_sandwich_heading_seen_from_20m():
    # docs/reference_values.md item 11 lifted to SE(3) (GTSAM TransformCovariance test):
    # a yaw variance 0.01 seen from 20 m along x gives y variance 4.0
    ad = SE3.from_xyz_rpy(20, 0, 0, 0, 0, 0).adjoint()
    c = np.diag([0, 0, 0, 0, 0, 0.01])
    assert_close(np.diag(ad @ c @ ad.T), [0, 4.0, 0, 0, 0, 0.01], atol=1e-12)


def test_ad_translation_first_matches_mrob_case_structure():
    # Barfoot-Furgale use ad(xi) = [[phi^, rho^], [0, phi^]] in (rho, phi) order; for the
    # mrob case of docs/reference_values.md (pure translation (1, 0, 0)) ad has only rho^.
    a = se3.ad([1.0, 0, 0, 0, 0, 0])
    expected = np.zeros((6, 6))
    expected[:3, 3:] = so3.hat([1.0, 0, 0])
    assert_close(a, expected, atol=0)


# --------------------------------------------------------------------------------------
# structure: exp, ad, Ad
# --------------------------------------------------------------------------------------

XIS = [
    np.array([0.3, 0.0, 1.0, 0.0, 0.0, 0.3]),
    np.array([1.0, -2.0, 0.5, 1e-9, -2e-9, 1e-9]),
    np.array([0.2, 0.1, -0.4, 0.05, 0.1, -0.08]),
    np.array([0.2, 0.1, -0.4, 0.12, 0.1, -0.08]),
    np.array([-1.0, 0.4, 2.0, 0.9, -1.3, 0.6]),
    np.array([0.5, 0.5, 0.5, 0.0, 0.0, 3.1]),
]


@pytest.mark.parametrize("xi", XIS)
def test_exp_equals_matrix_exponential(xi):
    assert_close(SE3.exp(xi).matrix(), expm(se3.hat(xi)), atol=1e-12)
    assert_close(se3.vee(se3.hat(xi)), xi, atol=0)


def test_ad_is_lie_bracket_and_generates_adjoint():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=6), rng.normal(size=6)
    ha, hb = se3.hat(a), se3.hat(b)
    assert_close(se3.ad(a) @ b, se3.vee(ha @ hb - hb @ ha), atol=1e-14)
    assert_close(SE3.exp(a).adjoint(), expm(se3.ad(a)), atol=1e-11)


@pytest.mark.parametrize("xi", XIS)
def test_adjoint_moves_perturbation_across(xi):
    T = SE3.from_xyz_rpy(0.7, -1.2, 0.4, 0.3, -0.5, 2.2)
    d = xi * 0.3
    assert (T @ SE3.exp(d)).is_close(SE3.exp(T.adjoint() @ d) @ T, atol=1e-12)


# --------------------------------------------------------------------------------------
# Jacobians against central differences (right perturbation, Sola 2018)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("xi", XIS)
def test_right_and_left_jacobians_match_central_differences(xi):
    X = SE3.exp(xi)
    jr = numeric_jacobian(lambda d: right_minus(SE3.exp(xi + d), X), np.zeros(6))
    jl = numeric_jacobian(lambda d: (SE3.exp(xi + d) @ X.inverse()).log(), np.zeros(6))
    assert_close(se3.right_jacobian(xi), jr, atol=2e-8)
    assert_close(se3.left_jacobian(xi), jl, atol=2e-8)
    assert_close(se3.inverse_right_jacobian(xi) @ se3.right_jacobian(xi), np.eye(6), atol=1e-12)
    assert_close(se3.inverse_left_jacobian(xi) @ se3.left_jacobian(xi), np.eye(6), atol=1e-12)


@pytest.mark.parametrize("xi", XIS)
def test_composition_and_inverse_jacobians(xi):
    # Sola 2018, Sec. IV: d(XY)/dX = Ad(Y^-1), d(XY)/dY = I, d(X^-1)/dX = -Ad(X)
    X = SE3.exp(xi)
    Y = SE3.from_xyz_rpy(0.3, 1.0, -0.2, 0.4, 0.1, -1.0)
    XY = X @ Y
    j1 = numeric_jacobian(lambda d: right_minus(X @ SE3.exp(d) @ Y, XY), np.zeros(6))
    j2 = numeric_jacobian(lambda d: right_minus(X @ (Y @ SE3.exp(d)), XY), np.zeros(6))
    ji = numeric_jacobian(
        lambda d: right_minus((X @ SE3.exp(d)).inverse(), X.inverse()), np.zeros(6)
    )
    assert_close(j1, Y.inverse().adjoint(), atol=2e-8)
    assert_close(j2, np.eye(6), atol=2e-8)
    assert_close(ji, -X.adjoint(), atol=2e-8)


def test_jacobian_series_continuous_at_threshold():
    for t0 in (0.1, 0.2):
        t = np.array([t0 - 1e-12, t0 + 1e-12])
        phi = np.outer(t, [0.6, 0.0, 0.8])
        xi = np.concatenate([np.tile([0.4, -1.0, 2.0], (2, 1)), phi], axis=1)
        for f in (se3.right_jacobian, se3.inverse_right_jacobian, se3.left_jacobian):
            m = f(xi)
            assert_close(m[0], m[1], atol=1e-10)


# --------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 0.1, 0.2, 1.0, 2.5, PI - 1e-3])
def test_exp_log_round_trip(angle):
    rng = np.random.default_rng(8)
    axes = rng.normal(size=(30, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    xi = np.concatenate([rng.normal(size=(30, 3)), axes * angle], axis=1)
    R, t = se3.exp(xi)
    assert_close(se3.log(R, t), xi, atol=5e-13)
    for i in (0, 7):
        assert_close(SE3.exp(xi[i]).log(), xi[i], atol=5e-13)


@pytest.mark.parametrize("gap", [1e-6, 1e-10, 0.0])
def test_log_near_pi_reconstructs_the_pose(gap):
    rng = np.random.default_rng(9)
    axes = rng.normal(size=(30, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    xi = np.concatenate([rng.normal(size=(30, 3)), axes * (PI - gap)], axis=1)
    R, t = se3.exp(xi)
    R2, t2 = se3.exp(se3.log(R, t))
    assert_close(R2, R, atol=1e-12)
    assert_close(t2, t, atol=1e-12)
    for i in range(5):  # single-pose path
        Ri, ti = se3.exp(se3.log(R[i], t[i]))
        assert_close(Ri, R[i], atol=1e-12)
        assert_close(ti, t[i], atol=1e-12)


# --------------------------------------------------------------------------------------
# constructors and accessors
# --------------------------------------------------------------------------------------


def test_constructors_agree():
    x, y, z, r, p, yw = 1.0, -2.0, 0.5, 0.3, -0.2, 2.0
    a = SE3.from_xyz_rpy(x, y, z, r, p, yw)
    b = SE3.from_quaternion([x, y, z], a.quaternion())
    c = SE3.from_rotation_translation(so3.from_rpy(r, p, yw), [x, y, z])
    d = SE3.from_matrix(a.matrix())
    for o in (b, c, d):
        assert o.is_close(a, atol=1e-14)
    assert_close(a.rpy(), [r, p, yw], atol=1e-14)
    assert_close(a.translation, [x, y, z], atol=0)
    assert SE3.identity().is_close(SE3(), atol=0)


def test_inverse_and_point_action():
    T = SE3.from_xyz_rpy(1.0, -2.0, 0.5, 0.3, -0.2, 2.0)
    assert_close(T.inverse().matrix(), np.linalg.inv(T.matrix()), atol=1e-14)
    assert (T @ T.inverse()).is_close(SE3.identity(), atol=1e-14)
    pt = np.array([0.3, -0.1, 2.0])
    assert_close(T @ pt, T.rotation @ pt + T.translation, atol=1e-15)


def test_accessors_are_read_only():
    T = SE3.from_xyz_rpy(1, 2, 3, 0, 0, 0)
    with pytest.raises(ValueError):
        T.translation[0] = 5.0
    with pytest.raises(ValueError):
        T.rotation[0, 0] = 5.0
    b = SE3Batch.identity(2)
    with pytest.raises(ValueError):
        b.translation[0, 0] = 5.0
    with pytest.raises(ValueError):
        b.rotation[0, 0, 0] = 5.0


# --------------------------------------------------------------------------------------
# batches equal single operations
# --------------------------------------------------------------------------------------


def _random_batch(n: int, seed: int) -> SE3Batch:
    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.normal(size=(n, 3)) * 2, rng.normal(size=(n, 3))], axis=1)
    return SE3Batch.exp(xi)


def test_batch_operations_equal_single_operations():
    a, b = _random_batch(30, 0), _random_batch(30, 1)
    assert_batch_matches_singles(a, b, atol=1e-13)
    alog, q, rpy = a.log(), a.quaternion(), a.rpy()
    jr = se3.right_jacobian(alog)
    for i in range(len(a)):
        ai = a[i]
        assert_close(q[i], ai.quaternion(), atol=1e-14)
        assert_close(rpy[i], ai.rpy(), atol=1e-14)
        assert_close(jr[i], se3.right_jacobian(ai.log()), atol=1e-13)
    s = SE3.from_xyz_rpy(0.2, 0.1, -1.0, 0.1, 0.2, 0.3)
    assert (s @ a)[4].is_close(s @ a[4], atol=1e-13)
    assert (a @ s)[4].is_close(a[4] @ s, atol=1e-13)


def test_batch_container_behaviour():
    a = _random_batch(6, 2)
    singles = list(a)
    assert len(a) == 6
    assert SE3Batch.from_list(singles).is_close(a, atol=0)
    st = SE3Batch.stack([a, singles[1], a[2:4]])
    assert len(st) == 9
    assert st[6].is_close(singles[1], atol=0)
    assert SE3Batch.from_matrix(a.matrix()).is_close(a, atol=0)
    assert SE3Batch.from_quaternion(a.translation, a.quaternion()).is_close(a, atol=1e-14)
    xyz_rpy = np.concatenate([a.translation, a.rpy()], axis=1)
    assert SE3Batch.from_xyz_rpy(xyz_rpy).is_close(a, atol=1e-13)
    assert (a @ a.inverse()).is_close(SE3Batch.identity(6), atol=1e-13)


def test_raw_functions_accept_any_leading_shape():
    rng = np.random.default_rng(5)
    xi = rng.normal(size=(3, 4, 6))
    R, t = se3.exp(xi)
    assert R.shape == (3, 4, 3, 3)
    assert se3.right_jacobian(xi).shape == (3, 4, 6, 6)
    assert_close(se3.log(R, t)[2, 1], se3.log(R[2, 1], t[2, 1]), atol=1e-15)


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_unnormalized_or_zero_quaternion_raises():
    with pytest.raises(ValueError, match="quaternion: quaternion is not normalized"):
        SE3.from_quaternion([0, 0, 0], [0, 0, 0, 1.01])
    with pytest.raises(ValueError, match="quaternion: quaternion is zero"):
        SE3.from_quaternion([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"quaternion: .*non-finite"):
        SE3.from_quaternion([0, 0, 0], [0, 0, np.nan, 1])
    with pytest.raises(ValueError, match=r"quaternion: expected shape \(4,\)"):
        SE3.from_quaternion([0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match="batch index"):
        SE3Batch.from_quaternion(np.zeros((2, 3)), [[0, 0, 0, 1], [0, 0, 0, 2]])


def test_bad_rotation_or_translation_raises():
    with pytest.raises(ValueError, match="rotation: rotation is not orthonormal"):
        SE3(np.diag([1.0, 1.0, 1.01]))
    with pytest.raises(ValueError, match="det"):
        SE3(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="translation: contains 1 non-finite"):
        SE3(None, [0.0, np.inf, 0.0])
    with pytest.raises(ValueError, match=r"translation: expected shape \(3,\)"):
        SE3(None, [0.0, 0.0])
    m = np.eye(4)
    m[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        SE3.from_matrix(m)
    with pytest.raises(ValueError, match="xyz_rpy"):
        SE3.from_xyz_rpy(0, 0, 0, np.nan, 0, 0)
    with pytest.raises(ValueError, match=r"xi: expected shape \(6,\)"):
        SE3.exp([0.0] * 5)
    with pytest.raises(ValueError, match="batch length"):
        _random_batch(2, 0) @ _random_batch(3, 0)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 0.1, 0.2 - 1e-13, 0.2 + 1e-13, 1.5, 3.0])
def test_single_input_scalar_path_equals_vectorized_path(angle):
    rng = np.random.default_rng(12)
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    xi = np.concatenate([rng.normal(size=(6, 3)), axes * angle], axis=1)
    for f in (se3.right_jacobian, se3.left_jacobian, se3.inverse_right_jacobian):
        batch = f(xi)
        for i in range(len(xi)):
            assert_close(f(xi[i]), batch[i], atol=1e-14)
    R, t = se3.exp(xi)
    for i in range(len(xi)):
        Ri, ti = se3.exp(xi[i])
        assert_close(Ri, R[i], atol=1e-15)
        assert_close(ti, t[i], atol=1e-15)


def test_inverse_adjoint_equals_adjoint_of_inverse():
    b = _random_batch(10, 7)
    ref = b.inverse().adjoint()
    assert_close(b.inverse_adjoint(), ref, atol=1e-13)
    for i in (0, 5):
        assert_close(b[i].inverse_adjoint(), ref[i], atol=1e-13)
        assert_close(b[i].inverse_adjoint() @ b[i].adjoint(), np.eye(6), atol=1e-12)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.1, 1.0, 3.0])
def test_inverse_right_jacobian_stacked_equals_the_block_form(scale):
    # the pose graph's expanded form against Jl(-xi)^-1 by blocks, rotations below pi
    rng = np.random.default_rng(6)
    xi = rng.normal(0.0, scale, (300, 6))
    if scale == 0.0:
        xi[:, :3] = rng.normal(size=(300, 3))
    xi = xi[np.linalg.norm(xi[:, 3:], axis=1) < 3.1]
    got = se3.inverse_right_jacobian_stacked(xi)
    np.testing.assert_allclose(got, se3.inverse_right_jacobian(xi), rtol=0, atol=1e-13)
    # and it inverts the right Jacobian
    eye = np.broadcast_to(np.eye(6), got.shape)
    np.testing.assert_allclose(got @ se3.right_jacobian(xi), eye, rtol=0, atol=1e-11)


def test_inverse_adjoint_float_equals_the_stacked_form():
    rng = np.random.default_rng(9)
    for _ in range(20):
        M = se3.to_matrix(*se3.exp(rng.normal(0.0, 2.0, 6)))
        np.testing.assert_allclose(
            se3.inverse_adjoint_float(M), se3.inverse_adjoint(M[:3, :3], M[:3, 3]), atol=1e-14
        )
        np.testing.assert_allclose(
            se3.inverse_adjoint_float(M) @ se3.adjoint(M[:3, :3], M[:3, 3]), np.eye(6), atol=1e-12
        )


def test_relative_adjoint_float_equals_the_adjoint_of_the_relative_pose():
    rng = np.random.default_rng(10)
    for _ in range(20):
        Ta, Tb = (se3.to_matrix(*se3.exp(rng.normal(0.0, 2.0, 6))) for _ in range(2))
        M = np.linalg.inv(Ta) @ Tb
        np.testing.assert_allclose(
            se3.relative_adjoint_float(Ta, Tb), se3.adjoint(M[:3, :3], M[:3, 3]), atol=1e-13
        )
