"""detect: 2D object boxes per frame, from a YOLO model or from the aligned depth alone.

`depth` (the default, no weights) follows the organised-segmentation idea of Trevor et al.
2013: find the dominant planes of the organised point cloud (floor, walls) by RANSAC and
remove them; the remaining surface, cut at depth discontinuities, falls into connected
components, each an object proposal. Things flush with a plane (posters, doors, boards, mats)
have no depth of their own, so each plane's colour is modelled (a quadratic in the pixel
coordinates absorbs shading and vignetting) and regions that depart from it become proposals
too, as do regions of a plane whose grain (local contrast once shading is taken off) is well above
the plane's own (a woven screen of the wall's colour) and large regions of a wall whose colour
departs only faintly (a white board on a beige wall); and closed holes in the depth (glass
returns nothing) are proposals. Class `object`.

Tuned on real frames (`matlens eval detect tests/data/real`) as well as on renders: a plane's
band follows its own residuals on the z^2 law (real desks are not flat to the millimetre, a
D435 at 2 m is noisier than the model) after a quadratic bend is taken off them (a sagging desk,
a Kinect's radial depth error), a plane under 0.8 m across is an object's face (a
monitor), and so is an upright one under 1 m wide along the floor whose hue is not the wider
walls' (a refrigerator's side cut by the image's edge is 1.7 m tall: as big as a wall strip past
a corner, which keeps the walls' hue; issue 22), depth edges are taken on the raw depth and only
between two returns (a hole's rim is surface), holes count inside the sensor's footprint with
their speckle closed (a black screen), boxes that reach the sensor's dead border go on to the
image edge, touching objects are split by an opening, and at most `max_boxes` proposals are
kept, by score.

Speed (v5 about 20 ms per 640x480 frame on one core, 3x v2's; v7's grain and faint-colour looks
about 6 ms more on renders, where walls fill the view; bench/detect.py): OpenCV does the
morphology, filtering and labelling; planes are searched on a quarter of the grid and drawn once
on all of it; colour models are fitted on a sample and tested on the whole grid at once.

`yolo` runs an exported YOLOv5/YOLOv8 model (see stages/yolo.py).
"""

from __future__ import annotations

import cv2
import numpy as np

from matlens.schemas import REGISTRY

from .base import Frame, Input, Output, Param, Stage, StageError
from .devices import DEVICES
from .images import image_array
from .yolo import ModelError, YoloModel, letterbox, nms, parse_names
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH, DETECTIONS, SLAM_STATE

