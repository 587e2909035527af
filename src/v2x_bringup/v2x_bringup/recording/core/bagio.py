"""MCAP record scanning for bags cut short (standard library only, no ROS, no rosbags).

An MCAP file (https://mcap.dev/spec) is the magic ``\\x89MCAP0\\r\\n``, then records
``opcode (u8) | length (u64 LE) | body``: a Header, the data section (Schema, Channel,
Message, Chunk, MessageIndex... records), DataEnd, an optional summary section, the Footer and
the magic again. The recorder writes every message inside a Chunk (opcode 0x06) and flushes
each chunk to the file as soon as it is closed, so a recorder killed with SIGKILL leaves a file
whose records are complete up to the last flushed chunk, followed by at most one partial record.

:func:`scan_mcap` walks such a file from its start, keeps every complete record, decodes the
chunks (schemas, channels and messages inside them) and stops at the first incomplete or
inconsistent record. The shell (``v2x-bag repair``) then rewrites the messages into a complete
bag. Decompression is injected (``decompressors``) so that this module needs no codec library;
the recorder writes uncompressed chunks.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ...errors import McapFormatError

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Default chunk size of the recorder [bytes]: a SIGKILL loses at most this much (plus the
#: flush period).
DEFAULT_CHUNK_SIZE_BYTES = 256 * 1024
#: rosbags' McapWriter closes a chunk above this size whatever ours is [bytes].
MAX_CHUNK_SIZE_BYTES = 2**20

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_DATA_END = 0x0F

Decompressor = Callable[[bytes, int], bytes]

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed_size, uncompressed_crc


@dataclass(frozen=True)
class McapSchema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class McapChannel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class McapMessage:
    channel_id: int
    sequence: int
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class McapScan:
    """What :func:`scan_mcap` found.

    ``valid_end`` is the file offset just after the last complete record kept (for a cut
    file: the end of the last complete chunk or top-level record); ``complete`` says the
    footer and the closing magic were found; ``stop_reason`` explains where the scan stopped.
    """

    profile: str = ""
    library: str = ""
    schemas: dict[int, McapSchema] = field(default_factory=dict)
    channels: dict[int, McapChannel] = field(default_factory=dict)
    messages: list[McapMessage] = field(default_factory=list)
    n_chunks: int = 0
    valid_end: int = 0
    file_size: int = 0
    complete: bool = False
    stop_reason: str = ""

    def counts_by_topic(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for m in self.messages:
            topic = self.channels[m.channel_id].topic if m.channel_id in self.channels else f"<channel {m.channel_id}>"
            counts[topic] = counts.get(topic, 0) + 1
        return counts


class _Cursor:
    """Reads little-endian fields from a bytes-like body; raises IndexError when short."""

    def __init__(self, buf: bytes | memoryview) -> None:
        self.buf = memoryview(buf)
        self.pos = 0

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise IndexError(f"need {n} bytes at {self.pos}, have {len(self.buf) - self.pos}")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int(_U16.unpack(self.take(2))[0])

    def u32(self) -> int:
        return int(_U32.unpack(self.take(4))[0])

    def u64(self) -> int:
        return int(_U64.unpack(self.take(8))[0])

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode("utf-8")

    def prefixed_bytes(self) -> bytes:
        return bytes(self.take(self.u32()))

    def string_map(self) -> dict[str, str]:
        body = _Cursor(self.take(self.u32()))
        out: dict[str, str] = {}
        while body.pos < len(body.buf):
            key = body.string()
            out[key] = body.string()
        return out


def _parse_schema(body: memoryview) -> McapSchema:
    c = _Cursor(body)
    return McapSchema(c.u16(), c.string(), c.string(), c.prefixed_bytes())


def _parse_channel(body: memoryview) -> McapChannel:
    c = _Cursor(body)
    return McapChannel(c.u16(), c.u16(), c.string(), c.string(), c.string_map())


def _parse_message(body: memoryview) -> McapMessage:
    if len(body) < _MSG_HEAD.size:
        raise IndexError(f"message record of {len(body)} bytes is shorter than its {_MSG_HEAD.size}-byte head")
    cid, seq, log_t, pub_t = _MSG_HEAD.unpack(body[: _MSG_HEAD.size])
    return McapMessage(int(cid), int(seq), int(log_t), int(pub_t), bytes(body[_MSG_HEAD.size :]))


def _records(buf: memoryview, start: int) -> tuple[list[tuple[int, int, memoryview]], int, str]:
    """Every complete record (opcode, offset, body) from ``start``, the offset after the last
    one and why it stopped ('' at the end of ``buf``)."""
    out: list[tuple[int, int, memoryview]] = []
    pos = start
    while True:
        rec, why = _next_record(buf, pos)
        if rec is None:
            return out, pos, why
        out.append(rec)
        pos = rec[1] + 9 + len(rec[2])


def _scan_chunk(
    body: memoryview, offset: int, decompressors: Mapping[str, Decompressor]
) -> tuple[list[McapMessage], dict[int, McapSchema], dict[int, McapChannel]]:
    c = _Cursor(body)
    _start, _end, size, crc = _CHUNK_HEAD.unpack(c.take(_CHUNK_HEAD.size))
    compression = c.string()
    compressed = bytes(c.take(c.u64()))
    if compression not in decompressors:
        raise McapFormatError(
            f"chunk at offset {offset} uses compression {compression!r}; known: {sorted(decompressors)}"
        )
    raw = decompressors[compression](compressed, int(size))
    if len(raw) != size:
        raise ValueError(f"chunk at offset {offset} decompresses to {len(raw)} bytes, expected {size}")
    if crc and zlib.crc32(raw) != crc:
        raise ValueError(f"chunk at offset {offset} fails its CRC check")
    inner, end, why = _records(memoryview(raw), 0)
    if why or end != len(raw):
        raise ValueError(f"chunk at offset {offset} holds a malformed record: {why}")
    msgs: list[McapMessage] = []
    schemas: dict[int, McapSchema] = {}
    channels: dict[int, McapChannel] = {}
    for op, _off, rec in inner:
        if op == OP_SCHEMA:
            s = _parse_schema(rec)
            schemas[s.id] = s
        elif op == OP_CHANNEL:
            ch = _parse_channel(rec)
            channels[ch.id] = ch
        elif op == OP_MESSAGE:
            msgs.append(_parse_message(rec))
    return msgs, schemas, channels


def _identity(data: bytes, _size: int) -> bytes:
    return data


def scan_mcap(buf: bytes | memoryview, *, decompressors: Mapping[str, Decompressor] | None = None) -> McapScan:
    """Scan an MCAP file held in ``buf`` (bytes or a memory map) from its start.

    Keeps schemas, channels and messages of every complete record (a chunk counts only if it
    is whole and decodes); stops at the first cut or malformed record, at DataEnd or at the
    Footer. Raises :class:`McapFormatError` if ``buf`` is not MCAP at all (bad magic, no
    Header record). ``decompressors`` maps a chunk compression name to a function
    (data, uncompressed_size) -> bytes; ``""`` (uncompressed) is always known.
    """
    view = memoryview(buf)
    codecs: dict[str, Decompressor] = {"": _identity, **(decompressors or {})}
    scan = McapScan(file_size=len(view))
    if len(view) == 0:
        raise McapFormatError("the file is empty (0 bytes)")
    if bytes(view[: len(MCAP_MAGIC)]) != MCAP_MAGIC:
        raise McapFormatError(f"the file does not start with the MCAP magic (first bytes {bytes(view[:8])!r})")
    pos = len(MCAP_MAGIC)
    first = True
    while True:
        rec, why = _next_record(view, pos)
        if rec is None:
            if first:
                raise McapFormatError(f"the file has no complete MCAP Header record after its magic ({why})")
            scan.stop_reason = why or "end of file without DataEnd or Footer"
            return scan
        op, offset, body = rec
        rec_end = offset + 9 + len(body)
        if first:
            if op != OP_HEADER:
                raise McapFormatError(f"the first record is 0x{op:02x}, not an MCAP Header")
            try:
                header = _Cursor(body)
                scan.profile, scan.library = header.string(), header.string()
            except (IndexError, UnicodeDecodeError) as exc:
                raise McapFormatError(f"the MCAP Header record is malformed: {exc}") from None
            first = False
            scan.valid_end = pos = rec_end
            continue
        try:
            if op == OP_SCHEMA:
                s = _parse_schema(body)
                scan.schemas[s.id] = s
            elif op == OP_CHANNEL:
                ch = _parse_channel(body)
                scan.channels[ch.id] = ch
            elif op == OP_MESSAGE:
                scan.messages.append(_parse_message(body))
            elif op == OP_CHUNK:
                msgs, schemas, channels = _scan_chunk(body, offset, codecs)
                scan.schemas.update(schemas)
                scan.channels.update(channels)
                scan.messages.extend(msgs)
                scan.n_chunks += 1
        except McapFormatError:
            raise
        except (IndexError, ValueError, UnicodeDecodeError) as exc:
            scan.stop_reason = f"malformed record 0x{op:02x} at offset {offset}: {exc}"
            return scan
        scan.valid_end = pos = rec_end
        if op in (OP_DATA_END, OP_FOOTER):
            # Complete = a Footer record (29 bytes) and the closing magic end the file.
            tail = bytes(view[-(29 + len(MCAP_MAGIC)) :])
            scan.complete = len(tail) == 29 + len(MCAP_MAGIC) and tail[0] == OP_FOOTER and tail[29:] == MCAP_MAGIC
            scan.stop_reason = "data end" if op == OP_DATA_END else "footer"
            return scan


def _next_record(buf: memoryview, pos: int) -> tuple[tuple[int, int, memoryview] | None, str]:
    """The complete record at ``pos`` or (None, why not)."""
    n = len(buf)
    if pos >= n:
        return None, ""
    if pos + 9 > n:
        return None, f"partial record head at offset {pos} ({n - pos} of 9 bytes)"
    op = buf[pos]
    (length,) = _U64.unpack(buf[pos + 1 : pos + 9])
    end = pos + 9 + int(length)
    if end > n:
        return None, f"record 0x{op:02x} at offset {pos} is cut ({n - pos - 9} of {length} body bytes)"
    return (op, pos, buf[pos + 9 : end]), ""


__all__ = [
    "DEFAULT_CHUNK_SIZE_BYTES",
    "MAX_CHUNK_SIZE_BYTES",
    "MCAP_MAGIC",
    "McapChannel",
    "McapMessage",
    "McapScan",
    "McapSchema",
    "scan_mcap",
]
