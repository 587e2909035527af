"""channel_sim_node: publishes both links' CSI and the truth for every RTT exchange.

Imperative shell around core.simulate.RunSimulator (SPEC section 8):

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

import math
import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.types import DiagnosticLevel, DiagnosticReport
from visualization_msgs.msg import MarkerArray

from v2x_msgs_py import conversions, qos

from .core.raytrace import MAX_ORDER_LIMIT
from .core.scene import Scene, default_scene, load_scene, scene_markers
from .core.simulate import (
    DEFAULT_CLOCK_BIAS_STD_S,
    DEFAULT_CLOCK_BIAS_WALK_STD_S,
    DEFAULT_CLOCK_DRIFT_PPM,
    DEFAULT_REPLY_TIME_S,
    RunSimulator,
    trace_trajectory,
)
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

_INT64_MAX = 2**63 - 1


def _float_range(lo: float, hi: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


def _int_range(lo: int, hi: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=lo, to_value=hi, step=1)]


# name: (default, type, description, (lo, hi) or None, lo exclusive?)
_PARAMS: dict[str, tuple[Any, int, str, tuple[float, float] | None, bool]] = {
    "scene_file": (
        "",
        ParameterType.PARAMETER_STRING,
        "scene YAML file; empty = the built-in intersection",
        None,
        False,
    ),
    "seed": (0, ParameterType.PARAMETER_INTEGER, "run seed (noise and clock bias) [-]", (0, 2**31 - 1), False),
    "rate_hz": (
        10.0,
        ParameterType.PARAMETER_DOUBLE,
        "exchange publication rate [Hz] (wall clock)",
        (0.0, 1000.0),
        True,
    ),
    "use_sim_clock": (False, ParameterType.PARAMETER_BOOL, "publish /clock and run on simulated time [-]", None, False),
    "rate_factor": (
        1.0,
        ParameterType.PARAMETER_DOUBLE,
        "simulated time runs this many times faster than real time [-]",
        (0.0, 10000.0),
        True,
    ),
    "loop": (
        False,
        ParameterType.PARAMETER_BOOL,
        "start a new lap (seed + lap) at the end of the trajectory",
        None,
        False,
    ),
    "max_order": (2, ParameterType.PARAMETER_INTEGER, "maximum reflection order [-]", (0, MAX_ORDER_LIMIT), False),
    "start_delay_s": (
        1.0,
        ParameterType.PARAMETER_DOUBLE,
        "wall time to wait before the first exchange [s]",
        (0.0, 3600.0),
        False,
    ),
    "wait_for_subscribers": (
        0,
        ParameterType.PARAMETER_INTEGER,
        "before the first exchange, also wait until each CSI publisher has this many matched "
        "subscriptions and the truth publisher at least one (0 = do not wait; a harness that "
        "knows its graph sets it, so that nothing published before discovery completes is lost) [-]",
        (0, 1000),
        False,
    ),
    "max_exchanges": (
        0,
        ParameterType.PARAMETER_INTEGER,
        "stop after this many exchanges; 0 = no limit [-]",
        (0, 2**31 - 1),
        False,
    ),
    "start_stamp_ns": (
        0,
        ParameterType.PARAMETER_INTEGER,
        "stamp of exchange 0 [ns]; 0 = 1_000_000_000 (t = 1 s)",
        (0, _INT64_MAX // 2),
        False,
    ),
    "clock_bias_std_s": (
        DEFAULT_CLOCK_BIAS_STD_S,
        ParameterType.PARAMETER_DOUBLE,
        "std of the initial CRU clock bias [s]",
        (0.0, 1e-3),
        False,
    ),
    "clock_bias_walk_std_s": (
        DEFAULT_CLOCK_BIAS_WALK_STD_S,
        ParameterType.PARAMETER_DOUBLE,
        "std of the clock-bias step per exchange [s]",
        (0.0, 1e-3),
        False,
    ),
    "reply_time_s": (
        DEFAULT_REPLY_TIME_S,
        ParameterType.PARAMETER_DOUBLE,
        "CRU reply time between DL reception and UL [s]",
        (0.0, 1.0),
        False,
    ),
    "clock_drift_ppm": (
        DEFAULT_CLOCK_DRIFT_PPM,
        ParameterType.PARAMETER_DOUBLE,
        "CRU clock drift over the reply time [ppm]",
        (-1e3, 1e3),
        False,
    ),
}


class ChannelSimNode(Node):
    """ROS 2 node ``channel_sim`` (module doc). Raises ParameterError (naming the parameter)
    from __init__ when a parameter is invalid."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("channel_sim", **kwargs)
        try:
            self._p = self._declare_all()
            self._scene = self._load_scene(str(self._p["scene_file"]))
            start = int(self._p["start_stamp_ns"]) or AUTO_START_STAMP_NS
            self._start_stamp_ns = start
            self._traced = trace_trajectory(self._scene, max_order=int(self._p["max_order"]))
            self._sim = self._make_sim(0)
        except ChannelSimError as exc:
            self.get_logger().error(f"refusing to start: {exc}")
            self.destroy_node()
            raise
        ev = qos.NO_PUBLISHER_EVENTS
        self._pub_ul = self.create_publisher(Image, TOPIC_RSU_CSI, qos.DATA, event_callbacks=ev)
        self._pub_dl = self.create_publisher(Image, TOPIC_CRU_CSI, qos.DATA, event_callbacks=ev)
        self._pub_truth = self.create_publisher(Odometry, TOPIC_TRUTH, qos.DATA, event_callbacks=ev)
        self._pub_scene = self.create_publisher(MarkerArray, TOPIC_SCENE, qos.LATCHED, event_callbacks=ev)
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._use_sim_clock = bool(self._p["use_sim_clock"])
        self._pub_clock = (
            self.create_publisher(ClockMsg, TOPIC_CLOCK, qos.CLOCK, event_callbacks=ev) if self._use_sim_clock else None
        )
        self._pub_scene.publish(conversions.scene_to_ros(scene_markers(self._scene), self._start_stamp_ns))
        if self._pub_clock is not None:
            self._pub_clock.publish(ClockMsg(clock=conversions.stamp_to_ros(self._start_stamp_ns)))
        rate = float(self._p["rate_hz"]) * (float(self._p["rate_factor"]) if self._use_sim_clock else 1.0)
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
    def _declare_all(self) -> dict[str, Any]:
        values: dict[str, Any] = {}
        for name, (default, ptype, text, rng, lo_open) in _PARAMS.items():
            desc = ParameterDescriptor(name=name, type=ptype, description=text)
            if rng is not None and ptype == ParameterType.PARAMETER_DOUBLE:
                desc.floating_point_range = _float_range(float(rng[0]), float(rng[1]))
            elif rng is not None and ptype == ParameterType.PARAMETER_INTEGER:
                desc.integer_range = _int_range(int(rng[0]), int(rng[1]))
            try:
                value = self.declare_parameter(name, default, desc).value
            except (ParameterException, TypeError, ValueError) as exc:
                raise ParameterError(f"parameter {name}: {exc}") from None
            expected = type(default)
            if type(value) is not expected:
                raise ParameterError(f"parameter {name}={value!r} must be of type {expected.__name__}")
            if rng is not None:
                ok = (value > rng[0] if lo_open else value >= rng[0]) and value <= rng[1]
                if isinstance(value, float) and not math.isfinite(value):
                    ok = False
                if not ok:
                    bracket = "(" if lo_open else "["
                    raise ParameterError(f"parameter {name}={value!r} outside {bracket}{rng[0]:g}, {rng[1]:g}]")
            values[name] = value
        return values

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
            seed=int(self._p["seed"]) + lap,
            traced=self._traced,
            start_stamp_ns=self._start_stamp_ns + lap * lap_span_ns if n else self._start_stamp_ns,
            clock_bias_std_s=float(self._p["clock_bias_std_s"]),
            clock_bias_walk_std_s=float(self._p["clock_bias_walk_std_s"]),
            reply_time_s=float(self._p["reply_time_s"]),
            clock_drift_ppm=float(self._p["clock_drift_ppm"]),
        )

    # ------------------------------------------------------------------ publication
    def _matched(self) -> bool:
        """True once the publishers have matched the subscriptions the harness announced."""
        n = int(self._p["wait_for_subscribers"])
        if n <= 0 or self.published > 0:
            return True
        return (
            self._pub_ul.get_subscription_count() >= n
            and self._pub_dl.get_subscription_count() >= n
            and self._pub_truth.get_subscription_count() >= 1
        )

    def _tick(self) -> None:
        if self.finished or time.monotonic() - self._t_start < float(self._p["start_delay_s"]):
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
        limit = int(self._p["max_exchanges"])
        if (limit > 0 and self.published >= limit) or (not self._p["loop"] and self.published >= n):
            self.finished = True
            self._timer.cancel()
            self.get_logger().info(f"finished after {self.published} exchanges")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``channel_sim_node``: spin until finished (or interrupted)."""
    rclpy.init(args=args)
    node: ChannelSimNode | None = None
    code = 0
    try:
        node = ChannelSimNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.finished:
            executor.spin_once(timeout_sec=0.1)
        # linger briefly so that reliable subscribers receive the last exchange
        deadline = time.monotonic() + 0.5
        while rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    except ParameterError:
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code
