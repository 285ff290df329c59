"""The detect stage: exported YOLO models decode exactly; the depth backend finds the objects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy import ndimage

from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.reader import LogReader
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.flows.sim.simulate import simulate
from matlens.schemas import REGISTRY
from matlens.stages.base import Frame
from matlens.schemas.topics import DETECTIONS
from matlens.stages.detect import Detect, _close, _dilate, _erode, _open, _quantile, depth_proposals
from tests.conftest import run_cli

NAMES = ["a", "b", "c"]
# Candidates in letterboxed input pixels (640 x 640): cx, cy, w, h, objectness, class scores.
CANDIDATES = [
    (320, 320, 100, 60, 0.9, (0.9, 0.1, 0.05)),    # class a, score 0.81: kept
    (324, 322, 100, 60, 0.8, (0.9, 0.1, 0.05)),    # same object, lower score: suppressed by NMS
    (320, 320, 100, 60, 0.875, (0.1, 0.8, 0.05)),  # same place, class b, 0.7: kept (class-aware NMS)
    (100, 300, 40, 40, 0.2, (0.9, 0.0, 0.0)),      # objectness 0.2: below conf 0.25
    (600, 140, 120, 60, 0.75, (0.0, 0.1, 0.8)),    # class c, 0.6, runs past the image: clipped
]
# A 320 x 200 image letterboxes to 640 x 400 (scale 2) with 120 rows of grey above and below.
EXPECTED = [  # x1, y1, x2, y2 in image pixels, score, class
    ((135.0, 85.0, 185.0, 115.0), 0.81, "a"),
    ((135.0, 85.0, 185.0, 115.0), 0.70, "b"),
    ((270.0, 0.0, 320.0, 25.0), 0.60, "c"),
]


def _raw_output(layout: str, rows: int = 40) -> torch.Tensor:
    c = len(NAMES)
    v5 = torch.zeros(rows, 5 + c)
    for i, (cx, cy, w, h, obj, cls) in enumerate(CANDIDATES):
        v5[i, :5] = torch.tensor([cx, cy, w, h, obj])
        v5[i, 5:] = torch.tensor(cls)
    if layout == "v5":
        return v5[None]
    v8 = torch.cat([v5[:, :4], v5[:, 5:] * v5[:, 4:5]], 1)  # no objectness: scores pre-multiplied
    return v8.T[None]


class FixedHead(torch.nn.Module):
    """A 'detector' whose output is known: a constant tensor (kept dependent on the input)."""

    def __init__(self, out: torch.Tensor):
        super().__init__()
        self.register_buffer("out", out)

    def forward(self, x):
        return self.out.expand(x.shape[0], -1, -1) + 0.0 * x.mean(dim=(1, 2, 3)).view(-1, 1, 1)


def export(tmp_path, layout: str, fmt: str, with_names: bool = True):
    model = FixedHead(_raw_output(layout)).eval()
    example = torch.zeros(1, 3, 640, 640)
    if fmt == "onnx":
        import onnx

        path = tmp_path / f"tiny_{layout}.onnx"
        torch.onnx.export(model, example, str(path), input_names=["images"], output_names=["output0"],
                          opset_version=17, dynamo=False, dynamic_axes={"images": {0: "batch"}, "output0": {0: "batch"}})
        if with_names:
            proto = onnx.load(str(path))
            entry = proto.metadata_props.add()
            entry.key, entry.value = "names", repr(dict(enumerate(NAMES)))  # as ultralytics writes it
            onnx.save(proto, str(path))
    else:
        path = tmp_path / f"tiny_{layout}.torchscript"
        traced = torch.jit.trace(model, example)
        extra = {"config.txt": json.dumps({"names": dict(enumerate(NAMES)), "imgsz": [640, 640]})} if with_names else {}
        torch.jit.save(traced, str(path), _extra_files=extra)
    return path


def _image_frame(width=320, height=200):
    rgb = np.full((height, width, 3), 90, np.uint8)
    header = REGISTRY.new("std_msgs/msg/Header", frame_id="camera_color_optical_frame")
    img = REGISTRY.new("sensor_msgs/msg/Image", header=header, height=height, width=width, encoding="rgb8",
                       step=width * 3, data=rgb.reshape(-1))
    return Frame(0, {"/camera/camera/color/image_raw": img})


def _detect(model_path, **params) -> list:
    stage = Detect(backend="yolo", model=str(model_path), **params)
    stage.files["model"] = model_path.read_bytes()
    if params.get("names"):
        stage.files["names"] = open(params["names"], "rb").read()
    stage.setup()
    (out,) = stage.process(_image_frame())
    return [(d.bbox, d.results[0].hypothesis.score, d.results[0].hypothesis.class_id) for d in out.msg.detections]


def _as_xyxy(bbox):
    c = bbox.center.position
    return (c.x - bbox.size_x / 2, c.y - bbox.size_y / 2, c.x + bbox.size_x / 2, c.y + bbox.size_y / 2)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize("layout", ["v5", "v8"])
def test_yolo_layouts_decode_to_the_expected_boxes(tmp_path, layout, fmt):
    got = _detect(export(tmp_path, layout, fmt))
    assert len(got) == len(EXPECTED)
    for (bbox, score, name), (box, want_score, want_name) in zip(got, EXPECTED):
        assert name == want_name
        assert score == pytest.approx(want_score, abs=1e-5)
        assert _as_xyxy(bbox) == pytest.approx(box, abs=1e-3)


def test_names_file_class_filter_and_thresholds(tmp_path):
    model = export(tmp_path, "v8", "onnx", with_names=False)
    names = tmp_path / "names.txt"
    names.write_text("0: a\n1: b\n2: c\n")
    got = _detect(model, names=str(names), classes="a,c")
    assert [n for _, _, n in got] == ["a", "c"]
    assert [n for _, _, n in _detect(model, names=str(names), conf=0.65)] == ["a", "b"]
    assert len(_detect(model, names=str(names), iou=0.99)) == 4  # near-duplicates survive a lax NMS
    assert len(_detect(model, names=str(names), max_det=1)) == 1


def test_yolo_in_a_run_with_batches(tmp_path):
    simulate(tmp_path / "s", "swarm", frames=6, seed=0, width=160, height=100, quiet=True)
    model = export(tmp_path, "v5", "torchscript")
    flow = tmp_path / "yolo.toml"
    flow.write_text(f'[stages.detect]\nbackend = "yolo"\nmodel = "{model}"\nbatch = 4\n')
    report = run_flow(Session.open(tmp_path / "s"), load_flow(str(flow)), "y", quiet=True)
    assert report["stages"]["detect"]["frames"] == 6
    side = Session.open(tmp_path / "s").run_dir("y") / "detect.mcap"
    arrays = [obj for _, obj in LogReader([side]).decoded(topics=[DETECTIONS])]
    assert len(arrays) == 6
    # 160 x 100 letterboxes with scale 4 and 120 rows of padding above: box a is (67.5, 42.5)-(92.5, 57.5)
    first = arrays[0].detections[0]
    assert first.results[0].hypothesis.class_id == "a" and _as_xyxy(first.bbox) == pytest.approx((67.5, 42.5, 92.5, 57.5))
    assert [d.id for d in arrays[0].detections] == ["0", "1", "2"]


def test_every_nth_frame_and_keyframes_only(tmp_path):
    simulate(tmp_path / "s", "swarm", frames=9, seed=0, width=96, height=72, quiet=True)
    flow = tmp_path / "k.toml"
    flow.write_text('[stages.detect]\nkeyframes = true\n[stages.slam]\nuses = "tests.stagekit:EveryThirdKeyframe"\n')
    report = run_flow(Session.open(tmp_path / "s"), load_flow(str(flow)), "k", quiet=True)
    assert list(report["stages"]) == ["slam", "detect"]  # ordered by inputs, not by the file
    side = Session.open(tmp_path / "s").run_dir("k") / "detect.mcap"
    times = [m.log_time for m in LogReader([side]).messages(topics=[DETECTIONS])]
    frames = [m.log_time for m in LogReader([tmp_path / "s" / "session.mcap"]).messages(
        topics=["/camera/camera/color/image_raw"])]
    assert times == frames[::3]
    run_flow(Session.open(tmp_path / "s"), load_flow(str(flow), ["detect.keyframes=false", "detect.every=4"]), "e",
             quiet=True)
    side = Session.open(tmp_path / "s").run_dir("e") / "detect.mcap"
    assert [m.log_time for m in LogReader([side]).messages(topics=[DETECTIONS])] == frames[::4]


@pytest.mark.parametrize("case", ["missing", "not_a_model", "wrong_shape"])
def test_bad_model_files_are_one_sentence_and_exit_2(tmp_path, case):
    simulate(tmp_path / "s", "swarm", frames=2, seed=0, width=64, height=48, quiet=True)
    path = tmp_path / "model.onnx"
    if case == "not_a_model":
        path.write_bytes(b"\x08\x01this is not a model" * 20)
    elif case == "wrong_shape":
        torch.onnx.export(FixedHead(torch.zeros(1, 3, 1)), torch.zeros(1, 3, 64, 64), str(path), dynamo=False)
    flow = tmp_path / "f.toml"
    flow.write_text(f'[stages.detect]\nbackend = "yolo"\nmodel = "{path}"\n')
    proc = run_cli("run", str(tmp_path / "s"), "--flow", str(flow))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert {"missing": "does not exist", "not_a_model": "not an ONNX model",
            "wrong_shape": "matches neither"}[case] in lines[0]


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def depth_recall(session_root: str, run: str) -> float:
    """Recall at IoU >= 0.5 over ground-truth boxes at least half visible and 32 x 32 pixels."""
    s = Session.open(session_root)
    gt, det = {}, {}
    for m, obj in LogReader(s.log(run)).decoded(topics=["/groundtruth/boxes", DETECTIONS]):
        (gt if m.topic == "/groundtruth/boxes" else det)[m.log_time] = obj
    hits = total = 0
    for t, boxes in gt.items():
        found = [_as_xyxy(d.bbox) for d in det[t].detections]
        for b in boxes.boxes:
            if b.visible_fraction < 0.5 or b.bbox.size_x < 32 or b.bbox.size_y < 32:
                continue
            total += 1
            hits += any(_iou(_as_xyxy(b.bbox), f) >= 0.5 for f in found)
    return hits / total, total


def test_depth_backend_finds_most_objects(tmp_path):
    flow = tmp_path / "d.toml"
    flow.write_text("[stages.detect]\n")
    recalls = []
    for room, seed in (("office", 3), ("conference", 5)):
        simulate(tmp_path / room, room, frames=20, seed=seed, quiet=True)
        run_flow(Session.open(tmp_path / room), load_flow(str(flow)), "d", quiet=True)
        recall, total = depth_recall(str(tmp_path / room), "d")
        assert total >= 20
        recalls.append(recall)
    assert min(recalls) >= 0.7 and np.mean(recalls) >= 0.8, recalls


def _bent_desk(sag: float, height: float = 0.02, seed: int = 0):
    """A 640 x 480 frame of a bare desk 0.8 m away, seen at 45 degrees, its middle raised by
    `sag` metres (falling off as a paraboloid to the corners), an 80 x 80 pixel box `height`
    tall standing on it, depth noise growing with z^2."""
    h, w, f = 480, 640, 525.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ry = (v + 0.5 - h / 2) / f
    z = 0.8 / (np.sqrt(0.5) * ry + np.sqrt(0.5))  # along each ray to the plane n = (0, -1, -1)/sqrt 2, d = 0.8
    x, y = u / w - 0.5, v / h - 0.5
    z = z * (1 - sag * (1 - 4 * (x * x + y * y)) / 0.8)
    box = (u >= 280) & (u < 360) & (v >= 200) & (v < 280)
    z = np.where(box, z * (1 - height / 0.8), z)
    z = z + np.random.default_rng(seed).normal(0, 0.0015 * z * z)
    K = np.array([f, 0, w / 2, 0, f, h / 2, 0, 0, 1.0])
    return np.full((h, w, 3), 200, np.uint8), np.round(z * 1000).astype(np.uint16), K


@pytest.mark.parametrize("sag", [0.0, 0.03])
def test_a_bent_desk_is_background_and_a_low_box_on_it_is_found(sag):
    """A desk 3 cm out of flat (v2 gave spurious boxes at its corners, or the whole image) is
    removed whole; the 2 cm box on it is the one proposal, at its place."""
    boxes, _ = depth_proposals(*_bent_desk(sag), Detect().config)
    assert len(boxes) == 1
    x0, y0, x1, y1 = boxes[0]
    inter = max(0, min(x1, 360) - max(x0, 280)) * max(0, min(y1, 280) - max(y0, 200))
    assert inter / ((x1 - x0) * (y1 - y0) + 80 * 80 - inter) >= 0.8, boxes[0]


def test_opencv_morphology_is_scipy_ndimage_pixel_for_pixel():
    """The detector's erosion, dilation, opening and closing (OpenCV, for speed) against scipy's."""
    mask = ndimage.binary_opening(np.random.default_rng(1).random((120, 160)) > 0.45)
    for n in (1, 2, 3):
        assert np.array_equal(_erode(mask, n), ndimage.binary_erosion(mask, iterations=n))
        assert np.array_equal(_dilate(mask, n), ndimage.binary_dilation(mask, iterations=n))
        assert np.array_equal(_open(mask, n), ndimage.binary_opening(mask, iterations=n))
        assert np.array_equal(_close(mask, n), ndimage.binary_closing(mask, iterations=n))
        assert np.array_equal(_close(~mask, n, border=1), ndimage.binary_closing(~mask, iterations=n, border_value=1))


def test_quantiles_are_numpys_lower_percentiles():
    a = np.random.default_rng(2).normal(size=(1001, 3))
    for q in (0.02, 0.5, 0.97):
        assert np.array_equal(_quantile(a[:, 0], q), np.percentile(a[:, 0], 100 * q, method="lower"))
    assert np.array_equal(_quantile(a, (0.02, 0.98)), np.percentile(a, [2, 98], axis=0, method="lower"))


def _woven_screen_on_a_wall(screen: bool, seed: int = 0):
    """A 640 x 480 frame of a grey wall 2.5 m away, face on, colour noise of 3 grey levels, and
    (`screen`) a 200 x 140 pixel panel flush with it, of the wall's mean colour but woven: a
    fine pattern of +-12 grey levels with a 3-pixel period, as the simulator's polyester screen."""
    h, w, f = 480, 640, 525.0
    rng = np.random.default_rng(seed)
    grey = np.full((h, w), 120.0)
    if screen:
        v, u = np.mgrid[100:240, 220:420]
        grey[100:240, 220:420] += 12 * np.sign(np.sin(2 * np.pi * u / 3.0) * np.sin(2 * np.pi * v / 3.0))
    rgb = np.clip(grey[..., None] + rng.normal(0, 3, (h, w, 3)), 0, 255).astype(np.uint8)
    z = 2.5 + rng.normal(0, 0.0015 * 2.5 * 2.5, (h, w))
    K = np.array([f, 0, w / 2, 0, f, h / 2, 0, 0, 1.0])
    return rgb, np.round(z * 1000).astype(np.uint16), K


