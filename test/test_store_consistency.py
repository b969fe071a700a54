"""Monte Carlo consistency of TransformStore.relation on graphs with loops, with ground truth.

Each trial draws true frames, measures every edge of the graph as Z = D_true Exp(-nu),
nu ~ N(0, C) (so that D_true = Z Exp(nu): the store's right-perturbation model), builds a
store and evaluates NEES = Log(mean^-1 D_true)^T cov^-1 Log(mean^-1 D_true) for one query.
Over N independent trials a consistent estimator's mean NEES lies in the chi-square 95 %
band (statistics.nees_band, Bar-Shalom, Li & Kirubarajan 2001, Sec. 5.4). The
independence-assuming baseline (compound every simple path, merge the paths as if
independent) is run on the same trials and must fall above the band: it counts shared
relations more than once. Seeds are fixed; the sample counts are in the parameters.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.pose_graph import Group
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.statistics import nees_band
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform


def _pose(dim, T):
    return SE2.from_matrix(T) if dim == 2 else SE3.from_matrix(T)


def _random_truth(g, rng, n):
    poses = [np.eye(g.n)]
    for _ in range(n - 1):
        xi = np.zeros(g.dof)
        xi[: g.dim] = rng.uniform(-3, 3, g.dim)
        xi[g.dim :] = rng.normal(0, 1.0, g.rot_dof)
        poses.append(g.exp(xi))
    return poses


def _random_cov(g, rng):
    st = rng.uniform(0.04, 0.12, g.dim)
    sr = rng.uniform(0.01, 0.04, g.rot_dof)
    A = np.diag(np.r_[st, sr])
    Q, _ = np.linalg.qr(rng.normal(size=(g.dof, g.dof)))
    return A @ (0.7 * np.eye(g.dof) + 0.3 * Q) @ (0.7 * np.eye(g.dof) + 0.3 * Q).T @ A


def _measure(g, rng, truth, edges, covs):
    out = []
    for (a, b), C in zip(edges, covs, strict=True):
        nu = np.linalg.cholesky(C) @ rng.normal(size=g.dof)
        Z = g.inv(truth[a]) @ truth[b] @ g.exp(-nu)
        out.append(UncertainTransform(_pose(g.dim, Z), C))
    return out


def _simple_paths(edges, a, b):
    adj: dict[int, list[tuple[int, int, bool]]] = {}
    for k, (u, v) in enumerate(edges):
        adj.setdefault(u, []).append((v, k, True))
        adj.setdefault(v, []).append((u, k, False))
    paths = []

    def walk(node, seen, path):
        if node == b:
            paths.append(list(path))
            return
        for nxt, k, fwd in adj.get(node, []):
            if nxt not in seen:
                seen.add(nxt)
                path.append((k, fwd))
                walk(nxt, seen, path)
                path.pop()
                seen.discard(nxt)

    walk(a, {a}, [])
    return paths


def baseline_independent(edges, rels, a, b):
    """Compound each simple path a -> b (first order), merge all paths as independent."""
    est = None
    for path in _simple_paths(edges, a, b):
        acc = None
        for k, fwd in path:
            step = rels[k] if fwd else rels[k].inverse()
            acc = step if acc is None else acc.compound(step, method="first_order")
        est = acc if est is None else est.merge(acc)
    return est


def _nees(rel, g, truth, a, b):
    true_ab = _pose(g.dim, g.inv(truth[a]) @ truth[b])
    return rel.mahalanobis(true_ab, squared=True)


def _random_loopy_graph(rng, n, extra):
    edges = []
    for i in range(1, n):
        p = int(rng.integers(0, i))
        edges.append((p, i) if rng.random() < 0.5 else (i, p))
    pairs = {frozenset(e) for e in edges}
    while len(edges) < n - 1 + extra:
        u, v = (int(x) for x in rng.choice(n, 2, replace=False))
        if frozenset((u, v)) not in pairs:
            pairs.add(frozenset((u, v)))
            edges.append((u, v))
    return edges


@pytest.mark.slow
@pytest.mark.parametrize("dim", [2, 3])
def test_mean_nees_of_relation_on_random_loopy_graphs_is_in_the_95_band(dim):
    trials, n, extra = 500, 6, 4
    g = Group(dim)
    rng = np.random.default_rng(20261214 + dim)
    store_nees, base_nees = [], []
    for _ in range(trials):
        edges = _random_loopy_graph(rng, n, extra)
        truth = _random_truth(g, rng, n)
        covs = [_random_cov(g, rng) for _ in edges]
        rels = _measure(g, rng, truth, edges, covs)
        store = TransformStore(dim)
        for (u, v), r in zip(edges, rels, strict=True):
            store.add_relation(f"f{u}", f"f{v}", r, gate=False)
        a, b = 0, n - 1
        store_nees.append(_nees(store.relation(f"f{a}", f"f{b}"), g, truth, a, b))
        base_nees.append(_nees(baseline_independent(edges, rels, a, b), g, truth, a, b))
    lo, hi = nees_band(g.dof, trials)
    mean_store, mean_base = float(np.mean(store_nees)), float(np.mean(base_nees))
    assert lo <= mean_store <= hi, (mean_store, lo, hi)
    assert mean_base > hi, (mean_base, hi)


def _robot_chain_trial(g, rng, store_kwargs):
    """O1 -> O2 -> O3 (odometry), each pose observes beacons B1 and B2: not series-parallel."""
    names = ["O1", "O2", "O3", "B1", "B2"]
    truth = [np.eye(g.n)]
    for _ in range(2):
        step = np.zeros(g.dof)
        step[0] = 1.0
        step[g.dim :] = rng.normal(0, 0.2, g.rot_dof)
        truth.append(truth[-1] @ g.exp(step))
    for y in (2.0, -2.0):
        xi = np.zeros(g.dof)
        xi[0], xi[1] = 1.0 + rng.normal(0, 0.5), y
        xi[g.dim :] = rng.normal(0, 1.0, g.rot_dof)
        truth.append(g.exp(xi))
    odo = np.diag([0.02**2] * g.dim + [0.03**2] * g.rot_dof)
    obs = np.diag([0.1**2] * g.dim + [0.02**2] * g.rot_dof)
    edges = [(0, 1), (1, 2)] + [(o, bcn) for o in (0, 1, 2) for bcn in (3, 4)]
    covs = [odo, odo] + [obs] * 6
    rels = _measure(g, rng, truth, edges, covs)
    store = TransformStore(g.dim, **store_kwargs)
    for (u, v), r in zip(edges, rels, strict=True):
        store.add_relation(names[u], names[v], r, gate=False)
    return store, truth, edges, rels


@pytest.mark.slow
@pytest.mark.parametrize("dim", [2, 3])
def test_robot_chain_observing_two_beacons_relation_b1_b2_is_consistent(dim):
    trials = 300
    g = Group(dim)
    rng = np.random.default_rng(7 + dim)
    nees_batch, nees_filter, nees_base = [], [], []
    for _ in range(trials):
        state = rng.bit_generator.state
        store, truth, edges, rels = _robot_chain_trial(g, rng, {})
        nees_batch.append(_nees(store.relation("B1", "B2"), g, truth, 3, 4))
        nees_base.append(_nees(baseline_independent(edges, rels, 3, 4), g, truth, 3, 4))
        rng.bit_generator.state = state  # same draws, filter mode (EKF, no batch solve)
        store_f, *_ = _robot_chain_trial(g, rng, {"auto_solve": False})
        nees_filter.append(_nees(store_f.relation("B1", "B2"), g, truth, 3, 4))
    lo, hi = nees_band(g.dof, trials)
    assert lo <= np.mean(nees_batch) <= hi, (np.mean(nees_batch), lo, hi)
    assert lo <= np.mean(nees_filter) <= hi, (np.mean(nees_filter), lo, hi)
    # compounding each of the paths B1 -> Oi -> ... -> B2 and merging them as independent
    # is overconfident: the paths share the observations
    assert np.mean(nees_base) > hi, (np.mean(nees_base), hi)
