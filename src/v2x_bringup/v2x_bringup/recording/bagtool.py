"""Bag writing and repair on top of rosbags (no rclpy): ``v2x-bag repair BAG``, ``v2x-bag info BAG``.

:class:`BagWriter` is the rosbags rosbag2 writer (metadata.yaml version 9, MCAP storage, ros2
profile, message definitions from the typestore, offered QoS recorded) with two changes to
the storage that make a bag survive SIGKILL up to its last chunk:

- the chunk size is a parameter (rosbags 0.11.9 closes a chunk only above a fixed 1 MiB), and
  a chunk can be closed on demand (:meth:`BagWriter.flush`, e.g. from a timer), and
- every closed chunk is flushed from Python's buffer to the operating system at once, so a
  killed process loses at most the chunk it was filling.

Each channel's metadata carries ``offered_qos_profiles`` and ``topic_type_hash`` as rosbag2's
own MCAP plugin writes them (rosbags writes only the first), so that a repaired bag keeps its
type hashes.

``repair`` scans a cut MCAP file (:func:`v2x_bringup.recording.core.bagio.scan_mcap`), keeps every message
of every complete chunk and rewrites them, byte for byte and with their log times, into a
complete MCAP file with summary and a new metadata.yaml. The cut original is kept as
``<name>.mcap.cut`` (or removed with ``--no-backup``).
"""

from __future__ import annotations

import mmap
import os
import shutil
import sys
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from io import BytesIO
from pathlib import Path
from typing import Any, cast

from rosbags.interfaces import Connection, ConnectionExtRosbag2, Qos
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.rosbag2.errors import ReaderError, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import (
    DECOMPRESSORS,
    Channel,
    McapWriter,
    write_channel,
    write_string,
)
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore
from v2x_msgs_py.startup import ArgumentParser

from ..errors import BagError, McapFormatError
from .core.bagio import DEFAULT_CHUNK_SIZE_BYTES, MAX_CHUNK_SIZE_BYTES, McapScan, scan_mcap

#: The typestore of every bag of this project (ROS 2 Jazzy message definitions and hashes).
TYPESTORE_ID = Stores.ROS2_JAZZY

_TYPESTORE: Typestore | None = None


def typestore() -> Typestore:
    """The (cached) ROS 2 Jazzy typestore."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(TYPESTORE_ID)
    return _TYPESTORE


class _FlushingMcapStorage(McapWriter):
    """rosbags' MCAP storage with a chunk size knob, flush-on-close and type hashes."""

    chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES

    def __init__(self, path: Path, compression: Any) -> None:
        super().__init__(path, compression)
        self.chunks_closed = 0
        #: time.monotonic() of the first message of the pending chunk (None: no pending message)
        self.pending_since: float | None = None
        self.durable_counts: dict[int, int] = defaultdict(int)
        self.bytes_flushed = 0

    def add_connection(self, connection: Connection, offered_qos_profiles: str) -> None:
        metadata = BytesIO()
        write_string(metadata, "offered_qos_profiles")
        write_string(metadata, offered_qos_profiles)
        write_string(metadata, "topic_type_hash")
        write_string(metadata, connection.digest)
        ext = cast(ConnectionExtRosbag2, connection.ext)
        self.channels.append(
            Channel(connection.id, connection.msgtype, connection.topic, ext.serialization_format, metadata.getvalue())
        )
        self.channel_stats[connection.id] = 0
        write_channel(self.chunk.bio, self.channels[-1], self.schemas)

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        if self.pending_since is None:
            self.pending_since = time.monotonic()
        super().write(connection, timestamp, data)
        if self.chunk.bio.tell() >= self.chunk_size_bytes:
            self.close_chunk()

    def close_chunk(self) -> None:
        pending = {cid: len(msgs) for cid, msgs in self.chunk.msgs.items()}
        super().close_chunk()
        self.bio.flush()
        self.chunks_closed += 1
        self.pending_since = None
        for cid, n in pending.items():
            self.durable_counts[cid] += n
        self.bytes_flushed = self.bio.tell()

    @property
    def pending_messages(self) -> int:
        return sum(len(m) for m in self.chunk.msgs.values())


