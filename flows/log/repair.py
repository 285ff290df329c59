"""Recovering a cut log into a valid file, and merging a session and a run into one file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from mcap.reader import SeekingReader

from matlens.flows.errors import LogError
from matlens.flows.log.reader import PROVENANCE, LogReader, Scan, check_magic, log_message, scan_messages
from matlens.flows.log.output import SESSION_FILE, check_output
from matlens.flows.log.session import locked
from matlens.flows.log.summary import summarize
from matlens.flows.log.writer import LogWriter
from matlens.flows.progress import Progress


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
    progress = Progress(f"repair {src.name}", None, unit="messages")  # a damaged file has no trustworthy count
    try:
        for msg in _chain(first, messages):
            ch = scan.channels.get(msg.channel_id)
            if ch is None:  # its channel record was in a dropped chunk
                orphans += 1
                continue
            writer.copy(log_message(scan.schemas.get(ch.schema_id), ch, msg, src))
            count += 1
            progress.update()
        progress.close()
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
    summaries = [summarize(p) for p in paths]
    progress = Progress(f"bundle {dst.name}", sum(c["count"] for s in summaries for c in s["channels"]),
                        unit="messages")
    writer = LogWriter(dst, unique=True)
    n = 0
    try:
        for msg in reader.messages():
            writer.copy(msg)
            n += 1
            progress.update()
        progress.close()
        for p, summary in zip(paths, summaries):
            for meta in summary["metadata"]:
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


ROSBAG2_VERSION = 5  # rosbag2's format of Humble: the newest that every distribution since reads


def bundle_rosbag2(paths: list[Path], folder: Path, force: bool = False) -> int:
    """A rosbag2 folder of several logs: `<folder name>_0.mcap` (the bundle) and the
    `metadata.yaml` rosbag2 writes for MCAP storage, so `ros2 bag info/play` and rosbags'
    AnyReader open it. Written beside it as `<folder>.partial` and renamed when whole."""
    folder = Path(folder)
    if folder.exists() and not (folder.is_dir() and (not any(folder.iterdir()) or force and
                                                    (folder / "metadata.yaml").is_file())):
        why = "is not a folder" if not folder.is_dir() else (
            "is not a rosbag2 folder" if not (folder / "metadata.yaml").is_file() else "already exists; give --force to replace it")
        raise LogError(f"{folder} {why}; give another folder for the rosbag2 output.")
    if any(_inside(p, folder) for p in paths):
        raise LogError(f"{folder} holds an input of this command; write the rosbag2 folder elsewhere.")
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        raise LogError(f"{tmp} already exists (left by a killed bundle, or another one is running); remove it first.")
    tmp.mkdir(parents=True)
    try:
        mcap = tmp / f"{folder.name}_0.mcap"
        n = bundle(paths, mcap)
        (tmp / "metadata.yaml").write_text(rosbag2_metadata(mcap))
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return n


def _inside(path: Path, folder: Path) -> bool:
    try:
        return Path(path).resolve().is_relative_to(folder.resolve())
    except OSError:
        return False


def rosbag2_metadata(mcap: Path) -> str:
    """metadata.yaml of a one-file rosbag2 of MCAP storage, as rosbag2 writes it (format 5):
    counts and time span from the file's summary, each topic's QoS from its channel metadata."""
    with open(mcap, "rb") as f:
        summary = SeekingReader(f).get_summary()
    stats = summary.statistics
    start, end, count = stats.message_start_time, stats.message_end_time, stats.message_count
    counts = stats.channel_message_counts
    q = json.dumps  # a JSON string is a YAML double-quoted scalar
    lines = ["rosbag2_bagfile_information:", f"  version: {ROSBAG2_VERSION}", "  storage_identifier: mcap",
             f"  duration:\n    nanoseconds: {end - start}",
             f"  starting_time:\n    nanoseconds_since_epoch: {start}",
             f"  message_count: {count}", "  topics_with_message_count:"]
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        lines += ["    - topic_metadata:", f"        name: {q(ch.topic)}", f"        type: {q(schema.name if schema else '')}",
                  f"        serialization_format: {q(ch.message_encoding)}",
                  f"        offered_qos_profiles: {q(ch.metadata.get('offered_qos_profiles', ''))}",
                  f"      message_count: {counts.get(cid, 0)}"]
    lines += ['  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:", f"    - {q(mcap.name)}",
              "  files:", f"    - path: {q(mcap.name)}", f"      starting_time:\n        nanoseconds_since_epoch: {start}",
              f"      duration:\n        nanoseconds: {end - start}", f"      message_count: {count}"]
    return "\n".join(lines) + "\n"
