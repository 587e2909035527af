"""The time policy on simulated time (docs/reliability.md, "Time policy"): estimator_node and
tracker_node with use_sim_time and a /clock of this test. A stamp far ahead of /clock is
rejected and never becomes the reference; the tracker's age_ms is small and non-negative in
simulated time; a /clock jump backwards (a bag played again) resets both nodes' sequence state
with an INFO, after which the older stamps are processed (the estimator from a new sequence)."""

from __future__ import annotations

from typing import Any

import pytest
from rclpy.parameter import Parameter
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator
from v2x_msgs_py.conversions import observation_to_ros, paths_to_ros, stamp_to_ros
from v2x_msgs_py.types import ChannelObservation, PathSet

from v2x_msgs_py import qos

SIM = RunSimulator(default_scene(), seed=4)
T0_NS = 100 * 10**9
PERIOD_NS = 100_000_000


def _restamp(p: PathSet, stamp_ns: int) -> Any:
    return paths_to_ros(PathSet(p.link, stamp_ns, p.delay_s, p.azimuth_rad, p.elevation_rad, p.gain))


class Graph:
    def __init__(self, probe: Any) -> None:
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Image, PointCloud2
        from v2x_estimator.node import EstimatorNode
        from v2x_tracker.node import TrackerNode

        self.probe = probe
        sim_time = [Parameter("use_sim_time", value=True)]
        ns = "/faults_time"
        self.est = EstimatorNode(context=probe.context, parameter_overrides=sim_time,
                                 cli_args=["--ros-args", "-r", f"csi:={ns}/csi", "-r", f"paths:={ns}/paths"])
        self.trk = TrackerNode(
            context=probe.context,
            parameter_overrides=[*sim_time, Parameter("prior", value="parameters"),
                                 Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [1.6, -70.0, 0.0, 14.0])],
            cli_args=["--ros-args", "-r", f"v2x/cru/paths:={ns}/dl", "-r", f"v2x/rsu/paths:={ns}/ul",
                      "-r", f"v2x/track:={ns}/track", "-r", f"v2x/fix:={ns}/fix"],
        )  # fmt: skip
        for n in (self.est, self.trk):
            probe.executor.add_node(n)
        self.clock = probe.node.create_publisher(Clock, "/clock", qos.CLOCK)
        self.csi = probe.node.create_publisher(Image, f"{ns}/csi", qos.DATA)
        self.dl = probe.node.create_publisher(PointCloud2, f"{ns}/dl", qos.DATA)
        self.ul = probe.node.create_publisher(PointCloud2, f"{ns}/ul", qos.DATA)
        self.paths = probe.listen(PointCloud2, f"{ns}/paths")
        assert probe.spin_until(lambda: self.csi.get_subscription_count() >= 1 and self.dl.get_subscription_count()
                                >= 1 and self.ul.get_subscription_count() >= 1
                                and self.clock.get_subscription_count() >= 2)  # fmt: skip

    def set_clock(self, stamp_ns: int) -> None:
        from rosgraph_msgs.msg import Clock

        self.clock.publish(Clock(clock=stamp_to_ros(stamp_ns)))
        assert self.probe.spin_until(lambda: all(n.get_clock().now().nanoseconds == stamp_ns
                                                 for n in (self.est, self.trk)))  # fmt: skip

    def exchange(self, k: int, stamp_ns: int) -> None:
        """/clock = stamp, then exchange k's UL CSI and both path sets at that stamp."""
        ex = SIM.exchange(k)
        self.set_clock(stamp_ns)
        self.csi.publish(observation_to_ros(ChannelObservation(ex.ul.link, stamp_ns, ex.ul.data)))
        self.dl.publish(_restamp(ex.dl_paths, stamp_ns))
        self.ul.publish(_restamp(ex.ul_paths, stamp_ns))

    def est_reports(self) -> list[Any]:
        return [r for r in self.probe.reports("estimator") if r.value("stamp_ns") is not None]

    def trk_done(self) -> list[Any]:
        return [r for r in self.probe.reports("tracker") if r.value("updated") is not None]

    def wait_for(self, stamp_ns: int) -> tuple[Any, Any]:
        s = str(stamp_ns)
        assert self.probe.spin_until(
            lambda: any(r.value("stamp_ns") == s and r.value("model_order") for r in self.est_reports())
            and any(r.value("stamp_ns") == s for r in self.trk_done())
        ), stamp_ns
        est = next(r for r in reversed(self.est_reports()) if r.value("stamp_ns") == s)
        trk = next(r for r in reversed(self.trk_done()) if r.value("stamp_ns") == s)
        return est, trk


def _in_sequence(report: Any, *, first: bool) -> None:
    """The estimator's core saw the exchange as the first of a sequence, or as the next one
    (its warm/cold choice on the data itself is the estimator's business: docs/estimator.md)."""
    reason = report.value("start_reason") or ""
    if first:
        assert reason == "first exchange of the sequence", reason
    else:
        assert "stamp" not in reason and "restarted" not in reason, reason


@pytest.fixture(scope="module")
def graph(probe: Any) -> Graph:
    return Graph(probe)


def test_simulated_time_future_stamps_age_and_clock_jumps(graph: Graph, capfd: pytest.CaptureFixture[str]) -> None:
    # three exchanges on simulated time: warm after the first, age_ms = /clock - stamp = 0
    for k in range(3):
        graph.exchange(k, T0_NS + k * PERIOD_NS)
        est, trk = graph.wait_for(T0_NS + k * PERIOD_NS)
        _in_sequence(est, first=k == 0)
        assert 0.0 <= float(trk.value("age_ms") or "nan") < 1000.0, trk.value("age_ms")
    last = T0_NS + 2 * PERIOD_NS
    # a stamp 1000 s ahead of /clock on both links: rejected, never the reference
    ex = SIM.exchange(3)
    future = last + 1000 * 10**9
    n_rej = len([r for r in graph.probe.reports("") if r.value("rejected") == "future"])
    graph.csi.publish(observation_to_ros(ChannelObservation(ex.ul.link, future, ex.ul.data)))
    graph.dl.publish(_restamp(ex.dl_paths, future))
    assert graph.probe.spin_until(
        lambda: len([r for r in graph.probe.reports("") if r.value("rejected") == "future"]) == n_rej + 2
    )
    msgs = [r.message for r in graph.probe.reports("") if r.value("rejected") == "future"][-2:]
    assert all(f"stamp_ns={future}" in m and f"node clock ({last} ns" in m for m in msgs), msgs
    assert graph.est.gate.reference_ns == last and graph.trk.gate.reference_ns == last
    graph.exchange(3, last + PERIOD_NS)  # the next good exchange is processed by both
    est, _ = graph.wait_for(last + PERIOD_NS)
    _in_sequence(est, first=False)  # the rejected stamp did not restart the estimator's sequence
    assert graph.est.sequence.restarts == 0
    # /clock jumps back 50 s: both nodes reset (INFO), the older stamps are processed, cold
    capfd.readouterr()
    back = T0_NS - 50 * 10**9
    graph.exchange(4, back)
    est, trk = graph.wait_for(back)
    _in_sequence(est, first=True)  # a new sequence: not "before the previous"
    assert graph.est.gate.reference_ns == back and graph.trk.gate.reference_ns == back
    err = capfd.readouterr().err
    assert "[INFO]" in err and "clock jumped back by 50.3 s" in err, err
    assert err.count("sequence state reset") >= 1 and "track and pending exchanges dropped" in err, err
