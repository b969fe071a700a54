"""Seeded Monte Carlo: the estimator's covariances match its errors in the simulated world.

Each case runs the simulator (2D or 3D, position-only or full-pose beacons, readings at 4 or
20 Hz, sensor and motion noise scaled from x0.1 to x3 of the defaults) into an estimator with
every default except the reading model of the simulator's sensor (range-bearing, evaluated at
the predicted reading), and takes two joint NEES per run against the truth
(``simulation.consistency``): *relative* (every beacon relative to the first, jointly) and
*absolute* (every beacon in odom, jointly). A run's joint NEES is chi-square with the run's
joint dof, runs are independent, so the sum over a case's runs is chi-square with the summed
dof; the two statistics of every case must lie in their two-sided band, and so must the sums
pooled over all cases. The bands are family-wise: with ``CHECKS`` checks, each one has
confidence 1 - 0.05 / CHECKS (Bonferroni), so that a consistent estimator passes all of them
with at least 95 % probability. Seeds 1..runs; sample counts are in ``CASES``.

Without the reading model (the readings' covariances as the simulator reports them, at the
measured range: the estimator before the reading model existed) the 20 Hz, low-motion-noise
and 3D full-pose cases fall above their bands: ``test_as_given_readings_are_overconfident``
keeps that evidence (the test has the power to see the bias it guards against).

The simulator is also checked against itself in 3D (the 2D checks are in test_simulator.py):
its reported odometry covariance against the spread of its own truth, and its readings'
reported covariances against their errors.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from orasis_uncertainty.simulation.consistency import (
    Case,
    RunNees,
    chi2_band,
    run_case,
    summarize,
)
from orasis_uncertainty.simulation.simulator import SimConfig
from orasis_uncertainty.simulation.spatial import Simulation3D
from orasis_uncertainty.uncertainty.statistics import nees_band

#: (case, seeded runs, simulated seconds per run)
CASES = [
    (Case(), 3, 20.0),
    (Case(observation_rate=20.0), 2, 10.0),
    (Case(full_pose_fraction=1.0), 2, 20.0),
    (Case(sensor_scale=3.0), 3, 30.0),
    (Case(sensor_scale=0.1), 2, 20.0),
    (Case(sensor_scale=3.0, motion_scale=0.1), 2, 20.0),
    (Case(motion_scale=3.0), 2, 20.0),
    (Case(dim=3), 2, 20.0),
    (Case(dim=3, full_pose_fraction=1.0, observation_rate=20.0), 1, 10.0),
    (Case(dim=3, sensor_scale=3.0, motion_scale=0.1), 2, 30.0),
]

#: Two statistics per case, plus the two pooled ones.
CHECKS = 2 * len(CASES) + 2
CONFIDENCE = 1.0 - 0.05 / CHECKS

_RESULTS: dict[str, list[RunNees]] = {}


def _runs(case: Case, runs: int, duration: float) -> list[RunNees]:
    key = f"{case.label()} {runs} {duration}"
    if key not in _RESULTS:
        _RESULTS[key] = run_case(case, range(1, runs + 1), duration)
    return _RESULTS[key]


def _report(summaries) -> str:
    return "; ".join(
        f"{s.statistic} {s.nees_per_dof:.3f} not in [{s.band[0]:.3f}, {s.band[1]:.3f}] "
        f"({s.dof} dof, {s.runs} runs)"
        for s in summaries
        if not s.inside
    )


@pytest.mark.slow
@pytest.mark.parametrize(("case", "runs", "duration"), CASES, ids=[c.label() for c, _, _ in CASES])
def test_joint_nees_of_the_case_is_inside_its_band(case, runs, duration):
    summaries = summarize(_runs(case, runs, duration), CONFIDENCE)
    assert all(s.inside for s in summaries), _report(summaries)


@pytest.mark.slow
def test_joint_nees_pooled_over_every_case_is_inside_its_band():
    every = [r for case, runs, duration in CASES for r in _runs(case, runs, duration)]
    summaries = summarize(every, CONFIDENCE)
    assert all(s.inside for s in summaries), _report(summaries)


@pytest.mark.slow
def test_as_given_readings_are_overconfident():
    # The bias the reading model removes: readings weighed with the covariance at the
    # measured range. 2D, sensor noise x3 (the bias grows with the slope of sigma_r),
    # 2 runs of 20 s (seeds 1..2): both statistics above the 95 % band.
    case = Case(sensor_scale=3.0, reading_model="as_given")
    summaries = summarize(run_case(case, range(1, 3), 20.0))
    assert all(s.nees_per_dof > s.band[1] for s in summaries), summaries


def test_chi2_band_is_the_two_sided_quantile_band():
    low, high = chi2_band(100)
    assert 0.70 < low < 0.75 and 1.28 < high < 1.32
    np.testing.assert_allclose(chi2_band(30), np.array(nees_band(30, 1)) / 30)


@pytest.mark.slow
def test_spatial_simulator_odometry_covariance_matches_the_spread_of_its_truth():
    # 150 seeded runs (seeds 0..149) of 4 s at 20 Hz, motion noise 2x the defaults' sigma:
    # NEES of the dead-reckoned pose against the true one (right error, 6 dof); the mean must
    # lie in the 95 % chi-square band of 150 independent trials.
    nees = []
    base = SimConfig(observation_rate=0.5)
    for seed in range(150):
        cfg = replace(
            base,
            seed=seed,
            k_along=4 * base.k_along,
            k_lateral=4 * base.k_lateral,
            k_turn=4 * base.k_turn,
            k_drift=4 * base.k_drift,
        )
        sim = Simulation3D(cfg)
        for _ in range(80):
            step = sim.step()
        err = (step.odometry.inverse() @ sim.true_odom).log()
        nees.append(float(err @ np.linalg.solve(step.odometry_right_cov, err)))
    low, high = nees_band(6, len(nees))
    assert low <= np.mean(nees) <= high, np.mean(nees)


def test_spatial_simulator_readings_match_their_reported_covariance():
    # Every reading of a 60 s seeded run (seed 2, half the beacons full-pose): 3-dof NEES of
    # the measured position against the true relative position, and 3-dof NEES of the
    # orientation of full-pose readings, each mean inside its 95 % band.
    sim = Simulation3D(SimConfig(seed=2, full_pose_fraction=0.5))
    pos, rot = [], []
    for _ in range(int(60 * sim.config.rate)):
        step = sim.step()
        inv = step.truth.inverse()
        poses = dict(zip(sim.beacon_names, sim.beacon_poses, strict=True))
        for ob in step.observations:
            true_rel = inv @ poses[ob.beacon]
            e = np.asarray(ob.mean.translation) - np.asarray(true_rel.translation)
            pos.append(float(e @ np.linalg.solve(ob.parent_cov[:3, :3], e)))
            if ob.full_pose:
                phi = (true_rel.inverse() @ ob.mean).log()[3:]
                rot.append(float(phi @ phi) / sim.config.yaw_sigma**2)
                assert not ob.transform().is_partial
            else:
                assert ob.transform().is_partial
    assert len(pos) > 500 and len(rot) > 100
    low, high = nees_band(3, len(pos))
    assert low <= np.mean(pos) <= high, np.mean(pos)
    low, high = nees_band(3, len(rot))
    assert low <= np.mean(rot) <= high, np.mean(rot)
