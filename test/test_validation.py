"""Input validation: every defect raises ValueError naming the argument and the defect;
valid input passes through unchanged (nothing repaired)."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.geometry.validation import (
    check_covariance,
    check_covariance_eigh,
    check_finite,
    check_quaternion,
    check_rotation,
    check_shape,
)


def test_check_finite_passes_and_rejects_nan_inf():
    out = check_finite("a", [1, 2, 3])
    assert out.dtype == np.float64
    with pytest.raises(ValueError, match=r"^a: contains 1 non-finite"):
        check_finite("a", [1.0, np.nan, 3.0])
    with pytest.raises(ValueError, match=r"^b: contains 2 non-finite"):
        check_finite("b", [np.inf, -np.inf])
    with pytest.raises(ValueError, match=r"^c: cannot be converted"):
        check_finite("c", ["x", 1])


def test_check_shape_exact_wildcard_and_batch():
    check_shape("m", np.zeros((3, 3)), (3, 3))
    check_shape("m", np.zeros((7, 3)), (None, 3))
    check_shape("m", np.zeros((2, 5, 6, 6)), (..., 6, 6))
    check_shape("m", np.zeros((6, 6)), (..., 6, 6))
    with pytest.raises(ValueError, match=r"^m: expected shape \(3, 3\), got \(3, 4\)"):
        check_shape("m", np.zeros((3, 4)), (3, 3))
    with pytest.raises(ValueError, match=r"^v: expected shape \(3,\), got \(1, 3\)"):
        check_shape("v", np.zeros((1, 3)), (3,))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6, 6\)"):
        check_shape("m", np.zeros((6,)), (..., 6, 6))


def test_check_covariance_accepts_valid_zero_and_singular_psd():
    c = np.diag([0.1, 0.2, 0.3])
    out = check_covariance("cov", c, 3)
    np.testing.assert_array_equal(out, c)
    check_covariance("cov", np.zeros((3, 3)), 3)  # "unknown" is PSD
    v = np.array([1.0, 2.0, 3.0])
    check_covariance("cov", np.outer(v, v), 3)  # rank one, PSD
    # tiny negative eigenvalue from round-off is tolerated
    check_covariance("cov", np.outer(v, v) - 1e-15 * np.eye(3), 3)


def test_check_covariance_rejects_each_defect():
    with pytest.raises(ValueError, match=r"^cov: expected shape \(\.\.\., 3, 3\)"):
        check_covariance("cov", np.eye(2), 3)
    bad = np.eye(3)
    bad[0, 1] = np.nan
    with pytest.raises(ValueError, match=r"^cov: covariance contains non-finite"):
        check_covariance("cov", bad, 3)
    asym = np.eye(3)
    asym[0, 1] = 0.1
    with pytest.raises(ValueError, match=r"^cov: covariance is not symmetric"):
        check_covariance("cov", asym, 3)
    neg = np.diag([1.0, -0.01, 1.0])
    with pytest.raises(ValueError, match=r"^cov: covariance is not positive semi-definite"):
        check_covariance("cov", neg, 3)
    # symmetric, positive diagonal, but indefinite
    indef = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="smallest eigenvalue -1"):
        check_covariance("Sigma1", indef, 3)


def test_check_covariance_batch_reports_index():
    stack = np.broadcast_to(np.eye(6), (5, 6, 6)).copy()
    check_covariance("covs", stack, 6)
    stack[3, 5, 5] = -1.0
    with pytest.raises(ValueError, match=r"first at batch index \(3,\), 1 in all"):
        check_covariance("covs", stack, 6)


def test_check_rotation_orthonormal_and_det():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    check_rotation("R", R)
    check_rotation("R", R + 1e-8)  # within 1e-6
    with pytest.raises(ValueError, match=r"^R: rotation is not orthonormal"):
        check_rotation("R", R * 1.001)
    with pytest.raises(ValueError, match=r"^R: rotation has det -1"):
        check_rotation("R", np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"^R: expected a \(\.\.\., 3, 3\)"):
        check_rotation("R", np.eye(4))
    with pytest.raises(ValueError, match=r"^R: rotation contains non-finite"):
        check_rotation("R", np.full((3, 3), np.nan))
    check_rotation("R2", np.array([[0.0, -1.0], [1.0, 0.0]]))
    stack = np.broadcast_to(np.eye(3), (4, 3, 3)).copy()
    stack[2, 0, 0] = 2.0
    with pytest.raises(ValueError, match=r"batch index \(2,\)"):
        check_rotation("Rs", stack)


def test_check_quaternion_never_normalizes():
    q = np.array([0.0, 0.0, 0.0, 1.0005])
    out = check_quaternion("q", q)  # within 1e-3: accepted, returned unchanged
    np.testing.assert_array_equal(out, q)
    with pytest.raises(ValueError, match=r"^q: quaternion is not normalized \(\|q\| = 1.002"):
        check_quaternion("q", [0.0, 0.0, 0.0, 1.002])
    with pytest.raises(ValueError, match=r"^q: quaternion is not normalized \(\|q\| = 2"):
        check_quaternion("q", [0.0, 0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match=r"^q: quaternion is zero"):
        check_quaternion("q", [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^q: quaternion contains non-finite"):
        check_quaternion("q", [0.0, 0.0, np.inf, 1.0])
    with pytest.raises(ValueError, match=r"^q: expected shape"):
        check_quaternion("q", [0.0, 0.0, 1.0])
    qs = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    qs[1, 3] = 0.5
    with pytest.raises(ValueError, match=r"\|q\| = 0.5.*batch index \(1,\)"):
        check_quaternion("qs", qs)


def _defect(check, *args) -> str | None:
    """The defect named by the ValueError of ``check(*args)`` (its message up to the first
    parenthesis), or None when it passes."""
    try:
        check(*args)
    except ValueError as e:
        return str(e).split("(")[0].strip()
    return None


def test_single_and_stacked_checks_agree_on_the_same_defects():
    # single matrices take a scalar-code path; the rules must be the same as for stacks
    cases = [
        np.diag([1.0, 2.0, 3.0]),
        np.diag([1.0, -1e-3, 3.0]),
        np.array([[1.0, 1e-6, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) - 1e-15 * np.eye(3),
        np.zeros((3, 3)),
    ]
    for c in cases:
        single = _defect(check_covariance, "c", c, 3)
        stacked = _defect(check_covariance, "c", c[None], 3)
        assert single == stacked, (c, single, stacked)
    rots = [
        np.eye(3),
        np.diag([1.0, 1.0, -1.0]),
        np.eye(3) * 1.01,
        np.array([[0.0, -1.0], [1.0, 0.0]]),
    ]
    for r in rots:
        single = _defect(check_rotation, "R", r)
        stacked = _defect(check_rotation, "R", r[None])
        assert single == stacked, (r, single, stacked)
    for q in ([0, 0, 0, 1.0], [0, 0, 0, 1.01], [0, 0, 0, 0.0], [np.nan, 0, 0, 1.0]):
        single = _defect(check_quaternion, "q", q)
        stacked = _defect(check_quaternion, "q", [q])
        assert single == stacked, (q, single, stacked)


def test_check_covariance_eigh_of_an_exactly_symmetric_array_is_that_of_the_checked_path():
    # an exactly symmetric float64 array skips the symmetrization: the same decomposition,
    # bit for bit, as for the same matrix given as nested lists; refusals the same error
    rng = np.random.default_rng(5)
    for dim in (2, 3, 6):
        A = rng.normal(size=(dim, dim))
        C = A @ A.T
        C = 0.5 * (C + C.T)
        for got, want in zip(
            check_covariance_eigh("c", C, dim),
            check_covariance_eigh("c", C.tolist(), dim),
            strict=True,
        ):
            assert np.array_equal(got, want)
    bad = [np.diag([1.0, -1.0, 1.0]), np.diag([1.0, np.nan, 1.0]), np.diag([np.inf, 1.0, 1.0])]
    asym = np.eye(3)
    asym[0, 1] = 0.5
    bad.append(asym)
    for m in bad:
        with pytest.raises(ValueError) as fast:
            check_covariance_eigh("c", m, 3)
        with pytest.raises(ValueError) as checked:
            check_covariance_eigh("c", m.tolist(), 3)
        assert str(fast.value) == str(checked.value)
