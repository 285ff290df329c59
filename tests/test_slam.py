"""The slam stage: pass-through is exact; tracking follows the ground truth; a blackout is LOST, not drift;
and its parts alone: the floor-plane position solve, the motion model, the prior, the one-plane check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.reader import LogReader
from matlens.flows.log.writer import LogWriter
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.schemas.topics import COLOR, DEPTH
from matlens.flows.sim.simulate import FrameMaker, mount, simulate
from matlens.stages.slam.camera import Camera, Vignetting, radius2
from matlens.flows.analysis.trajectory import ate
from tests.trajfiles import from_pose_messages
from matlens.schemas import REGISTRY
from matlens.stages.base import StageError
from matlens.schemas.topics import SLAM_MAP_POINTS as MAP_POINTS
from matlens.schemas.topics import SLAM_POSE as POSE
from matlens.schemas.topics import SLAM_STATE as STATE
from matlens.schemas.topics import SLAM_TRAJECTORY as TRAJECTORY
from matlens.schemas.topics import TF, TrackingState
from matlens.stages.slam import Slam
from matlens.stages.slam.camera import rgbd, smoothed_depth
from matlens.stages.slam.rover import surface

TRACKING, LOST, RELOCALIZED = TrackingState.TRACKING, TrackingState.LOST, TrackingState.RELOCALIZED

FRAMES, BLACK = 90, range(40, 50)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """A short simulated drive at 320 x 240 and a copy with colour and depth zeroed for 10 frames."""
    root = tmp_path_factory.mktemp("slam")
    simulate(root / "s", "kitchen", frames=FRAMES, seed=0, width=320, height=240, quiet=True)
    times = sorted({m.log_time for m in LogReader([root / "s" / "session.mcap"]).messages(topics=[COLOR])})
    dark = {times[i] for i in BLACK}
    with LogWriter(root / "b" / "session.mcap") as w:
        for m in LogReader([root / "s" / "session.mcap"]).messages():
            if m.topic in (COLOR, DEPTH) and m.log_time in dark:
                img = m.decode()
                img.data = np.zeros_like(img.data)
                w.write(m.topic, m.type, img, m.log_time, m.publish_time)
            else:
                w.copy(m)
    return root, times


def _run(tmp_path, session, name, **params):
    text = "[stages.slam]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in params.items())
    flow = tmp_path / f"{name}.toml"
    flow.write_text(text.replace("True", "true").replace("False", "false"))
    run_flow(Session.open(session), load_flow(str(flow)), name, quiet=True)
    side = Session.open(session).run_dir(name) / "slam.mcap"
    out: dict[str, list] = {}
    for m, obj in LogReader([side]).decoded():
        out.setdefault(m.topic, []).append((m.log_time, obj))
    return out


def _truth(session):
    return [(m.log_time, o) for m, o in LogReader([session / "session.mcap"]).decoded(topics=["/groundtruth/pose"])]


def test_passthrough_reproduces_its_input(sessions, tmp_path):
    root, times = sessions
    out = _run(tmp_path, root / "s", "pt", mode="passthrough")
    truth = _truth(root / "s")
    assert out[POSE] == truth and out[TRAJECTORY] == truth  # same values, frame ids and log times
    states = [s for _, s in out[STATE]]
    assert [t for t, _ in out[STATE]] == times and all(s.state == TRACKING for s in states)
    keys = [k for k, s in enumerate(states) if s.keyframe]
    assert keys[0] == 0 and 2 <= len(keys) < FRAMES // 2  # the motion rule picks some, not all
    assert MAP_POINTS not in out


def test_tracking_follows_the_ground_truth(sessions, tmp_path):
    root, times = sessions
    out = _run(tmp_path, root / "s", "track", scale=1)
    states = [s.state for _, s in out[STATE]]
    assert states == [TRACKING] * FRAMES
    assert [t for t, _ in out[POSE]] == times and [t for t, _ in out[TRAJECTORY]] == times
    gs, gT = from_pose_messages([o for _, o in _truth(root / "s")])
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    assert ate(gs, gT, ps, pT)["rmse"] < 0.03
    # the map frame is base_link at the first frame: the first pose is the camera mount
    first = out[POSE][0][1]
    assert first.header.frame_id == "map"
    assert np.allclose(pT[0], mount(), atol=1e-6)
    # and the rest of the trajectory is the ground truth seen from there, without any alignment
    expected = mount() @ np.linalg.inv(gT[0]) @ gT
    assert np.max(np.linalg.norm(pT[:, :3, 3] - expected[:, :3, 3], axis=1)) < 0.1
    cos = (np.trace(np.swapaxes(pT[:, :3, :3], 1, 2) @ expected[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 3.0
    # the rover model (auto: the session has the base_link mount): base_link steps only along its x
    # axis, except onto a keyframe, which the floor and wall locks may turn and lift a little
    base = pT @ np.linalg.inv(mount())
    steps = np.linalg.inv(base[:-1]) @ base[1:]
    onto_keyframe = np.array([s.keyframe for _, s in out[STATE]][1:])
    assert np.abs(steps[~onto_keyframe, 1:3, 3]).max() < 1e-5 and np.abs(steps[:, 0, 3]).max() > 1e-3
    assert np.abs(steps[onto_keyframe, 1:3, 3]).max() < 0.01
    cloud = out[MAP_POINTS][-1][1]
    assert cloud.width > 100 and cloud.point_step == 12 and [f.name for f in cloud.fields] == ["x", "y", "z"]
    xyz = np.frombuffer(np.asarray(cloud.data, np.uint8).tobytes(), np.float32).reshape(-1, 3)
    assert np.all(np.isfinite(xyz)) and 0.0 < np.median(xyz[:, 2]) < 2.8  # in the room, z up


def test_loop_closure_lowers_the_error(sessions, tmp_path):
    """The drive goes out and comes back: closing the loop onto the first keyframes pulls the
    trajectory back onto the ground truth (free motion by point-to-plane, so that there is drift
    to remove in 90 frames; the rover model leaves little, and hybrid odometry 0.8 cm)."""
    root, _ = sessions
    gs, gT = from_pose_messages([o for _, o in _truth(root / "s")])
    errors = {}
    for closing in (False, True):
        out = _run(tmp_path, root / "s", f"loop{closing}", scale=1, kf_translation=0.08, loop_gap=4,
                   loop_closure=closing, motion_model="free", method="point_to_plane")
        ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
        errors[closing] = ate(gs, gT, ps, pT)["rmse"]
    assert errors[True] < 0.8 * errors[False] and errors[True] < 0.025, errors


def test_blackout_is_lost_then_relocalised(sessions, tmp_path):
    root, times = sessions
    out = _run(tmp_path, root / "b", "dark", scale=1)
    states = [s.state for _, s in out[STATE]]
    assert len(states) == FRAMES
    assert [states[i] for i in BLACK] == [LOST] * len(BLACK)
    assert states[BLACK[-1] + 1] == RELOCALIZED and out[STATE][BLACK[-1] + 1][1].keyframe
    assert all(s in (TRACKING, RELOCALIZED) for k, s in enumerate(states) if k not in BLACK)
    dark = {times[i] for i in BLACK}
    assert not dark & {t for t, _ in out[POSE]} and not dark & {t for t, _ in out[TRAJECTORY]}
    gs, gT = from_pose_messages([o for _, o in _truth(root / "b")])
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    assert len(ps) == FRAMES - len(BLACK) and ate(gs, gT, ps, pT)["rmse"] < 0.05  # no jump across the gap


def test_free_motion_is_not_held_to_the_axis(sessions, tmp_path):
    """With the model off, the same drive tracks but base_link steps sideways a little: the
    constraint, not the data, is what holds it to its axis."""
    root, _ = sessions
    out = _run(tmp_path, root / "s", "free", scale=1, motion_model="free")
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    base = pT @ np.linalg.inv(mount())
    steps = np.linalg.inv(base[:-1]) @ base[1:]
    assert np.abs(steps[:, 1:3, 3]).max() > 1e-4
    gs, gT = from_pose_messages([o for _, o in _truth(root / "s")])
    assert ate(gs, gT, ps, pT)["rmse"] < 0.03


def test_bad_parameters_are_one_sentence():
    with pytest.raises(StageError, match="slam.method must be one of"):
        Slam(method="orb")
    with pytest.raises(StageError, match="slam.mode"):
        Slam(mode="track2")
    with pytest.raises(StageError, match="slam.motion_model must be one of"):
        Slam(motion_model="car")
    assert REGISTRY  # (the registry knows every output type)
    assert set(Slam().outputs()) == {POSE, STATE, TRAJECTORY, MAP_POINTS, TF}


def test_tum_freiburg1_within_one_and_a_half_centimetres(tmp_path):
    """Real Kinect frames (30 of fr1/rpy, fast rotation) against their motion-capture ground truth
    (slam v7 1.68 cm, v8 1.30, v9 1.01)."""
    src = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy_head30"
    if not (src / "rgb.txt").is_file():
        pytest.skip(f"{src} is not there")
    from matlens.flows.sources.ingest import import_tum

    import_tum(src, tmp_path / "tum", quiet=True)
    out = _run(tmp_path, tmp_path / "tum", "tum")
    assert all(s.state in (TRACKING, RELOCALIZED) for _, s in out[STATE])
    gs, gT = from_pose_messages([o for _, o in _truth(tmp_path / "tum")])
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    assert len(ps) == len(gs) == 30 and ate(gs, gT, ps, pT)["rmse"] < 0.015


def test_floor_and_wall_locks_undo_tilt_height_and_heading(sessions):
    """A keyframe pose that has drifted 2 degrees in roll, 1.5 in heading and 4 cm in height is
    put back by the floor and the walls the keyframe sees (rendered depth with the D435's noise)."""
    from scipy.spatial.transform import Rotation

    from matlens.stages.base import Frame
    from matlens.stages.images import image_array

    root, times = sessions
    reader = LogReader([root / "s" / "session.mcap"])
    latched = {m.topic: o for m, o in reader.decoded(topics=["/tf_static", "/camera/camera/color/camera_info"],
                                                       end=times[0] + 1)}
    frames: dict[int, dict] = {}
    for m, o in reader.decoded(topics=[COLOR, DEPTH], start=times[0], end=times[60] + 1):
        frames.setdefault(m.log_time, dict(latched))[m.topic] = o
    stage = Slam(scale=1, loop_closure=False)
    stage.setup()
    stage.process(Frame(times[0], frames[times[0]]))  # the first keyframe: the floor and walls to hold
    assert stage.locks.floor is not None and stage.locks.walls is not None
    _, gT = from_pose_messages([o for _, o in _truth(root / "s")])
    for i in (30, 60):
        truth = np.linalg.inv(gT[0]) @ gT[i]  # the camera in the stage's frame (the first camera)
        up = stage.locks.floor[0]
        turn = Rotation.from_rotvec(np.radians(1.5) * up) * Rotation.from_rotvec(np.radians(2.0) * truth[:3, 2])
        drifted = truth.copy()  # turned about the camera (heading, then roll) and lifted
        drifted[:3, :3], drifted[:3, 3] = turn.as_matrix() @ truth[:3, :3], truth[:3, 3] + 0.04 * up
        c = stage.config
        image, _, _ = rgbd(image_array(frames[times[i]][COLOR]), image_array(frames[times[i]][DEPTH]), c["scale"],
                           c["depth_max"], c["min_valid"])
        fixed = stage.locks.level(image, drifted, surface(image.depth, stage.camera.small(), c["depth_max"]),
                                  seed=len(stage.keyframes))
        tilt = np.degrees(np.arccos(np.clip((fixed[:3, :3].T @ up) @ (truth[:3, :3].T @ up), -1, 1)))
        heading = np.degrees(Rotation.from_matrix(fixed[:3, :3] @ truth[:3, :3].T).as_rotvec() @ up)
        assert tilt < 0.2 and abs(heading) < 0.5, (i, tilt, heading)
        assert abs(up @ (fixed[:3, 3] - truth[:3, 3])) < 0.01, i
        assert np.allclose(fixed[:3, 3] - (up @ fixed[:3, 3]) * up, truth[:3, 3] - (up @ truth[:3, 3]) * up, atol=1e-9)


# ---- the parts, alone (synthetic inputs, no files) ----------------------------------------

def _turn(axis, degrees) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float)).as_matrix()


