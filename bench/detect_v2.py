"""The depth backend as detect v2 had it (main before issue 20), kept unchanged as the anchor of
bench/detect.py: the ratio of today's backend to it is measured in the same run, on the same frames.
Not used by the pipeline."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from matlens.stages.yolo import nms

V2_PARAMS = {"colour_threshold": 0.09}  # v2's defaults where today's differ

# ---- the depth backend ------------------------------------------------------------------

def depth_proposals_v2(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, c: dict, seed: int = 0):
    """Boxes (x1, y1, x2, y2) and scores of object proposals from one RGB-D frame."""
    s = c["stride"]
    raw = depth_mm[::s, ::s].astype(np.float32) / 1000.0
    col = rgb[::s, ::s].astype(np.float32) / 255.0
    h, w = raw.shape
    fx, fy, cx, cy = K[0] / s, K[4] / s, K[2] / s, K[5] / s
    valid = raw > 0
    # average valid depth over 5 x 5 pixels (normalised convolution): 5x less noise for the plane
    # tests, so a plane's noise band no longer swallows what stands on it a few metres away
    weight = ndimage.uniform_filter(valid.astype(np.float32), 5)
    z = np.where(valid, ndimage.uniform_filter(raw, 5) / np.maximum(weight, 1e-6), 0.0).astype(np.float32)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = np.stack([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z], -1)
    rng = np.random.default_rng(seed)
    planes = _remove_planes(pts, valid, c["max_planes"], c["plane_fraction"], rng)
    plane_any = np.any(planes, axis=0) if planes else np.zeros_like(valid)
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
    fits = [_fit_plane(pts[m]) for m in planes]
    floor = next(((n, d) for n, d, centre in fits if abs(n[1]) > 0.85 and centre[1] > 0.1), None)
    props += _components(surface, min_area, 1.0, pts=pts, floor=floor, camera=(fx, fy, cx, cy),
                         planes=[(n, d) for n, d, _ in fits])
    # things side by side on a desk touch without a depth step between them: the surface opened
    # by a few pixels cuts the narrow bridges, and its pieces are proposed beside the whole
    opened = ndimage.binary_opening(surface, iterations=c["split"]) if c["split"] else None
    if opened is not None:
        props += [(b, 0.6 * sc) for b, sc in _components(opened, min_area, 1.0, pts=pts, floor=floor,
                                                           camera=(fx, fy, cx, cy), planes=[(n, d) for n, d, _ in fits])]
    smooth_col = ndimage.uniform_filter(col, size=(3, 3, 1)) if planes else None
    for mask in planes:  # things flush with a plane, told apart by colour
        for departs in _colour_departures(smooth_col, mask, c["colour_threshold"]):
            props += _components(departs, min_area, 0.8)
    # no return: glass, and black glossy screens; the speckle of stray returns inside a screen
    # is closed over first, so one screen is one hole, not a dozen
    # is closed over first, so one screen is one hole, not a dozen. Only holes inside the sensor's
    # footprint count, and one that reaches its edge only if it is small (a screen at the top of
    # the view; a big one is what lies out of range)
    foot = _footprint(valid)
    holes = ndimage.binary_closing(~valid, iterations=2, border_value=1) & ~ndimage.binary_dilation(edge, iterations=2)
    holes = ndimage.binary_opening(holes & foot, iterations=2)
    fx0, fy0, fx1, fy1 = _bounds(foot)
    props += [p for p in _components(holes, min_area, 0.5)
              if not _touches_border(np.subtract(p[0], [fx0, fy0, fx0, fy0]), fx1 - fx0, fy1 - fy0)
              or (p[0][2] - p[0][0]) * (p[0][3] - p[0][1]) < 0.3 * h * w]
    if not props:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    boxes = _to_image_border(np.array([p[0] for p in props], np.float32), valid) * s
    scores = np.array([p[1] for p in props], np.float32)
    keep = nms(boxes, scores, 0.7)[:c["max_boxes"]]
    return boxes[keep], scores[keep]


def _bounds(foot: np.ndarray) -> tuple[int, int, int, int]:
    """x0, y0, x1, y1 of the sensor's footprint (the whole image when it has no depth at all)."""
    ys, xs = np.nonzero(foot)
    if len(xs) == 0:
        return 0, 0, foot.shape[1], foot.shape[0]
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def _footprint(valid: np.ndarray) -> np.ndarray:
    """The image less its dead bands: rows and columns at the sides with (almost) no depth at all."""
    rows, cols = valid.mean(1) > 0.05, valid.mean(0) > 0.05
    foot = np.zeros_like(valid)
    if rows.any() and cols.any():
        top, bottom = int(np.argmax(rows)), len(rows) - int(np.argmax(rows[::-1]))
        left, right = int(np.argmax(cols)), len(cols) - int(np.argmax(cols[::-1]))
        foot[top:bottom, left:right] = True
    return foot


