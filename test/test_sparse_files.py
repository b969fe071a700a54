"""Map files of the sparse store: ``SparseTransformStore.save`` / ``load`` and ``state`` /
``from_state`` give back a store that answers and goes on bit for bit as the saved one
(batch and incremental modes, 2D and 3D, point frames, marginalized priors); a damaged or
other-kind file is refused naming the defect and left unchanged; a failed save changes
neither the store nor the previous file; a save forms nothing dense over the map."""

from __future__ import annotations

import sqlite3
import tracemalloc

import numpy as np
import pytest
from map_file_helpers import assert_refused_unchanged
from test_sparse_store import _events, _point, _ut

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping import persistence
from orasis_uncertainty.mapping.persistence import load_store, states_equal, store_state
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.mapping.store import TransformStore


def _same_answers(a: SparseTransformStore, b: SparseTransformStore) -> None:
    """Bitwise the same relations and joint positions, for every frame from two bases."""
    frames = a.frames()
    assert b.frames() == frames
    bases = [f for f in frames if not a.is_point(f)][:3:2]
    for base in bases:
        for f in frames:
            if f == base:
                continue
            r, s = a.relation(base, f), b.relation(base, f)
            assert np.array_equal(r.mean.matrix(), s.mean.matrix()), (base, f)
            if r.is_partial:
                assert np.array_equal(r.information, s.information), (base, f)
            else:
                assert np.array_equal(r.cov, s.cov), (base, f)
    m1, c1 = a.joint_positions(frames[:6], bases[0])
    m2, c2 = b.joint_positions(frames[:6], bases[0])
    assert np.array_equal(m1, m2) and np.array_equal(c1, c2)


def _built(dim: int, auto_solve: bool, seed: int = 11, marginalize: bool = False):
    """A store part way through a robot's run (loop closures folded in, frames added since
    the last solve), and the events still to come."""
    ev = _events(dim, seed=seed)
    cut = len(ev) * 2 // 3
    store = SparseTransformStore(dim, auto_solve=auto_solve)
    for a, b, r in ev[:cut]:
        store.add_relation(a, b, r)
    store.relation("x0", "x3")  # batch mode: a solve, then relations added after it
    if marginalize:
        D = 3 if dim == 2 else 6
        M = (
            SE2(0.3, 0.1, 0.05) if dim == 2 else SE3.from_xyz_rpy(0.3, 0.1, 0, 0, 0, 0.05)
        ).matrix()
        store.marginalize("x4")
        store.advance("x1", _ut(dim, M, np.eye(D) * 1e-3))
    for a, b, r in ev[cut : cut + 5]:
        store.add_relation(a, b, r)
    return store, ev[cut + 5 :]


