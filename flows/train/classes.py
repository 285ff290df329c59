"""The object-class head of a material model (`matlens train classes`).

The material network stays as it was trained (its weights and its material predictions do not
change): the class head learns on top of its frozen backbone. Each ground-truth crop of
`matlens dataset crops` (those of `other` objects too: a fibre chair has a class) is cut with
the model's own `encode`, plus `jitter` copies with the box's sides moved by up to 10 % (a
detector's boxes are not the ground truth's); every level of both streams is average-pooled
and concatenated with the box geometry (stages/materialnet.py `box_geometry`), once, and the
head (one hidden layer) is trained on those vectors: AdamW, class-weighted cross-entropy
(inverse square root of the class frequency), the epoch with the best mean per-class accuracy
on the `--val` crops (held-out seeds) kept; `--members` heads from successive seeds (5 by default)
merged into one that gives their mean logits (one head's classes swing with its seed); then a
temperature fitted on them (NLL), so the
probabilities the stage writes are calibrated and the `unknown` threshold means what it says;
and `max_distance`, the 99.5th percentile of the held-out crops' distance from the training
crops (ClassHead.distance): a box beyond it (a real frame, unlike any render) is `unknown`.
The output file is the input model's arrays and metadata plus the head's (`class_head.*`) and
its metadata (`class_head`: classes, threshold, temperature, inputs, what was frozen, data,
history, validation scores).
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matlens.schemas.topics import UNKNOWN
from matlens.stages.crops import GEOMETRY, box_geometry
from matlens.stages.materialnet import ClassHead, pooled_levels, to_bytes
from matlens.stages.modelfile import BACKGROUND

from matlens.flows.errors import TrainError
from matlens.flows.log.session import write_atomic
from matlens.flows.progress import Progress, note
from matlens.flows.train.material import MANIFEST, fit_temperature, read_model


@dataclass
class ClassSamples:
    features: np.ndarray  # N x inputs (pooled backbone levels, then the geometry)
    label: np.ndarray     # N class names
    instance: np.ndarray  # N object instances


def crop_records(folders: list[str | Path]) -> list[dict]:
    """Ground-truth crops (manifest lines with an object class) of `dataset crops` folders."""
    out = []
    for root in map(Path, folders):
        if not (root / MANIFEST).is_file():
            raise TrainError(f"{root} holds no {MANIFEST}; give folders from `matlens dataset crops SESSION... OUT`.")
        for line in (root / MANIFEST).read_text().splitlines():
            r = json.loads(line)
            if r.get("run") or not r.get("class_id"):
                continue  # a run's detections (`--run`) carry the detector's class, not the truth
            r["root"] = root
            out.append(r)
    if not out:
        raise TrainError(f"no ground-truth crops with an object class in {', '.join(map(str, folders))}.")
    return out


class _Features:
    """Encoded crops in, the head's input vectors out, through the model's frozen backbone in batches."""

    def __init__(self, model, batch: int = 64):
        self.model, self.batch = model, batch
        self.pending, self.feats, self.labels, self.insts = [], [], [], []

    def add(self, rgb, depth, geom, label: str, instance: str) -> None:
        self.pending.append((rgb, depth, geom))
        self.labels.append(label)
        self.insts.append(instance)
        if len(self.pending) >= self.batch:
            self.flush()

    def flush(self) -> None:
        import torch

        if not self.pending:
            return
        r = torch.from_numpy(np.stack([p[0] for p in self.pending]))
        d = torch.from_numpy(np.stack([p[1] for p in self.pending]))
        with torch.no_grad():
            pooled = pooled_levels(self.model.net.levels(r, d)).numpy()
        self.feats.append(np.concatenate([pooled, np.stack([p[2] for p in self.pending])], 1))
        self.pending.clear()

    def samples(self) -> ClassSamples:
        self.flush()
        feats = np.concatenate(self.feats) if self.feats else np.zeros((0, len(GEOMETRY)), np.float32)
        return ClassSamples(feats.astype(np.float32), np.array(self.labels), np.array(self.insts))


def class_features(model, records: list[dict], jitter: int = 0, seed: int = 0, batch: int = 64,
                   quiet: bool = False) -> ClassSamples:
    """The class head's input of every crop (and `jitter` moved-box copies), through the
    model's frozen backbone."""
    rng = np.random.default_rng(seed)
    out = _Features(model, batch)
    progress = None if quiet else Progress("class features", len(records), unit="crops")
    for rec in records:
        root = rec["root"]
        im = cv2.imread(str(root / rec["rgb"]), cv2.IMREAD_COLOR)
        dm = cv2.imread(str(root / rec["depth"]), cv2.IMREAD_UNCHANGED)
        if im is None or dm is None or dm.dtype != np.uint16 or dm.shape != im.shape[:2]:
            raise TrainError(f"{root / rec['rgb']} or its depth is missing or not a colour PNG with a 16-bit depth PNG.")
        im = im[..., ::-1]
        a, t = rec.get("offset", (0, 0))
        w, h = rec.get("frame_size", (im.shape[1] + a, im.shape[0] + t))
        fx, fy, cx, cy = rec["K"]
        b0 = np.asarray(rec["box"], np.float64)
        for k in range(1 + jitter):
            b = b0 + (rng.uniform(-0.1, 0.1, 4) * np.tile(b0[2:] - b0[:2], 2) if k else 0.0)
            b = np.clip(b, [-a, -t, -a, -t], [w - a, h - t, w - a, h - t])  # a moved box stays in its frame
            rgb, depth = model.encode(im, dm, (fx, fy, cx, cy), b)
            geom = box_geometry(b + [a, t, a, t], (fx, fy, cx + a, cy + t), (h, w), depth)
            out.add(rgb, depth, geom, rec["class_id"], rec.get("instance", ""))
        if progress:
            progress.update()
    if progress:
        progress.close()
    return out.samples()


