"""`matlens view`: a log as a compact Rerun recording, on a log-time and a frame timeline.

matlens draws the camera itself, compactly: colour as JPEG (`EncodedImage`; the JPEG of a
compressed topic is passed through as it is), aligned depth as 16-bit PNG (`EncodedDepthImage`)
at every second pixel on a depth image plane of its own, other single-channel images (the
ground-truth instances) as lossless PNG on the colour plane, one pinhole per camera frame (the
first camera-info channel of that frame: aligned depth's info names the colour frame and adds
none), and /tf_static as static transforms. It also draws its own channels: boxes over the
colour image ("class · material p", coloured by material), 3D objects labelled "class · material",
voxel maps as points coloured by material, trajectories, the rover and its camera placed by each
pose, and time series of stage latency, detections per frame and tracking state. Every other
channel goes through Rerun's own MCAP importer (`rerun.chunk.McapReader`), untouched by Python
(IMU, /rosout, JointState, point clouds, ...); a channel it makes nothing of is listed once as
not shown. Ground truth stays under `/groundtruth`, drawn in its own colour and hidden by the
blueprint until a user shows it; with a map and the truth's voxels it holds the map's false
labels too (eval's, by what they landed on). Beside the 3D view, `report`'s room inventory as
Markdown, at each map snapshot; both come from a RunLog fed by this pass (one read of the log).
A second run (`--run A --run B`) gets its own entity tree and its own views beside the first.

Frames (Rerun 0.41's named frames): the root is the frame the rover is placed in (slam's `map`,
or `world` for a raw session); ground truth in `world` is placed in `map` by the first frame both
poses have (slam's map is the rover at its first frame), so the two maps lie on each other.
Every child frame is defined by one entity only (`tests/test_view.py` reads that back).

Timelines: `message_log_time` (the log time of each message, as Rerun's importer names it) and
`frame`, the index of the colour frame at or before it.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from matlens.schemas.topics import (BASE_LINK, CLASSIFIED, DETECTIONS, DETECTION_ANNOTATIONS, GT_POSE, GT_VOXELS,
                                    MAP_FRAME, MAP_MARKERS, MAP_VOXELS, MATERIAL_COLORS, MATERIALS, OBJECTS, OPTICAL, OTHER,
                                    SLAM_POSE, SLAM_TRAJECTORY, TF, TF_STATIC, WORLD_FRAME)
from matlens.stages.base import StageError
from matlens.stages.geometry import box_corners, matrix_to_quat, pose_matrix
from matlens.stages.images import image_array

from matlens.flows.analysis.runlog import RunLog, wanted
from matlens.flows.errors import LogError, ReportError
from matlens.flows.log.output import atomic_path, check_output
from matlens.flows.log.reader import LogReader, chunk_problem, read_summary
from matlens.flows.log.summary import summarize
from matlens.flows.progress import Progress, note

TIMELINE = "message_log_time"
FRAME_TIMELINE = "frame"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
STANDARD = (IMAGE, COMPRESSED, CAMERA_INFO, "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage")
SEMANTIC = ("vision_msgs/msg/Detection2DArray", "matlens_msgs/msg/MaterialArray", "matlens_msgs/msg/LabeledBox2DArray",
            "matlens_msgs/msg/ObjectArray", "matlens_msgs/msg/VoxelLabels", "matlens_msgs/msg/TrackingState",
            "matlens_msgs/msg/StageTiming", "geometry_msgs/msg/PoseStamped")
DRAWN = SEMANTIC + (IMAGE, COMPRESSED, CAMERA_INFO)  # by matlens; /tf_static too
LABELS = list(MATERIALS) + [OTHER]
POSE_PREFERENCE = (SLAM_TRAJECTORY, SLAM_POSE, GT_POSE)
# matlens' drawings for other tools: view draws the same from the channels they are made of
# (and /tf of a log with poses, which view places the rover by)
DRAWN_BY_MATLENS = (MAP_MARKERS, DETECTION_ANNOTATIONS)
GT_ROOT = "/groundtruth"
INVENTORY = "/inventory"                 # the room inventory, a Markdown document beside the 3D view
FALSE_LABELS = GT_ROOT + "/false_labels"  # the map's false labels, one child per what they landed on
GT_COLOR = (255, 200, 0)     # ground truth's boxes and path: one colour of its own
RUN_COLOR = (0, 200, 255)    # the run's path
GENERIC_CLASSES = ("", "?", "object")  # a class that says nothing is left out of labels
JPEG_QUALITY = 75            # 23 kB a 640x480 demo frame (80: 29 kB, 85: 38 kB): README, the .rrd figures
DEPTH_STEP = 2               # depth drawn at every second pixel: a quarter of the PNG bytes
# depth noise leaves LZ matching nothing to find: Huffman alone is 2 % smaller and 30 % faster there;
# flat images (instance ids) need the matching (20x smaller)
DEPTH_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
FLAT_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]
PLANE_DISTANCE = 0.3         # metres from the camera to its drawn image plane (the frustum's depth)
ROVER_BODY = ((0.0, 0.0, 0.12), (0.22, 0.16, 0.1))  # centre and half size in base_link, metres


@dataclass
class Source:
    """One log to show: its files and the entity prefix its channels go under."""

    name: str
    files: list[Path]
    prefix: str = ""
    session: str = ""  # the session's name, for the inventory's title
    topics: dict[str, str] = field(default_factory=dict)  # topic -> type


@functools.lru_cache(maxsize=64)
def open_hint(rrd: Path) -> str:
    """How to open a recording, with absolute paths: the `rerun` beside this Python (the
    venv's), else the one on PATH."""
    import shutil
    import sys

    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if found:
        return f"open it with: {Path(found).absolute()} {Path(rrd).resolve()}"
    return f"open it with Rerun 0.41 (pip install rerun-sdk==0.41.*): rerun {Path(rrd).resolve()}"


def _summary(path: Path) -> dict:
    return summarize(path)


def _material_color(label: str) -> tuple[int, int, int]:
    return MATERIAL_COLORS.get(label, (230, 230, 230))


def _label(class_id: str, material: str | None = None, p: float | None = None) -> str:
    """A short box label: "chair · wood 0.93"; a class that says nothing ("object") is left out."""
    parts = [class_id] if class_id not in GENERIC_CLASSES else []
    if material:
        parts.append(material)
    text = " · ".join(parts) or class_id
    return f"{text} {p:.2f}" if p is not None else text


@dataclass
class _Pass:
    """What one source's pass keeps between messages."""

    source: Source
    pose_topic: str | None
    T_base_cam: np.ndarray
    base_frame: str
    frame_topic: str | None
    pending: dict = field(default_factory=dict)        # log time -> [detections, materials]
    trajectories: dict = field(default_factory=dict)   # entity -> (frame, [positions])
    series: dict = field(default_factory=dict)         # entity -> ([times], [values])
    poses: dict = field(default_factory=dict)          # frame (of the rover's poses) or topic:frame -> {t: pose}
    pose_frame: str | None = None                      # the frame the rover is placed in
    failed: set = field(default_factory=set)           # image topics matlens cannot decode
    log: RunLog = field(default_factory=RunLog)        # what `report` and `eval` read, fed by this pass
    objects_time: int | None = None                    # log time of the latest map objects
    inventory_time: int | None = None                  # ... and of those the inventory was logged for
    voxels_time: int | None = None                     # log time of the map that `log.voxels` holds


class Viewer:
    def __init__(self, sources: list[Source], topic_filter: str | None = None,
                 start: int | None = None, end: int | None = None):
        import rerun as rr

        self.rr = rr
        self.sources = sources
        self.topic_re = re.compile(topic_filter) if topic_filter else None
        self.start, self.end = start, end
        self.skipped: dict[str, str] = {}
        self.frames_logged: dict[str, int] = {}
        self.image_entity: dict[str, str] = {}  # source name -> entity of its colour image
        self.depth_entity: dict[str, str] = {}
        self.depth_entities: list[str] = []     # every depth-like image and its plane: not in the 3D view
        self.extra_series: list[str] = []
        self.frame_times: list[int] = []        # log times of the colour frames: the frame timeline
        self.pinholes: dict[str, list] = {}     # camera frame -> [entity that owns it, last intrinsics]
        self.info_values: dict[str, tuple] = {}  # camera info entity without a pinhole -> last intrinsics
        self.depth_planes: dict[str, list] = {}  # depth topic -> [pinhole entity, plane frame, last intrinsics]
        self.parents: dict[str, str] = {}       # child frame -> parent, of the transforms matlens logs
        self.frames_3d: set[str] = set()        # frames that 3D data was logged in
        self.root: str | None = None            # the frame of the rover's poses (first source)
        self.poses: dict = {}                   # frame -> {log time: camera pose}, first source
        self.rover_start: tuple[np.ndarray, np.ndarray] | None = None  # base position, heading in root
        self.bounds: dict[str, np.ndarray] = {}  # frame (truth:frame) -> 2 x 3 box of the latest voxel map
        self.path: list[np.ndarray] = []
        self.summaries = {f: _summary(f) for s in sources for f in s.files}
        for s in sources:
            for f in s.files:
                s.topics.update({c["topic"]: c["type"] for c in self.summaries[f]["channels"]})

    def _wanted(self, topic: str) -> bool:
        return self.topic_re is None or bool(self.topic_re.search(topic))

    # ---- the recording --------------------------------------------------------------
    def write(self, rec) -> dict:
        rr = self.rr
        rec.set_log_time_enabled(False)  # the wall clock of `matlens view` is no timeline of the log
        rr.log("/", rr.AnnotationContext([(i, name, _material_color(name)) for i, name in enumerate(LABELS)]),
               static=True, recording=rec)
        rr.log("/legend", rr.TextDocument(_legend(), media_type="text/markdown"), static=True, recording=rec)
        for source in self.sources:
            self._log_source(source, rec)
            self._import_standard(source, rec)
        self._link_frames(rec)
        return {"frames": self.frames_logged, "skipped": self.skipped}

    def _frame(self, source: Source, name: str) -> str:
        """A frame of this source's rover and camera; `map` and `world` are shared by all runs."""
        if not source.prefix or name in (MAP_FRAME, WORLD_FRAME):
            return name
        return f"{source.name}/{name}"

    def _plane(self, frame: str) -> str | None:
        """The frame Rerun draws a camera's images in, when a camera info gives that frame a pinhole
        (camera info comes first among the messages of one log time)."""
        return f"{frame}_image_plane" if frame in self.pinholes else None

    def _set_time(self, t: int, rec) -> None:
        self.rr.set_time(TIMELINE, timestamp=np.datetime64(t, "ns"), recording=rec)
        if self.frame_times:
            self.rr.set_time(FRAME_TIMELINE, sequence=int(self._frame_index(np.array([t]))[0]), recording=rec)

    def _frame_index(self, times: np.ndarray) -> np.ndarray:
        """The colour frame at or before each log time (the first frame for earlier times)."""
        return np.maximum(np.searchsorted(np.asarray(self.frame_times), times, side="right") - 1, 0)

    def _import_standard(self, source: Source, rec) -> None:
        """What matlens does not draw, through Rerun's MCAP importer, under the source's prefix."""
        from rerun.chunk import McapReader

        own_poses = any(t in source.topics for t in POSE_PREFERENCE)
        for path in source.files:
            types = {c["topic"]: c["type"] for c in self.summaries[path]["channels"]}
            topics = [t for t, ty in types.items() if ty not in DRAWN and t != TF_STATIC and self._wanted(t)
                      and t not in DRAWN_BY_MATLENS and not (own_poses and t == TF)]
            if not topics:
                continue
            reader = McapReader(path, include_topic_regex=[f"^{re.escape(t)}$" for t in topics],
                                start_time_ns=self.start, end_time_ns=self.end)
            shown: set[str] = set()
            for chunk in reader.stream():
                entity = str(chunk.entity_path)
                if entity.startswith("/__mcap"):
                    continue
                shown.add(entity.replace("\\", ""))  # Rerun escapes spaces in entity paths
                if source.prefix:
                    chunk = chunk.with_entity_path(source.prefix + entity)
                self.rr.send_chunks(self._on_frames(chunk), recording=rec)
            for t in topics:  # what Rerun's importer made nothing of, listed once
                if types[t] not in STANDARD and not any(e in (t, t + "/") or e.startswith(t + "/") for e in shown):
                    self.skipped[t] = f"{types[t] or 'no schema'}: neither Rerun's MCAP importer nor matlens shows this type"

    def _on_frames(self, chunk):
        """An imported chunk with the frame timeline added beside its log time."""
        import pyarrow as pa
        from rerun.chunk import Chunk

        if not self.frame_times or chunk.is_static or TIMELINE not in chunk.timeline_names:
            return chunk
        batch = chunk.to_record_batch()
        times = batch.column(TIMELINE).cast(pa.int64()).to_numpy()
        batch = batch.append_column(FRAME_TIMELINE, pa.array(self._frame_index(times), pa.int64()))
        (out,) = Chunk.from_record_batch(batch, index=chunk.timeline_names + [FRAME_TIMELINE],
                                         entity_path=str(chunk.entity_path))
        return out

    def _log_source(self, source: Source, rec) -> None:
        """One pass over the channels matlens draws, grouped by log time."""
        topics = [t for t, ty in source.topics.items() if (ty in DRAWN or t == TF_STATIC) and self._wanted(t)]
        if not topics:
            return
        T_base_cam, cam_frame = _mounting(source)
        state = _Pass(source, next((t for t in POSE_PREFERENCE if t in source.topics), None), T_base_cam,
                      self._frame(source, BASE_LINK if T_base_cam is not _EYE else cam_frame),
                      None if self.frame_times else _frame_topic(source, topics))
        state.log.frames = self.frame_times  # the session's colour frames: the inventory's time origin
        total = None if self.start is not None or self.end is not None else sum(
            c["count"] for f in source.files for c in self.summaries[f]["channels"] if c["topic"] in topics)
        progress = Progress(f"view {source.name}", total, unit="messages")
        reader = LogReader(source.files)
        group: list = []
        for msg in reader.messages(topics=topics, start=self.start, end=self.end):
            if group and msg.log_time != group[0].log_time:
                self._log_group(state, group, reader.registry, rec)
                progress.update(len(group))
                group = []
            group.append(msg)
        if group:
            self._log_group(state, group, reader.registry, rec)
            progress.update(len(group))
        progress.close()
        for t in list(state.pending):
            self._flush(state, t, rec, final=True)
        self._log_paths(state, rec)
        if state.objects_time != state.inventory_time:  # objects after the last snapshot (or a log without one)
            self._inventory(state, rec)
        self._false_labels(state, rec)
        if self.root is None and state.pose_frame:
            self.root, self.poses = state.pose_frame, state.poses

    def _log_group(self, state: _Pass, group: list, registry, rec) -> None:
        """The messages of one log time: camera info first (the images' planes), then images."""
        group.sort(key=lambda m: {CAMERA_INFO: 0, IMAGE: 1, COMPRESSED: 1}.get(m.type, 2))
        t = group[0].log_time
        for old in [p for p in state.pending if p < t]:  # frames whose materials never came
            self._flush(state, old, rec, final=True)
        if state.frame_topic and any(m.topic == state.frame_topic for m in group):
            self.frame_times.append(t)
        self._set_time(t, rec)
        for msg in group:
            obj = msg.decode(registry)
            self._log_message(state, msg, obj, rec)
            if wanted(msg.topic):
                state.log.add(msg.topic, msg.log_time, obj)
                if msg.topic == OBJECTS:
                    state.objects_time = t
                elif msg.topic == MAP_VOXELS and state.log.voxels is obj:
                    state.voxels_time = t
        if any(m.topic == MAP_VOXELS for m in group) and state.log.objects is not None:
            self._inventory(state, rec)  # at each map snapshot, once its objects are in

    def _log_message(self, state: _Pass, msg, obj, rec) -> None:
        rr, source = self.rr, state.source
        entity, ty = source.prefix + msg.topic, msg.type
        if ty == CAMERA_INFO:
            self._pinhole(source, entity, obj, rec)
        elif ty in (IMAGE, COMPRESSED):
            if msg.topic not in state.failed:
                self._image(state, msg.topic, entity, obj, rec)
        elif msg.topic == TF_STATIC:
            for tr in obj.transforms:
                q = tr.transform.rotation
                self.parents[self._frame(source, tr.child_frame_id)] = self._frame(source, tr.header.frame_id)
                rr.log(f"{entity}/{tr.child_frame_id}", rr.Transform3D(
                    translation=[tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z],
                    quaternion=[q.x, q.y, q.z, q.w], parent_frame=self._frame(source, tr.header.frame_id),
                    child_frame=self._frame(source, tr.child_frame_id)), static=True, recording=rec)
        elif ty == "vision_msgs/msg/Detection2DArray":
            if msg.topic == DETECTIONS and CLASSIFIED in source.topics and self._wanted(CLASSIFIED):
                return  # the material stage's copy of these boxes carries their classes: drawn instead
            if msg.topic == CLASSIFIED:
                entity = source.prefix + DETECTIONS  # in the boxes' place, one count per frame
            state.pending.setdefault(msg.log_time, [None, None])[0] = (entity, obj)
            self._flush(state, msg.log_time, rec)
            _append(state.series, source.prefix + "/stats/detections", msg.log_time, len(obj.detections))
        elif ty == "matlens_msgs/msg/MaterialArray":
            state.pending.setdefault(msg.log_time, [None, None])[1] = obj
            self._flush(state, msg.log_time, rec)
        elif ty == "matlens_msgs/msg/LabeledBox2DArray":
            boxes, truth = obj.boxes, msg.topic.startswith(GT_ROOT)
            rr.log(entity, rr.Boxes2D(array=np.array([box_corners(b.bbox) for b in boxes]).reshape(-1, 4),
                                      array_format=rr.Box2DFormat.XYXY,
                                      labels=[_label(b.class_id, b.material) for b in boxes],
                                      colors=[GT_COLOR if truth else _material_color(b.material) for b in boxes]),
                   *self._in_plane(obj.header.frame_id), recording=rec)
            self._count(entity)
        elif ty == "matlens_msgs/msg/ObjectArray":
            self._objects(source, entity, msg.topic.startswith(GT_ROOT), obj, rec)
        elif ty == "matlens_msgs/msg/VoxelLabels":
            self._voxels(source, msg.topic, entity, obj, rec)
        elif ty == "matlens_msgs/msg/TrackingState":
            _append(state.series, entity, msg.log_time, obj.state)
        elif ty == "matlens_msgs/msg/StageTiming":
            _append(state.series, source.prefix + f"/timing/{obj.stage}", msg.log_time, obj.seconds * 1000)
        elif ty == "geometry_msgs/msg/PoseStamped":
            self._pose(state, msg, entity, obj, rec)

    def _in_plane(self, frame_id: str) -> list:
        plane = self._plane(frame_id or OPTICAL)
        return [self.rr.CoordinateFrame(plane)] if plane else []

    def _pinhole(self, source: Source, entity: str, info, rec) -> None:
        """One pinhole per camera frame, logged again only when the intrinsics change."""
        frame = self._frame(source, info.header.frame_id or OPTICAL)
        owner = self.pinholes.setdefault(frame, [entity, None])
        K = np.array(info.k, np.float64).reshape(3, 3)  # a copy: a message view may be unaligned for Arrow
        key = (K.tobytes(), int(info.width), int(info.height))
        if owner[0] != entity:  # another channel gives this frame's pinhole: these intrinsics as plain values
            if self.info_values.get(entity) != key:
                self.info_values[entity] = key
                self.rr.log(entity, self.rr.AnyValues(k=K.ravel(), width=int(info.width), height=int(info.height),
                                                      frame_id=frame, pinhole_on=owner[0]), recording=rec)
            return
        if owner[1] == key:
            return
        owner[1] = key
        self.parents[f"{frame}_image_plane"] = frame
        self.rr.log(entity, self.rr.Pinhole(image_from_camera=K, resolution=[info.width, info.height],
                                            parent_frame=frame, child_frame=self._plane(frame),
                                            image_plane_distance=PLANE_DISTANCE), recording=rec)
        self._count(entity)

    def _image(self, state: _Pass, topic: str, entity: str, img, rec) -> None:
        """Colour as JPEG, depth as 16-bit PNG at every DEPTH_STEP-th pixel, other channels lossless."""
        rr, source = self.rr, state.source
        frame = self._frame(source, img.header.frame_id or OPTICAL)
        fmt = getattr(img, "format", "").lower()
        try:
            if fmt and "compresseddepth" not in fmt and ("jpeg" in fmt or "jpg" in fmt or "png" in fmt):
                pixels = None  # a compressed colour image: its own bytes
            else:
                pixels = image_array(img)
        except StageError as exc:
            state.failed.add(topic)
            self.skipped[topic] = str(exc)
            return
        if pixels is None or pixels.ndim == 3:
            if pixels is None:
                blob, media = bytes(img.data), "image/png" if "png" in fmt else "image/jpeg"
            else:
                blob, media = encode_image(".jpg", np.ascontiguousarray(pixels[..., ::-1]),
                                      [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]), "image/jpeg"
            rr.log(entity, rr.EncodedImage(contents=blob, media_type=media), *self._in_plane(frame), recording=rec)
            if source.name not in self.image_entity and ("color" in topic or topic == state.frame_topic):
                self.image_entity[source.name] = entity
        else:
            depth = "depth" in topic
            if depth:
                self.depth_entity.setdefault(source.name, entity)
            if entity not in self.depth_entities:
                self.depth_entities.append(entity)
            if pixels.dtype == np.float32:  # metres: no PNG for floats
                rr.log(entity, rr.DepthImage(np.array(pixels), meter=1.0, colormap="turbo"), *self._in_plane(frame),
                       recording=rec)
            else:
                step = DEPTH_STEP if depth else 1
                plane = self._depth_plane(source, entity, frame, step, rec) if depth else self._in_plane(frame)
                png = encode_image(".png", np.ascontiguousarray(pixels[::step, ::step]), DEPTH_PNG if depth else FLAT_PNG)
                rr.log(entity, rr.EncodedDepthImage(blob=png, media_type="image/png",
                                                    colormap="turbo" if depth else None), *plane, recording=rec)
        self._count(entity)

    def _depth_plane(self, source: Source, entity: str, frame: str, step: int, rec) -> list:
        """Decimated depth gets an image plane of its own, a pinhole with the colour's intrinsics / step."""
        owner = self.pinholes.get(frame)
        if owner is None or owner[1] is None:
            return []
        if entity not in self.depth_planes:
            n = str(len(self.depth_planes) or "")  # a second depth channel (rare) gets a second plane
            self.depth_planes[entity] = [f"{source.prefix}/depth_camera{n}", f"{frame}_depth_plane{n}", None]
        plane = self.depth_planes[entity]
        if plane[2] != owner[1]:
            plane[2] = owner[1]
            self.parents[plane[1]] = frame
            K = np.frombuffer(owner[1][0], np.float64).reshape(3, 3).copy()
            K[:2] /= step
            w, h = -(-owner[1][1] // step), -(-owner[1][2] // step)
            self.rr.log(plane[0], self.rr.Pinhole(image_from_camera=K, resolution=[w, h], parent_frame=frame,
                                                  child_frame=plane[1], image_plane_distance=PLANE_DISTANCE),
                        recording=rec)
            if plane[0] not in self.depth_entities:
                self.depth_entities.append(plane[0])
        return [self.rr.CoordinateFrame(plane[1])]

    def _objects(self, source: Source, entity: str, truth: bool, arr, rec) -> None:
        """Boxes of 3D objects: the map's labelled "class · material", the truth's unlabelled in its colour."""
        rr, objs = self.rr, arr.objects
        frame = self._frame(source, arr.header.frame_id or MAP_FRAME)
        self.frames_3d.add(frame)
        c = [o.bbox.center for o in objs]
        rr.log(entity, rr.Boxes3D(
            centers=[[p.position.x, p.position.y, p.position.z] for p in c],
            half_sizes=[[o.bbox.size.x / 2, o.bbox.size.y / 2, o.bbox.size.z / 2] for o in objs],
            quaternions=[[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in c],
            labels=None if truth else [_label(o.class_id, o.material) for o in objs],
            colors=[GT_COLOR if truth else _material_color(o.material) for o in objs]),
            rr.CoordinateFrame(frame), recording=rec)
        self._count(entity)

    def _voxels(self, source: Source, topic: str, entity: str, vox, rec) -> None:
        """A voxel snapshot as points: labelled voxels in their material's colour, the rest in their own."""
        ijk = np.asarray(vox.ijk, dtype=np.float32).reshape(-1, 3)
        labels = np.asarray(vox.labels)
        rgb = np.asarray(vox.rgb).reshape(-1, 3)
        truth = topic.startswith(GT_ROOT)
        if truth:  # the truth's walls would hide the objects
            keep = labels != 255
            ijk, labels, rgb = ijk[keep], labels[keep], rgb[keep]
        names = list(vox.classes)
        class_ids = np.array([LABELS.index(names[v]) if v < len(names) and names[v] in LABELS else 255
                              for v in range(256)], np.uint16)[labels]
        colors = np.where((labels == 255)[:, None], rgb,
                          np.array([_material_color(LABELS[c]) if c < len(LABELS) else (200, 200, 200)
                                    for c in range(256)], np.uint8)[class_ids])
        frame = self._frame(source, vox.header.frame_id or MAP_FRAME)
        self.frames_3d.add(frame)
        points = (ijk + 0.5) * vox.voxel_size
        key = f"truth:{frame}" if truth else frame  # the truth frames the view only without a map
        if len(points) and (not source.prefix or key not in self.bounds):
            self.bounds[key] = np.array([points.min(0), points.max(0)])
        self.rr.log(entity, self.rr.Points3D(points, colors=colors, class_ids=class_ids, radii=vox.voxel_size / 2),
                    self.rr.CoordinateFrame(frame), recording=rec)
        self._count(entity)

    def _inventory(self, state: _Pass, rec) -> None:
        """The room inventory of the map so far (`matlens report`'s, as Markdown), beside the 3D view."""
        from matlens.flows.analysis.inventory import inventory
        from matlens.flows.report.tables import format_inventory

        source = state.source
        inv = inventory(source.session or source.name, source.name, state.log)
        self._set_time(state.objects_time, rec)
        self.rr.log(source.prefix + INVENTORY, self.rr.TextDocument(format_inventory(inv, markdown=True),
                                                                    media_type="text/markdown"), recording=rec)
        state.inventory_time = state.objects_time
        self._count(source.prefix + INVENTORY)

    def _false_labels(self, state: _Pass, rec) -> None:
        """The final map's false labels (eval's: labelled voxels off their object) where they landed
        in the ground truth, one entity per what they landed on, at the final map's time."""
        from matlens.flows.analysis.eval import eval_poses, map_fates
        from matlens.flows.analysis.mapmetrics import FALSE_FATES, FATES
        from matlens.flows.report.plots import FATE_COLORS

        log = state.log
        fates = map_fates(log, eval_poses(log)[1])
        if fates is None:
            return
        xyz, fate, size = fates
        frame = self._frame(state.source, log.gt_voxels.header.frame_id or WORLD_FRAME)
        self.frames_3d.add(frame)
        self._set_time(state.voxels_time, rec)
        for name in FALSE_FATES:
            pick = fate == FATES.index(name)
            entity = state.source.prefix + FALSE_LABELS + "/" + name.replace(" ", "_")
            color = tuple(int(round(255 * c)) for c in FATE_COLORS[name])
            self.rr.log(entity, self.rr.Points3D(xyz[pick], colors=[color], radii=size / 2),
                        self.rr.CoordinateFrame(frame), recording=rec)
            self._count(entity)

    def _pose(self, state: _Pass, msg, entity: str, obj, rec) -> None:
        """Every pose channel becomes a path; the chosen one also places the rover (and its camera)."""
        rr, source = self.rr, state.source
        frame = self._frame(source, obj.header.frame_id or WORLD_FRAME)
        self.frames_3d.add(frame)
        T = pose_matrix(obj.pose.position, obj.pose.orientation)
        state.trajectories.setdefault(entity, (frame, []))[1].append(T[:3, 3])
        state.poses.setdefault(frame if msg.topic == state.pose_topic else f"{msg.topic}:{frame}", {})[msg.log_time] = T
        if msg.topic != state.pose_topic:
            return
        state.pose_frame = frame
        self.parents[state.base_frame] = frame
        base = T @ np.linalg.inv(state.T_base_cam)
        rover = source.prefix + "/rover"
        rr.log(rover, rr.Transform3D(translation=base[:3, 3], quaternion=matrix_to_quat(base[:3, :3]).tolist(),
                                     parent_frame=frame, child_frame=state.base_frame), recording=rec)
        if self.frames_logged.get(rover) is None:
            if state.T_base_cam is not _EYE:
                rr.log(rover + "/body", rr.Boxes3D(centers=[ROVER_BODY[0]], half_sizes=[ROVER_BODY[1]],
                                                   colors=[(200, 200, 200)]),
                       rr.CoordinateFrame(state.base_frame), static=True, recording=rec)
            if not source.prefix:
                heading = np.array([base[0, 0], base[1, 0], 0.0])
                norm = np.linalg.norm(heading)
                self.rover_start = (base[:3, 3].copy(), heading / norm if norm > 1e-6 else np.array([1.0, 0, 0]))
        if not source.prefix:
            self.path.append(base[:3, 3].copy())
        self._count(rover)

    def _log_paths(self, state: _Pass, rec) -> None:
        rr = self.rr
        for entity, (frame, points) in state.trajectories.items():
            rr.log(entity, rr.LineStrips3D([np.array(points)], colors=[GT_COLOR if GT_ROOT in entity else RUN_COLOR],
                                           radii=0.01), rr.CoordinateFrame(frame), static=True, recording=rec)
        for entity, (times, values) in state.series.items():
            self.log_series(entity, times, values, rec)

    def _link_frames(self, rec) -> None:
        """The root frame under Rerun's own root; `world` (ground truth) and `map` (slam) placed on
        each other by the first log time whose camera pose both have (identity without one)."""
        rr = self.rr
        root = self.root or (WORLD_FRAME if WORLD_FRAME in self.frames_3d or not self.frames_3d else MAP_FRAME)
        rr.log("/", rr.Transform3D(parent_frame="tf#/", child_frame=root), static=True, recording=rec)
        # a camera tree that nothing places (a bag without poses): its top at the root
        for top in sorted({p for p in self.parents.values() if p not in self.parents} - {root, MAP_FRAME, WORLD_FRAME}):
            rr.log(f"/frames/{top}", rr.Transform3D(parent_frame=root, child_frame=top), static=True, recording=rec)
        mine = self.poses.get(root, {})
        for other in sorted({MAP_FRAME, WORLD_FRAME} & self.frames_3d - {root}):
            theirs = next((p for k, p in self.poses.items() if k.endswith(f":{other}")), {})
            common = sorted(set(mine) & set(theirs))
            T = mine[common[0]] @ np.linalg.inv(theirs[common[0]]) if common else np.eye(4)
            rr.log(f"/frames/{other}", rr.Transform3D(translation=T[:3, 3], quaternion=matrix_to_quat(T[:3, :3]).tolist(),
                                                      parent_frame=root, child_frame=other), static=True, recording=rec)

    def log_series(self, entity: str, times: list[int], values: list[float], rec) -> None:
        rr = self.rr
        t = np.array(times, dtype=np.int64)
        indexes = [rr.TimeColumn(TIMELINE, timestamp=t.astype("datetime64[ns]"))]
        if self.frame_times:
            indexes.append(rr.TimeColumn(FRAME_TIMELINE, sequence=self._frame_index(t)))
        rr.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)),
                        recording=rec)
        self.frames_logged[entity] = len(times)

    def _flush(self, state: _Pass, log_time: int, rec, final: bool = False) -> None:
        """Detections of a frame, labelled with their materials: logged once, when both are in
        (or the log has no materials, or the frame is over without them)."""
        rr = self.rr
        dets, materials = state.pending[log_time]
        has_materials = any(t.endswith("/materials") for t in self._all_topics())
        if dets is None or (materials is None and has_materials and not final):
            if final:
                state.pending.pop(log_time)
            return
        state.pending.pop(log_time)
        self._set_time(log_time, rec)
        entity, arr = dets
        by_id = {m.detection_id: m for m in materials.materials} if materials is not None else {}
        labels, colors = [], []
        for d in arr.detections:
            name = d.results[0].hypothesis.class_id if d.results else "?"
            m = by_id.get(d.id)
            if m is not None:
                labels.append(_label(name, m.label, m.confidence))
                colors.append(_material_color(m.label))
            else:
                labels.append(_label(name, None, d.results[0].hypothesis.score if d.results else None))
                colors.append((255, 255, 255))
        rr.log(entity, rr.Boxes2D(array=np.array([box_corners(d.bbox) for d in arr.detections]).reshape(-1, 4),
                                  array_format=rr.Box2DFormat.XYXY, labels=labels, colors=colors),
               *self._in_plane(arr.header.frame_id), recording=rec)
        self._count(entity)

    def _all_topics(self):
        return [t for s in self.sources for t in s.topics]

    def _count(self, entity: str) -> None:
        self.frames_logged[entity] = self.frames_logged.get(entity, 0) + 1

    # ---- layout ---------------------------------------------------------------------
    def _eye(self):
        """The 3D view's eye behind and above the rover's start, looking at the middle of the map."""
        import rerun.blueprint as rrb

        if self.rover_start is None:
            return None
        p0, heading = self.rover_start
        box = self.bounds.get(self.root, self.bounds.get(f"truth:{self.root}"))
        if box is None:
            box = np.array([np.min(self.path, 0), np.max(self.path, 0)])
        lo, hi = np.minimum(box[0], p0), np.maximum(box[1], p0)
        size = float(np.linalg.norm((hi - lo)[:2]))
        back, up = max(1.0, 0.3 * size), max(1.2, 0.3 * size)
        if hi[2] - p0[2] > 1.8:  # a mapped ceiling (or tall walls): stay below it
            up = min(up, hi[2] - p0[2] - 0.15)
        eye = p0 - back * heading + np.array([0.0, 0.0, up])
        return rrb.EyeControls3D(position=eye.tolist(), look_target=((lo + hi) / 2).tolist(), eye_up=[0.0, 0.0, 1.0])

    def blueprint(self):
        import rerun.blueprint as rrb

        hide_truth = {GT_ROOT: rrb.EntityBehavior(visible=False)}  # one click in the blueprint panel shows it
        columns = []
        first_image = next(iter(self.image_entity.values()), None)
        for s in self.sources:
            image = self.image_entity.get(s.name, first_image)
            two_d = [image] if image else []
            two_d += [s.prefix + t for t, ty in s.topics.items()
                      if ty in ("vision_msgs/msg/Detection2DArray", "matlens_msgs/msg/LabeledBox2DArray")]
            depth = self.depth_entity.get(s.name)
            flat = []
            if image:
                flat.append(rrb.Spatial2DView(name=f"{s.name}: colour", origin=image, contents=two_d,
                                              overrides=hide_truth))
            if depth:
                flat.append(rrb.Spatial2DView(name=f"{s.name}: depth", origin=depth, contents=[depth]))
            others = [f"- {p}/**" for p in {o.prefix for o in self.sources} if p and p != s.prefix]
            views = [rrb.Horizontal(*flat)] if flat else []
            inventory = s.prefix + INVENTORY
            three_d = rrb.Spatial3DView(
                name=f"{s.name}: 3D", origin="/", overrides=hide_truth, eye_controls=self._eye(),
                contents=[f"{s.prefix or ''}/**", "- /legend", f"- {inventory}", *others,
                          *(f"- {e}" for e in self.depth_entities), *(f"- {e}/**" for e in self.depth_entities)])
            views.append(rrb.Horizontal(three_d, rrb.TextDocumentView(name=f"{s.name}: inventory", origin=inventory),
                                        column_shares=[2, 1]) if inventory in self.frames_logged else three_d)
            columns.append(rrb.Vertical(*views, row_shares=[1, 2][-len(views):]))  # the 3D view the largest
        prefixes = [s.prefix for s in self.sources]
        series = rrb.Vertical(
            rrb.TimeSeriesView(name="latency ms", origin="/", contents=[f"{p}/timing/**" for p in prefixes]),
            rrb.TimeSeriesView(name="detections per frame", origin="/",
                               contents=[f"{p}/stats/**" for p in prefixes] + [f"{p}/matlens/slam/state" for p in prefixes]),
            *([rrb.TimeSeriesView(name="disagreement", origin="/", contents=self.extra_series)] if self.extra_series else []),
            rrb.TextDocumentView(name="materials", origin="/legend"))
        # the time cursor starts at the end: the whole map, then scrub back
        return rrb.Blueprint(rrb.Horizontal(*columns, series, column_shares=[3] * len(columns) + [1]),
                             rrb.TimePanel(state="expanded", play_state="following"),
                             collapse_panels=False)


