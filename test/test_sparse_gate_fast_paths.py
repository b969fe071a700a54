"""The batch store's per-relation fast paths equal the general code they shortcut.

``SparseTransformStore.add_relation`` parses the relation, and for a relation between two
connected frames gates its innovation against the map. The shortcuts: the SE(3) parser for a
covariance that is clearly full rank (``store_conversions.parse_se3``), the single-element
group kernels (``Group.between1``, ``relative_adjoint1``, ``inverse_adjoint1``), the gate's
innovation in the relation's own units (``SparseComponent.innovation``: ``r^T (J P J^T +
Sigma)^-1 r`` instead of the whitened ``y^T (H P H^T + I)^-1 y``) and the stacked whitening
of a solve's factors. Each must give what the general code gives (bit for bit where the
arithmetic is the same, to round-off where its order changes), and fall back to it where
the general code would decide something else.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping import pose_graph as pg
from orasis_uncertainty.mapping.factors import whitening
from orasis_uncertainty.mapping.group import Group
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore, _whiten_stacked
from orasis_uncertainty.mapping.store_conversions import parse_relation, parse_se3
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform


def _spd(rng, n, scale=1.0):
    A = rng.normal(0.0, scale, (n, n))
    return A @ A.T + 0.5 * scale**2 * np.eye(n)


@pytest.mark.parametrize("dim", [2, 3])
def test_single_element_kernels_equal_their_composition(dim):
    g = Group(dim)
    rng = np.random.default_rng(3)
    for scale in (1e-9, 0.1, 1.0, 3.0):
        for _ in range(20):
            Ta, Tb, Z = (g.exp1(rng.normal(0.0, scale, g.dof)) for _ in range(3))
            np.testing.assert_allclose(
                g.relative_adjoint1(Ta, Tb), g.adjoint1(g.inv1(Ta) @ Tb), rtol=0, atol=1e-13
            )
            np.testing.assert_allclose(
                g.inverse_adjoint1(Ta), g.adjoint1(g.inv1(Ta)), rtol=0, atol=1e-13
            )
            r, Ja, Jb = g.between1(Ta, Tb, Z)
            Tab = g.inv1(Ta) @ Tb
            r0 = g.log1(g.inv1(Z) @ Tab)
            J0 = g.jr_inv1(r0)
            np.testing.assert_allclose(r, r0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(Jb, J0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(Ja, -(J0 @ g.adjoint1(g.inv1(Tab))), rtol=0, atol=1e-12)


def _same_parse(fast, general):
    assert fast[0] == general[0] == 3 and fast[2] == general[2]
    assert np.array_equal(fast[1], general[1])  # the same arithmetic: bit for bit
    assert np.array_equal(fast[3], general[3])
    assert fast[4] is general[4]  # the relation's own covariance, or None for both


def test_se3_parser_fast_path_equals_the_general_parser():
    """Well-conditioned covariances (clearly full rank), ill-conditioned ones (eigenvalue
    ratio 1e-3 .. 1e-14: full without a covariance, or partial): the same results."""
    rng = np.random.default_rng(8)
    kinds = []
    for scale in (1e-4, 1.0, 1e3):
        for ratio in (1.0, 1e-3, 1e-8, 1e-14):
            for _ in range(4):
                B = rng.normal(0.0, 0.1, (6, 6))
                cov = np.diag(rng.uniform(0.5, 2.0, 6)) + B @ B.T
                w, U = np.linalg.eigh(cov)
                w[0] = w[-1] * ratio if ratio < 1.0 else w[0]
                cov = scale * (U * w) @ U.T
                rel = UncertainTransform(SE3.exp(rng.normal(0, 1, 6)), 0.5 * (cov + cov.T))
                fast = parse_se3(rel)
                general = parse_relation(rel, "relation", 3, fast=False)
                assert fast is not None
                _same_parse(fast, general)
                _same_parse(parse_relation(rel, "relation", 3), general)
                kinds.append((fast[2], fast[4] is not None))
    assert {("full", True), ("full", False), ("partial", False)} <= set(kinds)


@pytest.mark.parametrize(
    "rel",
    [
        # (almost) no rotation information in a covariance: position-only
        UncertainTransform(SE3.exp(np.full(6, 0.2)), np.diag([1.0] * 3 + [1e13] * 3)),
        # information form (position-only)
        UncertainTransform.from_information(
            SE3.exp(np.full(6, 0.2)), np.diag([1.0, 2.0, 3.0, 0.0, 0.0, 0.0])
        ),
        # a singular covariance
        UncertainTransform(SE3.exp(np.full(6, 0.2)), np.diag([1.0] * 5 + [0.0])),
    ],
)
def test_se3_parser_fast_path_leaves_the_other_cases_to_the_general_parser(rel):
    assert parse_se3(rel) is None
    try:
        general = parse_relation(rel, "relation", 3, fast=False)
    except ValueError as exc:
        with pytest.raises(ValueError, match=str(exc).split(":")[0]):
            parse_relation(rel, "relation", 3)
        return
    got = parse_relation(rel, "relation", 3)
    assert got[2] == general[2] and np.array_equal(got[3], general[3])


def test_se3_parser_fast_path_refuses_a_2d_store():
    rel = UncertainTransform(SE3.exp(np.full(6, 0.2)), np.eye(6))
    with pytest.raises(ValueError, match="SE\\(3\\) relation cannot enter an SE\\(2\\) store"):
        parse_relation(rel, "relation", 2)


def _whitened_innovation(comp, f, sa, sb):
    """The general form: whitened residual and Jacobians against ``joint_cov``."""
    y, Ha, Hb = comp._terms(f, sa, sb, comp.mean(sa), comp.mean(sb))
    H = np.hstack([Ha, Hb])
    S = H @ comp.joint_cov([sa, sb]) @ H.T + np.eye(f.rank)
    return float(y @ np.linalg.solve(S, y))


def _ut(dim, rng, scale):
    D = 3 if dim == 2 else 6
    cov = np.diag([0.05**2] * dim + [0.02**2] * (D - dim))
    if dim == 2:
        return UncertainTransform(SE2(*rng.normal(0, scale, 3)), cov)
    return UncertainTransform(SE3.exp(rng.normal(0, scale, 6)), cov)


def _point(dim, rng):
    D = 3 if dim == 2 else 6
    info = np.zeros((D, D))
    info[:dim, :dim] = np.linalg.inv(0.01 * _spd(rng, dim))
    t = rng.normal(0, 2, dim)
    M = np.eye(dim + 1)
    M[:dim, dim] = t
    mean = SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M)
    return UncertainTransform.from_information(mean, info)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_gate_innovation_equals_the_whitened_form_on_tree_and_solved_frames(dim):
    """A chain with beacons, loop closures between tree frames, frames hanging from solved
    ones (a query solves between additions), full, information-form (partial) and
    position-only relations: every gate distance as the whitened formula gives it."""
    rng = np.random.default_rng(21 + dim)
    store = SparseTransformStore(dim)
    seen = []

    def check(parent, child, rel):
        na, nb = store._names[parent], store._names[child]
        comp = store._sparse(na)
        _dim, Z, kind, info, cov = store._parse_relation_cov(rel, "relation")
        f = pg.Factor(fid=-1, parent=na, child=nb, kind=kind, Z=Z, info=info, cov=cov)
        sa, sb = comp.slot[na], comp.slot[nb]
        d2, dof = comp.innovation(f, sa, sb)
        ref = _whitened_innovation(comp, f, sa, sb)
        assert dof == f.rank
        assert d2 == pytest.approx(ref, rel=1e-9, abs=1e-12)
        seen.append(kind)

    D = 3 if dim == 2 else 6
    for i in range(1, 16):
        store.add_relation(f"x{i - 1}", f"x{i}", _ut(dim, rng, 0.5))
        if i % 3 == 0:
            store.add_relation(f"x{i}", f"b{i}", _point(dim, rng))
        if i == 8:
            store.relation("x0", "x4")  # solve: later frames hang from solved ones
        if i >= 3:
            check(f"x{i - 3}", f"x{i}", _ut(dim, rng, 0.5))
            partial = np.diag([1e3, 0.0] + [1e3] * (D - 2))  # y not measured
            rel = UncertainTransform.from_information(_ut(dim, rng, 0.5).mean, partial)
            check(f"x{i - 2}", f"x{i}", rel)
        if i >= 6 and i % 3 == 0:
            check(f"x{i - 4}", f"b{i - 3}", _point(dim, rng))
            check(f"x{i}", f"b{i - 3}", _point(dim, rng))
        if i % 4 == 0:
            store.add_relation(f"x{i - 4}", f"x{i}", _ut(dim, rng, 0.5), gate=False)
    assert {"full", "partial", "point"} <= set(seen)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_gate_innovation_on_a_branching_tree_before_any_solve(dim):
    """A tree never solved (frames entered as children and as parents of known ones, loop
    closures kept for the solve): every ordered pair of frames (the anchor, ancestors either
    way, siblings, cousins) gives the gate distance of a full relation as the whitened
    formula does."""
    rng = np.random.default_rng(5 + dim)
    store = SparseTransformStore(dim)
    store.add_relation("x0", "x1", _ut(dim, rng, 0.5))
    n = 12
    for i in range(2, n):
        known = f"x{int(rng.integers(0, i))}"
        if i % 3 == 0:
            store.add_relation(f"x{i}", known, _ut(dim, rng, 0.5))
        else:
            store.add_relation(known, f"x{i}", _ut(dim, rng, 0.5))
        if i % 4 == 0:
            store.add_relation(f"x{i - 2}", f"x{i}", _ut(dim, rng, 0.5), gate=False)
    comp = store._sparse(store._names["x0"])
    assert comp.graph is None
    kinds = set()
    for a in range(n):
        for b in range(n):
            if a == b:
                continue
            na, nb = store._names[f"x{a}"], store._names[f"x{b}"]
            _dim, Z, kind, info, cov = store._parse_relation_cov(_ut(dim, rng, 0.5), "relation")
            f = pg.Factor(fid=-1, parent=na, child=nb, kind=kind, Z=Z, info=info, cov=cov)
            sa, sb = comp.slot[na], comp.slot[nb]
            d2, dof = comp.innovation(f, sa, sb)
            assert dof == f.rank
            assert d2 == pytest.approx(_whitened_innovation(comp, f, sa, sb), rel=1e-9)
            c = comp._lca(sa, sb)
            kinds.add("anchor" if c == 0 else "a" if c == sa else "b" if c == sb else "other")
    assert kinds == {"anchor", "a", "b", "other"}


def test_stacked_whitening_equals_the_per_factor_whitening():
    rng = np.random.default_rng(2)
    factors = []
    for k in range(12):
        n = 6 if k % 3 else 3
        cov = 1e-3 * _spd(rng, n)
        L = np.linalg.cholesky(cov)
        Li = np.linalg.inv(L)
        info = Li.T @ Li
        factors.append(
            pg.Factor(fid=k, parent=0, child=1, kind="full", Z=np.eye(4), info=info, cov=cov)
        )
    info_only = pg.Factor(fid=99, parent=0, child=1, kind="full", Z=np.eye(4), info=np.eye(6))
    _whiten_stacked([*factors, info_only])
    assert info_only._W is None  # no covariance: left to Factor.W
    for f in factors:
        assert f._W is not None
        assert np.array_equal(f._W, whitening(f.info))


def test_an_anisotropic_covariance_is_clearly_full_rank_by_the_norm_bound():
    """sphere400's relations: eigenvalue ratio 1e-2, beyond the determinant bound's reach
    (det / rowsum^6 = 6e-8); the norm bound 1 / (|info|_inf |cov|_inf) = 1e-2 decides."""
    from orasis_uncertainty.mapping.store_conversions import clearly_full_rank

    cov = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1.6e-3])
    info = np.linalg.inv(cov)
    assert not clearly_full_rank(info)
    assert clearly_full_rank(info, cov)
    assert not clearly_full_rank(np.diag([1.0] * 5 + [1e-7]), np.diag([1.0] * 5 + [1e7]))
    rel = UncertainTransform(SE3.exp(np.full(6, 0.3)), cov)
    fast = parse_se3(rel)
    assert fast is not None and fast[2] == "full" and fast[4] is rel._cov
    _same_parse(fast, parse_relation(rel, "relation", 3, fast=False))
