"""Material data sets, training and cross-validation (`matlens dataset crops`, `train material`, `eval material`).

Data sets:
- Crops exported from sessions with ground truth (`export_crops`): every `every`-th frame,
  each /groundtruth/boxes box with visible_fraction >= 0.5 and both sides >= 32 px is cut out
  with a 25 % context margin at full resolution: colour PNG, depth PNG (16-bit millimetres)
  and a line of manifest.jsonl holding the material, the object instance (`session/object
  id`), session, frame, log time, object class, the box inside the crop, the intrinsics in
  crop pixels, the crop's offset in the frame and the frame's size (`frame_size`). Objects labelled
  `other` (fibre chairs, polyester screens) have no material to learn: training skips them, except a
  frozen head's with `--other-weight`, which teaches it to be unsure there (outlier exposure); the
  class head (flows/train/classes.py) learns their class. Training re-crops with its own margin (<= the
  export's).
- The Washington RGB-D Object layout (`category/instance/*_crop.png` + `*_depthcrop.png`,
  `*_loc.txt` for the crop's place in the 640 x 480 frame), grouped into materials by a TOML
  map of category -> material (models/washington_materials.toml by default; unmapped
  categories are skipped). Kinect intrinsics fx = fy = 570.3, centre (320, 240), as the
  dataset's own tools use; every 5th frame of each instance by default.

Training: AdamW with a cosine schedule, class-weighted cross-entropy (inverse class
frequency, so doors and desks do not drown posters), mirror flips (normal x negated) and
small shifts; validation split by object instance (never by frame: neighbouring frames of
one object are near copies), the checkpoint with the best mean per-class validation accuracy
is kept. Deterministic for a seed: torch.manual_seed, numpy Generator, one torch thread by
default. Cross-validation assigns object instances to folds round-robin within each
material after a seeded shuffle; per-class accuracy is the recall of each class in each test
fold, reported as mean +- std over the folds where that class occurs; fold models (and the
`--test` models, trained once on all of DATA and scored on held-out folders) keep their last
epoch, as there is no validation set to choose by. Per-object accuracy: an object's material
is the top class of the mean probability over all its crops.
"""

from __future__ import annotations

import math

import hashlib
import itertools
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tomllib

from matlens.schemas.topics import MATERIALS, OTHER
from matlens.stages.geometry import box_corners
from matlens.stages.crops import DEPTH_ENCODING, NORMAL_X, crop_box, encode, norm_constants
from matlens.stages.materialnet import ModelError, build, load, load_imagenet, loss, to_bytes
from matlens.stages.modelfile import ARCHS, EFFICIENTNETS, backbone_norm

from matlens.flows.analysis.realset import LABELS_FILE, read_labelled_set
from matlens.flows.errors import TrainError
from matlens.flows.progress import Progress, note
from matlens.flows.log.session import Session, file_digest, shipped_file, write_atomic
from matlens.schemas.topics import COLOR, COLOR_COMPRESSED, COLOR_INFO, DEPTH, DEPTH_COMPRESSED, GT_BOXES

CAMERA_IMAGES = {COLOR: COLOR, DEPTH: DEPTH, COLOR_COMPRESSED: COLOR, DEPTH_COMPRESSED: DEPTH}  # read as: raw topic

MANIFEST = "manifest.jsonl"
WASHINGTON_MAP = shipped_file("models/washington_materials.toml")
KINECT = (570.3, 570.3, 320.0, 240.0)
OTHER_LABEL = -1  # a crop whose truth is `other`: no material, loaded only where asked for


def save(path, net, meta: dict, class_head=None) -> None:
    """Write a checkpoint as `<path>.partial`, then rename: an interrupted training never
    leaves a half model where the old one was."""
    write_atomic(path, to_bytes(net, meta, class_head))



# ---- exporting crops --------------------------------------------------------------------

def export_crops(sessions: list[str | Path], out: Path, every: int = 3, margin: float = 0.25, min_visible: float = 0.5,
                 min_side: float = 32, quiet: bool = False) -> int:
    """Write crops of every ground-truth box of `sessions` into `out`; returns how many."""
    from matlens.stages.images import image_array

    from matlens.flows.log.reader import LogReader

    out = Path(out)
    if (out / MANIFEST).exists():
        raise TrainError(f"{out / MANIFEST} already exists; give a new folder for the crops.")
    opened = [Session.open(s) for s in sessions]
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    with open(out / f"{MANIFEST}.partial", "w") as manifest:
        for session in opened:
            progress = None if quiet else Progress(f"crops {session.name}", None)
            (out / session.name).mkdir(exist_ok=True)
            msgs = LogReader([session.mcap]).messages(topics=[*CAMERA_IMAGES, COLOR_INFO, GT_BOXES])
            seen_boxes = False
            for frame, (log_time, group) in enumerate(frame_groups(msgs, GT_BOXES)):
                seen_boxes = True
                if frame % every == 0 and COLOR in group and DEPTH in group and COLOR_INFO in group:
                    n += _crop_frame(session.name, frame, log_time, group, out, manifest, margin,
                                     min_visible, min_side, image_array)
                    if progress:
                        progress.update()
            if not seen_boxes:
                raise TrainError(f"session {session.name} has no {GT_BOXES}; crops need a session with ground truth "
                                "(`matlens simulate`).")
            if progress:
                progress.close()
    (out / f"{MANIFEST}.partial").replace(out / MANIFEST)
    return n


def frame_groups(msgs, trigger: str):
    """(log time, {topic: message}) for each log time that holds a `trigger` message; the
    camera info is latched (it is written once, not with every frame); compressed images are
    held under their raw topic."""
    group, group_time = {}, None
    for m in itertools.chain(msgs, [None]):
        if m is None or m.log_time != group_time:
            if trigger in group:
                yield group_time, group
            if m is None:
                return
            keep_info = group.get(COLOR_INFO)
            group, group_time = ({COLOR_INFO: keep_info} if keep_info is not None else {}), m.log_time
        group[CAMERA_IMAGES.get(m.topic, m.topic)] = m


def _crop_frame(session, frame, log_time, group, out, manifest, margin, min_visible, min_side, image_array) -> int:
    boxes = group[GT_BOXES].decode()
    rgb = image_array(group[COLOR].decode())
    depth = image_array(group[DEPTH].decode())
    k = np.asarray(group[COLOR_INFO].decode().k, dtype=np.float64)
    n = 0
    for b in boxes.boxes:
        sx, sy = b.bbox.size_x, b.bbox.size_y
        if b.visible_fraction < min_visible or min(sx, sy) < min_side:
            continue  # an `other` object (a fibre chair) is kept for the class head; material training skips it
        rec = {"material": b.material, "instance": f"{session}/{b.id}", "session": session, "frame": frame,
               "log_time": log_time, "class_id": b.class_id}
        _write_crop(out, f"{session}/{frame:05d}_{b.id}", rgb, depth, k, box_corners(b.bbox), margin, rec, manifest)
        n += 1
    return n


