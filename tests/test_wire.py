"""The wire: every type round-trips through a real MCAP file, and other tools read matlens files."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from matlens.flows.log.reader import LogReader
from matlens.flows.log.writer import LogWriter
from matlens.schemas import REGISTRY, TOPICS, CdrError
from matlens.schemas.msgdef import parse_msg, split_schema_text
from tests.conftest import ROOT, fill

CUSTOM = [t for t in REGISTRY.types() if t.startswith(("matlens_msgs/", "vision_msgs/"))]
STANDARD = ["sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/CompressedImage",
            "sensor_msgs/msg/PointCloud2", "geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage",
            "visualization_msgs/msg/MarkerArray", "foxglove_msgs/msg/ImageAnnotations"]
ALL = CUSTOM + STANDARD
T0 = 1_700_000_000_000_000_000


def _write_all(path: Path, rng, per_type: int = 3) -> dict[str, list]:
    written = {t: [fill(t, rng) for _ in range(per_type)] for t in ALL}
    with LogWriter(path) as w:
        for i in range(per_type):
            for t in ALL:
                w.write("/test/" + t.replace("/msg/", "/"), t, written[t][i], T0 + i * 1000)
    return written


@pytest.fixture(scope="module")
def all_types_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("wire") / "all.mcap"
    written = _write_all(path, np.random.default_rng(7))
    return path, written


def test_custom_types_are_registered():
    for name in ["MaterialArray", "Material", "ObjectArray", "Object3D", "VoxelLabels", "TrackingState",
                 "StageTiming", "LabeledBox2DArray"]:
        assert f"matlens_msgs/msg/{name}" in REGISTRY
    assert "vision_msgs/msg/Detection2DArray" in REGISTRY
    assert REGISTRY.cls("matlens_msgs/msg/TrackingState").LOST == 2
    assert REGISTRY.cls("matlens_msgs/msg/VoxelLabels").UNLABELLED == 255


def test_every_type_round_trips_through_mcap(all_types_file):
    path, written = all_types_file
    got: dict[str, list] = {t: [] for t in ALL}
    for msg, obj in LogReader([path]).decoded():
        got[msg.type].append(obj)
    for t in ALL:
        assert len(got[t]) == len(written[t]), t
        for a, b in zip(written[t], got[t]):
            da, db = a.to_dict(), b.to_dict()
            for field in da:  # field by field, so a failure names the field
                assert da[field] == pytest.approx(db[field]) if isinstance(da[field], float) else da[field] == db[field], (t, field)
            assert a == b


def _plain(v):
    """mcap_ros2's dynamic objects and bytes -> the same plain form as Message.to_dict()."""
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, "__slots__") and not isinstance(v, (int, float, str)):
        return {k: _plain(getattr(v, k)) for k in v.__slots__}
    return v


def test_files_pass_crc_validation(all_types_file):
    path, _ = all_types_file
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == 3 * len(ALL)
        assert reader.get_summary().statistics.message_count == 3 * len(ALL)


def test_mcap_ros2_decoder_reads_every_type(all_types_file):
    path, written = all_types_file
    factory = DecoderFactory()
    index = {t: 0 for t in ALL}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            decoder = factory.decoder_for(channel.message_encoding, schema)
            theirs = _plain(decoder(message.data))
            ours = written[schema.name][index[schema.name]].to_dict()
            index[schema.name] += 1
            assert theirs == ours, schema.name
    assert all(n == 3 for n in index.values())


def test_rosbags_anyreader_deserializes_every_type(all_types_file):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path, written = all_types_file
    seen = {t: 0 for t in ALL}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _t, raw in reader.messages():
            obj = reader.deserialize(raw, conn.msgtype)
            ours = written[conn.msgtype][seen[conn.msgtype]]
            seen[conn.msgtype] += 1
            for field in ours._fields:  # compare every top-level scalar and array field
                mine, theirs = getattr(ours, field), getattr(obj, field)
                if isinstance(mine, np.ndarray):
                    assert np.array_equal(np.asarray(theirs), mine), (conn.msgtype, field)
                elif isinstance(mine, (int, float, str, bool)):
                    assert theirs == mine, (conn.msgtype, field)
                elif isinstance(mine, list):
                    assert len(theirs) == len(mine), (conn.msgtype, field)
    assert all(n == 3 for n in seen.values())


