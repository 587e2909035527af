"""player_node replays a bag: same bytes, same order, recorded timing and QoS, /clock."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import bags as bag_helpers

T0_NS = 5_000_000_000
PERIOD_NS = 100_000_000
N = 8
#: Topics of this module live under NS (the helpers' tests share DDS domains at random).
NS = bag_helpers.unique_namespace("playtest")
REPLAYED = (NS + "/v2x/rsu/csi", NS + "/v2x/truth", NS + "/v2x/track")
SCENE_T = NS + "/v2x/scene"
TRUTH_T = NS + "/v2x/truth"


def _write_bag(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    """A bag of N exchanges (log time = T0 + k * 100 ms + topic index * 1 ms) and the scene."""
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording import qos_to_rosbags
    from v2x_bringup.recording.bagtool import BagWriter

    from v2x_msgs_py import qos, topics

    w = BagWriter(bag)
    w.open()
    conns = {
        t: w.add_topic(t if t == topics.CLOCK else NS + t, mt, [qos_to_rosbags(qos.profile_for(t))])
        for t, mt in topics.TOPIC_TYPES.items()
    }
    written: dict[str, list[tuple[int, bytes]]] = {c.topic: [] for c in conns.values()}
    scene = serialize_message(bag_helpers.scene_message())
    w.write(conns[topics.SCENE], T0_NS, scene)
    written[SCENE_T].append((T0_NS, scene))
    rng = np.random.default_rng(5)
    for k in range(N):
        for i, (topic, msg) in enumerate(bag_helpers.contract_messages(k, rng).items()):
            t_ns = T0_NS + k * PERIOD_NS + i * 1_000_000
            raw = serialize_message(msg)
            w.write(conns[topic], t_ns, raw)
            written[conns[topic].topic].append((t_ns, raw))
    w.close()
    return written


@pytest.fixture
def bag(tmp_path: Path) -> tuple[Path, dict[str, list[tuple[int, bytes]]]]:
    path = tmp_path / "replay"
    return path, _write_bag(path)


class _Listener:
    def __init__(self, ros_context: Any, topic_names: tuple[str, ...], clock: bool = True) -> None:
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from v2x_bringup.recording import message_class

        from v2x_msgs_py import conversions, qos, topics

        self.node = Node("replay_listener", context=ros_context)
        self.got: dict[str, list[tuple[float, bytes]]] = {t: [] for t in topic_names}
        self.clock: list[int] = []
        self.subs = []
        for t in topic_names:
            self.subs.append(
                self.node.create_subscription(
                    message_class(topics.TOPIC_TYPES[t.removeprefix(NS)]),
                    t,
                    lambda data, t=t: self.got[t].append((time.monotonic(), bytes(data))),
                    qos.profile_for(t),
                    raw=True,
                )
            )
        if clock:
            self.node.create_subscription(
                Clock, "/clock", lambda m: self.clock.append(conversions.stamp_from_ros(m.clock)), qos.CLOCK
            )


def test_player_step_replays_the_same_bytes_in_order(ros_context: Any, bag: Any) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from v2x_bringup.recording.player import PlayerNode

    path, written = bag
    listener = _Listener(ros_context, (*REPLAYED, SCENE_T))
    player = PlayerNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("bag_path", value=str(path)),
            Parameter("topics", value=[*REPLAYED, SCENE_T]),
            Parameter("autostart", value=False),
        ],
    )
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(player)
    ex.add_node(listener.node)
    try:
        assert bag_helpers.spin_until(
            ex, lambda: all(p.get_subscription_count() >= 1 for p in player._replay_pubs.values())
        )
        assert bag_helpers.spin_until(ex, lambda: player._clock_pub.get_subscription_count() >= 1)

        def n_got() -> int:
            return sum(len(v) for v in listener.got.values())

        def caught_up() -> bool:  # /clock keeps 10: take each before the next goes out
            return n_got() == player.published and len(listener.clock) == player.published

        # publish_due(0): only what is due at playback time 0 (the scene and the first CSI).
        assert player.publish_due(0) == 2
        assert player.bag_time_ns == T0_NS
        assert bag_helpers.spin_until(ex, caught_up)
        # Exchange 0 is 9 ms long; by 50 ms the rest of exchange 0 is due, nothing of exchange 1.
        assert player.publish_due(50_000_000) == 2
        assert bag_helpers.spin_until(ex, caught_up)
        while player.step():
            assert bag_helpers.spin_until(ex, caught_up)
        assert player.finished and player.published == 1 + N * len(REPLAYED)
        total = 1 + N * len(REPLAYED)
        ok = bag_helpers.spin_until(ex, lambda: sum(len(v) for v in listener.got.values()) == total)
        assert ok, {t: len(v) for t, v in listener.got.items()}
        assert bag_helpers.spin_until(ex, lambda: len(listener.clock) >= total)
    finally:
        ex.remove_node(player)
        ex.remove_node(listener.node)
        player.destroy_node()
        listener.node.destroy_node()
        ex.shutdown()
    for t in (*REPLAYED, SCENE_T):
        assert [b for _, b in listener.got[t]] == [b for _, b in written[t]], t
    # /clock before each message is that message's log time (simulated time = recorded time).
    want_clock = sorted(ts for t in (*REPLAYED, SCENE_T) for ts, _ in written[t])
    assert listener.clock[: len(want_clock)] == want_clock


def test_player_timer_keeps_the_recorded_timing_scaled(ros_context: Any, bag: Any) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from v2x_bringup.recording.player import PlayerNode

    path, written = bag
    rate = 4.0
    listener = _Listener(ros_context, (TRUTH_T,), clock=False)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(listener.node)
    player = PlayerNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("bag_path", value=str(path)),
            Parameter("topics", value=[TRUTH_T]),
            Parameter("rate_factor", value=rate),
            Parameter("start_offset_s", value=0.2),
            Parameter("delay_s", value=0.3),
            Parameter("publish_clock", value=False),
        ],
    )
    ex.add_node(player)
    try:
        assert bag_helpers.spin_until(ex, lambda: player.finished, 10.0, step_s=0.001)
        assert bag_helpers.spin_until(ex, lambda: len(listener.got[TRUTH_T]) == N - 2)
    finally:
        ex.remove_node(player)
        ex.remove_node(listener.node)
        player.destroy_node()
        listener.node.destroy_node()
        ex.shutdown()
    got = listener.got[TRUTH_T]
    # start_offset 0.2 s skips exchanges 0 and 1 of the truth (log times T0 + 2 ms, +102 ms).
    assert [b for _, b in got] == [b for _, b in written[TRUTH_T][2:]]
    # Receipt times against recorded times: a straight line of slope 1 / rate (100 ms of bag
    # time at 4x = 25 ms). Scheduling jitter on a loaded 2-core machine delays single messages
    # by tens of ms, so the slope is the Theil-Sen estimate (median of the pairwise slopes: one
    # late message does not move it) and single deviations are only bounded loosely.
    from scipy.stats import theilslopes

    t_rx = np.array([t for t, _ in got])
    t_bag = np.arange(t_rx.shape[0]) * PERIOD_NS / 1e9
    slope, offset, _, _ = theilslopes(t_rx, t_bag)
    assert abs(slope * rate - 1.0) < 0.15, f"replay ran at {1.0 / slope:.2f}x, asked {rate}x"
    assert np.max(np.abs(t_rx - (slope * t_bag + offset))) < 0.1


def test_player_qos_follows_the_recording() -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from v2x_bringup.recording import qos_to_rosbags
    from v2x_bringup.recording.player import playback_qos

    from v2x_msgs_py import qos

    latched = playback_qos("/v2x/scene", [qos_to_rosbags(qos.LATCHED)])
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 1
    mixed = playback_qos("/x", [qos_to_rosbags(qos.DATA), qos_to_rosbags(qos.LATCHED)])
    assert mixed.durability == DurabilityPolicy.VOLATILE and mixed.reliability == ReliabilityPolicy.RELIABLE
    assert mixed.depth == 200


def test_player_refuses_bad_parameters(ros_context: Any, bag: Any, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter
    from v2x_bringup.errors import ParameterError
    from v2x_bringup.recording.player import PlayerNode

    path, _ = bag
    for overrides, match in [
        ([], "bag_path=''"),
        ([Parameter("bag_path", value=str(tmp_path / "nope"))], "does not exist"),
        ([Parameter("bag_path", value=str(path)), Parameter("topics", value=["/v2x/nothing"])], "not in the bag"),
        ([Parameter("bag_path", value=str(path)), Parameter("topics", value=["/clock"])], "nothing to replay"),
    ]:
        with pytest.raises(ParameterError, match=match):
            PlayerNode(context=ros_context, parameter_overrides=overrides)


def test_record_play_record_is_bit_exact(ros_context: Any, tmp_path: Path) -> None:
    """recorder -> player -> a second recorder: the second bag holds the same bytes, and the
    player used the QoS the first recorder discovered (the scene stays latched)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Reader
    from v2x_bringup.recording import RecorderNode, message_class
    from v2x_bringup.recording.player import PlayerNode

    from v2x_msgs_py import qos, topics

    chosen = [topics.SCENE, topics.RSU_CSI, topics.TRUTH, topics.FIX]
    src = Node("rpr_source", namespace=NS, context=ros_context)
    pubs = {t: src.create_publisher(message_class(topics.TOPIC_TYPES[t]), t[1:], qos.profile_for(t)) for t in chosen}
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(src)

    def recorder(name: str) -> RecorderNode:
        node = RecorderNode(
            context=ros_context,
            namespace=NS,
            parameter_overrides=[
                Parameter("bag_path", value=str(tmp_path / name)),
                Parameter("topics", value=[t[1:] for t in chosen]),
                Parameter("diagnostics_period_s", value=3600.0),
            ],
        )
        ex.add_node(node)
        return node

    rec1 = recorder("first")
    assert bag_helpers.spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()))
    rng = np.random.default_rng(2)
    pubs[topics.SCENE].publish(serialize_message(bag_helpers.scene_message()))
    for k in range(5):
        msgs = bag_helpers.contract_messages(k, rng)
        for t in chosen[1:]:
            pubs[t].publish(serialize_message(msgs[t]))
    assert bag_helpers.spin_until(ex, lambda: sum(rec1.counts.values()) == 16)
    rec1.close()
    ex.remove_node(src)
    src.destroy_node()
    rec2 = recorder("second")
    player = PlayerNode(
        context=ros_context,
        parameter_overrides=[Parameter("bag_path", value=str(tmp_path / "first")), Parameter("autostart", value=False)],
    )
    ex.add_node(player)
    try:
        assert bag_helpers.spin_until(
            ex, lambda: all(p.get_subscription_count() >= 1 for p in player._replay_pubs.values())
        )
        while player.step():
            ex.spin_once(timeout_sec=0.0)
        assert bag_helpers.spin_until(ex, lambda: sum(rec2.counts.values()) == 16)
        rec2.close()
    finally:
        for node in (player, rec1, rec2):
            ex.remove_node(node)
            node.destroy_node()
        ex.shutdown()

    def read(name: str) -> tuple[dict[str, list[bytes]], dict[str, str]]:
        out: dict[str, list[bytes]] = {}
        with Reader(tmp_path / name) as reader:
            durability = {
                c.topic: "/".join(q.durability.name for q in c.ext.offered_qos_profiles) for c in reader.connections
            }
            for conn, _t, data in reader.messages():
                out.setdefault(conn.topic, []).append(bytes(data))
        return out, durability

    first, dur1 = read("first")
    second, dur2 = read("second")
    assert first == second
    assert sorted(first) == sorted(NS + t for t in chosen)
    assert dur1[NS + topics.SCENE] == dur2[NS + topics.SCENE] == "TRANSIENT_LOCAL"
    assert dur2[NS + topics.RSU_CSI] == "VOLATILE"


def test_player_loop_starts_again(ros_context: Any, bag: Any) -> None:
    from rclpy.parameter import Parameter
    from v2x_bringup.recording.player import PlayerNode

    path, written = bag
    player = PlayerNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("bag_path", value=str(path)),
            Parameter("topics", value=[TRUTH_T]),
            Parameter("loop", value=True),
            Parameter("autostart", value=False),
        ],
    )
    try:
        for _ in range(3 * N):
            assert player.step()
        assert player.loops_done == 3 and not player.finished and player.published == 3 * N
        # Each pass restarts at playback time 0 = the bag's first log time (the scene, T0);
        # the first truth is due 2 ms later.
        first_ns = written[TRUTH_T][0][0]
        assert first_ns - T0_NS == 2_000_000
        assert player.publish_due(first_ns - T0_NS - 1) == 0
        assert player.publish_due(first_ns - T0_NS) == 1 and player.bag_time_ns == first_ns
    finally:
        player.destroy_node()
