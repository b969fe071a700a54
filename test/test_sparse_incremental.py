"""SparseTransformStore's incremental mode (``auto_solve=False``): loop closures folded into the
kept factorization as a low-rank update give the exact posterior of the linearized model,
``solve()`` reaches the batch optimum, loop closures move old poses, position-only frames
work, refused input changes nothing, copies are independent."""

from __future__ import annotations

import numpy as np
import pytest
from test_sparse_store import POSEGRAPHS, _close_ut, _events, _point, _ut

from orasis_uncertainty.datasets.isam import read_isam
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.sparse_solver import SparseGraph
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore


def _fed(store, events, gate=False):
    for a, b, r in events:
        store.add_relation(a, b, r, gate=gate)
    return store


def _linear_model_posterior(store, frames):
    """The posterior of the store's linear model, computed densely: every relation
    linearized at the component's linearization points (a Gauss-Newton step from there),
    ``H^-1`` and ``-H^-1 g``, in the store's perturbation convention."""
    comp = store._sparse(store._node(frames[0], "f"))
    rows = []
    for fid in comp.factors:
        f = store._factors[fid]
        rows.append((comp.slot[f.parent], comp.slot[f.child], f.kind, f.Z, f.info))
    graph = SparseGraph.from_factors(comp.means(), comp.point, rows, anchor=comp.anchor)
    Hu, grad, _cost = graph.linear_system()
    H = Hu.toarray()
    H = H + np.triu(H, 1).T
    cov = np.linalg.inv(H)
    step = -cov @ grad
    g = store._group()
    out_cov, out_mu = {}, {}
    for name in frames:
        s = comp.slot[store._node(name, "f")]
        w, off = int(graph.dims[s]), int(graph.offset[s])
        E = np.zeros((g.dof, w))
        if comp.point[s]:
            E[: g.dim] = comp.means()[s][: g.dim, : g.dim].T
        elif w:
            E[:] = np.eye(w)
        out_mu[name] = E @ step[off : off + w]
        out_cov[name] = (E, off, w)
    blocks = {
        (a, b): out_cov[a][0] @ cov[out_cov[a][1] : out_cov[a][1] + out_cov[a][2],
                                    out_cov[b][1] : out_cov[b][1] + out_cov[b][2]]
        @ out_cov[b][0].T
        for a in frames for b in frames
    }  # fmt: skip
    return comp, out_mu, blocks


@pytest.mark.parametrize(("dim", "between"), [(2, "solve"), (3, "solve"), (2, "relinearize")])
def test_incremental_posterior_is_the_exact_one_of_the_linearized_model(dim, between):
    # first a tree only (no factorization yet), then a factorization (converged, or one
    # relinearization whose Gauss-Newton step is the prior mean) followed by new frames and
    # loop closures: every case of the prior
    events = _events(dim, seed=11, outlier=False)
    store = SparseTransformStore(dim, auto_solve=False, relinearize_every=100,
                                 relinearize_threshold=10.0)  # fmt: skip
    half = len(events) // 2
    for stage in (events[:half], events[half:]):
        _fed(store, stage)
        frames = ["x1", "x5", "b0", "x9", "b2", store.frames()[-1]]
        frames = list(dict.fromkeys(f for f in frames if f in store))
        comp, mu, blocks = _linear_model_posterior(store, frames)
        assert comp.low is not None and comp.low.m > 0  # loop closures were folded in
        for a in frames:
            s = comp.slot[store._node(a, "f")]
            np.testing.assert_allclose(comp.delta(s), mu[a], atol=1e-9)
            for b in frames:
                sb = comp.slot[store._node(b, "f")]
                np.testing.assert_allclose(comp.cov_block(s, sb), blocks[(a, b)], atol=1e-11)
        if between == "solve":
            store.solve()  # the second stage starts from a converged factorization
        else:
            store._relinearize(comp)


