"""estimator_node: one link's channel-parameter estimator on ROS 2 (SPEC sections 4 and 8).

One executable, one instance per link by remapping::

    estimator_node --ros-args -r csi:=/v2x/rsu/csi -r paths:=/v2x/rsu/paths -p link:=ul
    estimator_node --ros-args -r csi:=/v2x/cru/csi -r paths:=/v2x/cru/paths -p link:=dl

Subscribes ``csi`` (sensor_msgs/Image, 64FC2), publishes ``paths`` (sensor_msgs/PointCloud2,
one point per path) with the observation's stamp, and ``/diagnostics`` (latency, model order,
iterations, final cost). A malformed, non-finite or other-link observation gets an ERROR
diagnostic naming the field and no output; the node keeps serving.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image, PointCloud2
from v2x_msgs_py.conversions import diagnostics_to_ros, observation_from_ros, paths_to_ros, stamp_from_ros
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.types import LINK_FRAMES, ChannelObservation, DiagnosticLevel, DiagnosticReport, Link, SystemConfig

from v2x_msgs_py import qos, topics

from .core.estimator import MODES, ChannelEstimator, EstimationResult, EstimatorParams
from .core.warm import SequentialEstimator
from .errors import EstimatorError

NODE_NAME = "estimator"

_D = ParameterType.PARAMETER_DOUBLE
_I = ParameterType.PARAMETER_INTEGER


def _frange(lo: float, hi: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


def _irange(lo: int, hi: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=lo, to_value=hi, step=1)]


class EstimatorNode(Node):
    """Estimate one link's paths from each observation (module doc)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._configure()
        except ParameterException as exc:
            self.destroy_node()
            raise EstimatorError(f"bad parameter: {exc}") from exc
        except EstimatorError:
            self.destroy_node()
            raise

    def _configure(self) -> None:
        defaults_cfg = SystemConfig()
        defaults = EstimatorParams()
        self._declare_str(
            "link", "ul", "receiving side: 'ul' (RSU array, rsu_array) or 'dl' (CRU antenna, cru_antenna)"
        )
        self._declare_str("mode", defaults.mode, f"estimator: one of {list(MODES)}")
        self._declare_int("max_paths", defaults.max_paths, "model-order cap [paths]", 1, 32)
        self._declare_float("glrt_threshold", defaults.glrt_threshold, "GLRT cost drop per path [sigma^2]", 1e-3, 1e9)
        self.declare_parameter(
            "warm_start",
            True,
            ParameterDescriptor(type=ParameterType.PARAMETER_BOOL, description="ml: start from the previous exchange"),
        )
        self.declare_parameter(
            "warm_extrapolate",
            True,
            ParameterDescriptor(
                type=ParameterType.PARAMETER_BOOL,
                description="ml: extrapolate the last two exchanges' paths linearly to the new stamp",
            ),
        )
        self.declare_parameter(
            "estimate_noise",
            False,
            ParameterDescriptor(
                type=ParameterType.PARAMETER_BOOL,
                description="estimate the noise variance from each observation instead of the link budget",
            ),
        )
        self._declare_float("rsu_height_m", defaults.rsu_height_m, "RSU reference height above ground [m]", 0.01, 1e3)
        self._declare_float("cru_height_m", defaults.cru_height_m, "CRU antenna height above ground [m]", 0.01, 1e3)
        self._declare_float("ground_z_m", defaults.ground_z_m, "map z of the ground plane [m]", -1e4, 1e4)
        self._declare_int("n_z_aug", defaults.n_z_aug, "SA-CPD vertical augmentation n_z' [1]", 0, 64)
        self._declare_int("n_x_aug", defaults.n_x_aug, "SA-CPD horizontal augmentation n_x' [1]", 0, 64)
        self._declare_int("als_max_iterations", defaults.als_max_iterations, "CPD iteration cap [1]", 0, 100000)
        self._declare_int("lm_max_iterations", defaults.lm_max_iterations, "ML polish iteration cap [1]", 0, 100000)
        self._declare_float(
            "lm_tolerance", defaults.lm_tolerance, "ML polish: predicted-decrease convergence [sigma^2]", 1e-12, 1e6
        )
        self._declare_float(
            "lm_stall_tolerance",
            defaults.lm_stall_tolerance,
            "ML polish: stop when 3 accepted steps lower the cost by less than this [sigma^2] (0: off)",
            0.0,
            1e6,
        )
        self._declare_float(
            "warm_max_gap_s", defaults.warm_max_gap_s, "ml: longest stamp gap a warm start bridges [s]", 1e-6, 1e9
        )
        self._declare_float(
            "warm_gof_false_alarm",
            defaults.warm_gof_false_alarm,
            "ml: false-alarm probability of the warm fit's chi-square test [1]",
            1e-300,
            0.999999,
        )
        self._declare_float(
            "warm_max_los_jump_cells",
            defaults.warm_max_los_jump_cells,
            "ml: largest move of the earliest path from the warm start [resolution cells]",
            1e-6,
            1e6,
        )
        self._declare_float(
            "warm_cancellation_max",
            defaults.warm_cancellation_max,
            "ml: largest gain amplification of an in-cell pair in a kept warm fit [1]",
            1.0,
            1e12,
        )
        self._declare_int("n_z", defaults_cfg.n_z, "array rows N_z [elements]", 1, 256)
        self._declare_int("n_x", defaults_cfg.n_x, "array columns N_x [elements]", 1, 256)
        self._declare_float("carrier_hz", defaults_cfg.carrier_hz, "carrier frequency [Hz]", 1e6, 1e12)
        self._declare_float(
            "subcarrier_spacing_hz", defaults_cfg.subcarrier_spacing_hz, "subcarrier spacing [Hz]", 1.0, 1e9
        )
        self._declare_int("n_subcarriers", defaults_cfg.n_subcarriers, "subcarriers S [1]", 4, 1 << 16)
        self._declare_int("n_symbols", defaults_cfg.n_symbols, "averaged OFDM symbols [1]", 1, 1 << 16)
        self._declare_float("tx_power_dbm", defaults_cfg.tx_power_dbm, "total transmit power [dBm]", -100.0, 100.0)
        self._declare_float("noise_psd_dbm_hz", defaults_cfg.noise_psd_dbm_hz, "noise density [dBm/Hz]", -250.0, 0.0)
        self._declare_float("noise_figure_db", defaults_cfg.noise_figure_db, "receiver noise figure [dB]", 0.0, 60.0)
        self.declare_parameter(
            "rsu_rpy_rad",
            list(defaults_cfg.rsu_rpy_rad),
            ParameterDescriptor(
                type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                description="RSU roll, pitch, yaw [rad] (R = Rz Ry Rx), used by the ground-bounce image method",
            ),
        )

        link_name = str(self._get("link"))
        if link_name not in (Link.UL.value, Link.DL.value):
            raise EstimatorError(f"parameter link={link_name!r} must be 'ul' or 'dl'")
        self.link = Link(link_name)
        rpy = [float(v) for v in self._get("rsu_rpy_rad")]
        if len(rpy) != 3 or not all(math.isfinite(v) for v in rpy):
            raise EstimatorError(f"parameter rsu_rpy_rad={rpy!r} must be three finite angles")
        try:
            self.cfg = SystemConfig(
                carrier_hz=float(self._get("carrier_hz")),
                subcarrier_spacing_hz=float(self._get("subcarrier_spacing_hz")),
                n_subcarriers=int(self._get("n_subcarriers")),
                n_symbols=int(self._get("n_symbols")),
                tx_power_dbm=float(self._get("tx_power_dbm")),
                noise_psd_dbm_hz=float(self._get("noise_psd_dbm_hz")),
                noise_figure_db=float(self._get("noise_figure_db")),
                n_z=int(self._get("n_z")),
                n_x=int(self._get("n_x")),
                rsu_rpy_rad=(rpy[0], rpy[1], rpy[2]),
            )
            self.params = EstimatorParams(
                mode=str(self._get("mode")),
                max_paths=int(self._get("max_paths")),
                glrt_threshold=float(self._get("glrt_threshold")),
                n_z_aug=int(self._get("n_z_aug")),
                n_x_aug=int(self._get("n_x_aug")),
                als_max_iterations=int(self._get("als_max_iterations")),
                lm_max_iterations=int(self._get("lm_max_iterations")),
                lm_tolerance=float(self._get("lm_tolerance")),
                lm_stall_tolerance=float(self._get("lm_stall_tolerance")),
                rsu_height_m=float(self._get("rsu_height_m")),
                cru_height_m=float(self._get("cru_height_m")),
                ground_z_m=float(self._get("ground_z_m")),
                estimate_noise=bool(self._get("estimate_noise")),
                warm_max_gap_s=float(self._get("warm_max_gap_s")),
                warm_gof_false_alarm=float(self._get("warm_gof_false_alarm")),
                warm_max_los_jump_cells=float(self._get("warm_max_los_jump_cells")),
                warm_cancellation_max=float(self._get("warm_cancellation_max")),
            )
            self.estimator = ChannelEstimator(self.cfg, self.params)
        except V2xError as exc:
            raise EstimatorError(f"parameter error: {exc}") from exc
        self.warm_start = bool(self._get("warm_start"))
        self.warm_extrapolate = bool(self._get("warm_extrapolate"))
        self.sequence = SequentialEstimator(
            self.estimator, warm_start=self.warm_start, warm_extrapolate=self.warm_extrapolate
        )

        ev = qos.NO_PUBLISHER_EVENTS
        self._pub_paths = self.create_publisher(PointCloud2, topics.PATHS, qos.DATA, event_callbacks=ev)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._sub = self.create_subscription(Image, topics.CSI, self._on_csi, qos.DATA)
        self._diag_name = f"{self.get_name()}: {self.link.value} channel estimation"

    # ------------------------------------------------------------------ parameters
    def _get(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _declare_str(self, name: str, default: str, text: str) -> None:
        self.declare_parameter(
            name, default, ParameterDescriptor(type=ParameterType.PARAMETER_STRING, description=text)
        )

    def _declare_int(self, name: str, default: int, text: str, lo: int, hi: int) -> None:
        self.declare_parameter(
            name, default, ParameterDescriptor(type=_I, description=text, integer_range=_irange(lo, hi))
        )

    def _declare_float(self, name: str, default: float, text: str, lo: float, hi: float) -> None:
        self.declare_parameter(
            name, float(default), ParameterDescriptor(type=_D, description=text, floating_point_range=_frange(lo, hi))
        )

    # ------------------------------------------------------------------ work
    def process(self, obs: ChannelObservation) -> EstimationResult:
        """Estimate the paths of one observation of this node's link (the callback's core)."""
        if obs.link is not self.link:
            raise EstimatorError(
                f"observation link={obs.link.value!r} (frame {LINK_FRAMES[obs.link]!r}) but this node "
                f"estimates link={self.link.value!r} (frame {LINK_FRAMES[self.link]!r})"
            )
        result = self.sequence.process(obs)
        return result

    def _diagnose(
        self, stamp_ns: int, level: DiagnosticLevel, message: str, values: tuple[tuple[str, str], ...]
    ) -> None:
        report = DiagnosticReport(self._diag_name, level, message, values, LINK_FRAMES[self.link])
        self._pub_diag.publish(diagnostics_to_ros(stamp_ns, [report]))

    def _on_csi(self, msg: Image) -> None:
        try:
            stamp_ns = stamp_from_ros(msg.header.stamp)
        except Exception:  # a stamp that cannot be read at all
            stamp_ns = 0
        t0 = time.perf_counter()
        try:
            obs = observation_from_ros(msg, n_z=self.cfg.n_z)
            result = self.process(obs)
        except V2xError as exc:
            self._diagnose(
                stamp_ns, DiagnosticLevel.ERROR, f"observation rejected: {exc}", (("stamp_ns", str(stamp_ns)),)
            )
            return
        except Exception as exc:  # never crash on one observation
            self._diagnose(
                stamp_ns,
                DiagnosticLevel.ERROR,
                f"estimation failed: {type(exc).__name__}: {exc}",
                (("stamp_ns", str(stamp_ns)),),
            )
            return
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
    rclpy.init(args=args)
    node: EstimatorNode | None = None
    code = 0
    try:
        node = EstimatorNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except EstimatorError as exc:
        print(f"estimator_node refuses to start: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    if code:
        raise SystemExit(code)


__all__ = ["NODE_NAME", "EstimatorNode", "main"]
