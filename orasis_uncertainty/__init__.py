"""orasis_uncertainty: uncertain relative transforms on SE(2) and SE(3).

The math core (geometry, uncertainty propagation, the store, chains) is pure numpy and
imports without rclpy; the ROS layer lives in ``orasis_uncertainty.ros``.

Public names are resolved lazily, so ``import orasis_uncertainty`` stays cheap and a
missing optional piece fails only when it is used.
"""

from __future__ import annotations

import importlib
from typing import Any

# public name -> module (relative to this package) that defines it
_EXPORTS = {
    "SE2": "se2",
    "SE2Batch": "se2",
    "SE3": "se3",
    "SE3Batch": "se3",
    "UncertainTransform": "uncertain_transform",
    "UncertainTransformBatch": "uncertain_transform",
    "compound_chain": "chain",
    "compound_prefixes": "chain",
    "chain_moments": "chain",
    "TransformStore": "store",
    "RelationResult": "store",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'orasis_uncertainty' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
