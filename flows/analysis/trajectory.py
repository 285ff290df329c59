"""Trajectories: timestamp association, Umeyama alignment, ATE and RPE, TUM and KITTI files.

A trajectory here is always two numpy arrays: `stamps` (N, seconds, float64) and `poses`
(N x 4 x 4, camera-to-world). Every function takes and returns plain arrays, floats and dicts,
so `matlens eval`, importers and tests share one implementation.

Definitions (those of Sturm et al. 2012 and of evo, which the tests check against):
- ATE: the estimated positions are aligned to the reference by the least-squares rigid
  transform (Umeyama 1991; `align="sim3"` also fits a scale, `"none"` skips alignment); the
  error of each pose is the distance between aligned and reference positions.
- RPE: for pose pairs (i, j) a `delta` apart, E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q the
  reference and P the estimate; translation error |t(E)| in metres, rotation error the angle
  of R(E) in degrees. Pairs are every i with its partner i + delta (`all_pairs`, the default)
  or consecutive samples every delta (evo's default). A `delta_unit="s"` delta pairs each
  pose with the first one at least delta seconds later.
- Association: each estimated stamp is paired with the nearest reference stamp within
  `max_diff` seconds, each reference stamp used at most once (closest pairs first), as the
  TUM tools' associate.py does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from matlens.stages.geometry import transform


# ---- association and alignment ----------------------------------------------------------

def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.02,
              offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (ia, ib) of matched stamps, |a - (b + offset)| <= max_diff, sorted by ia: of all the
    pairs within the window, the closest first, each stamp used once (as TUM's associate.py)."""
    a = np.asarray(stamps_a, dtype=np.float64)
    b = np.asarray(stamps_b, dtype=np.float64) + offset
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(b)
    bs = b[order]
    lo, hi = np.searchsorted(bs, a - max_diff, "left"), np.searchsorted(bs, a + max_diff, "right")
    ia = np.repeat(np.arange(len(a)), hi - lo)  # every b stamp within the window of each a stamp
    kb = np.concatenate([np.arange(s, e) for s, e in zip(lo, hi)]) if len(ia) else np.zeros(0, int)
    cand = sorted(zip(np.abs(a[ia] - bs[kb]), ia, order[kb]))
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    ia, ib = np.array(pairs, dtype=int).T
    return ia, ib


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |dst - (s R src + t)|^2 over N x 3 point sets (Umeyama 1991)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if len(src) < 3:
        raise ValueError("alignment needs at least 3 associated poses")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (xs ** 2).sum(1).mean()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def alignment(poses_est: np.ndarray, poses_ref: np.ndarray, mode: str = "se3") -> tuple[np.ndarray, float]:
    """The 4 x 4 rigid transform (and scale) that moves the estimate onto the reference.

    "se3"/"sim3": Umeyama on the positions, unless they barely span a plane's worth of
    directions (a straight drive, a rover turning on the spot), where the rotation about the
    line is undetermined by positions: "se3" then takes the rotation from the orientations
    (the rotation nearest to the mean of Q_i E_i^T) and the translation from the centroids.
    "none": the identity.
    """
    E, Q = np.asarray(poses_est, float), np.asarray(poses_ref, float)
    if mode not in ("se3", "sim3", "none"):
        raise ValueError(f"alignment must be se3, sim3 or none, not {mode!r}")
    T = np.eye(4)
    if mode == "none":
        return T, 1.0
    P = E[:, :3, 3] - E[:, :3, 3].mean(0)
    spread = np.linalg.svd(P, compute_uv=False) if len(P) >= 3 else np.zeros(3)
    if mode == "sim3" or (spread[1] > 1e-2 * max(spread[0], 1e-9) and spread[0] > 1e-3):
        R, t, s = umeyama(E[:, :3, 3], Q[:, :3, 3], with_scale=mode == "sim3")
        T[:3, :3], T[:3, 3] = R, t
        return T, s
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", Q[:, :3, :3], E[:, :3, :3]))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T[:3, :3], T[:3, 3] = R, Q[:, :3, 3].mean(0) - R @ E[:, :3, 3].mean(0)
    return T, 1.0


