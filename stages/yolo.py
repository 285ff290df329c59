"""YOLOv5 and YOLOv8 models from their exported files, decoded from the documented layouts.

No ultralytics or yolov5 code (AGPL) is used: an exported model is an ONNX graph or a
TorchScript module mapping a letterboxed 1x3xHxW RGB image in [0, 1] to
- YOLOv5: 1 x N x (5 + C) rows of cx, cy, w, h (input pixels), objectness, class scores;
- YOLOv8: 1 x (4 + C) x N columns of cx, cy, w, h, class scores (no objectness).
Both are already sigmoided. ONNX runs on onnxruntime: on this CPU it is faster than OpenCV's
DNN module for these graphs and runs every opset ultralytics exports; TorchScript on torch.
Models arrive as bytes (the runner reads files; stages do not).
"""

from __future__ import annotations

import ast
import io
import json

import cv2
import numpy as np
from .base import ModelError
from .devices import onnx_providers, torch_device

STRIDE = 32


def letterbox(rgb: np.ndarray, shape: tuple[int, int], fixed: bool) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Resize keeping aspect ratio and pad with grey 114 (to `shape`, or to a multiple of 32).

    Returns the padded image, the scale r and the (left, top) padding, so that
    image_xy = (input_xy - pad) / r.
    """
    h, w = rgb.shape[:2]
    r = min(shape[0] / h, shape[1] / w)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    dw, dh = shape[1] - new_w, shape[0] - new_h
    if not fixed:
        dw, dh = dw % STRIDE, dh % STRIDE
    dw, dh = dw / 2, dh / 2
    img = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR) if (new_w, new_h) != (w, h) else rgb
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    img = cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    return img, r, (left, top)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy non-maximum suppression on x1, y1, x2, y2 boxes; indices kept, best first."""
    order = np.argsort(-scores, kind="stable")
    x1, y1, x2, y2 = boxes.T
    area = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        ix1, iy1 = np.maximum(x1[i], x1[rest]), np.maximum(y1[i], y1[rest])
        ix2, iy2 = np.minimum(x2[i], x2[rest]), np.minimum(y2[i], y2[rest])
        inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
        overlap = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[overlap <= iou]
    return np.array(keep, dtype=np.int64)


def parse_names(text: str) -> list[str]:
    """Class names from a names file: one per line, `id: name` lines, or a Python/JSON dict or list."""
    text = text.strip()
    if text.startswith(("{", "[")):
        try:
            value = ast.literal_eval(text)  # literal_eval evaluates literals only, never code
        except (ValueError, SyntaxError):
            value = json.loads(text)
        if isinstance(value, dict):
            return [str(value[k]) for k in sorted(value, key=int)]
        return [str(v) for v in value]
    names = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, colon, rest = line.partition(":")
            names.append(rest.strip().strip("'\"") if colon and key.strip().isdigit() else line)
    return names


