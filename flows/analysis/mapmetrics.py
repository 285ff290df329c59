"""Map quality against ground truth: voxel label accuracy, per-object material accuracy and 3D IoU.

Everything is measured on the ground-truth voxel grid (/groundtruth/voxels): each predicted
voxel centre is moved into the ground-truth world frame by `T_world_map` (4 x 4; identity
when the map was built on ground-truth poses; the Umeyama alignment of the SLAM trajectory
otherwise) and falls into one ground-truth cell. Labels are compared by class name.

- Voxel label accuracy: over the ground-truth object voxels (object id != 0) that hold at
  least one predicted voxel centre (the observed ones), the share whose predicted label (the
  commonest among the predicted voxels in the cell; UNLABELLED counts as wrong) is the true
  material. `coverage` is the share of ground-truth object voxels observed at all.
- Object IoU (surface voxel IoU with one cell of tolerance, over what the map observed): a
  surface map cannot see the back or the underside of a thing, so the ground-truth object's
  voxels count only where the map has a voxel centre in the cell (observed). With P the cells
  of a predicted object and G those observed cells of the ground-truth object:
  TP = cells of G with a cell of P within one cell, FN = |G| - TP, FP = cells of P with no
  cell of the ground-truth object (observed or not) within one cell; IoU = TP / (TP + FN + FP).
- Matching: predicted and ground-truth objects are paired one to one by the Hungarian method
  on that IoU; a ground-truth object with observed voxels (at least `min_observed`) and no
  partner scores IoU 0 and a wrong material; unobserved ones are listed but left out of means.
- Labels (what the two figures above cannot see, a wall labelled metal): over every labelled
  map voxel, `precision` is the share within one cell of a ground-truth object voxel, and
  `accuracy_on_objects` the share of those whose label is the material of the nearest such
  voxel. The false labels are broken down by what they landed on: floor, ceiling, wall (the
  structure voxels, object id 0, by height), or nothing in the ground truth (`free`: flying depth).
  Apart from those, `other_object` counts the voxels of a map object that lie on a
  ground-truth object other than the one it was matched to (two objects merged into one).
- Objects whose truth is `other` (fibre, polyester, a person): `other_given_a_material` counts
  the observed ones the map labels one of the ten materials (the target is none: `other` or
  unlabelled); each object's `material_probability` is its fused top probability.
- Box IoU, as the thesis reports it, is given too: the predicted object's axis-aligned box
  in the world frame against the true oriented box, by sampling (it penalises the unseen
  backs of things, so it reads lower than the voxel IoU on a surface map).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from matlens.schemas.topics import OTHER
from matlens.stages.geometry import pose_matrix
from matlens.stages.voxels import pack

_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], np.int64)


def _ijk(msg) -> np.ndarray:
    return np.asarray(msg.ijk, np.int64).reshape(-1, 3)


def predicted_cells(pred, gt_voxel_size: float, T_world_map=None) -> np.ndarray:
    """Ground-truth cell (i, j, k) of each predicted voxel centre."""
    centres = (_ijk(pred) + 0.5) * float(pred.voxel_size)
    if T_world_map is not None:
        T = np.asarray(T_world_map, np.float64)
        centres = centres @ T[:3, :3].T + T[:3, 3]
    return np.floor(centres / gt_voxel_size).astype(np.int64)


def _dilate(keys_ijk: np.ndarray) -> np.ndarray:
    """Packed keys of the cells within one cell of any of these (sorted, unique)."""
    if not len(keys_ijk):
        return np.zeros(0, np.int64)
    return np.unique(pack((keys_ijk[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)))


def _names(msg, labels: np.ndarray) -> np.ndarray:
    classes = list(msg.classes) + ["?"] * 256
    lut = np.array([classes[i] if i < len(msg.classes) else "unlabelled" for i in range(256)], dtype=object)
    return lut[labels]


def voxel_accuracy(pred, gt, T_world_map=None) -> dict:
    gt_ijk = _ijk(gt)
    gt_obj = np.asarray(gt.objects, np.int64)
    cells = predicted_cells(pred, float(gt.voxel_size), T_world_map)
    keys = pack(cells)
    plab = np.asarray(pred.labels, np.int64)
    if not len(keys):
        n_obj = int(np.count_nonzero(gt_obj))
        return {"accuracy": None, "correct": 0, "observed": 0, "gt_object_voxels": n_obj, "coverage": 0.0}
    # commonest predicted label per cell
    order = np.lexsort((plab, keys))
    k2, l2 = keys[order], plab[order]
    pair_start = np.flatnonzero(np.r_[True, (k2[1:] != k2[:-1]) | (l2[1:] != l2[:-1])])
    pair_count = np.diff(np.r_[pair_start, len(k2)])
    pk, pl = k2[pair_start], l2[pair_start]
    best = np.lexsort((-pair_count, pk))
    first = best[np.r_[True, pk[best][1:] != pk[best][:-1]]]
    cell_keys, cell_label = pk[first], pl[first]
    obj = gt_obj != 0
    gkeys = pack(gt_ijk[obj])
    pos = np.minimum(np.searchsorted(cell_keys, gkeys), max(len(cell_keys) - 1, 0))
    covered = cell_keys[pos] == gkeys if len(cell_keys) else np.zeros(len(gkeys), bool)
    truth = _names(gt, np.asarray(gt.labels, np.int64)[obj][covered])
    guess = _names(pred, cell_label[pos[covered]])
    n = int(covered.sum())
    correct = int((truth == guess).sum())
    return {"accuracy": correct / n if n else None, "correct": correct, "observed": n, "gt_object_voxels": int(obj.sum()),
            "coverage": n / int(obj.sum()) if obj.any() else 0.0}


def object_scores(pred, pred_objects, gt, gt_objects, T_world_map=None, min_observed: int = 10) -> dict:
    """Per ground-truth object: matched prediction, voxel IoU, box IoU, material right or wrong."""
    gs = float(gt.voxel_size)
    cells = predicted_cells(pred, gs, T_world_map)
    seen = np.unique(pack(cells))                     # cells holding a map voxel
    pids = np.asarray(pred.objects, np.int64)
    gt_ijk, gt_obj = _ijk(gt), np.asarray(gt.objects, np.int64)
    gt_ids = [int(o.id) for o in gt_objects.objects]
    pred_ids = sorted(set(pids[pids > 0].tolist()))
    pred_cells = {p: np.unique(cells[pids == p], axis=0) for p in pred_ids}
    pred_near = {p: _dilate(c) for p, c in pred_cells.items()}
    gt_all, gt_seen = {}, {}
    for g in gt_ids:
        ijk = gt_ijk[gt_obj == g]
        k = pack(ijk)
        gt_all[g] = _dilate(ijk)
        gt_seen[g] = k[np.isin(k, seen)]
    iou = np.zeros((len(gt_ids), len(pred_ids)))
    for a, g in enumerate(gt_ids):
        G = gt_seen[g]
        if not len(G):
            continue
        for b, p in enumerate(pred_ids):
            tp = int(np.isin(G, pred_near[p]).sum())
            if not tp:
                continue
            fp = int((~np.isin(pack(pred_cells[p]), gt_all[g])).sum())
            iou[a, b] = tp / (len(G) + fp)
    rows, cols = linear_sum_assignment(-iou) if iou.size else (np.zeros(0, int), np.zeros(0, int))
    partner = {gt_ids[r]: pred_ids[c] for r, c in zip(rows, cols) if iou[r, c] > 0}
    by_id = {int(o.id): o for o in pred_objects.objects} if pred_objects is not None else {}
    per = []
    for a, g in enumerate(gt_ids):
        gobj = gt_objects.objects[a]
        p = partner.get(g)
        observed = len(gt_seen[g]) >= min_observed
        entry = {"id": g, "class": gobj.class_id, "material": gobj.material, "observed": observed,
                 "matched": p, "iou": float(iou[a, pred_ids.index(p)]) if p else 0.0, "box_iou": 0.0,
                 "predicted_material": None, "material_correct": False, "material_probability": None,
                 "predicted_class": None, "class_correct": False}
        if p:
            pmat = _voxel_material(pred, pids == p)
            if p in by_id:
                pmat = by_id[p].material
                entry["predicted_class"] = by_id[p].class_id
                entry["class_correct"] = by_id[p].class_id == gobj.class_id
                probs = np.asarray(by_id[p].probabilities, np.float64)
                entry["material_probability"] = float(probs.max()) if len(probs) else None
            entry["predicted_material"] = pmat
            entry["material_correct"] = pmat == gobj.material
            entry["box_iou"] = box_iou(pred_cells[p], gs, gobj)
        per.append(entry)
    scored = [e for e in per if e["observed"]]

    def mean(k: str) -> float:
        return float(np.mean([e[k] for e in scored])) if scored else 0.0
    matched = [e for e in scored if e["predicted_class"] is not None]
    others = [e for e in scored if e["material"] == OTHER]  # fibre, polyester, a person: no material of the ten
    return {"objects": per, "observed_objects": len(scored), "mean_iou": mean("iou"), "mean_box_iou": mean("box_iou"),
            "material_accuracy": mean("material_correct"),
            "other_objects": len(others),
            "other_given_a_material": sum(e["predicted_material"] not in (None, OTHER) for e in others),
            "class_accuracy": float(np.mean([e["class_correct"] for e in matched])) if matched else None,
            "class_objects": len(matched),
            "unmatched_predictions": len(pred_ids) - len(partner)}


def _voxel_material(pred, mask: np.ndarray) -> str | None:
    labels = np.asarray(pred.labels, np.int64)[mask]
    labels = labels[labels < len(pred.classes)]
    return pred.classes[int(np.bincount(labels).argmax())] if len(labels) else None


def box_iou(cells: np.ndarray, cell_size: float, gt_obj, samples: int = 40) -> float:
    """IoU of the axis-aligned box around predicted cells and a ground-truth oriented box (grid sampling)."""
    lo, hi = cells.min(0) * cell_size, (cells.max(0) + 1) * cell_size
    b = gt_obj.bbox
    T = pose_matrix(b.center.position, b.center.orientation)
    R, c = T[:3, :3], T[:3, 3]
    half = np.array([b.size.x, b.size.y, b.size.z]) / 2
    corners = (np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half) @ R.T + c
    ulo, uhi = np.minimum(lo, corners.min(0)), np.maximum(hi, corners.max(0))
    axes = [np.linspace(ulo[i], uhi[i], samples) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    in_pred = np.all((pts >= lo) & (pts <= hi), 1)
    local = (pts - c) @ R
    in_gt = np.all(np.abs(local) <= half, 1)
    union = int((in_pred | in_gt).sum())
    return int((in_pred & in_gt).sum()) / union if union else 0.0


def _lookup(sorted_keys: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Index into sorted_keys of the cell itself or, failing that, of a neighbour within one
    cell (the first of the 27 offsets, the cell itself first); -1 where none is."""
    found = np.full(len(cells), -1, np.int64)
    if not len(sorted_keys):
        return found
    for step in _NEIGHBOURS[np.argsort(np.abs(_NEIGHBOURS).sum(1), kind="stable")]:
        todo = np.flatnonzero(found < 0)
        if not len(todo):
            break
        k = pack(cells[todo] + step)
        pos = np.minimum(np.searchsorted(sorted_keys, k), len(sorted_keys) - 1)
        hit = sorted_keys[pos] == k
        found[todo[hit]] = pos[hit]
    return found


