"""tracker_node: pairs the DL and UL path sets of each exchange, runs the tracker, publishes
the fix, the track and diagnostics (SPEC section 8).

Topics (relative, remappable):
- subscribes ``v2x/cru/paths`` (DL, PointCloud2) and ``v2x/rsu/paths`` (UL, PointCloud2);
- publishes ``v2x/fix`` (PoseWithCovarianceStamped: R_k in the x-y block, z = the known
  antenna height), ``v2x/track`` (Odometry, frame map, child cru) at EVERY exchange stamp
  (the posterior, or the prediction when the update was skipped), ``/diagnostics``, and, with
  ``publish_predictions``, ``v2x/track_predicted`` (Odometry predictions every predict_step_s
  of the node clock between exchanges, up to 1 s after the last exchange stamp; a separate
  topic so that /v2x/track stays one message per exchange). The node clock must share the
  stamps' time base (use_sim_time with the simulator's /clock).

Pairing: by equal stamp in a buffer of at most ``buffer_size`` exchanges. When the pair of a
stamp completes, older incomplete exchanges are processed first as skipped updates (each
topic is delivered in order, so their missing half is lost); an exchange whose other half has
not arrived within ``pairing_timeout_s`` of the NODE clock is processed as a skipped update
(the track is published as the prediction). Nothing ever waits on a lost message.

Bad input never stops the node: malformed messages, a path set on the wrong topic, duplicate
or out-of-order stamps (<= the last processed one) and NaN paths (dropped) are reported on
/diagnostics and the node keeps running.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from v2x_msgs_py.conversions import diagnostics_to_ros, fix_to_ros, paths_from_ros, track_to_ros
from v2x_msgs_py.errors import MessageError, V2xError
from v2x_msgs_py.types import DiagnosticLevel, DiagnosticReport, Link, PathSet, SystemConfig

from v2x_msgs_py import qos, topics

from .core.identify import SELECTIONS
from .core.tracker import IDENTIFICATIONS, PRIORS, Tracker, TrackerParams, TrackStep
from .errors import StampError, TrackerError

NODE_NAME = "tracker"
DL_TOPIC = "v2x/cru/paths"
UL_TOPIC = "v2x/rsu/paths"
FIX_TOPIC = "v2x/fix"
TRACK_TOPIC = "v2x/track"
PREDICTED_TOPIC = "v2x/track_predicted"
DIAG_NAME = "tracker"
HARDWARE_ID = "rsu"
#: Predictions are published only up to this long after the last exchange stamp [ns].
PREDICTION_HORIZON_NS = 1_000_000_000


def _fmt(value: float | None) -> str:
    return "nan" if value is None or not math.isfinite(value) else f"{value:.6g}"


@dataclass
class _Pending:
    first_seen_ns: int
    dl: PathSet | None = None
    ul: PathSet | None = None


def _describe(description: str, ptype: int, *, lo: float | None = None, hi: float | None = None,
              integer: bool = False) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=description, type=ptype)
    if lo is not None and hi is not None:
        if integer:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return desc


_D = ParameterType.PARAMETER_DOUBLE
_DA = ParameterType.PARAMETER_DOUBLE_ARRAY
_I = ParameterType.PARAMETER_INTEGER
_S = ParameterType.PARAMETER_STRING
_B = ParameterType.PARAMETER_BOOL
_DEFAULT_CFG = SystemConfig()

#: name -> (default, descriptor)
PARAMETERS: dict[str, tuple[Any, ParameterDescriptor]] = {
    "identification": ("gated", _describe(f"LoS identification, one of {list(IDENTIFICATIONS)}", _S)),
    "covariance_mode": ("eeclb-los", _describe(
        "measurement covariance: eeclb-los | eeclb-nlos | eeclb-joint | fixed | snapshot | dead-reckoning "
        "(per-exchange needs offline R_k and is refused here)", _S)),
    "gate_aliases": (True, _describe(
        "fold the UL directions modulo their grating period toward the prediction in the gate; an aliased "
        "candidate gives its range only (docs/tracker.md, Lock)", _B)),
    "gate_selection": ("earliest", _describe(
        f"rule among the pairs in the gate, one of {list(SELECTIONS)}: earliest = LoS first, nearest-range = "
        "the paper's", _S)),
    "sigma_a_mps2": (0.1, _describe("acceleration noise std sigma_a [m/s^2]", _D, lo=1e-6, hi=100.0)),
    "predict_step_s": (0.01, _describe("maximum prediction step T [s]", _D, lo=1e-4, hi=1.0)),
    "gate_probability": (0.99, _describe("gate probability p_G, beta = chi2.ppf(p_G, 3) [1]", _D, lo=0.5,
                                         hi=0.999999)),
    "gate_floor_std": ([0.5, math.radians(2.0), math.radians(5.0)], _describe(
        "floor of the gate covariance, std of [range m, azimuth rad, elevation rad]", _DA)),
    "fixed_covariance_m2": ([1.0, 0.0, 0.0, 1.0], _describe(
        "R for covariance_mode=fixed, row-major 2x2 [m^2] (ignored otherwise)", _DA)),
    "antenna_height_m": (1.5, _describe("known CRU antenna height [m]", _D, lo=-100.0, hi=1000.0)),
    "prior": ("first-fix", _describe(f"prior, one of {list(PRIORS)}", _S)),
    "prior_mean": ([0.0, 0.0, 0.0, 0.0], _describe("prior mean [x m, y m, vx m/s, vy m/s] (prior=parameters)", _DA)),
    "prior_covariance_diag": ([1.0, 1.0, 1.0, 1.0], _describe(
        "prior covariance diagonal [m^2, m^2, (m/s)^2, (m/s)^2] (prior=parameters)", _DA)),
    "first_fix_velocity_variance_m2ps2": (400.0, _describe(
        "velocity variance of a first-fix start (zero velocity) [(m/s)^2]", _D, lo=1e-6, hi=1e6)),
    "init_max_std_m": (0.0, _describe(
        "track initiation: a fix may start the track only if its R_k is in covariance form with largest std <= "
        "this [m]; 0 = off (docs/tracker.md, Track initiation)", _D, lo=0.0, hi=1e6)),
    "init_confirm_fixes": (1, _describe(
        "track initiation: consecutive observable fixes consistent with constant velocity (chi-square at "
        "gate_probability) needed to start the track [1]; 1 = start from the first (observable) fix", _I, lo=1, hi=100,
        integer=True)),
    "reinit_after_misses": (0, _describe(
        "drop the track and initiate again after this many consecutive exchanges without an update because no "
        "pair was in the gate or the EECLB was ill-posed [1]; 0 = never", _I, lo=0, hi=1000000, integer=True)),
    "pairing_timeout_s": (0.5, _describe("wait for the other link of an exchange at most this long [s] (node clock)",
                                         _D, lo=0.001, hi=60.0)),
    "buffer_size": (16, _describe("maximum number of exchanges waiting for their pair [1]", _I, lo=1, hi=10000,
                                  integer=True)),
    "publish_predictions": (False, _describe("publish predictions every predict_step_s on v2x/track_predicted", _B)),
    "n_z": (_DEFAULT_CFG.n_z, _describe("array rows N_z [1]", _I, lo=1, hi=64, integer=True)),
    "n_x": (_DEFAULT_CFG.n_x, _describe("array columns N_x [1]", _I, lo=1, hi=64, integer=True)),
    "carrier_hz": (_DEFAULT_CFG.carrier_hz, _describe("carrier frequency f_c [Hz]", _D, lo=1e6, hi=1e12)),
    "subcarrier_spacing_hz": (_DEFAULT_CFG.subcarrier_spacing_hz, _describe("subcarrier spacing [Hz]", _D, lo=1.0,
                                                                            hi=1e9)),
    "n_subcarriers": (_DEFAULT_CFG.n_subcarriers, _describe("subcarriers S [1]", _I, lo=1, hi=65536, integer=True)),
    "n_symbols": (_DEFAULT_CFG.n_symbols, _describe("OFDM symbols averaged N_sym [1]", _I, lo=1, hi=65536,
                                                    integer=True)),
    "tx_power_dbm": (_DEFAULT_CFG.tx_power_dbm, _describe("total transmit power [dBm]", _D, lo=-100.0, hi=100.0)),
    "noise_psd_dbm_hz": (_DEFAULT_CFG.noise_psd_dbm_hz, _describe("noise density [dBm/Hz]", _D, lo=-250.0, hi=0.0)),
    "noise_figure_db": (_DEFAULT_CFG.noise_figure_db, _describe("noise figure [dB]", _D, lo=0.0, hi=60.0)),
    "rsu_position_m": (list(_DEFAULT_CFG.rsu_position_m), _describe("RSU array reference point [x, y, z] [m]", _DA)),
    "rsu_rpy_rad": (list(_DEFAULT_CFG.rsu_rpy_rad), _describe("RSU roll, pitch, yaw [rad]", _DA)),
}


def _array(name: str, value: Any, n: int) -> list[float]:
    vals = [float(v) for v in value]
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise TrackerError(f"parameter {name}={list(value)!r} must be {n} finite numbers")
    return vals


def _off_if_zero(name: str, value: Any) -> float | None:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise TrackerError(f"parameter {name}={value!r} must be >= 0 (0 = off)")
    return v if v > 0.0 else None


class TrackerNode(Node):
    """The ROS shell around :class:`v2x_tracker.core.tracker.Tracker` (module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc) in PARAMETERS.items():
            try:
                self.declare_parameter(name, default, desc)
            except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
                raise TrackerError(f"parameter {name}: {exc}") from exc
        self.cfg, self.params, self.pairing_timeout_s, self.buffer_size, publish_predictions = self._read_parameters()
        self.tracker = Tracker(self.cfg, self.params)
        self._pending: OrderedDict[int, _Pending] = OrderedDict()
        self.last_step: TrackStep | None = None
        self._warned_horizon = False
        self.n_processed = 0

        ev = qos.NO_PUBLISHER_EVENTS
        self._fix_pub = self.create_publisher(PoseWithCovarianceStamped, FIX_TOPIC, qos.DATA, event_callbacks=ev)
        self._track_pub = self.create_publisher(Odometry, TRACK_TOPIC, qos.DATA, event_callbacks=ev)
        self._diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._pred_pub = (
            self.create_publisher(Odometry, PREDICTED_TOPIC, qos.DATA, event_callbacks=ev)
            if publish_predictions
            else None
        )
        self.create_subscription(PointCloud2, DL_TOPIC, lambda m: self._on_paths(m, Link.DL), qos.DATA)
        self.create_subscription(PointCloud2, UL_TOPIC, lambda m: self._on_paths(m, Link.UL), qos.DATA)
        self.create_timer(min(0.05, self.pairing_timeout_s / 4.0), self._on_timeout_check)
        if publish_predictions:
            self.create_timer(self.params.predict_step_s, self._on_predict_timer)

    # ------------------------------------------------------------------ parameters
    def _read_parameters(self) -> tuple[SystemConfig, TrackerParams, float, int, bool]:
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        try:
            cfg = SystemConfig(
                carrier_hz=float(p["carrier_hz"]), subcarrier_spacing_hz=float(p["subcarrier_spacing_hz"]),
                n_subcarriers=int(p["n_subcarriers"]), n_symbols=int(p["n_symbols"]),
                tx_power_dbm=float(p["tx_power_dbm"]), noise_psd_dbm_hz=float(p["noise_psd_dbm_hz"]),
                noise_figure_db=float(p["noise_figure_db"]), n_z=int(p["n_z"]), n_x=int(p["n_x"]),
                rsu_position_m=tuple(_array("rsu_position_m", p["rsu_position_m"], 3)),  # type: ignore[arg-type]
                rsu_rpy_rad=tuple(_array("rsu_rpy_rad", p["rsu_rpy_rad"], 3)),  # type: ignore[arg-type]
            )
        except V2xError as exc:
            if isinstance(exc, TrackerError):
                raise
            raise TrackerError(f"invalid radio parameter: {exc}") from exc
        if p["covariance_mode"] == "per-exchange":
            raise TrackerError("parameter covariance_mode='per-exchange' needs offline per-exchange R_k; "
                               "the live node accepts eeclb-los, eeclb-nlos, eeclb-joint, fixed, snapshot, "
                               "dead-reckoning")
        diag = _array("prior_covariance_diag", p["prior_covariance_diag"], 4)
        if not all(v > 0 for v in diag):
            raise TrackerError(f"parameter prior_covariance_diag={diag!r} must be positive")
        prior_mean = _array("prior_mean", p["prior_mean"], 4)
        fixed = np.array(_array("fixed_covariance_m2", p["fixed_covariance_m2"], 4)).reshape(2, 2)
        params = TrackerParams(
            identification=str(p["identification"]),
            covariance_mode=str(p["covariance_mode"]),
            sigma_a_mps2=float(p["sigma_a_mps2"]),
            predict_step_s=float(p["predict_step_s"]),
            gate_probability=float(p["gate_probability"]),
            gate_floor_std=tuple(_array("gate_floor_std", p["gate_floor_std"], 3)),  # type: ignore[arg-type]
            gate_selection=str(p["gate_selection"]),
            gate_aliases=bool(p["gate_aliases"]),
            fixed_covariance_m2=fixed if p["covariance_mode"] == "fixed" else None,
            antenna_height_m=float(p["antenna_height_m"]),
            prior=str(p["prior"]),
            prior_mean=prior_mean if p["prior"] == "parameters" else None,
            prior_covariance=np.diag(diag) if p["prior"] == "parameters" else None,
            first_fix_velocity_variance_m2ps2=float(p["first_fix_velocity_variance_m2ps2"]),
            init_max_std_m=_off_if_zero("init_max_std_m", p["init_max_std_m"]),
            init_confirm_fixes=int(p["init_confirm_fixes"]),
            reinit_after_misses=int(p["reinit_after_misses"]),
        )
        timeout = float(p["pairing_timeout_s"])
        if not (math.isfinite(timeout) and timeout > 0):
            raise TrackerError(f"parameter pairing_timeout_s={timeout!r} must be positive")
        buffer_size = int(p["buffer_size"])
        if buffer_size < 1:
            raise TrackerError(f"parameter buffer_size={buffer_size!r} must be >= 1")
        return cfg, params, timeout, buffer_size, bool(p["publish_predictions"])

    # ------------------------------------------------------------------ helpers
    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _diagnose(self, stamp_ns: int, level: DiagnosticLevel, message: str,
                  values: tuple[tuple[str, str], ...] = ()) -> None:
        report = DiagnosticReport(DIAG_NAME, level, message, values, HARDWARE_ID)
        self._diag_pub.publish(diagnostics_to_ros(max(0, int(stamp_ns)), [report]))
        if level >= DiagnosticLevel.WARN:
            self.get_logger().warning(message)

    # ------------------------------------------------------------------ processing
    def process_pair(self, dl: PathSet | None, ul: PathSet | None, *, stamp_ns: int | None = None,
                     note: str = "") -> TrackStep:
        """Run one tracker step and publish fix, track and diagnostics. ``stamp_ns`` defaults
        to the stamp of the given path sets. Raises StampError/TrackerError (the callbacks
        turn them into diagnostics)."""
        if stamp_ns is None:
            given = dl if dl is not None else ul
            if given is None:
                raise TrackerError("process_pair needs a path set or stamp_ns")
            stamp_ns = given.stamp_ns
        t0 = time.perf_counter()
        step = self.tracker.step(stamp_ns, dl, ul)
        processing_ms = (time.perf_counter() - t0) * 1e3
        if step.fix is not None:
            self._fix_pub.publish(fix_to_ros(step.fix))
        if step.track is not None:
            self._track_pub.publish(track_to_ros(step.track))
        self.last_step = step
        self.n_processed += 1
        ident = step.identification
        skipped = step.skipped_reason
        if note and skipped:
            skipped = f"{skipped} ({note})"
        level = DiagnosticLevel.OK
        if skipped and self.params.covariance_mode != "dead-reckoning":
            level = DiagnosticLevel.WARN
        if step.n_dropped_dl or step.n_dropped_ul:
            level = max(level, DiagnosticLevel.WARN)
        message = "updated" if not step.skipped_reason else f"update skipped: {skipped}"
        if step.reinitialised:
            level = max(level, DiagnosticLevel.WARN)
            message = f"track lost: {skipped}"  # names the miss count (TrackStep.skipped_reason)
        if step.n_dropped_dl or step.n_dropped_ul:
            message += f" (dropped NaN paths: DL {step.n_dropped_dl}, UL {step.n_dropped_ul})"
        age_ms = (self._now_ns() - stamp_ns) / 1e6
        values = (
            ("stamp_ns", str(stamp_ns)),
            ("identification", self.params.identification),
            ("covariance_mode", self.params.covariance_mode),
            ("in_gate", str(ident.in_gate).lower()),
            ("gate_d2", _fmt(ident.gate_d2)),
            ("gate_threshold", _fmt(ident.threshold)),
            ("n_candidates", str(ident.n_candidates)),
            ("dl_index", str(step.fix.dl_index if step.fix is not None else -1)),
            ("ul_index", str(step.fix.ul_index if step.fix is not None else -1)),
            ("identification_reason", ident.reason),
            ("nis", _fmt(step.nis)),
            ("nis_dof", str(step.nis_dof) if step.nis_dof is not None else "n/a"),
            ("update_form", step.update_form or "none"),
            ("updated", str(step.updated).lower()),
            ("skipped_reason", skipped),
            ("dropped_nan_dl", str(step.n_dropped_dl)),
            ("dropped_nan_ul", str(step.n_dropped_ul)),
            ("eeclb_well_posed", str(step.eeclb.well_posed).lower() if step.eeclb is not None else "n/a"),
            ("eeclb_information_form", str(step.eeclb.information_form).lower() if step.eeclb is not None else "n/a"),
            ("eeclb_angles_from_prediction",
             str(step.eeclb.angles_from_prediction).lower() if step.eeclb is not None else "n/a"),
            ("eeclb_reason", step.eeclb.reason if step.eeclb is not None else ""),
            ("consecutive_misses", str(step.consecutive_misses)),
            ("reinitialised", str(step.reinitialised).lower()),
            ("init_fixes", str(step.init_fixes)),
            ("processing_ms", _fmt(processing_ms)),
            ("age_ms", _fmt(age_ms)),
        )
        self._diagnose(stamp_ns, level, message, values)
        return step

    def _process_safely(self, stamp_ns: int, dl: PathSet | None, ul: PathSet | None, note: str = "") -> None:
        try:
            self.process_pair(dl, ul, stamp_ns=stamp_ns, note=note)
        except StampError as exc:
            self._diagnose(stamp_ns, DiagnosticLevel.WARN, f"rejected exchange: {exc}",
                           (("stamp_ns", str(stamp_ns)), ("last_stamp_ns", str(self.tracker.last_stamp_ns))))
        except V2xError as exc:
            self._diagnose(stamp_ns, DiagnosticLevel.ERROR, f"rejected exchange: {exc}", (("stamp_ns", str(stamp_ns)),))

    def _flush(self, stamp_ns: int, entry: _Pending, reason: str) -> None:
        self._process_safely(stamp_ns, entry.dl, entry.ul, note=reason)

    def _on_paths(self, msg: PointCloud2, link: Link) -> None:
        topic = DL_TOPIC if link is Link.DL else UL_TOPIC
        try:
            paths = paths_from_ros(msg, allow_nonfinite=True)
        except (MessageError, V2xError, ValueError) as exc:
            self._diagnose(0, DiagnosticLevel.ERROR, f"malformed message on {topic}: {exc}", (("topic", topic),))
            return
        stamp = paths.stamp_ns
        if paths.link is not link:
            self._diagnose(stamp, DiagnosticLevel.ERROR,
                           f"{paths.link.value.upper()} path set (frame) received on the {link.value.upper()} topic "
                           f"{topic}; ignored", (("topic", topic), ("stamp_ns", str(stamp))))
            return
        last = self.tracker.last_stamp_ns
        if last is not None and stamp <= last:
            self._diagnose(stamp, DiagnosticLevel.WARN,
                           f"out-of-order or duplicate stamp on {topic}: stamp_ns={stamp} <= last processed {last}; "
                           "ignored", (("topic", topic), ("stamp_ns", str(stamp)), ("last_stamp_ns", str(last))))
            return
        entry = self._pending.get(stamp)
        if entry is None:
            entry = _Pending(self._now_ns())
            self._pending[stamp] = entry
            # keep the buffer sorted by stamp (arrivals are almost always in order)
            if any(s > stamp for s in self._pending):
                self._pending = OrderedDict(sorted(self._pending.items()))
        if (entry.dl if link is Link.DL else entry.ul) is not None:
            self._diagnose(stamp, DiagnosticLevel.WARN,
                           f"duplicate {link.value.upper()} path set for stamp_ns={stamp}; the first one is kept",
                           (("topic", topic), ("stamp_ns", str(stamp))))
            return
        if link is Link.DL:
            entry.dl = paths
        else:
            entry.ul = paths
        if entry.dl is not None and entry.ul is not None:
            for old in [s for s in self._pending if s < stamp]:
                self._flush(old, self._pending.pop(old), "a later exchange completed first")
            self._pending.pop(stamp)
            self._process_safely(stamp, entry.dl, entry.ul)
        while len(self._pending) > self.buffer_size:
            old, old_entry = self._pending.popitem(last=False)
            self._flush(old, old_entry, f"buffer of {self.buffer_size} exchanges full")

    def _on_timeout_check(self) -> None:
        if not self._pending:
            return
        now = self._now_ns()
        limit_ns = int(self.pairing_timeout_s * 1e9)
        expired = [s for s, e in self._pending.items() if now - e.first_seen_ns > limit_ns]
        if expired:
            newest = max(expired)
            for s in [s for s in self._pending if s <= newest]:  # older ones first, never out of order
                self._flush(s, self._pending.pop(s), f"no pair after {self.pairing_timeout_s:g} s")

    def _on_predict_timer(self) -> None:
        last = self.tracker.last_stamp_ns
        if self._pred_pub is None or last is None or self.tracker.state is None:
            return
        now = self._now_ns()
        if now <= last:
            return
        if now - last > PREDICTION_HORIZON_NS:
            if not self._warned_horizon:
                self._warned_horizon = True
                self._diagnose(now, DiagnosticLevel.WARN,
                               f"predictions paused: node clock {now} ns is more than "
                               f"{PREDICTION_HORIZON_NS / 1e9:g} s after the last exchange stamp {last} ns "
                               "(feed stopped, or stamps and node clock differ: use_sim_time?)")
            return
        self._warned_horizon = False
        try:
            pred = self.tracker.predict_to(now)
        except V2xError as exc:
            self._diagnose(now, DiagnosticLevel.WARN, f"prediction failed: {exc}")
            return
        self._pred_pub.publish(track_to_ros(pred))


def main(args: list[str] | None = None) -> None:
    rclpy.init(args=args)
    node: TrackerNode | None = None
    executor = SingleThreadedExecutor()
    failed: TrackerError | None = None
    try:
        node = TrackerNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except TrackerError as exc:  # a bad parameter: refuse to start, say which
        failed = exc
        rclpy.logging.get_logger(NODE_NAME).fatal(f"tracker_node refuses to start: {exc}")
    finally:
        if node is not None:
            executor.remove_node(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    if failed is not None:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
