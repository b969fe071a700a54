"""TransformStore(window=K): sliding-window smoothing in filter mode.

The iterated EKF linearizes every relation once, at the map of that moment; with a robot
heading uncertain by tenths of a radian this makes the filter overconfident (the EKF-SLAM
inconsistency: Julier & Uhlmann 2001; Huang, Mourikis & Roumeliotis 2008). The window keeps
the base poses that observed something as hidden keyframes and re-solves them with all
relations since the window opened by Gauss-Newton (the batch pose-graph solver), then
marginalizes them into the next window's prior.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.persistence import states_equal, store_state
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.simulation.simulator import SimConfig, Simulation
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C_ODO = np.diag([0.01**2, 0.01**2, 0.01**2])
BEACONS = np.array([[2.0, 1.0], [-1.0, 2.5], [0.5, -2.0], [3.0, -1.5]])


def pos_only(x, y, var=0.05**2):
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / var
    return UncertainTransform.from_information(SE2(x, y, 0.0), info)


def drive(stores, steps=30, seed=4, keep_as=None, observe=True):
    """The same relations into every store: odom -> base, then per step an advance (a
    circle-ish motion) and noisy position-only observations of the beacons from the base.
    ``keep_as`` lists the stores whose advances keep the old pose under a visible name."""
    rng = np.random.default_rng(seed)
    keep_as = keep_as or []
    for s in stores:
        s.add_relation("odom", "base", UncertainTransform(SE2(0.0, 0.0, 0.0), C_ODO))
    pose = np.array([0.0, 0.0, 0.0])
    for k in range(steps + 1):
        if k:
            motion = SE2(0.2, 0.0, 0.15)
            c, s_ = math.cos(pose[2]), math.sin(pose[2])
            pose = np.array([pose[0] + 0.2 * c, pose[1] + 0.2 * s_, pose[2] + 0.15])
            for st in stores:
                kw = {"keep_as": f"k{k}"} if st in keep_as else {}
                st.advance("base", UncertainTransform(motion, C_ODO), **kw)
        if not observe:
            continue
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        for i, b in enumerate(BEACONS):
            d = b - pose[:2]
            rel = np.array([c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1]]) + rng.normal(0, 0.05, 2)
            for st in stores:
                st.add_relation("base", f"b{i}", pos_only(*rel), gate=False)


def assert_rel_close(a, b, atol):
    assert abs(a.mean.x - b.mean.x) < atol and abs(a.mean.y - b.mean.y) < atol
    np.testing.assert_allclose(a.information, b.information, rtol=atol * 1e3, atol=atol)


def test_window_solve_equals_the_batch_pose_graph_optimum():
    # one window, closed by flush_window(): the map must be the batch optimum of the same
    # relations (keyframes kept as frames in a batch-mode store), keyframes marginalized
    win = TransformStore(2, auto_solve=False, window=1000)
    batch = TransformStore(2)
    drive([win, batch], steps=12, keep_as=[batch])
    assert len(win._keyframes) == 12
    filt = {f"b{i}": win.relation("odom", f"b{i}") for i in range(len(BEACONS))}
    win.flush_window()
    assert win._keyframes == [] and sorted(win.frames()) == sorted(["odom", "base", *filt])
    moved = 0.0
    for i in range(len(BEACONS)):
        b = f"b{i}"
        assert_rel_close(win.relation("odom", b), batch.relation("odom", b), 1e-8)
        moved = max(moved, abs(win.relation("odom", b).mean.x - filt[b].mean.x))
    assert_rel_close(win.relation("odom", "base"), batch.relation("odom", "base"), 1e-8)
    assert moved > 1e-6  # the solve did relinearize (the EKF map is not the optimum)


def test_window_state_is_bounded_and_keyframes_are_hidden():
    store = TransformStore(2, auto_solve=False, window=5)
    drive([store], steps=60)
    names = ["odom", "base"] + [f"b{i}" for i in range(len(BEACONS))]
    assert sorted(store.frames()) == sorted(names)
    assert len(store) == len(names)
    assert len(store._names) <= len(names) + 5  # at most `window` hidden keyframes
    assert len(store._keyframes) < 5
    assert not store.has_frame("k0") and "base" in store


def test_window_folds_motion_of_poses_that_observed_nothing():
    # without observations no keyframe is kept: the odometry factor absorbs each motion and
    # the answers equal the plain filter's
    win = TransformStore(2, auto_solve=False, window=3)
    plain = TransformStore(2, auto_solve=False)
    drive([win, plain], steps=40, observe=False)
    assert win._keyframes == [] and len(win._names) == 2
    a, b = win.relation("odom", "base"), plain.relation("odom", "base")
    np.testing.assert_allclose(a.mean.to_array(), b.mean.to_array(), atol=1e-12)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-15)


def test_window_refused_input_leaves_the_store_unchanged():
    store = TransformStore(2, auto_solve=False, window=50)
    drive([store], steps=8)
    before = store_state(store)
    res = store.add_relation("base", "b0", pos_only(40.0, 40.0))
    assert not res.accepted and res.reason == "gate"
    with pytest.raises(ValueError, match="unknown frame"):
        store.advance("nobody", UncertainTransform(SE2(0.1, 0.0, 0.0), C_ODO))
    with pytest.raises(ValueError, match="full-rank"):
        store.advance("base", pos_only(0.1, 0.0))
    assert states_equal(before, store_state(store))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"window": 3}, "filter-mode"),
        ({"window": -1, "auto_solve": False}, "window"),
        ({"window": True, "auto_solve": False}, "window"),
        ({"window": 3, "auto_solve": False, "history": False}, "history"),
        ({"window": 3, "auto_solve": False, "resolve_every": 0}, "resolve_every"),
    ],
)
def test_window_bad_options_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TransformStore(2, **kwargs)


def test_window_persistence_round_trip_with_an_open_window(tmp_path):
    store = TransformStore(2, auto_solve=False, window=50)
    drive([store], steps=7)
    assert len(store._keyframes) == 7
    path = tmp_path / "w.sqlite"
    store.save(str(path))
    loaded = TransformStore.load(str(path))
    assert states_equal(store_state(store), store_state(loaded))
    assert loaded.window == 50 and loaded._keyframes == store._keyframes
    assert loaded.frames() == store.frames()
    for s in (store, loaded):
        s.flush_window()
    for i in range(len(BEACONS)):
        a, b = store.relation("odom", f"b{i}"), loaded.relation("odom", f"b{i}")
        assert a.mean.to_array().tobytes() == b.mean.to_array().tobytes()


# --------------------------------------------------------------------------- Monte Carlo
def _joint_beacon_nees(est: Estimator, sim: Simulation) -> tuple[float, int]:
    """NEES of all beacons jointly (odom frame; the store's joint covariance, odom is the
    anchor so its blocks are the odom-frame covariances, right perturbation of each beacon)."""
    store = est.store
    truth = sim.beacons_in_odom()
    comp = store._node_comp[store._names["odom"]]
    assert comp.slot[store._names["odom"]] == comp.anchor
    err, idx = [], []
    for b in est.beacons:
        s = comp.slot[store._names[b]]
        T = comp.T[s]
        err.append(T[:2, :2].T @ (truth[b][:2] - T[:2, 2]))
        idx += [3 * s, 3 * s + 1]
    e = np.concatenate(err)
    return float(e @ np.linalg.solve(comp.P[np.ix_(idx, idx)], e)), e.size


def _mc_nees(
    windows: tuple[int, ...], runs: int, seconds: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per window: (per run joint beacon NEES, its dof); every window's estimator gets the same
    steps of each seeded run (one simulation per run, fed to all of them)."""
    nees: list[list[float]] = [[] for _ in windows]
    dofs: list[list[int]] = [[] for _ in windows]
    for seed in range(runs):
        # the simulator's honest noise model (seeded MC checks in test_simulator.py), its
        # motion noise doubled so that the heading is uncertain by ~0.2 rad within 20 s
        cfg = SimConfig(
            seed=500 + seed, full_pose_fraction=0.34, rate=10.0, observation_rate=2.0,
            k_along=0.008, k_lateral=0.002, k_turn=0.01, k_drift=0.004,
        )  # fmt: skip
        sim = Simulation(cfg)
        ests = [Estimator(EstimatorConfig(dim=2, output_frame="odom", window=w)) for w in windows]
        for _ in range(int(seconds * cfg.rate)):
            st = sim.step()
            pose = UncertainTransform.from_parent_cov(SE2(*st.odometry), st.odometry_parent_cov)
            readings = [(ob.beacon, ob.transform()) for ob in st.observations]
            for est in ests:
                est.odometry(pose, st.stamp)
                for beacon, reading in readings:
                    est.observe("base_link", beacon, reading, st.stamp)
        for i, est in enumerate(ests):
            n, d = _joint_beacon_nees(est, sim)
            nees[i].append(n)
            dofs[i].append(d)
    return [(np.array(n), np.array(d)) for n, d in zip(nees, dofs, strict=True)]