NOVEL_QUANTILE = 0.995  # of the held-out crops' distances: beyond it a box is unlike the training data
MATCH = 0.5  # a detection with IoU >= MATCH takes the object's class; one below it with every object is background


def detection_features(model, sessions: list[str | Path], run: str, background: float = 0.3, seed: int = 0,
                       quiet: bool = False) -> ClassSamples:
    """The class head's input of a run's detections on sessions with ground truth, cut as the
    material stage cuts them: a detection matched to a ground-truth box (IoU >= MATCH) has that
    object's class, any other is BACKGROUND (a piece of an object or of a wall, two objects in
    one box: not a box the detector should score high; each kept with probability
    `background`, as they outnumber the objects). Its probability then lowers the score of
    such boxes, which is what AP ranks by."""
    from matlens.flows.analysis.runlog import iou_matrix
    from matlens.flows.log.reader import LogReader
    from matlens.flows.log.session import Session
    from matlens.flows.train.material import frame_groups
    from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH, DETECTIONS, GT_BOXES
    from matlens.stages.geometry import box_corners
    from matlens.stages.images import image_array

    rng = np.random.default_rng(seed)
    out = _Features(model)
    for path in sessions:
        s = Session.open(path)
        if run not in s.runs():
            raise TrainError(f"session {s.name} has no run {run!r}; run a flow with the detect stage first.")
        reader = LogReader(s.log(run))
        msgs = reader.messages(topics=[COLOR, DEPTH, COLOR_INFO, DETECTIONS, GT_BOXES])
        progress = None if quiet else Progress(f"detections {s.name}", None)
        for log_time, group in frame_groups(msgs, DETECTIONS):
            if not all(k in group for k in (COLOR, DEPTH, COLOR_INFO, GT_BOXES)):
                continue
            dets = group[DETECTIONS].decode(reader.registry).detections
            gt = group[GT_BOXES].decode(reader.registry).boxes
            if not dets:
                continue
            rgb = image_array(group[COLOR].decode(reader.registry))
            depth = image_array(group[DEPTH].decode(reader.registry))
            k = np.asarray(group[COLOR_INFO].decode(reader.registry).k, dtype=np.float64)
            K = (k[0], k[4], k[2], k[5])
            boxes = np.array([box_corners(d.bbox) for d in dets], np.float64)
            truth = np.array([box_corners(b.bbox) for b in gt], np.float64).reshape(-1, 4)
            iou = iou_matrix(boxes, truth)
            for i, box in enumerate(boxes):
                best = int(iou[i].argmax()) if len(gt) else -1
                top = float(iou[i, best]) if best >= 0 else 0.0
                if top < MATCH and rng.random() >= background:
                    continue
                r, d = model.encode(rgb, depth, K, box)
                g = box_geometry(box, K, rgb.shape, d)
                if top >= MATCH:
                    out.add(r, d, g, gt[best].class_id, f"{s.name}/{gt[best].id}")
                else:
                    out.add(r, d, g, BACKGROUND, f"{s.name}/background")
            if progress:
                progress.update()
        if progress:
            progress.close()
    return out.samples()


def _merge(*parts: ClassSamples | None) -> ClassSamples | None:
    parts = [p for p in parts if p is not None and len(p.label)]
    if not parts:
        return None
    return ClassSamples(np.concatenate([p.features for p in parts]), np.concatenate([p.label for p in parts]),
                        np.concatenate([p.instance for p in parts]))


