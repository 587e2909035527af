"""Recording: the recorder and player nodes, the ``v2x-bag`` tool and bag I/O (docs/bags.md).

Modules: ``recorder`` (``recorder_node``), ``player`` (``player_node``), ``bagtool``
(``v2x-bag``; reading, writing, repairing rosbag2 MCAP bags without rclpy), ``messages`` (ROS
message classes and QoS profiles as a bag stores them), ``core.bagio`` (the MCAP scanner,
no ROS), ``core.settings`` (the nodes' settings). The names below are the API for the other
roles and for users; importing this package imports none of them until first use
(``v2x_bringup.lazy``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import exports

if TYPE_CHECKING:
    from .bagtool import BagWriter, info, iter_decoded, iter_raw, open_reader, repair, typestore
    from .core.bagio import McapScan, scan_mcap
    from .core.settings import PlayerSettings, RecorderSettings
    from .messages import message_class, qos_to_rosbags
    from .player import PlayerNode, playback_qos
    from .recorder import RecorderNode

__all__ = [
    "BagWriter",
    "McapScan",
    "PlayerNode",
    "PlayerSettings",
    "RecorderNode",
    "RecorderSettings",
    "info",
    "iter_decoded",
    "iter_raw",
    "message_class",
    "open_reader",
    "playback_qos",
    "qos_to_rosbags",
    "repair",
    "scan_mcap",
    "typestore",
]

__getattr__ = exports(__name__, __file__)
