"""Image transports: `--transport compressed` writes JPEG colour and lossless compressedDepth as
image_transport lays them out (checked with rosbags and Pillow, not matlens' own decoder), every
reader takes either, and a compressed session gives the raw one's detections, materials and poses."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from PIL import Image

from matlens.flows.analysis.eval import evaluate
from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session
from matlens.flows.log.summary import channel_counts
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.pipeline.runner import process_range, read_topics, run_flow
from matlens.flows.sim.simulate import simulate
from matlens.schemas.topics import COLOR, COLOR_COMPRESSED, COLOR_INFO, DEPTH, DEPTH_COMPRESSED, OTHER
from matlens.stages.images import image_array
from tests.conftest import TUM_SAMPLE, run_cli

FRAMES, W, H = 15, 320, 240
EVERY_FRAME = ["detect.every=1", "map.every=3"]


def _images(path, topics):
    """{(topic, log time): decoded message} of a session's camera images."""
    return {(m.topic, m.log_time): obj for m, obj in LogReader([path]).decoded(topics)}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same drive simulated twice, raw and compressed, each run through the default flow
    with boxes on every frame (15 votes per object, as before detect went to every third frame)."""
    root = tmp_path_factory.mktemp("transport")
    out = {}
    for transport in ("raw", "compressed"):
        simulate(root / transport, "conference", FRAMES, 0, W, H, quiet=True, transport=transport)
        session = Session.open(root / transport)
        run_flow(session, load_flow("default", EVERY_FRAME), "default", quiet=True)
        out[transport] = session
    return out


def test_compressed_session_holds_the_image_transport_topics(pair):
    raw, comp = (channel_counts(pair[t].mcap) for t in ("raw", "compressed"))
    assert raw[COLOR] == raw[DEPTH] == FRAMES and COLOR_COMPRESSED not in raw
    assert comp[COLOR_COMPRESSED] == comp[DEPTH_COMPRESSED] == FRAMES and COLOR not in comp and DEPTH not in comp
    assert set(raw) - {COLOR, DEPTH} == set(comp) - {COLOR_COMPRESSED, DEPTH_COMPRESSED}


def test_depth_is_bit_exact_and_laid_out_as_compressed_depth_image_transport(pair):
    """The 12-byte ConfigHeader (INV_DEPTH = 0, quantisation 0, 0 for 16UC1), then a PNG that
    Pillow decodes to exactly the raw depth; read through rosbags as another ROS tool would."""
    from rosbags.highlevel import AnyReader

    raw = {t: image_array(m) for (_, t), m in _images(pair["raw"].mcap, [DEPTH]).items()}
    with AnyReader([pair["compressed"].mcap]) as reader:
        conns = [c for c in reader.connections if c.topic == DEPTH_COMPRESSED]
        assert [c.msgtype for c in conns] == ["sensor_msgs/msg/CompressedImage"]
        n = 0
        for conn, t, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            assert msg.format == "16UC1; compressedDepth png"
            blob = bytes(msg.data)
            assert struct.unpack("<iff", blob[:12]) == (0, 0.0, 0.0) and blob[12:20] == b"\x89PNG\r\n\x1a\n"
            png = np.asarray(Image.open(io.BytesIO(blob[12:])), dtype=np.int64)
            assert png.shape == (H, W) and np.array_equal(png, raw[t].astype(np.int64))
            assert np.array_equal(image_array(msg), raw[t])  # matlens' decoder on rosbags' message
            n += 1
    assert n == FRAMES and any(d.max() > 255 for d in raw.values())  # 16-bit values, not 8


def test_colour_is_a_jpeg_of_the_raw_image(pair):
    raw = {t: image_array(m) for (_, t), m in _images(pair["raw"].mcap, [COLOR]).items()}
    got = _images(pair["compressed"].mcap, [COLOR_COMPRESSED])
    assert len(got) == FRAMES
    for (_, t), msg in got.items():
        assert msg.format == "rgb8; jpeg compressed bgr8"
        data = bytes(np.asarray(msg.data))
        pil = Image.open(io.BytesIO(data))
        assert pil.format == "JPEG" and pil.mode == "RGB" and pil.size == (W, H)
        mine = image_array(msg)
        assert mine.shape == (H, W, 3) and mine.dtype == np.uint8
        assert np.abs(mine.astype(int) - np.asarray(pil, int)).max() <= 2  # two JPEG decoders agree
        psnr = 10 * np.log10(255 ** 2 / np.mean((mine.astype(float) - raw[t]) ** 2))
        assert 30 < psnr < 60  # quality 90 of a noisy sensor image: close, and not the raw pixels


def test_compressed_session_runs_like_the_raw_one(pair):
    a, b = (evaluate(pair[t].root, "default") for t in ("raw", "compressed"))
    assert a["frames"] == b["frames"] == FRAMES
    da, db = a["detection"]["all"], b["detection"]["all"]
    assert db["tp"] >= da["tp"] - 1 and abs(db["precision"] - da["precision"]) <= 0.05
    objs = lambda r: {o["id"]: o["predicted"] for o in r["material"]["objects"]}  # noqa: E731
    oa, ob = objs(a), objs(b)  # the same materials; JPEG may push one unsure object below the `other` cut
    assert oa.keys() == ob.keys() and oa
    moved = [k for k in oa if oa[k] != ob[k]]
    assert len(moved) <= 1 and all(OTHER in (oa[k], ob[k]) for k in moved), (oa, ob)
    assert abs(a["poses"]["ate_m"]["rmse"] - b["poses"]["ate_m"]["rmse"]) <= 0.002
    assert abs(a["map"]["voxels"]["accuracy"] - b["map"]["voxels"]["accuracy"]) <= 0.05


def test_worker_processes_and_ranges_read_the_compressed_session(pair, tmp_path):
    """detect over two worker processes, and one range as `matlens batch` hands it to Ray, give
    the single-process run's detections on the compressed session."""
    session = pair["compressed"]
    (tmp_path / "detect.toml").write_text('[stages.detect]\nbackend = "depth"\nevery = 3\n')  # default.toml's detect
    for workers in (1, 2):
        run_flow(session, load_flow(str(tmp_path / "detect.toml")), f"w{workers}", workers=workers, force=True,
                 quiet=True)
    one, two = ({m.log_time: bytes(m.data) for m in LogReader([session.run_dir(r) / "detect.mcap"]).messages(
        ["/matlens/detections"])} for r in ("w1", "w2"))
    times = sorted(m.log_time for m in LogReader([session.mcap]).messages([COLOR_COMPRESSED]))
    assert sorted(one) == times[::3] and one == two
    spec = next(s for s in load_flow("default").stages if s.name == "detect")
    counts = channel_counts(session.mcap)
    declared = spec.stage.inputs()
    read_as = read_topics(declared, {i.topic: "session" for i in declared}, counts)
    assert read_as == {COLOR: COLOR_COMPRESSED, DEPTH: DEPTH_COMPRESSED}
    info = max(m.log_time for m in LogReader([session.mcap]).messages([COLOR_INFO]) if m.log_time <= times[5])
    out = process_range((spec.uses, spec.params, {}, [str(session.mcap)], times[5], times[9] + 1,
                         {COLOR_INFO: info}, read_as, 5))  # frames 5..9 of the log: 6 and 9 are detected
    assert [r[0] for r in out] == times[5:10]
    got = {r[0]: dict((t, d) for t, d, _ in r[1]).get("/matlens/detections") for r in out}
    assert got == {t: one.get(t) for t in times[5:10]} and sum(v is not None for v in got.values()) == 2


