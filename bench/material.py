"""Material classification speed of the shipped models: crops/s at batch 1 and batch 32, the
CA ResNet-18 x0.25 (material-ca.npz) beside the default frozen EfficientNet-Lite0 (material.npz).

A crop's time is its encoding (crop, resize, depth normals) plus its share of the network
call; the anchor is the network alone on already encoded crops at batch 32, so the ratio
says how much of the time the encoding and small batches cost. Crops are the ground-truth
boxes of a simulated office session (640x480). `--model F` (repeatable) times other model files.
A model with a class head is also timed through `Model.predict` (both heads, one backbone pass).
Each model runs in torch and in onnxruntime (the stage's CPU runtime, stages/onnxgraph.py),
and the last line gives onnxruntime's rates over torch's (the anchor of that ratio).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from matlens.flows.log.reader import LogReader
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH
from matlens.flows.sim.simulate import simulate
from matlens.stages.geometry import box_corners
from matlens.stages.images import image_array
from matlens.stages.crops import box_geometry
from matlens.stages.materialnet import load
from matlens.stages.onnxgraph import onnx_model

ROOT = Path(__file__).resolve().parent.parent
CROPS = 256


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", action="append", help="model files (default the shipped material-ca.npz, "
                    "the anchor, and material.npz)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the stage's default is 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    paths = args.model or [ROOT / "flows" / "models" / n for n in ("material-ca.npz", "material.npz")]
    with tempfile.TemporaryDirectory() as tmp:
        simulate(Path(tmp) / "s", "office", 16, seed=3, fps=2.0, quiet=True)
        frames = {}
        for m, obj in LogReader([Path(tmp) / "s" / "session.mcap"]).decoded(
                topics=[COLOR, DEPTH, COLOR_INFO, "/groundtruth/boxes"]):
            frames.setdefault(m.log_time, {})[m.topic] = obj
    jobs = []
    for f in frames.values():
        rgb, depth, k = image_array(f[COLOR]), image_array(f[DEPTH]), np.asarray(f[COLOR_INFO].k)
        for b in f["/groundtruth/boxes"].boxes:
            jobs.append((rgb, depth, (k[0], k[4], k[2], k[5]), box_corners(b.bbox)))
    jobs = (jobs * (CROPS // max(1, len(jobs)) + 1))[:CROPS]
    for path in paths:
        rates = {}
        for runtime in ("torch", "onnxruntime"):
            data = Path(path).read_bytes()
            rates[runtime] = bench(onnx_model(data, args.threads) if runtime == "onnxruntime" else load(data), jobs,
                                   runtime)
        print("onnxruntime / torch: " + "   ".join(f"batch {b} {rates['onnxruntime'][b] / rates['torch'][b]:.2f}x"
                                                  for b in (1, 32)) + "\n")


def bench(model, jobs, runtime: str) -> dict:
    """crops/s at batch 1 and 32, the encoding included."""
    print(f"material: {CROPS} crops of a 640x480 office session, {model.meta['arch']} {model.meta['backbone']} "
          f"x{model.meta['width']} at {model.size} px ({model.meta.get('crop', 'box')} crops), {runtime}, "
          f"{torch.get_num_threads()} threads")

    def run(batch: int) -> float:
        t0 = time.perf_counter()
        for s in range(0, CROPS, batch):
            enc = [model.encode(*j) for j in jobs[s:s + batch]]
            model.logits(np.stack([e[0] for e in enc]), np.stack([e[1] for e in enc]))
        return CROPS / (time.perf_counter() - t0)

    enc = [model.encode(*j) for j in jobs]
    rgb, depth = np.stack([e[0] for e in enc]), np.stack([e[1] for e in enc])
    run(32)  # warm up
    t0 = time.perf_counter()
    for s in range(0, CROPS, 32):
        model.logits(rgb[s:s + 32], depth[s:s + 32])
    anchor = CROPS / (time.perf_counter() - t0)
    rates = {}
    for batch in (1, 32):
        rate = rates[batch] = run(batch)
        print(f"batch {batch:>2}: {rate:7.1f} crops/s   network alone at batch 32 {anchor:7.1f} crops/s   "
              f"ratio {rate / anchor:.2f}")
    if model.class_head is not None:  # both heads from one backbone pass, the geometry included
        geom = np.stack([box_geometry(j[3], j[2], j[0].shape, e[1]) for j, e in zip(jobs, enc)])
        t0 = time.perf_counter()
        for s in range(0, CROPS, 32):
            model.predict(rgb[s:s + 32], depth[s:s + 32], geom[s:s + 32])
        both = CROPS / (time.perf_counter() - t0)
        print(f"material + class heads at batch 32: {both:7.1f} crops/s   ratio to the material network alone "
              f"{both / anchor:.2f}")
    return rates


if __name__ == "__main__":
    main()
