"""The object classes of the simulated rooms and their physical sizes, in one place: the
simulator draws each object's box from them (flows/sim/room.py) and the map judges an object's
fused class against the box it measured (stages/map.py, `class_size_ratio`)."""

from __future__ import annotations

# class -> ((x along the wall or width, y depth, z height) in metres, jitter): each dimension of
# a simulated object's box is drawn within +-jitter (a share) of its nominal size; its parts fill
# that box (a robot's wheels and mast reach up to 15 % beyond it).
CLASS_SIZES = {
    "door": ((0.9, 0.04, 2.05), 0.05),
    "poster": ((0.6, 0.004, 0.85), 0.15),
    "plastic board": ((1.0, 0.015, 0.7), 0.15),
    "screen": ((1.8, 0.01, 1.25), 0.1),
    "white board": ((1.5, 0.02, 1.0), 0.1),
    "cupboard": ((0.9, 0.45, 1.8), 0.15),
    "refrigerator": ((0.7, 0.68, 1.75), 0.05),
    "cardboard box": ((0.45, 0.35, 0.35), 0.3),
    "trash bin": ((0.36, 0.36, 0.45), 0.15),
    "robot": ((0.55, 0.42, 0.3), 0.2),
    "cpu": ((0.2, 0.45, 0.45), 0.1),
    "metal plate": ((0.6, 0.01, 0.45), 0.2),
    "desk": ((1.4, 0.7, 0.74), 0.15),
    "metal desk": ((1.2, 0.6, 0.74), 0.1),
    "chair": ((0.48, 0.48, 0.9), 0.08),
    "mat": ((1.2, 0.8, 0.012), 0.2),
    "cloth sheet": ((1.1, 0.7, 0.02), 0.2),
    "monitor": ((0.55, 0.18, 0.42), 0.1),
    "keyboard": ((0.45, 0.15, 0.025), 0.05),
    "bottle": ((0.07, 0.07, 0.25), 0.15),
    "microwave": ((0.5, 0.38, 0.3), 0.08),
    "coffee machine": ((0.3, 0.35, 0.4), 0.1),
    "printer": ((0.45, 0.4, 0.28), 0.1),
}


def largest_dimension(cls: str) -> tuple[float, float] | None:
    """The least and the most an object of class `cls` measures along its largest dimension
    (None for a class of unknown size, such as a YOLO model's own)."""
    if cls not in CLASS_SIZES:
        return None
    size, jitter = CLASS_SIZES[cls]
    return max(size) * (1 - jitter), max(size) * (1 + jitter)


def thinnest_side(cls: str) -> float | None:
    """The nominal thinnest side of class `cls`, metres (None for a class of unknown size): a
    door's or a poster's is a few centimetres, a cupboard's tens."""
    return min(CLASS_SIZES[cls][0]) if cls in CLASS_SIZES else None
