"""Writing logs: one ros2 MCAP file under `<name>.partial` (created exclusively), fsynced and
renamed on `close()`, so a file without the `.partial` suffix is always whole."""

from __future__ import annotations

import json
import time
from pathlib import Path

from matlens.schemas import REGISTRY, Registry
from matlens.schemas.topics import QOS_DEFAULT

from matlens.flows.log.mcapfile import McapFileWriter
from matlens.flows.log.output import PARTIAL, AtomicFile
from matlens.flows.log.reader import PROVENANCE, LogMessage


class LogWriter:
    """Writes one ros2 MCAP file under a temporary name; `close()` makes it appear whole."""

    def __init__(self, path: str | Path, *, registry: Registry = REGISTRY, profile: str = "ros2",
                 chunk_size: int = 4 << 20, compression: str = "zstd", unique: bool = False):
        """`unique`: a fresh temporary name instead of `<name>.partial` (repair and bundle, whose
        input may be that very `.partial`)."""
        from matlens.flows.log.session import code_version

        self.path = Path(path)
        self._out = AtomicFile(self.path, None if unique else self.path.with_name(self.path.name + PARTIAL))
        self.partial = self._out.tmp
        self._registry = registry
        self._file = self._out.file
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
        self._out.commit()
        return self.path

    def abort(self) -> Path:
        """Finish what was written as a valid file, but keep the `.partial` name: not whole."""
        try:
            self._finish()
        except OSError:
            pass  # the disk is full or gone: what is on it stays under the temporary name
        self._out.keep()
        return self.partial

    def discard(self) -> None:
        """Remove the temporary file (an output nobody can recover anything from)."""
        try:
            self._finish()
        except OSError:
            pass
        self._out.discard()

    def flush(self) -> None:
        """Put everything written so far on disk (a killed writer then loses at most the open chunk)."""
        self._writer.flush()

    def _finish(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.finish()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        elif not self.closed:
            self.close()

