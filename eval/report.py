"""Writing the experiment's outputs: results.json and the Table I layout."""
from __future__ import annotations

import json
from pathlib import Path

from data.atomic_files import atomic_write
from eval.methods import REGISTRY, FusionConfig, get


def table1(results: dict) -> str:
    """Markdown table: one row per method, mean (std) AMI at the largest robot count, one column per dataset."""
    names = list(results["datasets"])
    head = "| method | similarity / distance | " + " | ".join(f"{n} (AMI, {_n_max(results, n)} robots)" for n in names)
    lines = [head + " |", "|---|---|" + "---|" * len(names)]
    extra = {k for d in results["datasets"].values() for k in d["ami"]} - {m.name for m in REGISTRY}
    for method in list(REGISTRY) + [get(k) for k in sorted(extra)]:
        key, row, metric = method.name, method.row, method.measure
        cells = []
        for n in names:
            d = results["datasets"][n]
            if not method.in_trials:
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
    parts = (([f"{c.weighting} descriptors"] if c.weighting != "none" else []) + (["own-topic merge"] if c.merge_own else [])
             + (["interleaved labels merged"] if c.interleave_threshold > 0 else []))
    return ", ".join(parts) or "plain descriptors"


def _n_max(results: dict, name: str) -> int:
    ami = results["datasets"][name]["ami"]
    return max((int(n) for per_n in ami.values() for n in per_n), default=0)


def write_results(results: dict, out: Path) -> None:
    atomic_write(out / "results.json", lambda p: p.write_text(json.dumps(results, indent=1)))
    atomic_write(out / "table1.md", lambda p: p.write_text(table1(results)))