_EYE = np.eye(4)


def encode_image(ext: str, pixels: np.ndarray, params: list[int]) -> bytes:
    """An image as the bytes of `ext` (.jpg, .png), by OpenCV; the recording's compact form."""
    ok, buf = cv2.imencode(ext, pixels, params)
    if not ok:
        raise ReportError(f"OpenCV could not encode a {pixels.shape} {pixels.dtype} image as {ext[1:]}.")
    return buf.tobytes()


def _frame_topic(source: Source, topics: list[str]) -> str | None:
    """The colour channel whose frames number the frame timeline."""
    images = [t for t in topics if source.topics[t] in (IMAGE, COMPRESSED) and "depth" not in t]
    return next((t for t in images if "color" in t or "rgb" in t), images[0] if images else None)


def _mounting(source: Source) -> tuple[np.ndarray, str]:
    """base_link -> camera optical frame from /tf_static, or identity (the pose is the camera's)."""
    if TF_STATIC not in source.topics:
        return _EYE, OPTICAL
    msgs = LogReader(source.files).decoded(topics=[TF_STATIC])
    first = next(msgs, None)
    if first is None:
        return _EYE, OPTICAL
    edges = {t.child_frame_id: (t.header.frame_id, pose_matrix(t.transform.translation, t.transform.rotation))
             for t in first[1].transforms}
    leaf = next((c for c in edges if c not in {p for p, _ in edges.values()}), None)
    T, frame = np.eye(4), leaf
    while frame in edges:
        parent, M = edges[frame]
        T = M @ T
        frame = parent
    return (T, leaf) if frame == BASE_LINK else (_EYE, leaf or OPTICAL)


