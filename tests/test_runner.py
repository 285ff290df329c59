"""The runner: planning, caching from provenance, interruption, parallel workers, reports."""

from __future__ import annotations

import json
import os
import shutil
import threading
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from matlens.flows.errors import LogError
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.reader import LogReader
from matlens.flows.log.summary import summarize
from matlens.flows.log.summary import read_provenance
from matlens.flows.errors import FlowError
from matlens.flows.log.summary import channel_counts
from matlens.flows.pipeline import onepass
from matlens.flows.pipeline.runner import passes, plan, run_flow
from matlens.schemas.topics import timing_topic
from matlens.flows.log.session import Session
from matlens.flows.sim.simulate import simulate
from tests.conftest import ROOT, run_cli

FLOW = """
description = "test flow"
[stages.stats]
uses = "tests.stagekit:ImageStats"
gain = 2.0
[stages.total]
uses = "tests.stagekit:Accumulate"
"""


@pytest.fixture(scope="module")
def base_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("runner")
    simulate(root / "s", "swarm", frames=16, seed=1, width=64, height=48, quiet=True)
    return root / "s"


@pytest.fixture
def session(base_session, tmp_path):
    """A fresh copy of the session (no runs yet)."""
    dst = tmp_path / "s"
    dst.mkdir()
    shutil.copy(base_session / "session.mcap", dst / "session.mcap")
    return Session.open(dst)


@pytest.fixture
def flow_file(tmp_path):
    path = tmp_path / "test.toml"
    path.write_text(FLOW)
    return path


def _content(path):
    """A sidecar's messages without the timing channel, whose values are wall times."""
    return [(m.topic, m.log_time, bytes(m.data)) for m in LogReader([path]).messages()
            if not m.topic.endswith("/timing")]


def _statuses(report):
    return {k: v["status"] for k, v in report["stages"].items()}


def test_run_writes_sidecars_provenance_report_and_timing(session, flow_file):
    report = run_flow(session, load_flow(str(flow_file)), "a", quiet=True)
    assert _statuses(report) == {"stats": "run", "total": "run"}
    run_dir = session.run_dir("a")
    assert sorted(p.name for p in run_dir.iterdir()) == ["flow.toml", "report.json", "stats.mcap", "total.mcap"]
    stats = summarize(run_dir / "stats.mcap")
    counts = {c["topic"]: c["count"] for c in stats["channels"]}
    assert counts == {"/test/stats": 16, timing_topic("stats"): 16}
    total = {c["topic"]: c["count"] for c in summarize(run_dir / "total.mcap")["channels"]}
    assert total["/test/total"] == 17  # one per frame plus the summary from finish()
    prov = stats["provenance"]
    assert prov["stage"] == "stats" and prov["params"] == {"gain": 2.0, "sleep": 0.0} and prov["frames"] == 16
    assert prov["inputs"]["/camera/camera/color/image_raw"].startswith("mcap:")  # content digest of session.mcap
    assert read_provenance(run_dir / "total.mcap")["inputs"] == {"/test/stats": prov["key"]}
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["stages"]["stats"]["frames"] == 16 and rep["stages"]["stats"]["ms_per_frame"]["p50"] >= 0
    # outputs carry their frame's log time
    frames = {m.log_time for m in LogReader([session.mcap]).messages(topics=["/camera/camera/color/image_raw"])}
    assert {m.log_time for m in LogReader([run_dir / "stats.mcap"]).messages()} == frames
    # the resolved flow.toml is itself a flow, and running it reuses everything
    again = run_flow(session, load_flow(str(run_dir / "flow.toml")), "b", quiet=True)
    assert _statuses(again) == {"stats": "reused", "total": "reused"}


def test_second_run_runs_nothing(session, flow_file):
    run_flow(session, load_flow(str(flow_file)), "a", quiet=True)
    before = {p.name: p.stat().st_mtime_ns for p in session.run_dir("a").glob("*.mcap")}
    report = run_flow(session, load_flow(str(flow_file)), "a", quiet=True)
    assert _statuses(report) == {"stats": "reused", "total": "reused"}
    assert {p.name: p.stat().st_mtime_ns for p in session.run_dir("a").glob("*.mcap")} == before
    other = run_flow(session, load_flow(str(flow_file)), "elsewhere", quiet=True)
    assert _statuses(other) == {"stats": "reused", "total": "reused"}
    assert _content(session.run_dir("elsewhere") / "total.mcap") == _content(session.run_dir("a") / "total.mcap")


