"""The paper's evaluation protocol on datasets in the shoal-rgbd/1 format.

python eval/experiment.py --dataset DIR [DIR ...] --trials 10 --out REPORT
Trains each robot once (runs and words cached, so a rerun resumes), runs the single-robot baseline, then fuses random
robot subsets with every method per trial, and writes results.json, table1.md and figures 4–6.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write
from eval.fusion import METHODS, RECOMMENDED, fuse_snapshots, parse_method
from eval.figures import plot_ami_vs_frames, plot_ami_vs_robots, plot_maps
from eval.metrics import CellGroundTruth, score_map
from eval.protocol import ProtocolConfig, frames_seen, run_trial, single_scores, summarise_trials, timeline
from eval.report import write_results
from eval.runs import RunConfig, code_version, exchange_bytes, ground_truth_for, train_dataset
from train.snapshot import Snapshot


@dataclass
class ExperimentConfig:
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    runs: RunConfig = field(default_factory=RunConfig)
    timeline_methods: tuple[str, ...] = (RECOMMENDED, "clear-cos-0.75", "hungarian-l2", "id")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def evaluate_dataset(dataset: Path, out: Path, cfg: ExperimentConfig) -> tuple[str, dict]:
    """Everything for one dataset: trained runs → trials → summary dict (the results.json entry)."""
    runs = train_dataset(dataset, cfg.runs, progress=log)
    gt = ground_truth_for(dataset, runs, cfg.runs, progress=log)
    name = runs.name
    out.mkdir(parents=True, exist_ok=True)
    # Finished trials, so an interrupted experiment resumes; keyed by the runs, the protocol and the matching and
    # scoring code, so a change to any of them starts the trials afresh.
    key = hashlib.sha256(repr((runs.root.name, cfg.protocol, code_version(("clear", "eval")))).encode()).hexdigest()[:10]
    partial = out / f".partial-{name}-{key}.json"
    done = load_partial(partial)
    for trial in range(cfg.protocol.trials):
        if str(trial) in done:
            continue
        t0 = time.time()
        done[str(trial)] = run_trial(runs.final, gt, trial, cfg.protocol)
        atomic_write(partial, lambda p: p.write_text(json.dumps(done)))
        log(f"{name}: trial {trial + 1}/{cfg.protocol.trials} fused in {time.time() - t0:.1f}s")
    trials = [done[str(t)] for t in range(cfg.protocol.trials)]
    single = single_scores(runs.single, gt, cfg.protocol.fusion)
    entry = {
        "ami": summarise_trials(trials),
        "single": {"mean": single["single"], "std": 0.0},
        "single-merged": {"mean": single["single-merged"], "std": 0.0},
        "bytes_per_exchange": {m: exchange_bytes(list(runs.final.values()), m) for m in cfg.protocol.methods},
        "robots": sorted(runs.final),
        "cells_per_robot": float(np.mean([len(s.local_map.cell_ids) for s in runs.final.values()])),
    }
    figures(name, runs, gt, entry, out, cfg)
    return name, entry


def load_partial(path: Path) -> dict:
    """Trials finished by an earlier run; an unreadable file is set aside (logged), not trusted."""
    if not path.exists():
        return {}
    try:
        done = json.loads(path.read_text())
        if not isinstance(done, dict):
            raise ValueError("not a JSON object")
        return done
    except ValueError as e:
        log(f"{path}: unreadable partial results ({e}); running those trials again")
        path.replace(path.with_suffix(".corrupt"))
        return {}


def figures(name: str, runs, gt: CellGroundTruth, entry: dict, out: Path, cfg: ExperimentConfig) -> None:
    plot_ami_vs_robots(entry["ami"], {k: entry[k] for k in ("single", "single-merged")},
                       f"{name}: AMI vs robots fused", out / f"fig4_{name}.png")
    snaps = [runs.final[s] for s in sorted(runs.final)]
    fused = {m: fuse_snapshots(snaps, m, cfg.protocol.fusion) for m in cfg.protocol.methods}
    plot_maps(gt, fused, runs.cell_size, f"{name}: ground truth and fused maps ({len(snaps)} robots)", out / f"fig5_{name}.png")
    if runs.series and min(len(v) for v in runs.series.values()) > 0:
        tl = timeline(runs.series, gt, cfg.timeline_methods, cfg.protocol.fusion, progress=log)
        single_tl = {"frames": [frames_seen(s) / len(runs.series) for s in runs.single_series],
                     "ami": [score_map(s.local_map.cell_ids, s.local_map.labels(), gt).ami for s in runs.single_series]}
        entry["timeline"] = tl
        plot_ami_vs_frames(tl, single_tl, f"{name}: fused AMI vs images per robot", out / f"fig6_{name}.png")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", required=True, type=Path)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--max-robots", type=int, default=None)
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of each stream")
    ap.add_argument("--runs", type=Path, default=Path("runs"), help="where trained robot runs are cached")
    a = ap.parse_args(argv)
    for m in a.methods:  # refuse a typo before hours of training, not after
        try:
            parse_method(m)
        except ValueError as e:
            ap.error(str(e))
    cfg = ExperimentConfig(ProtocolConfig(trials=a.trials, methods=tuple(a.methods), max_robots=a.max_robots),
                           RunConfig(run_root=a.runs, max_frames=a.max_frames))
    results = {"recommended": RECOMMENDED, "datasets": {}}
    t0 = time.time()
    for d in a.dataset:
        if not (d / "dataset.json").is_file():
            print(f"error: {d} is not a shoal-rgbd dataset (no dataset.json)", file=sys.stderr)
            return 2
        name, entry = evaluate_dataset(d, a.out, cfg)
        results["datasets"][name] = entry
        write_results(results, a.out)
    results["seconds"] = round(time.time() - t0, 1)
    write_results(results, a.out)
    print((a.out / "table1.md").read_text())
    log(f"wrote {a.out}/results.json, table1.md and figures in {results['seconds']:.0f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
