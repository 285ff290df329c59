"""`matlens import SRC OUT`: recordings made elsewhere become sessions in matlens' layout.

TUM RGB-D folders (rgb.txt, depth.txt, optional groundtruth.txt): colour and depth are paired
by nearest timestamp (at most 20 ms apart, each depth used once, as the TUM tools do), depth
at scale 5000 becomes millimetres, the Kinect intrinsics of freiburg 1/2/3 come from the
folder name (or `--intrinsics`), and the ground truth becomes /groundtruth/pose, interpolated
at each colour frame (linear in position, slerp in rotation). The log time of a frame is its
colour timestamp. Topics and frame ids are those of a realsense-ros 4.x session, so flows run
on an imported session unchanged.

Bags (ROS 1, ROS 2 folders, .db3, .mcap) are read twice: once for the header stamps alone
(read from the message bytes, so a bag larger than memory imports), once to write each pair
as soon as both halves are read. realsense-ros layouts carry depth already aligned to colour;
the RealSense SDK's own layout (`/device_0/...`, see flows/realsense.py) carries raw depth,
which is registered to the colour camera with both intrinsics and the recorded extrinsics,
converted from its "Depth Units" to millimetres, paired by nearest stamp within one frame
period, and put on host time by the first colour frame's "Time Of Arrival".

`matlens import-trajectory` turns an external SLAM's TUM or KITTI file into a pose sidecar
of a run (`runs/<run>/trajectory.mcap`, topic /external/trajectory, frame_id "map": the
external system's world), which the runner then reads as part of that run's log.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
import time
from datetime import datetime, timezone
from decimal import Decimal
from pathlib import Path

import cv2
import numpy as np

from matlens.schemas import REGISTRY, messages
from matlens.stages.base import StageError
from matlens.stages.geometry import transform
from matlens.flows.sources import check_transport
from matlens.stages.images import JPEG_QUALITY, camera_images, image_array

from matlens.flows.analysis import trajectory
from matlens.flows.errors import SourceError
from matlens.flows.log.reader import LogReader
from matlens.flows.log.rosbag import Converter
from matlens.flows.log.writer import LogWriter
from matlens.flows.progress import Progress
from matlens.flows.sources.realsense import (depth_to_colour, register_depth, sdk_option, sdk_streams,
                                             transform_matrix)
from matlens.flows.log.session import SESSION_FILE, writes_session
from matlens.schemas import rosviz
from matlens.schemas.topics import (COLOR, COLOR_INFO, DEPTH, DEPTH_INFO, EXTERNAL_TRAJECTORY, GT_POSE, OPTICAL,
                                    QOS_LATCHED, TF_STATIC, camera_topics, image_topic)

MAX_PAIR_GAP = 0.02  # seconds
# Kinect intrinsics (fx, fy, cx, cy) and RGB distortion (k1, k2, p1, p2, k3) of the TUM sequences.
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def is_tum_folder(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def read_list(path: Path) -> list[tuple[float, list[str]]]:
    """`timestamp value...` lines of a TUM text file, comments skipped."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            rows.append((float(parts[0]), parts[1:]))
        except (ValueError, IndexError):
            raise SourceError(f"{path} line {n} is not `timestamp value...`: {line[:60]!r}.") from None
    return rows


def associate(first: list[float], second: list[float], max_gap: float = MAX_PAIR_GAP) -> list[tuple[int, int]]:
    """Index pairs of nearest timestamps, closest pairs first, each index used once."""
    ia, ib = trajectory.associate(np.asarray(first, np.float64), np.asarray(second, np.float64), max_gap)
    return [(int(i), int(j)) for i, j in zip(ia, ib)]


