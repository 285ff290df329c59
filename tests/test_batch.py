"""`matlens batch` and `diff-batch`: the same sidecars as `matlens run`, locally and on a local Ray.

The Ray tests share one local Ray (2 CPUs, no dashboard, no network) for the module; deselect
them with `-m 'not ray'`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest

from matlens.flows.analysis.diff import diff_batch, diff_runs
from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session
from matlens.flows.pipeline.batch import chains, run_batch
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.pipeline.runner import Split, process_range, run_flow
from matlens.flows.sim.simulate import simulate
from tests.conftest import ROOT, run_cli

FLOWS = ["gt-poses", "late-fusion"]
# slam on ground-truth poses: open3d's odometry sums over OpenMP threads, so its poses differ in
# the last bits between any two runs, `matlens run` against itself included; every other stage
# is deterministic and compared byte for byte.
GT = ["slam.mode=passthrough", "slam.pose_topic=/groundtruth/pose"]
SLOW = """
[stages.stats]
uses = "tests.stagekit:ImageStats"
sleep = 0.15
[stages.total]
uses = "tests.stagekit:Accumulate"
"""


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Two small sessions, and `matlens run` of both flows over a copy of each: the reference."""
    root = tmp_path_factory.mktemp("batch")
    simulate(root / "src" / "kitchen", "kitchen", frames=24, seed=3, width=160, height=120, voxel_size=0.2, workers=1, quiet=True)
    simulate(root / "src" / "office", "conference", frames=20, seed=4, width=160, height=120, voxel_size=0.2, workers=1, quiet=True)
    for name in ("kitchen", "office"):
        ref = _copy(root / "src" / name, root / "ref" / name)
        for f in FLOWS:
            run_flow(ref, load_flow(f, GT), f, quiet=True)
    return root


def _copy(src: Path, dst: Path) -> Session:
    dst.mkdir(parents=True)
    shutil.copy(src / "session.mcap", dst / "session.mcap")
    return Session.open(dst)


def _content(path):
    """A sidecar's messages without the timing channel, whose values are wall times."""
    return [(m.topic, m.log_time, bytes(m.data)) for m in LogReader([path]).messages()
            if not m.topic.endswith("/timing")]


def _same_as_reference(made, folder: Path, name: str, flows=FLOWS):
    ref = Session.open(made / "ref" / name)
    got = Session.open(folder / name)
    for f in flows:
        ref_rep = json.loads((ref.run_dir(f) / "report.json").read_text())
        rep = json.loads((got.run_dir(f) / "report.json").read_text())
        assert {k: v["key"] for k, v in rep["stages"].items()} == {k: v["key"] for k, v in ref_rep["stages"].items()}
        assert got.sidecars(f) and [p.name for p in got.sidecars(f)] == [p.name for p in ref.sidecars(f)]
        for p in ref.sidecars(f):
            assert _content(got.run_dir(f) / p.name) == _content(p), f"{name} {f} {p.name}"


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), saved]))  # tests.stagekit in the workers
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    yield ray
    ray.shutdown()
    if saved is None:
        os.environ.pop("PYTHONPATH")
    else:
        os.environ["PYTHONPATH"] = saved


def test_flows_that_share_a_stage_are_chained():
    flows = [load_flow(f) for f in ("default", "late-fusion", "oracle")]
    assert chains(flows) == [[0, 1], [2]]  # late-fusion reuses default's detect and slam; oracle shares nothing


def test_ranges_of_a_stateless_stage_merge_into_the_single_process_sidecar(made, tmp_path):
    """The range path without Ray: 24 frames in ranges of 5 (rounded up to material's batch of 8)."""
    s = _copy(made / "src" / "kitchen", tmp_path / "kitchen")
    report = run_flow(s, load_flow("gt-poses", GT), "gt-poses", quiet=True,
                      split=Split(5, lambda fn, items: map(fn, items)))
    assert report["stages"]["detect"]["frames"] == 24
    _same_as_reference(made, tmp_path, "kitchen", ["gt-poses"])


