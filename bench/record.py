"""Recording under load: 60 s of a software D435 at 640x480 @ 30 fps, the live path end to end.

A simulated 15-frame session is replayed in real time (`record --replay --real-time`, repeated
to fill the minute) through pyrealsense2's software device, so the recorder takes the same
path as with a camera: rs.align, the bounded queue, the writer thread. Three runs:

  idle      nothing else running (the anchor)
  loaded    the default flow (`matlens run`, over and over) on the other core
  loaded+view  the same with `--view FILE.rrd` (the live preview, its own thread)

For each it prints frames recorded, frames dropped (queue: the writer fell behind; camera: gaps
in the frame counter, frames the capture loop took too late), writer latency (capture to
written, p50/p99/max) and the recorder's CPU in cores (the process's CPU time less the software
camera's feeder thread, which stands for the camera), and the loaded runs' ratios to the anchor.
The flow is pinned to the last core; the recorder is left to the scheduler (its writer and
compression threads go where there is room), as on the rover.
Targets (issue 24): 0 dropped, recorder CPU <= 0.5 core without the view.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matlens.flows.sources.record import record  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 15


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def one(session: Path, out: Path, seconds: float, view: Path | None) -> dict:
    repeat = int(seconds * 30 / FRAMES + 0.999)
    t0, c0 = time.monotonic(), cpu_s()
    r = record(out, replay=session, real_time=True, repeat=repeat, quiet=True, view=str(view) if view else None)
    wall, cpu = time.monotonic() - t0, cpu_s() - c0
    r["cores"] = (cpu - r["feeder_cpu_s"]) / wall
    r["wall"] = wall
    r["expected"] = repeat * FRAMES
    return r


def show(name: str, r: dict, anchor: dict | None) -> None:
    lat = r["latency_ms"]
    line = (f"{name:12s} {r['frames']:5d}/{r['expected']} frames  dropped {r['dropped_queue']} queue + "
            f"{r['dropped_camera']} camera  latency p50 {lat['p50']:.1f} p99 {lat['p99']:.1f} max {lat['max']:.1f} ms  "
            f"recorder {r['cores']:.2f} cores (camera feeder {r['feeder_cpu_s'] / r['wall']:.2f})")
    if "view" in r:
        line += f"  view shown {r['view']['shown']} skipped {r['view']['skipped']}"
    if anchor:
        line += (f"  | x{r['cores'] / anchor['cores']:.2f} CPU, x{lat['p99'] / anchor['latency_ms']['p99']:.2f} "
                 "p99 latency vs idle")
    print(line, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    two = hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        session = tmp / "sim"
        subprocess.run([sys.executable, "-m", "matlens.flows.cli", "simulate", str(session), "--frames", str(FRAMES),
                        "--seed", "0"], check=True, capture_output=True, cwd=ROOT)
        cores = sorted(os.sched_getaffinity(0)) if two else []
        idle = one(session, tmp / "idle", args.seconds, None)
        show("idle", idle, None)
        pin = f"taskset -c {cores[-1]} " if two else ""
        loop = (f"while true; do {pin}{sys.executable} -m matlens.flows.cli run {session} --run bench --force "
                ">/dev/null 2>&1; done")
        flow = subprocess.Popen(["bash", "-c", loop], cwd=ROOT, start_new_session=True)
        try:
            time.sleep(5)  # the flow is up and busy
            show("loaded", one(session, tmp / "loaded", args.seconds, None), idle)
            show("loaded+view", one(session, tmp / "view", args.seconds, tmp / "live.rrd"), idle)
        finally:
            os.killpg(flow.pid, 15)
            flow.wait()


if __name__ == "__main__":
    main()
