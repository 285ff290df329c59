"""What ROS tools draw without matlens: transforms for /tf, markers of the map and objects for
RViz and Foxglove's 3D panel, annotations of the boxes for Foxglove's image panel.

Each builder takes matlens' own messages (poses, VoxelLabels, ObjectArray, Detection2DArray,
MaterialArray) and returns the standard one, so the stages that own the data add them as extra
channels without changing what they compute.
"""

from __future__ import annotations

import numpy as np

from .messages import matrix_to_quat, point
from .registry import REGISTRY
from .topics import MATERIAL_COLORS, OTHER

NEUTRAL = (230, 230, 230)  # the colour of a box whose material is not known


def transform(hdr, child: str, T: np.ndarray):
    """geometry_msgs/TransformStamped: `child` in `hdr.frame_id` is the 4 x 4 transform T."""
    q = matrix_to_quat(T[:3, :3])
    return REGISTRY.new(
        "geometry_msgs/msg/TransformStamped", header=hdr, child_frame_id=child,
        transform=REGISTRY.new("geometry_msgs/msg/Transform",
                               translation=REGISTRY.new("geometry_msgs/msg/Vector3", x=float(T[0, 3]),
                                                        y=float(T[1, 3]), z=float(T[2, 3])),
                               rotation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])))


def tf_message(*transforms):
    return REGISTRY.new("tf2_msgs/msg/TFMessage", transforms=list(transforms))


def rgba(rgb, a: float = 1.0):
    """std_msgs/ColorRGBA of a 0-255 RGB triple."""
    return REGISTRY.new("std_msgs/msg/ColorRGBA", r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=float(a))


def _marker(hdr, ns: str, mid: int, kind: int, **fields):
    if "pose" not in fields:
        fields["pose"] = REGISTRY.new("geometry_msgs/msg/Pose", orientation=REGISTRY.new(
            "geometry_msgs/msg/Quaternion", w=1.0))
    return REGISTRY.new("visualization_msgs/msg/Marker", header=hdr, ns=ns, id=int(mid), type=kind, **fields)


def _cubes(hdr, ns: str, centres: np.ndarray, colours: np.ndarray, size: float):
    """One CUBE_LIST: a cube per centre, a colour per cube (0-255 RGB rows). The points and colours
    are N x 3 and N x 4 arrays, which CDR writes as one block each (a snapshot of 200,000 voxels
    as Point and ColorRGBA objects took a second to build and encode)."""
    Marker = REGISTRY.cls("visualization_msgs/msg/Marker")
    cols = np.ones((len(colours), 4), np.float32)
    cols[:, :3] = colours.astype(np.float64) / 255
    return _marker(hdr, ns, 0, Marker.CUBE_LIST,
                   scale=REGISTRY.new("geometry_msgs/msg/Vector3", x=size, y=size, z=size),
                   color=rgba((255, 255, 255)),
                   points=np.asarray(centres, np.float64).reshape(-1, 3), colors=cols)


def object_label(obj, classes) -> tuple[str, float]:
    """`class material confidence` of an Object3D, and that confidence (the fused probability
    of its material; the top probability when it is `other`)."""
    p = np.asarray(obj.probabilities, np.float64)
    names = list(classes)
    conf = float(p[names.index(obj.material)]) if obj.material in names else float(p.max(initial=0.0))
    return f"{obj.class_id} {obj.material} {conf:.2f}", conf


