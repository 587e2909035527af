"""wait_for_subscribers: nothing is published before the announced subscriptions match, and
the first exchange published afterwards is exchange 0 (nothing is lost to discovery)."""

from __future__ import annotations

import time
from typing import Any


def test_simulator_waits_for_matched_subscriptions(ros_context: Any) -> None:
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image
    from v2x_channel_sim.node import ChannelSimNode

    from v2x_msgs_py import conversions, qos

    sim = ChannelSimNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("use_sim_clock", value=True),
            Parameter("rate_factor", value=20.0),
            Parameter("start_delay_s", value=0.0),
            Parameter("max_exchanges", value=3),
            Parameter("wait_for_subscribers", value=1),
        ],
    )
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sim)
    try:
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.02)
        assert sim.published == 0  # nobody listens yet: the simulator holds exchange 0

        probe = Node("probe_wait", context=ros_context)
        got: dict[str, list[Any]] = {"ul": [], "dl": [], "truth": []}
        probe.create_subscription(Image, "v2x/rsu/csi", got["ul"].append, qos.DATA)
        probe.create_subscription(Image, "v2x/cru/csi", got["dl"].append, qos.DATA)
        probe.create_subscription(Odometry, "v2x/truth", got["truth"].append, qos.DATA)
        executor.add_node(probe)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and len(got["truth"]) < 3:
            executor.spin_once(timeout_sec=0.02)
        stamps = [conversions.stamp_from_ros(m.header.stamp) for m in got["truth"]]
        assert stamps == [1_000_000_000, 1_100_000_000, 1_200_000_000]  # from exchange 0, none lost
        assert len(got["ul"]) == len(got["dl"]) == 3
        executor.remove_node(probe)
        probe.destroy_node()
    finally:
        executor.remove_node(sim)
        sim.destroy_node()
