"""Hand-labelled real RGB-D frames (`labels.json`, tests/data/real/README.md) and `matlens eval detect DIR`.

`read_labelled_set` is the one reader of the format, for every command that scores a model on
real frames. Depth is converted to what every stage sees on the wire: uint16 millimetres
aligned to colour, 0 = no return.

`eval_detect` runs a flow's detect stage on each frame, fed the same decoded messages the
runner would give it (an image, a depth image and the colour camera info, built with
schemas.messages), and scores each labelled box by the best IoU of any detection. The labels
are not exhaustive (objects of unclear material were skipped), so there is no precision:
detections per frame stand in for the false-positive side.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from matlens.schemas import messages
from matlens.schemas.topics import MATERIALS, OPTICAL, OTHER
from matlens.stages.base import Frame, StageError
from matlens.stages.geometry import box_corners

from matlens.flows.analysis.runlog import iou_matrix
from matlens.flows.errors import ReportError

LABELS_FILE = "labels.json"


@dataclass
class LabelledBox:
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 in colour pixels, x1 and y1 exclusive
    material: str
    cls: str


@dataclass
class LabelledFrame:
    name: str                                   # the colour file, relative to the labels file
    rgb: np.ndarray                             # H x W x 3 uint8, RGB
    depth_mm: np.ndarray                        # H x W uint16 millimetres, aligned to colour
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy of the colour camera
    boxes: list[LabelledBox] = field(default_factory=list)


@dataclass
class LabelledSet:
    root: Path
    frames: list[LabelledFrame]

    def __len__(self) -> int:
        return sum(len(f.boxes) for f in self.frames)


def read_labelled_set(root: str | Path) -> LabelledSet:
    """The frames and boxes of DIR/labels.json; any fault is one ReportError naming the file."""
    root = Path(root)
    path = root / LABELS_FILE if root.is_dir() else root
    root = path.parent
    try:
        doc = json.loads(path.read_text())
    except OSError:
        raise ReportError(f"{path} cannot be read; give a folder holding a {LABELS_FILE}.") from None
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path} is not JSON ({exc.msg} at line {exc.lineno}); fix the file.") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise ReportError(f"{path} has no \"frames\" list; see tests/data/real/README.md for the format.")
    frames = []
    for k, f in enumerate(doc["frames"]):
        where = f"{path} frame {k}"
        try:
            fx, fy, cx, cy = (float(v) for v in f.get("intrinsics", doc.get("intrinsics")))
            units = float(f.get("depth_units_per_metre", doc.get("depth_units_per_metre")))
            colour, depth = root / f["color"], root / f["depth"]
            boxes = [LabelledBox(tuple(float(v) for v in b["box"]), str(b["material"]), str(b.get("class", "")))
                     for b in f["boxes"]]
        except (KeyError, TypeError, ValueError):
            raise ReportError(f"{where} lacks color, depth, boxes, intrinsics [fx, fy, cx, cy] or "
                              "depth_units_per_metre, or has one of the wrong kind.") from None
        bgr = cv2.imread(str(colour), cv2.IMREAD_COLOR)
        raw = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
        if bgr is None or raw is None or raw.dtype != np.uint16 or raw.shape != bgr.shape[:2]:
            raise ReportError(f"{where}: {colour} or {depth} is missing, or not a colour image with a 16-bit "
                              "depth PNG of its size.")
        for b in boxes:
            x0, y0, x1, y1 = b.box
            if b.material not in MATERIALS + (OTHER,) or not (x1 > x0 and y1 > y0):
                raise ReportError(f"{where}: box {list(b.box)} ({b.material}) is empty or its material is not one of "
                                  f"{', '.join(MATERIALS + (OTHER,))}.")
        mm = np.round(raw.astype(np.float64) * (1000.0 / units)).clip(0, 65535).astype(np.uint16)
        frames.append(LabelledFrame(str(f["color"]), np.ascontiguousarray(bgr[..., ::-1]), mm, (fx, fy, cx, cy), boxes))
    return LabelledSet(root, frames)


# ---- eval detect ------------------------------------------------------------------------

def detect_stage(flow_ref: str = "default", overrides: list[str] = ()):
    """The flow's detect stage, set up as the runner sets it up (files read, models built),
    every frame detected (a labelled frame is not part of a sequence: no `every`, no keyframes)."""
    from matlens.flows.pipeline.flowdef import load_flow
    from matlens.flows.pipeline.runner import file_digests, load_files
    from matlens.stages.base import stage_class

    flow = load_flow(flow_ref, list(overrides))
    specs = [s for s in flow.stages if s.stage.name == "detect"]  # the built-in one, or a module:Class of that name
    if not specs:
        raise ReportError(f"flow {flow.name} has no detect stage; give a flow with one (e.g. --flow default).")
    spec = specs[0]
    file_digests(spec)  # a missing model file is one sentence before any work
    params = {**spec.params, "every": 1, "keyframes": False}
    stage = stage_class(spec.uses)(**params)
    load_files(stage)
    try:
        stage.setup()
    except StageError as exc:
        raise ReportError(f"flow {flow.name}: {exc}.") from None
    return spec.name, stage


def frame_messages(stage, frame: LabelledFrame) -> Frame:
    """The decoded messages a detect stage reads, as a session would hold them for this frame."""
    c = stage.config
    hdr = messages.header(0, OPTICAL)
    h, w = frame.depth_mm.shape
    return Frame(0, {c["rgb_topic"]: messages.image(hdr, frame.rgb, "rgb8"),
                     c["depth_topic"]: messages.image(hdr, frame.depth_mm, "16UC1"),
                     c["info_topic"]: messages.camera_info(hdr, w, h, *frame.intrinsics)})


def eval_detect(root: str | Path, flow_ref: str = "default", overrides: list[str] = ()) -> dict:
    """Per labelled box the best IoU of any detection; recall at IoU 0.5 and 0.3; detections per frame."""
    from matlens.schemas.topics import DETECTIONS

    labelled = read_labelled_set(root)
    name, stage = detect_stage(flow_ref, overrides)
    per_box, counts, seconds = [], [], []
    for f in labelled.frames:
        t0 = time.perf_counter()
        try:
            outs = stage.process(frame_messages(stage, f))
        except StageError as exc:
            raise ReportError(f"detect on {f.name}: {exc}.") from None
        seconds.append(time.perf_counter() - t0)
        dets = [d for o in outs if o.topic == DETECTIONS for d in o.msg.detections]
        found = np.array([box_corners(d.bbox) for d in dets], float).reshape(-1, 4)
        counts.append(len(found))
        truth = np.array([b.box for b in f.boxes], float).reshape(-1, 4)
        iou = iou_matrix(truth, found)
        for k, b in enumerate(f.boxes):
            best = int(np.argmax(iou[k])) if len(found) else -1
            per_box.append({"frame": f.name, "class": b.cls, "material": b.material, "box": list(b.box),
                            "best_iou": float(iou[k, best]) if best >= 0 else 0.0,
                            "best_box": [round(float(v), 2) for v in found[best]] if best >= 0 else None})
    ious = np.array([b["best_iou"] for b in per_box])
    return {"set": str(labelled.root), "flow": flow_ref, "stage": name, "params": dict(stage.config),
            "frames": len(labelled.frames), "boxes": len(per_box),
            "recall50": float(np.mean(ious >= 0.5)), "recall30": float(np.mean(ious >= 0.3)),
            "mean_best_iou": float(ious.mean()), "per_frame": float(np.mean(counts)),
            "detections": counts, "ms_per_frame": 1000 * float(np.mean(seconds)), "per_box": per_box}


def format_detect(report: dict, markdown: bool = False) -> str:
    """Per-box table, then the totals."""
    lines = [f"detection on {report['set']} ({report['frames']} frames, {report['boxes']} labelled boxes), "
             f"flow {report['flow']} stage {report['stage']}", ""]
    w = max(len(b["frame"]) for b in report["per_box"])
    lines.append(f"{'frame':<{w}}  {'class':<14} {'material':<10} {'box':<22} {'best IoU':>8}")
    for b in report["per_box"]:
        box = ",".join(f"{v:.0f}" for v in b["box"])
        lines.append(f"{b['frame']:<{w}}  {b['class']:<14} {b['material']:<10} {box:<22} {b['best_iou']:>8.2f}")
    lines += ["", f"recall at IoU 0.5  {report['recall50']:.3f}",
              f"recall at IoU 0.3  {report['recall30']:.3f}",
              f"mean best IoU      {report['mean_best_iou']:.3f}",
              f"detections/frame   {report['per_frame']:.1f}  ({', '.join(map(str, report['detections']))})",
              f"ms/frame           {report['ms_per_frame']:.0f}"]
    text = "\n".join(lines) + "\n"
    return f"```\n{text}```\n" if markdown else text
