"""Every topic matlens writes: its type, the part that writes it and the parts that read it.

schemas/README.md shows this table to people; a test keeps the two in step.
"""

from __future__ import annotations

from dataclasses import dataclass

# The ten material classes of the thesis, in network output order, and the label for
# "no class is likely enough". Each has one colour used everywhere (RGB, 0-255).
MATERIALS = ("cloth", "cardboard", "ceramic", "glass", "metal", "paper", "plastic", "rubber", "sponge", "wood")
OTHER = "other"
UNKNOWN = "unknown"  # the object class of a box or map object whose top class is too unsure
MATERIAL_COLORS = {
    "cloth": (214, 39, 40), "cardboard": (196, 156, 98), "ceramic": (227, 119, 194), "glass": (23, 190, 207),
    "metal": (127, 127, 127), "paper": (255, 237, 160), "plastic": (31, 119, 180), "rubber": (50, 50, 50),
    "sponge": (255, 187, 0), "wood": (140, 86, 75), OTHER: (188, 189, 34),
}


# rosbag2's default QoS (reliable, volatile, keep-last) as it writes it into MCAP channel metadata,
# and the latched one of /tf_static (transient local).
QOS_DEFAULT = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)
QOS_LATCHED = QOS_DEFAULT.replace("durability: 2", "durability: 1")


@dataclass(frozen=True)
class Topic:
    name: str
    type: str
    writer: str
    readers: str
    note: str


# Topic names, one constant each: every module uses these, none spells a topic itself.
CAMERA_NS = "/camera/camera"  # realsense-ros 4.x
COLOR = f"{CAMERA_NS}/color/image_raw"
DEPTH = f"{CAMERA_NS}/aligned_depth_to_color/image_raw"
# The same images in image_transport's compressed transports (`--transport compressed`): a
# subtopic of the raw one, named after the plugin (JPEG colour, lossless compressedDepth).
TRANSPORTS = ("raw", "compressed")
COLOR_COMPRESSED = f"{COLOR}/compressed"
DEPTH_COMPRESSED = f"{DEPTH}/compressedDepth"
COLOR_INFO = f"{CAMERA_NS}/color/camera_info"
DEPTH_INFO = f"{CAMERA_NS}/aligned_depth_to_color/camera_info"
TF_STATIC = "/tf_static"
TF = "/tf"
OPTICAL = "camera_color_optical_frame"  # the frame of colour, aligned depth and their camera info
BASE_LINK = "base_link"        # the rover's body (REP 105), the root of the /tf_static mount
MAP_FRAME = "map"              # slam's map: base_link at the first frame
WORLD_FRAME = "world"          # the simulator's (ground truth) frame
BASE_LINK_GT = "base_link_gt"  # the ground-truth body, its own tree under world so both show at once
GT_POSE = "/groundtruth/pose"
GT_BOXES = "/groundtruth/boxes"
GT_INSTANCES = "/groundtruth/instances"
GT_OBJECTS = "/groundtruth/objects"
GT_VOXELS = "/groundtruth/voxels"
EXTERNAL_TRAJECTORY = "/external/trajectory"
DETECTIONS = "/matlens/detections"
CLASSIFIED = "/matlens/detections/classified"
BOX_MATERIALS = "/matlens/materials"
SLAM_POSE = "/matlens/slam/pose"
SLAM_STATE = "/matlens/slam/state"
SLAM_TRAJECTORY = "/matlens/slam/trajectory"
SLAM_MAP_POINTS = "/matlens/slam/map_points"
OBJECTS = "/matlens/objects"
MAP_VOXELS = "/matlens/map/voxels"
MAP_MARKERS = "/matlens/map/markers"
DETECTION_ANNOTATIONS = "/matlens/detections/annotations"


def image_transports(topic: str) -> tuple[str, str, str]:
    """An image topic and its image_transport subtopics: raw, `/compressed`, `/compressedDepth`."""
    return topic, f"{topic}/compressed", f"{topic}/compressedDepth"


def image_topic(topic: str, available) -> str:
    """The topic an image is read from: `topic` itself (raw) when the log has it, else its
    image_transport subtopic that the log has, else `topic`."""
    return next((t for t in image_transports(topic) if t in available), topic)


def camera_topics(transport: str) -> tuple[str, str]:
    """The colour and aligned-depth topics a source writes in an image transport."""
    return (COLOR_COMPRESSED, DEPTH_COMPRESSED) if transport == "compressed" else (COLOR, DEPTH)


def timing_topic(stage_name: str) -> str:
    """The channel on which the runner writes a stage's wall time per frame."""
    return f"/matlens/{stage_name}/timing"


