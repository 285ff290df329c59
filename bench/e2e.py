"""The default flow end to end: how far from real time, and whether memory stays flat.

For each session length (300 and 1800 frames of the conference room at 640x480 @ 30 fps:
10 s and 60 s of drive), `matlens run --flow default --workers N` (1, the CLI's default, unless
--workers says otherwise) in a process of its own, first as the flow was before detect ran on
every third frame and material in onnxruntime (`before`: one pass, every frame detected,
torch), then stage by stage (each stage reads the log itself), in one pass (`one-pass`, the
default flow: the map on slam's streamed poses, in the same pass), with the map on slam's
optimised trajectory in a second pass (`optimised-map`, the shipped flows until session 13),
and with the material network on every box (`every-box`: the default flow puts only those
the map maps through it, material.min_score = 0.3); then `matlens view` of the one-pass run. Prints per run the wall time over the recorded
duration (the real-time ratio; target <= 1.5), the ratio of one pass to the anchor, each
stage's ms/frame (p50), the peak memory (RSS of the run and of its largest worker), and the
bytes per second of drive of the session and of the `.rrd`.

    .venv/bin/python bench/e2e.py [--frames 300 1800] [--keep DIR] [--workers 1] [--modes one-pass optimised-map ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MATLENS = [sys.executable, "-m", "matlens.flows.cli"]
FPS = 30
# The map on slam's optimised trajectory instead of its streamed poses: a second pass, after slam's.
OPTIMISED = ["--set", "map.pose_topic=/matlens/slam/trajectory"]
# The default flow as session 7 left it: detect on every frame, the map on every third (on the
# optimised trajectory), the material network in torch (the anchor of session 8's change).
BEFORE = ["--set", "detect.every=1", "--set", "map.every=3", "--set", "material.runtime=torch", *OPTIMISED]
# The material network on every box, as before the default flow left out those the map never maps.
EVERY_BOX = ["--set", "material.min_score=0"]
MODES = {"before": BEFORE, "stage-by-stage": ["--stage-by-stage"], "one-pass": [], "optimised-map": OPTIMISED,
         "every-box": EVERY_BOX}
# Runs the CLI in this process and prints its peak RSS (own, largest child) as the last line.
PEAK = ("import resource, sys; from matlens.flows.cli import main; rc = main(sys.argv[1:]) or 0; "
        "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(rc)")


def measured(args: list[str]) -> tuple[float, int, int]:
    """Wall seconds and peak RSS (MiB: the process, its largest worker) of one CLI command."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", PEAK, *args], cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"e2e: `matlens {' '.join(args)}` failed: {proc.stderr.strip().splitlines()[-1:]}")
    peak = next(line for line in proc.stderr.splitlines()[::-1] if line.startswith("PEAK")).split()
    return wall, int(peak[1]) // 1024, int(peak[2]) // 1024


def stage_ms(session: Path, run: str) -> dict[str, float]:
    report = json.loads((session / "runs" / run / "report.json").read_text())
    return {k: v.get("ms_per_frame", {}).get("p50", 0.0) for k, v in report["stages"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[300, 1800])
    ap.add_argument("--keep", type=Path, help="keep the sessions in this folder")
    ap.add_argument("--workers", type=int, default=1, help="`matlens run --workers` (the CLI's default: 1)")
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="matlens-e2e-"))
    base = args.keep or tmp
    peaks = {}
    try:
        for frames in args.frames:
            session = base / f"conference-{frames}"
            if not (session / "session.mcap").is_file():
                subprocess.run(MATLENS + ["simulate", str(session), "--room", "conference", "--frames", str(frames)],
                               cwd=ROOT, check=True, capture_output=True)
            seconds = frames / FPS
            size = (session / "session.mcap").stat().st_size
            print(f"e2e: conference, {frames} frames ({seconds:.0f} s of drive), session {size / seconds / 1e6:.1f} MB/s")
            walls = {}
            for mode in args.modes:
                extra = MODES[mode]
                wall, own, child = measured(["run", str(session), "--run", mode, "--force", "--workers", str(args.workers),
                                              *extra])
                walls[mode] = wall
                peaks[(frames, mode)] = own
                stages = "  ".join(f"{k} {v:.0f}" for k, v in stage_ms(session, mode).items())
                print(f"  {mode:<15} {wall:7.1f} s  {wall / seconds:5.2f}x real time (target <= 1.5)  "
                      f"peak RSS {own} MiB (largest worker {child} MiB)  ms/frame p50: {stages}")
            for a, b in (("one-pass", "stage-by-stage"), ("one-pass", "before"), ("one-pass", "optimised-map"),
                         ("one-pass", "every-box")):
                if a in walls and b in walls:
                    print(f"  {a} / {b}: {walls[a] / walls[b]:.2f}")
            rrd = session / "view.rrd"
            shown = "one-pass" if "one-pass" in walls else args.modes[-1]
            wall, own, _ = measured(["view", str(session), "--run", shown, "--output", str(rrd)])
            print(f"  view {wall:.1f} s, .rrd {rrd.stat().st_size / seconds / 1e6:.1f} MB/s of drive "
                  f"({rrd.stat().st_size / size:.0%} of the session), peak RSS {own} MiB")
        if len(args.frames) > 1 and "one-pass" in args.modes:
            lo, hi = min(args.frames), max(args.frames)
            print(f"e2e: peak RSS of the one-pass run, {hi} against {lo} frames: "
                  f"{peaks[(hi, 'one-pass')] / peaks[(lo, 'one-pass')]:.2f} (target <= 1.5)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
