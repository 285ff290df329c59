"""map: depth, poses, boxes and materials become a 3D material map (thesis §3.5, done densely).

Per processed frame: every `every`-th frame with a pose (frames SLAM reports LOST are skipped),
or with `keyframes_only` the SLAM keyframes of /matlens/slam/state. Every 3rd frame is the
default because SLAM keyframes are picked for tracking, not mapping: 8 in 300 frames of the
simulated rover, too few views for carving and material fusion. `every = 0` maps the frames
that carry detections instead (the shipped flows: detect runs on every third frame, so the
networks spend nothing on frames the map would skip).

- Dense cloud: the depth, averaged over `smooth` x `smooth` pixels in inverse depth (see
  smooth_depth: without it D435 noise at 3 m smears every surface over a 20 cm thick shell),
  every `stride`-th pixel up to `max_depth`, is back-projected with the frame's pose into the
  voxel hash of stages/voxels.py (colour, observation counts, bounded by `max_voxels`).
- Free space (`carve`): each mapped frame also counts, per voxel of the map, whether its depth
  around the voxel's pixel lies beyond it (VoxelMap.see_through). A voxel seen through more than
  twice as often as seen is free space (OctoMap's odds of a hit and a miss): the
  flying pixels a depth edge leaves in the air beside an object. It is in no object and not in
  the map.
- Structure: points within `floor_clearance` of the floor and points on walls are structure;
  each voxel counts the frames it was. Walls (_walls) are the frame's vertical planes 1.2 m
  tall holding `wall_fraction` of its points, or a fifth of that when the plane bounds the
  view (a side wall at a grazing angle, the strip past a corner), less the fronts of things
  10-60 cm before a wall; a wall that bounded a view is remembered (if flat: WALL_SLOPE) and
  marks its points in every later frame whose view it still bounds, and it holds back only the
  planes before it no longer than it was seen. A plane narrower than NARROW_WALL (1 m) along the
  floor is a wall only if its colour does not stand out (by hue, or twice the brightness) from
  the frame's other walls, the remembered and the wide ones: a refrigerator's side at the image's edge bounds the view like a
  wall strip past a corner and is as tall, and remembered as a wall it made every later box of
  the refrigerator flush wall (issue 22, kitchen seed 822).
- Lifting: structure points inside a detection's box are dropped, unless the box holds almost
  nothing else (85 %) and they lie on one kind of structure, floor or wall (90 %): a poster, a
  door, a mat, where the object is that patch of plane if its colour departs from the rest of
  the same floor or the same wall in the frame (a desk seen through its legs shows both floor
  and wall). The
  rest is cut at depth gaps (larger than `gap`, or 3 % of the depth) and the nearest cluster
  holding a quarter of the points is the object; background seen around and through it is the
  rest; of that, the largest piece, 26-connected in cells of 3 voxels (two things side by side
  at one depth in one box). Structure points in voxels touching the object's are added back: its foot on the
  floor, its back against the wall (such a voxel holds both surfaces; the object's claim wins).
- Objects over time: a detection joins the persistent object of the same class whose voxels
  it overlaps most (at least `assoc_overlap` of its voxels), or failing that the nearest one
  within `assoc_distance`; otherwise it starts a new object. Each object counts, per voxel, the
  frames it was detected in that saw the voxel (`seen`) and those whose lifted points fell in
  it (`hits`); its voxels are those with hits / seen >= `member_ratio`. This carves away
  what only some views put inside the box (floor in the box's corners, wall beside it). An
  object mostly made of another's voxels and seen less often is a duplicate and not shown (its
  views' materials count for the other when the class head names both the same);
  one mostly made of structure is shown only if seen twice and its colour departs from that
  floor or wall around it (_PlainStructure).
- Materials: log-probability Bayesian fusion (Kimera-Semantics): each observation adds
  w log((1 - a) p + a / K), a = 0.1 (an observation is right at most 90 % of the time, so one
  confident wrong frame cannot outvote many right ones), w the share of the box's points that
  are the object (the material stage judged the whole crop: a box mostly wall is mostly the
  wall's material); the label is the fused argmax, or `other` below `other_threshold`, or
  `other` when the views' mean probability of that material (weighted by w) is below
  `other_threshold` too (the thesis's cut of one prediction, applied to the typical view: views
  of one object are not independent, so the product grows sure of whatever a series of unsure
  views leans to, a fibre chair's metal legs), or
  `other` when the object's fused class is one of `other_classes` (a person; the thesis's
  screens, polyester, which the ten materials do not hold and the renders weave like cloth).
  Objects without any material message stay `other`.
- Classes: each detection's classified copy (/matlens/detections/classified, the material
  stage's class head) votes for its object: the hypotheses' probabilities (renormalised over
  the ones it carries), weighted by the detection's score (an `unknown`-only detection adds
  weight and no class); the object's class is the top of the weighted mean, `unknown` below
  `class_threshold` (or, with `class_min_objectness`, when the head gave most of its views to
  `background`), the detector's class without votes. A class is also `unknown` when the object's
  box (its voxels' 2nd-98th percentiles along each axis, so a few stray ones do not count) is no
  size for it (`class_size_ratio`, plausible_size: its largest side under a third of
  the least that class measures along its largest side in schemas/classes.py, or over three
  times the most: a 0.24 m `refrigerator` on a real frame); only that clear a case, since a
  partial view measures an object smaller.
  Association still goes by the detector's class (`object` for the depth backend), so a
  class that flickers between frames never splits an object.
- Segmentation (MSCC, stages/voxels.py) over the voxels seen in `min_voxel_obs` frames at
  `scales` x voxel_size, coarse to fine. The floor and the walls join everything standing on
  or against them, so structure voxels (structure in at least half their frames) are left out
  of the segmentation: they take a label only as an object's own voxels.
- Propagation: a voxel claimed by objects takes the material of the one claiming it most
  surely. A segment whose voxels are at least `fill_ratio` claimed is one object: its
  unclaimed voxels take the material of the nearest claiming object's centroid (the thesis's
  rule, restricted to objects the segment overlaps), except those within `floor_clearance` of
  the floor (floor that slam's tilt lifted out of the floor band joins what stands on it). A segment mostly unclaimed keeps its
  unclaimed voxels UNLABELLED (255), not `other`; so does everything no object claims.

Up and floor: when the poses' frame is gravity aligned (the cameras' mean up, -y of the optical
frame, within 30 degrees of +z, as for ground truth and SLAM maps anchored at base_link), up is
+z; otherwise it is the first camera's -y. The floor is the commonest height (1 cm bins) of the
points more than 15 cm below the cameras' mean height, when that bin holds at least 5 times the
median bin (a level plane, not a wall's even spread of heights); without one, no floor handling.

Outputs: every `snapshot_every` processed frames a snapshot, /matlens/objects and
/matlens/map/voxels (with its markers), and the final map from finish() at the last frame's
log time. The objects come with the voxels, not at every processed frame: judging which
objects the map shows (`confirmed`) weighs each against the whole map, and at every frame
that work grew with the map to half the map's time on a 60-s drive (40 of 82 s).
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
from scipy.spatial import cKDTree

from matlens.schemas import REGISTRY
from matlens.schemas.classes import largest_dimension, thinnest_side
from matlens.schemas.topics import MATERIALS, OTHER

from .base import Frame, Input, Output, Param, Stage, StageError
from .geometry import box_corners, pose_matrix
from .images import image_array
from matlens.schemas.topics import UNKNOWN
from .voxels import VoxelMap, components, dilated_rows, first_axis_run, mscc, rows_in, unpack
from matlens.schemas.rosviz import map_markers
from matlens.schemas.topics import MAP_MARKERS
from matlens.schemas.topics import (BOX_MATERIALS, CLASSIFIED, COLOR, COLOR_INFO, DEPTH, DETECTIONS, MAP_VOXELS, OBJECTS, SLAM_STATE,
                                    SLAM_TRAJECTORY, TrackingState)

CLASSES = list(MATERIALS) + [OTHER]
UNLABELLED = 255
ALPHA = 0.1  # share of an observation's probability spread uniformly (measurement model)
HEIGHT_BIN = 0.01
WALL_SLOPE = 0.02  # a wall is remembered when its points' spread from the plane is under this share of its
# width seen (its heading then known within about a degree): a 22-degree plane across a desk and the wall
# behind, 4 cm spread over 1.4 m, was remembered long and held the wall back (office seed 701, 600 frames)
NARROW_HUE = 0.016  # how far (rg-chromaticity) a narrow upright plane's colour departs from the walls' to be
# an object's side: the kitchen-822 refrigerator's 0.036-0.15, kitchen-701's grey one 0.019-0.024 (map v17; 0.025
# before); strips of the conference-701 walls 0.008-0.011, and 0.015 once


def _box_mean(a: np.ndarray, n: int) -> np.ndarray:
    """The mean over n x n pixels, the border mirrored (scipy's uniform_filter `reflect`,
    equal within float rounding): OpenCV's box filter, ten times faster on a 640 x 480 frame."""
    return cv2.boxFilter(a, -1, (n, n), borderType=cv2.BORDER_REFLECT)


