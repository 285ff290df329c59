"""Import speed: a TUM RGB-D folder and a ROS 2 bag of 300 frame pairs (640x480) become sessions.

Prints import frames/s for each and its ratio to reading the same source alone: decoding
the folder's PNGs with cv2, and reading + deserialising the bag's messages with rosbags.
The TUM folder repeats the 30 real fr1 frames of ../shared/data ten times under new
timestamps; the bag holds the same images (rgb8, 16UC1 depth, camera info) written with
rosbags' ROS 2 writer. Without ../shared/data, synthetic images stand in.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matlens.flows.sources.ingest import import_bag, import_tum  # noqa: E402

FRAMES = 300
TUM = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum_fr1_rpy_head30"
T0 = 1_700_000_000.0


def source_images() -> list[tuple[np.ndarray, np.ndarray]]:
    """(BGR colour, depth at TUM scale 5000) pairs to build both sources from."""
    if TUM.is_dir():
        rgb = sorted((TUM / "rgb").glob("*.png"))
        depth = sorted((TUM / "depth").glob("*.png"))
        return [(cv2.imread(str(r)), cv2.imread(str(d), cv2.IMREAD_UNCHANGED)) for r, d in zip(rgb, depth)]
    yy, xx = np.mgrid[0:480, 0:640]
    return [(np.stack([xx % 256, yy % 256, (xx + yy + i) % 256], -1).astype(np.uint8),
             (5000 + 15 * xx + i).astype(np.uint16)) for i in range(30)]


def make_tum(folder: Path, images) -> None:
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb_lines, depth_lines = [], []
    for i in range(FRAMES):
        colour, depth = images[i % len(images)]
        t = T0 + i / 30
        cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), colour)
        cv2.imwrite(str(folder / "depth" / f"{t + 0.004:.6f}.png"), depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    (folder / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("# timestamp filename\n" + "\n".join(depth_lines) + "\n")


def read_pngs(folder: Path) -> None:
    for name in sorted((folder / "rgb").glob("*.png")):
        cv2.imread(str(name), cv2.IMREAD_COLOR)
    for name in sorted((folder / "depth").glob("*.png")):
        cv2.imread(str(name), cv2.IMREAD_UNCHANGED)


def make_bag(path: Path, images) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    with Writer(path, version=8) as w:
        cam = "/camera/camera"
        c_rgb = w.add_connection(f"{cam}/color/image_raw", "sensor_msgs/msg/Image", typestore=store)
        c_dep = w.add_connection(f"{cam}/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", typestore=store)
        c_inf = w.add_connection(f"{cam}/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        for i in range(FRAMES):
            colour, depth = images[i % len(images)]
            ns = int(T0 * 1e9) + i * 33_333_333
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                           frame_id="camera_color_optical_frame")
            rgb = T["sensor_msgs/msg/Image"](header=hdr, height=480, width=640, encoding="rgb8", is_bigendian=0,
                                             step=1920, data=np.ascontiguousarray(colour[..., ::-1]).reshape(-1))
            mm = (depth // 5).astype(np.uint16)
            dep = T["sensor_msgs/msg/Image"](header=hdr, height=480, width=640, encoding="16UC1", is_bigendian=0,
                                             step=1280, data=mm.view(np.uint8).reshape(-1))
            info = T["sensor_msgs/msg/CameraInfo"](header=hdr, height=480, width=640, distortion_model="plumb_bob",
                                                   d=np.zeros(5), k=np.array([517.3, 0, 318.6, 0, 516.5, 255.3, 0, 0, 1.0]),
                                                   r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0,
                                                   roi=roi)
            for conn, msg, typ in ((c_rgb, rgb, "sensor_msgs/msg/Image"), (c_dep, dep, "sensor_msgs/msg/Image"),
                                   (c_inf, info, "sensor_msgs/msg/CameraInfo")):
                w.write(conn, ns, store.serialize_cdr(msg, typ))


def read_bag(path: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        for conn, _, raw in r.messages():
            r.deserialize(raw, conn.msgtype)


def timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def main() -> None:
    images = source_images()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = tmp / "rgbd_dataset_freiburg1_bench"
        make_tum(folder, images)
        read_s = min(timed(read_pngs, folder) for _ in range(2))
        import_s = min(timed(import_tum, folder, tmp / f"tum{k}", None, True) for k in range(2))
        print(f"import TUM folder: {FRAMES / import_s:.1f} frames/s; decoding its PNGs with cv2 alone: "
              f"{FRAMES / read_s:.1f} frames/s; ratio {read_s / import_s:.2f}")
        bag = tmp / "bag"
        make_bag(bag, images)
        read_s = min(timed(read_bag, bag) for _ in range(2))
        import_s = min(timed(import_bag, bag, tmp / f"bag{k}", None, None, None, True) for k in range(2))
        print(f"import ROS 2 bag: {FRAMES / import_s:.1f} frames/s; reading it with rosbags alone: "
              f"{FRAMES / read_s:.1f} frames/s; ratio {read_s / import_s:.2f}")


if __name__ == "__main__":
    main()
