"""matlens view: .rrd recordings of sessions, runs and foreign MCAP files, read back and checked."""

from __future__ import annotations

import collections
import os
import re
import shutil
import signal
import subprocess

import numpy as np
import pytest
import rerun.chunk as rc

from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.summary import channel_counts
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.flows.sim.simulate import simulate
from matlens.flows.report.view import view
from matlens.schemas.topics import MATERIALS
from tests.conftest import ROOT, run_cli

FRAMES = 12
DETECTED = len(range(0, FRAMES, 3))  # the shipped flows detect on every third frame


def _read_rrd(path):
    """Rows per entity on the log-time timeline, their timestamps, and the static entities."""
    rows, times, static = collections.Counter(), collections.defaultdict(set), set()
    for chunk in rc.RrdReader(path).stream():
        entity = str(chunk.entity_path)
        batch = chunk.to_record_batch()
        if "message_log_time" in batch.schema.names:
            col = batch.column("message_log_time").cast("int64").to_pylist()
            rows[entity] += len(col)
            times[entity].update(col)
        else:
            static.add(entity)
    return rows, times, static


def _verify(path):
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    proc = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("view") / "s"
    # 320 x 240: at 160 x 120 slam lost 9 of the 12 frames once the renderer drew fresh noise
    # every frame (session 20), and detect found nothing there with either noise
    simulate(root, "office", frames=FRAMES, seed=3, width=320, height=240, quiet=True)
    s = Session.open(root)
    run_flow(s, load_flow("default"), "a", quiet=True)
    run_flow(s, load_flow("default", ["detect.min_area=2000"]), "b", quiet=True)
    return s


def test_session_with_a_run(session, tmp_path):
    out = tmp_path / "a.rrd"
    proc = run_cli("view", str(session.root), "--run", "a", "-o", str(out), check=True)
    assert "rerun" in proc.stdout and out.is_file()
    _verify(out)
    rows, times, static = _read_rrd(out)
    image, depth = "/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw"
    for entity in (image, depth, "/groundtruth/boxes", "/timing/detect"):
        assert rows[entity] == FRAMES, entity
    assert rows["/matlens/detections"] == rows["/stats/detections"] == DETECTED
    # the rover follows the SLAM trajectory: one pose per tracked frame
    tracked = channel_counts(session.run_dir("a") / "slam.mcap")["/matlens/slam/trajectory"]
    assert 0 < rows["/rover"] == tracked <= FRAMES
    assert rows["/groundtruth/objects"] == 1 and rows["/groundtruth/voxels"] == 1
    assert {"/legend", "/groundtruth/pose"} <= static  # the legend and the whole trajectory
    assert times[image] == times["/groundtruth/boxes"]
    assert times["/matlens/detections"] == set(sorted(times[image])[::3])  # frames 0, 3, 6, 9


def test_two_runs_side_by_side(session, tmp_path):
    out = tmp_path / "ab.rrd"
    run_cli("view", str(session.root), "--run", "a", "--run", "b", "-o", str(out), check=True)
    _verify(out)
    rows, times, _ = _read_rrd(out)
    assert rows["/matlens/detections"] == rows["/runs/b/matlens/detections"] == DETECTED
    assert times["/runs/b/matlens/detections"] == set(sorted(times["/camera/camera/color/image_raw"])[::3])
    assert rows["/runs/b/timing/detect"] == FRAMES


def test_default_output_goes_next_to_the_run(session):
    proc = run_cli("view", str(session.root), "--run", "a", check=True)
    assert (session.run_dir("a") / "a.rrd").is_file() and "a.rrd" in proc.stdout


