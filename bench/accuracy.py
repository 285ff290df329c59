"""Held-out map and material accuracy: the gt-poses and default flows over the five thesis rooms
and a random room, at seeds no training command and not the demo use (training takes seeds
1-5 and random 1-26, the demo seed 0), for a short and a long drive.

Per session and flow: the map's label precision (labelled voxels within one cell of a
ground-truth object voxel), label accuracy on objects, `eval`'s voxel accuracy and mean
object IoU, material accuracy per object, how many objects whose truth is `other` (fibre,
polyester: no material of the ten) the map gave a material (target 0; the mean row gives
the total), and the ATE; then the mean and the worst session.
The anchor is the thesis (table 4.17: mean IoU 0.78-0.81 per room); figures are not asserted.

Sessions are kept under --out (default recordings/accuracy), so a second run only re-runs
what the cache does not hold. A full run from nothing (6 rooms x 90 and 600 frames, two flows,
the simulation included) took 15 minutes on two cores in session 16, `--frames 90` alone 4; with
the sessions and the other stages cached, a map change is judged in about 5.

    python bench/accuracy.py [--frames 90 600] [--rooms conference kitchen ...] [--seed 701]
                             [--flows default] [--set map.pose_topic=... --suffix -stream]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from matlens.flows.analysis.eval import evaluate  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.report.tables import table  # noqa: E402
from matlens.flows.sim.render import RENDERER_VERSION  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402

ROOMS = ("conference", "kitchen", "office", "experiments", "swarm", "random")
HELD_OUT_SEED = 701  # used by no training command (README) nor by the demo
COLUMNS = ("precision", "acc_on_objects", "voxel_acc", "mean_iou", "material", "other_as_material", "ate_m")


def figures(report: dict) -> dict:
    m, lab = report["map"], report["map"].get("labels", {})
    mat = report["material"]
    return {"precision": lab.get("precision"), "acc_on_objects": lab.get("accuracy_on_objects"),
            "voxel_acc": m.get("voxels", {}).get("accuracy"), "mean_iou": m.get("mean_iou"),
            "material": mat.get("object_accuracy"), "ate_m": report["poses"].get("ate_m", {}).get("rmse"),
            "other_as_material": m.get("other_given_a_material"),  # objects of no material given one: target 0
            "false": lab.get("false", {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[90, 600])
    ap.add_argument("--rooms", nargs="+", default=list(ROOMS), choices=ROOMS)
    ap.add_argument("--seed", type=int, default=HELD_OUT_SEED)
    ap.add_argument("--flows", nargs="+", default=["gt-poses", "default"])
    ap.add_argument("--out", type=Path, default=Path("recordings/accuracy"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a flow override for every flow (as `matlens run --set`)")
    ap.add_argument("--suffix", default="", help="appended to each run's name (to keep runs with --set apart)")
    args = ap.parse_args()
    rows, by_flow = [], {f: [] for f in args.flows}
    for frames in args.frames:
        for room in args.rooms:
            path = args.out / f"{room}-s{args.seed}-{frames}-r{RENDERER_VERSION}"
            if not (path / "session.mcap").exists():
                simulate(path, room, frames, args.seed, quiet=True)
            session = Session.open(path)
            for name in args.flows:
                t0 = time.perf_counter()
                run = name + args.suffix
                run_flow(session, load_flow(name, args.set), run)
                f = figures(evaluate(path, run))
                by_flow[name].append(f)
                false = ", ".join(f"{k} {v}" for k, v in f["false"].items() if v)
                rows.append([path.name, run] + [_fmt(f[c]) for c in COLUMNS] + [false or "-"])
                print(f"{path.name} {run}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for name, fs in by_flow.items():
        for label, pick in (("mean", np.mean), ("worst", None)):
            vals = []
            for c in COLUMNS:
                xs = [f[c] for f in fs if f[c] is not None]
                if not xs:
                    vals.append("-")
                elif c == "other_as_material":  # a count: the total, and the most in one session
                    vals.append(_fmt(sum(xs) if pick is np.mean else max(xs)))
                elif pick is np.mean:
                    vals.append(_fmt(float(np.mean(xs))))
                else:  # the worst: lowest score, highest error
                    vals.append(_fmt(max(xs) if c == "ate_m" else min(xs)))
            rows.append([label, name + args.suffix] + vals + [""])
    print(table(["session", "flow", *COLUMNS, "false labels landed on"], rows, False))


def _fmt(x) -> str:
    return "-" if x is None else str(x) if isinstance(x, int) else f"{x:.3f}"


if __name__ == "__main__":
    main()
