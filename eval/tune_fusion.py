"""Choose shoal's fusion settings on a TRAINING world (never the evaluation worlds) and print the table.

    python eval/tune_fusion.py --dataset datasets/train-env1 datasets/train-env2 [--trials 3]

Each candidate is a FusionConfig for clear-cos-auto; it is scored like the experiment (random subsets of
robots, AMI against that world's ground truth). The winner becomes FusionConfig's defaults, by hand, with this
table in the README, so the evaluation data's labels never choose anything.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from eval.experiment import log
from eval.fusion import RECOMMENDED, FusionConfig
from eval.protocol import robot_subset, score_fusion, single_scores
from eval.runs import RunConfig, ground_truth_for, train_dataset


def candidates() -> list[FusionConfig]:
    out = []
    for tau, merge, weighting in itertools.product((None, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95), (False, True),
                                                  ("none", "lift")):
        out.append(FusionConfig(auto_merge_own=merge, auto_tau=tau, weighting=weighting))
    return out


def describe(c: FusionConfig) -> str:
    tau = "valley" if c.auto_tau is None else f"{c.auto_tau:.2f}"
    return f"τ={tau:6s} merge_own={str(c.auto_merge_own):5s} weighting={c.weighting}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", type=Path, required=True)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--robots", nargs="+", type=int, default=[3, 6, 12])
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    ap.add_argument("--single", action="store_true", help="also train the single robot, for reference")
    a = ap.parse_args(argv)
    cands = candidates()
    scores = np.zeros((len(cands), len(a.dataset), len(a.robots)))
    for d, ds in enumerate(a.dataset):
        runs = train_dataset(ds, RunConfig(run_root=a.runs), progress=log, with_single=a.single)
        gt = ground_truth_for(ds, runs, RunConfig(run_root=a.runs), progress=log)
        streams = sorted(runs.final)
        for r, n in enumerate(a.robots):
            n = min(n, len(streams))
            for t in range(a.trials):
                snaps = [runs.final[s] for s in robot_subset(streams, n, t, seed=12345)]
                for c, cfg in enumerate(cands):
                    scores[c, d, r] += score_fusion(snaps, RECOMMENDED, gt, cfg) / a.trials
        for name, m in (("clear-cos-0.75", "clear-cos-0.75"), ("hungarian-l2", "hungarian-l2")):
            vals = [score_fusion([runs.final[s] for s in streams], m, gt, FusionConfig())]
            log(f"{ds.name}: reference {name} at {len(streams)} robots: {vals[0]:.3f}")
        if runs.single is not None:
            log(f"{ds.name}: reference single robot: "
                + ", ".join(f"{k} {v:.3f}" for k, v in single_scores(runs.single, gt).items()))
    mean = scores.mean(axis=(1, 2))
    print("| candidate | " + " | ".join(f"{ds.name} n={n}" for ds in a.dataset for n in a.robots) + " | mean |")
    print("|---|" + "---|" * (len(a.dataset) * len(a.robots) + 1))
    for c in np.argsort(-mean):
        cells = " | ".join(f"{v:.3f}" for v in scores[c].ravel())
        print(f"| {describe(cands[c])} | {cells} | {mean[c]:.3f} |")
    best = cands[int(np.argmax(mean))]
    print(f"best: {describe(best)}  (default now: {describe(FusionConfig())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
