"""SLAM on a handheld camera: ATE of 60-s simulated handheld drives against the rover's.

For each room, `matlens simulate --motion handheld` (carried at 1.4 m, 6-DoF, turns up to
about 1 rad/s, motion blur, no rover mount) and the rover drive of the same room, seed and
length; slam (track, defaults) on both; ATE after alignment (eval's). Target: <= 2 cm on the
handheld drives; the rover's ATE is the anchor (<= 1 cm), printed as the ratio.

A single drive's ATE moves by centimetres with a small change of code or seed (slam is chaotic
there, though each run repeats exactly), so judge a change over several seeds (`--seeds 43 44`).

    .venv/bin/python bench/handheld.py [--frames 1800] [--rooms office kitchen] [--seeds 43 44] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from matlens.flows.analysis.trajectory import ate  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.sim.render import RENDERER_VERSION  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.schemas.topics import GT_POSE, SLAM_STATE, SLAM_TRAJECTORY  # noqa: E402
from matlens.stages.geometry import pose_matrix  # noqa: E402

SEED, TARGET = 43, 0.02  # seed 43: the drives of the README's tables


def stamped(msgs) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in seconds, N x 4 x 4) of PoseStamped messages."""
    return (np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]),
            np.array([pose_matrix(m.pose.position, m.pose.orientation) for m in msgs]).reshape(-1, 4, 4))


def slam_ate(root: Path, flow: Path) -> tuple[float, int]:
    """(ATE rmse in metres, frames LOST) of slam over the session."""
    session = Session.open(root)
    run_flow(session, load_flow(str(flow)), "slam", quiet=True)
    side = session.run_dir("slam") / "slam.mcap"
    truth = [o for _, o in LogReader([session.mcap]).decoded(topics=[GT_POSE])]
    est = [o for _, o in LogReader([side]).decoded(topics=[SLAM_TRAJECTORY])]
    lost = sum(o.state == 2 for _, o in LogReader([side]).decoded(topics=[SLAM_STATE]))
    gs, gT = stamped(truth)
    ps, pT = stamped(est)
    return ate(gs, gT, ps, pT)["rmse"], lost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--rooms", nargs="+", default=["office", "kitchen"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[SEED])
    ap.add_argument("--keep", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="matlens-handheld-"))
    base = args.keep or tmp
    flow = tmp / "slam.toml"
    flow.write_text('[stages.slam]\nmode = "track"\n')
    print(f"handheld: slam over {args.frames} frames ({args.frames / 30:.0f} s at 30 fps)")
    try:
        for seed in args.seeds:
            for room in args.rooms:
                figures = {}
                for motion in ("rover", "handheld"):
                    suffix = "" if seed == SEED else f"-s{seed}"
                    root = base / f"{room}-{motion}-{args.frames}-r{RENDERER_VERSION}{suffix}"
                    if not (root / "session.mcap").is_file():
                        simulate(root, room, args.frames, seed=seed, motion=motion, quiet=True)
                    figures[motion] = slam_ate(root, flow)
                (hand, lost), (rover, _) = figures["handheld"], figures["rover"]
                print(f"  {room:<10} seed {seed}: handheld ATE {hand * 100:5.2f} cm (target <= {TARGET * 100:.0f}), "
                      f"{lost} frames lost; rover {rover * 100:5.2f} cm; ratio handheld / rover "
                      f"{hand / max(rover, 1e-9):.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