def _append(series: dict, entity: str, t: int, value: float) -> None:
    times, values = series.setdefault(entity, ([], []))
    times.append(t)
    values.append(value)


def _legend() -> str:
    rows = "\n".join(f"| {name} | `#{r:02x}{g:02x}{b:02x}` |" for name, (r, g, b) in
                     ((n, _material_color(n)) for n in LABELS))
    return ("# Materials\n\n| material | colour |\n|---|---|\n" + rows + "\n\nGround truth (`/groundtruth`, "
            "hidden: show it in the blueprint panel) is drawn in gold; the run's path in cyan.\n")


def sources_for(target: str, runs: list[str]) -> list[Source]:
    """The logs to show: a session (with runs) or any .mcap file."""
    from matlens.flows.log.session import SESSION_FILE, Session

    p = Path(target)
    if p.is_file():
        if runs:
            raise ReportError("--run applies to a session folder, not to a single .mcap file.")
        if not _summary(p)["channels"]:
            raise ReportError(f"{p} has no readable channels.")
        return [Source(p.stem, [p])]
    if not (p / SESSION_FILE).is_file():
        Session.open(p)  # raises the usual sentence
    session = Session.open(p)
    if not runs:
        return [Source(session.name, session.log(None))]
    first = Source(runs[0], session.log(runs[0]), session=session.name)
    return [first] + [Source(r, session.sidecars(r), prefix=f"/runs/{r}", session=session.name) for r in runs[1:]]


