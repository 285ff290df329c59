"""The map stage, the oracle, MSCC, the map metrics and export-map, on simulated sessions."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from matlens.flows.analysis import mapmetrics
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.reader import LogReader
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH
from matlens.flows.sim.simulate import simulate
from matlens.schemas import REGISTRY
from matlens.schemas.topics import MATERIALS
from matlens.stages.base import Frame, StageError
from matlens.stages.map import UNLABELLED, Map, smooth_depth
from matlens.stages.oracle import Oracle, material_of
from matlens.stages.voxels import VoxelMap, components, mscc, unpack
from tests.conftest import run_cli

FLOW = """
[stages.oracle]
[stages.map]
pose_topic = "/groundtruth/pose"
snapshot_every = 5
"""
GT = ["/groundtruth/voxels", "/groundtruth/objects"]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("map")
    simulate(root / "kitchen", "kitchen", frames=60, seed=3, width=320, height=240, quiet=True)
    return Session.open(root / "kitchen")


@pytest.fixture(scope="module")
def run(session, tmp_path_factory):
    flow = tmp_path_factory.mktemp("flow") / "oracle-map.toml"
    flow.write_text(FLOW)
    run_flow(session, load_flow(str(flow)), "oracle", quiet=True)
    msgs = {}
    for m in LogReader(session.log("oracle")).messages():
        msgs.setdefault(m.topic, []).append((m.log_time, m))
    return msgs


def _last(msgs, topic):
    return msgs[topic][-1][1].decode()


def test_oracle_keeps_visible_boxes_with_sure_materials(session):
    oracle = Oracle()
    kept = seen = 0
    for m in LogReader([session.mcap]).messages(topics=["/groundtruth/boxes"]):
        gt = m.decode()
        dets, classified, mats, _notes = (o.msg for o in oracle.process(Frame(m.log_time, {"/groundtruth/boxes": gt})))
        assert classified is dets  # the oracle's classes are the ground truth's
        want = [b for b in gt.boxes if b.visible_fraction >= 0.5 and min(b.bbox.size_x, b.bbox.size_y) >= 32]
        assert [d.id for d in dets.detections] == [b.id for b in want]
        for b, d, mat in zip(want, dets.detections, mats.materials):
            assert d.results[0].hypothesis.class_id == b.class_id and mat.detection_id == b.id
            assert mat.label == b.material
            if b.material in MATERIALS:
                assert int(np.argmax(mat.probabilities)) == MATERIALS.index(b.material) and mat.confidence > 0.99
            else:
                assert np.allclose(mat.probabilities, 0.1)
        kept += len(want)
        seen += len(gt.boxes)
    assert 0 < kept < seen  # some boxes are filtered, some kept


def test_map_with_ground_truth_boxes_and_poses_matches_ground_truth(run):
    depth_times = [t for t, _ in run[DEPTH]] if DEPTH in run else None
    voxels = [(t, m.decode()) for t, m in run["/matlens/map/voxels"]]
    assert [v.final for _, v in voxels] == [False] * (len(voxels) - 1) + [True] and len(voxels) >= 3
    # the objects come with each snapshot and the final map, not at every processed frame (map v11)
    assert [t for t, _ in run["/matlens/objects"]] == [t for t, _ in voxels]
    final_time, final = voxels[-1]
    if depth_times:
        assert final_time == max(depth_times)
    assert list(final.classes) == list(MATERIALS) + ["other"] and final.voxel_size == pytest.approx(0.04)
    assert len(final.ijk) == 3 * len(final.labels) == len(final.rgb) and len(final.segments) == len(final.labels)
    labelled = np.asarray(final.labels) != UNLABELLED
    assert 0.02 < labelled.mean() < 0.8  # objects are labelled, walls and floor are not
    assert np.all(np.asarray(final.objects)[labelled] > 0)
    res = mapmetrics.evaluate(final, _last(run, "/matlens/objects"), _last(run, GT[0]), _last(run, GT[1]))
    assert res["observed_objects"] >= 2
    assert res["voxels"]["accuracy"] >= 0.85, res["voxels"]
    assert res["mean_iou"] >= 0.75, [(o["class"], o["iou"]) for o in res["objects"] if o["observed"]]
    assert res["material_accuracy"] == 1.0
    objects = _last(run, "/matlens/objects")
    assert all(o.observations >= 1 and len(o.probabilities) == 10 for o in objects.objects)


def _frames(session, perturb=None):
    """The session's frames as the runner would give them to map, detections from the oracle."""
    oracle = Oracle()
    topics = [DEPTH, COLOR, COLOR_INFO, "/groundtruth/pose", "/groundtruth/boxes"]
    group, t = {}, None
    for m in list(LogReader([session.mcap]).messages(topics=topics)) + [None]:
        if m is None or m.log_time != t:
            if "/groundtruth/boxes" in group:
                dets, _, mats, _notes = (o.msg for o in oracle.process(Frame(t, group)))
                if perturb:
                    perturb(mats)
                yield Frame(t, {**group, "/matlens/detections": dets, "/matlens/materials": mats})
            if m is None:
                return
            group, t = {k: v for k, v in group.items() if k == COLOR_INFO}, m.log_time
        group[m.topic] = m.decode()


def test_noisy_materials_fuse_to_the_majority(session, run):
    rng = np.random.default_rng(0)
    flips = [0, 0]

    def perturb(mats):
        for i, mat in enumerate(mats.materials):
            if mat.label not in MATERIALS:
                continue
            flips[1] += 1
            if rng.uniform() < 0.4:  # a confident wrong answer, 40 % of the time
                flips[0] += 1
                wrong = rng.choice([m for m in MATERIALS if m != mat.label])
                mats.materials[i] = material_of(mat.detection_id, wrong, 6.0)

    stage = Map(pose_topic="/groundtruth/pose", every=1, snapshot_every=0)
    stage.setup()
    for frame in _frames(session, perturb):
        stage.process(frame)
    outs = {o.topic: o.msg for o in stage.finish()}
    assert 0.3 < flips[0] / flips[1] < 0.5
    res = mapmetrics.object_scores(outs["/matlens/map/voxels"], outs["/matlens/objects"], _last(run, GT[0]),
                                   _last(run, GT[1]))
    scored = [o for o in res["objects"] if o["observed"] and o["matched"] and o["material"] in MATERIALS]
    assert len(scored) >= 2
    assert all(o["predicted_material"] == o["material"] for o in scored), scored
    by_id = {o.id: o for o in outs["/matlens/objects"].objects}
    for o in scored:
        fused = by_id[o["matched"]]
        assert fused.observations >= 8 and max(fused.probabilities) > 0.9


