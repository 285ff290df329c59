"""The log: several files read as one time-ordered stream; sidecars; sessions; bundle; info."""

from __future__ import annotations

import json

import numpy as np
import pytest

from matlens.flows.log.reader import PROVENANCE, LogReader
from matlens.flows.log.writer import LogWriter
from matlens.flows.log.summary import summarize
from matlens.flows.errors import LogError
from matlens.flows.log.session import Session, seal_run
from matlens.schemas import REGISTRY
from tests.conftest import run_cli

T0 = 1_700_000_000_000_000_000
FRAME = 33_333_333


def _timing(stage: str, i: int):
    return REGISTRY.new("matlens_msgs/msg/StageTiming", stage=stage, seconds=i * 0.001)


def _make_session(root, frames=20):
    """A session with a 'frames' topic and run 'a' with two sidecars on interleaved times."""
    with LogWriter(root / "session.mcap") as w:
        for i in range(frames):
            w.write("/frames", "matlens_msgs/msg/StageTiming", _timing("camera", i), T0 + i * FRAME)
    for stage, offset in (("detect", 1), ("material", 2)):
        w = LogWriter(root / "runs" / "a" / f"{stage}.mcap")
        for i in range(0, frames, 2):
            w.write(f"/matlens/{stage}/timing", "matlens_msgs/msg/StageTiming", _timing(stage, i), T0 + i * FRAME + offset)
        w.close(provenance={"stage": stage, "stage_version": "1", "params": {"k": 3}, "inputs": {"session.mcap": "x"},
                            "code_version": "test", "frames": frames // 2, "seconds": 0.5})
    seal_run(Session.open(root), "a")
    return Session.open(root)


def test_log_merges_files_in_time_order(tmp_path):
    s = _make_session(tmp_path)
    msgs = list(LogReader(s.log("a")).messages())
    assert len(msgs) == 20 + 10 + 10
    times = [m.log_time for m in msgs]
    assert times == sorted(times)
    assert [m.topic for m in msgs[:3]] == ["/frames", "/matlens/detect/timing", "/matlens/material/timing"]


def test_chunks_that_touch_at_one_log_time_are_read_ahead_in_the_merged_order(tmp_path):
    """A frame's colour in one chunk and its depth in the next (as `simulate` writes them) still
    reads one chunk after another (flows/log/reader.py _in_time_order), in the order mcap's own
    reader gives in log-time order."""
    from mcap.reader import make_reader
    from matlens.flows.log import reader as log_reader
    path = tmp_path / "touching.mcap"
    with LogWriter(path, chunk_size=600) as w:
        for i in range(40):
            for topic in ("/a", "/b", "/c"):
                w.write(topic, "matlens_msgs/msg/StageTiming", _timing(topic + "x" * 50, i), T0 + i * FRAME)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
        theirs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=True)]
    touching = sum(a.message_end_time == b.message_start_time for a, b in zip(chunks, chunks[1:]))
    assert len(chunks) > 10 and touching > 5 and log_reader._in_time_order(chunks)
    assert [(m.topic, m.log_time, m.data) for m in LogReader([path]).messages()] == theirs


def test_log_filters_topics_and_time_range(tmp_path):
    s = _make_session(tmp_path)
    reader = LogReader(s.log("a"))
    sel = list(reader.messages(topics=["/matlens/detect/timing"], start=T0 + 4 * FRAME, end=T0 + 10 * FRAME))
    assert [m.log_time for m in sel] == [T0 + i * FRAME + 1 for i in (4, 6, 8)]
    assert [obj.seconds for _, obj in reader.decoded(topics=["/frames"], end=T0 + 2 * FRAME)] == [0.0, 0.001]


