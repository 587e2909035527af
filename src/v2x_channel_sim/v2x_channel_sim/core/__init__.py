"""Functional core of the channel simulator (numpy/scipy only, never rclpy)."""
