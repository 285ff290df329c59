"""material: the material of every detected box, from its colour and aligned-depth crop.

One frame happens at each /matlens/detections message (the colour and depth with its log
time are required, the colour camera info is latched). Every detection gets one Material
(even a degenerate box, so the map can join by detection id): logits and softmax
probabilities over the model's classes, the top class as label, or `other` when the top
probability is below `threshold`, and that probability as confidence. The networks, the
crop and depth encoding and the model file are in stages/materialnet.py; the crops of all
frames of a runner batch go through the network together, on one torch thread by default
(at batch 1 two threads on a shared two-core machine ran ten times slower than one).
"""

from __future__ import annotations

import numpy as np
import torch

from matlens.schemas import REGISTRY
from matlens.schemas.topics import OTHER

from .base import Frame, Input, Output, Param, Stage, StageError
from .geometry import box_corners
from .images import image_array
from .materialnet import ModelError, load
from matlens.schemas.rosviz import image_annotations
from matlens.schemas.topics import BOX_MATERIALS, COLOR, COLOR_INFO, DEPTH, DETECTION_ANNOTATIONS, DETECTIONS

DEFAULT_MODEL = "models/material.npz"  # relative paths are looked up in the cwd, then among the shipped files


class Material(Stage):
    name = "material"
    version = "3"  # 2: the model's crop shape and calibrated temperature; 3: /matlens/detections/annotations
    stateless = True
    params = (
        Param("model", str, DEFAULT_MODEL, "material model (.npz from `matlens train material`)", file=True),
        Param("threshold", float, 0.5, "below this top probability the label is `other`", min=0.0, max=1.0),
        Param("batch", int, 8, "frames whose crops go through the network together", min=1),
        Param("threads", int, 1, "torch threads (0: torch's default; more than 1 is slower on a busy CPU)", min=0),
        Param("rgb_topic", str, COLOR), Param("depth_topic", str, DEPTH), Param("info_topic", str, COLOR_INFO),
        Param("detections_topic", str, DETECTIONS),
    )

    def inputs(self) -> list[Input]:
        c = self.config
        return [Input(c["detections_topic"], trigger=True), Input(c["rgb_topic"]), Input(c["depth_topic"]),
                Input(c["info_topic"], latched=True)]

    def outputs(self) -> dict[str, str]:
        return {BOX_MATERIALS: "matlens_msgs/msg/MaterialArray",
                DETECTION_ANNOTATIONS: "foxglove_msgs/msg/ImageAnnotations"}

    def final_topics(self) -> set[str]:
        return set()  # every message is a frame's answer

    def setup(self) -> None:
        if not self.config["model"]:
            raise StageError("material.model must name a model file (the shipped one is models/material.npz)")
        if self.config["threads"]:
            torch.set_num_threads(self.config["threads"])
        try:
            self.model = load(self.files["model"])
        except ModelError as exc:
            raise StageError(f"material.model {self.config['model']} {exc}") from None

    def process(self, frame: Frame) -> list[Output]:
        return self.process_batch([frame])[0]

    def process_batch(self, frames: list[Frame]) -> list[list[Output]]:
        c, m = self.config, self.model
        rgbs, depths, counts = [], [], []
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
            for d in dets:
                r, dd = m.encode(rgb, depth, K, box_corners(d.bbox))
                rgbs.append(r)
                depths.append(dd)
            counts.append(len(dets))
        logits = m.logits(np.stack(rgbs) if rgbs else np.zeros((0,)), np.stack(depths) if depths else np.zeros((0,)))
        out, start = [], 0
        for f, n in zip(frames, counts):
            dets = f.messages[c["detections_topic"]]
            mats = [material_msg(d.id, logits[start + i], c["threshold"], m.classes) for i, d in enumerate(dets.detections)]
            start += n
            msg = REGISTRY.new("matlens_msgs/msg/MaterialArray", header=dets.header, classes=list(m.classes),
                               materials=mats)
            out.append([Output(BOX_MATERIALS, msg), Output(DETECTION_ANNOTATIONS, image_annotations(dets, msg))])
        return out


def material_msg(detection_id: str, logits: np.ndarray, threshold: float, classes: list[str]):
    z = logits.astype(np.float64)
    p = np.exp(z - z.max())
    p /= p.sum()
    top = int(np.argmax(p))
    label = classes[top] if p[top] >= threshold else OTHER
    return REGISTRY.new("matlens_msgs/msg/Material", detection_id=detection_id, logits=logits.astype(np.float32),
                        probabilities=p.astype(np.float32), label=label, confidence=float(p[top]))
