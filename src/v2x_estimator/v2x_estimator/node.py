"""estimator_node: one link's channel-parameter estimator on ROS 2.

docs/conventions.md, "Channel-parameter estimation" and "ROS 2 contract".

One executable, one instance per link by remapping::

    estimator_node --ros-args -r csi:=/v2x/rsu/csi -r paths:=/v2x/rsu/paths -p link:=ul
    estimator_node --ros-args -r csi:=/v2x/cru/csi -r paths:=/v2x/cru/paths -p link:=dl

Subscribes ``csi`` (sensor_msgs/Image, 64FC2), publishes ``paths`` (sensor_msgs/PointCloud2,
one point per path) with the observation's stamp, and ``/diagnostics`` (latency, model order,
iterations, final cost). The DL instance with ``joint_dl`` (ml mode) also subscribes
``ul_paths`` (remap to /v2x/rsu/paths) and estimates each DL observation with the UL paths of
the same stamp as side information (docs/estimator.md, "Joint DL"): an observation waits for
them at most ``ul_paths_timeout_s`` on the steady wall clock (and while fewer than
``ul_paths_buffer`` observations wait), then it is estimated alone; observations are always
processed in stamp order, and /diagnostics says which (``joint``, ``joint_reason``,
``ul_paths``: ``paired`` | ``timeout: ...`` | ``buffer full ...`` | ``a later exchange was paired
first``). A malformed, non-finite, physically absurd (CSI magnitude beyond the
link budget) or other-link observation gets an ERROR diagnostic naming the field and value and
no output; a stamp the time policy rejects (far ahead of the node clock, backwards, duplicate)
a WARN; every rejection is also logged and carries ``rejected`` on /diagnostics. A /clock jump
backwards starts a new sequence (cold start) with an INFO. The node keeps serving
(docs/reliability.md). Parameters: the settings of ``core.settings.NODE_SCHEMAS``
(docs/parameters.md); a bad one stops the node with one line and exit code 2.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image, PointCloud2
from v2x_msgs_py.conversions import (
    diagnostics_to_ros,
    observation_from_ros,
    paths_from_ros,
    paths_to_ros,
    stamp_from_ros,
)
from v2x_msgs_py.core.timepolicy import StampCheck, StampGate, Verdict, expired_stamps
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, raised_by_interrupt, serve, start_node
from v2x_msgs_py.timing import clock_now_ns, on_clock_jump_back
from v2x_msgs_py.types import (
    LINK_FRAMES,
    REJECTED_KEY,
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    Link,
    PathSet,
    PhysicalLimits,
)

from v2x_msgs_py import qos, topics

from .core.estimator import ChannelEstimator, EstimationResult
from .core.settings import NODE_SCHEMAS
from .core.warm import SequentialEstimator
from .errors import EstimatorError

NODE_NAME = "estimator"
#: The DL instance's side-information topic (relative; the graph remaps it to /v2x/rsu/paths).
UL_PATHS_TOPIC = "ul_paths"


@dataclass
class _Waiting:
    """A DL observation waiting for its UL paths: the observation, its arrival on the steady
    clock [ns] and the perf_counter at arrival [s]."""

    obs: ChannelObservation
    arrived_ns: int

class EstimatorNode(Node):
    """Estimate one link's paths from each observation (module doc)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._configure()
        except V2xError:
            self.destroy_node()
            raise

    def _configure(self) -> None:
        node_settings, self.params, self.cfg, policy = declare_settings(self, *NODE_SCHEMAS, error=EstimatorError)
        self.link = Link(node_settings.link)
        try:
            self.estimator = ChannelEstimator(self.cfg, self.params)
        except V2xError as exc:
            raise EstimatorError(f"parameter error: {exc}") from exc
        self.warm_start = node_settings.warm_start
        self.warm_extrapolate = node_settings.warm_extrapolate
        self.limits = PhysicalLimits.for_config(self.cfg)
        self.gate = StampGate(policy)
        self.n_rejected = 0
        # Joint DL (module docstring): observations waiting for their UL paths and UL paths
        # waiting for their observation, both by stamp.
        self._waiting: OrderedDict[int, _Waiting] = OrderedDict()
        self._ul_paths: OrderedDict[int, PathSet] = OrderedDict()
        self._new_sequence()
        self._jump_handle = on_clock_jump_back(self, self._on_clock_jump)

        ev = qos.NO_PUBLISHER_EVENTS
        self._pub_paths = self.create_publisher(PointCloud2, topics.PATHS, qos.DATA, event_callbacks=ev)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._sub = self.create_subscription(Image, topics.CSI, self._on_csi, qos.DATA)
        self._diag_name = f"{self.get_name()}: {self.link.value} channel estimation"
        self.joint = self.link is Link.DL and self.params.joint_dl and self.params.mode == "ml"
        self.ul_paths_timeout_s = node_settings.ul_paths_timeout_s
        self.ul_paths_buffer = node_settings.ul_paths_buffer
        if self.joint:
            self._sub_ul = self.create_subscription(PointCloud2, UL_PATHS_TOPIC, self._on_ul_paths, qos.DATA)
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(min(0.05, self.ul_paths_timeout_s / 4.0), self._on_wait_check, clock=steady)

    def _new_sequence(self) -> None:
        """Forget the previous exchanges (warm start, time reference, waiting observations and
        UL paths)."""
        self.sequence = SequentialEstimator(
            self.estimator, warm_start=self.warm_start, warm_extrapolate=self.warm_extrapolate
        )
        self.gate.reset()
        self._waiting.clear()
        self._ul_paths.clear()

    def _on_clock_jump(self, what: str) -> None:
        self._new_sequence()
        self.get_logger().info(f"{what}: sequence state reset (the next observation starts cold)")

    # ------------------------------------------------------------------ work
    def check_link(self, obs: ChannelObservation) -> None:
        """Raise EstimatorError naming both links when ``obs`` is not of this node's link."""
        if obs.link is not self.link:
            raise EstimatorError(
                f"observation link={obs.link.value!r} (frame {LINK_FRAMES[obs.link]!r}) but this node "
                f"estimates link={self.link.value!r} (frame {LINK_FRAMES[self.link]!r})"
            )

    def process(self, obs: ChannelObservation, ul_paths: PathSet | None = None) -> EstimationResult:
        """Estimate the paths of one observation of this node's link (the callback's core);
        ``ul_paths``: the same exchange's UL paths (DL only, docs/estimator.md, "Joint DL")."""
        self.check_link(obs)
        return self.sequence.process(obs, ul_paths if self.joint else None)

    def _diagnose(
        self, stamp_ns: int, level: DiagnosticLevel, message: str, values: tuple[tuple[str, str], ...]
    ) -> None:
        report = DiagnosticReport(self._diag_name, level, message, values, LINK_FRAMES[self.link])
        self._pub_diag.publish(diagnostics_to_ros(stamp_ns, [report]))

    def _reject(self, stamp_ns: int, level: DiagnosticLevel, kind: str, message: str) -> None:
        """Report a rejected observation: /diagnostics (with ``rejected``) and the log."""
        self.n_rejected += 1
        self._diagnose(stamp_ns, level, message, (("stamp_ns", str(stamp_ns)), (REJECTED_KEY, kind)))
        # one call site per severity: rclpy refuses a second severity from the same call site
        if level is DiagnosticLevel.WARN:
            self.get_logger().warning(message)
        else:
            self.get_logger().error(message)

    def _admit(self, obs: ChannelObservation) -> StampCheck:
        """The time policy (docs/reliability.md): judge the stamp, reset on a resync."""
        check = self.gate.check(obs.stamp_ns, clock_now_ns(self))
        if check.verdict is Verdict.RESYNC:
            self._new_sequence()
            self.get_logger().info(f"observation {check.reason}")
        return check

    def _on_csi(self, msg: Image) -> None:
        try:
            stamp_ns = stamp_from_ros(msg.header.stamp)
        except Exception:  # a stamp that cannot be read at all
            stamp_ns = 0
        try:
            obs = observation_from_ros(msg, n_z=self.cfg.n_z, limits=self.limits)
            self.check_link(obs)
            if obs.stamp_ns in self._waiting:
                self._reject(obs.stamp_ns, DiagnosticLevel.WARN, "duplicate",
                             f"observation rejected: stamp_ns={obs.stamp_ns} is already waiting for its UL paths")
                return
            check = self._admit(obs)
            if check.rejected:
                self._reject(obs.stamp_ns, DiagnosticLevel.WARN, check.verdict.value,
                             f"observation rejected: {check.reason}")
                return
        except V2xError as exc:
            self._reject(stamp_ns, DiagnosticLevel.ERROR, "malformed", f"observation rejected: {exc}")
            return
        if not self.joint:
            self._estimate(obs, None, "")
            return
        ul = self._ul_paths.pop(obs.stamp_ns, None)
        if ul is not None:
            self._flush_before(obs.stamp_ns)
            self._estimate(obs, ul, "paired")
            return
        self._waiting[obs.stamp_ns] = _Waiting(obs, time.monotonic_ns())
        if any(s > obs.stamp_ns for s in self._waiting):
            self._waiting = OrderedDict(sorted(self._waiting.items()))
        while len(self._waiting) > self.ul_paths_buffer:
            _, old = self._waiting.popitem(last=False)
            self._estimate(old.obs, None, f"buffer full ({self.ul_paths_buffer} observations waiting)")

    def _on_ul_paths(self, msg: PointCloud2) -> None:
        """The same exchange's UL paths (side information of the joint DL)."""
        try:
            paths = paths_from_ros(msg, limits=self.limits)
        except Exception as exc:  # a bad side-information message never stops the node
            stamp = 0
            try:
                stamp = max(0, stamp_from_ros(msg.header.stamp))
            except Exception:  # no readable stamp
                pass
            self._reject(stamp, DiagnosticLevel.ERROR, "malformed", f"UL paths on {UL_PATHS_TOPIC} rejected: {exc}")
            return
        if paths.link is not Link.UL:
            self._reject(paths.stamp_ns, DiagnosticLevel.ERROR, "invalid",
                         f"{paths.link.value.upper()} path set received on {UL_PATHS_TOPIC} (UL paths expected); "
                         "ignored")
            return
        stamp = paths.stamp_ns
        if stamp in self._waiting:
            self._flush_before(stamp)
            waiting = self._waiting.pop(stamp)
            self._estimate(waiting.obs, paths, "paired")
            return
        ref = self.gate.reference_ns
        if ref is not None and stamp <= ref:
            return  # its observation was estimated alone already (or never came): nothing to pair
        self._ul_paths[stamp] = paths
        while len(self._ul_paths) > self.ul_paths_buffer:
            self._ul_paths.popitem(last=False)

    def _flush_before(self, stamp_ns: int) -> None:
        """Estimate (alone) every waiting observation older than ``stamp_ns``: in stamp order."""
        for old in [s for s in self._waiting if s < stamp_ns]:
            self._estimate(self._waiting.pop(old).obs, None, "a later exchange was paired first")

    def _on_wait_check(self) -> None:
        arrived = {s: w.arrived_ns for s, w in self._waiting.items()}
        for s in expired_stamps(arrived, time.monotonic_ns(), self.ul_paths_timeout_s):
            why = f"timeout: no UL paths after {self.ul_paths_timeout_s:g} s"
            self._estimate(self._waiting.pop(s).obs, None, why)

    def _estimate(self, obs: ChannelObservation, ul_paths: PathSet | None, pairing: str) -> None:
        """Estimate one admitted observation, publish its paths and its diagnostics."""
        t0 = time.perf_counter()
        try:
            result = self.process(obs, ul_paths)
        except V2xError as exc:
            self._reject(obs.stamp_ns, DiagnosticLevel.ERROR, "malformed", f"observation rejected: {exc}")
            return
        except Exception as exc:  # never crash on one observation
            if raised_by_interrupt(exc):  # a SIGINT inside a compiled kernel: stop, as asked
                raise KeyboardInterrupt from exc
            self._reject(obs.stamp_ns, DiagnosticLevel.ERROR, "failed",
                         f"estimation failed: {type(exc).__name__}: {exc}")
            return
        self.gate.accept(obs.stamp_ns)
        latency_s = time.perf_counter() - t0
        self._pub_paths.publish(paths_to_ros(result.paths))
        level = DiagnosticLevel.OK if result.converged else DiagnosticLevel.WARN
        message = f"{result.model_order} paths" + ("" if result.converged else " (polish did not converge)")
        values: tuple[tuple[str, str], ...] = (
            ("stamp_ns", str(obs.stamp_ns)),
            ("latency_ms", f"{1e3 * latency_s:.3f}"),
            ("model_order", str(result.model_order)),
            ("n_iterations", str(result.n_iterations)),
            ("cost_sigma2", f"{result.cost:.3f}"),
            ("converged", str(result.converged).lower()),
            ("warm_started", str(result.warm_started).lower()),
            ("start", result.start),
            ("start_reason", result.start_reason),
            ("noise_variance_w", f"{result.noise_variance_w:.6g}"),
            ("mode", self.params.mode),
        )
        if self.joint:
            values += (("joint", str(result.joint).lower()), ("joint_reason", result.joint_reason),
                       ("ul_paths", pairing))
        self._diagnose(obs.stamp_ns, level, message, values)


def main(args: list[str] | None = None) -> None:
    init_or_exit("estimator_node", args)
    serve(start_node("estimator_node", EstimatorNode))


__all__ = ["NODE_NAME", "UL_PATHS_TOPIC", "EstimatorNode", "main"]
