"""SE(2) geometry: reference values, Jacobians against central differences, round trips,
batch/single agreement and input validation.

Reference values are from docs/reference_values.md, which takes them from
borglab/gtsam gtsam/geometry/tests/testPose2.cpp (GTSAM) and artivis/manif
test/se2/gtest_se2.cpp (manif); each test names its item.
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

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch

PI = math.pi


def assert_pose(p: SE2, x: float, y: float, theta: float, atol: float) -> None:
    assert p.x == pytest.approx(x, abs=atol)
    assert p.y == pytest.approx(y, abs=atol)
    dth = (p.theta - theta + PI) % (2 * PI) - PI
    assert abs(dth) <= atol, (p.theta, theta)


# --------------------------------------------------------------------------------------
# docs/reference_values.md items
# --------------------------------------------------------------------------------------


def test_exp_small_tangent_matches_gtsam_item1():
    # docs/reference_values.md item 1 (GTSAM testPose2.cpp, Expmap)
    assert_pose(SE2.exp([0.01, -0.015, 0.018]), 0.0101345, -0.0149092, 0.018, 5e-8)


def test_exp_quarter_half_and_full_turns_item2():
    # docs/reference_values.md item 2 (GTSAM testPose2.cpp, expmap2 / expmap0 full circle)
    assert_pose(SE2.exp([PI / 2, 0, PI / 2]), 1.0, 1.0, PI / 2, 1e-12)
    p = SE2.exp([PI, 0, PI])
    assert_pose(p, 0.0, 2.0, PI, 1e-12)
    assert p.theta == pytest.approx(PI)  # (-pi, pi]: +pi, not -pi
    assert SE2.exp([2 * PI, 0, 2 * PI]).is_close(SE2.identity(), atol=1e-12)


def test_exp_log_pure_sideways_item3():
    # docs/reference_values.md item 3 (manif gtest_se2.cpp, SE2 exp/log of (0, 0.3, 0.3))
    p = SE2.exp([0.0, 0.3, 0.3])
    assert_pose(p, -0.0446635, 0.29552, 0.3, 5e-7)
    assert_close(p.log(), [0.0, 0.3, 0.3], atol=1e-14)


def test_right_plus_item4():
    # docs/reference_values.md item 4 (GTSAM testPose2.cpp, retract with full Expmap)
    p = SE2(1, 2, PI / 2) @ SE2.exp([0.01, -0.015, 0.99])
    assert_pose(p, 1.00811, 2.01528, 2.5608, 5e-6)


def test_compose_value_and_jacobians_item5():
    # docs/reference_values.md item 5 (GTSAM testPose2.cpp, compose_a)
    a = SE2(math.sqrt(0.5), math.sqrt(0.5), PI / 4)
    b = SE2(0, 2, PI / 2)
    ab = a @ b
    assert_pose(ab, -math.sqrt(0.5), 3 * math.sqrt(0.5), 3 * PI / 4, 1e-12)
    # d(ab)/da = Ad(b^-1), d(ab)/db = I (Sola 2018, Sec. IV: Jacobians of composition)
    assert_close(b.inverse().adjoint(), [[0, 1, 0], [-1, 0, 2], [0, 0, 1]], atol=1e-12)
    j1 = numeric_jacobian(lambda d: right_minus((a @ SE2.exp(d)) @ b, ab), np.zeros(3))
    j2 = numeric_jacobian(lambda d: right_minus(a @ (b @ SE2.exp(d)), ab), np.zeros(3))
    assert_close(j1, [[0, 1, 0], [-1, 0, 2], [0, 0, 1]], atol=1e-8)
    assert_close(j2, np.eye(3), atol=1e-8)


def test_between_value_and_jacobian_item6():
    # docs/reference_values.md item 6 (GTSAM testPose2.cpp, between)
    a = SE2(1, 2, PI / 2)
    b = SE2(-1, 4, PI)
    d = a.between(b)
    assert_pose(d, 2.0, 2.0, PI / 2, 1e-12)
    expected = np.array([[0, -1, -2], [1, 0, -2], [0, 0, -1]], dtype=float)
    # closed form: d(a^-1 b)/da = -Ad(d^-1)
    assert_close(-d.inverse().adjoint(), expected, atol=1e-12)
    j = numeric_jacobian(lambda e: right_minus((a @ SE2.exp(e)).between(b), d), np.zeros(3))
    assert_close(j, expected, atol=1e-8)


def test_compose_value_item7():
    # docs/reference_values.md item 7 (GTSAM testPose2.cpp, compose_b/c)
    assert_pose(SE2(1.23, 2.30, 0.2) @ SE2(0.53, 0.39, 0.15), 1.67195, 2.78752, 0.35, 5e-6)


def test_inverse_value_item8_and_not_the_seed_typo():
    # docs/reference_values.md item 8 (GTSAM testPose2.cpp, inverse)
    p = SE2(0.7, 2.3, PI / 3)
    inv = p.inverse()
    assert_pose(inv, -2.341858428704209, -0.543782217350893, -1.04719755119660, 1e-12)
    # MISSION.md: correct inverse of (theta, X, Y) is
    # (-theta, -X cos(theta) - Y sin(theta), X sin(theta) - Y cos(theta)); the paper's plane
    # formula flips a sign. Check the correct components explicitly.
    c, s = math.cos(PI / 3), math.sin(PI / 3)
    assert inv.x == pytest.approx(-0.7 * c - 2.3 * s, abs=1e-15)
    assert inv.y == pytest.approx(0.7 * s - 2.3 * c, abs=1e-15)
    assert inv.y != pytest.approx(0.7 * s + 2.3 * c, abs=1e-3)
    assert (p @ inv).is_close(SE2.identity(), atol=1e-15)
    assert (inv @ p).is_close(SE2.identity(), atol=1e-15)
    assert_close(inv.matrix(), np.linalg.inv(p.matrix()), atol=1e-15)


def test_compose_method_equals_matmul_and_rejects_a_batch_item7():
    a, b = SE2(1.23, 2.30, 0.2), SE2(0.53, 0.39, 0.15)
    assert a.compose(b).to_array().tolist() == (a @ b).to_array().tolist()
    assert_pose(a.compose(b), 1.67195, 2.78752, 0.35, 5e-6)
    with pytest.raises(ValueError, match="other must be an SE2"):
        a.compose(SE2Batch.identity(2))

    class Tagged(SE2):
        pass

    tagged = Tagged(0.53, 0.39, 0.15)
    assert a.compose(tagged).to_array().tolist() == (a @ b).to_array().tolist()
    assert (a @ tagged).to_array().tolist() == (a @ b).to_array().tolist()


def test_compose_to_pi_and_between_item9():
    # docs/reference_values.md item 9 (GTSAM testPose2.cpp, compose_d / between with pi)
    assert_pose(SE2(1, 1, PI / 2) @ SE2(2, 2, PI / 2), -1.0, 3.0, PI, 1e-12)
    assert_pose(SE2(1, 1, PI).between(SE2(2, 2, PI / 2)), -1.0, -1.0, -PI / 2, 1e-12)


def test_right_jacobian_value_item10():
    # docs/reference_values.md item 10 (manif gtest_se2.cpp; Sola 2018 App. C)
    expected = [
        [0.985067, -0.148878, -0.138968],
        [0.148878, 0.985067, 0.036187],
        [0.0, 0.0, 1.0],
    ]
    assert_close(se2.right_jacobian([0.1, 0.27, -0.3]), expected, atol=1e-6)


def test_adjoint_sandwich_heading_seen_from_20m_item11():
    # docs/reference_values.md item 11 (GTSAM TransformCovariance test): Ad C Ad^T
    ad = SE2(20, 0, 0).adjoint()
    c = np.diag([0.0, 0.0, 0.01])
    assert_close(np.diag(ad @ c @ ad.T), [0.0, 4.0, 0.01], atol=1e-12)


# Smith-Cheeseman first-order example of docs/reference_values.md (re-derived there and checked
# against central differences): p1 = (1, 0.5, 0.4), p2 = (2, -0.3, 0.7).
P1 = (1.0, 0.5, 0.4)
P2 = (2.0, -0.3, 0.7)


def test_smith_cheeseman_compound_jacobian_in_parent_coordinates():
    # docs/reference_values.md, Smith-Cheeseman first order, J_compound: derivative of the
    # composed (x, y, theta) with respect to the six additive parameters.
    expected = [
        [1, 0, -0.502518, 0.921061, -0.389418, 0],
        [0, 1, 1.958947, 0.389418, 0.921061, 0],
        [0, 0, 1, 0, 0, 1],
    ]
    j = numeric_jacobian(lambda v: se2.compose(v[:3], v[3:]), np.array(P1 + P2))
    assert_close(j, expected, atol=2e-6)


def test_smith_cheeseman_inverse_jacobian_in_parent_coordinates():
    # docs/reference_values.md, Smith-Cheeseman first order, J_inverse(p1)
    expected = [[-0.921061, -0.389418, -0.071112], [0.389418, -0.921061, 1.11577], [0, 0, -1]]
    j = numeric_jacobian(se2.inverse, np.array(P1))
    assert_close(j, expected, atol=2e-6)


def test_right_convention_compound_covariance_reference():
    # docs/reference_values.md: compounded right covariance Ad(p2^-1) S1 Ad(p2^-1)^T + S2
    # (gtsam 4.3.0 agrees, per that file)
    s1 = np.diag([0.01, 0.02, 0.05])
    s2 = np.diag([0.03, 0.01, 0.02])
    j1 = SE2(*P2).inverse().adjoint()
    c = j1 @ s1 @ j1.T + s2
    expected = np.array(
        [[0.159349, 0.106354, 0.075894], [0.106354, 0.115151, 0.066821], [0.075894, 0.066821, 0.07]]
    )
    assert_close(c, expected, atol=2e-6)


# --------------------------------------------------------------------------------------
# Jacobians against central differences
# --------------------------------------------------------------------------------------

TANGENTS = [
    np.array([0.1, 0.27, -0.3]),
    np.array([1.5, -2.0, 1e-9]),
    np.array([-0.4, 0.8, 0.05]),
    np.array([0.3, 0.2, 0.15]),
    np.array([2.0, 1.0, 3.1]),
    np.array([-1.0, 0.5, -2.9]),
]


@pytest.mark.parametrize("xi", TANGENTS)
def test_right_and_left_jacobians_match_central_differences(xi):
    x = SE2.exp(xi)
    jr = numeric_jacobian(lambda d: right_minus(SE2.exp(xi + d), x), np.zeros(3))
    assert_close(se2.right_jacobian(xi), jr, atol=1e-8)
    jl = numeric_jacobian(lambda d: (SE2.exp(xi + d) @ x.inverse()).log(), np.zeros(3))
    assert_close(se2.left_jacobian(xi), jl, atol=1e-8)
    assert_close(se2.inverse_right_jacobian(xi), np.linalg.inv(se2.right_jacobian(xi)), atol=1e-12)
    assert_close(se2.inverse_left_jacobian(xi), np.linalg.inv(se2.left_jacobian(xi)), atol=1e-12)


@pytest.mark.parametrize("xi", TANGENTS)
def test_inverse_jacobian_is_minus_adjoint(xi):
    # Sola 2018, Sec. IV (Jacobian of the inverse): d(X^-1)/dX = -Ad(X)
    x = SE2.exp(xi)
    j = numeric_jacobian(
        lambda d: right_minus((x @ SE2.exp(d)).inverse(), x.inverse()), np.zeros(3)
    )
    assert_close(j, -x.adjoint(), atol=1e-8)


@pytest.mark.parametrize("xi", TANGENTS)
def test_adjoint_moves_perturbation_across(xi):
    # T Exp(d) = Exp(Ad(T) d) T
    t = SE2(0.7, -1.2, 2.2)
    d = xi * 0.37
    lhs = t @ SE2.exp(d)
    rhs = SE2.exp(t.adjoint() @ d) @ t
    assert lhs.is_close(rhs, atol=1e-12)


def test_ad_is_the_lie_bracket_and_generates_adjoint():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=3), rng.normal(size=3)
    ha, hb = se2.hat(a), se2.hat(b)
    assert_close(se2.ad(a) @ b, se2.vee(ha @ hb - hb @ ha), atol=1e-14)
    # Ad(Exp(xi)) = expm(ad(xi)), matrix exponential by its (converging) Taylor series
    assert_close(SE2.exp(a).adjoint(), expm(se2.ad(a)), atol=1e-12)


# --------------------------------------------------------------------------------------
# round trips and small / large angles
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("w", [0.0, 1e-12, 1e-8, 1e-5, 0.0999999, 0.1, 0.1000001, 1.0, 3.0])
def test_exp_log_round_trip_across_series_thresholds(w):
    for sign in (1.0, -1.0):
        xi = np.array([0.4, -1.3, sign * w])
        assert_close(SE2.exp(xi).log(), xi, atol=1e-14)
        assert_close(se2.log(se2.exp(xi)), xi, atol=1e-14)
        assert_close(se2.exp(xi), SE2.exp(xi).to_array(), atol=1e-15)


def test_exp_matches_matrix_exponential():
    rng = np.random.default_rng(1)
    for xi in rng.normal(size=(5, 3)):
        assert_close(SE2.exp(xi).matrix(), expm(se2.hat(xi)), atol=1e-12)


def test_log_near_pi_and_at_pi():
    for th in (PI, PI - 1e-12, -PI + 1e-12, PI - 1e-6):
        p = SE2(0.3, -0.7, th)
        assert SE2.exp(p.log()).is_close(p, atol=1e-12)
    assert SE2(0, 0, PI).log()[2] == pytest.approx(PI)


def test_theta_is_wrapped_to_half_open_interval():
    assert SE2(0, 0, 3 * PI).theta == pytest.approx(PI)
    assert SE2(0, 0, -PI).theta == pytest.approx(PI)
    assert SE2(0, 0, 7.0).theta == pytest.approx(7.0 - 2 * PI)
    assert (SE2(0, 0, 3.0) @ SE2(0, 0, 3.0)).theta == pytest.approx(6.0 - 2 * PI)
    assert SE2(0, 0, PI).inverse().theta == pytest.approx(PI)
    w = se2.wrap_angle(np.array([-PI, PI, 3 * PI, -3 * PI, 0.5]))
    assert_close(w, [PI, PI, PI, PI, 0.5])


def test_matrix_round_trip_and_point_action():
    p = SE2(1.5, -0.5, 2.0)
    assert SE2.from_matrix(p.matrix()).is_close(p, atol=1e-15)
    assert_close(p.rotation, p.matrix()[:2, :2])
    assert_close(p.translation, [1.5, -0.5])
    pt = np.array([0.3, 0.9])
    assert_close(p @ pt, p.matrix()[:2, :2] @ pt + p.translation, atol=1e-15)
    pts = np.array([[0.3, 0.9], [1.0, 2.0]])
    assert_close(p @ pts, (p.matrix()[:2, :2] @ pts.T).T + p.translation)


# --------------------------------------------------------------------------------------
# batches equal single operations
# --------------------------------------------------------------------------------------


def _random_batch(n: int, seed: int) -> SE2Batch:
    rng = np.random.default_rng(seed)
    return SE2Batch(rng.normal(size=n) * 3, rng.normal(size=n) * 3, rng.uniform(-PI, PI, n))


def test_batch_operations_equal_single_operations():
    a, b = _random_batch(40, 0), _random_batch(40, 1)
    assert_batch_matches_singles(a, b, atol=1e-13)
    alog = a.log()
    ex = SE2Batch.exp(alog)
    jr = se2.right_jacobian(alog)
    jri = se2.inverse_right_jacobian(alog)
    for i in range(len(a)):
        ai = a[i]
        assert ex[i].is_close(ai, atol=1e-12)
        assert_close(jr[i], se2.right_jacobian(ai.log()), atol=1e-13)
        assert_close(jri[i], np.linalg.inv(jr[i]), atol=1e-12)
    # broadcasting a single pose against a batch
    s = SE2(0.2, 0.1, -1.0)
    for i in (0, 17):
        assert (s @ a)[i].is_close(s @ a[i], atol=1e-13)
        assert (a @ s)[i].is_close(a[i] @ s, atol=1e-13)


def test_batch_container_behaviour():
    a = _random_batch(5, 2)
    assert len(a) == 5
    singles = list(a)
    assert SE2Batch.from_list(singles).is_close(a, atol=0)
    st = SE2Batch.stack([a, singles[0], a[1:3]])
    assert len(st) == 8
    assert st[5].is_close(singles[0], atol=0)
    assert st[6].is_close(singles[1], atol=0)
    assert isinstance(a[1:3], SE2Batch)
    assert len(a[1:3]) == 2
    assert_close(a.matrix()[3], singles[3].matrix())
    assert SE2Batch.from_matrix(a.matrix()).is_close(a, atol=1e-14)
    assert SE2Batch.from_array(a.to_array()).is_close(a, atol=0)
    assert (a @ a.inverse()).is_close(SE2Batch.identity(5), atol=1e-13)


def test_raw_functions_accept_any_leading_shape():
    rng = np.random.default_rng(5)
    p = rng.normal(size=(4, 6, 3))
    q = rng.normal(size=(4, 6, 3))
    out = se2.compose(p, q)
    assert out.shape == (4, 6, 3)
    assert_close(out[2, 3], se2.compose(p[2, 3], q[2, 3]))
    assert se2.right_jacobian(p).shape == (4, 6, 3, 3)
    assert se2.adjoint(p).shape == (4, 6, 3, 3)
    assert_close(se2.log(se2.exp(p))[1, 1], se2.log(se2.exp(p[1, 1])))


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_non_finite_pose_raises_naming_the_component():
    with pytest.raises(ValueError, match="x"):
        SE2(float("nan"), 0, 0)
    with pytest.raises(ValueError, match="theta"):
        SE2(0, 0, float("inf"))
    with pytest.raises(ValueError, match="real numbers"):
        SE2("a", 0, 0)


def test_bad_matrix_or_tangent_raises():
    m = np.eye(3)
    m[0, 0] = 2.0
    with pytest.raises(ValueError, match="not orthonormal"):
        SE2.from_matrix(m)
    m = np.eye(3)
    m[2, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        SE2.from_matrix(m)
    refl = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det"):
        SE2.from_matrix(refl)
    with pytest.raises(ValueError, match="shape"):
        SE2.exp([1.0, 2.0])
    with pytest.raises(ValueError, match="non-finite"):
        SE2.exp([1.0, np.nan, 0.0])


def test_bad_batch_input_raises():
    with pytest.raises(ValueError, match="equal length"):
        SE2Batch([0.0, 1.0], [0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="theta"):
        SE2Batch([0.0], [0.0], [np.nan])
    with pytest.raises(ValueError, match="batch length"):
        _random_batch(3, 0) @ _random_batch(4, 0)
    with pytest.raises(ValueError, match="expected SE2"):
        SE2Batch.from_list([SE2(0, 0, 0), (0, 0, 0)])
    with pytest.raises(ValueError, match="point"):
        SE2(0, 0, 0) @ np.array([1.0, 2.0, 3.0])


@pytest.mark.parametrize("w", [0.0, 1e-9, -0.05, 0.1 - 1e-13, 0.1 + 1e-13, -2.0, 3.1])
def test_single_input_scalar_path_equals_vectorized_path(w):
    xi = np.array([[0.4, -1.3, w], [2.0, 0.1, -w]])
    for f in (se2.exp, se2.log, se2.right_jacobian, se2.left_jacobian, se2.inverse_right_jacobian):
        batch = f(xi)
        for i in range(2):
            assert_close(f(xi[i]), batch[i], atol=1e-15)


def test_inverse_adjoint_equals_adjoint_of_inverse():
    b = _random_batch(20, 7)
    ref = b.inverse().adjoint()
    assert_close(b.inverse_adjoint(), ref, atol=1e-13)
    assert_close(se2.inverse_adjoint(b.to_array()), ref, atol=1e-13)
    for i in (0, 5):
        assert_close(b[i].inverse_adjoint(), ref[i], atol=1e-13)
        assert_close(b[i].inverse_adjoint() @ b[i].adjoint(), np.eye(3), atol=1e-13)
        assert_close(se2.inverse_adjoint(b[i].to_array()), ref[i], atol=1e-13)
        assert_close(se2.adjoint(b[i].to_array()), b[i].adjoint(), atol=0)


def test_angles_inside_the_interval_are_kept_bit_exact():
    for t in np.linspace(-3.1, 3.1, 101):
        assert SE2(0.0, 0.0, float(t)).theta == float(t)
        assert SE2.exp([0.0, 0.0, float(t)]).theta == float(t)
    m = np.array([[-1.0, -0.0, 0.0], [-0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])  # atan2 gives -pi
    assert SE2.from_matrix(m).theta == PI
    assert se2.from_matrix(m[None])[0, 2] == PI
    assert se2.from_matrix(m)[2] == PI


def test_batch_views_are_read_only():
    a = _random_batch(3, 0)
    for view in (a.x, a.y, a.theta, a.translation, a.to_array()):
        with pytest.raises(ValueError):
            view[0] = 1.0


def test_cos_sin_half_angle_form_matches_numpy():
    rng = np.random.default_rng(21)
    th = np.concatenate(
        [
            rng.uniform(-PI, PI, 5000),
            [PI, -PI, np.nextafter(PI, 0), PI / 2, -PI / 2, 0.0, -0.0, 1e-300],
            rng.uniform(-50, 50, 1000),
        ]
    )
    c, s = se2.cos_sin(th)
    assert_close(c, np.cos(th), atol=4e-16 * 50)
    assert_close(s, np.sin(th), atol=4e-16 * 50)
    assert_close(c[:5000], np.cos(th[:5000]), atol=4.5e-16)
    assert_close(s[:5000], np.sin(th[:5000]), atol=4.5e-16)
    c1, s1 = se2.cos_sin(th[:10])  # small input: numpy's own cos/sin
    assert_close(c1, np.cos(th[:10]), atol=0)
    assert_close(s1, np.sin(th[:10]), atol=0)


def test_from_matrix_of_a_float64_array_is_that_of_the_checked_path():
    # a float64 (3, 3) array takes scalar code: the same pose, and every refusal the same
    # error as for the same matrix given as nested lists (the checked path)
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = SE2(*rng.normal(size=2), rng.uniform(-np.pi, np.pi))
        M = p.matrix()
        a, b = SE2.from_matrix(M), SE2.from_matrix(M.tolist())
        assert (a.x, a.y, a.theta) == (b.x, b.y, b.theta)
    bad = []
    for i, j, v in ((0, 0, 1.0 + 2e-6), (1, 0, float("nan")), (0, 2, float("inf")),
                    (2, 1, 2e-9), (2, 2, 1.0 + 2e-9)):  # fmt: skip
        m = np.eye(3)
        m[i, j] = v
        bad.append(m)
    bad.append(np.diag([1.0, -1.0, 1.0]))
    for m in bad:
        with pytest.raises(ValueError) as fast:
            SE2.from_matrix(m)
        with pytest.raises(ValueError) as checked:
            SE2.from_matrix(m.tolist())
        assert str(fast.value) == str(checked.value)


def test_between_entries_equal_the_matrix_product_for_floats_and_arrays():
    rng = np.random.default_rng(3)
    Ta = se2.to_matrix(rng.normal(size=(5, 3)))
    Tb = se2.to_matrix(rng.normal(size=(5, 3)))
    want = np.linalg.inv(Ta) @ Tb

    def entries(T):
        return tuple(T[..., i, j] for i in (0, 1) for j in (0, 1, 2))

    got = np.stack(se2.between_entries(entries(Ta), entries(Tb)), axis=-1)
    np.testing.assert_allclose(got, want[:, :2, :].reshape(5, 6), atol=1e-12)
    one = se2.between_entries(tuple(map(float, entries(Ta[0]))), tuple(map(float, entries(Tb[0]))))
    assert all(isinstance(v, float) for v in one)
    np.testing.assert_allclose(one, got[0], atol=1e-15)
