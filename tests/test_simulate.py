"""The synthetic rover: deterministic sessions whose ground truth agrees with itself."""

from __future__ import annotations

import json
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from matlens.flows.log.reader import LogReader
from matlens.flows.log.summary import summarize
from matlens.flows.sim.render import BASELINE, DISPARITY_SIGMA, STEREO_F, SUBPIXEL, Camera, Renderer, part_mesh
from matlens.flows.sim.room import INVENTORIES, ROOMS, build_room
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH
from matlens.flows.sim.simulate import simulate
from matlens.schemas.topics import MATERIALS, OTHER
from matlens.stages.geometry import pose_matrix
from tests.conftest import ROOT, run_cli

W, H = 320, 240


def _payloads(path: Path) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time, bytes(m.data)) for m in LogReader([path]).messages()]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short conference session at 320x240 (the rover drives out along its loop and backs up)."""
    out = tmp_path_factory.mktemp("sim") / "conference"
    simulate(out, "conference", frames=24, seed=4, width=W, height=H, quiet=True)
    return out / "session.mcap"


@pytest.fixture(scope="module")
def frames(session):
    """Per frame: decoded colour, depth, instances, boxes and pose."""
    out: dict[int, dict] = {}
    for m, obj in LogReader([session]).decoded():
        out.setdefault(m.log_time, {})[m.topic] = obj
    return [out[t] for t in sorted(out)]


def _array(img, dtype):
    return img.data.view(dtype).reshape(img.height, img.width, -1).squeeze()


def _pose_matrix(pose) -> np.ndarray:
    return pose_matrix(pose.position, pose.orientation)


def test_same_seed_same_bytes_in_one_or_two_processes(tmp_path):
    simulate(tmp_path / "a", "kitchen", frames=10, seed=9, width=96, height=72, workers=1, quiet=True)
    simulate(tmp_path / "b", "kitchen", frames=10, seed=9, width=96, height=72, workers=2, quiet=True)
    simulate(tmp_path / "c", "kitchen", frames=10, seed=10, width=96, height=72, workers=1, quiet=True)
    a, b, c = (_payloads(tmp_path / x / "session.mcap") for x in "abc")
    assert len(a) == 10 * 8 + 3 and a == b  # 8 channels per frame (with /tf), 3 latched
    differ = {topic for (topic, _, da), (_, _, dc) in zip(a, c) if da != dc}
    assert {COLOR, DEPTH, "/groundtruth/objects", "/groundtruth/pose"} <= differ


def test_rooms_differ_by_seed_and_hold_their_inventory():
    for name in ROOMS[:-1]:
        room = build_room(name, 0)
        counts = Counter((o.cls, o.material) for o in room.objects)
        _, items = INVENTORIES[name]
        expected = Counter()
        for cls, mat, n in items:
            expected[(cls, mat if mat in MATERIALS else OTHER)] += n
        assert counts == expected, name
        other = build_room(name, 1)
        assert any(np.linalg.norm(a.position - b.position) > 0.05 for a, b in zip(room.objects, other.objects))
    assert len({len(build_room("random", s).objects) for s in range(6)}) > 1


def test_session_lists_every_channel_and_passes_rerun_check(session):
    proc = run_cli("info", "--json", str(session), check=True)
    (info,) = json.loads(proc.stdout)
    topics = {c["topic"]: c["count"] for c in info["channels"]}
    for topic in (COLOR, DEPTH, COLOR_INFO, "/camera/camera/aligned_depth_to_color/camera_info",
                  "/groundtruth/pose", "/groundtruth/boxes", "/groundtruth/instances"):
        assert topics[topic] == 24, topic
    assert topics["/tf_static"] == topics["/groundtruth/objects"] == topics["/groundtruth/voxels"] == 1
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    check = subprocess.run([rerun, "mcap", "check", str(session)], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0 and "error" not in check.stdout.lower(), check.stdout


def test_ground_truth_objects_match_the_room(session, frames):
    objects = frames[0]["/groundtruth/objects"]
    room = build_room("conference", 4)
    assert len(objects.objects) == len(room.objects) == 25
    for msg, obj in zip(objects.objects, room.objects):
        assert (msg.id, msg.class_id, msg.material) == (obj.id, obj.cls, obj.material)
        assert np.allclose([msg.bbox.size.x, msg.bbox.size.y, msg.bbox.size.z], obj.size)
        if obj.material in MATERIALS:
            assert objects.classes[int(np.argmax(msg.probabilities))] == obj.material
        else:
            assert not np.asarray(msg.probabilities).any()
    chairs = [m for m in objects.objects if m.class_id == "chair"]
    assert chairs and all(m.material == OTHER for m in chairs)  # fiber is not one of the ten


def test_boxes_are_the_extent_of_instance_pixels(frames):
    checked = 0
    for f in frames:
        inst = _array(f["/groundtruth/instances"], np.uint16)
        boxes = {int(b.id): b for b in f["/groundtruth/boxes"].boxes}
        ids = set(np.unique(inst).tolist()) - {0}
        assert ids == set(boxes)
        for oid, b in boxes.items():
            ys, xs = np.nonzero(inst == oid)
            c, sx, sy = b.bbox.center.position, b.bbox.size_x, b.bbox.size_y
            assert (c.x - sx / 2, c.x + sx / 2, c.y - sy / 2, c.y + sy / 2) == (xs.min(), xs.max() + 1, ys.min(), ys.max() + 1)
            assert 0 < b.visible_fraction <= 1
            checked += 1
    assert checked > 20


def test_depth_lies_on_the_object_surfaces_within_the_noise_model(frames):
    """Back-project valid depth of each object's pixels with the ground-truth pose: it must lie on
    that object's mesh, off by no more than the D435 noise model allows."""
    room = build_room("conference", 4)
    scenes = {}
    for obj in room.objects:
        scene = o3d.t.geometry.RaycastingScene()
        for part in obj.parts:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(part_mesh(obj, part)))
        scenes[obj.id] = scene
    fb = STEREO_F * W / 640 * BASELINE
    errors, limits, sigmas, glass_valid, glass_total = [], [], [], 0, 0
    for f in frames[::4]:
        info = f[COLOR_INFO]
        fx, fy, cx, cy = info.k[0], info.k[4], info.k[2], info.k[5]
        depth = _array(f[DEPTH], np.uint16).astype(np.float64) / 1000
        inst = _array(f["/groundtruth/instances"], np.uint16)
        T = _pose_matrix(f["/groundtruth/pose"].pose)
        for obj in room.objects:
            mask = inst == obj.id
            if obj.material == "glass":
                glass_total += int(mask.sum())
                glass_valid += int((mask & (depth > 0)).sum())
                continue
            v, u = np.nonzero(mask & (depth > 0))
            if len(u) == 0:
                continue
            z = depth[v, u]
            pc = np.stack([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z], 1)
            pw = pc @ T[:3, :3].T + T[:3, 3]
            dist = scenes[obj.id].compute_distance(o3d.core.Tensor(pw.astype(np.float32))).numpy()
            ray_cos = z / np.linalg.norm(pc, axis=1)
            errors.append(dist)
            # 4 sigma of disparity noise plus sub-pixel and 1 mm quantisation, along the ray
            sigma = z**2 * DISPARITY_SIGMA / fb / ray_cos
            sigmas.append(sigma)
            limits.append(4 * sigma + (z**2 * SUBPIXEL / fb + 0.001) / ray_cos)
    err, lim, sig = np.concatenate(errors), np.concatenate(limits), np.concatenate(sigmas)
    assert len(err) > 5000
    assert np.mean(err <= lim) > 0.995
    assert 0.4 < np.median(err / sig) < 1.0  # |gaussian| has median 0.67 sigma: noise as modelled, no bias
    if glass_total:
        assert glass_valid / glass_total < 0.5  # glass mostly returns nothing


