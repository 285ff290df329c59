"""Detect speed: the depth backend against its v2 (stages/detect.py at V2_COMMIT, read from git) on one core, then the stage
against the backend's bare call on the same frames (target ratio >= 0.9).

The first part times `depth_proposals` and v2's on rendered frames (office, 100 frames) and on
the real frames of tests/data/real, pinned to one core, one thread, alternating frame by frame so
that load from elsewhere falls on both alike; it prints ms/frame and the ratio v2 / now (the
speed-up; the target is 25 ms/frame). `--repeat N` times each real frame N times.

For the depth backend the bare call is `depth_proposals` on already decoded arrays; for a YOLO
model it is letterbox + the model's inference + decoding. The stage adds reading, decoding,
message building, the timing channel and writing. `--model F` times a model of yours; without
it a small convolutional network of YOLOv8 shape (random weights, 8400 candidates at 640) is
exported to ONNX here.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: no BLAS threads
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.stages.detect import Detect, depth_proposals  # noqa: E402
from matlens.stages.images import image_array  # noqa: E402
from matlens.stages.yolo import YoloModel, letterbox  # noqa: E402
from matlens.flows.analysis.realset import read_labelled_set  # noqa: E402
import importlib.util  # noqa: E402
import subprocess  # noqa: E402

V2_COMMIT = "dbadc0b"  # main before detect v3: the anchor, read from the repository's history, never copied
V2_PARAMS = {"colour_threshold": 0.09}  # v2's defaults where today's differ


def _load_v2():
    """v2's `depth_proposals`, compiled from `git show V2_COMMIT:stages/detect.py` as a module of
    matlens.stages (its relative imports resolve against today's package)."""
    root = Path(__file__).resolve().parent.parent
    src = subprocess.run(["git", "-C", str(root), "show", f"{V2_COMMIT}:stages/detect.py"], check=True,
                         capture_output=True, text=True).stdout
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader("matlens.stages.detect_v2", loader=None))
    module.__package__ = "matlens.stages"
    exec(compile(src, f"{V2_COMMIT}:stages/detect.py", "exec"), module.__dict__)
    return module.depth_proposals


depth_proposals_v2 = _load_v2()

FRAMES = 100
REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "real"


class TinyYolo(torch.nn.Module):
    """Strided convolutions to 80x80, 40x40 and 20x20 grids and a (4 + C) x N head, like YOLOv8."""

    def __init__(self, classes: int = 10):
        super().__init__()
        ch = [3, 16, 32, 64, 64, 64]
        self.stem = torch.nn.Sequential(*[torch.nn.Sequential(torch.nn.Conv2d(a, b, 3, 2, 1), torch.nn.SiLU())
                                          for a, b in zip(ch[:3], ch[1:4])])
        self.down = torch.nn.ModuleList([torch.nn.Conv2d(64, 64, 3, 2, 1) for _ in range(2)])
        self.head = torch.nn.Conv2d(64, 4 + classes, 1)

    def forward(self, x):
        f = self.stem(x)
        outs = [f]
        for d in self.down:
            f = d(f)
            outs.append(f)
        preds = torch.cat([self.head(o).flatten(2) for o in outs], 2)
        return torch.cat([preds[:, :4].sigmoid() * 640, preds[:, 4:].sigmoid() * 0.3], 1)


def against_v2(name: str, arrays: list, repeat: int = 1) -> None:
    """ms/frame of depth_proposals and of v2's on the same frames, alternating, on one core."""
    config = Detect().config
    old_config = {**config, **V2_PARAMS}
    now = old = 0.0
    for _ in range(repeat):
        for rgb, depth, k in arrays:
            t0 = time.perf_counter()
            depth_proposals(rgb, depth, k, config)
            t1 = time.perf_counter()
            depth_proposals_v2(rgb, depth, k, old_config)
            now, old = now + t1 - t0, old + time.perf_counter() - t1
    n = len(arrays) * repeat
    print(f"depth backend, {name:<28} now {now / n * 1000:6.1f} ms/frame   v2 {old / n * 1000:6.1f} ms/frame   "
          f"speed-up {old / now:4.2f}x   (target <= 25 ms/frame)")


def one_core() -> str:
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        return "pinned to one core"
    return "one thread (no core pinning on this system)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", help="a YOLO .onnx or TorchScript file to time")
    ap.add_argument("--repeat", type=int, default=5, help="times over the real frames")
    args = ap.parse_args()
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    threads = cv2.getNumThreads()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {one_core()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        simulate(root, "office", FRAMES, seed=3, quiet=True)
        session = Session.open(root)
        model = Path(args.model) if args.model else Path(tmp) / "tiny_yolo.onnx"
        if not args.model:  # (the legacy exporter: no onnxscript needed)
            torch.manual_seed(0)
            torch.onnx.export(TinyYolo().eval(), torch.zeros(1, 3, 640, 640), str(model), dynamo=False,
                              input_names=["images"], output_names=["output0"])
        frames = {}
        for m, obj in LogReader([session.mcap]).decoded(topics=[COLOR, DEPTH, COLOR_INFO]):
            frames.setdefault(m.log_time, {})[m.topic] = obj
        frames = [frames[t] for t in sorted(frames)]
        arrays = [(image_array(f[COLOR]), image_array(f[DEPTH]), np.asarray(f[COLOR_INFO].k)) for f in frames]
        against_v2(f"rendered (office, {FRAMES} frames)", arrays)
        real = read_labelled_set(REAL).frames
        against_v2(f"real ({len(real)} frames x {args.repeat})",
                   [(f.rgb, f.depth_mm, np.array([f.intrinsics[0], 0, f.intrinsics[2], 0, f.intrinsics[1],
                                                  f.intrinsics[3], 0, 0, 1], float)) for f in real], args.repeat)
        cv2.setNumThreads(threads)  # the stage runs as a user runs it
        if allowed is not None:
            os.sched_setaffinity(0, allowed)
        print(f"detect: {FRAMES} frames 640x480, office room")
        for backend in ("depth", "yolo"):
            stage = Detect(backend=backend, model=str(model) if backend == "yolo" else "")
            c = stage.config
            if backend == "depth":
                t0 = time.perf_counter()
                for rgb, depth, k in arrays:
                    depth_proposals(rgb, depth, k, c)
            else:
                yolo = YoloModel(model.read_bytes())
                shape, fixed = yolo.input_shape()
                images = [image_array(f[COLOR]) for f in frames]
                t0 = time.perf_counter()
                for rgb in images:
                    img, r, pad = letterbox(rgb, shape, fixed)
                    raw = yolo.infer(np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0)
                    yolo.decode(raw, c["conf"], c["iou"], c["max_det"], None, r, pad, rgb.shape[:2])
            bare = time.perf_counter() - t0
            flow = Path(tmp) / f"{backend}.toml"
            flow.write_text(f'[stages.detect]\nbackend = "{backend}"\n' + (f'model = "{model}"\n' if backend == "yolo" else ""))
            t0 = time.perf_counter()
            run_flow(session, load_flow(str(flow)), backend, force=True, quiet=True)
            staged = time.perf_counter() - t0
            name = backend if backend == "depth" else f"yolo ({model.name})"
            print(f"{name:<24} stage {FRAMES / staged:6.1f} frames/s   bare call {FRAMES / bare:6.1f} frames/s   "
                  f"ratio {bare / staged:.2f} (target >= 0.9)   overhead {(staged - bare) / FRAMES * 1000:.1f} ms/frame")


if __name__ == "__main__":
    main()
