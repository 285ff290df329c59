"""The RealSense SDK's own bag layout, and depth registered to the colour camera.

librealsense's recorder (realsense-viewer, `rs.recorder`) writes ROS 1 bags with one topic
tree per stream: `/device_0/sensor_<i>/<Stream>_<j>/image/data` (Image), `.../info/camera_info`,
`.../info` (realsense_msgs/StreamInfo: fps, encoding), `.../tf/0` (geometry_msgs/Transform),
and `/device_0/sensor_<i>/option/<Name>/value` (Float32) such as "Depth Units".

Depth in such a bag is NOT aligned to colour. `register_depth` does what `rs.align` does:
every depth pixel's footprint (its corners at +-0.5 px) is back-projected with the depth
intrinsics, moved into the colour camera and projected with the colour intrinsics; the
covered colour pixels take the nearest depth (a z-buffer), and footprints that leave the image
are dropped. Like `rs.align` (and so like realsense-ros' aligned_depth_to_color and
`matlens record`), the value written is the depth camera's z, not the z along the colour axis:
every source then gives the same aligned depth; on a D435, whose cameras are almost
parallel, the two differ by under 1 %. Lens distortion is ignored: the D435 reports zero coefficients for both streams.

Direction of `tf/0`: the transform stored for a stream maps points of the reference stream
(the depth stream, whose own `tf/0` is the identity) into that stream, p_colour = R p_depth + t.
This is what pyrealsense2 reports as depth -> colour extrinsics for the same file, and
tests/test_ingest.py checks it against `rs.align` on the real D435 bag (and that the inverse
transform agrees far worse).
"""

from __future__ import annotations

import re

import numpy as np

from matlens.stages.geometry import pose_matrix

SDK_IMAGE = re.compile(r"^/device_(\d+)/sensor_(\d+)/(Depth|Color)_(\d+)/image/data$")


def sdk_streams(topics: dict[str, str]) -> dict[str, str]:
    """{"depth": prefix, "color": prefix} of the first depth and colour streams of an SDK bag."""
    found = {}
    for topic in sorted(topics):
        m = SDK_IMAGE.match(topic)
        if m:
            found.setdefault(m.group(3).lower(), topic[: -len("/image/data")])
    return found


def sdk_option(topics: dict[str, str], stream_prefix: str, name: str) -> str | None:
    """The `option/<name>/value` topic of the sensor a stream belongs to."""
    sensor = stream_prefix.rsplit("/", 1)[0]
    topic = f"{sensor}/option/{name}/value"
    return topic if topic in topics else None


def transform_matrix(tf) -> np.ndarray:
    """4 x 4 matrix of a geometry_msgs/Transform (rosbags or matlens message)."""
    return pose_matrix(tf.translation, tf.rotation)


def depth_to_colour(tf_depth, tf_colour) -> np.ndarray:
    """p_colour = T p_depth from the two streams' `tf/0` (each maps the reference into its stream)."""
    return transform_matrix(tf_colour) @ np.linalg.inv(transform_matrix(tf_depth))


def register_depth(depth_mm: np.ndarray, k_depth, k_colour, T_colour_depth: np.ndarray,
                   colour_shape: tuple[int, int]) -> np.ndarray:
    """Depth (uint16 mm) seen from the colour camera: H x W of `colour_shape`, 0 where unknown.

    `k_*` are 3 x 3 (or 9-element) intrinsic matrices; `T_colour_depth` maps depth-camera points
    to colour-camera points."""
    kd, kc = np.asarray(k_depth, np.float64).reshape(3, 3), np.asarray(k_colour, np.float64).reshape(3, 3)
    hc, wc = colour_shape
    v, u = np.nonzero(depth_mm)
    z_mm = depth_mm[v, u]
    z = z_mm.astype(np.float64) / 1000.0
    R, t = T_colour_depth[:3, :3], T_colour_depth[:3, 3]
    ends = []
    for offset in (-0.5, 0.5):
        x = (u + offset - kd[0, 2]) / kd[0, 0] * z
        y = (v + offset - kd[1, 2]) / kd[1, 1] * z
        p = R @ np.stack([x, y, z]) + t[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            uc = kc[0, 0] * p[0] / p[2] + kc[0, 2]
            vc = kc[1, 1] * p[1] / p[2] + kc[1, 2]
        ends.append((np.floor(uc + 0.5), np.floor(vc + 0.5), p[2]))
    (x0, y0, z0), (x1, y1, z1) = ends
    keep = (z0 > 0) & (z1 > 0) & (x0 >= 0) & (y0 >= 0) & (x1 < wc) & (y1 < hc) & (x1 >= x0) & (y1 >= y0)
    x0, y0, x1, y1, z_mm = (a[keep].astype(np.int64) for a in (x0, y0, x1, y1, z_mm))
    buf = np.full(hc * wc, np.iinfo(np.uint32).max, np.uint32)
    for dy in range(int((y1 - y0).max(initial=-1)) + 1):
        for dx in range(int((x1 - x0).max(initial=-1)) + 1):
            m = (x0 + dx <= x1) & (y0 + dy <= y1)
            np.minimum.at(buf, (y0[m] + dy) * wc + x0[m] + dx, z_mm[m])
    buf[buf == np.iinfo(np.uint32).max] = 0
    return buf.reshape(hc, wc).astype(np.uint16)
