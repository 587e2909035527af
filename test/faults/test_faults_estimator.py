"""estimator_node under bad input (docs/reliability.md, "Fault matrix"): one running node, each
bad observation in turn; the node stays alive, the rejection names the field and the value,
and the next good observation is estimated."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator
from v2x_msgs_py.conversions import observation_to_ros, paths_from_ros, stamp_from_ros
from v2x_msgs_py.types import ChannelObservation, DiagnosticLevel, Link

from v2x_msgs_py import qos

SIM = RunSimulator(default_scene(), seed=1)


class Graph:
    """estimator_node (UL) on the wall clock, a CSI publisher, the paths and diagnostics."""

    def __init__(self, probe: Any) -> None:
        from sensor_msgs.msg import Image, PointCloud2
        from v2x_estimator.node import EstimatorNode

        self.probe = probe
        self.est = EstimatorNode(
            context=probe.context,
            cli_args=["--ros-args", "-r", "csi:=/faults/rsu/csi", "-r", "paths:=/faults/rsu/paths"],
        )
        probe.executor.add_node(self.est)
        self.pub = probe.node.create_publisher(Image, "/faults/rsu/csi", qos.DATA)
        self.paths = probe.listen(PointCloud2, "/faults/rsu/paths")
        self.k = 0
        assert probe.spin_until(lambda: self.pub.get_subscription_count() >= 1
                                and self.est._pub_paths.get_subscription_count() >= 1
                                and self.est._pub_diag.get_subscription_count() >= 1)

    def good(self) -> Any:
        """The next exchange's UL observation (stamps increase)."""
        obs = SIM.exchange(self.k).ul
        self.k += 1
        return obs

    def rejections(self) -> list[Any]:
        return [r for r in self.probe.reports("estimator") if r.value("rejected") is not None]


@pytest.fixture(scope="module")
def graph(probe: Any) -> Graph:
    g = Graph(probe)
    first = g.good()
    g.pub.publish(observation_to_ros(first))
    assert probe.spin_until(lambda: len(g.paths) == 1)
    return g


def _edit(obs: ChannelObservation, **fields: Any) -> Any:
    msg = observation_to_ros(obs)
    for k, v in fields.items():
        setattr(msg, k, v)
    return msg


def _data(obs: ChannelObservation, index: int, value: complex) -> Any:
    msg = observation_to_ros(obs)
    raw = np.frombuffer(bytes(msg.data), dtype="<c16").copy()
    raw[index] = value
    msg.data = raw.tobytes()
    return msg


def _stamped(obs: ChannelObservation, stamp_ns: int) -> Any:
    return observation_to_ros(ChannelObservation(obs.link, stamp_ns, obs.data))


def _future(g: Graph, obs: ChannelObservation) -> Any:
    return _stamped(obs, time.time_ns() + 1000 * 10**9)


def _duplicate(g: Graph, obs: ChannelObservation) -> Any:
    return _stamped(obs, stamp_from_ros(g.paths[-1].header.stamp))


def _backwards(g: Graph, obs: ChannelObservation) -> Any:
    return _stamped(obs, stamp_from_ros(g.paths[-1].header.stamp) - 250_000_000)


def _frame(obs: ChannelObservation) -> Any:
    msg = observation_to_ros(obs)
    msg.header.frame_id = "base_link"
    return msg


