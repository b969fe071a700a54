"""Numerical core of the relative-transform store: a stochastic map kept consistent with a
pose graph.

Conventions (docs/conventions.md): poses are homogeneous matrices (3x3 in SE(2), 4x4 in SE(3)),
relative to the anchor frame of their connected component; uncertainty is a right
perturbation, ``T = mean . Exp(delta)``, tangent translation first. The state of a component
is the joint Gaussian over all its frames (Smith, Self & Cheeseman 1990, "Estimating
uncertain spatial relationships in robotics": the stochastic map): mean poses ``T`` and one
dense covariance ``P`` over the stacked perturbations (the anchor's block is zero: it fixes
the gauge).

A relation factor between frames a and b with measurement ``Z`` is the residual
``r = Log(Z^-1 T_a^-1 T_b)`` (GTSAM's BetweenFactor), with Jacobians
``dr/d delta_a = -Jr^-1(r) Ad(T_ab^-1)`` and ``dr/d delta_b = Jr^-1(r)`` (Sola et al. 2018,
"A micro Lie theory", eqs. 41-44 and 163). A position-only factor (a beacon without
orientation) is ``r = R_Z^T (t_ab - t_Z)``: the translation of ``Z^-1 T_a^-1 T_b``, which
does not depend on the child's orientation (the Log would mix the unknown rotation into the
translation). Factors are whitened: ``y = W r`` with ``W^T W`` the factor information, so a
partial (rank-deficient) information is handled by the same code.

Operations and their cost in the number n of frames of the component:

- a frame observed for the first time is appended (``augment``), O(n);
- a relation between two frames already in the component is an iterated EKF update on the
  manifold (``iekf_update``), O(n^2), with the innovation's Mahalanobis distance for gating;
- a relation between two components joins them (``join``), O(n^2);
- moving a frame by an uncertain increment and marginalizing its old pose (``advance``) is
  O(n) (O(n^2) when the moving frame is the anchor: the gauge moves with it);
- marginalizing a frame drops its rows and columns (``remove_slot``), O(n) (plus O(n^2) for
  a change of gauge when it is the anchor);
- ``batch_solve`` re-runs Gauss-Newton on the manifold over the factors kept since the last
  marginalization (and the marginal prior that marginalization left), and replaces ``T`` and
  ``P`` by the optimum and the inverse information matrix there: the exact pose-graph
  marginals (what GTSAM's Marginals returns for the same graph), O(n^3), dense.

This module is the pose graph's public face: ``Component`` joins the state
(``component.StochasticMap``), the measurement updates (``component_filter``) and the batch
solve (``component_solver``); ``Group`` (``group``), ``Factor`` and the fusions
(``graph_factors``) and the dense kernels (``dense_linalg``) live in their own modules and are
re-exported here.
"""

from __future__ import annotations

from orasis_uncertainty.mapping.component_filter import FilterUpdates, index_pair
from orasis_uncertainty.mapping.component_solver import BatchSolver, SolveReport
from orasis_uncertainty.mapping.dense_linalg import thin_product
from orasis_uncertainty.mapping.graph_factors import (
    Factor,
    fuse_between,
    fuse_between_many,
    fuse_points,
    whitening,
)
from orasis_uncertainty.mapping.group import Group

__all__ = [
    "Component",
    "Factor",
    "Group",
    "SolveReport",
    "fuse_between",
    "fuse_between_many",
    "fuse_points",
    "index_pair",
    "thin_product",
    "whitening",
]


class Component(FilterUpdates, BatchSolver):
    """The joint Gaussian (stochastic map) over one connected group of frames, with its
    measurement updates and its batch solve (see the module docstring)."""
