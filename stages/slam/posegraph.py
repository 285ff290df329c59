"""The keyframe pose graph: one node per keyframe, edges weighted by the odometry's information
matrix, solved by open3d over SE(3) or, with both rover locks on, for positions along the floor
only (orientations and heights are then measured at every keyframe; what a loop leaves is
translation drift in the floor plane)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from .camera import Camera
from .keyframes import Keyframe
from .se3 import rotation_deg

od = o3d.t.pipelines.odometry
reg = o3d.pipelines.registration


def solve_positions(poses: list[np.ndarray], edges, E: np.ndarray) -> np.ndarray:
    """n x 2 floor coordinates of the nodes (along the floor axes E, 3 x 2) by weighted linear
    least squares, node 0 held: each edge (a, b, T_b_a, information 6 x 6) says
    p_a - p_b = R_b t_edge, weighted by the translation block of its information matrix (so a
    correction goes where the surfaces left the odometry free)."""
    n = len(poses)
    H, g = np.zeros((2 * n, 2 * n)), np.zeros(2 * n)
    for a, b, T, information in edges:
        R = poses[b][:3, :3]
        info = information[3:, 3:]
        W = E.T @ R @ (info + np.eye(3) * 1e-6 * np.trace(info)) @ R.T @ E
        r = E.T @ R @ T[:3, 3]
        for i, j, sign in ((a, a, 1), (b, b, 1), (a, b, -1), (b, a, -1)):
            H[2 * i:2 * i + 2, 2 * j:2 * j + 2] += sign * W
        g[2 * a:2 * a + 2] += W @ r
        g[2 * b:2 * b + 2] -= W @ r
    p = np.array([E.T @ pose[:3, 3] for pose in poses]).reshape(-1)
    free = slice(2, 2 * n)
    p[free] = np.linalg.solve(H[free, free] + np.eye(2 * n - 2) * 1e-12 * np.trace(H), g[free] - H[free, :2] @ p[:2])
    return p.reshape(-1, 2)


def surface_information(hessian: np.ndarray, total: float, free: float = 0.05) -> np.ndarray:
    """A surface's point-to-plane information (6 x 6: rotation, translation) scaled to trace
    `total`, with the translations it holds under `free` times as firmly as its firmest dropped
    (eigenvalues set to 0). Weak is not wrong enough: office 701's loop edges, 5-8 cm off along a
    direction holding 0.6 % of the firmest, still pulled the chain 5 cm their way, since 55
    odometry edges in series are as soft as that."""
    out = hessian.astype(np.float64).copy()
    w, V = np.linalg.eigh(out[3:, 3:])
    kept = V[:, w >= free * w.max()]
    P = kept @ kept.T  # onto the translations kept: Q^T H Q with Q = diag(I, P) stays positive semidefinite
    out[:3, 3:], out[3:, :3], out[3:, 3:] = out[:3, 3:] @ P, P @ out[3:, :3], P @ out[3:, 3:] @ P
    return out * (total / np.trace(out))


class PoseGraph:
    def __init__(self, config: dict, camera: Camera):
        self.config, self.camera = config, camera
        self.graph = reg.PoseGraph()
        self.refinements: set[int] = set()  # edges of the local refinement: raw odometry, no rover model

    def add_node(self, pose: np.ndarray) -> None:
        self.graph.nodes.append(reg.PoseGraphNode(pose))

    def add_edge(self, src: Keyframe, dst: Keyframe, T_dst_src: np.ndarray, uncertain: bool,
                 refinement: bool = False, along_surface: bool = False) -> None:
        """An odometry edge, weighted by its information matrix over the two keyframes' depth.
        `along_surface`: that weight shared out as `surface_information` of dst's surface, so the
        edge says nothing along the directions its surfaces leave free, where raw point-to-plane
        registration slides. open3d's matrix counts point-to-point correspondences and trusts a
        slide along a wall as much as a step into it: office 701's rover loop edges were 5-8 cm
        off along the wall, and its drive was 17.3 mm off with them, 4.7 mm without loops."""
        info = od.compute_odometry_information_matrix(src.image.depth, dst.image.depth, self.camera.K_small,
                                                      o3d.core.Tensor(T_dst_src), 0.07, 1000.0,
                                                      self.config["depth_max"]).numpy()
        if along_surface and dst.hessian is not None and np.trace(dst.hessian) > 0:
            info = surface_information(dst.hessian, np.trace(info))
        self.graph.edges.append(reg.PoseGraphEdge(src.id, dst.id, T_dst_src, info, uncertain=uncertain))
        if refinement:
            self.refinements.add(len(self.graph.edges) - 1)

    def add_tie(self, src: Keyframe, dst: Keyframe, T_dst_src: np.ndarray, weight: float) -> None:
        """A weak certain edge of fixed information (a restart's tie to the old map)."""
        self.graph.edges.append(reg.PoseGraphEdge(src.id, dst.id, T_dst_src, np.eye(6) * weight, uncertain=False))

    def snapshot(self):
        return reg.PoseGraph(self.graph)

    def restore(self, before, keyframes: list[Keyframe]) -> None:
        """Back to a snapshot, the keyframes with it."""
        self.graph = before
        for k, node in zip(keyframes, self.graph.nodes):
            k.pose = np.asarray(node.pose).copy()

    def optimise(self, keyframes: list[Keyframe]) -> None:
        """open3d's Levenberg-Marquardt solve; the line process may prune an edge, with a 0.5 m
        correspondence scale so that a real metre-sized correction is not pruned as an outlier."""
        option = reg.GlobalOptimizationOption(max_correspondence_distance=0.5, edge_prune_threshold=0.25,
                                              preference_loop_closure=2.0, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(self.graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        for k, node in zip(keyframes, self.graph.nodes):
            k.pose = np.asarray(node.pose).copy()

    def optimise_positions(self, keyframes: list[Keyframe], E: np.ndarray) -> None:
        """`solve_positions` along the floor axes E, without the local-refinement edges: they are
        raw odometry, without the rover model, and slide along plain walls. The keyframe poses
        are moved in place (the motion prior may hold the same arrays)."""
        edges = [(e.source_node_id, e.target_node_id, np.asarray(e.transformation), np.asarray(e.information))
                 for index, e in enumerate(self.graph.edges) if index not in self.refinements]
        xy = solve_positions([k.pose for k in keyframes], edges, E)
        for k, node, p in zip(keyframes, self.graph.nodes, xy):
            k.pose[:3, 3] += E @ (p - E.T @ k.pose[:3, 3])
            node.pose = k.pose.copy()

    def strained(self, keyframes: list[Keyframe], locked: bool) -> bool:
        """Whether the solution bends a tracking edge by more than 10 cm or 5 degrees: a true loop
        spreads the drift thinly over the chain, a false one tears it somewhere."""
        for index, e in enumerate(self.graph.edges):
            if e.uncertain or np.trace(np.asarray(e.information)) < 1.0:  # loops, and a restart's weak tie
                continue
            if index in self.refinements and locked:  # not part of the position solve
                continue
            d = np.linalg.inv(np.asarray(e.transformation)) @ np.linalg.inv(
                keyframes[e.target_node_id].pose) @ keyframes[e.source_node_id].pose
            if np.linalg.norm(d[:3, 3]) > 0.1 or rotation_deg(d[:3, :3]) > 5.0:
                return True
        return False
