"""Rover constraints: a wheeled base steps only along its own x axis, and it never leaves one
floor in a room whose walls meet at right angles. Dense odometry slides along plain walls, and
tilt, height and heading drift; these constraints are what hold them (figures: DESIGN.md)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Camera


def surface(depth, K: np.ndarray, depth_max: float):
    """Points and unit normals (camera frame, every 2nd pixel away from depth edges) of an open3d
    depth image with intrinsics K, the normals across 1/20 of the image width of a vertex map
    box-smoothed over as much (D435 quantisation terraces would otherwise fake structure)."""
    z = depth.as_tensor().numpy()[..., 0].astype(np.float32) / 1000.0
    valid = (z > 0) & (z < depth_max)
    zf = np.where(valid, z, 0).astype(np.float32)
    h, w = z.shape
    b, g = (w // 21) | 1, max(2, w // 40)
    zs = cv2.blur(zf, (b, b)) / np.maximum(cv2.blur(valid.astype(np.float32), (b, b)), 1e-6)
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    X = np.stack([(u - K[0, 2]) / K[0, 0] * zs, (v - K[1, 2]) / K[1, 1] * zs, zs], -1)
    q = X[g:-g:2, g:-g:2]
    dx = X[g:-g:2, 2 * g::2] - X[g:-g:2, :-2 * g:2]
    dy = X[2 * g::2, g:-g:2] - X[:-2 * g:2, g:-g:2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    zc = q[..., 2]
    ok = valid[g:-g:2, g:-g:2] & valid[g:-g:2, 2 * g::2] & valid[g:-g:2, :-2 * g:2] & valid[2 * g::2, g:-g:2] \
        & valid[:-2 * g:2, g:-g:2] & (norm > 1e-9)
    ok &= (np.abs(dx[..., 2]) < 0.1 * zc) & (np.abs(dy[..., 2]) < 0.1 * zc)  # no depth edges
    return q[ok], n[ok] / norm[ok][:, None]


def information(surf) -> np.ndarray:
    """Point-to-plane Gauss-Newton information sum(J J^T), J = (q x n, n), of a keyframe's
    `surface` (every 2nd pixel, so each counts twice in each direction)."""
    q, n = surf
    J = np.concatenate([np.cross(q, n), n], 1).astype(np.float64)
    return 4.0 * J.T @ J


def onto_axis(T: np.ndarray, kf_pose: np.ndarray, hessian: np.ndarray, prev: np.ndarray,
              mount: np.ndarray) -> np.ndarray:
    """T_kf_frame moved onto the rover's motion model (base_link steps along its own x axis
    only, from the previous verified pose `prev`) by the least change in the point-to-plane
    metric `hessian` of the keyframe's surface, within translations: the odometry slides along
    the line a wall and the floor leave free, while its rotation stays well held (two planes
    fix all three). Letting the correction turn as well, the keyframe's metric (not the
    frame's overlap) traded the slide for roll: 1-2 degrees a frame on a kitchen wall (DESIGN.md).
    The constraint is linear in the shift, so one least-squares step solves it exactly."""
    Ht = hessian[3:, 3:] + np.eye(3) * (1e-4 * np.trace(hessian[3:, 3:]) / 3)
    Hi = np.linalg.inv(Ht)
    M, Mi = mount, np.linalg.inv(mount)
    A = np.linalg.inv(M @ prev @ Mi) @ M @ kf_pose  # keyframe optical frame -> the previous base_link
    c0 = (A @ T @ Mi)[1:3, 3]  # the step since `prev` in its base_link frame: sideways and up
    C = A[1:3, :3]             # how a shift of T (in the keyframe's frame) moves it
    out = T.copy()
    out[:3, 3] -= Hi @ C.T @ np.linalg.solve(C @ Hi @ C.T, c0)
    return out


def one_plane(residual, depth, column) -> bool:
    """Whether the points fitted as floor lie on one plane: the median residual of the nearer
    and the farther half, and of the left and the right half, agree within 1.5 mm. A rug or
    sheet on part of the floor pulls a least-squares plane between two levels, which shows
    as a step between halves (measured: 2-7 mm where it did, at most 1 mm on bare floor)."""
    for key in (depth, column):
        split = np.median(key)
        a, b = residual[key < split], residual[key >= split]
        if min(len(a), len(b)) < 200 or abs(np.median(a) - np.median(b)) > 0.0015:
            return False
    return True


class RoverLocks:
    """The floor lock (tilt and height) and the wall lock (heading) of new keyframes: each is
    held to what the first keyframe saw, an absolute measurement, so their drift stops."""

    def __init__(self, config: dict, camera: Camera):
        self.config, self.camera = config, camera
        self.floor = None       # (normal, offset) of the floor in the map frame, from the first keyframe
        self.walls = None       # heading of the first walls seen, radians modulo 90 degrees, about the floor normal
        self.floor_fixes = 0
        self.wall_fixes = 0

    def locked(self) -> bool:
        """Whether tilt, height and heading are held absolutely (floor and wall locks)."""
        return self.camera.rover and self.floor is not None and self.walls is not None \
            and self.config["floor_lock"] and self.config["manhattan"]

    def level(self, image, pose: np.ndarray, surf, seed: int) -> np.ndarray:
        """A new keyframe's pose under the floor lock and (`manhattan`) the wall lock; `surf` is
        its `surface`, `seed` that of the floor's RANSAC."""
        pose = self.hold_floor(image, pose, seed)
        return self.square(surf, pose) if self.config["manhattan"] and self.floor is not None else pose

    def floor_plane(self, image, pose: np.ndarray, seed: int):
        """(n, d) with n.p + d = 0 of the floor in the camera frame (n towards the camera), or None.

        Searched within 25 cm of where it should be: the first keyframe's floor moved into this
        view, or for the first keyframe the lowest well-populated height along the mount's up
        axis. A RANSAC plane (normal within 8 degrees of the expected one, a fixed seed) is
        refined by least squares on the points within 1.5 cm; too few or too scattered points, or
        a fit that is not one plane (`one_plane`), are refused."""
        z = image.depth.as_tensor().numpy()[::2, ::2, 0].astype(np.float32) / 1000.0
        K = self.camera.small()
        v, u = np.nonzero((z > 0.3) & (z < 4.0))
        zz = z[v, u]
        P = np.stack([(2 * u - K[0, 2]) / K[0, 0] * zz, (2 * v - K[1, 2]) / K[1, 1] * zz, zz], 1)
        if len(P) < 1000:
            return None
        if self.floor is None:
            up = np.linalg.inv(self.camera.mount)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # base_link up, in this camera
            h = P @ up
            counts, edges = np.histogram(h, bins=np.arange(h.min(), h.max() + 0.02, 0.02))
            low = np.flatnonzero(counts > 0.05 * len(h))
            if not len(low):
                return None
            n, d = up, -(edges[low[0]] + 0.01)
        else:
            n0, d0 = self.floor
            n, d = pose[:3, :3].T @ n0, d0 + n0 @ pose[:3, 3]
        keep = np.abs(P @ n + d) < 0.25
        near, cols = P[keep], u[keep]
        if len(near) < 1000:
            return None
        rng = np.random.default_rng(seed)
        sample = near[rng.choice(len(near), min(3000, len(near)), replace=False)]
        best, best_count = None, 0
        for a, b, c in rng.integers(len(sample), size=(200, 3)):
            m = np.cross(sample[b] - sample[a], sample[c] - sample[a])
            norm = np.linalg.norm(m)
            if norm < 1e-9 or abs(m @ n) / norm < math.cos(math.radians(8)):
                continue
            m /= norm
            count = int(np.sum(np.abs((sample - sample[a]) @ m) < 0.015))
            if count > best_count:
                best, best_count = (m, -m @ sample[a]), count
        if best is None:
            return None
        n, d = best
        for _ in range(2):
            inlier = np.abs(near @ n + d) < 0.015
            on = near[inlier]
            if len(on) < 1000:
                return None
            centre = on.mean(0)
            n = np.linalg.svd(on - centre, full_matrices=False)[2][2]
            n = n if n @ -centre > 0 else -n  # towards the camera (the origin)
            d = -n @ centre
        if np.std(on @ n + d) >= 0.01 or not one_plane(on @ n + d, on[:, 2], cols[inlier]):
            return None
        return n, d

    def hold_floor(self, image, pose: np.ndarray, seed: int) -> np.ndarray:
        """The keyframe pose turned and lifted so that the floor it sees lies on the first
        keyframe's floor plane: the rover stays on one floor, so tilt and height drift are
        removed at every keyframe while x, y and heading stay the odometry's. A fix of more
        than 6 degrees or 15 cm is taken for a wrong plane and skipped."""
        plane = self.floor_plane(image, pose, seed)
        if plane is None:
            return pose
        n_c, d_c = plane
        n_m = pose[:3, :3] @ n_c
        if self.floor is None:
            self.floor = (n_m, d_c - n_m @ pose[:3, 3])
            return pose
        n0, d0 = self.floor
        axis = np.cross(n_m, n0)
        angle = math.asin(min(1.0, np.linalg.norm(axis)))
        lift = d_c - n0 @ pose[:3, 3] - d0
        if math.degrees(angle) > 6.0 or abs(lift) > 0.15:
            return pose
        out = pose.copy()
        if angle > 1e-9:
            out[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix() @ pose[:3, :3]
        out[:3, 3] = pose[:3, 3] + lift * n0
        self.floor_fixes += 1
        return out

    def floor_axes(self) -> np.ndarray:
        """3 x 2: two orthonormal axes of the floor plane (map frame)."""
        n0 = self.floor[0]
        e1 = np.cross(n0, [0.0, 1.0, 0.0] if abs(n0[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(n0, e1)], 1)

    def wall_heading(self, surf, pose: np.ndarray):
        """The dominant heading of the vertical surfaces a keyframe sees, modulo 90 degrees
        (radians, about the floor normal, in the map frame), or None with too few of them.
        Headings are compared as 4 x angle, so all four wall directions of a room agree."""
        q, n = surf
        n = n @ pose[:3, :3].T
        vertical = np.abs(n @ self.floor[0]) < 0.05
        if vertical.sum() < 500:
            return None
        along = n[vertical] @ self.floor_axes()
        quad = 4 * np.arctan2(along[:, 1], along[:, 0])
        weight = q[vertical, 2] ** 2  # the area a sample stands for
        bins = np.histogram(np.mod(quad, 2 * np.pi), bins=180, range=(0, 2 * np.pi), weights=weight)[0]
        peak = (np.argmax(bins) + 0.5) * 2 * np.pi / 180
        near = np.abs(np.angle(np.exp(1j * (quad - peak)))) < math.radians(6)  # +-1.5 degrees of heading
        if near.sum() < 500:
            return None
        return float(np.angle(np.sum(weight[near] * np.exp(1j * quad[near])))) / 4

    def square(self, surf, pose: np.ndarray) -> np.ndarray:
        """The keyframe pose turned about the floor normal (at the camera) so that the walls it
        sees keep the heading of the first walls seen; a turn of more than 4 degrees is taken for
        surfaces that are not the room's walls and skipped."""
        heading = self.wall_heading(surf, pose)
        if heading is None:
            return pose
        if self.walls is None:
            self.walls = heading
            return pose
        turn = float(np.angle(np.exp(4j * (self.walls - heading)))) / 4
        if abs(math.degrees(turn)) > 4.0:
            return pose
        out = pose.copy()
        out[:3, :3] = Rotation.from_rotvec(self.floor[0] * turn).as_matrix() @ pose[:3, :3]
        self.wall_fixes += 1
        return out
