"""Reading logs: MCAP files read as one time-ordered stream, with or without a summary.

Files are ros2-profile MCAP: `ros2msg` schemas, `cdr` messages, `offered_qos_profiles` channel
metadata, zstd chunks. Files without a summary (a recorder that was killed) are read record by
record up to the last complete chunk.
"""

from __future__ import annotations

import hashlib
import heapq
from collections import deque
from concurrent.futures import ThreadPoolExecutor
import io
import mmap
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import lz4.frame
import zstandard

try:  # ISA-L's crc32 is the same CRC at about ten times zlib's speed: checking chunks stays cheap
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover
    from zlib import crc32
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk


from matlens.schemas import REGISTRY, Registry

from matlens.flows.errors import LogError

MAGIC = b"\x89MCAP0\r\n"
PROVENANCE = "matlens.provenance"
RECORD_HEAD = struct.Struct("<BQ")
FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary crc
CHUNK_HEAD = struct.Struct("<QQQI")  # message start, message end, uncompressed size, uncompressed crc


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
    dropped: list[tuple[int, int, str]] = field(default_factory=list)  # (start, end, why) skipped by resync


def check_magic(path: Path) -> None:
    """Raise LogError unless `path` starts like an MCAP file (a cut-short magic is allowed)."""
    if path.is_dir():
        raise LogError(f"{path} is a directory, not an MCAP file.")
    if not path.exists():
        raise LogError(f"{path} does not exist.")
    if not path.is_file():
        raise LogError(f"{path} is not a regular file (a device or fifo), not an MCAP file.")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if not head:
        raise LogError(f"{path} is empty (0 bytes), not an MCAP file.")
    if head != MAGIC[: len(head)]:
        raise LogError(f"{path} is not an MCAP file (its first bytes are not the MCAP magic).")


def scan_messages(path: Path, scan: Scan, resync: bool = False) -> Iterator[Message]:
    """Yield every message of every complete record, stopping at the first cut or corrupt one.

    `resync` (repair): skip a corrupt record and go on at the next chunk whose CRC checks,
    noting each skipped byte range in `scan.dropped`. Messages inside one chunk are yielded in
    log-time order; chunks in file order.
    """
    with open(path, "rb") as f:
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            scan.stop = "the file ends inside the MCAP magic"
            return
        data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if resync and size else None
        pos = len(MAGIC)
        while True:
            f.seek(pos)
            head = f.read(RECORD_HEAD.size)
            if len(head) < RECORD_HEAD.size:
                scan.stop = f"the file ends at byte {pos} without a footer"
                return
            opcode, length = RECORD_HEAD.unpack(head)
            body = f.read(length) if length <= size - pos else b""
            if len(body) < length:
                why = f"the record at byte {pos} is cut short (the file ends inside it, or its length is damaged)"
            else:
                try:
                    records = _records_of(opcode, body)
                    why = ""
                except Exception as exc:  # a corrupt record: bad CRC, bad compression, bad lengths
                    why = f"the record at byte {pos} is corrupt ({type(exc).__name__})"
            if why:
                nxt = _next_chunk(data, pos + 1) if data is not None else None
                if nxt is None:
                    scan.stop = why
                    return
                scan.dropped.append((pos, nxt, why))
                pos = nxt
                continue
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


_RESYNC = re.compile(bytes([ord("["), Opcode.CHUNK, Opcode.METADATA, Opcode.DATA_END, ord("]")]))


def _next_chunk(data, start: int) -> int | None:
    """The offset of the next record after `start` that can be trusted: a chunk that parses and
    whose CRC checks, a metadata record that parses to exactly its length, or the data end."""
    pos = start
    while True:
        m = _RESYNC.search(data, pos)
        if m is None:
            return None
        pos = m.start()
        if pos + RECORD_HEAD.size <= len(data):
            opcode, length = RECORD_HEAD.unpack_from(data, pos)
            end = pos + RECORD_HEAD.size + length
            if end <= len(data) and _trusted(opcode, data[pos + RECORD_HEAD.size:end]):
                return pos
        pos += 1


def _trusted(opcode: int, body: bytes) -> bool:
    try:
        if opcode == Opcode.DATA_END:
            return len(body) == 4
        if opcode == Opcode.CHUNK:
            return len(body) >= CHUNK_HEAD.size and bool(_records_of(opcode, body, strict=True) is not None)
        builder = RecordBuilder()
        Metadata.read(ReadDataStream(io.BytesIO(body))).write(builder)
        return len(builder.end()) == RECORD_HEAD.size + len(body)
    except Exception:
        return False