class Detect(Stage):
    name = "detect"
    version = "7"  # 3: bent planes, colour_threshold 0.12, the fast path (issue 20); 2: tuned on real frames;
    # 4: `every` by the frame's index in the log (workers counted their own frames); 5: narrow upright
    # planes not of the walls' colour are object surface (a refrigerator's side, issue 22); 6: regions of a plane
    # busier than the plane (a woven screen on a wall, its colour the wall's) are proposals; 7: a faint colour
    # departure over a large region of a plane (a white board on a beige wall)
    stateless = True  # `every` goes by the frame's index in the log, which workers and ranges are given
    params = (
        Param("backend", str, "depth", "depth (no weights) or yolo", choices=("depth", "yolo")),
        Param("model", str, "", "YOLO model file (.onnx or TorchScript)", file=True),
        Param("names", str, "", "class names file when the model carries none", file=True),
        Param("layout", str, "auto", "YOLO output layout", choices=("auto", "v5", "v8")),
        Param("imgsz", int, 640, "YOLO input size for models without a fixed one", min=32),
        Param("conf", float, 0.25, "minimum score", min=0.0, max=1.0),
        Param("iou", float, 0.45, "NMS IoU threshold", min=0.0, max=1.0),
        Param("max_det", int, 300, "most boxes per frame", min=1),
        Param("classes", str, "", "comma-separated class names to keep (empty: all)"),
        Param("every", int, 1, "detect on every n-th frame only", min=1),
        Param("keyframes", bool, False, "detect on SLAM keyframes only (the slam stage then runs first)"),
        Param("state_topic", str, SLAM_STATE, "tracking states that mark keyframes"),
        Param("batch", int, 1, "frames per YOLO inference call", min=1),
        Param("device", str, "auto", "where a YOLO model runs: auto (a GPU when its runtime sees one), cpu or cuda",
              choices=DEVICES),
        Param("rgb_topic", str, COLOR), Param("depth_topic", str, DEPTH), Param("info_topic", str, COLOR_INFO),
        # depth backend
        Param("stride", int, 2, "depth backend works on every n-th pixel", min=1, max=8),
        Param("max_planes", int, 4, "planes removed per frame", min=0, max=10),
        Param("plane_fraction", float, 0.08, "a plane must cover this share of valid depth", min=0.0, max=1.0),
        Param("min_area", int, 400, "smallest proposal, pixels at full resolution", min=1),
        Param("colour_threshold", float, 0.12, "colour departure from a plane that makes a proposal", min=0.0),
        Param("split", int, 3, "depth backend: opening (pixels of the stride grid) that splits touching objects; 0: off",
              min=0, max=10),
        Param("max_boxes", int, 15, "depth backend: most proposals per frame, best scores first", min=1),
    )

    def inputs(self) -> list[Input]:
        c = self.config
        ins = [Input(c["rgb_topic"], trigger=True)]
        if c["backend"] == "depth":
            ins += [Input(c["depth_topic"]), Input(c["info_topic"], latched=True)]
        if c["keyframes"]:
            ins.append(Input(c["state_topic"]))
        return ins

    def outputs(self) -> dict[str, str]:
        return {DETECTIONS: "vision_msgs/msg/Detection2DArray"}

    def final_topics(self) -> set[str]:
        return set()  # every message is a frame's answer

    def setup(self) -> None:
        c = self.config
        if c["backend"] == "yolo":
            if not c["model"]:
                raise StageError("detect.backend yolo needs detect.model, a .onnx or TorchScript file")
            try:
                self.model = YoloModel(self.files["model"], c["layout"], c["imgsz"], c["device"])
            except ModelError as exc:
                raise StageError(f"detect.model {c['model']}: {exc}") from None
            if c["names"]:
                self.model.names = parse_names(self.files["names"].decode("utf-8", "replace"))
            wanted = [n.strip() for n in c["classes"].split(",") if n.strip()]
            unknown = [n for n in wanted if n not in self.model.names]
            if unknown:
                raise StageError(f"detect.classes: {', '.join(unknown)} not among the model's classes")
            self.keep = {self.model.names.index(n) for n in wanted} if wanted else None

    # ---- per frame ------------------------------------------------------------------
    def process(self, frame: Frame) -> list[Output]:
        return self.process_batch([frame])[0]

    def process_batch(self, frames: list[Frame]) -> list[list[Output]]:
        c = self.config
        todo = []
        for f in frames:
            keyframe = not c["keyframes"] or bool(f.messages[c["state_topic"]].keyframe)
            if keyframe and f.index % c["every"] == 0:
                todo.append(f)
        if c["backend"] == "yolo":
            found = self._yolo(todo)
        else:
            found = [self._depth(f) for f in todo]
        results = {id(f): r for f, r in zip(todo, found)}
        out = []
        for f in frames:
            if id(f) not in results:
                out.append([])
                continue
            header = f.messages[c["rgb_topic"]].header
            out.append([Output(DETECTIONS, detection_array(header, *results[id(f)]))])
        return out

    def _yolo(self, frames: list[Frame]):
        c = self.config
        shape, fixed = self.model.input_shape()
        results = []
        for start in range(0, len(frames), c["batch"]):
            chunk = frames[start:start + c["batch"]]
            imgs, metas = [], []
            for f in chunk:
                rgb = image_array(f.messages[c["rgb_topic"]])
                img, r, pad = letterbox(rgb, shape, fixed)
                imgs.append(img)
                metas.append((r, pad, rgb.shape[:2]))
            if not fixed and len({i.shape for i in imgs}) > 1:  # rectangular inputs of different sizes
                groups = [[i] for i in range(len(imgs))]
            else:
                groups = [list(range(len(imgs)))]
            outs = {}
            if self.model.max_batch == 1:  # exported with a fixed batch of one
                groups = [[i] for g in groups for i in g]
            for g in groups:
                batch = np.stack([imgs[i] for i in g]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
                raw = self.model.infer(np.ascontiguousarray(batch))
                if raw.shape[0] != len(g):  # a model that ignores the batch size: one image at a time
                    raw = np.concatenate([self.model.infer(np.ascontiguousarray(b[None])) for b in batch])
                for k, i in enumerate(g):
                    outs[i] = raw[k]
            for i, (r, pad, hw) in enumerate(metas):
                try:
                    boxes, scores, cls = self.model.decode(outs[i][None], c["conf"], c["iou"], c["max_det"], self.keep,
                                                           r, pad, hw)
                except ModelError as exc:
                    raise StageError(f"detect.model {c['model']}: {exc}") from None
                names = [self.model.names[k] if k < len(self.model.names) else str(k) for k in cls]
                results.append((boxes, scores, names))
        return results

    def _depth(self, f: Frame):
        c = self.config
        rgb = image_array(f.messages[c["rgb_topic"]])
        depth = image_array(f.messages[c["depth_topic"]])
        info = f.messages[c["info_topic"]]
        boxes, scores = depth_proposals(rgb, depth, np.asarray(info.k, dtype=np.float64), c)
        return boxes, scores, ["object"] * len(boxes)


# ---- the depth backend ------------------------------------------------------------------

TEXTURE_RATIO = 1.6  # local contrast over the plane's own that makes a proposal
FAINT, FAINT_AREA = 0.67, 0.05  # a colour departure of FAINT x colour_threshold counts over FAINT_AREA of a plane


def depth_proposals(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, c: dict, seed: int = 0):
    """Boxes (x1, y1, x2, y2) and scores of object proposals from one RGB-D frame."""
    s = c["stride"]
    raw = depth_mm[::s, ::s].astype(np.float32) / 1000.0
    col = rgb[::s, ::s].astype(np.float32) / 255.0
    h, w = raw.shape
    fx, fy, cx, cy = K[0] / s, K[4] / s, K[2] / s, K[5] / s
    valid = raw > 0
    # average valid depth over 5 x 5 pixels (normalised convolution): 5x less noise for the plane
    # tests, so a plane's noise band no longer swallows what stands on it a few metres away
    weight = _mean_filter(valid.astype(np.float32), 5)
    z = np.where(valid, _mean_filter(raw, 5) / np.maximum(weight, 1e-6), 0.0).astype(np.float32)
    pts = np.empty((h, w, 3), np.float32)
    pts[..., 0] = ((np.arange(w, dtype=np.float32) + 0.5 - cx) / fx) * z
    pts[..., 1] = ((np.arange(h, dtype=np.float32)[:, None] + 0.5 - cy) / fy) * z
    pts[..., 2] = z
    rng = np.random.default_rng(seed)
    fits = _object_sides(_remove_planes(pts, valid, c["max_planes"], c["plane_fraction"], rng), pts, col)
    planes = [(n, d) for _, n, d, _ in fits]
    plane_any = np.any([m for m, *_ in fits], axis=0) if fits else np.zeros_like(valid)
    # depth discontinuities cut the surface into pieces: where neighbours differ by > 4 % of depth,
    # the far pixel (the occluded side) becomes boundary, so thin things in front (legs) survive
    edge = np.zeros_like(valid)
    dx, dy = np.diff(raw, axis=1), np.diff(raw, axis=0)
    # (only between two valid pixels: a hole's rim is the surface around it, not a depth edge)
    jump_x = (np.abs(dx) > 0.04 * np.minimum(raw[:, 1:], raw[:, :-1]) + 0.01) & valid[:, 1:] & valid[:, :-1]
    jump_y = (np.abs(dy) > 0.04 * np.minimum(raw[1:, :], raw[:-1, :]) + 0.01) & valid[1:, :] & valid[:-1, :]
    edge[:, 1:] |= jump_x & (dx > 0)
    edge[:, :-1] |= jump_x & (dx < 0)
    edge[1:, :] |= jump_y & (dy > 0)
    edge[:-1, :] |= jump_y & (dy < 0)
    min_area = max(4, c["min_area"] // (s * s))
    props: list[tuple[np.ndarray, float]] = []
    surface = valid & ~plane_any & ~edge
    floor = next(((n, d) for _, n, d, centre in fits if abs(n[1]) > 0.85 and centre[1] > 0.1), None)
    props += _components(surface, min_area, 1.0, pts=pts, floor=floor, camera=(fx, fy, cx, cy), planes=planes)
    # things side by side on a desk touch without a depth step between them: the surface opened
    # by a few pixels cuts the narrow bridges, and its pieces are proposed beside the whole
    opened = _open(surface, c["split"]) if c["split"] else None
    if opened is not None:
        props += [(b, 0.6 * sc) for b, sc in _components(opened, min_area, 1.0, pts=pts, floor=floor,
                                                           camera=(fx, fy, cx, cy), planes=planes)]
    smooth_col = _mean_filter(col, 3) if fits else None
    texture = _texture(rgb, s) if fits else None
    faint = FAINT * c["colour_threshold"]
    for mask, normal, *_ in fits:  # things flush with a plane, told apart by colour or by texture
        coloured = _colour_departures(smooth_col, mask, c["colour_threshold"])
        for departs in coloured:
            props += _components(departs, min_area, 0.8)
        if abs(normal[1]) < 0.5:  # a wall's faint colour over a large region (a white board on a beige wall)
            big = max(min_area, int(FAINT_AREA * mask.sum()))
            for departs in _colour_departures(smooth_col, mask, faint, fit=faint / 2):
                props += _components(departs, big, 0.6)
        props += _components(_texture_departures(texture, mask, coloured), min_area, 0.7)
    # no return: glass, and black glossy screens; the speckle of stray returns inside a screen
    # is closed over first, so one screen is one hole, not a dozen. Only holes inside the sensor's
    # footprint count, and one that reaches its edge only if it is small (a screen at the top of
    # the view; a big one is what lies out of range)
    foot = _footprint(valid)
    if foot is not None:
        fx0, fy0, fx1, fy1 = foot
        inside = np.zeros_like(valid)
        inside[fy0:fy1, fx0:fx1] = True
        holes = _open(_close(~valid, 2, border=1) & ~_dilate(edge, 2) & inside, 2)
        props += [p for p in _components(holes, min_area, 0.5)
                  if not _touches_border(np.subtract(p[0], [fx0, fy0, fx0, fy0]), fx1 - fx0, fy1 - fy0)
                  or (p[0][2] - p[0][0]) * (p[0][3] - p[0][1]) < 0.3 * h * w]
    if not props:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    boxes = _to_image_border(np.array([p[0] for p in props], np.float32), foot or (0, 0, w, h), (w, h)) * s
    scores = np.array([p[1] for p in props], np.float32)
    keep = nms(boxes, scores, 0.7)[:c["max_boxes"]]
    return boxes[keep], scores[keep]


# Binary morphology with the 3 x 3 cross, n times over, and the mean over a k x k window (mirrored at
# the image's edge): OpenCV's, 30x faster than scipy.ndimage's and the same pixels.
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _erode(mask: np.ndarray, n: int, border: int = 0) -> np.ndarray:
    return cv2.erode(mask.view(np.uint8), _CROSS, iterations=n, borderType=cv2.BORDER_CONSTANT,
                     borderValue=border).view(bool)


def _dilate(mask: np.ndarray, n: int, border: int = 0) -> np.ndarray:
    return cv2.dilate(mask.view(np.uint8), _CROSS, iterations=n, borderType=cv2.BORDER_CONSTANT,
                      borderValue=border).view(bool)


def _open(mask: np.ndarray, n: int) -> np.ndarray:
    return _dilate(_erode(mask, n), n)


def _close(mask: np.ndarray, n: int, border: int = 0) -> np.ndarray:
    return _erode(_dilate(mask, n, border), n, border)


def _mean_filter(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.blur(img, (k, k), borderType=cv2.BORDER_REFLECT)


def _footprint(valid: np.ndarray):
    """x0, y0, x1, y1 of the image less its dead bands, the rows and columns at the sides with
    (almost) no depth at all; None when it has no depth at all."""
    rows, cols = valid.mean(1) > 0.05, valid.mean(0) > 0.05
    if not (rows.any() and cols.any()):
        return None
    top, bottom = int(np.argmax(rows)), len(rows) - int(np.argmax(rows[::-1]))
    left, right = int(np.argmax(cols)), len(cols) - int(np.argmax(cols[::-1]))
    return left, top, right, bottom


def _to_image_border(boxes: np.ndarray, foot, size) -> np.ndarray:
    """Boxes that reach a band of the image where the sensor returns no depth at all (a Kinect's
    registered depth lacks its top rows and right columns, a D435's its left columns; `foot`, the
    rest, as `_footprint` gives it) carried on to the image edge: the object goes on where the
    depth stops."""
    w, h = size
    left, top, right, bottom = foot
    out = boxes.copy()
    out[:, 0] = np.where(out[:, 0] <= left + 1, 0, out[:, 0])
    out[:, 1] = np.where(out[:, 1] <= top + 1, 0, out[:, 1])
    out[:, 2] = np.where(out[:, 2] >= right - 1, w, out[:, 2])
    out[:, 3] = np.where(out[:, 3] >= bottom - 1, h, out[:, 3])
    return out


def plane_tolerance(z):
    """Distance from a plane still counted on it: 2.5 sigma of D435 noise after the 5 x 5 average, plus 1 cm."""
    return 0.01 + 0.003 * z**2


def _band_sigma(z, res, remaining, tol_base):
    """A plane's own noise, as a multiple of z^2 (the stereo / structured-light error law), for
    `_band`: the robust sigma of the pixels near it (None: too few to tell)."""
    res = np.abs(res)
    near = remaining & (res < 2 * tol_base)
    if near.sum() < 50:
        return None
    return 1.4826 * float(_quantile(res[near] / np.maximum(z[near], 0.1) ** 2, 0.5))


def _band(z, sigma, tol_base):
    """Per-pixel distance from the plane still counted on it, widened to the plane's own noise.

    The sensor model (plane_tolerance) is the floor of it; real depth spreads wider (a D435's
    error at 2 m, a desk not flat to the millimetre), so the plane's own spread sets the band:
    1 cm + 2.5 robust sigma, at most 1.5 times the model's."""
    if sigma is None:
        return tol_base
    return np.clip(0.01 + 2.5 * sigma * np.maximum(z, 0.1) ** 2, tol_base, 1.5 * tol_base)


def _quadratic_basis(u, v, w, h):
    """1, x, y, x^2, y^2, xy of pixel coordinates scaled to -0.5..0.5 (N x 6): the smooth
    surface that models a plane's bend and its colour's shading."""
    x, y = u / w - 0.5, v / h - 0.5
    return np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], 1)


def _quadratic_grid(coef, h, w, window=(slice(None), slice(None))) -> np.ndarray:
    """The quadratic of `_quadratic_basis` (6 coefficients) on the h x w grid, by rows and
    columns; only on its (rows, columns) `window` if given (the same values there)."""
    c = coef.astype(np.float32)
    x = (np.arange(w, dtype=np.float32) / w - 0.5)[window[1]]
    y = (np.arange(h, dtype=np.float32) / h - 0.5)[window[0], None]
    return (c[0] + c[1] * x + c[3] * x * x) + (c[2] * y + c[4] * y * y) + c[5] * y * x


def _window(mask: np.ndarray, pad: int):
    """(rows, columns) slices of `mask`'s bounding box grown by `pad` pixels, clipped to the image
    and started on an even row and column (so OpenCV scans it as it scans the whole image); None
    when the mask is empty. Morphology of up to `pad` steps and labelling inside the window give
    the pixels they give on the whole image: outside it the mask is empty."""
    x, y, bw, bh = cv2.boundingRect(mask.view(np.uint8))
    if bw == 0:
        return None
    h, w = mask.shape
    return (slice(max(0, y - pad) & ~1, min(h, y + bh + pad)), slice(max(0, x - pad) & ~1, min(w, x + bw + pad)))


def _warp(res, remaining, tol, A):
    """A plane's slow departure from flat (a desk's sag, the sensor's own depth distortion): a
    robust quadratic in the pixel coordinates fitted to the residuals near the plane, taken off
    them so that the band can stay narrow and what stands a few cm proud of the desk survives.
    A plane the quadratic does not straighten (the median residual down by 30 %) keeps its own:
    the coefficients are then zero."""
    none = np.zeros(6)
    sub = np.flatnonzero(remaining & (np.abs(res) < 2 * tol))[::2]
    if len(sub) < 50:
        return none
    As, rs, ts = A.take(sub, axis=0), res[sub], tol[sub]
    keep = np.ones(len(sub), bool)
    for _ in range(3):
        Ai = _rows(As, keep)
        coef = np.linalg.solve(Ai.T @ Ai + 1e-9 * np.eye(6), Ai.T @ rs[keep])
        keep = np.abs(rs - As @ coef) < ts
        if keep.sum() < 50:
            return none
    if _quantile(np.abs(rs - As @ coef), 0.5) > 0.7 * _quantile(np.abs(rs), 0.5):
        return none  # a flat plane (a render's, a wall's): its residual is noise, not a bend
    return coef


def _quantile(a: np.ndarray, q):
    """The q-quantile(s) of `a` along its first axis, the nearest rank below (np.partition: a
    fraction of np.percentile's overhead, which dominates on the small arrays here)."""
    ranks = (np.atleast_1d(q) * (len(a) - 1)).astype(int)
    part = np.partition(a, ranks, axis=0)[ranks]
    return part if np.ndim(q) else part[0]


def _rows(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The rows of `a` (N x k) where `mask` holds: np.compress, 5x faster than a[mask] here."""
    return np.compress(mask, a, axis=0)


def _centroid(a: np.ndarray) -> np.ndarray:
    """The mean row of `a` (N x 3), as a matrix product: 20x faster than a.mean(0) on N x 3."""
    return np.ones(len(a), a.dtype) @ a / len(a)


def _plane_through(sel: np.ndarray):
    """Unit normal and centroid of the least-squares plane of points (N x 3, float64): the normal
    is the direction of least spread, the eigenvector of their 3 x 3 covariance (no N x 3 SVD)."""
    centre = _centroid(sel)
    cov = sel.T @ sel / len(sel) - np.outer(centre, centre)
    return np.linalg.eigh(cov)[1][:, 0], centre


def _extent(sel: np.ndarray) -> float:
    """The larger of a plane's two in-plane sizes, metres (5th to 95th percentile of its pixels)."""
    sub = sel[:: max(1, len(sel) // 2000)].astype(np.float64)
    centre = _centroid(sub)
    axes = np.linalg.eigh(sub.T @ sub / len(sub) - np.outer(centre, centre))[1][:, 1:]  # the two widest
    lo, hi = _quantile((sub - centre) @ axes, (0.05, 0.95))
    return float((hi - lo).max())


def _remove_planes(pts, valid, max_planes, min_fraction, rng, iterations=60, max_object=0.8, step=2):
    """(mask, unit normal facing up or towards the camera, d, centroid) of the dominant planes,
    largest first (RANSAC, then a least-squares refit, a bend and a band); planes under
    `max_object` metres across are left to the object components.

    The search runs on every `step`-th pixel each way (a quarter of the points: the planes are
    big, the fractions the same); each plane found is then drawn once on the whole grid, in the
    same order, so that a pixel goes to the first plane that claims it, as in the search."""
    h, w = valid.shape
    vs, us = np.mgrid[0:h:step, 0:w:step]
    flat = pts[::step, ::step].reshape(-1, 3).astype(np.float64)  # once: every plane test is in float64
    A = _quadratic_basis(us.reshape(-1), vs.reshape(-1), w, h)
    z = flat[:, 2]
    tol_map = plane_tolerance(z)
    flat32, tol32 = flat.astype(np.float32), tol_map.astype(np.float32)  # (the hypotheses' tests)
    remaining = valid[::step, ::step].reshape(-1).copy()
    n_valid = int(remaining.sum())
    fits = []
    for _ in range(max_planes + 2):
        idx = np.flatnonzero(remaining)
        if len(idx) < max(50, min_fraction * n_valid):
            break
        sample = flat[idx[rng.integers(0, len(idx), (iterations, 3))]]  # K x 3 x 3
        normal = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
        norm = np.linalg.norm(normal, axis=1)
        good = norm > 1e-9
        if not good.any():
            break
        normal = normal[good] / norm[good, None]
        d = -np.einsum("kj,kj->k", normal, sample[good, 0])
        probe = idx[rng.integers(0, len(idx), min(len(idx), 3000))]
        dist = np.abs(flat32.take(probe, axis=0) @ normal.T.astype(np.float32) + d.astype(np.float32))
        inl = (dist < tol32[probe, None]).sum(0)
        best = int(np.argmax(inl))
        n, dd = normal[best], d[best]
        for _refit in range(2):
            sel = _rows(flat, remaining & (np.abs(flat @ n + dd) < tol_map))
            if len(sel) < 3:
                break
            n, centre = _plane_through(sel)
            dd = -float(n @ centre)
        res = flat @ n + dd
        coef = _warp(res, remaining, tol_map, A)
        res -= A @ coef
        sigma = _band_sigma(z, res, remaining, tol_map)
        mask = remaining & (np.abs(res) < _band(z, sigma, tol_map))
        if mask.sum() < min_fraction * n_valid:
            break
        remaining &= ~mask
        sel = _rows(flat, mask)
        face = _extent(sel) < max_object  # an object's face (a monitor, a box side), not background
        centre = _centroid(sel)
        up = (abs(n[1]) > 0.85 and n[1] > 0) or (abs(n[1]) <= 0.85 and n @ centre > 0)
        fits.append((n, dd, coef, sigma, face, -1.0 if up else 1.0, centre))
    # drawn on the whole grid
    full = pts.reshape(-1, 3)
    z = full[:, 2]
    tol_map = plane_tolerance(z)
    remaining = valid.reshape(-1).copy()
    found = []
    for n, dd, coef, sigma, face, sign, centre in fits:
        res = full @ n.astype(np.float32) + np.float32(dd)
        if coef.any():
            res -= _quadratic_grid(coef, h, w).reshape(-1)
        mask = remaining & (np.abs(res) < _band(z, sigma, tol_map))
        remaining &= ~mask
        if not face:  # normals up for floors, towards the camera for walls: d is then how far back it lies
            found.append((mask.reshape(h, w), sign * n, sign * dd, centre))
    # Of parallel planes less than 60 cm apart, the farthest back (the wall, the floor) is the
    # background; the nearer ones are slabs standing proud of it (a door, a cupboard's front, a
    # box's top) and stay object surface, however much of the view they fill.
    return [(mask, n, dd, centre) for mask, n, dd, centre in found
            if not any(abs(n @ n2) > 0.97 and d2 > dd and d2 - dd < 0.6 for _, n2, d2, _ in found)]


def _object_sides(fits: list, pts: np.ndarray, col: np.ndarray, narrow: float = 1.0) -> list:
    """`fits` less the upright planes narrower than `narrow` metres along the floor whose colour
    is not the walls': a refrigerator's side at the image's edge, 1.7 m tall, is as big as a wall
    strip past a corner (both are 'over 0.8 m across'), but of its own colour. Upright is square
    to the floor the frame shows (within 10 degrees); the walls' colour is that of the upright
    planes at least `narrow` wide. Without a floor or such a wall (a desk seen from above, a
    TUM frame), every plane stays. (Every 7th pixel of a plane is enough for its width and colour.)"""
    floor = next((n for _, n, _, centre in fits if abs(n[1]) > 0.85 and centre[1] > 0.1), None)
    if floor is None:
        return fits
    flat, rgb = pts.reshape(-1, 3), col.reshape(-1, 3)
    sample = [np.flatnonzero(m.reshape(-1))[::7] for m, *_ in fits]
    upright = [abs(n @ floor) < 0.17 for _, n, _, _ in fits]
    width = [float(np.diff(_quantile(flat[i] @ _unit(np.cross(n, floor)), (0.05, 0.95)))[0]) if u else 0.0
             for i, (_, n, _, _), u in zip(sample, fits, upright)]
    wide = [i for i, u, w in zip(sample, upright, width) if u and w >= narrow]
    if not wide:
        return fits
    walls = _chromaticity(np.median(rgb[np.concatenate(wide)], 0))
    return [f for f, i, u, w in zip(fits, sample, upright, width)
            if not (u and w < narrow and np.linalg.norm(_chromaticity(np.median(rgb[i], 0)) - walls) > 0.004)]


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / max(float(np.linalg.norm(v)), 1e-9)).astype(np.float32)


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    """r and g over r + g + b: a colour less its brightness (shading scales all three channels)."""
    rgb = np.asarray(rgb, np.float64) + 1.0 / 255
    return rgb[:2] / rgb.sum()


def _colour_departures(col: np.ndarray, mask: np.ndarray, threshold: float, step: int = 4,
                       fit: float | None = None) -> list[np.ndarray]:
    """Plane pixels whose colour (`col`, averaged over 3 x 3 pixels) departs from the plane's
    own (robust quadratic colour model, fitted by its normal equations: 6 x 6, not N x 6).

    The model starts from the plane's commonest colour. A plane can be two-coloured (a door
    filling half of the view beside its wall fits the same plane within the noise): when the
    first model explains less than 60 % of it, the rest gets a model of its own, and the
    departures from each are returned. Models are fitted on every `step`-th pixel of the plane
    (six coefficients need no more) and tested once on the whole image. Its inliers are the
    pixels within `fit` of it (default `threshold`): a tighter `fit` keeps a large faint region
    out of the model it is to depart from."""
    fit = threshold if fit is None else fit
    idx = np.flatnonzero(mask)
    if len(idx) < 50:
        return []
    h, w = mask.shape
    sub = idx[::step]
    v, u = np.divmod(sub, w)
    A = _quadratic_basis(u.astype(np.float32), v.astype(np.float32), w, h)
    target = col.reshape(-1, 3).take(sub, axis=0)
    win = _window(mask, 3)
    todo = mask
    out = []
    for _ in range(2):
        left = todo.reshape(-1)[sub]
        q = np.clip((target[left] * 8).astype(np.int64), 0, 7)
        code = q[:, 0] * 64 + q[:, 1] * 8 + q[:, 2]
        mode = (np.array(np.unravel_index(np.bincount(code, minlength=512).argmax(), (8, 8, 8))) + 0.5) / 8
        inlier = left & (_distance(target, mode) < 0.15)
        for _ in range(3):
            if inlier.sum() < 12:
                return out
            Ai = _rows(A, inlier)
            coef = np.linalg.solve(Ai.T @ Ai + 1e-6 * np.eye(6), Ai.T @ _rows(target, inlier))
            inlier = _distance(target, A @ coef) < fit
        # tested on the plane's window only (the plane is all that can depart)
        far = sum((col[win][..., k] - _quadratic_grid(coef[:, k], h, w, win)) ** 2 for k in range(3))
        departs = mask[win] & (far >= threshold**2)
        # close first: a texture (wood grain, print) crosses the plane's colour and would split a region
        found = np.zeros_like(mask)
        found[win] = _open(_close(departs, 3) & mask[win], 1)
        out.append(found)
        if departs.sum() <= 0.4 * len(idx):
            break
        todo = np.zeros_like(mask)
        todo[win] = departs
    return out


def _texture(rgb: np.ndarray, stride: int) -> np.ndarray:
    """Grain: the RMS over 3 x 3 cells of the stride grid of the grey level less its blur (sigma 1.5
    pixels of the full image). A woven screen on a wall is the wall's colour, not its
    grain; shading, shadows and vignetting are smooth and leave no grain."""
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(1 / 255)
    fine = g - cv2.GaussianBlur(g, (7, 7), 1.5)
    h, w = g.shape
    grid = ((w + stride - 1) // stride, (h + stride - 1) // stride)
    energy = cv2.resize(fine * fine, grid, interpolation=cv2.INTER_AREA)
    return np.sqrt(cv2.blur(energy, (3, 3)))


def _texture_departures(texture: np.ndarray, mask: np.ndarray, coloured: list[np.ndarray],
                        ratio: float = TEXTURE_RATIO) -> np.ndarray:
    """Plane pixels whose grain is `ratio` times the plane's median, away from the plane's rim
    (where the window takes in what lies beside it) and from what departs in colour already (a
    board is proposed whole by its colour, and its grain would cut it into pieces)."""
    out = np.zeros_like(mask)
    win = _window(mask, 3)  # (the plane's window holds all of it: the steps below reach 3 pixels)
    if win is None:
        return out
    inner = _erode(mask[win], 2)
    for c in coloured:
        inner &= ~_dilate(c[win], 3)
    if inner.sum() < 50:
        return out
    grain = texture[win]
    level = float(np.median(grain[inner]))
    busy = inner & (grain > ratio * level + 0.5 / 255)
    out[win] = _open(_close(busy, 3) & mask[win], 3)
    return out


def _distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between the rows of a and b (colours)."""
    d = a - b
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def _components(mask: np.ndarray, min_area: int, base_score: float, pts=None, floor=None, camera=None,
                planes=()):
    """Boxes and scores of connected components.

    With 3D points: a component lying mostly within the noise band of a removed plane is what
    the plane's fit left over (strips along wall corners), not an object, and is dropped; a
    component within 15 cm of the floor is extended down to its footprint there, since the
    bottom of things standing on the floor is lost in the floor's noise band. Boxes, areas and
    fills come from OpenCV's labelling with statistics, at once for all components."""
    win = _window(mask, 0)
    if win is None:
        return []
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask[win].view(np.uint8), connectivity=4)
    x0, y0, bw, bh, area = stats[1:].T.astype(np.int64)
    top, left = win[0].start, win[1].start  # labels are the window's, boxes the image's
    x0, y0 = x0 + left, y0 + top
    score = np.clip(base_score * (0.4 + 0.6 * area / (bw * bh)) * (1 - np.exp(-area / (4 * min_area))), 0.01, 1.0)
    keep = area >= min_area
    if pts is None:  # without depth, a thin sliver is a crease or a shading edge, not a thing
        short, long = np.minimum(bw, bh), np.maximum(bw, bh)
        keep &= ~((short * 8 < long) & (short < 12))
        return [([int(x0[k]), int(y0[k]), int(x0[k] + bw[k]), int(y0[k] + bh[k])], float(score[k]))
                for k in np.flatnonzero(keep)]
    out, extents = [], []
    h = mask.shape[0]
    for k in np.flatnonzero(keep):
        sl = slice(y0[k], y0[k] + bh[k]), slice(x0[k], x0[k] + bw[k])
        y1 = int(y0[k] + bh[k])
        every = max(1, int(np.sqrt(area[k] / 2000)))  # (its statistics need no more than ~2000 points)
        mine = labels[y0[k] - top:y0[k] - top + bh[k], x0[k] - left:x0[k] - left + bw[k]]
        comp = _rows(pts[sl][::every, ::every].reshape(-1, 3), (mine[::every, ::every] == k + 1).reshape(-1))
        tol = 1.3 * plane_tolerance(comp[:, 2])
        if any(np.mean(np.abs(comp @ n + d) < tol) > 0.7 for n, d in planes):
            continue
        if floor is not None:
            normal, d = floor
            height = comp @ normal + d
            if _quantile(height, 0.05) < 0.15:
                foot = comp - height[:, None] * normal  # dropped onto the floor
                fx, fy, cx, cy = camera
                front = foot[:, 2] > 0.05
                if front.sum() > 10:
                    v = foot[front, 1] / foot[front, 2] * fy + cy
                    y1 = int(min(h, max(y1, np.ceil(_quantile(v, 0.97)))))
        out.append(([int(x0[k]), int(y0[k]), int(x0[k] + bw[k]), y1], float(score[k])))
        extents.append(_quantile(comp, (0.02, 0.98)))
    return out + _merged(out, extents)


def _merged(props: list, extents: list, gap: float = 0.08) -> list:
    """Union boxes of parts that touch in 3D (a desk's legs and top, a chair's seat and back),
    proposed beside the parts themselves."""
    n = len(props)
    if n < 2 or len(extents) != n:  # (components without depth have no 3D extent)
        return []
    lo = np.array([e[0] for e in extents])
    hi = np.array([e[1] for e in extents])
    touch = ((lo[:, None] <= hi[None] + gap) & (lo[None] <= hi[:, None] + gap)).all(-1)
    group = np.arange(n)
    for i in range(n):  # union-find over touching pairs
        for j in np.flatnonzero(touch[i]):
            a, b = group[i], group[j]
            if a != b:
                group[group == b] = a
    out = []
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        if len(members) < 2:
            continue
        boxes = np.array([props[k][0] for k in members])
        out.append(([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()],
                    0.9 * max(props[k][1] for k in members)))
    return out


def _touches_border(box, w, h) -> bool:
    return box[0] <= 0 or box[1] <= 0 or box[2] >= w or box[3] >= h


# ---- messages ---------------------------------------------------------------------------

def detection_array(header, boxes: np.ndarray, scores: np.ndarray, names: list[str]):
    dets = []
    for k, (box, score, name) in enumerate(zip(boxes, scores, names)):
        x1, y1, x2, y2 = (float(v) for v in box)
        hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose",
                           hypothesis=REGISTRY.new("vision_msgs/msg/ObjectHypothesis", class_id=name, score=float(score)))
        bbox = REGISTRY.new("vision_msgs/msg/BoundingBox2D",
                            center=REGISTRY.new("vision_msgs/msg/Pose2D", position=REGISTRY.new(
                                "vision_msgs/msg/Point2D", x=(x1 + x2) / 2, y=(y1 + y2) / 2)),
                            size_x=x2 - x1, size_y=y2 - y1)
        dets.append(REGISTRY.new("vision_msgs/msg/Detection2D", header=header, results=[hyp], bbox=bbox, id=str(k)))
    return REGISTRY.new("vision_msgs/msg/Detection2DArray", header=header, detections=dets)
