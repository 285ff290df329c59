"""Rotations and poses: quaternions (x, y, z, w) and 4 x 4 homogeneous matrices."""

from __future__ import annotations

import math

import numpy as np

from matlens.schemas.messages import matrix_to_quat  # noqa: F401  (one implementation, re-exported)


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def transform(t, q) -> np.ndarray:
    """4 x 4 matrix from a translation (x, y, z) and a quaternion (x, y, z, w)."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*q)
    T[:3, 3] = t
    return T


def pose_matrix(position, orientation) -> np.ndarray:
    """4 x 4 matrix from geometry_msgs Point/Vector3 and Quaternion (a Pose or a Transform)."""
    return transform((position.x, position.y, position.z), (orientation.x, orientation.y, orientation.z, orientation.w))


def box_corners(bbox) -> tuple[float, float, float, float]:
    """(x1, y1, x2, y2) pixel corners of a vision_msgs BoundingBox2D (centre and size)."""
    c = bbox.center.position
    return (c.x - bbox.size_x / 2, c.y - bbox.size_y / 2, c.x + bbox.size_x / 2, c.y + bbox.size_y / 2)
