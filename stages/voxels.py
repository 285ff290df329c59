"""The voxel hash of the dense map and multi-scale connected components (MSCC) over it.

Voxels are keyed by their integer coordinates packed into one int64 (21 bits per axis, so
+-2^20 voxels: +-42 km at 4 cm). `VoxelMap` keeps its voxels sorted by key (a lookup is a
binary search, not a Python dict probe per voxel) and, per voxel, the keyframes that put a point
in it (observations), the points and their colour sum. Memory is bounded by `max_voxels`:
past it the map drops the voxels seen in the fewest keyframes (stray returns, flying pixels)
and, among equals, those seen longest ago, down to 80 % of the cap.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack(ijk: np.ndarray) -> np.ndarray:
    ijk = np.asarray(ijk, np.int64) + _OFF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def unpack(keys: np.ndarray) -> np.ndarray:
    keys = np.asarray(keys, np.int64)
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], 1) - _OFF


def first_axis_run(keys: np.ndarray, lo: int, hi: int) -> slice:
    """The rows of sorted `keys` whose first coordinate lies in [lo, hi]: one run, since the first
    coordinate is the key's most significant bits (a search instead of a pass over the map)."""
    start, stop = (np.asarray([lo, hi + 1], np.int64) + _OFF) << (2 * _BITS)
    return slice(int(np.searchsorted(keys, start)), int(np.searchsorted(keys, stop)))


def rows_in(keys: np.ndarray, query: np.ndarray) -> np.ndarray:
    """The rows of sorted `keys` that hold one of `query`'s keys (those it lacks left out; a
    key asked twice gives its row twice): a binary search per query, no sort of the map."""
    if not len(keys):
        return np.zeros(0, np.int64)
    rows = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
    return rows[keys[rows] == query]


def dilated_rows(keys: np.ndarray, members: np.ndarray) -> np.ndarray:
    """A mask over sorted `keys`: the voxels that are one of `members` or one of their 26
    neighbours. Each neighbour offset is looked up as a whole (sorted members plus a constant
    stay sorted), not as one 27-fold array sorted again."""
    mask = np.zeros(len(keys), bool)
    members = np.unique(members)
    for step in NEIGHBOUR_STEPS:
        mask[rows_in(keys, members + step)] = True
    return mask


CARVE_RATIO = 2.0  # a voxel is free space once seen through more than this many times as often as seen (OctoMap's
# log-odds of a hit, 0.85, and a miss, 0.4: about two misses outweigh a hit)


