"""Material networks, their inputs and their checkpoint file.

Networks (all torch, written here):
- `rgb`, `depth`: one ResNet stream on colour or on the depth encoding, pooled, one linear layer.
- `late`: late feature fusion (thesis 3.3.1): both streams' pooled features concatenated and
  classified by two fully connected layers.
- `ca`: complementarity-aware fusion after Chen & Li, CVPR 2018 (thesis 3.3.2). Two symmetric
  streams; after each of the four residual stages a fusion module takes both feature maps and
  adds to each a learned transform of the other (the cross-modal residual: what a modality
  lacks it takes from its counterpart; the transform's last BN starts at zero, so training
  starts from the plain streams). The enhanced RGB and depth maps each get a side classifier
  (modal-wise supervision) and are fused by a 1x1 convolution into a level classifier
  (level-wise supervision). Levels are cascaded deep to shallow: the prediction of level i is
  its own logits plus the prediction of level i+1, so each shallower level learns only the
  complement of what the deeper ones already say. The objective sums every level's and every
  side's cross-entropy (sides weighted 0.5); the network's output is the shallowest cascaded
  prediction.

Backbones: ResNet-18/34/50 with torchvision's parameter names inside each stream
(`rgb.conv1.weight`, `depth.layer1.0.conv1.weight`, ..., `rgb.fc`), and a width multiplier
(0.25 makes a CPU-sized model). At width 1 a torchvision ImageNet state-dict file loads into
the streams; the depth stream's first convolution gets the mean of the RGB filters.
`efficientnet-lite0`: the RGB stream is the ImageNet classifier (stages/efficientnet.py, its
four levels at strides 4-32 with 24, 40, 112, 1280 channels) and the depth stream a ResNet-18 at
the width multiplier, from scratch (its levels have the same strides). What real photos taught
the classifier enters as a prior (`ImageNetPrior`): its 1000 probabilities summed per material
through a materials x 1000 table (models/imagenet_materials.toml, stored in the model file as
the `prior.table` array), as log-probabilities times a learned scale. The learned classifiers
start at zero and add to it: `rgb` one linear layer on the pooled features, `late` the fully
connected head on both streams, `ca` the deepest level of the cascade and every RGB side
classifier. A model trained from the classifier therefore starts as the classifier's own
material prediction and learns what it lacks (depth, the render's materials). An `rgb` model
trained with the stream frozen whole (`frozen: "rgb"`, the shipped default) standardises the
pooled features, gives a crop beyond `max_distance` of them the prior alone (`SingleNet`), and
keeps the stream out of its file: it is read back from the wheel, checked by SHA-256.

Inputs: the crops of stages/crops.py (colour, the six-channel depth encoding, the box geometry).
Reading a model file without torch (its checks and metadata) is stages/modelfile.py; running one
in onnxruntime from its exported graph (`Model.onnx_graph`) is stages/onnxgraph.py.

Object classes (optional, `matlens train classes`, flows/train/classes.py): a `ClassHead` on
the same backbone, one pass feeding both heads (`Model.predict`). Its input is every level of
both streams average-pooled (`pooled_levels`) and the box geometry (`box_geometry`: metric
size, aspect, height in the camera frame, median depth, cut by the border), standardised, one
hidden layer; its classes are the simulator's object classes plus `background` (detections
that are no whole object), with a calibrated temperature and an `unknown` threshold. It was
trained with the material network frozen, so a model file's material predictions are the same
with or without it. Its arrays are stored under `class_head.`, its metadata under `class_head`.

Checkpoint: an .npz read with allow_pickle=False: every state-dict tensor as an array under its
name, plus `__meta__`, the UTF-8 bytes of a JSON object (format, arch, backbone, width, classes,
size, margin, crop, depth encoding, normalisation, temperature, training command, initial
weights, data digest, figures). `temperature` (fitted on held-out rooms by `matlens train
material`) divides the logits in `Model.logits`, so the stage's probabilities are calibrated.
"""

from __future__ import annotations

