"""TransformStore: the paper's examples, partial relations, gating, moving frames, bad input.

Seed: R. Schott, "On mobile robots: a probabilistic model for the representation and
manipulation of spatial uncertainty" (its section 2): Example 1
(D_OB2 = D_OB1 o D_B1B2), Example 2 (D*_O2B = D_O2B n (D_O1O2^-1 o D_O1B)), the two walls.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.persistence import states_equal, store_state
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C2 = np.diag([0.01, 0.02, 0.003])
C3 = np.diag([0.01, 0.02, 0.015, 0.002, 0.003, 0.004])


def ut2(x, y, th, C=C2):
    return UncertainTransform(SE2(x, y, th), C)


def ut3(xyz, rpy, C=C3):
    return UncertainTransform(SE3.from_xyz_rpy(*xyz, *rpy), C)


def pos_only2(x, y, var=0.01):
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / var
    return UncertainTransform.from_information(SE2(x, y, 0.0), info)


def assert_ut_close(a, b, atol=1e-10):
    np.testing.assert_allclose(a.mean.matrix(), b.mean.matrix(), atol=atol, rtol=0)
    np.testing.assert_allclose(a.cov, b.cov, atol=atol, rtol=0)


# ---------------------------------------------------------------------------- Example 1
@pytest.mark.parametrize("dim", [2, 3])
def test_example1_beacon_through_beacon_is_first_order_compounding(dim):
    d_ob1 = ut2(1.0, 0.5, 0.4) if dim == 2 else ut3((1.0, 0.5, 0.2), (0.1, -0.2, 0.4))
    d_b1b2 = ut2(2.0, -0.3, 0.7) if dim == 2 else ut3((2.0, -0.3, 0.4), (0.3, 0.1, 0.7))
    store = TransformStore(dim)
    store.add_relation("O", "B1", d_ob1)
    store.add_relation("B1", "B2", d_b1b2)
    expected = d_ob1.compound(d_b1b2, method="first_order")
    assert_ut_close(store.relation("O", "B2"), expected, atol=1e-12)
    # and reversed: D_B2O = D_OB2^-1 (exact inversion)
    assert_ut_close(store.relation("B2", "O"), expected.inverse(), atol=1e-12)


# ---------------------------------------------------------------------------- Example 2
def _example2_inputs(consistent: bool):
    d_o1b = ut2(3.0, 1.0, 0.3)
    d_o1o2 = UncertainTransform(SE2(1.0, 0.2, 0.25), np.diag([0.004, 0.006, 0.002]))
    via_o1 = d_o1o2.inverse().compound(d_o1b, method="first_order")
    m = via_o1.mean
    if consistent:
        d_o2b = UncertainTransform(m, np.diag([0.02, 0.01, 0.004]))
    else:
        d_o2b = UncertainTransform(
            SE2(m.x + 0.05, m.y - 0.04, m.theta + 0.02), np.diag([0.02, 0.01, 0.004])
        )
    return d_o1b, d_o1o2, d_o2b, via_o1


def test_example2_refined_beacon_after_motion_matches_seed_formula():
    d_o1b, d_o1o2, d_o2b, via_o1 = _example2_inputs(consistent=True)
    expected = d_o2b.merge(via_o1)  # D*_O2B = D_O2B n (D_O1O2^-1 o D_O1B)
    store = TransformStore(2)
    store.add_relation("O1", "B", d_o1b)
    store.add_relation("O1", "O2", d_o1o2)
    store.add_relation("O2", "B", d_o2b)
    assert_ut_close(store.relation("O2", "B"), expected, atol=1e-12)
    # the refined estimate is more certain than either input
    refined = store.relation("O2", "B").cov
    assert np.all(np.linalg.eigvalsh(d_o2b.cov - refined) > 0)
    assert np.all(np.linalg.eigvalsh(via_o1.cov - refined) > 0)


def test_example2_with_a_moving_robot_frame_gives_the_same_answer():
    d_o1b, d_o1o2, d_o2b, via_o1 = _example2_inputs(consistent=True)
    store = TransformStore(2)
    store.add_relation("robot", "B", d_o1b)
    store.advance("robot", d_o1o2, keep_as="O1")  # the robot moves O1 -> O2
    store.add_relation("robot", "B", d_o2b)
    assert_ut_close(store.relation("robot", "B"), d_o2b.merge(via_o1), atol=1e-12)
    # marginalizing the old pose keeps the answer
    store.marginalize("O1")
    assert_ut_close(store.relation("robot", "B"), d_o2b.merge(via_o1), atol=1e-12)


def test_example2_inconsistent_measurements_match_the_seed_formula_to_second_order():
    # With a loop residual e (here |e| ~ 0.07) the batch optimum linearizes at the optimum,
    # the paper's formula at the measurements: they differ by second-order terms,
    # O(|e|^2 sigma) ~ 5e-4 at most here (measured: 2e-5 on the mean, 1e-5 on the cov).
    d_o1b, d_o1o2, d_o2b, via_o1 = _example2_inputs(consistent=False)
    expected = d_o2b.merge(via_o1)
    store = TransformStore(2)
    store.add_relation("O1", "B", d_o1b)
    store.add_relation("O1", "O2", d_o1o2)
    store.add_relation("O2", "B", d_o2b)
    got = store.relation("O2", "B")
    np.testing.assert_allclose(got.mean.matrix(), expected.mean.matrix(), atol=5e-4)
    np.testing.assert_allclose(got.cov, expected.cov, atol=5e-4)


# ---------------------------------------------------------------------------- two walls
def _walls_store():
    """The paper's figure 2/3: the robot R is located in the absolute frame W with 1 unit of
    uncertainty (standard deviation 1 on x and y); from R it sees both wall ends A and B,
    2 units apart, with independent position errors of 0.25 / sqrt(2) per axis, so that the
    A-B distance has the paper's 0.25 uncertainty."""
    sigma_obs = 0.25 / math.sqrt(2.0)
    store = TransformStore(2)
    store.add_relation("W", "R", ut2(5.0, 3.0, 0.3, np.diag([1.0, 1.0, 0.05])))
    c_end = np.diag([sigma_obs**2, sigma_obs**2, 1e-4])
    store.add_relation("R", "A", ut2(2.0, -1.0, 0.5, c_end))
    # B is 2 units from A along A's x axis
    ab = SE2(2.0, -1.0, 0.5) @ SE2(2.0, 0.0, 0.0)
    store.add_relation("R", "B", UncertainTransform(ab, c_end))
    return store