def _edge(a, b, poses, w=1.0, t=None):
    """(a, b, T_b_a, information) measuring p_a - p_b exactly (or as t, in b's frame)."""
    T = np.linalg.inv(poses[b]) @ poses[a]
    if t is not None:
        T[:3, 3] = t
    return a, b, T, np.diag([1.0, 1.0, 1.0, w, w, w])


def test_floor_position_solve_recovers_a_known_layout():
    """Three keyframes at known floor positions (turned about the floor normal), their poses
    drifted along the floor: edges that measure the true offsets put them back, node 0 held."""
    from matlens.stages.slam.posegraph import solve_positions

    truth = []
    for (x, y), heading in (((0.0, 0.0), 0), ((2.0, 0.5), 30), ((1.0, 2.0), 120)):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _turn((0, 0, 1), heading), (x, y, 1.2)
        truth.append(T)
    edges = [_edge(1, 0, truth), _edge(2, 1, truth, w=5.0), _edge(2, 0, truth, w=0.2)]
    drifted = [T.copy() for T in truth]
    drifted[1][:3, 3] += (0.3, -0.2, 0.0)
    drifted[2][:3, 3] += (-0.5, 0.4, 0.0)
    E = np.eye(3)[:, :2]  # the floor is z = const
    xy = solve_positions(drifted, edges, E)
    assert np.allclose(xy, [T[:2, 3] for T in truth], atol=1e-9)


