"""Map stage speed: points integrated per second into the voxel hash, against open3d's
`voxel_down_sample` of the same points (the anchor: a C++ voxel grid without the map's
observation counts, colours and persistence), the cost per frame of free-space carving
(`VoxelMap.see_through`, every voxel of the map projected into the frame) against that of
integrating the frame, and MSCC seconds for one million occupied voxels.

Points: the depth of a simulated office session (640x480, every 2nd pixel, smoothed as the
stage does), back-projected with the ground-truth poses into the map frame. MSCC: the
surfaces of a lattice of 20-voxel hollow cubes two voxels apart (they merge at the coarse
scale and split at the fine one), 4 cm voxels, scales 4, 2, 1.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.schemas.topics import COLOR_INFO, DEPTH  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.stages.geometry import pose_matrix  # noqa: E402
from matlens.stages.images import image_array  # noqa: E402
from matlens.stages.map import Map, backproject, depth_grid  # noqa: E402
from matlens.stages.voxels import VoxelMap, mscc  # noqa: E402

FRAMES = 30
STAGE = Map()  # the stage's own defaults: stride, smoothing, depth range, voxel size
VOXEL = STAGE.config["voxel_size"]


def frame_points(session: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per frame: (map-frame points, depth grid, camera matrix, pose), as the stage makes them."""
    msgs: dict[int, dict] = {}
    for m, obj in LogReader([session]).decoded(topics=[DEPTH, COLOR_INFO, "/groundtruth/pose"]):
        msgs.setdefault(m.log_time, {})[m.topic] = obj
    out = []
    c = STAGE.config
    for t in sorted(msgs):
        f = msgs[t]
        p = f["/groundtruth/pose"].pose
        depth, K, T = image_array(f[DEPTH]), np.asarray(f[COLOR_INFO].k, np.float64), pose_matrix(p.position, p.orientation)
        grid = depth_grid(depth, c["stride"], c["smooth"], c["disparity_sigma"])
        out.append((backproject(depth, K, T, c["stride"], c["smooth"], c["disparity_sigma"], c["max_depth"], grid)[0],
                    grid, K, T))
    return out


def lattice(target: int = 1_000_000, side: int = 20, gap: int = 2) -> np.ndarray:
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    shell = g[(g == 0).any(1) | (g == side - 1).any(1)]
    n = int(np.ceil((target / len(shell)) ** (1 / 3)))
    origins = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3) * (side + gap)
    return (origins[:, None, :] + shell[None]).reshape(-1, 3)[:target]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        simulate(Path(tmp) / "s", "office", FRAMES, seed=3, quiet=True)
        clouds = frame_points(Path(tmp) / "s" / "session.mcap")
    total = sum(len(c[0]) for c in clouds)
    vm = VoxelMap(VOXEL, 3_000_000)
    t0 = time.perf_counter()
    for i, (pts, *_) in enumerate(clouds):
        vm.integrate(pts, None, i)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    for pts, *_ in clouds:
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(VOXEL)
    anchor = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _, grid, K, T in clouds:
        vm.see_through(T, K, grid, STAGE.config["stride"], STAGE.config["disparity_sigma"])
    carve = time.perf_counter() - t0
    print(f"map: {FRAMES} frames, {total / FRAMES:.0f} points each, {len(vm)} voxels of {VOXEL * 100:.0f} cm")
    print(f"integrate            {total / ours / 1e6:6.2f} M points/s   open3d voxel_down_sample "
          f"{total / anchor / 1e6:6.2f} M points/s   ratio {anchor / ours:.2f}")
    print(f"see_through          {carve / FRAMES * 1000:6.1f} ms a frame over the {len(vm)} voxels   integrate "
          f"{ours / FRAMES * 1000:6.1f} ms a frame   ratio {carve / ours:.2f}")
    ijk = lattice()
    t0 = time.perf_counter()
    seg = mscc(ijk, (4, 2, 1), 20)
    secs = time.perf_counter() - t0
    print(f"mscc                 {secs:6.2f} s for {len(ijk) / 1e6:.1f} M occupied voxels (scales 4, 2, 1), "
          f"{len(np.unique(seg))} segments")


if __name__ == "__main__":
    main()
