"""Recovery of the Estimator from unmodelled motion (a slip, a kidnap): gated readings of
several beacons that agree on one correction of the base pose are admitted; a lone outlier or
readings that disagree stay rejected. No ROS.

The simulation (seeded): 8 position-only beacons on a circle of radius 4.5 m, a robot driving
a circle of radius 1.5 m at 0.3 m/s (yaw rate 0.2 rad/s, 0.1 s steps, odometry noise sigma 3 mm
and 2 mrad per step, as declared), one reading per step (round robin), sigma 5 cm per axis.
The odom frame is the world frame (the estimator anchors odom at the start pose).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

BEACONS = {
    f"b{i}": 4.5 * np.array([math.cos(2 * math.pi * i / 8), math.sin(2 * math.pi * i / 8)])
    for i in range(8)
}
DT = 0.1
SPEED, YAW_RATE = 0.3, 0.2
SIGMA_T, SIGMA_R = 0.003, 0.002  # odometry noise per step
SIGMA_OBS = 0.05
Q_STEP = np.diag([SIGMA_T**2, SIGMA_T**2, SIGMA_R**2])


def point(p: np.ndarray) -> UncertainTransform:
    info = np.diag([1 / SIGMA_OBS**2, 1 / SIGMA_OBS**2, 0.0])
    return UncertainTransform.from_information(SE2(float(p[0]), float(p[1]), 0.0), info)


def simulate(
    steps: int = 300,
    seed: int = 2,
    slip_at: int | None = None,
    slip: SE2 | None = None,
    bad: dict[int, np.ndarray] | None = None,
    order: list[str] | None = None,
    **config,
):
    """Run the estimator through the simulation; return (estimator, true base poses, log).

    ``slip_at``: the odometry of that step reports ``slip`` on top of the true motion (the
    robot did not move so): unmodelled motion error. ``bad``: step -> offset added to that
    step's reading (an outlier). ``order``: beacons read in turn (default all eight)."""
    rng = np.random.default_rng(seed)
    est = Estimator(EstimatorConfig(**config))
    names = order or list(BEACONS)
    pose = SE2(0.0, -1.5, 0.0)  # true base in the world (= odom) frame
    est.odometry(UncertainTransform(pose, np.eye(3) * 1e-9), 0.0)
    truth, outcomes = [], []
    step_motion = SE2(SPEED * DT, 0.0, YAW_RATE * DT)
    for k in range(steps):
        t = (k + 1) * DT
        noise = rng.multivariate_normal(np.zeros(3), Q_STEP)
        true_motion = step_motion @ SE2.exp(noise)
        pose = pose @ true_motion
        reported = step_motion if slip_at != k else step_motion @ (slip or SE2(0.0, 0.0, 0.3))
        est.odometry_increment(UncertainTransform(reported, Q_STEP), t)
        name = names[k % len(names)]
        local = pose.inverse().rotation @ (BEACONS[name] - pose.translation)
        local = local + rng.normal(0.0, SIGMA_OBS, 2)
        if bad and k in bad:
            local = local + bad[k]
        outcomes.append((k, est.observe("base_link", name, point(local), t + 0.01)))
        truth.append(pose)
    return est, truth, outcomes


def base_error(est: Estimator, true_pose: SE2) -> tuple[float, float]:
    """(position error [m], |heading error| [rad]) of the base estimate in odom."""
    m = est.relation("odom", "base_link").mean
    err = true_pose.inverse() @ m
    return float(np.hypot(err.x, err.y)), abs(float(err.theta))


