"""TransformStore(window=K) while the base frame does not move.

A robot standing still re-observes the same beacons from the same (open) pose at the sensor
rate. Each observation is still merged by the iterated EKF at once (unchanged), but the
window keeps only one factor per (pose, target) pair for its re-solves: repeated factors of
a pair are fused (position-only: exactly, in information form; full / partial pose: the
Gauss-Newton fusion of ``UncertainTransform.merge``). These tests compare with the same
store keeping every factor separately (the private switch ``_combine_repeated = False``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping import store_fusion
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C_ODO = np.diag([0.01**2, 0.01**2, 0.01**2])
BEACONS = np.array([[2.0, 1.0], [-1.0, 2.5], [0.5, -2.0], [3.0, -1.5]])
SIG = np.array([0.1, 0.1, 0.05])  # observation noise (x, y, yaw)


def _obs(kind: str, rel: np.ndarray) -> UncertainTransform:
    if kind == "point":
        info = np.zeros((3, 3))
        info[:2, :2] = np.diag(1.0 / SIG[:2] ** 2)
        return UncertainTransform.from_information(SE2(rel[0], rel[1], 0.3), info)
    if kind == "partial":  # x not measured
        info = np.diag([0.0, 1.0 / SIG[1] ** 2, 1.0 / SIG[2] ** 2])
        return UncertainTransform.from_information(SE2(*rel), info)
    return UncertainTransform(SE2(*rel), np.diag(SIG**2))


def _run(kind: str, combine: bool, idle: int, moves: int, seed: int = 3, check=None):
    """odom -> base; the base sees the 4 beacons ``idle`` times without moving, then moves
    ``moves`` times (one observation per beacon per pose). ``check(store)`` after every
    idle round and every advance."""
    rng = np.random.default_rng(seed)
    st = TransformStore(auto_solve=False, window=10)
    st._combine_repeated = combine
    st.add_relation("odom", "base", UncertainTransform(SE2(0.0, 0.0, 0.0), C_ODO))
    if kind == "partial":  # partial relations need the beacons connected first
        for i, b in enumerate(BEACONS):
            st.add_relation("base", f"b{i}", _obs("full", np.r_[b, 0.3 * i]), gate=False)
    pose = np.zeros(3)
    for k in range(moves + 1):
        if k:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pose = np.array([pose[0] + 0.2 * c, pose[1] + 0.2 * s, pose[2] + 0.15])
            st.advance("base", UncertainTransform(SE2(0.2, 0.0, 0.15), C_ODO))
            if check:
                check(st)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        for _ in range(idle if k == 0 else 1):
            for i, b in enumerate(BEACONS):
                d = b - pose[:2]
                rel = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], 0.3 * i - pose[2]])
                st.add_relation("base", f"b{i}", _obs(kind, rel + rng.normal(0, SIG)), gate=False)
            if check and k == 0:
                check(st)
    return st


def _window_factors(st: TransformStore) -> list[pg.Factor]:
    comp = st._node_comp[st._names["base"]]
    return [st._factors[f] for f in comp.factors]


def _estimates(st: TransformStore):
    """(mean matrix, information) of odom -> every beacon and odom -> base."""
    out = []
    for b in [f"b{i}" for i in range(len(BEACONS))] + ["base"]:
        r = st.relation("odom", b)
        out.append((np.asarray(r.mean.matrix()), np.asarray(r.information)))
    return out


def _max_rel_diff(ea, eb):
    dm = max(float(np.abs(a[0] - b[0]).max()) for a, b in zip(ea, eb, strict=True))
    di = max(
        float(np.abs(a[1] - b[1]).max() / np.abs(b[1]).max()) for a, b in zip(ea, eb, strict=True)
    )
    return dm, di


@pytest.mark.slow
def test_idle_observations_keep_window_size_bounded():
    n_pairs = len(BEACONS)
    sizes = []

    def check(st):
        fs = _window_factors(st)
        sizes.append(len(fs))
        base = st._names["base"]
        pairs: dict[tuple[int, int], int] = {}
        for f in fs:
            pairs[(f.parent, f.child)] = pairs.get((f.parent, f.child), 0) + 1
        for (p, _c), count in pairs.items():
            # closed keyframes: one factor per (keyframe, beacon); the live pose: fewer than
            # the fusion batch (it is fused when it reaches it)
            assert count <= (store_fusion._FUSE_AFTER - 1 if p == base else 1)
        assert len(st._factors) <= len(fs) + 1  # nothing else kept
        assert len(st._pair_fid) <= 64 + 2 * len(st._factors) + 1

    fused = _run("point", True, idle=1500, moves=5, check=check)
    bound = n_pairs * store_fusion._FUSE_AFTER + 1
    assert max(sizes) <= bound
    separate = _run("point", False, idle=1500, moves=5)
    assert len(_window_factors(separate)) > 1500 * n_pairs  # the defect this bounds
    assert len(_window_factors(fused)) == 6 * n_pairs + 6  # 6 poses x 4 beacons, 6 odometry
    # position-only fusion is exact: the window re-solves of the next keyframes agree
    dm, di = _max_rel_diff(_estimates(fused), _estimates(separate))
    assert dm < 1e-9 and di < 1e-9, (dm, di)


@pytest.mark.slow
def test_idle_position_only_fusion_stays_exact_after_the_window_closes():
    fused = _run("point", True, idle=300, moves=12, seed=5)
    separate = _run("point", False, idle=300, moves=12, seed=5)
    dm, di = _max_rel_diff(_estimates(fused), _estimates(separate))
    assert dm < 1e-9 and di < 1e-9, (dm, di)


@pytest.mark.parametrize("kind", ["point", "full", "partial"])
def test_idle_filter_estimates_are_unchanged_by_fusing(kind):
    """Before any re-solve, the map is the iterated EKF's alone: bitwise the same."""
    a = _run(kind, True, idle=100, moves=0)
    b = _run(kind, False, idle=100, moves=0)
    assert len(_window_factors(a)) < len(_window_factors(b))
    for (ma, ia), (mb, ib) in zip(_estimates(a), _estimates(b), strict=True):
        np.testing.assert_array_equal(ma, mb)
        np.testing.assert_array_equal(ia, ib)