def _write_crop(out: Path, stem: str, rgb, depth, k, box, margin: float, rec: dict, manifest) -> None:
    """One crop's colour and depth PNGs and its manifest line (the box and intrinsics in crop pixels)."""
    a, t, c, d = crop_box(box, rgb.shape, margin)
    cv2.imwrite(str(out / f"{stem}_rgb.png"), np.ascontiguousarray(rgb[t:d, a:c, ::-1]))
    cv2.imwrite(str(out / f"{stem}_depth.png"), np.ascontiguousarray(depth[t:d, a:c]))
    rec = {"rgb": f"{stem}_rgb.png", "depth": f"{stem}_depth.png", **rec,
           "box": [box[0] - a, box[1] - t, box[2] - a, box[3] - t], "K": [k[0], k[4], k[2] - a, k[5] - t],
           "offset": [a, t], "frame_size": [int(rgb.shape[1]), int(rgb.shape[0])]}
    manifest.write(json.dumps(rec) + "\n")


UNSORTED = "unsorted"


def export_run_crops(session: str | Path, run: str, out: Path, every: int = 3, margin: float = 0.25,
                     min_side: float = 32, quiet: bool = False) -> int:
    """Crops of a run's detections (the real-session counterpart of `export_crops`), for labelling.

    Every `every`-th detection frame, each box at least `min_side` px on both sides is cut as
    the ground-truth export cuts it, into OUT/unsorted/, named by session, frame and detection
    id. Its manifest line has material "" (nobody has said yet) and the material stage's label
    and confidence as `predicted`, `confidence`. The user moves each crop's two PNGs into
    OUT/<material>/; load_samples then takes a crop's material from the folder it lies in."""
    from matlens.stages.images import image_array

    from matlens.flows.log.reader import LogReader
    from matlens.schemas.topics import BOX_MATERIALS, DETECTIONS

    out = Path(out)
    if (out / MANIFEST).exists():
        raise TrainError(f"{out / MANIFEST} already exists; give a new folder for the crops.")
    s = Session.open(session)
    reader = LogReader(s.log(run))
    (out / UNSORTED).mkdir(parents=True, exist_ok=True)
    progress = None if quiet else Progress(f"crops {s.name} {run}", None)
    n, seen = 0, False
    msgs = reader.messages(topics=[*CAMERA_IMAGES, COLOR_INFO, DETECTIONS, BOX_MATERIALS])
    with open(out / f"{MANIFEST}.partial", "w") as manifest:
        for frame, (log_time, group) in enumerate(frame_groups(msgs, DETECTIONS)):
            seen = True
            if frame % every or not (COLOR in group and DEPTH in group and COLOR_INFO in group):
                continue
            dets = group[DETECTIONS].decode(reader.registry).detections
            mats = group.get(BOX_MATERIALS)
            labels = {m.detection_id: (m.label, float(m.confidence))
                      for m in (mats.decode(reader.registry).materials if mats is not None else [])}
            rgb = image_array(group[COLOR].decode(reader.registry))
            depth = image_array(group[DEPTH].decode(reader.registry))
            k = np.asarray(group[COLOR_INFO].decode(reader.registry).k, dtype=np.float64)
            for d in dets:
                if min(d.bbox.size_x, d.bbox.size_y) < min_side:
                    continue
                label, conf = labels.get(d.id, ("", 0.0))
                name = f"{s.name}_{run}_{frame:05d}_{d.id}"
                rec = {"material": "", "predicted": label, "confidence": round(conf, 4),
                       "instance": f"{s.name}/{run}/{frame:05d}_{d.id}", "session": s.name, "run": run,
                       "frame": frame, "log_time": log_time,
                       "class_id": d.results[0].hypothesis.class_id if d.results else ""}
                _write_crop(out, f"{UNSORTED}/{name}", rgb, depth, k, box_corners(d.bbox), margin, rec, manifest)
                n += 1
            if progress:
                progress.update()
    if progress:
        progress.close()
    if not seen:
        raise TrainError(f"run {run} of {s.name} has no {DETECTIONS}; run a flow with a detect stage first.")
    (out / f"{MANIFEST}.partial").replace(out / MANIFEST)
    return n


# ---- loading data sets ------------------------------------------------------------------

@dataclass
class Samples:
    """Encoded crops, ready for the networks (float16 to halve the memory)."""

    rgb: np.ndarray       # N x 3 x S x S
    depth: np.ndarray     # N x 6 x S x S
    label: np.ndarray     # N, index into MATERIALS, or OTHER_LABEL
    instance: np.ndarray  # N object instance names
    size: int
    margin: float
    square: bool = False
    norm: str = "imagenet"

    def __len__(self) -> int:
        return len(self.label)

    def subset(self, idx) -> Samples:
        return Samples(self.rgb[idx], self.depth[idx], self.label[idx], self.instance[idx], self.size, self.margin,
                       self.square, self.norm)

    def digest(self) -> str:
        h = hashlib.blake2b(digest_size=16)
        for a in (self.rgb, self.depth, self.label, self.instance.astype("U")):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def load_samples(paths: list[str | Path], size: int = 64, margin: float = 0.15, materials_map: str | Path | None = None,
                 every: int = 5, quiet: bool = False, jitter: int = 0, seed: int = 0, square: bool = False,
                 norm: str = "imagenet", context: float = 0.0, other: bool = False) -> Samples:
    """Crops from exported crop folders and Washington RGB-D Object folders, encoded; with
    `other`, the crops whose truth is `other` too (label OTHER_LABEL).

    `jitter` adds that many more encodings of each exported crop with its box's sides moved by
    up to 10 % of its size (a detector's boxes are not the ground truth's) and, with `context`,
    its margin drawn from margin +- context (random crop scale and context)."""
    records = []  # (rgb path, depth path, K, box or None, material, instance)
    for p in paths:
        p = Path(p)
        if (p / MANIFEST).is_file():
            records += _manifest_records(p, other)
        elif p.is_dir() and any(p.glob("*/*/*_crop.png")):
            records += _washington(p, materials_map or WASHINGTON_MAP, every)
        else:
            raise TrainError(f"{p} holds neither {MANIFEST} (from `matlens dataset crops`) nor the Washington RGB-D "
                            "Object layout (category/instance/*_crop.png).")
    if not records:
        raise TrainError(f"no crops found in {', '.join(map(str, paths))}.")
    rng = np.random.default_rng(seed)
    copies = 1 + jitter
    n = len(records) * copies
    rgb = np.zeros((n, 3, size, size), np.float16)
    depth = np.zeros((n, 6, size, size), np.float16)
    progress = None if quiet else Progress("encode crops", len(records), unit="crops")
    for i, (rp, dp, K, box, _, _) in enumerate(records):
        im = cv2.imread(str(rp), cv2.IMREAD_COLOR)
        dm = cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
        if im is None or dm is None or dm.dtype != np.uint16 or dm.shape != im.shape[:2]:
            raise TrainError(f"{rp} or its depth {dp} is missing or not a colour PNG with a 16-bit depth PNG of its size.")
        im = im[..., ::-1]
        # a Washington crop is the whole image, with no context around it to add
        b0 = np.asarray(box if box is not None else (0, 0, im.shape[1], im.shape[0]), np.float64)
        for k in range(copies):
            b = b0 + (rng.uniform(-0.1, 0.1, 4) * np.tile(b0[2:] - b0[:2], 2) if k else 0.0)
            mg = max(0.0, margin + (rng.uniform(-context, context) if k else 0.0)) if box is not None else 0.0
            rgb[i * copies + k], depth[i * copies + k] = encode(im, dm, K, b, size, mg, square, norm)
        if progress:
            progress.update()
    if progress:
        progress.close()
    label = np.repeat(np.array([OTHER_LABEL if r[4] == OTHER else MATERIALS.index(r[4]) for r in records], np.int64),
                      copies)
    inst = np.repeat(np.array([r[5] for r in records]), copies)
    return Samples(rgb, depth, label, inst, size, margin, square, norm)


