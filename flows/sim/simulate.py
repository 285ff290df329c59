"""`matlens simulate`: a D435-like session of a synthetic room, with full ground truth.

The session has the channels of a real realsense-ros 4.x recording (colour, aligned depth,
camera info, the static mounting transform) plus ground truth: the camera pose per frame,
2D boxes of every visible object with class, material and visible fraction, a per-frame
instance-id image, the 3D objects, and the material of every surface voxel. Same seed, same
message bytes.

The rover drives an elliptical corridor left free around the middle of the room, facing
along its path, with speed limited by 1.0 m/s and the turn rate by 0.5 rad/s. When the
session is long enough it drives the whole loop and ends where it started; a shorter
session drives part of the loop and backs up to the start, so SLAM can close a loop either way.

`--motion handheld` is a person walking the same corridor with the camera in hand instead
(TUM RGB-D's fr1 sequences are the model): 1.4 m up, looking around and down at the room
with all six degrees of freedom, rotation rates up to about 1 rad/s, a walking bob, and the
colour blurred by the motion during its exposure. There is no rover mount: /tf_static holds
only camera_link -> optical, so SLAM sees a free-moving camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy import ndimage

from matlens.schemas import REGISTRY, messages
from matlens.schemas.messages import matrix_to_quat
from matlens.schemas.rosviz import tf_message, transform
from matlens.schemas.topics import MATERIAL_COLORS, MATERIALS, OTHER

from matlens.flows.errors import SourceError
from matlens.flows.sources import check_transport
from matlens.stages.images import JPEG_QUALITY, camera_images
from matlens.flows.log.writer import LogWriter
from matlens.flows.pipeline.parallel import ordered_map
from matlens.flows.progress import Progress
from matlens.flows.log.session import SESSION_FILE, writes_session
from matlens.flows.sim.render import RENDERER_VERSION, Camera, Renderer, part_mesh, structure_meshes
from matlens.flows.sim.room import ROOMS, Room, build_room
from matlens.schemas.topics import (COLOR_INFO, DEPTH_INFO, GT_BOXES, GT_INSTANCES, GT_OBJECTS, GT_POSE,
                                    GT_VOXELS, OPTICAL, QOS_LATCHED, TF, TF_STATIC, BASE_LINK_GT, WORLD_FRAME)

MAX_SPEED, MAX_TURN = 1.0, 0.5           # rover limits (thesis table 4.1)
DRIVE_SPEED, DRIVE_TURN = 0.9, 0.42       # what the simulated driver stays under
WALK_SPEED, WALK_TURN = 0.5, 0.5          # a person carrying the camera along the corridor
HAND_HEIGHT, HAND_PITCH = 1.4, 0.25       # held 1.4 m up, looking 14 degrees down on average
EXPOSURE_S = 0.012                        # colour exposure of a handheld frame (indoor auto-exposure)
MOTIONS = ("rover", "handheld")
CAMERA_HEIGHT, CAMERA_PITCH = 0.38, math.radians(4.0)  # mounting: 0.38 m up, tilted 4 degrees up
START_TIME_NS = 1_767_225_600 * 10**9     # 2026-01-01 00:00:00 UTC

CLASSES = list(MATERIALS)
# link -> optical: optical z forward = link x, optical x right = link -y, optical y down = link -z
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class Drive:
    """The rover's base poses over time and the camera poses that follow from the mount."""

    times: np.ndarray        # seconds from the start
    xy: np.ndarray           # N x 2
    heading: np.ndarray      # N
    speed: np.ndarray        # N, m/s (negative when backing up)
    turn_rate: np.ndarray    # N, rad/s
    T_world_base: np.ndarray  # N x 4 x 4
    T_base_optical: np.ndarray  # 4 x 4
    loop: bool

    @property
    def T_world_optical(self) -> np.ndarray:
        return self.T_world_base @ self.T_base_optical


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def mount() -> np.ndarray:
    """base_link -> camera_color_optical_frame: 12 cm forward, 0.38 m up, pitched up 4 degrees."""
    T = np.eye(4)
    T[:3, :3] = _rot("y", -CAMERA_PITCH) @ R_LINK_OPTICAL
    T[:3, 3] = (0.12, 0.0, CAMERA_HEIGHT)
    return T