def test_changing_a_parameter_reruns_that_stage_and_downstream_only(session, flow_file):
    run_flow(session, load_flow(str(flow_file)), "a", quiet=True)
    keys = {n: read_provenance(session.run_dir("a") / f"{n}.mcap")["key"] for n in ("stats", "total")}
    down = run_flow(session, load_flow(str(flow_file), ["total.scale=3"]), "b", quiet=True)
    assert _statuses(down) == {"stats": "reused", "total": "run"}
    prov_b = {n: read_provenance(session.run_dir("b") / f"{n}.mcap") for n in ("stats", "total")}
    assert prov_b["stats"]["key"] == keys["stats"] and prov_b["total"]["key"] != keys["total"]
    assert prov_b["total"]["params"] == {"scale": 3.0}
    up = run_flow(session, load_flow(str(flow_file), ["stats.gain=1.5"]), "c", quiet=True)
    assert _statuses(up) == {"stats": "run", "total": "run"}
    assert read_provenance(session.run_dir("c") / "total.mcap")["inputs"]["/test/stats"] != keys["stats"]
    forced = run_flow(session, load_flow(str(flow_file)), "a", force=True, quiet=True)
    assert _statuses(forced) == {"stats": "run", "total": "run"}


def test_a_stage_whose_input_is_made_again_runs_again(session, flow_file):
    """Run a's `stats` sidecar is damaged, so run b makes it again; b's `total` then reads b's
    new `stats`, not a's `total` of the same key (made from a's input: a stage that is not
    bitwise repeatable, as slam was before v13 and is with `threads` = 0, would make it differ)."""
    from mcap.reader import make_reader

    run_flow(session, load_flow(str(flow_file)), "a", quiet=True)
    path = session.run_dir("a") / "stats.mcap"
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    report = run_flow(session, load_flow(str(flow_file)), "b", quiet=True)
    assert _statuses(report) == {"stats": "run", "total": "run"}
    assert _content(session.run_dir("b") / "total.mcap") == _content(session.run_dir("a") / "total.mcap")


def test_parallel_and_serial_runs_give_identical_sidecars(session, flow_file):
    run_flow(session, load_flow(str(flow_file)), "serial", quiet=True)
    report = run_flow(session, load_flow(str(flow_file)), "parallel", force=True, workers=2, quiet=True)
    assert _statuses(report) == {"stats": "run", "total": "run"}
    for name in ("stats", "total"):
        assert _content(session.run_dir("parallel") / f"{name}.mcap") == _content(session.run_dir("serial") / f"{name}.mcap")
    assert report["stages"]["stats"]["warnings"] == json.loads(
        (session.run_dir("serial") / "report.json").read_text())["stages"]["stats"]["warnings"]


def test_one_pass_gives_the_sidecars_of_a_stage_by_stage_run(session, flow_file):
    flow = load_flow(str(flow_file))
    nodes = plan(flow, set(channel_counts(session.mcap)))
    assert [[n.spec.name for n in p] for p in passes(nodes)] == [["stats", "total"]]  # total reads stats in memory
    run_flow(session, flow, "apart", quiet=True, one_pass=False)
    for workers in (1, 2):
        report = run_flow(session, load_flow(str(flow_file)), f"together{workers}", force=True, workers=workers,
                          quiet=True)
        assert _statuses(report) == {"stats": "run", "total": "run"}
        for name in ("stats", "total"):
            assert _content(session.run_dir(f"together{workers}") / f"{name}.mcap") == \
                _content(session.run_dir("apart") / f"{name}.mcap")


def test_detect_every_third_frame_picks_the_same_frames_on_workers(session, tmp_path):
    """`detect.every` goes by the frame's index in the log: one process and two workers (each
    seeing every other batch of 8) detect on frames 0, 3, 6, ... alike."""
    flow = tmp_path / "every.toml"
    flow.write_text('[stages.detect]\nbackend = "depth"\nevery = 3\n')
    colour = [m.log_time for m in LogReader([session.mcap]).messages(["/camera/camera/color/image_raw"])]
    for workers in (1, 2):
        run_flow(session, load_flow(str(flow)), f"w{workers}", workers=workers, force=True, quiet=True)
    got = [m.log_time for m in LogReader([session.run_dir("w1") / "detect.mcap"]).messages(["/matlens/detections"])]
    assert got == colour[::3] and len(colour) == 16
    assert _content(session.run_dir("w2") / "detect.mcap") == _content(session.run_dir("w1") / "detect.mcap")


@pytest.fixture(scope="module")
def long_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("long")
    simulate(root / "s", "swarm", frames=120, seed=1, width=32, height=24, quiet=True)
    return root / "s"


