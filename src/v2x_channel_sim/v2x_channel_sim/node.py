"""channel_sim_node: publishes both links' CSI and the truth for every RTT exchange.

Imperative shell around core.simulate.RunSimulator (docs/conventions.md, "ROS 2 contract"):

- ``v2x/rsu/csi`` (sensor_msgs/Image, UL), ``v2x/cru/csi`` (Image, DL) and ``v2x/truth``
  (nav_msgs/Odometry), all with the same stamp per exchange: start_stamp_ns + k * 100 ms
  (from the trajectory, never from the wall clock);
- ``v2x/scene`` once (transient local), ``/diagnostics`` per exchange, and ``/clock`` (the
  exchange stamp, published before the data) when ``use_sim_clock`` is true.

A steady-clock timer only paces publication: at ``rate_hz`` on the wall clock, or at
``rate_hz * rate_factor`` on simulated time. At the end of the trajectory the node stops
(``finished`` becomes True) or, with ``loop``, starts a new lap: lap L is the run with seed
``seed + L``, its stamps continue after the previous lap's (lap 0 is bit-identical to
RunSimulator(scene, seed=seed)).
"""

from __future__ import annotations

import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, serve, start_node
from v2x_msgs_py.types import DiagnosticLevel, DiagnosticReport
from visualization_msgs.msg import MarkerArray

from v2x_msgs_py import conversions, qos

from .core.scene import Scene, default_scene, load_scene, scene_markers
from .core.settings import NODE_SCHEMAS, ChannelSimSettings
from .core.simulate import RunSimulator, trace_trajectory
from .errors import ChannelSimError, ParameterError, SceneError

TOPIC_RSU_CSI = "v2x/rsu/csi"
TOPIC_CRU_CSI = "v2x/cru/csi"
TOPIC_TRUTH = "v2x/truth"
TOPIC_SCENE = "v2x/scene"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_CLOCK = "/clock"

#: start_stamp_ns = 0 means this (t = 1 s), so that no stamp is ever zero.
AUTO_START_STAMP_NS = 1_000_000_000
DIAG_NAME = "channel_sim: exchange"


