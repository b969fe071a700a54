"""The replay's placement floor: the landmark error that the dead-reckoned pose at the first
kept reading alone causes, on synthetic cases where it is known exactly."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_mrclam import dataset6_path

from orasis_uncertainty.apps import replay
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.geometry import se2


@pytest.fixture(scope="module")
def stream() -> replay.ReplayStream:
    # 40 s of robot 2 (its real odometry messages and the landmarks it reads there)
    return replay.build_stream(
        replay.ReplayOptions(dataset=dataset6_path(), robot=2, start=120.0, duration=40.0)
    )


def _with_start_error(stream: replay.ReplayStream, error: np.ndarray) -> replay.ReplayStream:
    """The stream with a ground truth that differs from its dead reckoning by the fixed rigid
    motion E = ``error`` of the odometry frame (true(t) = E^-1 DR(t)), and readings exact
    from the true poses: the inputs are consistent, and a map exact relative to the robot
    ends at E l for every true landmark l (odometry frame)."""
    inv_e = se2.inverse(error)
    true_odom = se2.compose(np.broadcast_to(inv_e, stream.track_pose.shape), stream.track_pose)
    world = se2.compose(np.broadcast_to(stream.anchor_pose, true_odom.shape), true_odom)
    gt = np.column_stack([stream.track_t, world])
    inv_anchor = se2.inverse(stream.anchor_pose)
    points = stream.obs_point.copy()
    for k, name in enumerate(stream.obs_name):
        lm = se2.compose(inv_anchor, np.array([*stream.truth[name], 0.0]))
        placed = se2.compose(error, lm)
        points[k] = se2.compose(se2.inverse(stream.poses[stream.obs_after[k]]), placed)[:2]
    return dataclasses.replace(stream, groundtruth=gt, obs_point=points)


def _landmarks_odom(stream, names):
    inv_anchor = se2.inverse(stream.anchor_pose)
    return np.array([se2.compose(inv_anchor, np.array([*stream.truth[n], 0.0]))[:2] for n in names])


def test_placement_errors_of_a_pure_heading_and_a_pure_position_error():
    rng = np.random.default_rng(3)
    lm = rng.uniform(-4.0, 4.0, size=(7, 2))
    true = np.array([0.5, -1.0, 0.3])
    d = 0.1
    err = ev.placement_errors(true + np.array([0.0, 0.0, d]), true, lm)
    np.testing.assert_allclose(
        np.linalg.norm(err, axis=1), 2 * math.sin(d / 2) * np.linalg.norm(lm - true[:2], axis=1)
    )
    err = ev.placement_errors(true + np.array([0.2, -0.1, 0.0]), true, lm)
    np.testing.assert_allclose(err, np.tile([0.2, -0.1], (7, 1)), atol=1e-12)
    np.testing.assert_allclose(ev.placement_errors(true, true, lm), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="estimated_pose"):
        ev.placement_errors(np.array([0.0, np.nan, 0.0]), true, lm)
    with pytest.raises(ValueError, match="landmarks"):
        ev.placement_errors(true, true, np.array([[np.inf, 0.0]]))


def test_a_heading_error_at_the_first_reading_gives_the_rotation_floor(stream):
    # E = a rotation by d about the dead-reckoned position at the first reading: the true
    # heading there is DR - d, the true position the DR one, and every landmark is off by
    # 2 sin(d / 2) |l - p1|
    d = 0.08
    k = int(stream.obs_after[0])
    p1 = stream.poses[k]
    rot = np.array([0.0, 0.0, d])
    error = se2.compose(se2.compose(np.array([p1[0], p1[1], 0.0]), rot), [-p1[0], -p1[1], 0.0])
    synthetic = _with_start_error(stream, error)
    names = sorted(set(stream.obs_name))
    out = replay.placement_floor(synthetic, names)
    lm = _landmarks_odom(stream, names)
    expected = ev.rmse(2 * math.sin(d / 2) * np.linalg.norm(lm - p1[:2], axis=1))
    assert out["placement_floor_m"] == pytest.approx(expected, rel=1e-6)
    p = out["placement"]
    assert p["dead_reckoning_heading_error_rad"] == pytest.approx(d, abs=1e-9)
    assert p["dead_reckoning_position_error_m"] == pytest.approx(0.0, abs=1e-6)
    sigma = math.sqrt(stream.parent_covs[k][2, 2])
    assert p["dead_reckoning_heading_sigma_rad"] == pytest.approx(sigma)
    assert p["dead_reckoning_heading_z"] == pytest.approx(d / sigma, rel=1e-6)
    assert p["first_reading_s"] == pytest.approx(stream.obs_stamp[0] - stream.t0)
    assert p["landmarks"] == len(names)
    assert math.isnan(p["landmark_rmse_placement_removed_m"])
    # a map exact relative to the robot at the first reading (E l): nothing left once the
    # placement is undone; the true map itself: undoing E moves it by the floor (a rotation)
    cov = np.eye(2)
    placed = {
        n: (se2.compose(error, np.array([*lm[i], 0.0]))[:2], cov) for i, n in enumerate(names)
    }
    out = replay.placement_floor(synthetic, names, placed)
    assert out["placement"]["landmark_rmse_placement_removed_m"] == pytest.approx(0.0, abs=1e-9)
    exact = {n: (lm[i], cov) for i, n in enumerate(names)}
    out = replay.placement_floor(synthetic, names, exact)
    assert out["placement"]["landmark_rmse_placement_removed_m"] == pytest.approx(
        expected, rel=1e-6
    )


def test_a_position_error_at_the_first_reading_moves_every_landmark_by_it(stream):
    error = np.array([0.3, -0.4, 0.0])
    synthetic = _with_start_error(stream, error)
    out = replay.placement_floor(synthetic)
    assert out["placement_floor_m"] == pytest.approx(0.5, rel=1e-6)
    assert out["placement"]["dead_reckoning_heading_error_rad"] == pytest.approx(0.0, abs=1e-9)
    assert out["placement"]["dead_reckoning_position_error_m"] == pytest.approx(0.5, rel=1e-6)


def test_the_batch_optimum_of_consistent_inputs_sits_exactly_on_the_floor(stream):
    # readings exact from the true poses, odometry exact up to the start error E: the model's
    # optimum is the perfect map placed by the dead reckoning, so its landmark RMSE against
    # the truth is the floor, and the summary reports both
    error = np.array([0.12, -0.05, 0.06])
    synthetic = _with_start_error(stream, error)
    batch = replay.batch_reference(synthetic)
    assert batch[3] == 0
    result = replay.ReplayResult(synthetic, "x", batch[0], [], np.zeros((0, 4)), {}, {}, 0.0)
    summary = replay.evaluate(result, batch)
    assert summary["landmark_rmse_m"] == pytest.approx(summary["placement_floor_m"], abs=1e-5)
    assert summary["placement_floor_m"] > 0.1
    assert summary["placement"]["landmark_rmse_placement_removed_m"] == pytest.approx(0, abs=1e-5)
    ref = replay.batch_summary(synthetic, result, batch)
    assert ref["landmark_rmse_m"] == pytest.approx(summary["placement_floor_m"], abs=1e-5)
    assert ref["estimator_minus_batch_rms_m"] == pytest.approx(0.0, abs=1e-12)
    # the band of the mean NEES under the joint covariance, beside the independent one; all
    # landmarks share the placement, so it is wider
    low, high = summary["nees_band_shared"]
    assert low < summary["nees_band"][0] and high > summary["nees_band"][1]
    assert summary["nees_consistent_shared"] == (low <= summary["mean_nees"] <= high)
    text = replay.format_summary({**summary, "batch_reference": ref})
    assert "placement floor" in text and "shared placement error" in text
    assert "placement removed" in text


def test_the_batch_odometry_residual_is_the_between_log_with_its_jacobian():
    rng = np.random.default_rng(11)
    n = 6
    xa = np.column_stack([rng.uniform(-3, 3, (n, 2)), rng.uniform(-3.0, 3.0, n)])
    z = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.8, 0.8, n)])
    noise = rng.normal(scale=[0.2, 0.2, 0.3], size=(n, 3))
    xb = se2.compose(se2.compose(xa, z), se2.exp(noise))  # T_b = T_a Z Exp(noise)
    err, jac = replay.odometry_residual(xa, xb, z)
    np.testing.assert_allclose(err, noise, atol=1e-12)  # Log(Z^-1 T_a^-1 T_b)
    h = 1e-6
    for k in range(6):
        step = np.zeros((n, 6))
        step[:, k] = h
        up = replay.odometry_residual(xa + step[:, :3], xb + step[:, 3:], z)[0]
        down = replay.odometry_residual(xa - step[:, :3], xb - step[:, 3:], z)[0]
        np.testing.assert_allclose(jac[:, :, k], (up - down) / (2 * h), atol=1e-7)
    exact, _ = replay.odometry_residual(xa, se2.compose(xa, z), z)
    np.testing.assert_allclose(exact, 0.0, atol=1e-12)
