"""The chain report: propagation methods held against Monte Carlo, tables and figures."""