def _sparse_flow(path: Path, every: int) -> Path:
    path.write_text(f'[stages.stats]\nuses = "tests.stagekit:SparseStats"\nevery = {every}\n'
                    '[stages.batched]\nuses = "tests.stagekit:Batched"\nbatch = 12\n'
                    '[stages.joiner]\nuses = "tests.stagekit:Joiner"\n')
    return path


def _run_in_thread(session, flow: Path, run: str, seconds: float = 120) -> dict:
    box: dict = {}

    def body():
        try:
            box["report"] = run_flow(session, load_flow(str(flow)), run, quiet=True)
        except FlowError as exc:
            box["error"] = exc
    worker = threading.Thread(target=body, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), "the pass hung"
    return box


def test_a_sparse_upstream_with_a_deep_batch_does_not_stall_the_pass(long_session, tmp_path):
    """detect on every eighth frame, a stage answering 12 of those at a time, and a reader of
    every frame: the batch spans 96 disk frames, more than the reader's share of the hub's
    window, so a hub that waited for the idle reader would never feed the batch (it hung)."""
    session = Session.open(long_session)
    flow = _sparse_flow(tmp_path / "sparse.toml", 8)
    nodes = plan(load_flow(str(flow)), set(channel_counts(session.mcap)))
    assert [[n.spec.name for n in p] for p in passes(nodes)] == [["stats", "batched", "joiner"]]
    assert "report" in _run_in_thread(session, flow, "r")
    joined = [m for m in LogReader([session.run_dir("r") / "joiner.mcap"]).messages() if m.topic == "/test/joined"]
    assert len(joined) == 15  # frames 0, 8, ..., 112


def test_an_upstream_that_never_fills_its_batch_stops_the_pass_in_one_sentence(long_session, tmp_path, monkeypatch):
    """One answer in 120 frames never fills a batch of 12: the reader would hold every frame of
    the drive. Past IDLE_WINDOWS (1 here, so that 120 frames are past it) of its limit, with
    every stage idle, the pass stops with a sentence naming the way out, and nothing is finished."""
    monkeypatch.setattr(onepass, "IDLE_WINDOWS", 1)
    session = Session.open(long_session)
    box = _run_in_thread(session, _sparse_flow(tmp_path / "never.toml", 1000), "n")
    assert "stalled" in str(box.get("error")) and "--stage-by-stage" in str(box["error"])
    assert not (session.run_dir("n") / "report.json").exists()


def test_a_reader_of_what_a_stage_writes_at_its_end_runs_in_the_next_pass(session):
    topics = set(channel_counts(session.mcap))
    optimised = plan(load_flow("default", ["map.pose_topic=/matlens/slam/trajectory"]), topics)
    assert [[n.spec.name for n in p] for p in passes(optimised)] == [["detect", "material", "slam"], ["map"]]
    default = plan(load_flow("default"), topics)  # the streamed poses: the map joins the pass
    assert [[n.spec.name for n in p] for p in passes(default)] == [["detect", "material", "slam", "map"]]
    assert [[n.spec.name for n in p] for p in passes(default, together=False)] == [[n.spec.name] for n in default]


def test_a_failing_stage_stops_its_pass_and_nothing_looks_finished(session, tmp_path):
    flow = tmp_path / "fail.toml"
    flow.write_text(FLOW.replace("ImageStats", "FailingStats"))
    with pytest.raises(FlowError, match="failing on frame 5"):
        run_flow(session, load_flow(str(flow)), "f", quiet=True)
    run_dir = session.run_dir("f")
    assert not (run_dir / "stats.mcap").exists() and not (run_dir / "total.mcap").exists()
    assert (run_dir / "stats.mcap.partial").exists() and not (run_dir / "report.json").exists()


def test_a_stage_that_writes_a_streamed_topic_at_its_end_is_named(session, tmp_path):
    flow = tmp_path / "late.toml"
    flow.write_text(FLOW.replace("Accumulate", "LateTotal") + """
[stages.copy]
uses = "relay"
source = "/test/total"
target = "/test/copy"
type = "vision_msgs/msg/Detection2DArray"
""")
    with pytest.raises(FlowError, match="total wrote /test/total in finish.*final_topics"):
        run_flow(session, load_flow(str(flow)), "late", quiet=True)
    assert not (session.run_dir("late") / "copy.mcap").exists()


