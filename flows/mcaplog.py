"""The log: MCAP files read as one time-ordered stream, and the writer of sessions and sidecars.

Files are ros2-profile MCAP: `ros2msg` schemas, `cdr` messages, `offered_qos_profiles` channel
metadata, zstd chunks. A writer works under `<name>.partial` and renames on `close()`, so a
file without the `.partial` suffix is always whole. Files without a summary (a recorder that
was killed) are read record by record up to the last complete chunk.
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from schemas import REGISTRY, Registry

from .errors import UserError
from .mcapwriter import McapFileWriter

MAGIC = b"\x89MCAP0\r\n"
PROVENANCE = "matlens.provenance"
# rosbag2's default QoS (reliable, volatile, keep-last) as it writes it into MCAP channel metadata.
QOS_DEFAULT = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)
_RECORD_HEAD = struct.Struct("<BQ")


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

    def decode(self, registry: Registry = REGISTRY):
        if self.type not in registry:
            if self.schema is None or self.schema.encoding != "ros2msg":
                raise UserError(f"{self.source}: channel {self.topic} has no ros2msg schema, so matlens cannot decode it.")
            registry.add_schema_text(self.type, self.schema.data.decode())
        try:
            return registry.decode(self.type, self.data)
        except ValueError as exc:
            raise UserError(f"{self.source}: message on {self.topic} at {self.log_time} ns cannot be decoded: {exc}.") from None


# ---- writing ----------------------------------------------------------------------------

class LogWriter:
    """Writes one ros2 MCAP file under a temporary name; `close()` makes it appear whole."""

    def __init__(self, path: str | Path, *, registry: Registry = REGISTRY, profile: str = "ros2",
                 chunk_size: int = 4 << 20, compression: str = "zstd"):
        from .session import code_version

        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._registry = registry
        self._file = open(self.partial, "wb")
        self._writer = McapFileWriter(self._file, profile=profile, library=f"matlens {code_version()}",
                                      chunk_size=chunk_size, compression="" if compression == "none" else compression)
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.closed = False

    def channel(self, topic: str, type_name: str, schema_text: str | None = None,
                metadata: dict[str, str] | None = None) -> int:
        """The channel id of `topic`, registering it (and its schema) on first use."""
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise ValueError(f"topic {topic} is already {known[1]}, cannot also carry {type_name}")
            return known[0]
        text = (schema_text if schema_text is not None else self._registry.schema_text(type_name)).encode()
        schema_id = self._schemas.get((type_name, text))
        if schema_id is None:
            schema_id = self._writer.register_schema(type_name, "ros2msg", text)
            self._schemas[(type_name, text)] = schema_id
        meta = {"offered_qos_profiles": QOS_DEFAULT} if metadata is None else dict(metadata)
        channel_id = self._writer.register_channel(topic, "cdr", schema_id, meta)
        self._channels[topic] = (channel_id, type_name)
        return channel_id

    def write(self, topic: str, type_name: str, msg, log_time: int, publish_time: int | None = None) -> None:
        """Write a message object (or its CDR bytes) with the log time of the frame it belongs to."""
        data = msg if isinstance(msg, (bytes, bytearray)) else self._registry.encode(type_name, msg)
        channel_id = self.channel(topic, type_name)
        self._add(channel_id, data, log_time, time.time_ns() if publish_time is None else publish_time)

    def copy(self, msg: LogMessage) -> None:
        """Copy a message from another log unchanged: schema text, channel metadata, times."""
        schema_text = msg.schema.data.decode() if msg.schema is not None else ""
        channel_id = self.channel(msg.topic, msg.type, schema_text, dict(msg.channel.metadata))
        self._add(channel_id, msg.data, msg.log_time, msg.publish_time, msg.sequence)

    def _add(self, channel_id: int, data: bytes, log_time: int, publish_time: int, sequence: int | None = None) -> None:
        seq = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = seq + 1
        self._writer.add_message(channel_id, log_time, data, publish_time, seq if sequence is None else sequence)
        self.messages += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self, provenance: dict | None = None) -> Path:
        """Finish the file, add its provenance record, and rename it to its final name."""
        if provenance is not None:
            self.add_metadata(PROVENANCE, {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                           for k, v in provenance.items()})
        self._finish()
        os.replace(self.partial, self.path)
        return self.path

    def abort(self) -> Path:
        """Finish what was written as a valid file, but keep the `.partial` name: not whole."""
        self._finish()
        return self.partial

    def flush(self) -> None:
        """Put everything written so far on disk (a killed writer then loses at most the open chunk)."""
        self._writer.flush()

    def _finish(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        elif not self.closed:
            self.close()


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
    """Raise UserError unless `path` starts like an MCAP file (a cut-short magic is allowed)."""
    if not path.exists():
        raise UserError(f"{path} does not exist.")
    if path.is_dir():
        raise UserError(f"{path} is a directory, not an MCAP file.")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)]:
        raise UserError(f"{path} is not an MCAP file (its first bytes are not the MCAP magic).")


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
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                scan.stop = f"the file ends at byte {pos} without a footer"
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            body = f.read(length) if length <= (1 << 32) else b""
            if len(body) < length:
                scan.stop = f"the record at byte {pos} is cut short (the file ends inside it)"
                return
            try:
                records = _records_of(opcode, body)
            except Exception as exc:  # a corrupt record: bad CRC, bad compression, bad lengths
                scan.stop = f"the record at byte {pos} is corrupt ({type(exc).__name__})"
                return
            pos += _RECORD_HEAD.size + length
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


def _summary_or_none(f) -> object | None:
    try:
        f.seek(0)
        return SeekingReader(f).get_summary()
    except Exception:  # no footer, bad summary offsets: treat as a file without summary
        return None


# ---- reading ----------------------------------------------------------------------------

class LogReader:
    """Any number of MCAP files (a session and its sidecars) read as one stream in log-time order."""

    def __init__(self, paths: Iterable[str | Path], registry: Registry = REGISTRY):
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise UserError("no log files given.")
        for p in self.paths:
            check_magic(p)
        self.registry = registry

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
            summary = _summary_or_none(f)
            if summary is not None and summary.chunk_indexes:
                reader = SeekingReader(f)
                for schema, channel, msg in reader.iter_messages(
                        topics=sorted(topics) if topics is not None else None,
                        starting_at=start, ending_before=end, log_time_order=True):
                    yield _log_message(schema, channel, msg, path)
                return
        scan = Scan()
        for msg in scan_messages(path, scan):
            channel = scan.channels.get(msg.channel_id)
            if channel is None or (topics is not None and channel.topic not in topics):
                continue
            if (start is not None and msg.log_time < start) or (end is not None and msg.log_time >= end):
                continue
            yield _log_message(scan.schemas.get(channel.schema_id), channel, msg, path)


def _log_message(schema, channel, msg, path) -> LogMessage:
    return LogMessage(channel.topic, schema.name if schema else "", msg.log_time, msg.publish_time,
                      msg.sequence, msg.data, schema, channel, path)


# ---- summaries ----------------------------------------------------------------------------

def summarize(path: str | Path) -> dict:
    """Channels, types, counts, rates, time span, bytes and provenance of one file.

    A file without a summary section is scanned: what is readable is reported, and
    `complete` is False with `problem` saying why.
    """
    path = Path(path)
    check_magic(path)
    out = {"path": str(path), "bytes": path.stat().st_size, "complete": True, "problem": ""}
    with open(path, "rb") as f:
        summary = _summary_or_none(f)
        if summary is not None:
            f.seek(0)
            reader = SeekingReader(f)
            header = reader.get_header()
            metadata = list(reader.iter_metadata())
            counts, spans = _channel_spans(f, summary)
            channels = {cid: (summary.schemas.get(ch.schema_id), ch) for cid, ch in summary.channels.items()}
            stats = summary.statistics
            out["chunks"] = len(summary.chunk_indexes)
            out["uncompressed_bytes"] = sum(c.uncompressed_size for c in summary.chunk_indexes)
            if stats is not None and not spans:
                counts = dict(stats.channel_message_counts)
    if summary is None:
        scan = Scan()
        counts, spans = {}, {}
        for msg in scan_messages(path, scan):
            counts[msg.channel_id] = counts.get(msg.channel_id, 0) + 1
            lo, hi = spans.get(msg.channel_id, (msg.log_time, msg.log_time))
            spans[msg.channel_id] = (min(lo, msg.log_time), max(hi, msg.log_time))
        header, metadata = scan.header, scan.metadata
        channels = {cid: (scan.schemas.get(ch.schema_id), ch) for cid, ch in scan.channels.items()}
        out.update(complete=False, chunks=scan.complete_chunks, readable_bytes=scan.readable_bytes,
                   problem=(("the summary section is unreadable" if scan.ended_cleanly else
                             f"no summary section ({scan.stop})") + f"; {scan.complete_chunks} complete chunks "
                            "are readable; `matlens repair` writes a valid copy"))
    out["profile"] = header.profile if header else ""
    out["library"] = header.library if header else ""
    rows = []
    for cid, (schema, ch) in sorted(channels.items(), key=lambda kv: kv[1][1].topic):
        n = counts.get(cid, 0)
        lo, hi = spans.get(cid, (None, None))
        rate = (n - 1) / ((hi - lo) / 1e9) if n > 1 and hi > lo else None
        rows.append({"topic": ch.topic, "type": schema.name if schema else "", "encoding": ch.message_encoding,
                     "count": n, "start_ns": lo, "end_ns": hi, "rate_hz": rate})
    out["channels"] = rows
    out["messages"] = sum(r["count"] for r in rows)
    starts = [r["start_ns"] for r in rows if r["start_ns"] is not None]
    ends = [r["end_ns"] for r in rows if r["end_ns"] is not None]
    out["start_ns"], out["end_ns"] = (min(starts), max(ends)) if starts else (None, None)
    out["metadata"] = [{"name": m.name, "data": dict(m.metadata)} for m in metadata]
    prov = next((m for m in out["metadata"] if m["name"] == PROVENANCE), None)
    out["provenance"] = _parse_provenance(prov["data"]) if prov else None
    return out


def channel_counts(path: str | Path) -> dict[str, int] | None:
    """{topic: message count} from a finished file's summary alone (None without a summary)."""
    path = Path(path)
    check_magic(path)
    with open(path, "rb") as f:
        summary = _summary_or_none(f)
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}


def _parse_provenance(data: dict[str, str]) -> dict:
    parsed = {}
    for k, v in data.items():
        try:
            parsed[k] = json.loads(v)
        except ValueError:
            parsed[k] = v
    return parsed


def _channel_spans(f, summary) -> tuple[dict[int, int], dict[int, tuple[int, int]]]:
    """Exact per-channel counts and first/last log times from the message index records."""
    counts: dict[int, int] = {}
    spans: dict[int, tuple[int, int]] = {}
    for ci in summary.chunk_indexes:
        if not ci.message_index_offsets:
            continue
        start = min(ci.message_index_offsets.values())
        f.seek(start)
        raw = f.read(ci.message_index_length)
        pos = 0
        while pos + 15 <= len(raw):
            opcode, length = _RECORD_HEAD.unpack_from(raw, pos)
            body = pos + _RECORD_HEAD.size
            if opcode == Opcode.MESSAGE_INDEX:
                channel_id, nbytes = struct.unpack_from("<HI", raw, body)
                times = struct.unpack_from(f"<{nbytes // 8}Q", raw, body + 6)[0::2]
                if times:
                    counts[channel_id] = counts.get(channel_id, 0) + len(times)
                    lo, hi = spans.get(channel_id, (min(times), max(times)))
                    spans[channel_id] = (min(lo, min(times)), max(hi, max(times)))
            pos = body + length
    return counts, spans


