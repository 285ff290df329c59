"""The material stage, its networks, checkpoints, data sets, training and cross-validation,
on crops of a small simulated session (a seed no shipped model was trained on)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.reader import LogReader
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.flows.sim.simulate import simulate
from matlens.flows.train.material import (OTHER_LABEL, Samples, TrainConfig, cross_validate, evaluate_model, evaluate_real,
                                          export_crops, fit_temperature, format_table, instance_folds, load_samples,
                                          predict, train)
from matlens.schemas.topics import MATERIALS, OTHER
from matlens.stages.base import StageError
from matlens.flows.train.material import save
from matlens.stages.material import Material
from matlens.stages.crops import box_geometry, encode_depth
from matlens.flows.pipeline.derived import DiskDerived
from matlens.stages.devices import no_gpu_here
from matlens.stages.materialnet import Model, ModelError, build, load, load_imagenet, loss
from matlens.stages.modelfile import ARCHS, read
from matlens.stages.onnxgraph import OnnxModel, graph_key, onnx_model
from tests.conftest import ROOT

SHIPPED = ROOT / "flows" / "models" / "material.npz"
REAL = ROOT / "tests" / "data" / "real"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 10-frame kitchen session (seed 41, held out from the shipped model's training) and its crops."""
    root = tmp_path_factory.mktemp("material")
    simulate(root / "kitchen", "kitchen", frames=10, seed=41, fps=1.0, quiet=True)
    n = export_crops([root / "kitchen"], root / "crops", every=1, quiet=True)
    return root, n


@pytest.fixture(scope="module")
def tiny(data):
    return load_samples([data[0] / "crops"], size=32, quiet=True)


def _train_loss(net, arch, s: Samples) -> float:
    idx = np.arange(len(s))
    rgb = torch.from_numpy(s.rgb[idx].astype(np.float32))
    depth = torch.from_numpy(s.depth[idx].astype(np.float32))
    net.train()
    with torch.no_grad():
        return float(loss(arch, net(rgb, depth), torch.from_numpy(s.label)))


