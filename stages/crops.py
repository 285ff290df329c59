"""A box's crops as the material networks read them, without torch (the stage's runtime path
imports no torch: stages/onnxgraph.py).

The box plus `margin` (a fraction of its size, each side, clipped at the image border) is
cropped and resized to size x size without keeping the aspect (the squeeze keeps every
pixel), or, for `crop = "square"` models (the EfficientNet ones: ImageNet photos are not
squeezed), a square of the grown box's longer side around its centre, moved inside the image.
`encode` is the one crop function: the stage, training and `matlens eval material` all cut
through it (`Model.encode` with the model's own settings). Colour: RGB / 255 normalised with
the ImageNet mean and std, or (x - 127) / 128 for EfficientNet (`rgb_norm = "tf"`). Depth ("zrel-zabs-normals-
valid", 6 channels): the depth relative to the crop's median valid depth (metres, clipped to
+-1), the median depth / 5 m (the crop's scale, as the resized crop has lost it), the camera-
frame surface normal (3 channels, from the back-projected points with the intrinsics, by
central differences on the resized grid), and a validity channel (1 where the depth sensor
returned something). Invalid pixels (0, glass) are 0 in every other channel. `box_geometry`
is what the class head reads beside the crops.
"""

from __future__ import annotations

import cv2
import numpy as np

from .base import ModelError

DEPTH_ENCODING = "zrel-zabs-normals-valid"
DEPTH_CHANNELS = 6
NORMAL_X = 2  # index of the normal's x component among the depth channels (negated by a mirror flip)
MEAN = (0.485, 0.456, 0.406)  # torchvision's ImageNet normalisation, on 0..1 RGB
STD = (0.229, 0.224, 0.225)
TF_MEAN = (127.0, 127.0, 127.0)  # the EfficientNet-Lite weights' (TensorFlow lite) normalisation, on 0..255 RGB
TF_STD = (128.0, 128.0, 128.0)
GEOMETRY = ("log_width_m", "log_height_m", "log_aspect", "top_m", "bottom_m", "depth_m", "valid_depth",
            "cut_left", "cut_top", "cut_right", "cut_bottom")


def box_geometry(box, K, shape, depth_enc: np.ndarray) -> np.ndarray:
    """What a squeezed 64 px crop has lost and an object's class needs (a poster and a door,
    a desk and a keyboard look alike at 64 x 64): the box's size in metres at the crop's
    median depth, its aspect, its top and bottom edge in metres below the optical axis (a
    level rover camera: how high the object stands), the median depth, the share of pixels
    with depth, and whether the image border cuts it. `box` and K = (fx, fy, cx, cy) in the
    frame's pixels, `shape` the frame's (height, width), `depth_enc` the box's encoded depth."""
    x1, y1, x2, y2 = (float(v) for v in box)
    fx, fy, cx, cy = (float(v) for v in K)
    h, w = shape[:2]
    z = float(depth_enc[1].max()) * 5.0  # channel 1 is the median depth / 5 m where valid
    bw, bh = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    return np.array([np.log(bw * z / fx + 0.02), np.log(bh * z / fy + 0.02), np.log(bw / bh),
                     (y1 - cy) / fy * z, (y2 - cy) / fy * z, z, float(depth_enc[DEPTH_CHANNELS - 1].mean()),
                     x1 <= 1, y1 <= 1, x2 >= w - 1, y2 >= h - 1], np.float32)


def crop_box(box, shape, margin: float, square: bool = False) -> tuple[int, int, int, int]:
    """Integer crop (x1, y1, x2, y2) of a box (x1, y1, x2, y2) grown by `margin` each side.

    `square`: a square of the grown box's longer side around its centre, moved inside the
    image where it fits and clipped where it does not (the ImageNet classifier needs the
    object's aspect kept)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    mx, my = margin * (x2 - x1), margin * (y2 - y1)
    h, w = shape[:2]
    x1, y1, x2, y2 = x1 - mx, y1 - my, x2 + mx, y2 + my
    if square:
        side = max(x2 - x1, y2 - y1)
        x1 = min(max(0.0, (x1 + x2 - side) / 2), max(0.0, w - side))
        y1 = min(max(0.0, (y1 + y2 - side) / 2), max(0.0, h - side))
        x2, y2 = x1 + side, y1 + side
    a, b = int(max(0, np.floor(x1))), int(max(0, np.floor(y1)))
    c, d = int(min(w, np.ceil(x2))), int(min(h, np.ceil(y2)))
    return a, b, max(c, a + 1), max(d, b + 1)


def encode_rgb(rgb: np.ndarray, size: int, norm: str = "imagenet") -> np.ndarray:
    """3 x size x size float32: RGB / 255 with the ImageNet mean and std (`imagenet`), or
    (x - 127) / 128 as the EfficientNet-Lite weights expect (`tf`)."""
    small = norm == "tf" and min(rgb.shape[:2]) < size  # as efficientnet.encode_rgb: enlarge linearly
    x = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_LINEAR if small else cv2.INTER_AREA).astype(np.float32)
    mean, std = norm_constants(norm)
    x = (x - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def norm_constants(norm: str) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) on 0..255 RGB of a normalisation name."""
    if norm == "tf":
        return np.array(TF_MEAN, np.float32), np.array(TF_STD, np.float32)
    if norm == "imagenet":
        return np.array(MEAN, np.float32) * 255.0, np.array(STD, np.float32) * 255.0
    raise ModelError(f"has an unknown colour normalisation {norm!r}")