def test_each_frame_draws_noise_of_its_own(frames):
    """Depth noise that repeats between frames at a shifted offset is a pattern that moves with no
    motion of the camera, and odometry follows it (the old noise bank: 0.57 cm along the motion).
    Frames at one pose: their disparity noise is uncorrelated at every shift up to 16 pixels, and
    the same frame index renders the same bytes."""
    camera = Camera.d435(160, 120)
    renderer = Renderer(build_room("conference", 4), camera, 4)
    T = _pose_matrix(frames[0]["/groundtruth/pose"].pose)
    fb = STEREO_F * camera.width / 640 * BASELINE

    def disparity_noise(i):
        f = renderer.render(T, i, 1.0)
        ok = (f.depth_mm > 0) & (f.depth_true > 0)
        r = np.where(ok, fb / np.where(ok, f.depth_mm / 1000, 1) - fb / np.where(ok, f.depth_true, 1), 0.0)
        ok &= np.abs(r) < 6 * DISPARITY_SIGMA  # not glass, whose wrong returns lie where the glass is
        return np.where(ok, r - r[ok].mean(), 0.0), f

    noise = [disparity_noise(i) for i in range(5)]
    assert 0.5 * DISPARITY_SIGMA < noise[0][0][noise[0][0] != 0].std() < 2 * DISPARITY_SIGMA
    again = renderer.render(T, 3, 1.0)
    assert np.array_equal(again.depth_mm, noise[3][1].depth_mm) and np.array_equal(again.rgb, noise[3][1].rgb)
    shifts = np.r_[0:17, -16:0]
    for i in range(5):
        for j in range(i + 1, 5):
            a, b = noise[i][0], noise[j][0]
            corr = np.fft.irfft2(np.fft.rfft2(a).conj() * np.fft.rfft2(b), a.shape)
            corr /= np.sqrt((a * a).sum() * (b * b).sum())
            assert np.abs(corr[np.ix_(shifts, shifts)]).max() < 0.1, (i, j)