def fit_head(train: ClassSamples, classes: list[str], val: ClassSamples | None, epochs: int = 60, hidden: int = 128,
             lr: float = 3e-3, seed: int = 0, quiet: bool = False, balance: float = 0.5):
    """(head, history): the class head trained on pre-computed features."""
    import torch
    from torch.nn import functional as F

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(train.features)
    y = torch.from_numpy(np.array([classes.index(c) for c in train.label], np.int64))
    head = ClassHead(x.shape[1], hidden, len(classes))
    head.mean.copy_(x.mean(0))
    head.std.copy_(x.std(0).clamp_min(1e-4))
    counts = np.bincount(y.numpy(), minlength=len(classes)).astype(np.float64)
    weight = torch.tensor(np.where(counts > 0, np.maximum(counts, 1) ** -balance, 0.0), dtype=torch.float32)
    weight *= len(classes) / weight.sum()
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    vy = None if val is None else np.array([classes.index(c) if c in classes else -1 for c in val.label])
    history, best, best_state = [], -1.0, None
    for epoch in range(epochs):
        head.train()
        order = torch.from_numpy(rng.permutation(len(y)))
        losses = []
        for s in range(0, len(y), 128):
            idx = order[s:s + 128]
            value = F.cross_entropy(head(x[idx]), y[idx], weight=weight)
            opt.zero_grad()
            value.backward()
            opt.step()
            losses.append(value.item())
        sched.step()
        entry = {"epoch": epoch + 1, "loss": round(float(np.mean(losses)), 5)}
        if val is not None:
            scores = class_scores(vy, head_logits(head, val).argmax(1), len(classes))
            entry.update(val_accuracy=scores["accuracy"], val_mean_class=scores["mean_class"])
            if scores["mean_class"] > best:
                best, best_state = scores["mean_class"], {k: v.clone() for k, v in head.state_dict().items()}
        history.append(entry)
    if best_state is not None:
        head.load_state_dict(best_state)
    if not quiet:
        note(f"class head: {len(classes)} classes, {len(y)} crops, best validation mean class "
             f"{best * 100:.1f} %" if best >= 0 else f"class head: {len(classes)} classes, {len(y)} crops")
    return head.eval(), history


def fit_heads(train: ClassSamples, classes: list[str], val: ClassSamples | None, epochs: int = 60,
              hidden: int = 128, seed: int = 0, members: int = 1):
    """(head, history): `members` heads trained from seeds seed, seed + 1, ... and merged into
    one whose logits are their mean (history: every member's epochs, each with its `member`).
    One head's classes swing with its seed (the epoch that wins on the held-out mean class, the
    dropout), most of all on views the renders hold few of; the mean of several swings less.
    The merged head is the same module, `members` times wider."""
    heads, history = [], []
    for k in range(members):
        head, epochs_seen = fit_head(train, classes, val, epochs, hidden, seed=seed + k, quiet=members > 1)
        heads.append(head)
        history += [dict(e, member=k) for e in epochs_seen]
    head = merged(heads)
    if members > 1:
        best = [max((e.get("val_mean_class", -1.0) for e in history if e["member"] == k), default=-1.0)
                for k in range(members)]
        line = f"class head: {members} heads of {len(classes)} classes merged, {len(train.label)} crops"
        if val is not None:
            vy = np.array([classes.index(c) if c in classes else -1 for c in val.label])
            mean_class = class_scores(vy, head_logits(head, val).argmax(1), len(classes))["mean_class"]
            line += (f", validation mean class {mean_class * 100:.1f} % (each head's best: "
                     f"{', '.join(f'{b * 100:.1f}' for b in best)} %)")
        note(line)
    return head, history


def merged(heads: list):
    """One ClassHead computing the mean of the heads' logits: their hidden layers side by side,
    the output layer's weights divided by their number and its biases averaged (exact: the
    dropout is off at inference)."""
    import torch

    if len(heads) == 1:
        return heads[0]
    first = heads[0]
    inputs, hidden = first.mlp[0].in_features, first.mlp[0].out_features
    out = ClassHead(inputs, hidden * len(heads), first.mlp[3].out_features)
    with torch.no_grad():
        out.mean.copy_(first.mean)
        out.std.copy_(first.std)
        out.mlp[0].weight.copy_(torch.cat([h.mlp[0].weight for h in heads]))
        out.mlp[0].bias.copy_(torch.cat([h.mlp[0].bias for h in heads]))
        out.mlp[3].weight.copy_(torch.cat([h.mlp[3].weight for h in heads], dim=1) / len(heads))
        out.mlp[3].bias.copy_(torch.stack([h.mlp[3].bias for h in heads]).mean(0))
    return out.eval()