def test_two_walls_relative_uncertainty_is_a_quarter_unit():
    store = _walls_store()
    rel = store.relation("A", "B")
    t = rel.mean.translation
    assert np.linalg.norm(t) == pytest.approx(2.0, abs=1e-12)
    u = t / np.linalg.norm(t)
    # along A-B (to first order the distance's variance) the std is the paper's 0.25
    assert math.sqrt(u @ rel.cov[:2, :2] @ u) == pytest.approx(0.25, rel=1e-9)
    # while each end has more than one unit of absolute uncertainty
    for end in ("A", "B"):
        c = store.relation("W", end).cov[:2, :2]
        assert np.linalg.eigvalsh(c)[0] > 1.0


def test_two_walls_gap_is_passable_from_the_relative_relation():
    store = _walls_store()
    p_rel = store.passable_probability("A", "B", breadth=1.0)
    # 2 units +- 0.25: (1 - 2) / 0.25 = -4 sigma
    assert p_rel > 0.9999
    # from the two absolute estimates taken as independent (the paper's figure 3: two
    # uncertainty disks of radius 1 whose centres are 2 apart), a robot requiring 95 %
    # confidence would not go: about 0.91 (seeded, 100,000 samples)
    wa, wb = store.relation("W", "A"), store.relation("W", "B")
    rng = np.random.default_rng(0)
    pa = wa.sample(100_000, rng).translation
    pb = wb.sample(100_000, rng).translation
    p_abs = float(np.mean(np.linalg.norm(pa - pb, axis=1) > 1.0))
    assert p_abs < 0.95
    # a breadth beyond the gap is not passable
    assert store.passable_probability("A", "B", breadth=3.0) < 1e-3