def interpolate_poses(times: np.ndarray, gt: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and unit quaternions (x, y, z, w) at `query` times; NaN outside the ground truth."""
    pos = np.full((len(query), 3), np.nan)
    quat = np.full((len(query), 4), np.nan)
    for k, t in enumerate(query):
        i = int(np.searchsorted(times, t))
        if i == 0 or i >= len(times):
            if i < len(times) and times[i] == t:
                pos[k], quat[k] = gt[i, :3], gt[i, 3:] / np.linalg.norm(gt[i, 3:])
            continue
        a = (t - times[i - 1]) / (times[i] - times[i - 1])
        pos[k] = (1 - a) * gt[i - 1, :3] + a * gt[i, :3]
        quat[k] = slerp(gt[i - 1, 3:], gt[i, 3:], a)
    return pos, quat


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)


def tum_camera(folder: Path, intrinsics: str | None):
    if intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics.split(","))
        except ValueError:
            raise SourceError(f"--intrinsics {intrinsics!r} must be fx,fy,cx,cy.") from None
        if not all(math.isfinite(v) and 0 <= v <= 1e5 for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
            raise SourceError(f"--intrinsics {intrinsics!r}: every value must be finite and within [0, 100000] "
                              "pixels (fx and fy above 0).")
        return (fx, fy, cx, cy), (0.0,) * 5
    name = folder.resolve().name.lower()
    m = re.search(r"(?:freiburg|fr)([123])", name)
    if not m:
        raise SourceError(f"cannot tell the TUM camera from the folder name {folder.name!r}; "
                        "give --intrinsics fx,fy,cx,cy.")
    return TUM_CAMERAS[f"freiburg{m.group(1)}"]


@writes_session
def import_tum(src: Path, out: Path, intrinsics: str | None = None, quiet: bool = False,
               transport: tuple = ("raw", JPEG_QUALITY)) -> dict:
    path = out / SESSION_FILE
    (fx, fy, cx, cy), dist = tum_camera(src, intrinsics)
    rgb, depth = read_list(src / "rgb.txt"), read_list(src / "depth.txt")
    pairs = associate([t for t, _ in rgb], [t for t, _ in depth])
    if not pairs:
        raise SourceError(f"{src}: no colour and depth images lie within {MAX_PAIR_GAP * 1000:.0f} ms of each other.")
    gt_file = src / "groundtruth.txt"
    poses = None
    if gt_file.is_file():
        rows = read_list(gt_file)
        gt = np.array([[float(v) for v in vals[:7]] for _, vals in rows])
        poses = interpolate_poses(np.array([t for t, _ in rows]), gt, np.array([rgb[i][0] for i, _ in pairs]))
    progress = None if quiet else Progress("import TUM", len(pairs))
    missing_pose = 0
    with LogWriter(path) as w:
        for k, (i, j) in enumerate(pairs):
            t_rgb = rgb[i][0]
            t = int(round(t_rgb * 1e9))
            colour = cv2.imread(str(src / rgb[i][1][0]), cv2.IMREAD_COLOR)
            raw = cv2.imread(str(src / depth[j][1][0]), cv2.IMREAD_UNCHANGED)
            if colour is None or raw is None or raw.dtype != np.uint16:
                raise SourceError(f"{src}: cannot read {rgb[i][1][0]} as colour and {depth[j][1][0]} as 16-bit depth.")
            hdr = messages.header(t, OPTICAL)
            mm = np.round(raw.astype(np.float32) / 5.0).astype(np.uint16)  # depth scale 5000 -> 1 mm
            for topic, typ, msg in camera_images(hdr, cv2.cvtColor(colour, cv2.COLOR_BGR2RGB), mm, *transport):
                w.write(topic, typ, msg, t, t)
            h_img, w_img = colour.shape[:2]
            info = REGISTRY.new("sensor_msgs/msg/CameraInfo", header=hdr, height=h_img, width=w_img,
                                distortion_model="plumb_bob", d=np.array(dist), k=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
                                r=[1, 0, 0, 0, 1, 0, 0, 0, 1], p=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])
            w.write(COLOR_INFO, "sensor_msgs/msg/CameraInfo", info, t, t)
            w.write(DEPTH_INFO, "sensor_msgs/msg/CameraInfo", info, t, t)
            if poses is not None:
                p, q = poses[0][k], poses[1][k]
                if np.isnan(p).any():
                    missing_pose += 1
                else:
                    T = transform(p, q)
                    w.write(GT_POSE, "geometry_msgs/msg/PoseStamped",
                            messages.pose_stamped(messages.header(t, "world"), T), t, t)
            if progress:
                progress.update()
        w.add_metadata("matlens.import", {"source": str(src.resolve()), "kind": "tum", "frames": str(len(pairs)),
                                          "intrinsics": f"{fx},{fy},{cx},{cy}", "frames_without_pose": str(missing_pose)})
    if progress:
        progress.close()
    return {"frames": len(pairs), "unpaired_rgb": len(rgb) - len(pairs), "frames_without_pose": missing_pose,
            "path": path}


# realsense-ros 4.x, then older realsense-ros: (colour, aligned depth, colour camera info)
BAG_LAYOUTS = [
    (COLOR, DEPTH, COLOR_INFO),
    ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info"),
]
BAG_PAIR_GAP = 0.06  # seconds: two frames at 30 fps, so a dropped frame does not lose its partner


def is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in (".bag", ".mcap", ".db3")) or (path / "metadata.yaml").is_file()


def _pick(topics: dict[str, str], wanted: str | None, defaults: list[str], what: str) -> str:
    if wanted:
        if wanted not in topics:
            raise SourceError(f"the source has no topic {wanted}; its image topics: {_image_topics(topics)}.")
        return wanted
    for t in defaults:
        if image_topic(t, topics) in topics:  # raw, else an image_transport subtopic
            return image_topic(t, topics)
    raise SourceError(f"no {what} topic found among the source's image topics ({_image_topics(topics)}); "
                    f"name one with --{what}-topic.")


def _image_topics(topics: dict[str, str]) -> str:
    found = [t for t, ty in topics.items() if ty.endswith(("/Image", "/CompressedImage"))]
    return ", ".join(sorted(found)) or "none"


def _image_array(msg, kind: str) -> np.ndarray:
    """Pixels of a rosbags-deserialised Image or CompressedImage: colour as RGB, depth as uint16 mm."""
    encoding = msg.format.split(";")[0].strip() if hasattr(msg, "format") else msg.encoding
    try:
        arr = image_array(msg)
    except StageError as exc:
        raise SourceError(f"{exc}.") from None
    if kind == "colour":
        if arr.ndim != 3:
            raise SourceError(f"{encoding!r} is a depth encoding, not colour; name the colour topic with --color-topic.")
        return arr
    if arr.ndim != 2:
        raise SourceError(f"{encoding!r} is a colour encoding, not depth; name the depth topic with --depth-topic.")
    if arr.dtype == np.float32:  # metres
        return np.where(np.isfinite(arr), np.round(arr * 1000), 0).clip(0, 65535).astype(np.uint16)
    return arr


def _camera_info(msg, header):
    """A CameraInfo in ROS 2 form; the SDK's zero R and P become identity and K, "Brown Conrady" plumb_bob."""
    k = _k(msg)
    d = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), dtype=np.float64)
    r = np.asarray(getattr(msg, "r", getattr(msg, "R", np.eye(3).reshape(-1))), dtype=np.float64)
    p = np.asarray(getattr(msg, "p", getattr(msg, "P", np.zeros(12))), dtype=np.float64)
    if not r.any():
        r = np.eye(3).reshape(-1)
    if not p.any():
        p = np.concatenate([k.reshape(3, 3), np.zeros((3, 1))], axis=1).reshape(-1)
    model = msg.distortion_model or "plumb_bob"
    return REGISTRY.new("sensor_msgs/msg/CameraInfo", header=header, height=msg.height, width=msg.width,
                        distortion_model="plumb_bob" if model.lower() == "brown conrady" else model, d=d, k=k, r=r, p=p)


