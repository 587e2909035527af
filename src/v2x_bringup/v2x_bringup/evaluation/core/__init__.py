"""Functional core of the evaluation role (numpy/scipy and the project's cores; no ROS)."""