# ---------------------------------------------------------------------------- partial
def test_position_only_beacon_is_a_point_frame_with_partial_relations():
    store = TransformStore(2)
    d12 = UncertainTransform(SE2(1.0, 0.5, 0.3), np.diag([0.004, 0.006, 0.002]))
    store.add_relation("O1", "O2", d12)
    z1 = np.array([3.0, 1.0])
    store.add_relation("O1", "B", pos_only2(*z1, var=0.01))
    assert store.is_point("B")
    assert not store.is_point("O2")
    # consistent second observation from O2
    t12, R12 = d12.mean.translation, d12.mean.rotation
    z2 = R12.T @ (z1 - t12)
    store.add_relation("O2", "B", pos_only2(*z2, var=0.02))
    rel = store.relation("O2", "B")
    assert rel.is_partial
    assert rel.unknown_basis.shape[1] == 1
    assert np.allclose(rel.information[2, :], 0)
    assert np.allclose(rel.information[:, 2], 0)
    np.testing.assert_allclose(rel.mean.translation, z2, atol=1e-12)
    # hand fusion: via O1, p = R12^T (z1 - t12); with D_12 = M Exp(rho, phi),
    # p' = Exp(-phi) (p - rho) ~= p - rho + (p_y, -p_x) phi, and z1's noise rotated by R12^T
    J = np.array([[-1.0, 0.0, z2[1]], [0.0, -1.0, -z2[0]]])
    c_via = J @ d12.cov @ J.T + R12.T @ (0.01 * np.eye(2)) @ R12
    info = np.linalg.inv(c_via) + np.eye(2) / 0.02
    np.testing.assert_allclose(rel.information[:2, :2], info, rtol=1e-9)