def test_floor_position_solve_weights_disagreeing_edges():
    """Two edges between the same keyframes that disagree: the answer is their information-weighted mean."""
    from matlens.stages.slam.posegraph import solve_positions

    poses = [np.eye(4), np.eye(4)]
    edges = [_edge(1, 0, poses, w=1.0, t=(1.0, 0.0, 0.0)), _edge(1, 0, poses, w=3.0, t=(2.0, 0.0, 0.0))]
    xy = solve_positions(poses, edges, np.eye(3)[:, :2])
    assert np.allclose(xy, [[0.0, 0.0], [1.75, 0.0]], atol=1e-9)


def test_a_loop_edge_says_nothing_along_the_line_a_wall_and_the_floor_leave_free():
    """A keyframe sees a wall (normal x), the floor (normal z) and the side of a small box
    (normal y: 2 % of the points, as the few things before office 701's walls). A loop edge
    weighted by that surface's information and 5 cm off along y leaves the two keyframes where
    their odometry edge puts them; 5 cm off along x (into the wall), it pulls them by its share.
    open3d's point-to-point information held y as firmly as x."""
    from matlens.stages.slam.posegraph import solve_positions, surface_information
    from matlens.stages.slam.rover import information

    u, v = np.meshgrid(np.linspace(-1, 1, 20), np.linspace(0, 2, 20))
    wall = np.stack([np.full(u.size, 3.0), u.ravel(), v.ravel()], 1)
    floor = np.stack([1 + v.ravel(), u.ravel(), np.zeros(u.size)], 1)
    side = np.stack([np.full(16, 2.5), np.full(16, 0.3), np.linspace(0, 0.3, 16)], 1)
    normals = np.concatenate([np.tile((-1.0, 0, 0), (u.size, 1)), np.tile((0, 0, 1.0), (u.size, 1)),
                              np.tile((0, -1.0, 0), (16, 1))])
    H = information((np.concatenate([wall, floor, side]), normals))
    info = surface_information(H, 600.0)
    assert np.isclose(np.trace(info), 600.0) and np.allclose(info[3:, 3:][1], 0.0)
    poses = [np.eye(4), np.eye(4)]
    poses[1][:3, 3] = (1.0, 0.0, 0.0)
    odometry = (1, 0, poses[1].copy(), np.eye(6) * 100.0)
    for off, moved in (((0.0, 0.05, 0.0), False), ((0.05, 0.0, 0.0), True)):
        loop = poses[1].copy()
        loop[:3, 3] += off
        xy = solve_positions(poses, [odometry, (1, 0, loop, info)], np.eye(3)[:, :2])
        assert np.allclose(xy[0], 0.0), off
        assert np.linalg.norm(xy[1] - (1.0, 0.0)) > 0.01 if moved else np.allclose(xy[1], (1.0, 0.0), atol=1e-6), off


