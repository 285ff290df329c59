"""Builders of the standard messages every part writes: one place for headers, stamps, poses,
images, camera info and point clouds, so a source, a stage and the runner fill them the same way."""

from __future__ import annotations

import math

import numpy as np

from .registry import REGISTRY


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix, w >= 0."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def stamp(t_ns: int):
    """builtin_interfaces/Time of a time in nanoseconds."""
    return REGISTRY.new("builtin_interfaces/msg/Time", sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def header(t_ns_or_stamp, frame_id: str = ""):
    """std_msgs/Header at a time in nanoseconds (or an existing stamp) in `frame_id`."""
    st = stamp(t_ns_or_stamp) if isinstance(t_ns_or_stamp, (int, np.integer)) else t_ns_or_stamp
    return REGISTRY.new("std_msgs/msg/Header", stamp=st, frame_id=frame_id)


def point(xyz):
    return REGISTRY.new("geometry_msgs/msg/Point", x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def pose(T: np.ndarray):
    """geometry_msgs/Pose of a 4 x 4 rigid transform."""
    q = matrix_to_quat(T[:3, :3])
    return REGISTRY.new("geometry_msgs/msg/Pose", position=point(T[:3, 3]),
                        orientation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))


def pose_stamped(hdr, T: np.ndarray):
    return REGISTRY.new("geometry_msgs/msg/PoseStamped", header=hdr, pose=pose(T))


def image(hdr, array: np.ndarray, encoding: str):
    """sensor_msgs/Image of an array (rgb8 H x W x 3, 16UC1 H x W, ...), no copy of the pixels."""
    h, w = array.shape[:2]
    return REGISTRY.new("sensor_msgs/msg/Image", header=hdr, height=h, width=w, encoding=encoding,
                        step=array.strides[0], data=np.ascontiguousarray(array).view(np.uint8).reshape(-1))


def camera_info(hdr, width: int, height: int, fx: float, fy: float, cx: float, cy: float, d=None,
                distortion_model: str = "plumb_bob"):
    """sensor_msgs/CameraInfo of a pinhole camera (no rectification)."""
    return REGISTRY.new(
        "sensor_msgs/msg/CameraInfo", header=hdr, height=height, width=width, distortion_model=distortion_model,
        d=np.zeros(5) if d is None else np.asarray(d, np.float64), k=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
        r=[1, 0, 0, 0, 1, 0, 0, 0, 1], p=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])


def point_cloud(hdr, xyz: np.ndarray):
    """sensor_msgs/PointCloud2 of N x 3 float32 points (x, y, z fields)."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1, 3)
    fields = [REGISTRY.new("sensor_msgs/msg/PointField", name=n, offset=4 * k, datatype=7, count=1)
              for k, n in enumerate("xyz")]
    return REGISTRY.new("sensor_msgs/msg/PointCloud2", header=hdr, height=1, width=len(xyz), fields=fields,
                        is_bigendian=False, point_step=12, row_step=12 * len(xyz),
                        data=xyz.view(np.uint8).reshape(-1), is_dense=True)
