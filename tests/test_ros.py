"""What ROS tools see in a run, read with their own libraries (mcap_ros2, rosbags): /tf against
the poses, the map's markers against the final map, the annotations against the detections."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.sim.simulate import mount, simulate
from matlens.schemas.topics import (CLASSIFIED, DETECTION_ANNOTATIONS, DETECTIONS, BOX_MATERIALS, GT_POSE, MAP_MARKERS,
                                    MAP_VOXELS, MATERIAL_COLORS, OBJECTS, SLAM_TRAJECTORY, TF)


def _matrix(t, q) -> np.ndarray:
    """4 x 4 of a translation and an (x, y, z, w) quaternion, by the textbook formula."""
    x, y, z, w = q
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


def _tf(tr) -> np.ndarray:
    return _matrix((tr.translation.x, tr.translation.y, tr.translation.z),
                   (tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w))


def _pose(p) -> np.ndarray:
    return _matrix((p.position.x, p.position.y, p.position.z),
                   (p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w))


def mcap_ros2_messages(path, topic: str) -> list[tuple[int, object]]:
    factory, out = DecoderFactory(), []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=[topic]):
            out.append((message.log_time, factory.decoder_for(channel.message_encoding, schema)(message.data)))
    return sorted(out, key=lambda x: x[0])


def rosbags_messages(path, topic: str) -> list[tuple[int, object]]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return sorted(((t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages(connections=conns)),
                      key=lambda x: x[0])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ros")
    simulate(root / "s", "office", frames=24, seed=5, width=320, height=240, fps=10.0, quiet=True)
    session = Session.open(root / "s")
    run_flow(session, load_flow("default", ["map.snapshot_every=3"]), "default", quiet=True)
    return session


def ours(session, path, topic):
    return [(m.log_time, obj) for m, obj in LogReader([path]).decoded(topics=[topic])]


@pytest.mark.parametrize("read", [mcap_ros2_messages, rosbags_messages])
def test_tf_of_slam_is_map_to_base_link_of_every_pose(run, read):
    sidecar = run.run_dir("default") / "slam.mcap"
    tfs = read(sidecar, TF)
    poses = dict(ours(run, sidecar, SLAM_TRAJECTORY))
    assert len(tfs) == len(poses) > 20
    M = mount()
    for t, msg in tfs:
        (tr,) = msg.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("map", "base_link")
        # map -> base_link, then the static mount, is the optical pose slam publishes
        assert np.allclose(_tf(tr.transform) @ M, _pose(poses[t].pose), atol=1e-6)
        assert (tr.header.stamp.sec, tr.header.stamp.nanosec) == (poses[t].header.stamp.sec, poses[t].header.stamp.nanosec)


@pytest.mark.parametrize("read", [mcap_ros2_messages, rosbags_messages])
def test_ground_truth_has_its_own_tree(run, read):
    tfs = read(run.mcap, TF)
    gt = dict(ours(run, run.mcap, GT_POSE))
    assert len(tfs) == len(gt) == 24
    for t, msg in tfs:
        (tr,) = msg.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("world", "base_link_gt")
        assert np.allclose(_tf(tr.transform) @ mount(), _pose(gt[t].pose), atol=1e-6)


@pytest.mark.parametrize("read", [mcap_ros2_messages, rosbags_messages])
def test_markers_draw_each_map_snapshot(run, read):
    sidecar = run.run_dir("default") / "map.mcap"
    markers = read(sidecar, MAP_MARKERS)
    voxels = ours(run, sidecar, MAP_VOXELS)
    assert [t for t, _ in markers] == [t for t, _ in voxels] and len(markers) >= 3
    final = voxels[-1][1]
    assert final.final
    objects = ours(run, sidecar, OBJECTS)[-1][1]
    drawn = markers[-1][1].markers
    assert drawn[0].action == 3  # DELETEALL first: each snapshot replaces the one before
    by_ns = {}
    for m in drawn[1:]:
        by_ns.setdefault(m.ns, []).append(m)
    (cubes,) = by_ns["voxels"]
    assert cubes.type == 6 and cubes.scale.x == pytest.approx(final.voxel_size)
    labels = np.asarray(final.labels)
    known = labels != 255
    centres = (np.asarray(final.ijk).reshape(-1, 3)[known] + 0.5) * final.voxel_size
    assert known.sum() > 0
    assert np.allclose([[p.x, p.y, p.z] for p in cubes.points], centres, atol=1e-9)
    colours = np.array([MATERIAL_COLORS[final.classes[k]] for k in labels[known]]) / 255
    assert np.allclose([[c.r, c.g, c.b] for c in cubes.colors], colours, atol=1e-6)
    (rest,) = by_ns["unlabelled"]
    assert len(rest.points) == (~known).sum()
    assert len(by_ns.get("objects", [])) == len(by_ns.get("labels", [])) == len(objects.objects) > 0
    for box, text, obj in zip(by_ns["objects"], by_ns["labels"], sorted(objects.objects, key=lambda o: o.id)):
        assert box.id == text.id == obj.id and box.type == 1 and text.type == 9
        assert box.scale.x == pytest.approx(obj.bbox.size.x) and box.pose.position.z == pytest.approx(obj.bbox.center.position.z)
        assert text.text.startswith(f"{obj.class_id} {obj.material} ")  # a class may be two words
        assert text.pose.position.z > obj.bbox.center.position.z + obj.bbox.size.z / 2


@pytest.mark.parametrize("read", [mcap_ros2_messages, rosbags_messages])
def test_annotations_draw_every_detection(run, read):
    sidecar = run.run_dir("default") / "material.mcap"
    notes = read(sidecar, DETECTION_ANNOTATIONS)
    dets = dict(ours(run, run.run_dir("default") / "detect.mcap", DETECTIONS))
    mats = dict(ours(run, sidecar, BOX_MATERIALS))
    classified = dict(ours(run, sidecar, CLASSIFIED))
    assert len(notes) == len(dets) == len(classified) == 8  # 24 frames, detected on every third
    boxes = 0
    for t, note in notes:
        d, m = dets[t], mats[t]
        assert len(note.points) == len(note.texts) == len(d.detections)
        assert [c.id for c in classified[t].detections] == [x.id for x in d.detections]
        for loop, text, det, mat, cls in zip(note.points, note.texts, d.detections, m.materials, classified[t].detections):
            boxes += 1
            assert loop.type == 2  # LINE_LOOP
            assert (loop.timestamp.sec, loop.timestamp.nanosec) == (d.header.stamp.sec, d.header.stamp.nanosec)
            c, w, h = det.bbox.center.position, det.bbox.size_x, det.bbox.size_y
            xy = [(p.x, p.y) for p in loop.points]
            assert np.allclose(xy, [(c.x - w / 2, c.y - h / 2), (c.x + w / 2, c.y - h / 2),
                                    (c.x + w / 2, c.y + h / 2), (c.x - w / 2, c.y + h / 2)])
            assert mat.label in text.text and cls.results[0].hypothesis.class_id in text.text  # the class head's
            colour = np.array(MATERIAL_COLORS[mat.label]) / 255
            assert np.allclose([loop.outline_color.r, loop.outline_color.g, loop.outline_color.b], colour)
    assert boxes > 0


def test_bundle_rosbag2_is_a_rosbag2_folder(run, tmp_path):
    import yaml
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    from tests.conftest import run_cli

    out = tmp_path / "bag"
    proc = run_cli("bundle", str(run.root), "default", "--rosbag2", str(out), check=True)
    files = sorted(p.name for p in out.iterdir())
    assert files == ["bag_0.mcap", "metadata.yaml"], files
    # every message of the session and the run, counted by the mcap library on the log's own files
    counts: dict[str, int] = {}
    for path in run.log("default"):
        with open(path, "rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
    total = sum(counts.values())
    assert f"{total} messages" in proc.stdout
    with AnyReader([out]) as r:
        assert sum(1 for _ in r.messages()) == total
        assert {c.topic for c in r.connections} == set(counts)
        tf = [c for c in r.connections if c.topic == TF]
        assert len(tf) == 1 and sum(1 for _ in r.messages(connections=tf)) == counts[TF]
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert set(info) == {"version", "storage_identifier", "duration", "starting_time", "message_count",
                         "topics_with_message_count", "compression_format", "compression_mode",
                         "relative_file_paths", "files"}
    assert info["storage_identifier"] == "mcap" and info["relative_file_paths"] == ["bag_0.mcap"]
    assert info["message_count"] == total == info["files"][0]["message_count"]
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]} == counts
    for t in info["topics_with_message_count"]:
        qos = yaml.safe_load(t["topic_metadata"]["offered_qos_profiles"])
        assert qos[0]["reliability"] == 1 and t["topic_metadata"]["serialization_format"] == "cdr"
    with Reader(out) as bag:  # rosbags' rosbag2 reader: times and QoS as it parses them
        assert bag.message_count == total and bag.duration == info["duration"]["nanoseconds"] + 1
        assert bag.start_time == info["starting_time"]["nanoseconds_since_epoch"]
        static = next(c for c in bag.connections if c.topic == "/tf_static")
        assert static.ext.offered_qos_profiles[0].durability.value == 1  # latched, as in the MCAP
    again = run_cli("bundle", str(run.root), "default", "--rosbag2", str(out))
    assert again.returncode == 2 and "--force" in again.stderr
    run_cli("bundle", str(run.root), "default", "--rosbag2", str(out), "--force", check=True)
    both = run_cli("bundle", str(run.root), "default", "--rosbag2", str(out), "-o", str(tmp_path / "x.mcap"))
    assert both.returncode == 2 and "one output" in both.stderr