def test_a_foreign_ros2_mcap(tmp_path):
    """Written by mcap_ros2's own writer: an image, a JPEG, and a type matlens has no view for."""
    import cv2
    from mcap_ros2.writer import Writer

    path = tmp_path / "foreign.mcap"
    image_def = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n" \
                "================================================================================\nMSG: std_msgs/Header\n" \
                "builtin_interfaces/Time stamp\nstring frame_id\n" \
                "================================================================================\nMSG: builtin_interfaces/Time\n" \
                "int32 sec\nuint32 nanosec\n"
    with open(path, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/Image", image_def)
        str_schema = w.register_msgdef("std_msgs/msg/String", "string data\n")
        jpeg_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", "std_msgs/Header header\nstring format\n"
                                        "uint8[] data\n" + image_def.split("uint8[] data\n", 1)[1])
        jpegs = [cv2.imencode(".jpg", np.full((8, 8, 3), 40 * i, np.uint8))[1].tobytes() for i in range(5)]
        for i in range(5):
            t = 1_000_000_000 + i * 100_000_000
            w.write_message("/cam/color/image_raw/compressed", jpeg_schema, {
                "header": {"stamp": {"sec": 1, "nanosec": i * 100_000_000}, "frame_id": "cam"},
                "format": "rgb8; jpeg compressed bgr8", "data": jpegs[i]}, log_time=t, publish_time=t)
            w.write_message("/cam/color/image_raw", img_schema, {
                "header": {"stamp": {"sec": 1, "nanosec": i * 100_000_000}, "frame_id": "cam"},
                "height": 4, "width": 6, "encoding": "rgb8", "is_bigendian": 0, "step": 18,
                "data": bytes(np.arange(72, dtype=np.uint8))}, log_time=t, publish_time=t)
            w.write_message("/chatter", str_schema, {"data": f"hello {i}"}, log_time=t, publish_time=t)
        w.finish()
    out = tmp_path / "foreign.rrd"
    proc = run_cli("view", str(path), "-o", str(out), check=True)
    assert "not shown" not in proc.stdout  # std_msgs/String goes through Rerun's own importer
    _verify(out)
    rows, _, static = _read_rrd(out)
    assert rows["/cam/color/image_raw"] == 5
    assert rows["/chatter"] == 5
    # a compressed colour image's JPEG goes into the recording as it is, not decoded and encoded again
    blobs = _column(out, "/cam/color/image_raw/compressed", "EncodedImage:blob")
    assert [bytes(b[0]) for _, b in blobs] == jpegs


def test_time_range_and_topic_filter(session, tmp_path):
    out = tmp_path / "part.rrd"
    result = view(str(session.root), ["a"], out, topics="detections|color/image_raw", start=0.0, end=0.2)
    rows, _, _ = _read_rrd(out)
    assert rows["/camera/camera/color/image_raw"] == 6 and rows["/matlens/detections"] == 2  # frames 0..5 at 30 fps
    assert "/groundtruth/boxes" not in rows and result["frames"]["/matlens/detections"] == 2


