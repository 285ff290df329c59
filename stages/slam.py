"""slam: RGB-D SLAM (keyframe tracking, loop closure, pose graph) or pose pass-through.

Tracking registers each frame against the current keyframe with open3d's dense RGB-D
odometry (tensor pipeline, multi-scale, point-to-plane by default, every 2nd pixel), seeded
by a constant-velocity prediction (the mean motion of the last five verified frames).
Measured before choosing: ORB + PnP on depth-backed points tracked the simulated rooms badly
(large plain walls: ~65 inliers a frame, 10 cm ATE within 4 s, PnP errors of 2-60 cm on a
wall-and-floor view), while dense point-to-plane kept frame-to-frame errors near 2 mm where
the view has structure, at a fraction of open3d's legacy odometry cost (legacy hybrid at
640 x 480 was ~4x slower). Hybrid (depth + intensity) was no better on the simulated rooms
and is a parameter. ORB is still used where appearance matters: keyframe descriptors for
loop candidates and relocalisation.

- Rover motion model (`motion_model`, auto: on when /tf_static gives the base_link mount, so
  TUM's handheld frames stay free): a wheeled rover's base_link moves only along its own x
  axis, so each tracked pose is moved to take no sideways or vertical step from the previous
  frame (the simulated rover: 0.002 cm sideways, 0.06 cm vertical a frame). The move is the
  least change in the point-to-plane metric of the keyframe's surface (its Gauss-Newton
  Hessian, normals from a box-smoothed vertex map, since quantisation terraces of the D435
  model fake structure), so it goes along the directions the surfaces leave free. Measured
  first: on a wall-and-floor view the dense odometry from two seeds 3 cm apart ends up to
  13 cm apart (a flat valley along the wall; the estimate slid sideways 1-4 cm a frame);
  neither depth smoothing, other scales nor the hybrid term fixed it (hybrid drifted more),
  and a Gaussian constant-velocity prior weighted by that Hessian moved it only halfway,
  while the constraint took a 200-frame kitchen stretch from 14.3 to 1.2 cm ATE and a
  conference stretch from 54 lost frames to none (0.4 cm). Holding base_link level and at
  floor height as well was mixed (60-s loops without loop closure: conference 2.5 vs 2.9 cm,
  kitchen 4.0 vs 6.1, office 10.1 vs 9.0) and made loop closure wreck two of the three (the
  simulated rover rocks by up to 0.75 degrees, so a level map is wrong by that much). Loop
  edges weighted by that Hessian instead of open3d's information matrix were worse still.
- Floor lock (`floor_lock`, rover only): every new keyframe is turned about its camera and
  lifted so that the floor plane it sees (RANSAC near where the first keyframe's floor should
  be, then least squares) lies on the first keyframe's floor. The rover never leaves that
  floor, so this is an absolute measurement of tilt and height at each keyframe, rocking
  included, and their drift stops accumulating. Measured on 60-s loops without loop closure:
  conference 2.90 -> 2.08 cm ATE (its 10 cm of height drift gone).
- Wall lock (`manhattan`, rover only): every new keyframe is turned about the floor normal so
  that its vertical surfaces (smoothed normals, area-weighted, compared as 4 x heading so the
  four wall directions agree) keep the heading of the first walls seen. What drift was left
  was heading, steady (-1.8 degrees a conference loop, a rotation under-estimate of 0.5 %);
  with both locks (and the plane check below) the three 60-s loops went to 0.76 / 1.33 /
  1.78 cm before loop closure (conference, kitchen, office; 2.90 / 6.08 / 8.39 without the
  locks). Fixes beyond 6 degrees / 15 cm (floor) or 4 degrees (walls) are taken for a wrong
  surface and skipped; a room whose walls are not at right angles needs `manhattan = false`.
  A rug or sheet lying on the floor in view is taken in with the floor (the D435 sees the
  floor from 1.2 m out, where its noise is as large as their 1-3 cm) and pulled the fit up to
  4 cm high and 2 degrees off; such a fit shows a step between the halves of the image
  (`_one_plane`) and is refused, the keyframe keeping its tracked pose.
- A pose counts as verified when the odometry converged with at least `min_fitness` of the
  pixels in correspondence, an inlier RMS residual of at most `max_residual`, no more than
  `max_jump` from the prediction, and a motion since the last verified frame within
  `max_speed` / `max_turn`. Anything else marks the frame LOST (no pose published).
  `double_check` also demands that a second seed 5 cm away converges to the same pose
  (a flat cost valley, as in a bare wall-and-floor view, fails it); it is off by default
  because on the simulated rooms it rejects most frames.
- Relocalisation: a lost frame is registered to the two keyframes nearest the pose coasted
  forward from the last verified one (and must land within max_jump x (1 + frames lost / 10)
  of it), then to the keyframes sharing the most ORB matches, seeded by PnP (>= 30 inliers).
  Either way the result must converge within `consistency` from a second seed. The first
  verified frame is RELOCALIZED and becomes a keyframe linked to the one it matched.
- Restart (opt-in, `restart_after` > 0): lost that many frames, the stage starts a new map
  segment at the pose coasted from the last verified frame, joined to the last keyframe by a weak pose-graph
  edge (information 0.01) that a later loop closure overrules. That frame is INITIALIZING
  and gets no pose; the frames after it are verified against the new segment, so they are
  consistent with each other but anchored to the map only as well as the coast was, until
  a loop closure ties the segment back (ORB-SLAM3's multi-map idea, in one graph). Off by
  default: on a simulated kitchen a segment so loosely tied was dragged metres by a loop edge.
- Keyframes: a new one when the camera moved `kf_translation` metres or `kf_rotation`
  degrees from the current one, or the overlap (fitness) dropped below `kf_fitness`. Each
  keyframe keeps its depth-backed ORB points (the sparse map, /matlens/slam/map_points every
  `map_every` keyframes and at the end) and is registered to the keyframe before its
  predecessor too (local refinement: a second edge per node).
- Loop closure: a new keyframe is compared with keyframes at least `loop_gap` keyframes old:
  candidates by ORB descriptor matches (appearance, ratio test, PnP seed) and by the
  estimated pose (within 2 m and 60 degrees, drift allowed for). Proximity candidates are
  seeded at the estimate, 15 cm around it, and finally by global geometric registration
  (FPFH features of the 5-cm keyframe cloud, RANSAC), since after a loop of drift the
  estimate can be a metre off while the dense odometry converges only from ~15 cm. Each
  seed is refined and verified by dense odometry (overlap `loop_fitness`, two-seed
  consistency); verified ones become uncertain edges of an open3d PoseGraph solved by
  global_optimization (Levenberg-Marquardt; the line process may prune an edge, with a
  0.5 m correspondence scale so that a real metre-sized correction is not pruned as an
  outlier). A solution that bends a tracking edge by more than 10 cm or 5 degrees is undone
  with its new loop edges (a true loop spreads the drift thinly along the chain; at 3 cm /
  1.5 degrees the kitchen's one true loop, 6.1 -> 2.8 cm ATE, was refused too). Frame poses
  are kept relative to their keyframe, so the optimised trajectory
  written by `finish()` moves every frame with its keyframe. With both locks on, a loop edge
  must also agree with the estimate within `loop_reach` / `loop_turn` (tilt and heading no
  longer drift, so a larger correction is a slide along a wall), and the graph is solved for
  positions along the floor only (`_optimise_positions`); 60-s loops, before -> after loop
  closure in the same run: conference 0.76 -> 0.68, kitchen 1.33 -> 0.92, office 1.78 -> 0.96
  cm ATE.
- Frames: the map frame is base_link at the first frame (from /tf_static) or the first
  optical frame without it; poses are of camera_color_optical_frame, header.frame_id "map".
- The first frame with enough depth starts the map and is TRACKING (it defines the origin);
  frames before it are INITIALIZING.
- Pass-through republishes the messages of `pose_topic` unchanged on /matlens/slam/pose and
  /matlens/slam/trajectory, with a TRACKING state whose keyframe flags follow the same
  translation/rotation rule.
- Pixel coordinates follow the ROS camera model (pixel centres at integer u, v).
- Known limit: without the rover model (a handheld camera), views of far, plain walls
  (2-5 m, D435 depth noise of centimetres) leave the dense odometry weakly constrained and
  it drifts there by centimetres a second.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from matlens.schemas import REGISTRY

from .base import Frame, Input, Output, Param, Stage, StageError
from .geometry import matrix_to_quat, pose_matrix
from .images import image_array
from matlens.schemas.topics import (COLOR, COLOR_INFO, DEPTH, GT_POSE, SLAM_MAP_POINTS, SLAM_POSE, SLAM_STATE,
                                    SLAM_TRAJECTORY, TF_STATIC, TrackingState)

POSE, STATE, TRAJECTORY, MAP_POINTS = (SLAM_POSE, SLAM_STATE, SLAM_TRAJECTORY,
                                       SLAM_MAP_POINTS)
INITIALIZING, TRACKING, LOST, RELOCALIZED = (TrackingState.INITIALIZING, TrackingState.TRACKING, TrackingState.LOST,
                                          TrackingState.RELOCALIZED)
OPTICAL = "camera_color_optical_frame"

od = o3d.t.pipelines.odometry
reg = o3d.pipelines.registration


def rotation_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))


def blend(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """The pose a fraction w of the way from A to B (on SE(3), rotation and translation separately)."""
    d = np.linalg.inv(A) @ B
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(w * Rotation.from_matrix(d[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = w * d[:3, 3]
    return A @ out


LOOP_SHIFTS = ((0.15, 0, 0), (-0.15, 0, 0), (0, 0, 0.15), (0, 0, -0.15))  # extra loop seeds, keyframe axes


def _shifted(T: np.ndarray, d) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += d
    return out


def mount_from_tf(tf, child: str = OPTICAL, root: str = "base_link") -> np.ndarray | None:
    """root -> child from a TFMessage's chain of transforms, or None when the chain is incomplete."""
    if tf is None:
        return None
    parent_of = {t.child_frame_id.lstrip("/"): t for t in tf.transforms}
    T, frame = np.eye(4), child
    for _ in range(len(parent_of) + 1):
        if frame == root:
            return T
        t = parent_of.get(frame)
        if t is None:
            return None
        T = pose_matrix(t.transform.translation, t.transform.rotation) @ T
        frame = t.header.frame_id.lstrip("/")
    return None


