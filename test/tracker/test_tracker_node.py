"""tracker_node through real topics: fix and track with the input stamp, diagnostics for
malformed, out-of-order and unpaired inputs, refusal of bad parameters."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2, PointField
from support import synthetic as syn
from v2x_msgs_py.conversions import diagnostics_from_ros, fix_from_ros, paths_to_ros, stamp_from_ros, track_from_ros
from v2x_msgs_py.types import SystemConfig
from v2x_tracker.errors import TrackerError
from v2x_tracker.node import TrackerNode

from v2x_msgs_py import qos

CFG = SystemConfig()
PERIOD_NS = 100_000_000


def _pair(k: int) -> tuple[Any, Any, np.ndarray]:
    stamp = (k + 1) * PERIOD_NS
    pos = np.array([1.6, -70.0 + 1.4 * (k + 1), 1.5])
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=2e-7,
                           extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    return paths_to_ros(dl), paths_to_ros(ul), pos


class _Harness:
    def __init__(self, context: Any, overrides: list[Parameter]) -> None:
        self.tracker = TrackerNode(context=context, parameter_overrides=overrides)
        self.node = Node("tracker_test_harness", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.tracker)
        self.executor.add_node(self.node)
        self.dl_pub = self.node.create_publisher(PointCloud2, "v2x/cru/paths", qos.DATA)
        self.ul_pub = self.node.create_publisher(PointCloud2, "v2x/rsu/paths", qos.DATA)
        self.fixes: list[Any] = []
        self.tracks: list[Any] = []
        self.diags: list[Any] = []
        self.node.create_subscription(PoseWithCovarianceStamped, "v2x/fix", self.fixes.append, qos.DATA)
        self.node.create_subscription(Odometry, "v2x/track", self.tracks.append, qos.DATA)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, qos.DATA)
        assert self.spin_until(lambda: self.dl_pub.get_subscription_count() >= 1
                               and self.ul_pub.get_subscription_count() >= 1
                               and self.tracker._track_pub.get_subscription_count() >= 1
                               and self.tracker._diag_pub.get_subscription_count() >= 1), "graph did not match"

    def spin_until(self, cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return cond()

    def reports(self) -> list[Any]:
        return [r for msg in self.diags for r in diagnostics_from_ros(msg)[1] if r.name == "tracker"]

    def close(self) -> None:
        self.executor.shutdown()
        self.tracker.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def harness(ros_context: Any) -> Any:
    overrides = [
        Parameter("identification", value="gated"),
        Parameter("prior", value="parameters"),
        Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [1.6, -70.0, 0.0, 14.0]),
        Parameter("pairing_timeout_s", value=0.3),
    ]
    h = _Harness(ros_context, overrides)
    yield h
    h.close()


def test_node_publishes_fix_and_track_with_the_input_stamp(harness: Any) -> None:
    for k in range(3):
        dl, ul, pos = _pair(k)
        harness.dl_pub.publish(dl)
        harness.ul_pub.publish(ul)
        assert harness.spin_until(lambda k=k: len(harness.tracks) >= k + 1 and len(harness.fixes) >= k + 1)
        stamp = (k + 1) * PERIOD_NS
        fix = fix_from_ros(harness.fixes[-1])
        track = track_from_ros(harness.tracks[-1])
        assert fix.stamp_ns == stamp and track.stamp_ns == stamp
        assert harness.tracks[-1].header.frame_id == "map" and harness.tracks[-1].child_frame_id == "cru"
        np.testing.assert_allclose(fix.position_m, pos, atol=1e-6)  # z = the known antenna height
        assert np.linalg.eigvalsh(fix.covariance_m2)[0] > 0
        assert np.linalg.norm(track.state[:2] - pos[:2]) < 1.0
    # the in-process path gives the same numbers as the topics did
    assert harness.tracker.last_step is not None and harness.tracker.last_step.fix is not None
    np.testing.assert_array_equal(harness.tracker.last_step.fix.covariance_m2,
                                  fix_from_ros(harness.fixes[-1]).covariance_m2)
    assert harness.spin_until(lambda: len(harness.reports()) >= 3)
    rep = harness.reports()[-1]
    assert rep.value("updated") == "true" and rep.value("in_gate") == "true" and rep.value("ul_index") == "0"
    assert rep.value("covariance_mode") == "eeclb-los" and float(rep.value("nis") or "nan") >= 0.0
    assert rep.value("update_form") == "joseph" and rep.value("nis_dof") == "2"
    assert rep.value("eeclb_information_form") == "false" and rep.value("eeclb_angles_from_prediction") == "false"


def test_malformed_out_of_order_and_unpaired_inputs_get_diagnostics(harness: Any) -> None:
    dl, ul, _ = _pair(1)
    harness.dl_pub.publish(dl)
    harness.ul_pub.publish(ul)
    assert harness.spin_until(lambda: len(harness.tracks) == 1)
    # malformed: a field missing
    bad = PointCloud2()
    bad.header = dl.header
    bad.fields = [PointField(name="delay_s", offset=0, datatype=8, count=1)]
    harness.dl_pub.publish(bad)
    assert harness.spin_until(lambda: any("malformed" in r.message for r in harness.reports()))
    assert any(r.level == 2 and "PointCloud2 field" in r.message for r in harness.reports())
    # out of order: an older stamp than the processed one
    _, old_ul, _ = _pair(0)
    harness.ul_pub.publish(old_ul)
    assert harness.spin_until(lambda: any("before the last processed stamp" in r.message and r.value("rejected")
                                          == "backwards" for r in harness.reports()))
    # wrong topic: a DL path set on the UL topic
    dl3, ul3, _ = _pair(3)
    harness.ul_pub.publish(dl3)
    assert harness.spin_until(lambda: any("received on the UL topic" in r.message for r in harness.reports()))
    # unpaired: DL only; after pairing_timeout_s the track is published as the prediction
    dl2, _, _ = _pair(2)
    harness.dl_pub.publish(dl2)
    assert harness.spin_until(lambda: len(harness.tracks) == 2, timeout_s=5.0)
    assert stamp_from_ros(harness.tracks[-1].header.stamp) == 3 * PERIOD_NS
    assert len(harness.fixes) == 1
    assert harness.spin_until(lambda: any(r.value("skipped_reason") == "UL link missing (no pair after 0.3 s)"
                                          for r in harness.reports()))
    # still alive: the next good pair is processed
    harness.dl_pub.publish(dl3)
    harness.ul_pub.publish(ul3)
    assert harness.spin_until(lambda: len(harness.tracks) == 3 and len(harness.fixes) == 2)
    assert stamp_from_ros(harness.fixes[-1].header.stamp) == 4 * PERIOD_NS


def test_nan_paths_are_dropped_with_a_diagnostic(harness: Any) -> None:
    from v2x_msgs_py.types import Link, PathSet

    stamp = PERIOD_NS
    pos = np.array([1.6, -68.6, 1.5])
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp)
    ul_nan = PathSet(Link.UL, stamp, np.r_[ul.delay_s, np.nan], np.r_[ul.azimuth_rad, 0.0],
                     np.r_[ul.elevation_rad, 0.0], np.r_[ul.gain, 0.0])
    harness.dl_pub.publish(paths_to_ros(dl))
    harness.ul_pub.publish(paths_to_ros(ul_nan))
    assert harness.spin_until(lambda: len(harness.fixes) == 1 and len(harness.reports()) >= 1)
    rep = harness.reports()[-1]
    assert rep.value("dropped_nan_ul") == "1" and rep.level == 1 and "dropped NaN" in rep.message


@pytest.mark.parametrize(
    ("param", "field"),
    [
        (Parameter("identification", value="bogus"), "identification"),
        (Parameter("covariance_mode", value="per-exchange"), "covariance_mode"),
        (Parameter("rsu_position_m", Parameter.Type.DOUBLE_ARRAY, [0.0, 0.0]), "rsu_position_m"),
        (Parameter("prior_covariance_diag", Parameter.Type.DOUBLE_ARRAY, [1.0, -1.0, 1.0, 1.0]),
         "prior_covariance_diag"),
        (Parameter("fixed_covariance_m2", Parameter.Type.DOUBLE_ARRAY, [1.0, 0.0]), "fixed_covariance_m2"),
        (Parameter("gate_probability", value=0.2), "gate_probability"),
        (Parameter("init_max_std_m", value=-1.0), "init_max_std_m"),
        (Parameter("init_confirm_fixes", value=0), "init_confirm_fixes"),
        (Parameter("reinit_after_misses", value=-1), "reinit_after_misses"),
    ],
)
def test_bad_parameters_refuse_to_start(ros_context: Any, param: Parameter, field: str) -> None:
    with pytest.raises(TrackerError, match=field):
        TrackerNode(context=ros_context, parameter_overrides=[param])


def test_predictions_between_exchanges_use_the_node_clock(ros_context: Any) -> None:
    # Stamps near the node clock (wall time here), so that predictions are in the horizon.
    h = _Harness(ros_context, [Parameter("publish_predictions", value=True), Parameter("predict_step_s", value=0.02)])
    try:
        preds: list[Any] = []
        h.node.create_subscription(Odometry, "v2x/track_predicted", preds.append, qos.DATA)
        now = h.tracker.get_clock().now().nanoseconds
        pos = np.array([1.6, -30.0, 1.5])
        dl, ul = syn.path_sets(pos, CFG, stamp_ns=now)
        h.dl_pub.publish(paths_to_ros(dl))
        h.ul_pub.publish(paths_to_ros(ul))
        assert h.spin_until(lambda: len(h.tracks) == 1 and len(preds) >= 3)
        stamps = [stamp_from_ros(p.header.stamp) for p in preds]
        assert all(s > now for s in stamps) and stamps == sorted(stamps)
        # first-fix prior: the prediction starts at the fix with zero velocity
        np.testing.assert_allclose(track_from_ros(preds[0]).state[:2], pos[:2], atol=1e-6)
    finally:
        h.close()


def test_process_pair_in_process_equals_the_core_tracker(ros_context: Any) -> None:
    from v2x_msgs_py.conversions import paths_from_ros
    from v2x_tracker.core.tracker import Tracker, TrackerParams
    from v2x_tracker.errors import StampError

    node = TrackerNode(context=ros_context, parameter_overrides=[Parameter("identification", value="earliest")])
    try:
        core = Tracker(CFG, TrackerParams(prior="first-fix"))
        for k in range(3):
            dl_msg, ul_msg, _ = _pair(k)
            dl, ul = paths_from_ros(dl_msg), paths_from_ros(ul_msg)
            a = node.process_pair(dl, ul)
            b = core.step(dl.stamp_ns, dl, ul)
            assert a.track == b.track and a.fix == b.fix
        with pytest.raises(StampError):
            node.process_pair(dl, ul)
    finally:
        node.destroy_node()


def test_no_candidate_in_gate_is_diagnosed_and_the_prediction_published(ros_context: Any) -> None:
    # A confident prior 30 m away from the truth: nothing is in the gate.
    h = _Harness(ros_context, [
        Parameter("identification", value="gated"),
        Parameter("prior", value="parameters"),
        Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [1.6, -40.0, 0.0, 14.0]),
        Parameter("prior_covariance_diag", Parameter.Type.DOUBLE_ARRAY, [0.01, 0.01, 0.01, 0.01]),
    ])
    try:
        dl, ul, _ = _pair(0)
        h.dl_pub.publish(dl)
        h.ul_pub.publish(ul)
        assert h.spin_until(lambda: len(h.tracks) == 1 and len(h.reports()) >= 1)
        rep = h.reports()[-1]
        assert rep.value("updated") == "false" and rep.value("in_gate") == "false"
        assert rep.value("n_candidates") == "0" and "no pair in gate" in (rep.value("skipped_reason") or "")
        assert rep.level == 1 and len(h.fixes) == 0
        np.testing.assert_allclose(track_from_ros(h.tracks[-1]).state[:2], [1.6, -40.0])
    finally:
        h.close()


def test_endfire_fix_is_used_in_information_form_and_published_capped(ros_context: Any) -> None:
    # CRU at (1.6, -60, 1.5), 88.5 deg off boresight, the azimuth estimate on the endfire boundary
    # (the estimator's projection, pi/2 - 1.4e-6) and a prior on the array's axis (x = 0): the
    # angular derivatives at the prediction give no lateral information, R_k is singular; the node
    # updates (information form) and publishes a finite, capped fix covariance.
    from v2x_msgs_py.conversions import paths_from_ros
    from v2x_msgs_py.types import Link, PathSet
    from v2x_tracker.core import eeclb as E

    h = _Harness(ros_context, [
        Parameter("identification", value="gated"),
        Parameter("prior", value="parameters"),
        Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [0.0, -59.5, 0.0, 14.0]),
        Parameter("prior_covariance_diag", Parameter.Type.DOUBLE_ARRAY, [1.0, 1.0, 1.0, 1.0]),
    ])
    try:
        pos = np.array([1.6, -60.0, 1.5])
        dl, ul = syn.path_sets(pos, CFG, stamp_ns=PERIOD_NS, clock_bias_s=2e-7)
        ul = PathSet(Link.UL, PERIOD_NS, ul.delay_s, [np.pi / 2 - 1.4e-6], ul.elevation_rad, ul.gain)
        h.dl_pub.publish(paths_to_ros(dl))
        h.ul_pub.publish(paths_to_ros(ul))
        assert h.spin_until(lambda: len(h.tracks) == 1 and len(h.fixes) == 1 and len(h.reports()) >= 1)
        rep = h.reports()[-1]
        assert rep.value("updated") == "true" and rep.value("update_form") == "information"
        assert rep.value("nis_dof") == "1" and rep.value("eeclb_information_form") == "true"
        fix = fix_from_ros(h.fixes[-1])
        assert np.all(np.isfinite(fix.covariance_m2))
        np.testing.assert_allclose(np.linalg.eigvalsh(fix.covariance_m2)[1], E.SINGULAR_COVARIANCE_M2, rtol=1e-6)
        track = track_from_ros(h.tracks[-1])
        assert track.updated and abs(track.state[1] - pos[1]) < 0.1  # the range corrected y
        assert paths_from_ros(paths_to_ros(ul)).azimuth_rad[0] == ul.azimuth_rad[0]
    finally:
        h.close()


def test_lost_track_is_dropped_with_a_warning_and_initiated_again(ros_context: Any) -> None:
    # A confident prior 30 m off: no pair in the gate twice -> dropped (WARN naming the count);
    # then two observable, consistent fixes start the track again.
    h = _Harness(ros_context, [
        Parameter("identification", value="gated"),
        Parameter("covariance_mode", value="eeclb-nlos"),
        Parameter("prior", value="parameters"),
        Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [1.6, -40.0, 0.0, 14.0]),
        Parameter("prior_covariance_diag", Parameter.Type.DOUBLE_ARRAY, [0.01, 0.01, 0.01, 0.01]),
        Parameter("init_max_std_m", value=5.0),
        Parameter("init_confirm_fixes", value=2),
        Parameter("reinit_after_misses", value=2),
    ])
    try:
        for k in range(4):
            dl, ul, _ = _pair(k)
            h.dl_pub.publish(dl)
            h.ul_pub.publish(ul)
            assert h.spin_until(lambda k=k: len(h.reports()) >= k + 1)
        reps = h.reports()
        assert [r.value("consecutive_misses") for r in reps] == ["1", "2", "0", "0"]
        assert [r.value("reinitialised") for r in reps] == ["false", "true", "false", "false"]
        drop = reps[1]
        assert drop.level == 1 and "track lost" in drop.message and "after 2 consecutive exchanges" in drop.message
        assert reps[2].value("init_fixes") == "1" and "initialising: 1 of 2" in (reps[2].value("skipped_reason") or "")
        assert reps[3].value("update_form") == "first-fix" and reps[3].value("updated") == "true"
        assert h.spin_until(lambda: len(h.tracks) == 2)  # exchange 0 (prediction) and 3 (the new start)
        _, _, pos = _pair(3)
        track = track_from_ros(h.tracks[-1])
        # noise-free fixes; the zero-mean velocity prior pulls the start towards the first fix
        # by about R / (R + dt^2 V) of the 1.4 m step: within one std of the start covariance
        err = np.hypot(*(track.state[:2] - pos[:2]))
        assert track.stamp_ns == 4 * PERIOD_NS and err < np.sqrt(np.linalg.eigvalsh(track.covariance[:2, :2])[-1])
    finally:
        h.close()