def test_rerun_mcap_check_passes(all_types_file):
    path, _ = all_types_file
    rerun = shutil.which("rerun", path=str(Path(ROOT / ".venv" / "bin"))) or shutil.which("rerun")
    assert rerun, "rerun CLI not installed"
    proc = subprocess.run([rerun, "mcap", "check", str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith(("ok", "warn", "error", "fail"))]
    assert len(rows) == len(ALL) and all(r.startswith("ok") for r in rows), proc.stdout


def test_schema_text_lists_each_dependency_once():
    text = REGISTRY.schema_text("vision_msgs/msg/Detection2DArray")
    bodies = split_schema_text("vision_msgs/msg/Detection2DArray", text)
    assert "std_msgs/msg/Header" in bodies and "vision_msgs/msg/BoundingBox2D" in bodies
    assert text.count("MSG: std_msgs/Header") == 1
    assert text.count("MSG: geometry_msgs/Pose\n") == 1
    for name, body in bodies.items():
        assert parse_msg(name, body).fields == REGISTRY.definition(name).fields


def test_foreign_schema_text_registers_and_decodes(tmp_path):
    """A type matlens has never seen decodes from the schema text stored in the file."""
    from matlens.schemas import Registry

    foreign = Registry(msg_dir=tmp_path)  # empty registry: knows nothing
    path = tmp_path / "x.mcap"
    msg = fill("matlens_msgs/msg/ObjectArray", np.random.default_rng(3))
    with LogWriter(path) as w:
        w.write("/objects", "matlens_msgs/msg/ObjectArray", msg, T0)
    (m,) = list(LogReader([path], registry=foreign).messages())
    assert m.decode(foreign).to_dict() == msg.to_dict()


def test_images_decode_without_copy():
    data = np.arange(640 * 480 * 3, dtype=np.uint32).astype(np.uint8)
    img = REGISTRY.new("sensor_msgs/msg/Image", height=480, width=640, encoding="rgb8", step=1920, data=data)
    raw = REGISTRY.encode("sensor_msgs/msg/Image", img)
    back = REGISTRY.decode("sensor_msgs/msg/Image", raw)
    assert back.data.base is not None and not back.data.flags.writeable
    assert np.array_equal(back.data, data)


def test_a_sequence_of_flat_messages_encodes_from_an_array_as_from_objects(rng):
    """A CUBE_LIST's points and colours given as N x 3 and N x 4 arrays (schemas/cdr.py's block
    path) make the same bytes as Point and ColorRGBA objects, which mcap_ros2 decodes back."""
    centres, colours = rng.normal(size=(257, 3)), rng.random((257, 4)).astype(np.float32)
    as_objects = REGISTRY.new("visualization_msgs/msg/Marker", ns="v", type=6, points=[
        REGISTRY.new("geometry_msgs/msg/Point", x=x, y=y, z=z) for x, y, z in centres], colors=[
        REGISTRY.new("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a) for r, g, b, a in colours])
    as_arrays = REGISTRY.new("visualization_msgs/msg/Marker", ns="v", type=6, points=centres, colors=colours)
    raw = REGISTRY.encode("visualization_msgs/msg/Marker", as_arrays)
    assert raw == REGISTRY.encode("visualization_msgs/msg/Marker", as_objects)
    empty = REGISTRY.new("visualization_msgs/msg/Marker", points=np.zeros((0, 3)), colors=np.zeros((0, 4)))
    assert REGISTRY.encode("visualization_msgs/msg/Marker", empty) == REGISTRY.encode(
        "visualization_msgs/msg/Marker", REGISTRY.new("visualization_msgs/msg/Marker"))
    with pytest.raises(CdrError, match="N x 3"):
        REGISTRY.encode("visualization_msgs/msg/Marker", REGISTRY.new("visualization_msgs/msg/Marker",
                                                                       points=centres[:, :2]))


@pytest.mark.parametrize("cut", [0, 3, 4, 10, 40])
def test_malformed_messages_raise_cdr_error(cut, rng):
    raw = REGISTRY.encode("vision_msgs/msg/Detection2DArray", fill("vision_msgs/msg/Detection2DArray", rng))
    with pytest.raises(CdrError):
        REGISTRY.decode("vision_msgs/msg/Detection2DArray", raw[:cut])


def test_encoding_a_wrong_value_names_the_type():
    bad = REGISTRY.new("sensor_msgs/msg/CameraInfo", k=[1.0, 2.0])
    with pytest.raises(CdrError, match="CameraInfo.*9 values"):
        REGISTRY.encode("sensor_msgs/msg/CameraInfo", bad)


def test_readme_lists_every_topic():
    readme = (ROOT / "schemas" / "README.md").read_text()
    for topic in TOPICS:
        assert f"`{topic.name}`" in readme and topic.type in readme, topic.name
