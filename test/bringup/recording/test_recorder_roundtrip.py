"""recorder_node records real topics; rosbags and the mcap reader read back the same bytes."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from support import bags as bag_helpers

N_EXCHANGES = 12
#: Nodes and topics of this module live here (relative contract names resolve under it).
NS = bag_helpers.unique_namespace()


def _strip(topic: str) -> str:
    return topic.removeprefix(NS)


def _record(ros_context: Any, bag: Path, n: int) -> tuple[dict[str, list[bytes]], Any, dict[str, str]]:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording import RecorderNode, message_class

    from v2x_msgs_py import qos, topics

    pub_node = Node("bag_test_publisher", namespace=NS, context=ros_context)
    pubs = {
        t: pub_node.create_publisher(message_class(mt), t[1:], qos.profile_for(t))
        for t, mt in topics.TOPIC_TYPES.items()
    }
    sent: dict[str, list[bytes]] = defaultdict(list)
    # The latched scene goes out before the recorder exists: transient local must deliver it.
    # Messages go out pre-serialized (raw publish) so that the bytes on the wire are known:
    # rclpy's serializer leaves CDR padding bytes uninitialised, so two serialisations of one
    # message may differ in their padding.
    scene = serialize_message(bag_helpers.scene_message())
    pubs[topics.SCENE].publish(scene)
    sent[topics.SCENE].append(scene)

    rec = RecorderNode(
        context=ros_context,
        namespace=NS,
        parameter_overrides=[
            Parameter("bag_path", value=str(bag)),
            Parameter("topics", value=[t[1:] for t in topics.TOPIC_TYPES]),  # relative: under NS
            Parameter("chunk_size_bytes", value=64 * 1024),
            Parameter("diagnostics_period_s", value=3600.0),  # keep its own reports off /diagnostics
        ],
    )
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(pub_node)
    ex.add_node(rec)
    try:
        assert bag_helpers.spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()))
        hashes = {t: str(pub_node.get_publishers_info_by_topic(NS + t)[0].topic_type_hash) for t in pubs}
        rng = np.random.default_rng(1)
        for k in range(n):
            for topic, msg in bag_helpers.contract_messages(k, rng).items():
                raw = serialize_message(msg)
                pubs[topic].publish(raw)
                sent[topic].append(raw)
            ex.spin_once(timeout_sec=0.0)
        want = {t: len(v) for t, v in sent.items()}

        def got() -> dict[str, int]:
            return {_strip(t): n for t, n in rec.counts.items()}

        ok = bag_helpers.spin_until(ex, lambda: got() == {**dict.fromkeys(pubs, 0), **want})
        assert ok, sorted(set(got().items()) ^ set(want.items()))
        closed = rec.close()
        assert rec.close() == closed  # idempotent
        counts = {_strip(t): n for t, n in closed.items()}
    finally:
        ex.remove_node(rec)
        ex.remove_node(pub_node)
        rec.destroy_node()
        pub_node.destroy_node()
        ex.shutdown()
    return sent, counts, hashes


@pytest.fixture
def recorded(ros_context: Any, tmp_path: Path) -> tuple[Path, dict[str, list[bytes]], dict[str, int], dict[str, str]]:
    bag = tmp_path / "run"
    sent, counts, hashes = _record(ros_context, bag, N_EXCHANGES)
    return bag, sent, counts, hashes


def test_recorded_bag_reads_back_bit_exact(recorded: Any) -> None:
    from rosbags.rosbag2 import Reader

    from v2x_msgs_py import topics

    bag, sent, counts, hashes = recorded
    assert counts == {t: len(v) for t, v in sent.items()}
    assert counts[topics.SCENE] == 1 and counts[topics.RSU_CSI] == N_EXCHANGES

    got: dict[str, list[bytes]] = defaultdict(list)
    with Reader(bag) as reader:
        assert {_strip(c.topic): c.msgcount for c in reader.connections} == counts
        by_topic = {_strip(c.topic): c for c in reader.connections}
        for topic, msgtype in topics.TOPIC_TYPES.items():
            conn = by_topic[topic]
            assert conn.msgtype == msgtype
            assert conn.msgdef.data, f"{topic}: no message definition embedded"
            assert conn.digest == hashes[topic], f"{topic}: type hash differs from the publisher's"
            # /diagnostics has two publishers: the test's and the recorder's own.
            offered_all = conn.ext.offered_qos_profiles
            assert len(offered_all) == (2 if topic == topics.DIAGNOSTICS else 1), (topic, offered_all)
            want_durability = "TRANSIENT_LOCAL" if topic == topics.SCENE else "VOLATILE"
            for offered in offered_all:
                assert offered.durability.name == want_durability and offered.reliability.name == "RELIABLE"
        last = 0
        for conn, t_ns, data in reader.messages():
            assert t_ns >= last
            last = t_ns
            got[_strip(conn.topic)].append(bytes(data))
    assert dict(got) == dict(sent)

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["message_count"] == sum(counts.values())


def test_recorded_bag_reads_back_with_the_mcap_reader(recorded: Any) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from v2x_msgs_py import conversions, topics

    bag, sent, _counts, _hashes = recorded
    (mcap_file,) = bag.glob("*.mcap")
    got: dict[str, list[bytes]] = defaultdict(list)
    decoded: dict[str, list[Any]] = defaultdict(list)
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(len(v) for v in sent.values())
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg" and schema.data
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert "offered_qos_profiles" in ch.metadata and ch.metadata["topic_type_hash"].startswith("RIHS01_")
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages():
            got[_strip(channel.topic)].append(bytes(message.data))
            decoded[_strip(channel.topic)].append(ros_msg)
    assert dict(got) == dict(sent)
    # The independent decoder gives the same content as the conversions that made it.
    rng = np.random.default_rng(1)
    for k in range(N_EXCHANGES):
        want = bag_helpers.contract_messages(k, rng)
        obs = conversions.observation_from_ros(decoded[topics.RSU_CSI][k])
        assert obs == conversions.observation_from_ros(want[topics.RSU_CSI])
        assert conversions.truth_from_ros(decoded[topics.TRUTH][k]) == conversions.truth_from_ros(want[topics.TRUTH])
        assert conversions.paths_from_ros(decoded[topics.RSU_PATHS][k]) == conversions.paths_from_ros(
            want[topics.RSU_PATHS]
        )
    scene = conversions.scene_from_ros(decoded[topics.SCENE][0])
    assert scene.rsu_position_m.tolist() == [0.0, 0.0, 10.0]


def test_recorder_refuses_bad_parameters(ros_context: Any, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter
    from v2x_bringup.errors import ParameterError
    from v2x_bringup.recording.recorder import RecorderNode

    existing = tmp_path / "exists"
    existing.mkdir()
    (existing / "notes.txt").write_text("keep me")
    cases = [
        ([Parameter("bag_path", value=str(existing))], "exists; set overwrite"),
        ([Parameter("bag_path", value=str(existing)), Parameter("overwrite", value=True)], "is not a bag"),
        (
            [Parameter("bag_path", value=str(tmp_path / "a")), Parameter("topics", value=["/nope"])],
            "'/nope' is not a topic",
        ),
        (
            [Parameter("bag_path", value=str(tmp_path / "b")), Parameter("topics", value=["/x:bad/Type"])],
            "not of the form",
        ),
        (
            [Parameter("bag_path", value=str(tmp_path / "c")), Parameter("topics", value=["/x:foo_msgs/msg/Bar"])],
            "unknown to the ROS 2 Jazzy typestore",
        ),
    ]
    for overrides, match in cases:
        with pytest.raises(ParameterError, match=match):
            RecorderNode(context=ros_context, parameter_overrides=overrides)
    assert (existing / "notes.txt").read_text() == "keep me"
    assert not (tmp_path / "a").exists()


def test_recorder_diagnostics_and_typed_topics(ros_context: Any, tmp_path: Path) -> None:
    """A topic outside the contract given as name:type is recorded; /diagnostics reports the
    per-topic counts, received and flushed; `v2x-bag info` lists the finished bag."""
    import subprocess

    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import String
    from v2x_bringup.recording.recorder import RecorderNode

    from v2x_msgs_py import conversions, qos

    bag = tmp_path / "typed"
    rec = RecorderNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("bag_path", value=str(bag)),
            Parameter("topics", value=["/extra/text:std_msgs/msg/String"]),
            Parameter("flush_period_s", value=0.05),
            Parameter("diagnostics_period_s", value=0.05),
        ],
    )
    node = Node("typed_pub", context=ros_context)
    pub = node.create_publisher(String, "/extra/text", qos.DATA)
    reports: list[dict[str, str]] = []
    node.create_subscription(
        DiagnosticArray,
        "/diagnostics",
        lambda m: reports.extend(dict(r.values) for r in conversions.diagnostics_from_ros(m)[1]),
        qos.DATA,
    )
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    ex.add_node(node)
    try:
        assert bag_helpers.spin_until(ex, lambda: pub.get_subscription_count() >= 1)
        for i in range(7):
            pub.publish(String(data=f"m{i}"))
        assert bag_helpers.spin_until(ex, lambda: any(r.get("flushed:/extra/text") == "7" for r in reports))
        last = next(r for r in reversed(reports) if r.get("flushed:/extra/text") == "7")
        assert last["received:/extra/text"] == "7" and int(last["chunks_closed"]) >= 1
        assert last["write_errors"] == "0" and last["bag_path"] == str(bag)
        assert rec.close() == {"/extra/text": 7}
    finally:
        bag_helpers.teardown(ex, rec, node)
    out = subprocess.run(
        [sys.executable, "-m", "v2x_bringup.recording.bagtool", "info", str(bag)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "/extra/text" in out.stdout and "std_msgs/msg/String" in out.stdout and "reliable/volatile" in out.stdout


def test_iter_raw_and_iter_decoded(recorded: Any) -> None:
    from v2x_bringup.recording.bagtool import BagError, iter_decoded, iter_raw

    from v2x_msgs_py import conversions, topics

    bag, sent, _counts, _hashes = recorded
    csi = NS + topics.RSU_CSI
    assert [d for _t, _ns, d in iter_raw(bag, [csi])] == sent[topics.RSU_CSI]
    truths = [conversions.truth_from_ros(m) for _t, _ns, m in iter_decoded(bag, [NS + topics.TRUTH])]
    assert len(truths) == N_EXCHANGES and truths[3].position_m[1] == -70.0 + 1.4 * 3
    with pytest.raises(BagError, match="missing topics"):
        list(iter_raw(bag, ["/nope"]))


def test_recorder_reports_publishers_it_cannot_receive(ros_context: Any, tmp_path: Path) -> None:
    """The recorder's subscriptions have no QoS event handlers; instead every report looks up
    the publishers in the graph: a best-effort publisher (the recorder asks reliable) and one
    of another type on a recorded topic are reported (WARN, logged once), a matching one is
    recorded and not reported."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from v2x_bringup.recording import RecorderNode, message_class

    from v2x_msgs_py import DiagnosticLevel, qos, topics

    ns = bag_helpers.unique_namespace("incompat")
    rec = RecorderNode(
        context=ros_context,
        namespace=ns,
        parameter_overrides=[
            Parameter("bag_path", value=str(tmp_path / "incompat")),
            Parameter("topics", value=["v2x/truth", "v2x/track"]),
            Parameter("diagnostics_period_s", value=3600.0),
        ],
    )
    assert all(not st.sub.event_handlers for st in rec._topics.values() if st.sub is not None)
    node = Node("incompat_pub", namespace=ns, context=ros_context)
    odom = message_class(topics.TOPIC_TYPES[topics.TRUTH])
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_publisher(odom, "v2x/truth", best_effort)
    good = node.create_publisher(odom, "v2x/track", qos.DATA)
    # Fast DDS refuses a second type on a topic within one participant: another context.
    other = Context()
    rclpy.init(context=other)
    stranger = Node("incompat_pub", namespace=ns + "_x", context=other)
    stranger.create_publisher(String, ns + "/v2x/track", qos.DATA)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    ex.add_node(node)
    try:
        # (a remote node's name reaches the graph a little after its publisher)
        found = lambda: [x for x in rec.check_publishers() if "incompat_pub is not recorded" in x]  # noqa: E731
        assert bag_helpers.spin_until(ex, lambda: len(found()) == 2), rec.check_publishers()
        lines = sorted(rec.check_publishers())
        assert lines[0] == (
            f"{ns}/v2x/track: publisher {ns}_x/incompat_pub is not recorded "
            "(type std_msgs/msg/String, recorded as nav_msgs/msg/Odometry)"
        )
        assert lines[1].startswith(f"{ns}/v2x/truth: publisher {ns}/incompat_pub is not recorded (incompatible QoS")
        assert lines[1].endswith("(incompatible QoS: ERROR: Best effort publisher and reliable subscription;)")
        report = rec.report()
        assert report.level == DiagnosticLevel.WARN and dict(report.values)["unrecorded_publishers"] == "2"
        assert lines[0] in report.message and lines[1] in report.message
        assert bag_helpers.spin_until(ex, lambda: good.get_subscription_count() >= 1)
        good.publish(odom())
        assert bag_helpers.spin_until(ex, lambda: rec.counts[f"{ns}/v2x/track"] == 1)
        assert rec.close() == {f"{ns}/v2x/truth": 0, f"{ns}/v2x/track": 1}
    finally:
        bag_helpers.teardown(ex, rec, node)
        stranger.destroy_node()
        rclpy.shutdown(context=other)
