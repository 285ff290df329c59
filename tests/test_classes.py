"""Object classes: the class head of the material model, the classified detections, the map's
fused class, and eval's per-class tables against an independent count, on a small simulated
session (kitchen seed 41, which no shipped model was trained on)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from matlens.flows.analysis.eval import agnostic_matches, average_precision, eval_classes, eval_detection, thesis_table
from matlens.flows.analysis.runlog import Boxes, iou_matrix, read_files
from matlens.flows.sim.simulate import simulate
from matlens.flows.train.classes import class_features, crop_records, fit_head, fit_heads, head_logits, merged
from matlens.flows.train.material import export_crops
from matlens.schemas import REGISTRY
from matlens.schemas.topics import UNKNOWN
from matlens.flows.sim.room import ROOMS, build_room
from matlens.schemas.classes import CLASS_SIZES, largest_dimension
from matlens.stages.map import Map, MapObject, class_votes, plausible_size
from matlens.stages.material import CLASS_HYPOTHESES, classified_detection
from matlens.stages.crops import box_geometry
from matlens.stages.materialnet import load, to_bytes
from tests.conftest import ROOT, run_cli

SHIPPED = ROOT / "flows" / "models" / "material.npz"


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    root = tmp_path_factory.mktemp("classes")
    simulate(root / "kitchen", "kitchen", frames=10, seed=41, fps=1.0, quiet=True)
    export_crops([root / "kitchen"], root / "crops", every=1, quiet=True)
    return root


def _det(i: int, cls: str, score: float, box=(10.0, 20.0, 50.0, 80.0)):
    x1, y1, x2, y2 = box
    hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose",
                       hypothesis=REGISTRY.new("vision_msgs/msg/ObjectHypothesis", class_id=cls, score=score))
    bbox = REGISTRY.new("vision_msgs/msg/BoundingBox2D", center=REGISTRY.new(
        "vision_msgs/msg/Pose2D", position=REGISTRY.new("vision_msgs/msg/Point2D", x=(x1 + x2) / 2, y=(y1 + y2) / 2)),
        size_x=x2 - x1, size_y=y2 - y1)
    return REGISTRY.new("vision_msgs/msg/Detection2D", results=[hyp], bbox=bbox, id=str(i))


def test_class_head_learns_reloads_and_keeps_the_materials(crops, tmp_path):
    records = crop_records([crops / "crops"])
    assert len({r["class_id"] for r in records}) >= 3 and all("frame_size" in r for r in records)
    model = load(SHIPPED.read_bytes())
    samples = class_features(model, records, quiet=True)
    classes = sorted(set(samples.label.tolist()))
    head, history = fit_head(samples, classes, samples, epochs=30, quiet=True)
    train_acc = (np.array(classes)[head_logits(head, samples).argmax(1)] == samples.label).mean()
    assert train_acc > 0.9 and history[-1]["loss"] < history[0]["loss"]
    meta = {**model.meta, "class_head": {"classes": classes, "threshold": 0.5, "temperature": 2.0,
                                         "inputs": samples.features.shape[1], "hidden": 128}}
    again = load(to_bytes(model.net, meta, head))
    # one record through the stage's own path: encode, geometry, predict
    import cv2
    r = records[0]
    im = cv2.imread(str(crops / "crops" / r["rgb"]))[..., ::-1]
    dm = cv2.imread(str(crops / "crops" / r["depth"]), cv2.IMREAD_UNCHANGED)
    rgb, depth = again.encode(im, dm, r["K"], r["box"])
    a, t = r["offset"]
    fx, fy, cx, cy = r["K"]
    geom = box_geometry(np.add(r["box"], [a, t, a, t]), (fx, fy, cx + a, cy + t), r["frame_size"][::-1], depth)
    z, zc, novel = again.predict(rgb[None], depth[None], geom[None])
    assert not novel[0]  # no max_distance in this head's metadata: nothing is novel
    assert np.allclose(z, model.logits(rgb[None], depth[None]), atol=1e-5)  # the materials are the material net's
    assert np.allclose(zc[0], head_logits(head, samples)[0] / 2.0, atol=1e-4)
    assert again.object_classes == classes and again.class_threshold == 0.5


def test_merged_heads_give_the_mean_of_their_logits(crops):
    """Heads from three seeds merged into one wider head: its logits are the members' mean, to
    float precision, on every crop; the members differ (else there was nothing to average)."""
    model = load(SHIPPED.read_bytes())
    samples = class_features(model, crop_records([crops / "crops"]), quiet=True)
    classes = sorted(set(samples.label.tolist()))
    members = [fit_head(samples, classes, None, epochs=5, seed=k, quiet=True)[0] for k in range(3)]
    each = np.stack([head_logits(h, samples) for h in members])
    assert np.abs(each[0] - each[1]).max() > 1e-3
    assert np.allclose(head_logits(merged(members), samples), each.mean(0), atol=1e-4)
    head, history = fit_heads(samples, classes, None, epochs=5, seed=0, members=3)
    assert np.allclose(head_logits(head, samples), each.mean(0), atol=1e-4)  # the same seeds, the same head
    assert [e["member"] for e in history] == [0] * 5 + [1] * 5 + [2] * 5


def test_cli_writes_a_model_with_both_heads_and_refuses_its_input(crops, tmp_path):
    out = tmp_path / "m.npz"
    proc = run_cli("train", "classes", str(crops / "crops"), "--model", str(SHIPPED), "--val", str(crops / "crops"),
                   "--epochs", "3", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    m = load(out.read_bytes())
    head = m.meta["class_head"]
    assert m.class_head is not None and "frozen" in head["backbone"] and head["temperature"] > 0
    assert 0 < m.max_distance < 1e9
    assert head["validation"]["n"] > 0 and head["members"] == 5 and len(head["history"]) == 3 * 5
    assert head["hidden"] == 128 * 5 and m.class_head.mlp[0].out_features == 128 * 5
    assert out.stat().st_size - SHIPPED.stat().st_size < 1e6
    proc = run_cli("train", "classes", str(crops / "crops"), "--model", str(out), "--out", str(out))
    assert proc.returncode == 2 and "input model" in proc.stderr


def test_classified_detection_hypotheses():
    classes = ["chair", "desk", "door", "poster"]
    sure = classified_detection(_det(1, "object", 0.8), np.log(np.array([0.05, 0.7, 0.2, 0.05])), 0.5, classes)
    names = [r.hypothesis.class_id for r in sure.results]
    assert names == ["desk", "door", "chair"][:CLASS_HYPOTHESES]
    assert sure.results[0].hypothesis.score == pytest.approx(0.8 * 0.7) and sure.id == "1"
    unsure = classified_detection(_det(2, "object", 0.5), np.log(np.array([0.3, 0.35, 0.2, 0.15])), 0.5, classes)
    assert unsure.results[0].hypothesis.class_id == UNKNOWN
    assert unsure.results[1].hypothesis.class_id == "desk"
    assert unsure.results[0].hypothesis.score == pytest.approx(0.5 * 0.35)
    # a head with a background class: never named; it lowers the scores, and `unknown` is among the objects
    bg = classified_detection(_det(4, "object", 1.0), np.log(np.array([0.05, 0.3, 0.05, 0.6])), 0.5,
                              ["chair", "desk", "door", "background"])
    assert [r.hypothesis.class_id for r in bg.results] == ["desk", "chair", "door"]
    assert bg.results[0].hypothesis.score == pytest.approx(0.3)
    novel = classified_detection(_det(5, "object", 0.7), np.log(np.array([0.9, 0.05, 0.03, 0.02])), 0.5, classes,
                                 novel=True)
    assert [(r.hypothesis.class_id, r.hypothesis.score) for r in novel.results] == [(UNKNOWN, pytest.approx(0.7))]
    yolo = _det(3, "chair", 0.9)
    assert classified_detection(yolo, np.zeros(4), 0.5, classes) is yolo  # a detector's own classes stay


def test_map_fuses_classes_weighted_by_detection_score():
    classes = ["chair", "desk", "door", "poster"]
    obj = MapObject(1, "object")
    assert obj.object_class(0.5) == ("object", 0.0)  # no class evidence: the detector's class
    for p, s in (([0.1, 0.8, 0.05, 0.05], 0.9), ([0.1, 0.8, 0.05, 0.05], 0.9), ([0.9, 0.05, 0.03, 0.02], 0.3)):
        det = _det(0, "object", s)
        votes = class_votes(classified_detection(det, np.log(np.array(p)), 0.5, classes), det)
        obj.vote(*votes)
    name, conf = obj.object_class(0.5)
    top3 = (0.8 + 0.1 + 0.05, 0.9 + 0.05 + 0.03)  # each observation's three hypotheses, renormalised
    assert name == "desk" and conf == pytest.approx((0.9 * 0.8 / top3[0] * 2 + 0.3 * 0.05 / top3[1]) / 2.1, abs=1e-6)
    assert obj.object_class(0.9) == (UNKNOWN, pytest.approx(conf))
    stranger = MapObject(2, "object")  # seen only in boxes unlike the training crops
    det = _det(0, "object", 0.8)
    stranger.vote(*class_votes(classified_detection(det, np.zeros(4), 0.5, classes, novel=True), det))
    assert stranger.object_class(0.5) == (UNKNOWN, 0.0)
    assert obj.object_class(0.5, 0.3)[0] == "desk"  # the head named its classes with 0.95 and more


def test_an_object_the_class_head_calls_background_is_unknown():
    """A wall patch: the head gives 97 % to `background` in every view, so the renormalised
    hypotheses alone would make it a confident door; below the mean objectness it is `unknown`,
    and one whole view among pieces keeps the class."""
    classes = ["chair", "desk", "door", "background"]
    patch, piece = MapObject(1, "object"), MapObject(2, "object")
    for _ in range(3):
        det = _det(0, "object", 0.5)
        votes = class_votes(classified_detection(det, np.log(np.array([0.005, 0.005, 0.02, 0.97])), 0.5, classes), det)
        assert votes[0]["door"] > 0.6 and votes[2] == pytest.approx(0.03)
        patch.vote(*votes)
        piece.vote(*votes)
    assert patch.object_class(0.5) == ("door", pytest.approx(0.02 / 0.03))  # without the check
    assert patch.object_class(0.5, 0.3)[0] == UNKNOWN
    det = _det(0, "object", 0.9)  # the same object seen whole once
    piece.vote(*class_votes(classified_detection(det, np.log(np.array([0.02, 0.02, 0.95, 0.01])), 0.5, classes), det))
    assert piece.object_class(0.5, 0.3)[0] == "door"  # mean objectness (1.5 x 0.03 + 0.9 x 0.99) / 2.4 = 0.39


def test_a_class_of_no_possible_size_is_unknown():
    """The RealSense frame's 0.24 x 0.16 x 0.16 m object, voted a confident refrigerator, is
    `unknown` (a refrigerator measures at least 1.66 m along its largest side, a third of that is
    0.55 m); the same votes on a 1.7 m object, or on a 0.6 m piece of one seen in part, keep the
    class; a 1.2 m `bottle` is refused from above; `class_size_ratio` 0 is the old answer."""
    classes = ["bottle", "cupboard", "refrigerator", "trash bin"]
    obj = MapObject(1, "object")
    det = _det(0, "object", 0.8)
    obj.vote(*class_votes(classified_detection(det, np.log(np.array([0.02, 0.08, 0.85, 0.05])), 0.5, classes), det))
    name, p = obj.object_class(0.5)
    assert name == "refrigerator" and p > 0.8
    ratio = Map.params[[q.name for q in Map.params].index("class_size_ratio")].default
    assert ratio == 3.0
    assert obj.object_class(0.5, 0.0, 0.24, ratio) == (UNKNOWN, pytest.approx(p))
    assert obj.object_class(0.5, 0.0, 1.7, ratio)[0] == "refrigerator"
    assert obj.object_class(0.5, 0.0, 0.6, ratio)[0] == "refrigerator"
    assert obj.object_class(0.5, 0.0, 0.24, 0.0)[0] == "refrigerator"
    least, most = largest_dimension("bottle")
    assert (least, most) == pytest.approx((0.25 * 0.85, 0.25 * 1.15))
    assert not plausible_size("bottle", 1.2, ratio) and plausible_size("bottle", 0.8, ratio)
    assert plausible_size("person", 25.0, ratio)  # a class of no known size (a YOLO model's) is never refused


def test_every_simulated_object_has_a_plausible_size_for_its_class():
    """The oracle is the simulator's own objects (their parts' extent, not the table they were
    drawn from): seen whole, each one's box, in its own axes and in the world's (turned by its
    yaw), passes the map's size check for its class, over every room and three seeds; and every
    class the simulator places has a size."""
    seen = set()
    for room in ROOMS:
        for seed in range(3):
            for o in build_room(room, seed).objects:
                seen.add(o.cls)
                world = np.ptp(o.corners(), axis=0)
                assert plausible_size(o.cls, float(max(o.size)), 3.0), (room, seed, o.cls, o.size)
                assert plausible_size(o.cls, float(max(world)), 3.0), (room, seed, o.cls, world)
    assert seen <= set(CLASS_SIZES) and len(seen) == len(CLASS_SIZES)


def _independent_table(gt: dict, det: dict, iou_min: float = 0.5) -> dict:
    """Per class TP / FP / AP by brute force: all detections of a class over all frames sorted by
    score, each takes the unmatched same-class countable box of its frame with the highest IoU;
    AP as the sum over recall steps of the best precision at that recall or beyond."""
    out = {}
    for cls in sorted({c for b in gt.values() for c in b.classes}):
        ranked = sorted(((float(b.scores[i]), t, i) for t, b in det.items() for i in range(len(b.ids))
                         if b.classes[i] == cls), key=lambda x: -x[0])
        n_gt = sum(1 for b in gt.values() for j, c in enumerate(b.classes) if c == cls and b.visible[j] >= 0.5
                   and min(b.xyxy[j, 2] - b.xyxy[j, 0], b.xyxy[j, 3] - b.xyxy[j, 1]) >= 32)
        used, flags = set(), []
        for _, t, i in ranked:
            g = gt[t]
            best, best_j = iou_min, None
            ok_any = False
            for j in range(len(g.ids)):
                big = g.visible[j] >= 0.5 and min(g.xyxy[j, 2] - g.xyxy[j, 0], g.xyxy[j, 3] - g.xyxy[j, 1]) >= 32
                v = iou_matrix(det[t].xyxy[i:i + 1], g.xyxy[j:j + 1])[0, 0]
                ok_any |= v >= iou_min and big
                if g.classes[j] == cls and big and (t, j) not in used and v >= best:
                    best, best_j = v, j
            if best_j is not None:
                used.add((t, best_j))
                flags.append(True)
            elif any(iou_matrix(det[t].xyxy[i:i + 1], g.xyxy)[0] >= iou_min) and not ok_any:
                continue  # overlaps only boxes too small or hidden to count
            else:
                flags.append(False)
        tp = np.cumsum(flags)
        prec = tp / np.arange(1, len(flags) + 1) if flags else np.zeros(0)
        rec = tp / n_gt if n_gt else np.zeros(0)
        ap, last = 0.0, 0.0
        for k in range(len(flags)):
            if flags[k]:
                ap += (rec[k] - last) * prec[k:].max()
                last = rec[k]
        out[cls] = {"tp": int(sum(flags)), "fp": int(len(flags) - sum(flags)), "ap": ap if n_gt else None}
    return out


def test_per_class_tables_match_an_independent_count(crops):
    log = read_files([crops / "kitchen" / "session.mcap"])
    rng = np.random.default_rng(3)
    names = sorted({c for b in log.gt_boxes.values() for c in b.classes})
    dets = {}
    for t, g in log.gt_boxes.items():
        xyxy = g.xyxy + rng.normal(0, 6, g.xyxy.shape)  # most still match, some do not
        xyxy[:, 2:] = np.maximum(xyxy[:, 2:], xyxy[:, :2] + 2)
        classes = [c if rng.random() < 0.8 else names[int(rng.integers(len(names)))] for c in g.classes]
        dets[t] = Boxes([str(i) for i in range(len(g.ids))], xyxy, classes, rng.random(len(g.ids)),
                        unsure=rng.random(len(g.ids)) < 0.1)
    log.detections = dets
    table, _ = eval_detection(log)
    want = _independent_table(log.gt_boxes, dets)
    assert not table["class_agnostic"] and len(want) >= 4
    for cls, w in want.items():
        got = table["classes"][cls]
        assert (got["tp"], got["fp"]) == (w["tp"], w["fp"]), cls
        assert (got["ap50"] is None and w["ap"] is None) or got["ap50"] == pytest.approx(w["ap"], abs=1e-9), cls
    rooms = thesis_table(table, {"per_object_class": {}})
    assert rooms["map50"] == pytest.approx(np.mean([w["ap"] for w in want.values() if w["ap"] is not None]))
    classes = eval_classes(log, dets, agnostic_matches(log, dets))
    right = sum(dets[t].classes[i] == log.gt_boxes[t].classes[j] for t, ps in agnostic_matches(log, dets).items()
                for i, j, _ in ps)
    assert classes["top_class_accuracy"] == pytest.approx(right / classes["boxes"])
    json.dumps(rooms)
    assert average_precision([0.9, 0.8], [True, False], 1) == 1.0
