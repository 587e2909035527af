"""``recorder_node``: record topics of the graph to a rosbag2 MCAP bag (docs/conventions.md, "ROS 2 contract", issue 6).

Raw (serialized) subscriptions with the QoS of the contract (``v2x_msgs_py.qos.profile_for``:
the latched scene is transient local, data topics reliable with depth 200, /clock) write every
received message unchanged through :class:`v2x_bringup.recording.bagtool.BagWriter`: rosbag2 metadata
version 9, MCAP with the ros2 profile, message definitions (ROS 2 Jazzy) embedded, and the QoS
offered by the publishers found at the first message of each topic recorded. The log time of a
message is its receive time on the node's clock (the wall clock, or /clock with
``use_sim_time``), as ``ros2 bag record`` does.

Chunks of at most ``chunk_size_bytes`` are flushed to the operating system when they close,
and the pending chunk is closed every ``flush_period_s``: a recorder killed with SIGKILL leaves
a bag readable up to its last chunk after ``v2x-bag repair``. SIGINT and SIGTERM finish the bag
(summary, metadata.yaml). /diagnostics reports per topic how many messages were received and
how many are on disk (in closed chunks); the counts are printed at exit. A publisher the
recorder cannot receive from (incompatible QoS or another type on a recorded topic) is found
in the ROS graph at every report, logged once and listed in the report (WARN); the recorder's
subscriptions carry no QoS event handlers of their own (docs/pipeline.md, "Performance").

Parameters: the settings of :class:`v2x_bringup.recording.core.settings.RecorderSettings`
(docs/parameters.md; a bad one stops the node with one line naming it and exit code 2).
Flushing and reporting run on the steady clock, so they go on under ``use_sim_time`` when
/clock stops. The default flush period (20 ms; a chunk is also closed by the first message
written after it is that old) bounds what a SIGKILL loses to the messages of one exchange at
10 Hz (docs/reliability.md, bench/recorder.py). A /clock jump backwards is logged (INFO) and
recording goes on.
"""

from __future__ import annotations

import datetime as _dt
import re
import shutil
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSCompatibility, QoSProfile, qos_check_compatible
from rclpy.subscription import Subscription
from rosbags.interfaces import Connection, Qos
from v2x_msgs_py.params import declare_settings
from v2x_msgs_py.startup import init_or_exit, serve, start_node
from v2x_msgs_py.timing import on_clock_jump_back

from v2x_msgs_py import DiagnosticLevel, DiagnosticReport, conversions, qos, topics

from ..errors import BagError, ParameterError
from .bagtool import BagWriter, typestore
from .core.settings import RecorderSettings
from .messages import message_class, qos_to_rosbags

_TYPE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/msg/[A-Z][A-Za-z0-9]*$")


def default_bag_path(run_name: str, now: _dt.datetime | None = None) -> Path:
    """``bags/<run_name>/`` or ``bags/<UTC timestamp>/`` (e.g. ``bags/20261213T074012Z``)."""
    if run_name:
        return Path("bags") / run_name
    stamp = (now or _dt.datetime.now(_dt.UTC)).strftime("%Y%m%dT%H%M%SZ")
    return Path("bags") / stamp


def contract_name(name: str) -> str | None:
    """The topic of the contract (docs/conventions.md, "ROS 2 contract") a name stands for:
    ``/v2x/scene`` and the relative ``v2x/scene`` (resolved in the node's namespace) both stand
    for ``/v2x/scene``."""
    key = name if name.startswith("/") else "/" + name
    return key if key in topics.TOPIC_TYPES else None


def parse_topic_spec(spec: str) -> tuple[str, str]:
    """``"/topic"`` (a topic of the contract, absolute or relative) or
    ``"/topic:pkg/msg/Type"`` -> (topic as given, type)."""
    name, sep, msgtype = spec.partition(":")
    name = name.strip()
    if not name:
        raise ParameterError(f"topics: empty topic name in {spec!r}")
    if not sep:
        key = contract_name(name)
        if key is None:
            raise ParameterError(
                f"topics: {name!r} is not a topic of the contract; give its type as '{name}:pkg/msg/Type'"
            )
        return name, topics.TOPIC_TYPES[key]
    msgtype = msgtype.strip()
    if not _TYPE_RE.match(msgtype):
        raise ParameterError(f"topics: type {msgtype!r} of {name!r} is not of the form pkg/msg/Type")
    return name, msgtype


def subscription_qos(topic: str, queue_depth: int) -> QoSProfile:
    """The contract profile of ``topic`` (reliability, durability) with a reader history of
    at least ``queue_depth``: a burst that the executor has not yet taken is kept, not
    overwritten (KEEP_LAST drops the oldest sample once the history is full)."""
    base = qos.profile_for(topic)
    return QoSProfile(
        history=base.history,
        depth=max(int(base.depth), int(queue_depth)),
        reliability=base.reliability,
        durability=base.durability,
    )


