"""Issue 19: bad input is one sentence and exit 2, and nothing recorded is ever lost or altered.

One test per defect of the issue (named after it), a sampled truncation and bit-flip sweep over
every reader, kill -9 at several points of run, simulate, record and repair, and concurrent
runs. Everything runs the real code on real files; the CLI is called in-process where a kill
is not needed (it is the same `main()`), in a subprocess where it is.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import resource
import shutil
import signal
import stat
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from matlens.flows import cli
from matlens.flows.errors import LogError
from matlens.flows.log.reader import LogReader
from matlens.flows.log.repair import repair
from matlens.flows.log.session import Session, run_problem
from matlens.flows.log.summary import summarize
from matlens.flows.log.writer import LogWriter
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.sim.simulate import simulate
from matlens.schemas import REGISTRY
from matlens.stages import crops, materialnet
from matlens.stages.base import ModelError
from tests.conftest import ROOT, TUM_SAMPLE, fill
from tests.rsbag import REAL_BAG, repeated_bag

T0 = 1_700_000_000_000_000_000
FLOW = """
description = "safety test flow"
[stages.stats]
uses = "tests.stagekit:ImageStats"
gain = 2.0
[stages.total]
uses = "tests.stagekit:Accumulate"
"""
SWEEP = settings(max_examples=6, deadline=None, derandomize=True, database=None,
                 suppress_health_check=list(HealthCheck))
FULL_SWEEP = settings(SWEEP, max_examples=150, derandomize=False)


def matlens(*args: str) -> tuple[int, str, str]:
    """`matlens ARGS` in this process: (exit status, stdout, stderr); any traceback fails the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli.main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


def one_sentence(rc: int, err: str) -> None:
    """Exit 2 and one line `matlens: error: ...` (progress lines of a writer may come before it)."""
    ours = [line for line in err.splitlines() if line.startswith("matlens")]
    assert rc == 2 and len(ours) == 1 and ours[0].startswith("matlens: error: "), err
    assert "Traceback" not in err


def spawn(*args: str, **kw) -> subprocess.Popen:
    kw.setdefault("stdout", subprocess.PIPE)
    return subprocess.Popen([sys.executable, "-m", "matlens.flows.cli", *map(str, args)], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, **kw)


def digest(path: Path) -> str:
    return hashlib.blake2b(path.read_bytes(), digest_size=16).hexdigest()


def tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): digest(p) for p in sorted(root.rglob("*")) if p.is_file()}


def wait_for(cond, proc: subprocess.Popen | None = None, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc is None or proc.poll() is None, "the process ended first"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def kill(proc: subprocess.Popen) -> None:
    """kill -9 of the command and its worker processes (its own process group)."""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(f).get_summary().chunk_indexes]


def many_chunks(path: Path, n: int = 40, chunk: int = 8 << 10) -> Path:
    """A finished multi-chunk file of images, camera info and detections (like a recorder's)."""
    rng = np.random.default_rng(3)
    with LogWriter(path, chunk_size=chunk) as w:
        for i in range(n):
            t = T0 + i * 33_333_333
            img = REGISTRY.new("sensor_msgs/msg/Image", height=30, width=40, encoding="rgb8", step=120,
                               data=rng.integers(0, 255, 3600, dtype=np.uint8))
            w.write("/camera/camera/color/image_raw", "sensor_msgs/msg/Image", img, t)
            w.write("/camera/camera/color/camera_info", "sensor_msgs/msg/CameraInfo",
                    fill("sensor_msgs/msg/CameraInfo", rng), t)
        w.add_metadata("rover", {"name": "test"})
    return path


