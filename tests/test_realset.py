"""Real frames: `eval detect` on the hand-labelled set, and the bring-your-own-labels loop."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from matlens.flows.analysis.realset import read_labelled_set
from matlens.flows.log.session import Session
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.sim.simulate import simulate
from matlens.flows.train.material import load_samples
from matlens.schemas.topics import MATERIALS
from matlens.stages.detect import Detect, depth_proposals
from matlens.stages.materialnet import load
from tests.conftest import ROOT, run_cli

REAL = ROOT / "tests" / "data" / "real"


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_labelled_set_reads_every_frame_in_millimetres():
    s = read_labelled_set(REAL)
    assert len(s.frames) == 7 and len(s) == 38
    raw = cv2.imread(str(REAL / "tum/depth/1305031229.664358.png"), cv2.IMREAD_UNCHANGED)
    tum = s.frames[0]
    assert tum.intrinsics == (517.3, 516.5, 318.6, 255.3)
    assert np.abs(tum.depth_mm.astype(float) - raw / 5.0).max() <= 0.5  # 5000 units per metre -> mm
    d435 = s.frames[-1]
    assert d435.intrinsics[0] == pytest.approx(613.2, abs=0.01)  # the frame's own intrinsics win
    assert d435.rgb.shape == (480, 640, 3) and d435.depth_mm.dtype == np.uint16


def test_eval_detect_json_matches_an_independent_recomputation(tmp_path):
    out = tmp_path / "d.json"
    proc = run_cli("eval", "detect", str(REAL), "--json", str(out), check=True)
    assert "recall at IoU 0.5" in proc.stdout
    got = json.loads(out.read_text())
    assert got["boxes"] == 38 and len(got["per_box"]) == 38
    # the same detector on the same frames, loaded here without matlens' reader or messages
    labels = json.loads((REAL / "labels.json").read_text())
    config = Detect().config
    best, counts = [], []
    for f in labels["frames"]:
        rgb = cv2.imread(str(REAL / f["color"]))[..., ::-1]
        raw = cv2.imread(str(REAL / f["depth"]), cv2.IMREAD_UNCHANGED).astype(np.float64)
        units = f.get("depth_units_per_metre", labels["depth_units_per_metre"])
        fx, fy, cx, cy = f.get("intrinsics", labels["intrinsics"])
        depth_mm = np.round(raw * 1000 / units).astype(np.uint16)
        K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float)
        boxes, _ = depth_proposals(np.ascontiguousarray(rgb), depth_mm, K, config)
        counts.append(len(boxes))
        for b in f["boxes"]:
            best.append(max((_iou(b["box"], d) for d in boxes), default=0.0))
    best = np.array(best)
    assert [b["best_iou"] for b in got["per_box"]] == pytest.approx(best.tolist(), abs=1e-4)
    assert got["recall50"] == pytest.approx(np.mean(best >= 0.5))
    assert got["recall30"] == pytest.approx(np.mean(best >= 0.3))
    assert got["per_frame"] == pytest.approx(np.mean(counts))
    # the depth backend as tuned on these frames (v1: 0.21 at IoU 0.5, 22.7 boxes per frame; v2: 0.63;
    # v3: 0.71, 27 of 38 boxes: the floor allows one box less)
    assert got["recall50"] >= 0.68 and got["per_frame"] <= 15
    for b in got["per_box"]:  # the reported best box really has the reported IoU
        assert b["best_box"] is None or _iou(b["box"], b["best_box"]) == pytest.approx(b["best_iou"], abs=0.01)


def test_eval_detect_bad_folder_and_flow_are_one_sentence(tmp_path):
    proc = run_cli("eval", "detect", str(tmp_path))
    assert proc.returncode == 2 and "labels.json" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    flow = tmp_path / "nodetect.toml"
    flow.write_text('[stages.slam]\nmode = "track"\n')
    proc = run_cli("eval", "detect", str(REAL), "--flow", str(flow))
    assert proc.returncode == 2 and "no detect stage" in proc.stderr


def test_bring_your_own_labels_loop(tmp_path):
    """dataset crops --run -> sort by hand -> train material --init, on a tiny simulated session."""
    simulate(tmp_path / "s", "office", frames=4, seed=3, width=320, height=240, quiet=True)
    flow = tmp_path / "dm.toml"
    flow.write_text('[stages.detect]\n[stages.material]\nmodel = "models/material.npz"\n')
    run_flow(Session.open(tmp_path / "s"), load_flow(str(flow)), "r", quiet=True)
    out = tmp_path / "mine"
    run_cli("dataset", "crops", str(tmp_path / "s"), "--run", "r", str(out), "--every", "1", check=True)
    records = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    unsorted = sorted((out / "unsorted").glob("*_rgb.png"))
    assert len(records) == len(unsorted) >= 4
    assert all(r["material"] == "" and r["predicted"] for r in records)
    # "sort" them: into two materials by the predicted label's parity, the last one thrown into other/
    for k, rgb in enumerate(unsorted):
        folder = out / ("other" if k == len(unsorted) - 1 else ("wood", "paper")[k % 2])
        folder.mkdir(exist_ok=True)
        for f in (rgb, rgb.with_name(rgb.name.replace("_rgb.png", "_depth.png"))):
            shutil.move(str(f), str(folder / f.name))
    samples = load_samples([out], quiet=True)
    assert len(samples) == len(unsorted) - 1
    want = [MATERIALS.index(("wood", "paper")[k % 2]) for k in range(len(unsorted) - 1)]
    assert sorted(samples.label.tolist()) == sorted(want)
    initial = ROOT / "flows" / "models" / "material.npz"
    model = tmp_path / "tuned.npz"
    run_cli("train", "material", str(out), "--init", str(initial), "--epochs", "1", "--out", str(model), check=True)
    tuned, base = load(model.read_bytes()), load(initial.read_bytes())
    assert (tuned.meta["arch"], tuned.meta["backbone"], tuned.meta["width"]) == \
        (base.meta["arch"], base.meta["backbone"], base.meta["width"])
    assert tuned.meta["init"]["model"] == str(initial) and len(tuned.meta["history"]) == 1
    # the default is frozen: fine-tuning keeps it so, and keeps its class head (it reads only the frozen stream)
    assert tuned.meta["frozen"] == "rgb" and tuned.object_classes == base.object_classes
    assert tuned.meta["samples"] == len(unsorted) - 1
