"""matlens record --replay: a simulated session played through a software D435 (pyrealsense2's
software_device), recorded by the live camera path (stream config, rs.align, queue, writer,
signals), checked against the session it played and against an independent rs.align model."""

from __future__ import annotations

import collections
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import maximum_filter, minimum_filter

from matlens.flows.log.reader import LogReader
from matlens.flows.log.summary import summarize
from matlens.flows.sources.realsense import d435_depth_camera, register_depth, unregister_depth
from matlens.flows.sources.replay import SERIAL
from matlens.stages.images import image_array
from tests.conftest import ROOT, run_cli, wait_for_bytes
from tests.test_record import rerun_check

rs = pytest.importorskip("pyrealsense2")
RGB, DEPTH, INFO = ("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                    "/camera/camera/color/camera_info")
CAMERA = {RGB, DEPTH, INFO, "/camera/camera/aligned_depth_to_color/camera_info"}
FRAMES = 8


def frames_of(path: Path) -> dict:
    by_time = {}
    for m, obj in LogReader([path]).decoded(topics=sorted(CAMERA)):
        by_time.setdefault(m.log_time, {})[m.topic] = obj
    return by_time


def raw_messages(path: Path) -> list:
    """Every message as (topic, log time, bytes), in log-time order; messages of one log time by
    topic (the recorder's threads may write a frame's camera_info and images in either order)."""
    return sorted(((m.topic, m.log_time, bytes(m.data)) for m in LogReader([path]).messages()),
                  key=lambda x: (x[1], x[0]))


def pair(source: dict, recorded: dict) -> dict:
    """source time -> recorded time: the SDK carries stamps as ms doubles, so they agree to < 1 us."""
    out = {}
    for t in recorded:
        near = min(source, key=lambda s: abs(s - t))
        assert abs(near - t) < 1000, (near, t)
        out[near] = t
    return out


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    run_cli("simulate", str(root / "sim"), "--frames", str(FRAMES), "--seed", "7", check=True)
    rec = run_cli("record", str(root / "rec"), "--transport", "raw", "--replay", str(root / "sim"), check=True)
    return root, rec, frames_of(root / "sim" / "session.mcap"), frames_of(root / "rec" / "session.mcap")


def test_every_frame_with_its_intrinsics(session):
    root, rec, src, got = session
    assert f"{FRAMES} frames" in rec.stdout and "dropped 0 (writer behind) + 0 (camera)" in rec.stdout
    assert len(got) == FRAMES and sorted(pair(src, got)) == sorted(src)
    for s, t in pair(src, got).items():
        assert set(got[t]) == CAMERA
        assert np.array_equal(image_array(got[t][RGB]), image_array(src[s][RGB]))
        assert np.allclose(got[t][INFO].k, src[s][INFO].k, atol=1e-3) and got[t][INFO].width == src[s][INFO].width
    meta = {m["name"]: m["data"] for m in summarize(root / "rec" / "session.mcap")["metadata"]}["matlens.record"]
    assert meta["serial_number"] == SERIAL and meta["source"].startswith("replay of ") and meta["dropped_queue"] == "0"
    rerun_check(root / "rec" / "session.mcap")


def test_aligned_depth_is_rs_align_of_what_the_camera_sent(session):
    """The camera gets depth re-projected into a D435 depth camera (fx 390 at 640 wide, the colour
    camera 14 mm to its side); the recorder's rs.align must bring it back as our own numpy model
    of rs.align (checked against the real D435 bag in test_ingest/test_record) does."""
    root, _, src, got = session
    info = next(iter(src.values()))[INFO]
    k_c = np.asarray(info.k).reshape(3, 3)
    k_d, T = d435_depth_camera(info.width, info.height)
    shape = (info.height, info.width)
    for s, t in pair(src, got).items():
        source = image_array(src[s][DEPTH])
        sent = unregister_depth(source, k_c, k_d, T, shape)
        assert 0.3 < (sent > 0).mean() < 0.6  # the wider depth camera sees more than the colour one shows
        ours = image_array(got[t][DEPTH]).astype(np.float64)
        model = register_depth(sent, k_d, k_c, T, shape).astype(np.float64)
        both = (ours > 0) & (model > 0)
        assert ((ours > 0) == (model > 0)).mean() > 0.99
        assert (np.abs(ours - model)[both] <= 1).mean() > 0.99  # millimetres
        # against the session: every aligned pixel takes a depth of its own 5 x 5 neighbourhood
        # (rs.align spreads each coarser depth pixel over the colour pixels it covers, the nearest wins)
        src_f = source.astype(np.float64)
        lo = minimum_filter(np.where(source > 0, src_f, np.inf), 5)
        hi = maximum_filter(src_f, 5)
        valid = (source > 0) & (ours > 0)
        assert ((ours > 0) == (source > 0)).mean() > 0.98
        assert ((ours >= lo) & (ours <= hi))[valid].mean() > 0.99


def _start(root: Path, out: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "matlens.flows.cli", "record", str(root / out), "--transport", "raw", "--replay",
                             str(root / "sim"), "--real-time", "--repeat", "40", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("moment,sig", [("start", signal.SIGINT), ("file", signal.SIGTERM),
                                        ("first chunk", signal.SIGINT), ("later", signal.SIGTERM)])
def test_a_signal_at_any_moment_leaves_a_finished_file(session, moment, sig):
    root = session[0]
    out = f"sig-{moment.replace(' ', '-')}"
    proc = _start(root, out)
    partial = root / out / "session.mcap.partial"
    if moment == "start":
        time.sleep(1.0)  # still importing, opening the session or starting the pipeline
    elif moment == "file":
        wait_for_bytes(partial, proc, 0)
    else:
        wait_for_bytes(partial, proc, (1 << 20) if moment == "first chunk" else (20 << 20))
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert not partial.exists()
    path = root / out / "session.mcap"
    if not path.exists():  # stopped before the first frame: nothing is left, not even the folder
        assert moment in ("start", "file") and not (root / out).exists()
        if moment == "file" or "Traceback" not in stderr:  # (a Ctrl-C while Python imports matlens has one)
            assert proc.returncode == 2 and "nothing was recorded" in stderr and "Traceback" not in stderr
        return
    assert proc.returncode == 0, stderr
    s = summarize(path)
    frames = frames_of(path)
    assert s["complete"] and f"{len(frames)} frames" in stdout and len(frames) < 40 * FRAMES
    assert all(set(f) == CAMERA for f in frames.values())
    if moment == "later":
        assert len(frames) >= 15


def test_a_killed_recorder_leaves_a_partial_that_repair_recovers(session):
    root, _, src, _ = session
    proc = _start(root, "killed")
    partial = root / "killed" / "session.mcap.partial"
    wait_for_bytes(partial, proc, 20 << 20)
    proc.kill()
    proc.wait(timeout=30)
    assert not (root / "killed" / "session.mcap").exists()
    run_cli("repair", str(partial), "-o", str(root / "fixed.mcap"), check=True)
    frames = frames_of(root / "fixed.mcap")
    whole = sorted(t for t, f in frames.items() if set(f) == CAMERA)
    assert len(whole) >= 10
    period = np.diff(sorted(src)).mean()
    assert np.allclose(np.diff(whole[:FRAMES]), period, atol=1000)  # the replay's steady 30 fps
    rerun_check(root / "fixed.mcap")


def test_live_view_rrd_and_the_recording_is_the_same_with_it(session, tmp_path):
    root = session[0]
    rrd = tmp_path / "live.rrd"
    proc = run_cli("record", str(tmp_path / "rec"), "--transport", "raw", "--replay", str(root / "sim"), "--view", str(rrd),
                   "--flow", "default", check=True)
    assert f"{FRAMES} frames" in proc.stdout and "dropped 0 (writer behind)" in proc.stdout
    assert raw_messages(tmp_path / "rec" / "session.mcap") == raw_messages(root / "rec" / "session.mcap")
    meta = [summarize(p / "session.mcap")["metadata"] for p in (tmp_path / "rec", root / "rec")]
    assert meta[0] == meta[1]
    from tests.test_view import _read_rrd, _verify

    rows, times, static = _read_rrd(rrd)
    recorded = set(frames_of(tmp_path / "rec" / "session.mcap"))
    shown = int(proc.stdout.split("live view: ")[1].split(" frames shown")[0])
    skipped = int(proc.stdout.split("shown, ")[1].split(" skipped")[0])
    assert shown >= 1 and shown + skipped == FRAMES  # every recorded frame offered, the busy viewer skips some
    assert rows["/camera/color"] == rows["/camera/depth"] == shown
    assert times["/camera/color"] == times["/camera/depth"] and times["/camera/color"] <= recorded
    assert "/camera" in static and rows["/camera/detections"] >= 1
    _verify(rrd)


def test_bad_requests_are_one_sentence(session, tmp_path):
    root = session[0]
    cases = [(("--replay", str(tmp_path / "nope")), "does not exist"),
             (("--replay", str(root / "sim"), "--from-file", str(tmp_path / "x.bag")), "not both"),
             (("--replay", str(root / "sim"), "--flow", "default"), "--view"),
             (("--replay", str(root / "sim"), "--view", str(tmp_path / "v.txt")), "FILE.rrd"),
             (("--replay", str(root / "sim"), "--serial", "123"), f"connected: {SERIAL}"),
             (("--replay", str(root / "sim"), "--width", "320"), "cannot stream 320x480")]
    for args, words in cases:
        proc = run_cli("record", str(tmp_path / "s"), *args)
        assert proc.returncode == 2 and words in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert not (tmp_path / "s").exists()
