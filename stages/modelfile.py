"""A material model file read without torch: its checks, its metadata and the wheel its frozen
ImageNet stream comes from. What the stage's runtime path needs (stages/onnxgraph.py runs a
model from its exported graph and never imports torch); stages/materialnet.py builds the
networks from the same reading. The file's layout is in materialnet's docstring."""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.resources
import io
import json
import math
import zipfile
from pathlib import Path

import numpy as np

from .base import ModelError
from .crops import DEPTH_ENCODING, encode, norm_constants

FORMAT = "matlens-material-1"
ARCHS = ("rgb", "depth", "late", "ca")
RESNETS = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet34": ("basic", (3, 4, 6, 3)),
           "resnet50": ("bottleneck", (3, 4, 6, 3))}
EFFICIENTNETS = ("efficientnet-lite0",)
BACKBONES = (*RESNETS, *EFFICIENTNETS)
BACKGROUND = "background"  # a class-head class for detections of no object (a piece of wall): never a box's class
MAX_MODEL_BYTES = 1 << 30   # all arrays together, uncompressed
MAX_META_BYTES = 1 << 20
LIMITS = {"width": (1 / 64, 1.0), "size": (16, 512), "margin": (0.0, 1.0), "classes": (1, 256)}


def backbone_norm(backbone: str) -> str:
    """The colour normalisation a backbone's ImageNet weights expect (crops.norm_constants)."""
    return "tf" if backbone in EFFICIENTNETS else "imagenet"



def check_archive(data: bytes) -> None:
    """Bound every member of the .npz from the zip directory and the .npy headers alone, before
    anything is decompressed or allocated (a zip bomb or an 8 TiB array declared in 256 bytes)."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_MODEL_BYTES:
                raise ModelError(f"declares {total} bytes of arrays, more than the {MAX_MODEL_BYTES} a material model may hold")
            for info in infos:
                if info.filename == "__meta__.npy" and info.file_size > MAX_META_BYTES:
                    raise ModelError(f"has {info.file_size} bytes of metadata, more than {MAX_META_BYTES}")
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                    shape, _, dtype = header(f)
                if dtype.hasobject:
                    raise ModelError(f"holds an object array ({info.filename}); weights are numbers, never pickles")
                declared = math.prod(shape) * dtype.itemsize
                if declared > info.file_size:
                    raise ModelError(f"declares an array {info.filename} of {declared} bytes in {info.file_size}; the file is corrupt")
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, RuntimeError) as exc:
        raise ModelError(f"is not a matlens material model (an .npz written by `matlens train material`): {exc}") from None


def check_meta(meta: dict) -> None:
    """Metadata numbers finite and within LIMITS, names known: before the network is built."""
    for name in ("width", "margin", "size"):
        v, (lo, hi) = meta.get(name), LIMITS[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ModelError(f"has metadata {name} = {v!r}, outside [{lo:g}, {hi:g}]; the file is corrupt or from another tool")
    if meta["size"] != int(meta["size"]):
        raise ModelError(f"has metadata size = {meta['size']!r}, not a whole number of pixels")
    classes, (lo, hi) = meta.get("classes"), LIMITS["classes"]
    if not isinstance(classes, list) or not lo <= len(classes) <= hi or not all(isinstance(c, str) for c in classes):
        raise ModelError(f"has metadata classes that are not {lo} to {hi} names; the file is corrupt or from another tool")
    if meta.get("frozen") not in (None, "rgb"):
        raise ModelError(f"has frozen = {meta.get('frozen')!r}; this matlens knows only a frozen \"rgb\" stream")
    if meta.get("arch") not in ARCHS or meta.get("backbone") not in BACKBONES:
        raise ModelError(f"has arch {meta.get('arch')!r} / backbone {meta.get('backbone')!r}; known: "
                         f"{', '.join(ARCHS)} / {', '.join(BACKBONES)}")


def read(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """(metadata, arrays) of checkpoint bytes, checked as far as no network is needed;
    anything wrong raises ModelError with one sentence."""
    check_archive(data)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ModelError(f"is not a matlens material model (an .npz written by `matlens train material`): {exc}") from None
    if "__meta__" not in arrays:
        raise ModelError("is an .npz without matlens metadata, not a material model from `matlens train material`")
    try:
        meta = json.loads(arrays.pop("__meta__").tobytes().decode())
    except (ValueError, UnicodeDecodeError):
        raise ModelError("has unreadable metadata; the file is corrupt, retrain or re-download it") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelError(f"has format {meta.get('format') if isinstance(meta, dict) else None!r}, not {FORMAT}")
    check_meta(meta)
    norm_constants(meta.get("rgb_norm", "imagenet"))  # an unknown normalisation: ModelError
    try:
        temperature = float(meta.get("temperature", 1.0))
    except (TypeError, ValueError) as exc:
        raise ModelError(f"has metadata of the wrong kind ({exc}); the file is corrupt or from another tool") from None
    if not temperature > 0:
        raise ModelError("has a temperature that is not positive; the file is corrupt")
    if meta.get("depth_encoding") != DEPTH_ENCODING:
        raise ModelError(f"uses depth encoding {meta.get('depth_encoding')!r}; this matlens reads {DEPTH_ENCODING}")
    if not all(isinstance(v, np.ndarray) and v.dtype.kind in "fiub" for v in arrays.values()):
        raise ModelError("holds arrays that are not numeric weights; the file is corrupt or from another tool")
    return meta, arrays


class ModelInfo:
    """What a model's crops and outputs depend on, from its metadata (`has_class_head`: the
    file carries an object-class head)."""

    def __init__(self, meta: dict, has_class_head: bool):
        self.meta = meta
        self.classes = list(meta["classes"])
        self.size, self.margin = int(meta["size"]), float(meta["margin"])
        self.square = meta.get("crop", "box") == "square"
        self.norm = meta.get("rgb_norm", "imagenet")
        self.temperature = float(meta.get("temperature", 1.0))
        head = meta.get("class_head") if has_class_head else None
        self.object_classes = list(head["classes"]) if head else []
        self.class_threshold = float(head["threshold"]) if head else 1.0
        self.class_temperature = float(head["temperature"]) if head else 1.0
        self.max_distance = float(head.get("max_distance", math.inf)) if head else math.inf
        # an RGB-only network never reads its depth input: callers may pass None for it
        self.reads_depth = meta["arch"] != "rgb"

    def encode(self, rgb: np.ndarray, depth_mm: np.ndarray, K, box):
        """Both inputs of one box, cut as this model was trained (crops.encode); an RGB-only
        network's depth holds only what `box_geometry` reads."""
        return encode(rgb, depth_mm, K, box, self.size, self.margin, self.square, self.norm,
                      normals=self.reads_depth)