def smooth_depth(z: np.ndarray, n: int, sigma: float) -> np.ndarray:
    """Depth averaged over n x n valid pixels, in inverse depth (stereo noise is Gaussian in
    disparity and per pixel, and a plane's inverse depth is linear in the pixel coordinates, so
    the mean is unbiased on surfaces however slanted, n x less noisy). A pixel that departs from
    its window's mean by more than 4 sigma sits at a depth jump (the window mixes two surfaces)
    and is dropped (0) rather than smeared into a flying pixel. (A test on the window's range
    as well cut flying pixels further but lost small far objects; on balance it did not help.)"""
    if n <= 1:
        return z
    valid = (z > 0) & np.isfinite(z)
    inv = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0).astype(np.float32)
    weight = _box_mean(valid.astype(np.float32), n)
    mean = _box_mean(inv, n) / np.maximum(weight, 1e-6)
    keep = valid & (weight >= 0.5) & (np.abs(inv - mean) < 4 * sigma) & (mean > 0)
    return np.where(keep, 1.0 / np.where(keep, mean, 1.0), 0.0).astype(np.float32)


def _finest(detections, min_score: float) -> list:
    """The detections to map: those scored at least `min_score`, less every box that holds two
    or more of the others (each 80 % inside it). The depth detector proposes touching objects
    both as one box and as their pieces; mapping both merges the objects into one."""
    dets = [d for d in detections if not len(d.results) or d.results[0].hypothesis.score >= min_score]
    if len(dets) < 3:
        return dets
    b = np.array([box_corners(d.bbox) for d in dets], np.float64)
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    w = np.clip(np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0]), 0, None)
    h = np.clip(np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1]), 0, None)
    inside = (w * h) / area[None, :] >= 0.8  # inside[i, j]: box j lies within box i
    np.fill_diagonal(inside, False)
    inside &= area[:, None] > area[None, :]
    return [d for d, n in zip(dets, inside.sum(1)) if n < 2]


def _stands_out(rgb: np.ndarray, patch: np.ndarray, rest: np.ndarray, brighter: float = 1.35,
                hue: float = 0.004) -> bool:
    """Whether the median colour of points `patch` departs from that of points `rest` (the same
    kind of structure elsewhere) by `hue` (rg-chromaticity 0.004 apart: a brown door on a grey
    wall is 0.2, an off-white board on an off-white wall 0.008, a wall in a corner's shade
    0.0005: shading scales all three channels) or by brightness (`brighter` times: a third).
    Without enough of the rest to compare with, it cannot be told apart: no."""
    if len(rest) < 50 or not len(patch):
        return False
    return _apart(np.median(rgb[patch], 0), np.median(rgb[rest], 0), brighter, hue)


def _apart(a: np.ndarray, b: np.ndarray, brighter: float = 1.35, hue: float = 0.004) -> bool:
    """Whether two (median) colours differ as _stands_out says."""
    a, b = a + 1.0, b + 1.0
    apart = np.linalg.norm(a[:2] / a.sum() - b[:2] / b.sum())
    return bool(apart > hue or abs(np.log(a.sum() / b.sum())) > np.log(brighter))


def _nearer(rgb: np.ndarray, points: np.ndarray, patch_colour: np.ndarray, rest_colour: np.ndarray,
            brighter: float = 1.35, hue: float = 0.004) -> np.ndarray:
    """Per point of `points`: whether its colour is nearer the median colour of the patch than
    that of the rest, in the units of _stands_out (`hue` of chromaticity, `brighter` times in brightness)."""
    def features(x):
        x = np.asarray(x, np.float64) + 1.0
        total = x.sum(-1, keepdims=True)
        return np.concatenate([x[..., :2] / total / hue, np.log(total) / np.log(brighter)], -1)
    f = features(rgb[points])
    a, b = features(patch_colour), features(rest_colour)
    return np.abs(f - a).sum(1) < np.abs(f - b).sum(1)


