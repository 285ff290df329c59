"""matlens import: the real TUM RGB-D sample in ../shared/data becomes a session."""

from __future__ import annotations

import shutil
import subprocess

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from flows.flowdef import load_flow
from flows.ingest import associate, read_list
from flows.mcaplog import LogReader
from flows.runner import run_flow
from flows.session import Session
from stages.geometry import quat_to_matrix
from tests.conftest import ROOT, SHARED_DATA, run_cli

TUM = SHARED_DATA / "tum_fr1_rpy_head30"
pytestmark = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data is not beside the checkout")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("tum") / "tum-fr1-rpy"
    proc = run_cli("import", str(TUM), str(out), check=True)
    assert "30 frame pairs" in proc.stdout
    return Session.open(out)


@pytest.fixture(scope="module")
def frames(session):
    by_time = {}
    for m, obj in LogReader([session.mcap]).decoded():
        by_time.setdefault(m.log_time, {})[m.topic] = obj
    return by_time


def test_thirty_pairs_at_the_colour_timestamps(frames):
    rgb = read_list(TUM / "rgb.txt")
    assert len(frames) == 30
    assert sorted(frames) == [int(round(t * 1e9)) for t, _ in rgb[:30]]
    for f in frames.values():
        assert set(f) >= {"/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                          "/camera/camera/color/camera_info", "/groundtruth/pose"}


def test_images_and_depth_are_the_files(frames):
    rgb, depth = read_list(TUM / "rgb.txt"), read_list(TUM / "depth.txt")
    pairs = associate([t for t, _ in rgb], [t for t, _ in depth])
    i, j = pairs[7]
    f = frames[int(round(rgb[i][0] * 1e9))]
    colour = f["/camera/camera/color/image_raw"]
    want = cv2.cvtColor(cv2.imread(str(TUM / rgb[i][1][0])), cv2.COLOR_BGR2RGB)
    assert colour.encoding == "rgb8" and np.array_equal(colour.data.reshape(480, 640, 3), want)
    d = f["/camera/camera/aligned_depth_to_color/image_raw"]
    raw = cv2.imread(str(TUM / depth[j][1][0]), cv2.IMREAD_UNCHANGED).astype(np.float64)
    mm = d.data.view(np.uint16).reshape(480, 640).astype(np.float64)
    assert d.encoding == "16UC1" and np.abs(mm - raw / 5).max() <= 0.5  # scale 5000 -> millimetres
    k = f["/camera/camera/color/camera_info"].k
    assert list(k[[0, 4, 2, 5]]) == [517.3, 516.5, 318.6, 255.3]


def test_poses_are_the_ground_truth_interpolated(frames):
    gt = read_list(TUM / "groundtruth.txt")
    times = np.array([t for t, _ in gt])
    values = np.array([[float(v) for v in vals] for _, vals in gt])
    for t_ns, f in frames.items():
        t = t_ns / 1e9
        i = int(np.searchsorted(times, t))
        a = (t - times[i - 1]) / (times[i] - times[i - 1])
        pose = f["/groundtruth/pose"].pose
        p = [pose.position.x, pose.position.y, pose.position.z]
        assert p == pytest.approx((1 - a) * values[i - 1, :3] + a * values[i, :3], abs=1e-6)
        # the rotation lies between its neighbours: angle to each adds up to the angle between them
        R = quat_to_matrix(pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w)
        R0, R1 = quat_to_matrix(*values[i - 1, 3:]), quat_to_matrix(*values[i, 3:])

        def angle(A, B):
            return np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))

        assert angle(R0, R) + angle(R, R1) == pytest.approx(angle(R0, R1), abs=1e-6)
        assert angle(R0, R) == pytest.approx(a * angle(R0, R1), abs=1e-6)


def test_imported_session_is_valid_for_other_tools_and_runs(session):
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    check = subprocess.run([rerun, "mcap", "check", str(session.mcap)], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stdout
    factory = DecoderFactory()
    with open(session.mcap, "rb") as f:
        n = sum(1 for schema, channel, msg in make_reader(f).iter_messages()
                if factory.decoder_for(channel.message_encoding, schema)(msg.data) is not None)
    assert n == 30 * 5
    report = run_flow(session, load_flow("default"), "default", quiet=True)
    assert report["stages"]["detect"]["frames"] == 30


def test_unknown_sources_and_cameras_are_one_sentence(tmp_path):
    proc = run_cli("import", str(tmp_path), str(tmp_path / "out"))
    assert proc.returncode == 2 and "not a source" in proc.stderr
    odd = tmp_path / "mydata"
    shutil.copytree(TUM, odd)
    proc = run_cli("import", str(odd), str(tmp_path / "o2"))
    assert proc.returncode == 2 and "--intrinsics" in proc.stderr
    run_cli("import", str(odd), str(tmp_path / "o3"), "--intrinsics", "500,500,320,240", check=True)
