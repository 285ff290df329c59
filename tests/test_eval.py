"""`matlens eval` and `matlens diff` on real runs of a simulated session and of TUM frames."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from matlens.flows.analysis.eval import average_precision, eval_detection, evaluate
from matlens.flows.analysis.diff import diff_runs, failing
from matlens.flows.errors import ReportError
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.analysis.runlog import Boxes, RunLog
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import Session
from matlens.flows.sim.simulate import simulate
from matlens.stages.base import stage_class

from tests.conftest import ROOT, TUM_SAMPLE, run_cli


MIN_HITS = next(p.default for p in stage_class("map").params if p.name == "min_hits")


@pytest.fixture(scope="module")
def oracle_session(tmp_path_factory):
    """A small simulated session with two runs of the oracle flow, the second with one map parameter changed."""
    root = tmp_path_factory.mktemp("eval")
    path = simulate(root / "office", "office", frames=40, seed=5, width=320, height=240)
    session = Session.open(path)
    run_flow(session, load_flow("oracle", []), "oracle")
    run_flow(session, load_flow("oracle", [f"map.min_hits={MIN_HITS + 1}"]), "oracle-hits3")
    return session


def test_eval_of_ground_truth_boxes_and_poses_is_perfect(oracle_session):
    r = evaluate(oracle_session.root, "oracle")
    d = r["detection"]
    assert not d["class_agnostic"]
    assert d["all"]["tp"] == d["all"]["gt"] > 0
    assert d["all"]["fp"] == 0 and d["all"]["precision"] == 1.0 and d["all"]["recall"] == 1.0
    assert d["all"]["ap50"] == pytest.approx(1.0) and d["all"]["map50"] == pytest.approx(1.0)
    assert d["all"]["mean_iou"] == pytest.approx(1.0)
    assert r["material"]["object_accuracy"] == 1.0 and r["material"]["detection_accuracy"] == 1.0
    p = r["poses"]
    assert p["posed_fraction"] == 1.0
    assert p["ate_m"]["rmse"] < 1e-6 and p["rpe_frame"]["trans"]["max"] < 1e-6
    assert "skipped" not in r["map"]
    assert set(r["timing"]) == {"oracle", "slam", "map"}


def test_diff_of_a_run_with_itself_shows_nothing(oracle_session):
    r, series = diff_runs(oracle_session.root, "oracle", "oracle")
    assert r["flow"]["changed"] == {} and r["flow"]["recomputed"] == []
    assert r["detection"]["agreement"] == 1.0 and r["detection"]["frames_differing"] == 0
    assert r["material"]["agreement"] == 1.0 and r["material"]["changed"] == 0
    assert r["poses"]["ate_m"]["max"] < 1e-9
    assert r["map"]["label_agreement"] == 1.0 and r["map"]["only_a"] == r["map"]["only_b"] == 0
    assert r["map"]["objects"]["added"] == r["map"]["objects"]["removed"] == r["map"]["objects"]["relabelled"] == 0
    assert not any(np.any(np.asarray(v) > 1e-9) for _, v in series.values())


def test_diff_with_one_changed_parameter_changes_only_that_stage(oracle_session):
    r, _ = diff_runs(oracle_session.root, "oracle", "oracle-hits3")
    assert r["flow"]["changed"] == {"map": {"min_hits": [MIN_HITS, MIN_HITS + 1]}}
    assert r["flow"]["shared"] == ["oracle", "slam"] and r["flow"]["recomputed"] == ["map"]
    assert r["detection"]["agreement"] == 1.0 and r["material"]["agreement"] == 1.0
    assert r["poses"]["ate_m"]["max"] < 1e-9
    assert r["map"]["voxels_a"] != r["map"]["voxels_b"] or r["map"]["label_agreement"] < 1.0


def test_diff_cli_reports_gate_and_recording(oracle_session, tmp_path):
    md, js, rrd = tmp_path / "d.md", tmp_path / "d.json", tmp_path / "d.rrd"
    proc = run_cli("diff", str(oracle_session.root), "oracle", "oracle-hits3", "--markdown", str(md), "--json", str(js),
                   "--rrd", str(rrd), "--fail-on", "map.label_agreement < 1.0 or map.only_b > 0")
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(js.read_text())
    expect_fail = report["map"]["label_agreement"] < 1.0 or report["map"]["only_b"] > 0
    assert proc.returncode == (1 if expect_fail else 0)
    assert "## Flow" in md.read_text() and (tmp_path / "d-disagreement.png").stat().st_size > 1000
    assert (tmp_path / "d-trajectory.png").is_file()
    verify = subprocess.run([str(ROOT / ".venv/bin/rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True,
                            timeout=120, start_new_session=True)
    assert verify.returncode == 0, verify.stderr
    ok = run_cli("diff", str(oracle_session.root), "oracle", "oracle", "--fail-on", "material.agreement < 1.0")
    assert ok.returncode == 0, ok.stderr
    bad = run_cli("diff", str(oracle_session.root), "oracle", "oracle", "--fail-on", "material.agreemnt < 1")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "does not report" in bad.stderr


def test_eval_cli_writes_json_and_markdown(oracle_session, tmp_path):
    proc = run_cli("eval", str(oracle_session.root), "oracle", "--json", str(tmp_path / "e.json"),
                   "--markdown", str(tmp_path / "e.md"))
    assert proc.returncode == 0, proc.stderr
    assert "AP@0.5" in proc.stdout and "ATE" in proc.stdout
    assert json.loads((tmp_path / "e.json").read_text())["detection"]["all"]["recall"] == 1.0
    assert (tmp_path / "e-confusion.png").stat().st_size > 1000 and (tmp_path / "e-trajectory.png").is_file()
    to_stdout = run_cli("eval", str(oracle_session.root), "oracle", "--json", "-", check=True)
    assert json.loads(to_stdout.stdout) == json.loads((tmp_path / "e.json").read_text())  # JSON alone, no table
    diff = run_cli("diff", str(oracle_session.root), "oracle", "oracle", "--json", "-", check=True)
    assert json.loads(diff.stdout)["material"]["agreement"] == 1.0
    missing = run_cli("eval", str(oracle_session.root), "nosuchrun")
    assert missing.returncode == 2 and "no run 'nosuchrun'" in missing.stderr


def test_metrics_without_ground_truth_are_skipped_not_zero(tmp_path):
    from matlens.flows.sources.ingest import import_tum

    session = Session.open(import_tum(TUM_SAMPLE, tmp_path / "tum", quiet=True)["path"])
    flow_file = tmp_path / "poses.toml"
    flow_file.write_text('[stages.slam]\nmode = "passthrough"\npose_topic = "/groundtruth/pose"\n')
    run_flow(session, load_flow(str(flow_file), []), "poses")
    r = evaluate(session.root, "poses")
    assert "skipped" in r["detection"] and "boxes" in r["detection"]["skipped"]
    assert "skipped" in r["material"] and "skipped" in r["map"]
    assert r["poses"]["ate_m"]["rmse"] < 1e-6
    text = run_cli("eval", str(session.root), "poses", check=True).stdout
    assert "skipped: the session has no /groundtruth/boxes" in text


def test_average_precision_and_ignored_boxes():
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 2) == pytest.approx(1 * 0.5 + (2 / 3) * 0.5)
    assert average_precision([], [], 3) == 0.0
    log = RunLog()
    gt = Boxes(["1", "2", "3"], np.array([[0, 0, 100, 100], [200, 200, 300, 300], [400, 0, 410, 10]], float),
               ["chair", "chair", "cup"], np.ones(3), ["wood", "metal", "ceramic"], np.array([1.0, 0.2, 1.0]))
    # one hit, one on the 20 %-visible box (ignored), one false positive, nothing on the tiny cup (ignored)
    det = Boxes(["a", "b", "c"], np.array([[2, 2, 100, 100], [200, 200, 300, 300], [500, 400, 600, 470]], float),
                ["chair", "chair", "chair"], np.array([0.9, 0.8, 0.7]))
    log.gt_boxes[1], log.detections[1] = gt, det
    r, matches = eval_detection(log)
    chair = r["classes"]["chair"]
    assert chair["gt"] == 1 and chair["tp"] == 1 and chair["fp"] == 1 and chair["detections"] == 2
    assert "cup" not in r["classes"] or r["classes"]["cup"]["gt"] == 0
    assert matches[1] == [(0, 0, pytest.approx(0.9604))]


def test_fail_on_needs_a_known_metric():
    report = {"material": {"agreement": 0.9}}
    assert failing(report, "material.agreement < 0.95") == ["material.agreement = 0.9 < 0.95"]
    assert failing(report, "material.agreement < 0.5") == []
    with pytest.raises(ReportError):
        failing(report, "material.agreement <")
    with pytest.raises(ReportError):
        failing(report, "material.agreemnt < 1")
    skipped = {"material": {"skipped": "a run lacks /matlens/materials"}, "map": {"label_agreement": None}}
    assert failing(skipped, "material.agreement < 0.95")[0].startswith("material.agreement not measured")
    assert failing(skipped, "map.label_agreement < 0.9") == ["map.label_agreement not measured (no value)"]


def test_the_top_view_of_false_labels_counts_what_the_map_section_reports(oracle_session, tmp_path):
    from matlens.flows.analysis.mapmetrics import FATES

    plots: dict = {}
    report = evaluate(oracle_session.root, "oracle", plots)
    xyz, fate, size = plots["labels"]
    labels = report["map"]["labels"]
    assert len(xyz) == len(fate) == labels["labelled"] > 0
    false = labels["false"]
    for name, key in (("floor", "floor"), ("wall", "wall"), ("ceiling", "ceiling"), ("other object", "other_object"),
                      ("free", "free")):
        assert int((fate == FATES.index(name)).sum()) == false[key]
    on = fate <= FATES.index("other object")
    assert on.mean() == pytest.approx(labels["precision"])
    assert size == pytest.approx(0.05) and np.all(np.isfinite(xyz))
    run_cli("eval", str(oracle_session.root), "oracle", "--markdown", str(tmp_path / "e.md"), check=True)
    assert (tmp_path / "e-false-labels.png").stat().st_size > 1000
    assert "e-false-labels.png" in (tmp_path / "e.md").read_text()
