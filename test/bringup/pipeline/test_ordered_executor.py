"""OrderedExecutor serves the ready callbacks of one wait node by node in the order given."""

from __future__ import annotations

import itertools
import time
from typing import Any

import pytest


@pytest.mark.parametrize("add_order", [(0, 1, 2, 3), (3, 2, 1, 0), (2, 0, 3, 1)])
def test_ready_callbacks_follow_the_serving_order(ros_context: Any, add_order: tuple[int, ...]) -> None:
    """Four nodes subscribe one topic; one message makes all four ready in the same wait.
    Whatever the order of add_node, the callbacks run in the serving order, nodes not named
    in it last (in the order they were added); every callback runs exactly once."""
    from rclpy.node import Node
    from std_msgs.msg import String
    from v2x_bringup.pipeline.executor import OrderedExecutor

    from v2x_msgs_py import qos

    names = ["est", "trk", "rec", "extra"]
    ran: list[str] = []
    nodes = [Node(n, context=ros_context) for n in names]
    for name, node in zip(names, nodes, strict=True):
        node.create_subscription(String, "/ordered_topic", lambda _m, n=name: ran.append(n), qos.DATA)
    talker = Node("talker", context=ros_context)
    pub = talker.create_publisher(String, "/ordered_topic", qos.DATA)
    ex = OrderedExecutor(("est", "trk", "rec"), context=ros_context)
    for i in add_order:
        ex.add_node(nodes[i])
    try:
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() < 4 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.02)
        assert pub.get_subscription_count() == 4
        pub.publish(String(data="x"))
        time.sleep(0.2)  # delivered to every reader before the next wait
        for _ in itertools.repeat(None, 50):
            ex.spin_once(timeout_sec=0.02)
            if len(ran) == 4:
                break
        assert ran == ["est", "trk", "rec", "extra"]
        assert [n.get_name() for n in ex.get_nodes()] == ["est", "trk", "rec", "extra"]
        ex.remove_node(nodes[1])
        assert [n.get_name() for n in ex.get_nodes()] == ["est", "rec", "extra"]
    finally:
        ex.shutdown()
        for node in [*nodes, talker]:
            node.destroy_node()
