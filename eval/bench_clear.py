"""Benchmark clear.match: wall time and peak memory against n (dense and sparse paths), and greedy vs
Hungarian per-view assignment quality on random permutation problems.

    python eval/bench_clear.py                 # both tables
    python eval/bench_clear.py --sizes 1000 20000 --skip-quality
Each timing runs in a fresh subprocess (best of 3) so its peak RSS is its own. Problems: views of 20 items drawn from
40 objects, each item linked to ~10 same-object items of other views, 10 % of links rewired at random.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import torch

import clear

DENSE_MAX = 4000  # a dense n×n float64 graph beyond this is itself gigabytes


def run_one(method: str, n: int, threads: int, repeats: int = 3) -> dict:
    """Best of `repeats` runs: on a shared machine the minimum is the least disturbed one."""
    torch.set_num_threads(threads)
    a, sizes, truth = clear.sparse_permutation_problem(n // 20, 20, 40, degree=10, flip=0.1, seed=0)
    inp = a.toarray() if method == "dense" else a
    seconds = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        r = clear.match(inp, sizes, method=method)
        seconds = min(seconds, time.perf_counter() - start)
    f1 = clear.pairwise_scores(r.labels, truth)["f1"]
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"method": method, "n": n, "seconds": seconds, "peak_rss_mb": rss_mb, "m": r.num_objects, "f1": f1}


def timing_table(sizes, threads: int) -> None:
    print(f"| n | dense s | sparse s | sparse peak RSS MB | m | F1 (input F1) |   ({threads} threads)")
    print("|---|---|---|---|---|---|")
    for n in sizes:
        rows = {}
        for method in ("dense", "sparse"):
            if method == "dense" and n > DENSE_MAX:
                continue
            out = subprocess.run([sys.executable, __file__, "--one", method, str(n), "--threads", str(threads)],
                                 capture_output=True, text=True, check=True)
            rows[method] = json.loads(out.stdout.strip().splitlines()[-1])
        a, _, truth = clear.sparse_permutation_problem(n // 20, 20, 40, degree=10, flip=0.1, seed=0)
        f1_in = clear.pairwise_scores(a, truth)["f1"]
        d = f"{rows['dense']['seconds']:.2f}" if "dense" in rows else "–"
        s = rows["sparse"]
        print(f"| {n} | {d} | {s['seconds']:.2f} | {s['peak_rss_mb']:.0f} | {s['m']} | {s['f1']:.3f} ({f1_in:.3f}) |",
              flush=True)


def quality_table(flips, seeds: int) -> None:
    """Mean pairwise precision/recall/F1 over `seeds` problems of 10 views, 20 objects, 70 % observed."""
    print("| flipped | input P/R/F1 | greedy P/R/F1 | hungarian P/R/F1 |")
    print("|---|---|---|---|")
    for flip in flips:
        acc = {k: [] for k in ("input", "greedy", "hungarian")}
        for seed in range(seeds):
            a, sizes, truth = clear.permutation_problem(10, 20, obs_prob=0.7, flip=flip, seed=seed)
            acc["input"].append(clear.pairwise_scores(a, truth))
            for assignment in ("greedy", "hungarian"):
                acc[assignment].append(clear.pairwise_scores(clear.match(a, sizes, assignment=assignment).labels,
                                                             truth))
        cell = lambda rs: "/".join(f"{np.mean([r[k] for r in rs]):.3f}" for k in ("precision", "recall", "f1"))
        print(f"| {flip:.2f} | {cell(acc['input'])} | {cell(acc['greedy'])} | {cell(acc['hungarian'])} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000, 10000, 20000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--flips", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.4])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--skip-quality", action="store_true")
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--one", nargs=2, metavar=("METHOD", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one[0], int(args.one[1]), args.threads)))
        return
    torch.set_num_threads(args.threads)
    if not args.skip_timing:
        timing_table(args.sizes, args.threads)
    if not args.skip_quality:
        print()
        quality_table(args.flips, args.seeds)


if __name__ == "__main__":
    main()