def test_crops_follow_the_ground_truth(data, tiny):
    root, n = data
    rows = [json.loads(line) for line in (root / "crops" / "manifest.jsonl").read_text().splitlines()]
    assert n == len(rows) == len(tiny) > 20
    assert {r["material"] for r in rows} <= set(MATERIALS) and len({r["material"] for r in rows}) >= 3
    r = rows[0]
    rgb = cv2.imread(str(root / "crops" / r["rgb"]))
    depth = cv2.imread(str(root / "crops" / r["depth"]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == rgb.shape[:2]
    x1, y1, x2, y2 = r["box"]
    assert 0 <= x1 < x2 <= rgb.shape[1] + 1 and 0 <= y1 < y2 <= rgb.shape[0] + 1
    assert tiny.rgb.shape[1:] == (3, 32, 32) and tiny.depth.shape[1:] == (6, 32, 32)
    # folds never split an object instance
    folds = instance_folds(tiny, 3, seed=0)
    for inst in set(tiny.instance):
        assert len(set(folds[tiny.instance == inst])) == 1


def test_depth_encoding_normals_and_invalid_pixels():
    """A plane tilted about the vertical axis: its normal is the plane's; a hole stays zero."""
    fx = fy = 500.0
    h = w = 40
    u = (np.arange(w) + 0.5 - 20) / fx
    z = 2.0 / (1 + 0.5 * u)  # the plane z + 0.5 x = 2
    depth = np.tile((z * 1000).astype(np.uint16), (h, 1))
    depth[10:20, 10:20] = 0
    enc = encode_depth(depth, (fx, fy, 20.0, 20.0), 40)
    n = enc[2:5, 30, 30]
    expected = -np.array([0.5, 0.0, 1.0]) / np.linalg.norm([0.5, 0.0, 1.0])
    assert np.allclose(n, expected, atol=0.02)
    assert np.all(enc[:, 12:18, 12:18] == 0) and enc[5, 30, 30] == 1


@pytest.mark.parametrize("arch", ARCHS)
def test_each_arch_learns_and_reloads_exactly(arch, tiny, tmp_path):
    cfg = TrainConfig(arch=arch, width=0.125, epochs=40, batch=16, lr=3e-3, seed=1, max_steps=25)
    torch.manual_seed(0)
    before = _train_loss(build(arch, "resnet18", 0.125, len(MATERIALS)), arch, tiny)
    net, _ = train(tiny, cfg, quiet=True)
    after = _train_loss(net, arch, tiny)
    assert after < 0.7 * before, (before, after)
    path = tmp_path / f"{arch}.npz"
    save(path, net, {"arch": arch, "backbone": "resnet18", "width": 0.125, "classes": list(MATERIALS), "size": 32,
                     "margin": 0.15, "depth_encoding": "zrel-zabs-normals-valid"})
    model = load(path.read_bytes())
    sub = tiny.subset(np.arange(8))
    assert np.array_equal(model.logits(sub.rgb.astype(np.float32), sub.depth.astype(np.float32)), predict(net, sub))


def test_training_is_deterministic(tiny):
    cfg = TrainConfig(arch="ca", width=0.125, epochs=1, batch=16, seed=3, max_steps=3)
    a, _ = train(tiny, cfg, quiet=True)
    b, _ = train(tiny, cfg, quiet=True)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_torchvision_names_and_imagenet_import():
    net = build("ca", "resnet50", 1.0, 10)
    names = set(net.state_dict())
    for name in ("rgb.conv1.weight", "rgb.bn1.running_mean", "rgb.layer1.0.conv3.weight",
                 "depth.layer4.0.downsample.1.weight", "fusion.3.level.weight", "rgb.fc.bias"):
        assert name in names
    # a stand-in ImageNet file: the rgb stream's own weights under torchvision's names
    src = build("rgb", "resnet18", 1.0, 1000).rgb.state_dict()
    dst = build("late", "resnet18", 1.0, 10)
    assert load_imagenet(dst, src) == ["rgb", "depth"]
    assert torch.equal(dst.rgb.layer3[1].conv2.weight, src["layer3.1.conv2.weight"])
    assert torch.allclose(dst.depth.conv1.weight[:, 4], src["conv1.weight"].mean(1))


@pytest.mark.parametrize("blob", [b"", b"not a model at all", b"PK\x03\x04broken zip"])
def test_corrupt_checkpoint_is_one_sentence(blob, tmp_path):
    with pytest.raises(ModelError) as err:
        load(blob)
    assert "\n" not in str(err.value) and "material model" in str(err.value)
    stage = Material(model=str(tmp_path / "m.npz"))
    stage.files["model"] = blob
    with pytest.raises(StageError, match="material.model"):
        stage.setup()


def test_checkpoint_never_unpickles_and_checks_its_network(tmp_path):
    np.savez(tmp_path / "obj.npz", __meta__=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ModelError):
        load((tmp_path / "obj.npz").read_bytes())
    net = build("rgb", "resnet18", 0.125, 10)
    save(tmp_path / "m.npz", net, {"arch": "rgb", "backbone": "resnet18", "width": 0.25, "classes": list(MATERIALS),
                                   "size": 32, "margin": 0.1, "depth_encoding": "zrel-zabs-normals-valid"})
    with pytest.raises(ModelError, match="does not fit its declared network"):
        load((tmp_path / "m.npz").read_bytes())


def test_stage_emits_one_material_per_detection(data, tiny, tmp_path):
    root, _ = data
    net, _ = train(tiny, TrainConfig(arch="late", width=0.125, epochs=1, batch=16, max_steps=2), quiet=True)
    model = tmp_path / "tiny.npz"
    save(model, net, {"arch": "late", "backbone": "resnet18", "width": 0.125, "classes": list(MATERIALS), "size": 32,
                      "margin": 0.15, "depth_encoding": "zrel-zabs-normals-valid"})
    flow = tmp_path / "f.toml"
    flow.write_text(f'[stages.detect]\nbackend = "depth"\n[stages.material]\nmodel = "{model}"\nthreshold = 0.5\n'
                    "batch = 4\n")
    session = Session.open(root / "kitchen")
    report = run_flow(session, load_flow(str(flow)), "m", quiet=True)
    assert report["stages"]["material"]["frames"] == 10
    run = session.run_dir("m")
    dets = {m.log_time: msg for m, msg in LogReader([run / "detect.mcap"]).decoded(["/matlens/detections"])}
    mats = {m.log_time: msg for m, msg in LogReader([run / "material.mcap"]).decoded(["/matlens/materials"])}
    assert set(dets) == set(mats) and sum(len(d.detections) for d in dets.values()) > 10
    for t, arr in mats.items():
        assert arr.header.stamp.sec == dets[t].header.stamp.sec and list(arr.classes) == list(MATERIALS)
        assert [m.detection_id for m in arr.materials] == [d.id for d in dets[t].detections]
        for m in arr.materials:
            p = np.asarray(m.probabilities)
            assert len(m.logits) == 10 and abs(p.sum() - 1) < 1e-5 and abs(m.confidence - p.max()) < 1e-6
            assert m.label == (MATERIALS[int(p.argmax())] if p.max() >= 0.5 else OTHER)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model yet")
def test_shipped_model_on_a_held_out_seed(data):
    scores = evaluate_model(SHIPPED, [data[0] / "crops"], quiet=True)
    assert scores["crops"]["accuracy"] >= 0.8, scores["crops"]
    meta = load(SHIPPED.read_bytes()).meta
    assert meta["command"].startswith("matlens train material") and meta["data_digest"]
    assert SHIPPED.stat().st_size <= 25e6


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model yet")
def test_default_model_resolves_from_any_cwd(data, tmp_path):
    """`matlens run` from another folder finds models/material.npz (the stage's default)."""
    root, _ = data
    flow = tmp_path / "g.toml"
    flow.write_text('[stages.detect]\nbackend = "depth"\n[stages.material]\n')
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "run", str(root / "kitchen"), "--flow", str(flow),
                           "--run", "shipped"], check=False, capture_output=True, text=True, cwd=tmp_path,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    assert (root / "kitchen" / "runs" / "shipped" / "material.mcap").is_file()


def test_cross_validation_table(tiny, tmp_path):
    result = cross_validate(tiny, folds=2, archs=("rgb", "ca"), epochs=1, width=0.125, size=32, quiet=True,
                            max_steps=2)
    json.dumps(result)
    for arch in ("rgb", "ca"):
        r = result["archs"][arch]
        assert len(r["folds"]) == 2 and 0 <= r["accuracy"]["mean"] <= 1
        assert np.array(r["confusion"]).sum() == len(tiny)  # every crop is tested exactly once
    text = format_table(result)
    assert "2-fold cross-validation by object instance" in text and "±" in text
    assert all(name in text for name in ("cardboard", "overall", "confusion (ca"))


def test_washington_layout(tmp_path):
    rng = np.random.default_rng(0)
    for cat, inst in (("coffee_mug", 1), ("coffee_mug", 2), ("soda_can", 1), ("apple", 1)):
        d = tmp_path / "w" / cat / f"{cat}_{inst}"
        d.mkdir(parents=True)
        for k in range(4):
            stem = d / f"{cat}_{inst}_1_{k + 1}"
            cv2.imwrite(f"{stem}_crop.png", rng.integers(0, 255, (50, 40, 3), dtype=np.uint8))
            cv2.imwrite(f"{stem}_depthcrop.png", rng.integers(600, 900, (50, 40), dtype=np.uint16))
            (tmp_path / f"{stem}_loc.txt").write_text("300,220\n")
    s = load_samples([tmp_path / "w"], size=32, every=2, quiet=True)
    # apple (produce) has no material in the default map; every 2nd frame of each instance
    assert len(s) == 6
    assert sorted(set(s.instance)) == ["coffee_mug/coffee_mug_1", "coffee_mug/coffee_mug_2", "soda_can/soda_can_1"]
    assert {MATERIALS[i] for i in s.label} == {"ceramic", "metal"}
    assert np.all(s.depth[:, 5] == 1)


def test_cli_train_and_bad_data(data, tmp_path):
    root, _ = data
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "train", "material", str(root / "crops"), "--arch", "rgb",
                           "--epochs", "1", "--size", "32", "--width", "0.125", "--out", str(tmp_path / "m.npz")],
                          check=False, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    meta = load((tmp_path / "m.npz").read_bytes()).meta
    assert meta["command"].startswith("matlens train material") and "--arch rgb" in meta["command"]
    assert meta["arch"] == "rgb" and len(meta["data_digest"]) == 32 and meta["history"][0]["val_accuracy"] >= 0
    bad = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "train", "material", str(tmp_path), "--out",
                          str(tmp_path / "x.npz")], check=False, capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "manifest.jsonl" in bad.stderr


