"""Thin ROS 2 layer: message conversions and nodes. Only this subpackage imports rclpy."""