import importlib.metadata
import io
import json
import math
import warnings

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from .base import ModelError
from .crops import DEPTH_CHANNELS, GEOMETRY
from .efficientnet import EfficientNetLite
from .modelfile import ARCHS, BACKBONES, EFFICIENTNETS, FORMAT, LIMITS, RESNETS, ModelInfo, imagenet_source, read

PRIOR_FLOOR = 1e-3  # probability mass each material keeps in the ImageNet prior


# ---- backbones ----------------------------------------------------------------------------

class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _shortcut(cin, planes, stride)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (self.downsample(x) if self.downsample is not None else x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # stride here, as torchvision
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.downsample = _shortcut(cin, planes * 4, stride)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (self.downsample(x) if self.downsample is not None else x))


def _shortcut(cin: int, cout: int, stride: int):
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class ResNet(nn.Module):
    """A torchvision-layout ResNet; `levels(x)` returns the maps after layer1..layer4."""

    def __init__(self, backbone: str, width: float, in_channels: int, classes: int):
        super().__init__()
        kind, depths = RESNETS[backbone]
        block = BasicBlock if kind == "basic" else Bottleneck
        planes = [max(8, round(64 * width * 2**i)) for i in range(4)]
        stem = planes[0]
        self.conv1 = nn.Conv2d(in_channels, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = stem
        for i, (p, n) in enumerate(zip(planes, depths)):
            blocks = []
            for k in range(n):
                blocks.append(block(cin, p, 2 if (k == 0 and i > 0) else 1))
                cin = p * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.channels = [p * block.expansion for p in planes]
        self.fc = nn.Linear(cin, classes)

    def levels(self, x) -> list[torch.Tensor]:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        out = []
        for i in range(4):
            x = getattr(self, f"layer{i + 1}")(x)
            out.append(x)
        return out

    def forward(self, x):
        return self.fc(_pool(self.levels(x)[-1]))


def _pool(x):
    return torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)


# ---- networks -----------------------------------------------------------------------------

class ImageNetPrior(nn.Module):
    """The ImageNet classifier's 1000 probabilities mapped to materials, as log-probabilities.

    `table` (materials x 1000, a buffer, so it travels in the model file) is 1 where an
    ImageNet class is made of that material (models/imagenet_materials.toml); each material's
    prior is the summed probability of its classes plus PRIOR_FLOOR, renormalised. `scale`
    (learned, starts at 1) weighs the prior against the learned logits."""

    def __init__(self, classes: int):
        super().__init__()
        self.register_buffer("table", torch.zeros(classes, 1000))
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, imagenet_logits):
        q = torch.softmax(imagenet_logits, 1) @ self.table.t() + PRIOR_FLOOR
        return self.scale * torch.log(q / q.sum(1, keepdim=True))


def _stream(backbone: str, width: float, modality: str, classes: int) -> nn.Module:
    if backbone in RESNETS:
        return ResNet(backbone, width, 3 if modality == "rgb" else DEPTH_CHANNELS, classes)
    if modality == "rgb":  # the ImageNet classifier itself (its 1000 logits feed the prior)
        return EfficientNetLite(1000, backbone.split("-")[1])
    return ResNet("resnet18", width, DEPTH_CHANNELS, classes)  # depth: a small ResNet from scratch


