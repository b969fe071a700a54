"""The sparse back end (mapping/sparse_solver.py, mapping/factors.py) against the dense store,
and ``TransformStore.joint_positions``, the public joint query.

The dense store's batch solve is the reference: its pose-graph marginals are checked against
GTSAM 4.3 in bench/bench_store.py; here two independent implementations (dense Gauss-Newton
with a dense inverse, sparse Gauss-Newton with selected columns of the inverse) must agree.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from orasis_uncertainty.datasets.isam import read_isam
from orasis_uncertainty.errors import NotConnectedError, UnknownFrameError
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.factors import FactorBlock
from orasis_uncertainty.mapping.sparse_solver import SparseGraph, _Factor
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

# the pose graphs beside the repository, or in $ORASIS_DATA (scripts/env.sh finds it)
POSEGRAPHS = (
    Path(os.environ.get("ORASIS_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    / "posegraphs"
)


def _pose(dim: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    if dim == 2:
        return SE2(*(rng.normal(size=2) * scale), rng.normal() * 0.5).matrix()
    return SE3.from_xyz_rpy(*(rng.normal(size=3) * scale), *(rng.normal(size=3) * 0.3)).matrix()


def _ut(dim: int, M: np.ndarray, cov: np.ndarray) -> UncertainTransform:
    mean = SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M)
    return UncertainTransform(mean, cov)


def _point_ut(dim: int, t: np.ndarray, var: float) -> UncertainTransform:
    D = 3 if dim == 2 else 6
    info = np.zeros((D, D))
    info[:dim, :dim] = np.eye(dim) / var
    M = np.eye(dim + 1)
    M[:dim, dim] = t
    mean = SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M)
    return UncertainTransform.from_information(mean, info)


def _random_problem(dim: int, seed: int, poses: int = 12, beacons: int = 4):
    """A noisy chain with loop closures and position-only beacons, given both to a batch
    TransformStore and as (parent, child, kind, Z, information) factors with chained initial
    values."""
    rng = np.random.default_rng(seed)
    D = 3 if dim == 2 else 6
    cov = np.diag([0.02**2] * dim + [0.01**2] * (D - dim))
    truth = [np.eye(dim + 1)]
    for _ in range(poses - 1):
        truth.append(truth[-1] @ _pose(dim, rng, 0.7))
    marks = [rng.normal(size=dim) * 2.0 for _ in range(beacons)]
    names = [f"x{i}" for i in range(poses)] + [f"b{j}" for j in range(beacons)]
    store = TransformStore(dim)
    factors = []
    init = [np.eye(dim + 1)]

    def noisy(M):
        xi = rng.multivariate_normal(np.zeros(D), cov)
        E = SE2.exp(xi).matrix() if dim == 2 else SE3.exp(xi).matrix()
        return M @ E

    for i in range(1, poses):
        Z = noisy(np.linalg.inv(truth[i - 1]) @ truth[i])
        store.add_relation(f"x{i - 1}", f"x{i}", _ut(dim, Z, cov), gate=False)
        factors.append((i - 1, i, "full", Z, np.linalg.inv(cov)))
        init.append(init[-1] @ Z)
    for i, j in [(0, poses - 1), (2, poses - 3), (1, poses // 2)]:
        Z = noisy(np.linalg.inv(truth[i]) @ truth[j])
        store.add_relation(f"x{i}", f"x{j}", _ut(dim, Z, cov), gate=False)
        factors.append((i, j, "full", Z, np.linalg.inv(cov)))
    point_init = {}
    for j, m in enumerate(marks):
        for i in (j, j + 3, poses - 1 - j):
            R, t = truth[i][:dim, :dim], truth[i][:dim, dim]
            z = R.T @ (m - t) + rng.normal(size=dim) * 0.03
            store.add_relation(f"x{i}", f"b{j}", _point_ut(dim, z, 0.03**2), gate=False)
            M = np.eye(dim + 1)
            M[:dim, dim] = z
            factors.append((i, poses + j, "point", M, np.eye(dim) / 0.03**2))
            point_init.setdefault(j, init[i][:dim, :dim] @ z + init[i][:dim, dim])
    T = np.stack(init + [np.eye(dim + 1) for _ in marks])
    for j, p in point_init.items():
        T[poses + j, :dim, dim] = p
    point = np.array([False] * poses + [True] * beacons)
    return store, SparseGraph.from_factors(T, point, factors, anchor=0), names


@pytest.mark.parametrize("dim", [2, 3])
def test_sparse_solve_equals_the_dense_batch_optimum_and_its_marginals(dim):
    store, graph, names = _random_problem(dim, seed=3)
    report = graph.solve()
    assert report.converged
    for k, name in enumerate(names):
        if graph.point[k]:
            mean, _ = store.joint_positions([name], "x0")
            np.testing.assert_allclose(graph.T[k, :dim, dim], mean[0], atol=1e-9)
        else:
            M = store.relation("x0", name).mean.matrix()
            np.testing.assert_allclose(graph.T[k], M, atol=1e-9)
    chosen = ["x3", "b1", "x9", "b3", "x0"]
    idx = [names.index(n) for n in chosen]
    mean_s, cov_s = graph.positions(idx, names.index("x5"))
    mean_d, cov_d = store.joint_positions(chosen, "x5")
    np.testing.assert_allclose(mean_s, mean_d, atol=1e-9)
    np.testing.assert_allclose(cov_s, cov_d, atol=1e-9 * np.abs(cov_d).max())


def test_covariance_blocks_follow_a_new_factorization_of_the_same_graph():
    # blocks read after one factorization, then the graph factorized again at other means:
    # the blocks are those of the new linearization (a dense inverse of its H)
    _store, graph, _names = _random_problem(2, seed=8)
    graph.solve()
    pairs = [(1, 5), (5, 1), (3, 3), (12, 2), (13, 7)]
    for a, b in pairs:
        graph.covariance_block(a, b)
    graph.T[1:, :2, 2] += np.random.default_rng(1).normal(size=(len(graph.T) - 1, 2)) * 0.3
    graph.factorize()
    Hu, _g, _c = graph.linear_system()
    H = Hu.toarray()
    cov = np.linalg.inv(H + np.triu(H, 1).T)
    for a, b in pairs:
        ra = slice(graph.offset[a], graph.offset[a] + graph.dims[a])
        rb = slice(graph.offset[b], graph.offset[b] + graph.dims[b])
        np.testing.assert_allclose(graph.covariance_block(a, b), cov[ra, rb], atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_joint_positions_of_two_full_frames_match_their_relation(dim):
    store, _graph, _names = _random_problem(dim, seed=5)
    rel = store.relation("x2", "x7")
    R = rel.mean.matrix()[:dim, :dim]
    mean, cov = store.joint_positions(["x7", "x2"], "x2")
    np.testing.assert_allclose(mean[0], rel.mean.matrix()[:dim, dim], atol=1e-12)
    np.testing.assert_allclose(mean[1], np.zeros(dim), atol=1e-12)
    # the relation's translation perturbation is in x7's axes: R C_tt R^T in x2's
    np.testing.assert_allclose(cov[:dim, :dim], R @ rel.cov[:dim, :dim] @ R.T, atol=1e-12)
    np.testing.assert_allclose(cov[dim:, :], 0.0, atol=1e-15)


def test_joint_positions_difference_of_two_beacons_is_their_relative_position():
    store, _graph, _names = _random_problem(2, seed=7)
    mean, cov = store.joint_positions(["b0", "b2"], "x4")
    mean0, cov0 = store.joint_positions(["b0", "b2"], "x0")
    d = mean[1] - mean[0]
    C = cov[2:, 2:] + cov[:2, :2] - cov[:2, 2:] - cov[2:, :2]
    # the same relative position seen from the anchor: rotated by R_04
    R = store.relation("x0", "x4").mean.matrix()[:2, :2]
    np.testing.assert_allclose(R @ d, mean0[1] - mean0[0], atol=1e-12)
    # from the anchor (zero covariance) it is the difference of the two beacons' marginals
    C0 = cov0[2:, 2:] + cov0[:2, :2] - cov0[:2, 2:] - cov0[2:, :2]
    assert np.linalg.eigvalsh(C)[0] > 0 and np.linalg.eigvalsh(C0)[0] > 0
    # correlations matter: the joint differs from independent marginals
    assert np.abs(cov[:2, 2:]).max() > 1e-3 * np.abs(cov).max()


def test_joint_positions_refuses_bad_frames_and_a_point_reference():
    store, _graph, _names = _random_problem(2, seed=9)
    store.add_relation("p", "q", _ut(2, np.eye(3), np.eye(3) * 0.01))
    with pytest.raises(UnknownFrameError):
        store.joint_positions(["x1", "nowhere"], "x0")
    with pytest.raises(NotConnectedError):
        store.joint_positions(["x1", "q"], "x0")
    with pytest.raises(ValueError, match="position-only"):
        store.joint_positions(["x1"], "b0")
    with pytest.raises(ValueError, match="sequence"):
        store.joint_positions("x1", "x0")
    mean, cov = store.joint_positions([], "x0")
    assert mean.shape == (0, 2) and cov.shape == (0, 0)


def test_sparse_solver_refuses_an_undetermined_graph():
    # pose 2 is linked only by a rank-deficient (rotation-free) relation: singular
    Z = np.eye(3)
    info_partial = np.diag([100.0, 100.0, 0.0])
    factors = [(0, 1, "full", Z, np.eye(3) * 100.0), (1, 2, "partial", Z, info_partial)]
    graph = SparseGraph.from_factors(np.stack([np.eye(3)] * 3), np.zeros(3, bool), factors)
    with pytest.raises(ValueError, match="singular"):
        graph.solve()


@pytest.mark.skipif(not (POSEGRAPHS / "sphere400.txt").exists(), reason="needs the data")
def test_sparse_solver_reads_and_solves_sphere400_to_a_stationary_point():
    g = read_isam(POSEGRAPHS / "sphere400.txt")
    blk = FactorBlock("between", g.i, g.j, g.Z, g.sqrt_info)
    graph = SparseGraph(g.initial, np.zeros(len(g.initial), bool), [blk])
    report = graph.solve()
    assert report.converged
    _H, grad, _cost = graph.linear_system()
    assert np.abs(grad).max() < 1e-6


@pytest.mark.parametrize("dim", [2, 3])
def test_chord_steps_reach_the_optimum_and_marginals_of_a_factorization_per_step(dim):
    # far initial values (a 0.4 rad twist on every pose), so that full steps come first and
    # chord steps (the last factorization reused) after; the result against one
    # factorization per step, and the kept factorization is H at the final means
    _store, graph, _names = _random_problem(dim, seed=4, poses=30)
    D = 3 if dim == 2 else 6
    rng = np.random.default_rng(2)
    twist = np.zeros((len(graph.T) - 1, D))
    twist[:, D - 1] = rng.normal(size=len(twist)) * 0.4
    T0 = graph.T.copy()
    T0[1:] = [M @ (SE2.exp(x).matrix() if dim == 2 else SE3.exp(x).matrix()) for M, x in
              zip(T0[1:], twist, strict=True)]  # fmt: skip
    graph.T = T0.copy()
    plain = SparseGraph(T0, graph.point, graph.blocks, anchor=0)
    plain.CHORD_BELOW = 0.0  # a factorization per step
    got, ref = graph.solve(), plain.solve()
    assert got.converged and ref.converged
    assert ref.factorizations == ref.iterations
    assert got.factorizations < got.iterations  # chord steps were taken
    np.testing.assert_allclose(graph.T, plain.T, atol=1e-10)
    assert graph.T_linearized is not None
    np.testing.assert_array_equal(graph.T_linearized, graph.T)
    Hu, _g, _c = graph.linear_system()
    H = Hu.toarray()
    cov = np.linalg.inv(H + np.triu(H, 1).T)
    for a, b in [(1, 5), (3, 3), (29, 2), (31, 7)]:
        ra = slice(graph.offset[a], graph.offset[a] + graph.dims[a])
        rb = slice(graph.offset[b], graph.offset[b] + graph.dims[b])
        np.testing.assert_allclose(graph.covariance_block(a, b), cov[ra, rb], atol=1e-12)
        np.testing.assert_allclose(
            graph.covariance_block(a, b), plain.covariance_block(a, b), atol=1e-9
        )


@pytest.mark.parametrize("dim", [2, 3])
def test_solve_ends_within_tolerance_of_the_optimum(dim):
    # the stopping rule (the last step, or the contraction's geometric bound on what is
    # left) against the optimum solved far tighter, for loose and tight tolerances
    _store, graph, _names = _random_problem(dim, seed=6, poses=30)
    T0 = graph.T.copy()
    T0[1:, :dim, dim] += np.random.default_rng(3).normal(size=(len(T0) - 1, dim)) * 0.3
    ref = SparseGraph(T0, graph.point, graph.blocks, anchor=0)
    assert ref.solve(tolerance=1e-14, max_iterations=200).converged
    for tol in (1e-3, 1e-5, 1e-7, 1e-9):
        g = SparseGraph(T0, graph.point, graph.blocks, anchor=0)
        assert g.solve(tolerance=tol).converged
        assert np.abs(g.T - ref.T).max() < tol


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_without_the_information_matrix_equals_the_linear_systems(dim):
    _store, graph, _names = _random_problem(dim, seed=12)
    graph.T[1:, :dim, dim] += np.random.default_rng(5).normal(size=(len(graph.T) - 1, dim)) * 0.1
    _H, grad, cost = graph.linear_system()
    got, got_cost = graph.gradient()
    np.testing.assert_allclose(got, grad, rtol=0, atol=1e-12 * np.abs(grad).max())
    assert got_cost == pytest.approx(cost, rel=1e-14)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("anchor", [0, 5])
def test_node_block_pattern_equals_the_pattern_of_every_entry(dim, anchor):
    # factors in both directions (parent after child too), point nodes, the anchor's dims
    # dropped: the same CSC pattern and slots as the pattern formed from every scalar entry
    _store, graph, _names = _random_problem(dim, seed=13)
    flipped = [
        FactorBlock(b.kind, b.ib, b.ia, b.Z, b.W) if b.kind != "point" else b for b in graph.blocks
    ]
    for blocks in (graph.blocks, flipped + graph.blocks[:1]):
        fast = SparseGraph(graph.T, graph.point, blocks, anchor=anchor)
        slow = SparseGraph(graph.T, graph.point, blocks, anchor=anchor)
        slow._node_block_pattern = lambda: False  # type: ignore[method-assign]
        fast._pattern()
        slow._pattern()
        assert fast._nnz == slow._nnz
        np.testing.assert_array_equal(fast._indptr, slow._indptr)
        np.testing.assert_array_equal(fast._indices, slow._indices)
        np.testing.assert_array_equal(fast._slot, slow._slot)


def _check_forward_unit(fac: _Factor, L: np.ndarray, column_sets: list[np.ndarray]) -> None:
    """``forward_unit`` against a dense forward substitution with ``I + L``: the same numbers
    on its rows R (to round-off), exact zeros on the other rows."""
    n = L.shape[0]
    for cols in column_sets:
        E = np.zeros((n, len(cols)))
        E[fac.pinv[cols], np.arange(len(cols))] = 1.0
        full = sla.solve_triangular(np.eye(n) + L, E, lower=True, unit_diagonal=True)
        R, Y = fac.forward_unit(cols)
        assert np.all(np.diff(R) > 0)
        assert not np.any(np.delete(full, R, axis=0))
        np.testing.assert_allclose(Y, full[R], rtol=0, atol=1e-13 * np.abs(full).max())


@pytest.mark.parametrize(
    ("width", "fill"), [(1, 1.0), (2, 1.5), (5, 2.0), (128, 2.0), (10**6, math.inf)]
)
def test_restricted_solves_equal_dense_forward_substitution_for_any_segments(
    monkeypatch, width, fill
):
    # a 3D chain of 40 poses with loop closures and beacons: long chains of the elimination
    # tree with sparse columns, cut into segments of every size (one column each up to
    # whole chains); every column alone, a node's columns, columns from far apart
    _store, graph, _names = _random_problem(3, seed=7, poses=40)
    graph.solve()
    monkeypatch.setattr(_Factor, "SEGMENT_WIDTH", width)
    monkeypatch.setattr(_Factor, "SEGMENT_FILL", fill)
    L, d, perm = graph._factor.factors()
    fac = _Factor(L, d, perm)
    n = graph.size
    sets = [np.array([c]) for c in range(n)] + [np.arange(6, 12), np.array([0, n // 2, n - 1])]
    _check_forward_unit(fac, L.toarray(), sets)
    _check_forward_unit(fac, L.toarray(), sets)  # again, with every block formed


def test_restricted_solves_hold_when_a_column_has_rows_its_successor_lacks(monkeypatch):
    # column 0 reaches row 3, column 1 (its parent) does not: a segment's rows below are then
    # the union of its columns' rows, not its last column's
    monkeypatch.setattr(_Factor, "SEGMENT_WIDTH", 2)
    dense = np.zeros((4, 4))
    dense[1, 0], dense[3, 0], dense[2, 1], dense[3, 2] = 0.5, -0.25, 0.75, 0.4
    L = sp.csc_matrix(dense)
    fac = _Factor(L, np.ones(4), np.array([2, 0, 3, 1]))
    _check_forward_unit(fac, dense, [np.array([c]) for c in range(4)] + [np.arange(4)])