class _TopicState:
    __slots__ = (
        "connection",
        "gaps",
        "last_seq",
        "msgtype",
        "multi_publisher",
        "qos",
        "qos_key",
        "received",
        "sub",
        "topic",
        "unmatched",
    )

    def __init__(self, topic: str, msgtype: str, qos_key: str) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.qos_key = qos_key  # the contract name whose QoS profile applies
        self.connection: Connection | None = None
        self.received = 0
        self.last_seq: int | None = None
        self.gaps = 0
        self.multi_publisher = False
        self.sub: Subscription | None = None
        self.qos: QoSProfile | None = None
        self.unmatched: dict[tuple[int, ...], str] = {}  # publisher endpoint gid -> why it is not recorded


class RecorderNode(Node):
    """Records raw messages to a rosbag2 MCAP bag; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("recorder", **kwargs)
        self._closed: dict[str, int] | None = None
        self._writer: BagWriter | None = None
        self._created: Path | None = None
        self._write_errors = 0
        self._warnings: list[str] = []
        try:
            self._declare()
            self._configure()
        except BaseException:
            self._abort()
            self.destroy_node()
            raise

    # ------------------------------------------------------------------ parameters
    def _declare(self) -> None:
        (self.settings,) = declare_settings(self, RecorderSettings, error=ParameterError)

    def _configure(self) -> None:
        cfg: RecorderSettings = self.settings
        run_name = cfg.run_name
        if run_name and (("/" in run_name) or run_name in (".", "..")):
            raise ParameterError(f"parameter run_name={run_name!r} must be a plain directory name")
        bag = Path(cfg.bag_path) if cfg.bag_path else default_bag_path(run_name)
        overwrite = cfg.overwrite
        specs = list(cfg.topics)
        if not specs:
            raise ParameterError("parameter topics=[] names no topic to record")
        states: dict[str, _TopicState] = {}
        for spec in specs:
            name, msgtype = parse_topic_spec(str(spec))
            if msgtype not in typestore().fielddefs:
                raise ParameterError(f"topics: type {msgtype!r} of {name!r} is unknown to the ROS 2 Jazzy typestore")
            resolved = self.resolve_topic_name(name)
            if resolved in states:
                raise ParameterError(f"topics: {name!r} is given twice")
            states[resolved] = _TopicState(resolved, msgtype, contract_name(name) or resolved)
            message_class(msgtype)  # importable in this environment, before anything is created
        queue_depth = cfg.queue_depth
        chunk = cfg.chunk_size_bytes
        flush_s = cfg.flush_period_s
        diag_s = cfg.diagnostics_period_s
        if bag.exists():
            if not overwrite:
                raise ParameterError(f"bag_path={str(bag)!r} exists; set overwrite:=true to replace it")
            _remove_bag(bag)
        self.bag_path = bag
        self.run_name = run_name or bag.name
        writer = BagWriter(bag, chunk_size_bytes=chunk)
        try:
            writer.open()
        except Exception as exc:
            raise ParameterError(f"bag_path={str(bag)!r} cannot be created: {exc}") from None
        self._writer = writer
        self._created = bag
        writer.set_custom_data("run_name", self.run_name)
        writer.set_custom_data("recorder", "v2x_bringup recorder_node")
        self._topics = states
        for st in states.values():
            cls = message_class(st.msgtype)
            st.qos = subscription_qos(st.qos_key, queue_depth)
            # No QoS event handlers: ten subscriptions with rclpy's two default handlers each are
            # twenty more entities in every wait set; :meth:`check_publishers` finds the same
            # incompatibilities in the ROS graph once per report instead.
            st.sub = self.create_subscription(
                cls, st.topic, self._make_callback(st), st.qos, raw=True, event_callbacks=qos.NO_SUBSCRIPTION_EVENTS
            )
        self._diag_pub = self.create_publisher(
            message_class(topics.TOPIC_TYPES[topics.DIAGNOSTICS]),
            "diagnostics",
            qos.DATA,
            event_callbacks=qos.NO_PUBLISHER_EVENTS,  # QoS events are watched on the subscription side
        )
        # Steady clock: flushing and reporting go on whatever /clock does (use_sim_time).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._flush_s = flush_s
        self._flush_timer = self.create_timer(flush_s, self._flush, clock=steady)
        self._diag_timer = self.create_timer(diag_s, self.publish_diagnostics, clock=steady)
        self._jump_handle = on_clock_jump_back(
            self, lambda what: self.get_logger().info(f"{what}: log times follow the node clock; recording goes on")
        )
        self.get_logger().info(f"recording {len(states)} topics to {bag}")

    # ------------------------------------------------------------------ recording
    def _make_callback(self, st: _TopicState) -> Any:
        def callback(data: bytes, info: dict[str, Any]) -> None:
            self._on_message(st, data, info)

        return callback

    def _connection(self, st: _TopicState) -> Connection:
        assert self._writer is not None
        offered: list[Qos] = []
        rihs01: str | None = None
        for ep in self.get_publishers_info_by_topic(st.topic):
            offered.append(qos_to_rosbags(ep.qos_profile))
            h = str(ep.topic_type_hash)
            if h.startswith("RIHS01_"):
                rihs01 = rihs01 or h
        if not offered:
            offered = [qos_to_rosbags(qos.profile_for(st.qos_key))]
        expected = typestore().hash_rihs01(st.msgtype)
        if rihs01 and rihs01 != expected:
            warn = f"{st.topic}: publisher type hash {rihs01} differs from the Jazzy {st.msgtype} hash {expected}"
            self._warnings.append(warn)
            self.get_logger().warning(warn)
        return self._writer.add_topic(st.topic, st.msgtype, offered, rihs01=expected)

    def _on_message(self, st: _TopicState, data: bytes, info: dict[str, Any]) -> None:
        if self._writer is None or self._closed is not None:
            return
        stamp_ns = self.get_clock().now().nanoseconds
        try:
            if st.connection is None:
                st.connection = self._connection(st)
            self._writer.write(st.connection, stamp_ns, data)
        except Exception as exc:  # a full disk must not kill the node: report it
            self._write_errors += 1
            self.get_logger().error(f"cannot write a message of {st.topic}: {exc}", throttle_duration_sec=5.0)
            return
        st.received += 1
        try:  # bound what a SIGKILL loses even when the flush timer is late (a busy executor)
            self._writer.flush(older_than_s=self._flush_s)
        except Exception as exc:
            self._write_errors += 1
            self.get_logger().error(f"cannot flush the bag: {exc}", throttle_duration_sec=5.0)
        seq = info.get("publication_sequence_number") if isinstance(info, dict) else None
        if isinstance(seq, int) and not st.multi_publisher:
            if st.last_seq is not None:
                if seq <= st.last_seq:
                    st.multi_publisher = True  # several publishers interleave: gaps are not observable
                elif seq > st.last_seq + 1:
                    st.gaps += seq - st.last_seq - 1
            st.last_seq = seq

    def _flush(self) -> None:
        if self._writer is not None and self._closed is None:
            try:
                self._writer.flush()
            except Exception as exc:
                self._write_errors += 1
                self.get_logger().error(f"cannot flush the bag: {exc}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ reporting
    def check_publishers(self) -> list[str]:
        """Publishers in the ROS graph that the recorder cannot receive from, one line each
        (another message type on a recorded topic, or a QoS incompatible with its subscription,
        e.g. best effort while the recorder asks reliable); each new one is logged once."""
        found: list[str] = []
        for st in self._topics.values():
            if st.qos is None:
                continue
            for ep in self.get_publishers_info_by_topic(st.topic):
                if ep.topic_type != st.msgtype:
                    why = f"type {ep.topic_type}, recorded as {st.msgtype}"
                else:
                    compatible, reason = qos_check_compatible(ep.qos_profile, st.qos)
                    if compatible != QoSCompatibility.ERROR:
                        continue
                    why = f"incompatible QoS: {reason.strip()}"
                node = "/".join(p for p in (ep.node_namespace.strip("/"), ep.node_name) if p)
                key = tuple(ep.endpoint_gid)  # (the node name may reach the graph later)
                line = f"{st.topic}: publisher /{node} is not recorded ({why})"
                found.append(line)
                if key not in st.unmatched:
                    st.unmatched[key] = why
                    self.get_logger().warning(line)
        return found

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (every configured topic, 0 if none arrived)."""
        if self._closed is not None:
            return dict(self._closed)
        return {t: st.received for t, st in self._topics.items()}

    def durable_counts(self) -> dict[str, int]:
        """Messages per topic already in closed, flushed chunks."""
        if self._closed is not None:
            return dict(self._closed)
        on_disk = self._writer.durable_counts() if self._writer is not None else {}
        return {t: on_disk.get(t, 0) for t in self._topics}

    def report(self) -> DiagnosticReport:
        values: list[tuple[str, str]] = [("bag_path", str(self.bag_path)), ("run_name", self.run_name)]
        if self._writer is not None and self._writer.storage is not None:
            values += [
                ("chunks_closed", str(self._writer.chunks_closed)),
                ("bytes_flushed", str(self._writer.bytes_flushed)),
            ]
        durable = self.durable_counts()
        gaps = 0
        for t, st in self._topics.items():
            values.append((f"received:{t}", str(st.received)))
            values.append((f"flushed:{t}", str(durable.get(t, 0))))
            if st.gaps:
                values.append((f"sequence_gaps:{t}", str(st.gaps)))
            gaps += st.gaps
        values.append(("write_errors", str(self._write_errors)))
        unrecorded = self.check_publishers() if self._closed is None else []
        values.append(("unrecorded_publishers", str(len(unrecorded))))
        level = DiagnosticLevel.OK
        message = f"{sum(st.received for st in self._topics.values())} messages recorded"
        warnings = self._warnings[-3:] + unrecorded
        if self._write_errors or gaps:
            level = DiagnosticLevel.ERROR
            message += f"; {self._write_errors} write errors, {gaps} messages missed by the middleware"
            if warnings:
                message += "; " + "; ".join(warnings)
        elif warnings:
            level = DiagnosticLevel.WARN
            message += "; " + "; ".join(warnings)
        return DiagnosticReport(
            name=f"{self.get_name()}: bag", level=level, message=message, values=tuple(values), hardware_id="recorder"
        )

    def publish_diagnostics(self) -> None:
        if self._closed is not None:
            return
        self._diag_pub.publish(conversions.diagnostics_to_ros(self.get_clock().now().nanoseconds, [self.report()]))

    # ------------------------------------------------------------------ closing
    def close(self) -> dict[str, int]:
        """Finish the bag (summary, metadata.yaml); idempotent. Returns messages per topic."""
        if self._closed is not None:
            return dict(self._closed)
        counts = {t: st.received for t, st in self._topics.items()}
        for st in self._topics.values():
            if st.sub is not None:
                try:
                    self.destroy_subscription(st.sub)
                except Exception:  # the context may already be shut down (SIGINT)
                    pass
                st.sub = None
        writer, self._writer = self._writer, None
        self._closed = counts
        if writer is not None:
            try:
                writer.close()
            except Exception as exc:
                writer.abort()
                raise BagError(f"{self.bag_path}: cannot finish the bag: {exc} (run `v2x-bag repair` on it)") from exc
        return dict(counts)

    def _abort(self) -> None:
        """Undo a start that failed after the bag was created: nothing was recorded yet."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
            if self._created is not None:
                shutil.rmtree(self._created, ignore_errors=True)

    def destroy_node(self) -> None:
        if self._closed is None and self._writer is not None:
            self.close()
        super().destroy_node()


def _remove_bag(bag: Path) -> None:
    """Remove an existing bag directory, refusing anything that does not look like one."""
    if bag.is_dir():
        names = {p.name for p in bag.iterdir()}
        looks_like_bag = "metadata.yaml" in names or any(n.endswith(".mcap") for n in names)
        if not looks_like_bag:
            raise ParameterError(f"bag_path={str(bag)!r} exists and is not a bag; not removing it")
        shutil.rmtree(bag)
    else:
        raise ParameterError(f"bag_path={str(bag)!r} exists and is not a directory")


def format_counts(counts: dict[str, int]) -> str:
    width = max([len(t) for t in counts] + [5])
    lines = [f"  {t:<{width}}  {n:>9}" for t, n in sorted(counts.items())]
    lines.append(f"  {'total':<{width}}  {sum(counts.values()):>9}")
    return "\n".join(lines)


def main(args: Sequence[str] | None = None) -> None:
    """Record until SIGINT/SIGTERM, then finish the bag and print the counts."""
    init_or_exit("recorder_node", list(args) if args is not None else None)
    node = start_node("recorder_node", RecorderNode)
    # rclpy's handlers shut the context down on SIGINT; do the same on SIGTERM explicitly so
    # that spin returns and the bag is finished whatever rclpy's signal options are.
    # SIGTERM only sets a flag: serving then stops between two callbacks, so a message being
    # written is never cut (shutting the context down from the handler raced with the
    # executor creating its next wait set).
    previous = signal.getsignal(signal.SIGTERM)
    stop = {"term": False}

    def on_term(signum: int, frame: Any) -> None:
        stop["term"] = True

    def finish() -> None:
        signal.signal(signal.SIGTERM, previous)
        counts = node.close()
        print(f"recorder_node: wrote {node.bag_path}:\n{format_counts(counts)}", flush=True)

    signal.signal(signal.SIGTERM, on_term)
    serve(node, lambda: stop["term"], on_exit=finish)


if __name__ == "__main__":
    main()