@pytest.mark.parametrize("dim", [2, 3])
def test_answers_read_between_loop_closures_are_those_of_the_current_model(dim):
    # every relation followed by the queries a node makes (the newest frame's relation and
    # a beacon's joint positions), so that what the answers keep between loop closures is
    # read before and after each one; at several points, the posterior of the linear model
    events = _events(dim, seed=5, outlier=False)
    store = SparseTransformStore(dim, auto_solve=False, relinearize_every=100,
                                 relinearize_threshold=10.0)  # fmt: skip
    _fed(store, events[:12])
    store.solve()  # a factorization: later loop closures are folded into it
    checked = 0
    for k, (a, b, r) in enumerate(events[12:]):
        store.add_relation(a, b, r, gate=False)
        store.relation("x1", b)
        if "b1" in store:
            store.joint_positions(["b1", b], "x0")
        if k % 5 == 4:
            frames = list(dict.fromkeys(["x1", "b1", a, b]))
            frames = [f for f in frames if f in store]
            comp, mu, blocks = _linear_model_posterior(store, frames)
            if comp.low is None or not comp.low.m:
                continue
            checked += 1
            for fa in frames:
                s = comp.slot[store._node(fa, "f")]
                np.testing.assert_allclose(comp.delta(s), mu[fa], atol=1e-9)
                P = comp.joint_cov([s] + [comp.slot[store._node(f, "f")] for f in frames])
                D = store._group().dof
                for j, fb in enumerate(frames):
                    np.testing.assert_allclose(
                        P[:D, (j + 1) * D : (j + 2) * D], blocks[(fa, fb)], atol=1e-11
                    )
    assert checked >= 3


@pytest.mark.parametrize("dim", [2, 3])
def test_incremental_solve_reaches_the_batch_optimum(dim):
    events = _events(dim, seed=7, outlier=False)
    online = SparseTransformStore(dim, auto_solve=False, relinearize_every=2)
    batch = SparseTransformStore(dim)
    _fed(online, events)
    _fed(batch, events)
    online.solve()
    for a, b in [("x0", "x13"), ("x3", "b1"), ("x12", "x2"), ("x0", "b3")]:
        _close_ut(online.relation(a, b), batch.relation(a, b), 1e-8)
    mo, co = online.joint_positions(["b0", "b2", "x9"], "x4")
    mb, cb = batch.joint_positions(["b0", "b2", "x9"], "x4")
    np.testing.assert_allclose(mo, mb, atol=1e-8)
    np.testing.assert_allclose(co, cb, atol=1e-10)


@pytest.mark.parametrize("bias", [0.0, 0.004])  # rad per step: a small and a large drift
def test_incremental_loop_closure_to_an_old_pose_moves_the_old_poses(bias):
    rng = np.random.default_rng(4)
    C = np.diag([0.02**2, 0.02**2, 0.01**2])
    store = SparseTransformStore(2, auto_solve=False)
    step = SE2(1.0, 0.0, 2 * np.pi / 40).matrix()  # a circle of 40 poses
    for k in range(40):
        xi = rng.multivariate_normal(np.zeros(3), C) + np.array([0.0, 0.0, bias])
        store.add_relation(f"x{k}", f"x{k + 1}", _ut(2, step @ SE2.exp(xi).matrix(), C))
    store.relation("x0", "x40")
    before = {f: store.relation("x0", f).mean.matrix() for f in ("x10", "x20", "x30")}
    cov_before = store.relation("x0", "x20").cov
    # x40 is x0 again: the loop closes
    store.add_relation("x40", "x0", _ut(2, np.eye(3), C * 0.01), gate=False)
    for f in ("x10", "x20", "x30"):
        after = store.relation("x0", f).mean.matrix()
        assert np.linalg.norm(after[:2, 2] - before[f][:2, 2]) > 1e-3  # old poses moved
    assert store.relation("x0", "x20").cov[0, 0] < cov_before[0, 0]
    # towards the batch optimum of the same relations, within the online goal (1 cm; the
    # rest is the linearization error of the update: the large drift turns x40 by more than
    # relinearize_threshold, which relinearizes the map)
    twin = store.copy()
    twin.solve()
    for f in ("x10", "x20", "x30"):
        best = twin.relation("x0", f).mean.matrix()[:2, 2]
        now = store.relation("x0", f).mean.matrix()[:2, 2]
        assert np.linalg.norm(now - best) < np.linalg.norm(before[f][:2, 2] - best)
        assert np.linalg.norm(now - best) < 5e-3


