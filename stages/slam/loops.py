"""Loop closure: the old keyframes a new one may revisit, the seeds to register it from, and
the checks a loop edge must pass. After a loop of drift the estimate can be a metre off while
dense odometry converges only from ~15 cm, hence the seeds beyond the estimate."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from .camera import Camera
from .keyframes import Keyframe, OrbFeatures
from .se3 import rotation_deg, shifted
from .tracking import Tracker

reg = o3d.pipelines.registration
SHIFTS = ((0.15, 0, 0), (-0.15, 0, 0), (0, 0, 0.15), (0, 0, -0.15))  # extra seeds around the estimate, keyframe axes


def features(kf: Keyframe, K_small, depth_max: float):
    """The keyframe's cloud, 5 cm voxels, with FPFH features (computed once, when first needed)."""
    if kf.fpfh is None:
        pcd = o3d.t.geometry.PointCloud.create_from_depth_image(kf.image.depth, K_small, depth_scale=1000.0,
                                                                depth_max=depth_max, stride=2)
        pcd = pcd.to_legacy().voxel_down_sample(0.05)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.12, max_nn=30))
        kf.fpfh = (pcd, reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=100)))
    return kf.fpfh


class LoopCloser:
    def __init__(self, config: dict, camera: Camera, tracker: Tracker, orb: OrbFeatures):
        self.config, self.camera, self.tracker, self.orb = config, camera, tracker, orb

    def edges(self, kf: Keyframe, keyframes: list[Keyframe], locked: bool) -> list[tuple[Keyframe, np.ndarray]]:
        """Verified loop edges (old keyframe, T_old_new) of a new keyframe: candidates by ORB
        matches (PnP seed) and by the estimated pose (within 2 m and 60 degrees, seeded there,
        15 cm around it and, without the rover locks, by `global_seed`), the four nearest tried,
        the first seed that verifies (overlap `loop_fitness`, two-seed consistency,
        `within_drift`) kept. With the locks an edge is kept only within `loop_reach` and
        `loop_turn` of the estimate, which the estimate and its SHIFTS seed already; the global
        seed (RANSAC over FPFH, 0.4 s a try on two cores) is for a free camera, whose drift has
        no such bound (the 60-s rover drive: 19 tries, 8 of slam's 46 s, none kept)."""
        c = self.config
        old = [k for k in keyframes if kf.id - k.id >= c["loop_gap"]]
        if not old:
            return []
        seeds = {k.id: (k, [s]) for k, s in self.orb.matches(kf.uv, kf.descriptors, kf.points, old)}
        for k in old:
            rel = np.linalg.inv(k.pose) @ kf.pose
            if k.id not in seeds and np.linalg.norm(rel[:3, 3]) < 2.0 and rotation_deg(rel[:3, :3]) < 60:
                free = [] if locked else [lambda k=k: self.global_seed(kf, k)]
                seeds[k.id] = (k, [rel] + [shifted(rel, d) for d in SHIFTS] + free)
        best = sorted(seeds.values(), key=lambda ks: np.linalg.norm((np.linalg.inv(ks[0].pose) @ kf.pose)[:3, 3]))
        found = []
        for k, tries in best[:4]:
            for seed in tries:
                seed = seed() if callable(seed) else seed
                if seed is None:
                    continue
                r = self.tracker.verified(kf.image, k, seed, min_fitness=c["loop_fitness"], check_jump=False)
                if r is not None and self.within_drift(k, kf, r[1], locked) and \
                        self.tracker.consistent(kf.image, k, r[1]):
                    found.append((k, r[1]))
                    break
        return found

    def within_drift(self, old: Keyframe, new: Keyframe, T_old_new: np.ndarray, locked: bool) -> bool:
        """Whether a loop edge agrees with the current estimate as well as the drift allows. With
        the floor and wall locks tilt and heading do not drift, so an edge that turns by more than
        `loop_turn` or moves by more than `loop_reach` is a registration that slid along a plain
        wall (seen: 0.4-2.7 m off, under 1 degree of turn)."""
        if not locked:
            return True
        d = np.linalg.inv(np.linalg.inv(old.pose) @ new.pose) @ T_old_new
        return np.linalg.norm(d[:3, 3]) <= self.config["loop_reach"] and \
            rotation_deg(d[:3, :3]) <= self.config["loop_turn"]

    def global_seed(self, src: Keyframe, dst: Keyframe):
        """T_dst_src by RANSAC over FPFH matches (no prior), or None: a seed that survives any drift."""
        K, depth_max = self.camera.K_small, self.config["depth_max"]
        (ps, fs), (pd, fd) = features(src, K, depth_max), features(dst, K, depth_max)
        if len(ps.points) < 100 or len(pd.points) < 100:
            return None
        o3d.utility.random.seed(src.id * 100003 + dst.id)  # the same pair draws the same samples on every run
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            r = reg.registration_ransac_based_on_feature_matching(
                ps, pd, fs, fd, True, 0.08, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(0.08)],
                reg.RANSACConvergenceCriteria(20000, 0.999))
        return r.transformation.copy() if r.fitness > 0.3 else None