def test_writer_renames_only_when_complete(tmp_path):
    path = tmp_path / "runs" / "r" / "detect.mcap"
    with pytest.raises(RuntimeError):
        with LogWriter(path) as w:
            w.write("/x", "matlens_msgs/msg/StageTiming", _timing("d", 1), T0)
            raise RuntimeError("stage crashed")
    assert not path.exists()
    partial = path.with_name("detect.mcap.partial")
    assert partial.exists() and summarize(partial)["messages"] == 1  # what was written is kept, readable
    with pytest.raises(LogError, match="not a finished run"):  # and never mistaken for a finished sidecar
        Session(tmp_path).sidecars("r")


def test_channels_are_ros2_with_qos_metadata(tmp_path):
    from mcap.reader import make_reader

    s = _make_session(tmp_path)
    with open(s.mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
    (ch,) = summary.channels.values()
    assert ch.message_encoding == "cdr" and "reliability" in ch.metadata["offered_qos_profiles"]
    assert summary.schemas[ch.schema_id].encoding == "ros2msg"


def test_summary_counts_rates_and_provenance(tmp_path):
    s = _make_session(tmp_path)
    info = summarize(s.mcap)
    (ch,) = info["channels"]
    assert ch["count"] == 20 and ch["rate_hz"] == pytest.approx(30.0, rel=1e-6)
    assert info["start_ns"] == T0 and info["end_ns"] == T0 + 19 * FRAME
    side = summarize(s.sidecars("a")[0])
    assert side["provenance"]["stage"] == "detect" and side["provenance"]["params"] == {"k": 3}
    assert side["provenance"]["frames"] == 10


def test_info_cli_table_and_json(tmp_path):
    s = _make_session(tmp_path)
    proc = run_cli("info", str(s.root), check=True)
    assert "/frames" in proc.stdout and "30.00" in proc.stdout and "stage detect v1" in proc.stdout
    data = json.loads(run_cli("info", "--json", str(s.mcap), str(s.run_dir("a")), check=True).stdout)
    assert [len(d["channels"]) for d in data] == [1, 1, 1]
    assert data[1]["provenance"]["inputs"] == {"session.mcap": "x"}


def test_bundle_is_one_self_contained_file(tmp_path):
    s = _make_session(tmp_path)
    out = tmp_path / "bundle.mcap"
    run_cli("bundle", str(s.root), "a", "-o", str(out), check=True)
    merged = list(LogReader([out]).decoded())
    original = list(LogReader(s.log("a")).decoded())
    assert [(m.topic, m.log_time) for m, _ in merged] == [(m.topic, m.log_time) for m, _ in original]
    assert all(a == b for (_, a), (_, b) in zip(merged, original))
    provs = [m for m in summarize(out)["metadata"] if m["name"] == PROVENANCE]
    assert sorted(p["data"]["stage"] for p in provs) == ["detect", "material"]
    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as reader:
        assert sum(1 for _ in reader.messages()) == 40


def test_bundle_refuses_conflicting_topic_types(tmp_path):
    s = _make_session(tmp_path)
    with LogWriter(s.run_dir("a") / "bad.mcap") as w:
        w.write("/frames", "geometry_msgs/msg/PoseStamped", REGISTRY.new("geometry_msgs/msg/PoseStamped"), T0)
    seal_run(s, "a")
    proc = run_cli("bundle", str(s.root), "a", "-o", str(tmp_path / "b.mcap"))
    assert proc.returncode == 2 and "/frames" in proc.stderr
    assert not (tmp_path / "b.mcap").exists()


def test_large_messages_stream_without_loading_the_log(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "big.mcap"
    with LogWriter(path, chunk_size=1 << 20) as w:
        for i in range(40):
            img = REGISTRY.new("sensor_msgs/msg/Image", height=480, width=640, encoding="rgb8", step=1920,
                               data=rng.integers(0, 255, 640 * 480 * 3, dtype=np.uint8))
            w.write("/img", "sensor_msgs/msg/Image", img, T0 + i * FRAME)
    it = LogReader([path]).decoded()
    first = next(it)[1]
    assert first.width == 640 and first.data.size == 640 * 480 * 3
    assert sum(1 for _ in it) == 39
