"""The store's and the conversions' SE(2) fast paths equal the general code they shortcut.

The filter path (``auto_solve=False``) has float-arithmetic versions of the iterated EKF
update (un-whitened: ``S = H P H^T + R``), of the relation parser, of ``relation()`` and of
the 2D message conversions; each must give what the general (numpy, whitened) code gives, to
round-off, and fall back to it wherever the general code would decide something else.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.mapping.store_conversions import parse_se2
from orasis_uncertainty.ros import conversions as cv
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

Odometry = pytest.importorskip("nav_msgs.msg").Odometry


def _spd(rng, n, scale=1.0):
    A = rng.normal(0.0, scale, (n, n))
    return A @ A.T + 0.05 * scale**2 * np.eye(n)


def _pos_only(x, y, th, info_t):
    info = np.zeros((3, 3))
    info[:2, :2] = info_t
    return UncertainTransform.from_information(SE2(x, y, th), info)


def _random_store(rng, n_full=4, n_points=4):
    """A filter-mode SE(2) store: odom -> base, full beacons f*, position-only beacons p*,
    with loop-closing updates so the joint covariance is dense."""
    store = TransformStore(2, auto_solve=False, gate_probability=0.999999)
    store.add_relation("odom", "base", UncertainTransform(SE2(0.3, -0.2, 0.4), 0.01 * _spd(rng, 3)))
    for i in range(n_full):
        m = SE2(*rng.uniform(-4, 4, 2), rng.uniform(-3, 3))
        store.add_relation("base", f"f{i}", UncertainTransform(m, 0.05 * _spd(rng, 3)))
    for i in range(n_points):
        store.add_relation(
            "base", f"p{i}", _pos_only(*rng.uniform(-4, 4, 2), 0.0, 30 * _spd(rng, 2))
        )
    for i in range(n_full):  # re-observations: correlations everywhere
        rel = store.relation("base", f"f{i}")
        store.add_relation("base", f"f{i}", UncertainTransform(rel.mean, 0.05 * _spd(rng, 3)))
    return store


def _cases(rng, store):
    """(parent, child, relation) of each kind: full pose, position-only of a point, of a
    full frame, and between two beacons; perturbed so the iterated EKF iterates."""
    out = []
    for parent, child in (("base", "f1"), ("f0", "f2"), ("odom", "f3")):
        m = store.relation(parent, child).mean
        noisy = m @ SE2(*rng.normal(0, 0.2, 2), rng.normal(0, 0.1))
        out.append((parent, child, UncertainTransform(noisy, 0.04 * _spd(rng, 3))))
    for parent, child in (("base", "p1"), ("f0", "p2"), ("base", "f2")):
        m = store.relation(parent, child).mean
        out.append((parent, child, _pos_only(m.x + 0.3, m.y - 0.2, 0.0, 20 * _spd(rng, 2))))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_se2_filter_update_fast_path_equals_the_whitened_update(seed):
    rng = np.random.default_rng(seed)
    store = _random_store(rng)
    for parent, child, rel in _cases(rng, store):
        for threshold in (None, 1e9, 1e-3):  # no gate, passes, rejected
            fast, slow = copy.deepcopy(store), copy.deepcopy(store)
            results = []
            for st, use_fast in ((fast, True), (slow, False)):
                _dim, Z, kind, info, cov = st._parse_relation_cov(rel, "relation", fast=use_fast)
                f = pg.Factor(fid=-1, parent=-1, child=-1, kind=kind, Z=Z, info=info)
                if use_fast:
                    assert cov is not None  # the fast update is the one under test
                    f.cov = cov
                comp = st._node_comp[st._names[parent]]
                sa, sb = comp.slot[st._names[parent]], comp.slot[st._names[child]]
                results.append((comp.filter_update(f, sa, sb, threshold), comp))
            (r_fast, c_fast), (r_slow, c_slow) = results
            assert r_fast[1:] == r_slow[1:]
            assert r_fast[0] == pytest.approx(r_slow[0], rel=1e-9, abs=1e-12)
            n, m = c_slow.size, c_slow.size * 3
            np.testing.assert_allclose(c_fast.T[:n], c_slow.T[:n], rtol=0, atol=1e-12)
            np.testing.assert_allclose(c_fast.P[:m, :m], c_slow.P[:m, :m], rtol=0, atol=1e-13)
            if threshold == 1e-3:  # rejected: nothing changed
                c0 = store._node_comp[store._names[parent]]
                assert np.array_equal(c_fast.P[:m, :m], c0.P[:m, :m])
                assert np.array_equal(c_fast.T[:n], c0.T[:n])


def test_se2_parser_fast_path_equals_the_general_parser():
    rng = np.random.default_rng(5)
    store = TransformStore(2, auto_solve=False)
    rels = [UncertainTransform(SE2(*rng.normal(0, 2, 3)), s * _spd(rng, 3)) for s in (1e-4, 1, 1e3)]
    rels += [_pos_only(*rng.normal(0, 2, 3), s * _spd(rng, 2)) for s in (1e-3, 1, 1e4)]
    for rel in rels:
        fast = parse_se2(rel)
        assert fast is not None
        dim, Z, kind, info, cov = fast
        g_dim, g_Z, g_kind, g_info, _ = store._parse_relation_cov(rel, "relation", fast=False)
        assert (dim, kind) == (g_dim, g_kind)
        np.testing.assert_allclose(Z, g_Z, rtol=0, atol=1e-15)
        np.testing.assert_allclose(info, g_info, rtol=1e-12, atol=0)
        np.testing.assert_allclose(cov @ info, np.eye(len(cov)), atol=1e-9)  # cov = info^-1


@pytest.mark.parametrize(
    "rel",
    [
        # ill-conditioned (eigenvalue ratio 1e-9 < the fast path's 1e-6): general path decides
        UncertainTransform(SE2(1, 2, 0.3), np.diag([1.0, 1.0, 1e-9])),
        # (almost) no rotation information in a full covariance
        UncertainTransform(SE2(1, 2, 0.3), np.diag([1.0, 1.0, 1e13])),
        # position-only with a near-singular block
        _pos_only(1, 2, 0.0, np.array([[1.0, 1.0], [1.0, 1.0 + 1e-13]])),
        # partial but not position-only (the unknown direction mixes x and heading)
        UncertainTransform.from_information(
            SE2(1, 2, 0.3), np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [0.5, 0.0, 0.25]])
        ),
    ],
)
def test_se2_parser_fast_path_leaves_boundary_cases_to_the_general_parser(rel):
    assert parse_se2(rel) is None


@pytest.mark.parametrize("child", ["f2", "p3", "base", "odom"])
def test_se2_relation_fast_path_equals_the_general_relative(child):
    rng = np.random.default_rng(7)
    store = _random_store(rng)
    for parent in ("base", "f1", "odom"):
        if parent == child:
            continue
        ut = store.relation(parent, child)
        comp = store._node_comp[store._names[parent]]
        sa, sb = comp.slot[store._names[parent]], comp.slot[store._names[child]]
        Tab, C = comp.relative(sa, sb)
        if not comp.point[sb]:
            np.testing.assert_allclose(ut.mean.matrix(), Tab, rtol=0, atol=1e-13)
            np.testing.assert_allclose(ut.cov, C, rtol=0, atol=1e-14)
            continue
        np.testing.assert_allclose(ut.mean.matrix()[:2, 2], Tab[:2, 2], rtol=0, atol=1e-13)
        assert ut.mean.theta == 0.0 and ut.is_partial
        R = Tab[:2, :2]
        Lt = np.linalg.inv(R @ C[:2, :2] @ R.T)
        np.testing.assert_allclose(ut.information[:2, :2], Lt, rtol=1e-10, atol=0)
        assert not ut.information[2].any() and not ut.information[:, 2].any()


def _general_36(ut):
    """transform_to_covariance's general (numpy) code."""
    out = np.zeros(36)
    cov = cv._partial_parent_cov(ut.parent_information()) if ut.is_partial else ut.parent_cov()
    out[cv.FLAT_2D] = cov.ravel()
    return out