@pytest.mark.skipif(not TUM_SAMPLE.is_dir(), reason=f"{TUM_SAMPLE} is missing")
def test_tum_import_compressed_keeps_depth_exact(tmp_path):
    for transport in ("raw", "compressed"):
        run_cli("import", str(TUM_SAMPLE), str(tmp_path / transport), "--transport", transport,
                "--jpeg-quality", "80", check=True)
    raw = _images(tmp_path / "raw" / "session.mcap", [COLOR, DEPTH])
    comp = _images(tmp_path / "compressed" / "session.mcap", [COLOR_COMPRESSED, DEPTH_COMPRESSED])
    assert len(raw) == len(comp) == 20
    for (topic, t), msg in raw.items():
        other = comp[(COLOR_COMPRESSED if topic == COLOR else DEPTH_COMPRESSED, t)]
        if topic == DEPTH:
            assert np.array_equal(image_array(other), image_array(msg))
        else:
            err = image_array(other).astype(float) - image_array(msg)
            assert 28 < 10 * np.log10(255 ** 2 / np.mean(err ** 2)) < 60  # quality 80
    # the stages read the compressed import: every real frame is tracked, every third classified
    report = run_flow(Session.open(tmp_path / "compressed"), load_flow("default"), "default", quiet=True)
    assert all(report["stages"][s]["frames"] == 10 for s in ("detect", "slam", "map"))
    assert report["stages"]["material"]["frames"] == 4  # frames 0, 3, 6, 9


@pytest.mark.parametrize("args, words", [(["--transport", "jpeg"], "--transport must be one of raw, compressed"),
                                         (["--jpeg-quality", "0"], "--jpeg-quality must be a whole number within")])
def test_a_bad_transport_is_one_sentence(tmp_path, args, words):
    proc = run_cli("simulate", str(tmp_path / "s"), "--frames", "2", *args)
    assert proc.returncode == 2 and words in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "s").exists()