def map_markers(voxels, objects):
    """visualization_msgs/MarkerArray of one map snapshot: DELETEALL (so the snapshot replaces
    the one before), the labelled voxels as a CUBE_LIST in their material's colour, the other
    voxels as a CUBE_LIST in their mean camera colour, and per object a translucent CUBE of its
    box and a TEXT_VIEW_FACING label above it (marker id = object id)."""
    Marker = REGISTRY.cls("visualization_msgs/msg/Marker")
    hdr = voxels.header
    out = [_marker(hdr, "", 0, 0, action=Marker.DELETEALL)]
    vs = float(voxels.voxel_size)
    ijk = np.asarray(voxels.ijk, np.int64).reshape(-1, 3)
    centres = (ijk + 0.5) * vs
    labels = np.asarray(voxels.labels)
    palette = np.array([MATERIAL_COLORS.get(c, MATERIAL_COLORS[OTHER]) for c in voxels.classes] or
                       np.zeros((0, 3)), np.uint8).reshape(-1, 3)
    known = labels < len(palette)
    out.append(_cubes(hdr, "voxels", centres[known], palette[labels[known]], vs))
    rgb = np.asarray(voxels.rgb, np.uint8).reshape(-1, 3)
    out.append(_cubes(hdr, "unlabelled", centres[~known], rgb[~known] if len(rgb) == len(labels)
                      else np.full(((~known).sum(), 3), 160, np.uint8), vs))
    for obj in objects.objects if objects is not None else []:
        colour = MATERIAL_COLORS.get(obj.material, MATERIAL_COLORS[OTHER])
        size = obj.bbox.size
        out.append(_marker(hdr, "objects", obj.id, Marker.CUBE, pose=obj.bbox.center, scale=size,
                           color=rgba(colour, 0.35)))
        text, _ = object_label(obj, objects.classes)
        c = obj.bbox.center.position
        above = REGISTRY.new("geometry_msgs/msg/Pose", position=point((c.x, c.y, c.z + size.z / 2 + 0.08)),
                             orientation=REGISTRY.new("geometry_msgs/msg/Quaternion", w=1.0))
        out.append(_marker(hdr, "labels", obj.id, Marker.TEXT_VIEW_FACING, pose=above, text=text,
                           scale=REGISTRY.new("geometry_msgs/msg/Vector3", z=0.08), color=rgba(colour)))
    return REGISTRY.new("visualization_msgs/msg/MarkerArray", markers=out)


def _colour(rgb, a: float = 1.0):
    return REGISTRY.new("foxglove_msgs/msg/Color", r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=float(a))


def _p2(x: float, y: float):
    return REGISTRY.new("foxglove_msgs/msg/Point2", x=float(x), y=float(y))


def box_label(det, material=None) -> str:
    """`class score` of a detection, then `material confidence` when the box has one."""
    hyp = det.results[0].hypothesis if det.results else None
    text = f"{hyp.class_id} {hyp.score:.2f}" if hyp is not None else "object"
    if material is not None:
        text += f" {material.label} {material.confidence:.2f}"
    return text


def image_annotations(detections, materials=None):
    """foxglove_msgs/ImageAnnotations of one frame's boxes: a LINE_LOOP per box in its
    material's colour and a text label at its top-left corner, stamped with the image's time."""
    Points = REGISTRY.cls("foxglove_msgs/msg/PointsAnnotation")
    stamp = detections.header.stamp
    by_id = {m.detection_id: m for m in materials.materials} if materials is not None else {}
    loops, texts = [], []
    for det in detections.detections:
        mat = by_id.get(det.id)
        colour = MATERIAL_COLORS.get(mat.label, MATERIAL_COLORS[OTHER]) if mat is not None else NEUTRAL
        c, w, h = det.bbox.center.position, det.bbox.size_x, det.bbox.size_y
        x0, y0, x1, y1 = c.x - w / 2, c.y - h / 2, c.x + w / 2, c.y + h / 2
        loops.append(REGISTRY.new("foxglove_msgs/msg/PointsAnnotation", timestamp=stamp, type=Points.LINE_LOOP,
                                  points=[_p2(x0, y0), _p2(x1, y0), _p2(x1, y1), _p2(x0, y1)],
                                  outline_color=_colour(colour), fill_color=_colour(colour, 0.0), thickness=2.0))
        texts.append(REGISTRY.new("foxglove_msgs/msg/TextAnnotation", timestamp=stamp, position=_p2(x0, max(y0, 12)),
                                  text=box_label(det, mat), font_size=12.0, text_color=_colour((0, 0, 0)),
                                  background_color=_colour(colour, 0.8)))
    return REGISTRY.new("foxglove_msgs/msg/ImageAnnotations", points=loops, texts=texts)
