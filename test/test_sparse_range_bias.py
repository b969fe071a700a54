"""Calibration parameters in the sparse store: range-biased position-only readings
(``SparseTransformStore.add_calibration`` / ``add_relation(range_bias=...)``): Jacobians
against finite differences, the batch optimum against an independent least-squares solve, a
known range offset found, gating with the bias, and refusals that leave the store unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares  # type: ignore[import-untyped]

from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

POSES = np.array(
    [[0, 0, 0], [2, 0, 0.5], [4, 1, 1.0], [1, 3, -2], [5, 4, 2.5], [-1, 2, -0.7]], dtype=float
)
LANDMARKS = np.array([[3, 2], [6, 1], [1, 5], [-2, -1]], dtype=float)
POSE_COV = np.diag([1e-4, 1e-4, 1e-5])
SIGMA = 0.02  # m, reading noise per axis
PRIOR_SIGMA = 0.2  # m, the calibration's prior


def _point(p: np.ndarray, cov: np.ndarray) -> UncertainTransform:
    info = np.zeros((3, 3))
    info[:2, :2] = np.linalg.inv(cov)
    return UncertainTransform.from_information(SE2(float(p[0]), float(p[1]), 0.0), info)


def _readings(bias: float, seed: int) -> list[tuple[int, int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for i, p in enumerate(POSES):
        for j, lm in enumerate(LANDMARKS):
            t = g.transform_points(g.inverse(p), lm[None, :])[0]
            z = t + bias * t / np.linalg.norm(t) + rng.normal(0.0, SIGMA, 2)
            out.append((i, j, z))
    return out


def _store(readings, poses: np.ndarray = POSES) -> SparseTransformStore:
    store = SparseTransformStore(2)
    store.add_calibration("camera", PRIOR_SIGMA)
    for i, p in enumerate(poses):
        store.add_relation("world", f"p{i}", UncertainTransform(SE2(*p), POSE_COV))
    for i, j, z in readings:
        result = store.add_relation(
            f"p{i}", f"l{j}", _point(z, np.eye(2) * SIGMA**2), range_bias="camera"
        )
        assert result.accepted
    return store


@pytest.mark.parametrize("dim", [2, 3])
def test_range_bias_jacobians_match_finite_differences(dim: int) -> None:
    rng = np.random.default_rng(7)
    n, k = dim + 1, 5
    D = 3 if dim == 2 else 6
    Ta = fg.exp_retract(np.broadcast_to(np.eye(n), (k, n, n)).copy(), rng.normal(0, 1, (k, D)))
    Ta[:, :dim, dim] = rng.normal(0, 2, (k, dim))
    pb = rng.normal(0, 3, (k, dim))
    Z = fg.exp_retract(np.broadcast_to(np.eye(n), (k, n, n)).copy(), rng.normal(0, 1, (k, D)))
    bias = rng.normal(0, 0.1, k)
    _r, Ja, Jb, Jc = fg.range_bias_terms(Ta, pb, Z, bias)
    h = 1e-6
    for c in range(D):
        e = np.zeros((k, D))
        e[:, c] = h
        rp = fg.range_bias_terms(fg.exp_retract(Ta, e), pb, Z, bias)[0]
        rm = fg.range_bias_terms(fg.exp_retract(Ta, -e), pb, Z, bias)[0]
        np.testing.assert_allclose(Ja[:, :, c], (rp - rm) / (2 * h), atol=1e-7)
    for c in range(dim):
        e = np.zeros((k, dim))
        e[:, c] = h
        rp = fg.range_bias_terms(Ta, pb + e, Z, bias)[0]
        rm = fg.range_bias_terms(Ta, pb - e, Z, bias)[0]
        np.testing.assert_allclose(Jb[:, :, c], (rp - rm) / (2 * h), atol=1e-7)
    rp = fg.range_bias_terms(Ta, pb, Z, bias + h)[0]
    rm = fg.range_bias_terms(Ta, pb, Z, bias - h)[0]
    np.testing.assert_allclose(Jc[:, :, 0], (rp - rm) / (2 * h), atol=1e-7)
    # with zero bias the residual is the plain point factor's
    r0 = fg.range_bias_terms(Ta, pb, Z, np.zeros(k))[0]
    np.testing.assert_allclose(r0, fg.point_terms(Ta, pb, Z)[0], atol=1e-12)


def test_store_batch_optimum_equals_an_independent_least_squares_solve() -> None:
    readings = _readings(0.1, seed=3)
    store = _store(readings)
    names = [f"l{j}" for j in range(len(LANDMARKS))]
    mean, _cov = store.joint_positions(names, "world")
    bias, var = store.calibration("camera")
    W_pose = np.linalg.cholesky(np.linalg.inv(POSE_COV)).T

    def residual(x: np.ndarray) -> np.ndarray:
        poses = x[: 3 * len(POSES)].reshape(-1, 3)
        lms = x[3 * len(POSES) : -1].reshape(-1, 2)
        b = x[-1]
        out = [W_pose @ g.log(g.compose(g.inverse(POSES[i]), poses[i])) for i in range(len(POSES))]
        for i, j, z in readings:
            t = g.transform_points(g.inverse(poses[i]), lms[j][None, :])[0]
            out.append((t + b * t / np.linalg.norm(t) - z) / SIGMA)
        out.append(np.array([b / PRIOR_SIGMA]))
        return np.concatenate(out)

    x0 = np.concatenate([POSES.ravel(), LANDMARKS.ravel() + 0.05, [0.0]])
    ref = least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(mean, ref.x[3 * len(POSES) : -1].reshape(-1, 2), atol=1e-7)
    assert abs(bias - ref.x[-1]) < 1e-7
    # the variance: the reference's Gauss-Newton covariance of the bias
    cov_ref = np.linalg.inv(ref.jac.T @ ref.jac)
    assert var == pytest.approx(cov_ref[-1, -1], rel=1e-4)


def test_a_known_range_offset_is_found_and_the_map_is_not_pulled() -> None:
    offset = 0.12
    store = _store(_readings(offset, seed=5))
    bias, var = store.calibration("camera")
    assert abs(bias - offset) < 3 * np.sqrt(var)
    assert np.sqrt(var) < 0.02  # the readings determine it, not the prior
    mean, cov = store.joint_positions([f"l{j}" for j in range(len(LANDMARKS))], "world")
    err = (mean - LANDMARKS).ravel()
    assert float(err @ np.linalg.solve(cov, err)) < 20.1  # chi2(8) 0.99
    # the same readings without the bias state: the landmarks are pulled by the offset
    plain = SparseTransformStore(2)
    for i, p in enumerate(POSES):
        plain.add_relation("world", f"p{i}", UncertainTransform(SE2(*p), POSE_COV))
    for i, j, z in _readings(offset, seed=5):
        plain.add_relation(f"p{i}", f"l{j}", _point(z, np.eye(2) * SIGMA**2), gate=False)
    pulled, _ = plain.joint_positions([f"l{j}" for j in range(len(LANDMARKS))], "world")
    assert np.sqrt(np.mean((pulled - LANDMARKS) ** 2)) > 3 * np.sqrt(np.mean(err**2))


def test_without_an_offset_the_bias_stays_near_zero() -> None:
    store = _store(_readings(0.0, seed=11))
    bias, var = store.calibration("camera")
    assert abs(bias) < 3 * np.sqrt(var)


def test_gating_uses_the_current_bias() -> None:
    offset = 0.3
    readings = _readings(offset, seed=2)
    store = _store(readings[:-1])
    i, j, z = readings[-1]
    # consistent with the bias found: accepted (without the bias it is 15 sigma off)
    result = store.add_relation(
        f"p{i}", f"l{j}", _point(z, np.eye(2) * SIGMA**2), range_bias="camera"
    )
    assert result.accepted
    # 0.3 m off the ray's predicted point: gated, store unchanged
    frames, bias = store.frames(), store.calibration("camera")
    far = z + 0.3 * np.array([-z[1], z[0]]) / np.linalg.norm(z)
    result = store.add_relation(
        f"p{i}", f"l{j}", _point(far, np.eye(2) * SIGMA**2), range_bias="camera"
    )
    assert not result.accepted and result.reason == "gate"
    assert store.frames() == frames and store.calibration("camera") == bias


def test_a_new_point_is_placed_at_the_current_bias() -> None:
    store = _store(_readings(0.2, seed=4))
    p = POSES[0]
    lm = np.array([1.5, -2.0])
    t = g.transform_points(g.inverse(p), lm[None, :])[0]
    bias, _ = store.calibration("camera")
    z = t + 0.2 * t / np.linalg.norm(t)
    store.add_relation("p0", "new", _point(z, np.eye(2) * SIGMA**2), range_bias="camera")
    means = store.mean_poses("world")
    T0 = means["p0"]
    expected = T0[:2, :2] @ (z * (np.linalg.norm(z) - bias) / np.linalg.norm(z)) + T0[:2, 2]
    np.testing.assert_allclose(means["new"][:2, 2], expected, atol=1e-12)


def test_bad_input_is_refused_with_the_store_unchanged() -> None:
    store = _store(_readings(0.1, seed=6))
    before = (store.frames(), store.calibration("camera"), store.mean_poses("world")["l0"])

    def unchanged() -> None:
        assert store.frames() == before[0]
        assert store.calibration("camera") == before[1]
        np.testing.assert_array_equal(store.mean_poses("world")["l0"], before[2])

    z = np.array([1.0, 1.0])
    with pytest.raises(ValueError, match="no calibration named"):
        store.add_relation("p0", "l0", _point(z, np.eye(2) * 1e-4), range_bias="lens")
    with pytest.raises(ValueError, match="only a position-only relation"):
        store.add_relation(
            "p0", "p1", UncertainTransform(SE2(1.0, 0.0, 0.0), POSE_COV), range_bias="camera"
        )
    with pytest.raises(ValueError, match="non-zero range"):
        store.add_relation("p0", "x", _point(np.zeros(2), np.eye(2) * 1e-4), range_bias="camera")
    with pytest.raises(ValueError, match="another connected group"):
        store.add_relation("a", "b", _point(z, np.eye(2) * 1e-4), range_bias="camera")
    with pytest.raises(ValueError, match="marginalizing it is not supported"):
        store.marginalize("l0")
    for bad in (
        {"name": "camera", "sigma": 0.1},
        {"name": "c2", "sigma": 0.0},
        {"name": "c2", "sigma": float("nan")},
        {"name": "", "sigma": 0.1},
    ):
        with pytest.raises(ValueError):
            store.add_calibration(**bad)  # type: ignore[arg-type]
    assert store.calibrations() == ["camera"]
    unchanged()
    incremental = SparseTransformStore(2, auto_solve=False)
    incremental.add_calibration("camera", 0.1)
    incremental.add_relation("world", "p0", UncertainTransform(SE2(0.0, 0.0, 0.0), POSE_COV))
    with pytest.raises(ValueError, match="batch mode only"):
        incremental.add_relation("p0", "l0", _point(z, np.eye(2) * 1e-4), range_bias="camera")
    assert incremental.frames() == ["world", "p0"]


def test_a_copy_keeps_the_calibration() -> None:
    store = _store(_readings(0.1, seed=8))
    twin = store.copy()
    assert twin.calibration("camera") == store.calibration("camera")
    twin.add_relation("p0", "l0", _point(np.array([3.0, 2.0]), np.eye(2)), range_bias="camera")
    assert store.calibration("camera") != twin.calibration("camera")