def _manifest_records(root: Path, other: bool = False) -> list:
    """Records of an exported crop folder. A crop the manifest leaves unlabelled (material "",
    from `dataset crops --run`) takes the material of the OUT/<material>/ folder it was moved to,
    and is skipped while it is still in unsorted/ (or deleted). Crops whose truth is `other`
    (labelled so, or moved to other/) are kept only with `other`."""
    kinds = MATERIALS + ((OTHER,) if other else ())
    sorted_into = {f.name: m for m in kinds if (root / m).is_dir() for f in (root / m).glob("*_rgb.png")}
    out = []
    for line in (root / MANIFEST).read_text().splitlines():
        r = json.loads(line)
        rgb, depth, material = root / r["rgb"], root / r["depth"], r["material"]
        if material == OTHER and not other:
            continue
        if material not in kinds:
            material = sorted_into.get(rgb.name)
            if material is None:
                continue
            rgb, depth = root / material / rgb.name, root / material / depth.name
        out.append((rgb, depth, r["K"], r["box"], material, r["instance"]))
    return out


def read_materials_map(path: str | Path) -> dict[str, str]:
    try:
        table = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise TrainError(f"cannot read the category -> material map {path}: {exc}.") from None
    mapping = table.get("materials", table)
    bad = {k: v for k, v in mapping.items() if v and v not in MATERIALS}
    if bad:
        k, v = next(iter(bad.items()))
        raise TrainError(f"{path}: category {k} maps to {v!r}, which is none of {', '.join(MATERIALS)} (or \"\" to skip).")
    return {k: v for k, v in mapping.items() if v}


def _washington(root: Path, map_path, every: int) -> list:
    mapping = read_materials_map(map_path)
    out = []
    for cat in sorted(d for d in root.iterdir() if d.is_dir()):
        if cat.name not in mapping:
            continue
        for inst in sorted(d for d in cat.iterdir() if d.is_dir()):
            for k, rp in enumerate(sorted(inst.glob("*_crop.png"))):
                if k % every:
                    continue
                dp = rp.with_name(rp.name[:-len("_crop.png")] + "_depthcrop.png")
                loc = rp.with_name(rp.name[:-len("_crop.png")] + "_loc.txt")
                x0 = y0 = None
                if loc.is_file():
                    try:
                        x0, y0 = (float(v) for v in loc.read_text().replace(",", " ").split()[:2])
                    except ValueError:
                        x0 = y0 = None
                if x0 is None:  # no location: assume the crop is centred in the frame
                    h, w = (cv2.imread(str(rp), cv2.IMREAD_UNCHANGED).shape + (0,))[:2]
                    x0, y0 = KINECT[2] - w / 2, KINECT[3] - h / 2
                K = (KINECT[0], KINECT[1], KINECT[2] - x0, KINECT[3] - y0)
                out.append((rp, dp, K, None, mapping[cat.name], f"{cat.name}/{inst.name}"))
    return out


# ---- splits -----------------------------------------------------------------------------

def instance_folds(samples: Samples, folds: int, seed: int) -> np.ndarray:
    """Fold number per sample: instances dealt round-robin within each material after a shuffle."""
    rng = np.random.default_rng(seed)
    fold_of = {}
    for c in np.unique(samples.label):
        insts = sorted(set(samples.instance[samples.label == c]))
        rng.shuffle(insts)
        start = int(rng.integers(folds))
        for i, inst in enumerate(insts):
            fold_of.setdefault(inst, (start + i) % folds)
    return np.array([fold_of[i] for i in samples.instance])


