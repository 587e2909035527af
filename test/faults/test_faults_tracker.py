"""tracker_node under bad input (docs/reliability.md, "Fault matrix"): one running node, each bad
path set in turn; the node stays alive, the rejection names the field, the index and the value,
and the next good exchange is processed. Also: 1000 paths cost no executor time, and a source
that starts again (older, increasing stamps) resynchronises the node instead of stalling it."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from rclpy.parameter import Parameter
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator
from v2x_msgs_py.conversions import paths_to_ros
from v2x_msgs_py.types import DiagnosticLevel, Link, PathSet

from v2x_msgs_py import qos

SIM = RunSimulator(default_scene(), seed=1, start_stamp_ns=10**9)
DL, UL = "/faults/cru/paths", "/faults/rsu/paths"


class Graph:
    """tracker_node (study-like prior at the true start, wall clock) fed with true path sets."""

    def __init__(self, probe: Any) -> None:
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud2
        from v2x_tracker.node import TrackerNode

        self.probe = probe
        overrides = [
            Parameter("prior", value="parameters"),
            Parameter("prior_mean", Parameter.Type.DOUBLE_ARRAY, [1.6, -70.0, 0.0, 14.0]),
            Parameter("pairing_timeout_s", value=30.0),  # no exchange of this test waits for its pair
        ]
        remaps = ["--ros-args", "-r", f"v2x/cru/paths:={DL}", "-r", f"v2x/rsu/paths:={UL}",
                  "-r", "v2x/track:=/faults/track", "-r", "v2x/fix:=/faults/fix"]  # fmt: skip
        self.trk = TrackerNode(context=probe.context, cli_args=remaps, parameter_overrides=overrides)
        probe.executor.add_node(self.trk)
        self.dl_pub = probe.node.create_publisher(PointCloud2, DL, qos.DATA)
        self.ul_pub = probe.node.create_publisher(PointCloud2, UL, qos.DATA)
        self.tracks = probe.listen(Odometry, "/faults/track")
        self.k = 0
        assert probe.spin_until(lambda: self.dl_pub.get_subscription_count() >= 1
                                and self.ul_pub.get_subscription_count() >= 1
                                and self.trk._diag_pub.get_subscription_count() >= 1
                                and self.trk._track_pub.get_subscription_count() >= 1)

    def good(self) -> tuple[PathSet, PathSet]:
        ex = SIM.exchange(self.k)
        self.k += 1
        return ex.dl_paths, ex.ul_paths

    def send(self, dl: PathSet, ul: PathSet) -> None:
        self.dl_pub.publish(paths_to_ros(dl))
        self.ul_pub.publish(paths_to_ros(ul))

    def processed(self) -> list[Any]:
        return [r for r in self.probe.reports("tracker") if r.value("updated") is not None]

    def rejections(self) -> list[Any]:
        return [r for r in self.probe.reports("tracker") if r.value("rejected") is not None]


@pytest.fixture(scope="module")
def graph(probe: Any) -> Graph:
    g = Graph(probe)
    g.send(*g.good())
    assert probe.spin_until(lambda: len(g.processed()) == 1)
    return g


def _with(p: PathSet, i: int, **values: float) -> Any:
    arrays = {"delay_s": p.delay_s.copy(), "azimuth_rad": p.azimuth_rad.copy(), "elevation_rad": p.elevation_rad.copy(),
              "gain": p.gain.copy()}  # fmt: skip
    for k, v in values.items():
        arrays[k][i] = v
    return paths_to_ros(PathSet(p.link, p.stamp_ns, **arrays))


def _many(p: PathSet, n: int) -> Any:
    idx = np.arange(n) % len(p)
    return paths_to_ros(p.subset(idx))


def _drop_field(p: PathSet) -> Any:
    msg = paths_to_ros(p)
    msg.fields = [f for f in msg.fields if f.name != "gain_im"]
    return msg


def _datatype(p: PathSet) -> Any:
    msg = paths_to_ros(p)
    msg.fields[0].datatype = 7  # FLOAT32
    return msg


def _row_step(p: PathSet) -> Any:
    msg = paths_to_ros(p)
    msg.row_step = msg.row_step + 8
    return msg


def _frame(p: PathSet) -> Any:
    msg = paths_to_ros(p)
    msg.header.frame_id = "laser"
    return msg


def _restamp(p: PathSet, stamp_ns: int) -> Any:
    return paths_to_ros(PathSet(p.link, stamp_ns, p.delay_s, p.azimuth_rad, p.elevation_rad, p.gain))


def _last(g: Graph) -> int:
    return int(g.trk.gate.reference_ns or 0)


#: (case, topic, make(graph, good DL, good UL) -> bad message, level, words of the rejection)
Maker = Callable[[Graph, PathSet, PathSet], Any]
CASES: list[tuple[str, str, Maker, DiagnosticLevel, tuple[str, ...]]] = [
    ("delay-negative", UL, lambda g, d, u: _with(u, 0, delay_s=-1.0), DiagnosticLevel.ERROR, ("delay_s[0]=-1.0",)),
    ("delay-huge", DL, lambda g, d, u: _with(d, 1, delay_s=1e300), DiagnosticLevel.ERROR, ("delay_s[1]=1e+300",)),
    ("azimuth", UL, lambda g, d, u: _with(u, 2, azimuth_rad=10.0), DiagnosticLevel.ERROR,
     ("azimuth_rad[2]=10.0", "[-pi, pi]")),
    ("elevation", UL, lambda g, d, u: _with(u, 0, elevation_rad=10.0), DiagnosticLevel.ERROR,
     ("elevation_rad[0]=10.0",)),
    ("gain-huge", UL, lambda g, d, u: _with(u, 1, gain=1e300), DiagnosticLevel.ERROR,
     ("gain[1]", "magnitude 1e+300", "link-budget")),
    ("gain-overflow", DL, lambda g, d, u: _with(d, 0, gain=complex(1.5e308, 1.5e308)), DiagnosticLevel.ERROR,
     ("gain[0]", "magnitude inf")),
    ("1000-paths", UL, lambda g, d, u: _many(u, 1000), DiagnosticLevel.ERROR, ("1000 paths", "max_paths=32")),
    ("missing-field", DL, lambda g, d, u: _drop_field(d), DiagnosticLevel.ERROR, ("lacks 'gain_im'",)),
    ("datatype", UL, lambda g, d, u: _datatype(u), DiagnosticLevel.ERROR, ("'delay_s'", "datatype=7")),
    ("row-step", UL, lambda g, d, u: _row_step(u), DiagnosticLevel.ERROR, ("row_step",)),
    ("frame", DL, lambda g, d, u: _frame(d), DiagnosticLevel.ERROR, ("frame_id='laser'",)),
    ("wrong-topic", UL, lambda g, d, u: paths_to_ros(d), DiagnosticLevel.ERROR, ("received on the UL topic",)),
    ("future-dl", DL, lambda g, d, u: _restamp(d, time.time_ns() + 1000 * 10**9), DiagnosticLevel.WARN,
     ("ahead of the node clock",)),
    ("future-ul", UL, lambda g, d, u: _restamp(u, time.time_ns() + 5000 * 10**9), DiagnosticLevel.WARN,
     ("ahead of the node clock",)),
    ("duplicate-stamp", DL, lambda g, d, u: _restamp(d, _last(g)), DiagnosticLevel.WARN,
     ("duplicates the last processed stamp",)),
    ("backwards-stamp", UL, lambda g, d, u: _restamp(u, _last(g) - 200_000_000), DiagnosticLevel.WARN,
     ("0.2 s before the last processed stamp",)),
]


@pytest.mark.parametrize(("case", "topic", "make", "level", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_path_set_is_named_and_the_next_exchange_is_processed(
    graph: Graph, case: str, topic: str, make: Maker, level: DiagnosticLevel, words: tuple[str, ...]
) -> None:
    probe = graph.probe
    n_rej, n_done = len(graph.rejections()), len(graph.processed())
    dl, ul = graph.good()
    t0 = time.perf_counter()
    (graph.dl_pub if topic == DL else graph.ul_pub).publish(make(graph, dl, ul))
    assert probe.spin_until(lambda: len(graph.rejections()) == n_rej + 1), case
    report = graph.rejections()[-1]
    assert report.level is level, (case, report)
    for w in words:
        assert w in report.message, (case, w, report.message)
    if case == "1000-paths":
        assert time.perf_counter() - t0 < 2.0  # refused before any work (the issue measured 2.4 s of tracking)
    graph.send(dl, ul)
    assert probe.spin_until(lambda: len(graph.processed()) == n_done + 1), case
    assert graph.processed()[-1].value("stamp_ns") == str(dl.stamp_ns)
    assert graph.trk.n_rejected == len(graph.rejections())


def test_nan_paths_are_dropped_with_a_diagnostic_and_the_exchange_processed(graph: Graph) -> None:
    n_done = len(graph.processed())
    dl, ul = graph.good()
    bad = ul.delay_s.copy()
    bad[1] = np.nan
    graph.send(dl, PathSet(Link.UL, ul.stamp_ns, bad, ul.azimuth_rad, ul.elevation_rad, ul.gain))
    assert graph.probe.spin_until(lambda: len(graph.processed()) == n_done + 1)
    rep = graph.processed()[-1]
    assert rep.value("dropped_nan_ul") == "1" and "dropped NaN paths: DL 0, UL 1" in rep.message


def test_a_source_that_starts_again_resynchronises_the_node(graph: Graph) -> None:
    """Exchanges 0, 1, 2 again after later ones (a bag replayed without /clock): the first
    resync_after - 1 = 2 are rejected as backwards, the third resets the sequence (INFO) and is
    processed, and so is everything after it: no stall."""
    probe = graph.probe
    for _ in range(3):
        graph.send(*graph.good())
    last = str(SIM.stamp_ns(graph.k - 1))
    assert probe.spin_until(lambda: bool(graph.processed()) and graph.processed()[-1].value("stamp_ns") == last)
    n_rej, n_done = len(graph.rejections()), len(graph.processed())
    for k in range(4):
        ex = SIM.exchange(k)
        graph.send(ex.dl_paths, ex.ul_paths)
    assert probe.spin_until(lambda: len(graph.processed()) == n_done + 2)
    assert len(graph.rejections()) == n_rej + 4  # both halves of exchanges 0 and 1
    assert [r.value("rejected") for r in graph.rejections()[-4:]] == ["backwards"] * 4
    assert [r.value("stamp_ns") for r in graph.processed()[-2:]] == [str(SIM.stamp_ns(2)), str(SIM.stamp_ns(3))]
    assert graph.trk.gate.reference_ns == SIM.stamp_ns(3)