class YoloModel:
    """An exported YOLO model: `infer(batch)` gives raw outputs, `decode` the boxes."""

    def __init__(self, data: bytes, layout: str = "auto", imgsz: int = 640, device: str = "cpu"):
        self.layout_hint, self.names, self.device_name = layout, [], device
        self.fixed_shape: tuple[int, int] | None = None
        self.max_batch: int | None = None
        self.imgsz = imgsz
        if data[:2] == b"PK":  # a zip archive: TorchScript
            self._load_torchscript(data)
        else:
            self._load_onnx(data)

    def _load_onnx(self, data: bytes) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(data, opts, providers=onnx_providers(self.device_name, "detect"))
        except Exception as exc:
            raise ModelError(f"not an ONNX model or a TorchScript archive ({type(exc).__name__})") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        dims = inp.shape
        if len(dims) == 4 and all(isinstance(d, int) for d in dims[2:]):
            self.fixed_shape = (dims[2], dims[3])
        if dims and isinstance(dims[0], int):
            self.max_batch = dims[0]
        meta = self.session.get_modelmeta().custom_metadata_map
        if "names" in meta:
            self.names = parse_names(meta["names"])
        self.kind = "onnx"

    def _load_torchscript(self, data: bytes) -> None:
        import torch

        extra = {"config.txt": ""}
        try:
            self.device = torch_device(self.device_name, "detect")
            self.module = torch.jit.load(io.BytesIO(data), map_location=self.device, _extra_files=extra).eval()
        except Exception as exc:
            raise ModelError(f"not a TorchScript archive ({type(exc).__name__})") from None
        if extra["config.txt"]:
            try:
                config = json.loads(extra["config.txt"])
                if "names" in config:
                    self.names = parse_names(json.dumps(config["names"]))
                if "imgsz" in config:
                    size = config["imgsz"]
                    self.fixed_shape = tuple(size) if isinstance(size, list) else (size, size)
            except (ValueError, TypeError):
                pass
        self.kind = "torchscript"

    def input_shape(self) -> tuple[tuple[int, int], bool]:
        if self.fixed_shape:
            return self.fixed_shape, True
        return (self.imgsz, self.imgsz), False

    def infer(self, batch: np.ndarray) -> np.ndarray:
        """Raw output for a N x 3 x H x W float32 batch."""
        if self.kind == "onnx":
            out = self.session.run(None, {self.input_name: batch})[0]
        else:
            import torch

            with torch.inference_mode():
                out = self.module(torch.from_numpy(batch).to(self.device))
            if isinstance(out, (list, tuple)):
                out = out[0]
            out = out.cpu().numpy()
        return np.asarray(out, dtype=np.float32)

    def layout_of(self, out: np.ndarray) -> str:
        """'v5' (N x 5+C rows) or 'v8' (4+C x N columns), from the shape and the class count."""
        if out.ndim != 3 or min(out.shape[1:]) < 5:
            raise ModelError(f"output shape {tuple(out.shape)} matches neither YOLOv5 (1 x N x 5+C) nor YOLOv8 (1 x 4+C x N)")
        if self.layout_hint in ("v5", "v8"):
            return self.layout_hint
        rows, cols = out.shape[1:]
        c = len(self.names)
        if c:
            if cols == 5 + c and rows != 4 + c:
                return "v5"
            if rows == 4 + c and cols != 5 + c:
                return "v8"
            if cols != 5 + c and rows != 4 + c:
                raise ModelError(f"output shape {tuple(out.shape)} fits neither layout for {c} class names")
        return "v5" if rows > cols else "v8"  # real models have many more candidates than classes

    def decode(self, out: np.ndarray, conf: float, iou: float, max_det: int, keep_classes: set[int] | None,
               scale: float, pad: tuple[float, float], image_shape: tuple[int, int]):
        """Boxes (x1, y1, x2, y2 in image pixels), scores and class ids of one image's output."""
        layout = self.layout_of(out[None] if out.ndim == 2 else out)
        pred = out if out.ndim == 2 else out[0]
        if layout == "v8":
            pred = pred.T
            cls_scores = pred[:, 4:]
        else:
            pred = pred[pred[:, 4] > conf]
            cls_scores = pred[:, 5:] * pred[:, 4:5]
        if cls_scores.shape[1] == 0:
            raise ModelError("the model's output has no class scores")
        cls = np.argmax(cls_scores, axis=1)
        score = cls_scores[np.arange(len(cls)), cls]
        ok = score > conf
        if keep_classes is not None:
            ok &= np.isin(cls, list(keep_classes))
        pred, cls, score = pred[ok], cls[ok], score[ok]
        xy, wh = pred[:, :2], pred[:, 2:4]
        boxes = np.concatenate([xy - wh / 2, xy + wh / 2], axis=1)
        # class-aware NMS: boxes of different classes never suppress each other
        offset = cls[:, None].astype(np.float32) * 7680.0
        keep = nms(boxes + offset, score, iou)[:max_det]
        boxes, score, cls = boxes[keep], score[keep], cls[keep]
        boxes[:, [0, 2]] = (boxes[:, [0, 2]] - pad[0]) / scale
        boxes[:, [1, 3]] = (boxes[:, [1, 3]] - pad[1]) / scale
        h, w = image_shape
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        return boxes, score, cls
