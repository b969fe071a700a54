"""The fleet estimator's per-robot camera range bias (``FleetConfig.range_bias_sigma``): a
range offset in one robot's readings is found as that robot's bias and does not pull the map;
without offsets the biases stay near zero and the fleet map stays consistent (seeded Monte
Carlo); bad settings are refused; a rebuild from the log gives the same map."""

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
    LandmarkReading,
    Measurement,
    RobotReading,
    range_bias_name,
)
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet
from orasis_uncertainty.uncertainty.statistics import chi2_quantile

ROBOTS = (1, 2, 3)
SIGMA = 0.1  # m, the bias prior: a camera's range calibration off by up to ~10-20 cm


def _longer(measurements: list[Measurement], robot: int, offset: float) -> list[Measurement]:
    """``offset`` [m] added to the range of every reading ``robot`` makes (both kinds)."""
    out: list[Measurement] = []
    for m in measurements:
        if isinstance(m, LandmarkReading | RobotReading) and m.robot == robot:
            p = np.asarray(m.point, dtype=float)
            m = dataclasses.replace(m, point=p * (1.0 + offset / np.linalg.norm(p)))
        out.append(m)
    return out


def _run(scene, measurements, sigma: float | None) -> FleetEstimator:
    est = FleetEstimator(scene.fleet_config(ROBOTS, range_bias_sigma=sigma))
    for m in measurements:
        est.add(m)
    return est


def test_a_range_offset_of_one_robot_is_found_and_does_not_pull_the_map():
    scene = simulate_fleet(FleetSceneConfig(seed=100))
    clean = scene.measurements_of(ROBOTS)
    offset = 0.15
    shifted = _longer(clean, 2, offset)
    with_bias = _run(scene, shifted, SIGMA)
    biases = with_bias.range_biases()
    mean, var = biases[2]
    assert abs(mean - offset) < 3 * math.sqrt(var) and math.sqrt(var) < 0.03
    for r in (1, 3):
        assert abs(biases[r][0]) < 3 * math.sqrt(biases[r][1])
    plain_clean = landmark_rmse(scene, _run(scene, clean, None))
    assert landmark_rmse(scene, with_bias) < 1.2 * plain_clean
    assert landmark_rmse(scene, _run(scene, shifted, None)) > landmark_rmse(scene, with_bias)


def test_without_offsets_the_biases_stay_near_zero_and_a_rebuild_gives_the_same_map():
    scene = simulate_fleet(FleetSceneConfig(seed=101, duration=30.0))
    est = _run(scene, scene.measurements_of(ROBOTS), SIGMA)
    for mean, var in est.range_biases().values():
        assert abs(mean) < 3 * math.sqrt(var)
    names, mean, cov = est.landmark_map()
    biases = est.range_biases()
    assert est.checkpoint_stamps  # the rebuild starts from a checkpoint; then a full replay
    est.rebuild()
    names2, mean2, cov2 = est.landmark_map()
    assert names2 == names
    np.testing.assert_array_equal(mean2, mean)
    np.testing.assert_array_equal(cov2, cov)
    assert est.range_biases() == biases
    assert est.store.calibrations() == [range_bias_name(r) for r in ROBOTS]
    est.rebuild(full=True)
    assert est.last_rebuild_from is None
    np.testing.assert_array_equal(est.landmark_map()[1], mean)
    assert est.range_biases() == biases


@pytest.mark.slow
def test_the_fleet_map_stays_consistent_with_the_bias_state():
    """Seeded Monte Carlo, the 12 scenes of test_fleet's (3 robots, 60 s, unbiased
    readings), the bias state on: the NEES of all landmarks jointly, of the robots' final
    poses and of the three biases, each summed over the runs, inside the 95 % chi-square band
    of its summed dof."""
    runs = 12
    totals = {"landmarks": [0.0, 0], "poses": [0.0, 0], "biases": [0.0, 0]}
    for seed in range(runs):
        scene = simulate_fleet(FleetSceneConfig(seed=100 + seed))
        est = _run(scene, scene.measurements_of(ROBOTS), SIGMA)
        add_map_and_pose_nees(scene, est, ROBOTS, totals)
        for b, var in est.range_biases().values():
            totals["biases"][0] += b * b / var
            totals["biases"][1] += 1
    for total, dof in totals.values():
        assert chi2_quantile(0.025, dof) <= total <= chi2_quantile(0.975, dof), (total, dof)


def test_bad_range_bias_settings_are_refused():
    start = {1: np.zeros(3)}
    for bad in (0.0, -0.1, math.nan, math.inf, True, "0.1"):
        with pytest.raises(FleetInputError, match="range_bias_sigma"):
            FleetConfig(robots=(1,), start_poses=start, range_bias_sigma=bad)  # type: ignore[arg-type]
    assert FleetConfig(robots=(1,), start_poses=start).range_bias_sigma is None


def test_cooperative_replay_with_the_bias_state_is_at_the_biased_batch_optimum():
    from pathlib import Path

    from test_mrclam import dataset6_path

    from orasis_uncertainty.apps.replay_fleet import run_fleet_offline
    from orasis_uncertainty.datasets.mrclam_fleet import build_fleet_stream
    from orasis_uncertainty.datasets.mrclam_stream import ReplayOptions

    options = ReplayOptions(dataset=Path(dataset6_path()), robot=1, duration=120.0)
    fleet = build_fleet_stream(options, (1, 2, 4))
    summary = run_fleet_offline(fleet, batch_reference=True, progress=False, range_bias_sigma=SIGMA)
    b = summary["range_bias"]
    assert b["prior_sigma_m"] == SIGMA and set(b["range_bias_m"]) == {"1", "2", "4"}
    assert all(0.0 < sd < SIGMA for sd in b["range_bias_sd_m"].values())
    # the reference is the batch optimum of the same model (a range bias per robot)
    assert set(summary["batch_reference"]["range_bias_m"]) == {"1", "2", "4"}
    assert summary["batch_reference"]["estimator_minus_batch_rms_m"] < 0.03


def test_the_replay_refuses_a_bad_range_bias(capsys):
    from test_mrclam import dataset6_path

    from orasis_uncertainty.apps import replay

    data = str(dataset6_path())
    assert replay.main([data, "--robot", "1", "--range-bias", "0.1", "--quiet"]) == 2
    assert "--range-bias needs --robots" in capsys.readouterr().err
    for bad in ("-0.1", "nan", "inf"):
        assert replay.main([data, "--robots", "1,2", "--range-bias", bad, "--quiet"]) == 2
        assert "--range-bias must be 0 (no state) or a positive number" in capsys.readouterr().err


def test_garbage_is_refused_with_the_bias_state_unchanged():
    from test_fleet import _garbage

    scene = simulate_fleet(FleetSceneConfig(duration=20.0))
    est = _run(scene, scene.measurements_of(ROBOTS), SIGMA)
    names, mean, cov = est.landmark_map()
    biases, counts = est.range_biases(), est.counts()
    for bad in _garbage(scene):
        with pytest.raises(FleetInputError):
            est.add(bad)  # type: ignore[arg-type]
    names2, mean2, cov2 = est.landmark_map()
    assert names2 == names and est.counts() == counts and est.range_biases() == biases
    np.testing.assert_array_equal(mean2, mean)
    np.testing.assert_array_equal(cov2, cov)