class _PlainStructure:
    """Tells an object that is only a piece of wall or floor (a strip of wall a detection
    took for a face, a slab behind what stood in front of it) from a poster, a door or a mat:
    most (60 %) of its voxels are structure in most of their frames, and it was seen once
    only, or their median colour does not stand out from the structure voxels of the same
    kind (floor, up to 15 cm above it, or the same remembered wall) that no object took or
    touches: all of those within `RING` metres of it, or, where the ring holds fewer than
    `NEAREST`, the `NEAREST` nearest within `REACH` metres (a count that grows with the
    distance, so no pose change of a millimetre switches between two sets), by `BRIGHTER`
    times in brightness. Fewer than 50 within `REACH`: it is judged again once the objects
    judged plain structure count as free structure (detections of strips of wall beside a door took
    all of its wall), and is plain wall if those are still too few. The
    map's voxels are read once per call of `confirmed`, and only when some object is mostly
    structure."""

    # an object may cover most of a short wall (random 701: 1.4 m wide, in a corner's shade; 15 free voxels
    # of it within 1 m of the object, 240 within 2 m): its wall is then compared from farther
    REACH, RING, NEAREST = 2.0, 0.3, 200
    BRIGHTER = 1.7  # a voxel's colour is the mean of its views: a wall seen only at a grazing angle, or in a
    # corner's shade, is darker (random 701: 1.67 times)
    # an object the class head names (a door, a screen) stands out by a hue of 0.004 (a woven screen is
    # no more); an unnamed one by 0.005 (the light's hue moves across a wall: swarm 701's strip, 0.0040);
    # one named a thing that stands out of walls (a cupboard, a desk: thicker than FLAT), which lies flush
    # with one, by 0.01: its name does not fit (random 701's corner in shade, called a cupboard, is 0.002-0.005
    # from its wall as the poses move by a millimetre; the suite's flush cupboard faces and desks 0.02 or more)
    HUE, HUE_UNNAMED, HUE_SOLID = 0.004, 0.005, 0.01
    FLAT = 0.05  # metres: the thinnest side of a flat class (a door 4 cm, a mat 1 cm; a cupboard 45 cm)

    def __init__(self, stage: "Map"):
        self.stage = stage
        self.vm = stage.vmap
        self.structure = None
        self.ijk = None

    def _prepare(self) -> None:
        """The whole map's voxel positions, kinds, colours and free structure (the costly part)."""
        vm = self.vm
        self._free_of_objects(set())
        self.ijk = unpack(vm.keys)
        floor = self.stage.floor_height() if self.stage.up is not None else None
        height = ((self.ijk + 0.5) * vm.voxel_size) @ self.stage.up if floor is not None else None
        # within 15 cm of the floor: floor (its noise reaches a few voxels up), else wall
        self.floorish = height < floor + 0.15 if floor is not None else np.zeros(len(vm.keys), bool)
        self.colours = vm.colours().astype(np.float64)

    def __call__(self, keys: np.ndarray, views: int = 2, named: bool | str = True) -> bool | None:
        """Whether the object of member `keys`, seen in `views` frames, is plain structure (None:
        fewer than 50 free voxels of its wall or floor to compare with); `named`: the class the class
        head names it (a YOLO model's own, of no known size, counts as flat), or False for none."""
        vm = self.vm
        if len(vm.keys) == 0:
            return False
        rows = rows_in(vm.keys, keys)  # an object's voxel may have left the bounded map
        if len(rows) < 10:
            return False
        if self.structure is None:
            self.structure = (vm.structure * 2 >= vm.obs) & (vm.obs >= self.stage.config["min_voxel_obs"])
        struct = rows[self.structure[rows]]
        if len(struct) < 0.6 * len(rows):
            return False
        if views < 2:
            return True  # a patch of wall or floor seen once: its colour may be one view's light
        if self.ijk is None:
            self._prepare()
        reach = int(np.ceil(self.REACH / vm.voxel_size))
        lo, hi = self.ijk[rows].min(0) - reach, self.ijk[rows].max(0) + reach
        run = first_axis_run(vm.keys, int(lo[0]), int(hi[0]))  # the map's voxels in that box, from its run only
        near = run.start + np.flatnonzero(np.all((self.ijk[run] >= lo) & (self.ijk[run] <= hi), 1) & self.free[run])
        kind = self.floorish[struct].mean() >= 0.5
        near = near[self.floorish[near] == kind]
        if not kind and self.stage.walls:  # a wall: compared with the same wall only (another is lit otherwise)
            walls = self.stage.walls

            def gap(idx):
                centres = (self.ijk[idx] + 0.5) * vm.voxel_size
                return np.abs(np.stack([centres @ n for n, _, _ in walls], 1) + [o for _, o, _ in walls])

            mine = np.bincount(gap(struct).argmin(1), minlength=len(walls)).argmax()
            near = near[gap(near)[:, mine] < 2.5 * vm.voxel_size]
        # the structure right around it first: light falls off across a wall, a poster's edge is sharp
        dist = cKDTree(self.ijk[struct]).query(self.ijk[near], distance_upper_bound=self.REACH / vm.voxel_size)[0] \
            if len(near) else np.zeros(0)
        near, dist = near[dist < np.inf], dist[dist < np.inf]
        order = np.argsort(dist, kind="stable")
        near, ring = near[order], int(np.searchsorted(dist[order], self.RING / vm.voxel_size, side="right"))
        rest = near[:max(ring, self.NEAREST)]
        if len(rest) < 50:
            return None
        return not _stands_out(self.colours, struct, rest, self.BRIGHTER, self._hue(named))

    def release(self, plain: set[int]) -> None:
        """Let the voxels of the objects judged plain structure (`plain`: their indices) count as
        free wall or floor from now on: a strip of wall a detection took beside a door is wall."""
        if self.ijk is None or not plain:
            return
        self._free_of_objects(plain)

    def _free_of_objects(self, plain: set[int]) -> None:
        """The structure to compare with: what no object (but those judged `plain`) ever took (a
        door's voxels are structure too), nor touches: a door's edge voxel mixes the door's colour
        into the wall's."""
        hit = [o.keys for i, o in enumerate(self.stage.objects) if i not in plain]
        self.free = self.structure & ~dilated_rows(self.vm.keys, np.concatenate(hit)) if hit else self.structure

    def _hue(self, named: bool | str) -> float:
        """How far in hue an object named so must stand out (HUE, HUE_UNNAMED, HUE_SOLID)."""
        if not named:
            return self.HUE_UNNAMED
        thinnest = thinnest_side(named) if isinstance(named, str) else None
        return self.HUE_SOLID if thinnest is not None and thinnest > self.FLAT else self.HUE


class MapObject:
    """A persistent 3D object: per-voxel evidence and fused material log-probabilities."""

    def __init__(self, oid: int, cls: str):
        self.id, self.cls = oid, cls
        self.keys = np.zeros(0, np.int64)     # sorted voxel keys ever hit
        self.hits = np.zeros(0, np.uint32)
        self.seen = np.zeros(0, np.uint32)
        self.logp = np.zeros(len(MATERIALS))
        self.view_p = np.zeros(len(MATERIALS))  # the views' probabilities, summed with their weights
        self.view_weight = 0.0
        self.materials = 0
        self.class_votes: dict[str, float] = {}  # object class -> summed probability x detection score
        self.class_weight = 0.0                  # summed detection scores of the classified observations
        self.objectness = 0.0                    # ... each times the head's share on named classes
        self.observations = 0
        self.centroid = np.zeros(3)

    def add(self, det_keys: np.ndarray, frame_keys: np.ndarray, centroid: np.ndarray) -> None:
        self.seen += np.isin(self.keys, frame_keys, assume_unique=True).astype(np.uint32)
        self.hits += np.isin(self.keys, det_keys, assume_unique=True).astype(np.uint32)
        new = np.setdiff1d(det_keys, self.keys, assume_unique=True)
        if len(new):
            keys = np.concatenate([self.keys, new])
            order = np.argsort(keys, kind="stable")
            self.keys = keys[order]
            self.hits = np.concatenate([self.hits, np.ones(len(new), np.uint32)])[order]
            self.seen = np.concatenate([self.seen, np.ones(len(new), np.uint32)])[order]
        self.observations += 1
        n = self.observations
        self.centroid = centroid if n == 1 else self.centroid + (centroid - self.centroid) / n

    def members(self, ratio: float, min_hits: int) -> tuple[np.ndarray, np.ndarray]:
        """(keys, score) of the voxels that are this object."""
        need = min(min_hits, self.observations)
        share = self.hits / np.maximum(self.seen, 1)
        ok = (self.hits >= need) & (share >= ratio)
        return self.keys[ok], share[ok] + 1e-3 * np.minimum(self.hits[ok], 100)

    def fuse(self, probabilities: np.ndarray, weight: float = 1.0) -> None:
        """One view's material, its log-probabilities scaled by `weight` (the share of the box
        that is the object: the material stage saw the whole crop, mostly wall if the box was)."""
        p = (1 - ALPHA) * probabilities + ALPHA / len(MATERIALS)
        self.logp += weight * np.log(p)
        self.view_p += weight * probabilities
        self.view_weight += weight
        self.materials += 1

    def vote(self, probabilities: dict[str, float], weight: float, objectness: float) -> None:
        for name, p in probabilities.items():
            self.class_votes[name] = self.class_votes.get(name, 0.0) + weight * p
        self.class_weight += weight
        self.objectness += weight * objectness

    def object_class(self, threshold: float, min_objectness: float = 0.0, largest: float | None = None,
                     size_ratio: float = 0.0) -> tuple[str, float]:
        """(fused class, its probability): the detection-score-weighted mean of the observations'
        class probabilities; `unknown` below `threshold`, or when the head's mean share on the
        classes it named is below `min_objectness` (it saw background, or nothing it knows, in
        most views), or when the object's measured largest dimension `largest` (m) is no size
        for that class (plausible_size, `size_ratio`); the detector's class without votes."""
        if self.class_weight <= 0:
            return self.cls, 0.0
        if not self.class_votes:  # classified, but never like anything the class head knows
            return UNKNOWN, 0.0
        name = min(self.class_votes, key=lambda k: (-self.class_votes[k], k))
        p = self.class_votes[name] / self.class_weight
        sure = p >= threshold and self.objectness >= min_objectness * self.class_weight
        sure = sure and (largest is None or plausible_size(name, largest, size_ratio))
        return (name if sure else UNKNOWN), float(p)

    def pooled(self, duplicates: list["MapObject"]) -> "MapObject":
        """A copy with the material evidence of `duplicates` added: objects the map leaves out as
        this one seen again (views the association did not link) are views of the same thing."""
        out = copy.copy(self)
        for d in duplicates:
            out.logp, out.view_p = out.logp + d.logp, out.view_p + d.view_p
            out.view_weight, out.materials = out.view_weight + d.view_weight, out.materials + d.materials
        return out

    def view_mean(self) -> np.ndarray:
        """The views' mean material probabilities (weighted as fused): what a typical view says."""
        if self.view_weight <= 0:
            return np.full(len(MATERIALS), 1.0 / len(MATERIALS))
        return self.view_p / self.view_weight

    def distribution(self) -> np.ndarray:
        if not self.materials:
            return np.full(len(MATERIALS), 1.0 / len(MATERIALS))
        e = np.exp(self.logp - self.logp.max())
        return e / e.sum()


