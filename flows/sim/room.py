"""Rooms of the synthetic rover: the thesis's inventories (tables 4.7-4.15) laid out in 3D.

A room is a floor plan (walls, floor, ceiling) and a list of objects, each a few boxes and
cylinders with a class, a ground-truth material (one of the ten, or `other` for fiber and
polyester) and an appearance. Layout is deterministic by seed: wall-mounted things (doors,
posters, boards) go on walls, tall furniture stands against walls, tables and chairs stand in
the middle, small things stand on desks, and an elliptical corridor is left free for the rover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from matlens.schemas.classes import CLASS_SIZES
from matlens.schemas.topics import MATERIALS, OTHER

# Thesis inventories: (class, material as the thesis names it, count). fiber/polyester -> other.
INVENTORIES = {
    "conference": ((8.0, 6.5), [("cloth sheet", "cloth", 1), ("cardboard box", "cardboard", 8), ("chair", "fiber", 3),
                                ("door", "wood", 2), ("desk", "wood", 3), ("mat", "rubber", 1),
                                ("plastic board", "plastic", 1), ("screen", "polyester", 1), ("poster", "paper", 3),
                                ("robot", "metal", 2)]),
    "kitchen": ((6.5, 5.5), [("bottle", "plastic", 2), ("cardboard box", "cardboard", 4),
                             ("coffee machine", "metal", 1), ("cupboard", "wood", 3), ("door", "wood", 2),
                             ("desk", "wood", 1), ("microwave", "metal", 1), ("printer", "metal", 1),
                             ("plastic board", "plastic", 1), ("refrigerator", "metal", 1), ("trash bin", "plastic", 2),
                             ("poster", "paper", 3)]),
    "office": ((8.0, 7.0), [("cardboard box", "cardboard", 5), ("chair", "metal", 3), ("door", "wood", 2),
                            ("desk", "wood", 5), ("monitor", "glass", 1), ("robot", "metal", 6), ("poster", "paper", 2)]),
    "experiments": ((8.5, 7.0), [("cardboard box", "cardboard", 4), ("cloth sheet", "cloth", 1), ("chair", "fiber", 4),
                                 ("door", "wood", 3), ("desk", "wood", 4), ("keyboard", "plastic", 1),
                                 ("mat", "rubber", 1), ("metal desk", "metal", 1), ("metal plate", "metal", 1),
                                 ("monitor", "glass", 2), ("plastic board", "plastic", 1), ("white board", "wood", 1),
                                 ("poster", "paper", 1), ("robot", "metal", 1)]),
    "swarm": ((7.0, 5.5), [("cardboard box", "cardboard", 1), ("chair", "fiber", 3), ("cupboard", "metal", 1),
                           ("door", "wood", 2), ("desk", "wood", 2), ("monitor", "glass", 1), ("metal desk", "metal", 1),
                           ("cpu", "metal", 1), ("white board", "wood", 1), ("poster", "paper", 2)]),
}
ROOMS = tuple(INVENTORIES) + ("random",)
HEIGHT = 2.8

# Where each class goes, and at what height a wall-mounted one hangs (m); its size range (x along the wall
# or width, y depth, z height) is schemas/classes.py's, which the map judges its classes by.
WALL, AGAINST, CENTRE, ON_DESK, FLOOR = "wall", "against", "centre", "on_desk", "floor"
PLACES = {
    "door": (WALL, 0.0),
    "poster": (WALL, 1.05),
    "plastic board": (WALL, 0.9),
    "screen": (WALL, 0.9),
    "white board": (WALL, 0.85),
    "cupboard": (AGAINST, 0.0),
    "refrigerator": (AGAINST, 0.0),
    "cardboard box": (AGAINST, 0.0),
    "trash bin": (AGAINST, 0.0),
    "robot": (AGAINST, 0.0),
    "cpu": (AGAINST, 0.0),
    "metal plate": (AGAINST, 0.0),
    "desk": (CENTRE, 0.0),
    "metal desk": (CENTRE, 0.0),
    "chair": (CENTRE, 0.0),
    "mat": (FLOOR, 0.0),
    "cloth sheet": (FLOOR, 0.0),
    "monitor": (ON_DESK, 0.0),
    "keyboard": (ON_DESK, 0.0),
    "bottle": (ON_DESK, 0.0),
    "microwave": (ON_DESK, 0.0),
    "coffee machine": (ON_DESK, 0.0),
    "printer": (ON_DESK, 0.0),
}
CATALOGUE = {cls: (mode, *CLASS_SIZES[cls], mount_z) for cls, (mode, mount_z) in PLACES.items()}


@dataclass
class Part:
    """A box (size = full extents) or an upright cylinder (size = 2r, 2r, h), centre in the object frame."""

    kind: str
    size: tuple[float, float, float]
    centre: tuple[float, float, float]
    look: str | None = None  # appearance override (a chair's metal legs)


@dataclass
class SimObject:
    id: int
    cls: str
    material: str            # ground truth: one of MATERIALS or OTHER
    look: str                # appearance: a material name, or fiber / polyester
    position: np.ndarray     # base centre in the world (z = bottom)
    yaw: float
    size: np.ndarray         # extents of the object frame box
    parts: list[Part]
    seed: int
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # box centre in the object frame

    @staticmethod
    def with_parts(**kw) -> "SimObject":
        """An object whose box (size, offset) is the extent of its parts."""
        obj = SimObject(**kw)
        lo = np.min([np.array(p.centre) - np.array(p.size) / 2 for p in obj.parts], axis=0)
        hi = np.max([np.array(p.centre) + np.array(p.size) / 2 for p in obj.parts], axis=0)
        obj.size, obj.offset = hi - lo, (hi + lo) / 2
        return obj

    @property
    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def centre(self) -> np.ndarray:
        return self.position + self.rotation @ self.offset

    def corners(self) -> np.ndarray:
        """The 8 corners of the object's box in the world."""
        half = self.size / 2
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return (signs * half) @ self.rotation.T + self.centre


@dataclass
class Room:
    name: str
    width: float   # x extent, metres
    depth: float   # y extent
    height: float
    objects: list[SimObject]
    corridor: tuple[float, float]  # semi-axes of the rover's elliptical path around the centre


def _parts(cls: str, size: np.ndarray, look: str) -> list[Part]:
    sx, sy, sz = size
    if cls in ("desk", "metal desk"):
        top = 0.03
        legs = [Part("box", (0.04, 0.04, sz - top), (x * (sx / 2 - 0.04), y * (sy / 2 - 0.04), (sz - top) / 2),
                     "metal" if cls == "metal desk" else None)
                for x in (-1, 1) for y in (-1, 1)]
        return [Part("box", (sx, sy, top), (0, 0, sz - top / 2))] + legs
    if cls == "chair":
        seat_h = 0.46
        legs = [Part("cyl", (0.025, 0.025, seat_h - 0.04), (x * (sx / 2 - 0.04), y * (sy / 2 - 0.04), (seat_h - 0.04) / 2),
                     "metal") for x in (-1, 1) for y in (-1, 1)]
        return legs + [Part("box", (sx, sy, 0.06), (0, 0, seat_h - 0.03)),
                       Part("box", (sx, 0.06, sz - seat_h), (0, -sy / 2 + 0.03, seat_h + (sz - seat_h) / 2))]
    if cls == "robot":
        r = sz * 0.35
        wheels = [Part("cyl", (2 * r, 2 * r, 0.05), (x * (sx / 2 - r), y * (sy / 2 + 0.0), r), "rubber")
                  for x in (-1, 1) for y in (-1, 1)]
        return wheels + [Part("box", (sx, sy - 0.06, sz - r), (0, 0, r + (sz - r) / 2)),
                         Part("cyl", (0.08, 0.08, 0.12), (sx / 4, 0, sz + 0.06))]
    if cls == "monitor":
        screen_h = sz * 0.65
        return [Part("box", (0.22, sy, 0.015), (0, 0, 0.0075), "plastic"),
                Part("box", (0.05, 0.03, sz - screen_h), (0, 0, (sz - screen_h) / 2), "plastic"),
                Part("box", (sx, 0.03, screen_h), (0, 0, sz - screen_h / 2))]
    if cls in ("trash bin", "bottle"):
        return [Part("cyl", (sx, sy, sz), (0, 0, sz / 2))]
    if cls == "plastic board":  # moulded: a flat panel inside a raised rim, the same plastic
        rim, lip = 0.04, 0.02  # the rim is 4 cm wide and stands 2 cm proud of the panel (+y: the room)
        y = lip / 2
        return [Part("box", (sx, sy, sz), (0, 0, sz / 2)),
                Part("box", (sx, sy + lip, rim), (0, y, rim / 2)),
                Part("box", (sx, sy + lip, rim), (0, y, sz - rim / 2)),
                Part("box", (rim, sy + lip, sz - 2 * rim), (-sx / 2 + rim / 2, y, sz / 2)),
                Part("box", (rim, sy + lip, sz - 2 * rim), (sx / 2 - rim / 2, y, sz / 2))]
    if cls == "door":
        return [Part("box", (sx, sy, sz), (0, 0, sz / 2)),
                Part("cyl", (0.03, 0.03, 0.12), (sx / 2 - 0.1, sy / 2 + 0.02, 1.0), "metal")]
    return [Part("box", (sx, sy, sz), (0, 0, sz / 2))]


class _Layout:
    """Rejection sampling of footprints against walls, each other and the rover's corridor."""

    def __init__(self, width: float, depth: float, corridor: tuple[float, float], rng: np.random.Generator):
        self.w, self.d, self.corridor, self.rng = width, depth, corridor, rng
        self.footprints: list[np.ndarray] = []      # 4x2 polygons (convex)
        self.wall_spans: dict[int, list[tuple[float, float]]] = {0: [], 1: [], 2: [], 3: []}

    def _in_corridor(self, pts: np.ndarray, margin: float = 0.45) -> bool:
        a, b = self.corridor
        # sample the footprint's edges; a point is in the corridor if it is near the ellipse
        for p in pts:
            r = math.hypot(p[0] / a, p[1] / b)
            dist = abs(r - 1.0) * min(a, b)
            if dist < margin:
                return True
        return False

    def _overlaps(self, poly: np.ndarray) -> bool:
        lo, hi = poly.min(0), poly.max(0)
        for other in self.footprints:
            olo, ohi = other.min(0), other.max(0)
            if (lo < ohi + 0.05).all() and (olo < hi + 0.05).all():
                return True
        return False

    @staticmethod
    def footprint(centre_xy, yaw, sx, sy) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
        return local @ np.array([[c, s], [-s, c]]) + centre_xy

    def _dense(self, poly: np.ndarray) -> np.ndarray:
        t = np.linspace(0, 1, 6)[:, None]
        return np.concatenate([poly[i] + t * (poly[(i + 1) % 4] - poly[i]) for i in range(4)] + [poly.mean(0)[None]])

    def wall_slot(self, width: float, floor_clearance: bool, tries: int = 200):
        """A wall (0..3: -y, +x, +y, -x) and a position along it for a wall-mounted thing."""
        for _ in range(tries):
            wall = int(self.rng.integers(4))
            length = self.w if wall in (0, 2) else self.d
            t = float(self.rng.uniform(-length / 2 + width / 2 + 0.15, length / 2 - width / 2 - 0.15))
            if any(t - width / 2 - 0.1 < b and a < t + width / 2 + 0.1 for a, b in self.wall_spans[wall]):
                continue
            if floor_clearance:  # a door also needs its floor in front kept free
                xy, yaw = self.wall_pose(wall, t, 0.45)
                poly = self.footprint(xy, yaw, width, 0.9)
                if self._overlaps(poly):
                    continue
                self.footprints.append(poly)
            self.wall_spans[wall].append((t - width / 2, t + width / 2))
            return wall, t
        return None

    def wall_pose(self, wall: int, t: float, offset: float):
        """Centre (xy) at distance `offset` from wall `wall` at position t along it, facing the room."""
        w2, d2 = self.w / 2, self.d / 2
        if wall == 0:
            return np.array([t, -d2 + offset]), 0.0
        if wall == 1:
            return np.array([w2 - offset, t]), math.pi / 2
        if wall == 2:
            return np.array([-t, d2 - offset]), math.pi
        return np.array([-w2 + offset, -t]), -math.pi / 2

    def place(self, sx: float, sy: float, mode: str, tries: int = 400):
        """A free (centre xy, yaw) for a footprint: against a wall, or inside the corridor loop."""
        a, b = self.corridor
        for _ in range(tries):
            if mode == AGAINST:
                wall = int(self.rng.integers(4))
                length = self.w if wall in (0, 2) else self.d
                t = float(self.rng.uniform(-length / 2 + sx / 2 + 0.05, length / 2 - sx / 2 - 0.05))
                xy, yaw = self.wall_pose(wall, t, sy / 2 + 0.02)
                yaw += float(self.rng.normal(0, 0.04))
            else:
                ang = self.rng.uniform(0, 2 * math.pi)
                r = math.sqrt(self.rng.uniform(0, 1))
                if mode == CENTRE:
                    xy = np.array([r * (a - 0.5) * math.cos(ang), r * (b - 0.5) * math.sin(ang)])
                else:
                    xy = np.array([r * (self.w / 2 - 0.7) * math.cos(ang), r * (self.d / 2 - 0.7) * math.sin(ang)])
                yaw = float(self.rng.uniform(-math.pi, math.pi))
            poly = self.footprint(xy, yaw, sx, sy)
            half_w, half_d = self.w / 2 - 0.01, self.d / 2 - 0.01
            if (np.abs(poly[:, 0]) > half_w).any() or (np.abs(poly[:, 1]) > half_d).any():
                continue
            if self._overlaps(poly) or (mode != FLOOR and self._in_corridor(self._dense(poly))):
                continue
            if mode != FLOOR:
                self.footprints.append(poly)
            return xy, yaw
        return None