def keys_of(path: Path) -> list:
    return sorted((m.topic, m.log_time, bytes(m.data)) for m in LogReader([path]).messages())


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A small simulated session with a finished run `a` of a fast test flow."""
    root = tmp_path_factory.mktemp("safety")
    simulate(root / "s", "swarm", frames=12, seed=2, width=64, height=48, quiet=True)
    (root / "flow.toml").write_text(FLOW)
    (root / "slow.toml").write_text(FLOW.replace("gain = 2.0", "gain = 3.0\nsleep = 0.12"))
    run_flow(Session.open(root / "s"), load_flow(str(root / "flow.toml")), "a", quiet=True)
    return root


@pytest.fixture
def s(base, tmp_path):
    """A fresh copy of the session and its run."""
    shutil.copytree(base / "s", tmp_path / "s")
    for name in ("flow.toml", "slow.toml"):
        shutil.copy(base / name, tmp_path / name)
    return tmp_path / "s"


# ---- 1: the recommended recovery keeps its input -----------------------------------------

def _killed_partial(dst: Path) -> tuple[Path, int]:
    """What a killed writer leaves: the flushed chunks of an unfinished file."""
    w = LogWriter(dst.with_name("w.mcap"), chunk_size=8 << 10)
    rng = np.random.default_rng(1)
    for i in range(30):
        w.write("/camera/camera/color/camera_info", "sensor_msgs/msg/CameraInfo",
                fill("sensor_msgs/msg/CameraInfo", rng), T0 + i)
    w.flush()
    shutil.copy(w.partial, dst)
    w.abort()
    return dst, 30


def test_repair_of_a_partial_keeps_its_input(tmp_path):
    partial, n = _killed_partial(tmp_path / "session.mcap.partial")
    before = digest(partial)
    rc, out, err = matlens("repair", partial, "-o", tmp_path / "session.mcap")
    assert rc == 0, err
    assert digest(partial) == before and f"{n} messages" in out
    assert summarize(tmp_path / "session.mcap")["complete"] and summarize(tmp_path / "session.mcap")["messages"] == n
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.mcap", "session.mcap.partial", "w.mcap.partial"]


# ---- 2: devices and special files are never replaced -----------------------------------

def test_output_onto_a_device_or_special_file_is_refused(s, tmp_path):
    fifo = tmp_path / "fifo.ply"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    for target in ("/dev/null", fifo, folder):
        for args in (("repair", s / "session.mcap", "-o", target), ("bundle", s, "a", "-o", target),
                     ("view", s, "-o", target), ("export-map", s, "a", "-o", target),
                     ("eval", s, "a", "--json", target)):
            if args[0] == "export-map" and target == "/dev/null":
                continue  # export-map wants a .ply name: covered by the fifo and folder cases
            rc, _, err = matlens(*args)
            one_sentence(rc, err)
            assert "regular file" in err or "directory" in err, err
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode) and stat.S_ISFIFO(os.stat(fifo).st_mode) and folder.is_dir()
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())


@pytest.mark.parametrize("what", ["repair", "bundle", "run", pytest.param("simulate", marks=pytest.mark.slow)])
def test_a_write_failure_is_one_sentence(s, tmp_path, what):
    """EFBIG (a file-size limit) while writing: one sentence, and no output or temporary file."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        size = 1500 if what == "run" else 20_000
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    out = tmp_path / "out"
    out.mkdir()
    args = {"repair": ("repair", s / "session.mcap", "-o", out / "x.mcap"),
            "bundle": ("bundle", s, "a", "-o", out / "x.mcap"),
            "simulate": ("simulate", out / "new", "--frames", "3", "--width", "64", "--height", "48"),
            "run": ("run", s, "--flow", s.parent / "flow.toml", "--run", "w", "--force")}[what]
    proc = spawn(*args, preexec_fn=limit)
    _, err = proc.communicate(timeout=120)
    one_sentence(proc.returncode, err)
    assert "too large" in err
    left = [p.name for p in out.rglob("*") if p.is_file() and not p.name.endswith(".lock")]
    assert left == [] or (what == "simulate" and left == ["session.mcap.partial"]), left  # a writer's remains say so
    if what == "run":
        assert run_problem(Session.open(s), "w")  # and the run is not taken as finished