def plausible_size(cls: str, largest: float, ratio: float) -> bool:
    """Whether a map object whose box measures `largest` metres along its largest side can be a
    `cls` (schemas/classes.py): no less than 1/`ratio` of the least a `cls` measures along its
    largest side, no more than `ratio` times the most. Only the clearly impossible is refused
    (ratio 3 by default): a partial view measures an object smaller, a box in the map's axes a
    turned object up to 1.4 times larger, and a merge of two objects larger still; a class of
    no known size (a YOLO model's own) and `ratio` 0 are always plausible."""
    known = largest_dimension(cls)
    if known is None or ratio <= 0:
        return True
    return known[0] / ratio <= largest <= known[1] * ratio


def _by_id(array) -> dict:
    return {d.id: d for d in array.detections} if array is not None else {}


def class_votes(classified, det):
    """(class -> probability, weight, objectness) of one detection from its classified copy,
    `unknown` left out: the hypotheses' scores (detection score x class probability, the
    material stage's) renormalised over themselves, so a class head's `background` share (a
    detection that may be a piece of something) does not count against the object the map
    already holds; the detection's own score (/matlens/detections) weighs the observation;
    objectness is the head's probability on the classes named (at most 1 - p(background)),
    which the object's class needs on average over its views when `class_min_objectness` asks:
    on real frames a wall patch the head calls 99 % background otherwise becomes a confident
    `door` (off by default: the head calls a simulated conference poster 99 % background too).
    `unknown` alone is weight without a class or objectness. None without results."""
    hyps = [r.hypothesis for r in classified.results if r.hypothesis.class_id != UNKNOWN]
    score = float(det.results[0].hypothesis.score) if det.results else 1.0
    total = sum(float(h.score) for h in hyps)
    if not classified.results or score <= 0:
        return None
    if not hyps or total <= 0:  # `unknown` alone (a box unlike the training crops): weight, no class
        return {}, score, 0.0
    return {h.class_id: float(h.score) / total for h in hyps}, score, min(1.0, total / score)


def depth_grid(depth: np.ndarray, stride: int, smooth: int, sigma: float) -> np.ndarray:
    """Every `stride`-th pixel of a depth image (uint16 mm or float metres) in metres, smoothed as
    `smooth_depth` does (0: no depth)."""
    z = smooth_depth(depth.astype(np.float32) * (0.001 if depth.dtype == np.uint16 else 1.0), smooth, sigma)
    return z[::stride, ::stride]


def backproject(depth: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int, smooth: int, sigma: float,
                max_depth: float, grid: np.ndarray | None = None):
    """(map-frame points, depth, pixel u, v) of every `stride`-th pixel of a depth image (uint16
    mm or float metres), smoothed as `smooth_depth` does, from 0.1 m to `max_depth`; K is the
    row-major 3 x 3 camera matrix, T the camera pose; `grid`: that image's depth_grid, if made."""
    z = depth_grid(depth, stride, smooth, sigma) if grid is None else grid
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    ok = (z > 0.1) & (z < max_depth) & np.isfinite(z)
    z, u, v = z[ok], u[ok], v[ok]
    cam = np.stack([(u + 0.5 - K[2]) / K[0] * z, (v + 0.5 - K[5]) / K[4] * z, z], 1)
    return cam @ T[:3, :3].T + T[:3, 3], z, u, v


def drawn(out: list[Output]) -> list[Output]:
    """`out` plus, with each voxel snapshot, a MarkerArray of it and the objects beside it, for
    RViz and Foxglove (built from the messages alone, so it follows whatever the map computes)."""
    objects = next((o.msg for o in out if o.topic == OBJECTS), None)
    return out + [Output(MAP_MARKERS, map_markers(o.msg, objects), o.log_time) for o in out if o.topic == MAP_VOXELS]


