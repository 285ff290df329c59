"""`matlens diff SESSION RUN_A RUN_B`: what changed between two pipeline versions over one log.

Stage by stage, A is the reference:

- flow: stages only in one run, parameters and versions that differ, and which stages were
  shared (the same cache key: the same sidecar, so their outputs are identical by construction).
- detections: per frame, boxes matched greedily by IoU >= 0.5 (A's highest scores first);
  boxes only in A, only in B, matched boxes whose class changed; per class totals.
- materials: over matched boxes that both runs classified, the agreement rate, the A x B
  confusion and the boxes whose label changed.
- poses: ATE and RPE of B against A (SE(3)-aligned), and the largest per-frame deviation.
- map: voxel labels over voxels in both final maps, voxels in one only; objects added,
  removed or relabelled (matched by 3D box overlap).
- timing: per stage ms/frame of A and B and the ratio B/A.

`--fail-on 'material.agreement < 0.95'` turns any metric of the JSON report into a gate: the
expression is `path op number` (op one of < <= > >= == !=), several joined by `or`; when one
holds, the command exits with status 1 (2 stays reserved for bad input).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np

from matlens.schemas.topics import MATERIALS, OTHER
from matlens.schemas.errors import MatlensError

from matlens.flows.errors import ReportError
from matlens.flows.analysis.eval import aligned_paths, pose_errors, timing_row
from matlens.flows.analysis.runlog import RunLog, greedy_match, iou_matrix, read_run
from matlens.flows.log.session import Session

IOU = 0.5
LABELS = list(MATERIALS) + [OTHER]
SAME_OBJECT_IOU = 0.25  # 3D box IoU above which two map objects are the same object


def diff_runs(session_path: str | Path, run_a: str, run_b: str, plots: dict | None = None) -> tuple[dict, dict]:
    """The report and the per-frame disagreement series (name -> (log times, values));
    `plots`, when given, receives the trajectories for the Markdown overlay."""
    plots = {} if plots is None else plots
    session = Session.open(session_path)
    for r in (run_a, run_b):
        if r not in session.runs():
            raise ReportError(f"session {session.name} has no run {r!r} (runs: {', '.join(session.runs()) or 'none yet'}).")
    a, b = read_run(session, run_a), read_run(session, run_b)
    series: dict = {}
    report = {"session": session.name, "a": run_a, "b": run_b,
              "flow": diff_flows(session, run_a, run_b)}
    report["detection"], pairs = diff_detections(a, b, series)
    report["material"] = diff_materials(a, b, pairs, series)
    report["poses"], b_to_a = diff_poses(a, b, series, plots)
    report["map"] = diff_maps(a, b, b_to_a)
    report["timing"] = diff_timing(a, b)
    return report, series


def _flow(session: Session, run: str) -> tuple[dict, dict]:
    d = session.run_dir(run)
    try:
        flow = tomllib.loads((d / "flow.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ReportError(f"run {run} has no readable flow.toml ({exc}); rerun it with `matlens run`.") from None
    try:
        import json
        report = json.loads((d / "report.json").read_text())
    except (OSError, ValueError):
        report = {}
    return flow, report


def diff_flows(session: Session, run_a: str, run_b: str) -> dict:
    (fa, ra), (fb, rb) = _flow(session, run_a), _flow(session, run_b)
    sa, sb = fa.get("stages", {}), fb.get("stages", {})
    keys_a = {k: v.get("key") for k, v in ra.get("stages", {}).items()}
    keys_b = {k: v.get("key") for k, v in rb.get("stages", {}).items()}
    changed = {}
    for name in sorted(set(sa) & set(sb)):
        pa, pb = sa[name], sb[name]
        delta = {k: [pa.get(k), pb.get(k)] for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)}
        if delta:
            changed[name] = delta
    shared = sorted(n for n in set(sa) & set(sb) if keys_a.get(n) and keys_a.get(n) == keys_b.get(n))
    return {"only_a": sorted(set(sa) - set(sb)), "only_b": sorted(set(sb) - set(sa)), "changed": changed,
            "shared": shared, "recomputed": sorted(n for n in set(sa) & set(sb) if n not in shared),
            "code_version": [fa.get("code_version"), fb.get("code_version")]}


def diff_detections(a: RunLog, b: RunLog, series: dict) -> tuple[dict, dict]:
    if not a.detections and not b.detections:
        return {"skipped": "neither run has /matlens/detections"}, {}
    only_a = only_b = matched = class_changes = 0
    per_class: dict[str, list[int]] = {}
    pairs: dict[int, list[tuple[int, int]]] = {}
    times = sorted(set(a.detections) | set(b.detections))
    disagree = []
    for t in times:
        da, db = a.detections.get(t), b.detections.get(t)
        na = len(da.ids) if da else 0
        nb = len(db.ids) if db else 0
        for d, k in ((da, 0), (db, 1)):
            for c in (d.classes if d else []):
                per_class.setdefault(c, [0, 0])[k] += 1
        p = greedy_match(iou_matrix(da.xyxy, db.xyxy), IOU, np.argsort(-da.scores, kind="stable")) if na and nb else []
        pairs[t] = p
        changes = sum(da.classes[i] != db.classes[j] for i, j in p)
        only_a += na - len(p)
        only_b += nb - len(p)
        matched += len(p)
        class_changes += changes
        disagree.append(na - len(p) + nb - len(p) + changes)
    series["detections_disagreement"] = (times, disagree)
    total = matched + only_a + only_b
    return {"frames": len(times), "matched": matched, "only_a": only_a, "only_b": only_b,
            "class_changes": class_changes, "agreement": matched / total if total else 1.0,
            "per_class": {c: {"a": v[0], "b": v[1]} for c, v in sorted(per_class.items())},
            "frames_differing": int(np.count_nonzero(disagree))}, pairs


def diff_materials(a: RunLog, b: RunLog, pairs: dict, series: dict) -> dict:
    if not a.materials or not b.materials:
        return {"skipped": "a run lacks /matlens/materials"}
    confusion = np.zeros((len(LABELS), len(LABELS)), int)
    changed, times, disagree = [], [], []
    same = total = 0
    for t, p in pairs.items():
        ma, mb = a.materials.get(t), b.materials.get(t)
        if ma is None or mb is None:
            continue
        n = 0
        for i, j in p:
            la = ma.get(a.detections[t].ids[i])
            lb = mb.get(b.detections[t].ids[j])
            if la is None or lb is None:
                continue
            total += 1
            if la[0] == lb[0]:
                same += 1
            else:
                n += 1
                changed.append({"log_time": t, "a_id": a.detections[t].ids[i], "b_id": b.detections[t].ids[j],
                                "a": la[0], "b": lb[0]})
            if la[0] in LABELS and lb[0] in LABELS:
                confusion[LABELS.index(la[0]), LABELS.index(lb[0])] += 1
        times.append(t)
        disagree.append(n)
    series["materials_disagreement"] = (times, disagree)
    if total == 0:
        return {"skipped": "no matched box has a material in both runs"}
    return {"compared": total, "agreement": same / total, "changed": len(changed), "changes": changed[:200],
            "confusion": {"labels": LABELS, "matrix": confusion.tolist()}}


def diff_poses(a: RunLog, b: RunLog, series: dict, plots: dict) -> tuple[dict, np.ndarray | None]:
    """The pose differences and the 4x4 that moves B's map frame onto A's."""
    ta, tb = a.pose_topic(), b.pose_topic()
    if ta is None or tb is None:
        return {"skipped": "a run has no poses"}, None
    pa, pb = a.poses[ta], b.poses[tb]
    common = sorted(set(pa) & set(pb))
    if len(common) < 3:
        return {"skipped": f"the runs share only {len(common)} posed frames"}, None
    stats, alignment, deviation = pose_errors(pb, pa)
    if alignment is not None:
        plots["trajectory"] = aligned_paths(pa, pb, alignment)
    result = {"a_topic": ta, "b_topic": tb, "frames_both": len(common), "frames_only_a": len(set(pa) - set(pb)),
              "frames_only_b": len(set(pb) - set(pa))}
    result.update(stats)
    series["pose_deviation_m"] = deviation
    return result, alignment


def _voxel_dict(v, T: np.ndarray | None = None) -> dict[tuple, int]:
    """{ijk: label}; with T, the voxel centres are first moved by T and re-binned."""
    ijk = np.asarray(v.ijk).reshape(-1, 3)
    if T is not None:
        centres = (ijk + 0.5) * v.voxel_size @ T[:3, :3].T + T[:3, 3]
        ijk = np.floor(centres / v.voxel_size).astype(np.int64)
    return dict(zip(map(tuple, ijk.tolist()), np.asarray(v.labels).tolist()))


def _moved(T: np.ndarray | None) -> bool:
    return T is not None and not np.allclose(T, np.eye(4), atol=1e-6)


def diff_maps(a: RunLog, b: RunLog, b_to_a: np.ndarray | None = None) -> dict:
    """Voxel labels and objects of the final maps; B's map is first moved into A's frame when
    the runs' poses differ by more than noise (e.g. SLAM against ground-truth poses)."""
    if a.voxels is None or b.voxels is None:
        return {"skipped": "a run has no /matlens/map/voxels"}
    if abs(a.voxels.voxel_size - b.voxels.voxel_size) > 1e-9:
        return {"skipped": f"voxel sizes differ ({a.voxels.voxel_size} m and {b.voxels.voxel_size} m)"}
    ca, cb = list(a.voxels.classes), list(b.voxels.classes)
    T = b_to_a if _moved(b_to_a) else None
    va, vb = _voxel_dict(a.voxels), _voxel_dict(b.voxels, T)
    both = va.keys() & vb.keys()
    name = lambda classes, k: "unlabelled" if k == 255 or k >= len(classes) else classes[k]
    agree = sum(name(ca, va[k]) == name(cb, vb[k]) for k in both)
    result = {"voxels_a": len(va), "voxels_b": len(vb), "voxels_both": len(both),
              "only_a": len(va) - len(both), "only_b": len(vb) - len(both),
              "label_agreement": agree / len(both) if both else None}
    if T is not None:
        result["b_moved_into_a_frame"] = True
    result.update(diff_objects(a.objects, b.objects, T))
    return result


