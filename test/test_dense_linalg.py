"""The dense store's linear-algebra kernels equal the plain numpy expressions they replace."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.mapping.dense_linalg import spd_inverse, spd_solve, subtract_low_rank


@pytest.mark.parametrize(
    ("m", "cols", "layout"),
    [(12, 12, "c"), (12, 15, "c"), (9, 9, "f"), (456, 480, "c")],
)
def test_subtract_low_rank_equals_the_product(m, cols, layout):
    """The in-place rank-k update of the filter equals ``P -= X @ Y.T`` on the active block,
    leaves the spare rows and columns of the buffer alone, and falls back to the plain
    product for a buffer dgemm cannot write in place (Fortran order)."""
    rng = np.random.default_rng(3)
    buf = rng.normal(size=(cols, cols))
    if layout == "f":
        buf = np.asfortranarray(buf)
    X, Y = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    expected = buf.copy()
    expected[:m, :m] -= X @ Y.T
    subtract_low_rank(buf, m, X, Y)
    np.testing.assert_allclose(buf, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(buf[m:], expected[m:])
    np.testing.assert_array_equal(buf[:, m:], expected[:, m:])


@pytest.mark.parametrize("layout", ["c", "f", "c_view"])
def test_spd_solve_and_inverse_any_layout(layout):
    """spd_solve and spd_inverse give numpy's solution and inverse for an SPD matrix stored
    row-major, column-major or as a row-major view into a larger array (the solver's free
    block); a singular matrix is refused with a ValueError whatever the layout."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(40, 40))
    H = A @ A.T + 40 * np.eye(40)
    big = np.zeros((43, 43))
    big[3:, 3:] = H
    M = {"c": H.copy(), "f": np.asfortranarray(H), "c_view": big[3:, 3:]}[layout]
    b = rng.normal(size=(40, 7))
    np.testing.assert_allclose(spd_solve(M, b), np.linalg.solve(H, b), rtol=0, atol=1e-12)
    C = spd_inverse(M)
    np.testing.assert_array_equal(C, C.T)
    np.testing.assert_allclose(C, np.linalg.inv(H), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(M, H)  # the input is not overwritten
    S = M.copy()
    S[:, 0] = S[0, :] = 0.0
    with pytest.raises(ValueError, match="singular"):
        spd_inverse(S)
    with pytest.raises(ValueError, match="singular"):
        spd_solve(S, b)
