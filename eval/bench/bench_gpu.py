"""The device setting's benchmark: a robot's frames/s and CLEAR at n ≈ 2,000 on the CPU and on the GPU, side by side.

    python eval/bench/bench_gpu.py [--frames 300] [--warmup 40] [--width 320 --height 240] [--threads 1]
                                   [--out reports/gpu.json]

Robot: one robot online (words with no cache, cells, model steps, its snapshots and checkpoints) over the first
frames of the `paper` world, rendered before the clock starts, once with device=cpu and once with device=cuda;
frames/s over the frames after --warmup (CUDA's start, the CNN's load). CLEAR: clear.match on bench_clear's first
n ≈ 2,000 problem and on a mission-sized one (8 robots × 16 topics), each path (dense, sparse, auto) on each
device, best of --repeats with the copy to the device and the labels back included, and its F1 against the truth.
Without a GPU the cuda column says so and only the CPU is measured.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]   # this checkout: its `clear` is the one timed

# (views, objects, probability a view sees an object, fraction of links flipped): bench_clear's first n ≈ 2,000
# problem, and a fusion's size (8 robots of 16 topics, most terrains seen by most robots)
_CLEAR_PROBLEMS = {"200 views × 120": (200, 120, 0.085, 0.1), "8 views × 16": (8, 16, 0.9, 0.1)}
_PATHS = ("dense", "sparse", "auto")


class _ClockedFrames:
    """Pre-rendered frames, noting when the robot asks for each one (the robot's time is between the asks)."""

    def __init__(self, frames: list):
        self.frames, self.asked = frames, []

    def __iter__(self):
        for f in self.frames:
            self.asked.append(time.perf_counter())
            yield f


def _robot_row(frames: list, vocab, device: str, warmup: int) -> dict:
    """One robot over `frames` on `device`: frames/s after `warmup` frames, and the map it ends with."""
    from models.words import WordsConfig
    from train.config import RobotConfig, TrainConfig
    from train.online import run_robot
    cfg = RobotConfig(words=WordsConfig(cache_dir=""), train=TrainConfig(progress=False), device=device)
    clocked = _ClockedFrames(frames)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        snap = run_robot(clocked, cfg, Path(tmp) / "run", vocab=vocab)
        total = time.perf_counter() - t0
    asked = clocked.asked
    return {"frames_per_s": (len(asked) - 1 - warmup) / (asked[-1] - asked[warmup]), "total_s": total,
            "cells": int(len(snap.local_map.cell_ids)), "topics_used": int(snap.extra["topics_used"])}


def _clear_row(spec: tuple, path: str, device: str, repeats: int) -> dict:
    """Best of `repeats` clear.match calls (numpy graph in, labels back on the host), after one warm-up call."""
    import clear
    views, objects, obs, flip = spec
    a, sizes, truth = clear.permutation_problem(views, objects, obs_prob=obs, flip=flip, seed=0)

    def call():
        return clear.match(a, sizes, method=path, device=device).labels.cpu()
    labels = call()
    best, spent, runs = float("inf"), 0.0, 0
    while runs < repeats or (spent < 1.0 and runs < 100):   # millisecond solves: enough runs for a stable best
        t = time.perf_counter()
        labels = call()
        took = time.perf_counter() - t
        best, spent, runs = min(best, took), spent + took, runs + 1
    return {"seconds": best, "n": int(len(truth)), "f1": float(clear.pairwise_scores(labels, truth)["f1"])}


def _clear_table(devices: list[str], repeats: int) -> dict:
    return {name: {p: {d: _clear_row(spec, p, d, repeats) for d in devices} for p in _PATHS}
            for name, spec in _CLEAR_PROBLEMS.items()}


def _clear_in_subprocess(threads: int, repeats: int) -> dict:
    """clear_table in a fresh interpreter whose BLAS and OpenMP pools hold `threads` threads: they are sized when
    torch and scipy load, so this process cannot change its own (unset, dense CLEAR ran 7× slower here)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads), PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-m", "eval.bench.bench_gpu", "--clear-json", "--threads", str(threads),
                          "--repeats", str(repeats)], capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(f"the CLEAR timings failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def cell(row: dict | None, key: str, fmt: str) -> str:
    return "–" if row is None else format(row[key], fmt)


def ratio(cpu: dict, gpu: dict | None, key: str, higher_is_faster: bool) -> str:
    if gpu is None:
        return "–"
    r = gpu[key] / cpu[key] if higher_is_faster else cpu[key] / gpu[key]
    return f"{r:.1f}× faster" if r >= 1 else f"{1 / r:.1f}× slower"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=40, help="first frames left out of frames/s")
    ap.add_argument("--width", type=int, default=320, help="camera width in pixels (the simulated camera's: 320)")
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--threads", type=int, default=1, help="torch and BLAS threads for CLEAR (a robot keeps its "
                    "own: 1); more only pay on a quiet machine")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-robot", action="store_true")
    ap.add_argument("--skip-clear", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--clear-json", action="store_true", help=argparse.SUPPRESS)   # the CLEAR subprocess
    a = ap.parse_args(argv)
    if a.frames < a.warmup + 10:
        ap.error(f"--frames must be at least --warmup + 10 ({a.warmup + 10})")
    cuda = torch.cuda.is_available()
    devices = ["cpu"] + (["cuda"] if cuda else [])
    if a.clear_json:
        torch.set_num_threads(a.threads)
        print(json.dumps(_clear_table(devices, a.repeats)))
        return
    gpu = torch.cuda.get_device_name(0) if cuda else "absent (torch sees no CUDA GPU): the cuda column is not measured"
    print(f"torch {torch.__version__} (CUDA build {torch.version.cuda or 'none'}); GPU: {gpu}")
    rows: dict = {"torch": torch.__version__, "gpu": torch.cuda.get_device_name(0) if cuda else None, "robot": {},
                  "clear": {}}
    lines = []
    if not a.skip_robot:
        from data.render import RenderConfig
        from data.simulate import simulate_streams
        from data.world import WorldConfig
        stream = simulate_streams(WorldConfig(env=1, preset="paper", seed=1001), frames=-(-a.frames // 12),
                                  render_cfg=RenderConfig(width=a.width, height=a.height), single_robot=True)["r00"]
        from train.vocab import training_vocabulary
        frames, vocab = [stream.frame(i) for i in range(a.frames)], training_vocabulary()
        rows["robot"] = {d: _robot_row(frames, vocab, d, a.warmup) for d in devices}
        cpu, dev = rows["robot"]["cpu"], rows["robot"].get("cuda")
        lines.append(f"| robot frames/s ({a.frames} frames {a.width}×{a.height}, after {a.warmup}) | "
                     f"{cpu['frames_per_s']:.1f} | {cell(dev, 'frames_per_s', '.1f')} | "
                     f"{ratio(cpu, dev, 'frames_per_s', True)} |")
        lines.append(f"| robot cells / topics used at the end | {cpu['cells']} / {cpu['topics_used']} | "
                     + ("–" if dev is None else f"{dev['cells']} / {dev['topics_used']}") + " | |")
    if not a.skip_clear:
        rows["clear"] = _clear_in_subprocess(a.threads, a.repeats)
        for name in _CLEAR_PROBLEMS:
            for p in _PATHS:
                cpu, dev = rows["clear"][name][p]["cpu"], rows["clear"][name][p].get("cuda")
                lines.append(f"| CLEAR {name} (n = {cpu['n']}), {p}: s (F1) | {cpu['seconds']:.3f} ({cpu['f1']:.3f}) | "
                             + ("–" if dev is None else f"{dev['seconds']:.3f} ({dev['f1']:.3f})")
                             + f" | {ratio(cpu, dev, 'seconds', False)} |")
    print(f"| what | cpu | cuda | cuda against cpu |   (CLEAR: {a.threads} threads)")
    print("|---|---|---|---|")
    print("\n".join(lines))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
