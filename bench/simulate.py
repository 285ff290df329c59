"""Simulator speed: frames/s of `matlens simulate` at 640x480 (target >= 15 on this 2-core machine).

Prints the whole-job rate (start-up, ground truth and writing included), the steady rate once
the first frame is out, and as a floor the rate of open3d's ray casting alone in the same room.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from matlens.flows.sim import simulate as sim  # noqa: E402

FRAMES, TARGET = 300, 15.0


def main() -> None:
    stamps: list[float] = []
    original = sim.Progress.update

    def update(self, n=1):
        stamps.append(time.perf_counter())
        original(self, n)

    sim.Progress.update = update
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sim.simulate(Path(tmp) / "s", "conference", FRAMES, seed=1, width=640, height=480)
        total = time.perf_counter() - t0
    steady = (len(stamps) - 1) / (stamps[-1] - stamps[0])

    maker = sim.FrameMaker("conference", FRAMES, 1, 640, 480, 30.0)
    r = maker.renderer
    t0 = time.perf_counter()
    for i in range(0, FRAMES, 10):
        R, t = maker.poses[i][:3, :3].astype(np.float32), maker.poses[i][:3, 3].astype(np.float32)
        dirs = r.rays_opt.reshape(-1, 3) @ R.T
        r.scene.cast_rays(o3d.core.Tensor(np.concatenate([np.broadcast_to(t, dirs.shape), dirs], 1)))
    cast_fps = (FRAMES // 10) / (time.perf_counter() - t0)
    print(f"simulate: {FRAMES} frames 640x480, conference room, 2 workers")
    print(f"whole job    {FRAMES / total:6.1f} frames/s   target {TARGET:.0f}   ratio {FRAMES / total / TARGET:.2f}")
    print(f"steady       {steady:6.1f} frames/s   target {TARGET:.0f}   ratio {steady / TARGET:.2f}")
    print(f"ray casting  {cast_fps:6.1f} frames/s   (open3d alone, the floor of the cost)")


if __name__ == "__main__":
    main()