def test_incremental_position_only_frames_and_their_joint_positions():
    store = SparseTransformStore(2, auto_solve=False)
    batch = SparseTransformStore(2)
    events = _events(2, seed=19, poses=12, beacons=5, outlier=False)
    for s in (store, batch):
        _fed(s, events)
    assert store.is_point("b3")
    rel = store.relation("x11", "b3")
    assert rel.is_partial
    m, c = store.joint_positions(["b0", "b1", "b4"], "x2")
    assert m.shape == (3, 2) and c.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(c) > 0)
    # close to the batch optimum already (the beacons' loop closures are small corrections)
    mb, cb = batch.joint_positions(["b0", "b1", "b4"], "x2")
    np.testing.assert_allclose(m, mb, atol=5e-3)
    np.testing.assert_allclose(c, cb, rtol=0.05, atol=1e-6)
    store.solve()
    m, c = store.joint_positions(["b0", "b1", "b4"], "x2")
    np.testing.assert_allclose(m, mb, atol=1e-8)
    np.testing.assert_allclose(c, cb, atol=1e-10)


def test_incremental_refused_input_leaves_the_store_unchanged():
    store = _fed(SparseTransformStore(2, auto_solve=False),
                 _events(2, seed=3, poses=10, beacons=2, outlier=False))  # fmt: skip
    before = {b: store.relation("x0", b) for b in ("x9", "x4", "b1")}
    C = np.diag([0.01, 0.02, 0.003])
    bad = [
        ("x1", "x1", _ut(2, np.eye(3), C)),  # a frame to itself
        ("b0", "x3", _ut(2, np.eye(3), C)),  # a point as a parent
        ("x2", "b1", _ut(2, np.eye(3), C)),  # a full relation to a point
        ("x2", "x5", "not a relation"),
        ("x2", "x5", _ut(3, np.eye(4), np.eye(6) * 0.01)),  # SE(3) in an SE(2) store
        ("b0", "nowhere", _point(2, np.array([1.0, 0.0]), 0.01)),  # from a point
    ]
    for a, b, r in bad:
        with pytest.raises(ValueError):
            store.add_relation(a, b, r)
    for b, rel in before.items():
        _close_ut(store.relation("x0", b), rel, 0.0)
    for kwargs in ({"relinearize_every": 0}, {"relinearize_threshold": -1.0},
                   {"relinearize_threshold": float("nan")}, {"window": 5}):  # fmt: skip
        with pytest.raises(ValueError):
            SparseTransformStore(2, auto_solve=False, **kwargs)
    # a gated outlier: rejected, nothing changed
    outlier = _ut(2, SE2(3.0, -2.0, 1.0).matrix(), C * 0.01)
    res = store.add_relation("x2", "x8", outlier)
    assert not res.accepted and res.reason == "gate" and res.distance2 > res.threshold2
    for b, rel in before.items():
        _close_ut(store.relation("x0", b), rel, 0.0)


def test_incremental_copy_is_independent():
    store = _fed(SparseTransformStore(2, auto_solve=False), _events(2, seed=5, outlier=False))
    store.relation("x0", "x9")
    twin = store.copy()
    _close_ut(twin.relation("x0", "x9"), store.relation("x0", "x9"), 0.0)
    ref = store.relation("x0", "x9")
    C = np.diag([0.01, 0.02, 0.003])
    twin.add_relation("x0", "x9", _ut(2, ref.mean.matrix(), C), gate=False)
    twin.add_relation("x9", "x14", _ut(2, SE2(1.0, 0.0, 0.0).matrix(), C))
    twin.add_relation("x3", "x14", _ut(2, SE2(1.0, 0.0, 0.0).matrix(), C), gate=False)
    assert twin.relation("x0", "x9").cov[0, 0] < store.relation("x0", "x9").cov[0, 0]
    _close_ut(store.relation("x0", "x9"), ref, 0.0)
    assert "x14" not in store