def _k(msg) -> np.ndarray:
    return np.asarray(getattr(msg, "k", getattr(msg, "K", None)), dtype=np.float64)


def _messages(reader, src: Path, connections):
    """reader.messages over `connections`, where what the reader raises (a chunk that does not
    decompress, a checksum mismatch: a damaged file) becomes one sentence; errors of the loop
    that reads them are not caught here."""
    it = reader.messages(connections=connections)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as exc:
            hint = f"; `matlens repair {src} -o FIXED.mcap` keeps every intact chunk" if src.suffix == ".mcap" else ""
            raise SourceError(f"{src} is damaged and cannot be read to its end ({type(exc).__name__}: {exc}){hint}.") from None
        yield item


@writes_session
def import_bag(src: Path, out: Path, colour_topic: str | None = None, depth_topic: str | None = None,
               info_topic: str | None = None, quiet: bool = False, transport: tuple = ("raw", JPEG_QUALITY)) -> dict:
    """A ROS 1 bag, a ROS 2 bag (folder, .db3 or .mcap) from a realsense-ros camera or the
    RealSense SDK's recorder, as a session.

    Frames are colour images paired with the nearest depth (header stamps, at most 60 ms or one
    frame period apart); the log time of a frame is its colour header stamp, for SDK bags mapped
    to host time (see `_sdk_clock`). Depth of an SDK bag is registered to the colour camera."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = out / SESSION_FILE
    try:
        reader = AnyReader([src], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:
        raise SourceError(f"{src} cannot be read as a ROS bag or MCAP recording ({type(exc).__name__}: {exc}).") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        sdk = sdk_streams(topics) if not (colour_topic or depth_topic) else {}
        sdk_extra: dict[str, str] = {}
        if {"color", "depth"} <= set(sdk):
            colour_t, depth_t = sdk["color"] + "/image/data", sdk["depth"] + "/image/data"
            info_t = info_topic or sdk["color"] + "/info/camera_info"
            sdk_extra = {"depth_info": sdk["depth"] + "/info/camera_info", "depth_tf": sdk["depth"] + "/tf/0",
                         "colour_tf": sdk["color"] + "/tf/0", "colour_stream": sdk["color"] + "/info",
                         "units": sdk_option(topics, sdk["depth"], "Depth Units") or "",
                         "colour_meta": sdk["color"] + "/image/metadata"}
        else:
            colour_t = _pick(topics, colour_topic, [c for c, _, _ in BAG_LAYOUTS], "color")
            depth_t = _pick(topics, depth_topic, [d for _, d, _ in BAG_LAYOUTS], "depth")
            info_t = info_topic or next((i for _, _, i in BAG_LAYOUTS if i in topics), None)
        if info_t is None or info_t not in topics:
            raise SourceError(f"no colour camera info topic found; name one with --info-topic (topics: {', '.join(sorted(topics))}).")
        colours, depths, info, first = [], [], None, {}
        by_topic = {v: k for k, v in sdk_extra.items() if v}
        wanted = [c for c in reader.connections if c.topic in (colour_t, depth_t, info_t) or c.topic in by_topic]
        kept = Kept(reader, {colour_t, depth_t, info_t}, transport[0])
        colour_bag_t0 = None
        for conn, t, raw in _messages(reader, src, wanted + kept.static_connections):
            if conn.topic in (colour_t, depth_t):  # pass 1 keeps stamps only: a bag may not fit in memory
                (colours if conn.topic == colour_t else depths).append(_raw_stamp(raw, reader.is2) or t)
                colour_bag_t0 = t if colour_bag_t0 is None and conn.topic == colour_t else colour_bag_t0
                continue
            if conn.topic == TF_STATIC:
                kept.note_static(conn, raw)
                continue
            kind = by_topic.get(conn.topic)
            if (conn.topic == info_t and info is not None) or (kind != "colour_meta" and kind in first):
                continue  # only the first of these is kept: do not decode the rest
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == info_t:
                info = msg
            elif by_topic[conn.topic] == "colour_meta":
                first.setdefault(f"meta:{msg.key}", msg.value)
            else:
                first.setdefault(by_topic[conn.topic], msg)
        if info is None or not colours or not depths:
            raise SourceError(f"{src} lacks colour ({len(colours)}), depth ({len(depths)}) or camera info messages on "
                            f"{colour_t}, {depth_t}, {info_t}.")
        register = _sdk_registration(src, first) if sdk_extra else None
        offset = _sdk_clock(first, colours[0]) if sdk_extra else 0
        gap = BAG_PAIR_GAP
        if sdk_extra and getattr(first.get("colour_stream"), "fps", 0):
            gap = max(gap, 1.0 / first["colour_stream"].fps)
        pairs = associate([t / 1e9 for t in colours], [t / 1e9 for t in depths], gap)
        progress = None if quiet else Progress("import bag", len(pairs))
        partner_c, partner_d = dict(pairs), {j: i for i, j in pairs}
        held_c, held_d, seen = {}, {}, {colour_t: 0, depth_t: 0}
        images = [c for c in wanted if c.topic in (colour_t, depth_t)]
        kept.shift = colours[0] + offset - colour_bag_t0 if offset else 0
        with LogWriter(path) as w:
            for conn, t, raw in _messages(reader, src, images + kept.connections):  # pass 2: each pair written
                if conn.topic not in seen:                                               # once both are read
                    kept.copy(w, conn, t, raw)
                    continue
                k = seen[conn.topic]
                seen[conn.topic] += 1
                if conn.topic == colour_t and k in partner_c:
                    held_c[k] = reader.deserialize(raw, conn.msgtype)
                    i, j = k, partner_c[k]
                elif conn.topic == depth_t and k in partner_d:
                    held_d[k] = reader.deserialize(raw, conn.msgtype)
                    i, j = partner_d[k], k
                else:
                    continue
                if i in held_c and j in held_d:
                    kept.frame(w, colours[i] + offset)
                    _write_frame(w, colours[i] + offset, held_c.pop(i), held_d.pop(j), info, register, depth_t, transport)
                    if progress:
                        progress.update()
            kept.frame(w, colours[0] + offset)  # no pair at all: what was kept still gets written
            w.add_metadata("matlens.import", {"source": str(src.resolve()), "kind": "realsense-sdk" if sdk_extra else "bag",
                                              "frames": str(len(pairs)), "colour_topic": colour_t, "depth_topic": depth_t,
                                              "info_topic": info_t, "clock_offset_ns": str(offset),
                                              "transport": transport[0], "jpeg_quality": str(transport[1])})
    finally:
        reader.close()
    if progress:
        progress.close()
    return {"frames": len(pairs), "frames_without_pose": 0, "path": path, "camera": [colour_t, depth_t, info_t],
            "copied": kept.counts, "replaced": sorted(kept.replaced)}


class Kept:
    """Every channel of a bag besides the camera topics the frames are made of, copied into the
    session as it is: CDR bytes (ROS 1 messages converted by rosbags), the ROS 2 schema text of
    its type, latched QoS for /tf_static and latched ROS 1 topics. The source's /tf_static
    messages are merged, as a tf2 listener would (the latest transform per child frame), into one
    latched message at the first frame, so that slam finds a mount split over several
    publishers. A source topic of the name of a camera topic matlens writes is replaced by it.
    `shift` moves the bag's receive times onto the session's clock (the SDK's host time)."""

    def __init__(self, reader, camera: set[str], transport: str = "raw"):
        self.reader = reader
        written = {*camera_topics(transport), COLOR_INFO, DEPTH_INFO}
        others = [c for c in reader.connections if c.topic not in camera]
        self.replaced = {c.topic for c in others if c.topic in written}
        self.static_connections = [c for c in others if c.topic == TF_STATIC]
        self.connections = [c for c in others if c.topic not in written and c.topic != TF_STATIC]
        self.counts: dict[str, dict] = {}
        self.static: dict[str, object] = {}  # child frame -> rosbags TransformStamped
        self.pending: list[tuple] = []  # messages before the first frame: written once its time is known
        self.first: int | None = None
        self.shift = 0
        self.convert = Converter(reader)

    def note_static(self, conn, raw: bytes) -> None:
        for tr in self.reader.deserialize(raw, conn.msgtype).transforms:
            self.static[tr.child_frame_id] = tr
        self._count(conn)

    def _count(self, conn) -> dict:
        return self.counts.setdefault(conn.topic, {"type": conn.msgtype, "messages": 0})

    def copy(self, w: LogWriter, conn, t: int, raw: bytes) -> None:
        if self.first is None:
            self.pending.append((conn, t, raw))
        else:
            self._write(w, conn, t, raw)

    def frame(self, w: LogWriter, log_time: int) -> None:
        """Before the first frame: the merged /tf_static at its log time, then what came before it."""
        if self.first is not None:
            return
        self.first = log_time
        if self.static:
            tf = REGISTRY.new("tf2_msgs/msg/TFMessage", transforms=[
                rosviz.transform(messages.header(log_time, tr.header.frame_id), tr.child_frame_id,
                                 transform_matrix(tr.transform)) for tr in self.static.values()])
            w.channel(TF_STATIC, "tf2_msgs/msg/TFMessage", metadata={"offered_qos_profiles": QOS_LATCHED})
            w.write(TF_STATIC, "tf2_msgs/msg/TFMessage", tf, log_time, log_time)
        for conn, t, raw in self.pending:
            self._write(w, conn, t, raw)
        self.pending = []

    def _write(self, w: LogWriter, conn, t: int, raw: bytes) -> None:
        count = self._count(conn)
        if not count["messages"]:
            self.convert.channel(w, conn)
        t = max(0, t + self.shift)
        w.write(conn.topic, conn.msgtype, self.convert.cdr(conn, raw), t, t)
        count["messages"] += 1


def _write_frame(w: LogWriter, t: int, cmsg, dmsg, info, register, depth_t: str, transport: tuple) -> None:
    hdr = messages.header(t, OPTICAL)
    rgb = _image_array(cmsg, "colour")
    depth = _image_array(dmsg, "depth")
    if register is not None:
        depth = register(depth, info, rgb.shape[:2])
    if depth.shape != rgb.shape[:2]:
        raise SourceError(f"depth on {depth_t} is {depth.shape[1]}x{depth.shape[0]} but colour is "
                        f"{rgb.shape[1]}x{rgb.shape[0]}: it is not aligned to colour; record the aligned "
                        "depth topic (align_depth.enable:=true) or name it with --depth-topic.")
    sources = (cmsg, dmsg if register is None else None)  # registered depth is new pixels
    for (topic, typ, msg), src in zip(camera_images(hdr, rgb, depth, *transport), sources):
        w.write(topic, typ, _kept(src, msg, hdr), t, t)
    cam = _camera_info(info, hdr)
    w.write(COLOR_INFO, "sensor_msgs/msg/CameraInfo", cam, t, t)
    w.write(DEPTH_INFO, "sensor_msgs/msg/CameraInfo", cam, t, t)


def _kept(src, encoded, hdr):
    """A source image already in the compressed form `encoded` has (JPEG colour, 16UC1
    compressedDepth PNG) is written as it came, under the session's header: no second JPEG pass."""
    if src is None or not hasattr(src, "format") or not hasattr(encoded, "format"):
        return encoded
    fmt, mine = src.format.lower(), encoded.format.lower()
    same = ("jpeg" in fmt and "compresseddepth" not in fmt) if "jpeg" in mine else \
        (fmt.startswith("16uc1") and "compresseddepth" in fmt and "rvl" not in fmt)
    if not same:
        return encoded
    return REGISTRY.new("sensor_msgs/msg/CompressedImage", header=hdr, format=src.format,
                        data=np.asarray(src.data, dtype=np.uint8).reshape(-1))


def _raw_stamp(raw: bytes, cdr: bool) -> int:
    """header.stamp (ns) read from the bytes of a message that starts with a std_msgs/Header:
    after CDR's 4-byte encapsulation, or after ROS 1's uint32 seq; both put sec, nsec next."""
    order = ">" if cdr and raw[1] == 0 else "<"
    sec, nsec = struct.unpack_from(order + ("iI" if cdr else "II"), raw, 4)
    return sec * 10**9 + nsec


def _sdk_registration(src: Path, first: dict):
    """depth (raw units) -> uint16 mm registered to colour, from an SDK bag's streams."""
    missing = [k for k in ("depth_info", "depth_tf", "colour_tf") if k not in first]
    if missing:
        raise SourceError(f"{src} has the RealSense SDK layout but lacks {', '.join(missing)} of its depth and colour "
                        "streams, so its depth cannot be registered to colour.")
    units = float(first["units"].data) if "units" in first else 0.001  # metres per depth unit; SDK default
    kd = _k(first["depth_info"])
    T = depth_to_colour(first["depth_tf"], first["colour_tf"])

    def register(depth: np.ndarray, colour_info, shape) -> np.ndarray:
        if abs(units - 0.001) > 1e-9:
            depth = np.round(depth.astype(np.float64) * (units * 1000)).clip(0, 65535).astype(np.uint16)
        return register_depth(depth, kd, _k(colour_info), T, shape)

    return register


def _sdk_clock(first: dict, first_stamp: int) -> int:
    """Nanoseconds to add to an SDK bag's stamps to get host time.

    A hardware-clock stamp counts from the camera's power-on; the frame metadata's "Time Of
    Arrival" (host ms) of the first colour frame anchors it, one offset for the whole session.
    Global- and system-time stamps are host time already."""
    domain = str(first.get("meta:timestamp_domain", "")).lower()
    arrival = first.get("meta:Time Of Arrival")
    if "hardware" not in domain or arrival is None:
        return 0
    return int(Decimal(str(arrival)) * 10**6) - first_stamp  # exact: a float has no nanoseconds left at 1e18


def import_source(src: Path, out: Path, intrinsics: str | None = None, quiet: bool = False,
                  colour_topic: str | None = None, depth_topic: str | None = None, info_topic: str | None = None,
                  transport: str = "raw", jpeg_quality: int = JPEG_QUALITY) -> dict:
    """Detect what `src` is and import it, its images in `transport` (stages/images.py)."""
    check_transport(transport, jpeg_quality)
    if not src.exists():
        raise SourceError(f"{src} does not exist.")
    if is_tum_folder(src):
        return import_tum(src, out, intrinsics, quiet, (transport, jpeg_quality))
    if is_bag(src):
        return import_bag(src, out, colour_topic, depth_topic, info_topic, quiet, (transport, jpeg_quality))
    raise SourceError(f"{src} is not a source matlens can import: give a TUM RGB-D folder (rgb.txt, depth.txt), "
                    "a ROS 1 .bag, a ROS 2 bag folder, or a .mcap/.db3 recording.")


# ---- external trajectories -------------------------------------------------------------

EXTERNAL_SIDECAR = "trajectory"


def read_trajectory(path: Path, fmt: str) -> tuple[np.ndarray | None, np.ndarray]:
    """(stamps in s, or None for KITTI, N x 4 x 4 camera poses) of a trajectory file."""
    from matlens.flows.analysis.trajectory import read_kitti, read_tum

    try:
        stamps, poses = read_tum(path) if fmt == "tum" else (None, read_kitti(path))
    except ValueError as exc:
        raise SourceError(f"{path} is not a {fmt.upper()} trajectory ({exc}).") from None
    if not len(poses):
        raise SourceError(f"{path} holds no poses.")
    return stamps, poses


def import_trajectory(session, run: str, file: Path, fmt: str, max_gap: float = MAX_PAIR_GAP) -> dict:
    """An external SLAM trajectory as `runs/<run>/trajectory.mcap`, one PoseStamped per session frame.

    TUM files are matched to the session's colour frames by nearest stamp (at most `max_gap`
    apart, each pose used once); frames without a pose get none. KITTI files have no stamps:
    line i is frame i, and the counts must agree. The sidecar's provenance says it is external
    and carries a key made of the file's digest, the session's and the parameters; the runner
    counts its topic as a source of the run and puts that key into the keys of stages that read it.
    Importing again replaces the run's trajectory (and so reruns the stages that read it)."""
    from matlens.flows.pipeline.runner import session_key
    from matlens.flows.log.session import file_digest

    if not run or "/" in run or run.startswith("."):
        raise SourceError(f"run name {run!r} must be a plain folder name.")
    if not (math.isfinite(max_gap) and 0 < max_gap <= 10):
        raise SourceError(f"--max-gap must be within (0, 10] seconds, not {max_gap!r}.")
    if file.is_dir():
        raise SourceError(f"{file} is a directory; give a trajectory file.")
    if not file.is_file():
        raise SourceError(f"{file} does not exist; give a trajectory file.")
    stamps, poses = read_trajectory(file, fmt)
    frames = [m.log_time for m in LogReader([session.mcap]).messages(topics=[COLOR_INFO])]
    if not frames:
        raise SourceError(f"session {session.name} has no {COLOR_INFO} messages, so its frames are unknown.")
    if stamps is None:
        if len(poses) != len(frames):
            raise SourceError(f"{file} has {len(poses)} poses but session {session.name} has {len(frames)} frames; "
                            "a KITTI trajectory needs one line per frame.")
        matched = list(enumerate(range(len(frames))))
    else:
        matched = associate([t / 1e9 for t in frames], list(stamps), max_gap)
        if not matched:
            raise SourceError(f"no pose of {file} lies within {max_gap * 1000:.0f} ms of a frame of session "
                            f"{session.name} (poses {stamps[0]:.3f}..{stamps[-1]:.3f} s, frames "
                            f"{frames[0] / 1e9:.3f}..{frames[-1] / 1e9:.3f} s).")
    started = time.time()
    params = {"format": fmt, "max_gap": max_gap, "file": file.name}
    inputs = {"file": file_digest(file), "session": session_key(session)}
    key = "external:" + hashlib.blake2b(json.dumps({"params": params, "inputs": inputs}, sort_keys=True).encode(),
                                        digest_size=16).hexdigest()
    path = session.run_dir(run) / f"{EXTERNAL_SIDECAR}.mcap"
    from matlens.flows.log.session import locked

    with locked(session.run_dir(run), f"run {run} of session {session.name}"), LogWriter(path) as w:
        for i, j in matched:
            t = frames[i]
            w.write(EXTERNAL_TRAJECTORY, "geometry_msgs/msg/PoseStamped",
                    REGISTRY.new("geometry_msgs/msg/PoseStamped", header=messages.header(t, "map"), pose=messages.pose(poses[j])), t, t)
        w.close(provenance={"stage": "import-trajectory", "stage_version": "1", "external": True, "key": key,
                            "params": params, "inputs": inputs, "source": str(file.resolve()),
                            "frames": len(matched), "started": datetime.fromtimestamp(started, timezone.utc).isoformat(),
                            "seconds": round(time.time() - started, 3)})
    return {"path": path, "poses": len(matched), "unmatched": len(frames) - len(matched), "topic": EXTERNAL_TRAJECTORY}