def test_position_only_frame_cannot_be_a_parent_or_get_orientation():
    store = TransformStore(2)
    store.add_relation("O", "A", ut2(1.0, 0.0, 0.0))
    store.add_relation("O", "B", pos_only2(2.0, 1.0))
    before = store_state(store)
    with pytest.raises(ValueError, match="position-only"):
        store.add_relation("B", "C", ut2(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="position-only"):
        store.add_relation("A", "B", ut2(1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="position-only"):
        store.relation("B", "A")
    with pytest.raises(ValueError, match="parent"):
        store.add_relation("X", "O", pos_only2(1.0, 1.0))
    assert states_equal(before, store_state(store))
    # a position-only relation between two oriented frames is fine
    r = store.add_relation("O", "A", pos_only2(1.0, 0.01))
    assert r.accepted
    assert r.dof == 2


def test_partial_relation_updates_only_the_measured_axes():
    store = TransformStore(2)
    store.add_relation("O", "A", ut2(0.0, 0.0, 0.0, np.diag([0.01, 0.02, 0.05])))
    info = np.zeros((3, 3))
    info[2, 2] = 1.0 / 0.05  # heading only
    store.add_relation("O", "A", UncertainTransform.from_information(SE2(0.0, 0.0, 0.0), info))
    c = store.relation("O", "A").cov
    np.testing.assert_allclose(np.diag(c), [0.01, 0.02, 0.025], rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="partial"):
        store.add_relation("O", "Z", UncertainTransform.from_information(SE2(0, 0, 0), info))


def test_position_only_beacons_in_3d():
    store = TransformStore(3)
    store.add_relation("O1", "O2", ut3((1.0, 0.2, 0.1), (0.05, -0.02, 0.3)))
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) / 0.01
    z = np.array([3.0, 1.0, 0.5])
    store.add_relation(
        "O1", "B", UncertainTransform.from_information(SE3.from_xyz_rpy(*z, 0, 0, 0), info)
    )
    rel = store.relation("O2", "B")
    assert rel.is_partial
    assert rel.unknown_basis.shape[1] == 3
    expected = SE3.from_xyz_rpy(1.0, 0.2, 0.1, 0.05, -0.02, 0.3).inverse() @ SE3.from_xyz_rpy(
        *z, 0, 0, 0
    )
    np.testing.assert_allclose(rel.mean.translation, expected.translation, atol=1e-12)
    r = store.add_relation("O2", "B", UncertainTransform.from_information(expected, info))
    assert r.accepted
    assert r.distance2 == pytest.approx(0.0, abs=1e-18)


# ---------------------------------------------------------------------------- gating
def test_gating_rejects_inconsistent_relation_with_its_distance_and_changes_nothing():
    store = TransformStore(2, gate_probability=0.99)
    store.add_relation("O", "A", ut2(1.0, 0.0, 0.0))
    store.add_relation("A", "B", ut2(1.0, 0.0, 0.0))
    before = store_state(store)
    bad = ut2(5.0, 3.0, 1.0)  # far from O->B = (2, 0, 0)
    d2, dof = store.mahalanobis("O", "B", bad)
    res = store.add_relation("O", "B", bad)
    assert not res.accepted
    assert res.reason == "gate"
    assert res.kind == "rejected"
    assert res.dof == dof == 3
    assert res.distance2 == pytest.approx(d2, rel=1e-12)
    assert res.threshold2 == pytest.approx(chi2_quantile(0.99, 3))
    assert res.distance2 > res.threshold2
    assert res.distance == pytest.approx(math.sqrt(d2))
    assert states_equal(before, store_state(store))
    # consistent one is merged; a per-call gate can be switched off
    ok = store.add_relation("O", "B", ut2(2.05, 0.02, 0.01))
    assert ok.accepted
    assert ok.kind == "update"
    assert ok.distance2 < ok.threshold2
    forced = store.add_relation("O", "B", bad, gate=False)
    assert forced.accepted


def test_gate_distance_is_the_innovation_mahalanobis_distance():
    # O->A known with C2; a second measurement Z of O->A: innovation r = Log(Z^-1 M) with
    # covariance Jr^-1 (C_map) Jr^-T + C_z in whitened form; at r small this is r^T (C1+C2)^-1 r.
    store = TransformStore(2)
    store.add_relation("O", "A", ut2(1.0, 0.0, 0.0))
    z = ut2(1.0 + 1e-4, -1e-4, 2e-5)
    d2, _dof = store.mahalanobis("O", "A", z)
    r = (z.mean.inverse() @ SE2(1.0, 0.0, 0.0)).log()
    assert d2 == pytest.approx(r @ np.linalg.solve(2 * C2, r), rel=1e-3)


# ---------------------------------------------------------------------------- moving robot
def test_advance_compounds_motion_and_keeps_state_bounded():
    store = TransformStore(2, auto_solve=False)
    store.add_relation("odom", "base", ut2(0.0, 0.0, 0.0, np.diag([1e-4, 1e-4, 1e-4])))
    store.add_relation("base", "b1", pos_only2(3.0, 1.0, 0.01))
    store.add_relation("base", "b2", ut2(-1.0, 2.0, 0.5))
    motion = UncertainTransform(SE2(0.1, 0.0, 0.02), np.diag([1e-4, 4e-5, 1e-5]))
    expected = store.relation("odom", "base")
    expected_b2 = store.relation("base", "b2")
    size0 = store._node_comp[store._names["base"]].P.shape
    for _ in range(500):
        before_b1 = store.relation("base", "b1")
        store.advance("base", motion)
        expected = expected.compound(motion, method="first_order")
        expected_b2 = motion.inverse().compound(expected_b2, method="first_order")
    assert store.frames() == ["odom", "base", "b1", "b2"]
    assert store._node_comp[store._names["base"]].P.shape == size0
    assert_ut_close(store.relation("odom", "base"), expected, atol=1e-9)
    assert_ut_close(store.relation("base", "b2"), expected_b2, atol=1e-9)
    # point beacon: D_new,b = M^-1 o D_old,b, translation part
    got = store.relation("base", "b1")
    assert got.is_partial
    t_exp = motion.mean.inverse().rotation @ (before_b1.mean.translation - motion.mean.translation)
    np.testing.assert_allclose(got.mean.translation, t_exp, atol=1e-9)


def test_advance_of_the_anchor_frame_moves_the_gauge():
    store = TransformStore(3, auto_solve=False)
    store.add_relation("base", "b1", ut3((2.0, 1.0, 0.0), (0.0, 0.1, 0.3)))
    store.add_relation("base", "b2", ut3((-1.0, 2.0, 0.5), (0.2, 0.0, -0.3)))
    motion = ut3((0.3, 0.0, 0.05), (0.01, 0.02, 0.1), np.diag([1e-3] * 3 + [1e-4] * 3))
    b1, b12 = store.relation("base", "b1"), store.relation("b1", "b2")
    store.advance("base", motion)
    assert_ut_close(
        store.relation("base", "b1"),
        motion.inverse().compound(b1, method="first_order"),
        atol=1e-12,
    )
    assert_ut_close(store.relation("b1", "b2"), b12, atol=1e-12)  # unaffected by the motion


def test_marginalize_keeps_relations_between_remaining_frames():
    store = TransformStore(2)
    store.add_relation("A", "B", ut2(1.0, 0.2, 0.1))
    store.add_relation("B", "C", ut2(1.0, -0.3, 0.4))
    store.add_relation("A", "C", ut2(1.9, 0.1, 0.52))
    store.add_relation("C", "D", ut2(0.5, 0.5, 0.0))
    ac, cd = store.relation("A", "C"), store.relation("C", "D")
    store.marginalize("B")
    assert_ut_close(store.relation("A", "C"), ac, atol=1e-12)
    store.remove_frame("A")  # the anchor
    assert_ut_close(store.relation("C", "D"), cd, atol=1e-12)
    assert store.frames() == ["C", "D"]
    with pytest.raises(ValueError, match="unknown frame"):
        store.relation("B", "D")


def test_filter_mode_then_solve_equals_batch_mode():
    rng = np.random.default_rng(5)
    edges = [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3), (3, 0)]
    rels = [ut2(*rng.normal(0, 1, 3)) for _ in edges]
    batch, filt = TransformStore(2), TransformStore(2, auto_solve=False)
    for (a, b), r in zip(edges, rels, strict=True):
        batch.add_relation(f"f{a}", f"f{b}", r, gate=False)
        filt.add_relation(f"f{a}", f"f{b}", r, gate=False)
    ekf = filt.relation("f0", "f3")
    (report,) = filt.solve()
    assert report.converged
    assert_ut_close(filt.relation("f0", "f3"), batch.relation("f0", "f3"), atol=1e-9)
    # the EKF answer differs (it linearized early) but not wildly
    assert np.abs(ekf.mean.matrix() - batch.relation("f0", "f3").mean.matrix()).max() < 0.5