def _step_in_base(T_kf_frame, mount):
    """The step of base_link from the keyframe (also the previous pose) to the frame, in base_link."""
    return mount @ T_kf_frame @ np.linalg.inv(mount)


def test_motion_model_removes_the_sideways_and_vertical_step():
    """A step that went 3 cm sideways and 1 cm up: projected onto the rover's model it goes along
    base_link's x axis only; an isotropic metric moves it least, a stiff rotation keeps its turn."""
    from matlens.stages.slam.rover import onto_axis

    mount = np.eye(4)  # base_link x forward, z up; the optical frame looks along x, y down
    mount[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    step = np.eye(4)
    step[:3, :3], step[:3, 3] = _turn((0, 0, 1), 2.0), (0.10, 0.03, 0.01)  # in base_link
    T = np.linalg.inv(mount) @ step @ mount  # the same step of the optical frame
    for hessian in (np.eye(6), np.diag([1e6, 1e6, 1e6, 1.0, 1.0, 1.0])):
        moved = _step_in_base(onto_axis(T, np.eye(4), hessian, np.eye(4), mount), mount)
        assert np.abs(moved[1:3, 3]).max() < 1e-9, moved
        assert abs(moved[0, 3] - 0.10) < 0.01
    stiff = _step_in_base(onto_axis(T, np.eye(4), np.diag([1e6, 1e6, 1e6, 1.0, 1.0, 1.0]), np.eye(4), mount), mount)
    assert np.allclose(stiff[:3, :3], step[:3, :3], atol=1e-4)  # corrected by translation, not by turning


def test_motion_model_corrects_a_wall_slide_without_rolling():
    """A rendered kitchen view (seed 701, frame 390 as the keyframe, 407 tracked): a wall, the
    floor and one box, which leave the odometry free to slide along the wall. Seeded at the
    truth it slides 2-3 cm; held to the rover's model the step comes back within 3 mm, and the
    rotation stays the odometry's, within 0.2 degrees of the truth. Version 5 corrected along
    the keyframe's whole metric and traded the slide for 1.5 degrees of roll, which the floor
    lock then refused to fix (the 600-frame kitchen drive: ATE 70 mm, now 3 mm)."""
    from scipy.spatial.transform import Rotation

    from matlens.flows.sim.simulate import FrameMaker
    from matlens.stages.slam.camera import Camera
    from matlens.stages.slam.rover import information, onto_axis
    from matlens.stages.slam.tracking import Tracker

    maker = FrameMaker("kitchen", 600, 701, 320, 240, 30.0)
    config = Slam().config
    images = {}
    for i in (390, 406, 407):
        frame = maker.renderer.render(maker.poses[i], i, maker.exposure(i))
        images[i] = rgbd(frame.rgb, frame.depth_mm, config["scale"], config["depth_max"], config["min_valid"])[0]
    cam = maker.camera
    camera = Camera()
    camera.calibrate(np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]]), config["scale"], mount(), True)
    kf_pose, truth = maker.poses[390], np.linalg.inv(maker.poses[390]) @ maker.poses[407]
    T = Tracker(config, camera, None).odometry(images[407], images[390], truth)[0]
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) > 0.01  # the slide this test is about
    H = information(surface(images[390].depth, camera.small(), config["depth_max"]))
    held = onto_axis(T, kf_pose, H, maker.poses[406], mount())
    assert np.linalg.norm(held[:3, 3] - truth[:3, 3]) < 0.003, held[:3, 3] - truth[:3, 3]
    assert np.allclose(held[:3, :3], T[:3, :3], atol=1e-9)
    assert Rotation.from_matrix(truth[:3, :3].T @ held[:3, :3]).magnitude() < np.radians(0.2)


