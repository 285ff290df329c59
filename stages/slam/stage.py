"""The slam stage: joins tracking, the rover constraints, loop closure and the pose graph per
frame and turns their results into messages (or republishes another pose channel). Each part
is its own module so it can be read and tested alone; DESIGN.md says why each works as it does."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import open3d as o3d

from matlens.schemas import REGISTRY
from matlens.schemas.messages import header, point_cloud, pose_stamped
from matlens.schemas.rosviz import tf_message, transform
from matlens.schemas.topics import (BASE_LINK, COLOR, COLOR_INFO, DEPTH, GT_POSE, MAP_FRAME, SLAM_MAP_POINTS, SLAM_POSE,
                                    SLAM_STATE, SLAM_TRAJECTORY, TF, TF_STATIC, TrackingState)

from ..base import Frame, Input, Output, Param, Stage, StageError
from ..geometry import pose_matrix
from ..images import image_array
from .camera import Camera, mount_from_tf, rgbd
from .keyframes import Keyframe, OrbFeatures, is_new_keyframe
from .loops import LoopCloser
from .posegraph import PoseGraph
from .rover import RoverLocks, information, surface
from .se3 import blend
from .tracking import MotionPrior, Tracker


@contextmanager
def open3d_threads(n: int):
    """open3d limited to n threads (0: as it was) for the block, then as it was: slam's output must
    be a function of its input, or two pipeline versions over one log cannot be diffed."""
    before = o3d.utility.get_max_threads()
    if n > 0:
        o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def tracking_state(hdr, state: int, keyframe: bool, kf_id: int, inliers: int, residual: float):
    return REGISTRY.new("matlens_msgs/msg/TrackingState", header=hdr, state=state, keyframe=bool(keyframe),
                        keyframe_id=int(kf_id), inliers=int(inliers), residual=float(residual))


def tf_of(trajectory: list[Output], mount: np.ndarray) -> list[Output]:
    """/tf of a trajectory of optical-frame poses: `<pose frame> -> base_link` per frame (REP 105;
    the pose frame is `map`, or `world` when ground truth is passed through), at each pose's log time."""
    out = []
    for o in trajectory:
        T = pose_matrix(o.msg.pose.position, o.msg.pose.orientation) @ np.linalg.inv(mount)
        hdr = header(o.msg.header.stamp, o.msg.header.frame_id or MAP_FRAME)
        out.append(Output(TF, tf_message(transform(hdr, BASE_LINK, T)), o.log_time))
    return out


class Passthrough:
    """Republishes the poses of `pose_topic` as they are, TRACKING, with keyframe flags by the
    tracking's translation/rotation rule."""

    def __init__(self, config: dict):
        self.config = config
        self.passed: list[tuple[int, object]] = []  # (log time, message)
        self.last_kf_pose = None
        self.kf_count = -1
        self.mount = None

    def process(self, frame: Frame) -> list[Output]:
        msg = frame.messages[self.config["pose_topic"]]
        if self.mount is None:
            self.mount = mount_from_tf(frame.messages.get(self.config["tf_topic"]))
            self.mount = np.eye(4) if self.mount is None else self.mount
        T = pose_matrix(msg.pose.position, msg.pose.orientation)
        key = self.last_kf_pose is None or is_new_keyframe(np.linalg.inv(self.last_kf_pose) @ T, 1.0, self.config)
        if key:
            self.last_kf_pose = T
            self.kf_count += 1
        self.passed.append((frame.log_time, msg))
        return [Output(SLAM_POSE, msg),
                Output(SLAM_STATE, tracking_state(msg.header, TrackingState.TRACKING, key, self.kf_count, 0, 0.0))]

    def finish(self) -> list[Output]:
        out = [Output(SLAM_TRAJECTORY, msg, t) for t, msg in self.passed]
        return out + tf_of(out, self.mount if self.mount is not None else np.eye(4))


