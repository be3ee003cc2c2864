"""Numpy-level conversions between ROS message fields and arrays (no torch, no rclpy)."""
