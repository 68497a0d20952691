"""What the fusion node writes after each fusion: OUT/fused.npz, fused.png, report.json (atomic: a reader never
sees half of one) and one line of OUT/timeline.jsonl."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda p: p.write_text(json.dumps(obj, indent=2)))


def write_fusion(out: Path, fused, result: dict, report: dict) -> None:
    np.savez_compressed(out / "fused.npz", cell_ids=fused.cell_ids, coords=fused.coords, labels=fused.labels,
                        robot=fused.robot, weights=fused.weights, robots=np.array(fused.robots),
                        method=np.array(fused.method))
    with open(out / "timeline.jsonl", "a") as f:
        f.write(json.dumps(dict(result, wall=time.time())) + "\n")
    write_json(out / "report.json", dict(report, last_fusion=result))
    _plot_fused(fused, result, out / "fused.png")


def _plot_fused(fused, result: dict, path: Path) -> None:
    """Top view of the deduplicated fused map, one colour per global label."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from eval.figures import label_colours
    d = fused.deduplicated() if hasattr(fused, "deduplicated") else fused
    fig, ax = plt.subplots(figsize=(5, 5))
    if len(d.cell_ids):
        ax.scatter(d.coords[:, 0], d.coords[:, 1], c=label_colours(d.labels) / 255.0,
                   s=4, marker="s", linewidths=0)
    ax.set_aspect("equal")
    ami = f", AMI {result['ami']:.3f}" if "ami" in result else ""
    ax.set_title(f"fused map #{result['fusion']}: {result['robots']} robots, {result['cells']} cells{ami}",
                 fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)
