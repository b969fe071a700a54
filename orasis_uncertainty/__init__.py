"""orasis_uncertainty: uncertain relative transforms on SE(2) and SE(3).

Layers, each a subpackage that imports only lower ones:

- ``geometry``: SO(3), SE(2), SE(3) and argument checks;
- ``uncertainty``: the uncertain transform, propagation methods, cubature, chains, statistics;
- ``models``: motion and sensor models;
- ``mapping``: the pose graph, the relative-transform store and its persistence;
- ``estimation``: the estimator that turns odometry and readings into store updates;
- ``simulation``, ``datasets``: data sources for the estimator (simulated, recorded);
- ``evaluation``, ``analysis``: what judges the estimates and the propagation methods;
- ``ros``: the ROS 2 nodes and message conversions (the only layer that imports rclpy);
- ``apps``: the command-line programs.

The names below are the library's public entry points.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
    from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
    from orasis_uncertainty.mapping.store import RelationResult, TransformStore
    from orasis_uncertainty.uncertainty.chain import (
        chain_moments,
        compound_chain,
        compound_prefixes,
    )
    from orasis_uncertainty.uncertainty.uncertain_transform import (
        UncertainTransform,
        UncertainTransformBatch,
    )

#: each public name and the module that defines it, imported on first use (PEP 562), so that
#: importing a light submodule (e.g. ``ros.stop_signals``, first in every executable) does not
#: load numpy and the whole library first
_PUBLIC = {
    "SE2": "orasis_uncertainty.geometry.se2",
    "SE2Batch": "orasis_uncertainty.geometry.se2",
    "SE3": "orasis_uncertainty.geometry.se3",
    "SE3Batch": "orasis_uncertainty.geometry.se3",
    "RelationResult": "orasis_uncertainty.mapping.store",
    "TransformStore": "orasis_uncertainty.mapping.store",
    "UncertainTransform": "orasis_uncertainty.uncertainty.uncertain_transform",
    "UncertainTransformBatch": "orasis_uncertainty.uncertainty.uncertain_transform",
    "chain_moments": "orasis_uncertainty.uncertainty.chain",
    "compound_chain": "orasis_uncertainty.uncertainty.chain",
    "compound_prefixes": "orasis_uncertainty.uncertainty.chain",
}

__all__ = [
    "SE2",
    "SE3",
    "RelationResult",
    "SE2Batch",
    "SE3Batch",
    "TransformStore",
    "UncertainTransform",
    "UncertainTransformBatch",
    "chain_moments",
    "compound_chain",
    "compound_prefixes",
]


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
