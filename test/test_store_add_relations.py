"""``add_relations``: the loop of ``add_relation`` over its items, in one call.

Both stores (dense and sparse), 2D and 3D: the same results (accepted, kind, gate distance)
and the same store afterwards (every relation and joint position bit for bit), with per-item
source / stamp / gate and defaults for the rest; a refused item raises the error
``add_relation`` raises, naming its index, with the items before it added.
"""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.errors import UnknownFrameError
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform


def _pose(dim, rng, scale):
    if dim == 2:
        return SE2(*rng.normal(0.0, scale, 3))
    return SE3.exp(rng.normal(0.0, scale, 6))


def _items(dim, seed=4):
    """A chain (odometry), loop closures (one an outlier), position-only beacons (in
    information form), one relation in information form with a full-rank information,
    per-item options on some."""
    rng = np.random.default_rng(seed)
    D = 3 if dim == 2 else 6
    cov = np.diag([0.03**2] * dim + [0.01**2] * (D - dim))
    out: list[tuple] = []
    for i in range(1, 12):
        out.append(
            (f"x{i - 1}", f"x{i}", UncertainTransform(_pose(dim, rng, 0.5), cov), "odometry")
        )
        if i % 3 == 0:
            info = np.zeros((D, D))
            info[:dim, :dim] = np.eye(dim) / 0.05**2
            M = np.eye(dim + 1)
            M[:dim, dim] = rng.normal(0.0, 2.0, dim)
            mean = SE2.from_matrix(M) if dim == 2 else SE3.from_matrix(M)
            out.append((f"x{i}", f"b{i % 2}", UncertainTransform.from_information(mean, info)))
    store = SparseTransformStore(dim)
    for it in out:
        store.add_relation(*it[:3])
    for j, i in ((0, 5), (2, 9), (4, 11)):
        mean = store.relation(f"x{j}", f"x{i}").mean
        noisy = mean @ _pose(dim, rng, 0.01)
        out.append((f"x{j}", f"x{i}", UncertainTransform(noisy, cov), None, 1.5 * i))
    far = store.relation("x1", "x10").mean @ _pose(dim, rng, 2.0)
    out.append(("x1", "x10", UncertainTransform(far, cov)))  # an outlier: rejected
    out.append(("x3", "x8", UncertainTransform(far, cov), None, None, False))  # not gated
    info = np.linalg.inv(cov)
    rel = UncertainTransform.from_information(store.relation("x2", "x7").mean, info)
    out.append(("x2", "x7", rel))
    return out


def _same_store(a, b, dim):
    assert a.frames() == b.frames()
    for f in a.frames()[1:]:
        ra, rb = a.relation("x0", f), b.relation("x0", f)
        assert np.array_equal(ra.mean.matrix(), rb.mean.matrix())
        if ra.is_partial:
            assert np.array_equal(ra.information, rb.information)
        else:
            assert np.array_equal(ra.cov, rb.cov)
    ma, ca = a.joint_positions(["b0", "x4", "b1"], "x2")
    mb, cb = b.joint_positions(["b0", "x4", "b1"], "x2")
    assert np.array_equal(ma, mb) and np.array_equal(ca, cb)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("cls", [TransformStore, SparseTransformStore])
def test_add_relations_is_the_loop_of_add_relation(cls, dim):
    items = _items(dim)
    looped, bulk = cls(dim), cls(dim)
    expected = []
    for it in items:
        opts = list(it[3:]) + [None, None, None][len(it) - 3 :]
        expected.append(looped.add_relation(*it[:3], source=opts[0], stamp=opts[1], gate=opts[2]))
    got = bulk.add_relations(items)
    assert len(got) == len(expected)
    for r, e in zip(got, expected, strict=True):
        assert (r.accepted, r.kind, r.reason, r.dof) == (e.accepted, e.kind, e.reason, e.dof)
        assert r.distance2 == e.distance2 or (
            r.distance2 != r.distance2 and e.distance2 != e.distance2
        )
    assert got[-3].kind == "rejected" and got[-2].kind == "update"  # gated / not gated
    _same_store(looped, bulk, dim)


def test_add_relations_defaults_apply_to_items_without_their_own():
    items = [it[:3] for it in _items(2)]
    items[4] = (*items[4], "camera", 9.0)
    looped, bulk = SparseTransformStore(2), SparseTransformStore(2)
    for k, it in enumerate(items):
        src, stamp = ("camera", 9.0) if k == 4 else ("lidar", 2.0)
        looped.add_relation(*it[:3], source=src, stamp=stamp, gate=False)
    bulk.add_relations(items, source="lidar", stamp=2.0, gate=False)
    fl = {f.fid: (f.source, f.stamp) for f in looped._factors.values()}
    fb = {f.fid: (f.source, f.stamp) for f in bulk._factors.values()}
    assert fl == fb and set(fb.values()) == {("lidar", 2.0), ("camera", 9.0)}
    _same_store(looped, bulk, 2)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_refused_item_names_its_index_and_the_items_before_it_stay(dim):
    items = _items(dim)[:5]
    bad = list(items)
    bad.insert(3, ("x0", "x0", items[0][2]))
    store = SparseTransformStore(dim)
    with pytest.raises(ValueError, match=r"relations\[3\]: child: a relation of frame 'x0' to"):
        store.add_relations(bad)
    ref = SparseTransformStore(dim)
    ref.add_relations(items[:3])
    assert store.frames() == ref.frames()
    assert len(store._factors) == len(ref._factors)
    with pytest.raises(ValueError, match=r"relations\[1\]: expected a tuple"):
        SparseTransformStore(dim).add_relations([items[0], ("x1", "x2")])
    with pytest.raises(ValueError, match=r"relations\[0\]: relation: expected an Uncertain"):
        SparseTransformStore(dim).add_relations([("x1", "x2", "not a relation")])
    other = SE3.exp(np.zeros(6)) if dim == 2 else SE2(0.0, 0.0, 0.0)
    rel = UncertainTransform(other, np.eye(6 if dim == 2 else 3) * 0.01)
    with pytest.raises(ValueError, match=r"relations\[1\]: relation: an SE"):
        SparseTransformStore(dim).add_relations([items[0], ("x1", "x2", rel)])


def test_add_relations_raises_the_error_classes_of_add_relation():
    store = SparseTransformStore(2)
    store.add_relations([("a", "b", UncertainTransform(SE2(1.0, 0.0, 0.0), np.eye(3) * 0.01))])
    with pytest.raises(UnknownFrameError):
        store.relation("a", "zz")
    with pytest.raises(ValueError, match=r"relations\[0\]: source: must be a string"):
        store.add_relations([("a", "c", UncertainTransform(SE2(0.0, 0.0, 0.0), np.eye(3)), 5)])
    assert store.frames() == ["a", "b"]
