"""A material model run through onnxruntime on the CPU, without torch.

Why onnxruntime: EfficientNet's depthwise convolutions run about three times faster there than
in torch eager on one core (bench/material.py: 180 against 58 crops a second at 160 px), and
the material stage is the one a CPU-only pass waits for. The weights are the same, so the
outputs agree with torch's within float rounding (tests/test_material.py compares them).

Why the graph is kept: exporting it (materialnet's `Model.onnx_graph`) costs about 1.3 s of a
core, and importing torch to build the network another 1.2 s, in every process that runs the
stage (each worker too). The stage's `derived` store (the runner's is on disk,
flows/pipeline/derived.py) keeps the graph under a key of everything it is made from: the model
file's bytes, the frozen stream's weights (the wheel's SHA-256), the network code and the
exporter's versions. A run that finds it imports no torch and builds no network; a graph that
onnxruntime cannot load is exported again.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
from pathlib import Path

import numpy as np

from .base import Derived, ModelError
from .crops import GEOMETRY
from .modelfile import ModelInfo, imagenet_source, read

# Crops per onnxruntime call. Its arena keeps what the largest call needed: a frame batch's 40-60
# crops at once held 970 MB and took 11.2 ms a crop, 8 at a time 370 MB and 8.4 ms (one thread;
# smaller batches stay in the caches). Without the arena each call faults its memory in afresh:
# 16 ms a crop.
CHUNK = 8
# The code a graph is made from: the networks and their export (Model.onnx_graph).
GRAPH_CODE = ("materialnet.py", "efficientnet.py")


class OnnxModel(ModelInfo):
    """A material model's `logits` and `predict` (as materialnet.Model's) from its ONNX graph."""

    def __init__(self, meta: dict, graph: bytes, threads: int = 1):
        import onnxruntime as ort

        super().__init__(meta, meta.get("class_head") is not None)
        self.device = "cpu"
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads  # 0: onnxruntime's default (every core)
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # a shared machine
        self.session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]  # an RGB network's graph reads no depth
        self.outputs = [o.name for o in self.session.get_outputs()]

    def _run(self, **arrays: np.ndarray) -> list[np.ndarray]:
        """The graph's outputs for N crops (N >= 1), CHUNK at a time."""
        feeds = {k: np.ascontiguousarray(arrays[k], np.float32) for k in self.inputs}
        n = len(feeds[self.inputs[0]])
        parts = [self.session.run(None, {k: v[i:i + CHUNK] for k, v in feeds.items()}) for i in range(0, n, CHUNK)]
        return [np.concatenate([p[j] for p in parts]) for j in range(len(self.outputs))]

    def logits(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        """N x classes material logits of N encoded crops, divided by the calibrated temperature."""
        if len(rgb) == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        return self._run(rgb=rgb, depth=depth, geometry=np.zeros((len(rgb), len(GEOMETRY))))[0] \
            / np.float32(self.temperature)

    def predict(self, rgb: np.ndarray, depth: np.ndarray | None, geometry: np.ndarray):
        """(material logits, object-class logits, novel) as materialnet.Model.predict."""
        if len(self.outputs) == 1:
            return self.logits(rgb, depth), None, None
        if len(rgb) == 0:
            return self.logits(rgb, depth), np.zeros((0, len(self.object_classes)), np.float32), np.zeros(0, bool)
        z, zc, distance = self._run(rgb=rgb, depth=depth, geometry=geometry)
        return (z / np.float32(self.temperature), zc / np.float32(self.class_temperature),
                distance > self.max_distance)


def graph_key(data: bytes, meta: dict) -> str | None:
    """The key of a model file's graph: its bytes, the installed wheel's weights for a frozen
    stream, the code of GRAPH_CODE and the torch and onnx versions; None where one of them
    cannot be read (the export then says what is wrong)."""
    h = hashlib.sha256(data)
    try:
        if meta.get("frozen") == "rgb":
            h.update(imagenet_source(str(meta["backbone"]).split("-")[1])["sha256"].encode())
        for name in GRAPH_CODE:
            h.update(Path(__file__).with_name(name).read_bytes())
        for dist in ("torch", "onnx"):
            h.update(importlib.metadata.version(dist).encode())
    except (OSError, importlib.metadata.PackageNotFoundError, KeyError, IndexError):
        return None
    return "material-onnx-" + h.hexdigest()[:32]


def onnx_model(data: bytes, threads: int = 1, derived: Derived | None = None) -> OnnxModel:
    """The model of checkpoint bytes in onnxruntime: its graph from `derived` where kept there,
    else exported (which needs torch) and kept. Anything wrong raises ModelError."""
    meta, _ = read(data)
    key = graph_key(data, meta)
    derived = derived or Derived()
    graph = derived.get(key) if key else None
    if graph is not None:
        try:
            return OnnxModel(meta, graph, threads)
        except Exception:  # noqa: BLE001 - a kept graph onnxruntime cannot load (any kind): export it again
            pass
    from .materialnet import load  # torch: only to export

    try:
        graph = load(data).onnx_graph()
        model = OnnxModel(meta, graph, threads)
    except ModelError:
        raise
    except Exception as exc:  # noqa: BLE001 - the exporter and onnxruntime raise many kinds; all mean the same here
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelError(f"cannot run in onnxruntime ({first}); install the onnx package, or set "
                         "material.runtime = \"torch\"") from None
    if key:
        derived.put(key, graph)
    return model