class Slam(Stage):
    name = "slam"
    version = "15"  # 4: /tf (map -> base_link) of the trajectory; 5: free model: motion prior, graph solved at the end;
    # 6: the rover motion model corrects translation only; 7: no global (RANSAC) loop seed under the rover locks;
    # 8: fitness over the pixels with depth; a free camera tracks by hybrid odometry on vignetting-flattened grey;
    # 9: a free camera's hybrid solve is seeded by an intensity solve, the frame's grey gain-matched to the
    # keyframe's; its keyframes follow the geometric overlap rather than the odometry's fitness, and its fitness
    # checks are relative to each keyframe's reach; 10: odometry reads depth smoothed where the surface is smooth;
    # 11: the trajectory spreads the graph's correction of each keyframe over the frames before it;
    # 12: under the rover locks a loop edge holds only the translations its keyframe's surfaces hold;
    # 13: open3d on one thread and RANSAC seeded by the keyframe pair, so one log gives one trajectory;
    # 14: where intensity alone does not hold, hybrid also from point-to-plane's result, the lower residual kept;
    # 15: a lost camera takes ORB seeds with fewer matches than a loop candidate
    stateless = False
    params = (
        Param("mode", str, "track", "track: RGB-D SLAM; passthrough: republish poses from pose_topic",
              choices=("track", "passthrough")),
        Param("pose_topic", str, GT_POSE, "PoseStamped topic republished in passthrough mode"),
        Param("rgb_topic", str, COLOR), Param("depth_topic", str, DEPTH), Param("info_topic", str, COLOR_INFO),
        Param("tf_topic", str, TF_STATIC, "static transforms giving the base_link -> optical mount"),
        Param("method", str, "auto", "dense odometry term (auto: point_to_plane on a rover, intensity_hybrid "
              "otherwise: intensity, then hybrid from its result; where intensity does not hold, hybrid from the "
              "prediction and from point-to-plane's result, the lower residual kept)",
              choices=("auto", "point_to_plane", "hybrid", "intensity", "intensity_hybrid")),
        Param("scale", int, 2, "odometry works on every n-th pixel", min=1, max=4),
        Param("depth_smooth", int, 11, "intensity and hybrid odometry read each depth from a plane fitted to the "
              "inverse depths of this many pixels square where the surface is smooth: stereo noise in the depth "
              "shortens the motion they find (0 or 1: the depth as recorded; point-to-plane always reads it so)",
              min=0, max=15),
        Param("depth_max", float, 6.0, "depth beyond this is ignored, metres", min=0.5),
        Param("min_valid", float, 0.1, "share of pixels with depth a frame needs to be tracked", min=0.0, max=1.0),
        Param("min_fitness", float, 0.3, "share of the pixels with depth in correspondence for a verified pose "
              "(a free camera: of the share the keyframe's next frame had)", min=0.0, max=1.0),
        Param("max_residual", float, 0.02, "largest inlier RMS residual of a verified pose, metres", min=0.0),
        Param("max_jump", float, 0.1, "largest departure from the constant-velocity prediction, metres", min=0.0),
        Param("max_speed", float, 2.0, "fastest plausible camera motion, m/s (the rover: 1.0)", min=0.0),
        Param("max_turn", float, 180.0, "fastest plausible camera rotation, degrees/s (the rover: 29)", min=0.0),
        Param("prior_sigma", float, 0.005, "free motion model: how far a frame may depart from the constant-velocity "
              "prediction, metres; where the surfaces leave the odometry free the prediction holds (0: off)", min=0.0),
        Param("motion_model", str, "auto", "rover: base_link steps only along its x axis (no sideways or vertical step); "
              "free: any motion; auto: rover when /tf_static gives the base_link mount", choices=("auto", "rover", "free")),
        Param("floor_lock", bool, True, "rover: hold the floor plane each keyframe sees to the first keyframe's, "
              "which removes roll, pitch and height drift"),
        Param("manhattan", bool, True, "rover: hold the heading of the walls each keyframe sees (modulo 90 degrees) "
              "to the first walls seen, which removes heading drift in rooms whose walls meet at right angles"),
        Param("consistency", float, 0.03, "relocalisation and loop edges must converge this close from two seeds, "
              "metres", min=0.0),
        Param("double_check", bool, False, "verify every tracked pose from a second seed too (twice the work)"),
        Param("restart_after", int, 0, "lost this many frames, start a new map segment (0: stay lost)", min=0),
        Param("kf_translation", float, 0.25, "new keyframe after this much motion, metres", min=0.0),
        Param("kf_rotation", float, 12.0, "new keyframe after this much rotation, degrees", min=0.0),
        Param("kf_fitness", float, 0.6, "new keyframe when the overlap with the current one drops below (a rover: "
              "the odometry's fitness; a free camera: the share of its depth pixels seen there)", min=0.0, max=1.0),
        Param("loop_closure", bool, True, "detect revisits and optimise the pose graph"),
        Param("loop_gap", int, 15, "loop candidates are at least this many keyframes old", min=2),
        Param("loop_fitness", float, 0.5, "overlap a loop edge needs", min=0.0, max=1.0),
        Param("loop_reach", float, 0.15, "with floor_lock and manhattan: largest correction a loop edge may make, "
              "metres", min=0.0),
        Param("loop_turn", float, 1.5, "with floor_lock and manhattan: largest turn a loop edge may make, degrees",
              min=0.0),
        Param("orb_features", int, 600, "ORB features per keyframe", min=50),
        Param("map_every", int, 10, "publish the map points every n-th keyframe (and at the end)", min=1),
        Param("threads", int, 1, "threads open3d's solves may use: with one, a log gives the same trajectory on "
              "every run (parallel sums round in another order each time, and the track follows them); "
              "0: every core, 1.2-1.4x faster on two", min=0),
    )

    def inputs(self) -> list[Input]:
        c = self.config
        if c["mode"] == "passthrough":
            return [Input(c["pose_topic"], trigger=True), Input(c["tf_topic"], required=False, latched=True)]
        return [Input(c["rgb_topic"], trigger=True), Input(c["depth_topic"]), Input(c["info_topic"], latched=True),
                Input(c["tf_topic"], required=False, latched=True)]

    def outputs(self) -> dict[str, str]:
        out = {SLAM_POSE: "geometry_msgs/msg/PoseStamped", SLAM_STATE: "matlens_msgs/msg/TrackingState",
               SLAM_TRAJECTORY: "geometry_msgs/msg/PoseStamped", TF: "tf2_msgs/msg/TFMessage"}
        if self.config["mode"] == "track":
            out[SLAM_MAP_POINTS] = "sensor_msgs/msg/PointCloud2"
        return out

    def final_topics(self) -> set[str]:
        """The optimised trajectory, its /tf and the last sparse map come from finish()."""
        return {SLAM_TRAJECTORY, TF, SLAM_MAP_POINTS} & set(self.outputs())

    def setup(self) -> None:
        c = self.config
        self.passthrough = Passthrough(c)
        self.camera = Camera()  # calibrated by the first frame
        self.orb = OrbFeatures(c, self.camera)
        self.tracker = Tracker(c, self.camera, self.orb)
        self.prior = MotionPrior()
        self.locks = RoverLocks(c, self.camera)
        self.loops = LoopCloser(c, self.camera, self.tracker, self.orb)
        self.graph = PoseGraph(c, self.camera)
        self.keyframes: list[Keyframe] = []
        self.frames: list[tuple[int, object, int, np.ndarray]] = []  # log time, header, keyframe id, T_kf_frame
        self.index = 0    # of the next frame
        self.lost = False
        self.closed = 0   # loop edges kept
        self.restarts = 0

    def process(self, frame: Frame) -> list[Output]:
        if self.config["mode"] == "passthrough":
            return self.passthrough.process(frame)
        with open3d_threads(self.config["threads"]):
            return self._process(frame)

    def _process(self, frame: Frame) -> list[Output]:
        c = self.config
        rgb_msg = frame.messages[c["rgb_topic"]]
        hdr = rgb_msg.header
        if self.camera.K is None:
            self._calibrate(frame)
        rgb = image_array(rgb_msg)
        depth = image_array(frame.messages[c["depth_topic"]])
        if depth.shape[:2] != rgb.shape[:2]:
            raise StageError(f"slam: depth {depth.shape[1]}x{depth.shape[0]} is not aligned to colour "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        colour = self.tracker.reads_colour()
        image, valid, pixels = rgbd(rgb, depth, c["scale"], c["depth_max"], c["min_valid"],
                                     self.camera.vignetting if colour else None, c["depth_smooth"] if colour else 0)
        i, t = self.index, hdr.stamp.sec + hdr.stamp.nanosec * 1e-9
        self.index += 1
        if not self.keyframes:  # the first frame with enough depth starts the map (its origin)
            if image is None:
                return [Output(SLAM_STATE, tracking_state(hdr, TrackingState.INITIALIZING, False, 0, 0, 0.0))]
            kf = self._add_keyframe(i, image, rgb, depth, np.eye(4), None)
            self._accept(i, frame.log_time, hdr, kf, np.eye(4), np.eye(4), t)
            return self._pose_out(hdr, np.eye(4), TrackingState.TRACKING, True, kf, int(valid * pixels), 0.0) + \
                self._map_out(hdr)
        result = self._track(i, image, rgb, depth, t) if image is not None else None
        if result is None and image is not None and c["restart_after"] and self.prior.gap(i) > c["restart_after"]:
            return self._restart(i, frame.log_time, hdr, image, rgb, depth, t)
        if result is None:
            self.lost = True
            return [Output(SLAM_STATE, tracking_state(hdr, TrackingState.LOST, False, self.keyframes[-1].id, 0, 0.0))]
        kf, T_kf, fitness, rmse = result
        state = TrackingState.RELOCALIZED if self.lost else TrackingState.TRACKING
        pose = kf.pose @ T_kf
        self._accept(i, frame.log_time, hdr, kf, T_kf, pose, t)
        self.lost = False
        inliers = int(fitness * valid * pixels)
        if not self.camera.rover and kf.frame == i - 1 and state == TrackingState.TRACKING:
            kf.reach = fitness  # the frame after a keyframe: what depth noise leaves its view (Keyframe.reach)
        held = fitness if self.camera.rover else self.tracker.overlap(image, kf.image, T_kf)
        if not (state == TrackingState.RELOCALIZED or is_new_keyframe(T_kf, held, c)):  # relocalised: a keyframe,
            return self._pose_out(hdr, pose, state, False, kf, inliers, rmse)              # linked into the graph
        new = self._add_keyframe(i, image, rgb, depth, pose, kf)
        self.frames[-1] = (frame.log_time, hdr, new.id, np.eye(4))
        out = self._pose_out(hdr, new.pose, state, True, new, inliers, rmse)
        return out + self._map_out(hdr) if new.id % c["map_every"] == 0 else out

    def finish(self) -> list[Output]:
        if self.config["mode"] == "passthrough":
            return self.passthrough.finish()
        if not self.keyframes:
            return []
        with open3d_threads(self.config["threads"]):
            return self._finish()

    def _finish(self) -> list[Output]:
        if self.closed or self._chain_solve():
            self._optimise()
        out = [Output(SLAM_TRAJECTORY, self._pose_msg(hdr, pose), t)
               for (t, hdr, _, _), pose in zip(self.frames, self.trajectory())]
        t, hdr = self.frames[-1][:2]
        return out + tf_of(out, self.camera.mount) + self._map_out(hdr, t)

    def trajectory(self) -> list[np.ndarray]:
        """Each accepted frame's pose in the map. A frame is tracked against a keyframe; where the
        graph moved the next keyframe away from where that odometry put it, the frames between
        take that correction in proportion to their time between the two, rather than none until
        the next keyframe takes it all at once (60-s handheld drives: keyframe steps 0.5-1.0 cm off
        on average, the other steps 0.2)."""
        made = {}
        for t, _, kid, _ in self.frames:
            made.setdefault(kid, t)  # a keyframe's own frame is the first tracked against it
        poses = []
        for t, _, kid, T in self.frames:
            a = self.keyframes[kid]
            b = self.keyframes[kid + 1] if kid + 1 < len(self.keyframes) else None
            if b is not None and b.parent == kid and b.id in made and made[kid] < t < made[b.id]:
                w = (t - made[kid]) / (made[b.id] - made[kid])
                moved = np.linalg.inv(a.pose) @ b.pose @ np.linalg.inv(b.offset)  # in a's frame
                poses.append(a.pose @ blend(np.eye(4), moved, w) @ T)
            else:
                poses.append(a.pose @ T)
        return poses

    def _chain_solve(self) -> bool:
        """Whether to solve the graph at the end without a loop: without the rover locks (whose
        position solve leaves them out) the local-refinement edges then correct the chain's drift
        (kitchen handheld, 20 s: 2.37 -> 1.52 cm), once it is `loop_gap` keyframes long; on a
        short chain there is little drift and the solve only adds those edges' own error
        (TUM fr1/rpy head, 30 frames: 1.68 -> 2.04 cm)."""
        return bool(self.graph.refinements) and not self.locks.locked() and \
            len(self.keyframes) >= self.config["loop_gap"]

    # ---- the parts, joined --------------------------------------------------------------
    def _calibrate(self, frame: Frame) -> None:
        c = self.config
        info = frame.messages.get(c["info_topic"])
        if info is None:
            raise StageError(f"slam: no camera info on {c['info_topic']} at or before the first frame "
                             "(set slam.info_topic to the colour camera's CameraInfo)")
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise StageError(f"slam: {c['info_topic']} has no focal length (k = {list(info.k)})")
        mount = mount_from_tf(frame.messages.get(c["tf_topic"]))
        rover = c["motion_model"] == "rover" or (c["motion_model"] == "auto" and mount is not None)
        if mount is None:
            self.warn("no base_link -> camera_color_optical_frame chain in the static transforms; "
                      "the map frame is the first optical frame")
            mount = np.eye(4)
        self.camera.calibrate(K, c["scale"], mount, rover)

    def _track(self, i: int, image, rgb, depth, t: float):
        """(kf, T_kf_frame, fitness, rmse) of frame i, verified against the current keyframe from
        the prediction (on a rover, moved onto its motion model), else relocalised; or None."""
        c = self.config
        result = None
        if not self.lost:
            kf = self.keyframes[-1]
            guess = np.linalg.inv(kf.pose) @ self.prior.predicted()
            result = self.tracker.verified(image, kf, guess, after=self.prior.prev[0] if self.camera.rover else None,
                                           predicted=True)
            if result is not None and c["double_check"] and not self.tracker.consistent(image, kf, result[1]):
                result = None
        if result is None:
            result = self.tracker.relocalise(self.keyframes, image, rgb, depth, self.prior.coast(i), self.prior.gap(i))
        if result is not None and not self.prior.plausible(result[0].pose @ result[1], t, c["max_speed"],
                                                           c["max_turn"]):
            return None
        return result

    def _accept(self, i: int, log_time: int, hdr, kf: Keyframe, T_kf: np.ndarray, pose: np.ndarray, t: float):
        self.prior.accept(i, pose, t)
        self.frames.append((log_time, hdr, kf.id, T_kf))

    def _restart(self, i: int, log_time: int, hdr, image, rgb, depth, t: float) -> list[Output]:
        """A new map segment at the pose coasted from the last verified frame, tied to the last
        keyframe by a weak edge that loop closure can overrule. The frame is INITIALIZING (its
        pose is a guess, so none is published); the frames after it track against it."""
        last = self.keyframes[-1]
        kf = self._add_keyframe(i, image, rgb, depth, self.prior.coast(i), None)
        self.graph.add_tie(kf, last, np.linalg.inv(last.pose) @ kf.pose, 1e-2)  # kf.pose: as levelled
        self.restarts += 1
        self.prior.reset()
        self.lost = False
        self._accept(i, log_time, hdr, kf, np.eye(4), kf.pose, t)
        return [Output(SLAM_STATE, tracking_state(hdr, TrackingState.INITIALIZING, True, kf.id, 0, 0.0))]

    def _add_keyframe(self, i: int, image, rgb, depth, pose: np.ndarray, parent: Keyframe | None) -> Keyframe:
        """Frame i as a keyframe: levelled by the rover locks, linked to its parent and (local
        refinement) the parent's predecessor, then tried for loops."""
        c = self.config
        with_surface = self.camera.rover or c["prior_sigma"] > 0
        surf = surface(image.depth, self.camera.small(), c["depth_max"]) if with_surface else None
        if self.camera.rover and c["floor_lock"]:
            pose = self.locks.level(image, pose, surf, seed=len(self.keyframes))
            self.prior.replace(i, pose)
        uv, des, pts = self.orb.extract(rgb, depth)
        kf = Keyframe(len(self.keyframes), i, image, pose, pts, des, uv)
        if surf is not None:
            kf.hessian = information(surf)
        self.graph.add_node(pose)
        if parent is not None:
            kf.parent, kf.offset = parent.id, np.linalg.inv(parent.pose) @ pose
            self.graph.add_edge(kf, parent, kf.offset, uncertain=False)
            if parent.id >= 1:
                older = self.keyframes[parent.id - 1]
                r = self.tracker.verified(image, older, np.linalg.inv(older.pose) @ pose, check_jump=False)
                if r is not None:
                    self.graph.add_edge(kf, older, r[1], uncertain=False, refinement=True)
        self.keyframes.append(kf)
        if parent is not None and c["loop_closure"]:
            self._close_loops(kf)
        return kf

    def _close_loops(self, kf: Keyframe) -> None:
        """Loop edges of a new keyframe into the graph, solved; undone when the solution strains
        a tracking edge (a false loop)."""
        locked = self.locks.locked()
        edges = self.loops.edges(kf, self.keyframes, locked)
        if not edges:
            return
        before = self.graph.snapshot()
        for old, T in edges:
            self.graph.add_edge(kf, old, T, uncertain=True, along_surface=locked)
        self._optimise()
        if self.graph.strained(self.keyframes, locked):
            self.graph.restore(before, self.keyframes)
            self._follow_map()
        else:
            self.closed += len(edges)

    def _optimise(self) -> None:
        if self.locks.locked():
            self.graph.optimise_positions(self.keyframes, self.locks.floor_axes())
        else:
            self.graph.optimise(self.keyframes)
        self._follow_map()

    def _follow_map(self) -> None:
        """The prediction follows the corrected map (frame poses are kept relative to their keyframe)."""
        if self.frames:
            _, _, kid, T = self.frames[-1]
            self.prior.follow(self.keyframes[kid].pose @ T)

    # ---- messages -----------------------------------------------------------------------
    def _pose_msg(self, hdr, T_map_optical: np.ndarray):
        return pose_stamped(header(hdr.stamp, "map"), self.camera.mount @ T_map_optical)

    def _pose_out(self, hdr, pose, state, keyframe, kf, inliers, rmse) -> list[Output]:
        return [Output(SLAM_POSE, self._pose_msg(hdr, pose)),
                Output(SLAM_STATE, tracking_state(hdr, state, keyframe, kf.id, inliers, rmse))]

    def _map_out(self, hdr, log_time=None) -> list[Output]:
        """The ORB points of every keyframe in the map frame (the sparse map)."""
        pts = [(self.camera.mount @ k.pose)[:3, :3] @ k.points.T + (self.camera.mount @ k.pose)[:3, 3:]
               for k in self.keyframes]
        return [Output(SLAM_MAP_POINTS, point_cloud(header(hdr.stamp, "map"), np.concatenate(pts, 1).T), log_time)]