class SingleNet(nn.Module):
    """One stream. On the ImageNet classifier (EfficientNet) the material is the prior plus a
    linear head on the standardised pooled features (divided by `head_temperature`, fitted on
    held-out renders), and a crop whose features lie farther from the training crops than
    `max_distance` (`novelty`) gets the prior alone, as the classifier gives it: on real
    frames, unlike every render by an order of magnitude, a head learned from renders is
    confidently wrong, while the classifier knows real objects (README, "On real frames")."""

    def __init__(self, modality: str, backbone: str, width: float, classes: int):
        super().__init__()
        self.modality = modality
        self.prior = None
        setattr(self, modality, _stream(backbone, width, modality, classes))
        if backbone in EFFICIENTNETS and modality == "rgb":
            c = self.rgb.channels[-1]
            self.prior = ImageNetPrior(classes)
            self.head = _zero_linear(c, classes)
            self.register_buffer("feature_mean", torch.zeros(c))
            self.register_buffer("feature_std", torch.ones(c))
            self.register_buffer("max_distance", torch.tensor(math.inf))
            self.register_buffer("head_temperature", torch.tensor(1.0))  # fitted on renders: not the prior's alone

    def levels(self, rgb, depth) -> dict:
        return {self.modality: getattr(self, self.modality).levels(rgb if self.modality == "rgb" else depth)}

    def forward(self, rgb, depth, lv: dict | None = None):
        stream = getattr(self, self.modality)
        f = (lv or self.levels(rgb, depth))[self.modality][-1]
        if self.prior is None:
            return [stream.fc(_pool(f))]
        return [self.from_pooled(_pool(f), stream._fc(_pool(f)))]

    def from_pooled(self, pooled, imagenet_logits, prior_grad: bool = True):
        """The material logits from the classifier's pooled features and its logits (what a
        frozen backbone's training caches); without `prior_grad` no gradient reaches the prior's
        scale (which alone answers novel crops)."""
        z = (pooled - self.feature_mean) / self.feature_std
        prior = self.prior(imagenet_logits)
        prior = prior if prior_grad else prior.detach()
        both = (self.head(z) + prior) / self.head_temperature
        return torch.where(self.novelty(pooled)[:, None] > self.max_distance, prior, both)

    def novelty(self, pooled):
        """Mean squared standardised feature per crop (0-3 for renders like the training ones)."""
        return (((pooled - self.feature_mean) / self.feature_std) ** 2).mean(1)


def _zero_linear(cin: int, cout: int) -> nn.Linear:
    """A linear layer that starts at zero: training starts from what the prior says."""
    layer = nn.Linear(cin, cout)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class LateNet(nn.Module):
    def __init__(self, backbone: str, width: float, classes: int):
        super().__init__()
        self.rgb = _stream(backbone, width, "rgb", classes)
        self.depth = _stream(backbone, width, "depth", classes)
        cr, cd = self.rgb.channels[-1], self.depth.channels[-1]
        c = max(cd, min(cr, 256))
        self.head = nn.Sequential(nn.Linear(cr + cd, c), nn.ReLU(), nn.Dropout(0.2), nn.Linear(c, classes))
        self.prior = ImageNetPrior(classes) if backbone in EFFICIENTNETS else None
        if self.prior is not None:
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)

    def levels(self, rgb, depth) -> dict:
        return {"rgb": self.rgb.levels(rgb), "depth": self.depth.levels(depth)}

    def forward(self, rgb, depth, lv: dict | None = None):
        lv = lv or self.levels(rgb, depth)
        fr = lv["rgb"][-1]
        f = torch.cat([_pool(fr), _pool(lv["depth"][-1])], 1)
        y = self.head(f)
        if self.prior is not None:
            y = y + self.prior(self.rgb._fc(_pool(fr)))
        return [y]


class CAFuse(nn.Module):
    """One level: cross-modal residuals, modal side classifiers, fused level classifier."""

    def __init__(self, c: int, classes: int, cd: int | None = None):
        super().__init__()
        cd = c if cd is None else cd  # the depth stream's channels (an EfficientNet RGB stream has others)
        self.d2r = nn.Sequential(nn.Conv2d(cd, c, 1, bias=False), nn.BatchNorm2d(c))
        self.r2d = nn.Sequential(nn.Conv2d(c, cd, 1, bias=False), nn.BatchNorm2d(cd))
        for seq in (self.d2r, self.r2d):
            nn.init.zeros_(seq[1].weight)
        self.fuse = nn.Sequential(nn.Conv2d(c + cd, cd, 1, bias=False), nn.BatchNorm2d(cd), nn.ReLU())
        self.side_rgb = nn.Linear(c, classes)
        self.side_depth = nn.Linear(cd, classes)
        self.level = nn.Linear(cd, classes)

    def forward(self, fr, fd):
        r = F.relu(fr + self.d2r(fd))
        d = F.relu(fd + self.r2d(fr))
        fused = self.fuse(torch.cat([r, d], 1))
        return self.level(_pool(fused)), self.side_rgb(_pool(r)), self.side_depth(_pool(d))