def _msg(rng, yaw, cov36):
    m = Odometry()
    m.header.frame_id = "base_link"
    m.child_frame_id = "B"
    m.header.stamp.sec = 3
    cv.fill_pose(SE2(*rng.normal(0, 3, 2), yaw), m.pose.pose)
    m.pose.covariance = cov36
    return m


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.9, math.pi, -math.pi])
def test_2d_message_fast_path_equals_from_parent_cov_and_information(yaw):
    rng = np.random.default_rng(11)
    for _ in range(5):
        C = _spd(rng, 6, 0.2)
        m = _msg(rng, yaw, C.ravel())
        ut, kind = cv.pose_with_covariance_to_transform(m.pose, 2)
        mean = cv.parse_pose(m.pose.pose, 2)
        ref = UncertainTransform.from_parent_cov(mean, C[np.ix_(cv.IDX_2D, cv.IDX_2D)])
        assert kind == "full" and ut.mean.theta == mean.theta
        np.testing.assert_allclose(ut.cov, ref.cov, rtol=0, atol=1e-15)
        np.testing.assert_allclose(cv.transform_to_covariance(ut), _general_36(ref), atol=1e-15)
        C[5, :] = C[:, 5] = 0.0
        C[5, 5] = cv.NOT_MEASURED_VARIANCE
        m = _msg(rng, yaw, C.ravel())
        ut, kind = cv.pose_with_covariance_to_transform(m.pose, 2)
        info_p = np.zeros((3, 3))
        info_p[:2, :2] = np.linalg.inv(C[:2, :2])
        ref = UncertainTransform.from_parent_information(cv.parse_pose(m.pose.pose, 2), info_p)
        assert kind == "partial" and ut.is_partial
        np.testing.assert_allclose(ut.information, ref.information, rtol=1e-12, atol=1e-12)
        out = cv.transform_to_covariance(ut)
        np.testing.assert_allclose(out, _general_36(ref), rtol=1e-12, atol=1e-15)
        assert out[35] == cv.NOT_MEASURED_VARIANCE


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.3, 3.0])
def test_se2_retract_and_in_place_retract_equal_composition_with_exp(scale):
    g = pg.Group(2)
    rng = np.random.default_rng(3)
    T = g.exp(rng.normal(0.0, 2.0, (30, 3)))
    delta = rng.normal(0.0, max(scale, 1e-300), (30, 3))
    delta[::4, 2] = 0.0  # frozen rotations (points) have exactly zero angle
    if scale == 0.0:
        delta[:, :2] = rng.normal(0.0, 1.0, (30, 2))
    expected = T @ g.exp(delta)
    np.testing.assert_allclose(g.retract(T, delta), expected, rtol=0, atol=1e-14)
    T2 = T.copy()
    g.retract_inplace(T2, delta)
    np.testing.assert_allclose(T2, expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.1, 0.3, 1.0])
