"""Chains of relative transforms: exact moments, the paper's limit theorem, and compounding.

One import for three modules:

- :mod:`.chain_se2`: exact moments of planar chains (:func:`chain_moments`, the convention
  and the method are in that module's docstring), the same recursion for any increment law
  (:func:`chain_moments_from_increments`), the limit constant :func:`theta_limit`, first
  order and Monte Carlo references;
- :mod:`.chain_se3`: Mardia's normality statistics and SE(3) chains (:func:`se3_chain_moments`,
  :func:`se3_theta_limit`, Monte Carlo);
- :mod:`.chain_compound`: :func:`compound_chain` / :func:`compound_prefixes` for chains of
  UncertainTransforms.
"""

from __future__ import annotations

from orasis_uncertainty.uncertainty.chain_compound import compound_chain, compound_prefixes
from orasis_uncertainty.uncertainty.chain_se2 import (
    ChainMoments,
    chain_first_order,
    chain_moments,
    chain_moments_from_increments,
    eigenvalue_ratio,
    se2_increment_nodes,
    simulate_chains,
    theta_limit,
)
from orasis_uncertainty.uncertainty.chain_se3 import (
    MardiaStatistics,
    isotropic_rotation_mean,
    mardia,
    se3_chain_moments,
    se3_increment_nodes,
    se3_theta_limit,
    simulate_se3_chains,
)

__all__ = [
    "ChainMoments",
    "MardiaStatistics",
    "chain_first_order",
    "chain_moments",
    "chain_moments_from_increments",
    "compound_chain",
    "compound_prefixes",
    "eigenvalue_ratio",
    "isotropic_rotation_mean",
    "mardia",
    "se2_increment_nodes",
    "se3_chain_moments",
    "se3_increment_nodes",
    "se3_theta_limit",
    "simulate_chains",
    "simulate_se3_chains",
    "theta_limit",
]