def test_short_drive_respects_limits_and_returns_to_start(frames):
    _check_drive([_pose_matrix(f["/groundtruth/pose"].pose) for f in frames], 1 / 30)


def test_long_drive_closes_the_loop(tmp_path):
    simulate(tmp_path / "loop", "swarm", frames=50, seed=2, width=32, height=24, fps=2.0, quiet=True)
    path = tmp_path / "loop" / "session.mcap"
    sim_meta = next(m for m in summarize(path)["metadata"] if m["name"] == "matlens.simulation")
    assert sim_meta["data"]["loop"] == "true"
    poses = [_pose_matrix(obj.pose) for _, obj in LogReader([path]).decoded(topics=["/groundtruth/pose"])]
    travelled = sum(np.linalg.norm(b[:2, 3] - a[:2, 3]) for a, b in zip(poses, poses[1:]))
    assert travelled > 8.0  # a whole loop of the corridor, not a shuffle on the spot
    _check_drive(poses, 0.5)


def _check_drive(poses, dt):
    pos = np.array([T[:3, 3] for T in poses])
    forward = np.array([T[:3, 2] for T in poses])  # optical z
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    speed = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) / dt
    turn = np.abs(np.diff(yaw)) / dt
    assert speed.max() <= 1.0 and turn.max() <= 0.5
    assert np.linalg.norm(pos[-1, :2] - pos[0, :2]) < 0.03  # it comes back to where it started
    assert 0.3 <= pos[:, 2].min() and pos[:, 2].max() <= 0.5  # camera height


def test_voxel_ground_truth_labels_object_surfaces(frames):
    vox = frames[0]["/groundtruth/voxels"]
    ijk = np.asarray(vox.ijk).reshape(-1, 3)
    labels, objects = np.asarray(vox.labels), np.asarray(vox.objects)
    assert len(ijk) == len(labels) == len(objects) > 10000
    room = {o.id: o for o in build_room("conference", 4).objects}
    for oid in np.unique(objects[objects > 0]):
        assert {vox.classes[v] for v in labels[objects == oid]} == {room[int(oid)].material}
        centres = (ijk[objects == oid] + 0.5) * vox.voxel_size
        lo, hi = room[int(oid)].corners().min(0), room[int(oid)].corners().max(0)
        assert ((centres > lo - vox.voxel_size) & (centres < hi + vox.voxel_size)).all()
    assert (labels[objects == 0] == 255).all()


