"""Metrics against ground truth (NEES, RMSE, placement) and the figures that show them."""