def state(est: Estimator) -> list:
    """Every beacon estimate and the base pose, exactly (for bitwise comparisons)."""
    out = []
    for name in sorted(est.beacons):
        r = est.relation("odom", name)
        out.append((name, r.mean.to_array().tobytes(), np.asarray(r.information).tobytes()))
    b = est.relation("odom", "base_link")
    out.append(("base", b.mean.to_array().tobytes(), np.asarray(b.cov).tobytes()))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    "slip",
    [SE2(0.0, 0.0, 0.3), SE2(0.0, 0.8, 0.0)],
    ids=["heading_0.3rad", "lateral_0.8m"],
)
def test_burst_of_consistent_gated_readings_after_a_slip_recovers_near_truth(slip):
    est, truth, outcomes = simulate(slip_at=150, slip=slip)
    assert est.warnings["recovery"] == 1
    # the readings after the slip were gated until three beacons agreed, then admitted
    # (a reading gated by chance before the slip, at the gate's 0.3 %, stays refused)
    gated = [k for k, o in outcomes if o.reason == "gated" and 150 <= k < 160]
    assert gated == [150, 151]
    [(k_rec, rec)] = [(k, o) for k, o in outcomes if o.reason == "recovery"]
    assert rec.accepted and k_rec == 152
    assert est.warnings["recovered_observation"] == 2
    assert "agree on one base offset" in rec.detail
    # right after and at the end the base is back where it is, within the filter's noise
    pos, head = base_error(est, truth[-1])
    assert pos < 0.1 and head < 0.02
    # and the estimator reports that as consistent: the error within its 3-sigma region
    b = est.relation("odom", "base_link")
    xi = (b.mean.inverse() @ truth[-1]).log()
    assert float(xi @ np.linalg.solve(b.cov, xi)) < 14.2  # chi2(3) at 0.997
    assert sum(not o.accepted for k, o in outcomes if k > k_rec) <= 2
    # without the recovery the same run stays lost: every later reading gated
    off, truth_off, out_off = simulate(slip_at=150, slip=slip, recovery=False)
    assert off.warnings["recovery"] == 0
    assert [k for k, o in out_off if k >= 150 and o.reason == "gated"] == list(range(150, 300))
    pos_off, head_off = base_error(off, truth_off[-1])
    assert pos_off > 0.5 or head_off > 0.25


@pytest.mark.slow
def test_a_single_outlier_stays_rejected_and_changes_nothing():
    bad = {150: np.array([2.0, -1.0])}
    est, _, outcomes = simulate(bad=bad)
    assert [k for k, o in outcomes if not o.accepted] == [150]
    assert est.rejected["gated"] == 1 and est.warnings["recovery"] == 0
    off, _, _ = simulate(bad=bad, recovery=False)
    assert state(est) == state(off)


@pytest.mark.slow
@pytest.mark.parametrize("count", [6, 100])
def test_mutually_inconsistent_gated_readings_stay_rejected(monkeypatch, count):
    # every reading from step 150 on moved by 1.5 m in a random direction: each is gated,
    # the joint test runs on the growing (nested) set from the third beacon on and never
    # passes, also over a long stream (a test per reading on fresh triples would pass ~1 %)
    rng = np.random.default_rng(7)
    angles = rng.uniform(0, 2 * math.pi, count)
    bad = {150 + i: 1.5 * np.array([math.cos(a), math.sin(a)]) for i, a in enumerate(angles)}
    tested = []
    joint_test = Estimator._compatible
    monkeypatch.setattr(
        Estimator, "_compatible", lambda self, r: tested.append(len(r)) or joint_test(self, r)
    )
    est, _, outcomes = simulate(bad=bad, steps=150 + count)
    sizes = [min(n, 8) for n in range(3, count + 1)]  # at most the newest 8 are kept
    assert tested == sizes
    monkeypatch.undo()
    refused = [k for k, o in outcomes if not o.accepted]
    assert refused == sorted(bad)
    assert est.warnings["recovery"] == 0 and est.warnings["recovered_observation"] == 0
    off, _, _ = simulate(bad=bad, steps=150 + count, recovery=False)
    assert state(est) == state(off)


@pytest.mark.slow
def test_consistent_readings_of_too_few_beacons_are_not_enough():
    # after the slip only two beacons are read: no recovery with the default minimum of 3,
    # recovery with recovery_min_beacons=2 (two position readings still over-determine it)
    order = ["b0", "b2"]
    est, _, out = simulate(slip_at=150, order=order, steps=200)
    assert est.warnings["recovery"] == 0
    assert [k for k, o in out if k >= 150 and o.reason == "gated"] == list(range(150, 200))
    two, truth, _ = simulate(slip_at=150, order=order, steps=200, recovery_min_beacons=2)
    assert two.warnings["recovery"] == 1
    pos, head = base_error(two, truth[-1])
    assert pos < 0.1 and head < 0.02