def test_motion_prior_predicts_a_steady_motion():
    from matlens.stages.slam.tracking import MotionPrior

    step = np.eye(4)
    step[:3, 3] = (0.01, 0.0, 0.02)
    prior, pose = MotionPrior(), np.eye(4)
    for i in range(8):
        prior.accept(i, pose, i / 30)
        pose = pose @ step
    assert np.allclose(prior.predicted(), pose, atol=1e-12)
    assert np.allclose(prior.coast(10), pose @ step @ step, atol=1e-12)
    assert prior.plausible(pose, 8 / 30, max_speed=1.0, max_turn=45.0)
    assert not prior.plausible(pose, 8 / 30, max_speed=0.1, max_turn=45.0)  # 2.2 cm in 1/30 s: 0.67 m/s


def test_motion_prior_holds_the_direction_a_wall_and_floor_leave_free():
    """A floor and a wall ahead constrain every direction but sideways along both (x): an odometry
    that slid 3 cm that way and stepped 1 cm towards the wall is pulled back to the prediction
    sideways only; the wall's 1 cm stays (the surfaces decide where they can)."""
    from matlens.stages.slam.rover import information
    from matlens.stages.slam.tracking import towards

    rng = np.random.default_rng(0)
    floor = np.stack([rng.uniform(-2, 2, 5000), np.full(5000, 1.2), rng.uniform(0.5, 3.0, 5000)], 1)
    wall = np.stack([rng.uniform(-2, 2, 5000), rng.uniform(-1.0, 1.2, 5000), np.full(5000, 3.0)], 1)
    normals = np.concatenate([np.tile([0.0, -1.0, 0.0], (5000, 1)), np.tile([0.0, 0.0, -1.0], (5000, 1))])
    H = information((np.concatenate([floor, wall]), normals))
    guess = np.eye(4)
    guess[:3, :3], guess[:3, 3] = _turn((0, 1, 0), 3.0), (0.02, 0.0, 0.05)
    odo = guess.copy()
    odo[:3, 3] += (0.03, 0.0, 0.01)
    held = towards(odo, guess, H, sigma=0.005)
    assert abs(held[0, 3] - guess[0, 3]) < 0.002, held[:3, 3]    # the free direction: the prediction
    assert abs(held[2, 3] - odo[2, 3]) < 0.001, held[:3, 3]      # the wall's normal: the odometry
    assert np.allclose(held[:3, :3], guess[:3, :3], atol=1e-3)
    assert np.allclose(towards(guess, guess, H, sigma=0.005), guess, atol=1e-12)


def test_vignetting_is_learnt_from_the_frames_and_never_brightens_the_corners():
    """The simulator darkens the corners to 1 - 0.28 r^2 (log: about -0.33 r^2); the running
    estimate over a drive's frames finds it, though one frame's fit follows the scene. An image
    brighter at its corners (a lamp in one) is a scene, not a lens: nothing is divided out."""
    maker = FrameMaker("conference", 300, 5, 640, 480, 30.0)
    vignetting = Vignetting()
    for i in range(0, 300, 25):
        vignetting.learn(maker.renderer.render(maker.poses[i], i, maker.exposure(i)).rgb[::2, ::2])
    assert -0.40 < vignetting.b < -0.25, vignetting.b
    lamp_lit = (80 * (1 + radius2(240, 320))).astype(np.uint8)
    lamp = Vignetting()
    lamp.learn(np.repeat(lamp_lit[..., None], 3, axis=2))
    grey = lamp.flattened(np.repeat(lamp_lit[..., None], 3, axis=2))[..., 0]
    assert lamp.b == 0.0 and np.allclose(grey, lamp_lit * (0.5 / lamp_lit.mean()), atol=1e-4)


def _plane_image(grey: np.ndarray, depth_m: float):
    import open3d as o3d
    depth = np.full(grey.shape, int(depth_m * 1000), np.uint16)
    colour = np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2), dtype=np.float32)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(colour), o3d.t.geometry.Image(depth))


def _free_tracker():
    """A free camera's Tracker at 640 x 480 (fx 524), odometry on every second pixel, defaults."""
    from matlens.stages.slam.tracking import Tracker

    camera = Camera()
    camera.calibrate(np.array([[524.0, 0, 320], [0, 524.0, 240], [0, 0, 1]]), 2, np.eye(4), False)
    return Tracker(dict(Slam().config), camera, None)


def test_overlap_and_gain_follow_the_geometry_of_a_plane():
    """A wall 2 m away, fronto-parallel, seen by a camera 0.5 m to the side: the pixels that stay
    in view are those the shift (262 px x 0.5 m / 2 m = 65.5 of 320 pixels) does not carry past
    the image edge, and the frame's grey, 0.8 of the keyframe's, is brought back to it there."""
    tracker = _free_tracker()
    texture = np.random.default_rng(0).uniform(0.2, 0.8, (240, 320)).astype(np.float32)
    keyframe, frame = _plane_image(texture, 2.0), _plane_image(0.8 * texture, 2.0)
    assert tracker.overlap(frame, keyframe, np.eye(4)) == 1.0
    shifted = np.eye(4)
    shifted[0, 3] = 0.5  # T_keyframe_frame: the frame's points move 0.5 m to the right
    assert abs(tracker.overlap(frame, keyframe, shifted) - (1 - 65.5 / 320)) < 0.015
    behind = np.eye(4)
    behind[2, 3] = -2.5  # the wall behind the keyframe's camera
    assert tracker.overlap(frame, keyframe, behind) == 0.0
    matched = tracker.gain_matched(frame, keyframe, np.eye(4)).color.as_tensor().numpy()[..., 0]
    assert np.allclose(matched, texture, rtol=1e-4)


