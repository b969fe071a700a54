"""Map files as files: paths opened as paths, interrupted saves cleaned up, a save
that needs no more memory than about one copy of the largest covariance block."""

from __future__ import annotations

import os
import tracemalloc

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.persistence import (
    load_store,
    remove_stale_temporaries,
    save_store,
    states_equal,
    store_state,
)
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C = np.diag([0.04, 0.03, 0.01])


def small_store() -> TransformStore:
    store = TransformStore(2, auto_solve=False)
    store.add_relation("O", "B1", UncertainTransform(SE2(1.0, 0.5, 0.4), C))
    store.add_relation("B1", "B2", UncertainTransform(SE2(2.0, -0.3, 0.7), C))
    return store


@pytest.mark.parametrize("name", ["m#1.db", "m?mode=ro.db", "m%20.db", "m%.db", "a b#c?d%e.db"])
def test_a_path_with_uri_characters_round_trips_and_leaves_no_stray_file(tmp_path, name):
    store = small_store()
    path = tmp_path / name
    save_store(store, path)
    assert os.listdir(tmp_path) == [name]
    loaded = load_store(path)
    assert states_equal(store_state(store), store_state(loaded))
    assert os.listdir(tmp_path) == [name]


def test_a_load_leaves_the_file_byte_for_byte_unchanged(tmp_path):
    path = tmp_path / "m.db"
    save_store(small_store(), path)
    before, mtime = path.read_bytes(), path.stat().st_mtime_ns
    load_store(path)
    assert path.read_bytes() == before and path.stat().st_mtime_ns == mtime
    assert os.listdir(tmp_path) == ["m.db"]


def test_remove_stale_temporaries_removes_only_this_maps_leftovers(tmp_path):
    path = tmp_path / "m#1.db"
    ours = [tmp_path / ".m#1.db.x1.tmp", tmp_path / ".m#1.db.abc.tmp"]
    others = [tmp_path / ".other.db.x.tmp", tmp_path / ".m#1.db.x.keep", tmp_path / "m#1.db"]
    for p in ours + others:
        p.write_bytes(b"x")
    removed = remove_stale_temporaries(path)
    assert sorted(removed) == sorted(str(p) for p in ours)
    assert all(p.exists() for p in others) and not any(p.exists() for p in ours)


def test_saving_needs_about_one_copy_of_the_largest_covariance_block(tmp_path):
    store = TransformStore(2, auto_solve=False)
    rng = np.random.default_rng(3)
    for i in range(300):
        x, y = rng.uniform(-10, 10, 2)
        store.add_relation("O", f"B{i}", UncertainTransform(SE2(x, y, 0.0), C), gate=False)
    (comp,) = store._components()
    block = comp.size * 3
    nbytes = block * block * 8  # the (900, 900) joint covariance: 6.5 MB
    tracemalloc.start()
    try:
        save_store(store, tmp_path / "big.db")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1.6 * nbytes, f"save peak {peak / 1e6:.1f} MB for a {nbytes / 1e6:.1f} MB block"
    assert states_equal(store_state(store), store_state(load_store(tmp_path / "big.db")))
