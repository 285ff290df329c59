"""Tracking: a frame registered to a keyframe by dense RGB-D odometry, the checks that make a
pose verified, relocalisation, and the constant-velocity prior that seeds it all. Dense
point-to-plane rather than ORB + PnP: DESIGN.md has the measurements."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .camera import Camera, depth_share
from .keyframes import Keyframe, OrbFeatures
from .rover import onto_axis
from .se3 import blend, exp, rotation_deg

RESIDUAL = 0.1  # metres: the point-to-plane noise of one surface sample, as the motion prior weighs it (D435
#                 depth errors are centimetres at 3 m and correlated over neighbouring pixels)

od = o3d.t.pipelines.odometry
P, H, I = od.Method.PointToPlane, od.Method.Hybrid, od.Method.Intensity
# each method is a sequence of steps, each seeded by the step before (Tracker.odometry). open3d's hybrid
# term does not converge from a few centimetres off (a 4-8 cm seed ends 2.3-5.2 cm off, even on
# noise-free depth without blur), while intensity alone converges from there but keeps a bias
# (0.5-0.8 cm): intensity, then hybrid from its result, lands within 0.1-0.4 cm from every such seed.
# Where intensity alone runs off (little texture), hybrid is solved from the prediction and from
# point-to-plane's result, and the lower residual kept (DESIGN.md: v14)
METHODS = {"point_to_plane": ((P,),), "hybrid": ((H,),), "intensity": ((I,),), "intensity_hybrid": ((I, P), (H,))}
# a lost camera's ORB seeds need fewer matches than a loop candidate's (15 past the ratio test, 30 PnP
# inliers): a dense solve verifies each from two seeds. Swarm handheld seed 44 was lost from frame 1,269
# to the end (531 frames): 11-24 matches to keyframes 0.8-1 m away, 12-25 inliers, seeds 13-30 cm off
RELOCALISE_ORB = {"min_matches": 10, "min_inliers": 12}
HYBRID_SHARE = 0.8  # hybrid's fitness over point-to-plane's on the same frames, 0.75-0.89 over four handheld
#                     rooms at 3-15 frames apart (it also drops pixels whose depth gradient is undefined)


class Tracker:
    """Dense odometry against keyframes, and relocalisation when the prediction fails."""

    def __init__(self, config: dict, camera: Camera, orb: OrbFeatures):
        self.config, self.camera, self.orb = config, camera, orb

    def method(self) -> str:
        """The odometry term: `auto` is point-to-plane on a rover (its motion model holds the
        direction a wall and the floor leave free) and, for a free camera, intensity then hybrid,
        whose intensity term holds it (DESIGN.md: the slide was 11-36 cm geometric, under 1 cm hybrid)."""
        m = self.config["method"]
        return m if m != "auto" else "point_to_plane" if self.camera.rover else "intensity_hybrid"

    def reads_colour(self) -> bool:
        """Whether the odometry has an intensity term (the images then need flattened grey)."""
        return METHODS[self.method()] != ((P,),)

    def odometry(self, source, target, init: np.ndarray, reach: float = 1.0):
        """(T_target_source, fitness, inlier rmse) of dense RGB-D odometry, or None if it fails. The
        fitness is the share of the frame's depth pixels in correspondence as point-to-plane counts
        them: open3d's counts every pixel, so a fifth without depth read as a fifth less overlap.
        `reach` is the fitness the target's view allows (Keyframe.reach).

        A step's first term whose result holds (`holds`) seeds the next step. If the first does
        not, the next step starts from the step's own seed and from each other term's result
        that holds. The last step solves from every seed and keeps the lowest inlier residual:
        before a wall 4 m off with a strip of floor and two boxes (experiments handheld, frames
        866-874) hybrid from the prediction slid 1-15 cm along the wall and from point-to-plane's
        result landed within 0.5 cm, while before a bare wall (office, frames 824-827) it was the
        other way round; in both the better solve had the lower residual. The last step has one term."""
        c, steps = self.config, METHODS[self.method()]
        share = depth_share(source.depth.as_tensor().numpy(), c["depth_max"])
        if self.reads_colour():
            source = self.gain_matched(source, target, init)
        seeds = [init]
        for terms in steps[:-1]:
            seeds = [after for seed in seeds for after in self._step(source, target, seed, terms, init, share * reach)]
        solved = [r for r in (self._solve(source, target, seed, steps[-1][0]) for seed in seeds) if r is not None]
        if not solved:
            return None
        r = min(solved, key=lambda r: float(r.inlier_rmse))
        if steps[-1] == (H,):
            share *= HYBRID_SHARE
        return r.transformation.numpy(), min(float(r.fitness) / max(share, 1e-3), 1.0), float(r.inlier_rmse)

    def _step(self, source, target, seed: np.ndarray, terms, init: np.ndarray, share: float) -> list[np.ndarray]:
        """The seeds one step passes on from one seed: its first term's result if that holds, else
        the seed itself and the result of each other term that holds."""
        first = self._solve(source, target, seed, terms[0])
        if first is not None and self.holds(first, init, share):
            return [first.transformation.numpy()]
        rest = [self._solve(source, target, seed, term) for term in terms[1:]]
        return [seed] + [r.transformation.numpy() for r in rest if r is not None and self.holds(r, init, share)]

    def _solve(self, source, target, seed: np.ndarray, term):
        """One multi-scale odometry solve, or None where open3d fails (a singular system)."""
        try:
            return od.rgbd_odometry_multi_scale(source, target, self.camera.K_small, o3d.core.Tensor(seed), 1000.0,
                                                self.config["depth_max"],
                                                [od.OdometryConvergenceCriteria(n) for n in (10, 5, 3)], term,
                                                od.OdometryLossParams(0.07, 0.05, 0.1))
        except RuntimeError:
            return None

    def overlap(self, source, target, T: np.ndarray) -> float:
        """The share of the frame's depth pixels (every 4th) that land inside the keyframe's image
        on a depth within 10 % of their own: how much of the view the keyframe still holds. Dense
        odometry's fitness also drops the pixels whose depth noise exceeds its 7 cm cut: 0.56-0.68
        a frame after a keyframe at 3-5 m (experiments handheld, frames 104-110), where this is
        0.89-0.94, so a keyframe came every 2-4 frames."""
        src, _, total = correspondences(source, target, T, self.camera.small(), self.config["depth_max"])
        return src.size / max(total, 1)

    def gain_matched(self, source, target, T: np.ndarray):
        """The frame with its grey scaled to the keyframe's brightness on the pixels both see at T.
        Each image is normalised to its own mean, so a poster coming into view darkens the rest;
        open3d's intensity term has no gain of its own and is that sensitive: frame 41 of the
        experiments drive against frame 21 ends 16 cm off, 0.5 cm with its grey 2 % brighter."""
        src, dst, _ = correspondences(source, target, T, self.camera.small(), self.config["depth_max"])
        grey = source.color.as_tensor().numpy()
        if src.size < 100:
            return source
        seen = float(target.color.as_tensor().numpy()[..., 0].reshape(-1)[dst].sum())
        gain = seen / max(float(grey[..., 0].reshape(-1)[src].sum()), 1e-6)
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(grey * gain)), source.depth)

    def holds(self, r, init: np.ndarray, share: float) -> bool:
        """Whether an early solve may seed the next: in correspondence (`min_fitness`) and within
        `max_jump` of the seed. Intensity alone runs off by metres where the view has little
        texture (experiments handheld, frames 22-28: fitness 0.00-0.05); the next solve then starts
        from the seed instead."""
        moved = np.linalg.norm(r.transformation.numpy()[:3, 3] - init[:3, 3])
        return float(r.fitness) / max(share, 1e-3) >= self.config["min_fitness"] and moved <= self.config["max_jump"]

    def verified(self, image, kf: Keyframe, guess: np.ndarray, min_fitness: float | None = None,
                 check_jump: bool = True, after: np.ndarray | None = None, predicted: bool = False):
        """(kf, T_kf_frame, fitness, rmse) when the odometry from `guess` passes every check;
        `after` (the last verified pose) first moves it onto the rover's motion model, and
        `predicted` (the guess is the constant-velocity prediction) towards the guess where
        the keyframe's surfaces leave it free."""
        c = self.config
        r = self.odometry(image, kf.image, guess, kf.reach)
        if r is None:
            return None
        T, fitness, rmse = r
        if after is not None:
            T = onto_axis(T, kf.pose, kf.hessian, after, self.camera.mount)
        elif predicted and c["prior_sigma"] > 0 and kf.hessian is not None:
            T = towards(T, guess, kf.hessian, c["prior_sigma"])
        if fitness < (c["min_fitness"] if min_fitness is None else min_fitness) * kf.reach or rmse > c["max_residual"]:
            return None
        if check_jump and np.linalg.norm(T[:3, 3] - guess[:3, 3]) > c["max_jump"]:
            return None
        return kf, T, fitness, rmse

    def consistent(self, image, kf: Keyframe, T: np.ndarray) -> bool:
        """Whether the odometry lands on the same pose from a seed 5 cm away: a registration
        whose cost is flat along some direction (a bare wall and floor) does not, and is no proof."""
        seed = T.copy()
        seed[:3, 3] += (0.035, 0.0, 0.035)
        r = self.odometry(image, kf.image, seed, kf.reach)
        return r is not None and np.linalg.norm(r[0][:3, 3] - T[:3, 3]) < self.config["consistency"]

    def relocalise(self, keyframes: list[Keyframe], image, rgb, depth, coast: np.ndarray, gap: int):
        """Register a frame to the keyframes nearest the pose coasted from the last verified one
        and to those sharing the most ORB matches, seeded by that prediction or by PnP; the first
        one that passes the checks, twice from different seeds, wins. Seeded by the prediction, it
        must also stay near it (the prediction's error grows with the frames since the last pose)."""
        reach = self.config["max_jump"] * (1 + gap / 10)
        near = sorted(keyframes, key=lambda k: np.linalg.norm(k.pose[:3, 3] - coast[:3, 3]))[:2]
        tried = set()
        for kf in near:
            tried.add(kf.id)
            r = self.verified(image, kf, np.linalg.inv(kf.pose) @ coast, check_jump=False)
            if r is not None and np.linalg.norm((kf.pose @ r[1])[:3, 3] - coast[:3, 3]) <= reach \
                    and self.consistent(image, kf, r[1]):
                return r
        uv, des, pts = self.orb.extract(rgb, depth)
        for kf, seed in self.orb.matches(uv, des, pts, keyframes, exclude=tried, limit=2, **RELOCALISE_ORB):
            r = self.verified(image, kf, seed, check_jump=False)
            if r is not None and self.consistent(image, kf, r[1]):
                return r
        return None