def _header(t):
    return REGISTRY.new("std_msgs/msg/Header", frame_id="cam0",
                        stamp=REGISTRY.new("builtin_interfaces/msg/Time", sec=t // 10**9, nanosec=t % 10**9))


def _wall_and_box_frames(n=8, w=320, h=240, f=300.0, margins=None, materials=None, slide=0.6, halo=()):
    """A wall 3 m away filling the view and a 0.4 m square face 2 m away, from n camera positions
    `slide` m apart end to end; its 2D box has a margin of wall all round (`margins[i]` px, 20
    by default) and the material stage calls it `materials[i]` (wood by default) at confidence 8.
    In the frames `halo`, the 6 cm of wall beside the face's right edge read 2.06 m: flying pixels."""
    cx, cy = w / 2, h / 2
    info = REGISTRY.new("sensor_msgs/msg/CameraInfo", height=h, width=w, k=[f, 0, cx, 0, f, cy, 0, 0, 1])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rng = np.random.default_rng(1)
    for i in range(n):
        t = 10**9 * (i + 1)
        shift = slide * (i / (n - 1) - 0.5)        # camera x in the map frame (the face: x -0.2 to 0.2)
        x, y = (u - cx) / f, (v - cy) / f          # ray directions at z = 1
        z = np.full((h, w), 3.0)
        on_box = (np.abs(x * 2.0 + shift) <= 0.2) & (np.abs(y * 2.0) <= 0.2)
        z[on_box] = 2.0
        if i in halo:
            z[(x * 2.06 + shift > 0.2) & (x * 2.06 + shift <= 0.26) & (np.abs(y * 2.06) <= 0.2)] = 2.06
        z = z + rng.normal(0, 0.004, z.shape)
        depth = np.round(z * 1000).astype(np.uint16)
        cols = np.flatnonzero(on_box.any(0))
        rows = np.flatnonzero(on_box.any(1))
        m = margins[i] if margins else 20
        x1, x2, y1, y2 = max(cols[0] - m, 0), min(cols[-1] + 1 + m, w), max(rows[0] - m, 0), min(rows[-1] + 1 + m, h)
        bbox = REGISTRY.new("vision_msgs/msg/BoundingBox2D", center=REGISTRY.new(
            "vision_msgs/msg/Pose2D", position=REGISTRY.new("vision_msgs/msg/Point2D", x=(x1 + x2) / 2, y=(y1 + y2) / 2)),
            size_x=float(x2 - x1), size_y=float(y2 - y1))
        hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose",
                           hypothesis=REGISTRY.new("vision_msgs/msg/ObjectHypothesis", class_id="box", score=1.0))
        dets = REGISTRY.new("vision_msgs/msg/Detection2DArray", header=_header(t), detections=[
            REGISTRY.new("vision_msgs/msg/Detection2D", header=_header(t), results=[hyp], bbox=bbox, id="0")])
        mats = REGISTRY.new("matlens_msgs/msg/MaterialArray", header=_header(t), classes=list(MATERIALS),
                            materials=[material_of("0", materials[i] if materials else "wood", 8.0)])
        pose = REGISTRY.new("geometry_msgs/msg/PoseStamped", header=_header(t), pose=REGISTRY.new(
            "geometry_msgs/msg/Pose", position=REGISTRY.new("geometry_msgs/msg/Point", x=shift, y=0.0, z=0.0),
            orientation=REGISTRY.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)))
        img = REGISTRY.new("sensor_msgs/msg/Image", header=_header(t), height=h, width=w, encoding="16UC1", step=2 * w,
                           data=depth.view(np.uint8).reshape(-1))
        yield Frame(t, {DEPTH: img, COLOR_INFO: info, "/matlens/slam/trajectory": pose,
                        "/matlens/detections": dets, "/matlens/materials": mats})


@pytest.mark.parametrize("walls", [True, False], ids=["with-wall-planes", "depth-cut-only"])
def test_background_around_a_box_is_not_absorbed(walls):
    stage = Map(every=1, snapshot_every=0, **({} if walls else {"wall_fraction": 1.0}))
    stage.setup()
    for frame in _wall_and_box_frames():
        stage.process(frame)
    vox = {o.topic: o.msg for o in stage.finish()}["/matlens/map/voxels"]
    centres = (np.asarray(vox.ijk).reshape(-1, 3) + 0.5) * vox.voxel_size
    labels = np.asarray(vox.labels)
    wood = labels == MATERIALS.index("wood")
    assert np.all(labels[centres[:, 2] > 2.5] == UNLABELLED)   # not one wall voxel taken
    assert np.all(np.abs(centres[wood, 2] - 2.0) < 0.1)
    face = (np.abs(centres[:, 2] - 2.0) < 0.1)
    assert wood.sum() >= 0.9 * face.sum() and face.sum() >= 80  # the face: about (0.4 / 0.04)^2 voxels
    assert set(np.unique(labels)) == {UNLABELLED, MATERIALS.index("wood")}


def test_flying_pixels_beside_an_object_are_carved_by_the_views_that_see_the_wall_through_them():
    """Two of ten views read 6 cm of the wall beside a face as 2.06 m, as a depth edge smoothed
    towards the face does: the same depth cluster as the face, so map v19 labels that strip wood.
    The other views see the wall 3 m away through it (VoxelMap.see_through); map v20 leaves it out
    of the map, and keeps every voxel of the face."""
    def mapped(carve: bool):
        stage = Map(every=1, snapshot_every=0, carve=carve)
        stage.setup()
        for frame in _wall_and_box_frames(n=10, halo=(0, 1)):
            stage.process(frame)
        vox = {o.topic: o.msg for o in stage.finish()}["/matlens/map/voxels"]
        return (np.asarray(vox.ijk).reshape(-1, 3) + 0.5) * vox.voxel_size, np.asarray(vox.labels)

    faces = []
    for carve in (False, True):
        centres, labels = mapped(carve)
        strip = (centres[:, 0] > 0.2) & (centres[:, 0] < 0.27) & (np.abs(centres[:, 2] - 2.06) < 0.03)
        face = (np.abs(centres[:, 0]) < 0.2) & (np.abs(centres[:, 2] - 2.0) < 0.03)
        wood = labels == MATERIALS.index("wood")
        faces.append(face.sum())
        assert face.sum() >= 80 and wood[face].all()
        if not carve:
            assert (strip & wood).sum() >= 5  # the v19 map: the strip is the face's (10 voxels)
        else:
            assert strip.sum() == 0
    assert faces[0] == faces[1]  # not one voxel of the face carved


