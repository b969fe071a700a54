"""Fleet estimation (``estimation.fleet``): a simulated fleet's shared map is more accurate
than any robot's own and consistent; ids are idempotent; bad input is refused with the
estimator unchanged; the robots' interleaving does not change the map; the cooperative
MRCLAM replay (robot-robot readings, the fleet batch optimum, the CLI)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_mrclam import dataset6_path

from orasis_uncertainty.estimation.fleet import (
    WORLD_FRAME,
    FleetConfig,
    FleetEstimator,
    FleetInputError,
    LandmarkReading,
    Odometry,
    RobotReading,
    keyframe_name,
)
from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

SHORT = FleetSceneConfig(duration=20.0)


def _run(scene, robots, measurements=None):
    est = FleetEstimator(scene.fleet_config(robots))
    for m in scene.measurements_of(robots) if measurements is None else measurements:
        est.add(m)
    return est


def _state(est: FleetEstimator):
    names, mean, cov = est.landmark_map()
    return names, mean, cov, est.store.frames()


def test_fleet_inputs_are_robot_readings_and_the_map_has_every_landmark_seen():
    scene = simulate_fleet(SHORT)
    assert any(isinstance(m, RobotReading) for m in scene.measurements)
    est = _run(scene, (1, 2, 3))
    names, mean, _cov = est.landmark_map()
    read = {m.landmark for m in scene.measurements if isinstance(m, LandmarkReading)}
    assert set(names) == read
    assert est.accepted["robot"] > 0
    err = [np.hypot(*(mean[k] - scene.landmarks[n])) for k, n in enumerate(names)]
    assert max(err) < 0.3


def test_scene_at_scale_has_the_issue_rates_and_readings_within_range():
    """The scale point: 10 robots at 10 Hz, 5 landmark readings a second each (one of those
    in range every 0.2 s), robot readings at most once a second per pair, all in range."""
    scene = simulate_fleet(FleetSceneConfig.at_scale(duration=20.0))
    c = scene.config
    assert len(scene.start_poses) == 10 and len(scene.landmarks) == 200
    for r in range(1, 11):
        mine = [m for m in scene.measurements if m.robot == r]
        assert [m.seq for m in mine] == list(range(len(mine)))
        odometry = [m for m in mine if isinstance(m, Odometry)]
        readings = [m for m in mine if isinstance(m, LandmarkReading)]
        assert len(odometry) == 201
        assert len(readings) == 100  # every 0.2 s from 0.2 s on, one each
        assert len({m.stamp for m in readings}) == 100
        for m in readings:
            k = round(m.stamp * c.rate)
            local = g.transform_points(g.inverse(scene.truth[r][1][k]), scene.landmarks[m.landmark])
            assert np.hypot(*local) <= c.max_range
        robot_stamps = [m.stamp for m in mine if isinstance(m, RobotReading)]
        assert all(math.isclose(t, round(t)) for t in robot_stamps)
    assert any(isinstance(m, RobotReading) for m in scene.measurements)


@pytest.mark.slow
def test_shared_map_is_more_accurate_than_each_robot_alone_and_consistent():
    """Seeded Monte Carlo, 12 scenes (3 robots, 60 s): the pooled landmark error of the fleet
    map is below each robot's own map's on the landmarks that robot read; the NEES of all
    landmarks jointly, of their positions relative to the first one (beacon to beacon), and
    of every robot's final pose, each summed over the runs, inside the 95 % chi-square band
    of its summed dof."""
    runs = 12
    fleet_sq = {r: [] for r in (1, 2, 3)}
    alone_sq = {r: [] for r in (1, 2, 3)}
    nees_lm, dof_lm, nees_pose, dof_pose = 0.0, 0, 0.0, 0
    nees_rel, dof_rel = 0.0, 0
    for seed in range(runs):
        scene = simulate_fleet(FleetSceneConfig(seed=100 + seed))
        est = _run(scene, (1, 2, 3))
        names, mean, cov = est.landmark_map()
        truth = np.array([scene.landmarks[n] for n in names])
        e = (mean - truth).ravel()
        nees_lm += float(e @ np.linalg.solve(cov, e))
        dof_lm += e.size
        # beacon to beacon: landmark k - landmark 0, k >= 1 (D maps the stacked positions)
        n = len(names)
        D = np.kron(np.hstack([-np.ones((n - 1, 1)), np.eye(n - 1)]), np.eye(2))
        rel = D @ e
        nees_rel += float(rel @ np.linalg.solve(D @ cov @ D.T, rel))
        dof_rel += rel.size
        for r in (1, 2, 3):
            k = len(est.keyframes(r)[0]) - 1
            ut = est.store.relation(WORLD_FRAME, keyframe_name(r, k))
            m = ut.mean
            stamps, true = scene.truth[r]
            t_last = est.keyframes(r)[0][-1]
            true_pose = true[int(np.searchsorted(stamps, t_last))]
            xi = g.log(g.compose(g.inverse(np.array([m.x, m.y, m.theta])), true_pose))
            nees_pose += float(xi @ np.linalg.solve(ut.cov, xi))
            dof_pose += 3
            alone = _run(scene, (r,))
            a_names, a_mean, _ = alone.landmark_map()
            for j, n in enumerate(a_names):
                alone_sq[r].append(float(np.sum((a_mean[j] - scene.landmarks[n]) ** 2)))
                fleet_sq[r].append(float(np.sum((mean[names.index(n)] - scene.landmarks[n]) ** 2)))
    for r in (1, 2, 3):
        assert math.sqrt(np.mean(fleet_sq[r])) < math.sqrt(np.mean(alone_sq[r]))
    for total, dof in ((nees_lm, dof_lm), (nees_rel, dof_rel), (nees_pose, dof_pose)):
        assert chi2_quantile(0.025, dof) <= total <= chi2_quantile(0.975, dof), (total, dof)


def test_duplicated_measurements_are_idempotent():
    scene = simulate_fleet(SHORT)
    once = _run(scene, (1, 2, 3))
    doubled = [m for m in scene.measurements for _ in range(2)]
    twice = _run(scene, (1, 2, 3), doubled)
    assert twice.duplicates == len(scene.measurements)
    a, b = _state(once), _state(twice)
    assert a[0] == b[0] and a[3] == b[3]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])


def test_the_robots_interleaving_does_not_change_the_map():
    scene = simulate_fleet(SHORT)
    reference = _state(_run(scene, (1, 2, 3)))
    by_robot = sorted(scene.measurements, key=lambda m: m.robot)  # each robot's stream whole
    rng = np.random.default_rng(3)
    queues = {r: [m for m in scene.measurements if m.robot == r] for r in (1, 2, 3)}
    shuffled = []
    while any(queues.values()):
        r = int(rng.choice([k for k, q in queues.items() if q]))
        shuffled.append(queues[r].pop(0))
    for order in (by_robot, shuffled):
        got = _state(_run(scene, (1, 2, 3), order))
        assert got[0] == reference[0] and got[3] == reference[3]
        np.testing.assert_allclose(got[1], reference[1], atol=1e-9)
        np.testing.assert_allclose(got[2], reference[2], atol=1e-12)


def _garbage(scene):
    odo = next(m for m in scene.measurements if isinstance(m, Odometry) and m.robot == 1)
    lm = next(m for m in scene.measurements if isinstance(m, LandmarkReading))
    rr = next(m for m in scene.measurements if isinstance(m, RobotReading))
    return [
        dataclasses.replace(lm, seq=10**6, point=np.array([math.nan, 0.0])),
        dataclasses.replace(lm, seq=10**6, robot=9),
        dataclasses.replace(rr, seq=10**6, observed=9),
        dataclasses.replace(rr, seq=10**6, observed=rr.robot),
        dataclasses.replace(lm, seq=10**6, cov=np.array([[1.0, 0.0], [0.0, -1.0]])),
        dataclasses.replace(lm, seq=10**6, cov=np.array([[1.0, 0.5], [0.0, 1.0]])),
        dataclasses.replace(lm, seq=10**6, cov=np.eye(3)),
        dataclasses.replace(odo, seq=10**6, stamp=math.inf),
        dataclasses.replace(odo, seq=10**6, pose=np.array([0.0, math.nan, 0.0])),
        dataclasses.replace(lm, seq=10**6, landmark=""),
        dataclasses.replace(lm, seq=10**6, landmark="world"),
        dataclasses.replace(lm, seq=-1),
        dataclasses.replace(lm, point=lm.point + 1.0),  # its id reused for another reading
        "not a measurement",
    ]


def test_garbage_is_refused_and_the_estimator_is_unchanged():
    scene = simulate_fleet(SHORT)
    est = _run(scene, (1, 2, 3))
    before = _state(est)
    counts = est.counts()
    for bad in _garbage(scene):
        with pytest.raises(FleetInputError):
            est.add(bad)  # type: ignore[arg-type]
    assert issubclass(FleetInputError, ValueError)
    after = _state(est)
    assert after[0] == before[0] and after[3] == before[3]
    np.testing.assert_array_equal(after[1], before[1])
    np.testing.assert_array_equal(after[2], before[2])
    assert est.counts() == counts


def test_bad_fleet_configurations_are_refused():
    start = {1: np.zeros(3)}
    with pytest.raises(FleetInputError):
        FleetConfig(robots=(), start_poses={})
    with pytest.raises(FleetInputError):
        FleetConfig(robots=(1, 2), start_poses=start)
    with pytest.raises(FleetInputError):
        FleetConfig(robots=(1,), start_poses=start, start_cov=-np.eye(3))
    with pytest.raises(FleetInputError):
        FleetConfig(robots=(1,), start_poses=start, gate_probability=1.5)


def test_mrclam_robot_readings_are_read_with_the_robot_they_see():
    from orasis_uncertainty.datasets import mrclam

    data = mrclam.load_dataset(dataset6_path())
    run = data.load_robot(1)
    m = run.robot_measurements
    assert m is not None
    # every reading of another robot's barcode is either kept or an exact repeat
    assert len(m) + run.robot_repeated == run.rejected[mrclam.REJECT_OTHER_ROBOT] == 407
    assert set(np.unique(m.subject)) == {2, 3, 4, 5}


def test_cooperative_replay_of_a_short_span_is_at_its_batch_optimum():
    from pathlib import Path

    from orasis_uncertainty.apps.replay_fleet import run_fleet_offline
    from orasis_uncertainty.datasets.mrclam_fleet import build_fleet_stream
    from orasis_uncertainty.datasets.mrclam_stream import ReplayOptions

    options = ReplayOptions(dataset=Path(dataset6_path()), robot=1, duration=120.0)
    fleet = build_fleet_stream(options, (1, 2, 4))
    assert fleet.rr_stamp.size > 0
    summary = run_fleet_offline(fleet, batch_reference=True, progress=False)
    assert summary["cooperative"] is True
    assert set(summary["per_robot"]) == {"1", "2", "4"}
    for s in summary["per_robot"].values():
        assert "landmark_rmse_m" in s and "nees_band_shared" in s and "robot_rmse_m" in s
    assert summary["batch_reference"]["estimator_minus_batch_rms_m"] < 0.03