@pytest.mark.slow
def test_gated_readings_older_than_the_span_are_not_pooled():
    # one reading per 2 s after the slip: with a span of 3 s at most two candidates are
    # pooled (never three beacons), with 10 s the third reading recovers
    order = ["b0", "b3", "b6", "b1"]

    def sparse(span):
        rng = np.random.default_rng(3)
        est = Estimator(EstimatorConfig(recovery_span=span))
        pose = SE2(0.0, -1.5, 0.0)
        est.odometry(UncertainTransform(pose, np.eye(3) * 1e-9), 0.0)
        step = SE2(SPEED * DT, 0.0, YAW_RATE * DT)
        for k in range(250):
            pose = pose @ step @ SE2.exp(rng.multivariate_normal(np.zeros(3), Q_STEP))
            est.odometry_increment(
                UncertainTransform(step @ SE2(0, 0, 0.3 * (k == 150)), Q_STEP), (k + 1) * DT
            )
            if k < 150 or k % 20 == 0:
                name = order[k % 4] if k < 150 else order[(k // 20) % 4]
                local = pose.inverse().rotation @ (BEACONS[name] - pose.translation)
                est.observe(
                    "base_link",
                    name,
                    point(local + rng.normal(0, SIGMA_OBS, 2)),
                    (k + 1) * DT + 0.01,
                )
        return est

    assert sparse(3.0).warnings["recovery"] == 0
    assert sparse(10.0).warnings["recovery"] == 1


@pytest.mark.slow
def test_without_gating_the_recovery_changes_nothing_bitwise():
    est, _, outcomes = simulate(steps=200)
    assert est.rejected["gated"] == 0 and all(o.accepted for _, o in outcomes)
    off, _, _ = simulate(steps=200, recovery=False)
    assert state(est) == state(off)
    assert est.accepted == off.accepted and est.warnings == off.warnings


@pytest.mark.slow
def test_recovery_in_3d_with_position_only_beacons():
    rng = np.random.default_rng(5)
    est = Estimator(EstimatorConfig(dim=3))
    beacons = {
        f"c{i}": np.array([4 * math.cos(i), 4 * math.sin(i), 0.5 * (i % 3)]) for i in range(6)
    }
    pose = SE3.identity()
    est.odometry(UncertainTransform(pose, np.eye(6) * 1e-9), 0.0)
    step = SE3.from_xyz_rpy(0.03, 0.0, 0.0, 0.0, 0.0, 0.02)
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) / SIGMA_OBS**2
    Q6 = np.diag([SIGMA_T**2] * 3 + [SIGMA_R**2] * 3)
    names = list(beacons)
    for k in range(160):
        pose = pose @ step
        slip = SE3.from_xyz_rpy(0, 0, 0, 0, 0, 0.3) if k == 100 else SE3.identity()
        est.odometry_increment(UncertainTransform(step @ slip, Q6), (k + 1) * DT)
        name = names[k % 6]
        local = pose.rotation.T @ (beacons[name] - pose.translation) + rng.normal(0, SIGMA_OBS, 3)
        ut = UncertainTransform.from_information(
            SE3.from_rotation_translation(np.eye(3), local), info
        )
        est.observe("base_link", name, ut, (k + 1) * DT + 0.01)
    assert est.warnings["recovery"] == 1
    err = (pose.inverse() @ est.relation("odom", "base_link").mean).log()
    assert np.linalg.norm(err[:3]) < 0.1 and np.linalg.norm(err[3:]) < 0.03


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("recovery", 1),
        ("recovery", "yes"),
        ("recovery_probability", 0.0),
        ("recovery_probability", 1.0),
        ("recovery_probability", math.nan),
        ("recovery_probability", True),
        ("recovery_span", 0.0),
        ("recovery_span", -1.0),
        ("recovery_span", math.inf),
        ("recovery_span", "5"),
        ("recovery_min_beacons", 1),
        ("recovery_min_beacons", 2.5),
        ("recovery_min_beacons", True),
    ],
)
def test_bad_recovery_settings_raise_naming_the_parameter(name, value):
    with pytest.raises(ValueError, match=name):
        Estimator(EstimatorConfig(**{name: value}))
    est = Estimator()
    with pytest.raises(ValueError, match=name):
        est.set_config(**{name: value})


