"""tracker_node: pairs the DL and UL path sets of each exchange, runs the tracker, publishes
the fix, the track and diagnostics (docs/conventions.md, "ROS 2 contract").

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
not arrived within ``pairing_timeout_s`` (a transport delay: measured on the steady wall
clock, whatever the node clock) is processed as a skipped update (the track is published as
the prediction). Nothing ever waits on a lost message.

Bad input never stops the node (docs/reliability.md): malformed messages, a path set on the
wrong topic, paths outside their physical domain (delay beyond +-1/df, angles outside their
intervals, gains beyond the link budget, more than ``max_paths`` paths) and stamps the time
policy rejects (more than ``future_horizon_s`` ahead of the node clock, duplicate, older than
the last processed exchange) are reported on /diagnostics (with ``rejected``) and in the log,
and never become the node's reference; NaN paths are dropped with a diagnostic. A /clock jump
backwards (a bag played again) drops the track and the pending exchanges with an INFO, as does
a source that starts again (``resync_after`` consecutive older, increasing stamps).
Parameters: the settings of ``core.settings.NODE_SCHEMAS`` (docs/parameters.md); a bad one
stops the node with one line and exit code 2.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from v2x_msgs_py.conversions import diagnostics_to_ros, fix_to_ros, paths_from_ros, stamp_from_ros, track_to_ros
from v2x_msgs_py.core.timepolicy import StampGate, Verdict, expired_stamps
from v2x_msgs_py.errors import MessageError, PhysicalRangeError, V2xError
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, serve, start_node
from v2x_msgs_py.timing import clock_now_ns, on_clock_jump_back
from v2x_msgs_py.types import REJECTED_KEY, DiagnosticLevel, DiagnosticReport, Link, PathSet, PhysicalLimits

from v2x_msgs_py import qos, topics

from .core.settings import NODE_SCHEMAS
from .core.tracker import Tracker, TrackStep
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


def _header_stamp(msg: Any) -> int:
    """The message's stamp [ns] for a diagnostic (0 when it cannot be read)."""
    try:
        return max(0, stamp_from_ros(msg.header.stamp))
    except Exception:
        return 0


@dataclass
class _Pending:
    first_seen_ns: int  # steady clock
    dl: PathSet | None = None
    ul: PathSet | None = None


