"""A torch network run through onnxruntime on the CPU.

Why: EfficientNet's depthwise convolutions run about three times faster in onnxruntime than
in torch eager on one core (bench/material.py: 180 against 58 crops a second at 160 px), and
the material stage is the one a CPU-only pass waits for. The network is exported once, in
memory, when the stage starts (about a second); the same weights, so the outputs agree with
torch's within float rounding (tests/test_material.py compares them).
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from .base import ModelError


class OnnxNetwork:
    """`module(*inputs)` exported to ONNX with a dynamic batch axis and run by onnxruntime.

    `names` name the inputs (N x ... arrays, in `module`'s order) and `outputs` its outputs.
    An input the graph does not read (the depth of an RGB-only network) is dropped by the
    exporter, and `run` passes only what the graph declares."""

    def __init__(self, module: nn.Module, examples: tuple[torch.Tensor, ...], names: tuple[str, ...],
                 outputs: tuple[str, ...], threads: int = 1):
        buf = io.BytesIO()
        try:
            import onnxruntime as ort

            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")  # the tracer's notes on shapes fixed by the crop size
                torch.onnx.export(module.eval(), examples, buf, input_names=list(names), output_names=list(outputs),
                                  dynamic_axes={n: {0: "n"} for n in (*names, *outputs)}, opset_version=17,
                                  dynamo=False)
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads  # 0: onnxruntime's default (every core)
            options.inter_op_num_threads = 1
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # a shared machine
            self.session = ort.InferenceSession(buf.getvalue(), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - the exporter and onnxruntime raise many kinds; all mean the same here
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ModelError(f"cannot run in onnxruntime ({first}); install the onnx package, or set "
                             "material.runtime = \"torch\"") from None
        self.inputs = [i.name for i in self.session.get_inputs()]

    def run(self, **arrays: np.ndarray) -> list[np.ndarray]:
        return self.session.run(None, {n: np.ascontiguousarray(arrays[n], np.float32) for n in self.inputs})