def _max_sigma_diff(ea, eb) -> tuple[float, float]:
    """(largest |mean difference| / standard deviation over x, y, yaw, largest information
    difference relative to its largest entry) of two estimate lists."""
    dsig, dinf = 0.0, 0.0
    for (ma, ia), (mb, ib) in zip(ea, eb, strict=True):
        sd = np.sqrt(np.abs(np.diag(np.linalg.pinv(ib))))
        dth = math.atan2(ma[1, 0], ma[0, 0]) - math.atan2(mb[1, 0], mb[0, 0])
        diff = np.r_[np.abs(ma[:2, 2] - mb[:2, 2]), abs(dth)]
        measured = sd > 0
        dsig = max(dsig, float(np.max(diff[measured] / sd[measured])))
        dinf = max(dinf, float(np.abs(ia - ib).max() / np.abs(ib).max()))
    return dsig, dinf


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_idle_full_pose_fusion_stays_close_to_separate_factors(seed):
    """Full poses: the fusion is not exact (the separate factors' cost is quadratic in the
    tangent of each Z_i, not of the fused Z; the difference is of second order in the
    observations' spread). With 0.1 m / 0.05 rad noise and 1000 idle rounds, the estimates
    after 5 keyframes differ by < 2e-3 of their standard deviation (seeds 1-3: up to 4e-4,
    in yaw) and the informations by < 1e-4 relative."""
    a = _run("full", True, idle=1000, moves=5, seed=seed)
    b = _run("full", False, idle=1000, moves=5, seed=seed)
    assert len(_window_factors(a)) == 6 * len(BEACONS) + 6
    assert len(_window_factors(b)) > 4000
    dsig, dinf = _max_sigma_diff(_estimates(a), _estimates(b))
    print(f"full pose, seed {seed}: {dsig:.2e} sigma, information {dinf:.2e} relative")
    assert dsig < 2e-3 and dinf < 1e-4


@pytest.mark.slow
def test_idle_partial_observations_keep_their_unmeasured_axis():
    a = _run("partial", True, idle=200, moves=3)
    b = _run("partial", False, idle=200, moves=3)
    fused = [f for f in _window_factors(a) if f.kind == "partial"]
    assert len(fused) == 4 * len(BEACONS)  # one per (pose, beacon): 4 poses
    for f in fused:
        # x of the relation's own frame is measured only through the spread of the
        # observations' yaw (0.05 rad): ~sin(0.05)^2 of the y information
        assert abs(f.info[0, 0]) <= 1e-2 * np.abs(f.info).max()
    dsig, dinf = _max_sigma_diff(_estimates(a), _estimates(b))
    print(f"partial: {dsig:.2e} sigma, information {dinf:.2e} relative")
    assert dsig < 2e-3 and dinf < 1e-4