def test_joining_two_components_through_one_relation():
    store = TransformStore(2)
    store.add_relation("A", "B", ut2(1.0, 0.0, 0.2))
    store.add_relation("C", "D", ut2(0.0, 1.0, -0.3))
    assert not store.connected("A", "D")
    with pytest.raises(ValueError, match="not connected"):
        store.relation("A", "D")
    store.add_relation("B", "C", ut2(2.0, 0.5, 0.1))
    exp = ut2(1.0, 0.0, 0.2).compound(ut2(2.0, 0.5, 0.1), method="first_order")
    exp = exp.compound(ut2(0.0, 1.0, -0.3), method="first_order")
    assert_ut_close(store.relation("A", "D"), exp, atol=1e-12)


# ---------------------------------------------------------------------------- bad input
def _populated():
    store = TransformStore(2)
    store.add_relation("O", "A", ut2(1.0, 0.0, 0.0))
    store.add_relation("A", "B", ut2(1.0, 0.5, 0.2))
    store.add_relation("O", "B", ut2(2.0, 0.4, 0.2))
    return store


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda s: s.add_relation("O", "O", ut2(1, 0, 0)), "itself"),
        (lambda s: s.add_relation("O", "A", ut3((1, 0, 0), (0, 0, 0))), "SE\\(3\\).*SE\\(2\\)"),
        (lambda s: s.add_relation("O", "A", "not a relation"), "UncertainTransform"),
        (lambda s: s.add_relation("", "A", ut2(1, 0, 0)), "non-empty"),
        (lambda s: s.add_relation("O", "A", ut2(1, 0, 0), stamp=float("nan")), "stamp"),
        (lambda s: s.add_relation("O", "A", ut2(1, 0, 0), gate=2.0), "gate"),
        (lambda s: s.add_relation("O", "A", ut2(1, 0, 0, np.diag([0.01, 0.0, 0.01]))), "singular"),
        (lambda s: s.relation("O", "nowhere"), "unknown frame"),
        (lambda s: s.advance("nowhere", ut2(1, 0, 0)), "unknown frame"),
        (lambda s: s.advance("A", ut3((1, 0, 0), (0, 0, 0))), "SE\\(3\\)"),
        (lambda s: s.advance("A", ut2(1, 0, 0), keep_as="B"), "already exists"),
        (lambda s: s.marginalize("nowhere"), "unknown frame"),
        (lambda s: s.passable_probability("A", "B", float("inf")), "breadth"),
        (lambda s: s.mahalanobis("O", "nowhere", ut2(1, 0, 0)), "unknown frame"),
    ],
)
def test_bad_input_raises_value_error_and_leaves_store_unchanged(call, match):
    store = _populated()
    before = store_state(store)
    with pytest.raises(ValueError, match=match):
        call(store)
    assert states_equal(before, store_state(store))


