"""README section 5 documents the estimator node as it is (parameters, refusal reasons)."""

from __future__ import annotations

from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def _section5() -> str:
    text = README.read_text()
    start = text.index("## 5. The estimator node")
    return text[start : text.index("\n## 6.", start)]


def test_readme_parameter_table_is_the_declared_table():
    pytest.importorskip("rclpy")
    from orasis_uncertainty.ros.estimator_node import parameters_markdown

    assert parameters_markdown() in _section5()


def test_readme_names_every_refusal_reason():
    from orasis_uncertainty.estimation.estimator import REJECT_REASONS
    from orasis_uncertainty.ros.conversions import REASONS

    section = _section5()
    missing = [r for r in (*REJECT_REASONS, *REASONS) if f"`{r}`" not in section]
    assert not missing, f"README section 5 does not name: {missing}"


def test_readme_names_every_topic_and_service():
    section = _section5()
    for name in ("odometry", "odom", "observations", "relations_in", "beacons", "relations"):
        assert f"| `{name}` |" in section, name
    for name in ("beacon_markers", "/diagnostics", "~/reset", "~/save", "map_file"):
        assert name in section, name
