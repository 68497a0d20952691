"""Writing the experiment's outputs: results.json and the Table I layout."""
from __future__ import annotations

import json
import re
import subprocess
import time
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write
from eval.methods import REGISTRY, FusionConfig, get
from eval.metrics import error_ratio

ROOT = Path(__file__).resolve().parents[1]
BEST_SINGLE = ("single-merged", "single-merged-smoothed")   # the single robot a team's error ratio divides by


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
            row = row.format(variant=_describe_variant(FusionConfig()))
            lines.append(f"| {row}{mark} | {metric} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def quality_table(results: dict) -> str:
    """Markdown table per world: the recommended team's error ÷ its best single robot's, and the speckle of the
    team's map of every robot and of that single robot's map (all pairs / along / across the tracks); "" when no
    world reports them (older results)."""
    worlds = {n: d for n, d in results["datasets"].items() if d.get("speckle") or d.get("error_ratio")}
    if not worlds:
        return ""
    team = results.get("recommended", "flowback")
    lines = [f"Team against one robot: 1 − AMI of `{team}` ÷ that of the better single robot, and speckle: of the "
             "neighbouring cell pairs of one true class, the share whose labels differ in the map of every robot "
             "(all / along / across the robots' tracks).", "",
             f"| world | error ratio (÷ single robot) | speckle, {team} | speckle, single robot |", "|---|---|---|---|"]
    for n, d in worlds.items():
        ratio = d.get("error_ratio") or {}
        single = ratio.get("single", "single-merged-smoothed")
        r = ratio.get("ratio")
        cells = ["—" if r is None else f"{r:.2f} ({single})",
                 _speckle_cell(d.get("speckle", {}).get(team)), _speckle_cell(d.get("speckle", {}).get(single))]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _speckle_cell(s: dict | None) -> str:
    if not s:
        return "—"
    return " / ".join("—" if s.get(k) is None else f"{s[k]:.3f}" for k in ("all", "along", "across"))


def _describe_variant(c: FusionConfig) -> str:
    parts = (([f"{c.weighting} descriptors"] if c.weighting != "none" else []) + (["own-topic merge"] if c.merge_own else [])
             + (["interleaved labels merged"] if c.interleave_threshold > 0 else []))
    return ", ".join(parts) or "plain descriptors"


def _n_max(results: dict, name: str) -> int:
    ami = results["datasets"][name]["ami"]
    return max((int(n) for per_n in ami.values() for n in per_n), default=0)


def write_results(results: dict, out: Path) -> None:
    atomic_write(out / "results.json", lambda p: p.write_text(json.dumps(results, indent=1)))
    atomic_write(out / "table1.md", lambda p: p.write_text(tables(results)))


def tables(results: dict) -> str:
    """table1.md: Table I, then the team-against-one-robot and speckle table where the results carry it."""
    return "\n".join(t for t in (table1(results), quality_table(results)) if t)


def provenance(command: str) -> dict:
    """What made a results.json: the command, this checkout's commit (+ "-dirty" with uncommitted changes), the date."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"command": command, "commit": commit + ("-dirty" if dirty else ""),
            "date": time.strftime("%Y-%m-%d", time.gmtime())}


# --- results tables for the docs, written from the results ----------------------------------------------------------
# Table I of Jamieson et al., ICRA 2021 (12 robots, mean AMI): the rows shoal reproduces
_PAPER_TABLE_I = {"id": (0.117, 0.078), "hungarian-l2": (0.313, 0.253), "clear-cos-0.75": (0.384, 0.406),
                 "single": (0.344, 0.382)}


def _at_max(d: dict, name: str, n: int) -> float | None:
    v = d.get(name) if get(name).single else d["ami"].get(name, {}).get(str(n))
    return None if v is None else v["mean"]


def _paper_table(results: dict) -> str:
    """The paper's Table I rows beside shoal's on its two worlds (env1-paper*, env2-paper*), and shoal's recommended
    row."""
    worlds = {e: next((n for n in results["datasets"] if n.startswith(f"env{e}-paper")), None) for e in (1, 2)}
    head = "| method | " + " | ".join(f"Env {e} paper | Env {e} shoal ({n})" for e, n in worlds.items() if n) + " |"
    lines = [head, "|---|" + "---|---|" * sum(1 for n in worlds.values() if n)]
    for name in list(_PAPER_TABLE_I) + [results.get("recommended", "flowback")]:
        cells = []
        for e, n in worlds.items():
            if n:
                v = _at_max(results["datasets"][n], name, _n_max(results, n))
                paper = _PAPER_TABLE_I.get(name, (None, None))[e - 1]
                cells += ["—" if paper is None else f"{paper:.3f}", "—" if v is None else f"{v:.3f}"]
        m = get(name)
        label = m.row.format(variant=_describe_variant(FusionConfig())) + ("" if m.measure == "—" else f", {m.measure}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_SEED_ROWS = ("single", "single-merged", "single-merged-smoothed", "lda", "lda-single")   # beside the recommended row


def seeds_table(group: dict[str, dict]) -> str:
    """The headline rows at the largest robot count as mean ± std (numpy's, ddof 0) over reports of the same worlds,
    one per training seed of the robots, and the error ratio on those means: claims that survive another seed."""
    reports = list(group.values())
    worlds = [n for n in reports[0]["datasets"] if all(n in r["datasets"] for r in reports)]
    rows = (reports[0].get("recommended", "flowback"),) + _SEED_ROWS
    lines = ["| method | " + " | ".join(worlds) + " |", "|---|" + "---|" * len(worlds)]
    means: dict = {}
    for name in rows:
        cells = []
        for w in worlds:
            vals = [v for r in reports if (v := _at_max(r["datasets"][w], name, _n_max(r, w))) is not None]
            means[name, w] = float(np.mean(vals)) if len(vals) == len(reports) else None
            cells.append("—" if means[name, w] is None else f"{means[name, w]:.3f} ± {np.std(vals):.3f}")
        if any(c != "—" for c in cells):
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    ratios = [error_ratio(means[rows[0], w], [means[m, w] for m in BEST_SINGLE if means[m, w] is not None])
              if means[rows[0], w] is not None else None for w in worlds]
    lines.append(f"| error ratio, {rows[0]} ÷ single robot (on the means) | "
                 + " | ".join("—" if r is None else f"{r:.2f}" for r in ratios) + " |")
    return f"Mean ± std over {len(reports)} training seeds ({', '.join(group)}):\n\n" + "\n".join(lines) + "\n"


def seed_groups(reports: dict[str, dict]) -> dict[str, dict[str, dict]]:
    """Reports named BASE-train<K> (one per training seed K of the robots), by BASE, where a BASE has two or more."""
    groups: dict[str, dict[str, dict]] = {}
    for name, res in reports.items():
        if (m := re.fullmatch(r"(.+)-train(\d+)", name)):
            groups.setdefault(m.group(1), {})[name] = res
    return {b: g for b, g in groups.items() if len(g) >= 2}


def _headed(results: dict, table: str) -> str:
    p = results.get("provenance", {})
    return (f"`{p.get('command', '(command not recorded)').strip()}` · commit `{p.get('commit', '?')}` · "
            f"{p.get('date', '?')}\n\n{table}")


def results_page(reports: dict[str, dict]) -> str:
    """docs/results.md: every report's Table I (and the paper's beside it where both environments are there)."""
    out = ["# Results", "", "Written by `shoal-results` from `reports/*/results.json`; mean AMI (std over trials) at "
           "the largest robot count. Do not edit by hand.", ""]
    for name, res in reports.items():
        out += [f"## {name}", "", _headed(res, tables(res))]
        if all(any(n.startswith(f"env{e}-paper") for n in res["datasets"]) for e in (1, 2)):
            out += ["Beside the paper's Table I:", "", _paper_table(res)]
    for base, group in seed_groups(reports).items():
        out += [f"## {base}, over training seeds", "", seeds_table(group)]
    return "\n".join(out)


def fill_blocks(text: str, reports: dict[str, dict]) -> str:
    """Each `<!-- results NAME KIND -->` … `<!-- /results -->` block filled with report NAME's table (KIND:
    table1 or paper); a block naming a missing report is an error, not a stale table."""
    kinds = {"table1": table1, "paper": _paper_table}

    def fill(m: re.Match) -> str:
        name, kind = m.group(1), m.group(2)
        if name not in reports or kind not in kinds:
            raise ValueError(f"results block {name} {kind}: no reports/{name}/results.json or unknown kind")
        return f"{m.group(0).split(chr(10))[0]}\n{_headed(reports[name], kinds[kind](reports[name]))}<!-- /results -->"
    return re.sub(r"<!-- results (\S+) (\S+) -->\n.*?<!-- /results -->", fill, text, flags=re.S)
