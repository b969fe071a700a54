"""The sliding window's re-solves off the caller's path (``window_resolve``).

``deferred`` solves a copy of the component at the keyframe and hands it over at the next
``advance`` with the relations since replayed onto it; ``background`` does the same on a
worker thread. The result must not depend on the thread's timing (bitwise the same as
``deferred``), must stay close to ``inline`` (the same information, relinearized one keyframe
later) and must survive the operations that need the settled state (copy, save, queries of
every kind, a flush).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.persistence import states_equal, store_state
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C_ODO = np.diag([0.02**2, 0.02**2, 0.01**2])
BEACONS = np.array([[2.0, 1.0], [-1.0, 2.5], [0.5, -2.0], [3.0, -1.5], [-2.0, -1.0]])


def _point(x: float, y: float, var: float = 0.05**2) -> UncertainTransform:
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / var
    return UncertainTransform.from_information(SE2(x, y, 0.0), info)


def _run(mode: str, steps: int = 26, seed: int = 3, check_every: bool = True, every: int = 1):
    """A robot on a circle seeing five beacons (three position-only, two full poses) from
    every pose, window 6 (so the window closes four times), one Gauss-Newton step per
    keyframe (or every ``every`` keyframes). Returns the store and every answer given on the
    way."""
    rng = np.random.default_rng(seed)
    store = TransformStore(
        dim=2,
        auto_solve=False,
        window=6,
        window_resolve_iterations=1,
        window_resolve=mode,
        resolve_every=every,
    )
    store.add_relation("odom", "base", UncertainTransform(SE2(0.0, 0.0, 0.0), C_ODO))
    pose = np.zeros(3)
    answers = []
    for k in range(steps):
        if k:
            pose = pose + np.array([0.25 * math.cos(pose[2]), 0.25 * math.sin(pose[2]), 0.2])
            store.advance("base", UncertainTransform(SE2(0.25, 0.0, 0.2), C_ODO))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        for i, b in enumerate(BEACONS):
            d = b - pose[:2]
            x, y = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) + rng.normal(0, 0.05, 2)
            if i < 3:
                rel = _point(x, y)
            else:
                yaw = 0.3 * i - pose[2] + rng.normal(0, 0.02)
                rel = UncertainTransform(SE2(x, y, yaw), np.diag([0.05**2, 0.05**2, 0.02**2]))
            store.add_relation("base", f"b{i}", rel, gate=False)
            if check_every:
                ut = store.relation("odom", f"b{i}")
                answers.append(np.concatenate([np.asarray(ut.mean.matrix()).ravel(), _cov(ut)]))
    return store, np.array(answers)


def _cov(ut: UncertainTransform) -> np.ndarray:
    return np.asarray(ut.cov if not ut.is_partial else ut.information, dtype=float).ravel()


@pytest.mark.parametrize("every", [1, 4])
def test_background_is_bitwise_the_deferred_schedule(every):
    deferred, a_def = _run("deferred", every=every)
    background, a_bg = _run("background", every=every)
    assert np.array_equal(a_def, a_bg)
    assert states_equal(store_state(deferred), store_state(background))


def test_deferred_stays_close_to_inline_and_settles_to_a_complete_map():
    inline, a_in = _run("inline")
    deferred, a_def = _run("deferred")
    assert a_in.shape == a_def.shape
    # the same information, relinearized one keyframe later: far below the sigmas (~5 cm)
    for b in range(len(BEACONS)):
        u_in, u_def = inline.relation("odom", f"b{b}"), deferred.relation("odom", f"b{b}")
        t_in = np.asarray(u_in.mean.translation)
        t_def = np.asarray(u_def.mean.translation)
        sigma = math.sqrt(np.linalg.eigvalsh(inline.joint_positions([f"b{b}"], "odom")[1])[-1])
        assert np.linalg.norm(t_in - t_def) < 0.05 * sigma
    ci = inline.joint_positions([f"b{i}" for i in range(5)], "odom")[1]
    cd = deferred.joint_positions([f"b{i}" for i in range(5)], "odom")[1]
    assert np.trace(cd) == pytest.approx(np.trace(ci), rel=0.02)
    deferred.settle()
    assert all(comp.pending is None for comp in deferred._components())
    assert deferred._closing == []
    assert len(deferred) == len(inline)


def test_copy_save_and_flush_settle_a_pending_resolve(tmp_path):
    store, _ = _run("background", steps=9, check_every=False)
    assert any(c.pending is not None for c in store._components())  # a re-solve in flight
    twin = store.copy()
    assert all(c.pending is None for c in store._components())
    assert states_equal(store_state(twin), store_state(store))
    path = tmp_path / "map.db"
    store.save(str(path))
    loaded = TransformStore.load(str(path))
    assert states_equal(store_state(loaded), store_state(store))
    store.flush_window()
    assert store._keyframes == [] and store._closing == []
    # the flushed map answers like the inline one flushed at the same point, to the spread
    # of one relinearization
    inline, _ = _run("inline", steps=9, check_every=False)
    inline.flush_window()
    for b in range(len(BEACONS)):
        d = np.asarray(store.relation("odom", f"b{b}").mean.translation) - np.asarray(
            inline.relation("odom", f"b{b}").mean.translation
        )
        assert np.linalg.norm(d) < 1e-3


def test_window_resolve_is_checked_and_fixed_at_start():
    with pytest.raises(ValueError, match="window_resolve"):
        TransformStore(dim=2, auto_solve=False, window=5, window_resolve="later")
    with pytest.raises(ValueError, match="window_resolve"):
        Estimator(EstimatorConfig(window_resolve="threads"))
    est = Estimator(EstimatorConfig(window_resolve="background"))
    assert est.store.window_resolve == "background"
    with pytest.raises(ValueError, match="window_resolve"):
        est.set_config(window_resolve="inline")
    with pytest.raises(ValueError, match="window_resolve_every"):
        Estimator(EstimatorConfig(window_resolve_every=0))
    assert Estimator(EstimatorConfig(window_resolve_every=3)).store.resolve_every == 3


def test_a_failed_background_solve_leaves_the_filter_state(monkeypatch):
    from orasis_uncertainty.mapping import component_deferred as cd

    def failing_solve(self):
        self._error = ValueError("the information matrix of the pose graph is singular")

    store, _ = _run("deferred", steps=2, check_every=False)  # window 6: no close below
    before = store.relation("odom", "b0")
    monkeypatch.setattr(cd.PendingSolve, "_solve", failing_solve)
    store.advance("base", UncertainTransform(SE2(0.25, 0.0, 0.2), C_ODO))
    store.add_relation("base", "b0", _point(1.0, 1.0), gate=False)
    store.advance("base", UncertainTransform(SE2(0.25, 0.0, 0.2), C_ODO))  # joins it
    store.settle()
    comp = store._node_comp[store._names["b0"]]
    assert comp.pending is None and comp.dirty  # the next solve retries
    after = store.relation("odom", "b0")
    assert np.isfinite(np.asarray(after.mean.translation)).all()
    assert not np.allclose(np.asarray(after.mean.translation), before.mean.translation)


def test_the_background_worker_replays_each_relation_as_it_comes_until_the_join():
    """After its solve the worker waits for the component's next updates and replays them at
    once, so the join has none left to replay on the caller's thread (waited for with a
    deadline: no timing is assumed)."""
    import time

    store, _ = _run("background", steps=9, check_every=False)
    comp = next(c for c in store._components() if c.pending is not None)
    pending = comp.pending
    for k in range(4):
        store.add_relation("base", f"b{k % 3}", _point(1.0 + 0.01 * k, 1.0), gate=False)
    deadline = time.monotonic() + 60.0
    while pending._replayed < len(pending.ops) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert pending._error is None
    assert len(pending.ops) >= 4 and pending._replayed == len(pending.ops)
    store.settle()
    assert comp.pending is None


def test_a_background_solve_whose_store_is_dropped_frees_the_worker(monkeypatch):
    """A store dropped with a re-solve in flight (never joined): the worker sees its
    component gone and stops waiting for updates (the idle bound made endless here), so the
    next store's re-solves get the one worker thread."""
    import gc
    import time

    from orasis_uncertainty.mapping import component_deferred as cd

    monkeypatch.setattr(cd, "IDLE_RETURN", 1e9)
    store, _ = _run("background", steps=9, check_every=False)
    pending = next(c.pending for c in store._components() if c.pending is not None)
    del store
    gc.collect()
    deadline = time.monotonic() + 60.0
    while not pending._future.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert pending._future.done()
    _, answers = _run("background", steps=9)  # its solves join: the worker is free
    assert np.isfinite(answers).all()