def test_a_woven_screen_of_the_walls_colour_is_proposed_and_a_bare_wall_is_not():
    """A screen flush with its wall and of its colour has no depth and no colour of its own, only
    its grain (detect v5 proposed nothing: conference seed 821's screen, 0 of 27 boxes); a bare
    wall with the same colour noise gives no proposal at all."""
    assert len(depth_proposals(*_woven_screen_on_a_wall(False), Detect().config)[0]) == 0
    boxes, _ = depth_proposals(*_woven_screen_on_a_wall(True), Detect().config)
    assert len(boxes) >= 1
    assert max(_iou(tuple(b), (220, 100, 420, 240)) for b in boxes) >= 0.8, boxes


def test_a_white_board_faintly_off_the_walls_colour_is_proposed():
    """A neutral grey board on a beige wall, 0.1 apart in RGB (under colour_threshold 0.12; swarm
    seed 701's white board, never boxed by v6), covering a fifth of the wall: one box on it."""
    h, w, f = 480, 640, 525.0
    rng = np.random.default_rng(3)
    rgb = np.empty((h, w, 3))
    rgb[:] = (117, 116, 110)
    rgb[60:260, 120:400] = (127, 128, 129)
    rgb = np.clip(rgb + rng.normal(0, 3, (h, w, 3)), 0, 255).astype(np.uint8)
    z = 2.5 + rng.normal(0, 0.0015 * 2.5 * 2.5, (h, w))
    K = np.array([f, 0, w / 2, 0, f, h / 2, 0, 0, 1.0])
    boxes, _ = depth_proposals(rgb, np.round(z * 1000).astype(np.uint16), K, Detect().config)
    assert max((_iou(tuple(b), (120, 60, 400, 260)) for b in boxes), default=0.0) >= 0.8, boxes


