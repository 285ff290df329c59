"""material: the material of every detected box, from its colour and aligned-depth crop.

One frame happens at each /matlens/detections message (the colour and depth with its log
time are required, the colour camera info is latched). Every detection gets one Material
(even a degenerate box, so the map can join by detection id): logits and softmax
probabilities over the model's classes, the top class as label, or `other` when the top
probability is below `threshold`, and that probability as confidence. A box the detector
scored below `min_score` is not put through the network: uniform probabilities (so `other`)
and the class `unknown` (the shipped flows skip what the map never maps, map.min_score).

Object classes: /matlens/detections/classified is the detections again (same ids and boxes)
with `results` (vision_msgs ObjectHypothesisWithPose) from the model's class head, best
first, each scored detection score x class probability (as a YOLO score is objectness x
class): the top CLASS_HYPOTHESES classes, and before them `unknown` (scored as the top class)
when the top probability is below the head's threshold. A head trained with a `background`
class (detections that are no whole object) never names it: its probability lowers the
scores (what AP ranks by), and `unknown` means unsure among the objects (the top class
below the threshold times 1 - p(background)). A box whose backbone features and geometry lie
farther from the training crops than the head's `max_distance` (mean squared standardised
input; real frames against renders) is `unknown` alone: its class would be a guess. A detection that already has a class
of its own (a YOLO model's; anything but `object`) keeps its results as they are, and so does
every detection when the model has no class head. The material stays on /matlens/materials.
The networks and
the model file are in stages/materialnet.py, the crop and depth encoding in stages/crops.py;
the crops of all frames of a runner batch go through the network together, on one thread by
default (at batch 1 two threads on a shared two-core machine ran ten times slower than one),
in onnxruntime on the CPU (`runtime`, stages/onnxgraph.py: three times torch's speed there,
from the graph kept between runs, without torch) and in torch on a GPU.
"""

from __future__ import annotations

import numpy as np

from matlens.schemas import REGISTRY
from matlens.schemas.topics import OTHER

from .base import Frame, Input, ModelError, Output, Param, Stage, StageError
from .geometry import box_corners
from .devices import DEVICES, torch_device
from .images import image_array
from .crops import box_geometry
from .modelfile import BACKGROUND
from .onnxgraph import onnx_model
from matlens.schemas.topics import UNKNOWN
from matlens.schemas.rosviz import image_annotations
from matlens.schemas.topics import BOX_MATERIALS, CLASSIFIED, COLOR, COLOR_INFO, DEPTH, DETECTION_ANNOTATIONS, DETECTIONS

RUNTIMES = ("auto", "onnxruntime", "torch")
DEFAULT_MODEL = "models/material.npz"  # relative paths are looked up in the cwd, then among the shipped files
CLASS_HYPOTHESES = 3    # object classes each classified detection carries
AGNOSTIC = ("", "object")  # detector classes that say nothing (the depth backend's)


