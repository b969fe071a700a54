"""Odometry gains (``FleetConfig.odometry_gain_sigma``; the store's ``add_relation(...,
odometry_gains=...)``): the factor's Jacobians against finite differences, one robot's
odometry executed with gains is found as that robot's gains, without gains they stay near
zero and the fleet map stays consistent (seeded Monte Carlo), a rebuild gives the same map,
bad settings are refused."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fleet_helpers import add_map_and_pose_nees, landmark_rmse

from orasis_uncertainty.estimation.fleet import (
    FleetConfig,
    FleetEstimator,
    FleetInputError,
    Measurement,
    Odometry,
    speed_gain_name,
    yaw_rate_gain_name,
)
from orasis_uncertainty.evaluation.mrclam_fleet import calibrated_odometry_residual
from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

ROBOTS = (1, 2, 3)
SIGMA = 0.1  # the gains' prior: a drive executing its commands up to ~10-20 % off


def _commanded(measurements: list[Measurement], robot: int, yaw: float, speed: float):
    """``robot``'s odometry as the commands of a robot that executes them with a yaw-rate gain
    ``yaw`` and a speed gain ``speed``: each step's rotation divided by 1 + yaw, its
    translation by 1 + speed and turned back by the gain's half rotation (the inverse of
    ``factors.gained_increment``; the simulated steps are arcs)."""
    out: list[Measurement] = []
    last_in = last_out = None
    for m in measurements:
        if isinstance(m, Odometry) and m.robot == robot:
            p = np.asarray(m.pose, dtype=float)
            q = p
            if last_in is not None and last_out is not None:
                inc = g.compose(g.inverse(last_in), p)
                th = inc[2] / (1.0 + yaw)
                c, s = math.cos(-0.5 * yaw * th), math.sin(-0.5 * yaw * th)
                t = np.array([c * inc[0] - s * inc[1], s * inc[0] + c * inc[1]]) / (1.0 + speed)
                q = g.compose(last_out, np.array([t[0], t[1], th]))
            last_in, last_out = p, q
            m = dataclasses.replace(m, pose=q)
        out.append(m)
    return out


def _run(scene, measurements, sigma: float | None) -> FleetEstimator:
    est = FleetEstimator(scene.fleet_config(ROBOTS, odometry_gain_sigma=sigma))
    for m in measurements:
        est.add(m)
    return est


def test_the_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    k, eps = 12, 1e-6
    Ta = g.to_matrix(rng.normal(size=(k, 3)))
    Tb = g.to_matrix(rng.normal(size=(k, 3)))
    Z = g.to_matrix(rng.normal(scale=0.7, size=(k, 3)))
    gains = rng.normal(scale=0.1, size=(k, 2))
    _r, Ja, Jb, Jc = fg.odometry_gain_terms(Ta, Tb, Z, gains)

    def res(a, b, c):
        return fg.odometry_gain_terms(a, b, Z, c)[0]

    for i in range(3):
        d = np.zeros((k, 3))
        d[:, i] = eps
        up, dn = g.to_matrix(g.exp(d)), g.to_matrix(g.exp(-d))
        num_a = (res(Ta @ up, Tb, gains) - res(Ta @ dn, Tb, gains)) / (2 * eps)
        num_b = (res(Ta, Tb @ up, gains) - res(Ta, Tb @ dn, gains)) / (2 * eps)
        np.testing.assert_allclose(Ja[:, :, i], num_a, atol=1e-7)
        np.testing.assert_allclose(Jb[:, :, i], num_b, atol=1e-7)
    for i in range(2):
        d = np.zeros((k, 2))
        d[:, i] = eps
        num_c = (res(Ta, Tb, gains + d) - res(Ta, Tb, gains - d)) / (2 * eps)
        np.testing.assert_allclose(Jc[:, :, i], num_c, atol=1e-7)
    # the independent batch reference's residual: the same value, its own gain Jacobian
    xa, xb, z = g.from_matrix(Ta), g.from_matrix(Tb), g.from_matrix(Z)
    err, _jac, jac_c = calibrated_odometry_residual(xa, xb, z, gains)
    np.testing.assert_allclose(err, res(Ta, Tb, gains), atol=1e-12)
    for i in range(2):
        d = np.zeros((k, 2))
        d[:, i] = eps
        up = calibrated_odometry_residual(xa, xb, z, gains + d)[0]
        dn = calibrated_odometry_residual(xa, xb, z, gains - d)[0]
        np.testing.assert_allclose(jac_c[:, :, i], (up - dn) / (2 * eps), atol=1e-7)


def test_one_robots_gains_are_found_and_do_not_pull_the_map():
    scene = simulate_fleet(FleetSceneConfig(seed=100))
    clean = scene.measurements_of(ROBOTS)
    yaw, speed = 0.08, -0.06
    distorted = _commanded(clean, 2, yaw, speed)
    est = _run(scene, distorted, SIGMA)
    gains = est.odometry_gains()
    (g2, vg2), (k2, vk2) = gains[2]
    assert abs(g2 - yaw) < 3 * math.sqrt(vg2) and math.sqrt(vg2) < 0.03
    assert abs(k2 - speed) < 3 * math.sqrt(vk2) and math.sqrt(vk2) < 0.03
    for r in (1, 3):
        for mean, var in gains[r]:
            assert abs(mean) < 3 * math.sqrt(var)
    assert landmark_rmse(scene, est) < 1.5 * landmark_rmse(scene, _run(scene, clean, None))
    assert est.store.calibrations() == [
        n for r in ROBOTS for n in (yaw_rate_gain_name(r), speed_gain_name(r))
    ]


def test_a_rebuild_gives_the_same_map_and_gains():
    scene = simulate_fleet(FleetSceneConfig(seed=101, duration=30.0))
    est = _run(scene, scene.measurements_of(ROBOTS), SIGMA)
    names, mean, cov = est.landmark_map()
    gains = est.odometry_gains()
    assert est.checkpoint_stamps  # the rebuild starts from a checkpoint; then a full replay
    est.rebuild()
    names2, mean2, cov2 = est.landmark_map()
    assert names2 == names and est.odometry_gains() == gains
    np.testing.assert_array_equal(mean2, mean)
    np.testing.assert_array_equal(cov2, cov)
    est.rebuild(full=True)
    assert est.last_rebuild_from is None
    np.testing.assert_array_equal(est.landmark_map()[1], mean)
    assert est.odometry_gains() == gains


@pytest.mark.slow
def test_the_fleet_map_stays_consistent_with_the_gain_states():
    """Seeded Monte Carlo, 8 of test_fleet's scenes (seeds 100-107; 3 robots, 60 s, odometry
    without gains), the gain states on: the NEES of all landmarks jointly, of the robots'
    final poses and of the six gains, each summed over the runs, inside the 95 % chi-square
    band of its summed dof."""
    runs = 8
    totals = {"landmarks": [0.0, 0], "poses": [0.0, 0], "gains": [0.0, 0]}
    for seed in range(runs):
        scene = simulate_fleet(FleetSceneConfig(seed=100 + seed))
        est = _run(scene, scene.measurements_of(ROBOTS), SIGMA)
        add_map_and_pose_nees(scene, est, ROBOTS, totals)
        for pair in est.odometry_gains().values():
            for value, var in pair:
                totals["gains"][0] += value * value / var
                totals["gains"][1] += 1
    for total, dof in totals.values():
        assert chi2_quantile(0.025, dof) <= total <= chi2_quantile(0.975, dof), (total, dof)


def test_bad_gain_settings_are_refused():
    start = {1: np.zeros(3)}
    for bad in (0.0, -0.1, math.nan, math.inf, True, "0.1"):
        with pytest.raises(FleetInputError, match="odometry_gain_sigma"):
            FleetConfig(robots=(1,), start_poses=start, odometry_gain_sigma=bad)  # type: ignore[arg-type]
    assert FleetConfig(robots=(1,), start_poses=start).odometry_gain_sigma is None


def test_the_store_refuses_gains_where_they_do_not_apply():
    store = SparseTransformStore(dim=2)
    store.add_calibration("g", 0.1)
    store.add_calibration("k", 0.1)
    step = UncertainTransform(SE2(1.0, 0.0, 0.1), np.diag([1e-3, 1e-3, 1e-4]))
    store.add_relation("a", "b", step)
    point = UncertainTransform.from_information(SE2(1.0, 0.0, 0.0), np.diag([1e3, 1e3, 0.0]))
    cases = [
        (("a", "c", step, ("g", "g")), "must differ"),
        (("a", "c", step, ("g", "x")), "no calibration named"),
        (("a", "c", step, "g"), "need \\(yaw-rate gain, speed gain\\)"),
        (("a", "b", step, ("g", "k")), "known frame to a new one"),
        (("x", "y", step, ("g", "k")), "known frame to a new one"),
        (("a", "p", point, ("g", "k")), "full information"),
    ]
    for (parent, child, rel, names), match in cases:
        with pytest.raises(ValueError, match=match):
            store.add_relation(parent, child, rel, odometry_gains=names)  # type: ignore[arg-type]
        assert not store.has_frame(child) or child == "b"
    with pytest.raises(ValueError, match="not both"):
        store.add_relation("a", "c", step, range_bias="g", odometry_gains=("g", "k"))
    assert store.add_relation("a", "c", step, odometry_gains=("g", "k")).accepted
    with pytest.raises(ValueError, match="marginalizing it is not supported"):
        store.marginalize("c")


def test_the_replay_refuses_a_bad_odometry_gain(capsys):
    from test_mrclam import dataset6_path

    from orasis_uncertainty.apps import replay

    data = str(dataset6_path())
    assert replay.main([data, "--robot", "1", "--odometry-gain", "0.1", "--quiet"]) == 2
    assert "--odometry-gain needs --robots" in capsys.readouterr().err
    for bad in ("-0.1", "nan", "inf"):
        assert replay.main([data, "--robots", "1,2", "--odometry-gain", bad, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "--odometry-gain must be 0 (no state) or a positive number" in err
    args = [data, "--robots", "1,2", "--offline", "--batch-odometry-gain", "0.1", "--quiet"]
    assert replay.main(args) == 2
    assert "--batch-odometry-gain needs --batch-range-bias" in capsys.readouterr().err
