"""`matlens view`: a log as a Rerun recording, on the log-time timeline of its frames.

Every channel matlens does not draw itself goes through Rerun's own MCAP importer
(`rerun.chunk.McapReader`), untouched by Python: images, camera info, transforms, point
clouds, and whatever else that importer understands (IMU, /rosout text logs, JointState,
NavSatFix, ...); a channel it makes nothing of is listed once as not shown. matlens
draws its own channels: detections and materials as boxes over the colour image ("class ·
material probability", coloured by material), ground-truth boxes, 3D objects, voxel maps as
coloured points, trajectories, the camera placed by its pose, and time series of stage
latency, detections per frame and tracking state. A blueprint lays it out; a second run
(`--run A --run B`) gets its own entity tree and its own views beside the first.

Frames: Rerun 0.41 places the importer's images in `<frame_id>_image_plane` and chains
`/tf_static`; matlens links the root to `world` and `world` to the rover's `base_link` (or to
the camera frame when there is no mounting transform) with each frame's pose.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matlens.schemas.topics import MATERIAL_COLORS, MATERIALS, OTHER
from matlens.stages.geometry import box_corners, matrix_to_quat, pose_matrix
from matlens.stages.images import image_array

from matlens.flows.errors import ReportError
from matlens.flows.log.output import atomic_path, check_output
from matlens.flows.errors import LogError
from matlens.flows.log.reader import LogReader, chunk_problem, read_summary
from matlens.flows.log.summary import summarize
from matlens.schemas.topics import (DETECTION_ANNOTATIONS, GT_POSE, MAP_MARKERS, SLAM_POSE, SLAM_TRAJECTORY, TF,
                                    TF_STATIC)
from matlens.flows.progress import note

TIMELINE = "message_log_time"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")  # raw or compressed transport
STANDARD = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo",
            "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage")
SEMANTIC = ("vision_msgs/msg/Detection2DArray", "matlens_msgs/msg/MaterialArray", "matlens_msgs/msg/LabeledBox2DArray",
            "matlens_msgs/msg/ObjectArray", "matlens_msgs/msg/VoxelLabels", "matlens_msgs/msg/TrackingState",
            "matlens_msgs/msg/StageTiming", "geometry_msgs/msg/PoseStamped")
LABELS = list(MATERIALS) + [OTHER]
POSE_PREFERENCE = (SLAM_TRAJECTORY, SLAM_POSE, GT_POSE)
# matlens' drawings for other tools: view draws the same from the channels they are made of
# (and /tf of a log with poses, which view places the rover by)
DRAWN_BY_MATLENS = (MAP_MARKERS, DETECTION_ANNOTATIONS)


@dataclass
class Source:
    """One log to show: its files and the entity prefix its channels go under."""

    name: str
    files: list[Path]
    prefix: str = ""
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


def _types_of(path: Path) -> dict[str, str]:
    return {c["topic"]: c["type"] for c in _summary(path)["channels"]}


def _material_color(label: str) -> tuple[int, int, int]:
    return MATERIAL_COLORS.get(label, (230, 230, 230))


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
        self.extra_series: list[str] = []
        for s in sources:
            for f in s.files:
                s.topics.update(_types_of(f))

    def _wanted(self, topic: str) -> bool:
        return self.topic_re is None or bool(self.topic_re.search(topic))

    # ---- the recording --------------------------------------------------------------
    def write(self, rec) -> dict:
        rr = self.rr
        rr.log("/", rr.AnnotationContext([(i, name, _material_color(name)) for i, name in enumerate(LABELS)]),
               static=True, recording=rec)
        rr.log("/", rr.Transform3D(parent_frame="tf#/", child_frame="world"), static=True, recording=rec)
        rr.log("/legend", rr.TextDocument(_legend(), media_type="text/markdown"), static=True, recording=rec)
        for source in self.sources:
            self._import_standard(source, rec)
            self._log_semantic(source, rec)
        return {"frames": self.frames_logged, "skipped": self.skipped}

    def _import_standard(self, source: Source, rec) -> None:
        """Standard channels through Rerun's MCAP importer, under the source's prefix."""
        from rerun.chunk import McapReader

        own_poses = any(t in source.topics for t in POSE_PREFERENCE)
        for path in source.files:
            types = _types_of(path)
            topics = [t for t, ty in types.items() if ty not in SEMANTIC and self._wanted(t) and not _is_depth(t, ty)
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
                self.rr.send_chunks(chunk, recording=rec)
            for t in topics:  # what Rerun's importer made nothing of, listed once
                if types[t] not in STANDARD and not any(e in (t, t + "/") or e.startswith(t + "/") for e in shown):
                    self.skipped[t] = f"{types[t] or 'no schema'}: neither Rerun's MCAP importer nor matlens shows this type"
            for t in topics:
                if types[t] in IMAGE_TYPES and "color" in t and source.name not in self.image_entity:
                    self.image_entity[source.name] = source.prefix + t

    def _log_semantic(self, source: Source, rec) -> None:
        rr = self.rr
        topics = [t for t, ty in source.topics.items() if (ty in SEMANTIC or _is_depth(t, ty)) and self._wanted(t)]
        info_topic = next((t for t, ty in source.topics.items() if ty == "sensor_msgs/msg/CameraInfo" and "depth" in t), None) \
            or next((t for t, ty in source.topics.items() if ty == "sensor_msgs/msg/CameraInfo"), None)
        if info_topic and any(_is_depth(t, source.topics[t]) for t in topics):
            topics.append(info_topic)
        if not topics:
            return
        pose_topic = next((t for t in POSE_PREFERENCE if t in source.topics), None)
        T_base_cam, cam_frame = _mounting(source)
        pending: dict[str, list] = {}
        trajectories: dict[str, list] = {}
        series: dict[str, tuple[list, list]] = {}
        image_frame = _image_frame(source)
        depth_pinhole = False
        for msg, obj in LogReader(source.files).decoded(topics=topics, start=self.start, end=self.end):
            entity = source.prefix + msg.topic
            for t in [t for t in pending if t < msg.log_time]:  # frames whose materials never came
                self._flush(pending, t, image_frame, rec, final=True)
            rr.set_time(TIMELINE, timestamp=np.datetime64(msg.log_time, "ns"), recording=rec)
            ty = msg.type
            if ty == "sensor_msgs/msg/CameraInfo":
                if not depth_pinhole:  # the depth gets an image plane of its own, off the colour's
                    depth_pinhole = True
                    rr.log(source.prefix + "/depth_camera", rr.Pinhole(
                        image_from_camera=np.asarray(obj.k).reshape(3, 3), resolution=[obj.width, obj.height],
                        parent_frame=_prefixed(source, obj.header.frame_id or "camera_color_optical_frame"),
                        child_frame=_prefixed(source, "depth_image_plane"), image_plane_distance=0.3),
                        static=True, recording=rec)
            elif _is_depth(msg.topic, ty):
                depth = image_array(obj)
                rr.log(entity, rr.DepthImage(depth, meter=1000.0, colormap="turbo"),
                       rr.CoordinateFrame(_prefixed(source, "depth_image_plane")), recording=rec)
                self._count(entity)
                self.depth_entity.setdefault(source.name, entity)
            elif ty == "vision_msgs/msg/Detection2DArray":
                pending.setdefault(msg.log_time, [None, None])[0] = (entity, obj)
                self._flush(pending, msg.log_time, image_frame, rec)
                _append(series, source.prefix + "/stats/detections", msg.log_time, len(obj.detections))
            elif ty == "matlens_msgs/msg/MaterialArray":
                pending.setdefault(msg.log_time, [None, None])[1] = obj
                self._flush(pending, msg.log_time, image_frame, rec)
            elif ty == "matlens_msgs/msg/LabeledBox2DArray":
                boxes = obj.boxes
                rr.log(entity, rr.Boxes2D(array=np.array([box_corners(b.bbox) for b in boxes]).reshape(-1, 4),
                                          array_format=rr.Box2DFormat.XYXY,
                                          labels=[f"{b.class_id} / {b.material}" for b in boxes],
                                          colors=[_material_color(b.material) for b in boxes]),
                       rr.CoordinateFrame(image_frame), recording=rec)
                self._count(entity)
            elif ty == "matlens_msgs/msg/ObjectArray":
                objs = obj.objects
                rr.log(entity, rr.Boxes3D(
                    centers=[[o.bbox.center.position.x, o.bbox.center.position.y, o.bbox.center.position.z] for o in objs],
                    half_sizes=[[o.bbox.size.x / 2, o.bbox.size.y / 2, o.bbox.size.z / 2] for o in objs],
                    quaternions=[[o.bbox.center.orientation.x, o.bbox.center.orientation.y, o.bbox.center.orientation.z,
                                  o.bbox.center.orientation.w] for o in objs],
                    labels=[f"{o.class_id} · {o.material}" for o in objs],
                    colors=[_material_color(o.material) for o in objs]), rr.CoordinateFrame("world"), recording=rec)
                self._count(entity)
            elif ty == "matlens_msgs/msg/VoxelLabels":
                ijk = np.asarray(obj.ijk, dtype=np.float32).reshape(-1, 3)
                labels = np.asarray(obj.labels)
                if msg.topic.startswith("/groundtruth/"):  # the truth's walls would hide the objects
                    keep = labels != 255
                    ijk, labels = ijk[keep], labels[keep]
                    obj.rgb = np.asarray(obj.rgb).reshape(-1, 3)[keep]
                names = list(obj.classes)
                class_ids = np.array([LABELS.index(names[v]) if v < len(names) and names[v] in LABELS else 255
                                      for v in range(256)], np.uint16)[labels]
                colors = np.where((labels == 255)[:, None], np.asarray(obj.rgb).reshape(-1, 3),
                                  np.array([_material_color(LABELS[c]) if c < len(LABELS) else (200, 200, 200)
                                            for c in range(256)], np.uint8)[class_ids])
                rr.log(entity, rr.Points3D((ijk + 0.5) * obj.voxel_size, colors=colors, class_ids=class_ids,
                                           radii=obj.voxel_size / 2), rr.CoordinateFrame("world"), recording=rec)
                self._count(entity)
            elif ty == "matlens_msgs/msg/TrackingState":
                _append(series, entity, msg.log_time, obj.state)
            elif ty == "matlens_msgs/msg/StageTiming":
                _append(series, source.prefix + f"/timing/{obj.stage}", msg.log_time, obj.seconds * 1000)
            elif ty == "geometry_msgs/msg/PoseStamped":
                T = pose_matrix(obj.pose.position, obj.pose.orientation)
                trajectories.setdefault(entity, []).append(T[:3, 3])
                if msg.topic == pose_topic:
                    base = T @ np.linalg.inv(T_base_cam)
                    q = matrix_to_quat(base[:3, :3]).tolist()
                    rr.log(source.prefix + "/rover", rr.Transform3D(
                        translation=base[:3, 3], quaternion=q, parent_frame="world",
                        child_frame=_prefixed(source, "base_link" if T_base_cam is not _EYE else cam_frame)),
                        recording=rec)
                    self._count(source.prefix + "/rover")
        for t in list(pending):
            self._flush(pending, t, image_frame, rec, final=True)
        for entity, points in trajectories.items():
            rr.log(entity, rr.LineStrips3D([np.array(points)], colors=[(255, 200, 0) if "groundtruth" in entity
                                                                        else (0, 200, 255)], radii=0.01),
                   rr.CoordinateFrame("world"), static=True, recording=rec)
        for entity, (times, values) in series.items():
            self.log_series(entity, times, values, rec)

    def log_series(self, entity: str, times: list[int], values: list[float], rec) -> None:
        rr = self.rr
        rr.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, timestamp=np.array(times, dtype="datetime64[ns]"))],
                        columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)), recording=rec)
        self.frames_logged[entity] = len(times)

    def _flush(self, pending: dict, log_time: int, image_frame: str, rec, final: bool = False) -> None:
        """Detections of a frame, labelled with their materials: logged once, when both are in
        (or the log has no materials, or the frame is over without them)."""
        rr = self.rr
        dets, materials = pending[log_time]
        has_materials = any(t.endswith("/materials") for t in self._all_topics())
        if dets is None or (materials is None and has_materials and not final):
            if final:
                pending.pop(log_time)
            return
        pending.pop(log_time)
        rr.set_time(TIMELINE, timestamp=np.datetime64(log_time, "ns"), recording=rec)
        entity, arr = dets
        by_id = {m.detection_id: m for m in materials.materials} if materials is not None else {}
        labels, colors = [], []
        for d in arr.detections:
            name = d.results[0].hypothesis.class_id if d.results else "?"
            m = by_id.get(d.id)
            if m is not None:
                labels.append(f"{name} · {m.label} {m.confidence:.2f}")
                colors.append(_material_color(m.label))
            else:
                labels.append(f"{name} {d.results[0].hypothesis.score:.2f}" if d.results else name)
                colors.append((255, 255, 255))
        rr.log(entity, rr.Boxes2D(array=np.array([box_corners(d.bbox) for d in arr.detections]).reshape(-1, 4),
                                  array_format=rr.Box2DFormat.XYXY, labels=labels, colors=colors),
               rr.CoordinateFrame(image_frame), recording=rec)
        self._count(entity)

    def _all_topics(self):
        return [t for s in self.sources for t in s.topics]

    def _count(self, entity: str) -> None:
        self.frames_logged[entity] = self.frames_logged.get(entity, 0) + 1

    # ---- layout ---------------------------------------------------------------------
    def blueprint(self):
        import rerun.blueprint as rrb

        columns = []
        first_image = next(iter(self.image_entity.values()), None)
        for s in self.sources:
            image = self.image_entity.get(s.name, first_image)
            two_d = [image] if image else []
            two_d += [s.prefix + t for t, ty in s.topics.items()
                      if ty in ("vision_msgs/msg/Detection2DArray", "matlens_msgs/msg/LabeledBox2DArray")]
            depth = self.depth_entity.get(s.name)
            views = []
            if image:
                views.append(rrb.Spatial2DView(name=f"{s.name}: colour", origin=image, contents=two_d))
            if depth:
                views.append(rrb.Spatial2DView(name=f"{s.name}: depth", origin=depth, contents=[depth]))
            views.append(rrb.Spatial3DView(name=f"{s.name}: 3D", origin="/",
                                           contents=[f"{s.prefix or ''}/**", "- /legend"]))
            columns.append(rrb.Vertical(*views))
        prefixes = [s.prefix for s in self.sources]
        series = rrb.Vertical(
            rrb.TimeSeriesView(name="latency ms", origin="/", contents=[f"{p}/timing/**" for p in prefixes]),
            rrb.TimeSeriesView(name="detections per frame", origin="/",
                               contents=[f"{p}/stats/**" for p in prefixes] + [f"{p}/matlens/slam/state" for p in prefixes]),
            *([rrb.TimeSeriesView(name="disagreement", origin="/", contents=self.extra_series)] if self.extra_series else []),
            rrb.TextDocumentView(name="materials", origin="/legend"))
        return rrb.Blueprint(rrb.Horizontal(*columns, series), collapse_panels=False)


_EYE = np.eye(4)


def _prefixed(source: Source, frame: str) -> str:
    return f"{source.name}/{frame}" if source.prefix else frame


def _mounting(source: Source) -> tuple[np.ndarray, str]:
    """base_link -> camera optical frame from /tf_static, or identity (the pose is the camera's)."""
    if TF_STATIC not in source.topics:
        return _EYE, "camera_color_optical_frame"
    msgs = LogReader(source.files).decoded(topics=[TF_STATIC])
    first = next(msgs, None)
    if first is None:
        return _EYE, "camera_color_optical_frame"
    edges = {t.child_frame_id: (t.header.frame_id, pose_matrix(t.transform.translation, t.transform.rotation))
             for t in first[1].transforms}
    leaf = next((c for c in edges if c not in {p for p, _ in edges.values()}), None)
    T, frame = np.eye(4), leaf
    while frame in edges:
        parent, M = edges[frame]
        T = M @ T
        frame = parent
    return (T, leaf) if frame == "base_link" else (_EYE, leaf or "camera_color_optical_frame")


def _is_depth(topic: str, type_name: str) -> bool:
    """Depth images are drawn by matlens (on their own image plane), not by the MCAP importer."""
    return type_name in IMAGE_TYPES and "depth" in topic


def _image_frame(source: Source) -> str:
    """The frame Rerun's importer gives the colour image: its header's frame_id + `_image_plane`."""
    topic = next((t for t, ty in source.topics.items() if ty in IMAGE_TYPES and "color" in t), None)
    first = next(LogReader(source.files).decoded(topics=[topic]), None) if topic else None
    frame = first[1].header.frame_id if first and first[1].header.frame_id else "camera_color_optical_frame"
    return f"{frame}_image_plane"


def _append(series: dict, entity: str, t: int, value: float) -> None:
    times, values = series.setdefault(entity, ([], []))
    times.append(t)
    values.append(value)


def _legend() -> str:
    rows = "\n".join(f"| {name} | `#{r:02x}{g:02x}{b:02x}` |" for name, (r, g, b) in
                     ((n, _material_color(n)) for n in LABELS))
    return "# Materials\n\n| material | colour |\n|---|---|\n" + rows + "\n"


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
    if len(runs) == 1:
        return [Source(runs[0], session.log(runs[0]))]
    first = Source(runs[0], session.log(runs[0]))
    return [first] + [Source(r, session.sidecars(r), prefix=f"/runs/{r}") for r in runs[1:]]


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
