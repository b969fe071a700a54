"""compound_chain / compound_prefixes against sequential UncertainTransform.compound."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.uncertainty.chain import (
    chain_first_order,
    compound_chain,
    compound_prefixes,
)
from orasis_uncertainty.uncertainty.uncertain_transform import (
    UncertainTransform,
    UncertainTransformBatch,
)


def _random_cov(rng, d, scale):
    A = rng.standard_normal((d, d)) * scale
    return A @ A.T + 1e-6 * np.eye(d)


def _se2_chain(rng, n):
    return [
        UncertainTransform(
            SE2(*rng.normal([1.0, 0.0, 0.0], [0.5, 0.5, 0.6])), _random_cov(rng, 3, 0.1)
        )
        for _ in range(n)
    ]


def _se3_chain(rng, n):
    out = []
    for _ in range(n):
        R = so3.exp(rng.normal(0.0, 0.5, 3))
        out.append(
            UncertainTransform(
                SE3.from_rotation_translation(R, rng.normal(0.0, 1.0, 3)), _random_cov(rng, 6, 0.1)
            )
        )
    return out


def _sequential(rel, method="first_order"):
    out = [rel[0]]
    for r in rel[1:]:
        out.append(out[-1].compound(r, method=method))
    return out


def _close(a: UncertainTransform, b: UncertainTransform, rtol=1e-10):
    A, B = a.mean.matrix(), b.mean.matrix()
    np.testing.assert_allclose(A, B, rtol=rtol, atol=rtol * max(1.0, np.abs(B).max()))
    np.testing.assert_allclose(a.cov, b.cov, rtol=rtol, atol=rtol * np.abs(b.cov).max())


@pytest.mark.parametrize("make", [_se2_chain, _se3_chain], ids=["SE2", "SE3"])
@pytest.mark.parametrize("n", [1, 2, 7, 33])
def test_first_order_chain_and_prefixes_equal_sequential_compound(make, n):
    rel = make(np.random.default_rng(n), n)
    seq = _sequential(rel)
    _close(compound_chain(rel, method="first_order"), seq[-1])
    pre = compound_prefixes(rel, method="first_order")
    assert isinstance(pre, UncertainTransformBatch)
    assert len(pre) == n
    for k in range(n):
        _close(pre[k], seq[k])


def test_batch_inputs_and_raw_arrays_with_leading_chain_dims():
    rng = np.random.default_rng(3)
    chains = [_se2_chain(rng, 9) for _ in range(4)]
    means = np.array([[r.mean.to_array() for r in c] for c in chains])  # (4, 9, 3)
    covs = np.array([[r.cov for r in c] for c in chains])  # (4, 9, 3, 3)
    m_all, c_all = compound_prefixes((means, covs), method="first_order")
    assert m_all.shape == (4, 9, 3)
    assert c_all.shape == (4, 9, 3, 3)
    m_end, c_end = compound_chain((means, covs), method="first_order")
    for b, c in enumerate(chains):
        seq = _sequential(c)
        for k in range(9):
            np.testing.assert_allclose(m_all[b, k], seq[k].mean.to_array(), atol=1e-12)
            np.testing.assert_allclose(c_all[b, k], seq[k].cov, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(m_end[b], seq[-1].mean.to_array(), atol=1e-12)
        np.testing.assert_allclose(c_end[b], seq[-1].cov, rtol=1e-10, atol=1e-12)
        batch = compound_chain((SE2Batch.from_list([r.mean for r in c]), covs[b]), "first_order")
        _close(batch, seq[-1])
        utb = UncertainTransformBatch.from_list(c)
        _close(compound_chain(utb, method="first_order"), seq[-1])
        _close(compound_prefixes(utb, method="first_order")[4], seq[4])


def test_se3_raw_homogeneous_arrays_and_batches():
    rng = np.random.default_rng(4)
    chains = [_se3_chain(rng, 6) for _ in range(3)]
    M = np.array([[r.mean.matrix() for r in c] for c in chains])  # (3, 6, 4, 4)
    covs = np.array([[r.cov for r in c] for c in chains])
    m_all, c_all = compound_prefixes((M, covs), method="first_order")
    assert m_all.shape == (3, 6, 4, 4)
    for b, c in enumerate(chains):
        seq = _sequential(c)
        for k in range(6):
            np.testing.assert_allclose(m_all[b, k], seq[k].mean.matrix(), atol=1e-12)
            np.testing.assert_allclose(c_all[b, k], seq[k].cov, rtol=1e-10, atol=1e-12)
        batch = SE3Batch.from_list([r.mean for r in c])
        _close(compound_chain((batch, covs[b]), method="first_order"), seq[-1])


@pytest.mark.parametrize("make", [_se2_chain, _se3_chain], ids=["SE2", "SE3"])
def test_other_methods_prefixes_are_sequential_and_chain_is_a_tree_of_compounds(make):
    rel = make(np.random.default_rng(5), 5)
    pre = compound_prefixes(rel, method="fourth_order")
    for got, want in zip(pre.to_list(), _sequential(rel, "fourth_order"), strict=True):
        _close(got, want, rtol=1e-12)
    tree = ((rel[0] @ rel[1]) @ (rel[2] @ rel[3])) @ rel[4]  # default method, as `@`
    _close(compound_chain(rel), tree, rtol=1e-12)


def test_chain_with_a_partial_relation_is_compounded_sequentially():
    rng = np.random.default_rng(6)
    rel = _se2_chain(rng, 4)
    info = np.diag([4.0, 4.0, 0.0])  # a position-only relation: heading unknown
    rel[2] = UncertainTransform.from_information(SE2(1.0, 0.5, 0.3), info)
    got = compound_chain(rel, method="first_order")
    want = functools.reduce(lambda a, b: a.compound(b, method="first_order"), rel)
    assert got.is_partial
    assert want.is_partial
    np.testing.assert_allclose(got.information, want.information, rtol=1e-10, atol=1e-12)
    pre = compound_prefixes(rel, method="first_order")  # a list: partial prefixes have no cov
    assert [p.is_partial for p in pre] == [False, False, True, True]
    np.testing.assert_allclose(
        pre[1].cov, rel[0].compound(rel[1], method="first_order").cov, rtol=1e-12
    )


def test_first_order_chain_matches_smith_cheeseman_chain_first_order():
    # Identical increments given in the parent convention; first order both ways.
    mean = np.array([1.0, 0.2, 0.15])
    C = np.array([[0.01, 0.002, 0.003], [0.002, 0.02, -0.004], [0.003, -0.004, 0.04]])
    n = 40
    inc = UncertainTransform.from_parent_cov(SE2(*mean), C)
    got = compound_chain([inc] * n, method="first_order")
    np.testing.assert_allclose(got.parent_cov(), chain_first_order(mean, C, n), rtol=1e-9)


def test_long_prefix_scan_equals_the_chain_and_sequential_compounding():
    # 1e5 steps: the scan's round-off stays at the chain's (its speed is bench_chain.py's)
    rng = np.random.default_rng(7)
    n = 100_000
    means = np.column_stack([np.ones(n), rng.normal(0, 0.1, n), rng.normal(0, 0.05, n)])
    covs = np.broadcast_to(np.diag([1e-4, 1e-4, 1e-4]), (n, 3, 3)).copy()
    m_all, c_all = compound_prefixes((means, covs), method="first_order")
    m_end, c_end = compound_chain((means, covs), method="first_order")
    np.testing.assert_allclose(m_all[-1], m_end, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(c_all[-1], c_end, rtol=1e-9)
    head = zip(means[:2000], covs[:2000], strict=True)
    seq = _sequential([UncertainTransform(SE2(*m), c) for m, c in head])
    np.testing.assert_allclose(c_all[1999], seq[-1].cov, rtol=1e-9)


@pytest.mark.parametrize(
    ("relations", "method", "match"),
    [
        ([], "first_order", "empty"),
        ([UncertainTransform(SE2(1, 0, 0), np.eye(3)), "x"], "first_order", r"relations\[1\]"),
        (
            [UncertainTransform(SE2(1, 0, 0), np.eye(3)), UncertainTransform(SE3(), np.eye(6))],
            "first_order",
            "mixes",
        ),
        ((np.zeros((4, 3)), np.zeros((3, 3, 3))), "first_order", "covs"),
        ((np.zeros((4, 5)), np.zeros((4, 3, 3))), "first_order", "means"),
        ((np.zeros((2, 4, 3)), np.zeros((2, 4, 3, 3))), "fourth_order", "method"),
        ((np.zeros((4, 3)), -np.ones((4, 3, 3))), "first_order", "covs"),
        ((np.tile(np.diag([2.0, 1, 1, 1]), (3, 1, 1)), np.zeros((3, 6, 6))), "first_order", "rot"),
        ((np.tile(2 * np.eye(4), (3, 1, 1)), np.zeros((3, 6, 6))), "first_order", "last rows"),
        ([UncertainTransform(SE2(1, 0, 0), np.eye(3))], "seventh_order", "method"),
    ],
)
def test_bad_chains_raise_value_error_naming_the_problem(relations, method, match):
    with pytest.raises(ValueError, match=match):
        compound_chain(relations, method=method)


@pytest.mark.parametrize("make", [_se2_chain, _se3_chain], ids=["SE2", "SE3"])
@pytest.mark.parametrize("n", [64, 150])
def test_blocked_prefix_scan_with_padding_equals_sequential_compound(make, n):
    # n >= 64 takes the O(n)-work blocked scan; 150 is not a multiple of its block size.
    rel = make(np.random.default_rng(100 + n), n)
    seq = _sequential(rel)
    pre = compound_prefixes(rel, method="first_order")
    for k in (0, 1, 11, 12, 13, n // 2, n - 2, n - 1):
        _close(pre[k], seq[k], rtol=1e-9)
