"""The flow-back fusion of a whole team, two fusion settings side by side: seconds (median of --repeats, the two
alternated so a machine's slow spell hits both) and the downlink message's bytes, on cached robot runs.

    python eval/bench/bench_fusion.py --dataset datasets/env1-small-seed0 datasets/env2-small-seed0 \
        --set colour_translation=false [--repeats 5]

`--set KEY=VALUE` (FusionConfig fields, repeatable) makes the second setting; the first is the default. The robots
are trained first where their runs are not cached (as shoal-experiment does).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from data.config_dicts import apply_overrides
from eval.fusion import fuse_with_team_topics, team_topics
from eval.matching import RECOMMENDED, FusionConfig
from eval.runcache import RunConfig, team_documents, train_dataset
from train.fleet.downlink import encode_team


def time_flowback(snaps, docs, cfgs: list[FusionConfig], repeats: int) -> list[float]:
    """Median seconds of one flow-back fusion of every robot under each setting, the settings alternated."""
    times = [[] for _ in cfgs]
    for _ in range(repeats):
        for t, cfg in zip(times, cfgs):
            t0 = time.perf_counter()
            fuse_with_team_topics(snaps, docs, RECOMMENDED, cfg)
            t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in times]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, nargs="+", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a FusionConfig field of the second setting (repeatable)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    a = ap.parse_args(argv)
    if not a.set or a.repeats < 1:
        ap.error("give the second setting with --set KEY=VALUE, and --repeats ≥ 1")
    cfgs = [FusionConfig(), apply_overrides(FusionConfig(), a.set)]
    rc = RunConfig(run_root=a.runs)
    print(f"| world | robots | default, s | {' '.join(a.set)}, s | ratio | downlink bytes, default → other |")
    print("|---|---|---|---|---|---|")
    for ds in a.dataset:
        runs = train_dataset(ds, rc, progress=lambda *_: None, with_single=False)
        streams = sorted(runs.final)
        snaps = [runs.final[s] for s in streams]
        docs = [team_documents(runs.root / s, runs.final[s], rc) for s in streams]
        t = time_flowback(snaps, docs, cfgs, a.repeats)
        size = [len(encode_team(team_topics(snaps, RECOMMENDED, c), "bench")) for c in cfgs]
        print(f"| {ds.name} | {len(snaps)} | {t[0]:.2f} | {t[1]:.2f} | {t[1] / t[0]:.2f}× "
              f"| {size[0]:,} → {size[1]:,} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