def _look(cls: str, material: str) -> tuple[str, str]:
    """(ground-truth material, appearance) for a material as the thesis names it.

    A whiteboard is wood under a white melamine face: labelled wood, it looks like glossy white
    plastic (the thesis's classifier called it `other` for that reason, table 4.14).
    """
    if cls == "white board":
        return material, "melamine"
    if material in MATERIALS:
        return material, material
    return OTHER, material  # fiber, polyester: rendered as such, labelled `other`


def random_inventory(rng: np.random.Generator):
    """A room drawn from the union of the thesis's inventories."""
    pool = {}
    for _, items in INVENTORIES.values():
        for cls, mat, n in items:
            pool.setdefault((cls, mat), []).append(n)
    keys = sorted(pool)
    chosen = rng.choice(len(keys), size=int(rng.integers(6, 11)), replace=False)
    items = [(keys[i][0], keys[i][1], int(rng.choice(pool[keys[i]]))) for i in sorted(chosen)]
    dims = (float(rng.uniform(6.0, 8.5)), float(rng.uniform(5.0, 7.0)))
    return dims, items


def build_room(name: str, seed: int) -> Room:
    """Lay out room `name` deterministically from `seed` (retrying crowded draws with derived seeds)."""
    if name not in ROOMS:
        raise ValueError(f"unknown room {name!r}; rooms: {', '.join(ROOMS)}")
    for attempt in range(8):
        room = _try_room(name, np.random.default_rng([seed, ROOMS.index(name), attempt]))
        if room is not None:
            return room
    raise RuntimeError(f"room {name} (seed {seed}) does not fit its inventory")


