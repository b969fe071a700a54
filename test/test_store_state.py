"""TransformStore.state() / from_state: the store's public snapshot, what persistence uses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.persistence import states_equal, store_state
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.mapping.store_state import StoreState
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C2 = np.diag([0.01, 0.02, 0.003])


def _window_store() -> TransformStore:
    """Filter mode with an open sliding window (hidden keyframes), a point frame and two
    components."""
    rng = np.random.default_rng(5)
    s = TransformStore(2, auto_solve=False, window=4, window_resolve_iterations=1)
    s.add_relation("odom", "base", UncertainTransform(SE2(0.1, 0.2, 0.3), C2), "odometry", 1.0)
    for i in range(3):
        s.add_relation("base", f"b{i}", UncertainTransform(SE2(*rng.normal(0, 2, 3)), C2))
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) * 50.0
    s.add_relation("base", "p0", UncertainTransform.from_information(SE2(1.0, 2.0, 0.0), info))
    for k in range(3):
        s.advance("base", UncertainTransform(SE2(0.3, 0.0, 0.1), C2 * 0.1), stamp=2.0 + k)
        for i in range(3):
            noisy = SE2(*(s.relation("base", f"b{i}").mean.to_array() + 0.01))
            s.add_relation("base", f"b{i}", UncertainTransform(noisy, C2), stamp=2.5 + k)
    s.add_relation("x", "y", UncertainTransform(SE2(1.0, 0.0, 0.0), C2))
    return s


def _loop_store3() -> TransformStore:
    """Batch mode in 3D: a chain of four poses closed by a loop."""
    s = TransformStore(3)
    C = np.diag([0.01, 0.02, 0.015, 0.002, 0.003, 0.004])
    step = SE3.from_xyz_rpy(1.0, 0.2, 0.1, 0.05, -0.02, 0.4)
    for i in range(4):
        s.add_relation(f"x{i}", f"x{i + 1}", UncertainTransform(step, C), "odometry")
    s.add_relation("x0", "x4", UncertainTransform(SE3.from_xyz_rpy(3.5, 2.0, 0.5, 0, 0, 1.5), C))
    return s


def _answers(store: TransformStore) -> list[tuple[bytes, bytes]]:
    """Every relation the store answers, as bytes (mean matrix, covariance or information)."""
    out = []
    names = store.frames()
    for a, b in ((a, b) for a in names for b in names if store.connected(a, b)):
        if not store.is_point(a):
            r = store.relation(a, b)
            out.append(
                (r.mean.matrix().tobytes(), (r.information if r.is_partial else r.cov).tobytes())
            )
    return out


@pytest.mark.parametrize("make", [_window_store, _loop_store3, TransformStore])
def test_from_state_rebuilds_a_store_that_answers_bit_for_bit(make):
    store = make()
    rebuilt = TransformStore.from_state(store.state())
    assert states_equal(store_state(store), store_state(rebuilt))
    assert rebuilt.frames() == store.frames() and len(rebuilt) == len(store)
    assert _answers(rebuilt) == _answers(store)


def test_the_rebuilt_store_keeps_its_sliding_window_going_like_the_original():
    store = _window_store()
    rebuilt = TransformStore.from_state(store.state())
    assert len(rebuilt.state().frames) > len(rebuilt.frames())  # hidden keyframes restored
    for s in (store, rebuilt):
        s.advance("base", UncertainTransform(SE2(0.2, 0.1, -0.1), C2 * 0.1), stamp=9.0)
        s.add_relation("base", "b1", UncertainTransform(SE2(1.0, 1.0, 0.2), C2))
        s.flush_window()
    assert states_equal(store_state(store), store_state(rebuilt))


def test_state_copies_its_arrays_unless_views_are_asked_for():
    store = _window_store()
    copied, viewed = store.state(), store.state(copy=False)
    (comp,) = [c for c in store._components() if c.size > 2]
    i = next(k for k, c in enumerate(viewed.components) if c.nodes == comp.nodes)
    assert np.shares_memory(viewed.components[i].P, comp.P)
    assert not np.shares_memory(copied.components[i].P, comp.P)
    assert not any(np.shares_memory(f.info, store._factors[f.fid].info) for f in copied.factors)


def test_from_state_copies_the_arrays_it_is_given():
    state = _loop_store3().state()
    rebuilt = TransformStore.from_state(state)
    before = rebuilt.relation("x0", "x3")
    state.components[0].P[:] = 0.0
    state.factors[0].info[:] = 0.0
    after = rebuilt.relation("x0", "x3")
    assert before.cov.tobytes() == after.cov.tobytes()


def _with_component(state: StoreState, **change) -> StoreState:
    comps = list(state.components)
    comps[0] = dataclasses.replace(comps[0], **change)
    return dataclasses.replace(state, components=comps)


def test_from_state_refuses_an_inconsistent_state_and_names_the_defect():
    state = _window_store().state()
    frames = list(state.frames)
    frames[1] = dataclasses.replace(frames[1], slot=99)
    with pytest.raises(ValueError, match="is inconsistent with its component"):
        TransformStore.from_state(dataclasses.replace(state, frames=frames))
    T = state.components[0].T.copy()
    T[1, 0, 0] = 2.0
    with pytest.raises(ValueError, match="component 0 poses: rotations are not orthonormal"):
        TransformStore.from_state(_with_component(state, T=T))
    with pytest.raises(ValueError, match=r"component 0 poses: shape"):
        TransformStore.from_state(_with_component(state, T=T[:-1]))
    P = state.components[0].P.copy()
    P[-2:, -2:] = -np.eye(2)
    with pytest.raises(ValueError, match="component 0 covariance: not positive definite"):
        TransformStore.from_state(_with_component(state, P=P))
    bad = dataclasses.replace(state.settings, window=-1)
    with pytest.raises(ValueError, match="settings: window"):
        TransformStore.from_state(dataclasses.replace(state, settings=bad))
    frames[1] = dataclasses.replace(state.frames[1], name="a,b")
    with pytest.raises(ValueError, match="frame name"):
        TransformStore.from_state(dataclasses.replace(state, frames=frames))


def test_each_store_takes_only_its_own_kind_of_state():
    sparse = SparseTransformStore(2)
    sparse.add_relation("a", "b", UncertainTransform(SE2(1.0, 0.0, 0.0), C2))
    dense = TransformStore(2)
    dense.add_relation("a", "b", UncertainTransform(SE2(1.0, 0.0, 0.0), C2))
    with pytest.raises(ValueError, match="not a TransformStore state"):
        TransformStore.from_state(sparse.state())
    with pytest.raises(ValueError, match="not a SparseTransformStore state"):
        SparseTransformStore.from_state(dense.state())
    assert states_equal(
        store_state(sparse), store_state(SparseTransformStore.from_state(sparse.state()))
    )