def validation_split(samples: Samples, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, validation indices), whole instances on one side."""
    if fraction <= 0:
        return np.arange(len(samples)), np.zeros(0, np.int64)
    folds = max(2, round(1 / fraction))
    f = instance_folds(samples, folds, seed)
    if len(set(f.tolist())) < 2:
        raise TrainError("the data holds too few object instances to keep some for validation; add data or pass --val-fraction 0.")
    v = int(np.bincount(f, minlength=folds).argmax()) if len(set(f)) < folds else 0  # few instances: a fold that has some
    return np.flatnonzero(f != v), np.flatnonzero(f == v)


# ---- training ---------------------------------------------------------------------------

@dataclass
class TrainConfig:
    arch: str = "ca"
    backbone: str = "resnet18"
    width: float = 0.25
    epochs: int = 8
    batch: int = 64
    lr: float = 3e-3
    weight_decay: float = 5e-4
    seed: int = 0
    threads: int = 1
    val_fraction: float = 0.2
    imagenet: str | None = None
    init: str | None = None       # a model file to fine-tune (its arch, backbone and width win)
    max_steps: int | None = None  # stop after this many steps (tests)
    classifier_lr: float = 0.1  # EfficientNet backbones: the ImageNet classifier layer's lr, times lr (0 freezes it)
    other_weight: float = 0.0  # a frozen head: weight of the outlier-exposure term on `other` crops (head_loss)


def _batch(samples: Samples, idx, rng: np.random.Generator | None):
    import torch

    rgb = torch.from_numpy(samples.rgb[idx].astype(np.float32))
    depth = torch.from_numpy(samples.depth[idx].astype(np.float32))
    if rng is not None:  # augment: mirror half, shift by up to 4 px, jitter brightness, contrast, white balance
        n = len(idx)
        flip = torch.from_numpy(rng.random(n) < 0.5)
        rgb[flip] = rgb[flip].flip(-1)
        depth[flip] = depth[flip].flip(-1)
        depth[flip, NORMAL_X] = -depth[flip, NORMAL_X]
        shift = max(1, samples.size // 16)
        dx, dy = (int(v) for v in rng.integers(-shift, shift + 1, 2))
        rgb, depth = torch.roll(rgb, (dy, dx), (2, 3)), torch.roll(depth, (dy, dx), (2, 3))
        mean, std = (torch.from_numpy(a / 255.0).view(1, 3, 1, 1) for a in norm_constants(samples.norm))
        x = rgb * std + mean  # 0..1
        grey = x.mean(1, keepdim=True)
        sat = torch.from_numpy(rng.uniform(0.6, 1.3, (n, 1, 1, 1)).astype(np.float32))
        x = grey + (x - grey) * sat
        gain = rng.uniform(0.7, 1.3, (n, 1, 1, 1)) * rng.uniform(0.9, 1.1, (n, 3, 1, 1))  # exposure, white balance
        bias = rng.uniform(-0.08, 0.08, (n, 1, 1, 1))
        x = x * torch.from_numpy(gain.astype(np.float32)) + torch.from_numpy(bias.astype(np.float32))
        x = x + torch.from_numpy(rng.normal(0, 1, (n, 1, 1, 1)).astype(np.float32)) * 0.02 * torch.randn_like(x)
        rgb = (x.clamp(0, 1) - mean) / std
    return rgb, depth, torch.from_numpy(samples.label[idx])


def imagenet_table(classes: list[str]) -> np.ndarray:
    """materials x 1000: 1 where models/imagenet_materials.toml maps an ImageNet class to a material."""
    from matlens.stages.efficientnet import imagenet_classes, shipped_model_file

    names = imagenet_classes()
    mapping = read_materials_map(shipped_model_file("imagenet_materials.toml"))
    table = np.zeros((len(classes), len(names)), np.float32)
    for i, name in enumerate(names):
        if mapping.get(name) in classes:
            table[classes.index(mapping[name]), i] = 1.0
    return table


def _start_efficientnet(net, backbone: str) -> None:
    """EfficientNet backbones: the RGB stream is the ImageNet classifier, the prior its table."""
    import torch

    from matlens.stages.efficientnet import imagenet_state

    variant = backbone.split("-")[1]
    try:
        net.rgb.load_state_dict(imagenet_state(variant), strict=True)
    except (FileNotFoundError, RuntimeError) as exc:
        raise TrainError(f"cannot start from the EfficientNet-{variant} ImageNet weights: {str(exc).splitlines()[0]}") from None
    if getattr(net, "prior", None) is not None:
        net.prior.table.copy_(torch.from_numpy(imagenet_table(list(MATERIALS))))


def fit_temperature(logits: np.ndarray, label: np.ndarray) -> float:
    """The temperature T minimising the negative log-likelihood of softmax(logits / T) (a grid in log T)."""
    z = logits.astype(np.float64)
    best, best_t = np.inf, 1.0
    for t in np.exp(np.linspace(np.log(0.25), np.log(8.0), 121)):
        y = z / t
        y = y - y.max(1, keepdims=True)
        nll = float(np.mean(np.log(np.exp(y).sum(1)) - y[np.arange(len(y)), label]))
        if nll < best:
            best, best_t = nll, float(t)
    return best_t


NOVEL_QUANTILE = 0.995  # of the held-out crops' novelty: beyond it a crop is unlike every render
SPREAD_FLOOR = 0.1  # of the median channel spread: the least spread a channel is standardised by


def frozen_backbone(cfg: TrainConfig) -> bool:
    """An `rgb` EfficientNet with even its classifier layer frozen: its features are a fixed
    function of the crop, computed once (`train_frozen`), and the model file names the wheel
    instead of holding its weights."""
    if cfg.init:  # fine-tuning a frozen model keeps it frozen
        return read_model(cfg.init).meta.get("frozen") == "rgb"
    return cfg.backbone in EFFICIENTNETS and cfg.arch == "rgb" and cfg.classifier_lr == 0


def _imagenet_features(net, samples: Samples, rng, quiet: bool, label: str):
    """(pooled features, ImageNet logits) of every crop through the frozen classifier, each
    crop augmented as `_batch` does when `rng` is given."""
    import torch

    pooled, logits = [], []
    progress = None if quiet else Progress(f"{label} features", len(samples), unit="crops")
    with torch.no_grad():
        for s in range(0, len(samples), 64):
            idx = np.arange(s, min(len(samples), s + 64))
            rgb = _batch(samples, idx, rng)[0]
            p = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(net.rgb.forward_features(rgb)[-1], 1), 1)
            pooled.append(p)
            logits.append(net.rgb._fc(p))
            if progress:
                progress.update(len(idx))
    if progress:
        progress.close()
    return torch.cat(pooled), torch.cat(logits)


def head_loss(logits, unsure_logits, label, weight, other_weight: float):
    """Class-weighted cross-entropy of `logits` over the crops that have a material, plus
    `other_weight` times the divergence of `unsure_logits` from the uniform distribution over
    those whose truth is `other` (outlier exposure, Hendrycks et al., ICLR 2019): a fibre chair
    has none of the ten materials, and the head must say so by being unsure, not learn the
    nearest material. `unsure_logits` carry no gradient to the prior's scale: novel crops get
    the prior alone, and it must stay as sure as the known crops make it."""
    import torch

    known = label >= 0
    value = logits.sum() * 0.0
    if bool(known.any()):
        value = value + torch.nn.functional.cross_entropy(logits[known], label[known], weight=weight)
    if other_weight > 0 and not bool(known.all()):
        z = unsure_logits[~known]
        value = value + other_weight * (torch.logsumexp(z, 1) - z.mean(1) - math.log(z.shape[1])).mean()
    return value


def train_frozen(samples: Samples, cfg: TrainConfig, val: Samples | None = None, quiet: bool = False, label: str = ""):
    """Train the head of a frozen EfficientNet `rgb` model on its cached features (each crop's
    `--jitter` copies augmented once): minutes where end-to-end training takes hours. The
    features' mean and spread become the model's standardisation, and the held-out crops'
    NOVEL_QUANTILE novelty its `max_distance` (without `val`, the training crops'): after
    fine-tuning on a user's real crops (`--init`), crops like theirs get the head."""
    import torch

    torch.manual_seed(cfg.seed)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    if cfg.init:  # its head is the start; the standardisation and the limit follow the new crops
        net = read_model(cfg.init).net.eval()
    else:
        net = build(cfg.arch, cfg.backbone, cfg.width, len(MATERIALS)).eval()
        _start_efficientnet(net, cfg.backbone)
    net.requires_grad_(False)
    net.max_distance.fill_(math.inf)
    net.head_temperature.fill_(1.0)
    name = label or cfg.arch
    f_tr, z_tr = _imagenet_features(net, samples, rng, quiet, name)
    f_va, z_va = _imagenet_features(net, val, None, quiet, f"{name} held-out") if val is not None and len(val) else (None, None)
    mean, std = f_tr.mean(0), f_tr.std(0)
    std = std.clamp_min(SPREAD_FLOOR * float(std.median()) + 1e-6)  # a channel dead on renders must not rule the novelty
    with torch.no_grad():  # a fine-tuned head keeps its answers under the new standardisation
        w, b = net.head.weight, net.head.bias
        b += w @ ((mean - net.feature_mean) / net.feature_std)
        w *= (std / net.feature_std)[None, :]
    net.feature_mean.copy_(mean)
    net.feature_std.copy_(std)
    trainable = list(net.head.parameters()) + [net.prior.scale]
    for v in trainable:
        v.requires_grad_(True)
    counts = np.bincount(samples.label[samples.label >= 0], minlength=len(MATERIALS)).astype(np.float64)
    weight = torch.tensor(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / max(1, (counts > 0).sum()), 0.0),
                          dtype=torch.float32)
    y_tr = torch.from_numpy(samples.label)
    known = val is not None and val.label >= 0  # the held-out crops scored: those that have a material
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    history, best, best_state, step = [], -1.0, None, 0
    for epoch in range(cfg.epochs):
        order = torch.from_numpy(rng.permutation(len(samples)))
        losses = []
        for s in range(0, len(order), cfg.batch):
            if cfg.max_steps is not None and step >= cfg.max_steps:
                break
            b = order[s:s + cfg.batch]
            logits = net.from_pooled(f_tr[b], z_tr[b])
            unsure = net.from_pooled(f_tr[b], z_tr[b], prior_grad=False) if cfg.other_weight > 0 else logits
            value = head_loss(logits, unsure, y_tr[b], weight, cfg.other_weight)
            opt.zero_grad()
            value.backward()
            opt.step()
            losses.append(float(value.detach()))
            step += 1
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else None, "steps": step}
        if f_va is not None:
            with torch.no_grad():
                scores = accuracy(val.label[known], net.from_pooled(f_va[known], z_va[known]).argmax(1).numpy())
            entry["val_accuracy"], entry["val_mean_class"] = scores["accuracy"], scores["mean_class"]
            if entry["val_mean_class"] > best:
                best, entry["best"] = entry["val_mean_class"], True
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        history.append(entry)
        if cfg.max_steps is not None and step >= cfg.max_steps:
            break
    if not quiet and history:
        note(f"{name}: {len(history)} epochs on cached features, last loss {history[-1]['loss']:.4f}"
             + (f", best held-out mean class {best * 100:.1f} %" if best >= 0 else ""))
    if best_state is not None:
        net.load_state_dict(best_state)
    with torch.no_grad():
        held = f_va if f_va is not None else f_tr
        net.max_distance.fill_(float(np.quantile(net.novelty(held).numpy(), NOVEL_QUANTILE)))
    return net.eval().requires_grad_(False), history