class CANet(nn.Module):
    def __init__(self, backbone: str, width: float, classes: int):
        super().__init__()
        self.rgb = _stream(backbone, width, "rgb", classes)
        self.depth = _stream(backbone, width, "depth", classes)
        self.fusion = nn.ModuleList(CAFuse(c, classes, cd) for c, cd in zip(self.rgb.channels, self.depth.channels))
        self.prior = ImageNetPrior(classes) if backbone in EFFICIENTNETS else None
        if self.prior is not None:  # the learned levels start at zero: training starts from the prior
            for m in self.fusion:
                for layer in (m.level, m.side_rgb):
                    nn.init.zeros_(layer.weight)
                    nn.init.zeros_(layer.bias)

    def levels(self, rgb, depth) -> dict:
        return {"rgb": self.rgb.levels(rgb), "depth": self.depth.levels(depth)}

    def forward(self, rgb, depth, lv: dict | None = None):
        """[final (shallowest cascaded) prediction, deeper cascaded predictions..., side logits...]

        With an EfficientNet RGB stream the ImageNet prior is the deepest term of the cascade
        (and the base of the RGB side classifiers): the levels learn what it lacks. `lv`: the
        streams' levels when the caller has them already (`levels`), so the class head's
        features and the materials come from one pass."""
        lv = lv or self.levels(rgb, depth)
        fr, fd = lv["rgb"], lv["depth"]
        outs = [m(a, b) for m, a, b in zip(self.fusion, fr, fd)]
        if self.prior is not None:
            p = self.prior(self.rgb._fc(_pool(fr[-1])))
            outs = [(level, sr + p, sd) for level, sr, sd in outs]
            outs[-1] = (outs[-1][0] + p, outs[-1][1], outs[-1][2])
        cascade, y = [], None
        for level, _, _ in reversed(outs):  # deep to shallow
            y = level if y is None else level + y
            cascade.append(y)
        sides = [s for _, sr, sd in outs for s in (sr, sd)]
        return cascade[::-1] + sides


def build(arch: str, backbone: str, width: float, classes: int) -> nn.Module:
    if arch not in ARCHS:
        raise ModelError(f"unknown arch {arch!r} (one of {', '.join(ARCHS)})")
    if backbone not in BACKBONES:
        raise ModelError(f"unknown backbone {backbone!r} (one of {', '.join(BACKBONES)})")
    if arch in ("rgb", "depth"):
        return SingleNet(arch, backbone, width, classes)
    return LateNet(backbone, width, classes) if arch == "late" else CANet(backbone, width, classes)


def loss(arch: str, outputs: list[torch.Tensor], target: torch.Tensor, weight=None) -> torch.Tensor:
    """Cross-entropy of the prediction; for CA, of every level plus half of every side."""
    if arch != "ca":
        return F.cross_entropy(outputs[0], target, weight=weight)
    levels, sides = outputs[:4], outputs[4:]
    return (sum(F.cross_entropy(o, target, weight=weight) for o in levels)
            + 0.5 * sum(F.cross_entropy(o, target, weight=weight) for o in sides))


def load_imagenet(net: nn.Module, state: dict) -> list[str]:
    """Copy a torchvision ImageNet ResNet state dict into every stream of `net` (fc excluded).

    Returns the streams filled. Shapes must match (width 1 and the same depth of ResNet)."""
    filled = []
    for name in ("rgb", "depth"):
        stream = getattr(net, name, None)
        if stream is None:
            continue
        own = stream.state_dict()
        new = {}
        for k, v in state.items():
            if k.startswith("fc.") or k not in own:
                continue
            v = torch.as_tensor(v)
            if k == "conv1.weight" and own[k].shape[1] != v.shape[1]:
                v = v.mean(1, keepdim=True).repeat(1, own[k].shape[1], 1, 1)
            if v.shape != own[k].shape:
                raise ModelError(f"ImageNet weight {k} has shape {tuple(v.shape)}, the network "
                                 f"{tuple(own[k].shape)} (use width 1 and the same backbone)")
            new[k] = v
        if not new:
            raise ModelError("the ImageNet file holds no ResNet weights with torchvision's names")
        stream.load_state_dict(new, strict=False)
        filled.append(name)
    return filled