def test_bad_targets_exit_2(tmp_path):
    proc = run_cli("view", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr


# Rerun's own log lines ("ERROR re_tf::...: Two entities define the same child frame"), less those
# that only say this machine renders in software or is offline
RERUN_LOG = re.compile(r"^\s*(WARN|ERROR) re_")
NOT_OURS = re.compile(r"Software rasterizer|welcome_screen|Failed to fetch")


def _serve_and_look(rrd, chromium, tmp_path, name, expect: str | None = None):
    """Rerun's web viewer serving `rrd`, opened in headless Chromium until the layout has drawn
    (and, with `expect`, until a log line holds it or the deadline passes: a loaded machine logs
    late): the viewer's own warnings and errors, the screenshot (kept in tmp_path) and its colours."""
    import socket
    import time

    import cv2

    from tests.browser import Browser

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    # its own process group: the `rerun` script starts the viewer binary as a child, and both must go
    server = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(ports[0]),
                               "--port", str(ports[1]), str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    shot, colours, logs = tmp_path / f"{name}.png", 0, []
    try:
        time.sleep(3)
        with Browser(chromium, str(tmp_path / f"profile-{name}")) as browser:
            browser.open(f"http://127.0.0.1:{ports[0]}/?url=rerun%2Bhttp://127.0.0.1:{ports[1]}/proxy")
            drawn_at = None
            deadline = time.monotonic() + 240  # software rendering of the wasm viewer is slow to start
            while time.monotonic() < deadline:
                time.sleep(3)
                browser.screenshot(shot)
                img = cv2.imread(str(shot))
                colours = len(np.unique(img.reshape(-1, 3), axis=0)) if img is not None else 0
                if colours > 500 and drawn_at is None:
                    drawn_at = time.monotonic()
                logs += browser.console()
                found = expect is None or any(expect in text for _, text in logs)
                if drawn_at is not None and time.monotonic() - drawn_at > 10 and found:  # every entity in, every view drawn
                    break
            logs += browser.console()
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    problems = [text for _, text in logs if RERUN_LOG.search(text) and not NOT_OURS.search(text)]
    img = cv2.imread(str(shot))
    if colours <= 500 and img is not None and img.mean() < 40:
        # Rerun's dark "Loading application bundle" page: the wasm did not start in four minutes
        # of software rendering on this machine; not a fault of the recording
        pytest.skip(f"the web viewer was still loading in headless chromium ({shot})")
    return problems, shot, colours


def test_web_viewer_shows_the_recording_without_errors_in_headless_chromium(session, tmp_path):
    """Served by Rerun's web viewer and opened in headless Chromium (DevTools over a pipe), the
    recording draws its layout and the viewer logs no warning or error (a view with a broken
    transform tree shows Rerun's red error mark and logs why). `rerun mcap convert` of the same
    session, whose two camera-info channels both give the colour frame a pinhole, is the control:
    the same look must find its error. Screenshots stay in tmp_path for a person to open."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        pytest.skip("chromium is not installed (`make setup` installs it with apt-get when run as root)")
    out = tmp_path / "web.rrd"
    view(str(session.root), ["a"], out)
    problems, shot, colours = _serve_and_look(out, chromium, tmp_path, "matlens")
    print(f"screenshot of the viewer: {shot}")
    assert colours > 500, f"the viewer drew only {colours} colours (still loading?); see {shot}"
    assert not problems, problems
    theirs = tmp_path / "convert.rrd"
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    subprocess.run([rerun, "mcap", "convert", str(session.mcap), "-o", str(theirs)], check=True, capture_output=True,
                   timeout=300)
    for attempt in range(2):  # a loaded machine's viewer may not have built its views by the deadline (blank viewport)
        problems, shot, _ = _serve_and_look(theirs, chromium, tmp_path, f"convert{attempt}", expect="same child frame")
        if any("same child frame" in p for p in problems):
            break
    assert any("same child frame" in p for p in problems), (problems, shot)


def _transform_tree(path):
    """From a recording: child frame -> entities that define it, child -> parent, and every frame
    that data is placed in (CoordinateFrame)."""
    defined, parent, placed = collections.defaultdict(set), {}, set()
    for chunk in rc.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entity = str(chunk.entity_path)
        for arch in ("Transform3D", "Pinhole"):
            if f"{arch}:child_frame" in batch.schema.names:
                children = batch.column(f"{arch}:child_frame").to_pylist()
                parents = batch.column(f"{arch}:parent_frame").to_pylist()
                for child, par in zip(children, parents):
                    for c, q in zip(child or [], par or []):
                        defined[c].add(entity)
                        parent[c] = q
        if "CoordinateFrame:frame" in batch.schema.names:
            placed.update(f for row in batch.column("CoordinateFrame:frame").to_pylist() for f in row or [])
    return defined, parent, placed


def _check_tree(path):
    """Each child frame defined by one entity, and every frame (data placed in it, or a transform's)
    reaching the root."""
    defined, parent, placed = _transform_tree(path)
    twice = {c: sorted(e) for c, e in defined.items() if len(e) > 1}
    assert not twice, f"two entities define the same child frame: {twice}"
    for frame in placed | set(parent):
        seen = [frame]
        while seen[-1] in parent and len(seen) < 50:
            seen.append(parent[seen[-1]])
        assert seen[-1] == "tf#/", f"frame {frame} does not reach the root: {' -> '.join(seen)}"
    return defined, parent, placed


def test_one_pinhole_per_camera_frame_and_a_connected_tree(session, tmp_path):
    """matlens' recordings pass the tree check; Rerun's own conversion of the session (both
    camera-info channels carry the colour frame) fails it, so the check can fail."""
    for runs in (["a"], ["a", "b"], []):
        out = tmp_path / f"{'-'.join(runs) or 'raw'}.rrd"
        view(str(session.root), runs, out) if runs else run_cli("view", str(session.root), "--no-runs", "-o", str(out),
                                                                check=True)
        defined, parent, placed = _check_tree(out)
        assert parent["camera_color_optical_frame_image_plane"] == "camera_color_optical_frame"
        assert {"camera_color_optical_frame_image_plane", "camera_color_optical_frame_depth_plane"} <= placed
        # with a run, ground truth is placed in its map (by the first frame both trajectories have)
        assert (parent["world"], parent["map"]) == ("map", "tf#/") if runs else parent["world"] == "tf#/"
    theirs = tmp_path / "convert.rrd"
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    subprocess.run([rerun, "mcap", "convert", str(session.mcap), "-o", str(theirs)], check=True, capture_output=True,
                   timeout=300)
    with pytest.raises(AssertionError, match="same child frame"):
        _check_tree(theirs)


def _column(path, entity, name):
    """Every row of one component of one entity, with its frame index."""
    rows = []
    for chunk in rc.RrdReader(path).stream():
        if str(chunk.entity_path) == entity:
            batch = chunk.to_record_batch()
            if name in batch.schema.names:
                frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else [None] * batch.num_rows
                rows += list(zip(frames, batch.column(name).to_pylist()))
    return sorted(rows, key=lambda r: (r[0] is None, r[0]))


def test_images_are_encoded_and_decode_to_the_session(session, tmp_path):
    """Colour is JPEG within 30 dB PSNR of the recorded pixels; depth is PNG holding exactly the
    recorded millimetres at every second pixel; the ground-truth instances are lossless PNG; each
    row lies on the frame timeline at its frame's index."""
    import cv2

    from matlens.flows.log.reader import LogReader
    from matlens.stages.images import image_array
    from matlens.schemas.topics import COLOR, DEPTH, GT_INSTANCES

    out = tmp_path / "a.rrd"
    view(str(session.root), ["a"], out)
    recorded = {t: [image_array(o) for _, o in LogReader([session.mcap]).decoded(topics=[t])]
                for t in (COLOR, DEPTH, GT_INSTANCES)}
    colour = _column(out, COLOR, "EncodedImage:blob")
    assert [f for f, _ in colour] == list(range(FRAMES))
    for (_, blob), rgb in zip(colour, recorded[COLOR]):
        back = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        rmse = np.sqrt(np.mean((back.astype(float) - rgb) ** 2))
        assert back.shape == rgb.shape and 20 * np.log10(255 / rmse) > 30  # PSNR in dB
    for topic, step in ((DEPTH, 2), (GT_INSTANCES, 1)):
        rows = _column(out, topic, "EncodedDepthImage:blob")
        assert [f for f, _ in rows] == list(range(FRAMES)), topic
        for (_, blob), pixels in zip(rows, recorded[topic]):
            back = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_UNCHANGED)
            assert back.dtype == np.uint16 and np.array_equal(back, pixels[::step, ::step]), topic
    # the depth's own plane: the colour camera's intrinsics at half the pixels
    (_, K), = _column(out, "/depth_camera", "Pinhole:image_from_camera")
    (_, Kc), = _column(out, "/camera/camera/color/camera_info", "Pinhole:image_from_camera")
    assert np.allclose(np.array(K[0]).reshape(3, 3)[:2], np.array(Kc[0]).reshape(3, 3)[:2] / 2)
    # boxes, time series and imported channels are on the frame timeline too
    assert [f for f, _ in _column(out, "/matlens/detections", "Boxes2D:half_sizes")] == list(range(0, FRAMES, 3))
    assert [f for f, _ in _column(out, "/timing/detect", "Scalars:scalars")] == list(range(FRAMES))
    assert {f for f, _ in _column(out, "/matlens/slam/map_points", "Points3D:positions")} <= set(range(FRAMES))


def test_labels_only_on_the_map_and_truth_hidden(session, tmp_path):
    """Map objects carry short "class · material" labels (a class that says nothing left out),
    the ground truth's none; the blueprint hides /groundtruth and frames the map."""
    out = tmp_path / "a.rrd"
    view(str(session.root), ["a"], out)
    (_, labels), *_ = _column(out, "/matlens/objects", "Boxes3D:labels")[::-1]
    assert labels and all(lab in MATERIALS + ("other",) or " · " in lab for lab in labels)
    assert not _column(out, "/groundtruth/objects", "Boxes3D:labels")
    detections = [lab for _, row in _column(out, "/matlens/detections", "Boxes2D:labels") for lab in row]
    assert detections and not any(lab.startswith("object") for lab in detections)
    reader = rc.RrdReader(out)
    bp = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        for name, value in chunk.to_record_batch().to_pylist()[-1].items():
            bp[f"{str(chunk.entity_path).split('/', 3)[-1]}:{name}"] = value
    hidden = [k for k, v in bp.items() if k.endswith("overrides/groundtruth/visualizers:EntityBehavior:visible")]
    assert hidden and all(bp[k] == [False] for k in hidden)  # in the colour and the 3D view
    # the eye behind and above the rover's start (the first pose of the run), looking into the map
    eye, target = (np.array(next(v for k, v in bp.items() if k.endswith(f"EyeControls3D:{n}"))[0])
                   for n in ("position", "look_target"))
    (_, start), *_ = _column(out, "/rover", "Transform3D:translation")
    (_, quat), *_ = _column(out, "/rover", "Transform3D:quaternion")
    from matlens.stages.geometry import quat_to_matrix

    heading = quat_to_matrix(*quat[0])[:, 0]
    start = np.array(start[0])
    assert np.dot(eye - start, heading) < -0.5 and eye[2] > start[2] + 1.0
    assert np.dot(target - start, heading) > 0.5


FOREIGN_TYPES = {"/imu": "sensor_msgs/msg/Imu", "/joint_states": "sensor_msgs/msg/JointState",
                 "/gps/fix": "sensor_msgs/msg/NavSatFix", "/range": "sensor_msgs/msg/Range",
                 "/battery": "sensor_msgs/msg/BatteryState", "/temperature": "sensor_msgs/msg/Temperature",
                 "/magnetic": "sensor_msgs/msg/MagneticField", "/pressure": "sensor_msgs/msg/FluidPressure",
                 "/illuminance": "sensor_msgs/msg/Illuminance", "/humidity": "sensor_msgs/msg/RelativeHumidity",
                 "/scan": "sensor_msgs/msg/LaserScan", "/rosout": "rcl_interfaces/msg/Log",
                 "/tf": "tf2_msgs/msg/TFMessage", "/odom": "nav_msgs/msg/Odometry",
                 "/cmd_vel": "geometry_msgs/msg/TwistStamped", "/status": "std_msgs/msg/String",
                 "/image": "sensor_msgs/msg/Image"}


def _default(store, name: str, rng):
    """A rosbags message of `name` with small values in every field (ROS 2 Humble's types)."""
    consts, fields = store.fielddefs[name]
    cls = store.types[name]

    def value(node):
        kind, spec = node
        if kind == 1:  # a base type
            t = spec[0]
            return "x" if t == "string" else (bool(rng.integers(2)) if t == "bool" else
                                              (float(rng.random()) if t.startswith("float") else int(rng.integers(1, 9))))
        if kind == 2:
            return _default(store, spec, rng)
        sub, n = spec
        if sub[0] == 1 and sub[1][0] != "string":
            dtype = {"float64": np.float64, "float32": np.float32, "uint8": np.uint8, "int8": np.int8}.get(sub[1][0], np.int32)
            return (rng.random(n or 3) * 5).astype(dtype)
        return [value(sub) for _ in range(n or 2)]

    return cls(**{f: value(node) for f, node in fields})


def test_view_of_a_foreign_mcap_has_every_entity_rerun_makes(tmp_path):
    """A ROS 2 MCAP of many standard types (rosbags' writer): matlens view keeps at least every
    entity `rerun mcap convert` makes of it."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(0)
    with Writer(tmp_path / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, ty, typestore=store) for t, ty in FOREIGN_TYPES.items()}
        for i in range(3):
            for topic, ty in FOREIGN_TYPES.items():
                msg = _default(store, ty, rng)
                if ty == "sensor_msgs/msg/Image":
                    msg.height, msg.width, msg.encoding, msg.step = 2, 2, "rgb8", 6
                    msg.data = rng.integers(0, 255, 12).astype(np.uint8)
                if hasattr(msg, "header"):
                    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_000 + i, 0
                w.write(conns[topic], (1_700_000_000 + i) * 10**9, store.serialize_cdr(msg, ty))
    (src,) = (tmp_path / "bag").glob("*.mcap")
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    theirs = tmp_path / "theirs.rrd"
    subprocess.run([rerun, "mcap", "convert", str(src), "-o", str(theirs)], check=True, capture_output=True, timeout=300)
    ours = tmp_path / "ours.rrd"
    proc = run_cli("view", str(src), "-o", str(ours), check=True)
    _verify(ours)

    def entities(path):
        return {str(c.entity_path) for c in rc.RrdReader(path).stream()} - {"/__properties"}

    # every channel entity (not the blueprint containers, nor the file properties matlens leaves out)
    mine, ref = entities(ours), {e for e in entities(theirs) if not e.startswith(("/container/", "/__mcap"))}
    assert ref <= mine, sorted(ref - mine)
    assert len(ref) >= len(FOREIGN_TYPES)
    for topic in ("/imu", "/rosout", "/joint_states", "/gps/fix", "/battery"):
        assert topic in mine and "not shown: " + topic not in proc.stdout
    # a ROS 1 bag and a rosbag2 folder are shown the same way, read through rosbags
    bag_view = tmp_path / "bag.rrd"
    run_cli("view", str(tmp_path / "bag"), "-o", str(bag_view), check=True)
    assert ref <= entities(bag_view)
    assert "rosbag2" in run_cli("info", str(tmp_path / "bag"), check=True).stdout


def test_view_of_a_session_shows_its_latest_run(session, tmp_path):
    import json
    import os as _os

    proc = run_cli("view", str(session.root), "-o", str(tmp_path / "latest.rrd"), check=True)
    runs = json.loads(run_cli("runs", str(session.root), "--json", "-", check=True).stdout)
    latest = max((r for r in runs if r["state"] == "complete"), key=lambda r: (r["finished"], r["run"]))["run"]  # ties: by name
    assert f"showing run {latest} " in proc.stdout
    rows, _, _ = _read_rrd(tmp_path / "latest.rrd")
    assert rows["/matlens/detections"] == DETECTED and "/rover" in rows
    # the printed command works from any folder: an absolute rerun and an absolute .rrd
    cmd = proc.stdout.strip().splitlines()[-1].split("open it with: ")[1].split()
    assert all(_os.path.isabs(p) for p in cmd) and _os.access(cmd[0], _os.X_OK)
    run_cli("view", str(session.root), "--no-runs", "-o", str(tmp_path / "raw.rrd"), check=True)
    rows, _, _ = _read_rrd(tmp_path / "raw.rrd")
    assert "/matlens/detections" not in rows and rows["/camera/camera/color/image_raw"] == FRAMES


def test_cli_conventions(session, tmp_path):
    import json

    infos = json.loads(run_cli("info", str(session.mcap), "--json", "-", check=True).stdout)
    assert infos[0]["messages"] == sum(c["count"] for c in infos[0]["channels"])
    version = run_cli("--version", check=True).stdout
    assert version.startswith("matlens 0.1.0")
    # a closed pipe: `matlens info ... | head -1` ends quietly, status 0
    head = subprocess.run(f"{os.sys.executable} -m matlens.flows.cli info {session.root} | head -1", shell=True,
                          capture_output=True, text=True, cwd=ROOT)
    assert head.returncode == 0 and head.stderr == "" and len(head.stdout.splitlines()) == 1


def test_info_and_view_of_a_ros1_bag(tmp_path):
    """The real D435 bag (ROS 1, tests/data) read through rosbags: info's table and view's entities."""
    from rosbags.highlevel import AnyReader

    from tests.conftest import REAL_BAG

    with AnyReader([REAL_BAG]) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    import json

    (info,) = json.loads(run_cli("info", str(REAL_BAG), "--json", check=True).stdout)
    assert info["profile"] == "ros1 bag" and info["path"] == str(REAL_BAG)
    assert {c["topic"]: c["count"] for c in info["channels"]} == counts
    out = tmp_path / "bag.rrd"
    run_cli("view", str(REAL_BAG), "-o", str(out), check=True)
    shown = {str(c.entity_path).replace("\\", "") for c in rc.RrdReader(out).stream()}
    assert set(counts) <= shown, sorted(set(counts) - shown)
    _check_tree(out)  # no poses: the camera's tree is placed at the root


def _markdown_rows(text: str, section: str) -> list[list[str]]:
    """The body rows of the first Markdown table after the heading `section`."""
    lines = text.split(f"## {section}", 1)[1].splitlines()
    table = [ln for ln in lines[lines.index(next(ln for ln in lines if ln.startswith("|"))):]]
    table = table[:next((i for i, ln in enumerate(table) if not ln.startswith("|")), len(table))]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in table[2:]]


def test_inventory_beside_the_3d_view_evolves_with_the_map(session, tmp_path):
    """`view` logs `report`'s inventory at each map snapshot: its last table has one row per object
    of the run's final /matlens/objects (read here from the sidecar), with their classes and
    materials, and the blueprint shows it in a text view."""
    from matlens.flows.log.reader import LogReader
    from matlens.schemas.topics import MAP_VOXELS, OBJECTS

    run_flow(session, load_flow("default", ["map.snapshot_every=3"]), "snap", quiet=True)  # only map reruns
    out = tmp_path / "snap.rrd"
    view(str(session.root), ["snap"], out)
    docs = _column(out, "/inventory", "TextDocument:text")
    maps = _column(out, "/matlens/map/voxels", "Points3D:positions")
    assert len(docs) == len(maps) >= 2  # one inventory per snapshot
    assert [f for f, _ in docs] == [f for f, _ in maps]
    reader = LogReader([session.run_dir("snap") / "map.mcap"])
    snapshots = {m.log_time for m in reader.messages(topics=[MAP_VOXELS])}
    # the last objects at each snapshot's time (the final map may share the last snapshot's frame)
    at_snapshots = list({m.log_time: o.objects for m, o in reader.decoded(topics=[OBJECTS])
                         if m.log_time in snapshots}.values())
    assert len(at_snapshots) == len(docs)
    for (_, text), objects in zip(docs, at_snapshots):
        assert len(_markdown_rows(text[0], "Objects")) == len(objects)
    final, text = at_snapshots[-1], docs[-1][1][0]
    rows = _markdown_rows(text, "Objects")
    assert len(final) > 0 and len(rows) == len(final)
    assert sorted((int(r[0]), r[1], r[2]) for r in rows) == sorted((o.id, o.class_id or "unknown", o.material)
                                                                  for o in final)
    counts = _markdown_rows(text, "Counts per class and material")
    assert counts[-1][0] == "total" and int(counts[-1][-1]) == len(final)
    reader = rc.RrdReader(out)
    names = [v for chunk in reader.stream(store=reader.blueprints()[0])
             for k, v in chunk.to_record_batch().to_pylist()[-1].items() if k.endswith("ViewBlueprint:display_name")]
    assert ["snap: inventory"] in names


def test_false_labels_under_the_ground_truth(session, tmp_path):
    """With ground truth, the final map's false labels are points under /groundtruth, one entity
    per what they landed on (hidden by the blueprint with the rest of the truth), as many as
    `eval` counts."""
    import json

    report = json.loads(run_cli("eval", str(session.root), "a", "--json", "-", check=True).stdout)
    false = report["map"]["labels"]["false"]
    out = tmp_path / "a.rrd"
    view(str(session.root), ["a"], out)
    for name, count in false.items():
        (_, points), = _column(out, f"/groundtruth/false_labels/{name}", "Points3D:positions")
        assert len(points) == count, name
    assert sum(false.values()) > 0  # the check above is not of empty entities only
    (_, frame), *_ = _column(out, "/groundtruth/false_labels/wall", "CoordinateFrame:frame")
    assert frame == ["world"]  # where the ground truth lies
    alone = tmp_path / "map.rrd"  # the run's map without the session's ground truth: none
    view(str(session.run_dir("a") / "map.mcap"), [], alone)
    assert not any(e.startswith("/groundtruth") for e in _read_rrd(alone)[0])


def test_the_live_view_and_the_recorder_stamp_camera_info_copies_of_their_own(tmp_path):
    """The recorder's writer and the live view each stamp a CameraInfo with the frame they are
    at, on threads of their own. They shared one object: a recorded camera_info could carry the
    stamp of the frame the view was showing. Now neither touches the one it is given."""
    from matlens.flows.report.live import LiveView
    from matlens.flows.sources.record import _Writer
    from matlens.schemas import REGISTRY, messages
    from matlens.schemas.topics import OPTICAL

    info = REGISTRY.new("sensor_msgs/msg/CameraInfo", header=messages.header(0, OPTICAL), width=64, height=48,
                        k=[50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0])
    flow = tmp_path / "detect.toml"
    flow.write_text('[stages.detect]\nbackend = "depth"\n')
    rgb, depth = np.full((48, 64, 3), 90, np.uint8), np.full((48, 64), 1500, np.uint16)
    live = LiveView(str(tmp_path / "live.rrd"), info, str(flow), "t")
    live.offer((7 * 10**9, rgb, depth, 0.0))
    assert live.close()["shown"] == 1 and live.info.header.stamp.sec == 7
    writer = _Writer(tmp_path / "session.mcap", info, 0.001, {})
    writer._write(9 * 10**9, rgb, depth, 0.0)
    assert writer.info.header.stamp.sec == 9
    assert info.header.stamp.sec == 0  # the caller's, untouched by either
    writer.log.abort()
