"""`matlens export-map SESSION RUN -o map.ply`: the final labelled map as a point cloud.

One vertex per voxel centre, binary little-endian PLY (opens in MeshLab, CloudCompare, Open3D):
x, y, z (float32, metres, the map frame), red, green, blue (the material's colour of
schemas/topics.py; voxels without a label keep their observed colour), label (uchar index into
the class names listed as `comment label <i> <name>` header lines, 255 = unlabelled), object
and segment (uint32 ids, 0 = none). The map is the run's last /matlens/map/voxels message
marked final (the last snapshot when none is).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from matlens.schemas.topics import MATERIAL_COLORS

from matlens.flows.errors import ReportError
from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session, check_output, write_atomic
from matlens.schemas.topics import MAP_VOXELS

def final_map(session: Session, run: str, topic: str = MAP_VOXELS):
    """The final VoxelLabels of a run (or its last snapshot)."""
    last = final = None
    for m in LogReader(session.log(run)).messages(topics=[topic]):
        msg = m.decode()
        last = msg
        if msg.final:
            final = msg
    if last is None:
        raise ReportError(f"run {run} of {session.name} has no {topic} messages; run a flow with the map stage first.")
    return final or last


def write_ply(msg, path: Path) -> int:
    ijk = np.asarray(msg.ijk, np.int64).reshape(-1, 3)
    n = len(ijk)
    labels = np.asarray(msg.labels, np.uint8)
    rgb = np.asarray(msg.rgb, np.uint8).reshape(-1, 3).copy() if len(msg.rgb) == 3 * n else np.full((n, 3), 128, np.uint8)
    for i, name in enumerate(msg.classes):
        if name in MATERIAL_COLORS:
            rgb[labels == i] = MATERIAL_COLORS[name]
    vertex = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                ("blue", "u1"), ("label", "u1"), ("object", "<u4"), ("segment", "<u4")])
    centres = (ijk + 0.5) * float(msg.voxel_size)
    vertex["x"], vertex["y"], vertex["z"] = centres.T
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T
    vertex["label"] = labels
    vertex["object"] = np.asarray(msg.objects, np.uint32) if len(msg.objects) == n else 0
    vertex["segment"] = np.asarray(msg.segments, np.uint32) if len(msg.segments) == n else 0
    about = f"comment matlens map, voxel size {msg.voxel_size:g} m, frame {msg.header.frame_id or 'map'}"
    header = ["ply", "format binary_little_endian 1.0", about]
    header += [f"comment label {i} {name}" for i, name in enumerate(msg.classes)] + ["comment label 255 unlabelled"]
    header += [f"element vertex {n}", "property float x", "property float y", "property float z",
               "property uchar red", "property uchar green", "property uchar blue", "property uchar label",
               "property uint object", "property uint segment", "end_header"]
    write_atomic(path, ("\n".join(header) + "\n").encode("ascii") + vertex.tobytes())
    return n


def export_map(session_path: str, run: str, out: str) -> int:
    session = Session.open(session_path)
    path = Path(out)
    if path.suffix.lower() != ".ply":
        raise ReportError(f"{out}: the map is written as PLY; give a file name ending in .ply.")
    if not path.parent.is_dir():
        raise ReportError(f"{path.parent} does not exist; create the folder first.")
    check_output(path, session.log(run))
    return write_ply(final_map(session, run), path)
