"""orasis-report on the reduced (--quick) setting, and the paper's example functions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from orasis_uncertainty.analysis.chain_report import (
    hilare_area_ratio,
    main,
    passability_probability,
)

FIGURES = {
    "chain_trace_vs_n.png",
    "limit_isotropy_gaussianity.png",
    "se3_limit.png",
    "hilare.png",
    "two_walls.png",
    "large_angle_banana.png",
}


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    pytest.importorskip("matplotlib")
    out = tmp_path_factory.mktemp("report")
    assert main(["--quick", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_quick_report_writes_markdown_and_png_figures(quick_report):
    md = (quick_report / "report.md").read_text(encoding="utf-8")
    for heading in ("## 1.", "## 2.", "## 3.", "## 4.", "## 5.", "## 6."):
        assert heading in md
    assert "| s (rad) | n | chains | E x exact | E x MC | E x 1st" in md  # side-by-side table
    for name in FIGURES:
        png = quick_report / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert png.stat().st_size > 10_000, name
        assert f"(figures/{name})" in md


@pytest.mark.slow
def test_quick_report_key_numbers_are_sane(quick_report):
    num = json.loads((quick_report / "report_numbers.json").read_text(encoding="utf-8"))
    assert num["quick"] is True
    assert set(num["figures"]) == FIGURES
    assert num["seconds"] < 60
    assert num["table_max_z"] < 4.5  # exact moments within Monte Carlo error
    assert num["table_max_first_order_ratio"] > 1000  # first order off by orders of magnitude
    for key, value in num.items():
        if key.startswith("theta_rel_err_1e6"):
            assert value < 1e-3, key
    assert num["se3_theta_rel_err_1e6"] < 1e-3
    assert num["se3_max_z"] < 4.5
    assert abs(num["mardia_z_5"]) > 10  # a 5-step banana is far from Gaussian
    assert num["hilare_ratio[0.05]"] == pytest.approx(20.0, rel=1e-9)
    assert num["hilare_chain_ratio_1e6[0.01]"] < 1.05  # long chains: isotropic
    assert num["hilare_chain_ratio_100[0.01]"] > 5
    assert 0.85 < num["walls_p_absolute"] < 0.95
    assert num["walls_p_relative"] > 0.9999
    assert num["walls_p_cross"] == pytest.approx(num["walls_p_relative"], abs=1e-9)
    assert num["walls_mc_z_max"] < 4.5
    assert num["two_rel_err_first[1.0]"] > 5 * num["two_rel_err_precise[1.0]"]
    assert num["chain_lin_err[1.0,10]"] > 5
    assert num["chain_mc_err[1.0,10]"] < 0.05
    assert num["right_chain_mc_err[0.7,5]"] < 0.05  # node recursion vs the core's law in MC


def test_hilare_area_ratio_is_sqrt_of_eigenvalue_ratio():
    a = math.radians(30)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    assert hilare_area_ratio(R @ np.diag([1.0, 0.05**2]) @ R.T) == pytest.approx(20.0)
    assert hilare_area_ratio(np.eye(2) * 3.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="cov"):
        hilare_area_ratio(np.diag([1.0, 0.0]))


def test_passability_probability_matches_the_rice_distribution():
    # |D| for D ~ N((2, 0), s^2 I) is Rice(nu = 2, s): P(|D| <= 1) = int_0^1 rice pdf.
    for s in (1.0, math.sqrt(2.0), 0.25):
        r = np.linspace(0.0, 1.0, 200_001)
        pdf = r / s**2 * np.exp(-(r**2 + 4.0) / (2 * s**2)) * np.i0(2.0 * r / s**2)
        inside = np.trapezoid(pdf, r)
        got = passability_probability([2.0, 0.0], s**2 * np.eye(2), 1.0)
        assert got == pytest.approx(1.0 - inside, abs=1e-9)
