"""Simulated worlds with ground truth (no ROS): what the simulator node publishes and the
consistency studies run."""