def _records_of(opcode: int, body: bytes, strict: bool = False) -> list:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        if strict and chunk.uncompressed_crc == 0:
            raise ValueError("a chunk without a CRC cannot be trusted when resynchronising")
        return breakup_chunk(chunk, validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    reader = {Opcode.HEADER: Header.read, Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read,
              Opcode.METADATA: Metadata.read}.get(opcode)
    return [reader(stream)] if reader else []


def read_footer(f) -> tuple[int, int] | None:
    """(summary start, file size) when the footer and its summary CRC check, else None."""
    size = f.seek(0, io.SEEK_END)
    if size < len(MAGIC) * 2 + FOOTER.size:
        return None
    f.seek(size - len(MAGIC) - FOOTER.size)
    tail = f.read(FOOTER.size + len(MAGIC))
    opcode, length, start, offsets, crc = FOOTER.unpack(tail[:FOOTER.size])
    if tail[FOOTER.size:] != MAGIC or opcode != Opcode.FOOTER or length != FOOTER.size - RECORD_HEAD.size:
        return None
    if start == 0 or crc == 0:
        return (start, size) if start == 0 or start < size else None
    if not len(MAGIC) < start < size - FOOTER.size or not start <= offsets <= size - FOOTER.size:
        return None
    f.seek(start)
    body = f.read(size - len(MAGIC) - start - 4)
    return (start, size) if zlib.crc32(body) == crc else None


def read_summary(f) -> object | None:
    """The summary section, or None when the file has none or it does not check (killed
    writer, damaged summary): such a file is read record by record."""
    try:
        if read_footer(f) is None:
            return None
        f.seek(0)
        return SeekingReader(f).get_summary()
    except Exception:  # no footer, bad summary offsets: treat as a file without summary
        return None


def chunk_problem(path: Path, summary=None) -> str:
    """'' when every chunk of a finished file reads and its CRC checks; else one sentence
    naming the file and the byte offset of the first bad chunk."""
    with open(path, "rb") as f:
        summary = summary or read_summary(f)
        if summary is None:
            return ""
        problem = header_problem(f, path, summary)
        if problem:
            return problem
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            try:
                _load_chunk(f, ci)
            except Exception as exc:
                return (f"{path}: the chunk at byte {ci.chunk_start_offset} is corrupt ({_why(exc)}); "
                        f"`matlens repair {path} -o FIXED.mcap` keeps every intact chunk")
    return ""


def header_problem(f, path: Path, summary) -> str:
    """'' when every chunk's header agrees with its index in the summary (times, sizes,
    compression): one small read per chunk, so that zeroed bytes cannot pass as an empty or
    unchecked chunk (a CRC of 0 means "not computed" to MCAP readers)."""
    for ci in summary.chunk_indexes:
        f.seek(ci.chunk_start_offset)
        raw = f.read(RECORD_HEAD.size + CHUNK_HEAD.size + 4 + len(ci.compression) + 8)
        try:
            opcode, length = RECORD_HEAD.unpack_from(raw)
            start, end, size, _ = CHUNK_HEAD.unpack_from(raw, RECORD_HEAD.size)
            at = RECORD_HEAD.size + CHUNK_HEAD.size
            (n,) = struct.unpack_from("<I", raw, at)
            compression = raw[at + 4:at + 4 + n].decode()
            (records,) = struct.unpack_from("<Q", raw, at + 4 + n)
        except (struct.error, UnicodeDecodeError):
            opcode = None
        if opcode != Opcode.CHUNK or (length, start, end, size, compression, records) != (
                ci.chunk_length - RECORD_HEAD.size, ci.message_start_time, ci.message_end_time, ci.uncompressed_size,
                ci.compression, ci.compressed_size):
            return (f"{path}: the chunk at byte {ci.chunk_start_offset} is corrupt (its header disagrees with the "
                    f"summary); `matlens repair {path} -o FIXED.mcap` keeps every intact chunk")
    return ""


def _why(exc: Exception) -> str:
    return "CRC mismatch" if "CRC" in type(exc).__name__ + str(exc) else type(exc).__name__


def log_digest(path: Path) -> str:
    """A content digest of a finished file that is cheap to compute: the summary section (chunk
    offsets, sizes, statistics) and the CRC of every chunk. Without a summary: the whole file."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        footer = read_footer(f)
        summary = read_summary(f) if footer else None
        if summary is None or not footer[0]:
            f.seek(0)
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
            return "blake2b:" + h.hexdigest()
        f.seek(footer[0])
        h.update(f.read())
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + RECORD_HEAD.size)
            h.update(f.read(CHUNK_HEAD.size))
    return "mcap:" + h.hexdigest()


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
                problem = header_problem(f, path, summary)
                if problem:
                    raise LogError(problem)
                if _in_time_order(summary.chunk_indexes):
                    yield from self._chunks_ahead(f, path, summary, topics, start, end)
                    return
                f.seek(0)
                reader = SeekingReader(f, validate_crcs=True)
                try:
                    for schema, channel, msg in reader.iter_messages(
                            topics=sorted(topics) if topics is not None else None,
                            starting_at=start, ending_before=end, log_time_order=True):
                        yield log_message(schema, channel, msg, path, self.registry)
                except Exception as exc:  # a bad chunk: CRC, compression, lengths, indexes
                    if isinstance(exc, LogError):
                        raise
                    raise LogError(chunk_problem(path, summary) or
                                   f"{path} is damaged ({_why(exc)} while reading its chunks); "
                                   f"`matlens repair {path} -o FIXED.mcap` keeps every intact chunk") from None
                return
        scan = Scan()
        for msg in scan_messages(path, scan):
            channel = scan.channels.get(msg.channel_id)
            if channel is None or (topics is not None and channel.topic not in topics):
                continue
            if (start is not None and msg.log_time < start) or (end is not None and msg.log_time >= end):
                continue
            yield log_message(scan.schemas.get(channel.schema_id), channel, msg, path, self.registry)


    def _chunks_ahead(self, f, path: Path, summary, topics, start, end) -> Iterator[LogMessage]:
        """Chunks that follow each other in time, each decompressed and CRC-checked on a worker
        thread one chunk ahead (zstd and crc32 release the GIL) while this one is consumed: the
        check costs the reader almost nothing."""
        wanted = {cid for cid, ch in summary.channels.items() if topics is None or ch.topic in topics}
        chunks = [ci for ci in summary.chunk_indexes if (end is None or ci.message_start_time < end)
                  and (start is None or ci.message_end_time >= start)
                  and (not ci.message_index_offsets or wanted & set(ci.message_index_offsets))]
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-read") as pool:
            pending = deque(pool.submit(_load_chunk, f, ci) for ci in chunks[:2])
            for k, ci in enumerate(chunks):
                try:
                    data = pending.popleft().result()
                except Exception as exc:
                    raise LogError(f"{path}: the chunk at byte {ci.chunk_start_offset} is corrupt ({_why(exc)}); "
                                   f"`matlens repair {path} -o FIXED.mcap` keeps every intact chunk") from None
                if k + 2 < len(chunks):
                    pending.append(pool.submit(_load_chunk, f, chunks[k + 2]))
                msgs = []
                pos = 0
                while pos + RECORD_HEAD.size <= len(data):
                    opcode, length = RECORD_HEAD.unpack_from(data, pos)
                    if opcode == Opcode.MESSAGE:
                        cid, seq, log_time, pub = _MESSAGE.unpack_from(data, pos + RECORD_HEAD.size)
                        if cid in wanted and (start is None or log_time >= start) and (end is None or log_time < end):
                            body = pos + RECORD_HEAD.size + _MESSAGE.size
                            msgs.append(Message(channel_id=cid, log_time=log_time, publish_time=pub, sequence=seq,
                                                data=data[body:pos + RECORD_HEAD.size + length]))
                    pos += RECORD_HEAD.size + length
                msgs.sort(key=lambda m: m.log_time)
                for m in msgs:
                    ch = summary.channels[m.channel_id]
                    yield log_message(summary.schemas.get(ch.schema_id), ch, m, path, self.registry)


_MESSAGE = struct.Struct("<HIQQ")


def _in_time_order(chunks) -> bool:
    """Chunks in file order whose time ranges do not overlap: read one after another. One may
    end at the log time the next begins (a frame's colour in one, its depth in the next): its
    messages come first in file order, as in the merged read."""
    ordered = sorted(chunks, key=lambda c: c.chunk_start_offset)
    return all(a.message_end_time <= b.message_start_time for a, b in zip(ordered, ordered[1:])) and ordered == \
        sorted(chunks, key=lambda c: c.message_start_time)


def _load_chunk(f, ci) -> bytes:
    """A chunk's records, decompressed, with its CRC checked (on the one worker thread, the
    only one that reads `f` while chunks are read ahead)."""
    f.seek(ci.chunk_start_offset + RECORD_HEAD.size)
    chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(ci.chunk_length - RECORD_HEAD.size))))
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size or (chunk.uncompressed_crc and crc32(data) != chunk.uncompressed_crc):
        raise ValueError("CRC mismatch")
    return data


def log_message(schema, channel, msg, path, registry: Registry | None = None) -> LogMessage:
    return LogMessage(channel.topic, schema.name if schema else "", msg.log_time, msg.publish_time,
                      msg.sequence, msg.data, schema, channel, path, registry)