def correspondences(source, target, T: np.ndarray, K: np.ndarray, depth_max: float):
    """(flat pixel indices in the source, those in the target, the source's depth pixels counted)
    of every 4th source pixel with depth that T_target_source puts inside the target image on a
    target depth within 10 % of its own."""
    d = source.depth.as_tensor().numpy()
    h, w = d.shape[:2]
    v, u = np.mgrid[0:h:4, 0:w:4].reshape(2, -1)
    z = d.reshape(h, w)[v, u] / 1000.0
    ok = (z > 0) & (z < depth_max)
    v, u, z = v[ok], u[ok], z[ok]
    p = T[:3, :3] @ np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]) + T[:3, 3:]
    front = p[2] > 0.1
    pu, pv = np.full(z.shape, -1), np.full(z.shape, -1)
    pu[front] = np.round(K[0, 0] * p[0, front] / p[2, front] + K[0, 2])
    pv[front] = np.round(K[1, 1] * p[1, front] / p[2, front] + K[1, 2])
    inside = np.flatnonzero(front & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h))
    dst = pv[inside] * w + pu[inside]
    seen = target.depth.as_tensor().numpy().reshape(-1)[dst] / 1000.0
    agree = np.abs(seen - p[2, inside]) < 0.1 * p[2, inside]
    return (v * w + u)[inside[agree]], dst[agree], z.size