FATES = ("right", "wrong material", "other object", "floor", "wall", "ceiling", "free")
FALSE_FATES = ("floor", "wall", "ceiling", "other object", "free")  # the false labels: off their map object


def label_fates(pred, gt, partner: dict, T_world_map=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each labelled map voxel landed: its ground-truth grid cell (N x 3), its fate (an
    index into FATES: on an object with the right material or a wrong one, on another object
    than its map object's partner, or off objects on the floor, a wall, the ceiling or in free
    space) and whether its material is the one under it. Counted by `label_scores`, drawn by
    eval's top view of the false labels."""
    labels = np.asarray(pred.labels, np.int64)
    labelled = labels < len(pred.classes)
    cells = predicted_cells(pred, float(gt.voxel_size), T_world_map)[labelled]
    fate = np.full(len(cells), FATES.index("free"), np.int64)
    if not len(cells):
        return cells, fate, np.zeros(0, bool)
    pids = np.asarray(pred.objects, np.int64)[labelled]
    guess = _names(pred, labels[labelled])
    gt_ijk, gt_obj = _ijk(gt), np.asarray(gt.objects, np.int64)
    obj = gt_obj != 0
    okeys = pack(gt_ijk[obj])
    order = np.argsort(okeys)
    near = _lookup(okeys[order], cells)
    on = near >= 0
    under = np.where(on, gt_obj[obj][order][np.maximum(near, 0)], 0)
    truth = _names(gt, np.asarray(gt.labels, np.int64)[obj][order][np.maximum(near, 0)])
    right = on & (truth == guess)
    other = on & np.array([bool(p) and partner.get(int(g)) != int(p) for g, p in zip(under, pids)], bool)
    fate[on] = FATES.index("wrong material")
    fate[right] = FATES.index("right")
    fate[other] = FATES.index("other object")
    skeys = pack(gt_ijk[~obj])
    sorder = np.argsort(skeys)
    snear = _lookup(skeys[sorder], cells[~on])
    height = gt_ijk[~obj][:, 2]
    lo, hi = (int(height.min()), int(height.max())) if len(height) else (0, 0)
    k = np.where(snear >= 0, gt_ijk[~obj][sorder][np.maximum(snear, 0), 2], 0)
    hit = snear >= 0
    off = np.full(int((~on).sum()), FATES.index("free"), np.int64)
    off[hit] = FATES.index("wall")
    off[hit & (k <= lo + 1)] = FATES.index("floor")
    off[hit & (k >= hi - 1) & (k > lo + 1)] = FATES.index("ceiling")
    fate[~on] = off
    return cells, fate, right


def label_scores(pred, gt, partner: dict, T_world_map=None) -> dict:
    """Precision of the labelled map voxels and where the false ones landed (module docstring)."""
    cells, fate, right = label_fates(pred, gt, partner, T_world_map)
    count = {f: int((fate == i).sum()) for i, f in enumerate(FATES)}
    false = {f.replace(" ", "_"): count[f] for f in FALSE_FATES}
    if not len(cells):
        return {"labelled": 0, "precision": None, "accuracy_on_objects": None, "false": false}
    on = fate <= FATES.index("other object")
    return {"labelled": len(cells), "precision": float(on.mean()),
            "accuracy_on_objects": float(right.sum() / on.sum()) if on.any() else None, "false": false}


def evaluate(pred_voxels, pred_objects, gt_voxels, gt_objects, T_world_map=None) -> dict:
    """All map figures at once, as `matlens eval` reports them."""
    objects = object_scores(pred_voxels, pred_objects, gt_voxels, gt_objects, T_world_map)
    partner = {o["id"]: o["matched"] for o in objects["objects"] if o["matched"]}
    return {"voxels": voxel_accuracy(pred_voxels, gt_voxels, T_world_map),
            "labels": label_scores(pred_voxels, gt_voxels, partner, T_world_map), **objects}