class Keyframe:
    __slots__ = ("descriptors", "fpfh", "frame", "hessian", "id", "image", "points", "pose", "uv")

    def __init__(self, kid, frame, image, pose, points, descriptors, uv):
        self.id, self.frame, self.image, self.pose = kid, frame, image, pose
        self.points, self.descriptors, self.uv = points, descriptors, uv  # ORB: 3D in the keyframe, N x 32, N x 2
        self.fpfh = None  # (cloud, FPFH features) for global registration
        self.hessian = None  # rover: 6 x 6 point-to-plane information of the keyframe's surface (rotation, translation)


class Slam(Stage):
    name = "slam"
    version = "3"
    stateless = False
    params = (
        Param("mode", str, "track", "track: RGB-D SLAM; passthrough: republish poses from pose_topic",
              choices=("track", "passthrough")),
        Param("pose_topic", str, GT_POSE, "PoseStamped topic republished in passthrough mode"),
        Param("rgb_topic", str, COLOR), Param("depth_topic", str, DEPTH), Param("info_topic", str, COLOR_INFO),
        Param("tf_topic", str, TF_STATIC, "static transforms giving the base_link -> optical mount"),
        Param("method", str, "point_to_plane", "dense odometry term",
              choices=("point_to_plane", "hybrid", "intensity")),
        Param("scale", int, 2, "odometry works on every n-th pixel", min=1, max=4),
        Param("depth_max", float, 6.0, "depth beyond this is ignored, metres", min=0.5),
        Param("min_valid", float, 0.1, "share of pixels with depth a frame needs to be tracked", min=0.0, max=1.0),
        Param("min_fitness", float, 0.3, "share of pixels in correspondence for a verified pose", min=0.0, max=1.0),
        Param("max_residual", float, 0.02, "largest inlier RMS residual of a verified pose, metres", min=0.0),
        Param("max_jump", float, 0.1, "largest departure from the constant-velocity prediction, metres", min=0.0),
        Param("max_speed", float, 2.0, "fastest plausible camera motion, m/s (the rover: 1.0)", min=0.0),
        Param("max_turn", float, 180.0, "fastest plausible camera rotation, degrees/s (the rover: 29)", min=0.0),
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
        Param("kf_fitness", float, 0.6, "new keyframe when the overlap with the current one drops below", min=0.0,
              max=1.0),
        Param("loop_closure", bool, True, "detect revisits and optimise the pose graph"),
        Param("loop_gap", int, 15, "loop candidates are at least this many keyframes old", min=2),
        Param("loop_fitness", float, 0.5, "overlap a loop edge needs", min=0.0, max=1.0),
        Param("loop_reach", float, 0.15, "with floor_lock and manhattan: largest correction a loop edge may make, "
              "metres", min=0.0),
        Param("loop_turn", float, 1.5, "with floor_lock and manhattan: largest turn a loop edge may make, degrees",
              min=0.0),
        Param("orb_features", int, 600, "ORB features per keyframe", min=50),
        Param("map_every", int, 10, "publish the map points every n-th keyframe (and at the end)", min=1),
    )

    # ---- declaration --------------------------------------------------------------------
    def inputs(self) -> list[Input]:
        c = self.config
        if c["mode"] == "passthrough":
            return [Input(c["pose_topic"], trigger=True)]
        return [Input(c["rgb_topic"], trigger=True), Input(c["depth_topic"]), Input(c["info_topic"], latched=True),
                Input(c["tf_topic"], required=False, latched=True)]

    def outputs(self) -> dict[str, str]:
        out = {POSE: "geometry_msgs/msg/PoseStamped", STATE: "matlens_msgs/msg/TrackingState",
               TRAJECTORY: "geometry_msgs/msg/PoseStamped"}
        if self.config["mode"] == "track":
            out[MAP_POINTS] = "sensor_msgs/msg/PointCloud2"
        return out

    def setup(self) -> None:
        self.keyframes: list[Keyframe] = []
        self.frames: list[tuple[int, object, int, np.ndarray]] = []  # log time, header, keyframe id, T_kf_frame
        self.passed: list[tuple[int, object]] = []
        self.last_kf_pose = None  # pass-through: the pose of the last keyframe and how many so far
        self.kf_count = -1
        self.graph = reg.PoseGraph()
        self.prev = None        # (T_world_frame, frame index) of the last verified frame
        self.velocity = np.eye(4)
        self.recent: list[np.ndarray] = []  # the last verified poses of consecutive frames
        self.lost = False
        self.index = 0
        self.mount = None
        self.K = None
        self.loops = 0
        self.restarts = 0
        self.floor = None       # (normal, offset) of the floor in the map frame, from the first keyframe
        self.walls = None       # heading of the first walls seen, radians modulo 90 degrees, about the floor normal
        self.floor_fixes = 0
        self.refinements: set[int] = set()  # graph edges of the local refinement (no rover model)
        self.wall_fixes = 0
        self.orb = cv2.ORB_create(nfeatures=self.config["orb_features"], fastThreshold=10)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    # ---- pass-through -------------------------------------------------------------------
    def _passthrough(self, frame: Frame) -> list[Output]:
        msg = frame.messages[self.config["pose_topic"]]
        T = pose_matrix(msg.pose.position, msg.pose.orientation)
        key = self.last_kf_pose is None or self._is_new_keyframe(np.linalg.inv(self.last_kf_pose) @ T, 1.0)
        if key:
            self.last_kf_pose = T
            self.kf_count += 1
        self.passed.append((frame.log_time, msg))
        return [Output(POSE, msg), Output(STATE, self._state(msg.header, TRACKING, key, self.kf_count, 0, 0.0))]

    # ---- tracking -----------------------------------------------------------------------
    def process(self, frame: Frame) -> list[Output]:
        c = self.config
        if c["mode"] == "passthrough":
            return self._passthrough(frame)
        rgb_msg = frame.messages[c["rgb_topic"]]
        header = rgb_msg.header
        if self.K is None:
            self._camera(frame)
        rgb = image_array(rgb_msg)
        depth = image_array(frame.messages[c["depth_topic"]])
        if depth.shape[:2] != rgb.shape[:2]:
            raise StageError(f"slam: depth {depth.shape[1]}x{depth.shape[0]} is not aligned to colour "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        image, valid, pixels = self._rgbd(rgb, depth)
        i = self.index
        self.index += 1
        out: list[Output] = []
        if not self.keyframes:
            if image is None:
                return [Output(STATE, self._state(header, INITIALIZING, False, 0, 0, 0.0))]
            kf = self._add_keyframe(i, image, rgb, depth, np.eye(4), None)
            self._accept(i, frame.log_time, header, kf, np.eye(4), np.eye(4))
            self.last_time = header.stamp.sec + header.stamp.nanosec * 1e-9
            return self._pose_out(header, np.eye(4), TRACKING, True, kf, int(valid * pixels), 0.0) + \
                self._map_out(header)
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        result = None
        if image is not None:
            kf = self.keyframes[-1] if not self.lost else None
            if kf is not None:
                predicted = self.prev[0] @ self.velocity
                guess = np.linalg.inv(kf.pose) @ predicted
                result = self._verified(image, kf, guess, rover=self.rover)
                if result is not None and c["double_check"] and not self._consistent(image, kf, result[1]):
                    result = None
            if result is None:
                coast = self.prev[0] @ np.linalg.matrix_power(self.velocity, i - self.prev[1])
                result = self._relocalise(image, rgb, depth, coast, i - self.prev[1])
            if result is not None and not self._plausible(result[0].pose @ result[1], t):
                result = None
        if result is None and image is not None and c["restart_after"] and i - self.prev[1] > c["restart_after"]:
            return self._restart(i, frame.log_time, header, image, rgb, depth)
        if result is None:
            self.lost = True
            return [Output(STATE, self._state(header, LOST, False, self.keyframes[-1].id, 0, 0.0))]
        kf, T_kf, fitness, rmse = result
        state = RELOCALIZED if self.lost else TRACKING
        pose = kf.pose @ T_kf
        self._accept(i, frame.log_time, header, kf, T_kf, pose)
        self.last_time = t
        key = state == RELOCALIZED or self._is_new_keyframe(T_kf, fitness)  # relocalised: link it into the graph
        self.lost = False
        inliers = int(fitness * valid * pixels)
        if key:
            new = self._add_keyframe(i, image, rgb, depth, pose, (kf, T_kf))
            self.frames[-1] = (frame.log_time, header, new.id, np.eye(4))
            out += self._pose_out(header, new.pose, state, True, new, inliers, rmse)
            if new.id % c["map_every"] == 0:
                out += self._map_out(header)
        else:
            out += self._pose_out(header, pose, state, False, kf, inliers, rmse)
        return out

    def _restart(self, i, log_time, header, image, rgb, depth) -> list[Output]:
        """Start a new map segment at the pose coasted from the last verified frame, tied to the
        last keyframe by a weak edge that loop closure can overrule. The frame itself is
        INITIALIZING (its pose is a guess, so none is published); the frames after it track
        against it as usual."""
        coast = self.prev[0] @ np.linalg.matrix_power(self.velocity, i - self.prev[1])
        last = self.keyframes[-1]
        kf = self._add_keyframe(i, image, rgb, depth, coast, None)
        coast = kf.pose  # (as levelled)
        rel = np.linalg.inv(last.pose) @ coast
        self.graph.edges.append(reg.PoseGraphEdge(kf.id, last.id, rel, np.eye(6) * 1e-2, uncertain=False))
        self.restarts += 1
        self.velocity, self.recent, self.prev, self.lost = np.eye(4), [], None, False
        self._accept(i, log_time, header, kf, np.eye(4), coast)
        self.last_time = header.stamp.sec + header.stamp.nanosec * 1e-9
        return [Output(STATE, self._state(header, INITIALIZING, True, kf.id, 0, 0.0))]

    def _rgbd(self, rgb: np.ndarray, depth: np.ndarray):
        """(the every-`scale`-th-pixel RGB-D image or None with too little depth, the share of
        pixels with depth, the pixel count)."""
        c = self.config
        s = c["scale"]
        small_d = np.ascontiguousarray(depth[::s, ::s])
        valid = float(np.mean((small_d > 0) & (small_d < c["depth_max"] * 1000)))
        if valid < c["min_valid"]:
            return None, valid, small_d.size
        small_c = np.ascontiguousarray(rgb[::s, ::s], dtype=np.float32) / 255.0
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(small_c), o3d.t.geometry.Image(small_d)), valid, \
            small_d.size

    def _camera(self, frame: Frame) -> None:
        c = self.config
        info = frame.messages.get(c["info_topic"])
        if info is None:
            raise StageError(f"slam: no camera info on {c['info_topic']} at or before the first frame "
                             "(set slam.info_topic to the colour camera's CameraInfo)")
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise StageError(f"slam: {c['info_topic']} has no focal length (k = {list(info.k)})")
        self.K = K
        Ks = K.copy()
        Ks[:2] /= c["scale"]
        self.K_small = o3d.core.Tensor(Ks, o3d.core.float64)
        mount = mount_from_tf(frame.messages.get(c["tf_topic"]))
        self.rover = c["motion_model"] == "rover" or (c["motion_model"] == "auto" and mount is not None)
        if mount is None:
            self.warn("no base_link -> camera_color_optical_frame chain in the static transforms; "
                      "the map frame is the first optical frame")
            mount = np.eye(4)
        self.mount = mount

    def _odometry(self, source, target, init: np.ndarray):
        """(T_target_source, fitness, inlier rmse) of dense RGB-D odometry, or None if it fails."""
        c = self.config
        method = {"point_to_plane": od.Method.PointToPlane, "hybrid": od.Method.Hybrid,
                  "intensity": od.Method.Intensity}[c["method"]]
        try:
            r = od.rgbd_odometry_multi_scale(source, target, self.K_small, o3d.core.Tensor(init), 1000.0,
                                             c["depth_max"], [od.OdometryConvergenceCriteria(n) for n in (10, 5, 3)],
                                             method, od.OdometryLossParams(0.07, 0.05, 0.1))
        except RuntimeError:
            return None
        return r.transformation.numpy(), float(r.fitness), float(r.inlier_rmse)

    def _verified(self, image, kf: Keyframe, guess: np.ndarray, min_fitness: float | None = None, check_jump=True,
                  rover=False):
        """(kf, T_kf_frame, fitness, rmse) when the odometry from `guess` passes every check
        (with `rover`, after moving it onto the rover's motion model from the last verified frame)."""
        c = self.config
        r = self._odometry(image, kf.image, guess)
        if r is None:
            return None
        T, fitness, rmse = r
        if rover:
            T = self._on_floor(kf, T, self.prev[0])
        if fitness < (c["min_fitness"] if min_fitness is None else min_fitness) or rmse > c["max_residual"]:
            return None
        if check_jump and np.linalg.norm(T[:3, 3] - guess[:3, 3]) > c["max_jump"]:
            return None
        return kf, T, fitness, rmse

    def _on_floor(self, kf: Keyframe, T: np.ndarray, prev: np.ndarray) -> np.ndarray:
        """T_kf_frame moved onto the rover's motion model (base_link steps along its own x axis
        only, from the previous verified pose `prev`), by the least change in the point-to-plane
        metric of the keyframe's surface: the correction goes along the directions the surfaces
        leave free, which is where the odometry slid (two Gauss-Newton steps, numeric Jacobian)."""
        H = kf.hessian + np.eye(6) * (1e-4 * np.trace(kf.hessian) / 6)
        Hi = np.linalg.inv(H)
        M, Mi = self.mount, np.linalg.inv(self.mount)
        Bp_inv = np.linalg.inv(M @ prev @ Mi)

        def c(T_):  # the step since `prev` in its base_link frame: sideways and up
            return (Bp_inv @ M @ kf.pose @ T_ @ Mi)[1:3, 3]

        for _ in range(2):
            c0 = c(T)
            C = np.empty((len(c0), 6))
            for k in range(6):
                xi = np.zeros(6)
                xi[k] = 1e-6
                C[:, k] = (c(self._exp(xi) @ T) - c0) / 1e-6
            T = self._exp(-Hi @ C.T @ np.linalg.solve(C @ Hi @ C.T, c0)) @ T
        return T

    @staticmethod
    def _exp(xi: np.ndarray) -> np.ndarray:
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
        E[:3, 3] = xi[3:]
        return E

    @staticmethod
    def _information(surface) -> np.ndarray:
        """Point-to-plane Gauss-Newton information sum(J J^T), J = (q x n, n), of a keyframe's
        `_surface` (every 2nd pixel, so each counts twice in each direction)."""
        q, n = surface
        J = np.concatenate([np.cross(q, n), n], 1).astype(np.float64)
        return 4.0 * J.T @ J

    def _surface(self, depth):
        """Points and unit normals (camera frame, every 2nd pixel away from depth edges) of a
        depth image, the normals across 1/20 of the image width of a vertex map box-smoothed over
        as much (D435 quantisation terraces would otherwise fake structure)."""
        c = self.config
        z = depth.as_tensor().numpy()[..., 0].astype(np.float32) / 1000.0
        valid = (z > 0) & (z < c["depth_max"])
        zf = np.where(valid, z, 0).astype(np.float32)
        h, w = z.shape
        b, g = (w // 21) | 1, max(2, w // 40)
        zs = cv2.blur(zf, (b, b)) / np.maximum(cv2.blur(valid.astype(np.float32), (b, b)), 1e-6)
        K = self.K_small.numpy()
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

    def _consistent(self, image, kf: Keyframe, T: np.ndarray) -> bool:
        """Whether the odometry lands on the same pose from a seed 5 cm away: a registration
        whose cost is flat along some direction (a bare wall and floor) does not, and is no proof."""
        seed = T.copy()
        seed[:3, 3] += (0.035, 0.0, 0.035)
        r = self._odometry(image, kf.image, seed)
        return r is not None and np.linalg.norm(r[0][:3, 3] - T[:3, 3]) < self.config["consistency"]

    def _relocalise(self, image, rgb, depth, coast: np.ndarray, gap: int):
        """Register a frame to the keyframes nearest the pose predicted from the last verified one
        and to those sharing the most ORB matches, seeded by that prediction or by PnP; the first
        one that passes the checks, twice from different seeds, wins. Seeded by the prediction, it
        must also stay near it (the prediction's error grows with the frames since the last pose)."""
        reach = self.config["max_jump"] * (1 + gap / 10)
        near = sorted(self.keyframes, key=lambda k: np.linalg.norm(k.pose[:3, 3] - coast[:3, 3]))[:2]
        tried = set()
        for kf in near:
            tried.add(kf.id)
            r = self._verified(image, kf, np.linalg.inv(kf.pose) @ coast, check_jump=False)
            if r is not None and np.linalg.norm((kf.pose @ r[1])[:3, 3] - coast[:3, 3]) <= reach \
                    and self._consistent(image, kf, r[1]):
                return r
        uv, des, pts = self._orb(rgb, depth)
        for kf, seed in self._appearance(uv, des, pts, exclude=tried, limit=2):
            r = self._verified(image, kf, seed, check_jump=False)
            if r is not None and self._consistent(image, kf, r[1]):
                return r
        return None

    def _plausible(self, pose: np.ndarray, t: float) -> bool:
        """Whether the motion since the last verified frame is within what the camera can do."""
        c = self.config
        dt = max(t - self.last_time, 1e-3)
        rel = np.linalg.inv(self.prev[0]) @ pose
        return (np.linalg.norm(rel[:3, 3]) <= c["max_speed"] * dt + 0.01
                and rotation_deg(rel[:3, :3]) <= c["max_turn"] * dt + 1.0)

    def _is_new_keyframe(self, T_kf: np.ndarray, fitness: float) -> bool:
        c = self.config
        return (np.linalg.norm(T_kf[:3, 3]) > c["kf_translation"] or rotation_deg(T_kf[:3, :3]) > c["kf_rotation"]
                or fitness < c["kf_fitness"])

    def _accept(self, i, log_time, header, kf, T_kf, pose) -> None:
        """Record a verified pose; the velocity is the mean motion per frame over the last few
        consecutive verified frames (one noisy pose must not steer the prediction)."""
        if self.prev is None or self.prev[1] != i - 1:
            self.recent = []
        self.recent = (self.recent + [pose])[-6:]
        n = len(self.recent) - 1
        self.velocity = blend(np.eye(4), np.linalg.inv(self.recent[0]) @ pose, 1 / n) if n else np.eye(4)
        self.prev = (pose, i)
        self.frames.append((log_time, header, kf.id, T_kf))

    # ---- keyframes, map and loops -------------------------------------------------------
    def _orb(self, rgb, depth):
        """Depth-backed ORB features: pixels (N x 2), descriptors (N x 32), camera points (N x 3)."""
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        kps, des = self.orb.detectAndCompute(grey, None)
        if des is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros((0, 3))
        uv = np.array([k.pt for k in kps], np.float32)
        h, w = depth.shape
        z = depth[np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1),
                  np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)] / 1000.0
        ok = (z > 0.1) & (z < self.config["depth_max"])
        K = self.K
        uv, des, z = uv[ok], des[ok], z[ok]
        pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
        return uv, des, pts

    def _add_keyframe(self, i, image, rgb, depth, pose, parent) -> Keyframe:
        surface = self._surface(image.depth) if self.rover else None  # for the motion model and the wall lock
        if self.rover and self.config["floor_lock"]:
            pose = self._level(image, pose, surface)
            if self.prev is not None and self.prev[1] == i:  # the prediction follows the fix
                self.prev, self.recent[-1] = (pose, i), pose
        uv, des, pts = self._orb(rgb, depth)
        kf = Keyframe(len(self.keyframes), i, image, pose, pts, des, uv)
        if surface is not None:
            kf.hessian = self._information(surface)
        self.graph.nodes.append(reg.PoseGraphNode(pose))
        if parent is not None:
            pkf, T = parent  # T: new keyframe -> parent
            T = np.linalg.inv(pkf.pose) @ pose  # (as fixed by the floor)
            self._edge(kf, pkf, T, uncertain=False)
            if pkf.id >= 1:  # local refinement: a second edge, to the parent's predecessor
                older = self.keyframes[pkf.id - 1]
                r = self._verified(image, older, np.linalg.inv(older.pose) @ pose, check_jump=False)
                if r is not None:
                    self._edge(kf, older, r[1], uncertain=False)
                    self.refinements.add(len(self.graph.edges) - 1)
        self.keyframes.append(kf)
        if parent is not None and self.config["loop_closure"]:
            self._close_loops(kf)
        return kf

    def _floor_plane(self, image, pose):
        """(n, d) with n.p + d = 0 of the floor in the camera frame (n towards the camera), or None.

        Searched within 25 cm of where it should be: the first keyframe's floor moved into this
        view, or for the first keyframe the lowest well-populated height along the mount's up
        axis. A RANSAC plane (normal within 8 degrees of the expected one, a fixed seed) is
        refined by least squares on the points within 1.5 cm; too few or too scattered points, or
        a fit that is not one plane (`_one_plane`), are refused."""
        z = image.depth.as_tensor().numpy()[::2, ::2, 0].astype(np.float32) / 1000.0
        K = self.K_small.numpy()
        v, u = np.nonzero((z > 0.3) & (z < 4.0))
        zz = z[v, u]
        P = np.stack([(2 * u - K[0, 2]) / K[0, 0] * zz, (2 * v - K[1, 2]) / K[1, 1] * zz, zz], 1)
        if len(P) < 1000:
            return None
        if self.floor is None:
            up = np.linalg.inv(self.mount)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # base_link up, in this camera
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
        rng = np.random.default_rng(len(self.keyframes))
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
        if np.std(on @ n + d) >= 0.01 or not self._one_plane(on @ n + d, on[:, 2], cols[inlier]):
            return None
        return n, d

    @staticmethod
    def _one_plane(residual, depth, column) -> bool:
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

    def _level(self, image, pose: np.ndarray, surface) -> np.ndarray:
        """A new keyframe's pose under the floor lock and (`manhattan`) the wall lock."""
        pose = self._hold_floor(image, pose)
        return self._square(surface, pose) if self.config["manhattan"] and self.floor is not None else pose

    def _hold_floor(self, image, pose: np.ndarray) -> np.ndarray:
        """The keyframe pose turned and lifted so that the floor it sees lies on the first
        keyframe's floor plane: the rover stays on one floor, so tilt and height drift are
        removed at every keyframe while x, y and heading stay the odometry's. A fix of more
        than 6 degrees or 15 cm is taken for a wrong plane and skipped."""
        plane = self._floor_plane(image, pose)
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

    def _floor_axes(self) -> np.ndarray:
        """3 x 2: two orthonormal axes of the floor plane (map frame)."""
        n0 = self.floor[0]
        e1 = np.cross(n0, [0.0, 1.0, 0.0] if abs(n0[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(n0, e1)], 1)

    def _wall_heading(self, surface, pose):
        """The dominant heading of the vertical surfaces a keyframe sees, modulo 90 degrees
        (radians, about the floor normal, in the map frame), or None with too few of them.
        Headings are compared as 4 x angle, so all four wall directions of a room agree."""
        q, n = surface
        n = n @ pose[:3, :3].T
        vertical = np.abs(n @ self.floor[0]) < 0.05
        if vertical.sum() < 500:
            return None
        along = n[vertical] @ self._floor_axes()
        quad = 4 * np.arctan2(along[:, 1], along[:, 0])
        weight = q[vertical, 2] ** 2  # the area a sample stands for
        bins = np.histogram(np.mod(quad, 2 * np.pi), bins=180, range=(0, 2 * np.pi), weights=weight)[0]
        peak = (np.argmax(bins) + 0.5) * 2 * np.pi / 180
        near = np.abs(np.angle(np.exp(1j * (quad - peak)))) < math.radians(6)  # +-1.5 degrees of heading
        if near.sum() < 500:
            return None
        return float(np.angle(np.sum(weight[near] * np.exp(1j * quad[near])))) / 4

    def _square(self, surface, pose: np.ndarray) -> np.ndarray:
        """The keyframe pose turned about the floor normal (at the camera) so that the walls it
        sees keep the heading of the first walls seen; a turn of more than 4 degrees is taken for
        surfaces that are not the room's walls and skipped."""
        heading = self._wall_heading(surface, pose)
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

    def _edge(self, src: Keyframe, dst: Keyframe, T_dst_src: np.ndarray, uncertain: bool) -> None:
        info = od.compute_odometry_information_matrix(src.image.depth, dst.image.depth, self.K_small,
                                                      o3d.core.Tensor(T_dst_src), 0.07, 1000.0,
                                                      self.config["depth_max"]).numpy()
        self.graph.edges.append(reg.PoseGraphEdge(src.id, dst.id, T_dst_src, info, uncertain=uncertain))

    def _appearance(self, uv, des, pts, exclude=(), limit=3, candidates=None):
        """Keyframes sharing the most ORB matches with a frame, each with a PnP seed T_kf_frame."""
        if len(des) < 10:
            return []
        scored = []
        for kf in (candidates if candidates is not None else self.keyframes):
            if kf.id in exclude or len(kf.descriptors) < 10:
                continue
            pairs = self.matcher.knnMatch(kf.descriptors, des, k=2)
            good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
            if len(good) >= 15:
                scored.append((len(good), kf.id, kf, good))
        scored.sort(key=lambda x: -x[0])
        out = []
        for _, _, kf, good in scored[:limit]:
            P = np.array([pts[g.trainIdx] for g in good], np.float64)     # frame points
            x = np.array([kf.uv[g.queryIdx] for g in good], np.float64)   # keyframe pixels
            ok, rvec, tvec, inl = cv2.solvePnPRansac(P, x, self.K, None, iterationsCount=200, reprojectionError=3.0,
                                                     confidence=0.99)
            if not ok or inl is None or len(inl) < 30:
                continue
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec[:, 0]
            out.append((kf, T))  # maps frame points into the keyframe: T_kf_frame
        return out

    def _close_loops(self, kf: Keyframe) -> None:
        c = self.config
        old = [k for k in self.keyframes if kf.id - k.id >= c["loop_gap"]]
        if not old:
            return
        seeds = {k.id: (k, [s]) for k, s in self._appearance(kf.uv, kf.descriptors, kf.points, candidates=old)}
        for k in old:  # revisits the estimated pose points at (drift allowed for): seeded there,
            rel = np.linalg.inv(k.pose) @ kf.pose  # around it, and by global geometric registration
            if k.id not in seeds and np.linalg.norm(rel[:3, 3]) < 2.0 and rotation_deg(rel[:3, :3]) < 60:
                seeds[k.id] = (k, [rel] + [_shifted(rel, d) for d in LOOP_SHIFTS] + [lambda k=k: self._global(kf, k)])
        best = sorted(seeds.values(), key=lambda ks: np.linalg.norm((np.linalg.inv(ks[0].pose) @ kf.pose)[:3, 3]))
        before = reg.PoseGraph(self.graph)
        added = 0
        for k, tries in best[:4]:
            for seed in tries:
                seed = seed() if callable(seed) else seed
                if seed is None:
                    continue
                r = self._verified(kf.image, k, seed, min_fitness=c["loop_fitness"], check_jump=False)
                if r is not None and self._within_drift(k, kf, r[1]) and self._consistent(kf.image, k, r[1]):
                    self._edge(kf, k, r[1], uncertain=True)
                    added += 1
                    break
        if added:
            self._optimise()
            if self._strained():  # a false loop: undo it
                self.graph = before
                for k, node in zip(self.keyframes, self.graph.nodes):
                    k.pose = np.asarray(node.pose).copy()
                self._follow_map()
            else:
                self.loops += added

    def _within_drift(self, old: Keyframe, new: Keyframe, T_old_new: np.ndarray) -> bool:
        """Whether a loop edge agrees with the current estimate as well as the drift allows. With
        the floor and wall locks tilt and heading do not drift, so an edge that turns by more than
        `loop_turn` or moves by more than `loop_reach` is a registration that slid along a plain
        wall (seen: 0.4-2.7 m off, under 1 degree of turn)."""
        c = self.config
        if not self._locked():
            return True
        d = np.linalg.inv(np.linalg.inv(old.pose) @ new.pose) @ T_old_new
        return np.linalg.norm(d[:3, 3]) <= c["loop_reach"] and rotation_deg(d[:3, :3]) <= c["loop_turn"]

    def _strained(self) -> bool:
        """Whether the optimised graph bends a tracking edge by more than 10 cm or 5 degrees: a
        true loop spreads the drift thinly over the chain, a false one tears it somewhere."""
        for index, e in enumerate(self.graph.edges):
            if e.uncertain or np.trace(np.asarray(e.information)) < 1.0:  # loops, and a restart's weak tie
                continue
            if index in self.refinements and self._locked():  # not part of the position solve
                continue
            d = np.linalg.inv(np.asarray(e.transformation)) @ np.linalg.inv(
                self.keyframes[e.target_node_id].pose) @ self.keyframes[e.source_node_id].pose
            if np.linalg.norm(d[:3, 3]) > 0.1 or rotation_deg(d[:3, :3]) > 5.0:
                return True
        return False

    def _features(self, kf: Keyframe):
        """The keyframe's cloud, 5 cm voxels, with FPFH features (computed once, when first needed)."""
        if kf.fpfh is None:
            pcd = o3d.t.geometry.PointCloud.create_from_depth_image(kf.image.depth, self.K_small, depth_scale=1000.0,
                                                                    depth_max=self.config["depth_max"], stride=2)
            pcd = pcd.to_legacy().voxel_down_sample(0.05)
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.12, max_nn=30))
            kf.fpfh = (pcd, reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=100)))
        return kf.fpfh

    def _global(self, src: Keyframe, dst: Keyframe):
        """T_dst_src by RANSAC over FPFH matches (no prior), or None: a seed that survives any drift."""
        (ps, fs), (pd, fd) = self._features(src), self._features(dst)
        if len(ps.points) < 100 or len(pd.points) < 100:
            return None
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            r = reg.registration_ransac_based_on_feature_matching(
                ps, pd, fs, fd, True, 0.08, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(0.08)],
                reg.RANSACConvergenceCriteria(20000, 0.999))
        return r.transformation.copy() if r.fitness > 0.3 else None

    def _locked(self) -> bool:
        """Whether tilt, height and heading are held absolutely (floor and wall locks)."""
        return self.rover and self.floor is not None and self.walls is not None \
            and self.config["floor_lock"] and self.config["manhattan"]

    def _optimise(self) -> None:
        if self._locked():
            self._optimise_positions()
            return
        option = reg.GlobalOptimizationOption(max_correspondence_distance=0.5, edge_prune_threshold=0.25,
                                              preference_loop_closure=2.0, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(self.graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        for k, node in zip(self.keyframes, self.graph.nodes):
            k.pose = np.asarray(node.pose).copy()
        self._follow_map()

    def _optimise_positions(self) -> None:
        """The pose graph solved for keyframe positions along the floor only, by weighted linear
        least squares: with the locks, orientations and heights are measured absolutely at every
        keyframe, so what a loop leaves to correct is translation drift in the floor plane. Each
        edge says p_src - p_dst = R_dst t_edge, weighted by the translation block of its
        information matrix (so a correction goes where the surfaces left the odometry free);
        keyframe 0 is held. The local-refinement edges are left out: they are raw odometry,
        without the rover model, and slide along plain walls. With them, loop edges accurate to
        3 mm made a 60-s conference loop worse, in open3d's SE(3) solve (1.4 -> 3.4 cm ATE) and
        in this one (1.1 -> 3.1 cm)."""
        E = self._floor_axes()
        n = len(self.keyframes)
        H, g = np.zeros((2 * n, 2 * n)), np.zeros(2 * n)
        for index, e in enumerate(self.graph.edges):
            if index in self.refinements:  # raw odometry: slides where the chain's rover model did not
                continue
            a, b = e.source_node_id, e.target_node_id
            R = self.keyframes[b].pose[:3, :3]
            info = np.asarray(e.information)[3:, 3:]
            W = E.T @ R @ (info + np.eye(3) * 1e-6 * np.trace(info)) @ R.T @ E
            r = E.T @ R @ np.asarray(e.transformation)[:3, 3]
            for i, j, sign in ((a, a, 1), (b, b, 1), (a, b, -1), (b, a, -1)):
                H[2 * i:2 * i + 2, 2 * j:2 * j + 2] += sign * W
            g[2 * a:2 * a + 2] += W @ r
            g[2 * b:2 * b + 2] -= W @ r
        p = np.array([E.T @ k.pose[:3, 3] for k in self.keyframes]).reshape(-1)
        free = slice(2, 2 * n)
        p[free] = np.linalg.solve(H[free, free] + np.eye(2 * n - 2) * 1e-12 * np.trace(H),
                                  g[free] - H[free, :2] @ p[:2])
        for k, node, xy in zip(self.keyframes, self.graph.nodes, p.reshape(-1, 2)):
            k.pose[:3, 3] += E @ (xy - E.T @ k.pose[:3, 3])
            node.pose = k.pose.copy()
        self._follow_map()

    def _follow_map(self) -> None:
        last = self.frames[-1] if self.frames else None
        if last is not None and self.prev is not None:  # the prediction follows the corrected map
            self.prev = (self.keyframes[last[2]].pose @ last[3], self.prev[1])

    # ---- messages -----------------------------------------------------------------------
    def _state(self, header, state, keyframe, kf_id, inliers, residual):
        return REGISTRY.new("matlens_msgs/msg/TrackingState", header=header, state=state, keyframe=bool(keyframe),
                            keyframe_id=int(kf_id), inliers=int(inliers), residual=float(residual))

    def _pose_msg(self, header, T_world_optical):
        T = self.mount @ T_world_optical
        q = matrix_to_quat(T[:3, :3])
        hdr = REGISTRY.new("std_msgs/msg/Header", stamp=header.stamp, frame_id="map")
        pose = REGISTRY.new("geometry_msgs/msg/Pose",
                            position=REGISTRY.new("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                            orientation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
        return REGISTRY.new("geometry_msgs/msg/PoseStamped", header=hdr, pose=pose)

    def _pose_out(self, header, pose, state, keyframe, kf, inliers, rmse) -> list[Output]:
        return [Output(POSE, self._pose_msg(header, pose)),
                Output(STATE, self._state(header, state, keyframe, kf.id, inliers, rmse))]

    def _map_out(self, header, log_time=None) -> list[Output]:
        pts = [(self.mount @ k.pose)[:3, :3] @ k.points.T + (self.mount @ k.pose)[:3, 3:] for k in self.keyframes]
        xyz = np.ascontiguousarray(np.concatenate(pts, 1).T, dtype=np.float32) if pts else np.zeros((0, 3), np.float32)
        fields = [REGISTRY.new("sensor_msgs/msg/PointField", name=n, offset=4 * k, datatype=7, count=1)
                  for k, n in enumerate("xyz")]
        hdr = REGISTRY.new("std_msgs/msg/Header", stamp=header.stamp, frame_id="map")
        cloud = REGISTRY.new("sensor_msgs/msg/PointCloud2", header=hdr, height=1, width=len(xyz), fields=fields,
                             is_bigendian=False, point_step=12, row_step=12 * len(xyz),
                             data=xyz.view(np.uint8).reshape(-1), is_dense=True)
        return [Output(MAP_POINTS, cloud, log_time)]

    def finish(self) -> list[Output]:
        if self.config["mode"] == "passthrough":
            return [Output(TRAJECTORY, msg, t) for t, msg in self.passed]
        if not self.keyframes:
            return []
        if self.loops:
            self._optimise()
        out = [Output(TRAJECTORY, self._pose_msg(header, self.keyframes[kid].pose @ T), t)
               for t, header, kid, T in self.frames]
        t, header = self.frames[-1][:2]
        return out + self._map_out(header, t)