class BagWriter(Writer):
    """rosbag2 writer, version 9, MCAP storage with SIGKILL-safe chunking (see the module doc)."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _FlushingMcapStorage}  # noqa: RUF012

    def __init__(self, path: Path | str, *, chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES) -> None:
        if not 1 <= chunk_size_bytes <= MAX_CHUNK_SIZE_BYTES:
            raise BagError(f"chunk_size_bytes={chunk_size_bytes} must be in [1, {MAX_CHUNK_SIZE_BYTES}]")
        super().__init__(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.chunk_size_bytes = chunk_size_bytes

    def open(self) -> None:
        super().open()
        self._storage().chunk_size_bytes = self.chunk_size_bytes

    def _storage(self) -> _FlushingMcapStorage:
        if not isinstance(self.storage, _FlushingMcapStorage):
            raise BagError(f"bag {self.path} is not open")
        return self.storage

    def add_topic(
        self, topic: str, msgtype: str, offered_qos_profiles: Sequence[Qos] = (), *, rihs01: str | None = None
    ) -> Connection:
        """Add a connection with the Jazzy message definition of ``msgtype`` embedded."""
        ts = typestore()
        if msgtype not in ts.fielddefs:
            raise BagError(f"message type {msgtype!r} of topic {topic!r} is not in the {TYPESTORE_ID.value} typestore")
        msgdef, _ = ts.generate_msgdef(msgtype, ros_version=2)
        return self.add_connection(
            topic,
            msgtype,
            msgdef=msgdef,
            rihs01=rihs01 or ts.hash_rihs01(msgtype),
            offered_qos_profiles=list(offered_qos_profiles),
        )

    def flush(self, *, older_than_s: float = 0.0) -> bool:
        """Close the pending chunk if it holds messages (they are then on disk), or with
        ``older_than_s`` only if its first message was written longer ago; True if it did."""
        storage = self._storage()
        since = storage.pending_since
        if storage.pending_messages and (older_than_s <= 0.0 or (since is not None
                                                                  and time.monotonic() - since >= older_than_s)):
            storage.close_chunk()
            return True
        return False

    @property
    def chunks_closed(self) -> int:
        return self._storage().chunks_closed if self.storage else 0

    def durable_counts(self) -> dict[str, int]:
        """Messages per topic inside closed (flushed) chunks."""
        if not isinstance(self.storage, _FlushingMcapStorage):
            return {}
        out: dict[str, int] = defaultdict(int)
        for conn in self.connections:
            out[conn.topic] += self.storage.durable_counts.get(conn.id, 0)
        return dict(out)

    @property
    def bytes_flushed(self) -> int:
        return self._storage().bytes_flushed if self.storage else 0


# --------------------------------------------------------------------------- locating and opening bags
def bag_files(bag: Path) -> tuple[Path, Path]:
    """(bag directory, its single .mcap file) for a bag directory or an .mcap path."""
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (the path does not exist)")
    if bag.is_file():
        if bag.suffix != ".mcap":
            raise BagError(f"{bag}: not a bag directory nor an .mcap file")
        return bag.parent, bag
    mcaps = sorted(bag.glob("*.mcap"))
    if not mcaps:
        raise BagError(f"{bag}: the bag directory holds no .mcap file")
    if len(mcaps) > 1:
        raise BagError(
            f"{bag}: the bag directory holds {len(mcaps)} .mcap files ({[m.name for m in mcaps]}); one expected"
        )
    return bag, mcaps[0]


def metadata_problem(bag_dir: Path) -> str | None:
    """Why ``bag_dir/metadata.yaml`` is unusable (None if it reads as rosbag2 metadata naming
    the bag's storage files): missing, not UTF-8 YAML, or without ``rosbag2_bagfile_information``."""
    import yaml

    meta = bag_dir / "metadata.yaml"
    if not meta.exists():
        return f"{meta}: missing"
    try:
        data = yaml.safe_load(meta.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        return f"{meta}: cannot be read: {' '.join(str(exc).split())[:160]}"
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        return f"{meta}: not rosbag2 metadata (no rosbag2_bagfile_information mapping)"
    files = info.get("relative_file_paths")
    if not isinstance(files, list) or not all(isinstance(f, str) and (bag_dir / f).exists() for f in files):
        return f"{meta}: relative_file_paths={files!r} does not name the bag's files"
    return None


def open_reader(bag: Path) -> Reader:
    """An open rosbags Reader, or a :class:`BagError` naming the file and what is wrong."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (the path does not exist)")
    if bag.is_dir():
        problem = metadata_problem(bag)
        if problem is not None:
            has_mcap = bool(list(bag.glob("*.mcap")))
            hint = f"; `v2x-bag repair {bag}` rebuilds it from the MCAP" if has_mcap else ""
            if problem.endswith(": missing"):
                hint = " (an unfinished recording? run `v2x-bag repair` on it)" if has_mcap else ""
                raise BagError(f"{bag}: missing metadata.yaml{hint}")
            raise BagError(f"{problem}{hint}")
    try:
        reader = Reader(bag)
        reader.open()
    except (ReaderError, OSError, KeyError, ValueError, AssertionError, TypeError, AttributeError) as exc:
        detail = " ".join((str(exc) or type(exc).__name__).split())
        hint = " (a cut recording? run `v2x-bag repair` on it)" if "magic" in detail or "Truncated" in detail else ""
        where = bag
        if bag.is_dir():
            mcaps = sorted(bag.glob("*.mcap"))
            where = mcaps[0] if len(mcaps) == 1 else bag
        raise BagError(f"{where}: cannot be read: {detail}{hint}") from None
    return reader


def _iter_messages(bag: Path | str, topics: Sequence[str] | None) -> Iterator[tuple[Any, int, Any]]:
    """(connection, log time [ns], serialized data) of every message of ``topics`` (all if
    None; a missing topic is a :class:`BagError`), in log-time order; the reader is closed at
    the end."""
    reader = open_reader(Path(bag))
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if topics is not None:
            missing = sorted(set(topics) - {c.topic for c in conns})
            if missing:
                raise BagError(f"{bag}: missing topics {missing}")
        for conn, t_ns, data in reader.messages(connections=conns):
            yield conn, int(t_ns), data
    finally:
        reader.close()


def iter_raw(bag: Path | str, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time [ns], serialized bytes) of every message of ``topics`` (all if None),
    in log-time order."""
    for conn, t_ns, data in _iter_messages(bag, topics):
        yield conn.topic, t_ns, bytes(data)


def iter_decoded(bag: Path | str, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """Like :func:`iter_raw` with each message deserialised by the Jazzy typestore (duck-typed
    like an rclpy message: feed it to ``v2x_msgs_py.conversions.*_from_ros``)."""
    ts = typestore()
    for conn, t_ns, data in _iter_messages(bag, topics):
        yield conn.topic, t_ns, ts.deserialize_cdr(data, conn.msgtype)


def _scan_file(path: Path) -> McapScan:
    size = path.stat().st_size
    if size == 0:
        raise McapFormatError(f"{path}: the file is empty (0 bytes)")
    problem = ""
    scan: McapScan | None = None
    with path.open("rb") as f:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            scan = scan_mcap(memoryview(mm), decompressors=cast(Mapping[str, Any], DECOMPRESSORS))
        except McapFormatError as exc:
            problem = str(exc)
        # Views into the map die with the scan's frames; only then can it close.
        try:
            mm.close()
        except BufferError:
            pass
    if scan is None:
        raise McapFormatError(f"{path}: {problem}")
    return scan


# --------------------------------------------------------------------------- repair
def repair(bag: Path | str, *, force: bool = False, backup: bool = True) -> dict[str, Any]:
    """Rebuild a complete bag from a cut MCAP file; returns a report dict.

    Keeps every message of every complete chunk, in file order, with its log time and its
    serialized bytes unchanged. A complete bag (footer present and a readable metadata.yaml) is
    left alone unless ``force``; a bag whose metadata.yaml is missing or unreadable is rebuilt
    from its MCAP file (``metadata_problem`` in the report names what was wrong).
    """
    bag_dir, mcap_path = bag_files(Path(bag))
    scan = _scan_file(mcap_path)
    if scan.profile != "ros2":
        raise BagError(f"{mcap_path}: MCAP profile {scan.profile!r}, expected 'ros2'")
    meta_problem = metadata_problem(bag_dir)
    if meta_problem is None and scan.complete:
        try:  # what rosbags itself refuses in a metadata.yaml that parses
            open_reader(bag_dir).close()
        except BagError as exc:
            meta_problem = str(exc)
    has_meta = meta_problem is None
    report: dict[str, Any] = {
        "bag": str(bag_dir),
        "file": str(mcap_path),
        "file_bytes": scan.file_size,
        "kept_bytes": scan.valid_end,
        "chunks": scan.n_chunks,
        "stop_reason": scan.stop_reason,
        "was_complete": bool(scan.complete and has_meta),
        "metadata_problem": meta_problem or "",
        "counts": scan.counts_by_topic(),
        "repaired": False,
    }
    if scan.complete and has_meta and not force:
        return report
    if not scan.channels:
        raise BagError(
            f"{mcap_path}: no complete chunk with a channel before offset {scan.valid_end} ({scan.stop_reason})"
        )
    tmp_dir = bag_dir.parent / f".{bag_dir.name}.repair"
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    writer = BagWriter(tmp_dir)
    writer.open()
    try:
        conns: dict[int, Connection] = {}
        ts = typestore()
        for cid, ch in sorted(scan.channels.items()):
            schema = scan.schemas.get(ch.schema_id)
            if schema is None:
                raise BagError(
                    f"{mcap_path}: channel {ch.topic!r} names schema {ch.schema_id}, which is not in the file"
                )
            qos = parse_qos(ch.metadata.get("offered_qos_profiles", "") or [])
            rihs01 = ch.metadata.get("topic_type_hash") or (
                ts.hash_rihs01(schema.name) if schema.name in ts.fielddefs else ""
            )
            if not rihs01:
                raise BagError(f"{mcap_path}: channel {ch.topic!r} ({schema.name}) has no type hash and no known type")
            conns[cid] = writer.add_connection(
                ch.topic,
                schema.name,
                msgdef=schema.data.decode("utf-8"),
                rihs01=rihs01,
                serialization_format=ch.message_encoding,
                offered_qos_profiles=qos,
            )
        for m in scan.messages:
            if m.channel_id in conns:
                writer.write(conns[m.channel_id], m.log_time_ns, m.data)
        writer.set_custom_data("repaired_by", "v2x-bag repair")
        writer.set_custom_data("repaired_from", f"{mcap_path.name}: {scan.valid_end} of {scan.file_size} bytes")
        writer.close()
    except BaseException:
        writer.abort()
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    new_mcap = tmp_dir / f"{tmp_dir.name}.mcap"
    if backup:
        os.replace(mcap_path, mcap_path.with_name(mcap_path.name + ".cut"))
    os.replace(new_mcap, mcap_path)
    # metadata.yaml names the storage file: point it at the original name.
    meta_text = (tmp_dir / "metadata.yaml").read_text("utf-8").replace(new_mcap.name, mcap_path.name)
    tmp_meta = bag_dir / "metadata.yaml.tmp"
    tmp_meta.write_text(meta_text, "utf-8")
    os.replace(tmp_meta, bag_dir / "metadata.yaml")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    report["repaired"] = True
    return report


# --------------------------------------------------------------------------- info
def info(bag: Path | str) -> dict[str, Any]:
    """Topics, types, counts, QoS and times of a finished bag (or of a cut file, by scanning)."""
    bag = Path(bag)
    bag_dir, mcap_path = bag_files(bag)
    meta_problem = metadata_problem(bag_dir)
    if meta_problem is not None or not _scan_tail_ok(mcap_path):
        scan = _scan_file(mcap_path)
        what = f"incomplete recording ({scan.stop_reason})" if not scan.complete else meta_problem
        return {
            "bag": str(bag_dir),
            "complete": False,
            "note": f"{what}; `v2x-bag repair {bag_dir}` rebuilds it",
            "chunks": scan.n_chunks,
            "message_count": len(scan.messages),
            "topics": {t: {"count": n} for t, n in sorted(scan.counts_by_topic().items())},
        }
    reader = open_reader(bag_dir)
    try:
        topics: dict[str, Any] = {}
        for c in reader.connections:
            ext = cast(ConnectionExtRosbag2, c.ext)
            topics[c.topic] = {
                "type": c.msgtype,
                "count": c.msgcount,
                "qos": [
                    f"{q.reliability.name.lower()}/{q.durability.name.lower()}/depth {q.depth}"
                    for q in ext.offered_qos_profiles
                ],
            }
        return {
            "bag": str(bag_dir),
            "complete": True,
            "message_count": reader.message_count,
            "start_time_ns": reader.start_time,
            "duration_s": reader.duration / 1e9,
            "topics": topics,
        }
    finally:
        reader.close()


def _scan_tail_ok(path: Path) -> bool:
    size = path.stat().st_size
    if size < 45:
        return False
    with path.open("rb") as f:
        f.seek(-8, os.SEEK_END)
        return f.read(8) == b"\x89MCAP0\r\n"


def _print_info(data: Mapping[str, Any]) -> None:
    print(f"bag:        {data['bag']}")
    print(f"complete:   {data['complete']}")
    if "note" in data:
        print(f"note:       {data['note']}")
    if "duration_s" in data:
        print(f"duration:   {data['duration_s']:.3f} s")
    print(f"messages:   {data['message_count']}")
    width = max([len(t) for t in data["topics"]] + [5])
    for topic, t in data["topics"].items():
        extra = f"  {t['type']}  {', '.join(t['qos'])}" if "type" in t else ""
        print(f"  {topic:<{width}}  {t['count']:>8}{extra}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(prog="v2x-bag", description="Inspect and repair v2x MCAP bags.")
    sub = parser.add_subparsers(dest="command", required=True)
    p_repair = sub.add_parser("repair", help="rebuild the MCAP summary and metadata.yaml of a cut bag")
    p_repair.add_argument("bag", type=Path)
    p_repair.add_argument("--force", action="store_true", help="rewrite even a complete bag")
    p_repair.add_argument("--no-backup", action="store_true", help="do not keep the cut file as <name>.mcap.cut")
    p_info = sub.add_parser("info", help="topics, types, counts and QoS of a bag")
    p_info.add_argument("bag", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "repair":
            report = repair(args.bag, force=args.force, backup=not args.no_backup)
            if report["was_complete"] and not report["repaired"]:
                print(f"{report['bag']}: complete, nothing to repair (use --force to rewrite)")
            else:
                total = sum(report["counts"].values())
                why = f"; {report['metadata_problem']}" if report["metadata_problem"] else ""
                print(
                    f"{report['bag']}: repaired: kept {total} messages in {report['chunks']} chunks "
                    f"({report['kept_bytes']} of {report['file_bytes']} bytes; stopped at: {report['stop_reason']}"
                    f"{why})"
                )
                for topic, n in sorted(report["counts"].items()):
                    print(f"  {topic}: {n}")
        else:
            _print_info(info(args.bag))
    except (BagError, WriterError, OSError) as exc:
        print(f"v2x-bag: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
