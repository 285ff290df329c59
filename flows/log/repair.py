"""Recovering a cut log into a valid file, and merging a session and a run into one file."""

from __future__ import annotations

from pathlib import Path

from matlens.flows.errors import LogError
from matlens.flows.log.reader import PROVENANCE, LogReader, Scan, check_magic, log_message, scan_messages
from matlens.flows.log.output import SESSION_FILE, check_output
from matlens.flows.log.session import locked
from matlens.flows.log.summary import summarize
from matlens.flows.log.writer import LogWriter


def repair(src: str | Path, dst: str | Path, force: bool = False) -> dict:
    """Write every message of every intact chunk of `src` (and its metadata) into a valid `dst`.

    A corrupt record is skipped and reading resumes at the next chunk whose CRC checks; the
    result lists what was dropped. The input is only read: the output is written under a fresh
    temporary name (never `<dst>.partial`, which may be the input) and must not be a recording."""
    src, dst = Path(src), Path(dst)
    check_magic(src)
    if dst.exists() and _same(dst, src):
        raise LogError("repair writes a new file: give an output path other than the input.")
    check_output(dst, [src], force=force)
    if dst.name == SESSION_FILE:  # recovering a session's recording: lock the session like its writers
        with locked(dst.parent, f"session {dst.parent}"):
            return _repair(src, dst)
    return _repair(src, dst)


def _repair(src: Path, dst: Path) -> dict:
    scan = Scan()
    messages = scan_messages(src, scan, resync=True)
    first = next(messages, None)  # the header is read before the first message
    if first is None and not scan.metadata:
        raise LogError(f"{src} holds no complete message or metadata record to recover "
                       f"({scan.stop or 'it is empty'}); nothing was written.")
    writer = LogWriter(dst, profile=scan.header.profile if scan.header else "ros2", unique=True)
    count = orphans = 0
    try:
        for msg in _chain(first, messages):
            ch = scan.channels.get(msg.channel_id)
            if ch is None:  # its channel record was in a dropped chunk
                orphans += 1
                continue
            writer.copy(log_message(scan.schemas.get(ch.schema_id), ch, msg, src))
            count += 1
        for meta in scan.metadata:
            writer.add_metadata(meta.name, dict(meta.metadata))
        writer.close()
    except BaseException:
        writer.discard()  # a full disk or an interrupt leaves no temporary file behind
        raise
    return {"messages": count, "chunks": scan.complete_chunks, "stop": scan.stop if not scan.ended_cleanly else "",
            "dropped": [f"bytes {a}..{b} ({why})" for a, b, why in scan.dropped]
            + ([f"{orphans} messages whose channel was in a dropped chunk"] if orphans else [])}


def _same(a: Path, b: Path) -> bool:
    try:
        return a.samefile(b)
    except OSError:
        return False


def _chain(first, rest):
    if first is not None:
        yield first
        yield from rest


def bundle(paths: list[Path], dst: Path, force: bool = False) -> int:
    """Merge several logs into one self-contained ros2 MCAP, keeping each file's metadata."""
    check_output(dst, paths, force=force)
    reader = LogReader(paths)
    writer = LogWriter(dst, unique=True)
    n = 0
    try:
        for msg in reader.messages():
            writer.copy(msg)
            n += 1
        for p in paths:
            for meta in summarize(p)["metadata"]:
                writer.add_metadata(meta["name"], {**meta["data"], "source": p.name} if meta["name"] == PROVENANCE
                                    else meta["data"])
        writer.close()
    except ValueError as exc:
        writer.discard()
        raise LogError(f"cannot bundle: {exc}.") from None
    except BaseException:
        writer.discard()
        raise
    return n