def test_info_into_a_closed_pipe_or_a_full_device(s):
    with open("/dev/full", "w") as full:
        proc = spawn("info", s, stdout=full)
        _, err = proc.communicate(timeout=60)
    one_sentence(proc.returncode, err)
    assert "full" in err
    head = subprocess.run(f"{sys.executable} -m matlens.flows.cli info {s} {s} {s} | head -1", shell=True,
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "Traceback" not in head.stderr and "BrokenPipe" not in head.stderr and head.stdout.count("\n") == 1


# ---- 3 and 4: concurrent runs, killed re-runs ------------------------------------------------

def test_two_runs_with_the_same_name_do_not_corrupt_a_sidecar(s):
    slow = s.parent / "slow.toml"
    first = spawn("run", s, "--flow", slow, "--run", "twin")
    wait_for(lambda: (s / "runs" / "twin" / "stats.mcap.partial").exists(), first)
    second = spawn("run", s, "--flow", slow, "--run", "twin")
    _, err2 = second.communicate(timeout=120)
    _, err1 = first.communicate(timeout=120)
    assert first.returncode == 0, err1
    one_sentence(second.returncode, err2)
    assert "another matlens process" in err2
    session = Session.open(s)
    assert run_problem(session, "twin") == ""
    assert len(list(LogReader(session.log("twin")).messages(topics=["/test/stats"]))) == 12


def test_a_killed_rerun_leaves_no_mixed_run_that_looks_complete(s):
    run_dir = s / "runs" / "a"
    old_report = (run_dir / "report.json").read_text()
    proc = spawn("run", s, "--flow", s.parent / "slow.toml", "--run", "a")
    wait_for(lambda: (run_dir / "stats.mcap.partial").exists(), proc)
    time.sleep(0.4)
    kill(proc)
    assert not (run_dir / "report.json").exists() and json.loads(old_report)["flow"]
    session = Session.open(s)
    assert run_problem(session, "a")
    for args in (("eval", s, "a"), ("export-map", s, "a", "-o", s.parent / "m.ply"), ("view", s, "--run", "a")):
        rc, _, err = matlens(*args)
        one_sentence(rc, err)
        assert "not a finished run" in err
    rc, out, _ = matlens("runs", s)
    assert rc == 0 and "incomplete" in out


# ---- 5, 6: chunk CRCs, resyncing repair --------------------------------------------------

def _damage(path: Path, offset: int, data: bytes) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


def test_a_corrupt_chunk_is_one_sentence_naming_its_offset(s):
    start, length = chunk_offsets(s / "session.mcap")[-1]  # frames (the first chunks hold ground truth)
    _damage(s / "session.mcap", start + length // 2, bytes(range(64)))
    s_info = summarize(s / "session.mcap")
    assert not s_info["complete"] and f"byte {start}" in s_info["problem"]
    rc, _, err = matlens("run", s, "--flow", s.parent / "slow.toml", "--set", "stats.sleep=0", "--run", "b")
    one_sentence(rc, err)
    assert f"byte {start}" in err and "session.mcap" in err
    _damage(s / "session.mcap", start + 30, bytes(1024))
    rc, _, err = matlens("run", s, "--flow", s.parent / "flow.toml", "--run", "c", "--force")
    one_sentence(rc, err)


def test_a_damaged_sidecar_is_never_reused(s):
    side = s / "runs" / "a" / "total.mcap"
    start, length = chunk_offsets(side)[0]
    _damage(side, start + length - 40, b"\xff" * 8)
    report = run_flow(Session.open(s), load_flow(str(s.parent / "flow.toml")), "b", quiet=True)
    assert report["stages"]["stats"]["status"] == "reused" and report["stages"]["total"]["status"] == "run"


def test_repair_resyncs_after_a_corrupt_record(tmp_path):
    path = many_chunks(tmp_path / "in.mcap")
    chunks = chunk_offsets(path)
    whole = keys_of(path)
    bad = chunks[len(chunks) // 2]
    _damage(path, bad[0] + bad[1] // 2, b"\x00" * 32)  # the middle chunk's data
    _damage(path, chunks[2][0] + 1, struct.pack("<Q", 1 << 40))  # another chunk's length field
    result = repair(path, tmp_path / "fixed.mcap")
    got = keys_of(tmp_path / "fixed.mcap")
    assert set(got) < set(whole) and len(got) >= len(whole) - 3 * len(whole) // len(chunks)
    assert len(result["dropped"]) == 2 and all("bytes" in d for d in result["dropped"])
    assert "rover" in [m["name"] for m in summarize(tmp_path / "fixed.mcap")["metadata"]]
    rc, out, _ = matlens("repair", path, "-o", tmp_path / "fixed.mcap", "--force")
    assert rc == 0 and out.count("dropped:") == 2


# ---- 7: view of a damaged log ---------------------------------------------------------------

def test_view_of_a_cut_or_damaged_mcap_is_one_sentence(tmp_path):
    path = many_chunks(tmp_path / "in.mcap")
    start, length = chunk_offsets(path)[3]
    damaged = tmp_path / "damaged.mcap"
    shutil.copy(path, damaged)
    _damage(damaged, start + length // 2, b"\x55" * 16)
    rc, _, err = matlens("view", damaged, "-o", tmp_path / "d.rrd")
    one_sentence(rc, err)
    assert f"byte {start}" in err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: start + 10])
    rc, _, err = matlens("view", cut, "-o", tmp_path / "c.rrd")
    one_sentence(rc, err)
    assert "matlens repair" in err
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial") or p.suffix == ".rrd"]


# ---- 8: model files ---------------------------------------------------------------------------

def _model_bytes(**meta_changes) -> bytes:
    net = materialnet.build("rgb", "resnet18", 0.0625, 3)
    meta = {"format": materialnet.FORMAT, "arch": "rgb", "backbone": "resnet18", "width": 0.0625,
            "classes": ["a", "b", "c"], "size": 32, "margin": 0.15, "depth_encoding": crops.DEPTH_ENCODING}
    meta.update(meta_changes)
    arrays = {k: v.numpy() for k, v in net.state_dict().items()}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npz(members: dict[str, bytes], compress: bool = False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_model_files_cannot_exhaust_memory():
    assert materialnet.load(_model_bytes()).size == 32  # the honest file still loads
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    meta = json.dumps({"format": materialnet.FORMAT}).encode()
    bomb = bytearray(_npz({"w.npy": _npy_header((1000,)) + bytes(8000), "__meta__.npy": _npy_header((len(meta),), "|u1") + meta}))
    central = bomb.index(b"PK\x01\x02")
    bomb[central + 24:central + 28] = struct.pack("<I", 0xFFFFFFF0)  # the directory claims 4 GB
    cases = {"width 64": _model_bytes(width=64), "size 0": _model_bytes(size=0), "size 100000": _model_bytes(size=100000),
             "width nan": _model_bytes(width=float("nan")),
             "8 TiB array": _npz({"w.npy": _npy_header((1 << 40,)), "__meta__.npy": _npy_header((2,), "|u1") + b"{}"}),
             "zip bomb": bytes(bomb)}
    for what, data in cases.items():
        t = time.monotonic()
        with pytest.raises(ModelError):
            materialnet.load(data)
        assert time.monotonic() - t < 5, what
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 300_000, "KB more memory than a model needs"


# ---- 9, 10: writers and outputs never replace recordings -------------------------------------

def test_simulate_and_import_refuse_a_leftover_partial(tmp_path):
    out = tmp_path / "s"
    partial, _ = _killed_partial(tmp_path / "p")
    out.mkdir()
    shutil.move(partial, out / "session.mcap.partial")
    before = digest(out / "session.mcap.partial")
    rc, _, err = matlens("simulate", out, "--frames", "2", "--width", "32", "--height", "24")
    one_sentence(rc, err)
    assert "matlens repair" in err
    rc, _, err = matlens("import", TUM_SAMPLE, out)
    one_sentence(rc, err)
    assert "matlens repair" in err
    assert digest(out / "session.mcap.partial") == before and sorted(os.listdir(out)) == ["session.mcap.partial"]


def test_outputs_never_overwrite_inputs_or_recordings(s, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(s, other)
    before = {p: tree_digest(p) for p in (s, other)}
    for args in (("view", s / "session.mcap", "-o", s / "session.mcap"),
                 ("bundle", s, "a", "-o", s / "session.mcap"),
                 ("bundle", s, "a", "-o", other / "runs" / "a" / "stats.mcap", "--force"),
                 ("repair", s / "session.mcap", "-o", other / "session.mcap", "--force"),
                 ("repair", s / "session.mcap", "-o", s / "session.mcap"),
                 ("eval", s, "a", "--json", other / "session.mcap")):
        rc, _, err = matlens(*args)
        one_sentence(rc, err)
    assert {p: tree_digest(p) for p in (s, other)} == before


# ---- 11, 12: numbers and one-sentence errors --------------------------------------------------

def test_nan_and_infinity_fail_the_range_checks(s, tmp_path):
    for setting in ("map.voxel_size=nan", "material.threshold=nan", "map.voxel_size=inf", "slam.loop_reach=-inf"):
        rc, _, err = matlens("run", s, "--set", setting, "--run", "x")
        one_sentence(rc, err)
        assert "finite" in err
    for fps in ("inf", "nan", "-1"):
        rc, _, err = matlens("simulate", tmp_path / f"f{fps}", "--fps", fps, "--frames", "2")
        one_sentence(rc, err)
        assert "--fps" in err and not (tmp_path / f"f{fps}").exists()


@pytest.mark.parametrize("args", [
    ("simulate", "{tmp}/x", "--seed", "-1"), ("simulate", "{tmp}/x", "--frames", "100000000"),
    ("simulate", "{tmp}/x", "--width", "100000"), ("simulate", "{tmp}/x", "--voxel-size", "0.00001"),
    ("view", "{s}", "--topics", "("), ("view", "{s}", "--start", "5", "--end", "1"),
    ("view", "{s}", "--start", "1e300"), ("run", "{s}", "--flow", "{tmp}/latin1.toml"),
    ("run", "{s}", "--flow", "{tmp}/int.toml"), ("info", "--json", "{tmp}/badindex.mcap"),
    ("import", "{tum}", "{tmp}/imp", "--intrinsics", "nan,1,2,3")])
def test_bad_input_is_one_sentence_not_a_traceback(s, tmp_path, args):
    (tmp_path / "latin1.toml").write_bytes(b'description = "caf\xe9"\n[stages.detect]\n')
    (tmp_path / "int.toml").write_text("[stages]\ndetect = 5\n")
    bad = tmp_path / "badindex.mcap"
    shutil.copy(s / "runs" / "a" / "stats.mcap", bad)
    from mcap.reader import make_reader

    with open(bad, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[0]
    _damage(bad, min(ci.message_index_offsets.values()) + 9, struct.pack("<HI", 1, 0xFFFFFF))
    rc, out, err = matlens(*(a.format(tmp=tmp_path, s=s, tum=TUM_SAMPLE) for a in args))
    if args[0] == "info":  # a damaged index is a problem info reports, not a crash
        assert rc == 0 and json.loads(out)[0]["complete"] is False and "index" in out, err
    else:
        one_sentence(rc, err)
    assert not (tmp_path / "x").exists()


# ---- 13: flows are code, and only a Stage is imported ------------------------------------------

@pytest.mark.parametrize("uses", ["this:x", "os:system", "antigravity:fly", "tests.stagekit:_detections",
                                  "tests.stagekit:nothing"])
def test_a_flow_cannot_import_an_arbitrary_module(s, tmp_path, uses):
    flow = tmp_path / "evil.toml"
    flow.write_text(f'[stages.x]\nuses = "{uses}"\n')
    before = set(sys.modules)
    rc, out, err = matlens("run", s, "--flow", flow)
    one_sentence(rc, err)
    assert "Beautiful is better" not in out + err and not {"this", "antigravity"} & (set(sys.modules) - before)
    assert "README" not in err and "stage" in err


def test_readme_says_a_flow_file_is_code():
    assert "A flow file is code" in (ROOT / "README.md").read_text()


# ---- 14: cache validity by content -------------------------------------------------------------

def test_a_changed_session_with_the_same_size_and_mtime_is_not_reused(tmp_path):
    def session(root: Path, seed: int) -> Path:
        rng = np.random.default_rng(seed)
        with LogWriter(root / "session.mcap", compression="none") as w:
            info = REGISTRY.new("sensor_msgs/msg/CameraInfo", width=8, height=6)
            w.write("/camera/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", info, T0)
            for i in range(4):
                for topic, enc, step, n in (("/camera/camera/color/image_raw", "rgb8", 24, 144),
                                            ("/camera/camera/aligned_depth_to_color/image_raw", "16UC1", 16, 96)):
                    img = REGISTRY.new("sensor_msgs/msg/Image", height=6, width=8, encoding=enc, step=step,
                                       data=rng.integers(1, 255, n, dtype=np.uint8))
                    w.write(topic, "sensor_msgs/msg/Image", img, T0 + i, 0)
        return root / "session.mcap"

    a, b = session(tmp_path / "a", 1), session(tmp_path / "b", 2)
    assert a.stat().st_size == b.stat().st_size and a.read_bytes() != b.read_bytes()
    (tmp_path / "flow.toml").write_text(FLOW)
    flow = load_flow(str(tmp_path / "flow.toml"))
    run_flow(Session.open(tmp_path / "a"), flow, "r", quiet=True)
    stamp = a.stat()
    shutil.copyfile(b, a)
    os.utime(a, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert a.stat().st_size == stamp.st_size and a.stat().st_mtime_ns == stamp.st_mtime_ns
    report = run_flow(Session.open(tmp_path / "a"), flow, "r", quiet=True)
    assert {k: v["status"] for k, v in report["stages"].items()} == {"stats": "run", "total": "run"}


# ---- 15: the smaller ones -------------------------------------------------------------------------

def test_run_dot_names_the_session(s, monkeypatch):
    monkeypatch.chdir(s)
    rc, out, err = matlens("run", ".", "--flow", s.parent / "flow.toml", "--run", "dot")
    assert rc == 0, err
    assert json.loads((s / "runs" / "dot" / "report.json").read_text())["session"] == "s"


def test_max_gap_and_workers_are_range_checked(s, tmp_path):
    traj = tmp_path / "t.txt"
    traj.write_text("1.0 0 0 0 0 0 0 1\n")
    for args in (("import-trajectory", s, "t", traj, "--format", "tum", "--max-gap", "-1"),
                 ("import-trajectory", s, "t", traj, "--format", "tum", "--max-gap", "nan"),
                 ("run", s, "--flow", s.parent / "flow.toml", "--workers", "0"),
                 ("run", s, "--flow", s.parent / "flow.toml", "--workers", "-4")):
        rc, _, err = matlens(*args)
        one_sentence(rc, err)
        assert "within" in err


def test_a_directory_given_as_a_file_says_so(s, tmp_path):
    for args in (("import-trajectory", s, "t", tmp_path, "--format", "tum"), ("repair", tmp_path, "-o", tmp_path / "x"),
                 ("info", s / "runs"), ("run", s, "--flow", s.parent / "flow.toml", "--set", "stats.gain=1",
                                        "--run", "d")):
        rc, _, err = matlens(*args)
        if args[0] == "run":
            assert rc == 0
            continue
        one_sentence(rc, err)
        assert "director" in err or "no session.mcap" in err, err


def test_a_zero_byte_file_is_refused(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.touch()
    for args in (("info", empty), ("repair", empty, "-o", tmp_path / "x.mcap"), ("view", empty, "-o", tmp_path / "x.rrd")):
        rc, _, err = matlens(*args)
        one_sentence(rc, err)
        assert "empty" in err
    assert sorted(os.listdir(tmp_path)) == ["empty.mcap"]


def test_eval_refuses_a_run_copied_from_another_session(s, tmp_path):
    (tmp_path / "b").mkdir()
    many_chunks(tmp_path / "b" / "session.mcap", n=4)  # another session: any other recording
    shutil.copytree(s / "runs" / "a", tmp_path / "b" / "runs" / "a")
    rc, _, err = matlens("eval", tmp_path / "b", "a")
    one_sentence(rc, err)
    assert "another session" in err


# ---- the sweep: truncation and bit flips over every reader ----------------------------------------

def _readers(session: Path, tmp: Path) -> list[tuple]:
    flow = session.parent / "flow.toml"
    return [("info", session), ("run", session, "--flow", flow, "--run", "a"),
            ("run", session, "--flow", flow, "--run", "fresh", "--force"),
            ("view", session, "--run", "a", "-o", tmp / "v.rrd"), ("eval", session, "a"),
            ("repair", session / "session.mcap", "-o", tmp / "r.mcap", "--force"),
            ("repair", session / "runs" / "a" / "total.mcap", "-o", tmp / "r2.mcap", "--force"),
            ("import", session / "session.mcap", tmp / "imported")]


def _sweep(base: Path, damage) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        s = tmp / "s"
        shutil.copytree(base / "s", s)
        shutil.copy(base / "flow.toml", tmp / "flow.toml")
        damage(s)
        recorded = digest(s / "session.mcap")
        for args in _readers(s, tmp):
            rc, _, err = matlens(*args)
            assert rc in (0, 2) and "Traceback" not in err, (args, err)
            if rc == 2:
                one_sentence(rc, err)
            assert digest(s / "session.mcap") == recorded, args  # reading never alters a recording
            shutil.rmtree(tmp / "imported", ignore_errors=True)


def _target(s: Path, which: int) -> Path:
    return [s / "session.mcap", s / "runs" / "a" / "stats.mcap", s / "runs" / "a" / "total.mcap"][which]


@SWEEP
@given(which=st.integers(0, 2), fraction=st.floats(0.0, 1.0))
def test_truncation_never_crashes_a_reader(base, which, fraction):
    def cut(s):
        path = _target(s, which)
        data = path.read_bytes()
        path.write_bytes(data[: max(1, int(len(data) * fraction))])
    _sweep(base, cut)


@SWEEP
@given(which=st.integers(0, 2), fraction=st.floats(0.0, 1.0), flips=st.binary(min_size=1, max_size=64))
def test_bit_flips_never_crash_a_reader(base, which, fraction, flips):
    def flip(s):
        path = _target(s, which)
        data = bytearray(path.read_bytes())
        at = int((len(data) - len(flips)) * fraction)
        for i, b in enumerate(flips):
            data[at + i] ^= b or 0x01
        path.write_bytes(bytes(data))
    _sweep(base, flip)


@pytest.mark.slow
@FULL_SWEEP
@given(which=st.integers(0, 2), fraction=st.floats(0.0, 1.0), flips=st.binary(min_size=1, max_size=1024),
       cut=st.booleans())
def test_full_sweep_of_cuts_and_flips(base, which, fraction, flips, cut):
    """`pytest -m slow`: many more offsets, flip patterns and cuts than the sampled tests."""
    def damage(s):
        path = _target(s, which)
        data = bytearray(path.read_bytes())
        if cut:
            path.write_bytes(bytes(data[: max(1, int(len(data) * fraction))]))
            return
        at = int(max(0, len(data) - len(flips)) * fraction)
        for i, b in enumerate(flips[: len(data) - at]):
            data[at + i] ^= b or 0x01
        path.write_bytes(bytes(data))
    _sweep(base, damage)


# ---- kill -9 at several points -----------------------------------------------------------------

@pytest.mark.parametrize("point", ["flow.toml", "stats.mcap.partial", "total.mcap.partial"])
def test_a_run_killed_at_any_point_leaves_nothing_that_looks_finished(s, point):
    run_dir = s / "runs" / "k"
    proc = spawn("run", s, "--flow", s.parent / "slow.toml", "--run", "k")
    wait_for(lambda: (run_dir / point).exists(), proc)
    kill(proc)
    session = Session.open(s)
    assert run_problem(session, "k") and not (run_dir / "report.json").exists()
    with pytest.raises(LogError, match="not a finished run"):
        session.sidecars("k")
    report = run_flow(session, load_flow(str(s.parent / "slow.toml").replace("slow", "flow")), "k", quiet=True)
    assert run_problem(session, "k") == "" and report["stages"]["stats"]["frames"] == 12


@pytest.mark.parametrize("after_bytes", [pytest.param(0, marks=pytest.mark.slow), 20_000])
def test_a_killed_simulate_leaves_a_partial_that_repair_recovers(tmp_path, after_bytes):
    out = tmp_path / "s"
    proc = spawn("simulate", out, "--frames", "40", "--width", "160", "--height", "120", "--room", "swarm")
    partial = out / "session.mcap.partial"
    wait_for(lambda: partial.exists() and partial.stat().st_size > after_bytes, proc, timeout=120)
    kill(proc)
    assert not (out / "session.mcap").exists()
    before = digest(partial)
    rc, _, err = matlens("repair", partial, "-o", out / "session.mcap")
    assert rc == 0 or (rc == 2 and "nothing was written" in err), err
    assert digest(partial) == before
    if rc == 0:
        assert summarize(out / "session.mcap")["complete"]
    rc, _, err = matlens("simulate", out, "--frames", "2")
    one_sentence(rc, err)


@pytest.mark.skipif(not REAL_BAG.is_file(), reason=f"{REAL_BAG} is missing")
# Kill points past the first whole chunk (4 MiB before lz4): at 1 MiB a loaded machine could see
# the file mid-way through writing its first chunk, when there is nothing to recover yet.
@pytest.mark.parametrize("after_bytes", [5 << 20, 9 << 20])
def test_a_killed_record_is_recovered_by_the_command_it_recommends(tmp_path, after_bytes):
    pytest.importorskip("pyrealsense2")
    bag = repeated_bag(tmp_path / "long.bag", 30)
    out = tmp_path / "rec"
    proc = spawn("record", out, "--transport", "raw", "--from-file", bag, "--real-time")
    partial = out / "session.mcap.partial"
    wait_for(lambda: partial.exists() and partial.stat().st_size > after_bytes, proc, timeout=120)
    kill(proc)
    rc, _, err = matlens("record", out, "--from-file", bag)
    one_sentence(rc, err)
    command = err.split("`")[1].split()  # the recovery the sentence recommends, run as given
    before = digest(partial)
    rc, out_text, err = matlens(*command[1:])
    assert rc == 0, err
    assert digest(partial) == before and summarize(out / "session.mcap")["complete"]


def test_a_killed_repair_leaves_no_output_and_its_input_intact(tmp_path):
    src = tmp_path / "big.mcap"
    rng = np.random.default_rng(0)
    with LogWriter(src, chunk_size=1 << 20, compression="none") as w:
        blob = rng.integers(0, 255, 200_000, dtype=np.uint8)
        for i in range(400):
            img = REGISTRY.new("sensor_msgs/msg/Image", height=1, width=200_000, encoding="mono8", step=200_000,
                               data=np.roll(blob, i))
            w.write("/camera/camera/color/image_raw", "sensor_msgs/msg/Image", img, T0 + i)
    before = digest(src)
    out = tmp_path / "out"
    out.mkdir()
    proc = spawn("repair", src, "-o", out / "fixed.mcap")
    wait_for(lambda: any(out.iterdir()), proc)
    kill(proc)
    assert not (out / "fixed.mcap").exists() and digest(src) == before
    assert all(p.name.startswith(".fixed.mcap.") and p.name.endswith(".partial") for p in out.iterdir())
    rc, _, err = matlens("repair", src, "-o", out / "fixed.mcap")
    assert rc == 0 and keys_of(out / "fixed.mcap") == keys_of(src), err
