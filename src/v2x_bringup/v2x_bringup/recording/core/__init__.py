"""Functional core of the recording role (the standard library only; no ROS)."""
