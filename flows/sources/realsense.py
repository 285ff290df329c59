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

from matlens.stages.geometry import pose_matrix, transform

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


# The real D435 of ../shared/data/realsense (serial 728612070259), as its SDK bag stores it:
# depth intrinsics at 640 x 480 (fx, fy, cx, cy) and the depth -> colour extrinsic (x, y, z, qx, qy, qz, qw).
D435_DEPTH_640 = (390.43145752, 390.43145752, 331.38787842, 242.18734741)
D435_COLOUR_FROM_DEPTH = (0.01431131362915039, 0.000602306448854506, 0.000610804301686585,
                          -5.319880231421298e-05, 0.0064634308469817235, 0.005154853722821664, 0.9999658465385437)


def d435_depth_camera(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(3 x 3 depth intrinsics, 4 x 4 T_colour_depth) of a D435 whose depth stream is width x height."""
    fx, fy, cx, cy = D435_DEPTH_640
    s = width / 640.0
    k = np.array([[fx * s, 0, cx * s], [0, fy * s, cy * height / 480.0], [0, 0, 1.0]])
    return k, transform(D435_COLOUR_FROM_DEPTH[:3], D435_COLOUR_FROM_DEPTH[3:])


def unregister_depth(aligned_mm: np.ndarray, k_colour, k_depth, T_colour_depth: np.ndarray,
                     depth_shape: tuple[int, int]) -> np.ndarray:
    """What the depth camera saw, from depth aligned to colour: the inverse of `register_depth`."""
    return depth_unaligner(k_colour, aligned_mm.shape, k_depth, T_colour_depth, depth_shape)(aligned_mm)


def depth_unaligner(k_colour, colour_shape: tuple[int, int], k_depth, T_colour_depth: np.ndarray,
                    depth_shape: tuple[int, int]):
    """A function from aligned depth (uint16 mm) to the depth camera's image, for one camera pair.

    An aligned pixel holds the depth camera's z (rs.align's convention), so each colour pixel's
    point is taken on its ray where that z holds, and its value lands unchanged on the depth pixel
    it projects to (the nearest wins). Depth pixels outside the colour camera's view stay 0.
    On the ray r (in depth-camera axes, r = R^T K_c^-1 (u, v, 1)) the point with depth-camera z
    is p = r (z + t_z) / r_z - t (t = R^T t_colour), so u_d = a + b / z per pixel with a and b
    fixed by the geometry: they are computed once here, leaving two multiply-adds per frame."""
    kc, kd = np.asarray(k_colour, np.float64).reshape(3, 3), np.asarray(k_depth, np.float64).reshape(3, 3)
    hc, wc = colour_shape
    h, w = depth_shape
    v, u = np.mgrid[0:hc, 0:wc].astype(np.float64)
    Rt = T_colour_depth[:3, :3].T
    t = Rt @ T_colour_depth[:3, 3]
    r = np.einsum("ij,jhw->ihw", Rt, np.stack([(u - kc[0, 2]) / kc[0, 0], (v - kc[1, 2]) / kc[1, 1], np.ones_like(u)]))
    ax, ay = r[0] / r[2], r[1] / r[2]  # x / z and y / z of p before the translation
    # u_d = f_x (ax (z + t_z) - t_x) / z + c_x  =  (f_x ax + c_x) + f_x (ax t_z - t_x) / z; z in mm below
    a_u, b_u = (kd[0, 0] * ax + kd[0, 2] + 0.5).astype(np.float32), (1000 * kd[0, 0] * (ax * t[2] - t[0])).astype(np.float32)
    a_v, b_v = (kd[1, 1] * ay + kd[1, 2] + 0.5).astype(np.float32), (1000 * kd[1, 1] * (ay * t[2] - t[1])).astype(np.float32)
    behind = r[2] <= 0

    def unalign(aligned_mm: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.float32(1.0) / aligned_mm.astype(np.float32)  # inf where there is no depth
            ud = np.floor(a_u + b_u * inv)
            vd = np.floor(a_v + b_v * inv)
        keep = (aligned_mm > 0) & ~behind & (ud >= 0) & (vd >= 0) & (ud < w) & (vd < h)
        index = vd[keep].astype(np.int64) * w + ud[keep].astype(np.int64)
        zk = aligned_mm[keep]
        order = np.argsort(zk, kind="stable")[::-1]  # farthest first, so the nearest is written last
        out = np.zeros(h * w, np.uint16)
        out[index[order]] = zk[order]
        return out.reshape(h, w)

    return unalign
