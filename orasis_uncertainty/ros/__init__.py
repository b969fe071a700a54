"""Thin ROS 2 layer: message conversions, the nodes and the client for other nodes. Only this
subpackage imports rclpy (lazily: importing it alone loads no ROS module)."""

from __future__ import annotations

from typing import Any

__all__ = ["EstimatorNotRunning", "RelationClient", "RelationNotAvailable", "StampedRelation"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from orasis_uncertainty.ros import client

        return getattr(client, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