def test_se3_single_right_jacobians_equal_the_se3_module(scale):
    from orasis_uncertainty.geometry import se3

    rng = np.random.default_rng(4)
    for _ in range(20):
        xi = rng.normal(0.0, scale, 6) if scale else np.r_[rng.normal(0.0, 1.0, 3), 0, 0, 0]
        np.testing.assert_allclose(
            se3.right_jacobian_float(xi), se3.right_jacobian(xi), rtol=0, atol=1e-14
        )
        np.testing.assert_allclose(
            se3.right_jacobian_float(xi, inverse=True),
            se3.inverse_right_jacobian(xi),
            rtol=0,
            atol=1e-14,
        )


def _general_36_3d(ut):
    cov = cv._partial_parent_cov(ut.parent_information()) if ut.is_partial else ut.parent_cov()
    return cov.reshape(36)


def test_3d_message_fast_path_equals_from_parent_cov_and_information():
    from orasis_uncertainty.geometry.se3 import SE3

    rng = np.random.default_rng(12)
    for _ in range(10):
        C = _spd(rng, 6, 0.2)
        m = Odometry()
        m.header.frame_id = "base_link"
        m.child_frame_id = "B"
        m.header.stamp.sec = 3
        cv.fill_pose(SE3.exp(rng.normal(0, 1.0, 6)), m.pose.pose)
        m.pose.covariance = C.ravel()
        ut, kind = cv.pose_with_covariance_to_transform(m.pose, 3)
        mean = cv.parse_pose(m.pose.pose, 3)
        ref = UncertainTransform.from_parent_cov(mean, C)
        assert kind == "full"
        np.testing.assert_allclose(ut.mean.matrix(), mean.matrix(), rtol=0, atol=1e-15)
        np.testing.assert_allclose(ut.cov, ref.cov, rtol=0, atol=1e-15)
        C[3:, :] = C[:, 3:] = 0.0
        C[3, 3] = C[4, 4] = C[5, 5] = cv.NOT_MEASURED_VARIANCE
        m.pose.covariance = C.ravel()
        ut, kind = cv.pose_with_covariance_to_transform(m.pose, 3)
        info_p = np.zeros((6, 6))
        info_p[:3, :3] = np.linalg.inv(C[:3, :3])
        ref = UncertainTransform.from_parent_information(mean, info_p)
        assert kind == "partial" and ut.is_partial
        np.testing.assert_allclose(ut.information, ref.information, rtol=1e-12, atol=1e-12)
        out = cv.transform_to_covariance(ut)
        np.testing.assert_allclose(out, _general_36_3d(ref), rtol=1e-12, atol=1e-15)
        assert (out.reshape(6, 6).diagonal()[3:] == cv.NOT_MEASURED_VARIANCE).all()


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.3, 3.0])
def test_se3_single_between_terms_equal_the_stacked_factor_kernel(scale):
    # the gate's scalar kernel against factors.between_terms (stacked se3 arithmetic), for
    # residuals from zero to near pi
    from orasis_uncertainty.geometry import se3
    from orasis_uncertainty.mapping.factors import between_terms

    rng = np.random.default_rng(11)
    for _ in range(20):
        Ta, Tb = (se3.to_matrix(*se3.exp(rng.normal(0.0, 2.0, 6))) for _ in range(2))
        E = se3.to_matrix(*se3.exp(rng.normal(0.0, scale, 6)))
        Z = np.linalg.inv(Ta) @ Tb @ np.linalg.inv(E)  # a residual Log(E)
        r, Ja, Jb = se3.between_terms_float(Ta, Tb, Z)
        r0, Ja0, Jb0 = between_terms(Ta[None], Tb[None], np.linalg.inv(Z)[None])
        np.testing.assert_allclose(r, r0[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ja, Ja0[0], rtol=0, atol=1e-11)
        np.testing.assert_allclose(Jb, Jb0[0], rtol=0, atol=1e-11)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.3, 3.0])
