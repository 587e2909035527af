"""Functional core of v2x_bringup (numpy/scipy and the standard library only; no ROS)."""