def test_colour_is_textured_not_flat(frames):
    """A material should not be recognisable from one flat colour: texture varies inside objects."""
    f = frames[len(frames) // 2]
    rgb = _array(f[COLOR], np.uint8).astype(float)
    inst = _array(f["/groundtruth/instances"], np.uint16)
    stds = [rgb[inst == oid].std(0).mean() for oid in np.unique(inst) if oid and (inst == oid).sum() > 400]
    assert stds and np.median(stds) > 2.0


@pytest.mark.parametrize("args, phrase", [(["--room", "attic"], "unknown room"), (["--frames", "0"], "within [1, 100000]")])
def test_bad_arguments_exit_2(tmp_path, args, phrase):
    proc = run_cli("simulate", str(tmp_path / "x"), *args)
    assert proc.returncode == 2 and phrase in proc.stderr and "Traceback" not in proc.stderr


def test_never_overwrites_a_session(tmp_path):
    simulate(tmp_path / "s", "swarm", frames=2, seed=0, width=32, height=24, quiet=True)
    before = (tmp_path / "s" / "session.mcap").read_bytes()
    proc = run_cli("simulate", str(tmp_path / "s"), "--frames", "2")
    assert proc.returncode == 2 and "already exists" in proc.stderr
    assert (tmp_path / "s" / "session.mcap").read_bytes() == before


def test_handheld_walk_turns_like_a_hand_and_has_no_rover_mount(tmp_path):
    simulate(tmp_path / "h", "office", frames=150, seed=3, width=48, height=36, motion="handheld", quiet=True)
    path = tmp_path / "h" / "session.mcap"
    meta = next(m for m in summarize(path)["metadata"] if m["name"] == "matlens.simulation")
    assert meta["data"]["motion"] == "handheld"
    poses = np.array([_pose_matrix(o.pose) for _, o in LogReader([path]).decoded(topics=["/groundtruth/pose"])])
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    rate = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)) * 30  # rad/s
    assert 0.6 < np.percentile(rate, 95) and rate.max() < 1.6  # TUM fr1-like turns, not a rover's 0.5 rad/s
    assert np.all(np.abs(poses[:, 2, 3] - 1.4) < 0.05)  # held at chest height
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 30
    assert speed.max() < 0.7
    down = poses[:, :3, 2][:, 2]  # optical z (viewing direction), its world-z component
    right = poses[:, :3, 0][:, 2]  # optical x: tilts when the hand rolls
    assert down.mean() < -0.1 and down.std() > 0.05 and right.std() > 0.03  # pitch and roll vary: 6-DoF
    static = [o for _, o in LogReader([path]).decoded(topics=["/tf_static"])][0]
    assert [(t.header.frame_id, t.child_frame_id) for t in static.transforms] == [
        ("camera_link", "camera_color_optical_frame")]  # no base_link: SLAM sees a free camera


def test_motion_blur_smears_a_dot_along_the_shift():
    from matlens.flows.sim.simulate import motion_blur

    img = np.zeros((40, 60, 3), np.uint8)
    img[20, 30] = 255
    out = motion_blur(img, (8.0, 0.0))
    row = out[20, :, 0].astype(float)
    lit = np.nonzero(row)[0]
    assert out[:, :, 0].sum() == pytest.approx(255, abs=10)  # energy kept
    assert lit.min() == 26 and lit.max() == 34 and np.count_nonzero(out[:, :, 0]) == len(lit)  # 8 px, centred
    assert motion_blur(img, (0.3, 0.2)) is img  # under a pixel: untouched
    diag = motion_blur(img, (0.0, -6.0))[:, 30, 0]
    assert np.nonzero(diag)[0].min() == 17 and np.nonzero(diag)[0].max() == 23
