"""Per-robot throughput over a long mission: time per frame and memory against frames seen, for the online robot
(words + cells + model steps + its periodic snapshots and checkpoints; word cache off) and the TorchScript onboard
path. One robot over the `paper` world's 12 parts in sequence, rendered on the fly (render time is excluded: it is
the simulator's cost, not the robot's). Targets: ≥ 10 frames/s per robot, and the time per frame at the last window
within 1.2× of the first. At every window's edges a fixed probe (the CNN on one fixed frame, excluded from the
robot's time) measures how fast the machine is then, so a ratio can be read at a steady machine speed as well.
Prints a table, writes it as JSON with --out.

    python eval/bench/bench_throughput.py [--frames 10000] [--window 100] [--out reports/throughput.json]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def memory_mb() -> tuple[float, float]:
    """(current, peak) resident memory of this process in MB (Linux /proc)."""
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return (int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024)


class TimedFrames:
    """Frames of a stream, recording when the robot asks for each one and the time spent outside the robot on it:
    rendering, and at the curve's window edges the machine-speed probe."""

    def __init__(self, stream, n: int, probe=None, probe_at=()):
        self.stream, self.n = stream, n
        self.probe, self.probe_at = probe, set(probe_at)
        self.asked, self.excluded_s, self.memory, self.probe_ms = [], [], {}, {}

    def __iter__(self):
        for i in range(self.n):
            self.asked.append(time.perf_counter())
            if i in (100, 1000, 10000) or i == self.n - 1:
                self.memory[i] = memory_mb()
            t = time.perf_counter()
            if self.probe is not None and i in self.probe_at:
                self.probe_ms[i] = self.probe()
            f = self.stream.frame(i)
            self.excluded_s.append(time.perf_counter() - t)
            yield f

    def seconds_per_frame(self) -> np.ndarray:
        """Robot time of frame i = gap between asking for frames i and i + 1, less what was excluded at frame i."""
        asked = np.asarray(self.asked)
        return np.diff(asked) - np.asarray(self.excluded_s[: len(asked) - 1])


def _cnn_probe(backbone, rgb: np.ndarray, repeats: int = 5):
    """A fixed workload like the robot's own (the CNN on one fixed frame): its best-of-`repeats` time in ms at a
    moment of the run tells how fast the machine is then, so drift (a neighbour's load, clock changes) over a
    long run can be told from cost that grows with the map."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float()

    def probe() -> float:
        best = np.inf
        with torch.inference_mode():
            for _ in range(repeats):
                t = time.perf_counter()
                backbone(x)
                best = min(best, time.perf_counter() - t)
        return 1000 * best
    return probe


def window_edges(points: list[int], width: int) -> list[int]:
    return sorted({max(p - width, 0) for p in points} | set(points))


def windows(sec: np.ndarray, points: list[int], width: int, probe_ms: dict | None = None) -> list[dict]:
    out = []
    for p in points:
        lo, hi = max(p - width, 0), min(p, len(sec))
        if hi > lo:
            w = {"frames": hi, "ms_per_frame": 1000 * float(sec[lo:hi].mean()),
                 "frames_per_s": float(1 / sec[lo:hi].mean())}
            edges = [probe_ms[i] for i in (lo, p) if probe_ms and i in probe_ms]
            if edges:
                w["probe_ms"] = float(np.mean(edges))
            out.append(w)
    return out


def _curve_points(n: int) -> list[int]:
    pts = [p for p in (100, 300, 1000, 3000, 10000, 30000) if p < n]
    return pts + [n - 1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--window", type=int, default=100, help="frames averaged at each point of the curve")
    ap.add_argument("--seed", type=int, default=1001, help="world seed (a training world)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (2 helps only on a quiet machine)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    from data.simulate import simulate_streams
    from data.world import WorldConfig
    from models.words import WordsConfig
    from train.config import RobotConfig, TrainConfig
    from train.online import run_robot
    from train.vocab import training_vocabulary
    voc = training_vocabulary()
    stream = simulate_streams(WorldConfig(env=1, preset="paper", seed=a.seed), frames=-(-a.frames // 12),
                              single_robot=True)["r00"]
    cfg = RobotConfig(words=WordsConfig(cache_dir="", threads=a.threads), train=TrainConfig(progress=False))
    from models.backbone import BackboneConfig, load_backbone
    torch.set_num_threads(a.threads)
    probe = _cnn_probe(load_backbone(BackboneConfig(cut=voc.cfg.backbone_cut)), stream.frame(0).rgb)
    points = _curve_points(a.frames)
    timed = TimedFrames(stream, a.frames, probe, window_edges(points, a.window))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        snap = run_robot(timed, cfg, Path(tmp) / "run", vocab=voc, export=Path(tmp) / "onboard.pt")
        total = time.perf_counter() - t0
        mod = torch.jit.load(str(Path(tmp) / "onboard.pt"))
        disk_mb = sum(p.stat().st_size for p in (Path(tmp) / "run" / "checkpoints").rglob("*")) / 2 ** 20
    online = windows(timed.seconds_per_frame(), points, a.window, timed.probe_ms)
    # TorchScript onboard path: it maps one frame's cells (no accumulating map); same windows of the same stream
    torch.set_num_threads(a.threads)
    cam = stream.renderer.camera
    camt = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    ts = []
    with torch.inference_mode():
        for w in online:
            sec = []
            for i in range(w["frames"] - min(a.window, w["frames"]), w["frames"]):
                f = stream.frame(i)
                t = time.perf_counter()
                mod(torch.from_numpy(f.rgb), torch.from_numpy(f.depth), torch.from_numpy(f.pose), camt)
                sec.append(time.perf_counter() - t)
            ts.append({"frames": w["frames"], "ms_per_frame": 1000 * float(np.mean(sec)),
                       "frames_per_s": float(1 / np.mean(sec))})
    rep = {"frames": a.frames, "window": a.window, "cells": len(snap.local_map.cell_ids), "total_s": total,
           "online": online, "torchscript": ts, "checkpoint_disk_mb": disk_mb,
           "memory_mb": {str(k): {"rss": v[0], "peak": v[1]} for k, v in sorted(timed.memory.items())}}
    print(f"{a.frames} frames at {cam.width}x{cam.height}, one thread; {rep['cells']} cells at the end; "
          f"{total:.0f} s in all (rendering included)")
    print("| frames seen | online ms/frame | online frames/s | TorchScript frames/s | CNN probe ms |")
    print("|---|---|---|---|---|")
    for o, t in zip(online, ts):
        print(f"| {o['frames']} | {o['ms_per_frame']:.1f} | {o['frames_per_s']:.1f} | {t['frames_per_s']:.1f} | "
              f"{o.get('probe_ms', float('nan')):.1f} |")
    first, last = online[0], online[-1]
    rep["last_over_first"] = last["ms_per_frame"] / first["ms_per_frame"]
    rep["machine_drift"] = last.get("probe_ms", np.nan) / first.get("probe_ms", np.nan)
    print(f"last / first window: {rep['last_over_first']:.2f}× (target ≤ 1.2); the probe's last / first "
          f"{rep['machine_drift']:.2f}× (machine speed drift), so {rep['last_over_first'] / rep['machine_drift']:.2f}× "
          "at a steady machine speed")
    print("memory (MB, RSS / peak) at frame: " + ", ".join(f"{k}: {v['rss']:.0f} / {v['peak']:.0f}"
                                                      for k, v in rep["memory_mb"].items())
          + f"; checkpoint files {disk_mb:.1f} MB")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rep, indent=1))


if __name__ == "__main__":
    main()
