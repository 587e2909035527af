"""The ROS side of the time policy (:mod:`v2x_msgs_py.core.timepolicy`; docs/reliability.md).

:func:`clock_now_ns` reads a node's clock for the future-stamp check (None while simulated time
has not started); :func:`on_clock_jump_back` calls back when the node's ROS clock jumps
backwards (a bag played again with /clock) or switches between system and simulated time.
"""

from __future__ import annotations

from collections.abc import Callable

from rclpy.clock import ClockChange, JumpHandle, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.node import Node

#: Any jump backwards of the ROS clock counts (the player's /clock never steps back within a pass).
_BACKWARD = JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1), on_clock_change=True)


def clock_now_ns(node: Node) -> int | None:
    """The node clock [ns], or None when it runs on simulated time that has not started."""
    clock = node.get_clock()
    now = int(clock.now().nanoseconds)
    if now == 0 and getattr(clock, "ros_time_is_active", False):
        return None
    return now


def on_clock_jump_back(node: Node, callback: Callable[[str], None]) -> JumpHandle:
    """Call ``callback(description)`` when the node's clock jumps backwards or changes between
    system time and simulated time. Keep the returned handle (it owns the registration)."""

    def post(jump: TimeJump) -> None:
        if jump.clock_change in (ClockChange.ROS_TIME_ACTIVATED, ClockChange.ROS_TIME_DEACTIVATED):
            callback(f"clock changed ({jump.clock_change.name})")
        elif jump.delta.nanoseconds < 0:
            callback(f"clock jumped back by {-jump.delta.nanoseconds / 1e9:.6g} s")

    return node.get_clock().create_jump_callback(_BACKWARD, post_callback=post)


__all__ = ["clock_now_ns", "on_clock_jump_back"]