def _rand_cov(rng, D):
    A = rng.normal(size=(D, D))
    return A @ A.T * 0.01 + np.eye(D) * 1e-3


@pytest.mark.parametrize("dim", [2, 3])
def test_fuse_between_equals_uncertain_transform_merge(dim):
    rng = np.random.default_rng(7)
    g = pg.Group(dim)
    D = g.dof
    for _ in range(5):
        T1 = g.exp1(rng.normal(0, 0.5, D))
        T2 = T1 @ g.exp1(rng.normal(0, 0.2, D))
        C1, C2 = _rand_cov(rng, D), _rand_cov(rng, D)
        mean = SE2.from_matrix if dim == 2 else SE3.from_matrix
        m = UncertainTransform(mean(T1), C1).merge(UncertainTransform(mean(T2), C2))
        X, L = pg.fuse_between(
            g, np.stack([T1, T2]), np.stack([np.linalg.inv(C1), np.linalg.inv(C2)])
        )
        np.testing.assert_allclose(X, np.asarray(m.mean.matrix()), atol=1e-10)
        Lm = np.asarray(m.information)
        np.testing.assert_allclose(L, Lm, rtol=0, atol=1e-8 * np.abs(Lm).max())


def test_fuse_between_with_an_axis_nobody_measures_leaves_it_unmeasured():
    g = pg.Group(2)
    Z1 = SE2(1.0, 2.0, 0.3).matrix()
    L = np.diag([0.0, 100.0, 400.0])
    X, Lf = pg.fuse_between(g, np.stack([Z1, Z1]), np.stack([L, 3.0 * L]))
    np.testing.assert_allclose(X, Z1, atol=1e-12)
    np.testing.assert_allclose(Lf, 4.0 * L, atol=1e-9)
    assert abs(Lf[0, 0]) < 1e-20
    # different means: the same fusion as UncertainTransform.merge in information form
    Z2 = SE2(1.2, 1.9, 0.35).matrix()
    X, Lf = pg.fuse_between(g, np.stack([Z1, Z2]), np.stack([L, L]))
    m = UncertainTransform.from_information(SE2.from_matrix(Z1), L).merge(
        UncertainTransform.from_information(SE2.from_matrix(Z2), L)
    )
    np.testing.assert_allclose(X, np.asarray(m.mean.matrix()), atol=1e-10)
    np.testing.assert_allclose(Lf, np.asarray(m.information), atol=1e-8 * 400)


def test_fuse_points_is_the_information_form_sum():
    """K position-only factors (different rotations of their own frames) -> one: the same
    gradient and Hessian of the cost at any point, up to round-off."""
    rng = np.random.default_rng(11)
    g = pg.Group(3)
    K = 6
    C0 = np.array([1.0, 2.0, 3.0])
    Zs = np.stack([g.exp1(np.r_[rng.normal(0, 0.1, 3) + C0, rng.normal(0, 1, 3)])
                   for _ in range(K)])  # fmt: skip
    Ls = np.stack([np.linalg.inv(_rand_cov(rng, 3)) for _ in range(K)])
    Z, L = pg.fuse_points(g, Zs, Ls)
    for _ in range(3):
        t = rng.normal(0, 1, 3) + C0
        # cost_i = (t - t_i)^T R_i L_i R_i^T (t - t_i): gradient and Hessian in t
        Hs = sum(Zs[i, :3, :3] @ Ls[i] @ Zs[i, :3, :3].T for i in range(K))
        gs = sum(Zs[i, :3, :3] @ Ls[i] @ Zs[i, :3, :3].T @ (t - Zs[i, :3, 3]) for i in range(K))
        R = Z[:3, :3]
        Hf = R @ L @ R.T
        gf = Hf @ (t - Z[:3, 3])
        np.testing.assert_allclose(Hf, Hs, rtol=1e-12, atol=1e-12 * np.abs(Hs).max())
        np.testing.assert_allclose(gf, gs, rtol=0, atol=1e-10 * np.abs(gs).max())


