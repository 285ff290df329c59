"""Where the networks run: `device = "auto" | "cpu" | "cuda"` of the material and YOLO stages.

`auto` takes a GPU when the runtime sees one (torch for the material networks and TorchScript
YOLO, onnxruntime's CUDA provider for ONNX YOLO) and the CPU otherwise, so one flow file runs
on a laptop and on a GPU node; `cuda` on a machine without one is an error, not a silent CPU.
"""

from __future__ import annotations

import glob
import os
import sys

from .base import StageError

DEVICES = ("auto", "cpu", "cuda")


def no_gpu_here() -> bool:
    """Whether torch surely sees no GPU here, known without importing it (a second of a core that
    the onnxruntime path need not spend): Linux without NVIDIA, ROCm or WSL GPU device nodes, or
    macOS (no CUDA). Elsewhere: False, and torch is asked."""
    if sys.platform == "darwin":
        return True
    if sys.platform.startswith("linux"):
        return not (glob.glob("/dev/nvidia[0-9]*") or os.path.exists("/dev/kfd") or os.path.exists("/dev/dxg"))
    return False


def torch_device(name: str, stage: str) -> str:
    """"cpu" or "cuda" for torch."""
    if name == "cpu" or (name == "auto" and no_gpu_here()):
        return "cpu"
    import torch

    if name == "auto" and not torch.cuda.is_available():
        return "cpu"
    if not torch.cuda.is_available():
        raise StageError(f"{stage}.device is cuda, but torch sees no CUDA GPU here; use device = \"auto\" or \"cpu\"")
    return "cuda"


def onnx_providers(name: str, stage: str) -> list[str]:
    """onnxruntime execution providers, the CUDA one first when asked for or found."""
    import onnxruntime as ort

    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    if name == "cpu" or (name == "auto" and not has_cuda):
        return ["CPUExecutionProvider"]
    if not has_cuda:
        raise StageError(f"{stage}.device is cuda, but onnxruntime has no CUDA provider here "
                         "(install onnxruntime-gpu); use device = \"auto\" or \"cpu\"")
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]