def test_switching_recovery_off_at_run_time_forgets_the_candidates():
    est, _, outcomes = simulate(steps=152, slip_at=150)
    assert [k for k, o in outcomes if o.reason == "gated"][-2:] == [150, 151]
    assert [g.stamp for g in est._pending][-2:] == pytest.approx([15.11, 15.21])
    est.set_config(recovery=False)
    assert est._pending == []


def test_node_declares_the_recovery_parameters_with_the_estimator_defaults():
    from orasis_uncertainty.ros import estimator_node as node
    from orasis_uncertainty.ros import estimator_parameters as parameters

    specs = {spec.name: spec for spec in node.PARAMETERS}
    config = EstimatorConfig()
    for name in ("recovery", "recovery_probability", "recovery_span", "recovery_min_beacons"):
        assert specs[name].default == getattr(config, name), name
        assert type(specs[name].default) is type(getattr(config, name)), name
        assert parameters.LIVE_CONFIG[name] == name  # changeable at run time, validated
    assert specs["recovery_span"].unit == "s"


@pytest.mark.slow
def test_joint_test_statistic_is_chi_square_with_readings_dof_minus_pose_dof():
    # Monte Carlo (200 seeded draws of three readings of distinct beacons at the true pose,
    # after an unmodelled 0.3 rad slip): the summed sequential squared innovation of the
    # trial with a diffuse offset prior, relinearized once, has the chi-square(6 - 3) mean
    # and tail. Standard error of the mean sqrt(6 / 200) = 0.17; the map is one fixed draw
    # (its error, ~6 % of the readings' variance, is not resampled).
    from orasis_uncertainty.uncertainty.statistics import chi2_quantile

    est, truth, _ = simulate(steps=150)
    est.odometry_increment(UncertainTransform(SE2(0.0, 0.0, 0.3), np.eye(3) * 1e-9), 15.05)
    pose = truth[-1]
    rng = np.random.default_rng(11)
    chi2 = []
    for _ in range(200):
        names = rng.choice(list(BEACONS), 3, replace=False)
        readings = []
        for name in map(str, names):
            local = pose.inverse().rotation @ (BEACONS[name] - pose.translation)
            readings.append((name, point(local + rng.normal(0.0, SIGMA_OBS, 2))))
        first = est._joint_test(readings, SE2.identity())
        value, dof, offset = est._joint_test(readings, first[2].mean)
        assert dof == 6
        chi2.append(value)
        # the offset found is the slip (to the readings' noise)
        assert abs(offset.mean.theta + 0.3) < 0.05
    chi2 = np.array(chi2)
    assert 2.5 < chi2.mean() < 3.6
    assert 0.90 < np.mean(chi2 <= chi2_quantile(0.95, 3)) < 0.99


@pytest.mark.slow
@pytest.mark.parametrize(
    "slip", [SE2(0.0, 0.0, 1.5), SE2(3.0, 2.0, 0.8)], ids=["heading_1.5rad", "kidnap_3.6m_0.8rad"]
)
def test_large_slips_and_kidnaps_recover_within_a_few_readings(slip):
    # the first pass linearizes at the lost pose; the passes that follow relinearize at the
    # previous offset, so a larger offset may need more readings before the test passes
    est, truth, outcomes = simulate(slip_at=150, slip=slip, steps=220)
    assert est.warnings["recovery"] == 1
    gated = [k for k, o in outcomes if k >= 150 and o.reason == "gated"]
    assert len(gated) <= 6 and gated[-1] < 160
    pos, head = base_error(est, truth[-1])
    assert pos < 0.1 and head < 0.02
