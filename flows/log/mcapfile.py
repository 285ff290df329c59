"""An MCAP writer that compresses chunks on worker threads while the caller goes on.

The `mcap` package's writer compresses each chunk in the calling thread with zstd level 3,
which holds a 640x480 RGB-D stream to about 100 frames/s on one core. Here a full chunk is
handed to a small thread pool (zstd and crc32 release the GIL) and a writer thread puts the
compressed chunks on disk in order, so the caller waits neither for compression nor for disk; zstd level 1 compresses camera data to within 2 % of level 3 at twice the speed.
Records are serialised with the `mcap` package's own record classes, and the layout is the
standard one: header, chunks (each with the schemas and channels it first uses) followed by
their message indexes, metadata, data end, then the summary section with its offsets.
"""

from __future__ import annotations

import struct
import zlib
import queue
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import IO

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, MessageIndex, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")


def _compress(parts: list[bytes], compression: str, level: int) -> tuple[bytes, int]:
    """Compress the records of one chunk without first joining them; also their crc32."""
    crc = 0
    for part in parts:
        crc = zlib.crc32(part, crc)
    if compression == "zstd":
        comp = zstandard.ZstdCompressor(level=level).compressobj(size=sum(len(p) for p in parts))
    elif compression == "lz4":
        comp = lz4.frame.LZ4FrameCompressor()
        return comp.begin() + b"".join(comp.compress(p) for p in parts) + comp.flush(), crc
    else:
        return b"".join(parts), crc
    return b"".join(comp.compress(p) for p in parts) + comp.flush(), crc


class _OpenChunk:
    """The records of the chunk being filled, kept as separate byte strings (no copies)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.count = 0
        self.indexes: dict[int, MessageIndex] = {}
        self.start = self.end = 0
        self.messages = 0

    def add_record(self, record) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.add_bytes(builder.end())

    def add_bytes(self, data) -> None:
        self.parts.append(data)
        self.count += len(data)


class McapFileWriter:
    def __init__(self, stream: IO[bytes], *, profile: str, library: str, chunk_size: int = 4 << 20,
                 compression: str = "zstd", level: int = 1, workers: int = 2, max_pending: int = 4):
        if compression not in ("zstd", "lz4", ""):
            raise ValueError(f"unknown chunk compression {compression!r} (zstd, lz4 or '')")
        self._out = stream
        self._pos = 0
        self._chunk_size = chunk_size
        self._compression, self._level = compression, level
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mcap-compress")
        # Sealed chunks (and metadata records) in file order, written by one thread: bounded,
        # so a caller that outruns the compressors waits instead of filling memory.
        self._queue: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._writer = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._chunk = _OpenChunk()
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                 metadata_count=0, chunk_count=0, message_start_time=0, message_end_time=0,
                                 channel_message_counts={})
        self._write_raw(MAGIC)
        self._write_record(Header(profile=profile, library=library))
        self._writer.start()

    # ---- the data section -----------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._chunk.add_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=metadata)
        self._channels[channel.id] = channel
        self._chunk.add_record(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        c, s = self._chunk, self._stats
        if c.messages == 0:
            c.start = c.end = log_time
        c.start, c.end = min(c.start, log_time), max(c.end, log_time)
        index = c.indexes.get(channel_id)
        if index is None:
            index = c.indexes[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, c.count))
        c.add_bytes(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        c.add_bytes(data)
        c.messages += 1
        if s.message_count == 0:
            s.message_start_time = s.message_end_time = log_time
        s.message_start_time, s.message_end_time = min(s.message_start_time, log_time), max(s.message_end_time, log_time)
        s.message_count += 1
        s.channel_message_counts[channel_id] = s.channel_message_counts.get(channel_id, 0) + 1
        if c.count >= self._chunk_size:
            self._seal_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._put(Metadata(name=name, metadata=data))

    def flush(self) -> None:
        """Seal the open chunk and write everything pending (for a recorder's periodic sync)."""
        self._seal_chunk()
        self._queue.join()
        self._raise_writer_error()
        self._out.flush()

    def _seal_chunk(self) -> None:
        c = self._chunk
        if c.count == 0:
            return
        self._put((self._pool.submit(_compress, c.parts, self._compression, self._level), c))
        self._chunk = _OpenChunk()

    def _put(self, item) -> None:
        self._raise_writer_error()
        self._queue.put(item)

    def _raise_writer_error(self) -> None:
        if self._error is not None:
            err = self._error
            if isinstance(err, OSError):  # keep errno (ENOSPC, EFBIG...) for the CLI's one sentence
                raise OSError(err.errno, err.strerror, err.filename) from err
            raise OSError(f"writing the MCAP file failed: {err}") from err

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    if isinstance(item, Metadata):
                        self._write_metadata(item)
                    else:
                        self._write_chunk(*item)
            except BaseException as exc:  # disk full, closed stream: reported to the caller
                self._error = exc
            finally:
                self._queue.task_done()

    def _write_metadata(self, record: Metadata) -> None:
        offset = self._pos
        length = self._write_record(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=record.name))
        self._stats.metadata_count += 1

    def _write_chunk(self, future: Future, c: _OpenChunk) -> None:
        compressed, crc = future.result()
        start = self._pos
        chunk_len = self._write_record(Chunk(message_start_time=c.start, message_end_time=c.end,
                                             uncompressed_size=c.count, uncompressed_crc=crc,
                                             compression=self._compression, data=compressed))
        offsets, builder = {}, RecordBuilder()
        for channel_id, index in c.indexes.items():
            offsets[channel_id] = self._pos + builder.count
            index.write(builder)
        index_bytes = builder.end()
        self._write_raw(index_bytes)
        if c.messages:
            self._chunk_indexes.append(ChunkIndex(
                message_start_time=c.start, message_end_time=c.end, chunk_start_offset=start,
                chunk_length=chunk_len, message_index_offsets=offsets, message_index_length=len(index_bytes),
                compression=self._compression, compressed_size=len(compressed), uncompressed_size=c.count))
        self._stats.chunk_count += 1

    # ---- the summary ----------------------------------------------------------------
    def finish(self) -> None:
        self._seal_chunk()
        self._stop_threads()
        self._raise_writer_error()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        builder, offsets = RecordBuilder(), []
        s = self._stats
        s.schema_count, s.channel_count = len(self._schemas), len(self._channels)
        groups = [(Opcode.SCHEMA, list(self._schemas.values())), (Opcode.CHANNEL, list(self._channels.values())),
                  (Opcode.STATISTICS, [s]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            if not records:
                continue
            group_start = builder.count
            for rec in records:
                rec.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for off in offsets:
            off.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._write_raw(summary)
        self._write_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                  summary_crc=crc))
        self._write_raw(MAGIC)
        self._out.flush()

    def _stop_threads(self) -> None:
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join()
        self._pool.shutdown()

    # ---- bytes ----------------------------------------------------------------------
    def _write_record(self, record) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._write_raw(data)
        return len(data)

    def _write_raw(self, data: bytes) -> None:
        self._out.write(data)
        self._pos += len(data)