def test_se2_stacked_between_terms_equal_the_matrix_formulas(scale):
    # the batch solve's SE(2) residuals and Jacobians (element-wise on the entries) against
    # the group's stacked 3 x 3 matrix products, for residuals from zero to near pi, stacked
    # and for one factor (3 x 3 inputs)
    from orasis_uncertainty.geometry import se2
    from orasis_uncertainty.mapping.graph_factors import residuals
    from orasis_uncertainty.mapping.group import Group

    g = Group(2)
    rng = np.random.default_rng(12)
    K = 50
    Ta, Tb = (
        se2.to_matrix(np.column_stack([rng.normal(0, 3, (K, 2)), rng.uniform(-3.1, 3.1, K)]))
        for _ in range(2)
    )
    E = se2.to_matrix(rng.normal(0.0, scale, (K, 3)))
    Z = g.inv(Ta) @ Tb @ g.inv(E)  # a residual Log(E)
    Tab = g.inv(Ta) @ Tb
    r0 = g.log(g.inv(Z) @ Tab)
    Jb0 = g.jr_inv(r0)
    Ja0 = -Jb0 @ g.adjoint(g.inv(Tab))
    for kind in ("full", "partial"):
        r, Ja, Jb = residuals(g, kind, Z, Ta, Tb)
        np.testing.assert_allclose(r, r0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ja, Ja0, rtol=0, atol=1e-11)
        np.testing.assert_allclose(Jb, Jb0, rtol=0, atol=1e-11)
    r, Ja, Jb = residuals(g, "full", Z[0], Ta[0], Tb[0])
    assert r.shape == (3,) and Ja.shape == Jb.shape == (3, 3)
    np.testing.assert_allclose(r, r0[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(Ja, Ja0[0], rtol=0, atol=1e-11)


@pytest.mark.parametrize("seed", [0, 1])
def test_pending_low_rank_updates_equal_updates_applied_at_once(seed, monkeypatch):
    # the filter's updates held as a low-rank correction of P (component.LOW_RANK_COLUMNS)
    # against each applied to the matrix at once: the same answers after every update (the
    # relation query reads the pending ones), the same matrix once they are applied, and
    # the same store after a deep copy, a gated observation and a new frame in between
    from orasis_uncertainty.mapping import component

    rng = np.random.default_rng(seed)
    base = _random_store(rng, n_full=6, n_points=3)
    stores = {"pending": copy.deepcopy(base), "at once": copy.deepcopy(base)}
    steps = []
    for k in range(40):
        child = f"f{k % 6}" if k % 5 else f"p{k % 3}"
        m = base.relation("base", child).mean
        if child.startswith("p"):
            steps.append((child, _pos_only(m.x + 0.05, m.y, 0.0, 40 * _spd(rng, 2))))
        else:
            noisy = m @ SE2(*rng.normal(0, 0.05, 2), rng.normal(0, 0.02))
            steps.append((child, UncertainTransform(noisy, 0.02 * _spd(rng, 3))))
    outlier = UncertainTransform(SE2(40.0, 40.0, 0.0), 1e-4 * np.eye(3))
    answers = {}
    for name, st in stores.items():
        monkeypatch.setattr(component, "LOW_RANK_COLUMNS", 24 if name == "pending" else 0)
        got = []
        for k, (child, rel) in enumerate(steps):
            if k == 17:
                st = copy.deepcopy(st)
            if k == 23:
                assert not st.add_relation("base", "f1", outlier).accepted  # gated
            if k == 29:
                st.add_relation("base", "new", UncertainTransform(SE2(1, 2, 0.3), 0.1 * np.eye(3)))
            assert st.add_relation("base", child, rel).accepted
            ut = st.relation("base", child)
            mat = ut.information if ut.is_partial else ut.cov
            got.append(np.concatenate([[ut.mean.x, ut.mean.y, ut.mean.theta], mat.ravel()]))
        comp = st._node_comp[st._names["base"]]
        if name == "pending":
            assert comp._lr_cols > 0  # some are still pending here
        m = comp.size * 3
        got.append(comp.P[:m, :m].ravel())
        assert comp._lr_cols == 0
        answers[name] = got
    for a, b in zip(answers["pending"], answers["at once"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12)
