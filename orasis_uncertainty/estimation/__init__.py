"""The estimator: odometry and readings in, store updates and beacon estimates out (no ROS)."""
