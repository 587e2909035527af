"""Functional core of the study role (numpy/scipy and the project's cores; no ROS)."""