def test_non_finite_relations_are_rejected_before_reaching_the_store():
    with pytest.raises(ValueError, match="non-finite"):
        UncertainTransform(SE2(1.0, 0.0, 0.0), np.diag([np.nan, 0.1, 0.1]))
    with pytest.raises(ValueError):
        SE2(float("inf"), 0.0, 0.0)


def test_store_dimension_is_fixed_by_the_first_relation():
    store = TransformStore()
    assert store.dim is None
    store.add_relation("a", "b", ut3((1, 0, 0), (0, 0, 0)))
    assert store.dim == 3
    with pytest.raises(ValueError, match="mismatched"):
        store.add_relation("b", "c", ut2(1, 0, 0))
    store.reset()
    assert store.frames() == []
    assert store.dim is None
    store.add_relation("a", "b", ut2(1, 0, 0))
    assert store.dim == 2


def test_new_parent_frame_is_the_reversed_relation():
    store = TransformStore(2)
    store.add_relation("A", "B", ut2(1.0, 0.5, 0.3))
    store.add_relation("C", "A", ut2(-0.5, 2.0, -0.7))  # C is new and the parent
    exp = ut2(-0.5, 2.0, -0.7).compound(ut2(1.0, 0.5, 0.3), method="first_order")
    assert_ut_close(store.relation("C", "B"), exp, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_batch_solve_after_marginalization_uses_the_marginal_prior(dim):
    # odometry + beacons (position-only and full), advance (marginalizes), re-observe: the
    # batch solve (prior from the marginalization + new factors) and the iterated EKF
    # minimize the same cost; their answers agree up to the second-order covariance terms
    rng = np.random.default_rng(2)
    D = 3 if dim == 2 else 6

    def full(xyz, ang, s=0.05):
        C = np.diag([s**2] * dim + [(s / 3) ** 2] * (D - dim))
        return ut2(*xyz[:2], ang[0], C) if dim == 2 else ut3(xyz, ang, C)

    def point(xyz, var=0.01):
        info = np.zeros((D, D))
        info[:dim, :dim] = np.eye(dim) / var
        mean = SE2(xyz[0], xyz[1], 0.0) if dim == 2 else SE3.from_xyz_rpy(*xyz, 0, 0, 0)
        return UncertainTransform.from_information(mean, info)

    stores = [TransformStore(dim), TransformStore(dim, auto_solve=False, history=True)]
    motion = full((0.5, 0.1, 0.05), (0.1, 0.02, -0.03), s=0.02)
    for s in stores:
        s.add_relation("odom", "base", full((0, 0, 0), (0, 0, 0), s=0.01))
        s.add_relation("base", "p", point((3.0, 1.0, 0.5)))
        s.add_relation("base", "f", full((-1.0, 2.0, 0.3), (0.4, 0.1, 0.2)))
        s.advance("base", motion)
    offset = rng.normal(0, 0.03, dim)
    for s in stores:
        seen = s.relation("base", "p").mean.translation + offset
        s.add_relation("base", "p", point(tuple(seen)))
        s.add_relation("base", "f", full((-1.45, 1.85, 0.25), (0.35, 0.1, 0.25)))
    (batch, filt) = stores
    pairs = (("base", "p"), ("odom", "f"), ("f", "p"), ("base", "f"))

    def parts(r):
        return r.mean.matrix(), (r.information if r.is_partial else r.cov)

    # EKF vs batch: the EKF keeps the covariance in the tangent at the pre-update mean, the
    # batch re-expresses it at the optimum (Jr^-1 of the prior residual, |delta| ~ 0.03):
    # they differ by O(|delta|) relatively
    for a, b in pairs:
        (mb, cb), (mf, cf) = parts(batch.relation(a, b)), parts(filt.relation(a, b))
        np.testing.assert_allclose(mb, mf, atol=1e-3)
        assert np.abs(cb - cf).max() <= 5e-2 * np.abs(cf).max()
    # solving the filter-mode store runs the same batch problem (same prior snapshot)
    filt.solve()
    for a, b in pairs:
        (mb, cb), (mf, cf) = parts(batch.relation(a, b)), parts(filt.relation(a, b))
        np.testing.assert_allclose(mb, mf, atol=1e-10)
        assert np.abs(cb - cf).max() <= 1e-8 * np.abs(cf).max()
    assert batch._node_comp[batch._names["base"]].prior_mode == "snapshot"


@pytest.mark.parametrize("dim", [2, 3])
def test_marginal_prior_matches_keeping_the_old_pose(dim):
    # smoothing (old pose kept, every factor relinearized) vs marginalization (old pose
    # folded into a prior linearized once): equal for linear problems, here within the
    # linearization change of the marginalized pose (measured: 2e-4 on the means, 0.6 % on
    # the covariances)
    D = 3 if dim == 2 else 6
    C = np.diag([0.05**2] * dim + [0.02**2] * (D - dim))

    def rel(xyz, ang):
        return ut2(*xyz[:2], ang[0], C) if dim == 2 else ut3(xyz, ang, C)

    results = []
    for keep in ("old", None):
        s = TransformStore(dim)
        s.add_relation("base", "f", rel((2.0, 1.0, 0.2), (0.3, 0.1, -0.2)))
        s.add_relation("base", "g", rel((-1.0, 2.0, 0.3), (0.4, 0.1, 0.2)))
        s.add_relation("f", "g", rel((-2.9, 1.2, 0.1), (0.1, 0.0, 0.4)))
        s.advance("base", rel((0.5, 0.1, 0.05), (0.1, 0.02, -0.03)), keep_as=keep)
        s.add_relation("base", "f", rel((1.55, 0.95, 0.1), (0.2, 0.1, -0.2)))
        s.add_relation("base", "g", rel((-1.5, 1.9, 0.3), (0.3, 0.1, 0.2)))
        results.append([s.relation("base", "f"), s.relation("f", "g")])
    for kept, marg in zip(*results, strict=True):
        np.testing.assert_allclose(kept.mean.matrix(), marg.mean.matrix(), atol=1e-3)
        assert np.abs(kept.cov - marg.cov).max() <= 1e-2 * np.abs(kept.cov).max()


def test_joining_a_component_that_holds_a_point_frame():
    store = TransformStore(2)
    store.add_relation("A", "B", ut2(1.0, 0.0, 0.2))
    store.add_relation("C", "P", pos_only2(2.0, 1.0, 0.01))
    store.add_relation("B", "C", ut2(2.0, 0.5, 0.1))
    via = ut2(1.0, 0.0, 0.2).compound(ut2(2.0, 0.5, 0.1), method="first_order")
    rel = store.relation("A", "P")
    # position of P seen from A: t = t_AC + R_AC z, covariance J C_AC J^T + R_AC C_z R_AC^T
    R, t = via.mean.rotation, via.mean.translation
    z = np.array([2.0, 1.0])
    np.testing.assert_allclose(rel.mean.translation, t + R @ z, atol=1e-12)
    J = np.hstack([R, R @ np.array([[-z[1]], [z[0]]])])  # d/d(rho, theta) of t + R Exp(theta) z
    cov = J @ via.cov @ J.T + R @ (0.01 * np.eye(2)) @ R.T
    np.testing.assert_allclose(rel.information[:2, :2], np.linalg.inv(cov), rtol=1e-9)


def test_marginalizing_the_only_oriented_frame_keeps_the_points():
    store = TransformStore(2)
    store.add_relation("O", "p1", pos_only2(1.0, 0.0))
    store.add_relation("O", "p2", pos_only2(0.0, 2.0))
    store.marginalize("O")
    assert store.frames() == ["p1", "p2"] and store.connected("p1", "p2")
    with pytest.raises(ValueError, match="position-only"):
        store.relation("p1", "p2")


def test_filter_mode_without_history_skips_the_prior_snapshot():
    store = TransformStore(2, auto_solve=False)
    assert not store.history
    store.add_relation("odom", "base", ut2(0.0, 0.0, 0.0))
    store.add_relation("base", "b", ut2(2.0, 1.0, 0.3))
    store.advance("base", ut2(0.2, 0.0, 0.0, C2 * 0.1))
    r = store.add_relation("base", "b", store.relation("base", "b"))
    assert r.accepted
    comp = store._node_comp[store._names["base"]]
    assert comp.prior_mode == "map" and comp.prior_P is None and not comp.factors
    assert store.solve() == []  # nothing recorded to re-solve; the map is the EKF's
    with pytest.raises(ValueError, match="history"):
        TransformStore(2, auto_solve=True, history=False)


def test_repr_shows_dimension_frames_components_and_mode():
    store = TransformStore(2)
    C = np.diag([0.01, 0.01, 0.002])
    store.add_relation("O", "B1", UncertainTransform(SE2(1.0, 0.5, 0.4), C))
    store.add_relation("X", "Y", UncertainTransform(SE2(1.0, 0.0, 0.0), C))
    assert repr(store) == "TransformStore(SE(2), 4 frames [O, B1, X, Y], 2 components, batch)"
    filt = TransformStore(3, auto_solve=False, window=10)
    assert repr(filt) == "TransformStore(SE(3), 0 frames [], 0 components, filter, window 10)"


# ---------------------------------------------------------------------------- gating policy
@pytest.mark.parametrize("auto_solve", [True, False])
def test_gate_policy_odometry_edges_and_first_links_are_never_gated(auto_solve):
    store = TransformStore(2, gate_probability=0.99, auto_solve=auto_solve)
    store.add_relation("x0", "x1", ut2(1.0, 0.0, 0.0))
    store.add_relation("x1", "x2", ut2(1.0, 0.0, 0.0))
    bad = ut2(5.0, 3.0, 1.0)  # far from x0 -> x2 = (2, 0, 0)
    assert store.mahalanobis("x0", "x2", bad)[0] > chi2_quantile(0.99, 3)
    # a loop closure that inconsistent is gated ...
    gated = store.add_relation("x0", "x2", bad)
    assert not gated.accepted and gated.reason == "gate"
    # ... an odometry edge is not: it is kept (and moves the map)
    odo = store.add_relation("x0", "x2", bad, source="odometry")
    assert odo.accepted and odo.kind == "update"
    assert math.isnan(odo.threshold2)
    # unless a gate is asked for explicitly in that call
    again = store.add_relation("x0", "x2", bad, source="odometry", gate=0.99)
    assert not again.accepted
    # a relation that introduces a frame (its only link) or joins components: never gated
    first = store.add_relation("x2", "x3", bad)
    assert first.accepted and first.kind == "new_frame"
    store.add_relation("y0", "y1", ut2(1.0, 0.0, 0.0))
    joined = store.add_relation("x3", "y0", bad)
    assert joined.accepted and joined.kind == "joined"