def _box(o, T: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Corners of an object's axis-aligned box; with T, its centre moved by T (the size kept)."""
    c = o.bbox.center.position
    s = o.bbox.size
    centre, half = np.array([c.x, c.y, c.z]), np.array([s.x, s.y, s.z]) / 2
    if T is not None:
        centre = T[:3, :3] @ centre + T[:3, 3]
    return centre - half, centre + half


def box_iou_3d(a, b) -> float:
    """IoU of two axis-aligned boxes (the map's object boxes are axis-aligned in the map frame)."""
    (la, ha), (lb, hb) = a, b
    inter = np.prod(np.clip(np.minimum(ha, hb) - np.maximum(la, lb), 0, None))
    union = np.prod(ha - la) + np.prod(hb - lb) - inter
    return float(inter / union) if union > 0 else 0.0


def diff_objects(oa, ob, T: np.ndarray | None = None) -> dict:
    if oa is None or ob is None:
        return {"objects": {"skipped": "a run has no /matlens/objects"}}
    A, B = list(oa.objects), list(ob.objects)
    iou = np.array([[box_iou_3d(_box(x), _box(y, T)) for y in B] for x in A]).reshape(len(A), len(B))
    pairs = greedy_match(iou, SAME_OBJECT_IOU, np.argsort(-iou.max(axis=1)) if len(B) else None)
    relabelled = [{"a_id": int(A[i].id), "b_id": int(B[j].id), "a": A[i].material, "b": B[j].material}
                  for i, j in pairs if A[i].material != B[j].material]
    return {"objects": {"a": len(A), "b": len(B), "matched": len(pairs), "removed": len(A) - len(pairs),
                        "added": len(B) - len(pairs), "relabelled": len(relabelled), "relabelled_objects": relabelled}}


def diff_timing(a: RunLog, b: RunLog) -> dict:
    out = {}
    for stage in sorted(set(a.timing) | set(b.timing)):
        ra = timing_row(a.timing[stage]) if stage in a.timing else None
        rb = timing_row(b.timing[stage]) if stage in b.timing else None
        out[stage] = {"a_ms": ra and ra["ms_mean"], "b_ms": rb and rb["ms_mean"],
                      "ratio": rb["ms_mean"] / ra["ms_mean"] if ra and rb and ra["ms_mean"] > 0 else None}
    return out


# ---- gate ------------------------------------------------------------------------------

_CLAUSE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|==|!=|<|>)\s*(-?[\d.]+(?:e-?\d+)?)\s*$")
_OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal, "==": np.equal, "!=": np.not_equal}