def test_a_killed_run_leaves_no_complete_sidecar_and_the_rerun_matches(session, flow_file, tmp_path):
    slow = tmp_path / "slow.toml"
    slow.write_text(FLOW.replace("gain = 2.0", "gain = 2.0\nsleep = 0.15"))
    reference = tmp_path / "ref"
    reference.mkdir()
    shutil.copy(session.mcap, reference / "session.mcap")
    run_flow(Session.open(reference), load_flow(str(slow)), "r", quiet=True)

    proc = subprocess.Popen([sys.executable, "-m", "matlens.flows.cli", "run", str(session.root), "--flow", str(slow), "--run", "r"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = session.run_dir("r") / "stats.mcap.partial"
    deadline = time.time() + 60
    while not partial.exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.8)  # a few frames into the stage
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert partial.exists() and not (session.run_dir("r") / "stats.mcap").exists()
    with pytest.raises(LogError, match="not a finished run"):
        Session.open(session.root).sidecars("r")
    report = run_flow(session, load_flow(str(slow)), "r", quiet=True)
    assert _statuses(report) == {"stats": "run", "total": "run"}
    for name in ("stats", "total"):
        assert _content(session.run_dir("r") / f"{name}.mcap") == _content(reference / "runs" / "r" / f"{name}.mcap")


def test_missing_input_fails_before_any_work(session, tmp_path):
    flow = tmp_path / "bad.toml"
    flow.write_text('[stages.needs]\nuses = "tests.stagekit:NeedsPoses"\n')
    proc = run_cli("run", str(session.root), "--flow", str(flow))
    assert proc.returncode == 2
    assert "/matlens/slam/trajectory" in proc.stderr and "slam" in proc.stderr.split("trajectory", 1)[1]
    assert not session.runs_dir.exists() or not any(session.runs_dir.iterdir())


@pytest.mark.parametrize("args, phrase", [
    (["--set", "nosuch.x=1"], "its stages: stats, total"),
    (["--set", "stats.colour=1"], "its parameters: gain, sleep"),
    (["--set", "stats.gain=loud"], "must be a float"),
    (["--set", "stats.gain=-1"], "within"),
    (["--flow", "nonexistent"], "no flow"),
])
def test_bad_flows_and_parameters_name_what_is_valid(session, flow_file, args, phrase):
    cmd = ["run", str(session.root), "--flow", str(flow_file)] + args
    if args[0] == "--flow":
        cmd = ["run", str(session.root)] + args
    proc = run_cli(*cmd)
    assert proc.returncode == 2 and phrase in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_runs_lists_runs_with_their_stages(session, flow_file):
    run_flow(session, load_flow(str(flow_file)), "first", quiet=True)
    run_flow(session, load_flow(str(flow_file), ["total.scale=2"]), "second", quiet=True)
    proc = run_cli("runs", str(session.root), check=True)
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("first") and "stats (run)" in lines[0]
    assert lines[1].startswith("second") and "stats (reused)" in lines[1] and "total (run)" in lines[1]
    rows = json.loads(run_cli("runs", "--json", str(session.root), check=True).stdout)
    assert [r["run"] for r in rows] == ["first", "second"]


def test_cli_run_prints_stage_statuses(session, flow_file):
    proc = run_cli("run", str(session.root), "--flow", str(flow_file), "--run", "cli", check=True)
    assert "stats" in proc.stdout and "16 frames" in proc.stdout
    again = run_cli("run", str(session.root), "--flow", str(flow_file), "--run", "cli", check=True)
    assert (again.stdout + again.stderr).count("reused") >= 2  # the status table and the runner's note


def test_a_pass_sets_up_every_stage_before_any_processes_a_frame(session, tmp_path):
    """The stages of one pass run on threads. A setup that imports a large package (the material
    stage imports torch on a first run) raced scipy in another stage's thread, which read the
    half-imported module and raised; now every stage is set up before the threads start."""
    from tests.stagekit import SetupClock

    flow = tmp_path / "clock.toml"
    flow.write_text('[stages.slow]\nuses = "tests.stagekit:SetupClock"\nsetup_s = 0.5\ntopic = "/test/slow"\n'
                    '[stages.quick]\nuses = "tests.stagekit:SetupClock"\ntopic = "/test/quick"\n')
    SetupClock.events.clear()
    run_flow(session, load_flow(str(flow)), "clock", workers=1, quiet=True)
    set_up = [t for e, t in SetupClock.events if e == "set up"]
    frames = [t for e, t in SetupClock.events if e == "frame"]
    assert len(set_up) == 2 and len(frames) == 2 * 16
    assert min(frames) > max(set_up)
