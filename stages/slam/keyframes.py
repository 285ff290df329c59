"""Keyframes and their depth-backed ORB features: the sparse map, and appearance matches (with a
PnP seed) for relocalisation and loop candidates, where dense odometry needs a start."""

from __future__ import annotations

import cv2
import numpy as np

from .camera import Camera
from .se3 import rotation_deg


class Keyframe:
    __slots__ = ("descriptors", "fpfh", "frame", "hessian", "id", "image", "offset", "parent", "points", "pose",
                 "reach", "uv")

    def __init__(self, kid, frame, image, pose, points, descriptors, uv):
        self.id, self.frame, self.image, self.pose = kid, frame, image, pose
        self.points, self.descriptors, self.uv = points, descriptors, uv  # ORB: 3D in the keyframe, N x 32, N x 2
        self.fpfh = None  # (cloud, FPFH features) for global registration
        self.hessian = None  # 6 x 6 point-to-plane information of the keyframe's surface (rotation, translation)
        self.reach = 1.0  # free camera: the fitness of the first frame tracked against it, the share of its depth
        #                   pixels that depth noise leaves within odometry's 7 cm cut (0.48 with a wall 5 m off)
        self.parent: int | None = None  # the keyframe it was tracked from (none: the first, or a restart)
        self.offset = np.eye(4)         # its pose in the parent's when it was made (the odometry's edge)


def is_new_keyframe(T_kf: np.ndarray, fitness: float, config: dict) -> bool:
    """Whether a frame at T_kf from the current keyframe (with that overlap) starts a new one."""
    return (np.linalg.norm(T_kf[:3, 3]) > config["kf_translation"]
            or rotation_deg(T_kf[:3, :3]) > config["kf_rotation"] or fitness < config["kf_fitness"])


class OrbFeatures:
    def __init__(self, config: dict, camera: Camera):
        self.depth_max, self.camera = config["depth_max"], camera
        self.orb = cv2.ORB_create(nfeatures=config["orb_features"], fastThreshold=10)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def extract(self, rgb: np.ndarray, depth: np.ndarray):
        """Depth-backed ORB features: pixels (N x 2), descriptors (N x 32), camera points (N x 3)."""
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        kps, des = self.orb.detectAndCompute(grey, None)
        if des is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros((0, 3))
        uv = np.array([k.pt for k in kps], np.float32)
        h, w = depth.shape
        z = depth[np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1),
                  np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)] / 1000.0
        ok = (z > 0.1) & (z < self.depth_max)
        K = self.camera.K
        uv, des, z = uv[ok], des[ok], z[ok]
        pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
        return uv, des, pts

    def matches(self, uv, des, pts, keyframes: list[Keyframe], exclude=(), limit=3, min_matches: int = 15,
                min_inliers: int = 30):
        """The keyframes sharing the most ORB matches with a frame (at least `min_matches` past the
        ratio test), each with a PnP seed T_kf_frame (at least `min_inliers` inliers)."""
        if len(des) < 10:
            return []
        scored = []
        for kf in keyframes:
            if kf.id in exclude or len(kf.descriptors) < 10:
                continue
            pairs = self.matcher.knnMatch(kf.descriptors, des, k=2)
            good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
            if len(good) >= min_matches:
                scored.append((len(good), kf.id, kf, good))
        scored.sort(key=lambda x: -x[0])
        out = []
        for _, _, kf, good in scored[:limit]:
            P = np.array([pts[g.trainIdx] for g in good], np.float64)     # frame points
            x = np.array([kf.uv[g.queryIdx] for g in good], np.float64)   # keyframe pixels
            ok, rvec, tvec, inl = cv2.solvePnPRansac(P, x, self.camera.K, None, iterationsCount=200,
                                                     reprojectionError=3.0, confidence=0.99)
            if not ok or inl is None or len(inl) < min_inliers:
                continue
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec[:, 0]
            out.append((kf, T))  # maps frame points into the keyframe: T_kf_frame
        return out