class Material(Stage):
    name = "material"
    version = "5"  # 2: the model's crop shape and calibrated temperature; 3: /matlens/detections/annotations;
    # 4: /matlens/detections/classified (object classes) and the class in the annotations; 5: onnxruntime on the CPU
    stateless = True
    params = (
        Param("model", str, DEFAULT_MODEL, "material model (.npz from `matlens train material`)", file=True),
        Param("threshold", float, 0.5, "below this top probability the label is `other`", min=0.0, max=1.0),
        Param("min_score", float, 0.0, "boxes the detector scored below this are not examined: uniform "
              "material probabilities (`other`), class `unknown`", min=0.0, max=1.0),
        Param("batch", int, 8, "frames whose crops go through the network together", min=1),
        Param("threads", int, 1, "threads of the network (0: the runtime's default, every core; more than 1 is "
              "slower on a busy CPU)", min=0),
        Param("device", str, "auto", "where the networks run: auto (a GPU when torch sees one), cpu or cuda",
              choices=DEVICES),
        Param("runtime", str, "auto", "what runs the networks on the CPU: auto (onnxruntime, three times faster "
              "than torch there), onnxruntime or torch; a GPU is always torch's", choices=RUNTIMES),
        Param("rgb_topic", str, COLOR), Param("depth_topic", str, DEPTH), Param("info_topic", str, COLOR_INFO),
        Param("detections_topic", str, DETECTIONS),
    )

    def inputs(self) -> list[Input]:
        c = self.config
        return [Input(c["detections_topic"], trigger=True), Input(c["rgb_topic"]), Input(c["depth_topic"]),
                Input(c["info_topic"], latched=True)]

    def outputs(self) -> dict[str, str]:
        return {BOX_MATERIALS: "matlens_msgs/msg/MaterialArray", CLASSIFIED: "vision_msgs/msg/Detection2DArray",
                DETECTION_ANNOTATIONS: "foxglove_msgs/msg/ImageAnnotations"}

    def final_topics(self) -> set[str]:
        return set()  # every message is a frame's answer

    def setup(self) -> None:
        if not self.config["model"]:
            raise StageError("material.model must name a model file (the shipped one is models/material.npz)")
        device, runtime = torch_device(self.config["device"], "material"), self.config["runtime"]
        if runtime == "onnxruntime" and device != "cpu":
            raise StageError("material.runtime = \"onnxruntime\" runs on the CPU only; set material.device = "
                             "\"cpu\", or runtime = \"auto\" to use the GPU through torch")
        try:
            if device == "cpu" and runtime != "torch":  # no torch where the graph is kept (stages/onnxgraph.py)
                self.model = onnx_model(self.files["model"], self.config["threads"], self.derived)
            else:
                import torch

                from .materialnet import load

                if self.config["threads"]:
                    torch.set_num_threads(self.config["threads"])
                self.model = load(self.files["model"]).to(device)
        except ModelError as exc:
            raise StageError(f"material.model {self.config['model']} {exc}") from None

    def process(self, frame: Frame) -> list[Output]:
        return self.process_batch([frame])[0]

    def process_batch(self, frames: list[Frame]) -> list[list[Output]]:
        c, m = self.config, self.model
        rgbs, depths, geoms, chosen = [], [], [], []
        for f in frames:
            dets = f.messages[c["detections_topic"]].detections
            rgb = image_array(f.messages[c["rgb_topic"]])
            depth = image_array(f.messages[c["depth_topic"]])
            if depth.shape != rgb.shape[:2]:
                raise StageError(f"material needs depth aligned to colour: {c['depth_topic']} is "
                                 f"{depth.shape[1]}x{depth.shape[0]}, the colour {rgb.shape[1]}x{rgb.shape[0]}")
            info = f.messages.get(c["info_topic"])
            if info is None:
                raise StageError(f"material needs the colour camera info on {c['info_topic']}")
            k = np.asarray(info.k, dtype=np.float64)
            K = (k[0], k[4], k[2], k[5])
            chosen.append([detection_score(d) >= c["min_score"] for d in dets])
            for d, examined in zip(dets, chosen[-1]):
                if not examined:
                    continue
                box = box_corners(d.bbox)
                r, dd = m.encode(rgb, depth, K, box)
                rgbs.append(r)
                if m.reads_depth:  # an RGB network's depth crop only gives the box's geometry
                    depths.append(dd)
                geoms.append(box_geometry(box, K, rgb.shape, dd))
        logits, class_logits, novel = m.predict(np.stack(rgbs) if rgbs else np.zeros((0,)),
                                                np.stack(depths) if depths else None, np.array(geoms))
        unexamined = np.zeros(len(m.classes), np.float32)  # uniform: nothing known, so `other`
        out, start = [], 0
        for f, examined in zip(frames, chosen):
            dets = f.messages[c["detections_topic"]]
            mats, classified = [], []
            for d, seen in zip(dets.detections, examined):
                if not seen:
                    mats.append(material_msg(d.id, unexamined, c["threshold"], m.classes))
                    classified.append(d if class_logits is None else
                                      classified_detection(d, None, m.class_threshold, m.object_classes))
                    continue
                mats.append(material_msg(d.id, logits[start], c["threshold"], m.classes))
                classified.append(d if class_logits is None else classified_detection(
                    d, class_logits[start], m.class_threshold, m.object_classes, bool(novel[start])))
                start += 1
            msg = REGISTRY.new("matlens_msgs/msg/MaterialArray", header=dets.header, classes=list(m.classes),
                               materials=mats)
            cls_msg = REGISTRY.new("vision_msgs/msg/Detection2DArray", header=dets.header, detections=classified)
            out.append([Output(BOX_MATERIALS, msg), Output(CLASSIFIED, cls_msg),
                        Output(DETECTION_ANNOTATIONS, image_annotations(cls_msg, msg))])
        return out


def detection_score(det) -> float:
    """The detector's score of a box (1 for a detector that gives none)."""
    return float(det.results[0].hypothesis.score) if det.results else 1.0


def material_msg(detection_id: str, logits: np.ndarray, threshold: float, classes: list[str]):
    z = logits.astype(np.float64)
    p = np.exp(z - z.max())
    p /= p.sum()
    top = int(np.argmax(p))
    label = classes[top] if p[top] >= threshold else OTHER
    return REGISTRY.new("matlens_msgs/msg/Material", detection_id=detection_id, logits=logits.astype(np.float32),
                        probabilities=p.astype(np.float32), label=label, confidence=float(p[top]))


def classified_detection(det, logits: np.ndarray | None, threshold: float, classes: list[str], novel: bool = False):
    """A detection with the class head's hypotheses as its results (see the module docstring);
    a `novel` box (unlike anything the head was trained on) or one not examined (`logits`
    None: under `min_score`) gets `unknown` alone."""
    if det.results and det.results[0].hypothesis.class_id not in AGNOSTIC:
        return det  # a detector with classes of its own (YOLO): its classes stay
    score = detection_score(det)
    if novel or logits is None:
        hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose", hypothesis=REGISTRY.new(
            "vision_msgs/msg/ObjectHypothesis", class_id=UNKNOWN, score=score))
        return REGISTRY.new("vision_msgs/msg/Detection2D", header=det.header, results=[hyp], bbox=det.bbox, id=det.id)
    z = logits.astype(np.float64)
    p = np.exp(z - z.max())
    p /= p.sum()
    order = [k for k in np.argsort(-p, kind="stable") if classes[k] != BACKGROUND][:CLASS_HYPOTHESES]
    objectness = 1.0 - sum(float(p[k]) for k, c in enumerate(classes) if c == BACKGROUND)
    unsure = p[order[0]] < threshold * objectness  # unsure among the objects, whatever the background share
    names = ([UNKNOWN] if unsure else []) + [classes[k] for k in order]
    probs = ([p[order[0]]] if unsure else []) + [p[k] for k in order]
    results = [REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose", hypothesis=REGISTRY.new(
        "vision_msgs/msg/ObjectHypothesis", class_id=name, score=score * float(q))) for name, q in zip(names, probs)]
    return REGISTRY.new("vision_msgs/msg/Detection2D", header=det.header, results=results, bbox=det.bbox, id=det.id)
