"""Reading logs: MCAP files read as one time-ordered stream, with or without a summary.

Files are ros2-profile MCAP: `ros2msg` schemas, `cdr` messages, `offered_qos_profiles` channel
metadata, zstd chunks. Files without a summary (a recorder that was killed) are read record by
record up to the last complete chunk.
"""

from __future__ import annotations

import heapq
import io
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk


from matlens.schemas import REGISTRY, Registry

from matlens.flows.errors import LogError

MAGIC = b"\x89MCAP0\r\n"
PROVENANCE = "matlens.provenance"
RECORD_HEAD = struct.Struct("<BQ")


@dataclass
class LogMessage:
    """One message of a log, undecoded; `decode()` gives the typed object."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    schema: Schema | None
    channel: Channel
    source: Path
    registry: Registry | None = None  # the reader's own types; None: a private layer per call

    def decode(self, registry: Registry | None = None):
        """The typed message; a foreign schema is learnt by the reader's registry, never the global one."""
        registry = registry or self.registry or REGISTRY.layer()
        if self.type not in registry:
            if self.schema is None or self.schema.encoding != "ros2msg":
                raise LogError(f"{self.source}: channel {self.topic} has no ros2msg schema, so matlens cannot decode it.")
            registry.add_schema_text(self.type, self.schema.data.decode())
        try:
            return registry.decode(self.type, self.data)
        except ValueError as exc:
            raise LogError(f"{self.source}: message on {self.topic} at {self.log_time} ns cannot be decoded: {exc}.") from None



# ---- scanning (files with or without a summary) -----------------------------------------

@dataclass
class Scan:
    """What a record-by-record pass over a file found; `stop` says why it ended early."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    complete_chunks: int = 0
    readable_bytes: int = 0
    ended_cleanly: bool = False
    stop: str = ""


def check_magic(path: Path) -> None:
    """Raise LogError unless `path` starts like an MCAP file (a cut-short magic is allowed)."""
    if not path.exists():
        raise LogError(f"{path} does not exist.")
    if path.is_dir():
        raise LogError(f"{path} is a directory, not an MCAP file.")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)]:
        raise LogError(f"{path} is not an MCAP file (its first bytes are not the MCAP magic).")


def scan_messages(path: Path, scan: Scan) -> Iterator[Message]:
    """Yield every message of every complete record, stopping at the first cut or corrupt one.

    Messages inside one chunk are yielded in log-time order; chunks in file order.
    """
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            scan.stop = "the file ends inside the MCAP magic"
            return
        pos = len(MAGIC)
        while True:
            head = f.read(RECORD_HEAD.size)
            if len(head) < RECORD_HEAD.size:
                scan.stop = f"the file ends at byte {pos} without a footer"
                return
            opcode, length = RECORD_HEAD.unpack(head)
            body = f.read(length) if length <= (1 << 32) else b""
            if len(body) < length:
                scan.stop = f"the record at byte {pos} is cut short (the file ends inside it)"
                return
            try:
                records = _records_of(opcode, body)
            except Exception as exc:  # a corrupt record: bad CRC, bad compression, bad lengths
                scan.stop = f"the record at byte {pos} is corrupt ({type(exc).__name__})"
                return
            pos += RECORD_HEAD.size + length
            messages = []
            for rec in records:
                if isinstance(rec, Header):
                    scan.header = rec
                elif isinstance(rec, Schema):
                    scan.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    scan.channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    scan.metadata.append(rec)
                elif isinstance(rec, Message):
                    messages.append(rec)
            if opcode == Opcode.CHUNK:
                scan.complete_chunks += 1
                messages.sort(key=lambda m: m.log_time)
            scan.readable_bytes = pos
            yield from messages
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                scan.ended_cleanly = True
                return


def _records_of(opcode: int, body: bytes) -> list:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(stream), validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    reader = {Opcode.HEADER: Header.read, Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read,
              Opcode.METADATA: Metadata.read}.get(opcode)
    return [reader(stream)] if reader else []


def read_summary(f) -> object | None:
    try:
        f.seek(0)
        return SeekingReader(f).get_summary()
    except Exception:  # no footer, bad summary offsets: treat as a file without summary
        return None


# ---- reading ----------------------------------------------------------------------------

class LogReader:
    """Any number of MCAP files (a session and its sidecars) read as one stream in log-time order."""

    def __init__(self, paths: Iterable[str | Path], registry: Registry | None = None):
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise LogError("no log files given.")
        for p in self.paths:
            check_magic(p)
        self.registry = registry if registry is not None else REGISTRY.layer()  # owns the types it learns

    def messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                 end: int | None = None) -> Iterator[LogMessage]:
        """Messages with `start <= log_time < end` on `topics` (all when None), merged by log time."""
        topic_set = set(topics) if topics is not None else None
        streams = [self._file_messages(p, topic_set, start, end) for p in self.paths]
        return heapq.merge(*streams, key=lambda m: m.log_time)

    def decoded(self, topics: Iterable[str] | None = None, start: int | None = None,
                end: int | None = None) -> Iterator[tuple[LogMessage, object]]:
        for m in self.messages(topics, start, end):
            yield m, m.decode(self.registry)

    def _file_messages(self, path: Path, topics, start, end) -> Iterator[LogMessage]:
        with open(path, "rb") as f:
            summary = read_summary(f)
            if summary is not None and summary.chunk_indexes:
                reader = SeekingReader(f)
                for schema, channel, msg in reader.iter_messages(
                        topics=sorted(topics) if topics is not None else None,
                        starting_at=start, ending_before=end, log_time_order=True):
                    yield log_message(schema, channel, msg, path, self.registry)
                return
        scan = Scan()
        for msg in scan_messages(path, scan):
            channel = scan.channels.get(msg.channel_id)
            if channel is None or (topics is not None and channel.topic not in topics):
                continue
            if (start is not None and msg.log_time < start) or (end is not None and msg.log_time >= end):
                continue
            yield log_message(scan.schemas.get(channel.schema_id), channel, msg, path, self.registry)


def log_message(schema, channel, msg, path, registry: Registry | None = None) -> LogMessage:
    return LogMessage(channel.topic, schema.name if schema else "", msg.log_time, msg.publish_time,
                      msg.sequence, msg.data, schema, channel, path, registry)

