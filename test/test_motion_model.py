"""Motion and range-bearing noise models against closed forms and seeded Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry import se2
from orasis_uncertainty.models import motion_model as mm


def test_constant_commands_integrate_to_the_exact_arc_and_line():
    t = np.linspace(0.0, 10.0, 1001)
    line = mm.integrate_commands(t, np.full_like(t, 0.2), np.zeros_like(t))
    np.testing.assert_allclose(line.pose[-1], [2.0, 0.0, 0.0], atol=1e-12)
    # a full circle of radius v / omega = 0.5 m comes back to the start
    omega = 2.0 * np.pi / 10.0
    circle = mm.integrate_commands(t, np.full_like(t, 0.5 * omega), np.full_like(t, omega))
    np.testing.assert_allclose(circle.pose[-1], [0.0, 0.0, 0.0], atol=1e-9)
    quarter = circle.pose[250]
    np.testing.assert_allclose(quarter, [0.5, 0.5, np.pi / 2], atol=1e-9)
    assert circle.distance[-1] == pytest.approx(np.pi, rel=1e-12)


def test_covariance_grows_and_is_symmetric_positive_definite():
    t = np.linspace(0.0, 20.0, 1341)
    track = mm.integrate_commands(t, np.full_like(t, 0.07), np.full_like(t, -0.1))
    right = track.right_cov()
    assert np.allclose(right, np.swapaxes(right, 1, 2), atol=1e-15)
    assert np.all(np.linalg.eigvalsh(right[1:])[:, 0] > 0)
    traces = np.trace(right, axis1=1, axis2=2)
    assert np.all(np.diff(traces) > 0)


def _monte_carlo_track(t, v, w, noise, samples, rng):
    """Sample the model literally: each step's arc times Exp(xi_k), xi_k ~ N(0, diag(q_k))."""
    dt = np.diff(t)
    d, dth = v[:-1] * dt, w[:-1] * dt
    steps = se2.exp(np.stack([d, np.zeros_like(d), dth], axis=-1))
    q = noise.step_variances(d, dth, dt)
    pose = np.zeros((samples, 3))
    for k in range(steps.shape[0]):
        xi = rng.standard_normal((samples, 3)) * np.sqrt(q[k])
        pose = se2.compose(se2.compose(pose, np.broadcast_to(steps[k], pose.shape)), se2.exp(xi))
    return pose


def test_propagated_covariance_matches_monte_carlo_of_the_model():
    # 5 s of a turning robot at 20 Hz, noise 10x the dataset-6 calibration (still first-order
    # territory: final heading sigma ~0.2 rad). 20,000 seeded samples: the sample covariance of
    # a 3x3 has relative standard error ~1 %, so 5 % on the Frobenius norm is a real test.
    rng = np.random.default_rng(20261214)
    t = np.linspace(0.0, 5.0, 101)
    v = np.full_like(t, 0.3)
    w = np.full_like(t, 0.4)
    noise = mm.MotionNoise(k_along=0.03, k_lateral=0.005, k_turn=0.05, k_drift=0.02)
    track = mm.integrate_commands(t, v, w, noise)
    samples = _monte_carlo_track(t, v, w, noise, 20_000, rng)
    errors = se2.log(se2.compose(se2.inverse(track.pose[-1]), samples))  # right errors
    empirical = np.cov(errors.T)
    predicted = track.right_cov(-1)
    rel = np.linalg.norm(empirical - predicted) / np.linalg.norm(predicted)
    assert rel < 0.05, (empirical, predicted)
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=0.02)


def test_increment_covariance_matches_monte_carlo_of_the_steps_in_between():
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 4.0, 81)
    v = 0.2 + 0.05 * np.sin(t)
    w = 0.3 * np.cos(t)
    noise = mm.MotionNoise(k_along=0.02, k_lateral=0.004, k_turn=0.04, k_drift=0.01)
    track = mm.integrate_commands(t, v, w, noise)
    i, j = 30, 70
    mean, cov = track.increment(i, j)
    np.testing.assert_allclose(mean, se2.between(track.pose[i], track.pose[j]), atol=1e-12)
    sub = _monte_carlo_track(t[i : j + 1], v[i : j + 1], w[i : j + 1], noise, 20_000, rng)
    errors = se2.log(se2.compose(se2.inverse(mean), sub))
    rel = np.linalg.norm(np.cov(errors.T) - cov) / np.linalg.norm(cov)
    assert rel < 0.05


