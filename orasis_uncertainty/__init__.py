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

from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.mapping.store import RelationResult, TransformStore
from orasis_uncertainty.uncertainty.chain import chain_moments, compound_chain, compound_prefixes
from orasis_uncertainty.uncertainty.uncertain_transform import (
    UncertainTransform,
    UncertainTransformBatch,
)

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
