"""A recorder subprocess killed with SIGKILL: after `v2x-bag repair` its bag holds every
message written before the last chunk boundary; SIGTERM finishes the bag cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from support import bags as bag_helpers

#: A topic of this test alone (the helpers' tests share DDS domains at random).
TOPIC = bag_helpers.unique_namespace("sigkill") + "/truth"


def _start_recorder(bag: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    cmd = [
        sys.executable,
        "-m",
        "v2x_bringup.recording.recorder",
        "--ros-args",
        "-p",
        f"bag_path:={bag}",
        "-p",
        f"topics:=['{TOPIC}:nav_msgs/msg/Odometry']",
        "-p",
        "chunk_size_bytes:=4096",
        "-p",
        "flush_period_s:=0.2",
        "-p",
        "diagnostics_period_s:=0.1",
    ]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


class _Harness:
    def __init__(self, ros_context: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from v2x_msgs_py import qos

        self.node = Node("sigkill_test", context=ros_context)
        self.pub = self.node.create_publisher(Odometry, TOPIC, qos.DATA)
        self.flushed = -1
        self.received = -1
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos.DATA)
        self.ex = SingleThreadedExecutor(context=ros_context)
        self.ex.add_node(self.node)

    def _on_diag(self, msg: Any) -> None:
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if st.hardware_id == "recorder" and f"flushed:{TOPIC}" in values:  # our recorder only
                self.flushed = int(values[f"flushed:{TOPIC}"])
                self.received = int(values[f"received:{TOPIC}"])

    def publish(self, k0: int, n: int) -> list[bytes]:
        import numpy as np
        from rclpy.serialization import serialize_message
        from v2x_msgs_py.types import GroundTruth

        from v2x_msgs_py import conversions

        out = []
        for k in range(k0, k0 + n):
            truth = GroundTruth(10**9 + k * 10**8, np.array([1.6, -70.0 + 1.4 * k, 1.5]), np.array([0.0, 14.0, 0.0]), k)
            raw = serialize_message(conversions.truth_to_ros(truth))
            self.pub.publish(raw)
            out.append(raw)
            self.ex.spin_once(timeout_sec=0.0)
        return out

    def close(self) -> None:
        self.ex.remove_node(self.node)
        self.node.destroy_node()
        self.ex.shutdown()


def _read_topic(bag: Path) -> list[bytes]:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return [bytes(d) for c, _t, d in reader.messages() if c.topic == TOPIC]


@pytest.mark.parametrize("how", ["sigkill", "sigterm"])
def test_recorder_subprocess_killed(ros_context: Any, tmp_path: Path, how: str) -> None:
    from v2x_bringup.recording import bagtool

    bag = tmp_path / "cut"
    shm_before = bag_helpers.shm_snapshot()
    dead_files: set[str] = set()
    proc = _start_recorder(bag)
    h = _Harness(ros_context)
    try:
        assert bag_helpers.spin_until(h.ex, lambda: h.pub.get_subscription_count() >= 1, 20.0), "recorder not up"
        first = h.publish(0, 60)
        # Wait until the recorder reports all of them on disk (closed chunks).
        assert bag_helpers.spin_until(h.ex, lambda: h.flushed == len(first), 20.0), (h.received, h.flushed)
        durable = h.flushed
        second = h.publish(len(first), 40)
        if how == "sigkill":
            dead_files = bag_helpers.shm_mapped_by(proc.pid)
            proc.send_signal(signal.SIGKILL)
        else:
            assert bag_helpers.spin_until(h.ex, lambda: h.received == len(first) + len(second), 20.0)
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        h.close()
        # This process maps the killed recorder's shared-memory segment until its own
        # participant goes: shut the context down first, then remove what nobody holds.
        import rclpy

        if ros_context.ok():
            rclpy.shutdown(context=ros_context)
        bag_helpers.cleanup_shm(shm_before, dead_files)
    sent = first + second
    if how == "sigterm":
        assert proc.returncode == 0, err.decode()
        assert f"{TOPIC}" in out.decode() and "100" in out.decode()
        assert _read_topic(bag) == sent
        assert bagtool.repair(bag)["was_complete"]
        return
    assert proc.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(bagtool.BagError, match="missing metadata.yaml.*repair"):
        bagtool.open_reader(bag)
    info = bagtool.info(bag)
    assert not info["complete"] and "repair" in info["note"]
    assert info["topics"][TOPIC]["count"] >= durable
    # The console entry point, as a user would run it.
    rc = subprocess.run(
        [sys.executable, "-m", "v2x_bringup.recording.bagtool", "repair", str(bag)], capture_output=True, text=True
    )
    assert rc.returncode == 0, rc.stderr
    assert "repaired" in rc.stdout
    got = _read_topic(bag)
    # Every message that was on disk before the kill is there, in order and bit-exact; what
    # follows is a prefix of the rest (the chunks flushed after the last report).
    assert len(got) >= durable
    assert got == sent[: len(got)]
    assert (bag / "cut.mcap.cut").exists()
    again = subprocess.run(
        [sys.executable, "-m", "v2x_bringup.recording.bagtool", "repair", str(bag)], capture_output=True, text=True
    )
    assert again.returncode == 0 and "nothing to repair" in again.stdout


def test_repair_errors_exit_2(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "empty.mcap").write_bytes(b"")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "junk.mcap").write_bytes(b"not an mcap file at all")
    for bag, what in [
        (tmp_path / "missing", "does not exist"),
        (empty, "empty"),
        (junk, "does not start with the MCAP magic"),
        (tmp_path, "holds no .mcap"),
    ]:
        rc = subprocess.run(
            [sys.executable, "-m", "v2x_bringup.recording.bagtool", "repair", str(bag)], capture_output=True, text=True
        )
        assert rc.returncode == 2, (bag, rc.stderr)
        lines = rc.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0] and str(bag) in lines[0], rc.stderr


def test_scan_stops_at_the_last_complete_chunk(tmp_path: Path) -> None:
    """Cut a finished bag at every byte around its chunk ends: the scan keeps exactly the
    messages of the chunks that end before the cut."""
    from rosbags.typesys import Stores, get_typestore
    from v2x_bringup.recording.bagtool import BagWriter
    from v2x_bringup.recording.core.bagio import scan_mcap

    ts = get_typestore(Stores.ROS2_JAZZY)
    clock_t = ts.types["rosgraph_msgs/msg/Clock"]
    time_t = ts.types["builtin_interfaces/msg/Time"]
    w = BagWriter(tmp_path / "b", chunk_size_bytes=1024)
    w.open()
    conn = w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    payloads = []
    chunk_ends = []  # (file offset after the chunk record, messages so far)
    for i in range(200):
        data = ts.serialize_cdr(clock_t(clock=time_t(sec=i, nanosec=7)), "rosgraph_msgs/msg/Clock")
        payloads.append(bytes(data))
        before = w.chunks_closed
        w.write(conn, 1000 + i, data)
        if w.chunks_closed > before:
            chunk_ends.append((w.bytes_flushed, i + 1))
    w.close()
    buf = (tmp_path / "b" / "b.mcap").read_bytes()
    full = scan_mcap(buf)
    assert full.complete and [m.data for m in full.messages] == payloads
    assert len(chunk_ends) >= 5
    for end, n_before in chunk_ends[:5]:
        for cut in range(end - 40, end + 40):
            scan = scan_mcap(buf[:cut])
            assert not scan.complete
            kept = len(scan.messages)
            # A chunk record ends 9 + length bytes after its start; its message index
            # records follow (bytes_flushed counts them too).
            assert kept <= n_before
            assert [m.data for m in scan.messages] == payloads[:kept]
            if cut >= end:
                assert kept == n_before