def view(target: str, runs: list[str], out: Path | None = None, spawn: bool = False, web: bool = False,
         port: int = 9090, topics: str | None = None, start: float | None = None, end: float | None = None,
         series: dict | None = None) -> dict:
    """`series` adds time series ({entity: (log times ns, values)}), e.g. a diff's disagreement."""
    import rerun as rr

    sources = sources_for(target, runs)
    for path in {f for src in sources for f in src.files}:
        with open(path, "rb") as f:
            if read_summary(f) is None:  # Rerun's importer needs the summary section
                raise LogError(f"{path} has no readable summary section (its writer was killed, or it is damaged); "
                               f"`matlens repair {path} -o FIXED.mcap` writes a file that view can show.")
        problem = chunk_problem(path)  # Rerun's importer would only log a bad chunk and go on
        if problem:
            raise LogError(problem)
    if out is not None and not (spawn or web):
        check_output(out, [f for src in sources for f in src.files])
    t0 = _first_time(sources)
    start_ns = None if start is None else t0 + int(start * 1e9)
    end_ns = None if end is None else t0 + int(end * 1e9)
    viewer = Viewer(sources, topics, start_ns, end_ns)
    rec = rr.RecordingStream("matlens", recording_id=f"matlens-{Path(target).name}-{'-'.join(runs)}")
    if spawn:
        rec.spawn()
    elif web:
        url = rec.serve_grpc()
        rr.serve_web_viewer(web_port=port, open_browser=False, connect_to=url)
        note(f"serving the web viewer on http://localhost:{port} (Ctrl-C to stop)")
    else:
        with atomic_path(out) as tmp:  # a failed or interrupted view leaves no .rrd, whole or half
            rec.save(str(tmp))
            result = _write_all(viewer, rec, series)
            rec.disconnect()
        return result
    return _write_all(viewer, rec, series)


def _write_all(viewer: "Viewer", rec, series: dict | None) -> dict:
    result = viewer.write(rec)
    for entity, (times, values) in (series or {}).items():
        viewer.log_series(entity, times, values, rec)
        viewer.extra_series.append(entity)
    rec.send_blueprint(viewer.blueprint(), make_active=True)
    rec.flush()
    return result


def _first_time(sources: list[Source]) -> int:
    starts = [_summary(f)["start_ns"] for s in sources for f in s.files]
    starts = [s for s in starts if s is not None]
    return min(starts) if starts else 0


def diff_rrd(session_path: str, run_a: str, run_b: str, out: Path, series: dict) -> dict:
    """Both runs side by side in one recording, with the per-frame disagreement on the timeline."""
    return view(session_path, [run_a, run_b], out=out, series={f"/diff/{k}": v for k, v in series.items()})
