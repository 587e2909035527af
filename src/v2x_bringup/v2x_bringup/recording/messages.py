"""ROS 2 message classes and QoS profiles as a bag stores them (recorder, player, tests).

``message_class("pkg/msg/Type")`` imports the rclpy message class of a type name;
:func:`qos_to_rosbags` writes an rclpy QoS profile as the ``offered_qos_profiles`` entry of
rosbag2's metadata (rosbags' ``Qos``: policies by name, durations in sec/nsec, "infinite" as
2^63 - 1 ns) - the profile the player adapts its publishers from.
"""

from __future__ import annotations

import importlib
from typing import Any

from rclpy.qos import QoSProfile
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from ..errors import ParameterError

#: rosbag2's "infinite" duration [ns].
INFINITE_NS = 2**63 - 1


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Type``."""
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError) as exc:
        raise ParameterError(f"message type {msgtype!r} cannot be imported: {exc}") from None


def _qos_time(ns: int) -> QosTime:
    ns = min(int(ns), INFINITE_NS)
    sec, nsec = divmod(ns, 1_000_000_000)
    return QosTime(int(sec), int(nsec))


def qos_to_rosbags(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile as rosbags' Qos (by policy name; durations in sec/nsec)."""

    def pick(enum: Any, value: Any) -> Any:
        name = getattr(value, "name", None)
        if name is None or name not in enum.__members__:
            return enum.UNKNOWN
        return enum[name]

    return Qos(
        pick(QosHistory, profile.history),
        int(profile.depth),
        pick(QosReliability, profile.reliability),
        pick(QosDurability, profile.durability),
        _qos_time(profile.deadline.nanoseconds),
        _qos_time(profile.lifespan.nanoseconds),
        pick(QosLiveliness, profile.liveliness),
        _qos_time(profile.liveliness_lease_duration.nanoseconds),
        bool(profile.avoid_ros_namespace_conventions),
    )