# ---- the object-class head ------------------------------------------------------------------

def pooled_levels(lv: dict) -> torch.Tensor:
    """The backbone's features of a batch: every level of every stream, average-pooled, concatenated."""
    return torch.cat([_pool(f) for name in ("rgb", "depth") for f in lv.get(name, [])], 1)


class ClassHead(nn.Module):
    """Object class from the material network's pooled features and the box geometry: the
    inputs standardised (`mean`, `std`, fitted on the training crops), one hidden layer."""

    def __init__(self, inputs: int, hidden: int, classes: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(inputs))
        self.register_buffer("std", torch.ones(inputs))
        self.mlp = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Dropout(0.3), nn.Linear(hidden, classes))

    def forward(self, x):
        return self.mlp((x - self.mean) / self.std)

    def distance(self, x) -> torch.Tensor:
        """Mean squared standardised input per row: how far a box lies from the training crops
        (real frames lie far from renders: the head's class there is a guess)."""
        return (((x - self.mean) / self.std) ** 2).mean(1)


# ---- checkpoints --------------------------------------------------------------------------

CLASS_PREFIX = "class_head."  # the class head's arrays in the file, beside the material network's
FROZEN_PREFIX = "rgb."  # a `frozen: "rgb"` model's ImageNet stream: not in the file, read from the wheel it names


