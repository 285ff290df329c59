"""Recovering a cut log into a valid file, and merging a session and a run into one file."""

from __future__ import annotations

from pathlib import Path

from matlens.flows.errors import LogError
from matlens.flows.log.reader import PROVENANCE, LogReader, Scan, check_magic, log_message, scan_messages
from matlens.flows.log.summary import summarize
from matlens.flows.log.writer import LogWriter


def repair(src: str | Path, dst: str | Path) -> dict:
    """Write every message of every complete record of `src` (and its metadata) into a valid `dst`."""
    src, dst = Path(src), Path(dst)
    check_magic(src)
    if dst.resolve() == src.resolve():
        raise LogError("repair writes a new file: give an output path other than the input.")
    scan = Scan()
    messages = scan_messages(src, scan)
    first = next(messages, None)  # the header is read before the first message
    writer = LogWriter(dst, profile=scan.header.profile if scan.header else "ros2")
    count = 0
    for msg in _chain(first, messages):
        ch = scan.channels[msg.channel_id]
        writer.copy(log_message(scan.schemas.get(ch.schema_id), ch, msg, src))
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
        raise LogError(f"cannot bundle: {exc}.") from None
    writer.close()
    return n