def _try_room(name: str, rng: np.random.Generator) -> Room | None:
    (width, depth), items = random_inventory(rng) if name == "random" else INVENTORIES[name]
    corridor = (width / 2 - 1.45, depth / 2 - 1.45)
    layout = _Layout(width, depth, corridor, rng)
    objects: list[SimObject] = []
    order = {WALL: 0, AGAINST: 1, CENTRE: 2, FLOOR: 3, ON_DESK: 4}
    # big things first within each kind of place, so chairs do not take the desks' room
    queue = sorted(((cls, mat) for cls, mat, n in items for _ in range(n)),
                   key=lambda cm: (order[CATALOGUE[cm[0]][0]], -CATALOGUE[cm[0]][1][0] * CATALOGUE[cm[0]][1][1]))
    desk_tops: list[SimObject] = []
    on_top: dict[int, list[np.ndarray]] = {}  # footprints already standing on each desk
    for cls, mat in queue:
        mode, base, jitter, mount_z = CATALOGUE[cls]
        size = np.array(base) * (1 + rng.uniform(-jitter, jitter, 3))
        if cls in ("trash bin", "bottle"):
            size[1] = size[0]
        gt, look = _look(cls, mat)
        placed = None
        if mode == WALL:
            slot = layout.wall_slot(size[0], floor_clearance=(cls == "door"))
            if slot:
                xy, yaw = layout.wall_pose(slot[0], slot[1], size[1] / 2 + 0.001)
                z = mount_z + (0.0 if cls == "door" else float(rng.uniform(-0.1, 0.1)))
                placed = (np.array([xy[0], xy[1], z]), yaw)
        if mode == ON_DESK:
            for _ in range(60 if desk_tops else 0):
                desk = desk_tops[int(rng.integers(len(desk_tops)))]
                local = rng.uniform(-1, 1, 2) * np.maximum(desk.size[:2] / 2 - size[:2] / 2 - 0.03, 0)
                yaw = desk.yaw + float(rng.normal(0, 0.15))
                xy = desk.position[:2] + desk.rotation[:2, :2] @ local
                poly = layout.footprint(xy, yaw, size[0], size[1])
                if any(_overlap2d(poly, o) for o in on_top[desk.id]):
                    continue
                on_top[desk.id].append(poly)
                placed = (np.array([xy[0], xy[1], desk.size[2]]), yaw)
                break
        if placed is None and mode != WALL:  # (desks full: on the floor against a wall)
            spot = layout.place(size[0], size[1], AGAINST if mode == ON_DESK else mode)
            if spot is None and mode == CENTRE:  # the middle is full: stand it against a wall
                spot = layout.place(size[0], size[1], AGAINST)
            if spot:
                placed = (np.array([spot[0][0], spot[0][1], 0.0]), spot[1])
        if placed is None:
            return None
        obj = SimObject.with_parts(id=len(objects) + 1, cls=cls, material=gt, look=look, position=placed[0],
                                   yaw=placed[1], size=size, parts=_parts(cls, size, look),
                                   seed=int(rng.integers(2**31)), tint=rng.uniform(0.8, 1.2, 3))
        objects.append(obj)
        if cls in ("desk", "metal desk"):
            desk_tops.append(obj)
            on_top[obj.id] = []
    return Room(name, width, depth, HEIGHT, objects, corridor)


def _overlap2d(p: np.ndarray, q: np.ndarray) -> bool:
    lo, hi, qlo, qhi = p.min(0), p.max(0), q.min(0), q.max(0)
    return bool((lo < qhi).all() and (qlo < hi).all())
