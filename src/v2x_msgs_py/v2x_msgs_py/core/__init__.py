"""ROS-free numerics shared by every package: geometry and the observation model."""