def encode_depth(depth_mm: np.ndarray, K: tuple[float, float, float, float], size: int,
                 normals: bool = True) -> np.ndarray:
    """DEPTH_CHANNELS x size x size float32 of a depth crop (millimetres, 0 = none); K = (fx, fy, cx, cy)
    in the crop's own pixel coordinates. `normals=False` leaves the normals and the relative
    depth at zero: a network without a depth stream reads only the scale and validity (through
    `box_geometry`), and the normals are a tenth of its time per crop."""
    fx, fy, cx, cy = K
    h, w = depth_mm.shape
    # sample the crop on a size x size grid of pixel centres (nearest: never mixes invalid depth in)
    us = np.minimum(((np.arange(size) + 0.5) * w / size).astype(np.int64), w - 1)
    vs = np.minimum(((np.arange(size) + 0.5) * h / size).astype(np.int64), h - 1)
    raw = depth_mm[vs[:, None], us[None, :]]
    valid = raw > 0
    out = np.zeros((DEPTH_CHANNELS, size, size), np.float32)
    if valid.sum() < 4:
        return out
    mask = valid.astype(np.float32)
    med = float(np.median(raw[valid])) / 1000.0  # on the integers: half the cost
    out[1] = mask * (med / 5.0)
    out[5] = valid
    if not normals:
        return out
    z = raw.astype(np.float32) / 1000.0
    out[0] = np.clip(z - med, -1.0, 1.0) * mask
    u = (us.astype(np.float32) + 0.5 - cx) / fx
    v = (vs.astype(np.float32) + 0.5 - cy) / fy
    px, py = u[None, :] * z, v[:, None] * z
    (xu, yu, zu), (xv, yv, zv) = ([_edge_difference(a, axis) for a in (px, py, z)] for axis in (1, 0))
    n = np.stack([yu * zv - zu * yv, zu * xv - xu * zv, xu * yv - yu * xv])  # du x dv
    norm = np.sqrt((n * n).sum(0))
    ok = valid & (norm > 1e-9)
    ok[:, 1:] &= valid[:, :-1]
    ok[:, :-1] &= valid[:, 1:]
    ok[1:] &= valid[:-1]
    ok[:-1] &= valid[1:]
    n *= (ok / np.maximum(norm, 1e-9) * np.where(n[2] > 0, -1.0, 1.0)).astype(np.float32)  # unit, facing the camera
    out[2:5] = n
    return out


def _edge_difference(a: np.ndarray, axis: int) -> np.ndarray:
    """Central difference along an axis, one-sided at the borders (as if the edge were repeated)."""
    d = np.empty_like(a)
    if axis == 1:
        d[:, 1:-1], d[:, 0], d[:, -1] = a[:, 2:] - a[:, :-2], a[:, 1] - a[:, 0], a[:, -1] - a[:, -2]
    else:
        d[1:-1], d[0], d[-1] = a[2:] - a[:-2], a[1] - a[0], a[-1] - a[-2]
    return d


def encode(rgb: np.ndarray, depth_mm: np.ndarray, K, box, size: int, margin: float, square: bool = False,
           norm: str = "imagenet", normals: bool = True):
    """Both inputs of one box of a frame (K = (fx, fy, cx, cy) of the frame). The one crop
    function: the material stage, `matlens eval material` and training all cut through here."""
    a, b, c, d = crop_box(box, rgb.shape, margin, square)
    fx, fy, cx, cy = K
    return (encode_rgb(rgb[b:d, a:c], size, norm),
            encode_depth(depth_mm[b:d, a:c], (fx, fy, cx - a, cy - b), size, normals))
