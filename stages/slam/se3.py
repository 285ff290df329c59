"""The few pose helpers the slam parts share: 4 x 4 rigid transforms, angles in degrees."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))


def blend(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """The pose a fraction w of the way from A to B (on SE(3), rotation and translation separately)."""
    d = np.linalg.inv(A) @ B
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(w * Rotation.from_matrix(d[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = w * d[:3, 3]
    return A @ out


def exp(xi: np.ndarray) -> np.ndarray:
    """The transform of a 6-vector (rotation vector, translation)."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    E[:3, 3] = xi[3:]
    return E


def shifted(T: np.ndarray, d) -> np.ndarray:
    """T with its translation moved by d."""
    out = T.copy()
    out[:3, 3] += d
    return out