def _corridor(room: Room, frames: int, fps: float, rng: np.random.Generator, speed_cap: float, turn_cap: float):
    """Times, positions, headings, speed and turn rate along the room's corridor: the whole
    loop when there is time for it at the caps, else out along it and back."""
    a, b = room.corridor
    phi = np.linspace(0, 2 * math.pi, 4001)
    start, sense = rng.uniform(0, 2 * math.pi), (1 if rng.uniform() < 0.5 else -1)
    phi = start + sense * phi
    pts = np.stack([a * np.cos(phi), b * np.sin(phi)], 1)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    curvature = a * b / (a**2 * np.sin(phi) ** 2 + b**2 * np.cos(phi) ** 2) ** 1.5
    v_limit = np.minimum(speed_cap, turn_cap / curvature)
    ds_over_v = np.concatenate([[0.0], seg / v_limit[1:]])
    t_fastest = np.cumsum(ds_over_v)  # time along the loop at the limit profile
    duration = max(frames - 1, 1) / fps
    times = np.arange(frames) / fps
    loop = t_fastest[-1] <= duration
    if loop:  # slow the limit profile down uniformly so the loop takes the whole session
        s_t = np.interp(times, t_fastest * duration / t_fastest[-1], s)
    else:  # out along the loop and back: s = s_max (1 - cos(2 pi t / T)) / 2
        v_peak = min(speed_cap, turn_cap / curvature.max())
        s_max = v_peak * duration / math.pi
        s_t = s_max * (1 - np.cos(2 * math.pi * times / duration)) / 2
    xy = np.stack([np.interp(s_t, s, pts[:, 0]), np.interp(s_t, s, pts[:, 1])], 1)
    tangent = np.stack([np.interp(s_t, s, np.gradient(pts[:, 0], s)), np.interp(s_t, s, np.gradient(pts[:, 1], s))], 1)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    speed = np.gradient(s_t, times) if frames > 1 else np.zeros(1)
    turn = np.gradient(heading, times) if frames > 1 else np.zeros(1)
    return times, xy, heading, speed, turn, bool(loop)


def drive(room: Room, frames: int, fps: float, seed: int) -> Drive:
    rng = np.random.default_rng([seed, 5])
    times, xy, heading, speed, turn, loop = _corridor(room, frames, fps, rng, DRIVE_SPEED, DRIVE_TURN)
    # small roll/pitch jitter and height bumps from the floor, smooth in time
    freqs = rng.uniform(0.5, 3.0, (3, 4))
    phases = rng.uniform(0, 2 * math.pi, (3, 4))
    jitter = (np.sin(2 * math.pi * freqs[:, None, :] * times[None, :, None] + phases[:, None, :])).sum(-1) / 4
    T = np.zeros((frames, 4, 4))
    for i in range(frames):
        R = _rot("z", heading[i]) @ _rot("y", 0.012 * jitter[0, i]) @ _rot("x", 0.01 * jitter[1, i])
        T[i, :3, :3] = R
        T[i, :3, 3] = (xy[i, 0], xy[i, 1], 0.003 * jitter[2, i])
        T[i, 3, 3] = 1.0
    return Drive(times, xy, heading, speed, turn, T, mount(), loop)


