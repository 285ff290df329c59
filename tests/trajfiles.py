"""Test helpers: trajectories out of PoseStamped messages and into TUM / KITTI files, written
here independently of the readers they feed (matlens itself only reads these files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from matlens.stages.geometry import pose_matrix


def from_pose_messages(msgs) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in seconds from header.stamp, N x 4 x 4) of geometry_msgs/PoseStamped messages."""
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]
    poses = [pose_matrix(m.pose.position, m.pose.orientation) for m in msgs]
    return np.array(stamps, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w (scipy, not matlens' own)
    rows = np.column_stack([stamps, poses[:, :3, 3], q])
    np.savetxt(path, rows, fmt=["%.9f"] + ["%.9g"] * 7)


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9g")
