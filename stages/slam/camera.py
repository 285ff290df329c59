"""The camera slam tracks with, read once from the first frame: intrinsics at full and at
odometry resolution, the base_link mount, and whether it rides a wheeled base."""

from __future__ import annotations

import functools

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
        self.vignetting = Vignetting()      # estimated from the frames as they come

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


def rgbd(rgb: np.ndarray, depth: np.ndarray, scale: int, depth_max: float, min_valid: float,
         vignetting: "Vignetting | None" = None):
    """(the every-`scale`-th-pixel RGB-D image or None with too little depth, the share of
    pixels with depth, the pixel count). Its colour is grey flattened by `vignetting`; without
    one (point-to-plane reads no colour) the colour as it is: learning and flattening cost 0.8 ms
    of the 2.2 a 640 x 480 frame takes here."""
    small_d = np.ascontiguousarray(depth[::scale, ::scale])
    valid = depth_share(small_d, depth_max)
    if valid < min_valid:
        return None, valid, small_d.size
    small_c = rgb[::scale, ::scale]
    if vignetting is None:
        colour = o3d.t.geometry.Image(np.ascontiguousarray(small_c, dtype=np.float32) / 255.0)
        return o3d.t.geometry.RGBDImage(colour, o3d.t.geometry.Image(small_d)), valid, small_d.size
    vignetting.learn(small_c)
    return vignetting.image(small_c, o3d.t.geometry.Image(small_d)), valid, small_d.size


def depth_share(depth_mm: np.ndarray, depth_max: float) -> float:
    """The share of pixels with a depth the odometry uses (above 0, under `depth_max` metres)."""
    return np.count_nonzero((depth_mm > 0) & (depth_mm < depth_max * 1000)) / depth_mm.size


class Vignetting:
    """The camera's fall-off towards the corners, exp(b r^2) (r from the centre, 1 at a corner),
    and each frame's exposure, divided out of the grey image the intensity term compares: it
    assumes a point keeps its brightness wherever it lies in the image. b is the running mean of
    each frame's least-squares fit of log grey, held to [-1, 0] (a lens only darkens its corners):
    one frame's fit follows the scene (on TUM fr1/rpy from +0.17 to +0.94 in 8 frames: brighter
    corners), the mean over many views follows the lens. Left in (28 % at the simulated D435's corners), hybrid
    odometry seeded at the truth slid 14-20 cm along a wall on noise-free depth (experiments
    handheld, frames 51-55); divided out, under 1 cm."""

    def __init__(self):
        self.total, self.frames = 0.0, 0

    @property
    def b(self) -> float:
        return min(0.0, max(-1.0, self.total / self.frames)) if self.frames else 0.0

    def learn(self, rgb: np.ndarray) -> None:
        """Add this frame's fit of log grey against r^2 to the running mean."""
        grey = np.ascontiguousarray(rgb[::4, ::4], dtype=np.float32).mean(axis=2)
        x = radius2(*rgb.shape[:2])[::4, ::4].ravel()
        x0, y = x - x.mean(), np.log(np.maximum(grey, 1.0)).ravel()
        if x0 @ x0 > 0:
            self.total += float(x0 @ (y - y.mean()) / (x0 @ x0))
            self.frames += 1

    def image(self, rgb: np.ndarray, depth) -> "o3d.t.geometry.RGBDImage":
        """open3d's RGB-D image of this colour, flattened, and depth (an open3d image)."""
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(self.flattened(rgb)), depth)

    def flattened(self, rgb: np.ndarray) -> np.ndarray:
        """Float grey of mean about 0.5, as three equal channels (open3d's colour image)."""
        grey = np.ascontiguousarray(rgb, dtype=np.float32).mean(axis=2)
        flat = grey * np.exp(-self.b * radius2(*grey.shape))
        flat *= 0.5 / max(float(flat.mean()), 1.0)
        return np.ascontiguousarray(np.repeat(flat[..., None], 3, axis=2), dtype=np.float32)


@functools.cache
def radius2(h: int, w: int) -> np.ndarray:
    """Squared distance of each pixel from the image centre, 1 at the corners."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    r2.setflags(write=False)
    return r2