def to_bytes(net: nn.Module, meta: dict, class_head: nn.Module | None = None) -> bytes:
    """A checkpoint: the weights (and the class head's, under CLASS_PREFIX) and the metadata
    blob in one .npz (the caller writes it)."""
    frozen = FROZEN_PREFIX if meta.get("frozen") == "rgb" else None  # read from the wheel on load
    arrays = {k: v.detach().cpu().numpy() for k, v in net.state_dict().items() if not (frozen and k.startswith(frozen))}
    if class_head is not None:
        arrays.update({CLASS_PREFIX + k: v.detach().cpu().numpy() for k, v in class_head.state_dict().items()})
    blob = json.dumps({"format": FORMAT, **meta}, sort_keys=True).encode()
    arrays["__meta__"] = np.frombuffer(blob, np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


class Model(ModelInfo):
    """A loaded material model: metadata plus the networks in eval mode, run in torch."""

    def __init__(self, meta: dict, net: nn.Module, class_head: nn.Module | None = None):
        super().__init__(meta, class_head is not None)
        self.net, self.class_head = net, class_head
        self.device = "cpu"

    def onnx_graph(self) -> bytes:
        """Both heads (one backbone pass, `_Heads`) as an ONNX graph with a dynamic batch axis:
        inputs rgb, depth and geometry (N x ...), outputs materials and, with a class head,
        classes and distance, before the temperatures. What stages/onnxgraph.py runs; an input
        the graph does not read (the depth of an RGB-only network) is dropped by the exporter."""
        s, n = self.size, 2  # two example crops: a batch axis the exporter cannot mistake for a constant
        examples = (torch.zeros(n, 3, s, s), torch.zeros(n, DEPTH_CHANNELS, s, s), torch.zeros(n, len(GEOMETRY)))
        names = ("rgb", "depth", "geometry")
        outputs = ("materials",) if self.class_head is None else ("materials", "classes", "distance")
        self.to("cpu")
        buf = io.BytesIO()
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on shapes fixed by the crop size
            torch.onnx.export(_Heads(self.net, self.class_head).eval(), examples, buf, input_names=list(names),
                              output_names=list(outputs), dynamic_axes={k: {0: "n"} for k in (*names, *outputs)},
                              opset_version=17, dynamo=False)
        return buf.getvalue()

    def to(self, device: str) -> "Model":
        """The networks on `device` ("cpu" or "cuda"); inputs and outputs stay numpy arrays."""
        self.device = device
        self.net.to(device)
        if self.class_head is not None:
            self.class_head.to(device)
        return self

    def _tensor(self, a: np.ndarray | None) -> torch.Tensor | None:
        return None if a is None else torch.from_numpy(np.asarray(a, np.float32)).to(self.device)

    @torch.no_grad()
    def logits(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """N x classes logits of N encoded crops (N x 3 x S x S, N x 6 x S x S, or None where the
        network does not read depth), divided by the model's calibrated temperature (so their
        softmax is the calibrated probability)."""
        if len(rgb) == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        z = self.net(self._tensor(rgb), self._tensor(depth))[0]
        return z.cpu().numpy() / np.float32(self.temperature)

    @torch.no_grad()
    def novel(self, rgb: np.ndarray) -> np.ndarray | None:
        """Which of N encoded colour crops lie beyond the material head's `max_distance` (they
        get the ImageNet prior alone); None for a model without the check."""
        limit = getattr(self.net, "max_distance", None)
        if limit is None or not math.isfinite(float(limit)):
            return None
        pooled = _pool(self.net.rgb.levels(self._tensor(rgb))[-1])
        return (self.net.novelty(pooled) > limit).cpu().numpy()

    @torch.no_grad()
    def predict(self, rgb: np.ndarray, depth: np.ndarray, geometry: np.ndarray):
        """(material logits, object-class logits, novel) of N encoded crops and their
        `box_geometry` rows (depth None where not `reads_depth`), the logits divided by their
        calibrated temperatures; one pass
        through the backbone feeds both heads. `novel` marks the boxes farther from the
        training crops than the head's `max_distance` (their class is `unknown`). Without a
        class head the last two are None."""
        if self.class_head is None:
            return self.logits(rgb, depth), None, None
        if len(rgb) == 0:
            return self.logits(rgb, depth), np.zeros((0, len(self.object_classes)), np.float32), np.zeros(0, bool)
        z, zc, distance = (t.cpu().numpy() for t in _Heads(self.net, self.class_head)(
            self._tensor(rgb), self._tensor(depth), self._tensor(geometry)))
        return (z / np.float32(self.temperature), zc / np.float32(self.class_temperature),
                distance > self.max_distance)


class _Heads(nn.Module):
    """One backbone pass to the material logits and, with a class head, its class logits and
    distance (before the temperatures): what `Model.predict` runs, in torch or exported."""

    def __init__(self, net: nn.Module, class_head: nn.Module | None):
        super().__init__()
        self.net, self.class_head = net, class_head

    def forward(self, rgb, depth, geometry):
        lv = self.net.levels(rgb, depth)
        z = self.net(rgb, depth, lv)[0]
        if self.class_head is None:
            return z
        x = torch.cat([pooled_levels(lv), geometry], 1)
        return z, self.class_head(x), self.class_head.distance(x)




def load(data: bytes) -> Model:
    """A model from checkpoint bytes; anything wrong raises ModelError with one sentence."""
    meta, arrays = read(data)
    try:
        net = build(meta["arch"], meta["backbone"], float(meta["width"]), len(meta["classes"]))
        head_arrays = {k[len(CLASS_PREFIX):]: arrays.pop(k) for k in list(arrays) if k.startswith(CLASS_PREFIX)}
        if getattr(net, "max_distance", None) is not None:
            _check_novelty_arrays(arrays)
        if meta.get("frozen") == "rgb":
            _load_frozen_stream(net, meta)
            arrays.update({k: v.numpy() for k, v in net.state_dict().items() if k.startswith(FROZEN_PREFIX)})
        net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}, strict=True)
        head = _load_class_head(meta.get("class_head"), head_arrays)
        model = Model(meta, net.eval(), head)
    except ModelError:
        raise
    except KeyError as exc:
        raise ModelError(f"lacks metadata field {exc}; the file is corrupt or from another tool") from None
    except (TypeError, ValueError, AttributeError) as exc:
        raise ModelError(f"has metadata of the wrong kind ({exc}); the file is corrupt or from another tool") from None
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise ModelError(f"does not fit its declared network ({first[1].strip() if len(first) > 1 else first[0]})") from None
    return model