def towards(T: np.ndarray, guess: np.ndarray, hessian: np.ndarray, sigma: float) -> np.ndarray:
    """T_kf_frame moved towards the prediction `guess` by the least squares of both: the
    odometry weighted by the keyframe surface's point-to-plane information (samples of noise
    RESIDUAL), the prediction by `sigma` metres a frame (and sigma x 100 degrees a metre of
    turn). A wall-and-floor view leaves the odometry free along their common line, where it
    slides by centimetres a frame; there the prediction decides."""
    E = guess @ np.linalg.inv(T)
    e = np.concatenate([Rotation.from_matrix(E[:3, :3]).as_rotvec(), E[:3, 3]])
    W = np.diag([1 / math.radians(sigma * 100) ** 2] * 3 + [1 / sigma ** 2] * 3)
    return exp(np.linalg.solve(hessian / RESIDUAL ** 2 + W, W @ e)) @ T


class MotionPrior:
    """The constant-velocity prediction: the mean motion per frame over the last few consecutive
    verified frames (one noisy pose must not steer it)."""

    def __init__(self):
        self.prev: tuple[np.ndarray, int] | None = None  # (T_world_frame, frame index) of the last verified frame
        self.time = 0.0                                  # its stamp, seconds
        self.velocity = np.eye(4)
        self.recent: list[np.ndarray] = []               # the last verified poses of consecutive frames

    def accept(self, i: int, pose: np.ndarray, t: float) -> None:
        """Record the verified pose of frame i (stamp t)."""
        if self.prev is None or self.prev[1] != i - 1:
            self.recent = []
        self.recent = (self.recent + [pose])[-6:]
        n = len(self.recent) - 1
        self.velocity = blend(np.eye(4), np.linalg.inv(self.recent[0]) @ pose, 1 / n) if n else np.eye(4)
        self.prev = (pose, i)
        self.time = t

    def predicted(self) -> np.ndarray:
        """The pose of the frame after the last verified one."""
        return self.prev[0] @ self.velocity

    def coast(self, i: int) -> np.ndarray:
        """The pose of frame i, coasted from the last verified one."""
        return self.prev[0] @ np.linalg.matrix_power(self.velocity, i - self.prev[1])

    def gap(self, i: int) -> int:
        """Frames from the last verified one to frame i."""
        return i - self.prev[1]

    def plausible(self, pose: np.ndarray, t: float, max_speed: float, max_turn: float) -> bool:
        """Whether the motion since the last verified frame is within what the camera can do."""
        dt = max(t - self.time, 1e-3)
        rel = np.linalg.inv(self.prev[0]) @ pose
        return (np.linalg.norm(rel[:3, 3]) <= max_speed * dt + 0.01
                and rotation_deg(rel[:3, :3]) <= max_turn * dt + 1.0)

    def replace(self, i: int, pose: np.ndarray) -> None:
        """Frame i's pose was corrected (a keyframe lock): the prediction follows the fix."""
        if self.prev is not None and self.prev[1] == i:
            self.prev, self.recent[-1] = (pose, i), pose

    def follow(self, pose: np.ndarray) -> None:
        """The map was corrected: the last verified frame now has this pose."""
        if self.prev is not None:
            self.prev = (pose, self.prev[1])

    def reset(self) -> None:
        self.prev, self.velocity, self.recent = None, np.eye(4), []