def test_incremental_marginalize_advance_and_join_as_the_batch_store():
    online = SparseTransformStore(2, auto_solve=False)
    batch = SparseTransformStore(2)
    C = np.diag([0.01, 0.02, 0.003])
    motion = _ut(2, SE2(0.3, 0.1, 0.05).matrix(), np.eye(3) * 1e-3)
    for s in (online, batch):
        _fed(s, _events(2, seed=21, outlier=False))
        s.marginalize("x4")
        s.advance("x13", motion)
        s.add_relation("P", "Q", _ut(2, SE2(0.5, 0.5, -0.2).matrix(), C))
        s.add_relation("Q", "R", _point(2, np.array([1.0, 2.0]), 0.02))
        assert s.add_relation("x6", "P", _ut(2, SE2(0.3, 0.0, 0.0).matrix(), C)).kind == "joined"
        s.add_relation("x13", "x11", _ut(2, SE2(-1.0, 0.2, 0.0).matrix(), C), gate=False)
    online.solve()
    for a, b in [("x1", "x13"), ("x0", "b1"), ("x13", "R"), ("Q", "x2")]:
        _close_ut(online.relation(a, b), batch.relation(a, b), 1e-7)


@pytest.mark.skipif(
    not (POSEGRAPHS / "manhattanOlson3500.txt").exists(), reason="needs the pose graphs"
)
def test_incremental_online_manhattan_prefix_stays_near_the_batch_optimum():
    g = read_isam(POSEGRAPHS / "manhattanOlson3500.txt").prefix(200)
    online = SparseTransformStore(2, auto_solve=False)
    batch = SparseTransformStore(2)
    newest = 0
    for k in range(len(g.i)):
        W = g.sqrt_info[k]
        rel = _ut(2, g.Z[k], np.linalg.inv(W.T @ W))
        a, b = f"x{g.i[k]}", f"x{g.j[k]}"
        online.add_relation(a, b, rel, gate=False)
        batch.add_relation(a, b, rel, gate=False)
        newest = max(newest, int(g.i[k]), int(g.j[k]))
        online.relation("x0", f"x{newest}")
    mine, best = online.mean_poses("x0"), batch.mean_poses("x0")
    assert mine.keys() == best.keys()
    worst = max(np.linalg.norm(mine[f][:2, 2] - best[f][:2, 2]) for f in best)
    assert worst < 0.01  # m: the online estimate, no solve after the last edge