def walk(room: Room, frames: int, fps: float, seed: int) -> Drive:
    """A camera carried along the corridor: the "base" is the camera_link itself (no mount).

    The person looks half-way between the path ahead and the middle of the room (where the
    tables and chairs stand, the far walls behind them); yaw, pitch and roll add sums of slow
    sines (looking around, down at tables, tilting the hand) whose amplitudes and frequencies
    put the peak rotation rate near 1 rad/s, like TUM's fr1 sequences."""
    rng = np.random.default_rng([seed, 6])
    times, xy, heading, speed, _, loop = _corridor(room, frames, fps, rng, WALK_SPEED, WALK_TURN)
    to_centre = np.arctan2(-xy[:, 1], -xy[:, 0])
    inward = 0.5 * np.angle(np.exp(1j * (to_centre - heading)))
    amp = np.array([[0.30, 0.12], [0.13, 0.05], [0.07, 0.03]])  # yaw, pitch, roll (rad) x two sines each
    freq = rng.uniform([[0.20, 0.60], [0.15, 0.70], [0.25, 0.90]], [[0.30, 0.80], [0.25, 1.00], [0.35, 1.20]])
    phase = rng.uniform(0, 2 * math.pi, (3, 2))
    wave = (amp[:, None, :] * np.sin(2 * math.pi * freq[:, None, :] * times[None, :, None] + phase[:, None, :])).sum(-1)
    wave[0] += inward
    bob = 0.02 * np.sin(2 * math.pi * 1.8 * times + phase[0, 0])  # steps
    T = np.zeros((frames, 4, 4))
    for i in range(frames):
        R_link = _rot("z", heading[i] + wave[0, i]) @ _rot("y", HAND_PITCH + wave[1, i]) @ _rot("x", wave[2, i])
        T[i, :3, :3] = R_link
        T[i, :3, 3] = (xy[i, 0], xy[i, 1], HAND_HEIGHT + bob[i])
        T[i, 3, 3] = 1.0
    optical = np.eye(4)
    optical[:3, :3] = R_LINK_OPTICAL
    turn = _rotation_rates(T, times)
    return Drive(times, xy, heading, speed, turn, T, optical, loop)


