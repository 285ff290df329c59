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
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data is not beside the checkout")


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


@needs_tum
def test_thirty_pairs_at_the_colour_timestamps(frames):
    rgb = read_list(TUM / "rgb.txt")
    assert len(frames) == 30
    assert sorted(frames) == [int(round(t * 1e9)) for t, _ in rgb[:30]]
    for f in frames.values():
        assert set(f) >= {"/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                          "/camera/camera/color/camera_info", "/groundtruth/pose"}


@needs_tum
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


@needs_tum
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


@needs_tum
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


@needs_tum
def test_unknown_sources_and_cameras_are_one_sentence(tmp_path):
    proc = run_cli("import", str(tmp_path), str(tmp_path / "out"))
    assert proc.returncode == 2 and "not a source" in proc.stderr
    odd = tmp_path / "mydata"
    shutil.copytree(TUM, odd)
    proc = run_cli("import", str(odd), str(tmp_path / "o2"))
    assert proc.returncode == 2 and "--intrinsics" in proc.stderr
    run_cli("import", str(odd), str(tmp_path / "o3"), "--intrinsics", "500,500,320,240", check=True)


def _bag_frames(n=4, w=32, h=24):
    rng = np.random.default_rng(0)
    return [(1_700_000_000_000_000_000 + i * 33_333_333, rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
             rng.integers(300, 5000, (h, w), dtype=np.uint16)) for i in range(n)]


def _write_bag(path, ros1: bool, layout: str, compressed: bool):
    """A realsense-ros style bag written with rosbags' own writers."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    cam = "/camera/camera" if layout == "ros4" else "/camera"
    frames = _bag_frames()

    def header(t):
        stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
        kw = {"seq": 0} if ros1 else {}
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="camera_color_optical_frame", **kw)

    if ros1:
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        writer, ser = Writer(path, version=8), store.serialize_cdr
    with writer:
        colour_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        colour_topic = f"{cam}/color/image_raw" + ("/compressed" if compressed else "")
        c_col = writer.add_connection(colour_topic, colour_type, typestore=store)
        c_dep = writer.add_connection(f"{cam}/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", typestore=store)
        c_inf = writer.add_connection(f"{cam}/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store)
        for t, rgb, depth in frames:
            h, w = depth.shape
            if compressed:
                ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                colour = T["sensor_msgs/msg/CompressedImage"](header=header(t), format="rgb8; png compressed bgr8",
                                                              data=np.frombuffer(png.tobytes(), np.uint8))
            else:
                colour = T["sensor_msgs/msg/Image"](header=header(t), height=h, width=w, encoding="bgr8", is_bigendian=0,
                                                    step=w * 3, data=rgb[..., ::-1].copy().reshape(-1))
            dep = T["sensor_msgs/msg/Image"](header=header(t + 2_000_000), height=h, width=w, encoding="16UC1",
                                             is_bigendian=0, step=w * 2, data=depth.view(np.uint8).reshape(-1))
            k = np.array([30.0, 0, 16, 0, 30, 12, 0, 0, 1])
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            info_kw = dict(header=header(t), height=h, width=w, distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi)
            if ros1:
                info = T["sensor_msgs/msg/CameraInfo"](D=np.zeros(5), K=k, R=np.eye(3).reshape(-1), P=np.zeros(12), **info_kw)
            else:
                info = T["sensor_msgs/msg/CameraInfo"](d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=np.zeros(12), **info_kw)
            for conn, msg, typ in ((c_col, colour, colour_type), (c_dep, dep, "sensor_msgs/msg/Image"),
                                   (c_inf, info, "sensor_msgs/msg/CameraInfo")):
                writer.write(conn, t, ser(msg, typ))
    return frames


@pytest.mark.parametrize("ros1, layout, compressed", [(True, "old", False), (False, "ros4", True), (False, "ros4", False)])
def test_bags_import_losslessly(tmp_path, ros1, layout, compressed):
    src = tmp_path / ("in.bag" if ros1 else "in_bag")
    frames = _write_bag(src, ros1, layout, compressed)
    out = tmp_path / "s"
    proc = run_cli("import", str(src), str(out), check=True)
    assert f"{len(frames)} frame pairs" in proc.stdout
    got = {}
    for m, obj in LogReader([out / "session.mcap"]).decoded():
        got.setdefault(m.log_time, {})[m.topic] = obj
    assert sorted(got) == [t for t, _, _ in frames]
    for t, rgb, depth in frames:
        f = got[t]
        img = f["/camera/camera/color/image_raw"]
        assert np.array_equal(img.data.reshape(rgb.shape), rgb)
        d = f["/camera/camera/aligned_depth_to_color/image_raw"]
        assert np.array_equal(d.data.view(np.uint16).reshape(depth.shape), depth)
        assert list(f["/camera/camera/color/camera_info"].k[[0, 2, 4, 5]]) == [30.0, 16.0, 30.0, 12.0]
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    assert subprocess.run([rerun, "mcap", "check", str(out / "session.mcap")], capture_output=True).returncode == 0


def test_bag_without_the_topics_names_what_it_has(tmp_path):
    src = tmp_path / "in.bag"
    _write_bag(src, True, "old", False)
    proc = run_cli("import", str(src), str(tmp_path / "s"), "--color-topic", "/nope")
    assert proc.returncode == 2 and "/camera/color/image_raw" in proc.stderr
