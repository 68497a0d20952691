"""Measure the per-robot model's levers on TRAINING worlds: each variant is the default robot configuration with some
fields overridden; every robot of each dataset is trained with it (runs cached like the experiment's) and scored.

    python eval/tools/ablate_model.py --dataset datasets/train-env1 datasets/train-env1-photo \
        --variant default --variant log1p-input model.input_norm=log1p --variant no-border words.border_px=0

Columns, at all robots of a dataset: mean per-robot AMI; the viewing leak (mean over robots of AMI(topic,
word-total octile), and the same for the ground-truth class); the recommended matching; the flow-back row.
Labels score and explain; the defaults are set by hand from this table, never from an evaluation world.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from data.config_dicts import apply_overrides
from eval.groundtruth import ground_truth_for
from eval.methods import FLOWBACK, RECOMMENDED, FusionConfig, TeamInputs
from eval.metrics import leak_summary, score_map
from eval.protocol import score_method
from eval.runcache import RunConfig, team_documents, train_dataset
from eval.tasks import add_scheduler_argument, log


def score_variant(ds: Path, cfg: RunConfig) -> list[float]:
    runs = train_dataset(ds, cfg, progress=log, with_single=False)
    gt = ground_truth_for(ds, runs, cfg, progress=log)
    snaps = runs.final
    docs = {s: team_documents(runs.run_dir(s), snap, cfg) for s, snap in snaps.items()}
    team = TeamInputs(snaps, docs, smoothing=cfg.robot.model.team_label_smoothing)
    every = sorted(snaps)
    per_robot = np.mean([score_map(s.local_map.cell_ids, s.local_map.labels(), gt).ami for s in snaps.values()])
    leak = leak_summary(snaps.values(), gt)
    return [float(per_robot), leak["topic"], leak["class"],
            score_method(team, every, RECOMMENDED, gt, FusionConfig()), score_method(team, every, FLOWBACK, gt, FusionConfig())]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", type=Path, required=True)
    ap.add_argument("--variant", nargs="+", action="append", required=True, metavar="NAME [KEY=VALUE ...]",
                    help="a name and RobotConfig overrides as --set takes them, e.g. no-border words.border_px=0")
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    add_scheduler_argument(ap)
    a = ap.parse_args(argv)
    base = RunConfig(run_root=a.runs, scheduler=a.scheduler)
    variants = []
    for name, *sets in a.variant:
        try:
            variants.append((name, replace(base, robot=apply_overrides(base.robot, sets))))
        except ValueError as e:
            ap.error(f"variant {name}: {e}")
    cols = ["robot AMI", "leak topic", "leak class", RECOMMENDED, FLOWBACK]
    table = {name: [score_variant(ds, cfg) for ds in a.dataset] for name, cfg in variants}
    print("| variant | dataset | " + " | ".join(cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for name, rows in table.items():
        for ds, row in zip(a.dataset, rows):
            print(f"| {name} | {ds.name} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
        print(f"| {name} | **mean** | " + " | ".join(f"{v:.3f}" for v in np.mean(rows, axis=0)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
