"""Log I/O: write and read back 300 D435-sized frame pairs (640x480 rgb8 + 16UC1 depth).

Prints write frames/s against the anchor of 10x the D435's 30 fps, and read+decode frames/s
as a ratio to a plain `mcap` read of the same file without decoding (target >= 0.5).
Frames are the real TUM fr1 images in ../shared/data (with fresh sensor noise per frame so no
two are identical), or a synthetic scene where that folder is absent.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.log.writer import LogWriter  # noqa: E402
from matlens.schemas import REGISTRY  # noqa: E402

FRAMES = 300
REPEATS = 3
D435_FPS = 30
TUM = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum_fr1_rpy_head30"
RGB, DEPTH = "/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw"


def source_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    if TUM.is_dir():
        import cv2

        rgbs = sorted((TUM / "rgb").glob("*.png"))
        depths = sorted((TUM / "depth").glob("*.png"))
        return [(cv2.cvtColor(cv2.imread(str(r)), cv2.COLOR_BGR2RGB),
                 (cv2.imread(str(d), cv2.IMREAD_UNCHANGED).astype(np.uint32) // 5).astype(np.uint16))
                for r, d in zip(rgbs, depths)]
    yy, xx = np.mgrid[0:480, 0:640]
    return [(np.stack([xx % 256, yy % 256, (xx + yy + i) % 256], -1).astype(np.uint8),
             (800 + 3 * xx + i).astype(np.uint16)) for i in range(30)]


def write_session(path: Path, frames) -> float:
    t0 = time.perf_counter()
    with LogWriter(path) as w:
        for i, (rgb, depth) in enumerate(frames):
            t = 1_700_000_000_000_000_000 + i * 33_333_333
            stamp = REGISTRY.new("builtin_interfaces/msg/Time", sec=t // 10**9, nanosec=t % 10**9)
            header = REGISTRY.new("std_msgs/msg/Header", stamp=stamp, frame_id="camera_color_optical_frame")
            w.write(RGB, "sensor_msgs/msg/Image", REGISTRY.new(
                "sensor_msgs/msg/Image", header=header, height=480, width=640, encoding="rgb8", step=1920,
                data=rgb), t)
            w.write(DEPTH, "sensor_msgs/msg/Image", REGISTRY.new(
                "sensor_msgs/msg/Image", header=header, height=480, width=640, encoding="16UC1", step=1280,
                data=depth.view(np.uint8)), t)
    return time.perf_counter() - t0


def main() -> None:
    rng = np.random.default_rng(0)
    base = source_frames()
    noise = [rng.normal(0, 1.5, (480, 640, 3)).round().astype(np.int16) for _ in range(8)]
    frames = []
    for i in range(FRAMES):
        rgb, depth = base[i % len(base)]
        rgb = np.clip(rgb.astype(np.int16) + noise[i % 8], 0, 255).astype(np.uint8)
        depth = np.where(depth > 0, depth + (i % 7), 0).astype(np.uint16)
        frames.append((rgb, depth))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "session.mcap"
        write_runs = [write_session(path, frames) for _ in range(REPEATS)]
        size = path.stat().st_size

        from mcap.reader import make_reader

        plain_runs, decode_runs = [], []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            with open(path, "rb") as f:
                plain = sum(len(m.data) for _, _, m in make_reader(f).iter_messages())
            plain_runs.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            checksum = 0
            for msg, img in LogReader([path]).decoded():
                checksum += int(img.data.reshape(img.height, img.width, -1)[240, 320, 0])
            decode_runs.append(time.perf_counter() - t0)

    write_s, plain_s, decode_s = (statistics.median(r) for r in (write_runs, plain_runs, decode_runs))
    write_fps = FRAMES / write_s
    read_fps = FRAMES / decode_s
    plain_fps = FRAMES / plain_s
    print(f"log_io: {FRAMES} frame pairs, {size / 1e6:.0f} MB on disk ({plain / 1e6:.0f} MB of messages), "
          f"frames from {'TUM fr1' if TUM.is_dir() else 'synthetic pattern'}, median of {REPEATS} runs")
    print(f"write          {write_fps:8.1f} frames/s (best {FRAMES / min(write_runs):.1f})   anchor 10 x D435 = {10 * D435_FPS} fps   ratio {write_fps / (10 * D435_FPS):.2f}")
    print(f"read + decode  {read_fps:8.1f} frames/s   anchor plain mcap read = {plain_fps:.1f} fps   ratio {read_fps / plain_fps:.2f} (target >= 0.5)")


if __name__ == "__main__":
    main()
