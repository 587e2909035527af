"""Replay: the observations of a recorded run, played back through fresh estimator and
tracker nodes, give bit-identical paths and tracks (the core is deterministic)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from v2x_bringup.pipeline.pipeline import GRAPH, RunOptions, run_in_process
from v2x_bringup.recording.bagtool import iter_decoded
from v2x_bringup.recording.player import PlayerNode
from v2x_bringup.recording.recorder import RecorderNode
from v2x_estimator.node import EstimatorNode
from v2x_tracker.node import TrackerNode

from v2x_msgs_py import conversions as cv
from v2x_msgs_py import topics

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / "config" / "intersection.yaml"
N = 12  # the parameter file's first-fix start needs a few exchanges (seed 5: the track starts at 8)


def _decoded(bag: Path, topic: str) -> list[object]:
    return [msg for _t, _stamp, msg in iter_decoded(bag, [topic])]


def _cli(name: str) -> list[str]:
    cli = ["--ros-args", "-r", f"__node:={name}", "--params-file", str(PARAMS)]
    for r in GRAPH[name][2]:
        cli += ["-r", r]
    return cli


def test_replayed_observations_give_identical_paths_and_tracks(tmp_path: Path) -> None:
    original = tmp_path / "original"
    # A generous pairing timeout: on a loaded machine no exchange is split into two halves.
    opts = RunOptions(PARAMS, original, rate_factor=5.0, seed=5, max_exchanges=N)
    opts.extra["tracker"] = {"pairing_timeout_s": 20.0}
    run_in_process(opts)

    replay = tmp_path / "replay"
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    nodes = []
    try:
        rec = RecorderNode(
            context=context,
            parameter_overrides=[
                Parameter("bag_path", value=str(replay)),
                Parameter("topics", value=[topics.RSU_PATHS, topics.CRU_PATHS, topics.FIX, topics.TRACK]),
            ],
        )
        trk = TrackerNode(
            context=context, cli_args=_cli("tracker"), parameter_overrides=[Parameter("pairing_timeout_s", value=20.0)]
        )
        ul = EstimatorNode(context=context, cli_args=_cli("estimator_ul"))
        dl = EstimatorNode(context=context, cli_args=_cli("estimator_dl"))
        player = PlayerNode(
            context=context,
            parameter_overrides=[
                Parameter("bag_path", value=str(original)),
                Parameter("topics", value=[topics.RSU_CSI, topics.CRU_CSI]),
                Parameter("autostart", value=False),
                Parameter("publish_clock", value=False),
            ],
        )
        nodes = [rec, trk, ul, dl, player]
        for node in nodes:
            executor.add_node(node)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not (
            ul.count_subscribers(topics.RSU_CSI) >= 1
            and dl.count_subscribers(topics.CRU_CSI) >= 1
            and rec.count_publishers(topics.TRACK) >= 1
        ):
            executor.spin_once(timeout_sec=0.05)
        # One exchange at a time: both links, then let the graph settle.
        while not player.finished:
            player.step()
            for _ in range(20):
                executor.spin_once(timeout_sec=0.01)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and trk.n_processed < N:
            executor.spin_once(timeout_sec=0.02)
        for _ in range(20):  # the last fix and track reach the recorder
            executor.spin_once(timeout_sec=0.01)
        rec.close()
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)

    for topic in (topics.RSU_PATHS, topics.CRU_PATHS):
        a = [cv.paths_from_ros(m) for m in _decoded(original, topic)]
        b = [cv.paths_from_ros(m) for m in _decoded(replay, topic)]
        assert len(a) == N and a == b, topic
    ta = [cv.track_from_ros(m) for m in _decoded(original, topics.TRACK)]
    tb = [cv.track_from_ros(m) for m in _decoded(replay, topics.TRACK)]
    assert trk.n_processed == N and 0 < len(ta) < N and ta == tb
    fa = [cv.fix_from_ros(m) for m in _decoded(original, topics.FIX)]
    fb = [cv.fix_from_ros(m) for m in _decoded(replay, topics.FIX)]
    assert fa == fb and len(fa) >= 1
    assert np.all(np.isfinite([t.state for t in ta]))