class VoxelMap:
    def __init__(self, voxel_size: float, max_voxels: int):
        self.voxel_size = voxel_size
        self.max_voxels = max_voxels
        self.keys = np.zeros(0, np.int64)
        self.obs = np.zeros(0, np.uint32)
        self.points = np.zeros(0, np.uint32)
        self.rgb_sum = np.zeros((0, 3), np.float64)
        self.last = np.zeros(0, np.int32)
        self.structure = np.zeros(0, np.uint32)  # keyframes in which the voxel lay on a wall or the floor
        self.through = np.zeros(0, np.uint32)  # keyframes that saw a surface beyond the voxel (see_through)

    def __len__(self) -> int:
        return len(self.keys)

    def keys_of(self, pts: np.ndarray) -> np.ndarray:
        return pack(np.floor(pts / self.voxel_size))

    def integrate(self, pts: np.ndarray, rgb: np.ndarray | None, frame: int,
                  structure: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Add one keyframe's points (map frame; `structure` flags those on walls or the floor);
        returns (keys of the voxels it touched, sorted; per point, its voxel's position there)."""
        keys = self.keys_of(pts)
        uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        rows = np.searchsorted(self.keys, uniq)
        new = rows == len(self.keys)
        new[~new] = self.keys[rows[~new]] != uniq[~new]
        if new.any():
            at = rows[new]  # where the new keys go, keeping the arrays sorted
            self.keys = np.insert(self.keys, at, uniq[new])
            self.obs, self.points, self.last, self.structure, self.through = (
                np.insert(a, at, 0) for a in (self.obs, self.points, self.last, self.structure, self.through))
            self.rgb_sum = np.insert(self.rgb_sum, at, 0.0, axis=0)
            rows = np.searchsorted(self.keys, uniq)
        self.obs[rows] += 1
        if structure is not None:
            self.structure[rows] += (np.bincount(inverse, weights=structure, minlength=len(uniq)) * 2 > counts)
        self.points[rows] += counts.astype(np.uint32)
        self.last[rows] = frame
        if rgb is not None:
            for ch in range(3):
                self.rgb_sum[rows, ch] += np.bincount(inverse, weights=rgb[:, ch], minlength=len(uniq))
        if len(self.keys) > self.max_voxels:
            self.prune(int(0.8 * self.max_voxels))
        return uniq, inverse

    def prune(self, target: int) -> None:
        order = np.lexsort((self.last, self.obs))  # fewest observations first, then oldest
        keep = np.sort(order[len(order) - target:])  # (still sorted by key)
        self.keys, self.obs, self.points = self.keys[keep], self.obs[keep], self.points[keep]
        self.rgb_sum, self.last, self.structure = self.rgb_sum[keep], self.last[keep], self.structure[keep]
        self.through = self.through[keep]

    def see_through(self, T: np.ndarray, K: np.ndarray, grid: np.ndarray, stride: int, sigma: float) -> None:
        """Count a keyframe against each voxel it saw through: the nearest depth of `grid` (a
        depth_grid: metres at every `stride`-th pixel, 0 none) in the 3 x 3 samples around the
        voxel's centre, of those that have one, lies beyond it by more than two voxels and three
        times the depth noise (`sigma` in inverse metres). Depth past the map's `max_depth` counts:
        a far wall seen through a voxel is evidence, if too noisy to map. A flying pixel at an
        object's edge, smoothed halfway to the wall behind, puts a voxel in the air once; the views
        from elsewhere see the wall through it."""
        if not len(self.keys):
            return
        cam = ((unpack(self.keys) + 0.5) * self.voxel_size - T[:3, 3]) @ T[:3, :3]
        z = cam[:, 2]
        ahead = np.flatnonzero(z > 0.1)
        z = z[ahead]
        gu = np.floor((K[0] * cam[ahead, 0] / z + K[2]) / stride).astype(np.int64)
        gv = np.floor((K[4] * cam[ahead, 1] / z + K[5]) / stride).astype(np.int64)
        h, w = grid.shape
        inside = (gu >= 0) & (gu < w) & (gv >= 0) & (gv < h)
        ahead, z, gu, gv = ahead[inside], z[inside], gu[inside], gv[inside]
        # the nearest depth in a 3 x 3 window, of the pixels that have one (a depth jump's pixels have
        # none: smooth_depth drops them); none at all is no evidence
        nearest = cv2.erode(np.where(grid > 0, grid, np.float32(np.inf)), np.ones((3, 3), np.uint8),
                            borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
        seen = nearest[gv, gu]
        beyond = np.isfinite(seen) & (seen > z + np.maximum(2 * self.voxel_size, 3 * sigma * z * z))
        self.through[ahead[beyond]] += 1

    def carved(self) -> np.ndarray:
        """Per voxel: seen through (see_through) more than CARVE_RATIO times as often as seen (a
        voxel exists once seen, so a voxel seen once must be seen through three times)."""
        return self.through > CARVE_RATIO * self.obs

    def colours(self, rows=slice(None)) -> np.ndarray:
        """Mean colour (uint8 RGB) of the voxels at `rows` (all by default)."""
        return np.clip(self.rgb_sum[rows] / np.maximum(self.points[rows], 1)[:, None], 0, 255).astype(np.uint8)


# ---- MSCC ---------------------------------------------------------------------------------

_HALF = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)]
# added to a packed key: the key of a voxel and of its 26 neighbours
NEIGHBOUR_STEPS = np.array([(a << (2 * _BITS)) + (b << _BITS) + c for a in (-1, 0, 1) for b in (-1, 0, 1)
                            for c in (-1, 0, 1)], np.int64)


def components(ijk: np.ndarray) -> np.ndarray:
    """26-connected components of a set of integer voxels: a component id per voxel."""
    keys = pack(ijk)
    uniq, inverse = np.unique(keys, return_inverse=True)
    rows, cols = [], []
    for d in _HALF:
        step = (d[0] << (2 * _BITS)) + (d[1] << _BITS) + d[2]
        nk = uniq + step
        pos = np.minimum(np.searchsorted(uniq, nk), len(uniq) - 1)
        hit = np.flatnonzero(uniq[pos] == nk)
        rows.append(hit)
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(len(uniq), len(uniq)))
    _, labels = connected_components(graph, directed=False)
    return labels[inverse]


def mscc(ijk: np.ndarray, factors=(4, 2, 1), min_voxels: int = 20) -> np.ndarray:
    """Multi-scale connected components: segment ids (1..n) per voxel.

    Components at the coarsest scale (cells of `factors[0]` voxels) bridge small gaps and
    holes in the surface. At each finer scale a segment is split where it falls apart into two
    or more pieces of at least `min_voxels` voxels each; smaller fragments (noise, thin bridges)
    join the nearest of those pieces, so a finer scale never shreds a segment into crumbs."""
    ijk = np.asarray(ijk, np.int64)
    if len(ijk) == 0:
        return np.zeros(0, np.uint32)
    seg = None
    for f in factors:
        comp = components(np.floor_divide(ijk, f))
        if seg is None:
            seg = comp
            continue
        pair_key = seg.astype(np.int64) * (int(comp.max()) + 1) + comp
        pairs, pinv, pcount = np.unique(pair_key, return_inverse=True, return_counts=True)
        pseg = pairs // (int(comp.max()) + 1)
        significant = pcount >= min_voxels
        n_sig = np.bincount(pseg[significant], minlength=int(seg.max()) + 1)
        split = n_sig[pseg] >= 2                       # per pair: its segment is being split
        if not split.any():
            continue
        centre = np.stack([np.bincount(pinv, weights=ijk[:, a]) for a in range(3)], 1) / pcount[:, None]
        target = np.arange(len(pairs))                 # pair -> the pair whose piece it becomes
        for s in np.unique(pseg[split]):
            members = np.flatnonzero(pseg == s)
            big, small = members[significant[members]], members[~significant[members]]
            if len(small):
                d = np.linalg.norm(centre[small, None] - centre[None, big], axis=2)
                target[small] = big[d.argmin(1)]
        new = np.where(split[pinv], len(seg) + target[pinv], seg)  # split pieces get fresh ids
        seg = np.unique(new, return_inverse=True)[1]
    return (np.unique(seg, return_inverse=True)[1] + 1).astype(np.uint32)
