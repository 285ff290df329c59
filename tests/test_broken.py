"""Broken input: cut files, corrupt bytes, wrong paths. Nothing crashes; repair recovers complete chunks."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from mcap.reader import make_reader

from matlens.flows.errors import LogError
from matlens.flows.log.reader import LogReader
from matlens.flows.log.writer import LogWriter
from matlens.flows.log.repair import repair
from matlens.flows.log.summary import summarize
from matlens.schemas import REGISTRY
from tests.conftest import fill, run_cli

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A multi-chunk file like a recorder writes: images, camera info and detections interleaved."""
    root = tmp_path_factory.mktemp("rec")
    path = root / "session.mcap"
    rng = np.random.default_rng(5)
    with LogWriter(path, chunk_size=64 << 10) as w:
        for i in range(60):
            t = T0 + i * 33_333_333
            img = REGISTRY.new("sensor_msgs/msg/Image", height=60, width=80, encoding="rgb8", step=240,
                               data=rng.integers(0, 255, 80 * 60 * 3, dtype=np.uint8))
            w.write("/camera/camera/color/image_raw", "sensor_msgs/msg/Image", img, t)
            w.write("/camera/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", fill("sensor_msgs/msg/CameraInfo", rng), t)
            w.write("/matlens/detections", "vision_msgs/msg/Detection2DArray", fill("vision_msgs/msg/Detection2DArray", rng), t)
        w.add_metadata("rover", {"name": "test"})
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 8
    return path, chunks


def _key(m):
    return (m.topic, m.log_time, m.sequence, bytes(m.data))


def _cuts(path, chunks):
    size = path.stat().st_size
    ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    starts = [c.chunk_start_offset for c in chunks]
    around = {o + d for o in ends + starts for d in (-1, 0, 1)}
    spread = set(np.linspace(0, size - 1, 40).astype(int).tolist())
    return sorted(o for o in around | spread | {1, 5, 8, 9, 20, size - 1} if 0 <= o < size)


def _messages_per_chunk(path, chunks):
    """The (topic, log_time, sequence, data) of each chunk's messages, read from the chunk itself."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    out = []
    with open(path, "rb") as f:
        topics = {cid: ch.topic for cid, ch in make_reader(f).get_summary().channels.items()}
        for c in chunks:
            f.seek(c.chunk_start_offset + 9)
            records = breakup_chunk(Chunk.read(ReadDataStream(f)))
            out.append(sorted((topics[m.channel_id], m.log_time, m.sequence, bytes(m.data))
                              for m in records if isinstance(m, Message)))
    return out


def test_truncated_files_never_crash_and_repair_recovers_complete_chunks(recording, tmp_path):
    path, chunks = recording
    per_chunk = _messages_per_chunk(path, chunks)
    assert sum(map(len, per_chunk)) == 180
    data = path.read_bytes()
    cuts = _cuts(path, chunks)
    assert len(cuts) > 60
    for cut in cuts:
        cut_path = tmp_path / "cut.mcap"
        cut_path.write_bytes(data[:cut])
        if cut == 0:  # an empty file is not an MCAP file at all
            with pytest.raises(LogError, match="empty"):
                summarize(cut_path)
            continue
        info = summarize(cut_path)
        assert not info["complete"] and "repair" in info["problem"]
        n_complete = sum(1 for c in chunks if c.chunk_start_offset + c.chunk_length <= cut)
        assert info["chunks"] == n_complete, cut
        fixed = tmp_path / "fixed.mcap"
        want = sorted(k for msgs in per_chunk[:n_complete] for k in msgs)
        if not want:  # nothing to recover: one sentence, and no empty "repaired" file
            with pytest.raises(LogError, match="nothing was written"):
                repair(cut_path, fixed)
            assert not fixed.exists()
            continue
        result = repair(cut_path, fixed, force=True)
        got = sorted(_key(m) for m in LogReader([fixed]).messages())
        assert got == want, cut
        assert result["messages"] == len(want) and info["messages"] == len(want)
        assert summarize(fixed)["complete"]
        assert cut_path.read_bytes() == data[:cut]  # the input is never modified


def test_repair_of_a_whole_file_keeps_everything(recording, tmp_path):
    path, _ = recording
    out = tmp_path / "copy.mcap"
    proc = run_cli("repair", str(path), "-o", str(out), check=True)
    assert "180 messages" in proc.stdout
    assert [_key(m) for m in LogReader([out]).messages()] == [_key(m) for m in LogReader([path]).messages()]
    assert {m["name"] for m in summarize(out)["metadata"]} == {"rover"}


def test_corrupt_chunk_stops_at_the_last_good_one(recording, tmp_path):
    path, chunks = recording
    data = bytearray(path.read_bytes())
    bad = chunks[3]
    data[bad.chunk_start_offset + bad.chunk_length // 2] ^= 0xFF  # flip a byte inside chunk 4's data
    data = bytes(data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length])  # and drop the summary
    broken = tmp_path / "corrupt.mcap"
    broken.write_bytes(data)
    info = summarize(broken)
    assert info["chunks"] == 3 and "corrupt" in info["problem"]
    proc = run_cli("info", str(broken), check=True)
    assert "INCOMPLETE" in proc.stdout and "matlens repair" in proc.stdout


def test_info_on_a_cut_file_reports_what_is_readable(recording, tmp_path):
    path, chunks = recording
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(path.read_bytes()[: chunks[4].chunk_start_offset + 10])
    proc = run_cli("info", str(cut))
    assert proc.returncode == 0 and "INCOMPLETE" in proc.stdout and "/matlens/detections" in proc.stdout
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("case", ["missing", "dir", "not_mcap", "empty_session"])
def test_bad_paths_are_one_sentence_and_exit_2(case, tmp_path):
    target = {"missing": tmp_path / "nope.mcap", "dir": tmp_path, "not_mcap": tmp_path / "x.mcap",
              "empty_session": tmp_path}[case]
    (tmp_path / "x.mcap").write_text("this is not an mcap file\n")
    if case == "empty_session":
        (tmp_path / "x.mcap").unlink()
    command = ("bundle", str(target), "r", "-o", str(tmp_path / "o.mcap")) if case == "empty_session" else ("info", str(target))
    if case == "dir":
        (tmp_path / "x.mcap").unlink()
    proc = run_cli(*command)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("matlens: error: ") and "Traceback" not in proc.stderr


def test_repair_refuses_to_overwrite_its_input(recording, tmp_path):
    path, _ = recording
    copy = tmp_path / "session.mcap"
    shutil.copy(path, copy)
    before = copy.read_bytes()
    proc = run_cli("repair", str(copy), "-o", str(copy))
    assert proc.returncode == 2 and copy.read_bytes() == before