def test_a_loop_closure_that_bends_the_map_between_its_ends_relinearizes_it():
    # a straight chain closed by a relation that puts its end 4 m to the side with the same
    # heading: the ends keep their rotations, the middle turns by about 0.15 rad (more than
    # relinearize_threshold): the map is relinearized, so the means are near the optimum
    C = np.diag([0.01**2, 0.01**2, 0.01**2])

    def chain(auto_solve):
        store = SparseTransformStore(2, auto_solve=auto_solve)
        for k in range(40):
            store.add_relation(f"x{k}", f"x{k + 1}", _ut(2, SE2(1.0, 0.0, 0.0).matrix(), C))
        store.relation("x0", "x40")
        store.add_relation("x0", "x40", _ut(2, SE2(40.0, 4.0, 0.0).matrix(), C * 0.01),
                           gate=False)  # fmt: skip
        return store

    online, batch = chain(False), chain(True)
    for f in ("x10", "x20", "x30", "x40"):
        a = online.relation("x0", f).mean.matrix()[:2, 2]
        b = batch.relation("x0", f).mean.matrix()[:2, 2]
        assert np.linalg.norm(a - b) < 0.02  # (0.16 m when only the ends are checked)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_loop_closure_touching_one_tree_frame_gives_the_exact_posterior(dim, monkeypatch):
    # after a factorization, new poses hang from the map as a tree (with a branch and a new
    # beacon on it): loop closures from a tree pose to a factorized beacon, from a factorized
    # pose to the tree's beacon (one tree frame each: its path in one batch) and between two
    # tree frames (down the tree), each checked against a dense inverse, the tree frames off
    # the touched path included
    from orasis_uncertainty.mapping import incremental

    batched = []
    real = incremental.LowRankUpdate._columns_one

    def counted(self, *args):
        batched.append(args[2][0])
        return real(self, *args)

    monkeypatch.setattr(incremental.LowRankUpdate, "_columns_one", counted)
    rng = np.random.default_rng(3)
    D = 3 if dim == 2 else 6
    cov = np.diag([0.02**2] * dim + [0.01**2] * (D - dim))

    def step(k):
        if dim == 2:
            return SE2(1.0, 0.1 * rng.normal(), 0.3 + 0.1 * rng.normal()).matrix()
        from orasis_uncertainty.geometry.se3 import SE3

        return SE3.from_xyz_rpy(1.0, 0.1 * rng.normal(), 0.1 * rng.normal(),
                                0.05 * rng.normal(), 0.05 * rng.normal(), 0.3).matrix()  # fmt: skip

    store = SparseTransformStore(dim, auto_solve=False, relinearize_every=100,
                                 relinearize_threshold=10.0)  # fmt: skip
    for k in range(6):
        store.add_relation(f"x{k}", f"x{k + 1}", _ut(dim, step(k), cov))
    store.add_relation("x2", "b0", _point(dim, rng.normal(size=dim), 0.05**2))
    store.add_relation("x5", "b0", _point(dim, rng.normal(size=dim), 0.05**2), gate=False)
    store.solve()  # x0..x6 and b0 factorized; what follows hangs from them as a tree
    for k in range(6, 10):
        store.add_relation(f"x{k}", f"x{k + 1}", _ut(dim, step(k), cov))
    store.add_relation("x8", "y0", _ut(dim, step(0), cov))  # a branch off the path
    store.add_relation("x9", "b1", _point(dim, rng.normal(size=dim), 0.05**2))  # a tree point
    closures = [
        ("x10", "b0", _point(dim, rng.normal(size=dim), 0.05**2)),  # tree pose, known beacon
        ("x3", "b1", _point(dim, rng.normal(size=dim), 0.05**2)),  # known pose, tree point
        ("x1", "x10", _ut(dim, step(0), cov)),  # known pose, tree pose
        ("x10", "b1", _point(dim, rng.normal(size=dim), 0.05**2)),  # two tree frames
    ]
    frames = ["x1", "x3", "x6", "x8", "x10", "y0", "b0", "b1"]
    for a, b, r in closures:
        assert store.add_relation(a, b, r, gate=False).accepted
        comp, mu, blocks = _linear_model_posterior(store, frames)
        for fa in frames:
            s = comp.slot[store._node(fa, "f")]
            np.testing.assert_allclose(comp.delta(s), mu[fa], atol=1e-9)
            for fb in frames:
                sb = comp.slot[store._node(fb, "f")]
                np.testing.assert_allclose(comp.cov_block(s, sb), blocks[(fa, fb)], atol=1e-11)
    comp = store._sparse(store._node("x1", "f"))
    assert comp.has_tree() and comp.low is not None and comp.low.m > 0
    tree_frames = {comp.slot[store._node(f, "f")] for f in ("x10", "b1")}
    assert set(batched) == tree_frames and len(batched) == 3  # the fourth: down the tree


def test_the_scalar_inverse_cholesky_factor_is_numpys_and_refuses_an_indefinite_matrix():
    from orasis_uncertainty.mapping.incremental import inverse_cholesky

    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(2, 2))
        S = A @ A.T + 0.1 * np.eye(2)
        ref = np.linalg.inv(np.linalg.cholesky(S))
        np.testing.assert_allclose(inverse_cholesky(S), ref, rtol=1e-12, atol=1e-12)
    for S in (np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[0.0, 0.0], [0.0, 1.0]])):
        with pytest.raises(np.linalg.LinAlgError):
            inverse_cholesky(S)
