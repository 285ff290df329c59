"""Reports as pictures: the PNG plots beside a Markdown eval or diff report."""

from __future__ import annotations

from pathlib import Path

import numpy as np



def eval_plots(report: dict, md: Path, plots: dict) -> str:
    """PNGs beside the Markdown file (material confusion, trajectory overlay); their Markdown."""
    body = ""
    m = report.get("material", {})
    if "confusion" in m:
        png = md.with_name(md.stem + "-confusion.png")
        confusion_png(m["confusion"], png, f"material confusion, run {report['run']}")
        body += f"\n![material confusion]({png.name})\n"
    if "trajectory" in plots:
        png = md.with_name(md.stem + "-trajectory.png")
        trajectory_png(*plots["trajectory"], png, ("ground truth", report["run"]))
        body += f"\n![trajectory]({png.name})\n"
    if "labels" in plots:
        png = md.with_name(md.stem + "-false-labels.png")
        false_labels_png(*plots["labels"], png, f"where the labelled map voxels landed, run {report['run']}")
        body += f"\n![false labels, top view]({png.name})\n"
    return body


FATE_COLORS = {"right": (0.75, 0.85, 0.75), "wrong material": (0.85, 0.1, 0.6), "other object": (0.95, 0.6, 0.0),
               "floor": (0.1, 0.3, 0.9), "wall": (0.85, 0.1, 0.1), "ceiling": (0.5, 0.1, 0.7), "free": (0.1, 0.1, 0.1)}


def false_labels_png(xyz: np.ndarray, fate: np.ndarray, size: float, png: Path, title: str) -> None:
    """Top view of the labelled map voxels in the ground-truth frame: the right ones pale, the
    false ones coloured by what they landed on (a wall slab shows as a red line along the wall)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matlens.flows.analysis.mapmetrics import FATES

    fig, ax = plt.subplots(figsize=(7, 7))
    for i in np.argsort([f != "right" for f in FATES], kind="stable"):  # the false ones drawn on top
        pick = fate == i
        if pick.any():
            ax.scatter(xyz[pick, 0], xyz[pick, 1], s=4, marker="s", color=FATE_COLORS[FATES[i]], linewidths=0,
                       label=f"{FATES[i]} ({int(pick.sum())})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, markerscale=3, loc="best")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def trajectory_png(ref: np.ndarray, est: np.ndarray, png: Path, names: tuple[str, str]) -> None:
    """Top view (x, y of the reference frame; z is up in the world and SLAM map frames)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ref[:, 0], ref[:, 1], lw=2, label=names[0], color="#f0a000")
    ax.plot(est[:, 0], est[:, 1], lw=1, label=names[1], color="#0090e0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def confusion_png(conf: dict, png: Path, title: str, xlabel: str = "predicted", ylabel: str = "truth") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, mat = conf["labels"], np.asarray(conf["matrix"])
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.imshow(mat, cmap="Blues")
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    for (i, j), v in np.ndenumerate(mat):
        if v:
            ax.text(j, i, str(v), ha="center", va="center", fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def diff_plots(report: dict, md: Path, series: dict, plots: dict) -> str:
    """PNG plots beside the Markdown report: per-frame disagreement, the A x B confusion and
    the trajectory overlay."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    body = ""
    if series:
        png = md.with_name(md.stem + "-disagreement.png")
        fig, axes = plt.subplots(len(series), 1, figsize=(8, 2.2 * len(series)), squeeze=False)
        t0 = min(min(t) for t, _ in series.values() if t)
        for ax, (name, (t, v)) in zip(axes[:, 0], sorted(series.items())):
            ax.plot((np.asarray(t) - t0) / 1e9, v, lw=1)
            ax.set_ylabel(name.replace("_", " "), fontsize=8)
        axes[-1, 0].set_xlabel("seconds")
        fig.tight_layout()
        fig.savefig(png, dpi=90)
        plt.close(fig)
        body += f"\n![per-frame disagreement]({png.name})\n"
    if "confusion" in report.get("material", {}):
        png = md.with_name(md.stem + "-materials.png")
        confusion_png(report["material"]["confusion"], png, "materials, A x B", xlabel="B", ylabel="A")
        body += f"\n![materials A x B]({png.name})\n"
    if "trajectory" in plots:
        png = md.with_name(md.stem + "-trajectory.png")
        trajectory_png(*plots["trajectory"], png, (report["a"], report["b"]))
        body += f"\n![trajectories]({png.name})\n"
    return body


def plan_png(points, objects: list[dict], png: Path, title: str) -> None:
    """Top-down plan of the final map: voxels coloured by material (unlabelled ones pale), each
    object's id, class and material at its centroid."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matlens.schemas.topics import MATERIAL_COLORS

    fig, ax = plt.subplots(figsize=(7, 7))
    if points is not None and len(points[0]):
        x, y, names, size = points
        i, j = np.floor((x - x.min()) / size).astype(int), np.floor((y - y.min()) / size).astype(int)
        grid = np.ones((j.max() + 1, i.max() + 1, 3))
        order = np.argsort(names != "unlabelled", kind="stable")  # a labelled voxel wins its column
        grid[j[order], i[order]] = np.array([MATERIAL_COLORS.get(n, (215, 215, 215)) for n in names[order]]) / 255
        ax.imshow(grid, origin="lower", interpolation="nearest",
                  extent=(x.min() - size / 2, x.min() + (i.max() + 0.5) * size,
                          y.min() - size / 2, y.min() + (j.max() + 0.5) * size))
    for o in objects:
        px, py = o["position_m"][:2]
        ax.annotate(f"{o['id']} {o['class']} · {o['material']}", (px, py), fontsize=7, ha="center",
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.7, "lw": 0})
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
