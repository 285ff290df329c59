"""The camera slam tracks with, read once from the first frame: intrinsics at full and at
odometry resolution, the base_link mount, and whether it rides a wheeled base."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from matlens.schemas.topics import OPTICAL

from ..geometry import pose_matrix


def mount_from_tf(tf, child: str = OPTICAL, root: str = "base_link") -> np.ndarray | None:
    """root -> child from a TFMessage's chain of transforms, or None when the chain is incomplete."""
    if tf is None:
        return None
    parent_of = {t.child_frame_id.lstrip("/"): t for t in tf.transforms}
    T, frame = np.eye(4), child
    for _ in range(len(parent_of) + 1):
        if frame == root:
            return T
        t = parent_of.get(frame)
        if t is None:
            return None
        T = pose_matrix(t.transform.translation, t.transform.rotation) @ T
        frame = t.header.frame_id.lstrip("/")
    return None


class Camera:
    """One per stage, shared by its parts; empty until `calibrate` (the first frame)."""

    def __init__(self):
        self.K: np.ndarray | None = None   # 3 x 3 at full resolution (ORB points, PnP)
        self.K_small = None                 # open3d float64 tensor at odometry resolution
        self.mount = np.eye(4)              # base_link -> optical; the map frame is base_link at the first frame
        self.rover = False                  # on a wheeled base: the rover constraints apply

    def calibrate(self, K: np.ndarray, scale: int, mount: np.ndarray, rover: bool) -> None:
        self.K = K
        Ks = K.copy()
        Ks[:2] /= scale
        self.K_small = o3d.core.Tensor(Ks, o3d.core.float64)
        self.mount = mount
        self.rover = rover

    def small(self) -> np.ndarray:
        """The intrinsics at odometry resolution, as numpy."""
        return self.K_small.numpy()


def rgbd(rgb: np.ndarray, depth: np.ndarray, scale: int, depth_max: float, min_valid: float):
    """(the every-`scale`-th-pixel RGB-D image or None with too little depth, the share of
    pixels with depth, the pixel count)."""
    small_d = np.ascontiguousarray(depth[::scale, ::scale])
    valid = float(np.mean((small_d > 0) & (small_d < depth_max * 1000)))
    if valid < min_valid:
        return None, valid, small_d.size
    small_c = np.ascontiguousarray(rgb[::scale, ::scale], dtype=np.float32) / 255.0
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(small_c), o3d.t.geometry.Image(small_d)), valid, \
        small_d.size