def _rotation_rates(T: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Angle rotated per second between consecutive poses (rad/s), the first repeated."""
    if len(T) < 2:
        return np.zeros(len(T))
    rel = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    angle = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    rate = angle / np.diff(times)
    return np.concatenate([rate[:1], rate])


def motion_blur(rgb: np.ndarray, shift: tuple[float, float]) -> np.ndarray:
    """The colour image averaged along the pixel shift the camera made during its exposure
    (one shift for the whole image: the motion of the image centre)."""
    dx, dy = shift
    n = int(round(max(abs(dx), abs(dy)))) + 1
    if n <= 1:
        return rgb
    pad = n
    padded = np.pad(rgb.astype(np.float32), ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    h, w = rgb.shape[:2]
    acc = np.zeros((h, w, 3), np.float32)
    for k in np.linspace(-0.5, 0.5, n):
        ox, oy = int(round(k * dx)), int(round(k * dy))
        acc += padded[pad + oy:pad + oy + h, pad + ox:pad + ox + w]
    return (acc / n + 0.5).astype(np.uint8)


# ---- messages ---------------------------------------------------------------------------

def _one_hot(material: str) -> np.ndarray:
    p = np.zeros(len(CLASSES), np.float32)
    if material in CLASSES:
        p[CLASSES.index(material)] = 1.0
    return p


def ground_truth_objects(room: Room, header):
    objs = []
    for o in room.objects:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = o.rotation, o.centre
        bbox = REGISTRY.new("vision_msgs/msg/BoundingBox3D", center=messages.pose(T),
                            size=REGISTRY.new("geometry_msgs/msg/Vector3", x=o.size[0], y=o.size[1], z=o.size[2]))
        c = o.centre
        objs.append(REGISTRY.new("matlens_msgs/msg/Object3D", id=o.id, class_id=o.cls, bbox=bbox,
                                 centroid=REGISTRY.new("geometry_msgs/msg/Point", x=c[0], y=c[1], z=c[2]),
                                 probabilities=_one_hot(o.material), material=o.material, observations=0))
    return REGISTRY.new("matlens_msgs/msg/ObjectArray", header=header, classes=CLASSES, objects=objs)


def ground_truth_voxels(room: Room, voxel_size: float, header):
    """Every surface voxel of the room: objects with their material, walls and floor unlabelled."""
    labels: dict[tuple, tuple[int, int]] = {}
    names = CLASSES + [OTHER]
    meshes = [(0, m) for _, m in structure_meshes(room)]
    meshes += [(o.id, part_mesh(o, p)) for o in room.objects for p in o.parts]
    rng = np.random.default_rng(7)
    for oid, mesh in meshes:
        pts = _sample_surface(mesh, spacing=voxel_size / 3, rng=rng)
        keys = np.unique(np.floor(pts / voxel_size).astype(np.int32), axis=0)
        obj = next((o for o in room.objects if o.id == oid), None)
        label = names.index(obj.material) if obj is not None else 255
        for k in map(tuple, keys):
            if k not in labels or (labels[k][1] == 0 and oid != 0):  # objects win over walls
                labels[k] = (label, oid)
    ijk = np.array(sorted(labels), dtype=np.int32).reshape(-1, 3)
    lab = np.array([labels[tuple(k)][0] for k in ijk], np.uint8)
    oids = np.array([labels[tuple(k)][1] for k in ijk], np.uint32)
    grey = np.array([128, 128, 128], np.uint8)
    rgb = np.array([MATERIAL_COLORS[names[v]] if v != 255 else grey for v in lab], np.uint8).reshape(-1, 3)
    return REGISTRY.new("matlens_msgs/msg/VoxelLabels", header=header, voxel_size=voxel_size, classes=names,
                        ijk=ijk.reshape(-1), labels=lab, segments=oids, objects=oids, rgb=rgb.reshape(-1), final=True)


def _sample_surface(mesh, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Points spread uniformly over a mesh's triangles, about one per spacing^2 of area."""
    v, tri = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    n = int(min(2_000_000, max(200, area.sum() / spacing**2)))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.uniform(size=(2, n, 1))
    s1 = np.sqrt(r1)
    return (1 - s1) * a[pick] + s1 * (1 - r2) * b[pick] + s1 * r2 * c[pick]


def boxes_of(instances: np.ndarray, room: Room, renderer: Renderer, T_world_cam: np.ndarray, header):
    """Ground-truth 2D boxes: the extent of each object's instance pixels, with visible fraction."""
    counts = np.bincount(instances.reshape(-1), minlength=len(room.objects) + 1)
    slices = ndimage.find_objects(instances)
    boxes = []
    for obj in room.objects:
        if obj.id > len(slices) or slices[obj.id - 1] is None:
            continue
        sy, sx = slices[obj.id - 1]
        full = renderer.unoccluded_pixels(obj, T_world_cam)
        visible = float(min(1.0, counts[obj.id] / full)) if full > 0 else 1.0
        bbox = REGISTRY.new("vision_msgs/msg/BoundingBox2D",
                            center=REGISTRY.new("vision_msgs/msg/Pose2D", position=REGISTRY.new(
                                "vision_msgs/msg/Point2D", x=(sx.start + sx.stop) / 2, y=(sy.start + sy.stop) / 2)),
                            size_x=float(sx.stop - sx.start), size_y=float(sy.stop - sy.start))
        boxes.append(REGISTRY.new("matlens_msgs/msg/LabeledBox2D", id=str(obj.id), class_id=obj.cls,
                                  material=obj.material, bbox=bbox, visible_fraction=visible))
    return REGISTRY.new("matlens_msgs/msg/LabeledBox2DArray", header=header, boxes=boxes)


# ---- the job ----------------------------------------------------------------------------

class FrameMaker:
    """Renders frame i of a session into encoded messages: a pure function of (room, seed, i)."""

    def __init__(self, room_name: str, frames: int, seed: int, width: int, height: int, fps: float,
                 motion: str = "rover", transport: str = "raw", jpeg_quality: int = JPEG_QUALITY):
        self.transport, self.jpeg_quality = transport, jpeg_quality
        self.room = build_room(room_name, seed)
        self.camera = Camera.d435(width, height)
        self.renderer = Renderer(self.room, self.camera, seed)
        self.handheld = motion == "handheld"
        self.fps = fps
        self.motion = (walk if self.handheld else drive)(self.room, frames, fps, seed)
        self.poses = self.motion.T_world_optical
        self.times_ns = [START_TIME_NS + int(round(t * 1e9)) for t in self.motion.times]
        self._phase = np.random.default_rng([seed, 11]).uniform(0, 2 * math.pi, 2)

    def exposure(self, i: int) -> float:
        """Auto-exposure drifting slowly, as it does when the rover turns towards brighter walls."""
        t = self.motion.times[i]
        return 1.0 + 0.12 * math.sin(2 * math.pi * t / 7.0 + self._phase[0]) + 0.05 * math.sin(2 * math.pi * t / 2.3 + self._phase[1])

    def make(self, i: int) -> list[tuple[str, str, bytes]]:
        t, pose = self.times_ns[i], self.poses[i]
        frame = self.renderer.render(pose, i, self.exposure(i))
        rgb = motion_blur(frame.rgb, self.blur(i, frame.depth_mm)) if self.handheld else frame.rgb
        hdr = messages.header(t, OPTICAL)
        info = messages.camera_info(hdr, self.camera.width, self.camera.height, self.camera.fx, self.camera.fy, self.camera.cx, self.camera.cy)
        msgs = [*camera_images(hdr, rgb, frame.depth_mm, self.transport, self.jpeg_quality),
                (COLOR_INFO, "sensor_msgs/msg/CameraInfo", info),
                (DEPTH_INFO, "sensor_msgs/msg/CameraInfo", info),
                (GT_POSE, "geometry_msgs/msg/PoseStamped",
                 messages.pose_stamped(messages.header(t, WORLD_FRAME), pose)),
                (TF, "tf2_msgs/msg/TFMessage",  # the ground truth as its own tree (REP 105 names, _gt)
                 tf_message(transform(messages.header(t, WORLD_FRAME), BASE_LINK_GT, self.motion.T_world_base[i]))),
                (GT_INSTANCES, "sensor_msgs/msg/Image", messages.image(hdr, frame.instances, "16UC1")),
                (GT_BOXES, "matlens_msgs/msg/LabeledBox2DArray",
                 boxes_of(frame.instances, self.room, self.renderer, pose, hdr))]
        return [(topic, typ, REGISTRY.encode(typ, msg)) for topic, typ, msg in msgs]

    def blur(self, i: int, depth_mm: np.ndarray) -> tuple[float, float]:
        """Pixels the image centre moved during the exposure, from this pose and its neighbour."""
        n = len(self.poses)
        if n < 2:
            return 0.0, 0.0
        j = i - 1 if i > 0 else 1
        valid = depth_mm[depth_mm > 0]
        z = float(np.median(valid)) / 1000 if valid.size else 2.0
        cam = self.camera
        p = np.array([0.0, 0.0, z, 1.0])  # the scene point at the image centre
        q = np.linalg.inv(self.poses[j]) @ self.poses[i] @ p
        if q[2] <= 0.05:
            return 0.0, 0.0
        du, dv = cam.fx * q[0] / q[2], cam.fy * q[1] / q[2]
        frac = EXPOSURE_S * self.fps * (1 if j < i else -1)  # the exposure's share of a frame interval
        return du * frac, dv * frac


_WORKER: FrameMaker | None = None


def _worker_init(*args) -> None:
    global _WORKER
    _WORKER = FrameMaker(*args)


def _worker_make(i: int):
    return _WORKER.make(i)


def _frames_in_order(args: tuple, frames: int, workers: int, local: FrameMaker) -> Iterator[list]:
    """Frames 0..N-1 in order, rendered here or by `workers` processes."""
    if workers <= 1 or frames < 8:
        return (local.make(i) for i in range(frames))
    return ordered_map(_worker_make, range(frames), workers, _worker_init, args)


LIMITS = {"frames": (1, 100_000), "width": (16, 1920), "height": (16, 1080), "fps": (0.1, 240.0),
          "voxel_size": (0.01, 1.0), "seed": (0, 2**32 - 1)}


def check_limits(**values) -> None:
    """Every number finite and within LIMITS before any allocation; the limits are in the sentence."""
    for name, value in values.items():
        lo, hi = LIMITS[name]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise SourceError(f"--{name.replace('_', '-')} must be within [{lo}, {hi}], not {value!r}.")


def simulate(out: Path, room_name: str = "conference", frames: int = 300, seed: int = 0, width: int = 640,
             height: int = 480, fps: float = 30.0, voxel_size: float = 0.05, workers: int = 2,
             quiet: bool = False, motion: str = "rover", transport: str = "raw",
             jpeg_quality: int = JPEG_QUALITY) -> Path:
    """A session of a room, checked first (nothing is created for a bad request), written under
    the session's lock."""
    if room_name not in ROOMS:
        raise SourceError(f"unknown room {room_name!r}; choose one of {', '.join(ROOMS)}.")
    if motion not in MOTIONS:
        raise SourceError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}.")
    check_limits(frames=frames, width=width, height=height, fps=fps, voxel_size=voxel_size, seed=seed)
    check_transport(transport, jpeg_quality)
    return _simulate(out, room_name, frames, seed, width, height, fps, voxel_size, workers, quiet,
                     motion, transport, jpeg_quality)


