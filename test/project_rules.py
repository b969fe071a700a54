"""Facts of the project rules (docs/development.md) that more than one test checks."""

from __future__ import annotations

# Top-level modules of ROS 2: the math core (orasis_uncertainty/ outside ros/) never imports
# them (test_lint checks the source, test_packaging imports the core with them blocked).
ROS_MODULES = (
    "rclpy",
    "rcl_interfaces",
    "builtin_interfaces",
    "geometry_msgs",
    "nav_msgs",
    "std_msgs",
    "std_srvs",
    "visualization_msgs",
    "diagnostic_msgs",
    "ament_index_python",
    "rosidl_runtime_py",
)