class ChannelSimNode(Node):
    """ROS 2 node ``channel_sim`` (module doc). Raises ParameterError (naming the parameter)
    from __init__ when a parameter is invalid."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("channel_sim", **kwargs)
        try:
            (settings,) = declare_settings(self, *NODE_SCHEMAS, error=ParameterError)
            self.settings: ChannelSimSettings = settings
            self._scene = self._load_scene(settings.scene_file)
            start = settings.start_stamp_ns or AUTO_START_STAMP_NS
            self._start_stamp_ns = start
            self._traced = trace_trajectory(self._scene, max_order=settings.max_order)
            self._sim = self._make_sim(0)
        except ChannelSimError:
            self.destroy_node()
            raise
        ev = qos.NO_PUBLISHER_EVENTS
        self._pub_ul = self.create_publisher(Image, TOPIC_RSU_CSI, qos.DATA, event_callbacks=ev)
        self._pub_dl = self.create_publisher(Image, TOPIC_CRU_CSI, qos.DATA, event_callbacks=ev)
        self._pub_truth = self.create_publisher(Odometry, TOPIC_TRUTH, qos.DATA, event_callbacks=ev)
        self._pub_scene = self.create_publisher(MarkerArray, TOPIC_SCENE, qos.LATCHED, event_callbacks=ev)
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._use_sim_clock = settings.use_sim_clock
        self._pub_clock = (
            self.create_publisher(ClockMsg, TOPIC_CLOCK, qos.CLOCK, event_callbacks=ev) if self._use_sim_clock else None
        )
        self._pub_scene.publish(conversions.scene_to_ros(scene_markers(self._scene), self._start_stamp_ns))
        if self._pub_clock is not None:
            self._pub_clock.publish(ClockMsg(clock=conversions.stamp_to_ros(self._start_stamp_ns)))
        rate = settings.rate_hz * (settings.rate_factor if self._use_sim_clock else 1.0)
        self.finished = False
        self.published = 0
        self._lap = 0
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._t_start = time.monotonic()
        self._timer = self.create_timer(1.0 / rate, self._tick, clock=self._steady)
        self.get_logger().info(
            f"scene {self._scene.name!r}: {self._sim.n_exchanges} exchanges, first stamp {self._start_stamp_ns} ns, "
            f"{rate:g} exchanges/s ({'simulated' if self._use_sim_clock else 'wall'} clock)"
        )

    # ------------------------------------------------------------------ parameters
    def _load_scene(self, path: str) -> Scene:
        if not path:
            return default_scene()
        try:
            return load_scene(path)
        except SceneError as exc:
            raise ParameterError(f"parameter scene_file={path!r}: {exc}") from None

    def _make_sim(self, lap: int) -> RunSimulator:
        n = len(self._traced)
        lap_span_ns = int(self._scene.build_trajectory().offsets_ns[-1]) + 100_000_000
        return RunSimulator(
            self._scene,
            seed=self.settings.seed + lap,
            traced=self._traced,
            start_stamp_ns=self._start_stamp_ns + lap * lap_span_ns if n else self._start_stamp_ns,
            clock_bias_std_s=self.settings.clock_bias_std_s,
            clock_bias_walk_std_s=self.settings.clock_bias_walk_std_s,
            reply_time_s=self.settings.reply_time_s,
            clock_drift_ppm=self.settings.clock_drift_ppm,
        )

    # ------------------------------------------------------------------ publication
    def _matched(self) -> bool:
        """True once the publishers have matched the subscriptions the harness announced."""
        n = self.settings.wait_for_subscribers
        if n <= 0 or self.published > 0:
            return True
        return (
            self._pub_ul.get_subscription_count() >= n
            and self._pub_dl.get_subscription_count() >= n
            and self._pub_truth.get_subscription_count() >= 1
        )

    def _tick(self) -> None:
        if self.finished or time.monotonic() - self._t_start < self.settings.start_delay_s:
            return
        if not self._matched():
            return
        n = self._sim.n_exchanges
        k = self.published - self._lap * n
        if k >= n:
            self._lap += 1
            self._sim = self._make_sim(self._lap)
            k = 0
        t0 = time.perf_counter()
        try:
            ex = self._sim.exchange(k)
            stamp = ex.truth.stamp_ns
            if self._pub_clock is not None:
                self._pub_clock.publish(ClockMsg(clock=conversions.stamp_to_ros(stamp)))
            self._pub_dl.publish(conversions.observation_to_ros(ex.dl))
            self._pub_ul.publish(conversions.observation_to_ros(ex.ul))
            self._pub_truth.publish(conversions.truth_to_ros(ex.truth))
            snr_dl, snr_ul = ex.snr_db  # computed with the observations (not a second mu)
            report = DiagnosticReport(
                name=DIAG_NAME,
                level=DiagnosticLevel.OK,
                message=f"exchange {k} of lap {self._lap} published",
                values=(
                    ("exchange_index", str(k)),
                    ("lap", str(self._lap)),
                    ("stamp_ns", str(stamp)),
                    ("n_paths", str(len(ex.dl_paths))),
                    ("snr_dl_db", f"{snr_dl:.2f}"),
                    ("snr_ul_db", f"{snr_ul:.2f}"),
                    ("clock_bias_ns", f"{ex.truth.clock_bias_s * 1e9:.3f}"),
                    ("compute_ms", f"{(time.perf_counter() - t0) * 1e3:.3f}"),
                ),
                hardware_id="channel_sim",
            )
        except V2xError as exc:  # never crash on a bad exchange: report it and go on
            stamp = self._sim.stamp_ns(k)
            report = DiagnosticReport(
                DIAG_NAME, DiagnosticLevel.ERROR, f"exchange {k} failed: {exc}", (), "channel_sim"
            )
        self._pub_diag.publish(conversions.diagnostics_to_ros(stamp, [report]))
        self.published += 1
        limit = self.settings.max_exchanges
        if (limit > 0 and self.published >= limit) or (not self.settings.loop and self.published >= n):
            self.finished = True
            self._timer.cancel()
            self.get_logger().info(f"finished after {self.published} exchanges")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``channel_sim_node``: spin until finished (or interrupted), then linger
    briefly so that reliable subscribers receive the last exchange."""
    init_or_exit("channel_sim_node", args)
    node = start_node("channel_sim_node", ChannelSimNode)
    serve(node, lambda: node.finished, linger_s=0.5)
    return 0
