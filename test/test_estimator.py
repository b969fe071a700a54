"""The pure Estimator (orasis_uncertainty.estimation.estimator): odometry, observations, relations,
the refusal rules and the queries. No ROS.

Example 2 is R. Schott's (the paper the package implements): D*_O2B = D_O2B n (D_O1O2^-1 o D_O1B).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from orasis_uncertainty.estimation.estimator import (
    Estimator,
    EstimatorConfig,
    Outcome,
    motion_noise_covariance,
)
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

C_OBS = np.diag([0.04, 0.03, 0.01])


def ut2(x: float, y: float, th: float, cov=C_OBS) -> UncertainTransform:
    return UncertainTransform(SE2(x, y, th), np.asarray(cov, dtype=float))


def point2(x: float, y: float, var=(0.04, 0.02)) -> UncertainTransform:
    """A position-only observation (no orientation information), right convention."""
    info = np.zeros((3, 3))
    info[0, 0], info[1, 1] = 1 / var[0], 1 / var[1]
    return UncertainTransform.from_information(SE2(x, y, 0.0), info)


def snapshot(est: Estimator) -> tuple:
    """Everything a refused input must leave unchanged."""
    rels = []
    for b in est.beacons:
        try:
            r = est.relation(est.config.base_frame, b)
        except ValueError:
            continue
        m = r.mean.to_array() if isinstance(r.mean, SE2) else r.mean.matrix().ravel()
        rels.append((b, tuple(m), tuple(np.asarray(r.information).ravel())))
    return (tuple(sorted(est.store.frames())), tuple(est.beacons), tuple(rels))


def make(**kw) -> Estimator:
    return Estimator(EstimatorConfig(**kw))


def assert_refused(est: Estimator, out: Outcome, reason: str, before: tuple) -> None:
    assert not out.accepted
    assert out.reason == reason, out
    assert snapshot(est) == before


# -- configuration -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"dim": 4},
        {"base_frame": ""},
        {"base_frame": "odom"},
        {"odometry_covariance": "guess"},
        {"motion_noise": (0.1, 0.1, 0.1)},
        {"motion_noise": (0.1, -0.1, 0.1, 0.1)},
        {"max_observation_rate": 0.0},
        {"time_jump_threshold": math.nan},
        {"gate_probability": 0.0},
    ],
)
def test_config_refuses_unusable_settings(bad):
    with pytest.raises(ValueError):
        make(**bad)


@pytest.mark.parametrize("bad", [0, -1, 1.0, True, "1"])
def test_window_resolve_iterations_must_be_none_or_a_positive_int(bad):
    with pytest.raises(ValueError, match="window_resolve_iterations"):
        make(window_resolve_iterations=bad)


def test_window_resolve_iterations_cannot_change_at_run_time():
    est = make(window=50, window_resolve_iterations=1)
    with pytest.raises(ValueError, match="window_resolve_iterations: cannot change"):
        est.set_config(window_resolve_iterations=None)
    assert est.config.window_resolve_iterations == 1 == est.store.window_resolve_iterations


def test_window_resolve_iterations_reaches_the_store():
    assert make().store.window_resolve_iterations == 1  # the default: one Gauss-Newton step
    assert make().store.window == 50
    assert make(window_resolve_iterations=None).store.window_resolve_iterations is None
    assert make(window=10, window_resolve_iterations=3).store.window_resolve_iterations == 3


def test_node_declares_the_window_parameters_with_the_estimator_defaults():
    # the node's window / window_resolve_iterations (0 = None, to convergence) defaults
    # are EstimatorConfig's, and config/estimator.yaml holds the same values
    pytest.importorskip("rclpy")
    from pathlib import Path

    from orasis_uncertainty.ros import estimator_node as node

    specs = {spec.name: spec for spec in node.PARAMETERS}
    config = EstimatorConfig()
    assert specs["window"].default == config.window
    assert specs["window_resolve_iterations"].default == (config.window_resolve_iterations or 0)
    yaml = pytest.importorskip("yaml")
    doc = yaml.safe_load(
        (Path(__file__).resolve().parent.parent / "config" / "estimator.yaml").read_text()
    )
    params = doc["estimator"]["ros__parameters"]
    assert params["window"] == config.window
    assert params["window_resolve_iterations"] == (config.window_resolve_iterations or 0)


def test_set_config_cannot_change_frames_or_dimension():
    est = make()
    with pytest.raises(ValueError, match="base_frame"):
        est.set_config(base_frame="robot")
    est.set_config(gate_probability=0.9)
    assert est.config.gate_probability == 0.9


# -- odometry ------------------------------------------------------------------------------


def test_odometry_difference_of_propagated_covariances_reproduces_the_second_message():
    # P2 = P1 o D with D independent of P1: cov(P2) = Ad(D^-1) C1 Ad(D^-1)^T + C_D (first
    # order); the estimator must recover C_D and the store then holds D_odom,base = P2.
    C1 = np.array([[0.02, 0.005, 0.001], [0.005, 0.03, 0.002], [0.001, 0.002, 0.01]])
    CD = np.diag([0.004, 0.001, 0.002])
    P1 = SE2(1.0, 2.0, 0.4)
    D = SE2(0.5, 0.1, 0.2)
    A = D.inverse().adjoint()
    C2 = A @ C1 @ A.T + CD
    est = make()
    assert est.odometry(UncertainTransform(P1, C1), 1.0).accepted
    assert est.odometry(UncertainTransform(P1 @ D, C2), 1.1).accepted
    got = est.relation("odom", "base_link")
    assert got.mean.is_close(P1 @ D, 1e-9)
    np.testing.assert_allclose(got.cov, C2, atol=1e-9)


def test_odometry_difference_is_floored_to_psd():
    # the second message claims *less* uncertainty than propagation allows: C_D < 0 -> floor
    est = make()
    C = np.diag([0.05, 0.05, 0.05])
    est.odometry(UncertainTransform(SE2(0, 0, 0), C), 1.0)
    est.odometry(UncertainTransform(SE2(1, 0, 0), C * 0.1), 2.0)
    got = est.relation("odom", "base_link").cov
    A = SE2(1, 0, 0).inverse().adjoint()
    np.testing.assert_allclose(got, A @ C @ A.T, atol=1e-8)  # nothing added, nothing removed
    assert np.linalg.eigvalsh(got)[0] > 0


def test_odometry_motion_model_covariance():
    noise = (0.01, 0.002, 0.003, 0.02)
    est = make(odometry_covariance="motion_model", motion_noise=noise)
    C1 = np.diag([0.01, 0.01, 0.01])
    D = SE2(0.3, 0.4, -0.5)
    est.odometry(UncertainTransform(SE2.identity(), C1), 1.0)
    est.odometry(UncertainTransform(D, np.eye(3)), 2.0)  # message covariance ignored
    Q = motion_noise_covariance(D, noise, 1e-9)
    np.testing.assert_allclose(
        np.diag(Q), [0.01 * 0.5 + 0.002 * 0.5] * 2 + [0.003 * 0.5 + 0.02 * 0.5], rtol=1e-6
    )
    A = D.inverse().adjoint()
    np.testing.assert_allclose(est.relation("odom", "base_link").cov, A @ C1 @ A.T + Q, atol=1e-9)


def test_odometry_without_covariance_falls_back_to_motion_model():
    est = make()
    est.odometry(SE2(0, 0, 0), 1.0)
    est.odometry(SE2(1, 0, 0), 2.0)
    assert est.warnings["odometry_covariance_unknown"] == 1
    assert est.relation("odom", "base_link").mean.is_close(SE2(1, 0, 0))


def test_odometry_stamps_must_increase():
    est = make()
    est.odometry(ut2(0, 0, 0), 5.0)
    before = snapshot(est)
    assert_refused(est, est.odometry(ut2(1, 0, 0), 5.0), "out_of_order", before)
    assert_refused(est, est.odometry(ut2(1, 0, 0), 4.9), "out_of_order", before)
    assert est.rejected["out_of_order"] == 2


def test_odometry_increment_api_advances_the_base():
    est = make()
    est.observe("base_link", "B", ut2(2.0, 0.0, 0.0), 1.0)
    inc = ut2(1.0, 0.0, 0.0, np.diag([1e-4, 1e-4, 1e-5]))
    assert est.odometry_increment(inc, 1.1).accepted
    assert est.relation("base_link", "B").mean.is_close(SE2(1.0, 0.0, 0.0), 1e-9)


# -- observations --------------------------------------------------------------------------


def test_repeated_observations_shrink_the_covariance():
    est = make()
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 1.0)
    traces = []
    for k in range(5):
        out = est.observe("base_link", "B1", ut2(3.0, 1.0, 0.2), 1.0 + 0.01 * (k + 1))
        assert out.accepted
        assert out.beacon == "B1"
        traces.append(float(np.trace(est.estimate("B1").cov)))
    assert all(b < a for a, b in itertools.pairwise(traces))
    # n independent equal observations: covariance / n (first order, same mean)
    np.testing.assert_allclose(est.estimate("B1").cov, C_OBS / 5, rtol=1e-6, atol=1e-15)
    assert est.beacons == ["B1"]


@pytest.mark.parametrize(
    ("innovation", "atol"),
    [((0.0, 0.0, 0.0), 1e-12), ((0.03, -0.02, 0.01), 1e-4)],
    ids=["consistent", "small_innovation"],
)
def test_example_2_reobservation_after_motion_matches_the_core(innovation, atol):
    # Schott's Example 2: D*_O2B = D_O2B n (D_O1O2^-1 o D_O1B), with independent inputs.
    # With no innovation the store's EKF and the core's merge are the same first-order
    # computation (equal to 1e-12); with a small one they linearize at slightly different
    # points (the core iterates at the merged mean), hence 1e-4 on entries of ~1e-2.
    C_move = np.diag([0.01, 0.02, 0.005])
    D12 = UncertainTransform(SE2(1.0, 0.5, 0.3), C_move)
    D1B = ut2(3.0, 1.0, 0.1)
    predicted = D12.inverse().compound(D1B, method="first_order")
    D2B = UncertainTransform(
        predicted.mean @ SE2.exp(np.array(innovation)), np.diag([0.02, 0.05, 0.02])
    )
    est = make(odometry_covariance="difference")
    P1 = UncertainTransform(SE2.identity(), np.eye(3) * 1e-9)
    est.odometry(P1, 1.0)
    est.observe("base_link", "B", D1B, 1.0)
    A = D12.mean.inverse().adjoint()
    est.odometry(UncertainTransform(D12.mean, A @ P1.cov @ A.T + C_move), 2.0)
    # before the re-observation the store predicts D_O2B = D_O1O2^-1 o D_O1B
    np.testing.assert_allclose(est.estimate("B").cov, predicted.cov, atol=1e-12)
    est.observe("base_link", "B", D2B, 2.0)
    expected = D2B.merge(predicted)
    got = est.estimate("B")
    assert got.mean.is_close(expected.mean, 1e-4)
    np.testing.assert_allclose(got.cov, expected.cov, atol=atol)
    assert np.trace(got.cov) < min(np.trace(D2B.cov), np.trace(predicted.cov))


def test_sensor_mount_is_compounded_into_the_observation():
    mount = UncertainTransform(SE2(0.2, 0.0, math.pi / 2), np.eye(3) * 1e-8)
    est = make(sensor_mounts={"camera": mount})
    obs = ut2(2.0, 0.0, 0.0)
    assert est.observe("camera", "B", obs, 1.0).accepted
    got = est.relation("base_link", "B")
    assert got.mean.is_close(SE2(0.2, 2.0, math.pi / 2), 1e-9)


def test_position_only_observation_gives_a_partial_estimate():
    est = make()
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 1.0)
    assert est.observe("base_link", "P", point2(2.0, -1.0), 1.0).accepted
    assert est.observe("base_link", "P", point2(2.1, -1.1), 1.01).accepted
    got = est.estimate("P")
    assert got.is_partial
    np.testing.assert_allclose(got.mean.translation, [2.05, -1.05], atol=1e-6)
    # (the base's 1e-6 anchor variance makes it very slightly less informative)
    np.testing.assert_allclose(
        got.information[:2, :2], np.diag([50.0, 100.0]), rtol=1e-3, atol=1e-4
    )


def test_position_only_observation_before_any_odometry_is_accepted():
    est = make()
    assert est.observe("base_link", "P", point2(1.0, 1.0), 1.0).accepted
    assert est.estimate("P").is_partial


def test_observation_far_outside_the_gate_is_refused_with_its_distance():
    est = make(gate_probability=0.997)
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 1.0)
    est.observe("base_link", "B", ut2(3.0, 1.0, 0.0), 1.0)
    before = snapshot(est)
    out = est.observe("base_link", "B", ut2(30.0, -5.0, 2.0), 1.1)
    assert_refused(est, out, "gated", before)
    assert out.distance is not None
    assert out.distance > 100
    assert est.rejected["gated"] == 1
    # inside the gate it is merged
    assert est.observe("base_link", "B", ut2(3.1, 1.0, 0.0), 1.2).accepted


@pytest.mark.parametrize(
    ("frame", "beacon", "reason"),
    [
        ("", "B", "empty_frame"),
        ("base_link", "", "empty_frame"),
        ("lidar", "B", "unknown_frame"),
        ("base_link", "odom", "frame_conflict"),
        ("base_link", "base_link", "frame_conflict"),
    ],
)
def test_bad_frames_are_refused_and_store_unchanged(frame, beacon, reason):
    est = make()
    est.observe("base_link", "B", ut2(1, 1, 0), 1.0)
    before = snapshot(est)
    assert_refused(est, est.observe(frame, beacon, ut2(1, 1, 0), 1.1), reason, before)
    assert est.rejected[reason] == 1


def test_wrong_dimension_is_refused():
    est = make()
    before = snapshot(est)
    obs3 = UncertainTransform(SE3.identity(), np.eye(6) * 0.01)
    assert_refused(est, est.observe("base_link", "B", obs3, 1.0), "wrong_dimension", before)


def test_observation_stamps_out_of_order_are_refused():
    est = make()
    est.observe("base_link", "B", ut2(1, 1, 0), 2.0)
    before = snapshot(est)
    assert_refused(est, est.observe("base_link", "B", ut2(1, 1, 0), 1.9), "out_of_order", before)
    # another beacon has its own stream; equal stamps are fine for observations
    assert est.observe("base_link", "C", ut2(2, 1, 0), 1.95).accepted
    assert est.observe("base_link", "B", ut2(1, 1, 0), 2.0).accepted


def test_stale_observation_is_refused():
    est = make(max_observation_delay=0.2)
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 1.0)
    est.odometry(ut2(0.1, 0, 0, np.eye(3) * 2e-6), 1.5)
    before = snapshot(est)
    assert_refused(est, est.observe("base_link", "B", ut2(1, 1, 0), 1.2), "stale", before)
    assert est.observe("base_link", "B", ut2(1, 1, 0), 1.35).accepted


def test_time_jump_backwards_resets_with_a_warning():
    est = make(time_jump_threshold=1.0)
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 100.0)
    est.observe("base_link", "B", ut2(1, 1, 0), 100.0)
    est.odometry(ut2(0.1, 0, 0, np.eye(3) * 2e-6), 101.0)
    assert est.beacons == ["B"]
    # the bag looped: the jump is believed once three inputs of two kinds agree on it
    before = snapshot(est)
    assert_refused(est, est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 10.0), "bad_stamp", before)
    assert_refused(est, est.observe("base_link", "B", ut2(1, 1, 0), 10.02), "bad_stamp", before)
    out = est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 10.05)
    assert out.accepted
    assert out.reset
    assert out.reason == "time_jump"
    assert est.warnings["time_jump"] == 1
    assert est.beacons == []
    assert est.stamp == 10.05
    # a small step back is out of order, not a jump
    before = snapshot(est)
    assert_refused(est, est.odometry(ut2(0, 0, 0), 9.55), "out_of_order", before)


def test_flood_at_ten_times_the_rate_is_limited():
    rate = 20.0
    est = make(max_observation_rate=rate, rate_burst=0.5)
    n = 400  # 2 s at 200 Hz = 10 x a 20 Hz sensor
    accepted = 0
    for k in range(n):
        t = 1.0 + k / 200.0
        # the same true position: every accepted one passes the gate
        accepted += est.observe("base_link", "B", ut2(1.0, 1.0, 0.0), t).accepted
    # bucket: capacity 10 tokens, refill 20/s over 2 s -> about 10 + 40 accepted
    assert 45 <= accepted <= 55
    assert est.rejected["rate_limited"] == n - accepted
    # a normal-rate stream is not limited at all
    est2 = make(max_observation_rate=rate)
    assert all(
        est2.observe("base_link", "B", ut2(1, 1, 0), 1.0 + k / 10.0).accepted for k in range(40)
    )


def test_rate_limited_input_leaves_the_store_unchanged():
    est = make(max_observation_rate=1.0, rate_burst=0.001)
    est.observe("base_link", "B", ut2(1, 1, 0), 1.0)
    est.observe("base_link", "B", ut2(1, 1, 0), 1.0)
    before = snapshot(est)
    assert_refused(
        est, est.observe("base_link", "B", ut2(1.1, 1, 0), 1.001), "rate_limited", before
    )


def test_reject_counts_refusals_decided_elsewhere():
    est = make()
    out = est.reject("bad_quaternion", "|q| = 0")
    assert not out.accepted
    assert est.rejected["bad_quaternion"] == 1


# -- relations -----------------------------------------------------------------------------


def test_example_1_relation_in_chains_beacons():
    # Schott's Example 1: D_OB2 = D_OB1 o D_B1B2.
    est = make()
    D_OB1 = ut2(2.0, 1.0, 0.5)
    D_B1B2 = ut2(1.0, 0.0, 0.0, np.diag([0.01, 0.01, 0.001]))
    est.observe("base_link", "B1", D_OB1, 1.0)
    assert est.add_relation("B1", "B2", D_B1B2, 1.0).accepted
    expected = D_OB1.compound(D_B1B2, method="first_order")
    got = est.relation("base_link", "B2")
    assert got.mean.is_close(expected.mean, 1e-9)
    np.testing.assert_allclose(got.cov, expected.cov, rtol=1e-6)


def test_relation_of_a_frame_to_itself_is_refused():
    est = make()
    before = snapshot(est)
    assert_refused(est, est.add_relation("A", "A", ut2(1, 0, 0), 1.0), "self_relation", before)


def test_inconsistent_relation_in_is_gated():
    est = make()
    est.observe("base_link", "B1", ut2(2.0, 1.0, 0.0), 1.0)
    est.observe("base_link", "B2", ut2(3.0, 1.0, 0.0), 1.0)
    before = snapshot(est)
    out = est.add_relation("B1", "B2", ut2(10.0, 0.0, 0.0, np.eye(3) * 1e-4), 1.0)
    assert_refused(est, out, "gated", before)


# -- queries, output frame, reset, persistence, 3D -------------------------------------------


def test_output_frame_odom_gives_beacons_in_odom():
    est = make(output_frame="odom")
    est.odometry(ut2(1.0, 0.0, math.pi / 2, np.eye(3) * 1e-6), 1.0)
    est.observe("base_link", "B", ut2(2.0, 0.0, 0.0), 1.0)
    got = est.estimate("B")
    assert got.mean.is_close(SE2(1.0, 2.0, math.pi / 2), 1e-9)
    assert [b for b, _ in est.estimates()] == ["B"]


def test_reset_empties_the_store_and_keeps_counters():
    est = make()
    est.observe("base_link", "B", ut2(1, 1, 0), 1.0)
    est.reject("non_finite")
    est.reset()
    assert est.beacons == []
    assert est.store.frames() == []
    assert est.rejected["non_finite"] == 1
    assert est.observe("base_link", "B", ut2(1, 1, 0), 0.5).accepted  # stamps forgotten too


def test_save_and_load_continue_with_the_same_beacons(tmp_path):
    est = make()
    est.odometry(ut2(0, 0, 0, np.eye(3) * 1e-6), 1.0)
    est.observe("base_link", "B1", ut2(1, 1, 0), 1.0)
    est.observe("base_link", "B2", point2(2, 1), 1.0)
    path = str(tmp_path / "map.sqlite")
    est.save(path)
    est2 = make()
    est2.load(path)
    assert sorted(est2.beacons) == ["B1", "B2"]
    a, b = est.estimate("B1"), est2.estimate("B1")
    assert a.mean.is_close(b.mean, 1e-12)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-12)
    # the loaded odom frame is replaced by the new run's first odometry
    assert est2.odometry(ut2(5.0, 0, 0, np.eye(3) * 1e-6), 1.0).accepted
    assert est2.relation("odom", "base_link").mean.is_close(SE2(5.0, 0, 0), 1e-9)
    assert est2.estimate("B1").mean.is_close(a.mean, 1e-9)


def test_3d_odometry_and_observation():
    est = make(dim=3)
    C = np.eye(6) * 1e-6
    est.odometry(UncertainTransform(SE3.identity(), C), 1.0)
    P2 = SE3.from_xyz_rpy(1.0, 0.0, 0.0, 0.0, 0.0, 0.3)
    A = P2.inverse().adjoint()
    est.odometry(UncertainTransform(P2, A @ C @ A.T + np.eye(6) * 1e-4), 2.0)
    obs = UncertainTransform(SE3.from_xyz_rpy(2, 1, 0.5, 0, 0, 0), np.eye(6) * 0.01)
    assert est.observe("base_link", "B", obs, 2.0).accepted
    got = est.relation("odom", "B")
    assert got.mean.is_close(P2 @ obs.mean, 1e-9)
    assert est.estimate("B").mean.is_close(obs.mean, 1e-9)


def test_estimates_are_cached_until_the_store_changes():
    est = make()
    est.observe("base_link", "B", ut2(1, 1, 0), 1.0)
    v = est.version
    first = est.estimates()
    assert est.estimates()[0][1] is first[0][1]  # no new query
    assert est.version == v
    est.reject("non_finite")  # a refusal does not change the store
    assert est.version == v
    est.observe("base_link", "B", ut2(1, 1, 0), 1.1)
    assert est.version == v + 1
    np.testing.assert_allclose(est.estimates()[0][1].cov, C_OBS / 2, atol=1e-12)


def test_3d_position_only_observation():
    est = make(dim=3)
    est.odometry(UncertainTransform(SE3.identity(), np.eye(6) * 1e-6), 1.0)
    info = np.zeros((6, 6))
    info[:3, :3] = np.diag([100.0, 50.0, 25.0])
    obs = UncertainTransform.from_information(SE3.from_xyz_rpy(1, 2, 3, 0, 0, 0), info)
    assert est.observe("base_link", "P", obs, 1.0).accepted
    got = est.estimate("P")
    assert got.is_partial
    np.testing.assert_allclose(got.mean.translation, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(got.information[:3, :3], info[:3, :3], rtol=1e-3)
