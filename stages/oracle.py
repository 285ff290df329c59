"""oracle: ground-truth boxes as if a perfect detector and material classifier had seen them.

/groundtruth/boxes becomes /matlens/detections and /matlens/detections/classified (the same:
id = the ground-truth object id, class = the true class, score 1.0) and /matlens/materials (logits `confidence_logit` for the true material,
0 elsewhere; an object whose material is `other` gets uniform logits and label `other`). A flow
of oracle + slam pass-through + map thus measures the map stage alone. Boxes less visible than
`min_visible` or with a side under `min_size` pixels are left out, as a detector would miss them.
"""

from __future__ import annotations

import numpy as np

from matlens.schemas import REGISTRY
from matlens.schemas.topics import MATERIALS, OTHER

from .base import Frame, Input, Output, Param, Stage
from matlens.schemas.rosviz import image_annotations
from matlens.schemas.topics import BOX_MATERIALS, CLASSIFIED, DETECTION_ANNOTATIONS, DETECTIONS, GT_BOXES

class Oracle(Stage):
    name = "oracle"
    version = "3"  # 2: /matlens/detections/annotations; 3: /matlens/detections/classified
    stateless = True
    params = (
        Param("boxes_topic", str, GT_BOXES, "ground-truth boxes"),
        Param("min_visible", float, 0.5, "smallest visible fraction kept", min=0.0, max=1.0),
        Param("min_size", float, 32.0, "smallest box side kept, pixels", min=0.0),
        Param("confidence_logit", float, 8.0, "logit of the true material (others 0)", min=0.0),
    )

    def inputs(self) -> list[Input]:
        return [Input(self.config["boxes_topic"], trigger=True)]

    def outputs(self) -> dict[str, str]:
        return {DETECTIONS: "vision_msgs/msg/Detection2DArray", CLASSIFIED: "vision_msgs/msg/Detection2DArray",
                BOX_MATERIALS: "matlens_msgs/msg/MaterialArray",
                DETECTION_ANNOTATIONS: "foxglove_msgs/msg/ImageAnnotations"}

    def final_topics(self) -> set[str]:
        return set()  # every message is a frame's answer

    def process(self, frame: Frame) -> list[Output]:
        c = self.config
        gt = frame.messages[c["boxes_topic"]]
        dets, mats = [], []
        for box in gt.boxes:
            if box.visible_fraction < c["min_visible"] or min(box.bbox.size_x, box.bbox.size_y) < c["min_size"]:
                continue
            hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose",
                               hypothesis=REGISTRY.new("vision_msgs/msg/ObjectHypothesis", class_id=box.class_id,
                                                       score=1.0))
            dets.append(REGISTRY.new("vision_msgs/msg/Detection2D", header=gt.header, results=[hyp], bbox=box.bbox,
                                     id=box.id))
            mats.append(material_of(box.id, box.material, c["confidence_logit"]))
        det_msg = REGISTRY.new("vision_msgs/msg/Detection2DArray", header=gt.header, detections=dets)
        mat_msg = REGISTRY.new("matlens_msgs/msg/MaterialArray", header=gt.header, classes=list(MATERIALS), materials=mats)
        return [Output(DETECTIONS, det_msg), Output(CLASSIFIED, det_msg), Output(BOX_MATERIALS, mat_msg),
                Output(DETECTION_ANNOTATIONS, image_annotations(det_msg, mat_msg))]


def material_of(detection_id: str, material: str, logit: float):
    """A Material message that is sure of `material` (uniform when it is not one of the ten)."""
    logits = np.zeros(len(MATERIALS), np.float32)
    if material in MATERIALS:
        logits[MATERIALS.index(material)] = logit
    p = np.exp(logits - logits.max())
    p = (p / p.sum()).astype(np.float32)
    top = int(p.argmax())
    label = MATERIALS[top] if p[top] >= 0.5 else OTHER
    return REGISTRY.new("matlens_msgs/msg/Material", detection_id=detection_id, logits=logits, probabilities=p,
                        label=label, confidence=float(p[top]))
