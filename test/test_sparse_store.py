"""SparseTransformStore (batch mode on the sparse back end) gives the dense batch store's
answers: relations, joint positions, gate decisions and distances, joins, copies; and it
refuses what it does not support with the store unchanged."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from orasis_uncertainty.datasets.isam import read_isam
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

# the pose graphs beside the repository, or in $ORASIS_DATA (scripts/env.sh finds it)
POSEGRAPHS = (
    Path(os.environ.get("ORASIS_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    / "posegraphs"
)


def _ut(dim, M, cov):
    return UncertainTransform(SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M), cov)


def _point(dim, t, var):
    D = 3 if dim == 2 else 6
    info = np.zeros((D, D))
    info[:dim, :dim] = np.eye(dim) / var
    M = np.eye(dim + 1)
    M[:dim, dim] = t
    return UncertainTransform.from_information(
        SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M), info
    )


def _events(dim, seed, poses=14, beacons=4, outlier=True):
    """add_relation arguments: a noisy chain, loop closures (one of them an outlier),
    position-only beacons seen from several poses, in the order a robot would get them."""
    rng = np.random.default_rng(seed)
    D = 3 if dim == 2 else 6
    cov = np.diag([0.03**2] * dim + [0.01**2] * (D - dim))

    def pose():
        if dim == 2:
            return SE2(*rng.normal(size=2) * 0.7, rng.normal() * 0.4).matrix()
        return SE3.from_xyz_rpy(*rng.normal(size=3) * 0.7, *rng.normal(size=3) * 0.2).matrix()

    def noisy(M):
        xi = rng.multivariate_normal(np.zeros(D), cov)
        return M @ (SE2.exp(xi).matrix() if dim == 2 else SE3.exp(xi).matrix())

    truth = [np.eye(dim + 1)]
    for _ in range(poses - 1):
        truth.append(truth[-1] @ pose())
    marks = [rng.normal(size=dim) * 2.0 for _ in range(beacons)]
    ev = []
    for i in range(1, poses):
        ev.append(
            (f"x{i - 1}", f"x{i}", _ut(dim, noisy(np.linalg.inv(truth[i - 1]) @ truth[i]), cov))
        )
        for j, m in enumerate(marks):
            if i % (j + 2) == 0:
                z = truth[i][:dim, :dim].T @ (m - truth[i][:dim, dim]) + rng.normal(size=dim) * 0.03
                ev.append((f"x{i}", f"b{j}", _point(dim, z, 0.03**2)))
        if i in (6, 9, 13):
            j = i - 5
            ev.append((f"x{j}", f"x{i}", _ut(dim, noisy(np.linalg.inv(truth[j]) @ truth[i]), cov)))
    if outlier:
        bad = (
            np.linalg.inv(truth[2])
            @ truth[11]
            @ (
                SE2(3.0, -2.0, 1.0).matrix()
                if dim == 2
                else SE3.from_xyz_rpy(3, -2, 1, 0.5, 0, 1).matrix()
            )
        )
        ev.insert(len(ev) - 3, ("x2", "x11", _ut(dim, bad, cov)))
    return ev


def _close_ut(a, b, tol):
    np.testing.assert_allclose(a.mean.matrix(), b.mean.matrix(), atol=tol, rtol=0)
    if a.is_partial or b.is_partial:
        np.testing.assert_allclose(a.information, b.information, rtol=tol * 1e3, atol=tol)
    else:
        np.testing.assert_allclose(a.cov, b.cov, atol=tol, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_sparse_store_answers_as_the_dense_batch_store_while_relations_arrive(dim):
    dense, sparse = TransformStore(dim), SparseTransformStore(dim)
    for k, (a, b, rel) in enumerate(_events(dim, seed=11)):
        rd, rs = dense.add_relation(a, b, rel), sparse.add_relation(a, b, rel)
        assert (rd.accepted, rd.kind, rd.reason) == (rs.accepted, rs.kind, rs.reason), (k, a, b)
        if rd.distance2 == rd.distance2:
            assert rs.distance2 == pytest.approx(rd.distance2, rel=1e-7, abs=1e-9)
        if k % 5 == 4:  # queries between additions: solved and tree paths alike
            _close_ut(dense.relation("x0", b), sparse.relation("x0", b), 1e-8)
            _close_ut(dense.relation(a, b), sparse.relation(a, b), 1e-8)
    frames = dense.frames()
    assert sparse.frames() == frames
    for a in ("x0", "x3", "x12"):
        for b in frames[::3]:
            if not sparse.is_point(a) and a != b:
                _close_ut(dense.relation(a, b), sparse.relation(a, b), 1e-8)
    pts = ["b0", "x5", "b2", "x13"]
    md, cd = dense.joint_positions(pts, "x7")
    ms, cs = sparse.joint_positions(pts, "x7")
    np.testing.assert_allclose(ms, md, atol=1e-8)
    np.testing.assert_allclose(cs, cd, atol=1e-10)
    rel = _ut(dim, np.eye(dim + 1), np.eye(3 if dim == 2 else 6) * 0.01)
    d2d, dofd = dense.mahalanobis("x1", "x8", rel)
    d2s, dofs = sparse.mahalanobis("x1", "x8", rel)
    assert dofd == dofs and d2s == pytest.approx(d2d, rel=1e-8)
    assert sparse.passable_probability("x3", "b1", 1.0, samples=2000) == pytest.approx(
        dense.passable_probability("x3", "b1", 1.0, samples=2000), abs=1e-12
    )


def test_sparse_store_gate_rejects_the_outlier_and_changes_nothing():
    sparse = SparseTransformStore(2)
    results = [sparse.add_relation(a, b, r) for a, b, r in _events(2, seed=11)]
    rejected = [r for r in results if not r.accepted]
    assert [(r.parent, r.child, r.reason) for r in rejected] == [("x2", "x11", "gate")]
    assert rejected[0].distance2 > rejected[0].threshold2


def test_sparse_store_joins_components_like_the_dense_store():
    C = np.diag([0.01, 0.02, 0.003])
    dense, sparse = TransformStore(2), SparseTransformStore(2)
    for s in (dense, sparse):
        s.add_relation("A", "B", _ut(2, SE2(1.0, 0.2, 0.1).matrix(), C))
        s.add_relation("B", "C", _ut(2, SE2(1.0, -0.2, 0.3).matrix(), C))
        s.add_relation("A", "C", _ut(2, SE2(2.1, 0.1, 0.35).matrix(), C))
        s.add_relation("P", "Q", _ut(2, SE2(0.5, 0.5, -0.2).matrix(), C))
        s.add_relation("Q", "R", _point(2, np.array([1.0, 2.0]), 0.02))
        assert s.add_relation("C", "P", _ut(2, SE2(0.3, 0.0, 0.0).matrix(), C)).kind == "joined"
    for a, b in [("A", "R"), ("B", "Q"), ("Q", "A")]:
        _close_ut(dense.relation(a, b), sparse.relation(a, b), 1e-9)


def test_sparse_store_refuses_what_it_does_not_support_and_stays_unchanged(tmp_path):
    sparse = SparseTransformStore(2)
    for a, b, r in _events(2, seed=3, poses=6, beacons=1, outlier=False):
        sparse.add_relation(a, b, r)
    before = sparse.relation("x0", "x5")
    with pytest.raises(ValueError, match="history"):
        SparseTransformStore(2, history=False)
    with pytest.raises(ValueError, match="window"):
        SparseTransformStore(2, window=10)
    _close_ut(sparse.relation("x0", "x5"), before, 0.0)
    motion = _ut(2, SE2(0.1, 0.0, 0.0).matrix(), np.eye(3) * 1e-4)
    sparse.advance("x5", motion, keep_as="x5_old")  # keeping the old pose
    assert "x5_old" in sparse and "x5" in sparse
    with pytest.raises(ValueError, match="position-only"):
        sparse.advance("b0", motion)  # bad input: refused, as by the dense store
    assert "b0" in sparse
    # what the dense store refuses too: a position-only relation that would introduce its
    # parent to a known frame, a pose relation to a point frame
    before = sparse.relation("x0", "x5")
    with pytest.raises(ValueError, match="cannot introduce its parent"):
        sparse.add_relation("new", "x5", _point(2, [5.0, 0.0], 0.01))
    with pytest.raises(ValueError, match="only position-only relations to it"):
        sparse.add_relation("x0", "b0", _ut(2, np.eye(3), np.eye(3) * 0.01))
    assert "new" not in sparse
    _close_ut(sparse.relation("x0", "x5"), before, 0.0)


def _position_fixes(dense, dim, pairs, offset):
    """Position-only relations between full frames, near the dense store's estimate moved
    by ``offset`` (m; a large one is an outlier)."""
    out = []
    for a, b in pairs:
        t = dense.relation(a, b).mean.matrix()[:dim, dim] + offset
        out.append((a, b, _point(dim, t, 0.03**2)))
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_a_position_only_relation_to_a_full_frame_is_a_loop_closure_as_in_the_dense_store(dim):
    events = _events(dim, seed=17, outlier=False)
    probe = TransformStore(dim)
    for a, b, r in events:
        probe.add_relation(a, b, r)
    small = np.array([0.02, -0.01, 0.015][:dim])
    fixes = _position_fixes(probe, dim, [("x2", "x9"), ("x0", "x11"), ("x10", "x4")], small)
    fixes += _position_fixes(probe, dim, [("x1", "x8")], np.full(dim, 2.0))  # an outlier
    dense, sparse = TransformStore(dim), SparseTransformStore(dim)
    online = SparseTransformStore(dim, auto_solve=False)
    cut = len(events) - 6  # frames and loop closures still come after the fixes
    gated = []
    for k, (a, b, r) in enumerate(events[:cut] + fixes + events[cut:]):
        rd, rs, ro = (s.add_relation(a, b, r) for s in (dense, sparse, online))
        gated += [(a, b)] if not (rd.accepted or rs.accepted or ro.accepted) else []
        assert (rd.accepted, rd.kind, rd.reason) == (rs.accepted, rs.kind, rs.reason), (k, a, b)
        assert (rd.accepted, rd.reason) == (ro.accepted, ro.reason), (k, a, b)
        if rd.distance2 == rd.distance2:
            assert rs.distance2 == pytest.approx(rd.distance2, rel=1e-7, abs=1e-9)
    assert gated == [("x1", "x8")]  # the outlier, by all three
    assert not dense.is_point("x9") and not sparse.is_point("x9")
    online.solve()
    for a, b in [("x0", "x9"), ("x2", "x12"), ("x4", "b1"), ("x13", "x0")]:
        _close_ut(dense.relation(a, b), sparse.relation(a, b), 1e-8)
        _close_ut(dense.relation(a, b), online.relation(a, b), 1e-8)
    md, cd = dense.joint_positions(["x9", "b0", "x12"], "x2")
    for s in (sparse, online):
        ms, cs = s.joint_positions(["x9", "b0", "x12"], "x2")
        np.testing.assert_allclose(ms, md, atol=1e-8)
        np.testing.assert_allclose(cs, cd, atol=1e-10)
    # the fixes moved the answer: without them it differs
    _, c_without = probe.joint_positions(["x9"], "x2")
    assert np.trace(cd[:dim, :dim]) < 0.9 * np.trace(c_without)


def test_sparse_store_copy_is_independent():
    sparse = SparseTransformStore(2)
    for a, b, r in _events(2, seed=5, outlier=False):
        sparse.add_relation(a, b, r)
    sparse.relation("x0", "x9")
    twin = sparse.copy()
    _close_ut(twin.relation("x0", "x9"), sparse.relation("x0", "x9"), 0.0)
    C = np.diag([0.01, 0.02, 0.003])
    twin.add_relation("x0", "x9", _ut(2, sparse.relation("x0", "x9").mean.matrix(), C))
    assert twin.relation("x0", "x9").cov[0, 0] < sparse.relation("x0", "x9").cov[0, 0]


@pytest.mark.skipif(
    not (POSEGRAPHS / "manhattanOlson3500.txt").exists(), reason="needs the pose graphs"
)
def test_sparse_store_equals_the_dense_store_on_a_manhattan_prefix():
    g = read_isam(POSEGRAPHS / "manhattanOlson3500.txt").prefix(150)
    dense, sparse = TransformStore(2), SparseTransformStore(2)
    for k in range(len(g.i)):
        W = g.sqrt_info[k]
        rel = _ut(2, g.Z[k], np.linalg.inv(W.T @ W))
        a, b = f"x{g.i[k]}", f"x{g.j[k]}"
        assert (
            dense.add_relation(a, b, rel, gate=False).kind
            == sparse.add_relation(a, b, rel, gate=False).kind
        )
    for b in ("x37", "x99", "x149"):
        _close_ut(dense.relation("x0", b), sparse.relation("x0", b), 1e-8)
        _close_ut(dense.relation("x20", b), sparse.relation("x20", b), 1e-8)


@pytest.mark.parametrize("dim", [2, 3])
def test_sparse_store_marginalize_and_advance_match_the_dense_store(dim):
    dense, sparse = TransformStore(dim), SparseTransformStore(dim)
    for a, b, r in _events(dim, seed=21, outlier=False):
        dense.add_relation(a, b, r)
        sparse.add_relation(a, b, r)
    D = 3 if dim == 2 else 6
    motion = _ut(
        dim,
        (SE2(0.3, 0.1, 0.05) if dim == 2 else SE3.from_xyz_rpy(0.3, 0.1, 0, 0, 0, 0.05)).matrix(),
        np.eye(D) * 1e-3,
    )
    for s in (dense, sparse):
        s.marginalize("x4")  # an inner pose, with a loop closure and beacons
        s.advance("x13", motion)  # the newest pose moves on
        s.advance("x0", motion)  # the anchor moves: the gauge moves to another frame
    assert sparse.frames() == dense.frames()
    # right after the marginalizations both are the same Gaussian (first order exact)
    for a, b in [("x1", "x13"), ("x0", "b1"), ("x13", "b0"), ("x7", "x0")]:
        _close_ut(dense.relation(a, b), sparse.relation(a, b), 1e-7)
    md, cd = dense.joint_positions(["b0", "b2", "x9"], "x13")
    ms, cs = sparse.joint_positions(["b0", "b2", "x9"], "x13")
    np.testing.assert_allclose(ms, md, atol=1e-7)
    np.testing.assert_allclose(cs, cd, atol=1e-9)
    # a relation after the marginalization: both re-solve; the dense store keeps the whole map
    # as its prior, this one only the marginalized frames' Schur complements: equal to first
    # order in the change of linearization point
    C = np.eye(D) * 1e-3
    rel = dense.relation("x2", "x13")
    for s in (dense, sparse):
        s.add_relation("x2", "x13", _ut(dim, rel.mean.matrix(), C))
    _close_ut(dense.relation("x1", "x13"), sparse.relation("x1", "x13"), 1e-6)


def test_sparse_store_joint_relations_match_the_dense_store():
    dense, sparse = TransformStore(2), SparseTransformStore(2)
    for a, b, r in _events(2, seed=13, outlier=False):
        dense.add_relation(a, b, r)
        sparse.add_relation(a, b, r)
    md, cd = dense.joint_relations("x3", ["x9", "b1", "x0"])
    ms, cs = sparse.joint_relations("x3", ["x9", "b1", "x0"])
    for u, v in zip(md, ms, strict=True):
        np.testing.assert_allclose(u.matrix(), v.matrix(), atol=1e-8)
    np.testing.assert_allclose(cs, cd, atol=1e-10)
