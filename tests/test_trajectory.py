"""flows.trajectory: ATE/RPE equal evo's on the same trajectories; TUM/KITTI files round-trip."""

from __future__ import annotations

import numpy as np
import pytest

from matlens.flows.analysis.trajectory import (align, alignment, associate, ate, read_kitti, read_tum, rpe, umeyama,
                                               view_alignment)
from tests.trajfiles import from_pose_messages, write_kitti, write_tum
from matlens.schemas import REGISTRY
from matlens.stages.geometry import matrix_to_quat


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def _trajectory(n=300, seed=0):
    """A smooth camera path (metres, 30 Hz) and a drifting, noisy, displaced estimate of it."""
    rng = np.random.default_rng(seed)
    t = 1000.0 + np.arange(n) / 30.0
    ref = np.tile(np.eye(4), (n, 1, 1))
    for k, s in enumerate(t - t[0]):
        ref[k, :3, :3] = _rot(2, 0.3 * s) @ _rot(0, 0.1 * np.sin(s))
        ref[k, :3, 3] = (2 * np.cos(0.3 * s), 1.5 * np.sin(0.3 * s), 0.2 * np.sin(2 * s))
    offset = np.eye(4)
    offset[:3, :3] = _rot(1, 0.7) @ _rot(2, -0.4)
    offset[:3, 3] = (3.0, -1.0, 0.5)
    est = offset @ ref
    drift = np.cumsum(rng.normal(0, 0.002, (n, 3)), 0)
    est[:, :3, 3] += drift + rng.normal(0, 0.01, (n, 3))
    for k in range(n):
        est[k, :3, :3] = est[k, :3, :3] @ _rot(k % 3, rng.normal(0, 0.01))
    return t, ref, est


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R = _rot(0, 0.4) @ _rot(2, 1.1)
    dst = 1.7 * src @ R.T + (1, 2, 3)
    R2, t2, s2 = umeyama(src, dst, with_scale=True)
    assert np.allclose(R2, R) and np.allclose(t2, (1, 2, 3)) and s2 == pytest.approx(1.7)
    R3, t3, s3 = umeyama(src, src @ R.T + (1, 2, 3))
    assert np.allclose(R3, R) and np.allclose(t3, (1, 2, 3)) and s3 == 1.0


def test_a_nearly_straight_drive_is_aligned_by_what_its_cameras_saw():
    """A 1.3 m drive 4 cm wide (the suite's short drives), estimated in a frame turned and moved
    from the reference's, with 2 mm of position noise and 0.05 degrees of orientation noise. The
    positions leave the rotation about the drive loose: their alignment is degrees off, which moves
    a side wall 2 m away by centimetres. view_alignment, by positions and orientations, is within 0.1
    degrees, and puts what the cameras saw where the true transform does, within a millimetre."""
    rng = np.random.default_rng(2)
    n = 90
    ref = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        ref[k, :3, :3] = _rot(2, 0.2 * np.sin(k / 15)) @ _rot(0, -np.pi / 2)  # looking along +y, level
        ref[k, :3, 3] = (0.02 * np.sin(k / 10), 1.3 * k / n, 0.3)
    moved = np.eye(4)
    moved[:3, :3], moved[:3, 3] = _rot(2, 0.9) @ _rot(1, 0.05), (1.0, -2.0, 0.1)
    est = np.linalg.inv(moved) @ ref
    est[:, :3, 3] += rng.normal(0, 0.002, (n, 3))
    for k in range(n):
        est[k, :3, :3] = est[k, :3, :3] @ _rot(k % 3, np.radians(rng.normal(0, 0.05)))

    def degrees_off(T):
        return np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ moved[:3, :3].T) - 1) / 2, -1, 1)))

    by_positions, by_views = alignment(est, ref)[0], view_alignment(est, ref)
    assert degrees_off(by_positions) > 0.5
    assert degrees_off(by_views) < 0.1
    ray = np.array([1.0, 0.0, 1.0]) * np.sqrt(2)  # 2 m from the camera, 45 degrees right of its axis: a side wall

    def missed(T):  # how far such points land from where the reference's cameras saw them, mean
        seen = (est[:, :3, :3] @ ray + est[:, :3, 3]) @ T[:3, :3].T + T[:3, 3]
        return np.linalg.norm(seen - ref[:, :3, :3] @ ray - ref[:, :3, 3], axis=1).mean()
    assert missed(by_views) < missed(moved) + 0.001  # no worse than the true transform, within a millimetre
    assert missed(by_positions) > 0.015  # 2.3 cm, where the true transform leaves 3.5 mm of noise
    assert np.allclose(view_alignment(ref, ref), np.eye(4), atol=1e-9)  # pass-through poses: the identity


def test_association_pairs_nearest_stamps_once():
    a = np.array([0.0, 0.1, 0.2, 0.3, 0.5])
    b = np.array([0.005, 0.104, 0.11, 0.31, 0.9])
    ia, ib = associate(a, b, max_diff=0.02)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 3]  # 0.2 and 0.5 have no partner within 20 ms
    ia, ib = associate(a, b - 0.1, max_diff=0.02, offset=0.1)
    assert ia.tolist() == [0, 1, 3]
    # a stamp whose nearest partners are taken still pairs with a farther one within the window
    ia, ib = associate(np.array([0.0, 0.004, 0.006]), np.array([0.003, 0.005, 0.015]), max_diff=0.02)
    assert ia.tolist() == [0, 1, 2] and ib.tolist() == [2, 0, 1]