def test_slam_gives_one_answer_for_one_input():
    """Two pipeline versions over one log can be diffed only if each gives one answer. open3d's
    parallel sums round in another order from run to run: six solves of one pair on two threads
    gave six results, up to 5e-5 apart, which tracking can carry into keyframe choices. On the
    stage's one thread (`threads`) they are the same to the bit, and open3d's threads are as before."""
    import open3d as o3d
    from scipy.ndimage import gaussian_filter

    from matlens.stages.slam.stage import open3d_threads

    tracker = _free_tracker()
    texture = gaussian_filter(np.random.default_rng(0).uniform(0.2, 0.8, (240, 320)), 2).astype(np.float32)
    keyframe, frame = _plane_image(texture, 2.0), _plane_image(np.roll(texture, 2, axis=1), 2.0)
    before = o3d.utility.get_max_threads()
    with open3d_threads(tracker.config["threads"]):
        solves = {tracker.odometry(frame, keyframe, np.eye(4))[0].tobytes() for _ in range(6)}
    assert len(solves) == 1 and o3d.utility.get_max_threads() == before


def _corner_image(T_kf_frame: np.ndarray):
    """A grey without texture on a back wall 3 m off, a side wall and the floor, seen from
    T_kf_frame at 320 x 240 (fx 262): the intensity term has nothing to hold."""
    import open3d as o3d
    planes = [((0, 0, 1.0), 3.0), ((-1.0, 0, 0), 1.2), ((0, -1.0, 0), -0.9)]  # n . p = c, keyframe axes (y down)
    v, u = np.mgrid[0:240, 0:320]
    rays = np.stack([(u - 160) / 262.0, (v - 120) / 262.0, np.ones(u.shape)], -1) @ T_kf_frame[:3, :3].T
    depth = np.full(u.shape, np.inf)
    for n, c in planes:
        along = rays @ np.array(n)
        t = (c - T_kf_frame[:3, 3] @ np.array(n)) / np.where(np.abs(along) > 1e-9, along, np.nan)
        depth = np.where((t > 0.1) & (t < depth), t, depth)  # the rays' z is 1: t is the frame's depth
    grey = np.full((240, 320, 3), 0.5, np.float32)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(grey),
                                    o3d.t.geometry.Image(np.where(np.isfinite(depth), depth * 1000, 0).astype(np.uint16)))


def test_where_intensity_cannot_hold_point_to_plane_seeds_the_hybrid_solve():
    """A free camera's odometry: intensity, then hybrid from its result. Before a corner of bare
    grey walls intensity has no gradient to follow, and open3d's hybrid solve from a seed 9.4 cm
    off ends 7 cm off; point-to-plane converges from there, and hybrid from its result lands on
    the corner. The odometry keeps whichever hybrid solve has the lower residual (v14)."""
    from matlens.stages.slam import tracking
    from matlens.stages.slam.stage import open3d_threads

    tracker = _free_tracker()
    truth = np.eye(4)
    truth[:3, 3] = (0.10, 0.02, 0.15)
    keyframe, frame = _corner_image(np.eye(4)), _corner_image(truth)
    seed = truth.copy()
    seed[:3, 3] += (0.08, 0.0, 0.05)
    off = lambda T: np.linalg.norm(T[:3, 3] - truth[:3, 3])
    with open3d_threads(1):
        T, _, rmse = tracker.odometry(frame, keyframe, seed)
        assert tracker._solve(frame, keyframe, seed, tracking.I) is None  # intensity alone: a singular system
        from_seed = tracker._solve(frame, keyframe, seed, tracking.H)
        geometric = tracker._solve(frame, keyframe, seed, tracking.P).transformation.numpy()
        from_geometry = tracker._solve(frame, keyframe, geometric, tracking.H)
    assert off(from_seed.transformation.numpy()) > 0.05 and off(T) < 0.002
    assert rmse == min(from_seed.inlier_rmse, from_geometry.inlier_rmse)