@pytest.mark.parametrize("arch", ["rgb", "late", "ca"])
def test_efficientnet_backbone_starts_from_the_imagenet_prior(arch, data, tmp_path):
    """An EfficientNet model starts as the ImageNet classifier mapped to materials, trains, and
    reloads exactly with its table and temperature from the file alone."""
    s = load_samples([data[0] / "crops"], size=64, square=True, norm="tf", quiet=True).subset(np.arange(12))
    cfg = TrainConfig(arch=arch, backbone="efficientnet-lite0", width=0.125, epochs=1, batch=6, max_steps=2)
    net, _ = train(s, cfg, quiet=True)
    table = net.prior.table.numpy()
    assert table.shape == (len(MATERIALS), 1000) and table.sum() > 300 and table.sum(0).max() == 1
    assert not any(v.requires_grad for k, v in net.rgb.named_parameters() if not k.startswith("_fc."))
    meta = {"arch": arch, "backbone": "efficientnet-lite0", "width": 0.125, "classes": list(MATERIALS), "size": 64,
            "margin": 0.15, "crop": "square", "rgb_norm": "tf", "temperature": 2.0,
            "depth_encoding": "zrel-zabs-normals-valid"}
    save(tmp_path / "e.npz", net, meta)
    model = load((tmp_path / "e.npz").read_bytes())
    np.testing.assert_allclose(model.logits(s.rgb[:4].astype(np.float32), s.depth[:4].astype(np.float32)) * 2.0,
                               predict(net, s.subset(np.arange(4))), rtol=1e-4, atol=1e-4)
    assert model.square and model.norm == "tf"