@pytest.mark.slow
def test_window_reduces_the_filter_overconfidence_on_simulated_runs():
    # 40 seeded simulator runs of 20 s, the same runs with and without the window; joint
    # beacon NEES summed over the runs is chi-square (dof = 2 per beacon) if consistent.
    # Measured when this test was written (one run): plain EKF 1.127 per dof (at the upper
    # edge of the band [0.877, 1.130]), window 1.018.
    runs, seconds = 40, 20.0
    (ekf, dof), (win, dof_w) = _mc_nees((0, 10), runs, seconds)
    assert (dof == dof_w).all()
    n = int(dof.sum())
    lo, hi = chi2_quantile(0.025, n), chi2_quantile(0.975, n)
    diff = (ekf - win) / dof
    t = diff.mean() / (diff.std(ddof=1) / math.sqrt(runs))
    print(f"normalized NEES: EKF {ekf.sum() / n:.3f}, window {win.sum() / n:.3f}, band "
          f"[{lo / n:.3f}, {hi / n:.3f}] ({runs} runs, dof {n}); paired t {t:.2f}")  # fmt: skip
    assert lo <= win.sum() <= hi  # the windowed estimator is consistent here
    assert t > 2.0  # and significantly less overconfident than the plain filter on the
    # same runs (paired one-sided t-test, ~2.3 % false-positive rate)