TOPICS = [
    Topic(f"{CAMERA_NS}/color/image_raw", "sensor_msgs/msg/Image", "simulate, record, import",
          "detect, material, slam, map, view", "colour, rgb8"),
    Topic(f"{CAMERA_NS}/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", "simulate, record, import",
          "detect, material, slam, map, view", "depth aligned to colour, 16UC1 millimetres, 0 = no return"),
    Topic(f"{CAMERA_NS}/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
          "simulate, record, import (--transport compressed)", "detect, material, slam, map, view",
          "colour as JPEG, format `rgb8; jpeg compressed bgr8` (compressed_image_transport)"),
    Topic(f"{CAMERA_NS}/aligned_depth_to_color/image_raw/compressedDepth", "sensor_msgs/msg/CompressedImage",
          "simulate, record, import (--transport compressed)", "detect, material, slam, map, view",
          "aligned depth losslessly: 12-byte ConfigHeader + 16-bit PNG, format `16UC1; compressedDepth png`"),
    Topic(f"{CAMERA_NS}/color/camera_info", "sensor_msgs/msg/CameraInfo", "simulate, record, import",
          "slam, map, view", "colour intrinsics (depth shares them once aligned)"),
    Topic(f"{CAMERA_NS}/aligned_depth_to_color/camera_info", "sensor_msgs/msg/CameraInfo", "simulate, record, import",
          "view", "intrinsics of the aligned depth (the colour camera's)"),
    Topic("/tf_static", "tf2_msgs/msg/TFMessage", "simulate, record, import", "slam, map, view",
          "base_link -> camera_link -> camera_color_optical_frame mounting, latched"),
    Topic("/tf", "tf2_msgs/msg/TFMessage", "slam (map -> base_link), simulate (world -> base_link_gt)", "RViz, Foxglove",
          "REP 105 transforms per frame: slam's trajectory and the ground truth, two trees"),
    Topic("/groundtruth/pose", "geometry_msgs/msg/PoseStamped", "simulate, import (TUM)",
          "slam (pass-through), eval, view", "pose of camera_color_optical_frame in the world frame, per frame"),
    Topic("/external/trajectory", "geometry_msgs/msg/PoseStamped", "import-trajectory (runs/<run>/trajectory.mcap)",
          "slam (pass-through), map, eval", "an external SLAM's camera pose per matched frame, frame_id map"),
    Topic("/groundtruth/boxes", "matlens_msgs/msg/LabeledBox2DArray", "simulate", "eval, view",
          "2D box, class and material of every visible object per frame"),
    Topic("/groundtruth/instances", "sensor_msgs/msg/Image", "simulate", "eval",
          "16UC1 object id per pixel (0 = walls, floor, ceiling)"),
    Topic("/groundtruth/objects", "matlens_msgs/msg/ObjectArray", "simulate", "eval, view",
          "3D boxes and materials of every object in the room"),
    Topic("/groundtruth/voxels", "matlens_msgs/msg/VoxelLabels", "simulate", "eval",
          "material label of every occupied voxel of the room"),
    Topic("/matlens/detections", "vision_msgs/msg/Detection2DArray", "detect", "material, map, eval, diff, view",
          "2D boxes with class, score and a per-frame detection id"),
    Topic("/matlens/detections/classified", "vision_msgs/msg/Detection2DArray", "material, oracle", "map, eval, report, view",
          "the detections with their object class: results best first, `unknown` first when unsure"),
    Topic("/matlens/materials", "matlens_msgs/msg/MaterialArray", "material", "map, eval, diff, view",
          "logits, probabilities and label per detection"),
    Topic("/matlens/slam/pose", "geometry_msgs/msg/PoseStamped", "slam", "map, eval, diff, view",
          "camera pose in the map frame, tracked frames only"),
    Topic("/matlens/slam/state", "matlens_msgs/msg/TrackingState", "slam", "eval, view",
          "tracking state, keyframe flag, inliers per frame"),
    Topic("/matlens/slam/trajectory", "geometry_msgs/msg/PoseStamped", "slam", "map, eval, diff, view",
          "the optimised pose of every frame, written at the end with each frame's log time"),
    Topic("/matlens/slam/map_points", "sensor_msgs/msg/PointCloud2", "slam", "view", "sparse map points"),
    Topic("/matlens/objects", "matlens_msgs/msg/ObjectArray", "map", "eval, diff, view",
          "persistent 3D objects with fused materials, at each keyframe"),
    Topic("/matlens/map/voxels", "matlens_msgs/msg/VoxelLabels", "map", "eval, diff, view, export-map",
          "voxel labels: snapshots of the evolving map and the final map"),
    Topic("/matlens/map/markers", "visualization_msgs/msg/MarkerArray", "map", "RViz, Foxglove",
          "each voxel snapshot drawn: DELETEALL, voxels as CUBE_LIST by material, object boxes with text labels"),
    Topic("/matlens/detections/annotations", "foxglove_msgs/msg/ImageAnnotations", "material, oracle", "Foxglove",
          "boxes and `class score material confidence` labels over the colour image"),
    Topic("/matlens/<stage>/timing", "matlens_msgs/msg/StageTiming", "run (every stage)", "view, diff",
          "wall time the stage spent on each frame"),
]


class TrackingState:
    """The values of `matlens_msgs/msg/TrackingState.state`, read from the .msg constants."""

    INITIALIZING: int
    TRACKING: int
    LOST: int
    RELOCALIZED: int


def _tracking_constants() -> None:
    from .registry import REGISTRY

    for name, value in REGISTRY.definition("matlens_msgs/msg/TrackingState").constants.items():
        setattr(TrackingState, name, int(value))


_tracking_constants()