def test_frozen_efficientnet_trains_on_cached_features_and_names_its_wheel(data, tmp_path):
    """A frozen EfficientNet `rgb` model trains its head on cached features, keeps the ImageNet
    stream byte for byte, stores only the head (the stream is read back from the wheel it names,
    checked by SHA-256), and gives a crop unlike every training crop the prior alone."""
    from matlens.flows.analysis.realset import read_labelled_set
    from matlens.stages.efficientnet import imagenet_state
    from matlens.stages.modelfile import imagenet_source
    from matlens.stages.crops import encode

    s = load_samples([data[0] / "crops"], size=64, square=True, norm="tf", quiet=True)
    train_set, val = s.subset(np.arange(0, len(s), 2)), s.subset(np.arange(1, len(s), 2))
    cfg = TrainConfig(arch="rgb", backbone="efficientnet-lite0", epochs=4, batch=8, lr=1e-2, classifier_lr=0)
    net, history = train(train_set, cfg, val, quiet=True)
    assert len(history) == 4 and float(net.head.weight.abs().sum()) > 0
    wheel = imagenet_state("lite0")
    assert all(torch.equal(v, wheel[k]) for k, v in net.rgb.state_dict().items())
    meta = {"arch": "rgb", "backbone": "efficientnet-lite0", "width": 0.25, "classes": list(MATERIALS), "size": 64,
            "margin": 0.15, "crop": "square", "rgb_norm": "tf", "temperature": 1.0, "frozen": "rgb",
            "initial_weights": imagenet_source("lite0"), "depth_encoding": "zrel-zabs-normals-valid"}
    save(tmp_path / "f.npz", net, meta)
    assert (tmp_path / "f.npz").stat().st_size < 200_000  # the head and the prior table, not 4.7 M weights
    model = load((tmp_path / "f.npz").read_bytes())
    rgb, depth = val.rgb[:6].astype(np.float32), val.depth[:6].astype(np.float32)
    np.testing.assert_allclose(model.logits(rgb, depth), predict(net, val.subset(np.arange(6))), rtol=1e-4, atol=1e-4)
    with torch.no_grad():  # the limit, the held-out crops' 99.5th percentile, holds the other (training) crops too
        pooled = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(net.rgb.levels(torch.from_numpy(train_set.rgb.astype(np.float32)))[-1], 1), 1)
        assert float((net.novelty(pooled) <= net.max_distance).float().mean()) >= 0.9
        frame = read_labelled_set(REAL).frames[0]  # a real frame lies far beyond renders: the prior alone
        x = torch.from_numpy(encode(frame.rgb, frame.depth_mm, frame.intrinsics, frame.boxes[0].box, 64, 0.15, True, "tf")[0])[None]
        p = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(net.rgb.levels(x)[-1], 1), 1)
        assert float(net.novelty(p)[0]) > float(net.max_distance)
        np.testing.assert_allclose(net(x, None)[0].numpy(), net.prior(net.rgb._fc(p)).numpy(), rtol=1e-5)
    # fine-tuning (--init) on other crops re-standardises the features without changing what the head says
    again, _ = train(val, TrainConfig(arch="rgb", backbone="efficientnet-lite0", epochs=1, max_steps=0, classifier_lr=0,
                                      init=str(tmp_path / "f.npz")), quiet=True)
    assert not torch.allclose(again.feature_mean, net.feature_mean)
    with torch.no_grad():
        np.testing.assert_allclose((again.head((pooled - again.feature_mean) / again.feature_std)).numpy(),
                                   (net.head((pooled - net.feature_mean) / net.feature_std)).numpy(), rtol=1e-3, atol=1e-3)
    bad = {**meta, "initial_weights": {**meta["initial_weights"], "sha256": "0" * 64}}
    save(tmp_path / "g.npz", net, bad)
    with pytest.raises(ModelError, match=r"^was trained on .* install that version$") as err:
        load((tmp_path / "g.npz").read_bytes())
    assert "corrupt" not in str(err.value)
    # a file from before the novelty check (no standardisation, limit or head temperature) loads as the identity
    z = dict(np.load(tmp_path / "f.npz"))
    old = {k: v for k, v in z.items() if k not in ("feature_mean", "feature_std", "max_distance", "head_temperature")}
    np.savez(tmp_path / "old.npz", **old)
    assert float(load((tmp_path / "old.npz").read_bytes()).net.max_distance) == float("inf")
    np.savez(tmp_path / "nan.npz", **{**z, "max_distance": np.array(np.nan, np.float32)})
    with pytest.raises(ModelError, match="novelty limit"):
        load((tmp_path / "nan.npz").read_bytes())


