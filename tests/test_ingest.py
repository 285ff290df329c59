"""matlens import: the real TUM RGB-D sample of tests/data becomes a session; bags and MCAP files too."""

from __future__ import annotations

import shutil
import subprocess

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.sources.ingest import associate, read_list
from matlens.flows.log.reader import LogReader
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.stages.geometry import quat_to_matrix
from tests.conftest import ROOT, TUM_SAMPLE, run_cli

TUM = TUM_SAMPLE  # 10 frames in tests/data
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason=f"{TUM} is missing")
N_TUM = 10


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("tum") / "tum-fr1-rpy"
    proc = run_cli("import", str(TUM), str(out), check=True)
    assert f"{N_TUM} frame pairs" in proc.stdout
    return Session.open(out)


@pytest.fixture(scope="module")
def frames(session):
    by_time = {}
    for m, obj in LogReader([session.mcap]).decoded():
        by_time.setdefault(m.log_time, {})[m.topic] = obj
    return by_time


@needs_tum
def test_every_pair_at_the_colour_timestamps(frames):
    rgb = read_list(TUM / "rgb.txt")
    assert len(frames) == N_TUM
    assert sorted(frames) == [int(round(t * 1e9)) for t, _ in rgb[:N_TUM]]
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
def test_imported_session_is_valid_for_other_tools_and_runs(session, tmp_path):
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    check = subprocess.run([rerun, "mcap", "check", str(session.mcap)], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stdout
    factory = DecoderFactory()
    with open(session.mcap, "rb") as f:
        n = sum(1 for schema, channel, msg in make_reader(f).iter_messages()
                if factory.decoder_for(channel.message_encoding, schema)(msg.data) is not None)
    assert n == N_TUM * 5
    flow_file = tmp_path / "detect.toml"  # the detect stage alone: the default flow grows with the project
    flow_file.write_text('[stages.detect]\nbackend = "depth"\n')
    report = run_flow(session, load_flow(str(flow_file)), "detect", quiet=True)
    assert report["stages"]["detect"]["frames"] == N_TUM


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


# ---- the RealSense SDK's own bag layout -------------------------------------------------

from tests.conftest import REAL_BAG  # the fixture in tests/data
needs_bag = pytest.mark.skipif(not REAL_BAG.is_file(), reason=f"{REAL_BAG} is missing")
SDK_DEPTH, SDK_COLOUR = "/device_0/sensor_0/Depth_0", "/device_0/sensor_1/Color_0"


@pytest.fixture(scope="module")
def sdk_bag():
    """The real D435 bag read with rosbags ({topic: [messages]}) and, when pyrealsense2 is there,
    rs.align's output and the raw depth of the frameset librealsense plays."""
    from rosbags.highlevel import AnyReader

    msgs = {}
    with AnyReader([REAL_BAG]) as r:
        for conn, _, raw in r.messages():
            msgs.setdefault(conn.topic, []).append(r.deserialize(raw, conn.msgtype))
    rs = pytest.importorskip("pyrealsense2")
    pipe, cfg = rs.pipeline(), rs.config()
    cfg.enable_device_from_file(str(REAL_BAG), repeat_playback=False)
    pipe.start(cfg).get_device().as_playback().set_real_time(False)
    frames = pipe.wait_for_frames(5000)
    raw_depth = np.asanyarray(frames.get_depth_frame().get_data()).copy()
    number = frames.get_depth_frame().get_frame_number()
    aligned = np.asanyarray(rs.align(rs.stream.color).process(frames).get_depth_frame().get_data()).copy()
    pipe.stop()
    return msgs, raw_depth, number, aligned


def _registered(msgs, depth, inverse=False):
    from matlens.flows.sources.realsense import depth_to_colour, register_depth

    T = depth_to_colour(msgs[f"{SDK_DEPTH}/tf/0"][0], msgs[f"{SDK_COLOUR}/tf/0"][0])
    return register_depth(depth, msgs[f"{SDK_DEPTH}/info/camera_info"][0].K, msgs[f"{SDK_COLOUR}/info/camera_info"][0].K,
                          np.linalg.inv(T) if inverse else T, (480, 640)).astype(np.float64)


@needs_bag
def test_registration_matches_rs_align_and_the_inverse_transform_does_not(sdk_bag):
    """The tf/0 direction, measured: librealsense's own rs.align is the oracle on the same frames."""
    from matlens.stages.images import image_array

    msgs, raw_depth, number, aligned = sdk_bag
    by_seq = {m.header.seq: image_array(m) for m in msgs[f"{SDK_DEPTH}/image/data"]}
    assert np.array_equal(by_seq[number], raw_depth)  # rosbags and librealsense read the same depth frame
    ref = aligned.astype(np.float64)
    agree = {}
    for inverse in (False, True):
        ours = _registered(msgs, raw_depth, inverse)
        both = (ours > 0) & (ref > 0)
        agree[inverse] = ((np.abs(ours - ref)[both] <= 1).mean(), (np.abs(ours - ref)[both] / ref[both] <= 0.01).mean(),
                          ((ours > 0) == (ref > 0)).mean())
    assert agree[False][0] > 0.99 and agree[False][1] > 0.999 and agree[False][2] > 0.99
    assert agree[True][1] < 0.5  # the other direction puts depth on the wrong pixels


@pytest.fixture(scope="module")
def sdk_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("sdk") / "d435"
    proc = run_cli("import", str(REAL_BAG), str(out), check=True)
    assert "1 frame pairs" in proc.stdout
    return out / "session.mcap"


@needs_bag
def test_sdk_bag_imports_as_colour_with_registered_depth(sdk_session, sdk_bag):
    from matlens.stages.images import image_array

    msgs = sdk_bag[0]
    (t, f), = [(t, f) for t, f in _frames(sdk_session).items() if "/camera/camera/color/image_raw" in f]
    colour = msgs[f"{SDK_COLOUR}/image/data"][0]
    assert t == 1534232519786 * 10**6  # hardware clock anchored at the frame's time of arrival (2018-08-14)
    assert np.array_equal(f["/camera/camera/color/image_raw"].data.reshape(480, 640, 3), image_array(colour))
    info = f["/camera/camera/color/camera_info"]
    assert np.allclose(info.k, msgs[f"{SDK_COLOUR}/info/camera_info"][0].K) and info.distortion_model == "plumb_bob"
    assert np.allclose(info.p[[0, 2, 5, 6]], info.k[[0, 2, 4, 5]]) and np.allclose(info.r, np.eye(3).reshape(-1))
    depth = f["/camera/camera/aligned_depth_to_color/image_raw"].data.view(np.uint16).reshape(480, 640)
    # paired with the nearest depth frame (#169, 102 ms before the colour frame), registered
    nearest = next(m for m in msgs[f"{SDK_DEPTH}/image/data"] if m.header.seq == 169)
    assert np.array_equal(depth, _registered(msgs, image_array(nearest)))
    assert (depth > 0).mean() > 0.95 and 300 < np.median(depth[depth > 0]) < 10000  # millimetres
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    assert subprocess.run([rerun, "mcap", "check", str(sdk_session)], capture_output=True).returncode == 0
    factory = DecoderFactory()
    with open(sdk_session, "rb") as fh:
        counts = {}
        for s, c, m in make_reader(fh).iter_messages():
            assert factory.decoder_for(c.message_encoding, s)(m.data) is not None
            counts[c.topic] = counts.get(c.topic, 0) + 1
    # the four camera topics, and every other channel of the bag as it was (the SDK's options, metadata, extrinsics)
    normalised = {f"{SDK_COLOUR}/image/data", f"{SDK_DEPTH}/image/data", f"{SDK_COLOUR}/info/camera_info"}
    assert {k: v for k, v in counts.items() if not k.startswith("/camera/")} == \
        {k: len(v) for k, v in msgs.items() if k not in normalised}
    assert sum(v for k, v in counts.items() if k.startswith("/camera/")) == 4


def _frames(path):
    by_time = {}
    for m, obj in LogReader([path]).decoded():
        by_time.setdefault(m.log_time, {})[m.topic] = obj
    return by_time


# ---- external trajectories --------------------------------------------------------------

RELAY_POSES = """
[stages.poses]
uses = "relay"
source = "/external/trajectory"
target = "/matlens/relay/pose"
type = "geometry_msgs/msg/PoseStamped"
"""


def _external_world_poses(session):
    """The session's ground truth as an external SLAM would report it: in a world of its own."""
    from tests.trajfiles import from_pose_messages

    msgs = [(m.log_time, obj) for m, obj in LogReader([session.mcap]).decoded(topics=["/groundtruth/pose"])]
    _, poses = from_pose_messages([o for _, o in msgs])
    A = np.eye(4)
    A[:3, :3] = quat_to_matrix(0.1, -0.2, 0.3, 0.9)
    A[:3, 3] = (1.0, -2.0, 0.5)
    return np.array([t for t, _ in msgs]), A @ poses


def _poses_of(path, topic="/external/trajectory"):
    from tests.trajfiles import from_pose_messages

    got = [(m.log_time, obj) for m, obj in LogReader([path]).decoded(topics=[topic])]
    stamps, poses = from_pose_messages([o for _, o in got])
    return [t for t, _ in got], stamps, poses, [o.header.frame_id for _, o in got]


@needs_tum
def test_tum_trajectory_becomes_a_pose_sidecar_of_the_run(session, tmp_path):
    from matlens.flows.log.summary import read_provenance
    from matlens.flows.log.session import file_digest
    from tests.trajfiles import write_tum

    times, poses = _external_world_poses(session)
    keep = [i for i in range(len(times)) if i != 5]  # the SLAM lost frame 5
    jitter = np.where(np.arange(len(keep)) % 2, 0.004, -0.003)  # stamps of its own, a few ms off
    traj = tmp_path / "CameraTrajectory.txt"
    write_tum(traj, times[keep] / 1e9 + jitter, poses[keep])
    proc = run_cli("import-trajectory", str(session.root), "orb", str(traj), "--format", "tum", check=True)
    assert f"{N_TUM - 1} poses" in proc.stdout and "1 session frames without a pose" in proc.stdout
    sidecar = session.run_dir("orb") / "trajectory.mcap"
    log_times, stamps, got, frame_ids = _poses_of(sidecar)
    assert log_times == list(times[keep]) and np.allclose(stamps, times[keep] / 1e9)  # on the frames' timeline
    assert np.allclose(got, poses[keep], atol=1e-6) and set(frame_ids) == {"map"}
    prov = read_provenance(sidecar)
    assert prov["stage"] == "import-trajectory" and prov["external"] is True
    assert prov["inputs"]["file"] == file_digest(traj) and prov["key"].startswith("external:")
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    assert subprocess.run([rerun, "mcap", "check", str(sidecar)], capture_output=True).returncode == 0


@needs_tum
def test_runner_reads_the_external_sidecar_and_keys_stages_by_it(session, tmp_path):
    from matlens.flows.errors import FlowError
    from matlens.flows.pipeline.flowdef import load_flow
    from tests.trajfiles import write_kitti

    flow_file = tmp_path / "relay.toml"
    flow_file.write_text(RELAY_POSES)
    flow = load_flow(str(flow_file))
    with pytest.raises(FlowError, match="import-trajectory"):
        run_flow(session, flow, "no-trajectory", quiet=True)
    times, poses = _external_world_poses(session)
    traj = tmp_path / "poses.kitti"
    write_kitti(traj, poses)
    run_cli("import-trajectory", str(session.root), "kitti", str(traj), "--format", "kitti", check=True)
    first = run_flow(session, flow, "kitti", quiet=True)
    assert first["stages"]["poses"]["status"] == "run" and first["stages"]["poses"]["frames"] == N_TUM
    log_times, _, got, _ = _poses_of(session.run_dir("kitti") / "poses.mcap", "/matlens/relay/pose")
    assert log_times == list(times) and np.allclose(got, poses, atol=1e-6)
    assert run_flow(session, flow, "kitti", quiet=True)["stages"]["poses"]["status"] == "reused"
    moved = poses.copy()
    moved[:, 0, 3] += 0.5
    traj2 = tmp_path / "other.kitti"
    write_kitti(traj2, moved)
    run_cli("import-trajectory", str(session.root), "kitti", str(traj2), "--format", "kitti", check=True)
    again = run_flow(session, flow, "kitti", quiet=True)
    assert again["stages"]["poses"]["status"] == "run" and again["stages"]["poses"]["key"] != first["stages"]["poses"]["key"]
    assert again["external"]["trajectory"]["topics"] == ["/external/trajectory"]
    _, _, got, _ = _poses_of(session.run_dir("kitti") / "poses.mcap", "/matlens/relay/pose")
    assert np.allclose(got, moved, atol=1e-6)


@needs_tum
def test_slam_passthrough_takes_poses_from_the_external_trajectory(session, tmp_path):
    pytest.importorskip("open3d")
    from matlens.flows.pipeline.flowdef import load_flow
    from tests.trajfiles import write_tum

    times, poses = _external_world_poses(session)
    traj = tmp_path / "t.txt"
    write_tum(traj, times / 1e9, poses)
    run_cli("import-trajectory", str(session.root), "ext-slam", str(traj), "--format", "tum", check=True)
    flow_file = tmp_path / "slam.toml"
    flow_file.write_text('[stages.slam]\nmode = "passthrough"\npose_topic = "/external/trajectory"\n')
    report = run_flow(session, load_flow(str(flow_file)), "ext-slam", quiet=True)
    assert report["stages"]["slam"]["frames"] == N_TUM
    _, _, got, _ = _poses_of(session.run_dir("ext-slam") / "slam.mcap", "/matlens/slam/pose")
    assert np.allclose(got, poses, atol=1e-6)


@needs_tum
def test_bad_trajectories_are_one_sentence(session, tmp_path):
    from tests.trajfiles import write_kitti

    _, poses = _external_world_poses(session)
    short = tmp_path / "short.kitti"
    write_kitti(short, poses[:-1])
    proc = run_cli("import-trajectory", str(session.root), "bad", str(short), "--format", "kitti")
    assert proc.returncode == 2 and f"{N_TUM - 1} poses" in proc.stderr and f"{N_TUM} frames" in proc.stderr
    garbage = tmp_path / "garbage.txt"
    garbage.write_text("1.0 2.0 3.0\n")
    proc = run_cli("import-trajectory", str(session.root), "bad", str(garbage), "--format", "tum")
    assert proc.returncode == 2 and "not a TUM trajectory" in proc.stderr
    far = tmp_path / "far.txt"
    far.write_text("5.0 0 0 0 0 0 0 1\n")
    proc = run_cli("import-trajectory", str(session.root), "bad", str(far), "--format", "tum")
    assert proc.returncode == 2 and "within 20 ms" in proc.stderr
    assert not (session.run_dir("bad") / "trajectory.mcap").exists()


# ---- every channel of the source is kept --------------------------------------------------

def _write_ros2_mcap(folder):
    """A ROS 2 MCAP of a rover (rosbags' rosbag2 writer, MCAP storage): the realsense-ros camera
    topics plus IMU, JointState, /rosout, and a /tf_static mount split over two publishers."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    Time, Vec, Quat = T["builtin_interfaces/msg/Time"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    hdr = lambda t, f="camera_color_optical_frame": T["std_msgs/msg/Header"](stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=f)
    frames = _bag_frames()
    t0 = frames[0][0]

    def tf(parent, child, xyz, q):
        return T["geometry_msgs/msg/TransformStamped"](header=hdr(t0, parent), child_frame_id=child, transform=T[
            "geometry_msgs/msg/Transform"](translation=Vec(x=xyz[0], y=xyz[1], z=xyz[2]), rotation=Quat(x=q[0], y=q[1], z=q[2], w=q[3])))

    half = np.sqrt(0.5)
    statics = [T["tf2_msgs/msg/TFMessage"](transforms=[tf("base_link", "camera_link", (0.1, 0.0, 0.4), (0, 0, 0, 1))]),
               T["tf2_msgs/msg/TFMessage"](transforms=[tf("camera_link", "camera_color_optical_frame", (0, 0, 0),
                                                          (-0.5, 0.5, -0.5, 0.5))])]
    written = {"/imu": [], "/joint_states": [], "/rosout": []}
    with Writer(folder, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c = {name: w.add_connection(name, typ, typestore=store) for name, typ in [
            ("/camera/camera/color/image_raw", "sensor_msgs/msg/Image"),
            ("/camera/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image"),
            ("/camera/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("/imu", "sensor_msgs/msg/Imu"), ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/rosout", "rcl_interfaces/msg/Log"), ("/tf_static", "tf2_msgs/msg/TFMessage")]}
        for k, msg in enumerate(statics):
            w.write(c["/tf_static"], t0 + k, store.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        for i, (t, rgb, depth) in enumerate(frames):
            h, wd = depth.shape
            colour = T["sensor_msgs/msg/Image"](header=hdr(t), height=h, width=wd, encoding="rgb8", is_bigendian=0,
                                                step=wd * 3, data=rgb.reshape(-1))
            dep = T["sensor_msgs/msg/Image"](header=hdr(t), height=h, width=wd, encoding="16UC1", is_bigendian=0,
                                             step=wd * 2, data=depth.view(np.uint8).reshape(-1))
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            info = T["sensor_msgs/msg/CameraInfo"](header=hdr(t), height=h, width=wd, distortion_model="plumb_bob",
                                                   d=np.zeros(5), k=np.array([30.0, 0, 16, 0, 30, 12, 0, 0, 1]),
                                                   r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0, roi=roi)
            for topic, msg, typ in (("/camera/camera/color/image_raw", colour, "sensor_msgs/msg/Image"),
                                    ("/camera/camera/aligned_depth_to_color/image_raw", dep, "sensor_msgs/msg/Image"),
                                    ("/camera/camera/color/camera_info", info, "sensor_msgs/msg/CameraInfo")):
                w.write(c[topic], t, store.serialize_cdr(msg, typ))
            for j in range(3):  # IMU at three times the frame rate, between frames
                ti = t + j * 11_000_000 + 1
                imu = T["sensor_msgs/msg/Imu"](header=hdr(ti, "imu_link"), orientation=Quat(x=0, y=0, z=0, w=1),
                                               orientation_covariance=np.zeros(9), angular_velocity=Vec(x=0.01 * i, y=j, z=0),
                                               angular_velocity_covariance=np.zeros(9),
                                               linear_acceleration=Vec(x=0, y=0, z=9.81), linear_acceleration_covariance=np.zeros(9))
                w.write(c["/imu"], ti, store.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
                written["/imu"].append((ti, 0.01 * i, j))
            js = T["sensor_msgs/msg/JointState"](header=hdr(t, ""), name=["left_wheel", "right_wheel"],
                                                 position=np.array([0.1 * i, -0.1 * i]), velocity=np.zeros(2), effort=np.zeros(0))
            w.write(c["/joint_states"], t + 5, store.serialize_cdr(js, "sensor_msgs/msg/JointState"))
            written["/joint_states"].append((t + 5, 0.1 * i))
            log = T["rcl_interfaces/msg/Log"](stamp=Time(sec=t // 10**9, nanosec=t % 10**9), level=20, name="rover",
                                              msg=f"frame {i}", file="rover.py", function="spin", line=i)
            w.write(c["/rosout"], t + 7, store.serialize_cdr(log, "rcl_interfaces/msg/Log"))
            written["/rosout"].append((t + 7, f"frame {i}"))
    return frames, written


def test_ros2_mcap_imports_with_every_channel(tmp_path):
    from matlens.stages.slam.camera import mount_from_tf

    frames, written = _write_ros2_mcap(tmp_path / "rover")
    (src,) = (tmp_path / "rover").glob("*.mcap")
    out = tmp_path / "s"
    proc = run_cli("import", str(src), str(out), check=True)
    for topic in ("/imu", "/joint_states", "/rosout", "/tf_static"):
        assert f"copied {topic} " in proc.stdout, proc.stdout
    got = {}
    for m, obj in LogReader([out / "session.mcap"]).decoded():
        got.setdefault(m.topic, []).append((m.log_time, m.type, obj))
    assert set(got) == {"/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                        "/camera/camera/color/camera_info", "/camera/camera/aligned_depth_to_color/camera_info",
                        "/imu", "/joint_states", "/rosout", "/tf_static"}
    assert [(t, o.angular_velocity.x, o.angular_velocity.y) for t, _, o in got["/imu"]] == written["/imu"]
    assert [(t, o.position[0]) for t, _, o in got["/joint_states"]] == written["/joint_states"]
    assert list(got["/joint_states"][0][2].name) == ["left_wheel", "right_wheel"]
    assert [(t, o.msg) for t, _, o in got["/rosout"]] == written["/rosout"]
    assert got["/rosout"][0][1] == "rcl_interfaces/msg/Log"
    # the two static publishers merged, at the first frame, so slam finds base_link -> optical
    (tf_t, _, tf), = got["/tf_static"]
    assert tf_t == frames[0][0]
    M = mount_from_tf(tf)
    R_link_optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical z forward = camera_link x
    assert M is not None and np.allclose(M[:3, 3], [0.1, 0, 0.4]) and np.allclose(M[:3, :3], R_link_optical, atol=1e-9)
    with open(out / "session.mcap", "rb") as f:  # other tools decode the copied channels too
        factory = DecoderFactory()
        for schema, channel, message in make_reader(f).iter_messages(topics=["/rosout"]):
            assert factory.decoder_for(channel.message_encoding, schema)(message.data).name == "rover"


@needs_bag
def test_report_on_the_real_bag_lists_what_the_map_found(sdk_session, tmp_path):
    """`matlens report` after the default flow on the real one-frame D435 session (a thin map:
    one observation per object, seen at 0 s); the map's objectness check changes nothing but
    classes, and only to `unknown` (the head gives this frame's wall patches to background), and
    the size check already names no class that the object's size rules out."""
    import json

    root = tmp_path / "d435"
    root.mkdir()
    shutil.copy(sdk_session, root / "session.mcap")
    run_cli("run", str(root), check=True)
    run_cli("run", str(root), "--run", "real", "--set", "map.class_min_objectness=0.3", check=True)
    inv, strict = (json.loads(run_cli("report", str(root), r, "--json", "-", check=True).stdout) for r in ("default", "real"))
    assert inv["objects"] and all(o["observations"] == 1 and o["first_seen_s"] == o["last_seen_s"] == 0
                                  for o in inv["objects"])
    assert sum(sum(row.values()) for row in inv["counts"].values()) == len(inv["objects"]) == sum(inv["materials"].values())
    assert inv["unknown_class"] == sum(o["class"] == "unknown" for o in inv["objects"])
    assert [{k: v for k, v in o.items() if k != "class"} for o in strict["objects"]] == \
        [{k: v for k, v in o.items() if k != "class"} for o in inv["objects"]]
    assert all(b["class"] in (a["class"], "unknown") for a, b in zip(inv["objects"], strict["objects"]))
    assert strict["unknown_class"] >= inv["unknown_class"]
    # the map's size check: the 0.24 m object the class head calls a refrigerator is `unknown`
    assert not any(o["class"] == "refrigerator" for o in inv["objects"]), inv["objects"]
