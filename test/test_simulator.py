"""The simulator: a seeded scene whose reported covariances are honest (seeded Monte Carlo),
and the ``simulator`` executable on a ROS graph (launchless harness)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.simulation.simulator import SimConfig, Simulation
from orasis_uncertainty.uncertainty.statistics import nees_band


def test_same_seed_same_run_other_seed_other_run():
    a = Simulation(SimConfig(seed=5))
    b = Simulation(SimConfig(seed=5))
    c = Simulation(SimConfig(seed=6))
    sa = [a.step() for _ in range(50)]
    sb = [b.step() for _ in range(50)]
    sc = [c.step() for _ in range(50)]
    np.testing.assert_array_equal(a.beacon_poses, b.beacon_poses)
    np.testing.assert_array_equal(sa[-1].truth, sb[-1].truth)
    assert not np.allclose(a.beacon_poses, c.beacon_poses)
    assert not np.allclose(sa[-1].truth, sc[-1].truth)


def test_scene_respects_area_and_separation():
    sim = Simulation(SimConfig(seed=3, num_beacons=12, area=10.0, min_separation=1.5))
    xy = sim.beacon_poses[:, :2]
    assert np.all(np.abs(xy) <= 5.0)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    assert d[~np.eye(12, dtype=bool)].min() >= 1.5


@pytest.mark.slow
def test_odometry_covariance_is_honest_over_200_seeded_runs():
    # 200 runs (seeds 0..199) of 6 s at 20 Hz; NEES of the dead-reckoned pose against the
    # true pose (both in odom, right error, 3 dof): the mean must lie in the chi-square 95 %
    # band for 200 trials. Noise 2x the defaults so it is not trivially small.
    nees = []
    for seed in range(200):
        cfg = SimConfig(seed=seed, observation_rate=0.5, k_along=0.008, k_turn=0.01)
        sim = Simulation(cfg)
        for _ in range(120):
            step = sim.step()
        true_odom = sim.true_odom
        err = se2.log(se2.compose(se2.inverse(step.odometry), true_odom))
        b = np.eye(3)
        c, s = np.cos(step.odometry[2]), np.sin(step.odometry[2])
        b[:2, :2] = [[c, -s], [s, c]]
        right = b.T @ step.odometry_parent_cov @ b
        nees.append(float(err @ np.linalg.solve(right, err)))
    low, high = nees_band(3, 200)
    assert low <= np.mean(nees) <= high, np.mean(nees)


def test_covariance_grows_along_the_run():
    sim = Simulation(SimConfig(seed=1))
    traces = [np.trace(sim.step().odometry_parent_cov) for _ in range(100)]
    assert np.all(np.diff(traces) > 0)


def test_observations_are_consistent_and_in_range():
    # 2-dof NEES of the observed position against the true relative position, over every
    # observation of a 120 s seeded run (about 2,000 observations).
    cfg = SimConfig(seed=2, full_pose_fraction=0.5, max_range=4.0)
    sim = Simulation(cfg)
    nees, yaw_nees, count = [], [], 0
    for _ in range(int(120 * cfg.rate)):
        step = sim.step()
        if not step.observations:
            continue
        inv = se2.inverse(step.truth)
        poses = dict(zip(sim.beacon_names, sim.beacon_poses, strict=True))
        for ob in step.observations:
            rel = se2.compose(inv, poses[ob.beacon])
            assert np.hypot(rel[0], rel[1]) <= cfg.max_range
            e = ob.mean[:2] - rel[:2]
            nees.append(float(e @ np.linalg.solve(ob.parent_cov[:2, :2], e)))
            if ob.full_pose:
                yaw_nees.append(float(se2.wrap_angle(ob.mean[2] - rel[2]) ** 2 / cfg.yaw_sigma**2))
                assert not ob.transform().is_partial
            else:
                assert ob.parent_cov[2, 2] >= 1e6
                assert ob.transform().is_partial
            count += 1
    assert count > 1000
    low, high = nees_band(2, len(nees))
    assert low <= np.mean(nees) <= high
    low, high = nees_band(1, len(yaw_nees))
    assert low <= np.mean(yaw_nees) <= high


@pytest.mark.parametrize(
    "change",
    [
        {"rate": 0.0},
        {"num_beacons": 0},
        {"full_pose_fraction": 1.5},
        {"observation_rate": 50.0},
        {"base_frame": "odom"},
        {"k_along": -1.0},
        {"area": float("nan")},
    ],
)
def test_bad_settings_raise_value_error(change):
    with pytest.raises(ValueError):
        Simulation(dataclasses.replace(SimConfig(), **change))


@pytest.mark.slow
@pytest.mark.ros
def test_simulator_executable_publishes_odometry_observations_and_truth(ros, ros_process):
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    latched = QoSProfile(
        depth=20,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    odom = ros.collector(PoseWithCovarianceStamped, "odometry", 100)
    obs = ros.collector(Odometry, "observations", 100)
    truth = ros.collector(PoseStamped, "ground_truth/pose", 100)
    beacons = ros.collector(Odometry, "ground_truth/beacons", latched)
    origin = ros.collector(Odometry, "ground_truth/odom", latched)
    proc = ros_process(
        "simulator",
        params={
            "duration": 4.0,
            "time_scale": 4.0,
            "num_beacons": 4,
            "full_pose_fraction": 0.5,
            "wait_for_subscribers": 1,
        },
    )
    beacons.wait_for_count(4, timeout=30.0)
    (start,) = origin.wait_for_count(1, timeout=30.0)
    end = start.header.stamp.sec + 1e-9 * start.header.stamp.nanosec + 4.0

    def stamp(m) -> float:
        return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    # conditions with deadlines, never a count of what arrived in some time: the run ends at
    # the 4 s stamp (80 steps at 20 Hz), whatever the machine's load
    odom.wait_for(lambda m: stamp(m) >= end - 1e-6, timeout=60.0, what="the last odometry")
    truth.wait_for(lambda m: stamp(m) >= end - 1e-6, timeout=60.0, what="the last truth pose")
    assert proc.wait(timeout=30.0) == 0, proc.output
    msgs = odom.messages
    # The simulator starts once it sees our subscription, but under load our side may match
    # its writer a little later, so the first messages can be missed; from the first one
    # received, none may be missing (reliable) and the run must end at 4 s.
    assert len(msgs) >= 2
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in msgs]
    assert np.allclose(np.diff(stamps), 1.0 / 20.0, atol=1e-6)
    assert msgs[-1].pose.covariance[0] > msgs[0].pose.covariance[0] > 0.0
    assert all(m.header.frame_id == "odom" for m in msgs)
    seen = obs.messages
    assert seen, "no observations"
    assert all(m.header.frame_id == "base_link" for m in seen)
    assert {m.child_frame_id for m in seen} <= {f"beacon_{i}" for i in range(4)}
    truth_stamps = [stamp(m) for m in truth.messages]
    assert len(truth_stamps) >= 2
    assert stamps[-1] == pytest.approx(end)
    assert np.allclose(np.diff(truth_stamps), 1.0 / 20.0, atol=1e-6)
    assert truth_stamps[-1] == pytest.approx(stamps[-1])


@pytest.mark.ros
def test_simulator_executable_refuses_a_bad_parameter_with_exit_code_2(ros_process):
    proc = ros_process("simulator", params={"rate": -1.0})
    assert proc.wait(timeout=30.0) == 2
    assert "rate: must be finite and > 0" in proc.output
