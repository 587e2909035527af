"""``player_node``: replay a recorded bag with its timing and QoS (issue 6).

Messages are published serialized, exactly as recorded, on their recorded topic names, each
at ``(log_time - first log time - start_offset) / rate_factor`` after the start of playback.
Each topic's publisher uses the QoS its publishers offered when it was recorded
(reliable only if every recorded publisher was, transient local only if every one was,
depth the largest recorded depth or the contract's), as ``ros2 bag play`` adapts it.

With ``publish_clock`` the player publishes /clock at ``clock_rate_hz`` and just before each
message, holding the playback time on the recorded log-time axis: a node with
``use_sim_time`` then sees the recorded time. Recorded /clock messages are not replayed in that
case (two clocks would fight); without ``publish_clock`` they are replayed like any topic.

Driving the player in-process (tests, the lead's replay harness): :meth:`PlayerNode.publish_due`
publishes everything due at a given playback time and :meth:`PlayerNode.step` the next
message whatever the time; ``autostart:=false`` disables the timer.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Connection, ConnectionExtRosbag2, Qos, QosDurability, QosReliability
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, serve, start_node

from v2x_msgs_py import conversions, qos, topics

from ..errors import BagError, ParameterError
from .bagtool import open_reader
from .core.settings import PlayerSettings
from .messages import message_class


def playback_qos(topic: str, offered: Sequence[Qos]) -> QoSProfile:
    """Publisher QoS for replaying ``topic`` from the profiles its publishers offered."""
    base = qos.profile_for(topic)
    if not offered:
        return base
    reliable = all(q.reliability == QosReliability.RELIABLE for q in offered)
    latched = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    depth = max([int(q.depth) for q in offered] + [0]) or int(base.depth)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(depth, 1),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class PlayerNode(Node):
    """Replays a bag; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("player", **kwargs)
        self._reader: Any = None
        try:
            self._declare()
            self._configure()
        except BaseException:
            self._close_reader()
            self.destroy_node()
            raise

    def _declare(self) -> None:
        (self.settings,) = declare_settings(self, PlayerSettings, error=ParameterError)

    def _configure(self) -> None:
        cfg: PlayerSettings = self.settings
        bag_param = cfg.bag_path
        if not bag_param:
            raise ParameterError("parameter bag_path='' : give the bag directory to replay")
        self.rate_factor = cfg.rate_factor
        self.start_offset_ns = round(cfg.start_offset_s * 1e9)
        clock_rate = cfg.clock_rate_hz
        delay_s = cfg.delay_s
        tick_s = cfg.tick_period_s
        self.loop = cfg.loop
        self.publish_clock = cfg.publish_clock
        try:
            self._reader = open_reader(Path(bag_param))
        except BagError as exc:
            raise ParameterError(f"bag_path: {exc}") from None
        self.bag_path = Path(bag_param)
        selection = [str(t) for t in cfg.topics if str(t)]
        recorded = {c.topic for c in self._reader.connections}
        unknown = sorted(set(selection) - recorded)
        if unknown:
            raise ParameterError(f"topics: {unknown} not in the bag {bag_param} (it holds {sorted(recorded)})")
        chosen = set(selection) if selection else recorded
        if self.publish_clock:
            chosen.discard(topics.CLOCK)
        self._connections: list[Connection] = [c for c in self._reader.connections if c.topic in chosen]
        if not self._connections:
            raise ParameterError(f"topics: nothing to replay from {bag_param} with topics={selection}")
        self.bag_start_ns = int(self._reader.start_time)
        self.bag_end_ns = int(self._reader.end_time)
        self._replay_pubs: dict[str, Publisher] = {}
        for conn in self._connections:
            if conn.topic in self._replay_pubs:
                continue
            offered = [
                q
                for c in self._connections
                if c.topic == conn.topic
                for q in cast(ConnectionExtRosbag2, c.ext).offered_qos_profiles
            ]
            self._replay_pubs[conn.topic] = self.create_publisher(
                message_class(conn.msgtype), conn.topic, playback_qos(conn.topic, offered)
            )
        self._clock_pub = (
            self.create_publisher(message_class(topics.TOPIC_TYPES[topics.CLOCK]), "/clock", qos.CLOCK)
            if self.publish_clock
            else None
        )
        self.published = 0
        self.loops_done = 0
        self._finished = False
        self._rewind()
        self._t0_ns: int | None = None
        self._timer = None
        self._clock_timer = None
        if cfg.autostart:
            self._start_wall_ns = time.monotonic_ns() + round(delay_s * 1e9)
            self._timer = self.create_timer(tick_s, self._tick)
            if self._clock_pub is not None:
                self._clock_timer = self.create_timer(1.0 / clock_rate, self._tick_clock)
        self.get_logger().info(
            f"replaying {len(self._replay_pubs)} topics of {bag_param} at {self.rate_factor}x"
            f" from +{self.start_offset_ns / 1e9:.3f} s"
        )

    # ------------------------------------------------------------------ playback core
    def _rewind(self) -> None:
        start = self.bag_start_ns + self.start_offset_ns
        self._iter: Iterator[tuple[Connection, int, bytes]] = iter(
            self._reader.messages(connections=self._connections, start=start)
        )
        self._next: tuple[Connection, int, bytes] | None = next(self._iter, None)
        self._play_origin_ns = start  # bag time at playback time 0
        self._bag_time_ns = start

    def due_time_ns(self, log_time_ns: int) -> int:
        """Playback time [ns since the start] at which a message of ``log_time_ns`` is due."""
        return round((log_time_ns - self._play_origin_ns) / self.rate_factor)

    @property
    def finished(self) -> bool:
        """True once every selected message has been published (never with ``loop``)."""
        return self._finished

    @property
    def bag_time_ns(self) -> int:
        """The playback position on the recorded log-time axis [ns] (what /clock shows)."""
        return self._bag_time_ns

    def _publish(self, item: tuple[Connection, int, bytes]) -> None:
        conn, log_ns, data = item
        self._bag_time_ns = max(self._bag_time_ns, log_ns)
        self.publish_clock_now()
        self._replay_pubs[conn.topic].publish(bytes(data))
        self.published += 1

    def _advance(self) -> None:
        self._next = next(self._iter, None)
        if self._next is None:
            if self.loop:
                self.loops_done += 1
                self._rewind()
                self._t0_ns = None
            else:
                self._finished = True

    def step(self) -> bool:
        """Publish the next message now, whatever its due time; False when there is none."""
        if self._next is None:
            return False
        self._publish(self._next)
        self._advance()
        return True

    def publish_due(self, playback_ns: int) -> int:
        """Publish every message due at or before playback time ``playback_ns`` [ns since the
        start of this pass]; returns how many were published. Stops at the end of a pass
        (with ``loop`` the next pass starts at playback time 0 of the next call)."""
        n = 0
        loops = self.loops_done
        while self._next is not None and self.due_time_ns(self._next[1]) <= playback_ns:
            self._publish(self._next)
            self._advance()
            n += 1
            if self.loops_done != loops:
                break
        if self._next is not None:
            self._bag_time_ns = max(self._bag_time_ns, self._play_origin_ns + round(playback_ns * self.rate_factor))
        return n

    def publish_clock_now(self) -> None:
        if self._clock_pub is not None:
            from rosgraph_msgs.msg import Clock

            self._clock_pub.publish(Clock(clock=conversions.stamp_to_ros(max(self._bag_time_ns, 0))))

    # ------------------------------------------------------------------ timers
    def _tick(self) -> None:
        now = time.monotonic_ns()
        if now < self._start_wall_ns or self._finished:
            return
        if self._t0_ns is None:
            self._t0_ns = now
        self.publish_due(now - self._t0_ns)

    def _tick_clock(self) -> None:
        if self._t0_ns is not None and not self._finished:
            self.publish_clock_now()

    def _close_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def destroy_node(self) -> None:
        self._close_reader()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> None:
    """Replay until the end of the bag (or SIGINT with ``loop``), then exit (after 0.5 s, so that
    reliable subscribers take the last messages before the publishers go away)."""
    init_or_exit("player_node", list(args) if args is not None else None)
    node = start_node("player_node", PlayerNode)

    def report() -> None:
        print(f"player_node: published {node.published} messages from {node.bag_path}", flush=True)

    serve(node, lambda: node.finished, linger_s=0.5, on_exit=report)


if __name__ == "__main__":
    main()