def test_a_lost_camera_takes_orb_seeds_a_loop_candidate_would_not():
    """Swarm, handheld seed 44: lost before a plain wall at frame 1,269, the camera is 0.8 m from
    the keyframe of frame 1,258 when it sees the room again (frame 1,400). They share 24 ORB
    matches past the ratio test and 12 PnP inliers, under a loop candidate's 15 and 30, and the
    PnP seed is 13 cm off, near enough for dense odometry to verify. v14 took no seed and stayed
    lost for the drive's last 531 frames."""
    from matlens.stages.slam.keyframes import Keyframe, OrbFeatures
    from matlens.stages.slam.tracking import RELOCALISE_ORB
    from matlens.stages.images import image_array

    maker = FrameMaker("swarm", 1800, 44, 640, 480, 30.0, "handheld")
    camera = Camera()
    camera.calibrate(np.array([[maker.camera.fx, 0, maker.camera.cx], [0, maker.camera.fy, maker.camera.cy],
                               [0, 0, 1]]), 2, np.eye(4), False)
    orb = OrbFeatures(dict(Slam().config), camera)
    seen = {}
    for i in (1258, 1400):
        msgs = {topic: REGISTRY.decode(typ, data) for topic, typ, data in maker.make(i)}
        seen[i] = orb.extract(image_array(msgs[COLOR]), image_array(msgs[DEPTH]))
    uv, des, pts = seen[1258]
    keyframe = Keyframe(0, 1258, None, np.eye(4), pts, des, uv)
    assert orb.matches(*seen[1400], [keyframe]) == []
    (kf, T), = orb.matches(*seen[1400], [keyframe], **RELOCALISE_ORB)
    truth = np.linalg.inv(maker.poses[1258]) @ maker.poses[1400]
    assert kf is keyframe and np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.2


def test_smoothed_depth_takes_out_noise_and_keeps_planes_and_edges():
    """A floor-like plane (inverse depth linear in the rows, 0.8 to 6 m) and a box 1.5 m off across
    its middle, with the D435's disparity noise: smoothing leaves a fifth of the noise on the
    surfaces, moves them by under a millimetre a metre, and puts no pixel between the box and the
    plane behind it (an edge keeps its own depths). Holes stay holes."""
    h, w = 120, 160
    rows = np.arange(h, dtype=np.float64)[:, None] * np.ones(w)
    plane = 1.0 / (1 / 6.0 + rows / h * (1 / 0.8 - 1 / 6.0))
    box = np.zeros((h, w), bool)
    box[30:70, 60:100] = True
    truth = np.where(box, 1.5, plane)
    from matlens.flows.sim.render import BASELINE, DISPARITY_SIGMA, STEREO_F

    fb = STEREO_F * BASELINE  # the simulated D435's at 640 px wide
    rng = np.random.default_rng(3)
    noisy = fb / (fb / truth + rng.normal(0, DISPARITY_SIGMA, truth.shape))
    depth = np.rint(noisy * 1000).astype(np.uint16)
    depth[rng.random(truth.shape) < 0.05] = 0
    out = smoothed_depth(depth, 7, 2, spread=0.01) / 1000.0  # the noise is 640 px wide's, so its spread
    t, raw = truth[::2, ::2], depth[::2, ::2] / 1000.0
    assert np.array_equal(out == 0, raw == 0)
    near = np.zeros((h, w), bool)
    near[26:74, 56:104] = True
    near[34:66, 64:96] = False  # within 4 pixels of the box's edge
    inner = (raw > 0) & ~near[::2, ::2] & (np.arange(0, h, 2)[:, None] > 3) & (np.arange(0, h, 2)[:, None] < h - 4)
    inner &= (np.arange(0, w, 2)[None] > 3) & (np.arange(0, w, 2)[None] < w - 4)
    rel_raw, rel = (raw - t)[inner] / t[inner], (out - t)[inner] / t[inner]
    assert rel.std() < 0.2 * rel_raw.std()
    assert abs(np.median(rel)) < 1e-3
    d = out[(out > 0) & near[::2, ::2]]
    p = plane[::2, ::2][(out > 0) & near[::2, ::2]]
    between = (d > 1.5 * 1.05) & (d < p * 0.95)
    assert not between.any()


def test_the_trajectory_spreads_a_keyframes_correction_over_the_frames_before_it():
    """Keyframe 1 was made 10 cm along x from keyframe 0 at a steady speed, and the graph moved
    it to 12 cm and turned it 2 degrees: the three frames tracked against keyframe 0 between them
    lie where a steady motion to the corrected keyframe puts them (within 1 mm, the turn taken
    about keyframe 0, and 0.01 degrees; kept on keyframe 0 they were up to 1.5 cm off), so the
    trajectory has no step at keyframe 1. A frame tracked against keyframe 0 after keyframe 1 was
    made, and a keyframe not made from keyframe 0 (a restart), keep keyframe 0's pose times their
    own."""
    from scipy.spatial.transform import Rotation

    from matlens.stages.slam.keyframes import Keyframe
    from matlens.stages.slam.se3 import blend

    def shift(x, degrees=0.0):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
        T[0, 3] = x
        return T

    stage = Slam()
    stage.setup()
    k0 = Keyframe(0, 0, None, np.eye(4), None, None, None)
    k1 = Keyframe(1, 4, None, shift(0.12, 2.0), None, None, None)
    k1.parent, k1.offset = 0, shift(0.10)
    stage.keyframes = [k0, k1]
    stage.frames = [(t, None, 0, shift(0.025 * t)) for t in range(4)]  # (log time, header, keyframe, T_kf_frame)
    stage.frames += [(4, None, 1, np.eye(4)), (5, None, 0, shift(0.1))]
    poses = stage.trajectory()
    for t in range(4):
        steady = blend(k0.pose, k1.pose, t / 4)
        E = np.linalg.inv(steady) @ poses[t]
        assert np.linalg.norm(E[:3, 3]) < 1e-3 and Rotation.from_matrix(E[:3, :3]).magnitude() < np.radians(0.01), t
    assert np.allclose(poses[4], k1.pose) and np.allclose(poses[5], shift(0.1))
    k1.parent = None
    assert np.allclose(stage.trajectory()[2], shift(0.05))


