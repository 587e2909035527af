"""estimator_node: one link's channel-parameter estimator on ROS 2.

docs/conventions.md, "Channel-parameter estimation" and "ROS 2 contract".

One executable, one instance per link by remapping::

    estimator_node --ros-args -r csi:=/v2x/rsu/csi -r paths:=/v2x/rsu/paths -p link:=ul
    estimator_node --ros-args -r csi:=/v2x/cru/csi -r paths:=/v2x/cru/paths -p link:=dl

Subscribes ``csi`` (sensor_msgs/Image, 64FC2), publishes ``paths`` (sensor_msgs/PointCloud2,
one point per path) with the observation's stamp, and ``/diagnostics`` (latency, model order,
iterations, final cost). A malformed, non-finite, physically absurd (CSI magnitude beyond the
link budget) or other-link observation gets an ERROR diagnostic naming the field and value and
no output; a stamp the time policy rejects (far ahead of the node clock, backwards, duplicate)
a WARN; every rejection is also logged and carries ``rejected`` on /diagnostics. A /clock jump
backwards starts a new sequence (cold start) with an INFO. The node keeps serving
(docs/reliability.md). Parameters: the settings of ``core.settings.NODE_SCHEMAS``
(docs/parameters.md); a bad one stops the node with one line and exit code 2.
"""

from __future__ import annotations

import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image, PointCloud2
from v2x_msgs_py.conversions import diagnostics_to_ros, observation_from_ros, paths_to_ros, stamp_from_ros
from v2x_msgs_py.core.timepolicy import StampCheck, StampGate, Verdict
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, start_node
from v2x_msgs_py.timing import clock_now_ns, on_clock_jump_back
from v2x_msgs_py.types import (
    LINK_FRAMES,
    REJECTED_KEY,
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    Link,
    PhysicalLimits,
)

from v2x_msgs_py import qos, topics

from .core.estimator import ChannelEstimator, EstimationResult
from .core.settings import NODE_SCHEMAS
from .core.warm import SequentialEstimator
from .errors import EstimatorError

NODE_NAME = "estimator"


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
        self._new_sequence()
        self._jump_handle = on_clock_jump_back(self, self._on_clock_jump)

        ev = qos.NO_PUBLISHER_EVENTS
        self._pub_paths = self.create_publisher(PointCloud2, topics.PATHS, qos.DATA, event_callbacks=ev)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._sub = self.create_subscription(Image, topics.CSI, self._on_csi, qos.DATA)
        self._diag_name = f"{self.get_name()}: {self.link.value} channel estimation"

    def _new_sequence(self) -> None:
        """Forget the previous exchanges (warm start and time reference)."""
        self.sequence = SequentialEstimator(
            self.estimator, warm_start=self.warm_start, warm_extrapolate=self.warm_extrapolate
        )
        self.gate.reset()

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

    def process(self, obs: ChannelObservation) -> EstimationResult:
        """Estimate the paths of one observation of this node's link (the callback's core)."""
        self.check_link(obs)
        return self.sequence.process(obs)

    def _diagnose(
        self, stamp_ns: int, level: DiagnosticLevel, message: str, values: tuple[tuple[str, str], ...]
    ) -> None:
        report = DiagnosticReport(self._diag_name, level, message, values, LINK_FRAMES[self.link])
        self._pub_diag.publish(diagnostics_to_ros(stamp_ns, [report]))

    def _reject(self, stamp_ns: int, level: DiagnosticLevel, kind: str, message: str) -> None:
        """Report a rejected observation: /diagnostics (with ``rejected``) and the log."""
        self.n_rejected += 1
        self._diagnose(stamp_ns, level, message, (("stamp_ns", str(stamp_ns)), (REJECTED_KEY, kind)))
        log = self.get_logger()
        (log.warning if level is DiagnosticLevel.WARN else log.error)(message)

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
        t0 = time.perf_counter()
        try:
            obs = observation_from_ros(msg, n_z=self.cfg.n_z, limits=self.limits)
            self.check_link(obs)
            check = self._admit(obs)
            if check.rejected:
                self._reject(obs.stamp_ns, DiagnosticLevel.WARN, check.verdict.value,
                             f"observation rejected: {check.reason}")
                return
            result = self.process(obs)
        except V2xError as exc:
            self._reject(stamp_ns, DiagnosticLevel.ERROR, "malformed", f"observation rejected: {exc}")
            return
        except Exception as exc:  # never crash on one observation
            self._reject(stamp_ns, DiagnosticLevel.ERROR, "failed", f"estimation failed: {type(exc).__name__}: {exc}")
            return
        self.gate.accept(obs.stamp_ns)
        latency_s = time.perf_counter() - t0
        self._pub_paths.publish(paths_to_ros(result.paths))
        level = DiagnosticLevel.OK if result.converged else DiagnosticLevel.WARN
        message = f"{result.model_order} paths" + ("" if result.converged else " (polish did not converge)")
        self._diagnose(
            obs.stamp_ns,
            level,
            message,
            (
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
            ),
        )


def main(args: list[str] | None = None) -> None:
    init_or_exit("estimator_node", args)
    node = start_node("estimator_node", EstimatorNode)
    try:
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


__all__ = ["NODE_NAME", "EstimatorNode", "main"]
