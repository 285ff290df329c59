"""Pixels of a sensor_msgs/Image as numpy arrays: one decoder for stages, importers and the viewer."""

from __future__ import annotations

import numpy as np

from .base import StageError

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}


def image_array(img) -> np.ndarray:
    """H x W x 3 RGB (colour encodings), H x W uint16 (16UC1, mono16) or H x W float32 (32FC1).

    A view of the message bytes where the layout allows; works on matlens' decoded messages and
    on rosbags' alike (both have height, width, step, encoding, is_bigendian, data)."""
    enc = img.encoding.lower()
    raw = np.asarray(img.data, dtype=np.uint8).reshape(-1)
    if enc in ("16uc1", "mono16"):
        dtype = np.dtype(">u2" if getattr(img, "is_bigendian", 0) else "<u2")
        return raw.view(dtype).reshape(img.height, img.step // 2)[:, :img.width].astype(np.uint16, copy=False)
    if enc == "32fc1":
        return raw.view(np.float32).reshape(img.height, img.step // 4)[:, :img.width]
    channels = _CHANNELS.get(enc)
    if channels is None:
        raise StageError(f"image encoding {img.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8, "
                         "16UC1, mono16, 32FC1)")
    arr = raw.reshape(img.height, img.step)[:, :img.width * channels].reshape(img.height, img.width, channels)
    if channels == 1:
        return np.repeat(arr, 3, axis=2)
    return arr[..., [2, 1, 0]] if enc.startswith("bgr") else arr[..., :3]
