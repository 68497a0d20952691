"""Figures of the paper's layout: fig 4 (AMI vs robots), fig 5 (maps), fig 6 (AMI vs images per robot)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy.optimize import linear_sum_assignment

from eval.fusion import FusedMap
from eval.metrics import CellGroundTruth
from models.cells import cell_centres

_LABEL_CMAP = "tab20"   # one colour per global label (label % 20): fused.png, fig 5 and the Rerun recording share it


def label_colours(labels) -> np.ndarray:
    """(n, 3) uint8 colour of each label from the shared table (negative labels: white)."""
    labels = np.asarray(labels, dtype=np.int64)
    rgb = np.asarray(plt.get_cmap(_LABEL_CMAP)(np.maximum(labels, 0) % 20))[..., :3]
    rgb[labels < 0] = 1.0
    return np.round(rgb * 255).astype(np.uint8)


def plot_ami_vs_robots(summary: dict, single: dict, title: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for m, per_n in summary.items():
        ns = sorted(per_n, key=int)
        mean = np.array([per_n[n]["mean"] for n in ns])
        std = np.array([per_n[n]["std"] for n in ns])
        x = np.array([int(n) for n in ns])
        ax.plot(x, mean, marker="o", ms=3, label=m)
        ax.fill_between(x, mean - std, mean + std, alpha=0.12)
    for name, style in (("single", "--"), ("single-merged", ":")):
        if name in single:
            ax.axhline(single[name]["mean"], ls=style, c="k", lw=1, label=name)
    ax.set(xlabel="robots fused", ylabel="AMI (max)", title=title)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_ami_vs_drift(rows: list[dict], path: Path) -> Path:
    """The robustness sweep's rows: AMI against navigation drift, a line per world × layout × cameras × photometric
    mode (the flow-back solid, the single robot dashed in the same colour)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    keys = list(dict.fromkeys((r["world"], r.get("overlap", 0.0), r["variant"], r["photometric"]) for r in rows))
    for i, k in enumerate(keys):
        mine = sorted((r for r in rows if (r["world"], r.get("overlap", 0.0), r["variant"], r["photometric"]) == k),
                      key=lambda r: r["drift_pct"])
        label = f"{k[0]}, overlap {k[1]:g}" + ("" if k[2] == "none" else f", {k[2]}") + \
            ("" if k[3] == "none" else f", {k[3]}")
        for col, style in (("flowback", "-"), ("single", "--")):
            pts = [(r["drift_pct"], r[col]) for r in mine if r.get(col) is not None]
            if pts:
                x, y = zip(*pts)
                ax.plot(x, y, style, marker="o", ms=3, c=f"C{i % 10}", label=label if col == "flowback" else None)
    single = any(r.get("single") is not None for r in rows)
    ax.set(xlabel="navigation drift (% of distance)", ylabel="AMI",
           title="flow-back over the team" + (" (dashed: the single robot)" if single else ""))
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_ami_vs_frames(tl: dict, single_tl: dict | None, title: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for m, vals in tl.items():
        if m != "frames":
            ax.plot(tl["frames"], vals, marker="o", ms=3, label=m)
    if single_tl:
        ax.plot(single_tl["frames"], single_tl["ami"], "k--", label="single (frames / robots)")
    ax.set(xlabel="images collected per robot", ylabel="AMI (max)", title=title)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def raster_grid(cell_ids: np.ndarray, cell_size: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Origin (x, y cell index) and (rows, cols) of a top-view raster that covers the cells."""
    xy = np.floor(cell_centres(cell_ids, cell_size)[:, :2] / cell_size).astype(np.int64)
    lo = xy.min(axis=0)
    return lo, tuple(int(v) for v in (xy.max(axis=0) - lo + 1)[::-1])


def top_view(cell_ids: np.ndarray, labels: np.ndarray, cell_size: float, grid, weights=None) -> np.ndarray:
    """Raster (rows = y, cols = x) of the heaviest label per (x, y) column of cells; -1 = unseen or unlabelled."""
    lo, shape = grid
    keep = np.asarray(labels) >= 0
    xy = np.floor(cell_centres(cell_ids[keep], cell_size)[:, :2] / cell_size).astype(np.int64) - lo
    flat = xy[:, 1] * shape[1] + xy[:, 0]
    w = np.ones(keep.sum()) if weights is None else np.asarray(weights, float)[keep] + 1e-9
    votes = np.zeros((shape[0] * shape[1], int(np.max(labels, initial=0)) + 1))
    np.add.at(votes, (flat, np.asarray(labels)[keep]), w)
    return np.where(votes.sum(1) > 0, votes.argmax(1), -1).reshape(shape)


def _align_to_truth(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Relabel predicted labels to the ground-truth class they co-occur with most (Hungarian; display only)."""
    keep = (pred >= 0) & (truth >= 0)
    if not keep.any():
        return pred
    P, T = int(pred.max()) + 1, int(truth.max()) + 1
    co = np.zeros((P, T))
    np.add.at(co, (pred[keep], truth[keep]), 1)
    r, c = linear_sum_assignment(-co)
    table = np.arange(P) + T  # unmatched labels get colours after the classes
    table[r] = c
    return np.where(pred >= 0, table[np.maximum(pred, 0)], -1)


def plot_maps(gt: CellGroundTruth, fused: dict[str, FusedMap], cell_size: float, title: str, path: Path) -> Path:
    """Ground truth beside each method's deduplicated fused map, colours aligned to the classes."""
    cells = np.unique(np.concatenate([f.cell_ids for f in fused.values()]))
    grid = raster_grid(cells, cell_size)
    truth_img = top_view(cells, gt.lookup(cells), cell_size, grid)
    panels = [("ground truth", truth_img)]
    for m, f in fused.items():
        d = f.deduplicated()
        panels.append((m, _align_to_truth(top_view(d.cell_ids, d.labels, cell_size, grid, d.weights), truth_img)))
    cols = min(len(panels), 5)
    rows = int(np.ceil(len(panels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.0 * rows), squeeze=False)
    for ax, (name, img) in zip(axes.ravel(), panels):
        ax.imshow(label_colours(img), origin="lower", interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path



def plot_fused_map(fused: FusedMap, cell_size: float, path: Path, title: str, max_legend: int = 20) -> Path:
    """Top view of a map with one label per world cell, one colour per label, a legend with each label's share."""
    fig, ax = plt.subplots(figsize=(7.5, 6))
    if len(fused.cell_ids):
        grid = raster_grid(fused.cell_ids, cell_size)
        img = top_view(fused.cell_ids, fused.labels, cell_size, grid, fused.weights)
        rgb = np.ones(img.shape + (3,))
        rgb[img >= 0] = label_colours(img[img >= 0]) / 255
        lo = grid[0] * cell_size
        ax.imshow(rgb, origin="lower", interpolation="nearest",
                  extent=(lo[0], lo[0] + img.shape[1] * cell_size, lo[1], lo[1] + img.shape[0] * cell_size))
        labels, counts = np.unique(fused.labels, return_counts=True)
        top = np.argsort(-counts)[:max_legend]
        handles = [plt.Rectangle((0, 0), 1, 1, color=label_colours([labels[k]])[0] / 255) for k in top]
        ax.legend(handles, [f"label {labels[k]}: {counts[k] / counts.sum():.1%}" for k in top], fontsize=7,
                  loc="upper left", bbox_to_anchor=(1.01, 1.0), title="share of cells", title_fontsize=7)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    return _save(fig, path)
