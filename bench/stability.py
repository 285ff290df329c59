"""How far the map's figures move when slam's poses move by a millimetre.

slam is not bitwise repeatable: open3d's threaded reductions give trajectories that differ by
about a millimetre from one run to the next. A map whose decisions sit at their thresholds
turns that into a different map (session 13: one session's precision 0.969 in one run, 0.868
in the next). This runs the default flow `--runs` times over the held-out suite's long drives
(`bench/accuracy.py`'s sessions), each run in its own folder (runs/stable-<i>, slam forced to
run again the first time; later invocations reuse those poses, so new map code is judged on
the same ones), and prints per session the poses' spread (the largest distance between two
runs' positions of one frame) and each figure's spread (the largest minus the least).
The anchor is the gt-poses flow (deterministic: spread 0) and issue 18's allowance
between the flows (0.05): the last line gives the worst figure's spread over 0.05.

    python bench/stability.py [--runs 3] [--frames 600] [--rooms conference ...] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from matlens.flows.analysis.eval import evaluate  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.report.tables import table  # noqa: E402
from matlens.flows.sim.render import RENDERER_VERSION  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.schemas.topics import SLAM_POSE  # noqa: E402

from accuracy import HELD_OUT_SEED, ROOMS, figures  # noqa: E402

COLUMNS = ("precision", "acc_on_objects", "voxel_acc", "mean_iou")
ALLOWANCE = 0.05  # issue 18: the default flow within 0.05 of the gt-poses flow


def positions(session: Session, run: str) -> dict[int, np.ndarray]:
    """{stamp in ns: camera position} of slam's streamed poses in `run`."""
    side = session.run_dir(run) / "slam.mcap"
    return {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: np.array([m.pose.position.x, m.pose.position.y,
                                                                            m.pose.position.z])
            for _, m in LogReader([side]).decoded(topics=[SLAM_POSE])}


def pose_spread(tracks: list[dict]) -> float:
    """The largest distance between two runs' positions of one frame, metres."""
    stamps = set.intersection(*(set(t) for t in tracks))
    return max((float(np.linalg.norm(a[s] - b[s])) for s in stamps for i, a in enumerate(tracks)
                for b in tracks[i + 1:]), default=0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--rooms", nargs="+", default=list(ROOMS), choices=ROOMS)
    ap.add_argument("--seed", type=int, default=HELD_OUT_SEED)
    ap.add_argument("--out", type=Path, default=Path("recordings/accuracy"))
    args = ap.parse_args()
    rows, spreads = [], {c: [] for c in COLUMNS}
    for room in args.rooms:
        path = args.out / f"{room}-s{args.seed}-{args.frames}-r{RENDERER_VERSION}"
        if not (path / "session.mcap").exists():
            simulate(path, room, args.frames, args.seed, quiet=True)
        session = Session.open(path)
        fs, tracks = [], []
        for i in range(1, args.runs + 1):
            run, t0 = f"stable-{i}", time.perf_counter()
            fresh = not (session.run_dir(run) / "slam.mcap").is_file()
            # each run's map its own cache key (a bound on voxels no drive reaches), so that the cache,
            # keyed by configuration, never hands one run's map (made from its poses) to another run
            run_flow(session, load_flow("default", [f"map.max_voxels={3_000_000 - i}"]), run, force=fresh, quiet=True)
            fs.append(figures(evaluate(path, run)))
            tracks.append(positions(session, run))
            print(f"{path.name} {run}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        row = [path.name, f"{pose_spread(tracks) * 1000:.1f}"]
        for c in COLUMNS:
            xs = [f[c] for f in fs if f[c] is not None]
            spread = max(xs) - min(xs) if xs else 0.0
            spreads[c].append(spread)
            row.append(" ".join(f"{x:.3f}" for x in xs) + f" ({spread:.3f})")
        rows.append(row)
    worst = {c: max(v) for c, v in spreads.items()}
    rows.append(["mean spread", ""] + [f"{np.mean(spreads[c]):.3f}" for c in COLUMNS])
    rows.append(["worst spread", ""] + [f"{worst[c]:.3f}" for c in COLUMNS])
    print(table(["session", "poses mm", *COLUMNS], rows, False))
    print(f"worst spread {max(worst.values()):.3f}; ratio to the allowance {ALLOWANCE}: "
          f"{max(worst.values()) / ALLOWANCE:.2f}")


if __name__ == "__main__":
    main()
