"""Motion and sensor models: odometry noise, range-bearing readings and their calibration."""
