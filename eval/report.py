"""Writing the experiment's outputs: results.json and the Table I layout."""
from __future__ import annotations

import json
from pathlib import Path

from data.atomic_files import atomic_write
from eval.fusion import FusionConfig


ROWS = [  # (method key, row name, similarity/distance) in the paper's order, shoal's rows after
    ("id", "ID-based matching", "—"),
    ("hungarian-l1", "Hungarian matching", "L1 distance"),
    ("hungarian-l2", "Hungarian matching", "L2 distance"),
    ("hungarian-cos", "Hungarian matching", "cosine distance"),
    ("spectral", "Spectral (Pachauri 2013)", "cosine similarity"),
    ("clear-to-0.75", "CLEAR, τ = 0.75", "topic overlap"),
    ("clear-cos-0.75", "CLEAR, τ = 0.75 (paper)", "cosine similarity"),
    ("clear-corr-auto", "CLEAR, shoal's variant, label-free stable τ per mission ({variant})",
     "correlation of lifted descriptors"),
    ("clear-corr-0.5", "CLEAR, shoal's matching: τ = 0.5 ({variant})", "correlation of lifted descriptors"),
    ("flowback", "shoal's matching + team topics flow back, robots re-infer their cells", "correlation of lifted descriptors"),
    ("lda", "scikit-learn LDA per robot, fused by shoal's matching", "correlation of lifted descriptors"),
    ("single", "Single robot", "—"),
    ("single-merged", "Single robot, own topics merged", "correlation of lifted descriptors"),
    ("lda-single", "scikit-learn LDA, single robot", "—"),
]
SINGLE_ROWS = ("single", "single-merged", "lda-single")


def table1(results: dict) -> str:
    """Markdown table: one row per method, mean (std) AMI at the largest robot count, one column per dataset."""
    names = list(results["datasets"])
    head = "| method | similarity / distance | " + " | ".join(f"{n} (AMI, {_n_max(results, n)} robots)" for n in names)
    lines = [head + " |", "|---|---|" + "---|" * len(names)]
    for key, row, metric in ROWS:
        cells = []
        for n in names:
            d = results["datasets"][n]
            if key in SINGLE_ROWS:
                v = d.get(key)
            else:
                per_n = d["ami"].get(key, {})
                v = per_n.get(str(_n_max(results, n))) if per_n else None
            cells.append("—" if v is None else f"{v['mean']:.3f} ({v.get('std', 0.0):.3f})")
        if any(c != "—" for c in cells):
            mark = " **(recommended)**" if key == results.get("recommended") else ""
            row = row.format(variant=describe_variant(FusionConfig()))
            lines.append(f"| {row}{mark} | {metric} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def describe_variant(c: FusionConfig) -> str:
    parts = ([f"{c.weighting} descriptors"] if c.weighting != "none" else []) + (["own-topic merge"] if c.merge_own else [])
    return ", ".join(parts) or "plain descriptors"


def _n_max(results: dict, name: str) -> int:
    ami = results["datasets"][name]["ami"]
    return max((int(n) for per_n in ami.values() for n in per_n), default=0)


def write_results(results: dict, out: Path) -> None:
    atomic_write(out / "results.json", lambda p: p.write_text(json.dumps(results, indent=1)))
    atomic_write(out / "table1.md", lambda p: p.write_text(table1(results)))
