"""SLAM stage speed at 640 x 480 (target >= 15 frames/s) against open3d's bare RGB-D odometry.

The stage runs through the runner on a simulated session (reading, decoding, tracking,
keyframes, loop search, writing); the anchor is one `rgbd_odometry_multi_scale` call per
consecutive frame pair on already decoded arrays, with the stage's own settings (method,
resolution, iterations). The ratio is stage frames/s over bare-odometry frames/s.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.stages.images import image_array  # noqa: E402
from matlens.stages.slam import Slam  # noqa: E402
from matlens.stages.slam.tracking import METHODS  # noqa: E402

FRAMES = 120


def bare_odometry(session: Path, stage: Slam) -> float:
    """Frames/s of open3d's odometry alone on the session's consecutive frame pairs."""
    c = stage.config
    s = c["scale"]
    images, K = [], None
    for m, obj in LogReader([session / "session.mcap"]).decoded(topics=[COLOR, DEPTH, COLOR_INFO]):
        if m.topic == COLOR_INFO:
            K = np.array(obj.k, float).reshape(3, 3)
        else:
            images.append((m.topic, image_array(obj)[::s, ::s].copy()))
    rgb = [a for t, a in images if t == COLOR]
    depth = [a for t, a in images if t == DEPTH]
    K[:2] /= s
    Kt = o3d.core.Tensor(K)
    od = o3d.t.pipelines.odometry
    terms = METHODS["point_to_plane" if c["method"] == "auto" else c["method"]]  # auto: the bench's session is a rover
    frames = [o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(a, np.float32) / 255.0),
                                       o3d.t.geometry.Image(np.ascontiguousarray(d))) for a, d in zip(rgb, depth)]
    t0 = time.perf_counter()
    for a, b in zip(frames[1:], frames[:-1]):
        for method in (step[0] for step in terms):  # each step's first term (the one that usually holds)
            od.rgbd_odometry_multi_scale(a, b, Kt, o3d.core.Tensor(np.eye(4)), 1000.0, c["depth_max"],
                                         [od.OdometryConvergenceCriteria(n) for n in (10, 5, 3)], method,
                                         od.OdometryLossParams(0.07, 0.05, 0.1))
    return (len(frames) - 1) / (time.perf_counter() - t0)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        simulate(root, "conference", frames=FRAMES, seed=0, width=640, height=480, quiet=True)
        flow = Path(tmp) / "slam.toml"
        flow.write_text("[stages.slam]\nmode = \"track\"\n")
        t0 = time.perf_counter()
        report = run_flow(Session.open(root), load_flow(str(flow)), "bench", quiet=True)
        wall = time.perf_counter() - t0
        st = report["stages"]["slam"]
        fps = st["frames"] / wall
        anchor = bare_odometry(root, Slam())
        print(f"slam: {fps:.1f} frames/s at 640x480 through the runner ({st['frames']} frames, "
              f"median {st['ms_per_frame']['p50']:.1f} ms in the stage; target >= 15)")
        print(f"anchor: open3d rgbd_odometry_multi_scale alone {anchor:.1f} frames/s; ratio {fps / anchor:.2f}")


if __name__ == "__main__":
    main()
