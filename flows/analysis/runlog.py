"""What `eval` and `diff` need from a log, read in one pass: boxes, materials, poses, maps, timing.

Images are never decoded here; the channels read are small, so a whole run fits in memory.
Boxes are kept as numpy arrays (x0, y0, x1, y1) per frame, keyed by the frame's log time,
which every stage output shares with its frame (DESIGN.md, "Time").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matlens.stages.geometry import box_corners, pose_matrix

from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session
from matlens.schemas.topics import (BOX_MATERIALS, CLASSIFIED, COLOR, DETECTIONS, GT_BOXES, GT_OBJECTS, GT_POSE, GT_VOXELS,
                                    MAP_VOXELS, OBJECTS, SLAM_POSE, SLAM_STATE, SLAM_TRAJECTORY, UNKNOWN,
                                    image_transports)

POSE_TOPICS = (SLAM_TRAJECTORY, SLAM_POSE)  # the optimised trajectory first
TIMING_SUFFIX = "/timing"


@dataclass
class Boxes:
    """The boxes of one frame: ids, corners (n x 4), classes, scores."""

    ids: list[str]
    xyxy: np.ndarray
    classes: list[str]
    scores: np.ndarray
    materials: list[str] = field(default_factory=list)   # ground truth only
    visible: np.ndarray | None = None                     # ground truth only
    unsure: np.ndarray | None = None                      # detections: the first hypothesis is `unknown`


@dataclass
class RunLog:
    gt_boxes: dict[int, Boxes] = field(default_factory=dict)
    detections: dict[int, Boxes] = field(default_factory=dict)
    classified: dict[int, Boxes] = field(default_factory=dict)  # /matlens/detections/classified, the same boxes
    materials: dict[int, dict[str, tuple[str, np.ndarray]]] = field(default_factory=dict)  # t -> id -> (label, probs)
    material_classes: list[str] = field(default_factory=list)
    poses: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)  # topic -> t -> 4x4
    states: dict[int, int] = field(default_factory=dict)
    objects: object = None        # last /matlens/objects (ObjectArray)
    object_seen: dict[int, tuple[int, int]] = field(default_factory=dict)  # id -> first, last observed log time
    voxels: object = None         # final /matlens/map/voxels (VoxelLabels)
    voxel_snapshots: int = 0
    gt_objects: object = None
    gt_voxels: object = None
    timing: dict[str, list[float]] = field(default_factory=dict)  # stage -> seconds per frame
    frames: list[int] = field(default_factory=list)              # log times of the frames (colour images)
    topics: set[str] = field(default_factory=set)

    def pose_topic(self) -> str | None:
        return next((t for t in POSE_TOPICS if self.poses.get(t)), None)

    def add(self, topic: str, t: int, msg) -> None:
        """One decoded message of an evaluable channel (`wanted`); others are ignored. `view`
        feeds its own pass through this too, so it needs no second read of the log."""
        if topic == GT_BOXES:
            self.gt_boxes[t] = _gt_boxes(msg)
        elif topic == DETECTIONS:
            self.detections[t] = _detection_boxes(msg)
        elif topic == CLASSIFIED:
            self.classified[t] = _detection_boxes(msg)
        elif topic == BOX_MATERIALS:
            self.material_classes = list(msg.classes)
            self.materials[t] = {x.detection_id: (x.label, np.asarray(x.probabilities, float)) for x in msg.materials}
        elif topic in POSE_TOPICS or topic == GT_POSE:
            self.poses.setdefault(topic, {})[t] = pose_matrix(msg.pose.position, msg.pose.orientation)
        elif topic == SLAM_STATE:
            self.states[t] = int(msg.state)
        elif topic == OBJECTS:
            _note_seen(self, self.objects, msg, t)
            self.objects = msg
        elif topic == MAP_VOXELS:
            self.voxel_snapshots += 1
            if msg.final or self.voxels is None or not self.voxels.final:
                self.voxels = msg
        elif topic == GT_OBJECTS:
            self.gt_objects = msg
        elif topic == GT_VOXELS:
            self.gt_voxels = msg
        elif topic.startswith("/matlens/") and topic.endswith(TIMING_SUFFIX):
            self.timing.setdefault(msg.stage, []).append(float(msg.seconds))


def _detection_boxes(msg) -> Boxes:
    """Each box with its best class (an `unknown` hypothesis gives way to the class it was unsure
    of: scoring ranks by score, the cut is the reader's) and that class's score."""
    ids, xyxy, classes, scores, unsure = [], [], [], [], []
    for d in msg.detections:
        ids.append(d.id)
        unsure.append(bool(d.results) and d.results[0].hypothesis.class_id == UNKNOWN)
        xyxy.append(box_corners(d.bbox))
        known = [r for r in d.results if r.hypothesis.class_id != UNKNOWN] or list(d.results)
        best = max(known, key=lambda r: r.hypothesis.score) if known else None
        classes.append(best.hypothesis.class_id if best else "")
        scores.append(best.hypothesis.score if best else 0.0)
    return Boxes(ids, np.array(xyxy, float).reshape(-1, 4), classes, np.array(scores, float),
                 unsure=np.array(unsure, bool))


def _gt_boxes(msg) -> Boxes:
    b = msg.boxes
    return Boxes([x.id for x in b], np.array([box_corners(x.bbox) for x in b], float).reshape(-1, 4),
                 [x.class_id for x in b], np.ones(len(b)), [x.material for x in b],
                 np.array([x.visible_fraction for x in b], float))


def _note_seen(log: RunLog, before, now, t: int) -> None:
    """An object is seen at t when it first appears or its observation count grows."""
    counts = {o.id: o.observations for o in before.objects} if before is not None else {}
    for o in now.objects:
        if o.id not in counts or o.observations > counts[o.id]:
            first = log.object_seen.get(o.id, (t, t))[0]
            log.object_seen[o.id] = (first, t)


def read_run(session: Session, run: str | None, colour_topic: str = COLOR) -> RunLog:
    """The evaluable channels of session.mcap plus the sidecars of `run` (None: the session alone)."""
    files = session.log(run)
    return read_files(files, colour_topic)


def read_files(files: list[Path], colour_topic: str = COLOR) -> RunLog:
    log = RunLog()
    reader = LogReader(files)
    colour = set(image_transports(colour_topic))  # raw or compressed: one of them is in the log
    # colour frames give the frame list without decoding a pixel
    for m in reader.messages():
        log.topics.add(m.topic)
        if m.topic in colour:
            log.frames.append(m.log_time)
            continue
        if not wanted(m.topic):
            continue
        log.add(m.topic, m.log_time, m.decode(reader.registry))
    return log


def wanted(topic: str) -> bool:
    return topic in (GT_BOXES, DETECTIONS, CLASSIFIED, BOX_MATERIALS, GT_POSE, SLAM_STATE, OBJECTS, MAP_VOXELS, GT_OBJECTS, GT_VOXELS) \
        or topic in POSE_TOPICS or (topic.startswith("/matlens/") and topic.endswith(TIMING_SUFFIX))


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of `a` (n x 4 corners) with every box of `b` (m x 4)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def greedy_match(iou: np.ndarray, threshold: float, order: np.ndarray | None = None,
                 allowed: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Rows taken in `order` (e.g. by score), each to its best free column with IoU >= threshold."""
    pairs, taken = [], np.zeros(iou.shape[1], bool)
    for i in (order if order is not None else range(iou.shape[0])):
        row = np.where(taken | (iou[i] < threshold), -1.0, iou[i])
        if allowed is not None:
            row = np.where(allowed[i], row, -1.0)
        j = int(np.argmax(row)) if row.size else -1
        if j >= 0 and row[j] >= threshold:
            taken[j] = True
            pairs.append((int(i), j))
    return pairs
