"""`make demo`: the longest end-to-end path that exists, on a synthetic session."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas import REGISTRY

from .mcaplog import LogWriter, summarize


def demo(out: Path) -> int:
    from .cli import print_summary

    path = out / "session.mcap"
    with LogWriter(path) as w:
        for i in range(30):
            t = 1_700_000_000_000_000_000 + i * 33_333_333
            stamp = REGISTRY.new("builtin_interfaces/msg/Time", sec=t // 10**9, nanosec=t % 10**9)
            header = REGISTRY.new("std_msgs/msg/Header", stamp=stamp, frame_id="camera_color_optical_frame")
            yy, xx = np.mgrid[0:480, 0:640]
            rgb = np.stack([(xx + 8 * i) % 256, yy % 256, np.full_like(xx, 128)], -1).astype(np.uint8)
            depth = (1000 + xx + i).astype(np.uint16)
            w.write("/camera/camera/color/image_raw", "sensor_msgs/msg/Image", REGISTRY.new(
                "sensor_msgs/msg/Image", header=header, height=480, width=640, encoding="rgb8", step=1920,
                data=rgb), t)
            w.write("/camera/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", REGISTRY.new(
                "sensor_msgs/msg/Image", header=header, height=480, width=640, encoding="16UC1", step=1280,
                data=depth.view(np.uint8)), t)
    print_summary(summarize(path))
    return 0