def test_see_through_counts_the_voxels_before_the_wall_a_turned_camera_sees():
    """A camera turned on all three axes, away from the origin, sees a wall 3 m along its axis
    (its depth grid reads 3.0 m, but for a strip with no depth). Voxels 1, 2 and 2.95 m along
    its rays and some behind it: the frame saw through exactly those in its view more than two
    voxels before the wall, and not those whose 3 x 3 samples all lack depth. The expected set
    is worked out with the inverse of the 4 x 4 pose (the stage uses R^T (p - t))."""
    from scipy.spatial.transform import Rotation
    vs, w, h, f, stride, sigma = 0.04, 320, 240, 300.0, 2, 0.0045
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [35, -12, 8], degrees=True).as_matrix()
    T[:3, 3] = (1.3, -0.7, 0.4)
    K = np.array([f, 0, w / 2 + 7, 0, f, h / 2 - 5, 0, 0, 1])
    grid = np.full((h // stride, w // stride), 3.0, np.float32)
    grid[:, :20] = 0.0  # no depth on the left
    rng = np.random.default_rng(3)
    rays = np.column_stack([rng.uniform(-0.6, 0.6, 400), rng.uniform(-0.45, 0.45, 400), np.ones(400)])
    cam_pts = np.concatenate([rays * d for d in (1.0, 2.0, 2.95)] + [rays[:50] * -1.0])
    world = cam_pts @ T[:3, :3].T + T[:3, 3]
    vm = VoxelMap(vs, 10**6)
    vm.integrate(world, None, 0)
    vm.see_through(T, K, grid, stride, sigma)
    centres = (unpack(vm.keys) + 0.5) * vs
    cam = (np.linalg.inv(T) @ np.column_stack([centres, np.ones(len(centres))]).T).T[:, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        gu = np.floor((f * cam[:, 0] / z + K[2]) / stride)
        gv = np.floor((f * cam[:, 1] / z + K[5]) / stride)
    inside = (z > 0.1) & (gu >= 0) & (gu < w // stride) & (gv >= 0) & (gv < h // stride)
    some_depth = gu + 1 >= 20  # one of its 3 x 3 samples lies right of the strip
    before = 3.0 > z + np.maximum(2 * vs, 3 * sigma * z * z)
    expected = inside & some_depth & before
    assert expected.sum() > 300 and (inside & ~some_depth).sum() > 10 and (z < 0).sum() > 10
    assert np.array_equal(vm.through == 1, expected) and vm.through.max() == 1


def _cube(origin, n=10):
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return g + np.asarray(origin)


def test_mscc_splits_what_touches_only_at_the_coarse_scale():
    a, b = _cube((0, 0, 0)), _cube((12, 0, 0))          # a gap of two voxels between them
    crumb = np.array([[0, 0, 11], [0, 1, 11]])           # a fragment one voxel above cube a
    ijk = np.concatenate([a, b, crumb])
    assert len(np.unique(components(ijk // 4))) == 1     # one piece at the coarse scale
    assert len(np.unique(components(ijk))) == 3          # three at the fine one
    seg = mscc(ijk, (4, 2, 1), min_voxels=20)
    assert len(np.unique(seg)) == 2
    assert len(np.unique(seg[:len(a)])) == 1 and len(np.unique(seg[len(a):len(a) + len(b)])) == 1
    assert seg[0] != seg[len(a)]
    assert np.all(seg[-2:] == seg[0])                    # the crumb joins the nearest big piece
    assert len(np.unique(mscc(ijk, (4,), min_voxels=20))) == 1


def test_voxel_map_memory_is_bounded():
    vm = VoxelMap(0.04, max_voxels=5000)
    rng = np.random.default_rng(0)
    steady = rng.uniform(0, 1, (2000, 3))                # seen in every keyframe
    for i in range(20):
        vm.integrate(np.concatenate([steady, rng.uniform(-20, 20, (1000, 3))]), None, i)
        assert len(vm) <= 5000 and np.all(np.diff(vm.keys) > 0)  # the lookup relies on sorted, unique keys
    kept = set(vm.keys.tolist())
    assert set(vm.keys_of(steady).tolist()) <= kept


def test_metrics_score_ground_truth_as_perfect_under_a_transform(run):
    gt_vox, gt_obj = _last(run, GT[0]), _last(run, GT[1])
    shift = np.array([7, -3, 2])
    pred = REGISTRY.new("matlens_msgs/msg/VoxelLabels", voxel_size=gt_vox.voxel_size, classes=list(gt_vox.classes),
                        ijk=(np.asarray(gt_vox.ijk).reshape(-1, 3) + shift).reshape(-1), labels=gt_vox.labels,
                        segments=gt_vox.segments, objects=gt_vox.objects, rgb=gt_vox.rgb, final=True)
    T = np.eye(4)
    T[:3, 3] = -shift * gt_vox.voxel_size
    res = mapmetrics.evaluate(pred, gt_obj, gt_vox, gt_obj, T)
    assert res["voxels"]["accuracy"] == 1.0 and res["voxels"]["coverage"] == 1.0
    assert res["mean_iou"] == 1.0 and res["material_accuracy"] == 1.0
    assert res["observed_objects"] == len([o for o in gt_obj.objects if (np.asarray(gt_vox.objects) == o.id).sum() >= 10])
    # without the transform nothing lines up
    off = mapmetrics.evaluate(pred, gt_obj, gt_vox, gt_obj)
    assert off["mean_iou"] < 0.5 and off["voxels"]["accuracy"] < 0.9
    # one object relabelled: accuracy drops by exactly its share of the object voxels
    labels = np.asarray(gt_vox.labels).copy()
    oid = np.asarray(gt_vox.objects)
    first = int(oid[oid > 0][0])
    labels[oid == first] = (labels[oid == first] + 1) % 10
    wrong = REGISTRY.new("matlens_msgs/msg/VoxelLabels", voxel_size=gt_vox.voxel_size, classes=list(gt_vox.classes),
                         ijk=gt_vox.ijk, labels=labels, segments=gt_vox.segments, objects=gt_vox.objects,
                         rgb=gt_vox.rgb, final=True)
    acc = mapmetrics.voxel_accuracy(wrong, gt_vox)["accuracy"]
    assert acc == pytest.approx(1 - (oid == first).sum() / (oid > 0).sum())


def test_an_object_of_no_material_given_one_is_counted(run):
    """other_given_a_material: ground-truth objects whose truth is `other` that the map labels
    one of the ten materials. The oracle's map labels each object its true material: made
    `other` in the truth, the largest object counts; labelled `other` in the map too, it does not."""
    gt_vox, gt_obj = _last(run, GT[0]), _last(run, GT[1])
    pred_vox, pred_obj = _last(run, "/matlens/map/voxels"), _last(run, "/matlens/objects")
    base = mapmetrics.object_scores(pred_vox, pred_obj, gt_vox, gt_obj)
    assert base["other_objects"] == base["other_given_a_material"] == 0
    best = max((o for o in base["objects"] if o["matched"]), key=lambda o: o["iou"])
    assert best["material_probability"] > 0.5 and best["predicted_material"] == best["material"]
    truth = copy.deepcopy(gt_obj)
    next(o for o in truth.objects if o.id == best["id"]).material = "other"
    res = mapmetrics.object_scores(pred_vox, pred_obj, gt_vox, truth)
    assert res["other_objects"] == 1 and res["other_given_a_material"] == 1
    pred = copy.deepcopy(pred_obj)
    next(o for o in pred.objects if o.id == best["matched"]).material = "other"
    assert mapmetrics.object_scores(pred_vox, pred, gt_vox, truth)["other_given_a_material"] == 0


def test_label_precision_sees_labelled_walls_and_floor(run):
    """Ground truth as the map, then its walls and floor labelled too: precision and the false
    labels by structure match a brute-force count (a k-d tree, Chebyshev distance)."""
    from scipy.spatial import cKDTree

    gt_vox, gt_obj = _last(run, GT[0]), _last(run, GT[1])
    partner = {int(o.id): int(o.id) for o in gt_obj.objects}
    clean = mapmetrics.label_scores(gt_vox, gt_vox, partner)
    assert clean["precision"] == 1.0 and clean["accuracy_on_objects"] == 1.0
    assert not any(clean["false"].values())
    ijk, oid = np.asarray(gt_vox.ijk).reshape(-1, 3), np.asarray(gt_vox.objects)
    labels = np.asarray(gt_vox.labels).copy()
    labels[oid == 0] = MATERIALS.index("metal")   # every wall and floor voxel labelled metal
    walls = REGISTRY.new("matlens_msgs/msg/VoxelLabels", voxel_size=gt_vox.voxel_size, classes=list(gt_vox.classes),
                         ijk=gt_vox.ijk, labels=labels, segments=gt_vox.segments, objects=gt_vox.objects,
                         rgb=gt_vox.rgb, final=True)
    res = mapmetrics.label_scores(walls, gt_vox, partner)
    near = cKDTree(ijk[oid > 0]).query(ijk[oid == 0], p=np.inf)[0] <= 1
    far = ijk[oid == 0][~near]
    floor = far[:, 2] <= ijk[oid == 0][:, 2].min() + 1
    assert res["labelled"] == len(ijk)
    assert res["precision"] == pytest.approx(1 - len(far) / len(ijk))
    assert res["false"]["floor"] == floor.sum() > 0
    assert res["false"]["wall"] + res["false"]["ceiling"] == (~floor).sum() > 0
    assert res["false"]["free"] == res["false"]["other_object"] == 0
    assert res["accuracy_on_objects"] < 1.0  # structure voxels beside objects are on-object, and wrong


def test_export_map_writes_the_final_labelled_cloud(session, run, tmp_path):
    out = tmp_path / "map.ply"
    run_cli("export-map", str(session.root), "oracle", "-o", str(out), check=True)
    data = out.read_bytes()
    head, _, body = data.partition(b"end_header\n")
    lines = head.decode().splitlines()
    n = int(next(x for x in lines if x.startswith("element vertex")).split()[-1])
    final = _last(run, "/matlens/map/voxels")
    assert n == len(final.labels) and "comment label 3 glass" in lines and "property uchar label" in lines
    vert = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3), ("label", "u1"), ("object", "<u4"),
                                      ("segment", "<u4")])
    assert len(vert) == n and np.array_equal(vert["label"], np.asarray(final.labels))
    wood = vert["label"] == MATERIALS.index("wood")
    assert np.all(vert["rgb"][wood] == (140, 86, 75))
    assert run_cli("export-map", str(session.root), "nope", "-o", str(out)).returncode == 2


def test_bad_scales_are_refused():
    with pytest.raises(StageError, match="coarse to fine"):
        Map(scales="1,2,4").setup()


def test_a_box_holding_its_pieces_is_not_mapped():
    """The depth detector proposes two touching boxes as one box and as its two pieces: the map
    takes the pieces (else the two objects merge), and nothing scored below min_score."""
    from matlens.stages.detect import detection_array
    from matlens.stages.map import _finest

    header = REGISTRY.new("std_msgs/msg/Header")
    boxes = np.array([[100, 100, 300, 200], [100, 100, 195, 200], [205, 100, 300, 200], [400, 50, 500, 150],
                      [410, 60, 450, 100], [0, 0, 20, 20]], np.float32)
    scores = np.array([0.9, 0.5, 0.5, 0.8, 0.7, 0.2], np.float32)
    dets = detection_array(header, boxes, scores, ["object"] * len(boxes)).detections
    kept = [d.id for d in _finest(dets, 0.3)]
    # the pair's whole box goes; a box with one box inside it (a face on a thing) stays
    assert kept == [dets[i].id for i in (1, 2, 3, 4)]
    assert [d.id for d in _finest(dets, 0.0)] == [dets[i].id for i in (1, 2, 3, 4, 5)]


def test_a_patch_of_wall_is_an_object_only_if_its_colour_departs():
    from matlens.stages.map import _stands_out

    rng = np.random.default_rng(0)
    grey = np.array([95.0, 94.0, 90.0]) + rng.normal(0, 3, (400, 3))
    patch, rest = np.arange(100), np.arange(100, 400)
    assert not _stands_out(grey, patch, rest)
    shaded = grey.copy()
    shaded[patch] *= 0.85                       # the same wall in a corner's shade
    assert not _stands_out(shaded, patch, rest)
    door = grey.copy()
    door[patch] = np.array([52.0, 30.0, 18.0]) + rng.normal(0, 3, (100, 3))
    assert _stands_out(door, patch, rest)
    board = grey.copy()
    board[patch] = np.array([98.0, 98.0, 97.0]) + rng.normal(0, 3, (100, 3))  # off-white on off-white
    assert _stands_out(board, patch, rest)
    dark = grey.copy()
    dark[patch] *= 0.5                          # a black poster on the grey wall
    assert _stands_out(dark, patch, rest)
    assert not _stands_out(door, patch, rest[:40])  # too little wall to compare with


def test_report_lists_the_maps_objects_with_their_true_materials(session, run, tmp_path):
    """`matlens report` on the oracle run: every object it lists sits inside a ground-truth
    object of the material it names (the oracle's boxes carry true materials), and the CSV,
    JSON and Markdown say the same."""
    import csv
    import json

    from matlens.stages.geometry import pose_matrix

    files = {k: tmp_path / f"inv.{k}" for k in ("csv", "md", "png")}
    proc = run_cli("report", str(session.root), "oracle", "--json", "-", "--csv", str(files["csv"]),
                   "--markdown", str(files["md"]), "--plan", str(files["png"]), check=True)
    inv = json.loads(proc.stdout)
    gt = _last(run, GT[1])
    assert len(inv["objects"]) >= 2 and sum(inv["materials"].values()) == len(inv["objects"])
    for o in inv["objects"]:
        p = np.asarray(o["position_m"])
        inside = []
        for g in gt.objects:
            T = pose_matrix(g.bbox.center.position, g.bbox.center.orientation)
            local = (p - T[:3, 3]) @ T[:3, :3]
            half = np.array([g.bbox.size.x, g.bbox.size.y, g.bbox.size.z]) / 2 + 0.08
            if np.all(np.abs(local) <= half):
                inside.append(g.material)
        assert o["material"] in inside, (o, inside)
        assert 0 <= o["first_seen_s"] <= o["last_seen_s"] <= 60 / 30 and o["observations"] >= 1
    rows = list(csv.DictReader(files["csv"].open()))
    assert [int(r["id"]) for r in rows] == [o["id"] for o in inv["objects"]]
    assert [float(r["size_z_m"]) for r in rows] == [o["size_m"][2] for o in inv["objects"]]
    assert "inv-plan.png" not in files["md"].read_text() and "inv.png" in files["md"].read_text()
    assert files["png"].stat().st_size > 5000
    bad = run_cli("report", str(session.root), "nosuchrun")
    assert bad.returncode == 2 and "no run 'nosuchrun'" in bad.stderr


def _room_points(rng, sliver: int):
    """Map-frame points of one view from (0, 0, 0.4) of a room's corner (up +z): the far wall
    x = 4, the floor, `sliver` points of the side wall y = 2 seen only 40 cm long (nothing lies
    beyond it), and a cupboard against the far wall, 1.8 m tall, whose side (y = -1) has the
    floor and its own front beyond it. Returns points and the truth: which are wall."""
    def patch(n, fixed_axis, value, lo, hi):
        p = rng.uniform(lo, hi, (n, 3))
        p[:, fixed_axis] = value + rng.normal(0, 0.005, n)
        return p
    parts = {"far": patch(6000, 0, 4.0, (0, -1.0, 0), (0, 2.0, 2.5)),
             "floor": patch(3000, 2, 0.0, (0.5, -2.0, 0), (4.0, 2.0, 0)),
             "sliver": patch(sliver, 1, 2.0, (3.5, 0, 0), (3.9, 0, 2.5)),
             "cupboard side": patch(300, 1, -1.0, (3.5, 0, 0), (4.0, 0, 1.8)),
             "cupboard front": patch(400, 0, 3.5, (0, -1.5, 0), (0, -1.0, 1.8))}
    pts = np.concatenate(list(parts.values()))
    kind = np.concatenate([[k] * len(v) for k, v in parts.items()])
    return pts, kind


def test_a_wall_seen_only_as_a_sliver_is_a_wall_and_a_cupboard_side_is_not():
    """A side wall seen at a grazing angle in a corner holds 3 % of the view (under
    wall_fraction): it bounds the view, so it is a wall (map v4 took it for an object's part);
    the cupboard's side, as tall and as small, has the room beyond it and is not; the far wall
    is. A later view that shows only 60 points of that side wall still marks them: the wall
    is remembered."""
    rng = np.random.default_rng(3)
    stage = Map()
    stage.setup()
    stage.up = np.array([0.0, 0, 1])
    cam = np.array([0.0, 0, 0.4])
    pts, kind = _room_points(rng, 300)
    assert 0.02 < (kind == "sliver").mean() < 0.05
    wall = stage._walls(pts, cam, kind != "floor") > 0
    kind[(kind == "cupboard side") & (pts[:, 0] > 3.85)] = "corner"  # within the far wall's depth noise
    share = {k: wall[kind == k].mean() for k in np.unique(kind)}
    assert share["far"] > 0.95 and share["sliver"] > 0.95, share
    assert share["cupboard side"] < 0.05 and share["cupboard front"] < 0.05 and share["floor"] == 0, share
    stage.processed += 1
    pts, kind = _room_points(rng, 60)
    wall = stage._walls(pts, cam, kind != "floor") > 0
    side = (kind == "cupboard side") & (pts[:, 0] < 3.85)
    assert wall[kind == "sliver"].mean() > 0.95 and wall[side].mean() < 0.05


def test_a_wall_glimpsed_far_away_does_not_hide_the_wall_later():
    """A first view glimpses the side wall y = 2 past a corner 5 m away: 30 cm of it, at 2 cm
    of depth noise, its fitted heading a few degrees off (here 5). Map v5 remembered that plane;
    a later view along the whole wall then found the wall 10-60 cm before the remembered plane
    and took it for the front of a cupboard: not a wall (office seed 701). A remembered wall now
    holds back only planes no longer than it was seen, and the whole wall is a wall."""
    rng = np.random.default_rng(5)
    stage = Map()
    stage.setup()
    stage.up = np.array([0.0, 0, 1])

    def patch(n, lo, hi):
        return rng.uniform(lo, hi, (n, 3))

    far = patch(6000, (5.0, -2.0, 0), (5.0, 2.0, 2.5))
    x = rng.uniform(4.55, 4.85, 400)
    glimpse = np.stack([x, 2.0 - np.tan(np.radians(5)) * (x - 4.7) + rng.normal(0, 0.02, 400),
                        rng.uniform(0, 2.5, 400)], 1)
    far[:, 0] += rng.normal(0, 0.02, len(far))
    stage._walls(np.concatenate([far, glimpse]), np.array([0.0, 0, 0.4]), np.ones(6400, bool))
    stage.processed += 1
    side = patch(6000, (0.0, 2.0, 0), (4.9, 2.0, 2.5))
    side[:, 1] += rng.normal(0, 0.005, len(side))
    floor = patch(3000, (0.0, 0.0, 0), (4.9, 2.0, 0))
    pts = np.concatenate([side, floor])
    wall = stage._walls(pts, np.array([2.5, 0.5, 0.4]), np.arange(len(pts)) < len(side)) > 0
    assert wall[:len(side)].mean() > 0.95, wall[:len(side)].mean()


def test_a_view_whose_box_is_mostly_wall_votes_little_for_the_material():
    """Five views box the face with 40 px of wall all round (the face is a fifth of the box) and
    call it wood, as the material stage does for a crop that is mostly wall; three tight boxes
    call it cardboard. The face is cardboard: each view's material counts by the share of its
    box that is the object (map v4 counted them alike: wood, 5 to 3)."""
    tight, loose = 2, 40
    margins = [tight, loose, tight, loose, loose, tight, loose, loose]
    materials = ["cardboard" if m == tight else "wood" for m in margins]
    stage = Map(every=1, snapshot_every=0)
    stage.setup()
    for frame in _wall_and_box_frames(margins=margins, materials=materials, slide=0.0):
        stage.process(frame)
    outs = {o.topic: o.msg for o in stage.finish()}
    objects = outs["/matlens/objects"].objects
    assert len(objects) == 1 and objects[0].observations == 8
    assert objects[0].material == "cardboard"
    vox = outs["/matlens/map/voxels"]
    labels = np.asarray(vox.labels)
    assert set(np.unique(labels)) == {UNLABELLED, MATERIALS.index("cardboard")}


def test_an_object_of_an_other_class_is_other_whatever_its_views_say():
    """A screen (the thesis's polyester: none of the ten materials) whose views all say wood is
    `other` once the class head calls it a screen; with `other_classes` empty, or when the class
    is unsure, the views decide."""
    from matlens.stages.map import MapObject
    wood = np.full(len(MATERIALS), 0.01)
    wood[MATERIALS.index("wood")] = 1 - 0.01 * (len(MATERIALS) - 1)

    def screen(class_p: float) -> MapObject:
        obj = MapObject(1, "object")
        for _ in range(5):
            obj.fuse(wood)
            obj.vote({"screen": class_p, "door": 1 - class_p}, 1.0, 1.0)
        return obj

    stage, plain = Map(), Map(other_classes="")
    stage.setup()
    plain.setup()
    assert stage._label_of(screen(0.9))[0] == "other"
    assert plain._label_of(screen(0.9))[0] == "wood"
    assert stage._label_of(screen(0.4))[0] == "wood"  # a screen at 0.4, a door at 0.6: no screen


def test_an_object_whose_views_are_all_unsure_is_other_however_many_there_are():
    """Thirty views that each lean to metal at 0.35 (what a material head taught to be unsure of
    a fibre chair says) multiply to a fused metal near 1; no view was sure, so the object is
    `other` (map v13 called it metal). Views sure of wood, and views split 3 to 1 between sure
    wood and sure metal, keep wood."""
    from matlens.stages.map import MapObject

    def view(lean: dict) -> np.ndarray:
        p = np.full(len(MATERIALS), (1 - sum(lean.values())) / (len(MATERIALS) - len(lean)))
        for name, v in lean.items():
            p[MATERIALS.index(name)] = v
        return p

    def label(views: list[np.ndarray]) -> tuple[str, float]:
        obj = MapObject(1, "object")
        for v in views:
            obj.fuse(v)
        name, p = stage._label_of(obj)
        return name, float(p.max())

    stage = Map()
    stage.setup()
    unsure = label([view({"metal": 0.35})] * 30)
    assert unsure[0] == "other" and unsure[1] > 0.99
    assert label([view({"wood": 0.9})] * 30)[0] == "wood"
    split = [view({"wood": 0.9}), view({"wood": 0.9}), view({"wood": 0.9}), view({"metal": 0.9})] * 8
    assert label(split)[0] == "wood"


def test_the_views_of_an_object_seen_again_as_a_duplicate_count_for_it():
    """Random 701's refrigerator was two map objects on the same voxels (27 and 20 views, both named
    refrigerator): the map shows the one seen more, whose views' mean metal was 0.49, so `other`;
    the other one's views (0.70) were dropped with it. Map v18 pools the materials of a duplicate
    the class head names the same: metal. A duplicate named otherwise (a chair under a desk) is
    another thing, and its views do not count."""
    from matlens.schemas import REGISTRY
    from matlens.stages.map import MapObject
    from matlens.stages.voxels import pack
    stage = Map()
    stage.setup()
    block = np.array([(x, y, z) for x in range(10) for y in range(10) for z in range(20)])
    for frame in range(3):
        stage.vmap.integrate((block + 0.5) * stage.vmap.voxel_size, np.full((len(block), 3), 90.0), frame,
                             np.zeros(len(block), bool))
    keys = np.sort(pack(block))

    def seen(views: int, metal: float, cls: str, part: np.ndarray) -> MapObject:
        obj = MapObject(len(stage.objects) + 1, "object")
        p = np.full(len(MATERIALS), (1 - metal) / (len(MATERIALS) - 1))
        p[MATERIALS.index("metal")] = metal
        for _ in range(views):
            obj.add(part, keys, np.zeros(3))
            obj.fuse(p)
            obj.vote({cls: 0.9}, 1.0, 1.0)
        return obj

    def material(*others) -> str:
        stage.objects = [seen(27, 0.45, "refrigerator", keys)] + [seen(*o) for o in others]
        kept = stage.confirmed()
        assert list(kept) == [0]  # the others are duplicates, not shown
        return stage._object_array(REGISTRY.new("std_msgs/msg/Header"), kept).objects[0].material

    assert material() == "other"
    assert material((20, 0.70, "refrigerator", keys[:1500])) == "metal"
    assert material((20, 0.05, "chair", keys[:1500])) == "other"


def test_floor_out_of_the_floor_band_is_not_filled_with_what_stands_on_it():
    """A box on the floor, and beside it a patch of floor that is not structure (slam's poses tilt
    the floor out of its band: office 701's default flow gave a robot 635 voxels of floor). The
    patch and the box are one segment, mostly the box's, so propagation filled the patch with the
    box's material (map v18). Map v19 fills no voxel on the floor: the patch stays unlabelled, the
    box keeps all of its voxels."""
    from matlens.stages.map import CLASSES, MapObject
    from matlens.stages.voxels import pack
    stage = Map()
    stage.setup()
    vs = stage.vmap.voxel_size
    stage.up, stage.cam_pos = np.array([0.0, 0.0, 1.0]), [np.array([0.0, 0.0, 0.3])]
    floor = np.array([(x, y, 0) for x in range(40) for y in range(40)])
    patch = (floor[:, 0] >= 20) & (floor[:, 0] < 35) & (floor[:, 1] >= 10) & (floor[:, 1] < 20)
    box = np.array([(x, y, z) for x in range(10, 20) for y in range(10, 20) for z in range(1, 11)])
    pts = np.concatenate([floor, box]) * vs + [0.5 * vs, 0.5 * vs, 0.01]  # the floor's points 1 cm up
    structure = np.concatenate([~patch, np.zeros(len(box), bool)])
    stage.heights += np.bincount(stage._height_bins(pts), minlength=len(stage.heights))
    for frame in range(3):
        stage.vmap.integrate(pts, np.full((len(pts), 3), 120.0), frame, structure)
    obj = MapObject(1, "object")
    wood = np.full(len(MATERIALS), 0.01)
    wood[MATERIALS.index("wood")] = 1 - 0.01 * (len(MATERIALS) - 1)
    for _ in range(3):
        obj.add(np.sort(pack(box)), np.sort(pack(np.concatenate([floor, box]))), box.mean(0) * vs)
        obj.fuse(wood)
    stage.objects = [obj]
    ijk, labels, *_ = stage.labelled(stage.confirmed())
    at = {tuple(v): int(lab) for v, lab in zip(ijk, labels)}
    assert all(at[tuple(v)] == CLASSES.index("wood") for v in box)
    assert all(at[tuple(v)] == UNLABELLED for v in floor[patch])


def test_a_first_axis_run_is_every_voxel_with_that_first_coordinate():
    """The plain-structure test reads the voxels near an object from one run of the sorted keys
    (stages/voxels.py first_axis_run): exactly those whose first coordinate is in range."""
    from matlens.stages.voxels import first_axis_run, pack, unpack
    keys = np.unique(pack(np.random.default_rng(0).integers(-50, 50, (5000, 3))))
    first = unpack(keys)[:, 0]
    for lo, hi in ((-10, 5), (-60, -40), (49, 60), (0, 0), (-50, 49)):
        run = first_axis_run(keys, lo, hi)
        assert np.array_equal(np.arange(run.start, run.stop), np.flatnonzero((first >= lo) & (first <= hi)))


def test_dilated_rows_are_the_members_and_their_26_neighbours():
    """The plain-structure test's free structure leaves out what objects hold or touch
    (stages/voxels.py dilated_rows): checked against a dense 3 x 3 x 3 dilation."""
    from scipy import ndimage
    from matlens.stages.voxels import dilated_rows, pack, rows_in, unpack
    rng = np.random.default_rng(1)
    keys = np.unique(pack(rng.integers(-20, 20, (20000, 3))))
    members = np.concatenate([keys[rng.integers(0, len(keys), 300)], pack(rng.integers(-25, 25, (50, 3)))])
    grid = np.zeros((52, 52, 52), bool)
    grid[tuple((unpack(members) + 26).T)] = True
    dense = ndimage.binary_dilation(grid, np.ones((3, 3, 3), bool))
    assert np.array_equal(dilated_rows(keys, members), dense[tuple((unpack(keys) + 26).T)])
    assert np.array_equal(rows_in(keys, members), np.searchsorted(keys, members[np.isin(members, keys)]))


def test_a_door_is_lifted_without_the_wall_its_box_takes_in():
    """A box drawn around a brown door on a grey wall, with a margin of wall on each side: the
    flush object lifted from it is the door's voxels (stages/map.py, `flush_trim`), not the box's;
    without the trim it is the whole box."""
    from matlens.schemas import REGISTRY
    from matlens.stages.map import _nearer
    from matlens.stages.voxels import pack
    rng = np.random.default_rng(4)
    pv, pu = (a.reshape(-1) for a in np.mgrid[0:60, 0:80])
    door = (pu >= 25) & (pu < 45) & (pv >= 6) & (pv < 56)
    rgb = np.where(door[:, None], [52.0, 30.0, 18.0], [95.0, 94.0, 90.0]) + rng.normal(0, 3, (len(pu), 3))
    z = np.full(len(pu), 2.0)
    pkeys = pack(np.floor(np.stack([(pu - 40) * 0.01, (pv - 30) * 0.01, z], 1) / 0.04))
    walls, on_floor = np.ones(len(pu), np.int64), np.zeros(len(pu), bool)
    box = REGISTRY.new("vision_msgs/msg/BoundingBox2D", size_x=32.0, size_y=60.0)
    box.center.position.x, box.center.position.y = 35.0, 30.0     # pixels 19-51: 6 of wall each side
    inside = (pu >= 19) & (pu < 51)
    trimmed, whole = Map(), Map(flush_trim=False)
    for stage in (trimmed, whole):
        stage.setup()
    lifted = trimmed._lift(box, z, pu, pv, walls, on_floor, pkeys, rgb)
    cells, which = np.unique(pkeys[inside], return_inverse=True)  # judged per voxel: the door's are mostly door
    share = np.bincount(which, door[inside]) / np.bincount(which)
    assert set(cells[share > 0.5]) <= set(pkeys[lifted]) <= set(cells[share >= 0.5])
    assert set(whole._lift(box, z, pu, pv, walls, on_floor, pkeys, rgb)) == set(np.flatnonzero(inside))
    near = _nearer(rgb, np.flatnonzero(inside), np.median(rgb[inside], 0), np.median(rgb[~inside], 0))
    assert (near == door[inside]).mean() > 0.99


def test_a_pale_board_is_lifted_without_the_wall_where_pixel_noise_is_as_large_as_its_departure():
    """A pale grey board on an off-white wall (swarm seed 702's white board: 0.008 apart in hue), with
    the renders' pixel noise, in a box with a voxel of wall on each side: the flush trim judges each
    voxel by its points' mean colour (map v15), so the lifted voxels are the board's. Judged point by
    point, nearly every voxel of the margin had a point nearer the board, and the object took in
    the wall around it (swarm 702: 176 of its 307 voxels wall, then judged plain wall)."""
    from matlens.schemas import REGISTRY
    from matlens.stages.voxels import pack
    rng = np.random.default_rng(5)
    pv, pu = (a.reshape(-1) for a in np.mgrid[0:60, 0:80])
    board = (pu >= 24) & (pu < 56) & (pv >= 8) & (pv < 52)  # on voxel edges: 4 x 4 pixels a voxel
    rgb = np.where(board[:, None], [158.0, 160.0, 163.0], [150.0, 150.0, 145.0]) + rng.normal(0, 8, (len(pu), 3))
    z = np.full(len(pu), 2.0)
    pkeys = pack(np.floor(np.stack([(pu - 40) * 0.01, (pv - 32) * 0.01, z], 1) / 0.04))
    walls, on_floor = np.ones(len(pu), np.int64), np.zeros(len(pu), bool)
    box = REGISTRY.new("vision_msgs/msg/BoundingBox2D", size_x=40.0, size_y=52.0)
    box.center.position.x, box.center.position.y = 40.0, 30.0  # pixels 20-60 x 4-56: 4 of wall each side
    inside = (pu >= 20) & (pu < 60) & (pv >= 4) & (pv < 56)
    stage = Map()
    stage.setup()
    lifted = set(pkeys[stage._lift(box, z, pu, pv, walls, on_floor, pkeys, rgb)])
    on_board, margin = set(pkeys[board]), set(pkeys[inside & ~board])
    assert len(lifted & on_board) >= 0.95 * len(on_board)
    assert len(lifted & margin) <= 0.2 * len(margin)


def test_an_unnamed_strip_of_wall_must_stand_out_more_than_a_named_door():
    """Two patches of one wall, 0.0047 apart in hue from it (the light's hue moves across a wall):
    shown when the class head names it (a door), left out when it names nothing (stages/map.py
    _PlainStructure: HUE, HUE_UNNAMED)."""
    from matlens.stages.map import MapObject
    from matlens.stages.voxels import pack
    stage = Map()
    stage.setup()
    vs = stage.vmap.voxel_size
    wall = np.array([(x, 0, z) for x in range(60) for z in range(30)])
    strip = (wall[:, 0] >= 20) & (wall[:, 0] < 35) & (wall[:, 2] >= 5) & (wall[:, 2] < 25)
    rgb = np.where(strip[:, None], [122.0, 120.0, 114.0], [120.0, 120.0, 115.0])
    keys = pack(wall)
    for frame in range(3):
        stage.vmap.integrate((wall + 0.5) * vs, rgb, frame, np.ones(len(wall), bool))
    for named in (True, False):
        obj = MapObject(1, "object")
        for _ in range(3):
            obj.add(np.sort(keys[strip]), np.sort(keys), np.zeros(3))
            obj.vote({"door": 0.9} if named else {}, 1.0, 1.0)
        stage.objects = [obj]
        assert (0 in stage.confirmed()) == named


def _first_shown(wall: np.ndarray, rgb: np.ndarray, parts: list[tuple[np.ndarray, str]]) -> bool:
    """Whether the map shows the first of `parts` (masks of the voxels `wall`, each an object
    that class `name` was voted for, over three views) once the wall is seen in colours `rgb`."""
    from matlens.stages.map import MapObject
    from matlens.stages.voxels import pack
    stage = Map()
    stage.setup()
    for frame in range(3):
        stage.vmap.integrate((wall + 0.5) * stage.vmap.voxel_size, rgb, frame, np.ones(len(wall), bool))
    keys = pack(wall)
    stage.objects = []
    for oid, (part, name) in enumerate(parts, 1):
        obj = MapObject(oid, "object")
        for _ in range(3):
            obj.add(np.sort(keys[part]), np.sort(keys), np.zeros(3))
            obj.vote({name: 0.9}, 1.0, 1.0)
        stage.objects.append(obj)
    return 0 in stage.confirmed()


WALL_GREY = np.array([155.0, 155.0, 147.0])


def test_a_wall_in_shade_is_no_object_but_a_dark_poster_is():
    """A patch of wall 1.67 times darker than the lit wall around it (random 701's corner) is
    plain wall, named a cupboard or not; one twice as dark (a dark poster) is an object
    (stages/map.py _PlainStructure.BRIGHTER)."""
    wall = np.array([(x, 0, z) for x in range(60) for z in range(30)])
    patch = (wall[:, 0] >= 20) & (wall[:, 0] < 35) & (wall[:, 2] >= 5) & (wall[:, 2] < 25)
    for darker, shown in ((1.67, False), (2.0, True)):
        rgb = np.where(patch[:, None], WALL_GREY / darker, WALL_GREY)
        assert _first_shown(wall, rgb, [(patch, "cupboard")]) == shown


def test_a_patch_whose_wall_is_free_only_beyond_a_metre_is_judged_against_that_wall():
    """Another object takes the wall for 1.7 m beside a dark poster: the poster is compared
    with the free wall beyond (within _PlainStructure.REACH, 2 m), not taken for plain wall for
    want of any near it; the same patch in the wall's own colour is plain wall (map v12)."""
    wall = np.array([(x, 0, z) for x in range(110) for z in range(30)])
    poster, beside = wall[:, 0] < 30, (wall[:, 0] >= 30) & (wall[:, 0] < 73)
    for darker, shown in ((2.0, True), (1.0, False)):
        rgb = np.where(poster[:, None], WALL_GREY / darker, WALL_GREY)
        assert _first_shown(wall, rgb, [(poster, "poster"), (beside, "poster")]) == shown


def test_a_door_whose_wall_strips_of_wall_took_is_judged_against_them_once_they_are_plain_wall():
    """Detections of the strips of wall on both sides of a door (kitchen 701's long drive: 16 and
    18 views, named doors) took all of its wall within 2 m: the free wall is over 2 m off, past
    _PlainStructure.REACH. The far strip has free wall beside it and is judged plain wall; its
    voxels then count as free wall, and the door is judged against them (map v16): shown when
    brown, plain wall in the wall's own colour. Map v15 took it for plain wall either way."""
    wall = np.array([(x, 0, z) for x in range(160) for z in range(30)])
    door = (wall[:, 0] >= 40) & (wall[:, 0] < 60) & (wall[:, 2] < 25)
    left, right = (wall[:, 0] < 60) & ~door, (wall[:, 0] >= 60) & (wall[:, 0] < 110)  # left: over the door too
    for colour, shown in (([58.0, 42.0, 19.0], True), (WALL_GREY, False)):
        rgb = np.where(door[:, None], colour, WALL_GREY)
        assert _first_shown(wall, rgb, [(door, "door"), (left, "door"), (right, "door")]) == shown


def test_a_narrow_face_of_a_grey_refrigerator_is_its_side_but_a_strip_of_wall_is_wall():
    """A frame of a wide wall and, at its end, a tall face 0.7 m wide that bounds the view (a
    refrigerator's side at the image's edge). Its colour 0.02 apart in hue from the wall's (kitchen
    701's grey refrigerator: 0.019-0.024 over the long drive) makes it no wall, so it is not
    remembered as one (map v17, NARROW_HUE 0.016; 0.025 took it for a wall, and the refrigerator for
    plain wall); 0.01 apart (the conference room's strips of wall: 0.008-0.011) it is wall."""
    rng = np.random.default_rng(0)
    x, z = np.meshgrid(np.arange(-2.0, 1.5, 0.02), np.arange(0.0, 2.5, 0.02))
    back = np.stack([x.ravel(), np.full(x.size, 3.0), z.ravel()], 1)
    y, z = np.meshgrid(np.arange(2.3, 3.0, 0.02), np.arange(0.0, 1.8, 0.02))
    side = np.stack([np.full(y.size, 1.5), y.ravel(), z.ravel()], 1)
    pts = np.concatenate([back, side]) + rng.normal(0, 0.003, (len(back) + len(side), 3))
    for hue, wall in ((0.02, False), (0.01, True)):
        step = hue * (WALL_GREY.sum() + 3) / np.sqrt(2)  # red up, green down: this far apart in rg-chromaticity
        rgb = np.concatenate([np.tile(WALL_GREY, (len(back), 1)), np.tile(WALL_GREY + [step, -step, 0], (len(side), 1))])
        stage = Map()
        stage.setup()
        stage.up = np.array([0.0, 0.0, 1.0])
        flags = stage._walls(pts, np.array([0.0, 0.0, 0.5]), np.ones(len(pts), bool), rgb)
        assert (flags[:len(back)] > 0).all()
        assert ((flags[len(back):] > 0).mean() > 0.9) == wall
        assert len(stage.walls) == 1 + wall  # only walls are remembered


def test_a_patch_of_wall_named_a_solid_thing_must_stand_out_more_than_one_named_a_flat_thing():
    """A patch of wall 0.006 apart in hue from it (random 701's corner came 0.002-0.005): an
    object when the class head calls it a door (a flat thing may lie flush with a wall), plain
    wall when it calls it a cupboard, which would stand out of the wall (map v13: HUE_SOLID)."""
    wall = np.array([(x, 0, z) for x in range(60) for z in range(30)])
    patch = (wall[:, 0] >= 20) & (wall[:, 0] < 35) & (wall[:, 2] >= 5) & (wall[:, 2] < 25)
    step = 0.006 * (WALL_GREY.sum() + 3) / np.sqrt(2)  # red up, green down: this far apart in rg-chromaticity
    rgb = np.where(patch[:, None], WALL_GREY + [step, -step, 0.0], WALL_GREY)
    for cls, shown in (("door", True), ("cupboard", False)):
        assert _first_shown(wall, rgb, [(patch, cls)]) == shown


def test_smoothed_depth_is_the_windowed_inverse_depth_mean():
    """smooth_depth against scipy's uniform filter (the oracle): the inverse-depth mean of the
    valid pixels of each 5 x 5 window, mirrored at the border, a pixel 4 sigma off its mean or
    with under half its window valid dropped. A slanted plane keeps its depth; a step is cut."""
    from scipy import ndimage

    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:120, 0:160]
    z = (1.0 / (0.5 + 0.001 * u + 0.0005 * v)).astype(np.float32)  # a plane: linear in inverse depth
    z[:, 100:] = 3.0                                                   # a step to a far wall
    z[rng.random(z.shape) < 0.2] = 0.0                                 # holes
    z[:30, :30] = 0.0                                                  # a corner without depth
    sigma = 0.002
    valid = z > 0
    inv = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0)
    weight = ndimage.uniform_filter(valid.astype(np.float64), 5, mode="reflect")
    mean = ndimage.uniform_filter(inv, 5, mode="reflect") / np.maximum(weight, 1e-6)
    margin = np.abs(np.abs(inv - mean) - 4 * sigma) < 1e-5  # a pixel this near the cut may go either way
    keep = valid & (weight >= 0.5) & (np.abs(inv - mean) < 4 * sigma)
    out = smooth_depth(z, 5, sigma)
    assert np.array_equal(out > 0, keep) or np.array_equal((out > 0)[~margin], keep[~margin])
    np.testing.assert_allclose(out[keep], 1.0 / mean[keep], rtol=1e-5)
    plane = keep & (u < 95) & (u > 2) & (v > 2) & (v < 117)
    np.testing.assert_allclose(out[plane], z[plane], rtol=5e-3)  # holes make a window lopsided
    assert not (out[:, 98:102] > 0).any() and keep[:, 103:].mean() > 0.5  # the step is cut, the wall kept