def view_alignment(poses_est: np.ndarray, poses_ref: np.ndarray, reach: float = 2.0) -> np.ndarray:
    """The rigid 4 x 4 that moves what the estimate's cameras saw onto the reference's: Umeyama over
    each pose's position and the points `reach` metres along its three axes. A map lies metres from
    its cameras, so the alignment's rotation error moves it by reach times the angle, and positions
    alone leave the rotation about a drive that is nearly straight loose (a 1.3 m drive 4 cm wide:
    3 degrees, 10 cm at 2 m); the orientations fix it. For ATE, `alignment` (positions, as evo)."""
    E, Q = np.asarray(poses_est, float), np.asarray(poses_ref, float)

    def points(P):
        return np.concatenate([P[:, :3, 3]] + [P[:, :3, 3] + reach * P[:, :3, k] for k in range(3)])

    R, t, _ = umeyama(points(E), points(Q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def align(poses_est: np.ndarray, poses_ref: np.ndarray, mode: str = "se3") -> tuple[np.ndarray, float]:
    """The estimate moved onto the reference ("se3", "sim3" or "none") and the fitted scale."""
    T, s = alignment(poses_est, poses_ref, mode)
    out = np.asarray(poses_est, float).copy()
    out[:, :3, :3] = T[:3, :3] @ out[:, :3, :3]
    out[:, :3, 3] = s * out[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return out, s


def error_stats(err: np.ndarray) -> dict:
    """rmse, mean, median, std, min and max of per-pose errors."""
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
            "std": float(err.std()), "min": float(err.min()), "max": float(err.max())}


# ---- metrics ----------------------------------------------------------------------------

@dataclass
class AteResult:
    """Per-pose position errors after alignment, which poses were paired, and the alignment."""

    errors: np.ndarray       # metres, one per associated pose
    est_index: np.ndarray    # index into the estimate of each pair
    ref_index: np.ndarray    # index into the reference of each pair
    alignment: np.ndarray    # 4 x 4 moving the estimate's frame onto the reference's
    scale: float


def ate_errors(ref_stamps: np.ndarray, ref_poses: np.ndarray, est_stamps: np.ndarray, est_poses: np.ndarray,
               max_diff: float = 0.02, align_mode: str = "se3") -> AteResult:
    """The absolute trajectory error of every associated pose (what `ate` summarises)."""
    ie, ir = associate(est_stamps, ref_stamps, max_diff)
    if len(ie) < 3:
        raise ValueError(f"only {len(ie)} poses could be associated within {max_diff} s; need 3")
    ref = np.asarray(ref_poses, float)[ir]
    est = np.asarray(est_poses, float)[ie]
    T, scale = alignment(est, ref, align_mode)
    err = np.linalg.norm(scale * est[:, :3, 3] @ T[:3, :3].T + T[:3, 3] - ref[:, :3, 3], axis=1)
    return AteResult(err, ie, ir, T, scale)


def ate(ref_stamps: np.ndarray, ref_poses: np.ndarray, est_stamps: np.ndarray, est_poses: np.ndarray,
        max_diff: float = 0.02, align_mode: str = "se3") -> dict:
    """Absolute trajectory error of the positions (metres): rmse, mean, median, std, min, max,
    plus `pairs` (associated poses) and `scale` (1 unless sim3)."""
    r = ate_errors(ref_stamps, ref_poses, est_stamps, est_poses, max_diff, align_mode)
    return {**error_stats(r.errors), "pairs": int(len(r.errors)), "scale": r.scale}


def _rotation_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def rpe(ref_stamps: np.ndarray, ref_poses: np.ndarray, est_stamps: np.ndarray, est_poses: np.ndarray,
        delta: float = 1, delta_unit: str = "frames", max_diff: float = 0.02, all_pairs: bool = True) -> dict:
    """Relative pose error over `delta` frames or seconds: {"trans": stats in metres,
    "rot": stats in degrees, "pairs": n}. Frames count associated poses."""
    ie, ir = associate(est_stamps, ref_stamps, max_diff)
    ref = np.asarray(ref_poses, float)[ir]
    est = np.asarray(est_poses, float)[ie]
    t = np.asarray(est_stamps, float)[ie]
    n = len(ie)
    if delta_unit == "frames":
        step = int(delta)
        if step < 1 or step != delta:
            raise ValueError("a frame delta must be a positive whole number")
        if all_pairs:
            i = np.arange(0, max(0, n - step))
            j = i + step
        else:
            ids = np.arange(0, n, step)
            i, j = ids[:-1], ids[1:]
    elif delta_unit == "s":
        if delta <= 0:
            raise ValueError("a time delta must be positive")
        j_all = np.searchsorted(t, t + delta - 1e-9)
        i = np.flatnonzero(j_all < n)
        j = j_all[i]
        if not all_pairs:  # consecutive: hop from each partner to the next
            hops, k = [], 0
            while k < n and j_all[k] < n:
                hops.append(k)
                k = j_all[k]
            i = np.array(hops, int)
            j = j_all[i]
    else:
        raise ValueError(f"delta_unit must be 'frames' or 's', not {delta_unit!r}")
    if len(i) == 0:
        raise ValueError(f"no pose pairs {delta} {delta_unit} apart among {n} associated poses")
    inv = np.linalg.inv
    E = inv(inv(ref[i]) @ ref[j]) @ (inv(est[i]) @ est[j])
    return {"trans": error_stats(np.linalg.norm(E[:, :3, 3], axis=1)),
            "rot": error_stats(_rotation_deg(E[:, :3, :3])), "pairs": int(len(i))}


# ---- files -------------------------------------------------------------------------------

def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file: `timestamp tx ty tz qx qy qz qw` per line, `#` comments."""
    stamps, poses = [], []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        vals = line.replace(",", " ").split()
        if len(vals) != 8:
            raise ValueError(f"{path}:{n}: a TUM line has 8 numbers (t tx ty tz qx qy qz qw), not {len(vals)}")
        t, *pose = (float(v) for v in vals)
        stamps.append(t)
        poses.append(transform(pose[:3], pose[3:]))
    return np.array(stamps, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def read_kitti(path: str | Path) -> np.ndarray:
    """A KITTI odometry file: the top 3 x 4 of each pose, row-major, one pose per line (no stamps)."""
    poses = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != 12:
            raise ValueError(f"{path}:{n}: a KITTI line has 12 numbers (3 x 4 row-major), not {len(vals)}")
        T = np.eye(4)
        T[:3] = np.array([float(v) for v in vals]).reshape(3, 4)
        poses.append(T)
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