def train(samples: Samples, cfg: TrainConfig, val: Samples | None = None, quiet: bool = False, label: str = ""):
    """Train a network on `samples`; returns (net, history). With `val`, the best epoch's weights are kept."""
    import torch

    if frozen_backbone(cfg):
        return train_frozen(samples, cfg, val, quiet, label)
    torch.manual_seed(cfg.seed)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    net = read_model(cfg.init).net.train() if cfg.init else build(cfg.arch, cfg.backbone, cfg.width, len(MATERIALS))
    frozen = None
    if cfg.backbone in EFFICIENTNETS and hasattr(net, "rgb") and not cfg.init:
        # the ImageNet features stay as real photos made them (renders taught features that do not
        # transfer, shared/DESIGN.md); the classifier layer is fine-tuned slowly, the rest learns
        _start_efficientnet(net, cfg.backbone)
        frozen = net.rgb
        for name, v in net.rgb.named_parameters():
            v.requires_grad_(name.startswith("_fc.") and cfg.classifier_lr > 0)
    if cfg.imagenet and not cfg.init:
        try:
            state = torch.load(cfg.imagenet, map_location="cpu", weights_only=True)
            load_imagenet(net, state)
        except Exception as exc:  # torch.load's restricted unpickler raises many kinds for a foreign file
            raise TrainError(f"cannot use ImageNet weights {cfg.imagenet}: {(str(exc).splitlines() or [type(exc).__name__])[0]}.") from None
    counts = np.bincount(samples.label, minlength=len(MATERIALS)).astype(np.float64)
    weight = np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / max(1, (counts > 0).sum()), 0.0)
    weight = torch.tensor(weight, dtype=torch.float32)
    steps_per_epoch = max(1, int(np.ceil(len(samples) / cfg.batch)))
    total = steps_per_epoch * cfg.epochs if cfg.max_steps is None else min(cfg.max_steps, steps_per_epoch * cfg.epochs)
    slow = [v for k, v in net.named_parameters() if k.startswith("rgb._fc.") and frozen is not None and v.requires_grad]
    rest = [v for k, v in net.named_parameters() if v.requires_grad and not any(v is w for w in slow)]
    groups = [{"params": rest, "lr": cfg.lr}] + ([{"params": slow, "lr": cfg.lr * cfg.classifier_lr}] if slow else [])
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[g["lr"] for g in groups], total_steps=max(total, 2), pct_start=0.15)
    history, best, best_state, step = [], -1.0, None, 0
    for epoch in range(cfg.epochs):
        net.train()
        if frozen is not None:
            frozen.eval()  # batch norm keeps the ImageNet statistics
        progress = None if quiet else Progress(f"{label or cfg.arch} epoch {epoch + 1}/{cfg.epochs}", steps_per_epoch,
                                               unit="batches")
        order = rng.permutation(len(samples))
        losses = []
        for s in range(steps_per_epoch):
            if step >= total:
                break
            idx = order[s * cfg.batch:(s + 1) * cfg.batch]
            rgb, depth, y = _batch(samples, idx, rng)
            value = loss(cfg.arch, net(rgb, depth), y, weight)
            opt.zero_grad()
            value.backward()
            opt.step()
            sched.step()
            losses.append(float(value.detach()))
            step += 1
            if progress:
                progress.update()
        if progress:
            progress.close()
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else None, "steps": step}
        if val is not None and len(val):
            scores = accuracy(val.label, predict(net, val).argmax(1))
            entry["val_accuracy"], entry["val_mean_class"] = scores["accuracy"], scores["mean_class"]
            if entry["val_mean_class"] > best:
                best = entry["val_mean_class"]
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
                entry["best"] = True
        history.append(entry)
        if not quiet:
            extra = (f"  val acc {entry['val_accuracy'] * 100:.1f} %  mean class {entry['val_mean_class'] * 100:.1f} %"
                     if "val_accuracy" in entry else "")
            note(f"{label or cfg.arch} epoch {epoch + 1}: loss {entry['loss']:.4f}{extra}")
        if step >= total:
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    return net.eval(), history


def predict(net, samples: Samples, batch: int = 256) -> np.ndarray:
    """N x classes logits (the network in eval mode)."""
    import torch

    net.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(samples), batch):
            idx = np.arange(s, min(len(samples), s + batch))
            rgb, depth, _ = _batch(samples, idx, None)
            out.append(net(rgb, depth)[0].numpy())
    return np.concatenate(out) if out else np.zeros((0, len(MATERIALS)), np.float32)


# ---- scores -----------------------------------------------------------------------------