@writes_session
def _simulate(out: Path, room_name: str, frames: int, seed: int, width: int, height: int, fps: float,
              voxel_size: float, workers: int, quiet: bool, motion: str, transport: str,
              jpeg_quality: int) -> Path:
    path = Path(out) / SESSION_FILE
    args = (room_name, frames, seed, width, height, fps, motion, transport, jpeg_quality)
    maker = FrameMaker(*args)
    room, t_ns = maker.room, maker.times_ns
    progress = None if quiet else Progress(f"simulate {room_name}", frames)
    with LogWriter(path) as w:
        h0 = messages.header(t_ns[0], "world")
        latched = [(TF_STATIC, "tf2_msgs/msg/TFMessage", _static_tf(t_ns[0], with_base=not maker.handheld)),
                   (GT_OBJECTS, "matlens_msgs/msg/ObjectArray", ground_truth_objects(room, h0)),
                   (GT_VOXELS, "matlens_msgs/msg/VoxelLabels", ground_truth_voxels(room, voxel_size, h0))]
        for topic, msg_type, msg in latched:
            w.channel(topic, msg_type, metadata={"offered_qos_profiles": QOS_LATCHED})
            w.write(topic, msg_type, msg, t_ns[0], t_ns[0])
        for i, frame_msgs in enumerate(_frames_in_order(args, frames, workers, maker)):
            for topic, msg_type, data in frame_msgs:
                w.write(topic, msg_type, data, t_ns[i], t_ns[i])
            if progress:
                progress.update()
        w.add_metadata("matlens.simulation", {"room": room_name, "seed": str(seed), "frames": str(frames),
                                              "width": str(width), "height": str(height), "fps": str(fps),
                                              "transport": transport, "jpeg_quality": str(jpeg_quality),
                                              "loop": str(maker.motion.loop).lower(), "objects": str(len(room.objects)),
                                              "motion": motion, "renderer": RENDERER_VERSION})
    if progress:
        progress.close()
    return path


def _static_tf(t_ns: int, with_base: bool = True):
    """base_link -> camera_link -> camera_color_optical_frame, as realsense-ros publishes the
    latter (a handheld camera has no base_link: camera_link -> optical only)."""
    T = mount()
    link = np.eye(4)
    link[:3, :3], link[:3, 3] = T[:3, :3] @ R_LINK_OPTICAL.T, T[:3, 3]
    link_to_optical = np.eye(4)
    link_to_optical[:3, :3] = R_LINK_OPTICAL
    transforms = []
    chain = [("base_link", "camera_link", link)] if with_base else []
    for parent, child, M in chain + [("camera_link", OPTICAL, link_to_optical)]:
        q = matrix_to_quat(M[:3, :3])
        transforms.append(REGISTRY.new(
            "geometry_msgs/msg/TransformStamped", header=messages.header(t_ns, parent), child_frame_id=child,
            transform=REGISTRY.new("geometry_msgs/msg/Transform",
                                   translation=REGISTRY.new("geometry_msgs/msg/Vector3", x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                                   rotation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))))
    return REGISTRY.new("tf2_msgs/msg/TFMessage", transforms=transforms)
