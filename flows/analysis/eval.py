"""`matlens eval SESSION RUN`: a run against the session's ground truth, as the thesis's tables.

Sections (each skipped with a note when the session lacks its ground truth or the run lacks
the channel, never reported as zero):

- detection: per object class the ground-truth boxes, detections, TP, FP, precision, recall,
  AP@0.5 (all-point interpolated, VOC 2010+) and the mean IoU of true positives. A ground-truth
  box counts when it is at least MIN_VISIBLE visible and MIN_SIZE pixels on both sides (the
  oracle stage's defaults); a detection that only matches a box too occluded or small to count
  is neither TP nor FP. A detector whose classes are not the ground truth's (the depth
  backend says `object`) is evaluated class-agnostically: the rows then give each ground-truth
  class's recall, and precision and AP are reported for all classes together.
  With /matlens/detections/classified (the material stage's class head) the classified copy is
  scored (its classes, scores = detection score x class probability); `detection.boxes` keeps
  the boxes' own class-agnostic figures.
- classes: the top class of every detection matched to a countable ground-truth box (IoU >=
  0.5, whatever the class), right or not, the `unknown` share, per class and the confusions.
- rooms: the thesis's table 4.8 per object class (detections, material prediction (the
  majority material of its matched detections), IoU, AP@0.5, TP, FP) and the room's mean IoU
  and mAP over the classes (table 4.17's line).
- material: the label of each detection matched as for classes against its object's material; per
  object the majority label over its frames (the thesis's "material prediction" column);
  per-material accuracy over objects and the confusion matrix (rows truth, columns predicted).
- poses: ATE and RPE of the run's trajectory against /groundtruth/pose (flows/trajectory.py).
- map: voxel label accuracy and per-object 3D IoU (flows/mapmetrics.py), in the ground-truth
  frame: SLAM poses live in their own map frame, so the map is first moved by the SE(3) that
  aligns what the run's cameras saw to the ground truth's (their positions and the points 2 m
  along their axes: trajectory.view_alignment; the identity for pass-through poses).
- timing: per stage ms/frame from the runner's timing channels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from matlens.schemas.topics import GT_POSE, MATERIALS, OTHER, TrackingState

from matlens.flows.errors import ReportError
from matlens.flows.analysis import trajectory
from matlens.flows.analysis.runlog import RunLog, greedy_match, iou_matrix, read_run
from matlens.flows.log.session import Session

IOU = 0.5
MIN_VISIBLE = 0.5
MIN_SIZE = 32.0
LABELS = list(MATERIALS) + [OTHER]


def counts(gt) -> np.ndarray:
    """Which ground-truth boxes of a frame are evaluable."""
    wh = gt.xyxy[:, 2:] - gt.xyxy[:, :2]
    return (gt.visible >= MIN_VISIBLE) & (wh.min(axis=1) >= MIN_SIZE) if len(gt.ids) else np.zeros(0, bool)


def average_precision(scores: list[float], tp: list[bool], n_gt: int) -> float:
    """Area under the precision envelope over recall (all-point interpolation)."""
    if n_gt == 0:
        return float("nan")
    if not scores:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    hits = np.asarray(tp, float)[order]
    ctp, cfp = np.cumsum(hits), np.cumsum(1 - hits)
    recall = np.concatenate([[0], ctp / n_gt, [ctp[-1] / n_gt]])
    precision = np.concatenate([[1], ctp / np.maximum(ctp + cfp, 1e-9), [0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall) * precision[1:]))


def eval_detection(log: RunLog, detections: dict | None = None) -> tuple[dict, dict]:
    """Detection table and the TP matches (frame -> [(det index, gt index, iou)]) of `detections`
    (default the run's /matlens/detections)."""
    detections = log.detections if detections is None else detections
    det_classes = {c for b in detections.values() for c in b.classes}
    gt_classes = {c for b in log.gt_boxes.values() for c in b.classes}
    agnostic = not (det_classes & gt_classes)
    rows: dict[str, dict] = {}
    ranked: dict[str, tuple[list, list]] = {}
    matches: dict[int, list] = {}

    def row(cls):
        return rows.setdefault(cls, {"gt": 0, "detections": 0, "tp": 0, "fp": 0, "ious": []})

    for t, gt in log.gt_boxes.items():
        det = detections.get(t)
        if det is None:  # a frame the detector skipped (detect.every, keyframes only) is not scored
            continue
        ok = counts(gt)
        for cls, good in zip(gt.classes, ok):
            if good:
                row(cls)["gt"] += 1
        iou = iou_matrix(det.xyxy, gt.xyxy)
        order = np.argsort(-det.scores, kind="stable")
        same = None if agnostic else np.array([[d == g for g in gt.classes] for d in det.classes],
                                              bool).reshape(iou.shape)
        good_only = np.broadcast_to(ok, iou.shape)
        pairs = greedy_match(iou, IOU, order, good_only if same is None else (same & good_only))
        hit = {i: j for i, j in pairs}
        matches[t] = [(i, j, float(iou[i, j])) for i, j in pairs]
        for i in order:
            key = "object" if agnostic else det.classes[i]
            if i in hit:
                tp = True
            elif (iou[i] >= IOU).any() and not (iou[i][ok] >= IOU).any():
                continue  # only overlaps boxes too occluded or small to count
            else:
                tp = False
            s, flags = ranked.setdefault(key, ([], []))
            s.append(float(det.scores[i]))
            flags.append(tp)
            if not agnostic:
                row(key)["detections"] += 1
                row(key)["fp"] += not tp
            if tp:  # a true positive counts for its ground-truth class (the same class unless agnostic)
                r = row(gt.classes[hit[i]])
                r["tp"] += 1
                r["ious"].append(float(iou[i, hit[i]]))
    table = {}
    for cls in sorted(rows):
        r = rows[cls]
        entry = {"gt": r["gt"], "tp": r["tp"], "recall": r["tp"] / r["gt"] if r["gt"] else None,
                 "mean_iou": float(np.mean(r["ious"])) if r["ious"] else None}
        if not agnostic:
            s, f = ranked.get(cls, ([], []))
            entry.update(detections=r["detections"], fp=r["fp"],
                         precision=r["tp"] / r["detections"] if r["detections"] else None,
                         ap50=_nan_none(average_precision(s, f, r["gt"])))
        table[cls] = entry
    s_all = [s for s, _ in ranked.values() for s in s]
    f_all = [f for _, f in ranked.values() for f in f]
    n_gt = sum(r["gt"] for r in rows.values())
    tp_all = int(sum(f_all))
    ious = [x for r in rows.values() for x in r["ious"]]
    total = {"gt": n_gt, "detections": len(f_all), "tp": tp_all, "fp": len(f_all) - tp_all,
             "precision": tp_all / len(f_all) if f_all else None, "recall": tp_all / n_gt if n_gt else None,
             "ap50": _nan_none(average_precision(s_all, f_all, n_gt)), "mean_iou": float(np.mean(ious)) if ious else None}
    if not agnostic:
        aps = [v["ap50"] for v in table.values() if v.get("ap50") is not None]
        total["map50"] = float(np.mean(aps)) if aps else None
    result = {"class_agnostic": agnostic, "iou_threshold": IOU, "frames": len(detections),
              "classes": table, "all": total}
    return result, matches


def agnostic_matches(log: RunLog, detections: dict) -> dict:
    """frame -> [(det index, gt index, iou)]: each detection, by score, to its best free countable
    ground-truth box at IoU >= 0.5, whatever either's class (what materials and classes are scored on)."""
    out = {}
    for t, gt in log.gt_boxes.items():
        det = detections.get(t)
        if det is None:
            continue
        iou = iou_matrix(det.xyxy, gt.xyxy)
        pairs = greedy_match(iou, IOU, np.argsort(-det.scores, kind="stable"), np.broadcast_to(counts(gt), iou.shape))
        out[t] = [(i, j, float(iou[i, j])) for i, j in pairs]
    return out


def eval_classes(log: RunLog, detections: dict, matches: dict) -> dict:
    """The object class of every detection matched to a ground-truth box (`agnostic_matches`):
    the top class right, the `unknown` share, per ground-truth class, and the confusions."""
    rows: dict[str, dict] = {}
    confusions: dict[str, int] = {}
    right = unsure = total = 0
    for t, pairs in matches.items():
        det, gt = detections[t], log.gt_boxes[t]
        for i, j, _ in pairs:
            truth, got = gt.classes[j], det.classes[i]
            r = rows.setdefault(truth, {"boxes": 0, "right": 0, "unknown": 0})
            r["boxes"] += 1
            r["right"] += got == truth
            is_unsure = det.unsure is not None and bool(det.unsure[i])
            r["unknown"] += is_unsure
            total += 1
            right += got == truth
            unsure += is_unsure
            if got != truth:
                key = f"{truth} -> {got}"
                confusions[key] = confusions.get(key, 0) + 1
    if not total:
        return {"skipped": "no detection matched a ground-truth box"}
    per_class = {c: {**r, "accuracy": r["right"] / r["boxes"]} for c, r in sorted(rows.items())}
    return {"boxes": total, "top_class_accuracy": right / total, "unknown_share": unsure / total,
            "per_class": per_class, "confusions": dict(sorted(confusions.items(), key=lambda kv: -kv[1])[:15])}


def thesis_table(detection: dict, material: dict) -> dict:
    """Table 4.8's columns per object class (detections, material prediction, IoU, AP@0.5, TP,
    FP) and the room's mean IoU and mAP over the classes (table 4.17's columns)."""
    if "skipped" in detection or detection["class_agnostic"]:
        return {"skipped": "the detections carry no object classes (a class-agnostic detector without a class head)"}
    predicted = material.get("per_object_class", {}) if "skipped" not in material else {}
    rows = {}
    for cls, v in detection["classes"].items():
        if not v["gt"]:
            continue  # a class only the detector names (a false class) has no row of its own
        rows[cls] = {"detections": v["detections"], "material": predicted.get(cls, {}).get("predicted"),
                     "iou": v["mean_iou"], "ap50": v["ap50"], "tp": v["tp"], "fp": v["fp"]}
    ious = [r["iou"] for r in rows.values() if r["iou"] is not None]
    aps = [r["ap50"] for r in rows.values() if r["ap50"] is not None]
    return {"rows": rows, "mean_iou": float(np.mean(ious)) if ious else None, "map50": float(np.mean(aps)) if aps else None}


# Table 4.17 of the thesis: its rooms (YOLOv5 + ORB-SLAM2), IoU and mAP ("accuracy") per room.
THESIS_ROOMS = {"conference": (0.806, 0.64), "kitchen": (0.804, 0.651), "office": (0.783, 0.643),
                "experiments": (0.809, 0.631), "swarm": (0.801, 0.645)}


def eval_material(log: RunLog, matches: dict, detections: dict | None = None) -> dict:
    detections = log.detections if detections is None else detections
    per_object: dict[str, dict] = {}
    right = total = 0
    for t, pairs in matches.items():
        mats = log.materials.get(t)
        if mats is None:
            continue
        det, gt = detections[t], log.gt_boxes[t]
        for i, j, _ in pairs:
            got = mats.get(det.ids[i])
            if got is None:
                continue
            truth, label = gt.materials[j], got[0]
            o = per_object.setdefault(gt.ids[j], {"id": gt.ids[j], "class": gt.classes[j], "material": truth,
                                                  "votes": {}, "frames": 0})
            o["votes"][label] = o["votes"].get(label, 0) + 1
            o["frames"] += 1
            total += 1
            right += label == truth
    if total == 0:
        return {"skipped": "no matched detection has a material"}
    confusion = np.zeros((len(LABELS), len(LABELS)), int)
    objects = []
    for o in sorted(per_object.values(), key=lambda o: o["id"]):
        predicted = max(sorted(o["votes"]), key=lambda k: o["votes"][k])
        objects.append({"id": o["id"], "class": o["class"], "material": o["material"], "predicted": predicted,
                        "frames": o["frames"], "agreement": o["votes"][predicted] / o["frames"],
                        "correct": predicted == o["material"]})
        if o["material"] in LABELS and predicted in LABELS:
            confusion[LABELS.index(o["material"]), LABELS.index(predicted)] += 1
    per_class = {}
    for m in LABELS:
        mine = [o for o in objects if o["material"] == m]
        if mine:
            per_class[m] = {"objects": len(mine), "accuracy": sum(o["correct"] for o in mine) / len(mine)}
    per_object_class: dict[str, dict] = {}  # the thesis's "material prediction" of an object class
    for o in per_object.values():
        votes = per_object_class.setdefault(o["class"], {"votes": {}})["votes"]
        for label, n in o["votes"].items():
            votes[label] = votes.get(label, 0) + n
    for v in per_object_class.values():
        v["predicted"] = max(sorted(v["votes"]), key=lambda k: v["votes"][k])
    return {"detections": total, "detection_accuracy": right / total,
            "object_accuracy": sum(o["correct"] for o in objects) / len(objects),
            "per_class": per_class, "per_object_class": dict(sorted(per_object_class.items())), "objects": objects,
            "confusion": {"labels": LABELS, "matrix": confusion.tolist()}}


def eval_poses(log: RunLog) -> tuple[dict, np.ndarray | None]:
    """ATE/RPE of the run's poses and the 4x4 that moves the run's map frame onto the ground truth."""
    topic = log.pose_topic()
    gt = log.poses.get(GT_POSE)
    if not gt:
        return {"skipped": "the session has no /groundtruth/pose"}, None
    if topic is None:
        return {"skipped": "the run has no poses (run the slam stage)"}, None
    est = log.poses[topic]
    result = {"topic": topic, "frames": len(log.frames) or len(gt), "posed": len(est),
              "posed_fraction": len(est) / max(len(log.frames) or len(gt), 1)}
    if log.states:
        result["lost_frames"] = int(np.sum(np.array(list(log.states.values())) == TrackingState.LOST))
    stats, alignment, _ = pose_errors(est, gt)
    result.update(stats)
    return result, alignment


def pose_errors(est: dict[int, np.ndarray], ref: dict[int, np.ndarray]) -> tuple[dict, np.ndarray | None, tuple]:
    """ATE (SE(3)-aligned, straight drives included) and RPE over 1 frame and 1 s of `est`
    against `ref`, both keyed by log time (every channel carries its frame's log time, so
    frames pair exactly); the 4x4 that moves `est`'s frame, and the map made in it, onto `ref`'s
    (trajectory.view_alignment: by what the cameras saw, where the ATE aligns the positions
    only); the per-frame deviation after the ATE's alignment (log times, metres). The same
    functions the tests check against evo."""
    common = sorted(set(est) & set(ref))
    if len(common) < 3:
        return {"skipped": f"only {len(common)} frames have both poses"}, None, ([], [])
    stamps = np.array(common, dtype=np.float64) / 1e9
    E = np.stack([est[t] for t in common])
    Q = np.stack([ref[t] for t in common])
    r = trajectory.ate_errors(stamps, Q, stamps, E, max_diff=1e-4)
    dev = r.errors
    out = {"ate_m": {**trajectory.error_stats(dev), "pairs": len(dev), "scale": 1.0},
           "rpe_frame": trajectory.rpe(stamps, Q, stamps, E, delta=1, max_diff=1e-4)}
    if stamps[-1] - stamps[0] > 1.0:
        out["rpe_1s"] = trajectory.rpe(stamps, Q, stamps, E, delta=1.0, delta_unit="s", max_diff=1e-4)
    worst = int(np.argmax(dev))
    out["max_deviation"] = {"m": float(dev[worst]), "log_time": int(common[worst]),
                            "s": float((common[worst] - common[0]) / 1e9)}
    return out, trajectory.view_alignment(E, Q), (common, dev.tolist())


def eval_map(log: RunLog, alignment: np.ndarray | None, plots: dict | None = None) -> dict:
    if log.gt_voxels is None or log.gt_objects is None:
        return {"skipped": "the session lacks /groundtruth/voxels or /groundtruth/objects"}
    if log.voxels is None:
        return {"skipped": "the run has no /matlens/map/voxels (run the map stage)"}
    from matlens.flows.analysis import mapmetrics

    T = np.eye(4) if alignment is None else alignment
    report = mapmetrics.evaluate(log.voxels, log.objects, log.gt_voxels, log.gt_objects, T)
    if plots is not None:  # the top view of where the labelled voxels landed
        plots["labels"] = map_fates(log, alignment, report["objects"])
    return report


def map_fates(log: RunLog, alignment: np.ndarray | None, objects: list | None = None):
    """Where each labelled voxel of the final map landed (mapmetrics.label_fates): cell centres in
    the ground truth's frame (m), fate (index into FATES), cell size; None without ground truth
    or map. `objects` (eval's per-object rows) saves matching the objects again. Drawn by eval's
    top view and by `view` under /groundtruth."""
    if log.gt_voxels is None or log.gt_objects is None or log.voxels is None:
        return None
    from matlens.flows.analysis import mapmetrics

    T = np.eye(4) if alignment is None else alignment
    if objects is None:
        objects = mapmetrics.object_scores(log.voxels, log.objects, log.gt_voxels, log.gt_objects, T)["objects"]
    partner = {o["id"]: o["matched"] for o in objects if o["matched"]}
    cells, fate, _ = mapmetrics.label_fates(log.voxels, log.gt_voxels, partner, T)
    size = float(log.gt_voxels.voxel_size)
    return (cells + 0.5) * size, fate, size


def eval_timing(log: RunLog) -> dict:
    return {stage: timing_row(s) for stage, s in sorted(log.timing.items())}


def timing_row(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"frames": int(ms.size), "ms_mean": float(ms.mean()), "ms_p50": float(np.percentile(ms, 50)),
            "ms_p95": float(np.percentile(ms, 95))}


def evaluate(session_path: str | Path, run: str, plots: dict | None = None) -> dict:
    """The report; `plots`, when given, receives what the Markdown plots need (trajectories)."""
    session = Session.open(session_path)
    if run not in session.runs():
        raise ReportError(f"session {session.name} has no run {run!r} (runs: {', '.join(session.runs()) or 'none yet'}).")
    log = read_run(session, run)
    report: dict = {"session": session.name, "run": run, "frames": len(log.frames)}
    if not log.gt_boxes:
        report["detection"] = {"skipped": "the session has no /groundtruth/boxes"}
        report["material"] = {"skipped": "the session has no /groundtruth/boxes"}
    elif not log.detections:
        report["detection"] = {"skipped": "the run has no /matlens/detections (run the detect stage)"}
        report["material"] = {"skipped": "the run has no /matlens/detections"}
    else:
        boxes = log.classified or log.detections  # the classified copy carries the object classes
        report["detection"], _ = eval_detection(log, boxes)
        if log.classified:  # the boxes alone, whatever their class, as before classes existed
            report["detection"]["boxes"] = eval_detection(log, log.detections)[0]["all"]
        matches = agnostic_matches(log, log.detections)  # by detection score: the classified copy has the same order
        report["material"] = eval_material(log, matches, boxes) if log.materials else \
            {"skipped": "the run has no /matlens/materials (run the material stage)"}
        report["classes"] = {"skipped": "the detections carry no object classes (a class-agnostic detector without "
                                        "a class head)"} if report["detection"]["class_agnostic"] \
            else eval_classes(log, boxes, matches)
        report["rooms"] = thesis_table(report["detection"], report["material"])
    for key in ("classes", "rooms"):
        report.setdefault(key, {"skipped": report["detection"].get("skipped", "no detections")})
    report["poses"], alignment = eval_poses(log)
    if plots is not None and alignment is not None:
        est, gt = log.poses[log.pose_topic()], log.poses[GT_POSE]
        plots["trajectory"] = aligned_paths(gt, est, alignment)
    report["map"] = eval_map(log, alignment, plots)
    report["timing"] = eval_timing(log)
    return report


def aligned_paths(ref: dict, est: dict, alignment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the reference and of the aligned estimate, each in log-time order."""
    r = np.array([ref[t][:3, 3] for t in sorted(ref)])
    e = np.array([(alignment @ est[t])[:3, 3] for t in sorted(est)])
    return r, e


def _nan_none(x: float) -> float | None:
    return None if x is None or np.isnan(x) else float(x)
