"""The ROS 2 node `neuroloc_node` and its pieces; `neuroloc_node` holds the node, `entry` its `main`.

This package file imports nothing, so the pure modules (params, gating, relocalize, stats, slot)
load without rclpy for the bag tools and tests.
"""
