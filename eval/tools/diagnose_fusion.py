"""What limits the fused map? Label-reading diagnostics — they explain, they never choose settings.

    python eval/tools/diagnose_fusion.py --dataset datasets/env1-paper [--robots 12] [--K 16]

For the first N robots of a trained dataset (runs reused from eval/tools/experiment.py) it prints the AMI of:
  * no matching        every robot's topics kept apart (the floor);
  * the recommended    clear-corr-auto, with its number of global labels;
  * oracle matching    each robot topic sent to the ground-truth class most of its cells hold: the best any
                       topic-level matching can do with these local maps (topics that mix classes stay mixed);
  * the single robot   one model over every stream.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from eval.fusion import fuse_snapshots
from eval.groundtruth import ground_truth_for
from eval.methods import RECOMMENDED, FusionConfig
from eval.metrics import CellGroundTruth, score_map
from eval.runcache import RunConfig, train_dataset
from train.snapshot import Snapshot


def _robot_topic_cells(snaps: list[Snapshot]) -> tuple[np.ndarray, np.ndarray]:
    """Every robot's cells with a label unique to (robot, local topic)."""
    ids = np.concatenate([s.local_map.cell_ids for s in snaps])
    labels = np.concatenate([r * (s.descriptor.num_topics + 1) + s.local_map.labels() for r, s in enumerate(snaps)])
    return ids, labels


def oracle_labels(ids: np.ndarray, topics: np.ndarray, gt: CellGroundTruth) -> np.ndarray:
    """Each (robot, topic) → the majority ground-truth class of its labelled cells (its own id if none)."""
    cls = gt.lookup(ids)
    out = topics.copy() + int(cls.max()) + 1
    for t in np.unique(topics):
        sel = topics == t
        known = cls[sel][cls[sel] >= 0]
        if len(known):
            out[sel] = np.bincount(known).argmax()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--robots", type=int, default=12)
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    ap.add_argument("--K", type=int, default=None, help="topics per robot (default: the model's default)")
    a = ap.parse_args(argv)
    cfg = RunConfig(run_root=a.runs).with_topics(a.K)
    runs = train_dataset(a.dataset, cfg, progress=lambda s: None)
    gt = ground_truth_for(a.dataset, runs, cfg, progress=lambda s: None)
    snaps = [runs.final[s] for s in sorted(runs.final)[:a.robots]]
    ids, topics = _robot_topic_cells(snaps)
    fused = fuse_snapshots(snaps, RECOMMENDED, FusionConfig())
    rows = [("no matching (topics kept apart)", score_map(ids, topics, gt).ami, len(np.unique(topics))),
            (f"{RECOMMENDED}", score_map(fused.cell_ids, fused.labels, gt).ami, fused.num_labels),
            ("oracle topic → class matching", score_map(ids, oracle_labels(ids, topics, gt), gt).ami, None)]
    s = runs.single
    rows.append(("single robot", score_map(s.local_map.cell_ids, s.local_map.labels(), gt).ami,
                 len(np.unique(s.local_map.labels()))))
    print(f"{runs.name}, {len(snaps)} robots | AMI | labels")
    for name, ami, n in rows:
        print(f"{name:34s} | {ami:.3f} | {'' if n is None else n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
