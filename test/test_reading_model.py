"""Reading models (models.reading_model) and how the estimator applies them: the noise law
evaluated at the predicted reading, not at the measured one; the store's joint relations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.models.motion_model import RangeBearingNoise, range_bearing_to_point
from orasis_uncertainty.models.reading_model import (
    RangeBearingModel,
    range_bearing_elevation_to_point,
    reading_models_from_lists,
)
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

MODEL = RangeBearingModel(0.03, 0.02, 0.01, 0.02)


def test_2d_covariance_is_the_range_bearing_propagation():
    noise = RangeBearingNoise(0.03, 0.02, 0.01)
    for r, b in [(1.0, 0.3), (4.5, -2.0), (0.2, math.pi)]:
        point, expected = range_bearing_to_point(np.array(r), np.array(b), noise)
        np.testing.assert_allclose(MODEL.point_covariance(point), expected, atol=1e-15)


def test_planar_covariances_are_the_point_covariances():
    points = np.array([[3.0, 0.5], [-1.0, 2.0], [0.0, -0.3]])
    expected = np.stack([MODEL.point_covariance(p) for p in points])
    np.testing.assert_allclose(MODEL.planar_covariances(points), expected, atol=1e-15)


def test_3d_covariance_matches_a_numerical_jacobian():
    r, b, e = 3.0, 0.7, -0.4

    def point(v):
        return v[0] * np.array(
            [math.cos(v[2]) * math.cos(v[1]), math.cos(v[2]) * math.sin(v[1]), math.sin(v[2])]
        )

    v = np.array([r, b, e])
    J = np.column_stack([(point(v + h) - point(v - h)) / 2e-6 for h in np.eye(3) * 1e-6])
    S = np.diag([MODEL.range_sigma(r) ** 2, 0.01**2, 0.02**2])
    p, cov = range_bearing_elevation_to_point(r, b, e, MODEL)
    np.testing.assert_allclose(p, point(v), atol=1e-12)
    np.testing.assert_allclose(cov, J @ S @ J.T, rtol=1e-7, atol=1e-12)
    up = MODEL.point_covariance(np.array([0.0, 0.0, 2.0]))  # straight up: still PSD, finite
    assert np.all(np.linalg.eigvalsh(up) > 0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"range_sigma0": 0.0},
        {"bearing_sigma": -1.0},
        {"range_sigma_slope": float("nan")},
        {"elevation_sigma": 0.0},
        {"bearing_sigma": True},
    ],
)
def test_bad_coefficients_raise_value_error(kwargs):
    args = {"range_sigma0": 0.03, "range_sigma_slope": 0.02, "bearing_sigma": 0.01}
    args.update(kwargs)
    with pytest.raises(ValueError):
        RangeBearingModel(**args)


def test_lists_build_one_model_per_frame_and_skip_as_given():
    got = reading_models_from_lists(
        ["base_link", "cam"], ["range_bearing", "as_given"], [0.03, 0.02, 0.01, 0.01, 1, 1, 1, 1]
    )
    assert got == {"base_link": RangeBearingModel(0.03, 0.02, 0.01, 0.01)}
    for bad in [
        (["a"], [], [0.1, 0.1, 0.1, 0.1]),
        (["a"], ["range_bearing"], [0.1, 0.1, 0.1]),
        (["a"], ["polar"], [0.1, 0.1, 0.1, 0.1]),
        (["a", "a"], ["as_given", "as_given"], [0.1] * 8),
        (["a"], ["range_bearing"], [0.0, 0.1, 0.1, 0.1]),
    ]:
        with pytest.raises(ValueError):
            reading_models_from_lists(*bad)


def _point(x: float, y: float, cov: np.ndarray) -> UncertainTransform:
    info = np.zeros((3, 3))
    info[:2, :2] = np.linalg.inv(cov)
    return UncertainTransform.from_parent_information(SE2(x, y, 0.0), info)


def _estimator(**kw) -> Estimator:
    return Estimator(EstimatorConfig(window=0, reading_models={"base_link": MODEL}, **kw))


def test_first_reading_takes_the_law_at_the_measured_point():
    est = _estimator()
    est.odometry(UncertainTransform(SE2.identity(), np.eye(3) * 1e-9), 1.0)
    given = np.eye(2) * 1e-4  # what the message says is replaced by the law
    assert est.observe("base_link", "B", _point(3.0, 0.0, given), 1.0).accepted
    cov = np.linalg.inv(est.relation("base_link", "B").information[:2, :2])
    np.testing.assert_allclose(cov, MODEL.point_covariance(np.array([3.0, 0.0])), rtol=1e-6)


def test_later_readings_take_the_law_at_the_predicted_point():
    # Along the x axis only the range noise matters: a scalar Kalman filter whose reading
    # variance is sigma_r(prediction)^2 gives the expected mean; weighed at the measured
    # ranges instead (as given) the short reading counts more and the mean ends shorter.
    def kalman(readings, variance_at):
        x, p = 3.0, MODEL.range_sigma(3.0) ** 2
        for z in readings:
            r = variance_at(x, z)
            x, p = x + p / (p + r) * (z - x), p * r / (p + r)
        return x

    est = _estimator(gate_probability=1.0)
    est.odometry(UncertainTransform(SE2.identity(), np.eye(3) * 1e-9), 1.0)
    est.observe("base_link", "B", _point(3.0, 0.0, np.eye(2)), 1.0)
    first = est.store.copy()
    readings = (2.8, 3.2, 2.9)
    for k, z in enumerate(readings):
        est.observe("base_link", "B", _point(z, 0.0, np.eye(2) * 1e-6), 1.1 + 0.1 * k)
    predicted = kalman(readings, lambda x, z: MODEL.range_sigma(x) ** 2)
    np.testing.assert_allclose(est.relation("base_link", "B").mean.x, predicted, atol=1e-6)
    plain = Estimator(EstimatorConfig(window=0, gate_probability=1.0), store=first)
    noise = RangeBearingNoise(0.03, 0.02, 0.01)
    for k, z in enumerate(readings):
        _, cov = range_bearing_to_point(np.array(z), np.array(0.0), noise)
        plain.observe("base_link", "B", _point(z, 0.0, cov), 1.1 + 0.1 * k)
    measured = kalman(readings, lambda x, z: MODEL.range_sigma(z) ** 2)
    np.testing.assert_allclose(plain.relation("base_link", "B").mean.x, measured, atol=1e-6)
    assert measured < predicted - 1e-3


def test_full_pose_reading_keeps_its_rotation_variance_and_drops_cross_terms():
    est = _estimator()
    est.odometry(UncertainTransform(SE2.identity(), np.eye(3) * 1e-9), 1.0)
    cov = np.array([[1e-4, 0, 2e-5], [0, 1e-4, 0], [2e-5, 0, 0.0025]])
    reading = UncertainTransform.from_parent_cov(SE2(2.0, 1.0, 0.5), cov)
    assert est.observe("base_link", "T", reading, 1.0).accepted
    got = est.relation("base_link", "T").parent_cov()
    np.testing.assert_allclose(got[:2, :2], MODEL.point_covariance(np.array([2.0, 1.0])), rtol=1e-5)
    np.testing.assert_allclose(got[2, 2], 0.0025, rtol=1e-5)
    np.testing.assert_allclose(got[:2, 2], 0.0, atol=1e-9)


def test_sensor_frame_prediction_goes_through_the_mount():
    mount = UncertainTransform(SE2(0.5, 0.0, math.pi / 2), np.eye(3) * 1e-12)
    est = Estimator(
        EstimatorConfig(window=0, sensor_mounts={"cam": mount}, reading_models={"cam": MODEL})
    )
    est.odometry(UncertainTransform(SE2.identity(), np.eye(3) * 1e-9), 1.0)
    assert est.observe("cam", "B", _point(2.0, 0.0, np.eye(2)), 1.0).accepted
    # the base sees B at (0.5, 2.0); the sensor at (2, 0): its law, rotated into the base
    R = SE2(0, 0, math.pi / 2).rotation
    expected = R @ MODEL.point_covariance(np.array([2.0, 0.0])) @ R.T
    cov = np.linalg.inv(est.relation("base_link", "B").information[:2, :2])
    np.testing.assert_allclose(cov, expected, rtol=1e-5)


def test_reading_model_of_an_unknown_frame_is_refused_by_the_config():
    with pytest.raises(ValueError, match="reading_models"):
        EstimatorConfig(reading_models={"cam": MODEL}).validate()
    with pytest.raises(ValueError, match="RangeBearingModel"):
        EstimatorConfig(reading_models={"base_link": object()}).validate()


def test_joint_relations_blocks_are_the_pairwise_relations():
    store = TransformStore(dim=3, auto_solve=False)
    rng = np.random.default_rng(4)
    store.add_relation("o", "a", UncertainTransform(SE3.exp(rng.normal(size=6)), np.eye(6) * 0.01))
    store.add_relation("a", "b", UncertainTransform(SE3.exp(rng.normal(size=6)), np.eye(6) * 0.02))
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) * 400.0
    store.add_relation(
        "b", "p", UncertainTransform.from_information(SE3.exp(rng.normal(size=6)), info)
    )
    store.add_relation("o", "b", UncertainTransform(SE3.exp(rng.normal(size=6)), np.eye(6) * 0.05))
    means, cov = store.joint_relations("o", ["a", "b", "p"])
    assert cov.shape == (15, 15)
    for k, (f, sl) in enumerate(zip("ab", (slice(0, 6), slice(6, 12)), strict=True)):
        rel = store.relation("o", f)
        assert means[k].is_close(rel.mean, 1e-12)
        np.testing.assert_allclose(cov[sl, sl], rel.cov, atol=1e-12)
    rel = store.relation("o", "p")
    np.testing.assert_allclose(means[2].translation, rel.mean.translation, atol=1e-12)
    np.testing.assert_allclose(
        cov[12:, 12:], np.linalg.inv(rel.information[:3, :3]), rtol=1e-8, atol=1e-12
    )
    assert np.abs(cov[:6, 6:12]).max() > 1e-4  # a and b are correlated through o
    with pytest.raises(ValueError):
        store.joint_relations("o", ["a", "a"])
    with pytest.raises(ValueError):
        store.joint_relations("p", ["a"])
