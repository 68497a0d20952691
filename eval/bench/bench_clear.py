"""Benchmark clear.match: against the reference's Python port at n ≈ 2000, wall time against n on both paths
(and, side by side, another checkout's `clear`), and greedy vs Hungarian assignment quality.

    python eval/bench/bench_clear.py --reference REF/CLEAR_Python --compare OLD     # every table
    python eval/bench/bench_clear.py --sizes 1000 20000 --skip-quality --skip-reference
REF/CLEAR_Python: the reference's port (mit-acl/clear, branch `python`; GPL-3, never copied here), e.g.
`git -C clear show python:CLEAR_Python/CLEAR.py > REF/CLEAR_Python/CLEAR.py` and the same for util.py.
OLD: the root of another shoal checkout (e.g. `git worktree add OLD <rev>`), timed with the same problems.
Every timing runs in a fresh subprocess (one warm-up call, then the best of `--repeats` runs, more for a solve
under a second) so its peak RSS and imports are its own.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parents[2]  # this checkout's root: its `clear` is the one timed
_DENSE_MAX = 4000  # a dense n×n float64 graph beyond this is itself gigabytes
# (views, objects, probability a view sees an object, fraction of links flipped): n ≈ 2000 each; the last two are
# large universes (~200 objects) at 1 % noise, the problem of issue 35: many components of many sizes
_REFERENCE_PROBLEMS = [(200, 120, 0.085, 0.1), (200, 120, 0.085, 0.3), (100, 200, 0.1, 0.2), (200, 40, 0.25, 0.2),
                      (200, 20, 0.5, 0.3), (100, 200, 0.1, 0.01), (200, 200, 0.05, 0.01)]
_LARGE_UNIVERSE = [spec for spec in _REFERENCE_PROBLEMS if spec[1] >= 200]   # `--problems large`: ~200 objects


def problem(spec: dict):
    """The graph, view sizes and truth of one problem spec (built the same way in every subprocess)."""
    import clear
    if spec["kind"] == "dense":
        return clear.permutation_problem(spec["views"], spec["objects"], obs_prob=spec["obs"], flip=spec["flip"],
                                         seed=0)
    return clear.sparse_permutation_problem(spec["n"] // 20, 20, 40, degree=10, flip=0.1, seed=0)


def time_one(spec: dict, solver: str, repeats: int) -> dict:
    """Best of `repeats` calls of one solver ("reference" or a clear.match method) on one problem."""
    import clear
    a, sizes, truth = problem(spec)
    if solver == "reference":
        import CLEAR as reference  # noqa: N813 — the port's own module name
        a = a.toarray() if hasattr(a, "toarray") else a
        call = lambda: reference.CLEAR(a.copy(), np.array(sizes), len(sizes))[1].argmax(axis=1)
    else:
        inp = a.toarray() if solver == "dense" and hasattr(a, "toarray") else a
        call = lambda: clear.match(inp, sizes, method=solver).labels
    labels = call()   # warm-up: first-call costs (lazy imports, allocator) are not the solver's
    seconds, spent, runs = float("inf"), 0.0, 0
    # (this loop is not shared with bench_gpu: the file runs alone in another checkout's interpreter, --compare)
    while runs < repeats or (spent < 1.0 and runs < 200):   # millisecond solves: enough runs for a stable best
        start = time.perf_counter()
        labels = call()
        took = time.perf_counter() - start
        seconds, spent, runs = min(seconds, took), spent + took, runs + 1
    return {"seconds": seconds, "f1": clear.pairwise_scores(labels, truth)["f1"], "m": int(len(set(labels.tolist()))),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _in_subprocess(spec: dict, solver: str, args, root: Path = _HERE) -> dict:
    """time_one in a fresh interpreter that imports `clear` from `root` (and the reference from its folder)."""
    path = [str(root)] + ([str(Path(args.reference).resolve())] if solver == "reference" else [])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path), OMP_NUM_THREADS=str(args.threads),
               OPENBLAS_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    # this file is loaded by path: `import eval.bench_clear` would find the other checkout's
    code = (f"import json, sys, torch, importlib.util as iu; torch.set_num_threads({args.threads}); "
            f"spec = iu.spec_from_file_location('bench_clear_here', {__file__!r}); mod = iu.module_from_spec(spec); "
            f"spec.loader.exec_module(mod); "
            f"print(json.dumps(mod.time_one(json.loads(sys.argv[1]), {solver!r}, {args.repeats})))")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True, text=True, env=env,
                         cwd=root)
    if out.returncode:
        raise RuntimeError(f"{solver} on {spec} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _reference_table(args) -> None:
    compare = Path(args.compare).resolve() if args.compare else None
    print(f"| views × objects (p seen), flipped | n | reference s | dense s | sparse s | auto s | reference / auto "
          f"| F1 ref / auto |" + (" compare auto s | reference / compare |" if compare else "") +
          f"   ({args.threads} threads)")
    print("|---|---|---|---|---|---|---|---|" + ("---|---|" if compare else ""))
    ratios = []
    for views, objects, obs, flip in (_LARGE_UNIVERSE if args.problems == "large" else _REFERENCE_PROBLEMS):
        spec = {"kind": "dense", "views": views, "objects": objects, "obs": obs, "flip": flip}
        n = len(problem(spec)[2])
        rows = {s: _in_subprocess(spec, s, args) for s in ("reference", "dense", "sparse", "auto")}
        ratio = rows["reference"]["seconds"] / rows["auto"]["seconds"]
        ratios.append(ratio)
        t = {s: f"{r['seconds']:.3f}" for s, r in rows.items()}
        line = (f"| {views} × {objects} ({obs}), {flip} | {n} | {t['reference']} | {t['dense']} | {t['sparse']} | "
                f"{t['auto']} | {ratio:.1f}× | {rows['reference']['f1']:.3f} / {rows['auto']['f1']:.3f} |")
        if compare:
            c = _in_subprocess(spec, "auto", args, root=compare)
            line += f" {c['seconds']:.2f} | {rows['reference']['seconds'] / c['seconds']:.1f}× |"
        print(line, flush=True)
    print(f"\ngeometric mean reference / auto: {np.exp(np.mean(np.log(ratios))):.1f}×, least {min(ratios):.1f}×")


def _timing_table(args) -> None:
    compare = Path(args.compare).resolve() if args.compare else None
    head = "| n | dense s | sparse s | auto s | sparse peak RSS MB | m | F1 |" + (" compare auto s | auto / compare |"
                                                                             if compare else "")
    print(head + f"   ({args.threads} threads)")
    print("|" + "---|" * (head.count("|") - 1))
    for n in args.sizes:
        spec = {"kind": "sparse", "n": n}
        rows = {s: _in_subprocess(spec, s, args) for s in ("dense", "sparse", "auto") if s != "dense" or n <= _DENSE_MAX}
        d = f"{rows['dense']['seconds']:.2f}" if "dense" in rows else "–"
        s, a = rows["sparse"], rows["auto"]
        line = f"| {n} | {d} | {s['seconds']:.2f} | {a['seconds']:.2f} | {s['peak_rss_mb']:.0f} | {a['m']} | {a['f1']:.3f} |"
        if compare:
            c = _in_subprocess(spec, "auto", args, root=compare)
            line += f" {c['seconds']:.2f} | {a['seconds'] / c['seconds']:.2f} |"
        print(line, flush=True)


def quality_table(flips, seeds: int) -> None:
    """Mean pairwise precision/recall/F1 over `seeds` problems of 10 views, 20 objects, 70 % observed."""
    import clear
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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", help="folder holding the reference's CLEAR.py and util.py (branch python)")
    ap.add_argument("--compare", help="root of another shoal checkout to time beside this one")
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 500, 1000, 2000, 4000, 10000, 20000])
    ap.add_argument("--problems", choices=("all", "large"), default="all",
                    help="reference problems: all, or only the large universes (~200 objects)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--flips", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.4])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--skip-quality", action="store_true")
    args = ap.parse_args(argv)
    if args.reference and not args.skip_reference:
        if not (Path(args.reference) / "CLEAR.py").is_file():
            ap.error(f"--reference {args.reference}: no CLEAR.py there (see the module docstring)")
        _reference_table(args)
        print()
    if not args.skip_timing:
        _timing_table(args)
        print()
    if not args.skip_quality:
        quality_table(args.flips, args.seeds)


if __name__ == "__main__":
    main()