def test_standing_still_keeps_a_small_positive_covariance():
    t = np.linspace(0.0, 1.0, 11)
    track = mm.integrate_commands(t, np.zeros_like(t), np.zeros_like(t))
    _, cov = track.increment(0, 10)
    np.testing.assert_allclose(np.diag(cov), [1e-6, 1e-6, 1e-6], rtol=1e-9)


def test_range_bearing_covariance_matches_monte_carlo():
    # 200,000 seeded samples at 6 m range, the far end of dataset 6 (sigma_r 0.091 m).
    rng = np.random.default_rng(11)
    noise = mm.RangeBearingNoise()
    r, b = 6.0, 0.7
    point, cov = mm.range_bearing_to_point(np.array(r), np.array(b), noise)
    n = 200_000
    rs = r + noise.range_sigma(r) * rng.standard_normal(n)
    bs = b + noise.bearing_sigma * rng.standard_normal(n)
    pts = np.stack([rs * np.cos(bs), rs * np.sin(bs)], axis=1)
    np.testing.assert_allclose(point, [r * np.cos(b), r * np.sin(b)], atol=1e-12)
    rel = np.linalg.norm(np.cov(pts.T) - cov) / np.linalg.norm(cov)
    assert rel < 0.02
    # the first-order mean is off by r (1 - exp(-sigma_b^2 / 2)) = 3e-4 m here: negligible
    np.testing.assert_allclose(pts.mean(axis=0), point, atol=3e-3)


def test_range_sigma_grows_linearly_with_range():
    noise = mm.RangeBearingNoise(range_sigma0=0.03, range_sigma_slope=0.031)
    assert noise.range_sigma(0.0) == pytest.approx(0.03)
    assert noise.range_sigma(5.0) == pytest.approx(0.185)
    _, cov = mm.range_bearing_to_point(np.array([1.0, 5.0]), np.array([0.0, 0.0]), noise)
    assert cov[1, 0, 0] > cov[0, 0, 0]
    assert cov[1, 1, 1] == pytest.approx(25.0 * noise.bearing_sigma**2)