def flatten(d: dict, prefix: str = "") -> dict[str, float | None]:
    """{dotted path: number} of a report's numeric leaves; None where a metric has no value."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)):
            out[key] = None if v is None else float(v)
    return out


def failing(report: dict, expression: str) -> list[str]:
    """The clauses of `expression` that hold for `report`. A metric the diff could not compute
    (its section skipped, or no value) holds too: a gate must not pass on missing evidence.
    A clause naming no metric the report can have is bad input."""
    values = flatten(report)
    held = []
    for clause in re.split(r"\s+or\s+", expression.strip()):
        m = _CLAUSE.match(clause)
        if not m:
            raise ReportError(f"--fail-on clause {clause!r} is not `metric op number`, e.g. 'material.agreement < 0.95'.")
        path, op, number = m.groups()
        section = report.get(path.split(".")[0])
        if values.get(path) is None:
            if path in values or (isinstance(section, dict) and "skipped" in section):
                held.append(f"{path} not measured ({section.get('skipped', 'no value')})")
                continue
            near = sorted(k for k in values if k.split(".")[0] == path.split(".")[0])[:12]
            raise ReportError(f"--fail-on names {path!r}, which the diff does not report "
                            f"(metrics there: {', '.join(near) or ', '.join(sorted(values)[:12])}).")
        if _OPS[op](values[path], float(number)):
            held.append(f"{path} = {values[path]:.4g} {op} {number}")
    return held


# ---- over a fleet ---------------------------------------------------------------------------

# metric -> (where in a diff report, the worse direction)
BATCH_METRICS = {"detection_agreement": (("detection", "agreement"), "low"),
                 "material_agreement": (("material", "agreement"), "low"),
                 "ate_rmse_m": (("poses", "ate_m", "rmse"), "high"),
                 "map_label_agreement": (("map", "label_agreement"), "low")}


def diff_batch(sessions: list[str], run_a: str, run_b: str) -> dict:
    """One row per session of `diff_runs` (a session that cannot be diffed is a row with its
    reason, the others go on), then the mean and the worst session of every metric."""
    rows = []
    for s in sessions:
        row = {"session": str(s), "error": None}
        try:
            report, _ = diff_runs(s, run_a, run_b)
        except MatlensError as exc:
            row["error"] = str(exc)
            report = {}
        for metric, (path, _) in BATCH_METRICS.items():
            value = report
            for k in path:
                value = value.get(k) if isinstance(value, dict) else None
            row[metric] = float(value) if isinstance(value, (int, float)) else None
        rows.append(row)
    summary = {}
    for metric, (_, worse) in BATCH_METRICS.items():
        have = [r for r in rows if r[metric] is not None]
        if not have:
            summary[metric] = {"mean": None, "worst": None, "worst_session": None, "sessions": 0}
            continue
        worst = (min if worse == "low" else max)(have, key=lambda r: r[metric])
        summary[metric] = {"mean": float(np.mean([r[metric] for r in have])), "worst": worst[metric],
                           "worst_session": worst["session"], "sessions": len(have)}
    return {"a": run_a, "b": run_b, "sessions": rows, "summary": summary}