def _to_image_border(boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Boxes that reach a band of the image where the sensor returns no depth at all (a Kinect's
    registered depth lacks its top rows and right columns, a D435's its left columns) carried
    on to the image edge: the object goes on where the depth stops."""
    h, w = valid.shape
    left, top, right, bottom = _bounds(_footprint(valid))
    out = boxes.copy()
    out[:, 0] = np.where(out[:, 0] <= left + 1, 0, out[:, 0])
    out[:, 1] = np.where(out[:, 1] <= top + 1, 0, out[:, 1])
    out[:, 2] = np.where(out[:, 2] >= right - 1, w, out[:, 2])
    out[:, 3] = np.where(out[:, 3] >= bottom - 1, h, out[:, 3])
    return out


def plane_tolerance(z):
    """Distance from a plane still counted on it: 2.5 sigma of D435 noise after the 5 x 5 average, plus 1 cm."""
    return 0.01 + 0.003 * z**2


def _plane_band(flat, n, d, remaining, tol_base):
    """Per-pixel distance from the plane still counted on it, widened to the plane's own noise.

    The sensor model (plane_tolerance) is the floor of it; real depth spreads wider (a D435's
    error at 2 m, a desk not flat to the millimetre), so the spread of the pixels near the
    plane, as a multiple of z^2 (the stereo / structured-light error law), sets the band:
    1 cm + 2.5 robust sigma, at most twice the model's."""
    res = np.abs(flat @ n + d)
    zz = np.maximum(flat[:, 2], 0.1) ** 2
    near = remaining & (res < 2 * tol_base)
    if near.sum() < 50:
        return tol_base
    sigma = 1.4826 * np.median(res[near] / zz[near])
    return np.clip(0.01 + 2.5 * sigma * zz, tol_base, 1.5 * tol_base)


def _least_normal(centred: np.ndarray) -> np.ndarray:
    """The direction of least spread of centred points: the plane's normal (the eigenvector of
    the 3 x 3 scatter matrix, as the SVD's last right singular vector, without an N x 3 SVD)."""
    return np.linalg.eigh(centred.T @ centred)[1][:, 0]


def _extent(sel: np.ndarray) -> float:
    """The larger of a plane's two in-plane sizes, metres (5th to 95th percentile of its pixels)."""
    sub = sel[:: max(1, len(sel) // 4000)]
    centre = sub.mean(0)
    axes = np.linalg.svd(sub - centre, full_matrices=False)[2][:2]
    proj = (sub - centre) @ axes.T
    return float((np.percentile(proj, 95, axis=0) - np.percentile(proj, 5, axis=0)).max())


def _remove_planes(pts, valid, max_planes, min_fraction, rng, iterations=60, max_object=0.8):
    """Masks of the dominant planes, largest first (RANSAC, then a least-squares refit); planes
    under `max_object` metres across are left to the object components."""
    found = []
    remaining = valid.copy()
    n_valid = int(valid.sum())
    z = pts[..., 2]
    tol_map = plane_tolerance(z)
    flat = pts.reshape(-1, 3).astype(np.float64)  # once: every plane test below is in float64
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
        dist = np.abs(flat[probe] @ normal.T + d)
        inl = (dist < tol_map.reshape(-1)[probe, None]).sum(0)
        best = int(np.argmax(inl))
        n, dd = normal[best], d[best]
        for _refit in range(2):
            inliers = remaining.reshape(-1) & (np.abs(flat @ n + dd) < tol_map.reshape(-1))
            sel = flat[inliers]
            if len(sel) < 3:
                break
            centre = sel.mean(0)
            n = _least_normal(sel - centre)
            dd = -float(n @ centre)
        tol = _plane_band(flat, n, dd, remaining.reshape(-1), tol_map.reshape(-1))
        mask = (remaining.reshape(-1) & (np.abs(flat @ n + dd) < tol)).reshape(valid.shape)
        if mask.sum() < min_fraction * n_valid:
            break
        remaining &= ~mask
        sel = flat[mask.reshape(-1)]
        if _extent(sel) < max_object:
            continue  # a plane smaller than this is an object's face (a monitor, a box side), not background
        centre = sel.mean(0)
        if (abs(n[1]) > 0.85 and n[1] > 0) or (abs(n[1]) <= 0.85 and n @ centre > 0):
            n, dd = -n, -dd  # up for floors, towards the camera for walls: d is then how far back it lies
        found.append((mask, n, dd))
    # Of parallel planes less than 60 cm apart, the farthest back (the wall, the floor) is the
    # background; the nearer ones are slabs standing proud of it (a door, a cupboard's front, a
    # box's top) and stay object surface, however much of the view they fill.
    return [mask for mask, n, dd in found
            if not any(abs(n @ n2) > 0.97 and d2 > dd and d2 - dd < 0.6 for _, n2, d2 in found)]


def _colour_departures(col: np.ndarray, mask: np.ndarray, threshold: float) -> list[np.ndarray]:
    """Plane pixels whose colour (`col`, averaged over 3 x 3 pixels) departs from the plane's
    own (robust quadratic colour model, fitted by its normal equations: 6 x 6, not N x 6).

    The model starts from the plane's commonest colour. A plane can be two-coloured (a door
    filling half of the view beside its wall fits the same plane within the noise): when the
    first model explains less than 60 % of it, the rest gets a model of its own, and the
    departures from each are returned."""
    v, u = np.nonzero(mask)
    if len(u) < 50:
        return []
    h, w = mask.shape
    x, y = u / w - 0.5, v / h - 0.5
    A = np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], 1)
    target = col[v, u]
    todo = np.ones(len(u), bool)
    out = []
    for _ in range(2):
        q = np.clip((target[todo] * 8).astype(np.int64), 0, 7)
        code = q[:, 0] * 64 + q[:, 1] * 8 + q[:, 2]
        mode = (np.array(np.unravel_index(np.bincount(code, minlength=512).argmax(), (8, 8, 8))) + 0.5) / 8
        inlier = todo & (np.linalg.norm(target - mode, axis=1) < 0.15)
        for _ in range(3):
            if inlier.sum() < 12:
                return out
            Ai = A[inlier]
            coef = np.linalg.solve(Ai.T @ Ai + 1e-9 * np.eye(6), Ai.T @ target[inlier])
            resid = np.linalg.norm(target - A @ coef, axis=1)
            inlier = resid < threshold
        departs = np.zeros_like(mask)
        departs[v, u] = ~inlier
        # close first: a texture (wood grain, print) crosses the plane's colour and would split a region
        out.append(ndimage.binary_opening(ndimage.binary_closing(departs, iterations=3) & mask, iterations=1))
        if inlier.mean() >= 0.6:
            break
        todo = ~inlier
    return out


def _fit_plane(sel: np.ndarray):
    """(unit normal facing up or towards the camera, d, centroid) of a least-squares plane."""
    centre = sel.mean(0)
    n = np.linalg.svd(sel[:: max(1, len(sel) // 2000)] - centre, full_matrices=False)[2][-1]
    if (abs(n[1]) > 0.85 and n[1] > 0) or (abs(n[1]) <= 0.85 and n @ centre > 0):
        n = -n  # the floor's normal points up (optical y is down); a wall's towards the camera
    return n, -float(n @ centre), centre


def _components(mask: np.ndarray, min_area: int, base_score: float, pts=None, floor=None, camera=None,
                planes=()):
    """Boxes and scores of connected components.

    With 3D points: a component lying mostly within the noise band of a removed plane is what
    the plane's fit left over (strips along wall corners), not an object, and is dropped; a
    component within 15 cm of the floor is extended down to its footprint there, since the
    bottom of things standing on the floor is lost in the floor's noise band."""
    labels, n = ndimage.label(mask)
    if n == 0:
        return []
    areas = np.bincount(labels.reshape(-1), minlength=n + 1)
    out, extents = [], []
    h, w = mask.shape
    for i, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None or areas[i] < min_area:
            continue
        ys, xs = sl
        x0, y0, x1, y1 = xs.start, ys.start, xs.stop, ys.stop
        box_area = (y1 - y0) * (x1 - x0)
        if pts is not None:
            comp = pts[sl][labels[sl] == i]
            tol = 1.3 * plane_tolerance(comp[:, 2])
            if any(np.mean(np.abs(comp @ n + d) < tol) > 0.7 for n, d in planes):
                continue
            if floor is not None:
                normal, d = floor
                height = comp @ normal + d
                if np.percentile(height, 5) < 0.15:
                    foot = comp - height[:, None] * normal  # dropped onto the floor
                    fx, fy, cx, cy = camera
                    front = foot[:, 2] > 0.05
                    if front.sum() > 10:
                        v = foot[front, 1] / foot[front, 2] * fy + cy
                        y1 = int(min(h, max(y1, np.ceil(np.percentile(v, 97)))))
        elif min(x1 - x0, y1 - y0) * 8 < max(x1 - x0, y1 - y0) and min(x1 - x0, y1 - y0) < 12:
            continue  # without depth, a thin sliver is a crease or a shading edge, not a thing
        fill = areas[i] / box_area
        score = base_score * (0.4 + 0.6 * fill) * (1 - np.exp(-areas[i] / (4 * min_area)))
        out.append(([x0, y0, x1, y1], float(np.clip(score, 0.01, 1.0))))
        if pts is not None:
            extents.append((np.percentile(comp, 2, axis=0), np.percentile(comp, 98, axis=0)))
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