def test_local_batch_matches_run_and_goes_past_a_broken_session(made, tmp_path):
    for name in ("kitchen", "office"):
        _copy(made / "src" / name, tmp_path / name)
    broken = tmp_path / "broken"
    broken.mkdir()
    data = (made / "src" / "office" / "session.mcap").read_bytes()
    (broken / "session.mcap").write_bytes(data[: len(data) // 2])  # a recorder killed mid-way
    out = tmp_path / "batch.json"
    proc = run_cli("batch", str(tmp_path / "kitchen"), str(broken), str(tmp_path / "office"), "--flow", FLOWS[0],
                   "--flow", FLOWS[1], "--set", GT[0], "--set", GT[1], "--json", str(out))
    assert proc.returncode == 2, proc.stderr  # a pair failed: the table says which
    report = json.loads(out.read_text())
    status = {(Path(p["session"]).name, p["flow"]): p["status"] for p in report["pairs"]}
    assert status == {(s, f): "error" if s == "broken" else "ok" for s in ("kitchen", "broken", "office") for f in FLOWS}
    errors = [p["error"] for p in report["pairs"] if p["status"] == "error"]
    assert all("broken" in e and "repair" in e for e in errors)
    assert "broken" in proc.stdout and "4 of 6 pairs" in proc.stdout and "pairs" in proc.stderr  # table, progress
    late = next(p for p in report["pairs"] if p["flow"] == FLOWS[1] and p["status"] == "ok")
    assert late["stages"] == {"detect": "reused", "material": "run", "slam": "reused", "map": "run"}
    for name in ("kitchen", "office"):
        _same_as_reference(made, tmp_path, name)
    assert not (broken / "runs").exists() or not any((broken / "runs").glob("*/*.mcap"))


@pytest.mark.ray
def test_ray_batch_matches_run_then_reuses_everything(made, tmp_path, ray_local):
    for name in ("kitchen", "office"):
        _copy(made / "src" / name, tmp_path / name)
    sessions = [str(tmp_path / "*")]  # a glob, as on a shared path
    report = run_batch(sessions, FLOWS, GT, ray_address="local", range_frames=8)  # detect and material in ranges
    assert report["failed"] == 0 and report["where"].startswith("Ray")
    assert [(Path(p["session"]).name, p["flow"]) for p in report["pairs"]] == \
        [(s, f) for s in ("kitchen", "office") for f in FLOWS]
    for p in report["pairs"]:
        shared = "reused" if p["flow"] == FLOWS[1] else "run"
        assert p["stages"] == {"detect": shared, "material": "run", "slam": shared, "map": "run"}
    for name in ("kitchen", "office"):
        _same_as_reference(made, tmp_path, name)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/runs/*/*.mcap")}
    again = run_batch(sessions, FLOWS, GT, ray_address="local", range_frames=8)
    assert all(set(p["stages"].values()) == {"reused"} for p in again["pairs"])
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/runs/*/*.mcap")} == before

    table = diff_batch([tmp_path / "kitchen", tmp_path / "office", tmp_path / "missing"], *FLOWS)
    rows = {Path(r["session"]).name: r for r in table["sessions"]}
    assert "does not exist" in rows["missing"]["error"] and rows["missing"]["material_agreement"] is None
    for name in ("kitchen", "office"):
        one, _ = diff_runs(tmp_path / name, *FLOWS)
        assert one["material"]["compared"] > 10  # boxes with materials in both runs (detect on every third frame)
        assert rows[name]["material_agreement"] == one["material"]["agreement"]
        assert rows[name]["map_label_agreement"] == one["map"]["label_agreement"]
        assert rows[name]["detection_agreement"] == 1.0  # detect is shared: the same sidecar
        assert rows[name]["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)  # so is slam
    values = [rows[n]["material_agreement"] for n in ("kitchen", "office")]
    m = table["summary"]["material_agreement"]
    assert m["mean"] == pytest.approx(sum(values) / 2) and m["worst"] == min(values) and m["sessions"] == 2
    assert m["worst_session"] == rows[min(("kitchen", "office"), key=lambda n: rows[n]["material_agreement"])]["session"]


def _holder(path: Path) -> int | None:
    """The pid of the process that has `path` open (the worker writing that sidecar)."""
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            for fd in fd_dir.iterdir():
                if os.readlink(fd) == str(path):
                    return int(fd_dir.parent.name)
        except OSError:
            continue
    return None


@pytest.mark.ray
def test_a_killed_worker_is_retried_and_a_broken_session_does_not_stop_the_others(made, tmp_path, ray_local):
    flow = tmp_path / "slow.toml"
    flow.write_text(SLOW)
    ref = _copy(made / "src" / "office", tmp_path / "ref" / "office")
    run_flow(ref, load_flow(str(flow)), "slow", quiet=True)
    s = _copy(made / "src" / "office", tmp_path / "fleet" / "office")
    (tmp_path / "fleet" / "empty").mkdir()  # no session.mcap: a user error, reported
    result = {}
    worker = threading.Thread(target=lambda: result.update(run_batch(
        [str(tmp_path / "fleet" / "office"), str(tmp_path / "fleet" / "empty")], [str(flow)], ray_address="local")))
    worker.start()
    partial = (s.run_dir("slow") / "stats.mcap.partial").resolve()
    deadline = time.time() + 60
    while _holder(partial) is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.6)  # a few frames into the stage
    pid = _holder(partial)
    assert pid is not None and pid != os.getpid()
    os.kill(pid, signal.SIGKILL)
    worker.join(120)
    rows = {Path(p["session"]).name: p for p in result["pairs"]}
    assert rows["office"]["status"] == "ok" and rows["office"]["stages"] == {"stats": "run", "total": "run"}
    assert rows["empty"]["status"] == "error" and "no session.mcap" in rows["empty"]["error"]
    for name in ("stats", "total"):
        assert _content(s.run_dir("slow") / f"{name}.mcap") == _content(ref.run_dir("slow") / f"{name}.mcap")
    assert not partial.exists()


def test_process_range_reads_only_its_frames(made):
    """A range of frames 5..9 gives those five frames (latched camera info seeded), no others."""
    s = Session.open(made / "src" / "kitchen")
    times = sorted({m.log_time for m in LogReader([s.mcap]).messages(["/camera/camera/color/image_raw"])})
    info = [m.log_time for m in LogReader([s.mcap]).messages(["/camera/camera/color/camera_info"])]
    seed = max(t for t in info if t <= times[5])
    out = process_range(("tests.stagekit:ImageStats", {"gain": 1.0, "sleep": 0.0}, {}, [str(s.mcap)],
                         times[5], times[9] + 1, {"/camera/camera/color/camera_info": seed}, {}, 5))
    assert [r[0] for r in out] == times[5:10]