def test_morphology_and_labelling_in_a_masks_window_match_the_whole_image():
    """The departures and the labelling run on the plane's window (stages/detect.py _window):
    closing, opening and connected components there give the whole image's pixels and boxes."""
    import cv2
    from matlens.stages.detect import _close, _open, _window
    rng = np.random.default_rng(3)
    for _ in range(40):
        mask = np.zeros((120, 160), bool)
        y, x = rng.integers(0, 110), rng.integers(0, 150)
        mask[y:y + rng.integers(3, 60), x:x + rng.integers(3, 80)] = True
        mask &= rng.random(mask.shape) > 0.3
        win = _window(mask, 3)
        assert win[0].start % 2 == 0 and win[1].start % 2 == 0
        whole = _open(_close(mask, 3) & mask, 1)
        part = np.zeros_like(mask)
        part[win] = _open(_close(mask[win], 3) & mask[win], 1)
        assert np.array_equal(part, whole)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=4)
        m, _, wstats, _ = cv2.connectedComponentsWithStats(mask[win].view(np.uint8), connectivity=4)
        wstats[1:, 0] += win[1].start
        wstats[1:, 1] += win[0].start
        assert n == m and np.array_equal(stats[1:], wstats[1:])
    assert _window(np.zeros((8, 8), bool), 3) is None