# ---- repair and bundle ------------------------------------------------------------------

def repair(src: str | Path, dst: str | Path) -> dict:
    """Write every message of every complete record of `src` (and its metadata) into a valid `dst`."""
    src, dst = Path(src), Path(dst)
    check_magic(src)
    if dst.resolve() == src.resolve():
        raise UserError("repair writes a new file: give an output path other than the input.")
    scan = Scan()
    messages = scan_messages(src, scan)
    first = next(messages, None)  # the header is read before the first message
    writer = LogWriter(dst, profile=scan.header.profile if scan.header else "ros2")
    count = 0
    for msg in _chain(first, messages):
        ch = scan.channels[msg.channel_id]
        writer.copy(_log_message(scan.schemas.get(ch.schema_id), ch, msg, src))
        count += 1
    for meta in scan.metadata:
        writer.add_metadata(meta.name, dict(meta.metadata))
    writer.close()
    return {"messages": count, "chunks": scan.complete_chunks, "stop": scan.stop if not scan.ended_cleanly else ""}


def _chain(first, rest):
    if first is not None:
        yield first
        yield from rest


def bundle(paths: list[Path], dst: Path) -> int:
    """Merge several logs into one self-contained ros2 MCAP, keeping each file's metadata."""
    reader = LogReader(paths)
    writer = LogWriter(dst)
    n = 0
    try:
        for msg in reader.messages():
            writer.copy(msg)
            n += 1
        for p in paths:
            for meta in summarize(p)["metadata"]:
                writer.add_metadata(meta["name"], {**meta["data"], "source": p.name} if meta["name"] == PROVENANCE
                                    else meta["data"])
    except ValueError as exc:
        writer.abort()
        raise UserError(f"cannot bundle: {exc}.") from None
    writer.close()
    return n
