"""channel_sim_node in an executor: N exchanges of both links and the truth with equal stamps,
decoded by v2x_msgs_py.conversions and bit-identical to the batch RunSimulator; bad
parameters make the node refuse to start, naming the parameter."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest


def _spin_until(executor: Any, cond: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.02)
    return bool(cond())


def test_node_publishes_exchanges_with_equal_stamps(ros_context: Any) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import RunSimulator
    from v2x_channel_sim.node import ChannelSimNode
    from visualization_msgs.msg import MarkerArray

    from v2x_msgs_py import conversions, qos

    n_wanted = 5
    sim_node = ChannelSimNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("seed", value=4),
            Parameter("use_sim_clock", value=True),
            Parameter("rate_factor", value=20.0),
            Parameter("start_delay_s", value=0.0),
            Parameter("max_exchanges", value=n_wanted),
        ],
    )
    probe = Node("probe", context=ros_context)
    got: dict[str, list[Any]] = {"ul": [], "dl": [], "truth": [], "scene": [], "diag": [], "clock": []}
    probe.create_subscription(Image, "v2x/rsu/csi", got["ul"].append, qos.DATA)
    probe.create_subscription(Image, "v2x/cru/csi", got["dl"].append, qos.DATA)
    probe.create_subscription(Odometry, "v2x/truth", got["truth"].append, qos.DATA)
    probe.create_subscription(MarkerArray, "v2x/scene", got["scene"].append, qos.LATCHED)
    probe.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, qos.DATA)
    probe.create_subscription(Clock, "/clock", got["clock"].append, qos.CLOCK)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sim_node)
    executor.add_node(probe)
    try:
        # the node waits start_delay_s = 0 but the data publishers must be matched first:
        # the harness checks matching, and reliable KEEP_LAST(200) history covers the rest
        assert _spin_until(executor, lambda: sim_node._pub_ul.get_subscription_count() > 0, 10.0)
        assert _spin_until(executor, lambda: len(got["truth"]) >= n_wanted and len(got["ul"]) >= n_wanted
                           and len(got["dl"]) >= n_wanted, 20.0)  # fmt: skip
        assert _spin_until(executor, lambda: sim_node.finished, 5.0)
        assert _spin_until(executor, lambda: len(got["scene"]) == 1, 5.0)
        _spin_until(executor, lambda: False, 0.3)  # nothing more may come
    finally:
        executor.shutdown()
        sim_node.destroy_node()
        probe.destroy_node()

    assert sim_node.published == n_wanted
    assert len(got["ul"]) == len(got["dl"]) == len(got["truth"]) == n_wanted
    batch = RunSimulator(default_scene(), seed=4, start_stamp_ns=1_000_000_000)
    for k in range(n_wanted):
        ul = conversions.observation_from_ros(got["ul"][k], n_z=2, exchange_index=k)
        dl = conversions.observation_from_ros(got["dl"][k], exchange_index=k)
        truth = conversions.truth_from_ros(got["truth"][k], exchange_index=k)
        assert ul.stamp_ns == dl.stamp_ns == truth.stamp_ns == 1_000_000_000 + k * 100_000_000
        ex = batch.exchange(k)
        assert ul == ex.ul and dl == ex.dl  # bit-identical to the batch run
        assert truth.position_m.tolist() == ex.truth.position_m.tolist()
    clock_ns = [conversions.stamp_from_ros(c.clock) for c in got["clock"]]
    assert clock_ns == sorted(clock_ns) and clock_ns[-1] == 1_000_000_000 + (n_wanted - 1) * 100_000_000
    markers = conversions.scene_from_ros(got["scene"][0])
    assert markers.centres_m.shape == (4, 3)
    stamp, reports = conversions.diagnostics_from_ros(got["diag"][-1])
    assert stamp == 1_000_000_000 + (n_wanted - 1) * 100_000_000
    assert reports[0].value("exchange_index") == str(n_wanted - 1) and reports[0].value("n_paths") == "6"  # y = -64.4 m


BAD_PARAMS = [
    ("rate_hz", -1.0),
    ("rate_hz", 0.0),
    ("rate_factor", 0.0),
    ("seed", -3),
    ("max_order", 9),
    ("max_exchanges", -1),
    ("start_delay_s", -0.5),
    ("rate_hz", "20"),  # a string where a float is declared (an int is taken as that float)
    ("scene_file", "/nonexistent/scene.yaml"),
    ("clock_bias_std_s", -1e-9),
]


@pytest.mark.parametrize(("name", "value"), BAD_PARAMS, ids=[f"{n}={v!r}" for n, v in BAD_PARAMS])
def test_bad_parameter_refuses_to_start(ros_context: Any, name: str, value: Any) -> None:
    from rclpy.parameter import Parameter
    from v2x_channel_sim.errors import ParameterError
    from v2x_channel_sim.node import ChannelSimNode

    with pytest.raises(ParameterError, match=name):
        ChannelSimNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


def test_bad_scene_file_names_the_key(ros_context: Any, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter
    from v2x_channel_sim.errors import ParameterError
    from v2x_channel_sim.node import ChannelSimNode

    src = Path(__file__).resolve().parents[2] / "config" / "scenes" / "intersection.yaml"
    bad = tmp_path / "bad.yaml"
    bad.write_text(src.read_text().replace("n_z: 2", "n_z: 0"))
    with pytest.raises(ParameterError, match=r"scene_file=.*rsu\.array\.n_z=0"):
        ChannelSimNode(context=ros_context, parameter_overrides=[Parameter("scene_file", value=str(bad))])


def test_parameter_file_is_accepted(ros_context: Any) -> None:
    from v2x_channel_sim.node import ChannelSimNode

    params = Path(__file__).resolve().parents[2] / "config" / "intersection.yaml"
    node = ChannelSimNode(context=ros_context, cli_args=["--ros-args", "--params-file", str(params)])
    try:
        assert node.get_parameter("rate_hz").value == 10.0
        assert node.get_parameter("clock_bias_std_s").value == 1e-7
        assert not node.finished
    finally:
        node.destroy_node()


def test_main_refuses_to_start_with_exit_code() -> None:
    import os
    import subprocess
    import sys

    code = "import sys; from v2x_channel_sim.node import main; sys.exit(main())"
    res = subprocess.run(
        [sys.executable, "-c", code, "--ros-args", "-p", "rate_hz:=-2.0"],
        capture_output=True, text=True, timeout=60, check=False, env=dict(os.environ),
    )  # fmt: skip
    assert res.returncode == 2
    assert "rate_hz" in res.stderr + res.stdout


def test_loop_continues_stamps_with_a_new_seed(ros_context: Any, tmp_path: Path) -> None:
    import yaml
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image
    from v2x_channel_sim.core.scene import load_scene
    from v2x_channel_sim.core.simulate import RunSimulator
    from v2x_channel_sim.node import ChannelSimNode

    from v2x_msgs_py import conversions, qos

    src = Path(__file__).resolve().parents[2] / "config" / "scenes" / "intersection.yaml"
    raw = yaml.safe_load(src.read_text())
    raw["trajectory"] = {"kind": "waypoints", "points_m": [[1.6, -1.0, 1.5], [1.6, 1.0, 1.5]], "speed_mps": 10.0}
    short = tmp_path / "short.yaml"
    short.write_text(yaml.safe_dump(raw))  # 3 exchanges
    node = ChannelSimNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("scene_file", value=str(short)), Parameter("loop", value=True),
            Parameter("max_exchanges", value=7), Parameter("start_delay_s", value=0.0),
            Parameter("rate_hz", value=200.0), Parameter("seed", value=9),
        ],
    )  # fmt: skip
    probe = Node("probe_loop", context=ros_context)
    got: list[Any] = []
    probe.create_subscription(Image, "v2x/cru/csi", got.append, qos.DATA)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        assert _spin_until(executor, lambda: len(got) >= 7 and node.finished, 20.0)
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()
    stamps = [conversions.stamp_from_ros(m.header.stamp) for m in got]
    assert stamps == [1_000_000_000 + i * 100_000_000 for i in range(7)]
    scene = load_scene(short)
    lap1 = RunSimulator(scene, seed=10, start_stamp_ns=1_300_000_000).exchange(0).dl
    assert conversions.observation_from_ros(got[3], exchange_index=0) == lap1