@pytest.mark.slow
def test_idle_3d_position_only_observations_fuse_exactly():
    rng = np.random.default_rng(2)
    stores = []
    for combine in (True, False):
        rng = np.random.default_rng(2)
        st = TransformStore(auto_solve=False, window=10)
        st._combine_repeated = combine
        st.add_relation("odom", "base", UncertainTransform(SE3.identity(), np.eye(6) * 1e-4))
        beacons = np.array([[2.0, 1.0, 0.5], [-1.0, 2.5, -0.3], [0.5, -2.0, 1.0]])
        pose = SE3.identity()
        for k in range(4):
            if k:
                M = SE3.from_xyz_rpy(0.2, 0.0, 0.05, 0.02, -0.01, 0.15)
                pose = pose @ M
                st.advance("base", UncertainTransform(M, np.eye(6) * 1e-4))
            for _ in range(200 if k == 0 else 1):
                for i, b in enumerate(beacons):
                    p = pose.inverse().matrix() @ np.r_[b, 1.0]
                    info = np.zeros((6, 6))
                    info[:3, :3] = np.eye(3) / 0.1**2
                    z = SE3.from_xyz_rpy(*(p[:3] + rng.normal(0, 0.1, 3)), 0.1, 0.2, 0.3)
                    st.add_relation("base", f"b{i}", UncertainTransform.from_information(z, info),
                                    gate=False)  # fmt: skip
        stores.append(st)
    a, b = stores
    assert len(_window_factors(a)) <= 3 * 4 + 1 + 3 * store_fusion._FUSE_AFTER
    assert len(_window_factors(b)) > 600
    for name in ["b0", "b1", "b2", "base"]:
        ra, rb = a.relation("odom", name), b.relation("odom", name)
        np.testing.assert_allclose(
            np.asarray(ra.mean.matrix()), np.asarray(rb.mean.matrix()), atol=1e-9
        )
        ib = np.asarray(rb.information)
        np.testing.assert_allclose(np.asarray(ra.information), ib, atol=1e-9 * np.abs(ib).max())


def test_moving_robot_factors_are_not_fused():
    """One observation per beacon per pose: no pair repeats, the stores are identical."""
    a = _run("point", True, idle=1, moves=14, seed=9)
    b = _run("point", False, idle=1, moves=14, seed=9)
    fa, fb = _window_factors(a), _window_factors(b)
    assert [f.fid for f in fa] == [f.fid for f in fb]
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x.Z, y.Z)
        np.testing.assert_array_equal(x.info, y.info)
    for (ma, ia), (mb, ib) in zip(_estimates(a), _estimates(b), strict=True):
        np.testing.assert_array_equal(ma, mb)
        np.testing.assert_array_equal(ia, ib)


def test_idle_window_persistence_round_trip_then_more_idle_observations(tmp_path):
    st = _run("point", True, idle=40, moves=2)
    path = str(tmp_path / "s.db")
    st.save(path)
    back = TransformStore.load(path)
    for s in (st, back):
        for _ in range(40):
            s.add_relation("base", "b0", _obs("point", np.r_[1.5, 0.5, 0.0]), gate=False)
        s.advance("base", UncertainTransform(SE2(0.2, 0.0, 0.15), C_ODO))
    for (ma, ia), (mb, ib) in zip(_estimates(st), _estimates(back), strict=True):
        np.testing.assert_allclose(ma, mb, atol=1e-9)
        np.testing.assert_allclose(ia, ib, atol=1e-9 * np.abs(ib).max())
    assert len(_window_factors(back)) <= len(_window_factors(st)) + 1


@pytest.mark.parametrize("dim", [2, 3])
def test_fuse_between_many_equals_one_call_per_group(dim):
    rng = np.random.default_rng(13)
    g = pg.Group(dim)
    D = g.dof
    groups = []
    for k in (2, 5, 9):
        T0 = g.exp1(rng.normal(0, 0.5, D))
        Zs = np.stack([T0 @ g.exp1(rng.normal(0, 0.1, D)) for _ in range(k)])
        groups.append((Zs, np.stack([np.linalg.inv(_rand_cov(rng, D)) for _ in range(k)])))
    Lp = np.diag(np.r_[0.0, np.ones(D - 1) * 100.0])  # a group with one axis never measured
    groups.append((groups[0][0].copy(), np.stack([Lp, Lp])))
    many = pg.fuse_between_many(g, groups)
    for (Zs, Ls), (X, L) in zip(groups, many, strict=True):
        X1, L1 = pg.fuse_between(g, Zs, Ls)
        np.testing.assert_allclose(X, X1, atol=1e-11)
        np.testing.assert_allclose(L, L1, atol=1e-9 * np.abs(L1).max())