def accuracy(truth: np.ndarray, pred: np.ndarray) -> dict:
    """Overall accuracy, per-class recall (None where a class is absent), their mean, confusion."""
    k = len(MATERIALS)
    conf = np.zeros((k, k), np.int64)
    np.add.at(conf, (truth, pred), 1)
    rows = conf.sum(1)
    per_class = [float(conf[i, i] / rows[i]) if rows[i] else None for i in range(k)]
    present = [v for v in per_class if v is not None]
    return {"accuracy": float(np.trace(conf) / max(1, conf.sum())), "per_class": per_class,
            "mean_class": float(np.mean(present)) if present else 0.0, "confusion": conf.tolist(), "n": int(conf.sum())}


def per_object(samples: Samples, logits: np.ndarray) -> dict:
    """Accuracy over objects: an object's material is the top class of its crops' mean probability."""
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    names = sorted(set(samples.instance))
    truth, pred = [], []
    for name in names:
        m = samples.instance == name
        truth.append(int(samples.label[m][0]))
        pred.append(int(p[m].mean(0).argmax()))
    scores = accuracy(np.array(truth, np.int64), np.array(pred, np.int64))
    scores["wrong"] = [f"{n}: {MATERIALS[t]} as {MATERIALS[q]}" for n, t, q in zip(names, truth, pred) if t != q]
    return scores


def _summarise(folds: list[dict]) -> dict:
    k = len(MATERIALS)
    per_class = []
    for i in range(k):
        vals = [f["per_class"][i] for f in folds if f["per_class"][i] is not None]
        per_class.append({"mean": float(np.mean(vals)), "std": float(np.std(vals)), "folds": len(vals)} if vals else None)
    acc = [f["accuracy"] for f in folds]
    mc = [f["mean_class"] for f in folds]
    return {"per_class": dict(zip(MATERIALS, per_class)),
            "accuracy": {"mean": float(np.mean(acc)), "std": float(np.std(acc))},
            "mean_class": {"mean": float(np.mean(mc)), "std": float(np.std(mc))},
            "confusion": np.sum([f["confusion"] for f in folds], axis=0).tolist(), "folds": folds}


def cross_validate(data, folds: int = 5, archs=ARCHS, epochs: int = 6, size: int = 64, backbone: str = "resnet18",
                   width: float = 0.25, seed: int = 0, batch: int = 64, lr: float = 3e-3, threads: int = 1,
                   test=None, quiet: bool = False, max_steps: int | None = None) -> dict:
    """Per-class accuracy mean +- std per arch over `folds` splits by object instance.

    `data` is a Samples or a list of data folders. With `test` (Samples or folders), each arch is
    instead trained once on all of `data` and scored on `test` (held-out seeds or rooms)."""
    samples = data if isinstance(data, Samples) else load_samples(data, size, quiet=quiet)
    held = None if test is None else (test if isinstance(test, Samples) else load_samples(test, size, quiet=quiet))
    if folds < 2 and held is None:
        raise TrainError("--folds must be at least 2.")
    fold_of = None if held is not None else instance_folds(samples, folds, seed)
    if fold_of is not None and len(set(fold_of)) < folds:
        raise TrainError(f"the data hold too few object instances for {folds} folds.")
    result = {"archs": {}, "classes": list(MATERIALS), "folds": folds if held is None else 0,
              "samples": len(samples), "instances": len(set(samples.instance)),
              "test_samples": len(held) if held is not None else None,
              "test_instances": len(set(held.instance)) if held is not None else None,
              "config": {"epochs": epochs, "size": size, "backbone": backbone, "width": width, "seed": seed,
                         "batch": batch, "lr": lr}}
    for arch in archs:
        if arch not in ARCHS:
            raise TrainError(f"unknown arch {arch!r}; choose from {', '.join(ARCHS)}.")
        cfg = TrainConfig(arch=arch, backbone=backbone, width=width, epochs=epochs, batch=batch, lr=lr, seed=seed,
                          threads=threads, val_fraction=0.0, max_steps=max_steps)
        scores, objects = [], []
        splits = [(np.arange(len(samples)), None)] if held is not None else \
            [(np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f)) for f in range(folds)]
        started = time.time()
        for f, (tr, te) in enumerate(splits):
            net, _ = train(samples.subset(tr), cfg, quiet=quiet, label=f"{arch} fold {f + 1}/{len(splits)}")
            target = held if held is not None else samples.subset(te)
            logits = predict(net, target)
            scores.append(accuracy(target.label, logits.argmax(1)))
            objects.append(per_object(target, logits))
        result["archs"][arch] = {**_summarise(scores), "objects": _summarise(objects)["accuracy"],
                                 "seconds": round(time.time() - started, 1)}
    return result


def format_table(result: dict) -> str:
    """Thesis-style table (4.4/4.5): per-class accuracy mean +- std for each arch, then confusions."""
    archs = list(result["archs"])
    if result["folds"]:
        how = (f"{result['folds']}-fold cross-validation by object instance ({result['samples']} crops of "
               f"{result['instances']} objects)")
    else:
        how = (f"trained on {result['samples']} crops of {result['instances']} objects, tested on "
               f"{result.get('test_samples')} held-out crops of {result.get('test_instances')} objects")
    lines = [f"material accuracy, {how}", ""]
    lines.append(f"{'class':<11}" + "".join(f"{a:>16}" for a in archs))

    def cell(v):
        if v is None:
            return f"{'-':>16}"
        if not result["folds"]:  # one test set: no spread to show
            return f"{v['mean'] * 100:>14.1f}  "
        return f"{v['mean'] * 100:>8.1f} ± {v['std'] * 100:4.1f}" + "  "

    for i, name in enumerate(result["classes"]):
        lines.append(f"{name:<11}" + "".join(cell(result["archs"][a]["per_class"][name]) for a in archs))
    for key, title in (("mean_class", "mean class"), ("accuracy", "overall"), ("objects", "per object")):
        lines.append(f"{title:<11}" + "".join(cell(result["archs"][a][key]) for a in archs))
    for a in archs:
        lines += ["", f"confusion ({a}; rows: truth, columns: prediction)"]
        conf = np.array(result["archs"][a]["confusion"])
        short = [c[:5] for c in result["classes"]]
        lines.append(f"{'':<11}" + "".join(f"{s:>6}" for s in short))
        for name, row in zip(result["classes"], conf):
            if row.sum():
                lines.append(f"{name:<11}" + "".join(f"{v:>6}" for v in row))
    return "\n".join(lines)


# ---- shipped model ----------------------------------------------------------------------

def read_model(model_path: str | Path):
    """A model file, loaded (errors as one TrainError sentence)."""
    try:
        return load(Path(model_path).read_bytes())
    except OSError as exc:
        raise TrainError(f"cannot read model {model_path}: {exc.strerror}.") from None
    except ModelError as exc:
        raise TrainError(f"model {model_path} {exc}.") from None