@pytest.mark.parametrize(
    "call",
    [
        lambda: mm.integrate_commands(np.array([0.0, 1.0]), np.array([1.0]), np.array([0.0])),
        lambda: mm.integrate_commands(
            np.array([0.0, 1.0]), np.array([1.0, np.nan]), np.array([0.0, 0.0])
        ),
        lambda: mm.integrate_commands(np.array([1.0, 0.0]), np.zeros(2), np.zeros(2)),
        lambda: mm.range_bearing_to_point(np.array([-1.0]), np.array([0.0])),
        lambda: mm.range_bearing_to_point(np.array([np.inf]), np.array([0.0])),
        lambda: mm.MotionNoise(k_along=-1.0),
        lambda: mm.RangeBearingNoise(bearing_sigma=0.0),
        lambda: mm.RangeCalibration(scale0=-1.0),
        lambda: mm.RangeCalibration(offset=np.nan),
        lambda: mm.RangeCalibration().correct(np.array([1.0, 2.0]), np.array([0.0])),
        lambda: mm.RangeCalibration().correct(np.array([np.nan]), np.array([0.0])),
        lambda: mm.RangeCalibration(scale2=-1.0, scale4=0.0).correct(
            np.array([3.0]), np.array([1.5])
        ),
        lambda: mm.fit_range_calibration(np.ones(5), np.zeros(5), np.ones(5)),
        lambda: mm.fit_range_calibration(np.ones(9), np.zeros(8), np.ones(9)),
    ],
)
def test_bad_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_fit_recovers_the_constants_of_simulated_commands():
    # One simulated run of 600 s at 50 Hz with known noise (k_along 0.004, k_turn 0.008,
    # k_drift 0.002): 200 windows of 3 s, so each fitted constant has a sampling error of
    # ~10 %; the fit must land within 35 % (more than 3 sigma).
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 600.0, 0.02)
    v = np.full_like(t, 0.07)
    w = 0.3 * np.sign(np.sin(t / 7.0))
    truth_noise = mm.MotionNoise(k_along=0.004, k_lateral=0.0, k_turn=0.008, k_drift=0.002)
    track = mm.integrate_commands(t, v, w, truth_noise)
    # the true trajectory: the commanded arcs, each followed by its sampled step error
    dt = np.diff(t)
    d, dth = v[:-1] * dt, w[:-1] * dt
    steps = se2.exp(np.stack([d, np.zeros_like(d), dth], axis=-1))
    q = truth_noise.step_variances(d, dth, dt)
    noisy = se2.compose(steps, se2.exp(rng.standard_normal(q.shape) * np.sqrt(q)))
    heading = np.concatenate([[0.0], np.cumsum(noisy[:, 2])])
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    poses = np.zeros((t.size, 3))
    poses[1:, 0] = np.cumsum(c * noisy[:, 0] - s * noisy[:, 1])
    poses[1:, 1] = np.cumsum(s * noisy[:, 0] + c * noisy[:, 1])
    poses[:, 2] = se2.wrap_angle(heading)
    fit = mm.fit_motion_noise(track, poses, window=3.0)
    assert fit["windows"] == 199
    assert fit["k_along"] == pytest.approx(0.004, rel=0.35)
    assert fit["k_turn"] + fit["k_drift"] * 0.07 / 0.3 == pytest.approx(
        0.008 + 0.002 * 0.07 / 0.3, rel=0.35
    )


def test_range_calibration_inverts_its_model_and_none_is_the_identity():
    cal = mm.RangeCalibration()
    r = np.array([1.0, 3.0, 5.5, 4.0])
    b = np.array([0.0, 0.3, -0.55, 0.62])
    measured = cal.offset + r * cal.scale(b)
    np.testing.assert_allclose(cal.correct(measured, b), r, rtol=0, atol=1e-12)
    # the dataset-6 fit: ranges read long near the image centre, short towards its edges
    assert cal.scale(0.0) > 1.0 > cal.scale(0.5)
    np.testing.assert_array_equal(mm.RangeCalibration.none().correct(r, b), r)


def test_range_calibration_fit_recovers_simulated_coefficients_despite_outliers():
    # 4,000 seeded readings, 1-6 m, |bearing| < 0.6 rad, relative noise 1.5 %, and 3 % gross
    # outliers (+-0.5..1.5 m). The coefficients' sampling errors are ~1e-3 (d), 5e-4 (c0),
    # 5e-3 (c2), 2e-2 (c4); the fit must land within about 4 of them.
    rng = np.random.default_rng(21)
    n = 4000
    true = mm.RangeCalibration(offset=0.04, scale0=0.02, scale2=-0.45, scale4=-0.1)
    r = rng.uniform(1.0, 6.0, n)
    b = rng.uniform(-0.6, 0.6, n)
    measured = true.offset + r * true.scale(b) + 0.015 * r * rng.standard_normal(n)
    bad = rng.random(n) < 0.03
    measured[bad] += rng.choice([-1.0, 1.0], bad.sum()) * rng.uniform(0.5, 1.5, bad.sum())
    cal, residual = mm.fit_range_calibration(measured, b, r)
    assert cal.offset == pytest.approx(0.04, abs=0.005)
    assert cal.scale0 == pytest.approx(0.02, abs=0.002)
    assert cal.scale2 == pytest.approx(-0.45, abs=0.02)
    assert cal.scale4 == pytest.approx(-0.1, abs=0.08)
    assert residual.shape == (n,)
    assert np.median(np.abs(residual[~bad])) < 0.05
