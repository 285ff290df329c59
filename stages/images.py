"""Pixels of camera messages as numpy arrays, and back: one codec for stages, importers and the viewer.

Two image transports, as ROS's image_transport names them: `raw` (sensor_msgs/Image) and
`compressed` (sensor_msgs/CompressedImage): colour as JPEG in compressed_image_transport's
layout (format "rgb8; jpeg compressed bgr8", the JPEG holding the BGR image cv_bridge gives),
16-bit depth losslessly as compressed_depth_image_transport's `compressedDepth`: a 12-byte
ConfigHeader (int32 compression format, 0 = INV_DEPTH; two float32 quantisation parameters,
left 0 for 16UC1) and then a 16-bit PNG, format "16UC1; compressedDepth png". The publisher's
depth_max cut (10 m by default) is not applied: depth round-trips bit for bit.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from matlens.schemas import messages
from matlens.schemas.registry import REGISTRY
from matlens.schemas.topics import camera_topics

from .base import StageError

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport's ConfigHeader: format, depthParam[2]
INV_DEPTH = 0                         # its compressionFormat enum (UNDEFINED = -1)
JPEG_QUALITY = 90                     # the default of --jpeg-quality (bench/transport.py: why)
# zlib level and strategy of compressedDepth's PNG: level 1 with Z_RLE is 14 % smaller than level 1's
# default strategy on real TUM depth, as small on simulated depth, and faster to write; level 9 is
# 6x slower for 4 % less.
PNG_LEVEL, PNG_STRATEGY = 1, cv2.IMWRITE_PNG_STRATEGY_RLE


def image_array(img) -> np.ndarray:
    """H x W x 3 RGB (colour encodings), H x W uint16 (16UC1, mono16) or H x W float32 (32FC1).

    Takes a sensor_msgs/Image (a view of the message bytes where the layout allows) or a
    sensor_msgs/CompressedImage (decoded); works on matlens' decoded messages and on rosbags'
    alike (both have the fields of the ROS types)."""
    if hasattr(img, "format"):
        return _decode_compressed(img)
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


def _decode_compressed(img) -> np.ndarray:
    """A CompressedImage of either plugin: `compressedDepth` by its format string, else colour."""
    fmt = img.format
    data = np.asarray(img.data, dtype=np.uint8).reshape(-1)
    encoding = fmt.split(";")[0].strip().lower()
    if "compresseddepth" in fmt.lower():
        if "rvl" in fmt.lower():
            raise StageError(f"compressedDepth {fmt!r} is not supported (only its png format)")
        if len(data) <= DEPTH_HEADER.size:
            raise StageError(f"a compressedDepth image of {len(data)} bytes is shorter than its header")
        kind, quant_a, quant_b = DEPTH_HEADER.unpack_from(data)
        arr = cv2.imdecode(data[DEPTH_HEADER.size:], cv2.IMREAD_UNCHANGED)
        if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
            raise StageError(f"the PNG of a compressedDepth image ({fmt!r}) does not decode as 16-bit depth")
        if encoding != "32fc1":
            return arr
        if kind != INV_DEPTH:
            raise StageError(f"compressedDepth compression format {kind} is not supported (0, inverse depth)")
        with np.errstate(divide="ignore"):  # 32FC1 is stored as quantised inverse depth; 0 = no return
            return np.where(arr > 0, quant_a / (arr.astype(np.float32) - quant_b), np.nan).astype(np.float32)
    arr = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if arr is not None and arr.dtype == np.uint16 and arr.ndim == 2:
        return arr  # a 16-bit PNG of compressed_image_transport (16UC1, mono16)
    if arr is None or arr.dtype != np.uint8:
        raise StageError(f"a compressed image of format {fmt!r} does not decode as an 8-bit image")
    if arr.ndim == 2:
        return np.repeat(arr[..., None], 3, axis=2)
    return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB if arr.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def compressed_colour(hdr, rgb: np.ndarray, quality: int = JPEG_QUALITY):
    """sensor_msgs/CompressedImage of an H x W x 3 RGB array, as compressed_image_transport writes it."""
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise StageError("JPEG encoding of a colour image failed")
    return REGISTRY.new("sensor_msgs/msg/CompressedImage", header=hdr, format="rgb8; jpeg compressed bgr8",
                        data=jpeg.reshape(-1))


def compressed_depth(hdr, depth: np.ndarray, level: int = PNG_LEVEL):
    """sensor_msgs/CompressedImage of H x W uint16 depth, as compressed_depth_image_transport writes it."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(depth, dtype=np.uint16),
                           [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, PNG_STRATEGY])
    if not ok:
        raise StageError("PNG encoding of a depth image failed")
    data = np.concatenate([np.frombuffer(DEPTH_HEADER.pack(INV_DEPTH, 0.0, 0.0), np.uint8), png.reshape(-1)])
    return REGISTRY.new("sensor_msgs/msg/CompressedImage", header=hdr, format="16UC1; compressedDepth png", data=data)


def camera_images(hdr, rgb: np.ndarray, depth: np.ndarray, transport: str = "raw",
                  quality: int = JPEG_QUALITY) -> list[tuple[str, str, object]]:
    """(topic, type, message) of one frame's colour and aligned depth in a transport: what every
    source (simulate, record, import) writes, so they all write the same."""
    colour_t, depth_t = camera_topics(transport)
    if transport == "raw":
        return [(colour_t, "sensor_msgs/msg/Image", messages.image(hdr, rgb, "rgb8")),
                (depth_t, "sensor_msgs/msg/Image", messages.image(hdr, depth, "16UC1"))]
    if transport == "compressed":
        return [(colour_t, "sensor_msgs/msg/CompressedImage", compressed_colour(hdr, rgb, quality)),
                (depth_t, "sensor_msgs/msg/CompressedImage", compressed_depth(hdr, depth))]
    raise StageError(f"image transport {transport!r} is not one of raw, compressed")
