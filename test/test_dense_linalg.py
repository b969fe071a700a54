"""The dense store's linear-algebra kernels equal the plain numpy expressions they replace."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.mapping.dense_linalg import subtract_low_rank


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
