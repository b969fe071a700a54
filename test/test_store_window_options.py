"""TransformStore window options: ``window_step`` (a sliding window that marginalizes only its
oldest keyframes) and ``window_resolve_iterations`` (capped intermediate re-solves).

The reference is the batch pose graph of the same relations (the keyframes kept as frames of a
batch-mode store): marginalizing a Gaussian is exact, so the windowed store differs from it
only by where the marginalized factors were linearized, i.e. by the second order of the noise.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import test_store_window
from test_store_window import _mc_nees

import orasis_uncertainty.estimation.estimator as est
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.persistence import states_equal, store_state
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

BEACONS = np.array([[2.0, 1.0], [-1.0, 2.5], [0.5, -2.0], [3.0, -1.5], [-2.0, -1.0]])


def pos_only(x, y, var):
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / var
    return UncertainTransform.from_information(SE2(x, y, 0.0), info)


def drive(stores, steps, sigma, seed=3, keep_as=()):
    """Odometry (0.2 m, 0.15 rad per step, noise sigma / 5) and position-only observations of
    every beacon (noise sigma) from every pose, the same into every store; ``keep_as`` lists
    the stores that keep each old pose as a visible frame (the batch reference)."""
    rng = np.random.default_rng(seed)
    c_odo = np.diag([(sigma / 5) ** 2] * 3)
    for s in stores:
        s.add_relation("odom", "base", UncertainTransform(SE2(0.0, 0.0, 0.0), c_odo))
    pose = np.zeros(3)
    for k in range(steps + 1):
        if k:
            n = rng.normal(0.0, sigma / 5, 3)
            motion = SE2(0.2 + n[0], n[1], 0.15 + n[2])
            c, s_ = math.cos(pose[2]), math.sin(pose[2])
            pose = pose + np.array([0.2 * c, 0.2 * s_, 0.15])
            for st in stores:
                kw = {"keep_as": f"k{k}"} if st in keep_as else {}
                st.advance("base", UncertainTransform(motion, c_odo), **kw)
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        for i, b in enumerate(BEACONS):
            d = b - pose[:2]
            rel = np.array([c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1]]) + rng.normal(0, sigma, 2)
            for st in stores:
                st.add_relation("base", f"b{i}", pos_only(*rel, sigma**2), gate=False)


def _worst_normalized_gap(win, batch):
    """Largest |mean difference| / sd and |information ratio - 1| over the beacons and the
    base (odom frame)."""
    gap, info_gap = 0.0, 0.0
    for f in [f"b{i}" for i in range(len(BEACONS))] + ["base"]:
        a, b = win.relation("odom", f), batch.relation("odom", f)
        cov = np.linalg.pinv(b.information)[:2, :2]
        e = a.mean.to_array()[:2] - b.mean.to_array()[:2]
        gap = max(gap, float(np.max(np.abs(e) / np.sqrt(np.diag(cov)))))
        ia, ib = a.information[:2, :2], b.information[:2, :2]
        info_gap = max(info_gap, float(np.max(np.abs(ia - ib)) / np.max(np.abs(ib))))
    return gap, info_gap


@pytest.mark.slow
@pytest.mark.parametrize("step", [1, 3])
def test_sliding_window_matches_the_batch_optimum_to_second_order_in_the_noise(step):
    # 30 poses, window 6: the slide marginalizes `step` keyframes at a time. With small noise
    # the linearization points are nearly exact and the windowed answer must be the batch
    # optimum up to O(sigma^2) relative to the standard deviation; a wrong marginal (e.g. a
    # missing gradient term, or information counted twice) would leave O(1) gaps.
    gaps = []
    for sigma in (1e-2, 1e-3):
        win = TransformStore(2, auto_solve=False, window=6, window_step=step)
        batch = TransformStore(2)
        drive([win, batch], steps=30, sigma=sigma, keep_as=[batch])
        assert len(win._keyframes) >= 6 - step  # the newest keyframes stay in the window
        win.flush_window()
        assert win._keyframes == []
        gaps.append(_worst_normalized_gap(win, batch))
    print(f"window_step {step}: normalized gaps (mean/sd, information) {gaps}")
    (g1, i1), (g2, i2) = gaps
    assert g1 < 0.05 and i1 < 0.05
    assert g2 < 0.3 * g1 + 1e-6 and i2 < 0.3 * i1 + 1e-6  # shrinks with the noise


@pytest.mark.slow
def test_sliding_window_keeps_the_newest_keyframes_and_bounds_the_state():
    store = TransformStore(2, auto_solve=False, window=8, window_step=3)
    sizes = []
    for k in range(1, 40):
        if k == 1:
            drive([store], steps=0, sigma=0.02)
        else:
            store.advance("base", UncertainTransform(SE2(0.2, 0.0, 0.15), np.eye(3) * 1e-4))
            store.add_relation("base", "b0", pos_only(1.0, 0.5, 1e-3), gate=False)
        sizes.append(len(store._keyframes))
    assert max(sizes) == 7  # a window of 8 closes at once: 8 -> 5 kept
    assert min(sizes[10:]) == 5
    assert len(store._names) <= len(store.frames()) + 7


def test_sliding_window_closes_as_before_with_step_equal_to_window():
    a = TransformStore(2, auto_solve=False, window=5)
    b = TransformStore(2, auto_solve=False, window=5, window_step=5)
    drive([a, b], steps=23, sigma=0.05)
    sa, sb = store_state(a), store_state(b)
    assert (sa["meta"].pop("window_step"), sb["meta"].pop("window_step")) == (None, 5)
    assert states_equal(sa, sb)


def test_capped_resolves_leave_the_closing_solve_unchanged():
    # window_resolve_iterations caps the intermediate re-solves only; the window's closing solve
    # (here flush_window) still runs Gauss-Newton to the store's tolerance
    full = TransformStore(2, auto_solve=False, window=1000)
    capped = TransformStore(2, auto_solve=False, window=1000, window_resolve_iterations=1)
    drive([full, capped], steps=15, sigma=0.05)
    for s in (full, capped):
        s.flush_window()
    for f in [f"b{i}" for i in range(len(BEACONS))] + ["base"]:
        a, b = full.relation("odom", f), capped.relation("odom", f)
        np.testing.assert_allclose(a.mean.to_array(), b.mean.to_array(), atol=1e-8)
        np.testing.assert_allclose(a.information, b.information, rtol=1e-6, atol=1e-6)


def test_a_capped_resolve_that_did_not_converge_leaves_the_component_dirty():
    # no intermediate re-solve (resolve_every 1000): the component is dirty from the EKF
    # updates; one capped iteration cannot reach 1e-14 at this noise, so it stays dirty and
    # the next uncapped solve converges and clears it
    store = TransformStore(2, auto_solve=False, window=1000, resolve_every=1000)
    drive([store], steps=4, sigma=0.3, seed=1)
    comp = store._node_comp[store._names["odom"]]
    assert comp.dirty
    capped = store._solve_component(comp, 1e-14, 1)
    assert capped.iterations == 1 and not capped.converged and comp.dirty
    final = store._solve_component(comp)
    assert final.converged and not comp.dirty


def test_window_options_survive_a_persistence_round_trip(tmp_path):
    store = TransformStore(
        2, auto_solve=False, window=6, window_step=2, window_resolve_iterations=3
    )
    drive([store], steps=13, sigma=0.05)
    path = tmp_path / "w.sqlite"
    store.save(str(path))
    loaded = TransformStore.load(str(path))
    assert (loaded.window, loaded.window_step, loaded.window_resolve_iterations) == (6, 2, 3)
    assert states_equal(store_state(store), store_state(loaded))
    for s in (store, loaded):
        s.advance("base", UncertainTransform(SE2(0.2, 0.0, 0.1), np.eye(3) * 1e-4))
        s.add_relation("base", "b1", pos_only(-1.0, 2.0, 1e-3), gate=False)
        s.flush_window()
    for i in range(len(BEACONS)):
        a, b = store.relation("odom", f"b{i}"), loaded.relation("odom", f"b{i}")
        assert a.mean.to_array().tobytes() == b.mean.to_array().tobytes()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"window_step": 2}, "filter-mode|window_step"),
        ({"auto_solve": False, "window_step": 2}, "window_step: needs a sliding window"),
        ({"auto_solve": False, "window": 5, "window_step": 0}, r"window_step: must lie in"),
        ({"auto_solve": False, "window": 5, "window_step": 6}, r"window_step: must lie in"),
        ({"auto_solve": False, "window": 5, "window_step": True}, "window_step: must be an int"),
        ({"auto_solve": False, "window": 5, "window_step": 2.0}, "window_step: must be an int"),
        (
            {"auto_solve": False, "window": 5, "window_resolve_iterations": 0},
            "window_resolve_iterations",
        ),
        (
            {"auto_solve": False, "window": 5, "window_resolve_iterations": True},
            "window_resolve_iterations",
        ),
        (
            {"auto_solve": False, "window": 5, "window_resolve_iterations": 1.5},
            "window_resolve_iterations",
        ),
    ],
)
def test_window_option_bad_values_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TransformStore(2, **kwargs)


# ------------------------------------------------ capped re-solves: keyframe blocks skipped
def _pair(**kw):
    """Two stores with the same options: the first skips the keyframes' mutual covariance
    blocks in its capped re-solves (the default), the second computes the full inverse."""
    a = TransformStore(2, auto_solve=False, **kw)
    b = TransformStore(2, auto_solve=False, **kw)
    b._skip_keyframe_blocks = False
    return a, b


def _assert_same_answers(a, b, frames, atol=1e-9):
    for f in frames:
        ra, rb = a.relation("odom", f), b.relation("odom", f)
        np.testing.assert_allclose(ra.mean.to_array(), rb.mean.to_array(), atol=atol)
        np.testing.assert_allclose(ra.information, rb.information, rtol=1e-7, atol=atol)


VISIBLE = [f"b{i}" for i in range(len(BEACONS))] + ["base"]


def test_capped_resolves_skip_only_the_keyframe_blocks_and_answer_the_same():
    skip, full = _pair(window=50, window_resolve_iterations=1)
    drive([skip, full], steps=12, sigma=0.05)
    comp = skip._node_comp[skip._names["odom"]]
    kf = sorted(comp.slot[skip._names[k]] for k in skip._keyframes)
    unknown = np.isnan(comp.active_cov()).reshape(comp.size, 3, comp.size, 3).any(axis=(1, 3))
    expected = np.zeros_like(unknown)
    expected[np.ix_(kf, kf)] = True
    np.testing.assert_array_equal(unknown, expected)  # exactly the keyframe x keyframe blocks
    assert not np.isnan(full._node_comp[full._names["odom"]].active_cov()).any()
    _assert_same_answers(skip, full, VISIBLE)
    for s in (skip, full):  # the closing solve fills everything again
        s.flush_window()
    assert not comp.unknown_blocks
    _assert_same_answers(skip, full, VISIBLE)


def test_operations_that_read_the_whole_covariance_fill_the_unknown_blocks_first(tmp_path):
    skip, full = _pair(window=50, window_resolve_iterations=1)
    drive([skip, full], steps=9, sigma=0.05)
    assert skip._node_comp[skip._names["odom"]].unknown_blocks
    # filling the blocks is a full solve (the window's optimum, as its closing solve): the
    # reference store is solved too
    full.solve()
    # the relation of two hidden keyframes reads their mutual block
    k2, k5 = skip._keyframes[2], skip._keyframes[5]
    assert full._keyframes[2] == k2 and full._keyframes[5] == k5
    ra, rb = skip.relation(k2, k5), full.relation(k2, k5)
    np.testing.assert_allclose(ra.mean.to_array(), rb.mean.to_array(), atol=1e-9)
    np.testing.assert_allclose(ra.cov, rb.cov, rtol=1e-7, atol=1e-12)
    # persistence keeps the unknown blocks as they are (NaN, bitwise)
    skip2, _ = _pair(window=50, window_resolve_iterations=1)
    drive([skip2], steps=9, sigma=0.05)
    path = tmp_path / "s.sqlite"
    skip2.save(str(path))
    loaded = TransformStore.load(str(path))
    assert states_equal(store_state(skip2), store_state(loaded))
    assert loaded._node_comp[loaded._names["odom"]].unknown_blocks
    # marginalizing the anchor (the estimator does so when odometry restarts): the gauge
    # moves to another frame, maybe a keyframe, so the whole covariance is needed first
    for s in (loaded, full):
        s.marginalize("odom")
        assert not np.isnan(s._node_comp[s._names["base"]].active_cov()).any()
    for f in [f"b{i}" for i in range(len(BEACONS))]:
        ra, rb = loaded.relation("base", f), full.relation("base", f)
        np.testing.assert_allclose(ra.mean.to_array(), rb.mean.to_array(), atol=1e-9)
        np.testing.assert_allclose(ra.information, rb.information, rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_capped_long_window_is_consistent_on_simulated_runs(monkeypatch):
    # 24 of the seeded simulator runs of test_store_window (20 s each, heading uncertain by
    # ~0.2 rad), estimator store window 30 with one capped Gauss-Newton step per keyframe:
    # the joint beacon NEES summed over the runs must lie in its chi-square 95 % band.
    # Measured when written: 1.096 per dof, band [0.843, 1.170] (the same 24 runs uncapped:
    # window 30 1.096, window 10 1.098; with 40 runs capped 0.999, uncapped window 10 1.018).
    made = []

    class Spy(TransformStore):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self.window_resolve_iterations)

    monkeypatch.setattr(est, "TransformStore", Spy)
    capped = functools.partial(est.EstimatorConfig, window_resolve_iterations=1)
    monkeypatch.setattr(test_store_window, "EstimatorConfig", capped)
    [(nees, dof)] = _mc_nees((30,), 24, 20.0)
    assert len(made) == 24 and set(made) == {1}  # the option reached every run's store
    n = int(dof.sum())
    print(f"capped window 30: normalized NEES {nees.sum() / n:.3f} (dof {n})")
    assert chi2_quantile(0.025, n) <= nees.sum() <= chi2_quantile(0.975, n)


@pytest.mark.parametrize("dim", [2, 3])
def test_copy_is_independent_of_the_original(dim):
    from orasis_uncertainty.geometry.se3 import SE3

    def rel(x, y, yaw, var=1e-3):
        if dim == 2:
            return UncertainTransform(SE2(x, y, yaw), np.eye(3) * var)
        return UncertainTransform(SE3.from_xyz_rpy(x, y, 0.0, 0.0, 0.0, yaw), np.eye(6) * var)

    store = TransformStore(dim, auto_solve=False, window=4)
    store.add_relation("odom", "base", rel(0.0, 0.0, 0.0, 1e-6))
    for k in range(6):
        store.add_relation("base", "b0", rel(1.0 - 0.1 * k, 0.5, 0.1))
        store.add_relation("base", "b1", rel(-0.5, 1.0 - 0.1 * k, -0.2))
        store.advance("base", rel(0.1, 0.0, 0.05, 1e-4))
    before = store_state(store)
    twin = store.copy()
    assert states_equal(before, store_state(twin))
    assert twin._g is store._g  # the stateless geometry helpers are shared
    twin.add_relation("base", "b0", rel(0.6, 0.4, 0.1))
    twin.advance("base", rel(0.1, 0.0, 0.05, 1e-4))
    twin.add_relation("base", "b2", rel(0.3, -0.3, 0.0))
    assert states_equal(before, store_state(store))  # the original did not change
    assert "b2" in twin and "b2" not in store


def test_sliding_window_with_capped_resolves_marginalizes_at_the_same_optimum():
    # a slide first solves the window to convergence (a capped re-solve that did not converge
    # left it dirty) and uses the information matrix, not the map's partly unknown
    # covariance: the result equals the uncapped slide's
    capped = TransformStore(
        2, auto_solve=False, window=8, window_step=3, window_resolve_iterations=1
    )
    full = TransformStore(2, auto_solve=False, window=8, window_step=3)
    drive([capped, full], steps=25, sigma=0.05)
    assert capped._node_comp[capped._names["odom"]].unknown_blocks
    for s in (capped, full):
        s.flush_window()
    for f in VISIBLE:
        a, b = capped.relation("odom", f), full.relation("odom", f)
        np.testing.assert_allclose(a.mean.to_array(), b.mean.to_array(), atol=1e-7)
        np.testing.assert_allclose(a.information, b.information, rtol=1e-5, atol=1e-7)


def test_capped_resolves_in_3d_answer_as_with_the_full_inverse():
    from orasis_uncertainty.geometry.se3 import SE3

    rng = np.random.default_rng(11)
    skip, full = (
        TransformStore(3, auto_solve=False, window=30, window_resolve_iterations=1),
        TransformStore(3, auto_solve=False, window=30, window_resolve_iterations=1),
    )
    full._skip_keyframe_blocks = False
    beacons = np.array([[2.0, 1.0, 0.5], [-1.0, 2.5, -0.3], [0.5, -2.0, 1.0]])
    c_odo = np.eye(6) * 1e-4
    for s in (skip, full):
        s.add_relation(
            "odom", "base", UncertainTransform(SE3.from_xyz_rpy(0, 0, 0, 0, 0, 0), c_odo)
        )
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) / 0.05**2
    pose = SE3.from_xyz_rpy(0, 0, 0, 0, 0, 0)
    step = SE3.from_xyz_rpy(0.2, 0.0, 0.02, 0.01, -0.02, 0.15)
    for k in range(10):
        if k:
            pose = pose @ step
            for s in (skip, full):
                s.advance("base", UncertainTransform(step, c_odo))
        R, t = pose.rotation, pose.translation
        for i, b in enumerate(beacons):
            rel = R.T @ (b - t) + rng.normal(0, 0.05, 3)
            obs = UncertainTransform.from_information(SE3.from_xyz_rpy(*rel, 0, 0, 0), info)
            for s in (skip, full):
                s.add_relation("base", f"b{i}", obs, gate=False)
    assert skip._node_comp[skip._names["odom"]].unknown_blocks
    for f in ["b0", "b1", "b2", "base"]:
        ra, rb = skip.relation("odom", f), full.relation("odom", f)
        np.testing.assert_allclose(ra.mean.matrix(), rb.mean.matrix(), atol=1e-9)
        np.testing.assert_allclose(ra.information, rb.information, rtol=1e-6, atol=1e-9)
