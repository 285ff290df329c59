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
- material: the label of each true-positive detection against its object's material; per
  object the majority label over its frames (the thesis's "material prediction" column);
  per-material accuracy over objects and the confusion matrix (rows truth, columns predicted).
- poses: ATE and RPE of the run's trajectory against /groundtruth/pose (flows/trajectory.py).
- map: voxel label accuracy and per-object 3D IoU (flows/mapmetrics.py), in the ground-truth
  frame: SLAM poses live in their own map frame, so the map is first moved by the SE(3) that
  aligns the run's trajectory to the ground truth (the identity for pass-through poses).
- timing: per stage ms/frame from the runner's timing channels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from matlens.schemas.topics import MATERIALS, OTHER, TrackingState

from matlens.flows.errors import ReportError
from matlens.flows.analysis.runlog import GT_POSE, RunLog, greedy_match, iou_matrix, read_run
from matlens.flows.log.session import Session, check_output, write_atomic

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


def eval_detection(log: RunLog) -> tuple[dict, dict]:
    """Detection table and the TP matches (frame -> [(det index, gt index, iou)]) for materials."""
    det_classes = {c for b in log.detections.values() for c in b.classes}
    gt_classes = {c for b in log.gt_boxes.values() for c in b.classes}
    agnostic = not (det_classes & gt_classes)
    rows: dict[str, dict] = {}
    ranked: dict[str, tuple[list, list]] = {}
    matches: dict[int, list] = {}

    def row(cls):
        return rows.setdefault(cls, {"gt": 0, "detections": 0, "tp": 0, "fp": 0, "ious": []})

    for t, gt in log.gt_boxes.items():
        det = log.detections.get(t)
        if det is None:  # a frame the detector skipped (detect.every, keyframes only) is not scored
            continue
        ok = counts(gt)
        for cls, good in zip(gt.classes, ok):
            if good:
                row(cls)["gt"] += 1
        iou = iou_matrix(det.xyxy, gt.xyxy)
        order = np.argsort(-det.scores, kind="stable")
        same = None if agnostic else np.array([[d == g for g in gt.classes] for d in det.classes]).reshape(iou.shape)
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
    result = {"class_agnostic": agnostic, "iou_threshold": IOU, "frames": len(log.detections),
              "classes": table, "all": total}
    return result, matches


def eval_material(log: RunLog, matches: dict) -> dict:
    per_object: dict[str, dict] = {}
    right = total = 0
    for t, pairs in matches.items():
        mats = log.materials.get(t)
        if mats is None:
            continue
        det, gt = log.detections[t], log.gt_boxes[t]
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
    return {"detections": total, "detection_accuracy": right / total,
            "object_accuracy": sum(o["correct"] for o in objects) / len(objects),
            "per_class": per_class, "objects": objects,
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
    """ATE (SE(3)-aligned) and RPE over 1 frame and 1 s of `est` against `ref`, both keyed by log
    time (every channel carries its frame's log time, so frames pair exactly); the 4x4 that
    moves `est`'s frame onto `ref`'s; the per-frame deviation after alignment (times, metres)."""
    from matlens.flows.analysis import trajectory

    common = sorted(set(est) & set(ref))
    if len(common) < 3:
        return {"skipped": f"only {len(common)} frames have both poses"}, None, ([], [])
    stamps = np.array(common, dtype=np.float64) / 1e9
    E = np.stack([est[t] for t in common])
    Q = np.stack([ref[t] for t in common])
    alignment = rigid_alignment(E, Q)
    dev = np.linalg.norm((alignment @ E)[:, :3, 3] - Q[:, :3, 3], axis=1)  # ATE: the map's alignment
    out = {"ate_m": {**trajectory.error_stats(dev), "pairs": len(dev), "scale": 1.0},
           "rpe_frame": trajectory.rpe(stamps, Q, stamps, E, delta=1, max_diff=1e-4)}
    if stamps[-1] - stamps[0] > 1.0:
        out["rpe_1s"] = trajectory.rpe(stamps, Q, stamps, E, delta=1.0, delta_unit="s", max_diff=1e-4)
    worst = int(np.argmax(dev))
    out["max_deviation"] = {"m": float(dev[worst]), "log_time": int(common[worst]),
                            "s": float((common[worst] - common[0]) / 1e9)}
    return out, alignment, (common, dev.tolist())


def rigid_alignment(E: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The 4x4 moving poses E onto Q: Umeyama on the positions, unless they barely span a
    plane's worth of directions (a straight drive, a rover turning on the spot), where the
    rotation about the line is undetermined by positions; it then comes from the orientations
    (the rotation nearest to the mean of Q_i E_i^T) and the translation from the centroids."""
    from matlens.flows.analysis import trajectory

    P = E[:, :3, 3] - E[:, :3, 3].mean(0)
    spread = np.linalg.svd(P, compute_uv=False)
    T = np.eye(4)
    if spread[1] > 1e-2 * max(spread[0], 1e-9) and spread[0] > 1e-3:
        T[:3, :3], T[:3, 3], _ = trajectory.umeyama(E[:, :3, 3], Q[:, :3, 3])
        return T
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", Q[:, :3, :3], E[:, :3, :3]))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T[:3, :3], T[:3, 3] = R, Q[:, :3, 3].mean(0) - R @ E[:, :3, 3].mean(0)
    return T


def eval_map(log: RunLog, alignment: np.ndarray | None) -> dict:
    if log.gt_voxels is None or log.gt_objects is None:
        return {"skipped": "the session lacks /groundtruth/voxels or /groundtruth/objects"}
    if log.voxels is None:
        return {"skipped": "the run has no /matlens/map/voxels (run the map stage)"}
    from matlens.flows.analysis import mapmetrics

    return mapmetrics.evaluate(log.voxels, log.objects, log.gt_voxels, log.gt_objects,
                               np.eye(4) if alignment is None else alignment)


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
        report["detection"], matches = eval_detection(log)
        report["material"] = eval_material(log, matches) if log.materials else \
            {"skipped": "the run has no /matlens/materials (run the material stage)"}
    report["poses"], alignment = eval_poses(log)
    if plots is not None and alignment is not None:
        est, gt = log.poses[log.pose_topic()], log.poses[GT_POSE]
        plots["trajectory"] = aligned_paths(gt, est, alignment)
    report["map"] = eval_map(log, alignment)
    report["timing"] = eval_timing(log)
    return report


def _nan_none(x: float) -> float | None:
    return None if x is None or np.isnan(x) else float(x)


# ---- reports ---------------------------------------------------------------------------

def table(headers: list[str], rows: list[list], markdown: bool = False) -> str:
    cells = [[_cell(c) for c in r] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in cells])
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    fmt = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(headers), fmt(["-" * w for w in widths])] + [fmt(r) for r in cells])


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def format_report(r: dict, markdown: bool = False) -> str:
    h = (lambda s: f"\n## {s}\n") if markdown else (lambda s: f"\n{s}\n{'=' * len(s)}")
    out = [f"# eval of run {r['run']} on session {r['session']} ({r['frames']} frames)" if markdown
           else f"eval of run {r['run']} on session {r['session']} ({r['frames']} frames)"]
    d = r["detection"]
    out.append(h("Detection (IoU >= 0.5)"))
    if "skipped" in d:
        out.append(f"skipped: {d['skipped']}")
    else:
        if d["class_agnostic"]:
            out.append("class-agnostic detector: per ground-truth class recall; precision and AP over all")
            rows = [[c, v["gt"], v["tp"], v["recall"], v["mean_iou"]] for c, v in d["classes"].items()]
            a = d["all"]
            rows.append(["all", a["gt"], a["tp"], a["recall"], a["mean_iou"]])
            out.append(table(["class", "gt", "TP", "recall", "mean IoU"], rows, markdown))
            out.append(f"\nall: {a['detections']} detections, TP {a['tp']}, FP {a['fp']}, precision "
                       f"{_cell(a['precision'])}, recall {_cell(a['recall'])}, AP@0.5 {_cell(a['ap50'])}")
        else:
            rows = [[c, v["gt"], v["detections"], v["tp"], v["fp"], v["precision"], v["recall"], v["ap50"],
                     v["mean_iou"]] for c, v in d["classes"].items()]
            a = d["all"]
            rows.append(["all", a["gt"], a["detections"], a["tp"], a["fp"], a["precision"], a["recall"],
                         a["ap50"], a["mean_iou"]])
            out.append(table(["class", "gt", "det", "TP", "FP", "precision", "recall", "AP@0.5", "mean IoU"],
                             rows, markdown))
            out.append(f"\nmAP@0.5 {_cell(a.get('map50'))}")
    m = r["material"]
    out.append(h("Material"))
    if "skipped" in m:
        out.append(f"skipped: {m['skipped']}")
    else:
        out.append(f"per detection {m['detection_accuracy']:.3f} over {m['detections']}; "
                   f"per object {m['object_accuracy']:.3f} over {len(m['objects'])} objects\n")
        rows = [[o["id"], o["class"], o["material"], o["predicted"], o["frames"], o["agreement"], o["correct"]]
                for o in m["objects"]]
        out.append(table(["object", "class", "material", "predicted", "frames", "agreement", "correct"], rows,
                         markdown))
        out.append("")
        out.append(table(["material", "objects", "accuracy"],
                         [[k, v["objects"], v["accuracy"]] for k, v in m["per_class"].items()], markdown))
        out.append("\nconfusion (rows truth, columns predicted):")
        out.append(confusion_text(m["confusion"], markdown))
    for title, section, text in (("Poses", r["poses"], pose_text), ("Map", r["map"], map_text)):
        out.append(h(title))
        out.append(f"skipped: {section['skipped']}" if "skipped" in section else text(section, markdown))
    out.append(h("Timing (ms/frame)"))
    if r["timing"]:
        out.append(table(["stage", "frames", "mean", "p50", "p95"],
                         [[s, v["frames"], v["ms_mean"], v["ms_p50"], v["ms_p95"]] for s, v in r["timing"].items()],
                         markdown))
    else:
        out.append("no timing channels")
    return "\n".join(out) + "\n"


def pose_text(p: dict, markdown: bool) -> str:
    """One line of the pose counts, then ATE and RPE as rows of rmse, mean, median, max."""
    head = ", ".join(f"{k} {_cell(p[k])}" for k in ("topic", "frames", "posed", "posed_fraction", "lost_frames",
                                                   "a_topic", "b_topic", "frames_both", "frames_only_a", "frames_only_b") if k in p)
    rows = []
    for name, unit, d in (("ATE", "m", p.get("ate_m")),
                          ("RPE 1 frame", "m", p.get("rpe_frame", {}).get("trans")),
                          ("RPE 1 frame", "deg", p.get("rpe_frame", {}).get("rot")),
                          ("RPE 1 s", "m", p.get("rpe_1s", {}).get("trans")),
                          ("RPE 1 s", "deg", p.get("rpe_1s", {}).get("rot"))):
        if d:
            rows.append([name, unit, d["rmse"], d["mean"], d["median"], d["max"]])
    text = head + "\n" + table(["error", "unit", "rmse", "mean", "median", "max"], rows, markdown)
    if "max_deviation" in p:
        dev = p["max_deviation"]
        text += f"\nlargest deviation {dev['m']:.3f} m at {dev['s']:.2f} s"
    return text


def metric_rows(d: dict, prefix: str = "") -> list[list]:
    """[dotted name, value] of every scalar in nested dicts (lists are left to their own tables)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows += metric_rows(v, f"{prefix}{k}.")
        elif not isinstance(v, list):
            rows.append([f"{prefix}{k}", v])
    return rows


def map_text(mp: dict, markdown: bool) -> str:
    text = table(["metric", "value"], metric_rows(mp), markdown)
    objects = mp.get("objects")
    if objects:
        seen = [o for o in objects if o.get("observed", True)]
        keys = [k for k in objects[0] if not isinstance(objects[0][k], (dict, list))]
        text += "\n\n" + table(keys, [[o.get(k) for k in keys] for o in seen], markdown)
        if len(seen) < len(objects):
            text += f"\n({len(objects) - len(seen)} ground-truth objects the map never observed are in the JSON report)"
    return text


def confusion_text(conf: dict, markdown: bool, corner: str = "truth \\ pred") -> str:
    labels, mat = conf["labels"], np.asarray(conf["matrix"])
    used = [i for i in range(len(labels)) if mat[i].sum() or mat[:, i].sum()]
    short = [labels[i][:5] for i in used]
    return table([corner] + short, [[labels[i]] + [int(mat[i, j]) for j in used] for i in used], markdown)


def write_reports(report: dict, text_fn, json_path: str | None, markdown_path: str | None, plots_fn=None) -> None:
    for target in (json_path, markdown_path):
        if target:
            check_output(target)
    try:
        if json_path:
            write_atomic(Path(json_path), json.dumps(report, indent=2, default=_jsonable) + "\n")
        if markdown_path:
            md = Path(markdown_path)
            body = text_fn(report, markdown=True)
            if plots_fn is not None:
                body += plots_fn(report, md)
            write_atomic(md, body)
    except OSError as exc:
        raise ReportError(f"cannot write the report: {exc.strerror or exc} ({exc.filename or json_path or markdown_path}); "
                        "give a path in a folder that exists and is writable.") from None





def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def aligned_paths(ref: dict, est: dict, alignment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the reference and of the aligned estimate, each in log-time order."""
    r = np.array([ref[t][:3, 3] for t in sorted(ref)])
    e = np.array([(alignment @ est[t])[:3, 3] for t in sorted(est)])
    return r, e


def eval_plots(report: dict, md: Path, plots: dict) -> str:
    """PNGs beside the Markdown file (material confusion, trajectory overlay); their Markdown."""
    body = ""
    m = report.get("material", {})
    if "confusion" in m:
        png = md.with_name(md.stem + "-confusion.png")
        confusion_png(m["confusion"], png, f"material confusion, run {report['run']}")
        body += f"\n![material confusion]({png.name})\n"
    if "trajectory" in plots:
        png = md.with_name(md.stem + "-trajectory.png")
        trajectory_png(*plots["trajectory"], png, ("ground truth", report["run"]))
        body += f"\n![trajectory]({png.name})\n"
    return body


def trajectory_png(ref: np.ndarray, est: np.ndarray, png: Path, names: tuple[str, str]) -> None:
    """Top view (x, y of the reference frame; z is up in the world and SLAM map frames)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ref[:, 0], ref[:, 1], lw=2, label=names[0], color="#f0a000")
    ax.plot(est[:, 0], est[:, 1], lw=1, label=names[1], color="#0090e0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def confusion_png(conf: dict, png: Path, title: str, xlabel: str = "predicted", ylabel: str = "truth") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, mat = conf["labels"], np.asarray(conf["matrix"])
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.imshow(mat, cmap="Blues")
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    for (i, j), v in np.ndenumerate(mat):
        if v:
            ax.text(j, i, str(v), ha="center", va="center", fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