class Map(Stage):
    name = "map"
    version = "20"  # 3: pieces over wholes, min_score, plain wall or floor not mapped; /matlens/map/markers;
    # 4: each object's class (class_id) fused from /matlens/detections/classified (class_min_objectness: off
    # by default, so the same output); 5: walls that bound the view found small, sought first and remembered;
    # flush patches judged against the same wall; one-view patches not shown; materials weighed by the
    # object's share of its box; the largest piece of a lifted box; 6: a wall narrower than NARROW_WALL
    # must have the other walls' colour (a refrigerator's side is no wall, issue 22); an object's class
    # `unknown` when its box is no size for it (class_size_ratio); a remembered wall holds back only planes
    # no longer than it was seen; 7: a narrow wall's colour must depart by NARROW_HUE to make it a side,
    # a wall is remembered only if it is flat within WALL_SLOPE of its width; 8: objects of `other_classes`
    # (a screen, a person) are `other`; 9: a flush object keeps the points of its box nearer its colour
    # than its wall's (`flush_trim`); an object the class head names nothing must stand out of the
    # structure around it by a hue of 0.005, not 0.004 (_PlainStructure.HUE_UNNAMED); any object by 1.7
    # times in brightness, not 1.6; 10: depth smoothed by OpenCV's box filter (scipy's within float rounding);
    # 11: /matlens/objects with each voxel snapshot, not at every processed frame (the same final map)
    # 12: a flush object compared with the nearest NEAREST free voxels of its wall where its ring holds fewer;
    # 13: one the class head names a solid thing (a cupboard) must stand out by a hue of 0.01 (HUE_SOLID)
    # 14: an object is `other` unless its views' mean probability of the fused material passes
    # other_threshold too (MapObject.view_mean); 15: the flush trim judges each voxel by its points' mean
    # colour, not each point (a pale board's departure from its wall is within a pixel's noise); 16: an object
    # with too little free wall to compare with is judged again once the objects judged plain count as free;
    # 17: a narrow upright plane 0.016 apart in hue from the walls is an object's side (NARROW_HUE, was 0.025);
    # 18: a shown object's material pools that of its duplicates the class head names the same (MapObject.pooled);
    # 19: propagation fills no voxel on the floor (a slam pose's tilt lifts floor out of its band); 20: a voxel
    # seen through more than twice as often as seen is free space, in no object and not in the map (`carve`)
    NARROW_WALL = 1.0  # metres along the floor: a wall found narrower must have the other walls' colour
    params = (
        Param("depth_topic", str, DEPTH), Param("rgb_topic", str, COLOR, "colour for the voxels (optional)"),
        Param("info_topic", str, COLOR_INFO), Param("detections_topic", str, DETECTIONS),
        Param("materials_topic", str, BOX_MATERIALS),
        Param("classes_topic", str, CLASSIFIED, "the detections with object classes (optional; the material stage's)"),
        Param("class_threshold", float, 0.5, "fused class probability below which an object is `unknown`",
              min=0.0, max=1.0),
        Param("class_min_objectness", float, 0.0, "mean share of the class head on the classes it named (not "
              "background) below which an object is `unknown` (0: off; README, real sessions)", min=0.0, max=1.0),
        Param("class_size_ratio", float, 3.0, "an object whose largest side is under 1/ratio of the least its "
              "class measures, or over ratio times the most, is `unknown` (0: off)", min=0.0),
        Param("pose_topic", str, SLAM_TRAJECTORY, "camera poses (PoseStamped of the optical frame)"),
        Param("state_topic", str, SLAM_STATE, "tracking states with keyframe flags (optional)"),
        Param("keyframes_only", bool, False, "map SLAM keyframes only (else every n-th frame)"),
        Param("every", int, 3, "map every n-th frame (unless keyframes_only); 0: the frames detect ran on "
              "(those with a detections message: detect.every then sets the pace)", min=0),
        Param("voxel_size", float, 0.04, "metres", min=0.005, max=1.0),
        Param("stride", int, 2, "back-project every n-th pixel", min=1, max=16),
        Param("smooth", int, 5, "depth averaged over n x n pixels (1: raw)", min=1, max=15),
        Param("disparity_sigma", float, 0.0045, "depth noise in inverse metres (D435: 0.08 px / (383 px x 5 cm))",
              min=1e-5),
        Param("max_depth", float, 4.5, "farthest depth used, metres", min=0.2),
        Param("max_voxels", int, 3_000_000, "voxels kept (memory bound)", min=1000),
        Param("min_voxel_obs", int, 2, "keyframes a voxel must be seen in to be in the map", min=1),
        Param("gap", float, 0.08, "smallest depth gap between an object and its background, metres", min=0.0),
        Param("wall_fraction", float, 0.05, "share of a frame's points a wall must hold", min=0.001, max=1.0),
        Param("floor_clearance", float, 0.03, "height above the floor that counts as floor, metres", min=0.0),
        Param("min_score", float, 0.3, "detections scored below this are not mapped", min=0.0, max=1.0),
        Param("assoc_overlap", float, 0.2, "share of a detection's voxels an object must hold", min=0.0, max=1.0),
        Param("assoc_distance", float, 0.3, "farthest centroid for association without overlap, metres", min=0.0),
        Param("member_ratio", float, 0.5, "hits / seen for a voxel to be an object's", min=0.0, max=1.0),
        Param("min_hits", int, 1, "detections that must put a voxel in an object", min=1),
        Param("scales", str, "4,2,1", "MSCC cell sizes in voxels, coarse to fine"),
        Param("min_segment", int, 20, "voxels of a piece for MSCC to split a segment", min=1),
        Param("fill_ratio", float, 0.5, "claimed share for a segment to become its object", min=0.0, max=1.0),
        Param("other_threshold", float, 0.5, "fused probability, or the views' mean one, below which an object is "
              "`other`", min=0.0, max=1.0),
        Param("other_classes", str, "screen,person", "object classes whose material is `other` whatever the views "
              "say (comma-separated; the thesis's polyester screens, a person)"),
        Param("snapshot_every", int, 10, "objects and voxels every n processed frames (0: the final map only)",
              min=0),
        Param("carve", bool, True, "a voxel that keyframes saw through more than twice as often as they saw it "
              "(a flying pixel at an object's edge) is left out of the map (VoxelMap.see_through)"),
        Param("flush_trim", bool, True, "a flush object (a poster, a door, a mat) keeps the voxels of its box whose points' "
              "mean colour is nearer its colour than the rest of its wall's"),
    )

    def inputs(self) -> list[Input]:
        c = self.config
        return [Input(c["depth_topic"], trigger=True), Input(c["pose_topic"]),
                Input(c["info_topic"], latched=True), Input(c["rgb_topic"], required=False),
                Input(c["detections_topic"], required=False), Input(c["materials_topic"], required=False),
                Input(c["classes_topic"], required=False), Input(c["state_topic"], required=False)]

    def outputs(self) -> dict[str, str]:
        return {OBJECTS: "matlens_msgs/msg/ObjectArray", MAP_VOXELS: "matlens_msgs/msg/VoxelLabels",
                MAP_MARKERS: "visualization_msgs/msg/MarkerArray"}

    def setup(self) -> None:
        c = self.config
        try:
            self.factors = tuple(int(x) for x in c["scales"].split(","))
        except ValueError:
            raise StageError(f"map.scales must be comma-separated whole numbers of voxels, not {c['scales']!r}") from None
        if not self.factors or min(self.factors) < 1 or list(self.factors) != sorted(self.factors, reverse=True):
            raise StageError(f"map.scales must be positive and coarse to fine (e.g. 4,2,1), not {c['scales']!r}")
        self.other_classes = {n.strip() for n in c["other_classes"].split(",") if n.strip()}
        self.vmap = VoxelMap(c["voxel_size"], c["max_voxels"])
        self.objects: list[MapObject] = []
        self.evidence: dict[int, MapObject] = {}  # a shown object's, with its duplicates' materials (confirmed)
        self.frame_index = -1
        self.processed = 0
        self.heights = np.zeros(4000, np.int64)  # point heights, 1 cm bins from -20 m
        self.walls: list[tuple[np.ndarray, float, float]] = []  # (horizontal normal, offset, longest seen, m)
        # of walls that bounded a view
        self.cam_up: list[np.ndarray] = []
        self.cam_pos: list[np.ndarray] = []
        self.up = None
        self.last_header = None
        self.last_time = None
        self.frame_id = "map"

    # ---- per frame ------------------------------------------------------------------
    def process(self, frame: Frame) -> list[Output]:
        c = self.config
        self.frame_index += 1
        pose = frame.messages[c["pose_topic"]]
        self.frame_id = pose.header.frame_id or "map"
        self.last_header = REGISTRY.new("std_msgs/msg/Header", stamp=frame.messages[c["depth_topic"]].header.stamp,
                                        frame_id=self.frame_id)
        self.last_time = frame.log_time  # the final map carries the last frame's time, mapped or not
        state = frame.get(c["state_topic"])
        if state is not None and (state.state == TrackingState.LOST or (c["keyframes_only"] and not state.keyframe)):
            return []
        if c["every"] == 0 and frame.get(c["detections_topic"]) is None:
            return []
        if c["every"] and (state is None or not c["keyframes_only"]) and self.frame_index % c["every"]:
            return []
        T = pose_matrix(pose.pose.position, pose.pose.orientation)
        self._observe_up(T)
        pts, z, pu, pv, rgb = self._points(frame, T)
        self.heights += np.bincount(self._height_bins(pts), minlength=len(self.heights))
        floor = self.floor_height()
        on_floor = pts @ self.up < floor + c["floor_clearance"] if floor is not None else np.zeros(len(pts), bool)
        walls = self._walls(pts, T[:3, 3], ~on_floor, rgb)
        structure = on_floor | (walls > 0)
        frame_keys, inverse = self.vmap.integrate(pts, rgb, self.processed, structure)
        dets = frame.get(c["detections_topic"])
        mats = frame.get(c["materials_topic"])
        if dets is not None and len(pts):
            self._objects_from(dets, mats, pts, z, pu, pv, rgb, walls, on_floor, frame_keys, inverse,
                               frame.get(c["classes_topic"]))
        self.processed += 1
        if not c["snapshot_every"] or self.processed % c["snapshot_every"]:
            return []
        kept = self.confirmed()
        return drawn([Output(OBJECTS, self._object_array(self.last_header, kept)),
                      Output(MAP_VOXELS, self.voxel_labels(self.last_header, kept, final=False))])

    def finish(self) -> list[Output]:
        if self.config["every"] == 0 and self.frame_index >= 0 and not self.processed:
            self.warn(f"map.every = 0 mapped no frame: none of its {self.frame_index + 1} depth frames had a "
                      f"{self.config['detections_topic']} message at its log time; set map.every = 3")
        if self.last_header is None or not self.processed:
            return []
        kept = self.confirmed()
        return drawn([Output(OBJECTS, self._object_array(self.last_header, kept), self.last_time),
                      Output(MAP_VOXELS, self.voxel_labels(self.last_header, kept, final=True), self.last_time)])

    def _points(self, frame: Frame, T: np.ndarray):
        """Valid depth pixels as map-frame points, with depth, pixel coordinates and colour."""
        c = self.config
        depth = image_array(frame.messages[c["depth_topic"]])
        K = np.asarray(frame.messages[c["info_topic"]].k, np.float64)
        if K[0] <= 0 or K[4] <= 0:
            raise StageError(f"map: {c['info_topic']} has no intrinsics (K is zero)")
        grid = depth_grid(depth, c["stride"], c["smooth"], c["disparity_sigma"])
        if c["carve"]:
            self.vmap.see_through(T, K, grid, c["stride"], c["disparity_sigma"])
        pts, z, u, v = backproject(depth, K, T, c["stride"], c["smooth"], c["disparity_sigma"], c["max_depth"], grid)
        rgb_msg = frame.get(c["rgb_topic"])
        rgb = None
        if rgb_msg is not None:
            img = image_array(rgb_msg)
            if img.shape[:2] == depth.shape[:2]:
                rgb = img[v, u].astype(np.float64)
        return pts, z, u, v, rgb

    def _observe_up(self, T: np.ndarray) -> None:
        self.cam_up.append(-T[:3, 1])
        self.cam_pos.append(T[:3, 3].copy())
        mean = np.mean(self.cam_up, axis=0)
        mean /= np.linalg.norm(mean)
        up = np.array([0.0, 0.0, 1.0]) if mean[2] > np.cos(np.radians(30)) else self.cam_up[0]
        if self.up is not None and not np.allclose(up, self.up):
            self.heights[:] = 0  # the histogram was in another up direction
            self.walls = []
        self.up = up

    def _height_bins(self, pts: np.ndarray) -> np.ndarray:
        b = np.floor(pts @ self.up / HEIGHT_BIN).astype(np.int64) + 2000
        return np.clip(b, 0, len(self.heights) - 1)

    def floor_height(self) -> float | None:
        cam = float(np.mean(np.asarray(self.cam_pos) @ self.up))
        top = int(np.floor((cam - 0.15) / HEIGHT_BIN)) + 2000
        below = self.heights[:max(0, min(top, len(self.heights)))]
        nonzero = below[below > 0]
        if below.sum() < 200 or below.max() < 5 * np.median(nonzero):
            return None  # no level surface below the cameras stands out: no floor handling
        return (int(below.argmax()) - 2000 + 0.5) * HEIGHT_BIN

    def _walls(self, pts: np.ndarray, cam: np.ndarray, candidates: np.ndarray, rgb: np.ndarray | None = None,
               planes: int = 6, iterations: int = 80) -> np.ndarray:
        """Points on walls: vertical planes (2-point RANSAC about `up`) 1.2 m tall that hold at
        least `wall_fraction` of the frame's points, or a fifth of that if the plane bounds the
        view (under 0.5 % of the points seen beyond it: a side wall at a grazing angle, a strip
        of wall in a corner; the side of a cupboard has the room beyond it), the bounding ones
        sought first; one narrower than NARROW_WALL of another hue than the rest (`rgb`) is an
        object's side. Of parallel planes less than 60 cm apart, only the farthest from the
        camera is a wall: a nearer one is the front of something standing before it (a
        cupboard, a refrigerator). A bounding wall is remembered (self.walls, map frame), and
        its points are walls in any later frame whose view it still bounds, so a wall seen
        whole once stays a wall where a frame shows only a sliver of it. A remembered wall holds a
        parallel plane before it back only if the plane is no longer than the wall was ever seen:
        a glimpse past a corner 5 m away (16 cm, 2 cm of noise) gave a heading 5 degrees off, and
        that plane, 30 cm before the wall further along, then held the whole wall back as the
        front of a cupboard (office seed 701, 600 frames: 8,108 labelled wall voxels). Remembering
        only walls seen a metre long fixed that too, but lost the conference room's glimpses; a
        wall is remembered if it is flat (WALL_SLOPE)."""
        c = self.config
        flags = np.zeros(len(pts), np.int32)
        idx = np.flatnonzero(candidates)
        if len(idx) < 100:
            return flags
        up = self.up
        e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)
        flat = np.stack([pts @ e1, pts @ e2], 1)
        height = pts @ up
        d = pts - cam
        dist_cam = np.sqrt(np.add.reduce(d * d, axis=1))  # np.linalg.norm's sum, without its copy
        tol = 0.02 + 0.004 * dist_cam**2
        rng = np.random.default_rng(self.processed)
        view = rng.integers(0, len(pts), min(len(pts), 2000))  # the whole view, for what lies beyond a plane
        cam2 = np.array([cam @ e1, cam @ e2])
        big, least = c["wall_fraction"] * len(pts), c["wall_fraction"] * len(pts) / 5
        remaining = idx
        found = []  # (points, normal facing the camera, offset, bounds the view, length it holds planes back to)
        for n3, off, seen in self.walls:  # remembered walls that still bound the view
            n = np.array([n3 @ e1, n3 @ e2])
            ahead = flat[view] @ n + off
            if np.mean(ahead < -tol[view]) <= 0.005 and np.median(ahead) > 0:
                on = np.abs(flat[remaining] @ n + off) < tol[remaining]
                flags[remaining[on]] = len(found) + 1  # and a reference for the parallel planes before it
                found.append((remaining[:0], n, off, False, seen))
                remaining = remaining[~on]
        for _ in range(planes):
            if len(remaining) < least:
                break
            probe = remaining[rng.integers(0, len(remaining), min(len(remaining), 2000))]
            a, b = flat[probe[rng.integers(0, len(probe), (iterations, 2))]].transpose(1, 0, 2)
            d = b - a
            norm = np.linalg.norm(d, axis=1)
            good = norm > 0.05  # a wall seen past a corner may show only 15 cm of its length
            if not good.any():
                break
            n = np.stack([-d[good, 1], d[good, 0]], 1) / norm[good, None]
            off = -(n * a[good]).sum(1)
            side = np.where(n @ cam2 + off < 0, -1.0, 1.0)  # the normals face the camera
            n, off = n * side[:, None], off * side
            score = (np.abs(flat[probe] @ n.T + off) < tol[probe, None]).sum(0) * (len(remaining) / len(probe))
            bounds = ((flat[view] @ n.T + off) < -tol[view, None]).mean(0) <= 0.005
            score[~bounds & (score < big)] = 0
            score[bounds & (score < least)] = 0
            if not score.any():
                break
            best = int(np.argmax(np.where(bounds, score, 0))) if (bounds & (score > 0)).any() else int(score.argmax())
            n, off = n[best], off[best]
            on = np.abs(flat[remaining] @ n + off) < tol[remaining]
            sel = remaining[on]
            if len(sel) < least:
                break
            if np.ptp(height[sel]) < 1.2:  # the side of something, not a wall: look further
                remaining = remaining[~on]
                continue
            centre = flat[sel].mean(0)
            n = np.linalg.svd(flat[sel] - centre, full_matrices=False)[2][-1]
            off = -float(n @ centre)
            if n @ cam2 + off < 0:
                n, off = -n, -off  # the normal faces the camera: n.x + off is how far in front
            on = np.abs(flat[remaining] @ n + off) < tol[remaining]
            found.append((remaining[on], n, off, bool(bounds[best]), np.inf))
            remaining = remaining[~on]
        kept = []
        for label, (sel, n, off, bounding, _) in enumerate(found, 1):
            if not len(sel):
                continue
            width = float(np.subtract(*np.percentile(flat[sel] @ np.array([-n[1], n[0]]), [95, 5])))  # along the floor
            if any(reach > width and abs(n @ n2) > 0.97 and 0.1 < np.median(flat[sel] @ n2 + o2) < 0.6
                   for _, n2, o2, _, reach in found):
                continue  # (10 cm: the same wall found twice, or a door on it)
            kept.append((label, sel, n, off, bounding, width))
        judge = rgb is not None and any(w < self.NARROW_WALL for *_, w in kept)
        if judge:  # the colour of the walls: those remembered and those found wide
            ref = np.concatenate([np.flatnonzero(flags > 0)] + [sel for _, sel, *_, w in kept if w >= self.NARROW_WALL])
        for label, sel, n, off, bounding, width in kept:
            if judge and width < self.NARROW_WALL and _stands_out(rgb, sel, ref, 2.0, NARROW_HUE):
                continue  # a tall face no wider than a refrigerator, of another colour than the walls: its side
            flags[sel] = label
            n3 = n[0] * e1 + n[1] * e2
            if bounding and np.std(flat[sel] @ n + off) < WALL_SLOPE * width:
                for k, (m, o, seen) in enumerate(self.walls):
                    if abs(n3 @ m) > 0.99 and abs(off - o * np.sign(n3 @ m)) < 0.05:
                        self.walls[k] = (m, o, max(seen, width))
                        break
                else:
                    self.walls.append((n3, off, width))
        return flags

    # ---- lifting and association ----------------------------------------------------
    def _lift(self, box, z, pu, pv, walls, on_floor, pkeys, rgb):
        """Indices of the points of one detection that belong to the object (None: too few);
        `walls` the plane of each point (_walls: 0 none)."""
        structure = on_floor | (walls > 0)
        c = self.config
        x1, y1, x2, y2 = box_corners(box)
        idx = np.flatnonzero((pu >= x1) & (pu < x2) & (pv >= y1) & (pv < y2))
        if len(idx) < 8:
            return None
        flush = structure[idx]
        floor_share = on_floor[idx][flush].mean() if flush.any() else 0.0
        if flush.mean() > 0.85 and max(floor_share, 1 - floor_share) >= 0.9:
            # nothing but one plane (a poster, a door, a mat): the object is that patch of plane,
            # if its colour departs from the rest of that structure (a strip of wall between a
            # corner and a door is a plane's face to the detector, and no object); wall and
            # floor both (a desk seen through its legs) is not a flush object
            if floor_share >= 0.9:
                kind = on_floor
            else:  # the same wall (a side wall seen at a grazing angle is darker than the far one)
                kind = walls == np.bincount(walls[idx][flush]).argmax()
            elsewhere = kind.copy()
            elsewhere[idx] = False  # the same structure outside the box
            rest, patch = np.flatnonzero(elsewhere), idx[flush & kind[idx]]
            if rgb is not None:
                if len(rest) < 50 or not len(patch):
                    return None  # too little of the rest to tell the patch from (_stands_out)
                colours = np.median(rgb[patch], 0), np.median(rgb[rest], 0)
                if not _apart(*colours):
                    return None
            idx, contact = idx[flush], idx[:0]
            if rgb is not None and c["flush_trim"]:  # the box's margin of wall is the wall's colour, not the door's
                # judged per voxel by its points' mean colour: a pixel's noise is as large as a pale board's
                # departure from its wall, and one point nearer the board made a voxel of wall the board's
                cells, which = np.unique(pkeys[idx], return_inverse=True)
                mean = np.stack([np.bincount(which, rgb[idx, k], len(cells)) for k in range(3)], 1)
                mean /= np.bincount(which, minlength=len(cells))[:, None]
                idx = idx[_nearer(mean, np.arange(len(cells)), *colours)[which]]
        else:
            idx, contact = idx[~flush], idx[flush]
        if len(idx) < 8:
            return None
        order = np.argsort(z[idx])
        zs = z[idx][order]
        cuts = np.flatnonzero(np.diff(zs) > np.maximum(c["gap"], 0.03 * zs[1:])) + 1
        bounds = np.concatenate([[0], cuts, [len(zs)]])
        sizes = np.diff(bounds)
        big = np.flatnonzero(sizes >= 0.25 * len(zs))
        k = int(big[0]) if len(big) else int(sizes.argmax())
        idx = idx[order[bounds[k]:bounds[k + 1]]]
        # of what is left, the largest piece, 26-connected in cells of 3 voxels (a gap narrower
        # than a cell never splits): with the wall between them taken out, two things side by
        # side at one depth in one box are two pieces
        piece = components(unpack(pkeys[idx]) // 3)
        idx = idx[piece == np.bincount(piece).argmax()]
        # wall or floor points in voxels touching the object's are its contact (its foot, its
        # back against the wall): the voxel holds both surfaces, and the object's claim wins
        touching, which = np.unique(pkeys[contact], return_inverse=True)
        return np.concatenate([idx, contact[dilated_rows(touching, pkeys[idx])[which]]])

    def _objects_from(self, dets, mats, pts, z, pu, pv, rgb, walls, on_floor, frame_keys, inverse,
                      classified=None) -> None:
        c = self.config
        by_id = _by_id(classified)
        votes = {d.id: class_votes(by_id[d.id], d) for d in dets.detections if d.id in by_id}
        probs = {}
        if mats is not None:
            where = [list(mats.classes).index(m) if m in mats.classes else -1 for m in MATERIALS]
            for m in mats.materials:
                p = np.asarray(m.probabilities, np.float64)
                if len(p) == len(mats.classes):
                    probs[m.detection_id] = np.array([p[i] if i >= 0 else 0.0 for i in where])
        lifted = []
        pkeys = frame_keys[inverse]
        for det in _finest(dets.detections, c["min_score"]):
            idx = self._lift(det.bbox, z, pu, pv, walls, on_floor, pkeys, rgb)
            if idx is None:
                continue
            keys = frame_keys[np.unique(inverse[idx])]
            cls = det.results[0].hypothesis.class_id if len(det.results) else ""
            x1, y1, x2, y2 = box_corners(det.bbox)
            inside = np.count_nonzero((pu >= x1) & (pu < x2) & (pv >= y1) & (pv < y2))
            share = len(idx) / max(inside, 1)  # how much of the box (and of the crop the material saw) is the object
            lifted.append((det.id, cls, keys, pts[idx].mean(0), share))
        # greedy association: best voxel overlap first, then nearest centroid
        pairs = []
        for d, (_, cls, keys, centre, _) in enumerate(lifted):
            for o, obj in enumerate(self.objects):
                if obj.cls != cls:
                    continue
                dist = float(np.linalg.norm(obj.centroid - centre))
                if dist > 3.0:
                    continue
                overlap = float(np.isin(keys, obj.keys, assume_unique=True).mean())
                if overlap >= c["assoc_overlap"]:
                    pairs.append((-overlap, dist, d, o))
                elif dist <= c["assoc_distance"]:
                    pairs.append((0.0, dist, d, o))
        pairs.sort()
        match: dict[int, int] = {}
        used: set[int] = set()
        for _, _, d, o in pairs:
            if d not in match and o not in used:
                match[d] = o
                used.add(o)
        for d, (det_id, cls, keys, centre, share) in enumerate(lifted):
            if d in match:
                obj = self.objects[match[d]]
            else:
                obj = MapObject(len(self.objects) + 1, cls)
                self.objects.append(obj)
            obj.add(keys, frame_keys, centre)
            if det_id in probs:
                obj.fuse(probs[det_id], min(1.0, share))
            if votes.get(det_id):
                obj.vote(*votes[det_id])

    # ---- the map ----------------------------------------------------------------------
    def _label_of(self, obj: MapObject) -> tuple[str, np.ndarray]:
        c = self.config
        p = obj.distribution()
        top = int(p.argmax())
        if obj.object_class(c["class_threshold"], c["class_min_objectness"])[0] in self.other_classes:
            return OTHER, p
        sure = p[top] >= c["other_threshold"] and obj.view_mean()[top] >= c["other_threshold"]
        return (MATERIALS[top] if sure else OTHER), p

    def labelled(self, kept: dict):
        """Voxels of the map with (label, segment, object id) each, `kept` the `confirmed()`
        objects; see the module docstring."""
        c = self.config
        vm = self.vmap
        keep = np.flatnonzero((vm.obs >= c["min_voxel_obs"]) & ~vm.carved())
        keys = vm.keys[keep]  # sorted
        ijk = unpack(keys)
        n = len(keys)
        owner = np.full(n, -1, np.int64)
        score = np.full(n, -1.0)
        for o, (mk, ms) in kept.items():
            pos = np.minimum(np.searchsorted(keys, mk), max(n - 1, 0))
            found = (keys[pos] == mk) if n else np.zeros(len(mk), bool)
            pos, ms = pos[found], ms[found]
            better = ms > score[pos]
            owner[pos[better]], score[pos[better]] = o, ms[better]
        segments = np.zeros(n, np.uint32)
        centres = (ijk + 0.5) * vm.voxel_size
        free = vm.structure[keep] * 2 < vm.obs[keep]  # walls and floor are left out of the segments
        if free.any():
            segments[free] = mscc(ijk[free], self.factors, c["min_segment"])
        floor = self.floor_height() if self.up is not None else None
        low = centres @ self.up < floor + c["floor_clearance"] if floor is not None else np.zeros(n, bool)
        self._propagate(segments, owner, centres, low)
        labels = np.full(n, UNLABELLED, np.uint8)
        ids = np.zeros(n, np.uint32)
        for o, obj in enumerate(self.objects):
            mine = owner == o
            if mine.any():
                labels[mine] = CLASSES.index(self._label_of(self.evidence.get(o, obj))[0])
                ids[mine] = obj.id
        return ijk, labels, segments, ids, vm.colours(keep), owner

    def confirmed(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{object index: (member keys, scores)} of the objects the map shows. An object made of
        wall or floor of the colour around it is no object (_PlainStructure). One whose
        voxels are for the most part (40 %) another's of the same class seen in more frames is
        a duplicate (a detection lifted onto the wall behind, a view association missed) and
        is left out rather than merged, so its stray voxels do not join the other; its materials
        join the other's (self.evidence) when the class head names both the same."""
        c = self.config
        vm = self.vmap
        kept: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        plain = _PlainStructure(self)
        order = sorted(range(len(self.objects)), key=lambda i: -self.objects[i].observations)
        members, named, verdict, duplicates = {}, {}, {}, {}
        carved = vm.keys[vm.carved()] if len(vm.keys) else vm.keys
        for o in order:
            obj = self.objects[o]
            mk, ms = obj.members(c["member_ratio"], c["min_hits"])
            solid = ~np.isin(mk, carved, assume_unique=True)  # no voxel of free space
            members[o] = mk[solid], ms[solid]
            cls = obj.object_class(c["class_threshold"], c["class_min_objectness"])[0] if obj.class_weight > 0 else UNKNOWN
            named[o] = cls if cls != UNKNOWN else False
            verdict[o] = plain(members[o][0], obj.observations, named[o]) if len(members[o][0]) else True
        # an object whose wall other objects took all of (strips of wall beside a door) is judged
        # again once some of those are judged plain wall, with their voxels as free wall
        undecided = [o for o in order if verdict[o] is None]
        while undecided:
            plain.release({o for o in order if verdict[o] is True})
            for o in undecided:
                verdict[o] = plain(members[o][0], self.objects[o].observations, named[o])
            if len(still := [o for o in undecided if verdict[o] is None]) == len(undecided):
                break
            undecided = still
        for o in order:
            mk, ms = members[o]
            if verdict[o] is not False:  # plain, or still nothing to tell it from: no object
                continue
            twin = next((k for k, (km, _) in kept.items() if self.objects[k].cls == self.objects[o].cls
                         and np.isin(mk, km, assume_unique=True).mean() >= 0.4), None)
            if twin is not None:
                if named[o] and named[o] == named[twin]:  # a chair under a desk is left out, and is no desk
                    duplicates.setdefault(twin, []).append(self.objects[o])
                continue
            kept[o] = (mk, ms)
        self.evidence = {k: self.objects[k].pooled(d) for k, d in duplicates.items()}
        return kept

    def _propagate(self, segments, owner, centres, low) -> None:
        """Fill mostly claimed segments with their nearest claiming object (in place on owner),
        but not their voxels on the floor (`low`): floor a slam pose's tilt lifted out of the
        floor band joins the segment of what stands on it, and is no part of it."""
        c = self.config
        top = int(segments.max(initial=0)) + 1  # an empty map (nothing seen twice yet) has no segments
        seg_claimed = np.bincount(segments[owner >= 0], minlength=top)
        seg_size = np.bincount(segments, minlength=top)
        fill = np.flatnonzero((seg_claimed >= c["fill_ratio"] * seg_size) & (seg_claimed > 0))
        for s in fill[fill > 0]:
            members = np.flatnonzero(segments == s)
            gaps = members[(owner[members] < 0) & ~low[members]]
            if not len(gaps):
                continue
            claimants = np.unique(owner[members][owner[members] >= 0])
            centre = centres[members].mean(0)
            best = min(claimants, key=lambda o: np.linalg.norm(self.objects[o].centroid - centre))
            owner[gaps] = best

    def voxel_labels(self, header, kept: dict, final: bool):
        ijk, labels, segments, ids, rgb, _ = self.labelled(kept)
        return REGISTRY.new("matlens_msgs/msg/VoxelLabels", header=header, voxel_size=self.vmap.voxel_size,
                            classes=CLASSES, ijk=ijk.astype(np.int32).reshape(-1), labels=labels, segments=segments,
                            objects=ids, rgb=rgb.reshape(-1), final=final)

    def _object_array(self, header, kept: dict):
        vs = self.vmap.voxel_size
        objs = []
        for o, (keys, _) in sorted(kept.items()):
            obj = self.objects[o]
            centres = (unpack(keys) + 0.5) * vs
            lo, hi = centres.min(0) - vs / 2, centres.max(0) + vs / 2
            mid, size, cen = (lo + hi) / 2, hi - lo, centres.mean(0)
            label, p = self._label_of(self.evidence.get(o, obj))
            # the size check goes by the 2nd-98th percentile of its voxels along each axis: a few stray
            # voxels (kitchen 811: a trash bin's box 2.36 m tall, 0.56 m without them) judge no class
            largest = float((np.diff(np.percentile(centres, [2, 98], axis=0), axis=0)[0] + vs).max())
            cls, _ = obj.object_class(self.config["class_threshold"], self.config["class_min_objectness"],
                                      largest, self.config["class_size_ratio"])
            bbox = REGISTRY.new("vision_msgs/msg/BoundingBox3D", center=REGISTRY.new(
                "geometry_msgs/msg/Pose", position=REGISTRY.new("geometry_msgs/msg/Point", x=mid[0], y=mid[1], z=mid[2]),
                orientation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)),
                size=REGISTRY.new("geometry_msgs/msg/Vector3", x=size[0], y=size[1], z=size[2]))
            objs.append(REGISTRY.new("matlens_msgs/msg/Object3D", id=obj.id, class_id=cls, bbox=bbox,
                                     centroid=REGISTRY.new("geometry_msgs/msg/Point", x=cen[0], y=cen[1], z=cen[2]),
                                     probabilities=p.astype(np.float32), material=label,
                                     observations=obj.observations))
        return REGISTRY.new("matlens_msgs/msg/ObjectArray", header=header, classes=list(MATERIALS), objects=objs)