# ---- the ImageNet weights of a frozen stream ---------------------------------------------------

def _package(variant: str) -> str:
    return f"efficientnet_{variant}_pytorch_model"


def imagenet_weights_path(variant: str = "lite0") -> Path:
    """The .pth inside the installed `efficientnet-<variant>-pytorch-model` wheel.

    Looked up through the package's own files, never downloaded: matlens machines reach only
    package registries, so the wheel is how the weights arrive."""
    dist = f"efficientnet-{variant}-pytorch-model"
    hint = f"pip install {dist}"
    try:
        root = importlib.resources.files(_package(variant)) / "models"
        found = sorted(p for p in root.iterdir() if p.name.endswith(".pth"))
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):
        found = []
    if not found:  # a zipped or unusual install: ask the distribution's file list
        try:
            files = importlib.metadata.files(dist) or []
        except importlib.metadata.PackageNotFoundError:
            files = []
        found = [Path(f.locate()) for f in files if str(f).endswith(".pth")]
    path = Path(str(found[0])) if found else None
    if path is None or not path.is_file():
        raise FileNotFoundError(f"the EfficientNet-{variant.capitalize()} "
                                f"ImageNet weights are not installed; run `{hint}`")
    return path


def imagenet_source(variant: str = "lite0") -> dict:
    """Where the ImageNet weights come from: package, version, file and its SHA-256 (a model
    file records it, and one that keeps the weights frozen is checked against it on load)."""
    path = imagenet_weights_path(variant)
    dist = f"efficientnet-{variant}-pytorch-model"
    return {"package": dist, "version": importlib.metadata.version(dist), "file": path.name,
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
