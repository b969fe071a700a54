"""SO(3) helpers: exp/log (tiny angles, near and at pi), Jacobians against central
differences, quaternion and roll-pitch-yaw conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numeric_helpers import assert_close, expm, numeric_jacobian

from orasis_uncertainty.geometry import so3

PI = math.pi


def _axes(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_hat_vee_and_cross_product():
    a, b = np.array([0.3, -1.2, 2.0]), np.array([1.0, 0.5, -0.7])
    assert_close(so3.hat(a) @ b, np.cross(a, b), atol=1e-15)
    assert_close(so3.vee(so3.hat(a)), a, atol=0)


def test_exp_equals_matrix_exponential_and_is_orthonormal():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(6, 3))
    R = so3.exp(w)
    for i in range(6):
        assert_close(R[i], expm(so3.hat(w[i])), atol=1e-12)
    assert_close(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    assert_close(np.linalg.det(R), np.ones(6), atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-15, 1e-10, 1e-6, 0.0999999, 0.1, 0.5, 2.0, 3.0])
def test_log_exp_round_trip_small_and_regular_angles(angle):
    w = _axes(20, 1) * angle
    assert_close(so3.log(so3.exp(w)), w, atol=1e-14)


@pytest.mark.parametrize("gap", [0.3, 1e-3, 1e-6, 1e-9, 1e-12, 0.0])
def test_log_near_and_at_pi(gap):
    # near pi sin(t) -> 0; the axis must come from the symmetric part
    w = _axes(50, 2) * (PI - gap)
    R = so3.exp(w)
    v = so3.log(R)
    assert np.all(np.linalg.norm(v, axis=1) <= PI + 1e-12)
    assert_close(so3.exp(v), R, atol=1e-13)
    if gap > 0:  # away from pi itself the vector is unique
        assert_close(v, w, atol=1e-13)
    for i in range(10):  # the single-matrix (scalar) path agrees
        vi = so3.log(R[i])
        assert_close(so3.exp(vi), R[i], atol=1e-13)
        if gap > 0:
            assert_close(vi, v[i], atol=1e-13)


def test_log_of_exact_half_turns():
    for axis in np.eye(3):
        R = np.eye(3) - 2.0 * (np.eye(3) - np.outer(axis, axis))  # rotation by pi
        v = so3.log(R)
        assert np.linalg.norm(v) == pytest.approx(PI)
        assert abs(abs(v @ axis) - PI) < 1e-12
        assert_close(so3.exp(v), R, atol=1e-14)


WS = [
    np.array([0.1, -0.2, 0.3]),
    np.array([1e-9, 0.0, -2e-9]),
    np.array([0.05, 0.02, 0.04]),
    np.array([1.0, 2.0, -0.5]),
    np.array([0.0, 0.0, 3.1]),
]


@pytest.mark.parametrize("w", WS)
def test_jacobians_match_central_differences(w):
    R = so3.exp(w)
    jr = numeric_jacobian(lambda d: so3.log(R.T @ so3.exp(w + d)), np.zeros(3))
    jl = numeric_jacobian(lambda d: so3.log(so3.exp(w + d) @ R.T), np.zeros(3))
    assert_close(so3.right_jacobian(w), jr, atol=1e-8)
    assert_close(so3.left_jacobian(w), jl, atol=1e-8)
    assert_close(so3.left_jacobian(w), so3.right_jacobian(-w), atol=1e-15)
    assert_close(so3.inverse_right_jacobian(w) @ so3.right_jacobian(w), np.eye(3), atol=1e-12)
    assert_close(so3.inverse_left_jacobian(w) @ so3.left_jacobian(w), np.eye(3), atol=1e-12)


def test_jacobian_series_are_continuous_at_the_threshold():
    t = np.array([0.1 - 1e-12, 0.1 + 1e-12])
    w = np.outer(t, [0.6, 0.0, 0.8])
    for f in (so3.right_jacobian, so3.inverse_right_jacobian, so3.exp):
        m = f(w)
        assert_close(m[0], m[1], atol=1e-11)


def test_quaternion_known_values_and_round_trip():
    # rotation by 0.3 rad about z: q = (0, 0, sin 0.15, cos 0.15)
    q = np.array([0.0, 0.0, math.sin(0.15), math.cos(0.15)])
    assert_close(so3.from_quaternion(q), so3.rotz(0.3), atol=1e-15)
    assert_close(so3.to_quaternion(so3.rotz(0.3)), q, atol=1e-15)
    # q and -q give the same rotation; to_quaternion returns w >= 0
    assert_close(so3.from_quaternion(-q), so3.rotz(0.3), atol=1e-15)
    rng = np.random.default_rng(4)
    qs = rng.normal(size=(200, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    R = so3.from_quaternion(qs)
    back = so3.to_quaternion(R)
    assert np.all(back[:, 3] >= 0)
    sign = np.where(qs[:, 3:] < 0, -1.0, 1.0)
    assert_close(back, qs * sign, atol=1e-14)


def test_quaternion_of_half_turns_is_robust():
    # w = 0: the trace pivot is useless, Shepperd's method picks a diagonal pivot
    for axis in [*np.eye(3), np.array([1.0, 1.0, 0.0]) / math.sqrt(2)]:
        R = so3.exp(axis * PI)
        q = so3.to_quaternion(R)
        assert abs(q[3]) < 1e-15
        assert_close(so3.from_quaternion(q), R, atol=1e-15)


def test_rpy_is_fixed_axis_zyx_ros_convention():
    r, p, y = 0.1, -0.4, 2.5
    R = so3.from_rpy(r, p, y)
    assert_close(R, so3.rotz(y) @ so3.roty(p) @ so3.rotx(r), atol=1e-15)
    assert_close(so3.to_rpy(R), [r, p, y], atol=1e-14)
    # quaternion of yaw only
    assert_close(so3.to_quaternion(so3.from_rpy(0, 0, 0.3)), [0, 0, math.sin(0.15), math.cos(0.15)])


def test_rpy_round_trip_batch_and_gimbal_lock():
    rng = np.random.default_rng(6)
    n = 300
    rpy = np.stack(
        [
            rng.uniform(-PI, PI, n),
            rng.uniform(-PI / 2 + 1e-3, PI / 2 - 1e-3, n),
            rng.uniform(-PI, PI, n),
        ],
        axis=1,
    )
    R = so3.from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    assert_close(so3.to_rpy(R), rpy, atol=1e-10)
    # at pitch = +-pi/2 only roll -+ yaw is defined: the matrix must still round-trip
    for pitch in (PI / 2, -PI / 2):
        R = so3.from_rpy(0.7, pitch, -0.2)
        back = so3.to_rpy(R)
        assert back[0] == 0.0
        assert_close(so3.from_rpy(*back), R, atol=1e-12)


@pytest.mark.parametrize(
    "angle", [0.0, 1e-8, 0.05, 0.1 - 1e-13, 0.1, 0.1 + 1e-13, 0.2, 1.5, 2.7, 3.0]
)
def test_single_input_scalar_path_equals_vectorized_path(angle):
    w = _axes(8, 11) * angle
    for f in (
        so3.exp,
        so3.right_jacobian,
        so3.left_jacobian,
        so3.inverse_right_jacobian,
        so3.inverse_left_jacobian,
    ):
        batch = f(w)
        for i in range(len(w)):
            assert_close(f(w[i]), batch[i], atol=1e-15)
    R = so3.exp(w)
    logs = so3.log(R)
    for i in range(len(w)):
        assert_close(so3.log(R[i]), logs[i], atol=1e-14)


def test_single_matrix_conversions_equal_vectorized():
    rng = np.random.default_rng(13)
    q = rng.normal(size=(40, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # every pivot
    R = so3.from_quaternion(q)
    qb, rb = so3.to_quaternion(R), so3.to_rpy(R)
    for i in range(len(q)):
        assert_close(so3.to_quaternion(R[i]), qb[i], atol=1e-15)
        assert_close(so3.to_rpy(R[i]), rb[i], atol=1e-15)
        assert_close(so3.from_rpy(*rb[i]), so3.from_rpy(*rb[i : i + 1].T)[0], atol=1e-15)
    lock = so3.from_rpy(0.7, PI / 2, -0.2)
    assert_close(so3.to_rpy(lock), so3.to_rpy(lock[None])[0], atol=1e-15)


def test_log_of_a_mixed_batch_emits_no_warnings():
    # identity (symmetric part zero), exact half turn, near pi and generic, 2-D batch shape
    import warnings

    R = np.stack(
        [
            np.eye(3),
            so3.exp([0.0, 0.0, PI]),
            so3.exp([PI - 1e-9, 0.0, 0.0]),
            so3.exp([0.3, 0.2, 0.1]),
        ]
    ).reshape(2, 2, 3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        v = so3.log(R)
    assert v.shape == (2, 2, 3)
    assert_close(v[0, 0], np.zeros(3), atol=0)
    assert_close(so3.exp(v), R, atol=1e-14)