def evaluate_model(model_path: str | Path, data, quiet: bool = False, threshold: float = 0.5) -> dict:
    """Per-crop and per-object scores of a model file on data folders, and how often it gives a
    material to what has none (`other_given_a_material`)."""
    model = read_model(model_path)
    samples = load_samples(data, model.size, model.margin, quiet=quiet, square=model.square, norm=model.norm, other=True)
    logits = predict(model.net, samples) / model.temperature
    known = samples.label >= 0
    mine = samples.subset(np.flatnonzero(known))
    return {"crops": accuracy(mine.label, logits[known].argmax(1)), "objects": per_object(mine, logits[known]),
            "other": other_given_a_material(samples.subset(np.flatnonzero(~known)), logits[~known], threshold)}


def other_given_a_material(samples: Samples, logits: np.ndarray, threshold: float) -> dict:
    """Of the crops (and objects: their crops' mean probability) whose truth is `other`, how many
    the model gives a material: top probability at or over `threshold`, the stage's cut."""
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= np.maximum(p.sum(1, keepdims=True), 1e-12)
    names = sorted(set(samples.instance))
    means = [p[samples.instance == n].mean(0) for n in names]
    given = [f"{n}: {MATERIALS[int(m.argmax())]} {m.max():.2f}" for n, m in zip(names, means) if m.max() >= threshold]
    return {"crops": len(samples), "crops_given": int((p.max(1) >= threshold).sum()) if len(p) else 0,
            "objects": len(names), "objects_given": len(given), "given": given}


# ---- command line -----------------------------------------------------------------------

def train_material_main(args) -> int:
    init = None
    if getattr(args, "init", None):  # fine-tuning: the network, crop size and margin are the model's own
        init = read_model(args.init)
        if list(init.classes) != list(MATERIALS):
            raise TrainError(f"model {args.init} has classes {', '.join(init.classes)}, not the ten materials; "
                             "it cannot be fine-tuned here.")
        m = init.meta
        args.arch, args.backbone, args.width, args.size, args.margin = (m["arch"], m["backbone"], float(m["width"]),
                                                                        init.size, init.margin)
    if args.lr is None:  # a tenth of the from-scratch rate keeps what the model knew
        args.lr = 3e-4 if init is not None else 3e-3
    finite = all(math.isfinite(v) for v in (args.width, args.margin, args.lr, args.val_fraction, args.other_weight))
    if (not finite or not 1 <= args.epochs <= 10_000 or not 32 <= args.size <= 512 or not 1 / 64 <= args.width <= 1
            or not 0 <= args.val_fraction < 1 or not 0 <= args.margin <= 1 or not 0 < args.lr <= 10
            or not 0 <= args.jitter <= 100 or not 0 <= args.other_weight <= 100):
        raise TrainError("--epochs must be within [1, 10000], --size [32, 512], --width [1/64, 1], --margin [0, 1], "
                         "--lr (0, 10], --jitter [0, 100], --val-fraction [0, 1) and --other-weight [0, 100], "
                         "all finite.")
    effnet = args.backbone in EFFICIENTNETS
    square = args.crop == "square" if args.crop else effnet
    norm = backbone_norm(args.backbone)
    load = dict(size=args.size, margin=args.margin, square=square, norm=norm)
    cfg = TrainConfig(arch=args.arch, backbone=args.backbone, width=args.width, epochs=args.epochs, batch=args.batch,
                      lr=args.lr, seed=args.seed, threads=args.threads, val_fraction=args.val_fraction,
                      imagenet=args.imagenet, classifier_lr=args.classifier_lr,
                      init=args.init if init is not None else None, other_weight=args.other_weight)
    other = args.other_weight > 0
    if other and not frozen_backbone(cfg):
        raise TrainError("--other-weight trains a frozen head only (--arch rgb --backbone efficientnet-lite0 "
                         "--classifier-lr 0, or --init on such a model); leave it out for this network.")
    donor = read_model(args.class_head) if args.class_head else init  # checked before the minutes of training
    if args.class_head and (donor.class_head is None or donor.meta.get("frozen") != "rgb"
                            or donor.meta.get("backbone") != args.backbone or not frozen_backbone(cfg)):
        raise TrainError(f"--class-head {args.class_head} must be a frozen {args.backbone} model with a class head, "
                         "and this training must be frozen too.")
    samples = load_samples(args.data, materials_map=args.materials_map, jitter=args.jitter, seed=args.seed,
                           context=args.context, other=other, **load)
    if args.val:  # held-out rooms: early stopping and the temperature
        tr, val = np.arange(len(samples)), load_samples(args.val, materials_map=args.materials_map, other=other, **load)
    else:
        tr, va = validation_split(samples, args.val_fraction, args.seed)
        val = samples.subset(va) if len(va) else None
    started = time.time()
    net, history = train(samples.subset(tr), cfg, val)
    temperature = 1.0
    if val is not None and len(val):
        val = val.subset(np.flatnonzero(val.label >= 0))  # calibrated on the crops that have a material
    if val is not None and len(val):
        if frozen_backbone(cfg):  # it calibrates the head's answers; novel crops keep the prior's own
            limit = float(net.max_distance)
            net.max_distance.fill_(math.inf)
            net.head_temperature.fill_(fit_temperature(predict(net, val), val.label))
            net.max_distance.fill_(limit)
        else:
            temperature = fit_temperature(predict(net, val), val.label)
    meta = {"arch": args.arch, "backbone": args.backbone, "width": args.width, "classes": list(MATERIALS),
            "size": args.size, "margin": args.margin, "crop": "square" if square else "box",
            "rgb_norm": norm, "depth_encoding": DEPTH_ENCODING, "temperature": temperature,
            "normalisation": {"rgb_mean": norm_constants(norm)[0].tolist(), "rgb_std": norm_constants(norm)[1].tolist(),
                              "rgb_scale": "0..255", "depth": "see stages/materialnet.py"},
            "command": "matlens " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
            "data": [str(d) for d in args.data], "val": [str(d) for d in args.val or []],
            "data_digest": samples.digest(), "samples": len(samples),
            "instances": len(set(samples.instance)), "seed": args.seed, "jitter": args.jitter,
            "context": args.context, "other_weight": args.other_weight,
            "other_crops": int((samples.label == OTHER_LABEL).sum()),
            "seconds": round(time.time() - started, 1), "history": history}
    if frozen_backbone(cfg):
        meta["frozen"] = "rgb"
        meta["max_distance"] = float(net.max_distance)
        meta["max_distance_quantile"] = NOVEL_QUANTILE
        meta["head_temperature"] = float(net.head_temperature)
    if effnet:
        from matlens.stages.modelfile import imagenet_source

        meta["initial_weights"] = imagenet_source(args.backbone.split("-")[1])
        meta["prior"] = ("ImageNet classifier probabilities summed per material through models/imagenet_materials.toml "
                         "(the `prior.table` array, materials x 1000)")
    elif args.imagenet:
        meta["initial_weights"] = {"file": str(args.imagenet),
                                   "sha256": hashlib.sha256(Path(args.imagenet).read_bytes()).hexdigest()}
    if init is not None:
        meta["init"] = {"model": str(args.init), "digest": file_digest(args.init), "command": init.meta.get("command"),
                        "data": init.meta.get("data")}
    class_head = None
    if donor is not None and frozen_backbone(cfg) and donor.class_head is not None:
        class_head, meta["class_head"] = donor.class_head, donor.meta["class_head"]  # it reads only the frozen stream
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save(out, net, meta, class_head)
    best = max((h.get("val_mean_class", -1) for h in history), default=-1)
    tail = f", best validation mean class accuracy {best * 100:.1f} %" if best >= 0 else ""
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, {args.arch} {args.backbone} x{args.width}{tail}, "
          f"temperature {meta.get('head_temperature', temperature):.2f})")
    return 0


