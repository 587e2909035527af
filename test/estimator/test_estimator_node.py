"""estimator_node through real topics in an executor: round trip and malformed input."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.errors import EstimatorError
from v2x_msgs_py.conversions import diagnostics_from_ros, observation_to_ros, paths_from_ros, stamp_from_ros
from v2x_msgs_py.types import DiagnosticLevel, Link, SystemConfig

from v2x_msgs_py import qos

CFG = SystemConfig()


def _spin_until(executor: Any, cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
        if cond():
            return True
    return cond()


@contextmanager
def _wired(ros_context: Any, side: str, *args: str) -> Iterator[tuple[Any, Any, Any, Any, list[Any], list[Any]]]:
    """An estimator_node on ``side``'s topics (/v2x/<side>/csi -> /v2x/<side>/paths; ``args``: more
    ROS arguments) and a probe publishing the CSI and collecting the paths and /diagnostics, matched;
    yields (node, probe, csi publisher, executor, paths, diagnostics)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image, PointCloud2
    from v2x_estimator.node import EstimatorNode

    node = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "-r", f"csi:=/v2x/{side}/csi", "-r", f"paths:=/v2x/{side}/paths", *args])
    probe = Node(f"estimator_probe_{side}", context=ros_context)
    got_paths: list[Any] = []
    got_diag: list[Any] = []
    pub = probe.create_publisher(Image, f"/v2x/{side}/csi", qos.DATA)
    probe.create_subscription(PointCloud2, f"/v2x/{side}/paths", got_paths.append, qos.DATA)
    probe.create_subscription(DiagnosticArray, "/diagnostics", got_diag.append, qos.DATA)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        assert _spin_until(executor, lambda: pub.get_subscription_count() >= 1
                           and node._pub_paths.get_subscription_count() >= 1
                           and node._pub_diag.get_subscription_count() >= 1)
        yield node, probe, pub, executor, got_paths, got_diag
    finally:
        executor.shutdown()
        probe.destroy_node()
        node.destroy_node()


@pytest.fixture
def graph(ros_context: Any) -> Any:
    with _wired(ros_context, "rsu", "-p", "link:=ul") as (node, _probe, pub, executor, got_paths, got_diag):
        yield node, pub, executor, got_paths, got_diag


def _diag_reports(got_diag: list[Any]) -> list[Any]:
    return [r for msg in got_diag for r in diagnostics_from_ros(msg)[1] if r.name.startswith("estimator")]


def test_node_round_trips_an_observation_and_survives_malformed_input(graph: Any) -> None:
    _node, pub, executor, got_paths, got_diag = graph
    rng = np.random.default_rng(1)
    scene = scenarios.scene(CFG, 30.0, ("los", "ground"), stamp_ns=1_700_000_000_123_456_789)
    obs = scenarios.observe(CFG, scene.ul, rng)

    pub.publish(observation_to_ros(obs))
    assert _spin_until(executor, lambda: len(got_paths) == 1)
    msg = got_paths[0]
    assert stamp_from_ros(msg.header.stamp) == obs.stamp_ns
    paths = paths_from_ros(msg)
    expected = ChannelEstimator(CFG).estimate(obs).paths  # the node's first exchange is a cold start
    assert paths == expected
    assert len(paths) == 2
    assert _spin_until(executor, lambda: len(_diag_reports(got_diag)) == 1)
    ok = _diag_reports(got_diag)[0]
    assert ok.level is DiagnosticLevel.OK
    assert ok.value("model_order") == "2" and float(ok.value("latency_ms") or "nan") > 0
    assert float(ok.value("cost_sigma2") or "nan") > 0 and int(ok.value("n_iterations") or "0") >= 1
    assert ok.value("start") == "cold" and ok.value("start_reason") == "first exchange of the sequence"

    bad_encoding = observation_to_ros(obs)
    bad_encoding.encoding = "32FC2"
    bad_step = observation_to_ros(obs)
    bad_step.step = bad_step.step - 16
    nan_data = observation_to_ros(obs)
    raw = bytearray(nan_data.data)
    raw[0:8] = np.array([np.nan]).tobytes()
    nan_data.data = bytes(raw)
    wrong_frame = observation_to_ros(obs)
    wrong_frame.header.frame_id = "base_link"
    dl_obs = scenarios.observe(CFG, scene.dl, rng)
    other_link = observation_to_ros(dl_obs)
    cases = [
        (bad_encoding, "encoding"),
        (bad_step, "step"),
        (nan_data, "Image.data"),
        (wrong_frame, "frame_id"),
        (other_link, "link"),
    ]
    for i, (bad, field) in enumerate(cases):
        pub.publish(bad)
        assert _spin_until(executor, lambda i=i: len(_diag_reports(got_diag)) == 2 + i), field
        report = _diag_reports(got_diag)[-1]
        assert report.level is DiagnosticLevel.ERROR, field
        assert field in report.message, (field, report.message)
    # Nothing was published for the bad inputs, and the node keeps serving.
    executor.spin_once(timeout_sec=0.1)
    assert len(got_paths) == 1
    later = scenarios.observe(CFG, scenarios.scene(CFG, 28.6, ("los", "ground"), stamp_ns=obs.stamp_ns + 10**8).ul, rng)
    pub.publish(observation_to_ros(later))
    assert _spin_until(executor, lambda: len(got_paths) == 2)
    second = paths_from_ros(got_paths[1])
    assert second.stamp_ns == later.stamp_ns and len(second) == 2
    assert _spin_until(executor, lambda: len(_diag_reports(got_diag)) == 2 + len(cases))
    last = _diag_reports(got_diag)[-1]
    assert last.value("warm_started") == "true"
    assert last.value("start") == "warm" and last.value("start_reason") == "warm fit passed"


