"""The camera slam tracks with, read once from the first frame: intrinsics at full and at
odometry resolution, the base_link mount, and whether it rides a wheeled base."""

from __future__ import annotations

import functools

import cv2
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
         vignetting: "Vignetting | None" = None, smooth: int = 0):
    """(the every-`scale`-th-pixel RGB-D image or None with too little depth, the share of
    pixels with depth, the pixel count). Its depth is `smoothed_depth` over `smooth` pixels (0:
    as recorded); its colour is grey flattened by `vignetting`; without one (point-to-plane reads
    no colour) the colour as it is: learning and flattening cost 0.8 ms of the 2.2 a 640 x 480
    frame takes here."""
    small_d = smoothed_depth(depth, smooth, scale) if smooth > 1 else np.ascontiguousarray(depth[::scale, ::scale])
    valid = depth_share(small_d, depth_max)
    if valid < min_valid:
        return None, valid, small_d.size
    small_c = rgb[::scale, ::scale]
    if vignetting is None:
        colour = o3d.t.geometry.Image(np.ascontiguousarray(small_c, dtype=np.float32) / 255.0)
        return o3d.t.geometry.RGBDImage(colour, o3d.t.geometry.Image(small_d)), valid, small_d.size
    vignetting.learn(small_c)
    return vignetting.image(small_c, o3d.t.geometry.Image(small_d)), valid, small_d.size


def smoothed_depth(depth_mm: np.ndarray, size: int, scale: int = 1, spread: float | None = None) -> np.ndarray:
    """The depth (mm) at every `scale`-th pixel from the least-squares plane through the inverse
    depths of the `size` x `size` window around it, where their RMS off that plane is under
    `spread` per metre (a surface, not an edge: elsewhere, or with under `size` depths in the
    window, the pixel keeps its own). Dense odometry takes each pixel's depth as exact when it
    solves for the motion, and noise in it shortens the motion found (regression dilution).
    Inverse depth, because a plane's is linear in the pixel coordinates (a floor stays put; the
    plain mean of the depths bulges it) and stereo noise is Gaussian in it and the same at every
    depth (the D435's at 640 px wide: 0.08 px of disparity over 383 px x 5 cm, 0.0042 per metre,
    and twice that at half the width, whose pixels are twice as coarse; `spread` defaults to 2.4
    times that, 0.01 per metre at 640 px). The plane, not the mean, so that holes in the window do
    not tip the value. An even `size` takes the odd one above it.
    Simulated handheld frames (experiments, seed 43, frames 300-330 against frame 300, seeded at
    the truth): intensity-seeded hybrid odometry ended -0.89 cm along the motion on average,
    -0.18 cm on noise-free depth, and -0.18 cm on this depth with `size` 11."""
    if spread is None:
        spread = 0.01 * 640 / depth_mm.shape[1]
    d = depth_mm.astype(np.float32)
    valid = d > 0
    inv = cv2.divide(1.0, d)
    inv[~valid] = 0.0
    r = size // 2
    one, ramp = np.ones(size, np.float32), np.arange(-r, r + 1, dtype=np.float32)
    ramp2 = ramp * ramp

    def window(values: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
        """The sum over each window around a kept pixel of values times kx(dx) ky(dy)."""
        rows = cv2.sepFilter2D(values, -1, kx, np.ones(1, np.float32), borderType=cv2.BORDER_CONSTANT)
        cols = np.ascontiguousarray(rows[:, ::scale])
        return cv2.sepFilter2D(cols, -1, np.ones(1, np.float32), ky, borderType=cv2.BORDER_CONSTANT)[::scale]

    # a least-squares plane in (dx, dy) through the valid inverse depths of each window
    m = valid.astype(np.float32)
    n = np.maximum(window(m, one, one), 1.0)
    mx, my = window(m, ramp, one) / n, window(m, one, ramp) / n
    sxx = window(m, ramp2, one) - n * mx * mx
    syy = window(m, one, ramp2) - n * my * my
    sxy = window(m, ramp, ramp) - n * mx * my
    total = window(inv, one, one)
    cx, cy = window(inv, ramp, one) - mx * total, window(inv, one, ramp) - my * total
    det = sxx * syy - sxy * sxy
    det = np.where(np.abs(det) > 1e-6, det, np.inf)
    bx, by = (syy * cx - sxy * cy) / det, (sxx * cy - sxy * cx) / det
    mean = total / n
    residual = (window(inv * inv, one, one) - total * mean - bx * cx - by * cy) / n
    centre = mean - bx * mx - by * my  # the plane at the pixel itself
    own = d[::scale, ::scale]
    surface = (own > 0) & (n >= size) & (residual < (spread / 1000) ** 2) & (centre > 0)
    out = np.where(surface, 1.0 / np.where(surface, centre, 1.0), own)
    if depth_mm.dtype.kind in "ui":  # a plane nearly edge-on can put the fit past the type's range
        return np.clip(np.rint(out), 0, np.iinfo(depth_mm.dtype).max).astype(depth_mm.dtype)
    return out.astype(depth_mm.dtype)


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
