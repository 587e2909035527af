"""v2x-pipeline under faults (docs/reliability.md): bad inputs injected into a live graph are
rejected by the time policy (never the nodes' reference: every exchange is still processed) and
the pipeline says so and exits 1; a node killed with SIGKILL under --processes is named, the bag
is finished and readable, the exit code is 1."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import bags as bag_helpers
from v2x_bringup.pipeline.pipeline import run_verdict
from v2x_bringup.recording import bagtool
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator
from v2x_msgs_py.conversions import observation_to_ros, paths_to_ros
from v2x_msgs_py.types import ChannelObservation, PathSet

from v2x_msgs_py import qos, topics

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / "config" / "intersection.yaml"


def _pipeline(cwd: Path, *args: str) -> subprocess.Popen[str]:
    # A loaded CI machine must not split pairs: a half arriving after its exchange timed out is
    # (rightly) rejected, and would add to the counts these tests check.
    params = cwd / "params.yaml"
    params.write_text(PARAMS.read_text().replace("pairing_timeout_s: 0.5", "pairing_timeout_s: 20.0"))
    cmd = [sys.executable, "-m", "v2x_bringup.pipeline.pipeline", "--params", str(params), "--bag", "run",
           "--no-score", *args]
    return subprocess.Popen(cmd, cwd=cwd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


class _Watch:
    """A node of this test: counts /v2x/truth and publishes on the graph's topics."""

    def __init__(self, ros_context: Any) -> None:
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import Image, PointCloud2

        self.node = Node("fault_injector", context=ros_context)
        self.truth: list[Any] = []
        self.node.create_subscription(Odometry, topics.TRUTH, self.truth.append, qos.DATA)
        self.csi = self.node.create_publisher(Image, topics.RSU_CSI, qos.DATA)
        self.dl = self.node.create_publisher(PointCloud2, topics.CRU_PATHS, qos.DATA)
        self.executor = SingleThreadedExecutor(context=ros_context)
        self.executor.add_node(self.node)

    def until(self, cond: Any, timeout_s: float) -> bool:
        return bool(bag_helpers.spin_until(self.executor, cond, timeout_s))

    def close(self) -> None:
        bag_helpers.teardown(self.executor, self.node)


@contextlib.contextmanager
def _graph(cwd: Path, ros_context: Any, *args: str) -> Iterator[tuple[subprocess.Popen[str], _Watch]]:
    """A v2x-pipeline subprocess and this test's node; both gone at the end, whatever happened."""
    watch = _Watch(ros_context)
    proc = _pipeline(cwd, *args)
    try:
        yield proc, watch
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        watch.close()


def _failed_run(proc: subprocess.Popen[str]) -> str:
    """Wait for the pipeline; it must exit 1 without a traceback. Its stderr."""
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, (out, err)
    assert "Traceback" not in err, err
    return err


def test_injected_future_stamps_are_rejected_and_reported(tmp_path: Path, ros_context: Any) -> None:
    """One UL CSI stamped 5000 s and one lone DL path set 1000 s ahead of /clock, injected into a
    running graph (the issue's stalls): both rejected, all exchanges processed, exit code 1."""
    n = 30
    with _graph(tmp_path, ros_context, "--rate-factor", "1.0", "--max-exchanges", str(n)) as (proc, watch):
        running = watch.until(lambda: (len(watch.truth) >= 3 and watch.csi.get_subscription_count() >= 2
                              and watch.dl.get_subscription_count() >= 2) or proc.poll() is not None, 90.0)
        assert running and proc.poll() is None, ("the graph did not run", len(watch.truth), proc.communicate())
        ex = RunSimulator(default_scene(), seed=0).exchange(3)
        watch.csi.publish(observation_to_ros(ChannelObservation(ex.ul.link, 5000 * 10**9, ex.ul.data)))
        p = ex.dl_paths
        watch.dl.publish(paths_to_ros(PathSet(p.link, 1001 * 10**9, p.delay_s, p.azimuth_rad, p.elevation_rad,
                                              p.gain)))
        err = _failed_run(proc)
    failed = [ln for ln in err.splitlines() if "FAILED" in ln]
    assert len(failed) == 1, err
    assert "2 inputs rejected (estimator_ul 1, tracker 1" in failed[0], failed
    assert "stamp_ns=5000000000000" in failed[0] and "ahead of the node clock" in failed[0], failed
    assert "lost" not in err, err
    verdict = run_verdict(tmp_path / "bags" / "run", n)
    assert verdict.published == n and verdict.tracker_reports == n and verdict.lost == 0


def _child(parent: int, word: str) -> int:
    """The pid of the child process of ``parent`` whose command line holds ``word``."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent and word in cmd:
            return int(pid)
    raise AssertionError(f"no child of {parent} runs {word!r}")


@pytest.mark.parametrize(("node", "word"), [("tracker", "tracker_node"), ("estimator_ul", "__node:=estimator_ul")])
def test_sigkill_of_a_node_is_named_and_the_bag_finished(tmp_path: Path, ros_context: Any, node: str,
                                                         word: str) -> None:
    shm_before = bag_helpers.shm_snapshot()
    victim_shm: set[str] = set()
    with _graph(tmp_path, ros_context, "--processes", "--rate-factor", "2.0", "--max-exchanges", "80") as (proc, watch):
        assert watch.until(lambda: len(watch.truth) >= 10, 120.0), "the graph did not run"
        victim = _child(proc.pid, word)
        victim_shm = bag_helpers.shm_mapped_by(victim)
        os.kill(victim, signal.SIGKILL)
        err = _failed_run(proc)
    assert f"node {node} died (SIGKILL)" in err and "the bag is finished" in err, err
    info = bagtool.info(tmp_path / "bags" / "run")
    assert info["complete"] is True and info["topics"][topics.TRUTH]["count"] >= 10, info
    bag_helpers.cleanup_shm(shm_before, victim_shm)
