"""docs/node.md documents the estimator node as it is (parameters, refusal reasons, topics)."""

from __future__ import annotations

from pathlib import Path

import pytest

NODE_DOC = Path(__file__).resolve().parent.parent / "docs" / "node.md"


def _reference() -> str:
    return NODE_DOC.read_text()


def test_node_reference_parameter_table_is_the_declared_table():
    pytest.importorskip("rclpy")
    from orasis_uncertainty.ros.estimator_node import parameters_markdown

    assert parameters_markdown() in _reference(), (
        "docs/node.md's parameter table is stale: paste parameters_markdown() into it"
    )


def test_node_reference_names_every_refusal_reason():
    from orasis_uncertainty.estimation.estimator import REJECT_REASONS
    from orasis_uncertainty.ros.conversions import REASONS

    text = _reference()
    missing = [r for r in (*REJECT_REASONS, *REASONS) if f"`{r}`" not in text]
    assert not missing, f"docs/node.md does not name: {missing}"


def test_node_reference_names_every_topic_and_service():
    text = _reference()
    for name in ("odometry", "odom", "observations", "relations_in", "beacons", "relations"):
        assert f"| `{name}` |" in text, name
    for name in ("beacon_markers", "/diagnostics", "~/reset", "~/save", "map_file"):
        assert name in text, name