class TrackerNode(Node):
    """The ROS shell around :class:`v2x_tracker.core.tracker.Tracker` (module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            settings, self.params, self.cfg, policy = declare_settings(self, *NODE_SCHEMAS, error=TrackerError)
            if self.params.covariance_mode == "per-exchange":
                raise TrackerError("parameter covariance_mode='per-exchange' needs offline per-exchange R_k; "
                                   "the live node accepts eeclb-los, eeclb-nlos, fixed, snapshot, dead-reckoning")
            self.tracker = Tracker(self.cfg, self.params)
        except V2xError:
            self.destroy_node()
            raise
        self.pairing_timeout_s = settings.pairing_timeout_s
        self.buffer_size = settings.buffer_size
        self.limits = PhysicalLimits.for_config(self.cfg, max_paths=settings.max_paths)
        self.gate = StampGate(policy)
        self._pending: OrderedDict[int, _Pending] = OrderedDict()
        self.last_step: TrackStep | None = None
        self._warned_horizon = False
        self.n_processed = 0
        self.n_rejected = 0
        self._jump_handle = on_clock_jump_back(self, self._on_clock_jump)

        ev = qos.NO_PUBLISHER_EVENTS
        self._fix_pub = self.create_publisher(PoseWithCovarianceStamped, FIX_TOPIC, qos.DATA, event_callbacks=ev)
        self._track_pub = self.create_publisher(Odometry, TRACK_TOPIC, qos.DATA, event_callbacks=ev)
        self._diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DATA, event_callbacks=ev)
        self._pred_pub = (
            self.create_publisher(Odometry, PREDICTED_TOPIC, qos.DATA, event_callbacks=ev)
            if settings.publish_predictions
            else None
        )
        self.create_subscription(PointCloud2, DL_TOPIC, lambda m: self._on_paths(m, Link.DL), qos.DATA)
        self.create_subscription(PointCloud2, UL_TOPIC, lambda m: self._on_paths(m, Link.UL), qos.DATA)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(min(0.05, self.pairing_timeout_s / 4.0), self._on_timeout_check, clock=steady)
        if settings.publish_predictions:
            self.create_timer(self.params.predict_step_s, self._on_predict_timer)

    def _restart(self, why: str) -> None:
        """Drop the track, the pending exchanges and the time reference (a new sequence)."""
        self.tracker = Tracker(self.cfg, self.params)
        self._pending.clear()
        self.gate.reset()
        self.last_step = None
        self.get_logger().info(f"{why}: track and pending exchanges dropped, initiating again")

    def _on_clock_jump(self, what: str) -> None:
        self._restart(what)

    # ------------------------------------------------------------------ helpers
    def _now_ns(self) -> int | None:
        return clock_now_ns(self)

    def _diagnose(self, stamp_ns: int, level: DiagnosticLevel, message: str,
                  values: tuple[tuple[str, str], ...] = ()) -> None:
        report = DiagnosticReport(DIAG_NAME, level, message, values, HARDWARE_ID)
        self._diag_pub.publish(diagnostics_to_ros(max(0, int(stamp_ns)), [report]))
        if level >= DiagnosticLevel.ERROR:
            self.get_logger().error(message)
        elif level >= DiagnosticLevel.WARN:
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
        now = self._now_ns()
        age_ms = (now - stamp_ns) / 1e6 if now is not None else None  # node clock: simulated with use_sim_time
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
            self._reject(stamp_ns, "backwards", f"rejected exchange: {exc}",
                         (("last_stamp_ns", str(self.tracker.last_stamp_ns)),))
            return
        except V2xError as exc:
            self._reject(stamp_ns, "invalid", f"rejected exchange: {exc}", level=DiagnosticLevel.ERROR)
            return
        self.gate.accept(stamp_ns)

    def _reject(self, stamp_ns: int, kind: str, message: str, values: tuple[tuple[str, str], ...] = (),
                *, level: DiagnosticLevel = DiagnosticLevel.WARN) -> None:
        """Report a rejected input on /diagnostics (with ``rejected``: kind) and in the log."""
        self.n_rejected += 1
        self._diagnose(stamp_ns, level, message, (("stamp_ns", str(stamp_ns)), (REJECTED_KEY, kind), *values))

    def _flush(self, stamp_ns: int, entry: _Pending, reason: str) -> None:
        self._process_safely(stamp_ns, entry.dl, entry.ul, note=reason)

    def _on_paths(self, msg: PointCloud2, link: Link) -> None:
        topic = DL_TOPIC if link is Link.DL else UL_TOPIC
        try:
            paths = paths_from_ros(msg, allow_nonfinite=True, limits=self.limits)
        except PhysicalRangeError as exc:
            self._reject(_header_stamp(msg), "implausible", f"implausible path set on {topic}: {exc}",
                         (("topic", topic),), level=DiagnosticLevel.ERROR)
            return
        except (MessageError, V2xError, ValueError) as exc:
            self._reject(_header_stamp(msg), "malformed", f"malformed message on {topic}: {exc}",
                         (("topic", topic),), level=DiagnosticLevel.ERROR)
            return
        stamp = paths.stamp_ns
        if paths.link is not link:
            self._reject(stamp, "invalid", f"{paths.link.value.upper()} path set (frame) received on the "
                         f"{link.value.upper()} topic {topic}; ignored", (("topic", topic),),
                         level=DiagnosticLevel.ERROR)
            return
        check = self.gate.check(stamp, self._now_ns())
        if check.verdict is Verdict.RESYNC:
            self._restart(f"path set on {topic}: {check.reason}")
        elif check.rejected:
            self._reject(stamp, check.verdict.value, f"rejected path set on {topic}: {check.reason}",
                         (("topic", topic), ("last_stamp_ns", str(self.gate.reference_ns))))
            return
        entry = self._pending.get(stamp)
        if entry is None:
            entry = _Pending(time.monotonic_ns())
            self._pending[stamp] = entry
            # keep the buffer sorted by stamp (arrivals are almost always in order)
            if any(s > stamp for s in self._pending):
                self._pending = OrderedDict(sorted(self._pending.items()))
        if (entry.dl if link is Link.DL else entry.ul) is not None:
            self._reject(stamp, "duplicate",
                         f"duplicate {link.value.upper()} path set for stamp_ns={stamp}; the first one is kept",
                         (("topic", topic),))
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
        arrived = {s: e.first_seen_ns for s, e in self._pending.items()}
        for s in expired_stamps(arrived, time.monotonic_ns(), self.pairing_timeout_s):  # older ones first
            self._flush(s, self._pending.pop(s), f"no pair after {self.pairing_timeout_s:g} s")

    def _on_predict_timer(self) -> None:
        last = self.tracker.last_stamp_ns
        if self._pred_pub is None or last is None or self.tracker.state is None:
            return
        now = self._now_ns()
        if now is None or now <= last:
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
    init_or_exit("tracker_node", args)
    serve(start_node("tracker_node", TrackerNode))


if __name__ == "__main__":
    main()