def test_ate_is_zero_for_a_rigidly_moved_copy_and_sim3_finds_the_scale():
    t, ref, _ = _trajectory(100)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = _rot(1, 0.3), (1, 2, 3)
    assert ate(t, ref, t, M @ ref)["rmse"] < 1e-9
    scaled = ref.copy()
    scaled[:, :3, 3] *= 0.5
    r = ate(t, ref, t, scaled, align_mode="sim3")
    assert r["rmse"] < 1e-9 and r["scale"] == pytest.approx(2.0)
    assert ate(t, ref, t, scaled)["rmse"] > 0.1  # a rigid alignment cannot undo the scale


def test_tum_and_kitti_files_round_trip(tmp_path):
    t, _, est = _trajectory(40)
    write_tum(tmp_path / "a.txt", t, est)
    t2, est2 = read_tum(tmp_path / "a.txt")
    assert np.allclose(t2, t, atol=1e-9) and np.allclose(est2, est, atol=1e-7)
    write_kitti(tmp_path / "a.kitti", est)
    assert np.allclose(read_kitti(tmp_path / "a.kitti"), est, atol=1e-7)
    (tmp_path / "bad.txt").write_text("# header\n1.0 2 3\n")
    with pytest.raises(ValueError, match="8 numbers"):
        read_tum(tmp_path / "bad.txt")


def test_pose_messages_become_a_trajectory():
    _, ref, _ = _trajectory(5)
    msgs = []
    for k, T in enumerate(ref):
        q = matrix_to_quat(T[:3, :3])
        msgs.append(REGISTRY.new(
            "geometry_msgs/msg/PoseStamped",
            header=REGISTRY.new("std_msgs/msg/Header", frame_id="map",
                                stamp=REGISTRY.new("builtin_interfaces/msg/Time", sec=100 + k, nanosec=250_000_000)),
            pose=REGISTRY.new("geometry_msgs/msg/Pose",
                              position=REGISTRY.new("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                              orientation=REGISTRY.new("geometry_msgs/msg/Quaternion",
                                                       x=q[0], y=q[1], z=q[2], w=q[3]))))
    stamps, poses = from_pose_messages(msgs)
    assert np.allclose(stamps, 100.25 + np.arange(5)) and np.allclose(poses, ref)


def test_rpe_time_delta_equals_frame_delta_at_a_fixed_rate():
    t, ref, est = _trajectory(120)
    by_frames = rpe(t, ref, t, est, delta=6)
    by_time = rpe(t, ref, t, est, delta=6 / 30.0, delta_unit="s")
    assert by_time["pairs"] == by_frames["pairs"]
    assert by_time["trans"]["rmse"] == pytest.approx(by_frames["trans"]["rmse"])
    assert by_time["rot"]["rmse"] == pytest.approx(by_frames["rot"]["rmse"])


# ---- against evo (GPL, dev extra only) --------------------------------------------------

def _evo():
    try:
        from evo.core import metrics, sync
        from evo.core.trajectory import PoseTrajectory3D
    except ImportError:
        pytest.skip("evo is not installed (pip install -e '.[dev]'): nothing to compare against")
    return metrics, sync, PoseTrajectory3D


@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_ate_equals_evo(mode):
    metrics, sync, PoseTrajectory3D = _evo()
    t, ref, est = _trajectory()
    if mode == "sim3":
        est[:, :3, 3] *= 0.8
    rng = np.random.default_rng(5)
    t_est = t + rng.uniform(-0.005, 0.005, len(t))  # jittered stamps, a few poses missing
    keep = np.ones(len(t), bool)
    keep[[7, 50, 51, 200]] = False
    ours = ate(t, ref, t_est[keep], est[keep], max_diff=0.01, align_mode=mode)
    traj_ref = PoseTrajectory3D(poses_se3=list(ref), timestamps=t)
    traj_est = PoseTrajectory3D(poses_se3=list(est[keep]), timestamps=t_est[keep])
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.01)
    traj_est.align(traj_ref, correct_scale=mode == "sim3")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    theirs = ape.get_all_statistics()
    assert ours["pairs"] == len(keep.nonzero()[0])
    for k in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[k] == pytest.approx(theirs[k], rel=1e-9, abs=1e-12), k
    assert ours["rmse"] > 0.005  # the comparison is not between two zeros


@pytest.mark.parametrize("delta,all_pairs", [(1, True), (10, True), (10, False)])
def test_rpe_equals_evo(delta, all_pairs):
    metrics, _, PoseTrajectory3D = _evo()
    t, ref, est = _trajectory()
    ours = rpe(t, ref, t, est, delta=delta, all_pairs=all_pairs)
    traj_ref = PoseTrajectory3D(poses_se3=list(ref), timestamps=t)
    traj_est = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    for relation, key in ((metrics.PoseRelation.translation_part, "trans"),
                          (metrics.PoseRelation.rotation_angle_deg, "rot")):
        m = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=all_pairs)
        m.process_data((traj_ref, traj_est))
        theirs = m.get_all_statistics()
        assert ours["pairs"] == len(m.error)
        for k in ("rmse", "mean", "median", "max"):
            assert ours[key][k] == pytest.approx(theirs[k], rel=1e-7, abs=1e-9), (key, k)
        assert ours[key]["rmse"] > 1e-3


def test_files_read_by_evo(tmp_path):
    _evo()
    from evo.tools import file_interface

    t, _, est = _trajectory(30)
    write_tum(tmp_path / "a.txt", t, est)
    theirs = file_interface.read_tum_trajectory_file(str(tmp_path / "a.txt"))
    assert np.allclose(theirs.timestamps, t) and np.allclose(np.array(theirs.poses_se3), est, atol=1e-7)
    write_kitti(tmp_path / "a.kitti", est)
    theirs = file_interface.read_kitti_poses_file(str(tmp_path / "a.kitti"))
    assert np.allclose(np.array(theirs.poses_se3), est, atol=1e-7)
    assert np.allclose(align(est, est)[0], est)