def test_process_uses_warm_starts_and_rejects_the_other_link(ros_context: Any) -> None:
    from v2x_estimator.node import EstimatorNode

    node = EstimatorNode(context=ros_context, parameter_overrides=_overrides(link="dl"))
    try:
        rng = np.random.default_rng(3)
        results = []
        for k, d in enumerate((30.0, 28.6, 27.2)):
            s = scenarios.scene(CFG, d, ("los",), stamp_ns=k * 10**8)
            results.append(node.process(scenarios.observe(CFG, s.dl, rng)))
        assert [r.warm_started for r in results] == [False, True, True]
        assert all(r.model_order == 1 and r.paths.link is Link.DL for r in results)
        s = scenarios.scene(CFG, 30.0, ("los",), stamp_ns=10**9)
        with pytest.raises(EstimatorError, match="link"):
            node.process(scenarios.observe(CFG, s.ul, rng))
    finally:
        node.destroy_node()


def _overrides(**values: Any) -> list[Any]:
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("link", "both"),
        ("mode", "music"),
        ("glrt_threshold", -5.0),
        ("max_paths", 0),
        ("n_subcarriers", 2),
        ("rsu_rpy_rad", [0.0, 0.0]),
        ("glrt_threshold", "20"),
    ],
)
def test_bad_parameter_refuses_to_start_naming_it(ros_context: Any, name: str, value: Any) -> None:
    from v2x_estimator.node import EstimatorNode

    with pytest.raises(EstimatorError, match=name):
        EstimatorNode(context=ros_context, parameter_overrides=_overrides(**{name: value}))


def test_an_integer_for_a_float_parameter_is_that_float(ros_context: Any) -> None:
    from v2x_estimator.node import EstimatorNode

    node = EstimatorNode(context=ros_context, parameter_overrides=_overrides(glrt_threshold=20))
    try:
        assert node.params.glrt_threshold == 20.0 and isinstance(node.params.glrt_threshold, float)
        assert node.get_parameter("glrt_threshold").value == 20.0
    finally:
        node.destroy_node()


def test_dl_node_pairs_its_observations_with_the_ul_paths(ros_context: Any) -> None:
    """estimator_node for the DL with joint_dl: an observation waits for the UL paths of its stamp
    (either order of arrival) and is then estimated jointly, exactly as the core does; without
    them it is estimated alone after ul_paths_timeout_s; a DL path set on ul_paths is refused
    with a diagnostic; every report says how the exchange was paired."""
    from sensor_msgs.msg import PointCloud2
    from v2x_estimator.core.warm import SequentialEstimator
    from v2x_msgs_py.conversions import paths_to_ros

    joint_args = ("-r", "ul_paths:=/v2x/rsu/paths", "-p", "link:=dl", "-p", "joint_dl:=true",
                  "-p", "ul_paths_timeout_s:=0.3")
    with _wired(ros_context, "cru", *joint_args) as (_node, probe, pub, executor, got_paths, got_diag):
        pub_ul = probe.create_publisher(PointCloud2, "/v2x/rsu/paths", qos.DATA)
        assert _spin_until(executor, lambda: pub_ul.get_subscription_count() >= 1)
        rng = np.random.default_rng(3)
        t0 = 1_700_000_000_000_000_000
        scenes = [scenarios.scene(CFG, 60.0 - 1.4 * k, ("los", "ground"), clock_bias_s=1e-7, stamp_ns=t0 + k * 10**8)
                  for k in range(3)]
        obs = [scenarios.observe(CFG, s.dl, rng) for s in scenes]
        reference = SequentialEstimator(ChannelEstimator(CFG, EstimatorParams(joint_dl=True)))
        expected = [reference.process(obs[0], scenes[0].ul), reference.process(obs[1], scenes[1].ul),
                    reference.process(obs[2])]
        # exchange 0: the observation first, then its UL paths
        pub.publish(observation_to_ros(obs[0]))
        executor.spin_once(timeout_sec=0.1)
        assert not got_paths
        pub_ul.publish(paths_to_ros(scenes[0].ul))
        assert _spin_until(executor, lambda: len(got_paths) == 1)
        # exchange 1: the UL paths first; a DL path set on the UL topic is refused
        pub_ul.publish(paths_to_ros(scenes[1].dl))
        pub_ul.publish(paths_to_ros(scenes[1].ul))
        executor.spin_once(timeout_sec=0.1)
        pub.publish(observation_to_ros(obs[1]))
        assert _spin_until(executor, lambda: len(got_paths) == 2)
        # exchange 2: no UL paths: estimated alone after the timeout
        pub.publish(observation_to_ros(obs[2]))
        assert _spin_until(executor, lambda: len(got_paths) == 3, timeout_s=10.0)
        got = [paths_from_ros(m) for m in got_paths]
        assert got == [e.paths for e in expected]
        assert expected[0].joint and expected[1].joint and not expected[2].joint
        assert _spin_until(executor, lambda: len(_diag_reports(got_diag)) >= 4)
        reports = _diag_reports(got_diag)
        refused = [r for r in reports if r.value("rejected") is not None]
        assert len(refused) == 1 and refused[0].level is DiagnosticLevel.ERROR
        assert "DL path set" in refused[0].message and "ul_paths" in refused[0].message, refused[0].message
        assert refused[0].value("stamp_ns") == str(scenes[1].dl.stamp_ns) and refused[0].value("rejected") == "invalid"
        done = [r for r in reports if r.value("ul_paths") is not None]
        assert [r.value("ul_paths") for r in done][:2] == ["paired", "paired"]
        assert (done[2].value("ul_paths") or "").startswith("timeout") and done[2].value("joint") == "false"
        assert done[0].value("joint") == "true" and (done[0].value("joint_reason") or "").startswith("joint kept")
