"""Evaluation helpers: the band of the mean NEES when landmark errors share a component."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.uncertainty.statistics import nees_band


def test_shared_band_of_independent_landmarks_is_the_chi_square_band():
    # 15 independent landmarks with different covariances: 20,000 seeded draws reproduce the
    # chi-square band of 15 trials to within its Monte Carlo error (~0.02 at these quantiles).
    rng = np.random.default_rng(5)
    blocks = []
    for _ in range(15):
        a = rng.normal(size=(2, 2))
        blocks.append(a @ a.T + 0.1 * np.eye(2))
    joint = np.zeros((30, 30))
    for i, b in enumerate(blocks):
        joint[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = b
    low, high = ev.mean_nees_band_shared(joint, samples=20000, seed=1)
    ref = nees_band(2, 15)
    assert low == pytest.approx(ref[0], abs=0.05)
    assert high == pytest.approx(ref[1], abs=0.08)


def test_a_shared_error_widens_the_band_towards_a_single_trial():
    # every landmark carries the same error (plus 1 % of its own): the mean NEES is then
    # close to one chi-square(2) draw, whose 95 % band is [0.05, 7.4].
    n = 10
    joint = np.kron(np.ones((n, n)), np.eye(2)) + 0.01 * np.eye(2 * n)
    low, high = ev.mean_nees_band_shared(joint, samples=20000, seed=2)
    assert low < 0.1 and high > 6.5
    assert low < nees_band(2, n)[0] and high > nees_band(2, n)[1]


@pytest.mark.parametrize(
    ("joint", "kwargs"),
    [
        (np.eye(3), {}),
        (np.zeros((0, 0)), {}),
        (np.array([[1.0, 2.0], [0.0, 1.0]]), {}),
        (-np.eye(2), {}),
        (np.eye(2), {"samples": 10}),
        (np.eye(2), {"confidence": 1.0}),
    ],
)
def test_bad_joint_covariances_are_refused(joint, kwargs):
    with pytest.raises(ValueError):
        ev.mean_nees_band_shared(joint, **kwargs)


def test_shared_band_depends_only_on_the_correlations_between_landmarks():
    # rescaling each landmark's error by its own lower-triangular B_i (positive diagonal)
    # leaves every NEES unchanged; with the same seed the Cholesky factor is B L, so the draws
    # and the band are the same up to rounding
    rng = np.random.default_rng(7)
    n = 6
    a = rng.normal(size=(2 * n, 2 * n))
    joint = a @ a.T + 0.5 * np.kron(np.ones((n, n)), np.eye(2)) + 0.1 * np.eye(2 * n)
    b = np.zeros((2 * n, 2 * n))
    for i in range(n):
        b[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[rng.uniform(0.2, 3.0), 0.0], rng.normal(size=2)]
        b[2 * i + 1, 2 * i + 1] = abs(b[2 * i + 1, 2 * i + 1]) + 0.1
    scaled = b @ joint @ b.T
    scaled = 0.5 * (scaled + scaled.T)
    band = ev.mean_nees_band_shared(joint, samples=5000, seed=3)
    assert ev.mean_nees_band_shared(scaled, samples=5000, seed=3) == pytest.approx(band, rel=1e-8)


def test_landmark_names_sort_by_their_number():
    from orasis_uncertainty.evaluation.metrics import natural_key

    names = ["landmark_10", "landmark_6", "landmark_20", "landmark_9", "beacon_1"]
    assert sorted(names, key=natural_key) == [
        "beacon_1",
        "landmark_6",
        "landmark_9",
        "landmark_10",
        "landmark_20",
    ]
