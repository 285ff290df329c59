"""matlens record: the real D435 bag played through pyrealsense2 as if it were the camera."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from matlens.flows.log.reader import LogReader
from matlens.flows.log.summary import summarize
from matlens.flows.sources.realsense import depth_to_colour, register_depth
from matlens.stages.images import image_array
from tests.conftest import ROOT, run_cli, wait_for_bytes
from tests.rsbag import PERIOD_NS, REAL_BAG, repeated_bag

rs = pytest.importorskip("pyrealsense2")
needs_bag = pytest.mark.skipif(not REAL_BAG.is_file(), reason=f"{REAL_BAG} is missing")
RGB, DEPTH, INFO = ("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                    "/camera/camera/color/camera_info")


def frames_of(path: Path) -> dict:
    """{log time: {topic: message}} of the log times with a colour frame (import also keeps the
    bag's other channels, at their own times)."""
    by_time = {}
    for m, obj in LogReader([path]).decoded():
        by_time.setdefault(m.log_time, {})[m.topic] = obj
    return {t: f for t, f in by_time.items() if RGB in f}


def rerun_check(path: Path) -> None:
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    check = subprocess.run([rerun, "mcap", "check", str(path)], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stdout + check.stderr


def bag_streams():
    """The real bag's messages read with rosbags: {topic: [messages]}."""
    from rosbags.highlevel import AnyReader

    out = {}
    with AnyReader([REAL_BAG]) as r:
        for conn, _, raw in r.messages():
            out.setdefault(conn.topic, []).append(r.deserialize(raw, conn.msgtype))
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    rec = run_cli("record", str(root / "rec"), "--transport", "raw", "--from-file", str(REAL_BAG), check=True)
    run_cli("import", str(REAL_BAG), str(root / "imp"), check=True)
    return rec, frames_of(root / "rec" / "session.mcap"), frames_of(root / "imp" / "session.mcap"), root


@needs_bag
def test_from_file_gives_the_frame_import_gives(recorded):
    rec, got, imported, root = recorded
    assert "1 frames" in rec.stdout and "dropped 0 (writer behind) + 0 (camera)" in rec.stdout
    assert sorted(got) == sorted(imported) and len(got) == 1  # same log time: the same clock mapping
    (t, f), g = next(iter(got.items())), next(iter(imported.values()))
    assert t == 1534232519786 * 10**6  # the colour frame's time of arrival (host ms) of the recording
    rgb = f[RGB].data.reshape(480, 640, 3)
    assert f[RGB].encoding == "rgb8" and np.array_equal(rgb, g[RGB].data.reshape(480, 640, 3))
    bag = bag_streams()
    assert np.array_equal(rgb, image_array(bag["/device_0/sensor_1/Color_0/image/data"][0]))
    assert np.allclose(f[INFO].k, g[INFO].k) and f[INFO].k[0] == pytest.approx(613.2037, abs=1e-3)
    rerun_check(root / "rec" / "session.mcap")


@needs_bag
def test_from_file_depth_agrees_with_the_importers_registration(recorded):
    """rs.align paired the colour frame with depth frame #170: import's registration of #170 agrees."""
    got = recorded[1]
    aligned = next(iter(got.values()))[DEPTH]
    assert aligned.encoding == "16UC1"
    ours = aligned.data.view(np.uint16).reshape(480, 640).astype(np.float64)
    bag = bag_streams()
    depth = [image_array(m) for m in bag["/device_0/sensor_0/Depth_0/image/data"]]
    assert [m.header.seq for m in bag["/device_0/sensor_0/Depth_0/image/data"]] == [169, 170]
    T = depth_to_colour(bag["/device_0/sensor_0/Depth_0/tf/0"][0], bag["/device_0/sensor_1/Color_0/tf/0"][0])
    k_d, k_c = bag["/device_0/sensor_0/Depth_0/info/camera_info"][0].K, bag["/device_0/sensor_1/Color_0/info/camera_info"][0].K
    theirs = register_depth(depth[1], k_d, k_c, T, (480, 640)).astype(np.float64)
    both = (ours > 0) & (theirs > 0)
    assert both.mean() > 0.95 and ((ours > 0) == (theirs > 0)).mean() > 0.99
    assert (np.abs(ours - theirs)[both] <= 1).mean() > 0.99  # millimetres, as 16UC1
    assert (np.abs(ours - theirs)[both] / theirs[both] <= 0.01).mean() > 0.999


@needs_bag
def test_a_longer_recording_keeps_every_frame_on_one_clock(tmp_path):
    bag = repeated_bag(tmp_path / "long.bag", 12)
    rec = run_cli("record", str(tmp_path / "rec"), "--transport", "raw", "--from-file", str(bag), check=True)
    assert "12 frames" in rec.stdout and "dropped 0 (writer behind) + 0 (camera)" in rec.stdout
    times = sorted(frames_of(tmp_path / "rec" / "session.mcap"))
    assert len(times) == 12 and np.allclose(np.diff(times), PERIOD_NS, atol=1000)
    run_cli("import", str(bag), str(tmp_path / "imp"), check=True)
    assert sorted(frames_of(tmp_path / "imp" / "session.mcap")) == times
    meta = {m["name"]: m["data"] for m in summarize(tmp_path / "rec" / "session.mcap")["metadata"]}["matlens.record"]
    assert meta["serial_number"] == "728612070259" and meta["frames"] == "12" and float(meta["depth_scale"]) == pytest.approx(0.001)
    short = run_cli("record", str(tmp_path / "short"), "--transport", "raw", "--from-file", str(bag), "--duration", "0.9", check=True)
    assert "3 frames" in short.stdout  # 0, 1/3 and 2/3 s: --duration counts on the recording's own clock


def _start(tmp_path, bag) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "matlens.flows.cli", "record", str(tmp_path / "rec"), "--transport", "raw",
                             "--from-file", str(bag), "--real-time"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@needs_bag
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_finishes_the_file_cleanly(tmp_path, sig):
    bag = repeated_bag(tmp_path / "long.bag", 40)  # 13 s at its recorded pace
    proc = _start(tmp_path, bag)
    wait_for_bytes(tmp_path / "rec" / "session.mcap.partial", proc, 3 << 20)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    path = tmp_path / "rec" / "session.mcap"
    s = summarize(path)
    n = {c["topic"]: c["count"] for c in s["channels"]}[RGB]
    assert s["complete"] and 2 <= n < 40 and f"{n} frames" in out
    assert all(set(f) == {RGB, DEPTH, INFO, "/camera/camera/aligned_depth_to_color/camera_info"}
               for f in frames_of(path).values())


@needs_bag
def test_a_killed_recorder_leaves_a_file_repair_recovers(tmp_path):
    bag = repeated_bag(tmp_path / "long.bag", 40)
    proc = _start(tmp_path, bag)
    partial = tmp_path / "rec" / "session.mcap.partial"
    wait_for_bytes(partial, proc, 6 << 20)
    proc.kill()
    proc.wait(timeout=30)
    assert not (tmp_path / "rec" / "session.mcap").exists()
    run_cli("repair", str(partial), "-o", str(tmp_path / "fixed.mcap"), check=True)
    frames = frames_of(tmp_path / "fixed.mcap")
    whole = [t for t, f in frames.items() if {RGB, DEPTH, INFO} <= set(f)]
    assert len(whole) >= 2 and np.allclose(np.diff(sorted(whole)), PERIOD_NS, atol=1000)
    rerun_check(tmp_path / "fixed.mcap")
    again = run_cli("record", str(tmp_path / "rec"), "--from-file", str(REAL_BAG))  # never overwrites the remains
    assert again.returncode == 2 and "matlens repair" in again.stderr and partial.stat().st_size > 6 << 20


def test_no_camera_and_no_file_is_one_sentence(tmp_path):
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    proc = run_cli("record", str(tmp_path / "s"))
    assert proc.returncode == 2 and "no RealSense camera is connected" in proc.stderr and "--from-file" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "s").exists()
    proc = run_cli("record", str(tmp_path / "s"), "--from-file", str(tmp_path / "missing.bag"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr
