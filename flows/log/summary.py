"""What is in a log file: channels, counts, rates, span, bytes and provenance."""

from __future__ import annotations

import json
import struct
from pathlib import Path

from mcap.opcode import Opcode
from mcap.reader import SeekingReader, make_reader

from matlens.flows.log.reader import (PROVENANCE, RECORD_HEAD, Scan, check_magic, chunk_problem, read_summary,
                                     scan_messages)


def summarize(path: str | Path) -> dict:
    """Channels, types, counts, rates, time span, bytes and provenance of one file.

    A file without a summary section is scanned: what is readable is reported, and
    `complete` is False with `problem` saying why.
    """
    path = Path(path)
    check_magic(path)
    out = {"path": str(path), "bytes": path.stat().st_size, "complete": True, "problem": ""}
    with open(path, "rb") as f:
        summary = read_summary(f)
        if summary is not None:
            f.seek(0)
            reader = SeekingReader(f)
            try:
                header = reader.get_header()
            except Exception:
                header = None
            try:
                metadata = list(reader.iter_metadata())
            except Exception:  # a damaged metadata record: the rest is still worth showing
                metadata = []
                out.update(complete=False, problem="a metadata record is damaged")
            try:
                counts, spans = _channel_spans(f, summary)
            except Exception:  # a damaged message index: counts from the statistics record
                counts, spans = {}, {}
                out.update(complete=False, problem=f"{path}: a message index is damaged; "
                           f"`matlens repair {path} -o FIXED.mcap` rebuilds them")
            channels = {cid: (summary.schemas.get(ch.schema_id), ch) for cid, ch in summary.channels.items()}
            stats = summary.statistics
            out["chunks"] = len(summary.chunk_indexes)
            out["uncompressed_bytes"] = sum(c.uncompressed_size for c in summary.chunk_indexes)
            if stats is not None and not spans:
                counts = dict(stats.channel_message_counts)
        damaged = chunk_problem(path, summary) if summary is not None else ""  # every chunk's CRC: a finished file can still be damaged
        if damaged:
            out.update(complete=False, problem=damaged)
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
        rate = (n - 1) / ((hi - lo) / 1e9) if n > 1 and lo is not None and hi > lo else None
        rows.append({"topic": ch.topic, "type": schema.name if schema else "", "encoding": ch.message_encoding,
                     "count": n, "start_ns": lo, "end_ns": hi, "rate_hz": rate})
    out["channels"] = rows
    out["messages"] = sum(r["count"] for r in rows)
    starts = [r["start_ns"] for r in rows if r["start_ns"] is not None]
    ends = [r["end_ns"] for r in rows if r["end_ns"] is not None]
    out["start_ns"], out["end_ns"] = (min(starts), max(ends)) if starts else (None, None)
    out["metadata"] = [{"name": m.name, "data": dict(m.metadata)} for m in metadata]
    prov = next((m for m in out["metadata"] if m["name"] == PROVENANCE), None)
    out["provenance"] = parse_provenance(prov["data"]) if prov else None
    return out


def channel_counts(path: str | Path) -> dict[str, int] | None:
    """{topic: message count} from a finished file's summary alone (None without a summary)."""
    path = Path(path)
    check_magic(path)
    with open(path, "rb") as f:
        summary = read_summary(f)
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}


def read_provenance(path: str | Path) -> dict | None:
    """The provenance record of a sidecar, or None for a file without one (or unreadable)."""
    try:
        with open(path, "rb") as f:
            for meta in make_reader(f).iter_metadata():
                if meta.name == PROVENANCE:
                    return parse_provenance(dict(meta.metadata))
    except Exception:  # an unreadable or foreign file is simply not a cache hit
        return None
    return None


def parse_provenance(data: dict[str, str]) -> dict:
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
            opcode, length = RECORD_HEAD.unpack_from(raw, pos)
            body = pos + RECORD_HEAD.size
            if opcode == Opcode.MESSAGE_INDEX:
                channel_id, nbytes = struct.unpack_from("<HI", raw, body)
                times = struct.unpack_from(f"<{nbytes // 8}Q", raw, body + 6)[0::2]
                if times:
                    counts[channel_id] = counts.get(channel_id, 0) + len(times)
                    lo, hi = spans.get(channel_id, (min(times), max(times)))
                    spans[channel_id] = (min(lo, min(times)), max(hi, max(times)))
            pos = body + length
    return counts, spans