def head_logits(head, samples: ClassSamples):
    import torch

    with torch.no_grad():
        return head(torch.from_numpy(samples.features)).numpy()


def class_scores(truth: np.ndarray, pred: np.ndarray, k: int) -> dict:
    """Accuracy and mean per-class recall over the crops whose class the head knows (truth >= 0)."""
    known = truth >= 0
    t, p = truth[known], pred[known]
    recalls = [float((p[t == c] == c).mean()) for c in range(k) if (t == c).any()]
    return {"accuracy": float((t == p).mean()) if len(t) else 0.0, "mean_class": float(np.mean(recalls)) if recalls else 0.0,
            "n": int(len(t)), "unseen_class": int((~known).sum())}


def train_classes_main(args) -> int:
    if Path(args.out).resolve() == Path(args.model).resolve():
        raise TrainError(f"--out {args.out} is the input model; write the new model to another file.")
    if not 1 <= args.epochs <= 10_000 or not 0 <= args.jitter <= 100 or not 0 <= args.threshold <= 1:
        raise TrainError("--epochs must be within [1, 10000], --jitter [0, 100] and --threshold [0, 1].")
    import torch

    torch.set_num_threads(1)  # deterministic, and polite on a shared machine
    model = read_model(args.model)
    started = time.time()
    train = _merge(class_features(model, crop_records(args.data), args.jitter, args.seed) if args.data else None,
                   detection_features(model, args.detections, args.run, seed=args.seed) if args.detections else None)
    # the held-out crops with moved boxes too: the temperature is for the detector's boxes, not only the truth's
    val = _merge(class_features(model, crop_records(args.val), args.jitter, args.seed + 1) if args.val else None,
                 detection_features(model, args.val_detections, args.run, seed=args.seed + 1)
                 if args.val_detections else None)
    if train is None:
        raise TrainError("no training samples: give crop folders and/or --detections sessions with ground truth.")
    classes = sorted(set(train.label.tolist()))
    if UNKNOWN in classes:
        raise TrainError(f"the crops have an object class named {UNKNOWN!r}, which the head keeps for unsure boxes.")
    head, history = fit_heads(train, classes, val, args.epochs, args.hidden, seed=args.seed, members=args.members)
    temperature, scores = 1.0, None
    if val is not None:
        known = np.isin(val.label, classes)
        z = head_logits(head, val)
        vy = np.array([classes.index(c) if c in classes else -1 for c in val.label])
        if known.any():
            temperature = fit_temperature(z[known], vy[known])
        scores = class_scores(vy, z.argmax(1), len(classes))
        p = np.exp((z - z.max(1, keepdims=True)) / temperature)
        p /= p.sum(1, keepdims=True)
        sure = p.max(1) >= args.threshold
        scores["unknown_share"] = float(1 - sure.mean())
        scores["accuracy_sure"] = float((z.argmax(1) == vy)[sure].mean()) if sure.any() else None
    # a box farther from the training crops than 99.5 % of the held-out ones is novel: `unknown`
    held = val if val is not None else train
    with torch.no_grad():
        max_distance = float(np.quantile(head.distance(torch.from_numpy(held.features)).numpy(), NOVEL_QUANTILE))
    meta = dict(model.meta)
    meta["class_head"] = {
        "classes": classes, "threshold": args.threshold, "temperature": temperature, "max_distance": max_distance,
        "max_distance_quantile": NOVEL_QUANTILE,
        "inputs": int(train.features.shape[1]), "hidden": args.hidden * args.members, "members": args.members,
        "geometry": list(GEOMETRY),
        "features": "every level of both streams average-pooled, then the box geometry",
        "backbone": "frozen: the material network's own weights, unchanged; only the class head was trained",
        "command": "matlens " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
        "data": [str(d) for d in args.data], "val": [str(d) for d in args.val or []],
        "detections": [str(d) for d in args.detections or []],
        "val_detections": [str(d) for d in args.val_detections or []], "run": args.run,
        "background": BACKGROUND if BACKGROUND in classes else None,
        "samples": len(train.label), "instances": len(set(train.instance.tolist())), "jitter": args.jitter,
        "seed": args.seed, "seconds": round(time.time() - started, 1), "history": history, "validation": scores}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, to_bytes(model.net, meta, head))
    extra = "" if scores is None else (f", validation {scores['accuracy'] * 100:.1f} % of {scores['n']} crops "
                                       f"(mean class {scores['mean_class'] * 100:.1f} %), unknown "
                                       f"{scores['unknown_share'] * 100:.1f} %")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, class head of {len(classes)} classes, "
          f"temperature {temperature:.2f}{extra})")
    return 0