@pytest.mark.parametrize("marginalize", [False, True])
@pytest.mark.parametrize("auto_solve", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_a_sparse_map_file_gives_back_the_same_store_which_goes_on_the_same(
    tmp_path, dim, auto_solve, marginalize
):
    store, rest = _built(dim, auto_solve, marginalize=marginalize)
    comp = store._components()[0]
    if not auto_solve:  # the file holds a low-rank part and a tree
        assert comp.low is not None and comp.low.m > 0
    assert comp.has_tree() and any(store.is_point(f) for f in store.frames())
    assert bool(comp.priors) == marginalize
    path = tmp_path / "map.db"
    store.save(path)
    loaded = SparseTransformStore.load(path)
    assert isinstance(loaded, SparseTransformStore)
    assert states_equal(store_state(store), store_state(loaded))
    _same_answers(store, loaded)
    twin = SparseTransformStore.from_state(store.state())
    for a, b, r in rest:  # the same gate decisions and distances, bit for bit
        x, y, z = (
            store.add_relation(a, b, r),
            loaded.add_relation(a, b, r),
            twin.add_relation(a, b, r),
        )
        assert x == y == z or (x.distance2 != x.distance2 and y.distance2 != y.distance2), (x, y)
    _same_answers(store, loaded)
    _same_answers(store, twin)


def test_either_kind_of_map_file_loads_through_the_module_loader(tmp_path):
    sparse, _ = _built(2, False)
    dense = TransformStore(2)
    for a, b, r in _events(2, seed=4, outlier=False):
        dense.add_relation(a, b, r)
    sparse.save(tmp_path / "s.db")
    dense.save(tmp_path / "d.db")
    assert type(load_store(tmp_path / "s.db")) is SparseTransformStore
    assert type(load_store(tmp_path / "d.db")) is TransformStore
    assert type(TransformStore.load(tmp_path / "s.db")) is SparseTransformStore
    with pytest.raises(ValueError, match="holds a TransformStore, not a SparseTransformStore"):
        SparseTransformStore.load(tmp_path / "d.db")
    with pytest.raises(ValueError, match="not a SparseTransformStore state"):
        SparseTransformStore.from_state(dense.state())
    with pytest.raises(ValueError, match="not a TransformStore state"):
        TransformStore.from_state(sparse.state())
    # a dense file written before the sparse format (schema 1, the same tables) still loads
    con = sqlite3.connect(tmp_path / "d.db")
    with con:
        con.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    con.close()
    assert states_equal(store_state(dense), store_state(TransformStore.load(tmp_path / "d.db")))


def _damage(path, sql, *args):
    con = sqlite3.connect(path)
    with con:
        con.execute(sql, args)
    con.close()


def _array(path, cid, name):
    con = sqlite3.connect(path)
    (blob,) = con.execute(
        "SELECT value FROM sparse_arrays WHERE cid = ? AND name = ?", (cid, name)
    ).fetchone()
    con.close()
    return persistence._decode(blob)


def _set_array(path, cid, name, a):
    _damage(
        path,
        "UPDATE sparse_arrays SET value = ? WHERE cid = ? AND name = ?",
        persistence._encode(a),
        cid,
        name,
    )


def _scaled(name, index, value):
    """A damage that sets one entry of a component array."""

    def damage(p):
        a = _array(p, 0, name)
        a[index] = value
        _set_array(p, 0, name, a)

    return damage


def _no_pose_information(p):  # no pose relation carries information: H is singular
    _damage(
        p, "UPDATE factors SET info = ? WHERE kind = 'full'", persistence._encode(np.zeros((3, 3)))
    )


def _doubled(name):
    return lambda p: _set_array(p, 0, name, 2.0 * _array(p, 0, name))


def _meta(key, value):
    return lambda p: _damage(p, "UPDATE meta SET value = ? WHERE key = ?", value, key)


#: a change to a good file, and what the refusal must name
_DAMAGES = {
    "name": (
        lambda p: _damage(p, "UPDATE frames SET name = 'bad name' WHERE ord = 1"),
        "frame name 'bad name'",
    ),
    "pose": (_scaled("T", (2, 0, 0), np.nan), "poses: not finite"),
    "noise": (_scaled("tree_noise", 0, -np.eye(3)), "tree noise 0: not positive semi-definite"),
    "information": (_no_pose_information, "information matrix is not positive definite"),
    "C": (_scaled("low_C", (0, 1), 1.0), "C: not symmetric"),
    "Z": (_doubled("low_tree_rows"), "rows of Z do not fit C"),
    "Z graph": (_doubled("low_H"), "rows of Z do not fit C"),
    "format": (_meta("format", '"other"'), "format 'other'"),
    "version": (_meta("schema_version", "1"), "schema version 1 of a SparseTransformStore file"),
}


@pytest.mark.parametrize("kind", list(_DAMAGES))
def test_a_damaged_sparse_map_file_is_refused_naming_the_defect_and_left_unchanged(tmp_path, kind):
    # batch mode: factorized relations; after a marginalization: loop closures folded into
    # a factorization
    store, _ = _built(2, auto_solve=kind == "information", marginalize=kind == "Z graph")
    path = tmp_path / "map.db"
    store.save(path)
    damage, message = _DAMAGES[kind]
    damage(path)
    assert_refused_unchanged(path, message)


def test_a_failed_sparse_save_changes_neither_the_store_nor_the_previous_file(
    tmp_path, monkeypatch
):
    store, rest = _built(3, False)
    path = tmp_path / "map.db"
    store.save(path)
    content = path.read_bytes()
    for a, b, r in rest[:4]:
        store.add_relation(a, b, r)
    before = store_state(store)
    calls = []

    def failing(a):
        calls.append(1)
        if len(calls) > 5:
            raise OSError("disk full")
        return encode(a)

    encode = persistence._encode
    monkeypatch.setattr(persistence, "_encode", failing)
    with pytest.raises(OSError, match="disk full"):
        store.save(path)
    monkeypatch.undo()
    with pytest.raises(ValueError, match="does not exist"):
        store.save(tmp_path / "missing" / "map.db")
    assert path.read_bytes() == content
    assert [p.name for p in tmp_path.iterdir()] == ["map.db"]  # no temp file left
    assert states_equal(before, store_state(store))


def test_a_sparse_save_and_load_form_nothing_dense_over_the_map(tmp_path):
    # 1500 beacons seen along a 1500-pose chain: a dense joint covariance of the 3000 frames
    # would be 3000 * 3 squared * 8 B = 648 MB
    store = SparseTransformStore(2, auto_solve=False)
    C = np.diag([1e-4, 1e-4, 1e-5])
    for i in range(1500):
        store.add_relation(f"x{i}", f"x{i + 1}", _ut(2, SE2(0.5, 0.0, 0.002).matrix(), C))
        store.add_relation(f"x{i + 1}", f"b{i}", _point(2, [0.0, 1.0], 1e-3))
    for i in range(0, 60, 3):  # loop closures: a low-rank part over the map
        store.add_relation(f"x{i}", f"x{i + 40}", store.relation(f"x{i}", f"x{i + 40}"))
    assert store._components()[0].low.m > 0
    path = tmp_path / "big.db"
    tracemalloc.start()
    store.save(path)
    _, peak_save = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    loaded = SparseTransformStore.load(path)
    _, peak_load = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak_save < 40e6, peak_save
    assert peak_load < 80e6, peak_load
    r1, r2 = store.relation("x0", "b1499"), loaded.relation("x0", "b1499")
    assert np.array_equal(r1.information, r2.information)
