"""Uncertain transforms: mean + covariance on SE(n), propagation, cubature, chains, statistics."""
