"""Numerical core of the estimator (numpy/scipy only, no ROS)."""
