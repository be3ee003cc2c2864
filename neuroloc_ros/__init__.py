"""NeuroLoc learned visual localization for ROS 2."""

__version__ = "0.1.0"
