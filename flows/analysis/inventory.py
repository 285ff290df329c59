"""The room inventory of a run: every object the map kept, with its class, material, size and
when it was seen, and the counts per class and material (the shape of the thesis's table 4.7).

It needs no ground truth, only the run's /matlens/objects (the map stage), so it serves real
sessions as well as simulated ones. Sizes are the object's axis-aligned box in the map frame,
positions its voxel centroid; times are seconds from the session's first frame. The class is
the map's fused one (Object3D.class_id): the material model's class head over the object's
detections, `unknown` where no class was sure enough, a YOLO model's own names, or `object`
from a model without a class head.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from matlens.flows.analysis.runlog import RunLog, read_run
from matlens.flows.errors import ReportError
from matlens.flows.log.session import Session
from matlens.schemas.topics import OTHER, UNKNOWN


def load(session_path: str | Path, run: str) -> tuple[str, RunLog]:
    """(session name, the run's log), or one sentence on what is missing."""
    session = Session.open(session_path)
    if run not in session.runs():
        raise ReportError(f"session {session.name} has no run {run!r} (runs: {', '.join(session.runs()) or 'none yet'}).")
    log = read_run(session, run)
    if log.objects is None:
        raise ReportError(f"run {run!r} of session {session.name} has no /matlens/objects: run a flow with the map "
                          f"stage first (e.g. matlens run {session_path} --flow default).")
    return session.name, log


def inventory(name: str, run: str, log: RunLog) -> dict:
    start = log.frames[0] if log.frames else min((f for f, _ in log.object_seen.values()), default=0)
    classes = list(log.objects.classes)
    objects = []
    for o in log.objects.objects:
        p = np.asarray(o.probabilities, np.float64)
        first, last = log.object_seen.get(o.id, (start, start))
        b, c = o.bbox, o.centroid
        objects.append({
            "id": int(o.id), "class": o.class_id or "unknown", "material": o.material,
            "confidence": float(p[classes.index(o.material)]) if o.material in classes and len(p) == len(classes)
            else None,
            "size_m": [round(float(b.size.x), 3), round(float(b.size.y), 3), round(float(b.size.z), 3)],
            "position_m": [round(float(c.x), 3), round(float(c.y), 3), round(float(c.z), 3)],
            "first_seen_s": round((first - start) / 1e9, 3), "last_seen_s": round((last - start) / 1e9, 3),
            "observations": int(o.observations)})
    counts: dict[str, dict[str, int]] = {}
    for o in objects:
        row = counts.setdefault(o["class"], {})
        row[o["material"]] = row.get(o["material"], 0) + 1
    materials: dict[str, int] = {}
    for o in objects:
        materials[o["material"]] = materials.get(o["material"], 0) + 1
    return {"session": name, "run": run, "frame_id": log.objects.header.frame_id,
            "objects": objects, "counts": counts, "materials": dict(sorted(materials.items())),
            "unsure": sum(o["material"] == OTHER for o in objects),
            "unknown_class": sum(o["class"] == UNKNOWN for o in objects)}


def plan_points(log: RunLog):
    """(x, y, label names, voxel size) of the final map's voxel centres, for the top-down plan (None: no
    map). Top-down is along the map frame's z: up for SLAM maps anchored at base_link and for
    ground truth; a map in a camera's frame (no mount) is drawn as it lies."""
    v = log.voxels
    if v is None:
        return None
    ijk = np.asarray(v.ijk, np.int64).reshape(-1, 3)
    xyz = (ijk + 0.5) * float(v.voxel_size)
    names = np.array(list(v.classes) + ["unlabelled"] * (256 - len(v.classes)), dtype=object)
    return xyz[:, 0], xyz[:, 1], names[np.asarray(v.labels, np.int64)], float(v.voxel_size)