def test_record_writes_compressed_by_default_and_its_depth_exactly(tmp_path):
    """The real D435 bag played as the camera: the default session holds the compressed topics
    only, its depth equal to a `--transport raw` recording's, its colour a close JPEG of it."""
    pytest.importorskip("pyrealsense2")
    from tests.conftest import REAL_BAG

    if not REAL_BAG.is_file():
        pytest.skip(f"{REAL_BAG} is missing")
    run_cli("record", str(tmp_path / "c"), "--from-file", str(REAL_BAG), check=True)
    run_cli("record", str(tmp_path / "r"), "--transport", "raw", "--from-file", str(REAL_BAG), check=True)
    counts = channel_counts(tmp_path / "c" / "session.mcap")
    assert counts[COLOR_COMPRESSED] == counts[DEPTH_COMPRESSED] == 1 and COLOR not in counts and DEPTH not in counts
    raw = {topic: image_array(m) for (topic, _), m in _images(tmp_path / "r" / "session.mcap", [COLOR, DEPTH]).items()}
    comp = {topic: image_array(m) for (topic, _), m in
            _images(tmp_path / "c" / "session.mcap", [COLOR_COMPRESSED, DEPTH_COMPRESSED]).items()}
    assert np.array_equal(comp[DEPTH_COMPRESSED], raw[DEPTH]) and (raw[DEPTH] > 0).mean() > 0.5
    err = comp[COLOR_COMPRESSED].astype(float) - raw[COLOR]
    assert 30 < 10 * np.log10(255 ** 2 / np.mean(err ** 2)) < 60


def test_view_draws_the_compressed_images(pair, tmp_path):
    """Colour and depth as encoded images (the JPEG passed through, depth as PNG), boxes on them."""
    from matlens.flows.report.view import view
    from tests.test_view import _read_rrd

    out = tmp_path / "c.rrd"
    view(str(pair["compressed"].root), ["default"], out)
    rows, times, _ = _read_rrd(out)
    assert rows[COLOR_COMPRESSED] == rows[DEPTH_COMPRESSED] == rows["/matlens/detections"] == FRAMES
    assert times[COLOR_COMPRESSED] == times["/matlens/detections"]
    import rerun.chunk as rc

    kinds = {str(c.entity_path): set(c.to_record_batch().schema.names) for c in rc.RrdReader(out).stream()
             if str(c.entity_path) in (COLOR_COMPRESSED, DEPTH_COMPRESSED)}
    assert "EncodedImage:blob" in kinds[COLOR_COMPRESSED] and "EncodedDepthImage:blob" in kinds[DEPTH_COMPRESSED]


def test_training_crops_from_a_compressed_session(pair, tmp_path):
    """`dataset crops` cuts the same boxes from either transport; the depth crops are identical."""
    import cv2

    from matlens.flows.train.material import export_crops

    n = {t: export_crops([pair[t].root], tmp_path / t, every=5, min_side=16, quiet=True) for t in pair}
    assert n["raw"] == n["compressed"] > 0
    raw_depth = sorted((tmp_path / "raw").rglob("*_depth.png"))
    assert len(raw_depth) == n["raw"]
    for path in raw_depth:
        other = tmp_path / "compressed" / "compressed" / path.name
        assert np.array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.imread(str(other), cv2.IMREAD_UNCHANGED))


def test_import_of_a_compressed_recording_keeps_its_jpeg_and_depth_bytes(pair, tmp_path):
    """A ROS 2 MCAP already in the compressed transport, imported compressed: the images are the
    source's bytes (no second JPEG pass); imported raw: the same pixels, decoded once."""
    src = pair["compressed"].mcap
    run_cli("import", str(src), str(tmp_path / "c"), "--transport", "compressed", check=True)
    run_cli("import", str(src), str(tmp_path / "r"), check=True)
    want = {k: bytes(np.asarray(m.data)) for k, m in _images(src, [COLOR_COMPRESSED, DEPTH_COMPRESSED]).items()}
    got = {k: bytes(np.asarray(m.data)) for k, m in
           _images(tmp_path / "c" / "session.mcap", [COLOR_COMPRESSED, DEPTH_COMPRESSED]).items()}
    assert len(want) == 2 * FRAMES and got == want
    sent = _images(src, [COLOR_COMPRESSED, DEPTH_COMPRESSED])
    raw = _images(tmp_path / "r" / "session.mcap", [COLOR, DEPTH])
    assert len(raw) == 2 * FRAMES
    for (topic, t), msg in raw.items():
        source = sent[(COLOR_COMPRESSED if topic == COLOR else DEPTH_COMPRESSED, t)]
        assert np.array_equal(image_array(msg), image_array(source))