NOVELTY_DEFAULTS = {"feature_mean": 0.0, "feature_std": 1.0, "max_distance": math.inf, "head_temperature": 1.0}


def _check_novelty_arrays(arrays: dict) -> None:
    """An EfficientNet `rgb` file's standardisation, limit and head temperature: the identity
    where a file from before them lacks all four, else finite and positive (a NaN limit would
    silently turn the check off)."""
    missing = [k for k in NOVELTY_DEFAULTS if k not in arrays]
    if len(missing) == len(NOVELTY_DEFAULTS):
        c = arrays["head.weight"].shape[1]
        arrays.update({k: np.full(() if k in ("max_distance", "head_temperature") else c, v, np.float32)
                       for k, v in NOVELTY_DEFAULTS.items()})
        return
    std, limit, temp = (np.asarray(arrays.get(k, np.nan), np.float64) for k in ("feature_std", "max_distance", "head_temperature"))
    if missing or not (np.all(np.isfinite(std)) and np.all(std > 0) and limit > 0 and np.isfinite(temp) and 1e-3 <= temp <= 1e3):
        raise ModelError("has a feature spread, novelty limit or head temperature that is missing, not finite or not "
                         "positive; the file is corrupt")


def _load_frozen_stream(net: nn.Module, meta: dict) -> None:
    """The ImageNet stream of a model trained with it frozen, from the installed wheel; a
    different wheel (other weights than the head was trained on) is refused."""
    from .efficientnet import imagenet_state

    want = meta.get("initial_weights")
    if meta.get("arch") != "rgb" or meta.get("backbone") not in EFFICIENTNETS or not isinstance(want, dict) \
            or not isinstance(want.get("sha256"), str) or len(want["sha256"]) != 64:
        raise ModelError("says its ImageNet stream is frozen but is no EfficientNet `rgb` model naming the wheel's "
                         "SHA-256; the file is corrupt or from another tool")
    variant = str(meta["backbone"]).split("-")[1]
    try:
        have = imagenet_source(variant)
    except (FileNotFoundError, importlib.metadata.PackageNotFoundError) as exc:
        raise ModelError(f"keeps its ImageNet weights in the {want.get('package')} wheel, which is missing: {exc}") from None
    if have["sha256"] != want.get("sha256"):
        raise ModelError(f"was trained on {want.get('package')} {want.get('version')} (SHA-256 {str(want.get('sha256'))[:12]}...), "
                         f"but the installed {have['package']} {have['version']} holds other weights; install that version")
    net.rgb.load_state_dict(imagenet_state(variant), strict=True)


def _load_class_head(meta, arrays: dict) -> nn.Module | None:
    """The class head of a model file (None when it has none), its metadata checked first."""
    if meta is None and not arrays:
        return None
    if not isinstance(meta, dict) or not arrays:
        raise ModelError("has class-head weights without their metadata, or the reverse; the file is corrupt")
    classes, (lo, hi) = meta.get("classes"), LIMITS["classes"]
    if not isinstance(classes, list) or not lo <= len(classes) <= hi or not all(isinstance(c, str) for c in classes):
        raise ModelError(f"has class-head classes that are not {lo} to {hi} names; the file is corrupt")
    for name, (lo, hi) in (("threshold", (0.0, 1.0)), ("temperature", (1e-3, 1e3)), ("inputs", (1, 1 << 16)),
                           ("hidden", (1, 1 << 14)), ("max_distance", (0.0, 1e9))):
        v = meta.get(name, 1.0 if name == "max_distance" else None)  # an older head has no distance check
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ModelError(f"has class-head {name} = {v!r}, outside [{lo:g}, {hi:g}]; the file is corrupt")
    head = ClassHead(int(meta["inputs"]), int(meta["hidden"]), len(classes))
    head.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}, strict=True)
    return head.eval()