def test_a_frozen_head_learns_to_be_unsure_where_the_truth_is_other(data, tmp_path):
    """Outlier exposure (`--other-weight`): crops whose truth is `other` (here every wood crop,
    relabelled) teach the head to spread its probability there instead of naming the nearest
    material, and the crops that have a material keep theirs; without it those crops are skipped.
    Judged on the features the head was trained on (the same seeded augmentation): ten crops
    cannot show that it carries over to unseen views, which the held-out rooms do (README)."""
    from matlens.flows.train.material import _imagenet_features

    root, _ = data
    crops = tmp_path / "crops"
    rows = [json.loads(line) for line in (root / "crops" / "manifest.jsonl").read_text().splitlines()]
    assert sum(r["material"] == "wood" for r in rows) >= 6
    for r in rows:
        for key in ("rgb", "depth"):
            (crops / r[key]).parent.mkdir(parents=True, exist_ok=True)
            (crops / r[key]).write_bytes((root / "crops" / r[key]).read_bytes())
    (crops / "manifest.jsonl").write_text("".join(json.dumps({**r, "material": OTHER if r["material"] == "wood"
                                                              else r["material"]}) + "\n" for r in rows))
    kept = load_samples([crops], size=64, square=True, norm="tf", quiet=True)
    s = load_samples([crops], size=64, square=True, norm="tf", quiet=True, other=True)
    assert (s.label == OTHER_LABEL).sum() == len(s) - len(kept) >= 6 and OTHER_LABEL not in kept.label
    known = s.label >= 0

    def top(other_weight):
        cfg = TrainConfig(arch="rgb", backbone="efficientnet-lite0", epochs=40, batch=8, lr=1e-2, classifier_lr=0,
                          other_weight=other_weight)
        net, _ = train(s, cfg, quiet=True)
        with torch.no_grad():
            pooled, logits = _imagenet_features(net, s, np.random.default_rng(cfg.seed), True, "")
            p = torch.softmax(net.from_pooled(pooled, logits), 1).numpy()
        return p[~known].max(1), float((p[known].argmax(1) == s.label[known]).mean())

    plain, plain_right = top(0.0)
    exposed, exposed_right = top(1.0)
    # the confidence on `other` crops falls by 0.25 or more (session 20's renderer: 0.80 -> 0.45 median)
    assert np.median(plain) > 0.6 and np.median(exposed) < np.median(plain) - 0.25 and exposed.mean() < plain.mean() - 0.2
    assert exposed_right >= plain_right - 0.05 and exposed_right >= 0.85  # 0.875 with session 20's renderer
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "train", "material", str(crops), "--arch", "ca",
                           "--other-weight", "0.5", "--out", str(tmp_path / "x.npz")],
                          check=False, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "frozen head only" in proc.stderr
    ca = ROOT / "flows" / "models" / "material-ca.npz"  # no frozen stream to share a class head with
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "train", "material", str(crops), "--arch", "rgb",
                           "--backbone", "efficientnet-lite0", "--classifier-lr", "0", "--class-head", str(ca),
                           "--out", str(tmp_path / "x.npz")], check=False, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--class-head" in proc.stderr
    assert not (tmp_path / "x.npz").exists()
    scores = evaluate_model(SHIPPED, [crops], quiet=True)  # `eval material` scores the rest and counts these apart
    assert scores["crops"]["n"] == len(kept) and scores["other"]["crops"] == len(s) - len(kept)
    assert scores["other"]["objects"] == len({r["instance"] for r in rows if r["material"] == "wood"})