def dataset_crops_main(args) -> int:
    if len(args.sessions) < 2:
        raise TrainError("give one or more sessions and then the output folder.")
    *sessions, out = args.sessions
    if args.every < 1 or args.margin < 0:
        raise TrainError("--every must be >= 1 and --margin >= 0.")
    if getattr(args, "run", None):
        if len(sessions) != 1:
            raise TrainError("--run names a run of one session: give one session and then the output folder.")
        n = export_run_crops(sessions[0], args.run, Path(out), args.every, args.margin)
        print(f"wrote {n} crops of run {args.run}'s detections to {Path(out) / UNSORTED}; move each crop's two PNGs "
              f"into {out}/<material>/, then `matlens train material {out} --init MODEL --out NEW`")
        return 0
    n = export_crops(sessions, Path(out), args.every, args.margin)
    print(f"wrote {n} crops from {len(sessions)} sessions to {out}")
    return 0


# ---- a hand-labelled real set ------------------------------------------------------------

CONFIDENT = 0.8  # wrong with at least this probability counts as confidently wrong


def evaluate_real(model_path: str | Path, folder: str | Path, threshold: float = 0.5) -> dict:
    """A model on the boxes of a labels.json, each cut and labelled exactly as the material stage does."""
    from matlens.stages.material import material_msg

    model = read_model(model_path)
    per_box = []
    for f in read_labelled_set(folder).frames:  # the loader eval detect uses too
        depth = f.depth_mm.astype(np.float32)  # millimetres, as the stage gets them
        enc = [model.encode(f.rgb, depth, f.intrinsics, b.box) for b in f.boxes]
        logits = model.logits(np.stack([e[0] for e in enc]), np.stack([e[1] for e in enc])) if enc else []
        novel = model.novel(np.stack([e[0] for e in enc])) if enc else None
        for i, (b, z) in enumerate(zip(f.boxes, logits)):
            m = material_msg("", z, threshold, model.classes)
            per_box.append({"frame": f.name, "box": list(b.box), "class": b.cls, "material": b.material,
                            "predicted": m.label, "confidence": round(float(m.confidence), 4),
                            "right": m.label == b.material, "novel": None if novel is None else bool(novel[i])})
    for b in per_box:
        b["confident_wrong"] = not b["right"] and b["confidence"] >= CONFIDENT
    per_material = {}
    for name in sorted({b["material"] for b in per_box}):
        mine = [b for b in per_box if b["material"] == name]
        per_material[name] = {"boxes": len(mine), "right": sum(b["right"] for b in mine),
                              "accuracy": sum(b["right"] for b in mine) / len(mine)}
    n = len(per_box)
    flags = [b["novel"] for b in per_box if b["novel"] is not None]
    return {"model": str(model_path), "boxes": n, "accuracy": sum(b["right"] for b in per_box) / max(1, n),
            "confident_wrong": sum(b["confident_wrong"] for b in per_box), "per_material": per_material,
            "novel": sum(flags) if flags else None, "per_box": per_box}


def format_real(r: dict) -> str:
    lines = [f"{'frame':<34} {'class':<14} {'material':<10} {'predicted':<10} {'p':>5}"]
    for b in r["per_box"]:
        mark = "" if b["right"] else ("  WRONG (confident)" if b["confident_wrong"] else "  wrong")
        lines.append(f"{b['frame'][-34:]:<34} {b['class'][:14]:<14} {b['material']:<10} {b['predicted']:<10} "
                     f"{b['confidence']:5.2f}{'  (prior: unlike the training crops)' if b.get('novel') else ''}{mark}")
    lines.append("")
    for name, m in r["per_material"].items():
        lines.append(f"{name:<10} {m['right']:>3}/{m['boxes']:<3} {m['accuracy'] * 100:5.1f} %")
    lines.append(f"{r['model']}: {r['accuracy'] * 100:.1f} % of {r['boxes']} boxes right, {r['confident_wrong']} "
                 f"confidently wrong (p >= {CONFIDENT}, {r['confident_wrong'] / max(1, r['boxes']) * 100:.1f} %)")
    if r.get("novel") is not None:
        lines.append(f"{r['novel']} of {r['boxes']} boxes lie beyond the training crops (the ImageNet prior answered "
                     "them alone); labelled crops of your own rooms (README, bring your own labels) move the limit")
    return "\n".join(lines)


def eval_material_main(args) -> int:
    """`matlens eval material DIR [--model M] [--json F]` on a labels.json, else
    `matlens eval material DATA --folds 5 [--arch ...] [--epochs ...] [--test ...] [--model M] [--json F] [--markdown F]`."""
    from matlens.flows.report.files import write_reports

    data = [args.data] if isinstance(args.data, (str, Path)) else list(args.data)
    if len(data) == 1 and (Path(data[0]) / LABELS_FILE).is_file():
        result = evaluate_real(args.model or shipped_file("models/material.npz"), data[0])
        text = format_real(result)
        print(text)
        write_reports(result, lambda _, markdown=False: f"```\n{text}\n```\n", args.json, args.markdown)
        return 0
    if args.model:
        result = evaluate_model(args.model, data)
        c, o, x = result["crops"], result["objects"], result["other"]
        text = "\n".join([f"{args.model}: {c['accuracy'] * 100:.1f} % of {c['n']} crops, "
                          f"{o['accuracy'] * 100:.1f} % of {o['n']} objects"] + [f"  wrong: {w}" for w in o["wrong"]]
                          + [f"  `other` given a material (p >= 0.5): {x['crops_given']} of {x['crops']} crops, "
                             f"{x['objects_given']} of {x['objects']} objects"] * bool(x["crops"])
                          + [f"  given: {g}" for g in x["given"]])
    else:
        archs = args.arch or list(ARCHS)
        archs = [a.strip() for item in ([archs] if isinstance(archs, str) else archs) for a in item.split(",") if a.strip()]
        result = cross_validate(data, folds=args.folds, archs=archs, epochs=args.epochs or 6, test=args.test)
        text = format_table(result)
    print(text)
    write_reports(result, lambda _, markdown=False: f"```\n{text}\n```\n", args.json, args.markdown)
    return 0