#: (case, make(graph, good observation) -> bad message, level, words the rejection must hold)
CASES: list[tuple[str, Callable[[Graph, ChannelObservation], Any], DiagnosticLevel, tuple[str, ...]]] = [
    ("encoding", lambda g, o: _edit(o, encoding="32FC2"), DiagnosticLevel.ERROR, ("encoding", "'32FC2'")),
    ("big-endian", lambda g, o: _edit(o, is_bigendian=1), DiagnosticLevel.ERROR, ("is_bigendian", "1")),
    ("step", lambda g, o: _edit(o, step=16 * 288 - 16), DiagnosticLevel.ERROR, ("step=4592",)),
    ("width-0", lambda g, o: _edit(o, width=0, step=0, data=b""), DiagnosticLevel.ERROR, ("width=0",)),
    ("height-not-multiple-of-n_z", lambda g, o: _edit(o, height=3, data=bytes(3 * 16 * 288)),
     DiagnosticLevel.ERROR, ("height=3", "n_z=2")),
    ("data-short", lambda g, o: _edit(o, data=bytes(observation_to_ros(o).data)[:-16]), DiagnosticLevel.ERROR,
     ("36848 bytes",)),
    ("nan", lambda g, o: _data(o, 5, complex(np.nan, 0.0)), DiagnosticLevel.ERROR, ("non-finite", "nan")),
    ("inf", lambda g, o: _data(o, 7, complex(0.0, np.inf)), DiagnosticLevel.ERROR, ("non-finite", "inf")),
    ("absurd-magnitude", lambda g, o: _data(o, 300, 1e300 + 0j), DiagnosticLevel.ERROR,
     ("magnitude 1e+300", "(1, 12)", "link-budget")),
    ("frame", lambda g, o: _frame(o), DiagnosticLevel.ERROR, ("frame_id='base_link'",)),
    ("other-link", lambda g, o: observation_to_ros(SIM.exchange(g.k).dl), DiagnosticLevel.ERROR, ("link='dl'",)),
    ("array-shape", lambda g, o: observation_to_ros(ChannelObservation(Link.UL, o.stamp_ns, np.ones((2, 5, 288)))),
     DiagnosticLevel.ERROR, ("shape", "(2, 5, 288)")),
    ("subcarriers", lambda g, o: observation_to_ros(ChannelObservation(Link.UL, o.stamp_ns, o.data[:, :, :100])),
     DiagnosticLevel.ERROR, ("100",)),
    ("future-stamp", _future, DiagnosticLevel.WARN, ("ahead of the node clock", "stamp_ns=")),
    ("duplicate-stamp", _duplicate, DiagnosticLevel.WARN, ("duplicates the last processed stamp",)),
    ("backwards-stamp", _backwards, DiagnosticLevel.WARN, ("0.25 s before the last processed stamp",)),
]


@pytest.mark.parametrize(("case", "make", "level", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_observation_is_named_and_the_next_good_one_is_estimated(
    graph: Graph, case: str, make: Callable[[Graph, ChannelObservation], Any], level: DiagnosticLevel,
    words: tuple[str, ...],
) -> None:
    probe = graph.probe
    n_rej, n_paths = len(graph.rejections()), len(graph.paths)
    good = graph.good()
    graph.pub.publish(make(graph, good))
    assert probe.spin_until(lambda: len(graph.rejections()) == n_rej + 1), case
    report = graph.rejections()[-1]
    assert report.level is level, (case, report)
    for w in words:
        assert w in report.message, (case, w, report.message)
    assert len(graph.paths) == n_paths  # nothing published for the bad input
    graph.pub.publish(observation_to_ros(good))
    assert probe.spin_until(lambda: len(graph.paths) == n_paths + 1), case
    out = paths_from_ros(graph.paths[-1])
    assert out.stamp_ns == good.stamp_ns and len(out) >= 1
    assert graph.est.n_rejected == len(graph.rejections())


def test_an_interrupt_inside_a_compiled_kernel_stops_the_node_and_an_error_does_not(
        graph: Graph, monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT that lands in a numba kernel reaches the node as a SystemError caused by the
    KeyboardInterrupt ("... returned a result with an exception set"): the node re-raises the
    interrupt (the run stops, as asked) instead of rejecting the observation; any other error
    stays one rejected observation."""

    def interrupted(*_: Any) -> Any:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as ki:
            raise SystemError("CPUDispatcher(<function _polish>) returned a result with an exception set") from ki

    def broken(*_: Any) -> Any:
        raise RuntimeError("kernel bug")

    obs = graph.good()
    monkeypatch.setattr(graph.est, "process", interrupted)
    with pytest.raises(KeyboardInterrupt):
        graph.est._estimate(obs, None, "test")
    monkeypatch.setattr(graph.est, "process", broken)
    graph.est._estimate(obs, None, "test")  # no raise: one rejected observation