def test_temperature_fit():
    rng = np.random.default_rng(0)
    label = rng.integers(0, 3, 4000)
    z = rng.normal(0, 1, (4000, 3))
    z[np.arange(4000), label] += 2.0  # the true log-odds are 2 z: on 3 z, T comes out near 1.5
    assert 1.3 < fit_temperature(z * 3, label) < 1.7


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model yet")
def test_eval_material_on_the_real_set(tmp_path):
    out = tmp_path / "real.json"
    proc = subprocess.run([sys.executable, "-m", "matlens.flows.cli", "eval", "material", str(REAL), "--json", str(out)],
                          check=False, capture_output=True, text=True, cwd=tmp_path,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    r = json.loads(out.read_text())
    assert set(r) >= {"boxes", "accuracy", "confident_wrong", "per_material", "per_box"} and r["boxes"] == 38
    assert sum(m["boxes"] for m in r["per_material"].values()) == 38 and r["per_material"]["plastic"]["boxes"] == 19
    assert "boxes right" in proc.stdout and "confidently wrong" in proc.stdout
    # the default model: every real crop lies beyond its renders (the prior answers), and few are confidently wrong
    assert r["novel"] == 38 and r["confident_wrong"] <= 3 and r["accuracy"] >= 0.3
    # the crops are the stage's: scoring through the stage code path gives the same labels
    direct = evaluate_real(SHIPPED, REAL)
    assert [b["predicted"] for b in direct["per_box"]] == [b["predicted"] for b in r["per_box"]]


def test_device_auto_is_the_cpu_here_and_cuda_without_a_gpu_is_one_sentence():
    stage = Material(device="cuda")
    stage.files["model"] = SHIPPED.read_bytes()
    if torch.cuda.is_available():
        stage.setup()
        assert stage.model.device == "cuda"
    else:
        with pytest.raises(StageError, match="material.device is cuda, but torch sees no CUDA GPU"):
            stage.setup()
    auto = Material(device="auto")
    auto.files["model"] = SHIPPED.read_bytes()
    auto.setup()
    assert auto.model.device == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("name", ["material.npz", "material-ca.npz", "material-late.npz"])
def test_onnxruntime_gives_the_outputs_of_torch(name):
    """The stage's CPU runtime (the network exported to onnxruntime) against torch, on the real
    set's crops: logits within float rounding, the same labels and the same novel boxes."""
    from matlens.flows.analysis.realset import read_labelled_set

    path = ROOT / "flows" / "models" / name
    torch_model, ort_model = load(path.read_bytes()), onnx_model(path.read_bytes(), 1)
    enc, geometry = [], []
    for frame in read_labelled_set(REAL).frames:
        for b in frame.boxes:
            enc.append(torch_model.encode(frame.rgb, frame.depth_mm, frame.intrinsics, b.box))
            geometry.append(box_geometry(b.box, frame.intrinsics, frame.rgb.shape, enc[-1][1]))
    rgb, depth = np.stack([e[0] for e in enc]), np.stack([e[1] for e in enc])
    want, got = torch_model.predict(rgb, depth, np.array(geometry)), ort_model.predict(rgb, depth, np.array(geometry))
    np.testing.assert_allclose(got[0], want[0], atol=1e-4)
    assert np.array_equal(got[0].argmax(1), want[0].argmax(1))
    if want[1] is not None:
        np.testing.assert_allclose(got[1], want[1], atol=2e-3)
        assert np.array_equal(got[2], want[2])
    np.testing.assert_allclose(ort_model.logits(rgb[:3], depth[:3]), want[0][:3], atol=1e-4)
    assert ort_model.logits(rgb[:0], depth[:0]).shape == (0, len(torch_model.classes))


def test_the_stage_runs_onnxruntime_on_the_cpu_unless_told_torch():
    stages = {r: Material(runtime=r) for r in ("auto", "torch")}
    for stage in stages.values():
        stage.files["model"] = SHIPPED.read_bytes()
        stage.setup()
    assert isinstance(stages["auto"].model, OnnxModel) == (not torch.cuda.is_available())
    assert isinstance(stages["torch"].model, Model)


# The material stage set up in a process of its own on a graph store at argv[1]; prints whether it
# imported torch and the logits of a fixed batch.
_STAGE_IN_A_PROCESS = """
import json, sys
from pathlib import Path
import numpy as np
from matlens.flows.pipeline.derived import DiskDerived
from matlens.stages.material import Material
stage = Material()
stage.files["model"] = Path(sys.argv[2]).read_bytes()
stage.derived = DiskDerived(Path(sys.argv[1]))
stage.setup()
rgb = np.random.default_rng(0).normal(size=(4, 3, stage.model.size, stage.model.size)).astype(np.float32)
print(json.dumps({"torch": "torch" in sys.modules, "logits": stage.model.logits(rgb, None).tolist()}))
"""


def test_a_kept_graph_runs_the_stage_without_torch(tmp_path):
    """The first process exports the graph (torch) and keeps it; the second finds it, never
    imports torch, and gives the same logits, equal to torch's within float rounding."""
    if not no_gpu_here():
        pytest.skip("a GPU is visible here: `auto` runs the network in torch, so torch is imported")
    runs = [json.loads(subprocess.run([sys.executable, "-c", _STAGE_IN_A_PROCESS, str(tmp_path), str(SHIPPED)],
                                      capture_output=True, text=True, check=True, cwd=ROOT).stdout)
            for _ in range(2)]
    assert runs[0]["torch"] and not runs[1]["torch"]
    assert runs[0]["logits"] == runs[1]["logits"]
    assert len(list(tmp_path.glob("material-onnx-*.blob"))) == 1
    model = load(SHIPPED.read_bytes())
    rgb = np.random.default_rng(0).normal(size=(4, 3, model.size, model.size)).astype(np.float32)
    np.testing.assert_allclose(runs[1]["logits"], model.logits(rgb, None), atol=1e-4)


def test_a_damaged_or_stale_graph_is_exported_again(tmp_path):
    """A kept graph whose bytes no longer match their name is never used; one that matches but
    is no graph is replaced by a fresh export; another model file has another key."""
    data = SHIPPED.read_bytes()
    store = DiskDerived(tmp_path)
    want = onnx_model(data, 1, store).logits(np.zeros((2, 3, 160, 160), np.float32), None)
    (kept,) = tmp_path.glob("*.blob")
    key = kept.name.split(".")[0]
    kept.write_bytes(kept.read_bytes()[:-1] + b"x")  # damaged: the SHA-256 in its name fails
    assert store.get(key) is None
    store.put(key, b"not an onnx graph")  # whole, but nothing onnxruntime loads
    got = onnx_model(data, 1, store).logits(np.zeros((2, 3, 160, 160), np.float32), None)
    np.testing.assert_array_equal(got, want)
    assert store.get(key) not in (None, b"not an onnx graph")
    other = (ROOT / "flows" / "models" / "material-ca.npz").read_bytes()
    assert graph_key(other, read(other)[0]) != key == graph_key(data, read(data)[0])


def test_the_networks_give_the_same_outputs_on_a_gpu():
    """Material and class logits on the GPU against the CPU, within float tolerance."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA GPU here: the GPU and CPU outputs cannot be compared on this machine")
    cpu, gpu = load(SHIPPED.read_bytes()), load(SHIPPED.read_bytes()).to("cuda")
    rng = np.random.default_rng(0)
    rgb = rng.normal(size=(16, 3, cpu.size, cpu.size)).astype(np.float32)
    depth = rng.normal(size=(16, 6, cpu.size, cpu.size)).astype(np.float32)
    geometry = np.stack([box_geometry((40.0, 60.0, 200.0, 300.0), (615.0, 615.0, 320.0, 240.0), (480, 640), d)
                         for d in depth])
    assert np.allclose(cpu.logits(rgb, depth), gpu.logits(rgb, depth), atol=1e-3)
    assert np.allclose(cpu.predict(rgb, depth, geometry)[1], gpu.predict(rgb, depth, geometry)[1], atol=1e-3)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model yet")
def test_boxes_below_min_score_are_not_examined(data):
    """material.min_score: a box the detector scored below it gets uniform probabilities
    (`other`) and the class `unknown`; every other box gets what it gets with min_score 0
    (within float rounding: it goes through the network in a smaller batch)."""
    session = Session.open(data[0] / "kitchen")
    flows = {}
    for run, score in (("all", 0.0), ("sure", 0.3)):
        run_flow(session, load_flow("default", [f"material.min_score={score}", "map.every=0"]), run, quiet=True)
        flows[run] = session.run_dir(run)

    def read(run, topic):
        return [msg for _, msg in LogReader([flows[run] / "material.mcap"]).decoded([topic])]

    dets = [msg for _, msg in LogReader([flows["all"] / "detect.mcap"]).decoded(["/matlens/detections"])]
    scores = np.array([d.results[0].hypothesis.score for arr in dets for d in arr.detections])
    assert (scores < 0.3).sum() >= 3 and (scores >= 0.3).sum() >= 3, scores
    pairs = list(zip(*(sum((list(a.materials) for a in read(r, "/matlens/materials")), []) for r in flows)))
    classes = list(zip(*(sum((list(a.detections) for a in read(r, "/matlens/detections/classified")), [])
                         for r in flows)))
    assert len(pairs) == len(classes) == len(scores)
    for score, (full, fast), (cfull, cfast) in zip(scores, pairs, classes):
        assert full.detection_id == fast.detection_id == cfast.id
        if score >= 0.3:
            np.testing.assert_allclose(full.logits, fast.logits, atol=1e-5)  # batched otherwise: rounding
            assert full.label == fast.label and [h.hypothesis.class_id for h in cfull.results] == \
                [h.hypothesis.class_id for h in cfast.results]
        else:
            np.testing.assert_allclose(fast.probabilities, 0.1, rtol=1e-6)
            assert fast.label == OTHER and [h.hypothesis.class_id for h in cfast.results] == ["unknown"]
            assert cfast.results[0].hypothesis.score == pytest.approx(score)