def test_one_plane_refuses_a_rug_on_the_floor():
    from matlens.stages.slam.rover import one_plane

    rng = np.random.default_rng(0)
    depth, column = rng.uniform(1.0, 4.0, 4000), rng.uniform(0, 640, 4000)
    flat = rng.normal(0, 0.0005, 4000)
    assert one_plane(flat, depth, column)
    rug = flat + np.where(column < 320, 0.004, 0.0)  # the left half 4 mm higher
    assert not one_plane(rug, depth, column)


@pytest.mark.slow
def test_a_handheld_camera_is_tracked_without_the_rover_model(tmp_path):
    """20 s in the kitchen: 6-DoF turns near 1 rad/s with motion blur and no base_link mount (the
    free motion model), at the D435's 640 x 480 (at 320 x 240 odometry on 160 x 120 loses these
    turns), mostly looking 3-4 m across the room at walls and floor. Slam v4: 2.5 cm; v5, the
    motion prior and the chain's graph solve: 1.5; v8, hybrid odometry: 2.8 (twice); v9, hybrid
    seeded by intensity on gain-matched grey: 1.05; v10, depth smoothed for it (and the simulator's
    fresh noise): 0.78. About 1 min: `pytest -m slow`;
    bench/handheld.py measures 60-s drives."""
    simulate(tmp_path / "h", "kitchen", frames=600, seed=43, motion="handheld", quiet=True)
    out = _run(tmp_path, tmp_path / "h", "hand")
    assert sum(s.state == LOST for _, s in out[STATE]) <= 2
    gs, gT = from_pose_messages([o for _, o in _truth(tmp_path / "h")])
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    assert len(gs) == 600 and ate(gs, gT, ps, pT)["rmse"] < 0.02


def test_a_handheld_camera_is_tracked_before_a_bare_wall_and_the_floor(tmp_path):
    """Experiments, 3 s handheld (seed 43): the camera turns from the room to a wall and the floor
    3.6 m away with two cardboard boxes before it (frames 36-55), where geometry leaves a line
    to slide along. Slam v7 (point-to-plane) lost 37 of the 90 frames and was 16 cm off on the
    rest; v8 (hybrid odometry on vignetting-flattened grey) loses none, 4.8 cm; v9 (hybrid seeded
    by intensity on gain-matched grey, keyframes by overlap) none, 0.8 cm; v10 (depth smoothed for
    it; the simulator's fresh noise, on which v9 gives 1.06) none, 0.45 cm."""
    simulate(tmp_path / "h", "experiments", frames=90, seed=43, motion="handheld", quiet=True)
    out = _run(tmp_path, tmp_path / "h", "hand")
    assert sum(s.state == LOST for _, s in out[STATE]) <= 2
    gs, gT = from_pose_messages([o for _, o in _truth(tmp_path / "h")])
    ps, pT = from_pose_messages([o for _, o in out[TRAJECTORY]])
    assert ate(gs, gT, ps, pT)["rmse"] < 0.02


def test_under_the_rover_locks_no_loop_edge_is_sought_by_global_registration():
    """A loop edge under the floor and wall locks must lie within loop_reach of the estimate,
    which the estimate and its four shifts seed already: the RANSAC seed (0.4 s a try) is
    tried only for a free camera. Here no seed verifies, so every seed of the near old
    keyframe is tried: the global one once without the locks and never with them."""
    from matlens.stages.slam.keyframes import Keyframe
    from matlens.stages.slam.loops import SHIFTS, LoopCloser

    class NeverVerifies:  # the tracker's answer when an old keyframe's view does not overlap
        def __init__(self):
            self.seeds = []

        def verified(self, image, kf, seed, **kw):
            self.seeds.append(seed)
            return None

    class NoOrbMatches:
        def matches(self, *args, **kw):
            return []

    class Counting(LoopCloser):
        global_tries = 0

        def global_seed(self, src, dst):
            Counting.global_tries += 1
            return np.eye(4)

    config = dict(Slam().config)
    near = np.eye(4)
    near[:3, 3] = (0.3, 0.0, 0.2)  # the new keyframe 36 cm from an old one, the same heading
    old, new = (Keyframe(k, 10 * k, None, pose, None, None, None) for k, pose in ((0, np.eye(4)), (40, near)))
    for locked, tries in ((True, 0), (False, 1)):
        Counting.global_tries = 0
        tracker = NeverVerifies()
        assert Counting(config, None, tracker, NoOrbMatches()).edges(new, [old, new], locked) == []
        assert Counting.global_tries == tries
        assert len(tracker.seeds) == 1 + len(SHIFTS) + tries  # the estimate, its shifts, the global seed
