"""`matlens batch` throughput: pairs per minute with 1 and 2 Ray workers, against `matlens run`.

Two rendered sessions x two flows (default, late-fusion) = 4 pairs, run three ways on fresh
copies of the sessions (so each does the same work, late-fusion reusing detect and slam):
- anchor: `matlens run` of each pair, one process after another (what a user does today);
- `matlens batch --ray local --workers 1` and `--workers 2`.
Each `matlens ...` command is timed whole (process start, Ray start, imports), and the batch's
own seconds (from its --json, Ray's start excluded) are shown beside it. Target: >= 1.7x with 2
workers on 2 cores. Then the per-frame cost of each stage (from the runs' reports) and the
overhead of one range task (for RANGE_FRAMES): a range of 1 frame against a range of 32.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.pipeline.batch import RANGE_FRAMES  # noqa: E402
from matlens.flows.pipeline.runner import process_range  # noqa: E402
from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.schemas.topics import COLOR  # noqa: E402

FRAMES, W, H = 48, 320, 240
ROOMS = (("conference", 4), ("kitchen", 3))
FLOWS = ("default", "late-fusion")
TARGET = 1.7
MATLENS = [sys.executable, "-m", "matlens.flows.cli"]


def fresh(src: Path, dst: Path) -> list[Path]:
    out = []
    for s in sorted(p for p in src.iterdir() if p.is_dir()):
        (dst / s.name).mkdir(parents=True)
        shutil.copy(s / "session.mcap", dst / s.name / "session.mcap")
        out.append(dst / s.name)
    return out


LOADS: list[str] = []


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def load() -> str:
    return f"{os.getloadavg()[0]:.1f}"


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for room, seed in ROOMS:
            simulate(tmp / "src" / room, room, FRAMES, seed=seed, width=W, height=H, voxel_size=0.2, quiet=True)
        pairs = len(ROOMS) * len(FLOWS)

        seq = fresh(tmp / "src", tmp / "seq")
        before = load()
        anchor = sum(timed(MATLENS + ["run", str(s), "--flow", f]) for s in seq for f in FLOWS)
        rows = [("matlens run, one after another", anchor, None)]
        LOADS.append(f"anchor {before} -> {load()}")
        for workers in (1, 2):
            sessions = fresh(tmp / "src", tmp / f"ray{workers}")
            report = tmp / f"ray{workers}.json"
            before = load()
            wall = timed(MATLENS + ["batch", *map(str, sessions), *[a for f in FLOWS for a in ("--flow", f)],
                                    "--ray", "local", "--workers", str(workers), "--json", str(report)])
            rep = json.loads(report.read_text())
            assert rep["failed"] == 0, rep
            rows.append((f"matlens batch --ray local --workers {workers}", wall, rep["seconds"]))
            LOADS.append(f"{workers} worker(s) {before} -> {load()}")

        print(f"{pairs} pairs: {len(ROOMS)} sessions of {FRAMES} frames {W}x{H} x flows {', '.join(FLOWS)}")
        print(f"{'how':<42} {'seconds':>8} {'pairs/min':>10} {'x anchor':>9} {'batch s':>8} {'pairs/min':>10}")
        for how, wall, own in rows:
            inner = f"{own:8.1f} {60 * pairs / own:10.2f}" if own else f"{'-':>8} {'-':>10}"
            print(f"{how:<42} {wall:8.1f} {60 * pairs / wall:10.2f} {anchor / wall:9.2f} {inner}")
        one, two = rows[1][2], rows[2][2]
        print(f"load average (1 min) of this {os.cpu_count()}-core machine, before -> after: {'; '.join(LOADS)}")
        print(f"2 workers against 1 (batch seconds): {one / two:.2f}x; 2 workers against the anchor: "
              f"{anchor / rows[2][1]:.2f}x whole command (target {TARGET}x)")

        # per-frame cost of each stage, from the reports of the sequential runs
        costs: dict[str, list[float]] = {}
        for s in seq:
            for f in FLOWS:
                rep = json.loads((s / "runs" / f / "report.json").read_text())
                for name, st in rep["stages"].items():
                    if st["status"] == "run" and st["frames"]:
                        costs.setdefault(f"{f}/{name}", []).append(1000 * st["seconds"] / FRAMES)
        print("ms per session frame, by stage (sequential runs):",
              ", ".join(f"{k} {sum(v) / len(v):.1f}" for k, v in costs.items()))

        # one range task's overhead: a 1-frame range against a 32-frame range, stage set up once
        s = seq[0]
        spec = next(x for x in load_flow("default").stages if x.name == "detect")
        times = sorted({m.log_time for m in LogReader([s / "session.mcap"]).messages([COLOR])})
        info = "/camera/camera/color/camera_info"
        seeds = {info: max(m.log_time for m in LogReader([s / "session.mcap"]).messages([info]) if m.log_time <= times[0])}
        item = lambda n: (spec.uses, spec.params, {}, [str(s / "session.mcap")], times[0], times[n - 1] + 1, seeds,
                          {}, 0)
        process_range(item(1))  # set up
        t0 = time.perf_counter()
        for _ in range(5):
            process_range(item(1))
        t1 = (time.perf_counter() - t0) / 5
        t0 = time.perf_counter()
        process_range(item(32))
        t32 = time.perf_counter() - t0
        per = (t32 - t1) / 31
        print(f"detect range task: 1 frame {1000 * t1:.1f} ms, 32 frames {1000 * t32:.0f} ms -> {1000 * per:.1f} ms/frame "
              f"and {1000 * max(t1 - per, 0):.1f} ms per task; at RANGE_FRAMES={RANGE_FRAMES} the task overhead is "
              f"{100 * max(t1 - per, 0) / (RANGE_FRAMES * per):.1f} % of this stage's work")


if __name__ == "__main__":
    main()
